//! The recording format end to end in memory and on disk: what is written is read back
//! exactly; a file cut anywhere gives its complete chunks and then says it is cut; a foreign,
//! corrupt or wrongly typed file is refused with an error that names the problem, never a
//! panic; a frame-sequence folder goes through a recording and back with identical images.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

use std::io::Cursor;

use bytes::Bytes;
use nalgebra::{Isometry3, Vector3};
use prost::Message;
use surgnav_core::camera::{Distortion, Intrinsics, RadialTangential};
use surgnav_core::frame::{CameraFrame, FrameImage, HeadPose, ImageEncoding, PixelFormat};
use surgnav_core::update::{
    BodyUpdate, PoseQuality, StageTimings, ToolUpdate, TrackingState, TrackingUpdate,
};
use surgnav_proto::v1;
use surgnav_recording::folder::{FolderError, export_folder, import_folder};
use surgnav_recording::read::summarise;
use surgnav_recording::schema::{ChannelKind, foxglove};
use surgnav_recording::{
    Entry, RecordingError, RecordingMeta, RecordingReader, RecordingWriter, WireMessage,
    WireSchema, WriterOptions,
};

const UPDATE_SCHEMA: WireSchema = WireSchema {
    name: "surgnav.v1.TrackingUpdate",
    descriptor_set: surgnav_proto::FILE_DESCRIPTOR_SET,
};
const HEAD_SCHEMA: WireSchema = WireSchema {
    name: "surgnav.v1.HeadPose",
    descriptor_set: surgnav_proto::FILE_DESCRIPTOR_SET,
};
const T0_NS: i64 = 1_700_000_000_000_000_000;
const FRAME_PERIOD_NS: i64 = 33_333_333;

fn intrinsics(width: u32, height: u32) -> Intrinsics {
    Intrinsics::new(
        width,
        height,
        [500.0, 501.5],
        [f64::from(width) / 2.0, f64::from(height) / 2.0 + 0.25],
        Distortion::RadialTangential(
            RadialTangential::from_opencv(&[0.1, -0.02, 0.001, 0.0005, 0.003]).unwrap(),
        ),
    )
    .unwrap()
}

fn png(width: u32, height: u32, shade: u8) -> Vec<u8> {
    let pixels: Vec<u8> = (0..width * height)
        .map(|i| (i as u8).wrapping_mul(7).wrapping_add(shade))
        .collect();
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(&pixels, width, height, image::ExtendedColorType::L8)
        .unwrap();
    out
}

fn jpeg(width: u16, height: u16) -> Vec<u8> {
    let pixels: Vec<u8> = (0..u32::from(width) * u32::from(height))
        .map(|i| (i % 251) as u8)
        .collect();
    let mut out = Vec::new();
    jpeg_encoder::Encoder::new(&mut out, 80)
        .encode(&pixels, width, height, jpeg_encoder::ColorType::Luma)
        .unwrap();
    out
}

use image::ImageEncoder;

fn pose(i: usize) -> Isometry3<f64> {
    let t = i as f64;
    Isometry3::new(
        Vector3::new(10.0 + t, -20.0 * t.sin(), 300.5 + t / 3.0),
        Vector3::new(0.1 * t.cos(), 0.2, -0.3 + t / 100.0),
    )
}

fn frame(i: usize, data: Vec<u8>, encoding: ImageEncoding, w: u32, h: u32) -> CameraFrame {
    CameraFrame {
        sequence: 100 + i as u64,
        capture_time_ns: T0_NS + i as i64 * FRAME_PERIOD_NS,
        hmd_from_camera: pose(i),
        camera_id: 0,
        intrinsics_override: None,
        image: FrameImage::new(PixelFormat::Gray8, encoding, w, h, Bytes::from(data)).unwrap(),
        world_tracking: Default::default(),
    }
}

