//! Recording the server's headsets to MCAP (`surgnav-recording`), on the operator's command or
//! from start (`serve --record DIR`).
//!
//! A [`RecordingFactory`] wraps the pipeline's [`ProcessorFactory`]: each frame a headset's
//! processor takes, with the intrinsics applied to it, and the update it answers are offered to
//! the [`Recorder`]. Offering never waits: records go through a bounded queue to one writer
//! thread, and a full queue drops the record, counts it, and the writer notes the drops in the
//! file (`/recorder/dropped`). The writer closes a zstd chunk at least once a second of log
//! time, so a crash loses at most that. It stops by itself, with an error log and the reason in
//! its status, when the file reaches the disk budget or the disk's free space falls below the
//! floor; the pipeline goes on unaffected.
//!
//! A wire adapter: it encodes the `surgnav.v1` messages it records (`TrackingUpdate`), with the
//! protocol's descriptor set as their schema.

use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;

use prost::Message;
use surgnav_core::camera::Intrinsics;
use surgnav_core::frame::CameraFrame;
use surgnav_core::update::TrackingUpdate;
use surgnav_proto::clock::UnixClock;
use surgnav_proto::v1;
use surgnav_recording::write::WriterStats;
use surgnav_recording::{
    ApplicationRecord, RecordingMeta, RecordingWriter, WireMessage, WireSchema, WriterOptions,
};

use crate::stream::{FrameError, FrameProcessor, ProcessorFactory};

/// The schema of the recorded updates: the wire protocol's own.
pub const TRACKING_UPDATE_SCHEMA: WireSchema = WireSchema {
    name: "surgnav.v1.TrackingUpdate",
    descriptor_set: surgnav_proto::FILE_DESCRIPTOR_SET,
};

/// How often (records written) the writer checks the disk's free space.
const FREE_SPACE_CHECK_EVERY: u64 = 64;

/// Where and within what a recorder writes.
#[derive(Debug, Clone)]
pub struct RecorderConfig {
    /// Folder of the recordings, one `surgnav-<start ns>.mcap` per recording.
    pub dir: PathBuf,
    /// Records queued for the writer before new ones are dropped.
    pub queue_records: usize,
    /// A recording stops when its file reaches this size (bytes).
    pub budget_bytes: Option<u64>,
    /// A recording stops when the disk has less free space than this (bytes).
    pub free_space_floor_bytes: u64,
    pub writer: WriterOptions,
    /// Written into each recording's metadata.
    pub meta: RecordingMeta,
}

impl RecorderConfig {
    pub fn new(dir: PathBuf) -> Self {
        Self {
            dir,
            // About 2 s of 4 headsets at 30 fps (a frame and its update are 2 records).
            queue_records: 512,
            budget_bytes: None,
            free_space_floor_bytes: 1024 * 1024 * 1024,
            writer: WriterOptions::default(),
            meta: RecordingMeta {
                writer: format!("surgnav-server {}", env!("CARGO_PKG_VERSION")),
                ..RecordingMeta::default()
            },
        }
    }
}

/// Why a recording stopped.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StopReason {
    Operator,
    DiskBudget { budget_bytes: u64 },
    FreeSpaceFloor { free_bytes: u64, floor_bytes: u64 },
    WriteFailed { message: String },
}

impl std::fmt::Display for StopReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Operator => write!(f, "stopped by the operator"),
            Self::DiskBudget { budget_bytes } => {
                write!(f, "ALARM: the recording reached its disk budget of {budget_bytes} B")
            }
            Self::FreeSpaceFloor {
                free_bytes,
                floor_bytes,
            } => write!(
                f,
                "ALARM: the disk has {free_bytes} B free, below the floor of {floor_bytes} B"
            ),
            Self::WriteFailed { message } => write!(f, "ALARM: writing failed: {message}"),
        }
    }
}

