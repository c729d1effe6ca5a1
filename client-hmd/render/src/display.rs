//! The display-rate loop's inputs and its per-frame step.
//!
//! The network side and the head tracker *write* the newest value into [`Latest`] cells (an
//! atomic pointer swap, `arc-swap`); the render loop *reads* the newest value at the start of
//! each frame. Nothing the render loop does can wait on the network: reading a cell never
//! blocks, and operator changes are taken with `try_lock` (a change that finds the queue busy
//! is applied on a later frame).
//!
//! Server answers age on the headset: an update says what was true at its frame's capture time.
//! [`age_update`] turns it into what is true *now* (headset clock): a body reported tracked stays
//! tracked while the update is fresh (`stale_after_s`), then counts as extended, with its age
//! since it was last seen, and is dropped to lost as its configured policy says. So a network
//! stall shows as extended, then lost, exactly as a hidden marker would, while head motion (the
//! newest head pose) keeps the world-fixed overlay in place.
//!
//! Each frame also says why the view as a whole cannot be trusted ([`Degraded`], the red banner,
//! one line per reason), from what the headset itself knows: no answer from the server (none
//! yet, or none within the silence cap), the link to the server down ([`ServerLink`], written by
//! the client), the headset's world tracking lost ([`WorldTracking`], written by the platform,
//! or no head pose within [`DEFAULT_HEAD_SILENCE_CAP_S`]), the server's standing alarms (as the
//! server last listed them to the headset), the patient reference hidden (its
//! aged state), and no registration in force (the reference has a pose but the answer carries
//! no `hmd_from_image`). Without an answer within the cap or without world tracking, every body
//! is lost and nothing is drawn as known.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

use arc_swap::ArcSwapOption;
use nalgebra::Isometry3;
use surgnav_config::TrackingPolicy;
use surgnav_core::session::PlannedPointList;
use surgnav_core::update::{TrackingState, TrackingUpdate};

use crate::scene::{Appearance, GuidanceTolerance, ItemKind, SceneState};

const NS_PER_S: f64 = 1e9;

/// Default freshness of an update: about three camera frames at 30 Hz. Past it, bodies the update
/// reported tracked are shown as extended.
pub const DEFAULT_STALE_AFTER_S: f64 = 0.1;

/// Longest the headset draws from one update without a newer one, s. Past it every body is
/// lost, whatever its policy, and the view shows why: a held pose is the server's judgement
/// while it answers; with no answers nothing is known about the patient or the tools.
pub const DEFAULT_SILENCE_CAP_S: f64 = 1.0;

/// Longest the headset draws without a newer head pose, s: past it the world-locked overlay
/// cannot be placed (the head tracker, or the camera that carries the pose, has stopped) and
/// everything is withdrawn as when the headset says its world tracking is lost.
pub const DEFAULT_HEAD_SILENCE_CAP_S: f64 = 0.5;

/// A latest-value cell: writers replace, readers take the newest, nobody waits.
#[derive(Debug)]
pub struct Latest<T> {
    cell: ArcSwapOption<T>,
}

impl<T> Default for Latest<T> {
    fn default() -> Self {
        Self {
            cell: ArcSwapOption::empty(),
        }
    }
}

impl<T> Latest<T> {
    /// Replaces the value.
    pub fn store(&self, value: T) {
        self.cell.store(Some(Arc::new(value)));
    }

    /// The newest value, if any was stored.
    pub fn load(&self) -> Option<Arc<T>> {
        self.cell.load_full()
    }
}

/// A head pose and the headset-clock time it is for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadPose {
    /// Headset clock, ns (the clock of `capture_time_ns`).
    pub time_ns: i64,
    /// The head (OpenCV axes: +x towards the right eye, +y down, +z forward) in the headset's
    /// world, mm.
    pub hmd_from_head: Isometry3<f64>,
}

