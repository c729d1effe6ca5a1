//! The devices' side of the session hub: per headset, its stream of stamped camera poses,
//! what its record puts in force (accepted intrinsics per camera, the accepted time offset),
//! and its calibration steps ([`super::device_steps`]), fed by its processor. Accepting a
//! step writes the device record ([`super::devices`]) and takes effect from the device's
//! next frame.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};

use nalgebra::{Isometry3, Point3};
use surgnav_config::BodyKind;
use surgnav_core::camera::Intrinsics;
use surgnav_core::frame::CameraFrame;
use surgnav_core::session::{CameraCalibrationStatus, DeviceRecord, TimeOffsetStatus};
use surgnav_core::systematic::pose_stream::{PoseStream, TimeOffsetCompensation};
use surgnav_core::systematic::time_offset::{StaticBodySample, TimeOffsetConfig};
use surgnav_vision::camera_calibration::{CharucoBoardConfig, CollectorConfig};
use tokio::sync::watch;
use tracing::{info, warn};

use super::device_steps::{CameraRun, TimeOffsetRun};
use super::devices::{DeviceRegistry, unix_ms_now};
use super::hub::SessionHub;
use super::print_scale_step::{
    DEFAULT_PRINT_SCALE_FRAMES, DivotCaptureConfig, PrintScaleRun, divot_capture,
};

/// How long a two-divot print-scale estimate may take, s.
pub const DIVOT_PRINT_SCALE_DURATION_S: f64 = 120.0;
use super::state::SessionError;
use surgnav_core::session::{PrintScaleRecord, PrintScaleStatus};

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
struct InForce {
    intrinsics: BTreeMap<u32, Intrinsics>,
    compensation: Option<TimeOffsetCompensation>,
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

/// One device's live state. Locks are taken in field order (poses before time offset).
pub struct DeviceCell {
    device_id: String,
    poses: Mutex<PoseStream>,
    camera: Mutex<Option<CameraRun>>,
    time_offset: Mutex<Option<TimeOffsetRun>>,
    print_scale: Mutex<Option<PrintScaleRun>>,
    in_force: Mutex<InForce>,
    /// The intrinsics the headset announced per camera (from its frames).
    announced: Mutex<BTreeMap<u32, Intrinsics>>,
    /// Frames whose pose the compensation could not interpolate (kept as stamped).
    compensation_misses: AtomicU64,
    progress: watch::Sender<u64>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

impl DeviceCell {
    fn new(device_id: &str, record: Option<&DeviceRecord>) -> Self {
        Self {
            device_id: device_id.to_owned(),
            poses: Mutex::new(PoseStream::new(POSE_STREAM_CAPACITY, POSE_STREAM_MARGIN_NS)),
            camera: Mutex::new(None),
            time_offset: Mutex::new(None),
            print_scale: Mutex::new(None),
            in_force: Mutex::new(InForce::of(record)),
            announced: Mutex::new(BTreeMap::new()),
            compensation_misses: AtomicU64::new(0),
            progress: watch::channel(0).0,
        }
    }

    pub fn device_id(&self) -> &str {
        &self.device_id
    }

    fn changed(&self) {
        self.progress.send_modify(|n| *n += 1);
    }

    /// A received frame's stamped pose joins the stream (out-of-order frames are left out).
    pub fn frame_received(&self, frame: &CameraFrame) {
        let _ = lock(&self.poses).push(frame.capture_time_ns, frame.hmd_from_camera);
    }

