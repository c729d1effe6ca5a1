//! A session step (a calibration, a landmark capture, a verification) and
//! its progress; manual adjustments of the registration.

use nalgebra::Isometry3;

use super::record::{CalibrationRecord, LandmarkRecord, Method, VerificationRecord};
use crate::manual::Axis;

/// A step the session runs over a window of frames.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StepKind {
    Calibration {
        tool_id: String,
        method: Method,
        /// Calibrator hole, for [`Method::Calibrator`].
        hole: Option<String>,
    },
    Landmark {
        landmark_id: String,
        tool_id: String,
    },
    Verification {
        landmark_id: String,
        tool_id: String,
    },
}

impl StepKind {
    pub fn tool_id(&self) -> &str {
        match self {
            StepKind::Calibration { tool_id, .. }
            | StepKind::Landmark { tool_id, .. }
            | StepKind::Verification { tool_id, .. } => tool_id,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum Phase {
    WaitingForTool,
    Capturing,
    Done,
    Failed(String),
    Cancelled,
}

impl Phase {
    pub fn is_terminal(&self) -> bool {
        matches!(self, Phase::Done | Phase::Failed(_) | Phase::Cancelled)
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    Calibration(CalibrationRecord),
    Landmark(LandmarkRecord),
    Verification(VerificationRecord),
}

/// A step's progress, as the operator and the wearer see it.
#[derive(Debug, Clone, PartialEq)]
pub struct StepStatus {
    pub step_id: String,
    pub kind: StepKind,
    pub phase: Phase,
    pub samples: u32,
    pub elapsed_s: f64,
    pub duration_s: f64,
    /// Largest rotation of the tool from its first sample (degrees).
    pub rotation_range_deg: f64,
    pub device_id: Option<String>,
    pub outcome: Option<Outcome>,
}

/// A manual adjustment of the registration in force.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Nudge {
    /// `reference_from_image * delta_image_from_image`.
    SixDof(Isometry3<f64>),
    /// Along an image (model) axis.
    Translate {
        axis: Axis,
        distance_mm: f64,
    },
    /// About an image (model) axis through the registration landmarks' centroid.
    Rotate {
        axis: Axis,
        angle_deg: f64,
    },
    Undo,
}
