//! Landmarks read from a separate file, as exported by planning software.
//!
//! Three formats, chosen by extension:
//! - `.mrk.json`: 3D Slicer Markups JSON (schema v1): the control points of every markup, with
//!   each markup's `coordinateSystem` (LPS or RAS; Slicer writes LPS by default) and
//!   `coordinateUnits` (must be `mm` when present). Labels are the names.
//! - `.fcsv`: 3D Slicer Markups fiducial CSV. The `# CoordinateSystem = LPS|RAS` header (also
//!   the legacy numeric `1`|`0`) gives the convention; without it Slicer's default, RAS, applies.
//!   The `# columns = ...` header, when present, locates the `label`, `x`, `y`, `z` columns;
//!   otherwise Slicer's default column order (`id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,...`).
//! - `.csv`: a header `name,x_mm,y_mm,z_mm`, then one landmark per line, written in the
//!   configuration's `coordinates` convention.
//!
//! Lines starting with `#` and blank lines are skipped (except the `.fcsv` headers above). Names
//! must be unique. Problems are located at the file's own line and column.

use std::path::Path;

use nalgebra::Point3;

use crate::diagnostic::Diagnostic;
use crate::mesh::Convention;

/// A landmark read from a file, already converted to LPS.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct FileLandmark {
    pub(crate) name: String,
    pub(crate) position_mm: Point3<f64>,
}

/// Why a landmarks file could not be used.
#[derive(Debug)]
pub(crate) enum LandmarksFileError {
    /// The extension is neither `.csv` nor `.fcsv`.
    UnsupportedFormat,
    /// The file could not be read.
    Io(std::io::Error),
    /// The file was read; these lines are wrong.
    Invalid(Vec<Diagnostic>),
}

const SLICER_DEFAULT_COLUMNS: [&str; 4] = ["label", "x", "y", "z"];
const SLICER_DEFAULT_INDICES: [usize; 4] = [11, 1, 2, 3];
const CSV_HEADER: [&str; 4] = ["name", "x_mm", "y_mm", "z_mm"];

/// Reads `path`; `.csv` coordinates are in `csv_convention`.
pub(crate) fn read(
    path: &Path,
    csv_convention: Convention,
) -> Result<Vec<FileLandmark>, LandmarksFileError> {
    let extension = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    let is_markups_json = path
        .file_name()
        .and_then(|n| n.to_str())
        .is_some_and(|n| n.to_ascii_lowercase().ends_with(".mrk.json"));
    #[derive(PartialEq)]
    enum Format {
        SlicerCsv,
        SlicerJson,
        Csv,
    }
    let format = match extension.as_deref() {
        _ if is_markups_json => Format::SlicerJson,
        Some("fcsv") => Format::SlicerCsv,
        Some("csv") => Format::Csv,
        _ => return Err(LandmarksFileError::UnsupportedFormat),
    };
    let text = std::fs::read_to_string(path).map_err(LandmarksFileError::Io)?;
    let mut reader = Reader {
        path,
        diagnostics: Vec::new(),
    };
    let landmarks = match format {
        Format::SlicerCsv => reader.slicer(&text),
        Format::SlicerJson => reader.markups_json(&text),
        Format::Csv => reader.csv(&text, csv_convention),
    };
    reader.check_unique(&landmarks);
    if reader.diagnostics.is_empty() {
        Ok(landmarks.into_iter().map(|(l, _)| l).collect())
    } else {
        Err(LandmarksFileError::Invalid(reader.diagnostics))
    }
}

struct Reader<'a> {
    path: &'a Path,
    diagnostics: Vec<Diagnostic>,
}

/// A field of a comma-separated line, with its 1-based column.
struct Field<'l> {
    text: &'l str,
    column: usize,
}

fn split_fields(line: &str) -> Vec<Field<'_>> {
    let mut column = 1;
    line.split(',')
        .map(|raw| {
            let leading = raw.len() - raw.trim_start().len();
            let field = Field {
                text: raw.trim(),
                column: column + raw.get(..leading).map_or(0, |s| s.chars().count()),
            };
            column += raw.chars().count() + 1;
            field
        })
        .collect()
}

