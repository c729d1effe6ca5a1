//! The control service's answers that have no domain type in `surgnav-core` (the server's
//! identity, its session and device listings, a session or device snapshot, a tracking
//! event), as plain values, and how they are read from the wire. Everything inside them
//! that has a domain type is converted by `surgnav-proto`'s `TryFrom`s; only the fields that
//! are these structs' own are read here.

use surgnav_core::session::{
    CalibrationRecord, CameraCalibrationStatus, DeviceRecord, LandmarkRecord, PrintScaleRecord,
    PrintScaleStatus, RegistrationRecord, StepPhase, StepStatus, TimeOffsetStatus,
    VerificationRecord,
};
use surgnav_core::update::TrackingUpdate;
use surgnav_proto::convert::{ReceivedRegistration, calibration_phase};
use surgnav_proto::{ConversionError, Fault, v1};

/// Who the server is (`GetServerInfo`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServerInfo {
    pub server_version: String,
    pub protocol_version: u32,
    pub application_name: String,
    /// SHA-256 of the server's QUIC certificate, hex; empty when it runs no headset endpoint.
    pub certificate_sha256: String,
}

impl From<&v1::ServerInfo> for ServerInfo {
    fn from(w: &v1::ServerInfo) -> Self {
        Self {
            server_version: w.server_version.clone(),
            protocol_version: w.protocol_version,
            application_name: w.application_name.clone(),
            certificate_sha256: w.certificate_sha256.clone(),
        }
    }
}

/// What the server's recorder is doing (`StartRecording`, `StopRecording`,
/// `GetRecordingStatus`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordingStatus {
    pub recording: bool,
    /// The current or last recording's file; `None` before the first.
    pub path: Option<String>,
    pub frames: u64,
    pub updates: u64,
    pub records_dropped: u64,
    pub frames_dropped: u64,
    pub bytes_written: u64,
    /// Why the last recording stopped; `None` while one runs or before the first.
    pub stopped: Option<String>,
    /// The last recording stopped by itself (disk budget, free-space floor, failed write).
    pub alarm: bool,
}

impl From<&v1::RecordingStatus> for RecordingStatus {
    fn from(w: &v1::RecordingStatus) -> Self {
        let non_empty = |s: &str| (!s.is_empty()).then(|| s.to_owned());
        Self {
            recording: w.recording,
            path: non_empty(&w.path),
            frames: w.frames,
            updates: w.updates,
            records_dropped: w.records_dropped,
            frames_dropped: w.frames_dropped,
            bytes_written: w.bytes_written,
            stopped: non_empty(&w.stopped),
            alarm: w.alarm,
        }
    }
}

/// One session the server holds (`ListSessions`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SessionInfo {
    pub session_id: String,
    pub application_name: String,
    /// The headsets in it now.
    pub device_ids: Vec<String>,
}

impl From<&v1::SessionInfo> for SessionInfo {
    fn from(w: &v1::SessionInfo) -> Self {
        Self {
            session_id: w.session_id.clone(),
            application_name: w.application_name.clone(),
            device_ids: w.device_ids.clone(),
        }
    }
}

/// What a headset says it is. A value this client does not know reads as `Unknown` (a
/// listing shows it rather than failing).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceKind {
    Unknown,
    HoloLens2,
    MagicLeap2,
    Simulated,
    Webcam,
}

impl DeviceKind {
    /// As the JSON output names it.
    pub fn name(self) -> &'static str {
        match self {
            DeviceKind::Unknown => "unspecified",
            DeviceKind::HoloLens2 => "hololens2",
            DeviceKind::MagicLeap2 => "magic_leap2",
            DeviceKind::Simulated => "simulated",
            DeviceKind::Webcam => "webcam",
        }
    }

    fn from_wire(value: i32) -> Self {
        match v1::DeviceKind::try_from(value) {
            Ok(v1::DeviceKind::Hololens2) => DeviceKind::HoloLens2,
            Ok(v1::DeviceKind::MagicLeap2) => DeviceKind::MagicLeap2,
            Ok(v1::DeviceKind::Simulated) => DeviceKind::Simulated,
            Ok(v1::DeviceKind::Webcam) => DeviceKind::Webcam,
            Ok(v1::DeviceKind::Unspecified) | Err(_) => DeviceKind::Unknown,
        }
    }
}

