//! A device's own calibration steps, as pure state fed with `(now, frame data)`: the headset
//! camera calibration (ChArUco views from its live frames, `surgnav-vision`'s collector and
//! OpenCV's calibration) and the frame-to-pose time offset (a static body's poses against the
//! device's stream of stamped camera poses, `surgnav-core::systematic`). Neither changes
//! what is in force: a finished step holds a pending result the operator accepts (then the
//! hub writes it into the device record) or rejects.
//!
//! A step ends by itself: the camera calibration as soon as the collector is ready (then it
//! calibrates; a refusal, such as a high reprojection error from a bowed or foreign board,
//! fails it), or at its duration with what is still missing. The calibration itself (seconds
//! of OpenCV) is handed to the server as [`StepWork`]: the step stops collecting and stays
//! collecting in phase until the result comes back; the time offset once its frames
//! span the duration in the headset's own capture time (so a replayed or simulated stream
//! finishes the same at any speed), or when no frame came for a while.

use std::collections::VecDeque;

use crate::device_step::{
    Accepted, DeviceFrame, DevicePoses, DeviceStep, DeviceStepKind, DeviceStepStatus, Lifecycle,
    StepWork, TransitionRefused, WorkDone,
};

use surgnav_config::MarkerFamily;
use surgnav_core::camera::Intrinsics;
use surgnav_core::session::{
    CameraCalibrationStatus, CameraIntrinsicsRecord, FailureCause, IntrinsicsMethod, RefusedView,
    StepFailure, StepPhase, TimeOffsetRecord, TimeOffsetStatus,
};
use surgnav_core::systematic::pose_stream::PoseStream;
use surgnav_core::systematic::time_offset::{
    StaticBodySample, TimeOffsetConfig, estimate_time_offset,
};
use surgnav_vision::GrayImageView;
use surgnav_vision::camera_calibration::{
    CameraCalibration, CameraCalibrationError, CharucoBoardConfig, CharucoDetector,
    CollectorConfig, Tilt, ViewCollector,
};

/// Refusals kept for the operator to see.
const RECENT_REFUSALS: usize = 8;

/// The board used when the application describes none: surgnav-sim's test board, 7x5 squares
/// of 30 mm with 22.5 mm markers of ArUco `DICT_4X4_50` (ids 0..16), printed on A4 landscape.
pub const DEFAULT_BOARD: CharucoBoardConfig = CharucoBoardConfig {
    squares_x: 7,
    squares_y: 5,
    square_mm: 30.0,
    marker_mm: 22.5,
    family: MarkerFamily::Aruco { bits: 4, count: 50 },
};

/// The board in words, for the record and the operator.
pub fn describe_board(board: &CharucoBoardConfig) -> String {
    let family = match board.family {
        MarkerFamily::Aruco { bits, count } => format!("ArUco {bits}x{bits}_{count}"),
        other => format!("{other:?}"),
    };
    format!(
        "ChArUco {}x{} squares of {} mm, {} mm markers, {family}",
        board.squares_x, board.squares_y, board.square_mm, board.marker_mm
    )
}

fn tilt_name(tilt: Tilt) -> &'static str {
    match tilt {
        Tilt::Frontal => "frontal",
        Tilt::Left => "left",
        Tilt::Right => "right",
        Tilt::Up => "up",
        Tilt::Down => "down",
    }
}

fn seconds(from_ns: i64, to_ns: i64) -> f64 {
    (to_ns.saturating_sub(from_ns)) as f64 * 1e-9
}

/// A headset camera calibration in progress or finished.
pub struct CameraRun {
    life: Lifecycle<CameraIntrinsicsRecord>,
    device_id: String,
    camera_id: u32,
    board: CharucoBoardConfig,
    detector: CharucoDetector,
    collector: ViewCollector,
    min_coverage: f64,
    announced: Intrinsics,
    frames_seen: u64,
    views_refused: u32,
    recent_refusals: VecDeque<RefusedView>,
    started_ns: i64,
    ended_ns: Option<i64>,
    duration_s: f64,
    /// The calibration over the views, handed out once collecting ended.
    work: Option<StepWork>,
    /// Collecting has ended and the calibration runs (or waits to be taken).
    calibrating: bool,
}

/// What the calibration work returns.
type CalibrationOutcome = Result<CameraCalibration, CameraCalibrationError>;

