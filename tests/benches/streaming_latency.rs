//! Loopback streaming latency, transport only and with the real tracking
//! pipeline, in the same run: an in-process server and N simulated
//! headsets (`surgnav_hmd::runner::stream`, what `surgnav-hmd` runs), each
//! replaying the same synthetic frames (the simulator's head-motion
//! scenario of `config/examples/ventricular_catheter.toml`, rendered once
//! into memory, with their reported poses) at 30 fps over QUIC/TLS 1.3 on
//! 127.0.0.1.
//!
//! - `transport`: the server binary's `NoPipeline` (detects nothing): the
//!   protocol alone, the baseline.
//! - `pipeline`: `surgnav_server::pipeline::processor_for` with that
//!   application (decode, detect, pose, track), one per headset, as
//!   `surgnav-server serve` runs it.
//! - `pipeline, every detector on every search` (`session3pipeline` in
//!   FILTER): the same with per-family searches off (every detector on every
//!   search, a full search every 30 frames), the baseline of the per-family
//!   searches (`TrackerOptions::search_per_family`).
//!
//! The server runs on a tokio runtime of its own (threads named `srv`,
//! pipeline on its blocking pool), so its CPU time is read apart from the
//! headsets' (`/proc/self/task/*/stat`). RSS is sampled every second.
//!
//! `cargo bench -p surgnav-tests --bench streaming_latency -- [SECONDS] [FILTER]`
//! (FILTER matches `pipeline-4x1280x720-Jpeg…`);
//! `… -- accuracy [FRAMES]`: JPEG's accuracy cost (see `jpeg_accuracy`).
//! Prints Markdown tables.

#![allow(clippy::unwrap_used, clippy::expect_used)] // benchmark harness

#[path = "streaming_latency/jpeg_accuracy.rs"]
mod jpeg_accuracy;
#[path = "streaming_latency/sim_frames.rs"]
mod sim_frames;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use surgnav_core::stream::stats::Stage;
use surgnav_hmd::encode::Encoding;
use surgnav_hmd::runner::{StreamOptions, StreamReport, stream};
use surgnav_server::stream::{FrameProcessor, NoPipeline, StreamServer};
use surgnav_tests::{TOKEN, config};
use surgnav_vision::TrackerOptions;

/// Frames rendered per size; replayed in a loop.
const SIM_FRAMES: usize = 30;
const SERVER_THREAD: &str = "srv";

fn application_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/examples/ventricular_catheter.toml")
}

/// utime + stime in seconds of this process's threads whose name starts
/// with `prefix` (all threads for ""). Linux clock ticks: 100 Hz.
fn cpu_seconds(prefix: &str) -> f64 {
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
        return f64::NAN;
    };
    tasks
        .filter_map(|task| {
            let stat = std::fs::read_to_string(task.ok()?.path().join("stat")).ok()?;
            let (head, rest) = stat.rsplit_once(')')?;
            let name = head.split_once('(')?.1;
            if !name.starts_with(prefix) {
                return None;
            }
            let fields: Vec<&str> = rest.split_whitespace().collect();
            let utime: f64 = fields.get(11)?.parse().ok()?;
            let stime: f64 = fields.get(12)?.parse().ok()?;
            Some((utime + stime) / 100.0)
        })
        .sum()
}

fn rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/statm")
        .ok()
        .and_then(|s| s.split_whitespace().nth(1)?.parse::<f64>().ok())
        .map_or(f64::NAN, |pages| pages * 4096.0 / (1024.0 * 1024.0))
}

/// Samples RSS every second until dropped.
struct RssSampler {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<Vec<f64>>>,
}

impl RssSampler {
    fn start() -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let thread = std::thread::spawn({
            let stop = Arc::clone(&stop);
            move || {
                let mut samples = vec![rss_mib()];
                let start = Instant::now();
                let mut next = 1u64;
                while !stop.load(Ordering::Relaxed) {
                    // Sampling period, not synchronisation.
                    std::thread::sleep(Duration::from_millis(50));
                    if start.elapsed() >= Duration::from_secs(next) {
                        samples.push(rss_mib());
                        next += 1;
                    }
                }
                samples.push(rss_mib());
                samples
            }
        });
        Self {
            stop,
            thread: Some(thread),
        }
    }

    fn finish(mut self) -> Vec<f64> {
        self.stop.store(true, Ordering::Relaxed);
        self.thread.take().unwrap().join().unwrap()
    }
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Processing {
    Transport,
    Pipeline,
    /// The pipeline with per-family searches off (every detector on every search, a full
    /// search every 30 frames): the baseline of the per-family searches, same run.
    Session3Pipeline,
}

/// The tracker with per-family searches off: every detector on every search, a full search
/// every 30 frames.
fn session_3_tracker() -> TrackerOptions {
    TrackerOptions {
        search_per_family: false,
        full_search_interval_frames: 30,
        ..TrackerOptions::default()
    }
}