/// What the recorder is doing, or did last.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct RecorderStatus {
    pub recording: bool,
    /// The current or last recording's file.
    pub path: Option<PathBuf>,
    pub frames: u64,
    pub updates: u64,
    pub records_dropped: u64,
    pub frames_dropped: u64,
    pub bytes_written: u64,
    /// Why the last recording stopped (`None` while one runs or before the first).
    pub stopped: Option<StopReason>,
}

#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    #[error("already recording to {}", path.display())]
    AlreadyRecording { path: PathBuf },
    #[error("not recording")]
    NotRecording,
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {source}", path.display())]
    Recording {
        path: PathBuf,
        #[source]
        source: surgnav_recording::RecordingError,
    },
    #[error("the recording's writer thread ended abnormally")]
    WriterPanicked,
}

enum Record {
    Frame {
        device: String,
        frame: CameraFrame,
        intrinsics: Intrinsics,
    },
    Update {
        device: String,
        update: TrackingUpdate,
    },
    Session {
        time_ns: i64,
        kind: String,
        session_id: Option<String>,
        record: serde_json::Value,
    },
}

#[derive(Default)]
struct Counters {
    frames: AtomicU64,
    updates: AtomicU64,
    records_dropped: AtomicU64,
    frames_dropped: AtomicU64,
    bytes_written: AtomicU64,
}

struct Active {
    sender: SyncSender<Record>,
    thread: JoinHandle<StopReason>,
    path: PathBuf,
    counters: Arc<Counters>,
}

struct State {
    active: Option<Active>,
    last: RecorderStatus,
}

/// Records headsets' frames and updates and session records to MCAP files; cheap to clone.
#[derive(Clone)]
pub struct Recorder {
    config: Arc<RecorderConfig>,
    clock: UnixClock,
    state: Arc<Mutex<State>>,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder").field("dir", &self.config.dir).finish()
    }
}

fn lock(state: &Mutex<State>) -> MutexGuard<'_, State> {
    // A writer thread never holds this lock, so a poisoned one only means a panicking
    // caller; the state is still consistent (every update is a single assignment).
    state.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// A file that counts what is written to it (its size, for the budget).
struct CountingFile {
    inner: BufWriter<File>,
    position: u64,
    size: Arc<AtomicU64>,
}

impl Write for CountingFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.position += n as u64;
        self.size.fetch_max(self.position, Ordering::Relaxed);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

impl Seek for CountingFile {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.position = self.inner.seek(pos)?;
        Ok(self.position)
    }
}

/// Free bytes for an unprivileged writer on the file system holding `path`.
fn free_bytes(path: &Path) -> std::io::Result<u64> {
    let stat = rustix::fs::statvfs(path)?;
    Ok(stat.f_bavail.saturating_mul(stat.f_frsize))
}

impl Recorder {
    pub fn new(config: RecorderConfig, clock: UnixClock) -> Self {
        Self {
            config: Arc::new(config),
            clock,
            state: Arc::new(Mutex::new(State {
                active: None,
                last: RecorderStatus::default(),
            })),
        }
    }