impl std::fmt::Debug for CameraRun {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CameraRun")
            .field("calibration_id", &self.life.step_id())
            .field("phase", self.life.phase())
            .finish_non_exhaustive()
    }
}

impl CameraRun {
    /// A calibration of `camera_id`, which the headset announced with `announced` intrinsics
    /// (the collector's starting point, and what the result is compared with).
    #[allow(clippy::too_many_arguments)] // one constructor, every argument named at its call
    pub fn new(
        calibration_id: String,
        device_id: &str,
        camera_id: u32,
        board: CharucoBoardConfig,
        collector: CollectorConfig,
        announced: Intrinsics,
        duration_s: f64,
        now_ns: i64,
    ) -> Result<Self, CameraCalibrationError> {
        Ok(Self {
            life: Lifecycle::new(DeviceStepKind::CameraCalibration.name(), calibration_id),
            device_id: device_id.to_owned(),
            camera_id,
            board,
            detector: CharucoDetector::new(board)?,
            collector: ViewCollector::new(board, announced, collector),
            min_coverage: collector.min_coverage,
            announced,
            frames_seen: 0,
            views_refused: 0,
            recent_refusals: VecDeque::new(),
            started_ns: now_ns,
            ended_ns: None,
            duration_s,
            work: None,
            calibrating: false,
        })
    }

    pub fn calibration_id(&self) -> &str {
        self.life.step_id()
    }

    pub fn camera_id(&self) -> u32 {
        self.camera_id
    }

    pub fn phase(&self) -> &StepPhase {
        self.life.phase()
    }

    pub fn is_collecting(&self) -> bool {
        self.life.is_collecting() && !self.calibrating
    }

    /// Offers one frame of the camera; returns whether the status changed. Frames after the
    /// step ended are ignored.
    pub fn offer(&mut self, frame_sequence: u64, image: &GrayImageView<'_>, now_ns: i64) -> bool {
        if !self.is_collecting() {
            return false;
        }
        self.frames_seen += 1;
        let offered = self
            .detector
            .detect(image)
            .and_then(|view| self.collector.offer(view));
        match offered {
            Ok(guidance) => {
                if guidance.ready {
                    self.calibrate(now_ns);
                }
            }
            Err(e) => {
                self.views_refused += 1;
                if self.recent_refusals.len() == RECENT_REFUSALS {
                    self.recent_refusals.pop_front();
                }
                self.recent_refusals.push_back(RefusedView {
                    frame_sequence,
                    reason: e.to_string(),
                });
            }
        }
        true
    }

    /// Ends collecting and hands the calibration over the views out as work.
    fn calibrate(&mut self, now_ns: i64) {
        self.ended_ns = Some(now_ns);
        self.calibrating = true;
        let collector = self.collector.clone();
        self.work = Some(Box::new(move || {
            let outcome: CalibrationOutcome = collector.calibrate();
            WorkDone(Box::new(outcome))
        }));
    }

    fn calibrated(&mut self, outcome: CalibrationOutcome, now_ns: i64) {
        match outcome {
            Ok(calibration) => {
                let record = self.record_of(&calibration, now_ns);
                self.life.complete(record);
            }
            Err(e) => {
                let reason = format!(
                    "{e}; the intrinsics in force stay (after {} frames, {} views kept)",
                    self.frames_seen,
                    self.collector.len()
                );
                self.life
                    .fail(StepFailure::new(FailureCause::Refused, reason));
            }
        }
    }

    fn record_of(&self, c: &CameraCalibration, now_ns: i64) -> CameraIntrinsicsRecord {
        let unix_ms = u64::try_from(now_ns / 1_000_000).unwrap_or(0);
        CameraIntrinsicsRecord {
            camera_id: self.camera_id,
            intrinsics: c.intrinsics,
            method: IntrinsicsMethod::Charuco,
            board: describe_board(&self.board),
            reprojection_rms_px: c.reprojection_rms_px,
            views_used: u32::try_from(c.views_used).unwrap_or(u32::MAX),
            intrinsics_std_px: c.intrinsics_std_px,
            announced: self.announced,
            announced_focal_error_pct: c.reported_focal_error_pct,
            announced_principal_point_error_px: c.reported_principal_point_error_px,
            estimated_unix_ms: unix_ms,
            accepted_unix_ms: 0,
        }
    }

