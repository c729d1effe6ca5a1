//! What the server commands print: a serialisable view of each answer
//! (the domain values and plain structs [`crate::client`] returns; the
//! `--json` output, with frames and units in the field names) and its text
//! form. Pure: no calls, no IO, so every format is unit-tested here.
//!
//! Conventions: lengths in mm, angles in degrees, transforms row-major
//! 4x4 named for what they map (`reference_from_image`), times since the
//! Unix epoch in ms (`completed_unix_ms`, shown as UTC in text).

use std::fmt::Write as _;

use nalgebra::Isometry3;
use serde::Serialize;
use surgnav_core::calibration::reference_pivot::PivotFrame;
use surgnav_core::session::{
    CalibrationRecord, LandmarkRecord, Outcome, PrintScaleRecord, RegistrationRecord, StepKind,
    StepPhase, StepStatus, VerificationRecord,
};
use surgnav_core::update::TrackingState;
use surgnav_proto::convert::ReceivedRegistration;

use crate::client::{
    ActiveStep, CaptureProgress, DeviceInfo, ServerInfo, SessionInfo, SessionSnapshot,
    TraceProgress, TrackingEvent,
};

/// The translation of a rigid transform, mm.
fn translation(pose: Option<&Isometry3<f64>>) -> Option<[f64; 3]> {
    pose.map(|p| p.translation.vector.into())
}

fn mm3(v: &[f64; 3]) -> String {
    format!("[{:.2}, {:.2}, {:.2}]", v[0], v[1], v[2])
}

fn or_dash(value: Option<String>) -> String {
    value.unwrap_or_else(|| "-".to_owned())
}

/// `2026-12-14 19:20:05 UTC` from Unix ms (civil-from-days, H. Hinnant);
/// `-` for 0 (not recorded).
pub fn utc(unix_ms: u64) -> String {
    if unix_ms == 0 {
        return "-".to_owned();
    }
    let secs = unix_ms / 1000;
    let days = i64::try_from(secs / 86_400).unwrap_or(i64::MAX / 2);
    let rem = secs % 86_400;
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02} {:02}:{:02}:{:02} UTC",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

/// A tool step's phase as JSON names it (text shows it upper-case, `WAITING_FOR_TOOL`):
/// collecting is `waiting_for_tool` until the first sample, then `capturing`; accepted is
/// `done`.
pub fn phase_name(phase: &StepPhase, samples: u32) -> &'static str {
    match phase {
        StepPhase::Collecting if samples == 0 => "waiting_for_tool",
        StepPhase::Collecting => "capturing",
        StepPhase::Accepted => "done",
        other => other.name(),
    }
}

/// Why a step failed, when it did and the server said why.
pub fn failure(phase: &StepPhase) -> Option<String> {
    match phase {
        StepPhase::Failed(why) if !why.detail.is_empty() => Some(why.detail.clone()),
        _ => None,
    }
}

/// A tracking state's name and its age (0 while tracked).
fn tracking(state: TrackingState) -> (&'static str, f64) {
    match state {
        TrackingState::Tracked => ("tracked", 0.0),
        TrackingState::Extended { age_s } => ("extended", age_s),
        TrackingState::Lost { age_s } => ("lost", age_s),
    }
}

// ---------------------------------------------------------------- server

#[derive(Debug, Serialize)]
pub struct ServerInfoReport {
    pub server_version: String,
    pub protocol_version: u32,
    pub application_name: String,
    /// Hex; empty when the server runs no headset endpoint.
    pub certificate_sha256: String,
}

impl From<&ServerInfo> for ServerInfoReport {
    fn from(i: &ServerInfo) -> Self {
        Self {
            server_version: i.server_version.clone(),
            protocol_version: i.protocol_version,
            application_name: i.application_name.clone(),
            certificate_sha256: i.certificate_sha256.clone(),
        }
    }
}

impl ServerInfoReport {
    pub fn to_text(&self) -> String {
        format!(
            "server {} (protocol v{}), application: {}\ncertificate SHA-256: {}\n",
            self.server_version,
            self.protocol_version,
            self.application_name,
            if self.certificate_sha256.is_empty() {
                "none"
            } else {
                &self.certificate_sha256
            }
        )
    }
}

#[derive(Debug, Serialize)]
pub struct SessionsReport {
    pub sessions: Vec<SessionEntry>,
}

#[derive(Debug, Serialize)]
pub struct SessionEntry {
    pub session_id: String,
    pub application_name: String,
    pub device_ids: Vec<String>,
}

impl From<&[SessionInfo]> for SessionsReport {
    fn from(sessions: &[SessionInfo]) -> Self {
        Self {
            sessions: sessions
                .iter()
                .map(|s| SessionEntry {
                    session_id: s.session_id.clone(),
                    application_name: s.application_name.clone(),
                    device_ids: s.device_ids.clone(),
                })
                .collect(),
        }
    }
}

impl SessionsReport {
    pub fn to_text(&self) -> String {
        if self.sessions.is_empty() {
            return "no sessions\n".to_owned();
        }
        let mut out = format!("{:<20} {:<32} devices\n", "session", "application");
        for s in &self.sessions {
            let devices = if s.device_ids.is_empty() {
                "none".to_owned()
            } else {
                s.device_ids.join(", ")
            };
            let _ = writeln!(
                out,
                "{:<20} {:<32} {devices}",
                s.session_id, s.application_name
            );
        }
        out
    }
}

#[derive(Debug, Serialize)]
pub struct DevicesReport {
    pub devices: Vec<DeviceEntry>,
}

#[derive(Debug, Serialize)]
pub struct DeviceEntry {
    pub device_id: String,
    pub kind: &'static str,
    pub session_id: String,
    pub connected: bool,
    pub frames_received: u64,
    pub frames_processed: u64,
    pub frames_dropped: u64,
    pub frames_refused: u64,
    pub round_trip_ms: f64,
    pub latencies: Vec<LatencyEntry>,
}

#[derive(Debug, Serialize)]
pub struct LatencyEntry {
    pub stage: String,
    pub p50_us: u64,
    pub p95_us: u64,
    pub p99_us: u64,
    pub max_us: u64,
    pub samples: u64,
}

impl From<&[DeviceInfo]> for DevicesReport {
    fn from(devices: &[DeviceInfo]) -> Self {
        Self {
            devices: devices
                .iter()
                .map(|d| DeviceEntry {
                    device_id: d.device_id.clone(),
                    kind: d.kind.name(),
                    session_id: d.session_id.clone(),
                    connected: d.connected,
                    frames_received: d.frames_received,
                    frames_processed: d.frames_processed,
                    frames_dropped: d.frames_dropped,
                    frames_refused: d.frames_refused,
                    round_trip_ms: d.round_trip_ms,
                    latencies: d
                        .latencies
                        .iter()
                        .map(|l| LatencyEntry {
                            stage: l.stage.clone(),
                            p50_us: l.p50_us,
                            p95_us: l.p95_us,
                            p99_us: l.p99_us,
                            max_us: l.max_us,
                            samples: l.samples,
                        })
                        .collect(),
                })
                .collect(),
        }
    }
}

