//! Video see-through on a desktop: the camera image as the background, the overlay drawn over it
//! from the camera's pose with the camera's pinhole (the image is undistorted on the GPU to
//! match, see `surgnav_render::background`).
//!
//! [`SeeThrough`] is the streaming loop's [`StreamObserver`]: the capture thread hands it each
//! frame (kept in a short ring of recent frames), the network task each update and connection
//! change. It only stores into latest-value cells, so neither side waits on the other, and the
//! window's [`SeeThroughView`] reads those cells once per display frame without locking.
//!
//! Two timing modes:
//! - [`TimingMode::Synchronised`]: each background frame is shown with the update that
//!   answered it, from that frame's camera pose. Overlay and image agree exactly (no swimming);
//!   the whole view is one pipeline latency (capture → update received) behind the world.
//! - [`TimingMode::LowLatency`]: the newest frame, the newest update, and the overlay drawn from
//!   the camera pose *predicted to the display time* from the head pose stream (each frame's
//!   reported `hmd_from_camera`, extrapolated by [`crate::predict`]). World-anchored items are
//!   then where the world is now, which an optical see-through display needs; over a video
//!   background they lead the image by the capture-to-display delay while the head moves.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};

use nalgebra::Isometry3;
use surgnav_config::Colour;
use surgnav_core::camera::Intrinsics;
use surgnav_core::frame::WorldTracking as FrameWorldTracking;
use surgnav_core::session::SessionNotice;
use surgnav_core::update::TrackingUpdate;
use surgnav_render::camera::{DEFAULT_FAR_MM, Projection, View};
use surgnav_render::display::{
    Clock, FrameInputs, Latest, ServerLink, SharedInputs, UntrustedTool, WorldTracking,
    update_age_s,
};
use surgnav_render::overlay::colours;
use surgnav_render::scene::SceneState;
use surgnav_render::window::{FrameView, ViewSource};
use surgnav_render::{BackgroundImage, HeadPose};

use crate::client::{HeadsetClock, ReceivedUpdate};
use crate::predict::{DEFAULT_MAX_HORIZON_S, PoseSample, extrapolate};
use crate::runner::{ConnectionState, StreamObserver};
use crate::source::CapturedFrame;

/// Recent frames kept for the synchronised mode: about two seconds at 30 Hz, longer than any
/// pipeline latency the display accepts (the silence cap is 1 s).
pub const RECENT_FRAMES: usize = 64;

/// Near clip plane of a see-through view, mm: a webcam may be a hand's width from a marker.
pub const SEE_THROUGH_NEAR_MM: f64 = 20.0;

/// How the background frame, the update and the view pose are paired (see the module
/// documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TimingMode {
    /// Each frame with the update that answered it, from that frame's pose.
    Synchronised,
    /// Newest frame, newest update, pose predicted to the display time.
    LowLatency,
}

impl TimingMode {
    /// Its name on the command line and on screen.
    pub fn name(self) -> &'static str {
        match self {
            TimingMode::Synchronised => "synchronised",
            TimingMode::LowLatency => "low-latency",
        }
    }
}

/// A captured frame as the display keeps it.
#[derive(Debug, Clone, PartialEq)]
pub struct ShownFrame {
    /// The sequence it was sent as (the update answering it carries it).
    pub sequence: u64,
    /// Headset clock, ns.
    pub capture_time_ns: i64,
    /// The camera in the headset's world at capture (OpenCV camera frame, mm).
    pub hmd_from_camera: Isometry3<f64>,
    /// Its pixels, for the background.
    pub image: Arc<BackgroundImage>,
}

/// The headset clock as the display loop's clock (one clock per process).
#[derive(Debug, Clone, Copy)]
pub struct DisplayClock(pub HeadsetClock);

impl Clock for DisplayClock {
    fn now_ns(&self) -> i64 {
        self.0.now_ns()
    }
}