    /// Ends a collection that ran past its duration: calibrates with what it has (which
    /// refuses with what is missing). Returns whether the status changed.
    pub fn tick(&mut self, now_ns: i64) -> bool {
        if self.is_collecting() && seconds(self.started_ns, now_ns) >= self.duration_s {
            self.calibrate(now_ns);
            return true;
        }
        false
    }

    /// Calibrates now with the views so far, before the collector would (the operator
    /// decided the views are enough): refused with what is missing if they are not.
    pub fn finish(&mut self, now_ns: i64) -> Result<(), TransitionRefused> {
        self.life.check_finish()?;
        // Already calibrating: the result is on its way.
        if !self.calibrating {
            self.calibrate(now_ns);
        }
        Ok(())
    }

    pub fn cancel(&mut self, now_ns: i64) -> Result<(), TransitionRefused> {
        self.life.cancel()?;
        self.ended_ns.get_or_insert(now_ns);
        Ok(())
    }

    /// The pending result, to be put in force; the step is then accepted.
    pub fn accept(
        &mut self,
        now_unix_ms: u64,
    ) -> Result<CameraIntrinsicsRecord, TransitionRefused> {
        let result = self.life.accept()?;
        result.accepted_unix_ms = now_unix_ms;
        Ok(result.clone())
    }

    pub fn reject(&mut self) -> Result<(), TransitionRefused> {
        self.life.reject()
    }

    pub fn status(&self, now_ns: i64) -> CameraCalibrationStatus {
        let guidance = self.collector.guidance();
        CameraCalibrationStatus {
            calibration_id: self.life.step_id().to_owned(),
            device_id: self.device_id.clone(),
            camera_id: self.camera_id,
            phase: self.life.phase().clone(),
            frames_seen: self.frames_seen,
            views_accepted: u32::try_from(guidance.views).unwrap_or(u32::MAX),
            views_required: u32::try_from(guidance.views_required).unwrap_or(u32::MAX),
            views_refused: self.views_refused,
            recent_refusals: self.recent_refusals.iter().cloned().collect(),
            covered_cells: guidance.covered_cells,
            grid_cols: guidance.grid_cols,
            grid_rows: guidance.grid_rows,
            coverage: guidance.coverage,
            required_coverage: self.min_coverage,
            missing_tilts: guidance
                .missing_tilts
                .iter()
                .map(|&t| tilt_name(t).to_owned())
                .collect(),
            elapsed_s: seconds(self.started_ns, self.ended_ns.unwrap_or(now_ns)),
            duration_s: self.duration_s,
            result: self.life.result().cloned(),
        }
    }
}

impl DeviceStep for CameraRun {
    fn kind(&self) -> DeviceStepKind {
        DeviceStepKind::CameraCalibration
    }
    fn step_id(&self) -> &str {
        self.life.step_id()
    }
    fn phase(&self) -> &StepPhase {
        self.life.phase()
    }
    fn wants_images(&self, camera_id: u32) -> bool {
        self.is_collecting() && camera_id == self.camera_id
    }
    fn offer_frame(&mut self, frame: &DeviceFrame<'_>) -> bool {
        frame.camera_id == self.camera_id && self.offer(frame.sequence, frame.image, frame.now_ns)
    }
    fn tick(&mut self, now_ns: i64, _stream: &PoseStream) -> bool {
        CameraRun::tick(self, now_ns)
    }
    fn finish(&mut self, now_ns: i64) -> Result<(), TransitionRefused> {
        CameraRun::finish(self, now_ns)
    }
    fn cancel(&mut self, now_ns: i64) -> Result<(), TransitionRefused> {
        CameraRun::cancel(self, now_ns)
    }
    fn reject(&mut self) -> Result<(), TransitionRefused> {
        CameraRun::reject(self)
    }
    fn accept(&mut self, now_unix_ms: u64) -> Result<Accepted, TransitionRefused> {
        CameraRun::accept(self, now_unix_ms).map(|r| Accepted::Intrinsics(Box::new(r)))
    }
    fn status(&self, now_ns: i64) -> DeviceStepStatus {
        DeviceStepStatus::CameraCalibration(Box::new(CameraRun::status(self, now_ns)))
    }
    fn is_collecting(&self) -> bool {
        CameraRun::is_collecting(self)
    }
    fn take_work(&mut self) -> Option<StepWork> {
        self.work.take()
    }
    fn complete_work(&mut self, done: WorkDone, now_ns: i64) -> bool {
        let Ok(outcome) = done.0.downcast::<CalibrationOutcome>() else {
            return false;
        };
        // Cancelled (or otherwise ended) while the calibration ran: the result is dropped.
        if !(self.calibrating && self.life.is_collecting()) {
            return false;
        }
        self.calibrating = false;
        // Stamped when collecting ended, whenever the work finished.
        self.calibrated(*outcome, self.ended_ns.unwrap_or(now_ns));
        true
    }
}

