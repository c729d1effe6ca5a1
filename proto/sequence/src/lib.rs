//! The frame-sequence folder (`FORMAT.md` beside this crate): a headset's frames as files,
//! each with the camera's pose and intrinsics at capture time, from the simulator or from a
//! real recording. [`records`] holds the line types and their conversions; [`read`] reads a
//! folder for the offline tracker and the headset's replay source. The simulator writes it
//! (`surgnav_sim::format::write_sequence`).
//!
//! A file format, not the simulator: the thin headset client replays sequences with this crate
//! alone, without linking the simulator's renderer or OpenCV.

pub mod gray;
pub mod read;
pub mod records;

pub use gray::gray_pixels;
pub use read::{RecordedFrame, SequenceError, load_camera_frame, load_gray, read_frames};
