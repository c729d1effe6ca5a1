//! Speed of the tracker against OpenCV 5.1, the current OpenCV release, on the same frames and
//! marker set in the same run, scene by scene.
//!
//! - Frames: `surgnav-sim` (ray-cast markers with exact truth, sensor noise σ = 2 grey levels,
//!   4x supersampling, boundary pixels integrated over their area), HoloLens 2 photo-video
//!   camera geometry (64.69° horizontal field of view, no distortion) at 1280x720 and 1920x1080;
//!   flat grey or textured background; 1, 4 or 8 ArUco 4x4 markers on 1 to 4 bodies at
//!   0.45–0.7 m; head still or moving (the simulator's
//!   sway, look-around and tremor); and a lost-and-found sequence in which the pointer leaves the
//!   view for the middle third and comes back.
//! - Tracker: `Tracker::process` with the default options, fed each frame with the headset's
//!   `hmd_from_camera`, one tracker per scene started fresh (its first frame is a full-frame
//!   search, as every 150th frame is).
//! - Baseline: OpenCV 5.1 from PyPI (`opencv-contrib-python-headless`, pinned in
//!   `deploy/bench-peers.txt`), driven as a child process (`opencv5_peer.py`):
//!   `ArucoDetector.detectMarkers` with `CORNER_REFINE_SUBPIX` on the whole frame, then
//!   `solvePnP(SOLVEPNP_IPPE_SQUARE)` per configured marker found. Tracker and baseline take turns
//!   frame by frame, so they see the same load; each times itself (decoding and copies into the
//!   peer excluded on both sides; both get the grey frame in memory). Both use OpenCV's default
//!   thread count.
//! - Reported per scene: median, p99 and max per frame of both, the ratios against the targets
//!   (tracker median ≤ 1/3 of OpenCV's median, tracker p99 ≤ 2/3 of OpenCV's median), recall
//!   (configured markers found / fully visible), false detections, and corner RMS against truth.
//!
//! Run: `cargo bench -p surgnav-vision --bench against_opencv5 -- [--frames N] [--only TEXT]
//! [--no-baseline] [--repeat R] [--keep-frames]`. `--no-baseline` runs the tracker alone (for
//! `perf record`). The first run makes the Python venv (`target/bench-peers`, needs PyPI). Each
//! scene is rendered into `target/bench-frames/against_opencv5/` as raw grey files (the peer
//! reads them) and removed after the scene; `--keep-frames` keeps them for the next run (all 28
//! scenes at 150 frames take 6 GB).
#![allow(clippy::unwrap_used, clippy::expect_used)] // bench

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::time::Instant;

use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde_json::{Value, json};
use surgnav_config::{BodyKind, BodyMarker, Marker, MarkerFamily, RigidBody, TrackingPolicy};
use surgnav_core::camera::Intrinsics;
use surgnav_sim::motion::{HeadMotion, Motion};
use surgnav_sim::{RenderSettings, Scene, SceneBody, SceneMarker, SimSettings, Simulator};
use surgnav_vision::{GrayImageView, Search, Tracker, TrackerOptions};

