//! Surface registration: points traced on the patient's skin matched to the model's surface.
//!
//! Method: point-to-plane ICP (Chen & Medioni 1992; the linearised Gauss–Newton step of
//! Low 2004, "Linear least-squares optimization for point-to-plane ICP surface registration")
//! with iteratively reweighted least squares: Tukey's biweight on the point-to-plane residuals,
//! its scale from the median absolute deviation (Rusinkiewicz & Levoy 2001 review the weighting
//! choices). Closest points are exact point-to-triangle distances (Ericson, *Real-Time
//! Collision Detection*, 5.1.5) found through an R*-tree over the triangles' bounds (`rstar`).
//!
//! Assumes a start within a few millimetres and degrees of the answer (the paired-point
//! registration, or three coarse landmarks): ICP finds the nearest local minimum, and
//! correspondences farther than [`SurfaceConfig::max_correspondence_mm`] are not used.
//!
//! Reported quality, so a match is never taken on faith:
//! - RMS point-to-surface distance over the points used, and the fraction of points used
//!   (points off the skin — hair, drapes, a lifted pointer — get weight zero).
//! - Conditioning: the eigen-decomposition of the normal matrix `Σ wᵢ Jᵢ Jᵢᵀ` with rotations
//!   scaled by the points' RMS radius, so the six eigenvalues are comparable. A flat patch
//!   slides in its plane and turns about its normal, a cylinder-like patch slides along and
//!   turns about its axis: their smallest eigenvalues vanish. The weakest direction is reported
//!   as a translation direction and a rotation axis, with the standard deviation of the motion
//!   along it (`σ / √(N λ_min)`, mm at the RMS radius); above
//!   [`SurfaceConfig::max_weak_motion_mm`] the match is refused
//!   ([`SurfaceError::IllConditioned`]) naming that direction.
//! - Predicted TRE at a target: first-order propagation of the pose covariance
//!   `σ² (Σ wᵢ Jᵢ Jᵢᵀ)⁻¹`, σ the weighted RMS point-to-plane residual. It assumes independent
//!   residuals, which tracing does not give exactly (the skin differs from the model in patches,
//!   the tip error is correlated over a trace), so it is a lower bound; with landmarks held out
//!   of the fit, [`SurfaceRegistration::held_out_errors_mm`] is the measured error.

use nalgebra::{Isometry3, Matrix6, Point3, Translation3, UnitQuaternion, Vector3, Vector6};
use rstar::{AABB, PointDistance, RTree, RTreeObject};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::geometry::{isometry_is_finite, point_is_finite};

/// Thresholds and iteration limits for [`register_surface`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SurfaceConfig {
    /// Fewest traced points accepted. Default 30: fewer cannot show whether six degrees of
    /// freedom are constrained, and each point's weight in the fit would be large.
    pub min_points: usize,
    /// Correspondences farther than this from the surface get weight zero (mm). Default 10 mm:
    /// about the distance a coarse start can be off, well past tracing noise.
    pub max_correspondence_mm: f64,
    /// Tukey's biweight cut-off in units of the robust scale. Default 4.685 (95 % efficiency on
    /// normal residuals).
    pub tukey_c: f64,
    /// Floor on the robust scale (mm). Default 0.25 mm, about tracing noise: without a floor a
    /// nearly exact fit would reject points for deviations of micrometres.
    pub min_scale_mm: f64,
    /// Fewest used points as a fraction of those traced. Default 0.5: below it the trace is
    /// mostly off the skin and the match cannot be trusted.
    pub min_used_fraction: f64,
    /// Smallest accepted ratio of the normal matrix's smallest to largest eigenvalue
    /// (dimensionless, rotations scaled by the RMS radius). Default 1e-4: a guard against a
    /// numerically singular problem (a flat or cylinder-like patch gives ≈ 1e-15); the
    /// physical test is [`Self::max_weak_motion_mm`].
    pub min_conditioning: f64,
    /// Largest accepted standard deviation of the motion along the weakest direction (mm, at
    /// the traced points' RMS radius): `σ / √(N λ_min)`, σ the residual scale or
    /// [`Self::nominal_noise_mm`], whichever is larger. Default 1.0 mm: a match that may slide
    /// more than that is no better than the paired-point registration it refines.
    pub max_weak_motion_mm: f64,
    /// The point noise assumed at least, for [`Self::max_weak_motion_mm`] (mm). Default
    /// 0.3 mm, about a tracked tip's noise: a noise-free trace must not make a sliding surface
    /// look fixed.
    pub nominal_noise_mm: f64,
    /// Iteration limit. Default 60.
    pub max_iterations: usize,
    /// Converged when a step moves every point by less than this (mm). Default 1e-4 mm.
    pub convergence_mm: f64,
}

impl Default for SurfaceConfig {
    fn default() -> Self {
        Self {
            min_points: 30,
            max_correspondence_mm: 10.0,
            tukey_c: 4.685,
            min_scale_mm: 0.25,
            min_used_fraction: 0.5,
            min_conditioning: 1e-4,
            max_weak_motion_mm: 1.0,
            nominal_noise_mm: 0.3,
            max_iterations: 60,
            convergence_mm: 1e-4,
        }
    }
}