/// A frame-to-pose time-offset estimate in progress or finished.
#[derive(Debug)]
pub struct TimeOffsetRun {
    life: Lifecycle<TimeOffsetRecord>,
    device_id: String,
    body_id: String,
    config: TimeOffsetConfig,
    samples: Vec<StaticBodySample>,
    last_sample_ns: i64,
    duration_s: f64,
    /// Wall time without a sample after which the step fails, s.
    wait_s: f64,
}

impl TimeOffsetRun {
    pub fn new(
        estimate_id: String,
        device_id: &str,
        body_id: &str,
        config: TimeOffsetConfig,
        duration_s: f64,
        wait_s: f64,
        now_ns: i64,
    ) -> Self {
        Self {
            life: Lifecycle::new(DeviceStepKind::TimeOffset.name(), estimate_id),
            device_id: device_id.to_owned(),
            body_id: body_id.to_owned(),
            config,
            samples: Vec::new(),
            last_sample_ns: now_ns,
            duration_s,
            wait_s,
        }
    }

    pub fn estimate_id(&self) -> &str {
        self.life.step_id()
    }

    pub fn body_id(&self) -> &str {
        &self.body_id
    }

    pub fn phase(&self) -> &StepPhase {
        self.life.phase()
    }

    pub fn is_collecting(&self) -> bool {
        self.life.is_collecting()
    }

    /// Captured span of the samples in the headset's time, s.
    fn span_s(&self) -> f64 {
        match (self.samples.first(), self.samples.last()) {
            (Some(a), Some(b)) => seconds(a.capture_time_ns, b.capture_time_ns),
            _ => 0.0,
        }
    }

    /// One frame's measurement of the static body (raw, unambiguous). When the samples span
    /// the duration, estimates against `stream` (the device's stamped camera poses). Returns
    /// whether the status changed.
    pub fn offer(&mut self, sample: StaticBodySample, stream: &PoseStream, now_ns: i64) -> bool {
        if !self.is_collecting() {
            return false;
        }
        if self
            .samples
            .last()
            .is_some_and(|s| s.capture_time_ns >= sample.capture_time_ns)
        {
            return false;
        }
        self.samples.push(sample);
        self.last_sample_ns = now_ns;
        if self.span_s() >= self.duration_s {
            self.estimate(stream, now_ns);
        }
        true
    }

    fn estimate(&mut self, stream: &PoseStream, now_ns: i64) {
        match estimate_time_offset(&self.samples, stream, &self.config) {
            Ok(e) => {
                self.life.complete(TimeOffsetRecord {
                    offset_ms: e.offset_ms,
                    uncertainty_ms: e.uncertainty_ms,
                    residual_rms_mm: e.residual_rms_mm,
                    uncompensated_residual_rms_mm: e.uncompensated_residual_rms_mm,
                    rms_speed_mm_per_s: e.rms_speed_mm_per_s,
                    samples_used: u32::try_from(e.samples_used).unwrap_or(u32::MAX),
                    body_id: self.body_id.clone(),
                    estimated_unix_ms: u64::try_from(now_ns / 1_000_000).unwrap_or(0),
                    accepted_unix_ms: 0,
                });
            }
            Err(e) => {
                let reason = format!(
                    "{e}; the time offset in force stays ({} frames of {} over {:.1} s)",
                    self.samples.len(),
                    self.body_id,
                    self.span_s()
                );
                self.life
                    .fail(StepFailure::new(FailureCause::Refused, reason));
            }
        }
    }

    /// Fails a step whose body has not been seen for `wait_s`. Returns whether it changed.
    pub fn tick(&mut self, stream: &PoseStream, now_ns: i64) -> bool {
        if self.is_collecting() && seconds(self.last_sample_ns, now_ns) >= self.wait_s {
            if self.samples.len() >= self.config.min_samples {
                self.estimate(stream, now_ns);
            } else {
                let cause = if self.samples.is_empty() {
                    FailureCause::NotSeen
                } else {
                    FailureCause::Lost
                };
                self.life.fail(StepFailure::tracking(
                    cause,
                    vec![self.body_id.clone()],
                    format!(
                        "body {} not tracked: no unambiguous pose of it for {:.0} s ({} frames in all, {} required); the time offset in force stays",
                        self.body_id,
                        self.wait_s,
                        self.samples.len(),
                        self.config.min_samples
                    ),
                ));
            }
            return true;
        }
        false
    }

