#![allow(clippy::unwrap_used, clippy::expect_used)] // benchmark: a failed setup should fail loudly

//! The operator's console, measured in Debian's headless Chromium against a server with two
//! simulated headsets (`surgnav_tests::console::ConsoleRig`):
//! - how long a state change takes to show on the page: a case started through the gRPC
//!   service (wall clock when the call is made) until the page's DOM shows its id (wall clock
//!   in the page, a MutationObserver), over N changes;
//! - the pipeline's per-frame time (`TrackingUpdate::timings.total_us`: decode, detect, pose,
//!   track) of both headsets, with no console page open (baseline) and, in the same run, with
//!   one page open receiving the pushes.
//!
//! - and, in the same run, with the live camera view closed and then open on hl2-a (a frame
//!   fetched, drawn and overlaid at 4 Hz), `camera_seconds` each;
//! - and then with the live 3D view closed and open (a registration adopted and accepted first,
//!   so that the models are drawn; the scene pushed and redrawn), `view3d_seconds` each.
//!
//! `cargo bench -p surgnav-tests --bench console_latency -- [changes] [baseline_seconds]
//! [camera_seconds] [view3d_seconds]`

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use surgnav_tests::console::ConsoleRig;

fn percentile(sorted: &[u64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((p * sorted.len() as f64) as usize).min(sorted.len() - 1)] as f64 / 1e3
}

fn summary(what: &str, mut samples: Vec<u64>) {
    samples.sort_unstable();
    println!(
        "{what}: frames {} p50_ms {:.2} p99_ms {:.2}",
        samples.len(),
        percentile(&samples, 0.5),
        percentile(&samples, 0.99)
    );
}

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    let changes: usize = args.first().and_then(|a| a.parse().ok()).unwrap_or(100);
    let baseline_s: u64 = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(20);
    // Seconds with the page open and the camera view closed, then as long with it open.
    let camera_s: u64 = args.get(2).and_then(|a| a.parse().ok()).unwrap_or(20);
    // And as long each with the 3D view closed, then open.
    let view3d_s: u64 = args.get(3).and_then(|a| a.parse().ok()).unwrap_or(20);
    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        let mut rig = ConsoleRig::start().await;
        let frame_times: Arc<Mutex<Vec<(Instant, u64)>>> = Arc::default();
        let mut updates = rig.hub.watch_tracking("").unwrap();
        let kept = frame_times.clone();
        let collector = tokio::spawn(async move {
            while let Ok((_, update)) = updates.recv().await {
                kept.lock()
                    .unwrap()
                    .push((Instant::now(), update.timings.total_us));
            }
        });
        // Warm up (the trackers' first frames search the whole image), then the baseline.
        tokio::time::sleep(Duration::from_secs(5)).await;
        let baseline_from = Instant::now();
        tokio::time::sleep(Duration::from_secs(baseline_s)).await;
        let open_from = Instant::now();
        let artefacts = std::env::temp_dir().join("surgnav-console-bench");
        let output = rig
            .drive_browser(
                "bench",
                &artefacts,
                &[
                    ("LATENCY_SAMPLES", changes.to_string()),
                    ("CAMERA_S", camera_s.to_string()),
                    ("VIEW3D_S", view3d_s.to_string()),
                ],
            )
            .await
            .unwrap_or_else(|e| panic!("the browser run failed: {e}"));
        let open_until = Instant::now();
        let mark = |name: &str| {
            rig.marks
                .iter()
                .find(|(n, _)| n == name)
                .map(|(_, t)| *t)
                .unwrap_or_else(|| panic!("the browser script never marked {name}"))
        };
        let (view_closed, view_open, view_done) =
            (mark("view-closed"), mark("view-open"), mark("view-done"));
        let (view3d_closed, view3d_open, view3d_done) = (
            mark("view3d-closed"),
            mark("view3d-open"),
            mark("view3d-done"),
        );
        collector.abort();
        rig.stop().await;
        let times = frame_times.lock().unwrap().clone();
        let during = |from: Instant, until: Instant| {
            times
                .iter()
                .filter(|(t, _)| *t >= from && *t < until)
                .map(|(_, us)| *us)
                .collect::<Vec<_>>()
        };
        println!(
            "machine: {} cores",
            std::thread::available_parallelism().map_or(0, |n| n.get())
        );
        for line in output.lines().filter(|l| {
            ["console-latency", "camera-view", "view3d"]
                .iter()
                .any(|p| l.starts_with(p))
        }) {
            println!("{line}");
        }
        summary(
            "pipeline, no console page open",
            during(baseline_from, open_from),
        );
        summary(
            "pipeline, console page open (pushes and latency probes)",
            during(open_from, view_closed),
        );
        summary(
            "pipeline, console page open, camera view closed",
            during(view_closed, view_open),
        );
        summary(
            "pipeline, console page open, camera view open (4 Hz)",
            during(view_open, view_done),
        );
        summary(
            "pipeline, console page open, registered, 3D view closed",
            during(view3d_closed, view3d_open),
        );
        summary(
            "pipeline, console page open, registered, 3D view open",
            during(view3d_open, view3d_done),
        );
        summary(
            "pipeline, console page open, whole run",
            during(open_from, open_until),
        );
    });
}
