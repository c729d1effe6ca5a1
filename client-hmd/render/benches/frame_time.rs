//! Frame-time benchmark of the headset renderer on whatever Vulkan adapter is found (lavapipe on
//! the build machine: CPU-bound numbers).
//!
//! ```sh
//! CARGO_TARGET_DIR=/work/target-render cargo bench -p surgnav-render --bench frame_time
//! # shorter runs: SURGNAV_BENCH_SECONDS=2 cargo bench -p surgnav-render --bench frame_time
//! ```
//!
//! For each example application (config/examples/*.toml), as the wearer sees it (registered
//! models, landmarks, trajectories, a tool near the first trajectory with its extension and
//! guidance): a stereo frame (two views per frame, the overlay included) rendered for
//! `SURGNAV_BENCH_SECONDS` (default 10) per eye resolution, each frame waited for to the end on
//! the GPU. Reported: the frame-time distribution, the time from reading the newest head pose
//! (the frame loop's step) to the frame's submission, and the largest scene (triangles, a
//! synthetic opaque mesh) whose median frame time holds 60 Hz (the tail on a shared machine
//! measures the neighbours). Baseline in the same
//! run: an empty scene (clear and overlay only).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use surgnav_config::mesh::TriangleMesh;
use surgnav_config::{Colour, TrackingPolicy};
use surgnav_core::update::{BodyUpdate, PoseQuality, ToolUpdate, TrackingState, TrackingUpdate};
use surgnav_render::display::{FrameLoop, HeadPose, MonotonicClock, SharedInputs};
use surgnav_render::scene::{Appearance, SceneState};
use surgnav_render::{HeadlessRenderer, Projection, StereoView};

const FRAME_BUDGET_60HZ_S: f64 = 1.0 / 60.0;
/// Eye resolutions: a small one, and about HoloLens 2's per-eye render size.
const RESOLUTIONS: [(u32, u32); 2] = [(640, 360), (1440, 936)];

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let index = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[index.min(sorted.len() - 1)]
}

struct Stats {
    frames: usize,
    frame_ms: [f64; 5],
    pose_to_submit_ms: [f64; 3],
}

fn stats(mut frame_s: Vec<f64>, mut pose_to_submit_s: Vec<f64>) -> Stats {
    frame_s.sort_by(f64::total_cmp);
    pose_to_submit_s.sort_by(f64::total_cmp);
    let ms = |v: f64| v * 1e3;
    Stats {
        frames: frame_s.len(),
        frame_ms: [
            ms(percentile(&frame_s, 0.5)),
            ms(percentile(&frame_s, 0.9)),
            ms(percentile(&frame_s, 0.99)),
            ms(*frame_s.last().unwrap_or(&f64::NAN)),
            ms(frame_s.iter().sum::<f64>() / frame_s.len().max(1) as f64),
        ],
        pose_to_submit_ms: [
            ms(percentile(&pose_to_submit_s, 0.5)),
            ms(percentile(&pose_to_submit_s, 0.9)),
            ms(percentile(&pose_to_submit_s, 0.99)),
        ],
    }
}

/// A scene as the wearer sees it: the application registered 550 mm ahead, a tool near the first
/// trajectory, everyone tracked.
fn application_inputs(path: &Path) -> anyhow::Result<(SceneState, TrackingUpdate, usize)> {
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
    let tip = app.trajectories.first().map(|t| {
        let u = (t.exit_mm - t.entry_mm).normalize();
        let pointing = UnitQuaternion::rotation_between(&Vector3::z(), &(-u)).unwrap_or_default();
        hmd_from_image
            * Isometry3::from_parts(Translation3::from((t.entry_mm - u * 20.0).coords), pointing)
    });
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
        tools: app
            .tools
            .iter()
            .map(|t| ToolUpdate {
                tool_id: t.name.clone(),
                body_id: t.body.clone(),
                state: TrackingState::Tracked,
                hmd_from_tip: tip,
            })
            .collect(),
        hmd_from_image: Some(hmd_from_image),
        timings: Default::default(),
        frames_dropped: 0,
        server_receive_ns: 0,
        server_send_ns: 0,
        camera_world_pose: Default::default(),
    };
    let triangles = scene.items().map(|(_, i)| i.mesh.triangle_count()).sum();
    Ok((scene, update, triangles))
}

