//! Rigid paired-point registration of model landmarks to captured patient landmarks.
//!
//! Method: closed-form least squares by SVD (Arun, Huang & Blostein 1987), with Umeyama's (1991)
//! reflection correction so the result is always a proper rotation (`det R = +1`), even for
//! planar or mirrored input; rigid only, no scale. See [`crate::geometry::fit_rigid`].
//!
//! Reported quality:
//! - FRE: RMS distance between the registered model landmarks and the captures, and each
//!   point's residual.
//! - Leave-one-out error: for each point, register with the other N−1 and measure the error at
//!   the held-out point, an empirical TRE at a fiducial (needs N ≥ 4).
//! - Predicted TRE anywhere ([`super::fle_tre`]): by default from the configuration and the
//!   FLE estimated from FRE (Fitzpatrick, West & Maurer 1998: isotropic, independent FLE);
//!   with [`register_paired_points_with_fle`], from each capture's own FLE covariance and the
//!   errors the captures share (Danilchenko & Fitzpatrick 2011, first order). Which one was
//!   used is [`PairedPointRegistration::tre_model`].
//! - Outlier flags. Rule: point i is flagged when its residual exceeds
//!   `outlier_factor × median(residuals)`, or its leave-one-out error exceeds
//!   `outlier_factor × median(leave-one-out errors)`, and in either case also exceeds the
//!   absolute floor `min_outlier_error_mm` (so a well-registered set with tiny residuals is not
//!   flagged for noise). The leave-one-out test catches a bad point the fit has partly absorbed.
//!
//! Assumes the i-th model landmark corresponds to the i-th capture.

use nalgebra::{Isometry3, Point3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::fle_tre::{
    FiducialConfiguration, FleModel, FleModelError, TrePrediction, TrePredictionModel,
    expected_fre_rms_mm, fle_rms_from_fre_mm, predict_tre_first_order,
};
use crate::geometry::{fit_rigid, point_is_finite, principal_axes};

/// Thresholds for [`register_paired_points`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RegistrationConfig {
    /// Smallest accepted ratio σ₂/σ₁ of the centred point set's two largest singular values.
    /// Default 0.05: a set whose second extent is under 5 % of its first is nearly collinear and
    /// the rotation about that line is undetermined. Planar sets (σ₃ = 0) are fine.
    pub min_singular_value_ratio: f64,
    /// Outlier factor over the median residual / leave-one-out error. Default 3.
    pub outlier_factor: f64,
    /// Floor below which no point is flagged (mm). Default 2.0 mm, about twice a typical
    /// landmark localisation error.
    pub min_outlier_error_mm: f64,
}

impl Default for RegistrationConfig {
    fn default() -> Self {
        Self {
            min_singular_value_ratio: 0.05,
            outlier_factor: 3.0,
            min_outlier_error_mm: 2.0,
        }
    }
}

/// Which of the two point sets an error refers to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum PointSet {
    /// Model landmarks (image space).
    Image,
    /// Captured landmarks (patient-reference frame).
    Reference,
}

/// Result of a paired-point registration.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PairedPointRegistration {
    /// Maps image (model) coordinates to patient-reference coordinates (mm).
    pub reference_from_image: Isometry3<f64>,
    /// Fiducial registration error, RMS over the points (mm).
    pub fre_mm: f64,
    /// Per-point residual `|reference_from_image · image_i − reference_i|` (mm).
    pub residuals_mm: Vec<f64>,
    /// Per-point leave-one-out error (mm); `None` when N − 1 points cannot register (N = 3, or
    /// the remaining points are degenerate).
    pub leave_one_out_errors_mm: Vec<Option<f64>>,
    /// Indices of points flagged as outliers (see the module doc for the rule).
    pub outliers: Vec<usize>,
    /// FLE estimated from FRE, RMS (mm).
    pub estimated_fle_mm: f64,
    /// Smaller of the two sets' σ₂/σ₁ ratios (dimensionless).
    pub singular_value_ratio: f64,
    /// The model landmarks' configuration, for TRE prediction (image frame).
    pub fiducials: FiducialConfiguration,
    /// The model landmarks as registered (`reference_from_image · image_i`, reference frame),
    /// where the first-order prediction linearises the fit.
    pub registered_fiducials_mm: Vec<Point3<f64>>,
    /// The captures' FLE model (reference frame), when given
    /// ([`register_paired_points_with_fle`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fle_model: Option<FleModel>,
    /// Expected RMS FRE under [`Self::fle_model`] (mm); compare with [`Self::fre_mm`]: far
    /// above it, the model misses an error source.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub expected_fre_mm: Option<f64>,
    /// The model [`Self::predicted_tre_mm`] uses.
    pub tre_model: TrePredictionModel,
}

