//! Marker-to-marker user calibration against a static reference body.
//!
//! The reference body carries a virtual cylinder at a known pose `reference_from_cylinder`
//! (cylinder frame: origin at the tip's target point, +z along the cylinder axis, towards the
//! handle, the same tip-frame convention as the other calibrations). The user aligns the
//! tool's virtual tip/shaft with the cylinder and holds still.
//!
//! Method: per sample `tool_from_tip = (world_from_tool)⁻¹ · world_from_reference ·
//! reference_from_cylinder`, then the still-window average of [`super::averaging`] (mean
//! translation, Markley 2007 rotation average), the same code as the calibrator calibration.
//!
//! Assumes the alignment is visual: its accuracy is bounded by how well the user aligns, which
//! the spread does not show (only motion during the window is detected).

use nalgebra::Isometry3;
use serde::Serialize;

use super::averaging::{
    AveragingError, StillnessLimits, ToolTipCalibration, average_tool_tip_any_roll,
};
use crate::geometry::isometry_is_finite;

/// One synchronised tracking sample during marker-to-marker calibration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MarkerToMarkerSample {
    /// Pose of the tool marker in the tracker (world) frame (mm).
    pub world_from_tool: Isometry3<f64>,
    /// Pose of the static reference body in the tracker (world) frame (mm).
    pub world_from_reference: Isometry3<f64>,
}

/// Calibrates the tool tip from samples with the tool aligned to the virtual cylinder.
///
/// # Errors
/// [`AveragingError`]: too few samples, non-finite samples (including a non-finite
/// `reference_from_cylinder`, reported as sample 0), or a spread showing motion.
pub fn calibrate_marker_to_marker(
    samples: &[MarkerToMarkerSample],
    reference_from_cylinder: &Isometry3<f64>,
    limits: &StillnessLimits,
) -> Result<ToolTipCalibration, AveragingError> {
    if !isometry_is_finite(reference_from_cylinder) {
        return Err(AveragingError::NonFinite { index: 0 });
    }
    if let Some(index) = samples.iter().position(|s| {
        !isometry_is_finite(&s.world_from_tool) || !isometry_is_finite(&s.world_from_reference)
    }) {
        return Err(AveragingError::NonFinite { index });
    }
    let tool_from_tip: Vec<Isometry3<f64>> = samples
        .iter()
        .map(|s| s.world_from_tool.inverse() * s.world_from_reference * reference_from_cylinder)
        .collect();
    average_tool_tip_any_roll(&tool_from_tip, limits)
}
