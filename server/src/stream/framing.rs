//! Length-delimited protobuf messages on QUIC streams: the protocol's own
//! framing, shared with the headset (`surgnav_proto::quic`).

pub use surgnav_proto::quic::{FramingError, read_message, write_message};
