#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

//! A shortened demo through the real network paths (QUIC + TLS for two
//! headsets, gRPC + TLS for the operator): calibrations, registration and one
//! guided insertion seen by both headsets, with accuracy bounds.

use std::path::PathBuf;

use surgnav_demo::{DemoOptions, run};

/// Bounds for a short, low-resolution run (760x428, a few frames per step):
/// loose against the targets of the full runs in BENCHMARKS.md, tight enough
/// that a wrong frame, a lost calibration or a registration that did not
/// reach the second headset fails.
const TIP_MM: f64 = 2.0;
const REGISTRATION_MM: f64 = 3.0;
const TARGETING_MM: f64 = 5.0;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_headsets_calibrate_register_and_guide_one_insertion() {
    let config = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../config/examples/ventricular_catheter.toml"
    ));
    let mut options = DemoOptions::new(config);
    options.headsets = 2;
    options.trajectories = Some(1);
    options.fps = 10.0;
    options.supersample = 1;
    options.pivot_s = 6.0;
    options.calibrator_s = 9.0;
    options.landmark_dwell_s = 2.5;
    options.insertion_s = 2.0;
    let report = run(&options).await.unwrap();
    println!("{}", report.text());
    for c in &report.calibrations {
        assert!(c.tip_error_mm < TIP_MM, "{c:?}");
    }
    assert!(report.landmarks_captured.len() >= 6, "{:?}", report.landmarks_refused);
    assert!(report.fre_mm < REGISTRATION_MM);
    assert!(report.registration_error_at_targets_mm.mean < REGISTRATION_MM);
    assert_eq!(report.targeting.len(), 2, "one insertion per headset");
    for t in &report.targeting {
        assert!(t.exit_mm.n > 0, "{} saw no guided frame", t.device_id);
        assert!(t.entry_mm.mean < TARGETING_MM && t.exit_mm.mean < TARGETING_MM, "{t:?}");
    }
    // The registration was made through hmd-1 and reached hmd-2.
    assert!(report.registered_updates.get("hmd-2").copied().unwrap_or(0) > 0);
}