impl PairedPointRegistration {
    /// Predicted RMS TRE (mm) at a target given in image (model) coordinates, with
    /// [`Self::tre_model`]: the captures' FLE model when one was given, else the fiducial
    /// configuration and the FLE estimated from FRE (Fitzpatrick 1998).
    #[must_use]
    pub fn predicted_tre_mm(&self, target_in_image_mm: &Point3<f64>) -> f64 {
        match self.predicted_tre(target_in_image_mm) {
            Some(p) => p.rms_mm,
            None => self.predicted_tre_fwm_mm(target_in_image_mm),
        }
    }

    /// Fitzpatrick, West & Maurer's prediction (FLE from FRE) whatever the model in force.
    #[must_use]
    pub fn predicted_tre_fwm_mm(&self, target_in_image_mm: &Point3<f64>) -> f64 {
        self.fiducials
            .predicted_tre_rms_mm(target_in_image_mm, self.estimated_fle_mm)
    }

    /// The first-order prediction with the captures' FLE model: the TRE's covariance (mm²,
    /// patient-reference frame) and RMS at a target in image coordinates; `None` without an
    /// FLE model.
    #[must_use]
    pub fn predicted_tre(&self, target_in_image_mm: &Point3<f64>) -> Option<TrePrediction> {
        let fle = self.fle_model.as_ref()?;
        let target = self.reference_from_image * target_in_image_mm;
        predict_tre_first_order(&self.registered_fiducials_mm, fle, &target).ok()
    }
}

/// Why a registration was refused.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum RegistrationError {
    /// Fewer than 3 point pairs.
    #[error("too few point pairs for registration: {actual} given, {required} required")]
    TooFewPoints {
        /// Always 3.
        required: usize,
        /// Pairs given.
        actual: usize,
    },
    /// The two sets differ in size.
    #[error("mismatched point counts: {image} model landmarks, {reference} captures")]
    MismatchedCounts {
        /// Model landmark count.
        image: usize,
        /// Capture count.
        reference: usize,
    },
    /// A point holds NaN or infinity.
    #[error("{set:?} point {index} is not finite")]
    NonFinite {
        /// The set holding the point.
        set: PointSet,
        /// Index of the first offending point.
        index: usize,
    },
    /// The points are (nearly) collinear or coincident.
    #[error(
        "{set:?} points are degenerate (collinear): σ₂/σ₁ = {singular_value_ratio:.4} < {min_ratio}"
    )]
    Degenerate {
        /// The degenerate set.
        set: PointSet,
        /// Its σ₂/σ₁ ratio.
        singular_value_ratio: f64,
        /// Limit from [`RegistrationConfig::min_singular_value_ratio`].
        min_ratio: f64,
    },
    /// The FLE model given does not fit the points.
    #[error("FLE model: {0}")]
    FleModel(#[from] FleModelError),
}

/// Registers model landmarks (image space, mm) to captured landmarks (patient-reference frame,
/// mm), pairwise by index. TRE is predicted with Fitzpatrick, West & Maurer (FLE from FRE).
///
/// # Errors
/// [`RegistrationError`] as documented on its variants.
pub fn register_paired_points(
    image_points_mm: &[Point3<f64>],
    reference_points_mm: &[Point3<f64>],
    config: &RegistrationConfig,
) -> Result<PairedPointRegistration, RegistrationError> {
    register(image_points_mm, reference_points_mm, config, None)
}

/// As [`register_paired_points`], with each capture's FLE model (patient-reference frame, one
/// covariance per point pair in the same order, plus shared terms; see
/// [`super::fle_model`] for where it comes from): TRE is predicted to first order from it
/// (Danilchenko & Fitzpatrick 2011), [`PairedPointRegistration::expected_fre_mm`] is filled.
///
/// # Errors
/// [`RegistrationError`]; [`RegistrationError::FleModel`] when the model does not fit the
/// points (count, non-finite or non-PSD covariance).
pub fn register_paired_points_with_fle(
    image_points_mm: &[Point3<f64>],
    reference_points_mm: &[Point3<f64>],
    config: &RegistrationConfig,
    fle: FleModel,
) -> Result<PairedPointRegistration, RegistrationError> {
    register(image_points_mm, reference_points_mm, config, Some(fle))
}

