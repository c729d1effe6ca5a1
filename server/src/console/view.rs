//! What the console shows: the session, the headsets, the bodies they track and the alarms,
//! made from the hub's domain values into one serialisable overview. Pure: the console's shell
//! gathers the inputs (snapshots, headset counters, the newest update of each headset) and
//! sends the overview to every open page; the alarms are decided here, in one place, and
//! tested without a socket.

use std::collections::BTreeMap;

use serde::Serialize;
use surgnav_core::session::{
    ActiveRegistration, CalibrationRecord, LandmarkRecord, Outcome, RegistrationRecord, StepKind,
    StepPhase, StepStatus, VerificationRecord,
};
use surgnav_core::stream::stats::Stage;
use surgnav_core::update::{TrackingState, TrackingUpdate};

use crate::recording::{RecorderStatus, StopReason};
use crate::session::device_hub::DeviceSnapshot;
use crate::session::device_step::DeviceStepStatus;
use crate::session::hub::Snapshot;
use crate::stream::HeadsetStatus;

/// How bad an alarm is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Severity {
    /// Navigation must not be trusted (or is not in force) until it is dealt with.
    Critical,
    /// Something the operator should look at.
    Warning,
}

/// One alarm, in words.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Alarm {
    pub severity: Severity,
    /// A stable key (`unsaved`, `verification_failed:<tool>`…) the tests and the page use.
    pub key: String,
    pub text: String,
}

/// What one headset reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HeadsetView {
    pub device_id: String,
    pub kind: String,
    pub session_id: String,
    pub connected: bool,
    /// Updates per second over the last updates received by the console.
    pub frame_rate_hz: Option<f64>,
    /// Server time per frame (queue, pipeline, reply), ms.
    pub latency_p50_ms: Option<f64>,
    pub latency_p99_ms: Option<f64>,
    pub frames_received: u64,
    pub frames_processed: u64,
    pub frames_dropped: u64,
    pub frames_refused: u64,
    pub round_trip_ms: Option<f64>,
    /// From the newest update's capture time (headset clock) to its arrival (server clock):
    /// the clock offset plus the uplink, ms.
    pub capture_to_server_ms: Option<f64>,
    /// Accepted intrinsics, per camera: `fx fy cx cy` (px) and the calibration's RMS.
    pub intrinsics: Vec<IntrinsicsView>,
    pub time_offset_ms: Option<f64>,
    pub compensation_misses: u64,
    /// Its device steps since the server started: kind and phase.
    pub device_steps: Vec<DeviceStepView>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct IntrinsicsView {
    pub camera_id: u32,
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
    pub reprojection_rms_px: f64,
    pub views_used: u32,
}

/// One device step (camera calibration, time offset, print scale) with its progress, from the
/// step's own status: the one the gRPC service reports and the CLI prints.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DeviceStepView {
    /// In words: `camera calibration`, `time offset`, `print scale`.
    pub kind: &'static str,
    /// As the console's actions name it: `camera_calibration`, `time_offset`, `print_scale`.
    pub kind_id: &'static str,
    pub step_id: String,
    pub phase: &'static str,
    pub failure: Option<String>,
    /// What it counts (`views`, `samples`, `frames`), how many it has and how many it needs.
    pub counts: &'static str,
    pub collected: u64,
    pub required: u64,
    pub elapsed_s: Option<f64>,
    pub duration_s: Option<f64>,
    /// A camera calibration's board coverage.
    pub coverage: Option<CoverageView>,
    /// The estimate in words, once computed.
    pub result: Option<String>,
}

/// Where in the image a camera calibration's board has been, and which tilts it still needs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CoverageView {
    pub grid_cols: u32,
    pub grid_rows: u32,
    /// Row-major `grid_rows x grid_cols`: whether the board has covered the cell.
    pub covered_cells: Vec<bool>,
    /// Fraction of the image covered, against the fraction required.
    pub coverage: f64,
    pub required_coverage: f64,
    /// By name: `left`, `right`, `up`, `down`, `frontal`.
    pub missing_tilts: Vec<String>,
    pub views_refused: u32,
    /// The newest refusals: `frame N: reason`.
    pub recent_refusals: Vec<String>,
}

