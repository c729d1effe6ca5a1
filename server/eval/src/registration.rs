//! Point-based image-to-patient registration on the head phantom of
//! `config/examples/ventricular_catheter.toml` (10 divots), as the paper runs it: the pointer
//! touches each divot in turn; each capture averages the tip (in the head reference's frame)
//! over a still window; the model's divots are registered to the captures with 10, 5 or 6
//! points.
//!
//! Point sets: 10 = every divot; 6 = the configuration's registration list (nasion, vertex,
//! inion, both tragi, frontal left); 5 = its first five. Figures: FRE (RMS at the points
//! used); TRE, RMS at the held-out divots (with 10 points none is held out: the leave-one-out
//! error, RMS over the points); trajectory deviation, mean over the 10 planned trajectories of
//! the registered target's distance from the true one and of the angle between registered and
//! true direction; surface-point deviation, mean over the skin model's vertices.
//!
//! Tips: the true tip, or the pivot-calibrated one — the pivot trial of the same pointer
//! (50 mm ArUco marker, same camera) from the calibration experiment gives an error vector in
//! the body frame that is added to this pointer's true tip.

use nalgebra::{Isometry3, Point3, Vector3};
use surgnav_config::Application;
use surgnav_core::registration::capture::{CaptureConfig, capture_landmark};
use surgnav_core::registration::paired_point::{RegistrationConfig, register_paired_points};

use crate::calibration::Estimators;
use crate::measure::{Observation, Tracking, body_index, observe};
use crate::params::{EvalParams, frame_count};
use crate::published::{horn_registration, mean_point};
use crate::report::rms;
use crate::scenes::{self, Headset};
use crate::{EvalError, derive_seed};

/// The pointer and reference of the head example.
pub const POINTER: &str = "pointer_50";
pub const REFERENCE: &str = "head_reference";

/// The point sets registered.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PointSet {
    Ten,
    Five,
    Six,
}

impl PointSet {
    pub const ALL: [PointSet; 3] = [PointSet::Ten, PointSet::Five, PointSet::Six];
    pub fn count(self) -> usize {
        match self {
            PointSet::Ten => 10,
            PointSet::Five => 5,
            PointSet::Six => 6,
        }
    }
    pub fn index(self) -> usize {
        match self {
            PointSet::Ten => 0,
            PointSet::Five => 1,
            PointSet::Six => 2,
        }
    }
}

/// Which tip offset the captures use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TipSource {
    Truth,
    Pivot,
}

impl TipSource {
    pub const ALL: [TipSource; 2] = [TipSource::Truth, TipSource::Pivot];
    pub fn index(self) -> usize {
        match self {
            TipSource::Truth => 0,
            TipSource::Pivot => 1,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            TipSource::Truth => "true tip",
            TipSource::Pivot => "pivot-calibrated tip",
        }
    }
}

/// Figures of one registration.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    pub fre_mm: f64,
    pub tre_mm: f64,
    pub trajectory_mm: f64,
    pub trajectory_deg: f64,
    pub surface_mm: f64,
    /// Fitzpatrick–West–Maurer prediction of the RMS TRE at the held-out divots (ours only;
    /// FLE estimated from FRE).
    pub predicted_tre_mm: Option<f64>,
    /// `image_from_image` error: `true_reference_from_image⁻¹ · estimated`.
    pub image_error: Isometry3<f64>,
}

/// `[tracking][tip source][estimators][point set]`.
pub type Outcomes = Vec<Vec<Vec<Vec<Result<Outcome, String>>>>>;

/// One registration trial.
#[derive(Debug, Clone)]
pub struct Trial {
    pub outcomes: Outcomes,
    pub frames: usize,
    /// Per tracking, captures refused by our capture check even after the retries (pointer
    /// moved).
    pub refused_captures: [usize; 3],
    /// Per tracking, captures our check refused at the first try and that were retried (a new
    /// hold of the same divot), and the captures tried in all (true tip).
    pub retried_captures: [usize; 3],
    pub captures: [usize; 3],
}

/// Retries of a refused capture before it counts as refused: a person touches the divot
/// again, at most twice.
pub const CAPTURE_RETRIES: usize = 2;

