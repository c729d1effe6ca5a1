#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

//! The remedies for systematic headset errors, per device, through the live server: a headset
//! camera calibration run by the operator over gRPC + TLS on the headset's own frames streamed
//! over QUIC (ChArUco board views rendered by surgnav-sim), accepted, kept in the device file
//! and in force for the device's frames after a restart; and a time offset put in force on the
//! hub, re-stamping the device's frames from its pose stream, also after a restart; and a print
//! scale from two divots of known spacing estimated on the device's raw poses and accepted per
//! marker.

use std::path::Path;
use std::sync::Arc;

use bytes::Bytes;
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use surgnav_core::camera::{Distortion, Intrinsics, RadialTangential};
use surgnav_core::frame::{CameraFrame, FrameImage, ImageEncoding, PixelFormat};
use surgnav_core::session::{
    PrintScaleSource, StartPrintScale, StartTimeOffset, StepPhase, TimeOffsetRecord,
    TimeOffsetStatus,
};
use surgnav_engine::calibration_views::charuco_views;
use surgnav_hmd::HeadsetEvent;
use surgnav_hmd::encode::{Encoding, encode};
use surgnav_hmd::source::CapturedFrame;
use surgnav_proto::v1;
use surgnav_server::control::ControlService;
use surgnav_server::devices::DeviceStore;
use surgnav_server::session::SessionError;
use surgnav_server::session::device_hub::DeviceStepConfig;
use surgnav_server::session::device_step::{
    Accepted, DevicePoses, DeviceStep, DeviceStepKind, DeviceStepStatus, Lifecycle,
    TransitionRefused,
};
use surgnav_server::session::device_steps::DEFAULT_BOARD;
use surgnav_server::session::{SessionConfig, SessionHub};
use surgnav_tests::operator::{authorised, start_control, start_with_sessions};
use surgnav_tests::{WAIT, config, endpoint, next_matching, next_update};
use surgnav_vision::camera_calibration::CollectorConfig;

const DEVICE: &str = "hl2-a";
/// Board views streamed; the collector is set to need 10.
const VIEWS: usize = 14;
/// The focal-length target, 0.3 % of the truth, with slack for 10-14 views at 640x360.
const FOCAL_TOLERANCE: f64 = 0.004;

fn application() -> surgnav_config::Application {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/examples/minimal.toml"
    );
    surgnav_config::load(Path::new(path)).unwrap()
}

fn hub(state_dir: &Path) -> SessionHub {
    SessionHub::new(
        Arc::new(application()),
        SessionConfig::default(),
        surgnav_vision::TrackerOptions::default(),
        false,
        Some(state_dir),
        "default",
    )
    .with_device_steps(DeviceStepConfig {
        collector: CollectorConfig {
            min_views: 10,
            ..CollectorConfig::default()
        },
        ..DeviceStepConfig::default()
    })
}

/// The camera's truth: what the simulator renders with.
fn truth() -> Intrinsics {
    Intrinsics::new(
        640,
        360,
        [505.0, 505.0],
        [322.0, 177.5],
        Distortion::RadialTangential(RadialTangential {
            k1: -0.06,
            k2: 0.02,
            ..RadialTangential::default()
        }),
    )
    .unwrap()
}

/// What the headset announces in its Hello: 1.5 % focal, 5 px principal point, no distortion.
fn announced() -> Intrinsics {
    Intrinsics::new(
        640,
        360,
        [512.575, 512.575],
        [327.0, 182.5],
        Distortion::None,
    )
    .unwrap()
}

fn wire_frame(headset: &surgnav_hmd::Headset, sequence: u64, gray: &[u8]) -> v1::CameraFrame {
    let captured = CapturedFrame {
        capture_time_ns: headset.clock().now_ns(),
        hmd_from_camera: Isometry3::identity(),
        width_px: 640,
        height_px: 360,
        gray: Bytes::copy_from_slice(gray),
        world_tracking: Default::default(),
        intrinsics: None,
    };
    encode(&captured, 0, sequence, Encoding::RawGray).unwrap()
}

