//! Pivot calibration of a tracked tool's tip.
//!
//! Method: the tip rests in a fixed divot while the tool pivots, so for every sample
//! `world_from_tool_i = (R_i, t_i)` the tip lands on one world point:
//! `R_i · tip_in_tool + t_i = pivot_in_world`. Stacking gives the linear least-squares system
//! `[R_i | −I] [tip_in_tool; pivot_in_world] = −t_i` (3 rows per sample, 6 unknowns), solved
//! by SVD, which also gives the condition number. Outliers are rejected iteratively as in the
//! PLUS toolkit (`PlusMath::LSQRMinimize` / `RemoveOutliersFromLSQR`, used by
//! `vtkPlusPivotCalibrationAlgo`): re-solve after dropping every entry whose residual differs
//! from the mean residual by more than 3 standard deviations, until none is dropped.
//!
//! Differences from PLUS: PLUS rejects individual equation rows (coordinates); we reject whole
//! samples, using the norm of each sample's 3-D residual, since a bad sample (mis-detected
//! marker, swapped pose) is bad in all coordinates. PLUS solves with LSQR and only warns on
//! ill-conditioning; we refuse with the condition number, and also refuse too little rotation,
//! too many rejections and a residual that shows the tip slid.
//!
//! Assumptions: poses in mm; the tip does not move in the divot; the tool pivots about at least
//! two independent axes (rotation about one axis only leaves the tip's component along it
//! unobservable, which shows as ill-conditioning).

use nalgebra::{DMatrix, DVector, Isometry3, Matrix3, Point3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::geometry::{isometry_is_finite, markley_average};

/// Thresholds for [`calibrate_pivot`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PivotConfig {
    /// Fewest samples, before and after outlier rejection. Default 20 (PLUS needs more than 8
    /// equations; 20 samples keep 3σ statistics meaningful).
    pub min_samples: usize,
    /// Smallest accepted largest angle between any two sample orientations (degrees).
    /// Default 30°: the tip error grows roughly as noise / sin(range); below ~30° the
    /// sub-millimetre target is out of reach with typical optical noise.
    pub min_rotation_range_deg: f64,
    /// Largest accepted condition number (σ_max / σ_min) of the stacked system. Default 100:
    /// well-spread two-axis pivoting gives about 5–20; rotation about one axis gives 1e3 and
    /// more.
    pub max_condition_number: f64,
    /// Largest accepted RMS residual of the kept samples (mm). Default 1.0 mm: optical noise
    /// of a few tenths of a mm gives well under this; a tip that slid in the divot exceeds it.
    pub max_rms_residual_mm: f64,
    /// Outlier threshold in standard deviations of the residual norms. Default 3 (PLUS).
    pub outlier_threshold_sigma: f64,
    /// Cap on the number of reject-and-resolve rounds. Default 20.
    pub max_outlier_iterations: usize,
    /// Largest accepted fraction of rejected samples. Default 0.25: more means the capture is
    /// not one pivot, not a few glitches.
    pub max_rejected_fraction: f64,
}

impl Default for PivotConfig {
    fn default() -> Self {
        Self {
            min_samples: 20,
            min_rotation_range_deg: 30.0,
            max_condition_number: 100.0,
            max_rms_residual_mm: 1.0,
            outlier_threshold_sigma: 3.0,
            max_outlier_iterations: 20,
            max_rejected_fraction: 0.25,
        }
    }
}

/// How much the tool was rotated over the samples.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RotationCoverage {
    /// Largest rotation angle between any two sample orientations (degrees).
    pub max_angle_deg: f64,
    /// RMS rotation about the principal axis of the samples' rotations from their mean
    /// orientation (degrees).
    pub primary_axis_rms_deg: f64,
    /// RMS rotation about the second principal axis (degrees); near zero means the tool was
    /// swung about one axis only.
    pub secondary_axis_rms_deg: f64,
}

/// Result of a pivot calibration.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PivotCalibration {
    /// Tip position in the tool (marker) frame (mm).
    pub tip_offset_mm: Vector3<f64>,
    /// Pivot point in the tracker (world) frame (mm).
    pub pivot_mm: Point3<f64>,
    /// RMS of the kept samples' residuals (mm).
    pub rms_residual_mm: f64,
    /// Per-sample residual `|R_i · tip + t_i − pivot|` (mm) for every input sample, kept or not.
    pub residuals_mm: Vec<f64>,
    /// Per-sample flag: `true` if the sample was kept, `false` if rejected as an outlier.
    pub kept: Vec<bool>,
    /// Number of samples kept.
    pub samples_used: usize,
    /// Number of samples rejected as outliers.
    pub samples_rejected: usize,
    /// Rotation covered by the kept samples.
    pub rotation_coverage: RotationCoverage,
    /// Condition number σ_max / σ_min of the final system (dimensionless).
    pub condition_number: f64,
}

