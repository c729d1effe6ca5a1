//! Printed marker patterns, cell by cell, exactly as the reference generators print them.
//!
//! - ArUco (`DICT_*`, `DICT_ARUCO_ORIGINAL`): OpenCV's own `cv::aruco::drawMarker` at one pixel
//!   per cell with a one-cell black border, so the bits are OpenCV's by construction.
//! - AprilTag (16h5, 25h9, 36h11): the AprilTag 3 C library's family tables (see
//!   [`apriltag_codes`]), laid out as its `apriltag_to_image` does: bit `i` of the code, most
//!   significant first, is cell `(bit_x[i], bit_y[i])` of the `width_at_border`-cell black square,
//!   white when set.
//!
//! A pattern covers the black square only (border included): `cells × cells`, row 0 at the top of
//! the printed marker, column 0 at its left. The white quiet zone and the plate around it are
//! added by the renderer.

mod apriltag_codes;

use std::sync::Arc;

use opencv::core::{Mat, MatTraitConst};
use surgnav_config::{CustomDictionary, MarkerFamily};

use crate::SimError;

/// One AprilTag family as the C library defines it.
#[derive(Debug)]
pub(crate) struct AprilTagFamilyTable {
    pub(crate) name: &'static str,
    pub(crate) nbits: u32,
    pub(crate) bit_x: &'static [u32],
    pub(crate) bit_y: &'static [u32],
    pub(crate) width_at_border: u32,
    #[allow(dead_code)] // kept verbatim from the C table; total_width = width_at_border + 2 here
    pub(crate) total_width: u32,
    pub(crate) reversed_border: bool,
    pub(crate) codes: &'static [u64],
}

/// The black square of a printed marker, cell by cell.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MarkerPattern {
    cells: usize,
    white: Vec<bool>,
}

impl MarkerPattern {
    /// Cells per side of the black square, border included (6 for a 4x4 ArUco, 8 for tag36h11).
    pub fn cells(&self) -> usize {
        self.cells
    }

    /// Whether the cell at `row` (from the top) and `col` (from the left) is white.
    pub fn is_white(&self, row: usize, col: usize) -> bool {
        row < self.cells && col < self.cells && self.white[row * self.cells + col]
    }

    /// The pattern of marker `id` of `family`.
    pub fn new(family: MarkerFamily, id: u32) -> Result<Self, SimError> {
        if !family.contains(i64::from(id)) {
            return Err(SimError::UnknownMarkerId {
                family: family.config_name(),
                id,
            });
        }
        match family {
            MarkerFamily::AprilTag16h5 => Ok(Self::apriltag(&apriltag_codes::TAG16H5, id)),
            MarkerFamily::AprilTag25h9 => Ok(Self::apriltag(&apriltag_codes::TAG25H9, id)),
            MarkerFamily::AprilTag36h11 => Ok(Self::apriltag(&apriltag_codes::TAG36H11, id)),
            MarkerFamily::Aruco { .. } | MarkerFamily::ArucoOriginal => Self::aruco(family, id),
            MarkerFamily::Custom(_) => Err(SimError::CustomFamily {
                family: family.opencv_name(),
            }),
        }
    }

    /// The pattern of marker `id` of a custom dictionary: its code's cells inside a one-cell
    /// black border, as OpenCV draws it.
    pub fn custom(dictionary: &CustomDictionary, id: u32) -> Result<Self, SimError> {
        if !dictionary.family().contains(i64::from(id)) {
            return Err(SimError::UnknownMarkerId {
                family: dictionary.name.clone(),
                id,
            });
        }
        let bits = dictionary.bits;
        let cells = usize::from(bits) + 2;
        let mut white = vec![false; cells * cells];
        for row in 0..bits {
            for col in 0..bits {
                white[(usize::from(row) + 1) * cells + usize::from(col) + 1] =
                    dictionary.is_white(id, row, col);
            }
        }
        Ok(Self { cells, white })
    }

    fn apriltag(table: &AprilTagFamilyTable, id: u32) -> Self {
        debug_assert!(!table.reversed_border, "{}", table.name);
        let cells = table.width_at_border as usize;
        let mut white = vec![false; cells * cells];
        let code = table.codes.get(id as usize).copied().unwrap_or(0);
        for i in 0..table.nbits {
            if code & (1u64 << (table.nbits - i - 1)) != 0 {
                let (x, y) = (table.bit_x[i as usize], table.bit_y[i as usize]);
                if let Some(cell) = white.get_mut(y as usize * cells + x as usize) {
                    *cell = true;
                }
            }
        }
        Self { cells, white }
    }

