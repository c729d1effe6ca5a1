//! The systematic-error measurements on the [`super::bench`]: each systematic error alone on
//! the published pivot set-up (the reproduction), then the combined error model with and
//! without each remedy.
//!
//! Tip error of a pivot calibration is `|tip_offset − true tip|` in the pointer's frame, with
//! surgnav's tracker (`surgnav_vision::Tracker`) and surgnav's pivot solver
//! (`surgnav_core::calibration::pivot`), not the published method's.

use nalgebra::Vector3;
use surgnav_core::calibration::pivot::{PivotCalibration, PivotConfig, calibrate_pivot};
use surgnav_sim::{HeadsetErrors, SimFrame};

use super::bench::{self, Activity, POINTER, TIP_IN_POINTER_MM};

/// Frames of the pivot capture (the published set-up: 120 frames).
pub const PIVOT_FRAMES: usize = 120;

/// The four headset errors studied, one at a time: intrinsics, print scale, pose jitter, time
/// offset.
pub fn intrinsics_error() -> HeadsetErrors {
    HeadsetErrors {
        focal_error_pct: 1.5,
        principal_point_error_px: [5.0, 5.0],
        ..HeadsetErrors::default()
    }
}
pub fn print_scale_error() -> HeadsetErrors {
    HeadsetErrors {
        print_scale: 1.01,
        ..HeadsetErrors::default()
    }
}
pub fn jitter_error() -> HeadsetErrors {
    HeadsetErrors {
        slam_jitter_mm: 0.5,
        slam_jitter_deg: 0.1,
        ..HeadsetErrors::default()
    }
}
pub fn time_offset_error() -> HeadsetErrors {
    HeadsetErrors {
        time_offset_ms: 20.0,
        ..HeadsetErrors::default()
    }
}
/// All four together (the combined error model).
pub fn combined_error() -> HeadsetErrors {
    HeadsetErrors {
        focal_error_pct: 1.5,
        principal_point_error_px: [5.0, 5.0],
        print_scale: 1.01,
        slam_jitter_mm: 0.5,
        slam_jitter_deg: 0.1,
        time_offset_ms: 20.0,
        ..HeadsetErrors::default()
    }
}

/// One pivot result.
#[derive(Debug, Clone)]
pub struct PivotOutcome {
    pub label: String,
    pub tip_error_mm: f64,
    pub rms_residual_mm: f64,
    pub frames_used: usize,
}

/// Tip error of a pivot calibration against the true tip.
pub fn tip_error_mm(calibration: &PivotCalibration) -> f64 {
    (calibration.tip_offset_mm - Vector3::from(TIP_IN_POINTER_MM)).norm()
}

/// Pivot-calibrates the pointer from frames tracked under `errors` (reported intrinsics and
/// poses from `errors`; `frames` must have been rendered with `errors.print_scale`).
pub fn pivot_under(
    label: &str,
    frames: &[SimFrame],
    seed: u64,
    errors: HeadsetErrors,
) -> anyhow::Result<PivotOutcome> {
    let reported = bench::reported(Activity::Pivot, seed, frames.len(), errors)?;
    let tracked = bench::track(
        frames,
        &reported.intrinsics,
        &reported.hmd_from_camera,
        &bench::configured_bodies(),
    )?;
    pivot_outcome(label, &bench::hmd_from(&tracked, POINTER))
}

/// Pivot calibration of world poses, summarised.
pub fn pivot_outcome(
    label: &str,
    hmd_from_pointer: &[nalgebra::Isometry3<f64>],
) -> anyhow::Result<PivotOutcome> {
    let config = PivotConfig {
        // The pose jitter inflates the residual beyond the default 1 mm slide check.
        max_rms_residual_mm: 5.0,
        ..PivotConfig::default()
    };
    let calibration = calibrate_pivot(hmd_from_pointer, &config)
        .map_err(|e| anyhow::anyhow!("{label}: pivot calibration refused: {e}"))?;
    Ok(PivotOutcome {
        label: label.into(),
        tip_error_mm: tip_error_mm(&calibration),
        rms_residual_mm: calibration.rms_residual_mm,
        frames_used: calibration.samples_used,
    })
}

