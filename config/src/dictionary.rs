//! A lab's own ArUco dictionary, read from the file OpenCV writes for one
//! (`cv::aruco::Dictionary` saved with `FileStorage`: `nmarkers`, `markersize`,
//! `maxCorrectionBits`, then `marker_<i>: "0110…"`, one bit per cell, rows from the top).
//!
//! The codes themselves travel with the application (the detector and the marker sheet need
//! them); the markers name the dictionary through a [`MarkerFamily::Custom`] that carries its
//! size, count and a fingerprint of its codes, so that two files with the same codes are one
//! family and two different files never are.

use crate::family::{CustomFamily, MarkerFamily};

/// Smallest and largest data bits per side read (a 3x3 code has too few bits to be told from
/// noise; 8x8 is the most a code of one `u64` holds).
pub const CUSTOM_BITS: std::ops::RangeInclusive<u8> = 3..=8;

/// The most markers read from one file.
pub const CUSTOM_MAX_MARKERS: usize = 4096;

/// A custom dictionary: its codes, each `bits × bits` cells, row-major from the top-left, the
/// most significant of the code's low `bits²` bits first; a set bit is a white cell.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CustomDictionary {
    /// Name markers refer to it by.
    pub name: String,
    /// Data bits per side.
    pub bits: u8,
    /// Bit errors the detector may correct (OpenCV's `maxCorrectionBits`).
    pub max_correction_bits: u8,
    /// Code of marker `i` at index `i`.
    pub codes: Vec<u64>,
}

impl CustomDictionary {
    /// The dictionary of `family` among `dictionaries`, if it is a custom family they hold.
    pub fn of(
        dictionaries: &[CustomDictionary],
        family: MarkerFamily,
    ) -> Option<&CustomDictionary> {
        match family {
            MarkerFamily::Custom(_) => dictionaries.iter().find(|d| d.family() == family),
            _ => None,
        }
    }

    /// The family its markers belong to.
    pub fn family(&self) -> MarkerFamily {
        MarkerFamily::Custom(CustomFamily {
            bits: self.bits,
            count: u16::try_from(self.codes.len()).unwrap_or(u16::MAX),
            fingerprint: fingerprint(self.bits, &self.codes),
        })
    }

    /// Whether the cell at `row`, `col` (from the top-left, data cells only) of marker `id`
    /// is white.
    pub fn is_white(&self, id: u32, row: u8, col: u8) -> bool {
        let Some(&code) = self.codes.get(id as usize) else {
            return false;
        };
        let n = u32::from(self.bits);
        let index = u32::from(row) * n + u32::from(col);
        index < n * n && code >> (n * n - 1 - index) & 1 == 1
    }

