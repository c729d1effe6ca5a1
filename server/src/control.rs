//! The operator's gRPC control service (`surgnav.v1.Control`).
//!
//! Session calls (calibrations, captures, registration, verification, save
//! and load) go to the [`SessionHub`], the same code that answers a
//! wearer's commands. A refusal maps to a status the operator's tool
//! prints: INVALID_ARGUMENT (the request names something wrong),
//! FAILED_PRECONDITION (not ready: tool not calibrated, capture moved…),
//! NOT_FOUND.

use std::future::Future;
use std::sync::Arc;
use std::time::{Duration, Instant};

use surgnav_proto::v1;
use surgnav_proto::v1::control_server::{Control, ControlServer};
use tokio::net::TcpListener;
use tonic::{Request, Response, Status};

use surgnav_core::stream::stats::Stage;

use tonic::codegen::BoxStream;

use crate::auth::OperatorToken;
use crate::control_listener::{self, ListenerLimits};
use crate::recording::{Recorder, RecorderError, RecorderStatus};
use crate::session::audit::Actor;
use crate::session::device_step::{DeviceStepKind, DeviceStepStatus};
use crate::session::proposals::{Decision, Proposal, ProposalBook, ProposalContent, ProposalError};
use crate::session::state::ErrorClass;
use crate::session::wire::{self, CameraCalibrationWire, PrintScaleWire, TimeOffsetWire, WireStep};
use crate::session::{SessionError, SessionHub};
#[allow(unused_imports)] // named in the docs
use crate::stream::ServerIdentity;
use crate::stream::{Fingerprint, HeadsetStatus, StreamHandle};
use surgnav_core::session::StartPrintScale;

#[derive(Clone)]
pub struct ControlService {
    application_name: String,
    /// SHA-256 of the QUIC endpoint's certificate; empty without one.
    certificate_sha256: String,
    streaming: Option<StreamHandle>,
    sessions: Option<SessionHub>,
    /// Proposals from planning peers (OpenIGTLink), decided by the operator.
    proposals: Option<std::sync::Arc<ProposalBook>>,
    recorder: Option<Recorder>,
    /// Cancelled when the service shuts down: ends the watch streams, so
    /// a watching operator never holds up a graceful shutdown.
    shutdown: tokio_util::sync::CancellationToken,
}

/// Messages queued for a slow watcher before the oldest are skipped.
const WATCH_QUEUE: usize = 64;

/// A proposal as the operator sees it.
fn proposal_wire(p: &Proposal) -> v1::Proposal {
    let (decision, decided_unix_ms, registration_id) = match &p.decision {
        Decision::Pending => ("pending", 0, None),
        Decision::Accepted {
            unix_ms,
            registration_id,
        } => ("accepted", *unix_ms, registration_id.clone()),
        Decision::Rejected { unix_ms } => ("rejected", *unix_ms, None),
    };
    v1::Proposal {
        proposal_id: p.proposal_id.clone(),
        session_id: p.session_id.clone(),
        source: p.source.clone(),
        device_name: p.device_name.clone(),
        received_unix_ms: p.received_unix_ms,
        content: Some(match &p.content {
            ProposalContent::Points(points) => v1::proposal::Content::Points(v1::ProposedPoints {
                points: points
                    .iter()
                    .map(|q| v1::ProposedPoint {
                        name: q.name.clone(),
                        group: q.group.clone(),
                        position_mm: Some(v1::Vec3 {
                            x: q.position_mm[0],
                            y: q.position_mm[1],
                            z: q.position_mm[2],
                        }),
                        owner: q.owner.clone(),
                    })
                    .collect(),
            }),
            ProposalContent::Registration {
                reference_from_image,
            } => v1::proposal::Content::ReferenceFromImage(reference_from_image.into()),
        }),
        decision: decision.to_owned(),
        decided_unix_ms,
        registration_id: registration_id.unwrap_or_default(),
    }
}

/// The one place a refusal becomes a gRPC code; the message is the refusal's text.
fn status(e: SessionError) -> Status {
    let message = e.to_string();
    match e.class() {
        ErrorClass::InvalidArgument => Status::invalid_argument(message),
        ErrorClass::NotFound => Status::not_found(message),
        ErrorClass::FailedPrecondition => Status::failed_precondition(message),
        ErrorClass::Unavailable => Status::unavailable(message),
        ErrorClass::PermissionDenied => Status::permission_denied(message),
    }
}

