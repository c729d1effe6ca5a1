//! The recorder on its own and through the binaries a lab uses: a recording that reaches its
//! disk budget stops with an alarm while the pipeline goes on; one killed mid-write reads
//! back to its last complete chunk; and `surgnav-server track --recording` over a recording
//! gives the recorded updates exactly and the same lines as over the frame folder; `serve
//! --record` records from start and finishes its file when the server is stopped.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: setup failures fail the test

use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use bytes::Bytes;
use nalgebra::Isometry3;
use surgnav_core::camera::Intrinsics;
use surgnav_core::frame::{CameraFrame, FrameImage, ImageEncoding, PixelFormat};
use surgnav_proto::clock::UnixClock;
use surgnav_recording::read::summarise;
use surgnav_recording::{Entry, RecordingReader, WriterOptions};
use surgnav_server::recording::{Recorder, RecorderConfig, RecordingFactory, StopReason};
use surgnav_server::stream::{FrameProcessor, NoPipeline, ProcessorFactory};

/// Set in the child process of the kill test: the folder it records into.
const CHILD_DIR_VAR: &str = "SURGNAV_RECORDING_TEST_CHILD_DIR";
/// A guard against a recorder that never stops, not a synchronisation: the checks below wait
/// on the recorder's own state.
const DEADLINE: Duration = Duration::from_secs(60);

fn intrinsics(width_px: u32, height_px: u32) -> Intrinsics {
    Intrinsics::new(
        width_px,
        height_px,
        [500.0, 500.0],
        [f64::from(width_px) / 2.0, f64::from(height_px) / 2.0],
        surgnav_core::camera::Distortion::None,
    )
    .unwrap()
}

/// A grey raw frame whose pixels differ from frame to frame (so zstd cannot shrink it away).
fn raw_frame(sequence: u64, width_px: u32, height_px: u32) -> CameraFrame {
    let pixels: Vec<u8> = (0..width_px * height_px)
        .map(|i| {
            (u64::from(i)
                .wrapping_mul(2654435761)
                .wrapping_add(sequence * 7919)
                >> 7) as u8
        })
        .collect();
    CameraFrame {
        sequence,
        capture_time_ns: 1_700_000_000_000_000_000 + sequence as i64 * 33_333_333,
        hmd_from_camera: Isometry3::translation(sequence as f64, 2.0, 3.0),
        camera_id: 0,
        intrinsics_override: None,
        image: FrameImage::new(
            PixelFormat::Gray8,
            ImageEncoding::Raw {
                stride_bytes: width_px,
            },
            width_px,
            height_px,
            Bytes::from(pixels),
        )
        .unwrap(),
        world_tracking: Default::default(),
    }
}

fn recorder(dir: &Path, budget_bytes: Option<u64>, chunk_bytes: u64) -> Recorder {
    let mut config = RecorderConfig::new(dir.to_path_buf());
    config.budget_bytes = budget_bytes;
    // The test's folder is on whatever disk the machine has: no floor.
    config.free_space_floor_bytes = 0;
    config.writer = WriterOptions {
        chunk_bytes,
        ..WriterOptions::default()
    };
    Recorder::new(config, UnixClock::new())
}

