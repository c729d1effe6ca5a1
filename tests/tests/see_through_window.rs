#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic
//! The headset app's video see-through window, end to end over real sockets: `surgnav-hmd
//! --replay` of a simulated sequence (a moving head, a distorted lens, a jittered SLAM pose)
//! with `--display window` on a virtual X display (Xvfb), against a stream server whose
//! processor answers each frame as an exact tracker would (the frame's reported camera pose
//! composed with the simulator's true camera-to-reference pose and a registration). In the
//! screenshots the app takes (synchronised mode), the model's silhouette lies within 2 px of
//! its projection with the frame's **true** camera pose, so what is measured is the app's
//! display path (frame pairing, pose, intrinsics, undistorted background), not the tracker.
//!
//! Needs `surgnav-hmd` built in the same target directory (`cargo build -p surgnav-hmd`), Xvfb
//! and a Vulkan driver; fails, naming them, without.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion};
use surgnav_config::Convention;
use surgnav_config::mesh::load_mesh;
use surgnav_core::camera::Intrinsics;
use surgnav_core::frame::CameraFrame;
use surgnav_core::update::{BodyUpdate, PoseQuality, TrackingState, TrackingUpdate};
use surgnav_hmd::source::surgnav_sim::ScenarioKind;
use surgnav_hmd::source::surgnav_sim::camera::CameraPreset;
use surgnav_hmd::source::surgnav_sim::cli::SimArgs;
use surgnav_sequence::records::{GroundTruthRecord, isometry_from_matrix};
use surgnav_server::stream::{FrameError, FrameProcessor};
use surgnav_tests::{TOKEN, config, start};

/// The bound: the overlay within 2 px of the true projection.
const OVERLAY_TOLERANCE_PX: i64 = 2;
/// Share of the true silhouette that the status text may cover (it is drawn over the model).
const COVERED_SHARE: f64 = 0.03;
/// Frames in the replayed sequence (played in a loop).
const FRAMES: usize = 12;
/// Screenshots checked.
const SHOTS: usize = 3;
/// Safety net for the wait (never slept on unless something is broken): a loaded 2-core
/// machine renders this window in software.
const WAIT: Duration = Duration::from_secs(120);
/// How often the test looks for new screenshots (polling a folder, not a wait for anything).
const POLL: Duration = Duration::from_millis(100);

fn example(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../config/examples")
        .join(name)
}

/// Kills the child when dropped (a failed assertion leaves nothing running).
struct Running(Child);