const ARUCO: MarkerFamily = MarkerFamily::Aruco { bits: 4, count: 50 };
const OPENCV_DICTIONARY: &str = "DICT_4X4_50";
/// Bumped whenever the rendering of a scene changes, so cached frames are rendered again.
const FRAMES_VERSION: u32 = 2;
/// A detection whose centre is further than this from every visible marker of its id is false, px.
const SAME_MARKER_PX: f64 = 10.0;

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Layout {
    One,
    Four,
    Eight,
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Sequence {
    StaticHead,
    MovingHead,
    /// Moving head; the pointer is out of view for the middle third of the frames.
    LostAndFound,
}

#[derive(Clone, Debug)]
struct SceneSpec {
    width: u32,
    height: u32,
    textured: bool,
    layout: Layout,
    sequence: Sequence,
}

impl SceneSpec {
    fn name(&self) -> String {
        format!(
            "{}p {} {} marker{} {}",
            self.height,
            if self.textured { "textured" } else { "plain" },
            match self.layout {
                Layout::One => 1,
                Layout::Four => 4,
                Layout::Eight => 8,
            },
            if self.layout == Layout::One { "" } else { "s" },
            match self.sequence {
                Sequence::StaticHead => "static head",
                Sequence::MovingHead => "moving head",
                Sequence::LostAndFound => "lost and found",
            }
        )
    }
    fn key(&self, frames: usize) -> String {
        format!(
            "v{FRAMES_VERSION}-{}x{}-{}-{:?}-{:?}-{frames}",
            self.width,
            self.height,
            if self.textured { "tex" } else { "flat" },
            self.layout,
            self.sequence
        )
        .to_lowercase()
    }
}

fn all_scenes() -> Vec<SceneSpec> {
    let mut out = Vec::new();
    for (width, height) in [(1280, 720), (1920, 1080)] {
        for textured in [false, true] {
            for layout in [Layout::One, Layout::Four, Layout::Eight] {
                for sequence in [Sequence::StaticHead, Sequence::MovingHead] {
                    out.push(SceneSpec {
                        width,
                        height,
                        textured,
                        layout,
                        sequence,
                    });
                }
            }
            out.push(SceneSpec {
                width,
                height,
                textured,
                layout: Layout::Four,
                sequence: Sequence::LostAndFound,
            });
        }
    }
    out
}

/// A marker facing the camera (marker +z towards −z of the world), tilted by Euler angles (deg).
fn facing(rx: f64, ry: f64, rz: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_euler_angles(rx.to_radians(), ry.to_radians(), rz.to_radians())
        * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
}

fn at(x: f64, y: f64, z: f64, r: UnitQuaternion<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::new(x, y, z), r)
}

fn offset(x: f64, y: f64) -> Isometry3<f64> {
    at(x, y, 0.0, UnitQuaternion::identity())
}

/// (body name, markers (id, edge mm, body_from_marker), hmd_from_body).
type BodyLayout = (
    &'static str,
    Vec<(u32, f64, Isometry3<f64>)>,
    Isometry3<f64>,
);

fn layout_bodies(layout: Layout) -> Vec<BodyLayout> {
    let pointer = (
        "pointer",
        vec![(2, 50.0, Isometry3::identity())],
        at(130.0, -60.0, 480.0, facing(-15.0, 30.0, 40.0)),
    );
    match layout {
        Layout::One => vec![(
            "pointer",
            vec![(2, 50.0, Isometry3::identity())],
            at(30.0, 20.0, 520.0, facing(-15.0, 25.0, 30.0)),
        )],
        Layout::Four => vec![
            (
                "reference",
                vec![(0, 70.0, offset(-45.0, 0.0)), (1, 70.0, offset(45.0, 0.0))],
                at(-110.0, 40.0, 600.0, facing(20.0, 10.0, 5.0)),
            ),
            pointer,
            (
                "tool",
                vec![(3, 50.0, Isometry3::identity())],
                at(60.0, 110.0, 650.0, facing(10.0, -25.0, -20.0)),
            ),
        ],
        Layout::Eight => vec![
            (
                "reference",
                vec![
                    (0, 70.0, offset(-45.0, 45.0)),
                    (1, 70.0, offset(45.0, 45.0)),
                    (4, 70.0, offset(-45.0, -45.0)),
                    (5, 70.0, offset(45.0, -45.0)),
                ],
                at(-120.0, 30.0, 640.0, facing(20.0, 10.0, 5.0)),
            ),
            pointer,
            (
                "tool",
                vec![(3, 50.0, Isometry3::identity())],
                at(60.0, 115.0, 650.0, facing(10.0, -25.0, -20.0)),
            ),
            (
                "calibrator",
                vec![(6, 60.0, offset(-40.0, 0.0)), (7, 60.0, offset(40.0, 0.0))],
                at(40.0, -130.0, 620.0, facing(-20.0, -10.0, 0.0)),
            ),
        ],
    }
}

fn rigid_bodies(layout: Layout) -> Vec<RigidBody> {
    layout_bodies(layout)
        .into_iter()
        .map(|(name, markers, _)| RigidBody {
            name: name.to_owned(),
            kind: BodyKind::Tool,
            tracking: TrackingPolicy::Drop,
            markers: markers
                .into_iter()
                .map(|(id, edge_mm, body_from_marker)| BodyMarker {
                    marker: Marker {
                        name: format!("{name}-{id}"),
                        family: ARUCO,
                        id,
                        edge_mm,
                    },
                    body_from_marker,
                })
                .collect(),
        })
        .collect()
}