/// Why a pivot calibration was refused.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum PivotError {
    /// A sample holds NaN or infinity.
    #[error("pivot sample {index} is not finite")]
    NonFinite {
        /// Index of the first offending sample.
        index: usize,
    },
    /// Too few samples (before or after outlier rejection).
    #[error("too few pivot samples: {actual} usable, {required} required")]
    TooFewSamples {
        /// Minimum from [`PivotConfig::min_samples`].
        required: usize,
        /// Samples usable.
        actual: usize,
    },
    /// The tool was not rotated enough.
    #[error("too little rotation: {max_angle_deg:.1}° covered, {required_deg}° required")]
    TooLittleRotation {
        /// Largest angle between two sample orientations (degrees).
        max_angle_deg: f64,
        /// Minimum from [`PivotConfig::min_rotation_range_deg`].
        required_deg: f64,
    },
    /// The linear system is ill-conditioned (e.g. rotation about one axis only).
    #[error(
        "ill-conditioned pivot system: condition number {condition_number:.3e} > {max_condition_number}"
    )]
    IllConditioned {
        /// σ_max / σ_min of the system (infinite when singular).
        condition_number: f64,
        /// Limit from [`PivotConfig::max_condition_number`].
        max_condition_number: f64,
    },
    /// Outlier rejection removed too large a share of the samples.
    #[error(
        "{rejected} of {total} pivot samples rejected as outliers (max fraction {max_fraction})"
    )]
    TooManyRejected {
        /// Samples rejected.
        rejected: usize,
        /// Samples given.
        total: usize,
        /// Limit from [`PivotConfig::max_rejected_fraction`].
        max_fraction: f64,
    },
    /// The residual of the kept samples is too large: the tip moved in the divot.
    #[error(
        "tip slid during pivoting: RMS residual {rms_residual_mm:.3} mm > {max_rms_residual_mm} mm"
    )]
    TipSlid {
        /// RMS residual of the kept samples (mm).
        rms_residual_mm: f64,
        /// Limit from [`PivotConfig::max_rms_residual_mm`].
        max_rms_residual_mm: f64,
    },
}

/// Pivot-calibrates a tool from `world_from_tool` samples (mm) taken while pivoting its tip.
///
/// # Errors
/// [`PivotError`] as documented on its variants.
pub fn calibrate_pivot(
    world_from_tool: &[Isometry3<f64>],
    config: &PivotConfig,
) -> Result<PivotCalibration, PivotError> {
    if let Some(index) = world_from_tool.iter().position(|s| !isometry_is_finite(s)) {
        return Err(PivotError::NonFinite { index });
    }
    let required = config.min_samples.max(3);
    if world_from_tool.len() < required {
        return Err(PivotError::TooFewSamples {
            required,
            actual: world_from_tool.len(),
        });
    }
    let all_coverage = rotation_coverage(world_from_tool);
    check_rotation(&all_coverage, config)?;

    let total = world_from_tool.len();
    let mut kept = vec![true; total];
    let mut iteration = 0;
    let solution = loop {
        let used: Vec<&Isometry3<f64>> = world_from_tool
            .iter()
            .zip(&kept)
            .filter_map(|(s, &k)| k.then_some(s))
            .collect();
        if used.len() < required {
            return Err(PivotError::TooFewSamples {
                required,
                actual: used.len(),
            });
        }
        let solution = solve(&used);
        if solution.condition_number.is_nan()
            || solution.condition_number > config.max_condition_number
        {
            return Err(PivotError::IllConditioned {
                condition_number: solution.condition_number,
                max_condition_number: config.max_condition_number,
            });
        }
        iteration += 1;
        if iteration > config.max_outlier_iterations {
            break solution;
        }
        // PLUS rule: drop entries whose residual differs from the mean by > k·σ (population σ).
        let residuals: Vec<f64> = used
            .iter()
            .map(|s| residual_mm(s, &solution.tip_offset_mm, &solution.pivot_mm))
            .collect();
        let count = residuals.len() as f64;
        let mean = residuals.iter().sum::<f64>() / count;
        let sigma = (residuals.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / count).sqrt();
        let threshold = config.outlier_threshold_sigma * sigma;
        let mut rejected_any = false;
        for (used_index, flag) in kept.iter_mut().filter(|k| **k).enumerate() {
            if (residuals[used_index] - mean).abs() > threshold {
                *flag = false;
                rejected_any = true;
            }
        }
        if !rejected_any {
            break solution;
        }
    };

    let samples_used = kept.iter().filter(|k| **k).count();
    let samples_rejected = total - samples_used;
    if samples_rejected as f64 > config.max_rejected_fraction * total as f64 {
        return Err(PivotError::TooManyRejected {
            rejected: samples_rejected,
            total,
            max_fraction: config.max_rejected_fraction,
        });
    }
    let kept_poses: Vec<Isometry3<f64>> = world_from_tool
        .iter()
        .zip(&kept)
        .filter_map(|(s, &k)| k.then_some(*s))
        .collect();
    let rotation_coverage = rotation_coverage(&kept_poses);
    check_rotation(&rotation_coverage, config)?;

    let residuals_mm: Vec<f64> = world_from_tool
        .iter()
        .map(|s| residual_mm(s, &solution.tip_offset_mm, &solution.pivot_mm))
        .collect();
    let kept_sq: f64 = residuals_mm
        .iter()
        .zip(&kept)
        .filter_map(|(r, &k)| k.then_some(r * r))
        .sum();
    let rms_residual_mm = (kept_sq / samples_used as f64).sqrt();
    if rms_residual_mm.is_nan() || rms_residual_mm > config.max_rms_residual_mm {
        return Err(PivotError::TipSlid {
            rms_residual_mm,
            max_rms_residual_mm: config.max_rms_residual_mm,
        });
    }
    Ok(PivotCalibration {
        tip_offset_mm: solution.tip_offset_mm,
        pivot_mm: solution.pivot_mm,
        rms_residual_mm,
        residuals_mm,
        kept,
        samples_used,
        samples_rejected,
        rotation_coverage,
        condition_number: solution.condition_number,
    })
}

