//! Systematic headset errors (intrinsics, frame-to-pose time offset, marker
//! print scale) measured with and without each remedy.
