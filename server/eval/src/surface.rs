//! Surface registration on the head phantom: the paper table's 6-point paired-point
//! registration, and the same registration refined by matching traced skin points to the skin
//! model with the 6 landmarks fitted together with them
//! (`surgnav_core::registration::surface::register_surface_with_landmarks`, as the session's
//! `compute_surface_registration` does), judged by the same truths. The phantom's skin is an
//! ellipsoid: smooth, so the surface alone fixes its turn about the long axis only weakly, and
//! the landmarks fix it.
//!
//! Frames. The 6-point row uses the landmark session of the registration experiment's trial
//! (same seed, same rendered frames, our tracker, our capture check, the true tip). The trace
//! is a second rendered session of the same repetition: the pointer's tip is placed on
//! `traced_points` skin vertices of the hemisphere that faces the headset, one rendered frame
//! each, with the image pinned to the first session's `reference_from_image` (so both sessions
//! see the same patient). The tip in the reference frame of each such frame is one traced
//! point, as the session's trace step takes it: no averaging, no stillness.
//!
//! Figures, as in the registration table: TRE = RMS error at the held-out divots (7–10, true
//! positions), trajectory = mean over the 10 planned trajectories of the target's error and of
//! the direction's angle.

use nalgebra::{Isometry3, Point3, Vector3};
use surgnav_config::Application;
use surgnav_core::registration::capture::capture_landmark;
use surgnav_core::registration::paired_point::{RegistrationConfig, register_paired_points};
use surgnav_core::registration::surface::{
    LandmarkPairs, SurfaceConfig, SurfaceMesh, register_surface_with_landmarks,
};

use crate::measure::parallel;
use crate::measure::{Tracking, body_index, observe};
use crate::params::EvalParams;
use crate::registration::{
    PointSet, Session, TrialInput, capture_config, landmark_scene_pinned, session, window_tips,
};
use crate::report::{Summary, Table, rms};
use crate::{EvalError, derive_seed};

/// Figures of one registration against the truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Figures {
    /// RMS at the held-out divots (mm).
    pub tre_mm: f64,
    /// Mean target error over the trajectories (mm).
    pub trajectory_mm: f64,
    /// Mean direction error over the trajectories (degrees).
    pub trajectory_deg: f64,
}

/// One repetition: the 6-point registration and its surface refinement.
#[derive(Debug, Clone)]
pub struct SurfaceTrial {
    /// `Err`: a capture was refused, or the registration failed.
    pub paired: Result<Figures, String>,
    /// `Err`: no start (paired failed), or the match was refused (its reason).
    pub surface: Result<SurfaceFigures, String>,
}

/// The surface row's figures with the fit's own report.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfaceFigures {
    pub figures: Figures,
    pub traced_points: usize,
    pub used_fraction: f64,
    pub rms_distance_mm: f64,
    pub conditioning: f64,
    /// 1σ motion along the weakest direction (mm).
    pub weak_motion_mm: f64,
    /// Where the traced points lie against the true skin (see [`TraceOffsets`]).
    pub offsets: TraceOffsets,
}

/// The traced points against the truth, in the image frame through the true
/// `reference_from_image`: how far the traced surface is displaced from the true one, and by
/// what (the simulated tip itself, or the tracking of pointer and reference).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TraceOffsets {
    /// Mean signed distance of the measured traced points to the true skin, outward positive
    /// (mm).
    pub measured_normal_mean_mm: f64,
    /// Standard deviation of that signed distance (mm).
    pub measured_normal_sd_mm: f64,
    /// Mean signed distance of the simulated (true) tip to the true skin (mm): zero when the
    /// simulation puts the tip on the skin.
    pub true_tip_normal_mean_mm: f64,
    /// Length of the mean error vector measured − true tip (mm): an error common to every
    /// traced point.
    pub common_error_mm: f64,
    /// RMS of the error measured − true tip (mm).
    pub rms_error_mm: f64,
    /// Length of the mean error vector capture − true landmark of the 6 landmark captures (mm).
    pub landmark_common_error_mm: f64,
}

