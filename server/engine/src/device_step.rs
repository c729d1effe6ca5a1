//! What every device step shares: one lifecycle and one trait the server drives them through.
//!
//! A device step measures something about one headset from its own frames (its camera's
//! intrinsics, its frame-to-pose time offset, a marker's print scale). Each runs the same
//! lifecycle:
//!
//! ```text
//! collecting ──► pending ──► accepted
//!     │             └──────► rejected
//!     ├──► failed    (what was missing; what was in force stays)
//!     └──► cancelled (also from pending)
//! ```
//!
//! Nothing changes what is in force before the operator accepts; accepting hands back an
//! [`Accepted`] value that the server puts in force and keeps (device record or session
//! record). A new step is one module implementing [`DeviceStep`]: the server feeds it frames,
//! body poses and ticks, and runs its transitions, without knowing what it measures.

use std::fmt;

use nalgebra::Isometry3;
use surgnav_core::camera::Intrinsics;
use surgnav_core::session::{
    CameraCalibrationStatus, CameraIntrinsicsRecord, PrintScaleEstimateRecord, PrintScaleStatus,
    StepPhase, TimeOffsetRecord, TimeOffsetStatus,
};
use surgnav_core::systematic::pose_stream::PoseStream;
use surgnav_vision::GrayImageView;

pub use crate::lifecycle::{Lifecycle, Transition, TransitionRefused};

/// Which step; a device runs at most one step of each kind at a time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum DeviceStepKind {
    CameraCalibration,
    TimeOffset,
    PrintScale,
}

impl DeviceStepKind {
    pub const ALL: [DeviceStepKind; 3] = [
        DeviceStepKind::CameraCalibration,
        DeviceStepKind::TimeOffset,
        DeviceStepKind::PrintScale,
    ];

    /// The step in words, as messages name it.
    pub fn name(self) -> &'static str {
        match self {
            DeviceStepKind::CameraCalibration => "camera calibration",
            DeviceStepKind::TimeOffset => "time-offset estimate",
            DeviceStepKind::PrintScale => "print-scale estimate",
        }
    }

    /// The prefix of its step ids (`camera-3`).
    pub fn id_prefix(self) -> &'static str {
        match self {
            DeviceStepKind::CameraCalibration => "camera",
            DeviceStepKind::TimeOffset => "offset",
            DeviceStepKind::PrintScale => "scale",
        }
    }
}

impl fmt::Display for DeviceStepKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// One frame of the device, as a step sees it: its grey image (made once per frame, whatever
/// steps run), the intrinsics in force for it, and its pose in the headset's world.
#[derive(Clone, Copy)]
pub struct DeviceFrame<'a> {
    pub camera_id: u32,
    pub sequence: u64,
    pub capture_time_ns: i64,
    pub image: &'a GrayImageView<'a>,
    pub intrinsics: &'a Intrinsics,
    pub hmd_from_camera: &'a Isometry3<f64>,
    /// Server time, ns.
    pub now_ns: i64,
}

/// One frame's raw, unambiguous body poses (camera frame) after tracking, with the device's
/// stream of stamped camera poses.
#[derive(Clone, Copy)]
pub struct DevicePoses<'a> {
    pub capture_time_ns: i64,
    pub camera_from_bodies: &'a [(String, Isometry3<f64>)],
    pub stream: &'a PoseStream,
    pub now_ns: i64,
}

/// What an accepted step puts in force.
#[derive(Debug, Clone, PartialEq)]
pub enum Accepted {
    /// Intrinsics for one camera's frames, kept in the device record.
    Intrinsics(Box<CameraIntrinsicsRecord>),
    /// A time offset re-stamping the device's frames, kept in the device record.
    TimeOffset(TimeOffsetRecord),
    /// A scale for every marker of a body, kept in the named session's record.
    PrintScale {
        session_id: String,
        estimate: PrintScaleEstimateRecord,
    },
}

/// A step's progress, as the operator sees it.
#[derive(Debug, Clone, PartialEq)]
pub enum DeviceStepStatus {
    CameraCalibration(Box<CameraCalibrationStatus>),
    TimeOffset(TimeOffsetStatus),
    PrintScale(PrintScaleStatus),
}

impl DeviceStepStatus {
    pub fn phase(&self) -> &StepPhase {
        match self {
            DeviceStepStatus::CameraCalibration(s) => &s.phase,
            DeviceStepStatus::TimeOffset(s) => &s.phase,
            DeviceStepStatus::PrintScale(s) => &s.phase,
        }
    }
}

/// Long, pure work a step hands to the server (a camera calibration over its views takes
/// seconds): the server runs it off the async threads and outside every lock, so neither the
/// headset's tracking nor a call on the device waits for it, and gives what it returns back
/// to the step with [`DeviceStep::complete_work`].
pub type StepWork = Box<dyn FnOnce() -> WorkDone + Send>;

/// What a [`StepWork`] returned, for the step that handed it out (which alone knows its type).
pub struct WorkDone(pub Box<dyn std::any::Any + Send>);

/// A device step: fed with the device's frames, body poses and the passing time, decided by
/// the operator. Every method is pure: the server holds the lock, the clock and the records.
pub trait DeviceStep: Send + fmt::Debug {
    fn kind(&self) -> DeviceStepKind;

    fn step_id(&self) -> &str;

    fn phase(&self) -> &StepPhase;

    fn is_collecting(&self) -> bool {
        *self.phase() == StepPhase::Collecting
    }

    /// Whether the step looks at the images of `camera_id` (the server makes the grey image
    /// only when some step does).
    fn wants_images(&self, _camera_id: u32) -> bool {
        false
    }

    /// Offers one frame; returns whether the status changed.
    fn offer_frame(&mut self, _frame: &DeviceFrame<'_>) -> bool {
        false
    }

    /// Offers one frame's tracked body poses; returns whether the status changed.
    fn offer_poses(&mut self, _poses: &DevicePoses<'_>) -> bool {
        false
    }

    /// Lets time pass (timeouts, durations); returns whether the status changed.
    fn tick(&mut self, _now_ns: i64, _stream: &PoseStream) -> bool {
        false
    }

    /// Ends collecting early and computes with what was collected.
    fn finish(&mut self, now_ns: i64) -> Result<(), TransitionRefused>;

    fn cancel(&mut self, now_ns: i64) -> Result<(), TransitionRefused>;

    fn reject(&mut self) -> Result<(), TransitionRefused>;

    /// Pending → accepted; what to put in force, stamped `now_unix_ms`.
    fn accept(&mut self, now_unix_ms: u64) -> Result<Accepted, TransitionRefused>;

    fn status(&self, now_ns: i64) -> DeviceStepStatus;

    /// Work the step waits for, taken once (see [`StepWork`]).
    fn take_work(&mut self) -> Option<StepWork> {
        None
    }

    /// The result of the step's work, at `now_ns`; returns whether the status changed. A
    /// step cancelled while its work ran drops the result.
    fn complete_work(&mut self, _done: WorkDone, _now_ns: i64) -> bool {
        false
    }

    /// Runs the step's work, if any, here and now (for callers with no other thread: tests,
    /// offline tools). Returns whether the status changed.
    fn run_work_inline(&mut self, now_ns: i64) -> bool {
        match self.take_work() {
            Some(work) => {
                let done = work();
                self.complete_work(done, now_ns)
            }
            None => false,
        }
    }
}
