//! Whole-pipeline measurements against their accuracy targets (`surgnav-eval --suite
//! calibration-protocols`):
//!
//! - the paper's calibration protocols — pivot 40 s, calibrator 6 s, marker-to-marker 6 s —
//!   with 50 and 80 mm pointer markers, through the server's pipeline (raw, unsmoothed
//!   measurements) on the synthetic HL2-like camera, under the default headset error model
//!   and without headset errors (target: calibrator tip ≤ 0.5 mm, shaft ≤ 0.5°);
//! - registration with the head example's 10 divots using 10, 5 and 6 points (target TRE
//!   ≤ 1 mm), from [`crate::tables::run_registration`];
//! - predicted TRE against the measured TRE at the held-out divots of the 6-point
//!   registration, over many random trials (target: within 30 %): Fitzpatrick, West &
//!   Maurer 1998 (FLE from each trial's FRE) beside the first-order prediction from each
//!   capture's FLE covariance (Danilchenko & Fitzpatrick 2011,
//!   `surgnav_core::registration::{fle_tre, fle_model}`); `--suite registration-prediction`
//!   runs this study alone.
//!
//! The PLUS toolkit's stylus case (tip 210 mm from the marker, ±60° about two axes, 100
//! samples with 5 % gross outliers) is a test of `surgnav-core`
//! (`tests/calibration.rs`, `plus_stylus_case_recovers_tip_and_shaft_and_rejects_outliers`).

use std::time::Instant;

use nalgebra::Vector3;

use crate::calibration::{Cell, Estimators};
use crate::measure::{Tracking, body_index, parallel};
use crate::params::EvalParams;
use crate::registration::{self, PointSet, TipSource};
use crate::report::{Summary, Table, rms};
use crate::scenes::{Family, Headset, Method};
use crate::tables::{self, CalibrationRun};
use crate::{EvalError, derive_seed};

/// Calibrator tip error target, mm.
pub const CALIBRATOR_TIP_TARGET_MM: f64 = 0.5;
/// Calibrator shaft angle target, degrees.
pub const CALIBRATOR_SHAFT_TARGET_DEG: f64 = 0.5;
/// Registration TRE target in simulation, mm.
pub const TRE_TARGET_MM: f64 = 1.0;
/// Target for the TRE prediction: predicted TRE within this fraction of the measured.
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

/// Predicted against measured TRE over `trials` random registration sessions, each
/// prediction model side by side, with the FLE figures that explain them.
#[derive(Debug, Clone)]
pub struct PredictionStudy {
    pub trials: usize,
    pub frames_per_capture: usize,
    /// Trials that did not register (fewer than [`MIN_PREDICTION_POINTS`] captures).
    pub failed: usize,
    /// Held-out target errors pooled.
    pub targets: usize,
    /// Measured TRE at the held-out divots, RMS (mm).
    pub measured_rms_mm: f64,
    /// Per prediction model ([`PredictionModel::ALL`]): the predicted RMS TRE (mm) and the
    /// RMS FLE it assumed (mm).
    pub predicted_rms_mm: [f64; 5],
    pub model_fle_rms_mm: [f64; 5],
    /// The shared error sources' standard uncertainties the first-order models assumed.
    pub focal_sigma: f64,
    pub principal_point_sigma_px: f64,
    /// RMS over captures of the capture's true error (mm), along the camera's optical axis
    /// and across it.
    pub fle_true_rms_mm: f64,
    pub fle_true_axial_rms_mm: f64,
    pub fle_true_lateral_rms_mm: f64,
    /// Observed FRE, RMS over trials (mm), and the model's expectation of it.
    pub fre_rms_mm: f64,
    pub expected_fre_rms_mm: f64,
    pub seconds: f64,
}

/// The TRE predictions the study compares.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PredictionModel {
    /// Fitzpatrick, West & Maurer 1998, FLE from the trial's FRE (what the server reports
    /// without an FLE model).
    FitzpatrickWestMaurer,
    /// First order (Danilchenko & Fitzpatrick 2011), each capture's covariance from the
    /// tracker's per-frame pose covariances divided by the window's frames.
    TrackerNoise,
    /// … plus the intrinsics' uncertainty, shared by all captures: the model the study
    /// registers with (`register_paired_points_with_fle`, its `predicted_tre_mm`).
    WithIntrinsics,
    /// … plus the reference pose's single-frame covariance as an error shared by the whole
    /// session (not divided by the frames): a conservative bound for the reference's
    /// systematic error, which the tracker's covariance does not measure.
    WithReferenceBound,
    /// Diagnostic: Fitzpatrick, West & Maurer fed the trial's true RMS FLE (an oracle).
    OracleFwm,
}

