//! Where each landmark capture's fiducial localisation error (FLE) comes from, as a covariance
//! the first-order TRE prediction ([`super::fle_tre::predict_tre_first_order`]) can use.
//!
//! A capture is the mean, over a still window, of the pointer tip in the patient reference's
//! frame: `tip_ref = reference_from_camera · camera_from_tool · tip_offset`. Its error is
//! budgeted as a metrologist would (GUM: propagate each input's uncertainty, keep correlated
//! inputs correlated):
//!
//! 1. **Image noise of each frame** (independent between frames): the tracker's per-frame pose
//!    covariances of the tool and of the reference (`[δθ; δt]`, camera frame, left
//!    perturbation, as `surgnav-vision` reports them) propagated to the tip in the reference
//!    frame ([`tip_frame_uncertainty`]). The window's mean divides this part by the number of
//!    frames (`Σ_k C_k / n²`): frames have independent sensor noise.
//! 2. **The camera's focal length** (one relative error `ε` for the whole session, so shared
//!    by every frame and every capture, never divided by the frame count): with reported
//!    focal lengths `f(1+ε)`, the tracker's poses are those of the scene stretched by `1+ε`
//!    along the optical axis (a rigid marker at depth `Z` seen with focal `f(1+ε)` fits best at
//!    depth `Z(1+ε)` with the same lateral position and orientation, to first order). The tip
//!    in the reference frame then moves by `ε · R_refᵀ ẑ (z_tool − z_ref)`, `z` the depths of
//!    the two bodies' anchors (their markers' centre): along the optical axis, in proportion to
//!    the depth difference between the pointer's marker and the reference's. Its standard
//!    uncertainty `σ_ε` is the camera calibration's (the ChArUco calibration's std of `fx`
//!    relative to `fx`) or, for announced intrinsics, the headset's stated factory accuracy.
//! 3. **The tool's tip offset** (one error `δtip`, tool frame, shared by every capture made
//!    with that tool's calibration): capture `i` moves by `R_i δtip`, `R_i` its mean
//!    `reference_from_tool` rotation. Its covariance is the tip calibration's (zero for a
//!    tip known by design, or when the true tip is used).
//!
//! Not modelled, with the reason:
//! - The head pose (SLAM jitter, drift, time offset): pointer and reference are seen in the
//!   same frame, so `reference_from_tool` does not contain the head pose.
//! - A principal-point error: to first order it equals a rotation of the camera, which moves
//!   both bodies alike and leaves `reference_from_tool` unchanged (the remainder is of order
//!   `x²·δc/f`, hundredths of a mm at half a metre).
//! - Marker print scale and plate flatness errors, and lens distortion errors: biases of the
//!   marker's own pose that depend on the view; add them as shared terms if they are known.
//! - A pointer that is not on the landmark (anatomical localisation): add it to the
//!   independent covariance ([`CaptureFle::with_anatomical_sigma_mm`]) when it is known.

use nalgebra::{Isometry3, Matrix3, Matrix6, Point3, SMatrix, Vector3};
use serde::Serialize;

use super::fle_tre::{FleModel, SharedFleTerm};

/// One frame's tip position in the reference frame and what moves it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TipFrameUncertainty {
    /// `reference_from_tool · tip_offset` (mm, reference frame).
    pub tip_in_reference_mm: Point3<f64>,
    /// Covariance of that position from the two poses' image noise (mm², reference frame).
    pub covariance_mm2: Matrix3<f64>,
    /// Displacement of the tip per unit relative focal-length error (mm, reference frame).
    pub focal_sensitivity_mm: Vector3<f64>,
    /// `reference_from_tool` rotation, for the tip-offset term.
    pub reference_from_tool_rotation: Matrix3<f64>,
}

/// A body's pose in one frame as the tracker reports it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackedPose<'a> {
    /// Maps body coordinates (mm) to camera coordinates (mm).
    pub camera_from_body: &'a Isometry3<f64>,
    /// Covariance of `[δθ (rad); δt (mm)]`, camera frame, left perturbation
    /// (`exp(δθ) R`, `t + δt`).
    pub covariance: &'a Matrix6<f64>,
    /// Where the pose is anchored (body frame, mm): the centre of its markers.
    pub anchor_in_body_mm: &'a Point3<f64>,
}

