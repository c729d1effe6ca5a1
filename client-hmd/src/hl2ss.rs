//! A HoloLens 2 through hl2ss (the open HL2 sensor-streaming app: a server on the headset, plain
//! TCP, one client per port): its PV camera with poses in ([`source`]), holograms out through
//! its Unity sample's message queue ([`display`]). The byte layouts are in [`wire`] and
//! [`umq`], free of IO; conventions (row-vector matrices, metres, −z forward, Unity's
//! left-handed world) are converted in `crate::frames`.
//!
//! hl2ss is BSD-3 with the Commons Clause: this is an implementation of its documented
//! protocol, with none of its code.

pub mod display;
pub mod holograms;
pub mod source;
pub mod umq;
pub mod wire;

pub use display::{Hl2ssDisplayOptions, run_hl2ss_display};
pub use source::{Hl2ssError, Hl2ssOptions, Hl2ssSource, Hl2ssStatus, WorldPose};
