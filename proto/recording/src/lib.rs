//! Recordings in MCAP (<https://mcap.dev>): the indexed, chunked log format that Foxglove and
//! ROS 2 read. One file holds what one or more headsets sent and what the server answered,
//! with the session's records, so a session can be analysed later, replayed through the
//! pipeline, shared, and opened in Foxglove.
//!
//! Channels, per headset `D` (its device id, also the name of its world frame):
//!
//! | topic | schema | what |
//! |---|---|---|
//! | `/D/camera/image` | `foxglove.CompressedImage` (`foxglove.RawImage` for raw frames) | the frame's bytes as received, never re-encoded |
//! | `/D/camera/calibration` | `foxglove.CameraCalibration` | the intrinsics applied to the frame |
//! | `/D/camera/frame` | `surgnav.recording.v1.FrameInfo` | what came with the frame (sequence, exact pose, intrinsics), for replay |
//! | `/D/tf` | `foxglove.FrameTransforms` | camera, bodies, tool tips, registered image, in metres |
//! | `/D/tracking` | `surgnav.v1.TrackingUpdate` | the update the server sent, whole |
//! | `/D/head` | `surgnav.v1.HeadPose` | head poses |
//! | `/D/timings` | `surgnav.recording.v1.StageTimings` | per-stage pipeline times |
//!
//! and `/session` (JSON: calibrations, captures, registration, verifications, device steps and
//! audit entries) and `/recorder/dropped` (records the recorder could not keep up with). Every
//! protobuf schema is embedded as a `FileDescriptorSet` with its imports, so any reader decodes
//! the file without this crate. The `surgnav.v1` messages are written by the caller, encoded,
//! with the descriptor set it passes (this crate knows no wire protocol and no IO runtime).
//!
//! Frame ids follow the PLUS/OpenIGTLink names under the headset's name: the world `D`, the
//! camera `D/Camera`, a body `D/Pointer`, a tool's tip `D/PointerTip` (the tool's id + `Tip`),
//! the registered image `D/Image`. A Foxglove transform with parent `B` and child `A` is PLUS's
//! `AToB`. Foxglove's transforms are in **metres** (its viewer's unit); everything of surgnav's
//! own (`FrameInfo`, `TrackingUpdate`) stays in millimetres; the file's `surgnav` metadata
//! record says both.
//!
//! [`write::RecordingWriter`] writes zstd chunks closed at a size or a span of log time,
//! whichever comes first, so a file cut short by a crash is readable up to its last complete
//! chunk; [`read::RecordingReader`] streams a file and says exactly what is wrong with one that
//! is truncated, foreign or corrupt, never panicking; [`folder`] converts to and from
//! frame-sequence folders.

pub mod error;
pub mod folder;
mod lengths;
pub mod read;
pub mod schema;
pub mod write;

pub use error::RecordingError;
pub use read::{ChannelInfo, Entry, RecordedFrame, RecordingReader};
pub use write::{
    ApplicationRecord, RecordingMeta, RecordingWriter, WireMessage, WireSchema, WriterOptions,
};

/// The `profile` field of the file's header.
pub const PROFILE: &str = "surgnav";
/// Name of the metadata record that describes the recording.
pub const METADATA_NAME: &str = "surgnav";
/// Version of this layout (topics, schemas, units), in the metadata record.
pub const FORMAT_VERSION: u32 = 1;
