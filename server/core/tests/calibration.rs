#![allow(clippy::unwrap_used, clippy::expect_used)] // tests

mod common;

use common::{TestRng, angle_between_deg, pose_about_pivot, rotation_noise};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use proptest::prelude::*;
use surgnav_core::calibration::averaging::{AveragingError, StillnessLimits, average_poses};
use surgnav_core::calibration::calibrator::{CalibratorSample, calibrate_with_calibrator};
use surgnav_core::calibration::marker_to_marker::{
    MarkerToMarkerSample, calibrate_marker_to_marker,
};
use surgnav_core::calibration::pivot::{PivotConfig, PivotError, calibrate_pivot};
use surgnav_core::calibration::spin::{SpinConfig, SpinError, calibrate_spin};
use surgnav_core::geometry::markley_average;

/// Acceptance: tip within 0.5 mm of truth (half the ~1 mm SurgNavAR reports).
const PLUS_TIP_TOLERANCE_MM: f64 = 0.5;
/// Acceptance: shaft within 0.5° of truth.
const PLUS_SHAFT_TOLERANCE_DEG: f64 = 0.5;
/// Stylus tip distance from the marker origin in PLUS's fake-tracker pivot case (mm).
const PLUS_STYLUS_LENGTH_MM: f64 = 210.0;
/// Noise-free recovery should be exact up to floating point on ~1e3 mm coordinates.
const EXACT_TOLERANCE_MM: f64 = 1e-6;

/// The PLUS stylus-calibration case, regenerated the way its fake tracker
/// (`vtkPlusFakeTracker`, pivot-calibration mode) does: a stylus whose tip is 210 mm from the
/// marker origin, swung about two axes (±60° each) around a fixed pivot. We add what a real
/// camera adds: 0.2 mm / 0.1° Gaussian noise on every pose, and 5 % gross outliers (marker
/// mis-detections displacing the pose by 10–30 mm).
struct PlusCase {
    samples: Vec<Isometry3<f64>>,
    tip_in_tool: Vector3<f64>,
    pivot_in_world: Point3<f64>,
    outlier_indices: Vec<usize>,
}

fn plus_stylus_case(seed: u64) -> PlusCase {
    let mut rng = TestRng::new(seed);
    // Tip along the marker's x axis with a small lateral offset, like a real stylus body.
    let tip_in_tool = Vector3::new(PLUS_STYLUS_LENGTH_MM, 0.0, 0.0);
    let pivot_in_world = Point3::new(-40.0, 120.0, -1100.0);
    let base = UnitQuaternion::from_euler_angles(0.2, -0.4, 1.0);
    let mut samples = Vec::new();
    let mut outlier_indices = Vec::new();
    for i in 0..100 {
        let a = rng.range(-60.0, 60.0).to_radians();
        let b = rng.range(-60.0, 60.0).to_radians();
        // Tilt about the two tool axes perpendicular to the shaft (y, z).
        let rotation = base
            * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), a)
            * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), b);
        let clean = pose_about_pivot(rotation, &tip_in_tool, &pivot_in_world);
        let mut noisy = Isometry3::from_parts(
            Translation3::from(clean.translation.vector + rng.gaussian_vector(0.2)),
            rotation_noise(&mut rng, 0.1) * clean.rotation,
        );
        if i % 20 == 7 {
            noisy.translation.vector += rng.direction() * rng.range(10.0, 30.0);
            outlier_indices.push(i);
        }
        samples.push(noisy);
    }
    PlusCase {
        samples,
        tip_in_tool,
        pivot_in_world,
        outlier_indices,
    }
}

