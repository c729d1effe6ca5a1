//! The session layer on the wire: the one adapter between `surgnav.v1` and the hub's domain
//! API, shared by the operator's gRPC service ([`crate::control`]) and the wearer's headset
//! commands. Requests are converted with `surgnav-proto`'s `TryFrom` impls (errors name the
//! wire field), results with its `From` impls; each device step's wire status is one
//! [`WireStep`] case.

use std::future::Future;
use std::pin::Pin;

use surgnav_core::session::{
    CaptureLandmark, Nudge, StartCalibration, StartCameraCalibration, StartTimeOffset,
};
use surgnav_proto::ConversionError;
use surgnav_proto::v1;

use super::device_hub::DeviceSnapshot;
use super::device_step::{DeviceStepKind, DeviceStepStatus};
use super::hub::{SessionHub, Snapshot};
use super::state::SessionError;
use crate::stream::CommandHandler;

/// A wire request that does not make a domain request.
pub fn malformed(e: ConversionError) -> SessionError {
    SessionError::InvalidField {
        field: e.field,
        reason: e.fault.to_string(),
    }
}

/// A device step's status message on the wire.
pub trait WireStep {
    const KIND: DeviceStepKind;
    type Status: Clone + PartialEq + Send + 'static;
    /// `None` for another kind's status.
    fn wire(status: &DeviceStepStatus) -> Option<Self::Status>;
}

pub struct CameraCalibrationWire;
pub struct TimeOffsetWire;
pub struct PrintScaleWire;

impl WireStep for CameraCalibrationWire {
    const KIND: DeviceStepKind = DeviceStepKind::CameraCalibration;
    type Status = v1::CameraCalibrationStatus;
    fn wire(status: &DeviceStepStatus) -> Option<Self::Status> {
        match status {
            DeviceStepStatus::CameraCalibration(s) => Some(s.as_ref().into()),
            _ => None,
        }
    }
}

impl WireStep for TimeOffsetWire {
    const KIND: DeviceStepKind = DeviceStepKind::TimeOffset;
    type Status = v1::TimeOffsetStatus;
    fn wire(status: &DeviceStepStatus) -> Option<Self::Status> {
        match status {
            DeviceStepStatus::TimeOffset(s) => Some(s.into()),
            _ => None,
        }
    }
}

impl WireStep for PrintScaleWire {
    const KIND: DeviceStepKind = DeviceStepKind::PrintScale;
    type Status = v1::PrintScaleStatus;
    fn wire(status: &DeviceStepStatus) -> Option<Self::Status> {
        match status {
            DeviceStepStatus::PrintScale(s) => Some(s.into()),
            _ => None,
        }
    }
}

/// A step status of the kind `W` names, on the wire.
pub fn step_status<W: WireStep>(status: &DeviceStepStatus) -> Result<W::Status, SessionError> {
    W::wire(status).ok_or(SessionError::NoDeviceStep {
        device_id: String::new(),
        kind: W::KIND,
    })
}

