//! Text: glyphs of the embedded DejaVu Sans Mono Bold (Bitstream Vera licence, `assets/`)
//! rasterised by fontdue on the CPU into one coverage atlas, laid out on a baseline in pixels.
//! Glyphs are rasterised once per (character, pixel size) and kept; the atlas is re-uploaded only
//! when a new glyph was added.

use std::collections::HashMap;

/// The embedded font.
const FONT_BYTES: &[u8] = include_bytes!("../assets/DejaVuSansMono-Bold.ttf");
/// Atlas side (texels); a few hundred glyphs at readout sizes fit.
pub const ATLAS_SIZE: u32 = 1024;
/// Texels left empty around each glyph so linear sampling never bleeds between glyphs.
const GLYPH_PADDING: u32 = 1;

/// Why the text system could not start.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TextError {
    /// The embedded font did not parse (a build problem, not an input one).
    #[error("embedded font does not parse: {0}")]
    Font(&'static str),
}

/// Where a glyph is in the atlas and how it sits on the baseline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GlyphEntry {
    /// Atlas texel rectangle: x, y, width, height.
    pub atlas_rect: [u32; 4],
    /// Left bearing (px).
    pub x_offset_px: f32,
    /// From the baseline up to the glyph's top edge (px).
    pub top_px: f32,
    /// Pen advance (px).
    pub advance_px: f32,
}

/// A laid-out glyph quad in target pixels (origin at the top-left corner, +y down) with its atlas
/// texture coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GlyphQuad {
    /// Top-left corner (px).
    pub min_px: [f32; 2],
    /// Bottom-right corner (px).
    pub max_px: [f32; 2],
    /// Top-left texture coordinate.
    pub uv_min: [f32; 2],
    /// Bottom-right texture coordinate.
    pub uv_max: [f32; 2],
}

/// The font and its glyph atlas.
pub struct TextAtlas {
    font: fontdue::Font,
    coverage: Vec<u8>,
    glyphs: HashMap<(char, u32), Option<GlyphEntry>>,
    shelf_x: u32,
    shelf_y: u32,
    shelf_height: u32,
    dirty: bool,
}

impl std::fmt::Debug for TextAtlas {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TextAtlas")
            .field("glyphs", &self.glyphs.len())
            .finish_non_exhaustive()
    }
}

impl TextAtlas {
    /// Loads the embedded font.
    ///
    /// # Errors
    /// [`TextError::Font`] if it does not parse.
    pub fn new() -> Result<Self, TextError> {
        let font = fontdue::Font::from_bytes(FONT_BYTES, fontdue::FontSettings::default())
            .map_err(TextError::Font)?;
        Ok(Self {
            font,
            coverage: vec![0; (ATLAS_SIZE * ATLAS_SIZE) as usize],
            glyphs: HashMap::new(),
            shelf_x: 0,
            shelf_y: 0,
            shelf_height: 0,
            dirty: true,
        })
    }

    /// Coverage texels, row-major, `ATLAS_SIZE` square.
    pub fn coverage(&self) -> &[u8] {
        &self.coverage
    }

    /// Whether glyphs were added since the last [`TextAtlas::take_dirty`].
    pub fn take_dirty(&mut self) -> bool {
        std::mem::take(&mut self.dirty)
    }

    /// Line height for a pixel size (px).
    pub fn line_height_px(&self, size_px: u32) -> f32 {
        self.font
            .horizontal_line_metrics(size_px as f32)
            .map_or(size_px as f32 * 1.2, |m| m.new_line_size)
    }

    /// Ascent above the baseline (px).
    pub fn ascent_px(&self, size_px: u32) -> f32 {
        self.font
            .horizontal_line_metrics(size_px as f32)
            .map_or(size_px as f32 * 0.8, |m| m.ascent)
    }

