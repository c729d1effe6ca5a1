#![allow(clippy::unwrap_used, clippy::expect_used)] // tests

use nalgebra::{Isometry3, Point3, Vector3};
use surgnav_core::guidance::{
    GuidanceError, Trajectory, TrajectoryGuidance, distance_to_polyline, trajectory_guidance,
};
use surgnav_core::manual::{Adjustment, AdjustmentFrame, Axis, ManualError, ManualPositioning};

/// Hand-computed figures are exact up to floating point.
const TOLERANCE: f64 = 1e-9;

fn assert_pose(actual: &Isometry3<f64>, expected: &Isometry3<f64>) {
    let difference = (actual.to_homogeneous() - expected.to_homogeneous()).norm();
    assert!(
        difference < TOLERANCE,
        "pose off by {difference}: {actual} vs {expected}"
    );
}

fn model_pose() -> Isometry3<f64> {
    // Model rotated 90° about reference z, at (100, 0, 0).
    Isometry3::new(
        Vector3::new(100.0, 0.0, 0.0),
        Vector3::z() * std::f64::consts::FRAC_PI_2,
    )
}

#[test]
fn translating_along_reference_x_moves_the_model_in_reference_x() {
    let mut manual = ManualPositioning::new(model_pose());
    manual
        .apply(&Adjustment::Translate {
            axis: Axis::X,
            distance_mm: 5.0,
            frame: AdjustmentFrame::Reference,
        })
        .unwrap();
    assert_pose(
        &manual.reference_from_image(),
        &(Isometry3::translation(5.0, 0.0, 0.0) * model_pose()),
    );
}

#[test]
fn translating_along_model_x_moves_the_model_along_its_own_x() {
    let mut manual = ManualPositioning::new(model_pose());
    manual
        .apply(&Adjustment::Translate {
            axis: Axis::X,
            distance_mm: 5.0,
            frame: AdjustmentFrame::Model,
        })
        .unwrap();
    // Model x is reference y after the 90° turn.
    assert!(
        (manual.reference_from_image().translation.vector - Vector3::new(100.0, 5.0, 0.0)).norm()
            < TOLERANCE
    );
    assert!(
        manual
            .reference_from_image()
            .rotation
            .angle_to(&model_pose().rotation)
            < TOLERANCE
    );
}

#[test]
fn rotating_about_a_centre_keeps_the_centre_fixed() {
    let mut manual = ManualPositioning::new(model_pose());
    let centre = Point3::new(100.0, 0.0, 0.0);
    manual
        .apply(&Adjustment::Rotate {
            axis: Axis::Z,
            angle_deg: -90.0,
            centre_mm: centre,
            frame: AdjustmentFrame::Reference,
        })
        .unwrap();
    assert_pose(
        &manual.reference_from_image(),
        &Isometry3::translation(100.0, 0.0, 0.0),
    );
}

#[test]
fn rotating_about_model_axis_through_model_point() {
    let mut manual = ManualPositioning::new(Isometry3::translation(10.0, 0.0, 0.0));
    // Rotate 180° about the model's z axis through model point (1, 0, 0) = reference (11, 0, 0).
    manual
        .apply(&Adjustment::Rotate {
            axis: Axis::Z,
            angle_deg: 180.0,
            centre_mm: Point3::new(1.0, 0.0, 0.0),
            frame: AdjustmentFrame::Model,
        })
        .unwrap();
    let pose = manual.reference_from_image();
    // Model origin (reference 10,0,0) goes to reference (12,0,0); model x now points −x.
    assert!((pose * Point3::origin() - Point3::new(12.0, 0.0, 0.0)).norm() < TOLERANCE);
    assert!((pose.rotation * Vector3::x() + Vector3::x()).norm() < TOLERANCE);
}

#[test]
fn six_dof_adjustment_in_another_frame_is_conjugated() {
    let reference_from_view = Isometry3::new(
        Vector3::new(0.0, 0.0, 300.0),
        Vector3::y() * std::f64::consts::FRAC_PI_2,
    );
    let delta = Isometry3::translation(0.0, 0.0, 7.0); // 7 mm along the view's z
    let mut manual = ManualPositioning::new(Isometry3::identity());
    manual
        .apply(&Adjustment::SixDof {
            delta,
            frame: AdjustmentFrame::Other(reference_from_view),
        })
        .unwrap();
    // View z is reference +x after a 90° turn about y.
    assert_pose(
        &manual.reference_from_image(),
        &Isometry3::translation(7.0, 0.0, 0.0),
    );
}

