//! Views of a headset's device record and device steps (camera calibration, time offset,
//! print scale): domain values → JSON-serialisable reports and text. Pure, unit-tested.

use std::fmt::Write as _;

use serde::Serialize;
use surgnav_core::camera::{Distortion, Intrinsics};
use surgnav_core::session::{
    CameraCalibrationStatus, CameraIntrinsicsRecord, PrintScaleStatus, TimeOffsetRecord,
    TimeOffsetStatus,
};

use crate::client::DeviceSnapshot;
use crate::report::failure;

/// An announced focal length off by more than this is worth a warning, percent (the same
/// 0.5 % above which a print-scale error is warned about).
const FOCAL_WARN_PCT: f64 = 0.5;

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct IntrinsicsView {
    pub width_px: u32,
    pub height_px: u32,
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
    pub distortion: Vec<f64>,
}

impl From<&Intrinsics> for IntrinsicsView {
    fn from(k: &Intrinsics) -> Self {
        let [fx_px, fy_px] = k.focal_px();
        let [cx_px, cy_px] = k.principal_point_px();
        Self {
            width_px: k.width_px(),
            height_px: k.height_px(),
            fx_px,
            fy_px,
            cx_px,
            cy_px,
            // OpenCV's order (k1 k2 p1 p2 k3 …), as the wire sends them.
            distortion: match k.distortion() {
                Distortion::None => Vec::new(),
                Distortion::RadialTangential(rt) => rt.to_opencv(),
            },
        }
    }
}

