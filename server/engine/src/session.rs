//! One navigation session's state: calibrations and captures in progress,
//! what they established, and the registration. Pure: fed with each
//! headset's raw (unsmoothed) body measurements and the time, it never
//! reads a clock or a socket, so it is tested without either.
//!
//! **Invariant:** a refused or failed step leaves what is in force as it
//! was; nothing is replaced except by a result that passed its checks.
//!
//! Frames: every headset measures in its own world (`hmd_from_body`). What
//! a session keeps is device-independent, so it applies to every headset:
//! tool tips in their tool body's frame, landmark captures and the
//! registration in the patient reference body's frame
//! (`reference_from_image`). Time: `now_ns` is the server's clock (it reads
//! like Unix time); capture windows are measured on the capturing headset's
//! own frame timestamps.

use std::collections::BTreeMap;
use std::sync::Arc;

use nalgebra::{Isometry3, Point3, Unit, UnitQuaternion, Vector3};
use surgnav_config::{Application, BodyKind, Shaft, Tip, TipCalibration};
use surgnav_core::calibration::averaging::{StillnessLimits, ToolTipCalibration};
use surgnav_core::calibration::calibrator::{CalibratorSample, calibrate_with_calibrator};
use surgnav_core::calibration::marker_to_marker::{
    MarkerToMarkerSample, calibrate_marker_to_marker,
};
use surgnav_core::calibration::pivot::PivotConfig;
use surgnav_core::calibration::reference_pivot::{
    PivotCapture, ReferenceRule, calibrate_pivot_preferring_reference,
};
use surgnav_core::calibration::spin::{SpinConfig, calibrate_spin};
use surgnav_core::geometry::{isometry_is_finite, rotation_angle_between_deg};
use surgnav_core::manual::{Adjustment, AdjustmentFrame, ManualPositioning};
use surgnav_core::registration::capture::{CaptureConfig, CaptureSelection, capture_landmark};
use surgnav_core::registration::fle_model::{
    CaptureFle, SharedErrorSources, TipFrameUncertainty, capture_fle, session_fle_model,
};
use surgnav_core::registration::paired_point::{
    RegistrationConfig, register_paired_points, register_paired_points_with_fle,
};
use surgnav_core::registration::surface::{
    LandmarkPairs, SurfaceConfig, SurfaceMesh, register_surface_with_landmarks,
};

use crate::lifecycle::Lifecycle;
use crate::tip::body_from_tip;
use surgnav_core::session::{
    ActiveRegistration, CalibrationRecord, CaseRecord, FailureCause, LandmarkRecord, Method, Nudge,
    Outcome, PlannedPointList, PointResidualRecord, RegistrationRecord, SESSION_FILE_SCHEMA,
    SessionRecord, StepFailure, StepKind, StepStatus, SurfaceFitRecord, TargetRecord, TraceRecord,
    TraceRefusals, VerificationRecord, pose_to_row_major, vector_to_array,
};

/// A unit shaft direction (tool body frame).
type Shaft3 = Unit<Vector3<f64>>;

/// Thresholds of a session's steps.
#[derive(Debug, Clone, Copy)]
pub struct SessionConfig {
    /// A step fails when the bodies it needs are not seen for this long
    /// (before it starts capturing, or during its window).
    pub wait_timeout_s: f64,
    /// A verified tool tip further than this from its landmark is flagged.
    pub verification_tolerance_mm: f64,
    pub pivot: PivotConfig,
    /// When a pivot is solved relative to a reference body seen with the tool (its head-pose
    /// errors cancel) rather than in the headset's world.
    pub pivot_reference: ReferenceRule,
    pub spin: SpinConfig,
    pub stillness: StillnessLimits,
    pub capture: CaptureConfig,
    pub registration: RegistrationConfig,
    /// Standard uncertainty of the headset camera's intrinsics, shared by every frame of a
    /// session: it moves all landmark captures alike, which FRE cannot see, so the predicted
    /// TRE carries it (with each capture's own noise; `surgnav_core::registration::fle_model`).
    pub intrinsics_uncertainty: IntrinsicsUncertainty,
    /// A restored registration older than this is not resumed, s (`None`: no limit).
    pub registration_expiry_s: Option<f64>,
    /// What a skin trace takes as a point.
    pub trace: TraceConfig,
    /// The surface match's thresholds.
    pub surface: SurfaceConfig,
}

/// The gates a skin trace puts on each frame (see [`StepKind::Trace`]). No stillness is asked:
/// the tip glides, and each frame's tip position is a point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TraceConfig {
    /// A point closer than this to the last one taken is skipped (mm). Default 2 mm: spreads
    /// the points over the skin instead of piling them where the tip lingers.
    pub min_spacing_mm: f64,
    /// A frame whose tip moved faster than this since the previous frame is skipped (mm/s).
    /// Default 250 mm/s: a hand tracing skin moves 20–100 mm/s; faster is a jump, a lift or a
    /// blurred frame, and the tool and reference are then seen at a time-skewed pose.
    pub max_speed_mm_s: f64,
    /// A frame whose tip position uncertainty (RMS from the two poses' covariances, when the
    /// frame carries them) exceeds this is skipped (mm). Default 1.0 mm: a grazing or distant
    /// view of either marker.
    pub max_tip_sigma_mm: f64,
    /// Fewest points a trace must take to succeed. Default 30 (the surface match's minimum).
    pub min_points: usize,
    /// A trace ends after this long unless finished earlier (s). Default 60 s.
    pub default_duration_s: f64,
}

impl Default for TraceConfig {
    fn default() -> Self {
        Self {
            min_spacing_mm: 2.0,
            max_speed_mm_s: 250.0,
            max_tip_sigma_mm: 1.0,
            min_points: 30,
            default_duration_s: 60.0,
        }
    }
}

/// [`RegistrationRecord::tre_model`] of a surface registration: first-order propagation of the
/// surface fit's residuals through its conditioning, a lower bound (see
/// `surgnav_core::registration::surface`).
pub const SURFACE_TRE_MODEL: &str = "surface fit, first order (lower bound)";

/// The per-axis error of a landmark capture for fitting it with a surface: the paired-point
/// estimated FLE (RMS in 3D) over √3, not below 0.15 mm (a sub-noise FRE from few points must
/// not let the landmarks outweigh the skin).
pub fn landmark_sigma_mm(estimated_fle_mm: f64) -> f64 {
    let per_axis = estimated_fle_mm / 3f64.sqrt();
    if per_axis.is_finite() {
        per_axis.max(0.15)
    } else {
        0.15
    }
}

/// A registration kept a day is not resumed by default: register again.
pub const DEFAULT_REGISTRATION_EXPIRY_S: f64 = 24.0 * 3600.0;

/// See [`SessionConfig::intrinsics_uncertainty`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IntrinsicsUncertainty {
    /// Of the focal length, relative (0.003 = 0.3 %).
    pub focal_relative: f64,
    /// Of each principal-point coordinate, px.
    pub principal_point_px: f64,
}

impl Default for IntrinsicsUncertainty {
    /// 0.3 % and 1 px: a factory or ChArUco calibration of a headset camera (the simulator's
    /// factory-calibration error model; a ChArUco calibration through `surgnav
    /// camera-calibration` reports its own, typically smaller).
    fn default() -> Self {
        Self {
            focal_relative: 0.003,
            principal_point_px: 1.0,
        }
    }
}

impl Default for SessionConfig {
    fn default() -> Self {
        Self {
            wait_timeout_s: 30.0,
            verification_tolerance_mm: 2.0,
            pivot: PivotConfig::default(),
            pivot_reference: ReferenceRule::default(),
            spin: SpinConfig::default(),
            stillness: StillnessLimits::default(),
            capture: CaptureConfig::default(),
            registration: RegistrationConfig::default(),
            intrinsics_uncertainty: IntrinsicsUncertainty::default(),
            registration_expiry_s: Some(DEFAULT_REGISTRATION_EXPIRY_S),
            trace: TraceConfig::default(),
            surface: SurfaceConfig::default(),
        }
    }
}

pub use crate::error::{ErrorClass, Named, SessionError};

/// One headset frame's raw measurements.
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    pub device_id: &'a str,
    /// The frame's capture time on the headset's clock.
    pub capture_time_ns: i64,
    /// Bodies measured in this frame: `(body, hmd_from_body)`, unsmoothed.
    pub bodies: &'a [(String, Isometry3<f64>)],
    /// The same frame's camera-frame measurements with their covariances, and the pinhole
    /// they were solved with: what a landmark capture's error model is made of. `None`: the
    /// captures made from this frame have no error model (the TRE is then predicted from
    /// FRE).
    pub camera: Option<CameraObservation<'a>>,
}

/// See [`Observation::camera`].
#[derive(Debug, Clone, Copy)]
pub struct CameraObservation<'a> {
    pub pinhole: surgnav_vision::pose::Pinhole,
    /// Only bodies also in [`Observation::bodies`] are used.
    pub bodies: &'a [surgnav_vision::BodyMeasurement],
}

/// What the headsets' pipelines apply: device-independent, versioned.
#[derive(Debug, Clone, PartialEq)]
pub struct Navigation {
    /// Increases whenever a tool tip or the registration changes.
    pub version: u64,
    /// Tip frame on the tool body, per tool with a known tip.
    pub body_from_tip: BTreeMap<String, Isometry3<f64>>,
    /// `(reference body, reference_from_image)` once a registration is in force.
    pub registration: Option<(String, Isometry3<f64>)>,
    /// Accepted print scale per marker (printed / configured size): the tracker uses the
    /// configured edge times it.
    pub marker_scale: BTreeMap<String, f64>,
}

/// What a step collects, with what its computation needs fixed at the start: a tool
/// calibration's samples are of its own method's kind by construction, and every result is
/// computed from its collection alone.
#[derive(Debug, Clone)]
enum Collection {
    Tool(ToolSamples),
    Tip(TipSamples),
    Trace(TraceSamples),
}

/// A skin trace's points: the tip in the patient reference's frame, one per frame that passed
/// the gates of [`TraceConfig`].
#[derive(Debug, Clone)]
struct TraceSamples {
    reference_body: String,
    tip_in_tool_mm: Point3<f64>,
    tip_calibration_id: Option<String>,
    points_mm: Vec<Point3<f64>>,
    /// The previous frame's tip and capture time (for the speed gate), taken or not.
    previous: Option<(Point3<f64>, i64)>,
    refused: TraceRefusals,
}

