#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

//! A HoloLens 2 through hl2ss, without a HoloLens: a fake hl2ss (`surgnav_tests::hl2ss`) serves
//! simulator frames H264-encoded, with the simulator's camera poses in hl2ss's conventions;
//! `Hl2ssSource` streams them to the real server pipeline; `Hl2ssDisplay` sends the holograms
//! back to the fake's Unity scene. Each test is named for what must hold.

use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use nalgebra::Isometry3;
use surgnav_core::update::TrackingState;
use surgnav_hmd::client::ReceivedUpdate;
use surgnav_hmd::encode::Encoding;
use surgnav_hmd::hl2ss::wire::{PvFormat, VideoProfile, option};
use surgnav_hmd::hl2ss::{Hl2ssOptions, Hl2ssSource, WorldPose};
use surgnav_hmd::runner::{StreamObserver, StreamOptions, stream_observed};
use surgnav_hmd::source::{CameraSource, CapturedFrame};
use surgnav_hmd::source::surgnav_sim::camera::CameraPreset;
use surgnav_hmd::source::surgnav_sim::{
    ScenarioKind, ScenarioSettings, SimFrame, SimSettings, Simulator,
};
use surgnav_server::session::{SessionConfig, SessionHub};
use surgnav_tests::hl2ss::{FakeHl2ss, FakeHl2ssConfig, FakePacket, FakePose};
use surgnav_tests::operator::start_with_sessions;
use surgnav_tests::{WAIT, config, endpoint};

/// Bodies recovered from H264-compressed simulator frames, against the simulator's truth:
/// the pipeline's own error on clean 760x428 frames is a fraction of a millimetre at these
/// distances; compression blurs the marker edges a little more.
const BODY_TRANSLATION_MM: f64 = 2.0;
const BODY_ROTATION_DEG: f64 = 1.0;
/// `pointer_50`'s single 50 mm marker: its tilt is the pipeline's weakest estimate at half a
/// metre (seen here up to 5.4° on these frames), whatever the transport.
const SMALL_MARKER_ROTATION_DEG: f64 = 6.0;
/// A pose sent as f32 metres and read back: ~1e-7 relative of ~1 m.
const POSE_ROUND_TRIP_MM: f64 = 1e-2;
const POSE_ROUND_TRIP_RAD: f64 = 1e-5;

/// The ventricular-catheter application with the pointer's tip by design.
fn application() -> surgnav_config::Application {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/examples/ventricular_catheter.toml"
    );
    let mut app = surgnav_config::load(Path::new(path)).unwrap();
    let pointer = app
        .tools
        .iter_mut()
        .find(|t| t.name == "pointer_80")
        .unwrap();
    pointer.tip = surgnav_config::Tip::Design {
        tip_in_body_mm: nalgebra::Point3::new(0.0, -150.0, -5.0),
    };
    app
}

/// `count` head-motion frames of `app` from the HoloLens 2 PV preset at 760x428, a format
/// hl2ss streams.
fn sim_frames(app: &surgnav_config::Application, count: usize) -> (Simulator, Vec<SimFrame>) {
    let scene = surgnav_hmd::source::surgnav_sim::Scene::from_application(
        app,
        ScenarioKind::HeadMotion,
        &ScenarioSettings {
            duration_s: count as f64 / 30.0,
            ..ScenarioSettings::default()
        },
    )
    .unwrap();
    let simulator = Simulator::new(
        scene,
        CameraPreset::Hl2Pv760x428.intrinsics().unwrap(),
        SimSettings {
            frames: count,
            fps: 30.0,
            ..SimSettings::default()
        },
    )
    .unwrap();
    let frames = (0..count).map(|i| simulator.frame(i)).collect();
    (simulator, frames)
}

fn packet(frame: &SimFrame, pose: FakePose) -> FakePacket {
    FakePacket::Frame {
        gray: Arc::new(frame.image.data.clone()),
        pose,
    }
}

fn tracked(frame: &SimFrame) -> FakePacket {
    packet(frame, FakePose::Camera(frame.reported_hmd_from_camera))
}

fn format() -> PvFormat {
    PvFormat::new(760, 428, 30).unwrap()
}