fn simulator(spec: &SceneSpec, frames: usize, without: Option<&str>) -> Simulator {
    let scale = if spec.sequence == Sequence::StaticHead {
        0.0
    } else {
        1.0
    };
    let head = HeadMotion {
        eye_mm: Point3::origin(),
        target_mm: Point3::new(0.0, 0.0, 560.0),
        sway_mm: 30.0 * scale,
        look_deg: 3.0 * scale,
        tremor_deg: 0.03 * scale,
        phases: [0.3, 1.1, 2.0, 4.2, 5.0, 0.7, 3.3, 1.9, 2.7, 4.8, 0.1, 5.9],
    };
    let bodies = layout_bodies(spec.layout)
        .into_iter()
        .filter(|(name, _, _)| Some(*name) != without)
        .map(|(name, markers, hmd_from_body)| SceneBody {
            name: name.to_owned(),
            markers: markers
                .into_iter()
                .map(|(id, edge_mm, body_from_marker)| SceneMarker {
                    name: format!("{name}-{id}"),
                    family: ARUCO,
                    id,
                    edge_mm,
                    body_from_marker,
                })
                .collect(),
            motion: Motion::Static(hmd_from_body),
            tip_in_body_mm: None,
        })
        .collect();
    let scene = Scene {
        head,
        bodies,
        background_z_mm: 900.0,
        background_seed: 17,
        hmd_from_image: None,
        dictionaries: Vec::new(),
    };
    let intrinsics = Intrinsics::from_horizontal_fov(spec.width, spec.height, 64.69).unwrap();
    let settings = SimSettings {
        seed: 5,
        frames,
        render: RenderSettings {
            noise_sigma: 2.0,
            background_texture: spec.textured,
            ..RenderSettings::default()
        },
        ..SimSettings::default()
    };
    Simulator::new(scene, intrinsics, settings).unwrap()
}

/// One frame as both sides see it, with its truth.
struct Frame {
    time_ns: i64,
    hmd_from_camera: Isometry3<f64>,
    /// (id, true corners) of every fully visible marker.
    visible: Vec<(u32, [[f64; 2]; 4])>,
}

struct RenderedScene {
    dir: PathBuf,
    intrinsics: Intrinsics,
    frames: Vec<Frame>,
}

fn pose_json(p: &Isometry3<f64>) -> Value {
    let t = p.translation.vector;
    let q = p.rotation.quaternion().coords;
    json!([t.x, t.y, t.z, q.x, q.y, q.z, q.w])
}

fn pose_from_json(v: &Value) -> Isometry3<f64> {
    let a: Vec<f64> = v
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    Isometry3::from_parts(
        Translation3::new(a[0], a[1], a[2]),
        UnitQuaternion::from_quaternion(Quaternion::new(a[6], a[3], a[4], a[5])),
    )
}

/// Renders the scene's frames into `dir` (raw grey files and `truth.json`), or reads them back
/// when `dir` holds this very scene.
fn render_scene(spec: &SceneSpec, frames: usize, root: &Path) -> RenderedScene {
    let key = spec.key(frames);
    let dir = root.join(&key);
    let intrinsics = Intrinsics::from_horizontal_fov(spec.width, spec.height, 64.69).unwrap();
    let truth_path = dir.join("truth.json");
    if let Ok(text) = std::fs::read_to_string(&truth_path) {
        let truth: Value = serde_json::from_str(&text).unwrap();
        if truth["key"] == key.as_str() {
            let frames = truth["frames"]
                .as_array()
                .unwrap()
                .iter()
                .map(|f| Frame {
                    time_ns: f["time_ns"].as_i64().unwrap(),
                    hmd_from_camera: pose_from_json(&f["hmd_from_camera"]),
                    visible: f["visible"]
                        .as_array()
                        .unwrap()
                        .iter()
                        .map(|m| {
                            let c: Vec<f64> = m["corners"]
                                .as_array()
                                .unwrap()
                                .iter()
                                .map(|x| x.as_f64().unwrap())
                                .collect();
                            (
                                m["id"].as_u64().unwrap() as u32,
                                [[c[0], c[1]], [c[2], c[3]], [c[4], c[5]], [c[6], c[7]]],
                            )
                        })
                        .collect(),
                })
                .collect();
            return RenderedScene {
                dir,
                intrinsics,
                frames,
            };
        }
    }
    std::fs::create_dir_all(&dir).unwrap();
    let started = Instant::now();
    let with_all = simulator(spec, frames, None);
    let without_pointer =
        (spec.sequence == Sequence::LostAndFound).then(|| simulator(spec, frames, Some("pointer")));
    let mut out = Vec::new();
    let mut truth_frames = Vec::new();
    for i in 0..frames {
        let away = (frames / 3..2 * frames / 3).contains(&i);
        let sim = match (&without_pointer, away) {
            (Some(s), true) => s,
            _ => &with_all,
        };
        let frame = sim.frame(i);
        std::fs::write(dir.join(format!("{i:05}.gray")), &frame.image.data).unwrap();
        let visible: Vec<(u32, [[f64; 2]; 4])> = frame
            .truth
            .bodies
            .iter()
            .flat_map(|b| &b.markers)
            .filter(|m| m.fully_visible())
            .map(|m| (m.id, m.corners_px))
            .collect();
        truth_frames.push(json!({
            "time_ns": frame.capture_time_ns,
            "hmd_from_camera": pose_json(&frame.reported_hmd_from_camera),
            "visible": visible.iter().map(|(id, c)| json!({
                "id": id,
                "corners": c.iter().flatten().collect::<Vec<_>>(),
            })).collect::<Vec<_>>(),
        }));
        out.push(Frame {
            time_ns: frame.capture_time_ns,
            hmd_from_camera: frame.reported_hmd_from_camera,
            visible,
        });
    }
    std::fs::write(
        &truth_path,
        serde_json::to_string(&json!({"key": key, "frames": truth_frames})).unwrap(),
    )
    .unwrap();
    eprintln!(
        "rendered {} ({frames} frames) in {:.1} s",
        spec.name(),
        started.elapsed().as_secs_f64()
    );
    RenderedScene {
        dir,
        intrinsics,
        frames: out,
    }
}