#[test]
fn plus_stylus_case_recovers_tip_and_shaft_and_rejects_outliers() {
    let case = plus_stylus_case(20_250_501);
    let result = calibrate_pivot(&case.samples, &PivotConfig::default()).unwrap();
    let tip_error_mm = (result.tip_offset_mm - case.tip_in_tool).norm();
    let shaft_error_deg = angle_between_deg(&result.tip_offset_mm, &case.tip_in_tool);
    let pivot_error_mm = (result.pivot_mm - case.pivot_in_world).norm();
    println!(
        "PLUS case: tip error {tip_error_mm:.3} mm, shaft error {shaft_error_deg:.3}°, pivot error \
         {pivot_error_mm:.3} mm, RMS {:.3} mm, rejected {}, cond {:.2}, coverage {:?}",
        result.rms_residual_mm,
        result.samples_rejected,
        result.condition_number,
        result.rotation_coverage
    );
    assert!(
        tip_error_mm < PLUS_TIP_TOLERANCE_MM,
        "tip error {tip_error_mm} mm"
    );
    assert!(
        shaft_error_deg < PLUS_SHAFT_TOLERANCE_DEG,
        "shaft error {shaft_error_deg}°"
    );
    for &i in &case.outlier_indices {
        assert!(!result.kept[i], "outlier sample {i} was kept");
    }
    assert!(result.samples_rejected >= case.outlier_indices.len());
    // 3σ on clean residuals removes at most a handful of good samples.
    assert!(result.samples_rejected <= case.outlier_indices.len() + 3);
    assert_eq!(
        result.samples_used + result.samples_rejected,
        case.samples.len()
    );
    assert!(result.rotation_coverage.max_angle_deg > 100.0);
    assert!(result.rotation_coverage.secondary_axis_rms_deg > 20.0);
}

#[test]
fn plus_stylus_spin_recovers_shaft_direction() {
    let mut rng = TestRng::new(7);
    let tip_in_tool = Vector3::new(PLUS_STYLUS_LENGTH_MM, 0.0, 0.0);
    let pivot = Point3::new(-40.0, 120.0, -1100.0);
    let base = UnitQuaternion::from_euler_angles(0.2, -0.4, 1.0);
    let samples: Vec<Isometry3<f64>> = (0..60)
        .map(|_| {
            let spin = UnitQuaternion::from_axis_angle(
                &Vector3::x_axis(),
                rng.range(-90.0, 90.0).to_radians(),
            );
            let clean = pose_about_pivot(base * spin, &tip_in_tool, &pivot);
            Isometry3::from_parts(
                clean.translation,
                rotation_noise(&mut rng, 0.1) * clean.rotation,
            )
        })
        .collect();
    let result = calibrate_spin(&samples, &tip_in_tool, &SpinConfig::default()).unwrap();
    // Shaft points from the tip towards the marker: −x here.
    let error_deg = angle_between_deg(&result.shaft_direction_in_tool, &-Vector3::x());
    println!(
        "PLUS spin: shaft error {error_deg:.3}°, range {:.1}°",
        result.spin_range_deg
    );
    assert!(
        error_deg < PLUS_SHAFT_TOLERANCE_DEG,
        "shaft error {error_deg}°"
    );
    assert!(result.spin_range_deg > 150.0);
    let tip_z = result.tool_from_tip.rotation * Vector3::z();
    assert!(angle_between_deg(&tip_z, &result.shaft_direction_in_tool) < 1e-9);
    assert!((result.tool_from_tip.translation.vector - tip_in_tool).norm() < EXACT_TOLERANCE_MM);
}

fn clean_pivot_samples(
    tip: &Vector3<f64>,
    count: usize,
    max_angle_deg: f64,
    seed: u64,
) -> Vec<Isometry3<f64>> {
    let mut rng = TestRng::new(seed);
    let pivot = Point3::new(10.0, 20.0, 500.0);
    (0..count)
        .map(|_| {
            let r = UnitQuaternion::from_euler_angles(
                rng.range(-max_angle_deg, max_angle_deg).to_radians(),
                rng.range(-max_angle_deg, max_angle_deg).to_radians(),
                rng.range(-max_angle_deg, max_angle_deg).to_radians(),
            );
            pose_about_pivot(r, tip, &pivot)
        })
        .collect()
}

