//! Device files: `<state-dir>/devices/<device>.json`, one [`DeviceRecord`] per headset (the
//! sessions it joined, its cameras' accepted intrinsics, its accepted time offset), written
//! atomically like the session files ([`crate::json_dir`]). A file that cannot be
//! read is set aside (`.unreadable-<unix ms>`), never overwritten, and logged.
//!
//! A device id names its file escaped: every byte other than ASCII letters, digits, `-` and
//! `_` (a `.`, `/`, `\`, `%`, a space…) becomes `%XX`, so no id can leave the folder or name a
//! hidden file, and two ids never share a file.
//!
//! [`DeviceRegistry`] is the one writer of these files: the stream server notes joins through
//! it, the session hub the accepted calibrations.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::{SystemTime, UNIX_EPOCH};

use surgnav_core::camera::Intrinsics;
use surgnav_core::session::{DEVICE_FILE_SCHEMA, DeviceRecord};
use tracing::{error, info};

use crate::json_dir::{FileError, JsonDir};

#[derive(Debug, thiserror::Error)]
pub enum DeviceStoreError {
    #[error("device id must not be empty")]
    EmptyDeviceId,
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a device file: {reason}")]
    Parse { path: PathBuf, reason: String },
}

impl DeviceStoreError {
    /// The file could not be read at all (permissions, a failing disk, a directory in its
    /// place), as opposed to read and found not to be a device record.
    pub fn is_io(&self) -> bool {
        matches!(self, DeviceStoreError::Io { source, .. } if source.kind() != std::io::ErrorKind::InvalidData)
    }
}

/// `device_id` as a file stem: see the module docs.
pub fn file_stem(device_id: &str) -> Result<String, DeviceStoreError> {
    if device_id.is_empty() {
        return Err(DeviceStoreError::EmptyDeviceId);
    }
    let mut stem = String::with_capacity(device_id.len());
    for byte in device_id.bytes() {
        if byte.is_ascii_alphanumeric() || byte == b'-' || byte == b'_' {
            stem.push(char::from(byte));
        } else {
            stem.push_str(&format!("%{byte:02X}"));
        }
    }
    Ok(stem)
}

/// The device files under a state directory.
#[derive(Debug, Clone)]
pub struct DeviceStore {
    files: JsonDir,
}

impl From<FileError> for DeviceStoreError {
    fn from(e: FileError) -> Self {
        DeviceStoreError::Io {
            path: e.path,
            source: e.source,
        }
    }
}

impl DeviceStore {
    pub fn new(state_dir: &Path) -> Self {
        Self {
            files: JsonDir::new(state_dir.join("devices")),
        }
    }

    pub fn path(&self, device_id: &str) -> Result<PathBuf, DeviceStoreError> {
        Ok(self.files.file(&file_stem(device_id)?))
    }

    /// The saved record, or `None` when the device has none. A record is checked: its device
    /// id must be the file's, its intrinsics valid.
    pub fn load(&self, device_id: &str) -> Result<Option<DeviceRecord>, DeviceStoreError> {
        let path = self.path(device_id)?;
        match self.files.read(&path)? {
            Some(text) => parse(&path, &text, Some(device_id)).map(Some),
            None => Ok(None),
        }
    }

    /// Every readable record; unreadable files are returned with their error.
    pub fn load_all(&self) -> (Vec<DeviceRecord>, Vec<(PathBuf, DeviceStoreError)>) {
        let mut records = Vec::new();
        let mut unreadable = Vec::new();
        let paths = match self.files.files() {
            Ok(paths) => paths,
            Err(e) => {
                unreadable.push((e.path.clone(), e.into()));
                return (records, unreadable);
            }
        };
        for path in paths {
            let result = self
                .files
                .read(&path)
                .map_err(DeviceStoreError::from)
                .and_then(|text| parse(&path, text.as_deref().unwrap_or(""), None));
            match result {
                Ok(record) => records.push(record),
                Err(e) => unreadable.push((path, e)),
            }
        }
        (records, unreadable)
    }

    /// Moves an unreadable file aside, so the next save does not destroy it.
    pub fn set_aside(&self, path: &Path, unix_ms: u64) -> Result<PathBuf, DeviceStoreError> {
        Ok(self.files.set_aside(path, unix_ms)?)
    }

