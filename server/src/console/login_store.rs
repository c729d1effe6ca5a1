//! The console's logins on disk, so that a restarted server (same state directory) knows the
//! logins its open pages hold and they go on without a new login.
//!
//! One record, `<state dir>/console/logins.json`, written through [`JsonDir`]: atomically, in
//! its checksum envelope, readable by the server's user only (0600). It holds what
//! [`Logins::record`] gives: the SHA-256 of each login id (never the id), its operator, its
//! CSRF token and its last use, at most [`super::login::LoginPolicy::max_logins`] of them. A
//! file that cannot be read, fails its checksum or holds a malformed login is set aside and
//! the console starts with no logins (each operator logs in again), saying why in the log; it
//! never stops the server from starting.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, PoisonError};

use tracing::{info, warn};

use super::login::{LoginPolicy, Logins, LoginsRecord};
use crate::json_dir::{FileError, JsonDir};

/// Where one console keeps its logins.
#[derive(Debug)]
pub struct LoginStore {
    files: JsonDir,
    path: PathBuf,
    /// The generation of the logins last written; held while writing, so that writes happen
    /// in the order their records were taken.
    saved: Mutex<Option<u64>>,
}

impl LoginStore {
    /// The logins file of the state directory `state_dir`.
    pub fn new(state_dir: &Path) -> Self {
        let files = JsonDir::new(state_dir.join("console"));
        let path = files.file("logins");
        Self {
            files,
            path,
            saved: Mutex::new(None),
        }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The logins written down, those not expired by `now_ns`; none (with a log line saying
    /// why, the file set aside) when the file cannot be used.
    pub fn load(&self, policy: LoginPolicy, now_ns: i64, now_unix_ms: u64) -> Logins {
        match self.read(policy, now_ns) {
            Ok(Some(logins)) => {
                info!(
                    file = %self.path.display(),
                    logins = logins.len(),
                    "console: logins restored"
                );
                logins
            }
            Ok(None) => Logins::new(policy),
            Err(reason) => {
                let aside = match self.files.set_aside(&self.path, now_unix_ms) {
                    Ok(aside) => format!("set aside as {}", aside.display()),
                    Err(e) => format!("not set aside: {e}"),
                };
                warn!(
                    file = %self.path.display(),
                    "console: no logins restored ({reason}; {aside}): operators log in again"
                );
                Logins::new(policy)
            }
        }
    }

    fn read(&self, policy: LoginPolicy, now_ns: i64) -> Result<Option<Logins>, String> {
        let Some(text) = self.files.read(&self.path).map_err(|e| e.to_string())? else {
            return Ok(None);
        };
        let record: LoginsRecord =
            serde_json::from_str(&text).map_err(|e| format!("{}: {e}", self.path.display()))?;
        Logins::restore(policy, record, now_ns)
            .map(Some)
            .map_err(|e| format!("{}: {e}", self.path.display()))
    }

    /// Writes `logins` down unless what is written is already of their generation.
    pub fn save(&self, logins: &Logins) -> Result<(), FileError> {
        let mut saved = self.saved.lock().unwrap_or_else(PoisonError::into_inner);
        let (generation, record) = logins.record();
        if *saved == Some(generation) {
            return Ok(());
        }
        self.files.write(&self.path, &record)?;
        *saved = Some(generation);
        Ok(())
    }

    /// Whether `logins` has changed since it was last written.
    pub fn due(&self, logins: &Logins) -> bool {
        *self.saved.lock().unwrap_or_else(PoisonError::into_inner) != Some(logins.generation())
    }
}

#[cfg(test)]
mod tests {
    use super::super::login::login_id_sha256;
    use super::super::login::tests::facts;
    use super::*;

    const SECOND_NS: i64 = 1_000_000_000;

    fn policy() -> LoginPolicy {
        LoginPolicy {
            idle_timeout_ns: 100 * SECOND_NS,
            max_logins: 8,
        }
    }

    #[test]
    fn a_login_written_down_is_known_after_a_restart_and_an_expired_one_is_not() {
        let dir = tempfile::tempdir().unwrap();
        let store = LoginStore::new(dir.path());
        let logins = Logins::new(policy());
        let (alice, login) = logins.log_in("alice", true, 0).unwrap();
        let (bob, _) = logins.log_in("bob", true, 0).unwrap();
        logins
            .check(&facts(&alice, None), false, 80 * SECOND_NS)
            .unwrap();
        assert!(store.due(&logins));
        store.save(&logins).unwrap();
        assert!(!store.due(&logins));

        // A new server on the same state directory, 30 s later.
        let restarted = LoginStore::new(dir.path()).load(policy(), 110 * SECOND_NS, 0);
        let again = restarted
            .check(&facts(&alice, Some(&login.csrf)), true, 110 * SECOND_NS)
            .unwrap();
        assert_eq!(
            (again.operator.as_str(), again.csrf.as_str()),
            ("alice", login.csrf.as_str())
        );
        assert!(
            restarted
                .check(&facts(&bob, None), false, 110 * SECOND_NS)
                .is_err()
        );

        let text = std::fs::read_to_string(store.path()).unwrap();
        assert!(!text.contains(&alice) && !text.contains(&bob), "{text}");
        assert!(text.contains(&login_id_sha256(&alice)), "{text}");
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(store.path())
                .unwrap()
                .permissions()
                .mode();
            assert_eq!(mode & 0o777, 0o600, "{mode:o}");
        }
    }

    #[test]
    fn a_tampered_or_malformed_file_restores_no_login_and_is_set_aside() {
        let dir = tempfile::tempdir().unwrap();
        let store = LoginStore::new(dir.path());
        let logins = Logins::new(policy());
        let (alice, _) = logins.log_in("alice", true, 0).unwrap();
        store.save(&logins).unwrap();
        let text = std::fs::read_to_string(store.path()).unwrap();
        // Another operator's name written over alice's: the checksum no longer matches.
        std::fs::write(store.path(), text.replace("\"alice\"", "\"mallory\"")).unwrap();
        let restarted = LoginStore::new(dir.path()).load(policy(), SECOND_NS, 7);
        assert!(restarted.is_empty());
        assert!(
            restarted
                .check(&facts(&alice, None), false, SECOND_NS)
                .is_err()
        );
        assert!(!store.path().exists(), "the tampered file is set aside");
        assert!(
            dir.path()
                .join("console/logins.json.unreadable-7")
                .is_file()
        );

        for bad in [
            "{ not json",
            "[1, 2]",
            r#"{"logins": [{"id_sha256": "00"}]}"#,
        ] {
            std::fs::write(store.path(), bad).unwrap();
            let restarted = LoginStore::new(dir.path()).load(policy(), SECOND_NS, 8);
            assert!(restarted.is_empty(), "{bad}");
            assert!(!store.path().exists(), "{bad}: set aside");
        }
        // No file at all: no logins, nothing said.
        assert!(
            LoginStore::new(dir.path())
                .load(policy(), SECOND_NS, 9)
                .is_empty()
        );
    }
}