/// Why a surface registration was refused.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum SurfaceError {
    /// The mesh has no usable (non-degenerate, finite) triangle.
    #[error("the mesh has no usable triangle ({triangles} given, all degenerate or out of range)")]
    EmptyMesh {
        /// Triangles given.
        triangles: usize,
    },
    /// Too few traced points.
    #[error("too few traced points: {actual} given, {required} required")]
    TooFewPoints {
        /// [`SurfaceConfig::min_points`].
        required: usize,
        /// Points given.
        actual: usize,
    },
    /// A traced point holds NaN or infinity.
    #[error("traced point {index} is not finite")]
    NonFinitePoint {
        /// Index of the first offending point.
        index: usize,
    },
    /// The initial transform holds NaN or infinity.
    #[error("the initial reference_from_image is not finite")]
    NonFiniteInitial,
    /// Too few points lie near the surface.
    #[error(
        "only {used} of {total} traced points lie on the model's surface (fraction {fraction:.2} < {min_fraction}); is the start close enough, or the trace on the skin?"
    )]
    TooFewOnSurface {
        /// Points used in the final iteration.
        used: usize,
        /// Points traced.
        total: usize,
        /// `used / total`.
        fraction: f64,
        /// [`SurfaceConfig::min_used_fraction`].
        min_fraction: f64,
    },
    /// The traced surface does not constrain all six degrees of freedom.
    #[error(
        "the traced surface does not constrain the pose: it can slide along ({:.2}, {:.2}, {:.2}) and turn about ({:.2}, {:.2}, {:.2}) (reference frame) by {weak_motion_mm:.2} mm (1σ; limit {max_weak_motion_mm} mm; conditioning {conditioning:.2e}); trace a more curved region as well (nose, brow, cheeks, ears)",
        weakest.translation_direction.x, weakest.translation_direction.y, weakest.translation_direction.z,
        weakest.rotation_axis.x, weakest.rotation_axis.y, weakest.rotation_axis.z
    )]
    IllConditioned {
        /// Smallest over largest eigenvalue.
        conditioning: f64,
        /// Standard deviation of the motion along the weakest direction (mm; infinite when
        /// nothing fixes it).
        weak_motion_mm: f64,
        /// [`SurfaceConfig::max_weak_motion_mm`].
        max_weak_motion_mm: f64,
        /// The direction the surface fixes least.
        weakest: WeakDirection,
    },
}

/// The pose change the traced surface constrains least: the eigenvector of the smallest
/// eigenvalue, split into its translation and rotation parts (patient-reference frame).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct WeakDirection {
    /// Unit direction of the translation part (zero when the motion is a pure rotation).
    pub translation_direction: Vector3<f64>,
    /// Unit axis of the rotation part (zero when the motion is a pure translation); the axis
    /// passes through the traced points' centroid.
    pub rotation_axis: Vector3<f64>,
    /// Share of the eigenvector in translation, 0 (pure rotation) to 1 (pure translation).
    pub translation_share: f64,
}

/// Conditioning of a surface match (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SurfaceConditioning {
    /// Smallest over largest eigenvalue of the scaled normal matrix (dimensionless, 0–1).
    pub conditioning: f64,
    /// The six eigenvalues, ascending (per point, rotations scaled by [`Self::scale_mm`]).
    pub eigenvalues: [f64; 6],
    /// The direction of the smallest eigenvalue.
    pub weakest: WeakDirection,
    /// The RMS radius of the traced points about their centroid (mm), the length that makes
    /// rotations comparable with translations.
    pub scale_mm: f64,
    /// Standard deviation of the motion along the weakest direction (mm at [`Self::scale_mm`]),
    /// see [`SurfaceConfig::max_weak_motion_mm`].
    pub weak_motion_mm: f64,
}

/// Result of [`register_surface`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SurfaceRegistration {
    /// Maps image (model) coordinates to patient-reference coordinates (mm).
    pub reference_from_image: Isometry3<f64>,
    /// The start the match refined.
    pub initial_reference_from_image: Isometry3<f64>,
    /// RMS distance from the used points to the surface (mm).
    pub rms_distance_mm: f64,
    /// Each traced point's distance to the surface after the match (mm).
    pub distances_mm: Vec<f64>,
    /// Each traced point's final weight (0 = not used).
    pub weights: Vec<f64>,
    /// Points with a non-zero weight.
    pub used_points: usize,
    /// `used_points / traced`.
    pub used_fraction: f64,
    /// How well the surface fixes each degree of freedom.
    pub conditioning: SurfaceConditioning,
    /// Iterations run.
    pub iterations: usize,
    /// Whether the last step fell below [`SurfaceConfig::convergence_mm`].
    pub converged: bool,
    /// Translation from the start to the result, at the traced points' centroid (mm).
    pub change_translation_mm: f64,
    /// Rotation from the start to the result (degrees).
    pub change_rotation_deg: f64,
    /// The robust scale of the point-to-plane residuals in the last iteration (mm).
    pub residual_sigma_mm: f64,
    /// The pose covariance in the parameters (rotation vector in rad, translation in mm, about
    /// the traced centroid `centroid_mm`, reference frame), for TRE prediction.
    pub pose_covariance: Matrix6<f64>,
    /// The traced points' centroid (reference frame, mm).
    pub centroid_mm: Point3<f64>,
    /// Measured errors at landmarks held out of the fit (mm), when given to
    /// [`SurfaceRegistration::with_held_out`].
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub held_out_errors_mm: Vec<f64>,
}

impl SurfaceRegistration {
    /// Predicted RMS TRE (mm) at a target in image coordinates, from the fit's residuals and
    /// conditioning (first order; see the module doc for why it is a lower bound).
    #[must_use]
    pub fn predicted_tre_mm(&self, target_in_image_mm: &Point3<f64>) -> f64 {
        let target = self.reference_from_image * target_in_image_mm;
        let arm = target - self.centroid_mm;
        // δ = ω × arm + t = −[arm]× ω + t.
        let mut a = nalgebra::Matrix3x6::<f64>::zeros();
        let skew = arm.cross_matrix();
        for r in 0..3 {
            for c in 0..3 {
                a[(r, c)] = -skew[(r, c)];
            }
            a[(r, 3 + r)] = 1.0;
        }
        let cov = a * self.pose_covariance * a.transpose();
        cov.trace().max(0.0).sqrt()
    }