impl std::fmt::Debug for ControlService {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ControlService")
            .field("application_name", &self.application_name)
            .field("certificate_sha256", &self.certificate_sha256)
            .field("streaming", &self.streaming.is_some())
            .finish()
    }
}

impl ControlService {
    pub fn new(application_name: impl Into<String>) -> Self {
        Self {
            application_name: application_name.into(),
            certificate_sha256: String::new(),
            streaming: None,
            sessions: None,
            proposals: None,
            recorder: None,
            shutdown: tokio_util::sync::CancellationToken::new(),
        }
    }

    /// Serves the session calls from `hub`; every change is audited as the operator's.
    pub fn with_sessions(mut self, hub: SessionHub) -> Self {
        self.sessions = Some(hub.acting(Actor::Operator));
        self
    }

    /// Serves the proposals of `book` (filled by the OpenIGTLink shell).
    pub fn with_proposals(mut self, book: std::sync::Arc<ProposalBook>) -> Self {
        self.proposals = Some(book);
        self
    }

    fn proposals(&self) -> Result<&ProposalBook, Status> {
        self.proposals.as_deref().ok_or_else(|| {
            Status::unavailable("this server takes no proposals (no OpenIGTLink peer is served)")
        })
    }

    fn decide_proposal(
        &self,
        request: &v1::ProposalRef,
        accept: bool,
    ) -> Result<Response<v1::Proposal>, Status> {
        let hub = self.sessions()?;
        let session_id = if request.session_id.is_empty() {
            hub.default_session().to_owned()
        } else {
            request.session_id.clone()
        };
        let now_unix_ms = u64::try_from(hub.clock().now_ns() / 1_000_000).unwrap_or(0);
        match self
            .proposals()?
            .decide(hub, &session_id, &request.proposal_id, accept, now_unix_ms)
        {
            Ok(p) => Ok(Response::new(proposal_wire(&p))),
            Err(e @ ProposalError::Unknown { .. }) => Err(Status::not_found(e.to_string())),
            Err(e @ ProposalError::Decided { .. }) => {
                Err(Status::failed_precondition(e.to_string()))
            }
            Err(ProposalError::Session(e)) => Err(status(e)),
        }
    }

    fn sessions(&self) -> Result<&SessionHub, Status> {
        self.sessions
            .as_ref()
            .ok_or_else(|| Status::unavailable("this server runs no navigation sessions"))
    }

    /// Reports the headset endpoint: its certificate and its headsets.
    pub fn with_streaming(mut self, handle: StreamHandle, certificate_sha256: Fingerprint) -> Self {
        self.certificate_sha256 = certificate_sha256.to_string();
        self.streaming = Some(handle);
        self
    }

    /// Answers the recording calls with `recorder`.
    pub fn with_recorder(mut self, recorder: Recorder) -> Self {
        self.recorder = Some(recorder);
        self
    }

    fn recorder(&self) -> Result<&Recorder, Status> {
        self.recorder
            .as_ref()
            .ok_or_else(|| Status::unavailable("this server has no recorder"))
    }

    fn streaming(&self) -> Result<&StreamHandle, Status> {
        self.streaming
            .as_ref()
            .ok_or_else(|| Status::unavailable("this server runs no headset endpoint"))
    }
}

fn recorder_status(e: RecorderError) -> Status {
    match e {
        RecorderError::AlreadyRecording { .. } | RecorderError::NotRecording => {
            Status::failed_precondition(e.to_string())
        }
        RecorderError::Io { .. } | RecorderError::Recording { .. } => {
            Status::unavailable(e.to_string())
        }
        RecorderError::WriterPanicked => Status::internal(e.to_string()),
    }
}

fn recording_status(s: &RecorderStatus) -> v1::RecordingStatus {
    v1::RecordingStatus {
        recording: s.recording,
        path: s
            .path
            .as_ref()
            .map(|p| p.display().to_string())
            .unwrap_or_default(),
        frames: s.frames,
        updates: s.updates,
        records_dropped: s.records_dropped,
        frames_dropped: s.frames_dropped,
        bytes_written: s.bytes_written,
        stopped: s
            .stopped
            .as_ref()
            .map(ToString::to_string)
            .unwrap_or_default(),
        alarm: s.stopped.as_ref().is_some_and(|r| r.is_alarm()),
    }
}

