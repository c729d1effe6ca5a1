//! Systematic headset errors (intrinsics, frame-to-pose time offset, marker print scale)
//! measured with and without each remedy.
//!
//! - [`bench`]: the scene, the renders and tracking under any reported condition.
//! - [`experiments`]: the error-alone reproduction and the with/without-remedy measurement that
//!   the `surgnav-systematic` binary prints.
//! - [`landmarks`]: the head phantom's landmark session and its registration under a condition.
//! - [`live_pivot`]: the live server's pivot step (session state) on a condition's tracked
//!   pivot frames, relative to the static reference and in the world.
//! - [`jitter`]: the pivot's tip error under head-pose jitter alone, over many seeds, from the
//!   simulator's truth (no rendering): what the jitter floor is and what it depends on.

pub mod bench;
pub mod experiments;
pub mod jitter;
pub mod landmarks;
pub mod live_pivot;
