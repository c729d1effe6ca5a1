//! The devices' side of the session hub: per headset, its stream of stamped camera poses,
//! what its record puts in force (accepted intrinsics per camera, the accepted time offset),
//! and its calibration steps ([`super::device_steps`]), fed by its processor. Accepting a
//! step writes the device record ([`crate::devices`]) and takes effect from the device's
//! next frame.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};

use nalgebra::Isometry3;
use surgnav_core::camera::Intrinsics;
use surgnav_core::frame::{CameraFrame, WorldTracking};
use surgnav_core::frame_intrinsics::{DEFAULT_DRIFT_BOUND, IntrinsicsDrift, frame_intrinsics};
use surgnav_core::session::DeviceRecord;
use surgnav_core::systematic::pose_stream::{PoseStream, TimeOffsetCompensation};
use surgnav_core::systematic::time_offset::TimeOffsetConfig;
use surgnav_vision::camera_calibration::{CharucoBoardConfig, CollectorConfig};
use tokio::sync::watch;
use tracing::{error, info};

use super::device_step::{DeviceFrame, DevicePoses, DeviceStep, DeviceStepKind, DeviceStepStatus};
use crate::devices::DeviceRegistry;

/// How long a two-divot print-scale estimate may take, s.
pub const DIVOT_PRINT_SCALE_DURATION_S: f64 = 120.0;
use super::state::SessionError;

/// Stamped camera poses kept per device: 10 s at 60 Hz.
const POSE_STREAM_CAPACITY: usize = 600;
/// How far a query may reach past the newest (or oldest) stamped pose, holding it: a
/// compensation for a pose that is early (negative offset) reaches into the future by the
/// offset; beyond this the frame keeps its stamped pose.
const POSE_STREAM_MARGIN_NS: i64 = 50_000_000;
/// Longest camera calibration collection by default, s.
pub const DEFAULT_CAMERA_CALIBRATION_S: f64 = 120.0;
/// Headset capture time a time-offset estimate spans by default, s (the estimator wants
/// 60 frames at least: 2 s at 30 Hz; more head motion makes it surer).
pub const DEFAULT_TIME_OFFSET_S: f64 = 6.0;

/// How the device steps are set up (the server's; the board may come from the application).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DeviceStepConfig {
    pub board: CharucoBoardConfig,
    pub collector: CollectorConfig,
    pub time_offset: TimeOffsetConfig,
    /// A time-offset step fails when its body is not seen for this long, s.
    pub wait_timeout_s: f64,
}

impl Default for DeviceStepConfig {
    fn default() -> Self {
        Self {
            board: super::device_steps::DEFAULT_BOARD,
            collector: CollectorConfig::default(),
            time_offset: TimeOffsetConfig::default(),
            wait_timeout_s: 10.0,
        }
    }
}

/// What a device's record puts in force for its frames.
#[derive(Debug, Clone, Default)]
pub(super) struct InForce {
    pub(super) intrinsics: BTreeMap<u32, Intrinsics>,
    pub(super) compensation: Option<TimeOffsetCompensation>,
}

impl InForce {
    fn of(record: Option<&DeviceRecord>) -> Self {
        let Some(record) = record else {
            return Self::default();
        };
        Self {
            intrinsics: record
                .cameras
                .iter()
                .map(|(id, c)| (*id, c.intrinsics))
                .collect(),
            compensation: record.time_offset.as_ref().map(|t| TimeOffsetCompensation {
                offset_ns: t.offset_ns(),
            }),
        }
    }
}

/// One device's live state. Locks are taken in field order (poses before steps).
pub struct DeviceCell {
    device_id: String,
    poses: Mutex<PoseStream>,
    /// The latest step of each kind (running or finished), since the server started.
    pub(super) steps: Mutex<BTreeMap<DeviceStepKind, Box<dyn DeviceStep>>>,
    pub(super) in_force: Mutex<InForce>,
    /// The intrinsics the headset announced per camera (from its frames).
    pub(super) announced: Mutex<BTreeMap<u32, Intrinsics>>,
    /// Frames whose pose the compensation could not interpolate (kept as stamped).
    compensation_misses: AtomicU64,
    pub(super) progress: watch::Sender<u64>,
}

pub(super) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

