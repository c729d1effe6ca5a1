//! What JPEG costs in accuracy and saves in bandwidth: the same synthetic
//! frames through the encoder of the headset (`surgnav_hmd::encode`) and
//! the server's tracking pipeline (`surgnav_server::pipeline::Pipeline`),
//! raw and at several JPEG qualities. Per encoding: bytes per frame, bodies
//! tracked, body pose error against the simulator's truth, and the change
//! JPEG makes to the pose against the raw frame's (paired per frame and
//! body, so the detector's own error cancels).

use std::path::Path;

use surgnav_core::frame::CameraFrame;
use surgnav_core::update::TrackingState;
use surgnav_hmd::encode::{Encoding, encode};
use surgnav_hmd::source::CapturedFrame;
use surgnav_server::pipeline::Pipeline;

use super::sim_frames::{Sequence, preset, render};

type Poses = Vec<Vec<(String, nalgebra::Isometry3<f64>)>>;

/// (translation mm, rotation deg) between two poses.
fn difference(a: &nalgebra::Isometry3<f64>, b: &nalgebra::Isometry3<f64>) -> (f64, f64) {
    let mm = (a.translation.vector - b.translation.vector).norm();
    let deg = a.rotation.angle_to(&b.rotation).to_degrees();
    (mm, deg)
}

fn rms(values: &[f64]) -> f64 {
    (values.iter().map(|v| v * v).sum::<f64>() / values.len().max(1) as f64).sqrt()
}

fn p95(values: &[f64]) -> f64 {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    sorted
        .get((sorted.len() as f64 * 0.95).ceil() as usize - 1)
        .copied()
        .unwrap_or(f64::NAN)
}

/// CPU time of the calling thread, s (utime + stime, 100 Hz ticks).
fn thread_cpu_seconds() -> f64 {
    std::fs::read_to_string("/proc/thread-self/stat")
        .ok()
        .and_then(|stat| {
            let fields: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
            let utime: f64 = fields.get(11)?.parse().ok()?;
            let stime: f64 = fields.get(12)?.parse().ok()?;
            Some((utime + stime) / 100.0)
        })
        .unwrap_or(f64::NAN)
}

/// Mean time per frame of the pipeline: wall, this thread's CPU, and the
/// decode and detect stages it reports, ms.
#[derive(Default)]
struct Times {
    wall_ms: f64,
    cpu_ms: f64,
    decode_ms: f64,
    detect_ms: f64,
}

/// JPEG at `quality` in one strip, on the measuring thread: the CPU column
/// (this thread's time) then holds the encoding, and strips would change no
/// pixel (they decode to the same image).
fn jpeg_one_strip(quality: u8) -> Encoding {
    Encoding::Jpeg { quality, strips: 1 }
}

/// Tracks every frame in `encoding`; returns per frame the tracked bodies'
/// poses, and the mean bytes per frame (encoded CameraFrame message).
fn track(
    app: &surgnav_config::Application,
    sequence: &Sequence,
    encoding: Encoding,
) -> (Poses, f64, Times) {
    use prost::Message;
    let mut pipeline = Pipeline::new(app, Default::default()).unwrap();
    let mut bytes = 0usize;
    let mut times = Times::default();
    let cpu_before = thread_cpu_seconds();
    let poses = sequence
        .frames
        .iter()
        .enumerate()
        .map(|(index, frame)| {
            let captured = CapturedFrame {
                capture_time_ns: index as i64 * 33_333_333,
                hmd_from_camera: frame.reported_hmd_from_camera,
                width_px: sequence.intrinsics.width_px(),
                height_px: sequence.intrinsics.height_px(),
                gray: frame.gray.clone(),
                world_tracking: Default::default(),
                intrinsics: None,
            };
            let wire = encode(&captured, 0, index as u64 + 1, encoding).unwrap();
            bytes += wire.encoded_len();
            let frame = CameraFrame::try_from(wire).unwrap();
            let started = std::time::Instant::now();
            let output = pipeline.process(&frame, &sequence.intrinsics).unwrap();
            times.wall_ms += started.elapsed().as_secs_f64() * 1e3;
            times.decode_ms += output.update.timings.decode_us as f64 / 1e3;
            times.detect_ms += output.update.timings.detect_us as f64 / 1e3;
            output
                .update
                .bodies
                .into_iter()
                .filter(|b| b.state == TrackingState::Tracked)
                .filter_map(|b| Some((b.body_id, b.hmd_from_body?)))
                .collect()
        })
        .collect();
    // Encoding is on this thread too: its CPU is what the pipeline's wall
    // time does not cover, so the CPU column is pipeline + encoder.
    let n = sequence.frames.len().max(1) as f64;
    times.cpu_ms = (thread_cpu_seconds() - cpu_before) * 1e3;
    for t in [
        &mut times.wall_ms,
        &mut times.cpu_ms,
        &mut times.decode_ms,
        &mut times.detect_ms,
    ] {
        *t /= n;
    }
    (poses, bytes as f64 / n, times)
}

