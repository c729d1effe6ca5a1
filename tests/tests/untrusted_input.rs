#![allow(clippy::unwrap_used, clippy::expect_used)] // tests

//! Every decoder of outside bytes (`surgnav_tests::untrusted`) answers valid seeds and
//! thousands of deterministic mutations of them (bit flips, truncations, overwrites,
//! duplications, huge length prefixes) and random bytes with a value or an error, never a
//! panic. The seeds are valid inputs, so the mutants reach deep into each decoder rather than
//! failing at its first byte; the run is the same on every machine (fixed generator seed).

use std::panic::{AssertUnwindSafe, catch_unwind};

use bytes::Bytes;
use nalgebra::Isometry3;
use prost::Message;
use surgnav_hmd::encode::{Encoding, encode};
use surgnav_hmd::source::CapturedFrame;
use surgnav_proto::v1;
use surgnav_tests::untrusted::Target;

/// Mutants per seed, random inputs per target: a few thousand runs in all, seconds.
const MUTANTS_PER_SEED: usize = 400;
const RANDOM_INPUTS: usize = 200;

/// xorshift64*: a tiny deterministic generator, so a failure names an input that replays.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }

    fn bytes(&mut self, n: usize) -> Vec<u8> {
        (0..n).map(|_| self.next() as u8).collect()
    }
}

fn mutate(seed: &[u8], rng: &mut Rng) -> Vec<u8> {
    let mut bytes = seed.to_vec();
    match rng.below(6) {
        // Flip a few bits.
        0 => {
            for _ in 0..=rng.below(8) {
                if !bytes.is_empty() {
                    let at = rng.below(bytes.len());
                    bytes[at] ^= 1 << rng.below(8);
                }
            }
        }
        // Cut short.
        1 => bytes.truncate(rng.below(bytes.len() + 1)),
        // Overwrite a run with random bytes.
        2 => {
            if !bytes.is_empty() {
                let at = rng.below(bytes.len());
                let n = rng.below(16).min(bytes.len() - at);
                let noise = rng.bytes(n);
                bytes[at..at + n].copy_from_slice(&noise);
            }
        }
        // Repeat a run.
        3 => {
            if !bytes.is_empty() {
                let at = rng.below(bytes.len());
                let n = rng.below(64).min(bytes.len() - at);
                let run = bytes[at..at + n].to_vec();
                bytes.splice(at..at, run);
            }
        }
        // A huge varint or length where one was: claims of gigabytes.
        4 => {
            let at = rng.below(bytes.len() + 1);
            bytes.splice(at..at, [0xff, 0xff, 0xff, 0xff, 0x0f]);
        }
        // Extreme numbers in place of eight bytes (f64/i64 fields).
        _ => {
            if bytes.len() >= 8 {
                let at = rng.below(bytes.len() - 7);
                let value: [u8; 8] = match rng.below(4) {
                    0 => f64::NAN.to_le_bytes(),
                    1 => f64::INFINITY.to_le_bytes(),
                    2 => i64::MAX.to_le_bytes(),
                    _ => f64::MAX.to_le_bytes(),
                };
                bytes[at..at + 8].copy_from_slice(&value);
            }
        }
    }
    bytes
}

fn jpeg_frame() -> v1::CameraFrame {
    let (width_px, height_px) = (64u32, 48u32);
    let gray: Vec<u8> = (0..width_px * height_px)
        .map(|i| (((i % width_px) * 4) ^ ((i / width_px) * 5)) as u8)
        .collect();
    let captured = CapturedFrame {
        capture_time_ns: 1_000_000_000,
        hmd_from_camera: Isometry3::translation(10.0, 1500.0, -200.0),
        width_px,
        height_px,
        gray: Bytes::from(gray),
        world_tracking: Default::default(),
        intrinsics: None,
    };
    encode(
        &captured,
        0,
        1,
        Encoding::Jpeg {
            quality: 80,
            strips: 1,
        },
    )
    .unwrap()
}

/// An 8x6 grey PNG.
const PNG: [u8; 104] = [
    0x89, 0x50, 0x4e, 0x47, 0x0d, 0x0a, 0x1a, 0x0a, 0x00, 0x00, 0x00, 0x0d, 0x49, 0x48, 0x44, 0x52,
    0x00, 0x00, 0x00, 0x08, 0x00, 0x00, 0x00, 0x06, 0x08, 0x00, 0x00, 0x00, 0x00, 0xdb, 0x6e, 0x80,
    0x27, 0x00, 0x00, 0x00, 0x2f, 0x49, 0x44, 0x41, 0x54, 0x78, 0x9c, 0x63, 0x60, 0x90, 0xb3, 0x89,
    0xaa, 0x98, 0xb6, 0xe5, 0x12, 0x03, 0x97, 0x86, 0x5b, 0x4a, 0xd3, 0x82, 0x7d, 0x77, 0x18, 0x44,
    0x8c, 0x02, 0xf2, 0x7a, 0x56, 0x9d, 0x78, 0x06, 0x93, 0xf9, 0xc0, 0x00, 0x95, 0xf9, 0xc5, 0x00,
    0x95, 0x61, 0x01, 0x00, 0x42, 0xb4, 0x17, 0x61, 0xfe, 0x3a, 0x0f, 0xbb, 0x00, 0x00, 0x00, 0x00,
    0x49, 0x45, 0x4e, 0x44, 0xae, 0x42, 0x60, 0x82,
];

