//! Runs the experiments and lays out their tables: ours beside the published method on the
//! same frames, the paper's figure beside both, and an ablation of our choices.

use std::time::Instant;

use nalgebra::Vector3;

use crate::EvalError;
use crate::calibration::{self, Cell, Estimators};
use crate::measure::{Tracking, parallel};
use crate::paper::paper_value;
use crate::params::EvalParams;
use crate::registration::{self, PointSet, TipSource};
use crate::report::{Summary, Table};
use crate::scenes::{Family, Headset, Method};

/// The (tracking, estimators) combinations of the ablation, from the published method to ours.
pub const LADDER: [(Tracking, Estimators, &str); 5] = [
    (
        Tracking::Published,
        Estimators::Plain,
        "published method (1 marker, OpenCV corners, per-frame IPPE, plain estimators)",
    ),
    (
        Tracking::Published,
        Estimators::Ours,
        "published tracking + our robust estimators",
    ),
    (
        Tracking::OursWithoutPrior,
        Estimators::Plain,
        "our tracker (edge-fit corners, all markers, LM), no ambiguity prior, plain estimators",
    ),
    (
        Tracking::Ours,
        Estimators::Plain,
        "+ ambiguity resolved by the prior, plain estimators",
    ),
    (
        Tracking::Ours,
        Estimators::Ours,
        "ours (+ 3σ-robust pivot, Markley rotation average)",
    ),
];

/// Progress lines go to stderr.
fn progress(message: &str) {
    eprintln!("[surgnav-eval] {message}");
}

/// Every trial of every calibration cell.
#[derive(Debug, Clone)]
pub struct CalibrationRun {
    pub cells: Vec<(Cell, Vec<Result<calibration::Trial, String>>)>,
    pub seconds: f64,
}

impl CalibrationRun {
    /// The trials of the first cell matching.
    pub fn trials_of(
        &self,
        f: impl Fn(&Cell) -> bool,
    ) -> Option<&Vec<Result<calibration::Trial, String>>> {
        self.cells.iter().find(|(c, _)| f(c)).map(|(_, t)| t)
    }

    /// Per repetition, the pivot tip errors (body frame) of each tracking with its own
    /// estimators (published: plain; ours: robust), from the HL2 ArUco 50 mm pivot cell.
    pub fn pivot_tip_errors(&self, headset: Headset) -> Vec<[Option<Vector3<f64>>; 3]> {
        let Some(trials) = self.trials_of(|c| {
            c.method == Method::Pivot
                && c.headset == headset
                && c.family == Family::Aruco
                && c.pointer_mm == 50.0
                && !c.multi_marker
        }) else {
            return Vec::new();
        };
        trials
            .iter()
            .map(|t| {
                let mut out = [None; 3];
                if let Ok(t) = t {
                    for tracking in Tracking::ALL {
                        let e = estimators_of(tracking);
                        out[tracking.index()] = t.get(tracking, e).ok().map(|c| {
                            c.tip_in_body_mm - Vector3::from(crate::scenes::POINTER_TIP_IN_BODY_MM)
                        });
                    }
                }
                out
            })
            .collect()
    }
}

/// The estimators each tracking variant is paired with in a chain (published: plain).
pub fn estimators_of(t: Tracking) -> Estimators {
    match t {
        Tracking::Published => Estimators::Plain,
        _ => Estimators::Ours,
    }
}

/// The cells of the multi-marker ablation: HL2, ArUco, 50 mm pointer, each method.
pub fn multi_marker_cells() -> Vec<Cell> {
    [Method::Pivot, Method::Calibrator, Method::MarkerToMarker]
        .into_iter()
        .map(|method| Cell {
            method,
            headset: Headset::Hl2,
            family: Family::Aruco,
            pointer_mm: 50.0,
            reference_mm: 80.0,
            multi_marker: true,
        })
        .collect()
}

/// The pivot cell whose tips the registration uses: HL2, ArUco, 50 mm pointer.
pub fn registration_pivot_cell() -> Cell {
    Cell {
        method: Method::Pivot,
        headset: Headset::Hl2,
        family: Family::Aruco,
        pointer_mm: 50.0,
        reference_mm: 80.0,
        multi_marker: false,
    }
}

