//! The surgnav wire protocol, package `surgnav.v1`.
//!
//! [`v1`] holds the generated prost messages and the tonic `Control`
//! service; [`convert`] holds every conversion between them and domain
//! types. **Invariant:** no other crate converts wire types by hand.

pub mod clock;
pub mod control_client;
pub mod convert;
#[cfg(feature = "quic")]
pub mod quic;
pub mod requests;

/// Generated from `proto/surgnav/v1/*.proto`.
#[allow(clippy::all, clippy::pedantic, missing_docs)] // generated code
pub mod v1 {
    include!(concat!(env!("OUT_DIR"), "/surgnav.v1.rs"));
}

/// The `FileDescriptorSet` of `proto/surgnav/v1/*.proto`, imports included, as `protoc
/// --include_imports` writes it: what a recording embeds as the schema of the `surgnav.v1`
/// messages it holds.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/surgnav_v1_descriptors.bin"));

/// The protocol version a Hello must carry. Bumped on any change a peer of
/// the previous version would misread.
pub const PROTOCOL_VERSION: u32 = 1;

pub use convert::{ConversionError, Fault};
