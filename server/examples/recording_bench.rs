//! What recording costs at 4 headsets × 30 fps of 1280x720 JPEG (BENCHMARKS.md):
//!
//! 1. the recorder alone, fed at the full 120 frames/s (each frame's update beside it, the
//!    pipeline replaced by one that detects nothing): the writer thread's CPU time per frame
//!    and the file's size per minute;
//! 2. the pipeline (decode, detection, pose, tracking) per frame in each headset's thread,
//!    without recording and then with it, in the same run: what the recorder adds to a frame.
//!
//! Frames are simulated markers (config/examples/minimal.toml) rendered once and encoded as
//! grey JPEG, quality 90, as a headset sends them: 6 renders, each in 8 variants with its own
//! ±2 grey levels of noise, so that no two frames in a chunk are the same bytes (zstd would
//! otherwise find the repeats and the file size would mean nothing); each headset starts at
//! its own place in that pool. Each headset thread paces itself at 30 fps;
//! a pipeline slower than that processes fewer frames (the live server drops the others:
//! latest wins), and the rate reached is printed. The pipeline runs in alternating phases,
//! not recording and recording, three of each, so that both see the same machine load. CPU
//! times are the kernel's (Linux `/proc/self/task/<tid>/stat`, 10 ms ticks).
//!
//! `cargo run --release -p surgnav-server --example recording_bench [SECONDS_PER_PHASE]`
#![allow(clippy::unwrap_used, clippy::expect_used)] // a benchmark: a failed setup ends it

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use bytes::Bytes;
use surgnav_core::camera::Intrinsics;
use surgnav_core::frame::{CameraFrame, FrameImage, ImageEncoding, PixelFormat};
use surgnav_proto::clock::UnixClock;
use surgnav_server::recording::{Recorder, RecorderConfig, RecordingFactory};
use surgnav_server::stream::{FrameProcessor, NoPipeline, ProcessorFactory};

const HEADSETS: usize = 4;
const FPS: f64 = 30.0;
const RENDERED_FRAMES: usize = 6;
const NOISE_VARIANTS: usize = 8;
const ROUNDS: usize = 3;
const JPEG_QUALITY: u8 = 90;

struct Frames {
    jpegs: Vec<(Bytes, nalgebra::Isometry3<f64>)>,
    intrinsics: Intrinsics,
}

fn render() -> Frames {
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/examples/minimal.toml");
    let mut args =
        surgnav_sim::cli::SimArgs::new(surgnav_sim::ScenarioKind::HeadMotion, config).unwrap();
    args.frames = RENDERED_FRAMES;
    args.camera = surgnav_sim::camera::CameraPreset::Hl2Pv1280x720;
    let sim = args.simulator().unwrap();
    let rendered: Vec<_> = (0..RENDERED_FRAMES).map(|i| sim.frame(i)).collect();
    let mut jpegs = Vec::new();
    for variant in 0..NOISE_VARIANTS {
        for frame in &rendered {
            let mut state = 0x9E37_79B9_7F4A_7C15u64 ^ variant as u64;
            let noisy: Vec<u8> = frame
                .image
                .data
                .iter()
                .map(|&p| {
                    state = state
                        .wrapping_mul(6_364_136_223_846_793_005)
                        .wrapping_add(1_442_695_040_888_963_407);
                    let noise = (state >> 61) as i16 - 2; // -2..=5, mostly small
                    (i16::from(p) + noise.clamp(-2, 2)).clamp(0, 255) as u8
                })
                .collect();
            let mut out = Vec::new();
            jpeg_encoder::Encoder::new(&mut out, JPEG_QUALITY)
                .encode(
                    &noisy,
                    u16::try_from(frame.image.width).unwrap(),
                    u16::try_from(frame.image.height).unwrap(),
                    jpeg_encoder::ColorType::Luma,
                )
                .unwrap();
            jpegs.push((Bytes::from(out), frame.reported_hmd_from_camera));
        }
    }
    Frames {
        jpegs,
        intrinsics: *sim.reported_intrinsics(),
    }
}