impl DevicesReport {
    pub fn to_text(&self) -> String {
        if self.devices.is_empty() {
            return "no devices\n".to_owned();
        }
        let mut out = format!(
            "{:<20} {:<11} {:<14} {:<12} {:>9} {:>9} {:>8} {:>8} {:>8}  server p50/p95/p99\n",
            "device",
            "kind",
            "session",
            "state",
            "received",
            "processed",
            "dropped",
            "refused",
            "rtt"
        );
        for d in &self.devices {
            let server = d
                .latencies
                .iter()
                .find(|l| l.stage == "server")
                .map_or_else(
                    || "-".to_owned(),
                    |l| {
                        format!(
                            "{:.1}/{:.1}/{:.1} ms",
                            l.p50_us as f64 / 1e3,
                            l.p95_us as f64 / 1e3,
                            l.p99_us as f64 / 1e3
                        )
                    },
                );
            let rtt = if d.connected {
                format!("{:.1} ms", d.round_trip_ms)
            } else {
                "-".to_owned()
            };
            let _ = writeln!(
                out,
                "{:<20} {:<11} {:<14} {:<12} {:>9} {:>9} {:>8} {:>8} {:>8}  {server}",
                d.device_id,
                d.kind,
                d.session_id,
                if d.connected {
                    "connected"
                } else {
                    "disconnected"
                },
                d.frames_received,
                d.frames_processed,
                d.frames_dropped,
                d.frames_refused,
                rtt,
            );
        }
        out
    }
}

// -------------------------------------------------------------- tracking

/// One tracking update, one line (`surgnav watch`). Positions in the
/// headset frame (hmd), mm.
#[derive(Debug, Serialize)]
pub struct TrackingLine {
    pub device_id: String,
    pub frame_sequence: u64,
    pub capture_time_ns: i64,
    pub bodies: Vec<BodyEntry>,
    pub tools: Vec<ToolEntry>,
    /// Whether the registered model is placed (`hmd_from_image` sent).
    pub registered: bool,
    /// Frames of this headset dropped since the previous update.
    pub frames_dropped: u64,
    /// Server time from the frame's last byte to the update leaving.
    pub server_latency_ms: Option<f64>,
    /// The tracking pipeline's part of it.
    pub pipeline_ms: Option<f64>,
}

#[derive(Debug, Serialize)]
pub struct BodyEntry {
    pub body_id: String,
    pub state: &'static str,
    pub age_s: f64,
    pub origin_in_hmd_mm: Option<[f64; 3]>,
    pub position_sigma_mm: Option<f64>,
}

#[derive(Debug, Serialize)]
pub struct ToolEntry {
    pub tool_id: String,
    pub state: &'static str,
    pub age_s: f64,
    /// Absent when lost or not calibrated.
    pub tip_in_hmd_mm: Option<[f64; 3]>,
}

impl From<&TrackingEvent> for TrackingLine {
    fn from(event: &TrackingEvent) -> Self {
        let u = &event.update;
        let server_ns = u.server_send_ns.saturating_sub(u.server_receive_ns);
        Self {
            device_id: event.device_id.clone(),
            frame_sequence: u.frame_sequence,
            capture_time_ns: u.capture_time_ns,
            bodies: u
                .bodies
                .iter()
                .map(|b| {
                    let (state, age_s) = tracking(b.state);
                    BodyEntry {
                        body_id: b.body_id.clone(),
                        state,
                        age_s,
                        origin_in_hmd_mm: translation(b.hmd_from_body.as_ref()),
                        position_sigma_mm: Some(b.quality.position_sigma_mm),
                    }
                })
                .collect(),
            tools: u
                .tools
                .iter()
                .map(|t| {
                    let (state, age_s) = tracking(t.state);
                    ToolEntry {
                        tool_id: t.tool_id.clone(),
                        state,
                        age_s,
                        tip_in_hmd_mm: translation(t.hmd_from_tip.as_ref()),
                    }
                })
                .collect(),
            registered: u.hmd_from_image.is_some(),
            frames_dropped: u.frames_dropped,
            server_latency_ms: (u.server_send_ns > 0 && u.server_receive_ns > 0 && server_ns >= 0)
                .then(|| server_ns as f64 / 1e6),
            pipeline_ms: Some(u.timings.total_us as f64 / 1e3),
        }
    }
}

impl TrackingLine {
    pub fn to_text(&self) -> String {
        let mut out = format!("{} #{}", self.device_id, self.frame_sequence);
        for b in &self.bodies {
            let _ = write!(out, "  {} {}", b.body_id, b.state);
            if b.state == "extended" {
                let _ = write!(out, " {:.1}s", b.age_s);
            }
        }
        for t in &self.tools {
            match &t.tip_in_hmd_mm {
                Some(tip) => {
                    let _ = write!(out, "  tip {} {} mm", t.tool_id, mm3(tip));
                }
                None => {
                    let _ = write!(out, "  tip {} {}", t.tool_id, t.state);
                }
            }
        }
        if self.registered {
            out.push_str("  model placed");
        }
        let _ = write!(
            out,
            "  server {} (pipeline {})",
            or_dash(self.server_latency_ms.map(|v| format!("{v:.1} ms"))),
            or_dash(self.pipeline_ms.map(|v| format!("{v:.1} ms")))
        );
        if self.frames_dropped > 0 {
            let _ = write!(out, "  {} dropped", self.frames_dropped);
        }
        out.push('\n');
        out
    }
}

// ----------------------------------------------------------- calibration

#[derive(Debug, Serialize)]
pub struct CalibrationReport {
    pub calibration_id: String,
    pub tool_id: String,
    pub method: &'static str,
    pub tip_offset_in_tool_mm: Option<[f64; 3]>,
    /// Unit vector in the tool frame, from the tip towards the handle;
    /// absent when the method cannot tell it (pivot alone).
    pub shaft_direction_in_tool: Option<[f64; 3]>,
    pub rms_residual_mm: f64,
    pub angular_spread_deg: f64,
    pub samples_used: u32,
    pub samples_rejected: u32,
    pub rotation_range_deg: f64,
    pub device_id: String,
    pub completed_unix_ms: u64,
    /// Pivot only: the frame it was solved in, `"reference <body> (n of m frames)"` or
    /// `"world (why)"`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub solved_in: Option<String>,
}

/// A pivot's frame in words.
fn pivot_frame_text(f: &PivotFrame) -> String {
    match f {
        PivotFrame::World { reason } => format!("world ({reason})"),
        PivotFrame::Reference {
            body,
            frames,
            tool_frames,
        } => format!("reference {body} ({frames} of {tool_frames} frames)"),
    }
}

impl From<&CalibrationRecord> for CalibrationReport {
    fn from(r: &CalibrationRecord) -> Self {
        Self {
            calibration_id: r.calibration_id.clone(),
            tool_id: r.tool_id.clone(),
            method: r.method.name(),
            tip_offset_in_tool_mm: Some(r.tip_offset_mm),
            shaft_direction_in_tool: r.shaft_direction,
            rms_residual_mm: r.rms_residual_mm,
            angular_spread_deg: r.angular_spread_deg,
            samples_used: r.samples_used,
            samples_rejected: r.samples_rejected,
            rotation_range_deg: r.rotation_range_deg,
            device_id: r.device_id.clone(),
            completed_unix_ms: r.completed_unix_ms,
            solved_in: r.pivot_frame.as_ref().map(pivot_frame_text),
        }
    }
}

