//! Rib-fracture incision lines on the torso phantom of `config/examples/rib_fracture.toml`:
//! how far the line a surgeon draws, following the displayed plan, lies from the planned line.
//!
//! A trial: the pointer is calibrated marker-to-marker against the 80 mm block reference
//! (rendered, the calibration experiment's protocol, `aruco_5x5_100` as in the example); the
//! torso is registered with the example's 8 registration fiducials (rendered landmark
//! session, the 4 others held out); then each of the 8 planned incision lines is traced.
//! Tracing: every 5 mm along the line the hand puts the displayed tip on the plan, so the real
//! tip lies off it by minus the display error (followed with the hand's lag) plus tremor. The
//! display error at a point is the registration error there, the calibration error (the tip
//! error turned by the pointer's orientation while touching the fiducials) and the per-frame
//! tracking error measured in the landmark session (cycled). Delineation error: mean distance
//! of the traced points from the planned polyline (`surgnav_core::guidance`), mean over lines.
//!
//! The wearer stands back for the torso (work area at 1.4 × `distance_mm`): its 12 fiducials
//! span 300 mm, and the pointer's marker must stay in the camera's view above the top row.

use nalgebra::{Point3, Vector3};
use surgnav_core::guidance::distance_to_polyline;
use surgnav_core::registration::capture::capture_landmark;

use crate::calibration::{self, Cell};
use crate::measure::{Tracking, body_index, parallel};
use crate::paper::paper_value;
use crate::params::EvalParams;
use crate::published::mean_point;
use crate::registration::{self, TrialInput};
use crate::report::{Summary, Table};
use crate::scenes::{self, Family, Headset, Method};
use crate::tables::estimators_of;
use crate::{EvalError, derive_seed};

const POINTER: &str = "pointer";
const REFERENCE: &str = "torso_reference";
/// Registration fiducials of the example (the first 8 after reordering).
const REGISTRATION_POINTS: usize = 8;
/// Spacing of traced points along a line, mm.
const TRACE_STEP_MM: f64 = 5.0;
/// Tracing speed, mm/s (sets the time between traced points for the hand's lag).
const TRACE_SPEED_MM_PER_S: f64 = 20.0;
/// How much farther the wearer stands from the torso than from the head.
const DISTANCE_FACTOR: f64 = 1.4;

/// Components, as the catheter's.
pub const COMPONENTS: [&str; 4] = ["perception", "calibration", "registration", "total"];

/// One trial: per chain (published, ours), delineation error per component (mean over lines).
#[derive(Debug, Clone)]
pub struct Trial {
    pub results: [Result<[f64; 4], String>; 2],
    pub calibration_tip_mm: [Option<f64>; 2],
    pub tre_mm: [Option<f64>; 2],
}

/// All trials.
#[derive(Debug, Clone)]
pub struct Run {
    pub trials: Vec<Result<Trial, String>>,
    pub seconds: f64,
}

const CHAINS: [(Tracking, &str); 2] =
    [(Tracking::Published, "published"), (Tracking::Ours, "ours")];

/// Runs every trial.
pub fn run(params: &EvalParams) -> Result<Run, EvalError> {
    let start = std::time::Instant::now();
    let example = scenes::load_example("rib_fracture.toml")?;
    let mut app = scenes::keep_bodies(&example, &[POINTER, REFERENCE]);
    let mut ordered: Vec<_> = app
        .landmarks
        .iter()
        .filter(|l| l.register)
        .cloned()
        .collect();
    ordered.extend(app.landmarks.iter().filter(|l| !l.register).cloned());
    for l in &mut ordered {
        l.register = true;
    }
    app.landmarks = ordered;
    let mut far = params.clone();
    far.distance_mm = params.distance_mm * DISTANCE_FACTOR;
    let trials = parallel(params.rib_repetitions, params.threads, |r| {
        let t0 = std::time::Instant::now();
        let result = trial(&far, &app, r).map_err(|e| e.to_string());
        eprintln!(
            "[surgnav-eval] rib repetition {} in {:.1} s",
            r + 1,
            t0.elapsed().as_secs_f64()
        );
        result
    });
    Ok(Run {
        trials,
        seconds: start.elapsed().as_secs_f64(),
    })
}

