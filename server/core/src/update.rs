//! What the server answers for one frame: each body's and tool's state and
//! pose in the headset's world (mm), and the registered model's pose.

use nalgebra::Isometry3;
use serde::Serialize;

/// Tracking state of a rigid body in one update.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum TrackingState {
    /// Seen in the frame the update answers.
    Tracked,
    /// Not seen; the last world pose is held, seen `age_s` seconds ago.
    Extended { age_s: f64 },
    /// Not seen, no pose held; last seen `age_s` seconds ago (infinite if never).
    Lost { age_s: f64 },
}

#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct PoseQuality {
    pub reprojection_rms_px: f64,
    pub position_sigma_mm: f64,
    pub rotation_sigma_deg: f64,
    pub markers_used: u32,
    pub corners_used: u32,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BodyUpdate {
    pub body_id: String,
    pub state: TrackingState,
    /// `None` exactly when the state is lost.
    pub hmd_from_body: Option<Isometry3<f64>>,
    pub quality: PoseQuality,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ToolUpdate {
    pub tool_id: String,
    pub body_id: String,
    pub state: TrackingState,
    /// Tip frame: origin at the tip, +z along the shaft towards the handle.
    pub hmd_from_tip: Option<Isometry3<f64>>,
}

/// Server time per pipeline stage, microseconds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct StageTimings {
    pub decode_us: u64,
    pub detect_us: u64,
    pub pose_us: u64,
    pub track_us: u64,
    pub total_us: u64,
}

/// Whether the answered frame had its camera's pose in the headset's world.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize)]
pub enum CameraWorldPose {
    /// It had: the bodies seen in it were placed in the world.
    #[default]
    Known,
    /// The headset had lost its world tracking: the frame's markers were detected (these
    /// bodies seen in the camera), but no world pose was measured from it and every body's
    /// state aged as if unseen; no capture or calibration used it.
    Lost { bodies_seen: Vec<String> },
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrackingUpdate {
    pub frame_sequence: u64,
    pub capture_time_ns: i64,
    pub bodies: Vec<BodyUpdate>,
    pub tools: Vec<ToolUpdate>,
    pub hmd_from_image: Option<Isometry3<f64>>,
    pub timings: StageTimings,
    pub frames_dropped: u64,
    pub server_receive_ns: i64,
    pub server_send_ns: i64,
    pub camera_world_pose: CameraWorldPose,
}
