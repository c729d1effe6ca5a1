//! A whole message: header fields, the v2 extended header and metadata, and the content.
//!
//! Version 2 bodies are `[extended header][content][metadata header][metadata]`:
//! the 12-byte extended header (its own size u16, metadata header size u16, metadata size
//! u32, message id u32), then after the content the metadata header (count u16, then per
//! entry key size u16, value encoding u16, value size u32) and the keys and values back to
//! back. The content size is `body − extended header − metadata header − metadata`, as the
//! reference library's `CalculateReceiveContentSize` computes it (header.md's formula leaves
//! the metadata header out). Entries are written in the order given; [`Message::set_meta`]
//! keeps them sorted by key, as the C++ library's `std::map` writes them.

use crate::content::{
    BodyFault, Command, ENCODING_US_ASCII, Image, Point, QueryKind, Reader, Status, Text, Transform,
};
use crate::crc::crc64;
use crate::error::{DecodeError, EncodeError};
use crate::header::{HEADER_SIZE, Header, Timestamp};

/// Bytes of the v2 extended header.
pub const EXTENDED_HEADER_SIZE: u16 = 12;

/// One metadata entry (v2).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MetaEntry {
    pub key: String,
    /// IANA MIBenum of the value (3 US-ASCII, 106 UTF-8).
    pub encoding: u16,
    pub value: String,
}

/// What a message carries.
#[derive(Debug, Clone, PartialEq)]
pub enum Content {
    Transform(Transform),
    Status(Status),
    String(Text),
    Point(Vec<Point>),
    Image(Image),
    /// A COMMAND (PLUS's commands in protocol v3).
    Command(Command),
    /// `RTS_COMMAND`: the reply to a COMMAND, same id and name.
    CommandReply(Command),
    /// `GET_`, `STT_`, `STP_` or `RTS_` of `of` (as written: `TRANS` for TRANSFORM); the
    /// body is type-specific and kept as it came.
    Query {
        kind: QueryKind,
        of: String,
        body: Vec<u8>,
    },
    /// A type this codec does not read (PLUS's `CLIENTINFO`, `POSITION`...): its
    /// body, skipped by its size.
    Unknown {
        type_name: String,
        body: Vec<u8>,
    },
}

impl Content {
    /// The header's type field.
    pub fn type_name(&self) -> String {
        match self {
            Self::Transform(_) => "TRANSFORM".into(),
            Self::Status(_) => "STATUS".into(),
            Self::String(_) => "STRING".into(),
            Self::Point(_) => "POINT".into(),
            Self::Image(_) => "IMAGE".into(),
            Self::Command(_) => "COMMAND".into(),
            Self::CommandReply(_) => "RTS_COMMAND".into(),
            Self::Query { kind, of, .. } => format!("{}{of}", kind.prefix()),
            Self::Unknown { type_name, .. } => type_name.clone(),
        }
    }

    fn write(&self, out: &mut Vec<u8>, device_name: &str) -> Result<(), EncodeError> {
        match self {
            Self::Transform(t) => t.write(out),
            Self::Status(s) => s.write(out)?,
            Self::String(t) => t.write(out)?,
            Self::Point(points) => {
                for p in points {
                    p.write(out)?;
                }
            }
            Self::Image(image) => image.write(out, device_name)?,
            Self::Command(c) | Self::CommandReply(c) => c.write(out)?,
            Self::Query { body, .. } | Self::Unknown { body, .. } => out.extend_from_slice(body),
        }
        Ok(())
    }

    fn read(type_name: &str, body: &[u8]) -> Result<Self, BodyFault> {
        Ok(match type_name {
            "TRANSFORM" => Self::Transform(Transform::read(body)?),
            "STATUS" => Self::Status(Status::read(body)?),
            "STRING" => Self::String(Text::read(body)?),
            "POINT" => Self::Point(Point::read_list(body)?),
            "IMAGE" => Self::Image(Image::read(body)?),
            "COMMAND" => Self::Command(Command::read(body)?),
            "RTS_COMMAND" => Self::CommandReply(Command::read(body)?),
            other => match QueryKind::parse(other) {
                Some((kind, of)) => Self::Query {
                    kind,
                    of: of.to_owned(),
                    body: body.to_vec(),
                },
                None => Self::Unknown {
                    type_name: other.to_owned(),
                    body: body.to_vec(),
                },
            },
        })
    }
}