/// The figures of `estimate` (image → reference) against `truth`.
pub fn figures(app: &Application, truth: &Isometry3<f64>, estimate: &Isometry3<f64>) -> Figures {
    let n = PointSet::Six.count();
    let deviation = |p: &Point3<f64>| (estimate * p - truth * p).norm();
    let held_out: Vec<f64> = app
        .landmarks
        .iter()
        .skip(n)
        .map(|l| deviation(&l.position_mm))
        .collect();
    let mut mm = Vec::new();
    let mut deg = Vec::new();
    for tr in &app.trajectories {
        mm.push(deviation(&tr.exit_mm));
        let d_est = estimate * (tr.exit_mm - tr.entry_mm);
        let d_true = truth * (tr.exit_mm - tr.entry_mm);
        deg.push(d_est.angle(&d_true).to_degrees());
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    Figures {
        tre_mm: rms(&held_out),
        trajectory_mm: mean(&mm),
        trajectory_deg: mean(&deg),
    }
}

/// About `count` skin vertices (image frame) on the hemisphere that faces the headset
/// (`hmd_from_image`: the headset at the world's origin), spread by taking every k-th.
pub fn traced_vertices(
    app: &Application,
    hmd_from_image: &Isometry3<f64>,
    count: usize,
) -> Vec<Point3<f64>> {
    let Some(model) = app.models.first() else {
        return Vec::new();
    };
    let v = &model.mesh.positions_mm;
    let Some(centroid) = surgnav_core::geometry::centroid(v) else {
        return Vec::new();
    };
    let headset_in_image = hmd_from_image.inverse() * Point3::origin();
    let toward: Vector3<f64> = (headset_in_image - centroid).normalize();
    let facing: Vec<Point3<f64>> = v
        .iter()
        .filter(|p| {
            let d = *p - centroid;
            d.norm() > 1e-9 && d.normalize().dot(&toward) > 0.3
        })
        .copied()
        .collect();
    let step = (facing.len() / count.max(1)).max(1);
    facing.into_iter().step_by(step).take(count).collect()
}

/// Runs one repetition with `traced_points` traced skin points.
pub fn run_surface_trial(
    input: &TrialInput,
    params: &EvalParams,
    repetition: usize,
    traced_points: usize,
) -> Result<SurfaceTrial, EvalError> {
    // The registration experiment's seed: the same landmark session, frame for frame.
    let seed = derive_seed(params.seed, &[0x4E6, repetition as u64]);
    let s: Session = session(input, params, seed)?;
    let app = &input.app;
    let pointer = body_index(app, &input.pointer)?;
    let reference = body_index(app, &input.reference)?;
    let t = Tracking::Ours;
    let truth = s.true_reference_from_image;
    let capture = capture_config(params);

    let n = PointSet::Six.count();
    let mut model = Vec::new();
    let mut patient = Vec::new();
    let mut refused = None;
    for (l, (_, w)) in app.landmarks.iter().zip(&s.windows).take(n) {
        let tips = window_tips(&s, w, t, pointer, reference, &s.true_tip);
        match capture_landmark(&tips, &capture) {
            Ok(c) => {
                model.push(l.position_mm);
                patient.push(c.position_mm);
            }
            Err(e) => {
                refused.get_or_insert(format!("capture of {} refused: {e}", l.name));
            }
        }
    }
    let paired = match refused {
        Some(why) => Err(why),
        None => register_paired_points(&model, &patient, &RegistrationConfig::default())
            .map(|r| (r.reference_from_image, r.estimated_fle_mm))
            .map_err(|e| e.to_string()),
    };
    let paired_figures = paired
        .as_ref()
        .map(|(e, _)| figures(app, &truth, e))
        .map_err(String::clone);

    let landmark_errors: Vec<Vector3<f64>> = model
        .iter()
        .zip(&patient)
        .map(|(m, c)| c - truth * m)
        .collect();
    let landmark_common_error_mm = mean_vector(&landmark_errors).norm();
    let surface = match &paired {
        Err(e) => Err(format!("no start: {e}")),
        Ok((start, fle_mm)) => {
            let landmarks = LandmarkPairs {
                image_mm: &model,
                reference_mm: &patient,
                sigma_mm: surgnav_engine::session::landmark_sigma_mm(*fle_mm),
            };
            trace_and_match(input, params, seed, &truth, start, landmarks, traced_points).map(
                |mut f| {
                    f.offsets.landmark_common_error_mm = landmark_common_error_mm;
                    f
                },
            )
        }
    };
    Ok(SurfaceTrial {
        paired: paired_figures,
        surface,
    })
}

fn trace_and_match(
    input: &TrialInput,
    params: &EvalParams,
    seed: u64,
    truth: &Isometry3<f64>,
    start: &Isometry3<f64>,
    landmarks: LandmarkPairs<'_>,
    traced_points: usize,
) -> Result<SurfaceFigures, String> {
    let app = &input.app;
    // The trace's session: its "landmarks" are the skin vertices, one frame each. The image
    // is pinned to the reference, so with the same seed (the same static bodies) it lies
    // where it lay in the landmark session.
    let first =
        landmark_scene_pinned(input, params, seed, Some(*truth)).map_err(|e| e.to_string())?;
    let hmd_from_image = first.true_hmd_from_image;
    drop(first);
    let vertices = traced_vertices(app, &hmd_from_image, traced_points);
    let mut trace_app = app.clone();
    trace_app.landmarks = vertices
        .iter()
        .enumerate()
        .map(|(i, p)| surgnav_config::Landmark {
            name: format!("skin_{i}"),
            position_mm: *p,
            register: true,
        })
        .collect();
    let trace_input = TrialInput {
        app: trace_app,
        ..input.clone()
    };
    let mut trace_params = params.clone();
    trace_params.landmark_s = 1.0 / params.landmark_fps;
    let scene = landmark_scene_pinned(&trace_input, &trace_params, seed, Some(*truth))
        .map_err(|e| e.to_string())?;
    let frames: Vec<usize> = scene
        .windows
        .iter()
        .filter_map(|(_, f)| f.first().copied())
        .collect();
    let observations = observe(
        &scene.sim,
        &trace_input.app,
        &frames,
        &trace_params,
        &[Tracking::Ours],
    )
    .map_err(|e| e.to_string())?;
    let pointer = body_index(&trace_input.app, &input.pointer).map_err(|e| e.to_string())?;
    let reference = body_index(&trace_input.app, &input.reference).map_err(|e| e.to_string())?;
    let tip = Point3::from(scene.true_tip);
    // (measured, true) tip in the reference frame, for every frame where both bodies were seen.
    let pairs: Vec<(Point3<f64>, Point3<f64>)> = observations
        .iter()
        .filter_map(|o| {
            let measured = o.relative(Tracking::Ours, reference, pointer)? * tip;
            let true_reference = o.true_pose(&input.reference)?;
            let true_pointer = o.true_pose(&input.pointer)?;
            Some((measured, true_reference.inverse() * true_pointer * tip))
        })
        .collect();
    let traced: Vec<Point3<f64>> = pairs.iter().map(|(m, _)| *m).collect();
    let skin = app.models.first().ok_or("no skin model")?;
    let mesh = SurfaceMesh::new(&skin.mesh.positions_mm, &skin.mesh.triangles)
        .map_err(|e| e.to_string())?;
    let offsets = trace_offsets(&mesh, &skin.mesh.positions_mm, truth, &pairs);
    let fit = register_surface_with_landmarks(
        &mesh,
        &traced,
        start,
        Some(landmarks),
        &SurfaceConfig::default(),
    )
    .map_err(|e| e.to_string())?;
    Ok(SurfaceFigures {
        figures: figures(app, truth, &fit.reference_from_image),
        traced_points: traced.len(),
        used_fraction: fit.used_fraction,
        rms_distance_mm: fit.rms_distance_mm,
        conditioning: fit.conditioning.conditioning,
        weak_motion_mm: fit.conditioning.weak_motion_mm,
        offsets,
    })
}

/// Signed distance of `point_in_image_mm` to the mesh, outward (away from the mesh's
/// centroid) positive.
fn signed_distance_mm(
    mesh: &SurfaceMesh,
    centroid: &Point3<f64>,
    point_in_image_mm: &Point3<f64>,
) -> Option<f64> {
    let c = mesh.closest_point(point_in_image_mm)?;
    let outward = if (c.point_mm - centroid).dot(&c.normal) >= 0.0 {
        c.normal
    } else {
        -c.normal
    };
    Some((point_in_image_mm - c.point_mm).dot(&outward))
}

/// [`TraceOffsets`] of `(measured, true)` tips in the reference frame; the landmark figure is
/// filled by the caller.
fn trace_offsets(
    mesh: &SurfaceMesh,
    skin_mm: &[Point3<f64>],
    reference_from_image: &Isometry3<f64>,
    pairs: &[(Point3<f64>, Point3<f64>)],
) -> TraceOffsets {
    let centroid = surgnav_core::geometry::centroid(skin_mm).unwrap_or_else(Point3::origin);
    let image = |p: &Point3<f64>| reference_from_image.inverse_transform_point(p);
    let measured: Vec<f64> = pairs
        .iter()
        .filter_map(|(m, _)| signed_distance_mm(mesh, &centroid, &image(m)))
        .collect();
    let true_tip: Vec<f64> = pairs
        .iter()
        .filter_map(|(_, t)| signed_distance_mm(mesh, &centroid, &image(t)))
        .collect();
    let errors: Vec<Vector3<f64>> = pairs.iter().map(|(m, t)| m - t).collect();
    let (mean, sd) = mean_sd(&measured);
    TraceOffsets {
        measured_normal_mean_mm: mean,
        measured_normal_sd_mm: sd,
        true_tip_normal_mean_mm: mean_sd(&true_tip).0,
        common_error_mm: mean_vector(&errors).norm(),
        rms_error_mm: rms(&errors.iter().map(Vector3::norm).collect::<Vec<_>>()),
        landmark_common_error_mm: f64::NAN,
    }
}

fn mean_sd(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    (mean, var.sqrt())
}

fn mean_vector(v: &[Vector3<f64>]) -> Vector3<f64> {
    v.iter().sum::<Vector3<f64>>() / v.len().max(1) as f64
}

/// The head example's input for the surface study (our tracker only).
pub fn surface_input() -> Result<TrialInput, EvalError> {
    Ok(TrialInput {
        app: crate::registration::head_app()?,
        pointer: crate::registration::POINTER.into(),
        reference: crate::registration::REFERENCE.into(),
        headset: crate::scenes::Headset::Hl2,
        pivot_tip_error: [None; 3],
        trackings: vec![Tracking::Ours],
        surface_points: Vec::new(),
    })
}

/// Runs `params.repetitions` repetitions and lays out the table: the 6-point row and the
/// surface row, over the repetitions where each succeeded.
pub fn surface_table(params: &EvalParams, traced_points: usize) -> Result<Table, EvalError> {
    let input = surface_input()?;
    let trials = parallel(params.repetitions, params.threads, |r| {
        let t0 = std::time::Instant::now();
        let trial = run_surface_trial(&input, params, r, traced_points);
        eprintln!(
            "[surgnav-eval] surface repetition {} in {:.1} s",
            r + 1,
            t0.elapsed().as_secs_f64()
        );
        trial
    });
    let trials: Vec<SurfaceTrial> = trials.into_iter().collect::<Result<_, _>>()?;
    let mut table = Table::new(
        "registration_surface",
        "Surface registration, head phantom: 6-point paired-point and the same refined by the traced skin (true tip, our tracker, default headset error model)",
        &[
            "registration",
            "n",
            "TRE held-out divots (mm)",
            "trajectory target (mm)",
            "trajectory angle (°)",
            "surface RMS (mm)",
            "points used",
            "weakest motion 1σ (mm)",
            "refused",
        ],
    );
    let paired: Vec<Figures> = trials
        .iter()
        .filter_map(|t| t.paired.clone().ok())
        .collect();
    let surface: Vec<SurfaceFigures> = trials
        .iter()
        .filter_map(|t| t.surface.as_ref().ok().copied())
        .collect();
    let cells = |f: &[Figures]| {
        [
            Summary::of(&f.iter().map(|x| x.tre_mm).collect::<Vec<_>>()).cell(3),
            Summary::of(&f.iter().map(|x| x.trajectory_mm).collect::<Vec<_>>()).cell(3),
            Summary::of(&f.iter().map(|x| x.trajectory_deg).collect::<Vec<_>>()).cell(3),
        ]
    };
    let [a, b, c] = cells(&paired);
    table.push(vec![
        "paired-point, 6 landmarks".into(),
        paired.len().to_string(),
        a,
        b,
        c,
        "–".into(),
        "–".into(),
        "–".into(),
        format!("{}/{}", trials.len() - paired.len(), trials.len()),
    ]);
    let figures: Vec<Figures> = surface.iter().map(|s| s.figures).collect();
    let [a, b, c] = cells(&figures);
    let traced = surface.first().map_or(traced_points, |s| s.traced_points);
    table.push(vec![
        format!("paired-point 6 + surface ({traced} traced), fitted together"),
        surface.len().to_string(),
        a,
        b,
        c,
        Summary::of(
            &surface
                .iter()
                .map(|s| s.rms_distance_mm)
                .collect::<Vec<_>>(),
        )
        .cell(3),
        Summary::of(&surface.iter().map(|s| s.used_fraction).collect::<Vec<_>>()).cell(3),
        Summary::of(&surface.iter().map(|s| s.weak_motion_mm).collect::<Vec<_>>()).cell(3),
        format!("{}/{}", trials.len() - surface.len(), trials.len()),
    ]);
    if !surface.is_empty() {
        let summary = |f: &dyn Fn(&TraceOffsets) -> f64| {
            Summary::of(&surface.iter().map(|s| f(&s.offsets)).collect::<Vec<_>>()).cell(3)
        };
        table.note(format!(
            "traced points against the true skin (mm, mean (sd) over repetitions): signed distance of the measured points {} (its sd within a trace {}), of the simulated tip {}; error measured − true tip: common to the trace {}, RMS {}; common error of the 6 landmark captures {}",
            summary(&|o| o.measured_normal_mean_mm),
            summary(&|o| o.measured_normal_sd_mm),
            summary(&|o| o.true_tip_normal_mean_mm),
            summary(&|o| o.common_error_mm),
            summary(&|o| o.rms_error_mm),
            summary(&|o| o.landmark_common_error_mm),
        ));
    }
    for (r, t) in trials.iter().enumerate() {
        if let Err(e) = &t.paired {
            table.note(format!("repetition {}: 6-point: {e}", r + 1));
        } else if let Err(e) = &t.surface {
            table.note(format!("repetition {}: surface: {e}", r + 1));
        }
    }
    // The pairs where both rows succeeded, for a like-for-like ratio.
    let pairs: Vec<(f64, f64)> = trials
        .iter()
        .filter_map(|t| {
            Some((
                t.paired.clone().ok()?.tre_mm,
                t.surface.as_ref().ok()?.figures.tre_mm,
            ))
        })
        .collect();
    if !pairs.is_empty() {
        let mean =
            |f: &dyn Fn(&(f64, f64)) -> f64| pairs.iter().map(f).sum::<f64>() / pairs.len() as f64;
        table.note(format!(
            "same repetitions ({}): TRE 6-point {:.3} mm, with surface {:.3} mm (ratio {:.2})",
            pairs.len(),
            mean(&|p| p.0),
            mean(&|p| p.1),
            mean(&|p| p.1) / mean(&|p| p.0)
        ));
    }
    Ok(table)
}
