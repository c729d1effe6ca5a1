//! Per-frame cost and accuracy of the server's frame pipeline (`surgnav_engine::pipeline::Pipeline`,
//! the code every headset's frames go through) on the ventricular-catheter application's whole
//! configuration (7 bodies, 7 markers), on `surgnav-sim` frames of two procedures (landmark
//! capture with the 50 mm pointer, catheter insertion), at 1280x720 and 1920x1080.
//!
//! Baseline in the same run: a tracker with a full-frame search every frame while any
//! configured body is unseen, full frames at full resolution below 1920 px, a marker whose
//! edges cannot be fitted still used with the detector's corners, poses accepted up to 3 px
//! reprojection RMS, every detector run on every search and a full search every 30 frames;
//! then each change in turn up to the defaults (the second row also searches a recently seen
//! body where it is predicted though the last frame missed it, which is not an option), on the
//! same frames in the same process. The fourth row is the defaults with every detector on every
//! search (per-family searches off) and a full search every 30 frames, the tracker that
//! `streaming_latency` measures as its baseline; the last adds detectors per family
//! (`TrackerOptions::search_per_family`) and a full search of every family every 150 frames.
//!
//! Per configuration: pipeline time per frame (p50, p95, p99 over every frame of 3 passes),
//! the frames with a full-frame search of every family and of some (the missing bodies'), the head reference's pose error against
//! ground truth in the camera frame (RMS, max, frames above 5 mm), and recall (body poses
//! reported / bodies whose markers are all visible).
//!
//! Run: `cargo bench -p surgnav-eval --bench pipeline_speed` (about 3 min). Arguments after
//! `--`: the number of frames per sequence (default 60).
#![allow(clippy::unwrap_used, clippy::expect_used)] // bench

use std::time::Instant;

use bytes::Bytes;
use surgnav_core::frame::{CameraFrame, FrameImage, ImageEncoding, PixelFormat};
use surgnav_engine::pipeline::Pipeline;
use surgnav_sim::camera::CameraPreset;
use surgnav_sim::{ScenarioKind, ScenarioSettings, Scene, SimFrame, SimSettings};
use surgnav_vision::{Search, TrackerOptions};

const REFERENCE: &str = "head_reference";

fn session_2_options(width_px: u32) -> TrackerOptions {
    TrackerOptions {
        missing_body_search_interval_ms: 0.0,
        full_frame_downscale: Some((width_px / 960).max(1)),
        drop_unrefined_markers: false,
        max_reprojection_rms_px: 3.0,
        search_per_family: false,
        full_search_interval_frames: 30,
        ..TrackerOptions::default()
    }
}

/// The defaults with per-family searches off: every search runs every family's detector, a
/// full search every 30 frames (the fourth row).
fn session_3_options() -> TrackerOptions {
    TrackerOptions {
        search_per_family: false,
        full_search_interval_frames: 30,
        ..TrackerOptions::default()
    }
}

struct Sequence {
    name: String,
    frames: Vec<SimFrame>,
}

fn render(kind: ScenarioKind, preset: CameraPreset, count: usize, tool: &str) -> Sequence {
    let app = surgnav_eval::scenes::load_example("ventricular_catheter.toml").unwrap();
    let fps = 30.0;
    // The scripted motion at a wearer's pace (landmarks: 2 s per divot); the frames are its
    // first `count` at 30 fps.
    let duration_s = match kind {
        ScenarioKind::Landmarks => 2.0 * app.landmarks.len() as f64,
        _ => count as f64 / fps,
    };
    let settings = ScenarioSettings {
        seed: 11,
        duration_s,
        distance_mm: 550.0,
        tool: Some(tool.to_owned()),
        reference: Some(REFERENCE.to_owned()),
        ..ScenarioSettings::default()
    };
    let scene = Scene::from_application(&app, kind, &settings).unwrap();
    let sim = surgnav_sim::Simulator::new(
        scene,
        preset.intrinsics().unwrap(),
        SimSettings {
            seed: 11,
            frames: count,
            fps,
            ..SimSettings::default()
        },
    )
    .unwrap();
    let (w, h) = preset.size_px();
    Sequence {
        name: format!("{} {w}x{h}", kind.name()),
        frames: (0..count).map(|i| sim.frame(i)).collect(),
    }
}

struct Outcome {
    times_ms: Vec<f64>,
    full_searches: usize,
    /// Missing-body searches of the full frame for some families only.
    family_searches: usize,
    reference_errors_mm: Vec<f64>,
    reported: usize,
    visible: usize,
}