fn control(message: v1::control_message::Message) -> Vec<u8> {
    v1::ControlMessage {
        message: Some(message),
    }
    .encode_to_vec()
}

fn command(command: v1::headset_command::Command) -> Vec<u8> {
    control(v1::control_message::Message::Command(v1::HeadsetCommand {
        command_id: 7,
        command: Some(command),
    }))
}

fn wire_pose() -> v1::RigidTransform {
    (&Isometry3::translation(1.0, 2.0, 3.0)).into()
}

fn tracking_update() -> v1::TrackingUpdate {
    use surgnav_core::update::{BodyUpdate, PoseQuality, TrackingState, TrackingUpdate};
    let update = TrackingUpdate {
        frame_sequence: 3,
        capture_time_ns: 5,
        bodies: vec![BodyUpdate {
            body_id: "reference".into(),
            state: TrackingState::Tracked,
            hmd_from_body: Some(Isometry3::translation(1.0, 2.0, 3.0)),
            quality: PoseQuality::default(),
        }],
        tools: Vec::new(),
        hmd_from_image: Some(Isometry3::translation(4.0, 5.0, 6.0)),
        timings: Default::default(),
        frames_dropped: 0,
        server_receive_ns: 6,
        server_send_ns: 7,
        camera_world_pose: Default::default(),
    };
    (&update).into()
}

fn example(path: &str) -> Vec<u8> {
    std::fs::read(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(path)).unwrap()
}

fn seeds(target: Target) -> Vec<Vec<u8>> {
    use v1::headset_command::Command as C;
    match target {
        Target::HeadsetControl => vec![
            control(v1::control_message::Message::Hello(surgnav_tests::hello(
                "hl2-a",
            ))),
            command(C::StartCalibration(v1::StartCalibration {
                tool_id: "pointer".into(),
                method: v1::CalibrationMethod::Pivot.into(),
                duration_s: 10.0,
                ..Default::default()
            })),
            command(C::CaptureLandmark(v1::CaptureLandmark {
                landmark_id: "nasion".into(),
                duration_s: 1.0,
                ..Default::default()
            })),
            command(C::NudgeRegistration(v1::NudgeRegistration {
                adjustment: Some(v1::nudge_registration::Adjustment::SingleAxis(
                    v1::SingleAxis {
                        axis: v1::NudgeAxis::X.into(),
                        amount: Some(v1::single_axis::Amount::TranslateMm(1.5)),
                    },
                )),
                ..Default::default()
            })),
            control(v1::control_message::Message::Tracking(tracking_update())),
        ],
        Target::Datagram => vec![
            v1::Datagram {
                payload: Some(v1::datagram::Payload::HeadPose(v1::HeadPose {
                    timestamp_ns: 9,
                    hmd_from_head: Some(wire_pose()),
                })),
            }
            .encode_to_vec(),
            v1::Datagram {
                payload: Some(v1::datagram::Payload::Tracking(tracking_update())),
            }
            .encode_to_vec(),
        ],
        Target::CameraFrame => vec![jpeg_frame().encode_to_vec()],
        Target::FrameImage => vec![jpeg_frame().data.to_vec(), PNG.to_vec()],
        Target::Application => vec![example("../config/examples/minimal.toml")],
        Target::Mesh("obj") => vec![b"v 0 0 0\nv 10 0 0\nv 0 10 0\nf 1 2 3\n".to_vec()],
        Target::Mesh("stl") => vec![
            b"solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 10 0 0\nvertex 0 10 0\nendloop\nendfacet\nendsolid t\n".to_vec(),
        ],
        Target::Mesh(_) => vec![
            b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n10 0 0\n0 10 0\n3 0 1 2\n".to_vec(),
        ],
        Target::Points("csv") => {
            vec![b"name,x_mm,y_mm,z_mm\nnasion,0,90,10\ntragus_l,70,0,0\n".to_vec()]
        }
        Target::Points("fcsv") => vec![
            b"# Markups fiducial file version = 4.11\n# CoordinateSystem = LPS\n# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n1,0,90,10,0,0,0,1,1,1,0,nasion,,\n".to_vec(),
        ],
        Target::Points(_) => vec![
            br#"{"markups":[{"type":"Fiducial","coordinateSystem":"LPS","coordinateUnits":"mm","controlPoints":[{"label":"nasion","position":[0.0,90.0,10.0]}]}]}"#.to_vec(),
        ],
        // A file as the server writes it (in its checksum envelope), and one written before
        // records carried a checksum.
        Target::SessionRecord => {
            let record = surgnav_core::session::SessionRecord::empty("default", "Minimal");
            let dir = tempfile::tempdir().unwrap();
            let store = surgnav_server::session::store::SessionStore::new(dir.path());
            let written = std::fs::read(store.save(&record).unwrap()).unwrap();
            vec![written, serde_json::to_vec_pretty(&record).unwrap()]
        }
        Target::DeviceRecord => {
            let record = surgnav_core::session::DeviceRecord::empty("hl2-a");
            let dir = tempfile::tempdir().unwrap();
            let store = surgnav_server::devices::DeviceStore::new(dir.path());
            let written = std::fs::read(store.save(&record).unwrap()).unwrap();
            vec![written, serde_json::to_vec_pretty(&record).unwrap()]
        }
        Target::Recording => vec![recording()],
        Target::Dictionary => vec![example(
            "data/real-photos/opencv-aruco-tutorial/tutorial_dict.yml",
        )],
        // The reference library's golden messages, alone and as one stream.
        Target::OpenIgtLink => {
            let golden: Vec<Vec<u8>> = ["transform", "position", "status", "image"]
                .iter()
                .map(|name| example(&format!("../proto/igtl/tests/data/test_{name}_message.bin")))
                .collect();
            let mut seeds = golden.clone();
            seeds.push(golden.concat());
            seeds
        }
        Target::Poses("csv") => vec![
            b"# tool poses\nr00,r01,r02,tx,r10,r11,r12,ty,r20,r21,r22,tz,a,b,c,d\n1,0,0,10,0,1,0,-20.5,0,0,1,300,0,0,0,1\n0,-1,0,0,1,0,0,0,0,0,1,250,0,0,0,1\n".to_vec(),
        ],
        Target::Poses(_) => vec![
            br#"{"body":"pointer","hmd_from_body":[1,0,0,10,0,1,0,0,0,0,1,300,0,0,0,1]}
[[1,0,0,0],[0,1,0,0],[0,0,1,250],[0,0,0,1]]
"#.to_vec(),
        ],
    }
}

