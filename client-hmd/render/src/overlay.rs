//! The 2D layer drawn over each view: the red banner (the scene's alarms, why the view cannot be
//! trusted, and the held-pose warning, one line each), every body's tracking state, the
//! client's status lines, numeric guidance beside each tool's tip, and items the scene refused. Built on the CPU as coloured
//! and textured quads in target pixels (origin at the target's top-left corner, +y down); the
//! renderer draws them without depth, after the scene.

use surgnav_config::Colour;
use surgnav_core::update::TrackingState;

use crate::camera::View;
use crate::scene::{SceneState, Verdict};
use crate::text::TextAtlas;

/// One overlay vertex.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct OverlayVertex {
    /// Position in target pixels.
    pub position_px: [f32; 2],
    /// Atlas coordinate (textured quads).
    pub uv: [f32; 2],
    /// Linear RGBA.
    pub colour: [f32; 4],
    /// 1 for glyphs (alpha from the atlas), 0 for solid quads.
    pub textured: f32,
}

/// A line of text the overlay shows (kept so tests and logs can read what the wearer sees).
#[derive(Debug, Clone, PartialEq)]
pub struct OverlayText {
    /// The text.
    pub text: String,
    /// Its sRGB colour.
    pub colour: Colour,
    /// Left end of its baseline (px).
    pub origin_px: [f32; 2],
}

/// What to draw in the overlay.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OverlayOptions {
    /// The body state list.
    pub status_panel: bool,
    /// Numeric guidance beside the tools.
    pub guidance: bool,
    /// Text size (px); `None` scales with the target's height.
    pub text_px: Option<u32>,
}

impl Default for OverlayOptions {
    fn default() -> Self {
        Self {
            status_panel: true,
            guidance: true,
            text_px: None,
        }
    }
}

/// The overlay of one view.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Overlay {
    /// Triangles, three vertices each.
    pub vertices: Vec<OverlayVertex>,
    /// The text shown, in drawing order.
    pub texts: Vec<OverlayText>,
    /// The banner, when shown: every alarm and the held-pose warning, most severe first,
    /// joined with ` | ` (each is a line on screen).
    pub warning: Option<String>,
}

/// Colours of the overlay (sRGB).
pub mod colours {
    use surgnav_config::Colour;

    /// Tracked, within tolerance.
    pub const GREEN: Colour = Colour {
        r: 0,
        g: 230,
        b: 118,
    };
    /// Extended, near tolerance.
    pub const AMBER: Colour = Colour {
        r: 255,
        g: 171,
        b: 0,
    };
    /// Lost, outside tolerance, the warning.
    pub const RED: Colour = Colour {
        r: 255,
        g: 23,
        b: 68,
    };
    /// Plain text.
    pub const WHITE: Colour = Colour {
        r: 255,
        g: 255,
        b: 255,
    };
}

/// sRGB 8-bit to linear.
pub fn srgb_to_linear(channel: u8) -> f32 {
    let c = f32::from(channel) / 255.0;
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

/// A colour as linear RGBA with this alpha.
pub fn linear_rgba(colour: Colour, alpha: f32) -> [f32; 4] {
    [
        srgb_to_linear(colour.r),
        srgb_to_linear(colour.g),
        srgb_to_linear(colour.b),
        alpha,
    ]
}

fn verdict_colour(verdict: Option<Verdict>) -> Colour {
    match verdict {
        Some(Verdict::Within) => colours::GREEN,
        Some(Verdict::Near) => colours::AMBER,
        Some(Verdict::Outside) => colours::RED,
        None => colours::WHITE,
    }
}

/// The label and colour of a tracking state, with its age (since the body was last seen) when
/// held or lost.
pub fn state_label(state: &TrackingState) -> (String, Colour) {
    match *state {
        TrackingState::Tracked => ("TRACKED".to_owned(), colours::GREEN),
        TrackingState::Extended { age_s } => (format!("EXTENDED {age_s:.1} s"), colours::AMBER),
        TrackingState::Lost { age_s } if age_s > 0.0 && age_s.is_finite() => {
            (format!("LOST {age_s:.1} s"), colours::RED)
        }
        TrackingState::Lost { .. } => ("LOST".to_owned(), colours::RED),
    }
}

struct Builder<'a> {
    atlas: &'a mut TextAtlas,
    overlay: Overlay,
    text_px: u32,
}

impl Builder<'_> {
    fn rect(&mut self, min: [f32; 2], max: [f32; 2], colour: [f32; 4]) {
        self.quad(min, max, [0.0, 0.0], [0.0, 0.0], colour, 0.0);
    }

    fn quad(
        &mut self,
        min: [f32; 2],
        max: [f32; 2],
        uv_min: [f32; 2],
        uv_max: [f32; 2],
        colour: [f32; 4],
        textured: f32,
    ) {
        let v = |x: f32, y: f32, u: f32, w: f32| OverlayVertex {
            position_px: [x, y],
            uv: [u, w],
            colour,
            textured,
        };
        let a = v(min[0], min[1], uv_min[0], uv_min[1]);
        let b = v(max[0], min[1], uv_max[0], uv_min[1]);
        let c = v(max[0], max[1], uv_max[0], uv_max[1]);
        let d = v(min[0], max[1], uv_min[0], uv_max[1]);
        self.overlay.vertices.extend([a, b, c, a, c, d]);
    }

    fn text(&mut self, text: &str, colour: Colour, origin_px: [f32; 2]) -> f32 {
        let quads = self.atlas.layout(text, self.text_px, origin_px);
        for q in quads {
            self.quad(
                q.min_px,
                q.max_px,
                q.uv_min,
                q.uv_max,
                linear_rgba(colour, 1.0),
                1.0,
            );
        }
        self.overlay.texts.push(OverlayText {
            text: text.to_owned(),
            colour,
            origin_px,
        });
        self.atlas.measure_px(text, self.text_px)
    }
}

