//! The per-frame pipeline on simulated frames: display smoothing changes
//! what the headset draws and never the raw measurements.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: setup failures fail the test

use std::path::Path;

use clap::Parser;
use surgnav_core::frame::CameraFrame;
use surgnav_sequence::{load_camera_frame, read_frames};
use surgnav_server::pipeline::Pipeline;
use surgnav_sim::cli::SimArgs;
use surgnav_vision::TrackerOptions;

#[derive(Parser)]
struct Sim {
    #[command(flatten)]
    args: SimArgs,
}

fn frames(dir: &Path, config: &Path) -> Vec<(CameraFrame, surgnav_core::camera::Intrinsics)> {
    let sim = Sim::parse_from([
        "sim",
        "head-motion",
        "--config",
        config.to_str().unwrap(),
        "--out",
        dir.to_str().unwrap(),
        "--frames",
        "6",
        "--camera",
        "hl2-760x428",
        "--supersample",
        "2",
        "--noise-sigma",
        "2",
    ]);
    surgnav_sim::cli::run(&sim.args).unwrap();
    read_frames(dir)
        .unwrap()
        .iter()
        .map(|recorded| (load_camera_frame(recorded).unwrap(), recorded.intrinsics))
        .collect()
}

#[test]
fn display_smoothing_changes_drawn_poses_but_not_raw_measurements() {
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/examples/minimal.toml");
    let application = surgnav_config::load(&config).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let frames = frames(dir.path(), &config);
    let mut raw = Pipeline::new(&application, TrackerOptions::default()).unwrap();
    let mut smoothed = Pipeline::new(&application, TrackerOptions::default())
        .unwrap()
        .with_display_smoothing();
    let mut differed = false;
    for (index, (frame, intrinsics)) in frames.iter().enumerate() {
        let a = raw.process(frame, intrinsics).unwrap();
        let b = smoothed.process(frame, intrinsics).unwrap();
        for (ma, mb) in a.measurements.bodies.iter().zip(&b.measurements.bodies) {
            assert_eq!(
                ma.hmd_from_body, mb.hmd_from_body,
                "raw measurements must not be smoothed"
            );
        }
        let drawn = |o: &surgnav_server::pipeline::PipelineOutput| {
            o.update
                .bodies
                .iter()
                .map(|b| b.hmd_from_body)
                .collect::<Vec<_>>()
        };
        if index == 0 {
            assert_eq!(
                drawn(&a),
                drawn(&b),
                "the first sample passes through the filter"
            );
        } else {
            differed |= drawn(&a) != drawn(&b);
        }
        // The raw update carries exactly the raw measurement.
        for body in &a.update.bodies {
            let measured = a
                .measurements
                .bodies
                .iter()
                .find(|m| m.body == body.body_id);
            assert_eq!(body.hmd_from_body, measured.and_then(|m| m.hmd_from_body));
        }
    }
    assert!(
        differed,
        "smoothing had no effect on a moving head's frames"
    );
}

#[test]
fn a_headset_whose_camera_poses_are_in_metres_has_its_frames_refused() {
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/examples/minimal.toml");
    let application = surgnav_config::load(&config).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let frames = frames(dir.path(), &config);
    let (first, intrinsics) = &frames[0];
    let mut pipeline = Pipeline::new(&application, TrackerOptions::default()).unwrap();
    // A head turning 40° about the neck in 1.3 s, its camera 80 mm in front of the axis, with
    // every pose's translation in metres.
    let in_metres = |yaw_deg: f64| {
        let neck = nalgebra::Isometry3::from_parts(
            nalgebra::Translation3::new(0.0, 1.6, 0.0),
            nalgebra::UnitQuaternion::from_axis_angle(
                &nalgebra::Vector3::y_axis(),
                yaw_deg.to_radians(),
            ),
        );
        neck * nalgebra::Isometry3::translation(0.0, 0.0, -0.08)
    };
    let mut refusal = None;
    for i in 0..=40u32 {
        let frame = CameraFrame {
            sequence: u64::from(i),
            capture_time_ns: i64::from(i) * 33_000_000,
            hmd_from_camera: in_metres(f64::from(i)),
            ..first.clone()
        };
        if let Err(e) = pipeline.process(&frame, intrinsics) {
            refusal = Some((i, e));
            break;
        }
    }
    let (at, error) = refusal.expect("a stream in metres is refused");
    assert!(
        at >= 30,
        "refused only once the head turned 30°, at frame {at}"
    );
    assert!(
        error.to_string().contains("in metres, not millimetres"),
        "{error}"
    );
    // The same frames in millimetres pass.
    let mut pipeline = Pipeline::new(&application, TrackerOptions::default()).unwrap();
    for i in 0..=40u32 {
        let mut pose = in_metres(f64::from(i));
        pose.translation.vector *= 1000.0;
        let frame = CameraFrame {
            sequence: u64::from(i),
            capture_time_ns: i64::from(i) * 33_000_000,
            hmd_from_camera: pose,
            ..first.clone()
        };
        pipeline.process(&frame, intrinsics).unwrap();
    }
}
