//! The headset's camera sources against surgnav-sim: a replay of a folder
//! the simulator wrote sends the recorded poses and images; a damaged folder
//! is refused naming the file (and line); the synthetic camera sends the
//! pose and intrinsics the simulated headset reports, never the truth.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests

use std::path::{Path, PathBuf};

use clap::Parser;
#[cfg(feature = "sim")]
use surgnav_hmd::source::SimSource;
use surgnav_hmd::source::{CameraSource, ReplaySource};
use surgnav_sequence::records::FrameRecord;
use surgnav_sequence::{load_gray, read_frames};
use surgnav_sim::cli::SimArgs;
#[cfg(feature = "sim")]
use surgnav_sim::{Scene, Simulator};

/// The simulator's frame rate by default (`surgnav-server sim --fps`).
const SIM_FPS: f64 = 30.0;
/// Recorded timestamps are whole nanoseconds: 1/30 s rounds by < 1 ns.
const FRAME_RATE_TOLERANCE_HZ: f64 = 1e-6;

#[derive(Parser)]
struct Command {
    #[command(flatten)]
    args: SimArgs,
}

fn minimal_config() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/examples/minimal.toml")
}

/// `surgnav-server sim head-motion` arguments for a small, fast sequence,
/// with a headset error model so that reported and true values differ.
fn sim_args(out: &Path, frames: usize) -> SimArgs {
    let config = minimal_config();
    let frames = frames.to_string();
    Command::parse_from([
        "sim",
        "head-motion",
        "--config",
        config.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--frames",
        &frames,
        "--camera",
        "hl2-760x428",
        "--supersample",
        "1",
        "--slam-jitter-mm",
        "0.5",
        "--focal-error-pct",
        "1",
    ])
    .args
}

fn write_sequence(out: &Path) {
    surgnav_sim::cli::run(&sim_args(out, 3)).unwrap();
}

#[cfg(feature = "sim")]
fn simulator(frames: usize) -> Simulator {
    let args = sim_args(Path::new("unused"), frames);
    let app = surgnav_config::load(&args.config).unwrap();
    let scene = Scene::from_application(&app, args.scenario, &args.scenario_settings()).unwrap();
    let intrinsics = args.camera.intrinsics().unwrap();
    Simulator::new(scene, intrinsics, args.sim_settings().unwrap()).unwrap()
}

/// Rewrites line `line` (1-based) of the folder's `frames.jsonl`.
fn edit_line(folder: &Path, line: usize, edit: impl FnOnce(&str) -> String) {
    let path = folder.join("frames.jsonl");
    let text = std::fs::read_to_string(&path).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_owned).collect();
    lines[line - 1] = edit(&lines[line - 1]);
    std::fs::write(&path, lines.join("\n") + "\n").unwrap();
}

#[test]
fn replay_sends_the_recorded_poses_and_images_in_order() {
    let dir = tempfile::tempdir().unwrap();
    write_sequence(dir.path());
    let recorded = read_frames(dir.path()).unwrap();
    let mut source = ReplaySource::open(dir.path(), false).unwrap();
    assert_eq!(source.camera().intrinsics, recorded[0].intrinsics);
    let rate_hz = source.frame_rate_hz().unwrap();
    assert!(
        (rate_hz - SIM_FPS).abs() < FRAME_RATE_TOLERANCE_HZ,
        "{rate_hz}"
    );
    for (k, frame) in recorded.iter().enumerate() {
        let now_ns = 1_000 + k as i64;
        let sent = source.next_frame(now_ns).unwrap().unwrap();
        let (width, height, pixels) = load_gray(frame).unwrap();
        assert_eq!(sent.hmd_from_camera, frame.hmd_from_camera, "frame {k}");
        assert_eq!((sent.width_px, sent.height_px), (width, height));
        assert_eq!((width, height), (760, 428));
        assert_eq!(sent.gray.as_ref(), pixels.as_slice(), "frame {k}");
        // Stamped by the headset clock, as a live camera.
        assert_eq!(sent.capture_time_ns, now_ns);
    }
    // The head moves: the poses sent differ.
    assert_ne!(recorded[0].hmd_from_camera, recorded[2].hmd_from_camera);
    assert!(source.next_frame(0).unwrap().is_none());
}

#[test]
fn a_looping_replay_starts_again_with_the_first_recorded_frame() {
    let dir = tempfile::tempdir().unwrap();
    write_sequence(dir.path());
    let recorded = read_frames(dir.path()).unwrap();
    let mut source = ReplaySource::open(dir.path(), true).unwrap();
    let poses: Vec<_> = (0..4)
        .map(|t| source.next_frame(t).unwrap().unwrap().hmd_from_camera)
        .collect();
    assert_eq!(poses[3], recorded[0].hmd_from_camera);
}

#[test]
fn a_damaged_line_is_refused_naming_the_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    write_sequence(dir.path());
    edit_line(dir.path(), 2, |line| {
        line.replacen("\"timestamp_ns\"", "\"time\"", 1)
    });
    let error = ReplaySource::open(dir.path(), false)
        .unwrap_err()
        .to_string();
    let expected = format!("{}:2:", dir.path().join("frames.jsonl").display());
    assert!(error.contains(&expected), "{error}");
}