impl TraceSamples {
    /// Takes the frame's tip as a point when it passes the gates; counts the reason otherwise.
    fn offer(
        &mut self,
        tip_mm: Point3<f64>,
        capture_time_ns: i64,
        tip_sigma_mm: Option<f64>,
        config: &TraceConfig,
    ) {
        let previous = self.previous.replace((tip_mm, capture_time_ns));
        if let Some((before, t_ns)) = previous {
            let dt_s = capture_time_ns.saturating_sub(t_ns) as f64 * 1e-9;
            if dt_s > 0.0 && (tip_mm - before).norm() / dt_s > config.max_speed_mm_s {
                self.refused.too_fast += 1;
                return;
            }
        }
        if tip_sigma_mm.is_some_and(|s| s.is_nan() || s > config.max_tip_sigma_mm) {
            self.refused.uncertain += 1;
            return;
        }
        if self
            .points_mm
            .last()
            .is_some_and(|last| (tip_mm - last).norm() < config.min_spacing_mm)
        {
            self.refused.too_close += 1;
            return;
        }
        self.points_mm.push(tip_mm);
    }
}

/// A tool calibration's samples, one variant per method.
#[derive(Debug, Clone)]
enum ToolSamples {
    /// A pivot: `hmd_from_tool`, and `reference_from_tool` per candidate reference seen in the
    /// same frame.
    Pivot(PivotCapture),
    /// A spin about the tip in force: `hmd_from_tool`.
    Spin {
        tip_in_tool_mm: Vector3<f64>,
        hmd_from_tool: Vec<Isometry3<f64>>,
    },
    /// The tip held in a calibrator hole: `(hmd_from_tool, hmd_from_calibrator)`.
    Calibrator {
        calibrator_body: String,
        calibrator_from_hole: Isometry3<f64>,
        pairs: Vec<(Isometry3<f64>, Isometry3<f64>)>,
    },
    /// The tool's cylinder in the static reference's: `(hmd_from_tool, hmd_from_reference)`.
    MarkerToMarker {
        reference_body: String,
        reference_from_cylinder: Isometry3<f64>,
        pairs: Vec<(Isometry3<f64>, Isometry3<f64>)>,
    },
}

impl ToolSamples {
    fn method(&self) -> Method {
        match self {
            ToolSamples::Pivot(_) => Method::Pivot,
            ToolSamples::Spin { .. } => Method::Spin,
            ToolSamples::Calibrator { .. } => Method::Calibrator,
            ToolSamples::MarkerToMarker { .. } => Method::MarkerToMarker,
        }
    }
}

/// A landmark capture's or a verification's samples: the tip in the patient reference's frame.
#[derive(Debug, Clone)]
struct TipSamples {
    landmark_id: String,
    /// A verification against the registration in force, not a capture for one.
    verification: bool,
    reference_body: String,
    /// The tip on the tool body, fixed at the start, and the calibration it came from (`None`:
    /// the design tip).
    tip_in_tool_mm: Point3<f64>,
    tip_calibration_id: Option<String>,
    tip_in_reference_mm: Vec<Point3<f64>>,
    /// Each frame's share of the capture's localisation error, from the frames that came with
    /// [`Observation::camera`].
    fle_frames: Vec<TipFrameUncertainty>,
}

impl Collection {
    fn len(&self) -> usize {
        match self {
            Collection::Tool(ToolSamples::Pivot(c)) => c.world_from_tool.len(),
            Collection::Tool(ToolSamples::Spin { hmd_from_tool, .. }) => hmd_from_tool.len(),
            Collection::Tool(
                ToolSamples::Calibrator { pairs, .. } | ToolSamples::MarkerToMarker { pairs, .. },
            ) => pairs.len(),
            Collection::Tip(tip) => tip.tip_in_reference_mm.len(),
            Collection::Trace(trace) => trace.points_mm.len(),
        }
    }

    /// The second body the step needs in the same frame as the tool, if any.
    fn other_body(&self) -> Option<&str> {
        match self {
            Collection::Tool(ToolSamples::Pivot(_) | ToolSamples::Spin { .. }) => None,
            Collection::Tool(
                ToolSamples::Calibrator {
                    calibrator_body: body,
                    ..
                }
                | ToolSamples::MarkerToMarker {
                    reference_body: body,
                    ..
                },
            )
            | Collection::Tip(TipSamples {
                reference_body: body,
                ..
            })
            | Collection::Trace(TraceSamples {
                reference_body: body,
                ..
            }) => Some(body),
        }
    }
}

#[derive(Debug, Clone)]
struct Step {
    life: Lifecycle<Outcome>,
    /// Progress as reported; its phase and outcome are the lifecycle's.
    progress: StepStatus,
    tool_body: String,
    collection: Collection,
    started_ns: i64,
    first_capture_ns: Option<i64>,
    last_sample_ns: i64,
    first_rotation: Option<UnitQuaternion<f64>>,
}

impl Step {
    fn status(&self) -> StepStatus {
        StepStatus {
            phase: self.life.phase().clone(),
            outcome: self.life.result().cloned(),
            ..self.progress.clone()
        }
    }

    fn is_open(&self) -> bool {
        self.life.phase().is_open()
    }
}

/// How a step is run.
#[derive(Debug, Clone, Default)]
pub struct StepOptions {
    /// Collecting window; `None` uses the application's.
    pub duration_s: Option<f64>,
    /// Collect only from this headset; `None`: from the first that sees what the step needs.
    pub device_id: Option<String>,
    /// Hold the result in `Pending` for an accept; otherwise it is accepted as soon as it
    /// passed its checks.
    pub review: bool,
}

/// A session's state; see the module documentation.
#[derive(Debug)]
pub struct NavigationSession {
    session_id: String,
    application: Arc<Application>,
    config: SessionConfig,
    record: SessionRecord,
    pending: Option<RegistrationRecord>,
    manual: Option<ManualPositioning>,
    steps: BTreeMap<String, Step>,
    /// Step ids in start order (to forget the oldest finished ones).
    step_order: Vec<String>,
    next_id: u64,
    version: u64,
    /// Restored from its file and not yet resumed by the operator: nothing of the record is in
    /// force (no calibrated tips, no registration, no print scale) and nothing changes.
    held: bool,
    /// Step results kept so far (see [`NavigationSession::results_kept`]).
    results_kept: u64,
}

/// What the operator resumed.
#[derive(Debug, Clone, PartialEq)]
pub struct Resumed {
    pub case_id: String,
    /// When the registration now in force was accepted (`None`: none is).
    pub registration_accepted_unix_ms: Option<u64>,
    pub calibrations: usize,
    pub landmarks: usize,
}

impl std::fmt::Display for Resumed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "resumed case {:?}", self.case_id)?;
        match self.registration_accepted_unix_ms {
            Some(ms) => write!(f, ", registration accepted at {ms} (unix ms)")?,
            None => write!(f, ", no registration")?,
        }
        write!(
            f,
            ", {} tool calibrations, {} landmark captures",
            self.calibrations, self.landmarks
        )
    }
}

/// Finished steps kept for their results.
const FINISHED_STEPS_KEPT: usize = 64;

impl NavigationSession {
    pub fn new(session_id: &str, application: Arc<Application>, config: SessionConfig) -> Self {
        let record = SessionRecord::empty(session_id, &application.name);
        Self {
            session_id: session_id.to_owned(),
            application,
            config,
            record,
            pending: None,
            manual: None,
            steps: BTreeMap::new(),
            step_order: Vec::new(),
            next_id: 1,
            version: 1,
            held: false,
            results_kept: 0,
        }
    }

    /// Whether the session was restored from its file and waits for the operator to resume it.
    pub fn is_held(&self) -> bool {
        self.held
    }

    /// The case the session belongs to.
    pub fn case(&self) -> Option<&CaseRecord> {
        self.record.case.as_ref()
    }

    /// Refuses a change while the session is held.
    fn in_force(&self) -> Result<(), SessionError> {
        if self.held {
            return Err(SessionError::NotResumed {
                case_id: self.record.case.as_ref().map(|c| c.case_id.clone()),
            });
        }
        Ok(())
    }

    /// Starts a new case: what the session held or had in force is dropped (returned, for the
    /// caller to archive) and the session starts empty for `case`. Refused while a step runs.
    pub fn start_case(&mut self, case: CaseRecord) -> Result<SessionRecord, SessionError> {
        if case.case_id.trim().is_empty() {
            return Err(SessionError::field("case_id", "missing (name the case)"));
        }
        let running: Vec<String> = self.active_steps().into_iter().map(|s| s.step_id).collect();
        if !running.is_empty() {
            return Err(SessionError::StepsRunning { step_ids: running });
        }
        let mut record = SessionRecord::empty(&self.session_id, &self.application.name);
        record.case = Some(case);
        let previous = std::mem::replace(&mut self.record, record);
        self.pending = None;
        self.manual = None;
        self.held = false;
        self.version += 1;
        Ok(previous)
    }

    /// Puts a held session back in force for the case it belongs to: refused for another case,
    /// and when its registration is older than the configured expiry (or of unknown age).
    pub fn resume(&mut self, case_id: &str, now_unix_ms: u64) -> Result<Resumed, SessionError> {
        if !self.held {
            return Err(SessionError::NothingToResume);
        }
        let kept = self.record.case.as_ref().map(|c| c.case_id.clone());
        if kept.as_deref() != Some(case_id) {
            return Err(SessionError::WrongCase {
                kept,
                given: case_id.to_owned(),
            });
        }
        let accepted = self
            .record
            .registration
            .as_ref()
            .map(|a| a.accepted_unix_ms);
        if let (Some(accepted_unix_ms), Some(expiry_s)) =
            (accepted, self.config.registration_expiry_s)
        {
            let age_s = now_unix_ms.saturating_sub(accepted_unix_ms) as f64 / 1000.0;
            if accepted_unix_ms == 0 || age_s > expiry_s {
                return Err(SessionError::RegistrationExpired {
                    accepted_unix_ms,
                    expiry_s,
                });
            }
        }
        self.held = false;
        self.version += 1;
        Ok(Resumed {
            case_id: case_id.to_owned(),
            registration_accepted_unix_ms: accepted,
            calibrations: self.record.calibrations.len(),
            landmarks: self.record.landmarks.len(),
        })
    }

