//! Systematic headset errors: what random noise does not average away.
//!
//! - [`pose_stream`]: the head pose stream, interpolated in time (lerp and slerp), and the
//!   frame-to-pose time-offset compensator built on it.
//! - [`time_offset`]: the frame-to-pose time offset, estimated from natural head motion while a
//!   static body is in view.
//! - [`print_scale`]: marker print-scale error from a body's own geometry or from a known
//!   distance, and the per-marker correction.
//! - [`verification`]: tool verification against a known divot, with a record for the session
//!   log.
//!
//! Headset camera intrinsics are estimated in `surgnav-vision` (`camera_calibration`, OpenCV);
//! the pure half of that (view selection and coverage) lives there too, beside the detector.
//!
//! Every estimate is a pure function of its samples and returns `Result`: a refusal leaves
//! whatever calibration the caller holds untouched.

pub mod pose_stream;
pub mod print_scale;
pub mod time_offset;
pub mod verification;