#[test]
fn undo_and_redo_walk_the_history() {
    let mut manual = ManualPositioning::new(model_pose());
    let step = |axis| Adjustment::Translate {
        axis,
        distance_mm: 1.0,
        frame: AdjustmentFrame::Reference,
    };
    manual.apply(&step(Axis::X)).unwrap();
    let after_first = manual.reference_from_image();
    manual.apply(&step(Axis::Y)).unwrap();
    let after_second = manual.reference_from_image();
    assert!(manual.undo());
    assert_pose(&manual.reference_from_image(), &after_first);
    assert!(manual.undo());
    assert_pose(&manual.reference_from_image(), &model_pose());
    assert!(!manual.undo(), "nothing left to undo");
    assert!(manual.redo());
    assert!(manual.redo());
    assert_pose(&manual.reference_from_image(), &after_second);
    assert!(!manual.redo());
}

#[test]
fn a_new_adjustment_clears_redo() {
    let mut manual = ManualPositioning::new(model_pose());
    let step = Adjustment::Translate {
        axis: Axis::Z,
        distance_mm: 2.0,
        frame: AdjustmentFrame::Reference,
    };
    manual.apply(&step).unwrap();
    assert!(manual.undo());
    manual.set(Isometry3::identity()).unwrap();
    assert!(!manual.redo());
}

#[test]
fn undo_depth_is_bounded() {
    let mut manual = ManualPositioning::new(Isometry3::identity()).with_max_undo(3);
    let step = Adjustment::Translate {
        axis: Axis::X,
        distance_mm: 1.0,
        frame: AdjustmentFrame::Reference,
    };
    for _ in 0..5 {
        manual.apply(&step).unwrap();
    }
    assert_eq!(manual.undo_depth(), 3);
    while manual.undo() {}
    // The oldest two steps were forgotten: we stop at x = 2.
    assert_pose(
        &manual.reference_from_image(),
        &Isometry3::translation(2.0, 0.0, 0.0),
    );
}

#[test]
fn manual_rejects_non_finite_adjustment_and_keeps_pose() {
    let mut manual = ManualPositioning::new(model_pose());
    let error = manual
        .apply(&Adjustment::Translate {
            axis: Axis::X,
            distance_mm: f64::NAN,
            frame: AdjustmentFrame::Reference,
        })
        .unwrap_err();
    assert_eq!(error, ManualError::NonFinite);
    assert_pose(&manual.reference_from_image(), &model_pose());
    assert_eq!(manual.undo_depth(), 0);
}

fn trajectory() -> Trajectory {
    // 100 mm along +z from the origin.
    Trajectory {
        entry_mm: Point3::origin(),
        exit_mm: Point3::new(0.0, 0.0, 100.0),
    }
}

/// Data-driven check of the trajectory figures against hand-computed values.
fn check(tip: Point3<f64>, shaft: Vector3<f64>, expected: TrajectoryGuidance) {
    let actual = trajectory_guidance(&tip, &shaft, &trajectory()).unwrap();
    for (name, a, e) in [
        (
            "tip_to_entry",
            actual.tip_to_entry_mm,
            expected.tip_to_entry_mm,
        ),
        (
            "tip_to_exit",
            actual.tip_to_exit_mm,
            expected.tip_to_exit_mm,
        ),
        (
            "distance_from_axis",
            actual.distance_from_axis_mm,
            expected.distance_from_axis_mm,
        ),
        ("depth", actual.depth_mm, expected.depth_mm),
        (
            "remaining",
            actual.remaining_to_exit_mm,
            expected.remaining_to_exit_mm,
        ),
        (
            "angle",
            actual.angle_to_trajectory_deg,
            expected.angle_to_trajectory_deg,
        ),
    ] {
        assert!((a - e).abs() < TOLERANCE, "{name}: {a} vs {e}");
    }
}

