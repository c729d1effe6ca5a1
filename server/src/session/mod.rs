//! Navigation sessions: what the operator and the wearers establish
//! (tool calibrations, landmark captures, the registration), shared by every
//! headset of a session and kept across restarts.
//!
//! - [`state`]: the pure session state machine, fed with raw measurements
//!   (`surgnav_engine::session`; the device steps are the engine's too).
//! - [`store`]: session files, written atomically.
//! - [`hub`]: the shell: sessions behind locks, the per-headset processor
//!   that feeds them, watchers, persistence, headset commands.

pub mod audit;
pub mod case;
mod device_calls;
pub mod device_hub;
pub mod hub;
pub mod proposals;
pub mod store;
pub mod wire;

pub use surgnav_engine::session as state;
pub use surgnav_engine::{device_step, device_steps, print_scale_step};

pub use hub::{SessionHub, SessionProcessor};
pub use state::{NavigationSession, SessionConfig, SessionError};