/// Runs every trial of `cells` (multi-marker cells with our tracking only).
pub fn run_calibration(params: &EvalParams, cells: &[Cell]) -> CalibrationRun {
    let start = Instant::now();
    let jobs: Vec<(usize, usize)> = (0..cells.len())
        .flat_map(|c| (0..params.repetitions).map(move |r| (c, r)))
        .collect();
    let results = parallel(jobs.len(), params.threads, |j| {
        let (c, r) = jobs[j];
        let cell = &cells[c];
        let trackings: &[Tracking] = if cell.multi_marker {
            &[Tracking::Ours]
        } else {
            &Tracking::ALL
        };
        let t0 = Instant::now();
        let result = calibration::run_trial(cell, params, r, trackings).map_err(|e| e.to_string());
        if r + 1 == params.repetitions {
            progress(&format!(
                "calibration {} {} {} pointer {} mm reference {} mm{}: repetition {} in {:.1} s",
                cell.method.name(),
                cell.headset.name(),
                cell.family.name(),
                cell.pointer_mm,
                cell.reference_mm,
                if cell.multi_marker {
                    " (3 markers)"
                } else {
                    ""
                },
                r + 1,
                t0.elapsed().as_secs_f64()
            ));
        }
        result
    });
    let mut out: Vec<(Cell, Vec<Result<calibration::Trial, String>>)> =
        cells.iter().map(|c| (*c, Vec::new())).collect();
    for ((c, _), r) in jobs.iter().zip(results) {
        out[*c].1.push(r);
    }
    CalibrationRun {
        cells: out,
        seconds: start.elapsed().as_secs_f64(),
    }
}

fn errors_of(
    trials: &[Result<calibration::Trial, String>],
    t: Tracking,
    e: Estimators,
) -> (Summary, Summary, usize) {
    let mut tip = Vec::new();
    let mut angle = Vec::new();
    let mut failed = 0;
    for trial in trials {
        match trial.as_ref().map(|t_| t_.get(t, e)) {
            Ok(Ok(c)) => {
                tip.push(c.tip_mm);
                angle.push(c.angle_deg);
            }
            _ => failed += 1,
        }
    }
    (Summary::of(&tip), Summary::of(&angle), failed)
}

fn with_failures(s: String, failed: usize, total: usize) -> String {
    if failed == 0 {
        s
    } else {
        format!("{s} [{failed}/{total} refused]")
    }
}

fn paper_for(method: Method) -> &'static str {
    match method {
        Method::Calibrator => paper_value("calibration.calibrator.best"),
        Method::Pivot => paper_value("calibration.pivot"),
        Method::MarkerToMarker => paper_value("calibration.marker-to-marker"),
    }
}

