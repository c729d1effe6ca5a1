//! Session files: `<state-dir>/sessions/<session>.json`, written atomically
//! ([`crate::json_dir`]) so a crash mid-write never loses the previous file. A
//! file that cannot be read is kept aside, never overwritten.

use std::path::{Path, PathBuf};

use surgnav_core::session::SessionRecord;

use crate::json_dir::{FileError, JsonDir};

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error(
        "session id {0:?} cannot name a file: use letters, digits, '-', '_' or '.' (not starting with '.')"
    )]
    BadSessionId(String),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a session file: {source}")]
    Parse {
        path: PathBuf,
        source: serde_json::Error,
    },
}

#[derive(Debug, Clone)]
pub struct SessionStore {
    files: JsonDir,
}

impl From<FileError> for StoreError {
    fn from(e: FileError) -> Self {
        StoreError::Io {
            path: e.path,
            source: e.source,
        }
    }
}

impl StoreError {
    /// The file could not be read at all (permissions, a failing disk, a directory in its
    /// place), as opposed to read and found not to be a session record.
    pub fn is_io(&self) -> bool {
        matches!(self, StoreError::Io { source, .. } if source.kind() != std::io::ErrorKind::InvalidData)
    }
}

impl SessionStore {
    /// Session files under `state_dir/sessions` (created on first save).
    pub fn new(state_dir: &Path) -> Self {
        Self {
            files: JsonDir::new(state_dir.join("sessions")),
        }
    }

    pub fn path(&self, session_id: &str) -> Result<PathBuf, StoreError> {
        let safe = !session_id.is_empty()
            && !session_id.starts_with('.')
            && session_id
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
        if !safe {
            return Err(StoreError::BadSessionId(session_id.to_owned()));
        }
        Ok(self.files.file(session_id))
    }

    /// The saved record, or `None` when the session was never saved.
    pub fn load(&self, session_id: &str) -> Result<Option<SessionRecord>, StoreError> {
        let path = self.path(session_id)?;
        let Some(text) = self.files.read(&path)? else {
            return Ok(None);
        };
        serde_json::from_str(&text)
            .map(Some)
            .map_err(|source| StoreError::Parse { path, source })
    }

    /// Whether the session's file, if there is one, can be read from the disk (an I/O error
    /// is refused; a file that reads but is not a session record is not: it is set aside at
    /// start, with an alarm). Checked before the server starts, so that a transient error
    /// (a permission, a failing disk) never makes it set a good file aside and start empty.
    pub fn check_readable(&self, session_id: &str) -> Result<(), StoreError> {
        match self.load(session_id) {
            Err(e) if e.is_io() => Err(e),
            _ => Ok(()),
        }
    }

    /// Moves an unreadable session file aside (`.unreadable-<unix ms>`),
    /// so the next save does not destroy what an operator may recover.
    pub fn set_aside(&self, session_id: &str, unix_ms: u64) -> Result<PathBuf, StoreError> {
        let path = self.path(session_id)?;
        Ok(self.files.set_aside(&path, unix_ms)?)
    }

    /// Keeps a copy of a session's record as it was when its case ended:
    /// `<session>.json.case-<case id or "none">-<unix ms>`, beside its file.
    pub fn archive(&self, record: &SessionRecord, unix_ms: u64) -> Result<PathBuf, StoreError> {
        let path = self.path(&record.session_id)?;
        let case: String = record
            .case
            .as_ref()
            .map_or("none", |c| c.case_id.as_str())
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                    c
                } else {
                    '_'
                }
            })
            .collect();
        let archived = path.with_extension(format!("json.case-{case}-{unix_ms}"));
        self.files.write(&archived, record)?;
        Ok(archived)
    }

    pub fn save(&self, record: &SessionRecord) -> Result<PathBuf, StoreError> {
        let path = self.path(&record.session_id)?;
        self.files.write(&path, record)?;
        Ok(path)
    }
}

#[cfg(test)]
mod tests {
    use std::fs;

    use super::*;

    #[test]
    fn save_then_load_round_trips_and_leaves_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let store = SessionStore::new(dir.path());
        assert!(store.load("or-1").unwrap().is_none());
        let record = SessionRecord::empty("or-1", "Demo");
        let path = store.save(&record).unwrap();
        assert_eq!(store.load("or-1").unwrap(), Some(record));
        assert!(!path.with_extension("json.tmp").exists());
    }

    #[test]
    fn session_ids_that_escape_the_folder_are_refused() {
        let store = SessionStore::new(Path::new("/state"));
        for bad in ["", "../etc", ".hidden", "a/b", "a b"] {
            assert!(
                matches!(store.path(bad), Err(StoreError::BadSessionId(_))),
                "{bad:?}"
            );
        }
    }

    #[test]
    fn a_corrupt_file_is_reported_with_its_path_and_can_be_set_aside() {
        let dir = tempfile::tempdir().unwrap();
        let store = SessionStore::new(dir.path());
        let path = store.path("s").unwrap();
        fs::create_dir_all(path.parent().unwrap()).unwrap();
        fs::write(&path, "{ not json").unwrap();
        let error = store.load("s").unwrap_err().to_string();
        assert!(error.contains("s.json"), "{error}");
        let aside = store.set_aside("s", 42).unwrap();
        assert!(aside.exists() && !path.exists());
        assert_eq!(fs::read_to_string(aside).unwrap(), "{ not json");
    }
}
