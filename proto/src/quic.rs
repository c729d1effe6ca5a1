//! The QUIC side of the wire protocol, shared by the server and the headset
//! (feature `quic`): the ALPN both must speak, length-delimited protobuf
//! messages on QUIC streams (a varint length, then the message: prost's
//! `encode_length_delimited` format), the certificate fingerprint a
//! headset pins, and the UDP socket both ends bind.

use std::fmt;
use std::str::FromStr;

use prost::Message;
use sha2::{Digest, Sha256};

/// ALPN of the headset protocol; a peer speaking anything else fails the
/// TLS handshake.
pub const ALPN: &[u8] = b"surgnav/1";

/// Socket buffer both ends ask for, bytes. A camera frame arrives as a burst
/// of datagrams (a 1280x720 JPEG is about 70 packets; raw, 650): with the
/// Linux default of 208 KiB, four headsets sending at once overflow the
/// server's receive buffer, and each lost packet costs a QUIC loss recovery
/// (tens of ms) on the frame it belonged to. 4 MiB holds a few frames of
/// every headset. The kernel caps the request at `net.core.rmem_max` /
/// `wmem_max` (the buffer granted is logged by the endpoint's owner).
pub const UDP_BUFFER_BYTES: usize = 4 << 20;

/// A UDP socket bound to `address` for a QUIC endpoint, with
/// [`UDP_BUFFER_BYTES`] of receive and send buffer asked for. Returns the
/// socket and the receive buffer the kernel granted (Linux reports twice
/// what it books).
pub fn udp_socket(address: std::net::SocketAddr) -> std::io::Result<(std::net::UdpSocket, usize)> {
    use socket2::{Domain, Protocol, Socket, Type};
    let socket = Socket::new(
        Domain::for_address(address),
        Type::DGRAM,
        Some(Protocol::UDP),
    )?;
    if address.is_ipv6() {
        // As std binds it: an IPv6 address serves IPv6 only unless the system says otherwise.
        let _ = socket.set_only_v6(true);
    }
    // Best effort: a smaller buffer still works, only with more loss under bursts.
    let _ = socket.set_recv_buffer_size(UDP_BUFFER_BYTES);
    let _ = socket.set_send_buffer_size(UDP_BUFFER_BYTES);
    socket.bind(&address.into())?;
    let granted = socket.recv_buffer_size()?;
    Ok((socket.into(), granted))
}

/// What a message's buffer starts with, before its bytes arrive.
const FIRST_READ_BYTES: usize = 64 * 1024;

#[derive(Debug, thiserror::Error)]
pub enum FramingError {
    #[error("stream closed")]
    Closed,
    #[error("read: {0}")]
    Read(#[from] quinn::ReadExactError),
    #[error("write: {0}")]
    Write(#[from] quinn::WriteError),
    #[error("message length prefix is not a valid varint")]
    BadLength,
    #[error("message of {actual} bytes is over the {limit}-byte limit")]
    TooLong { actual: u64, limit: u32 },
    #[error("malformed {what}: {source}")]
    Decode {
        what: &'static str,
        source: prost::DecodeError,
    },
}

/// Reads one message; `Closed` when the peer finished the stream between
/// messages.
pub async fn read_message<M: Message + Default>(
    recv: &mut quinn::RecvStream,
    limit: u32,
    what: &'static str,
) -> Result<M, FramingError> {
    let mut length: u64 = 0;
    for index in 0..10 {
        let mut byte = [0u8; 1];
        match recv.read_exact(&mut byte).await {
            Ok(()) => {}
            Err(quinn::ReadExactError::FinishedEarly(_)) if index == 0 => {
                return Err(FramingError::Closed);
            }
            Err(e) => return Err(e.into()),
        }
        length |= u64::from(byte[0] & 0x7f) << (7 * index);
        if byte[0] & 0x80 == 0 {
            if length > u64::from(limit) {
                return Err(FramingError::TooLong {
                    actual: length,
                    limit,
                });
            }
            // Grown as bytes arrive, not allocated at the claimed length: a peer that claims
            // the limit and sends nothing holds no memory for it.
            let length = length as usize;
            let mut body = Vec::with_capacity(length.min(FIRST_READ_BYTES));
            while body.len() < length {
                match recv.read_chunk(length - body.len(), true).await {
                    Ok(Some(chunk)) => body.extend_from_slice(&chunk.bytes),
                    Ok(None) => {
                        return Err(quinn::ReadExactError::FinishedEarly(body.len()).into());
                    }
                    Err(e) => return Err(quinn::ReadExactError::ReadError(e).into()),
                }
            }
            return M::decode(body.as_slice())
                .map_err(|source| FramingError::Decode { what, source });
        }
    }
    Err(FramingError::BadLength)
}

pub async fn write_message<M: Message>(
    send: &mut quinn::SendStream,
    message: &M,
) -> Result<(), FramingError> {
    send.write_all(&message.encode_length_delimited_to_vec())
        .await?;
    Ok(())
}

/// A camera frame as the two chunks of its frame stream: every field but
/// `data`, then `data`'s key and length; and the pixels themselves, shared,
/// not copied. Together they are the message's protobuf encoding, so the
/// server reads one message: byte for byte prost's own while `data`, field
/// 11, is the last field set, and the same message otherwise (a decoder takes
/// fields in any order; `world_tracking_lost`, field 12, comes before the
/// pixels here); the headset hands the pixels to QUIC without a copy of the
/// frame into a contiguous message (900 KB for a raw 1280x720 frame).
pub fn camera_frame_chunks(frame: &crate::v1::CameraFrame) -> [bytes::Bytes; 2] {
    use prost::encoding::{WireType, encode_key, encode_varint};
    let data = frame.data.clone();
    let fields = crate::v1::CameraFrame {
        data: bytes::Bytes::new(),
        ..frame.clone()
    };
    let mut head = Vec::with_capacity(fields.encoded_len() + 16);
    // An empty `bytes` field is not written, so `fields` holds every field but the pixels.
    fields.encode_raw(&mut head);
    if !data.is_empty() {
        encode_key(
            CAMERA_FRAME_DATA_FIELD,
            WireType::LengthDelimited,
            &mut head,
        );
        encode_varint(data.len() as u64, &mut head);
    }
    [bytes::Bytes::from(head), data]
}

/// `surgnav.v1.CameraFrame.data`'s field number.
const CAMERA_FRAME_DATA_FIELD: u32 = 11;

/// SHA-256 of a certificate's DER encoding, written as 64 hex digits
/// (colons and upper case accepted when parsing).
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct Fingerprint(pub [u8; 32]);

impl Fingerprint {
    pub fn of(der: &[u8]) -> Self {
        Self(Sha256::digest(der).into())
    }
}

impl fmt::Display for Fingerprint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.0.iter().try_for_each(|b| write!(f, "{b:02x}"))
    }
}

