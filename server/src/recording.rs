//! Recording the server's headsets to MCAP (`surgnav-recording`), on the operator's command or
//! from start (`serve --record DIR`).
//!
//! A [`RecordingFactory`] wraps the pipeline's [`ProcessorFactory`]: each frame a headset's
//! processor takes, with the intrinsics applied to it, and the update it answers are offered to
//! the [`Recorder`]. Offering never waits: records go through a bounded queue to one writer
//! thread, and a full queue drops the record, counts it, and the writer notes the drops in the
//! file (`/recorder/dropped`). The writer closes its zstd chunk and hands it to the OS at least
//! every [`FLUSH_EVERY`], busy or idle, so a crash or a kill loses at most that. It stops by itself, with an error log and the reason in
//! its status, when the file reaches the disk budget or the disk's free space falls below the
//! floor; the pipeline goes on unaffected.
//!
//! Head poses come through [`ProcessorFactory::head_pose_received`]. The sessions' records
//! (calibrations, captures, registration, verifications, print scales, the case, the devices'
//! accepted steps) and their audit trails are read from the [`SessionHub`] by the writer thread
//! every [`SESSION_POLL`], and each change is written to `/session` ([`SessionWatch`]): a
//! recording starts with what is in force, then every change, without a hook in the session
//! code and without a lock held across a write.
//!
//! A wire adapter: it encodes the `surgnav.v1` messages it records (`TrackingUpdate`,
//! `HeadPose`), with the protocol's descriptor set as their schema.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use prost::Message;
use surgnav_core::camera::Intrinsics;
use surgnav_core::frame::{CameraFrame, HeadPose};
use surgnav_core::session::{DeviceRecord, SessionRecord};
use surgnav_core::update::TrackingUpdate;
use surgnav_proto::clock::UnixClock;
use surgnav_proto::v1;
use surgnav_recording::write::WriterStats;
use surgnav_recording::{
    ApplicationRecord, RecordingMeta, RecordingWriter, WireMessage, WireSchema, WriterOptions,
};

use crate::session::SessionHub;
use crate::session::audit::AuditEntry;
use crate::stream::{FrameError, FrameProcessor, ProcessorFactory};

/// The schema of the recorded updates: the wire protocol's own.
pub const TRACKING_UPDATE_SCHEMA: WireSchema = WireSchema {
    name: "surgnav.v1.TrackingUpdate",
    descriptor_set: surgnav_proto::FILE_DESCRIPTOR_SET,
};

/// The schema of the recorded head poses: the wire protocol's own.
pub const HEAD_POSE_SCHEMA: WireSchema = WireSchema {
    name: "surgnav.v1.HeadPose",
    descriptor_set: surgnav_proto::FILE_DESCRIPTOR_SET,
};

/// How often (records written) the writer checks the disk's free space.
const FREE_SPACE_CHECK_EVERY: u64 = 64;

/// How often the writer reads the sessions' records and audit trails for changes.
pub const SESSION_POLL: Duration = Duration::from_millis(250);

/// The writer closes its open chunk and hands it to the OS at least this often, busy or idle:
/// what a crash or a kill can lose.
pub const FLUSH_EVERY: Duration = Duration::from_secs(1);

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
                write!(
                    f,
                    "ALARM: the recording reached its disk budget of {budget_bytes} B"
                )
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