    fn aruco(family: MarkerFamily, id: u32) -> Result<Self, SimError> {
        let opencv_err = |e: opencv::Error| SimError::OpenCv {
            what: format!("drawing {} id {id}", family.opencv_name()),
            message: e.to_string(),
        };
        let predefined = opencv_dictionary(family).ok_or_else(|| SimError::CustomFamily {
            family: family.opencv_name(),
        })?;
        let dictionary =
            opencv::aruco::get_predefined_dictionary_i32(predefined).map_err(opencv_err)?;
        let cells = usize::from(family.bits_per_side()) + 2;
        let side = i32::try_from(cells).unwrap_or(i32::MAX);
        let mut img = Mat::default();
        opencv::aruco::draw_marker(&dictionary, id as i32, side, &mut img, 1)
            .map_err(opencv_err)?;
        let mut white = Vec::with_capacity(cells * cells);
        for row in 0..side {
            for col in 0..side {
                let v = *img.at_2d::<u8>(row, col).map_err(opencv_err)?;
                white.push(v > 127);
            }
        }
        Ok(Self { cells, white })
    }
}

/// OpenCV's `PredefinedDictionaryType` value for a family; `None` for a custom dictionary.
pub fn opencv_dictionary(family: MarkerFamily) -> Option<i32> {
    Some(match family {
        MarkerFamily::Aruco { bits, count } => {
            let size = i32::from(bits.clamp(4, 7)) - 4;
            let n = match count {
                50 => 0,
                100 => 1,
                250 => 2,
                _ => 3,
            };
            size * 4 + n
        }
        MarkerFamily::ArucoOriginal => 16,
        MarkerFamily::AprilTag16h5 => 17,
        MarkerFamily::AprilTag25h9 => 18,
        MarkerFamily::AprilTag36h11 => 20,
        MarkerFamily::Custom(_) => return None,
    })
}

/// A cache of patterns, shared by every plate that prints the same marker.
#[derive(Debug, Default)]
pub(crate) struct PatternCache {
    entries: Vec<((MarkerFamily, u32), Arc<MarkerPattern>)>,
}

impl PatternCache {
    /// The pattern of `id` of `family`, drawn from its codes in `dictionaries` if it is a
    /// custom family.
    pub(crate) fn get(
        &mut self,
        family: MarkerFamily,
        id: u32,
        dictionaries: &[CustomDictionary],
    ) -> Result<Arc<MarkerPattern>, SimError> {
        if let Some((_, p)) = self.entries.iter().find(|(k, _)| *k == (family, id)) {
            return Ok(p.clone());
        }
        let pattern = match CustomDictionary::of(dictionaries, family) {
            Some(dictionary) => MarkerPattern::custom(dictionary, id)?,
            None => MarkerPattern::new(family, id)?,
        };
        let p = Arc::new(pattern);
        self.entries.push(((family, id), p.clone()));
        Ok(p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn apriltag_tables_have_the_reference_sizes() {
        for (t, n, bits, w) in [
            (&apriltag_codes::TAG16H5, 30, 16, 6),
            (&apriltag_codes::TAG25H9, 35, 25, 7),
            (&apriltag_codes::TAG36H11, 587, 36, 8),
        ] {
            assert_eq!(t.codes.len(), n, "{}", t.name);
            assert_eq!(t.nbits, bits);
            assert_eq!(t.bit_x.len(), bits as usize);
            assert_eq!(t.width_at_border, w);
            assert_eq!(t.total_width, w + 2);
        }
    }

    #[test]
    fn patterns_have_a_black_border() {
        for (family, id) in [
            (MarkerFamily::Aruco { bits: 4, count: 50 }, 3),
            (MarkerFamily::ArucoOriginal, 100),
            (MarkerFamily::AprilTag16h5, 2),
            (MarkerFamily::AprilTag36h11, 17),
        ] {
            let p = MarkerPattern::new(family, id).unwrap();
            let n = p.cells();
            assert_eq!(n, usize::from(family.bits_per_side()) + 2);
            for i in 0..n {
                assert!(!p.is_white(0, i) && !p.is_white(n - 1, i));
                assert!(!p.is_white(i, 0) && !p.is_white(i, n - 1));
            }
            let whites = (0..n * n).filter(|k| p.is_white(k / n, k % n)).count();
            assert!(whites > 0, "{family:?}");
        }
    }

    #[test]
    fn ids_outside_the_dictionary_are_refused() {
        assert!(matches!(
            MarkerPattern::new(MarkerFamily::AprilTag16h5, 30),
            Err(SimError::UnknownMarkerId { id: 30, .. })
        ));
    }
}
