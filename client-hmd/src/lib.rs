//! Headset thin client. Camera sources, QUIC streaming and display-rate
//! rendering land here with the streaming and rendering issues; [`frames`]
//! already holds the one conversion between platform and surgnav frames.
//! See ARCHITECTURE.md.

pub mod frames;
