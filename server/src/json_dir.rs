//! One folder of JSON records, the server's only way to keep state on disk (session files,
//! device files). A write is atomic ([`crate::state_dir::write_atomic`]: a uniquely named
//! temporary beside the target, fsync, rename, fsync of the folder), so a crash mid-write
//! leaves the previous file whole, and readable by the server's user only. A file that cannot be read is set aside
//! under a new name (`<file>.unreadable-<unix ms>`), never overwritten. What a record must
//! hold is the caller's to check.
//!
//! Every record is written inside a checksum envelope, `{"sha256": HEX, "record": RECORD}`:
//! the SHA-256 of the record's canonical form (its JSON value written compactly), so a file
//! changed on disk, by a failing disk or a hand, reads as damaged instead of as a different
//! clinical state. A file without the envelope (written before records carried one) is read
//! as it is; the next write gives it one.

use std::fs;
use std::io;
use std::path::{Path, PathBuf};

use serde::Serialize;
use serde_json::Value;
use sha2::{Digest, Sha256};

use crate::state_dir::{Access, write_atomic};

/// A file operation that failed, with the file.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {source}")]
pub struct FileError {
    pub path: PathBuf,
    pub source: io::Error,
}

fn at(path: &Path) -> impl FnOnce(io::Error) -> FileError + '_ {
    move |source| FileError {
        path: path.to_owned(),
        source,
    }
}

#[derive(Debug, Clone)]
pub struct JsonDir {
    dir: PathBuf,
}

impl JsonDir {
    /// The records under `dir` (created on first write).
    pub fn new(dir: PathBuf) -> Self {
        Self { dir }
    }

    /// The file of the record named `stem` (the caller makes the stem safe).
    pub fn file(&self, stem: &str) -> PathBuf {
        self.dir.join(format!("{stem}.json"))
    }

    /// The record's JSON text, checked against its checksum, or `None` when there is no such
    /// file. A file whose checksum does not match, or a malformed envelope, is an
    /// [`io::ErrorKind::InvalidData`] error naming the file (the caller sets it aside).
    pub fn read(&self, path: &Path) -> Result<Option<String>, FileError> {
        let text = match fs::read_to_string(path) {
            Ok(text) => text,
            Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(None),
            Err(source) => {
                return Err(FileError {
                    path: path.to_owned(),
                    source,
                });
            }
        };
        open_envelope(text).map(Some).map_err(|reason| FileError {
            path: path.to_owned(),
            source: io::Error::new(io::ErrorKind::InvalidData, reason),
        })
    }

    /// Every record file, sorted (none when the folder does not exist yet).
    pub fn files(&self) -> Result<Vec<PathBuf>, FileError> {
        let entries = match fs::read_dir(&self.dir) {
            Ok(entries) => entries,
            Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(Vec::new()),
            Err(source) => {
                return Err(FileError {
                    path: self.dir.clone(),
                    source,
                });
            }
        };
        let mut paths: Vec<PathBuf> = entries
            .filter_map(Result::ok)
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|e| e == "json"))
            .collect();
        paths.sort();
        Ok(paths)
    }

    /// Writes `record` as pretty JSON in its checksum envelope to `path`, atomically.
    pub fn write<T: Serialize>(&self, path: &Path, record: &T) -> Result<(), FileError> {
        fs::create_dir_all(&self.dir).map_err(at(&self.dir))?;
        let invalid = |e: serde_json::Error| FileError {
            path: path.to_owned(),
            source: io::Error::new(io::ErrorKind::InvalidData, e),
        };
        let record = serde_json::to_value(record).map_err(invalid)?;
        let envelope = serde_json::json!({ "sha256": canonical_sha256(&record), "record": record });
        let text = serde_json::to_string_pretty(&envelope).map_err(invalid)?;
        // Records hold clinical data (case ids, landmarks, calibrations): the server's only.
        write_atomic(path, format!("{text}\n").as_bytes(), Access::Private).map_err(at(path))
    }

    /// Moves an unreadable file aside, so the next write does not destroy what an operator
    /// may recover; returns where it went.
    pub fn set_aside(&self, path: &Path, unix_ms: u64) -> Result<PathBuf, FileError> {
        let aside = path.with_extension(format!("json.unreadable-{unix_ms}"));
        fs::rename(path, &aside).map_err(at(path))?;
        Ok(aside)
    }
}

