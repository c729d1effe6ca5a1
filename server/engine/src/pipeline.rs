//! The per-frame pipeline, shared by the live server and the offline
//! tracker (`surgnav-server track`): pixels → markers and body poses
//! (`surgnav-vision`) → tracking state per body (`surgnav-core`) → tool tips
//! and the registered model → one `TrackingUpdate` in the headset's world.
//!
//! No IO: frames come in decoded from the wire, results go out as values.

use std::time::Instant;

use crate::tip::body_from_tip;
use nalgebra::Isometry3;
use surgnav_config::{Application, Shaft, Tip, TrackingPolicy};
use surgnav_core::camera::Intrinsics;
use surgnav_core::frame::{CameraFrame, ImageEncoding, PixelFormat};
use surgnav_core::plausible::UnitsWatch;
use surgnav_core::tracking::one_euro::OneEuroPoseFilter;
use surgnav_core::tracking::state::{BodyTrack, ExtendedTrackingPolicy};
use surgnav_core::update::{
    BodyUpdate, CameraWorldPose, StageTimings, ToolUpdate, TrackingState, TrackingUpdate,
};
use surgnav_vision::{FrameResult, GrayImageView, Tracker, TrackerOptions};

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error("cannot set up marker tracking: {0}")]
    Setup(#[from] surgnav_vision::TrackerError),
    #[error("frame {sequence}: cannot decode the image: {source}")]
    Decode {
        sequence: u64,
        source: surgnav_vision::ImageError,
    },
    #[error("frame {sequence}: {source}")]
    Frame {
        sequence: u64,
        source: surgnav_vision::FrameError,
    },
    #[error("unknown tool `{0}`")]
    UnknownTool(String),
    #[error("frame {sequence}: hmd_from_camera refused: {source}")]
    Implausible {
        sequence: u64,
        source: surgnav_core::plausible::Implausible,
    },
}

/// A tool's tip on its body, once known (by design or by calibration).
#[derive(Debug, Clone)]
struct ToolTip {
    tool_id: String,
    body_id: String,
    /// Tip frame: origin at the tip, +z along the shaft towards the handle.
    /// With the shaft unknown the tip frame keeps the body's axes.
    body_from_tip: Option<Isometry3<f64>>,
    /// The tip by design, restored when a session's calibration is withdrawn.
    design: Option<Isometry3<f64>>,
}

/// What one frame produced: the update the headset receives, and the raw
/// measurements (corners, covariances) for calibration and recording.
#[derive(Debug, Clone)]
pub struct PipelineOutput {
    pub update: TrackingUpdate,
    pub measurements: FrameResult,
}

pub struct Pipeline {
    tracker: Tracker,
    /// What the tracker was built from (models left out), to rebuild it with corrected marker
    /// edges, and the print scale per marker it was built with.
    tracking: Application,
    options: TrackerOptions,
    marker_scale: std::collections::BTreeMap<String, f64>,
    bodies: Vec<(String, BodyTrack)>,
    /// Display smoothing per body (same order as `bodies`), when enabled.
    /// It changes what the headset draws only: `PipelineOutput::measurements`
    /// stay raw for calibration and registration.
    smoothing: Option<Vec<OneEuroPoseFilter>>,
    tools: Vec<ToolTip>,
    /// The patient reference body and `reference_from_image`, once registered.
    registration: Option<(String, Isometry3<f64>)>,
    /// Whether the headset's camera poses are in millimetres (a stream in metres would draw
    /// every world pose off by a thousand, so its frames are refused).
    units: UnitsWatch,
}

fn policy(tracking: &TrackingPolicy) -> ExtendedTrackingPolicy {
    match *tracking {
        TrackingPolicy::Hold => ExtendedTrackingPolicy::Hold,
        TrackingPolicy::HoldFor { duration_s } => ExtendedTrackingPolicy::HoldFor { duration_s },
        TrackingPolicy::Drop => ExtendedTrackingPolicy::Drop,
    }
}

