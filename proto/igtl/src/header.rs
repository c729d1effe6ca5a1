//! The 58-byte OpenIGTLink header (big-endian) and its timestamp.
//!
//! | offset | size | field |
//! |---|---|---|
//! | 0 | 2 | header version (1, or 2 with an extended header and metadata) |
//! | 2 | 12 | type name, NUL-padded (12 characters without a NUL allowed) |
//! | 14 | 20 | device name, NUL-padded (20 characters without a NUL allowed) |
//! | 34 | 8 | timestamp: Unix seconds (high 32 bits), binary fraction (low 32 bits) |
//! | 42 | 8 | body size |
//! | 50 | 8 | CRC-64 of the body ([`crate::crc`]) |
//!
//! Source: the reference library's `Documents/Protocol/header.md` and `igtl_header.h`.

use crate::error::{DecodeError, EncodeError};

/// Bytes in a header.
pub const HEADER_SIZE: usize = 58;
/// Bytes of the type name field.
pub const TYPE_NAME_SIZE: usize = 12;
/// Bytes of the device name field: a longer name cannot be sent (Slicer names its node
/// after this field and reads no long-name metadata).
pub const DEVICE_NAME_SIZE: usize = 20;

/// The header's timestamp: Unix seconds and a binary fraction of a second (0: unset).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Timestamp {
    pub seconds: u32,
    /// Units of 2^-32 s.
    pub fraction: u32,
}

impl Timestamp {
    /// The raw 64-bit field.
    pub fn from_raw(raw: u64) -> Self {
        Self {
            seconds: (raw >> 32) as u32,
            fraction: raw as u32,
        }
    }

    pub fn raw(self) -> u64 {
        (u64::from(self.seconds) << 32) | u64::from(self.fraction)
    }

    /// From Unix nanoseconds; times before 1970 or after 2106 saturate.
    pub fn from_unix_ns(unix_ns: i64) -> Self {
        let unix_ns = u64::try_from(unix_ns).unwrap_or(0);
        let seconds = u32::try_from(unix_ns / 1_000_000_000).unwrap_or(u32::MAX);
        let nanos = unix_ns % 1_000_000_000;
        // nanos < 1e9, so nanos * 2^32 / 1e9 < 2^32.
        let fraction = ((nanos << 32) / 1_000_000_000) as u32;
        Self { seconds, fraction }
    }

    pub fn unix_ns(self) -> i64 {
        let nanos = (u64::from(self.fraction) * 1_000_000_000) >> 32;
        i64::from(self.seconds) * 1_000_000_000 + nanos as i64
    }
}

/// A parsed header. Names are the fields up to their first NUL; a device name that is not
/// UTF-8 is read lossily (it names a node, it decides nothing).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Header {
    pub version: u16,
    pub type_name: String,
    pub device_name: String,
    pub timestamp: Timestamp,
    pub body_size: u64,
    pub crc: u64,
}

fn until_nul(field: &[u8]) -> &[u8] {
    field
        .iter()
        .position(|&b| b == 0)
        .map_or(field, |end| &field[..end])
}

fn u16_at(bytes: &[u8; HEADER_SIZE], at: usize) -> u16 {
    u16::from_be_bytes([bytes[at], bytes[at + 1]])
}

fn u64_at(bytes: &[u8; HEADER_SIZE], at: usize) -> u64 {
    let mut b = [0u8; 8];
    b.copy_from_slice(&bytes[at..at + 8]);
    u64::from_be_bytes(b)
}

impl Header {
    /// Parses a header. The version is checked here (a version-3 header, or bytes that are
    /// not OpenIGTLink at all, stop the stream before a body size is trusted), and the
    /// type name must be printable ASCII.
    pub fn parse(bytes: &[u8; HEADER_SIZE]) -> Result<Self, DecodeError> {
        let raw_type = until_nul(&bytes[2..14]);
        if !raw_type.iter().all(|b| b.is_ascii_graphic() || *b == b' ') {
            return Err(DecodeError::BadTypeName {
                raw: raw_type.to_vec(),
            });
        }
        let type_name = String::from_utf8_lossy(raw_type).into_owned();
        let version = u16_at(bytes, 0);
        if version != 1 && version != 2 {
            return Err(DecodeError::UnsupportedVersion { version, type_name });
        }
        Ok(Self {
            version,
            type_name,
            device_name: String::from_utf8_lossy(until_nul(&bytes[14..34])).into_owned(),
            timestamp: Timestamp::from_raw(u64_at(bytes, 34)),
            body_size: u64_at(bytes, 42),
            crc: u64_at(bytes, 50),
        })
    }

