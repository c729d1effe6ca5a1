//! The hub's device-step calls: camera calibration, time offset and print scale started,
//! watched, cancelled, accepted and rejected per device. Accepting writes the device record
//! (intrinsics, time offset) or the session record (print scale); nothing changes before.

use std::sync::Arc;

use nalgebra::Point3;
use surgnav_config::BodyKind;
use surgnav_core::session::{
    DeviceRecord, PrintScaleRecord, PrintScaleSource, StartCameraCalibration, StartPrintScale,
    StartTimeOffset,
};
use surgnav_core::systematic::pose_stream::TimeOffsetCompensation;
use tokio::sync::watch;
use tracing::{info, warn};

use super::device_hub::{
    DEFAULT_CAMERA_CALIBRATION_S, DEFAULT_TIME_OFFSET_S, DIVOT_PRINT_SCALE_DURATION_S, DeviceCell,
    DeviceSnapshot, lock,
};
use super::device_step::{
    Accepted, DeviceStep, DeviceStepKind, DeviceStepStatus, TransitionRefused,
};
use super::device_steps::{CameraRun, TimeOffsetRun, describe_board};
use super::hub::SessionHub;
use super::print_scale_step::{
    DEFAULT_PRINT_SCALE_FRAMES, DivotCaptureConfig, PrintScaleRun, divot_capture,
};
use super::state::{Named, SessionError};
use crate::devices::{DeviceRegistry, unix_ms_now};

impl SessionHub {
    /// The device's cell (made on first use).
    pub fn device(&self, device_id: &str) -> Arc<DeviceCell> {
        self.devices().cell(device_id)
    }

    /// The registry of device records this hub writes.
    pub fn device_registry(&self) -> &DeviceRegistry {
        &self.devices().registry
    }

    /// Starts a step of `kind` on `device_id`, made by `make` from its new step id and the
    /// time; refused while the device's step of that kind is still collecting. The new step
    /// replaces the device's last one of its kind.
    pub fn start_device_step(
        &self,
        device_id: &str,
        kind: DeviceStepKind,
        make: impl FnOnce(String, i64) -> Result<Box<dyn DeviceStep>, SessionError>,
    ) -> Result<DeviceStepStatus, SessionError> {
        let devices = self.devices();
        let cell = devices.existing(device_id)?;
        let mut steps = lock(&cell.steps);
        if let Some(running) = steps.get(&kind).filter(|s| s.is_collecting()) {
            return Err(SessionError::StillCollecting {
                device_id: device_id.to_owned(),
                kind,
                step_id: running.step_id().to_owned(),
            });
        }
        let now_ns = self.now_ns();
        let step = make(devices.step_id(kind), now_ns)?;
        info!(device = device_id, step = step.step_id(), "{kind} started");
        let status = step.status(now_ns);
        steps.insert(kind, step);
        drop(steps);
        cell.changed();
        Ok(status)
    }

    /// Runs `f` on the device's latest step of `kind`; its status after.
    fn on_device_step<T>(
        &self,
        device_id: &str,
        kind: DeviceStepKind,
        f: impl FnOnce(&mut dyn DeviceStep, i64) -> Result<T, TransitionRefused>,
    ) -> Result<(T, DeviceStepStatus), SessionError> {
        let cell = self.devices().existing(device_id)?;
        let now_ns = self.now_ns();
        let mut steps = lock(&cell.steps);
        let step = steps
            .get_mut(&kind)
            .ok_or_else(|| SessionError::NoDeviceStep {
                device_id: device_id.to_owned(),
                kind,
            })?;
        let value = f(step.as_mut(), now_ns)?;
        let status = step.status(now_ns);
        drop(steps);
        cell.start_work(now_ns);
        cell.changed();
        Ok((value, status))
    }

    pub fn device_step_status(
        &self,
        device_id: &str,
        kind: DeviceStepKind,
    ) -> Result<DeviceStepStatus, SessionError> {
        self.on_device_step(device_id, kind, |_, _| Ok(()))
            .map(|(_, s)| s)
    }

    /// Ends collecting now and computes with what was collected (steps that end only by
    /// themselves refuse).
    pub fn finish_device_step(
        &self,
        device_id: &str,
        kind: DeviceStepKind,
    ) -> Result<DeviceStepStatus, SessionError> {
        self.on_device_step(device_id, kind, |s, now| s.finish(now))
            .map(|(_, s)| s)
    }

    pub fn cancel_device_step(
        &self,
        device_id: &str,
        kind: DeviceStepKind,
    ) -> Result<DeviceStepStatus, SessionError> {
        self.on_device_step(device_id, kind, |s, now| s.cancel(now))
            .map(|(_, s)| s)
    }

    pub fn reject_device_step(
        &self,
        device_id: &str,
        kind: DeviceStepKind,
    ) -> Result<DeviceStepStatus, SessionError> {
        self.on_device_step(device_id, kind, |s, _| s.reject())
            .map(|(_, s)| s)
    }

