//! Loopback streaming latency: an in-process server (transport only: the
//! server binary's `NoPipeline`, which detects nothing, so this measures the
//! protocol, not detection) and N simulated headsets replaying a synthetic
//! grey image at a fixed rate.
//!
//! `cargo bench -p surgnav-tests --bench streaming_latency -- [SECONDS] [FILTER]`
//! Prints one Markdown table row per scenario.

#![allow(clippy::unwrap_used, clippy::expect_used)] // benchmark harness

use std::time::Duration;

use bytes::Bytes;
use nalgebra::Isometry3;
use surgnav_core::camera::Intrinsics;
use surgnav_hmd::encode::Encoding;
use surgnav_hmd::runner::{StreamOptions, StreamReport, stream};
use surgnav_hmd::source::{CameraSpec, ReplayFrame, ReplayPixels, ReplaySource};
use surgnav_server::stream::{FrameProcessor, NoPipeline, StreamServer};
use surgnav_tests::{TOKEN, config};

/// A grey test card: gradient, dark squares (marker-like edges) and mild
/// deterministic noise, so JPEG sizes resemble a real scene more than a
/// flat or pure-noise image would.
fn test_card(width: u32, height: u32) -> Bytes {
    let mut state = 0x2545_f491_u32;
    let mut pixels = Vec::with_capacity((width * height) as usize);
    for y in 0..height {
        for x in 0..width {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            let gradient = (x * 160 / width + y * 60 / height) as i32 + 40;
            let square = (x / 40 + y / 40) % 7 == 0;
            let value = if square { 20 } else { gradient } + (state % 9) as i32 - 4;
            pixels.push(value.clamp(0, 255) as u8);
        }
    }
    Bytes::from(pixels)
}

fn cpu_seconds() -> f64 {
    // utime + stime of the whole process, in clock ticks (100 Hz on Linux).
    std::fs::read_to_string("/proc/self/stat")
        .ok()
        .and_then(|s| {
            let after = s.rsplit_once(')')?.1.split_whitespace().collect::<Vec<_>>();
            let utime: f64 = after.get(11)?.parse().ok()?;
            let stime: f64 = after.get(12)?.parse().ok()?;
            Some((utime + stime) / 100.0)
        })
        .unwrap_or(f64::NAN)
}

fn rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/statm")
        .ok()
        .and_then(|s| s.split_whitespace().nth(1)?.parse::<f64>().ok())
        .map_or(f64::NAN, |pages| pages * 4096.0 / (1024.0 * 1024.0))
}