impl Reader<'_> {
    /// 3D Slicer Markups JSON. Positions are located by the line of their
    /// control point's `"position"` key when errors need a place.
    fn markups_json(&mut self, text: &str) -> Vec<(FileLandmark, usize)> {
        let document: serde_json::Value = match serde_json::from_str(text) {
            Ok(document) => document,
            Err(e) => {
                self.error(e.line(), e.column(), format!("not valid JSON: {e}"));
                return Vec::new();
            }
        };
        let Some(markups) = document.get("markups").and_then(|m| m.as_array()) else {
            self.error(1, 1, "no `markups` array: not a 3D Slicer markups file");
            return Vec::new();
        };
        // Lines of the `"position"` keys, in order, for locating problems.
        let mut position_lines = text
            .lines()
            .enumerate()
            .filter(|(_, l)| l.contains("\"position\""))
            .map(|(i, _)| i + 1);
        let mut landmarks = Vec::new();
        for (m, markup) in markups.iter().enumerate() {
            let convention = match markup.get("coordinateSystem").and_then(|c| c.as_str()) {
                None | Some("LPS") => Convention::Lps,
                Some("RAS") => Convention::Ras,
                Some(other) => {
                    self.error(
                        1,
                        1,
                        format!(
                            "markups[{m}]: unknown coordinateSystem `{other}`, expected LPS or RAS"
                        ),
                    );
                    continue;
                }
            };
            if let Some(units) = markup.get("coordinateUnits").and_then(|u| u.as_str())
                && units != "mm"
            {
                self.error(
                    1,
                    1,
                    format!("markups[{m}]: coordinateUnits `{units}`, expected mm"),
                );
                continue;
            }
            let points = markup
                .get("controlPoints")
                .and_then(|p| p.as_array())
                .cloned()
                .unwrap_or_default();
            for (p, point) in points.iter().enumerate() {
                let line = position_lines.next().unwrap_or(1);
                let label = point
                    .get("label")
                    .and_then(|l| l.as_str())
                    .map_or_else(|| format!("markups[{m}].controlPoints[{p}]"), str::to_owned);
                let position: Option<Vec<f64>> = point
                    .get("position")
                    .and_then(|v| v.as_array())
                    .map(|a| a.iter().filter_map(serde_json::Value::as_f64).collect());
                match position.as_deref() {
                    Some(&[x, y, z]) if [x, y, z].iter().all(|v| v.is_finite()) => {
                        landmarks.push((
                            FileLandmark {
                                name: label,
                                position_mm: convention.to_lps(Point3::new(x, y, z)),
                            },
                            line,
                        ))
                    }
                    _ => self.error(
                        line,
                        1,
                        format!("`{label}`: position must be 3 finite numbers"),
                    ),
                }
            }
        }
        landmarks
    }

    fn error(&mut self, line: usize, column: usize, message: impl Into<String>) {
        self.diagnostics.push(Diagnostic {
            file: self.path.to_owned(),
            line,
            column,
            key_path: String::new(),
            message: message.into(),
        });
    }

    fn slicer(&mut self, text: &str) -> Vec<(FileLandmark, usize)> {
        let mut convention = Convention::Ras;
        let mut indices = SLICER_DEFAULT_INDICES;
        let mut landmarks = Vec::new();
        for (number, line) in text.lines().enumerate().map(|(i, l)| (i + 1, l)) {
            if let Some(comment) = line.strip_prefix('#') {
                let Some((key, value)) = comment.split_once('=') else {
                    continue;
                };
                match key.trim() {
                    "CoordinateSystem" => match value.trim() {
                        "LPS" | "1" => convention = Convention::Lps,
                        "RAS" | "0" => convention = Convention::Ras,
                        other => self.error(
                            number,
                            1,
                            format!("unknown CoordinateSystem `{other}`, expected LPS or RAS"),
                        ),
                    },
                    "columns" => {
                        let names: Vec<&str> = value.split(',').map(str::trim).collect();
                        for (slot, wanted) in SLICER_DEFAULT_COLUMNS.iter().enumerate() {
                            match names.iter().position(|n| n == wanted) {
                                Some(i) => indices[slot] = i,
                                None => self.error(
                                    number,
                                    1,
                                    format!("columns header has no `{wanted}` column"),
                                ),
                            }
                        }
                    }
                    _ => {}
                }
                continue;
            }
            if line.trim().is_empty() {
                continue;
            }
            let fields = split_fields(line);
            let [name, x, y, z] = indices.map(|i| fields.get(i));
            let (Some(name), Some(x), Some(y), Some(z)) = (name, x, y, z) else {
                self.error(
                    number,
                    1,
                    format!(
                        "expected at least {} fields",
                        indices.iter().max().map_or(0, |m| m + 1)
                    ),
                );
                continue;
            };
            if let Some(position) = self.point(number, [x, y, z]) {
                landmarks.push((
                    FileLandmark {
                        name: name.text.to_owned(),
                        position_mm: convention.to_lps(position),
                    },
                    number,
                ));
            }
        }
        landmarks
    }

    fn csv(&mut self, text: &str, convention: Convention) -> Vec<(FileLandmark, usize)> {
        let mut landmarks = Vec::new();
        let mut seen_header = false;
        for (number, line) in text.lines().enumerate().map(|(i, l)| (i + 1, l)) {
            if line.starts_with('#') || line.trim().is_empty() {
                continue;
            }
            let fields = split_fields(line);
            if !seen_header {
                seen_header = true;
                let names: Vec<&str> = fields.iter().map(|f| f.text).collect();
                if names != CSV_HEADER {
                    self.error(
                        number,
                        1,
                        format!("expected the header `{}`", CSV_HEADER.join(",")),
                    );
                    return landmarks;
                }
                continue;
            }
            if fields.len() != CSV_HEADER.len() {
                self.error(
                    number,
                    1,
                    format!(
                        "expected 4 fields (name,x_mm,y_mm,z_mm), found {}",
                        fields.len()
                    ),
                );
                continue;
            }
            let position = self.point(number, [&fields[1], &fields[2], &fields[3]]);
            if fields[0].text.is_empty() {
                self.error(number, fields[0].column, "landmark name must not be empty");
            } else if let Some(position) = position {
                landmarks.push((
                    FileLandmark {
                        name: fields[0].text.to_owned(),
                        position_mm: convention.to_lps(position),
                    },
                    number,
                ));
            }
        }
        if !seen_header {
            self.error(
                1,
                1,
                format!(
                    "empty landmarks file; expected the header `{}`",
                    CSV_HEADER.join(",")
                ),
            );
        }
        landmarks
    }

    fn point(&mut self, line: usize, fields: [&Field<'_>; 3]) -> Option<Point3<f64>> {
        let [x, y, z] = fields.map(|field| match field.text.parse::<f64>() {
            Ok(v) if v.is_finite() => Some(v),
            _ => {
                self.error(
                    line,
                    field.column,
                    format!("expected a finite coordinate in mm, got `{}`", field.text),
                );
                None
            }
        });
        Some(Point3::new(x?, y?, z?))
    }

    fn check_unique(&mut self, landmarks: &[(FileLandmark, usize)]) {
        for (i, (landmark, line)) in landmarks.iter().enumerate() {
            if let Some((_, first)) = landmarks[..i].iter().find(|(l, _)| l.name == landmark.name) {
                self.error(
                    *line,
                    1,
                    format!(
                        "duplicate landmark name `{}` (first on line {first})",
                        landmark.name
                    ),
                );
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn read_text(name: &str, text: &str) -> Result<Vec<FileLandmark>, LandmarksFileError> {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(name);
        std::fs::write(&path, text).unwrap();
        read(&path, Convention::Lps)
    }

    #[test]
    fn reads_slicer_fcsv_and_converts_ras_to_lps() {
        let text = "# Markups fiducial file version = 4.11\n# CoordinateSystem = RAS\n\
                    # columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n\
                    vtkMRMLMarkupsFiducialNode_0,1.5,-2,3,0,0,0,1,1,1,0,nasion,,\n";
        let landmarks = read_text("a.fcsv", text).unwrap();
        assert_eq!(landmarks.len(), 1);
        assert_eq!(landmarks[0].name, "nasion");
        assert_eq!(landmarks[0].position_mm, Point3::new(-1.5, 2.0, 3.0));
    }

    const MARKUPS_JSON: &str = r#"{
    "@schema": "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/Schema/markups-schema-v1.0.3.json#",
    "markups": [
        {
            "type": "Fiducial",
            "coordinateSystem": "RAS",
            "coordinateUnits": "mm",
            "controlPoints": [
                { "id": "1", "label": "nasion", "position": [1.5, -2.0, 3.0] },
                { "id": "2", "label": "inion", "position": [0.0, 180.0, 10.0] }
            ]
        }
    ]
}"#;

    #[test]
    fn reads_slicer_markups_json_and_converts_ras_to_lps() {
        let landmarks = read_text("points.mrk.json", MARKUPS_JSON).unwrap();
        let names: Vec<&str> = landmarks.iter().map(|l| l.name.as_str()).collect();
        assert_eq!(names, ["nasion", "inion"]);
        assert_eq!(landmarks[0].position_mm, Point3::new(-1.5, 2.0, 3.0));
        assert_eq!(landmarks[1].position_mm, Point3::new(0.0, -180.0, 10.0));
    }

    #[test]
    fn locates_a_bad_markups_position_at_its_line() {
        let text = MARKUPS_JSON.replace("[0.0, 180.0, 10.0]", "[0.0, 180.0]");
        let Err(LandmarksFileError::Invalid(diagnostics)) = read_text("p.mrk.json", &text) else {
            panic!("expected invalid");
        };
        assert_eq!(diagnostics[0].line, 10);
        assert!(
            diagnostics[0].message.contains("`inion`"),
            "{}",
            diagnostics[0].message
        );
    }

    #[test]
    fn rejects_markups_in_other_units() {
        let text = MARKUPS_JSON.replace("\"mm\"", "\"um\"");
        let Err(LandmarksFileError::Invalid(diagnostics)) = read_text("p.mrk.json", &text) else {
            panic!("expected invalid");
        };
        assert!(diagnostics[0].message.contains("expected mm"));
    }

    #[test]
    fn reads_csv_in_the_configured_convention() {
        let landmarks = read_text("a.csv", "# comment\nname,x_mm,y_mm,z_mm\nA, 1, 2, 3\n").unwrap();
        assert_eq!(landmarks[0].position_mm, Point3::new(1.0, 2.0, 3.0));
    }

    #[test]
    fn locates_a_bad_coordinate_at_its_line_and_column() {
        let Err(LandmarksFileError::Invalid(diagnostics)) =
            read_text("a.csv", "name,x_mm,y_mm,z_mm\nA,1,2,3\nB,1,zz,3\n")
        else {
            panic!("expected invalid");
        };
        assert_eq!((diagnostics[0].line, diagnostics[0].column), (3, 5));
        assert!(diagnostics[0].message.contains("`zz`"));
    }

    #[test]
    fn rejects_duplicate_names_in_a_file() {
        let Err(LandmarksFileError::Invalid(diagnostics)) =
            read_text("a.csv", "name,x_mm,y_mm,z_mm\nA,1,2,3\nA,4,5,6\n")
        else {
            panic!("expected invalid");
        };
        assert_eq!(diagnostics[0].line, 3);
        assert!(
            diagnostics[0]
                .message
                .contains("duplicate landmark name `A`")
        );
    }
}
