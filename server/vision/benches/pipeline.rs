//! Speed and accuracy of the tracker against a plain-OpenCV baseline, on the same synthetic
//! frames in the same run.
//!
//! - Speed: 1920x1080 HoloLens 2 camera, a head moving (yaw/pitch sway and translation), three
//!   bodies with four ArUco 4x4 markers static in the headset's world. Per-frame time (decoding
//!   excluded) of `Tracker::process` against `detectMarkers(CORNER_REFINE_SUBPIX)` on every
//!   full frame plus `solvePnP(SOLVEPNP_IPPE_SQUARE)` per marker; median and p99 over all
//!   frames of several passes, and recall (markers found / markers visible).
//! - Accuracy: corner RMS against ground truth and body pose errors, tracker and baseline,
//!   on the speed sequence and on sweeps at 0.4–0.7 m through face-on views.
//!
//! Frames come from the OpenCV-based renderer in `tests/common` (noise σ = 2 grey levels,
//! anti-aliased by 4x supersampling). Run: `cargo bench -p surgnav-vision --bench pipeline`.
#![allow(clippy::unwrap_used, clippy::expect_used)] // bench

#[path = "../tests/common/mod.rs"]
mod common;

use std::time::{Duration, Instant};

use common::*;
use criterion::{Criterion, black_box};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use opencv::prelude::*;
use surgnav_config::{MarkerFamily, RigidBody};
use surgnav_core::camera::Intrinsics;
use surgnav_vision::pose::mean_pose;
use surgnav_vision::{GrayImageView, Tracker, TrackerOptions};

const ARUCO: MarkerFamily = MarkerFamily::Aruco { bits: 4, count: 50 };
const FRAME_NS: i64 = 33_333_333;
const SPEED_FRAMES: usize = 90;
const SPEED_PASSES: usize = 3;

struct Frame {
    data: Vec<u8>,
    hmd_from_camera: Isometry3<f64>,
    /// Per body: camera_from_body truth.
    camera_from_body: Vec<Isometry3<f64>>,
    /// (family, id, truth corners) of markers rendered.
    markers: Vec<(MarkerFamily, u32, [[f64; 2]; 4])>,
}

struct Scenario {
    name: String,
    intrinsics: Intrinsics,
    bodies: Vec<RigidBody>,
    frames: Vec<Frame>,
}

fn facing(rx: f64, ry: f64, rz: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_euler_angles(rx.to_radians(), ry.to_radians(), rz.to_radians())
        * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
}

fn edge_of(bodies: &[RigidBody], family: MarkerFamily, id: u32) -> Option<f64> {
    bodies
        .iter()
        .flat_map(|b| &b.markers)
        .find(|m| m.marker.family.code_set() == family.code_set() && m.marker.id == id)
        .map(|m| m.marker.edge_mm)
}

/// Renders a scenario: bodies at `hmd_from_body`, camera at `hmd_from_camera(i)`.
fn render_scenario(
    name: &str,
    intrinsics: Intrinsics,
    bodies: Vec<RigidBody>,
    hmd_from_body: &dyn Fn(usize, usize) -> Isometry3<f64>,
    hmd_from_camera: &dyn Fn(usize) -> Isometry3<f64>,
    frames: usize,
    textured: bool,
) -> Scenario {
    let (w, h) = (intrinsics.width_px() as i32, intrinsics.height_px() as i32);
    let texture = textured_background(w + 400, h + 300, 42);
    let f = intrinsics.focal_px()[0];
    let out = (0..frames)
        .map(|i| {
            let hmd_from_camera = hmd_from_camera(i);
            let camera_from_body: Vec<_> = (0..bodies.len())
                .map(|b| hmd_from_camera.inverse() * hmd_from_body(b, i))
                .collect();
            let mut scene = Vec::new();
            for (b, body) in bodies.iter().enumerate() {
                for m in &body.markers {
                    scene.push(SceneMarker {
                        family: m.marker.family,
                        id: m.marker.id,
                        edge_mm: m.marker.edge_mm,
                        camera_from_marker: camera_from_body[b] * m.body_from_marker,
                    });
                }
            }
            // The background moves with the head's rotation.
            let (about_x, about_y, _) = hmd_from_camera.rotation.euler_angles();
            let ox = (200.0 + f * about_y.tan()).clamp(0.0, 399.0) as i32;
            let oy = (150.0 - f * about_x.tan()).clamp(0.0, 299.0) as i32;
            let bg = if textured {
                Mat::roi(&texture, opencv::core::Rect::new(ox, oy, w, h))
                    .unwrap()
                    .try_clone()
                    .unwrap()
            } else {
                flat_background(w, h, 110)
            };
            let (data, truths) = render(
                &intrinsics,
                &bg,
                &scene,
                RenderOptions::default(),
                7000 + i as u64,
            );
            let markers = scene
                .iter()
                .zip(truths)
                .filter(|(_, t)| {
                    t.iter().all(|p| {
                        p[0] > 2.0
                            && p[1] > 2.0
                            && p[0] < f64::from(w) - 3.0
                            && p[1] < f64::from(h) - 3.0
                    })
                })
                .map(|(s, t)| (s.family, s.id, t))
                .collect();
            Frame {
                data,
                hmd_from_camera,
                camera_from_body,
                markers,
            }
        })
        .collect();
    Scenario {
        name: name.to_owned(),
        intrinsics,
        bodies,
        frames: out,
    }
}