    /// Writes the header; names that do not fit their fields are refused.
    pub fn write(&self) -> Result<[u8; HEADER_SIZE], EncodeError> {
        if self.version != 1 && self.version != 2 {
            return Err(EncodeError::UnsupportedVersion {
                version: self.version,
            });
        }
        let mut out = [0u8; HEADER_SIZE];
        out[0..2].copy_from_slice(&self.version.to_be_bytes());
        put_name(&mut out[2..14], "type name", &self.type_name)?;
        put_name(&mut out[14..34], "device name", &self.device_name)?;
        out[34..42].copy_from_slice(&self.timestamp.raw().to_be_bytes());
        out[42..50].copy_from_slice(&self.body_size.to_be_bytes());
        out[50..58].copy_from_slice(&self.crc.to_be_bytes());
        Ok(out)
    }
}

/// Writes `value` NUL-padded into `field`, refusing one that does not fit or holds a NUL
/// (which would cut it short on the other side).
pub(crate) fn put_name(
    field: &mut [u8],
    what: &'static str,
    value: &str,
) -> Result<(), EncodeError> {
    let bytes = value.as_bytes();
    if bytes.len() > field.len() {
        return Err(EncodeError::TooLong {
            field: what,
            value: value.to_owned(),
            len: bytes.len(),
            max: field.len(),
        });
    }
    if bytes.contains(&0) {
        return Err(EncodeError::Nul {
            field: what,
            value: value.to_owned(),
        });
    }
    field[..bytes.len()].copy_from_slice(bytes);
    field[bytes.len()..].fill(0);
    Ok(())
}

/// Reads a NUL-padded text field.
pub(crate) fn get_name(field: &[u8]) -> String {
    String::from_utf8_lossy(until_nul(field)).into_owned()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timestamp_keeps_nanoseconds_to_a_quarter_nanosecond() {
        for unix_ns in [0, 1, 999_999_999, 1_234_567_892_123_456_789] {
            let back = Timestamp::from_unix_ns(unix_ns).unix_ns();
            assert!((back - unix_ns).abs() <= 1, "{unix_ns} -> {back}");
        }
        assert_eq!(Timestamp::from_unix_ns(-5), Timestamp::default());
    }

    #[test]
    fn names_longer_than_their_field_are_refused() {
        let header = Header {
            version: 1,
            type_name: "TRANSFORM".into(),
            device_name: "StylusTipToReference1".into(),
            timestamp: Timestamp::default(),
            body_size: 0,
            crc: 0,
        };
        assert!(matches!(
            header.write(),
            Err(EncodeError::TooLong {
                field: "device name",
                len: 21,
                max: 20,
                ..
            })
        ));
        let exactly_20 = Header {
            device_name: "StylusTipToReference".into(),
            ..header
        };
        let bytes = exactly_20.write().unwrap();
        assert_eq!(Header::parse(&bytes).unwrap(), exactly_20);
    }

    #[test]
    fn version_3_and_non_ascii_types_are_refused() {
        let mut bytes = [0u8; HEADER_SIZE];
        bytes[1] = 3;
        bytes[2..7].copy_from_slice(b"IMAGE");
        assert!(matches!(
            Header::parse(&bytes),
            Err(DecodeError::UnsupportedVersion { version: 3, .. })
        ));
        bytes[1] = 1;
        bytes[2] = 0xff;
        assert!(matches!(
            Header::parse(&bytes),
            Err(DecodeError::BadTypeName { .. })
        ));
    }
}