/// Each error alone, with ideal frames otherwise (the reproduction).
pub fn reproduce(seed: u64, frames: usize) -> anyhow::Result<Vec<PivotOutcome>> {
    let ideal_sim = bench::simulator(Activity::Pivot, seed, frames, HeadsetErrors::default())?;
    let ideal = bench::render(&ideal_sim);
    let scaled_sim = bench::simulator(Activity::Pivot, seed, frames, print_scale_error())?;
    let scaled = bench::render(&scaled_sim);
    Ok(vec![
        pivot_under("ideal", &ideal, seed, HeadsetErrors::default())?,
        pivot_under(
            "intrinsics +1.5 % focal, +5 px principal point",
            &ideal,
            seed,
            intrinsics_error(),
        )?,
        pivot_under(
            "marker printed 1 % large",
            &scaled,
            seed,
            print_scale_error(),
        )?,
        pivot_under("pose jitter 0.5 mm / 0.1°", &ideal, seed, jitter_error())?,
        pivot_under(
            "frame-to-pose offset 20 ms",
            &ideal,
            seed,
            time_offset_error(),
        )?,
        pivot_under("all four together", &scaled, seed, combined_error())?,
    ])
}

/// Frames of the survey capture (the head looks about while the static reference is in view):
/// the time-offset and print-scale estimates. 30 s at 30 Hz: the pose jitter (≈1 mm per frame
/// at the reference) against ≈20 mm/s of head-induced motion needs that many for ±1 ms.
pub const SURVEY_FRAMES: usize = 900;
/// Frames of each divot touch (2 s).
pub const TOUCH_FRAMES: usize = 60;
/// Views of the ChArUco board.
pub const BOARD_VIEWS: usize = 20;

/// The calibration board: 9x6 squares of 30 mm, 22.5 mm markers, DICT_4X4_50 (ids 0..27; the
/// scene's markers use other dictionaries' ids only when the board is out of view).
pub fn board_spec() -> surgnav_sim::board::CharucoBoardSpec {
    surgnav_sim::board::CharucoBoardSpec {
        squares_x: 9,
        squares_y: 6,
        square_mm: 30.0,
        marker_mm: 22.5,
        family: surgnav_config::MarkerFamily::Aruco { bits: 4, count: 50 },
    }
}

/// Which remedies a condition applies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Remedies {
    pub intrinsics: bool,
    pub print_scale: bool,
    pub time_offset: bool,
    /// Not one of the three remedies: the pivot solved on the pointer's pose relative to the
    /// static reference seen in the same frame (`reference_from_pointer`), so that the head
    /// pose — its jitter and its time offset — drops out; frames without the reference are
    /// left out.
    pub relative_pivot: bool,
}

impl Remedies {
    pub const NONE: Self = Self {
        intrinsics: false,
        print_scale: false,
        time_offset: false,
        relative_pivot: false,
    };
    /// The three remedies: estimated intrinsics, print scale and time offset.
    pub const ALL: Self = Self {
        intrinsics: true,
        print_scale: true,
        time_offset: true,
        relative_pivot: false,
    };
    /// The three and the reference-relative pivot.
    pub const ALL_RELATIVE: Self = Self {
        relative_pivot: true,
        ..Self::ALL
    };
    pub fn label(&self) -> String {
        let mut parts = Vec::new();
        if self.intrinsics {
            parts.push("intrinsics");
        }
        if self.print_scale {
            parts.push("print scale");
        }
        if self.time_offset {
            parts.push("time offset");
        }
        if self.relative_pivot {
            parts.push("reference-relative pivot");
        }
        if parts.is_empty() {
            "no remedy".into()
        } else {
            parts.join(" + ")
        }
    }
}

/// The estimates of one condition, with the truth to compare.
#[derive(Debug, Clone)]
pub struct Estimates {
    pub camera: Option<surgnav_vision::camera_calibration::CameraCalibration>,
    pub print_scale: Option<surgnav_core::systematic::print_scale::PrintScaleEstimate>,
    pub time_offset: Option<surgnav_core::systematic::time_offset::TimeOffsetEstimate>,
}

/// One row of the with/without table.
#[derive(Debug, Clone)]
pub struct ConditionOutcome {
    pub remedies: Remedies,
    pub pivot: PivotOutcome,
    /// Tip error of the calibrator-style calibration (tip resting in divot A), mm.
    pub calibrator_tip_error_mm: f64,
    /// Verification at divot B with the pivot-calibrated tip: distance of the measured tip from
    /// the divot in the reference's frame, mm.
    pub pointing_error_mm: f64,
    /// Registration of the head phantom (landmark session).
    pub registration: super::landmarks::RegistrationOutcome,
}

