//! Display-loop benchmark of the desktop video see-through view (`surgnav-hmd --display
//! window`): one 1280x720 view (the HoloLens 2 camera's 1280x720 mode), each frame a new camera
//! image uploaded and undistorted behind the scene, the frame loop's step, the overlay, and the
//! GPU waited for to the end. Baseline in the same run: the empty scene (clear and overlay
//! only, no camera image).
//!
//! ```sh
//! SURGNAV_BENCH_SECONDS=8 cargo bench -p surgnav-render --bench see_through --profile test
//! # shorter runs: SURGNAV_BENCH_SECONDS=2 …
//! ```

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use surgnav_core::camera::{Distortion, Intrinsics, RadialTangential};
use surgnav_core::update::{BodyUpdate, PoseQuality, TrackingState, TrackingUpdate};
use surgnav_render::display::{FrameLoop, HeadPose, MonotonicClock, SharedInputs};
use surgnav_render::scene::SceneState;
use surgnav_render::{BackgroundImage, HeadlessRenderer, Projection, View};

const SIZE: (u32, u32) = (1280, 720);

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let index = ((sorted.len().max(1) - 1) as f64 * p).round() as usize;
    sorted.get(index).copied().unwrap_or(f64::NAN)
}

fn camera_intrinsics() -> anyhow::Result<Intrinsics> {
    let rt = RadialTangential::from_opencv(&[-0.12, 0.05, 0.001, -0.0005, 0.0])?;
    Ok(Intrinsics::new(
        SIZE.0,
        SIZE.1,
        [1000.0, 1000.0],
        [639.5, 359.5],
        Distortion::RadialTangential(rt),
    )?)
}

/// Frames of a moving camera image: a pattern shifted one pixel per frame, so every upload is
/// new pixels.
fn frames(count: usize) -> Vec<Arc<[u8]>> {
    (0..count)
        .map(|shift| {
            (0..SIZE.1)
                .flat_map(|y| {
                    (0..SIZE.0).map(move |x| {
                        (((x as usize + shift) / 8 + y as usize / 8) % 2 * 160 + 40) as u8
                    })
                })
                .collect::<Vec<u8>>()
                .into()
        })
        .collect()
}

fn scene_of(path: &Path) -> anyhow::Result<(SceneState, TrackingUpdate)> {
    let app = surgnav_config::load(path)?;
    let scene = SceneState::from_application(&app);
    let centre = app
        .models
        .first()
        .and_then(|m| m.mesh.bounds_mm())
        .map_or(Vector3::zeros(), |(lo, hi)| (lo.coords + hi.coords) / 2.0);
    let rotation = UnitQuaternion::from_euler_angles(std::f64::consts::FRAC_PI_2, 0.0, 0.5);
    let hmd_from_image = Isometry3::from_parts(
        Translation3::from(Vector3::new(0.0, 0.0, 550.0) - rotation * centre),
        rotation,
    );
    let update = TrackingUpdate {
        frame_sequence: 1,
        capture_time_ns: 0,
        bodies: app
            .bodies
            .iter()
            .map(|b| BodyUpdate {
                body_id: b.name.clone(),
                state: TrackingState::Tracked,
                hmd_from_body: Some(Isometry3::identity()),
                quality: PoseQuality::default(),
            })
            .collect(),
        tools: Vec::new(),
        hmd_from_image: Some(hmd_from_image),
        timings: Default::default(),
        frames_dropped: 0,
        server_receive_ns: 0,
        server_send_ns: 0,
        camera_world_pose: Default::default(),
    };
    Ok((scene, update))
}