/// One retry of a refused capture: a new rendered hold of divot `landmark` (a fresh seed for
/// the hand and the headset, the patient pinned to the first session's `reference_from_image`),
/// its window's tips in the reference frame.
pub fn retry_window(
    input: &TrialInput,
    params: &EvalParams,
    seed: u64,
    landmark: usize,
    tracking: Tracking,
    tip: &Vector3<f64>,
    true_reference_from_image: &Isometry3<f64>,
) -> Result<Vec<Point3<f64>>, EvalError> {
    let mut app = input.app.clone();
    let Some(l) = app.landmarks.get(landmark).cloned() else {
        return Ok(Vec::new());
    };
    app.landmarks = vec![l];
    let retry_input = TrialInput {
        app,
        trackings: vec![tracking],
        ..input.clone()
    };
    let scene =
        landmark_scene_pinned(&retry_input, params, seed, Some(*true_reference_from_image))?;
    let frames: Vec<usize> = scene.windows.iter().flat_map(|(_, f)| f.clone()).collect();
    let observations = observe(&scene.sim, &retry_input.app, &frames, params, &[tracking])?;
    let pointer = body_index(&retry_input.app, &input.pointer)?;
    let reference = body_index(&retry_input.app, &input.reference)?;
    Ok(observations
        .iter()
        .filter_map(|o| Some(o.relative(tracking, reference, pointer)? * Point3::from(*tip)))
        .collect())
}

impl Trial {
    pub fn get(
        &self,
        t: Tracking,
        tip: TipSource,
        e: Estimators,
        set: PointSet,
    ) -> Result<&Outcome, &String> {
        self.outcomes[t.index()][tip.index()][e.index()][set.index()].as_ref()
    }
}

/// The head example's application with every divot touched, and the divots' order.
pub fn head_app() -> Result<Application, EvalError> {
    let mut app = scenes::keep_bodies(
        &scenes::load_example("ventricular_catheter.toml")?,
        &[POINTER, REFERENCE],
    );
    // The registration list first (its order defines the 5- and 6-point sets), then the rest.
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
    Ok(app)
}

/// The headset's camera rate our capture check's sample minimum is meant for, Hz.
pub const HEADSET_FPS: f64 = 30.0;
/// Fewest samples a capture check asks for whatever the scaling.
pub const MIN_CAPTURE_SAMPLES: usize = 3;

/// Our capture check for the rendered windows: its defaults, with the minimum sample count
/// (10, meant for a 30 Hz stream) scaled by the fraction of the stream's frames we render,
/// so that a window is refused when as large a share of it is missing as at 30 Hz.
pub fn capture_config(params: &EvalParams) -> CaptureConfig {
    let d = CaptureConfig::default();
    let rendered = frame_count(params.landmark_s, params.landmark_fps) as f64;
    let stream = (params.landmark_s * HEADSET_FPS).max(1.0);
    let scaled = (d.min_samples as f64 * rendered / stream).ceil() as usize;
    CaptureConfig {
        min_samples: scaled.clamp(MIN_CAPTURE_SAMPLES, d.min_samples),
        ..d
    }
}

/// What a trial needs besides the parameters.
#[derive(Debug, Clone)]
pub struct TrialInput {
    pub app: Application,
    /// The pointer and patient reference bodies.
    pub pointer: String,
    pub reference: String,
    pub headset: Headset,
    /// Per tracking: the pivot-calibrated tip's error (body frame), `None` if that pivot failed.
    pub pivot_tip_error: [Option<Vector3<f64>>; 3],
    pub trackings: Vec<Tracking>,
    /// Skin vertices to measure surface deviation at (image frame).
    pub surface_points: Vec<Point3<f64>>,
}

/// Every `step`-th vertex of the first model (the skin), at most `max` points.
pub fn surface_points(app: &Application, max: usize) -> Vec<Point3<f64>> {
    let Some(model) = app.models.first() else {
        return Vec::new();
    };
    let v = &model.mesh.positions_mm;
    let step = (v.len() / max.max(1)).max(1);
    v.iter().step_by(step).copied().collect()
}