    fn glyph(&mut self, c: char, size_px: u32) -> Option<GlyphEntry> {
        if let Some(entry) = self.glyphs.get(&(c, size_px)) {
            return *entry;
        }
        let (metrics, bitmap) = self.font.rasterize(c, size_px as f32);
        let (w, h) = (metrics.width as u32, metrics.height as u32);
        let rect = if w == 0 || h == 0 {
            Some([0, 0, 0, 0])
        } else {
            self.allocate(w, h)
        };
        let entry = rect.map(|[x, y, w, h]| {
            for row in 0..h {
                let src = (row * w) as usize;
                let dst = ((y + row) * ATLAS_SIZE + x) as usize;
                if let (Some(from), Some(to)) = (
                    bitmap.get(src..src + w as usize),
                    self.coverage.get_mut(dst..dst + w as usize),
                ) {
                    to.copy_from_slice(from);
                }
            }
            GlyphEntry {
                atlas_rect: [x, y, w, h],
                x_offset_px: metrics.xmin as f32,
                top_px: metrics.ymin as f32 + metrics.height as f32,
                advance_px: metrics.advance_width,
            }
        });
        self.dirty |= entry.is_some();
        self.glyphs.insert((c, size_px), entry);
        entry
    }

    /// Shelf packing; `None` when the atlas is full (the glyph is then not drawn).
    fn allocate(&mut self, w: u32, h: u32) -> Option<[u32; 4]> {
        let (pw, ph) = (w + GLYPH_PADDING, h + GLYPH_PADDING);
        if self.shelf_x + pw > ATLAS_SIZE {
            self.shelf_y += self.shelf_height;
            self.shelf_x = 0;
            self.shelf_height = 0;
        }
        if self.shelf_y + ph > ATLAS_SIZE || pw > ATLAS_SIZE {
            return None;
        }
        let rect = [self.shelf_x, self.shelf_y, w, h];
        self.shelf_x += pw;
        self.shelf_height = self.shelf_height.max(ph);
        Some(rect)
    }

    /// Width of a single line of text (px).
    pub fn measure_px(&mut self, text: &str, size_px: u32) -> f32 {
        text.chars()
            .map(|c| self.glyph(c, size_px).map_or(0.0, |g| g.advance_px))
            .sum()
    }

    /// Lays out one line with its baseline starting at `origin_px` (left end of the baseline).
    pub fn layout(&mut self, text: &str, size_px: u32, origin_px: [f32; 2]) -> Vec<GlyphQuad> {
        let mut pen_x = origin_px[0];
        let mut quads = Vec::with_capacity(text.len());
        let atlas = ATLAS_SIZE as f32;
        for c in text.chars() {
            let Some(glyph) = self.glyph(c, size_px) else {
                continue;
            };
            let [x, y, w, h] = glyph.atlas_rect;
            if w > 0 && h > 0 {
                // Snap to whole pixels so glyphs are sampled texel for texel.
                let left = (pen_x + glyph.x_offset_px).round();
                let top = (origin_px[1] - glyph.top_px).round();
                quads.push(GlyphQuad {
                    min_px: [left, top],
                    max_px: [left + w as f32, top + h as f32],
                    uv_min: [x as f32 / atlas, y as f32 / atlas],
                    uv_max: [(x + w) as f32 / atlas, (y + h) as f32 / atlas],
                });
            }
            pen_x += glyph.advance_px;
        }
        quads
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // tests may panic

    use super::*;

    #[test]
    fn glyphs_are_rasterised_into_the_atlas_once() {
        let mut atlas = TextAtlas::new().unwrap();
        let quads = atlas.layout("12.5 mm", 16, [10.0, 30.0]);
        assert_eq!(quads.len(), 6, "the space has no quad");
        assert!(atlas.take_dirty());
        let again = atlas.layout("12.5 mm", 16, [10.0, 30.0]);
        assert_eq!(quads, again);
        assert!(!atlas.take_dirty(), "no new glyph, no re-upload");
        // Real glyph coverage, not boxes: a '1' has empty and full texels.
        let [x, y, w, h] = atlas.glyph('1', 16).unwrap().atlas_rect;
        let texels: Vec<u8> = (y..y + h)
            .flat_map(|r| (x..x + w).map(move |c| (r * ATLAS_SIZE + c) as usize))
            .map(|i| atlas.coverage()[i])
            .collect();
        assert!(texels.contains(&0) && texels.iter().any(|&t| t > 200));
    }

    #[test]
    fn monospace_advance_is_uniform() {
        let mut atlas = TextAtlas::new().unwrap();
        let a = atlas.measure_px("0000", 20);
        let b = atlas.measure_px("1.7°", 20);
        assert!((a - b).abs() < 1e-3);
    }
}