#[test]
fn pivot_recovers_exact_tip_without_noise() {
    let tip = Vector3::new(3.0, -5.0, 180.0);
    let samples = clean_pivot_samples(&tip, 40, 40.0, 1);
    let result = calibrate_pivot(&samples, &PivotConfig::default()).unwrap();
    assert!((result.tip_offset_mm - tip).norm() < EXACT_TOLERANCE_MM);
    assert!((result.pivot_mm - Point3::new(10.0, 20.0, 500.0)).norm() < EXACT_TOLERANCE_MM);
    assert!(result.rms_residual_mm < EXACT_TOLERANCE_MM);
    assert_eq!(result.residuals_mm.len(), 40);
}

#[test]
fn pivot_rejects_samples_without_rotation() {
    let tip = Vector3::new(0.0, 0.0, 150.0);
    let samples = clean_pivot_samples(&tip, 40, 5.0, 2);
    let error = calibrate_pivot(&samples, &PivotConfig::default()).unwrap_err();
    assert!(
        matches!(error, PivotError::TooLittleRotation { max_angle_deg, .. } if max_angle_deg < 30.0),
        "{error:?}"
    );
}

#[test]
fn pivot_rejects_rotation_about_a_single_axis_as_ill_conditioned() {
    let tip = Vector3::new(0.0, 0.0, 150.0);
    let pivot = Point3::new(0.0, 0.0, 400.0);
    let samples: Vec<_> = (0..40)
        .map(|i| {
            let angle = (f64::from(i) * 3.0 - 60.0).to_radians();
            pose_about_pivot(
                UnitQuaternion::from_axis_angle(&Vector3::x_axis(), angle),
                &tip,
                &pivot,
            )
        })
        .collect();
    let error = calibrate_pivot(&samples, &PivotConfig::default()).unwrap_err();
    assert!(
        matches!(error, PivotError::IllConditioned { condition_number, .. } if condition_number > 100.0),
        "{error:?}"
    );
}

#[test]
fn pivot_rejects_tip_that_slid() {
    // The tip drifts 8 mm across the divot during the capture, in an oscillating pattern
    // unrelated to the rotations, as when it slips back and forth.
    let tip = Vector3::new(0.0, 0.0, 150.0);
    let mut samples = clean_pivot_samples(&tip, 60, 40.0, 3);
    for (i, sample) in samples.iter_mut().enumerate() {
        let phase = i as f64 * 0.7;
        sample.translation.vector +=
            Vector3::new(4.0 * phase.sin(), 4.0 * (1.3 * phase).cos(), 0.0);
    }
    let error = calibrate_pivot(&samples, &PivotConfig::default()).unwrap_err();
    assert!(
        matches!(error, PivotError::TipSlid { rms_residual_mm, .. } if rms_residual_mm > 1.0),
        "{error:?}"
    );
}

#[test]
fn pivot_rejects_too_few_samples() {
    let samples = clean_pivot_samples(&Vector3::new(0.0, 0.0, 150.0), 5, 40.0, 4);
    assert_eq!(
        calibrate_pivot(&samples, &PivotConfig::default()).unwrap_err(),
        PivotError::TooFewSamples {
            required: 20,
            actual: 5
        }
    );
}

#[test]
fn pivot_rejects_nan_sample() {
    let mut samples = clean_pivot_samples(&Vector3::new(0.0, 0.0, 150.0), 30, 40.0, 5);
    samples[11].translation.vector.y = f64::NAN;
    assert_eq!(
        calibrate_pivot(&samples, &PivotConfig::default()).unwrap_err(),
        PivotError::NonFinite { index: 11 }
    );
}

