#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

//! A minute of the real pipeline under load, as an operating room runs it: four headsets
//! stream rendered marker frames at 30 fps over QUIC into the session hub's real tracker; the
//! operator reads and saves the session every second; one headset leaves and comes back every
//! 10 s; the server restarts half-way from its state directory. The process's resident memory
//! and open file descriptors are sampled every 5 s: after the warm-up they stay flat, every
//! headset is served before and after the restart, and the case accepted before the restart
//! is there after it. The latencies are printed, not asserted (they measure the machine).
//! `SURGNAV_SOAK_S` sets another length (the 30-minute run of BENCHMARKS.md).

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use surgnav_hmd::encode::Encoding;
use surgnav_hmd::runner::{StreamOptions, StreamReport, stream};
use surgnav_hmd::source::{
    CameraSource, ReplayFrame, ReplayPixels, ReplaySource, SimSource, surgnav_sim,
};
use surgnav_server::devices::DeviceRegistry;
use surgnav_server::session::{SessionConfig, SessionHub};
use surgnav_server::stream::StreamConfig;
use surgnav_tests::operator::try_start_with_sessions_in;
use surgnav_tests::{TestServer, WAIT, config, endpoint};

const HEADSETS: [&str; 4] = ["soak-a", "soak-b", "soak-c", "soak-d"];
const FPS: f64 = 30.0;
/// Distinct frames rendered once and played in a loop by every headset.
const FRAMES: usize = 30;
const SAMPLE_EVERY: Duration = Duration::from_secs(5);
const RECONNECT_EVERY: Duration = Duration::from_secs(10);
/// Growth of the resident memory allowed from the first sample after the warm-up to the
/// last: a leak of one frame per frame processed (4 × 30 × 300 kB a second) passes it in
/// under a second; a pipeline's working set reused frame after frame never comes near it.
const RSS_GROWTH_LIMIT_KIB: u64 = 96 * 1024;
/// Open descriptors allowed beyond the warm-up's: a socket or file per reconnect or save
/// left open would pass it within a few cycles.
const FD_GROWTH_LIMIT: usize = 24;

fn application_path() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/examples/minimal.toml")
}

/// The minimal application's head-motion scene at 760x428, rendered once.
fn frames() -> (surgnav_hmd::source::CameraSpec, Vec<ReplayFrame>) {
    let mut args =
        surgnav_sim::cli::SimArgs::new(surgnav_sim::ScenarioKind::HeadMotion, application_path())
            .unwrap();
    args.frames = FRAMES;
    args.camera = surgnav_sim::camera::CameraPreset::Hl2Pv760x428;
    let mut sim = SimSource::new(args.simulator().unwrap(), "soak".into(), false).unwrap();
    let camera = sim.camera().clone();
    let mut frames = Vec::new();
    while let Some(frame) = sim.next_frame(0).unwrap() {
        frames.push(ReplayFrame {
            hmd_from_camera: frame.hmd_from_camera,
            pixels: ReplayPixels::InMemory(frame.gray),
        });
    }
    (camera, frames)
}

fn hub(state: &Path) -> SessionHub {
    SessionHub::new(
        Arc::new(surgnav_config::load(&application_path()).unwrap()),
        SessionConfig::default(),
        surgnav_vision::TrackerOptions::default(),
        false,
        Some(state),
        "default",
    )
}

fn config_in(state: &Path) -> StreamConfig {
    let mut config = config();
    config.devices = Some(DeviceRegistry::open(state));
    config
}

async fn start(state: &Path, hub: &SessionHub, address: std::net::SocketAddr) -> TestServer {
    tokio::time::timeout(WAIT, async {
        loop {
            match try_start_with_sessions_in(config_in(state), hub.clone(), state, address).await {
                Some(server) => return server,
                // The port may take a moment to come free (a polling interval).
                None => tokio::time::sleep(Duration::from_millis(5)).await,
            }
        }
    })
    .await
    .expect("the port did not come free")
}

/// Resident memory (KiB) and open descriptors of this process.
fn sample() -> (u64, usize) {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let rss_kib = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap();
    let fds = std::fs::read_dir("/proc/self/fd").unwrap().count();
    (rss_kib, fds)
}