/// The recorder's state (MCAP), as `surgnav record status` reports it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RecordingView {
    pub recording: bool,
    /// The current or last recording's file.
    pub path: Option<String>,
    pub frames: u64,
    pub updates: u64,
    pub records_dropped: u64,
    pub frames_dropped: u64,
    pub bytes_written: u64,
    /// Why the last recording stopped; `None` while one runs or before the first.
    pub stopped: Option<String>,
    /// It stopped by itself (disk budget, free-space floor, a failed write).
    pub stopped_by_alarm: bool,
}

/// One body as one headset tracks it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BodyView {
    pub device_id: String,
    pub body_id: String,
    /// `tracked`, `extended` or `lost`.
    pub state: &'static str,
    /// Since it was last seen, s (0 when tracked; `None`: never seen).
    pub age_s: Option<f64>,
    /// Since the update was received, s.
    pub update_age_s: f64,
    pub reprojection_rms_px: f64,
    pub position_sigma_mm: f64,
    pub markers_used: u32,
}

/// A step in progress (or its result waiting for a decision).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StepView {
    pub step_id: String,
    /// `calibration`, `landmark` or `verification`.
    pub kind: &'static str,
    pub tool_id: String,
    pub method: Option<&'static str>,
    pub landmark_id: Option<String>,
    pub phase: &'static str,
    pub failure: Option<String>,
    pub review: bool,
    pub samples: u32,
    pub elapsed_s: f64,
    pub duration_s: f64,
    pub rotation_range_deg: f64,
    pub device_id: Option<String>,
    pub calibration: Option<CalibrationRecord>,
    pub landmark: Option<LandmarkRecord>,
    pub verification: Option<VerificationRecord>,
}

/// The session shown.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SessionView {
    pub session_id: String,
    pub case_id: Option<String>,
    /// Restored from its file and not in force until the operator resumes its case.
    pub restored_not_in_force: bool,
    /// What the session keeps is not what its file holds.
    pub unsaved: bool,
    pub file: Option<String>,
    pub calibrations: Vec<CalibrationRecord>,
    pub landmarks: Vec<LandmarkRecord>,
    pub stale_landmarks: Vec<String>,
    pub registration: Option<ActiveRegistration>,
    pub registration_accepted_unix_ms: Option<u64>,
    pub pending_registration: Option<RegistrationRecord>,
    pub verifications: Vec<VerificationRecord>,
    pub active: Vec<StepView>,
    /// The application's landmarks and tools, for the workflow lists.
    pub landmark_ids: Vec<String>,
    pub tool_ids: Vec<String>,
}

/// Everything one page shows.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Overview {
    pub application: String,
    pub server_unix_ms: u64,
    /// Sessions with their headsets.
    pub sessions: Vec<(String, Vec<String>)>,
    pub session: SessionView,
    pub headsets: Vec<HeadsetView>,
    pub bodies: Vec<BodyView>,
    /// `None`: this server has no recorder.
    pub recording: Option<RecordingView>,
    /// Most severe first.
    pub alarms: Vec<Alarm>,
}

/// The newest update of one headset, as the console received it.
#[derive(Debug, Clone)]
pub struct LatestUpdate {
    pub update: TrackingUpdate,
    /// Server clock, ns.
    pub received_ns: i64,
    /// Updates per second over the recent ones.
    pub rate_hz: Option<f64>,
}

/// What the overview is made from.
pub struct Inputs<'a> {
    pub application: &'a str,
    pub now_ns: i64,
    pub sessions: Vec<(String, Vec<String>)>,
    pub snapshot: &'a Snapshot,
    pub unsaved: bool,
    pub headsets: &'a [HeadsetStatus],
    pub devices: &'a BTreeMap<String, (DeviceSnapshot, u64)>,
    pub latest: &'a BTreeMap<String, LatestUpdate>,
    pub landmark_ids: Vec<String>,
    pub tool_ids: Vec<String>,
    pub recording: Option<&'a RecorderStatus>,
}

const NS_PER_S: f64 = 1e9;

