//! Pose of a rigid body from the corners of its markers.
//!
//! - Per marker: IPPE for squares (Collins & Bartoli, "Infinitesimal Plane-based Pose
//!   Estimation", IJCV 2014) through OpenCV's `solvePnPGeneric(SOLVEPNP_IPPE_SQUARE)`, which
//!   returns both solutions of the planar two-fold ambiguity with their reprojection errors.
//! - Per body: Levenberg–Marquardt on the reprojection error of all corners of all visible
//!   markers, started from every marker's IPPE solutions; the best minimum wins unless the
//!   data cannot tell two minima apart, when the pose nearer the prior (the previous frame)
//!   is taken.
//! - Uncertainty: Gauss–Newton covariance `σ² (JᵀJ)⁻¹` at the minimum, with σ the corner noise
//!   (measured from the residuals, floored by a configured value, since four corners give two
//!   degrees of freedom and a poor variance estimate).
//!
//! Points are undistorted pixel coordinates of a pinhole camera (OpenCV convention); the pose
//! maps body coordinates (mm) to camera coordinates (mm): `camera_from_body`.

use nalgebra::{
    Isometry3, Matrix3, Matrix6, Point2, Point3, SMatrix, Translation3, UnitQuaternion, Vector3,
    Vector6,
};
use opencv::core::{Mat, Point2d, Point3d, Vector};
use opencv::prelude::*;

/// Pinhole projection parameters (undistorted), px.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pinhole {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Image size, px.
    pub width: u32,
    pub height: u32,
}

impl Pinhole {
    /// The undistorted pinhole of `intrinsics` (what the tracker solves poses with).
    pub fn from_intrinsics(intrinsics: &surgnav_core::camera::Intrinsics) -> Self {
        let [fx, fy] = intrinsics.focal_px();
        let [cx, cy] = intrinsics.principal_point_px();
        Self {
            fx,
            fy,
            cx,
            cy,
            width: intrinsics.width_px(),
            height: intrinsics.height_px(),
        }
    }

    /// Projects a camera-frame point; `None` behind or on the camera plane.
    pub fn project(&self, p: &Point3<f64>) -> Option<Point2<f64>> {
        if p.z.is_nan() || p.z <= 1e-9 {
            return None;
        }
        Some(Point2::new(
            self.fx * p.x / p.z + self.cx,
            self.fy * p.y / p.z + self.cy,
        ))
    }

    pub(crate) fn camera_matrix(&self) -> Result<Mat, opencv::Error> {
        Mat::from_slice_2d(&[
            [self.fx, 0.0, self.cx],
            [0.0, self.fy, self.cy],
            [0.0, 0.0, 1.0],
        ])
    }
}

/// Object points of a square marker of edge `s` mm in the marker frame, in OpenCV's corner order
/// (top-left, top-right, bottom-right, bottom-left as printed), as `SOLVEPNP_IPPE_SQUARE` needs.
pub fn marker_object_points(edge_mm: f64) -> [Point3<f64>; 4] {
    let h = edge_mm / 2.0;
    [
        Point3::new(-h, h, 0.0),
        Point3::new(h, h, 0.0),
        Point3::new(h, -h, 0.0),
        Point3::new(-h, -h, 0.0),
    ]
}

/// One IPPE solution for a single marker.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MarkerPoseCandidate {
    pub camera_from_marker: Isometry3<f64>,
    /// RMS reprojection error of the marker's four corners, px.
    pub reprojection_rms_px: f64,
}

