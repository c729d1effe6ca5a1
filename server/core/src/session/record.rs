//! What a session establishes and keeps: tool calibrations, landmark
//! captures, the registration and verifications. Serialised as the
//! session file (`<state-dir>/sessions/<session>.json`), which survives a
//! server restart.
//!
//! Poses are stored as row-major 4x4 matrices (mm), readable and checked on
//! load (a non-rigid matrix is refused, never silently orthonormalised).

use std::collections::BTreeMap;

use crate::geometry::{rigid_from_row_major, rigid_to_row_major};
use nalgebra::{Isometry3, Point3, Unit, Vector3};
use serde::{Deserialize, Serialize};

/// Version of the session file format.
pub const SESSION_FILE_SCHEMA: u32 = 1;

/// How a tool's tip (and shaft) became known.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    Pivot,
    Spin,
    Calibrator,
    MarkerToMarker,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Pivot => "pivot",
            Method::Spin => "spin",
            Method::Calibrator => "calibrator",
            Method::MarkerToMarker => "marker-to-marker",
        }
    }
}

/// A completed calibration of one tool, with its error figures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationRecord {
    pub calibration_id: String,
    pub tool_id: String,
    pub method: Method,
    /// Tip in the tool body's frame (mm).
    pub tip_offset_mm: [f64; 3],
    /// Unit shaft direction in the tool body's frame, tip towards handle;
    /// `None` when the method cannot tell it and none was known.
    pub shaft_direction: Option<[f64; 3]>,
    pub rms_residual_mm: f64,
    pub angular_spread_deg: f64,
    pub samples_used: u32,
    pub samples_rejected: u32,
    pub rotation_range_deg: f64,
    /// The headset whose frames were used.
    pub device_id: String,
    pub completed_unix_ms: u64,
    /// Pivot only: the frame it was solved in (a reference body's, or the headset's world and
    /// why). Absent for the other methods and in files written before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pivot_frame: Option<crate::calibration::reference_pivot::PivotFrame>,
}

impl CalibrationRecord {
    pub fn tip_offset(&self) -> Vector3<f64> {
        Vector3::from(self.tip_offset_mm)
    }
    pub fn shaft(&self) -> Option<Unit<Vector3<f64>>> {
        self.shaft_direction
            .map(|d| Unit::new_normalize(Vector3::from(d)))
    }
}

/// A landmark touched with the pointer and held still.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LandmarkRecord {
    pub landmark_id: String,
    pub tool_id: String,
    /// Averaged over the still window, patient reference body's frame (mm).
    pub tip_in_reference_mm: [f64; 3],
    pub spread_mm: f64,
    pub samples: u32,
    pub device_id: String,
    /// The capture's localisation error model (the tracker's covariances and the intrinsics
    /// sensitivities over its frames), for the first-order TRE prediction; absent in files
    /// written before it was kept, and when no frame had both poses' covariances.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fle: Option<Box<crate::registration::fle_model::CaptureFle>>,
    /// The tool's tip calibration in force when the capture started (`None`: the design tip,
    /// or a file written before it was kept); a capture whose calibration has since been
    /// replaced is stale and must be taken again.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tip_calibration_id: Option<String>,
    /// When not the whole window was averaged: which samples were, in words (`2 outlier
    /// frame(s) left out`, `the stillest 18 samples (from sample 7)`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub selection: Option<String>,
}

impl LandmarkRecord {
    pub fn position(&self) -> Point3<f64> {
        Point3::from(self.tip_in_reference_mm)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointResidualRecord {
    pub landmark_id: String,
    pub residual_mm: f64,
    pub leave_one_out_error_mm: Option<f64>,
    pub outlier: bool,
}

/// Error figures at a target: predicted from the fiducial configuration,
/// and measured where the target was touched (a held-out landmark).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TargetRecord {
    pub target_id: String,
    pub predicted_tre_mm: f64,
    pub measured_error_mm: Option<f64>,
}

/// A paired-point registration, computed and (once accepted) in force.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegistrationRecord {
    pub registration_id: String,
    /// The patient reference body the registration is held relative to.
    pub reference_body: String,
    /// Image space (LPS, mm) to the reference body's frame, row-major 4x4,
    /// as computed (before manual nudges).
    pub reference_from_image: [f64; 16],
    pub fre_mm: f64,
    pub points: Vec<PointResidualRecord>,
    pub estimated_fle_mm: f64,
    pub targets: Vec<TargetRecord>,
    pub accepted: bool,
    /// How the targets' `predicted_tre_mm` were predicted
    /// (`surgnav_core::registration::fle_tre::TrePredictionModel::name`); empty in files
    /// written before it was kept (Fitzpatrick–West–Maurer then).
    #[serde(default)]
    pub tre_model: String,
    /// The FRE (RMS, mm) the first-order model expects from its FLE; a measured FRE far above
    /// it means an error source the model leaves out. `None` with Fitzpatrick–West–Maurer.
    #[serde(default)]
    pub expected_fre_mm: Option<f64>,
    /// Who computed it, when not this server: a planning peer's registration (3D Slicer over
    /// OpenIGTLink) adopted by the operator. Its `points` are then the residuals at the
    /// landmarks captured here, `fre_mm` their RMS (0 with no capture), and it has no
    /// `targets`: the error model of the peer's computation is not known here.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub proposed_by: Option<String>,
    /// Present when the registration matched a traced surface (the paired-point figures above
    /// then describe its start, with residuals at the pose the surface gave).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub surface: Option<SurfaceFitRecord>,
}

