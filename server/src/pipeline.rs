//! The frame pipeline at the stream server's seam: [`surgnav_engine::pipeline::Pipeline`] as
//! a [`FrameProcessor`], one per headset.

use surgnav_config::Application;
use surgnav_core::camera::Intrinsics;
use surgnav_core::frame::CameraFrame;
use surgnav_core::update::TrackingUpdate;
use surgnav_vision::TrackerOptions;

pub use surgnav_engine::pipeline::*;

use crate::stream::{FrameError, FrameProcessor};

impl FrameProcessor for Pipeline {
    fn process(
        &mut self,
        frame: CameraFrame,
        intrinsics: &Intrinsics,
    ) -> Result<TrackingUpdate, FrameError> {
        // A frame's own intrinsics, bounded as the session's processor bounds them.
        let intrinsics = match &frame.intrinsics_override {
            Some(reported) => surgnav_core::frame_intrinsics::frame_intrinsics(
                intrinsics,
                intrinsics,
                reported,
                &surgnav_core::frame_intrinsics::DEFAULT_DRIFT_BOUND,
            )
            .map_err(|e| FrameError {
                sequence: frame.sequence,
                message: e.to_string(),
            })?,
            None => *intrinsics,
        };
        Pipeline::process(self, &frame, &intrinsics)
            .map(|output| output.update)
            .map_err(|e| FrameError {
                sequence: frame.sequence,
                message: e.to_string(),
            })
    }
}

/// Answers every frame with the reason the pipeline could not be built, so
/// a headset learns why it gets no tracking (the server checks at start-up
/// that it can be built, so this is for the unexpected).
struct Unavailable(String);

impl FrameProcessor for Unavailable {
    fn process(
        &mut self,
        frame: CameraFrame,
        _intrinsics: &Intrinsics,
    ) -> Result<TrackingUpdate, FrameError> {
        Err(FrameError {
            sequence: frame.sequence,
            message: self.0.clone(),
        })
    }
}

/// One pipeline per headset: each headset's world, and so its tracking
/// state, is its own.
pub fn processor_for(
    application: &Application,
    options: &TrackerOptions,
    display_smoothing: bool,
) -> Box<dyn FrameProcessor> {
    match Pipeline::new(application, options.clone()) {
        Ok(pipeline) if display_smoothing => Box::new(pipeline.with_display_smoothing()),
        Ok(pipeline) => Box::new(pipeline),
        Err(e) => Box::new(Unavailable(e.to_string())),
    }
}