/// A closed, outward-wound sphere-like mesh of about `triangles` triangles, 80 mm radius (one
/// vertex per pole, so it is edge-manifold like the example meshes).
fn synthetic_mesh(triangles: usize) -> TriangleMesh {
    let segments = ((triangles as f64 / 2.0).sqrt().ceil() as u32).max(4);
    let rings = segments; // latitude bands; rings - 1 vertex rings between the poles
    let point = |theta: f64, phi: f64| {
        let bump = 1.0 + 0.05 * (7.0 * phi).sin() * (5.0 * theta).sin();
        Point3::new(
            80.0 * bump * theta.sin() * phi.cos(),
            80.0 * bump * theta.sin() * phi.sin(),
            80.0 * bump * theta.cos(),
        )
    };
    let mut positions_mm = vec![Point3::new(0.0, 0.0, 80.0), Point3::new(0.0, 0.0, -80.0)];
    for r in 1..rings {
        let theta = std::f64::consts::PI * f64::from(r) / f64::from(rings);
        for s in 0..segments {
            positions_mm.push(point(
                theta,
                std::f64::consts::TAU * f64::from(s) / f64::from(segments),
            ));
        }
    }
    let vertex = |r: u32, s: u32| 2 + (r - 1) * segments + s % segments;
    let mut tris = Vec::new();
    for s in 0..segments {
        tris.push([0, vertex(1, s), vertex(1, s + 1)]);
        tris.push([1, vertex(rings - 1, s + 1), vertex(rings - 1, s)]);
    }
    for r in 1..rings - 1 {
        for s in 0..segments {
            let (a, b) = (vertex(r, s), vertex(r, s + 1));
            let (c, d) = (vertex(r + 1, s), vertex(r + 1, s + 1));
            tris.push([a, c, b]);
            tris.push([b, c, d]);
        }
    }
    TriangleMesh {
        positions_mm,
        triangles: tris,
    }
}

/// Runs the display loop for `duration`: newest head pose in, stereo frame out, GPU waited for.
fn run(
    renderer: &mut HeadlessRenderer,
    scene: SceneState,
    update: TrackingUpdate,
    duration: Duration,
) -> anyhow::Result<Stats> {
    let inputs = SharedInputs::new();
    inputs.tracking.store(update.clone());
    let clock = MonotonicClock::starting_at(0);
    let mut frame_loop = FrameLoop::new(scene, inputs.clone(), Box::new(clock));
    // Keep the update fresh: this measures rendering, not staleness.
    frame_loop.stale_after_s = f64::INFINITY;
    let (width, height) = renderer.size_px();
    let projection =
        Projection::symmetric(43.0, f64::from(width) / f64::from(height), 50.0, 5000.0)?;
    let start = Instant::now();
    let mut frame_s = Vec::new();
    let mut pose_to_submit_s = Vec::new();
    while start.elapsed() < duration {
        let t = start.elapsed().as_secs_f64();
        // A head tracker's newest pose, written just before the frame starts.
        inputs.head.store(HeadPose {
            time_ns: (t * 1e9) as i64,
            hmd_from_head: Isometry3::from_parts(
                Translation3::new(30.0 * t.sin(), 10.0 * (0.7 * t).sin(), 0.0),
                UnitQuaternion::from_euler_angles(0.02 * t.cos(), 0.05 * t.sin(), 0.0),
            ),
        });
        let frame_start = Instant::now();
        let used = frame_loop.step();
        let head = used
            .head
            .map_or_else(Isometry3::identity, |h| h.hmd_from_head);
        let stereo = StereoView::from_head(&head, 63.0, projection, projection);
        let step_s = frame_start.elapsed().as_secs_f64();
        let times = renderer.render_only(frame_loop.scene(), &stereo.views())?;
        pose_to_submit_s.push(step_s + times.submit_s);
        frame_s.push(frame_start.elapsed().as_secs_f64());
    }
    Ok(stats(frame_s, pose_to_submit_s))
}

