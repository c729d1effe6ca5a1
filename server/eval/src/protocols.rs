//! Issue #5's whole-pipeline measurements (`surgnav-eval --suite calibration-protocols`):
//!
//! - the paper's calibration protocols — pivot 40 s, calibrator 6 s, marker-to-marker 6 s —
//!   with 50 and 80 mm pointer markers, through the server's pipeline (raw, unsmoothed
//!   measurements) on the synthetic HL2-like camera, under the default headset error model
//!   and without headset errors (target: calibrator tip ≤ 0.5 mm, shaft ≤ 0.5°);
//! - registration with the head example's 10 divots using 10, 5 and 6 points (target TRE
//!   ≤ 1 mm), from [`crate::tables::run_registration`];
//! - predicted TRE (Fitzpatrick, West & Maurer 1998, `surgnav_core::registration::fle_tre`,
//!   FLE estimated from each trial's FRE) against the measured TRE at the 4 held-out divots
//!   of the 6-point registration, over many random trials (target: within 30 %).
//!
//! The PLUS toolkit's stylus case (tip 210 mm from the marker, ±60° about two axes, 100
//! samples with 5 % gross outliers) is a test of `surgnav-core`
//! (`tests/calibration.rs`, `plus_stylus_case_recovers_tip_and_shaft_and_rejects_outliers`).

use std::time::Instant;

use crate::calibration::{Cell, Estimators};
use crate::measure::{Tracking, body_index, parallel};
use crate::params::EvalParams;
use crate::registration::{self, PointSet, TipSource};
use crate::report::{Summary, Table, rms};
use crate::scenes::{Family, Headset, Method};
use crate::tables::{self, CalibrationRun};
use crate::{EvalError, derive_seed};

/// Issue #5: calibrator tip error target, mm.
pub const CALIBRATOR_TIP_TARGET_MM: f64 = 0.5;
/// Issue #5: calibrator shaft angle target, degrees.
pub const CALIBRATOR_SHAFT_TARGET_DEG: f64 = 0.5;
/// Issue #5: registration TRE target, mm.
pub const TRE_TARGET_MM: f64 = 1.0;
/// Issue #5: predicted TRE within this fraction of the measured.
pub const PREDICTION_TOLERANCE: f64 = 0.30;

/// The protocol cells: each method with 50 and 80 mm pointers, HL2-like camera, ArUco, the
/// example's 120 mm table reference for marker-to-marker.
pub fn protocol_cells() -> Vec<Cell> {
    let mut cells = Vec::new();
    for method in [Method::Pivot, Method::Calibrator, Method::MarkerToMarker] {
        for pointer_mm in [50.0, 80.0] {
            cells.push(Cell {
                method,
                headset: Headset::Hl2,
                family: Family::Aruco,
                pointer_mm,
                reference_mm: if method == Method::MarkerToMarker {
                    120.0
                } else {
                    80.0
                },
                multi_marker: false,
            });
        }
    }
    cells
}

fn target_check(cell: &Cell, tip: &Summary, angle: &Summary) -> String {
    if cell.method != Method::Calibrator {
        return "–".into();
    }
    let ok = tip.mean <= CALIBRATOR_TIP_TARGET_MM && angle.mean <= CALIBRATOR_SHAFT_TARGET_DEG;
    format!(
        "{} (≤ {CALIBRATOR_TIP_TARGET_MM} mm, ≤ {CALIBRATOR_SHAFT_TARGET_DEG}°)",
        if ok { "met" } else { "MISSED" }
    )
}