#[test]
fn a_recording_stops_with_an_alarm_at_its_disk_budget_and_the_pipeline_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    const BUDGET_BYTES: u64 = 300 * 1024;
    const CHUNK_BYTES: u64 = 64 * 1024;
    let recorder = recorder(dir.path(), Some(BUDGET_BYTES), CHUNK_BYTES);
    let path = recorder.start().unwrap();
    let factory = RecordingFactory::new(
        |_: &str| Box::new(NoPipeline) as Box<dyn FrameProcessor>,
        recorder.clone(),
    );
    let mut processor = factory.create("hl2");
    let started = Instant::now();
    let mut sequence = 0;
    while recorder.is_recording() {
        assert!(started.elapsed() < DEADLINE, "the budget never stopped it");
        let update = processor.process(raw_frame(sequence, 160, 120), &intrinsics(160, 120));
        assert_eq!(update.unwrap().frame_sequence, sequence);
        sequence += 1;
        // A headset's frame period, so the writer keeps up.
        std::thread::sleep(Duration::from_millis(1));
    }
    // Stopped by itself, with the reason as an alarm in the status.
    let status = recorder.status();
    assert!(!status.recording);
    assert_eq!(
        status.stopped,
        Some(StopReason::DiskBudget {
            budget_bytes: BUDGET_BYTES
        })
    );
    assert!(status.stopped.as_ref().unwrap().is_alarm());
    assert!(
        status
            .stopped
            .as_ref()
            .unwrap()
            .to_string()
            .starts_with("ALARM"),
        "{status:?}"
    );
    // The pipeline goes on: frames are still answered, and nothing more is written.
    let size = std::fs::metadata(&path).unwrap().len();
    for extra in 0..10 {
        let update =
            processor.process(raw_frame(sequence + extra, 160, 120), &intrinsics(160, 120));
        assert!(update.is_ok());
    }
    assert_eq!(std::fs::metadata(&path).unwrap().len(), size);
    // The file was finished (summary, indexes) and ends within a chunk of the budget.
    assert!(size <= BUDGET_BYTES + 2 * CHUNK_BYTES, "{size} B");
    let summary = summarise(BufReader::new(File::open(&path).unwrap()));
    assert!(summary.ended_with.is_none(), "{:?}", summary.ended_with);
    assert!(summary.frames > 0);
    assert_eq!(status.frames, summary.frames);
    // The operator can start a new one.
    assert_ne!(recorder.start().unwrap(), path);
    recorder.stop().unwrap();
}

#[test]
fn starting_twice_or_stopping_when_not_recording_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let recorder = recorder(dir.path(), None, 1024 * 1024);
    assert!(matches!(
        recorder.stop(),
        Err(surgnav_server::recording::RecorderError::NotRecording)
    ));
    let path = recorder.start().unwrap();
    assert!(matches!(
        recorder.start(),
        Err(surgnav_server::recording::RecorderError::AlreadyRecording { path: p }) if p == path
    ));
    let status = recorder.stop().unwrap();
    assert_eq!(status.stopped, Some(StopReason::Operator));
    assert!(!status.stopped.unwrap().is_alarm());
}

/// Not a test on its own: the child process of the kill test, which records until killed.
/// Without the variable it returns at once.
#[test]
fn child_records_until_killed() {
    let Some(dir) = std::env::var_os(CHILD_DIR_VAR) else {
        return;
    };
    let recorder = recorder(Path::new(&dir), None, 128 * 1024);
    recorder.start().unwrap();
    let factory = RecordingFactory::new(
        |_: &str| Box::new(NoPipeline) as Box<dyn FrameProcessor>,
        recorder.clone(),
    );
    let mut processor = factory.create("hl2");
    for sequence in 0.. {
        processor
            .process(raw_frame(sequence, 160, 120), &intrinsics(160, 120))
            .unwrap();
        std::thread::sleep(Duration::from_millis(2));
    }
}

fn only_file(dir: &Path) -> Option<PathBuf> {
    std::fs::read_dir(dir)
        .ok()?
        .flatten()
        .map(|e| e.path())
        .next()
}