/// What the streaming loop tells the display, in latest-value cells (see the module docs).
#[derive(Debug)]
pub struct SeeThrough {
    intrinsics: Intrinsics,
    inputs: Arc<SharedInputs>,
    /// Written by the capture thread only (the lock is never contended).
    ring: Mutex<VecDeque<Arc<ShownFrame>>>,
    /// Snapshot of the ring for the display.
    frames: Latest<VecDeque<Arc<ShownFrame>>>,
    connection: Latest<ConnectionState>,
    /// Why the link last went down, until it is up again (the network task's only).
    last_down: Mutex<Option<String>>,
    /// Capture → update received of the newest update, ns.
    end_to_end_ns: Latest<i64>,
    /// Tools whose last verification failed, by id (the network task's only).
    untrusted: Mutex<std::collections::BTreeMap<String, UntrustedTool>>,
    /// Whether the newest frame came without a world pose (the capture thread's only).
    frames_world_lost: AtomicBool,
}

impl SeeThrough {
    /// A display side for a camera of `intrinsics`, feeding `inputs` (the display loop's).
    pub fn new(intrinsics: Intrinsics, inputs: Arc<SharedInputs>) -> Arc<Self> {
        Arc::new(Self {
            intrinsics,
            inputs,
            ring: Mutex::new(VecDeque::with_capacity(RECENT_FRAMES)),
            frames: Latest::default(),
            connection: Latest::default(),
            last_down: Mutex::new(None),
            untrusted: Mutex::new(std::collections::BTreeMap::new()),
            frames_world_lost: AtomicBool::new(false),
            end_to_end_ns: Latest::default(),
        })
    }

    /// The recent frames, oldest first.
    pub fn recent_frames(&self) -> Option<Arc<VecDeque<Arc<ShownFrame>>>> {
        self.frames.load()
    }

    /// The connection's newest state.
    pub fn connection_state(&self) -> Option<Arc<ConnectionState>> {
        self.connection.load()
    }
}

impl StreamObserver for SeeThrough {
    fn frame_captured(&self, sequence: u64, frame: &CapturedFrame) {
        let lost = frame.world_tracking == FrameWorldTracking::Lost;
        // Said only when it changes: a platform that knows its world (OpenXR) writes the cell
        // too, and a tracked frame must not overwrite its judgement every frame.
        if self.frames_world_lost.swap(lost, Ordering::Relaxed) != lost {
            self.inputs.world.store(if lost {
                WorldTracking::Lost
            } else {
                WorldTracking::Tracked
            });
        }
        if lost {
            // No pose to draw from or to predict with: the background stays the last placed
            // frame, and the overlay is withdrawn by the lost world.
            return;
        }
        let shown = Arc::new(ShownFrame {
            sequence,
            capture_time_ns: frame.capture_time_ns,
            hmd_from_camera: frame.hmd_from_camera,
            image: Arc::new(BackgroundImage {
                frame_id: sequence,
                intrinsics: self.intrinsics,
                gray: Arc::from(&frame.gray[..]),
            }),
        });
        self.inputs.head.store(HeadPose {
            time_ns: frame.capture_time_ns,
            hmd_from_head: frame.hmd_from_camera,
        });
        let snapshot = {
            let mut ring = self.ring.lock().unwrap_or_else(PoisonError::into_inner);
            if ring.len() == RECENT_FRAMES {
                ring.pop_front();
            }
            ring.push_back(shown);
            ring.clone()
        };
        self.frames.store(snapshot);
    }

    fn update_received(&self, update: &ReceivedUpdate) {
        self.end_to_end_ns.store(update.end_to_end_ns());
        self.inputs.tracking.store(update.update.clone());
    }

    fn notice(&self, notice: &SessionNotice) {
        let tools = {
            let mut untrusted = self
                .untrusted
                .lock()
                .unwrap_or_else(PoisonError::into_inner);
            match notice {
                SessionNotice::VerificationFailed(v) => {
                    untrusted.insert(
                        v.tool_id.clone(),
                        UntrustedTool {
                            tool_id: v.tool_id.clone(),
                            landmark_id: v.landmark_id.clone(),
                            error_mm: v.error_mm,
                            tolerance_mm: v.tolerance_mm,
                        },
                    );
                }
                SessionNotice::VerificationPassed(v) => {
                    untrusted.remove(&v.tool_id);
                }
                SessionNotice::ServerAlarms(alarms) => {
                    self.inputs.server_alarms.store(alarms.clone());
                    return;
                }
                SessionNotice::AcceptedPoints(lists) => {
                    self.inputs.planned_points.store(lists.clone());
                    return;
                }
            }
            untrusted.values().cloned().collect()
        };
        self.inputs.untrusted_tools.store(tools);
    }

