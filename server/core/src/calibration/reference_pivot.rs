//! Pivot calibration relative to a static reference body, falling back to the tracker's world.
//!
//! Method: the divot a tool pivots in sits on a body that does not move during the capture (a
//! static reference, the patient reference). With the tool and that body measured in the same
//! frame, `reference_from_tool_i = world_from_reference_i⁻¹ · world_from_tool_i` holds no head
//! (headset) pose at all: the headset's pose jitter and its frame-to-pose time offset cancel, and
//! the pivot point is fixed in the reference's frame, as it physically is. The usual practice of
//! optical navigation (a reference frame "DRB" seen with the tool); the solver is
//! [`super::pivot::calibrate_pivot`], unchanged, on the relative poses.
//!
//! Choice of frame: a candidate reference qualifies when it was seen with the tool in at least
//! [`ReferenceRule::min_fraction`] of the tool's frames and in at least the solver's minimum
//! sample count; the first candidate (the application's choice) is used when it qualifies,
//! else the candidate seen most, when it qualifies; otherwise, or when the relative solve is refused while the
//! world one is accepted (the reference moved, the divot was not on it), the pivot is solved in
//! the world and the reason is kept.
//!
//! Assumptions: the divot is fixed relative to the chosen reference during the capture; the
//! relative poses come from the same frame (same exposure) as each other.

use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

use super::pivot::{PivotCalibration, PivotConfig, PivotError, calibrate_pivot};

/// The frame a pivot calibration was solved in.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "frame", rename_all = "snake_case")]
pub enum PivotFrame {
    /// On the tool's pose relative to this body, seen in the same frames: the pivot point is in
    /// this body's frame.
    Reference {
        /// The reference body.
        body: String,
        /// Frames with the tool and the reference together.
        frames: usize,
        /// Frames with the tool.
        tool_frames: usize,
    },
    /// On the tool's pose in the headset's world (head-pose errors included).
    World {
        /// Why no reference was used.
        reason: String,
    },
}

impl PivotFrame {
    /// `"reference <body>"` or `"world"`.
    #[must_use]
    pub fn describe(&self) -> String {
        match self {
            PivotFrame::Reference {
                body,
                frames,
                tool_frames,
            } => format!("reference {body} ({frames} of {tool_frames} frames)"),
            PivotFrame::World { reason } => format!("world ({reason})"),
        }
    }
}

/// When a reference's frames suffice.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ReferenceRule {
    /// Smallest share of the tool's frames in which the reference must be seen too. Default 0.5:
    /// fewer means the reference was mostly hidden, and its frames may not span the pivoting.
    pub min_fraction: f64,
}

impl Default for ReferenceRule {
    fn default() -> Self {
        Self { min_fraction: 0.5 }
    }
}

/// One pivot capture: the tool in the world in every frame it was seen, and relative to each
/// candidate reference in the frames where that reference was seen too.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PivotCapture {
    /// `world_from_tool`, every frame with the tool.
    pub world_from_tool: Vec<Isometry3<f64>>,
    /// `(reference body, reference_from_tool samples)`: the first is used when it qualifies
    /// (the body the application names), else the one seen most (ties go to the first).
    pub reference_from_tool: Vec<(String, Vec<Isometry3<f64>>)>,
}

impl PivotCapture {
    /// A capture with these candidate references and no samples yet.
    #[must_use]
    pub fn with_candidates(references: impl IntoIterator<Item = String>) -> Self {
        Self {
            world_from_tool: Vec::new(),
            reference_from_tool: references.into_iter().map(|r| (r, Vec::new())).collect(),
        }
    }

    /// Adds one frame: the tool's world pose and each reference seen in the same frame
    /// (`world_from_reference` by body name; others are ignored).
    pub fn push<'a>(
        &mut self,
        world_from_tool: Isometry3<f64>,
        seen: impl Fn(&str) -> Option<&'a Isometry3<f64>>,
    ) {
        self.world_from_tool.push(world_from_tool);
        for (body, samples) in &mut self.reference_from_tool {
            if let Some(world_from_reference) = seen(body) {
                samples.push(world_from_reference.inverse() * world_from_tool);
            }
        }
    }
}

