//! The published framework's method (SurgNavAR, Thabit et al.), re-implemented to run on the
//! same synthetic frames as ours.
//!
//! What it does, as the paper describes its pipeline:
//! - **Tracking:** one marker per body (the first configured marker of a multi-marker body);
//!   every frame searched in full with OpenCV's ArUco detector (`detectMarkers`, AprilTag
//!   dictionaries too), corners refined by OpenCV's `cornerSubPix` or not at all
//!   ([`crate::params::PublishedCorners`]), undistorted with the reported intrinsics, and a
//!   per-frame IPPE pose (`solvePnP(SOLVEPNP_IPPE_SQUARE)`): the solution with the smaller
//!   reprojection error, with no memory of the previous frame (the planar two-fold ambiguity is
//!   left to chance when both solutions fit equally).
//! - **Pivot calibration:** plain linear least squares `[R_i | −I][tip; pivot] = −t_i`, every
//!   sample kept.
//! - **Calibrator and marker-to-marker calibration:** per-sample tip position and shaft
//!   direction, averaged arithmetically (mean of tip vectors, normalised mean of shaft vectors).
//! - **Landmark capture:** the mean of the tip positions over the window, never refused.
//! - **Registration:** Horn's closed-form quaternion method (Horn 1987, "Closed-form solution of
//!   absolute orientation using unit quaternions").
//!
//! Differences from the original: it ran on the headset (C#/Unity with OpenCV); here it runs on
//! the same OpenCV 4.6 as ours, fed the frames and reported poses the simulator gives both.

use nalgebra::{
    DMatrix, DVector, Isometry3, Matrix3, Matrix4, Point2, Point3, Translation3, Unit,
    UnitQuaternion, Vector2, Vector3,
};
use surgnav_config::{Application, MarkerFamily};
use surgnav_core::camera::Intrinsics;
use surgnav_vision::GrayImageView;
use surgnav_vision::detect::{DetectorBackend, DetectorError, DetectorOptions, MarkerDetector};
use surgnav_vision::lens::Lens;
use surgnav_vision::pose::{Pinhole, ippe_square};

use crate::params::PublishedCorners;

/// Why the published tracker could not run.
#[derive(Debug, thiserror::Error)]
pub enum PublishedError {
    #[error("published tracker: {0}")]
    Detector(#[from] DetectorError),
    #[error("published tracker: OpenCV: {0}")]
    OpenCv(#[from] opencv::Error),
}

struct TrackedBody {
    name: String,
    family: MarkerFamily,
    id: u32,
    edge_mm: f64,
    /// `marker_from_body` of the one marker used.
    marker_from_body: Isometry3<f64>,
}

/// A body's name and its `camera_from_body`, `None` when not found.
pub type BodyPose = (String, Option<Isometry3<f64>>);

/// The published per-frame tracker: one marker per body, IPPE per frame.
pub struct PublishedTracker {
    detector: MarkerDetector,
    bodies: Vec<TrackedBody>,
}

impl std::fmt::Debug for PublishedTracker {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PublishedTracker")
            .field("bodies", &self.bodies.len())
            .finish()
    }
}

impl PublishedTracker {
    /// A tracker for every body of `app` that has a marker.
    pub fn new(app: &Application, corners: PublishedCorners) -> Result<Self, PublishedError> {
        let bodies: Vec<TrackedBody> = app
            .bodies
            .iter()
            .filter_map(|b| {
                let m = b.markers.first()?;
                Some(TrackedBody {
                    name: b.name.clone(),
                    family: m.marker.family,
                    id: m.marker.id,
                    edge_mm: m.marker.edge_mm,
                    marker_from_body: m.body_from_marker.inverse(),
                })
            })
            .collect();
        let configured: Vec<(MarkerFamily, u32)> =
            bodies.iter().map(|b| (b.family, b.id)).collect();
        // OpenCV's ArUco module for every family, AprilTag dictionaries included.
        let mut overrides: Vec<(MarkerFamily, DetectorBackend)> = Vec::new();
        for (family, _) in &configured {
            if !overrides.iter().any(|(f, _)| f == family) {
                overrides.push((*family, DetectorBackend::OpenCvAruco));
            }
        }
        let options = DetectorOptions {
            backend_overrides: overrides,
            apriltag_max_hamming: None,
            opencv_corner_refinement: match corners {
                PublishedCorners::None => 0,
                PublishedCorners::Subpix => 1,
            },
            ..DetectorOptions::default()
        };
        Ok(Self {
            detector: MarkerDetector::new(&configured, options)?,
            bodies,
        })
    }

