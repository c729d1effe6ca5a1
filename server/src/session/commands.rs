//! The session commands as wire messages: one implementation for the
//! operator's gRPC calls and the wearer's control-stream commands.

use std::future::Future;
use std::pin::Pin;

use surgnav_core::session::{Method, Nudge, StepKind};
use surgnav_proto::convert::calibration_method;
use surgnav_proto::v1;

use super::hub::{SessionHub, Snapshot};
use super::state::SessionError;
use crate::stream::CommandHandler;

fn optional(s: &str) -> Option<&str> {
    (!s.is_empty()).then_some(s)
}

fn duration(duration_s: f64) -> Option<f64> {
    // 0 (the proto default) uses the application's duration.
    (duration_s != 0.0).then_some(duration_s)
}

fn invalid(field: &str, e: impl std::fmt::Display) -> SessionError {
    SessionError::Invalid(format!("{field}: {e}"))
}

impl SessionHub {
    /// `device_id`: the headset sending the command, which then captures
    /// from itself unless the request names another.
    pub fn start_calibration(
        &self,
        request: &v1::StartCalibration,
        device_id: Option<&str>,
    ) -> Result<v1::CalibrationProgress, SessionError> {
        let method = calibration_method(request.method)
            .map_err(|e| invalid("surgnav.v1.StartCalibration.method", e))?;
        if request.tool_id.is_empty() {
            return Err(invalid("surgnav.v1.StartCalibration.tool_id", "missing"));
        }
        let kind = StepKind::Calibration {
            tool_id: request.tool_id.clone(),
            method,
            hole: optional(&request.calibrator_hole_id).map(str::to_owned),
        };
        if method != Method::Calibrator && !request.calibrator_hole_id.is_empty() {
            return Err(invalid(
                "surgnav.v1.StartCalibration.calibrator_hole_id",
                "only a calibrator calibration names a hole",
            ));
        }
        let device = optional(&request.device_id).or(device_id);
        let status = self.start_step(
            &request.session_id,
            kind,
            duration(request.duration_s),
            device,
        )?;
        Ok(v1::CalibrationProgress::from(&status))
    }

    pub fn calibration_progress(
        &self,
        request: &v1::CalibrationRef,
    ) -> Result<v1::CalibrationProgress, SessionError> {
        self.step_status(&request.session_id, &request.calibration_id)
            .map(|s| v1::CalibrationProgress::from(&s))
    }

    pub fn cancel_calibration(
        &self,
        request: &v1::CalibrationRef,
    ) -> Result<v1::CalibrationProgress, SessionError> {
        self.cancel_step(&request.session_id, &request.calibration_id)
            .map(|s| v1::CalibrationProgress::from(&s))
    }

    /// The result of a finished calibration; refused while it runs or when it failed.
    pub fn calibration_result(
        &self,
        request: &v1::CalibrationRef,
    ) -> Result<v1::CalibrationResult, SessionError> {
        let progress = self.calibration_progress(request)?;
        progress.result.clone().ok_or_else(|| {
            SessionError::NotReady(if progress.failure.is_empty() {
                format!(
                    "calibration {} has no result (phase {:?})",
                    request.calibration_id,
                    progress.phase()
                )
            } else {
                format!(
                    "calibration {} failed: {}",
                    request.calibration_id, progress.failure
                )
            })
        })
    }

    pub async fn capture_landmark_command(
        &self,
        request: &v1::CaptureLandmark,
        device_id: Option<&str>,
    ) -> Result<v1::LandmarkCapture, SessionError> {
        self.capture_landmark(
            &request.session_id,
            &request.landmark_id,
            optional(&request.tool_id),
            duration(request.duration_s),
            optional(&request.device_id).or(device_id),
        )
        .await
        .map(|r| v1::LandmarkCapture::from(&r))
    }

    pub async fn verify_landmark_command(
        &self,
        request: &v1::VerifyLandmark,
        device_id: Option<&str>,
    ) -> Result<v1::Verification, SessionError> {
        self.verify_landmark(
            &request.session_id,
            &request.landmark_id,
            optional(&request.tool_id),
            duration(request.duration_s),
            optional(&request.device_id).or(device_id),
        )
        .await
        .map(|r| v1::Verification::from(&r))
    }

    pub fn nudge_command(
        &self,
        request: &v1::NudgeRegistration,
    ) -> Result<v1::RegistrationResult, SessionError> {
        let nudge = Nudge::try_from(request).map_err(|e| SessionError::Invalid(e.to_string()))?;
        self.nudge(&request.session_id, nudge)
            .map(|active| v1::RegistrationResult::from(&active))
    }