fn speed_scenario() -> Scenario {
    let intrinsics = hololens_1080p();
    let offset =
        |x: f64| Isometry3::from_parts(Translation3::new(x, 0.0, 0.0), UnitQuaternion::identity());
    let bodies = vec![
        body(
            "reference",
            &[
                (ARUCO, 0, 80.0, offset(-55.0)),
                (ARUCO, 1, 80.0, offset(55.0)),
            ],
        ),
        single_marker_body("pointer", ARUCO, 2, 50.0),
        single_marker_body("tool", ARUCO, 3, 50.0),
    ];
    let world = [
        Isometry3::from_parts(
            Translation3::new(-120.0, 60.0, 600.0),
            facing(25.0, 10.0, 5.0),
        ),
        Isometry3::from_parts(
            Translation3::new(150.0, -50.0, 450.0),
            facing(-15.0, 30.0, 40.0),
        ),
        Isometry3::from_parts(
            Translation3::new(60.0, 120.0, 680.0),
            facing(10.0, -25.0, -20.0),
        ),
    ];
    render_scenario(
        "speed: 1920x1080, moving head, 3 bodies / 4 markers",
        intrinsics,
        bodies,
        &|b, _| world[b],
        &|i| {
            // A wearer's head: slow yaw/pitch sway (±6°, ±3°) and a little translation.
            let t = i as f64 / 30.0;
            let yaw = 6.0 * (2.0 * std::f64::consts::PI * 0.4 * t).sin();
            let pitch = 3.0 * (2.0 * std::f64::consts::PI * 0.3 * t + 1.0).sin();
            Isometry3::from_parts(
                Translation3::new(
                    15.0 * (1.3 * t).sin(),
                    8.0 * (0.9 * t).sin(),
                    10.0 * (0.7 * t).sin(),
                ),
                UnitQuaternion::from_euler_angles(pitch.to_radians(), yaw.to_radians(), 0.0),
            )
        },
        SPEED_FRAMES,
        true,
    )
}

fn single_sweep(edge_mm: f64, distance_mm: f64, frames: usize) -> Scenario {
    render_scenario(
        &format!(
            "single {edge_mm} mm marker at {:.1} m, sweep through face-on",
            distance_mm / 1000.0
        ),
        hololens_1080p(),
        vec![single_marker_body("m", ARUCO, 5, edge_mm)],
        &|_, i| {
            let s = i as f64 / (frames - 1) as f64;
            Isometry3::from_parts(
                Translation3::new(20.0, -10.0, distance_mm),
                facing(3.0 * (s * 6.0).sin(), -12.0 + 24.0 * s, 10.0),
            )
        },
        &|_| Isometry3::identity(),
        frames,
        true,
    )
}

fn three_marker_sweep(frames: usize) -> Scenario {
    let markers = three_marker_body();
    render_scenario(
        "3-marker body (50 mm) at 0.4-0.7 m",
        hololens_1080p(),
        vec![body("ref", &markers)],
        &|_, i| {
            let s = i as f64 / (frames - 1) as f64;
            Isometry3::from_parts(
                Translation3::new(30.0, -20.0, 400.0 + 300.0 * s),
                facing(8.0 * (s * 5.0).sin(), -15.0 + 30.0 * s, 5.0),
            )
        },
        &|_| Isometry3::identity(),
        frames,
        true,
    )
}