pub fn overview(inputs: &Inputs<'_>) -> Overview {
    let snapshot = inputs.snapshot;
    let record = &snapshot.record;
    let session = SessionView {
        session_id: record.session_id.clone(),
        case_id: record.case.as_ref().map(|c| c.case_id.clone()),
        restored_not_in_force: snapshot.held,
        unsaved: inputs.unsaved,
        file: snapshot.file.as_ref().map(|f| f.display().to_string()),
        calibrations: record.calibrations.values().cloned().collect(),
        landmarks: record.landmarks.clone(),
        stale_landmarks: snapshot.stale_landmarks.clone(),
        registration: record.registration.clone(),
        registration_accepted_unix_ms: record.registration.as_ref().map(|r| r.accepted_unix_ms),
        pending_registration: snapshot.pending.clone(),
        verifications: record.verifications.clone(),
        active: snapshot.active.iter().map(step_view).collect(),
        landmark_ids: inputs.landmark_ids.clone(),
        tool_ids: inputs.tool_ids.clone(),
    };
    let headsets: Vec<HeadsetView> = inputs
        .headsets
        .iter()
        .map(|h| headset_view(h, inputs))
        .collect();
    let bodies = inputs
        .latest
        .iter()
        .flat_map(|(device_id, latest)| {
            let update_age_s = (inputs.now_ns - latest.received_ns).max(0) as f64 / NS_PER_S;
            latest.update.bodies.iter().map(move |b| {
                let (state, age_s) = match b.state {
                    TrackingState::Tracked => ("tracked", Some(0.0)),
                    TrackingState::Extended { age_s } => ("extended", Some(age_s)),
                    TrackingState::Lost { age_s } => ("lost", age_s.is_finite().then_some(age_s)),
                };
                BodyView {
                    device_id: device_id.clone(),
                    body_id: b.body_id.clone(),
                    state,
                    age_s,
                    update_age_s,
                    reprojection_rms_px: b.quality.reprojection_rms_px,
                    position_sigma_mm: b.quality.position_sigma_mm,
                    markers_used: b.quality.markers_used,
                }
            })
        })
        .collect();
    let recording = inputs.recording.map(recording_view);
    let alarms = alarms(&session, &headsets, recording.as_ref());
    Overview {
        application: inputs.application.to_owned(),
        server_unix_ms: u64::try_from(inputs.now_ns / 1_000_000).unwrap_or(0),
        sessions: inputs.sessions.clone(),
        session,
        headsets,
        bodies,
        recording,
        alarms,
    }
}

pub fn recording_view(s: &RecorderStatus) -> RecordingView {
    RecordingView {
        recording: s.recording,
        path: s.path.as_ref().map(|p| p.display().to_string()),
        frames: s.frames,
        updates: s.updates,
        records_dropped: s.records_dropped,
        frames_dropped: s.frames_dropped,
        bytes_written: s.bytes_written,
        stopped: s.stopped.as_ref().map(ToString::to_string),
        stopped_by_alarm: s.stopped.as_ref().is_some_and(StopReason::is_alarm),
    }
}

fn headset_view(h: &HeadsetStatus, inputs: &Inputs<'_>) -> HeadsetView {
    let server = h.stats.percentiles(Stage::Server);
    let latest = inputs.latest.get(&h.device_id);
    let device = inputs.devices.get(&h.device_id);
    let record = device.map(|(d, _)| &d.record);
    HeadsetView {
        device_id: h.device_id.clone(),
        kind: format!("{:?}", h.kind),
        session_id: h.session_id.clone(),
        connected: h.connected,
        frame_rate_hz: latest.and_then(|l| l.rate_hz),
        latency_p50_ms: server.as_ref().map(|p| p.p50_us as f64 / 1e3),
        latency_p99_ms: server.as_ref().map(|p| p.p99_us as f64 / 1e3),
        frames_received: h.stats.frames_received,
        frames_processed: h.stats.frames_processed,
        frames_dropped: h.stats.frames_dropped,
        frames_refused: h.stats.frames_refused,
        round_trip_ms: h.round_trip.map(|r| r.as_secs_f64() * 1e3),
        capture_to_server_ms: latest
            .map(|l| (l.update.server_receive_ns - l.update.capture_time_ns) as f64 / 1e6),
        intrinsics: record
            .map(|r| {
                r.cameras
                    .values()
                    .map(|c| IntrinsicsView {
                        camera_id: c.camera_id,
                        fx_px: c.intrinsics.focal_px()[0],
                        fy_px: c.intrinsics.focal_px()[1],
                        cx_px: c.intrinsics.principal_point_px()[0],
                        cy_px: c.intrinsics.principal_point_px()[1],
                        reprojection_rms_px: c.reprojection_rms_px,
                        views_used: c.views_used,
                    })
                    .collect()
            })
            .unwrap_or_default(),
        time_offset_ms: record.and_then(|r| r.time_offset.as_ref().map(|t| t.offset_ms)),
        compensation_misses: device.map_or(0, |(_, misses)| *misses),
        device_steps: device
            .map(|(d, _)| d.steps.iter().map(device_step_view).collect())
            .unwrap_or_default(),
    }
}

