#![allow(clippy::unwrap_used, clippy::expect_used)] // benchmark: a failed setup should fail loudly

//! The hl2ss bridge's costs on this machine, for 1280x720 frames of the simulator (the
//! ventricular-catheter scene, head motion):
//! - H264 decode to grey per frame (OpenH264, the access units a fake hl2ss sends), against the
//!   server's decode of the same frame as JPEG q90 (the other path a headset's frame takes);
//! - the bridge's added latency, fake hl2ss on loopback at 30 fps → a frame ready in
//!   `Hl2ssSource`: the device's send (stamped after encoding, less the fake's fixed capture
//!   delay) to the decoded frame, on this app's clock through the measured QPC offset. It
//!   includes TCP, parsing, decoding, the hand-off, and the offset's error (≤ its uncertainty).
//!
//! `cargo bench --profile dev -p surgnav-tests --bench hl2ss_bridge -- [frames]`

use std::sync::Arc;
use std::time::{Duration, Instant};

use surgnav_hmd::encode::{Encoding, encode};
use surgnav_hmd::hl2ss::source::FrameDecoder;
use surgnav_hmd::hl2ss::wire::{PvFormat, PvStreamConfig, VideoProfile};
use surgnav_hmd::hl2ss::{Hl2ssOptions, Hl2ssSource};
use surgnav_hmd::source::CapturedFrame;
use surgnav_hmd::source::surgnav_sim::camera::CameraPreset;
use surgnav_hmd::source::surgnav_sim::{ScenarioKind, ScenarioSettings, SimSettings, Simulator};
use surgnav_tests::hl2ss::{
    FakeHl2ss, FakeHl2ssConfig, FakePacket, FakePose, encode_gray, encoder,
};

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn report(name: &str, mut values_ms: Vec<f64>) {
    values_ms.sort_by(f64::total_cmp);
    println!(
        "{name}: p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms ({} samples)",
        percentile(&values_ms, 0.5),
        percentile(&values_ms, 0.99),
        values_ms[values_ms.len() - 1],
        values_ms.len()
    );
}

fn main() {
    let count: usize = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(60);
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/examples/ventricular_catheter.toml"
    );
    let app = surgnav_config::load(std::path::Path::new(path)).unwrap();
    let scene = surgnav_hmd::source::surgnav_sim::Scene::from_application(
        &app,
        ScenarioKind::HeadMotion,
        &ScenarioSettings {
            duration_s: count as f64 / 30.0,
            ..ScenarioSettings::default()
        },
    )
    .unwrap();
    let simulator = Simulator::new(
        scene,
        CameraPreset::Hl2Pv1280x720.intrinsics().unwrap(),
        SimSettings {
            frames: count,
            fps: 30.0,
            ..SimSettings::default()
        },
    )
    .unwrap();
    let frames: Vec<_> = (0..count).map(|i| simulator.frame(i)).collect();
    let intrinsics = frames[0].reported_intrinsics;
    let format = PvFormat::new(1280, 720, 30).unwrap();

    // Decode: the same access units, interleaved with the JPEG baseline.
    let config = PvStreamConfig::surgnav(format, VideoProfile::H264Base);
    let mut h264 = encoder(&config);
    let access_units: Vec<Vec<u8>> = frames
        .iter()
        .map(|f| encode_gray(&mut h264, &f.image.data, 1280, 720))
        .collect();
    let mut decoder = FrameDecoder::new(format, intrinsics).unwrap();
    let (mut decode_ms, mut jpeg_ms) = (Vec::new(), Vec::new());
    for (au, frame) in access_units.iter().zip(&frames) {
        let start = Instant::now();
        let gray = decoder.decode_gray(au).unwrap();
        decode_ms.push(start.elapsed().as_secs_f64() * 1e3);
        assert!(gray.is_some(), "one picture per access unit");
        let captured = CapturedFrame {
            capture_time_ns: 0,
            hmd_from_camera: frame.reported_hmd_from_camera,
            width_px: 1280,
            height_px: 720,
            gray: bytes::Bytes::from(frame.image.data.clone()),
            world_tracking: Default::default(),
            intrinsics: None,
        };
        let wire = encode(
            &captured,
            0,
            1,
            Encoding::Jpeg {
                quality: 90,
                strips: 1,
            },
        )
        .unwrap();
        let domain = surgnav_core::frame::CameraFrame::try_from(wire).unwrap();
        let start = Instant::now();
        let _ = surgnav_vision::to_gray(&domain.image).unwrap();
        jpeg_ms.push(start.elapsed().as_secs_f64() * 1e3);
    }
    let mean_bytes = access_units.iter().map(Vec::len).sum::<usize>() / access_units.len();
    println!("1280x720 access units: {mean_bytes} bytes on average (GOP 15)");
    report("H264 decode to grey, 1280x720", decode_ms);
    report(
        "baseline: JPEG q90 decode to grey, 1280x720 (server)",
        jpeg_ms,
    );

    // Bridge latency over loopback.
    let script = frames
        .iter()
        .map(|f| FakePacket::Frame {
            gray: Arc::new(f.image.data.clone()),
            pose: FakePose::Camera(f.reported_hmd_from_camera),
            intrinsics: None,
        })
        .collect();
    let fake = FakeHl2ss::start(FakeHl2ssConfig {
        intrinsics,
        scripts: vec![script],
        fps: 30.0,
        boot_ticks: 36_000_000_000,
    });
    let clock = surgnav_hmd::HeadsetClock::new();
    let mut options = Hl2ssOptions::new("127.0.0.1", format);
    options.rc_port = fake.rc_port;
    options.pv_port = fake.pv_port;
    let mut source = Hl2ssSource::open(options, clock).unwrap();
    let delay_ns = FakeHl2ss::CAPTURE_DELAY.as_nanos() as i64;
    let mut bridge_ms = Vec::new();
    while let Some(frame) = source.next_hl2ss_frame(Duration::from_secs(2)) {
        let sent_ns = frame.frame.capture_time_ns + delay_ns;
        bridge_ms.push((clock.now_ns() - sent_ns) as f64 / 1e6);
    }
    let replaced = source
        .counters()
        .replaced
        .load(std::sync::atomic::Ordering::Relaxed);
    println!(
        "frames ready {} of {count}, replaced before taken {replaced}",
        bridge_ms.len()
    );
    report(
        "bridge: device send → decoded frame ready (loopback)",
        bridge_ms,
    );
}