    pub fn cancel(&mut self) -> Result<(), TransitionRefused> {
        self.life.cancel()
    }

    pub fn accept(&mut self, now_unix_ms: u64) -> Result<TimeOffsetRecord, TransitionRefused> {
        let result = self.life.accept()?;
        result.accepted_unix_ms = now_unix_ms;
        Ok(result.clone())
    }

    pub fn reject(&mut self) -> Result<(), TransitionRefused> {
        self.life.reject()
    }

    pub fn status(&self) -> TimeOffsetStatus {
        TimeOffsetStatus {
            estimate_id: self.life.step_id().to_owned(),
            device_id: self.device_id.clone(),
            body_id: self.body_id.clone(),
            phase: self.life.phase().clone(),
            samples: u32::try_from(self.samples.len()).unwrap_or(u32::MAX),
            samples_required: u32::try_from(self.config.min_samples).unwrap_or(u32::MAX),
            // In the headset's capture time, as the duration is.
            elapsed_s: self.span_s(),
            duration_s: self.duration_s,
            result: self.life.result().cloned(),
        }
    }
}

impl DeviceStep for TimeOffsetRun {
    fn kind(&self) -> DeviceStepKind {
        DeviceStepKind::TimeOffset
    }
    fn step_id(&self) -> &str {
        self.life.step_id()
    }
    fn phase(&self) -> &StepPhase {
        self.life.phase()
    }
    fn offer_poses(&mut self, poses: &DevicePoses<'_>) -> bool {
        let Some((_, camera_from_body)) = poses
            .camera_from_bodies
            .iter()
            .find(|(b, _)| *b == self.body_id)
        else {
            return false;
        };
        let sample = StaticBodySample {
            capture_time_ns: poses.capture_time_ns,
            camera_from_body: *camera_from_body,
        };
        self.offer(sample, poses.stream, poses.now_ns)
    }
    fn tick(&mut self, now_ns: i64, stream: &PoseStream) -> bool {
        TimeOffsetRun::tick(self, stream, now_ns)
    }
    fn finish(&mut self, _now_ns: i64) -> Result<(), TransitionRefused> {
        // The estimate needs its whole span of head motion: it ends by itself.
        Err(self.life.refuse_finish())
    }
    fn cancel(&mut self, _now_ns: i64) -> Result<(), TransitionRefused> {
        TimeOffsetRun::cancel(self)
    }
    fn reject(&mut self) -> Result<(), TransitionRefused> {
        TimeOffsetRun::reject(self)
    }
    fn accept(&mut self, now_unix_ms: u64) -> Result<Accepted, TransitionRefused> {
        TimeOffsetRun::accept(self, now_unix_ms).map(Accepted::TimeOffset)
    }
    fn status(&self, _now_ns: i64) -> DeviceStepStatus {
        DeviceStepStatus::TimeOffset(TimeOffsetRun::status(self))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};
    use surgnav_core::camera::{Distortion, RadialTangential};

    /// Views rendered; the collector below needs 10.
    const VIEWS: usize = 14;
    /// The focal-length target, 0.3 % of the truth, with slack for 10-14 views at 640x360.
    const FOCAL_TOLERANCE: f64 = 0.004;

    fn truth() -> Intrinsics {
        Intrinsics::new(
            640,
            360,
            [505.0, 505.0],
            [322.0, 177.5],
            Distortion::RadialTangential(RadialTangential {
                k1: -0.06,
                k2: 0.02,
                ..RadialTangential::default()
            }),
        )
        .unwrap()
    }

    /// What the headset announces: 1.5 % focal, 5 px principal point, no distortion.
    fn announced() -> Intrinsics {
        Intrinsics::new(
            640,
            360,
            [512.575, 512.575],
            [327.0, 182.5],
            Distortion::None,
        )
        .unwrap()
    }

    fn collector() -> CollectorConfig {
        CollectorConfig {
            min_views: 10,
            ..CollectorConfig::default()
        }
    }

