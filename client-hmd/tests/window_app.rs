#![allow(clippy::unwrap_used, clippy::expect_used)] // tests
//! The app in a window on a virtual X display (Xvfb) against a real server: `surgnav-server
//! serve` started here, `surgnav-hmd --replay` of a simulated sequence with `--display window`,
//! screenshots taken by the app (`--screenshot-every-s`, PNG with a JSON sidecar of what the
//! frame showed). The screen shows the camera image, the connection, the reference tracked and
//! the banner saying no registration is in force; once the server is killed, every frame drawn
//! from an answer older than the silence cap shows the degraded state (red banner, bodies lost,
//! overlay withdrawn).
//!
//! Needs `surgnav-server` built beside `surgnav-hmd` (`cargo build -p surgnav-server`; the
//! workspace build does it), Xvfb and a Vulkan driver; fails, naming them, without.
//! The geometry of the overlay over the frame is checked headless in `see_through.rs`.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use surgnav_sim::ScenarioKind;
use surgnav_sim::camera::CameraPreset;
use surgnav_sim::cli::SimArgs;

/// The display loop's silence cap (`surgnav_render::display::DEFAULT_SILENCE_CAP_S`).
const SILENCE_CAP_S: f64 = surgnav_render::display::DEFAULT_SILENCE_CAP_S;
/// Safety net for each wait (never slept on unless something is broken): a loaded 2-core
/// machine renders this window in software.
const WAIT: Duration = Duration::from_secs(120);
/// Frames in the replayed sequence (played in a loop).
const FRAMES: usize = 20;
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

fn server_binary() -> PathBuf {
    let path = Path::new(env!("CARGO_BIN_EXE_surgnav-hmd")).with_file_name("surgnav-server");
    assert!(
        path.exists(),
        "{} is missing: build it with `cargo build -p surgnav-server` (same target directory)",
        path.display()
    );
    path
}

/// Starts the server; returns it and its pairing string (read from its stdout).
fn server(state: &Path) -> (Running, String) {
    let mut child = Command::new(server_binary())
        .args(["serve", "--config"])
        .arg(example("minimal.toml"))
        .arg("--state-dir")
        .arg(state)
        .args([
            "--quic-listen",
            "127.0.0.1:0",
            "--console-listen",
            "127.0.0.1:0",
            "--control-listen",
            "127.0.0.1:0",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let stdout = BufReader::new(child.stdout.take().unwrap());
    let pairing = stdout
        .lines()
        .map(Result::unwrap)
        .find_map(|l| l.strip_prefix("pairing: ").map(str::to_owned))
        .expect("the server printed no pairing string");
    (Running(child), pairing)
}

fn write_sequence(out: &Path) {
    let config = example("minimal.toml");
    let mut args = SimArgs::new(ScenarioKind::HeadMotion, config).unwrap();
    args.out = out.to_owned();
    args.frames = FRAMES;
    args.camera = CameraPreset::Hl2Pv760x428;
    args.supersample = 1;
    surgnav_sim::cli::run(&args).unwrap();
}

/// The `index`th frame's reported `hmd_from_camera` (row-major 4x4) in `frames.jsonl`.
fn reported_pose(sequence: &Path, index: usize) -> Vec<Vec<f64>> {
    let text = std::fs::read_to_string(sequence.join("frames.jsonl")).unwrap();
    let line = text.lines().nth(index).unwrap();
    let record: serde_json::Value = serde_json::from_str(line).unwrap();
    serde_json::from_value(record["hmd_from_camera"].clone()).unwrap()
}

/// Screenshot sidecars in `dir` not yet seen, in order.
fn new_shots(dir: &Path, seen: &mut usize) -> Vec<(PathBuf, serde_json::Value)> {
    let mut names: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension().is_some_and(|x| x == "json") && !p.to_string_lossy().contains(".partial.")
        })
        .collect();
    names.sort();
    let fresh: Vec<_> = names
        .into_iter()
        .skip(*seen)
        .map(|p| {
            let json = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
            (p, json)
        })
        .collect();
    *seen += fresh.len();
    fresh
}