fn run(seq: &Sequence, options: &TrackerOptions, passes: usize) -> Outcome {
    let app = surgnav_eval::scenes::tracker_app(
        &surgnav_eval::scenes::load_example("ventricular_catheter.toml").unwrap(),
    );
    let mut out = Outcome {
        times_ms: Vec::new(),
        full_searches: 0,
        family_searches: 0,
        reference_errors_mm: Vec::new(),
        reported: 0,
        visible: 0,
    };
    for pass in 0..passes {
        let mut pipeline = Pipeline::new(&app, options.clone()).unwrap();
        for (sequence, f) in seq.frames.iter().enumerate() {
            let (w, h) = (f.image.width, f.image.height);
            let image = FrameImage::new(
                PixelFormat::Gray8,
                ImageEncoding::Raw { stride_bytes: w },
                w,
                h,
                Bytes::from(f.image.data.clone()),
            )
            .unwrap();
            let frame = CameraFrame {
                sequence: sequence as u64,
                capture_time_ns: f.capture_time_ns,
                hmd_from_camera: f.reported_hmd_from_camera,
                camera_id: 0,
                intrinsics_override: None,
                image,
                world_tracking: Default::default(),
            };
            let start = Instant::now();
            let output = pipeline.process(&frame, &f.reported_intrinsics).unwrap();
            out.times_ms.push(start.elapsed().as_secs_f64() * 1e3);
            if pass > 0 {
                continue;
            }
            let m = &output.measurements;
            match m.search {
                Search::Regions(_) => {}
                Search::RegionsAndFullFrameFor { .. } => out.family_searches += 1,
                Search::FullFrame | Search::RegionsThenFullFrame(_) => out.full_searches += 1,
            }
            for truth in &f.truth.bodies {
                let visible =
                    !truth.markers.is_empty() && truth.markers.iter().all(|mt| mt.fully_visible());
                let found = m.bodies.iter().find(|b| b.body == truth.name);
                if visible {
                    out.visible += 1;
                    out.reported += usize::from(found.is_some());
                }
                if truth.name == REFERENCE
                    && let Some(b) = found
                {
                    let camera_from_true = f.true_hmd_from_camera.inverse() * truth.hmd_from_body;
                    let d = b.camera_from_body.inverse() * camera_from_true;
                    out.reference_errors_mm.push(d.translation.vector.norm());
                }
            }
        }
    }
    out
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i]
}

fn main() {
    let count: usize = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(60);
    let passes = 3;
    println!(
        "pipeline_speed: {count} frames per sequence, {passes} passes, ventricular_catheter.toml (all bodies)"
    );
    println!(
        "| sequence | settings | p50 ms | p95 ms | p99 ms | full-frame searches, all families / some | reference error RMS / max mm | frames > 5 mm | recall |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for preset in [CameraPreset::Hl2Pv1280x720, CameraPreset::Hl2Pv1920x1080] {
        for (kind, tool) in [
            (ScenarioKind::Landmarks, "pointer_50"),
            (ScenarioKind::Insertion, "catheter"),
        ] {
            let seq = render(kind, preset, count, tool);
            let baseline = session_2_options(preset.size_px().0);
            let searches = TrackerOptions {
                missing_body_search_interval_ms: 150.0,
                ..baseline.clone()
            };
            let downscale = TrackerOptions {
                full_frame_downscale: None,
                ..searches.clone()
            };
            let dropped = TrackerOptions {
                drop_unrefined_markers: true,
                max_reprojection_rms_px: TrackerOptions::default().max_reprojection_rms_px,
                ..downscale.clone()
            };
            assert_eq!(dropped, session_3_options());
            for (name, options) in [
                (
                    "baseline: full search every frame a body is unseen, unfitted markers kept",
                    baseline,
                ),
                ("+ unseen-body search every 150 ms", searches),
                ("+ full frames at half size from 1280 px", downscale),
                (
                    "+ unfitted or disagreeing markers dropped (every detector on every search)",
                    dropped,
                ),
                (
                    "+ detectors per family, every family in full every 150 frames (default)",
                    TrackerOptions::default(),
                ),
            ] {
                let mut o = run(&seq, &options, passes);
                o.times_ms.sort_by(f64::total_cmp);
                let rms = (o.reference_errors_mm.iter().map(|e| e * e).sum::<f64>()
                    / o.reference_errors_mm.len().max(1) as f64)
                    .sqrt();
                let max = o.reference_errors_mm.iter().copied().fold(0.0, f64::max);
                let above = o.reference_errors_mm.iter().filter(|&&e| e > 5.0).count();
                println!(
                    "| {} | {name} | {:.1} | {:.1} | {:.1} | {} / {} of {} | {rms:.2} / {max:.2} | {above} | {:.3} |",
                    seq.name,
                    percentile(&o.times_ms, 0.5),
                    percentile(&o.times_ms, 0.95),
                    percentile(&o.times_ms, 0.99),
                    o.full_searches,
                    o.family_searches,
                    seq.frames.len(),
                    o.reported as f64 / o.visible.max(1) as f64,
                );
            }
        }
    }
}
