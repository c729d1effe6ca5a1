//! Operator authentication: a bearer token, drawn from the OS's random
//! source on first start and kept in a file only the server's user can read.

use std::fs;
use std::io;
use std::path::{Path, PathBuf};

use subtle::ConstantTimeEq;
use tonic::{Request, Status};

use crate::state_dir::{Access, SecretError, read_secret, write_atomic};

/// Bytes of entropy in a generated token (hex-encoded to twice as many chars).
const TOKEN_BYTES: usize = 32;

/// Headsets join with a token of the same kind, kept in its own file
/// (`device.token` in the state directory) and copied to each headset.
pub type DeviceToken = OperatorToken;

#[derive(Clone)]
pub struct OperatorToken {
    secret: String,
    /// Where it is kept, for messages; never the secret itself.
    origin: String,
}

impl std::fmt::Debug for OperatorToken {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OperatorToken")
            .field("origin", &self.origin)
            .finish_non_exhaustive()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum TokenError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: io::Error },
    #[error(
        "{path}: token must be at least 16 characters of [A-Za-z0-9._-], got {length} characters"
    )]
    Weak { path: PathBuf, length: usize },
    #[error("the OS random source failed: {0}")]
    Random(String),
    #[error("{0}")]
    Secret(#[from] SecretError),
}

impl OperatorToken {
    /// A token given directly (tests, or a secret manager's environment).
    pub fn from_secret(secret: impl Into<String>, origin: impl Into<String>) -> Self {
        Self {
            secret: secret.into(),
            origin: origin.into(),
        }
    }

    /// Reads the token at `path`, or creates one there (mode 0600) if the
    /// file does not exist.
    pub fn load_or_create(path: &Path) -> Result<Self, TokenError> {
        let io_error = |source| TokenError::Io {
            path: path.to_owned(),
            source,
        };
        match read_secret(path) {
            Ok(Some(bytes)) => {
                let secret = String::from_utf8_lossy(&bytes).trim().to_owned();
                let well_formed = secret
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'));
                if secret.len() < 16 || !well_formed {
                    return Err(TokenError::Weak {
                        path: path.to_owned(),
                        length: secret.len(),
                    });
                }
                Ok(Self::from_secret(secret, path.display().to_string()))
            }
            Ok(None) => {
                let secret = generate()?;
                if let Some(dir) = path.parent() {
                    fs::create_dir_all(dir).map_err(io_error)?;
                }
                write_atomic(path, format!("{secret}\n").as_bytes(), Access::Private)
                    .map_err(io_error)?;
                Ok(Self::from_secret(secret, path.display().to_string()))
            }
            Err(e) => Err(TokenError::Secret(e)),
        }
    }

    pub fn origin(&self) -> &str {
        &self.origin
    }

    /// Whether `presented` is the token, compared in constant time.
    pub fn matches(&self, presented: &str) -> bool {
        bool::from(presented.as_bytes().ct_eq(self.secret.as_bytes()))
    }

    /// Checks `authorization: Bearer <token>` in constant time.
    #[allow(clippy::result_large_err)] // tonic's interceptor signature
    pub fn check<T>(&self, request: Request<T>) -> Result<Request<T>, Status> {
        let presented = request
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        match presented {
            Some(token) if bool::from(token.as_bytes().ct_eq(self.secret.as_bytes())) => {
                Ok(request)
            }
            Some(_) => Err(Status::unauthenticated("wrong operator token")),
            None => Err(Status::unauthenticated(format!(
                "missing operator token: send `authorization: Bearer <token>`; the server keeps it in {}",
                self.origin
            ))),
        }
    }
}

fn generate() -> Result<String, TokenError> {
    let mut bytes = [0u8; TOKEN_BYTES];
    getrandom::fill(&mut bytes).map_err(|e| TokenError::Random(e.to_string()))?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn creates_a_private_token_once_and_reads_it_back() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("state/operator.token");
        let first = OperatorToken::load_or_create(&path).unwrap();
        let second = OperatorToken::load_or_create(&path).unwrap();
        assert_eq!(first.secret, second.secret);
        assert_eq!(first.secret.len(), 2 * TOKEN_BYTES);
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = fs::metadata(&path).unwrap().permissions().mode();
            assert_eq!(mode & 0o777, 0o600);
        }
    }

    #[test]
    fn refuses_a_weak_token_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("operator.token");
        write_atomic(&path, b"1234\n", Access::Private).unwrap();
        let error = OperatorToken::load_or_create(&path).unwrap_err();
        assert!(
            matches!(error, TokenError::Weak { length: 4, .. }),
            "{error}"
        );
    }

    #[test]
    fn debug_output_never_shows_the_secret() {
        let token = OperatorToken::from_secret("s3cr3t-s3cr3t-s3cr3t", "env");
        assert!(!format!("{token:?}").contains("s3cr3t"));
    }
}
