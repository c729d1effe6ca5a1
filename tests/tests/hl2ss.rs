#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

//! A HoloLens 2 through hl2ss, without a HoloLens: a fake hl2ss (`surgnav_tests::hl2ss`) serves
//! simulator frames H264-encoded, with the simulator's camera poses in hl2ss's conventions;
//! `Hl2ssSource` streams them to the real server pipeline; `Hl2ssDisplay` sends the holograms
//! back to the fake's Unity scene. Each test is named for what must hold.

use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use nalgebra::Isometry3;
use surgnav_core::camera::Intrinsics;
use surgnav_core::frame::{CameraFrame, FrameImage, ImageEncoding, PixelFormat, WorldTracking};
use surgnav_core::update::{CameraWorldPose, TrackingState, TrackingUpdate};
use surgnav_hmd::client::ReceivedUpdate;
use surgnav_hmd::encode::Encoding;
use surgnav_hmd::hl2ss::wire::{PvFormat, VideoProfile, option};
use surgnav_hmd::hl2ss::{Hl2ssOptions, Hl2ssSource, WorldPose};
use surgnav_hmd::runner::{StreamObserver, StreamOptions, stream_observed};
use surgnav_hmd::source::surgnav_sim::camera::CameraPreset;
use surgnav_hmd::source::surgnav_sim::{
    ScenarioKind, ScenarioSettings, SimFrame, SimSettings, Simulator,
};
use surgnav_hmd::source::{CameraSource, CapturedFrame};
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
        tip_in_body_mm: TIP_IN_BODY_MM,
    };
    pointer.shaft = surgnav_config::Shaft::Design {
        direction_in_body: nalgebra::Vector3::y_axis(),
    };
    app
}

/// `pointer_80`'s tip by design, and its shaft: towards the handle along the body's +y.
const TIP_IN_BODY_MM: nalgebra::Point3<f64> = nalgebra::Point3::new(0.0, -150.0, -5.0);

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
        intrinsics: None,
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

/// Holograms against the truth (the bound): 1 mm, 0.5°; against the update they were
/// made from, f32 metres in Unity's frame and back.
const HOLOGRAM_MM: f64 = 1.0;
const HOLOGRAM_DEG: f64 = 0.5;
const HOLOGRAM_VS_UPDATE_MM: f64 = 1e-2;

/// What the streaming loop saw.
#[derive(Default)]
struct Seen {
    frames: Mutex<Vec<(u64, CapturedFrame)>>,
    updates: Mutex<Vec<ReceivedUpdate>>,
    changed: tokio::sync::Notify,
}

/// Tells two observers (the test's and the display's).
struct Both(Arc<Seen>, Arc<dyn StreamObserver>);