impl CalibrationReport {
    pub fn to_text(&self) -> String {
        let shaft = self.shaft_direction_in_tool.map_or_else(
            || "unknown (pivot alone; add a spin calibration)".to_owned(),
            |d| format!("[{:.4}, {:.4}, {:.4}]", d[0], d[1], d[2]),
        );
        let solved_in = self
            .solved_in
            .as_ref()
            .map(|s| format!("  solved in          {s}\n"))
            .unwrap_or_default();
        format!(
            "calibration {} of {} ({})\n  tip offset (tool)  {}\n  shaft (tool)       {shaft}\n{solved_in}  RMS residual       {:.3} mm\n  angular spread     {:.2}°\n  samples            {} used, {} rejected\n  rotation range     {:.1}°\n  headset            {}\n  completed          {}\n",
            self.calibration_id,
            self.tool_id,
            self.method,
            or_dash(
                self.tip_offset_in_tool_mm
                    .map(|t| format!("{} mm", mm3(&t)))
            ),
            self.rms_residual_mm,
            self.angular_spread_deg,
            self.samples_used,
            self.samples_rejected,
            self.rotation_range_deg,
            if self.device_id.is_empty() {
                "-"
            } else {
                &self.device_id
            },
            utc(self.completed_unix_ms),
        )
    }

    /// One line, for session listings.
    fn to_line(&self) -> String {
        format!(
            "{:<14} {:<17} tip {} mm  RMS {:.3} mm  ({}, {})",
            self.tool_id,
            self.method,
            or_dash(self.tip_offset_in_tool_mm.map(|t| mm3(&t))),
            self.rms_residual_mm,
            self.calibration_id,
            utc(self.completed_unix_ms)
        )
    }
}

#[derive(Debug, Serialize)]
pub struct ProgressReport {
    pub calibration_id: String,
    pub tool_id: String,
    pub method: &'static str,
    pub phase: &'static str,
    pub samples: u32,
    pub elapsed_s: f64,
    pub duration_s: f64,
    pub rotation_range_deg: f64,
    pub device_id: String,
    /// Why it failed, when the phase is `failed`.
    pub failure: Option<String>,
    /// When the phase is `done`.
    pub result: Option<CalibrationReport>,
}

impl From<&StepStatus> for ProgressReport {
    fn from(p: &StepStatus) -> Self {
        Self {
            calibration_id: p.step_id.clone(),
            tool_id: p.kind.tool_id().to_owned(),
            method: match &p.kind {
                StepKind::Calibration { method, .. } => method.name(),
                StepKind::Landmark { .. }
                | StepKind::Verification { .. }
                | StepKind::Trace { .. } => "unspecified",
            },
            phase: phase_name(&p.phase, p.samples),
            samples: p.samples,
            elapsed_s: p.elapsed_s,
            duration_s: p.duration_s,
            rotation_range_deg: p.rotation_range_deg,
            device_id: p.device_id.clone().unwrap_or_default(),
            failure: failure(&p.phase),
            result: match &p.outcome {
                Some(Outcome::Calibration(record)) => Some(CalibrationReport::from(record)),
                _ => None,
            },
        }
    }
}

/// A capture in progress has no method: shown as `unspecified`, as the wire names it.
impl From<&CaptureProgress> for ProgressReport {
    fn from(c: &CaptureProgress) -> Self {
        Self {
            calibration_id: c.step_id.clone(),
            tool_id: c.tool_id.clone(),
            method: "unspecified",
            phase: phase_name(&c.phase, c.samples),
            samples: c.samples,
            elapsed_s: c.elapsed_s,
            duration_s: c.duration_s,
            rotation_range_deg: c.rotation_range_deg,
            device_id: c.device_id.clone().unwrap_or_default(),
            failure: failure(&c.phase),
            result: None,
        }
    }
}

impl From<&ActiveStep> for ProgressReport {
    fn from(step: &ActiveStep) -> Self {
        match step {
            ActiveStep::Calibration(status) => Self::from(status.as_ref()),
            ActiveStep::Capture(capture) => Self::from(capture),
        }
    }
}

impl ProgressReport {
    /// The status on one line, without a newline (the caller rewrites it
    /// in place on a terminal).
    pub fn to_line(&self) -> String {
        let mut out = format!(
            "{} {} {}: {}",
            self.calibration_id,
            self.tool_id,
            self.method,
            self.phase.to_ascii_uppercase()
        );
        let _ = write!(
            out,
            "  {:.1}/{:.1} s  {} samples",
            self.elapsed_s, self.duration_s, self.samples
        );
        if self.rotation_range_deg > 0.0 {
            let _ = write!(out, "  rotation {:.0}°", self.rotation_range_deg);
        }
        if !self.device_id.is_empty() {
            let _ = write!(out, "  from {}", self.device_id);
        }
        if let Some(failure) = &self.failure {
            let _ = write!(out, "  ({failure})");
        }
        out
    }

    /// The status line, then the result when there is one.
    pub fn to_text(&self) -> String {
        let mut out = self.to_line();
        out.push('\n');
        if let Some(result) = &self.result {
            out.push_str(&result.to_text());
        }
        out
    }
}

// -------------------------------------------------------------- landmarks

#[derive(Debug, Serialize)]
pub struct LandmarkReport {
    pub landmark_id: String,
    /// Averaged over the still window, in the patient reference body's frame.
    pub tip_in_reference_mm: Option<[f64; 3]>,
    pub spread_mm: f64,
    pub samples: u32,
    pub tool_id: String,
    pub device_id: String,
    /// Which samples were averaged when not the whole window.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub selection: Option<String>,
}

impl From<&LandmarkRecord> for LandmarkReport {
    fn from(c: &LandmarkRecord) -> Self {
        Self {
            landmark_id: c.landmark_id.clone(),
            tip_in_reference_mm: Some(c.tip_in_reference_mm),
            spread_mm: c.spread_mm,
            samples: c.samples,
            tool_id: c.tool_id.clone(),
            device_id: c.device_id.clone(),
            selection: c.selection.clone(),
        }
    }
}

impl LandmarkReport {
    fn to_line(&self) -> String {
        format!(
            "{:<18} {} mm (reference)  spread {:.2} mm  {} samples  {} via {}{}",
            self.landmark_id,
            or_dash(self.tip_in_reference_mm.map(|p| mm3(&p))),
            self.spread_mm,
            self.samples,
            self.tool_id,
            if self.device_id.is_empty() {
                "-"
            } else {
                &self.device_id
            },
            self.selection
                .as_ref()
                .map(|s| format!("  ({s})"))
                .unwrap_or_default(),
        )
    }

    pub fn to_text(&self) -> String {
        format!("captured {}\n", self.to_line())
    }
}