/// The renders of the measurement, all under one error model.
pub struct Captures {
    pub errors: HeadsetErrors,
    pub seed: u64,
    pub board: Vec<surgnav_sim::board::BoardView>,
    pub survey: Vec<SimFrame>,
    pub pivot: Vec<SimFrame>,
    /// The two divot touches (A, B); empty when only the pivot was rendered.
    pub touch: Vec<Vec<SimFrame>>,
    /// The landmark session; `None` when only the pivot was rendered.
    pub landmarks: Option<super::landmarks::LandmarkCapture>,
}

/// Renders every capture under `errors`.
pub fn render_captures(
    seed: u64,
    errors: HeadsetErrors,
    survey_frames: usize,
    pivot_frames: usize,
) -> anyhow::Result<Captures> {
    render(seed, errors, survey_frames, pivot_frames, false)
}

/// Renders what the pivot table needs under `errors`: the board views and the survey (the
/// remedies' estimates) and the pivot; no divot touches, no landmark session.
pub fn render_pivot_captures(
    seed: u64,
    errors: HeadsetErrors,
    survey_frames: usize,
    pivot_frames: usize,
) -> anyhow::Result<Captures> {
    render(seed, errors, survey_frames, pivot_frames, true)
}

fn render(
    seed: u64,
    errors: HeadsetErrors,
    survey_frames: usize,
    pivot_frames: usize,
    pivot_only: bool,
) -> anyhow::Result<Captures> {
    let spec = board_spec();
    let renderer = surgnav_sim::board::BoardRenderer::new(spec)?;
    let k = bench::true_intrinsics();
    let board = surgnav_sim::board::calibration_poses(&spec, &k, 550.0, 30.0, BOARD_VIEWS)
        .iter()
        .enumerate()
        .map(|(i, pose)| {
            renderer.render(
                &k,
                pose,
                &surgnav_sim::board::BoardRenderSettings {
                    supersample: 3,
                    noise_sigma: 1.0,
                    bow_mm: 0.0,
                    seed,
                },
                i,
            )
        })
        .collect();
    let frames = |activity, n| -> anyhow::Result<Vec<SimFrame>> {
        Ok(bench::render(&bench::simulator(
            activity,
            seed,
            n,
            errors.clone(),
        )?))
    };
    Ok(Captures {
        errors: errors.clone(),
        seed,
        board,
        survey: frames(Activity::Survey, survey_frames)?,
        pivot: frames(Activity::Pivot, pivot_frames)?,
        touch: if pivot_only {
            Vec::new()
        } else {
            vec![
                frames(Activity::TouchDivot(0), TOUCH_FRAMES)?,
                frames(Activity::TouchDivot(1), TOUCH_FRAMES)?,
            ]
        },
        landmarks: if pivot_only {
            None
        } else {
            Some(super::landmarks::render_landmarks(seed, errors.clone())?)
        },
    })
}

fn reported_of(c: &Captures, activity: Activity, n: usize) -> anyhow::Result<bench::Reported> {
    Ok(bench::reported(activity, c.seed, n, c.errors.clone())?)
}

/// Headset camera calibration from the board views (the headset reports its intrinsics with
/// the error model's error).
pub fn calibrate_camera(
    c: &Captures,
) -> anyhow::Result<surgnav_vision::camera_calibration::CameraCalibration> {
    use surgnav_vision::camera_calibration::{
        CharucoBoardConfig, CharucoDetector, CollectorConfig, ViewCollector,
    };
    let s = board_spec();
    let config = CharucoBoardConfig {
        squares_x: s.squares_x,
        squares_y: s.squares_y,
        square_mm: s.square_mm,
        marker_mm: s.marker_mm,
        family: s.family,
    };
    let reported = surgnav_sim::reported_intrinsics(&bench::true_intrinsics(), &c.errors)?;
    let detector = CharucoDetector::new(config)?;
    let mut collector = ViewCollector::new(config, reported, CollectorConfig::default());
    for v in &c.board {
        let view = surgnav_vision::GrayImageView::new(
            v.image.width,
            v.image.height,
            v.image.width as usize,
            &v.image.data,
        )?;
        // A refused view (too similar, too few corners) is the collector's business.
        let _ = detector.detect(&view).and_then(|d| collector.offer(d));
    }
    Ok(collector.calibrate()?)
}