/// Propagates one frame's tool and reference pose covariances to the tip in the reference
/// frame (first order; the two poses' errors independent: each comes from its own corners).
///
/// With `c` the tip in the camera frame: the tool's error moves `c` by
/// `−[R_tool · tip]× δθ_tool + δt_tool`; the reference's error moves the tip in the reference
/// frame by `R_refᵀ ([c − t_ref]× δθ_ref − δt_ref)`.
#[must_use]
pub fn tip_frame_uncertainty(
    tool: &TrackedPose<'_>,
    reference: &TrackedPose<'_>,
    tip_offset_in_tool_mm: &Vector3<f64>,
) -> TipFrameUncertainty {
    let tool_rotated_tip = tool.camera_from_body.rotation * tip_offset_in_tool_mm;
    let tip_in_camera = tool.camera_from_body.translation.vector + tool_rotated_tip;
    let r_ref = reference
        .camera_from_body
        .rotation
        .to_rotation_matrix()
        .into_inner();
    let from_ref = tip_in_camera - reference.camera_from_body.translation.vector;

    let mut j_tool = SMatrix::<f64, 3, 6>::zeros();
    j_tool
        .fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(-tool_rotated_tip.cross_matrix()));
    j_tool
        .fixed_view_mut::<3, 3>(0, 3)
        .copy_from(&Matrix3::identity());
    let mut j_ref = SMatrix::<f64, 3, 6>::zeros();
    j_ref
        .fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&from_ref.cross_matrix());
    j_ref
        .fixed_view_mut::<3, 3>(0, 3)
        .copy_from(&(-Matrix3::identity()));
    let in_camera = j_tool * tool.covariance * j_tool.transpose()
        + j_ref * reference.covariance * j_ref.transpose();
    let covariance_mm2 = r_ref.transpose() * in_camera * r_ref;

    let depth = |pose: &TrackedPose<'_>| (pose.camera_from_body * pose.anchor_in_body_mm).z;
    let focal_sensitivity_mm = r_ref.transpose() * Vector3::z() * (depth(tool) - depth(reference));

    let reference_from_tool = reference.camera_from_body.inverse() * tool.camera_from_body;
    TipFrameUncertainty {
        tip_in_reference_mm: reference_from_tool * Point3::from(*tip_offset_in_tool_mm),
        covariance_mm2: (covariance_mm2 + covariance_mm2.transpose()) * 0.5,
        focal_sensitivity_mm,
        reference_from_tool_rotation: reference_from_tool
            .rotation
            .to_rotation_matrix()
            .into_inner(),
    }
}

/// One capture's FLE: the window's independent error and its sensitivities to the shared
/// errors.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CaptureFle {
    /// Covariance of the window mean's independent error, `Σ_k C_k / n²` (mm², reference
    /// frame).
    pub independent_covariance_mm2: Matrix3<f64>,
    /// Mean over the window of the tip's displacement per unit relative focal error (mm).
    pub focal_sensitivity_mm: Vector3<f64>,
    /// Mean `reference_from_tool` rotation matrix over the window (the capture moves by
    /// `R · δtip` for a tip-offset error `δtip`; the window's rotations differ by a few
    /// degrees, so their mean is used to first order).
    pub reference_from_tool_rotation: Matrix3<f64>,
    /// Frames averaged.
    pub frames: usize,
}

impl CaptureFle {
    /// Adds an isotropic independent error of `sigma_mm` per axis (e.g. the anatomical
    /// localisation of a landmark that is not a divot).
    #[must_use]
    pub fn with_anatomical_sigma_mm(mut self, sigma_mm: f64) -> Self {
        self.independent_covariance_mm2 += Matrix3::identity() * (sigma_mm * sigma_mm);
        self
    }
}

/// Combines a still window's frames into its capture's FLE (`None` for no frames). The
/// frames' image-noise errors are independent, so their mean's covariance is `Σ_k C_k / n²`;
/// the focal and tip-offset errors are the same in every frame and are carried as
/// sensitivities, not divided.
#[must_use]
pub fn capture_fle(frames: &[TipFrameUncertainty]) -> Option<CaptureFle> {
    if frames.is_empty() {
        return None;
    }
    let n = frames.len() as f64;
    let mut covariance = Matrix3::zeros();
    let mut focal = Vector3::zeros();
    let mut rotation = Matrix3::zeros();
    for f in frames {
        covariance += f.covariance_mm2;
        focal += f.focal_sensitivity_mm;
        rotation += f.reference_from_tool_rotation;
    }
    Some(CaptureFle {
        independent_covariance_mm2: covariance / (n * n),
        focal_sensitivity_mm: focal / n,
        reference_from_tool_rotation: rotation / n,
        frames: frames.len(),
    })
}