/// Captures of one landmark session: per tracking and tip source, the capture per divot
/// (`None`: not enough samples), plus per-frame tip deviations from their capture.
pub struct Session {
    pub observations: Vec<Observation>,
    pub windows: Vec<(String, Vec<usize>)>,
    pub true_reference_from_image: Isometry3<f64>,
    pub true_tip: Vector3<f64>,
}

/// The simulated landmark session of one trial, before rendering: the simulator, the
/// rendered frames' indices per capture window (label, frame indices at the simulator's rate),
/// and the truths a registration is judged by.
pub struct LandmarkScene {
    pub sim: surgnav_sim::Simulator,
    /// Where the image lies in the headset's world.
    pub true_hmd_from_image: Isometry3<f64>,
    pub windows: Vec<(String, Vec<usize>)>,
    pub true_reference_from_image: Isometry3<f64>,
    pub true_tip: Vector3<f64>,
}

/// Lays out one landmark session: the pointer touches each divot in turn, each capture window
/// starting once the tip has settled.
pub fn landmark_scene(
    input: &TrialInput,
    params: &EvalParams,
    seed: u64,
) -> Result<LandmarkScene, EvalError> {
    landmark_scene_pinned(input, params, seed, None)
}

/// [`landmark_scene`], with the image pinned to the patient reference by
/// `reference_from_image` when given (a second session of the same patient).
pub fn landmark_scene_pinned(
    input: &TrialInput,
    params: &EvalParams,
    seed: u64,
    reference_from_image: Option<Isometry3<f64>>,
) -> Result<LandmarkScene, EvalError> {
    let app = &input.app;
    let n = app.landmarks.len();
    // Hold = 70 % of each landmark's slot (30 % transit), the first slot all hold.
    let per = params.landmark_s / 0.7 + 0.2;
    let duration = per * n as f64;
    let settings = surgnav_sim::ScenarioSettings {
        seed,
        duration_s: duration,
        distance_mm: params.distance_mm,
        head_motion_scale: params.head_motion,
        tilt_max_deg: params.tilt_max_deg,
        tool: Some(input.pointer.clone()),
        reference: Some(input.reference.clone()),
        reference_from_image,
        ..surgnav_sim::ScenarioSettings::default()
    };
    let mut scene =
        surgnav_sim::Scene::from_application(app, surgnav_sim::ScenarioKind::Landmarks, &settings)
            .map_err(|e| EvalError::Setup(format!("landmark scene: {e}")))?;
    scenes::look_up(&mut scene, params.look_up_mm);

    let hmd_from_image = scene
        .hmd_from_image
        .ok_or_else(|| EvalError::Setup("landmark scene without image placement".into()))?;
    let hmd_from_reference = scenes::static_pose(&scene, &input.reference)
        .ok_or_else(|| EvalError::Setup("the patient reference is not static".into()))?;
    let (true_tip, _) = scenes::true_tip(&scene, &input.pointer)
        .ok_or_else(|| EvalError::Setup("the pointer does not move".into()))?;
    let count = frame_count(params.landmark_s, params.landmark_fps);
    let windows = scenes::hold_windows(&scene, &input.pointer)
        .into_iter()
        .map(|(label, start, end)| {
            // The capture starts once the tip has settled and lasts `landmark_s`.
            let begin = (end - params.landmark_s).max(start);
            (label, scenes::frames_between(begin, end - 0.01, count))
        })
        .collect();
    let intrinsics = input.headset.intrinsics(params)?;
    let sim = scenes::simulator(scene, intrinsics, params, seed, duration)?;
    Ok(LandmarkScene {
        sim,
        true_hmd_from_image: hmd_from_image,
        windows,
        true_reference_from_image: hmd_from_reference.inverse() * hmd_from_image,
        true_tip,
    })
}

/// Renders and measures one landmark session.
pub fn session(input: &TrialInput, params: &EvalParams, seed: u64) -> Result<Session, EvalError> {
    let scene = landmark_scene(input, params, seed)?;
    let mut frames = Vec::new();
    let mut windows = Vec::new();
    for (label, f) in scene.windows {
        let first = frames.len();
        frames.extend(f);
        windows.push((label, (first..frames.len()).collect()));
    }
    let observations = observe(&scene.sim, &input.app, &frames, params, &input.trackings)?;
    Ok(Session {
        observations,
        windows,
        true_reference_from_image: scene.true_reference_from_image,
        true_tip: scene.true_tip,
    })
}