/// Per-marker centres of the reference in each survey frame (print-scale estimate).
pub fn estimate_print_scale(
    c: &Captures,
    intrinsics: &surgnav_core::camera::Intrinsics,
) -> anyhow::Result<surgnav_core::systematic::print_scale::PrintScaleEstimate> {
    use surgnav_core::systematic::print_scale::{MarkerCentre, PrintScaleConfig, scale_from_body};
    let reported = reported_of(c, Activity::Survey, c.survey.len())?;
    let configured = bench::configured_bodies();
    let reference = configured
        .iter()
        .find(|b| b.name == bench::REFERENCE)
        .ok_or_else(|| anyhow::anyhow!("no reference body"))?;
    let split = bench::split_bodies(std::slice::from_ref(reference));
    let tracked = bench::track(&c.survey, intrinsics, &reported.hmd_from_camera, &split)?;
    let mut per_frame: std::collections::BTreeMap<usize, Vec<MarkerCentre>> = Default::default();
    for m in &reference.markers {
        let name = format!("{}/{}", reference.name, m.marker.name);
        for s in tracked.get(&name).into_iter().flatten() {
            per_frame.entry(s.frame).or_default().push(MarkerCentre {
                marker: m.marker.name.clone(),
                configured_in_body_mm: m.body_from_marker * nalgebra::Point3::origin(),
                measured_in_camera_mm: s.camera_from_body * nalgebra::Point3::origin(),
            });
        }
    }
    let frames: Vec<Vec<MarkerCentre>> = per_frame.into_values().collect();
    Ok(scale_from_body(
        bench::REFERENCE,
        &frames,
        &PrintScaleConfig::default(),
    )?)
}

/// Time offset from the survey: the static reference's world pose against head motion.
pub fn estimate_time_offset(
    c: &Captures,
    intrinsics: &surgnav_core::camera::Intrinsics,
    bodies: &[surgnav_config::RigidBody],
) -> anyhow::Result<surgnav_core::systematic::time_offset::TimeOffsetEstimate> {
    use surgnav_core::systematic::time_offset::StaticBodySample;
    let reported = reported_of(c, Activity::Survey, c.survey.len())?;
    let tracked = bench::track(&c.survey, intrinsics, &reported.hmd_from_camera, bodies)?;
    let samples: Vec<StaticBodySample> = tracked
        .get(bench::REFERENCE)
        .into_iter()
        .flatten()
        .map(|s| StaticBodySample {
            capture_time_ns: s.capture_time_ns,
            camera_from_body: s.camera_from_body,
        })
        .collect();
    let stream = stream_of(&reported)?;
    Ok(surgnav_core::systematic::time_offset::estimate_time_offset(
        &samples,
        &stream,
        &bench_offset_config(),
    )?)
}

fn stream_of(
    r: &bench::Reported,
) -> anyhow::Result<surgnav_core::systematic::pose_stream::PoseStream> {
    let samples: Vec<_> = r
        .capture_time_ns
        .iter()
        .copied()
        .zip(r.hmd_from_camera.iter().copied())
        .collect();
    // Queries reach 100 ms past either end, holding the end pose (first and last frames).
    Ok(surgnav_core::systematic::pose_stream::PoseStream::from_samples(&samples, 100_000_000)?)
}

/// Head poses of a capture with the offset compensated (or as reported), read smoothed (one
/// sample spacing) when `smoothing`.
pub fn head_poses(
    r: &bench::Reported,
    offset: Option<&surgnav_core::systematic::time_offset::TimeOffsetEstimate>,
    smoothing: bool,
) -> anyhow::Result<Vec<nalgebra::Isometry3<f64>>> {
    if offset.is_none() && !smoothing {
        return Ok(r.hmd_from_camera.clone());
    }
    let stream = stream_of(r)?;
    let c = offset.map_or(
        surgnav_core::systematic::pose_stream::TimeOffsetCompensation::NONE,
        |o| o.compensation(),
    );
    let sigma_ns = if smoothing {
        stream.median_spacing_ns().unwrap_or(0) as f64
    } else {
        0.0
    };
    r.capture_time_ns
        .iter()
        .map(|&t| Ok(stream.smoothed(t - c.offset_ns, sigma_ns)?))
        .collect()
}