    /// Readies a frame for the pipeline: the device's accepted intrinsics for its camera
    /// (when they are for the frame's image size), its pose re-stamped with the accepted
    /// time offset; and offers it to a running camera calibration. `announced` are the
    /// intrinsics the headset gave for the frame.
    pub fn prepare(
        &self,
        frame: &mut CameraFrame,
        announced: &Intrinsics,
        now_ns: i64,
    ) -> Intrinsics {
        lock(&self.announced).insert(frame.camera_id, *announced);
        let in_force = lock(&self.in_force).clone();
        if let Some(c) = in_force.compensation.filter(|c| c.offset_ns != 0) {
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
        let mut scale = lock(&self.print_scale);
        if let Some(run) = scale.as_mut().filter(|r| r.is_collecting()) {
            let measured = run.tracker().and_then(|tracker| {
                let gray = surgnav_vision::to_gray(&frame.image).ok()?;
                tracker
                    .process(
                        &gray.view(),
                        &intrinsics,
                        frame.capture_time_ns,
                        Some(&frame.hmd_from_camera),
                    )
                    .ok()
            });
            let changed = measured.is_some_and(|m| run.offer(&m));
            drop(scale);
            if changed {
                self.changed();
            }
        } else {
            drop(scale);
        }
        let mut camera = lock(&self.camera);
        if let Some(run) = camera
            .as_mut()
            .filter(|r| r.is_collecting() && r.camera_id() == frame.camera_id)
        {
            let changed = match surgnav_vision::to_gray(&frame.image) {
                Ok(gray) => run.offer(frame.sequence, &gray.view(), now_ns),
                Err(_) => false,
            };
            drop(camera);
            if changed {
                self.changed();
            }
        }
        intrinsics
    }

    /// Offers a frame's raw, unambiguous body poses (camera frame) to a running time-offset
    /// estimate.
    pub fn observe(
        &self,
        capture_time_ns: i64,
        camera_from_bodies: &[(String, Isometry3<f64>)],
        now_ns: i64,
    ) {
        let scale_changed = lock(&self.print_scale)
            .as_mut()
            .is_some_and(|r| r.offer_poses(camera_from_bodies, now_ns));
        if scale_changed {
            self.changed();
        }
        let poses = lock(&self.poses);
        let mut run = lock(&self.time_offset);
        let Some(run) = run.as_mut().filter(|r| r.is_collecting()) else {
            return;
        };
        let Some((_, camera_from_body)) =
            camera_from_bodies.iter().find(|(b, _)| b == run.body_id())
        else {
            return;
        };
        let sample = StaticBodySample {
            capture_time_ns,
            camera_from_body: *camera_from_body,
        };
        if run.offer(sample, &poses, now_ns) {
            drop(poses);
            self.changed();
        }
    }

    fn tick(&self, now_ns: i64) {
        let mut changed = lock(&self.camera).as_mut().is_some_and(|r| r.tick(now_ns));
        changed |= lock(&self.print_scale)
            .as_mut()
            .is_some_and(|r| r.tick(now_ns));
        {
            let poses = lock(&self.poses);
            changed |= lock(&self.time_offset)
                .as_mut()
                .is_some_and(|r| r.tick(&poses, now_ns));
        }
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

    fn existing(&self, device_id: &str) -> Result<Arc<DeviceCell>, SessionError> {
        if device_id.is_empty() {
            return Err(SessionError::Invalid(
                "surgnav.v1.DeviceRef.device_id: missing (name the headset)".to_owned(),
            ));
        }
        let cells = lock(&self.cells);
        cells.get(device_id).cloned().ok_or_else(|| {
            SessionError::NotFound(format!(
                "device {device_id:?} has not connected since the server started; connected or seen: {:?}",
                cells.keys().collect::<Vec<_>>()
            ))
        })
    }

    pub fn tick(&self, now_ns: i64) {
        let cells: Vec<_> = lock(&self.cells).values().cloned().collect();
        for cell in cells {
            cell.tick(now_ns);
        }
    }

    fn step_id(&self, prefix: &str) -> String {
        format!(
            "{prefix}-{}",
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
    /// Its latest steps since the server started.
    pub camera_calibration: Option<CameraCalibrationStatus>,
    pub time_offset: Option<TimeOffsetStatus>,
    pub print_scale: Option<PrintScaleStatus>,
}

fn not_ready(m: String) -> SessionError {
    SessionError::NotReady(m)
}

impl SessionHub {
    /// The device's cell (made on first use).
    pub fn device(&self, device_id: &str) -> Arc<DeviceCell> {
        self.devices().cell(device_id)
    }

    /// The registry of device records this hub writes.
    pub fn device_registry(&self) -> &DeviceRegistry {
        &self.devices().registry
    }

    /// Starts a camera calibration of `device_id`'s camera (`None`: its only camera); the
    /// device must have streamed that camera since the server started.
    pub fn start_camera_calibration(
        &self,
        device_id: &str,
        camera_id: Option<u32>,
        duration_s: Option<f64>,
    ) -> Result<CameraCalibrationStatus, SessionError> {
        let devices = self.devices();
        let cell = devices.existing(device_id)?;
        let announced = lock(&cell.announced).clone();
        let camera_id = match camera_id {
            Some(id) => id,
            None => match announced.keys().copied().collect::<Vec<_>>()[..] {
                [only] => only,
                [] => {
                    return Err(not_ready(format!(
                        "device {device_id:?} has sent no frame yet: start its camera stream first"
                    )));
                }
                ref several => {
                    return Err(SessionError::Invalid(format!(
                        "device {device_id:?} streams cameras {several:?}: name one (camera_id)"
                    )));
                }
            },
        };
        let Some(k) = announced.get(&camera_id).copied() else {
            return Err(not_ready(format!(
                "device {device_id:?} has sent no frame of camera {camera_id} (it streamed {:?})",
                announced.keys().collect::<Vec<_>>()
            )));
        };
        let duration_s = duration_s.unwrap_or(DEFAULT_CAMERA_CALIBRATION_S);
        if !(duration_s.is_finite() && duration_s > 0.0) {
            return Err(SessionError::Invalid(format!(
                "surgnav.v1.StartCameraCalibration.duration_s: {duration_s} must be positive"
            )));
        }
        let mut camera = lock(&cell.camera);
        if let Some(run) = camera.as_ref().filter(|r| r.is_collecting()) {
            return Err(not_ready(format!(
                "camera calibration {} of device {device_id:?} is still collecting: finish or cancel it first",
                run.calibration_id()
            )));
        }
        let now_ns = self.now_ns();
        let run = CameraRun::new(
            devices.step_id("camera"),
            device_id,
            camera_id,
            devices.config.board,
            devices.config.collector,
            k,
            duration_s,
            now_ns,
        )
        .map_err(|e| not_ready(format!("cannot calibrate with the configured board: {e}")))?;
        info!(device = device_id, camera = camera_id, calibration = run.calibration_id(),
            board = %super::device_steps::describe_board(&devices.config.board), "camera calibration started: show the board from several sides");
        let status = run.status(now_ns);
        *camera = Some(run);
        drop(camera);
        cell.changed();
        Ok(status)
    }

    fn camera_step<T>(
        &self,
        device_id: &str,
        f: impl FnOnce(&mut CameraRun, i64) -> Result<T, String>,
    ) -> Result<(T, CameraCalibrationStatus), SessionError> {
        let cell = self.devices().existing(device_id)?;
        let now_ns = self.now_ns();
        let mut camera = lock(&cell.camera);
        let run = camera.as_mut().ok_or_else(|| {
            SessionError::NotFound(format!(
                "device {device_id:?} has no camera calibration since the server started"
            ))
        })?;
        let value = f(run, now_ns).map_err(not_ready)?;
        let status = run.status(now_ns);
        drop(camera);
        cell.changed();
        Ok((value, status))
    }

    pub fn camera_calibration_status(
        &self,
        device_id: &str,
    ) -> Result<CameraCalibrationStatus, SessionError> {
        self.camera_step(device_id, |_, _| Ok(())).map(|(_, s)| s)
    }

    pub fn finish_camera_calibration(
        &self,
        device_id: &str,
    ) -> Result<CameraCalibrationStatus, SessionError> {
        self.camera_step(device_id, |r, now| r.finish(now))
            .map(|(_, s)| s)
    }

    pub fn cancel_camera_calibration(
        &self,
        device_id: &str,
    ) -> Result<CameraCalibrationStatus, SessionError> {
        self.camera_step(device_id, |r, now| r.cancel(now))
            .map(|(_, s)| s)
    }

    pub fn reject_camera_calibration(
        &self,
        device_id: &str,
    ) -> Result<CameraCalibrationStatus, SessionError> {
        self.camera_step(device_id, |r, _| r.reject())
            .map(|(_, s)| s)
    }

    /// Puts the pending intrinsics in force for the device's frames and writes its record.
    pub fn accept_camera_calibration(&self, device_id: &str) -> Result<DeviceRecord, SessionError> {
        let (record, _) = self.camera_step(device_id, |r, _| r.accept(unix_ms_now()))?;
        let cell = self.devices().existing(device_id)?;
        lock(&cell.in_force)
            .intrinsics
            .insert(record.camera_id, record.intrinsics);
        info!(device = device_id, camera = record.camera_id, rms_px = record.reprojection_rms_px,
            focal_error_pct = ?record.announced_focal_error_pct, "camera intrinsics accepted: in force for this device's frames");
        let camera_id = record.camera_id;
        self.write_device(device_id, move |r| {
            r.cameras.insert(camera_id, record);
        })
    }

    fn write_device(
        &self,
        device_id: &str,
        f: impl FnOnce(&mut DeviceRecord),
    ) -> Result<DeviceRecord, SessionError> {
        let registry = &self.devices().registry;
        registry.update(device_id, f).map_err(|e| {
            not_ready(format!(
                "in force for this run, but the device record was not written: {e}"
            ))
        })?;
        registry
            .get(device_id)
            .ok_or_else(|| SessionError::NotFound(format!("device {device_id:?} has no record")))
    }

    /// The static body a time offset is estimated on by default.
    fn default_static_body(&self) -> Result<String, SessionError> {
        let bodies = &self.application().bodies;
        bodies
            .iter()
            .find(|b| matches!(b.kind, BodyKind::StaticReference { .. }))
            .or_else(|| {
                bodies
                    .iter()
                    .find(|b| matches!(b.kind, BodyKind::PatientReference))
            })
            .map(|b| b.name.clone())
            .ok_or_else(|| {
                SessionError::Invalid(
                    "this application has no static or patient reference body: name the static body"
                        .to_owned(),
                )
            })
    }

    pub fn start_time_offset(
        &self,
        device_id: &str,
        body_id: Option<&str>,
        duration_s: Option<f64>,
    ) -> Result<TimeOffsetStatus, SessionError> {
        let devices = self.devices();
        let cell = devices.existing(device_id)?;
        let body_id = match body_id {
            Some(b) => {
                if !self.application().bodies.iter().any(|x| x.name == b) {
                    return Err(SessionError::Invalid(format!(
                        "surgnav.v1.StartTimeOffset.body_id: unknown body {b:?}; the application has {:?}",
                        self.application()
                            .bodies
                            .iter()
                            .map(|x| &x.name)
                            .collect::<Vec<_>>()
                    )));
                }
                b.to_owned()
            }
            None => self.default_static_body()?,
        };
        let duration_s = duration_s.unwrap_or(DEFAULT_TIME_OFFSET_S);
        if !(duration_s.is_finite() && duration_s > 0.0) {
            return Err(SessionError::Invalid(format!(
                "surgnav.v1.StartTimeOffset.duration_s: {duration_s} must be positive"
            )));
        }
        let mut run = lock(&cell.time_offset);
        if let Some(r) = run.as_ref().filter(|r| r.is_collecting()) {
            return Err(not_ready(format!(
                "time-offset estimate {} of device {device_id:?} is still collecting: cancel it first",
                r.estimate_id()
            )));
        }
        let new = TimeOffsetRun::new(
            devices.step_id("offset"),
            device_id,
            &body_id,
            devices.config.time_offset,
            duration_s,
            devices.config.wait_timeout_s,
            self.now_ns(),
        );
        info!(device = device_id, body = %body_id, estimate = new.estimate_id(),
            "time-offset estimate started: look at the static body and move the head naturally");
        let status = new.status();
        *run = Some(new);
        drop(run);
        cell.changed();
        Ok(status)
    }

    fn offset_step<T>(
        &self,
        device_id: &str,
        f: impl FnOnce(&mut TimeOffsetRun) -> Result<T, String>,
    ) -> Result<(T, TimeOffsetStatus), SessionError> {
        let cell = self.devices().existing(device_id)?;
        let mut run = lock(&cell.time_offset);
        let run = run.as_mut().ok_or_else(|| {
            SessionError::NotFound(format!(
                "device {device_id:?} has no time-offset estimate since the server started"
            ))
        })?;
        let value = f(run).map_err(not_ready)?;
        let status = run.status();
        cell.changed();
        Ok((value, status))
    }

    pub fn time_offset_status(&self, device_id: &str) -> Result<TimeOffsetStatus, SessionError> {
        self.offset_step(device_id, |_| Ok(())).map(|(_, s)| s)
    }

    pub fn cancel_time_offset(&self, device_id: &str) -> Result<TimeOffsetStatus, SessionError> {
        self.offset_step(device_id, TimeOffsetRun::cancel)
            .map(|(_, s)| s)
    }

    pub fn reject_time_offset(&self, device_id: &str) -> Result<TimeOffsetStatus, SessionError> {
        self.offset_step(device_id, TimeOffsetRun::reject)
            .map(|(_, s)| s)
    }

    /// Puts the pending offset in force (frames re-stamped from the pose stream) and writes
    /// the device record.
    pub fn accept_time_offset(&self, device_id: &str) -> Result<DeviceRecord, SessionError> {
        let (record, _) = self.offset_step(device_id, |r| r.accept(unix_ms_now()))?;
        let cell = self.devices().existing(device_id)?;
        lock(&cell.in_force).compensation = Some(TimeOffsetCompensation {
            offset_ns: record.offset_ns(),
        });
        info!(
            device = device_id,
            offset_ms = record.offset_ms,
            uncertainty_ms = record.uncertainty_ms,
            "time offset accepted: this device's frames are re-stamped from its pose stream"
        );
        self.write_device(device_id, move |r| r.time_offset = Some(record))
    }

    /// Starts a print-scale estimate on a multi-marker body (`None`: the application's first)
    /// seen by `device_id`; accepted, it is kept in `session_id`'s record.
    pub fn start_print_scale(
        &self,
        session_id: &str,
        device_id: &str,
        body_id: Option<&str>,
        frames: Option<usize>,
    ) -> Result<PrintScaleStatus, SessionError> {
        let devices = self.devices();
        let cell = devices.existing(device_id)?;
        let session = self.session(session_id)?;
        let session_id = session.state().session_id().to_owned();
        let app = self.application();
        let body = match body_id {
            Some(b) => app.bodies.iter().find(|x| x.name == b).ok_or_else(|| {
                SessionError::Invalid(format!(
                    "surgnav.v1.StartPrintScale.body_id: unknown body {b:?}; the application has {:?}",
                    app.bodies.iter().map(|x| &x.name).collect::<Vec<_>>()
                ))
            })?,
            None => app.bodies.iter().find(|x| x.markers.len() >= 2).ok_or_else(|| {
                SessionError::Invalid(
                    "this application has no body with two markers or more: a print scale from a body's geometry needs one".to_owned(),
                )
            })?,
        };
        let mut slot = lock(&cell.print_scale);
        if let Some(r) = slot.as_ref().filter(|r| r.is_collecting()) {
            return Err(not_ready(format!(
                "print-scale estimate {} of device {device_id:?} is still collecting: cancel it first",
                r.estimate_id()
            )));
        }
        let run = PrintScaleRun::new(
            devices.step_id("scale"),
            device_id,
            &session_id,
            app,
            body,
            frames.unwrap_or(DEFAULT_PRINT_SCALE_FRAMES),
            self.tracker_options().clone(),
        )
        .map_err(SessionError::Invalid)?;
        info!(device = device_id, body = %body.name, estimate = run.estimate_id(), "print-scale estimate started: keep the body in view");
        let status = run.status();
        *slot = Some(run);
        drop(slot);
        cell.changed();
        Ok(status)
    }

    /// Starts a print-scale estimate from two divots of known spacing on `body_id`, touched
    /// with `tool_id` (calibrated in `session_id`) and seen by `device_id`; accepted, the scale
    /// is kept for every marker of the pointer and the body in `session_id`'s record.
    pub fn start_divot_print_scale(
        &self,
        session_id: &str,
        device_id: &str,
        body_id: &str,
        tool_id: &str,
        divots: [&str; 2],
        samples_per_divot: Option<usize>,
    ) -> Result<PrintScaleStatus, SessionError> {
        let devices = self.devices();
        let cell = devices.existing(device_id)?;
        let session = self.session(session_id)?;
        let (session_id, tip) = {
            let state = session.state();
            let tip = state
                .navigation()
                .body_from_tip
                .get(tool_id)
                .map(|p| Point3::from(p.translation.vector));
            (state.session_id().to_owned(), tip)
        };
        let app = self.application();
        let mut config = DivotCaptureConfig {
            wait_s: devices.config.wait_timeout_s,
            duration_s: DIVOT_PRINT_SCALE_DURATION_S,
            ..DivotCaptureConfig::default()
        };
        if let Some(n) = samples_per_divot.filter(|n| *n > 0) {
            config.samples_per_divot = n.max(config.scale.min_samples);
        }
        let capture = divot_capture(app, body_id, tool_id, tip, divots, config)
            .map_err(|e| SessionError::Invalid(format!("surgnav.v1.StartPrintScale: {e}")))?;
        let mut slot = lock(&cell.print_scale);
        if let Some(r) = slot.as_ref().filter(|r| r.is_collecting()) {
            return Err(not_ready(format!(
                "print-scale estimate {} of device {device_id:?} is still collecting: cancel it first",
                r.estimate_id()
            )));
        }
        let run = PrintScaleRun::with_divots(
            devices.step_id("scale"),
            device_id,
            &session_id,
            app,
            capture,
            self.now_ns(),
        )
        .map_err(SessionError::Invalid)?;
        info!(device = device_id, body = body_id, divots = ?divots, estimate = run.estimate_id(),
            "print-scale estimate started: touch each divot with the pointer and hold it still");
        let status = run.status();
        *slot = Some(run);
        drop(slot);
        cell.changed();
        Ok(status)
    }

    fn scale_step<T>(
        &self,
        device_id: &str,
        f: impl FnOnce(&mut PrintScaleRun) -> Result<T, String>,
    ) -> Result<(T, PrintScaleStatus), SessionError> {
        let cell = self.devices().existing(device_id)?;
        let mut slot = lock(&cell.print_scale);
        let run = slot.as_mut().ok_or_else(|| {
            SessionError::NotFound(format!(
                "device {device_id:?} has no print-scale estimate since the server started"
            ))
        })?;
        let value = f(run).map_err(not_ready)?;
        let status = run.status();
        drop(slot);
        cell.changed();
        Ok((value, status))
    }

    pub fn print_scale_status(&self, device_id: &str) -> Result<PrintScaleStatus, SessionError> {
        self.scale_step(device_id, |_| Ok(())).map(|(_, s)| s)
    }

    pub fn cancel_print_scale(&self, device_id: &str) -> Result<PrintScaleStatus, SessionError> {
        self.scale_step(device_id, PrintScaleRun::cancel)
            .map(|(_, s)| s)
    }

    pub fn reject_print_scale(&self, device_id: &str) -> Result<PrintScaleStatus, SessionError> {
        self.scale_step(device_id, PrintScaleRun::reject)
            .map(|(_, s)| s)
    }

    /// Puts the pending scale in force for every marker of the body, in the session the step
    /// was started for (its record keeps it; every headset's pipeline applies it).
    pub fn accept_print_scale(&self, device_id: &str) -> Result<PrintScaleStatus, SessionError> {
        let ((estimate, session_id), status) =
            self.scale_step(device_id, |r| Ok((r.accept()?, r.session_id().to_owned())))?;
        let now = unix_ms_now();
        let records = estimate
            .markers
            .iter()
            .map(|marker| PrintScaleRecord {
                marker: marker.clone(),
                body_id: estimate.body_id.clone(),
                scale: estimate.scale,
                uncertainty: estimate.uncertainty,
                samples_used: estimate.samples_used,
                device_id: device_id.to_owned(),
                accepted_unix_ms: now,
            })
            .collect();
        self.change_session(&session_id, |s| s.accept_print_scale(records))?;
        info!(device = device_id, body = %estimate.body_id, scale = estimate.scale,
            "print scale accepted: the body's markers are tracked with corrected edges");
        Ok(status)
    }

    /// A receiver woken whenever one of the device's steps changes.
    pub fn watch_device(&self, device_id: &str) -> Result<watch::Receiver<u64>, SessionError> {
        Ok(self.devices().existing(device_id)?.progress.subscribe())
    }

    /// The device's record (none: an empty one for a device seen in this run), its file, and
    /// its latest steps.
    pub fn device_snapshot(&self, device_id: &str) -> Result<DeviceSnapshot, SessionError> {
        let devices = self.devices();
        let record = devices.registry.get(device_id);
        let cell = devices.existing(device_id).ok();
        if record.is_none() && cell.is_none() {
            return Err(SessionError::NotFound(format!(
                "device {device_id:?} has no record and has not connected since the server started"
            )));
        }
        let now_ns = self.now_ns();
        let camera = cell
            .as_ref()
            .and_then(|c| lock(&c.camera).as_ref().map(|r| r.status(now_ns)));
        let offset = cell
            .as_ref()
            .and_then(|c| lock(&c.time_offset).as_ref().map(TimeOffsetRun::status));
        let print_scale = cell
            .as_ref()
            .and_then(|c| lock(&c.print_scale).as_ref().map(PrintScaleRun::status));
        if let Some(c) = &cell {
            let misses = c.compensation_misses();
            if misses > 0 {
                warn!(
                    device = device_id,
                    frames = misses,
                    "frames kept their stamped pose: the pose stream did not cover the compensated time"
                );
            }
        }
        Ok(DeviceSnapshot {
            record: record.unwrap_or_else(|| DeviceRecord::empty(device_id)),
            file: devices.registry.path(device_id),
            camera_calibration: camera,
            time_offset: offset,
            print_scale,
        })
    }
}