/// How a surface registration fitted the traced skin
/// (`crate::registration::surface::SurfaceRegistration`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SurfaceFitRecord {
    /// The trace step the points came from.
    pub trace_id: String,
    /// The model (mesh) matched.
    pub model_id: String,
    /// What the match started from: a registration id, or `landmarks` (the captures).
    pub start: String,
    pub traced_points: u32,
    pub used_points: u32,
    pub used_fraction: f64,
    /// RMS distance of the used points to the surface (mm).
    pub rms_distance_mm: f64,
    /// Smallest over largest eigenvalue of the fit's normal matrix (0–1).
    pub conditioning: f64,
    /// The motion the surface fixes least (reference frame): its translation direction, its
    /// rotation axis (through the traced centroid), and its share in translation (0–1).
    pub weakest_translation_direction: [f64; 3],
    pub weakest_rotation_axis: [f64; 3],
    pub weakest_translation_share: f64,
    /// Standard deviation of the motion along that direction (mm, 1σ at the traced points'
    /// RMS radius).
    pub weak_motion_mm: f64,
    /// Captured registration landmarks fitted together with the surface (point-to-point rows
    /// weighted by their estimated FLE); 0: the surface alone.
    #[serde(default)]
    pub landmarks_fitted: u32,
    /// From the start to the result, at the traced centroid.
    pub change_translation_mm: f64,
    pub change_rotation_deg: f64,
    pub converged: bool,
}

/// Points traced on the skin with the pointer, in the patient reference's frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TraceRecord {
    pub trace_id: String,
    pub tool_id: String,
    pub device_id: String,
    /// Patient reference body's frame (mm), in tracing order.
    pub points_in_reference_mm: Vec<[f64; 3]>,
    /// Frames the quality gates refused, by reason.
    pub refused: TraceRefusals,
    /// The tip calibration in force when tracing started (`None`: the design tip).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tip_calibration_id: Option<String>,
    pub completed_unix_ms: u64,
}

impl TraceRecord {
    pub fn points(&self) -> Vec<Point3<f64>> {
        self.points_in_reference_mm
            .iter()
            .map(|p| Point3::from(*p))
            .collect()
    }
}

/// Frames a trace did not take a point from, by reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TraceRefusals {
    /// Closer than the minimum spacing to the last point taken (not a fault: the tip lingered).
    pub too_close: u32,
    /// The tip moved faster than the speed limit since the previous frame (blur, a jump).
    pub too_fast: u32,
    /// The tip's position uncertainty from the pose covariances exceeded its limit.
    pub uncertain: u32,
}

impl RegistrationRecord {
    pub fn pose(&self) -> Result<Isometry3<f64>, String> {
        rigid_from_row_major(&self.reference_from_image)
            .map_err(|e| format!("registration {}: {e}", self.registration_id))
    }
}

/// The registration in force, with the operator's manual adjustments.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActiveRegistration {
    pub registration: RegistrationRecord,
    /// The pose after nudges (row-major 4x4); equals the computed pose
    /// until the first nudge.
    pub reference_from_image: [f64; 16],
    /// Earlier poses, oldest first, for undo.
    pub undo: Vec<[f64; 16]>,
    /// When the operator accepted it (0 in files written before it was kept).
    #[serde(default)]
    pub accepted_unix_ms: u64,
}

/// The tool's tip touched to a known landmark after registration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VerificationRecord {
    pub landmark_id: String,
    pub tool_id: String,
    pub error_mm: f64,
    pub tolerance_mm: f64,
    pub within_tolerance: bool,
    pub device_id: String,
    pub completed_unix_ms: u64,
}

