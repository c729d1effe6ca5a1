//! The print-scale device step: a multi-marker body's markers measured one by one (per-marker
//! PnP with the configured edge, by a tracker that sees each marker as a body of its own)
//! frame after frame, then `surgnav-core::systematic::print_scale::scale_from_body`. The
//! estimate is reported with a warning above the threshold (0.5 % by default); accepted, it
//! becomes one correction per marker of the body in the session record.
//!
//! Or from a known distance ([`DivotCapture`]): the pointer touches two divots of known spacing
//! on one body, each held still; the tip measured in that body's frame gives the spacing, and
//! `scale_from_known_distance` the scale shared by the pointer's and the body's markers.

use nalgebra::Point3;
use surgnav_config::{Application, BodyKind, RigidBody, TrackingPolicy};
use surgnav_core::session::{
    FailureCause, PrintScaleEstimateRecord, PrintScaleStatus, StepFailure, StepPhase,
};
use surgnav_core::systematic::pose_stream::PoseStream;
use surgnav_core::systematic::print_scale::{
    DEFAULT_WARN_THRESHOLD_PCT, MarkerCentre, PrintScaleConfig, scale_from_body,
};
use surgnav_vision::{FrameResult, Tracker, TrackerOptions};

use crate::device_step::{
    Accepted, DeviceFrame, DevicePoses, DeviceStep, DeviceStepKind, DeviceStepStatus, Lifecycle,
    TransitionRefused,
};

/// Frames with two or more of the body's markers measured, by default.
pub const DEFAULT_PRINT_SCALE_FRAMES: usize = 30;

/// The name the split tracker gives marker `marker` of body `body`.
fn split_name(body: &str, marker: &str) -> String {
    format!("{body}/{marker}")
}

/// `application` with `body` replaced by one single-marker body per marker (and no other
/// body, tool or model), for measuring each marker on its own.
pub fn split_application(application: &Application, body: &RigidBody) -> Application {
    Application {
        bodies: body
            .markers
            .iter()
            .map(|m| RigidBody {
                name: split_name(&body.name, &m.marker.name),
                kind: BodyKind::Tool,
                tracking: TrackingPolicy::Drop,
                markers: vec![surgnav_config::BodyMarker {
                    marker: m.marker.clone(),
                    body_from_marker: nalgebra::Isometry3::identity(),
                }],
            })
            .collect(),
        tools: Vec::new(),
        models: Vec::new(),
        ..application.clone()
    }
}

/// A print-scale estimate in progress or finished: from a body's geometry (its own split
/// tracker on the device's frames) or from two divots (the device's raw poses).
pub struct PrintScaleRun {
    life: Lifecycle<PrintScaleEstimateRecord>,
    device_id: String,
    session_id: String,
    body: RigidBody,
    /// Body geometry only.
    tracker: Option<Tracker>,
    /// Two divots only, with its timing.
    divots: Option<DivotRun>,
    config: PrintScaleConfig,
    frames: Vec<Vec<MarkerCentre>>,
    frames_required: usize,
}

impl std::fmt::Debug for PrintScaleRun {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PrintScaleRun")
            .field("estimate_id", &self.life.step_id())
            .field("phase", self.life.phase())
            .finish_non_exhaustive()
    }
}

impl PrintScaleRun {
    /// A run on `body` (it must have two markers or more).
    pub fn new(
        estimate_id: String,
        device_id: &str,
        session_id: &str,
        application: &Application,
        body: &RigidBody,
        frames_required: usize,
        options: TrackerOptions,
    ) -> Result<Self, String> {
        if body.markers.len() < 2 {
            return Err(format!(
                "body {:?} has {} marker: a print scale from a body's geometry needs two or more (touch two divots of known spacing instead)",
                body.name,
                body.markers.len()
            ));
        }
        let tracker =
            Tracker::new(&split_application(application, body), options).map_err(|e| {
                format!(
                    "cannot track the markers of {:?} one by one: {e}",
                    body.name
                )
            })?;
        let config = PrintScaleConfig::default();
        Ok(Self {
            life: Lifecycle::new(DeviceStepKind::PrintScale.name(), estimate_id),
            device_id: device_id.to_owned(),
            session_id: session_id.to_owned(),
            body: body.clone(),
            tracker: Some(tracker),
            divots: None,
            frames_required: frames_required.max(config.min_samples),
            config,
            frames: Vec::new(),
        })
    }

    pub fn estimate_id(&self) -> &str {
        self.life.step_id()
    }

    pub fn session_id(&self) -> &str {
        &self.session_id
    }

    pub fn is_collecting(&self) -> bool {
        self.life.is_collecting()
    }