/// Runs the loop for `duration`; frame times, s.
fn run(
    renderer: &mut HeadlessRenderer,
    scene: SceneState,
    update: Option<TrackingUpdate>,
    camera: Option<(&Intrinsics, &[Arc<[u8]>])>,
    duration: Duration,
) -> anyhow::Result<Vec<f64>> {
    let inputs = SharedInputs::new();
    if let Some(update) = update {
        inputs.tracking.store(update);
    }
    let mut frame_loop = FrameLoop::new(
        scene,
        inputs.clone(),
        Box::new(MonotonicClock::starting_at(0)),
    );
    frame_loop.stale_after_s = f64::INFINITY;
    frame_loop.silence_cap_s = f64::INFINITY;
    let intrinsics = match camera {
        Some((k, _)) => *k,
        None => camera_intrinsics()?,
    };
    let projection = Projection::from_intrinsics(&intrinsics, 20.0, 10_000.0)?;
    let start = Instant::now();
    let mut frame_s = Vec::new();
    let mut n = 0u64;
    while start.elapsed() < duration {
        let t = start.elapsed().as_secs_f64();
        inputs.head.store(HeadPose {
            time_ns: (t * 1e9) as i64,
            hmd_from_head: Isometry3::from_parts(
                Translation3::new(30.0 * t.sin(), 10.0 * (0.7 * t).sin(), 0.0),
                UnitQuaternion::from_euler_angles(0.02 * t.cos(), 0.05 * t.sin(), 0.0),
            ),
        });
        let frame_start = Instant::now();
        let used = frame_loop.step();
        if let Some((k, images)) = camera {
            let gray = Arc::clone(&images[n as usize % images.len()]);
            let image = BackgroundImage {
                frame_id: n,
                intrinsics: *k,
                gray,
            };
            renderer.renderer_mut().set_background_image(Some(&image))?;
        }
        let view = View {
            hmd_from_eye: used
                .head
                .map_or_else(Isometry3::identity, |h| h.hmd_from_head),
            projection,
        };
        renderer.render_only(frame_loop.scene(), &[view])?;
        frame_s.push(frame_start.elapsed().as_secs_f64());
        n += 1;
    }
    frame_s.sort_by(f64::total_cmp);
    Ok(frame_s)
}

fn row(name: &str, frame_s: &[f64]) -> String {
    let ms = |p: f64| percentile(frame_s, p) * 1e3;
    let mean = frame_s.iter().sum::<f64>() / frame_s.len().max(1) as f64;
    format!(
        "| {name} | {}x{} | {} | {:.2} | {:.2} | {:.2} | {:.1} |",
        SIZE.0,
        SIZE.1,
        frame_s.len(),
        ms(0.5),
        ms(0.9),
        ms(0.99),
        1.0 / mean
    )
}

fn main() -> anyhow::Result<()> {
    let seconds: f64 = std::env::var("SURGNAV_BENCH_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(10.0);
    let duration = Duration::from_secs_f64(seconds);
    let examples = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/examples");
    let mut configs: Vec<PathBuf> = std::fs::read_dir(&examples)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    configs.sort();
    let k = camera_intrinsics()?;
    let images = frames(16);
    let mut renderer = HeadlessRenderer::new(SIZE.0, SIZE.1)?;
    println!("# surgnav-render see_through ({seconds} s per row)\n");
    println!("| scene | view | frames | p50 ms | p90 ms | p99 ms | mean fps |");
    println!("|---|---|---|---|---|---|---|");
    let empty = run(&mut renderer, SceneState::new(), None, None, duration)?;
    println!("{}", row("baseline: empty scene, no camera image", &empty));
    renderer.renderer_mut().set_background_image(None)?;
    let video = run(
        &mut renderer,
        SceneState::new(),
        None,
        Some((&k, &images)),
        duration,
    )?;
    println!(
        "{}",
        row("camera image only (new frame, undistorted)", &video)
    );
    for config in &configs {
        let (scene, update) = scene_of(config)?;
        let name = config
            .file_name()
            .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
        let s = run(
            &mut renderer,
            scene,
            Some(update),
            Some((&k, &images)),
            duration,
        )?;
        println!("{}", row(&format!("{name} over the camera image"), &s));
    }
    println!("\nAdapter: {}", renderer.adapter_description());
    Ok(())
}
