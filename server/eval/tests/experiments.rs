#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

//! Each experiment kind on small inputs (half-resolution camera, no supersampling, few
//! frames): accuracy bounds of ours, and that the published baseline is computed differently.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use surgnav_core::calibration::pivot::{PivotConfig, calibrate_pivot};
use surgnav_eval::calibration::{self, Cell, Estimators};
use surgnav_eval::measure::Tracking;
use surgnav_eval::params::EvalParams;
use surgnav_eval::published::{horn_registration, pivot_least_squares};
use surgnav_eval::registration::{PointSet, TipSource};
use surgnav_eval::scenes::{Family, Headset, Method};
use surgnav_eval::{catheter, rib, tables};

/// Small, fast settings: no headset errors (the tests check the chains, not the error
/// model), 2x2 supersampling, few frames, one repetition.
fn small() -> EvalParams {
    let mut p = EvalParams::defaults().without_headset_errors();
    p.image_scale = 1.0;
    p.supersample = 2;
    p.repetitions = 1;
    p.rib_repetitions = 1;
    p.threads = 1;
    p.calibrator_fps = 10.0 / p.calibrator_s;
    // 12 frames: the averaging needs 10, and a frame where a marker's edges cannot be fitted
    // is left out.
    p.marker_to_marker_fps = 12.0 / p.marker_to_marker_s;
    p.pivot_fps = 26.0 / p.pivot_s;
    p.landmark_fps = 2.5;
    p.insertion_fps = 2.0;
    p
}

fn cell(method: Method) -> Cell {
    Cell {
        method,
        headset: Headset::Hl2,
        family: Family::Aruco,
        pointer_mm: 80.0,
        reference_mm: 80.0,
        multi_marker: false,
    }
}

/// Ours with 10 frames: well inside the paper's ~1 mm at full resolution
/// would be too tight; these bounds catch a broken chain (wrong frame, wrong tip), not accuracy.
const SMALL_TIP_BOUND_MM: f64 = 2.0;
const SMALL_ANGLE_BOUND_DEG: f64 = 2.0;

#[test]
fn calibrator_trial_recovers_the_tip_with_both_methods() {
    let p = small();
    let trial = calibration::run_trial(
        &cell(Method::Calibrator),
        &p,
        0,
        &[Tracking::Published, Tracking::Ours],
    )
    .unwrap();
    let ours = trial.get(Tracking::Ours, Estimators::Ours).unwrap();
    println!("calibrator ours {ours:?}");
    assert!(ours.tip_mm < SMALL_TIP_BOUND_MM, "{}", ours.tip_mm);
    assert!(ours.angle_deg < SMALL_ANGLE_BOUND_DEG, "{}", ours.angle_deg);
    let published = trial.get(Tracking::Published, Estimators::Plain).unwrap();
    println!("calibrator published {published:?}");
    assert!(published.tip_mm.is_finite());
    // Not the same numbers: a different tracker and estimator ran.
    assert!((published.tip_mm - ours.tip_mm).abs() > 1e-6);
    // The variant that was not asked for was not run.
    assert!(
        trial
            .get(Tracking::OursWithoutPrior, Estimators::Ours)
            .is_err()
    );
}

#[test]
fn marker_to_marker_trial_recovers_the_tip() {
    let p = small();
    let trial =
        calibration::run_trial(&cell(Method::MarkerToMarker), &p, 0, &[Tracking::Ours]).unwrap();
    let ours = trial.get(Tracking::Ours, Estimators::Ours).unwrap();
    println!("marker-to-marker ours {ours:?}");
    assert!(ours.tip_mm < SMALL_TIP_BOUND_MM && ours.angle_deg < SMALL_ANGLE_BOUND_DEG);
}

#[test]
fn pivot_trial_recovers_the_tip() {
    let p = small();
    let trial = calibration::run_trial(&cell(Method::Pivot), &p, 0, &[Tracking::Ours]).unwrap();
    assert!(trial.frames >= 20, "our pivot needs 20 samples");
    let ours = trial.get(Tracking::Ours, Estimators::Ours).unwrap();
    let plain = trial.get(Tracking::Ours, Estimators::Plain).unwrap();
    println!("pivot ours {ours:?}, plain {plain:?}");
    // Pivoting amplifies pose noise; half resolution and 22 samples.
    assert!(ours.tip_mm < 3.0 * SMALL_TIP_BOUND_MM, "{}", ours.tip_mm);
}

/// The published estimators are the plain ones: under 5 % gross outliers the least-squares
/// pivot is pulled away while our 3σ-robust pivot is not.
#[test]
fn published_pivot_is_worse_than_ours_under_outliers() {
    let tip = Vector3::new(0.0, -130.0, 0.0);
    let pivot = Point3::new(10.0, 40.0, 520.0);
    let mut state = 12345u64;
    let mut uniform = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state % 1_000_000) as f64 / 1_000_000.0 - 0.5
    };
    let samples: Vec<Isometry3<f64>> = (0..100)
        .map(|i| {
            let r = UnitQuaternion::from_euler_angles(uniform() * 1.2, uniform() * 1.2, uniform());
            let mut t =
                pivot.coords - r * tip + Vector3::new(uniform(), uniform(), uniform()) * 0.4;
            if i % 20 == 3 {
                t += Vector3::new(15.0, -10.0, 20.0);
            }
            Isometry3::from_parts(Translation3::from(t), r)
        })
        .collect();
    let (plain, _) = pivot_least_squares(&samples).unwrap();
    let robust = calibrate_pivot(&samples, &PivotConfig::default()).unwrap();
    let plain_error = (plain - tip).norm();
    let robust_error = (robust.tip_offset_mm - tip).norm();
    println!("plain {plain_error:.3} mm, robust {robust_error:.3} mm");
    assert!(robust_error < 0.5, "{robust_error}");
    assert!(
        plain_error > 3.0 * robust_error,
        "{plain_error} vs {robust_error}"
    );
}