    /// A run on two divots (see [`DivotCapture`]): it fails when the pointer and the body are
    /// not seen together for the capture's `wait_s`, or it is not done within its
    /// `duration_s`.
    pub fn with_divots(
        estimate_id: String,
        device_id: &str,
        session_id: &str,
        application: &Application,
        capture: DivotCapture,
        now_ns: i64,
    ) -> Result<Self, String> {
        let (wait_s, duration_s) = (capture.config.wait_s, capture.config.duration_s);
        let body = application
            .body(&capture.body)
            .ok_or_else(|| format!("unknown body {:?}", capture.body))?
            .clone();
        Ok(Self {
            life: Lifecycle::new(DeviceStepKind::PrintScale.name(), estimate_id),
            device_id: device_id.to_owned(),
            session_id: session_id.to_owned(),
            body,
            tracker: None,
            divots: Some(DivotRun {
                frames_required: 2 * capture.samples_required(),
                capture,
                started_ns: now_ns,
                last_seen_ns: now_ns,
                wait_s,
                duration_s,
            }),
            config: PrintScaleConfig::default(),
            frames: Vec::new(),
            frames_required: 0,
        })
    }

    /// The split tracker, to run on the device's frame (body geometry only).
    pub fn tracker(&mut self) -> Option<&mut Tracker> {
        self.tracker.as_mut()
    }

    /// One frame's raw, unambiguous poses (camera frame), for a two-divot run. Returns
    /// whether the status changed.
    pub fn offer_poses(
        &mut self,
        camera_from_bodies: &[(String, nalgebra::Isometry3<f64>)],
        now_ns: i64,
    ) -> bool {
        if !self.is_collecting() {
            return false;
        }
        let Some(run) = self.divots.as_mut() else {
            return false;
        };
        match run.capture.offer(camera_from_bodies) {
            DivotOffer::NotSeen => return false,
            DivotOffer::Away => {
                run.last_seen_ns = now_ns;
                return false;
            }
            DivotOffer::At(_) => run.last_seen_ns = now_ns,
        }
        if run.capture.is_ready() {
            let estimate = run.capture.estimate();
            self.finish_divots(estimate);
        }
        true
    }

    /// Fails a two-divot run whose pointer and body were not seen together for its wait, or
    /// that ran past its duration. Returns whether it changed.
    pub fn tick(&mut self, now_ns: i64) -> bool {
        if !self.is_collecting() {
            return false;
        }
        let Some(run) = self.divots.as_ref() else {
            return false;
        };
        let since = |t: i64| now_ns.saturating_sub(t) as f64 * 1e-9;
        let (cause, reason) = if since(run.last_seen_ns) >= run.wait_s {
            let detail = format!(
                "pointer {:?} and body {:?} not tracked together for {:.0} s ({})",
                run.capture.tool_body,
                run.capture.body,
                run.wait_s,
                run.capture.missing()
            );
            (FailureCause::Lost, detail)
        } else if since(run.started_ns) >= run.duration_s {
            let detail = format!(
                "not done within {:.0} s: {}",
                run.duration_s,
                run.capture.missing()
            );
            (FailureCause::Incomplete, detail)
        } else {
            return false;
        };
        let bodies = vec![run.capture.tool_body.clone(), run.capture.body.clone()];
        let detail = format!("{reason}; the print scale in force stays");
        self.life.fail(match cause {
            FailureCause::Lost => StepFailure::tracking(cause, bodies, detail),
            _ => StepFailure::new(cause, detail),
        });
        true
    }

    fn finish_divots(
        &mut self,
        estimate: Result<surgnav_core::systematic::print_scale::PrintScaleEstimate, String>,
    ) {
        match estimate {
            Ok(e) => {
                self.life.complete(PrintScaleEstimateRecord {
                    body_id: self.body.name.clone(),
                    scale: e.scale,
                    uncertainty: e.uncertainty,
                    samples_used: u32::try_from(e.samples_used).unwrap_or(u32::MAX),
                    markers: e.markers.clone(),
                    warning: e.warrants_warning(DEFAULT_WARN_THRESHOLD_PCT),
                    warn_threshold_pct: DEFAULT_WARN_THRESHOLD_PCT,
                });
            }
            Err(e) => {
                self.life.fail(StepFailure::new(
                    FailureCause::Refused,
                    format!("{e}; the print scale in force stays"),
                ));
            }
        }
    }

    /// One frame's per-marker measurements (from [`Self::tracker`]). Returns whether the
    /// status changed.
    pub fn offer(&mut self, measured: &FrameResult) -> bool {
        if !self.is_collecting() {
            return false;
        }
        let centres: Vec<MarkerCentre> = self
            .body
            .markers
            .iter()
            .filter_map(|m| {
                let name = split_name(&self.body.name, &m.marker.name);
                let found = measured.bodies.iter().find(|b| b.body == name)?;
                Some(MarkerCentre {
                    marker: m.marker.name.clone(),
                    configured_in_body_mm: m.body_from_marker * Point3::origin(),
                    measured_in_camera_mm: found.camera_from_body * Point3::origin(),
                })
            })
            .collect();
        self.offer_centres(centres)
    }

