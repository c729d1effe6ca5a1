//! Length-delimited protobuf messages on a QUIC stream: a varint length,
//! then the message (prost's `encode_length_delimited` format).

use prost::Message;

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
            let mut body = vec![0u8; length as usize];
            recv.read_exact(&mut body).await?;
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
