//! Predicted target registration error (TRE) from the fiducial configuration.
//!
//! Two methods; [`TrePredictionModel`] names the one a registration used.
//!
//! **Isotropic FLE** ([`FiducialConfiguration::predicted_tre_rms_mm`]). Method: Fitzpatrick, West & Maurer (1998), "Predicting error in rigid-body point-based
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
//!
//! **Per-fiducial, anisotropic and correlated FLE** ([`predict_tre_first_order`]). Method:
//! Danilchenko & Fitzpatrick (2011), "General approach to first-order error prediction in
//! rigid point registration", IEEE TMI 30(3):679–693, with error in the measured space only:
//! each fiducial has its own 3x3 FLE covariance ([`FleModel`]), and errors shared by all
//! fiducials (a camera's focal length, a tool's tip offset) are carried as
//! [`SharedFleTerm`]s with per-fiducial sensitivities, so their correlation is kept. Returns
//! the TRE's 3x3 covariance and RMS at a target, and the expected FRE (a check of the model
//! against the observed FRE). It equals the isotropic formula for identical isotropic FLE.

use nalgebra::{Matrix3, Point3, Vector3};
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

// ---------------------------------------------------------------------------------------------
// First-order prediction for anisotropic, inhomogeneous and correlated FLE.
// ---------------------------------------------------------------------------------------------

/// Which model produced a predicted TRE.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
pub enum TrePredictionModel {
    /// Fitzpatrick, West & Maurer 1998: isotropic, independent, identical FLE whose RMS is
    /// estimated from the observed FRE ([`FiducialConfiguration::predicted_tre_rms_mm`]).
    FitzpatrickWestMaurer1998,
    /// Danilchenko & Fitzpatrick 2011, first order: each fiducial's own 3x3 FLE covariance,
    /// plus error sources shared by all fiducials ([`predict_tre_first_order`]).
    DanilchenkoFitzpatrick2011,
}

impl TrePredictionModel {
    /// Short name for reports.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::FitzpatrickWestMaurer1998 => {
                "Fitzpatrick-West-Maurer 1998 (isotropic FLE from FRE)"
            }
            Self::DanilchenkoFitzpatrick2011 => {
                "Danilchenko-Fitzpatrick 2011 (first order, per-fiducial FLE covariance)"
            }
        }
    }
}

/// An error source common to every fiducial: an uncertain scalar θ (zero mean, standard
/// uncertainty `sigma`) that moves fiducial `i` by `sensitivity_mm[i] · θ`. Because the same θ
/// moves all of them, it makes their errors correlated (GUM, correlated input quantities),
/// which a per-fiducial covariance cannot express. Examples: a relative focal-length error of
/// the camera (θ dimensionless, sensitivity in mm per unit), one component of the tool's
/// tip-offset error (θ in mm, sensitivity dimensionless).
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct SharedFleTerm {
    /// What the term is (for reports), e.g. `"focal length"`.
    pub name: String,
    /// Standard uncertainty of θ, in θ's unit.
    pub sigma: f64,
    /// Per fiducial, the displacement per unit θ (mm per θ unit, frame of the fiducials' FLE).
    pub sensitivity_mm: Vec<Vector3<f64>>,
}

/// The fiducial localisation error of a set of `N` fiducials, in the frame they were measured
/// in (for a landmark registration: the patient-reference frame of the captures):
/// `FLE_i = ε_i + Σ_s g_{s,i} θ_s`, the `ε_i` independent with covariance
/// `independent_covariance_mm2[i]`, the `θ_s` the [`SharedFleTerm`]s, all zero mean.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct FleModel {
    /// Per fiducial, the covariance of its independent error (mm², symmetric, PSD).
    pub independent_covariance_mm2: Vec<Matrix3<f64>>,
    /// Errors shared by the fiducials.
    pub shared: Vec<SharedFleTerm>,
}

/// Why an FLE model cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FleModelError {
    /// The model describes a different number of fiducials.
    #[error("FLE model for {model} fiducials, registration has {fiducials}")]
    CountMismatch {
        /// Fiducials in the model (or in the shared term `term`).
        model: usize,
        /// Fiducials registered.
        fiducials: usize,
    },
    /// A covariance is not finite, not symmetric or has a negative eigenvalue.
    #[error("FLE covariance of fiducial {index} is not a finite positive semi-definite matrix")]
    NotPositiveSemiDefinite {
        /// The fiducial.
        index: usize,
    },
    /// A shared term has a non-finite or negative sigma or a non-finite sensitivity.
    #[error("shared FLE term {name:?}: sigma or sensitivity not finite (or sigma negative)")]
    BadSharedTerm {
        /// The term's name.
        name: String,
    },
    /// The fiducials are too few or collinear (the rotation is undetermined).
    #[error("fiducials are fewer than 3, not finite, or collinear")]
    DegenerateConfiguration,
}

