//! Spin calibration of a tool's shaft direction.
//!
//! The user spins the (pivot-calibrated) tool about its own shaft with the tip held in the
//! divot, as in the spin step of the PLUS / SlicerIGT pivot calibration
//! (`vtkIGSIOSpinCalibrationAlgo`). Every relative rotation between two samples, expressed in
//! the tool frame, is then a rotation about the same axis: the shaft.
//!
//! Method: take the Markley mean orientation `R̄` of the samples (Markley et al. 2007), form the
//! tool-frame relative rotations `R̄⁻¹ · R_i` and their rotation vectors `ω_i` (axis × angle);
//! the shaft direction is the principal eigenvector of `Σ ω_i ω_iᵀ`, the axis that best explains
//! all the relative rotations in the least-squares sense (weighted by angle², so near-identity
//! samples, whose axes are noise, count little). PLUS/SlicerIGT instead solve a linear system in
//! the rotation-matrix entries; the result is the same axis for a clean spin. The spin about the
//! axis is `θ_i = ω_i · s`; the remainder `|ω_i − θ_i s|` is the off-axis wobble.
//!
//! Sign: the axis is oriented from the tip towards the tool origin (`s · (−tip_offset) ≥ 0`),
//! matching the tip-frame convention "+z along the shaft towards the handle". Roll about the
//! shaft is not observable from a spin: the tip frame's x axis is the minimal rotation of the
//! tool's z axis onto the shaft, an arbitrary but deterministic choice.
//!
//! Assumes fewer than 180° of spin either side of the mean orientation (larger spins wrap in the
//! rotation-vector map; the axis estimate survives, the reported range does not).

use nalgebra::{Isometry3, Matrix3, Translation3, Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::geometry::{isometry_is_finite, markley_average};

/// Thresholds for [`calibrate_spin`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SpinConfig {
    /// Fewest samples. Default 10.
    pub min_samples: usize,
    /// Smallest accepted spin range about the shaft, max θ − min θ (degrees). Default 60°: the
    /// axis error falls as wobble noise / spin angle, and 60° is comfortable by hand.
    pub min_spin_range_deg: f64,
    /// Largest accepted RMS off-axis rotation (degrees). Default 5°: above it the tool was
    /// tilted rather than spun and the axis is not the shaft.
    pub max_off_axis_rms_deg: f64,
}

impl Default for SpinConfig {
    fn default() -> Self {
        Self {
            min_samples: 10,
            min_spin_range_deg: 60.0,
            max_off_axis_rms_deg: 5.0,
        }
    }
}

/// Result of a spin calibration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SpinCalibration {
    /// Shaft direction in the tool frame (unit; from the tip towards the tool origin).
    pub shaft_direction_in_tool: Unit<Vector3<f64>>,
    /// Tip frame in the tool frame (mm): origin at the given tip offset, +z along the shaft.
    pub tool_from_tip: Isometry3<f64>,
    /// Spin range about the shaft, max θ − min θ (degrees).
    pub spin_range_deg: f64,
    /// RMS rotation not about the shaft (degrees).
    pub off_axis_rms_deg: f64,
    /// Samples used.
    pub sample_count: usize,
}

/// Why a spin calibration was refused.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum SpinError {
    /// A sample (or the tip offset) holds NaN or infinity.
    #[error("spin sample {index} is not finite")]
    NonFinite {
        /// Index of the first offending sample (0 for the tip offset).
        index: usize,
    },
    /// Too few samples.
    #[error("too few spin samples: {actual} given, {required} required")]
    TooFewSamples {
        /// Minimum from [`SpinConfig::min_samples`].
        required: usize,
        /// Samples given.
        actual: usize,
    },
    /// The tool was not spun far enough about its shaft.
    #[error("too little spin: {spin_range_deg:.1}° covered, {required_deg}° required")]
    TooLittleSpin {
        /// Measured spin range (degrees).
        spin_range_deg: f64,
        /// Minimum from [`SpinConfig::min_spin_range_deg`].
        required_deg: f64,
    },
    /// The rotations are not about one axis: the tool was tilted, not spun.
    #[error("not a spin: off-axis rotation {off_axis_rms_deg:.2}° RMS > {max_off_axis_rms_deg}°")]
    NotASpin {
        /// Measured RMS off-axis rotation (degrees).
        off_axis_rms_deg: f64,
        /// Limit from [`SpinConfig::max_off_axis_rms_deg`].
        max_off_axis_rms_deg: f64,
    },
}

