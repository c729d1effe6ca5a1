//! The QUIC headset endpoint: TLS identity and pinning material,
//! stream framing, the pipeline seam and the server itself.

pub mod framing;
pub mod processor;
pub mod server;
pub mod tls;

pub use processor::{CommandHandler, FrameError, FrameProcessor, NoPipeline, ProcessorFactory};
pub use server::{HeadsetStatus, StreamConfig, StreamEvent, StreamHandle, StreamServer};
pub use tls::{Fingerprint, ServerIdentity, pairing_string, server_endpoint};
