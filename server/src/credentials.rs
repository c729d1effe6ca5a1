//! Per-device credentials: each paired headset joins with its own token, bound to its device
//! id, so that one headset cannot claim another's id (and with it the other's accepted
//! intrinsics and time offset).
//!
//! `surgnav-server pair --device-id ID` draws a token from the OS's random source, prints it
//! once for the headset's token file, and keeps only its SHA-256 in
//! `device-credentials.json` in the state directory (written atomically, through
//! [`JsonDir`]). The running server rereads that file when it changes, so a headset paired
//! while the server runs joins at once.
//!
//! A Hello is checked against it ([`DeviceCredentials::check`]): a paired id must present its
//! own token (the shared enrolment token is refused for it); an unpaired id may join with the
//! shared device token unless the server requires pairing. Which of the two a connection
//! presented decides what happens to a second live connection with the same id
//! (`stream::server`): the paired device itself (a restarted app) replaces its old
//! connection; an unpaired one is refused, since anyone holding the shared token could make
//! that claim.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::{Mutex, PoisonError};
use std::time::SystemTime;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;

use crate::auth::DeviceToken;
use crate::json_dir::{FileError, JsonDir};

/// The file's name in the state directory (without `.json`).
const FILE_STEM: &str = "device-credentials";
/// Bytes of entropy in a device's token (hex-encoded to twice as many characters).
const TOKEN_BYTES: usize = 32;

/// What a headset presented, once checked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Presented {
    /// Its own paired token: it is the device it says it is.
    Paired,
    /// The shared device token: an unpaired device, identity as asserted.
    Shared,
}

/// Why a Hello's credential was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CredentialRefusal {
    #[error(
        "device {device_id:?} is paired: it joins with its own token, not the shared one (or another device's)"
    )]
    WrongDeviceToken { device_id: String },
    #[error(
        "device {device_id:?} is not paired, and this server admits paired devices only: run `surgnav-server pair --device-id {device_id}` and give the headset its token"
    )]
    NotPaired { device_id: String },
    #[error(
        "wrong or missing device token (the shared one is in the server's state directory, device.token; a paired device uses its own)"
    )]
    BadToken,
    #[error("the device credentials could not be read: {0}")]
    Unreadable(String),
}

/// One paired device, as kept on disk.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
struct Credential {
    /// SHA-256 of the token, hex.
    token_sha256: String,
    paired_unix_ms: u64,
}

#[derive(Debug, Default, Clone, PartialEq, Eq, Serialize, Deserialize)]
struct CredentialsFile {
    devices: BTreeMap<String, Credential>,
}

/// A newly paired device's token: shown once, never kept.
pub struct IssuedToken {
    pub device_id: String,
    pub token: String,
    /// Whether an earlier pairing of this id was replaced (its token no longer works).
    pub replaced: bool,
}

impl std::fmt::Debug for IssuedToken {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IssuedToken")
            .field("device_id", &self.device_id)
            .field("replaced", &self.replaced)
            .finish_non_exhaustive()
    }
}

/// The paired devices of a server, reread when their file changes.
#[derive(Debug)]
pub struct DeviceCredentials {
    dir: JsonDir,
    path: PathBuf,
    /// Pairing required: the shared token admits no one.
    require_paired: bool,
    cache: Mutex<(Option<SystemTime>, CredentialsFile)>,
}