/// Both IPPE solutions for a square marker, best first.
pub fn ippe_square(
    pinhole: &Pinhole,
    edge_mm: f64,
    corners_px: &[Point2<f64>; 4],
) -> Result<Vec<MarkerPoseCandidate>, opencv::Error> {
    let object: Vector<Point3d> = marker_object_points(edge_mm)
        .iter()
        .map(|p| Point3d::new(p.x, p.y, p.z))
        .collect();
    let image: Vector<Point2d> = corners_px.iter().map(|p| Point2d::new(p.x, p.y)).collect();
    let k = pinhole.camera_matrix()?;
    let mut rvecs = Vector::<Mat>::new();
    let mut tvecs = Vector::<Mat>::new();
    let mut errors = Mat::default();
    opencv::calib3d::solve_pnp_generic(
        &object,
        &image,
        &k,
        &Mat::default(),
        &mut rvecs,
        &mut tvecs,
        false,
        opencv::calib3d::SolvePnPMethod::SOLVEPNP_IPPE_SQUARE,
        &Mat::default(),
        &Mat::default(),
        &mut errors,
    )?;
    let mut out = Vec::with_capacity(2);
    for (r, t) in rvecs.iter().zip(tvecs.iter()) {
        let pose = isometry_from_rvec_tvec(&r, &t)?;
        let rms = marker_rms(pinhole, &pose, edge_mm, corners_px);
        if rms.is_finite() {
            out.push(MarkerPoseCandidate {
                camera_from_marker: pose,
                reprojection_rms_px: rms,
            });
        }
    }
    out.sort_by(|a, b| a.reprojection_rms_px.total_cmp(&b.reprojection_rms_px));
    Ok(out)
}

pub(crate) fn isometry_from_rvec_tvec(r: &Mat, t: &Mat) -> Result<Isometry3<f64>, opencv::Error> {
    let rv = [*r.at::<f64>(0)?, *r.at::<f64>(1)?, *r.at::<f64>(2)?];
    let tv = [*t.at::<f64>(0)?, *t.at::<f64>(1)?, *t.at::<f64>(2)?];
    Ok(Isometry3::from_parts(
        Translation3::new(tv[0], tv[1], tv[2]),
        UnitQuaternion::from_scaled_axis(Vector3::new(rv[0], rv[1], rv[2])),
    ))
}

fn marker_rms(
    pinhole: &Pinhole,
    camera_from_marker: &Isometry3<f64>,
    edge_mm: f64,
    corners_px: &[Point2<f64>; 4],
) -> f64 {
    let obj = marker_object_points(edge_mm);
    let mut sum = 0.0;
    for (o, c) in obj.iter().zip(corners_px) {
        match pinhole.project(&(camera_from_marker * o)) {
            Some(p) => sum += (p - c).norm_squared(),
            None => return f64::INFINITY,
        }
    }
    (sum / 4.0).sqrt()
}

/// A 3D point of the body (mm) and where it was seen (undistorted px).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correspondence {
    pub point_in_body: Point3<f64>,
    pub image_px: Point2<f64>,
}

/// A refined body pose with its quality figures.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseFit {
    pub camera_from_body: Isometry3<f64>,
    /// RMS over corners of the reprojection distance, px.
    pub reprojection_rms_px: f64,
    /// Sum of squared residuals, px².
    pub cost_px2: f64,
    /// Covariance of the pose error `[δθ (rad, camera frame, left perturbation); δt (mm)]`.
    pub covariance: Matrix6<f64>,
    /// The σ used for the covariance, px.
    pub corner_sigma_px: f64,
}

impl PoseFit {
    /// 1σ position uncertainty of the body origin, mm: `sqrt(trace Σ_tt)`.
    pub fn position_sigma_mm(&self) -> f64 {
        (self.covariance[(3, 3)] + self.covariance[(4, 4)] + self.covariance[(5, 5)])
            .max(0.0)
            .sqrt()
    }
    /// 1σ rotation uncertainty, degrees: `sqrt(trace Σ_θθ)`.
    pub fn rotation_sigma_deg(&self) -> f64 {
        (self.covariance[(0, 0)] + self.covariance[(1, 1)] + self.covariance[(2, 2)])
            .max(0.0)
            .sqrt()
            .to_degrees()
    }
}

/// Relative focal-length step of [`poses_with_intrinsics_moved`] (central difference).
pub const FOCAL_STEP: f64 = 1e-3;
/// Principal-point step of [`poses_with_intrinsics_moved`], px.
pub const PRINCIPAL_POINT_STEP_PX: f64 = 0.5;