/// A message as sent or received.
#[derive(Debug, Clone, PartialEq)]
pub struct Message {
    /// Header version: 1, or 2 with the extended header and metadata.
    pub version: u16,
    /// At most 20 bytes.
    pub device_name: String,
    pub timestamp: Timestamp,
    /// The extended header's message id (v2 only).
    pub message_id: u32,
    /// Metadata (v2 only).
    pub metadata: Vec<MetaEntry>,
    pub content: Content,
}

impl Message {
    /// A version 1 message with no timestamp.
    pub fn new(device_name: impl Into<String>, content: Content) -> Self {
        Self {
            version: 1,
            device_name: device_name.into(),
            timestamp: Timestamp::default(),
            message_id: 0,
            metadata: Vec::new(),
            content,
        }
    }

    /// Sets a US-ASCII/UTF-8 metadata entry, keeping keys sorted.
    pub fn set_meta(&mut self, key: &str, value: &str) {
        let encoding = if value.is_ascii() {
            ENCODING_US_ASCII
        } else {
            crate::content::ENCODING_UTF8
        };
        let entry = MetaEntry {
            key: key.to_owned(),
            encoding,
            value: value.to_owned(),
        };
        match self.metadata.binary_search_by(|e| e.key.as_str().cmp(key)) {
            Ok(i) => self.metadata[i] = entry,
            Err(i) => self.metadata.insert(i, entry),
        }
    }

    pub fn meta(&self, key: &str) -> Option<&str> {
        self.metadata
            .iter()
            .find(|e| e.key == key)
            .map(|e| e.value.as_str())
    }

    /// The message's bytes: header, then body with its CRC.
    pub fn encode(&self) -> Result<Vec<u8>, EncodeError> {
        let type_name = self.content.type_name();
        let mut out = vec![0u8; HEADER_SIZE];
        match self.version {
            1 => {
                if !self.metadata.is_empty() {
                    return Err(EncodeError::MetadataInVersion1 {
                        type_name,
                        device_name: self.device_name.clone(),
                        version: self.version,
                    });
                }
                self.content.write(&mut out, &self.device_name)?;
            }
            2 => {
                let (meta_header, meta_body) = self.metadata_bytes()?;
                let meta_header_size =
                    u16::try_from(meta_header.len()).map_err(|_| EncodeError::TooLong {
                        field: "metadata entries",
                        value: String::new(),
                        len: self.metadata.len(),
                        max: (usize::from(u16::MAX) - 2) / 8,
                    })?;
                let meta_size =
                    u32::try_from(meta_body.len()).map_err(|_| EncodeError::TooLong {
                        field: "metadata",
                        value: String::new(),
                        len: meta_body.len(),
                        max: u32::MAX as usize,
                    })?;
                out.extend_from_slice(&EXTENDED_HEADER_SIZE.to_be_bytes());
                out.extend_from_slice(&meta_header_size.to_be_bytes());
                out.extend_from_slice(&meta_size.to_be_bytes());
                out.extend_from_slice(&self.message_id.to_be_bytes());
                self.content.write(&mut out, &self.device_name)?;
                out.extend_from_slice(&meta_header);
                out.extend_from_slice(&meta_body);
            }
            version => return Err(EncodeError::UnsupportedVersion { version }),
        }
        let body = &out[HEADER_SIZE..];
        let header = Header {
            version: self.version,
            type_name,
            device_name: self.device_name.clone(),
            timestamp: self.timestamp,
            body_size: body.len() as u64,
            crc: crc64(body),
        };
        out[..HEADER_SIZE].copy_from_slice(&header.write()?);
        Ok(out)
    }

    fn metadata_bytes(&self) -> Result<(Vec<u8>, Vec<u8>), EncodeError> {
        let too_many = || EncodeError::TooLong {
            field: "metadata entries",
            value: String::new(),
            len: self.metadata.len(),
            max: usize::from(u16::MAX),
        };
        let count = u16::try_from(self.metadata.len()).map_err(|_| too_many())?;
        let mut header = count.to_be_bytes().to_vec();
        let mut body = Vec::new();
        for entry in &self.metadata {
            let key_size = u16::try_from(entry.key.len()).map_err(|_| EncodeError::TooLong {
                field: "metadata key",
                value: entry.key.chars().take(40).collect(),
                len: entry.key.len(),
                max: usize::from(u16::MAX),
            })?;
            let value_size =
                u32::try_from(entry.value.len()).map_err(|_| EncodeError::TooLong {
                    field: "metadata value",
                    value: entry.key.clone(),
                    len: entry.value.len(),
                    max: u32::MAX as usize,
                })?;
            header.extend_from_slice(&key_size.to_be_bytes());
            header.extend_from_slice(&entry.encoding.to_be_bytes());
            header.extend_from_slice(&value_size.to_be_bytes());
            body.extend_from_slice(entry.key.as_bytes());
            body.extend_from_slice(entry.value.as_bytes());
        }
        Ok((header, body))
    }