    /// One frame's marker centres (two or more count).
    pub fn offer_centres(&mut self, centres: Vec<MarkerCentre>) -> bool {
        if !self.is_collecting() || centres.len() < 2 || self.divots.is_some() {
            return false;
        }
        self.frames.push(centres);
        if self.frames.len() >= self.frames_required {
            match scale_from_body(&self.body.name, &self.frames, &self.config) {
                Ok(e) => {
                    self.life.complete(PrintScaleEstimateRecord {
                        body_id: self.body.name.clone(),
                        scale: e.scale,
                        uncertainty: e.uncertainty,
                        samples_used: u32::try_from(e.samples_used).unwrap_or(u32::MAX),
                        markers: e.markers.clone(),
                        warning: e.warrants_warning(DEFAULT_WARN_THRESHOLD_PCT),
                        warn_threshold_pct: DEFAULT_WARN_THRESHOLD_PCT,
                    });
                }
                Err(e) => {
                    self.life.fail(StepFailure::new(
                        FailureCause::Refused,
                        format!(
                            "{e}; the print scale in force stays ({} frames)",
                            self.frames.len()
                        ),
                    ));
                }
            }
        }
        true
    }

    pub fn cancel(&mut self) -> Result<(), TransitionRefused> {
        self.life.cancel()
    }

    pub fn accept(&mut self) -> Result<PrintScaleEstimateRecord, TransitionRefused> {
        self.life.accept().map(|r| r.clone())
    }

    pub fn reject(&mut self) -> Result<(), TransitionRefused> {
        self.life.reject()
    }

    /// For a two-divot run, frames are the samples in both divots' windows.
    pub fn status(&self) -> PrintScaleStatus {
        let (frames, required) = match &self.divots {
            Some(run) => (
                run.capture.samples().iter().sum::<usize>(),
                run.frames_required,
            ),
            None => (self.frames.len(), self.frames_required),
        };
        PrintScaleStatus {
            estimate_id: self.life.step_id().to_owned(),
            device_id: self.device_id.clone(),
            session_id: self.session_id.clone(),
            body_id: self.body.name.clone(),
            phase: self.life.phase().clone(),
            frames: u32::try_from(frames).unwrap_or(u32::MAX),
            frames_required: u32::try_from(required).unwrap_or(u32::MAX),
            result: self.life.result().cloned(),
        }
    }
}

impl DeviceStep for PrintScaleRun {
    fn kind(&self) -> DeviceStepKind {
        DeviceStepKind::PrintScale
    }
    fn step_id(&self) -> &str {
        self.life.step_id()
    }
    fn phase(&self) -> &StepPhase {
        self.life.phase()
    }
    fn wants_images(&self, _camera_id: u32) -> bool {
        self.is_collecting() && self.tracker.is_some()
    }
    /// Body geometry: the split tracker measures each marker of the body on its own.
    fn offer_frame(&mut self, frame: &DeviceFrame<'_>) -> bool {
        if !self.is_collecting() {
            return false;
        }
        let Some(tracker) = self.tracker.as_mut() else {
            return false;
        };
        match tracker.process(
            frame.image,
            frame.intrinsics,
            frame.capture_time_ns,
            Some(frame.hmd_from_camera),
        ) {
            Ok(measured) => self.offer(&measured),
            Err(_) => false,
        }
    }
    fn offer_poses(&mut self, poses: &DevicePoses<'_>) -> bool {
        PrintScaleRun::offer_poses(self, poses.camera_from_bodies, poses.now_ns)
    }
    fn tick(&mut self, now_ns: i64, _stream: &PoseStream) -> bool {
        PrintScaleRun::tick(self, now_ns)
    }
    fn finish(&mut self, _now_ns: i64) -> Result<(), TransitionRefused> {
        Err(self.life.refuse_finish())
    }
    fn cancel(&mut self, _now_ns: i64) -> Result<(), TransitionRefused> {
        PrintScaleRun::cancel(self)
    }
    fn reject(&mut self) -> Result<(), TransitionRefused> {
        PrintScaleRun::reject(self)
    }
    fn accept(&mut self, _now_unix_ms: u64) -> Result<Accepted, TransitionRefused> {
        let estimate = PrintScaleRun::accept(self)?;
        Ok(Accepted::PrintScale {
            session_id: self.session_id.clone(),
            estimate,
        })
    }
    fn status(&self, _now_ns: i64) -> DeviceStepStatus {
        DeviceStepStatus::PrintScale(PrintScaleRun::status(self))
    }
}

