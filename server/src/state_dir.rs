//! The server's state directory on disk: every file in it is written whole or not at all,
//! secrets are readable by the server's user only, and one server at a time owns it.
//!
//! - [`write_atomic`]: a temporary file of a unique name beside the target (created with its
//!   final mode, never through a link), fsync, rename, fsync of the folder. A crash at any point
//!   leaves the old file or the new one; two writers never share a temporary.
//! - [`read_secret`]: a key or token is refused when it is a symbolic link or readable by the
//!   group or others, so a secret that leaked through its mode is not used as if it had not.
//! - Crash points: with `SURGNAV_CRASH_AT=<point>:<file name>` in its environment the process
//!   aborts (no destructor, no flush: what `kill -9` leaves) at that point of the next write of
//!   that file, where `<point>` is `temporary-half` (half the bytes in the temporary),
//!   `temporary-synced` (the temporary whole and synced, not renamed) or `renamed` (renamed,
//!   the folder not synced). The crash tests use it to show every state a crash can leave reads
//!   back as the old file or the new one; nothing else sets it. `enospc:<file name>` does not
//!   crash: every write of that file fails as on a full disk (after half the bytes).
//! - [`StateLock`]: an exclusive lock on `<dir>/server.lock` for as long as the server runs; a
//!   second server on the same directory is refused, naming it, instead of both rewriting the
//!   same session files. Taking it sweeps the temporaries a crashed writer left behind
//!   ([`sweep_temporaries`]), so crashes do not pile files up in the directory.

use std::fs;
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// Who may read a file [`write_atomic`] writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// The server's user only (0600): keys, tokens, credentials.
    Private,
    /// Everyone may read (0644): certificates, records.
    Readable,
}

impl Access {
    #[cfg(unix)]
    fn mode(self) -> u32 {
        match self {
            Access::Private => 0o600,
            Access::Readable => 0o644,
        }
    }
}

/// Writes `bytes` to `path` atomically and durably (see the module doc).
pub fn write_atomic(path: &Path, bytes: &[u8], access: Access) -> io::Result<()> {
    static WRITES: AtomicU64 = AtomicU64::new(0);
    let dir = match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => dir,
        _ => Path::new("."),
    };
    let name = path
        .file_name()
        .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "no file name"))?;
    let temporary = dir.join(format!(
        ".{}.tmp-{}-{}",
        name.to_string_lossy(),
        std::process::id(),
        WRITES.fetch_add(1, Ordering::Relaxed)
    ));
    let written = (|| {
        let mut options = fs::OpenOptions::new();
        // create_new: never through a link someone planted at the temporary's name.
        options.write(true).create_new(true);
        #[cfg(unix)]
        std::os::unix::fs::OpenOptionsExt::mode(&mut options, access.mode());
        #[cfg(not(unix))]
        let _ = access;
        let mut file = options.open(&temporary)?;
        if crash_point("enospc", path) {
            let _ = file.write_all(&bytes[..bytes.len() / 2]);
            return Err(io::Error::from_raw_os_error(28));
        }
        if crash_point("temporary-half", path) {
            let _ = file.write_all(&bytes[..bytes.len() / 2]);
            std::process::abort();
        }
        file.write_all(bytes)?;
        file.sync_all()?;
        crash_here("temporary-synced", path);
        fs::rename(&temporary, path)
    })();
    if written.is_err() {
        let _ = fs::remove_file(&temporary);
    }
    written?;
    crash_here("renamed", path);
    // The rename is durable once the folder's entry is.
    fs::File::open(dir)?.sync_all()
}

/// Whether `SURGNAV_CRASH_AT` names `point` of a write of `path` (see the module doc).
fn crash_point(point: &str, path: &Path) -> bool {
    static CRASH_AT: std::sync::OnceLock<Option<String>> = std::sync::OnceLock::new();
    let Some(wanted) = CRASH_AT.get_or_init(|| std::env::var("SURGNAV_CRASH_AT").ok()) else {
        return false;
    };
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy())
        .unwrap_or_default();
    wanted
        .split_once(':')
        .is_some_and(|(at, file)| at == point && file == name)
}

fn crash_here(point: &str, path: &Path) {
    if crash_point(point, path) {
        std::process::abort();
    }
}

/// Why a secret was not read.
#[derive(Debug, thiserror::Error)]
pub enum SecretError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: io::Error },
    #[error("{path} is a symbolic link: a secret must be a plain file the server owns")]
    Link { path: PathBuf },
    #[error(
        "{path} is readable by its group or others (mode {mode:o}): run `chmod 600 {path}` if it has not leaked, or delete it to make a new one"
    )]
    Exposed { path: PathBuf, mode: u32 },
}

