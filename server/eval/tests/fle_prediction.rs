#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic
//! The intrinsics sensitivities the TRE prediction study feeds to
//! `surgnav_core::registration::fle_model` (re-solving each pose with the intrinsics moved)
//! predict what a real intrinsics error does to the captured tip, with the tracker's own
//! pose solver, on noise-free corners.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use surgnav_core::registration::fle_model::tip_sensitivity_mm;
use surgnav_eval::registration::{
    FOCAL_STEP, POINTER, PRINCIPAL_POINT_STEP_PX, REFERENCE, head_app, poses_with_intrinsics_moved,
};
use surgnav_vision::pose::{Correspondence, Pinhole, marker_object_points, refine_pose};

/// The error model's default intrinsics error: focal +0.3 %, principal point (+1, −1) px.
const FOCAL_ERROR: f64 = 0.003;
const PRINCIPAL_POINT_ERROR_PX: [f64; 2] = [1.0, -1.0];
/// First order: the prediction may differ from the re-solved truth by this share of the
/// shift (second-order terms at 0.3 % and 1 px are far smaller).
const RELATIVE_TOLERANCE: f64 = 0.1;

fn corners(
    body: &surgnav_config::RigidBody,
    camera_from_body: &Isometry3<f64>,
    pinhole: &Pinhole,
) -> Vec<Correspondence> {
    body.markers
        .iter()
        .flat_map(|m| {
            marker_object_points(m.marker.edge_mm)
                .into_iter()
                .map(move |c| m.body_from_marker * c)
        })
        .map(|point_in_body| Correspondence {
            point_in_body,
            image_px: pinhole
                .project(&(camera_from_body * point_in_body))
                .unwrap(),
        })
        .collect()
}

#[test]
fn resolved_intrinsics_sensitivities_predict_the_tip_shift_of_a_real_intrinsics_error() {
    let app = head_app().unwrap();
    let body = |name: &str| app.bodies.iter().find(|b| b.name == name).unwrap();
    let (pointer, reference) = (body(POINTER), body(REFERENCE));
    let tip = Vector3::new(0.0, -130.0, -5.0);
    let truth = Pinhole {
        fx: 1000.0,
        fy: 1000.0,
        cx: 639.5,
        cy: 359.5,
        width: 1280,
        height: 720,
    };
    let reported = Pinhole {
        fx: truth.fx * (1.0 + FOCAL_ERROR),
        fy: truth.fy * (1.0 + FOCAL_ERROR),
        cx: truth.cx + PRINCIPAL_POINT_ERROR_PX[0],
        cy: truth.cy + PRINCIPAL_POINT_ERROR_PX[1],
        ..truth
    };
    // Pointer and reference as in the landmark scene: half a metre away, off the axis,
    // tilted toward the camera, at different depths.
    let cases = [
        (
            Isometry3::from_parts(
                Translation3::new(60.0, -40.0, 470.0),
                UnitQuaternion::from_euler_angles(2.7, 0.3, 0.2),
            ),
            Isometry3::from_parts(
                Translation3::new(-70.0, 30.0, 540.0),
                UnitQuaternion::from_euler_angles(2.9, -0.4, -0.1),
            ),
        ),
        (
            Isometry3::from_parts(
                Translation3::new(-20.0, 50.0, 520.0),
                UnitQuaternion::from_euler_angles(3.4, -0.2, 0.6),
            ),
            Isometry3::from_parts(
                Translation3::new(90.0, -20.0, 500.0),
                UnitQuaternion::from_euler_angles(2.8, 0.5, 0.3),
            ),
        ),
    ];
    for (k, (tool_true, reference_true)) in cases.iter().enumerate() {
        let tip_true = (reference_true.inverse() * tool_true) * Point3::from(tip);
        // What the tracker reports with the wrong intrinsics, from the true image.
        let solve = |b, pose: &Isometry3<f64>| {
            refine_pose(&reported, &corners(b, pose, &truth), pose, 0.05)
                .unwrap()
                .camera_from_body
        };
        let tool = solve(pointer, tool_true);
        let refr = solve(reference, reference_true);
        let shift = (refr.inverse() * tool) * Point3::from(tip) - tip_true;
        // The study's sensitivities, from the measured poses and the reported intrinsics.
        let tm = poses_with_intrinsics_moved(pointer, &tool, &reported).unwrap();
        let rm = poses_with_intrinsics_moved(reference, &refr, &reported).unwrap();
        let g = |i: usize, step: f64| {
            tip_sensitivity_mm(
                (&tm[2 * i], &rm[2 * i]),
                (&tm[2 * i + 1], &rm[2 * i + 1]),
                &tip,
                step,
            )
        };
        // The reported intrinsics are off by (+ε, +δcx, +δcy) from the truth; the solution
        // moves by the sensitivities times those errors.
        let predicted = g(0, FOCAL_STEP) * FOCAL_ERROR
            + g(1, PRINCIPAL_POINT_STEP_PX) * PRINCIPAL_POINT_ERROR_PX[0]
            + g(2, PRINCIPAL_POINT_STEP_PX) * PRINCIPAL_POINT_ERROR_PX[1];
        assert!(
            shift.norm() > 0.02,
            "case {k}: the intrinsics error should move the tip measurably ({shift:?})"
        );
        assert!(
            (predicted - shift).norm() < RELATIVE_TOLERANCE * shift.norm(),
            "case {k}: predicted shift {predicted:?} mm, re-solved {shift:?} mm"
        );
    }
}