/// How a measured pose would change had the intrinsics been off: the body's marker corners
/// (`corners_in_body_mm`) projected by `camera_from_body` through `pinhole` (the noise-free
/// image the pose explains), re-solved with the tracker's solver after moving the intrinsics
/// by ± each step. Returns `[f+, f−, cx+, cx−, cy+, cy−]` (both focal lengths scaled by
/// `1 ± FOCAL_STEP`; the principal point moved by `± PRINCIPAL_POINT_STEP_PX`), or `None`
/// when a corner falls behind the camera or a re-solve fails. Used to propagate an
/// intrinsics uncertainty (shared by every frame of a session) to what is measured with
/// the pose, as first-order sensitivities.
pub fn poses_with_intrinsics_moved(
    corners_in_body_mm: &[Point3<f64>],
    camera_from_body: &Isometry3<f64>,
    pinhole: &Pinhole,
) -> Option<[Isometry3<f64>; 6]> {
    let seen = corners_in_body_mm
        .iter()
        .map(|p| {
            pinhole
                .project(&(camera_from_body * p))
                .map(|image_px| Correspondence {
                    point_in_body: *p,
                    image_px,
                })
        })
        .collect::<Option<Vec<_>>>()?;
    let moved = |k: usize| {
        let mut p = *pinhole;
        let sign = if k % 2 == 0 { 1.0 } else { -1.0 };
        match k / 2 {
            0 => {
                p.fx *= 1.0 + sign * FOCAL_STEP;
                p.fy *= 1.0 + sign * FOCAL_STEP;
            }
            1 => p.cx += sign * PRINCIPAL_POINT_STEP_PX,
            _ => p.cy += sign * PRINCIPAL_POINT_STEP_PX,
        }
        refine_pose(&p, &seen, camera_from_body, 0.05).map(|fit| fit.camera_from_body)
    };
    Some([
        moved(0)?,
        moved(1)?,
        moved(2)?,
        moved(3)?,
        moved(4)?,
        moved(5)?,
    ])
}

/// A body's pose as measured in one frame, for error propagation.
#[derive(Debug, Clone, Copy)]
pub struct MeasuredBody<'a> {
    pub camera_from_body: &'a Isometry3<f64>,
    /// `[δθ (rad); δt (mm)]`, camera frame, left perturbation (as the tracker reports it).
    pub covariance: &'a Matrix6<f64>,
    /// Its markers' corners, body frame (mm): [`body_corners_mm`].
    pub corners_in_body_mm: &'a [Point3<f64>],
}

/// One frame's share of a pointer-tip capture's localisation error
/// (`surgnav_core::registration::fle_model`): the tip in the reference's frame, its
/// covariance from both poses' image noise, and its sensitivity to the camera intrinsics,
/// from both poses re-solved with the intrinsics moved ([`poses_with_intrinsics_moved`],
/// central differences). `None` when a re-solve fails.
pub fn tip_frame_uncertainty(
    tool: &MeasuredBody<'_>,
    reference: &MeasuredBody<'_>,
    pinhole: &Pinhole,
    tip_in_tool_mm: &Vector3<f64>,
) -> Option<surgnav_core::registration::fle_model::TipFrameUncertainty> {
    use surgnav_core::registration::fle_model::{
        IntrinsicsSensitivity, TrackedPose, tip_frame_uncertainty, tip_sensitivity_mm,
    };
    let tm = poses_with_intrinsics_moved(tool.corners_in_body_mm, tool.camera_from_body, pinhole)?;
    let rm = poses_with_intrinsics_moved(
        reference.corners_in_body_mm,
        reference.camera_from_body,
        pinhole,
    )?;
    let g = |k: usize, step: f64| {
        tip_sensitivity_mm(
            (&tm[2 * k], &rm[2 * k]),
            (&tm[2 * k + 1], &rm[2 * k + 1]),
            tip_in_tool_mm,
            step,
        )
    };
    let sensitivity = IntrinsicsSensitivity {
        focal_mm: g(0, FOCAL_STEP),
        cx_mm_per_px: g(1, PRINCIPAL_POINT_STEP_PX),
        cy_mm_per_px: g(2, PRINCIPAL_POINT_STEP_PX),
    };
    Some(tip_frame_uncertainty(
        &TrackedPose {
            camera_from_body: tool.camera_from_body,
            covariance: tool.covariance,
        },
        &TrackedPose {
            camera_from_body: reference.camera_from_body,
            covariance: reference.covariance,
        },
        tip_in_tool_mm,
        sensitivity,
    ))
}