    /// Fills [`Self::held_out_errors_mm`]: the distance between each model landmark mapped by
    /// the result and its capture (both not used by the fit).
    #[must_use]
    pub fn with_held_out(
        mut self,
        image_landmarks_mm: &[Point3<f64>],
        reference_landmarks_mm: &[Point3<f64>],
    ) -> Self {
        self.held_out_errors_mm = image_landmarks_mm
            .iter()
            .zip(reference_landmarks_mm)
            .map(|(i, r)| (self.reference_from_image * i - r).norm())
            .collect();
        self
    }

    /// RMS of [`Self::held_out_errors_mm`], `None` without held-out landmarks.
    #[must_use]
    pub fn held_out_rms_mm(&self) -> Option<f64> {
        if self.held_out_errors_mm.is_empty() {
            return None;
        }
        let n = self.held_out_errors_mm.len() as f64;
        Some((self.held_out_errors_mm.iter().map(|e| e * e).sum::<f64>() / n).sqrt())
    }
}

/// One triangle in the spatial index.
#[derive(Debug, Clone)]
struct IndexedTriangle {
    a: Point3<f64>,
    b: Point3<f64>,
    c: Point3<f64>,
    normal: Vector3<f64>,
}

impl RTreeObject for IndexedTriangle {
    type Envelope = AABB<[f64; 3]>;

    fn envelope(&self) -> Self::Envelope {
        let lo = self.a.inf(&self.b).inf(&self.c);
        let hi = self.a.sup(&self.b).sup(&self.c);
        AABB::from_corners([lo.x, lo.y, lo.z], [hi.x, hi.y, hi.z])
    }
}

impl PointDistance for IndexedTriangle {
    fn distance_2(&self, point: &[f64; 3]) -> f64 {
        let p = Point3::new(point[0], point[1], point[2]);
        (closest_point_on_triangle(&p, &self.a, &self.b, &self.c) - p).norm_squared()
    }
}

/// The closest point to `p` on triangle `abc` (Ericson, *Real-Time Collision Detection* 5.1.5:
/// Voronoi regions of the vertices, edges and face).
fn closest_point_on_triangle(
    p: &Point3<f64>,
    a: &Point3<f64>,
    b: &Point3<f64>,
    c: &Point3<f64>,
) -> Point3<f64> {
    let ab = b - a;
    let ac = c - a;
    let ap = p - a;
    let d1 = ab.dot(&ap);
    let d2 = ac.dot(&ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return *a;
    }
    let bp = p - b;
    let d3 = ab.dot(&bp);
    let d4 = ac.dot(&bp);
    if d3 >= 0.0 && d4 <= d3 {
        return *b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return a + ab * (d1 / (d1 - d3));
    }
    let cp = p - c;
    let d5 = ab.dot(&cp);
    let d6 = ac.dot(&cp);
    if d6 >= 0.0 && d5 <= d6 {
        return *c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return a + ac * (d2 / (d2 - d6));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        return b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6)));
    }
    let denom = 1.0 / (va + vb + vc);
    a + ab * (vb * denom) + ac * (vc * denom)
}

/// The closest point on a mesh to a query point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClosestPoint {
    /// The point on the surface (mesh frame, mm).
    pub point_mm: Point3<f64>,
    /// The unit normal of the triangle it lies on (mesh frame).
    pub normal: Vector3<f64>,
    /// Distance from the query (mm).
    pub distance_mm: f64,
}

/// A triangle mesh indexed for closest-point queries (image frame, mm).
#[derive(Debug, Clone)]
pub struct SurfaceMesh {
    tree: RTree<IndexedTriangle>,
}

impl SurfaceMesh {
    /// Indexes a mesh. Degenerate triangles (zero area), those with an index out of range and
    /// those with a non-finite vertex are left out.
    ///
    /// # Errors
    /// [`SurfaceError::EmptyMesh`] when no triangle is left.
    pub fn new(positions_mm: &[Point3<f64>], triangles: &[[u32; 3]]) -> Result<Self, SurfaceError> {
        let indexed: Vec<IndexedTriangle> = triangles
            .iter()
            .filter_map(|t| {
                let [a, b, c] = t.map(|i| positions_mm.get(i as usize).copied());
                let (a, b, c) = (a?, b?, c?);
                if !(point_is_finite(&a) && point_is_finite(&b) && point_is_finite(&c)) {
                    return None;
                }
                let n = (b - a).cross(&(c - a));
                let norm = n.norm();
                (norm > 1e-12).then(|| IndexedTriangle {
                    a,
                    b,
                    c,
                    normal: n / norm,
                })
            })
            .collect();
        if indexed.is_empty() {
            return Err(SurfaceError::EmptyMesh {
                triangles: triangles.len(),
            });
        }
        Ok(Self {
            tree: RTree::bulk_load(indexed),
        })
    }

    /// Triangles indexed.
    #[must_use]
    pub fn triangle_count(&self) -> usize {
        self.tree.size()
    }

    /// The closest surface point to `query_mm` (mesh frame).
    #[must_use]
    pub fn closest_point(&self, query_mm: &Point3<f64>) -> Option<ClosestPoint> {
        let tri = self
            .tree
            .nearest_neighbor([query_mm.x, query_mm.y, query_mm.z])?;
        let point_mm = closest_point_on_triangle(query_mm, &tri.a, &tri.b, &tri.c);
        Some(ClosestPoint {
            point_mm,
            normal: tri.normal,
            distance_mm: (point_mm - query_mm).norm(),
        })
    }
}

/// Landmark pairs fitted together with the surface: their point-to-point residuals join the
/// problem with weight `(σ_surface / sigma_mm)²`, so they fix what a smooth surface leaves
/// loose (a dome turns about its axis) and the surface fixes the rest.
#[derive(Debug, Clone, Copy)]
pub struct LandmarkPairs<'a> {
    /// Model landmarks (image frame, mm).
    pub image_mm: &'a [Point3<f64>],
    /// Their captures (reference frame, mm), pairwise by index.
    pub reference_mm: &'a [Point3<f64>],
    /// Standard deviation of a capture's error along each axis (mm).
    pub sigma_mm: f64,
}