/// A two-divot run's capture and timing.
#[derive(Debug, Clone)]
struct DivotRun {
    capture: DivotCapture,
    frames_required: usize,
    started_ns: i64,
    last_seen_ns: i64,
    wait_s: f64,
    duration_s: f64,
}

/// The named divots of a body, body frame, mm: a calibrator's holes (where a tip rests), a
/// static reference's divot (named `divot`). Other kinds have none.
pub fn divots_of(body: &RigidBody) -> Vec<(String, Point3<f64>)> {
    match &body.kind {
        BodyKind::Calibrator { holes } => holes
            .iter()
            .map(|h| (h.name.clone(), h.body_from_hole * Point3::origin()))
            .collect(),
        BodyKind::StaticReference {
            body_from_divot: Some(divot),
            ..
        } => vec![("divot".to_owned(), divot * Point3::origin())],
        _ => Vec::new(),
    }
}

/// Limits of a two-divot capture.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DivotCaptureConfig {
    /// Still samples per divot (the last ones within reach of it). Default 30 (1 s at 30 Hz).
    pub samples_per_divot: usize,
    /// Largest RMS spread of a divot's window, mm. Default 0.5 mm (a landmark capture's): more
    /// means the pointer moved in the divot.
    pub max_spread_rms_mm: f64,
    /// A tip sample counts for a divot within this distance of its configured position, mm.
    /// Default 10 mm: a 1 % print error moves a divot 100 mm from the body's origin by 1 mm;
    /// a 10 % one (refused as implausible) by 10 mm.
    pub reach_mm: f64,
    /// The estimate's limits (shortest baseline, largest uncertainty, plausible range).
    pub scale: PrintScaleConfig,
    /// The run fails when the pointer and the body are not seen together for this long, s.
    /// Default 10 s.
    pub wait_s: f64,
    /// The run fails when not done within this long, s. Default 120 s.
    pub duration_s: f64,
}

impl Default for DivotCaptureConfig {
    fn default() -> Self {
        Self {
            samples_per_divot: 30,
            max_spread_rms_mm: 0.5,
            reach_mm: 10.0,
            scale: PrintScaleConfig::default(),
            wait_s: 10.0,
            duration_s: 120.0,
        }
    }
}

/// The pointer touching two divots of known spacing on one body (a calibrator, a static
/// reference), each held still, then
/// `surgnav-core::systematic::print_scale::scale_from_known_distance`. Pure: fed with each
/// frame's raw camera-frame poses. The tip is measured in the divots' body frame,
/// `body_from_camera · camera_from_tool · tip`, so the head pose drops out.
///
/// What is estimated: one print scale shared by the pointer's and the divot body's markers,
/// with the pointer's tip calibrated (pivot) with those same markers: then every tracked
/// length, the tip's included, scales by `1/s` (exact for single-marker bodies), and
/// `s = known spacing / measured spacing`. Its standard error is the spread of each divot's
/// window along the baseline over `√n` (frames of a still pointer are correlated, so it is a
/// lower bound). A tip known by design does not scale with the print; the estimate then
/// mixes both and is not what this step measures.
#[derive(Debug, Clone)]
pub struct DivotCapture {
    /// The divots' body.
    pub body: String,
    /// The pointer's body.
    pub tool_body: String,
    /// The pointer's tip, tool body frame, mm.
    pub tip_in_tool_mm: Point3<f64>,
    /// The two divots: name and configured position, body frame, mm.
    pub divots: [(String, Point3<f64>); 2],
    /// The markers the estimate applies to (the pointer's and the body's).
    pub markers: Vec<String>,
    config: DivotCaptureConfig,
    /// Per divot, the tip samples within reach (body frame), newest last.
    windows: [Vec<Point3<f64>>; 2],
}