    /// The session as the operator sees it, on the wire.
    pub fn wire_snapshot(snapshot: &Snapshot) -> v1::SessionSnapshot {
        v1::SessionSnapshot {
            session_id: snapshot.record.session_id.clone(),
            calibrations: snapshot
                .record
                .calibrations
                .values()
                .map(v1::CalibrationResult::from)
                .collect(),
            landmarks: snapshot
                .record
                .landmarks
                .iter()
                .map(v1::LandmarkCapture::from)
                .collect(),
            registration: snapshot
                .record
                .registration
                .as_ref()
                .map(v1::RegistrationResult::from),
            verifications: snapshot
                .record
                .verifications
                .iter()
                .map(v1::Verification::from)
                .collect(),
            pending_registration: snapshot.pending.as_ref().map(v1::RegistrationResult::from),
            print_scale: snapshot
                .record
                .print_scale
                .values()
                .map(v1::PrintScaleCorrection::from)
                .collect(),
            active: snapshot
                .active
                .iter()
                .map(v1::CalibrationProgress::from)
                .collect(),
            file: snapshot
                .file
                .as_ref()
                .map(|p| p.display().to_string())
                .unwrap_or_default(),
        }
    }

    /// `device_id`: the headset sending the command, calibrated unless the request names
    /// another.
    pub fn start_camera_calibration_command(
        &self,
        request: &v1::StartCameraCalibration,
        device_id: Option<&str>,
    ) -> Result<v1::CameraCalibrationStatus, SessionError> {
        let device = optional(&request.device_id).or(device_id).ok_or_else(|| {
            invalid(
                "surgnav.v1.StartCameraCalibration.device_id",
                "missing (name the headset)",
            )
        })?;
        self.start_camera_calibration(device, request.camera_id, duration(request.duration_s))
            .map(|s| v1::CameraCalibrationStatus::from(&s))
    }

    pub fn start_time_offset_command(
        &self,
        request: &v1::StartTimeOffset,
        device_id: Option<&str>,
    ) -> Result<v1::TimeOffsetStatus, SessionError> {
        let device = optional(&request.device_id).or(device_id).ok_or_else(|| {
            invalid(
                "surgnav.v1.StartTimeOffset.device_id",
                "missing (name the headset)",
            )
        })?;
        self.start_time_offset(
            device,
            optional(&request.body_id),
            duration(request.duration_s),
        )
        .map(|s| v1::TimeOffsetStatus::from(&s))
    }

    /// One headset command, answered as the wearer's headset shows it.
    pub async fn headset_command(
        &self,
        device_id: &str,
        session_id: &str,
        command: v1::HeadsetCommand,
    ) -> v1::CommandResult {
        use v1::command_result::Outcome as Out;
        use v1::headset_command::Command as C;
        // A headset acts in its own session, whatever the message says.
        let session = session_id.to_owned();
        let device = Some(device_id);
        let outcome: Result<Out, SessionError> = match command.command {
            None => Err(SessionError::Invalid(
                "surgnav.v1.HeadsetCommand.command: missing".to_owned(),
            )),
            Some(C::StartCalibration(mut r)) => {
                r.session_id = session;
                self.start_calibration(&r, device).map(Out::Calibration)
            }
            Some(C::CancelCalibration(mut r)) => {
                r.session_id = session;
                self.cancel_calibration(&r).map(Out::Calibration)
            }
            Some(C::CaptureLandmark(mut r)) => {
                r.session_id = session;
                self.capture_landmark_command(&r, device)
                    .await
                    .map(Out::Landmark)
            }
            Some(C::UndoLandmark(r)) => self
                .undo_landmark(&session, optional(&r.landmark_id))
                .map(|_| Out::Ok(true)),
            Some(C::ComputeRegistration(_)) => self
                .compute_registration(&session)
                .map(|r| Out::Registration(v1::RegistrationResult::from(&r))),
            Some(C::AcceptRegistration(r)) => self
                .accept_registration(&session, &r.registration_id)
                .map(|r| Out::Registration(v1::RegistrationResult::from(&r))),
            Some(C::RejectRegistration(r)) => self
                .reject_registration(&session, &r.registration_id)
                .map(|()| Out::Ok(true)),
            Some(C::NudgeRegistration(mut r)) => {
                r.session_id = session;
                self.nudge_command(&r).map(Out::Registration)
            }
            Some(C::VerifyLandmark(mut r)) => {
                r.session_id = session;
                self.verify_landmark_command(&r, device)
                    .await
                    .map(Out::Verification)
            }
            Some(C::StartCameraCalibration(r)) => self
                .start_camera_calibration_command(&r, device)
                .map(Out::CameraCalibration),
            Some(C::StartTimeOffset(r)) => self
                .start_time_offset_command(&r, device)
                .map(Out::TimeOffset),
            Some(C::SetAppearance(_)) => Err(SessionError::NotReady(
                "appearance changes are applied on the headset itself; the server does not relay them to other headsets".to_owned(),
            )),
        };
        v1::CommandResult {
            command_id: command.command_id,
            outcome: Some(outcome.unwrap_or_else(|e| Out::Error(e.to_string()))),
        }
    }
}

impl CommandHandler for SessionHub {
    fn handle(
        &self,
        device_id: &str,
        session_id: &str,
        command: v1::HeadsetCommand,
    ) -> Pin<Box<dyn Future<Output = v1::CommandResult> + Send>> {
        let hub = self.clone();
        let device_id = device_id.to_owned();
        let session_id = session_id.to_owned();
        Box::pin(async move { hub.headset_command(&device_id, &session_id, command).await })
    }
}