    /// The gates a calibration of its method passed when it was accepted, on the figures the
    /// record keeps: samples, residual, rotation range or spin, spread.
    fn recheck_calibration(&self, c: &CalibrationRecord) -> Result<(), String> {
        let figures = [
            c.rms_residual_mm,
            c.angular_spread_deg,
            c.rotation_range_deg,
        ];
        if !figures.iter().all(|v| v.is_finite() && *v >= 0.0) {
            return Err(
                "its residual, spread or rotation range is not a finite, non-negative number"
                    .into(),
            );
        }
        let samples = c.samples_used as usize;
        let (min_samples, checks): (usize, Vec<(bool, String)>) = match c.method {
            Method::Pivot => {
                let g = &self.config.pivot;
                (
                    g.min_samples,
                    vec![
                        (
                            c.rms_residual_mm <= g.max_rms_residual_mm,
                            format!(
                                "RMS residual {:.3} mm > {} mm",
                                c.rms_residual_mm, g.max_rms_residual_mm
                            ),
                        ),
                        (
                            c.rotation_range_deg >= g.min_rotation_range_deg,
                            format!(
                                "rotation range {:.1}° < {}°",
                                c.rotation_range_deg, g.min_rotation_range_deg
                            ),
                        ),
                    ],
                )
            }
            Method::Spin => {
                let g = &self.config.spin;
                (
                    g.min_samples,
                    vec![
                        (
                            c.rotation_range_deg >= g.min_spin_range_deg,
                            format!(
                                "spin range {:.1}° < {}°",
                                c.rotation_range_deg, g.min_spin_range_deg
                            ),
                        ),
                        (
                            c.angular_spread_deg <= g.max_off_axis_rms_deg,
                            format!(
                                "off-axis RMS {:.2}° > {}°",
                                c.angular_spread_deg, g.max_off_axis_rms_deg
                            ),
                        ),
                    ],
                )
            }
            Method::Calibrator | Method::MarkerToMarker => {
                let g = &self.config.stillness;
                (
                    g.min_samples,
                    vec![
                        (
                            c.rms_residual_mm <= g.max_translation_rms_mm,
                            format!(
                                "spread {:.3} mm > {} mm",
                                c.rms_residual_mm, g.max_translation_rms_mm
                            ),
                        ),
                        (
                            c.angular_spread_deg <= g.max_angular_rms_deg,
                            format!(
                                "angular spread {:.2}° > {}°",
                                c.angular_spread_deg, g.max_angular_rms_deg
                            ),
                        ),
                    ],
                )
            }
        };
        let mut failed: Vec<String> = checks
            .into_iter()
            .filter(|(ok, _)| !ok)
            .map(|(_, why)| why)
            .collect();
        if samples < min_samples {
            failed.insert(0, format!("{samples} samples < {min_samples}"));
        }
        if failed.is_empty() {
            Ok(())
        } else {
            Err(format!(
                "the {} calibration {} fails the gates it must pass to be accepted: {}",
                c.method.name(),
                c.calibration_id,
                failed.join("; ")
            ))
        }
    }

    /// The capture gates on the figures a landmark record keeps: enough samples kept (the
    /// window's minimum, or the fraction of it an outlier-trimmed capture may keep) and a
    /// spread within the limit.
    fn recheck_landmark(&self, l: &LandmarkRecord) -> Result<(), String> {
        let g = &self.config.capture;
        let min_kept = ((g.min_samples as f64) * g.min_kept_fraction.clamp(0.0, 1.0)).ceil() as u32;
        let min_samples = if l.selection.is_some() {
            min_kept
        } else {
            g.min_samples as u32
        };
        if !(l.spread_mm.is_finite() && l.spread_mm >= 0.0) {
            return Err("its spread is not a finite, non-negative number".into());
        }
        if l.samples < min_samples.max(1) {
            return Err(format!(
                "{} samples < {}, the capture gate",
                l.samples,
                min_samples.max(1)
            ));
        }
        if l.spread_mm > g.max_spread_rms_mm {
            return Err(format!(
                "spread {:.3} mm > {} mm, the capture gate",
                l.spread_mm, g.max_spread_rms_mm
            ));
        }
        Ok(())
    }

    pub fn session_id(&self) -> &str {
        &self.session_id
    }

    pub fn config(&self) -> &SessionConfig {
        &self.config
    }

    /// What the session keeps (for saving).
    pub fn record(&self) -> &SessionRecord {
        &self.record
    }

    /// The registration computed but not yet accepted or rejected.
    pub fn pending_registration(&self) -> Option<&RegistrationRecord> {
        self.pending.as_ref()
    }

    /// Replaces what the session keeps with a saved record, after checking it against this
    /// application (`application_digest`: the digest of its files now; a record of a case
    /// started with other files is refused, naming what changed). The restored session is
    /// held, not in force, until the operator resumes it for its case. On error nothing
    /// changes.
    pub fn restore(
        &mut self,
        record: SessionRecord,
        application_digest: &BTreeMap<String, String>,
    ) -> Result<(), SessionError> {
        let invalid = |reason: String| SessionError::BadSessionFile { reason };
        if record.schema != SESSION_FILE_SCHEMA {
            return Err(invalid(format!(
                "schema {} is not supported (this server reads schema {SESSION_FILE_SCHEMA})",
                record.schema
            )));
        }
        if record.application_name != self.application.name {
            return Err(invalid(format!(
                "it belongs to application {:?}, this server runs {:?}",
                record.application_name, self.application.name
            )));
        }
        if let Some(case) = &record.case {
            let changes = case.changes(application_digest);
            if !changes.is_empty() {
                return Err(invalid(format!(
                    "the application changed since case {:?} started ({}); what the case established does not apply to it",
                    case.case_id,
                    changes.join("; ")
                )));
            }
        }
        for (tool_id, calibration) in &record.calibrations {
            if self.application.tool(tool_id).is_none() || calibration.tool_id != *tool_id {
                return Err(invalid(format!(
                    "calibrations.{tool_id}: no such tool in this application"
                )));
            }
            let tip = calibration.tip_offset();
            let shaft_ok = calibration
                .shaft_direction
                .is_none_or(|d| Vector3::from(d).norm() > 0.5 && d.iter().all(|v| v.is_finite()));
            if !tip.iter().all(|v| v.is_finite()) || !shaft_ok {
                return Err(invalid(format!(
                    "calibrations.{tool_id}: tip or shaft is not a finite vector"
                )));
            }
        }
        // What was accepted must still pass the gates it passed when accepted (a file edited by
        // hand, or a server whose gates were tightened since, must not put it in force).
        for (tool_id, calibration) in &record.calibrations {
            self.recheck_calibration(calibration)
                .map_err(|reason| invalid(format!("calibrations.{tool_id}: {reason}")))?;
        }
        for (i, landmark) in record.landmarks.iter().enumerate() {
            self.recheck_landmark(landmark).map_err(|reason| {
                invalid(format!(
                    "landmarks[{i}] ({}): {reason}",
                    landmark.landmark_id
                ))
            })?;
        }
        for list in &record.planned_points {
            if let Some(point) = list
                .points
                .iter()
                .find(|p| !p.position_image_mm.iter().all(|v| v.is_finite()))
            {
                return Err(invalid(format!(
                    "planned_points.{}: point {:?} is not a finite position",
                    list.proposal_id, point.name
                )));
            }
        }
        for (i, verification) in record.verifications.iter().enumerate() {
            recheck_verification(verification)
                .map_err(|reason| invalid(format!("verifications[{i}]: {reason}")))?;
        }
        if let Some(active) = &record.registration {
            recheck_registration(&active.registration)
                .map_err(|reason| invalid(format!("registration: {reason}")))?;
        }
        for (i, landmark) in record.landmarks.iter().enumerate() {
            if self.application.landmark(&landmark.landmark_id).is_none() {
                return Err(invalid(format!(
                    "landmarks[{i}]: no landmark {:?} in this application",
                    landmark.landmark_id
                )));
            }
            if !landmark.tip_in_reference_mm.iter().all(|v| v.is_finite()) {
                return Err(invalid(format!("landmarks[{i}]: position is not finite")));
            }
        }
        let manual = match &record.registration {
            None => None,
            Some(active) => {
                if self
                    .application
                    .body(&active.registration.reference_body)
                    .is_none()
                {
                    return Err(invalid(format!(
                        "registration: no reference body {:?} in this application",
                        active.registration.reference_body
                    )));
                }
                let mut poses = Vec::with_capacity(active.undo.len() + 1);
                for (i, m) in active.undo.iter().enumerate() {
                    poses.push(
                        surgnav_core::geometry::rigid_from_row_major(m)
                            .map_err(|e| invalid(format!("registration.undo[{i}]: {e}")))?,
                    );
                }
                poses.push(
                    surgnav_core::geometry::rigid_from_row_major(&active.reference_from_image)
                        .map_err(|e| invalid(format!("registration.reference_from_image: {e}")))?,
                );
                active.registration.pose().map_err(invalid)?;
                let mut manual = ManualPositioning::new(poses[0]);
                for pose in &poses[1..] {
                    manual
                        .set(*pose)
                        .map_err(|e| invalid(format!("registration: {e}")))?;
                }
                Some(manual)
            }
        };
        self.next_id = self.next_id.max(next_free_id(&record));
        self.record = SessionRecord {
            session_id: self.session_id.clone(),
            ..record
        };
        self.manual = manual;
        self.pending = None;
        self.held = true;
        self.version += 1;
        Ok(())
    }

    /// What the headsets' pipelines apply: while the session is held, only what the
    /// application itself defines (design tips), no registration and no print scale.
    pub fn navigation(&self) -> Navigation {
        if self.held {
            return Navigation {
                version: self.version,
                body_from_tip: self
                    .application
                    .tools
                    .iter()
                    .filter_map(|tool| {
                        let (tip, shaft) = self.design_tip_and_shaft(&tool.name)?;
                        Some((tool.name.clone(), body_from_tip(tip, shaft.as_ref())))
                    })
                    .collect(),
                registration: None,
                marker_scale: BTreeMap::new(),
            };
        }
        let body_from_tip = self
            .application
            .tools
            .iter()
            .filter_map(|tool| {
                let (tip, shaft) = self.tip_and_shaft(&tool.name)?;
                Some((tool.name.clone(), body_from_tip(tip, shaft.as_ref())))
            })
            .collect();
        let registration = self
            .record
            .registration
            .as_ref()
            .zip(self.manual.as_ref())
            .map(|(active, manual)| {
                (
                    active.registration.reference_body.clone(),
                    manual.reference_from_image(),
                )
            });
        Navigation {
            version: self.version,
            body_from_tip,
            registration,
            marker_scale: self
                .record
                .print_scale
                .iter()
                .map(|(marker, r)| (marker.clone(), r.scale))
                .collect(),
        }
    }

    pub fn version(&self) -> u64 {
        self.version
    }

    /// Starts a step whose result is accepted as soon as it passed its checks; it captures
    /// from the first headset that sees what it needs (or only from `device_id`, when given).
    pub fn start(
        &mut self,
        kind: StepKind,
        duration_s: Option<f64>,
        device_id: Option<&str>,
        now_ns: i64,
    ) -> Result<StepStatus, SessionError> {
        let options = StepOptions {
            duration_s,
            device_id: device_id.map(str::to_owned),
            review: false,
        };
        self.start_with(kind, options, now_ns)
    }

