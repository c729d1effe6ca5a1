//! OpenIGTLink, the message protocol 3D Slicer, PLUS and most image-guided-therapy tools
//! speak over TCP: an IO-free codec (bytes in, messages out, and back) for the server's
//! OpenIGTLink shell and its tests.
//!
//! - [`header`]: the 58-byte header, v1 and v2, and its timestamp.
//! - [`crc`]: CRC-64 ECMA-182 over the body.
//! - [`message`]: v2's extended header and metadata, and [`Message::encode`] /
//!   [`Message::decode`].
//! - [`content`]: TRANSFORM, STATUS, STRING, POINT, IMAGE, COMMAND and the query forms; any other
//!   type is kept as [`Content::Unknown`], skipped by its body size.
//! - [`decoder`]: a streaming [`Decoder`] with a body-size limit.
//!
//! Layouts follow the reference library (openigtlink/OpenIGTLink, `Documents/Protocol/`
//! and `Source/igtlutil/igtl_*.h`); where its documents and its code disagree (the content
//! size of a v2 body, the shortened query names) the code is followed, because that is what
//! Slicer runs. Tests check the library's own test messages byte for byte. Nothing here
//! panics on any input: every read is bounds-checked and every fault is a
//! [`DecodeError`] naming the message and the field.

pub mod content;
pub mod crc;
pub mod decoder;
pub mod error;
pub mod header;
pub mod message;

pub use content::{Command, Image, NotRigid, Point, QueryKind, Status, Text, Transform};
pub use decoder::{DEFAULT_MAX_BODY_BYTES, Decoder};
pub use error::{DecodeError, EncodeError};
pub use header::{DEVICE_NAME_SIZE, HEADER_SIZE, Header, Timestamp};
pub use message::{Content, Message, MetaEntry};