fn device_info(headset: HeadsetStatus) -> v1::DeviceInfo {
    let s = &headset.stats;
    let latencies = Stage::ALL
        .iter()
        .filter_map(|&stage| {
            let p = s.percentiles(stage)?;
            Some(v1::StageLatency {
                stage: stage.name().to_owned(),
                p50_us: p.p50_us,
                p95_us: p.p95_us,
                p99_us: p.p99_us,
                max_us: p.max_us,
                samples: p.samples as u64,
            })
        })
        .collect();
    v1::DeviceInfo {
        device_id: headset.device_id,
        kind: headset.kind.into(),
        session_id: headset.session_id,
        connected: headset.connected,
        frames_received: s.frames_received,
        frames_dropped: s.frames_dropped,
        round_trip_ms: headset
            .round_trip
            .map_or(0.0, |rtt| rtt.as_secs_f64() * 1e3),
        frames_processed: s.frames_processed,
        frames_refused: s.frames_refused,
        latencies,
    }
}

#[tonic::async_trait]
impl Control for ControlService {
    async fn get_server_info(
        &self,
        _request: Request<v1::GetServerInfoRequest>,
    ) -> Result<Response<v1::ServerInfo>, Status> {
        Ok(Response::new(v1::ServerInfo {
            server_version: env!("CARGO_PKG_VERSION").to_owned(),
            protocol_version: surgnav_proto::PROTOCOL_VERSION,
            application_name: self.application_name.clone(),
            certificate_sha256: self.certificate_sha256.clone(),
        }))
    }

    async fn list_sessions(
        &self,
        _request: Request<v1::ListSessionsRequest>,
    ) -> Result<Response<v1::ListSessionsResponse>, Status> {
        let streaming = self.streaming()?;
        let sessions = streaming
            .sessions()
            .into_iter()
            .map(|(session_id, device_ids)| v1::SessionInfo {
                session_id,
                application_name: streaming.application_name().to_owned(),
                device_ids,
            })
            .collect();
        Ok(Response::new(v1::ListSessionsResponse { sessions }))
    }

    /// The status call: every headset's counters and stage latencies.
    async fn list_devices(
        &self,
        request: Request<v1::ListDevicesRequest>,
    ) -> Result<Response<v1::ListDevicesResponse>, Status> {
        let session_id = request.into_inner().session_id;
        let devices = self
            .streaming()?
            .headsets()
            .into_iter()
            .filter(|h| session_id.is_empty() || h.session_id == session_id)
            .map(device_info)
            .collect();
        Ok(Response::new(v1::ListDevicesResponse { devices }))
    }