fn digest(token: &str) -> String {
    Sha256::digest(token.as_bytes())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

impl DeviceCredentials {
    /// The credentials kept in `state_dir` (none yet when the file does not exist).
    pub fn new(state_dir: PathBuf, require_paired: bool) -> Self {
        let dir = JsonDir::new(state_dir);
        let path = dir.file(FILE_STEM);
        Self {
            dir,
            path,
            require_paired,
            cache: Mutex::new((None, CredentialsFile::default())),
        }
    }

    fn read(&self) -> Result<CredentialsFile, FileError> {
        match self.dir.read(&self.path)? {
            None => Ok(CredentialsFile::default()),
            Some(text) => serde_json::from_str(&text).map_err(|e| FileError {
                path: self.path.clone(),
                source: std::io::Error::new(std::io::ErrorKind::InvalidData, e),
            }),
        }
    }

    /// The paired devices, from the cache unless the file changed.
    fn current(&self) -> Result<CredentialsFile, FileError> {
        let modified = std::fs::metadata(&self.path)
            .and_then(|m| m.modified())
            .ok();
        let mut cache = self.cache.lock().unwrap_or_else(PoisonError::into_inner);
        if modified.is_none() || cache.0 != modified {
            let file = self.read()?;
            *cache = (modified, file);
        }
        Ok(cache.1.clone())
    }

    /// Pairs `device_id`: a new token for it (replacing an earlier one), kept as its digest.
    pub fn pair(&self, device_id: &str, now_unix_ms: u64) -> Result<IssuedToken, PairError> {
        surgnav_core::session::check_device_id(device_id)
            .map_err(|e| PairError::BadDeviceId(e.to_string()))?;
        let mut bytes = [0u8; TOKEN_BYTES];
        getrandom::fill(&mut bytes).map_err(|e| PairError::Random(e.to_string()))?;
        let token: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
        let mut file = self.read()?;
        let replaced = file
            .devices
            .insert(
                device_id.to_owned(),
                Credential {
                    token_sha256: digest(&token),
                    paired_unix_ms: now_unix_ms,
                },
            )
            .is_some();
        self.dir.write(&self.path, &file)?;
        Ok(IssuedToken {
            device_id: device_id.to_owned(),
            token,
            replaced,
        })
    }

    /// Unpairs `device_id`; returns whether it was paired.
    pub fn unpair(&self, device_id: &str) -> Result<bool, PairError> {
        let mut file = self.read()?;
        let removed = file.devices.remove(device_id).is_some();
        if removed {
            self.dir.write(&self.path, &file)?;
        }
        Ok(removed)
    }

    /// The paired device ids.
    pub fn paired(&self) -> Result<Vec<String>, FileError> {
        Ok(self.current()?.devices.into_keys().collect())
    }

    /// Checks the token a Hello presented for `device_id` (compared in constant time).
    pub fn check(
        &self,
        device_id: &str,
        presented: &str,
        shared: &DeviceToken,
    ) -> Result<Presented, CredentialRefusal> {
        let file = self
            .current()
            .map_err(|e| CredentialRefusal::Unreadable(e.to_string()))?;
        if let Some(credential) = file.devices.get(device_id) {
            let matches = digest(presented)
                .as_bytes()
                .ct_eq(credential.token_sha256.as_bytes());
            return if bool::from(matches) {
                Ok(Presented::Paired)
            } else {
                Err(CredentialRefusal::WrongDeviceToken {
                    device_id: device_id.to_owned(),
                })
            };
        }
        if !shared.matches(presented) {
            return Err(CredentialRefusal::BadToken);
        }
        if self.require_paired {
            return Err(CredentialRefusal::NotPaired {
                device_id: device_id.to_owned(),
            });
        }
        Ok(Presented::Shared)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PairError {
    #[error("device id: {0}")]
    BadDeviceId(String),
    #[error("the OS random source failed: {0}")]
    Random(String),
    #[error(transparent)]
    File(#[from] FileError),
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shared() -> DeviceToken {
        DeviceToken::from_secret("shared-enrolment-token-0123", "test")
    }

    #[test]
    fn a_paired_device_joins_only_with_its_own_token() {
        let dir = tempfile::tempdir().unwrap();
        let credentials = DeviceCredentials::new(dir.path().to_owned(), false);
        let a = credentials.pair("hl2-a", 1).unwrap();
        let b = credentials.pair("hl2-b", 2).unwrap();
        assert_eq!(
            credentials.check("hl2-a", &a.token, &shared()),
            Ok(Presented::Paired)
        );
        // Another device's token, or the shared one, does not make a headset "hl2-a".
        for wrong in [b.token.as_str(), "shared-enrolment-token-0123", ""] {
            assert_eq!(
                credentials.check("hl2-a", wrong, &shared()),
                Err(CredentialRefusal::WrongDeviceToken {
                    device_id: "hl2-a".into()
                })
            );
        }
        // The file keeps digests only.
        let text = std::fs::read_to_string(dir.path().join("device-credentials.json")).unwrap();
        assert!(!text.contains(&a.token) && text.contains(&digest(&a.token)));
    }

    #[test]
    fn an_unpaired_device_needs_the_shared_token_and_none_when_pairing_is_required() {
        let dir = tempfile::tempdir().unwrap();
        let open = DeviceCredentials::new(dir.path().to_owned(), false);
        assert_eq!(
            open.check("webcam", "shared-enrolment-token-0123", &shared()),
            Ok(Presented::Shared)
        );
        assert_eq!(
            open.check("webcam", "guess", &shared()),
            Err(CredentialRefusal::BadToken)
        );
        let strict = DeviceCredentials::new(dir.path().to_owned(), true);
        assert_eq!(
            strict.check("webcam", "shared-enrolment-token-0123", &shared()),
            Err(CredentialRefusal::NotPaired {
                device_id: "webcam".into()
            })
        );
    }

    #[test]
    fn repairing_replaces_the_old_token_and_a_running_server_sees_it() {
        let dir = tempfile::tempdir().unwrap();
        let server = DeviceCredentials::new(dir.path().to_owned(), false);
        let cli = DeviceCredentials::new(dir.path().to_owned(), false);
        let first = cli.pair("hl2-a", 1).unwrap();
        assert_eq!(
            server.check("hl2-a", &first.token, &shared()),
            Ok(Presented::Paired)
        );
        // Make sure the file's modification time moves even on coarse clocks.
        std::thread::sleep(std::time::Duration::from_millis(20));
        let second = cli.pair("hl2-a", 2).unwrap();
        assert!(second.replaced);
        assert!(server.check("hl2-a", &first.token, &shared()).is_err());
        assert_eq!(
            server.check("hl2-a", &second.token, &shared()),
            Ok(Presented::Paired)
        );
        assert!(cli.unpair("hl2-a").unwrap());
        std::thread::sleep(std::time::Duration::from_millis(20));
        assert_eq!(
            server.check("hl2-a", "shared-enrolment-token-0123", &shared()),
            Ok(Presented::Shared)
        );
    }

    #[test]
    fn a_bad_device_id_or_an_unreadable_file_is_refused_with_where() {
        let dir = tempfile::tempdir().unwrap();
        let credentials = DeviceCredentials::new(dir.path().to_owned(), false);
        assert!(matches!(
            credentials.pair("", 1),
            Err(PairError::BadDeviceId(_))
        ));
        std::fs::write(dir.path().join("device-credentials.json"), "{not json").unwrap();
        let refusal = credentials
            .check("hl2-a", "x", &shared())
            .unwrap_err()
            .to_string();
        assert!(refusal.contains("device-credentials.json"), "{refusal}");
    }
}
