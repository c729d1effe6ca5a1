//! IO-free navigation core of surgnav: calibration, registration, manual positioning and
//! guidance geometry (detection, pose, tracking and session state join it later).
//!
//! **Invariant:** this crate does no IO. It knows nothing of tokio, QUIC, gRPC, files, sockets
//! or the system clock; time, when needed, comes in as an argument. Every function is a pure
//! computation on its inputs, so the shells can drive it and tests can run it deterministically.
//!
//! Conventions: f64 throughout; lengths in mm; transforms named `a_from_b` (so
//! `a_from_b * point_in_b = point_in_a`); results are plain structs whose docs state frames and
//! units; refusals are `thiserror` enums with structured fields.
//!
//! Modules:
//! - [`geometry`]: finiteness checks, rotation angles, Markley quaternion average, rigid fit.
//! - [`calibration`]: pivot, spin, calibrator and marker-to-marker tool calibration.
//! - [`registration`]: landmark capture, paired-point registration, FLE/TRE prediction.
//! - [`manual`]: manual model positioning with undo/redo.
//! - [`session`]: what a navigation session keeps (calibrations, captures, registration) and
//!   its steps' progress, as plain data.
//! - [`guidance`]: trajectory and incision-line figures.
//! - [`plausible`]: physical bounds on what crosses a boundary (camera poses, intrinsics,
//!   marker edges, model extents), to catch a wrong unit.
//! - [`camera`], [`frame`], [`update`]: camera model, decoded frames and per-frame updates
//!   (owned by the tracking work); [`frame_intrinsics`], a frame's own intrinsics (autofocus)
//!   applied to those in force, within a bound.

pub mod calibration;
pub mod camera;
pub mod frame;
pub mod frame_intrinsics;
pub mod geometry;
pub mod guidance;
pub mod manual;
pub mod plausible;
pub mod registration;
pub mod session;
pub mod stream;
pub mod systematic;
#[cfg(test)]
mod test_noise;
pub mod tracking;
pub mod update;