fn camera_frame(
    frames: &Frames,
    headset: usize,
    sequence: u64,
    capture_time_ns: i64,
) -> CameraFrame {
    let pool = frames.jpegs.len();
    let (jpeg, pose) = &frames.jpegs[(sequence as usize + headset * pool / HEADSETS) % pool];
    CameraFrame {
        sequence,
        capture_time_ns,
        hmd_from_camera: *pose,
        camera_id: 0,
        intrinsics_override: None,
        image: FrameImage::new(
            PixelFormat::Gray8,
            ImageEncoding::Jpeg,
            frames.intrinsics.width_px(),
            frames.intrinsics.height_px(),
            jpeg.clone(),
        )
        .unwrap(),
        world_tracking: Default::default(),
    }
}

/// CPU seconds (user + system) of this process's thread named `name`.
fn thread_cpu_s(name: &str) -> Option<f64> {
    let ticks_per_s = 100.0; // USER_HZ on Linux
    for task in std::fs::read_dir("/proc/self/task").ok()?.flatten() {
        let comm = std::fs::read_to_string(task.path().join("comm")).unwrap_or_default();
        // The kernel keeps 15 bytes of a thread's name.
        if comm.trim() != &name[..name.len().min(15)] {
            continue;
        }
        let stat = std::fs::read_to_string(task.path().join("stat")).ok()?;
        // Fields after the parenthesised name: state is 3rd, utime 14th, stime 15th.
        let rest = stat.rsplit_once(')')?.1;
        let fields: Vec<&str> = rest.split_whitespace().collect();
        let utime: f64 = fields.get(11)?.parse().ok()?;
        let stime: f64 = fields.get(12)?.parse().ok()?;
        return Some((utime + stime) / ticks_per_s);
    }
    None
}