    fn connection(&self, state: ConnectionState) {
        let link = {
            let mut last_down = self
                .last_down
                .lock()
                .unwrap_or_else(PoisonError::into_inner);
            let link = server_link(&state, last_down.as_deref());
            *last_down = match (&state, link.clone()) {
                (ConnectionState::Connected { .. }, _) => None,
                (ConnectionState::Connecting { .. }, _) => last_down.take(),
                (_, ServerLink::Down { reason }) => Some(reason),
                (_, _) => None,
            };
            link
        };
        self.inputs.link.store(link);
        self.connection.store(state);
    }
}

/// The display's view of the link (the banner's `NO SERVER: …`) from the stream's newest state
/// and why the link last went down: a reconnecting stream stays down, with its first reason,
/// until it has joined again.
pub fn server_link(state: &ConnectionState, last_down: Option<&str>) -> ServerLink {
    match state {
        ConnectionState::Connected { .. } => ServerLink::Connected,
        ConnectionState::Connecting { attempt } => match last_down {
            Some(reason) => ServerLink::Down {
                reason: format!("{reason}; reconnecting (attempt {attempt})"),
            },
            None if *attempt <= 1 => ServerLink::Connecting,
            None => ServerLink::Down {
                reason: format!("unreachable (attempt {attempt})"),
            },
        },
        ConnectionState::Disconnected { reason } => ServerLink::Down {
            reason: format!("connection lost: {reason}"),
        },
        ConnectionState::Refused { reason } => ServerLink::Down {
            reason: format!("refused: {reason}"),
        },
        ConnectionState::Stopped => ServerLink::Down {
            reason: "stream stopped".to_owned(),
        },
    }
}

/// The status line of the registration: whether one is in force (the server's answer carries
/// `hmd_from_image`) and whether it is shown now (aged on the headset).
pub fn registration_line(
    scene: &SceneState,
    update: Option<&TrackingUpdate>,
    image_body: Option<&str>,
) -> (String, Colour) {
    let reference_posed = |update: &TrackingUpdate| {
        image_body.is_some_and(|body| {
            update
                .bodies
                .iter()
                .any(|b| b.body_id == body && b.hmd_from_body.is_some())
        })
    };
    match update {
        _ if scene.hmd_from_image().is_some() => {
            ("registration: in force, shown".to_owned(), colours::GREEN)
        }
        None => (
            "registration: unknown (no answer yet)".to_owned(),
            colours::AMBER,
        ),
        Some(update) if update.hmd_from_image.is_some() => (
            "registration: in force, withdrawn (reference or server lost)".to_owned(),
            colours::RED,
        ),
        Some(update) if reference_posed(update) => {
            ("registration: not in force".to_owned(), colours::AMBER)
        }
        Some(_) => (
            "registration: unknown (reference not seen)".to_owned(),
            colours::AMBER,
        ),
    }
}

/// The window's view of a [`SeeThrough`]: per display frame, the background frame and the eye
/// pose for the timing mode, and the status lines.
#[derive(Debug)]
pub struct SeeThroughView {
    shared: Arc<SeeThrough>,
    mode: TimingMode,
    /// Longest prediction in the low-latency mode, s.
    pub max_horizon_s: f64,
    /// Extra lines shown under the status (e.g. an uncalibrated camera).
    pub notes: Vec<(String, Colour)>,
}

/// Which frame a display frame shows, from which pose.
#[derive(Debug, Clone, PartialEq)]
pub struct Chosen {
    /// The background frame (`None` before the first capture).
    pub frame: Option<Arc<ShownFrame>>,
    /// The eye pose drawn from.
    pub hmd_from_eye: Isometry3<f64>,
    /// Low-latency: how far ahead of the frame's capture the pose was predicted, s.
    pub predicted_ahead_s: Option<f64>,
    /// Synchronised: the frame the update answered is no longer held (the newest is shown).
    pub unmatched: bool,
}