impl FleModel {
    /// Isotropic, independent, identical FLE of RMS `fle_rms_mm` (3-D) for `count` fiducials:
    /// the assumption of Fitzpatrick, West & Maurer 1998.
    #[must_use]
    pub fn isotropic(count: usize, fle_rms_mm: f64) -> Self {
        let variance = fle_rms_mm * fle_rms_mm / 3.0;
        Self {
            independent_covariance_mm2: vec![Matrix3::identity() * variance; count],
            shared: Vec::new(),
        }
    }

    /// Number of fiducials described.
    #[must_use]
    pub fn fiducial_count(&self) -> usize {
        self.independent_covariance_mm2.len()
    }

    /// Total (independent + shared) covariance of fiducial `index`'s FLE (mm²).
    #[must_use]
    pub fn total_covariance_mm2(&self, index: usize) -> Option<Matrix3<f64>> {
        let mut c = *self.independent_covariance_mm2.get(index)?;
        for term in &self.shared {
            let g = term.sensitivity_mm.get(index)?;
            c += g * g.transpose() * (term.sigma * term.sigma);
        }
        Some(c)
    }

    /// RMS FLE (mm, 3-D) the model implies: `sqrt(mean_i trace Σ_i)`, shared terms included.
    #[must_use]
    pub fn rms_fle_mm(&self) -> f64 {
        let n = self.fiducial_count();
        if n == 0 {
            return f64::NAN;
        }
        let sum: f64 = (0..n)
            .filter_map(|i| self.total_covariance_mm2(i))
            .map(|c| c.trace())
            .sum();
        (sum / n as f64).max(0.0).sqrt()
    }

    /// Checks sizes, finiteness and positive semi-definiteness for `fiducials` fiducials.
    ///
    /// # Errors
    /// [`FleModelError`] naming the offending fiducial or term.
    pub fn validate(&self, fiducials: usize) -> Result<(), FleModelError> {
        if self.fiducial_count() != fiducials {
            return Err(FleModelError::CountMismatch {
                model: self.fiducial_count(),
                fiducials,
            });
        }
        for (index, c) in self.independent_covariance_mm2.iter().enumerate() {
            let finite = c.iter().all(|v| v.is_finite());
            let scale = c.abs().max().max(f64::MIN_POSITIVE);
            let symmetric = (c - c.transpose()).abs().max() <= 1e-9 * scale;
            let psd = finite
                && symmetric
                && c.symmetric_eigenvalues()
                    .iter()
                    .all(|&e| e >= -1e-9 * scale);
            if !psd {
                return Err(FleModelError::NotPositiveSemiDefinite { index });
            }
        }
        for term in &self.shared {
            if term.sensitivity_mm.len() != fiducials {
                return Err(FleModelError::CountMismatch {
                    model: term.sensitivity_mm.len(),
                    fiducials,
                });
            }
            let ok = term.sigma.is_finite()
                && term.sigma >= 0.0
                && term
                    .sensitivity_mm
                    .iter()
                    .all(|g| g.iter().all(|v| v.is_finite()));
            if !ok {
                return Err(FleModelError::BadSharedTerm {
                    name: term.name.clone(),
                });
            }
        }
        Ok(())
    }
}

/// A predicted target registration error.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TrePrediction {
    /// Covariance of the target's error (mm², frame of the fiducials' FLE).
    pub covariance_mm2: Matrix3<f64>,
    /// Expected RMS TRE, `sqrt(trace covariance)` (mm).
    pub rms_mm: f64,
    /// The model used.
    pub model: TrePredictionModel,
}

