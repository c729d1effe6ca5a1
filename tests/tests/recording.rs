#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

//! A recording made by the real server over loopback, read by an independent reader: two
//! simulated headsets stream JPEG frames of markers through the QUIC endpoint into the session
//! hub, wrapped by the recorder, as `surgnav-server serve` runs them; Python's `mcap` and
//! `mcap-protobuf-support` (tests/python/read_recording.py) read every channel and decode every
//! message from the schemas embedded in the file. The image sizes, timestamps and transforms
//! it finds are those of the updates the server sent, and replaying the recording through the
//! pipeline gives those updates exactly.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;
use std::sync::Arc;
use std::time::Duration;

use serde_json::Value;
use surgnav_core::update::TrackingUpdate;
use surgnav_hmd::encode::Encoding;
use surgnav_hmd::runner::{StreamOptions, stream};
use surgnav_hmd::source::{CameraSource, RecordingSource, SimSource, surgnav_sim};
use surgnav_server::recording::{Recorder, RecorderConfig, RecordingFactory, application_record};
use surgnav_server::session::{SessionConfig, SessionHub};
use surgnav_tests::operator::start_with_factory;
use surgnav_tests::peers::peers_python;
use surgnav_tests::{config, endpoint};

const DEVICES: [&str; 2] = ["hl2-a", "hl2-b"];
const FRAMES: u64 = 6;
const WIDTH_PX: u64 = 760;
const HEIGHT_PX: u64 = 428;
/// Slow enough for the pipeline of two headsets on a loaded 2-core machine, so that most
/// frames are answered (latest wins drops the others, which are then not recorded either).
const FPS: f64 = 10.0;
/// How long a headset waits for the answers to its last frames (a first frame builds the
/// detectors).
const LINGER: Duration = Duration::from_secs(3);
/// Python writes each double as its shortest round-trip text and serde_json reads it back;
/// 1 pm allows a last-digit difference in that round trip, nothing a pose could differ by.
const TEXT_ROUND_TRIP_TOLERANCE_M: f64 = 1e-12;
const TEXT_ROUND_TRIP_TOLERANCE: f64 = 1e-12;
/// A body replayed from the recording lies this close to where the live server found it in
/// the same frame: the grey images differ only by JPEG decoders' rounding.
const REPLAY_TOLERANCE_MM: f64 = 0.1;

fn application_path() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/examples/minimal.toml")
}

fn simulator(seed: u64) -> SimSource {
    let mut args =
        surgnav_sim::cli::SimArgs::new(surgnav_sim::ScenarioKind::HeadMotion, application_path())
            .unwrap();
    args.frames = FRAMES as usize;
    args.camera = surgnav_sim::camera::CameraPreset::Hl2Pv760x428;
    args.seed = seed;
    SimSource::new(args.simulator().unwrap(), "sim".into(), false).unwrap()
}

fn as_u64(value: &Value) -> u64 {
    // MessageToDict writes 64-bit integers as strings.
    match value {
        Value::String(s) => s.parse().unwrap(),
        other => other.as_u64().unwrap(),
    }
}

fn floats(value: &Value) -> Vec<f64> {
    value
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect()
}