impl Pipeline {
    pub fn new(application: &Application, options: TrackerOptions) -> Result<Self, PipelineError> {
        let tracker = Tracker::new(application, options.clone())?;
        let bodies = application
            .bodies
            .iter()
            .map(|b| (b.name.clone(), BodyTrack::new(policy(&b.tracking))))
            .collect();
        let tools = application
            .tools
            .iter()
            .map(|t| {
                let shaft = match &t.shaft {
                    Shaft::Design { direction_in_body } => Some(direction_in_body),
                    _ => None,
                };
                let design = match &t.tip {
                    Tip::Design { tip_in_body_mm } => {
                        Some(body_from_tip(tip_in_body_mm.coords, shaft))
                    }
                    Tip::Calibrate(_) => None,
                };
                ToolTip {
                    tool_id: t.name.clone(),
                    body_id: t.body.clone(),
                    body_from_tip: design,
                    design,
                }
            })
            .collect();
        Ok(Self {
            tracker,
            tracking: Application {
                models: Vec::new(),
                ..application.clone()
            },
            options,
            marker_scale: std::collections::BTreeMap::new(),
            bodies,
            smoothing: None,
            tools,
            registration: None,
            units: UnitsWatch::new(),
        })
    }

    /// Smooths the poses the headset draws with a One Euro filter per body
    /// (default parameters of `surgnav_core::tracking::one_euro`).
    pub fn with_display_smoothing(mut self) -> Self {
        self.smoothing = Some(vec![OneEuroPoseFilter::default(); self.bodies.len()]);
        self
    }

    /// Installs a tool's calibrated tip frame (e.g. from a pivot calibration).
    pub fn set_tool_tip(
        &mut self,
        tool_id: &str,
        body_from_tip: Isometry3<f64>,
    ) -> Result<(), PipelineError> {
        let tool = self
            .tools
            .iter_mut()
            .find(|t| t.tool_id == tool_id)
            .ok_or_else(|| PipelineError::UnknownTool(tool_id.to_owned()))?;
        tool.body_from_tip = Some(body_from_tip);
        Ok(())
    }

    /// Installs the registration, held relative to the patient reference body.
    pub fn set_registration(&mut self, reference_body: &str, reference_from_image: Isometry3<f64>) {
        self.registration = Some((reference_body.to_owned(), reference_from_image));
    }

    /// Applies what a session established: each tool's tip (a tool the
    /// session has none for falls back to its design tip) and the
    /// registration (none: the model is not placed).
    pub fn apply_navigation(&mut self, navigation: &crate::session::Navigation) {
        for tool in &mut self.tools {
            tool.body_from_tip = navigation
                .body_from_tip
                .get(&tool.tool_id)
                .copied()
                .or(tool.design);
        }
        self.registration = navigation.registration.clone();
        if navigation.marker_scale != self.marker_scale {
            if let Err(e) = self.set_marker_scale(&navigation.marker_scale) {
                tracing::error!("print-scale corrections not applied: {e}");
            }
        }
    }

    /// Tracks each marker with its configured edge times `scale` (print-scale correction; a
    /// marker not named keeps its configured edge). Rebuilds the tracker; the bodies' tracking
    /// state stays.
    pub fn set_marker_scale(
        &mut self,
        marker_scale: &std::collections::BTreeMap<String, f64>,
    ) -> Result<(), PipelineError> {
        let mut scaled = self.tracking.clone();
        let scale = |m: &mut surgnav_config::Marker| {
            if let Some(s) = marker_scale.get(&m.name) {
                m.edge_mm *= s;
            }
        };
        scaled.markers.iter_mut().for_each(scale);
        for body in &mut scaled.bodies {
            body.markers.iter_mut().for_each(|b| scale(&mut b.marker));
        }
        self.tracker = Tracker::new(&scaled, self.options.clone())?;
        self.marker_scale = marker_scale.clone();
        Ok(())
    }

