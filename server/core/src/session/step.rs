//! A session step (a calibration, a landmark capture, a verification) and
//! its progress; manual adjustments of the registration.

use nalgebra::Isometry3;

use super::record::{CalibrationRecord, LandmarkRecord, Method, TraceRecord, VerificationRecord};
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
    /// The tool's tip glides over the patient's skin; points are taken while it moves.
    Trace { tool_id: String },
}

impl StepKind {
    pub fn tool_id(&self) -> &str {
        match self {
            StepKind::Calibration { tool_id, .. }
            | StepKind::Landmark { tool_id, .. }
            | StepKind::Verification { tool_id, .. }
            | StepKind::Trace { tool_id } => tool_id,
        }
    }
}

/// Where a step is. Every step (a tool calibration, a landmark capture, a verification, a
/// device step) runs the same lifecycle:
///
/// ```text
/// collecting ──► pending ──► accepted
///     │             └──────► rejected
///     ├──► failed    (what was missing; what was in force stays)
///     └──► cancelled (also from pending)
/// ```
///
/// Nothing a step computes is in force before it is accepted: by the operator, or, for a
/// step started without review, by the server as soon as it passed its checks.
#[derive(Debug, Clone, PartialEq)]
pub enum StepPhase {
    /// Collecting samples or views from the headsets' frames (none yet: waiting for what it
    /// needs to be seen).
    Collecting,
    /// Finished with a result that has not been decided on yet.
    Pending,
    Accepted,
    Rejected,
    /// Ended without a result; what was in force stays.
    Failed(StepFailure),
    Cancelled,
}

impl StepPhase {
    /// Collecting has ended (with or without a result).
    pub fn is_terminal(&self) -> bool {
        !matches!(self, StepPhase::Collecting)
    }
    /// Something is still to happen: collecting, or a result to decide on.
    pub fn is_open(&self) -> bool {
        matches!(self, StepPhase::Collecting | StepPhase::Pending)
    }
    pub fn name(&self) -> &'static str {
        match self {
            StepPhase::Collecting => "collecting",
            StepPhase::Pending => "pending",
            StepPhase::Accepted => "accepted",
            StepPhase::Rejected => "rejected",
            StepPhase::Failed(_) => "failed",
            StepPhase::Cancelled => "cancelled",
        }
    }
}

/// Why a step ended without a result.
#[derive(Debug, Clone, PartialEq)]
pub struct StepFailure {
    pub cause: FailureCause,
    /// The bodies the cause is about (those not seen or lost); empty for the others.
    pub bodies: Vec<String>,
    /// For the operator: what was missing or refused, with the numbers.
    pub detail: String,
}

impl StepFailure {
    pub fn new(cause: FailureCause, detail: impl Into<String>) -> Self {
        Self {
            cause,
            bodies: Vec::new(),
            detail: detail.into(),
        }
    }

    /// What the step needs was not seen (`NotSeen`) or stopped being seen (`Lost`).
    pub fn tracking(cause: FailureCause, bodies: Vec<String>, detail: impl Into<String>) -> Self {
        Self {
            cause,
            bodies,
            detail: detail.into(),
        }
    }
}

impl std::fmt::Display for StepFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.detail)
    }
}

/// The kind of a step's failure: what the person at the console does about it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FailureCause {
    /// What the step needs was never seen within its wait: bring it into view.
    NotSeen,
    /// What the step needs stopped being seen during collection: keep it in view.
    Lost,
    /// Not enough was collected within the step's duration: collect again, longer or wider.
    Incomplete,
    /// What was collected did not pass the method's checks (spread, range, fit): collect again.
    Refused,
}

#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    Calibration(CalibrationRecord),
    Landmark(LandmarkRecord),
    Verification(VerificationRecord),
    Trace(TraceRecord),
}

/// A step's progress, as the operator and the wearer see it.
#[derive(Debug, Clone, PartialEq)]
pub struct StepStatus {
    pub step_id: String,
    pub kind: StepKind,
    pub phase: StepPhase,
    /// The result waits in `Pending` for the operator's accept; otherwise the server accepts it
    /// as soon as it passed its checks.
    pub review: bool,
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