/// A change to the scene's appearance, from the operator or the wearer.
#[derive(Debug, Clone, PartialEq)]
pub enum SceneChange {
    /// Replace an item's appearance.
    Appearance {
        /// The item's kind.
        kind: ItemKind,
        /// The item's name.
        name: String,
        /// Its new appearance.
        appearance: Appearance,
    },
    /// Show or hide an item.
    Visible {
        /// The item's kind.
        kind: ItemKind,
        /// The item's name.
        name: String,
        /// Shown.
        visible: bool,
    },
    /// Guide to this trajectory (`None`: the nearest).
    ActiveTrajectory(Option<String>),
    /// The guidance tolerance.
    Tolerance(GuidanceTolerance),
}

/// The client's link to the server, as the network side last saw it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ServerLink {
    /// Joining for the first time.
    Connecting,
    /// Joined: answers may come.
    Connected,
    /// No link (dropped, unreachable, refused, stopped): no answer will come until it is back.
    Down {
        /// Why, in words (shown on the banner).
        reason: String,
    },
}

/// What the headset's own world tracking (its SLAM) says, written by the platform that knows
/// (OpenXR's view state flags; a headset app's tracking callback).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WorldTracking {
    /// The head's pose in the world is known.
    Tracked,
    /// The headset lost its world: head poses (and everything placed in its world) are wrong.
    Lost,
}

/// Why the view as a whole cannot be trusted, most severe first (see the module
/// documentation). Each is one line of the red banner.
#[derive(Debug, Clone, PartialEq)]
pub enum Degraded {
    /// No update has arrived: nothing is tracked.
    NoServerAnswerYet,
    /// The newest update is older than the silence cap: the overlay is withdrawn.
    ServerSilent {
        /// Since the newest update's capture, s.
        age_s: f64,
    },
    /// The client has no link to the server.
    ServerDown {
        /// Why.
        reason: String,
    },
    /// The headset says it lost its world tracking: the overlay is withdrawn.
    WorldTrackingLost,
    /// No head pose within the head silence cap: the overlay is withdrawn.
    NoHeadPose {
        /// Since the newest head pose, s.
        age_s: f64,
    },
    /// The patient reference is not seen: the model is held (extended) or withdrawn (lost).
    ReferenceHidden {
        /// The reference body.
        body: String,
        /// Its state now.
        state: TrackingState,
    },
    /// The reference is seen but no registration is in force: no model, landmark or trajectory.
    RegistrationNotInForce,
    /// An alarm the server raised and keeps (a state file it set aside at start): the operator
    /// must act on it; shown on every headset until the server no longer lists it.
    ServerAlarm(String),
    /// A tool failed its verification: its tip is not to be trusted until it passes again.
    ToolFailedVerification(UntrustedTool),
}

/// A tool whose last verification failed, as the session told every headset.
#[derive(Debug, Clone, PartialEq)]
pub struct UntrustedTool {
    pub tool_id: String,
    pub landmark_id: String,
    pub error_mm: f64,
    pub tolerance_mm: f64,
}

impl Degraded {
    /// Whether this reason alone withdraws the whole overlay (every body lost).
    pub fn withdraws_overlay(&self) -> bool {
        matches!(
            self,
            Degraded::NoServerAnswerYet
                | Degraded::ServerSilent { .. }
                | Degraded::WorldTrackingLost
                | Degraded::NoHeadPose { .. }
        )
    }
}

