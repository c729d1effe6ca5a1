//! What can go wrong writing or reading a recording. Reading errors say where (the byte
//! offset, the channel's topic, the message's sequence) and what, so a damaged file is
//! diagnosed, not guessed at.

/// An error writing or reading a recording.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("{what}: {source}")]
    Mcap {
        what: &'static str,
        #[source]
        source: mcap::McapError,
    },
    #[error("{what}: {source}")]
    Io {
        what: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "the recording is cut short at byte {offset} after {messages} complete messages (a crash or a copy in progress?); everything before is readable"
    )]
    Truncated { offset: u64, messages: u64 },
    #[error("not an MCAP file: the first bytes are not MCAP's magic")]
    NotMcap,
    #[error("corrupt record before byte {offset}: {message}")]
    Corrupt { offset: u64, message: String },
    #[error(
        "channel {topic}: schema {actual:?} (encoding {actual_encoding:?}), a surgnav recording writes {expected:?} (protobuf)"
    )]
    WrongSchema {
        topic: String,
        expected: &'static str,
        actual: String,
        actual_encoding: String,
    },
    #[error("channel {topic}, message {sequence}: cannot decode {schema}: {message}")]
    Decode {
        topic: String,
        sequence: u32,
        schema: &'static str,
        message: String,
    },
    #[error("channel {topic}, message {sequence}: {message}")]
    Invalid {
        topic: String,
        sequence: u32,
        message: String,
    },
    #[error("message on channel id {channel_id} before that channel was defined (byte {offset})")]
    UnknownChannel { channel_id: u16, offset: u64 },
    #[error("{what}: time {time_ns} ns is before 1970, and MCAP times are unsigned")]
    NegativeTime { what: &'static str, time_ns: i64 },
    #[error("schema {name}: {message}")]
    Schema { name: String, message: String },
}

impl RecordingError {
    pub(crate) fn mcap(what: &'static str) -> impl FnOnce(mcap::McapError) -> Self {
        move |source| Self::Mcap { what, source }
    }
}
