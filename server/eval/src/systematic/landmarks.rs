//! Registration TRE on the head phantom of `config/examples/ventricular_catheter.toml` under the
//! systematic-error model: the simulator's Landmarks scenario (the pointer rests on each of the
//! ten divots in turn, the wearer's head moving), rendered once on the bench's camera, then
//! tracked under any condition (reported or calibrated intrinsics, nominal or corrected marker
//! size, head poses as stamped or offset-compensated).
//!
//! Captures: per divot, `HOLD_FRAMES` frames of the last 2 s of its hold at 30 Hz; the tip in
//! the head reference's frame, `reference_from_pointer · tip`, goes through our capture check
//! (`surgnav_core::registration::capture`). Registration: those of the configuration's six
//! registration divots that were captured (`surgnav_core::registration::paired_point`; in this
//! scene the right tragus is not seen, so five), scored by the paper suite's
//! [`crate::registration::register`]: TRE is the RMS error at every other divot (held out, at
//! their true positions), target error the mean at the ten planned trajectories' targets.
//!
//! Tip: the true tip plus the pivot tip error (body frame) of the same condition, as the paper
//! suite carries a pivot result over to its landmark pointer (both pointers carry one 80 mm
//! marker, body frame = marker frame). Note what cancels: pointer and reference are measured in
//! the same frame, so the head pose (its jitter and its time offset) drops out of
//! `reference_from_pointer`; only intrinsics and print scale act on a capture directly, the
//! time offset only through the pivot-calibrated tip.

use nalgebra::{Isometry3, Point3, Vector3};
use surgnav_config::{Application, RigidBody};
use surgnav_core::camera::Intrinsics;
use surgnav_core::registration::capture::{CaptureConfig, capture_landmark};
use surgnav_sim::{
    HeadsetErrors, ScenarioKind, ScenarioSettings, SimFrame, SimSettings, Simulator,
};

use super::bench::{self, FPS, Reported};
use crate::calibration::Estimators;
use crate::registration::{Session, register, surface_points};
use crate::scenes;

/// The landmark pointer (one 80 mm marker, as the pivot's) and the head reference.
pub const POINTER: &str = "pointer_80";
pub const REFERENCE: &str = "head_reference";
/// Frames rendered per divot (the last 2 s of each hold, 30 Hz: every fourth frame).
pub const HOLD_FRAMES: usize = 15;
/// Capture window per divot, s.
pub const CAPTURE_S: f64 = 2.0;
/// Divots registered (the configuration's registration list); the rest are held out.
pub const REGISTERED: usize = 6;