    /// Per configured body (in `app.bodies` order, bodies without markers skipped):
    /// `camera_from_body`, or `None` when its marker was not found.
    pub fn process(
        &mut self,
        image: &GrayImageView<'_>,
        intrinsics: &Intrinsics,
    ) -> Result<Vec<BodyPose>, PublishedError> {
        let detections = self.detector.detect(image, image.full_rect(), 1)?;
        let lens = Lens::new(intrinsics);
        let [fx, fy] = intrinsics.focal_px();
        let [cx, cy] = intrinsics.principal_point_px();
        let pinhole = Pinhole {
            fx,
            fy,
            cx,
            cy,
            width: intrinsics.width_px(),
            height: intrinsics.height_px(),
        };
        let mut out = Vec::with_capacity(self.bodies.len());
        for body in &self.bodies {
            let found = detections
                .iter()
                .find(|d| d.family.code_set() == body.family.code_set() && d.id == body.id);
            let pose = match found {
                None => None,
                Some(d) => {
                    let ideal = d.corners_px.map(|p| {
                        let u = lens.undistort(Vector2::new(p[0], p[1]));
                        Point2::new(u.x, u.y)
                    });
                    ippe_square(&pinhole, body.edge_mm, &ideal)?
                        .first()
                        .map(|c| c.camera_from_marker * body.marker_from_body)
                }
            };
            out.push((body.name.clone(), pose));
        }
        Ok(out)
    }
}

/// Plain least-squares pivot calibration: `(tip_in_tool, pivot_in_world)`, every sample kept.
/// `None` with fewer than 3 samples or a failed solve.
pub fn pivot_least_squares(
    world_from_tool: &[Isometry3<f64>],
) -> Option<(Vector3<f64>, Point3<f64>)> {
    let n = world_from_tool.len();
    if n < 3 {
        return None;
    }
    let mut a = DMatrix::<f64>::zeros(3 * n, 6);
    let mut b = DVector::<f64>::zeros(3 * n);
    for (i, pose) in world_from_tool.iter().enumerate() {
        let r = pose.rotation.to_rotation_matrix();
        for row in 0..3 {
            for col in 0..3 {
                a[(3 * i + row, col)] = r[(row, col)];
            }
            a[(3 * i + row, 3 + row)] = -1.0;
            b[3 * i + row] = -pose.translation.vector[row];
        }
    }
    let x = a.svd(true, true).solve(&b, 1e-12).ok()?;
    let tip = Vector3::new(x[0], x[1], x[2]);
    let pivot = Point3::new(x[3], x[4], x[5]);
    (tip.iter().all(|v| v.is_finite()) && pivot.coords.iter().all(|v| v.is_finite()))
        .then_some((tip, pivot))
}

/// Arithmetic-mean tip calibration from per-sample `tool_from_tip` estimates: the mean tip
/// offset and the normalised mean of the per-sample shaft (tip-frame +z) directions.
pub fn mean_tool_tip(
    tool_from_tip: &[Isometry3<f64>],
) -> Option<(Vector3<f64>, Unit<Vector3<f64>>)> {
    if tool_from_tip.is_empty() {
        return None;
    }
    let n = tool_from_tip.len() as f64;
    let tip = tool_from_tip
        .iter()
        .fold(Vector3::zeros(), |acc, p| acc + p.translation.vector)
        / n;
    let shaft = tool_from_tip
        .iter()
        .fold(Vector3::zeros(), |acc, p| acc + p.rotation * Vector3::z());
    Some((tip, Unit::try_new(shaft, 1e-12)?))
}

/// Mean of captured tip positions (never refused).
pub fn mean_point(points: &[Point3<f64>]) -> Option<Point3<f64>> {
    if points.is_empty() {
        return None;
    }
    let sum = points
        .iter()
        .fold(Vector3::zeros(), |acc, p| acc + p.coords);
    Some(Point3::from(sum / points.len() as f64))
}

/// Horn's quaternion registration: `target_from_source` minimising `Σ |R s + t − q|²`.
/// `None` with fewer than 3 pairs, mismatched counts or a failed eigen-solve.
pub fn horn_registration(source: &[Point3<f64>], target: &[Point3<f64>]) -> Option<Isometry3<f64>> {
    if source.len() != target.len() || source.len() < 3 {
        return None;
    }
    let cs = mean_point(source)?;
    let ct = mean_point(target)?;
    let mut m = Matrix3::<f64>::zeros();
    for (s, t) in source.iter().zip(target) {
        m += (s - cs) * (t - ct).transpose();
    }
    let (sxx, sxy, sxz) = (m[(0, 0)], m[(0, 1)], m[(0, 2)]);
    let (syx, syy, syz) = (m[(1, 0)], m[(1, 1)], m[(1, 2)]);
    let (szx, szy, szz) = (m[(2, 0)], m[(2, 1)], m[(2, 2)]);
    #[rustfmt::skip]
    let n = Matrix4::new(
        sxx + syy + szz, syz - szy,        szx - sxz,        sxy - syx,
        syz - szy,       sxx - syy - szz,  sxy + syx,        szx + sxz,
        szx - sxz,       sxy + syx,        -sxx + syy - szz, syz + szy,
        sxy - syx,       szx + sxz,        syz + szy,        -sxx - syy + szz,
    );
    let eigen = n.symmetric_eigen();
    let best = eigen
        .eigenvalues
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map(|(i, _)| i)?;
    let v = eigen.eigenvectors.column(best);
    let q = nalgebra::Quaternion::new(v[0], v[1], v[2], v[3]);
    let rotation = UnitQuaternion::try_new(q, 1e-12)?;
    let translation = ct.coords - rotation * cs.coords;
    Some(Isometry3::from_parts(
        Translation3::from(translation),
        rotation,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn horn_recovers_a_rigid_transform() {
        let truth = Isometry3::new(
            Vector3::new(10.0, -5.0, 300.0),
            Vector3::new(0.3, -0.2, 1.1),
        );
        let source = [
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(100.0, 0.0, 10.0),
            Point3::new(0.0, 80.0, -20.0),
            Point3::new(30.0, 40.0, 90.0),
        ];
        let target: Vec<_> = source.iter().map(|p| truth * p).collect();
        let fit = horn_registration(&source, &target).unwrap();
        assert!((fit.translation.vector - truth.translation.vector).norm() < 1e-9);
        assert!(fit.rotation.angle_to(&truth.rotation) < 1e-9);
    }

    #[test]
    fn plain_pivot_recovers_an_exact_tip() {
        let tip = Vector3::new(0.0, -130.0, 2.0);
        let pivot = Point3::new(5.0, 60.0, 480.0);
        let poses: Vec<_> = (0..12)
            .map(|i| {
                let a = f64::from(i) * 0.5;
                let r = UnitQuaternion::from_euler_angles(0.4 * a.sin(), 0.3 * a.cos(), 0.2 * a);
                Isometry3::from_parts(Translation3::from(pivot.coords - r * tip), r)
            })
            .collect();
        let (t, p) = pivot_least_squares(&poses).unwrap();
        assert!((t - tip).norm() < 1e-8 && (p - pivot).norm() < 1e-8);
    }
}