#[test]
fn pivot_rejects_more_outliers_than_allowed() {
    let case = plus_stylus_case(11);
    let config = PivotConfig {
        max_rejected_fraction: 0.02,
        ..PivotConfig::default()
    };
    let error = calibrate_pivot(&case.samples, &config).unwrap_err();
    assert!(
        matches!(error, PivotError::TooManyRejected { rejected, total: 100, .. } if rejected >= 5),
        "{error:?}"
    );
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn pivot_recovers_random_tip_offsets(
        x in -50.0..50.0f64, y in -50.0..50.0f64, z in 50.0..300.0f64, seed in 0u64..1000,
    ) {
        let tip = Vector3::new(x, y, z);
        let samples = clean_pivot_samples(&tip, 30, 45.0, seed);
        let result = calibrate_pivot(&samples, &PivotConfig::default()).unwrap();
        prop_assert!((result.tip_offset_mm - tip).norm() < EXACT_TOLERANCE_MM);
    }

    #[test]
    fn markley_average_of_symmetric_perturbations_is_the_centre(
        cx in -3.0..3.0f64, cy in -3.0..3.0f64, cz in -3.0..3.0f64,
        perturbations in prop::collection::vec((-0.9..0.9f64, -0.9..0.9f64, -0.9..0.9f64), 1..8),
    ) {
        let centre = UnitQuaternion::from_scaled_axis(Vector3::new(cx, cy, cz));
        let mut rotations = Vec::new();
        for (a, b, c) in perturbations {
            // Each ± pair is symmetric about the centre, and also about the centre turned half
            // a turn about w; the centre is the nearer of the two (the chordal mean) only while
            // |w| < 90°: here |w| ≤ 0.9·√3 rad = 89.3°. (At |w| = 96° the half turn is the
            // correct average, 84° from both rotations.)
            let w = Vector3::new(a, b, c);
            rotations.push(centre * UnitQuaternion::from_scaled_axis(w));
            rotations.push(centre * UnitQuaternion::from_scaled_axis(-w));
        }
        let average = markley_average(&rotations).unwrap();
        prop_assert!(average.angle_to(&centre) < 1e-9, "{}", average.angle_to(&centre));
    }
}

#[test]
fn spin_rejects_too_little_spin() {
    let tip = Vector3::new(0.0, 0.0, -150.0);
    let pivot = Point3::origin();
    let samples: Vec<_> = (0..20)
        .map(|i| {
            let spin =
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), f64::from(i).to_radians());
            pose_about_pivot(spin, &tip, &pivot)
        })
        .collect();
    let error = calibrate_spin(&samples, &tip, &SpinConfig::default()).unwrap_err();
    assert!(
        matches!(error, SpinError::TooLittleSpin { spin_range_deg, .. } if (spin_range_deg - 19.0).abs() < 1e-6),
        "{error:?}"
    );
}

#[test]
fn spin_rejects_tilting_that_is_not_a_spin() {
    let tip = Vector3::new(0.0, 0.0, -150.0);
    let samples = clean_pivot_samples(&tip, 30, 40.0, 6);
    let error = calibrate_spin(&samples, &tip, &SpinConfig::default()).unwrap_err();
    assert!(matches!(error, SpinError::NotASpin { .. }), "{error:?}");
}

#[test]
fn spin_rejects_too_few_and_nan_samples() {
    let tip = Vector3::new(0.0, 0.0, -150.0);
    let samples = clean_pivot_samples(&tip, 3, 40.0, 7);
    assert_eq!(
        calibrate_spin(&samples, &tip, &SpinConfig::default()).unwrap_err(),
        SpinError::TooFewSamples {
            required: 10,
            actual: 3
        }
    );
    let mut samples = clean_pivot_samples(&tip, 12, 40.0, 7);
    samples[4].rotation =
        UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(f64::NAN, 0.0, 0.0, 0.0));
    assert_eq!(
        calibrate_spin(&samples, &tip, &SpinConfig::default()).unwrap_err(),
        SpinError::NonFinite { index: 4 }
    );
}

/// A tool held in a calibrator: returns samples and the true tool_from_hole.
fn calibrator_samples(
    rng: &mut TestRng,
    count: usize,
    noise_mm: f64,
    drift_mm_per_sample: f64,
) -> (Vec<CalibratorSample>, Isometry3<f64>) {
    let tool_from_hole =
        Isometry3::new(Vector3::new(5.0, -3.0, 190.0), Vector3::new(0.4, -0.2, 0.9));
    let world_from_tool = Isometry3::new(
        Vector3::new(100.0, 50.0, 600.0),
        Vector3::new(-0.3, 1.2, 0.1),
    );
    let samples = (0..count)
        .map(|i| {
            let jitter = Isometry3::from_parts(
                Translation3::from(
                    rng.gaussian_vector(noise_mm) + Vector3::x() * drift_mm_per_sample * i as f64,
                ),
                rotation_noise(rng, 0.05),
            );
            CalibratorSample {
                world_from_tool: jitter * world_from_tool,
                world_from_hole: world_from_tool * tool_from_hole,
            }
        })
        .collect();
    (samples, tool_from_hole)
}