/// The head example with the landmark pointer and reference only, the registration list first
/// (its order defines the registered six), every divot touched.
pub fn landmark_app() -> anyhow::Result<Application> {
    let mut app = scenes::keep_bodies(
        &scenes::load_example("ventricular_catheter.toml")?,
        &[POINTER, REFERENCE],
    );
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

/// One rendered landmark session and its truth.
pub struct LandmarkCapture {
    pub app: Application,
    pub seed: u64,
    pub errors: HeadsetErrors,
    /// The rendered frames (only those of the capture windows).
    pub frames: Vec<SimFrame>,
    /// Per landmark of `app.landmarks`, positions into `frames`.
    pub windows: Vec<Vec<usize>>,
    /// What the headset reports for every frame of the session (the head pose stream).
    pub reported: Reported,
    pub true_reference_from_image: Isometry3<f64>,
    /// True tip of the landmark pointer, body frame, mm.
    pub true_tip: Vector3<f64>,
}

/// A hold of the pointer: landmark label, start and end, s.
type HoldWindow = (String, f64, f64);

fn scene_and_windows(
    app: &Application,
    seed: u64,
) -> anyhow::Result<(surgnav_sim::Scene, f64, Vec<HoldWindow>)> {
    // Hold = 70 % of each landmark's slot (the scenario's split), 2 s capture + settling.
    let per = CAPTURE_S / 0.7 + 0.2;
    let duration_s = per * app.landmarks.len() as f64;
    let settings = ScenarioSettings {
        seed,
        duration_s,
        distance_mm: bench::DISTANCE_MM,
        head_motion_scale: 1.0,
        tilt_max_deg: 20.0,
        tool: Some(POINTER.into()),
        reference: Some(REFERENCE.into()),
        ..ScenarioSettings::default()
    };
    let mut scene = surgnav_sim::Scene::from_application(app, ScenarioKind::Landmarks, &settings)?;
    // The wearer looks at the upper head, where the pointer's marker is (the paper suite's
    // default, 70 mm).
    scenes::look_up(&mut scene, 70.0);
    let windows = scenes::hold_windows(&scene, POINTER);
    Ok((scene, duration_s, windows))
}

/// Renders the landmark session under `errors` on the bench's camera.
pub fn render_landmarks(seed: u64, errors: HeadsetErrors) -> anyhow::Result<LandmarkCapture> {
    let app = landmark_app()?;
    let (scene, duration_s, holds) = scene_and_windows(&app, seed)?;
    let hmd_from_image = scene
        .hmd_from_image
        .ok_or_else(|| anyhow::anyhow!("landmark scene without image placement"))?;
    let hmd_from_reference = scenes::static_pose(&scene, REFERENCE)
        .ok_or_else(|| anyhow::anyhow!("the head reference is not static"))?;
    let (true_tip, _) = scenes::true_tip(&scene, POINTER)
        .ok_or_else(|| anyhow::anyhow!("the landmark pointer does not move"))?;
    let frame_count = (duration_s * FPS).ceil() as usize + 1;
    let sim = Simulator::new(
        scene,
        bench::true_intrinsics(),
        SimSettings {
            seed,
            frames: frame_count,
            fps: FPS,
            start_time_ns: 0,
            render: bench::render_settings(),
            errors: errors.clone(),
        },
    )?;
    let mut frames = Vec::new();
    let mut windows = vec![Vec::new(); app.landmarks.len()];
    for (k, (label, start, end)) in holds.iter().enumerate() {
        // Windows in landmark order; matched by name where the scenario labels them.
        let slot = app
            .landmarks
            .iter()
            .position(|l| &l.name == label)
            .unwrap_or(k);
        let begin = (end - CAPTURE_S).max(*start);
        let mut indices: Vec<usize> = (0..HOLD_FRAMES)
            .map(|i| {
                let t = begin + (end - 0.05 - begin) * i as f64 / (HOLD_FRAMES - 1).max(1) as f64;
                ((t * FPS).round().max(0.0) as usize).min(frame_count - 1)
            })
            .collect();
        indices.dedup();
        for i in indices {
            if let Some(w) = windows.get_mut(slot) {
                w.push(frames.len());
            }
            frames.push(sim.frame(i));
        }
    }
    let reported = Reported {
        intrinsics: *sim.reported_intrinsics(),
        hmd_from_camera: (0..frame_count)
            .map(|i| sim.reported_hmd_from_camera(i))
            .collect(),
        capture_time_ns: (0..frame_count).map(|i| sim.timestamp_ns(i)).collect(),
    };
    Ok(LandmarkCapture {
        app,
        seed,
        errors,
        frames,
        windows,
        reported,
        true_reference_from_image: hmd_from_reference.inverse() * hmd_from_image,
        true_tip,
    })
}

/// Registration figures of one condition.
#[derive(Debug, Clone)]
pub struct RegistrationOutcome {
    /// With the pointer's true tip: the registration's own error.
    pub true_tip: Result<Figures, RefusedRegistration>,
    /// With the condition's pivot-calibrated tip.
    pub pivot_tip: Result<Figures, RefusedRegistration>,
    /// Per divot (true tip): frames with both bodies tracked, and the capture check's refusal.
    pub captures: Vec<(String, usize, Option<String>)>,
}

/// FRE, TRE and target error, mm.
#[derive(Debug, Clone, Copy)]
pub struct Figures {
    pub fre_mm: f64,
    pub tre_mm: f64,
    pub target_mm: f64,
    /// Divots registered (of the registration list's six).
    pub registered: usize,
}

/// A registration that could not be made (a capture refused: index of the first divot).
#[derive(Debug, Clone, Copy)]
pub struct RefusedRegistration {
    pub refused_captures: usize,
}

/// Tracks the session under a condition and registers with the true and the pivot tip.
///
/// `hmd_from_camera` holds the head pose of every frame of the session (compensated or as
/// stamped), `bodies` the (possibly scale-corrected) configuration of `capture.app`'s bodies.
pub fn register_under(
    capture: &LandmarkCapture,
    intrinsics: &Intrinsics,
    hmd_from_camera: &[Isometry3<f64>],
    bodies: &[RigidBody],
    pivot_tip_error_mm: &Vector3<f64>,
) -> anyhow::Result<RegistrationOutcome> {
    let poses: Vec<Isometry3<f64>> = capture
        .frames
        .iter()
        .map(|f| {
            hmd_from_camera
                .get(f.index)
                .copied()
                .ok_or_else(|| anyhow::anyhow!("no head pose for landmark frame {}", f.index))
        })
        .collect::<anyhow::Result<_>>()?;
    let tracked = bench::track(&capture.frames, intrinsics, &poses, bodies)?;
    let pointer = tracked.get(POINTER).cloned().unwrap_or_default();
    let reference = tracked.get(REFERENCE).cloned().unwrap_or_default();
    let surface = surface_points(&capture.app, 400);
    let session = Session {
        observations: Vec::new(),
        windows: Vec::new(),
        true_reference_from_image: capture.true_reference_from_image,
        true_tip: capture.true_tip,
    };
    let tips_of = |w: &[usize], tip: &Vector3<f64>| -> Vec<Point3<f64>> {
        w.iter()
            .filter_map(|&pos| {
                let frame = capture.frames.get(pos)?.index;
                let p = pointer.iter().find(|s| s.frame == frame)?;
                let r = reference.iter().find(|s| s.frame == frame)?;
                Some(r.hmd_from_body.inverse() * p.hmd_from_body * Point3::from(*tip))
            })
            .collect()
    };
    let diagnostics = capture
        .app
        .landmarks
        .iter()
        .zip(&capture.windows)
        .map(|(l, w)| {
            let tips = tips_of(w, &capture.true_tip);
            let refusal = capture_landmark(&tips, &capture_config())
                .err()
                .map(|e| e.to_string());
            (l.name.clone(), tips.len(), refusal)
        })
        .collect();
    let figures = |tip: Vector3<f64>| -> Result<Figures, RefusedRegistration> {
        let captures: Vec<Option<Point3<f64>>> = capture
            .windows
            .iter()
            .map(|w| {
                capture_landmark(&tips_of(w, &tip), &capture_config())
                    .ok()
                    .map(|c| c.position_mm)
            })
            .collect();
        // Registered: the registration list's divots that were captured (a divot whose pointer
        // or reference is not seen cannot be touched in the scene); every other divot is a
        // held-out target.
        let (mut order, mut rest): (Vec<usize>, Vec<usize>) = (Vec::new(), Vec::new());
        for (i, c) in captures.iter().enumerate() {
            if i < REGISTERED && c.is_some() {
                order.push(i);
            } else {
                rest.push(i);
            }
        }
        let registered = order.len();
        let refused = RefusedRegistration {
            refused_captures: REGISTERED.min(captures.len()) - registered,
        };
        if registered < 3 {
            return Err(refused);
        }
        order.extend(rest);
        let mut app = capture.app.clone();
        app.landmarks = order
            .iter()
            .filter_map(|&i| capture.app.landmarks.get(i).cloned())
            .collect();
        let captures: Vec<Option<Point3<f64>>> = order.iter().map(|&i| captures[i]).collect();
        let o = register(
            &app,
            &session,
            &captures,
            Estimators::Ours,
            registered,
            &surface,
        )
        .map_err(|_| refused)?;
        Ok(Figures {
            fre_mm: o.fre_mm,
            tre_mm: o.tre_mm,
            target_mm: o.trajectory_mm,
            registered,
        })
    };
    Ok(RegistrationOutcome {
        true_tip: figures(capture.true_tip),
        pivot_tip: figures(capture.true_tip + pivot_tip_error_mm),
        captures: diagnostics,
    })
}

/// Our capture check with its defaults, the sample minimum scaled to the frames rendered (10
/// of 30 Hz → 10 of the 60 a 2 s window holds, a sixth: 3 of 15).
pub fn capture_config() -> CaptureConfig {
    let d = CaptureConfig::default();
    let stream = (CAPTURE_S * FPS).max(1.0);
    let scaled = (d.min_samples as f64 * HOLD_FRAMES as f64 / stream).ceil() as usize;
    CaptureConfig {
        min_samples: scaled.max(3),
        ..d
    }
}

/// The landmark session under `errors` tracked as reported (no remedy): per-divot diagnostics
/// and figures with the true tip (`surgnav-systematic --landmarks-only`).
pub fn landmarks_as_reported(
    seed: u64,
    errors: HeadsetErrors,
) -> anyhow::Result<RegistrationOutcome> {
    let c = render_landmarks(seed, errors)?;
    let intrinsics = c.reported.intrinsics;
    let poses = c.reported.hmd_from_camera.clone();
    let bodies = c.app.bodies.clone();
    register_under(&c, &intrinsics, &poses, &bodies, &Vector3::zeros())
}