    /// Reads the message of `header` from its `body`, checking the CRC first.
    pub fn decode(header: &Header, body: &[u8]) -> Result<Self, DecodeError> {
        let fault = |f: BodyFault| DecodeError::Body {
            type_name: header.type_name.clone(),
            device_name: header.device_name.clone(),
            field: f.field,
            problem: f.problem,
        };
        if body.len() as u64 != header.body_size {
            return Err(DecodeError::Truncated {
                part: "body",
                have: body.len(),
                need: header.body_size,
            });
        }
        let computed = crc64(body);
        if computed != header.crc {
            return Err(DecodeError::Crc {
                type_name: header.type_name.clone(),
                device_name: header.device_name.clone(),
                expected: header.crc,
                computed,
            });
        }
        let (content, message_id, metadata) = if header.version >= 2 {
            split_v2(body).map_err(fault)?
        } else {
            (body, 0, Vec::new())
        };
        Ok(Self {
            version: header.version,
            device_name: header.device_name.clone(),
            timestamp: header.timestamp,
            message_id,
            metadata,
            content: Content::read(&header.type_name, content).map_err(fault)?,
        })
    }
}

/// The content, message id and metadata of a v2 body.
fn split_v2(body: &[u8]) -> Result<(&[u8], u32, Vec<MetaEntry>), BodyFault> {
    let mut r = Reader::new(body);
    let ext_size = r.u16("extended header size")?;
    let meta_header_size = r.u16("metadata header size")?;
    let meta_size = r.u32("metadata size")?;
    let message_id = r.u32("message id")?;
    if ext_size < EXTENDED_HEADER_SIZE {
        return Err(BodyFault {
            field: "extended header size",
            problem: format!(
                "{ext_size}, the extended header has at least {EXTENDED_HEADER_SIZE} bytes"
            ),
        });
    }
    let trailer = u64::from(meta_header_size) + u64::from(meta_size);
    if u64::from(ext_size) + trailer > body.len() as u64 {
        return Err(BodyFault {
            field: "extended header",
            problem: format!(
                "extended header ({ext_size}) + metadata header ({meta_header_size}) + metadata ({meta_size}) bytes exceed the body's {}",
                body.len()
            ),
        });
    }
    // Bounded by body.len() above.
    let content_end = body.len() - trailer as usize;
    let content = &body[usize::from(ext_size)..content_end];
    let mut metadata = Vec::new();
    if meta_header_size > 0 {
        let mut h = Reader::new(&body[content_end..content_end + usize::from(meta_header_size)]);
        let count = h.u16("metadata count")?;
        if usize::from(meta_header_size) != 2 + 8 * usize::from(count) {
            return Err(BodyFault {
                field: "metadata header size",
                problem: format!(
                    "{meta_header_size} bytes for {count} entries (needs {})",
                    2 + 8 * usize::from(count)
                ),
            });
        }
        let mut values = Reader::new(&body[content_end + usize::from(meta_header_size)..]);
        for _ in 0..count {
            let key_size = h.u16("metadata key size")?;
            let encoding = h.u16("metadata value encoding")?;
            let value_size = h.u32("metadata value size")?;
            let key = values.take(usize::from(key_size), "metadata key")?;
            let value = values.take(value_size as usize, "metadata value")?;
            metadata.push(MetaEntry {
                key: String::from_utf8_lossy(key).into_owned(),
                encoding,
                value: String::from_utf8_lossy(value).into_owned(),
            });
        }
        if values.remaining() != 0 {
            return Err(BodyFault {
                field: "metadata size",
                problem: format!(
                    "{meta_size} bytes, the entries use {}",
                    meta_size as usize - values.remaining()
                ),
            });
        }
    } else if meta_size != 0 {
        return Err(BodyFault {
            field: "metadata size",
            problem: format!("{meta_size} bytes of metadata without a metadata header"),
        });
    }
    Ok((content, message_id, metadata))
}
