//! Landmarks read from a separate file, as exported by planning software.
//!
//! Two formats, chosen by extension:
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
    let slicer = match extension.as_deref() {
        Some("fcsv") => true,
        Some("csv") => false,
        _ => return Err(LandmarksFileError::UnsupportedFormat),
    };
    let text = std::fs::read_to_string(path).map_err(LandmarksFileError::Io)?;
    let mut reader = Reader {
        path,
        diagnostics: Vec::new(),
    };
    let landmarks = if slicer {
        reader.slicer(&text)
    } else {
        reader.csv(&text, csv_convention)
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
