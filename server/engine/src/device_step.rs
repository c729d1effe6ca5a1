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
    CameraCalibrationStatus, CameraIntrinsicsRecord, DevicePhase, PrintScaleEstimateRecord,
    PrintScaleStatus, TimeOffsetRecord, TimeOffsetStatus,
};
use surgnav_core::systematic::pose_stream::PoseStream;
use surgnav_vision::GrayImageView;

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

/// A lifecycle transition the operator asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transition {
    /// End collecting early and compute with what was collected.
    Finish,
    Cancel,
    Accept,
    Reject,
}

/// A transition the step's phase does not allow.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}", refusal_text(self))]
pub struct TransitionRefused {
    pub kind: DeviceStepKind,
    pub step_id: String,
    pub phase: DevicePhase,
    pub transition: Transition,
}

fn refusal_text(r: &TransitionRefused) -> String {
    let head = format!("{} {} is", r.kind, r.step_id);
    let phase = r.phase.name();
    match r.transition {
        Transition::Finish if r.phase == DevicePhase::Collecting => {
            format!("{head} collecting: it ends by itself and cannot be finished early")
        }
        Transition::Finish => format!("{head} {phase}, not collecting"),
        Transition::Cancel => format!("{head} already {phase}"),
        Transition::Accept => match &r.phase {
            DevicePhase::Failed(why) => format!("{head} {phase}: nothing to accept ({why})"),
            _ => format!("{head} {phase}: nothing to accept"),
        },
        Transition::Reject => format!("{head} {phase}: nothing to reject"),
    }
}

/// A step's identity, phase and result, with the transitions every step shares.
#[derive(Debug, Clone)]
pub struct Lifecycle<R> {
    kind: DeviceStepKind,
    step_id: String,
    phase: DevicePhase,
    result: Option<R>,
}

impl<R: Clone> Lifecycle<R> {
    /// A step that starts collecting.
    pub fn new(kind: DeviceStepKind, step_id: String) -> Self {
        Self {
            kind,
            step_id,
            phase: DevicePhase::Collecting,
            result: None,
        }
    }

    pub fn kind(&self) -> DeviceStepKind {
        self.kind
    }

    pub fn step_id(&self) -> &str {
        &self.step_id
    }

    pub fn phase(&self) -> &DevicePhase {
        &self.phase
    }

    pub fn is_collecting(&self) -> bool {
        self.phase == DevicePhase::Collecting
    }

    /// The computed result (pending, or accepted).
    pub fn result(&self) -> Option<&R> {
        self.result.as_ref()
    }

    fn refuse(&self, transition: Transition) -> TransitionRefused {
        TransitionRefused {
            kind: self.kind,
            step_id: self.step_id.clone(),
            phase: self.phase.clone(),
            transition,
        }
    }

    /// Collecting ended with a result for the operator to decide on.
    pub fn complete(&mut self, result: R) {
        self.result = Some(result);
        self.phase = DevicePhase::Pending;
    }

    /// Collecting ended without a result; `reason` says what was missing.
    pub fn fail(&mut self, reason: String) {
        self.phase = DevicePhase::Failed(reason);
    }

    /// Checks that the step may be finished early (it is collecting).
    pub fn check_finish(&self) -> Result<(), TransitionRefused> {
        if self.is_collecting() {
            Ok(())
        } else {
            Err(self.refuse(Transition::Finish))
        }
    }

    /// A refusal to finish early, for steps that end only by themselves.
    pub fn refuse_finish(&self) -> TransitionRefused {
        self.refuse(Transition::Finish)
    }

    /// Collecting or pending → cancelled.
    pub fn cancel(&mut self) -> Result<(), TransitionRefused> {
        if !self.phase.is_open() {
            return Err(self.refuse(Transition::Cancel));
        }
        self.phase = DevicePhase::Cancelled;
        Ok(())
    }

    /// Pending → accepted: the result, for the caller to put in force.
    pub fn accept(&mut self) -> Result<&mut R, TransitionRefused> {
        if self.phase != DevicePhase::Pending || self.result.is_none() {
            return Err(self.refuse(Transition::Accept));
        }
        self.phase = DevicePhase::Accepted;
        self.result
            .as_mut()
            .ok_or_else(|| unreachable_refusal(self.kind, &self.step_id))
    }

    /// Pending → rejected: the result is dropped from consideration.
    pub fn reject(&mut self) -> Result<(), TransitionRefused> {
        if self.phase != DevicePhase::Pending {
            return Err(self.refuse(Transition::Reject));
        }
        self.phase = DevicePhase::Rejected;
        Ok(())
    }
}

fn unreachable_refusal(kind: DeviceStepKind, step_id: &str) -> TransitionRefused {
    TransitionRefused {
        kind,
        step_id: step_id.to_owned(),
        phase: DevicePhase::Pending,
        transition: Transition::Accept,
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
    pub fn phase(&self) -> &DevicePhase {
        match self {
            DeviceStepStatus::CameraCalibration(s) => &s.phase,
            DeviceStepStatus::TimeOffset(s) => &s.phase,
            DeviceStepStatus::PrintScale(s) => &s.phase,
        }
    }
}

/// A device step: fed with the device's frames, body poses and the passing time, decided by
/// the operator. Every method is pure: the server holds the lock, the clock and the records.
pub trait DeviceStep: Send + fmt::Debug {
    fn kind(&self) -> DeviceStepKind;

    fn step_id(&self) -> &str;

    fn phase(&self) -> &DevicePhase;

    fn is_collecting(&self) -> bool {
        *self.phase() == DevicePhase::Collecting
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
}

#[cfg(test)]
mod tests {
    use super::*;

    fn life() -> Lifecycle<u32> {
        Lifecycle::new(DeviceStepKind::TimeOffset, "offset-1".to_owned())
    }

    #[test]
    fn a_pending_result_is_accepted_once() {
        let mut l = life();
        l.complete(7);
        assert_eq!(*l.accept().unwrap(), 7);
        assert_eq!(*l.phase(), DevicePhase::Accepted);
        let again = l.accept().unwrap_err();
        assert_eq!(again.transition, Transition::Accept);
        assert_eq!(
            again.to_string(),
            "time-offset estimate offset-1 is accepted: nothing to accept"
        );
    }

    #[test]
    fn nothing_is_accepted_or_rejected_while_collecting() {
        let mut l = life();
        assert!(l.accept().is_err());
        assert!(l.reject().is_err());
        assert!(l.is_collecting());
        l.check_finish().unwrap();
    }

    #[test]
    fn a_failed_step_says_why_it_has_nothing_to_accept() {
        let mut l = life();
        l.fail("body not tracked".to_owned());
        assert_eq!(
            l.accept().unwrap_err().to_string(),
            "time-offset estimate offset-1 is failed: nothing to accept (body not tracked)"
        );
        assert!(l.cancel().is_err(), "a failed step is not open");
        assert!(l.check_finish().is_err());
    }

    #[test]
    fn a_pending_result_may_be_cancelled_or_rejected_but_not_both() {
        let mut l = life();
        l.complete(1);
        l.reject().unwrap();
        assert!(l.cancel().is_err());
        let mut l = life();
        l.complete(1);
        l.cancel().unwrap();
        assert_eq!(*l.phase(), DevicePhase::Cancelled);
        assert!(l.reject().is_err());
    }
}