/// Refines `initial_reference_from_image` so the traced points (patient-reference frame, mm)
/// lie on the model's surface (`mesh`, image frame).
///
/// # Errors
/// [`SurfaceError`] as documented on its variants.
pub fn register_surface(
    mesh: &SurfaceMesh,
    traced_in_reference_mm: &[Point3<f64>],
    initial_reference_from_image: &Isometry3<f64>,
    config: &SurfaceConfig,
) -> Result<SurfaceRegistration, SurfaceError> {
    register_surface_with_landmarks(
        mesh,
        traced_in_reference_mm,
        initial_reference_from_image,
        None,
        config,
    )
}

/// [`register_surface`], with landmark pairs fitted together with the surface (a hybrid
/// surface and paired-point registration; see [`LandmarkPairs`]). The conditioning is then of
/// the combined problem.
///
/// # Errors
/// [`SurfaceError`] as documented on its variants.
pub fn register_surface_with_landmarks(
    mesh: &SurfaceMesh,
    traced_in_reference_mm: &[Point3<f64>],
    initial_reference_from_image: &Isometry3<f64>,
    landmarks: Option<LandmarkPairs<'_>>,
    config: &SurfaceConfig,
) -> Result<SurfaceRegistration, SurfaceError> {
    let landmarks = landmarks.filter(|l| {
        !l.image_mm.is_empty()
            && l.image_mm.len() == l.reference_mm.len()
            && l.sigma_mm.is_finite()
            && l.sigma_mm > 0.0
            && l.image_mm.iter().chain(l.reference_mm).all(point_is_finite)
    });
    let total = traced_in_reference_mm.len();
    if total < config.min_points.max(6) {
        return Err(SurfaceError::TooFewPoints {
            required: config.min_points.max(6),
            actual: total,
        });
    }
    if let Some(index) = traced_in_reference_mm
        .iter()
        .position(|p| !point_is_finite(p))
    {
        return Err(SurfaceError::NonFinitePoint { index });
    }
    if !isometry_is_finite(initial_reference_from_image) {
        return Err(SurfaceError::NonFiniteInitial);
    }

    // Work in the reference frame, about the traced centroid, so the rotation increment is
    // well scaled: the surface (its closest points and normals) is mapped into the reference
    // frame by the current estimate.
    let n = total as f64;
    let centroid = Point3::from(
        traced_in_reference_mm
            .iter()
            .map(|p| p.coords)
            .sum::<Vector3<f64>>()
            / n,
    );
    let scale_mm = (traced_in_reference_mm
        .iter()
        .map(|p| (p - centroid).norm_squared())
        .sum::<f64>()
        / n)
        .sqrt()
        .max(1e-6);

    let problem = Problem {
        mesh,
        traced: traced_in_reference_mm,
        centroid,
        scale_mm,
        landmarks,
        config,
    };
    let mut reference_from_image = *initial_reference_from_image;
    let mut weights = vec![0.0; total];
    let mut converged = false;
    let mut iterations = 0;
    for _ in 0..config.max_iterations {
        iterations += 1;
        let last = iterate(&problem, &reference_from_image, &mut weights);
        let Some(step) = last.step else {
            break;
        };
        // step = [ω·scale; t]: the increment applied in the reference frame about the centroid.
        let omega = Vector3::new(step[0], step[1], step[2]) / scale_mm;
        let t = Vector3::new(step[3], step[4], step[5]);
        let rotation = UnitQuaternion::from_scaled_axis(omega);
        // p ↦ R (p − c) + c + t, applied after the current estimate.
        let increment = Translation3::from(centroid.coords + t)
            * Isometry3::from_parts(Translation3::identity(), rotation)
            * Translation3::from(-centroid.coords);
        reference_from_image = increment * reference_from_image;
        let moved_mm = t.norm() + omega.norm() * scale_mm * 2.0;
        if moved_mm < config.convergence_mm {
            converged = true;
            break;
        }
    }
    // The final correspondences and weights at the result.
    let last = iterate(&problem, &reference_from_image, &mut weights);

    let used_points = weights.iter().filter(|w| **w > 0.0).count();
    let used_fraction = used_points as f64 / n;
    if used_points < 6 || used_fraction < config.min_used_fraction {
        return Err(SurfaceError::TooFewOnSurface {
            used: used_points,
            total,
            fraction: used_fraction,
            min_fraction: config.min_used_fraction,
        });
    }

    let noise_mm = last.weighted_rms_mm.max(config.nominal_noise_mm);
    let conditioning = conditioning(&last.normal_matrix, used_points, scale_mm, noise_mm);
    if conditioning.conditioning.is_nan()
        || conditioning.conditioning < config.min_conditioning
        || conditioning.weak_motion_mm.is_nan()
        || conditioning.weak_motion_mm > config.max_weak_motion_mm
    {
        return Err(SurfaceError::IllConditioned {
            conditioning: conditioning.conditioning,
            weak_motion_mm: conditioning.weak_motion_mm,
            max_weak_motion_mm: config.max_weak_motion_mm,
            weakest: conditioning.weakest,
        });
    }

    // Covariance of [ω·scale; t] is σ² H⁻¹; of [ω; t] it is D σ² H⁻¹ D with D = diag(1/scale, 1).
    let sigma_mm = last.weighted_rms_mm;
    let h_inv = last
        .normal_matrix
        .try_inverse()
        .unwrap_or_else(Matrix6::zeros);
    let mut d = Matrix6::<f64>::identity();
    for i in 0..3 {
        d[(i, i)] = 1.0 / scale_mm;
    }
    let pose_covariance = d * h_inv * d * (sigma_mm * sigma_mm);

    let mut sum_sq = 0.0;
    let mut distances_mm = Vec::with_capacity(total);
    for (p, w) in traced_in_reference_mm.iter().zip(&weights) {
        let in_image = reference_from_image.inverse_transform_point(p);
        let d = mesh
            .closest_point(&in_image)
            .map_or(f64::INFINITY, |c| c.distance_mm);
        if *w > 0.0 {
            sum_sq += d * d;
        }
        distances_mm.push(d);
    }
    let change = reference_from_image * initial_reference_from_image.inverse();
    let change_translation_mm = (change * centroid - centroid).norm();
    let change_rotation_deg = change.rotation.angle().to_degrees();

    Ok(SurfaceRegistration {
        reference_from_image,
        initial_reference_from_image: *initial_reference_from_image,
        rms_distance_mm: (sum_sq / used_points as f64).sqrt(),
        distances_mm,
        weights,
        used_points,
        used_fraction,
        conditioning,
        iterations,
        converged,
        change_translation_mm,
        change_rotation_deg,
        residual_sigma_mm: last.scale_mm,
        pose_covariance,
        centroid_mm: centroid,
        held_out_errors_mm: Vec::new(),
    })
}