/// The OpenCV 5.1 child process.
struct Peer {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
    hello: Value,
}

impl Peer {
    fn start(python: &Path) -> Peer {
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/opencv5_peer.py");
        let mut child = Command::new(python)
            .arg(&script)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("starting {} {}: {e}", python.display(), script.display()));
        let stdin = child.stdin.take().unwrap();
        let mut stdout = BufReader::new(child.stdout.take().unwrap());
        let mut line = String::new();
        stdout.read_line(&mut line).unwrap();
        let hello: Value = serde_json::from_str(&line)
            .unwrap_or_else(|e| panic!("OpenCV peer said {line:?}: {e}"));
        Peer {
            child,
            stdin,
            stdout,
            hello,
        }
    }

    fn ask(&mut self, request: Value) -> Value {
        writeln!(self.stdin, "{request}").unwrap();
        self.stdin.flush().unwrap();
        let mut line = String::new();
        self.stdout.read_line(&mut line).unwrap();
        let answer: Value = serde_json::from_str(&line)
            .unwrap_or_else(|e| panic!("OpenCV peer answered {line:?}: {e}"));
        if let Some(e) = answer.get("error") {
            panic!("OpenCV peer: {e}");
        }
        answer
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        let _ = writeln!(self.stdin, "{}", json!({"quit": true}));
        let _ = self.stdin.flush();
        let _ = self.child.wait();
    }
}