fn update(i: usize) -> TrackingUpdate {
    TrackingUpdate {
        frame_sequence: 100 + i as u64,
        capture_time_ns: T0_NS + i as i64 * FRAME_PERIOD_NS,
        bodies: vec![
            BodyUpdate {
                body_id: "Pointer".into(),
                state: TrackingState::Tracked,
                hmd_from_body: Some(pose(i + 7)),
                quality: PoseQuality {
                    reprojection_rms_px: 0.3,
                    ..PoseQuality::default()
                },
            },
            BodyUpdate {
                body_id: "Reference".into(),
                state: TrackingState::Lost {
                    age_s: f64::INFINITY,
                },
                hmd_from_body: None,
                quality: PoseQuality::default(),
            },
        ],
        tools: vec![ToolUpdate {
            tool_id: "Pointer".into(),
            body_id: "Pointer".into(),
            state: TrackingState::Tracked,
            hmd_from_tip: Some(pose(i + 9)),
        }],
        hmd_from_image: Some(pose(3)),
        timings: StageTimings {
            decode_us: 1,
            detect_us: 2,
            pose_us: 3,
            track_us: 4,
            total_us: 10 + i as u64,
        },
        frames_dropped: 0,
        server_receive_ns: 0,
        server_send_ns: 0,
        camera_world_pose: Default::default(),
    }
}

fn meta() -> RecordingMeta {
    RecordingMeta {
        writer: "recording tests".into(),
        case_id: Some("case-7".into()),
        started_ns: T0_NS,
        ..RecordingMeta::default()
    }
}

/// Writes `frames` frames of headset `Hmd1` (PNG 64x48), each with its update and a head
/// pose, and a session record; finished or abandoned (as a crash leaves it).
fn record(frames: usize, options: WriterOptions, finish: bool) -> Vec<u8> {
    let mut writer = RecordingWriter::new(Cursor::new(Vec::new()), &meta(), options).unwrap();
    let k = intrinsics(64, 48);
    for i in 0..frames {
        let f = frame(i, png(64, 48, i as u8), ImageEncoding::Png, 64, 48);
        writer.camera_frame("Hmd1", &f, &k).unwrap();
        let u = update(i);
        let wire = v1::TrackingUpdate::from(&u).encode_to_vec();
        writer
            .tracking_update(
                "Hmd1",
                &u,
                WireMessage {
                    schema: UPDATE_SCHEMA,
                    bytes: &wire,
                },
            )
            .unwrap();
        let head = HeadPose {
            timestamp_ns: f.capture_time_ns + 1,
            hmd_from_head: pose(i + 1),
        };
        let wire = v1::HeadPose::from(&head).encode_to_vec();
        writer
            .head_pose(
                "Hmd1",
                &head,
                WireMessage {
                    schema: HEAD_SCHEMA,
                    bytes: &wire,
                },
            )
            .unwrap();
    }
    writer
        .session_record(
            T0_NS,
            "registration",
            Some("s1"),
            &serde_json::json!({"fre_mm": 0.5}),
        )
        .unwrap();
    if finish {
        writer.finish().unwrap().0.into_inner()
    } else {
        writer.abandon().unwrap().into_inner()
    }
}

fn read_all(bytes: &[u8]) -> (Vec<Entry>, Option<RecordingError>) {
    let mut entries = Vec::new();
    for entry in RecordingReader::new(bytes) {
        match entry {
            Ok(e) => entries.push(e),
            Err(e) => return (entries, Some(e)),
        }
    }
    (entries, None)
}

fn frames_of(entries: &[Entry]) -> Vec<&surgnav_recording::RecordedFrame> {
    entries
        .iter()
        .filter_map(|e| match e {
            Entry::Frame(f) => Some(f),
            _ => None,
        })
        .collect()
}

