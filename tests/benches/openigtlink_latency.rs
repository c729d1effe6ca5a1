#![allow(clippy::unwrap_used, clippy::expect_used)] // benchmark: a failed setup should fail loudly

//! OpenIGTLink publishing cost: the latency a tracking update gains on its way to a
//! TRANSFORM on the wire, and the server's CPU per message, at N clients × R Hz × 6
//! transforms (default 4 × 60 Hz, the load).
//!
//! The server side is the real shell (`igtl::spawn_publisher` + `igtl::serve`) in its own
//! runtime (threads `igtl-srv`); the clients are plain TCP readers with surgnav-igtl's
//! decoder in another (`igtl-cli`). Latency = the time a client has decoded the
//! `StylusToReference` of update k minus the time update k was handed to the publisher, on
//! one monotonic clock; it includes loopback TCP and the client's decoding, so it bounds
//! what OpenIGTLink adds from above. CPU per message = CPU time of the server threads /
//! TRANSFORM messages written.
//!
//! `cargo bench -p surgnav-tests --bench openigtlink_latency -- [seconds] [clients] [rate_hz]`

use std::sync::Arc;
use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use surgnav_core::update::{BodyUpdate, PoseQuality, ToolUpdate, TrackingState, TrackingUpdate};
use surgnav_igtl::{Content, Decoder};
use surgnav_proto::clock::UnixClock;
use surgnav_server::igtl::{self, PeerContext, TransformTable, spawn_publisher};
use tokio::io::AsyncReadExt;
use tokio::sync::{broadcast, watch};
use tokio_util::sync::CancellationToken;

const SERVER_THREAD: &str = "igtl-srv";

/// utime + stime of this process's threads whose name starts with `prefix`, s.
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

/// Six transforms: the stylus (3), a second pointer (its tip is not in the updates), the
/// image, the headset.
fn application() -> surgnav_config::Application {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/examples/ventricular_catheter.toml"
    );
    let mut app = surgnav_config::load(std::path::Path::new(path)).unwrap();
    app.openigtlink.publish = Some(vec!["pointer_80".into(), "pointer_50".into()]);
    app.openigtlink.body_frames = vec![("pointer_80".into(), "Stylus".into())];
    app.openigtlink.tip_frames = vec![("pointer_80".into(), "StylusTip".into())];
    app
}

