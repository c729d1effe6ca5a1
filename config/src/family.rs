//! Fiducial marker dictionaries: OpenCV's ArUco dictionaries and the AprilTag families.
//!
//! Marker counts are those of OpenCV's `cv::aruco::PredefinedDictionaryType` and of the AprilTag
//! 3 reference families (tag16h5: 30 codes, tag25h9: 35, tag36h11: 587). OpenCV builds
//! `DICT_NxN_50`, `_100`, `_250` and `_1000` as prefixes of one code list per size, so id 7 of
//! `DICT_4X4_50` is the same printed pattern as id 7 of `DICT_4X4_1000`: [`MarkerFamily::code_set`]
//! identifies those, and the loader treats them as the same physical marker.

use std::fmt;

/// A marker dictionary.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MarkerFamily {
    /// OpenCV `DICT_{bits}X{bits}_{count}`: `bits` ∈ 4..=7, `count` ∈ {50, 100, 250, 1000}.
    Aruco {
        /// Data bits per side (4 for 4x4).
        bits: u8,
        /// Number of markers in the dictionary.
        count: u16,
    },
    /// OpenCV `DICT_ARUCO_ORIGINAL`: 1024 markers of 5x5 bits.
    ArucoOriginal,
    /// AprilTag 16h5: 30 markers of 4x4 bits.
    AprilTag16h5,
    /// AprilTag 25h9: 35 markers of 5x5 bits.
    AprilTag25h9,
    /// AprilTag 36h11: 587 markers of 6x6 bits.
    AprilTag36h11,
    /// A lab's own dictionary, read from OpenCV's dictionary file (see [`crate::CustomDictionary`]).
    Custom(CustomFamily),
}

/// What identifies a custom dictionary: its size and a fingerprint of its codes (two files with
/// the same codes are one family). The codes are in the application's
/// [`crate::Application::dictionaries`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct CustomFamily {
    /// Data bits per side.
    pub bits: u8,
    /// Number of markers.
    pub count: u16,
    /// FNV-1a of the size and codes.
    pub fingerprint: u32,
}

/// Identifies the list of printed patterns a family draws its ids from; see the module docs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CodeSet {
    /// OpenCV's ArUco codes of a given size, shared by the 50/100/250/1000 dictionaries.
    Aruco {
        /// Data bits per side.
        bits: u8,
    },
    /// A dictionary that shares its codes with no other.
    Own(MarkerFamily),
}

const ARUCO_BITS: [u8; 4] = [4, 5, 6, 7];
const ARUCO_COUNTS: [u16; 4] = [50, 100, 250, 1000];

impl MarkerFamily {
    /// Every supported family, in the order the documentation lists them.
    pub fn all() -> Vec<MarkerFamily> {
        let mut all: Vec<_> = ARUCO_BITS
            .iter()
            .flat_map(|&bits| {
                ARUCO_COUNTS
                    .iter()
                    .map(move |&count| MarkerFamily::Aruco { bits, count })
            })
            .collect();
        all.extend([
            MarkerFamily::ArucoOriginal,
            MarkerFamily::AprilTag16h5,
            MarkerFamily::AprilTag25h9,
            MarkerFamily::AprilTag36h11,
        ]);
        all
    }

    /// Number of markers; valid ids are `0..marker_count()`.
    pub fn marker_count(self) -> u32 {
        match self {
            MarkerFamily::Aruco { count, .. } => count.into(),
            MarkerFamily::ArucoOriginal => 1024,
            MarkerFamily::AprilTag16h5 => 30,
            MarkerFamily::AprilTag25h9 => 35,
            MarkerFamily::AprilTag36h11 => 587,
            MarkerFamily::Custom(c) => c.count.into(),
        }
    }

    /// Data bits per side of the marker's grid (excluding the border): 4 for a 4x4 dictionary.
    pub fn bits_per_side(self) -> u8 {
        match self {
            MarkerFamily::Aruco { bits, .. } => bits,
            MarkerFamily::ArucoOriginal | MarkerFamily::AprilTag25h9 => 5,
            MarkerFamily::AprilTag16h5 => 4,
            MarkerFamily::AprilTag36h11 => 6,
            MarkerFamily::Custom(c) => c.bits,
        }
    }

    /// Total data bits of one marker: `bits_per_side()²`.
    pub fn payload_bits(self) -> u32 {
        u32::from(self.bits_per_side()).pow(2)
    }

