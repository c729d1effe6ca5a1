#![allow(clippy::unwrap_used, clippy::expect_used)] // tests

mod common;

use common::TestRng;
use nalgebra::{Isometry3, Point3, Vector3};
use proptest::prelude::*;
use surgnav_core::registration::capture::{
    CaptureConfig, CaptureError, CaptureSelection, capture_landmark,
};
use surgnav_core::registration::fle_tre::{FiducialConfiguration, fle_rms_from_fre_mm};
use surgnav_core::registration::paired_point::{
    PairedPointRegistration, PointSet, RegistrationConfig, RegistrationError,
    register_paired_points,
};

/// Noise-free registration of ~100 mm coordinates is exact to floating point.
const EXACT_TOLERANCE_MM: f64 = 1e-6;
/// Fitzpatrick's formula is first order and its FLE comes from a 10-point FRE: the target is a
/// mean prediction within 30 % of the measured mean.
const FITZPATRICK_RELATIVE_TOLERANCE: f64 = 0.3;

/// Six landmarks spread like skull fiducials (mm, image space).
fn skull_landmarks() -> Vec<Point3<f64>> {
    vec![
        Point3::new(-70.0, 0.0, 0.0),
        Point3::new(70.0, 5.0, 0.0),
        Point3::new(0.0, 90.0, 10.0),
        Point3::new(0.0, -80.0, 20.0),
        Point3::new(10.0, 10.0, 80.0),
        Point3::new(-30.0, 40.0, 50.0),
    ]
}

fn transform() -> Isometry3<f64> {
    Isometry3::new(
        Vector3::new(150.0, -40.0, 900.0),
        Vector3::new(0.3, -1.1, 2.0),
    )
}

fn register(
    image: &[Point3<f64>],
    reference: &[Point3<f64>],
) -> Result<PairedPointRegistration, RegistrationError> {
    register_paired_points(image, reference, &RegistrationConfig::default())
}

/// Data-driven check: registering `image` onto `truth · image` recovers `truth` exactly.
fn check_recovers(image: &[Point3<f64>], truth: &Isometry3<f64>) {
    let reference: Vec<_> = image.iter().map(|p| truth * p).collect();
    let result = register(image, &reference).unwrap();
    let difference = (result.reference_from_image.to_homogeneous() - truth.to_homogeneous()).norm();
    assert!(difference < EXACT_TOLERANCE_MM, "difference {difference}");
    assert!(result.fre_mm < EXACT_TOLERANCE_MM);
    assert!(result.outliers.is_empty());
}

#[test]
fn registration_recovers_known_transforms() {
    check_recovers(&skull_landmarks(), &transform());
    check_recovers(&skull_landmarks()[..3], &transform());
    check_recovers(&skull_landmarks(), &Isometry3::identity());
    // Planar landmarks are fine.
    let planar: Vec<_> = skull_landmarks()
        .iter()
        .map(|p| Point3::new(p.x, p.y, 0.0))
        .collect();
    check_recovers(&planar, &transform());
}

#[test]
fn registration_rejects_collinear_points() {
    let line: Vec<_> = (0..5)
        .map(|i| Point3::new(f64::from(i) * 20.0, 2.0 * f64::from(i), 0.0))
        .collect();
    let reference: Vec<_> = line.iter().map(|p| transform() * p).collect();
    let error = register(&line, &reference).unwrap_err();
    assert!(
        matches!(error, RegistrationError::Degenerate { set: PointSet::Image, singular_value_ratio, .. } if singular_value_ratio < 1e-9),
        "{error:?}"
    );
}

#[test]
fn registration_rejects_collinear_captures() {
    let image = skull_landmarks();
    let reference: Vec<_> = (0..6)
        .map(|i| Point3::new(f64::from(i), 0.0, 0.0))
        .collect();
    let error = register(&image, &reference).unwrap_err();
    assert!(
        matches!(
            error,
            RegistrationError::Degenerate {
                set: PointSet::Reference,
                ..
            }
        ),
        "{error:?}"
    );
}

#[test]
fn registration_rejects_mismatched_counts() {
    let image = skull_landmarks();
    let reference: Vec<_> = image.iter().take(5).map(|p| transform() * p).collect();
    assert_eq!(
        register(&image, &reference).unwrap_err(),
        RegistrationError::MismatchedCounts {
            image: 6,
            reference: 5
        }
    );
}