impl StreamObserver for Both {
    fn frame_captured(&self, sequence: u64, frame: &CapturedFrame) {
        self.0.frame_captured(sequence, frame);
        self.1.frame_captured(sequence, frame);
    }
    fn update_received(&self, update: &ReceivedUpdate) {
        self.0.update_received(update);
        self.1.update_received(update);
    }
    fn connection(&self, state: surgnav_hmd::runner::ConnectionState) {
        self.1.connection(state);
    }
    fn notice(&self, notice: &surgnav_core::session::SessionNotice) {
        self.1.notice(notice);
    }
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
        assert_eq!(
            r.calibration_requests,
            vec![[2, 0xf8, 0x02, 0xac, 0x01, 30]]
        );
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
async fn frames_without_a_world_pose_come_through_flagged_and_the_status_says_lost() {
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
    let (mut tracked_frames, mut lost_frames) = (0, 0);
    while let Some(frame) = source.next_hl2ss_frame(Duration::from_secs(2)) {
        match frame.pose.unwrap() {
            surgnav_hmd::frames::Hl2ssCameraPose::Tracked(pose) => {
                assert_eq!(pose, frame.frame.hmd_from_camera);
                assert_eq!(frame.frame.world_tracking, WorldTracking::Tracked);
                assert!(lost_frames == 0, "a tracked frame after the world was lost");
                tracked_frames += 1;
            }
            surgnav_hmd::frames::Hl2ssCameraPose::Lost => {
                // Sent flagged, never placed at a made-up pose.
                assert_eq!(frame.frame.world_tracking, WorldTracking::Lost);
                assert_eq!(frame.frame.hmd_from_camera, Isometry3::identity());
                lost_frames += 1;
            }
        }
    }
    assert!(tracked_frames >= 1, "the tracked frames came through");
    assert!(
        lost_frames >= 1,
        "the frames without a world pose came through"
    );
    assert_eq!(
        source
            .counters()
            .tracking_lost
            .load(std::sync::atomic::Ordering::Relaxed),
        6
    );
    let (pose, since) = status.world_pose();
    assert_eq!(pose, WorldPose::Lost);
    assert!(since.is_some());
}

/// Streams `script` from a fake hl2ss announcing `announced` through the real session
/// pipeline until `count` updates came back; returns what the stream saw.
async fn stream_script(
    app: surgnav_config::Application,
    announced: Intrinsics,
    script: Vec<FakePacket>,
    count: usize,
) -> Arc<Seen> {
    let fake = FakeHl2ss::start(FakeHl2ssConfig {
        intrinsics: announced,
        scripts: vec![script],
        fps: 10.0,
        boot_ticks: 36_000_000_000,
    });
    let server = start_with_sessions(config(), hub(app)).await;
    let mut headset_config = server.headset("hl2-a");
    headset_config.cameras.clear();
    let clock = headset_config.clock;
    let source = tokio::task::spawn_blocking({
        let options = options(&fake);
        move || Hl2ssSource::open(options, clock)
    })
    .await
    .unwrap()
    .unwrap();
    let seen = Arc::new(Seen::default());
    stream_observed(
        &endpoint(),
        headset_config,
        Box::new(source),
        stream_options(),
        seen.clone(),
        seen.until(move |updates| updates.len() >= count),
    )
    .await
    .unwrap();
    server.stop().await;
    seen
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frames_without_a_world_pose_are_detected_but_place_nothing_in_the_world() {
    let app = application();
    let (_simulator, frames) = sim_frames(&app, 16);
    let mut script: Vec<FakePacket> = frames[..8].iter().map(tracked).collect();
    script.extend(frames[8..].iter().map(|f| packet(f, FakePose::Lost)));
    let seen = stream_script(app, frames[0].reported_intrinsics, script, 12).await;
    let updates = seen.updates.lock().unwrap().clone();
    let captured = seen.frames.lock().unwrap().clone();
    let mut answered_lost = 0;
    let mut last_known: Option<&ReceivedUpdate> = None;
    for update in &updates {
        let Some((_, frame)) = captured
            .iter()
            .find(|(s, _)| *s == update.update.frame_sequence)
        else {
            continue;
        };
        match (&update.update.camera_world_pose, frame.world_tracking) {
            (CameraWorldPose::Known, WorldTracking::Tracked) => last_known = Some(update),
            (CameraWorldPose::Lost { bodies_seen }, WorldTracking::Lost) => {
                answered_lost += 1;
                // The markers were still found in the camera image.
                assert!(
                    bodies_seen.iter().any(|b| b == "head_reference"),
                    "{bodies_seen:?}"
                );
                for body in &update.update.bodies {
                    // Nothing was measured in the world from it: each body ages as unseen,
                    // holding the pose of the last frame that had a world pose (or none).
                    assert_ne!(body.state, TrackingState::Tracked, "{}", body.body_id);
                    let held = last_known
                        .and_then(|u| u.update.bodies.iter().find(|b| b.body_id == body.body_id))
                        .and_then(|b| b.hmd_from_body);
                    assert!(
                        body.hmd_from_body.is_none() || body.hmd_from_body == held,
                        "{} moved",
                        body.body_id
                    );
                }
            }
            (said, flagged) => panic!("update says {said:?} for a frame {flagged:?}"),
        }
    }
    assert!(last_known.is_some(), "the tracked frames were answered");
    assert!(
        answered_lost >= 2,
        "only {answered_lost} lost frames answered"
    );
}

/// The HoloLens 2 PV preset at 760x428 with its focal lengths scaled by `scale`, as an
/// autofocus change leaves it.
fn focused(scale: f64) -> Intrinsics {
    let k = CameraPreset::Hl2Pv760x428.intrinsics().unwrap();
    Intrinsics::new(
        k.width_px(),
        k.height_px(),
        k.focal_px().map(|f| f * scale),
        k.principal_point_px(),
        k.distortion(),
    )
    .unwrap()
}

/// `count` frames of `app`'s head-motion scenario rendered through `intrinsics`.
fn sim_frames_through(
    app: &surgnav_config::Application,
    intrinsics: Intrinsics,
    count: usize,
) -> Vec<SimFrame> {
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
        intrinsics,
        SimSettings {
            frames: count,
            fps: 30.0,
            ..SimSettings::default()
        },
    )
    .unwrap();
    (0..count).map(|i| simulator.frame(i)).collect()
}

/// A 3 % longer focal length than announced: inside the bound, and 3 % of the depth (15 mm
/// at half a metre) off when ignored.
const FOCUS_SCALE: f64 = 1.03;
/// Bodies from refocused H264 frames against the truth of the frame matched by camera pose:
/// mostly under 1.2 mm, once 3.1 mm seen; ignoring the focus change is off by 15 mm.
const AUTOFOCUS_BODY_MM: f64 = 4.0;

/// The largest position error of the tracked bodies of `update` against `truth`, mm, and
/// the body it is of.
fn worst_body_error_mm(update: &TrackingUpdate, truth: &SimFrame) -> Option<(f64, String)> {
    update
        .bodies
        .iter()
        .filter(|b| b.state == TrackingState::Tracked)
        .filter_map(|b| {
            let true_body = truth.truth.bodies.iter().find(|t| t.name == b.body_id)?;
            let error = b.hmd_from_body?.inverse() * true_body.hmd_from_body;
            Some((error.translation.vector.norm(), b.body_id.clone()))
        })
        .max_by(|a, b| a.0.total_cmp(&b.0))
}

/// A simulator frame as the server receives it: raw grey, with `intrinsics_override`.
fn server_frame(
    frame: &SimFrame,
    sequence: u64,
    intrinsics_override: Option<Intrinsics>,
) -> CameraFrame {
    CameraFrame {
        sequence,
        capture_time_ns: frame.capture_time_ns,
        hmd_from_camera: frame.reported_hmd_from_camera,
        camera_id: 0,
        intrinsics_override,
        image: FrameImage::new(
            PixelFormat::Gray8,
            ImageEncoding::Raw {
                stride_bytes: frame.image.width,
            },
            frame.image.width,
            frame.image.height,
            bytes::Bytes::from(frame.image.data.clone()),
        )
        .unwrap(),
        world_tracking: WorldTracking::Tracked,
    }
}

#[test]
fn a_frame_s_own_intrinsics_give_its_pose_and_a_report_past_the_bound_is_refused() {
    let app = application();
    let announced = focused(1.0);
    let refocused = sim_frames_through(&app, focused(FOCUS_SCALE), 6);
    let hub = hub(app);
    let worst = |device: &str, reported: Option<Intrinsics>| -> f64 {
        let mut processor = hub.processor(device, "");
        let mut worst: f64 = 0.0;
        for (i, frame) in refocused.iter().enumerate() {
            let update = processor
                .process(server_frame(frame, i as u64 + 1, reported), &announced)
                .unwrap();
            worst = worst.max(worst_body_error_mm(&update, frame).map_or(0.0, |(e, _)| e));
        }
        worst
    };
    // With the frame's own intrinsics the bodies are where the truth is; with the announced
    // ones they are off along the viewing ray.
    let with_own = worst("hl2-own", Some(focused(FOCUS_SCALE)));
    let with_announced = worst("hl2-announced", None);
    assert!(with_own < BODY_TRANSLATION_MM, "{with_own:.2} mm");
    assert!(
        with_announced > 4.0 * BODY_TRANSLATION_MM,
        "ignoring the focus change costs only {with_announced:.2} mm: the test shows nothing"
    );
    // A focal length 20 % off is not a focus change: refused, saying what and by how much.
    let mut processor = hub.processor("hl2-wild", "");
    let error = processor
        .process(
            server_frame(&refocused[0], 1, Some(focused(1.2))),
            &announced,
        )
        .unwrap_err();
    assert!(
        error.message.contains("intrinsics_override fx")
            && error.message.contains("20.0 %")
            && error.message.contains("frame refused"),
        "{error}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_autofocus_change_reported_by_hl2ss_reaches_the_server_and_gives_the_true_pose() {
    let app = application();
    let refocused = sim_frames_through(&app, focused(FOCUS_SCALE), 16);
    let script: Vec<FakePacket> = refocused
        .iter()
        .map(|f| FakePacket::Frame {
            gray: Arc::new(f.image.data.clone()),
            pose: FakePose::Camera(f.reported_hmd_from_camera),
            intrinsics: Some(focused(FOCUS_SCALE)),
        })
        .collect();
    // The calibration hl2ss announces is the unfocused one.
    let seen = stream_script(app, focused(1.0), script, 10).await;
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
        // The frame carried the metadata's intrinsics (f32 on hl2ss's wire).
        let own = frame
            .intrinsics
            .expect("the frame's own intrinsics were sent");
        assert!((own.focal_px()[0] / focused(FOCUS_SCALE).focal_px()[0] - 1.0).abs() < 1e-6);
        let truth = nearest(&refocused, &frame.hmd_from_camera);
        if let Some((error_mm, body)) = worst_body_error_mm(&update.update, truth) {
            assert!(
                error_mm < AUTOFOCUS_BODY_MM,
                "{body}: {error_mm:.2} mm from the truth"
            );
            compared += 1;
        }
    }
    assert!(compared >= 5, "only {compared} updates compared");
}

/// Fake hl2ss → `Hl2ssSource` → the server's pipeline → the display loop → `--display hl2ss`
/// → the fake's Unity scene, for `script`; returns the fake (its scene), what the stream saw,
/// and the display's report, after the stream ended and the display stopped.
async fn round_trip(
    app: surgnav_config::Application,
    frames: &[SimFrame],
    script: Vec<FakePacket>,
    check_before_stop: impl Fn(&FakeHl2ss, &Seen) + Send + 'static,
) -> (
    FakeHl2ss,
    Arc<Seen>,
    surgnav_hmd::hl2ss::display::Hl2ssDisplayReport,
) {
    let tracked = script
        .iter()
        .filter(|p| {
            matches!(
                p,
                FakePacket::Frame {
                    pose: FakePose::Camera(_),
                    ..
                }
            )
        })
        .count();
    let fake = Arc::new(FakeHl2ss::start(FakeHl2ssConfig {
        intrinsics: frames[0].reported_intrinsics,
        scripts: vec![script],
        fps: 10.0,
        boot_ticks: 36_000_000_000,
    }));
    let server = start_with_sessions(config(), hub(app.clone())).await;
    let mut headset_config = server.headset("hl2-a");
    headset_config.cameras.clear();
    let clock = headset_config.clock;
    let source = tokio::task::spawn_blocking({
        let options = options(&fake);
        move || Hl2ssSource::open(options, clock)
    })
    .await
    .unwrap()
    .unwrap();
    let status = source.status();
    // The display as `surgnav-hmd --display hl2ss` builds it.
    let inputs = surgnav_render::display::SharedInputs::new();
    let see_through =
        surgnav_hmd::see_through::SeeThrough::new(source.camera().intrinsics, inputs.clone());
    let frame_loop = surgnav_render::display::FrameLoop::new(
        surgnav_render::scene::SceneState::from_application(&app),
        inputs,
        Box::new(surgnav_hmd::see_through::DisplayClock(clock)),
    );
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let display = std::thread::spawn({
        let stop = Arc::clone(&stop);
        let address = format!("127.0.0.1:{}", fake.umq_port).parse().unwrap();
        let app = app.clone();
        move || {
            let options = surgnav_hmd::hl2ss::Hl2ssDisplayOptions::new(address);
            surgnav_hmd::hl2ss::run_hl2ss_display(frame_loop, &app, Some(status), &options, &stop)
                .unwrap()
        }
    });
    let seen = Arc::new(Seen::default());
    let endpoint = endpoint();
    let observer = Arc::new(Both(seen.clone(), see_through));
    // Until the last tracked frame's update is back (frames are numbered as captured; a
    // frame replaced before capture is skipped, so wait for the fake's last frame to be
    // captured, then its update).
    let waiting = seen.clone();
    let fake_sent = Arc::clone(&fake);
    // The check runs while the stream is still up (its end withdraws the overlay).
    stream_observed(
        &endpoint,
        headset_config,
        Box::new(source),
        stream_options(),
        observer,
        async move {
            let _ = tokio::time::timeout(WAIT * 3, async {
                loop {
                    let notified = waiting.changed.notified();
                    let all_sent = fake_sent.with_recorded(|r| r.frames_sent.len()) >= tracked;
                    let newest = waiting.frames.lock().unwrap().last().map(|(s, _)| *s);
                    let answered = waiting
                        .updates
                        .lock()
                        .unwrap()
                        .iter()
                        .any(|u| Some(u.update.frame_sequence) == newest);
                    if all_sent && answered && newest.is_some() {
                        return;
                    }
                    tokio::select! {
                        () = notified => {}
                        () = tokio::time::sleep(Duration::from_millis(50)) => {}
                    }
                }
            })
            .await;
            tokio::task::spawn_blocking(move || check_before_stop(&fake_sent, &waiting))
                .await
                .unwrap();
        },
    )
    .await
    .unwrap();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let report = tokio::task::spawn_blocking(move || display.join().unwrap())
        .await
        .unwrap();
    server.stop().await;
    let fake = Arc::try_unwrap(fake).ok().unwrap();
    (fake, seen, report)
}

/// The fake's active world-placed objects of `primitive` whose first scale is `scale_m`, as
/// poses in the headset's world (mm).
fn placed(
    scene: &surgnav_tests::hl2ss::UnityScene,
    primitive: surgnav_hmd::hl2ss::umq::Primitive,
    scale_y_m: f32,
) -> Vec<Isometry3<f64>> {
    scene
        .objects
        .values()
        .filter(|o| o.active && o.primitive == Some(primitive))
        .filter_map(|o| o.transform.filter(|(_, head_locked)| !head_locked))
        .filter(|(t, _)| (t.scale[1] - scale_y_m).abs() < 1e-6)
        .map(|(t, _)| surgnav_hmd::frames::hmd_pose_from_unity_mm(t.position_m, t.rotation_xyzw))
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn holograms_in_the_unity_scene_stand_where_the_truth_is_and_go_when_the_display_stops() {
    use surgnav_hmd::hl2ss::holograms::TIP_RADIUS_MM;
    use surgnav_hmd::hl2ss::umq::Primitive;
    let app = application();
    let (_simulator, frames) = sim_frames(&app, 16);
    let script = frames.iter().map(tracked).collect();
    let truth = frames.last().unwrap().clone();
    let (fake, seen, report) = round_trip(app, &frames, script, move |fake, seen| {
        // The last update: the last frame's (the fake then sends nothing, so it is not
        // replaced), with the pointer tracked.
        let update = seen.updates.lock().unwrap().last().cloned().unwrap();
        let tool = update
            .update
            .tools
            .iter()
            .find(|t| t.tool_id == "pointer_80")
            .cloned()
            .unwrap();
        let hmd_from_tip = tool.hmd_from_tip.expect("the pointer's tip is tracked");
        let true_body = truth
            .truth
            .bodies
            .iter()
            .find(|b| b.name == "pointer_80")
            .unwrap();
        let true_tip = true_body.hmd_from_body * TIP_IN_BODY_MM;
        let true_extension = true_body.hmd_from_body.rotation * -nalgebra::Vector3::y();
        let tip_scale = (2.0 * TIP_RADIUS_MM / 1000.0) as f32;
        // The display sends what changed as it arrives: wait for the scene to show this update.
        fake.wait_for(WAIT, |r| {
            let tips = placed(&r.scene, Primitive::Sphere, tip_scale);
            tips.iter()
                .any(|t| {
                    (t.translation.vector - hmd_from_tip.translation.vector).norm()
                        < HOLOGRAM_VS_UPDATE_MM
                })
                .then_some(())
        })
        .unwrap();
        fake.with_recorded(|r| {
            let tips = placed(&r.scene, Primitive::Sphere, tip_scale);
            let tip = tips
                .iter()
                .find(|t| {
                    (t.translation.vector - hmd_from_tip.translation.vector).norm()
                        < HOLOGRAM_VS_UPDATE_MM
                })
                .unwrap();
            let tip_error = (tip.translation.vector - true_tip.coords).norm();
            assert!(
                tip_error < HOLOGRAM_MM,
                "tip {tip_error:.3} mm from the truth"
            );
            // The extension: a cylinder 150 mm long (scale y 0.075 m) along the shaft, beyond
            // the tip.
            let expected_centre = true_tip.coords + true_extension * 75.0;
            // pointer_50 has one too: take the one beyond this tip.
            let extension = placed(&r.scene, Primitive::Cylinder, 0.075)
                .into_iter()
                .min_by(|a, b| {
                    let d = |e: &Isometry3<f64>| (e.translation.vector - expected_centre).norm();
                    d(a).total_cmp(&d(b))
                })
                .expect("the pointer's extension is shown");
            let direction = extension.rotation * nalgebra::Vector3::y();
            let angle = direction.angle(&true_extension).to_degrees();
            assert!(
                angle < HOLOGRAM_DEG || (180.0 - angle) < HOLOGRAM_DEG,
                "extension {angle:.3}° off the truth"
            );
            let centre = extension.translation.vector;
            assert!(
                (centre - expected_centre).norm() < 2.0 * HOLOGRAM_MM,
                "extension centre {centre} against {expected_centre}"
            );
            // Every batch went in a display list (the sample applies each in one frame).
            assert_eq!(r.scene.outside_display_lists, 0);
            assert!(r.scene.display_lists >= 2);
        });
    })
    .await;
    assert!(report.display_lists >= 2, "{report:?}");
    assert!(!seen.updates.lock().unwrap().is_empty());
    // Stopped: everything it made is gone.
    fake.wait_for(WAIT, |r| {
        (r.scene.objects.is_empty() && r.scene.disconnects >= 1).then_some(())
    })
    .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lost_world_tracking_withdraws_the_holograms_and_shows_the_banner_head_locked() {
    let app = application();
    let (_simulator, frames) = sim_frames(&app, 12);
    let mut script: Vec<FakePacket> = frames[..8].iter().map(tracked).collect();
    script.extend(frames[8..].iter().map(|f| packet(f, FakePose::Lost)));
    let (_fake, _seen, _report) = round_trip(app, &frames, script, |fake, _| {
        fake.wait_for(WAIT, |r| {
            let banner = r.scene.objects.values().find(|o| {
                o.active
                    && o.transform.is_some_and(|(_, head_locked)| head_locked)
                    && o.text
                        .as_deref()
                        .is_some_and(|t| t.contains("LOST ITS WORLD TRACKING"))
            })?;
            // Red, and nothing world-placed left showing.
            let world_placed = r
                .scene
                .objects
                .values()
                .filter(|o| o.active && o.transform.is_some_and(|(_, head_locked)| !head_locked))
                .count();
            (banner.rgba == Some(surgnav_hmd::hl2ss::holograms::BANNER_RGBA) && world_placed == 0)
                .then_some(())
        })
        .unwrap();
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn truncated_oversized_stalled_and_bad_pose_streams_reconnect_without_a_panic() {
    let app = application();
    let (_simulator, frames) = sim_frames(&app, 6);
    let mut nan = surgnav_hmd::frames::hl2ss_camera_pose(&frames[2].reported_hmd_from_camera);
    nan[13] = f32::NAN;
    let mut scaled = surgnav_hmd::frames::hl2ss_camera_pose(&frames[2].reported_hmd_from_camera);
    scaled[0] *= 1.05;
    let scripts = vec![
        // Cut in the middle of a packet.
        vec![
            tracked(&frames[0]),
            FakePacket::Truncated {
                payload_bytes: 1000,
            },
        ],
        // A payload far over any frame of the format.
        vec![
            tracked(&frames[1]),
            FakePacket::Truncated {
                payload_bytes: u32::MAX,
            },
        ],
        // A NaN pose and a scaled one (refused, not streamed), then a server that stops.
        vec![
            packet(&frames[2], FakePose::Raw(nan)),
            packet(&frames[2], FakePose::Raw(scaled)),
            tracked(&frames[3]),
            FakePacket::Stall,
        ],
        vec![tracked(&frames[4]), tracked(&frames[5])],
    ];
    let fake = FakeHl2ss::start(FakeHl2ssConfig {
        intrinsics: frames[0].reported_intrinsics,
        scripts,
        fps: 10.0,
        boot_ticks: 36_000_000_000,
    });
    let mut options = options(&fake);
    options.read_timeout = Duration::from_millis(500);
    let clock = surgnav_hmd::HeadsetClock::new();
    let mut source = Hl2ssSource::open(options, clock).unwrap();
    let mut received = Vec::new();
    while let Some(frame) = source.next_hl2ss_frame(Duration::from_secs(5)) {
        received.push(nearest(&frames, &frame.frame.hmd_from_camera).index);
        if received.last() == Some(&5) {
            break;
        }
    }
    // Every connection's good frames arrived, in order, after each fault.
    assert_eq!(received, vec![0, 1, 3, 4, 5]);
    let counters = source.counters();
    let load = |c: &std::sync::atomic::AtomicU64| c.load(std::sync::atomic::Ordering::Relaxed);
    assert_eq!(load(&counters.bad_poses), 2);
    assert!(
        load(&counters.reconnects) >= 3,
        "{}",
        load(&counters.reconnects)
    );
    assert_eq!(fake.with_recorded(|r| r.configs.len()), 4);
}

#[test]
fn a_calibration_takes_no_sample_from_a_frame_without_a_world_pose() {
    let app = application();
    let (_simulator, frames) = sim_frames(&app, 12);
    let hub = hub(app);
    let step = hub
        .start_calibration(&surgnav_core::session::StartCalibration {
            session_id: String::new(),
            tool_id: "pointer_80".into(),
            method: surgnav_core::session::Method::Pivot,
            hole: None,
            duration_s: Some(60.0),
            device_id: None,
            review: true,
        })
        .unwrap();
    let samples = || hub.step_status("", &step.step_id).unwrap().samples;
    let mut processor = hub.processor("hl2-a", "");
    let announced = frames[0].reported_intrinsics;
    let mut seen_without_world = 0;
    for (i, frame) in frames[..6].iter().enumerate() {
        let lost = CameraFrame {
            hmd_from_camera: Isometry3::identity(),
            world_tracking: WorldTracking::Lost,
            ..server_frame(frame, i as u64 + 1, None)
        };
        let update = processor.process(lost, &announced).unwrap();
        if let CameraWorldPose::Lost { bodies_seen } = &update.camera_world_pose {
            seen_without_world += usize::from(bodies_seen.iter().any(|b| b == "pointer_80"));
        }
    }
    assert!(
        seen_without_world >= 3,
        "the pointer was seen in the camera"
    );
    assert_eq!(samples(), 0, "a frame without a world pose gave a sample");
    for (i, frame) in frames[6..].iter().enumerate() {
        processor
            .process(server_frame(frame, i as u64 + 7, None), &announced)
            .unwrap();
    }
    assert!(samples() >= 3, "tracked frames give samples: {}", samples());
}