#[test]
fn calibrator_recovers_tip_offset_and_shaft_direction() {
    let mut rng = TestRng::new(8);
    let (samples, truth) = calibrator_samples(&mut rng, 60, 0.1, 0.0);
    let result = calibrate_with_calibrator(&samples, &StillnessLimits::default()).unwrap();
    let truth_shaft = truth.rotation * Vector3::z();
    assert!((result.tip_offset_mm - truth.translation.vector).norm() < 0.2);
    assert!(angle_between_deg(&result.shaft_direction_in_tool, &truth_shaft) < 0.1);
    assert!(result.spread.translation_rms_mm > 0.0 && result.spread.translation_rms_mm < 1.0);
    assert_eq!(result.spread.sample_count, 60);
}

/// The tool turned about its shaft (roll) or tilted, by up to `amplitude_deg`, tip seated.
fn turned_in_hole(
    about_shaft: bool,
    amplitude_deg: f64,
) -> (Vec<CalibratorSample>, Isometry3<f64>) {
    let tool_from_hole =
        Isometry3::new(Vector3::new(5.0, -3.0, 190.0), Vector3::new(0.4, -0.2, 0.9));
    let world_from_hole = Isometry3::new(
        Vector3::new(90.0, 40.0, 500.0),
        Vector3::new(0.2, 0.3, -0.1),
    );
    let samples = (0..60)
        .map(|i| {
            let angle = (amplitude_deg * (i as f64 * 0.3).sin()).to_radians();
            let axis = if about_shaft {
                Vector3::z_axis()
            } else {
                Vector3::x_axis()
            };
            // Rotating about the hole frame's own axis through its origin (the tip).
            let hole_from_turned = Isometry3::from_parts(
                Translation3::identity(),
                UnitQuaternion::from_axis_angle(&axis, angle),
            );
            let world_from_tool = world_from_hole * hole_from_turned * tool_from_hole.inverse();
            CalibratorSample {
                world_from_tool,
                world_from_hole,
            }
        })
        .collect();
    (samples, tool_from_hole)
}

#[test]
fn calibrator_accepts_a_tool_turned_about_its_shaft_in_the_hole() {
    let (samples, truth) = turned_in_hole(true, 15.0);
    let result = calibrate_with_calibrator(&samples, &StillnessLimits::default()).unwrap();
    assert!((result.tip_offset_mm - truth.translation.vector).norm() < EXACT_TOLERANCE_MM);
    let truth_shaft = truth.rotation * Vector3::z();
    assert!(angle_between_deg(&result.shaft_direction_in_tool, &truth_shaft) < 1e-6);
    assert!(result.spread.angular_rms_deg < 1e-6);
}

#[test]
fn calibrator_rejects_a_tool_tilted_in_the_hole() {
    let (samples, _) = turned_in_hole(false, 5.0);
    let error = calibrate_with_calibrator(&samples, &StillnessLimits::default()).unwrap_err();
    assert!(
        matches!(error, AveragingError::Moved { angular_rms_deg, .. } if angular_rms_deg > 1.0),
        "{error:?}"
    );
}

#[test]
fn calibrator_rejects_tool_that_moved() {
    let mut rng = TestRng::new(9);
    // 0.1 mm per sample over 60 samples: 6 mm of travel.
    let (samples, _) = calibrator_samples(&mut rng, 60, 0.1, 0.1);
    let error = calibrate_with_calibrator(&samples, &StillnessLimits::default()).unwrap_err();
    assert!(
        matches!(error, AveragingError::Moved { translation_rms_mm, .. } if translation_rms_mm > 1.0),
        "{error:?}"
    );
}