    pub fn save(&self, record: &DeviceRecord) -> Result<PathBuf, DeviceStoreError> {
        let path = self.path(&record.device_id)?;
        self.files.write(&path, record)?;
        Ok(path)
    }
}

fn parse(
    path: &Path,
    text: &str,
    device_id: Option<&str>,
) -> Result<DeviceRecord, DeviceStoreError> {
    let bad = |reason: String| DeviceStoreError::Parse {
        path: path.to_owned(),
        reason,
    };
    let record: DeviceRecord = serde_json::from_str(text).map_err(|e| bad(e.to_string()))?;
    if record.schema != DEVICE_FILE_SCHEMA {
        return Err(bad(format!(
            "schema {} (this server reads {DEVICE_FILE_SCHEMA})",
            record.schema
        )));
    }
    if let Some(id) = device_id {
        if record.device_id != id {
            return Err(bad(format!(
                "it holds device {:?}, not {id:?}",
                record.device_id
            )));
        }
    }
    for (id, camera) in &record.cameras {
        if camera.camera_id != *id {
            return Err(bad(format!(
                "cameras.{id} holds camera {}",
                camera.camera_id
            )));
        }
        for (what, k) in [
            ("intrinsics", &camera.intrinsics),
            ("announced", &camera.announced),
        ] {
            checked(k).map_err(|e| bad(format!("cameras.{id}.{what}: {e}")))?;
        }
    }
    if let Some(offset) = &record.time_offset {
        if !(offset.offset_ms.is_finite() && offset.uncertainty_ms.is_finite()) {
            return Err(bad("time_offset: not finite".to_owned()));
        }
    }
    Ok(record)
}

/// Intrinsics read from a file, checked as if built.
fn checked(k: &Intrinsics) -> Result<Intrinsics, surgnav_core::camera::IntrinsicsError> {
    Intrinsics::new(
        k.width_px(),
        k.height_px(),
        k.focal_px(),
        k.principal_point_px(),
        k.distortion(),
    )
}

pub(crate) fn unix_ms_now() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX))
        .unwrap_or(0)
}

struct RegistryInner {
    store: Option<DeviceStore>,
    records: Mutex<BTreeMap<String, DeviceRecord>>,
    /// What went wrong reading the records at start, one line each, for the operator.
    startup_alarms: Vec<String>,
}

/// Every device's record, in memory and in its file; cheap to clone, shared by the stream
/// server and the session hub.
#[derive(Clone)]
pub struct DeviceRegistry {
    inner: Arc<RegistryInner>,
}

impl std::fmt::Debug for DeviceRegistry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DeviceRegistry")
            .field("store", &self.inner.store)
            .finish_non_exhaustive()
    }
}

impl DeviceRegistry {
    /// Records in memory only (tests, a server without a state directory).
    pub fn in_memory() -> Self {
        Self {
            inner: Arc::new(RegistryInner {
                store: None,
                records: Mutex::new(BTreeMap::new()),
                startup_alarms: Vec::new(),
            }),
        }
    }

    /// The records under `state_dir/devices`. Unreadable files are set aside and logged; those
    /// devices start without a record.
    pub fn open(state_dir: &Path) -> Self {
        let store = DeviceStore::new(state_dir);
        let (records, unreadable) = store.load_all();
        let mut startup_alarms = Vec::new();
        for (path, e) in unreadable {
            let alarm = match store.set_aside(&path, unix_ms_now()) {
                Ok(aside) => format!(
                    "{e}: the file is kept as {} and that device starts without a record (no intrinsics, no time offset)",
                    aside.display()
                ),
                Err(moved) => format!("{e}; and it could not be set aside: {moved}"),
            };
            error!("{alarm}");
            startup_alarms.push(alarm);
        }
        let mut map = BTreeMap::new();
        for record in records {
            // A file whose name does not match its id (renamed by hand) is read, not trusted
            // to be the id's file: saves go to the id's own file.
            map.insert(record.device_id.clone(), record);
        }
        if !map.is_empty() {
            info!(devices = map.len(), "device records loaded");
        }
        Self {
            inner: Arc::new(RegistryInner {
                store: Some(store),
                records: Mutex::new(map),
                startup_alarms,
            }),
        }
    }

    /// Device files that could not be read at start (each set aside): they stay alarms for
    /// the server's lifetime, so an operator who looks later still sees them.
    pub fn startup_alarms(&self) -> &[String] {
        &self.inner.startup_alarms
    }