    async fn watch_tracking(
        &self,
        request: Request<v1::WatchTrackingRequest>,
    ) -> Result<Response<BoxStream<v1::TrackingEvent>>, Status> {
        let request = request.into_inner();
        let mut updates = self
            .sessions()?
            .watch_tracking(&request.session_id)
            .map_err(status)?;
        if !(request.max_rate_hz.is_finite() && request.max_rate_hz >= 0.0) {
            return Err(Status::invalid_argument(format!(
                "surgnav.v1.WatchTrackingRequest.max_rate_hz: {} must be 0 or more",
                request.max_rate_hz
            )));
        }
        let interval =
            (request.max_rate_hz > 0.0).then(|| Duration::from_secs_f64(1.0 / request.max_rate_hz));
        let (send, receive) = tokio::sync::mpsc::channel(WATCH_QUEUE);
        let shutdown = self.shutdown.clone();
        tokio::spawn(async move {
            let mut last_sent: std::collections::HashMap<String, Instant> = Default::default();
            loop {
                let received = tokio::select! {
                    received = updates.recv() => received,
                    () = shutdown.cancelled() => return,
                };
                let (device_id, update) = match received {
                    Ok(item) => item,
                    // A slow watcher skips updates, it never slows headsets.
                    Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => continue,
                    Err(tokio::sync::broadcast::error::RecvError::Closed) => return,
                };
                if !request.device_id.is_empty() && device_id != request.device_id {
                    continue;
                }
                if let Some(interval) = interval {
                    let now = Instant::now();
                    if last_sent
                        .get(&device_id)
                        .is_some_and(|t| now.duration_since(*t) < interval)
                    {
                        continue;
                    }
                    last_sent.insert(device_id.clone(), now);
                }
                let event = v1::TrackingEvent {
                    device_id,
                    update: Some(v1::TrackingUpdate::from(&update)),
                };
                match send.try_send(Ok(event)) {
                    Ok(()) | Err(tokio::sync::mpsc::error::TrySendError::Full(_)) => {}
                    Err(tokio::sync::mpsc::error::TrySendError::Closed(_)) => return,
                }
            }
        });
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(receive),
        )))
    }

    async fn start_calibration(
        &self,
        request: Request<v1::StartCalibration>,
    ) -> Result<Response<v1::CalibrationProgress>, Status> {
        wire::start_calibration(self.sessions()?, request.get_ref(), None)
            .map(Response::new)
            .map_err(status)
    }

    async fn watch_calibration(
        &self,
        request: Request<v1::CalibrationRef>,
    ) -> Result<Response<BoxStream<v1::CalibrationProgress>>, Status> {
        let hub = self.sessions()?.clone();
        let request = request.into_inner();
        let progress = hub.watch_steps(&request.session_id).map_err(status)?;
        self.watch(progress, move || {
            hub.step_status(&request.session_id, &request.calibration_id)
                .map(|s| (v1::CalibrationProgress::from(&s), s.phase.is_terminal()))
        })
    }

    async fn cancel_calibration(
        &self,
        request: Request<v1::CalibrationRef>,
    ) -> Result<Response<v1::CalibrationProgress>, Status> {
        let r = request.get_ref();
        self.sessions()?
            .cancel_step(&r.session_id, &r.calibration_id)
            .map(|s| Response::new(v1::CalibrationProgress::from(&s)))
            .map_err(status)
    }

    async fn accept_calibration(
        &self,
        request: Request<v1::CalibrationRef>,
    ) -> Result<Response<v1::CalibrationProgress>, Status> {
        let r = request.get_ref();
        self.sessions()?
            .accept_step(&r.session_id, &r.calibration_id)
            .map(|s| Response::new(v1::CalibrationProgress::from(&s)))
            .map_err(status)
    }

    async fn reject_calibration(
        &self,
        request: Request<v1::CalibrationRef>,
    ) -> Result<Response<v1::CalibrationProgress>, Status> {
        let r = request.get_ref();
        self.sessions()?
            .reject_step(&r.session_id, &r.calibration_id)
            .map(|s| Response::new(v1::CalibrationProgress::from(&s)))
            .map_err(status)
    }

    async fn get_calibration_result(
        &self,
        request: Request<v1::CalibrationRef>,
    ) -> Result<Response<v1::CalibrationResult>, Status> {
        let r = request.get_ref();
        self.sessions()?
            .calibration_result(&r.session_id, &r.calibration_id)
            .map(|c| Response::new(v1::CalibrationResult::from(&c)))
            .map_err(status)
    }

    async fn capture_landmark(
        &self,
        request: Request<v1::CaptureLandmark>,
    ) -> Result<Response<v1::LandmarkCapture>, Status> {
        wire::capture_landmark(self.sessions()?, request.get_ref(), None)
            .await
            .map(Response::new)
            .map_err(status)
    }

    async fn undo_landmark(
        &self,
        request: Request<v1::UndoLandmark>,
    ) -> Result<Response<v1::Ack>, Status> {
        let request = request.into_inner();
        let landmark = (!request.landmark_id.is_empty()).then_some(request.landmark_id.as_str());
        self.sessions()?
            .undo_landmark(&request.session_id, landmark)
            .map(|_| Response::new(v1::Ack {}))
            .map_err(status)
    }

    async fn compute_registration(
        &self,
        request: Request<v1::ComputeRegistration>,
    ) -> Result<Response<v1::RegistrationResult>, Status> {
        self.sessions()?
            .compute_registration(&request.get_ref().session_id)
            .map(|r| Response::new(v1::RegistrationResult::from(&r)))
            .map_err(status)
    }

    async fn accept_registration(
        &self,
        request: Request<v1::RegistrationRef>,
    ) -> Result<Response<v1::RegistrationResult>, Status> {
        let request = request.get_ref();
        self.sessions()?
            .accept_registration(&request.session_id, &request.registration_id)
            .map(|r| Response::new(v1::RegistrationResult::from(&r)))
            .map_err(status)
    }

    async fn reject_registration(
        &self,
        request: Request<v1::RegistrationRef>,
    ) -> Result<Response<v1::Ack>, Status> {
        let request = request.get_ref();
        self.sessions()?
            .reject_registration(&request.session_id, &request.registration_id)
            .map(|()| Response::new(v1::Ack {}))
            .map_err(status)
    }

    async fn nudge_registration(
        &self,
        request: Request<v1::NudgeRegistration>,
    ) -> Result<Response<v1::RegistrationResult>, Status> {
        wire::nudge(self.sessions()?, request.get_ref())
            .map(Response::new)
            .map_err(status)
    }

    async fn verify_landmark(
        &self,
        request: Request<v1::VerifyLandmark>,
    ) -> Result<Response<v1::Verification>, Status> {
        wire::verify_landmark(self.sessions()?, request.get_ref(), None)
            .await
            .map(Response::new)
            .map_err(status)
    }

    async fn start_surface_trace(
        &self,
        request: Request<v1::StartSurfaceTrace>,
    ) -> Result<Response<v1::SurfaceTraceStatus>, Status> {
        let r = request.get_ref();
        let text = |s: &str| (!s.is_empty()).then(|| s.to_owned());
        let duration_s = (r.duration_s != 0.0).then_some(r.duration_s);
        self.sessions()?
            .start_trace(
                &r.session_id,
                text(&r.tool_id).as_deref(),
                duration_s,
                text(&r.device_id).as_deref(),
            )
            .map(|s| Response::new(v1::SurfaceTraceStatus::from(&s)))
            .map_err(status)
    }

    async fn watch_surface_trace(
        &self,
        request: Request<v1::SurfaceTraceRef>,
    ) -> Result<Response<BoxStream<v1::SurfaceTraceStatus>>, Status> {
        let hub = self.sessions()?.clone();
        let request = request.into_inner();
        let progress = hub.watch_steps(&request.session_id).map_err(status)?;
        self.watch(progress, move || {
            hub.step_status(&request.session_id, &request.trace_id)
                .map(|s| (v1::SurfaceTraceStatus::from(&s), s.phase.is_terminal()))
        })
    }

    async fn finish_surface_trace(
        &self,
        request: Request<v1::SurfaceTraceRef>,
    ) -> Result<Response<v1::SurfaceTraceStatus>, Status> {
        let r = request.get_ref();
        self.sessions()?
            .finish_trace(&r.session_id, &r.trace_id)
            .map(|s| Response::new(v1::SurfaceTraceStatus::from(&s)))
            .map_err(status)
    }

    async fn cancel_surface_trace(
        &self,
        request: Request<v1::SurfaceTraceRef>,
    ) -> Result<Response<v1::SurfaceTraceStatus>, Status> {
        let r = request.get_ref();
        self.sessions()?
            .cancel_step(&r.session_id, &r.trace_id)
            .map(|s| Response::new(v1::SurfaceTraceStatus::from(&s)))
            .map_err(status)
    }

    async fn compute_surface_registration(
        &self,
        request: Request<v1::ComputeSurfaceRegistration>,
    ) -> Result<Response<v1::RegistrationResult>, Status> {
        let r = request.get_ref();
        let model = (!r.model_id.is_empty()).then_some(r.model_id.as_str());
        self.sessions()?
            .compute_surface_registration(&r.session_id, model)
            .map(|r| Response::new(v1::RegistrationResult::from(&r)))
            .map_err(status)
    }

    async fn get_session(
        &self,
        request: Request<v1::GetSessionRequest>,
    ) -> Result<Response<v1::SessionSnapshot>, Status> {
        self.sessions()?
            .snapshot(&request.get_ref().session_id)
            .map(|s| Response::new(wire::session_snapshot(&s)))
            .map_err(status)
    }

    async fn save_session(
        &self,
        request: Request<v1::SaveSessionRequest>,
    ) -> Result<Response<v1::SessionSnapshot>, Status> {
        self.sessions()?
            .save(&request.get_ref().session_id)
            .map(|s| Response::new(wire::session_snapshot(&s)))
            .map_err(status)
    }

    async fn load_session(
        &self,
        request: Request<v1::LoadSessionRequest>,
    ) -> Result<Response<v1::SessionSnapshot>, Status> {
        self.sessions()?
            .load(&request.get_ref().session_id)
            .map(|s| Response::new(wire::session_snapshot(&s)))
            .map_err(status)
    }

    async fn start_case(
        &self,
        request: Request<v1::StartCaseRequest>,
    ) -> Result<Response<v1::SessionSnapshot>, Status> {
        let r = request.get_ref();
        self.sessions()?
            .start_case(&r.session_id, &r.case_id)
            .map(|s| Response::new(wire::session_snapshot(&s)))
            .map_err(status)
    }

    async fn resume_session(
        &self,
        request: Request<v1::ResumeSessionRequest>,
    ) -> Result<Response<v1::SessionSnapshot>, Status> {
        let r = request.get_ref();
        self.sessions()?
            .resume(&r.session_id, &r.case_id)
            .map(|(s, _)| Response::new(wire::session_snapshot(&s)))
            .map_err(status)
    }

    async fn get_audit(
        &self,
        request: Request<v1::GetAuditRequest>,
    ) -> Result<Response<v1::AuditTrail>, Status> {
        let entries = self
            .sessions()?
            .audit(&request.get_ref().session_id)
            .map_err(status)?;
        Ok(Response::new(v1::AuditTrail {
            entries: entries.iter().map(wire::audit_entry).collect(),
        }))
    }

    async fn list_proposals(
        &self,
        request: Request<v1::ListProposalsRequest>,
    ) -> Result<Response<v1::ListProposalsResponse>, Status> {
        let hub = self.sessions()?;
        let session_id = match request.get_ref().session_id.as_str() {
            "" => hub.default_session().to_owned(),
            id => id.to_owned(),
        };
        Ok(Response::new(v1::ListProposalsResponse {
            proposals: self
                .proposals()?
                .list(&session_id)
                .iter()
                .map(proposal_wire)
                .collect(),
        }))
    }

    async fn accept_proposal(
        &self,
        request: Request<v1::ProposalRef>,
    ) -> Result<Response<v1::Proposal>, Status> {
        self.decide_proposal(request.get_ref(), true)
    }

    async fn reject_proposal(
        &self,
        request: Request<v1::ProposalRef>,
    ) -> Result<Response<v1::Proposal>, Status> {
        self.decide_proposal(request.get_ref(), false)
    }

    async fn get_device_record(
        &self,
        request: Request<v1::DeviceRef>,
    ) -> Result<Response<v1::DeviceRecord>, Status> {
        self.device_record(&request.get_ref().device_id)
    }

    async fn start_camera_calibration(
        &self,
        request: Request<v1::StartCameraCalibration>,
    ) -> Result<Response<v1::CameraCalibrationStatus>, Status> {
        wire::start_camera_calibration(self.sessions()?, request.get_ref(), None)
            .map(Response::new)
            .map_err(status)
    }

    async fn watch_camera_calibration(
        &self,
        request: Request<v1::DeviceRef>,
    ) -> Result<Response<BoxStream<v1::CameraCalibrationStatus>>, Status> {
        self.watch_device_step::<CameraCalibrationWire>(request.into_inner().device_id)
    }

    async fn finish_camera_calibration(
        &self,
        request: Request<v1::DeviceRef>,
    ) -> Result<Response<v1::CameraCalibrationStatus>, Status> {
        self.device_step::<CameraCalibrationWire>(request.get_ref(), SessionHub::finish_device_step)
    }

    async fn cancel_camera_calibration(
        &self,
        request: Request<v1::DeviceRef>,
    ) -> Result<Response<v1::CameraCalibrationStatus>, Status> {
        self.device_step::<CameraCalibrationWire>(request.get_ref(), SessionHub::cancel_device_step)
    }

    async fn accept_camera_calibration(
        &self,
        request: Request<v1::DeviceRef>,
    ) -> Result<Response<v1::DeviceRecord>, Status> {
        self.accept_device_step::<CameraCalibrationWire>(request.get_ref())?;
        self.device_record(&request.get_ref().device_id)
    }

    async fn reject_camera_calibration(
        &self,
        request: Request<v1::DeviceRef>,
    ) -> Result<Response<v1::CameraCalibrationStatus>, Status> {
        self.device_step::<CameraCalibrationWire>(request.get_ref(), SessionHub::reject_device_step)
    }

    async fn start_time_offset(
        &self,
        request: Request<v1::StartTimeOffset>,
    ) -> Result<Response<v1::TimeOffsetStatus>, Status> {
        wire::start_time_offset(self.sessions()?, request.get_ref(), None)
            .map(Response::new)
            .map_err(status)
    }

    async fn watch_time_offset(
        &self,
        request: Request<v1::DeviceRef>,
    ) -> Result<Response<BoxStream<v1::TimeOffsetStatus>>, Status> {
        self.watch_device_step::<TimeOffsetWire>(request.into_inner().device_id)
    }

    async fn cancel_time_offset(
        &self,
        request: Request<v1::DeviceRef>,
    ) -> Result<Response<v1::TimeOffsetStatus>, Status> {
        self.device_step::<TimeOffsetWire>(request.get_ref(), SessionHub::cancel_device_step)
    }

    async fn accept_time_offset(
        &self,
        request: Request<v1::DeviceRef>,
    ) -> Result<Response<v1::DeviceRecord>, Status> {
        self.accept_device_step::<TimeOffsetWire>(request.get_ref())?;
        self.device_record(&request.get_ref().device_id)
    }

    async fn reject_time_offset(
        &self,
        request: Request<v1::DeviceRef>,
    ) -> Result<Response<v1::TimeOffsetStatus>, Status> {
        self.device_step::<TimeOffsetWire>(request.get_ref(), SessionHub::reject_device_step)
    }

    async fn start_print_scale(
        &self,
        request: Request<v1::StartPrintScale>,
    ) -> Result<Response<v1::PrintScaleStatus>, Status> {
        let request =
            StartPrintScale::try_from(request.get_ref()).map_err(|e| status(wire::malformed(e)))?;
        self.sessions()?
            .start_print_scale(&request)
            .and_then(|s| wire::step_status::<PrintScaleWire>(&s))
            .map(Response::new)
            .map_err(status)
    }

    async fn watch_print_scale(
        &self,
        request: Request<v1::DeviceRef>,
    ) -> Result<Response<BoxStream<v1::PrintScaleStatus>>, Status> {
        self.watch_device_step::<PrintScaleWire>(request.into_inner().device_id)
    }

    async fn cancel_print_scale(
        &self,
        request: Request<v1::DeviceRef>,
    ) -> Result<Response<v1::PrintScaleStatus>, Status> {
        self.device_step::<PrintScaleWire>(request.get_ref(), SessionHub::cancel_device_step)
    }

    async fn accept_print_scale(
        &self,
        request: Request<v1::DeviceRef>,
    ) -> Result<Response<v1::PrintScaleStatus>, Status> {
        self.accept_device_step::<PrintScaleWire>(request.get_ref())
            .map(Response::new)
    }

    async fn reject_print_scale(
        &self,
        request: Request<v1::DeviceRef>,
    ) -> Result<Response<v1::PrintScaleStatus>, Status> {
        self.device_step::<PrintScaleWire>(request.get_ref(), SessionHub::reject_device_step)
    }

    async fn start_recording(
        &self,
        _request: Request<v1::StartRecordingRequest>,
    ) -> Result<Response<v1::RecordingStatus>, Status> {
        let recorder = self.recorder()?.clone();
        let sessions = self.sessions.clone();
        // Creating the file and its header touches the disk: off the async threads.
        let status = tokio::task::spawn_blocking(move || {
            match &sessions {
                Some(hub) => recorder.start_audited(hub)?,
                None => recorder.start()?,
            };
            Ok::<_, RecorderError>(recorder.status())
        })
        .await
        .map_err(|e| Status::internal(e.to_string()))?
        .map_err(recorder_status)?;
        Ok(Response::new(recording_status(&status)))
    }

    async fn stop_recording(
        &self,
        _request: Request<v1::StopRecordingRequest>,
    ) -> Result<Response<v1::RecordingStatus>, Status> {
        let recorder = self.recorder()?.clone();
        let sessions = self.sessions.clone();
        // Stopping waits for the writer to write what is queued and the file's summary.
        let status = tokio::task::spawn_blocking(move || match &sessions {
            Some(hub) => recorder.stop_audited(hub),
            None => recorder.stop(),
        })
        .await
        .map_err(|e| Status::internal(e.to_string()))?
        .map_err(recorder_status)?;
        Ok(Response::new(recording_status(&status)))
    }

    async fn get_recording_status(
        &self,
        _request: Request<v1::GetRecordingStatusRequest>,
    ) -> Result<Response<v1::RecordingStatus>, Status> {
        Ok(Response::new(recording_status(&self.recorder()?.status())))
    }
}

