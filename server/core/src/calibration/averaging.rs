//! Averaging of rigid poses captured over a still window, with the spread that shows whether
//! the tool stayed still.
//!
//! Method: translation is the arithmetic mean; rotation is Markley's quaternion average
//! (eigenvector of the largest eigenvalue of `Σ q qᵀ`; Markley, Cheng, Crassidis & Oshman 2007,
//! "Averaging Quaternions"), never averaged rotation-matrix columns or quaternion components.
//! The spread is the RMS (and maximum) distance of the sample translations from the mean and the
//! RMS (and maximum) rotation angle of the samples from the mean rotation.
//!
//! Assumes the samples scatter about one pose (noise and tremor); a tool that moved shows up
//! as a spread above [`StillnessLimits`] and the average is refused.

use nalgebra::{Isometry3, Translation3, Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::geometry::{isometry_is_finite, markley_average};

/// When a window of pose samples counts as "held still".
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StillnessLimits {
    /// Fewest samples to average. Default 10: at 30 Hz a third of a second, enough for the
    /// mean to beat per-frame noise by ~3×.
    pub min_samples: usize,
    /// Largest accepted RMS distance of the sample translations from their mean (mm).
    /// Default 1.0 mm: hand tremor against a fixture plus optical tracking noise stays well
    /// below this; a tool that slid or was repositioned exceeds it.
    pub max_translation_rms_mm: f64,
    /// Largest accepted RMS rotation of the samples from their mean rotation (degrees).
    /// Default 1.0°: at a 200 mm lever a degree is 3.5 mm, so more means the tool tilted.
    pub max_angular_rms_deg: f64,
}

impl Default for StillnessLimits {
    fn default() -> Self {
        Self {
            min_samples: 10,
            max_translation_rms_mm: 1.0,
            max_angular_rms_deg: 1.0,
        }
    }
}

/// How far the samples of a still window scatter about their average.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PoseSpread {
    /// RMS distance of sample translations from the mean translation (mm).
    pub translation_rms_mm: f64,
    /// Largest distance of a sample translation from the mean translation (mm).
    pub max_translation_deviation_mm: f64,
    /// RMS rotation angle of the samples from the mean rotation (degrees).
    pub angular_rms_deg: f64,
    /// Largest rotation angle of a sample from the mean rotation (degrees).
    pub max_angular_deviation_deg: f64,
    /// Number of samples averaged.
    pub sample_count: usize,
}

/// The average of a window of `a_from_b` poses.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PoseAverage {
    /// Mean pose, in the same `a_from_b` convention as the samples.
    pub mean: Isometry3<f64>,
    /// Scatter of the samples about `mean`.
    pub spread: PoseSpread,
}

/// Why a still-window average was refused.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum AveragingError {
    /// Too few samples in the window.
    #[error("too few samples to average: {actual} given, {required} required")]
    TooFewSamples {
        /// Minimum from [`StillnessLimits::min_samples`].
        required: usize,
        /// Samples given.
        actual: usize,
    },
    /// A sample holds NaN or infinity.
    #[error("sample {index} is not finite")]
    NonFinite {
        /// Index of the first offending sample.
        index: usize,
    },
    /// The spread shows the tool moved during the window.
    #[error(
        "tool moved during capture: spread {translation_rms_mm:.3} mm / {angular_rms_deg:.3}° RMS \
         (limits {max_translation_rms_mm} mm / {max_angular_rms_deg}°)"
    )]
    Moved {
        /// Measured translation RMS spread (mm).
        translation_rms_mm: f64,
        /// Measured angular RMS spread (degrees).
        angular_rms_deg: f64,
        /// Limit on the translation spread (mm).
        max_translation_rms_mm: f64,
        /// Limit on the angular spread (degrees).
        max_angular_rms_deg: f64,
    },
}