    /// Starts a new recording file. Refused while one runs.
    pub fn start(&self) -> Result<PathBuf, RecorderError> {
        let mut state = lock(&self.state);
        Self::reap(&mut state);
        if let Some(active) = &state.active {
            return Err(RecorderError::AlreadyRecording {
                path: active.path.clone(),
            });
        }
        let dir = &self.config.dir;
        std::fs::create_dir_all(dir).map_err(|source| RecorderError::Io {
            path: dir.clone(),
            source,
        })?;
        let started_ns = self.clock.now_ns();
        let path = dir.join(format!("surgnav-{started_ns}.mcap"));
        let file = File::create_new(&path).map_err(|source| RecorderError::Io {
            path: path.clone(),
            source,
        })?;
        let counters = Arc::new(Counters::default());
        let size = Arc::new(AtomicU64::new(0));
        let out = CountingFile {
            inner: BufWriter::with_capacity(1024 * 1024, file),
            position: 0,
            size: Arc::clone(&size),
        };
        let mut meta = self.config.meta.clone();
        meta.started_ns = started_ns;
        let writer = RecordingWriter::new(out, &meta, self.config.writer).map_err(|source| {
            RecorderError::Recording {
                path: path.clone(),
                source,
            }
        })?;
        let (sender, receiver) = std::sync::mpsc::sync_channel(self.config.queue_records.max(1));
        let job = WriterJob {
            writer,
            receiver,
            counters: Arc::clone(&counters),
            size,
            config: Arc::clone(&self.config),
            clock: self.clock,
            path: path.clone(),
        };
        let thread = std::thread::Builder::new()
            .name("surgnav-recorder".into())
            .spawn(move || job.run())
            .map_err(|source| RecorderError::Io {
                path: path.clone(),
                source,
            })?;
        tracing::info!(path = %path.display(), "recording started");
        state.active = Some(Active {
            sender,
            thread,
            path: path.clone(),
            counters,
        });
        state.last = RecorderStatus {
            recording: true,
            path: Some(path.clone()),
            ..RecorderStatus::default()
        };
        Ok(path)
    }

    /// Stops the recording and finishes its file (summary and indexes); returns its status.
    pub fn stop(&self) -> Result<RecorderStatus, RecorderError> {
        let active = {
            let mut state = lock(&self.state);
            Self::reap(&mut state);
            state.active.take()
        };
        let Some(active) = active else {
            return Err(RecorderError::NotRecording);
        };
        // Closing the queue ends the writer once it has written what was queued.
        drop(active.sender);
        let reason = match active.thread.join() {
            Ok(StopReason::Operator) => StopReason::Operator,
            Ok(other) => other,
            Err(_) => return Err(RecorderError::WriterPanicked),
        };
        let status = Self::status_of(&active.path, &active.counters, false, Some(reason));
        lock(&self.state).last = status.clone();
        tracing::info!(path = %active.path.display(), frames = status.frames, "recording stopped");
        Ok(status)
    }

    /// A writer that stopped by itself (budget, floor, failure) is joined here.
    fn reap(state: &mut State) {
        if state
            .active
            .as_ref()
            .is_some_and(|a| a.thread.is_finished())
            && let Some(active) = state.active.take()
        {
            let reason = active.thread.join().unwrap_or(StopReason::WriteFailed {
                message: "the writer thread panicked".into(),
            });
            state.last = Self::status_of(&active.path, &active.counters, false, Some(reason));
        }
    }

    fn status_of(
        path: &Path,
        c: &Counters,
        recording: bool,
        stopped: Option<StopReason>,
    ) -> RecorderStatus {
        RecorderStatus {
            recording,
            path: Some(path.to_path_buf()),
            frames: c.frames.load(Ordering::Relaxed),
            updates: c.updates.load(Ordering::Relaxed),
            records_dropped: c.records_dropped.load(Ordering::Relaxed),
            frames_dropped: c.frames_dropped.load(Ordering::Relaxed),
            bytes_written: c.bytes_written.load(Ordering::Relaxed),
            stopped,
        }
    }

    pub fn status(&self) -> RecorderStatus {
        let mut state = lock(&self.state);
        Self::reap(&mut state);
        match &state.active {
            Some(a) => Self::status_of(&a.path, &a.counters, true, None),
            None => state.last.clone(),
        }
    }

    pub fn config(&self) -> &RecorderConfig {
        &self.config
    }

