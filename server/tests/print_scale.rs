//! Print-scale corrections in the per-frame pipeline, on simulated frames: a marker tracked
//! with its configured edge times `s` is placed `s` times as far from the camera (PnP scales
//! with the edge), and the bodies' tracking goes on.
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

/// Float error of PnP on the same corners with a scaled edge.
const SCALE_TOLERANCE: f64 = 1e-6;

#[test]
fn a_print_scale_correction_scales_the_measured_distance_of_that_marker_only() {
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/examples/minimal.toml");
    let application = surgnav_config::load(&config).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let frames = frames(dir.path(), &config);
    let mut configured = Pipeline::new(&application, TrackerOptions::default()).unwrap();
    let mut corrected = Pipeline::new(&application, TrackerOptions::default()).unwrap();
    corrected
        .set_marker_scale(&[("reference".to_owned(), 1.01)].into_iter().collect())
        .unwrap();
    let mut compared = 0;
    for (frame, intrinsics) in &frames {
        let a = configured.process(frame, intrinsics).unwrap();
        let b = corrected.process(frame, intrinsics).unwrap();
        for (ma, mb) in a.measurements.bodies.iter().zip(&b.measurements.bodies) {
            assert_eq!(ma.body, mb.body);
            let ratio = mb.camera_from_body.translation.vector.norm()
                / ma.camera_from_body.translation.vector.norm();
            let expected = if ma.body == "reference" { 1.01 } else { 1.0 };
            assert!(
                (ratio - expected).abs() < SCALE_TOLERANCE,
                "{}: ratio {ratio}",
                ma.body
            );
            compared += usize::from(ma.body == "reference");
        }
    }
    assert!(compared > 0, "the reference was never seen");
}