#[test]
fn frames_updates_and_records_read_back_exactly_as_written() {
    let bytes = record(5, WriterOptions::default(), true);
    let (entries, error) = read_all(&bytes);
    assert!(error.is_none(), "{error:?}");
    let frames = frames_of(&entries);
    assert_eq!(frames.len(), 5);
    let k = intrinsics(64, 48);
    for (i, f) in frames.iter().enumerate() {
        let expected = frame(i, png(64, 48, i as u8), ImageEncoding::Png, 64, 48);
        assert_eq!(f.device, "Hmd1");
        // Bit for bit: the pose, the pixels' bytes, the intrinsics.
        assert_eq!(f.frame, expected);
        assert_eq!(f.intrinsics, k);
    }
    // The wire message exactly as the server sent it, byte for byte.
    let updates: Vec<Bytes> = entries
        .iter()
        .filter_map(|e| match e {
            Entry::Update { wire, .. } => Some(wire.clone()),
            _ => None,
        })
        .collect();
    assert_eq!(updates.len(), 5);
    for (i, wire) in updates.iter().enumerate() {
        assert_eq!(
            wire.as_ref(),
            v1::TrackingUpdate::from(&update(i))
                .encode_to_vec()
                .as_slice()
        );
        let decoded = TrackingUpdate::try_from(&v1::TrackingUpdate::decode(wire.clone()).unwrap());
        assert_eq!(decoded.unwrap().frame_sequence, 100 + i as u64);
    }
    let heads = entries
        .iter()
        .filter(|e| matches!(e, Entry::HeadPose { .. }))
        .count();
    assert_eq!(heads, 5);
    let session: Vec<&serde_json::Value> = entries
        .iter()
        .filter_map(|e| match e {
            Entry::Session { record, .. } => Some(record),
            _ => None,
        })
        .collect();
    assert_eq!(session.len(), 1);
    assert_eq!(session[0]["kind"], "registration");
    assert_eq!(session[0]["record"]["fre_mm"], 0.5);
    let metadata = entries
        .iter()
        .find_map(|e| match e {
            Entry::Metadata { name, entries } if name == "surgnav" => Some(entries.clone()),
            _ => None,
        })
        .unwrap();
    assert_eq!(metadata["case_id"], "case-7");
    assert_eq!(metadata["transforms_length_unit"], "m");
}

#[test]
fn a_jpeg_frame_keeps_its_bytes_and_transforms_are_in_metres_with_plus_names() {
    let mut writer =
        RecordingWriter::new(Cursor::new(Vec::new()), &meta(), WriterOptions::default()).unwrap();
    let data = jpeg(32, 16);
    let f = frame(0, data.clone(), ImageEncoding::Jpeg, 32, 16);
    writer
        .camera_frame("Hmd2", &f, &intrinsics(32, 16))
        .unwrap();
    let u = update(0);
    let wire = v1::TrackingUpdate::from(&u).encode_to_vec();
    writer
        .tracking_update(
            "Hmd2",
            &u,
            WireMessage {
                schema: UPDATE_SCHEMA,
                bytes: &wire,
            },
        )
        .unwrap();
    let bytes = writer.finish().unwrap().0.into_inner();
    let mut reader = RecordingReader::new(bytes.as_slice());
    let entries: Vec<Entry> = reader.by_ref().map(Result::unwrap).collect();
    let frames = frames_of(&entries);
    assert_eq!(frames[0].frame.image.data().as_ref(), data.as_slice());
    let channels = reader.channels().clone();
    let tf_channel = channels
        .values()
        .find(|c| c.kind == Some(ChannelKind::Transforms))
        .unwrap();
    assert_eq!(tf_channel.topic, "/Hmd2/tf");
    assert_eq!(tf_channel.metadata["unit"], "m");
    let image_channel = channels
        .values()
        .find(|c| c.kind == Some(ChannelKind::CompressedImage))
        .unwrap();
    assert_eq!(image_channel.schema_name, "foxglove.CompressedImage");
    let mut children = Vec::new();
    for e in &entries {
        if let Entry::Message { channel, data, .. } = e
            && *channel == tf_channel.id
        {
            let tfs = foxglove::FrameTransforms::decode(data.clone()).unwrap();
            for t in tfs.transforms {
                assert_eq!(t.parent_frame_id, "Hmd2");
                children.push((t.child_frame_id, t.translation.unwrap()));
            }
        }
    }
    let names: Vec<&str> = children.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(
        names,
        [
            "Hmd2/Camera",
            "Hmd2/Pointer",
            "Hmd2/PointerTip",
            "Hmd2/Image"
        ]
    );
    let pointer = &children[1].1;
    let expected_mm = pose(7).translation.vector;
    assert!((pointer.x * 1000.0 - expected_mm.x).abs() < 1e-9);
    assert!((pointer.z * 1000.0 - expected_mm.z).abs() < 1e-9);
}