/// The session as the operator sees it, on the wire.
pub fn session_snapshot(snapshot: &Snapshot) -> v1::SessionSnapshot {
    let record = &snapshot.record;
    v1::SessionSnapshot {
        session_id: record.session_id.clone(),
        calibrations: record
            .calibrations
            .values()
            .map(v1::CalibrationResult::from)
            .collect(),
        landmarks: record
            .landmarks
            .iter()
            .map(v1::LandmarkCapture::from)
            .collect(),
        registration: record
            .registration
            .as_ref()
            .map(v1::RegistrationResult::from),
        verifications: record
            .verifications
            .iter()
            .map(v1::Verification::from)
            .collect(),
        pending_registration: snapshot.pending.as_ref().map(v1::RegistrationResult::from),
        print_scale: record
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

/// The device's record on the wire, with its file and latest steps.
pub fn device_record(snapshot: &DeviceSnapshot) -> v1::DeviceRecord {
    let mut wire = v1::DeviceRecord::from(&snapshot.record);
    wire.file = snapshot
        .file
        .as_ref()
        .map(|f| f.display().to_string())
        .unwrap_or_default();
    for step in &snapshot.steps {
        match step {
            DeviceStepStatus::CameraCalibration(s) => {
                wire.camera_calibration = Some(s.as_ref().into());
            }
            DeviceStepStatus::TimeOffset(s) => wire.time_offset_estimate = Some(s.into()),
            DeviceStepStatus::PrintScale(s) => wire.print_scale = Some(s.into()),
        }
    }
    wire
}

/// The request's headset, else the one sending the command.
fn or_sender(device_id: Option<String>, sender: Option<&str>) -> Option<String> {
    device_id.or_else(|| sender.map(str::to_owned))
}

pub fn start_calibration(
    hub: &SessionHub,
    request: &v1::StartCalibration,
    sender: Option<&str>,
) -> Result<v1::CalibrationProgress, SessionError> {
    let mut request = StartCalibration::try_from(request).map_err(malformed)?;
    request.device_id = or_sender(request.device_id, sender);
    hub.start_calibration(&request)
        .map(|s| v1::CalibrationProgress::from(&s))
}

pub async fn capture_landmark(
    hub: &SessionHub,
    request: &v1::CaptureLandmark,
    sender: Option<&str>,
) -> Result<v1::LandmarkCapture, SessionError> {
    let mut request = CaptureLandmark::try_from(request).map_err(malformed)?;
    request.device_id = or_sender(request.device_id, sender);
    hub.capture_landmark(&request)
        .await
        .map(|r| v1::LandmarkCapture::from(&r))
}

pub async fn verify_landmark(
    hub: &SessionHub,
    request: &v1::VerifyLandmark,
    sender: Option<&str>,
) -> Result<v1::Verification, SessionError> {
    let mut request = CaptureLandmark::try_from(request).map_err(malformed)?;
    request.device_id = or_sender(request.device_id, sender);
    hub.verify_landmark(&request)
        .await
        .map(|r| v1::Verification::from(&r))
}

pub fn nudge(
    hub: &SessionHub,
    request: &v1::NudgeRegistration,
) -> Result<v1::RegistrationResult, SessionError> {
    let nudge = Nudge::try_from(request).map_err(malformed)?;
    hub.nudge(&request.session_id, nudge)
        .map(|active| v1::RegistrationResult::from(&active))
}

pub fn start_camera_calibration(
    hub: &SessionHub,
    request: &v1::StartCameraCalibration,
    sender: Option<&str>,
) -> Result<v1::CameraCalibrationStatus, SessionError> {
    let mut request = StartCameraCalibration::from(request);
    request.device_id = or_sender(request.device_id, sender);
    step_status::<CameraCalibrationWire>(&hub.start_camera_calibration(&request)?)
}

pub fn start_time_offset(
    hub: &SessionHub,
    request: &v1::StartTimeOffset,
    sender: Option<&str>,
) -> Result<v1::TimeOffsetStatus, SessionError> {
    let mut request = StartTimeOffset::from(request);
    request.device_id = or_sender(request.device_id, sender);
    step_status::<TimeOffsetWire>(&hub.start_time_offset(&request)?)
}

/// One headset command, answered as the wearer's headset shows it. A headset acts in its
/// own session, whatever the message says, and captures from itself unless the command
/// names another headset.
pub async fn headset_command(
    hub: &SessionHub,
    device_id: &str,
    session_id: &str,
    command: v1::HeadsetCommand,
) -> v1::CommandResult {
    use v1::command_result::Outcome as Out;
    use v1::headset_command::Command as C;
    let session = session_id.to_owned();
    let sender = Some(device_id);
    let outcome: Result<Out, SessionError> = match command.command {
        None => Err(SessionError::field(
            "surgnav.v1.HeadsetCommand.command",
            "missing",
        )),
        Some(C::StartCalibration(mut r)) => {
            r.session_id = session;
            start_calibration(hub, &r, sender).map(Out::Calibration)
        }
        Some(C::CancelCalibration(r)) => hub
            .cancel_step(&session, &r.calibration_id)
            .map(|s| Out::Calibration(v1::CalibrationProgress::from(&s))),
        Some(C::CaptureLandmark(mut r)) => {
            r.session_id = session;
            capture_landmark(hub, &r, sender).await.map(Out::Landmark)
        }
        Some(C::UndoLandmark(r)) => hub
            .undo_landmark(
                &session,
                (!r.landmark_id.is_empty()).then_some(&*r.landmark_id),
            )
            .map(|_| Out::Ok(true)),
        Some(C::ComputeRegistration(_)) => hub
            .compute_registration(&session)
            .map(|r| Out::Registration(v1::RegistrationResult::from(&r))),
        Some(C::AcceptRegistration(r)) => hub
            .accept_registration(&session, &r.registration_id)
            .map(|r| Out::Registration(v1::RegistrationResult::from(&r))),
        Some(C::RejectRegistration(r)) => hub
            .reject_registration(&session, &r.registration_id)
            .map(|()| Out::Ok(true)),
        Some(C::NudgeRegistration(mut r)) => {
            r.session_id = session;
            nudge(hub, &r).map(Out::Registration)
        }
        Some(C::VerifyLandmark(mut r)) => {
            r.session_id = session;
            verify_landmark(hub, &r, sender)
                .await
                .map(Out::Verification)
        }
        Some(C::StartCameraCalibration(r)) => {
            start_camera_calibration(hub, &r, sender).map(Out::CameraCalibration)
        }
        Some(C::StartTimeOffset(r)) => start_time_offset(hub, &r, sender).map(Out::TimeOffset),
        Some(C::SetAppearance(_)) => Err(SessionError::NotServed(
            "appearance changes are applied on the headset itself; the server does not relay them to other headsets",
        )),
    };
    v1::CommandResult {
        command_id: command.command_id,
        outcome: Some(outcome.unwrap_or_else(|e| Out::Error(e.to_string()))),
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
        Box::pin(async move { headset_command(&hub, &device_id, &session_id, command).await })
    }
}