/// Estimates the shaft direction from `world_from_tool` samples spinning about the shaft.
///
/// `tip_offset_mm` (tool frame, e.g. from [`super::pivot`]) orients the axis and places the tip
/// frame's origin.
///
/// # Errors
/// [`SpinError`] as documented on its variants.
pub fn calibrate_spin(
    world_from_tool: &[Isometry3<f64>],
    tip_offset_mm: &Vector3<f64>,
    config: &SpinConfig,
) -> Result<SpinCalibration, SpinError> {
    if !tip_offset_mm.iter().all(|v| v.is_finite()) {
        return Err(SpinError::NonFinite { index: 0 });
    }
    if let Some(index) = world_from_tool.iter().position(|s| !isometry_is_finite(s)) {
        return Err(SpinError::NonFinite { index });
    }
    let required = config.min_samples.max(2);
    if world_from_tool.len() < required {
        return Err(SpinError::TooFewSamples {
            required,
            actual: world_from_tool.len(),
        });
    }
    let rotations: Vec<UnitQuaternion<f64>> = world_from_tool.iter().map(|p| p.rotation).collect();
    let mean = markley_average(&rotations).ok_or(SpinError::NonFinite { index: 0 })?;
    let rotation_vectors: Vec<Vector3<f64>> = rotations
        .iter()
        .map(|r| (mean.inverse() * r).scaled_axis())
        .collect();
    let scatter = rotation_vectors
        .iter()
        .fold(Matrix3::<f64>::zeros(), |acc, w| acc + w * w.transpose());
    let eigen = scatter.symmetric_eigen();
    let principal = eigen.eigenvalues.imax();
    let mut axis: Vector3<f64> = eigen.eigenvectors.column(principal).into_owned();
    if axis.dot(&-tip_offset_mm) < 0.0 {
        axis = -axis;
    }
    let axis = Unit::new_normalize(axis);

    let mut min_theta = f64::INFINITY;
    let mut max_theta = f64::NEG_INFINITY;
    let mut off_axis_sq = 0.0;
    for w in &rotation_vectors {
        let theta = w.dot(&axis);
        min_theta = min_theta.min(theta);
        max_theta = max_theta.max(theta);
        off_axis_sq += (w - axis.into_inner() * theta).norm_squared();
    }
    let spin_range_deg = (max_theta - min_theta).to_degrees();
    let off_axis_rms_deg = (off_axis_sq / rotation_vectors.len() as f64)
        .sqrt()
        .to_degrees();
    if spin_range_deg.is_nan() || spin_range_deg < config.min_spin_range_deg {
        return Err(SpinError::TooLittleSpin {
            spin_range_deg,
            required_deg: config.min_spin_range_deg,
        });
    }
    if off_axis_rms_deg.is_nan() || off_axis_rms_deg > config.max_off_axis_rms_deg {
        return Err(SpinError::NotASpin {
            off_axis_rms_deg,
            max_off_axis_rms_deg: config.max_off_axis_rms_deg,
        });
    }
    let tool_from_tip = Isometry3::from_parts(
        Translation3::from(*tip_offset_mm),
        rotation_taking_z_to(&axis),
    );
    Ok(SpinCalibration {
        shaft_direction_in_tool: axis,
        tool_from_tip,
        spin_range_deg,
        off_axis_rms_deg,
        sample_count: world_from_tool.len(),
    })
}

/// The minimal rotation taking +z onto `direction` (a half turn about x when antiparallel).
#[must_use]
pub(crate) fn rotation_taking_z_to(direction: &Unit<Vector3<f64>>) -> UnitQuaternion<f64> {
    UnitQuaternion::rotation_between(&Vector3::z(), direction).unwrap_or_else(|| {
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
    })
}