impl StopReason {
    /// Whether the recording stopped by itself (an alarm for the operator).
    pub fn is_alarm(&self) -> bool {
        !matches!(self, Self::Operator)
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
    HeadPose {
        device: String,
        pose: HeadPose,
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
    /// Whose session records and audit trails are recorded, and whose case is named.
    sessions: Option<SessionHub>,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder")
            .field("dir", &self.config.dir)
            .finish()
    }
}

fn lock(state: &Mutex<State>) -> MutexGuard<'_, State> {
    // A writer thread never holds this lock, so a poisoned one only means a panicking
    // caller; the state is still consistent (every update is a single assignment).
    state
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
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
#[cfg(unix)]
fn free_bytes(path: &Path) -> std::io::Result<u64> {
    let stat = rustix::fs::statvfs(path)?;
    Ok(stat.f_bavail.saturating_mul(stat.f_frsize))
}

/// No free-space check off Unix: the writer warns, and only the disk budget applies.
#[cfg(not(unix))]
fn free_bytes(_path: &Path) -> std::io::Result<u64> {
    Err(std::io::Error::new(
        std::io::ErrorKind::Unsupported,
        "no free-space check on this platform",
    ))
}

/// An operator's recording command in the default session's trail; the command has happened,
/// so a trail that cannot take it is logged, not an error.
fn audit(hub: &SessionHub, action: String) {
    if let Err(e) = hub.audit_decision("", action) {
        tracing::warn!("recording command not audited: {e}");
    }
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
            sessions: None,
        }
    }

    /// Records `hub`'s session records and audit trails, and names the default session's case
    /// in each recording's metadata.
    pub fn with_sessions(mut self, hub: SessionHub) -> Self {
        self.sessions = Some(hub);
        self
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
        if let Some(hub) = &self.sessions
            && let Ok(snapshot) = hub.snapshot("")
            && let Some(case) = snapshot.record.case
        {
            meta.case_id = Some(case.case_id);
        }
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
            sessions: self.sessions.clone(),
            watch: SessionWatch::default(),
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

    /// [`Self::start`] on an operator's command, written in the default session's audit trail
    /// as `hub`'s actor (the control service's operator, a console operator by name).
    pub fn start_audited(&self, hub: &SessionHub) -> Result<PathBuf, RecorderError> {
        let path = self.start()?;
        audit(hub, format!("recording started: {}", path.display()));
        Ok(path)
    }

    /// [`Self::stop`] on an operator's command, audited as [`Self::start_audited`] is.
    pub fn stop_audited(&self, hub: &SessionHub) -> Result<RecorderStatus, RecorderError> {
        let status = self.stop()?;
        audit(
            hub,
            format!(
                "recording stopped: {} ({} frames, {} updates, {} records dropped, {} B)",
                status
                    .path
                    .as_ref()
                    .map_or_else(String::new, |p| p.display().to_string()),
                status.frames,
                status.updates,
                status.records_dropped,
                status.bytes_written
            ),
        );
        Ok(status)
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
        let Ok(reason) = active.thread.join() else {
            return Err(RecorderError::WriterPanicked);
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
                active
                    .counters
                    .records_dropped
                    .fetch_add(1, Ordering::Relaxed);
                if is_frame {
                    active
                        .counters
                        .frames_dropped
                        .fetch_add(1, Ordering::Relaxed);
                }
            }
            // The writer stopped by itself; `status` reports why.
            Err(TrySendError::Disconnected(_)) => {}
        }
    }

    /// A session record (calibration, registration, audit entry ...) for the `/session`
    /// channel, at the recorder's time.
    pub fn session_record(&self, kind: &str, session_id: Option<&str>, record: serde_json::Value) {
        self.offer(Record::Session {
            time_ns: self.clock.now_ns(),
            kind: kind.to_string(),
            session_id: session_id.map(str::to_string),
            record,
        });
    }

    /// Whether a recording runs (one that stopped by itself does not).
    pub fn is_recording(&self) -> bool {
        lock(&self.state)
            .active
            .as_ref()
            .is_some_and(|a| !a.thread.is_finished())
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
    sessions: Option<SessionHub>,
    watch: SessionWatch,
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
        let Self {
            writer,
            counters,
            size,
            ..
        } = self;
        match writer.finish() {
            Ok((mut out, stats)) => {
                let flushed = out.flush();
                counters.frames.store(stats.frames, Ordering::Relaxed);
                counters.updates.store(stats.updates, Ordering::Relaxed);
                counters
                    .bytes_written
                    .store(size.load(Ordering::Relaxed), Ordering::Relaxed);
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
        self.counters
            .updates
            .store(stats.updates, Ordering::Relaxed);
        self.counters
            .bytes_written
            .store(self.size.load(Ordering::Relaxed), Ordering::Relaxed);
    }

    /// The session records that changed since the last poll, at the recorder's time.
    fn session_changes(&mut self) -> Vec<Record> {
        let Some(hub) = &self.sessions else {
            return Vec::new();
        };
        let time_ns = self.clock.now_ns();
        let mut changes = Vec::new();
        for id in hub.session_ids() {
            let (Ok(snapshot), Ok(audit)) = (hub.snapshot(&id), hub.audit(&id)) else {
                continue;
            };
            changes.extend(self.watch.session(&snapshot.record, &audit));
        }
        for device in self.watch.devices_seen() {
            if let Ok(snapshot) = hub.device_snapshot(&device) {
                changes.extend(self.watch.device(&snapshot.record));
            }
        }
        changes
            .into_iter()
            .map(|c| Record::Session {
                time_ns,
                kind: c.kind.to_string(),
                session_id: c.session_id,
                record: c.record,
            })
            .collect()
    }

    /// Writes a `/recorder/dropped` message when records were dropped since the last one.
    fn note_drops(
        &mut self,
        noted: &mut (u64, u64),
    ) -> Result<(), surgnav_recording::RecordingError> {
        let dropped = (
            self.counters.records_dropped.load(Ordering::Relaxed),
            self.counters.frames_dropped.load(Ordering::Relaxed),
        );
        if dropped != *noted {
            self.writer.dropped(
                self.clock.now_ns(),
                dropped.0 - noted.0,
                dropped.1 - noted.1,
                dropped.0,
            )?;
            *noted = dropped;
        }
        Ok(())
    }

    fn write_all(&mut self) -> StopReason {
        let mut noted_dropped = (0u64, 0u64);
        let mut written = 0u64;
        let mut next_poll = Instant::now();
        let mut next_flush = Instant::now() + FLUSH_EVERY;
        let mut backlog: Vec<Record> = Vec::new();
        loop {
            let now = Instant::now();
            if now >= next_poll {
                next_poll = now + SESSION_POLL;
                // Oldest first: `backlog` is taken from its end.
                let mut changes = self.session_changes();
                changes.reverse();
                changes.append(&mut backlog);
                backlog = changes;
            }
            if now >= next_flush {
                next_flush = now + FLUSH_EVERY;
                if let Err(e) = self.writer.flush() {
                    return StopReason::WriteFailed {
                        message: e.to_string(),
                    };
                }
                self.note(self.writer.stats());
            }
            let record = match backlog.pop() {
                Some(record) => record,
                None => match self.receiver.recv_timeout(SESSION_POLL) {
                    Ok(record) => record,
                    Err(RecvTimeoutError::Timeout) => continue,
                    Err(RecvTimeoutError::Disconnected) => {
                        // What changed since the last poll goes in before the file is closed.
                        backlog = self.session_changes();
                        backlog.reverse();
                        match backlog.pop() {
                            Some(record) => record,
                            None => break,
                        }
                    }
                },
            };
            if let Record::Frame { device, .. } = &record {
                self.watch.saw_device(device);
            }
            if let Err(e) = self.note_drops(&mut noted_dropped) {
                return StopReason::WriteFailed {
                    message: e.to_string(),
                };
            }
            let result = match record {
                Record::Frame {
                    device,
                    frame,
                    intrinsics,
                } => self.writer.camera_frame(&device, &frame, &intrinsics),
                Record::HeadPose { device, pose } => {
                    let wire = v1::HeadPose::from(&pose).encode_to_vec();
                    self.writer.head_pose(
                        &device,
                        &pose,
                        WireMessage {
                            schema: HEAD_POSE_SCHEMA,
                            bytes: &wire,
                        },
                    )
                }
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
        // Drops since the last record written are in the file too.
        if let Err(e) = self.note_drops(&mut noted_dropped) {
            return StopReason::WriteFailed {
                message: e.to_string(),
            };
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
        // The frame's own intrinsics when it reported some (replayed as its override).
        let received = frame.intrinsics_override.unwrap_or(*intrinsics);
        let result = self.inner.process(frame, intrinsics);
        self.recorder.offer(Record::Frame {
            device: self.device.clone(),
            frame: kept,
            intrinsics: received,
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

    fn head_pose_received(&self, device_id: &str, pose: &HeadPose) {
        self.inner.head_pose_received(device_id, pose);
        if self.recorder.is_recording() {
            self.recorder.offer(Record::HeadPose {
                device: device_id.to_string(),
                pose: *pose,
            });
        }
    }

    fn devices(&self) -> Option<crate::devices::DeviceRegistry> {
        self.inner.devices()
    }

    fn clock(&self) -> Option<UnixClock> {
        self.inner.clock()
    }
}

/// Why a recorded update cannot be read back.
#[derive(Debug, thiserror::Error)]
pub enum RecordedUpdateError {
    #[error("malformed surgnav.v1.TrackingUpdate: {0}")]
    Malformed(#[from] prost::DecodeError),
    #[error(transparent)]
    Invalid(#[from] surgnav_proto::ConversionError),
}

/// A recorded `surgnav.v1.TrackingUpdate` read back.
pub fn decode_update(wire: &[u8]) -> Result<TrackingUpdate, RecordedUpdateError> {
    let message = v1::TrackingUpdate::decode(wire)?;
    Ok(TrackingUpdate::try_from(&message)?)
}

/// `update` as a headset (and a recording) receives it: through the wire's encoding, so a
/// replayed update compares exactly with a recorded one.
pub fn as_received(update: &TrackingUpdate) -> Result<TrackingUpdate, RecordedUpdateError> {
    Ok(TrackingUpdate::try_from(&v1::TrackingUpdate::from(update))?)
}

/// The application's digest as the session hub keeps it (`application <path>`, `mesh <path>`,
/// `landmarks`, by SHA-256), as a recording's metadata.
pub fn application_record(digest: &BTreeMap<String, String>) -> ApplicationRecord {
    let mut record = ApplicationRecord::default();
    for (name, sha256) in digest {
        if let Some(path) = name.strip_prefix("application ") {
            record.path = path.to_string();
            record.sha256 = sha256.clone();
        } else if let Some(path) = name.strip_prefix("mesh ") {
            record.meshes.push((path.to_string(), sha256.clone()));
        } else {
            record.meshes.push((name.clone(), sha256.clone()));
        }
    }
    record
}

/// One change of a session or device record, for the `/session` channel.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionChange {
    /// `calibration`, `capture`, `registration`, `verification`, `print_scale`, `case`,
    /// `device` or `audit`.
    pub kind: &'static str,
    pub session_id: Option<String>,
    pub record: serde_json::Value,
}

#[derive(Debug, Default)]
struct SeenSession {
    audit_entries: usize,
    calibrations: BTreeMap<String, serde_json::Value>,
    landmarks: Option<serde_json::Value>,
    registration: Option<serde_json::Value>,
    verifications: usize,
    print_scale: Option<serde_json::Value>,
    case: Option<serde_json::Value>,
}

/// What the recording has of each session and device record, so that each poll writes only
/// what changed: the first poll writes everything in force, later ones each new calibration,
/// the landmark list when it changes (an undo shortens it), the registration, each new
/// verification and audit entry, and a device's record when a step of it was accepted.
#[derive(Debug, Default)]
pub struct SessionWatch {
    sessions: BTreeMap<String, SeenSession>,
    devices: BTreeMap<String, Option<serde_json::Value>>,
}

fn json<T: serde::Serialize>(value: &T) -> serde_json::Value {
    // The session and device records are plain data (the state directory's files).
    serde_json::to_value(value).unwrap_or(serde_json::Value::Null)
}

impl SessionWatch {
    /// The changes of one session since the last call.
    pub fn session(&mut self, record: &SessionRecord, audit: &[AuditEntry]) -> Vec<SessionChange> {
        let id = record.session_id.clone();
        let seen = self.sessions.entry(id.clone()).or_default();
        let mut changes = Vec::new();
        let mut change = |kind: &'static str, record: serde_json::Value| {
            changes.push(SessionChange {
                kind,
                session_id: Some(id.clone()),
                record,
            });
        };
        for (tool, calibration) in &record.calibrations {
            let now = json(calibration);
            if seen.calibrations.get(tool) != Some(&now) {
                change(
                    "calibration",
                    serde_json::json!({"tool": tool, "calibration": now}),
                );
                seen.calibrations.insert(tool.clone(), now);
            }
        }
        seen.calibrations
            .retain(|tool, _| record.calibrations.contains_key(tool));
        let mut whole =
            |kind: &'static str, slot: &mut Option<serde_json::Value>, now: serde_json::Value| {
                if slot.as_ref() != Some(&now) {
                    change(kind, now.clone());
                    *slot = Some(now);
                }
            };
        whole("capture", &mut seen.landmarks, json(&record.landmarks));
        whole(
            "registration",
            &mut seen.registration,
            json(&record.registration),
        );
        whole(
            "print_scale",
            &mut seen.print_scale,
            json(&record.print_scale),
        );
        whole("case", &mut seen.case, json(&record.case));
        // Verifications and the audit trail only grow.
        for verification in record.verifications.iter().skip(seen.verifications) {
            change("verification", json(verification));
        }
        seen.verifications = record.verifications.len();
        for entry in audit.iter().skip(seen.audit_entries) {
            change("audit", json(entry));
        }
        seen.audit_entries = audit.len();
        changes
    }

    /// Notes a device whose frames are recorded: its record is watched from then on.
    pub fn saw_device(&mut self, device_id: &str) {
        if !self.devices.contains_key(device_id) {
            self.devices.insert(device_id.to_string(), None);
        }
    }

    pub fn devices_seen(&self) -> Vec<String> {
        self.devices.keys().cloned().collect()
    }

    /// The device's record, when it changed since the last call (an accepted camera
    /// calibration or time offset, a session joined).
    pub fn device(&mut self, record: &DeviceRecord) -> Option<SessionChange> {
        let now = json(record);
        let slot = self.devices.entry(record.device_id.clone()).or_default();
        if slot.as_ref() == Some(&now) {
            return None;
        }
        *slot = Some(now.clone());
        Some(SessionChange {
            kind: "device",
            session_id: None,
            record: now,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::session::audit::Actor;

    fn entry(seq: u64, action: &str) -> AuditEntry {
        AuditEntry {
            seq,
            unix_ms: 1000 + seq,
            actor: Actor::Operator,
            action: action.into(),
            before_sha256: String::new(),
            after_sha256: String::new(),
        }
    }

    fn kinds(changes: &[SessionChange]) -> Vec<&'static str> {
        changes.iter().map(|c| c.kind).collect()
    }

    fn record() -> SessionRecord {
        serde_json::from_value(serde_json::json!({
            "schema": 1, "session_id": "s", "application_name": "app",
            "calibrations": {}, "landmarks": [], "registration": null, "verifications": []
        }))
        .unwrap()
    }

    #[test]
    fn a_watch_writes_what_is_in_force_first_then_only_changes() {
        let mut watch = SessionWatch::default();
        let first = watch.session(&record(), &[entry(1, "start case")]);
        assert_eq!(
            kinds(&first),
            ["capture", "registration", "print_scale", "case", "audit"]
        );
        assert!(
            watch
                .session(&record(), &[entry(1, "start case")])
                .is_empty()
        );
        let trail = [entry(1, "start case"), entry(2, "capture")];
        let later = watch.session(&record(), &trail);
        assert_eq!(kinds(&later), ["audit"]);
        assert_eq!(later[0].record["action"], "capture");
        assert_eq!(later[0].session_id.as_deref(), Some("s"));
    }

    #[test]
    fn a_device_record_is_written_when_it_changes() {
        let mut watch = SessionWatch::default();
        watch.saw_device("hl2");
        assert_eq!(watch.devices_seen(), ["hl2"]);
        let mut record = DeviceRecord::empty("hl2");
        assert!(watch.device(&record).is_some());
        assert!(watch.device(&record).is_none());
        record.last_session = Some("s".into());
        assert_eq!(watch.device(&record).map(|c| c.kind), Some("device"));
    }

    #[test]
    fn the_application_digest_names_the_file_and_its_meshes() {
        let digest = BTreeMap::from([
            ("application /a/app.toml".to_string(), "aa".to_string()),
            ("mesh /a/skull.stl".to_string(), "bb".to_string()),
            ("landmarks".to_string(), "cc".to_string()),
        ]);
        let record = application_record(&digest);
        assert_eq!(record.path, "/a/app.toml");
        assert_eq!(record.sha256, "aa");
        assert!(
            record
                .meshes
                .contains(&("/a/skull.stl".into(), "bb".into()))
        );
        assert!(record.meshes.contains(&("landmarks".into(), "cc".into())));
    }
}