/// A device-step call of the hub (status, finish, cancel, reject).
type StepCall = fn(&SessionHub, &str, DeviceStepKind) -> Result<DeviceStepStatus, SessionError>;

impl ControlService {
    fn device_record(&self, device_id: &str) -> Result<Response<v1::DeviceRecord>, Status> {
        self.sessions()?
            .device_snapshot(device_id)
            .map(|s| Response::new(wire::device_record(&s)))
            .map_err(status)
    }

    fn device_step<W: WireStep>(
        &self,
        device: &v1::DeviceRef,
        call: StepCall,
    ) -> Result<Response<W::Status>, Status> {
        call(self.sessions()?, &device.device_id, W::KIND)
            .and_then(|s| wire::step_status::<W>(&s))
            .map(Response::new)
            .map_err(status)
    }

    fn accept_device_step<W: WireStep>(&self, device: &v1::DeviceRef) -> Result<W::Status, Status> {
        self.sessions()?
            .accept_device_step(&device.device_id, W::KIND)
            .and_then(|s| wire::step_status::<W>(&s))
            .map_err(status)
    }

    fn watch_device_step<W: WireStep>(
        &self,
        device_id: String,
    ) -> Result<Response<BoxStream<W::Status>>, Status> {
        let hub = self.sessions()?.clone();
        let progress = hub.watch_device(&device_id).map_err(status)?;
        self.watch(progress, move || {
            let now = hub.device_step_status(&device_id, W::KIND)?;
            Ok((wire::step_status::<W>(&now)?, now.phase().is_terminal()))
        })
    }