    /// Puts the pending result in force and keeps it: intrinsics and time offsets for this
    /// device's next frame and in its record, print scales in the session the step was
    /// started for (every headset's pipeline applies them).
    pub fn accept_device_step(
        &self,
        device_id: &str,
        kind: DeviceStepKind,
    ) -> Result<DeviceStepStatus, SessionError> {
        let (accepted, status) =
            self.on_device_step(device_id, kind, |s, _| s.accept(unix_ms_now()))?;
        self.put_in_force(device_id, accepted)?;
        Ok(status)
    }

    fn put_in_force(&self, device_id: &str, accepted: Accepted) -> Result<(), SessionError> {
        let cell = self.devices().existing(device_id)?;
        match accepted {
            Accepted::Intrinsics(record) => {
                lock(&cell.in_force)
                    .intrinsics
                    .insert(record.camera_id, record.intrinsics);
                info!(device = device_id, camera = record.camera_id, rms_px = record.reprojection_rms_px,
                    focal_error_pct = ?record.announced_focal_error_pct, "camera intrinsics accepted: in force for this device's frames");
                let camera_id = record.camera_id;
                self.write_device(device_id, move |r| {
                    r.cameras.insert(camera_id, *record);
                })
            }
            Accepted::TimeOffset(record) => {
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
            Accepted::PrintScale {
                session_id,
                estimate,
            } => {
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
                let action = format!(
                    "accept print scale {} of body {} (device {device_id})",
                    estimate.scale, estimate.body_id
                );
                self.change_session(&session_id, action, |s| s.accept_print_scale(records))?;
                info!(device = device_id, body = %estimate.body_id, scale = estimate.scale,
                    "print scale accepted: the body's markers are tracked with corrected edges");
                Ok(())
            }
        }
    }

    fn write_device(
        &self,
        device_id: &str,
        f: impl FnOnce(&mut DeviceRecord),
    ) -> Result<(), SessionError> {
        self.devices()
            .registry
            .update(device_id, f)
            .map_err(|e| SessionError::NotKept {
                what: "in force for this run, but the device record was not written",
                reason: e.to_string(),
            })
    }

    /// Starts a calibration of a headset's camera (`None`: its only camera); the headset
    /// must have streamed that camera since the server started.
    pub fn start_camera_calibration(
        &self,
        request: &StartCameraCalibration,
    ) -> Result<DeviceStepStatus, SessionError> {
        let device_id = named_device(request.device_id.as_deref())?;
        let (camera_id, duration_s) = (request.camera_id, request.duration_s);
        let devices = self.devices();
        let cell = devices.existing(device_id)?;
        let announced = lock(&cell.announced).clone();
        let streamed: Vec<u32> = announced.keys().copied().collect();
        let no_frames = |camera_id| SessionError::NoFrames {
            device_id: device_id.to_owned(),
            camera_id,
            streamed: streamed.clone(),
        };
        let camera_id = match (camera_id, &streamed[..]) {
            (Some(id), _) => id,
            (None, [only]) => *only,
            (None, []) => return Err(no_frames(None)),
            (None, several) => {
                return Err(SessionError::AmbiguousCamera {
                    device_id: device_id.to_owned(),
                    cameras: several.to_vec(),
                });
            }
        };
        let k = *announced
            .get(&camera_id)
            .ok_or_else(|| no_frames(Some(camera_id)))?;
        let duration_s = positive_duration(duration_s, DEFAULT_CAMERA_CALIBRATION_S)?;
        let config = devices.config;
        info!(device = device_id, camera = camera_id, board = %describe_board(&config.board),
            "show the board from several sides");
        self.start_device_step(
            device_id,
            DeviceStepKind::CameraCalibration,
            |id, now_ns| {
                let run = CameraRun::new(
                    id,
                    device_id,
                    camera_id,
                    config.board,
                    config.collector,
                    k,
                    duration_s,
                    now_ns,
                )
                .map_err(|e| SessionError::lacks(format!("usable calibration board ({e})")))?;
                Ok(Box::new(run))
            },
        )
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
                SessionError::lacks("static or patient reference body: name the static body")
            })
    }

    /// Starts a time-offset estimate of a headset on a static body (`None`: the
    /// application's static reference, else its patient reference).
    pub fn start_time_offset(
        &self,
        request: &StartTimeOffset,
    ) -> Result<DeviceStepStatus, SessionError> {
        let device_id = named_device(request.device_id.as_deref())?;
        let duration_s = request.duration_s;
        let body_id = match request.body_id.as_deref() {
            Some(b) => self
                .application()
                .body(b)
                .map(|body| body.name.clone())
                .ok_or_else(|| {
                    SessionError::unknown(
                        Named::Body,
                        b,
                        self.application().bodies.iter().map(|x| &x.name),
                    )
                })?,
            None => self.default_static_body()?,
        };
        let duration_s = positive_duration(duration_s, DEFAULT_TIME_OFFSET_S)?;
        let config = self.devices().config;
        info!(device = device_id, body = %body_id, "look at the static body and move the head naturally");
        self.start_device_step(device_id, DeviceStepKind::TimeOffset, |id, now_ns| {
            Ok(Box::new(TimeOffsetRun::new(
                id,
                device_id,
                &body_id,
                config.time_offset,
                duration_s,
                config.wait_timeout_s,
                now_ns,
            )))
        })
    }

    /// Starts a print-scale estimate seen by a headset; accepted, it is kept in the
    /// request's session.
    pub fn start_print_scale(
        &self,
        request: &StartPrintScale,
    ) -> Result<DeviceStepStatus, SessionError> {
        let (session_id, device_id) = (&request.session_id, &request.device_id);
        match &request.source {
            PrintScaleSource::BodyGeometry { body_id, frames } => {
                self.start_body_print_scale(session_id, device_id, body_id.as_deref(), *frames)
            }
            PrintScaleSource::Divots {
                body_id,
                tool_id,
                divots: [a, b],
                samples_per_divot,
            } => self.start_divot_print_scale(
                session_id,
                device_id,
                body_id,
                tool_id,
                [a, b],
                *samples_per_divot,
            ),
        }
    }

    /// A print-scale estimate on a multi-marker body (`None`: the application's first).
    fn start_body_print_scale(
        &self,
        session_id: &str,
        device_id: &str,
        body_id: Option<&str>,
        frames: Option<usize>,
    ) -> Result<DeviceStepStatus, SessionError> {
        let session_id = self.session(session_id)?.state().session_id().to_owned();
        let app = self.application();
        let body = match body_id {
            Some(b) => app.body(b).ok_or_else(|| {
                SessionError::unknown(Named::Body, b, app.bodies.iter().map(|x| &x.name))
            })?,
            None => app
                .bodies
                .iter()
                .find(|x| x.markers.len() >= 2)
                .ok_or_else(|| {
                    SessionError::lacks(
                        "body with two markers or more (a print scale from a body's geometry needs one)",
                    )
                })?,
        };
        let options = self.tracker_options().clone();
        info!(device = device_id, body = %body.name, "keep the body in view");
        self.start_device_step(device_id, DeviceStepKind::PrintScale, |id, _| {
            let run = PrintScaleRun::new(
                id,
                device_id,
                &session_id,
                app,
                body,
                frames.unwrap_or(DEFAULT_PRINT_SCALE_FRAMES),
                options,
            )
            .map_err(|reason| SessionError::field("body_id", reason))?;
            Ok(Box::new(run))
        })
    }

    /// Starts a print-scale estimate from two divots of known spacing on `body_id`, touched
    /// with `tool_id` (calibrated in `session_id`) and seen by `device_id`; accepted, the scale
    /// is kept for every marker of the pointer and the body in `session_id`'s record.
    fn start_divot_print_scale(
        &self,
        session_id: &str,
        device_id: &str,
        body_id: &str,
        tool_id: &str,
        divots: [&str; 2],
        samples_per_divot: Option<usize>,
    ) -> Result<DeviceStepStatus, SessionError> {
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
            wait_s: self.devices().config.wait_timeout_s,
            duration_s: DIVOT_PRINT_SCALE_DURATION_S,
            ..DivotCaptureConfig::default()
        };
        if let Some(n) = samples_per_divot.filter(|n| *n > 0) {
            config.samples_per_divot = n.max(config.scale.min_samples);
        }
        let capture = divot_capture(app, body_id, tool_id, tip, divots, config)
            .map_err(|reason| SessionError::field("divots", reason))?;
        info!(device = device_id, body = body_id, divots = ?divots,
            "touch each divot with the pointer and hold it still");
        self.start_device_step(device_id, DeviceStepKind::PrintScale, |id, now_ns| {
            let run = PrintScaleRun::with_divots(id, device_id, &session_id, app, capture, now_ns)
                .map_err(|reason| SessionError::field("body_id", reason))?;
            Ok(Box::new(run))
        })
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
            return Err(SessionError::UnknownDevice {
                device_id: device_id.to_owned(),
            });
        }
        let now_ns = self.now_ns();
        let steps = cell
            .as_ref()
            .map(|c| lock(&c.steps).values().map(|s| s.status(now_ns)).collect())
            .unwrap_or_default();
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
            steps,
        })
    }
}

/// A step's duration: the default for `None`, else positive and finite.
fn positive_duration(duration_s: Option<f64>, default_s: f64) -> Result<f64, SessionError> {
    let duration_s = duration_s.unwrap_or(default_s);
    if duration_s.is_finite() && duration_s > 0.0 {
        Ok(duration_s)
    } else {
        Err(SessionError::field(
            "duration_s",
            format!("{duration_s} must be positive"),
        ))
    }
}

fn named_device(device_id: Option<&str>) -> Result<&str, SessionError> {
    device_id
        .filter(|d| !d.is_empty())
        .ok_or_else(|| SessionError::field("device_id", "missing (name the headset)"))
}