#[derive(Default)]
struct Stats {
    times_us: Vec<f64>,
    visible: usize,
    found: usize,
    corner_sq: f64,
    corners: usize,
    rot_sq: Vec<f64>,
    trans_sq: Vec<f64>,
    /// Frames searched in full (including region misses), of all frames.
    full_searches: usize,
    frames: usize,
    stage_us: [u64; 3],
}

impl Stats {
    fn percentile(&self, p: f64) -> f64 {
        let mut t = self.times_us.clone();
        t.sort_by(f64::total_cmp);
        if t.is_empty() {
            return f64::NAN;
        }
        let k = ((p / 100.0) * (t.len() - 1) as f64).round() as usize;
        t[k]
    }
    fn rms(v: &[f64]) -> f64 {
        (v.iter().sum::<f64>() / v.len().max(1) as f64).sqrt()
    }
}

/// One tracker frame: timed, and scored against the truth when `score`.
fn tracker_step(tracker: &mut Tracker, s: &Scenario, i: usize, score: bool, stats: &mut Stats) {
    let f = &s.frames[i];
    let (w, h) = (s.intrinsics.width_px(), s.intrinsics.height_px());
    let view = GrayImageView::new(w, h, w as usize, &f.data).unwrap();
    let start = Instant::now();
    let result = tracker
        .process(
            &view,
            &s.intrinsics,
            i as i64 * FRAME_NS,
            Some(&f.hmd_from_camera),
        )
        .unwrap();
    stats.times_us.push(start.elapsed().as_secs_f64() * 1e6);
    stats.frames += 1;
    stats.full_searches +=
        usize::from(!matches!(result.search, surgnav_vision::Search::Regions(_)));
    stats.stage_us[0] += result.timings.detect_us;
    stats.stage_us[1] += result.timings.refine_us;
    stats.stage_us[2] += result.timings.pose_us;
    if !score {
        return;
    }
    stats.visible += f.markers.len();
    for (family, id, truth) in &f.markers {
        if let Some(m) = result
            .bodies
            .iter()
            .flat_map(|b| &b.markers)
            .find(|m| m.family.code_set() == family.code_set() && m.id == *id)
        {
            stats.found += 1;
            stats.corner_sq += corner_sq_error(&m.corners_px, truth);
            stats.corners += 4;
        }
    }
    for b in &result.bodies {
        let bi = s.bodies.iter().position(|x| x.name == b.body).unwrap();
        let (r, t) = pose_error(&b.camera_from_body, &f.camera_from_body[bi]);
        stats.rot_sq.push(r * r);
        stats.trans_sq.push(t * t);
    }
}

/// One baseline frame: timed (detection and per-marker pose, and the body pose as the mean of
/// its markers' body poses), and scored when `score`.
fn baseline_step(baseline: &Baseline, s: &Scenario, i: usize, score: bool, stats: &mut Stats) {
    let f = &s.frames[i];
    let (w, h) = (
        s.intrinsics.width_px() as i32,
        s.intrinsics.height_px() as i32,
    );
    let start = Instant::now();
    let found = baseline.frame(&f.data, w, h, &s.intrinsics, &|fam, id| {
        edge_of(&s.bodies, fam, id)
    });
    let body_poses: Vec<Option<Isometry3<f64>>> = s
        .bodies
        .iter()
        .map(|b| {
            let poses: Vec<_> = b
                .markers
                .iter()
                .filter_map(|bm| {
                    found
                        .iter()
                        .find(|m| m.id == bm.marker.id)
                        .and_then(|m| m.camera_from_marker)
                        .map(|p| p * bm.body_from_marker.inverse())
                })
                .collect();
            mean_pose(&poses)
        })
        .collect();
    stats.times_us.push(start.elapsed().as_secs_f64() * 1e6);
    stats.frames += 1;
    if !score {
        return;
    }
    stats.visible += f.markers.len();
    for (_, id, truth) in &f.markers {
        if let Some(m) = found.iter().find(|m| m.id == *id) {
            stats.found += 1;
            stats.corner_sq += corner_sq_error(&m.corners_px, truth);
            stats.corners += 4;
        }
    }
    for (bi, p) in body_poses.iter().enumerate() {
        if let Some(p) = p {
            let (r, t) = pose_error(p, &f.camera_from_body[bi]);
            stats.rot_sq.push(r * r);
            stats.trans_sq.push(t * t);
        }
    }
}