#[test]
fn a_recording_cut_anywhere_gives_its_complete_chunks_then_says_it_is_cut() {
    // One chunk per frame's worth of log time: a crash loses at most the open chunk.
    let options = WriterOptions {
        chunk_duration_ns: FRAME_PERIOD_NS as u64,
        ..WriterOptions::default()
    };
    let bytes = record(12, options, false);
    let (whole, error) = read_all(&bytes);
    assert_eq!(
        frames_of(&whole).len(),
        12,
        "an abandoned file keeps every flushed chunk"
    );
    assert!(
        matches!(error, Some(RecordingError::Truncated { .. })),
        "{error:?}"
    );
    let mut previous = 0;
    let step = (bytes.len() / 97).max(1);
    for cut in (0..bytes.len()).step_by(step) {
        let (entries, error) = read_all(&bytes[..cut]);
        let frames = frames_of(&entries).len();
        assert!(
            frames >= previous,
            "cut at {cut}: {frames} frames < {previous}"
        );
        previous = frames;
        match error {
            Some(RecordingError::Truncated { offset, .. }) => assert!(offset <= cut as u64),
            Some(RecordingError::NotMcap) if cut < 8 => {}
            other => panic!("cut at {cut}: {other:?}"),
        }
    }
    // Cut in the middle of the file: about half the frames remain readable.
    let (entries, _) = read_all(&bytes[..bytes.len() / 2]);
    let half = frames_of(&entries).len();
    assert!(
        (3..=9).contains(&half),
        "{half} frames readable from half the file"
    );
}

#[test]
fn a_finished_recording_has_a_summary_with_chunk_indexes() {
    let bytes = record(4, WriterOptions::default(), true);
    let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
    assert!(!summary.chunk_indexes.is_empty());
    assert_eq!(
        summary.stats.unwrap().message_count,
        4 * 9 + 1,
        "9 messages a frame, 1 session record"
    );
    let s = summarise(bytes.as_slice());
    assert!(s.ended_with.is_none());
    assert_eq!((s.frames, s.updates), (4, 4));
    let topics: Vec<&str> = s.channels.iter().map(|c| c.topic.as_str()).collect();
    for topic in [
        "/Hmd1/camera/image",
        "/Hmd1/camera/calibration",
        "/Hmd1/camera/frame",
        "/Hmd1/tf",
        "/Hmd1/tracking",
        "/Hmd1/head",
        "/Hmd1/timings",
        "/session",
    ] {
        assert!(topics.contains(&topic), "{topic} missing from {topics:?}");
    }
}

#[test]
fn a_file_that_is_not_mcap_is_refused_as_such() {
    let (entries, error) = read_all(b"\x89PNG\r\n\x1a\n not a recording at all");
    assert!(entries.is_empty());
    assert!(matches!(error, Some(RecordingError::NotMcap)), "{error:?}");
}