#[test]
fn guidance_figures_match_hand_computed_cases() {
    // On the axis, 30 mm deep, tool pointing along the trajectory (shaft points back, −z).
    check(
        Point3::new(0.0, 0.0, 30.0),
        Vector3::new(0.0, 0.0, -1.0),
        TrajectoryGuidance {
            tip_to_entry_mm: 30.0,
            tip_to_exit_mm: 70.0,
            distance_from_axis_mm: 0.0,
            depth_mm: 30.0,
            remaining_to_exit_mm: 70.0,
            angle_to_trajectory_deg: 0.0,
        },
    );
    // 3-4-5: 4 mm off axis at 3 mm depth; tool tilted 45° in x–z (shaft not normalised).
    check(
        Point3::new(4.0, 0.0, 3.0),
        Vector3::new(2.0, 0.0, -2.0),
        TrajectoryGuidance {
            tip_to_entry_mm: 5.0,
            tip_to_exit_mm: (16.0f64 + 97.0 * 97.0).sqrt(),
            distance_from_axis_mm: 4.0,
            depth_mm: 3.0,
            remaining_to_exit_mm: 97.0,
            angle_to_trajectory_deg: 45.0,
        },
    );
    // Before the entry (negative depth), tool perpendicular, then pointing backwards.
    check(
        Point3::new(0.0, 6.0, -8.0),
        Vector3::new(1.0, 0.0, 0.0),
        TrajectoryGuidance {
            tip_to_entry_mm: 10.0,
            tip_to_exit_mm: (36.0f64 + 108.0 * 108.0).sqrt(),
            distance_from_axis_mm: 6.0,
            depth_mm: -8.0,
            remaining_to_exit_mm: 108.0,
            angle_to_trajectory_deg: 90.0,
        },
    );
    // Past the exit: remaining is negative; tool pointing against the trajectory.
    check(
        Point3::new(0.0, 0.0, 110.0),
        Vector3::new(0.0, 0.0, 1.0),
        TrajectoryGuidance {
            tip_to_entry_mm: 110.0,
            tip_to_exit_mm: 10.0,
            distance_from_axis_mm: 0.0,
            depth_mm: 110.0,
            remaining_to_exit_mm: -10.0,
            angle_to_trajectory_deg: 180.0,
        },
    );
}

#[test]
fn guidance_rejects_degenerate_input() {
    let same = Trajectory {
        entry_mm: Point3::origin(),
        exit_mm: Point3::origin(),
    };
    assert_eq!(
        trajectory_guidance(&Point3::origin(), &Vector3::z(), &same).unwrap_err(),
        GuidanceError::DegenerateTrajectory
    );
    assert_eq!(
        trajectory_guidance(&Point3::origin(), &Vector3::zeros(), &trajectory()).unwrap_err(),
        GuidanceError::ZeroShaftDirection
    );
    assert_eq!(
        trajectory_guidance(
            &Point3::new(f64::NAN, 0.0, 0.0),
            &Vector3::z(),
            &trajectory()
        )
        .unwrap_err(),
        GuidanceError::NonFinite
    );
    assert_eq!(
        distance_to_polyline(&Point3::origin(), &[]).unwrap_err(),
        GuidanceError::EmptyPolyline
    );
}

#[test]
fn incision_distance_uses_the_closest_segment() {
    // An L-shaped incision: (0,0,0) → (10,0,0) → (10,10,0).
    let line = [
        Point3::origin(),
        Point3::new(10.0, 0.0, 0.0),
        Point3::new(10.0, 10.0, 0.0),
    ];
    // Beside the second segment.
    let d = distance_to_polyline(&Point3::new(13.0, 6.0, 4.0), &line).unwrap();
    assert_eq!(d.segment_index, 1);
    assert!((d.distance_mm - 5.0).abs() < TOLERANCE);
    assert!((d.closest_point_mm - Point3::new(10.0, 6.0, 0.0)).norm() < TOLERANCE);
    // Beyond the start: the closest point is the first vertex.
    let d = distance_to_polyline(&Point3::new(-3.0, -4.0, 0.0), &line).unwrap();
    assert_eq!(d.segment_index, 0);
    assert!((d.distance_mm - 5.0).abs() < TOLERANCE);
    // A single vertex is a point.
    let d = distance_to_polyline(&Point3::new(0.0, 3.0, 4.0), &line[..1]).unwrap();
    assert!((d.distance_mm - 5.0).abs() < TOLERANCE);
}