impl SeeThroughView {
    /// A view in `mode`.
    pub fn new(shared: Arc<SeeThrough>, mode: TimingMode) -> Self {
        Self {
            shared,
            mode,
            max_horizon_s: DEFAULT_MAX_HORIZON_S,
            notes: Vec::new(),
        }
    }

    /// The frame and pose for a display frame at `now_ns` that draws update `update_sequence`.
    pub fn choose(&self, now_ns: i64, update_sequence: Option<u64>) -> Chosen {
        let frames = self.shared.frames.load();
        let newest = frames.as_ref().and_then(|f| f.back().cloned());
        let Some(newest) = newest else {
            return Chosen {
                frame: None,
                hmd_from_eye: Isometry3::identity(),
                predicted_ahead_s: None,
                unmatched: false,
            };
        };
        match self.mode {
            TimingMode::Synchronised => {
                let answered = update_sequence.and_then(|sequence| {
                    frames
                        .as_ref()
                        .and_then(|f| f.iter().rev().find(|f| f.sequence == sequence).cloned())
                });
                let unmatched = update_sequence.is_some() && answered.is_none();
                let frame = answered.unwrap_or(newest);
                Chosen {
                    hmd_from_eye: frame.hmd_from_camera,
                    frame: Some(frame),
                    predicted_ahead_s: None,
                    unmatched,
                }
            }
            TimingMode::LowLatency => {
                let earlier = frames
                    .as_ref()
                    .and_then(|f| f.len().checked_sub(2).and_then(|i| f.get(i)).cloned())
                    .unwrap_or_else(|| Arc::clone(&newest));
                let sample = |f: &ShownFrame| PoseSample {
                    time_ns: f.capture_time_ns,
                    hmd_from_tracked: f.hmd_from_camera,
                };
                let hmd_from_eye = extrapolate(
                    &sample(&earlier),
                    &sample(&newest),
                    now_ns,
                    self.max_horizon_s,
                );
                let ahead_s =
                    ((now_ns - newest.capture_time_ns).max(0) as f64 / 1e9).min(self.max_horizon_s);
                Chosen {
                    frame: Some(newest),
                    hmd_from_eye,
                    predicted_ahead_s: Some(ahead_s),
                    unmatched: false,
                }
            }
        }
    }

    /// The status lines for the scene as it stands (connection, registration, latency, mode).
    pub fn status_lines(
        &self,
        scene: &SceneState,
        now_ns: i64,
        chosen: &Chosen,
    ) -> Vec<(String, Colour)> {
        let mut lines = Vec::new();
        let connection = self.shared.connection.load();
        let link = self.shared.inputs.link.load();
        lines.push(match (connection.as_deref(), link.as_deref()) {
            (None, _) | (_, None) => ("server: not started".to_owned(), colours::AMBER),
            (_, Some(ServerLink::Connecting)) => ("server: connecting".to_owned(), colours::AMBER),
            (
                Some(ConnectionState::Connected {
                    session_id,
                    resumed,
                }),
                Some(ServerLink::Connected),
            ) => (
                format!(
                    "server: connected, session {session_id}{}",
                    if *resumed { " (resumed)" } else { "" }
                ),
                colours::GREEN,
            ),
            (_, Some(ServerLink::Connected)) => ("server: connected".to_owned(), colours::GREEN),
            (_, Some(ServerLink::Down { reason })) => (format!("server: {reason}"), colours::RED),
        });
        let update = self.shared.inputs.tracking.load();
        lines.push(registration_line(
            scene,
            update.as_deref(),
            scene.image_body(),
        ));
        let tracking = self.shared.inputs.tracking.load();
        lines.push(match (tracking, self.shared.end_to_end_ns.load()) {
            (Some(update), Some(e2e)) => (
                format!(
                    "latency: answer {:.0} ms after capture, drawn {:.0} ms after",
                    *e2e as f64 / 1e6,
                    update_age_s(&update, now_ns) * 1e3
                ),
                colours::WHITE,
            ),
            _ => ("latency: no answer yet".to_owned(), colours::AMBER),
        });
        let frame = chosen.frame.as_ref().map_or_else(
            || "no frame yet".to_owned(),
            |f| format!("frame {}", f.sequence),
        );
        lines.push(match (self.mode, chosen.predicted_ahead_s) {
            (TimingMode::LowLatency, Some(ahead_s)) => (
                format!(
                    "display: low-latency, {frame}, pose +{:.0} ms",
                    ahead_s * 1e3
                ),
                colours::WHITE,
            ),
            _ if chosen.unmatched => (
                format!("display: synchronised, {frame} (answered frame no longer held)"),
                colours::AMBER,
            ),
            _ => (
                format!("display: {}, {frame}", self.mode.name()),
                colours::WHITE,
            ),
        });
        lines.extend(self.notes.iter().cloned());
        lines
    }
}