#[test]
fn a_huge_record_length_is_an_error_not_an_allocation() {
    let bytes = record(2, WriterOptions::default(), true);
    // The header record follows the 8 magic bytes: opcode (1 B), then its length (u64 LE).
    let mut corrupt = bytes.clone();
    corrupt[9..17].copy_from_slice(&u64::MAX.to_le_bytes());
    let (_, error) = read_all(&corrupt);
    assert!(
        matches!(error, Some(RecordingError::Corrupt { .. })),
        "{error:?}"
    );
    // The same in the middle of the file: every record length field set to 2^62 in turn.
    let mut offset = 8;
    let mut checked = 0;
    while offset + 9 <= bytes.len() && checked < 50 {
        let length = u64::from_le_bytes(bytes[offset + 1..offset + 9].try_into().unwrap());
        let mut corrupt = bytes.clone();
        corrupt[offset + 1..offset + 9].copy_from_slice(&(1u64 << 62).to_le_bytes());
        let (_, error) = read_all(&corrupt);
        assert!(
            matches!(
                error,
                Some(RecordingError::Corrupt { .. } | RecordingError::Truncated { .. })
            ),
            "record at {offset}: {error:?}"
        );
        offset += 9 + length as usize;
        checked += 1;
    }
    assert!(checked > 3);
}

#[test]
fn a_string_length_past_its_record_is_refused_before_anything_is_reserved() {
    // Found by libFuzzer: a 31-byte header record whose profile string claims 4,076,008,178
    // bytes, which the MCAP crate's parser would reserve before reading.
    let mut bytes = b"\x89MCAP0\r\n".to_vec();
    bytes.push(0x01);
    bytes.extend_from_slice(&31u64.to_le_bytes());
    bytes.extend_from_slice(&[0xf2; 31]);
    let (entries, error) = read_all(&bytes);
    assert!(entries.is_empty());
    match error {
        Some(RecordingError::Corrupt { message, .. }) => assert!(
            message.contains("header record's profile claims 4076008178 bytes"),
            "{message}"
        ),
        other => panic!("{other:?}"),
    }
    // Every four bytes of a real recording's definitions (its start) and summary (its end) set
    // to such a length in turn: an error or a reading, never a panic.
    let good = record(2, WriterOptions::default(), true);
    let end = good.len() - 4;
    for at in (8..end.min(4096)).chain(end.saturating_sub(4096).max(4096)..end) {
        let mut corrupt = good.clone();
        corrupt[at..at + 4].copy_from_slice(&[0xf2; 4]);
        let _ = read_all(&corrupt);
    }
}

