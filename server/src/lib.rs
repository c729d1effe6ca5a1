//! The edge server's shells: the operator's gRPC control service, and (with
//! the streaming issue) the QUIC headset endpoint. They move bytes and hold
//! connections; every navigation decision is made in `surgnav-core`.

pub mod auth;
pub mod control;