/// Estimates every remedy's quantity once, each in the order the wearer would run them
/// (camera first, then print scale with the calibrated camera, then the time offset with both).
pub fn estimate_all(c: &Captures) -> anyhow::Result<Estimates> {
    let camera = calibrate_camera(c)?;
    let print_scale = estimate_print_scale(c, &camera.intrinsics)?;
    let bodies = bench::scaled_bodies(&bench::configured_bodies(), print_scale.scale);
    let time_offset = estimate_time_offset(c, &camera.intrinsics, &bodies)?;
    Ok(Estimates {
        camera: Some(camera),
        print_scale: Some(print_scale),
        time_offset: Some(time_offset),
    })
}

/// What a condition tracks with: the intrinsics, the print scale (and the bodies scaled by
/// it) and the time offset its remedies give.
pub struct Setup {
    pub intrinsics: surgnav_core::camera::Intrinsics,
    pub scale: Option<surgnav_core::systematic::print_scale::PrintScaleEstimate>,
    pub bodies: Vec<surgnav_config::RigidBody>,
    pub offset: Option<surgnav_core::systematic::time_offset::TimeOffsetEstimate>,
}

/// See [`Setup`]: each remedy alone is estimated with what that condition has (the others'
/// defaults); with all, in the wearer's order.
pub fn setup(c: &Captures, remedies: Remedies, all: &Estimates) -> anyhow::Result<Setup> {
    let reported_k = surgnav_sim::reported_intrinsics(&bench::true_intrinsics(), &c.errors)?;
    // Each remedy alone is estimated with what that condition has (the others' defaults).
    let intrinsics = if remedies.intrinsics {
        all.camera
            .as_ref()
            .map(|cam| cam.intrinsics)
            .unwrap_or(reported_k)
    } else {
        reported_k
    };
    let scale = if remedies.print_scale {
        Some(if remedies.intrinsics {
            all.print_scale
                .clone()
                .ok_or_else(|| anyhow::anyhow!("no print-scale estimate"))?
        } else {
            estimate_print_scale(c, &intrinsics)?
        })
    } else {
        None
    };
    let bodies = match &scale {
        Some(s) => bench::scaled_bodies(&bench::configured_bodies(), s.scale),
        None => bench::configured_bodies(),
    };
    let offset = if remedies.time_offset {
        Some(if remedies.intrinsics && remedies.print_scale {
            all.time_offset
                .ok_or_else(|| anyhow::anyhow!("no time-offset estimate"))?
        } else {
            estimate_time_offset(c, &intrinsics, &bodies)?
        })
    } else {
        None
    };
    Ok(Setup {
        intrinsics,
        scale,
        bodies,
        offset,
    })
}

/// The pivot capture tracked under a condition.
pub fn tracked_pivot(c: &Captures, setup: &Setup) -> anyhow::Result<bench::Tracked> {
    let r = reported_of(c, Activity::Pivot, c.pivot.len())?;
    bench::track(
        &c.pivot,
        &setup.intrinsics,
        &head_poses(&r, setup.offset.as_ref(), false)?,
        &setup.bodies,
    )
}

/// One row of the live pivot table: the session's pivot step on a condition's frames, with the
/// reference left out (world) and given (reference-relative).
#[derive(Debug, Clone)]
pub struct LivePivotRow {
    pub remedies: Remedies,
    pub world: Result<super::live_pivot::LivePivot, String>,
    pub relative: Result<super::live_pivot::LivePivot, String>,
}

/// The live pivot of one condition; see [`LivePivotRow`].
pub fn live_pivot_condition(
    c: &Captures,
    remedies: Remedies,
    all: &Estimates,
) -> anyhow::Result<LivePivotRow> {
    let setup = setup(c, remedies, all)?;
    let tracked = tracked_pivot(c, &setup)?;
    Ok(LivePivotRow {
        remedies,
        world: super::live_pivot::live_pivot(&tracked, false).map_err(|e| e.to_string()),
        relative: super::live_pivot::live_pivot(&tracked, true).map_err(|e| e.to_string()),
    })
}