#[test]
fn a_pose_that_is_not_rigid_is_refused_at_its_line() {
    let dir = tempfile::tempdir().unwrap();
    write_sequence(dir.path());
    edit_line(dir.path(), 3, |line| {
        let mut record: FrameRecord = serde_json::from_str(line).unwrap();
        record.hmd_from_camera[0][0] *= 1.5;
        serde_json::to_string(&record).unwrap()
    });
    let error = ReplaySource::open(dir.path(), false)
        .unwrap_err()
        .to_string();
    assert!(error.contains("frames.jsonl:3: hmd_from_camera"), "{error}");
}

#[test]
fn a_sequence_whose_intrinsics_change_is_refused_naming_the_frame() {
    let dir = tempfile::tempdir().unwrap();
    write_sequence(dir.path());
    edit_line(dir.path(), 2, |line| {
        let mut record: FrameRecord = serde_json::from_str(line).unwrap();
        record.intrinsics.fx_px += 10.0;
        serde_json::to_string(&record).unwrap()
    });
    let error = ReplaySource::open(dir.path(), false)
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("frames.jsonl")
            && error.contains("frame 1 (")
            && error.contains("000001.png"),
        "{error}"
    );
}

#[test]
fn a_missing_image_is_reported_with_its_path_when_its_turn_comes() {
    let dir = tempfile::tempdir().unwrap();
    write_sequence(dir.path());
    std::fs::remove_file(dir.path().join("frames/000001.png")).unwrap();
    let mut source = ReplaySource::open(dir.path(), false).unwrap();
    assert!(source.next_frame(0).unwrap().is_some());
    let error = source.next_frame(1).unwrap_err().to_string();
    assert!(error.contains("frames/000001.png"), "{error}");
}

#[test]
fn a_looping_replay_decodes_its_frames_once_at_open_and_sends_them_every_loop() {
    let dir = tempfile::tempdir().unwrap();
    write_sequence(dir.path());
    let recorded = read_frames(dir.path()).unwrap();
    let pixels: Vec<Vec<u8>> = recorded.iter().map(|f| load_gray(f).unwrap().2).collect();
    let mut source = ReplaySource::open(dir.path(), true).unwrap();
    // Decoded at open: the files are no longer read.
    std::fs::remove_dir_all(dir.path().join("frames")).unwrap();
    for k in 0..2 * recorded.len() {
        let sent = source.next_frame(k as i64).unwrap().unwrap();
        let i = k % recorded.len();
        assert_eq!(sent.gray.as_ref(), pixels[i].as_slice(), "frame {k}");
        assert_eq!(
            sent.hmd_from_camera, recorded[i].hmd_from_camera,
            "frame {k}"
        );
    }
}

#[test]
fn a_looping_replay_with_a_missing_image_is_refused_at_open_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    write_sequence(dir.path());
    std::fs::remove_file(dir.path().join("frames/000002.png")).unwrap();
    let error = ReplaySource::open(dir.path(), true)
        .unwrap_err()
        .to_string();
    assert!(error.contains("frames/000002.png"), "{error}");
}

#[test]
fn a_missing_folder_names_frames_jsonl() {
    let error = ReplaySource::open(Path::new("/nonexistent/sequence"), false)
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("/nonexistent/sequence/frames.jsonl"),
        "{error}"
    );
}

#[cfg(feature = "sim")] // the simulated camera source
#[test]
fn the_sim_source_sends_the_reported_pose_and_intrinsics_not_the_truth() {
    const FRAMES: usize = 2;
    // Same settings, same seed: the same frames (the simulator's
    // determinism invariant), so a second simulator is the reference.
    let reference = simulator(FRAMES);
    let mut source = SimSource::new(simulator(FRAMES), "sim".to_owned(), false).unwrap();
    assert_eq!(source.camera().intrinsics, *reference.reported_intrinsics());
    assert_ne!(source.camera().intrinsics, *reference.true_intrinsics());
    assert_eq!(source.frame_rate_hz(), Some(SIM_FPS));
    for k in 0..FRAMES {
        let now_ns = 5_000 + k as i64;
        let sent = source.next_frame(now_ns).unwrap().unwrap();
        let expected = reference.reported_hmd_from_camera(k);
        assert_eq!(sent.hmd_from_camera, expected, "frame {k}");
        let truth = reference.true_hmd_from_camera(reference.timestamp_ns(k));
        assert_ne!(sent.hmd_from_camera, truth, "frame {k}");
        assert_eq!((sent.width_px, sent.height_px), (760, 428));
        assert_eq!(sent.gray.len(), 760 * 428);
        assert_eq!(sent.capture_time_ns, now_ns);
        if k == 0 {
            assert_eq!(sent.gray.as_ref(), reference.frame(0).image.data.as_slice());
        }
    }
    assert!(source.next_frame(0).unwrap().is_none());
}

#[cfg(feature = "sim")] // the simulated camera source
#[test]
fn a_looping_sim_source_starts_the_scenario_again() {
    let reference = simulator(1);
    let mut source = SimSource::new(simulator(1), "sim".to_owned(), true).unwrap();
    for t in 0..2 {
        let sent = source.next_frame(t).unwrap().unwrap();
        assert_eq!(sent.hmd_from_camera, reference.reported_hmd_from_camera(0));
    }
}
