//! Manual positioning of the model: 6-DoF and single-axis adjustments with undo/redo.
//!
//! The model pose is `reference_from_image` (patient-reference frame from image/model frame,
//! mm), the same transform a registration produces, so a manual nudge refines a registration.
//!
//! Method: an adjustment is a rigid motion `Δ` expressed in a chosen frame F, applied as
//! `reference_from_image ← reference_from_f · Δ · (reference_from_f)⁻¹ · reference_from_image`.
//! F is the patient-reference frame, the model's own frame (F = the current model pose), or any
//! other frame the caller supplies as `reference_from_f` (e.g. the headset's view). A rotation
//! turns about a centre given in F, so `Δ = T(c) · R · T(−c)`. Every change pushes the previous
//! pose on a bounded undo stack; a new change clears the redo stack.

use nalgebra::{Isometry3, Point3, Translation3, Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::geometry::{isometry_is_finite, point_is_finite};

/// The frame an adjustment is expressed in.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum AdjustmentFrame {
    /// The patient-reference frame.
    Reference,
    /// The model's (image) frame as currently posed.
    Model,
    /// Another frame F, given as `reference_from_f` (mm).
    Other(Isometry3<f64>),
}

/// A coordinate axis of the adjustment frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Axis {
    /// x axis.
    X,
    /// y axis.
    Y,
    /// z axis.
    Z,
}

impl Axis {
    fn unit(self) -> Unit<Vector3<f64>> {
        match self {
            Self::X => Vector3::x_axis(),
            Self::Y => Vector3::y_axis(),
            Self::Z => Vector3::z_axis(),
        }
    }
}

/// One manual adjustment of the model pose.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Adjustment {
    /// A full rigid motion `Δ` (mm) in `frame`.
    SixDof {
        /// The motion, expressed in `frame`.
        delta: Isometry3<f64>,
        /// Frame of `delta`.
        frame: AdjustmentFrame,
    },
    /// Translate along one axis of `frame`.
    Translate {
        /// Axis of `frame`.
        axis: Axis,
        /// Signed distance (mm).
        distance_mm: f64,
        /// Frame of the axis.
        frame: AdjustmentFrame,
    },
    /// Rotate about one axis of `frame`, through `centre_mm` (in `frame`).
    Rotate {
        /// Axis of `frame`.
        axis: Axis,
        /// Signed angle, right-handed about the axis (degrees).
        angle_deg: f64,
        /// Centre of rotation, in `frame` (mm).
        centre_mm: Point3<f64>,
        /// Frame of the axis and centre.
        frame: AdjustmentFrame,
    },
}

/// Why an adjustment was refused.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ManualError {
    /// The adjustment (or the frame it names) holds NaN or infinity.
    #[error("adjustment is not finite")]
    NonFinite,
}

/// The model pose under manual control, with undo and redo.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ManualPositioning {
    reference_from_image: Isometry3<f64>,
    undo: Vec<Isometry3<f64>>,
    redo: Vec<Isometry3<f64>>,
    max_undo: usize,
}

impl ManualPositioning {
    /// Default undo depth: enough for a long fiddling session at 48 bytes × 2 per step.
    pub const DEFAULT_MAX_UNDO: usize = 256;

    /// Starts from `reference_from_image` (e.g. a registration result).
    #[must_use]
    pub fn new(reference_from_image: Isometry3<f64>) -> Self {
        Self {
            reference_from_image,
            undo: Vec::new(),
            redo: Vec::new(),
            max_undo: Self::DEFAULT_MAX_UNDO,
        }
    }

    /// Sets the undo depth (oldest steps are forgotten first); at least 1.
    #[must_use]
    pub fn with_max_undo(mut self, max_undo: usize) -> Self {
        self.max_undo = max_undo.max(1);
        self
    }

    /// The current model pose, `reference_from_image` (mm).
    #[must_use]
    pub fn reference_from_image(&self) -> Isometry3<f64> {
        self.reference_from_image
    }

    /// Applies an adjustment.
    ///
    /// # Errors
    /// [`ManualError::NonFinite`] when the adjustment or its frame is not finite; the pose and
    /// stacks are unchanged.
    pub fn apply(&mut self, adjustment: &Adjustment) -> Result<(), ManualError> {
        let (delta, frame) = match *adjustment {
            Adjustment::SixDof { delta, frame } => (delta, frame),
            Adjustment::Translate {
                axis,
                distance_mm,
                frame,
            } => (
                Isometry3::from_parts(
                    Translation3::from(axis.unit().into_inner() * distance_mm),
                    UnitQuaternion::identity(),
                ),
                frame,
            ),
            Adjustment::Rotate {
                axis,
                angle_deg,
                centre_mm,
                frame,
            } => {
                if !point_is_finite(&centre_mm) {
                    return Err(ManualError::NonFinite);
                }
                let rotation =
                    UnitQuaternion::from_axis_angle(&axis.unit(), angle_deg.to_radians());
                let to_centre = Translation3::from(centre_mm.coords);
                (
                    Isometry3::from_parts(to_centre, UnitQuaternion::identity())
                        * Isometry3::from_parts(Translation3::identity(), rotation)
                        * Isometry3::from_parts(to_centre.inverse(), UnitQuaternion::identity()),
                    frame,
                )
            }
        };
        let reference_from_frame = match frame {
            AdjustmentFrame::Reference => Isometry3::identity(),
            AdjustmentFrame::Model => self.reference_from_image,
            AdjustmentFrame::Other(reference_from_f) => reference_from_f,
        };
        let updated = reference_from_frame
            * delta
            * reference_from_frame.inverse()
            * self.reference_from_image;
        if !isometry_is_finite(&delta) || !isometry_is_finite(&updated) {
            return Err(ManualError::NonFinite);
        }
        self.push(updated);
        Ok(())
    }

    /// Replaces the pose outright (e.g. a new registration), as one undoable step.
    ///
    /// # Errors
    /// [`ManualError::NonFinite`] when the pose is not finite.
    pub fn set(&mut self, reference_from_image: Isometry3<f64>) -> Result<(), ManualError> {
        if !isometry_is_finite(&reference_from_image) {
            return Err(ManualError::NonFinite);
        }
        self.push(reference_from_image);
        Ok(())
    }

    /// Undoes the last step; `false` when there is nothing to undo.
    pub fn undo(&mut self) -> bool {
        match self.undo.pop() {
            Some(previous) => {
                self.redo.push(self.reference_from_image);
                self.reference_from_image = previous;
                true
            }
            None => false,
        }
    }

    /// Redoes the last undone step; `false` when there is nothing to redo.
    pub fn redo(&mut self) -> bool {
        match self.redo.pop() {
            Some(next) => {
                self.undo.push(self.reference_from_image);
                self.reference_from_image = next;
                true
            }
            None => false,
        }
    }

    /// Number of steps that can be undone.
    #[must_use]
    pub fn undo_depth(&self) -> usize {
        self.undo.len()
    }

    fn push(&mut self, updated: Isometry3<f64>) {
        self.undo.push(self.reference_from_image);
        if self.undo.len() > self.max_undo {
            self.undo.remove(0);
        }
        self.redo.clear();
        self.reference_from_image = updated;
    }
}