/// The SHA-256 (hex) of `record`'s canonical form: its JSON value written compactly, which
/// is the same however the file was indented.
fn canonical_sha256(record: &Value) -> String {
    let canonical = serde_json::to_vec(record).unwrap_or_default();
    Sha256::digest(&canonical)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// The record inside a file's envelope, checked; a file without an envelope is returned
/// whole. The error says what is wrong with the envelope.
fn open_envelope(text: String) -> Result<String, String> {
    let Ok(Value::Object(mut file)) = serde_json::from_str::<Value>(&text) else {
        // Not a JSON object: the caller's parser says what is wrong, with its position.
        return Ok(text);
    };
    let (sha256, record) = match (file.remove("sha256"), file.remove("record")) {
        (None, None) => return Ok(text),
        (Some(Value::String(sha256)), Some(record)) if file.is_empty() => (sha256, record),
        _ => {
            return Err(
                "not a record envelope: expected exactly {\"sha256\": HEX, \"record\": RECORD}"
                    .to_owned(),
            );
        }
    };
    let actual = canonical_sha256(&record);
    if !actual.eq_ignore_ascii_case(&sha256) {
        return Err(format!(
            "the record does not match its checksum (sha256 {sha256} written, {actual} read): \
             the file was changed or damaged after the server wrote it"
        ));
    }
    serde_json::to_string(&record).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_write_replaces_the_file_whole_and_leaves_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let records = JsonDir::new(dir.path().join("r"));
        let path = records.file("a");
        assert_eq!(records.read(&path).unwrap(), None);
        records.write(&path, &vec![1, 2]).unwrap();
        records.write(&path, &vec![3]).unwrap();
        let text = records.read(&path).unwrap().unwrap();
        assert_eq!(serde_json::from_str::<Vec<i32>>(&text).unwrap(), vec![3]);
        assert_eq!(records.files().unwrap(), vec![path.clone()]);
        let names = fs::read_dir(path.parent().unwrap()).unwrap().count();
        assert_eq!(names, 1, "no temporary left");
    }

    #[test]
    fn a_file_set_aside_keeps_its_bytes_and_leaves_the_name_free() {
        let dir = tempfile::tempdir().unwrap();
        let records = JsonDir::new(dir.path().to_owned());
        let path = records.file("broken");
        fs::write(&path, "{ not json").unwrap();
        let aside = records.set_aside(&path, 7).unwrap();
        assert!(!path.exists());
        assert_eq!(fs::read_to_string(aside).unwrap(), "{ not json");
        assert!(records.files().unwrap().is_empty());
    }

    #[test]
    fn a_record_changed_on_disk_reads_as_damaged_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let records = JsonDir::new(dir.path().to_owned());
        let path = records.file("calibration");
        records
            .write(
                &path,
                &serde_json::json!({ "tip_offset_mm": [1.25, -80.5, 3.0] }),
            )
            .unwrap();
        let text = fs::read_to_string(&path).unwrap();
        assert!(text.contains("\"sha256\""), "{text}");
        fs::write(&path, text.replace("-80.5", "-81.5")).unwrap();
        let error = records.read(&path).unwrap_err();
        assert_eq!(error.source.kind(), io::ErrorKind::InvalidData);
        let message = error.to_string();
        assert!(message.contains("calibration.json"), "{message}");
        assert!(message.contains("does not match its checksum"), "{message}");
    }

    #[test]
    fn the_checksum_ignores_indentation_and_a_legacy_file_reads_whole() {
        let dir = tempfile::tempdir().unwrap();
        let records = JsonDir::new(dir.path().to_owned());
        let path = records.file("r");
        records
            .write(&path, &serde_json::json!({ "a": [1, 2.5], "b": null }))
            .unwrap();
        let compact: Value = serde_json::from_str(&fs::read_to_string(&path).unwrap()).unwrap();
        fs::write(&path, serde_json::to_string(&compact).unwrap()).unwrap();
        let text = records.read(&path).unwrap().unwrap();
        assert_eq!(
            serde_json::from_str::<Value>(&text).unwrap(),
            serde_json::json!({ "a": [1, 2.5], "b": null })
        );
        fs::write(&path, r#"{"a": 3}"#).unwrap();
        assert_eq!(records.read(&path).unwrap().unwrap(), r#"{"a": 3}"#);
        for bad in [
            r#"{"sha256": "00", "a": 1}"#,
            r#"{"sha256": 5, "record": {}}"#,
            r#"{"record": {}}"#,
        ] {
            fs::write(&path, bad).unwrap();
            let error = records.read(&path).unwrap_err().to_string();
            assert!(error.contains("not a record envelope"), "{bad}: {error}");
        }
    }
}