impl PredictionModel {
    pub const ALL: [PredictionModel; 5] = [
        PredictionModel::FitzpatrickWestMaurer,
        PredictionModel::TrackerNoise,
        PredictionModel::WithIntrinsics,
        PredictionModel::WithReferenceBound,
        PredictionModel::OracleFwm,
    ];
}

impl PredictionStudy {
    /// `predicted / measured − 1` for a predicted RMS.
    pub fn relative_error(&self, predicted_rms_mm: f64) -> f64 {
        predicted_rms_mm / self.measured_rms_mm - 1.0
    }
    /// The relative error of the model the study registers with
    /// ([`PredictionModel::WithIntrinsics`]).
    pub fn model_relative_error(&self) -> f64 {
        self.relative_error(self.predicted_rms_mm[2])
    }
}

/// Fewest captured divots of the 6-point set a prediction trial registers with.
pub const MIN_PREDICTION_POINTS: usize = 4;

/// One trial: per held-out target `[measured, predictions in PredictionModel::ALL order]`;
/// per capture `[true error², model traces in the same order, axial², lateral²]`;
/// `[FRE, expected FRE]`.
type TrialFigures = (Vec<[f64; 6]>, Vec<[f64; 8]>, [f64; 2]);

/// Runs `trials` landmark sessions (our tracking, true tip) and compares the predicted TRE at
/// the held-out divots of the 6-point registration (the captured ones of its six, at least
/// [`MIN_PREDICTION_POINTS`]) with the measured, for each [`PredictionModel`]. Each capture's
/// FLE comes from `surgnav_core::registration::fle_model`: the tracker's per-frame pose
/// covariances, the intrinsics sensitivities found by re-solving each pose with the
/// intrinsics moved ([`registration::poses_with_intrinsics_moved`]) with standard
/// uncertainties `focal_sigma` (relative) and `principal_point_sigma_px`, and the reference
/// pose's covariance kept at its single-frame size.
///
/// Each capture lasts `landmark_s` at `landmark_fps` (the study's own rate: it renders the most
/// frames), checked by [`registration::capture_config`].
pub fn prediction_study(
    params: &EvalParams,
    trials: usize,
    landmark_fps: f64,
    focal_sigma: f64,
    principal_point_sigma_px: f64,
) -> Result<PredictionStudy, EvalError> {
    use surgnav_core::registration::fle_model::{
        IntrinsicsSensitivity, SharedErrorSources, TrackedPose, capture_fle,
        reference_pose_covariance, session_fle_model, tip_frame_uncertainty, tip_sensitivity_mm,
    };
    use surgnav_core::registration::fle_tre::predict_tre_first_order;
    use surgnav_core::registration::paired_point::{
        RegistrationConfig, register_paired_points_with_fle,
    };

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
        |k| -> Result<TrialFigures, String> {
            let seed = derive_seed(params.seed, &[0xF1E, k as u64]);
            let s =
                registration::uncertain_session(&input, params, seed).map_err(|e| e.to_string())?;
            let truth = s.true_reference_from_image;
            // The 6-point set's divots that were captured (a divot whose capture was refused,
            // e.g. where the pointer hides the reference, is held out with the rest: the
            // measured error needs only the truth).
            let n = PointSet::Six.count();
            let mut model = Vec::new();
            let mut patient = Vec::new();
            let mut fles = Vec::new();
            let mut axes = Vec::new();
            let mut session_frames = Vec::new();
            let mut held_out = Vec::new();
            for (i, (l, (_, window))) in input.app.landmarks.iter().zip(&s.windows).enumerate() {
                let mut axis = Vector3::zeros();
                let uncertain: Vec<_> = window
                    .iter()
                    .filter_map(|&f| {
                        let poses = s.frames.get(f)?;
                        let tool = poses.get(pointer).copied().flatten()?;
                        let refr = poses.get(reference).copied().flatten()?;
                        let (tm, rm) = (tool.with_intrinsics_moved?, refr.with_intrinsics_moved?);
                        let g = |k: usize, step: f64| {
                            tip_sensitivity_mm(
                                (&tm[2 * k], &rm[2 * k]),
                                (&tm[2 * k + 1], &rm[2 * k + 1]),
                                &s.true_tip,
                                step,
                            )
                        };
                        let sensitivity = IntrinsicsSensitivity {
                            focal_mm: g(0, registration::FOCAL_STEP),
                            cx_mm_per_px: g(1, registration::PRINCIPAL_POINT_STEP_PX),
                            cy_mm_per_px: g(2, registration::PRINCIPAL_POINT_STEP_PX),
                        };
                        axis += refr.camera_from_body.rotation.inverse() * Vector3::z();
                        Some(tip_frame_uncertainty(
                            &TrackedPose {
                                camera_from_body: &tool.camera_from_body,
                                covariance: &tool.covariance,
                            },
                            &TrackedPose {
                                camera_from_body: &refr.camera_from_body,
                                covariance: &refr.covariance,
                            },
                            &s.true_tip,
                            sensitivity,
                        ))
                    })
                    .collect();
                let tips: Vec<_> = uncertain.iter().map(|u| u.tip_in_reference_mm).collect();
                let captured =
                    surgnav_core::registration::capture::capture_landmark(&tips, &capture)
                        .ok()
                        .zip(capture_fle(&uncertain));
                match captured {
                    Some((c, fle)) if i < n => {
                        model.push(l.position_mm);
                        patient.push(c.position_mm);
                        fles.push(fle);
                        axes.push(axis.normalize());
                        session_frames.extend(uncertain);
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
            let sources = |intrinsics: bool, reference: bool| SharedErrorSources {
                focal_length_relative_sigma: if intrinsics { focal_sigma } else { 0.0 },
                principal_point_sigma_px: if intrinsics {
                    principal_point_sigma_px
                } else {
                    0.0
                },
                // The true tip: no tip-offset error.
                tip_offset_covariance_mm2: None,
                reference_pose_covariance: if reference {
                    reference_pose_covariance(&session_frames)
                } else {
                    None
                },
            };
            let noise = session_fle_model(&fles, &sources(false, false));
            let intrinsics = session_fle_model(&fles, &sources(true, false));
            let full = session_fle_model(&fles, &sources(true, true));
            let r = register_paired_points_with_fle(
                &model,
                &patient,
                &RegistrationConfig::default(),
                intrinsics.clone(),
            )
            .map_err(|e| e.to_string())?;
            let mut per_capture = Vec::new();
            let mut true_sq = 0.0;
            for (i, (m, p)) in model.iter().zip(&patient).enumerate() {
                let error = p - truth * m;
                let axial = error.dot(&axes[i]);
                let trace = |f: &surgnav_core::registration::fle_tre::FleModel| {
                    f.total_covariance_mm2(i).map_or(f64::NAN, |c| c.trace())
                };
                true_sq += error.norm_squared();
                per_capture.push([
                    error.norm_squared(),
                    r.estimated_fle_mm.powi(2),
                    trace(&noise),
                    trace(&intrinsics),
                    trace(&full),
                    f64::NAN,
                    axial * axial,
                    error.norm_squared() - axial * axial,
                ]);
            }
            let true_fle_rms = (true_sq / model.len() as f64).sqrt();
            for c in &mut per_capture {
                c[5] = true_fle_rms * true_fle_rms;
            }
            let mut per_target = Vec::new();
            for p in held_out {
                let target = r.reference_from_image * p;
                let first = |f: &surgnav_core::registration::fle_tre::FleModel| {
                    predict_tre_first_order(&r.registered_fiducials_mm, f, &target)
                        .map(|t| t.rms_mm)
                        .map_err(|e| e.to_string())
                };
                per_target.push([
                    (r.reference_from_image * p - truth * p).norm(),
                    r.predicted_tre_fwm_mm(&p),
                    first(&noise)?,
                    r.predicted_tre_mm(&p),
                    first(&full)?,
                    r.fiducials.predicted_tre_rms_mm(&p, true_fle_rms),
                ]);
            }
            Ok((
                per_target,
                per_capture,
                [r.fre_mm, r.expected_fre_mm.unwrap_or(f64::NAN)],
            ))
        },
    );
    let mut targets: Vec<[f64; 6]> = Vec::new();
    let mut captures: Vec<[f64; 8]> = Vec::new();
    let mut trial_figures: Vec<[f64; 2]> = Vec::new();
    let mut failed = 0;
    for r in results {
        match r {
            Ok((t, c, f)) => {
                targets.extend(t);
                captures.extend(c);
                trial_figures.push(f);
            }
            Err(_) => failed += 1,
        }
    }
    let target_rms = |k: usize| rms(&targets.iter().map(|r| r[k]).collect::<Vec<_>>());
    // The capture columns hold squares: mean, then root.
    let capture_rms = |k: usize| {
        if captures.is_empty() {
            f64::NAN
        } else {
            (captures.iter().map(|r| r[k]).sum::<f64>() / captures.len() as f64).sqrt()
        }
    };
    let trial_rms = |k: usize| rms(&trial_figures.iter().map(|f| f[k]).collect::<Vec<_>>());
    Ok(PredictionStudy {
        trials,
        frames_per_capture: crate::params::frame_count(params.landmark_s, landmark_fps),
        failed,
        targets: targets.len(),
        // Predicted values are RMS expectations per target: pool their squares.
        measured_rms_mm: target_rms(0),
        predicted_rms_mm: [1, 2, 3, 4, 5].map(target_rms),
        model_fle_rms_mm: [1, 2, 3, 4, 5].map(capture_rms),
        focal_sigma,
        principal_point_sigma_px,
        fle_true_rms_mm: capture_rms(0),
        fle_true_axial_rms_mm: capture_rms(6),
        fle_true_lateral_rms_mm: capture_rms(7),
        fre_rms_mm: trial_rms(0),
        expected_fre_rms_mm: trial_rms(1),
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// The registration summary of the calibration-protocols suite: ours, pivot and true tip,
/// 10/5/6 points.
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

/// The prediction study as a table: each model's predicted RMS TRE against the measured.
pub fn prediction_table(study: &PredictionStudy) -> Table {
    let mut t = Table::new(
        "protocol_tre_prediction",
        "Predicted against measured TRE, 6-point registration (its captured divots, at least 4), every other divot held out",
        &[
            "prediction model",
            "FLE RMS mm (model)",
            "measured TRE RMS mm",
            "predicted TRE RMS mm",
            "predicted / measured − 1",
            "target (within 30 %)",
        ],
    );
    let names = [
        "Fitzpatrick–West–Maurer 1998, FLE from FRE".to_owned(),
        "first order (Danilchenko–Fitzpatrick 2011): tracker covariance, ÷ frames".to_owned(),
        format!(
            "first order, the model: + intrinsics shared (focal σ {:.2} %, principal point σ {} px)",
            100.0 * study.focal_sigma,
            study.principal_point_sigma_px
        ),
        "bound: + reference pose shared at its single-frame covariance (not ÷ frames)".to_owned(),
        "diagnostic: Fitzpatrick–West–Maurer fed the true FLE RMS (oracle)".to_owned(),
    ];
    let rows: Vec<(String, f64, f64)> = names
        .into_iter()
        .zip(study.model_fle_rms_mm)
        .zip(study.predicted_rms_mm)
        .map(|((n, f), p)| (n, f, p))
        .collect();
    for (name, fle, predicted) in rows {
        let rel = study.relative_error(predicted);
        t.push(vec![
            name,
            format!("{fle:.3}"),
            format!("{:.3}", study.measured_rms_mm),
            format!("{predicted:.3}"),
            format!("{:+.1} %", 100.0 * rel),
            if rel.abs() <= PREDICTION_TOLERANCE {
                "met".into()
            } else {
                "MISSED".into()
            },
        ]);
    }
    t.note(format!(
        "{} trials ({} failed), {} held-out target errors pooled. Each trial: a rendered landmark session (our tracking, true tip, {} frames per capture).",
        study.trials, study.failed, study.targets, study.frames_per_capture
    ));
    t.note(format!(
        "True capture error (FLE) RMS {:.3} mm: {:.3} mm along the camera's optical axis, {:.3} mm across it. FRE RMS {:.3} mm; the model expects {:.3} mm. The model is what `register_paired_points_with_fle` reports as `predicted_tre_mm`. Run time {:.0} s.",
        study.fle_true_rms_mm,
        study.fle_true_axial_rms_mm,
        study.fle_true_lateral_rms_mm,
        study.fre_rms_mm,
        study.expected_fre_rms_mm,
        study.seconds
    ));
    t
}