#[derive(Debug, Default)]
struct Iteration {
    /// The Gauss–Newton step `[ω·scale; t]`, `None` when the system is singular or empty.
    step: Option<Vector6<f64>>,
    /// `Σ wᵢ Jᵢ Jᵢᵀ` with rotations scaled by the RMS radius.
    normal_matrix: Matrix6<f64>,
    /// Robust scale used for the weights (mm).
    scale_mm: f64,
    /// Weighted RMS of the point-to-plane residuals (mm).
    weighted_rms_mm: f64,
}

/// One correspondence: residual along the normal (mm), the normal, the arm from the centroid.
type Row = (f64, Vector3<f64>, Vector3<f64>);

/// What every iteration of one match shares.
struct Problem<'a> {
    mesh: &'a SurfaceMesh,
    traced: &'a [Point3<f64>],
    centroid: Point3<f64>,
    scale_mm: f64,
    landmarks: Option<LandmarkPairs<'a>>,
    config: &'a SurfaceConfig,
}

/// One IRLS Gauss–Newton iteration at `reference_from_image`; fills `weights`.
fn iterate(
    problem: &Problem<'_>,
    reference_from_image: &Isometry3<f64>,
    weights: &mut [f64],
) -> Iteration {
    let Problem {
        mesh,
        traced,
        centroid,
        scale_mm,
        landmarks,
        config,
    } = problem;
    let scale_mm = *scale_mm;
    // Correspondences in the reference frame: (residual along the normal, normal, arm).
    let mut rows: Vec<Option<Row>> = Vec::with_capacity(traced.len());
    for p in traced.iter() {
        let in_image = reference_from_image.inverse_transform_point(p);
        let row = mesh.closest_point(&in_image).and_then(|c| {
            (c.distance_mm <= config.max_correspondence_mm).then(|| {
                let q = reference_from_image * c.point_mm;
                let normal = reference_from_image * c.normal;
                ((p - q).dot(&normal), normal, p - centroid)
            })
        });
        rows.push(row);
    }
    let mut abs: Vec<f64> = rows.iter().flatten().map(|r| r.0.abs()).collect();
    if abs.is_empty() {
        weights.iter_mut().for_each(|w| *w = 0.0);
        return Iteration::default();
    }
    abs.sort_by(f64::total_cmp);
    let median = abs[abs.len() / 2];
    let robust_scale_mm = (1.4826 * median).max(config.min_scale_mm);
    let cutoff = config.tukey_c * robust_scale_mm;

    let mut h = Matrix6::<f64>::zeros();
    let mut g = Vector6::<f64>::zeros();
    let mut weighted_sq = 0.0;
    let mut weight_sum = 0.0;
    for (row, w_out) in rows.iter().zip(weights.iter_mut()) {
        let Some((r, normal, arm)) = row else {
            *w_out = 0.0;
            continue;
        };
        let u = r / cutoff;
        let w = if u.abs() < 1.0 {
            (1.0 - u * u).powi(2)
        } else {
            0.0
        };
        *w_out = w;
        if w == 0.0 {
            continue;
        }
        // Moving the model by the increment δ(q) = ω × (q − c) + t changes the residual by
        // −n·δ = −[(arm × n)·ω + n·t] to first order (arm ≈ q − c), so the step solves
        // Σ wᵢ Jᵢ Jᵢᵀ x = Σ wᵢ Jᵢ rᵢ with Jᵢ = [arm × n / scale; n] and x = [ω·scale; t].
        let rot = arm.cross(normal) / scale_mm;
        let j = Vector6::new(rot.x, rot.y, rot.z, normal.x, normal.y, normal.z);
        h += j * j.transpose() * w;
        g += j * (w * *r);
        weighted_sq += w * r * r;
        weight_sum += w;
    }
    if let Some(l) = landmarks.as_ref() {
        // Point-to-point rows: e = c − T·m changes by −(ω × arm + t) = −A x with
        // A = [−[arm]× / scale, I], weighted against the surface rows' scale.
        let w = (robust_scale_mm / l.sigma_mm).powi(2);
        for (m, c) in l.image_mm.iter().zip(l.reference_mm) {
            let q = reference_from_image * m;
            let e = c - q;
            let skew = (q - centroid).cross_matrix() / scale_mm;
            let mut a = nalgebra::Matrix3x6::<f64>::zeros();
            for r in 0..3 {
                for k in 0..3 {
                    a[(r, k)] = -skew[(r, k)];
                }
                a[(r, 3 + r)] = 1.0;
            }
            h += a.transpose() * a * w;
            g += a.transpose() * e * w;
        }
    }
    let step = h.cholesky().map(|c| c.solve(&g));
    Iteration {
        step,
        normal_matrix: h,
        scale_mm: robust_scale_mm,
        weighted_rms_mm: if weight_sum > 0.0 {
            (weighted_sq / weight_sum).sqrt()
        } else {
            0.0
        },
    }
}

