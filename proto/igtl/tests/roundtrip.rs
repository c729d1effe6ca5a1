#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers: a failed setup fails the test loudly
//! Every message type written and read back, in both header versions, and the faults a
//! peer can send, each a typed error; random and cut bytes never panic.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use proptest::prelude::*;
use surgnav_igtl::content::{scalar_type, status_code};
use surgnav_igtl::{
    Command, Content, DecodeError, Decoder, HEADER_SIZE, Image, Message, Point, QueryKind, Status,
    Text, Timestamp, Transform,
};

fn examples() -> Vec<Content> {
    vec![
        Content::Transform(Transform::from_isometry(&Isometry3::from_parts(
            Translation3::new(10.5, -20.25, 300.0),
            UnitQuaternion::from_euler_angles(0.1, -0.4, 2.0),
        ))),
        Content::Status(Status {
            code: status_code::OK,
            sub_code: -3,
            error_name: "NONE".into(),
            message: "ready".into(),
        }),
        Content::String(Text::utf8("<Command Name=\"GetTransform\"/> µ")),
        Content::Point(vec![
            Point {
                name: "Entry".into(),
                group: "Fiducial".into(),
                rgba: [255, 0, 0, 255],
                position_mm: [1.5, -2.0, 30.25],
                diameter_mm: 2.0,
                owner: "Image".into(),
            },
            Point {
                name: "Target".into(),
                group: "Landmark".into(),
                rgba: [0, 255, 0, 128],
                position_mm: [-10.0, 0.0, 5.0],
                diameter_mm: 0.0,
                owner: String::new(),
            },
        ]),
        Content::Image(Image {
            components: 3,
            scalar_type: scalar_type::UINT8,
            endian: 1,
            coordinate: 2,
            size: [4, 2, 1],
            matrix: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 2.0, 1.0, 0.0],
            subvolume_offset: [0, 0, 0],
            subvolume_size: [4, 2, 1],
            pixels: (0..24).collect(),
        }),
        Content::Query {
            kind: QueryKind::Get,
            of: "TRANS".into(),
            body: Vec::new(),
        },
        Content::Query {
            kind: QueryKind::Start,
            of: "TDATA".into(),
            body: vec![0, 0, 0, 50],
        },
        Content::Query {
            kind: QueryKind::Stop,
            of: "TDATA".into(),
            body: Vec::new(),
        },
        Content::Query {
            kind: QueryKind::Reply,
            of: "TDATA".into(),
            body: vec![0],
        },
        Content::Unknown {
            type_name: "CLIENTINFO".into(),
            body: b"<ClientInfo/>".to_vec(),
        },
        Content::Command(Command {
            command_id: 7,
            name: "GetTransform".into(),
            encoding: 3,
            text: r#"<Command Name="GetTransform" TransformName="StylusTipToStylus"/>"#.into(),
        }),
        Content::CommandReply(Command {
            command_id: 7,
            name: "GetTransform".into(),
            encoding: 106,
            text: r#"<CommandReply Status="SUCCESS" Message="1 0 0 0"/>"#.into(),
        }),
    ]
}

#[test]
fn a_command_is_laid_out_as_the_reference_librarys_42_byte_command_header() {
    let command = Command {
        command_id: 0x0102_0304,
        name: "Start".into(),
        encoding: 3,
        text: "<x/>".into(),
    };
    let bytes = Message::new("CMD", Content::Command(command))
        .encode()
        .unwrap();
    let body = &bytes[HEADER_SIZE..];
    assert_eq!(body.len(), 42 + 4);
    assert_eq!(&bytes[2..9], b"COMMAND");
    assert_eq!(&body[..4], [1, 2, 3, 4]);
    assert_eq!(&body[4..9], b"Start");
    assert!(
        body[9..36].iter().all(|&b| b == 0),
        "name padded to 32 bytes"
    );
    assert_eq!(&body[36..42], [0, 3, 0, 0, 0, 4]);
    assert_eq!(&body[42..], b"<x/>");
    let reply = Message::new(
        "CMD",
        Content::CommandReply(Command {
            command_id: 1,
            name: String::new(),
            encoding: 3,
            text: String::new(),
        }),
    )
    .encode()
    .unwrap();
    assert_eq!(&reply[2..13], b"RTS_COMMAND");
}