/// Latency of one server stage over recent frames (nearest-rank percentiles).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StageLatency {
    /// `receive`, `queue`, `pipeline`, `reply`, `server` (= queue + pipeline + reply).
    pub stage: String,
    pub p50_us: u64,
    pub p95_us: u64,
    pub p99_us: u64,
    pub max_us: u64,
    pub samples: u64,
}

/// One headset the server knows (`ListDevices`).
#[derive(Debug, Clone, PartialEq)]
pub struct DeviceInfo {
    pub device_id: String,
    pub kind: DeviceKind,
    pub session_id: String,
    pub connected: bool,
    pub frames_received: u64,
    pub frames_processed: u64,
    pub frames_dropped: u64,
    /// Over the size limit, malformed, aborted or stalled.
    pub frames_refused: u64,
    pub round_trip_ms: f64,
    pub latencies: Vec<StageLatency>,
}

impl From<&v1::DeviceInfo> for DeviceInfo {
    fn from(w: &v1::DeviceInfo) -> Self {
        Self {
            device_id: w.device_id.clone(),
            kind: DeviceKind::from_wire(w.kind),
            session_id: w.session_id.clone(),
            connected: w.connected,
            frames_received: w.frames_received,
            frames_processed: w.frames_processed,
            frames_dropped: w.frames_dropped,
            frames_refused: w.frames_refused,
            round_trip_ms: w.round_trip_ms,
            latencies: w
                .latencies
                .iter()
                .map(|l| StageLatency {
                    stage: l.stage.clone(),
                    p50_us: l.p50_us,
                    p95_us: l.p95_us,
                    p99_us: l.p99_us,
                    max_us: l.max_us,
                    samples: l.samples,
                })
                .collect(),
        }
    }
}

/// One headset's tracking update (`WatchTracking`).
#[derive(Debug, Clone, PartialEq)]
pub struct TrackingEvent {
    pub device_id: String,
    pub update: TrackingUpdate,
}

impl TryFrom<&v1::TrackingEvent> for TrackingEvent {
    type Error = ConversionError;

    fn try_from(w: &v1::TrackingEvent) -> Result<Self, ConversionError> {
        let update = w.update.as_ref().ok_or_else(|| ConversionError {
            field: "surgnav.v1.TrackingEvent.update".to_owned(),
            fault: Fault::Missing,
        })?;
        Ok(Self {
            device_id: w.device_id.clone(),
            update: TrackingUpdate::try_from(update)?,
        })
    }
}

/// A landmark capture or a verification in progress. The wire sends it as a
/// `CalibrationProgress` without a method, and without its landmark or which of the two it
/// is, so it makes no [`StepStatus`].
#[derive(Debug, Clone, PartialEq)]
pub struct CaptureProgress {
    pub step_id: String,
    pub tool_id: String,
    pub phase: StepPhase,
    pub samples: u32,
    pub elapsed_s: f64,
    pub duration_s: f64,
    pub rotation_range_deg: f64,
    pub device_id: Option<String>,
}

/// A step of a session in progress.
#[derive(Debug, Clone, PartialEq)]
pub enum ActiveStep {
    /// Boxed: a step with its result is three times a capture's size.
    Calibration(Box<StepStatus>),
    Capture(CaptureProgress),
}

impl ActiveStep {
    /// The tool the step follows.
    pub fn tool_id(&self) -> &str {
        match self {
            ActiveStep::Calibration(status) => status.kind.tool_id(),
            ActiveStep::Capture(capture) => &capture.tool_id,
        }
    }
}

impl TryFrom<&v1::CalibrationProgress> for ActiveStep {
    type Error = ConversionError;

    fn try_from(w: &v1::CalibrationProgress) -> Result<Self, ConversionError> {
        if w.method != i32::from(v1::CalibrationMethod::Unspecified) {
            return StepStatus::try_from(w).map(|s| ActiveStep::Calibration(Box::new(s)));
        }
        let phase = calibration_phase(w.phase, w.failed.as_ref(), &w.failure).map_err(|fault| {
            ConversionError {
                field: "surgnav.v1.CalibrationProgress.phase".to_owned(),
                fault,
            }
        })?;
        Ok(ActiveStep::Capture(CaptureProgress {
            step_id: w.calibration_id.clone(),
            tool_id: w.tool_id.clone(),
            phase,
            samples: w.samples,
            elapsed_s: w.elapsed_s,
            duration_s: w.duration_s,
            rotation_range_deg: w.rotation_range_deg,
            device_id: (!w.device_id.is_empty()).then(|| w.device_id.clone()),
        }))
    }
}