impl std::fmt::Display for Degraded {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Degraded::NoServerAnswerYet => write!(f, "NO SERVER ANSWER YET: nothing is tracked"),
            Degraded::ServerSilent { age_s } => {
                write!(f, "NO SERVER ANSWER FOR {age_s:.1} s: overlay withdrawn")
            }
            Degraded::ServerDown { reason } => write!(f, "NO SERVER: {reason}"),
            Degraded::WorldTrackingLost => {
                write!(f, "HEADSET LOST ITS WORLD TRACKING: overlay withdrawn")
            }
            Degraded::NoHeadPose { age_s } => {
                write!(f, "NO HEAD POSE FOR {age_s:.1} s: overlay withdrawn")
            }
            Degraded::ReferenceHidden { body, state } => match state {
                TrackingState::Extended { age_s } => {
                    write!(f, "REFERENCE {body} HIDDEN {age_s:.1} s: model held")
                }
                _ => write!(f, "REFERENCE {body} HIDDEN: model withdrawn"),
            },
            Degraded::RegistrationNotInForce => {
                write!(f, "REGISTRATION NOT IN FORCE: no model shown")
            }
            Degraded::ServerAlarm(alarm) => write!(f, "SERVER ALARM: {alarm}"),
            Degraded::ToolFailedVerification(tool) => write!(
                f,
                "TOOL {} FAILED VERIFICATION ({:.1} mm > {:.1} mm at {}): do not trust its tip",
                tool.tool_id, tool.error_mm, tool.tolerance_mm, tool.landmark_id
            ),
        }
    }
}

/// What the render loop reads each frame; shared (`Arc`) with the network side, the head tracker
/// and the operator.
#[derive(Debug, Default)]
pub struct SharedInputs {
    /// The newest head pose.
    pub head: Latest<HeadPose>,
    /// The newest tracking update from the server.
    pub tracking: Latest<TrackingUpdate>,
    /// The client's link to the server (unset: not known, judged by the answers alone).
    pub link: Latest<ServerLink>,
    /// The headset's world tracking (unset: tracked, unless head poses stop).
    pub world: Latest<WorldTracking>,
    /// Tools whose last verification failed (unset or empty: none).
    pub untrusted_tools: Latest<Vec<UntrustedTool>>,
    /// The server's standing alarms, as it last listed them (unset or empty: none).
    pub server_alarms: Latest<Vec<String>>,
    /// The point lists the operator accepted from a planning peer, as the server last listed
    /// them (unset: none yet); drawn in image space.
    pub planned_points: Latest<Vec<PlannedPointList>>,
    changes: Mutex<Vec<SceneChange>>,
}

impl SharedInputs {
    /// A new shared handle.
    pub fn new() -> Arc<Self> {
        Arc::new(Self::default())
    }

    /// Queues a scene change for the next frame that can take it.
    pub fn push_change(&self, change: SceneChange) {
        match self.changes.lock() {
            Ok(mut queue) => queue.push(change),
            Err(poisoned) => poisoned.into_inner().push(change),
        }
    }

    /// Takes the queued changes if the queue is free right now (never waits).
    fn try_take_changes(&self) -> Vec<SceneChange> {
        match self.changes.try_lock() {
            Ok(mut queue) => std::mem::take(&mut *queue),
            Err(_) => Vec::new(),
        }
    }

    /// The change queue's lock, for tests that stall a writer.
    #[doc(hidden)]
    pub fn changes_lock(&self) -> std::sync::MutexGuard<'_, Vec<SceneChange>> {
        match self.changes.lock() {
            Ok(guard) => guard,
            Err(poisoned) => poisoned.into_inner(),
        }
    }
}

/// A headset clock.
pub trait Clock: Send {
    /// Now, headset clock, ns.
    fn now_ns(&self) -> i64;
}

/// The process's monotonic clock, offset to the headset clock's epoch.
#[derive(Debug, Clone, Copy)]
pub struct MonotonicClock {
    start: std::time::Instant,
    start_ns: i64,
}

impl MonotonicClock {
    /// A clock reading `start_ns` now.
    pub fn starting_at(start_ns: i64) -> Self {
        Self {
            start: std::time::Instant::now(),
            start_ns,
        }
    }
}

impl Clock for MonotonicClock {
    fn now_ns(&self) -> i64 {
        let elapsed = i64::try_from(self.start.elapsed().as_nanos()).unwrap_or(i64::MAX);
        self.start_ns.saturating_add(elapsed)
    }
}