/// Builds the overlay of `scene` for `view` on a `width` × `height` target.
pub fn build_overlay(
    scene: &SceneState,
    view: &View,
    width: u32,
    height: u32,
    options: &OverlayOptions,
    atlas: &mut TextAtlas,
) -> Overlay {
    let text_px = options
        .text_px
        .unwrap_or_else(|| (height / 22).clamp(11, 48));
    let mut b = Builder {
        atlas,
        overlay: Overlay::default(),
        text_px,
    };
    let line = b.atlas.line_height_px(text_px).ceil();
    let ascent = b.atlas.ascent_px(text_px);
    let margin = (text_px as f32 / 2.0).round();
    let (w, h) = (width as f32, height as f32);
    let guidance = scene.guidance();

    // The warning first: a red frame round the whole view and a banner across the top.
    let held: Vec<String> = guidance
        .iter()
        .flat_map(|g| g.held.iter())
        .map(|held| format!("{} unseen {:.1} s", held.body, held.age_s))
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    let mut top = margin;
    let mut warnings: Vec<String> = scene.alarms().to_vec();
    if !held.is_empty() {
        warnings.push(format!("HELD POSE: {}", held.join(", ")));
    }
    if !warnings.is_empty() {
        let red = linear_rgba(colours::RED, 1.0);
        let border = (text_px as f32 / 3.0).max(3.0).round();
        b.rect([0.0, 0.0], [w, border], red);
        b.rect([0.0, h - border], [w, h], red);
        b.rect([0.0, 0.0], [border, h], red);
        b.rect([w - border, 0.0], [w, h], red);
        let banner = line * warnings.len() as f32 + margin;
        b.rect([0.0, 0.0], [w, banner], red);
        for (i, warning) in warnings.iter().enumerate() {
            b.text(
                warning,
                colours::WHITE,
                [margin, margin / 2.0 + ascent + line * i as f32],
            );
        }
        b.overlay.warning = Some(warnings.join(" | "));
        top = banner + margin;
    }

    if options.status_panel {
        for body in scene
            .bodies()
            .filter(|b| b.kind != crate::sim::SIMULATED_KIND)
        {
            let (label, colour) = state_label(&body.state);
            let baseline = top + ascent;
            let swatch = ascent.round();
            b.rect(
                [margin, baseline - swatch],
                [margin + swatch, baseline],
                linear_rgba(colour, 1.0),
            );
            b.text(
                &format!("{} {label}", body.name),
                colour,
                [margin + swatch + margin / 2.0, baseline],
            );
            top += line;
        }
        for (text, colour) in scene.status_lines() {
            b.text(text, *colour, [margin, top + ascent]);
            top += line;
        }
    }

    if options.guidance {
        for g in &guidance {
            let mut lines: Vec<(String, Colour)> = Vec::new();
            if let Some((name, figures)) = &g.trajectory {
                lines.push((name.clone(), colours::WHITE));
                lines.push((
                    format!("exit  {:6.1} mm", figures.tip_to_exit_mm),
                    colours::WHITE,
                ));
                lines.push((
                    format!("axis  {:6.1} mm", figures.distance_from_axis_mm),
                    verdict_colour(g.distance_verdict),
                ));
                if g.angle_verdict.is_some() {
                    lines.push((
                        format!("angle {:6.1}°", figures.angle_to_trajectory_deg),
                        verdict_colour(g.angle_verdict),
                    ));
                }
            } else if let Some((name, distance)) = &g.incision {
                lines.push((name.clone(), colours::WHITE));
                lines.push((
                    format!("line  {:6.1} mm", distance.distance_mm),
                    verdict_colour(g.distance_verdict),
                ));
            }
            if lines.is_empty() {
                continue;
            }
            let Some([u, v]) = view.project_px(&g.tip_hmd_mm, width, height) else {
                continue;
            };
            let block_w = lines
                .iter()
                .map(|(t, _)| b.atlas.measure_px(t, text_px))
                .fold(0.0, f32::max);
            let block_h = line * lines.len() as f32;
            // Right of and above the tip, kept inside the view.
            let x = (u as f32 + 2.0 * margin).clamp(margin, (w - block_w - margin).max(margin));
            let y = (v as f32 - block_h - margin).clamp(top, (h - block_h - margin).max(top));
            b.rect(
                [x - margin / 2.0, y - margin / 4.0],
                [x + block_w + margin / 2.0, y + block_h + margin / 4.0],
                [0.0, 0.0, 0.0, 0.55],
            );
            for (i, (text, colour)) in lines.iter().enumerate() {
                b.text(text, *colour, [x, y + ascent + line * i as f32]);
            }
        }
    }

    let mut bottom = h - margin;
    for error in scene.rejected().iter().take(3) {
        b.text(
            &format!("not shown: {error}"),
            colours::AMBER,
            [margin, bottom],
        );
        bottom -= line;
    }
    b.overlay
}