impl fmt::Debug for Fingerprint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Fingerprint({self})")
    }
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("a certificate fingerprint is 64 hex digits (SHA-256), got {0:?}")]
pub struct BadFingerprint(pub String);

impl FromStr for Fingerprint {
    type Err = BadFingerprint;

    fn from_str(text: &str) -> Result<Self, BadFingerprint> {
        let digits: String = text.chars().filter(|&c| c != ':').collect();
        let bad = || BadFingerprint(text.to_owned());
        if digits.len() != 64 || !digits.is_ascii() {
            return Err(bad());
        }
        let mut bytes = [0u8; 32];
        for (i, byte) in bytes.iter_mut().enumerate() {
            let pair = digits.get(2 * i..2 * i + 2).ok_or_else(bad)?;
            *byte = u8::from_str_radix(pair, 16).map_err(|_| bad())?;
        }
        Ok(Self(bytes))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_s_two_chunks_are_its_protobuf_encoding() {
        let mut frame = crate::v1::CameraFrame {
            sequence: 300,
            capture_time_ns: -5,
            camera_id: 2,
            width_px: 4,
            height_px: 2,
            stride_bytes: 4,
            data: bytes::Bytes::from(vec![7u8; 8]),
            ..Default::default()
        };
        for size in [8usize, 200, 900_000, 0] {
            frame.data = bytes::Bytes::from((0..size).map(|i| i as u8).collect::<Vec<u8>>());
            let [head, data] = camera_frame_chunks(&frame);
            assert_eq!(data.as_ptr(), frame.data.as_ptr(), "the pixels were copied");
            let joined = [head.as_ref(), data.as_ref()].concat();
            assert_eq!(joined, frame.encode_to_vec(), "{size} bytes of pixels");
            assert_eq!(
                crate::v1::CameraFrame::decode(joined.as_slice()).unwrap(),
                frame
            );
        }
        // With a field after `data` set: another field order, the same message.
        frame.world_tracking_lost = true;
        let [head, data] = camera_frame_chunks(&frame);
        let joined = [head.as_ref(), data.as_ref()].concat();
        assert_eq!(
            crate::v1::CameraFrame::decode(joined.as_slice()).unwrap(),
            frame
        );
    }

    #[test]
    fn the_endpoint_socket_gets_the_large_buffer_the_kernel_allows() {
        let (socket, granted) = udp_socket("127.0.0.1:0".parse().unwrap()).unwrap();
        assert!(socket.local_addr().unwrap().port() != 0);
        // Linux caps the request at net.core.rmem_max and reports twice what it books.
        let cap = std::fs::read_to_string("/proc/sys/net/core/rmem_max")
            .ok()
            .and_then(|s| s.trim().parse::<usize>().ok());
        if let Some(cap) = cap {
            assert!(
                granted >= UDP_BUFFER_BYTES.min(cap),
                "granted {granted} bytes, asked {UDP_BUFFER_BYTES}, cap {cap}"
            );
        }
        let plain = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let default = socket2::SockRef::from(&plain).recv_buffer_size().unwrap();
        assert!(granted >= default, "{granted} < the default {default}");
    }
}