/// The measurement of one condition on the shared captures (renders of
/// [`render_captures`]).
pub fn run_condition(
    c: &Captures,
    remedies: Remedies,
    all: &Estimates,
) -> anyhow::Result<(ConditionOutcome, Estimates)> {
    let (Some(landmarks), 2) = (c.landmarks.as_ref(), c.touch.len()) else {
        anyhow::bail!("the captures hold only the pivot (render_pivot_captures)");
    };
    let Setup {
        intrinsics,
        scale,
        bodies,
        offset,
    } = setup(c, remedies, all)?;

    // Pivot: the live session's step, relative to the reference when `relative_pivot` (and the
    // reference is seen with the pointer in enough frames), else in the world.
    let tracked = tracked_pivot(
        c,
        &Setup {
            intrinsics,
            scale: scale.clone(),
            bodies: bodies.clone(),
            offset,
        },
    )?;
    let live = super::live_pivot::live_pivot(&tracked, remedies.relative_pivot)
        .map_err(|e| anyhow::anyhow!("{}: {e}", remedies.label()))?;
    let pivot = PivotOutcome {
        label: remedies.label(),
        tip_error_mm: live.tip_error_mm,
        rms_residual_mm: live.rms_residual_mm,
        frames_used: live.samples_used as usize,
    };
    let tip = live.tip_offset_mm;

    // Tip in the reference's frame while touching each divot.
    let touch =
        |k: usize, tip_in_pointer: &Vector3<f64>| -> anyhow::Result<Vec<nalgebra::Point3<f64>>> {
            let r = reported_of(c, Activity::TouchDivot(k), c.touch[k].len())?;
            let tracked = bench::track(
                &c.touch[k],
                &intrinsics,
                &head_poses(&r, offset.as_ref(), false)?,
                &bodies,
            )?;
            let pointer = tracked.get(POINTER).cloned().unwrap_or_default();
            let reference = tracked.get(bench::REFERENCE).cloned().unwrap_or_default();
            Ok(pointer
                .iter()
                .filter_map(|p| {
                    let r = reference.iter().find(|r| r.frame == p.frame)?;
                    Some(
                        r.hmd_from_body.inverse()
                            * p.hmd_from_body
                            * nalgebra::Point3::from(*tip_in_pointer),
                    )
                })
                .collect())
        };

    // Calibrator-style: the tip resting in divot A gives the tip in the pointer's frame.
    let calibrator_tip_error_mm = {
        let r = reported_of(c, Activity::TouchDivot(0), c.touch[0].len())?;
        let tracked = bench::track(
            &c.touch[0],
            &intrinsics,
            &head_poses(&r, offset.as_ref(), false)?,
            &bodies,
        )?;
        let pointer = tracked.get(POINTER).cloned().unwrap_or_default();
        let reference = tracked.get(bench::REFERENCE).cloned().unwrap_or_default();
        let d = bench::DIVOTS_IN_REFERENCE_MM[0];
        let divot = nalgebra::Isometry3::translation(d[0], d[1], d[2]);
        let samples: Vec<_> = pointer
            .iter()
            .filter_map(|p| {
                let r = reference.iter().find(|r| r.frame == p.frame)?;
                Some(surgnav_core::calibration::calibrator::CalibratorSample {
                    world_from_tool: p.hmd_from_body,
                    world_from_hole: r.hmd_from_body * divot,
                })
            })
            .collect();
        let limits = surgnav_core::calibration::averaging::StillnessLimits {
            // The pose jitter scatters single-frame poses by a millimetre or so.
            max_translation_rms_mm: 5.0,
            max_angular_rms_deg: 2.0,
            ..Default::default()
        };
        let cal =
            surgnav_core::calibration::calibrator::calibrate_with_calibrator(&samples, &limits)
                .map_err(|e| anyhow::anyhow!("calibrator refused: {e}"))?;
        (cal.tip_offset_mm - Vector3::from(TIP_IN_POINTER_MM)).norm()
    };

    // Verification at divot B with the pivot-calibrated tip.
    let at_b = touch(1, &tip)?;
    let d = bench::DIVOTS_IN_REFERENCE_MM[1];
    // A refusal (the pointer not tracked at divot B) shows as NaN in the table.
    let pointing_error_mm = surgnav_core::systematic::verification::verify_tool(
        POINTER,
        "divot B",
        &at_b,
        &nalgebra::Point3::new(d[0], d[1], d[2]),
        0,
        &surgnav_core::systematic::verification::VerificationConfig {
            max_spread_rms_mm: 5.0,
            ..surgnav_core::systematic::verification::VerificationConfig::with_tolerance_mm(2.0)
        },
    )
    .map_or(f64::NAN, |v| v.tip_error_mm);

    // Registration of the head phantom with this condition's camera, marker sizes, head poses
    // and pivot tip.
    let landmark_bodies = match &scale {
        Some(s) => bench::scaled_bodies(&landmarks.app.bodies, s.scale),
        None => landmarks.app.bodies.clone(),
    };
    let registration = super::landmarks::register_under(
        landmarks,
        &intrinsics,
        &head_poses(&landmarks.reported, offset.as_ref(), false)?,
        &landmark_bodies,
        &(tip - Vector3::from(TIP_IN_POINTER_MM)),
    )?;
    Ok((
        ConditionOutcome {
            remedies,
            pivot,
            calibrator_tip_error_mm,
            pointing_error_mm,
            registration,
        },
        Estimates {
            camera: remedies.intrinsics.then(|| all.camera.clone()).flatten(),
            print_scale: scale,
            time_offset: offset,
        },
    ))
}