    /// Starts a step (see [`StepOptions`]).
    pub fn start_with(
        &mut self,
        kind: StepKind,
        options: StepOptions,
        now_ns: i64,
    ) -> Result<StepStatus, SessionError> {
        self.in_force()?;
        let tool_id = kind.tool_id().to_owned();
        let tool = self.application.tool(&tool_id).ok_or_else(|| {
            SessionError::unknown(
                Named::Tool,
                &tool_id,
                self.application.tools.iter().map(|t| &t.name),
            )
        })?;
        let tool_body = tool.body.clone();
        if let Some(busy) = self
            .steps
            .values()
            .find(|s| s.is_open() && s.progress.kind.tool_id() == tool_id)
        {
            return Err(SessionError::ToolBusy {
                tool_id,
                step_id: busy.progress.step_id.clone(),
                what: describe(&busy.progress.kind),
            });
        }
        if let Some(d) = options.duration_s {
            if !(d.is_finite() && d > 0.0 && d <= 600.0) {
                return Err(SessionError::field(
                    "duration_s",
                    format!("{d} must be between 0 and 600 s (0 uses the application's)"),
                ));
            }
        }
        let capture = &self.application.capture;
        let (default_s, collection, prefix) = match &kind {
            StepKind::Calibration { method, hole, .. } => {
                let (default_s, samples) = self.calibration_needs(&tool_id, *method, hole)?;
                (default_s, Collection::Tool(samples), "cal")
            }
            StepKind::Landmark { landmark_id, .. } | StepKind::Verification { landmark_id, .. } => {
                if self.application.landmark(landmark_id).is_none() {
                    return Err(SessionError::unknown(
                        Named::Landmark,
                        landmark_id,
                        self.application.landmarks.iter().map(|l| &l.name),
                    ));
                }
                let verification = matches!(kind, StepKind::Verification { .. });
                if verification && self.record.registration.is_none() {
                    return Err(SessionError::NoRegistration {
                        to: "to verify against: register (and accept) first",
                    });
                }
                let (tip, _) =
                    self.tip_and_shaft(&tool_id)
                        .ok_or_else(|| SessionError::NotCalibrated {
                            tool_id: tool_id.clone(),
                        })?;
                let collection = Collection::Tip(TipSamples {
                    landmark_id: landmark_id.clone(),
                    verification,
                    reference_body: self.patient_reference()?,
                    tip_in_tool_mm: Point3::from(tip),
                    tip_calibration_id: self.calibration_id(&tool_id),
                    tip_in_reference_mm: Vec::new(),
                    fle_frames: Vec::new(),
                });
                let prefix = if verification { "ver" } else { "cap" };
                (capture.landmark_s, collection, prefix)
            }
            StepKind::Trace { .. } => {
                let (tip, _) =
                    self.tip_and_shaft(&tool_id)
                        .ok_or_else(|| SessionError::NotCalibrated {
                            tool_id: tool_id.clone(),
                        })?;
                let collection = Collection::Trace(TraceSamples {
                    reference_body: self.patient_reference()?,
                    tip_in_tool_mm: Point3::from(tip),
                    tip_calibration_id: self.calibration_id(&tool_id),
                    points_mm: Vec::new(),
                    previous: None,
                    refused: TraceRefusals::default(),
                });
                (self.config.trace.default_duration_s, collection, "trace")
            }
        };
        let step_id = format!("{prefix}-{}", self.next_id);
        self.next_id += 1;
        let life = Lifecycle::new(describe(&kind), step_id.clone());
        let progress = StepStatus {
            step_id: step_id.clone(),
            kind,
            phase: life.phase().clone(),
            review: options.review,
            samples: 0,
            elapsed_s: 0.0,
            duration_s: options.duration_s.unwrap_or(default_s),
            rotation_range_deg: 0.0,
            device_id: options.device_id,
            outcome: None,
        };
        let step = Step {
            life,
            progress,
            tool_body,
            collection,
            started_ns: now_ns,
            first_capture_ns: None,
            last_sample_ns: now_ns,
            first_rotation: None,
        };
        let status = step.status();
        self.steps.insert(step_id.clone(), step);
        self.step_order.push(step_id);
        self.forget_old_steps();
        Ok(status)
    }

    fn calibration_needs(
        &self,
        tool_id: &str,
        method: Method,
        hole: &Option<String>,
    ) -> Result<(f64, ToolSamples), SessionError> {
        let capture = &self.application.capture;
        Ok(match method {
            Method::Pivot => (
                capture.pivot_s,
                ToolSamples::Pivot(PivotCapture::with_candidates(
                    self.pivot_references(tool_id),
                )),
            ),
            Method::Spin => {
                let (tip_in_tool_mm, _) =
                    self.tip_and_shaft(tool_id)
                        .ok_or_else(|| SessionError::NeedsPivot {
                            tool_id: tool_id.to_owned(),
                        })?;
                (
                    capture.spin_s,
                    ToolSamples::Spin {
                        tip_in_tool_mm,
                        hmd_from_tool: Vec::new(),
                    },
                )
            }
            Method::Calibrator => {
                let (calibrator, holes) = self
                    .application
                    .calibrator()
                    .ok_or_else(|| SessionError::lacks("calibrator body"))?;
                let names: Vec<&String> = holes.iter().map(|h| &h.name).collect();
                let calibrator_from_hole = match hole {
                    Some(h) => match holes.iter().find(|x| &x.name == h) {
                        Some(found) => found.body_from_hole,
                        None => {
                            return Err(SessionError::field(
                                "calibrator_hole_id",
                                format!(
                                    "calibrator {:?} has no hole {h:?}; it has {names:?}",
                                    calibrator.name
                                ),
                            ));
                        }
                    },
                    None => {
                        return Err(SessionError::field(
                            "calibrator_hole_id",
                            format!("a calibrator calibration names its hole: one of {names:?}"),
                        ));
                    }
                };
                (
                    capture.calibrator_s,
                    ToolSamples::Calibrator {
                        calibrator_body: calibrator.name.clone(),
                        calibrator_from_hole,
                        pairs: Vec::new(),
                    },
                )
            }
            Method::MarkerToMarker => {
                let (reference, cylinder) =
                    self.application.reference_with_cylinder().ok_or_else(|| {
                        SessionError::lacks(
                            "static reference body with a cylinder (marker-to-marker calibration needs one)",
                        )
                    })?;
                (
                    capture.marker_to_marker_s,
                    ToolSamples::MarkerToMarker {
                        reference_body: reference.name.clone(),
                        reference_from_cylinder: cylinder.body_from_cylinder,
                        pairs: Vec::new(),
                    },
                )
            }
        })
    }

    pub fn status(&self, step_id: &str) -> Result<StepStatus, SessionError> {
        self.step(step_id).map(Step::status)
    }

    fn step(&self, step_id: &str) -> Result<&Step, SessionError> {
        self.steps
            .get(step_id)
            .ok_or_else(|| SessionError::UnknownStep {
                step_id: step_id.to_owned(),
            })
    }

    fn step_mut(&mut self, step_id: &str) -> Result<&mut Step, SessionError> {
        self.steps
            .get_mut(step_id)
            .ok_or_else(|| SessionError::UnknownStep {
                step_id: step_id.to_owned(),
            })
    }

    /// Steps still collecting or waiting for a decision.
    pub fn active_steps(&self) -> Vec<StepStatus> {
        self.steps
            .values()
            .filter(|s| s.is_open())
            .map(Step::status)
            .collect()
    }

    /// Collecting or pending → cancelled; nothing of it goes in force.
    pub fn cancel(&mut self, step_id: &str) -> Result<StepStatus, SessionError> {
        let step = self.step_mut(step_id)?;
        step.life.cancel()?;
        Ok(step.status())
    }

    /// Pending → accepted: the step's result goes in force (a calibration replaces the tool's
    /// tip, a capture its landmark's, a verification is kept).
    pub fn accept_step(&mut self, step_id: &str) -> Result<StepStatus, SessionError> {
        self.in_force()?;
        let step = self.step_mut(step_id)?;
        let outcome = step.life.accept()?.clone();
        let status = step.status();
        self.install(outcome);
        Ok(status)
    }

    /// Pending → rejected: the result is kept in the step's status, never put in force.
    pub fn reject_step(&mut self, step_id: &str) -> Result<StepStatus, SessionError> {
        let step = self.step_mut(step_id)?;
        step.life.reject()?;
        Ok(step.status())
    }

    /// Feeds one frame's raw measurements. Returns whether any step
    /// progressed (so watchers are woken).
    pub fn observe(&mut self, observation: &Observation<'_>, now_ns: i64) -> bool {
        let find = |body: &str| {
            observation
                .bodies
                .iter()
                .find(|(b, pose)| b == body && isometry_is_finite(pose))
                .map(|(_, pose)| *pose)
        };
        let mut finished = Vec::new();
        let mut changed = false;
        let application = &self.application;
        let trace_config = self.config.trace;
        for (id, step) in &mut self.steps {
            if !step.life.is_collecting() {
                continue;
            }
            if step
                .progress
                .device_id
                .as_deref()
                .is_some_and(|d| d != observation.device_id)
            {
                continue;
            }
            let Some(hmd_from_tool) = find(&step.tool_body) else {
                continue;
            };
            let other = match step.collection.other_body() {
                Some(body) => match find(body) {
                    Some(pose) => Some(pose),
                    None => continue,
                },
                None => None,
            };
            match (&mut step.collection, other) {
                (Collection::Tool(ToolSamples::Pivot(c)), _) => c.push(hmd_from_tool, |body| {
                    observation
                        .bodies
                        .iter()
                        .find(|(b, pose)| b == body && isometry_is_finite(pose))
                        .map(|(_, pose)| pose)
                }),
                (
                    Collection::Tool(ToolSamples::Spin {
                        hmd_from_tool: v, ..
                    }),
                    _,
                ) => v.push(hmd_from_tool),
                (
                    Collection::Tool(
                        ToolSamples::Calibrator { pairs, .. }
                        | ToolSamples::MarkerToMarker { pairs, .. },
                    ),
                    Some(other),
                ) => pairs.push((hmd_from_tool, other)),
                (
                    Collection::Tip(TipSamples {
                        reference_body,
                        tip_in_tool_mm,
                        tip_in_reference_mm,
                        fle_frames,
                        ..
                    }),
                    Some(hmd_from_reference),
                ) => {
                    tip_in_reference_mm
                        .push(hmd_from_reference.inverse() * (hmd_from_tool * *tip_in_tool_mm));
                    if let Some(camera) = &observation.camera {
                        fle_frames.extend(tip_frame_uncertainty(
                            application,
                            camera,
                            &step.tool_body,
                            reference_body,
                            tip_in_tool_mm,
                        ));
                    }
                }
                (Collection::Trace(trace), Some(hmd_from_reference)) => {
                    let tip = hmd_from_reference.inverse() * (hmd_from_tool * trace.tip_in_tool_mm);
                    let sigma_mm = observation.camera.as_ref().and_then(|camera| {
                        tip_frame_uncertainty(
                            application,
                            camera,
                            &step.tool_body,
                            &trace.reference_body,
                            &trace.tip_in_tool_mm,
                        )
                        .map(|u| u.covariance_mm2.trace().max(0.0).sqrt())
                    });
                    trace.offer(tip, observation.capture_time_ns, sigma_mm, &trace_config);
                }
                // A step with a second body found it above.
                (_, None) => continue,
            }
            changed = true;
            step.last_sample_ns = now_ns;
            let first = *step
                .first_capture_ns
                .get_or_insert(observation.capture_time_ns);
            let first_rotation = *step.first_rotation.get_or_insert(hmd_from_tool.rotation);
            let progress = &mut step.progress;
            progress.device_id = Some(observation.device_id.to_owned());
            progress.samples = u32::try_from(step.collection.len()).unwrap_or(u32::MAX);
            progress.elapsed_s = observation.capture_time_ns.saturating_sub(first) as f64 * 1e-9;
            progress.rotation_range_deg = progress.rotation_range_deg.max(
                rotation_angle_between_deg(&first_rotation, &hmd_from_tool.rotation),
            );
            if progress.elapsed_s >= progress.duration_s {
                finished.push(id.clone());
            }
        }
        for id in finished {
            self.finish(&id, now_ns);
        }
        changed
    }

