//! The independent Python peers (pyigtl for OpenIGTLink, mcap for recordings) that the
//! interoperability tests drive: one virtual environment made by `deploy/python-peers.sh`
//! from the pinned `deploy/python-peers.txt`.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

/// The peers' Python interpreter: `SURGNAV_PEERS_PYTHON` when set (deploy/test.sh sets it),
/// else the venv that `deploy/python-peers.sh` makes (made once per test process).
pub fn peers_python() -> PathBuf {
    static PYTHON: OnceLock<PathBuf> = OnceLock::new();
    PYTHON
        .get_or_init(|| {
            if let Some(python) = std::env::var_os("SURGNAV_PEERS_PYTHON") {
                return PathBuf::from(python);
            }
            let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
            let output = Command::new("bash")
                .arg(root.join("deploy/python-peers.sh"))
                .output()
                .expect("run deploy/python-peers.sh");
            assert!(
                output.status.success(),
                "deploy/python-peers.sh failed: {}",
                String::from_utf8_lossy(&output.stderr)
            );
            PathBuf::from(String::from_utf8_lossy(&output.stdout).trim())
        })
        .clone()
}