fn row(name: &str, triangles: usize, (w, h): (u32, u32), s: &Stats) -> String {
    let [p50, p90, p99, max, mean] = s.frame_ms;
    let [s50, s90, s99] = s.pose_to_submit_ms;
    format!(
        "| {name} | {triangles} | {w}x{h} x2 | {} | {p50:.2} | {p90:.2} | {p99:.2} | {max:.2} | {:.1} | {s50:.2} / {s90:.2} / {s99:.2} |",
        s.frames,
        1000.0 / mean
    )
}

fn main() -> anyhow::Result<()> {
    // `cargo bench` passes `--bench`; nothing else is taken from the command line.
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

    println!("# surgnav-render frame_time ({seconds} s per row)");
    let mut adapter = String::new();
    println!(
        "\n| scene | triangles | eye size | frames | p50 ms | p90 ms | p99 ms | max ms | mean fps | head pose → submit p50/p90/p99 ms |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for size in RESOLUTIONS {
        let mut renderer = HeadlessRenderer::new(size.0, size.1)?;
        adapter = renderer.adapter_description();
        let empty = run(
            &mut renderer,
            SceneState::new(),
            application_inputs(&configs[0])?.1,
            duration,
        )?;
        println!("{}", row("baseline: empty scene", 0, size, &empty));
        for config in &configs {
            let (scene, update, triangles) = application_inputs(config)?;
            let name = config
                .file_name()
                .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
            let s = run(&mut renderer, scene, update, duration)?;
            println!("{}", row(&name, triangles, size, &s));
        }
    }

    // The largest opaque scene that holds 60 Hz (median): triangles, not fill, are what grows, so
    // the model keeps a modest, constant screen size (80 mm radius, 900 mm away) at the small
    // eye size.
    let size = RESOLUTIONS[0];
    let mut renderer = HeadlessRenderer::new(size.0, size.1)?;
    println!(
        "\nLargest scene holding 60 Hz (median frame time ≤ 16.7 ms), stereo {}x{} per eye, a synthetic opaque mesh of 80 mm radius 900 mm away:",
        size.0, size.1
    );
    println!("\n| triangles | p50 ms | p90 ms | holds 60 Hz |");
    println!("|---|---|---|---|");
    let probe = Duration::from_secs_f64((seconds / 4.0).max(1.0));
    let mut best = 0usize;
    let mut triangles = 500usize;
    while triangles <= 12_800_000 {
        let mut scene = SceneState::new();
        let mesh = synthetic_mesh(triangles);
        let actual = mesh.triangles.len();
        scene.add_body("reference", "patient_reference", TrackingPolicy::Hold);
        scene.add_model(
            "synthetic",
            &mesh,
            Appearance::opaque(Colour {
                r: 200,
                g: 180,
                b: 160,
            }),
        )?;
        let update = TrackingUpdate {
            hmd_from_image: Some(Isometry3::translation(0.0, 0.0, 900.0)),
            ..application_inputs(&configs[0])?.1
        };
        let s = run(&mut renderer, scene, update, probe)?;
        // The median: on a shared machine the tail measures the neighbours' builds.
        let holds = s.frame_ms[0] <= FRAME_BUDGET_60HZ_S * 1e3;
        println!(
            "| {actual} | {:.2} | {:.2} | {} |",
            s.frame_ms[0],
            s.frame_ms[1],
            if holds { "yes" } else { "no" }
        );
        if !holds {
            break;
        }
        best = actual;
        triangles *= 2;
    }
    println!("\nLargest scene holding 60 Hz: {best} triangles.");
    println!("Adapter: {adapter}");
    Ok(())
}