/// The calibration table and its ablation.
pub fn calibration_tables(params: &EvalParams, run: &CalibrationRun) -> Vec<Table> {
    let mut main = Table::new(
        "calibration",
        "Tool-tip calibration error, mean (std) over repetitions",
        &[
            "method",
            "camera",
            "dictionary",
            "pointer mm",
            "reference mm",
            "frames",
            "published tip mm",
            "published angle °",
            "ours tip mm",
            "ours angle °",
            "paper",
        ],
    );
    for (cell, trials) in run.cells.iter().filter(|(c, _)| !c.multi_marker) {
        let (ptip, pang, pfail) = errors_of(trials, Tracking::Published, Estimators::Plain);
        let (otip, oang, ofail) = errors_of(trials, Tracking::Ours, Estimators::Ours);
        let n = trials.len();
        main.push(vec![
            cell.method.name().into(),
            cell.headset.name().into(),
            cell.family.name().into(),
            format!("{}", cell.pointer_mm),
            if cell.method == Method::Calibrator {
                "–".into()
            } else {
                format!("{}", cell.reference_mm)
            },
            format!("{}", cell.capture(params).1),
            with_failures(ptip.cell(2), pfail, n),
            pang.cell(2),
            with_failures(otip.cell(2), ofail, n),
            oang.cell(2),
            paper_for(cell.method).into(),
        ]);
    }
    main.note(format!(
        "{} repetitions per cell; published = single marker, OpenCV corners, per-frame IPPE, least-squares pivot, arithmetic means; ours = the server pipeline's tracker (raw measurements), 3σ-robust pivot, Markley average. Same frames for both.",
        params.repetitions
    ));
    main.note("Angle: shaft direction for the calibrator and marker-to-marker; for the pivot (no shaft) the direction of the tip vector.");
    main.note(format!(
        "Paper overall: {}; NDI reference: {}.",
        paper_value("calibration.tip.overall"),
        paper_value("calibration.ndi")
    ));
    main.note(format!("Run time {:.0} s.", run.seconds));

    let mut ablation = Table::new(
        "calibration_ablation",
        "Calibration ablation: each of our choices on the same frames (all single-marker cells of a method pooled), tip mm / angle °",
        &[
            "variant",
            "pivot tip mm",
            "pivot angle °",
            "calibrator tip mm",
            "calibrator angle °",
            "marker-to-marker tip mm",
            "marker-to-marker angle °",
        ],
    );
    let methods = [Method::Pivot, Method::Calibrator, Method::MarkerToMarker];
    for (t, e, name) in LADDER {
        let mut row = vec![name.to_owned()];
        for m in methods {
            let pooled: Vec<Result<calibration::Trial, String>> = run
                .cells
                .iter()
                .filter(|(c, _)| c.method == m && !c.multi_marker)
                .flat_map(|(_, t)| t.iter().cloned())
                .collect();
            let (tip, angle, failed) = errors_of(&pooled, t, e);
            row.push(with_failures(tip.cell(2), failed, pooled.len()));
            row.push(angle.cell(2));
        }
        ablation.push(row);
    }
    // Multi-marker bodies: the HL2 ArUco 50 mm cells, single versus three markers.
    for multi in [false, true] {
        let mut row = vec![if multi {
            "ours with a 3-marker pointer (HL2, ArUco, 50 mm cells)".to_owned()
        } else {
            "ours, 1-marker pointer (the same HL2, ArUco, 50 mm cells)".to_owned()
        }];
        for m in methods {
            let trials = run.trials_of(|c| {
                c.method == m
                    && c.headset == Headset::Hl2
                    && c.family == Family::Aruco
                    && c.pointer_mm == 50.0
                    && c.multi_marker == multi
                    && c.reference_mm == 80.0
            });
            match trials {
                Some(trials) => {
                    let (tip, angle, failed) = errors_of(trials, Tracking::Ours, Estimators::Ours);
                    row.push(with_failures(tip.cell(2), failed, trials.len()));
                    row.push(angle.cell(2));
                }
                None => {
                    row.push("not run".into());
                    row.push("not run".into());
                }
            }
        }
        ablation.push(row);
    }
    ablation.note("Rows 1→5 add one of our choices at a time; the multi-marker rows use their own frames (a different pointer), the rest share frames.");
    ablation.note("Filtering (One Euro display smoothing) does not enter calibration, which uses raw samples; its effect is in the catheter table.");
    vec![main, ablation]
}

/// Every registration trial.
#[derive(Debug, Clone)]
pub struct RegistrationRun {
    pub trials: Vec<Result<registration::Trial, String>>,
    pub input: registration::TrialInput,
    pub seconds: f64,
}

/// Runs the registration trials; `pivot` gives the pivot tip errors per repetition.
pub fn run_registration(
    params: &EvalParams,
    pivot: &[[Option<Vector3<f64>>; 3]],
) -> Result<RegistrationRun, EvalError> {
    let start = Instant::now();
    let app = registration::head_app()?;
    let surface_points = registration::surface_points(&app, 400);
    let base = registration::TrialInput {
        app,
        pointer: registration::POINTER.into(),
        reference: registration::REFERENCE.into(),
        headset: Headset::Hl2,
        pivot_tip_error: [None; 3],
        trackings: Tracking::ALL.to_vec(),
        surface_points,
    };
    let trials = parallel(params.repetitions, params.threads, |r| {
        let mut input = base.clone();
        input.pivot_tip_error = pivot.get(r).copied().unwrap_or([None; 3]);
        let t0 = Instant::now();
        let result = registration::run_trial(&input, params, r).map_err(|e| e.to_string());
        progress(&format!(
            "registration repetition {} in {:.1} s",
            r + 1,
            t0.elapsed().as_secs_f64()
        ));
        result
    });
    Ok(RegistrationRun {
        trials,
        input: base,
        seconds: start.elapsed().as_secs_f64(),
    })
}