#[test]
fn registration_rejects_fewer_than_three_points() {
    let image = &skull_landmarks()[..2];
    let reference: Vec<_> = image.iter().map(|p| transform() * p).collect();
    assert_eq!(
        register(image, &reference).unwrap_err(),
        RegistrationError::TooFewPoints {
            required: 3,
            actual: 2
        }
    );
}

#[test]
fn registration_rejects_nan() {
    let image = skull_landmarks();
    let mut reference: Vec<_> = image.iter().map(|p| transform() * p).collect();
    reference[3].x = f64::NAN;
    assert_eq!(
        register(&image, &reference).unwrap_err(),
        RegistrationError::NonFinite {
            set: PointSet::Reference,
            index: 3
        }
    );
}

#[test]
fn registration_returns_a_rotation_for_mirrored_points() {
    let image = skull_landmarks();
    let mirrored: Vec<_> = image.iter().map(|p| Point3::new(-p.x, p.y, p.z)).collect();
    let result = register(&image, &mirrored).unwrap();
    let det = result
        .reference_from_image
        .rotation
        .to_rotation_matrix()
        .matrix()
        .determinant();
    assert!((det - 1.0).abs() < 1e-9);
    // A rotation cannot fit a mirror image: the FRE is large.
    assert!(result.fre_mm > 10.0);
}

#[test]
fn registration_flags_a_misplaced_landmark() {
    let mut image = skull_landmarks();
    image.push(Point3::new(40.0, -40.0, 60.0));
    image.push(Point3::new(-50.0, -30.0, 40.0));
    let mut rng = TestRng::new(21);
    let mut reference: Vec<_> = image
        .iter()
        .map(|p| transform() * p + rng.gaussian_vector(0.3))
        .collect();
    reference[4] += Vector3::new(8.0, -6.0, 0.0);
    let result = register(&image, &reference).unwrap();
    assert_eq!(result.outliers, vec![4], "{result:?}");
    let loo = result.leave_one_out_errors_mm[4].unwrap();
    assert!(
        loo > result.residuals_mm[4],
        "the held-out error shows the full displacement"
    );
    assert!(loo > 9.0);
}

#[test]
fn registration_of_three_points_has_no_leave_one_out() {
    let image = &skull_landmarks()[..3];
    let reference: Vec<_> = image.iter().map(|p| transform() * p).collect();
    let result = register(image, &reference).unwrap();
    assert!(result.leave_one_out_errors_mm.iter().all(Option::is_none));
}

#[test]
fn fle_from_fre_follows_fitzpatrick() {
    // ⟨FRE²⟩ = (1 − 2/N)⟨FLE²⟩: N = 4 → FLE = FRE·√2.
    assert!((fle_rms_from_fre_mm(1.0, 4).unwrap() - 2f64.sqrt()).abs() < 1e-12);
    assert!(fle_rms_from_fre_mm(1.0, 2).is_none());
}

#[test]
fn predicted_tre_is_smallest_at_the_centroid_and_grows_outwards() {
    let config = FiducialConfiguration::new(&skull_landmarks()).unwrap();
    let at_centre = config.predicted_tre_rms_mm(&config.centroid_mm, 1.0);
    // At the centroid every d_k = 0, so TRE = FLE/√N.
    assert!((at_centre - 1.0 / 6f64.sqrt()).abs() < 1e-12);
    let near =
        config.predicted_tre_rms_mm(&(config.centroid_mm + Vector3::new(0.0, 0.0, 50.0)), 1.0);
    let far =
        config.predicted_tre_rms_mm(&(config.centroid_mm + Vector3::new(0.0, 0.0, 200.0)), 1.0);
    assert!(at_centre < near && near < far);
}