    /// Parses OpenCV's dictionary file. Errors name the line and what is wrong with it.
    pub fn from_opencv_yaml(name: &str, text: &str) -> Result<Self, String> {
        let mut count: Option<usize> = None;
        let mut bits: Option<u8> = None;
        let mut max_correction_bits: Option<u8> = None;
        let mut codes: Vec<Option<u64>> = Vec::new();
        for (number, line) in text.lines().enumerate() {
            let number = number + 1;
            let line = line.trim();
            if line.is_empty() || line.starts_with('%') || line.starts_with('#') || line == "---" {
                continue;
            }
            let Some((key, value)) = line.split_once(':') else {
                return Err(format!(
                    "line {number}: expected `key: value`, found {line:?}"
                ));
            };
            let (key, value) = (key.trim(), value.trim());
            let integer = |what: &str| {
                value.parse::<u64>().map_err(|_| {
                    format!("line {number}: {what} must be a whole number, found {value:?}")
                })
            };
            match key {
                "nmarkers" => {
                    let n = integer("nmarkers")?;
                    if n == 0 || n > CUSTOM_MAX_MARKERS as u64 {
                        return Err(format!(
                            "line {number}: nmarkers is {n}; a dictionary has 1 to {CUSTOM_MAX_MARKERS} markers"
                        ));
                    }
                    count = Some(n as usize);
                    codes = vec![None; n as usize];
                }
                "markersize" => {
                    let n = integer("markersize")?;
                    match u8::try_from(n).ok().filter(|n| CUSTOM_BITS.contains(n)) {
                        Some(n) => bits = Some(n),
                        None => {
                            return Err(format!(
                                "line {number}: markersize is {n}; {}..={} bits per side are read",
                                CUSTOM_BITS.start(),
                                CUSTOM_BITS.end()
                            ));
                        }
                    }
                }
                "maxCorrectionBits" => {
                    max_correction_bits =
                        Some(u8::try_from(integer("maxCorrectionBits")?).map_err(|_| {
                            format!("line {number}: maxCorrectionBits is too large")
                        })?);
                }
                key if key.starts_with("marker_") => {
                    let (Some(count), Some(bits)) = (count, bits) else {
                        return Err(format!(
                            "line {number}: {key} comes before nmarkers and markersize"
                        ));
                    };
                    let index: usize = key["marker_".len()..]
                        .parse()
                        .map_err(|_| format!("line {number}: {key:?} is not marker_<number>"))?;
                    if index >= count {
                        return Err(format!(
                            "line {number}: {key} is past nmarkers ({count}); markers are numbered from 0"
                        ));
                    }
                    let cells = value.trim_matches('"');
                    let want = usize::from(bits) * usize::from(bits);
                    if cells.len() != want || !cells.bytes().all(|b| b == b'0' || b == b'1') {
                        return Err(format!(
                            "line {number}: {key} must be {want} characters of 0 and 1 \
                             ({bits}x{bits} cells), found {value:?}"
                        ));
                    }
                    let code = cells
                        .bytes()
                        .fold(0u64, |code, b| code << 1 | u64::from(b == b'1'));
                    if codes[index].replace(code).is_some() {
                        return Err(format!("line {number}: {key} is given twice"));
                    }
                }
                other => {
                    return Err(format!(
                        "line {number}: unknown key {other:?} (a dictionary file has nmarkers, \
                         markersize, maxCorrectionBits and marker_<i>)"
                    ));
                }
            }
        }
        let (Some(count), Some(bits)) = (count, bits) else {
            return Err("the file has no nmarkers or no markersize".to_owned());
        };
        let mut read = Vec::with_capacity(count);
        for (i, code) in codes.into_iter().enumerate() {
            read.push(code.ok_or_else(|| format!("marker_{i} is missing (nmarkers is {count})"))?);
        }
        let mut dictionary = CustomDictionary {
            name: name.to_owned(),
            bits,
            max_correction_bits: 0,
            codes: read,
        };
        let distance = dictionary.minimum_distance()?;
        // What the codes' distance allows: a marker read with this many bits wrong is still
        // nearer its own code than any other, as OpenCV sets it for its own dictionaries.
        let capacity = u8::try_from((distance.saturating_sub(1)) / 2).unwrap_or(u8::MAX);
        dictionary.max_correction_bits = match max_correction_bits {
            Some(given) if given > capacity => {
                return Err(format!(
                    "maxCorrectionBits is {given}, and the codes' smallest distance ({distance} bits) \
                     lets at most {capacity} bits be corrected without reading one marker as another"
                ));
            }
            Some(given) => given,
            None => capacity,
        };
        Ok(dictionary)
    }

    /// The fewest bits in which any code differs from another code or from a turn of itself or
    /// of another. Every code must differ from every other in each of its four turns: a marker
    /// that reads as another when turned would be reported under the wrong id.
    fn minimum_distance(&self) -> Result<u32, String> {
        let turns: Vec<[u64; 4]> = self.codes.iter().map(|&c| turns(self.bits, c)).collect();
        let mut minimum = u32::from(self.bits).pow(2);
        for (i, a) in self.codes.iter().enumerate() {
            for (j, b) in turns.iter().enumerate().skip(i) {
                let same = if i == j { &b[1..] } else { &b[..] };
                for t in same {
                    minimum = minimum.min((a ^ t).count_ones());
                }
                if let Some(turn) = same.iter().position(|t| t == a) {
                    let quarter = if i == j { turn + 1 } else { turn };
                    return Err(if i == j {
                        format!(
                            "marker_{i} reads the same turned by {} degrees: its orientation cannot be told",
                            quarter * 90
                        )
                    } else {
                        format!(
                            "marker_{i} is marker_{j} turned by {} degrees: the two cannot be told apart",
                            quarter * 90
                        )
                    });
                }
            }
        }
        Ok(minimum)
    }
}

/// A code and its turns by 90, 180 and 270 degrees (clockwise).
fn turns(bits: u8, code: u64) -> [u64; 4] {
    let n = u32::from(bits);
    let cell = |c: u64, r: u32, k: u32| c >> (n * n - 1 - (r * n + k)) & 1;
    let turn = |c: u64| {
        let mut out = 0u64;
        for r in 0..n {
            for k in 0..n {
                // The turned code's cell (r, k) is the original's (n-1-k, r).
                out = out << 1 | cell(c, n - 1 - k, r);
            }
        }
        out
    };
    let a = turn(code);
    let b = turn(a);
    [code, a, b, turn(b)]
}