/// Tip positions in the reference frame during one capture window.
pub fn window_tips(
    session: &Session,
    window: &[usize],
    t: Tracking,
    pointer: usize,
    reference: usize,
    tip: &Vector3<f64>,
) -> Vec<Point3<f64>> {
    window
        .iter()
        .filter_map(|&i| {
            let o = session.observations.get(i)?;
            Some(o.relative(t, reference, pointer)? * Point3::from(*tip))
        })
        .collect()
}

/// Runs one trial.
pub fn run_trial(
    input: &TrialInput,
    params: &EvalParams,
    repetition: usize,
) -> Result<Trial, EvalError> {
    let seed = derive_seed(params.seed, &[0x4E6, repetition as u64]);
    let s = session(input, params, seed)?;
    let app = &input.app;
    let pointer = body_index(app, &input.pointer)?;
    let reference = body_index(app, &input.reference)?;
    let capture_config = capture_config(params);
    let mut refused = [0usize; 3];
    let mut retried = [0usize; 3];
    let mut tried = [0usize; 3];
    let mut outcomes: Outcomes =
        vec![
            vec![
                vec![vec![Err("not run".to_owned()); PointSet::ALL.len()]; Estimators::ALL.len()];
                TipSource::ALL.len()
            ];
            3
        ];
    for &t in &input.trackings {
        for tip_source in TipSource::ALL {
            let tip = match tip_source {
                TipSource::Truth => Some(s.true_tip),
                TipSource::Pivot => input.pivot_tip_error[t.index()].map(|e| s.true_tip + e),
            };
            let Some(tip) = tip else {
                for e in Estimators::ALL {
                    for set in PointSet::ALL {
                        outcomes[t.index()][tip_source.index()][e.index()][set.index()] =
                            Err("pivot calibration failed".into());
                    }
                }
                continue;
            };
            for e in Estimators::ALL {
                let captures: Vec<Option<Point3<f64>>> = s
                    .windows
                    .iter()
                    .enumerate()
                    .map(|(k, (_, w))| {
                        let tips = window_tips(&s, w, t, pointer, reference, &tip);
                        match e {
                            Estimators::Plain => mean_point(&tips),
                            Estimators::Ours => {
                                let count = tip_source == TipSource::Truth;
                                if count {
                                    tried[t.index()] += 1;
                                }
                                if let Ok(c) = capture_landmark(&tips, &capture_config) {
                                    return Some(c.position_mm);
                                }
                                if count {
                                    retried[t.index()] += 1;
                                }
                                // As a person would: touch the divot again.
                                for attempt in 0..CAPTURE_RETRIES {
                                    let retry_seed =
                                        derive_seed(seed, &[0xAE7, k as u64, attempt as u64]);
                                    let tips = retry_window(
                                        input,
                                        params,
                                        retry_seed,
                                        k,
                                        t,
                                        &tip,
                                        &s.true_reference_from_image,
                                    )
                                    .unwrap_or_default();
                                    if let Ok(c) = capture_landmark(&tips, &capture_config) {
                                        return Some(c.position_mm);
                                    }
                                }
                                if count {
                                    refused[t.index()] += 1;
                                }
                                None
                            }
                        }
                    })
                    .collect();
                for set in PointSet::ALL {
                    outcomes[t.index()][tip_source.index()][e.index()][set.index()] =
                        register(app, &s, &captures, e, set.count(), &input.surface_points);
                }
            }
        }
    }
    Ok(Trial {
        outcomes,
        frames: s.observations.len(),
        refused_captures: refused,
        retried_captures: retried,
        captures: tried,
    })
}