fn texts(shot: &serde_json::Value) -> Vec<String> {
    shot["texts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t.as_str().unwrap().to_owned())
        .collect()
}

/// Waits until a screenshot satisfies `accept` (returns its PNG and sidecar); checks `each` on
/// every one seen meanwhile.
fn wait_for_shot(
    dir: &Path,
    seen: &mut usize,
    app: &mut Running,
    mut each: impl FnMut(&serde_json::Value),
    accept: impl Fn(&serde_json::Value) -> bool,
) -> (PathBuf, serde_json::Value) {
    let start = Instant::now();
    loop {
        for (path, shot) in new_shots(dir, seen) {
            each(&shot);
            if accept(&shot) {
                return (path.with_extension("png"), shot);
            }
        }
        if let Some(status) = app.0.try_wait().unwrap() {
            panic!("the app exited ({status}) before the expected screen");
        }
        assert!(start.elapsed() < WAIT, "no such screen within {WAIT:?}");
        std::thread::sleep(POLL);
    }
}

#[test]
fn the_window_shows_the_camera_and_tracking_then_the_degraded_state_when_the_server_dies() {
    let dir = tempfile::tempdir().unwrap();
    let sequence = dir.path().join("sequence");
    let state = dir.path().join("state");
    let shots = dir.path().join("shots");
    std::fs::create_dir_all(&shots).unwrap();
    write_sequence(&sequence);
    let (_xvfb, display) = xvfb();
    let (mut server, pairing) = server(&state);
    let log = std::fs::File::create(dir.path().join("hmd.log")).unwrap();
    let mut app = Running(
        Command::new(env!("CARGO_BIN_EXE_surgnav-hmd"))
            .args(["--pair", &pairing, "--token-file"])
            .arg(state.join("device.token"))
            .args(["--device-id", "window-test", "--replay"])
            .arg(&sequence)
            .args(["--loop", "--display", "window", "--config"])
            .arg(example("minimal.toml"))
            .arg("--screenshots")
            .arg(&shots)
            .args(["--screenshot-every-s", "0.25"])
            .env("DISPLAY", &display)
            .env_remove("WAYLAND_DISPLAY")
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .unwrap(),
    );
    let mut seen = 0;
    let (png, connected) = wait_for_shot(
        &shots,
        &mut seen,
        &mut app,
        |_| {},
        |shot| {
            let t = texts(shot);
            // Tracked, or held for the answer's age on a loaded machine: seen, either way.
            t.iter().any(|l| l.starts_with("server: connected"))
                && t.iter()
                    .any(|l| l == "reference TRACKED" || l.starts_with("reference EXTENDED"))
        },
    );
    let t = texts(&connected);
    // The minimal application has no registration: the banner says so, and only that (or,
    // the reference held for the answer's age on a loaded machine, that it is hidden).
    let alarms: Vec<&str> = connected["alarms"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a.as_str().unwrap())
        .collect();
    assert!(
        alarms == ["REGISTRATION NOT IN FORCE: no model shown"]
            || (alarms.len() == 1 && alarms[0].starts_with("REFERENCE reference HIDDEN")),
        "{connected}"
    );
    assert!(t.iter().any(|l| l == "registration: not in force"), "{t:?}");
    assert!(t.iter().any(|l| l.starts_with("latency: answer ")), "{t:?}");
    assert!(
        t.iter()
            .any(|l| l.starts_with("display: synchronised, frame ")),
        "{t:?}"
    );
    assert_eq!(connected["timing"], "synchronised");
    assert_eq!(
        connected["frame_sequence"], connected["update_sequence"],
        "synchronised: the frame shown is the one answered"
    );
    // ... drawn from that frame's reported camera pose (the replay loops over the sequence).
    let sequence_number = connected["frame_sequence"].as_u64().unwrap();
    let reported = reported_pose(&sequence, (sequence_number - 1) as usize % FRAMES);
    let drawn: Vec<Vec<f64>> = serde_json::from_value(connected["hmd_from_eye"].clone()).unwrap();
    for (r, row) in drawn.iter().enumerate() {
        for (c, value) in row.iter().enumerate() {
            assert!(
                (value - reported[r][c]).abs() < 1e-9,
                "hmd_from_eye {drawn:?} is not frame {sequence_number}'s pose {reported:?}"
            );
        }
    }
    // The camera image is on screen: grey pixels of many levels, not the clear colour.
    let image = image::open(&png).unwrap().to_rgba8();
    assert_eq!(image.dimensions(), (760, 428));
    let levels: std::collections::BTreeSet<u8> = image
        .pixels()
        .filter(|p| p.0[0] == p.0[1] && p.0[1] == p.0[2])
        .map(|p| p.0[0])
        .collect();
    assert!(
        levels.len() > 50,
        "no camera image: {} grey levels",
        levels.len()
    );

    // Kill the server: no Goodbye, no more answers.
    server.0.kill().unwrap();
    server.0.wait().unwrap();
    let mut checked = 0;
    let (png, degraded) = wait_for_shot(
        &shots,
        &mut seen,
        &mut app,
        |shot| {
            // Every frame drawn from an answer older than the cap is degraded.
            let (Some(now), Some(captured)) = (
                shot["now_ns"].as_i64(),
                shot["update_capture_time_ns"].as_i64(),
            ) else {
                return;
            };
            if (now - captured) as f64 / 1e9 > SILENCE_CAP_S {
                checked += 1;
                assert!(
                    shot["alarm"]
                        .as_str()
                        .is_some_and(|a| a.starts_with("NO SERVER ANSWER FOR")),
                    "{shot}"
                );
                assert!(
                    texts(shot).iter().any(|l| l.starts_with("reference LOST")),
                    "{shot}"
                );
            }
        },
        |shot| {
            shot["alarm"]
                .as_str()
                .is_some_and(|a| a.starts_with("NO SERVER ANSWER FOR"))
        },
    );
    assert!(checked >= 1);
    assert_eq!(degraded["registration_shown"], false);
    // The red banner across the top of the screenshot itself.
    let image = image::open(&png).unwrap().to_rgba8();
    let banner = image.get_pixel(image.width() - 3, 2).0;
    assert!(
        banner[0] > 200 && banner[1] < 80 && banner[2] < 120,
        "{banner:?}"
    );
}