/// A two-divot capture of `body_id`'s divots touched with `tool_id`, or why it cannot start
/// (unknown body, tool or divot, no tip, divots too close).
pub fn divot_capture(
    application: &Application,
    body_id: &str,
    tool_id: &str,
    tip_in_tool_mm: Option<Point3<f64>>,
    divot_names: [&str; 2],
    config: DivotCaptureConfig,
) -> Result<DivotCapture, String> {
    let body = application.body(body_id).ok_or_else(|| {
        format!(
            "unknown body {body_id:?}; the application has {:?}",
            application
                .bodies
                .iter()
                .map(|b| &b.name)
                .collect::<Vec<_>>()
        )
    })?;
    let tool = application
        .tool(tool_id)
        .ok_or_else(|| format!("unknown tool {tool_id:?}"))?;
    let tool_body = application
        .body(&tool.body)
        .ok_or_else(|| format!("tool {tool_id:?}'s body {:?} is not configured", tool.body))?;
    let tip_in_tool_mm = tip_in_tool_mm
        .ok_or_else(|| format!("tool {tool_id:?} has no tip yet: calibrate it first"))?;
    let known = divots_of(body);
    let find = |name: &str| {
        known
            .iter()
            .find(|(n, _)| n == name)
            .cloned()
            .ok_or_else(|| {
                format!(
                    "body {body_id:?} has no divot {name:?}; its divots: {:?}",
                    known.iter().map(|(n, _)| n).collect::<Vec<_>>()
                )
            })
    };
    let divots = [find(divot_names[0])?, find(divot_names[1])?];
    let spacing_mm = (divots[0].1 - divots[1].1).norm();
    if spacing_mm < config.scale.min_baseline_mm {
        return Err(format!(
            "divots {:?} and {:?} are {spacing_mm:.1} mm apart: too close for a print scale (at least {} mm)",
            divots[0].0, divots[1].0, config.scale.min_baseline_mm
        ));
    }
    let mut markers: Vec<String> = Vec::new();
    for m in tool_body.markers.iter().chain(&body.markers) {
        if !markers.contains(&m.marker.name) {
            markers.push(m.marker.name.clone());
        }
    }
    Ok(DivotCapture {
        body: body.name.clone(),
        tool_body: tool_body.name.clone(),
        tip_in_tool_mm,
        divots,
        markers,
        config,
        windows: [Vec::new(), Vec::new()],
    })
}

/// What a two-divot capture does with a frame.
#[derive(Debug, Clone, PartialEq)]
pub enum DivotOffer {
    /// The pointer or the body is not in the frame.
    NotSeen,
    /// Both seen, the tip is near neither divot.
    Away,
    /// A sample for divot 0 or 1.
    At(usize),
}

impl DivotCapture {
    /// The configured spacing, mm.
    pub fn spacing_mm(&self) -> f64 {
        (self.divots[0].1 - self.divots[1].1).norm()
    }

    /// Samples in each divot's window.
    pub fn samples(&self) -> [usize; 2] {
        [self.windows[0].len(), self.windows[1].len()]
    }

    pub fn samples_required(&self) -> usize {
        self.config.samples_per_divot
    }

    /// One frame's raw poses (camera frame).
    pub fn offer(
        &mut self,
        camera_from_bodies: &[(String, nalgebra::Isometry3<f64>)],
    ) -> DivotOffer {
        let find = |name: &str| {
            camera_from_bodies
                .iter()
                .find(|(b, p)| b == name && surgnav_core::geometry::isometry_is_finite(p))
                .map(|(_, p)| p)
        };
        let (Some(camera_from_body), Some(camera_from_tool)) =
            (find(&self.body), find(&self.tool_body))
        else {
            return DivotOffer::NotSeen;
        };
        let tip = camera_from_body.inverse() * (camera_from_tool * self.tip_in_tool_mm);
        let Some(k) = (0..2).find(|&k| (tip - self.divots[k].1).norm() <= self.config.reach_mm)
        else {
            return DivotOffer::Away;
        };
        let window = &mut self.windows[k];
        window.push(tip);
        if window.len() > self.config.samples_per_divot {
            window.remove(0);
        }
        DivotOffer::At(k)
    }

    /// RMS spread of divot `k`'s window about its mean, mm (`None` while it is not full).
    pub fn spread_rms_mm(&self, k: usize) -> Option<f64> {
        let w = self.windows.get(k)?;
        if w.len() < self.config.samples_per_divot || w.is_empty() {
            return None;
        }
        let mean = w.iter().map(|p| p.coords).sum::<nalgebra::Vector3<f64>>() / w.len() as f64;
        Some(
            (w.iter()
                .map(|p| (p.coords - mean).norm_squared())
                .sum::<f64>()
                / w.len() as f64)
                .sqrt(),
        )
    }

    /// Both windows full and still: the estimate can be made.
    pub fn is_ready(&self) -> bool {
        (0..2).all(|k| {
            self.spread_rms_mm(k)
                .is_some_and(|s| s <= self.config.max_spread_rms_mm)
        })
    }

    /// What is still missing, in words (for a refusal at the end of the window).
    pub fn missing(&self) -> String {
        let mut parts = Vec::new();
        for k in 0..2 {
            let name = &self.divots[k].0;
            match self.spread_rms_mm(k) {
                None => parts.push(format!(
                    "divot {name:?}: {} of {} samples",
                    self.windows[k].len(),
                    self.config.samples_per_divot
                )),
                Some(s) if s > self.config.max_spread_rms_mm => parts.push(format!(
                    "divot {name:?}: pointer moved ({s:.2} mm RMS, limit {} mm)",
                    self.config.max_spread_rms_mm
                )),
                Some(_) => {}
            }
        }
        parts.join("; ")
    }

