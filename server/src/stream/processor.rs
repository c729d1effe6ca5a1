//! The seam between the transport shell and the frame pipeline.
//!
//! The shell runs one [`FrameProcessor`] per headset on tokio's blocking
//! pool, one frame at a time, so the async shell never blocks on detection
//! and a slow headset's pipeline never delays another's. The real pipeline
//! (surgnav-vision: decode, detection, pose, tracking) plugs in here through
//! a [`ProcessorFactory`].

use surgnav_core::camera::Intrinsics;
use surgnav_core::frame::CameraFrame;
use surgnav_core::update::{StageTimings, TrackingUpdate};

/// Turns one headset's frames into updates in that headset's world.
///
/// Called with the headset's newest frame only (latest wins) and the
/// intrinsics its camera announced in the Hello (the frame's override for a
/// camera the Hello did not announce); a frame that reports its own
/// intrinsics carries them in `intrinsics_override`. `Err` answers the frame
/// with an error report; the headset's stream goes on.
pub trait FrameProcessor: Send + 'static {
    fn process(
        &mut self,
        frame: CameraFrame,
        intrinsics: &Intrinsics,
    ) -> Result<TrackingUpdate, FrameError>;
}

/// Why a frame could not be processed, for the headset to print.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("frame {sequence}: {message}")]
pub struct FrameError {
    pub sequence: u64,
    pub message: String,
}

/// Makes the processor of each headset that joins (a headset's pipeline
/// holds its own tracking state: its world is its own).
pub trait ProcessorFactory: Send + Sync + 'static {
    fn create(&self, device_id: &str) -> Box<dyn FrameProcessor>;

    /// The processor of a headset that joined `session_id`. By default the
    /// session does not matter.
    fn create_in_session(&self, device_id: &str, _session_id: &str) -> Box<dyn FrameProcessor> {
        self.create(device_id)
    }

    /// Sees every decoded frame of a headset as it arrives, before latest wins drops any (the
    /// session hub keeps each device's stream of stamped camera poses from it). Must be
    /// quick: it runs on the frame's receiving task. By default nothing.
    fn frame_received(&self, _device_id: &str, _frame: &CameraFrame) {}

    /// Sees every head pose a headset sends (the recorder keeps them). Must be quick: it runs
    /// on the datagram's receiving task. By default nothing.
    fn head_pose_received(&self, _device_id: &str, _pose: &surgnav_core::frame::HeadPose) {}

    /// The device records this factory keeps, if any: the stream server notes joins in them
    /// when its config names none, so a device resumes across restarts.
    fn devices(&self) -> Option<crate::devices::DeviceRegistry> {
        None
    }

    /// The clock this factory's processors read, if it has one: the stream server then stamps
    /// on it too, so a process has one time base. By default none.
    fn clock(&self) -> Option<surgnav_proto::clock::UnixClock> {
        None
    }
}

/// Answers a headset's commands (calibrations, captures, registration).
/// Runs off the connection's tasks: a slow command never delays frames.
pub trait CommandHandler: Send + Sync + 'static {
    fn handle(
        &self,
        device_id: &str,
        session_id: &str,
        command: surgnav_proto::v1::HeadsetCommand,
    ) -> std::pin::Pin<Box<dyn std::future::Future<Output = surgnav_proto::v1::CommandResult> + Send>>;

    /// The notices every headset of `session_id` is to be given as they happen (a failed
    /// verification), subscribed when the headset joins. By default none.
    fn notices(
        &self,
        _session_id: &str,
    ) -> Option<tokio::sync::broadcast::Receiver<surgnav_core::session::SessionNotice>> {
        None
    }

    /// What a headset of `session_id` is told as it joins, before the notices that follow (the
    /// standing state: the server's alarms, the accepted point lists). By default nothing.
    fn standing_notices(&self, _session_id: &str) -> Vec<surgnav_core::session::SessionNotice> {
        Vec::new()
    }
}

impl<F> ProcessorFactory for F
where
    F: Fn(&str) -> Box<dyn FrameProcessor> + Send + Sync + 'static,
{
    fn create(&self, device_id: &str) -> Box<dyn FrameProcessor> {
        self(device_id)
    }
}

/// Answers each frame with an update that has no bodies and no tools
/// (nothing looks, so nothing is detected): for measuring the transport
/// alone, as the streaming latency benchmark does. The server binary runs
/// `crate::pipeline::Pipeline` at this seam.
#[derive(Debug, Default, Clone, Copy)]
pub struct NoPipeline;

impl FrameProcessor for NoPipeline {
    fn process(
        &mut self,
        frame: CameraFrame,
        _intrinsics: &Intrinsics,
    ) -> Result<TrackingUpdate, FrameError> {
        Ok(TrackingUpdate {
            frame_sequence: frame.sequence,
            capture_time_ns: frame.capture_time_ns,
            bodies: Vec::new(),
            tools: Vec::new(),
            hmd_from_image: None,
            timings: StageTimings::default(),
            frames_dropped: 0,
            server_receive_ns: 0,
            server_send_ns: 0,
            camera_world_pose: Default::default(),
        })
    }
}
