//! The navigation engine: everything the server decides, as pure state fed with `(now, input)`.
//!
//! - [`pipeline`]: one headset's frames → markers and body poses (`surgnav-vision`) → tracking
//!   state per body → tool tips and the registered model → a `TrackingUpdate` in its world.
//! - [`session`]: one navigation session's state machine: calibrations, landmark captures,
//!   registration, nudges and verifications, fed with each headset's raw measurements.
//! - [`device_steps`], [`print_scale_step`]: a device's own calibration steps (camera
//!   intrinsics, frame-to-pose time offset, marker print scale).
//!
//! **Invariant:** no IO. No socket, async runtime, file, wire format or system clock: time
//! comes in as an argument (the pipeline reads a monotonic clock only to report stage times,
//! which never steer a result). The server wraps the engine in transports, locks, watchers
//! and persistence; the evaluation and the tests drive it directly.

#[cfg(any(test, feature = "test-support"))]
pub mod calibration_views;
pub mod device_step;
pub mod device_steps;
pub mod error;
pub mod lifecycle;
pub mod pipeline;
pub mod print_scale_step;
pub mod session;
pub mod tip;