fn check_rotation(coverage: &RotationCoverage, config: &PivotConfig) -> Result<(), PivotError> {
    if coverage.max_angle_deg < config.min_rotation_range_deg {
        return Err(PivotError::TooLittleRotation {
            max_angle_deg: coverage.max_angle_deg,
            required_deg: config.min_rotation_range_deg,
        });
    }
    Ok(())
}

struct Solution {
    tip_offset_mm: Vector3<f64>,
    pivot_mm: Point3<f64>,
    condition_number: f64,
}

fn residual_mm(world_from_tool: &Isometry3<f64>, tip: &Vector3<f64>, pivot: &Point3<f64>) -> f64 {
    (world_from_tool * Point3::from(*tip) - pivot).norm()
}

fn solve(samples: &[&Isometry3<f64>]) -> Solution {
    let rows = 3 * samples.len();
    let mut a = DMatrix::<f64>::zeros(rows, 6);
    let mut b = DVector::<f64>::zeros(rows);
    for (i, sample) in samples.iter().enumerate() {
        let r = sample.rotation.to_rotation_matrix().into_inner();
        a.view_mut((3 * i, 0), (3, 3)).copy_from(&r);
        a.view_mut((3 * i, 3), (3, 3))
            .copy_from(&(-Matrix3::<f64>::identity()));
        b.rows_mut(3 * i, 3)
            .copy_from(&(-sample.translation.vector));
    }
    let svd = a.svd(true, true);
    let max = svd.singular_values.max();
    let min = svd.singular_values.min();
    let condition_number = if min > 0.0 { max / min } else { f64::INFINITY };
    // `solve` only fails without U/Vᵀ, which were requested; fall back to zeros defensively
    // (the condition check has already refused singular systems in practice).
    let x = svd
        .solve(&b, max * f64::EPSILON * rows as f64)
        .unwrap_or_else(|_| DVector::zeros(6));
    Solution {
        tip_offset_mm: Vector3::new(x[0], x[1], x[2]),
        pivot_mm: Point3::new(x[3], x[4], x[5]),
        condition_number,
    }
}

/// Rotation covered by a set of poses: the largest pairwise angle, and the RMS rotation about
/// the two principal axes of the rotation vectors `log(R_i · R̄⁻¹)` (world frame) about the
/// Markley mean orientation `R̄`.
#[must_use]
pub fn rotation_coverage(poses: &[Isometry3<f64>]) -> RotationCoverage {
    let rotations: Vec<UnitQuaternion<f64>> = poses.iter().map(|p| p.rotation).collect();
    let mut max_angle: f64 = 0.0;
    for (i, a) in rotations.iter().enumerate() {
        for b in &rotations[i + 1..] {
            max_angle = max_angle.max(a.angle_to(b));
        }
    }
    let (primary, secondary) = match markley_average(&rotations) {
        Some(mean) if !rotations.is_empty() => {
            let mut scatter = Matrix3::<f64>::zeros();
            for r in &rotations {
                let w = (r * mean.inverse()).scaled_axis();
                scatter += w * w.transpose();
            }
            scatter /= rotations.len() as f64;
            let mut eigenvalues: Vec<f64> =
                scatter.symmetric_eigenvalues().iter().copied().collect();
            eigenvalues.sort_by(|a, b| b.total_cmp(a));
            (
                eigenvalues[0].max(0.0).sqrt().to_degrees(),
                eigenvalues[1].max(0.0).sqrt().to_degrees(),
            )
        }
        _ => (0.0, 0.0),
    };
    RotationCoverage {
        max_angle_deg: max_angle.to_degrees(),
        primary_axis_rms_deg: primary,
        secondary_axis_rms_deg: secondary,
    }
}