/// The state a body had at `update`'s capture, aged to `now_ns` under its policy.
fn aged_state(
    state: TrackingState,
    capture_time_ns: i64,
    now_ns: i64,
    policy: TrackingPolicy,
    stale_after_s: f64,
) -> TrackingState {
    let since_capture_s = (now_ns.saturating_sub(capture_time_ns)).max(0) as f64 / NS_PER_S;
    let age_s = match state {
        TrackingState::Tracked if since_capture_s <= stale_after_s => {
            return TrackingState::Tracked;
        }
        TrackingState::Tracked => since_capture_s,
        TrackingState::Extended { age_s } => age_s + since_capture_s,
        TrackingState::Lost { age_s } => {
            return TrackingState::Lost {
                age_s: age_s + since_capture_s,
            };
        }
    };
    let held = match policy {
        TrackingPolicy::Hold => true,
        TrackingPolicy::HoldFor { duration_s } => age_s <= duration_s,
        TrackingPolicy::Drop => false,
    };
    if held {
        TrackingState::Extended { age_s }
    } else {
        TrackingState::Lost { age_s }
    }
}

/// `update` as it stands at `now_ns` (see the module documentation): states aged under each
/// body's policy (`Hold` for bodies not in `policies`), poses dropped where a body turned lost,
/// tools following their body, and the registration dropped when `image_body` turned lost.
/// An update older than `silence_cap_s` leaves everything lost, whatever the policies.
pub fn age_update(
    update: &TrackingUpdate,
    now_ns: i64,
    policies: &BTreeMap<String, TrackingPolicy>,
    image_body: Option<&str>,
    stale_after_s: f64,
    silence_cap_s: f64,
) -> TrackingUpdate {
    let silent = update_age_s(update, now_ns) > silence_cap_s;
    aged_update(update, now_ns, policies, image_body, stale_after_s, silent)
}

/// [`age_update`] with the withdrawal decided by the caller: `withdraw` leaves everything lost.
fn aged_update(
    update: &TrackingUpdate,
    now_ns: i64,
    policies: &BTreeMap<String, TrackingPolicy>,
    image_body: Option<&str>,
    stale_after_s: f64,
    withdraw: bool,
) -> TrackingUpdate {
    let policies = if withdraw {
        &policies
            .keys()
            .chain(update.bodies.iter().map(|b| &b.body_id))
            .map(|b| (b.clone(), TrackingPolicy::Drop))
            .collect()
    } else {
        policies
    };
    // Withdrawn: even a fresh answer counts as unseen (and so, under `Drop`, lost).
    let stale_after_s = if withdraw {
        f64::NEG_INFINITY
    } else {
        stale_after_s
    };
    let mut aged = update.clone();
    if withdraw {
        aged.hmd_from_image = None;
    }
    let mut states: BTreeMap<&str, TrackingState> = BTreeMap::new();
    for body in &mut aged.bodies {
        let policy = policies
            .get(&body.body_id)
            .copied()
            .unwrap_or(TrackingPolicy::Hold);
        body.state = aged_state(
            body.state,
            update.capture_time_ns,
            now_ns,
            policy,
            stale_after_s,
        );
        if matches!(body.state, TrackingState::Lost { .. }) {
            body.hmd_from_body = None;
        }
    }
    for body in &aged.bodies {
        states.insert(body.body_id.as_str(), body.state);
    }
    for tool in &mut aged.tools {
        let policy = policies
            .get(&tool.body_id)
            .copied()
            .unwrap_or(TrackingPolicy::Hold);
        tool.state = states
            .get(tool.body_id.as_str())
            .copied()
            .unwrap_or_else(|| {
                aged_state(
                    tool.state,
                    update.capture_time_ns,
                    now_ns,
                    policy,
                    stale_after_s,
                )
            });
        if matches!(tool.state, TrackingState::Lost { .. }) {
            tool.hmd_from_tip = None;
        }
    }
    if let Some(image_body) = image_body {
        if matches!(states.get(image_body), Some(TrackingState::Lost { .. })) {
            aged.hmd_from_image = None;
        }
    }
    aged
}

/// How long ago, s, the update's frame was captured (headset clock).
pub fn update_age_s(update: &TrackingUpdate, now_ns: i64) -> f64 {
    (now_ns.saturating_sub(update.capture_time_ns)).max(0) as f64 / NS_PER_S
}