    /// Streams `current` on every change signalled by `progress` until it is terminal (the
    /// last message is the terminal status); a refusal now is the call's error, one later is
    /// the stream's last item. `current` gives (status, terminal).
    fn watch<T: Clone + PartialEq + Send + 'static>(
        &self,
        mut progress: tokio::sync::watch::Receiver<u64>,
        current: impl Fn() -> Result<(T, bool), SessionError> + Send + 'static,
    ) -> Result<Response<BoxStream<T>>, Status> {
        current().map_err(status)?;
        let (send, receive) = tokio::sync::mpsc::channel(WATCH_QUEUE);
        let shutdown = self.shutdown.clone();
        tokio::spawn(async move {
            let mut last: Option<T> = None;
            loop {
                let now = current().map_err(status);
                let terminal = now.as_ref().map_or(true, |(_, t)| *t);
                let item = now.map(|(s, _)| s);
                let fresh = match (&last, &item) {
                    (Some(previous), Ok(now)) => previous != now,
                    _ => true,
                };
                if fresh {
                    if let Ok(now) = &item {
                        last = Some(now.clone());
                    }
                    if send.send(item).await.is_err() {
                        return;
                    }
                }
                if terminal {
                    return;
                }
                tokio::select! {
                    changed = progress.changed() => if changed.is_err() { return },
                    () = shutdown.cancelled() => return,
                }
            }
        });
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(receive),
        )))
    }
}