    /// Fails steps whose bodies have not been seen for the wait timeout.
    /// Returns whether any step changed.
    pub fn tick(&mut self, now_ns: i64) -> bool {
        let timeout_ns = (self.config.wait_timeout_s * 1e9) as i64;
        let wait_s = self.config.wait_timeout_s;
        let mut changed = false;
        for step in self.steps.values_mut() {
            if !step.life.is_collecting() {
                continue;
            }
            let since = if step.first_capture_ns.is_some() {
                step.last_sample_ns
            } else {
                step.started_ns
            };
            if now_ns.saturating_sub(since) > timeout_ns {
                let mut bodies = vec![step.tool_body.clone()];
                bodies.extend(step.collection.other_body().map(str::to_owned));
                let named = match &bodies[..] {
                    [tool, other] => format!("bodies {tool:?} and {other:?}"),
                    _ => format!("body {:?}", step.tool_body),
                };
                let (cause, when) = if step.first_capture_ns.is_some() {
                    (
                        FailureCause::Lost,
                        "stopped being tracked during the capture",
                    )
                } else {
                    (
                        FailureCause::NotSeen,
                        "was not seen by any headset of the session",
                    )
                };
                step.life.fail(StepFailure::tracking(
                    cause,
                    bodies,
                    format!("{named} {when} for {wait_s:.0} s: nothing changed"),
                ));
                changed = true;
            }
        }
        changed
    }

    /// Collecting ended: computes the result from what was collected; a step started without
    /// review is accepted at once when it passed its checks.
    fn finish(&mut self, step_id: &str, now_ns: i64) {
        let Some(step) = self.steps.get(step_id) else {
            return;
        };
        let device_id = step.progress.device_id.clone().unwrap_or_default();
        let completed_unix_ms = u64::try_from(now_ns / 1_000_000).unwrap_or(0);
        let tool_id = step.progress.kind.tool_id();
        let result = match &step.collection {
            Collection::Tool(samples) => {
                self.compute_calibration(tool_id, samples)
                    .map(|mut record| {
                        record.calibration_id = step_id.to_owned();
                        record.device_id = device_id.clone();
                        record.completed_unix_ms = completed_unix_ms;
                        record.rotation_range_deg = record
                            .rotation_range_deg
                            .max(step.progress.rotation_range_deg);
                        Outcome::Calibration(record)
                    })
            }
            Collection::Tip(tip) => {
                capture_landmark(&tip.tip_in_reference_mm, &self.config.capture)
                    .map_err(|e| StepFailure::new(FailureCause::Refused, e.to_string()))
                    .and_then(|capture| {
                        let record = LandmarkRecord {
                            landmark_id: tip.landmark_id.clone(),
                            tool_id: tool_id.to_owned(),
                            tip_in_reference_mm: vector_to_array(&capture.position_mm.coords),
                            spread_mm: capture.spread_rms_mm,
                            samples: u32::try_from(capture.sample_count).unwrap_or(u32::MAX),
                            device_id: device_id.clone(),
                            fle: capture_fle(&tip.fle_frames).map(Box::new),
                            tip_calibration_id: tip.tip_calibration_id.clone(),
                            selection: (capture.selection != CaptureSelection::WholeWindow)
                                .then(|| capture.selection.to_string()),
                        };
                        if !tip.verification {
                            return Ok(Outcome::Landmark(record));
                        }
                        let expected = self.expected_in_reference(&tip.landmark_id)?;
                        let error_mm = (record.position() - expected).norm();
                        // The tool's own tolerance (application file) before the server's.
                        let tolerance_mm = self
                            .application
                            .tool(tool_id)
                            .and_then(|t| t.verification_tolerance_mm)
                            .unwrap_or(self.config.verification_tolerance_mm);
                        Ok(Outcome::Verification(VerificationRecord {
                            landmark_id: tip.landmark_id.clone(),
                            tool_id: tool_id.to_owned(),
                            error_mm,
                            tolerance_mm,
                            within_tolerance: error_mm <= tolerance_mm,
                            device_id: device_id.clone(),
                            completed_unix_ms,
                        }))
                    })
            }
            Collection::Trace(trace) => {
                let min_points = self.config.trace.min_points;
                if trace.points_mm.len() < min_points {
                    let r = trace.refused;
                    Err(StepFailure::new(
                        FailureCause::Incomplete,
                        format!(
                            "{} points traced, {min_points} required (frames skipped: {} too close to the last point, {} too fast, {} too uncertain); glide the tip over more of the skin",
                            trace.points_mm.len(),
                            r.too_close,
                            r.too_fast,
                            r.uncertain
                        ),
                    ))
                } else {
                    Ok(Outcome::Trace(TraceRecord {
                        trace_id: step_id.to_owned(),
                        tool_id: tool_id.to_owned(),
                        device_id: device_id.clone(),
                        points_in_reference_mm: trace
                            .points_mm
                            .iter()
                            .map(|p| vector_to_array(&p.coords))
                            .collect(),
                        refused: trace.refused,
                        tip_calibration_id: trace.tip_calibration_id.clone(),
                        completed_unix_ms,
                    }))
                }
            }
        };
        let review = step.progress.review;
        let accepted = match self.steps.get_mut(step_id) {
            Some(step) => match result {
                Ok(outcome) => {
                    step.life.complete(outcome);
                    if review {
                        None
                    } else {
                        step.life.accept().ok().map(|outcome| outcome.clone())
                    }
                }
                Err(mut failure) => {
                    failure.detail.push_str("; nothing changed");
                    step.life.fail(failure);
                    None
                }
            },
            None => None,
        };
        if let Some(outcome) = accepted {
            self.install(outcome);
        }
    }

    /// How many step results (calibrations, captures, verifications) the session has kept: it
    /// changes exactly when a step changed the record, so callers need not compare records to
    /// know.
    pub fn results_kept(&self) -> u64 {
        self.results_kept
    }

    fn install(&mut self, outcome: Outcome) {
        self.results_kept += 1;
        match outcome {
            Outcome::Calibration(record) => {
                self.record
                    .calibrations
                    .insert(record.tool_id.clone(), record);
                self.version += 1;
            }
            Outcome::Landmark(record) => {
                // A recapture replaces the earlier capture of that landmark.
                self.record
                    .landmarks
                    .retain(|l| l.landmark_id != record.landmark_id);
                self.record.landmarks.push(record);
            }
            Outcome::Verification(record) => self.record.verifications.push(record),
            Outcome::Trace(record) => self.record.surface_trace = Some(record),
        }
    }

    fn compute_calibration(
        &self,
        tool_id: &str,
        samples: &ToolSamples,
    ) -> Result<CalibrationRecord, StepFailure> {
        let method = samples.method();
        let refused =
            |e: &dyn std::fmt::Display| StepFailure::new(FailureCause::Refused, e.to_string());
        let known_shaft = self.tip_and_shaft(tool_id).and_then(|(_, shaft)| shaft);
        let base = |tip: Vector3<f64>, shaft: Option<Unit<Vector3<f64>>>| CalibrationRecord {
            calibration_id: String::new(),
            tool_id: tool_id.to_owned(),
            method,
            tip_offset_mm: vector_to_array(&tip),
            shaft_direction: shaft.map(|s| vector_to_array(&s)),
            rms_residual_mm: 0.0,
            angular_spread_deg: 0.0,
            samples_used: 0,
            samples_rejected: 0,
            rotation_range_deg: 0.0,
            device_id: String::new(),
            completed_unix_ms: 0,
            pivot_frame: None,
        };
        let averaged = |c: ToolTipCalibration| CalibrationRecord {
            rms_residual_mm: c.spread.translation_rms_mm,
            angular_spread_deg: c.spread.angular_rms_deg,
            samples_used: u32::try_from(c.spread.sample_count).unwrap_or(u32::MAX),
            ..base(c.tip_offset_mm, Some(c.shaft_direction_in_tool))
        };
        match samples {
            ToolSamples::Pivot(capture) => {
                let (pivot, frame) = calibrate_pivot_preferring_reference(
                    capture,
                    &self.config.pivot_reference,
                    &self.config.pivot,
                )
                .map_err(|e| refused(&e))?;
                Ok(CalibrationRecord {
                    pivot_frame: Some(frame),
                    rms_residual_mm: pivot.rms_residual_mm,
                    samples_used: u32::try_from(pivot.samples_used).unwrap_or(u32::MAX),
                    samples_rejected: u32::try_from(pivot.samples_rejected).unwrap_or(u32::MAX),
                    rotation_range_deg: pivot.rotation_coverage.max_angle_deg,
                    ..base(pivot.tip_offset_mm, known_shaft)
                })
            }
            ToolSamples::Spin {
                tip_in_tool_mm,
                hmd_from_tool,
            } => {
                let spin = calibrate_spin(hmd_from_tool, tip_in_tool_mm, &self.config.spin)
                    .map_err(|e| refused(&e))?;
                Ok(CalibrationRecord {
                    angular_spread_deg: spin.off_axis_rms_deg,
                    samples_used: u32::try_from(spin.sample_count).unwrap_or(u32::MAX),
                    rotation_range_deg: spin.spin_range_deg,
                    ..base(*tip_in_tool_mm, Some(spin.shaft_direction_in_tool))
                })
            }
            ToolSamples::Calibrator {
                calibrator_from_hole,
                pairs,
                ..
            } => {
                let samples: Vec<CalibratorSample> = pairs
                    .iter()
                    .map(|(hmd_from_tool, hmd_from_calibrator)| CalibratorSample {
                        world_from_tool: *hmd_from_tool,
                        world_from_hole: hmd_from_calibrator * calibrator_from_hole,
                    })
                    .collect();
                calibrate_with_calibrator(&samples, &self.config.stillness)
                    .map(averaged)
                    .map_err(|e| refused(&e))
            }
            ToolSamples::MarkerToMarker {
                reference_from_cylinder,
                pairs,
                ..
            } => {
                let samples: Vec<MarkerToMarkerSample> = pairs
                    .iter()
                    .map(|(tool, reference)| MarkerToMarkerSample {
                        world_from_tool: *tool,
                        world_from_reference: *reference,
                    })
                    .collect();
                calibrate_marker_to_marker(
                    &samples,
                    reference_from_cylinder,
                    &self.config.stillness,
                )
                .map(averaged)
                .map_err(|e| refused(&e))
            }
        }
    }