/// A frame as the processor gets it, for checking what the device's frames are given.
fn domain_frame(capture_time_ns: i64, hmd_from_camera: Isometry3<f64>) -> CameraFrame {
    CameraFrame {
        sequence: 1,
        camera_id: 0,
        capture_time_ns,
        hmd_from_camera,
        image: FrameImage::new(
            PixelFormat::Gray8,
            ImageEncoding::Raw { stride_bytes: 640 },
            640,
            360,
            Bytes::from(vec![0u8; 640 * 360]),
        )
        .unwrap(),
        intrinsics_override: None,
        world_tracking: Default::default(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_headset_camera_calibrated_by_the_operator_stays_in_force_after_a_restart() {
    let state = tempfile::tempdir().unwrap();
    let views = charuco_views(&DEFAULT_BOARD, &truth(), 420.0, 30.0, VIEWS, 0.0).unwrap();
    let hub = hub(state.path());
    let server = start_with_sessions(config(), hub.clone()).await;
    let mut control =
        start_control(ControlService::new("device calibration test").with_sessions(hub.clone()))
            .await;
    let mut headset_config = server.headset(DEVICE);
    headset_config.cameras = vec![v1::CameraDescription {
        camera_id: 0,
        name: "pv".to_owned(),
        intrinsics: Some((&announced()).into()),
    }];
    let endpoint = endpoint();
    let mut headset = surgnav_hmd::connect(&endpoint, &headset_config)
        .await
        .unwrap();

    // Unknown device and a device that sent nothing yet: refused with the reason.
    let unknown = control
        .client
        .start_camera_calibration(authorised(v1::StartCameraCalibration {
            device_id: "nobody".to_owned(),
            ..Default::default()
        }))
        .await
        .unwrap_err();
    assert_eq!(unknown.code(), tonic::Code::NotFound, "{unknown:?}");
    let blank = vec![255u8; 640 * 360];
    headset.send_frame(&wire_frame(&headset, 1, &blank));
    next_update(&mut headset).await;

    let started = control
        .client
        .start_camera_calibration(authorised(v1::StartCameraCalibration {
            device_id: DEVICE.to_owned(),
            camera_id: Some(0),
            duration_s: 60.0,
        }))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(started.phase(), v1::DeviceStepPhase::Collecting);
    let mut watch = control
        .client
        .watch_camera_calibration(authorised(v1::DeviceRef {
            device_id: DEVICE.to_owned(),
        }))
        .await
        .unwrap()
        .into_inner();
    // One frame at a time: each is answered before the next goes (latest wins would
    // otherwise drop views). A blank frame first: refused, with the reason.
    headset.send_frame(&wire_frame(&headset, 2, &blank));
    next_update(&mut headset).await;
    for (i, (_, image)) in views.iter().enumerate() {
        headset.send_frame(&wire_frame(&headset, 3 + i as u64, &image.data));
        next_update(&mut headset).await;
    }
    let mut last = None;
    while let Some(status) = tokio::time::timeout(WAIT, watch.message())
        .await
        .unwrap()
        .unwrap()
    {
        let ended = status.phase() != v1::DeviceStepPhase::Collecting;
        last = Some(status);
        if ended {
            break;
        }
    }
    let status = last.unwrap();
    assert_eq!(status.phase(), v1::DeviceStepPhase::Pending, "{status:?}");
    assert!(status.views_refused >= 1, "{status:?}");
    assert!(
        status
            .recent_refusals
            .iter()
            .any(|r| r.frame_sequence == 2 && r.reason.contains("no marker")),
        "{status:?}"
    );
    let estimate = status.result.clone().unwrap();
    assert!(
        (estimate.announced_focal_error_pct[0] - 1.5).abs() < 0.4,
        "{estimate:?}"
    );

    // Nothing is in force before the operator accepts.
    let mut probe = domain_frame(0, Isometry3::identity());
    assert_eq!(
        hub.device(DEVICE)
            .prepare(&mut probe, &announced(), 0)
            .unwrap(),
        announced()
    );
    let record = control
        .client
        .accept_camera_calibration(authorised(v1::DeviceRef {
            device_id: DEVICE.to_owned(),
        }))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(record.cameras.len(), 1, "{record:?}");
    assert!(record.file.ends_with("devices/hl2-a.json"), "{record:?}");
    let accepted: Intrinsics = record.cameras[0]
        .intrinsics
        .as_ref()
        .unwrap()
        .try_into()
        .unwrap();
    assert!((accepted.focal_px()[0] / truth().focal_px()[0] - 1.0).abs() < FOCAL_TOLERANCE);
    assert_eq!(
        hub.device(DEVICE)
            .prepare(&mut probe, &announced(), 0)
            .unwrap(),
        accepted
    );
    // A second accept has nothing pending.
    let again = control
        .client
        .accept_camera_calibration(authorised(v1::DeviceRef {
            device_id: DEVICE.to_owned(),
        }))
        .await
        .unwrap_err();
    assert_eq!(again.code(), tonic::Code::FailedPrecondition, "{again:?}");

    // The wearer starts a time-offset estimate of this headset from its own control stream.
    assert!(headset.send_command(v1::HeadsetCommand {
        command_id: 9,
        command: Some(v1::headset_command::Command::StartTimeOffset(
            v1::StartTimeOffset::default()
        )),
    }));
    let result = match next_matching(
        &mut headset,
        |e| matches!(e, HeadsetEvent::CommandResult(r) if r.command_id == 9),
    )
    .await
    {
        HeadsetEvent::CommandResult(result) => *result,
        other => panic!("not a command result: {other:?}"),
    };
    let Some(v1::command_result::Outcome::TimeOffset(offset)) = result.outcome else {
        panic!("{result:?}");
    };
    assert_eq!(
        (offset.device_id.as_str(), offset.body_id.as_str()),
        (DEVICE, "reference")
    );
    assert_eq!(offset.phase(), v1::DeviceStepPhase::Collecting);

    headset.close("done").await;
    control.stop().await;
    server.stop().await;
    drop(hub);

    // A new server on the same state directory: the device file puts the intrinsics back in
    // force for the device's frames, and says it joined before.
    let stored = DeviceStore::new(state.path())
        .load(DEVICE)
        .unwrap()
        .unwrap();
    assert_same(&stored.cameras[&0].intrinsics, &accepted);
    assert!(stored.sessions.contains_key("default"));
    let restarted = self::hub(state.path());
    assert_same(
        &restarted
            .device(DEVICE)
            .prepare(&mut probe, &announced(), 0)
            .unwrap(),
        &accepted,
    );
    // Frames of another size keep what the headset announces for them.
    let other = Intrinsics::new(320, 180, [256.0, 256.0], [160.0, 90.0], Distortion::None).unwrap();
    let mut small = domain_frame(0, Isometry3::identity());
    small.image = FrameImage::new(
        PixelFormat::Gray8,
        ImageEncoding::Raw { stride_bytes: 320 },
        320,
        180,
        Bytes::from(vec![0u8; 320 * 180]),
    )
    .unwrap();
    assert_eq!(
        restarted
            .device(DEVICE)
            .prepare(&mut small, &other, 0)
            .unwrap(),
        other
    );
}

/// Equal but for the last bit a JSON file may lose (serde_json parses floats to within an ulp
/// without its `float_roundtrip` feature).
fn assert_same(a: &Intrinsics, b: &Intrinsics) {
    const RELATIVE: f64 = 1e-12;
    let close = |x: f64, y: f64| (x - y).abs() <= RELATIVE * x.abs().max(1.0);
    let (fa, fb) = (a.focal_px(), b.focal_px());
    let (ca, cb) = (a.principal_point_px(), b.principal_point_px());
    assert!(
        (a.width_px(), a.height_px()) == (b.width_px(), b.height_px())
            && (0..2).all(|i| close(fa[i], fb[i]) && close(ca[i], cb[i])),
        "{a:?} != {b:?}"
    );
}

fn head_pose(t_s: f64) -> Isometry3<f64> {
    let w = std::f64::consts::TAU;
    Isometry3::from_parts(
        Translation3::new(
            40.0 * (w * 0.9 * t_s).sin(),
            25.0 * (w * 0.6 * t_s).sin(),
            10.0 * (w * 0.4 * t_s).cos(),
        ),
        UnitQuaternion::from_euler_angles(
            0.08 * (w * 0.7 * t_s).sin(),
            0.12 * (w * 0.5 * t_s).sin(),
            0.03 * (w * 0.3 * t_s).sin(),
        ),
    )
}

#[test]
fn an_accepted_time_offset_restamps_the_devices_frames_and_survives_a_restart() {
    let state = tempfile::tempdir().unwrap();
    let hub = hub(state.path());
    let device = hub.device(DEVICE);
    const OFFSET_S: f64 = 0.025;
    let hmd_from_body = Isometry3::translation(30.0, -20.0, 500.0);
    let status = hub
        .start_time_offset(&StartTimeOffset {
            device_id: Some(DEVICE.to_owned()),
            body_id: Some("reference".to_owned()),
            duration_s: Some(5.0),
        })
        .unwrap();
    let DeviceStepStatus::TimeOffset(status) = status else {
        panic!("{status:?}")
    };
    assert_eq!(status.body_id, "reference");
    let time_offset = || match hub.device_step_status(DEVICE, DeviceStepKind::TimeOffset) {
        Ok(DeviceStepStatus::TimeOffset(s)) => s,
        other => panic!("{other:?}"),
    };
    // Frames at 30 Hz stamped with the pose 25 ms late; the static reference in view.
    let mut k = 0;
    while time_offset().phase == StepPhase::Collecting {
        let t_s = f64::from(k) / 30.0;
        let t_ns = (t_s * 1e9) as i64;
        device.frame_received(&domain_frame(t_ns, head_pose(t_s + OFFSET_S)));
        device.observe(
            t_ns,
            &[(
                "reference".to_owned(),
                head_pose(t_s).inverse() * hmd_from_body,
            )],
            0,
        );
        k += 1;
        assert!(k < 400, "the estimate never finished");
    }
    let status = time_offset();
    let estimate = status.result.clone().expect("an estimate");
    assert!((estimate.offset_ms - 25.0).abs() < 2.0, "{status:?}");
    hub.accept_device_step(DEVICE, DeviceStepKind::TimeOffset)
        .unwrap();
    let record = hub.device_snapshot(DEVICE).unwrap().record;
    assert_eq!(
        record.time_offset.as_ref().unwrap().offset_ms,
        estimate.offset_ms
    );

    // The next frame is re-stamped: its pose is the stream's at capture time less the offset,
    // i.e. (with the stream's poses 25 ms late) the camera's true pose.
    let t_s = f64::from(k) / 30.0;
    let t_ns = (t_s * 1e9) as i64;
    let mut frame = domain_frame(t_ns, head_pose(t_s + OFFSET_S));
    device.frame_received(&frame);
    device.prepare(&mut frame, &announced(), 0).unwrap();
    let error_mm =
        (frame.hmd_from_camera.translation.vector - head_pose(t_s).translation.vector).norm();
    // Linear interpolation over 33 ms of sway and a ±2 ms estimate.
    assert!(error_mm < 1.0, "re-stamped pose off by {error_mm} mm");
    let stamped_error_mm =
        (head_pose(t_s + OFFSET_S).translation.vector - head_pose(t_s).translation.vector).norm();
    assert!(
        error_mm < stamped_error_mm / 3.0,
        "{error_mm} vs {stamped_error_mm}"
    );

    drop(hub);
    let restarted = self::hub(state.path());
    let device = restarted.device(DEVICE);
    let mut frame = domain_frame(t_ns, head_pose(t_s + OFFSET_S));
    for j in (0..10).rev() {
        let tj_s = t_s - f64::from(j) / 30.0;
        device.frame_received(&domain_frame(
            (tj_s * 1e9) as i64,
            head_pose(tj_s + OFFSET_S),
        ));
    }
    device.prepare(&mut frame, &announced(), 0).unwrap();
    let after_restart_mm =
        (frame.hmd_from_camera.translation.vector - head_pose(t_s).translation.vector).norm();
    assert!(
        after_restart_mm < 1.0,
        "{after_restart_mm} mm after the restart"
    );
}

/// The pose of `pointer_50` (tip by design at [0, −130, −5] mm) with its tip in `divot` of the
/// calibrator, as tracked when every marker is printed `scale` times its configured size and
/// the tip scales with the rest (as for a tip pivot-calibrated with that print): the tip,
/// measured in the calibrator's frame, lands at the divot over `scale`.
fn touching_divot(
    camera_from_calibrator: &Isometry3<f64>,
    divot_in_calibrator: nalgebra::Point3<f64>,
    scale: f64,
    k: u32,
) -> Vec<(String, Isometry3<f64>)> {
    let tip = nalgebra::Vector3::new(0.0, -130.0, -5.0);
    let a = f64::from(k) * 0.5;
    let rotation = UnitQuaternion::from_euler_angles(0.3 + 0.01 * a.sin(), 0.1, 0.02 * a.cos());
    let calibrator_from_tool = Isometry3::from_parts(
        Translation3::from(divot_in_calibrator.coords / scale - rotation * tip),
        rotation,
    );
    vec![
        ("calibrator".to_owned(), *camera_from_calibrator),
        (
            "pointer_50".to_owned(),
            camera_from_calibrator * calibrator_from_tool,
        ),
    ]
}

#[test]
fn a_print_scale_from_two_divots_is_estimated_on_the_devices_poses_and_accepted_per_marker() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/examples/ventricular_catheter.toml"
    );
    let app = surgnav_config::load(Path::new(path)).unwrap();
    let hub = SessionHub::new(
        Arc::new(app),
        SessionConfig::default(),
        surgnav_vision::TrackerOptions::default(),
        false,
        None,
        "default",
    );
    let device = hub.device(DEVICE);
    const SCALE: f64 = 1.01;

    // Refusals name what is wrong; nothing starts.
    let divots = |divots: [&str; 2], tool: &str| StartPrintScale {
        session_id: "default".to_owned(),
        device_id: DEVICE.to_owned(),
        source: PrintScaleSource::Divots {
            body_id: "calibrator".to_owned(),
            tool_id: tool.to_owned(),
            divots: divots.map(str::to_owned),
            samples_per_divot: None,
        },
    };
    let refused = |d: [&str; 2], tool: &str| {
        hub.start_print_scale(&divots(d, tool))
            .unwrap_err()
            .to_string()
    };
    let print_scale = || match hub.device_step_status(DEVICE, DeviceStepKind::PrintScale) {
        Ok(DeviceStepStatus::PrintScale(s)) => s,
        other => panic!("{other:?}"),
    };
    assert!(refused(["hole_2mm", "nope"], "pointer_50").contains("no divot \"nope\""));
    assert!(refused(["hole_2mm", "hole_3mm"], "pointer_50").contains("too close"));
    assert!(refused(["hole_2mm", "hole_5mm"], "pointer_80").contains("no tip yet"));

    let status = hub
        .start_print_scale(&divots(["hole_2mm", "hole_5mm"], "pointer_50"))
        .unwrap();
    assert_eq!(*status.phase(), StepPhase::Collecting);
    let camera_from_calibrator = Isometry3::from_parts(
        Translation3::new(20.0, 10.0, 450.0),
        UnitQuaternion::from_euler_angles(2.8, 0.15, 0.0),
    );
    let mut k = 0;
    for (divot, x) in [("hole_2mm", -25.0), ("hole_5mm", 25.0)] {
        let at = nalgebra::Point3::new(x, 45.0, -40.0);
        for _ in 0..30 {
            let t_ns = i64::from(k) * 33_333_333;
            device.observe(
                t_ns,
                &touching_divot(&camera_from_calibrator, at, SCALE, k),
                t_ns,
            );
            k += 1;
        }
        let status = print_scale();
        assert!(status.frames >= 30, "{divot}: {status:?}");
    }
    let status = print_scale();
    assert_eq!(status.phase, StepPhase::Pending, "{status:?}");
    let result = status.result.clone().unwrap();
    assert!((result.scale - SCALE).abs() < 1e-6, "{result:?}");
    assert!(result.warning);

    hub.accept_device_step(DEVICE, DeviceStepKind::PrintScale)
        .unwrap();
    let record = hub.snapshot("default").unwrap().record;
    for marker in ["pointer_small", "calibrator_top", "calibrator_front"] {
        let accepted = record
            .print_scale
            .get(marker)
            .unwrap_or_else(|| panic!("{marker} not in {:?}", record.print_scale));
        assert!((accepted.scale - SCALE).abs() < 1e-6);
        assert_eq!(accepted.body_id, "calibrator");
    }
}

/// A device step written only here, to show what a new step needs: a type implementing
/// `DeviceStep` (its lifecycle from the engine's `Lifecycle`), started through the hub's
/// generic call. This one takes an offset the operator measured elsewhere and completes
/// once its static body has been seen in `frames_required` frames of the device, so it
/// cannot be accepted for a headset that is not streaming.
#[derive(Debug)]
struct EnteredOffset {
    life: Lifecycle<TimeOffsetRecord>,
    device_id: String,
    body_id: String,
    offset_ms: f64,
    frames_seen: u32,
    frames_required: u32,
}

impl DeviceStep for EnteredOffset {
    fn kind(&self) -> DeviceStepKind {
        DeviceStepKind::TimeOffset
    }
    fn step_id(&self) -> &str {
        self.life.step_id()
    }
    fn phase(&self) -> &StepPhase {
        self.life.phase()
    }
    fn offer_poses(&mut self, poses: &DevicePoses<'_>) -> bool {
        if !poses
            .camera_from_bodies
            .iter()
            .any(|(b, _)| *b == self.body_id)
        {
            return false;
        }
        self.frames_seen += 1;
        if self.frames_seen >= self.frames_required {
            self.life.complete(TimeOffsetRecord {
                offset_ms: self.offset_ms,
                uncertainty_ms: 0.0,
                residual_rms_mm: 0.0,
                uncompensated_residual_rms_mm: 0.0,
                rms_speed_mm_per_s: 0.0,
                samples_used: self.frames_seen,
                body_id: self.body_id.clone(),
                estimated_unix_ms: 0,
                accepted_unix_ms: 0,
            });
        }
        true
    }
    fn finish(&mut self, _now_ns: i64) -> Result<(), TransitionRefused> {
        Err(self.life.refuse_finish())
    }
    fn cancel(&mut self, _now_ns: i64) -> Result<(), TransitionRefused> {
        self.life.cancel()
    }
    fn reject(&mut self) -> Result<(), TransitionRefused> {
        self.life.reject()
    }
    fn accept(&mut self, now_unix_ms: u64) -> Result<Accepted, TransitionRefused> {
        let record = self.life.accept()?;
        record.accepted_unix_ms = now_unix_ms;
        Ok(Accepted::TimeOffset(record.clone()))
    }
    fn status(&self, _now_ns: i64) -> DeviceStepStatus {
        DeviceStepStatus::TimeOffset(TimeOffsetStatus {
            estimate_id: self.life.step_id().to_owned(),
            device_id: self.device_id.clone(),
            body_id: self.body_id.clone(),
            phase: self.life.phase().clone(),
            samples: self.frames_seen,
            samples_required: self.frames_required,
            elapsed_s: 0.0,
            duration_s: 0.0,
            result: self.life.result().cloned(),
        })
    }
}

#[test]
fn a_new_device_step_runs_through_the_hubs_generic_lifecycle_and_its_result_goes_in_force() {
    let state = tempfile::tempdir().unwrap();
    let hub = hub(state.path());
    let device = hub.device(DEVICE);
    let start = || {
        hub.start_device_step(DEVICE, DeviceStepKind::TimeOffset, |step_id, _| {
            Ok(Box::new(EnteredOffset {
                life: Lifecycle::new(DeviceStepKind::TimeOffset.name(), step_id),
                device_id: DEVICE.to_owned(),
                body_id: "reference".to_owned(),
                offset_ms: 12.5,
                frames_seen: 0,
                frames_required: 3,
            }))
        })
    };
    let first = start().unwrap();
    assert_eq!(*first.phase(), StepPhase::Collecting);
    // One step of a kind per device: a second is refused while the first collects.
    assert!(matches!(
        start(),
        Err(SessionError::StillCollecting {
            kind: DeviceStepKind::TimeOffset,
            ..
        })
    ));
    // Nothing to accept yet, and it cannot be finished early.
    assert!(matches!(
        hub.accept_device_step(DEVICE, DeviceStepKind::TimeOffset),
        Err(SessionError::Transition(_))
    ));
    assert!(
        hub.finish_device_step(DEVICE, DeviceStepKind::TimeOffset)
            .is_err()
    );

    let reference = Isometry3::translation(0.0, 0.0, 400.0);
    for k in 0..3 {
        device.observe(k * 33_000_000, &[("reference".to_owned(), reference)], 0);
    }
    let status = hub
        .device_step_status(DEVICE, DeviceStepKind::TimeOffset)
        .unwrap();
    assert_eq!(*status.phase(), StepPhase::Pending, "{status:?}");
    hub.accept_device_step(DEVICE, DeviceStepKind::TimeOffset)
        .unwrap();
    let record = hub.device_snapshot(DEVICE).unwrap().record;
    assert_eq!(record.time_offset.as_ref().map(|t| t.offset_ms), Some(12.5));
    // Kept: a new hub on the same state directory has it.
    let again = self::hub(state.path());
    assert_eq!(
        again
            .device_registry()
            .get(DEVICE)
            .and_then(|r| r.time_offset)
            .map(|t| t.offset_ms),
        Some(12.5)
    );
}