fn update(sequence: u64) -> TrackingUpdate {
    let t = sequence as f64 * 0.01;
    let hmd_from_reference = Isometry3::from_parts(
        Translation3::new(100.0, -20.0, 400.0),
        UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3),
    );
    let hmd_from_pointer = hmd_from_reference
        * Isometry3::from_parts(
            Translation3::new(10.0 * t.sin(), 5.0, -30.0),
            UnitQuaternion::from_euler_angles(t, 0.0, 0.5),
        );
    let body = |id: &str, p: Isometry3<f64>| BodyUpdate {
        body_id: id.into(),
        state: TrackingState::Tracked,
        hmd_from_body: Some(p),
        quality: PoseQuality::default(),
    };
    TrackingUpdate {
        frame_sequence: sequence,
        // The sequence, in ms: read back from the header's timestamp by the clients.
        capture_time_ns: sequence as i64 * 1_000_000,
        bodies: vec![
            body("pointer_80", hmd_from_pointer),
            body("pointer_50", hmd_from_pointer),
            body("head_reference", hmd_from_reference),
        ],
        tools: vec![ToolUpdate {
            tool_id: "pointer_80".into(),
            body_id: "pointer_80".into(),
            state: TrackingState::Tracked,
            hmd_from_tip: Some(hmd_from_pointer * Isometry3::translation(0.0, -150.0, -5.0)),
        }],
        hmd_from_image: None,
        timings: Default::default(),
        frames_dropped: 0,
        server_receive_ns: 0,
        server_send_ns: 0,
        camera_world_pose: Default::default(),
    }
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    let seconds: f64 = args.first().and_then(|s| s.parse().ok()).unwrap_or(10.0);
    let clients: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(4);
    let rate_hz: f64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(60.0);
    let server_runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .thread_name(SERVER_THREAD)
        .enable_all()
        .build()
        .unwrap();
    let client_runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .thread_name("igtl-cli")
        .enable_all()
        .build()
        .unwrap();
    let start = Instant::now();
    let now_s = move || start.elapsed().as_secs_f64();
    let names = igtl::application_names(&application()).unwrap();
    let (updates, receiver) = broadcast::channel(64);
    let (_registration, registration_rx) = watch::channel(None);
    let stop = CancellationToken::new();
    let (address, published) = server_runtime.block_on(async {
        let published = spawn_publisher(
            TransformTable::new(names),
            receiver,
            registration_rx,
            UnixClock::new(),
            stop.clone(),
        );
        let context = Arc::new(PeerContext {
            session_id: "default".into(),
            published: published.clone(),
            proposals: None,
            registration_name: "ImageToReference".into(),
            // The rate limit is the update rate here: every update goes out.
            min_interval: Duration::ZERO,
            write_timeout: Duration::from_secs(2),
            max_body_bytes: 1 << 20,
            // Header v2, as Slicer speaks: all six transforms with their TransformStatus (v1
            // leaves out the MISSING ImageToReference of a session without a registration).
            initial_version: 2,
            clock: UnixClock::new(),
            recorder: None,
        });
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let address = listener.local_addr().unwrap();
        tokio::spawn(igtl::serve(listener, context, clients + 1, stop.clone()));
        (address, published)
    });
    // Send time of each update, by sequence (index).
    let total = (seconds * rate_hz).ceil() as usize;
    let sent_at: Arc<Vec<std::sync::atomic::AtomicU64>> = Arc::new(
        (0..=total)
            .map(|_| std::sync::atomic::AtomicU64::new(0))
            .collect(),
    );
    let (latency_tx, latency_rx) = std::sync::mpsc::channel::<f64>();
    let (connected_tx, connected_rx) = std::sync::mpsc::channel::<()>();
    let readers: Vec<_> = (0..clients)
        .map(|_| {
            let sent_at = Arc::clone(&sent_at);
            let latency_tx = latency_tx.clone();
            let connected_tx = connected_tx.clone();
            client_runtime.spawn(async move {
                let mut stream = tokio::net::TcpStream::connect(address).await.unwrap();
                stream.set_nodelay(true).unwrap();
                let _ = connected_tx.send(());
                let mut decoder = Decoder::default();
                let mut buffer = vec![0u8; 64 * 1024];
                let mut messages = 0u64;
                loop {
                    let n = match stream.read(&mut buffer).await {
                        Ok(0) | Err(_) => return messages,
                        Ok(n) => n,
                    };
                    decoder.push(&buffer[..n]);
                    while let Ok(Some(m)) = decoder.next_message() {
                        messages += 1;
                        if m.device_name == "StylusToReference"
                            && matches!(m.content, Content::Transform(_))
                        {
                            let sequence = ((m.timestamp.unix_ns() + 500_000) / 1_000_000) as usize;
                            if let Some(at) = sent_at.get(sequence) {
                                let sent =
                                    f64::from_bits(at.load(std::sync::atomic::Ordering::Acquire));
                                if sent > 0.0 {
                                    let _ = latency_tx.send(now_s() - sent);
                                }
                            }
                        }
                    }
                }
            })
        })
        .collect();
    drop(latency_tx);
    // Every client connected before the first update.
    for _ in 0..clients {
        connected_rx
            .recv_timeout(Duration::from_secs(10))
            .expect("a client did not connect");
    }
    let cpu_before = cpu_seconds(SERVER_THREAD);
    let period = Duration::from_secs_f64(1.0 / rate_hz);
    let mut next = Instant::now();
    for sequence in 1..=total {
        sent_at[sequence].store(now_s().to_bits(), std::sync::atomic::Ordering::Release);
        let _ = updates.send(("hmd-1".into(), update(sequence as u64)));
        next += period;
        if let Some(wait) = next.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
    }
    // The last updates drain (a pacing pause, not synchronisation).
    std::thread::sleep(Duration::from_millis(200));
    let cpu_s = cpu_seconds(SERVER_THREAD) - cpu_before;
    let (publishes, transforms) = {
        let last = published.borrow();
        (last.sequence, last.entries.len())
    };
    stop.cancel();
    let messages: u64 = readers
        .into_iter()
        .map(|r| client_runtime.block_on(r).unwrap())
        .sum();
    let mut latencies: Vec<f64> = latency_rx.try_iter().map(|s| s * 1e3).collect();
    latencies.sort_by(f64::total_cmp);
    println!(
        "| clients | rate Hz | transforms | s | updates | publishes | TRANSFORMs received | latency p50 ms | p99 ms | max ms | server CPU µs per message | server CPU % of one core |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    println!(
        "| {clients} | {rate_hz} | {transforms} | {seconds} | {total} | {publishes} | {messages} | {:.3} | {:.3} | {:.3} | {:.2} | {:.2} |",
        percentile(&latencies, 0.5),
        percentile(&latencies, 0.99),
        latencies.last().copied().unwrap_or(f64::NAN),
        cpu_s * 1e6 / messages.max(1) as f64,
        cpu_s / seconds * 100.0,
    );
}