/// First-order TRE covariance at `target_mm` for a rigid point registration whose fiducials,
/// at `fiducials_mm`, are measured with the error model `fle`; everything in the frame the
/// fiducials were measured in (for a landmark registration: `reference_from_image` applied to
/// the model landmarks and to the target).
///
/// Method: Danilchenko & Fitzpatrick (2011), "General approach to first-order error
/// prediction in rigid point registration", IEEE TMI 30(3):679–693, for the case of error in
/// one of the two spaces. Linearising the least-squares rigid fit about the true pose, with
/// `q_i` the fiducials relative to their centroid, `M = Σ_i (|q_i|² I − q_i q_iᵀ)` and `s` the
/// target relative to the centroid, the fitted rotation `ω = M⁻¹ Σ_i q_i × e_i` and translation
/// `τ = ē` move the target by `δ = Σ_i A_i e_i`, `A_i = I/N − [s]× M⁻¹ [q_i]×`. Hence
/// `cov δ = Σ_i A_i Σ_i A_iᵀ + Σ_s σ_s² (Σ_i A_i g_{s,i})(Σ_i A_i g_{s,i})ᵀ`. For
/// `Σ_i = (FLE²/3) I` and no shared terms this equals Fitzpatrick, West & Maurer's eq. 46
/// exactly (same first order).
///
/// Assumes errors small against the configuration (first order) and zero mean; a bias that
/// is not among the shared terms is not predicted.
///
/// # Errors
/// [`FleModelError`] for a model that does not fit the fiducials, or a degenerate
/// configuration.
pub fn predict_tre_first_order(
    fiducials_mm: &[Point3<f64>],
    fle: &FleModel,
    target_mm: &Point3<f64>,
) -> Result<TrePrediction, FleModelError> {
    let map = FirstOrderMap::new(fiducials_mm, fle)?;
    let covariance_mm2 = map.target_covariance_mm2(fle, target_mm);
    Ok(TrePrediction {
        covariance_mm2,
        rms_mm: covariance_mm2.trace().max(0.0).sqrt(),
        model: TrePredictionModel::DanilchenkoFitzpatrick2011,
    })
}

/// Expected RMS FRE (mm) under `fle`, first order (same linearisation as
/// [`predict_tre_first_order`]; the residual at fiducial `j` is `Σ_i (A_i(q_j) − δ_ij I) e_i`).
/// Comparing it with the observed FRE checks the FLE model: an observed FRE far above it says
/// the model misses an error source.
///
/// # Errors
/// As [`predict_tre_first_order`].
pub fn expected_fre_rms_mm(
    fiducials_mm: &[Point3<f64>],
    fle: &FleModel,
) -> Result<f64, FleModelError> {
    let map = FirstOrderMap::new(fiducials_mm, fle)?;
    let n = fiducials_mm.len();
    let mut sum = 0.0;
    for (j, fiducial) in fiducials_mm.iter().enumerate() {
        let a = map.gains(fiducial);
        let mut c = Matrix3::zeros();
        for (i, a_i) in a.iter().enumerate() {
            let b = if i == j {
                a_i - Matrix3::identity()
            } else {
                *a_i
            };
            c += b * fle.independent_covariance_mm2[i] * b.transpose();
        }
        for term in &fle.shared {
            let mut v = Vector3::zeros();
            for (i, a_i) in a.iter().enumerate() {
                let b = if i == j {
                    a_i - Matrix3::identity()
                } else {
                    *a_i
                };
                v += b * term.sensitivity_mm[i];
            }
            c += v * v.transpose() * (term.sigma * term.sigma);
        }
        sum += c.trace();
    }
    Ok((sum / n as f64).max(0.0).sqrt())
}

/// The linearised fit: centroid, centred fiducials and `M⁻¹`.
struct FirstOrderMap {
    centroid_mm: Point3<f64>,
    centred_mm: Vec<Vector3<f64>>,
    m_inverse: Matrix3<f64>,
}

impl FirstOrderMap {
    fn new(fiducials_mm: &[Point3<f64>], fle: &FleModel) -> Result<Self, FleModelError> {
        if fiducials_mm.len() < 3 || !fiducials_mm.iter().all(crate::geometry::point_is_finite) {
            return Err(FleModelError::DegenerateConfiguration);
        }
        fle.validate(fiducials_mm.len())?;
        let centroid_mm = crate::geometry::centroid(fiducials_mm)
            .ok_or(FleModelError::DegenerateConfiguration)?;
        let centred_mm: Vec<Vector3<f64>> = fiducials_mm.iter().map(|p| p - centroid_mm).collect();
        let mut m = Matrix3::zeros();
        for q in &centred_mm {
            m += Matrix3::identity() * q.norm_squared() - q * q.transpose();
        }
        // Collinear points make M singular (no rotation about their line is measured).
        let eigen = m.symmetric_eigenvalues();
        let largest = eigen.max();
        if largest.is_nan() || largest <= 0.0 || eigen.min() <= 1e-12 * largest {
            return Err(FleModelError::DegenerateConfiguration);
        }
        let m_inverse = m
            .try_inverse()
            .ok_or(FleModelError::DegenerateConfiguration)?;
        Ok(Self {
            centroid_mm,
            centred_mm,
            m_inverse,
        })
    }

