//! Navigation sessions: what the operator and the wearers establish
//! (tool calibrations, landmark captures, the registration), shared by every
//! headset of a session and kept across restarts.
//!
//! - [`state`]: the pure session state machine, fed with raw measurements.
//! - [`store`]: session files, written atomically.
//! - [`hub`]: the shell: sessions behind locks, the per-headset processor
//!   that feeds them, watchers, persistence, headset commands.

mod commands;
pub mod hub;
pub mod state;
pub mod store;

pub use hub::{SessionHub, SessionProcessor};
pub use state::{NavigationSession, SessionConfig, SessionError};