/// Averages `a_from_b` poses held still; refuses too few, non-finite or moving samples.
///
/// # Errors
/// [`AveragingError`] as documented on its variants.
pub fn average_poses(
    samples: &[Isometry3<f64>],
    limits: &StillnessLimits,
) -> Result<PoseAverage, AveragingError> {
    if let Some(index) = samples.iter().position(|s| !isometry_is_finite(s)) {
        return Err(AveragingError::NonFinite { index });
    }
    let required = limits.min_samples.max(1);
    if samples.len() < required {
        return Err(AveragingError::TooFewSamples {
            required,
            actual: samples.len(),
        });
    }
    let rotations: Vec<UnitQuaternion<f64>> = samples.iter().map(|s| s.rotation).collect();
    // Non-empty and finite, checked above; a failure here means a degenerate eigen-solve.
    let mean_rotation =
        markley_average(&rotations).ok_or(AveragingError::NonFinite { index: 0 })?;
    let count = samples.len() as f64;
    let mean_translation = samples
        .iter()
        .fold(Vector3::zeros(), |acc, s| acc + s.translation.vector)
        / count;

    let mut translation_sq = 0.0;
    let mut max_translation: f64 = 0.0;
    let mut angular_sq = 0.0;
    let mut max_angular: f64 = 0.0;
    for sample in samples {
        let d = (sample.translation.vector - mean_translation).norm();
        translation_sq += d * d;
        max_translation = max_translation.max(d);
        let a = sample.rotation.angle_to(&mean_rotation).to_degrees();
        angular_sq += a * a;
        max_angular = max_angular.max(a);
    }
    let spread = PoseSpread {
        translation_rms_mm: (translation_sq / count).sqrt(),
        max_translation_deviation_mm: max_translation,
        angular_rms_deg: (angular_sq / count).sqrt(),
        max_angular_deviation_deg: max_angular,
        sample_count: samples.len(),
    };
    if spread.translation_rms_mm > limits.max_translation_rms_mm
        || spread.angular_rms_deg > limits.max_angular_rms_deg
    {
        return Err(AveragingError::Moved {
            translation_rms_mm: spread.translation_rms_mm,
            angular_rms_deg: spread.angular_rms_deg,
            max_translation_rms_mm: limits.max_translation_rms_mm,
            max_angular_rms_deg: limits.max_angular_rms_deg,
        });
    }
    Ok(PoseAverage {
        mean: Isometry3::from_parts(Translation3::from(mean_translation), mean_rotation),
        spread,
    })
}

/// A calibrated tool tip: the tip frame in the tool (marker) frame.
///
/// Tip frame convention (shared by all calibrations): origin at the tip, +z along the shaft
/// pointing from the tip towards the handle (out of a calibrator hole).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ToolTipCalibration {
    /// Maps tip-frame coordinates to tool-frame coordinates (mm).
    pub tool_from_tip: Isometry3<f64>,
    /// Tip position in the tool frame (mm); the translation of `tool_from_tip`.
    pub tip_offset_mm: Vector3<f64>,
    /// Shaft direction in the tool frame (unit; tip towards handle); the z axis of
    /// `tool_from_tip`.
    pub shaft_direction_in_tool: Unit<Vector3<f64>>,
    /// Scatter of the per-sample `tool_from_tip` estimates about the average.
    pub spread: PoseSpread,
}

/// Averages per-sample `tool_from_tip` estimates into a [`ToolTipCalibration`].
///
/// # Errors
/// [`AveragingError`] from [`average_poses`].
pub fn average_tool_tip(
    tool_from_tip_samples: &[Isometry3<f64>],
    limits: &StillnessLimits,
) -> Result<ToolTipCalibration, AveragingError> {
    let average = average_poses(tool_from_tip_samples, limits)?;
    Ok(ToolTipCalibration {
        tool_from_tip: average.mean,
        tip_offset_mm: average.mean.translation.vector,
        shaft_direction_in_tool: Unit::new_normalize(average.mean.rotation * Vector3::z()),
        spread: average.spread,
    })
}

/// Like [`average_tool_tip`], for tips seated in a hole or aligned to a cylinder: the roll about
/// the shaft is whatever the user held and may change during the window (turning the tool in a
/// hole is natural), so it is removed before averaging — each sample's tip frame is replaced by
/// the one with the same origin and shaft whose rotation from the tool frame is the smallest
/// that takes +z to the shaft. The spread then measures translation and shaft tilt only.
///
/// # Errors
/// [`AveragingError`] from [`average_poses`].
pub fn average_tool_tip_any_roll(
    tool_from_tip_samples: &[Isometry3<f64>],
    limits: &StillnessLimits,
) -> Result<ToolTipCalibration, AveragingError> {
    let canonical: Vec<Isometry3<f64>> = tool_from_tip_samples
        .iter()
        .map(|p| {
            let shaft = p.rotation * Vector3::z();
            let rotation = UnitQuaternion::rotation_between(&Vector3::z(), &shaft)
                // Antiparallel: a half turn about x.
                .unwrap_or_else(|| {
                    UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
                });
            Isometry3::from_parts(p.translation, rotation)
        })
        .collect();
    average_tool_tip(&canonical, limits)
}