    /// `A_i` for a target at `target_mm`.
    fn gains(&self, target_mm: &Point3<f64>) -> Vec<Matrix3<f64>> {
        let n = self.centred_mm.len() as f64;
        let s = (target_mm - self.centroid_mm).cross_matrix();
        self.centred_mm
            .iter()
            .map(|q| Matrix3::identity() / n - s * self.m_inverse * q.cross_matrix())
            .collect()
    }

    fn target_covariance_mm2(&self, fle: &FleModel, target_mm: &Point3<f64>) -> Matrix3<f64> {
        let a = self.gains(target_mm);
        let mut c = Matrix3::zeros();
        for (a_i, sigma_i) in a.iter().zip(&fle.independent_covariance_mm2) {
            c += a_i * sigma_i * a_i.transpose();
        }
        for term in &fle.shared {
            let v: Vector3<f64> = a
                .iter()
                .zip(&term.sensitivity_mm)
                .map(|(a_i, g)| a_i * g)
                .sum();
            c += v * v.transpose() * (term.sigma * term.sigma);
        }
        // Symmetrise against rounding.
        (c + c.transpose()) * 0.5
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::fit_rigid;
    use crate::test_noise::Noise as Normal;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};

    fn head_like_fiducials() -> Vec<Point3<f64>> {
        vec![
            Point3::new(0.0, 95.0, 20.0),
            Point3::new(0.0, 0.0, 110.0),
            Point3::new(0.0, -100.0, 10.0),
            Point3::new(75.0, 5.0, -5.0),
            Point3::new(-75.0, 5.0, -5.0),
            Point3::new(35.0, 80.0, 55.0),
        ]
    }

    /// Relative agreement asked of the Monte-Carlo check: 6000 trials give the RMS to about
    /// 1 % (σ of an RMS over n draws ≈ 1/√(2n) relative per component); first-order error at
    /// FLE/configuration ≈ 1/100 is far smaller.
    const MONTE_CARLO_TOLERANCE: f64 = 0.04;

    #[test]
    fn first_order_equals_fitzpatrick_west_maurer_for_isotropic_identical_fle() {
        let fiducials = head_like_fiducials();
        let config = FiducialConfiguration::new(&fiducials).unwrap();
        let fle = FleModel::isotropic(fiducials.len(), 0.8);
        for target in [
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(20.0, -40.0, 60.0),
            Point3::new(-150.0, 200.0, -80.0),
        ] {
            let fwm = config.predicted_tre_rms_mm(&target, 0.8);
            let first = predict_tre_first_order(&fiducials, &fle, &target).unwrap();
            assert!(
                (first.rms_mm - fwm).abs() <= 1e-12 * fwm,
                "target {target:?}: first order {} vs FWM {fwm}",
                first.rms_mm
            );
        }
        // FWM eq. 10: ⟨FRE²⟩ = (1 − 2/N) ⟨FLE²⟩.
        let fre = expected_fre_rms_mm(&fiducials, &fle).unwrap();
        let n = fiducials.len() as f64;
        assert!((fre - 0.8 * (1.0 - 2.0 / n).sqrt()).abs() < 1e-12);
    }