fn options(fake: &FakeHl2ss) -> Hl2ssOptions {
    let mut options = Hl2ssOptions::new("127.0.0.1", format());
    options.rc_port = fake.rc_port;
    options.pv_port = fake.pv_port;
    options.read_timeout = Duration::from_secs(2);
    options.give_up_after = Duration::from_secs(8);
    options
}

/// What the streaming loop saw.
#[derive(Default)]
struct Seen {
    frames: Mutex<Vec<(u64, CapturedFrame)>>,
    updates: Mutex<Vec<ReceivedUpdate>>,
    changed: tokio::sync::Notify,
}

impl StreamObserver for Seen {
    fn frame_captured(&self, sequence: u64, frame: &CapturedFrame) {
        self.frames.lock().unwrap().push((sequence, frame.clone()));
    }
    fn update_received(&self, update: &ReceivedUpdate) {
        self.updates.lock().unwrap().push(update.clone());
        self.changed.notify_waiters();
    }
}

impl Seen {
    /// Resolves once `check` holds for the updates received (or after `WAIT * 3`).
    async fn until(&self, check: impl Fn(&[ReceivedUpdate]) -> bool) {
        let _ = tokio::time::timeout(WAIT * 3, async {
            loop {
                let notified = self.changed.notified();
                if check(&self.updates.lock().unwrap()) {
                    return;
                }
                notified.await;
            }
        })
        .await;
    }
}

fn hub(app: surgnav_config::Application) -> SessionHub {
    SessionHub::new(
        Arc::new(app),
        SessionConfig::default(),
        surgnav_vision::TrackerOptions::default(),
        false,
        None,
        "default",
    )
}

/// Streams until the test's shutdown (the source's frames come at the fake's pace).
fn stream_options() -> StreamOptions {
    StreamOptions {
        fps: 30.0,
        encoding: Encoding::RawGray,
        max_frames: None,
        linger: WAIT,
    }
}

