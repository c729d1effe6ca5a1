#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

//! A shortened demo through the real network paths (QUIC + TLS for two headsets, gRPC + TLS
//! for the operator): the pivot and calibrator calibrations made through the operator's calls,
//! checked against the simulator's truth in the headset's world, one insertion streamed by both
//! headsets, and the registration step's outcome reported with its reason.

use std::path::PathBuf;

use surgnav_demo::{DemoOptions, run};

/// Tip shown against the true tip after calibration, in the headset's world, for a short
/// low-resolution run (760x428, a few seconds per step); the full runs do better.
const TIP_MM: f64 = 1.0;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_headsets_through_the_network_calibrate_and_stream_an_insertion() {
    let config = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../config/examples/ventricular_catheter.toml"
    ));
    let mut options = DemoOptions::new(config);
    options.headsets = 2;
    options.trajectories = Some(1);
    options.fps = 10.0;
    options.supersample = 2;
    options.pivot_s = 6.0;
    options.calibrator_s = 9.0;
    options.landmark_dwell_s = 2.0;
    options.insertion_s = 1.5;
    let report = run(&options).await.unwrap();
    println!("{}", report.text());
    assert_eq!(report.calibrations.len(), 2);
    for c in &report.calibrations {
        assert!(c.tip_error_mm.n > 0, "{c:?}: no frame after calibration");
        assert!(c.tip_error_mm.mean < TIP_MM, "{c:?}");
    }
    // Every landmark was either captured or refused with a reason the operator can act on.
    for (landmark, why) in &report.landmarks_refused {
        assert!(!why.is_empty(), "{landmark} refused without a reason");
    }
    assert!(report.registration_refused.is_some() || report.fre_mm.is_finite());
    // Both headsets streamed the insertion and got updates back.
    assert_eq!(report.targeting.len(), 2, "one insertion per headset");
    let streamed: Vec<_> = report
        .tracking
        .iter()
        .filter(|(step, _, t)| step.starts_with("insertion") && t.updates > 0)
        .map(|(_, device, _)| device.as_str())
        .collect();
    assert!(
        streamed.contains(&"hmd-1") && streamed.contains(&"hmd-2"),
        "{streamed:?}"
    );
    assert!(report.latency.updates > 0 && report.latency.p50_ms.is_finite());
}