#[test]
fn calibrator_rejects_too_few_and_nan_samples() {
    let mut rng = TestRng::new(10);
    let (samples, _) = calibrator_samples(&mut rng, 4, 0.1, 0.0);
    assert_eq!(
        calibrate_with_calibrator(&samples, &StillnessLimits::default()).unwrap_err(),
        AveragingError::TooFewSamples {
            required: 10,
            actual: 4
        }
    );
    let (mut samples, _) = calibrator_samples(&mut rng, 20, 0.1, 0.0);
    samples[2].world_from_hole.translation.vector.z = f64::INFINITY;
    assert_eq!(
        calibrate_with_calibrator(&samples, &StillnessLimits::default()).unwrap_err(),
        AveragingError::NonFinite { index: 2 }
    );
}

#[test]
fn marker_to_marker_recovers_tool_from_tip() {
    let mut rng = TestRng::new(12);
    let reference_from_cylinder =
        Isometry3::new(Vector3::new(40.0, 0.0, 20.0), Vector3::new(0.0, 0.5, 0.0));
    let tool_from_tip = Isometry3::new(Vector3::new(0.0, 2.0, -160.0), Vector3::new(3.0, 0.1, 0.0));
    let world_from_reference = Isometry3::new(
        Vector3::new(-20.0, 80.0, 700.0),
        Vector3::new(0.1, 0.2, 0.3),
    );
    // Aligned: world_from_tool · tool_from_tip = world_from_reference · reference_from_cylinder.
    let world_from_tool = world_from_reference * reference_from_cylinder * tool_from_tip.inverse();
    let samples: Vec<_> = (0..30)
        .map(|_| MarkerToMarkerSample {
            world_from_tool: Isometry3::from_parts(
                Translation3::from(rng.gaussian_vector(0.1)),
                rotation_noise(&mut rng, 0.05),
            ) * world_from_tool,
            world_from_reference,
        })
        .collect();
    let result = calibrate_marker_to_marker(
        &samples,
        &reference_from_cylinder,
        &StillnessLimits::default(),
    )
    .unwrap();
    assert!((result.tip_offset_mm - tool_from_tip.translation.vector).norm() < 0.5);
    assert!(
        result
            .tool_from_tip
            .rotation
            .angle_to(&tool_from_tip.rotation)
            .to_degrees()
            < 0.1
    );
}

#[test]
fn marker_to_marker_rejects_user_who_moved() {
    let reference_from_cylinder = Isometry3::identity();
    let samples: Vec<_> = (0..30)
        .map(|i| MarkerToMarkerSample {
            // The user swings the tool through 15° during the window.
            world_from_tool: Isometry3::rotation(Vector3::y() * (f64::from(i) * 0.5).to_radians()),
            world_from_reference: Isometry3::translation(0.0, 0.0, 500.0),
        })
        .collect();
    let error = calibrate_marker_to_marker(
        &samples,
        &reference_from_cylinder,
        &StillnessLimits::default(),
    )
    .unwrap_err();
    assert!(
        matches!(error, AveragingError::Moved { angular_rms_deg, .. } if angular_rms_deg > 1.0),
        "{error:?}"
    );
}

#[test]
fn average_poses_reports_spread_of_a_known_pair() {
    let a = Isometry3::new(
        Vector3::new(1.0, 0.0, 0.0),
        Vector3::z() * 0.2_f64.to_radians(),
    );
    let b = Isometry3::new(
        Vector3::new(-1.0, 0.0, 0.0),
        -Vector3::z() * 0.2_f64.to_radians(),
    );
    let limits = StillnessLimits {
        min_samples: 2,
        ..StillnessLimits::default()
    };
    let average = average_poses(&[a, b], &limits).unwrap();
    assert!(average.mean.translation.vector.norm() < 1e-12);
    assert!(average.mean.rotation.angle() < 1e-12);
    assert!((average.spread.translation_rms_mm - 1.0).abs() < 1e-12);
    assert!((average.spread.angular_rms_deg - 0.2).abs() < 1e-9);
    assert!((average.spread.max_angular_deviation_deg - 0.2).abs() < 1e-9);
}