/// How long one unary call may take: the longest waits on a step to its end (a capture, a
/// verification: seconds); streaming calls (watches) are not cut by it.
pub const CALL_TIMEOUT: Duration = Duration::from_secs(120);

/// Serves the control service on `listener` over TLS 1.3 with `tls`
/// ([`ServerIdentity::control_tls_config`]: the server's certificate) until
/// `shutdown` resolves, then drains in-flight calls. Every call must carry the operator token.
/// The listener's limits ([`crate::control_listener`]) hold before any byte of a request is
/// read; each connection is kept alive by HTTP/2 pings and closed when its peer stops
/// answering them.
pub async fn serve(
    listener: TcpListener,
    service: ControlService,
    token: OperatorToken,
    tls: Arc<rustls::ServerConfig>,
    shutdown: impl Future<Output = ()>,
) -> Result<(), tonic::transport::Error> {
    serve_with(
        listener,
        service,
        token,
        tls,
        ListenerLimits::default(),
        shutdown,
    )
    .await
}

/// [`serve`] with the listener's limits given.
pub async fn serve_with(
    listener: TcpListener,
    service: ControlService,
    token: OperatorToken,
    tls: Arc<rustls::ServerConfig>,
    limits: ListenerLimits,
    shutdown: impl Future<Output = ()>,
) -> Result<(), tonic::transport::Error> {
    let stop = service.shutdown.clone();
    let authenticated =
        ControlServer::with_interceptor(service, move |request| token.check(request));
    let shutdown = async move {
        shutdown.await;
        stop.cancel();
    };
    let connections = tokio_stream::wrappers::ReceiverStream::new(control_listener::accept(
        listener, tls, limits,
    ));
    tonic::transport::Server::builder()
        .timeout(CALL_TIMEOUT)
        .http2_keepalive_interval(Some(Duration::from_secs(30)))
        .http2_keepalive_timeout(Some(Duration::from_secs(10)))
        .concurrency_limit_per_connection(32)
        .max_concurrent_streams(Some(64))
        .add_service(authenticated)
        .serve_with_incoming_shutdown(connections, shutdown)
        .await
}