/// What a session holds (`GetSession`, `SaveSession`, `LoadSession`).
#[derive(Debug, Clone, PartialEq)]
pub struct SessionSnapshot {
    pub session_id: String,
    /// The session file on the server; `None` without a state directory.
    pub file: Option<String>,
    pub calibrations: Vec<CalibrationRecord>,
    pub landmarks: Vec<LandmarkRecord>,
    /// The registration in force, nudges included.
    pub registration: Option<ReceivedRegistration>,
    /// Computed, waiting to be accepted or rejected.
    pub pending_registration: Option<RegistrationRecord>,
    /// Every verification, in order.
    pub verifications: Vec<VerificationRecord>,
    /// Calibrations and captures in progress.
    pub active: Vec<ActiveStep>,
    /// Accepted marker print-scale corrections.
    pub print_scale: Vec<PrintScaleRecord>,
    /// The case the session belongs to; `None`: no case started.
    pub case_id: Option<String>,
    /// Restored from its file and not in force until the operator resumes its case.
    pub restored_not_in_force: bool,
    /// When the registration was accepted, unix ms; `None`: none, or unknown.
    pub registration_accepted_unix_ms: Option<u64>,
    /// Captured landmarks whose tool's tip calibration has since been replaced.
    pub stale_landmarks: Vec<String>,
    /// The server's start-up alarms (state files it could not restore).
    pub alarms: Vec<String>,
}

/// One entry of a session's audit trail.
#[derive(Debug, Clone, PartialEq)]
pub struct AuditEntry {
    pub seq: u64,
    pub unix_ms: u64,
    /// `operator`, `device` or `server`.
    pub actor: String,
    /// The headset, for `device`.
    pub device_id: Option<String>,
    pub action: String,
    pub before_sha256: String,
    pub after_sha256: String,
}

impl From<&v1::AuditEntry> for AuditEntry {
    fn from(w: &v1::AuditEntry) -> Self {
        Self {
            seq: w.seq,
            unix_ms: w.unix_ms,
            actor: w.actor.clone(),
            device_id: (!w.device_id.is_empty()).then(|| w.device_id.clone()),
            action: w.action.clone(),
            before_sha256: w.before_sha256.clone(),
            after_sha256: w.after_sha256.clone(),
        }
    }
}

/// A proposal from a planning peer, as the operator lists it.
#[derive(Debug, Clone, PartialEq)]
pub struct ProposalInfo {
    pub proposal_id: String,
    pub source: String,
    pub device_name: String,
    pub received_unix_ms: u64,
    /// `points` or `registration`.
    pub kind: String,
    /// (name, position mm) of a point list.
    pub points: Vec<(String, [f64; 3])>,
    /// Row-major 4x4 of a proposed registration (`reference_from_image`).
    pub reference_from_image: Option<Vec<f64>>,
    /// `pending`, `accepted` or `rejected`.
    pub decision: String,
    /// An accepted registration proposal: the pending registration it became.
    pub registration_id: Option<String>,
}

impl From<&v1::Proposal> for ProposalInfo {
    fn from(w: &v1::Proposal) -> Self {
        let (kind, points, reference_from_image) = match &w.content {
            Some(v1::proposal::Content::Points(list)) => (
                "points",
                list.points
                    .iter()
                    .map(|p| {
                        let v = p.position_mm.unwrap_or_default();
                        (p.name.clone(), [v.x, v.y, v.z])
                    })
                    .collect(),
                None,
            ),
            Some(v1::proposal::Content::ReferenceFromImage(t)) => {
                ("registration", Vec::new(), Some(t.row_major.clone()))
            }
            None => ("empty", Vec::new(), None),
        };
        Self {
            proposal_id: w.proposal_id.clone(),
            source: w.source.clone(),
            device_name: w.device_name.clone(),
            received_unix_ms: w.received_unix_ms,
            kind: kind.to_owned(),
            points,
            reference_from_image,
            decision: w.decision.clone(),
            registration_id: (!w.registration_id.is_empty()).then(|| w.registration_id.clone()),
        }
    }
}