impl DeviceCell {
    fn new(device_id: &str, record: Option<&DeviceRecord>) -> Self {
        Self {
            device_id: device_id.to_owned(),
            poses: Mutex::new(PoseStream::new(POSE_STREAM_CAPACITY, POSE_STREAM_MARGIN_NS)),
            steps: Mutex::new(BTreeMap::new()),
            in_force: Mutex::new(InForce::of(record)),
            announced: Mutex::new(BTreeMap::new()),
            compensation_misses: AtomicU64::new(0),
            progress: watch::channel(0).0,
        }
    }

    pub fn device_id(&self) -> &str {
        &self.device_id
    }

    /// Starts the work the device's steps handed out (a camera calibration over its views),
    /// each on a thread of its own, outside every lock: the device's tracking and the calls on
    /// it go on meanwhile. The result goes back to the step that is still the same one
    /// (`step_id`); watchers hear of it.
    pub(super) fn start_work(self: &Arc<Self>, now_ns: i64) {
        let work: Vec<_> = lock(&self.steps)
            .iter_mut()
            .filter_map(|(kind, step)| Some((*kind, step.step_id().to_owned(), step.take_work()?)))
            .collect();
        for (kind, step_id, work) in work {
            let cell = Arc::clone(self);
            let spawned = std::thread::Builder::new()
                .name(format!("{}-work", kind.name()))
                .spawn(move || {
                    let done = work();
                    let changed = lock(&cell.steps)
                        .get_mut(&kind)
                        .filter(|step| step.step_id() == step_id)
                        .is_some_and(|step| step.complete_work(done, now_ns));
                    if changed {
                        cell.changed();
                    }
                });
            if let Err(e) = spawned {
                error!(
                    step = kind.name(),
                    "the step's work could not start ({e}): cancel the step and start it again"
                );
            }
        }
    }

    pub(super) fn changed(&self) {
        self.progress.send_modify(|n| *n += 1);
    }

    /// A received frame's stamped pose joins the stream (out-of-order frames, and frames
    /// without a world pose, are left out).
    pub fn frame_received(&self, frame: &CameraFrame) {
        if let Some(hmd_from_camera) = frame.known_hmd_from_camera() {
            let _ = lock(&self.poses).push(frame.capture_time_ns, *hmd_from_camera);
        }
    }

