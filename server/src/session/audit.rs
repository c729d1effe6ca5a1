//! The audit trail of a session: who changed what, when, in order. One JSON object per line in
//! `<state-dir>/sessions/<session>.audit.jsonl`, appended and fsynced before the change is
//! answered, never rewritten; it survives restarts and new cases (a new case is one more
//! entry). Each entry names its actor (the operator, a headset by id, or the server for what
//! a running step concluded), the action in words, and the SHA-256 of the session record
//! before and after, so the trail can be checked against the session files.

use std::fs::OpenOptions;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use surgnav_core::session::SessionRecord;

use crate::json_dir::FileError;

/// Who asked for a change.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind", content = "id")]
pub enum Actor {
    /// The operator's control service (authenticated by the operator token).
    Operator,
    /// A headset, by its device id (its wearer's command).
    Device(String),
    /// An operator at the browser console, by the name they logged in with (with the
    /// operator token).
    Console(String),
    /// The server itself: a running step's result, a restore at start.
    Server,
}

impl std::fmt::Display for Actor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Actor::Operator => f.write_str("operator"),
            Actor::Device(id) => write!(f, "headset {id}"),
            Actor::Console(name) => write!(f, "operator {name} (console)"),
            Actor::Server => f.write_str("server"),
        }
    }
}

/// One change.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct AuditEntry {
    /// Position in the trail, from 1.
    pub seq: u64,
    pub unix_ms: u64,
    pub actor: Actor,
    pub action: String,
    /// SHA-256 (hex) of the session record before and after.
    pub before_sha256: String,
    pub after_sha256: String,
}

/// The SHA-256 of a record as the session file serialises it.
pub fn record_digest(record: &SessionRecord) -> String {
    let bytes = serde_json::to_vec(record).unwrap_or_default();
    Sha256::digest(&bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// A session's trail: in memory for a server without a state directory.
#[derive(Debug)]
pub struct AuditLog {
    path: Option<PathBuf>,
    entries: Vec<AuditEntry>,
}

impl AuditLog {
    /// The trail kept at `path` (none: in memory only), read back so far as it is readable.
    pub fn open(path: Option<PathBuf>) -> Result<Self, FileError> {
        let entries = match &path {
            Some(p) => {
                end_torn_line(p)?;
                read(p)?
            }
            None => Vec::new(),
        };
        Ok(Self { path, entries })
    }

    /// A trail kept in memory only.
    pub fn in_memory() -> Self {
        Self {
            path: None,
            entries: Vec::new(),
        }
    }

    /// The record digest after the last entry (empty before the first): every change of the
    /// record is an entry, so it is the digest before the next.
    pub fn last_digest(&self) -> String {
        self.entries
            .last()
            .map(|e| e.after_sha256.clone())
            .unwrap_or_default()
    }

    pub fn entries(&self) -> &[AuditEntry] {
        &self.entries
    }

    /// Appends one entry (written and fsynced before it counts).
    pub fn append(
        &mut self,
        unix_ms: u64,
        actor: Actor,
        action: String,
        before_sha256: String,
        after_sha256: String,
    ) -> Result<(), FileError> {
        let entry = AuditEntry {
            seq: self.entries.last().map_or(1, |e| e.seq + 1),
            unix_ms,
            actor,
            action,
            before_sha256,
            after_sha256,
        };
        if let Some(path) = &self.path {
            let at = |source| FileError {
                path: path.clone(),
                source,
            };
            if let Some(dir) = path.parent() {
                std::fs::create_dir_all(dir).map_err(at)?;
            }
            let mut line = serde_json::to_vec(&entry).unwrap_or_default();
            line.push(b'\n');
            let mut file = OpenOptions::new()
                .create(true)
                .append(true)
                .open(path)
                .map_err(at)?;
            file.write_all(&line).map_err(at)?;
            file.sync_all().map_err(at)?;
        }
        self.entries.push(entry);
        Ok(())
    }
}

/// Ends a line torn by a crash mid-append, so the next entry starts on its own line.
fn end_torn_line(path: &Path) -> Result<(), FileError> {
    let at = |source| FileError {
        path: path.to_owned(),
        source,
    };
    match std::fs::read(path) {
        Ok(bytes) if bytes.last().is_some_and(|b| *b != b'\n') => {
            let mut file = OpenOptions::new().append(true).open(path).map_err(at)?;
            file.write_all(b"\n").map_err(at)?;
            file.sync_all().map_err(at)
        }
        Ok(_) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(at(e)),
    }
}

/// The entries of a trail file (a torn last line, from a crash mid-append, is skipped).
fn read(path: &Path) -> Result<Vec<AuditEntry>, FileError> {
    let file = match std::fs::File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(source) => {
            return Err(FileError {
                path: path.to_owned(),
                source,
            });
        }
    };
    let mut entries = Vec::new();
    for line in BufReader::new(file).lines() {
        let line = line.map_err(|source| FileError {
            path: path.to_owned(),
            source,
        })?;
        if let Ok(entry) = serde_json::from_str::<AuditEntry>(&line) {
            entries.push(entry);
        }
    }
    Ok(entries)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn entries_are_appended_in_order_and_read_back_after_a_restart() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.audit.jsonl");
        let mut log = AuditLog::open(Some(path.clone())).unwrap();
        log.append(
            1,
            Actor::Operator,
            "accept registration reg-3".into(),
            "a".into(),
            "b".into(),
        )
        .unwrap();
        log.append(
            2,
            Actor::Device("hl2-a".into()),
            "capture nasion".into(),
            "b".into(),
            "c".into(),
        )
        .unwrap();
        // A crash mid-append leaves a torn line: it is skipped, the rest reads.
        std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .unwrap()
            .write_all(b"{\"seq\":3,\"unix")
            .unwrap();
        let mut again = AuditLog::open(Some(path.clone())).unwrap();
        assert_eq!(again.entries(), log.entries());
        assert_eq!(again.entries()[1].seq, 2);
        assert_eq!(again.entries()[1].actor, Actor::Device("hl2-a".into()));
        again
            .append(3, Actor::Server, "restored".into(), "c".into(), "c".into())
            .unwrap();
        assert_eq!(AuditLog::open(Some(path)).unwrap().entries().len(), 3);
    }
}
