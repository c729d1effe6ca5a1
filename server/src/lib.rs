//! The edge server's shells: the operator's gRPC control service, the
//! QUIC headset endpoint and OpenIGTLink for 3D Slicer ([`igtl`]). They
//! move bytes and hold connections; every
//! navigation decision is made in the IO-free `surgnav-engine` (over
//! `surgnav-core` and `surgnav-vision`), and every frame goes through
//! [`pipeline::Pipeline`] behind [`stream::FrameProcessor`].

pub mod auth;
pub mod console;
pub mod control;
pub mod control_listener;
pub mod credentials;
pub mod devices;
pub mod igtl;
pub mod json_dir;
pub mod pipeline;
pub mod recording;
pub mod session;
pub mod state_dir;
pub mod stream;
pub mod track;