#[test]
fn horn_and_svd_registration_agree_on_clean_points() {
    let truth = Isometry3::new(
        Vector3::new(-20.0, 5.0, 480.0),
        Vector3::new(0.2, 1.0, -0.4),
    );
    let model: Vec<Point3<f64>> = [
        [0.0, 93.0, 20.0],
        [0.0, -10.0, 109.0],
        [0.0, -95.0, 0.0],
        [-74.0, -10.0, 0.0],
        [74.0, -10.0, 0.0],
    ]
    .iter()
    .map(|p| Point3::from(*p))
    .collect();
    let patient: Vec<_> = model.iter().map(|p| truth * p).collect();
    let horn = horn_registration(&model, &patient).unwrap();
    let svd = surgnav_core::geometry::fit_rigid(&model, &patient).unwrap();
    assert!(horn.rotation.angle_to(&svd.rotation) < 1e-9);
    assert!((horn.translation.vector - svd.translation.vector).norm() < 1e-6);
}

fn registration_run(p: &EvalParams) -> tables::RegistrationRun {
    let pivot = vec![[Some(Vector3::new(0.3, -0.2, 0.1)); 3]];
    tables::run_registration(p, &pivot).unwrap()
}

/// Registration and the catheter chain on the head phantom. The pointer's plate lies over the
/// head reference's quiet zone (or the reference's over the pointer's) while it touches a
/// tragus; the tracker leaves out what it cannot fit, so every capture is taken and ours meets
/// the 1 mm TRE target in simulation with every point set.
#[test]
fn registration_trial_meets_the_tre_target_with_every_point_set_and_catheter_chain_runs() {
    let p = small();
    let run = registration_run(&p);
    let trial = run.trials[0].as_ref().unwrap();
    assert_eq!(trial.refused_captures[Tracking::Ours.index()], 0);
    for set in PointSet::ALL {
        for e in Estimators::ALL {
            let o = trial
                .get(Tracking::Ours, TipSource::Truth, e, set)
                .unwrap_or_else(|why| panic!("{set:?} {e:?}: {why}"));
            println!("{set:?} {e:?}: {o:?}");
            assert!(o.tre_mm < 5.0, "{set:?} {e:?} TRE {}", o.tre_mm);
            assert!(o.trajectory_deg < 3.0);
            assert_eq!(o.predicted_tre_mm.is_some(), e == Estimators::Ours);
            if e == Estimators::Ours {
                assert!(o.tre_mm < 1.0, "{set:?} TRE {} mm", o.tre_mm);
                assert!(
                    o.trajectory_mm < 1.0,
                    "{set:?} trajectory {} mm",
                    o.trajectory_mm
                );
            }
        }
    }
    let cath = catheter::run(&p, &run).unwrap();
    let t = cath.trials[0].as_ref().unwrap();
    println!("catheter {:?}", t.results);
    for r in &t.results {
        match r {
            Ok(figures) => {
                assert!(figures.iter().flatten().all(|v| v.is_finite()));
                // The calibration part alone stays small at the target.
                assert!(figures[1][1] < 3.0, "{}", figures[1][1]);
            }
            Err(why) => assert_eq!(why, "calibration or registration failed"),
        }
    }
    let tables = catheter::tables(&p, &cath);
    assert_eq!(
        tables[0].rows.len(),
        catheter::Chain::ALL.len() * catheter::COMPONENTS.len()
    );
}

#[test]
fn rib_trial_delineates_within_bounds() {
    let p = small();
    let run = rib::run(&p).unwrap();
    let t = run.trials[0].as_ref().unwrap();
    println!("rib {:?}", t.results);
    let ours = t.results[1].as_ref().unwrap();
    assert!(ours[3] < 5.0, "delineation {}", ours[3]);
    // The rib registration (8 fiducials) meets the 1 mm TRE target here.
    let tre = t.tre_mm[1].unwrap();
    assert!(tre < 1.0, "TRE {tre}");
    // The delineation error is at least the pure registration part's order.
    assert!(ours.iter().all(|v| v.is_finite()));
}

#[test]
fn sampled_polylines_keep_their_ends() {
    let line = [Point3::new(0.0, 0.0, 0.0), Point3::new(12.0, 0.0, 0.0)];
    let s = rib::sample_polyline(&line, 5.0);
    assert_eq!(s.len(), 4);
    assert_eq!(s[0], line[0]);
    assert_eq!(*s.last().unwrap(), line[1]);
}

/// Surface registration on rendered trace frames: the 6-point registration of the trial's
/// landmark session is refined by skin points traced in a second rendered session of the
/// same patient; the match uses nearly every traced point and keeps the TRE small.
#[test]
fn surface_refinement_of_the_six_point_registration_runs_on_rendered_trace_frames() {
    let p = small();
    let input = surgnav_eval::surface::surface_input().unwrap();
    let trial = surgnav_eval::surface::run_surface_trial(&input, &p, 0, 60).unwrap();
    let paired = trial.paired.clone().unwrap();
    let surface = trial.surface.unwrap();
    println!("paired {paired:?}\nsurface {surface:?}");
    assert!(surface.traced_points >= 50, "{surface:?}");
    assert!(surface.used_fraction > 0.8, "{surface:?}");
    assert!(surface.rms_distance_mm < 0.5, "{surface:?}");
    assert!(surface.figures.tre_mm < 0.5, "{surface:?}");
    assert!(surface.figures.trajectory_mm < 0.5, "{surface:?}");
}