fn close(a: &[f64], b: &[f64], tolerance: f64) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tolerance)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_independent_reader_decodes_every_channel_of_a_live_recording() {
    let state = tempfile::tempdir().unwrap();
    let application = Arc::new(surgnav_config::load(&application_path()).unwrap());
    let hub = SessionHub::new(
        Arc::clone(&application),
        SessionConfig::default(),
        surgnav_vision::TrackerOptions::default(),
        false,
        Some(state.path()),
        "default",
    );
    hub.start_case("", "case-42").unwrap();
    let mut recorder_config = RecorderConfig::new(state.path().join("recordings"));
    recorder_config.free_space_floor_bytes = 0;
    recorder_config.meta.application = Some(application_record(hub.application_digest()));
    let recorder = Recorder::new(recorder_config, hub.clock()).with_sessions(hub.clone());
    let path = recorder.start().unwrap();

    let mut updates = hub.watch_tracking("").unwrap();
    let server = start_with_factory(
        config(),
        hub.clone(),
        RecordingFactory::new(hub.clone(), recorder.clone()),
    )
    .await;
    let mut headsets = Vec::new();
    for (seed, device) in DEVICES.iter().enumerate() {
        let mut config = server.headset(device);
        // The simulated camera announces itself (the test config's camera is 64x48).
        config.cameras.clear();
        headsets.push(tokio::spawn(async move {
            stream(
                &endpoint(),
                config,
                Box::new(simulator(seed as u64)),
                StreamOptions {
                    fps: FPS,
                    encoding: Encoding::jpeg(90),
                    max_frames: Some(FRAMES),
                    linger: LINGER,
                },
                std::future::pending::<()>(),
            )
            .await
        }));
    }
    let mut reports = Vec::new();
    for headset in headsets {
        reports.push(headset.await.unwrap().unwrap());
    }
    server.stop().await;
    let mut sent: BTreeMap<String, Vec<TrackingUpdate>> = BTreeMap::new();
    while let Ok((device, update)) = updates.try_recv() {
        sent.entry(device).or_default().push(update);
    }
    let status = tokio::task::spawn_blocking({
        let recorder = recorder.clone();
        move || recorder.stop()
    })
    .await
    .unwrap()
    .unwrap();
    assert_eq!(status.records_dropped, 0, "{status:?}");
    assert_eq!(status.path.as_ref(), Some(&path));

    let output = Command::new(peers_python())
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("python/read_recording.py"))
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let read: Value = serde_json::from_slice(&output.stdout).unwrap();

    // The file: our profile, a summary (a viewer can seek), the metadata.
    assert_eq!(read["profile"], "surgnav");
    assert_eq!(read["has_summary"], true);
    let meta = &read["metadata"]["surgnav"];
    assert_eq!(meta["case_id"], "case-42");
    assert_eq!(meta["transforms_length_unit"], "m");
    assert_eq!(meta["surgnav_length_unit"], "mm");
    assert!(
        meta["writer"]
            .as_str()
            .unwrap()
            .starts_with("surgnav-server ")
    );
    assert_eq!(meta["application_sha256"].as_str().unwrap().len(), 64);

    // Every channel with its schema, decoded by the reader.
    let channels = read["channels"].as_object().unwrap();
    for device in DEVICES {
        for (topic, schema) in [
            ("camera/image", "foxglove.CompressedImage"),
            ("camera/calibration", "foxglove.CameraCalibration"),
            ("camera/frame", "surgnav.recording.v1.FrameInfo"),
            ("tf", "foxglove.FrameTransforms"),
            ("tracking", "surgnav.v1.TrackingUpdate"),
            ("timings", "surgnav.recording.v1.StageTimings"),
        ] {
            let channel = channels
                .get(&format!("/{device}/{topic}"))
                .unwrap_or_else(|| {
                    panic!(
                        "/{device}/{topic} missing; channels: {:?}; headsets: {reports:?}",
                        channels.keys().collect::<Vec<_>>()
                    )
                });
            assert_eq!(channel["schema"], schema, "/{device}/{topic}");
            assert_eq!(channel["schema_encoding"], "protobuf");
        }
        assert_eq!(channels[&format!("/{device}/tf")]["metadata"]["unit"], "m");
    }
    assert_eq!(channels["/session"]["message_encoding"], "json");
    let session = read["session"].as_array().unwrap();
    assert!(
        session
            .iter()
            .any(|r| r["kind"] == "case" && r["record"]["case_id"] == "case-42"),
        "{session:?}"
    );
    assert!(session.iter().any(|r| r["kind"] == "audit"), "{session:?}");

    // What the server sent is what the file holds.
    let images = read["images"].as_array().unwrap();
    let transforms = read["transforms"].as_array().unwrap();
    let tracking = read["tracking"].as_array().unwrap();
    let mut bodies_checked = 0;
    for device in DEVICES {
        let device_updates = sent.get(device).map(Vec::as_slice).unwrap_or_default();
        assert!(
            !device_updates.is_empty(),
            "{device}: no update: {reports:?}"
        );
        let recorded: Vec<&Value> = tracking
            .iter()
            .filter(|t| t["topic"] == format!("/{device}/tracking"))
            .collect();
        assert_eq!(recorded.len(), device_updates.len(), "{device}");
        for update in device_updates {
            let time_ns = u64::try_from(update.capture_time_ns).unwrap();
            let wire = recorded
                .iter()
                .find(|t| as_u64(&t["frame_sequence"]) == update.frame_sequence)
                .unwrap_or_else(|| {
                    panic!("{device}: no recorded update {}", update.frame_sequence)
                });
            assert_eq!(wire["log_time"].as_u64(), Some(time_ns));
            assert_eq!(as_u64(&wire["capture_time_ns"]), time_ns);
            let image = images
                .iter()
                .find(|i| {
                    i["topic"] == format!("/{device}/camera/image") && i["log_time"] == time_ns
                })
                .unwrap_or_else(|| panic!("{device}: no image at {time_ns}"));
            assert_eq!(image["format"], "jpeg");
            assert_eq!(image["stamp_ns"].as_u64(), Some(time_ns));
            assert_eq!(image["frame_id"], format!("{device}/Camera"));
            assert_eq!(
                (image["width"].as_u64(), image["height"].as_u64()),
                (Some(WIDTH_PX), Some(HEIGHT_PX))
            );
            for body in &update.bodies {
                let Some(pose) = &body.hmd_from_body else {
                    continue;
                };
                let child = format!("{device}/{}", body.body_id);
                let transform = transforms
                    .iter()
                    .find(|t| t["log_time"] == time_ns && t["child"] == child.as_str())
                    .unwrap_or_else(|| panic!("no transform of {child} at {time_ns}"));
                assert_eq!(transform["parent"], device);
                let t = pose.translation.vector / 1000.0;
                assert!(
                    close(
                        &floats(&transform["translation_m"]),
                        &[t.x, t.y, t.z],
                        TEXT_ROUND_TRIP_TOLERANCE_M
                    ),
                    "{transform} vs {pose}"
                );
                let q = pose.rotation.coords;
                assert!(
                    close(
                        &floats(&transform["rotation_xyzw"]),
                        &[q[0], q[1], q[2], q[3]],
                        TEXT_ROUND_TRIP_TOLERANCE
                    ),
                    "{transform} vs {pose}"
                );
                bodies_checked += 1;
            }
        }
    }
    assert!(bodies_checked > 0, "no body was tracked: nothing compared");

    // Replayed through the pipeline, the recording gives the updates the server sent.
    for device in DEVICES {
        let out = state.path().join(format!("{device}.jsonl"));
        let replay =
            surgnav_server::track::track_recording(&application, &path, Some(device), &out)
                .unwrap();
        assert_eq!(replay.comparison.compared, sent[device].len());
        assert_eq!(
            replay.comparison.identical,
            replay.comparison.compared,
            "{}",
            replay.comparison.to_text()
        );
    }

    // Streamed again by the headset app (`surgnav-hmd --replay FILE.mcap`) to a fresh server,
    // headset hl2-a's frames go out with their recorded poses: its bodies are found where the
    // live server found them. (The grey pixels go as raw grey, decoded from the recorded JPEG
    // by the headset rather than by the server, hence a tolerance instead of equality.)
    let replayed_hub = SessionHub::new(
        Arc::clone(&application),
        SessionConfig::default(),
        surgnav_vision::TrackerOptions::default(),
        false,
        None,
        "default",
    );
    let mut replayed_updates = replayed_hub.watch_tracking("").unwrap();
    let replay_server =
        start_with_factory(config(), replayed_hub.clone(), replayed_hub.clone()).await;
    let mut replay_config = replay_server.headset("replayed");
    replay_config.cameras.clear();
    let source = RecordingSource::open(&path, Some(DEVICES[0]), false).unwrap();
    assert_eq!(source.camera().intrinsics.width_px() as u64, WIDTH_PX);
    let replay_report = stream(
        &endpoint(),
        replay_config,
        Box::new(source),
        StreamOptions {
            fps: FPS,
            encoding: Encoding::RawGray,
            max_frames: None,
            linger: LINGER,
        },
        std::future::pending::<()>(),
    )
    .await
    .unwrap();
    replay_server.stop().await;
    let live: Vec<(String, nalgebra::Isometry3<f64>)> = sent[DEVICES[0]]
        .iter()
        .flat_map(|u| u.bodies.iter())
        .filter_map(|b| Some((b.body_id.clone(), b.hmd_from_body?)))
        .collect();
    let mut replayed_bodies = 0;
    while let Ok((_, update)) = replayed_updates.try_recv() {
        for body in update.bodies {
            let Some(pose) = body.hmd_from_body else {
                continue;
            };
            let nearest_mm = live
                .iter()
                .filter(|(id, _)| *id == body.body_id)
                .map(|(_, p)| (p.translation.vector - pose.translation.vector).norm())
                .fold(f64::INFINITY, f64::min);
            assert!(
                nearest_mm < REPLAY_TOLERANCE_MM,
                "{}: replayed at {pose}, {nearest_mm} mm from every live pose",
                body.body_id
            );
            replayed_bodies += 1;
        }
    }
    assert!(
        replayed_bodies > 0,
        "nothing tracked in the replay: {replay_report:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_operator_starts_stops_and_reads_a_recording_over_grpc() {
    use surgnav_proto::v1;
    use surgnav_server::control::ControlService;
    use surgnav_tests::operator::{authorised, start_control};
    use tonic::Code;

    let state = tempfile::tempdir().unwrap();
    let mut config = RecorderConfig::new(state.path().join("recordings"));
    config.free_space_floor_bytes = 0;
    let recorder = Recorder::new(config, surgnav_proto::clock::UnixClock::new());
    let mut control = start_control(ControlService::new("test").with_recorder(recorder)).await;
    let client = &mut control.client;

    let before = client
        .get_recording_status(authorised(v1::GetRecordingStatusRequest {}))
        .await
        .unwrap()
        .into_inner();
    assert!(!before.recording && before.path.is_empty() && !before.alarm);

    let started = client
        .start_recording(authorised(v1::StartRecordingRequest {}))
        .await
        .unwrap()
        .into_inner();
    assert!(started.recording);
    assert!(Path::new(&started.path).exists(), "{started:?}");
    let again = client
        .start_recording(authorised(v1::StartRecordingRequest {}))
        .await
        .unwrap_err();
    assert_eq!(again.code(), Code::FailedPrecondition);
    assert!(again.message().contains(&started.path), "{again:?}");

    let stopped = client
        .stop_recording(authorised(v1::StopRecordingRequest {}))
        .await
        .unwrap()
        .into_inner();
    assert!(!stopped.recording && !stopped.alarm);
    assert_eq!(stopped.path, started.path);
    assert_eq!(stopped.stopped, "stopped by the operator");
    let not_recording = client
        .stop_recording(authorised(v1::StopRecordingRequest {}))
        .await
        .unwrap_err();
    assert_eq!(not_recording.code(), Code::FailedPrecondition);
    // The file is finished: an independent reader finds its summary.
    let summary = surgnav_server::track::recorded_devices(Path::new(&stopped.path)).unwrap();
    assert!(summary.is_empty());
    control.stop().await;

    // A server without a recorder says so.
    let mut bare = start_control(ControlService::new("test")).await;
    let refused = bare
        .client
        .get_recording_status(authorised(v1::GetRecordingStatusRequest {}))
        .await
        .unwrap_err();
    assert_eq!(refused.code(), Code::Unavailable);
    bare.stop().await;
}
