//! What can be wrong with OpenIGTLink bytes (decoding) or with a message we were asked to
//! write (encoding). Each variant names the field and the message it was found in.

/// Bytes that are not a valid OpenIGTLink message.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("header version {version} (type {type_name:?}): only 1 and 2 are defined")]
    UnsupportedVersion { version: u16, type_name: String },
    #[error("header type field {raw:02x?}: not printable ASCII")]
    BadTypeName { raw: Vec<u8> },
    #[error(
        "{type_name} {device_name:?}: body of {body_size} bytes is over the limit of {limit} bytes"
    )]
    BodyTooLarge {
        type_name: String,
        device_name: String,
        body_size: u64,
        limit: u64,
    },
    #[error(
        "{type_name} {device_name:?}: CRC-64 of the body is {computed:#018x}, the header says {expected:#018x}"
    )]
    Crc {
        type_name: String,
        device_name: String,
        expected: u64,
        computed: u64,
    },
    #[error("stream ended inside a {part}: {have} of {need} bytes")]
    Truncated {
        part: &'static str,
        have: usize,
        need: u64,
    },
    #[error("{type_name} {device_name:?}: {field}: {problem}")]
    Body {
        type_name: String,
        device_name: String,
        field: &'static str,
        problem: String,
    },
}

/// A message that cannot be written as OpenIGTLink (a name too long for its field, text too
/// long for its length field, metadata in a version 1 message).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    #[error("{field} {value:?}: {len} bytes, the field holds at most {max}")]
    TooLong {
        field: &'static str,
        value: String,
        len: usize,
        max: usize,
    },
    #[error("{field} {value:?}: contains a NUL byte")]
    Nul { field: &'static str, value: String },
    #[error(
        "{type_name} {device_name:?}: metadata needs header version 2, the message is version {version}"
    )]
    MetadataInVersion1 {
        type_name: String,
        device_name: String,
        version: u16,
    },
    #[error("header version {version}: only 1 and 2 are defined")]
    UnsupportedVersion { version: u16 },
    #[error("IMAGE {device_name:?}: {problem}")]
    Image {
        device_name: String,
        problem: String,
    },
}