pub fn run(config: &Path, frames: usize, sizes: &[(u32, u32)]) {
    let app = surgnav_config::load(config).unwrap();
    println!(
        "| size | encoding | bytes per frame | vs raw | pipeline wall / decode / detect ms per frame | encode + pipeline CPU ms per frame | body poses tracked | error vs truth: translation RMS / p95 mm | rotation RMS / p95 deg | change vs raw: translation RMS / max mm | rotation RMS / max deg |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    for &(width, height) in sizes {
        let sequence = render(config, preset(width, height), frames);
        let (raw_poses, raw_bytes, _) = track(&app, &sequence, Encoding::RawGray);
        // A body whose raw pose is turned from the truth by more than 90 deg
        // on average disagrees with the simulator about its frame, not about
        // where it is: its rotation is left out of the error against truth
        // (its translation stays), and it is named.
        let mut turned = std::collections::BTreeMap::<&str, (f64, usize)>::new();
        for (frame, estimates) in sequence.frames.iter().zip(&raw_poses) {
            for (body, pose) in estimates {
                if let Some((_, truth)) = frame.truth.iter().find(|(b, _)| b == body) {
                    let entry = turned.entry(body.as_str()).or_default();
                    entry.0 += difference(pose, truth).1;
                    entry.1 += 1;
                }
            }
        }
        let turned: Vec<String> = turned
            .into_iter()
            .filter(|(_, (sum, n))| sum / *n as f64 > 90.0)
            .map(|(body, (sum, n))| {
                eprintln!(
                    "{width}x{height}: body {body}: raw rotation differs from the truth by {:.1} deg on average: left out of the rotation error",
                    sum / n as f64
                );
                body.to_owned()
            })
            .collect();
        for encoding in [
            Encoding::RawGray,
            jpeg_one_strip(95),
            jpeg_one_strip(90),
            jpeg_one_strip(80),
            jpeg_one_strip(70),
            jpeg_one_strip(50),
        ] {
            let (poses, bytes, times) = track(&app, &sequence, encoding);
            let (mut truth_mm, mut truth_deg, mut raw_mm, mut raw_deg) =
                (Vec::new(), Vec::new(), Vec::new(), Vec::new());
            let mut tracked = 0;
            for ((frame, estimates), raw) in sequence.frames.iter().zip(&poses).zip(&raw_poses) {
                for (body, pose) in estimates {
                    tracked += 1;
                    if let Some((_, truth)) = frame.truth.iter().find(|(b, _)| b == body) {
                        let (mm, deg) = difference(pose, truth);
                        truth_mm.push(mm);
                        if !turned.contains(body) {
                            truth_deg.push(deg);
                        }
                    }
                    if let Some((_, raw)) = raw.iter().find(|(b, _)| b == body) {
                        let (mm, deg) = difference(pose, raw);
                        raw_mm.push(mm);
                        raw_deg.push(deg);
                    }
                }
            }
            if std::env::var_os("ACCURACY_PER_BODY").is_some() {
                let mut per_body = std::collections::BTreeMap::<&str, Vec<(f64, f64)>>::new();
                for (frame, estimates) in sequence.frames.iter().zip(&poses) {
                    for (body, pose) in estimates {
                        if let Some((_, truth)) = frame.truth.iter().find(|(b, _)| b == body) {
                            per_body
                                .entry(body)
                                .or_default()
                                .push(difference(pose, truth));
                        }
                    }
                }
                for (body, errors) in per_body {
                    let (mm, deg): (Vec<f64>, Vec<f64>) = errors.into_iter().unzip();
                    eprintln!(
                        "{width}x{height} {encoding:?} {body}: {} poses, translation RMS {:.3} mm, rotation RMS {:.3} deg",
                        mm.len(),
                        rms(&mm),
                        rms(&deg)
                    );
                }
            }
            let raw_tracked: usize = raw_poses.iter().map(Vec::len).sum();
            let max = |v: &[f64]| v.iter().copied().fold(0.0, f64::max);
            let name = match encoding {
                Encoding::RawGray => "raw".to_owned(),
                Encoding::Jpeg { quality, .. } => format!("JPEG q{quality}"),
            };
            println!(
                "| {width}x{height} | {name} | {:.0} kB | {:.1} % | {:.1} / {:.1} / {:.1} | {:.1} | {tracked} (raw {raw_tracked}) | {:.3} / {:.3} | {:.3} / {:.3} | {:.3} / {:.3} | {:.3} / {:.3} |",
                bytes / 1e3,
                bytes / raw_bytes * 100.0,
                times.wall_ms,
                times.decode_ms,
                times.detect_ms,
                times.cpu_ms,
                rms(&truth_mm),
                p95(&truth_mm),
                rms(&truth_deg),
                p95(&truth_deg),
                rms(&raw_mm),
                max(&raw_mm),
                rms(&raw_deg),
                max(&raw_deg),
            );
        }
    }
}