#[test]
fn a_channel_with_the_wrong_schema_is_refused_naming_the_topic() {
    let mut out = Cursor::new(Vec::new());
    {
        let mut w = mcap::Writer::new(&mut out).unwrap();
        let schema = w.add_schema("foo.Bar", "protobuf", b"").unwrap();
        let mut metadata = std::collections::BTreeMap::new();
        metadata.insert("surgnav.kind".to_string(), "camera.image".to_string());
        metadata.insert("surgnav.device".to_string(), "Hmd1".to_string());
        w.add_channel(schema, "/Hmd1/camera/image", "protobuf", &metadata)
            .unwrap();
        w.finish().unwrap();
    }
    let (_, error) = read_all(out.get_ref());
    match error {
        Some(RecordingError::WrongSchema {
            topic,
            expected,
            actual,
            ..
        }) => {
            assert_eq!(topic, "/Hmd1/camera/image");
            assert_eq!(expected, "foxglove.CompressedImage");
            assert_eq!(actual, "foo.Bar");
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn a_message_that_does_not_decode_is_refused_naming_channel_and_sequence() {
    let mut out = Cursor::new(Vec::new());
    {
        let mut w = mcap::Writer::new(&mut out).unwrap();
        let schema = w
            .add_schema("surgnav.recording.v1.FrameInfo", "protobuf", b"")
            .unwrap();
        let mut metadata = std::collections::BTreeMap::new();
        metadata.insert("surgnav.kind".to_string(), "camera.frame".to_string());
        metadata.insert("surgnav.device".to_string(), "Hmd1".to_string());
        let channel = w
            .add_channel(schema, "/Hmd1/camera/frame", "protobuf", &metadata)
            .unwrap();
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: 42,
            log_time: 5,
            publish_time: 5,
        };
        w.write_to_known_channel(&header, &[0xff, 0xff, 0xff])
            .unwrap();
        w.finish().unwrap();
    }
    let (_, error) = read_all(out.get_ref());
    assert!(
        matches!(error, Some(RecordingError::Decode { ref topic, sequence: 42, .. }) if topic == "/Hmd1/camera/frame"),
        "{error:?}"
    );
}

#[test]
fn a_frame_before_1970_is_refused_and_nothing_written_is_lost() {
    let mut writer =
        RecordingWriter::new(Cursor::new(Vec::new()), &meta(), WriterOptions::default()).unwrap();
    let k = intrinsics(64, 48);
    writer
        .camera_frame(
            "Hmd1",
            &frame(0, png(64, 48, 0), ImageEncoding::Png, 64, 48),
            &k,
        )
        .unwrap();
    let mut early = frame(1, png(64, 48, 1), ImageEncoding::Png, 64, 48);
    early.capture_time_ns = -5;
    let error = writer.camera_frame("Hmd1", &early, &k).unwrap_err();
    assert!(matches!(
        error,
        RecordingError::NegativeTime { time_ns: -5, .. }
    ));
    let bytes = writer.finish().unwrap().0.into_inner();
    let (entries, error) = read_all(&bytes);
    assert!(error.is_none());
    assert_eq!(frames_of(&entries).len(), 1);
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(300))]
    #[test]
    fn damaged_bytes_never_panic_the_reader(
        flips in proptest::collection::vec((0usize..100_000, proptest::prelude::any::<u8>()), 1..8),
    ) {
        let mut bytes = record(3, WriterOptions::default(), true);
        let len = bytes.len();
        for (at, value) in flips {
            bytes[at % len] = value;
        }
        for entry in RecordingReader::new(bytes.as_slice()) {
            let _ = entry;
        }
    }
}

fn write_folder(dir: &std::path::Path, frames: usize) {
    use surgnav_sequence::records::{FrameRecord, intrinsics_records, matrix_from_isometry};
    std::fs::create_dir_all(dir.join("frames")).unwrap();
    let k = intrinsics(40, 30);
    let mut lines = String::new();
    for i in 0..frames {
        let file = format!("frames/{i:06}.png");
        std::fs::write(dir.join(&file), png(40, 30, i as u8 * 3)).unwrap();
        let (intrinsics, distortion) = intrinsics_records(&k);
        let record = FrameRecord {
            index: i,
            file,
            timestamp_ns: T0_NS + i as i64 * FRAME_PERIOD_NS,
            intrinsics,
            distortion,
            hmd_from_camera: matrix_from_isometry(&pose(i)),
        };
        lines.push_str(&serde_json::to_string(&record).unwrap());
        lines.push('\n');
    }
    std::fs::write(dir.join("frames.jsonl"), lines).unwrap();
    std::fs::write(
        dir.join("sequence.json"),
        format!("{{\"format\": \"surgnav-frame-sequence\", \"version\": 1, \"frame_count\": {frames}, \"seed\": 7}}\n"),
    )
    .unwrap();
}