#[derive(Debug, Serialize)]
pub struct UndoReport {
    /// The landmark named, or `None` for the most recent capture.
    pub landmark_id: Option<String>,
    pub undone: bool,
}

impl UndoReport {
    pub fn to_text(&self) -> String {
        match &self.landmark_id {
            Some(id) => format!("undid the capture of {id}\n"),
            None => "undid the most recent landmark capture\n".to_owned(),
        }
    }
}

// ----------------------------------------------------------- registration

#[derive(Debug, Serialize)]
pub struct RegistrationReport {
    pub registration_id: String,
    pub accepted: bool,
    /// The patient reference body the registration is held relative to.
    pub reference_body: String,
    /// Image space (LPS, mm) to the reference body's frame, nudges included.
    pub reference_from_image: Option<Vec<f64>>,
    pub fre_mm: f64,
    pub estimated_fle_mm: f64,
    /// How the targets' TRE was predicted.
    pub tre_model: String,
    /// The FRE the first-order model expects (absent with Fitzpatrick–West–Maurer).
    pub expected_fre_mm: Option<f64>,
    /// Who computed it when not the server (a planning peer's registration, adopted).
    pub proposed_by: Option<String>,
    pub nudges: u32,
    pub points: Vec<PointEntry>,
    pub targets: Vec<TargetEntry>,
    /// How a surface registration fitted the traced skin (absent for paired-point ones).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub surface: Option<surgnav_core::session::SurfaceFitRecord>,
}

#[derive(Debug, Serialize)]
pub struct PointEntry {
    pub landmark_id: String,
    pub residual_mm: f64,
    /// Absent when it cannot be computed (3 points, or the rest degenerate).
    pub leave_one_out_error_mm: Option<f64>,
    pub outlier: bool,
}

#[derive(Debug, Serialize)]
pub struct TargetEntry {
    pub target_id: String,
    /// By the registration's `tre_model`.
    pub predicted_tre_mm: f64,
    /// Where the target was touched (a held-out landmark).
    pub measured_error_mm: Option<f64>,
}

/// A registration as computed (no nudges).
impl From<&RegistrationRecord> for RegistrationReport {
    fn from(r: &RegistrationRecord) -> Self {
        Self::new(r, 0)
    }
}

/// The registration in force: its pose includes the nudges.
impl From<&ReceivedRegistration> for RegistrationReport {
    fn from(r: &ReceivedRegistration) -> Self {
        Self::new(&r.registration, r.nudges)
    }
}

impl RegistrationReport {
    fn new(r: &RegistrationRecord, nudges: u32) -> Self {
        Self {
            registration_id: r.registration_id.clone(),
            accepted: r.accepted,
            reference_body: r.reference_body.clone(),
            reference_from_image: Some(r.reference_from_image.to_vec()),
            fre_mm: r.fre_mm,
            estimated_fle_mm: r.estimated_fle_mm,
            tre_model: if r.tre_model.is_empty() {
                "Fitzpatrick-West-Maurer 1998 (isotropic FLE from FRE)".to_owned()
            } else {
                r.tre_model.clone()
            },
            expected_fre_mm: r.expected_fre_mm,
            proposed_by: r.proposed_by.clone(),
            nudges,
            points: r
                .points
                .iter()
                .map(|p| PointEntry {
                    landmark_id: p.landmark_id.clone(),
                    residual_mm: p.residual_mm,
                    leave_one_out_error_mm: p.leave_one_out_error_mm.filter(|e| e.is_finite()),
                    outlier: p.outlier,
                })
                .collect(),
            targets: r
                .targets
                .iter()
                .map(|t| TargetEntry {
                    target_id: t.target_id.clone(),
                    predicted_tre_mm: t.predicted_tre_mm,
                    measured_error_mm: t.measured_error_mm,
                })
                .collect(),
            surface: r.surface.clone(),
        }
    }

    pub fn to_text(&self) -> String {
        let state = if self.accepted {
            "in force".to_owned()
        } else {
            format!(
                "pending: `surgnav registration accept {id}` or `reject {id}`",
                id = self.registration_id
            )
        };
        let mut out = format!(
            "registration {} ({state})\n  held relative to  {}\n  FRE (RMS)         {:.3} mm over {} points\n  estimated FLE     {:.3} mm\n",
            self.registration_id,
            if self.reference_body.is_empty() {
                "-"
            } else {
                &self.reference_body
            },
            self.fre_mm,
            self.points.len(),
            self.estimated_fle_mm,
        );
        match &self.proposed_by {
            Some(peer) => {
                let _ = writeln!(
                    out,
                    "  computed by       {peer} (residuals at the landmarks captured here; no TRE prediction)"
                );
            }
            None => {
                let _ = writeln!(out, "  TRE predicted by  {}", self.tre_model);
            }
        }
        if let Some(f) = &self.surface {
            let [tx, ty, tz] = f.weakest_translation_direction;
            let [rx, ry, rz] = f.weakest_rotation_axis;
            let _ = write!(
                out,
                "  surface match     trace {} on model {}, from {}\n    RMS distance    {:.3} mm, {} of {} points used ({:.0} %)\n    conditioning    {:.2e}; weakest: slide ({tx:.2}, {ty:.2}, {tz:.2}), turn about ({rx:.2}, {ry:.2}, {rz:.2}), {:.2} mm (1σ)\n    change          {:.3} mm, {:.3}° from the start{}\n  (FRE and residuals: the registration landmarks at the surface pose)\n",
                f.trace_id,
                f.model_id,
                f.start,
                f.rms_distance_mm,
                f.used_points,
                f.traced_points,
                f.used_fraction * 100.0,
                f.conditioning,
                f.weak_motion_mm,
                f.change_translation_mm,
                f.change_rotation_deg,
                if f.converged { "" } else { " (NOT converged)" },
            );
        }
        if let Some(expected) = self.expected_fre_mm {
            let _ = writeln!(out, "  expected FRE      {expected:.3} mm");
        }
        if self.nudges > 0 {
            let _ = writeln!(out, "  manual nudges     {}", self.nudges);
        }
        if let Some(m) = self.reference_from_image.as_ref().filter(|m| m.len() == 16) {
            out.push_str("  reference_from_image (row-major, mm):\n");
            for row in m.chunks(4) {
                let _ = writeln!(
                    out,
                    "    {:>10.4} {:>10.4} {:>10.4} {:>10.3}",
                    row[0], row[1], row[2], row[3]
                );
            }
        }
        let _ = writeln!(
            out,
            "  {:<24} {:>11} {:>14}",
            "point", "residual", "leave-one-out"
        );
        for p in &self.points {
            let loo = or_dash(p.leave_one_out_error_mm.map(|e| format!("{e:.3} mm")));
            let flag = if p.outlier { "  OUTLIER" } else { "" };
            let _ = writeln!(
                out,
                "  {:<24} {:>8.3} mm {:>14}{flag}",
                p.landmark_id, p.residual_mm, loo
            );
        }
        if !self.targets.is_empty() {
            let _ = writeln!(
                out,
                "  {:<24} {:>14} {:>14}",
                "target", "predicted TRE", "measured"
            );
            for t in &self.targets {
                let measured = or_dash(t.measured_error_mm.map(|e| format!("{e:.3} mm")));
                let _ = writeln!(
                    out,
                    "  {:<24} {:>11.3} mm {:>14}",
                    t.target_id, t.predicted_tre_mm, measured
                );
            }
        }
        out
    }
}