    /// Drops a landmark capture (the last one when `landmark_id` is `None`).
    pub fn undo_landmark(&mut self, landmark_id: Option<&str>) -> Result<String, SessionError> {
        self.in_force()?;
        let index = match landmark_id {
            None => self.record.landmarks.len().checked_sub(1),
            Some(id) => self
                .record
                .landmarks
                .iter()
                .position(|l| l.landmark_id == id),
        }
        .ok_or_else(|| SessionError::NotCaptured {
            landmark_id: landmark_id.map(str::to_owned),
        })?;
        Ok(self.record.landmarks.remove(index).landmark_id)
    }

    /// Registers the model to the captured landmarks marked `register`; the
    /// other captured landmarks measure the error at held-out points. The
    /// result is pending until accepted; what is in force stays.
    pub fn compute_registration(&mut self) -> Result<RegistrationRecord, SessionError> {
        self.in_force()?;
        let stale: Vec<String> = self
            .stale_landmarks()
            .into_iter()
            .filter(|id| self.application.landmark(id).is_some_and(|l| l.register))
            .collect();
        if !stale.is_empty() {
            return Err(SessionError::StaleCaptures { landmarks: stale });
        }
        let reference_body = self.patient_reference()?;
        let mut image = Vec::new();
        let mut reference = Vec::new();
        let mut ids = Vec::new();
        let mut fles = Vec::new();
        let mut held_out = Vec::new();
        for capture in &self.record.landmarks {
            let Some(landmark) = self.application.landmark(&capture.landmark_id) else {
                continue;
            };
            if landmark.register {
                image.push(landmark.position_mm);
                reference.push(capture.position());
                ids.push(capture.landmark_id.clone());
                fles.push(capture.fle.as_deref().copied());
            } else {
                held_out.push((landmark.position_mm, capture.position(), &landmark.name));
            }
        }
        // The first-order prediction when every registration capture has its error model.
        let fles: Option<Vec<CaptureFle>> = fles.into_iter().collect();
        let result = match fles {
            Some(fles) if !fles.is_empty() => {
                let sources = SharedErrorSources {
                    focal_length_relative_sigma: self.config.intrinsics_uncertainty.focal_relative,
                    principal_point_sigma_px: self.config.intrinsics_uncertainty.principal_point_px,
                    // Our calibrations report their residuals, not a tip covariance.
                    tip_offset_covariance_mm2: None,
                    reference_pose_covariance: None,
                };
                register_paired_points_with_fle(
                    &image,
                    &reference,
                    &self.config.registration,
                    session_fle_model(&fles, &sources),
                )
            }
            _ => register_paired_points(&image, &reference, &self.config.registration),
        }
        .map_err(|e| SessionError::Refused {
            what: "registration",
            reason: format!(
                "{e} (captured registration landmarks: {ids:?}); what is in force stays"
            ),
        })?;
        let points = ids
            .iter()
            .enumerate()
            .map(|(i, id)| PointResidualRecord {
                landmark_id: id.clone(),
                residual_mm: result.residuals_mm[i],
                leave_one_out_error_mm: result.leave_one_out_errors_mm[i],
                outlier: result.outliers.contains(&i),
            })
            .collect();
        let mut targets: Vec<TargetRecord> = Vec::new();
        for landmark in self.application.landmarks.iter().filter(|l| !l.register) {
            let measured = held_out
                .iter()
                .find(|(_, _, name)| **name == landmark.name)
                .map(|(image_mm, reference_mm, _)| {
                    (result.reference_from_image * image_mm - reference_mm).norm()
                });
            targets.push(TargetRecord {
                target_id: landmark.name.clone(),
                predicted_tre_mm: result.predicted_tre_mm(&landmark.position_mm),
                measured_error_mm: measured,
            });
        }
        for trajectory in &self.application.trajectories {
            for (end, point) in [("entry", trajectory.entry_mm), ("exit", trajectory.exit_mm)] {
                targets.push(TargetRecord {
                    target_id: format!("{}.{end}", trajectory.name),
                    predicted_tre_mm: result.predicted_tre_mm(&point),
                    measured_error_mm: None,
                });
            }
        }
        let record = RegistrationRecord {
            registration_id: format!("reg-{}", self.next_id),
            reference_body,
            reference_from_image: pose_to_row_major(&result.reference_from_image),
            fre_mm: result.fre_mm,
            points,
            estimated_fle_mm: result.estimated_fle_mm,
            targets,
            accepted: false,
            tre_model: result.tre_model.name().to_owned(),
            expected_fre_mm: result.expected_fre_mm,
            proposed_by: None,
            surface: None,
        };
        self.next_id += 1;
        self.pending = Some(record.clone());
        Ok(record)
    }

    /// Makes a registration computed elsewhere (a planning peer's, `proposed_by` says whose)
    /// the pending one, as if computed here, for the operator to accept or reject like any
    /// other: nothing is in force until then. It is measured against what was captured
    /// here: the residual at each captured registration landmark (outliers flagged by the
    /// paired-point rule: over `outlier_factor` times the median and the floor), `fre_mm`
    /// their RMS, 0 with no capture. It predicts no TRE (the peer's error model is unknown):
    /// a verification at a held-out landmark measures it. Captures from a tip no longer in
    /// force are left out. Refused when the pose is not rigid.
    pub fn adopt_registration(
        &mut self,
        reference_from_image: &Isometry3<f64>,
        proposed_by: &str,
    ) -> Result<RegistrationRecord, SessionError> {
        self.in_force()?;
        let reference_body = self.patient_reference()?;
        let row_major = pose_to_row_major(reference_from_image);
        surgnav_core::geometry::rigid_from_row_major(&row_major).map_err(|e| {
            SessionError::Refused {
                what: "registration",
                reason: format!("the registration proposed by {proposed_by}: {e}"),
            }
        })?;
        let stale = self.stale_landmarks();
        let mut points = Vec::new();
        for capture in &self.record.landmarks {
            let Some(landmark) = self.application.landmark(&capture.landmark_id) else {
                continue;
            };
            if !landmark.register || stale.contains(&capture.landmark_id) {
                continue;
            }
            points.push(PointResidualRecord {
                landmark_id: capture.landmark_id.clone(),
                residual_mm: (reference_from_image * landmark.position_mm - capture.position())
                    .norm(),
                leave_one_out_error_mm: None,
                outlier: false,
            });
        }
        let mut residuals: Vec<f64> = points.iter().map(|p| p.residual_mm).collect();
        residuals.sort_by(f64::total_cmp);
        let median_mm = residuals.get(residuals.len() / 2).copied().unwrap_or(0.0);
        let outlier_above_mm = (self.config.registration.outlier_factor * median_mm)
            .max(self.config.registration.min_outlier_error_mm);
        for point in &mut points {
            point.outlier = point.residual_mm > outlier_above_mm;
        }
        let fre_mm = if points.is_empty() {
            0.0
        } else {
            (residuals.iter().map(|r| r * r).sum::<f64>() / residuals.len() as f64).sqrt()
        };
        let record = RegistrationRecord {
            registration_id: format!("reg-{}", self.next_id),
            reference_body,
            reference_from_image: row_major,
            fre_mm,
            points,
            estimated_fle_mm: 0.0,
            targets: Vec::new(),
            accepted: false,
            tre_model: String::new(),
            expected_fre_mm: None,
            proposed_by: Some(proposed_by.to_owned()),
            surface: None,
        };
        self.next_id += 1;
        self.pending = Some(record.clone());
        Ok(record)
    }

