//! Marker detection (ArUco via OpenCV, AprilTag 3) and pose estimation (IPPE, refinement).
//!
//! Pure per-frame measurement: grey pixels, intrinsics and a time in, each configured rigid
//! body's `camera_from_body` with its corners and quality figures out. **Invariant:** no file,
//! socket or clock is read here (time arrives as an argument; `Instant` only times stages).
//!
//! - [`image`]: checked grey views; conversion of [`surgnav_core::frame::FrameImage`] to grey.
//! - [`detect`]: OpenCV ArUco and AprilTag 3 detectors behind one interface, configured ids only.
//! - [`refine`]: sub-pixel corners by edge fitting; [`lens`]: the distortion model it fits through.
//! - [`pose`]: IPPE-square candidates, Levenberg–Marquardt body pose, covariance.
//! - [`camera_calibration`]: the live ChArUco step; [`image_calibration`]: calibration from
//!   still images of a chessboard or ChArUco board, with per-view errors, poses and coverage.
//! - [`tracker`]: the per-frame pipeline with search regions and ambiguity resolution.

pub mod camera_calibration;
pub mod detect;
pub mod diamond;
pub mod image;
pub mod image_calibration;
pub mod lens;
pub mod pose;
pub mod refine;
pub mod tracker;

pub use detect::{DetectorBackend, DetectorOptions, MarkerDetector, OpenCvTuning, RawDetection};
pub use image::{GrayImage, GrayImageView, ImageError, PixelRect, to_gray};
pub use refine::CornerRefinement;
pub use tracker::{
    Ambiguity, BodyMeasurement, FrameError, FrameResult, MarkerMeasurement, Search, Tracker,
    TrackerError, TrackerOptions, VisionTimings,
};

#[cfg(test)]
mod tests {
    /// The server runs one tracker per headset on its blocking pool.
    #[test]
    fn a_tracker_can_move_to_another_thread() {
        fn assert_send<T: Send>() {}
        assert_send::<crate::Tracker>();
    }
}