/// Fitzpatrick, West & Maurer (1998) check: 100 seeded trials, 10 fiducials, isotropic FLE.
/// The prediction uses the FLE each trial estimates from its own FRE, as the system does.
#[test]
fn fitzpatrick_prediction_matches_measured_tre() {
    let mut rng = TestRng::new(1998);
    let fiducials: Vec<Point3<f64>> = (0..10).map(|_| rng.point_in_cube(60.0)).collect();
    let target = Point3::new(30.0, -20.0, 110.0);
    let truth = transform();
    let fle_sigma_per_axis_mm = 0.6;
    let trials = 100;
    let (mut predicted_sum, mut measured_sum, mut measured_sq_sum) = (0.0, 0.0, 0.0);
    for _ in 0..trials {
        let reference: Vec<_> = fiducials
            .iter()
            .map(|p| truth * p + rng.gaussian_vector(fle_sigma_per_axis_mm))
            .collect();
        let result = register(&fiducials, &reference).unwrap();
        let measured = (result.reference_from_image * target - truth * target).norm();
        predicted_sum += result.predicted_tre_mm(&target);
        measured_sum += measured;
        measured_sq_sum += measured * measured;
    }
    let n = f64::from(trials);
    let mean_predicted = predicted_sum / n;
    let mean_measured = measured_sum / n;
    let rms_measured = (measured_sq_sum / n).sqrt();
    let ratio_to_mean = mean_predicted / mean_measured;
    let ratio_to_rms = mean_predicted / rms_measured;
    println!(
        "Fitzpatrick: mean predicted {mean_predicted:.3} mm, mean measured {mean_measured:.3} mm \
         (ratio {ratio_to_mean:.3}), RMS measured {rms_measured:.3} mm (ratio {ratio_to_rms:.3})"
    );
    assert!(
        (ratio_to_mean - 1.0).abs() < FITZPATRICK_RELATIVE_TOLERANCE,
        "ratio {ratio_to_mean}"
    );
    assert!(
        (ratio_to_rms - 1.0).abs() < FITZPATRICK_RELATIVE_TOLERANCE,
        "ratio {ratio_to_rms}"
    );
}

fn rigid_transform() -> impl Strategy<Value = Isometry3<f64>> {
    (
        (-500.0..500.0f64, -500.0..500.0f64, -500.0..500.0f64),
        (-3.0..3.0f64, -3.0..3.0f64, -3.0..3.0f64),
    )
        .prop_map(|((x, y, z), (a, b, c))| {
            Isometry3::new(Vector3::new(x, y, z), Vector3::new(a, b, c))
        })
}