    /// Queues a record for the writer, never waiting: when the queue is full it is dropped
    /// and counted.
    fn offer(&self, record: Record) {
        let state = lock(&self.state);
        let Some(active) = &state.active else {
            return;
        };
        let is_frame = matches!(record, Record::Frame { .. });
        match active.sender.try_send(record) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                active.counters.records_dropped.fetch_add(1, Ordering::Relaxed);
                if is_frame {
                    active.counters.frames_dropped.fetch_add(1, Ordering::Relaxed);
                }
            }
            // The writer stopped by itself; `status` reports why.
            Err(TrySendError::Disconnected(_)) => {}
        }
    }

    /// A session record (calibration, registration, audit entry ...) for the `/session`
    /// channel.
    pub fn session_record(&self, kind: &str, session_id: Option<&str>, record: serde_json::Value) {
        self.offer(Record::Session {
            time_ns: self.clock.now_ns(),
            kind: kind.to_string(),
            session_id: session_id.map(str::to_string),
            record,
        });
    }

    pub fn is_recording(&self) -> bool {
        lock(&self.state).active.is_some()
    }
}

struct WriterJob {
    writer: RecordingWriter<CountingFile>,
    receiver: Receiver<Record>,
    counters: Arc<Counters>,
    size: Arc<AtomicU64>,
    config: Arc<RecorderConfig>,
    clock: UnixClock,
    path: PathBuf,
}

impl WriterJob {
    fn run(mut self) -> StopReason {
        let reason = self.write_all();
        let time_ns = self.clock.now_ns();
        let _ = self.writer.session_record(
            time_ns,
            "recorder",
            None,
            &serde_json::json!({"stopped": reason.to_string()}),
        );
        if reason != StopReason::Operator {
            tracing::error!(path = %self.path.display(), "recording stopped: {reason}");
        }
        match self.writer.finish() {
            Ok((mut out, stats)) => {
                let flushed = out.flush();
                self.note(stats);
                self.counters
                    .bytes_written
                    .store(self.size.load(Ordering::Relaxed), Ordering::Relaxed);
                match flushed {
                    Ok(()) => reason,
                    Err(e) => StopReason::WriteFailed {
                        message: e.to_string(),
                    },
                }
            }
            Err(e) => StopReason::WriteFailed {
                message: e.to_string(),
            },
        }
    }

    fn note(&self, stats: WriterStats) {
        self.counters.frames.store(stats.frames, Ordering::Relaxed);
        self.counters.updates.store(stats.updates, Ordering::Relaxed);
        self.counters
            .bytes_written
            .store(self.size.load(Ordering::Relaxed), Ordering::Relaxed);
    }

    fn write_all(&mut self) -> StopReason {
        let mut noted_dropped = (0u64, 0u64);
        let mut written = 0u64;
        while let Ok(record) = self.receiver.recv() {
            let dropped = (
                self.counters.records_dropped.load(Ordering::Relaxed),
                self.counters.frames_dropped.load(Ordering::Relaxed),
            );
            if dropped != noted_dropped {
                let result = self.writer.dropped(
                    self.clock.now_ns(),
                    dropped.0 - noted_dropped.0,
                    dropped.1 - noted_dropped.1,
                    dropped.0,
                );
                if let Err(e) = result {
                    return StopReason::WriteFailed {
                        message: e.to_string(),
                    };
                }
                noted_dropped = dropped;
            }
            let result = match record {
                Record::Frame {
                    device,
                    frame,
                    intrinsics,
                } => self.writer.camera_frame(&device, &frame, &intrinsics),
                Record::Update { device, update } => {
                    let wire = v1::TrackingUpdate::from(&update).encode_to_vec();
                    self.writer.tracking_update(
                        &device,
                        &update,
                        WireMessage {
                            schema: TRACKING_UPDATE_SCHEMA,
                            bytes: &wire,
                        },
                    )
                }
                Record::Session {
                    time_ns,
                    kind,
                    session_id,
                    record,
                } => self
                    .writer
                    .session_record(time_ns, &kind, session_id.as_deref(), &record),
            };
            match result {
                Ok(()) => {}
                // A record the format refuses (a time before 1970) is skipped, not fatal.
                Err(surgnav_recording::RecordingError::NegativeTime { .. }) => {}
                Err(e) => {
                    return StopReason::WriteFailed {
                        message: e.to_string(),
                    };
                }
            }
            written += 1;
            self.note(self.writer.stats());
            let size = self.size.load(Ordering::Relaxed);
            if let Some(budget) = self.config.budget_bytes
                && size >= budget
            {
                return StopReason::DiskBudget {
                    budget_bytes: budget,
                };
            }
            if written % FREE_SPACE_CHECK_EVERY == 1 {
                let floor = self.config.free_space_floor_bytes;
                match free_bytes(&self.config.dir) {
                    Ok(free) if free < floor => {
                        return StopReason::FreeSpaceFloor {
                            free_bytes: free,
                            floor_bytes: floor,
                        };
                    }
                    Ok(_) => {}
                    Err(e) => {
                        tracing::warn!(dir = %self.config.dir.display(), "cannot read the disk's free space: {e}");
                    }
                }
            }
        }
        StopReason::Operator
    }
}