/// The bytes of a secret file, or `None` when there is none.
pub fn read_secret(path: &Path) -> Result<Option<Vec<u8>>, SecretError> {
    let io_error = |source| SecretError::Io {
        path: path.to_owned(),
        source,
    };
    let metadata = match fs::symlink_metadata(path) {
        Ok(metadata) => metadata,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(io_error(e)),
    };
    if metadata.file_type().is_symlink() {
        return Err(SecretError::Link {
            path: path.to_owned(),
        });
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = metadata.permissions().mode() & 0o777;
        if mode & 0o077 != 0 {
            return Err(SecretError::Exposed {
                path: path.to_owned(),
                mode,
            });
        }
    }
    fs::read(path).map(Some).map_err(io_error)
}

/// One server's hold on its state directory, released when dropped (or when the process
/// ends, however it ends: the kernel drops the lock).
#[derive(Debug)]
pub struct StateLock {
    _file: fs::File,
    path: PathBuf,
}

/// Why the state directory could not be taken.
#[derive(Debug, thiserror::Error)]
pub enum LockError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: io::Error },
    #[error(
        "another surgnav-server{holder} uses the state directory {dir}: stop it, or give this one its own --state-dir"
    )]
    Held { dir: PathBuf, holder: String },
}

impl StateLock {
    /// Takes `<dir>/server.lock` (making `dir`, mode 0700, when it does not exist).
    pub fn acquire(dir: &Path) -> Result<Self, LockError> {
        let io_error = |path: &Path| {
            let path = path.to_owned();
            move |source| LockError::Io { path, source }
        };
        if !dir.exists() {
            let mut builder = fs::DirBuilder::new();
            builder.recursive(true);
            #[cfg(unix)]
            std::os::unix::fs::DirBuilderExt::mode(&mut builder, 0o700);
            builder.create(dir).map_err(io_error(dir))?;
        }
        let path = dir.join("server.lock");
        let mut file = fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io_error(&path))?;
        match try_lock(&file) {
            Ok(()) => {}
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                let holder = fs::read_to_string(&path)
                    .ok()
                    .map(|pid| pid.trim().to_owned())
                    .filter(|pid| !pid.is_empty())
                    .map(|pid| format!(" (pid {pid})"))
                    .unwrap_or_default();
                return Err(LockError::Held {
                    dir: dir.to_owned(),
                    holder,
                });
            }
            Err(e) => return Err(io_error(&path)(e)),
        }
        // Who holds it, for the next one to name.
        file.set_len(0).map_err(io_error(&path))?;
        writeln!(file, "{}", std::process::id()).map_err(io_error(&path))?;
        for removed in sweep_temporaries(dir) {
            tracing::info!(
                "removed {}: the temporary of a write that did not finish (its file was kept as it was)",
                removed.display()
            );
        }
        Ok(Self { _file: file, path })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Removes the temporaries of [`write_atomic`] in `dir` and its folders (one level down:
/// sessions, devices) whose writer process is gone, and returns their paths. A temporary is
/// never the file it was meant to replace (that file is the old one, or the renamed new one), so
/// removing it loses nothing. One of a process still running (another program of the server's
/// writing, say `pair`) is left alone: its write may be in flight. Errors are skipped: a
/// temporary that cannot be removed is only clutter.
pub fn sweep_temporaries(dir: &Path) -> Vec<PathBuf> {
    let mut folders = vec![dir.to_owned()];
    folders.extend(
        fs::read_dir(dir)
            .into_iter()
            .flatten()
            .flatten()
            .filter(|e| e.file_type().is_ok_and(|t| t.is_dir()))
            .map(|e| e.path()),
    );
    let mut removed = Vec::new();
    for folder in folders {
        for entry in fs::read_dir(&folder).into_iter().flatten().flatten() {
            let is_file = entry.file_type().is_ok_and(|t| t.is_file());
            let name = entry.file_name();
            let Some(pid) = name.to_str().and_then(temporary_writer) else {
                continue;
            };
            if is_file && !process_running(pid) && fs::remove_file(entry.path()).is_ok() {
                removed.push(entry.path());
            }
        }
    }
    removed
}

/// The writer's process id when `name` is a temporary's name (`.<file>.tmp-<pid>-<n>`).
fn temporary_writer(name: &str) -> Option<u32> {
    let rest = name.strip_prefix('.')?;
    let (file, suffix) = rest.rsplit_once(".tmp-")?;
    let (pid, count) = suffix.split_once('-')?;
    let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    (!file.is_empty() && digits(count)).then_some(())?;
    pid.parse().ok().filter(|_| digits(pid))
}

/// Whether process `pid` exists (this one included). Where that cannot be told, it is taken to
/// exist, so nothing in flight is removed.
fn process_running(pid: u32) -> bool {
    if pid == std::process::id() {
        return true;
    }
    #[cfg(target_os = "linux")]
    {
        Path::new("/proc").join(pid.to_string()).exists()
    }
    #[cfg(not(target_os = "linux"))]
    {
        true
    }
}

/// An exclusive flock(2) on `file`, or `WouldBlock` when another open file holds it.
#[cfg(unix)]
fn try_lock(file: &fs::File) -> io::Result<()> {
    use rustix::fs::{FlockOperation, flock};
    flock(file, FlockOperation::NonBlockingLockExclusive).map_err(|errno| {
        if errno == rustix::io::Errno::WOULDBLOCK {
            io::Error::from(io::ErrorKind::WouldBlock)
        } else {
            io::Error::from(errno)
        }
    })
}

#[cfg(not(unix))]
fn try_lock(_file: &fs::File) -> io::Result<()> {
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(unix)]
    fn mode(path: &Path) -> u32 {
        use std::os::unix::fs::PermissionsExt;
        fs::metadata(path).unwrap().permissions().mode() & 0o777
    }

    #[test]
    fn taking_the_directory_removes_temporaries_of_writers_that_are_gone_and_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        let sessions = dir.path().join("sessions");
        fs::create_dir_all(&sessions).unwrap();
        // No process has a pid this large (Linux caps them at 2^22).
        let gone = 4_000_000_000u32;
        let leftovers = [
            sessions.join(format!(".default.json.tmp-{gone}-3")),
            dir.path().join(format!(".operator.token.tmp-{gone}-0")),
        ];
        let kept = [
            sessions.join("default.json"),
            // This process is running: its write may be in flight.
            sessions.join(format!(".other.json.tmp-{}-7", std::process::id())),
            // Not a temporary's name.
            sessions.join(format!(".notes.tmp-{gone}")),
            sessions.join(format!("default.json.tmp-{gone}-1")),
        ];
        for path in leftovers.iter().chain(&kept) {
            fs::write(path, b"x").unwrap();
        }
        let _lock = StateLock::acquire(dir.path()).unwrap();
        for path in &leftovers {
            assert!(!path.exists(), "{} left", path.display());
        }
        for path in &kept {
            assert!(path.exists(), "{} removed", path.display());
        }
    }

    #[test]
    fn an_atomic_write_replaces_the_file_whole_with_its_mode_and_leaves_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("key.der");
        write_atomic(&path, b"first", Access::Private).unwrap();
        write_atomic(&path, b"second", Access::Private).unwrap();
        assert_eq!(fs::read(&path).unwrap(), b"second");
        #[cfg(unix)]
        assert_eq!(mode(&path), 0o600);
        let names: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("key.der")]);
    }

    #[test]
    fn a_write_into_a_missing_folder_fails_and_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("absent").join("token");
        assert!(write_atomic(&path, b"x", Access::Private).is_err());
        assert!(fs::read_dir(dir.path()).unwrap().next().is_none());
    }

    #[cfg(unix)]
    #[test]
    fn an_exposed_or_linked_secret_is_refused_and_a_private_one_read() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("operator.token");
        assert!(read_secret(&path).unwrap().is_none());
        write_atomic(&path, b"secret", Access::Private).unwrap();
        assert_eq!(read_secret(&path).unwrap().unwrap(), b"secret");
        fs::set_permissions(&path, fs::Permissions::from_mode(0o644)).unwrap();
        let exposed = read_secret(&path).unwrap_err();
        assert!(matches!(exposed, SecretError::Exposed { mode: 0o644, .. }));
        assert!(exposed.to_string().contains("chmod 600"), "{exposed}");
        let link = dir.path().join("linked.token");
        std::os::unix::fs::symlink(&path, &link).unwrap();
        assert!(matches!(read_secret(&link), Err(SecretError::Link { .. })));
    }

    #[test]
    fn a_second_server_on_one_state_directory_is_refused_until_the_first_is_gone() {
        let dir = tempfile::tempdir().unwrap();
        let state = dir.path().join("state");
        let first = StateLock::acquire(&state).unwrap();
        #[cfg(unix)]
        assert_eq!(mode(&state), 0o700);
        let second = StateLock::acquire(&state).unwrap_err();
        let text = second.to_string();
        assert!(
            text.contains("another surgnav-server")
                && text.contains(&format!("pid {}", std::process::id())),
            "{text}"
        );
        drop(first);
        StateLock::acquire(&state).unwrap();
    }
}