fn failure(phase: &StepPhase) -> Option<String> {
    match phase {
        StepPhase::Failed(f) => Some(f.detail.clone()),
        _ => None,
    }
}

pub fn device_step_view(status: &DeviceStepStatus) -> DeviceStepView {
    let phase = status.phase();
    let base = |kind, kind_id, step_id: &str| DeviceStepView {
        kind,
        kind_id,
        step_id: step_id.to_owned(),
        phase: phase.name(),
        failure: failure(phase),
        counts: "",
        collected: 0,
        required: 0,
        elapsed_s: None,
        duration_s: None,
        coverage: None,
        result: None,
    };
    match status {
        DeviceStepStatus::CameraCalibration(s) => DeviceStepView {
            counts: "views",
            collected: u64::from(s.views_accepted),
            required: u64::from(s.views_required),
            elapsed_s: Some(s.elapsed_s),
            duration_s: Some(s.duration_s),
            coverage: Some(CoverageView {
                grid_cols: s.grid_cols,
                grid_rows: s.grid_rows,
                covered_cells: s.covered_cells.clone(),
                coverage: s.coverage,
                required_coverage: s.required_coverage,
                missing_tilts: s.missing_tilts.clone(),
                views_refused: s.views_refused,
                recent_refusals: s
                    .recent_refusals
                    .iter()
                    .map(|r| format!("frame {}: {}", r.frame_sequence, r.reason))
                    .collect(),
            }),
            result: s.result.as_ref().map(|r| {
                let [fx, fy] = r.intrinsics.focal_px();
                let [cx, cy] = r.intrinsics.principal_point_px();
                format!(
                    "camera {}: fx {fx:.1} fy {fy:.1} cx {cx:.1} cy {cy:.1} px, RMS {:.3} px over {} views",
                    r.camera_id, r.reprojection_rms_px, r.views_used
                )
            }),
            ..base("camera calibration", "camera_calibration", &s.calibration_id)
        },
        DeviceStepStatus::TimeOffset(s) => DeviceStepView {
            counts: "samples",
            collected: u64::from(s.samples),
            required: u64::from(s.samples_required),
            elapsed_s: Some(s.elapsed_s),
            duration_s: Some(s.duration_s),
            result: s.result.as_ref().map(|r| {
                format!(
                    "offset {:.1} ± {:.1} ms on {}: residual {:.3} mm (uncompensated {:.3} mm)",
                    r.offset_ms,
                    r.uncertainty_ms,
                    r.body_id,
                    r.residual_rms_mm,
                    r.uncompensated_residual_rms_mm
                )
            }),
            ..base("time offset", "time_offset", &s.estimate_id)
        },
        DeviceStepStatus::PrintScale(s) => DeviceStepView {
            counts: "frames",
            collected: u64::from(s.frames),
            required: u64::from(s.frames_required),
            result: s.result.as_ref().map(|r| {
                format!(
                    "scale {:.4} ± {:.4} on {} ({}){}",
                    r.scale,
                    r.uncertainty,
                    r.body_id,
                    r.markers.join(", "),
                    if r.warning { ": WARNING, reprint the markers or accept the correction" } else { "" }
                )
            }),
            ..base("print scale", "print_scale", &s.estimate_id)
        },
    }
}

pub fn step_view(s: &StepStatus) -> StepView {
    let (kind, method, landmark_id) = match &s.kind {
        StepKind::Calibration { method, .. } => ("calibration", Some(method.name()), None),
        StepKind::Landmark { landmark_id, .. } => ("landmark", None, Some(landmark_id.clone())),
        StepKind::Verification { landmark_id, .. } => {
            ("verification", None, Some(landmark_id.clone()))
        }
        StepKind::Trace { .. } => ("surface trace", None, None),
    };
    let (mut calibration, mut landmark, mut verification) = (None, None, None);
    match &s.outcome {
        Some(Outcome::Calibration(c)) => calibration = Some(c.clone()),
        Some(Outcome::Landmark(l)) => landmark = Some(l.clone()),
        Some(Outcome::Verification(v)) => verification = Some(v.clone()),
        // A finished trace: its points count as the step's samples.
        Some(Outcome::Trace(_)) | None => {}
    }
    StepView {
        step_id: s.step_id.clone(),
        kind,
        tool_id: s.kind.tool_id().to_owned(),
        method,
        landmark_id,
        phase: s.phase.name(),
        failure: failure(&s.phase),
        review: s.review,
        samples: s.samples,
        elapsed_s: s.elapsed_s,
        duration_s: s.duration_s,
        rotation_range_deg: s.rotation_range_deg,
        device_id: s.device_id.clone(),
        calibration,
        landmark,
        verification,
    }
}

