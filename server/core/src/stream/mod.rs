//! Pure logic of headset streaming, driven by the QUIC shells of the server and the headset:
//! which frame to process next (latest wins), the clock offset between headset and server,
//! which peers to take before their Hello, whether a capture time can be true, per-headset
//! latency statistics, limits, and which session a joining headset lands in.
//!
//! **Invariant:** nothing here knows QUIC, sockets or the system clock; every
//! time is an argument in nanoseconds.

pub mod admission;
pub mod capture_clock;
pub mod clock;
pub mod latest;
pub mod limits;
pub mod sessions;
pub mod stats;
