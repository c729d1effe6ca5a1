//! Ventricular catheter placement on the head phantom of
//! `config/examples/ventricular_catheter.toml`: insertion error at the entry, at the target
//! (exit) and along the path, split into its sources.
//!
//! A trial chains what the paper's workflow does: the catheter is calibrated in the calibrator
//! (rendered, 6 s), the head is registered (the same repetition of the registration
//! experiment, 6 points, pivot-calibrated pointer), and the catheter is inserted along one of
//! the 10 planned trajectories (rendered; the repetition picks the trajectory) while the
//! headset tracks it and the head reference.
//!
//! The hand: the surgeon moves the catheter so that the *displayed* tip follows the plan; the
//! real tip therefore sits off the plan by minus the display error, followed with a
//! first-order lag (`hand_reaction_s`), plus a physiological tremor (`hand_tremor_mm`,
//! the simulator's 2–6 Hz tremor of the scripted insertion). The display error of each frame
//! is computed from the measured poses, the estimated tip and the estimated registration
//! against the truth; each source alone gives its contribution:
//! - perception: tracking error of the frame (true tip, true registration) and the tremor;
//! - calibration: the estimated tip (true poses, true registration);
//! - registration: the estimated registration (true poses, true tip);
//! - total: all of them at once.
//!
//! Figures (mm): entry, 3-D distance of the real tip from the entry point when the scripted
//! insertion passes it; exit, 3-D distance from the target at the end; path, mean distance
//! from the planned axis between entry and target.

use nalgebra::{Isometry3, Point3, Unit, Vector3};
use surgnav_core::tracking::one_euro::OneEuroPoseFilter;
use surgnav_sim::motion::SegmentKind;

use crate::calibration;
use crate::measure::{Observation, Tracking, body_index, observe, parallel};
use crate::paper::paper_value;
use crate::params::{EvalParams, frame_count};
use crate::registration::{PointSet, TipSource};
use crate::report::{Summary, Table};
use crate::scenes::{self, Headset, Method};
use crate::tables::{RegistrationRun, estimators_of};
use crate::{EvalError, derive_seed};

const CATHETER: &str = "catheter";
const CALIBRATOR: &str = "calibrator";
const REFERENCE: &str = "head_reference";

/// The chains compared.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Chain {
    Published,
    OursWithoutPrior,
    Ours,
    /// Ours, the hand following the One-Euro-smoothed display (the server's display
    /// smoothing) instead of the raw poses.
    OursFiltered,
}

impl Chain {
    pub const ALL: [Chain; 4] = [
        Chain::Published,
        Chain::OursWithoutPrior,
        Chain::Ours,
        Chain::OursFiltered,
    ];
    pub fn tracking(self) -> Tracking {
        match self {
            Chain::Published => Tracking::Published,
            Chain::OursWithoutPrior => Tracking::OursWithoutPrior,
            Chain::Ours | Chain::OursFiltered => Tracking::Ours,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Chain::Published => "published",
            Chain::OursWithoutPrior => "ours without ambiguity prior",
            Chain::Ours => "ours",
            Chain::OursFiltered => "ours + display filter",
        }
    }
}

/// Error sources.
pub const COMPONENTS: [&str; 4] = ["perception", "calibration", "registration", "total"];

/// `[entry, exit, path]`, mm.
pub type Figures = [f64; 3];

/// One trial: per chain, per component, the figures (or why none).
#[derive(Debug, Clone)]
pub struct Trial {
    pub trajectory: String,
    pub results: Vec<Result<[Figures; 4], String>>,
    pub catheter_tip_error_mm: [Option<f64>; 3],
}

/// All trials.
#[derive(Debug, Clone)]
pub struct Run {
    pub trials: Vec<Result<Trial, String>>,
    pub seconds: f64,
}