/// Every alarm of the session and its headsets, most severe first.
pub fn alarms(
    session: &SessionView,
    headsets: &[HeadsetView],
    recording: Option<&RecordingView>,
) -> Vec<Alarm> {
    let mut alarms = Vec::new();
    let mut alarm = |severity, key: String, text: String| {
        alarms.push(Alarm {
            severity,
            key,
            text,
        })
    };
    if session.restored_not_in_force {
        alarm(
            Severity::Critical,
            "restored_not_in_force".to_owned(),
            format!(
                "Session {} was restored from its file and is NOT in force: resume case {} or start a new case",
                session.session_id,
                session.case_id.as_deref().unwrap_or("(none)")
            ),
        );
    }
    if session.unsaved {
        alarm(
            Severity::Critical,
            "unsaved".to_owned(),
            format!(
                "Session {} has changes that are not in its file: save it (a restart would lose them)",
                session.session_id
            ),
        );
    }
    // The newest verification of each tool decides whether its tip is trusted.
    let mut newest: BTreeMap<&str, &VerificationRecord> = BTreeMap::new();
    for v in &session.verifications {
        newest.insert(&v.tool_id, v);
    }
    for v in newest.values().filter(|v| !v.within_tolerance) {
        alarm(
            Severity::Critical,
            format!("verification_failed:{}", v.tool_id),
            format!(
                "Tool {} FAILED verification at {}: {:.2} mm off (tolerance {:.2} mm); do not trust its tip until it is calibrated and verified again",
                v.tool_id, v.landmark_id, v.error_mm, v.tolerance_mm
            ),
        );
    }
    if !session.stale_landmarks.is_empty() {
        alarm(
            Severity::Warning,
            "stale_landmarks".to_owned(),
            format!(
                "Landmarks captured with a tip calibration since replaced: {}; capture them again",
                session.stale_landmarks.join(", ")
            ),
        );
    }
    if session.registration.is_none() && !session.restored_not_in_force {
        alarm(
            Severity::Warning,
            "no_registration".to_owned(),
            "No registration in force: the model is not shown on the patient".to_owned(),
        );
    }
    for h in headsets {
        if h.compensation_misses > 0 {
            alarm(
                Severity::Warning,
                format!("compensation_misses:{}", h.device_id),
                format!(
                    "Headset {}: {} frames without the head pose its time offset needs (poses not compensated)",
                    h.device_id, h.compensation_misses
                ),
            );
        }
        if !h.connected {
            alarm(
                Severity::Warning,
                format!("disconnected:{}", h.device_id),
                format!("Headset {} is not connected", h.device_id),
            );
        }
    }
    if let Some(r) = recording.filter(|r| r.stopped_by_alarm) {
        alarm(
            Severity::Critical,
            "recording_stopped".to_owned(),
            format!(
                "The recording {} stopped by itself ({}): nothing is being recorded",
                r.path.as_deref().unwrap_or("(none)"),
                r.stopped.as_deref().unwrap_or("no reason given")
            ),
        );
    }
    alarms.sort_by_key(|a| a.severity);
    alarms
}

#[cfg(test)]
mod tests {
    use super::*;

    fn session() -> SessionView {
        SessionView {
            session_id: "default".to_owned(),
            case_id: Some("case-7".to_owned()),
            restored_not_in_force: false,
            unsaved: false,
            file: None,
            calibrations: Vec::new(),
            landmarks: Vec::new(),
            stale_landmarks: Vec::new(),
            registration: None,
            registration_accepted_unix_ms: None,
            pending_registration: None,
            verifications: Vec::new(),
            active: Vec::new(),
            landmark_ids: Vec::new(),
            tool_ids: Vec::new(),
        }
    }

    fn verification(tool_id: &str, error_mm: f64) -> VerificationRecord {
        VerificationRecord {
            landmark_id: "nasion".to_owned(),
            tool_id: tool_id.to_owned(),
            error_mm,
            tolerance_mm: 2.0,
            within_tolerance: error_mm <= 2.0,
            device_id: "hl2-a".to_owned(),
            completed_unix_ms: 1,
        }
    }