/// Per-frame process() times (µs) of every headset thread, each paced at `FPS` for `seconds`.
fn run_headsets(
    frames: &Arc<Frames>,
    factory: &Arc<dyn ProcessorFactory>,
    seconds: f64,
    first_time_ns: i64,
) -> Vec<f64> {
    let period = Duration::from_secs_f64(1.0 / FPS);
    let threads: Vec<_> = (0..HEADSETS)
        .map(|h| {
            let frames = Arc::clone(frames);
            let mut processor = factory.create(&format!("hl2-{h}"));
            std::thread::spawn(move || {
                let mut times_us = Vec::new();
                let started = Instant::now();
                let mut next = started;
                let mut sequence = 0u64;
                while started.elapsed().as_secs_f64() < seconds {
                    let now = Instant::now();
                    if now < next {
                        std::thread::sleep(next - now);
                    }
                    // Frames a slow pipeline could not take are skipped, as latest wins does.
                    while next <= Instant::now() {
                        next += period;
                        sequence += 1;
                    }
                    let time_ns = first_time_ns + (sequence as f64 * 1e9 / FPS) as i64;
                    let frame = camera_frame(&frames, h, sequence, time_ns);
                    let t = Instant::now();
                    let _ = processor.process(frame, &frames.intrinsics);
                    times_us.push(t.elapsed().as_secs_f64() * 1e6);
                }
                times_us
            })
        })
        .collect();
    threads
        .into_iter()
        .flat_map(|t| t.join().unwrap())
        .collect()
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn report(label: &str, mut times_us: Vec<f64>, seconds: f64) {
    times_us.sort_by(f64::total_cmp);
    println!(
        "{label}: {} frames ({:.1} fps of {:.0}), per frame p50 {:.1} ms, p95 {:.1} ms, mean {:.1} ms",
        times_us.len(),
        times_us.len() as f64 / seconds,
        HEADSETS as f64 * FPS,
        percentile(&times_us, 0.5) / 1e3,
        percentile(&times_us, 0.95) / 1e3,
        times_us.iter().sum::<f64>() / times_us.len() as f64 / 1e3,
    );
}

fn main() {
    let seconds: f64 = std::env::args()
        .nth(1)
        .map_or(10.0, |s| s.parse().expect("SECONDS_PER_PHASE"));
    let frames = Arc::new(render());
    let jpeg_kib = frames.jpegs.iter().map(|(j, _)| j.len()).sum::<usize>() as f64
        / frames.jpegs.len() as f64
        / 1024.0;
    println!(
        "{HEADSETS} headsets x {FPS} fps, {}x{} grey JPEG q{JPEG_QUALITY} ({jpeg_kib:.0} KiB a frame), {seconds} s per phase",
        frames.intrinsics.width_px(),
        frames.intrinsics.height_px()
    );
    let dir = tempfile::tempdir().unwrap();
    let clock = UnixClock::new();
    let mut config = RecorderConfig::new(dir.path().to_path_buf());
    config.free_space_floor_bytes = 0;
    let recorder = Recorder::new(config, clock);

    // 1. The recorder alone at the full rate.
    let nothing: Arc<dyn ProcessorFactory> = Arc::new(RecordingFactory::new(
        |_: &str| Box::new(NoPipeline) as Box<dyn FrameProcessor>,
        recorder.clone(),
    ));
    let path = recorder.start().unwrap();
    let started = Instant::now();
    let cpu_before = thread_cpu_s("surgnav-recorder").unwrap_or(0.0);
    run_headsets(&frames, &nothing, seconds, clock.now_ns());
    // Read before stopping: the thread ends with the recording (its queue is short).
    let cpu_s = thread_cpu_s("surgnav-recorder").unwrap_or(f64::NAN) - cpu_before;
    let status = recorder.stop().unwrap();
    let elapsed_s = started.elapsed().as_secs_f64();
    let size = std::fs::metadata(&path).unwrap().len() as f64;
    println!(
        "recorder alone: {} frames recorded ({} dropped) in {elapsed_s:.1} s; writer CPU {:.2} ms per frame ({:.0} % of a core); file {:.0} MiB per minute",
        status.frames,
        status.frames_dropped,
        cpu_s * 1e3 / status.frames.max(1) as f64,
        cpu_s / elapsed_s * 100.0,
        size / elapsed_s * 60.0 / (1024.0 * 1024.0)
    );

    // 2. The pipeline without, then with, recording.
    let application = surgnav_config::load(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/examples/minimal.toml"),
    )
    .unwrap();
    let options = surgnav_vision::TrackerOptions::default();
    let pipeline: Arc<dyn ProcessorFactory> = Arc::new(RecordingFactory::new(
        move |_: &str| surgnav_server::pipeline::processor_for(&application, &options, false),
        recorder.clone(),
    ));
    let phase_s = seconds / 2.0;
    let (mut without, mut with) = (Vec::new(), Vec::new());
    let (mut recorded, mut dropped, mut bytes, mut recording_s) = (0, 0, 0.0, 0.0);
    for _ in 0..ROUNDS {
        without.extend(run_headsets(&frames, &pipeline, phase_s, clock.now_ns()));
        let path = recorder.start().unwrap();
        let started = Instant::now();
        with.extend(run_headsets(&frames, &pipeline, phase_s, clock.now_ns()));
        let status = recorder.stop().unwrap();
        recording_s += started.elapsed().as_secs_f64();
        recorded += status.frames;
        dropped += status.frames_dropped;
        bytes += std::fs::metadata(&path).unwrap().len() as f64;
    }
    let total_s = phase_s * ROUNDS as f64;
    report("pipeline, not recording", without, total_s);
    report("pipeline, recording    ", with, total_s);
    println!(
        "  recorded {recorded} frames ({dropped} dropped), file {:.0} MiB per minute at that rate",
        bytes / recording_s * 60.0 / (1024.0 * 1024.0)
    );
}