struct Row {
    name: String,
    rss: Vec<f64>,
}

#[allow(clippy::too_many_arguments)] // a benchmark scenario's knobs
fn scenario(
    server_runtime: &tokio::runtime::Runtime,
    headset_runtime: &tokio::runtime::Runtime,
    application: &surgnav_config::Application,
    sequence: &sim_frames::Sequence,
    processing: Processing,
    headsets: usize,
    encoding: Encoding,
    seconds: f64,
) -> Row {
    let identity = surgnav_server::stream::ServerIdentity::generate().unwrap();
    let stream_config = config();
    let endpoint = {
        // The endpoint's driver runs on the server's runtime.
        let _entered = server_runtime.enter();
        surgnav_server::stream::server_endpoint(
            "127.0.0.1:0".parse().unwrap(),
            &identity,
            &stream_config.limits,
        )
        .unwrap()
    };
    let address = endpoint.local_addr().unwrap();
    let server = match processing {
        Processing::Transport => StreamServer::new(stream_config, |_: &str| {
            Box::new(NoPipeline) as Box<dyn FrameProcessor>
        }),
        Processing::Pipeline | Processing::Session3Pipeline => {
            let application = application.clone();
            let options = match processing {
                Processing::Session3Pipeline => session_3_tracker(),
                _ => TrackerOptions::default(),
            };
            StreamServer::new(stream_config, move |_: &str| {
                surgnav_server::pipeline::processor_for(&application, &options, false)
            })
        }
    };
    let handle = server.handle();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server_task = server_runtime.spawn(server.run(endpoint, async {
        let _ = stopped.await;
    }));
    let (width, height) = (
        sequence.intrinsics.width_px(),
        sequence.intrinsics.height_px(),
    );
    let frames = (seconds * 30.0) as u64;
    let rss = RssSampler::start();
    let server_cpu_before = cpu_seconds(SERVER_THREAD);
    let cpu_before = cpu_seconds("");
    let started = Instant::now();
    let tasks: Vec<_> = (0..headsets)
        .map(|i| {
            let source = sequence.replay();
            let config = surgnav_hmd::HeadsetConfig::new(
                address,
                surgnav_hmd::Fingerprint(identity.fingerprint().0),
                TOKEN,
                format!("bench-{i}"),
            );

            headset_runtime.spawn(async move {
                let endpoint =
                    surgnav_hmd::client_endpoint("127.0.0.1:0".parse().unwrap()).unwrap();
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
            })
        })
        .collect();
    let reports: Vec<StreamReport> = headset_runtime.block_on(async {
        let mut reports = Vec::new();
        for task in tasks {
            reports.push(task.await.unwrap());
        }
        reports
    });
    let wall_s = started.elapsed().as_secs_f64();
    let server_cpu = cpu_seconds(SERVER_THREAD) - server_cpu_before;
    let cpu = cpu_seconds("") - cpu_before;
    let statuses = handle.headsets();
    let _ = stop.send(());
    server_runtime.block_on(server_task).unwrap();
    let rss = rss.finish();
    // Every headset's percentiles pooled by taking the worst headset.
    let worst = |f: &dyn Fn(&StreamReport) -> Option<u64>| {
        reports.iter().filter_map(f).max().unwrap_or(0) as f64 / 1e3
    };
    let p50 = worst(&|r| r.end_to_end.map(|p| p.p50_us));
    let p99 = worst(&|r| r.end_to_end.map(|p| p.p99_us));
    let overhead_p50 = worst(&|r| r.overhead.map(|p| p.p50_us));
    let overhead_p99 = worst(&|r| r.overhead.map(|p| p.p99_us));
    let network_p50 = worst(&|r| r.network.map(|p| p.p50_us));
    let send_p50 = worst(&|r| r.capture_to_send.map(|p| p.p50_us));
    let server_worst = |stage: Stage, f: fn(&surgnav_core::stream::stats::Percentiles) -> u64| {
        statuses
            .iter()
            .filter_map(|h| h.stats.percentiles(stage).map(|p| f(&p)))
            .max()
            .unwrap_or(0) as f64
            / 1e3
    };
    let pipeline_p50 = server_worst(Stage::Pipeline, |p| p.p50_us);
    let pipeline_p99 = server_worst(Stage::Pipeline, |p| p.p99_us);
    let queue_p50 = statuses
        .iter()
        .filter_map(|h| h.stats.percentiles(Stage::Queue).map(|p| p.p50_us))
        .max()
        .unwrap_or(0) as f64
        / 1e3;
    let sent: u64 = reports.iter().map(|r| r.frames_sent).sum();
    let updates: u64 = reports.iter().map(|r| r.updates).sum();
    let dropped_here: u64 = reports.iter().map(|r| r.frames_dropped).sum();
    let dropped_server: u64 = statuses.iter().map(|h| h.stats.frames_dropped).sum();
    let processed: u64 = statuses.iter().map(|h| h.stats.frames_processed).sum();
    let mbit = reports
        .iter()
        .map(|r| r.bytes_sent as f64 * 8.0 / r.duration.as_secs_f64() / 1e6)
        .sum::<f64>()
        / headsets as f64;
    let encoding_name = match encoding {
        Encoding::RawGray => "raw".to_owned(),
        Encoding::Jpeg { quality, strips: 1 } => format!("JPEG q{quality}, 1 strip"),
        Encoding::Jpeg { quality, strips } => format!("JPEG q{quality}, {strips} strips"),
    };
    let processing_name = match processing {
        Processing::Transport => "transport",
        Processing::Pipeline => "pipeline",
        Processing::Session3Pipeline => "pipeline, every detector on every search",
    };
    let first = rss.first().copied().unwrap_or(f64::NAN);
    let last = rss.last().copied().unwrap_or(f64::NAN);
    let peak = rss.iter().copied().fold(f64::NAN, f64::max);
    let line = format!(
        "| {processing_name} | {headsets} | {width}x{height} | {encoding_name} | {seconds:.0} | {sent} | {updates} | {p50:.2} | {p99:.2} | {pipeline_p50:.2} / {pipeline_p99:.2} | {queue_p50:.2} | {overhead_p50:.2} / {overhead_p99:.2} | {send_p50:.2} | {network_p50:.2} | {dropped_here} / {dropped_server} | {mbit:.1} | {:.2} | {:.2} | {:.0}% | {first:.0} / {peak:.0} / {last:.0} |",
        server_cpu * 1e3 / processed.max(1) as f64,
        cpu * 1e3 / updates.max(1) as f64,
        server_cpu / wall_s * 100.0,
    );
    println!("{line}");
    Row {
        name: format!("{processing_name}-{headsets}x{width}x{height}-{encoding:?}"),
        rss,
    }
}

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    if args.first().map(String::as_str) == Some("accuracy") {
        let frames = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(60);
        jpeg_accuracy::run(&application_path(), frames, &[(1280, 720), (1920, 1080)]);
        return;
    }
    let seconds: f64 = args.first().and_then(|s| s.parse().ok()).unwrap_or(10.0);
    let filter = args.get(1).cloned().unwrap_or_default();
    let server_runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name(SERVER_THREAD)
        // Blocking-pool threads (the pipeline) live through the run, so
        // their CPU time is still there to read at the end.
        .thread_keep_alive(Duration::from_secs(3600))
        .enable_all()
        .build()
        .unwrap();
    let headset_runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("hmd")
        .enable_all()
        .build()
        .unwrap();
    let application = surgnav_config::load(&application_path()).unwrap();
    println!(
        "| processing | headsets | size | encoding | s | frames sent | updates | e2e p50 ms | e2e p99 ms | pipeline p50 / p99 ms | queue p50 ms | overhead p50 / p99 ms | capture→send p50 ms | network p50 ms | dropped headset / server | Mbit/s per headset | server CPU ms per frame | process CPU ms per update | server CPU % of one core | RSS MiB start / peak / end |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    let mut rows = Vec::new();
    // JPEG in one strip (one scan on the capturing thread): the baseline of the strips.
    let encodings = [
        Encoding::RawGray,
        Encoding::Jpeg {
            quality: 90,
            strips: 1,
        },
        Encoding::jpeg(90),
    ];
    for (width, height) in [(1280, 720), (1920, 1080)] {
        let wanted = |processing: Processing, headsets: usize, encoding: Encoding| {
            format!("{processing:?}-{headsets}x{width}x{height}-{encoding:?}")
                .to_lowercase()
                .contains(&filter.to_lowercase())
        };
        let any = [1usize, 4].iter().any(|&h| {
            [
                Processing::Transport,
                Processing::Session3Pipeline,
                Processing::Pipeline,
            ]
            .iter()
            .any(|&p| encodings.iter().any(|&e| wanted(p, h, e)))
        });
        if !any {
            continue;
        }
        let sequence = sim_frames::render(
            &application_path(),
            sim_frames::preset(width, height),
            SIM_FRAMES,
        );
        for headsets in [1usize, 4] {
            for encoding in encodings {
                for processing in [
                    Processing::Transport,
                    Processing::Session3Pipeline,
                    Processing::Pipeline,
                ] {
                    if wanted(processing, headsets, encoding) {
                        rows.push(scenario(
                            &server_runtime,
                            &headset_runtime,
                            &application,
                            &sequence,
                            processing,
                            headsets,
                            encoding,
                            seconds,
                        ));
                    }
                }
            }
        }
    }
    if seconds >= 30.0 {
        println!("\nRSS MiB, sampled every 5 s:\n");
        for row in &rows {
            let series: Vec<String> = row
                .rss
                .iter()
                .step_by(5)
                .map(|r| format!("{r:.0}"))
                .collect();
            println!("- {}: {}", row.name, series.join(" "));
        }
    }
}
