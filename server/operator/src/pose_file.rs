//! Tracked pose files: one rigid transform per line, as trackers and our
//! own offline tracker write them.
//!
//! - `.csv` (or `.txt`): 16 numbers per line, the row-major 4x4 matrix
//!   (translation in mm), separated by commas, spaces or tabs. A first line
//!   that is not numeric is a header; `#` starts a comment line.
//! - `.jsonl`: one JSON value per line: an array of 16 numbers, an array of
//!   4 rows of 4, or an object holding either under one of the keys
//!   `matrix`, `pose`, `world_from_tool` or `hmd_from_body`. With a body
//!   name given, object lines whose `"body"` differs are skipped (so the
//!   output of `surgnav-server track` can be read directly).
//!
//! Every matrix must be rigid (`geometry::rigid_from_row_major`); an error
//! names the file, line and fault.

use std::path::{Path, PathBuf};

use nalgebra::Isometry3;
use surgnav_core::geometry::{RigidMatrixError, rigid_from_row_major};

/// JSON keys that may hold the matrix of an object line, in lookup order.
const MATRIX_KEYS: [&str; 4] = ["matrix", "pose", "world_from_tool", "hmd_from_body"];

#[derive(Debug, thiserror::Error)]
pub enum PoseFileError {
    /// Not a `source`: the message already says it, and error chains would
    /// print it twice.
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
    #[error("{}:{line}: {source}", path.display())]
    NotRigid {
        path: PathBuf,
        line: usize,
        source: RigidMatrixError,
    },
    #[error("{}: unsupported pose file: expected .csv, .txt or .jsonl", path.display())]
    UnsupportedFormat { path: PathBuf },
    #[error("{}: no poses{}", path.display(), body.as_ref().map(|b| format!(" of body `{b}`")).unwrap_or_default())]
    Empty { path: PathBuf, body: Option<String> },
}

/// Reads every pose of `path` (of `body` only, for JSONL objects that name one).
pub fn read_poses(path: &Path, body: Option<&str>) -> Result<Vec<Isometry3<f64>>, PoseFileError> {
    let text = std::fs::read_to_string(path).map_err(|error| PoseFileError::Io {
        path: path.to_owned(),
        error,
    })?;
    let extension = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    let poses = match extension.as_deref() {
        Some("csv" | "txt") => parse_text(path, &text)?,
        Some("jsonl") => parse_jsonl(path, &text, body)?,
        _ => {
            return Err(PoseFileError::UnsupportedFormat {
                path: path.to_owned(),
            });
        }
    };
    if poses.is_empty() {
        return Err(PoseFileError::Empty {
            path: path.to_owned(),
            body: body.map(str::to_owned),
        });
    }
    Ok(poses)
}

fn line_error(path: &Path, line: usize, message: impl Into<String>) -> PoseFileError {
    PoseFileError::Line {
        path: path.to_owned(),
        line,
        message: message.into(),
    }
}

fn rigid(path: &Path, line: usize, values: &[f64]) -> Result<Isometry3<f64>, PoseFileError> {
    rigid_from_row_major(values).map_err(|source| PoseFileError::NotRigid {
        path: path.to_owned(),
        line,
        source,
    })
}

fn parse_text(path: &Path, text: &str) -> Result<Vec<Isometry3<f64>>, PoseFileError> {
    let mut poses = Vec::new();
    for (index, raw) in text.lines().enumerate() {
        let line = index + 1;
        let content = raw.trim();
        if content.is_empty() || content.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = content
            .split(|c: char| c == ',' || c.is_whitespace())
            .filter(|f| !f.is_empty())
            .collect();
        let numbers: Result<Vec<f64>, _> = fields.iter().map(|f| f.parse::<f64>()).collect();
        match numbers {
            Ok(values) => poses.push(rigid(path, line, &values)?),
            // A leading non-numeric line is a header.
            Err(_) if poses.is_empty() && fields.iter().all(|f| f.parse::<f64>().is_err()) => {}
            Err(_) => {
                let bad = fields
                    .iter()
                    .find(|f| f.parse::<f64>().is_err())
                    .unwrap_or(&"");
                return Err(line_error(path, line, format!("`{bad}` is not a number")));
            }
        }
    }
    Ok(poses)
}