/// The calibration-protocol table for one run.
pub fn protocol_table(id: &str, title: &str, params: &EvalParams, run: &CalibrationRun) -> Table {
    let mut t = Table::new(
        id,
        title,
        &[
            "method",
            "pointer mm",
            "capture",
            "ours tip mm",
            "ours angle °",
            "ours tip max mm",
            "published tip mm",
            "published angle °",
            "target",
        ],
    );
    for (cell, trials) in &run.cells {
        let (duration, frames) = cell.capture(params);
        let mut tips = Vec::new();
        let mut angles = Vec::new();
        let mut ptips = Vec::new();
        let mut pangles = Vec::new();
        let mut refused = 0;
        for trial in trials.iter().filter_map(|t| t.as_ref().ok()) {
            match trial.get(Tracking::Ours, Estimators::Ours) {
                Ok(c) => {
                    tips.push(c.tip_mm);
                    angles.push(c.angle_deg);
                }
                Err(_) => refused += 1,
            }
            if let Ok(c) = trial.get(Tracking::Published, Estimators::Plain) {
                ptips.push(c.tip_mm);
                pangles.push(c.angle_deg);
            }
        }
        let (tip, angle) = (Summary::of(&tips), Summary::of(&angles));
        let max = tips.iter().copied().fold(f64::NAN, f64::max);
        t.push(vec![
            cell.method.name().into(),
            format!("{}", cell.pointer_mm),
            format!("{duration} s, {frames} frames"),
            if refused > 0 {
                format!("{} [{refused} refused]", tip.cell(3))
            } else {
                tip.cell(3)
            },
            angle.cell(3),
            format!("{max:.3}"),
            Summary::of(&ptips).cell(3),
            Summary::of(&pangles).cell(3),
            target_check(cell, &tip, &angle),
        ]);
    }
    t.note(format!(
        "{} repetitions; HL2-like camera ({:?}); ArUco 4x4; measurements straight from the server pipeline (no smoothing). Run time {:.0} s.",
        params.repetitions, params.hl2_camera, run.seconds
    ));
    t
}

/// Predicted against measured TRE over `trials` random registration sessions.
#[derive(Debug, Clone)]
pub struct PredictionStudy {
    pub trials: usize,
    pub frames_per_capture: usize,
    pub measured_rms_mm: f64,
    pub predicted_rms_mm: f64,
    pub failed: usize,
    pub seconds: f64,
}

impl PredictionStudy {
    /// `predicted / measured − 1`.
    pub fn relative_error(&self) -> f64 {
        self.predicted_rms_mm / self.measured_rms_mm - 1.0
    }
}

/// Fewest captured divots of the 6-point set a prediction trial registers with.
pub const MIN_PREDICTION_POINTS: usize = 4;