/// A skin trace's progress, as `surgnav registration trace …` shows it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TraceReport {
    pub trace_id: String,
    /// `waiting`, `tracing`, `done`, `failed`, `cancelled`.
    pub phase: String,
    pub points: u32,
    pub elapsed_s: f64,
    pub duration_s: f64,
    pub tool_id: String,
    pub device_id: String,
    /// Why it failed.
    pub failure: Option<String>,
    /// Once done: frames skipped because the tip lingered, jumped, or was uncertain.
    pub skipped_too_close: u32,
    pub skipped_too_fast: u32,
    pub skipped_uncertain: u32,
}

impl From<&TraceProgress> for TraceReport {
    fn from(p: &TraceProgress) -> Self {
        Self {
            trace_id: p.trace_id.clone(),
            phase: p.phase.to_owned(),
            points: p.points,
            elapsed_s: p.elapsed_s,
            duration_s: p.duration_s,
            tool_id: p.tool_id.clone(),
            device_id: p.device_id.clone(),
            failure: p.failure.clone(),
            skipped_too_close: p.skipped_too_close,
            skipped_too_fast: p.skipped_too_fast,
            skipped_uncertain: p.skipped_uncertain,
        }
    }
}

impl TraceReport {
    pub fn to_text(&self) -> String {
        let mut out = format!(
            "trace {} ({}): {} points, {:.1} of {:.0} s, tool {}, headset {}\n",
            self.trace_id,
            self.phase,
            self.points,
            self.elapsed_s,
            self.duration_s,
            self.tool_id,
            if self.device_id.is_empty() {
                "-"
            } else {
                &self.device_id
            },
        );
        if self.phase == "done" {
            let _ = writeln!(
                out,
                "  skipped frames: {} too close to the last point, {} too fast, {} too uncertain\n  next: `surgnav registration compute --surface`",
                self.skipped_too_close, self.skipped_too_fast, self.skipped_uncertain
            );
        }
        if let Some(f) = &self.failure {
            let _ = writeln!(out, "  failed: {f}");
        }
        out
    }
}

#[derive(Debug, Serialize)]
pub struct RejectReport {
    pub registration_id: String,
    pub rejected: bool,
}

impl RejectReport {
    pub fn to_text(&self) -> String {
        format!(
            "registration {} rejected; the registration in force (if any) stays\n",
            self.registration_id
        )
    }
}

// ----------------------------------------------------------- verification

#[derive(Debug, Serialize)]
pub struct VerificationReport {
    pub landmark_id: String,
    pub error_mm: f64,
    pub tolerance_mm: f64,
    pub within_tolerance: bool,
    /// `PASS` or `FLAGGED`.
    pub verdict: &'static str,
    pub tool_id: String,
    pub device_id: String,
    pub completed_unix_ms: u64,
}

impl From<&VerificationRecord> for VerificationReport {
    fn from(v: &VerificationRecord) -> Self {
        Self {
            landmark_id: v.landmark_id.clone(),
            error_mm: v.error_mm,
            tolerance_mm: v.tolerance_mm,
            within_tolerance: v.within_tolerance,
            verdict: if v.within_tolerance {
                "PASS"
            } else {
                "FLAGGED"
            },
            tool_id: v.tool_id.clone(),
            device_id: v.device_id.clone(),
            completed_unix_ms: v.completed_unix_ms,
        }
    }
}

impl VerificationReport {
    fn to_line(&self) -> String {
        format!(
            "{:<7} {:<18} {:.2} mm (tolerance {:.2} mm) with {}  {}",
            self.verdict,
            self.landmark_id,
            self.error_mm,
            self.tolerance_mm,
            self.tool_id,
            utc(self.completed_unix_ms)
        )
    }

    pub fn to_text(&self) -> String {
        let mut out = self.to_line();
        out.push('\n');
        if !self.within_tolerance {
            let _ = writeln!(
                out,
                "the error exceeds the tolerance: re-calibrate {} before navigating",
                self.tool_id
            );
        }
        out
    }
}

// ---------------------------------------------------------------- session

#[derive(Debug, Serialize)]
pub struct SessionReport {
    pub session_id: String,
    /// The case the session belongs to; absent before a case is started.
    pub case_id: Option<String>,
    /// Restored from its file and NOT in force until resumed.
    pub restored_not_in_force: bool,
    pub registration_accepted_unix_ms: Option<u64>,
    /// Captured landmarks whose tool's tip calibration has since been replaced.
    pub stale_landmarks: Vec<String>,
    /// The server's start-up alarms (state files it could not restore).
    pub alarms: Vec<String>,
    /// Where the session is kept on the server; absent without a state directory.
    pub file: Option<String>,
    pub calibrations: Vec<CalibrationReport>,
    pub landmarks: Vec<LandmarkReport>,
    pub registration: Option<RegistrationReport>,
    pub pending_registration: Option<RegistrationReport>,
    pub verifications: Vec<VerificationReport>,
    pub active: Vec<ProgressReport>,
    pub print_scale: Vec<PrintScaleLine>,
}

/// An accepted marker print-scale correction.
#[derive(Debug, Serialize)]
pub struct PrintScaleLine {
    pub marker: String,
    pub body_id: String,
    pub scale: f64,
    pub uncertainty: f64,
    pub device_id: String,
}

impl PrintScaleLine {
    fn to_line(&self) -> String {
        format!(
            "{}: scale {:.5} ({:+.2} % ± {:.2} %), body {}, seen by {}",
            self.marker,
            self.scale,
            (self.scale - 1.0) * 100.0,
            self.uncertainty * 100.0,
            self.body_id,
            self.device_id
        )
    }
}

impl From<&PrintScaleRecord> for PrintScaleLine {
    fn from(p: &PrintScaleRecord) -> Self {
        Self {
            marker: p.marker.clone(),
            body_id: p.body_id.clone(),
            scale: p.scale,
            uncertainty: p.uncertainty,
            device_id: p.device_id.clone(),
        }
    }
}

impl From<&SessionSnapshot> for SessionReport {
    fn from(s: &SessionSnapshot) -> Self {
        Self {
            session_id: s.session_id.clone(),
            case_id: s.case_id.clone(),
            restored_not_in_force: s.restored_not_in_force,
            registration_accepted_unix_ms: s.registration_accepted_unix_ms,
            stale_landmarks: s.stale_landmarks.clone(),
            alarms: s.alarms.clone(),
            file: s.file.clone(),
            calibrations: s.calibrations.iter().map(CalibrationReport::from).collect(),
            landmarks: s.landmarks.iter().map(LandmarkReport::from).collect(),
            registration: s.registration.as_ref().map(RegistrationReport::from),
            pending_registration: s
                .pending_registration
                .as_ref()
                .map(RegistrationReport::from),
            verifications: s
                .verifications
                .iter()
                .map(VerificationReport::from)
                .collect(),
            active: s.active.iter().map(ProgressReport::from).collect(),
            print_scale: s.print_scale.iter().map(PrintScaleLine::from).collect(),
        }
    }
}