/// What one frame used.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameInputs {
    /// The frame's time, headset clock, ns.
    pub now_ns: i64,
    /// The head pose drawn with (the newest), if any has arrived.
    pub head: Option<HeadPose>,
    /// Sequence of the tracking update drawn with (the newest), if any has arrived.
    pub update_sequence: Option<u64>,
    /// Changes applied this frame.
    pub changes_applied: usize,
    /// Why the view cannot be trusted this frame, most severe first (empty: nothing known is
    /// wrong).
    pub degraded: Vec<Degraded>,
}

/// The per-frame step of the display loop: reads the newest inputs, ages the tracking, applies
/// queued changes, and leaves the scene ready to draw. Renderer-agnostic (the window, OpenXR and
/// benchmarks all use it).
pub struct FrameLoop {
    scene: SceneState,
    inputs: Arc<SharedInputs>,
    clock: Box<dyn Clock>,
    policies: BTreeMap<String, TrackingPolicy>,
    image_body: Option<String>,
    /// Freshness of an update (s); see [`DEFAULT_STALE_AFTER_S`].
    pub stale_after_s: f64,
    /// See [`DEFAULT_SILENCE_CAP_S`].
    pub silence_cap_s: f64,
    /// See [`DEFAULT_HEAD_SILENCE_CAP_S`].
    pub head_silence_cap_s: f64,
    /// The planned points the scene holds (to rebuild them only when new ones come).
    planned_points: Option<Arc<Vec<PlannedPointList>>>,
}

impl std::fmt::Debug for FrameLoop {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FrameLoop")
            .field("stale_after_s", &self.stale_after_s)
            .finish_non_exhaustive()
    }
}

impl FrameLoop {
    /// A loop over `scene` (its bodies' policies and registration body are taken from it).
    pub fn new(scene: SceneState, inputs: Arc<SharedInputs>, clock: Box<dyn Clock>) -> Self {
        let policies = scene.bodies().map(|b| (b.name.clone(), b.policy)).collect();
        let image_body = scene
            .bodies()
            .find(|b| b.kind == "patient_reference")
            .map(|b| b.name.clone());
        Self {
            scene,
            inputs,
            clock,
            policies,
            image_body,
            stale_after_s: DEFAULT_STALE_AFTER_S,
            silence_cap_s: DEFAULT_SILENCE_CAP_S,
            head_silence_cap_s: DEFAULT_HEAD_SILENCE_CAP_S,
            planned_points: None,
        }
    }

    /// The shared inputs.
    pub fn inputs(&self) -> &Arc<SharedInputs> {
        &self.inputs
    }

    /// The scene as of the last [`FrameLoop::step`].
    pub fn scene(&self) -> &SceneState {
        &self.scene
    }

    /// The scene, for changes made on the render thread itself.
    pub fn scene_mut(&mut self) -> &mut SceneState {
        &mut self.scene
    }