impl IntrinsicsView {
    fn to_text(&self) -> String {
        let mut out = format!(
            "{}x{} px, f ({:.2}, {:.2}) px, c ({:.2}, {:.2}) px",
            self.width_px, self.height_px, self.fx_px, self.fy_px, self.cx_px, self.cy_px
        );
        if !self.distortion.is_empty() {
            let d: Vec<String> = self.distortion.iter().map(|v| format!("{v:.4}")).collect();
            let _ = write!(out, ", distortion [{}]", d.join(", "));
        }
        out
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct IntrinsicsEstimateReport {
    pub camera_id: u32,
    pub intrinsics: Option<IntrinsicsView>,
    pub announced: Option<IntrinsicsView>,
    pub method: String,
    pub board: String,
    pub reprojection_rms_px: f64,
    pub views_used: u32,
    pub intrinsics_std_px: Vec<f64>,
    pub announced_focal_error_pct: Vec<f64>,
    pub announced_principal_point_error_px: Vec<f64>,
    pub estimated_unix_ms: u64,
    pub accepted_unix_ms: Option<u64>,
}

impl From<&CameraIntrinsicsRecord> for IntrinsicsEstimateReport {
    fn from(e: &CameraIntrinsicsRecord) -> Self {
        Self {
            camera_id: e.camera_id,
            intrinsics: Some(IntrinsicsView::from(&e.intrinsics)),
            announced: Some(IntrinsicsView::from(&e.announced)),
            method: e.method.name().to_owned(),
            board: e.board.clone(),
            reprojection_rms_px: e.reprojection_rms_px,
            views_used: e.views_used,
            intrinsics_std_px: e.intrinsics_std_px.to_vec(),
            announced_focal_error_pct: e.announced_focal_error_pct.to_vec(),
            announced_principal_point_error_px: e.announced_principal_point_error_px.to_vec(),
            estimated_unix_ms: e.estimated_unix_ms,
            accepted_unix_ms: (e.accepted_unix_ms != 0).then_some(e.accepted_unix_ms),
        }
    }
}

fn pair(v: &[f64], digits: usize) -> String {
    match v {
        [a, b] => format!("({a:+.digits$}, {b:+.digits$})"),
        _ => "-".to_owned(),
    }
}

impl IntrinsicsEstimateReport {
    pub fn to_text(&self) -> String {
        let mut out = String::new();
        let _ = writeln!(
            out,
            "camera {}: {} from {} views, reprojection {:.3} px RMS ({})",
            self.camera_id, self.method, self.views_used, self.reprojection_rms_px, self.board
        );
        if let Some(k) = &self.intrinsics {
            let _ = writeln!(out, "  estimated: {}", k.to_text());
        }
        if let Some(k) = &self.announced {
            let _ = writeln!(out, "  announced: {}", k.to_text());
        }
        let _ = writeln!(
            out,
            "  announced off by: focal {} %, principal point {} px",
            pair(&self.announced_focal_error_pct, 2),
            pair(&self.announced_principal_point_error_px, 1)
        );
        if self
            .announced_focal_error_pct
            .iter()
            .any(|e| e.abs() > FOCAL_WARN_PCT)
        {
            let _ = writeln!(
                out,
                "  warning: the headset's own focal length is off by more than {FOCAL_WARN_PCT} %"
            );
        }
        out
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RefusalView {
    pub frame_sequence: u64,
    pub reason: String,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CameraCalibrationReport {
    pub calibration_id: String,
    pub device_id: String,
    pub camera_id: u32,
    pub phase: &'static str,
    pub failure: Option<String>,
    pub frames_seen: u64,
    pub views_accepted: u32,
    pub views_required: u32,
    pub views_refused: u32,
    pub recent_refusals: Vec<RefusalView>,
    /// Rows of the coverage grid, top first: `#` covered, `.` not yet.
    pub coverage_grid: Vec<String>,
    pub coverage: f64,
    pub required_coverage: f64,
    pub missing_tilts: Vec<String>,
    pub elapsed_s: f64,
    pub duration_s: f64,
    pub result: Option<IntrinsicsEstimateReport>,
}

impl From<&CameraCalibrationStatus> for CameraCalibrationReport {
    fn from(s: &CameraCalibrationStatus) -> Self {
        let cols = s.grid_cols.max(1) as usize;
        let coverage_grid = s
            .covered_cells
            .chunks(cols)
            .map(|row| row.iter().map(|&c| if c { '#' } else { '.' }).collect())
            .collect();
        Self {
            calibration_id: s.calibration_id.clone(),
            device_id: s.device_id.clone(),
            camera_id: s.camera_id,
            phase: s.phase.name(),
            failure: failure(&s.phase),
            frames_seen: s.frames_seen,
            views_accepted: s.views_accepted,
            views_required: s.views_required,
            views_refused: s.views_refused,
            recent_refusals: s
                .recent_refusals
                .iter()
                .map(|r| RefusalView {
                    frame_sequence: r.frame_sequence,
                    reason: r.reason.clone(),
                })
                .collect(),
            coverage_grid,
            coverage: s.coverage,
            required_coverage: s.required_coverage,
            missing_tilts: s.missing_tilts.clone(),
            elapsed_s: s.elapsed_s,
            duration_s: s.duration_s,
            result: s.result.as_ref().map(IntrinsicsEstimateReport::from),
        }
    }
}

impl CameraCalibrationReport {
    /// One line, without a newline (rewritten in place on a terminal).
    pub fn to_line(&self) -> String {
        let mut out = format!(
            "{} {} camera {}: {}, {}/{} views, coverage {:.0}/{:.0} %, {} refused, {:.0}/{:.0} s",
            self.calibration_id,
            self.device_id,
            self.camera_id,
            self.phase,
            self.views_accepted,
            self.views_required,
            self.coverage * 100.0,
            self.required_coverage * 100.0,
            self.views_refused,
            self.elapsed_s,
            self.duration_s
        );
        if !self.missing_tilts.is_empty() && self.phase == "collecting" {
            let _ = write!(out, ", tilts missing: {}", self.missing_tilts.join(" "));
        }
        out
    }

    pub fn to_text(&self) -> String {
        let mut out = self.to_line();
        out.push('\n');
        if !self.coverage_grid.is_empty() {
            out.push_str("  coverage of the image (# seen):\n");
            for row in &self.coverage_grid {
                let _ = writeln!(out, "    {row}");
            }
        }
        if !self.missing_tilts.is_empty() {
            let _ = writeln!(
                out,
                "  tilts still missing: {} (turn the board or the head so its face points that way)",
                self.missing_tilts.join(", ")
            );
        }
        for r in &self.recent_refusals {
            let _ = writeln!(out, "  refused frame {}: {}", r.frame_sequence, r.reason);
        }
        if let Some(why) = &self.failure {
            let _ = writeln!(out, "  failed: {why}");
        }
        if let Some(result) = &self.result {
            out.push_str(&result.to_text());
            if self.phase == "pending" {
                let _ = writeln!(
                    out,
                    "  pending: `surgnav camera-calibration accept --device {}` puts it in force",
                    self.device_id
                );
            }
        }
        out
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TimeOffsetEstimateReport {
    pub offset_ms: f64,
    pub uncertainty_ms: f64,
    pub residual_rms_mm: f64,
    pub uncompensated_residual_rms_mm: f64,
    pub rms_speed_mm_per_s: f64,
    pub samples_used: u32,
    pub body_id: String,
    pub estimated_unix_ms: u64,
    pub accepted_unix_ms: Option<u64>,
}

impl From<&TimeOffsetRecord> for TimeOffsetEstimateReport {
    fn from(e: &TimeOffsetRecord) -> Self {
        Self {
            offset_ms: e.offset_ms,
            uncertainty_ms: e.uncertainty_ms,
            residual_rms_mm: e.residual_rms_mm,
            uncompensated_residual_rms_mm: e.uncompensated_residual_rms_mm,
            rms_speed_mm_per_s: e.rms_speed_mm_per_s,
            samples_used: e.samples_used,
            body_id: e.body_id.clone(),
            estimated_unix_ms: e.estimated_unix_ms,
            accepted_unix_ms: (e.accepted_unix_ms != 0).then_some(e.accepted_unix_ms),
        }
    }
}

impl TimeOffsetEstimateReport {
    pub fn to_text(&self) -> String {
        format!(
            "time offset {:+.2} ± {:.2} ms (pose late when positive), from {} frames of {}; static body scatter {:.2} mm RMS with it, {:.2} mm without; head speed {:.0} mm/s RMS\n",
            self.offset_ms,
            self.uncertainty_ms,
            self.samples_used,
            self.body_id,
            self.residual_rms_mm,
            self.uncompensated_residual_rms_mm,
            self.rms_speed_mm_per_s
        )
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TimeOffsetReport {
    pub estimate_id: String,
    pub device_id: String,
    pub body_id: String,
    pub phase: &'static str,
    pub failure: Option<String>,
    pub samples: u32,
    pub samples_required: u32,
    pub elapsed_s: f64,
    pub duration_s: f64,
    pub result: Option<TimeOffsetEstimateReport>,
}

impl From<&TimeOffsetStatus> for TimeOffsetReport {
    fn from(s: &TimeOffsetStatus) -> Self {
        Self {
            estimate_id: s.estimate_id.clone(),
            device_id: s.device_id.clone(),
            body_id: s.body_id.clone(),
            phase: s.phase.name(),
            failure: failure(&s.phase),
            samples: s.samples,
            samples_required: s.samples_required,
            elapsed_s: s.elapsed_s,
            duration_s: s.duration_s,
            result: s.result.as_ref().map(TimeOffsetEstimateReport::from),
        }
    }
}

impl TimeOffsetReport {
    pub fn to_line(&self) -> String {
        format!(
            "{} {} on {}: {}, {} frames ({} required), {:.1}/{:.1} s",
            self.estimate_id,
            self.device_id,
            self.body_id,
            self.phase,
            self.samples,
            self.samples_required,
            self.elapsed_s,
            self.duration_s
        )
    }

    pub fn to_text(&self) -> String {
        let mut out = self.to_line();
        out.push('\n');
        if let Some(why) = &self.failure {
            let _ = writeln!(out, "  failed: {why}");
        }
        if let Some(result) = &self.result {
            out.push_str("  ");
            out.push_str(&result.to_text());
            if self.phase == "pending" {
                let _ = writeln!(
                    out,
                    "  pending: `surgnav time-offset accept --device {}` puts it in force",
                    self.device_id
                );
            }
        }
        out
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PrintScaleEstimateReport {
    pub body_id: String,
    pub scale: f64,
    /// `(scale − 1) · 100`.
    pub error_pct: f64,
    pub uncertainty: f64,
    pub samples_used: u32,
    pub markers: Vec<String>,
    pub warning: bool,
    pub warn_threshold_pct: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PrintScaleReport {
    pub estimate_id: String,
    pub device_id: String,
    pub session_id: String,
    pub body_id: String,
    pub phase: &'static str,
    pub failure: Option<String>,
    pub frames: u32,
    pub frames_required: u32,
    pub result: Option<PrintScaleEstimateReport>,
}

impl From<&PrintScaleStatus> for PrintScaleReport {
    fn from(s: &PrintScaleStatus) -> Self {
        Self {
            estimate_id: s.estimate_id.clone(),
            device_id: s.device_id.clone(),
            session_id: s.session_id.clone(),
            body_id: s.body_id.clone(),
            phase: s.phase.name(),
            failure: failure(&s.phase),
            frames: s.frames,
            frames_required: s.frames_required,
            result: s.result.as_ref().map(|r| PrintScaleEstimateReport {
                body_id: r.body_id.clone(),
                scale: r.scale,
                error_pct: (r.scale - 1.0) * 100.0,
                uncertainty: r.uncertainty,
                samples_used: r.samples_used,
                markers: r.markers.clone(),
                warning: r.warning,
                warn_threshold_pct: r.warn_threshold_pct,
            }),
        }
    }
}

impl PrintScaleReport {
    pub fn to_line(&self) -> String {
        format!(
            "{} {} on {}: {}, {}/{} frames",
            self.estimate_id,
            self.device_id,
            self.body_id,
            self.phase,
            self.frames,
            self.frames_required
        )
    }

    pub fn to_text(&self) -> String {
        let mut out = self.to_line();
        out.push('\n');
        if let Some(why) = &self.failure {
            let _ = writeln!(out, "  failed: {why}");
        }
        if let Some(r) = &self.result {
            let _ = writeln!(
                out,
                "  print scale {:.5} ({:+.2} % ± {:.2} %) from {} frames, markers {}",
                r.scale,
                r.error_pct,
                r.uncertainty * 100.0,
                r.samples_used,
                r.markers.join(", ")
            );
            if r.warning {
                let _ = writeln!(
                    out,
                    "  warning: printed {:+.2} % off its configured size (over {} %): accept to track it with the corrected edge, or reprint",
                    r.error_pct, r.warn_threshold_pct
                );
            }
            if self.phase == "pending" {
                let _ = writeln!(
                    out,
                    "  pending: `surgnav print-scale accept --device {}` puts it in force",
                    self.device_id
                );
            }
        }
        out
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SessionJoinView {
    pub session_id: String,
    pub first_joined_unix_ms: u64,
    pub last_joined_unix_ms: u64,
    pub joins: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DeviceRecordReport {
    pub device_id: String,
    pub file: Option<String>,
    pub last_session: Option<String>,
    pub sessions: Vec<SessionJoinView>,
    /// Accepted, in force.
    pub cameras: Vec<IntrinsicsEstimateReport>,
    /// Accepted, in force.
    pub time_offset: Option<TimeOffsetEstimateReport>,
    pub camera_calibration: Option<CameraCalibrationReport>,
    pub time_offset_estimate: Option<TimeOffsetReport>,
    pub print_scale: Option<PrintScaleReport>,
}

impl From<&DeviceSnapshot> for DeviceRecordReport {
    fn from(d: &DeviceSnapshot) -> Self {
        let r = &d.record;
        Self {
            device_id: r.device_id.clone(),
            file: d.file.clone(),
            last_session: r.last_session.clone(),
            sessions: r
                .sessions
                .values()
                .map(|j| SessionJoinView {
                    session_id: j.session_id.clone(),
                    first_joined_unix_ms: j.first_joined_unix_ms,
                    last_joined_unix_ms: j.last_joined_unix_ms,
                    joins: j.joins,
                })
                .collect(),
            cameras: r
                .cameras
                .values()
                .map(IntrinsicsEstimateReport::from)
                .collect(),
            time_offset: r.time_offset.as_ref().map(TimeOffsetEstimateReport::from),
            camera_calibration: d
                .camera_calibration
                .as_ref()
                .map(CameraCalibrationReport::from),
            time_offset_estimate: d.time_offset_estimate.as_ref().map(TimeOffsetReport::from),
            print_scale: d.print_scale.as_ref().map(PrintScaleReport::from),
        }
    }
}

impl DeviceRecordReport {
    pub fn to_text(&self) -> String {
        let mut out = format!(
            "device {} ({})\n",
            self.device_id,
            self.file
                .as_deref()
                .unwrap_or("no state directory: in memory")
        );
        let sessions: Vec<String> = self
            .sessions
            .iter()
            .map(|j| format!("{} ({} joins)", j.session_id, j.joins))
            .collect();
        let _ = writeln!(
            out,
            "sessions: {}{}",
            if sessions.is_empty() {
                "-".to_owned()
            } else {
                sessions.join(", ")
            },
            self.last_session
                .as_ref()
                .map(|s| format!("; last {s}"))
                .unwrap_or_default()
        );
        if self.cameras.is_empty() {
            out.push_str("intrinsics: as the headset announces them (none accepted)\n");
        }
        for camera in &self.cameras {
            out.push_str("intrinsics in force: ");
            out.push_str(&camera.to_text());
        }
        match &self.time_offset {
            Some(t) => {
                out.push_str("in force: ");
                out.push_str(&t.to_text());
            }
            None => out.push_str("time offset: none accepted (frames keep their stamped pose)\n"),
        }
        if let Some(c) = &self.camera_calibration {
            out.push_str("latest camera calibration: ");
            out.push_str(&c.to_line());
            out.push('\n');
        }
        if let Some(t) = &self.time_offset_estimate {
            out.push_str("latest time-offset estimate: ");
            out.push_str(&t.to_line());
            out.push('\n');
        }
        if let Some(p) = &self.print_scale {
            out.push_str("latest print-scale estimate: ");
            out.push_str(&p.to_line());
            out.push('\n');
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use surgnav_core::session::StepPhase;
    use surgnav_core::session::{DeviceRecord, IntrinsicsMethod, RefusedView};

    fn status() -> CameraCalibrationStatus {
        CameraCalibrationStatus {
            calibration_id: "camera-1".to_owned(),
            device_id: "hl2-a".to_owned(),
            camera_id: 0,
            phase: StepPhase::Collecting,
            frames_seen: 0,
            views_accepted: 3,
            views_required: 12,
            views_refused: 2,
            recent_refusals: vec![RefusedView {
                frame_sequence: 7,
                reason: "only 4 board corners found".to_owned(),
            }],
            covered_cells: vec![true, false, false, true, true, true],
            grid_cols: 3,
            grid_rows: 2,
            coverage: 4.0 / 6.0,
            required_coverage: 0.75,
            missing_tilts: vec!["left".to_owned(), "up".to_owned()],
            elapsed_s: 0.0,
            duration_s: 120.0,
            result: None,
        }
    }

    fn intrinsics(f_px: f64) -> Intrinsics {
        Intrinsics::new(1280, 720, [f_px, f_px], [640.0, 360.0], Distortion::None).unwrap()
    }

    #[test]
    fn camera_calibration_text_shows_the_grid_the_tilts_and_the_refusals() {
        let text = CameraCalibrationReport::from(&status()).to_text();
        assert!(text.contains("3/12 views"), "{text}");
        assert!(text.contains("    #..\n    ###\n"), "{text}");
        assert!(text.contains("tilts still missing: left, up"), "{text}");
        assert!(
            text.contains("refused frame 7: only 4 board corners"),
            "{text}"
        );
    }

    #[test]
    fn a_pending_result_says_how_far_the_headset_was_off_and_how_to_accept() {
        let mut s = status();
        s.phase = StepPhase::Pending;
        s.result = Some(CameraIntrinsicsRecord {
            camera_id: 0,
            intrinsics: intrinsics(1000.0),
            method: IntrinsicsMethod::Charuco,
            board: String::new(),
            reprojection_rms_px: 0.12,
            views_used: 12,
            intrinsics_std_px: [0.0; 4],
            announced: intrinsics(1015.0),
            announced_focal_error_pct: [1.5, 1.4],
            announced_principal_point_error_px: [5.0, -5.0],
            estimated_unix_ms: 0,
            accepted_unix_ms: 0,
        });
        let text = CameraCalibrationReport::from(&s).to_text();
        assert!(text.contains("focal (+1.50, +1.40) %"), "{text}");
        assert!(
            text.contains("warning: the headset's own focal length"),
            "{text}"
        );
        assert!(
            text.contains("camera-calibration accept --device hl2-a"),
            "{text}"
        );
    }

    #[test]
    fn a_device_without_anything_accepted_says_so() {
        let mut record = DeviceRecord::empty("hl2-a");
        record.join("default", 0);
        record.join("default", 0);
        let record = DeviceSnapshot {
            record,
            file: None,
            camera_calibration: None,
            time_offset_estimate: None,
            print_scale: None,
        };
        let text = DeviceRecordReport::from(&record).to_text();
        assert!(
            text.contains("sessions: default (2 joins); last default"),
            "{text}"
        );
        assert!(text.contains("none accepted"), "{text}");
    }
}