/// Pivot-calibrates in the best reference's frame, else in the world; see the module.
///
/// # Errors
/// [`PivotError`] from the solve that decides: the world one when no reference qualifies or
/// the relative solve was refused and the world one too (then the relative error is returned:
/// it is the frame that was meant).
pub fn calibrate_pivot_preferring_reference(
    capture: &PivotCapture,
    rule: &ReferenceRule,
    config: &PivotConfig,
) -> Result<(PivotCalibration, PivotFrame), PivotError> {
    let tool_frames = capture.world_from_tool.len();
    let world = |reason: String| {
        calibrate_pivot(&capture.world_from_tool, config).map(|c| (c, PivotFrame::World { reason }))
    };
    let required = config
        .min_samples
        .max((rule.min_fraction * tool_frames as f64).ceil() as usize);
    let most_seen = capture.reference_from_tool.iter().fold(
        None::<&(String, Vec<Isometry3<f64>>)>,
        |best, c| match best {
            Some(b) if b.1.len() >= c.1.len() => Some(b),
            _ => Some(c),
        },
    );
    // The first candidate (the one the application names) when it qualifies, else the one
    // seen most.
    let best = capture
        .reference_from_tool
        .first()
        .filter(|c| c.1.len() >= required)
        .or(most_seen);
    let Some((body, relative)) = best else {
        return world("no reference body to pivot against".to_owned());
    };
    if relative.len() < required {
        let names: Vec<&str> = capture
            .reference_from_tool
            .iter()
            .map(|(b, _)| b.as_str())
            .collect();
        return world(if relative.is_empty() {
            format!("no reference ({}) seen with the tool", names.join(", "))
        } else {
            format!(
                "reference {body} seen with the tool in {} of {tool_frames} frames, {required} needed",
                relative.len()
            )
        });
    }
    match calibrate_pivot(relative, config) {
        Ok(c) => Ok((
            c,
            PivotFrame::Reference {
                body: body.clone(),
                frames: relative.len(),
                tool_frames,
            },
        )),
        Err(relative_error) => world(format!(
            "the solve relative to reference {body} was refused: {relative_error}"
        ))
        .map_err(|_| relative_error),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // tests may panic
mod tests {
    use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};

    use super::*;

    /// A deterministic jitter of `mm` and `deg` (not random: a fixed pattern per frame).
    fn jitter(i: usize, mm: f64, deg: f64) -> Isometry3<f64> {
        let s = |k: f64| ((i as f64 + 1.0) * k).sin();
        Isometry3::from_parts(
            Translation3::new(mm * s(1.3), mm * s(2.7), mm * s(0.9)),
            UnitQuaternion::from_euler_angles(
                deg.to_radians() * s(3.1),
                deg.to_radians() * s(1.7),
                deg.to_radians() * s(2.3),
            ),
        )
    }

    const TIP: Vector3<f64> = Vector3::new(0.0, -120.0, 5.0);

    /// A capture: the tool pivots about a divot on a reference; the headset's world pose of both
    /// carries the same per-frame head jitter; the reference is seen in `reference_seen` frames.
    fn capture(n: usize, jitter_mm: f64, reference_seen: impl Fn(usize) -> bool) -> PivotCapture {
        let world_from_reference = Isometry3::translation(-100.0, 20.0, 520.0);
        let divot_in_reference = Point3::new(50.0, -80.0, 0.0);
        let mut c = PivotCapture::with_candidates(["reference".to_owned()]);
        for i in 0..n {
            let a = i as f64 / n as f64 * std::f64::consts::TAU;
            let r = UnitQuaternion::from_euler_angles(
                (25.0 * a.sin()).to_radians(),
                (25.0 * a.cos()).to_radians(),
                0.0,
            );
            let reference_from_tool =
                Isometry3::from_parts(Translation3::from(divot_in_reference.coords - r * TIP), r);
            // Head jitter: what the headset reports is off by the same error for both bodies.
            let head_error = jitter(i, jitter_mm, jitter_mm * 0.2);
            let world_from_ref = head_error * world_from_reference;
            let world_from_tool = world_from_ref * reference_from_tool;
            let seen = reference_seen(i);
            c.push(world_from_tool, |b| {
                (seen && b == "reference").then_some(&world_from_ref)
            });
        }
        c
    }

    fn loose() -> PivotConfig {
        PivotConfig {
            max_rms_residual_mm: 5.0,
            ..PivotConfig::default()
        }
    }

    #[test]
    fn head_jitter_cancels_relative_to_the_reference() {
        let c = capture(90, 0.5, |_| true);
        let (cal, frame) =
            calibrate_pivot_preferring_reference(&c, &ReferenceRule::default(), &loose()).unwrap();
        assert_eq!(
            frame,
            PivotFrame::Reference {
                body: "reference".into(),
                frames: 90,
                tool_frames: 90
            }
        );
        assert!((cal.tip_offset_mm - TIP).norm() < 1e-6, "{cal:?}");
        // The pivot point is the divot, in the reference's frame.
        assert!((cal.pivot_mm - Point3::new(50.0, -80.0, 0.0)).norm() < 1e-6);
        // The world-frame solve of the same frames is off.
        let world = calibrate_pivot(&c.world_from_tool, &loose()).unwrap();
        // 0.045 mm with this jitter pattern; relative to the reference, 1e-6.
        assert!((world.tip_offset_mm - TIP).norm() > 0.01, "{world:?}");
    }

    #[test]
    fn a_reference_seen_in_too_few_frames_falls_back_to_the_world() {
        // Seen in one frame of three: below half.
        let c = capture(90, 0.5, |i| i % 3 == 0);
        let (_, frame) =
            calibrate_pivot_preferring_reference(&c, &ReferenceRule::default(), &loose()).unwrap();
        let PivotFrame::World { reason } = frame else {
            panic!("expected the world: {frame:?}");
        };
        assert!(
            reason.contains("30 of 90 frames") && reason.contains("45 needed"),
            "{reason}"
        );
        let c = capture(90, 0.5, |_| false);
        let (_, frame) =
            calibrate_pivot_preferring_reference(&c, &ReferenceRule::default(), &loose()).unwrap();
        assert_eq!(
            frame,
            PivotFrame::World {
                reason: "no reference (reference) seen with the tool".into()
            }
        );
    }

    #[test]
    fn without_candidates_the_pivot_is_solved_in_the_world() {
        let mut c = capture(60, 0.0, |_| true);
        c.reference_from_tool.clear();
        let (cal, frame) =
            calibrate_pivot_preferring_reference(&c, &ReferenceRule::default(), &loose()).unwrap();
        assert!(matches!(frame, PivotFrame::World { .. }));
        assert!((cal.tip_offset_mm - TIP).norm() < 1e-6);
    }

    #[test]
    fn the_first_candidate_is_preferred_when_it_qualifies_else_the_one_seen_most() {
        // "reference" (first) seen in 60 of 60 frames; "other" too: the first wins.
        let mut c = capture(60, 0.0, |_| true);
        let all = c.reference_from_tool[0].1.clone();
        c.reference_from_tool.push(("other".into(), all.clone()));
        let (_, frame) =
            calibrate_pivot_preferring_reference(&c, &ReferenceRule::default(), &loose()).unwrap();
        assert!(matches!(&frame, PivotFrame::Reference { body, .. } if body == "reference"));
        // The first hidden: the other, seen in every frame, is used.
        c.reference_from_tool[0].1.truncate(5);
        let (_, frame) =
            calibrate_pivot_preferring_reference(&c, &ReferenceRule::default(), &loose()).unwrap();
        assert!(
            matches!(&frame, PivotFrame::Reference { body, .. } if body == "other"),
            "{frame:?}"
        );
    }

    #[test]
    fn the_reference_seen_most_is_chosen() {
        let mut c = capture(60, 0.0, |_| true);
        c.reference_from_tool.insert(
            0,
            ("other".into(), c.reference_from_tool[0].1[..10].to_vec()),
        );
        let (_, frame) =
            calibrate_pivot_preferring_reference(&c, &ReferenceRule::default(), &loose()).unwrap();
        assert!(
            matches!(&frame, PivotFrame::Reference { body, .. } if body == "reference"),
            "{frame:?}"
        );
    }

    #[test]
    fn a_refused_relative_solve_falls_back_with_its_reason() {
        // The reference "moves" (a bumped reference): relative poses slide, the world is fine.
        let mut c = capture(60, 0.0, |_| true);
        for (i, p) in c.reference_from_tool[0].1.iter_mut().enumerate() {
            *p = Isometry3::translation(i as f64 * 0.5, 0.0, 0.0) * *p;
        }
        let (cal, frame) =
            calibrate_pivot_preferring_reference(&c, &ReferenceRule::default(), &loose()).unwrap();
        let PivotFrame::World { reason } = frame else {
            panic!("expected the world: {frame:?}");
        };
        assert!(reason.contains("refused"), "{reason}");
        assert!((cal.tip_offset_mm - TIP).norm() < 1e-6);
    }
}