impl SessionReport {
    fn is_empty(&self) -> bool {
        self.calibrations.is_empty()
            && self.landmarks.is_empty()
            && self.registration.is_none()
            && self.pending_registration.is_none()
            && self.verifications.is_empty()
            && self.active.is_empty()
            && self.print_scale.is_empty()
    }

    pub fn to_text(&self) -> String {
        let mut out = String::new();
        for alarm in &self.alarms {
            let _ = writeln!(out, "ALARM: {alarm}");
        }
        let _ = write!(
            out,
            "session {}\n  file            {}\n",
            self.session_id,
            self.file
                .as_deref()
                .unwrap_or("none (the server keeps no state directory)")
        );
        let _ = writeln!(
            out,
            "  case            {}",
            self.case_id.as_deref().unwrap_or("none started")
        );
        if self.restored_not_in_force {
            out.push_str("  NOT IN FORCE    restored from its file: resume its case (surgnav session resume --case ID) or start a new one\n");
        }
        if let Some(ms) = self.registration_accepted_unix_ms {
            let _ = writeln!(out, "  accepted        {}", utc(ms));
        }
        if !self.stale_landmarks.is_empty() {
            let _ = writeln!(
                out,
                "  STALE CAPTURES  {}: captured with a tip calibration since replaced; capture again, then register",
                self.stale_landmarks.join(", ")
            );
        }
        if self.is_empty() {
            out.push_str("  empty: no calibrations, landmarks, registration or verifications\n");
            return out;
        }
        let mut section = |title: &str, lines: Vec<String>| {
            if lines.is_empty() {
                let _ = writeln!(out, "  {title:<15} none");
            } else {
                let _ = writeln!(out, "  {title}");
                for line in lines {
                    let _ = writeln!(out, "    {line}");
                }
            }
        };
        section(
            "calibrations",
            self.calibrations
                .iter()
                .map(CalibrationReport::to_line)
                .collect(),
        );
        section(
            "landmarks",
            self.landmarks.iter().map(LandmarkReport::to_line).collect(),
        );
        section(
            "verifications",
            self.verifications
                .iter()
                .map(VerificationReport::to_line)
                .collect(),
        );
        section(
            "in progress",
            self.active.iter().map(ProgressReport::to_line).collect(),
        );
        section(
            "print scale",
            self.print_scale
                .iter()
                .map(PrintScaleLine::to_line)
                .collect(),
        );
        for (title, registration) in [
            ("registration", &self.registration),
            ("pending", &self.pending_registration),
        ] {
            match registration {
                None => {
                    let _ = writeln!(out, "  {title:<15} none");
                }
                Some(r) => {
                    let _ = writeln!(out, "  {title}");
                    for line in r.to_text().lines() {
                        let _ = writeln!(out, "    {line}");
                    }
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Translation3;
    use surgnav_core::session::{
        FailureCause, Method, PointResidualRecord, StepFailure, TargetRecord,
    };
    use surgnav_core::update::{BodyUpdate, PoseQuality, StageTimings, ToolUpdate, TrackingUpdate};

    use crate::client::{DeviceKind, StageLatency};

    /// No rotation, 10, 20, 30 mm.
    fn shifted() -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::new(10.0, 20.0, 30.0), Default::default())
    }

    fn calibration_step(phase: StepPhase, outcome: Option<Outcome>) -> StepStatus {
        StepStatus {
            step_id: "cal-3".into(),
            kind: StepKind::Calibration {
                tool_id: "pointer_50".into(),
                method: Method::Pivot,
                hole: None,
            },
            phase,
            review: false,
            samples: 0,
            elapsed_s: 0.0,
            duration_s: 0.0,
            rotation_range_deg: 0.0,
            device_id: None,
            outcome,
        }
    }

    fn calibration(method: Method) -> CalibrationRecord {
        CalibrationRecord {
            calibration_id: "cal-1".into(),
            tool_id: "pointer_50".into(),
            method,
            tip_offset_mm: [0.0; 3],
            shaft_direction: None,
            rms_residual_mm: 0.0,
            angular_spread_deg: 0.0,
            samples_used: 0,
            samples_rejected: 0,
            rotation_range_deg: 0.0,
            device_id: String::new(),
            completed_unix_ms: 0,
            pivot_frame: None,
        }
    }

    fn empty_session(session_id: &str) -> SessionSnapshot {
        SessionSnapshot {
            session_id: session_id.into(),
            file: None,
            calibrations: Vec::new(),
            landmarks: Vec::new(),
            registration: None,
            pending_registration: None,
            verifications: Vec::new(),
            active: Vec::new(),
            print_scale: Vec::new(),
            case_id: None,
            restored_not_in_force: false,
            registration_accepted_unix_ms: None,
            stale_landmarks: Vec::new(),
            alarms: Vec::new(),
        }
    }

    #[test]
    fn utc_dates_match_known_instants() {
        for (ms, expected) in [
            (0, "-"),
            (1, "1970-01-01 00:00:00 UTC"),
            (951_782_400_000, "2000-02-29 00:00:00 UTC"),
            (1_797_275_045_000, "2026-12-14 19:04:05 UTC"),
        ] {
            assert_eq!(utc(ms), expected, "{ms}");
        }
    }

    #[test]
    fn progress_shows_phase_time_and_failure_on_one_line() {
        let progress = StepStatus {
            samples: 12,
            elapsed_s: 2.5,
            duration_s: 40.0,
            rotation_range_deg: 9.0,
            ..calibration_step(
                StepPhase::Failed(StepFailure::new(
                    FailureCause::Refused,
                    "too little rotation: 9° of 30°",
                )),
                None,
            )
        };
        let report = ProgressReport::from(&progress);
        let line = report.to_line();
        assert!(!line.contains('\n'));
        assert_eq!(
            line,
            "cal-3 pointer_50 pivot: FAILED  2.5/40.0 s  12 samples  rotation 9°  (too little rotation: 9° of 30°)"
        );
        let json = serde_json::to_value(&report).unwrap();
        assert_eq!(json["phase"], "failed");
        assert_eq!(json["failure"], "too little rotation: 9° of 30°");
    }

    #[test]
    fn a_done_calibration_prints_its_result() {
        let progress = StepStatus {
            step_id: "cal-1".into(),
            ..calibration_step(
                StepPhase::Accepted,
                Some(Outcome::Calibration(CalibrationRecord {
                    tip_offset_mm: [0.0, 0.0, -150.25],
                    rms_residual_mm: 0.31,
                    pivot_frame: Some(PivotFrame::Reference {
                        body: "table_reference".into(),
                        frames: 110,
                        tool_frames: 120,
                    }),
                    ..calibration(Method::Pivot)
                })),
            )
        };
        let text = ProgressReport::from(&progress).to_text();
        assert!(text.contains("DONE"), "{text}");
        assert!(text.contains("[0.00, 0.00, -150.25] mm"), "{text}");
        assert!(text.contains("unknown (pivot alone"), "{text}");
        assert!(text.contains("0.310 mm"), "{text}");
        assert!(
            text.contains("solved in          reference table_reference (110 of 120 frames)"),
            "{text}"
        );
    }

    #[test]
    fn registration_table_flags_outliers_and_shows_measured_targets() {
        let result = RegistrationRecord {
            registration_id: "reg-2".into(),
            reference_from_image: surgnav_core::geometry::rigid_to_row_major(&shifted()),
            fre_mm: 0.8,
            estimated_fle_mm: 0.9,
            reference_body: "head_reference".into(),
            points: vec![
                PointResidualRecord {
                    landmark_id: "nasion".into(),
                    residual_mm: 0.5,
                    leave_one_out_error_mm: Some(0.75),
                    outlier: false,
                },
                PointResidualRecord {
                    landmark_id: "tragus_left".into(),
                    residual_mm: 2.5,
                    leave_one_out_error_mm: None,
                    outlier: true,
                },
            ],
            targets: vec![
                TargetRecord {
                    target_id: "kocher.entry".into(),
                    predicted_tre_mm: 1.1,
                    measured_error_mm: None,
                },
                TargetRecord {
                    target_id: "check_point".into(),
                    predicted_tre_mm: 1.2,
                    measured_error_mm: Some(1.4),
                },
            ],
            accepted: false,
            tre_model: String::new(),
            expected_fre_mm: None,
            proposed_by: None,
            surface: None,
        };
        let report = RegistrationReport::from(&result);
        let text = report.to_text();
        assert!(
            text.contains("pending: `surgnav registration accept reg-2`"),
            "{text}"
        );
        assert!(
            text.contains("FRE (RMS)         0.800 mm over 2 points"),
            "{text}"
        );
        let outlier_line = text.lines().find(|l| l.contains("tragus_left")).unwrap();
        assert!(outlier_line.ends_with("OUTLIER"), "{outlier_line}");
        assert!(
            outlier_line.contains(" - "),
            "NaN leave-one-out shows as -: {outlier_line}"
        );
        let nasion = text.lines().find(|l| l.contains("nasion")).unwrap();
        assert!(
            nasion.contains("0.500 mm") && nasion.contains("0.750 mm"),
            "{nasion}"
        );
        let measured = text.lines().find(|l| l.contains("check_point")).unwrap();
        assert!(
            measured.contains("1.200 mm") && measured.contains("1.400 mm"),
            "{measured}"
        );
        let json = serde_json::to_value(&report).unwrap();
        assert!(json["points"][1]["leave_one_out_error_mm"].is_null());
        assert!(json["targets"][0]["measured_error_mm"].is_null());
        assert_eq!(json["targets"][1]["measured_error_mm"], 1.4);
        // An older server sends no model: Fitzpatrick-West-Maurer, no expected FRE.
        assert!(
            text.contains("TRE predicted by  Fitzpatrick-West-Maurer 1998"),
            "{text}"
        );
        assert!(!text.contains("expected FRE"), "{text}");
        let first_order = RegistrationReport::from(&RegistrationRecord {
            tre_model: "Danilchenko-Fitzpatrick 2011 (first order)".into(),
            expected_fre_mm: Some(0.21),
            proposed_by: None,
            ..result.clone()
        })
        .to_text();
        assert!(
            first_order.contains("TRE predicted by  Danilchenko-Fitzpatrick 2011")
                && first_order.contains("expected FRE      0.210 mm"),
            "{first_order}"
        );
    }

    #[test]
    fn verification_says_pass_or_flagged() {
        let mut v = VerificationRecord {
            landmark_id: "divot_3".into(),
            error_mm: 0.84,
            tolerance_mm: 2.0,
            within_tolerance: true,
            tool_id: "pointer_50".into(),
            device_id: String::new(),
            completed_unix_ms: 0,
        };
        let pass = VerificationReport::from(&v).to_text();
        assert!(pass.starts_with("PASS    divot_3"), "{pass}");
        assert!(pass.contains("0.84 mm (tolerance 2.00 mm)"), "{pass}");
        v.within_tolerance = false;
        v.error_mm = 3.1;
        let flagged = VerificationReport::from(&v).to_text();
        assert!(flagged.starts_with("FLAGGED divot_3"), "{flagged}");
        assert!(flagged.contains("re-calibrate pointer_50"), "{flagged}");
    }

    #[test]
    fn tracking_line_shows_states_tips_and_latency() {
        let event = TrackingEvent {
            device_id: "hl2-a".into(),
            update: TrackingUpdate {
                frame_sequence: 812,
                capture_time_ns: 0,
                bodies: vec![
                    BodyUpdate {
                        body_id: "head_reference".into(),
                        state: TrackingState::Tracked,
                        hmd_from_body: Some(shifted()),
                        quality: PoseQuality::default(),
                    },
                    BodyUpdate {
                        body_id: "pointer_50".into(),
                        state: TrackingState::Extended { age_s: 0.3 },
                        hmd_from_body: Some(shifted()),
                        quality: PoseQuality::default(),
                    },
                ],
                tools: vec![ToolUpdate {
                    tool_id: "pointer_50".into(),
                    body_id: "pointer_50".into(),
                    state: TrackingState::Tracked,
                    hmd_from_tip: Some(shifted()),
                }],
                hmd_from_image: None,
                timings: StageTimings {
                    total_us: 8_100,
                    ..Default::default()
                },
                frames_dropped: 0,
                server_receive_ns: 1_000_000_000,
                server_send_ns: 1_012_300_000,
                camera_world_pose: Default::default(),
            },
        };
        let line = TrackingLine::from(&event);
        assert_eq!(
            line.to_text(),
            "hl2-a #812  head_reference tracked  pointer_50 extended 0.3s  tip pointer_50 [10.00, 20.00, 30.00] mm  server 12.3 ms (pipeline 8.1 ms)\n"
        );
        let json = serde_json::to_string(&line).unwrap();
        assert!(!json.contains('\n'), "JSON lines are single lines");
        let value: serde_json::Value = serde_json::from_str(&json).unwrap();
        assert_eq!(value["tools"][0]["tip_in_hmd_mm"][2], 30.0);
    }

    #[test]
    fn a_session_lists_its_print_scale_corrections() {
        let snapshot = SessionSnapshot {
            print_scale: vec![PrintScaleRecord {
                marker: "calibrator_top".into(),
                body_id: "calibrator".into(),
                scale: 1.012,
                uncertainty: 0.0005,
                samples_used: 0,
                device_id: "hl2-a".into(),
                accepted_unix_ms: 0,
            }],
            ..empty_session("default")
        };
        let text = SessionReport::from(&snapshot).to_text();
        assert!(
            text.contains(
                "calibrator_top: scale 1.01200 (+1.20 % ± 0.05 %), body calibrator, seen by hl2-a"
            ),
            "{text}"
        );
    }

    #[test]
    fn an_empty_session_says_so_and_names_its_file() {
        let snapshot = SessionSnapshot {
            file: Some("/var/lib/surgnav/sessions/default.json".into()),
            ..empty_session("default")
        };
        let text = SessionReport::from(&snapshot).to_text();
        assert!(text.contains("empty"), "{text}");
        assert!(
            text.contains("/var/lib/surgnav/sessions/default.json"),
            "{text}"
        );
    }

    #[test]
    fn a_session_lists_what_it_holds() {
        let snapshot = SessionSnapshot {
            calibrations: vec![calibration(Method::Calibrator)],
            landmarks: vec![LandmarkRecord {
                landmark_id: "nasion".into(),
                tool_id: String::new(),
                tip_in_reference_mm: [0.0; 3],
                spread_mm: 0.0,
                samples: 0,
                device_id: String::new(),
                fle: None,
                tip_calibration_id: None,
                selection: None,
            }],
            ..empty_session("or-2")
        };
        let text = SessionReport::from(&snapshot).to_text();
        assert!(text.contains("pointer_50     calibrator"), "{text}");
        assert!(text.contains("nasion"), "{text}");
        assert!(text.contains("registration    none"), "{text}");
    }

    #[test]
    fn devices_table_shows_counters_and_server_latency() {
        let devices = [DeviceInfo {
            device_id: "hl2-a".into(),
            kind: DeviceKind::HoloLens2,
            session_id: "default".into(),
            connected: true,
            frames_received: 300,
            frames_processed: 298,
            frames_dropped: 0,
            frames_refused: 0,
            round_trip_ms: 4.25,
            latencies: vec![StageLatency {
                stage: "server".into(),
                p50_us: 9_000,
                p95_us: 14_000,
                p99_us: 20_500,
                max_us: 0,
                samples: 0,
            }],
        }];
        let text = DevicesReport::from(&devices[..]).to_text();
        let row = text.lines().nth(1).unwrap();
        assert!(row.starts_with("hl2-a"), "{row}");
        assert!(
            row.contains("hololens2") && row.contains("connected"),
            "{row}"
        );
        assert!(row.contains("9.0/14.0/20.5 ms"), "{row}");
    }
}

// ---------------------------------------------------------------- proposals

/// Proposals from planning peers, oldest first.
#[derive(Debug, Serialize)]
pub struct ProposalsReport {
    pub proposals: Vec<ProposalLine>,
}

#[derive(Debug, Serialize)]
pub struct ProposalLine {
    pub proposal_id: String,
    pub decision: String,
    pub kind: String,
    pub source: String,
    pub device_name: String,
    pub received_unix_ms: u64,
    pub points: Vec<(String, [f64; 3])>,
    pub reference_from_image: Option<Vec<f64>>,
    /// An accepted registration proposal: the pending registration it became.
    pub registration_id: Option<String>,
}

impl From<&[crate::client::ProposalInfo]> for ProposalsReport {
    fn from(proposals: &[crate::client::ProposalInfo]) -> Self {
        Self {
            proposals: proposals
                .iter()
                .map(|p| ProposalLine {
                    proposal_id: p.proposal_id.clone(),
                    decision: p.decision.clone(),
                    kind: p.kind.clone(),
                    source: p.source.clone(),
                    device_name: p.device_name.clone(),
                    received_unix_ms: p.received_unix_ms,
                    points: p.points.clone(),
                    reference_from_image: p.reference_from_image.clone(),
                    registration_id: p.registration_id.clone(),
                })
                .collect(),
        }
    }
}

impl ProposalsReport {
    pub fn to_text(&self) -> String {
        if self.proposals.is_empty() {
            return "no proposals\n".to_owned();
        }
        let mut out = String::new();
        for p in &self.proposals {
            let _ = writeln!(
                out,
                "{}  {:<8}  {} {:?} from {}, {}",
                p.proposal_id,
                p.decision,
                p.kind,
                p.device_name,
                p.source,
                utc(p.received_unix_ms)
            );
            for (name, [x, y, z]) in &p.points {
                let _ = writeln!(out, "    {name:<24} {x:9.2} {y:9.2} {z:9.2} mm");
            }
            if let Some(m) = &p.reference_from_image {
                for row in m.chunks(4) {
                    let cells: Vec<String> = row.iter().map(|v| format!("{v:10.4}")).collect();
                    let _ = writeln!(out, "    {}", cells.join(" "));
                }
            }
            if let Some(id) = &p.registration_id {
                let _ = writeln!(
                    out,
                    "    now the pending registration {id}: check its residuals (`surgnav session show`), then `surgnav registration accept {id}` or `reject {id}`"
                );
            }
        }
        out
    }
}

// ---------------------------------------------------------------- audit

/// A session's audit trail, oldest first.
#[derive(Debug, Serialize)]
pub struct AuditReport {
    pub entries: Vec<AuditLine>,
}

#[derive(Debug, Serialize)]
pub struct AuditLine {
    pub seq: u64,
    pub unix_ms: u64,
    /// `operator`, `device` (with `device_id`) or `server`.
    pub actor: String,
    pub device_id: Option<String>,
    pub action: String,
    pub before_sha256: String,
    pub after_sha256: String,
}

impl From<&[crate::client::AuditEntry]> for AuditReport {
    fn from(entries: &[crate::client::AuditEntry]) -> Self {
        Self {
            entries: entries
                .iter()
                .map(|e| AuditLine {
                    seq: e.seq,
                    unix_ms: e.unix_ms,
                    actor: e.actor.clone(),
                    device_id: e.device_id.clone(),
                    action: e.action.clone(),
                    before_sha256: e.before_sha256.clone(),
                    after_sha256: e.after_sha256.clone(),
                })
                .collect(),
        }
    }
}

impl AuditReport {
    pub fn to_text(&self) -> String {
        if self.entries.is_empty() {
            return "no changes recorded\n".to_owned();
        }
        let mut out = String::new();
        for e in &self.entries {
            let actor = match &e.device_id {
                Some(d) => format!("{} {d}", e.actor),
                None => e.actor.clone(),
            };
            let _ = writeln!(
                out,
                "{:>4}  {}  {:<16}  {}  ({} → {})",
                e.seq,
                utc(e.unix_ms),
                actor,
                e.action,
                short(&e.before_sha256),
                short(&e.after_sha256)
            );
        }
        out
    }
}

fn short(sha256: &str) -> &str {
    sha256.get(..8).unwrap_or(sha256)
}

#[cfg(test)]
mod audit_tests {
    use super::*;

    #[test]
    fn the_trail_prints_one_line_per_change_with_its_actor() {
        let entries = [crate::client::AuditEntry {
            seq: 1,
            unix_ms: 1_797_000_000_000,
            actor: "device".to_owned(),
            device_id: Some("hl2-a".to_owned()),
            action: "start pivot calibration of pointer (cal-1)".to_owned(),
            before_sha256: "0123456789abcdef".to_owned(),
            after_sha256: "0123456789abcdef".to_owned(),
        }];
        let text = AuditReport::from(&entries[..]).to_text();
        assert!(text.contains("device hl2-a"), "{text}");
        assert!(
            text.contains("start pivot calibration of pointer (cal-1)"),
            "{text}"
        );
        assert!(text.contains("(01234567 → 01234567)"), "{text}");
        assert_eq!(
            AuditReport::from(&[][..]).to_text(),
            "no changes recorded\n"
        );
    }
}