/// Runs every trial.
pub fn run(params: &EvalParams, registration: &RegistrationRun) -> Result<Run, EvalError> {
    let start = std::time::Instant::now();
    let app = scenes::load_example("ventricular_catheter.toml")?;
    let trials = parallel(params.repetitions, params.threads, |r| {
        let t0 = std::time::Instant::now();
        let result = trial(params, &app, registration, r).map_err(|e| e.to_string());
        eprintln!(
            "[surgnav-eval] catheter repetition {} in {:.1} s",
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

/// (estimated tip, true tip), body frame, mm.
type TipPair = (Vector3<f64>, Vector3<f64>);

/// One frame of an insertion: time s, depth along the plan mm, tremor, display errors per
/// component.
type InsertionRow = (f64, f64, Vector3<f64>, [Vector3<f64>; 4]);

/// The catheter's calibrator calibration, per tracking: (estimated tip, true tip), body frame.
fn calibrate_catheter(
    params: &EvalParams,
    app: &surgnav_config::Application,
    seed: u64,
) -> Result<Vec<Option<TipPair>>, EvalError> {
    let mut cal_app = scenes::keep_bodies(app, &[CATHETER, CALIBRATOR]);
    for b in &mut cal_app.bodies {
        if let surgnav_config::BodyKind::Calibrator { holes } = &mut b.kind {
            holes.truncate(1);
        }
    }
    let duration = params.calibrator_s;
    let settings = surgnav_sim::ScenarioSettings {
        seed,
        duration_s: duration,
        distance_mm: params.distance_mm,
        head_motion_scale: params.head_motion,
        tilt_max_deg: params.tilt_max_deg,
        tool: Some(CATHETER.into()),
        calibrator: Some(CALIBRATOR.into()),
        ..surgnav_sim::ScenarioSettings::default()
    };
    let mut scene = surgnav_sim::Scene::from_application(
        &cal_app,
        surgnav_sim::ScenarioKind::Calibrator,
        &settings,
    )
    .map_err(|e| EvalError::Setup(format!("catheter calibration scene: {e}")))?;
    scenes::still_hold(&mut scene, CATHETER, params.hold_roll_deg, 0.0);
    let (tip_true, _) = scenes::true_tip(&scene, CATHETER)
        .ok_or_else(|| EvalError::Setup("the catheter does not move".into()))?;
    let body_from_hole = cal_app
        .body(CALIBRATOR)
        .and_then(|b| match &b.kind {
            surgnav_config::BodyKind::Calibrator { holes } => {
                holes.first().map(|h| h.body_from_hole)
            }
            _ => None,
        })
        .ok_or_else(|| EvalError::Setup("the calibrator has no hole".into()))?;
    let sim = scenes::simulator(
        scene,
        Headset::Hl2.intrinsics(params)?,
        params,
        seed,
        duration,
    )?;
    let frames =
        scenes::frames_between(0.0, duration, frame_count(duration, params.calibrator_fps));
    let obs = observe(&sim, &cal_app, &frames, params, &Tracking::ALL)?;
    let cath = body_index(&cal_app, CATHETER)?;
    let cal = body_index(&cal_app, CALIBRATOR)?;
    Ok(Tracking::ALL
        .iter()
        .map(|&t| {
            calibration::calibrate(
                Method::Calibrator,
                &obs,
                t,
                estimators_of(t),
                cath,
                cal,
                Some(&body_from_hole),
            )
            .ok()
            .map(|(tip, _)| (tip, tip_true))
        })
        .collect())
}

fn trial(
    params: &EvalParams,
    app: &surgnav_config::Application,
    registration: &RegistrationRun,
    r: usize,
) -> Result<Trial, EvalError> {
    let seed = derive_seed(params.seed, &[0xCA7, r as u64]);
    let tips = calibrate_catheter(params, app, seed)?;

    // Insertion.
    let ins_app = scenes::keep_bodies(app, &[CATHETER, REFERENCE]);
    let trajectory = app
        .trajectories
        .get(r % app.trajectories.len().max(1))
        .ok_or_else(|| EvalError::Setup("no trajectory".into()))?
        .clone();
    let duration = params.insertion_s;
    let settings = surgnav_sim::ScenarioSettings {
        seed: seed ^ 1,
        duration_s: duration,
        distance_mm: params.insertion_distance_mm,
        head_motion_scale: params.head_motion,
        tilt_max_deg: params.tilt_max_deg,
        tool: Some(CATHETER.into()),
        reference: Some(REFERENCE.into()),
        trajectory: Some(trajectory.name.clone()),
        ..surgnav_sim::ScenarioSettings::default()
    };
    let mut scene = surgnav_sim::Scene::from_application(
        &ins_app,
        surgnav_sim::ScenarioKind::Insertion,
        &settings,
    )
    .map_err(|e| EvalError::Setup(format!("insertion scene: {e}")))?;
    if let Some(b) = scene.bodies.iter_mut().find(|b| b.name == CATHETER)
        && let surgnav_sim::motion::Motion::Tool(m) = &mut b.motion
    {
        for s in &mut m.segments {
            if let SegmentKind::Line { tremor_mm, .. } = &mut s.kind {
                *tremor_mm = params.hand_tremor_mm;
            }
        }
    }
    scenes::look_up(&mut scene, params.look_up_mm);

    let hmd_from_image = scene
        .hmd_from_image
        .ok_or_else(|| EvalError::Setup("insertion scene without image placement".into()))?;
    let hmd_from_reference = scenes::static_pose(&scene, REFERENCE)
        .ok_or_else(|| EvalError::Setup("the head reference is not static".into()))?;
    let (tip_true, _) = scenes::true_tip(&scene, CATHETER)
        .ok_or_else(|| EvalError::Setup("the catheter does not move".into()))?;
    let sim = scenes::simulator(
        scene,
        Headset::Hl2.intrinsics(params)?,
        params,
        seed ^ 1,
        duration,
    )?;
    let frames = scenes::frames_between(0.0, duration, frame_count(duration, params.insertion_fps));
    let obs = observe(&sim, &ins_app, &frames, params, &Tracking::ALL)?;
    let cath = body_index(&ins_app, CATHETER)?;
    let reference = body_index(&ins_app, REFERENCE)?;

    let image_from_reference = (hmd_from_reference.inverse() * hmd_from_image).inverse();
    let reg_trial = registration.trials.get(r).and_then(|t| t.as_ref().ok());
    let mut results = Vec::new();
    for chain in Chain::ALL {
        let t = chain.tracking();
        let tip = tips[t.index()];
        let image_error = reg_trial
            .and_then(|rt| {
                rt.get(t, TipSource::Pivot, estimators_of(t), PointSet::Six)
                    .ok()
            })
            .map(|o| o.image_error);
        let (Some((tip_est, tip_cal_true)), Some(image_error)) = (tip, image_error) else {
            results.push(Err("calibration or registration failed".to_owned()));
            continue;
        };
        // The calibration error vector (body frame), applied to this catheter's true tip.
        let tip_est = tip_true + (tip_est - tip_cal_true);
        let image_from_reference_est = image_error.inverse() * image_from_reference;
        let measured = measured_poses(&obs, t, reference, cath, chain == Chain::OursFiltered);
        results.push(Ok(figures(
            params,
            &obs,
            &measured,
            &Geometry {
                hmd_from_image,
                hmd_from_reference,
                image_from_reference,
                image_from_reference_est,
                tip_true,
                tip_est,
                entry: trajectory.entry_mm,
                exit: trajectory.exit_mm,
            },
        )));
    }
    Ok(Trial {
        trajectory: trajectory.name,
        results,
        catheter_tip_error_mm: [0, 1, 2].map(|i| tips[i].map(|(e, t)| (e - t).norm())),
    })
}

/// Per frame, the measured `reference_from_catheter` (the last one held when not seen).
fn measured_poses(
    obs: &[Observation],
    t: Tracking,
    reference: usize,
    cath: usize,
    filtered: bool,
) -> Vec<Option<Isometry3<f64>>> {
    let mut filters = [OneEuroPoseFilter::default(), OneEuroPoseFilter::default()];
    let mut last: Option<Isometry3<f64>> = None;
    obs.iter()
        .map(|o| {
            let mut r = o.pose(t, reference);
            let mut c = o.pose(t, cath);
            if filtered {
                r = r.map(|p| filters[0].filter(o.time_ns, p));
                c = c.map(|p| filters[1].filter(o.time_ns, p));
            }
            if let (Some(r), Some(c)) = (r, c) {
                last = Some(r.inverse() * c);
            }
            last
        })
        .collect()
}

struct Geometry {
    hmd_from_image: Isometry3<f64>,
    hmd_from_reference: Isometry3<f64>,
    image_from_reference: Isometry3<f64>,
    image_from_reference_est: Isometry3<f64>,
    tip_true: Vector3<f64>,
    tip_est: Vector3<f64>,
    entry: Point3<f64>,
    exit: Point3<f64>,
}

fn figures(
    params: &EvalParams,
    obs: &[Observation],
    measured: &[Option<Isometry3<f64>>],
    g: &Geometry,
) -> [Figures; 4] {
    let axis = Unit::new_normalize(g.exit - g.entry);
    let length = (g.exit - g.entry).norm();
    let tip_true = Point3::from(g.tip_true);
    let tip_est = Point3::from(g.tip_est);
    // Per frame: time, depth along the plan, tremor, and each component's display error.
    let mut rows: Vec<InsertionRow> = Vec::new();
    for (o, m) in obs.iter().zip(measured) {
        let (Some(true_cath), Some(m)) = (o.true_pose(CATHETER), m) else {
            continue;
        };
        let reference_from_cath = g.hmd_from_reference.inverse() * true_cath;
        let p_true = g.hmd_from_image.inverse() * (true_cath * tip_true);
        let offset = p_true - g.entry;
        let depth = offset.dot(&axis);
        let tremor = offset - axis.into_inner() * depth;
        let e_track = g.image_from_reference * (m * tip_true) - p_true;
        let e_cal = g.image_from_reference * (reference_from_cath * tip_est) - p_true;
        let e_reg = g.image_from_reference_est * (reference_from_cath * tip_true) - p_true;
        let e_all = g.image_from_reference_est * (m * tip_est) - p_true;
        rows.push((
            o.time_ns as f64 * 1e-9,
            depth,
            tremor,
            [e_track, e_cal, e_reg, e_all],
        ));
    }
    let mut out = [[f64::NAN; 3]; 4];
    for (c, figure) in out.iter_mut().enumerate() {
        let with_tremor = c == 0 || c == 3;
        let mut lagged: Option<Vector3<f64>> = None;
        let mut last_t = 0.0;
        let mut entry_best = f64::INFINITY;
        let mut entry = f64::NAN;
        let mut path = Vec::new();
        let mut exit = f64::NAN;
        for (t, depth, tremor, e) in &rows {
            let e = e[c];
            let y = match lagged {
                None => e,
                Some(prev) => {
                    let a = 1.0 - (-(t - last_t) / params.hand_reaction_s.max(1e-6)).exp();
                    prev + (e - prev) * a
                }
            };
            lagged = Some(y);
            last_t = *t;
            let deviation = if with_tremor { tremor - y } else { -y };
            if depth.abs() < entry_best {
                entry_best = depth.abs();
                entry = deviation.norm();
            }
            if (0.0..=length).contains(depth) {
                path.push((deviation - axis.into_inner() * deviation.dot(&axis)).norm());
            }
            exit = deviation.norm();
        }
        let path_mean = if path.is_empty() {
            f64::NAN
        } else {
            path.iter().sum::<f64>() / path.len() as f64
        };
        *figure = [entry, exit, path_mean];
    }
    out
}

/// The catheter table.
pub fn tables(params: &EvalParams, run: &Run) -> Vec<Table> {
    let mut t = Table::new(
        "catheter",
        "Ventricular catheter placement error by source, mm, mean (std) over repetitions",
        &[
            "method",
            "source",
            "entry mm",
            "exit (target) mm",
            "path mm",
            "paper",
        ],
    );
    for (ci, chain) in Chain::ALL.iter().enumerate() {
        for (k, component) in COMPONENTS.iter().enumerate() {
            let mut v: [Vec<f64>; 3] = Default::default();
            let mut failed = 0;
            for trial in &run.trials {
                match trial.as_ref().map(|tr| tr.results.get(ci)) {
                    Ok(Some(Ok(f))) => {
                        for j in 0..3 {
                            v[j].push(f[k][j]);
                        }
                    }
                    _ => failed += 1,
                }
            }
            let s = v.map(|x| Summary::of(&x));
            t.push(vec![
                chain.name().into(),
                (*component).into(),
                if failed > 0 {
                    format!("{} [{failed} failed]", s[0].cell(2))
                } else {
                    s[0].cell(2)
                },
                s[1].cell(2),
                s[2].cell(2),
                if *component == "total" {
                    paper_value("catheter.targeting").into()
                } else {
                    "n/a".into()
                },
            ]);
        }
    }
    let tip_errors: Vec<Vec<f64>> = (0..3)
        .map(|i| {
            run.trials
                .iter()
                .filter_map(|t| t.as_ref().ok()?.catheter_tip_error_mm[i])
                .collect()
        })
        .collect();
    t.note(format!(
        "{} repetitions, HL2-like camera; catheter calibrated in the calibrator ({} s, {} frames; tip error published {}, ours {} mm); registration: the same repetition's 6-point registration with the pivot-calibrated pointer; insertion {} s at {} fps, trajectory = repetition mod 10.",
        params.repetitions,
        params.calibrator_s,
        frame_count(params.calibrator_s, params.calibrator_fps),
        Summary::of(&tip_errors[0]).cell(2),
        Summary::of(&tip_errors[2]).cell(2),
        params.insertion_s,
        params.insertion_fps
    ));
    t.note(format!(
        "Hand: follows the displayed tip with a {} s first-order lag; tremor {} mm (perception and total only). Display filter: surgnav-core's One Euro pose filter with its defaults on both bodies.",
        params.hand_reaction_s, params.hand_tremor_mm
    ));
    t.note(format!("Run time {:.0} s.", run.seconds));
    vec![t]
}