/// The corners of every marker of `body`, body frame, mm.
pub fn body_corners_mm(body: &surgnav_config::RigidBody) -> Vec<Point3<f64>> {
    body.markers
        .iter()
        .flat_map(|m| {
            marker_object_points(m.marker.edge_mm)
                .into_iter()
                .map(move |c| m.body_from_marker * c)
        })
        .collect()
}

const LM_MAX_ITERATIONS: usize = 30;
const LM_INITIAL_LAMBDA: f64 = 1e-3;
/// Stop when the relative cost decrease is below this.
const LM_COST_TOLERANCE: f64 = 1e-12;

/// Levenberg–Marquardt refinement of `camera_from_body` on all correspondences. Returns `None`
/// when fewer than 4 points are given, a point falls behind the camera, or the normal matrix is
/// singular.
pub fn refine_pose(
    pinhole: &Pinhole,
    correspondences: &[Correspondence],
    initial: &Isometry3<f64>,
    corner_sigma_floor_px: f64,
) -> Option<PoseFit> {
    if correspondences.len() < 4 {
        return None;
    }
    let mut pose = *initial;
    let mut cost = total_cost(pinhole, correspondences, &pose)?;
    let mut lambda = LM_INITIAL_LAMBDA;
    for _ in 0..LM_MAX_ITERATIONS {
        let (jtj, jtr) = normal_equations(pinhole, correspondences, &pose)?;
        let mut improved = false;
        for _ in 0..10 {
            let mut damped = jtj;
            for k in 0..6 {
                damped[(k, k)] += lambda * jtj[(k, k)].max(1e-9);
            }
            let Some(step) = damped.cholesky().map(|c| c.solve(&(-jtr))) else {
                lambda *= 10.0;
                continue;
            };
            let candidate = apply_step(&pose, &step);
            match total_cost(pinhole, correspondences, &candidate) {
                Some(c) if c < cost => {
                    let relative = (cost - c) / cost.max(1e-300);
                    pose = candidate;
                    cost = c;
                    lambda = (lambda / 10.0).max(1e-12);
                    improved = relative > LM_COST_TOLERANCE;
                    break;
                }
                _ => lambda *= 10.0,
            }
        }
        if !improved {
            break;
        }
    }
    let (jtj, _) = normal_equations(pinhole, correspondences, &pose)?;
    let inverse = jtj.try_inverse()?;
    let n = correspondences.len();
    let residual_dof = (2 * n).saturating_sub(6).max(1) as f64;
    let measured_sigma = (cost / residual_dof).sqrt();
    let sigma = measured_sigma.max(corner_sigma_floor_px);
    Some(PoseFit {
        camera_from_body: pose,
        reprojection_rms_px: (cost / n as f64).sqrt(),
        cost_px2: cost,
        covariance: inverse * (sigma * sigma),
        corner_sigma_px: sigma,
    })
}

/// Left perturbation: `exp(δθ) R`, `t + δt`.
fn apply_step(pose: &Isometry3<f64>, step: &Vector6<f64>) -> Isometry3<f64> {
    let dr = UnitQuaternion::from_scaled_axis(Vector3::new(step[0], step[1], step[2]));
    let rotation = dr * pose.rotation;
    let translation = pose.translation.vector + Vector3::new(step[3], step[4], step[5]);
    // Rotating about the camera origin moves the body origin too: perturb the point
    // `R X + t` as `exp(δθ)(R X) + t + δt`.
    Isometry3::from_parts(Translation3::from(translation), rotation)
}

fn total_cost(
    pinhole: &Pinhole,
    correspondences: &[Correspondence],
    pose: &Isometry3<f64>,
) -> Option<f64> {
    let mut sum = 0.0;
    for c in correspondences {
        let p = pinhole.project(&(pose * c.point_in_body))?;
        sum += (p - c.image_px).norm_squared();
    }
    Some(sum)
}

