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
//! 2. **The camera's intrinsics** (focal length and principal point: one error for the whole
//!    session, so shared by every frame and every capture, never divided by the frame count).
//!    Their effect on a small marker's pose is not a rigid motion of the scene: a relative
//!    focal error `ε` stretches depths by `1+ε`; a principal-point error shifts the rays and
//!    tilts the single-marker pose estimate, which the tip offset's lever arm turns into tip
//!    error. Rather than an approximate closed form, the caller gives each frame's
//!    *sensitivities*: the tip's displacement (reference frame) per unit relative focal error,
//!    per pixel of `cx` and per pixel of `cy`, found by re-solving both bodies' poses with the
//!    same pose solver and the intrinsics moved (a central difference,
//!    [`tip_sensitivity_mm`]). Their standard uncertainties are the camera calibration's (the
//!    ChArUco calibration's std of `fx/fx`, `cx`, `cy`) or, for announced intrinsics, the
//!    headset's stated factory accuracy.
//! 3. **The tool's tip offset** (one error `δtip`, tool frame, shared by every capture made
//!    with that tool's calibration): capture `i` moves by `R_i δtip`, `R_i` its mean
//!    `reference_from_tool` rotation. Its covariance is the tip calibration's (zero for a
//!    tip known by design, or when the true tip is used).
//!
//! Not modelled, with the reason:
//! - The head pose (SLAM jitter, drift, time offset): pointer and reference are seen in the
//!   same frame, so `reference_from_tool` does not contain the head pose.
//! - Marker print scale and plate flatness errors, and lens distortion errors: biases of the
//!   marker's own pose that depend on the view; add them as shared terms if they are known.
//! - A pointer that is not on the landmark (anatomical localisation): add it to the
//!   independent covariance ([`CaptureFle::with_anatomical_sigma_mm`]) when it is known.
//!
//! Optional, as a bound: the patient reference's pose error shared by the whole session at
//! its single-frame size ([`SharedErrorSources::reference_pose_covariance`]). The tracker's
//! covariance measures image noise, not the reference's systematic error, so this is a
//! conservative stand-in, not an estimate.
//!
//! Measured in `surgnav-eval --suite registration-prediction` (simulated HL2 camera, default
//! headset error model): the tracker's covariance (corner σ floored at 0.05 px) is about 2x
//! the true per-frame noise, and a 0.2 mm plate bow, invisible to it, moves all captures
//! alike by about 0.2 mm; the intrinsics terms are the largest and are predicted within
//! about 10–20 % source by source.

use nalgebra::{Isometry3, Matrix3, Matrix6, Point3, SMatrix, Vector3};
use serde::{Deserialize, Serialize};

use super::fle_tre::{FleModel, SharedFleTerm};

/// One frame's tip position in the reference frame and what moves it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TipFrameUncertainty {
    /// `reference_from_tool · tip_offset` (mm, reference frame).
    pub tip_in_reference_mm: Point3<f64>,
    /// Covariance of that position from the two poses' image noise (mm², reference frame):
    /// `tool_covariance_mm2` + the reference's share.
    pub covariance_mm2: Matrix3<f64>,
    /// The tool pose's share of [`Self::covariance_mm2`] (mm², reference frame).
    pub tool_covariance_mm2: Matrix3<f64>,
    /// The reference's pose covariance in its own body frame (`[δθ; δt]`, right
    /// perturbation `camera_from_reference · exp(δ)`), for [`reference_pose_covariance`].
    pub reference_covariance_in_body: Matrix6<f64>,
    /// Displacement of the tip (mm, reference frame) per unit relative focal error, per px of
    /// `cx` and per px of `cy` ([`IntrinsicsSensitivity`]).
    pub intrinsics_sensitivity_mm: IntrinsicsSensitivity,
    /// `reference_from_tool` rotation, for the tip-offset term.
    pub reference_from_tool_rotation: Matrix3<f64>,
}

/// The tip's displacement (mm, reference frame) per unit error of each camera parameter.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct IntrinsicsSensitivity {
    /// Per unit relative focal error (`fx` and `fy` both × `(1+ε)`), mm.
    pub focal_mm: Vector3<f64>,
    /// Per px of principal point `cx`, mm/px.
    pub cx_mm_per_px: Vector3<f64>,
    /// Per px of principal point `cy`, mm/px.
    pub cy_mm_per_px: Vector3<f64>,
}