fn parse_jsonl(
    path: &Path,
    text: &str,
    body: Option<&str>,
) -> Result<Vec<Isometry3<f64>>, PoseFileError> {
    let mut poses = Vec::new();
    for (index, raw) in text.lines().enumerate() {
        let line = index + 1;
        if raw.trim().is_empty() {
            continue;
        }
        let value: serde_json::Value = serde_json::from_str(raw)
            .map_err(|e| line_error(path, line, format!("not JSON: {e}")))?;
        let matrix = match &value {
            serde_json::Value::Object(object) => {
                if let (Some(wanted), Some(named)) =
                    (body, object.get("body").and_then(|b| b.as_str()))
                    && wanted != named
                {
                    continue;
                }
                MATRIX_KEYS
                    .iter()
                    .find_map(|k| object.get(*k))
                    .ok_or_else(|| {
                        line_error(
                            path,
                            line,
                            format!("no matrix: expected one of the keys {MATRIX_KEYS:?}"),
                        )
                    })?
            }
            other => other,
        };
        let values = flatten_matrix(matrix).ok_or_else(|| {
            line_error(path, line, "a matrix is 16 numbers, or 4 rows of 4 numbers")
        })?;
        poses.push(rigid(path, line, &values)?);
    }
    Ok(poses)
}

fn flatten_matrix(value: &serde_json::Value) -> Option<Vec<f64>> {
    let items = value.as_array()?;
    if items.iter().all(serde_json::Value::is_array) {
        let rows: Option<Vec<Vec<f64>>> = items.iter().map(flatten_matrix).collect();
        return rows.map(|r| r.concat());
    }
    items.iter().map(serde_json::Value::as_f64).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use surgnav_core::geometry::rigid_to_row_major;

    fn write(name: &str, text: &str) -> (tempfile::TempDir, PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(name);
        std::fs::write(&path, text).unwrap();
        (dir, path)
    }

    fn row(pose: &Isometry3<f64>, separator: &str) -> String {
        rigid_to_row_major(pose)
            .iter()
            .map(f64::to_string)
            .collect::<Vec<_>>()
            .join(separator)
    }

    fn sample() -> Isometry3<f64> {
        Isometry3::new(
            nalgebra::Vector3::new(10.0, -20.0, 300.0),
            nalgebra::Vector3::new(0.1, 0.2, 0.3),
        )
    }

    #[test]
    fn reads_csv_with_a_header_and_comments() {
        let text = format!(
            "m00,m01,...\n# a comment\n{}\n{}\n",
            row(&sample(), ","),
            row(&sample(), " ")
        );
        let (_dir, path) = write("poses.csv", &text);
        let poses = read_poses(&path, None).unwrap();
        assert_eq!(poses.len(), 2);
        assert!((poses[0].translation.vector - sample().translation.vector).norm() < 1e-12);
    }

    #[test]
    fn reads_jsonl_arrays_rows_and_objects_of_one_body() {
        let m = rigid_to_row_major(&sample());
        let rows: Vec<Vec<f64>> = m.chunks(4).map(<[f64]>::to_vec).collect();
        let text = format!(
            "{}\n{}\n{}\n{}\n",
            serde_json::json!(m.to_vec()),
            serde_json::json!(rows),
            serde_json::json!({"body": "pointer", "hmd_from_body": m.to_vec()}),
            serde_json::json!({"body": "reference", "hmd_from_body": m.to_vec()}),
        );
        let (_dir, path) = write("poses.jsonl", &text);
        assert_eq!(read_poses(&path, Some("pointer")).unwrap().len(), 3);
        assert_eq!(read_poses(&path, None).unwrap().len(), 4);
    }

    #[test]
    fn a_non_rigid_matrix_is_refused_with_its_line() {
        let mut m = rigid_to_row_major(&sample());
        m[0] *= 1.1;
        let text = format!(
            "{}\n{}\n",
            row(&sample(), ","),
            m.map(|v| v.to_string()).join(",")
        );
        let (_dir, path) = write("poses.csv", &text);
        let error = read_poses(&path, None).unwrap_err().to_string();
        assert!(error.contains(":2: rotation not orthonormal"), "{error}");
    }

    #[test]
    fn a_short_line_is_refused_with_its_line() {
        let (_dir, path) = write("poses.csv", "1,0,0,0,0,1,0,0,0,0,1,0\n");
        let error = read_poses(&path, None).unwrap_err().to_string();
        assert!(error.contains(":1: expected 16 values, got 12"), "{error}");
    }

    #[test]
    fn a_word_among_numbers_is_named() {
        let text = format!("{}\n1,0,0,x,0,1,0,0,0,0,1,0,0,0,0,1\n", row(&sample(), ","));
        let (_dir, path) = write("poses.csv", &text);
        let error = read_poses(&path, None).unwrap_err().to_string();
        assert!(error.contains(":2: `x` is not a number"), "{error}");
    }

    #[test]
    fn an_empty_selection_is_an_error() {
        let text = format!(
            "{}\n",
            serde_json::json!({"body": "a", "matrix": rigid_to_row_major(&sample()).to_vec()})
        );
        let (_dir, path) = write("poses.jsonl", &text);
        let error = read_poses(&path, Some("b")).unwrap_err().to_string();
        assert!(error.contains("no poses of body `b`"), "{error}");
    }
}