fn normal_equations(
    pinhole: &Pinhole,
    correspondences: &[Correspondence],
    pose: &Isometry3<f64>,
) -> Option<(Matrix6<f64>, Vector6<f64>)> {
    let mut jtj = Matrix6::zeros();
    let mut jtr = Vector6::zeros();
    let r = pose.rotation.to_rotation_matrix();
    for c in correspondences {
        let rx = r * c.point_in_body.coords;
        let pc = rx + pose.translation.vector;
        if pc.z.is_nan() || pc.z <= 1e-9 {
            return None;
        }
        let (x, y, z) = (pc.x, pc.y, pc.z);
        let u = pinhole.fx * x / z + pinhole.cx;
        let v = pinhole.fy * y / z + pinhole.cy;
        let residual = nalgebra::Vector2::new(u - c.image_px.x, v - c.image_px.y);
        let dproj = SMatrix::<f64, 2, 3>::new(
            pinhole.fx / z,
            0.0,
            -pinhole.fx * x / (z * z),
            0.0,
            pinhole.fy / z,
            -pinhole.fy * y / (z * z),
        );
        // d(exp(δθ) R X + t)/dδθ = -[R X]×
        let dtheta = -skew(&rx);
        let mut dpoint = SMatrix::<f64, 3, 6>::zeros();
        dpoint.fixed_view_mut::<3, 3>(0, 0).copy_from(&dtheta);
        dpoint
            .fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&Matrix3::identity());
        let j = dproj * dpoint;
        jtj += j.transpose() * j;
        jtr += j.transpose() * residual;
    }
    Some((jtj, jtr))
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Angle between two rotations, degrees.
pub fn rotation_angle_deg(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    a.angle_to(b).to_degrees()
}