#[test]
fn a_folder_goes_through_a_recording_and_back_with_identical_images() {
    let tmp = tempfile::tempdir().unwrap();
    let source = tmp.path().join("source");
    write_folder(&source, 6);
    let mut writer =
        RecordingWriter::new(Cursor::new(Vec::new()), &meta(), WriterOptions::default()).unwrap();
    assert_eq!(import_folder(&source, "Hmd1", &mut writer).unwrap(), 6);
    let bytes = writer.finish().unwrap().0.into_inner();
    let back = tmp.path().join("back");
    assert_eq!(export_folder(bytes.as_slice(), "Hmd1", &back).unwrap(), 6);
    for i in 0..6 {
        let name = format!("frames/{i:06}.png");
        assert_eq!(
            std::fs::read(source.join(&name)).unwrap(),
            std::fs::read(back.join(&name)).unwrap(),
            "{name}"
        );
    }
    assert_eq!(
        std::fs::read(source.join("sequence.json")).unwrap(),
        std::fs::read(back.join("sequence.json")).unwrap()
    );
    let original = surgnav_sequence::read_frames(&source).unwrap();
    let exported = surgnav_sequence::read_frames(&back).unwrap();
    assert_eq!(original.len(), exported.len());
    for (a, b) in original.iter().zip(&exported) {
        assert_eq!(
            (a.index, a.timestamp_ns, a.intrinsics),
            (b.index, b.timestamp_ns, b.intrinsics)
        );
        let difference = (a.hmd_from_camera.to_homogeneous() - b.hmd_from_camera.to_homogeneous())
            .abs()
            .max();
        assert!(difference < 1e-12, "{difference}");
    }
    // Export refuses to overwrite, and names the headsets it has when asked for another.
    assert!(matches!(
        export_folder(bytes.as_slice(), "Hmd1", &back),
        Err(FolderError::Exists { .. })
    ));
    let error = export_folder(bytes.as_slice(), "Hmd9", &tmp.path().join("other")).unwrap_err();
    assert!(
        matches!(error, FolderError::NoFrames { ref found, .. } if found == "Hmd1"),
        "{error:?}"
    );
}

#[test]
fn a_live_recordings_jpeg_and_raw_frames_export_to_a_folder_that_reads_back() {
    // What headsets send: JPEG frames (kept as they came, `.jpg`) and raw grey ones (written
    // as lossless PNG, the folder having no raw frames).
    let tmp = tempfile::tempdir().unwrap();
    let (w, h) = (64u32, 48u32);
    let k = intrinsics(w, h);
    let mut writer =
        RecordingWriter::new(Cursor::new(Vec::new()), &meta(), WriterOptions::default()).unwrap();
    let sent_jpeg = jpeg(w as u16, h as u16);
    writer
        .camera_frame(
            "Hmd1",
            &frame(0, sent_jpeg.clone(), ImageEncoding::Jpeg, w, h),
            &k,
        )
        .unwrap();
    // Raw grey with 3 bytes of padding per row.
    let stride = w + 3;
    let padded: Vec<u8> = (0..stride * h)
        .map(|i| {
            if i % stride < w {
                (i % 200) as u8
            } else {
                0xEE
            }
        })
        .collect();
    writer
        .camera_frame(
            "Hmd1",
            &frame(
                1,
                padded.clone(),
                ImageEncoding::Raw {
                    stride_bytes: stride,
                },
                w,
                h,
            ),
            &k,
        )
        .unwrap();
    let bytes = writer.finish().unwrap().0.into_inner();
    let back = tmp.path().join("back");
    assert_eq!(export_folder(bytes.as_slice(), "Hmd1", &back).unwrap(), 2);
    assert_eq!(
        std::fs::read(back.join("frames/000100.jpg")).unwrap(),
        sent_jpeg
    );
    let frames = surgnav_sequence::read_frames(&back).unwrap();
    assert_eq!(frames.len(), 2);
    let (_, _, from_jpeg) = surgnav_sequence::load_gray(&frames[0]).unwrap();
    let decoded = image::load_from_memory(&sent_jpeg)
        .unwrap()
        .into_luma8()
        .into_raw();
    assert_eq!(from_jpeg, decoded);
    let (_, _, from_raw) = surgnav_sequence::load_gray(&frames[1]).unwrap();
    let unpadded: Vec<u8> = padded
        .chunks(stride as usize)
        .flat_map(|row| row[..w as usize].to_vec())
        .collect();
    assert_eq!(from_raw, unpadded, "raw pixels are kept exactly");
}
