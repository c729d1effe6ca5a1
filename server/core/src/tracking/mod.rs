//! Tracking state of rigid bodies over time, in headset-world coordinates.
//!
//! - [`state`]: tracked / extended / lost per body, from per-frame
//!   observations and the body's extended-tracking policy.
//! - [`one_euro`]: optional display smoothing of poses (One Euro filter).
//!   It is applied to what the headset draws only; calibration and
//!   registration always consume the raw observations.

pub mod one_euro;
pub mod state;