/// The venv's python: `SURGNAV_OPENCV5_PYTHON`, else made by `deploy/python-peers.sh`.
fn python() -> PathBuf {
    if let Ok(p) = std::env::var("SURGNAV_OPENCV5_PYTHON") {
        return PathBuf::from(p);
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let out = Command::new("bash")
        .arg("deploy/python-peers.sh")
        .current_dir(&root)
        .env("SURGNAV_PEERS_REQUIREMENTS", "deploy/bench-peers.txt")
        .env("SURGNAV_PEERS_VENV", "target/bench-peers")
        .stderr(Stdio::inherit())
        .output()
        .expect("running deploy/python-peers.sh");
    assert!(out.status.success(), "deploy/python-peers.sh failed");
    PathBuf::from(String::from_utf8(out.stdout).unwrap().trim())
}

#[derive(Default)]
struct Side {
    times_ms: Vec<f64>,
    /// The tracker's own stage times per frame, ms: detection, refinement, pose.
    stages_ms: [Vec<f64>; 3],
    found: usize,
    false_detections: usize,
    corner_sq: f64,
    corners: usize,
}

impl Side {
    /// Matches found markers (id, corners) against the frame's visible ones.
    fn score(&mut self, frame: &Frame, found: &[(u32, [[f64; 2]; 4])]) {
        for (id, corners) in found {
            let c = centre(corners);
            match frame
                .visible
                .iter()
                .find(|(vid, truth)| vid == id && distance(c, centre(truth)) < SAME_MARKER_PX)
            {
                Some((_, truth)) => {
                    self.found += 1;
                    for (p, q) in corners.iter().zip(truth) {
                        self.corner_sq += (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2);
                        self.corners += 1;
                    }
                }
                None => self.false_detections += 1,
            }
        }
    }
    fn percentile(&self, q: f64) -> f64 {
        percentile(&self.times_ms, q)
    }
    fn corner_rms(&self) -> f64 {
        (self.corner_sq / self.corners.max(1) as f64).sqrt()
    }
}

/// The `q` quantile (0..=1), linear between ranks.
fn percentile(times_ms: &[f64], q: f64) -> f64 {
    let mut t = times_ms.to_vec();
    t.sort_by(f64::total_cmp);
    if t.is_empty() {
        return f64::NAN;
    }
    let rank = q * (t.len() - 1) as f64;
    let (lo, hi) = (rank.floor() as usize, rank.ceil() as usize);
    t[lo] + (t[hi] - t[lo]) * (rank - lo as f64)
}

fn centre(c: &[[f64; 2]; 4]) -> [f64; 2] {
    [
        c.iter().map(|p| p[0]).sum::<f64>() / 4.0,
        c.iter().map(|p| p[1]).sum::<f64>() / 4.0,
    ]
}

fn distance(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

struct Args {
    frames: usize,
    only: Vec<String>,
    baseline: bool,
    repeat: usize,
    keep_frames: bool,
}

fn args() -> Args {
    let mut a = Args {
        frames: 150,
        only: Vec::new(),
        baseline: true,
        repeat: 1,
        keep_frames: false,
    };
    let mut it = std::env::args().skip(1);
    while let Some(arg) = it.next() {
        match arg.as_str() {
            "--frames" => a.frames = it.next().and_then(|v| v.parse().ok()).expect("--frames N"),
            "--only" => a.only.push(it.next().expect("--only TEXT")),
            "--repeat" => a.repeat = it.next().and_then(|v| v.parse().ok()).expect("--repeat R"),
            "--no-baseline" => a.baseline = false,
            "--keep-frames" => a.keep_frames = true,
            "--bench" => {} // cargo bench passes it
            other => panic!("unknown argument {other:?}"),
        }
    }
    a
}

fn main() {
    let args = args();
    let root =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../target/bench-frames/against_opencv5");
    let mut peer = args.baseline.then(|| Peer::start(&python()));
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!(
        "# tracker against {}, {} frames a scene, repeat {}, load average at start: {}",
        peer.as_ref().map_or("no baseline".to_owned(), |p| format!(
            "OpenCV {} ({} threads)",
            p.hello["opencv"].as_str().unwrap_or("?"),
            p.hello["threads"]
        )),
        args.frames,
        args.repeat,
        load.split_whitespace()
            .take(3)
            .collect::<Vec<_>>()
            .join(" ")
    );
    println!(
        "| scene | tracker median / p99 / max ms | OpenCV 5.1 median / p99 / max ms | median ratio (≤ 0.333) | tracker p99 / OpenCV median (≤ 0.667) | full-frame searches: all families / missing bodies' / lost bodies' | tracker detect / refine / pose median ms | recall tracker / OpenCV | false tracker / OpenCV | corner RMS px tracker / OpenCV |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    let (mut met_median, mut met_p99, mut scenes) = (0, 0, 0);
    for spec in all_scenes() {
        let name = spec.name();
        if !args.only.is_empty() && !args.only.iter().any(|o| name.contains(o.as_str())) {
            continue;
        }
        let rendered = render_scene(&spec, args.frames, &root);
        let bodies = rigid_bodies(spec.layout);
        if let Some(peer) = peer.as_mut() {
            let [fx, fy] = rendered.intrinsics.focal_px();
            let [cx, cy] = rendered.intrinsics.principal_point_px();
            let markers: Vec<Value> = bodies
                .iter()
                .flat_map(|b| &b.markers)
                .map(|m| json!({"id": m.marker.id, "edge_mm": m.marker.edge_mm}))
                .collect();
            peer.ask(json!({"scene": {
                "dir": rendered.dir,
                "width": spec.width,
                "height": spec.height,
                "frames": rendered.frames.len(),
                "camera_matrix": [fx, fy, cx, cy],
                "dictionary": OPENCV_DICTIONARY,
                "markers": markers,
            }}));
        }
        let images: Vec<Vec<u8>> = (0..rendered.frames.len())
            .map(|i| std::fs::read(rendered.dir.join(format!("{i:05}.gray"))).unwrap())
            .collect();
        let (mut ours, mut theirs) = (Side::default(), Side::default());
        let mut visible = 0;
        let mut full_searches = [0; 3];
        for _ in 0..args.repeat {
            let mut tracker = Tracker::from_bodies(&bodies, TrackerOptions::default()).unwrap();
            for (i, frame) in rendered.frames.iter().enumerate() {
                visible += frame.visible.len();
                let view =
                    GrayImageView::new(spec.width, spec.height, spec.width as usize, &images[i])
                        .unwrap();
                let t = Instant::now();
                let result = tracker
                    .process(
                        &view,
                        &rendered.intrinsics,
                        frame.time_ns,
                        Some(&frame.hmd_from_camera),
                    )
                    .unwrap();
                ours.times_ms.push(t.elapsed().as_secs_f64() * 1e3);
                let timings = result.timings;
                for (k, us) in [timings.detect_us, timings.refine_us, timings.pose_us]
                    .into_iter()
                    .enumerate()
                {
                    ours.stages_ms[k].push(us as f64 / 1e3);
                }
                match result.search {
                    Search::FullFrame => full_searches[0] += 1,
                    Search::RegionsAndFullFrameFor { .. } => full_searches[1] += 1,
                    Search::RegionsThenFullFrame(_) => full_searches[2] += 1,
                    Search::Regions(_) => {}
                }
                let found: Vec<(u32, [[f64; 2]; 4])> = result
                    .bodies
                    .iter()
                    .flat_map(|b| &b.markers)
                    .map(|m| (m.id, m.corners_px))
                    .collect();
                ours.score(frame, &found);
                if let Some(peer) = peer.as_mut() {
                    let answer = peer.ask(json!({"frame": i}));
                    theirs
                        .times_ms
                        .push(answer["total_us"].as_f64().unwrap() / 1e3);
                    let found: Vec<(u32, [[f64; 2]; 4])> = answer["markers"]
                        .as_array()
                        .unwrap()
                        .iter()
                        .map(|m| {
                            let c: Vec<Vec<f64>> =
                                serde_json::from_value(m["corners"].clone()).unwrap();
                            (
                                m["id"].as_u64().unwrap() as u32,
                                [
                                    [c[0][0], c[0][1]],
                                    [c[1][0], c[1][1]],
                                    [c[2][0], c[2][1]],
                                    [c[3][0], c[3][1]],
                                ],
                            )
                        })
                        .collect();
                    theirs.score(frame, &found);
                }
            }
        }
        if !args.keep_frames {
            std::fs::remove_dir_all(&rendered.dir).unwrap();
        }
        let (om, op, ox) = (
            ours.percentile(0.5),
            ours.percentile(0.99),
            ours.percentile(1.0),
        );
        let (tm, tp, tx) = (
            theirs.percentile(0.5),
            theirs.percentile(0.99),
            theirs.percentile(1.0),
        );
        let (median_ratio, p99_ratio) = (om / tm, op / tm);
        scenes += 1;
        met_median += usize::from(median_ratio <= 1.0 / 3.0);
        met_p99 += usize::from(p99_ratio <= 2.0 / 3.0);
        let recall = |s: &Side| s.found as f64 / visible.max(1) as f64;
        println!(
            "| {name} | {om:.2} / {op:.2} / {ox:.2} | {tm:.2} / {tp:.2} / {tx:.2} | {median_ratio:.3} | {p99_ratio:.3} | {} / {} / {} of {} | {:.2} / {:.2} / {:.2} | {:.3} / {:.3} | {} / {} | {:.3} / {:.3} |",
            full_searches[0],
            full_searches[1],
            full_searches[2],
            ours.times_ms.len(),
            percentile(&ours.stages_ms[0], 0.5),
            percentile(&ours.stages_ms[1], 0.5),
            percentile(&ours.stages_ms[2], 0.5),
            recall(&ours),
            recall(&theirs),
            ours.false_detections,
            theirs.false_detections,
            ours.corner_rms(),
            theirs.corner_rms(),
        );
    }
    if peer.is_some() {
        println!(
            "\nmedian target met in {met_median} of {scenes} scenes; p99 target met in {met_p99} of {scenes}"
        );
    }
}