    fn frames(bow_mm: f64) -> Vec<surgnav_sim::GrayImage> {
        crate::calibration_views::charuco_views(
            &DEFAULT_BOARD,
            &truth(),
            420.0,
            30.0,
            VIEWS,
            bow_mm,
        )
        .unwrap()
        .into_iter()
        .map(|(_, image)| image)
        .collect()
    }

    fn run(duration_s: f64) -> CameraRun {
        CameraRun::new(
            "camera-1".to_owned(),
            "hl2-a",
            0,
            DEFAULT_BOARD,
            collector(),
            announced(),
            duration_s,
            0,
        )
        .unwrap()
    }

    fn offer_all(run: &mut CameraRun, frames: &[surgnav_sim::GrayImage]) {
        for (i, f) in frames.iter().enumerate() {
            let view = GrayImageView::new(f.width, f.height, f.width as usize, &f.data).unwrap();
            run.offer(i as u64, &view, i as i64 * 100_000_000);
        }
        // The calibration is handed out as work; run it here, as the server does on a thread.
        run.run_work_inline(0);
    }

    #[test]
    fn board_frames_give_pending_intrinsics_and_how_far_the_headset_was_off() {
        let mut run = run(120.0);
        offer_all(&mut run, &frames(0.0));
        let status = run.status(0);
        assert_eq!(status.phase, StepPhase::Pending, "{status:?}");
        let result = status.result.unwrap();
        for axis in 0..2 {
            let f = result.intrinsics.focal_px()[axis];
            assert!(
                (f / truth().focal_px()[axis] - 1.0).abs() < FOCAL_TOLERANCE,
                "{result:?}"
            );
            assert!(
                (result.announced_focal_error_pct[axis] - 1.5).abs() < 0.4,
                "{result:?}"
            );
        }
        assert!(result.reprojection_rms_px < 0.25, "{result:?}");
        assert_eq!(result.accepted_unix_ms, 0);
        // Accepting hands over the record once; it cannot be rejected afterwards.
        let accepted = run.accept(7).unwrap();
        assert_eq!(accepted.accepted_unix_ms, 7);
        assert_eq!(run.phase(), &StepPhase::Accepted);
        assert!(run.reject().is_err());
        assert!(run.accept(8).is_err());
    }

    #[test]
    fn a_bowed_board_is_refused_and_nothing_is_pending() {
        let mut run = run(120.0);
        offer_all(&mut run, &frames(6.0));
        let status = run.status(0);
        let StepPhase::Failed(why) = &status.phase else {
            panic!("{status:?}");
        };
        assert_eq!(why.cause, FailureCause::Refused);
        assert!(why.detail.contains("not flat"), "{why}");
        assert!(status.result.is_none());
        assert!(run.accept(1).unwrap_err().to_string().contains("failed"));
    }

    #[test]
    fn frames_without_the_board_are_refused_with_reasons_and_the_duration_ends_the_step() {
        let mut run = run(1.0);
        let blank = vec![200u8; 640 * 360];
        let view = GrayImageView::new(640, 360, 640, &blank).unwrap();
        assert!(run.offer(5, &view, 0));
        let status = run.status(0);
        assert_eq!(status.views_refused, 1);
        assert_eq!(status.recent_refusals[0].frame_sequence, 5);
        assert!(
            status.recent_refusals[0].reason.contains("no marker"),
            "{status:?}"
        );
        assert!(!run.tick(500_000_000));
        assert!(run.tick(1_000_000_000));
        // Collecting ended; frames are no longer looked at while the calibration runs.
        assert!(!run.wants_images(0));
        assert!(run.run_work_inline(1_000_000_000));
        let StepPhase::Failed(why) = run.phase() else {
            panic!("{:?}", run.phase());
        };
        assert!(
            why.detail.contains("0 views collected, 10 required"),
            "{why}"
        );
        // A frame after the end changes nothing.
        assert!(!run.offer(6, &view, 2_000_000_000));
    }

    fn head_pose(t_s: f64) -> Isometry3<f64> {
        // Natural head sway: a few cm and degrees at about 1 Hz.
        let w = std::f64::consts::TAU;
        Isometry3::from_parts(
            Translation3::new(
                40.0 * (w * 0.9 * t_s).sin(),
                25.0 * (w * 0.6 * t_s).sin(),
                10.0 * (w * 0.4 * t_s).cos(),
            ),
            UnitQuaternion::from_euler_angles(
                0.08 * (w * 0.7 * t_s).sin(),
                0.12 * (w * 0.5 * t_s).sin(),
                0.03 * (w * 0.3 * t_s).sin(),
            ),
        )
    }

