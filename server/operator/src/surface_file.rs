//! Files of the offline surface registration: traced points and the start transform.
//!
//! - Traced points (`.csv` or `.txt`): three numbers a line, `x_mm,y_mm,z_mm` in the
//!   patient-reference frame, separated by commas, spaces or tabs. A first line that is not
//!   numeric is a header; `#` starts a comment line; extra leading columns (a time stamp, a
//!   sample number) are allowed when a line has more than three numbers: the last three are
//!   the point.
//! - The start (`.json`): an object with `reference_from_image`, 16 numbers row-major (mm), as
//!   `surgnav register --json` writes; it must be rigid.
//!
//! An error names the file, line and fault.

use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Point3};
use surgnav_core::geometry::{RigidMatrixError, rigid_from_row_major};

#[derive(Debug, thiserror::Error)]
pub enum SurfaceFileError {
    #[error("{}: {error}", path.display())]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{}:{line}: {message}", path.display())]
    Line {
        path: PathBuf,
        line: usize,
        message: String,
    },
    #[error("{}: no traced points", path.display())]
    Empty { path: PathBuf },
    #[error("{}: {message}", path.display())]
    Json { path: PathBuf, message: String },
    #[error("{}: reference_from_image: {source}", path.display())]
    NotRigid {
        path: PathBuf,
        source: RigidMatrixError,
    },
}

fn read(path: &Path) -> Result<String, SurfaceFileError> {
    std::fs::read_to_string(path).map_err(|error| SurfaceFileError::Io {
        path: path.to_owned(),
        error,
    })
}

/// Reads the traced points of `path` (reference frame, mm).
pub fn read_traced_points(path: &Path) -> Result<Vec<Point3<f64>>, SurfaceFileError> {
    parse_traced_points(path, &read(path)?)
}

fn parse_traced_points(path: &Path, text: &str) -> Result<Vec<Point3<f64>>, SurfaceFileError> {
    let mut points = Vec::new();
    let mut seen_data = false;
    for (index, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = line
            .split(|c: char| c == ',' || c.is_whitespace())
            .filter(|f| !f.is_empty())
            .collect();
        let numbers: Result<Vec<f64>, _> = fields.iter().map(|f| f.parse::<f64>()).collect();
        let Ok(numbers) = numbers else {
            if !seen_data {
                seen_data = true; // a header
                continue;
            }
            return Err(SurfaceFileError::Line {
                path: path.to_owned(),
                line: index + 1,
                message: format!("not a list of numbers: `{line}`"),
            });
        };
        seen_data = true;
        if numbers.len() < 3 {
            return Err(SurfaceFileError::Line {
                path: path.to_owned(),
                line: index + 1,
                message: format!("{} numbers, expected x,y,z (mm)", numbers.len()),
            });
        }
        let [x, y, z] = [
            numbers[numbers.len() - 3],
            numbers[numbers.len() - 2],
            numbers[numbers.len() - 1],
        ];
        if !(x.is_finite() && y.is_finite() && z.is_finite()) {
            return Err(SurfaceFileError::Line {
                path: path.to_owned(),
                line: index + 1,
                message: "a coordinate is not finite".into(),
            });
        }
        points.push(Point3::new(x, y, z));
    }
    if points.is_empty() {
        return Err(SurfaceFileError::Empty {
            path: path.to_owned(),
        });
    }
    Ok(points)
}

/// Reads the start `reference_from_image` of a JSON file.
pub fn read_initial(path: &Path) -> Result<Isometry3<f64>, SurfaceFileError> {
    parse_initial(path, &read(path)?)
}

fn parse_initial(path: &Path, text: &str) -> Result<Isometry3<f64>, SurfaceFileError> {
    let json = |message: String| SurfaceFileError::Json {
        path: path.to_owned(),
        message,
    };
    let value: serde_json::Value =
        serde_json::from_str(text).map_err(|e| json(format!("not JSON: {e}")))?;
    let matrix = value
        .get("reference_from_image")
        .and_then(serde_json::Value::as_array)
        .ok_or_else(|| json("no `reference_from_image` array".into()))?;
    let numbers: Option<Vec<f64>> = matrix.iter().map(serde_json::Value::as_f64).collect();
    let numbers = numbers
        .filter(|n| n.len() == 16)
        .ok_or_else(|| json("`reference_from_image` must hold 16 numbers (row-major)".into()))?;
    rigid_from_row_major(&numbers).map_err(|source| SurfaceFileError::NotRigid {
        path: path.to_owned(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn path() -> PathBuf {
        PathBuf::from("traced.csv")
    }

    #[test]
    fn traced_points_skip_header_and_comments_and_take_the_last_three_numbers() {
        let text = "t_s,x_mm,y_mm,z_mm\n# pass 1\n0.0, 1, 2, 3\n0.1 4 5 6\n\n7,8,9\n";
        let points = parse_traced_points(&path(), text).unwrap();
        assert_eq!(
            points,
            vec![
                Point3::new(1.0, 2.0, 3.0),
                Point3::new(4.0, 5.0, 6.0),
                Point3::new(7.0, 8.0, 9.0)
            ]
        );
    }

    #[test]
    fn traced_points_name_the_bad_line() {
        let err = parse_traced_points(&path(), "1,2,3\n4,five,6\n").unwrap_err();
        assert_eq!(
            err.to_string(),
            "traced.csv:2: not a list of numbers: `4,five,6`"
        );
        let err = parse_traced_points(&path(), "1,2\n").unwrap_err();
        assert_eq!(
            err.to_string(),
            "traced.csv:1: 2 numbers, expected x,y,z (mm)"
        );
        let err = parse_traced_points(&path(), "1,2,NaN\n").unwrap_err();
        assert!(
            err.to_string().contains(":1: a coordinate is not finite"),
            "{err}"
        );
        assert!(matches!(
            parse_traced_points(&path(), "x,y,z\n"),
            Err(SurfaceFileError::Empty { .. })
        ));
    }

    #[test]
    fn initial_reads_a_register_report_and_refuses_a_non_rigid_matrix() {
        let ok =
            r#"{"fre_mm": 0.4, "reference_from_image": [1,0,0,10, 0,1,0,20, 0,0,1,30, 0,0,0,1]}"#;
        let pose = parse_initial(&PathBuf::from("reg.json"), ok).unwrap();
        assert_eq!(
            pose.translation.vector,
            nalgebra::Vector3::new(10.0, 20.0, 30.0)
        );
        let scaled = r#"{"reference_from_image": [2,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1]}"#;
        assert!(matches!(
            parse_initial(&PathBuf::from("reg.json"), scaled),
            Err(SurfaceFileError::NotRigid { .. })
        ));
        let short = r#"{"reference_from_image": [1,0,0]}"#;
        assert!(
            parse_initial(&PathBuf::from("reg.json"), short)
                .unwrap_err()
                .to_string()
                .contains("16 numbers")
        );
    }
}
