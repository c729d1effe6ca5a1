//! Predicted target registration error (TRE) from the fiducial configuration.
//!
//! Method: Fitzpatrick, West & Maurer (1998), "Predicting error in rigid-body point-based
//! registration", IEEE TMI 17(5), eq. 46:
//! `⟨TRE²(r)⟩ ≈ (⟨FLE²⟩ / N) · (1 + (1/3) Σ_k d_k² / f_k²)`, where the k are the principal axes
//! of the fiducial configuration, `d_k` is the target's distance from axis k and `f_k` the RMS
//! distance of the fiducials from axis k. FLE is estimated from the observed FRE with the same
//! paper's `⟨FRE²⟩ ≈ (1 − 2/N) ⟨FLE²⟩` (eq. 10).
//!
//! Assumptions (from the paper): FLE independent, identically distributed and isotropic, small
//! compared with the configuration; the result is an expectation over many registrations, not
//! a bound for one. All quantities in mm; the target is given in the same frame as the
//! fiducials (distances are rigid-invariant, so either registration space works).

use nalgebra::{Matrix3, Point3};
use serde::Serialize;

use crate::geometry::principal_axes;

/// The geometry of a fiducial set that Fitzpatrick's formula needs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FiducialConfiguration {
    /// Centroid of the fiducials (mm, frame of the fiducials).
    pub centroid_mm: Point3<f64>,
    /// Principal axes of the fiducials, as columns (unit vectors, descending extent).
    pub principal_axes: Matrix3<f64>,
    /// RMS distance of the fiducials from each principal axis, `f_k` (mm).
    pub rms_distance_from_axis_mm: [f64; 3],
    /// Number of fiducials, `N`.
    pub fiducial_count: usize,
}

impl FiducialConfiguration {
    /// Describes a fiducial set; `None` for fewer than 3 points, non-finite input, or a
    /// collinear set (some `f_k` = 0, where the formula does not apply).
    #[must_use]
    pub fn new(fiducials_mm: &[Point3<f64>]) -> Option<Self> {
        if fiducials_mm.len() < 3 || !fiducials_mm.iter().all(crate::geometry::point_is_finite) {
            return None;
        }
        let (extents, axes) = principal_axes(fiducials_mm)?;
        let variances = extents.map(|e| e * e);
        let total: f64 = variances.iter().sum();
        // Mean squared distance from axis k = total variance minus the variance along k.
        let rms = variances.map(|v| (total - v).max(0.0).sqrt());
        if rms.iter().any(|f| f.is_nan() || *f <= 0.0) {
            return None;
        }
        Some(Self {
            centroid_mm: crate::geometry::centroid(fiducials_mm)?,
            principal_axes: axes,
            rms_distance_from_axis_mm: rms,
            fiducial_count: fiducials_mm.len(),
        })
    }

    /// Expected RMS TRE (mm) at `target_mm` for an RMS fiducial localisation error
    /// `fle_rms_mm` (the root of ⟨FLE²⟩, 3-D).
    #[must_use]
    pub fn predicted_tre_rms_mm(&self, target_mm: &Point3<f64>, fle_rms_mm: f64) -> f64 {
        let offset = target_mm - self.centroid_mm;
        let offset_sq = offset.norm_squared();
        let mut sum = 0.0;
        for k in 0..3 {
            let along = offset.dot(&self.principal_axes.column(k));
            let d_sq = (offset_sq - along * along).max(0.0);
            let f = self.rms_distance_from_axis_mm[k];
            sum += d_sq / (f * f);
        }
        let n = self.fiducial_count as f64;
        (fle_rms_mm * fle_rms_mm / n * (1.0 + sum / 3.0)).sqrt()
    }
}

/// Estimated RMS FLE (mm) from an observed RMS FRE: `FLE = FRE / √(1 − 2/N)`.
/// `None` for N ≤ 2, where FRE is zero whatever the FLE.
#[must_use]
pub fn fle_rms_from_fre_mm(fre_rms_mm: f64, fiducial_count: usize) -> Option<f64> {
    if fiducial_count <= 2 {
        return None;
    }
    let n = fiducial_count as f64;
    Some(fre_rms_mm / (1.0 - 2.0 / n).sqrt())
}