/// The shared error sources of a landmark session.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SharedErrorSources {
    /// Standard uncertainty of the camera's focal length, relative (0.003 = 0.3 %). From the
    /// camera calibration when the headset's intrinsics were calibrated, else the headset's
    /// stated factory accuracy. 0 leaves the term out.
    pub focal_length_relative_sigma: f64,
    /// Covariance of the pointer's tip offset (tool frame, mm²); `None` for a tip known by
    /// design (or the truth).
    pub tip_offset_covariance_mm2: Option<Matrix3<f64>>,
}

/// The FLE model of a set of captures, in their order: their independent covariances, the
/// focal-length term and the tip-offset terms (one per principal axis of its covariance).
#[must_use]
pub fn session_fle_model(captures: &[CaptureFle], sources: &SharedErrorSources) -> FleModel {
    let mut shared = Vec::new();
    if sources.focal_length_relative_sigma > 0.0 {
        shared.push(SharedFleTerm {
            name: "focal length".into(),
            sigma: sources.focal_length_relative_sigma,
            sensitivity_mm: captures.iter().map(|c| c.focal_sensitivity_mm).collect(),
        });
    }
    if let Some(tip) = sources.tip_offset_covariance_mm2 {
        let eigen = tip.symmetric_eigen();
        for k in 0..3 {
            let variance = eigen.eigenvalues[k];
            if variance > 0.0 {
                let axis = eigen.eigenvectors.column(k).into_owned();
                shared.push(SharedFleTerm {
                    name: format!("tip offset, axis {k}"),
                    sigma: variance.sqrt(),
                    sensitivity_mm: captures
                        .iter()
                        .map(|c| c.reference_from_tool_rotation * axis)
                        .collect(),
                });
            }
        }
    }
    FleModel {
        independent_covariance_mm2: captures
            .iter()
            .map(|c| c.independent_covariance_mm2)
            .collect(),
        shared,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector6};

    struct Normal(u64);
    impl Normal {
        fn uniform(&mut self) -> f64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        }
        fn draw(&mut self) -> f64 {
            let u = self.uniform().max(1e-300);
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * self.uniform()).cos()
        }
    }

    /// Draws `[δθ; δt]` with covariance `L Lᵀ` and applies it as the tracker defines it.
    fn perturb(pose: &Isometry3<f64>, l: &Matrix6<f64>, rng: &mut Normal) -> Isometry3<f64> {
        let z = Vector6::from_fn(|_, _| rng.draw());
        let d = l * z;
        let dr = UnitQuaternion::from_scaled_axis(Vector3::new(d[0], d[1], d[2]));
        Isometry3::from_parts(
            Translation3::from(pose.translation.vector + Vector3::new(d[3], d[4], d[5])),
            dr * pose.rotation,
        )
    }

    fn pose_covariance(rot_sigma_rad: f64, trans_sigma_mm: [f64; 3]) -> Matrix6<f64> {
        let mut c = Matrix6::zeros();
        for k in 0..3 {
            c[(k, k)] = (rot_sigma_rad * (1.0 + 0.5 * k as f64)).powi(2);
            c[(k + 3, k + 3)] = trans_sigma_mm[k].powi(2);
        }
        // Couple rotation and depth, as a single marker's PnP does.
        c[(0, 5)] = 0.3 * c[(0, 0)].sqrt() * c[(5, 5)].sqrt();
        c[(5, 0)] = c[(0, 5)];
        c
    }

    #[test]
    fn tip_covariance_matches_sampled_pose_errors() {
        let camera_from_tool = Isometry3::from_parts(
            Translation3::new(40.0, 20.0, 480.0),
            UnitQuaternion::from_euler_angles(0.4, 0.2, -0.3),
        );
        let camera_from_reference = Isometry3::from_parts(
            Translation3::new(-60.0, 70.0, 540.0),
            UnitQuaternion::from_euler_angles(-0.6, 0.1, 0.8),
        );
        let tool_cov = pose_covariance(1e-3, [0.05, 0.05, 0.4]);
        let reference_cov = pose_covariance(6e-4, [0.04, 0.04, 0.3]);
        let anchor = Point3::origin();
        let tip = Vector3::new(0.0, -130.0, -5.0);
        let tool = TrackedPose {
            camera_from_body: &camera_from_tool,
            covariance: &tool_cov,
            anchor_in_body_mm: &anchor,
        };
        let reference = TrackedPose {
            camera_from_body: &camera_from_reference,
            covariance: &reference_cov,
            anchor_in_body_mm: &anchor,
        };
        let predicted = tip_frame_uncertainty(&tool, &reference, &tip);
        let lt = tool_cov.cholesky().unwrap().l();
        let lr = reference_cov.cholesky().unwrap().l();
        let mut rng = Normal(3);
        let trials = 20_000;
        let mut sum = Matrix3::zeros();
        for _ in 0..trials {
            let t = perturb(&camera_from_tool, &lt, &mut rng);
            let r = perturb(&camera_from_reference, &lr, &mut rng);
            let d = (r.inverse() * t) * Point3::from(tip) - predicted.tip_in_reference_mm;
            sum += d * d.transpose();
        }
        let sampled = sum / f64::from(trials);
        let scale = predicted.covariance_mm2.trace();
        assert!(
            (predicted.covariance_mm2 - sampled).abs().max() < 0.04 * scale,
            "propagated {:?} vs sampled {sampled:?}",
            predicted.covariance_mm2
        );
    }

    #[test]
    fn focal_error_moves_the_tip_along_the_optical_axis_by_the_depth_difference() {
        // A focal error ε stretches the scene along the optical axis: both anchors' depths
        // grow by (1+ε), rotations stay. Recompute the tip from the stretched poses.
        let camera_from_tool = Isometry3::from_parts(
            Translation3::new(30.0, -10.0, 450.0),
            UnitQuaternion::from_euler_angles(0.5, -0.2, 0.1),
        );
        let camera_from_reference = Isometry3::from_parts(
            Translation3::new(-50.0, 40.0, 560.0),
            UnitQuaternion::from_euler_angles(-0.3, 0.6, 0.2),
        );
        let zero = Matrix6::zeros();
        let anchor = Point3::origin();
        let tip = Vector3::new(0.0, -130.0, -5.0);
        let frame = tip_frame_uncertainty(
            &TrackedPose {
                camera_from_body: &camera_from_tool,
                covariance: &zero,
                anchor_in_body_mm: &anchor,
            },
            &TrackedPose {
                camera_from_body: &camera_from_reference,
                covariance: &zero,
                anchor_in_body_mm: &anchor,
            },
            &tip,
        );
        let epsilon = 0.003;
        let stretch = |p: &Isometry3<f64>| {
            let mut q = *p;
            q.translation.vector.z *= 1.0 + epsilon;
            q
        };
        let moved = (stretch(&camera_from_reference).inverse() * stretch(&camera_from_tool))
            * Point3::from(tip)
            - frame.tip_in_reference_mm;
        assert!((moved - frame.focal_sensitivity_mm * epsilon).norm() < 1e-9);
        assert!((frame.focal_sensitivity_mm.norm() - 110.0).abs() < 1e-9);
    }

    #[test]
    fn window_divides_image_noise_by_the_frames_but_not_the_shared_terms() {
        let frame = TipFrameUncertainty {
            tip_in_reference_mm: Point3::new(1.0, 2.0, 3.0),
            covariance_mm2: Matrix3::from_diagonal(&Vector3::new(0.04, 0.01, 0.25)),
            focal_sensitivity_mm: Vector3::new(0.0, 0.0, 80.0),
            reference_from_tool_rotation: Matrix3::identity(),
        };
        let capture = capture_fle(&[frame; 10]).unwrap();
        assert!((capture.independent_covariance_mm2 - frame.covariance_mm2 / 10.0).norm() < 1e-15);
        assert_eq!(capture.focal_sensitivity_mm, frame.focal_sensitivity_mm);
        let model = session_fle_model(
            &[capture, capture],
            &SharedErrorSources {
                focal_length_relative_sigma: 0.003,
                tip_offset_covariance_mm2: Some(Matrix3::identity() * 0.01),
            },
        );
        assert_eq!(model.fiducial_count(), 2);
        assert_eq!(model.shared.len(), 4);
        // Shared terms add σ_ε² g gᵀ + Σ_tip to each capture.
        let total = model.total_covariance_mm2(0).unwrap();
        let expected = frame.covariance_mm2 / 10.0
            + Matrix3::from_diagonal(&Vector3::new(0.0, 0.0, (0.003f64 * 80.0).powi(2)))
            + Matrix3::identity() * 0.01;
        assert!((total - expected).norm() < 1e-12);
        assert!(capture_fle(&[]).is_none());
    }
}