fn trial(
    params: &EvalParams,
    app: &surgnav_config::Application,
    r: usize,
) -> Result<Trial, EvalError> {
    // Marker-to-marker calibration of a 50 mm pointer against the 80 mm block.
    let cell = Cell {
        method: Method::MarkerToMarker,
        headset: Headset::Hl2,
        family: Family::Aruco5x5,
        pointer_mm: 50.0,
        reference_mm: 80.0,
        multi_marker: false,
    };
    let cal = calibration::run_trial(&cell, params, r, &[Tracking::Published, Tracking::Ours])?;
    let mut tip_error = [None; 3];
    for (t, _) in CHAINS {
        tip_error[t.index()] = cal
            .get(t, estimators_of(t))
            .ok()
            .map(|c| c.tip_in_body_mm - Vector3::from(scenes::POINTER_TIP_IN_BODY_MM));
    }
    let input = TrialInput {
        app: app.clone(),
        pointer: POINTER.into(),
        reference: REFERENCE.into(),
        headset: Headset::Hl2,
        pivot_tip_error: tip_error,
        trackings: vec![Tracking::Published, Tracking::Ours],
        surface_points: Vec::new(),
    };
    let seed = derive_seed(params.seed, &[0x21B, r as u64]);
    let s = registration::session(&input, params, seed)?;
    let pointer = body_index(app, POINTER)?;
    let reference = body_index(app, REFERENCE)?;
    let mut results: [Result<[f64; 4], String>; 2] = [Err("not run".into()), Err("not run".into())];
    let mut calibration_tip_mm = [None; 2];
    let mut tre_mm = [None; 2];
    for (ci, (t, _)) in CHAINS.iter().enumerate() {
        let Some(delta) = tip_error[t.index()] else {
            results[ci] = Err("calibration failed".into());
            continue;
        };
        calibration_tip_mm[ci] = Some(delta.norm());
        let tip = s.true_tip + delta;
        let e = estimators_of(*t);
        let capture_config = registration::capture_config(params);
        let captures: Vec<Option<Point3<f64>>> = s
            .windows
            .iter()
            .map(|(_, w)| {
                let tips = registration::window_tips(&s, w, *t, pointer, reference, &tip);
                match e {
                    calibration::Estimators::Plain => mean_point(&tips),
                    calibration::Estimators::Ours => capture_landmark(&tips, &capture_config)
                        .ok()
                        .map(|c| c.position_mm),
                }
            })
            .collect();
        let outcome = match registration::register(app, &s, &captures, e, REGISTRATION_POINTS, &[])
        {
            Ok(o) => o,
            Err(why) => {
                results[ci] = Err(why);
                continue;
            }
        };
        tre_mm[ci] = Some(outcome.tre_mm);
        // Per-frame tracking error of the tip in the reference frame (true tip).
        let mut noise: Vec<Vector3<f64>> = Vec::new();
        let mut image_from_pointer_rotation = None;
        for (_, w) in &s.windows {
            for &i in w {
                let Some(o) = s.observations.get(i) else {
                    continue;
                };
                let (Some(ref_true), Some(ptr_true)) =
                    (o.true_pose(REFERENCE), o.true_pose(POINTER))
                else {
                    continue;
                };
                let truth = (ref_true.inverse() * ptr_true) * Point3::from(s.true_tip);
                if let Some(m) = o.relative(*t, reference, pointer) {
                    noise.push(m * Point3::from(s.true_tip) - truth);
                }
                image_from_pointer_rotation = Some(
                    s.true_reference_from_image.rotation.inverse()
                        * (ref_true.inverse() * ptr_true).rotation,
                );
            }
        }
        let Some(rotation) = image_from_pointer_rotation else {
            results[ci] = Err("pointer never seen".into());
            continue;
        };
        let e_cal = rotation * delta;
        let correction = outcome.image_error.inverse();
        let mut per_component = [Vec::new(), Vec::new(), Vec::new(), Vec::new()];
        let mut k = 0usize;
        for line in &app.incisions {
            let samples = sample_polyline(&line.points_mm, TRACE_STEP_MM);
            for (c, errors) in per_component.iter_mut().enumerate() {
                let mut lagged: Option<Vector3<f64>> = None;
                let dt = TRACE_STEP_MM / TRACE_SPEED_MM_PER_S;
                let a = 1.0 - (-dt / params.hand_reaction_s.max(1e-6)).exp();
                let mut distances = Vec::new();
                for (j, p) in samples.iter().enumerate() {
                    let noise_j = if noise.is_empty() {
                        Vector3::zeros()
                    } else {
                        s_rotate(&s.true_reference_from_image, &noise[(k + j) % noise.len()])
                    };
                    let e_reg = correction * p - p;
                    let e = match c {
                        0 => noise_j,
                        1 => e_cal,
                        2 => e_reg,
                        _ => noise_j + e_cal + e_reg,
                    };
                    let y = match lagged {
                        None => e,
                        Some(prev) => prev + (e - prev) * a,
                    };
                    lagged = Some(y);
                    let tremor = if c == 0 || c == 3 {
                        tremor_at(params.hand_tremor_mm, j as f64 * dt, seed ^ k as u64)
                    } else {
                        Vector3::zeros()
                    };
                    let traced = p - y + tremor;
                    if let Ok(d) = distance_to_polyline(&traced, &line.points_mm) {
                        distances.push(d.distance_mm);
                    }
                }
                if !distances.is_empty() {
                    errors.push(distances.iter().sum::<f64>() / distances.len() as f64);
                }
            }
            k += samples.len();
        }
        let mean = |v: &Vec<f64>| {
            if v.is_empty() {
                f64::NAN
            } else {
                v.iter().sum::<f64>() / v.len() as f64
            }
        };
        results[ci] = Ok([
            mean(&per_component[0]),
            mean(&per_component[1]),
            mean(&per_component[2]),
            mean(&per_component[3]),
        ]);
    }
    Ok(Trial {
        results,
        calibration_tip_mm,
        tre_mm,
    })
}