    fn keys(alarms: &[Alarm]) -> Vec<&str> {
        alarms.iter().map(|a| a.key.as_str()).collect()
    }

    #[test]
    fn a_restored_or_unsaved_session_is_a_critical_alarm_before_any_warning() {
        let mut s = session();
        s.restored_not_in_force = true;
        s.unsaved = true;
        s.stale_landmarks = vec!["nasion".to_owned()];
        let alarms = alarms(&s, &[], None);
        assert_eq!(
            keys(&alarms),
            ["restored_not_in_force", "unsaved", "stale_landmarks"]
        );
        assert!(alarms[0].text.contains("case-7"), "{}", alarms[0].text);
        assert_eq!(alarms[1].severity, Severity::Critical);
        assert_eq!(alarms[2].severity, Severity::Warning);
    }

    #[test]
    fn only_a_tools_newest_verification_decides_its_alarm() {
        let mut s = session();
        s.verifications = vec![
            verification("pointer", 5.0),
            verification("pointer", 0.5),
            verification("catheter", 0.4),
            verification("catheter", 3.1),
        ];
        let alarms = alarms(&s, &[], None);
        assert_eq!(
            keys(&alarms),
            ["verification_failed:catheter", "no_registration"]
        );
        assert!(alarms[0].text.contains("3.10 mm"), "{}", alarms[0].text);
    }

    fn recording(stopped: Option<StopReason>) -> RecorderStatus {
        RecorderStatus {
            recording: stopped.is_none(),
            path: Some("rec/surgnav-1.mcap".into()),
            frames: 30,
            updates: 30,
            records_dropped: 0,
            frames_dropped: 0,
            bytes_written: 4096,
            stopped,
        }
    }

    #[test]
    fn a_recording_that_stopped_by_itself_is_a_critical_alarm_and_an_operators_stop_is_not() {
        let budget = recording_view(&recording(Some(StopReason::DiskBudget {
            budget_bytes: 1000,
        })));
        let raised = alarms(&session(), &[], Some(&budget));
        assert_eq!(keys(&raised), ["recording_stopped", "no_registration"]);
        assert_eq!(raised[0].severity, Severity::Critical);
        assert!(
            raised[0].text.contains("rec/surgnav-1.mcap") && raised[0].text.contains("1000 B"),
            "{}",
            raised[0].text
        );
        for quiet in [recording(None), recording(Some(StopReason::Operator))] {
            let view = recording_view(&quiet);
            assert_eq!(
                keys(&alarms(&session(), &[], Some(&view))),
                ["no_registration"]
            );
        }
    }

    #[test]
    fn a_camera_calibrations_view_carries_its_coverage_grid_and_missing_tilts() {
        let status = surgnav_core::session::CameraCalibrationStatus {
            calibration_id: "cam-1".to_owned(),
            device_id: "hl2-a".to_owned(),
            camera_id: 0,
            phase: StepPhase::Collecting,
            frames_seen: 40,
            views_accepted: 3,
            views_required: 12,
            views_refused: 2,
            recent_refusals: vec![surgnav_core::session::RefusedView {
                frame_sequence: 17,
                reason: "too like view 2".to_owned(),
            }],
            covered_cells: vec![true, false, false, true, false, false],
            grid_cols: 3,
            grid_rows: 2,
            coverage: 2.0 / 6.0,
            required_coverage: 0.6,
            missing_tilts: vec!["left".to_owned(), "up".to_owned()],
            elapsed_s: 4.5,
            duration_s: 60.0,
            result: None,
        };
        let view = device_step_view(&DeviceStepStatus::CameraCalibration(Box::new(status)));
        assert_eq!(
            (
                view.kind_id,
                view.phase,
                view.counts,
                view.collected,
                view.required
            ),
            ("camera_calibration", "collecting", "views", 3, 12)
        );
        let coverage = view.coverage.unwrap();
        assert_eq!((coverage.grid_cols, coverage.grid_rows), (3, 2));
        assert_eq!(
            coverage.covered_cells,
            [true, false, false, true, false, false]
        );
        assert_eq!(coverage.missing_tilts, ["left", "up"]);
        assert_eq!(coverage.recent_refusals, ["frame 17: too like view 2"]);
        assert_eq!(view.result, None);
    }
}
