//! The published framework's experiments on the synthetic headset camera.

pub mod systematic;
