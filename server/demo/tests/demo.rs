#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

//! A shortened demo through the real network paths (QUIC + TLS for two headsets, gRPC + TLS
//! for the operator): the pivot and calibrator calibrations made through the operator's calls,
//! checked against the simulator's truth in the headset's world; landmarks captured and the head
//! registered through one headset; one guided insertion streamed by both headsets, each within
//! the targeting bound.

use std::path::PathBuf;

use surgnav_demo::{DemoOptions, run};

/// Tip shown against the true tip after calibration, in the headset's world, for a short
/// low-resolution run (760x428, a few seconds per step); the full runs do better.
const TIP_MM: f64 = 1.0;
/// Registration error (FRE, and the true error at the trajectories' entries and exits): the
/// simulation target of 1 mm.
const REGISTRATION_MM: f64 = 1.0;
/// Targeting error at entry and exit, per headset: the relative display error a hand lining the
/// shown tip up with the shown target would make (the paper's headset figure is under 5 mm).
const TARGETING_MM: f64 = 2.0;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_headsets_through_the_network_calibrate_register_and_guide_an_insertion() {
    let config = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../config/examples/ventricular_catheter.toml"
    ));
    let mut options = DemoOptions::new(config);
    options.headsets = 2;
    options.trajectories = Some(1);
    options.fps = 10.0;
    // Lockstep on the simulated clock: as fast as the server answers, the same frames at any speed.
    options.real_time = false;
    options.supersample = 2;
    options.pivot_s = 6.0;
    options.calibrator_s = 9.0;
    // At 10 fps a capture needs 1.4 s of the dwell (the server asks for 10 samples).
    options.landmark_dwell_s = 3.0;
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
    // The registration made through hmd-1's frames, against the simulator's truth.
    assert!(
        report.registration_refused.is_none(),
        "{:?}",
        report.registration_refused
    );
    assert!(
        report.landmarks_captured.len() >= 4,
        "{:?}",
        report.landmarks_refused
    );
    assert!(report.fre_mm < REGISTRATION_MM, "FRE {} mm", report.fre_mm);
    let at_targets = &report.registration_error_at_targets_mm;
    assert!(
        at_targets.n > 0 && at_targets.max < REGISTRATION_MM,
        "{at_targets:?}"
    );
    // Both headsets streamed the insertion and got updates back.
    assert_eq!(report.targeting.len(), 2, "one insertion per headset");
    // It applies to the other headset too: both are guided, within the bound.
    for t in &report.targeting {
        assert!(
            report
                .registered_updates
                .get(&t.device_id)
                .copied()
                .unwrap_or(0)
                > 0,
            "{} never received the registered model",
            t.device_id
        );
        for (what, stat) in [("entry", &t.entry_mm), ("exit", &t.exit_mm)] {
            assert!(stat.n > 0, "{} {what}: no guided frame", t.device_id);
            assert!(stat.mean < TARGETING_MM, "{} {what}: {stat:?}", t.device_id);
        }
    }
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