    /// Whether every device file under `state_dir` can be read from the disk (an I/O error,
    /// not a bad record, is refused): checked before the server starts, so that a transient
    /// error does not make it set good records aside and start without them.
    pub fn check_readable(state_dir: &Path) -> Result<(), DeviceStoreError> {
        let (_, unreadable) = DeviceStore::new(state_dir).load_all();
        match unreadable.into_iter().find(|(_, e)| e.is_io()) {
            Some((_, e)) => Err(e),
            None => Ok(()),
        }
    }

    fn records(&self) -> MutexGuard<'_, BTreeMap<String, DeviceRecord>> {
        self.inner
            .records
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
    }

    /// The device's file, if this registry keeps files.
    pub fn path(&self, device_id: &str) -> Option<PathBuf> {
        self.inner.store.as_ref()?.path(device_id).ok()
    }

    pub fn get(&self, device_id: &str) -> Option<DeviceRecord> {
        self.records().get(device_id).cloned()
    }

    /// How many devices have a record.
    pub fn len(&self) -> usize {
        self.records().len()
    }

    /// Whether no device has a record.
    pub fn is_empty(&self) -> bool {
        self.records().is_empty()
    }

    pub fn all(&self) -> Vec<DeviceRecord> {
        self.records().values().cloned().collect()
    }

    /// Applies `f` to the device's record (created empty if none) and saves it if it changed.
    /// A failed save is returned; the record in memory keeps the change (it stays in force
    /// for this run).
    pub fn update<T>(
        &self,
        device_id: &str,
        f: impl FnOnce(&mut DeviceRecord) -> T,
    ) -> Result<T, DeviceStoreError> {
        if device_id.is_empty() {
            return Err(DeviceStoreError::EmptyDeviceId);
        }
        let mut records = self.records();
        let record = records
            .entry(device_id.to_owned())
            .or_insert_with(|| DeviceRecord::empty(device_id));
        let before = record.clone();
        let result = f(record);
        if *record != before {
            if let Some(store) = &self.inner.store {
                store.save(record)?;
            }
        }
        Ok(result)
    }

    /// Notes that `device_id` joined `session_id`; returns whether it had joined that session
    /// before (in this run or an earlier one). A failed write is logged; the join stands.
    pub fn joined(&self, device_id: &str, session_id: &str) -> bool {
        let now = unix_ms_now();
        let mut before = false;
        // Written on every join (a few per device and day): the file always says when.
        let result = self.update(device_id, |r| before = r.join(session_id, now));
        if let Err(e) = result {
            error!(device = device_id, "device record not saved: {e}");
        }
        before
    }

    /// The session each known device joined last.
    pub fn last_sessions(&self) -> Vec<(String, String)> {
        self.records()
            .values()
            .filter_map(|r| Some((r.device_id.clone(), r.last_session.clone()?)))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use std::fs;

    use super::*;
    use surgnav_core::camera::Distortion;
    use surgnav_core::session::{CameraIntrinsicsRecord, IntrinsicsMethod, TimeOffsetRecord};

    fn intrinsics() -> Intrinsics {
        Intrinsics::new(64, 48, [50.0, 50.0], [32.0, 24.0], Distortion::None).unwrap()
    }

    fn full_record() -> DeviceRecord {
        let mut record = DeviceRecord::empty("hl2/a b");
        record.join("default", 1);
        record.time_offset = Some(TimeOffsetRecord {
            offset_ms: 20.0,
            uncertainty_ms: 0.5,
            residual_rms_mm: 0.1,
            uncompensated_residual_rms_mm: 1.0,
            rms_speed_mm_per_s: 40.0,
            samples_used: 90,
            body_id: "reference".to_owned(),
            estimated_unix_ms: 2,
            accepted_unix_ms: 3,
        });
        record.cameras.insert(
            3,
            CameraIntrinsicsRecord {
                camera_id: 3,
                intrinsics: intrinsics(),
                method: IntrinsicsMethod::Charuco,
                board: "7x5".to_owned(),
                reprojection_rms_px: 0.1,
                views_used: 12,
                intrinsics_std_px: [0.1; 4],
                announced: intrinsics(),
                announced_focal_error_pct: [0.0; 2],
                announced_principal_point_error_px: [0.0; 2],
                estimated_unix_ms: 4,
                accepted_unix_ms: 5,
            },
        );
        record
    }

    #[test]
    fn device_ids_are_escaped_into_safe_distinct_file_names() {
        assert_eq!(file_stem("hl2-a_1").unwrap(), "hl2-a_1");
        assert_eq!(file_stem("../etc").unwrap(), "%2E%2E%2Fetc");
        assert_eq!(file_stem("a/b").unwrap(), "a%2Fb");
        assert_eq!(file_stem("a\\b").unwrap(), "a%5Cb");
        assert_eq!(file_stem(".hidden").unwrap(), "%2Ehidden");
        // The escape character itself is escaped: "a%2Fb" and "a/b" stay apart.
        assert_ne!(file_stem("a%2Fb").unwrap(), file_stem("a/b").unwrap());
        assert!(matches!(
            file_stem(""),
            Err(DeviceStoreError::EmptyDeviceId)
        ));
        let store = DeviceStore::new(Path::new("/state"));
        let path = store.path("../../x").unwrap();
        assert_eq!(path.parent().unwrap(), Path::new("/state/devices"));
    }

    #[test]
    fn a_record_saved_is_loaded_back_and_leaves_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let store = DeviceStore::new(dir.path());
        assert!(store.load("hl2/a b").unwrap().is_none());
        let record = full_record();
        let path = store.save(&record).unwrap();
        assert_eq!(store.load("hl2/a b").unwrap(), Some(record.clone()));
        assert!(!path.with_extension("json.tmp").exists());
        let (all, unreadable) = store.load_all();
        assert_eq!(all, vec![record]);
        assert!(unreadable.is_empty());
    }

    #[test]
    fn a_file_with_bad_intrinsics_or_another_device_is_refused_with_its_path() {
        let dir = tempfile::tempdir().unwrap();
        let store = DeviceStore::new(dir.path());
        let mut record = full_record();
        store.save(&record).unwrap();
        let path = store.path("hl2/a b").unwrap();
        // A file without the checksum envelope is read as written (and then checked).
        let text = serde_json::to_string_pretty(&record).unwrap();
        fs::write(&path, text.replace("\"fx_px\": 50.0", "\"fx_px\": -50.0")).unwrap();
        let error = store.load("hl2/a b").unwrap_err().to_string();
        assert!(error.contains("cameras.3.intrinsics"), "{error}");
        assert!(error.contains("hl2%2Fa%20b.json"), "{error}");
        record.device_id = "other".to_owned();
        fs::write(&path, serde_json::to_string(&record).unwrap()).unwrap();
        let error = store.load("hl2/a b").unwrap_err().to_string();
        assert!(error.contains("\"other\""), "{error}");
    }

    #[test]
    fn the_registry_sets_an_unreadable_file_aside_and_never_overwrites_it() {
        let dir = tempfile::tempdir().unwrap();
        let store = DeviceStore::new(dir.path());
        let path = store.path("hl2-a").unwrap();
        fs::create_dir_all(path.parent().unwrap()).unwrap();
        fs::write(&path, "{ not json").unwrap();
        let registry = DeviceRegistry::open(dir.path());
        assert!(registry.get("hl2-a").is_none());
        assert!(!path.exists());
        let aside: Vec<_> = fs::read_dir(path.parent().unwrap())
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.to_string_lossy().contains(".unreadable-"))
            .collect();
        assert_eq!(aside.len(), 1);
        assert_eq!(fs::read_to_string(&aside[0]).unwrap(), "{ not json");
        // The device starts afresh; its new file does not touch the one set aside.
        assert!(!registry.joined("hl2-a", "default"));
        assert!(path.exists());
        assert_eq!(fs::read_to_string(&aside[0]).unwrap(), "{ not json");
    }

    #[test]
    fn joins_survive_a_new_registry_on_the_same_directory() {
        let dir = tempfile::tempdir().unwrap();
        let first = DeviceRegistry::open(dir.path());
        assert!(!first.joined("hl2-a", "default"));
        assert!(first.joined("hl2-a", "default"));
        let second = DeviceRegistry::open(dir.path());
        assert!(second.joined("hl2-a", "default"));
        assert!(!second.joined("hl2-a", "or-2"));
        assert_eq!(
            DeviceRegistry::open(dir.path()).last_sessions(),
            vec![("hl2-a".to_owned(), "or-2".to_owned())]
        );
        assert!(!DeviceRegistry::in_memory().joined("hl2-a", "default"));
    }
}