/// What every headset of a session is told unasked, as it happens.
#[derive(Debug, Clone, PartialEq)]
pub enum SessionNotice {
    /// A tool's tip missed a known landmark by more than the tolerance: nobody should trust
    /// that tool's tip (or the registration it checked) until it is calibrated again.
    VerificationFailed(VerificationRecord),
    /// A tool's tip met its landmark within the tolerance: a failure of that tool before it is
    /// over (it was calibrated again and checked).
    VerificationPassed(VerificationRecord),
    /// The server's standing alarms, the whole list (empty: none), in words: each stays on
    /// every wearer's banner until the list no longer has it.
    ServerAlarms(Vec<String>),
    /// Every point list a planning peer proposed and the operator accepted, replacing the
    /// lists before: drawn where the registration places image space.
    AcceptedPoints(Vec<PlannedPointList>),
}

/// One planned point, in image space (LPS, mm).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlannedPoint {
    pub name: String,
    pub group: String,
    pub position_image_mm: Point3<f64>,
}

/// A point list a planning peer proposed, as the operator accepted it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlannedPointList {
    pub proposal_id: String,
    /// Who proposed it and under which device name (`openigtlink 127.0.0.1:50312 (Slicer)`).
    pub proposed_by: String,
    pub points: Vec<PlannedPoint>,
}

/// Everything a session keeps; the session file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionRecord {
    pub schema: u32,
    pub session_id: String,
    pub application_name: String,
    /// Per tool, the calibration in force.
    pub calibrations: BTreeMap<String, CalibrationRecord>,
    /// In capture order (undo takes the last).
    pub landmarks: Vec<LandmarkRecord>,
    pub registration: Option<ActiveRegistration>,
    /// Every verification, in order: the session's log of tool checks.
    pub verifications: Vec<VerificationRecord>,
    /// Accepted marker print-scale corrections, per marker (files written before they
    /// existed read as none).
    #[serde(default)]
    pub print_scale: BTreeMap<String, PrintScaleRecord>,
    /// The case the session belongs to (none in files written before cases existed).
    #[serde(default)]
    pub case: Option<CaseRecord>,
    /// The accepted skin trace, for surface registration (a new trace replaces it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub surface_trace: Option<TraceRecord>,
    /// The point lists accepted from planning peers, in acceptance order (a list accepted
    /// again under its proposal id replaces the earlier one); part of the case, so a new case
    /// starts without them and a restart keeps them.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub planned_points: Vec<PlannedPointList>,
}

/// The case a session's state belongs to, set by the operator when the case starts, with the
/// application it was established with: a restored session is put back in force only for the
/// same case and the same application files.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CaseRecord {
    pub case_id: String,
    pub started_unix_ms: u64,
    /// SHA-256 (hex) of each file the application was read from, and of what it loaded, by
    /// name (`application <path>`, `mesh <path>`, `landmarks`).
    pub application_digest: BTreeMap<String, String>,
}

impl CaseRecord {
    /// What differs between the digest kept and `current`, in words (empty: nothing).
    pub fn changes(&self, current: &BTreeMap<String, String>) -> Vec<String> {
        let mut changes = Vec::new();
        for (name, kept) in &self.application_digest {
            match current.get(name) {
                None => changes.push(format!("{name} is no longer part of the application")),
                Some(now) if now != kept => changes.push(format!("{name} changed")),
                Some(_) => {}
            }
        }
        for name in current.keys() {
            if !self.application_digest.contains_key(name) {
                changes.push(format!("{name} is new"));
            }
        }
        changes
    }
}

/// An accepted print-scale correction: the marker is tracked with its configured edge times
/// `scale` (printed size / configured size).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PrintScaleRecord {
    pub marker: String,
    /// The body whose geometry gave the estimate.
    pub body_id: String,
    pub scale: f64,
    /// Standard error of the scale.
    pub uncertainty: f64,
    pub samples_used: u32,
    pub device_id: String,
    pub accepted_unix_ms: u64,
}

impl SessionRecord {
    pub fn empty(session_id: &str, application_name: &str) -> Self {
        Self {
            schema: SESSION_FILE_SCHEMA,
            session_id: session_id.to_owned(),
            application_name: application_name.to_owned(),
            calibrations: BTreeMap::new(),
            landmarks: Vec::new(),
            registration: None,
            verifications: Vec::new(),
            print_scale: BTreeMap::new(),
            case: None,
            surface_trace: None,
            planned_points: Vec::new(),
        }
    }
}

pub fn pose_to_row_major(pose: &Isometry3<f64>) -> [f64; 16] {
    rigid_to_row_major(pose)
}

pub fn vector_to_array(v: &Vector3<f64>) -> [f64; 3] {
    [v.x, v.y, v.z]
}