/// Runs `trials` landmark sessions (our tracking, true tip) and compares FWM's predicted TRE
/// at the held-out divots of the 6-point registration (the captured ones of its six, at least
/// [`MIN_PREDICTION_POINTS`]) with the measured.
///
/// Each capture lasts `landmark_s` at `landmark_fps` (the study's own rate: it renders the most
/// frames), checked by [`registration::capture_config`].
pub fn prediction_study(
    params: &EvalParams,
    trials: usize,
    landmark_fps: f64,
) -> Result<PredictionStudy, EvalError> {
    let start = Instant::now();
    let mut params = params.clone();
    params.landmark_fps = landmark_fps;
    let params = &params;
    let capture = registration::capture_config(params);
    let app = registration::head_app()?;
    let input = registration::TrialInput {
        app,
        pointer: registration::POINTER.into(),
        reference: registration::REFERENCE.into(),
        headset: Headset::Hl2,
        pivot_tip_error: [None; 3],
        trackings: vec![Tracking::Ours],
        surface_points: Vec::new(),
    };
    let pointer = body_index(&input.app, registration::POINTER)?;
    let reference = body_index(&input.app, registration::REFERENCE)?;
    let results = parallel(
        trials,
        params.threads,
        |k| -> Result<(Vec<f64>, Vec<f64>), String> {
            let seed = derive_seed(params.seed, &[0xF1E, k as u64]);
            let s = registration::session(&input, params, seed).map_err(|e| e.to_string())?;
            let captures: Vec<_> = s
                .windows
                .iter()
                .map(|(_, w)| {
                    let tips = registration::window_tips(
                        &s,
                        w,
                        Tracking::Ours,
                        pointer,
                        reference,
                        &s.true_tip,
                    );
                    surgnav_core::registration::capture::capture_landmark(&tips, &capture)
                        .ok()
                        .map(|c| c.position_mm)
                })
                .collect();
            // The 6-point set's divots that were captured (a divot whose capture was refused,
            // e.g. where the pointer hides the reference, is held out with the rest: the
            // measured error needs only the truth).
            let n = PointSet::Six.count();
            let mut model = Vec::new();
            let mut patient = Vec::new();
            let mut held_out = Vec::new();
            for (i, (l, c)) in input.app.landmarks.iter().zip(&captures).enumerate() {
                match c {
                    Some(c) if i < n => {
                        model.push(l.position_mm);
                        patient.push(*c);
                    }
                    _ => held_out.push(l.position_mm),
                }
            }
            if model.len() < MIN_PREDICTION_POINTS {
                return Err(format!(
                    "only {} of the {n} registration divots captured",
                    model.len()
                ));
            }
            let r = surgnav_core::registration::paired_point::register_paired_points(
                &model,
                &patient,
                &surgnav_core::registration::paired_point::RegistrationConfig::default(),
            )
            .map_err(|e| e.to_string())?;
            let mut measured = Vec::new();
            let mut predicted = Vec::new();
            for p in held_out {
                measured
                    .push((r.reference_from_image * p - s.true_reference_from_image * p).norm());
                predicted.push(r.predicted_tre_mm(&p));
            }
            Ok((measured, predicted))
        },
    );
    let mut measured = Vec::new();
    let mut predicted = Vec::new();
    let mut failed = 0;
    for r in results {
        match r {
            Ok((m, p)) => {
                measured.extend(m);
                predicted.extend(p);
            }
            Err(_) => failed += 1,
        }
    }
    Ok(PredictionStudy {
        trials,
        frames_per_capture: crate::params::frame_count(params.landmark_s, landmark_fps),
        measured_rms_mm: rms(&measured),
        // Predicted values are RMS expectations per target: pool their squares.
        predicted_rms_mm: rms(&predicted),
        failed,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// The registration summary for issue #5: ours, pivot and true tip, 10/5/6 points.
pub fn registration_protocol_table(run: &tables::RegistrationRun) -> Table {
    let mut t = Table::new(
        "protocol_registration",
        "Registration through the pipeline (ours), head example's 10 divots",
        &[
            "tip",
            "points",
            "FRE mm",
            "TRE mm",
            "trajectory mm",
            "trajectory °",
            "target TRE ≤ 1 mm",
        ],
    );
    for tip in TipSource::ALL {
        for set in PointSet::ALL {
            let mut v: [Vec<f64>; 4] = Default::default();
            for trial in run.trials.iter().filter_map(|t| t.as_ref().ok()) {
                if let Ok(o) = trial.get(Tracking::Ours, tip, Estimators::Ours, set) {
                    v[0].push(o.fre_mm);
                    v[1].push(o.tre_mm);
                    v[2].push(o.trajectory_mm);
                    v[3].push(o.trajectory_deg);
                }
            }
            let s = v.map(|x| Summary::of(&x));
            t.push(vec![
                tip.name().into(),
                format!("{}", set.count()),
                s[0].cell(3),
                s[1].cell(3),
                s[2].cell(3),
                s[3].cell(3),
                if s[1].count == 0 {
                    "–".into()
                } else if s[1].mean <= TRE_TARGET_MM {
                    "met".into()
                } else {
                    "MISSED".into()
                },
            ]);
        }
    }
    t
}

/// The prediction study as a table.
pub fn prediction_table(study: &PredictionStudy) -> Table {
    let mut t = Table::new(
        "protocol_tre_prediction",
        "Predicted (Fitzpatrick–West–Maurer) against measured TRE, 6-point registration (its captured divots, at least 4), every other divot held out",
        &[
            "trials",
            "measured TRE RMS mm",
            "predicted TRE RMS mm",
            "predicted / measured − 1",
            "target (within 30 %)",
        ],
    );
    let rel = study.relative_error();
    t.push(vec![
        format!("{} ({} failed)", study.trials, study.failed),
        format!("{:.3}", study.measured_rms_mm),
        format!("{:.3}", study.predicted_rms_mm),
        format!("{:+.1} %", 100.0 * rel),
        if rel.abs() <= PREDICTION_TOLERANCE {
            "met".into()
        } else {
            "MISSED".into()
        },
    ]);
    t.note(format!(
        "Each trial: a rendered landmark session (our tracking, true tip, {} frames per capture); FLE estimated from that trial's FRE. Run time {:.0} s.",
        study.frames_per_capture, study.seconds
    ));
    t
}