/// A small recording as the server writes one: a JPEG frame of a headset and its update.
fn recording() -> Vec<u8> {
    use surgnav_server::recording::{Recorder, RecorderConfig, RecordingFactory};
    use surgnav_server::stream::{FrameProcessor, NoPipeline, ProcessorFactory};
    let dir = tempfile::tempdir().unwrap();
    let mut config = RecorderConfig::new(dir.path().to_path_buf());
    config.free_space_floor_bytes = 0;
    let recorder = Recorder::new(config, surgnav_proto::clock::UnixClock::new());
    let path = recorder.start().unwrap();
    let factory = RecordingFactory::new(
        |_: &str| Box::new(NoPipeline) as Box<dyn FrameProcessor>,
        recorder.clone(),
    );
    let wire = jpeg_frame();
    let frame = surgnav_core::frame::CameraFrame::try_from(wire).unwrap();
    let intrinsics = surgnav_tests::intrinsics();
    factory.create("hl2-a").process(frame, &intrinsics).unwrap();
    recorder.stop().unwrap();
    std::fs::read(path).unwrap()
}

#[test]
fn every_decoder_of_outside_bytes_answers_mutated_and_random_input_without_panicking() {
    let scratch = tempfile::tempdir().unwrap();
    let mut rng = Rng(0x5eed_2026_1217);
    // `fuzz/run.sh` takes the seeds as the fuzzers' first corpus.
    let export = std::env::var_os("SURGNAV_UNTRUSTED_SEEDS").map(std::path::PathBuf::from);
    for target in Target::ALL {
        let seeds = seeds(target);
        if let Some(dir) = &export {
            let dir = dir.join(target.name());
            std::fs::create_dir_all(&dir).unwrap();
            for (index, seed) in seeds.iter().enumerate() {
                std::fs::write(dir.join(format!("seed-{index}")), seed).unwrap();
            }
        }
        // The seeds are what a well-behaved peer sends: each is accepted, so the mutants
        // start from inside the decoder.
        for (index, seed) in seeds.iter().enumerate() {
            assert!(
                target.run(seed, scratch.path()),
                "{target:?}: valid seed {index} was refused"
            );
        }
        let mut inputs: Vec<Vec<u8>> = Vec::new();
        for seed in &seeds {
            inputs.extend((0..MUTANTS_PER_SEED).map(|_| mutate(seed, &mut rng)));
        }
        inputs.extend((0..RANDOM_INPUTS).map(|_| {
            let n = rng.below(2048);
            rng.bytes(n)
        }));
        let mut accepted = 0;
        for (index, input) in inputs.iter().enumerate() {
            let run = catch_unwind(AssertUnwindSafe(|| target.run(input, scratch.path())));
            match run {
                Ok(true) => accepted += 1,
                Ok(false) => {}
                Err(_) => panic!(
                    "{target:?} panicked on input {index} ({} bytes): {:02x?}",
                    input.len(),
                    &input[..input.len().min(64)]
                ),
            }
        }
        // Some mutants stay valid (a flipped bit in a name): the decoder was reached.
        assert!(accepted < inputs.len(), "{target:?}: no input was refused");
    }
}