fn all<'a, W: 'a, D>(items: &'a [W]) -> Result<Vec<D>, ConversionError>
where
    D: TryFrom<&'a W, Error = ConversionError>,
{
    items.iter().map(D::try_from).collect()
}

impl TryFrom<&v1::SessionSnapshot> for SessionSnapshot {
    type Error = ConversionError;

    fn try_from(w: &v1::SessionSnapshot) -> Result<Self, ConversionError> {
        Ok(Self {
            session_id: w.session_id.clone(),
            file: (!w.file.is_empty()).then(|| w.file.clone()),
            calibrations: all(&w.calibrations)?,
            landmarks: all(&w.landmarks)?,
            registration: w
                .registration
                .as_ref()
                .map(ReceivedRegistration::try_from)
                .transpose()?,
            pending_registration: w
                .pending_registration
                .as_ref()
                .map(RegistrationRecord::try_from)
                .transpose()?,
            verifications: all(&w.verifications)?,
            active: all(&w.active)?,
            print_scale: all(&w.print_scale)?,
            case_id: (!w.case_id.is_empty()).then(|| w.case_id.clone()),
            restored_not_in_force: w.restored_not_in_force,
            registration_accepted_unix_ms: (w.registration_accepted_unix_ms != 0)
                .then_some(w.registration_accepted_unix_ms),
            stale_landmarks: w.stale_landmarks.clone(),
            alarms: w.alarms.clone(),
        })
    }
}

/// A device's record with what the server adds to it (`GetDeviceRecord`, and accepting a
/// device step): where it is kept and the device's latest steps since the server started.
#[derive(Debug, Clone, PartialEq)]
pub struct DeviceSnapshot {
    pub record: DeviceRecord,
    /// The device file; `None` without a state directory.
    pub file: Option<String>,
    pub camera_calibration: Option<CameraCalibrationStatus>,
    pub time_offset_estimate: Option<TimeOffsetStatus>,
    pub print_scale: Option<PrintScaleStatus>,
}

impl TryFrom<&v1::DeviceRecord> for DeviceSnapshot {
    type Error = ConversionError;

    fn try_from(w: &v1::DeviceRecord) -> Result<Self, ConversionError> {
        Ok(Self {
            record: DeviceRecord::try_from(w)?,
            file: (!w.file.is_empty()).then(|| w.file.clone()),
            camera_calibration: w
                .camera_calibration
                .as_ref()
                .map(CameraCalibrationStatus::try_from)
                .transpose()?,
            time_offset_estimate: w
                .time_offset_estimate
                .as_ref()
                .map(TimeOffsetStatus::try_from)
                .transpose()?,
            print_scale: w
                .print_scale
                .as_ref()
                .map(PrintScaleStatus::try_from)
                .transpose()?,
        })
    }
}

/// A skin trace's progress (`StartSurfaceTrace`, `WatchSurfaceTrace`, …).
#[derive(Debug, Clone, PartialEq)]
pub struct TraceProgress {
    pub trace_id: String,
    /// `waiting`, `tracing`, `done`, `failed`, `cancelled`.
    pub phase: &'static str,
    pub points: u32,
    pub elapsed_s: f64,
    pub duration_s: f64,
    pub tool_id: String,
    pub device_id: String,
    pub failure: Option<String>,
    pub skipped_too_close: u32,
    pub skipped_too_fast: u32,
    pub skipped_uncertain: u32,
}

impl TraceProgress {
    pub fn is_terminal(&self) -> bool {
        matches!(self.phase, "done" | "failed" | "cancelled" | "rejected")
    }
}

impl From<&v1::SurfaceTraceStatus> for TraceProgress {
    fn from(s: &v1::SurfaceTraceStatus) -> Self {
        let phase = match v1::CalibrationPhase::try_from(s.phase) {
            Ok(v1::CalibrationPhase::WaitingForTool) => "waiting",
            Ok(v1::CalibrationPhase::Capturing | v1::CalibrationPhase::Computing) => "tracing",
            Ok(v1::CalibrationPhase::Pending) => "pending",
            Ok(v1::CalibrationPhase::Done) => "done",
            Ok(v1::CalibrationPhase::Failed) => "failed",
            Ok(v1::CalibrationPhase::Cancelled) => "cancelled",
            Ok(v1::CalibrationPhase::Rejected) => "rejected",
            Ok(v1::CalibrationPhase::Unspecified) | Err(_) => "unknown",
        };
        Self {
            trace_id: s.trace_id.clone(),
            phase,
            points: s.points,
            elapsed_s: s.elapsed_s,
            duration_s: s.duration_s,
            tool_id: s.tool_id.clone(),
            device_id: s.device_id.clone(),
            failure: (!s.failure.is_empty()).then(|| s.failure.clone()),
            skipped_too_close: s.skipped_too_close,
            skipped_too_fast: s.skipped_too_fast,
            skipped_uncertain: s.skipped_uncertain,
        }
    }
}