fn messages() -> Vec<Message> {
    let mut out = Vec::new();
    for content in examples() {
        let mut v1 = Message::new("ToolToReference", content);
        v1.timestamp = Timestamp::from_unix_ns(1_766_000_000_123_456_789);
        let mut v2 = v1.clone();
        v2.version = 2;
        v2.message_id = 42;
        v2.set_meta("TransformStatus", "OK");
        v2.set_meta("MRMLNodeName", "Zürich");
        out.push(v1);
        out.push(v2);
    }
    out
}

#[test]
fn every_message_type_round_trips_in_both_header_versions() {
    let mut decoder = Decoder::default();
    let all = messages();
    for message in &all {
        decoder.push(&message.encode().unwrap());
    }
    for message in &all {
        assert_eq!(decoder.next_message().unwrap().as_ref(), Some(message));
    }
    assert_eq!(decoder.next_message().unwrap(), None);
    decoder.finish().unwrap();
}

#[test]
fn messages_split_at_every_byte_still_decode() {
    let message = &messages()[1];
    let bytes = message.encode().unwrap();
    for split in 0..bytes.len() {
        let mut decoder = Decoder::default();
        decoder.push(&bytes[..split]);
        assert_eq!(decoder.next_message().unwrap(), None, "split at {split}");
        decoder.push(&bytes[split..]);
        assert_eq!(decoder.next_message().unwrap().as_ref(), Some(message));
    }
}

#[test]
fn queries_name_their_type_as_the_reference_library_writes_it() {
    let get = Message::new(
        "",
        Content::Query {
            kind: QueryKind::Get,
            of: "TRANS".into(),
            body: vec![],
        },
    );
    let bytes = get.encode().unwrap();
    assert_eq!(&bytes[2..14], b"GET_TRANS\0\0\0");
    assert_eq!(surgnav_igtl::content::queried_type("TRANS"), "TRANSFORM");
    assert_eq!(surgnav_igtl::content::queried_type("TRANSFOR"), "TRANSFORM");
    assert_eq!(surgnav_igtl::content::query_suffix("TRANSFORM"), "TRANS");
}

#[test]
fn transform_maps_points_from_a_to_b_and_back_to_a_rigid_transform() {
    let b_from_a = Isometry3::from_parts(
        Translation3::new(1.0, 2.0, 3.0),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2),
    );
    let t = Transform::from_isometry(&b_from_a);
    // A quarter turn about z takes x to y; column 3 is the translation.
    assert!((t.rows[1][0] - 1.0).abs() < 1e-6);
    assert_eq!([t.rows[0][3], t.rows[1][3], t.rows[2][3]], [1.0, 2.0, 3.0]);
    let back = t.to_isometry(1e-4).unwrap();
    assert!((back.translation.vector - b_from_a.translation.vector).norm() < 1e-6);
    assert!(back.rotation.angle_to(&b_from_a.rotation) < 1e-6);
    let mut scaled = t;
    scaled.rows[1][0] *= 2.0;
    assert!(scaled.to_isometry(1e-4).is_err());
}

fn corrupt(bytes: &mut [u8], at: usize) {
    bytes[at] ^= 0x5a;
}

fn first_error(bytes: &[u8]) -> DecodeError {
    let mut decoder = Decoder::new(1 << 20);
    decoder.push(bytes);
    loop {
        match decoder.next_message() {
            Ok(Some(_)) => continue,
            Ok(None) => return decoder.finish().unwrap_err(),
            Err(e) => return e,
        }
    }
}