    /// Runs one frame. `intrinsics` are the ones that apply to this frame
    /// (the device's, or the frame's override).
    pub fn process(
        &mut self,
        frame: &CameraFrame,
        intrinsics: &Intrinsics,
    ) -> Result<PipelineOutput, PipelineError> {
        let start = Instant::now();
        let sequence = frame.sequence;
        // A frame without a world pose is detected in the camera alone: nothing measured
        // from it is placed in the world, and every body ages as unseen.
        let hmd_from_camera = frame.known_hmd_from_camera();
        if let Some(hmd_from_camera) = hmd_from_camera {
            self.units
                .observe(frame.capture_time_ns, hmd_from_camera)
                .map_err(|source| PipelineError::Implausible { sequence, source })?;
        }
        let image = &frame.image;
        // Grey raw frames are read in place; anything else is converted.
        let converted;
        let view = if let (PixelFormat::Gray8, ImageEncoding::Raw { stride_bytes }) =
            (image.format(), image.encoding())
        {
            GrayImageView::new(
                image.width_px(),
                image.height_px(),
                stride_bytes as usize,
                image.data(),
            )
        } else {
            match surgnav_vision::to_gray(image) {
                Ok(gray) => {
                    converted = gray;
                    Ok(converted.view())
                }
                Err(e) => Err(e),
            }
        }
        .map_err(|source| PipelineError::Decode { sequence, source })?;
        let decode_us = elapsed_us(start);

        let measurements = self
            .tracker
            .process(&view, intrinsics, frame.capture_time_ns, hmd_from_camera)
            .map_err(|source| PipelineError::Frame { sequence, source })?;

        let track_start = Instant::now();
        let mut smoothing = self.smoothing.as_mut().map(|filters| filters.iter_mut());
        let bodies: Vec<BodyUpdate> = self
            .bodies
            .iter_mut()
            .map(|(name, track)| {
                // `hmd_from_body` is `None` for every body of a frame without a world pose.
                let observed = measurements
                    .bodies
                    .iter()
                    .find(|m| &m.body == name)
                    .and_then(|m| m.hmd_from_body.map(|pose| (pose, m.quality)));
                let estimate = track.advance(frame.capture_time_ns, observed);
                let mut hmd_from_body = estimate.hmd_from_body;
                if let Some(filter) = smoothing.as_mut().and_then(Iterator::next) {
                    match (estimate.state, hmd_from_body) {
                        (TrackingState::Tracked, Some(pose)) => {
                            hmd_from_body = Some(filter.filter(frame.capture_time_ns, pose));
                        }
                        // A held or lost pose is not a new sample.
                        (TrackingState::Lost { .. }, _) => filter.reset(),
                        _ => {}
                    }
                }
                BodyUpdate {
                    body_id: name.clone(),
                    state: estimate.state,
                    hmd_from_body,
                    quality: estimate.quality,
                }
            })
            .collect();
        let body = |id: &str| bodies.iter().find(|b| b.body_id == id);
        let tools = self
            .tools
            .iter()
            .map(|tool| {
                let carrier = body(&tool.body_id);
                let state = carrier.map_or(
                    TrackingState::Lost {
                        age_s: f64::INFINITY,
                    },
                    |b| b.state,
                );
                let hmd_from_tip = carrier
                    .and_then(|b| b.hmd_from_body)
                    .zip(tool.body_from_tip)
                    .map(|(hmd_from_body, body_from_tip)| hmd_from_body * body_from_tip);
                ToolUpdate {
                    tool_id: tool.tool_id.clone(),
                    body_id: tool.body_id.clone(),
                    state,
                    hmd_from_tip,
                }
            })
            .collect();
        let hmd_from_image =
            self.registration
                .as_ref()
                .and_then(|(reference, reference_from_image)| {
                    body(reference)
                        .and_then(|b| b.hmd_from_body)
                        .map(|hmd_from_reference| hmd_from_reference * reference_from_image)
                });
        let timings = StageTimings {
            decode_us,
            detect_us: measurements.timings.detect_us + measurements.timings.refine_us,
            pose_us: measurements.timings.pose_us,
            track_us: elapsed_us(track_start),
            total_us: elapsed_us(start),
        };
        Ok(PipelineOutput {
            update: TrackingUpdate {
                frame_sequence: sequence,
                capture_time_ns: frame.capture_time_ns,
                bodies,
                tools,
                hmd_from_image,
                timings,
                frames_dropped: 0,
                server_receive_ns: 0,
                server_send_ns: 0,
                camera_world_pose: match hmd_from_camera {
                    Some(_) => CameraWorldPose::Known,
                    None => CameraWorldPose::Lost {
                        bodies_seen: measurements.bodies.iter().map(|m| m.body.clone()).collect(),
                    },
                },
            },
            measurements,
        })
    }
}

fn elapsed_us(since: Instant) -> u64 {
    u64::try_from(since.elapsed().as_micros()).unwrap_or(u64::MAX)
}