/// Wraps a [`ProcessorFactory`] so that every headset's processed frames and their updates
/// are offered to a [`Recorder`] (recorded while it records, ignored otherwise).
pub struct RecordingFactory<F> {
    inner: F,
    recorder: Recorder,
}

impl<F: ProcessorFactory> RecordingFactory<F> {
    pub fn new(inner: F, recorder: Recorder) -> Self {
        Self { inner, recorder }
    }
}

struct RecordingProcessor {
    inner: Box<dyn FrameProcessor>,
    device: String,
    recorder: Recorder,
}

impl FrameProcessor for RecordingProcessor {
    fn process(
        &mut self,
        frame: CameraFrame,
        intrinsics: &Intrinsics,
    ) -> Result<TrackingUpdate, FrameError> {
        if !self.recorder.is_recording() {
            return self.inner.process(frame, intrinsics);
        }
        // The pixels are shared (`Bytes`), not copied.
        let kept = frame.clone();
        let result = self.inner.process(frame, intrinsics);
        self.recorder.offer(Record::Frame {
            device: self.device.clone(),
            frame: kept,
            intrinsics: *intrinsics,
        });
        if let Ok(update) = &result {
            self.recorder.offer(Record::Update {
                device: self.device.clone(),
                update: update.clone(),
            });
        }
        result
    }
}

impl<F: ProcessorFactory> ProcessorFactory for RecordingFactory<F> {
    fn create(&self, device_id: &str) -> Box<dyn FrameProcessor> {
        Box::new(RecordingProcessor {
            inner: self.inner.create(device_id),
            device: device_id.to_string(),
            recorder: self.recorder.clone(),
        })
    }

    fn create_in_session(&self, device_id: &str, session_id: &str) -> Box<dyn FrameProcessor> {
        Box::new(RecordingProcessor {
            inner: self.inner.create_in_session(device_id, session_id),
            device: device_id.to_string(),
            recorder: self.recorder.clone(),
        })
    }

    fn frame_received(&self, device_id: &str, frame: &CameraFrame) {
        self.inner.frame_received(device_id, frame);
    }

    fn devices(&self) -> Option<crate::devices::DeviceRegistry> {
        self.inner.devices()
    }

    fn clock(&self) -> Option<UnixClock> {
        self.inner.clock()
    }
}

/// The application file and its meshes, by SHA-256, for a recording's metadata.
pub fn application_record(config_path: &Path, meshes: &[PathBuf]) -> std::io::Result<ApplicationRecord> {
    use sha2::{Digest, Sha256};
    let digest = |path: &Path| -> std::io::Result<String> {
        let bytes = std::fs::read(path)?;
        Ok(Sha256::digest(&bytes)
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect())
    };
    Ok(ApplicationRecord {
        path: config_path.display().to_string(),
        sha256: digest(config_path)?,
        meshes: meshes
            .iter()
            .map(|m| Ok((m.display().to_string(), digest(m)?)))
            .collect::<std::io::Result<_>>()?,
    })
}