    /// Whether `id` names a marker of this dictionary.
    pub fn contains(self, id: i64) -> bool {
        (0..i64::from(self.marker_count())).contains(&id)
    }

    /// See [`CodeSet`].
    pub fn code_set(self) -> CodeSet {
        match self {
            MarkerFamily::Aruco { bits, .. } => CodeSet::Aruco { bits },
            other => CodeSet::Own(other),
        }
    }

    /// OpenCV's name for the dictionary, e.g. `DICT_4X4_50`, `DICT_APRILTAG_36h11` (a
    /// description for a custom one).
    pub fn opencv_name(self) -> String {
        match self {
            MarkerFamily::Aruco { bits, count } => format!("DICT_{bits}X{bits}_{count}"),
            MarkerFamily::ArucoOriginal => "DICT_ARUCO_ORIGINAL".to_owned(),
            MarkerFamily::AprilTag16h5 => "DICT_APRILTAG_16h5".to_owned(),
            MarkerFamily::AprilTag25h9 => "DICT_APRILTAG_25h9".to_owned(),
            MarkerFamily::AprilTag36h11 => "DICT_APRILTAG_36h11".to_owned(),
            MarkerFamily::Custom(c) => {
                format!(
                    "custom {}x{} dictionary of {} markers",
                    c.bits, c.bits, c.count
                )
            }
        }
    }

    /// The name used in configuration files, e.g. `aruco_4x4_50`, `apriltag_36h11`; for a custom
    /// dictionary, its size and fingerprint (files name it by the name they give it).
    pub fn config_name(self) -> String {
        match self {
            MarkerFamily::Aruco { bits, count } => format!("aruco_{bits}x{bits}_{count}"),
            MarkerFamily::ArucoOriginal => "aruco_original".to_owned(),
            MarkerFamily::AprilTag16h5 => "apriltag_16h5".to_owned(),
            MarkerFamily::AprilTag25h9 => "apriltag_25h9".to_owned(),
            MarkerFamily::AprilTag36h11 => "apriltag_36h11".to_owned(),
            MarkerFamily::Custom(c) => {
                format!(
                    "custom_{}x{}_{}_{:08x}",
                    c.bits, c.bits, c.count, c.fingerprint
                )
            }
        }
    }

    /// Parses a configuration name (see [`MarkerFamily::config_name`]) of a predefined family;
    /// a custom dictionary is named by the application that defines it.
    pub fn from_config_name(name: &str) -> Option<MarkerFamily> {
        MarkerFamily::all()
            .into_iter()
            .find(|f| f.config_name() == name)
    }
}

impl fmt::Display for MarkerFamily {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.config_name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dictionary_sizes_match_opencv_and_apriltag() {
        let check = |name: &str, count: u32, bits: u8| {
            let family = MarkerFamily::from_config_name(name).unwrap();
            assert_eq!(family.marker_count(), count, "{name}");
            assert_eq!(family.bits_per_side(), bits, "{name}");
            assert_eq!(family.config_name(), name);
        };
        check("aruco_4x4_50", 50, 4);
        check("aruco_5x5_100", 100, 5);
        check("aruco_6x6_250", 250, 6);
        check("aruco_7x7_1000", 1000, 7);
        check("aruco_original", 1024, 5);
        check("apriltag_16h5", 30, 4);
        check("apriltag_25h9", 35, 5);
        check("apriltag_36h11", 587, 6);
        assert_eq!(MarkerFamily::all().len(), 20);
    }

    #[test]
    fn aruco_dictionaries_of_one_size_share_codes() {
        let small = MarkerFamily::Aruco { bits: 4, count: 50 };
        let large = MarkerFamily::Aruco {
            bits: 4,
            count: 1000,
        };
        assert_eq!(small.code_set(), large.code_set());
        assert_ne!(small.code_set(), MarkerFamily::AprilTag16h5.code_set());
        assert_ne!(
            MarkerFamily::ArucoOriginal.code_set(),
            MarkerFamily::Aruco {
                bits: 5,
                count: 1000
            }
            .code_set()
        );
        assert_eq!(small.opencv_name(), "DICT_4X4_50");
    }

    #[test]
    fn ids_are_zero_based_within_the_dictionary() {
        let family = MarkerFamily::Aruco { bits: 4, count: 50 };
        assert!(family.contains(0) && family.contains(49));
        assert!(!family.contains(50) && !family.contains(60) && !family.contains(-1));
        assert!(!MarkerFamily::AprilTag36h11.contains(587));
    }
}