/// A reference-frame vector in image coordinates.
fn s_rotate(reference_from_image: &nalgebra::Isometry3<f64>, v: &Vector3<f64>) -> Vector3<f64> {
    reference_from_image.rotation.inverse() * v
}

/// Points every `step` mm along a polyline (its vertices' first point included).
pub fn sample_polyline(points: &[Point3<f64>], step: f64) -> Vec<Point3<f64>> {
    let mut out = Vec::new();
    for w in points.windows(2) {
        let d = w[1] - w[0];
        let n = (d.norm() / step).ceil().max(1.0) as usize;
        for i in 0..n {
            out.push(w[0] + d * (i as f64 / n as f64));
        }
    }
    if let Some(last) = points.last() {
        out.push(*last);
    }
    out
}

/// The hand's tremor at `t_s`: two sinusoids per axis (2–6 Hz) with seeded phases.
fn tremor_at(amplitude_mm: f64, t_s: f64, seed: u64) -> Vector3<f64> {
    let phase = |k: u64| (derive_seed(seed, &[k]) % 6283) as f64 / 1000.0;
    let tau = std::f64::consts::TAU;
    let axis = |k: u64, f1: f64, f2: f64| {
        amplitude_mm
            * (0.7 * (tau * f1 * t_s + phase(k)).sin()
                + 0.3 * (tau * f2 * t_s + phase(k + 7)).sin())
    };
    Vector3::new(axis(1, 2.3, 5.9), axis(2, 3.1, 4.7), axis(3, 2.7, 5.3)) / 3f64.sqrt()
}

/// The rib table.
pub fn tables(params: &EvalParams, run: &Run) -> Vec<Table> {
    let mut t = Table::new(
        "rib",
        "Rib-fracture incision lines: delineation error by source, mm, mean (std) over repetitions",
        &["method", "source", "delineation mm", "paper"],
    );
    for (ci, (_, name)) in CHAINS.iter().enumerate() {
        for (k, component) in COMPONENTS.iter().enumerate() {
            let mut v = Vec::new();
            let mut failed = 0;
            for trial in &run.trials {
                match trial.as_ref().map(|tr| &tr.results[ci]) {
                    Ok(Ok(f)) => v.push(f[k]),
                    _ => failed += 1,
                }
            }
            let s = Summary::of(&v);
            t.push(vec![
                (*name).into(),
                (*component).into(),
                if failed > 0 {
                    format!("{} [{failed} failed]", s.cell(2))
                } else {
                    s.cell(2)
                },
                if *component == "total" {
                    paper_value("rib.targeting").into()
                } else {
                    "n/a".into()
                },
            ]);
        }
    }
    let col = |f: &dyn Fn(&Trial) -> Option<f64>| {
        let v: Vec<f64> = run
            .trials
            .iter()
            .filter_map(|t| f(t.as_ref().ok()?))
            .collect();
        Summary::of(&v).cell(2)
    };
    t.note(format!(
        "{} repetitions, HL2-like camera at {:.0} mm; each fiducial captured {} s at {} fps; marker-to-marker tip error published {}, ours {} mm; 8-point registration TRE at the 4 held-out fiducials published {}, ours {} mm.",
        params.rib_repetitions,
        params.distance_mm * DISTANCE_FACTOR,
        params.landmark_s,
        params.landmark_fps,
        col(&|t| t.calibration_tip_mm[0]),
        col(&|t| t.calibration_tip_mm[1]),
        col(&|t| t.tre_mm[0]),
        col(&|t| t.tre_mm[1]),
    ));
    t.note(format!(
        "Tracing every {TRACE_STEP_MM} mm at {TRACE_SPEED_MM_PER_S} mm/s; hand lag {} s, tremor {} mm. Run time {:.0} s.",
        params.hand_reaction_s, params.hand_tremor_mm, run.seconds
    ));
    vec![t]
}