fn registration_summaries(
    run: &RegistrationRun,
    t: Tracking,
    tip: TipSource,
    e: Estimators,
    set: PointSet,
) -> ([Summary; 5], usize) {
    let mut v: [Vec<f64>; 5] = Default::default();
    let mut failed = 0;
    for trial in &run.trials {
        match trial.as_ref().map(|tr| tr.get(t, tip, e, set)) {
            Ok(Ok(o)) => {
                for (k, x) in [
                    o.fre_mm,
                    o.tre_mm,
                    o.trajectory_mm,
                    o.trajectory_deg,
                    o.surface_mm,
                ]
                .into_iter()
                .enumerate()
                {
                    v[k].push(x);
                }
            }
            _ => failed += 1,
        }
    }
    (v.map(|x| Summary::of(&x)), failed)
}

/// The registration table and its ablation.
pub fn registration_tables(params: &EvalParams, run: &RegistrationRun) -> Vec<Table> {
    let mut main = Table::new(
        "registration",
        "Point-based registration, head phantom (10 divots), mean (std) over repetitions",
        &[
            "tip",
            "points",
            "method",
            "FRE mm",
            "TRE mm",
            "trajectory mm",
            "trajectory °",
            "surface mm",
            "paper",
        ],
    );
    for tip in TipSource::ALL {
        for set in PointSet::ALL {
            for (t, e, name) in [
                (Tracking::Published, Estimators::Plain, "published"),
                (Tracking::Ours, Estimators::Ours, "ours"),
            ] {
                let (s, failed) = registration_summaries(run, t, tip, e, set);
                let n = run.trials.len();
                main.push(vec![
                    tip.name().into(),
                    format!("{}", set.count()),
                    name.into(),
                    with_failures(s[0].cell(2), failed, n),
                    s[1].cell(2),
                    s[2].cell(2),
                    s[3].cell(2),
                    s[4].cell(2),
                    paper_value("registration.overall").into(),
                ]);
            }
        }
    }
    main.note(format!(
        "{} repetitions; HL2-like camera; each capture {} s at {} fps; TRE at the held-out divots (10 points: leave-one-out); trajectory: mean over the 10 planned trajectories of target distance and direction angle; surface: mean over {} skin vertices.",
        params.repetitions,
        params.landmark_s,
        params.landmark_fps,
        run.input.surface_points.len()
    ));
    main.note("Published: mean of each window, Horn's quaternion method; ours: capture refused when the pointer moved (spread > 0.5 mm RMS) or too few samples (10 at 30 Hz, scaled to the rendered rate), Arun/Umeyama SVD. Pivot tip: the same repetition's pivot calibration from the calibration table (HL2, ArUco, 50 mm), each method its own.");
    main.note(format!("Run time {:.0} s.", run.seconds));

    let mut ablation = Table::new(
        "registration_ablation",
        "Registration ablation, 6 points, pivot-calibrated tip: TRE mm / trajectory mm",
        &[
            "variant",
            "TRE mm",
            "trajectory mm",
            "trajectory °",
            "captures refused",
        ],
    );
    for (t, e, name) in LADDER {
        let (s, failed) = registration_summaries(run, t, TipSource::Pivot, e, PointSet::Six);
        let refused: usize = run
            .trials
            .iter()
            .filter_map(|tr| tr.as_ref().ok())
            .map(|tr| tr.refused_captures[t.index()])
            .sum();
        ablation.push(vec![
            name.into(),
            with_failures(s[1].cell(2), failed, run.trials.len()),
            s[2].cell(2),
            s[3].cell(2),
            if e == Estimators::Ours {
                format!("{refused}")
            } else {
                "– (never refused)".into()
            },
        ]);
    }
    ablation.note("The pivot tip of each row comes from the pivot calibration with the same tracking (published tracking: plain pivot; ours: robust pivot).");
    for t in [Tracking::OursWithoutPrior, Tracking::Ours] {
        let ok = || run.trials.iter().filter_map(|tr| tr.as_ref().ok());
        let retried: usize = ok().map(|tr| tr.retried_captures[t.index()]).sum();
        let tried: usize = ok().map(|tr| tr.captures[t.index()]).sum();
        let refused: usize = ok().map(|tr| tr.refused_captures[t.index()]).sum();
        ablation.note(format!(
            "{t:?}: {retried} of {tried} captures (true tip) were refused at the first try and retried (a new hold of the divot, at most {}); {refused} still refused after the retries.",
            registration::CAPTURE_RETRIES
        ));
    }
    vec![main, ablation]
}