/// The simulator frame whose reported camera pose is nearest `hmd_from_camera`.
fn nearest<'a>(frames: &'a [SimFrame], hmd_from_camera: &Isometry3<f64>) -> &'a SimFrame {
    frames
        .iter()
        .min_by(|a, b| {
            let d = |f: &SimFrame| {
                (f.reported_hmd_from_camera.translation.vector - hmd_from_camera.translation.vector)
                    .norm()
            };
            d(a).total_cmp(&d(b))
        })
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bodies_seen_through_hl2ss_come_back_at_the_simulator_s_truth() {
    let app = application();
    let (_simulator, frames) = sim_frames(&app, 24);
    // A packet with no video bytes first (skipped), then the frames.
    let mut script = vec![FakePacket::Empty];
    script.extend(frames.iter().map(tracked));
    let intrinsics = frames[0].reported_intrinsics;
    let fake = FakeHl2ss::start(FakeHl2ssConfig {
        intrinsics,
        scripts: vec![script],
        // Slower than the format's 30 fps, as a loaded device sends, so that a pipeline built
        // without full optimisation answers most frames.
        fps: 10.0,
        boot_ticks: 36_000_000_000,
    });
    let server = start_with_sessions(config(), hub(app)).await;
    let mut headset_config = server.headset("hl2-a");
    // The camera announced is the source's (the calibration hl2ss sent).
    headset_config.cameras.clear();
    let clock = headset_config.clock;
    let source = tokio::task::spawn_blocking({
        let options = options(&fake);
        move || Hl2ssSource::open(options, clock)
    })
    .await
    .unwrap()
    .unwrap();
    // The calibration (mode 2) is the announced camera, to f32 precision.
    let announced = source.camera().intrinsics;
    for (a, b) in announced.focal_px().iter().zip(intrinsics.focal_px()) {
        assert!((a - b).abs() < 1e-3, "{announced:?} {intrinsics:?}");
    }
    let seen = Arc::new(Seen::default());
    let endpoint = endpoint();
    let report = stream_observed(
        &endpoint,
        headset_config,
        Box::new(source),
        stream_options(),
        seen.clone(),
        seen.until(|updates| updates.len() >= 12),
    )
    .await
    .unwrap();
    assert!(report.updates >= 12, "{report:?}");

    // What the fake was asked for: realtime acquisition, H264, mode 1, no B-frames, a GOP.
    fake.with_recorded(|r| {
        assert_eq!(r.starts.len(), 1, "one start-subsystem message");
        assert_eq!(r.calibration_requests, vec![[2, 0xf8, 0x02, 0xac, 0x01, 30]]);
        let config = &r.configs[0];
        assert_eq!(config.profile, VideoProfile::H264Base);
        assert!(config.options.contains(&(option::ACQUISITION_MODE, 0)));
        assert!(config.options.contains(&(option::GOP_SIZE, 15)));
        assert!(r.clock_probes >= 8, "{}", r.clock_probes);
    });

    let captured = seen.frames.lock().unwrap().clone();
    let updates = seen.updates.lock().unwrap().clone();
    let mut compared = 0;
    for update in &updates {
        let Some((_, frame)) = captured
            .iter()
            .find(|(s, _)| *s == update.update.frame_sequence)
        else {
            continue;
        };
        let truth = nearest(&frames, &frame.hmd_from_camera);
        // The camera pose survived hl2ss's conventions (row-vector, −z forward, metres).
        let pose_error = frame.hmd_from_camera.inverse() * truth.reported_hmd_from_camera;
        assert!(
            pose_error.translation.vector.norm() < POSE_ROUND_TRIP_MM
                && pose_error.rotation.angle() < POSE_ROUND_TRIP_RAD,
            "camera pose after the round trip: {pose_error:?}"
        );
        // The capture time is the device's QPC stamp on this app's clock: the fake stamps a
        // frame CAPTURE_DELAY before it sends it, so it was captured at least that long before
        // its update came back.
        let age_ns = update.received_ns - update.update.capture_time_ns;
        assert!(
            age_ns >= FakeHl2ss::CAPTURE_DELAY.as_nanos() as i64 - 2_000_000,
            "capture {age_ns} ns before the update"
        );
        for body in &update.update.bodies {
            if body.state != TrackingState::Tracked {
                continue;
            }
            let true_body = truth
                .truth
                .bodies
                .iter()
                .find(|b| b.name == body.body_id)
                .unwrap();
            let error = body.hmd_from_body.unwrap().inverse() * true_body.hmd_from_body;
            let rotation_deg = if body.body_id == "pointer_50" {
                SMALL_MARKER_ROTATION_DEG
            } else {
                BODY_ROTATION_DEG
            };
            assert!(
                error.translation.vector.norm() < BODY_TRANSLATION_MM
                    && error.rotation.angle().to_degrees() < rotation_deg,
                "{}: {:.3} mm, {:.3}° from the truth",
                body.body_id,
                error.translation.vector.norm(),
                error.rotation.angle().to_degrees()
            );
            compared += 1;
        }
    }
    assert!(compared >= 8, "only {compared} tracked bodies compared");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frames_without_a_world_pose_are_not_placed_in_the_world_and_the_status_says_lost() {
    let app = application();
    let (_simulator, frames) = sim_frames(&app, 10);
    let mut script: Vec<FakePacket> = frames[..4].iter().map(tracked).collect();
    script.extend(frames[4..].iter().map(|f| packet(f, FakePose::Lost)));
    let fake = FakeHl2ss::start(FakeHl2ssConfig {
        intrinsics: frames[0].reported_intrinsics,
        scripts: vec![script],
        fps: 30.0,
        boot_ticks: 10_000_000_000,
    });
    let clock = surgnav_hmd::HeadsetClock::new();
    let mut source = Hl2ssSource::open(options(&fake), clock).unwrap();
    let status = source.status();
    let mut tracked_frames = 0;
    while let Some(frame) = source.next_hl2ss_frame(Duration::from_secs(2)) {
        assert_eq!(
            frame.pose.unwrap(),
            surgnav_hmd::frames::Hl2ssCameraPose::Tracked(frame.frame.hmd_from_camera)
        );
        tracked_frames += 1;
    }
    assert!(tracked_frames >= 1, "the tracked frames came through");
    assert_eq!(
        source.counters().tracking_lost.load(std::sync::atomic::Ordering::Relaxed),
        6
    );
    let (pose, since) = status.world_pose();
    assert_eq!(pose, WorldPose::Lost);
    assert!(since.is_some());
}
