//! Headset thin client: camera sources, frame encodings and the QUIC
//! streaming client; [`frames`] holds the one conversion between platform
//! and surgnav frames; [`see_through`] pairs camera frames, updates and
//! predicted poses ([`predict`]) for the display. See ARCHITECTURE.md.
//!
//! **Invariant:** nothing here waits on the network on the render path:
//! sends return at once, the newest update is read from a `watch`.

pub mod client;
pub mod encode;
pub mod frames;
pub mod framing;
pub mod hl2ss;
pub mod jpeg_strips;
pub mod pairing;
pub mod pin;
pub mod predict;
pub mod runner;
pub mod see_through;
pub mod source;

pub use client::{
    ConnectError, FrameSend, Headset, HeadsetClock, HeadsetConfig, HeadsetEvent, ReceivedUpdate,
    client_endpoint, connect,
};
pub use pairing::Pairing;
pub use pin::Fingerprint;