async fn scenario(headsets: usize, width: u32, height: u32, encoding: Encoding, seconds: f64) {
    let identity = surgnav_server::stream::ServerIdentity::generate().unwrap();
    let stream_config = config();
    let endpoint = surgnav_server::stream::server_endpoint(
        "127.0.0.1:0".parse().unwrap(),
        &identity,
        &stream_config.limits,
    )
    .unwrap();
    let address = endpoint.local_addr().unwrap();
    let server = StreamServer::new(stream_config, |_: &str| {
        Box::new(NoPipeline) as Box<dyn FrameProcessor>
    });
    let handle = server.handle();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server_task = tokio::spawn(server.run(endpoint, async {
        let _ = stopped.await;
    }));
    let card = test_card(width, height);
    let intrinsics = Intrinsics::from_horizontal_fov(width, height, 64.7).unwrap();
    let frames = (seconds * 30.0) as u64;
    let rss_before = rss_mib();
    let cpu_before = cpu_seconds();
    let mut tasks = Vec::new();
    for i in 0..headsets {
        let source = ReplaySource::from_frames(
            CameraSpec {
                camera_id: 0,
                name: "test card".to_owned(),
                intrinsics,
            },
            vec![ReplayFrame {
                hmd_from_camera: Isometry3::identity(),
                pixels: ReplayPixels::InMemory(card.clone()),
            }],
            true,
        )
        .unwrap();
        let config = surgnav_hmd::HeadsetConfig::new(
            address,
            surgnav_hmd::Fingerprint(identity.fingerprint().0),
            TOKEN,
            format!("bench-{i}"),
        );
        tasks.push(tokio::spawn(async move {
            let endpoint = surgnav_hmd::client_endpoint("127.0.0.1:0".parse().unwrap()).unwrap();
            stream(
                &endpoint,
                config,
                Box::new(source),
                StreamOptions {
                    fps: 30.0,
                    encoding,
                    max_frames: Some(frames),
                    linger: Duration::from_millis(300),
                },
                std::future::pending::<()>(),
            )
            .await
            .unwrap()
        }));
    }
    let mut reports: Vec<StreamReport> = Vec::new();
    for task in tasks {
        reports.push(task.await.unwrap());
    }
    let cpu = cpu_seconds() - cpu_before;
    let rss_after = rss_mib();
    let _ = stop.send(());
    server_task.await.unwrap();
    // Pool every headset's percentiles by taking the worst headset.
    let worst = |f: fn(&StreamReport) -> Option<u64>| {
        reports.iter().filter_map(f).max().unwrap_or(0) as f64 / 1e3
    };
    let p50 = worst(|r| r.end_to_end.map(|p| p.p50_us));
    let p99 = worst(|r| r.end_to_end.map(|p| p.p99_us));
    let server_p50 = worst(|r| r.server.map(|p| p.p50_us));
    let overhead_p50 = worst(|r| r.overhead.map(|p| p.p50_us));
    let network_p50 = worst(|r| r.network.map(|p| p.p50_us));
    let send_p50 = worst(|r| r.capture_to_send.map(|p| p.p50_us));
    let sent: u64 = reports.iter().map(|r| r.frames_sent).sum();
    let updates: u64 = reports.iter().map(|r| r.updates).sum();
    let dropped_here: u64 = reports.iter().map(|r| r.frames_dropped).sum();
    let dropped_server: u64 = handle
        .headsets()
        .iter()
        .map(|h| h.stats.frames_dropped)
        .sum();
    let mbit = reports
        .iter()
        .map(|r| r.bytes_sent as f64 * 8.0 / r.duration.as_secs_f64() / 1e6)
        .sum::<f64>()
        / headsets as f64;
    let encoding = match encoding {
        Encoding::RawGray => "raw".to_owned(),
        Encoding::Jpeg { quality } => format!("JPEG q{quality}"),
    };
    println!(
        "| {headsets} | {width}x{height} | {encoding} | {seconds:.0} | {sent} | {updates} | {p50:.2} | {p99:.2} | {overhead_p50:.2} | {send_p50:.2} | {network_p50:.2} | {server_p50:.2} | {dropped_here} / {dropped_server} | {mbit:.1} | {:.1} | {rss_before:.0} → {rss_after:.0} |",
        cpu * 1e3 / updates.max(1) as f64
    );
}

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    let seconds: f64 = args.first().and_then(|s| s.parse().ok()).unwrap_or(10.0);
    let filter = args.get(1).cloned().unwrap_or_default();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    println!(
        "| headsets | size | encoding | s | frames sent | updates | e2e p50 ms | e2e p99 ms | overhead p50 ms | capture→send p50 ms | network p50 ms | server p50 ms | dropped headset / server | Mbit/s per headset | process CPU ms per frame | RSS MiB |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    for headsets in [1usize, 4] {
        for (width, height) in [(1280, 720), (1920, 1080)] {
            for encoding in [Encoding::RawGray, Encoding::Jpeg { quality: 90 }] {
                let name = format!("{headsets}x{width}x{height}-{encoding:?}");
                if !name.contains(&filter) {
                    continue;
                }
                runtime.block_on(scenario(headsets, width, height, encoding, seconds));
            }
        }
    }
}