    /// Starts a frame: newest head pose and update, aged to now (withdrawn when the server is
    /// silent or the world is lost); why the view is degraded; queued changes applied.
    pub fn step(&mut self) -> FrameInputs {
        let now_ns = self.clock.now_ns();
        let head = self.inputs.head.load().map(|h| *h);
        let update = self.inputs.tracking.load();
        let mut degraded = Vec::new();
        let age_s = update.as_ref().map(|u| update_age_s(u, now_ns));
        match age_s {
            None => degraded.push(Degraded::NoServerAnswerYet),
            Some(age_s) if age_s > self.silence_cap_s => {
                degraded.push(Degraded::ServerSilent { age_s });
            }
            Some(_) => {}
        }
        if let Some(ServerLink::Down { reason }) = self.inputs.link.load().as_deref() {
            degraded.push(Degraded::ServerDown {
                reason: reason.clone(),
            });
        }
        if self.inputs.world.load().as_deref() == Some(&WorldTracking::Lost) {
            degraded.push(Degraded::WorldTrackingLost);
        } else if let Some(head) = &head {
            let age_s = (now_ns.saturating_sub(head.time_ns)).max(0) as f64 / NS_PER_S;
            if age_s > self.head_silence_cap_s {
                degraded.push(Degraded::NoHeadPose { age_s });
            }
        }
        // The server's alarms come before the patient's and the tools' states: each is a
        // problem nobody at the headset can fix, and the operator must hear of it.
        if let Some(alarms) = self.inputs.server_alarms.load() {
            degraded.extend(alarms.iter().cloned().map(Degraded::ServerAlarm));
        }
        if let Some(tools) = self.inputs.untrusted_tools.load() {
            degraded.extend(tools.iter().cloned().map(Degraded::ToolFailedVerification));
        }
        let withdraw = degraded.iter().any(Degraded::withdraws_overlay);
        if let Some(update) = &update {
            let aged = aged_update(
                update,
                now_ns,
                &self.policies,
                self.image_body.as_deref(),
                self.stale_after_s,
                withdraw,
            );
            // The patient's state, judged only while answers come and the world is known
            // (otherwise it follows from the reasons above).
            if !withdraw {
                degraded.extend(self.patient_degraded(update, &aged));
            }
            self.scene.apply_update(&aged);
        }
        self.scene
            .set_alarms(degraded.iter().map(ToString::to_string).collect());
        if let Some(points) = self.inputs.planned_points.load() {
            if !self
                .planned_points
                .as_ref()
                .is_some_and(|shown| Arc::ptr_eq(shown, &points))
            {
                for error in self.scene.set_planned_points(&points) {
                    tracing::warn!("planned point not shown: {error}");
                }
                self.planned_points = Some(points);
            }
        }
        let changes = self.inputs.try_take_changes();
        let changes_applied = changes.len();
        for change in changes {
            self.apply_change(change);
        }
        FrameInputs {
            now_ns,
            head,
            update_sequence: update.map(|u| u.frame_sequence),
            changes_applied,
            degraded,
        }
    }

    /// The reference hidden, or seen without a registration in force (`update` as received,
    /// `aged` as it stands now).
    fn patient_degraded(&self, update: &TrackingUpdate, aged: &TrackingUpdate) -> Option<Degraded> {
        let image_body = self.image_body.as_deref()?;
        let now = aged.bodies.iter().find(|b| b.body_id == image_body);
        match now.map(|b| b.state) {
            Some(TrackingState::Tracked) => {}
            Some(state) => {
                return Some(Degraded::ReferenceHidden {
                    body: image_body.to_owned(),
                    state,
                });
            }
            // Not reported: the server does not know it, nothing is seen of the patient.
            None => {
                return Some(Degraded::ReferenceHidden {
                    body: image_body.to_owned(),
                    state: TrackingState::Lost { age_s: 0.0 },
                });
            }
        }
        let reference_posed = update
            .bodies
            .iter()
            .any(|b| b.body_id == image_body && b.hmd_from_body.is_some());
        (reference_posed && update.hmd_from_image.is_none())
            .then_some(Degraded::RegistrationNotInForce)
    }

