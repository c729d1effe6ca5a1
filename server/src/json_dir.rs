//! One folder of JSON records, the server's only way to keep state on disk (session files,
//! device files). A write is atomic ([`crate::state_dir::write_atomic`]: a uniquely named
//! temporary beside the target, fsync, rename, fsync of the folder), so a crash mid-write
//! leaves the previous file whole, and readable by the server's user only. A file that cannot be read is set aside
//! under a new name (`<file>.unreadable-<unix ms>`), never overwritten. What a record must
//! hold is the caller's to check.

use std::fs;
use std::io;
use std::path::{Path, PathBuf};

use serde::Serialize;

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

    /// The file's text, or `None` when there is no such file.
    pub fn read(&self, path: &Path) -> Result<Option<String>, FileError> {
        match fs::read_to_string(path) {
            Ok(text) => Ok(Some(text)),
            Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(None),
            Err(source) => Err(FileError {
                path: path.to_owned(),
                source,
            }),
        }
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

    /// Writes `record` as pretty JSON to `path`, atomically.
    pub fn write<T: Serialize>(&self, path: &Path, record: &T) -> Result<(), FileError> {
        fs::create_dir_all(&self.dir).map_err(at(&self.dir))?;
        let text = serde_json::to_string_pretty(record).map_err(|e| FileError {
            path: path.to_owned(),
            source: io::Error::new(io::ErrorKind::InvalidData, e),
        })?;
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
}