impl ViewSource for SeeThroughView {
    fn frame_view(
        &mut self,
        inputs: &FrameInputs,
        scene: &mut SceneState,
        _size_px: (u32, u32),
    ) -> Result<FrameView, String> {
        let chosen = self.choose(inputs.now_ns, inputs.update_sequence);
        let lines = self.status_lines(scene, inputs.now_ns, &chosen);
        scene.set_status_lines(lines);
        let projection = Projection::from_intrinsics(
            &self.shared.intrinsics,
            SEE_THROUGH_NEAR_MM,
            DEFAULT_FAR_MM,
        )
        .map_err(|e| e.to_string())?;
        let mut facts = vec![
            ("timing".to_owned(), self.mode.name().into()),
            (
                "update_sequence".to_owned(),
                inputs
                    .update_sequence
                    .map_or(serde_json::Value::Null, Into::into),
            ),
        ];
        if let Some(frame) = &chosen.frame {
            facts.push(("frame_sequence".to_owned(), frame.sequence.into()));
            facts.push((
                "frame_capture_time_ns".to_owned(),
                frame.capture_time_ns.into(),
            ));
        }
        if let Some(update) = self.shared.inputs.tracking.load() {
            facts.push((
                "update_capture_time_ns".to_owned(),
                update.capture_time_ns.into(),
            ));
        }
        Ok(FrameView {
            view: View {
                hmd_from_eye: chosen.hmd_from_eye,
                projection,
            },
            background: chosen.frame.map(|f| Arc::clone(&f.image)),
            facts,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bytes::Bytes;
    use nalgebra::Translation3;
    use surgnav_core::camera::Distortion;

    const MS: i64 = 1_000_000;

    fn intrinsics() -> Intrinsics {
        Intrinsics::new(8, 6, [10.0, 10.0], [3.5, 2.5], Distortion::None).unwrap()
    }

    fn pose_at(t_ns: i64) -> Isometry3<f64> {
        // Walking along +x at 1 m/s.
        Isometry3::from_parts(
            Translation3::new(t_ns as f64 / 1e6, 0.0, 0.0),
            Default::default(),
        )
    }

    fn frame(t_ns: i64) -> CapturedFrame {
        CapturedFrame {
            capture_time_ns: t_ns,
            hmd_from_camera: pose_at(t_ns),
            width_px: 8,
            height_px: 6,
            gray: Bytes::from(vec![0u8; 48]),
            world_tracking: Default::default(),
            intrinsics: None,
        }
    }

    fn update(sequence: u64, capture_time_ns: i64) -> ReceivedUpdate {
        ReceivedUpdate {
            update: TrackingUpdate {
                frame_sequence: sequence,
                capture_time_ns,
                hmd_from_image: None,
                bodies: Vec::new(),
                tools: Vec::new(),
                timings: Default::default(),
                frames_dropped: 0,
                server_receive_ns: 0,
                server_send_ns: 0,
                camera_world_pose: Default::default(),
            },
            timings: Default::default(),
            received_ns: capture_time_ns + 80 * MS,
            via_stream: false,
        }
    }

    /// Frames 1..=5 at 30 Hz; the server has answered frame 2.
    fn fed() -> Arc<SeeThrough> {
        let shared = SeeThrough::new(intrinsics(), SharedInputs::new());
        for sequence in 1..=5u64 {
            shared.frame_captured(sequence, &frame(sequence as i64 * 33 * MS));
        }
        shared.update_received(&update(2, 66 * MS));
        shared
    }

    #[test]
    fn synchronised_shows_the_frame_the_update_answered_from_its_pose() {
        let view = SeeThroughView::new(fed(), TimingMode::Synchronised);
        let chosen = view.choose(200 * MS, Some(2));
        let frame = chosen.frame.unwrap();
        assert_eq!(frame.sequence, 2);
        assert_eq!(chosen.hmd_from_eye, pose_at(66 * MS));
        assert!(!chosen.unmatched);
    }

    #[test]
    fn synchronised_says_so_when_the_answered_frame_is_gone() {
        let shared = fed();
        for sequence in 6..(6 + RECENT_FRAMES as u64) {
            shared.frame_captured(sequence, &frame(sequence as i64 * 33 * MS));
        }
        let view = SeeThroughView::new(shared, TimingMode::Synchronised);
        let chosen = view.choose(10_000 * MS, Some(2));
        assert!(chosen.unmatched);
        let scene = SceneState::new();
        let lines = view.status_lines(&scene, 10_000 * MS, &chosen);
        assert!(
            lines.iter().any(|(l, _)| l.contains("no longer held")),
            "{lines:?}"
        );
    }

    #[test]
    fn low_latency_shows_the_newest_frame_from_the_pose_predicted_to_now() {
        let view = SeeThroughView::new(fed(), TimingMode::LowLatency);
        let now = 165 * MS + 20 * MS;
        let chosen = view.choose(now, Some(2));
        assert_eq!(chosen.frame.unwrap().sequence, 5);
        let error =
            (chosen.hmd_from_eye.translation.vector - pose_at(now).translation.vector).norm();
        assert!(error < 1e-6, "{error}");
        assert!((chosen.predicted_ahead_s.unwrap() - 0.020).abs() < 1e-9);
    }

    #[test]
    fn the_status_names_connection_registration_latency_and_mode() {
        let shared = fed();
        shared.connection(ConnectionState::Connected {
            session_id: "or-1".to_owned(),
            resumed: false,
        });
        let view = SeeThroughView::new(Arc::clone(&shared), TimingMode::Synchronised);
        let chosen = view.choose(200 * MS, Some(2));
        let scene = SceneState::new();
        let lines: Vec<String> = view
            .status_lines(&scene, 200 * MS, &chosen)
            .into_iter()
            .map(|(l, _)| l)
            .collect();
        assert_eq!(lines[0], "server: connected, session or-1");
        assert_eq!(lines[1], "registration: unknown (reference not seen)");
        assert_eq!(
            lines[2],
            "latency: answer 80 ms after capture, drawn 134 ms after"
        );
        assert_eq!(lines[3], "display: synchronised, frame 2");
        shared.connection(ConnectionState::Disconnected {
            reason: "timed out".to_owned(),
        });
        let lines = view.status_lines(&scene, 200 * MS, &chosen);
        assert_eq!(lines[0].0, "server: connection lost: timed out");
    }

    #[test]
    fn a_dropped_link_stays_down_with_its_reason_until_joined_again() {
        let shared = fed();
        let link = |state: ConnectionState| {
            shared.connection(state);
            shared.inputs.link.load().map(|l| (*l).clone())
        };
        let down = |reason: &str| {
            Some(ServerLink::Down {
                reason: reason.to_owned(),
            })
        };
        assert_eq!(
            link(ConnectionState::Connecting { attempt: 1 }),
            Some(ServerLink::Connecting)
        );
        assert_eq!(
            link(ConnectionState::Connecting { attempt: 2 }),
            down("unreachable (attempt 2)")
        );
        let joined = ConnectionState::Connected {
            session_id: "or-1".to_owned(),
            resumed: false,
        };
        assert_eq!(link(joined.clone()), Some(ServerLink::Connected));
        let lost = ConnectionState::Disconnected {
            reason: "timed out".to_owned(),
        };
        assert_eq!(link(lost), down("connection lost: timed out"));
        assert_eq!(
            link(ConnectionState::Connecting { attempt: 1 }),
            down("connection lost: timed out; reconnecting (attempt 1)")
        );
        assert_eq!(
            link(ConnectionState::Connecting { attempt: 2 }),
            down("connection lost: timed out; reconnecting (attempt 2)")
        );
        assert_eq!(link(joined), Some(ServerLink::Connected));
        assert_eq!(
            link(ConnectionState::Connecting { attempt: 1 }),
            Some(ServerLink::Connecting),
            "joined again: the old reason is gone"
        );
        let refused = ConnectionState::Refused {
            reason: "wrong token".to_owned(),
        };
        assert_eq!(link(refused), down("refused: wrong token"));
    }

    #[test]
    fn a_failed_verification_marks_its_tool_until_the_tool_passes_again() {
        let inputs = SharedInputs::new();
        let shared = SeeThrough::new(intrinsics(), inputs.clone());
        let record = |tool: &str, within: bool| surgnav_core::session::VerificationRecord {
            landmark_id: "nasion".into(),
            tool_id: tool.into(),
            error_mm: if within { 0.8 } else { 4.2 },
            tolerance_mm: 2.0,
            within_tolerance: within,
            device_id: "hl2-b".into(),
            completed_unix_ms: 1,
        };
        let untrusted = || -> Vec<String> {
            inputs
                .untrusted_tools
                .load()
                .map(|tools| tools.iter().map(|t| t.tool_id.clone()).collect())
                .unwrap_or_default()
        };
        shared.notice(&SessionNotice::VerificationFailed(record("pointer", false)));
        shared.notice(&SessionNotice::VerificationFailed(record(
            "catheter", false,
        )));
        assert_eq!(untrusted(), ["catheter", "pointer"]);
        // Another tool passing changes nothing for the pointer.
        shared.notice(&SessionNotice::VerificationPassed(record("catheter", true)));
        assert_eq!(untrusted(), ["pointer"]);
        shared.notice(&SessionNotice::VerificationPassed(record("pointer", true)));
        assert!(untrusted().is_empty());
    }

    #[test]
    fn the_server_s_alarms_are_replaced_by_its_newest_list() {
        let inputs = SharedInputs::new();
        let shared = SeeThrough::new(intrinsics(), inputs.clone());
        let alarms = || inputs.server_alarms.load().map(|a| (*a).clone());
        assert_eq!(alarms(), None);
        shared.notice(&SessionNotice::ServerAlarms(vec![
            "session NOT restored".into(),
            "device NOT restored".into(),
        ]));
        assert_eq!(
            alarms().unwrap(),
            ["session NOT restored", "device NOT restored"]
        );
        // A restarted server without them: they are over.
        shared.notice(&SessionNotice::ServerAlarms(Vec::new()));
        assert_eq!(alarms().unwrap(), Vec::<String>::new());
    }

    #[test]
    fn a_frame_without_a_world_pose_says_the_world_is_lost_and_moves_no_head_pose() {
        let inputs = SharedInputs::new();
        let shared = SeeThrough::new(intrinsics(), inputs.clone());
        shared.frame_captured(1, &frame(10 * MS));
        assert_eq!(inputs.world.load().as_deref(), None, "tracked: not said");
        let head = inputs.head.load().unwrap();
        let lost = CapturedFrame {
            hmd_from_camera: Isometry3::identity(),
            world_tracking: FrameWorldTracking::Lost,
            ..frame(20 * MS)
        };
        shared.frame_captured(2, &lost);
        assert_eq!(inputs.world.load().as_deref(), Some(&WorldTracking::Lost));
        assert_eq!(*inputs.head.load().unwrap(), *head, "the head pose stays");
        assert_eq!(shared.recent_frames().unwrap().len(), 1);
        shared.frame_captured(3, &frame(30 * MS));
        assert_eq!(
            inputs.world.load().as_deref(),
            Some(&WorldTracking::Tracked)
        );
        assert_eq!(inputs.head.load().unwrap().time_ns, 30 * MS);
    }
}