fn point_set() -> impl Strategy<Value = Vec<Point3<f64>>> {
    prop::collection::vec(
        (-100.0..100.0f64, -100.0..100.0f64, -100.0..100.0f64),
        4..12,
    )
    .prop_map(|v| {
        v.into_iter()
            .map(|(x, y, z)| Point3::new(x, y, z))
            .collect()
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 128, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn registration_recovers_random_rigid_transforms(truth in rigid_transform(), image in point_set()) {
        let reference: Vec<_> = image.iter().map(|p| truth * p).collect();
        match register(&image, &reference) {
            Ok(result) => {
                for (i, r) in image.iter().zip(&reference) {
                    prop_assert!((result.reference_from_image * i - r).norm() < EXACT_TOLERANCE_MM);
                }
            }
            // Random sets are occasionally near-collinear; that refusal is correct.
            Err(RegistrationError::Degenerate { .. }) => {}
            Err(error) => prop_assert!(false, "{error:?}"),
        }
    }

    #[test]
    fn registration_of_planar_points_recovers_the_off_plane_direction(
        truth in rigid_transform(), image in point_set(),
    ) {
        // Planar sets admit an exact-fitting reflection; only the det fix picks the rotation.
        let image: Vec<_> = image.iter().map(|p| Point3::new(p.x, p.y, 0.0)).collect();
        let reference: Vec<_> = image.iter().map(|p| truth * p).collect();
        if let Ok(result) = register(&image, &reference) {
            let off_plane = Point3::new(0.0, 0.0, 100.0);
            let error = (result.reference_from_image * off_plane - truth * off_plane).norm();
            prop_assert!(error < EXACT_TOLERANCE_MM, "off-plane error {error}");
        }
    }

    #[test]
    fn registration_of_mirrored_points_returns_the_best_proper_rotation(
        truth in rigid_transform(), image in point_set(),
    ) {
        // A mirror image has no exact rigid fit; the result must still be a proper rotation and
        // a least-squares optimum: no small rotation about the centroid lowers the FRE.
        let reference: Vec<_> = image.iter().map(|p| truth * Point3::new(-p.x, p.y, p.z)).collect();
        if let Ok(result) = register(&image, &reference) {
            let det = result.reference_from_image.rotation.to_rotation_matrix().matrix().determinant();
            prop_assert!((det - 1.0).abs() < 1e-9, "det {det}");
            let centre = surgnav_core::geometry::centroid(&reference).unwrap();
            let sum_sq = |pose: &Isometry3<f64>| -> f64 {
                image.iter().zip(&reference).map(|(i, r)| (pose * i - r).norm_squared()).sum()
            };
            let best = sum_sq(&result.reference_from_image);
            for axis in [Vector3::x(), Vector3::y(), Vector3::z(), -Vector3::x(), -Vector3::y(), -Vector3::z()] {
                let nudge = Isometry3::translation(centre.x, centre.y, centre.z)
                    * Isometry3::rotation(axis * 1e-3)
                    * Isometry3::translation(-centre.x, -centre.y, -centre.z);
                let nudged = sum_sq(&(nudge * result.reference_from_image));
                prop_assert!(nudged >= best - 1e-6 * best.max(1.0), "nudge lowers FRE: {nudged} < {best}");
            }
        }
    }
}

fn still_window(rng: &mut TestRng, count: usize, noise_mm: f64) -> Vec<Point3<f64>> {
    let centre = Point3::new(12.0, -40.0, 85.0);
    (0..count)
        .map(|_| centre + rng.gaussian_vector(noise_mm))
        .collect()
}

#[test]
fn capture_averages_a_still_pointer() {
    let mut rng = TestRng::new(31);
    let capture =
        capture_landmark(&still_window(&mut rng, 30, 0.1), &CaptureConfig::default()).unwrap();
    assert!((capture.position_mm - Point3::new(12.0, -40.0, 85.0)).norm() < 0.1);
    assert!(capture.spread_rms_mm > 0.05 && capture.spread_rms_mm < 0.3);
    assert_eq!(capture.sample_count, 30);
}

#[test]
fn capture_rejects_moving_pointer() {
    let mut rng = TestRng::new(32);
    let mut samples = still_window(&mut rng, 30, 0.1);
    for (i, p) in samples.iter_mut().enumerate() {
        p.y += 0.15 * i as f64; // 4.5 mm of travel
    }
    let error = capture_landmark(&samples, &CaptureConfig::default()).unwrap_err();
    assert!(
        matches!(error, CaptureError::PointerMoved { spread_rms_mm, .. } if spread_rms_mm > 0.5),
        "{error:?}"
    );
}

#[test]
fn a_brief_slip_is_left_out_as_an_outlier_frame_and_said() {
    let mut rng = TestRng::new(33);
    let mut samples = still_window(&mut rng, 60, 0.05);
    samples[30].z += 3.0;
    let capture = capture_landmark(&samples, &CaptureConfig::default()).unwrap();
    assert_eq!(
        capture.selection,
        CaptureSelection::OutliersLeftOut { left_out: 1 }
    );
    assert_eq!(capture.sample_count, 59);
    assert!((capture.position_mm - Point3::new(12.0, -40.0, 85.0)).norm() < 0.05);
    assert!(capture.max_deviation_mm < 0.5);
}

#[test]
fn a_hand_that_settles_late_is_captured_from_its_still_part_and_says_so() {
    let mut rng = TestRng::new(35);
    let mut samples = still_window(&mut rng, 30, 0.05);
    // The first 14 samples (too many to be outliers) approach the divot from 4.2 mm away.
    for (i, p) in samples.iter_mut().take(14).enumerate() {
        p.x += 0.3 * (14 - i) as f64;
    }
    let capture = capture_landmark(&samples, &CaptureConfig::default()).unwrap();
    // The approach is left out (as outlier frames, or by taking the stillest run).
    match capture.selection {
        CaptureSelection::OutliersLeftOut { left_out } => assert!(left_out >= 10, "{capture:?}"),
        CaptureSelection::StillestRun { first, .. } => assert!(first >= 11, "{capture:?}"),
        CaptureSelection::WholeWindow => panic!("{capture:?}"),
    }
    assert!(capture.sample_count >= 18);
    assert!((capture.position_mm - Point3::new(12.0, -40.0, 85.0)).norm() < 0.1);
}

#[test]
fn a_still_window_is_taken_whole() {
    let mut rng = TestRng::new(36);
    let capture =
        capture_landmark(&still_window(&mut rng, 30, 0.1), &CaptureConfig::default()).unwrap();
    assert_eq!(capture.selection, CaptureSelection::WholeWindow);
}

#[test]
fn capture_rejects_too_few_samples_and_nan() {
    let mut rng = TestRng::new(34);
    assert_eq!(
        capture_landmark(&still_window(&mut rng, 3, 0.1), &CaptureConfig::default()).unwrap_err(),
        CaptureError::TooFewSamples {
            required: 10,
            actual: 3
        }
    );
    let mut samples = still_window(&mut rng, 20, 0.1);
    samples[7].x = f64::NAN;
    assert_eq!(
        capture_landmark(&samples, &CaptureConfig::default()).unwrap_err(),
        CaptureError::NonFinite { index: 7 }
    );
}