/// One registration with the first `points` captures (in landmark order; `None`: refused)
/// and its figures; the other landmarks are held out.
pub fn register(
    app: &Application,
    s: &Session,
    captures: &[Option<Point3<f64>>],
    e: Estimators,
    points: usize,
    surface: &[Point3<f64>],
) -> Result<Outcome, String> {
    let n = points.min(app.landmarks.len());
    let mut model = Vec::new();
    let mut patient = Vec::new();
    for (l, c) in app.landmarks.iter().zip(captures).take(n) {
        let c = c.ok_or_else(|| format!("capture of {} refused (or no sample)", l.name))?;
        model.push(l.position_mm);
        patient.push(c);
    }
    let truth = &s.true_reference_from_image;
    let (estimate, ours) = match e {
        Estimators::Plain => (
            horn_registration(&model, &patient).ok_or("Horn registration failed")?,
            None,
        ),
        Estimators::Ours => {
            let r = register_paired_points(&model, &patient, &RegistrationConfig::default())
                .map_err(|e| e.to_string())?;
            (r.reference_from_image, Some(r))
        }
    };
    let fre = rms(&model
        .iter()
        .zip(&patient)
        .map(|(m, p)| (estimate * m - p).norm())
        .collect::<Vec<_>>());
    let deviation = |p: &Point3<f64>| (estimate * p - truth * p).norm();
    let held_out: Vec<&Point3<f64>> = app
        .landmarks
        .iter()
        .skip(n)
        .map(|l| &l.position_mm)
        .collect();
    let tre = if held_out.is_empty() {
        // Leave-one-out: register without each point, error at it (true position).
        let errors: Vec<f64> = (0..n)
            .filter_map(|k| {
                let m: Vec<_> = model
                    .iter()
                    .enumerate()
                    .filter(|(i, _)| *i != k)
                    .map(|(_, p)| *p)
                    .collect();
                let p: Vec<_> = patient
                    .iter()
                    .enumerate()
                    .filter(|(i, _)| *i != k)
                    .map(|(_, p)| *p)
                    .collect();
                let fit = match e {
                    Estimators::Plain => horn_registration(&m, &p)?,
                    Estimators::Ours => surgnav_core::geometry::fit_rigid(&m, &p)?,
                };
                Some((fit * model[k] - truth * model[k]).norm())
            })
            .collect();
        rms(&errors)
    } else {
        rms(&held_out.iter().map(|p| deviation(p)).collect::<Vec<_>>())
    };
    let predicted = ours.as_ref().map(|r| {
        let targets: Vec<Point3<f64>> = if held_out.is_empty() {
            model.clone()
        } else {
            held_out.iter().map(|p| **p).collect()
        };
        rms(&targets
            .iter()
            .map(|p| r.predicted_tre_mm(p))
            .collect::<Vec<_>>())
    });
    let mut traj_mm = Vec::new();
    let mut traj_deg = Vec::new();
    for tr in &app.trajectories {
        traj_mm.push(deviation(&tr.exit_mm));
        let d_est = estimate * (tr.exit_mm - tr.entry_mm);
        let d_true = truth * (tr.exit_mm - tr.entry_mm);
        traj_deg.push(d_est.angle(&d_true).to_degrees());
    }
    let mean = |v: &[f64]| {
        if v.is_empty() {
            f64::NAN
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    let surface_mm = mean(&surface.iter().map(deviation).collect::<Vec<_>>());
    Ok(Outcome {
        fre_mm: fre,
        tre_mm: tre,
        trajectory_mm: mean(&traj_mm),
        trajectory_deg: mean(&traj_deg),
        surface_mm,
        predicted_tre_mm: predicted,
        image_error: truth.inverse() * estimate,
    })
}

/// A body's pose in one frame as our pipeline measured it, with the tracker's covariance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeasuredPose {
    pub camera_from_body: Isometry3<f64>,
    /// `[δθ (rad); δt (mm)]`, camera frame, left perturbation (surgnav-vision's convention).
    pub covariance: nalgebra::Matrix6<f64>,
    /// The pose re-solved by the tracker's solver with the intrinsics moved, for the
    /// sensitivities: `[f+, f−, cx+, cx−, cy+, cy−]` by [`FOCAL_STEP`] (relative) and
    /// [`PRINCIPAL_POINT_STEP_PX`]; `None` when a re-solve failed.
    pub with_intrinsics_moved: Option<[Isometry3<f64>; 6]>,
}

/// Relative focal step of the intrinsics sensitivities (central difference).
pub use surgnav_vision::pose::FOCAL_STEP;
/// Principal-point step of the intrinsics sensitivities, px.
pub use surgnav_vision::pose::PRINCIPAL_POINT_STEP_PX;

/// Re-solves a measured pose with the tracker's solver on the corners it explains, with the
/// intrinsics moved by ± each step ([`surgnav_vision::pose::poses_with_intrinsics_moved`], what
/// the live server uses for its landmark captures).
pub fn poses_with_intrinsics_moved(
    body: &surgnav_config::RigidBody,
    camera_from_body: &Isometry3<f64>,
    pinhole: &surgnav_vision::pose::Pinhole,
) -> Option<[Isometry3<f64>; 6]> {
    surgnav_vision::pose::poses_with_intrinsics_moved(
        &surgnav_vision::pose::body_corners_mm(body),
        camera_from_body,
        pinhole,
    )
}

/// A landmark session measured by our pipeline only, keeping each frame's pose covariances
/// (what the TRE prediction study needs; [`crate::measure::observe`] keeps poses only).
pub struct UncertainSession {
    /// Per rendered frame, per body of the application: our measurement.
    pub frames: Vec<Vec<Option<MeasuredPose>>>,
    pub windows: Vec<(String, Vec<usize>)>,
    pub true_reference_from_image: Isometry3<f64>,
    pub true_tip: Vector3<f64>,
}

/// Renders one landmark session and measures it with the server's pipeline (as
/// [`crate::measure::observe`] does for [`Tracking::Ours`]), keeping the covariances.
pub fn uncertain_session(
    input: &TrialInput,
    params: &EvalParams,
    seed: u64,
) -> Result<UncertainSession, EvalError> {
    use bytes::Bytes;
    use surgnav_core::frame::{CameraFrame, FrameImage, ImageEncoding, PixelFormat};
    let scene = landmark_scene(input, params, seed)?;
    let mut indices = Vec::new();
    let mut windows = Vec::new();
    for (label, f) in scene.windows {
        let first = indices.len();
        indices.extend(f);
        windows.push((label, (first..indices.len()).collect()));
    }
    let setup = |e: String| EvalError::Setup(e);
    let tracked = scenes::tracker_app(&input.app);
    let names: Vec<&str> = tracked.bodies.iter().map(|b| b.name.as_str()).collect();
    let mut pipeline = surgnav_engine::pipeline::Pipeline::new(
        &tracked,
        surgnav_vision::TrackerOptions::default(),
    )
    .map_err(|e| setup(e.to_string()))?;
    let mut frames = Vec::with_capacity(indices.len());
    for (sequence, &index) in indices.iter().enumerate() {
        let frame = scene.sim.frame(index);
        let (w, h) = (frame.image.width, frame.image.height);
        let image = FrameImage::new(
            PixelFormat::Gray8,
            ImageEncoding::Raw { stride_bytes: w },
            w,
            h,
            Bytes::from(frame.image.data.clone()),
        )
        .map_err(|e| setup(format!("frame {index}: {e}")))?;
        let camera_frame = CameraFrame {
            sequence: sequence as u64,
            capture_time_ns: frame.capture_time_ns,
            hmd_from_camera: frame.reported_hmd_from_camera,
            camera_id: 0,
            intrinsics_override: None,
            image,
            world_tracking: Default::default(),
        };
        let output = pipeline
            .process(&camera_frame, &frame.reported_intrinsics)
            .map_err(|e| EvalError::Frame {
                index,
                message: e.to_string(),
            })?;
        let [fx, fy] = frame.reported_intrinsics.focal_px();
        let [cx, cy] = frame.reported_intrinsics.principal_point_px();
        let pinhole = surgnav_vision::pose::Pinhole {
            fx,
            fy,
            cx,
            cy,
            width: w,
            height: h,
        };
        let mut poses = vec![None; names.len()];
        for b in output.measurements.bodies {
            if let Some(k) = names.iter().position(|n| *n == b.body) {
                poses[k] = Some(MeasuredPose {
                    camera_from_body: b.camera_from_body,
                    covariance: b.covariance,
                    with_intrinsics_moved: poses_with_intrinsics_moved(
                        &tracked.bodies[k],
                        &b.camera_from_body,
                        &pinhole,
                    ),
                });
            }
        }
        frames.push(poses);
    }
    Ok(UncertainSession {
        frames,
        windows,
        true_reference_from_image: scene.true_reference_from_image,
        true_tip: scene.true_tip,
    })
}
