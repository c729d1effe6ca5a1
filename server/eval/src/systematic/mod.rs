//! Systematic headset errors (intrinsics, frame-to-pose time offset, marker print scale)
//! measured with and without each remedy.
//!
//! - [`bench`]: the scene, the renders and tracking under any reported condition.
//! - [`experiments`]: the error-alone reproduction and the with/without-remedy measurement that
//!   the `surgnav-systematic` binary prints.

pub mod bench;
pub mod experiments;
