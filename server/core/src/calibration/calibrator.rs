//! Calibrator calibration: the tool tip rests in a hole of a tracked calibrator block.
//!
//! Method: per sample `tool_from_hole = (world_from_tool)⁻¹ · world_from_hole`, then the
//! still-window average of [`super::averaging`] (mean translation, Markley rotation average).
//! The hole frame has its origin at the tip's resting point and +z along the hole axis pointing
//! out of the hole, i.e. along the shaft towards the handle, so `tool_from_hole` *is* the
//! tool-from-tip transform: its translation is the tip offset and its z axis the shaft
//! direction. This is the "calibrator" step of SurgNavAR-style workflows; unlike pivoting it
//! needs one still window and gives the shaft direction directly.
//!
//! Assumes the tip is fully seated (the hole's resting point is the tip). The tool's roll about
//! the shaft is whatever the user held and may change during the window (turning a tool in a
//! hole is natural): it is removed before averaging
//! ([`super::averaging::average_tool_tip_any_roll`]), so only tip motion and shaft tilt count as
//! moving.

use nalgebra::Isometry3;
use serde::Serialize;

use super::averaging::{
    AveragingError, StillnessLimits, ToolTipCalibration, average_tool_tip_any_roll,
};
use crate::geometry::isometry_is_finite;

/// One synchronised tracking sample during calibrator capture.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CalibratorSample {
    /// Pose of the tool marker in the tracker (world) frame (mm).
    pub world_from_tool: Isometry3<f64>,
    /// Pose of the calibrator hole frame in the tracker (world) frame (mm).
    pub world_from_hole: Isometry3<f64>,
}

/// Calibrates the tool tip from samples taken with the tip seated in a calibrator hole.
///
/// # Errors
/// [`AveragingError`]: too few samples, non-finite samples, or a spread showing the tool moved
/// relative to the calibrator.
pub fn calibrate_with_calibrator(
    samples: &[CalibratorSample],
    limits: &StillnessLimits,
) -> Result<ToolTipCalibration, AveragingError> {
    if let Some(index) = samples.iter().position(|s| {
        !isometry_is_finite(&s.world_from_tool) || !isometry_is_finite(&s.world_from_hole)
    }) {
        return Err(AveragingError::NonFinite { index });
    }
    let tool_from_hole: Vec<Isometry3<f64>> = samples
        .iter()
        .map(|s| s.world_from_tool.inverse() * s.world_from_hole)
        .collect();
    average_tool_tip_any_roll(&tool_from_hole, limits)
}