fn register(
    image_points_mm: &[Point3<f64>],
    reference_points_mm: &[Point3<f64>],
    config: &RegistrationConfig,
    fle: Option<FleModel>,
) -> Result<PairedPointRegistration, RegistrationError> {
    if image_points_mm.len() != reference_points_mm.len() {
        return Err(RegistrationError::MismatchedCounts {
            image: image_points_mm.len(),
            reference: reference_points_mm.len(),
        });
    }
    if image_points_mm.len() < 3 {
        return Err(RegistrationError::TooFewPoints {
            required: 3,
            actual: image_points_mm.len(),
        });
    }
    for (set, points) in [
        (PointSet::Image, image_points_mm),
        (PointSet::Reference, reference_points_mm),
    ] {
        if let Some(index) = points.iter().position(|p| !point_is_finite(p)) {
            return Err(RegistrationError::NonFinite { set, index });
        }
    }
    // NaN-safe: a NaN ratio is not acceptable.
    let acceptable = |ratio: f64| ratio >= config.min_singular_value_ratio;
    let image_ratio = singular_value_ratio(image_points_mm);
    let reference_ratio = singular_value_ratio(reference_points_mm);
    for (set, ratio) in [
        (PointSet::Image, image_ratio),
        (PointSet::Reference, reference_ratio),
    ] {
        if !acceptable(ratio) {
            return Err(RegistrationError::Degenerate {
                set,
                singular_value_ratio: ratio,
                min_ratio: config.min_singular_value_ratio,
            });
        }
    }
    let degenerate = |set, singular_value_ratio| RegistrationError::Degenerate {
        set,
        singular_value_ratio,
        min_ratio: config.min_singular_value_ratio,
    };
    if let Some(fle) = &fle {
        fle.validate(image_points_mm.len())?;
    }
    let reference_from_image = fit_rigid(image_points_mm, reference_points_mm)
        .ok_or_else(|| degenerate(PointSet::Image, image_ratio))?;
    let fiducials = FiducialConfiguration::new(image_points_mm)
        .ok_or_else(|| degenerate(PointSet::Image, image_ratio))?;

    let residuals_mm: Vec<f64> = image_points_mm
        .iter()
        .zip(reference_points_mm)
        .map(|(i, r)| (reference_from_image * i - r).norm())
        .collect();
    let n = residuals_mm.len();
    let fre_mm = (residuals_mm.iter().map(|r| r * r).sum::<f64>() / n as f64).sqrt();
    let estimated_fle_mm = fle_rms_from_fre_mm(fre_mm, n).unwrap_or(f64::NAN);

    let leave_one_out_errors_mm: Vec<Option<f64>> = (0..n)
        .map(|held_out| {
            if n < 4 {
                return None;
            }
            let image: Vec<Point3<f64>> = skip_index(image_points_mm, held_out);
            let reference: Vec<Point3<f64>> = skip_index(reference_points_mm, held_out);
            if !(acceptable(singular_value_ratio(&image))
                && acceptable(singular_value_ratio(&reference)))
            {
                return None;
            }
            let fit = fit_rigid(&image, &reference)?;
            Some((fit * image_points_mm[held_out] - reference_points_mm[held_out]).norm())
        })
        .collect();

    let residual_median = median(residuals_mm.iter().copied());
    let loo_median = median(leave_one_out_errors_mm.iter().flatten().copied());
    let is_large = |value: f64, median: Option<f64>| {
        median.is_some_and(|m| value > config.outlier_factor * m)
            && value > config.min_outlier_error_mm
    };
    let outliers: Vec<usize> = (0..n)
        .filter(|&i| {
            is_large(residuals_mm[i], residual_median)
                || leave_one_out_errors_mm[i].is_some_and(|e| is_large(e, loo_median))
        })
        .collect();

    let registered_fiducials_mm: Vec<Point3<f64>> = image_points_mm
        .iter()
        .map(|p| reference_from_image * p)
        .collect();
    let expected_fre_mm = match &fle {
        Some(model) => Some(expected_fre_rms_mm(&registered_fiducials_mm, model)?),
        None => None,
    };
    let tre_model = if fle.is_some() {
        TrePredictionModel::DanilchenkoFitzpatrick2011
    } else {
        TrePredictionModel::FitzpatrickWestMaurer1998
    };
    Ok(PairedPointRegistration {
        reference_from_image,
        fre_mm,
        residuals_mm,
        leave_one_out_errors_mm,
        outliers,
        estimated_fle_mm,
        singular_value_ratio: image_ratio.min(reference_ratio),
        fiducials,
        registered_fiducials_mm,
        fle_model: fle,
        expected_fre_mm,
        tre_model,
    })
}

/// σ₂/σ₁ of the centred point set (0 for collinear or coincident points).
fn singular_value_ratio(points: &[Point3<f64>]) -> f64 {
    match principal_axes(points) {
        Some((extents, _)) if extents[0] > 0.0 => extents[1] / extents[0],
        _ => 0.0,
    }
}

fn skip_index(points: &[Point3<f64>], skipped: usize) -> Vec<Point3<f64>> {
    points
        .iter()
        .enumerate()
        .filter_map(|(i, p)| (i != skipped).then_some(*p))
        .collect()
}

fn median(values: impl Iterator<Item = f64>) -> Option<f64> {
    let mut sorted: Vec<f64> = values.collect();
    if sorted.is_empty() {
        return None;
    }
    sorted.sort_by(f64::total_cmp);
    let mid = sorted.len() / 2;
    Some(if sorted.len() % 2 == 0 {
        0.5 * (sorted[mid - 1] + sorted[mid])
    } else {
        sorted[mid]
    })
}