#[test]
fn a_recording_killed_mid_write_reads_back_to_its_last_complete_chunk() {
    let dir = tempfile::tempdir().unwrap();
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args(["child_records_until_killed", "--exact", "--nocapture"])
        .env(CHILD_DIR_VAR, dir.path())
        .spawn()
        .unwrap();
    // Several chunks on disk (128 KiB each, and one at least every second).
    let started = Instant::now();
    let path = loop {
        assert!(started.elapsed() < DEADLINE, "the child wrote nothing");
        if let Some(path) = only_file(dir.path())
            && std::fs::metadata(&path).map_or(0, |m| m.len()) > 1024 * 1024
        {
            break path;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    child.kill().unwrap(); // SIGKILL: no destructor, no summary, no footer
    child.wait().unwrap();

    let mut reader = RecordingReader::new(BufReader::new(File::open(&path).unwrap()));
    let mut sequences = Vec::new();
    let mut error = None;
    for entry in reader.by_ref() {
        match entry {
            Ok(Entry::Frame(frame)) => {
                // Every frame read back is whole: its pixels are the ones sent.
                let sent = raw_frame(frame.frame.sequence, 160, 120);
                assert_eq!(frame.frame.image.data(), sent.image.data());
                assert_eq!(frame.frame.hmd_from_camera, sent.hmd_from_camera);
                sequences.push(frame.frame.sequence);
            }
            Ok(_) => {}
            Err(e) => error = Some(e),
        }
    }
    assert!(sequences.len() > 10, "{} frames", sequences.len());
    assert!(sequences.windows(2).all(|w| w[0] < w[1]));
    // The cut is reported as what it is, after everything before it.
    let error = error.expect("a killed recording has no footer");
    assert!(
        matches!(error, surgnav_recording::RecordingError::Truncated { .. }),
        "{error}"
    );
}

// ------------------------------------------------------------------- replay

fn server(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_surgnav-server"))
        .args(args)
        .output()
        .unwrap()
}

fn succeeded(output: &std::process::Output) -> String {
    assert!(
        output.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8_lossy(&output.stdout).into_owned()
}

#[test]
fn replaying_a_recording_gives_the_recorded_updates_and_the_folders_lines() {
    let dir = tempfile::tempdir().unwrap();
    let sequence = dir.path().join("sequence");
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/examples/minimal.toml");
    let config = config.to_str().unwrap();
    succeeded(&server(&[
        "sim",
        "head-motion",
        "--config",
        config,
        "--out",
        sequence.to_str().unwrap(),
        "--frames",
        "4",
        "--camera",
        "hl2-760x428",
        "--noise-sigma",
        "2",
    ]));

    // Recorded as the live server records: the pipeline at the stream server's seam, wrapped.
    let application = surgnav_config::load(Path::new(config)).unwrap();
    let recordings = dir.path().join("recordings");
    let recorder = recorder(&recordings, None, 4 * 1024 * 1024);
    recorder.start().unwrap();
    let options = surgnav_vision::TrackerOptions::default();
    let factory = RecordingFactory::new(
        move |_: &str| surgnav_server::pipeline::processor_for(&application, &options, false),
        recorder.clone(),
    );
    let mut processor = factory.create("hl2");
    let mut tracked = 0;
    for recorded in surgnav_sequence::read_frames(&sequence).unwrap() {
        let frame = surgnav_sequence::load_camera_frame(&recorded).unwrap();
        let update = processor.process(frame, &recorded.intrinsics).unwrap();
        tracked += update
            .bodies
            .iter()
            .filter(|b| b.hmd_from_body.is_some())
            .count();
    }
    assert!(
        tracked > 0,
        "nothing tracked: the comparison would be empty"
    );
    let status = recorder.stop().unwrap();
    assert_eq!((status.frames, status.updates), (4, 4));
    let recording = status.path.unwrap();

    let from_folder = dir.path().join("folder.jsonl");
    succeeded(&server(&[
        "track",
        "--config",
        config,
        "--frames",
        sequence.to_str().unwrap(),
        "--out",
        from_folder.to_str().unwrap(),
    ]));
    let from_recording = dir.path().join("recording.jsonl");
    let stdout = succeeded(&server(&[
        "track",
        "--config",
        config,
        "--recording",
        recording.to_str().unwrap(),
        "--out",
        from_recording.to_str().unwrap(),
    ]));
    assert!(
        stdout.contains("compared with the recording: 4 of 4 updates identical"),
        "{stdout}"
    );
    assert!(
        stdout.contains("pose differs by up to 0.000000 mm, 0.000000 deg"),
        "{stdout}"
    );
    assert_eq!(
        std::fs::read_to_string(&from_recording).unwrap(),
        std::fs::read_to_string(&from_folder).unwrap()
    );
}

#[test]
fn a_recording_that_is_not_mcap_is_refused_with_its_name() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("not.mcap");
    std::fs::write(&file, b"PK\x03\x04 a zip file").unwrap();
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/examples/minimal.toml");
    let output = server(&[
        "track",
        "--config",
        config.to_str().unwrap(),
        "--recording",
        file.to_str().unwrap(),
        "--out",
        dir.path().join("out.jsonl").to_str().unwrap(),
    ]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("not.mcap"), "{stderr}");
}

#[test]
fn serve_with_record_records_from_start_and_finishes_the_file_when_stopped() {
    use std::io::BufRead;
    let dir = tempfile::tempdir().unwrap();
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/examples/minimal.toml");
    let recordings = dir.path().join("recordings");
    let mut child = Command::new(env!("CARGO_BIN_EXE_surgnav-server"))
        .args(["serve", "--config"])
        .arg(&config)
        .arg("--state-dir")
        .arg(dir.path().join("state"))
        .arg("--record")
        .arg(&recordings)
        .args([
            "--console-listen",
            "127.0.0.1:0",
            "--control-listen",
            "127.0.0.1:0",
            "--quic-listen",
            "127.0.0.1:0",
            "--record-free-floor-mib",
            "0",
        ])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let mut recording = None;
    for line in std::io::BufReader::new(stdout).lines() {
        let line = line.unwrap();
        if let Some(path) = line.strip_prefix("recording: ") {
            recording = Some(PathBuf::from(path));
        }
        // Printed once the endpoints are bound: the server is up.
        if line.starts_with("pairing: ") {
            break;
        }
    }
    let recording = recording.expect("serve --record names its file");
    assert!(
        recording.starts_with(&recordings),
        "{}",
        recording.display()
    );
    // SIGTERM, as systemd stops the service: the recording is stopped and finished.
    let killed = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    assert!(child.wait().unwrap().success());
    let summary = summarise(BufReader::new(File::open(&recording).unwrap()));
    assert!(summary.ended_with.is_none(), "{:?}", summary.ended_with);
    let meta = &summary
        .metadata
        .iter()
        .find(|(name, _)| name == "surgnav")
        .unwrap()
        .1;
    assert!(meta["writer"].starts_with("surgnav-server "));
    assert!(meta["application_path"].ends_with("minimal.toml"));
    assert_eq!(meta["application_sha256"].len(), 64);
}

#[test]
fn records_the_writer_cannot_keep_up_with_are_dropped_counted_and_noted_in_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = RecorderConfig::new(dir.path().to_path_buf());
    config.free_space_floor_bytes = 0;
    // A queue of one record: a headset offering 1 MB frames back to back outruns zstd.
    config.queue_records = 1;
    let recorder = Recorder::new(config, UnixClock::new());
    let path = recorder.start().unwrap();
    let factory = RecordingFactory::new(
        |_: &str| Box::new(NoPipeline) as Box<dyn FrameProcessor>,
        recorder.clone(),
    );
    let mut processor = factory.create("hl2");
    let started = Instant::now();
    let mut sequence = 0;
    // The pixels made once and shared, so that offering a frame costs microseconds.
    let template = raw_frame(0, 1280, 800);
    // Never waits: every frame is answered at once, whatever the writer does. Until a frame
    // is dropped (the first record dropped may be an update).
    while recorder.status().frames_dropped == 0 {
        assert!(started.elapsed() < DEADLINE, "nothing was ever dropped");
        let frame = CameraFrame {
            sequence,
            capture_time_ns: template.capture_time_ns + sequence as i64 * 33_333_333,
            ..template.clone()
        };
        let update = processor.process(frame, &intrinsics(1280, 800));
        assert!(update.is_ok());
        sequence += 1;
    }
    let status = recorder.stop().unwrap();
    assert!(status.records_dropped > 0 && status.frames_dropped > 0);
    assert_eq!(status.frames + status.frames_dropped, sequence);
    let mut noted_total = 0;
    for entry in RecordingReader::new(BufReader::new(File::open(&path).unwrap())) {
        if let Entry::Dropped { records_total, .. } = entry.unwrap() {
            noted_total = records_total;
        }
    }
    assert_eq!(noted_total, status.records_dropped);
}