    /// Readies a frame for the pipeline: the device's accepted intrinsics for its camera
    /// (when they are for the frame's image size), moved as the frame's own reported
    /// intrinsics (`intrinsics_override`, an autofocus change) say, within
    /// [`DEFAULT_DRIFT_BOUND`]; its pose re-stamped with the accepted time offset; and offers
    /// it to the device's running steps (its grey image made once, only when one of them
    /// looks at images). A frame without a world pose is offered to no step and not
    /// re-stamped. `announced` are the intrinsics the headset announced for the frame's
    /// camera (the frame's own when the camera was not announced).
    ///
    /// Refused (nothing offered to the steps) when the frame's reported intrinsics moved
    /// further than a focus change can move them.
    pub fn prepare(
        &self,
        frame: &mut CameraFrame,
        announced: &Intrinsics,
        now_ns: i64,
    ) -> Result<Intrinsics, IntrinsicsDrift> {
        lock(&self.announced).insert(frame.camera_id, *announced);
        let in_force = lock(&self.in_force).clone();
        let world_known = frame.world_tracking == WorldTracking::Tracked;
        if let Some(c) = in_force
            .compensation
            .filter(|c| c.offset_ns != 0 && world_known)
        {
            match c.hmd_from_camera(&lock(&self.poses), frame.capture_time_ns) {
                Ok(pose) => frame.hmd_from_camera = pose,
                Err(_) => {
                    self.compensation_misses.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
        let intrinsics = in_force
            .intrinsics
            .get(&frame.camera_id)
            .filter(|k| {
                (k.width_px(), k.height_px()) == (frame.image.width_px(), frame.image.height_px())
            })
            .copied()
            .unwrap_or(*announced);
        let intrinsics = match &frame.intrinsics_override {
            Some(reported) => {
                frame_intrinsics(&intrinsics, announced, reported, &DEFAULT_DRIFT_BOUND)?
            }
            None => intrinsics,
        };
        let mut steps = lock(&self.steps);
        if world_known && steps.values().any(|s| s.wants_images(frame.camera_id)) {
            let changed = match surgnav_vision::to_gray(&frame.image) {
                Ok(gray) => {
                    let image = gray.view();
                    let device_frame = DeviceFrame {
                        camera_id: frame.camera_id,
                        sequence: frame.sequence,
                        capture_time_ns: frame.capture_time_ns,
                        image: &image,
                        intrinsics: &intrinsics,
                        hmd_from_camera: &frame.hmd_from_camera,
                        now_ns,
                    };
                    steps
                        .values_mut()
                        .filter(|s| s.wants_images(frame.camera_id))
                        .fold(false, |changed, s| s.offer_frame(&device_frame) | changed)
                }
                Err(_) => false,
            };
            drop(steps);
            if changed {
                self.changed();
            }
        }
        Ok(intrinsics)
    }

    /// Offers a frame's raw, unambiguous body poses (camera frame) to the running steps.
    pub fn observe(
        &self,
        capture_time_ns: i64,
        camera_from_bodies: &[(String, Isometry3<f64>)],
        now_ns: i64,
    ) {
        let stream = lock(&self.poses);
        let poses = DevicePoses {
            capture_time_ns,
            camera_from_bodies,
            stream: &stream,
            now_ns,
        };
        let changed = lock(&self.steps)
            .values_mut()
            .filter(|s| s.is_collecting())
            .fold(false, |changed, s| s.offer_poses(&poses) | changed);
        drop(stream);
        if changed {
            self.changed();
        }
    }

    fn tick(&self, now_ns: i64) {
        let stream = lock(&self.poses);
        let changed = lock(&self.steps)
            .values_mut()
            .fold(false, |changed, s| s.tick(now_ns, &stream) | changed);
        drop(stream);
        if changed {
            self.changed();
        }
    }

    pub fn compensation_misses(&self) -> u64 {
        self.compensation_misses.load(Ordering::Relaxed)
    }
}

/// The hub's device state.
pub(crate) struct Devices {
    pub registry: DeviceRegistry,
    pub config: DeviceStepConfig,
    cells: Mutex<BTreeMap<String, Arc<DeviceCell>>>,
    next_step: AtomicU64,
}

impl Devices {
    pub fn new(registry: DeviceRegistry, config: DeviceStepConfig) -> Self {
        Self {
            registry,
            config,
            cells: Mutex::new(BTreeMap::new()),
            next_step: AtomicU64::new(1),
        }
    }

    /// The device's cell, made (from its record) on first use.
    pub fn cell(&self, device_id: &str) -> Arc<DeviceCell> {
        let mut cells = lock(&self.cells);
        Arc::clone(cells.entry(device_id.to_owned()).or_insert_with(|| {
            let record = self.registry.get(device_id);
            if let Some(r) = &record {
                if !r.cameras.is_empty() || r.time_offset.is_some() {
                    info!(
                        device = device_id,
                        cameras = ?r.cameras.keys().collect::<Vec<_>>(),
                        time_offset_ms = r.time_offset.as_ref().map(|t| t.offset_ms),
                        "device record in force: accepted intrinsics and time offset"
                    );
                }
            }
            Arc::new(DeviceCell::new(device_id, record.as_ref()))
        }))
    }

    pub(super) fn existing(&self, device_id: &str) -> Result<Arc<DeviceCell>, SessionError> {
        if device_id.is_empty() {
            return Err(SessionError::field(
                "device_id",
                "missing (name the headset)",
            ));
        }
        let cells = lock(&self.cells);
        cells
            .get(device_id)
            .cloned()
            .ok_or_else(|| SessionError::DeviceNotSeen {
                device_id: device_id.to_owned(),
                seen: cells.keys().cloned().collect(),
            })
    }

    pub fn tick(&self, now_ns: i64) {
        let cells: Vec<_> = lock(&self.cells).values().cloned().collect();
        for cell in cells {
            cell.tick(now_ns);
            cell.start_work(now_ns);
        }
    }

    /// A new step id of `kind`, unique in this run.
    pub(super) fn step_id(&self, kind: DeviceStepKind) -> String {
        format!(
            "{}-{}",
            kind.id_prefix(),
            self.next_step.fetch_add(1, Ordering::Relaxed)
        )
    }
}

/// A device as the operator sees it.
#[derive(Debug, Clone)]
pub struct DeviceSnapshot {
    /// Its record (an empty one for a device seen in this run only).
    pub record: DeviceRecord,
    /// Its file, when the server keeps a state directory.
    pub file: Option<std::path::PathBuf>,
    /// Its latest step of each kind since the server started.
    pub steps: Vec<DeviceStepStatus>,
}