    fn apply_change(&mut self, change: SceneChange) {
        let result = match change {
            SceneChange::Appearance {
                kind,
                name,
                appearance,
            } => match self.scene.find(kind, &name) {
                Some(id) => self.scene.set_appearance(id, appearance),
                None => {
                    tracing::warn!(?kind, name, "appearance change for an unknown item");
                    Ok(())
                }
            },
            SceneChange::Visible {
                kind,
                name,
                visible,
            } => match self.scene.find(kind, &name) {
                Some(id) => self.scene.update_appearance(id, |a| a.visible = visible),
                None => {
                    tracing::warn!(?kind, name, "visibility change for an unknown item");
                    Ok(())
                }
            },
            SceneChange::ActiveTrajectory(name) => {
                let id = name.and_then(|n| self.scene.find(ItemKind::Trajectory, &n));
                self.scene.set_active_trajectory(id)
            }
            SceneChange::Tolerance(tolerance) => {
                self.scene.set_tolerance(tolerance);
                Ok(())
            }
        };
        if let Err(error) = result {
            tracing::warn!(%error, "scene change refused");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: i64 = 1_000_000;

    fn check(state: TrackingState, since_ms: i64, policy: TrackingPolicy, expected: TrackingState) {
        let aged = aged_state(state, 1_000 * MS, 1_000 * MS + since_ms * MS, policy, 0.1);
        match (aged, expected) {
            (TrackingState::Extended { age_s: a }, TrackingState::Extended { age_s: b })
            | (TrackingState::Lost { age_s: a }, TrackingState::Lost { age_s: b }) => {
                assert!((a - b).abs() < 1e-9, "{aged:?} vs {expected:?}");
            }
            _ => assert_eq!(aged, expected),
        }
    }

    #[test]
    fn fresh_tracked_stays_tracked_then_ages_under_its_policy() {
        let hold_for = TrackingPolicy::HoldFor { duration_s: 0.2 };
        check(TrackingState::Tracked, 50, hold_for, TrackingState::Tracked);
        check(
            TrackingState::Tracked,
            150,
            hold_for,
            TrackingState::Extended { age_s: 0.15 },
        );
        check(
            TrackingState::Tracked,
            250,
            hold_for,
            TrackingState::Lost { age_s: 0.25 },
        );
        check(
            TrackingState::Tracked,
            60_000,
            TrackingPolicy::Hold,
            TrackingState::Extended { age_s: 60.0 },
        );
        check(
            TrackingState::Tracked,
            150,
            TrackingPolicy::Drop,
            TrackingState::Lost { age_s: 0.15 },
        );
    }

    #[test]
    fn reported_ages_keep_growing_on_the_headset() {
        let hold_for = TrackingPolicy::HoldFor { duration_s: 0.5 };
        check(
            TrackingState::Extended { age_s: 0.3 },
            100,
            hold_for,
            TrackingState::Extended { age_s: 0.4 },
        );
        check(
            TrackingState::Extended { age_s: 0.3 },
            300,
            hold_for,
            TrackingState::Lost { age_s: 0.6 },
        );
        check(
            TrackingState::Lost { age_s: 1.0 },
            10,
            TrackingPolicy::Hold,
            TrackingState::Lost { age_s: 1.01 },
        );
    }

    #[test]
    fn a_held_body_is_lost_once_the_server_is_silent_past_the_cap() {
        use surgnav_core::update::{BodyUpdate, PoseQuality};
        let update = TrackingUpdate {
            frame_sequence: 1,
            capture_time_ns: 1_000 * MS,
            hmd_from_image: Some(Isometry3::identity()),
            bodies: vec![BodyUpdate {
                body_id: "reference".to_owned(),
                state: TrackingState::Extended { age_s: 0.2 },
                hmd_from_body: Some(Isometry3::identity()),
                quality: PoseQuality::default(),
            }],
            tools: Vec::new(),
            timings: Default::default(),
            frames_dropped: 0,
            server_receive_ns: 0,
            server_send_ns: 0,
            camera_world_pose: Default::default(),
        };
        let policies = BTreeMap::from([("reference".to_owned(), TrackingPolicy::Hold)]);
        let at = |since_ms: i64| {
            age_update(
                &update,
                (1_000 + since_ms) * MS,
                &policies,
                Some("reference"),
                0.1,
                1.0,
            )
        };
        let within = at(900);
        assert!(matches!(
            within.bodies[0].state,
            TrackingState::Extended { .. }
        ));
        assert!(within.hmd_from_image.is_some());
        let past = at(1_100);
        assert!(
            matches!(past.bodies[0].state, TrackingState::Lost { .. }),
            "{past:?}"
        );
        assert!(past.bodies[0].hmd_from_body.is_none());
        assert!(past.hmd_from_image.is_none(), "no model without a server");
    }
}