impl Drop for Running {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn xvfb() -> (Running, String) {
    let mut xvfb = Command::new("Xvfb")
        .args(["-displayfd", "1", "-screen", "0", "1024x768x24", "-nolisten", "tcp"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| {
            panic!("cannot start Xvfb ({e}); install it: apt-get install xvfb (deploy/install-deps.sh does)")
        });
    let mut line = String::new();
    BufReader::new(xvfb.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    (Running(xvfb), format!(":{}", line.trim()))
}

fn hmd_binary() -> PathBuf {
    // target/debug/deps/see_through_window-… → target/debug/surgnav-hmd
    let exe = std::env::current_exe().unwrap();
    let path = exe
        .parent()
        .and_then(Path::parent)
        .unwrap()
        .join("surgnav-hmd");
    assert!(
        path.exists(),
        "{} is missing: build it with `cargo build -p surgnav-hmd` (same target directory)",
        path.display()
    );
    path
}

fn write_sequence(out: &Path) {
    let config = example("minimal.toml");
    let mut args = SimArgs::new(ScenarioKind::HeadMotion, config).unwrap();
    args.out = out.to_owned();
    args.frames = FRAMES;
    args.camera = CameraPreset::Hl2Pv760x428;
    args.supersample = 1;
    args.distortion = Some(vec![-0.12, 0.05, 0.001, -0.0005]);
    args.head_motion = 3.0;
    args.slam_jitter_mm = 2.0;
    surgnav_hmd::source::surgnav_sim::cli::run(&args).unwrap();
}

fn ground_truth(folder: &Path) -> Vec<GroundTruthRecord> {
    std::fs::read_to_string(folder.join("ground_truth.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// Where the model sits on the patient reference (the registration, in the reference's frame).
fn reference_from_image() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(10.0, -20.0, -70.0),
        UnitQuaternion::from_euler_angles(0.3, -0.4, 0.2),
    )
}

/// The true camera-to-reference pose of each frame of the sequence.
fn camera_from_reference(truth: &[GroundTruthRecord]) -> Vec<Isometry3<f64>> {
    truth
        .iter()
        .map(|gt| {
            let hmd_from_camera = isometry_from_matrix(&gt.hmd_from_camera).unwrap();
            let reference = gt.bodies.iter().find(|b| b.name == "reference").unwrap();
            hmd_from_camera.inverse() * isometry_from_matrix(&reference.hmd_from_body).unwrap()
        })
        .collect()
}

/// Answers frame `sequence` (the replay's frame `(sequence − 1) mod FRAMES`) as an exact
/// tracker would, in the headset's world as the headset reported it.
struct ExactTracker {
    camera_from_reference: Arc<Vec<Isometry3<f64>>>,
}

impl FrameProcessor for ExactTracker {
    fn process(
        &mut self,
        frame: CameraFrame,
        _: &Intrinsics,
    ) -> Result<TrackingUpdate, FrameError> {
        let index = (frame.sequence.max(1) - 1) as usize % self.camera_from_reference.len();
        let hmd_from_reference = frame.hmd_from_camera * self.camera_from_reference[index];
        Ok(TrackingUpdate {
            frame_sequence: frame.sequence,
            capture_time_ns: frame.capture_time_ns,
            hmd_from_image: Some(hmd_from_reference * reference_from_image()),
            bodies: vec![BodyUpdate {
                body_id: "reference".to_owned(),
                state: TrackingState::Tracked,
                hmd_from_body: Some(hmd_from_reference),
                quality: PoseQuality::default(),
            }],
            tools: Vec::new(),
            timings: Default::default(),
            frames_dropped: 0,
            server_receive_ns: 0,
            server_send_ns: 0,
            camera_world_pose: Default::default(),
        })
    }
}

/// The application the app draws: the minimal one's bodies, its cube in flat magenta (found
/// by colour over the camera image).
fn write_application(dir: &Path) -> PathBuf {
    let minimal = std::fs::read_to_string(example("minimal.toml")).unwrap();
    let cube = example("meshes/cube.stl");
    let models_at = minimal.find("[[models]]").unwrap();
    let text = format!(
        "{}[[models]]\nname = \"cube\"\nfile = {:?}\nconvention = \"LPS\"\ncolour = \"#ff00ff\"\nmaterial = \"unlit\"\n",
        &minimal[..models_at],
        cube.to_str().unwrap()
    );
    let path = dir.join("app.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// Independent CPU rasterisation of the model's silhouette with a pinhole (pixel centres at
/// integers, either winding).
fn cpu_silhouette(intrinsics: &Intrinsics, eye_from_image: &Isometry3<f64>) -> Vec<bool> {
    let mesh = load_mesh(&example("meshes/cube.stl"))
        .unwrap()
        .to_lps(Convention::Lps);
    let (w, h) = (intrinsics.width_px(), intrinsics.height_px());
    let [fx, fy] = intrinsics.focal_px();
    let [cx, cy] = intrinsics.principal_point_px();
    let projected: Vec<[f64; 2]> = mesh
        .positions_mm
        .iter()
        .map(|p| {
            let e: Point3<f64> = eye_from_image * p;
            [fx * e.x / e.z + cx, fy * e.y / e.z + cy]
        })
        .collect();
    let edge = |p: [f64; 2], q: [f64; 2], r: [f64; 2]| {
        (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])
    };
    let mut out = vec![false; (w * h) as usize];
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| projected[i as usize]);
        let area = edge(a, b, c);
        if area.abs() < 1e-12 {
            continue;
        }
        let lo_x = a[0].min(b[0]).min(c[0]).floor().max(0.0) as u32;
        let hi_x = a[0].max(b[0]).max(c[0]).ceil().min(f64::from(w) - 1.0) as u32;
        let lo_y = a[1].min(b[1]).min(c[1]).floor().max(0.0) as u32;
        let hi_y = a[1].max(b[1]).max(c[1]).ceil().min(f64::from(h) - 1.0) as u32;
        for y in lo_y..=hi_y {
            for x in lo_x..=hi_x {
                let p = [f64::from(x), f64::from(y)];
                let ws = [edge(b, c, p), edge(c, a, p), edge(a, b, p)];
                if ws.iter().all(|&v| v * area.signum() >= 0.0) {
                    out[(y * w + x) as usize] = true;
                }
            }
        }
    }
    out
}

/// Pixels of `a` with no pixel of `b` within `radius` px (chessboard distance).
fn far_from(a: &[bool], b: &[bool], width: u32, radius: i64) -> Vec<(u32, u32)> {
    let height = (a.len() / width as usize) as i64;
    let w = i64::from(width);
    a.iter()
        .enumerate()
        .filter(|(_, m)| **m)
        .map(|(i, _)| ((i as i64 % w), (i as i64 / w)))
        .filter(|&(x, y)| {
            !(-radius..=radius).any(|dy| {
                (-radius..=radius).any(|dx| {
                    let (nx, ny) = (x + dx, y + dy);
                    nx >= 0 && ny >= 0 && nx < w && ny < height && b[(ny * w + nx) as usize]
                })
            })
        })
        .map(|(x, y)| (x as u32, y as u32))
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_window_draws_the_model_within_2_px_of_its_true_projection_over_the_camera_image() {
    let dir = tempfile::tempdir().unwrap();
    let sequence = dir.path().join("sequence");
    let shots = dir.path().join("shots");
    std::fs::create_dir_all(&shots).unwrap();
    write_sequence(&sequence);
    let truth = camera_from_reference(&ground_truth(&sequence));
    assert_eq!(truth.len(), FRAMES);
    let application = write_application(dir.path());
    let intrinsics = surgnav_hmd::source::ReplaySource::open(&sequence, false)
        .map(|s| surgnav_hmd::source::CameraSource::camera(&s).intrinsics)
        .unwrap();
    let (width, height) = (intrinsics.width_px(), intrinsics.height_px());

    let truth = Arc::new(truth);
    let server = start(config(), {
        let truth = Arc::clone(&truth);
        move |_: &str| {
            Box::new(ExactTracker {
                camera_from_reference: Arc::clone(&truth),
            }) as Box<dyn FrameProcessor>
        }
    })
    .await;
    let token = dir.path().join("device.token");
    std::fs::write(&token, TOKEN).unwrap();
    let (_xvfb, display) = xvfb();
    let log = std::fs::File::create(dir.path().join("hmd.log")).unwrap();
    let mut app = Running(
        Command::new(hmd_binary())
            .args(["--server", &server.address.to_string()])
            .args(["--fingerprint", &server.fingerprint.to_string()])
            .arg("--token-file")
            .arg(&token)
            .args(["--device-id", "see-through-window", "--replay"])
            .arg(&sequence)
            .args(["--loop", "--fps", "10", "--display", "window", "--config"])
            .arg(&application)
            .arg("--screenshots")
            .arg(&shots)
            .args(["--screenshot-every-s", "0.3"])
            .env("DISPLAY", &display)
            .env_remove("WAYLAND_DISPLAY")
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .unwrap(),
    );

    let start_time = Instant::now();
    let mut seen = std::collections::BTreeSet::new();
    let mut checked = 0;
    while checked < SHOTS {
        assert!(
            start_time.elapsed() < WAIT,
            "{checked} of {SHOTS} screenshots with the model shown within {WAIT:?}; the app's log: {}",
            std::fs::read_to_string(dir.path().join("hmd.log")).unwrap_or_default()
        );
        if let Some(status) = app.0.try_wait().unwrap() {
            panic!("the app exited ({status})");
        }
        let mut sidecars: Vec<PathBuf> = std::fs::read_dir(&shots)
            .unwrap()
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.extension().is_some_and(|x| x == "json")
                    && !p.to_string_lossy().contains(".partial.")
                    && !seen.contains(p)
            })
            .collect();
        sidecars.sort();
        for sidecar in sidecars {
            seen.insert(sidecar.clone());
            let shot: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&sidecar).unwrap()).unwrap();
            if shot["registration_shown"] != true {
                continue;
            }
            assert_eq!(shot["timing"], "synchronised");
            let sequence_number = shot["frame_sequence"].as_u64().unwrap();
            assert_eq!(
                shot["update_sequence"], sequence_number,
                "synchronised: the frame shown is the one answered"
            );
            let index = (sequence_number - 1) as usize % FRAMES;
            let eye_from_image = truth[index] * reference_from_image();
            let expected = cpu_silhouette(&intrinsics, &eye_from_image);
            let area = expected.iter().filter(|m| **m).count();
            assert!(area > 2_000, "the cube is too small to judge: {area} px");

            let image = image::open(sidecar.with_extension("png"))
                .unwrap()
                .to_rgba8();
            assert_eq!(image.dimensions(), (width, height));
            let drawn: Vec<bool> = image
                .pixels()
                .map(|p| p.0[0].abs_diff(255) <= 8 && p.0[1] <= 8 && p.0[2].abs_diff(255) <= 8)
                .collect();
            let stray = far_from(&drawn, &expected, width, OVERLAY_TOLERANCE_PX);
            assert!(
                stray.is_empty(),
                "frame {sequence_number}: {} drawn pixels off the true silhouette, e.g. {:?}",
                stray.len(),
                stray.first()
            );
            let missed = far_from(&expected, &drawn, width, OVERLAY_TOLERANCE_PX);
            assert!(
                (missed.len() as f64) < COVERED_SHARE * area as f64,
                "frame {sequence_number}: {} of {area} true silhouette pixels not drawn, e.g. {:?}",
                missed.len(),
                missed.first()
            );
            checked += 1;
        }
        tokio::time::sleep(POLL).await;
    }
    drop(app);
    server.stop().await;
}