impl IntrinsicsSensitivity {
    fn scaled(&self, k: f64) -> Self {
        Self {
            focal_mm: self.focal_mm * k,
            cx_mm_per_px: self.cx_mm_per_px * k,
            cy_mm_per_px: self.cy_mm_per_px * k,
        }
    }
    fn add(&self, o: &Self) -> Self {
        Self {
            focal_mm: self.focal_mm + o.focal_mm,
            cx_mm_per_px: self.cx_mm_per_px + o.cx_mm_per_px,
            cy_mm_per_px: self.cy_mm_per_px + o.cy_mm_per_px,
        }
    }
}

/// The tip's sensitivity (reference frame, per unit of the parameter) to one camera
/// parameter, by central difference: both bodies' poses re-solved with the parameter at
/// `+step` and at `−step`.
#[must_use]
pub fn tip_sensitivity_mm(
    plus: (&Isometry3<f64>, &Isometry3<f64>),
    minus: (&Isometry3<f64>, &Isometry3<f64>),
    tip_offset_in_tool_mm: &Vector3<f64>,
    step: f64,
) -> Vector3<f64> {
    let tip = Point3::from(*tip_offset_in_tool_mm);
    let at = |(camera_from_tool, camera_from_reference): (&Isometry3<f64>, &Isometry3<f64>)| {
        (camera_from_reference.inverse() * camera_from_tool) * tip
    };
    (at(plus) - at(minus)) / (2.0 * step)
}

/// A body's pose in one frame as the tracker reports it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackedPose<'a> {
    /// Maps body coordinates (mm) to camera coordinates (mm).
    pub camera_from_body: &'a Isometry3<f64>,
    /// Covariance of `[δθ (rad); δt (mm)]`, camera frame, left perturbation
    /// (`exp(δθ) R`, `t + δt`).
    pub covariance: &'a Matrix6<f64>,
}

/// Propagates one frame's tool and reference pose covariances to the tip in the reference
/// frame (first order; the two poses' errors independent: each comes from its own corners).
///
/// With `c` the tip in the camera frame: the tool's error moves `c` by
/// `−[R_tool · tip]× δθ_tool + δt_tool`; the reference's error moves the tip in the reference
/// frame by `R_refᵀ ([c − t_ref]× δθ_ref − δt_ref)`.
/// `intrinsics_sensitivity_mm` comes from the caller's pose solver ([`tip_sensitivity_mm`]).
#[must_use]
pub fn tip_frame_uncertainty(
    tool: &TrackedPose<'_>,
    reference: &TrackedPose<'_>,
    tip_offset_in_tool_mm: &Vector3<f64>,
    intrinsics_sensitivity_mm: IntrinsicsSensitivity,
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
    let tool_in_camera = j_tool * tool.covariance * j_tool.transpose();
    let in_camera = tool_in_camera + j_ref * reference.covariance * j_ref.transpose();
    let covariance_mm2 = r_ref.transpose() * in_camera * r_ref;
    let tool_covariance_mm2 = r_ref.transpose() * tool_in_camera * r_ref;
    // Left perturbation (δθ_c, δt_c) = (R δθ_b, R δt_b) for a right one in the body frame.
    let mut to_body = Matrix6::zeros();
    to_body
        .fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&r_ref.transpose());
    to_body
        .fixed_view_mut::<3, 3>(3, 3)
        .copy_from(&r_ref.transpose());
    let reference_covariance_in_body = to_body * reference.covariance * to_body.transpose();

    let reference_from_tool = reference.camera_from_body.inverse() * tool.camera_from_body;
    TipFrameUncertainty {
        tip_in_reference_mm: reference_from_tool * Point3::from(*tip_offset_in_tool_mm),
        covariance_mm2: (covariance_mm2 + covariance_mm2.transpose()) * 0.5,
        tool_covariance_mm2: (tool_covariance_mm2 + tool_covariance_mm2.transpose()) * 0.5,
        reference_covariance_in_body: (reference_covariance_in_body
            + reference_covariance_in_body.transpose())
            * 0.5,
        intrinsics_sensitivity_mm,
        reference_from_tool_rotation: reference_from_tool
            .rotation
            .to_rotation_matrix()
            .into_inner(),
    }
}