    /// A static body 500 mm ahead; frames at 30 Hz stamped with the pose `offset_s` late.
    fn offset_frames(
        offset_s: f64,
        sway: bool,
        count: usize,
    ) -> (PoseStream, Vec<StaticBodySample>) {
        let hmd_from_body = Isometry3::translation(30.0, -20.0, 500.0);
        let mut stream = PoseStream::new(1000, 50_000_000);
        let mut samples = Vec::new();
        for k in 0..count {
            let t_s = k as f64 / 30.0;
            let t_ns = (t_s * 1e9) as i64;
            let pose = |t: f64| if sway { head_pose(t) } else { head_pose(0.0) };
            // Stamped with the pose of `t + offset`; the camera really was at `t`.
            stream.push(t_ns, pose(t_s + offset_s)).unwrap();
            samples.push(StaticBodySample {
                capture_time_ns: t_ns,
                camera_from_body: pose(t_s).inverse() * hmd_from_body,
            });
        }
        (stream, samples)
    }

    fn offset_run(duration_s: f64) -> TimeOffsetRun {
        TimeOffsetRun::new(
            "offset-1".to_owned(),
            "hl2-a",
            "reference",
            TimeOffsetConfig::default(),
            duration_s,
            10.0,
            0,
        )
    }

    #[test]
    fn a_static_body_under_head_motion_gives_the_offset_once_the_frames_span_the_duration() {
        let (stream, samples) = offset_frames(0.020, true, 200);
        let mut run = offset_run(5.0);
        for s in samples {
            run.offer(s, &stream, 0);
        }
        let status = run.status();
        assert_eq!(status.phase, StepPhase::Pending, "{status:?}");
        // 5 s at 30 Hz: the step ended at frame 151.
        assert_eq!(status.samples, 151);
        let result = status.result.unwrap();
        // The time-offset target: within 2 ms.
        assert!((result.offset_ms - 20.0).abs() < 2.0, "{result:?}");
        assert!(result.residual_rms_mm < result.uncompensated_residual_rms_mm);
        assert_eq!(result.body_id, "reference");
        assert_eq!(run.accept(3).unwrap().accepted_unix_ms, 3);
    }

    #[test]
    fn no_head_motion_or_a_body_out_of_view_is_refused_with_the_reason() {
        let (stream, samples) = offset_frames(0.020, false, 100);
        let mut run = offset_run(3.0);
        for s in samples {
            run.offer(s, &stream, 0);
        }
        let StepPhase::Failed(why) = run.phase() else {
            panic!("{:?}", run.phase());
        };
        assert_eq!(why.cause, FailureCause::Refused);
        assert!(why.detail.contains("no head motion"), "{why}");
        assert!(run.accept(1).is_err());

        let mut unseen = offset_run(3.0);
        assert!(!unseen.tick(&stream, 9_000_000_000));
        assert!(unseen.tick(&stream, 10_000_000_000));
        let StepPhase::Failed(why) = unseen.phase() else {
            panic!("{:?}", unseen.phase());
        };
        assert_eq!(why.cause, FailureCause::NotSeen);
        assert_eq!(why.bodies, ["reference"]);
        assert!(why.detail.contains("reference not tracked"), "{why}");
    }
}

#[cfg(test)]
mod work_tests {
    use super::*;

    fn announced() -> Intrinsics {
        Intrinsics::new(
            640,
            360,
            [500.0, 500.0],
            [320.0, 180.0],
            surgnav_core::camera::Distortion::None,
        )
        .unwrap()
    }

    #[test]
    fn a_step_cancelled_while_its_calibration_runs_drops_the_result() {
        let mut run = CameraRun::new(
            "camera-1".to_owned(),
            "hl2-a",
            0,
            DEFAULT_BOARD,
            CollectorConfig::default(),
            announced(),
            60.0,
            0,
        )
        .unwrap();
        run.finish(1).unwrap();
        // Finishing twice while it calibrates changes nothing.
        run.finish(2).unwrap();
        let work = run.take_work().expect("the calibration is handed out");
        assert!(run.take_work().is_none(), "taken once");
        run.cancel(3).unwrap();
        let done = work();
        assert!(!run.complete_work(done, 4));
        assert_eq!(run.phase(), &StepPhase::Cancelled);
        assert!(run.status(5).result.is_none());
    }
}