    /// Matches the accepted skin trace to a model's surface (`model_id`; `None`: the first
    /// model, the skin), starting from the pending registration, else the one in force, else the
    /// paired-point registration of the captured landmarks (three coarse ones are enough). The
    /// result is pending until accepted, like a paired-point one; what is in force stays.
    ///
    /// Refused when there is no trace, its tip calibration was replaced since, no start can be
    /// had, or the match is refused (too few points on the surface, or a surface that does not
    /// fix all six degrees of freedom: the refusal names the direction it cannot fix).
    pub fn compute_surface_registration(
        &mut self,
        model_id: Option<&str>,
    ) -> Result<RegistrationRecord, SessionError> {
        self.in_force()?;
        let refused = |reason: String| SessionError::Refused {
            what: "surface registration",
            reason: format!("{reason}; what is in force stays"),
        };
        let trace = self.record.surface_trace.clone().ok_or_else(|| {
            refused("no skin trace: trace the skin with the pointer first".into())
        })?;
        if trace.tip_calibration_id != self.calibration_id(&trace.tool_id) {
            return Err(refused(format!(
                "trace {} was made with a tip calibration of {} that has since been replaced: trace again",
                trace.trace_id, trace.tool_id
            )));
        }
        let model = match model_id {
            Some(id) => self.application.models.iter().find(|m| m.name == id),
            None => self.application.models.first(),
        }
        .ok_or_else(|| {
            SessionError::unknown(
                Named::Model,
                model_id.unwrap_or("(the first model)"),
                self.application.models.iter().map(|m| &m.name),
            )
        })?;
        let mesh = SurfaceMesh::new(&model.mesh.positions_mm, &model.mesh.triangles)
            .map_err(|e| refused(format!("model {:?}: {e}", model.name)))?;
        let model_name = model.name.clone();
        let (start_record, start_name) = match (&self.pending, &self.record.registration) {
            (Some(pending), _) => (pending.clone(), pending.registration_id.clone()),
            (None, Some(active)) => (
                RegistrationRecord {
                    reference_from_image: active.reference_from_image,
                    ..active.registration.clone()
                },
                active.registration.registration_id.clone(),
            ),
            (None, None) => {
                let record = self.compute_registration().map_err(|e| {
                    refused(format!(
                        "no registration to start from, and the captured landmarks do not give one: {e}"
                    ))
                })?;
                (record, "landmarks".to_owned())
            }
        };
        let start = start_record.pose().map_err(refused)?;
        let traced = trace.points();
        // The registration landmarks captured with the tip in force are fitted with the
        // surface: they fix what a smooth skin leaves loose.
        let (mut fitted_image, mut fitted_reference) = (Vec::new(), Vec::new());
        for capture in &self.record.landmarks {
            let Some(landmark) = self.application.landmark(&capture.landmark_id) else {
                continue;
            };
            if landmark.register
                && capture.tip_calibration_id == self.calibration_id(&capture.tool_id)
            {
                fitted_image.push(landmark.position_mm);
                fitted_reference.push(capture.position());
            }
        }
        let landmarks = LandmarkPairs {
            image_mm: &fitted_image,
            reference_mm: &fitted_reference,
            sigma_mm: landmark_sigma_mm(start_record.estimated_fle_mm),
        };
        let fit = register_surface_with_landmarks(
            &mesh,
            &traced,
            &start,
            Some(landmarks),
            &self.config.surface,
        )
        .map_err(|e| {
            refused(format!(
                "trace {} on model {model_name:?}: {e}",
                trace.trace_id
            ))
        })?;
        let pose = fit.reference_from_image;

        // The captured landmarks at the surface pose: registration ones as residuals, held-out
        // ones as measured errors.
        let mut points = Vec::new();
        let mut sum_sq = 0.0;
        for capture in &self.record.landmarks {
            let Some(landmark) = self.application.landmark(&capture.landmark_id) else {
                continue;
            };
            if landmark.register {
                let residual_mm = (pose * landmark.position_mm - capture.position()).norm();
                sum_sq += residual_mm * residual_mm;
                points.push(PointResidualRecord {
                    landmark_id: capture.landmark_id.clone(),
                    residual_mm,
                    leave_one_out_error_mm: None,
                    outlier: false,
                });
            }
        }
        let fre_mm = if points.is_empty() {
            0.0
        } else {
            (sum_sq / points.len() as f64).sqrt()
        };
        let mut targets = Vec::new();
        for landmark in self.application.landmarks.iter().filter(|l| !l.register) {
            let measured = self
                .record
                .landmarks
                .iter()
                .find(|c| c.landmark_id == landmark.name)
                .map(|c| (pose * landmark.position_mm - c.position()).norm());
            targets.push(TargetRecord {
                target_id: landmark.name.clone(),
                predicted_tre_mm: fit.predicted_tre_mm(&landmark.position_mm),
                measured_error_mm: measured,
            });
        }
        for trajectory in &self.application.trajectories {
            for (end, point) in [("entry", trajectory.entry_mm), ("exit", trajectory.exit_mm)] {
                targets.push(TargetRecord {
                    target_id: format!("{}.{end}", trajectory.name),
                    predicted_tre_mm: fit.predicted_tre_mm(&point),
                    measured_error_mm: None,
                });
            }
        }
        let weakest = fit.conditioning.weakest;
        let record = RegistrationRecord {
            registration_id: format!("reg-{}", self.next_id),
            reference_body: start_record.reference_body.clone(),
            reference_from_image: pose_to_row_major(&pose),
            fre_mm,
            points,
            estimated_fle_mm: start_record.estimated_fle_mm,
            targets,
            accepted: false,
            tre_model: SURFACE_TRE_MODEL.to_owned(),
            expected_fre_mm: None,
            // Computed here, whoever computed its start.
            proposed_by: None,
            surface: Some(SurfaceFitRecord {
                trace_id: trace.trace_id.clone(),
                model_id: model_name,
                start: start_name,
                traced_points: u32::try_from(traced.len()).unwrap_or(u32::MAX),
                used_points: u32::try_from(fit.used_points).unwrap_or(u32::MAX),
                used_fraction: fit.used_fraction,
                rms_distance_mm: fit.rms_distance_mm,
                conditioning: fit.conditioning.conditioning,
                weakest_translation_direction: vector_to_array(&weakest.translation_direction),
                weakest_rotation_axis: vector_to_array(&weakest.rotation_axis),
                weakest_translation_share: weakest.translation_share,
                weak_motion_mm: fit.conditioning.weak_motion_mm,
                landmarks_fitted: u32::try_from(fitted_image.len()).unwrap_or(u32::MAX),
                change_translation_mm: fit.change_translation_mm,
                change_rotation_deg: fit.change_rotation_deg,
                converged: fit.converged,
            }),
        };
        self.next_id += 1;
        self.pending = Some(record.clone());
        Ok(record)
    }

    /// Ends a skin trace now and computes with the points taken (a trace is the one step the
    /// operator or wearer ends by hand; the others end by themselves).
    pub fn finish_step(&mut self, step_id: &str, now_ns: i64) -> Result<StepStatus, SessionError> {
        let step = self.step(step_id)?;
        if !matches!(step.collection, Collection::Trace(_)) {
            return Err(step.life.refuse_finish().into());
        }
        step.life.check_finish()?;
        self.finish(step_id, now_ns);
        self.status(step_id)
    }

    /// Puts print-scale corrections in force (per marker; a marker's earlier one is replaced).
    pub fn accept_print_scale(
        &mut self,
        corrections: Vec<surgnav_core::session::PrintScaleRecord>,
    ) -> Result<(), SessionError> {
        self.in_force()?;
        for c in &corrections {
            if self.application.marker(&c.marker).is_none() {
                return Err(SessionError::unknown(
                    Named::Marker,
                    &c.marker,
                    self.application
                        .bodies
                        .iter()
                        .flat_map(|b| b.markers.iter().map(|m| &m.marker.name)),
                ));
            }
            if !(c.scale.is_finite() && c.scale > 0.0) {
                return Err(SessionError::field(
                    format!("print_scale.{}", c.marker),
                    format!("scale {} must be positive", c.scale),
                ));
            }
        }
        for c in corrections {
            self.record.print_scale.insert(c.marker.clone(), c);
        }
        self.version += 1;
        Ok(())
    }

    /// Puts the pending registration in force, accepted at `now_unix_ms`.
    pub fn accept_registration(
        &mut self,
        registration_id: &str,
        now_unix_ms: u64,
    ) -> Result<RegistrationRecord, SessionError> {
        self.in_force()?;
        let pending = self.take_pending(registration_id)?;
        let pose = pending.pose().map_err(|reason| SessionError::Refused {
            what: "registration",
            reason,
        })?;
        let mut record = pending;
        record.accepted = true;
        self.record.registration = Some(ActiveRegistration {
            registration: record.clone(),
            reference_from_image: pose_to_row_major(&pose),
            undo: Vec::new(),
            accepted_unix_ms: now_unix_ms,
        });
        self.manual = Some(ManualPositioning::new(pose));
        self.version += 1;
        Ok(record)
    }

    /// Keeps a point list accepted from a planning peer (replacing one accepted earlier under
    /// the same proposal id); returns every list kept, in acceptance order. Refused when a
    /// point is not finite.
    pub fn accept_points(
        &mut self,
        list: PlannedPointList,
    ) -> Result<&[PlannedPointList], SessionError> {
        if let Some(point) = list
            .points
            .iter()
            .find(|p| !p.position_image_mm.iter().all(|v| v.is_finite()))
        {
            return Err(SessionError::Refused {
                what: "point list",
                reason: format!(
                    "point {:?} of proposal {} is not a finite position",
                    point.name, list.proposal_id
                ),
            });
        }
        let kept = &mut self.record.planned_points;
        kept.retain(|l| l.proposal_id != list.proposal_id);
        kept.push(list);
        self.version += 1;
        Ok(&self.record.planned_points)
    }

    /// Discards the pending registration, or, when `registration_id` names
    /// the one in force, withdraws it (the model is no longer shown).
    pub fn reject_registration(&mut self, registration_id: &str) -> Result<(), SessionError> {
        self.in_force()?;
        if self
            .pending
            .as_ref()
            .is_some_and(|p| p.registration_id == registration_id)
        {
            self.pending = None;
            return Ok(());
        }
        if self
            .record
            .registration
            .as_ref()
            .is_some_and(|a| a.registration.registration_id == registration_id)
        {
            self.record.registration = None;
            self.manual = None;
            self.version += 1;
            return Ok(());
        }
        Err(SessionError::UnknownRegistration {
            registration_id: registration_id.to_owned(),
        })
    }

    fn take_pending(&mut self, registration_id: &str) -> Result<RegistrationRecord, SessionError> {
        match &self.pending {
            Some(p) if p.registration_id == registration_id => {}
            other => {
                return Err(SessionError::NotPending {
                    registration_id: registration_id.to_owned(),
                    pending: other.as_ref().map(|p| p.registration_id.clone()),
                });
            }
        }
        self.pending.take().ok_or_else(|| SessionError::NotPending {
            registration_id: registration_id.to_owned(),
            pending: None,
        })
    }