/// Mean of poses (translation mean, rotation by normalised quaternion sum in one hemisphere).
pub fn mean_pose(poses: &[Isometry3<f64>]) -> Option<Isometry3<f64>> {
    let first = poses.first()?;
    let mut t = Vector3::zeros();
    let mut q = nalgebra::Vector4::zeros();
    for p in poses {
        t += p.translation.vector;
        let c = p.rotation.coords;
        q += if c.dot(&first.rotation.coords) < 0.0 {
            -c
        } else {
            c
        };
    }
    let n = poses.len() as f64;
    let rotation = UnitQuaternion::try_new(nalgebra::Quaternion::from(q), 1e-12)?;
    Some(Isometry3::from_parts(Translation3::from(t / n), rotation))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const PINHOLE: Pinhole = Pinhole {
        fx: 1516.0,
        fy: 1516.0,
        cx: 959.5,
        cy: 539.5,
        width: 1920,
        height: 1080,
    };

    fn project_all(pose: &Isometry3<f64>, points: &[Point3<f64>]) -> Vec<Correspondence> {
        points
            .iter()
            .map(|p| Correspondence {
                point_in_body: *p,
                image_px: PINHOLE.project(&(pose * p)).unwrap(),
            })
            .collect()
    }

    fn facing_pose(rx: f64, ry: f64, rz: f64, t: [f64; 3]) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(t[0], t[1], t[2]),
            UnitQuaternion::from_euler_angles(rx, ry, rz)
                * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
        )
    }

    #[test]
    fn a_longer_focal_length_pushes_a_face_on_marker_away_and_a_moved_principal_point_shifts_it() {
        let corners = marker_object_points(80.0);
        let pose = facing_pose(0.0, 0.0, 0.0, [0.0, 0.0, 500.0]);
        let moved = poses_with_intrinsics_moved(&corners, &pose, &PINHOLE).unwrap();
        let t = |k: usize| moved[k].translation.vector - pose.translation.vector;
        // Same image with f·(1 ± ε): the marker is ε·Z farther or nearer, in line of sight.
        approx::assert_relative_eq!(t(0).z, 500.0 * FOCAL_STEP, max_relative = 1e-3);
        approx::assert_relative_eq!(t(1).z, -500.0 * FOCAL_STEP, max_relative = 1e-3);
        assert!(t(0).xy().norm() < 1e-6, "{:?}", t(0));
        // cx + δ: the image is δ px left of where the new centre projects it, so the marker
        // moves by −δ·Z/fx along x.
        let dx = -PRINCIPAL_POINT_STEP_PX * 500.0 / PINHOLE.fx;
        approx::assert_relative_eq!(t(2).x, dx, max_relative = 1e-3);
        approx::assert_relative_eq!(t(3).x, -dx, max_relative = 1e-3);
        approx::assert_relative_eq!(t(4).y, dx, max_relative = 1e-3);
        // A corner behind the camera: no sensitivities.
        let behind = facing_pose(0.0, 0.0, 0.0, [0.0, 0.0, -500.0]);
        assert!(poses_with_intrinsics_moved(&corners, &behind, &PINHOLE).is_none());
    }

    proptest! {
        #[test]
        fn refinement_recovers_random_poses_from_exact_projections(
            rx in -0.6f64..0.6, ry in -0.6f64..0.6, rz in -3.1f64..3.1,
            x in -100.0f64..100.0, y in -80.0f64..80.0, z in 300.0f64..900.0,
            drx in -0.05f64..0.05, dtx in -5.0f64..5.0,
        ) {
            let truth = facing_pose(rx, ry, rz, [x, y, z]);
            let points = [
                Point3::new(-60.0, -20.0, 0.0), Point3::new(60.0, -20.0, 0.0),
                Point3::new(60.0, 40.0, 5.0), Point3::new(-60.0, 40.0, 0.0),
                Point3::new(0.0, 70.0, 10.0), Point3::new(10.0, 0.0, -5.0),
            ];
            let c = project_all(&truth, &points);
            let start = Isometry3::from_parts(
                Translation3::new(x + dtx, y, z),
                UnitQuaternion::from_euler_angles(drx, 0.0, 0.0) * truth.rotation,
            );
            let fit = refine_pose(&PINHOLE, &c, &start, 0.05).unwrap();
            prop_assert!(fit.reprojection_rms_px < 1e-6, "{}", fit.reprojection_rms_px);
            prop_assert!(fit.camera_from_body.rotation.angle_to(&truth.rotation) < 1e-6);
            prop_assert!((fit.camera_from_body.translation.vector - truth.translation.vector).norm() < 1e-4);
        }

        #[test]
        fn ippe_returns_the_true_pose_among_its_two_solutions(
            rx in -0.7f64..0.7, ry in -0.7f64..0.7, rz in -3.1f64..3.1, z in 300.0f64..900.0,
        ) {
            let truth = facing_pose(rx, ry, rz, [10.0, -5.0, z]);
            let obj = marker_object_points(80.0);
            let px = obj.map(|p| PINHOLE.project(&(truth * p)).unwrap());
            let candidates = ippe_square(&PINHOLE, 80.0, &px).unwrap();
            prop_assert!(!candidates.is_empty() && candidates.len() <= 2);
            let best = candidates
                .iter()
                .map(|c| c.camera_from_marker.rotation.angle_to(&truth.rotation))
                .fold(f64::INFINITY, f64::min);
            // OpenCV's IPPE is exact up to its f64 arithmetic: about 1e-6 rad at 40° of tilt.
            prop_assert!(best < 1e-5, "{best}");
        }
    }

    #[test]
    fn covariance_shrinks_with_more_points_and_scales_with_the_sigma_floor() {
        let truth = facing_pose(0.3, 0.2, 0.1, [0.0, 0.0, 500.0]);
        let four = marker_object_points(80.0);
        let c4 = project_all(&truth, &four);
        let mut twelve = four.to_vec();
        twelve.extend(four.iter().map(|p| p + Vector3::new(120.0, 0.0, 0.0)));
        twelve.extend(four.iter().map(|p| p + Vector3::new(0.0, 120.0, 0.0)));
        let c12 = project_all(&truth, &twelve);
        let f4 = refine_pose(&PINHOLE, &c4, &truth, 0.1).unwrap();
        let f12 = refine_pose(&PINHOLE, &c12, &truth, 0.1).unwrap();
        let f4_double = refine_pose(&PINHOLE, &c4, &truth, 0.2).unwrap();
        assert!(f12.rotation_sigma_deg() < f4.rotation_sigma_deg() / 2.0);
        assert!((f4_double.position_sigma_mm() / f4.position_sigma_mm() - 2.0).abs() < 1e-9);
    }

    #[test]
    fn too_few_points_or_points_behind_the_camera_give_no_pose() {
        let truth = facing_pose(0.0, 0.0, 0.0, [0.0, 0.0, 500.0]);
        let c = project_all(&truth, &marker_object_points(80.0)[..3]);
        assert!(refine_pose(&PINHOLE, &c, &truth, 0.1).is_none());
        let c = project_all(&truth, &marker_object_points(80.0));
        let behind = Isometry3::translation(0.0, 0.0, -500.0);
        assert!(refine_pose(&PINHOLE, &c, &behind, 0.1).is_none());
    }
}