/// The conditioning of the normal matrix of `used` points with point noise `noise_mm` (see
/// the module doc).
fn conditioning(
    normal_matrix: &Matrix6<f64>,
    used: usize,
    scale_mm: f64,
    noise_mm: f64,
) -> SurfaceConditioning {
    let per_point = normal_matrix / (used.max(1) as f64);
    let eigen = per_point.symmetric_eigen();
    let mut order: Vec<usize> = (0..6).collect();
    order.sort_by(|&a, &b| eigen.eigenvalues[a].total_cmp(&eigen.eigenvalues[b]));
    let eigenvalues: [f64; 6] = std::array::from_fn(|i| eigen.eigenvalues[order[i]].max(0.0));
    let largest = eigenvalues[5];
    let conditioning = if largest > 0.0 {
        eigenvalues[0] / largest
    } else {
        0.0
    };
    let v = eigen.eigenvectors.column(order[0]);
    let rot = Vector3::new(v[0], v[1], v[2]);
    let trans = Vector3::new(v[3], v[4], v[5]);
    let unit = |x: Vector3<f64>| {
        let norm = x.norm();
        if norm > 1e-9 {
            x / norm
        } else {
            Vector3::zeros()
        }
    };
    // A unit step in the scaled parameters moves the points by about 1 mm at the RMS radius.
    let information = used as f64 * eigenvalues[0];
    let weak_motion_mm = if information > 0.0 {
        noise_mm / information.sqrt()
    } else {
        f64::INFINITY
    };
    SurfaceConditioning {
        conditioning,
        weak_motion_mm,
        eigenvalues,
        weakest: WeakDirection {
            translation_direction: unit(trans),
            rotation_axis: unit(rot),
            translation_share: trans.norm_squared() / (trans.norm_squared() + rot.norm_squared()),
        },
        scale_mm,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    /// Tolerance on a recovered pose from noise-free traces (mm): the ICP converges to the
    /// exact surface up to the mesh's faceting, which these fine grids keep under 0.05 mm.
    const EXACT_TOLERANCE_MM: f64 = 0.1;

    /// A height field `z = f(x, y)` over a square, triangulated on a regular grid.
    fn height_field(
        half_extent_mm: f64,
        cells: usize,
        f: &dyn Fn(f64, f64) -> f64,
    ) -> (Vec<Point3<f64>>, Vec<[u32; 3]>) {
        let mut positions = Vec::new();
        let step = 2.0 * half_extent_mm / cells as f64;
        for j in 0..=cells {
            for i in 0..=cells {
                let x = -half_extent_mm + i as f64 * step;
                let y = -half_extent_mm + j as f64 * step;
                positions.push(Point3::new(x, y, f(x, y)));
            }
        }
        let w = (cells + 1) as u32;
        let mut triangles = Vec::new();
        for j in 0..cells as u32 {
            for i in 0..cells as u32 {
                let a = j * w + i;
                triangles.push([a, a + 1, a + w + 1]);
                triangles.push([a, a + w + 1, a + w]);
            }
        }
        (positions, triangles)
    }

    /// A face-like patch: a dome with a nose and brow ridges, curved in every direction.
    fn face(x: f64, y: f64) -> f64 {
        let dome = -(x * x + y * y) / 180.0;
        let nose = 18.0 * (-(x * x) / 60.0 - (y * y) / 400.0).exp();
        let brow = 6.0 * (-((y - 25.0).powi(2)) / 40.0).exp() * (1.0 - (x / 60.0).powi(2));
        dome + nose + brow
    }

    /// Deterministic pseudo-random numbers in [−1, 1] (a small LCG; tests need no rand crate).
    struct Lcg(u64);
    impl Lcg {
        fn uniform(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            ((self.0 >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        }
    }

    /// `count` points of the surface `f` over `half_extent_mm`, mapped into the reference frame
    /// by `reference_from_image`, each moved by up to `noise_mm` along every axis.
    fn trace(
        f: &dyn Fn(f64, f64) -> f64,
        half_extent_mm: f64,
        count: usize,
        reference_from_image: &Isometry3<f64>,
        noise_mm: f64,
        seed: u64,
    ) -> Vec<Point3<f64>> {
        let mut rng = Lcg(seed);
        (0..count)
            .map(|_| {
                let x = rng.uniform() * half_extent_mm;
                let y = rng.uniform() * half_extent_mm;
                let noise = Vector3::new(rng.uniform(), rng.uniform(), rng.uniform()) * noise_mm;
                reference_from_image * Point3::new(x, y, f(x, y)) + noise
            })
            .collect()
    }

    fn truth() -> Isometry3<f64> {
        Isometry3::new(
            Vector3::new(120.0, -40.0, 300.0),
            Vector3::new(0.3, -0.5, 1.1),
        )
    }

    /// The truth perturbed by `mm` and `deg` (a coarse start).
    fn perturbed(mm: f64, deg: f64) -> Isometry3<f64> {
        let d = Isometry3::new(
            Vector3::new(mm, -mm * 0.5, mm * 0.7),
            Vector3::new(0.6, -0.3, 0.74).normalize() * deg.to_radians(),
        );
        d * truth()
    }

    /// Error of an estimate at points of the model (mm, max over a grid of the patch).
    fn max_error_mm(estimate: &Isometry3<f64>, half_extent_mm: f64) -> f64 {
        let mut worst: f64 = 0.0;
        for i in -2..=2 {
            for j in -2..=2 {
                let p = Point3::new(
                    i as f64 * half_extent_mm / 2.0,
                    j as f64 * half_extent_mm / 2.0,
                    0.0,
                );
                worst = worst.max((estimate * p - truth() * p).norm());
            }
        }
        worst
    }

    fn face_mesh() -> SurfaceMesh {
        let (v, t) = height_field(60.0, 80, &face);
        SurfaceMesh::new(&v, &t).unwrap()
    }

    #[test]
    fn closest_point_on_triangle_covers_face_edges_and_vertices() {
        let a = Point3::new(0.0, 0.0, 0.0);
        let b = Point3::new(10.0, 0.0, 0.0);
        let c = Point3::new(0.0, 10.0, 0.0);
        let check = |p: Point3<f64>, expected: Point3<f64>| {
            let got = closest_point_on_triangle(&p, &a, &b, &c);
            assert!(
                (got - expected).norm() < 1e-12,
                "{p} → {got}, expected {expected}"
            );
        };
        check(Point3::new(2.0, 3.0, 5.0), Point3::new(2.0, 3.0, 0.0)); // face
        check(Point3::new(-3.0, -4.0, 1.0), a); // vertex a
        check(Point3::new(15.0, -1.0, 0.0), b); // vertex b
        check(Point3::new(-1.0, 14.0, 2.0), c); // vertex c
        check(Point3::new(5.0, -3.0, 0.0), Point3::new(5.0, 0.0, 0.0)); // edge ab
        check(Point3::new(-2.0, 4.0, 0.0), Point3::new(0.0, 4.0, 0.0)); // edge ac
        check(Point3::new(8.0, 8.0, 0.0), Point3::new(5.0, 5.0, 0.0)); // edge bc
    }

    #[test]
    fn mesh_index_finds_the_closest_point_a_brute_force_search_finds() {
        let (v, t) = height_field(60.0, 30, &face);
        let mesh = SurfaceMesh::new(&v, &t).unwrap();
        let mut rng = Lcg(11);
        for _ in 0..200 {
            let q = Point3::new(
                rng.uniform() * 70.0,
                rng.uniform() * 70.0,
                rng.uniform() * 40.0,
            );
            let brute = t
                .iter()
                .map(|[a, b, c]| {
                    let p = closest_point_on_triangle(
                        &q,
                        &v[*a as usize],
                        &v[*b as usize],
                        &v[*c as usize],
                    );
                    (p - q).norm()
                })
                .fold(f64::INFINITY, f64::min);
            let found = mesh.closest_point(&q).unwrap();
            assert!(
                (found.distance_mm - brute).abs() < 1e-9,
                "{q}: {found:?} vs {brute}"
            );
            assert!((found.normal.norm() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn mesh_without_usable_triangles_is_refused() {
        let v = vec![
            Point3::origin(),
            Point3::new(1.0, 0.0, 0.0),
            Point3::new(2.0, 0.0, 0.0),
        ];
        assert!(matches!(
            SurfaceMesh::new(&v, &[[0, 1, 2], [0, 1, 7]]),
            Err(SurfaceError::EmptyMesh { triangles: 2 })
        ));
    }

    #[test]
    fn surface_match_recovers_the_pose_from_a_coarse_start() {
        let mesh = face_mesh();
        let traced = trace(&face, 50.0, 200, &truth(), 0.0, 1);
        let reg = register_surface(
            &mesh,
            &traced,
            &perturbed(4.0, 4.0),
            &SurfaceConfig::default(),
        )
        .unwrap();
        let error = max_error_mm(&reg.reference_from_image, 50.0);
        assert!(error < EXACT_TOLERANCE_MM, "error {error} mm, {reg:?}");
        assert!(reg.converged);
        assert!(reg.rms_distance_mm < 0.05, "rms {}", reg.rms_distance_mm);
        assert_eq!(reg.used_points, 200);
        assert!(reg.change_translation_mm > 3.0);
    }

    #[test]
    fn noisy_trace_gives_sub_noise_error_and_an_honest_prediction() {
        let mesh = face_mesh();
        let noise_mm = 0.5;
        let traced = trace(&face, 50.0, 200, &truth(), noise_mm, 2);
        let reg = register_surface(
            &mesh,
            &traced,
            &perturbed(2.0, 2.0),
            &SurfaceConfig::default(),
        )
        .unwrap();
        let target_image = Point3::new(0.0, 0.0, -60.0); // deep below the patch, like a ventricle
        let error = (reg.reference_from_image * target_image - truth() * target_image).norm();
        let predicted = reg.predicted_tre_mm(&target_image);
        // Uniform noise of ±0.5 mm per axis has σ ≈ 0.29 mm; 200 points average it down.
        assert!(error < 0.5, "error {error} mm");
        assert!(
            predicted > 0.01 && predicted < 1.0,
            "predicted {predicted} mm"
        );
        assert!(
            (reg.rms_distance_mm - 0.29).abs() < 0.15,
            "rms {}",
            reg.rms_distance_mm
        );
    }

    #[test]
    fn points_off_the_skin_are_not_used() {
        let mesh = face_mesh();
        let mut traced = trace(&face, 50.0, 200, &truth(), 0.1, 3);
        // 30 points lifted 4–8 mm off the skin (hair, drape), along the reference's +z.
        let lift = truth() * Vector3::new(0.0, 0.0, 1.0);
        for (k, p) in traced.iter_mut().take(30).enumerate() {
            *p += lift * (4.0 + (k % 5) as f64);
        }
        let reg = register_surface(
            &mesh,
            &traced,
            &perturbed(2.0, 2.0),
            &SurfaceConfig::default(),
        )
        .unwrap();
        let error = max_error_mm(&reg.reference_from_image, 50.0);
        assert!(error < 0.3, "error {error} mm with outliers");
        assert!(
            reg.weights[..30].iter().all(|w| *w == 0.0),
            "{:?}",
            &reg.weights[..30]
        );
        assert!(
            (reg.used_fraction - 170.0 / 200.0).abs() < 0.03,
            "{}",
            reg.used_fraction
        );
    }

    #[test]
    fn flat_patch_is_refused_as_sliding_in_its_plane() {
        let flat = |_: f64, _: f64| 0.0;
        let (v, t) = height_field(60.0, 10, &flat);
        let mesh = SurfaceMesh::new(&v, &t).unwrap();
        let traced = trace(&flat, 50.0, 100, &truth(), 0.0, 4);
        let err = register_surface(
            &mesh,
            &traced,
            &perturbed(1.0, 1.0),
            &SurfaceConfig::default(),
        )
        .unwrap_err();
        let SurfaceError::IllConditioned { weakest, .. } = err else {
            panic!("expected IllConditioned, got {err:?}");
        };
        let plane_normal = truth() * Vector3::new(0.0, 0.0, 1.0);
        // The weakest motion is an in-plane slide or a turn about the plane's normal.
        let slides_in_plane = weakest.translation_share > 0.5
            && weakest.translation_direction.dot(&plane_normal).abs() < 0.1;
        let turns_about_normal = weakest.translation_share <= 0.5
            && weakest.rotation_axis.dot(&plane_normal).abs() > 0.9;
        assert!(slides_in_plane || turns_about_normal, "{weakest:?}");
    }

    #[test]
    fn cylinder_patch_is_refused_naming_its_axis() {
        // A cylinder of radius 80 mm about the image y axis (z = √(R² − x²) − R).
        let cylinder = |x: f64, _: f64| (80.0f64 * 80.0 - x * x).sqrt() - 80.0;
        let (v, t) = height_field(50.0, 60, &cylinder);
        let mesh = SurfaceMesh::new(&v, &t).unwrap();
        let traced = trace(&cylinder, 45.0, 150, &truth(), 0.0, 5);
        let err = register_surface(
            &mesh,
            &traced,
            &perturbed(0.5, 0.5),
            &SurfaceConfig::default(),
        )
        .unwrap_err();
        let SurfaceError::IllConditioned {
            weakest,
            conditioning,
            weak_motion_mm,
            ..
        } = err
        else {
            panic!("expected IllConditioned, got {err:?}");
        };
        assert!(conditioning < 1e-6, "{conditioning}");
        assert!(weak_motion_mm > 10.0, "{weak_motion_mm}");
        let axis = truth() * Vector3::new(0.0, 1.0, 0.0);
        // The weakest motion is a slide along, or a turn about, the axis (a mix of both when
        // their eigenvalues coincide): its non-zero parts point along the axis.
        let along = |v: &Vector3<f64>| v.norm() < 1e-9 || v.dot(&axis).abs() > 0.9;
        assert!(
            along(&weakest.translation_direction) && along(&weakest.rotation_axis),
            "{weakest:?}"
        );
    }

    #[test]
    fn too_few_or_non_finite_points_are_refused() {
        let mesh = face_mesh();
        let traced = trace(&face, 50.0, 10, &truth(), 0.0, 6);
        assert!(matches!(
            register_surface(&mesh, &traced, &truth(), &SurfaceConfig::default()),
            Err(SurfaceError::TooFewPoints {
                required: 30,
                actual: 10
            })
        ));
        let mut traced = trace(&face, 50.0, 40, &truth(), 0.0, 6);
        traced[7].x = f64::NAN;
        assert!(matches!(
            register_surface(&mesh, &traced, &truth(), &SurfaceConfig::default()),
            Err(SurfaceError::NonFinitePoint { index: 7 })
        ));
    }

    #[test]
    fn a_trace_far_from_the_surface_is_refused_not_matched() {
        let mesh = face_mesh();
        let traced = trace(&face, 50.0, 100, &truth(), 0.0, 7);
        let far = Isometry3::translation(0.0, 0.0, 40.0) * truth();
        assert!(matches!(
            register_surface(&mesh, &traced, &far, &SurfaceConfig::default()),
            Err(SurfaceError::TooFewOnSurface { .. })
        ));
    }

    #[test]
    fn a_sphere_cap_slides_alone_and_is_fixed_by_three_landmarks_fitted_with_it() {
        let cap = |x: f64, y: f64| (90.0f64 * 90.0 - x * x - y * y).sqrt() - 90.0;
        let (v, t) = height_field(45.0, 60, &cap);
        let mesh = SurfaceMesh::new(&v, &t).unwrap();
        let traced = trace(&cap, 40.0, 200, &truth(), 0.1, 12);
        let start = perturbed(1.5, 1.5);
        let alone = register_surface(&mesh, &traced, &start, &SurfaceConfig::default());
        assert!(
            matches!(alone, Err(SurfaceError::IllConditioned { .. })),
            "a sphere turns freely about its centre: {alone:?}"
        );
        let image = [
            Point3::new(30.0, 0.0, cap(30.0, 0.0)),
            Point3::new(-20.0, 25.0, cap(-20.0, 25.0)),
            Point3::new(-10.0, -30.0, cap(-10.0, -30.0)),
        ];
        let captured: Vec<Point3<f64>> = image.iter().map(|p| truth() * p).collect();
        let landmarks = LandmarkPairs {
            image_mm: &image,
            reference_mm: &captured,
            sigma_mm: 0.3,
        };
        let fit = register_surface_with_landmarks(
            &mesh,
            &traced,
            &start,
            Some(landmarks),
            &SurfaceConfig::default(),
        )
        .unwrap();
        let error = max_error_mm(&fit.reference_from_image, 40.0);
        assert!(error < 0.1, "error {error} mm");
        assert!(
            fit.conditioning.weak_motion_mm < 1.0,
            "{:?}",
            fit.conditioning
        );
    }

    #[test]
    fn held_out_landmarks_measure_the_error() {
        let mesh = face_mesh();
        let traced = trace(&face, 50.0, 100, &truth(), 0.0, 8);
        let image = vec![Point3::new(0.0, 0.0, 18.0), Point3::new(30.0, 25.0, 0.0)];
        let captured: Vec<_> = image.iter().map(|p| truth() * p).collect();
        let reg = register_surface(
            &mesh,
            &traced,
            &perturbed(2.0, 2.0),
            &SurfaceConfig::default(),
        )
        .unwrap()
        .with_held_out(&image, &captured);
        assert_eq!(reg.held_out_errors_mm.len(), 2);
        assert!(reg.held_out_rms_mm().unwrap() < EXACT_TOLERANCE_MM);
    }
}
