#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers: a failed setup fails the test loudly
//! The reference library's own test messages (`data/`, see its README), decoded and
//! written back byte for byte.

use surgnav_igtl::content::status_code;
use surgnav_igtl::crc::crc64;
use surgnav_igtl::{Content, Decoder, HEADER_SIZE, Header, Message, Status, Timestamp};

/// The printed matrix has four decimals; the bytes hold the f32 values it was rounded from.
const PRINTED_DECIMALS_TOLERANCE: f32 = 5e-4;

const TRANSFORM_V1: &[u8] = include_bytes!("data/test_transform_message.bin");
const STATUS_V1: &[u8] = include_bytes!("data/test_status_message.bin");
const IMAGE_V1: &[u8] = include_bytes!("data/test_image_message.bin");
const POSITION_V1: &[u8] = include_bytes!("data/test_position_message.bin");

/// The test matrix of `igtl_test_data_transform.h`, column by column, as its comment prints it.
const GOLDEN_COLUMNS: [f32; 12] = [
    -0.954_9, 0.196_6, -0.222_5, -0.196_6, 0.142_9, 0.97, 0.222_5, 0.97, -0.097_7, 46.053_1,
    19.470_9, 46.053_1,
];

fn decode_one(bytes: &[u8]) -> Message {
    let mut decoder = Decoder::default();
    decoder.push(bytes);
    let message = decoder.next_message().unwrap().expect("a whole message");
    decoder.finish().unwrap();
    message
}

fn header_of(bytes: &[u8]) -> Header {
    Header::parse(bytes[..HEADER_SIZE].try_into().unwrap()).unwrap()
}

#[test]
fn transform_v1_vector_decodes_and_encodes_byte_for_byte() {
    let header = header_of(TRANSFORM_V1);
    assert_eq!(header.crc, 0xf6dd_2b8e_b4df_6dd2);
    assert_eq!(crc64(&TRANSFORM_V1[HEADER_SIZE..]), 0xf6dd_2b8e_b4df_6dd2);
    let message = decode_one(TRANSFORM_V1);
    assert_eq!(message.device_name, "DeviceName");
    assert_eq!(
        message.timestamp,
        Timestamp::from_raw(0x0000_0000_4996_02d4)
    );
    let Content::Transform(t) = &message.content else {
        panic!("not a transform: {message:?}")
    };
    for (i, expected) in GOLDEN_COLUMNS.iter().enumerate() {
        let got = t.rows[i % 3][i / 3];
        assert!(
            (got - expected).abs() < PRINTED_DECIMALS_TOLERANCE,
            "element {i}: {got}"
        );
    }
    assert_eq!(message.encode().unwrap(), TRANSFORM_V1);
}

/// `igtl_test_data_transformFormat2.h`: the same transform as a version 2 message with a
/// message id and two metadata entries.
#[test]
fn transform_v2_vector_has_the_reference_crc() {
    let mut message = decode_one(TRANSFORM_V1);
    message.version = 2;
    message.message_id = 1;
    message.set_meta("Second patient age", "25");
    message.set_meta("First patient age", "22");
    let bytes = message.encode().unwrap();
    let header = header_of(&bytes);
    assert_eq!(header.body_size, 117);
    assert_eq!(header.crc, 0xf698_f64f_dae2_66dd);
    assert_eq!(
        &bytes[HEADER_SIZE..HEADER_SIZE + 12],
        &[0x00, 0x0c, 0x00, 0x12, 0, 0, 0, 0x27, 0, 0, 0, 1]
    );
    // The content sits between the extended header and the metadata.
    assert_eq!(
        &bytes[HEADER_SIZE + 12..HEADER_SIZE + 60],
        &TRANSFORM_V1[HEADER_SIZE..]
    );
    let back = decode_one(&bytes);
    assert_eq!(back, message);
    assert_eq!(back.meta("First patient age"), Some("22"));
    assert_eq!(back.metadata[0].encoding, 3);
}

#[test]
fn status_vector_decodes_and_encodes_byte_for_byte() {
    let message = decode_one(STATUS_V1);
    assert_eq!(
        message.content,
        Content::Status(Status {
            code: status_code::DISABLED,
            sub_code: 10,
            error_name: "ACTUATOR_DISABLED".into(),
            message: "Actuator A is disabled.".into(),
        })
    );
    assert_eq!(message.encode().unwrap(), STATUS_V1);
}

#[test]
fn image_vector_decodes_and_encodes_byte_for_byte() {
    let message = decode_one(IMAGE_V1);
    let Content::Image(image) = &message.content else {
        panic!("not an image: {message:?}")
    };
    assert_eq!(image.size, [50, 50, 1]);
    assert_eq!(image.subvolume_size, [50, 50, 1]);
    assert_eq!(
        (image.components, image.scalar_type, image.coordinate),
        (1, 3, 1)
    );
    assert_eq!(image.pixels.len(), 2500);
    assert_eq!(&image.matrix[9..], &[46.053_1, 19.470_9, 46.053_1]);
    assert_eq!(message.encode().unwrap(), IMAGE_V1);
}

/// POSITION is not read (Slicer ignores it too): it is kept whole, skipped by its size.
#[test]
fn position_vector_is_kept_as_an_unknown_type_and_the_next_message_still_decodes() {
    let mut decoder = Decoder::default();
    decoder.push(POSITION_V1);
    decoder.push(TRANSFORM_V1);
    let first = decoder.next_message().unwrap().unwrap();
    match &first.content {
        Content::Unknown { type_name, body } => {
            assert_eq!(type_name, "POSITION");
            assert_eq!(body.len(), 28);
        }
        other => panic!("POSITION decoded as {other:?}"),
    }
    assert_eq!(first.encode().unwrap(), POSITION_V1);
    let second = decoder.next_message().unwrap().unwrap();
    assert!(matches!(second.content, Content::Transform(_)));
    assert_eq!(decoder.next_message().unwrap(), None);
}