/// One capture's FLE: the window's independent error and its sensitivities to the shared
/// errors.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CaptureFle {
    /// Covariance of the window mean's independent error, `Σ_k C_k / n²` (mm², reference
    /// frame).
    pub independent_covariance_mm2: Matrix3<f64>,
    /// The tool pose's share of it, `Σ_k C_tool,k / n²` (mm²): the independent part when the
    /// reference's error is taken as shared ([`SharedErrorSources::reference_pose_covariance`]).
    pub tool_covariance_mm2: Matrix3<f64>,
    /// Mean tip position over the window (mm, reference frame).
    pub tip_in_reference_mm: Point3<f64>,
    /// Mean over the window of the frames' intrinsics sensitivities.
    pub intrinsics_sensitivity_mm: IntrinsicsSensitivity,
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
    let mut tool = Matrix3::zeros();
    let mut tip = Vector3::zeros();
    let mut sensitivity = IntrinsicsSensitivity::default();
    let mut rotation = Matrix3::zeros();
    for f in frames {
        covariance += f.covariance_mm2;
        tool += f.tool_covariance_mm2;
        tip += f.tip_in_reference_mm.coords;
        sensitivity = sensitivity.add(&f.intrinsics_sensitivity_mm);
        rotation += f.reference_from_tool_rotation;
    }
    Some(CaptureFle {
        independent_covariance_mm2: covariance / (n * n),
        tool_covariance_mm2: tool / (n * n),
        tip_in_reference_mm: Point3::from(tip / n),
        intrinsics_sensitivity_mm: sensitivity.scaled(1.0 / n),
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
    /// Standard uncertainty of each principal-point coordinate, px (same sources). 0 leaves
    /// the terms out.
    pub principal_point_sigma_px: f64,
    /// Covariance of the pointer's tip offset (tool frame, mm²); `None` for a tip known by
    /// design (or the truth).
    pub tip_offset_covariance_mm2: Option<Matrix3<f64>>,
    /// Covariance of the patient reference's pose error shared by the whole session (its own
    /// body frame, `[δθ (rad); δt (mm)]`, right perturbation). A static reference seen from a
    /// slowly moving head repeats whatever is systematic in its pose (marker flatness and
    /// print, the corner detector's bias at that view) in every frame and every capture, so
    /// it is not averaged away by the window and moves all captures by the same rigid motion
    /// (which FRE cannot see). `Some`: the reference's share leaves the independent part and
    /// is carried as this shared term; see [`reference_pose_covariance`]. `None`: the
    /// reference's errors are taken as independent frame to frame, like the tool's.
    pub reference_pose_covariance: Option<Matrix6<f64>>,
}

/// The reference pose covariance for [`SharedErrorSources::reference_pose_covariance`]: the
/// mean over the session's frames of the tracker's single-frame covariance (body frame),
/// *not* divided by the number of frames: what one frame cannot tell apart from a
/// systematic error is kept at its single-frame size. `None` for no frames.
#[must_use]
pub fn reference_pose_covariance(frames: &[TipFrameUncertainty]) -> Option<Matrix6<f64>> {
    if frames.is_empty() {
        return None;
    }
    let sum: Matrix6<f64> = frames.iter().map(|f| f.reference_covariance_in_body).sum();
    Some(sum / frames.len() as f64)
}

/// The FLE model of a set of captures, in their order: their independent covariances, the
/// focal-length and principal-point terms, the tip-offset terms (one per principal axis of
/// its covariance) and the reference-pose terms (one per principal axis).
#[must_use]
pub fn session_fle_model(captures: &[CaptureFle], sources: &SharedErrorSources) -> FleModel {
    let mut shared = Vec::new();
    if sources.focal_length_relative_sigma > 0.0 {
        shared.push(SharedFleTerm {
            name: "focal length".into(),
            sigma: sources.focal_length_relative_sigma,
            sensitivity_mm: captures
                .iter()
                .map(|c| c.intrinsics_sensitivity_mm.focal_mm)
                .collect(),
        });
    }
    if sources.principal_point_sigma_px > 0.0 {
        for (name, pick) in [
            ("principal point cx", 0usize),
            ("principal point cy", 1usize),
        ] {
            shared.push(SharedFleTerm {
                name: name.into(),
                sigma: sources.principal_point_sigma_px,
                sensitivity_mm: captures
                    .iter()
                    .map(|c| {
                        let s = &c.intrinsics_sensitivity_mm;
                        if pick == 0 {
                            s.cx_mm_per_px
                        } else {
                            s.cy_mm_per_px
                        }
                    })
                    .collect(),
            });
        }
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
    if let Some(reference) = sources.reference_pose_covariance {
        // A body-frame pose error δ = [δθ; δt] moves the tip p (reference frame) by
        // [p]× δθ − δt: the same rigid motion for every capture.
        let eigen = reference.symmetric_eigen();
        for k in 0..6 {
            let variance = eigen.eigenvalues[k];
            if variance > 0.0 {
                let axis = eigen.eigenvectors.column(k).into_owned();
                let rotation = Vector3::new(axis[0], axis[1], axis[2]);
                let translation = Vector3::new(axis[3], axis[4], axis[5]);
                shared.push(SharedFleTerm {
                    name: format!("reference pose, axis {k}"),
                    sigma: variance.sqrt(),
                    sensitivity_mm: captures
                        .iter()
                        .map(|c| c.tip_in_reference_mm.coords.cross(&rotation) - translation)
                        .collect(),
                });
            }
        }
    }
    let reference_shared = sources.reference_pose_covariance.is_some();
    FleModel {
        independent_covariance_mm2: captures
            .iter()
            .map(|c| {
                if reference_shared {
                    c.tool_covariance_mm2
                } else {
                    c.independent_covariance_mm2
                }
            })
            .collect(),
        shared,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_noise::Noise as Normal;
    use nalgebra::{Translation3, UnitQuaternion, Vector6};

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
        let tip = Vector3::new(0.0, -130.0, -5.0);
        let tool = TrackedPose {
            camera_from_body: &camera_from_tool,
            covariance: &tool_cov,
        };
        let reference = TrackedPose {
            camera_from_body: &camera_from_reference,
            covariance: &reference_cov,
        };
        let predicted =
            tip_frame_uncertainty(&tool, &reference, &tip, IntrinsicsSensitivity::default());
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
    fn central_difference_sensitivity_of_a_depth_stretch_is_along_the_axis() {
        // A relative focal error ε seen as a depth stretch of both bodies (1+ε): the tip in
        // the reference frame moves along the optical axis by ε (z_tool − z_ref).
        let camera_from_tool = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 450.0),
            UnitQuaternion::from_euler_angles(0.5, -0.2, 0.1),
        );
        let camera_from_reference = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 560.0),
            UnitQuaternion::from_euler_angles(-0.3, 0.6, 0.2),
        );
        let tip = Vector3::new(0.0, -130.0, -5.0);
        let stretch = |p: &Isometry3<f64>, e: f64| {
            let mut q = *p;
            q.translation.vector.z *= 1.0 + e;
            q
        };
        let h = 1e-3;
        let (tp, rp) = (
            stretch(&camera_from_tool, h),
            stretch(&camera_from_reference, h),
        );
        let (tm, rm) = (
            stretch(&camera_from_tool, -h),
            stretch(&camera_from_reference, -h),
        );
        let g = tip_sensitivity_mm((&tp, &rp), (&tm, &rm), &tip, h);
        let axis_in_reference = camera_from_reference.rotation.inverse() * Vector3::z();
        assert!((g - axis_in_reference * (450.0 - 560.0)).norm() < 1e-9);
    }

    #[test]
    fn window_divides_image_noise_by_the_frames_but_not_the_shared_terms() {
        let frame = TipFrameUncertainty {
            tip_in_reference_mm: Point3::new(1.0, 2.0, 3.0),
            covariance_mm2: Matrix3::from_diagonal(&Vector3::new(0.04, 0.01, 0.25)),
            tool_covariance_mm2: Matrix3::from_diagonal(&Vector3::new(0.03, 0.01, 0.05)),
            reference_covariance_in_body: Matrix6::identity() * 1e-6,
            intrinsics_sensitivity_mm: IntrinsicsSensitivity {
                focal_mm: Vector3::new(0.0, 0.0, 80.0),
                cx_mm_per_px: Vector3::new(0.1, 0.0, 0.0),
                cy_mm_per_px: Vector3::zeros(),
            },
            reference_from_tool_rotation: Matrix3::identity(),
        };
        let capture = capture_fle(&[frame; 10]).unwrap();
        assert!((capture.independent_covariance_mm2 - frame.covariance_mm2 / 10.0).norm() < 1e-15);
        let (c, f) = (
            capture.intrinsics_sensitivity_mm,
            frame.intrinsics_sensitivity_mm,
        );
        assert!(
            (c.focal_mm - f.focal_mm).norm() + (c.cx_mm_per_px - f.cx_mm_per_px).norm() < 1e-12
        );
        let model = session_fle_model(
            &[capture, capture],
            &SharedErrorSources {
                focal_length_relative_sigma: 0.003,
                principal_point_sigma_px: 1.0,
                tip_offset_covariance_mm2: Some(Matrix3::identity() * 0.01),
                reference_pose_covariance: None,
            },
        );
        assert_eq!(model.fiducial_count(), 2);
        assert_eq!(model.shared.len(), 6);
        // Shared terms add σ_ε² g gᵀ + σ_c² g_c g_cᵀ + Σ_tip to each capture.
        let total = model.total_covariance_mm2(0).unwrap();
        let expected = frame.covariance_mm2 / 10.0
            + Matrix3::from_diagonal(&Vector3::new(0.01, 0.0, (0.003f64 * 80.0).powi(2)))
            + Matrix3::identity() * 0.01;
        assert!((total - expected).norm() < 1e-12);
        assert!(capture_fle(&[]).is_none());
    }

    #[test]
    fn a_shared_reference_pose_error_moves_every_capture_rigidly_and_fre_cannot_see_it() {
        use super::super::fle_tre::{expected_fre_rms_mm, predict_tre_first_order};
        let tips = [
            Point3::new(0.0, 95.0, 20.0),
            Point3::new(0.0, 0.0, 110.0),
            Point3::new(0.0, -100.0, 10.0),
            Point3::new(75.0, 5.0, -5.0),
            Point3::new(-75.0, 5.0, -5.0),
        ];
        let captures: Vec<CaptureFle> = tips
            .iter()
            .map(|p| CaptureFle {
                independent_covariance_mm2: Matrix3::identity() * 0.01,
                tool_covariance_mm2: Matrix3::zeros(),
                tip_in_reference_mm: *p,
                intrinsics_sensitivity_mm: IntrinsicsSensitivity::default(),
                reference_from_tool_rotation: Matrix3::identity(),
                frames: 10,
            })
            .collect();
        let mut reference = Matrix6::zeros();
        for k in 0..3 {
            reference[(k, k)] = 1e-6; // (1 mrad)²
            reference[(k + 3, k + 3)] = 0.04; // (0.2 mm)²
        }
        let model = session_fle_model(
            &captures,
            &SharedErrorSources {
                focal_length_relative_sigma: 0.0,
                principal_point_sigma_px: 0.0,
                tip_offset_covariance_mm2: None,
                reference_pose_covariance: Some(reference),
            },
        );
        // The tool share (zero here) is what stays independent.
        assert!(
            model
                .independent_covariance_mm2
                .iter()
                .all(|c| c.norm() == 0.0)
        );
        assert!(expected_fre_rms_mm(&tips, &model).unwrap() < 1e-9);
        let target = Point3::new(30.0, -60.0, 150.0);
        let predicted = predict_tre_first_order(&tips, &model, &target).unwrap();
        let mut j = SMatrix::<f64, 3, 6>::zeros();
        j.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&target.coords.cross_matrix());
        j.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(-Matrix3::identity()));
        let expected = j * reference * j.transpose();
        assert!((predicted.covariance_mm2 - expected).norm() < 1e-12);
    }
}