    #[test]
    fn first_order_matches_monte_carlo_for_anisotropic_and_shared_fle() {
        // Each fiducial's error mostly along its own "viewing ray", 5x the lateral σ, plus one
        // shared scalar error moving every fiducial along z by a depth-dependent amount.
        let fiducials = head_like_fiducials();
        let n = fiducials.len();
        let camera = Point3::new(0.0, -50.0, 500.0);
        let mut independent = Vec::new();
        let mut rays = Vec::new();
        for p in &fiducials {
            let ray = (p - camera).normalize();
            rays.push(ray);
            let depth_sigma = 0.6;
            let lateral_sigma = 0.12;
            let c =
                ray * ray.transpose() * (depth_sigma * depth_sigma - lateral_sigma * lateral_sigma)
                    + Matrix3::identity() * (lateral_sigma * lateral_sigma);
            independent.push(c);
        }
        let shared = SharedFleTerm {
            name: "focal length".into(),
            sigma: 0.003,
            sensitivity_mm: fiducials
                .iter()
                .map(|p| Vector3::z() * (p.y + 60.0))
                .collect(),
        };
        let fle = FleModel {
            independent_covariance_mm2: independent,
            shared: vec![shared.clone()],
        };
        let targets = [
            Point3::new(0.0, 10.0, 40.0),
            Point3::new(60.0, -160.0, 90.0),
        ];
        let truth = Isometry3::from_parts(
            Translation3::new(12.0, -30.0, 400.0),
            UnitQuaternion::from_euler_angles(0.3, -0.5, 1.1),
        );
        let measured: Vec<Point3<f64>> = fiducials.iter().map(|p| truth * p).collect();
        let predictions: Vec<TrePrediction> = targets
            .iter()
            .map(|t| predict_tre_first_order(&measured, &fle, &(truth * t)).unwrap())
            .collect();
        let fre_predicted = expected_fre_rms_mm(&measured, &fle).unwrap();

        let mut rng = Normal(7);
        let trials = 6000;
        let mut sum_sq = [0.0; 2];
        let mut fre_sq = 0.0;
        for _ in 0..trials {
            let theta = rng.draw() * shared.sigma;
            let noisy: Vec<Point3<f64>> = (0..n)
                .map(|i| {
                    let depth = rays[i] * (rng.draw() * 0.6);
                    let lateral = rng.vector(1.0) * 0.12;
                    let lateral = lateral - rays[i] * rays[i].dot(&lateral);
                    measured[i] + depth + lateral + shared.sensitivity_mm[i] * theta
                })
                .collect();
            let fit = fit_rigid(&fiducials, &noisy).unwrap();
            for (k, t) in targets.iter().enumerate() {
                sum_sq[k] += (fit * t - truth * t).norm_squared();
            }
            fre_sq += fiducials
                .iter()
                .zip(&noisy)
                .map(|(f, m)| (fit * f - m).norm_squared())
                .sum::<f64>()
                / n as f64;
        }
        for (k, p) in predictions.iter().enumerate() {
            let simulated = (sum_sq[k] / trials as f64).sqrt();
            assert!(
                (p.rms_mm / simulated - 1.0).abs() < MONTE_CARLO_TOLERANCE,
                "target {k}: predicted {} mm, simulated {simulated} mm",
                p.rms_mm
            );
        }
        let fre_simulated = (fre_sq / trials as f64).sqrt();
        assert!(
            (fre_predicted / fre_simulated - 1.0).abs() < MONTE_CARLO_TOLERANCE,
            "FRE predicted {fre_predicted}, simulated {fre_simulated}"
        );
        // The isotropic model with the same RMS FLE is off here: the test can fail.
        let iso = FleModel::isotropic(n, fle.rms_fle_mm());
        let iso_rms = predict_tre_first_order(&measured, &iso, &(truth * targets[1]))
            .unwrap()
            .rms_mm;
        let simulated = (sum_sq[1] / trials as f64).sqrt();
        assert!(
            (iso_rms / simulated - 1.0).abs() > 2.0 * MONTE_CARLO_TOLERANCE,
            "isotropic {iso_rms} vs simulated {simulated}"
        );
    }

    #[test]
    fn bad_fle_models_are_refused_with_the_reason() {
        let fiducials = head_like_fiducials();
        let target = Point3::origin();
        let short = FleModel::isotropic(4, 1.0);
        assert_eq!(
            predict_tre_first_order(&fiducials, &short, &target),
            Err(FleModelError::CountMismatch {
                model: 4,
                fiducials: 6
            })
        );
        let mut negative = FleModel::isotropic(6, 1.0);
        negative.independent_covariance_mm2[2] =
            Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, 1.0));
        assert_eq!(
            predict_tre_first_order(&fiducials, &negative, &target),
            Err(FleModelError::NotPositiveSemiDefinite { index: 2 })
        );
        let mut nan = FleModel::isotropic(6, 1.0);
        nan.shared.push(SharedFleTerm {
            name: "focal length".into(),
            sigma: f64::NAN,
            sensitivity_mm: vec![Vector3::zeros(); 6],
        });
        assert!(matches!(
            predict_tre_first_order(&fiducials, &nan, &target),
            Err(FleModelError::BadSharedTerm { .. })
        ));
        let line: Vec<Point3<f64>> = (0..4)
            .map(|i| Point3::new(f64::from(i), 0.0, 0.0))
            .collect();
        assert_eq!(
            predict_tre_first_order(&line, &FleModel::isotropic(4, 1.0), &target),
            Err(FleModelError::DegenerateConfiguration)
        );
    }
}