/// One headset streaming until `stop` fires.
fn spawn_headset(
    server: &TestServer,
    device: &str,
    camera: &surgnav_hmd::source::CameraSpec,
    frames: &[ReplayFrame],
    stop: tokio::sync::oneshot::Receiver<()>,
) -> tokio::task::JoinHandle<StreamReport> {
    let mut config = server.headset(device);
    config.cameras.clear();
    let source = ReplaySource::from_frames(camera.clone(), frames.to_vec(), true).unwrap();
    tokio::spawn(async move {
        stream(
            &endpoint(),
            config,
            Box::new(source),
            StreamOptions {
                fps: FPS,
                encoding: Encoding::jpeg(90),
                max_frames: None,
                linger: Duration::from_millis(200),
            },
            async {
                let _ = stop.await;
            },
        )
        .await
        .unwrap()
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_minute_of_four_headsets_through_the_real_pipeline_stays_flat_across_a_restart() {
    let duration = Duration::from_secs_f64(
        std::env::var("SURGNAV_SOAK_S")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(60.0),
    );
    let warm_up = duration / 4;
    let state = tempfile::tempdir().unwrap();
    let (camera, frames) = frames();

    let mut hub = hub(state.path());
    hub.start_case("", "soak-case").unwrap();
    let mut server = start(state.path(), &hub, "127.0.0.1:0".parse().unwrap()).await;
    let address = server.address;
    let mut stops = Vec::new();
    let mut headsets = Vec::new();
    for device in HEADSETS {
        let (stop, stopped) = tokio::sync::oneshot::channel();
        stops.push(stop);
        headsets.push(spawn_headset(&server, device, &camera, &frames, stopped));
    }
    let started = Instant::now();
    let mut next_sample = started;
    let mut next_reconnect = started + RECONNECT_EVERY;
    let mut restarted = false;
    let mut samples: Vec<(Duration, u64, usize)> = Vec::new();
    let mut reports: Vec<StreamReport> = Vec::new();
    let mut frames_before_restart = 0;
    while started.elapsed() < duration {
        // The operator's periodic calls.
        let snapshot = hub.snapshot("").unwrap();
        assert_eq!(
            snapshot.record.case.as_ref().map(|c| c.case_id.as_str()),
            Some("soak-case")
        );
        hub.save("").unwrap();
        let now = Instant::now();
        if now >= next_sample {
            let (rss, fds) = sample();
            samples.push((started.elapsed(), rss, fds));
            next_sample += SAMPLE_EVERY;
        }
        if now >= next_reconnect {
            // The first headset leaves and comes back.
            let (stop, stopped) = tokio::sync::oneshot::channel();
            let _ = std::mem::replace(&mut stops[0], stop).send(());
            let previous = std::mem::replace(
                &mut headsets[0],
                spawn_headset(&server, HEADSETS[0], &camera, &frames, stopped),
            );
            reports.push(tokio::time::timeout(WAIT, previous).await.unwrap().unwrap());
            next_reconnect += RECONNECT_EVERY;
        }
        if !restarted && started.elapsed() >= duration / 2 {
            frames_before_restart = server
                .handle
                .headsets()
                .iter()
                .map(|h| h.stats.frames_processed)
                .sum::<u64>();
            server.stop().await;
            drop(hub);
            hub = self::hub(state.path());
            // Restored from its file, not in force until resumed: the operator resumes it.
            hub.resume("", "soak-case").unwrap();
            server = start(state.path(), &hub, address).await;
            restarted = true;
        }
        tokio::time::sleep(Duration::from_secs(1)).await;
    }
    let served_after_restart: Vec<(String, u64)> = server
        .handle
        .headsets()
        .iter()
        .map(|h| (h.device_id.clone(), h.stats.frames_processed))
        .collect();
    for stop in stops {
        let _ = stop.send(());
    }
    for headset in headsets {
        reports.push(tokio::time::timeout(WAIT, headset).await.unwrap().unwrap());
    }
    server.stop().await;

    for (at, rss, fds) in &samples {
        println!("{:>6.1} s  rss {:>7} KiB  fds {fds}", at.as_secs_f64(), rss);
    }
    for report in &reports {
        println!("{report:?}");
    }
    assert!(
        restarted && frames_before_restart > 0,
        "nothing processed before the restart"
    );
    assert_eq!(
        served_after_restart.len(),
        HEADSETS.len(),
        "{served_after_restart:?}"
    );
    assert!(
        served_after_restart.iter().all(|(_, frames)| *frames > 0),
        "a headset was not served after the restart: {served_after_restart:?}"
    );
    assert!(reports.iter().all(|r| r.updates > 0), "{reports:?}");
    let after_warm_up: Vec<_> = samples.iter().filter(|(at, ..)| *at >= warm_up).collect();
    let (Some(first), Some(last)) = (after_warm_up.first(), after_warm_up.last()) else {
        panic!("too few samples: {samples:?}");
    };
    let peak_rss = after_warm_up.iter().map(|(_, rss, _)| *rss).max().unwrap();
    assert!(
        peak_rss.saturating_sub(first.1) < RSS_GROWTH_LIMIT_KIB,
        "resident memory grew from {} to {peak_rss} KiB: {samples:?}",
        first.1
    );
    assert!(
        last.2 <= first.2 + FD_GROWTH_LIMIT,
        "open descriptors grew from {} to {}: {samples:?}",
        first.2,
        last.2
    );
    // What was accepted before the restart is in force after it.
    let snapshot = hub.snapshot("").unwrap();
    assert!(!snapshot.held);
    assert_eq!(snapshot.record.case.unwrap().case_id, "soak-case");
}