#[test]
fn a_body_that_does_not_match_its_crc_is_refused_naming_the_message() {
    let mut bytes = messages()[0].encode().unwrap();
    corrupt(&mut bytes, HEADER_SIZE + 3);
    match first_error(&bytes) {
        DecodeError::Crc {
            type_name,
            device_name,
            expected,
            computed,
        } => {
            assert_eq!(
                (type_name.as_str(), device_name.as_str()),
                ("TRANSFORM", "ToolToReference")
            );
            assert_ne!(expected, computed);
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn a_body_claimed_over_the_limit_is_refused_before_it_arrives() {
    let mut bytes = messages()[0].encode().unwrap();
    bytes[42..50].copy_from_slice(&(4u64 << 30).to_be_bytes());
    let mut decoder = Decoder::new(1 << 20);
    decoder.push(&bytes[..HEADER_SIZE]);
    assert!(matches!(
        decoder.next_message(),
        Err(DecodeError::BodyTooLarge { body_size, limit: 1_048_576, .. }) if body_size == 4 << 30
    ));
}

#[test]
fn a_stream_cut_inside_a_header_or_body_is_reported_as_truncated() {
    let bytes = messages()[0].encode().unwrap();
    assert!(matches!(
        first_error(&bytes[..20]),
        DecodeError::Truncated {
            part: "header",
            have: 20,
            need: 58
        }
    ));
    assert!(matches!(
        first_error(&bytes[..HEADER_SIZE + 10]),
        DecodeError::Truncated {
            part: "body",
            have: 10,
            need: 48
        }
    ));
}

#[test]
fn malformed_bodies_name_their_field() {
    let check = |content: Content, field: &str| {
        // Bytes with a valid header and CRC but a wrong body.
        let mut message = Message::new(
            "Bad",
            Content::Unknown {
                type_name: content.type_name(),
                body: vec![],
            },
        );
        if let Content::Unknown { body, .. } = &mut message.content {
            *body = match &content {
                Content::Transform(_) => vec![0; 47],
                Content::Point(_) => vec![0; 137],
                Content::String(_) => vec![0, 3, 0, 10, b'a'],
                Content::Status(_) => vec![0; 12],
                Content::Image(_) => {
                    let mut b = vec![0, 1, 1, 3, 2, 1, 0, 10, 0, 10, 0, 1];
                    b.extend(vec![0; 48]);
                    b.extend([0, 0, 0, 0, 0, 0, 0, 10, 0, 10, 0, 1]);
                    b.extend(vec![0; 99]);
                    b
                }
                _ => unreachable!(),
            };
        }
        match first_error(&message.encode().unwrap()) {
            DecodeError::Body {
                field: f,
                device_name,
                ..
            } => {
                assert_eq!(f, field);
                assert_eq!(device_name, "Bad");
            }
            other => panic!("{field}: {other:?}"),
        }
    };
    let e = examples();
    check(e[0].clone(), "matrix");
    check(e[3].clone(), "points");
    check(e[2].clone(), "string");
    check(e[1].clone(), "status");
    check(e[4].clone(), "pixels");
}

#[test]
fn v2_metadata_sizes_that_overrun_the_body_are_refused() {
    let mut bytes = messages()[1].encode().unwrap();
    // Metadata size field (body offset 4..8) made huge; the CRC fixed to match.
    bytes[HEADER_SIZE + 4..HEADER_SIZE + 8].copy_from_slice(&u32::MAX.to_be_bytes());
    let crc = surgnav_igtl::crc::crc64(&bytes[HEADER_SIZE..]);
    bytes[50..58].copy_from_slice(&crc.to_be_bytes());
    assert!(matches!(
        first_error(&bytes),
        DecodeError::Body {
            field: "extended header",
            ..
        }
    ));
}

#[test]
fn names_and_metadata_that_cannot_be_written_are_refused() {
    let long = Message::new("ABCDEFGHIJKLMNOPQRSTU", Content::String(Text::utf8("x")));
    assert!(long.encode().is_err());
    let mut v1_meta = Message::new("A", Content::String(Text::utf8("x")));
    v1_meta.set_meta("k", "v");
    assert!(matches!(
        v1_meta.encode(),
        Err(surgnav_igtl::EncodeError::MetadataInVersion1 { .. })
    ));
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
        let mut decoder = Decoder::new(1 << 16);
        decoder.push(&bytes);
        while let Ok(Some(_)) = decoder.next_message() {}
        let _ = decoder.finish();
    }

    #[test]
    fn valid_messages_cut_or_flipped_never_panic(
        which in 0usize..20, cut in 0usize..2000, flip in 0usize..2000, mask in 1u8..=255
    ) {
        let all = messages();
        let mut bytes = all[which % all.len()].encode().unwrap();
        let flip_at = flip % bytes.len();
        bytes[flip_at] ^= mask;
        // Keep the CRC valid after the flip half the time, so body parsing is reached.
        if flip % 2 == 0 && bytes.len() > HEADER_SIZE {
            let crc = surgnav_igtl::crc::crc64(&bytes[HEADER_SIZE..]);
            bytes[50..58].copy_from_slice(&crc.to_be_bytes());
        }
        bytes.truncate(cut % (bytes.len() + 1));
        let mut decoder = Decoder::new(1 << 16);
        decoder.push(&bytes);
        while let Ok(Some(_)) = decoder.next_message() {}
        let _ = decoder.finish();
    }
}