    /// Adjusts the registration in force by hand (or undoes the last nudge).
    pub fn nudge(&mut self, nudge: Nudge) -> Result<ActiveRegistration, SessionError> {
        self.in_force()?;
        let centre_mm = self.registration_centre();
        let (Some(manual), Some(active)) =
            (self.manual.as_mut(), self.record.registration.as_mut())
        else {
            return Err(SessionError::NoRegistration { to: "to nudge" });
        };
        let adjustment = match nudge {
            Nudge::Undo => {
                if !manual.undo() {
                    return Err(SessionError::NothingToUndo);
                }
                None
            }
            Nudge::SixDof(delta) => Some(Adjustment::SixDof {
                delta,
                frame: AdjustmentFrame::Model,
            }),
            Nudge::Translate { axis, distance_mm } => Some(Adjustment::Translate {
                axis,
                distance_mm,
                frame: AdjustmentFrame::Model,
            }),
            Nudge::Rotate { axis, angle_deg } => Some(Adjustment::Rotate {
                axis,
                angle_deg,
                centre_mm,
                frame: AdjustmentFrame::Model,
            }),
        };
        let limits = self.application.nudge_limits;
        if let Some(adjustment) = adjustment {
            let (step_mm, step_deg) = match nudge {
                Nudge::SixDof(delta) => (
                    delta.translation.vector.norm(),
                    delta.rotation.angle().to_degrees(),
                ),
                Nudge::Translate { distance_mm, .. } => (distance_mm.abs(), 0.0),
                Nudge::Rotate { angle_deg, .. } => (0.0, angle_deg.abs()),
                Nudge::Undo => (0.0, 0.0),
            };
            if !(step_mm <= limits.step_mm && step_deg <= limits.step_deg) {
                return Err(SessionError::NudgeTooLarge {
                    moved_mm: step_mm,
                    turned_deg: step_deg,
                    limit_mm: limits.step_mm,
                    limit_deg: limits.step_deg,
                    in_all: false,
                });
            }
            manual
                .apply(&adjustment)
                .map_err(|e| SessionError::field("nudge", format!("refused: {e}")))?;
            // In all, measured at the registration landmarks' centre against the computed pose.
            let computed = active
                .registration
                .pose()
                .map_err(|reason| SessionError::Refused {
                    what: "nudge",
                    reason,
                })?;
            let now = manual.reference_from_image();
            let moved_mm = (now * centre_mm - computed * centre_mm).norm();
            let turned_deg = computed.rotation.angle_to(&now.rotation).to_degrees();
            if !(moved_mm <= limits.total_mm && turned_deg <= limits.total_deg) {
                manual.undo();
                return Err(SessionError::NudgeTooLarge {
                    moved_mm,
                    turned_deg,
                    limit_mm: limits.total_mm,
                    limit_deg: limits.total_deg,
                    in_all: true,
                });
            }
        }
        let previous = active.reference_from_image;
        let current = pose_to_row_major(&manual.reference_from_image());
        if matches!(nudge, Nudge::Undo) {
            active.undo.pop();
        } else {
            active.undo.push(previous);
        }
        active.reference_from_image = current;
        self.version += 1;
        Ok(active.clone())
    }

    /// Centre for single-axis rotations: the registration landmarks' centroid
    /// (image space), so a small turn does not swing the model away.
    fn registration_centre(&self) -> Point3<f64> {
        let points: Vec<Point3<f64>> = self
            .application
            .landmarks
            .iter()
            .filter(|l| l.register)
            .map(|l| l.position_mm)
            .collect();
        surgnav_core::geometry::centroid(&points).unwrap_or_else(Point3::origin)
    }

    fn expected_in_reference(&self, landmark_id: &str) -> Result<Point3<f64>, StepFailure> {
        let landmark = self.application.landmark(landmark_id).ok_or_else(|| {
            StepFailure::new(
                FailureCause::Refused,
                format!("unknown landmark {landmark_id:?}"),
            )
        })?;
        let manual = self.manual.as_ref().ok_or_else(|| {
            StepFailure::new(
                FailureCause::Refused,
                "the registration was withdrawn during the capture",
            )
        })?;
        Ok(manual.reference_from_image() * landmark.position_mm)
    }

    /// The tip (tool body frame, mm) and shaft of a tool: calibrated, else by design.
    fn tip_and_shaft(&self, tool_id: &str) -> Option<(Vector3<f64>, Option<Shaft3>)> {
        if let Some(calibration) = self.record.calibrations.get(tool_id) {
            return Some((
                calibration.tip_offset(),
                calibration.shaft().or(self.design_shaft(tool_id)),
            ));
        }
        self.design_tip_and_shaft(tool_id)
    }

    /// The id of the tool's tip calibration in force (`None`: none, the design tip).
    fn calibration_id(&self, tool_id: &str) -> Option<String> {
        self.record
            .calibrations
            .get(tool_id)
            .map(|c| c.calibration_id.clone())
    }

    /// Captured landmarks whose tool's tip calibration has been replaced since (or that were
    /// captured with the design tip of a tool since calibrated): their positions came from a
    /// tip no longer in force.
    pub fn stale_landmarks(&self) -> Vec<String> {
        self.record
            .landmarks
            .iter()
            .filter(|l| l.tip_calibration_id != self.calibration_id(&l.tool_id))
            .map(|l| l.landmark_id.clone())
            .collect()
    }

    fn design_shaft(&self, tool_id: &str) -> Option<Shaft3> {
        match &self.application.tool(tool_id)?.shaft {
            Shaft::Design { direction_in_body } => Some(*direction_in_body),
            _ => None,
        }
    }

    /// The tip and shaft the application gives a tool (`None` for a tip to calibrate).
    fn design_tip_and_shaft(&self, tool_id: &str) -> Option<(Vector3<f64>, Option<Shaft3>)> {
        match &self.application.tool(tool_id)?.tip {
            Tip::Design { tip_in_body_mm } => {
                Some((tip_in_body_mm.coords, self.design_shaft(tool_id)))
            }
            Tip::Calibrate(_) => None,
        }
    }

    /// The bodies a pivot of `tool_id` may be solved against, in preference order: the one its
    /// application names (`pivot_reference`), then every other static and patient reference
    /// (the divot is fixed relative to any of them while they stand still; a moving one is
    /// caught by the relative solve's residual).
    fn pivot_references(&self, tool_id: &str) -> Vec<String> {
        let tool = self.application.tool(tool_id);
        let named = match tool {
            Some(surgnav_config::Tool {
                tip:
                    Tip::Calibrate(TipCalibration::Pivot {
                        reference: Some(reference),
                    }),
                ..
            }) => Some(reference.clone()),
            _ => None,
        };
        let others: Vec<String> = self
            .application
            .bodies
            .iter()
            .filter(|b| {
                matches!(
                    b.kind,
                    BodyKind::StaticReference { .. } | BodyKind::PatientReference
                ) && tool.is_none_or(|t| t.body != b.name)
                    && named.as_ref() != Some(&b.name)
            })
            .map(|b| b.name.clone())
            .collect();
        named.into_iter().chain(others).collect()
    }

    fn patient_reference(&self) -> Result<String, SessionError> {
        self.application
            .patient_reference()
            .map(|b| b.name.clone())
            .ok_or_else(|| SessionError::lacks("patient reference body to register to"))
    }

    fn forget_old_steps(&mut self) {
        while self.step_order.len() > FINISHED_STEPS_KEPT {
            let Some(position) = self
                .step_order
                .iter()
                .position(|id| self.steps.get(id).is_none_or(|s| !s.is_open()))
            else {
                break;
            };
            let id = self.step_order.remove(position);
            self.steps.remove(&id);
        }
    }
}

pub fn describe(kind: &StepKind) -> String {
    match kind {
        StepKind::Calibration {
            tool_id, method, ..
        } => format!("{} calibration of {tool_id}", method.name()),
        StepKind::Landmark {
            landmark_id,
            tool_id,
        } => format!("capture of landmark {landmark_id} with {tool_id}"),
        StepKind::Verification {
            landmark_id,
            tool_id,
        } => format!("verification of {tool_id} at landmark {landmark_id}"),
        StepKind::Trace { tool_id } => format!("skin trace with {tool_id}"),
    }
}

/// A verification's verdict must be what its error and tolerance say.
fn recheck_verification(v: &VerificationRecord) -> Result<(), String> {
    if !(v.error_mm.is_finite() && v.error_mm >= 0.0 && v.tolerance_mm.is_finite()) {
        return Err(format!(
            "{}: error or tolerance is not a finite number",
            v.landmark_id
        ));
    }
    if v.within_tolerance != (v.error_mm <= v.tolerance_mm) {
        return Err(format!(
            "{}: marked {} but its error {:.3} mm against its tolerance {} mm says otherwise",
            v.landmark_id,
            if v.within_tolerance {
                "within tolerance"
            } else {
                "out of tolerance"
            },
            v.error_mm,
            v.tolerance_mm
        ));
    }
    Ok(())
}

/// The registration in force must be one that was accepted, with finite error figures, from
/// at least three paired points unless it was matched to a surface or proposed by a peer.
fn recheck_registration(r: &RegistrationRecord) -> Result<(), String> {
    if !r.accepted {
        return Err(format!(
            "{} is in force but not marked accepted",
            r.registration_id
        ));
    }
    let figures = std::iter::once(r.fre_mm)
        .chain(std::iter::once(r.estimated_fle_mm))
        .chain(r.points.iter().map(|p| p.residual_mm));
    if !figures.into_iter().all(|v| v.is_finite() && v >= 0.0) {
        return Err(format!(
            "{}: its FRE or a residual is not a finite, non-negative number",
            r.registration_id
        ));
    }
    if r.surface.is_none() && r.proposed_by.is_none() && r.points.len() < 3 {
        return Err(format!(
            "{}: a paired-point registration needs at least 3 points, it has {}",
            r.registration_id,
            r.points.len()
        ));
    }
    Ok(())
}

/// The first id number not used by a saved record's steps.
fn next_free_id(record: &SessionRecord) -> u64 {
    let number = |id: &str| {
        id.rsplit('-')
            .next()
            .and_then(|n| n.parse::<u64>().ok())
            .unwrap_or(0)
    };
    record
        .calibrations
        .values()
        .map(|c| number(&c.calibration_id))
        .chain(
            record
                .registration
                .iter()
                .map(|r| number(&r.registration.registration_id)),
        )
        .max()
        .unwrap_or(0)
        + 1
}

/// One frame's share of a landmark capture's localisation error: the pointer's and the
/// reference's camera-frame measurements of this frame, with their markers' corners from the
/// application. `None` when either is missing or a re-solve fails.
fn tip_frame_uncertainty(
    application: &Application,
    camera: &CameraObservation<'_>,
    tool_body: &str,
    reference_body: &str,
    tip_in_tool_mm: &Point3<f64>,
) -> Option<TipFrameUncertainty> {
    use surgnav_vision::pose::{MeasuredBody, body_corners_mm};
    let measured = |name: &str| camera.bodies.iter().find(|m| m.body == name);
    let corners = |name: &str| application.body(name).map(body_corners_mm);
    let (tool, reference) = (measured(tool_body)?, measured(reference_body)?);
    let (tool_corners, reference_corners) = (corners(tool_body)?, corners(reference_body)?);
    surgnav_vision::pose::tip_frame_uncertainty(
        &MeasuredBody {
            camera_from_body: &tool.camera_from_body,
            covariance: &tool.covariance,
            corners_in_body_mm: &tool_corners,
        },
        &MeasuredBody {
            camera_from_body: &reference.camera_from_body,
            covariance: &reference.covariance,
            corners_in_body_mm: &reference_corners,
        },
        &camera.pinhole,
        &tip_in_tool_mm.coords,
    )
}

#[cfg(test)]
#[path = "session_tests.rs"]
mod tests;