/// FNV-1a over the size and the codes: stable across runs and builds, so a family named in a
/// saved session still names the same dictionary.
fn fingerprint(bits: u8, codes: &[u64]) -> u32 {
    let mut hash: u32 = 0x811c_9dc5;
    let mut eat = |byte: u8| {
        hash ^= u32::from(byte);
        hash = hash.wrapping_mul(0x0100_0193);
    };
    eat(bits);
    for code in codes {
        code.to_le_bytes().into_iter().for_each(&mut eat);
    }
    hash
}

#[cfg(test)]
mod tests {
    use super::*;

    const SMALL: &str = "%YAML:1.0\nnmarkers: 2\nmarkersize: 3\nmaxCorrectionBits: 1\n\
                         marker_0: \"110000000\"\nmarker_1: \"000001101\"\n";

    #[test]
    fn opencv_s_file_reads_with_its_cells_in_order() {
        let d = CustomDictionary::from_opencv_yaml("lab", SMALL).unwrap();
        assert_eq!((d.bits, d.max_correction_bits, d.codes.len()), (3, 1, 2));
        assert!(d.is_white(0, 0, 0) && d.is_white(0, 0, 1) && !d.is_white(0, 0, 2));
        assert!(d.is_white(1, 1, 2) && !d.is_white(1, 2, 1));
        let family = d.family();
        assert_eq!((family.bits_per_side(), family.marker_count()), (3, 2));
        assert!(family.contains(1) && !family.contains(2));
    }

    #[test]
    fn the_family_is_the_codes_not_the_name() {
        let a = CustomDictionary::from_opencv_yaml("a", SMALL).unwrap();
        let b = CustomDictionary::from_opencv_yaml("b", SMALL).unwrap();
        assert_eq!(a.family(), b.family());
        let other = SMALL.replace("000001101", "000001110");
        let c = CustomDictionary::from_opencv_yaml("c", &other).unwrap();
        assert_ne!(a.family(), c.family());
    }

    #[test]
    fn bad_files_say_which_line_is_wrong() {
        let error = |text: &str| CustomDictionary::from_opencv_yaml("x", text).unwrap_err();
        assert!(
            error(&SMALL.replace("110000000", "11000000")).contains("line 5: marker_0 must be 9")
        );
        assert!(error(&SMALL.replace("marker_1", "marker_7")).contains("past nmarkers"));
        assert!(
            error(&SMALL.replace("marker_1: \"000001101\"\n", "")).contains("marker_1 is missing")
        );
        assert!(
            error(&SMALL.replace("markersize: 3", "markersize: 12")).contains("markersize is 12")
        );
        assert!(error("nmarkers: 1\nmarker_0: \"1\"").contains("before nmarkers and markersize"));
        assert!(error(&SMALL.replace("nmarkers", "count")).contains("unknown key \"count\""));
    }

    #[test]
    fn the_correction_defaults_to_what_the_codes_distance_allows_and_may_not_exceed_it() {
        let tutorial = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../tests/data/real-photos/opencv-aruco-tutorial/tutorial_dict.yml"
        ))
        .unwrap();
        // OpenCV's tutorial dictionary: 35 codes at least 14 bits apart, turns included.
        let d = CustomDictionary::from_opencv_yaml("tutorial", &tutorial).unwrap();
        assert_eq!((d.codes.len(), d.max_correction_bits), (35, 6));
        let given = tutorial.replace("markersize: 6", "markersize: 6\nmaxCorrectionBits: 2");
        let d = CustomDictionary::from_opencv_yaml("tutorial", &given).unwrap();
        assert_eq!(d.max_correction_bits, 2);
        let e = CustomDictionary::from_opencv_yaml(
            "tutorial",
            &tutorial.replace("markersize: 6", "markersize: 6\nmaxCorrectionBits: 7"),
        )
        .unwrap_err();
        assert!(
            e.contains("smallest distance (14 bits) lets at most 6"),
            "{e}"
        );
    }

    #[test]
    fn codes_that_are_turns_of_each_other_are_refused() {
        // 110/000/000 turned by 90 degrees clockwise is 001/001/000.
        let turned = SMALL.replace("000001101", "001001000");
        let e = CustomDictionary::from_opencv_yaml("x", &turned).unwrap_err();
        assert!(
            e.contains("marker_0 is marker_1 turned by 270 degrees"),
            "{e}"
        );
        let symmetric = SMALL.replace("000001101", "010111010");
        let e = CustomDictionary::from_opencv_yaml("x", &symmetric).unwrap_err();
        assert!(e.contains("marker_1 reads the same turned by 90"), "{e}");
    }
}