/// Tracker and baseline on the same frames, interleaved frame by frame so that both see the
/// same machine load; the first pass is scored.
fn run_both(s: &Scenario, passes: usize) -> (Stats, Stats) {
    let (mut t, mut b) = (Stats::default(), Stats::default());
    let baseline = Baseline::new(&[ARUCO]);
    for pass in 0..passes {
        let mut tracker = Tracker::from_bodies(&s.bodies, TrackerOptions::default()).unwrap();
        for i in 0..s.frames.len() {
            tracker_step(&mut tracker, s, i, pass == 0, &mut t);
            baseline_step(&baseline, s, i, pass == 0, &mut b);
        }
    }
    (t, b)
}

fn report(name: &str, tracker: &Stats, baseline: &Stats, timing: bool) {
    println!("\n### {name}\n");
    println!(
        "| pipeline | median ms | p99 ms | recall | corner RMS px | rotation RMS ° | translation RMS mm |"
    );
    println!("|---|---|---|---|---|---|---|");
    for (label, s) in [
        ("surgnav-vision Tracker", tracker),
        ("plain OpenCV baseline", baseline),
    ] {
        let (med, p99) = if timing {
            (
                format!("{:.2}", s.percentile(50.0) / 1000.0),
                format!("{:.2}", s.percentile(99.0) / 1000.0),
            )
        } else {
            ("-".to_owned(), "-".to_owned())
        };
        println!(
            "| {label} | {med} | {p99} | {}/{} | {:.3} | {:.3} | {:.3} |",
            s.found,
            s.visible,
            (s.corner_sq / s.corners.max(1) as f64).sqrt(),
            Stats::rms(&s.rot_sq),
            Stats::rms(&s.trans_sq),
        );
    }
}

fn main() {
    let speed = speed_scenario();
    let (t, b) = run_both(&speed, SPEED_PASSES);
    report(&speed.name, &t, &b, true);
    let n = t.frames.max(1) as u64;
    println!(
        "\ntracker: {} of {} frames searched in full; mean stage times detect {} µs, refine {} µs, pose {} µs",
        t.full_searches,
        t.frames,
        t.stage_us[0] / n,
        t.stage_us[1] / n,
        t.stage_us[2] / n
    );
    println!(
        "\nmedian ratio tracker/baseline: {:.3}",
        t.percentile(50.0) / b.percentile(50.0)
    );

    for s in [
        single_sweep(80.0, 500.0, 30),
        single_sweep(50.0, 400.0, 20),
        single_sweep(50.0, 700.0, 20),
        three_marker_sweep(30),
    ] {
        let (t, b) = run_both(&s, 1);
        report(&s.name, &t, &b, false);
    }

    let mut c = Criterion::default()
        .sample_size(20)
        .warm_up_time(Duration::from_secs(2))
        .measurement_time(Duration::from_secs(6))
        .configure_from_args();
    let (w, h) = (speed.intrinsics.width_px(), speed.intrinsics.height_px());
    let mut tracker = Tracker::from_bodies(&speed.bodies, TrackerOptions::default()).unwrap();
    let mut i = 0usize;
    c.bench_function("tracker_frame_1080p_3_bodies", |bench| {
        bench.iter(|| {
            let f = &speed.frames[i % speed.frames.len()];
            let view = GrayImageView::new(w, h, w as usize, &f.data).unwrap();
            let r = tracker
                .process(
                    &view,
                    &speed.intrinsics,
                    i as i64 * FRAME_NS,
                    Some(&f.hmd_from_camera),
                )
                .unwrap();
            i += 1;
            black_box(r)
        })
    });
    let baseline = Baseline::new(&[ARUCO]);
    let mut j = 0usize;
    c.bench_function("baseline_frame_1080p_3_bodies", |bench| {
        bench.iter(|| {
            let f = &speed.frames[j % speed.frames.len()];
            j += 1;
            black_box(baseline.frame(
                &f.data,
                w as i32,
                h as i32,
                &speed.intrinsics,
                &|fam, id| edge_of(&speed.bodies, fam, id),
            ))
        })
    });
    c.final_summary();
}