/// One row of [`offset_one_error_at_a_time`]: the errors and the estimate (or the refusal).
pub type OffsetRow = (
    &'static str,
    Result<surgnav_core::systematic::time_offset::TimeOffsetEstimate, String>,
);

/// The time-offset estimate on the survey with the 20 ms offset and one other error at a time
/// (then all): which error moves it. The images depend only on the print scale, so the ideal
/// survey is rendered once more and the combined captures' survey serves the print-scale rows.
pub fn offset_one_error_at_a_time(c: &Captures) -> anyhow::Result<Vec<OffsetRow>> {
    use surgnav_core::systematic::time_offset::StaticBodySample;
    let n = c.survey.len();
    let ideal = bench::render(&bench::simulator(
        Activity::Survey,
        c.seed,
        n,
        HeadsetErrors::default(),
    )?);
    let offset = c.errors.time_offset_ms;
    let with = |e: HeadsetErrors| HeadsetErrors {
        time_offset_ms: offset,
        ..e
    };
    let cases: [(&'static str, HeadsetErrors, bool); 5] = [
        ("offset alone", with(HeadsetErrors::default()), false),
        ("offset + pose jitter", with(jitter_error()), false),
        ("offset + intrinsics", with(intrinsics_error()), false),
        ("offset + print scale", with(print_scale_error()), true),
        ("all four (the combined model)", c.errors.clone(), true),
    ];
    let mut out = Vec::new();
    for (label, errors, scaled) in cases {
        let frames = if scaled { &c.survey } else { &ideal };
        let r = bench::reported(Activity::Survey, c.seed, n, errors)?;
        let tracked = bench::track(
            frames,
            &r.intrinsics,
            &r.hmd_from_camera,
            &bench::configured_bodies(),
        )?;
        let samples: Vec<StaticBodySample> = tracked
            .get(bench::REFERENCE)
            .into_iter()
            .flatten()
            .map(|s| StaticBodySample {
                capture_time_ns: s.capture_time_ns,
                camera_from_body: s.camera_from_body,
            })
            .collect();
        let stream = stream_of(&r)?;
        out.push((
            label,
            surgnav_core::systematic::time_offset::estimate_time_offset(
                &samples,
                &stream,
                &bench_offset_config(),
            )
            .map_err(|e| e.to_string()),
        ));
    }
    Ok(out)
}

/// The time-offset limits of the measurement: the defaults, with the accepted standard error
/// raised from 3 to 10 ms so that conditions with uncalibrated intrinsics (σ ≈ 3 ms on this
/// survey: their residual follows the head pose) still give an estimate to compare; the
/// σ is printed beside it. The live server keeps the default refusal.
pub fn bench_offset_config() -> surgnav_core::systematic::time_offset::TimeOffsetConfig {
    surgnav_core::systematic::time_offset::TimeOffsetConfig {
        max_uncertainty_ms: 10.0,
        ..Default::default()
    }
}
