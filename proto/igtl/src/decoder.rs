//! A streaming decoder: bytes in as they arrive, whole messages out.
//!
//! The header is checked as soon as its 58 bytes are in (version, type name, body size
//! against the limit), so a peer that claims a 4 GB body is refused before anything is
//! buffered for it. After an error the stream's framing is lost: the caller closes it.

use crate::error::DecodeError;
use crate::header::{HEADER_SIZE, Header};
use crate::message::Message;

/// Largest body accepted by default: a 1920×1080 RGB IMAGE fits with room to spare.
pub const DEFAULT_MAX_BODY_BYTES: u64 = 16 << 20;

#[derive(Debug)]
pub struct Decoder {
    buffer: Vec<u8>,
    header: Option<Header>,
    max_body_bytes: u64,
}

impl Decoder {
    pub fn new(max_body_bytes: u64) -> Self {
        Self {
            buffer: Vec::new(),
            header: None,
            max_body_bytes,
        }
    }

    /// Appends received bytes.
    pub fn push(&mut self, bytes: &[u8]) {
        self.buffer.extend_from_slice(bytes);
    }

    /// The next whole message, `None` until one is complete.
    pub fn next_message(&mut self) -> Result<Option<Message>, DecodeError> {
        let header = match self.header.take() {
            Some(header) => header,
            None => {
                let Some(bytes) = self.buffer.first_chunk::<HEADER_SIZE>() else {
                    return Ok(None);
                };
                let header = Header::parse(bytes)?;
                if header.body_size > self.max_body_bytes {
                    return Err(DecodeError::BodyTooLarge {
                        type_name: header.type_name,
                        device_name: header.device_name,
                        body_size: header.body_size,
                        limit: self.max_body_bytes,
                    });
                }
                self.buffer.drain(..HEADER_SIZE);
                header
            }
        };
        // Below the limit, so it fits in usize.
        let body_size = header.body_size as usize;
        if self.buffer.len() < body_size {
            self.header = Some(header);
            return Ok(None);
        }
        let message = Message::decode(&header, &self.buffer[..body_size]);
        self.buffer.drain(..body_size);
        message.map(Some)
    }

    /// At the end of the stream: an error if it stopped inside a message.
    pub fn finish(&self) -> Result<(), DecodeError> {
        match &self.header {
            Some(header) => Err(DecodeError::Truncated {
                part: "body",
                have: self.buffer.len(),
                need: header.body_size,
            }),
            None if !self.buffer.is_empty() => Err(DecodeError::Truncated {
                part: "header",
                have: self.buffer.len(),
                need: HEADER_SIZE as u64,
            }),
            None => Ok(()),
        }
    }
}

impl Default for Decoder {
    fn default() -> Self {
        Self::new(DEFAULT_MAX_BODY_BYTES)
    }
}