    /// The estimate from both windows.
    pub fn estimate(
        &self,
    ) -> Result<surgnav_core::systematic::print_scale::PrintScaleEstimate, String> {
        if !self.is_ready() {
            return Err(self.missing());
        }
        surgnav_core::systematic::print_scale::scale_from_known_distance(
            &self.windows[0],
            &self.windows[1],
            self.spacing_mm(),
            self.markers.clone(),
            &self.config.scale,
        )
        .map_err(|e| e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Isometry3;

    fn application() -> Application {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config/examples/ventricular_catheter.toml"
        );
        surgnav_config::load(std::path::Path::new(path)).unwrap()
    }

    fn multi_marker_body(app: &Application) -> RigidBody {
        app.bodies
            .iter()
            .find(|b| b.markers.len() >= 2)
            .expect("a multi-marker body in the example")
            .clone()
    }

    /// The body's marker centres as measured when printed `scale` times the configured size:
    /// every measured position is the true one over `scale`.
    fn centres(
        body: &RigidBody,
        scale: f64,
        camera_from_body: &Isometry3<f64>,
    ) -> Vec<MarkerCentre> {
        body.markers
            .iter()
            .map(|m| {
                let configured = m.body_from_marker * Point3::origin();
                MarkerCentre {
                    marker: m.marker.name.clone(),
                    configured_in_body_mm: configured,
                    measured_in_camera_mm: Point3::from(
                        (camera_from_body * configured).coords / scale,
                    ),
                }
            })
            .collect()
    }

    fn run(app: &Application, body: &RigidBody) -> PrintScaleRun {
        PrintScaleRun::new(
            "scale-1".to_owned(),
            "hl2-a",
            "default",
            app,
            body,
            12,
            TrackerOptions::default(),
        )
        .unwrap()
    }

    #[test]
    fn a_body_printed_one_percent_large_is_estimated_and_warned_about() {
        let app = application();
        let body = multi_marker_body(&app);
        let mut run = run(&app, &body);
        for k in 0..12 {
            let pose = Isometry3::translation(f64::from(k), -20.0, 450.0 + f64::from(k));
            assert!(run.offer_centres(centres(&body, 1.01, &pose)));
        }
        let status = run.status();
        assert_eq!(status.phase, StepPhase::Pending, "{status:?}");
        let result = status.result.unwrap();
        assert!((result.scale - 1.01).abs() < 1e-6, "{result:?}");
        assert!(result.warning);
        assert_eq!(result.markers.len(), body.markers.len());
        assert_eq!(run.accept().unwrap().scale, result.scale);
        assert!(run.reject().is_err());
    }

    #[test]
    fn a_good_print_is_not_warned_about_and_a_single_marker_body_is_refused() {
        let app = application();
        let body = multi_marker_body(&app);
        let mut run = run(&app, &body);
        // A frame with one marker only does not count.
        let one = centres(&body, 1.0, &Isometry3::translation(0.0, 0.0, 400.0))[..1].to_vec();
        assert!(!run.offer_centres(one));
        for k in 0..12 {
            let pose = Isometry3::translation(0.0, f64::from(k), 400.0);
            run.offer_centres(centres(&body, 1.001, &pose));
        }
        assert!(!run.status().result.unwrap().warning);
        let single = app.bodies.iter().find(|b| b.markers.len() == 1).unwrap();
        let refused = PrintScaleRun::new(
            "scale-2".to_owned(),
            "hl2-a",
            "default",
            &app,
            single,
            12,
            TrackerOptions::default(),
        )
        .unwrap_err();
        assert!(refused.contains("needs two or more"), "{refused}");
    }

    /// The frame poses (camera frame) with the tip of `pointer_80` in hole `hole` of the
    /// calibrator, everything printed `scale` times its configured size: every tracked
    /// translation is the true one over `scale` (the tip was pivot-calibrated with the same
    /// print, so it is `tip / scale` too).
    fn touching(
        app: &Application,
        hole: &str,
        scale: f64,
        tip: &Point3<f64>,
        i: usize,
    ) -> Vec<(String, Isometry3<f64>)> {
        let calibrator = app.body("calibrator").unwrap();
        let hole_in_body = divots_of(calibrator)
            .into_iter()
            .find(|(n, _)| n == hole)
            .unwrap()
            .1;
        let camera_from_body = Isometry3::from_parts(
            nalgebra::Translation3::new(-40.0, 30.0, 480.0),
            nalgebra::UnitQuaternion::from_euler_angles(2.9, 0.2, 0.1),
        );
        // A slight wobble about the tip.
        let a = i as f64 * 0.7;
        let rotation = nalgebra::UnitQuaternion::from_euler_angles(
            0.3 + 0.02 * a.sin(),
            0.1 + 0.02 * a.cos(),
            0.05,
        );
        let tip_in_camera = camera_from_body * hole_in_body;
        let camera_from_tool = Isometry3::from_parts(
            nalgebra::Translation3::from(tip_in_camera.coords - rotation * tip.coords),
            rotation,
        );
        let measured = |p: &Isometry3<f64>| {
            Isometry3::from_parts(
                nalgebra::Translation3::from(p.translation.vector / scale),
                p.rotation,
            )
        };
        vec![
            ("calibrator".to_owned(), measured(&camera_from_body)),
            ("pointer_80".to_owned(), measured(&camera_from_tool)),
        ]
    }

    fn divot_run(
        app: &Application,
        tip: Point3<f64>,
        divots: [&str; 2],
    ) -> Result<PrintScaleRun, String> {
        let capture = divot_capture(
            app,
            "calibrator",
            "pointer_80",
            Some(tip),
            divots,
            DivotCaptureConfig {
                duration_s: 60.0,
                ..DivotCaptureConfig::default()
            },
        )?;
        PrintScaleRun::with_divots("scale-3".into(), "hl2-a", "default", app, capture, 0)
    }

    const S: i64 = 1_000_000_000;

    #[test]
    fn two_divots_of_known_spacing_give_the_print_scale_of_pointer_and_body() {
        let app = application();
        let scale = 1.01;
        let true_tip = Point3::new(0.0, -150.0, -5.0);
        let calibrated_tip = Point3::from(true_tip.coords / scale);
        let mut run = divot_run(&app, calibrated_tip, ["hole_2mm", "hole_5mm"]).unwrap();
        let mut t = 0;
        for i in 0..30 {
            t += S / 30;
            assert!(run.offer_poses(&touching(&app, "hole_2mm", scale, &true_tip, i), t));
        }
        assert_eq!(run.status().phase, StepPhase::Collecting);
        assert_eq!(run.status().frames, 30);
        assert_eq!(run.status().frames_required, 60);
        for i in 0..30 {
            t += S / 30;
            run.offer_poses(&touching(&app, "hole_5mm", scale, &true_tip, i), t);
        }
        let status = run.status();
        assert_eq!(status.phase, StepPhase::Pending, "{status:?}");
        let result = status.result.unwrap();
        assert!((result.scale - scale).abs() < 1e-9, "{result:?}");
        assert!(result.warning, "1 % is above the 0.5 % threshold");
        assert_eq!(result.body_id, "calibrator");
        for m in ["pointer_large", "calibrator_top", "calibrator_front"] {
            assert!(result.markers.iter().any(|x| x == m), "{result:?}");
        }
    }

    #[test]
    fn two_divot_refusals_name_what_is_wrong() {
        let app = application();
        let tip = Point3::new(0.0, -150.0, -5.0);
        let refused = |divots: [&str; 2]| divot_run(&app, tip, divots).unwrap_err();
        let e = refused(["hole_2mm", "hole_9mm"]);
        assert!(e.contains("no divot \"hole_9mm\""), "{e}");
        let e = refused(["hole_2mm", "hole_3mm"]);
        assert!(e.contains("too close"), "{e}");
        let e = divot_capture(
            &app,
            "calibrator",
            "pointer_80",
            None,
            ["hole_2mm", "hole_5mm"],
            DivotCaptureConfig::default(),
        )
        .unwrap_err();
        assert!(e.contains("no tip yet"), "{e}");

        // The pointer moves in the first divot: never ready, refused at the end of the window.
        let mut run = divot_run(&app, tip, ["hole_2mm", "hole_5mm"]).unwrap();
        for i in 0..40 {
            let mut poses = touching(&app, "hole_2mm", 1.0, &tip, i);
            poses[1].1.translation.vector.x += if i % 2 == 0 { 1.0 } else { -1.0 };
            run.offer_poses(&poses, i as i64 * S / 30);
        }
        assert_eq!(run.status().phase, StepPhase::Collecting);
        assert!(run.tick(61 * S));
        let StepPhase::Failed(reason) = run.status().phase else {
            panic!("expected a refusal");
        };
        // Its last still frames are older than the wait: lost, with what was missing.
        assert_eq!(reason.cause, FailureCause::Lost);
        assert!(reason.detail.contains("pointer moved"), "{reason}");
        assert!(
            reason.detail.contains("\"hole_5mm\": 0 of 30 samples"),
            "{reason}"
        );

        // Nothing seen together: refused after the wait.
        let mut run = divot_run(&app, tip, ["hole_2mm", "hole_5mm"]).unwrap();
        let only_body = touching(&app, "hole_2mm", 1.0, &tip, 0)[..1].to_vec();
        assert!(!run.offer_poses(&only_body, S));
        assert!(!run.tick(9 * S));
        assert!(run.tick(11 * S));
        let StepPhase::Failed(reason) = run.status().phase else {
            panic!("expected a refusal");
        };
        assert_eq!(reason.cause, FailureCause::Lost);
        assert!(reason.detail.contains("not tracked together"), "{reason}");
    }

    /// A flat plate of three 40 mm markers 70 mm apart, as a static reference of its own.
    fn plate() -> RigidBody {
        let marker = |k: u32| surgnav_config::Marker {
            name: format!("plate_{k}"),
            family: surgnav_config::MarkerFamily::Aruco { bits: 4, count: 50 },
            id: 20 + k,
            edge_mm: 40.0,
        };
        RigidBody {
            name: "plate".into(),
            kind: BodyKind::StaticReference {
                body_from_divot: Some(Isometry3::identity()),
                cylinder: None,
            },
            tracking: TrackingPolicy::Hold,
            markers: (0..3)
                .map(|k| surgnav_config::BodyMarker {
                    marker: marker(k),
                    body_from_marker: Isometry3::translation(70.0 * (f64::from(k) - 1.0), 0.0, 0.0),
                })
                .collect(),
        }
    }

    #[test]
    fn a_rendered_plate_printed_one_percent_large_is_estimated_within_a_fifth_of_a_percent() {
        use surgnav_sim::motion::{HeadMotion, Motion};
        use surgnav_sim::{RenderSettings, Scene, SceneBody, SceneMarker, SimSettings, Simulator};
        const PRINT_SCALE: f64 = 1.01;
        /// The target for the estimated scale: within 0.2 % of the truth.
        const TARGET: f64 = 0.002;
        let plate = plate();
        let app = Application {
            markers: plate.markers.iter().map(|m| m.marker.clone()).collect(),
            bodies: vec![plate.clone()],
            tools: Vec::new(),
            ..application()
        };
        // Facing the camera (marker z towards it), tilted 20°, 420 mm away.
        let hmd_from_plate = Isometry3::from_parts(
            nalgebra::Translation3::new(0.0, 0.0, 420.0),
            nalgebra::UnitQuaternion::from_euler_angles(std::f64::consts::PI + 0.35, 0.2, 0.0),
        );
        let scene = Scene {
            head: HeadMotion {
                eye_mm: Point3::origin(),
                target_mm: Point3::new(0.0, 0.0, 420.0),
                sway_mm: 10.0,
                look_deg: 1.0,
                tremor_deg: 0.0,
                phases: [0.3; 12],
            },
            bodies: vec![SceneBody {
                name: "plate".into(),
                markers: plate
                    .markers
                    .iter()
                    .map(|m| SceneMarker {
                        name: m.marker.name.clone(),
                        family: m.marker.family,
                        id: m.marker.id,
                        // The print: every marker of the plate 1 % large, centres as built.
                        edge_mm: m.marker.edge_mm * PRINT_SCALE,
                        body_from_marker: m.body_from_marker,
                    })
                    .collect(),
                motion: Motion::Static(hmd_from_plate),
                tip_in_body_mm: None,
            }],
            background_z_mm: 900.0,
            background_seed: 3,
            hmd_from_image: None,
            dictionaries: Vec::new(),
        };
        let intrinsics = surgnav_core::camera::Intrinsics::new(
            800,
            600,
            [700.0, 700.0],
            [399.5, 299.5],
            surgnav_core::camera::Distortion::None,
        )
        .unwrap();
        let sim = Simulator::new(
            scene,
            intrinsics,
            SimSettings {
                seed: 3,
                frames: 12,
                fps: 30.0,
                start_time_ns: 0,
                render: RenderSettings {
                    supersample: 2,
                    noise_sigma: 1.0,
                    ..RenderSettings::default()
                },
                errors: surgnav_sim::HeadsetErrors::default(),
            },
        )
        .unwrap();
        let mut run = PrintScaleRun::new(
            "scale-r".into(),
            "hl2-a",
            "default",
            &app,
            &plate,
            12,
            TrackerOptions::default(),
        )
        .unwrap();
        for frame in sim.frames() {
            let img = &frame.image;
            let view = surgnav_vision::GrayImageView::new(
                img.width,
                img.height,
                img.width as usize,
                &img.data,
            )
            .unwrap();
            let measured = run
                .tracker()
                .unwrap()
                .process(
                    &view,
                    &frame.reported_intrinsics,
                    frame.capture_time_ns,
                    Some(&frame.reported_hmd_from_camera),
                )
                .unwrap();
            run.offer(&measured);
        }
        let status = run.status();
        assert_eq!(status.phase, StepPhase::Pending, "{status:?}");
        let result = status.result.unwrap();
        assert!(
            (result.scale / PRINT_SCALE - 1.0).abs() < TARGET,
            "estimated {} for a print of {PRINT_SCALE}",
            result.scale
        );
        assert!(result.warning);
        assert_eq!(result.markers.len(), 3);
    }
}
