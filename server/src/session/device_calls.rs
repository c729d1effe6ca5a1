//! The hub's device-step calls: camera calibration, time offset and print scale started,
//! watched, cancelled, accepted and rejected per device. Accepting writes the device record
//! (intrinsics, time offset) or the session record (print scale); nothing changes before.

use std::sync::Arc;

use nalgebra::Point3;
use surgnav_config::BodyKind;
use surgnav_core::session::{
    CameraCalibrationStatus, DeviceRecord, PrintScaleRecord, PrintScaleStatus, TimeOffsetStatus,
};
use surgnav_core::systematic::pose_stream::TimeOffsetCompensation;
use tokio::sync::watch;
use tracing::{info, warn};

use super::device_hub::{
    DEFAULT_CAMERA_CALIBRATION_S, DEFAULT_TIME_OFFSET_S, DIVOT_PRINT_SCALE_DURATION_S, DeviceCell,
    DeviceSnapshot, lock,
};
use super::device_steps::{CameraRun, TimeOffsetRun};
use super::hub::SessionHub;
use super::print_scale_step::{
    DEFAULT_PRINT_SCALE_FRAMES, DivotCaptureConfig, PrintScaleRun, divot_capture,
};
use super::state::SessionError;
use crate::devices::{DeviceRegistry, unix_ms_now};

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
