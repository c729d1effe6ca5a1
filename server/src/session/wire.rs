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

use super::audit::{Actor, AuditEntry};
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
        case_id: record
            .case
            .as_ref()
            .map(|c| c.case_id.clone())
            .unwrap_or_default(),
        restored_not_in_force: snapshot.held,
        stale_landmarks: snapshot.stale_landmarks.clone(),
        alarms: snapshot.alarms.clone(),
        registration_accepted_unix_ms: record
            .registration
            .as_ref()
            .map_or(0, |a| a.accepted_unix_ms),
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

/// One audit entry on the wire.
pub fn audit_entry(e: &AuditEntry) -> v1::AuditEntry {
    let (actor, device_id) = match &e.actor {
        Actor::Operator => ("operator", String::new()),
        Actor::Device(id) => ("device", id.clone()),
        // The console operator's name travels where a device id would.
        Actor::Console(name) => ("console", name.clone()),
        Actor::Server => ("server", String::new()),
    };
    v1::AuditEntry {
        seq: e.seq,
        unix_ms: e.unix_ms,
        actor: actor.to_owned(),
        device_id,
        action: e.action.clone(),
        before_sha256: e.before_sha256.clone(),
        after_sha256: e.after_sha256.clone(),
    }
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

/// A wearer's command is allowed by the application's `[wearer]` table.
fn wearer_may(allowed: bool, action: &'static str) -> Result<(), SessionError> {
    if allowed {
        Ok(())
    } else {
        Err(SessionError::WearerNotAllowed { action })
    }
}

/// A headset acts only on itself: a command naming another headset is refused.
fn on_itself(sender: &str, named: &str) -> Result<(), SessionError> {
    if named.is_empty() || named == sender {
        Ok(())
    } else {
        Err(SessionError::OtherDevice {
            sender: sender.to_owned(),
            named: named.to_owned(),
        })
    }
}

/// One headset command, answered as the wearer's headset shows it. A headset acts in its
/// own session and only on itself, whatever the message says, and only as far as the
/// application's `[wearer]` table allows (by default: calibrations, captures, verifications
/// and its own device steps; the registration's decisions stay with the operator).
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
    let may = hub.application().wearer;
    let outcome: Result<Out, SessionError> = async {
        match command.command {
            None => Err(SessionError::field(
                "surgnav.v1.HeadsetCommand.command",
                "missing",
            )),
            Some(C::StartCalibration(mut r)) => {
                wearer_may(may.calibrate, "calibrate a tool")?;
                on_itself(device_id, &r.device_id)?;
                r.session_id = session;
                start_calibration(hub, &r, sender).map(Out::Calibration)
            }
            Some(C::CancelCalibration(r)) => {
                wearer_may(may.calibrate, "cancel a calibration")?;
                hub.cancel_step(&session, &r.calibration_id)
                    .map(|s| Out::Calibration(v1::CalibrationProgress::from(&s)))
            }
            Some(C::CaptureLandmark(mut r)) => {
                wearer_may(may.capture, "capture a landmark")?;
                on_itself(device_id, &r.device_id)?;
                r.session_id = session;
                capture_landmark(hub, &r, sender).await.map(Out::Landmark)
            }
            Some(C::UndoLandmark(r)) => {
                wearer_may(may.undo_landmark, "undo a landmark capture")?;
                hub.undo_landmark(&session, (!r.landmark_id.is_empty()).then_some(&*r.landmark_id))
                    .map(|_| Out::Ok(true))
            }
            Some(C::ComputeRegistration(_)) => {
                wearer_may(may.compute_registration, "compute the registration")?;
                hub.compute_registration(&session)
                    .map(|r| Out::Registration(v1::RegistrationResult::from(&r)))
            }
            Some(C::AcceptRegistration(r)) => {
                wearer_may(may.decide_registration, "accept the registration")?;
                hub.accept_registration(&session, &r.registration_id)
                    .map(|r| Out::Registration(v1::RegistrationResult::from(&r)))
            }
            Some(C::RejectRegistration(r)) => {
                wearer_may(may.decide_registration, "reject the registration")?;
                hub.reject_registration(&session, &r.registration_id)
                    .map(|()| Out::Ok(true))
            }
            Some(C::NudgeRegistration(mut r)) => {
                wearer_may(may.decide_registration, "nudge the registration")?;
                r.session_id = session;
                nudge(hub, &r).map(Out::Registration)
            }
            Some(C::VerifyLandmark(mut r)) => {
                wearer_may(may.capture, "verify a tool")?;
                on_itself(device_id, &r.device_id)?;
                r.session_id = session;
                verify_landmark(hub, &r, sender).await.map(Out::Verification)
            }
            Some(C::StartCameraCalibration(r)) => {
                wearer_may(may.device_steps, "calibrate the headset's camera")?;
                on_itself(device_id, &r.device_id)?;
                start_camera_calibration(hub, &r, sender).map(Out::CameraCalibration)
            }
            Some(C::StartTimeOffset(r)) => {
                wearer_may(may.device_steps, "estimate the headset's time offset")?;
                on_itself(device_id, &r.device_id)?;
                start_time_offset(hub, &r, sender).map(Out::TimeOffset)
            }
            Some(C::SetAppearance(_)) => Err(SessionError::NotServed(
                "appearance changes are applied on the headset itself; the server does not relay them to other headsets",
            )),
        }
    }
    .await;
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
        let hub = self.acting(Actor::Device(device_id.to_owned()));
        let device_id = device_id.to_owned();
        let session_id = session_id.to_owned();
        Box::pin(async move { headset_command(&hub, &device_id, &session_id, command).await })
    }

    fn notices(
        &self,
        session_id: &str,
    ) -> Option<tokio::sync::broadcast::Receiver<surgnav_core::session::SessionNotice>> {
        self.watch_notices(session_id).ok()
    }

    fn standing_notices(&self, session_id: &str) -> Vec<surgnav_core::session::SessionNotice> {
        SessionHub::standing_notices(self, session_id)
    }
}
