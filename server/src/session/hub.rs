//! The session shell: each session's [`NavigationSession`] behind a lock,
//! the per-headset processor that feeds it raw measurements and applies
//! what it established, watchers of steps and tracking, persistence, and
//! the commands operators (gRPC) and wearers (control stream) send.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::Duration;

use surgnav_proto::clock::UnixClock;

use nalgebra::Isometry3;
use surgnav_config::Application;
use surgnav_core::camera::Intrinsics;
use surgnav_core::frame::{CameraFrame, WorldTracking};
use surgnav_core::session::{
    ActiveRegistration, CalibrationRecord, CaptureLandmark, CaseRecord, LandmarkRecord, Method,
    Nudge, Outcome, PlannedPointList, RegistrationRecord, SessionNotice, SessionRecord,
    StartCalibration, StepKind, StepPhase, StepStatus, VerificationRecord,
};
use surgnav_core::update::TrackingUpdate;
use surgnav_vision::TrackerOptions;
use tokio::sync::{broadcast, watch};
use tracing::{error, info, warn};

use super::audit::{Actor, AuditEntry, AuditLog, record_digest};
use super::device_hub::{DeviceCell, DeviceStepConfig, Devices};
use super::state::{
    CameraObservation, NavigationSession, Observation, Resumed, SessionConfig, SessionError,
    StepOptions,
};
use super::store::SessionStore;
use crate::devices::DeviceRegistry;
use crate::pipeline::{Pipeline, PipelineError};
use crate::stream::{FrameError, FrameProcessor};

/// Tracking updates kept for a slow watcher before it lags.
const UPDATE_QUEUE: usize = 256;

/// Notices kept for a headset that has not taken them yet (they are rare: a few per case).
const NOTICE_QUEUE: usize = 32;

/// How often a session file whose write failed is written again.
const SAVE_RETRY: Duration = Duration::from_secs(2);

/// One session: its state, its watchers, its file.
pub struct SessionCell {
    state: Mutex<NavigationSession>,
    /// Bumped whenever a step progresses or something is established.
    progress: watch::Sender<u64>,
    updates: broadcast::Sender<(String, TrackingUpdate)>,
    /// What the session's headsets are told unasked.
    notices: broadcast::Sender<SessionNotice>,
    /// Point lists the operator accepted from a planning peer, in acceptance order (for this
    /// server's run, like the proposals they were).
    store: Option<SessionStore>,
    /// What was last written, to write only changes.
    saved: Mutex<Option<SessionRecord>>,
    /// Why the last write of the session file failed, and when (clock ns): an alarm in every
    /// snapshot, and retried by the ticker, until a write succeeds.
    save_failure: Mutex<Option<(String, i64)>>,
    /// The server's alarms the session's headsets were last told of, so that a change (a save
    /// failing, or succeeding again) reaches their banners without a rejoin.
    told_alarms: Mutex<Vec<String>>,
    /// Who changed what ([`super::audit`]).
    audit: Mutex<AuditLog>,
    clock: UnixClock,
}

impl SessionCell {
    pub(crate) fn state(&self) -> MutexGuard<'_, NavigationSession> {
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Appends to the audit trail; a trail that cannot be written is logged loudly (the
    /// change itself is already in force and saved).
    fn audit(&self, actor: Actor, action: String, before: String, after: String) {
        let unix_ms = u64::try_from(self.clock.now_ns() / 1_000_000).unwrap_or(0);
        let mut audit = self.audit.lock().unwrap_or_else(PoisonError::into_inner);
        if let Err(e) = audit.append(unix_ms, actor, action, before, after) {
            error!("audit trail not written: {e}");
        }
    }

    /// The audit trail so far.
    pub fn audit_entries(&self) -> Vec<AuditEntry> {
        self.audit
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .entries()
            .to_vec()
    }

    fn changed(&self) {
        self.progress.send_modify(|n| *n += 1);
    }

    /// Writes the session file when the record changed. A failed write is an error for the
    /// caller to report: the change is in force for this run but not kept; the session is
    /// marked unsaved (an alarm) and the ticker retries.
    fn persist(&self) -> Result<(), SessionError> {
        let Some(store) = &self.store else {
            return Ok(());
        };
        // The writer's lock before the copy: two changes saved at once are written in the order
        // they were made, never an older copy over a newer one.
        let mut saved = self.saved.lock().unwrap_or_else(PoisonError::into_inner);
        let record = self.state().record().clone();
        if saved.as_ref() == Some(&record) {
            return Ok(());
        }
        let written = store.save(&record);
        self.note_save(written.as_ref().map(|_| ()).map_err(ToString::to_string));
        match written {
            Ok(_) => {
                *saved = Some(record);
                Ok(())
            }
            Err(e) => {
                error!(session = %record.session_id, "session not saved: {e}");
                Err(SessionError::NotKept {
                    what: "in force for this run, but the session file was not written",
                    reason: e.to_string(),
                })
            }
        }
    }

    fn note_save(&self, written: Result<(), String>) {
        let mut failure = self
            .save_failure
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        *failure = written.err().map(|reason| (reason, self.clock.now_ns()));
    }

    /// The unsaved-state alarm, while the last write failed.
    fn save_alarm(&self, session_id: &str) -> Option<String> {
        let failure = self
            .save_failure
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        failure.as_ref().map(|(reason, _)| {
            format!(
                "session {session_id:?} is NOT saved: {reason}; what is in force is in memory only \
                 (lost if the server stops) and the server retries every {} s",
                SAVE_RETRY.as_secs()
            )
        })
    }

    /// Writes again when the last write failed and `SAVE_RETRY` has passed since.
    fn retry_save(&self, now_ns: i64) {
        let due = self
            .save_failure
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .as_ref()
            .is_some_and(|(_, at_ns)| {
                now_ns.saturating_sub(*at_ns) >= SAVE_RETRY.as_nanos() as i64
            });
        if due && self.persist().is_ok() {
            self.changed();
        }
    }

    fn observe(
        &self,
        device_id: &str,
        capture_time_ns: i64,
        bodies: &[(String, Isometry3<f64>)],
        camera: Option<CameraObservation<'_>>,
    ) {
        let (changed, kept) = {
            let mut state = self.state();
            let observation = Observation {
                device_id,
                capture_time_ns,
                bodies,
                camera,
            };
            let kept = state.results_kept();
            let changed = state.observe(&observation, self.clock.now_ns());
            (changed, state.results_kept() != kept)
        };
        if changed {
            // A failed write is logged by persist; the step's result stays in force and the
            // next change retries the write.
            let _ = self.persist();
            if kept {
                let after = record_digest(self.state().record());
                let before = self
                    .audit
                    .lock()
                    .unwrap_or_else(PoisonError::into_inner)
                    .last_digest();
                self.audit(
                    Actor::Server,
                    "a step's result was kept".to_owned(),
                    before,
                    after,
                );
            }
            self.changed();
        }
    }
}

struct Inner {
    application: Arc<Application>,
    config: SessionConfig,
    tracker_options: TrackerOptions,
    display_smoothing: bool,
    store: Option<SessionStore>,
    /// The application's files as loaded, kept with each case ([`super::case`]).
    application_digest: BTreeMap<String, String>,
    default_session: String,
    sessions: Mutex<BTreeMap<String, Arc<SessionCell>>>,
    clock: UnixClock,
    devices: Devices,
    /// Session files that could not be restored at start (each set aside), one line each:
    /// alarms for the server's lifetime.
    startup_alarms: Mutex<Vec<String>>,
}

/// All sessions of the server; cheap to clone.
#[derive(Clone)]
pub struct SessionHub {
    inner: Arc<Inner>,
    /// Whom changes made through this handle are audited as ([`SessionHub::acting`]).
    actor: Actor,
}

impl std::fmt::Debug for SessionHub {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SessionHub")
            .field("application", &self.inner.application.name)
            .field("default_session", &self.inner.default_session)
            .finish_non_exhaustive()
    }
}

/// The state of one session as the operator sees it.
#[derive(Debug, Clone)]
pub struct Snapshot {
    /// Restored from its file and not in force until the operator resumes its case.
    pub held: bool,
    /// The server's start-up alarms ([`SessionHub::startup_alarms`]).
    pub alarms: Vec<String>,
    /// Captured landmarks whose tool's tip calibration has since been replaced.
    pub stale_landmarks: Vec<String>,
    pub record: SessionRecord,
    pub pending: Option<RegistrationRecord>,
    pub active: Vec<StepStatus>,
    pub file: Option<std::path::PathBuf>,
}

impl SessionHub {
    /// Sessions of `application`, kept under `state_dir` (none: in memory
    /// only, for tests). The default session is loaded from its file if
    /// one was saved; an unreadable file is set aside and reported.
    pub fn new(
        application: Arc<Application>,
        config: SessionConfig,
        tracker_options: TrackerOptions,
        display_smoothing: bool,
        state_dir: Option<&std::path::Path>,
        default_session: &str,
    ) -> Self {
        let device_steps = DeviceStepConfig {
            board: application
                .camera_calibration_board
                .as_ref()
                .map_or(super::device_steps::DEFAULT_BOARD, board_of),
            ..DeviceStepConfig::default()
        };
        let application_digest =
            super::case::application_digest(&application).unwrap_or_else(|e| {
                // Without the files' digest no case can be matched to them: none is restored.
                error!(
                    "cannot digest the application's files ({e}): no saved case will be restored"
                );
                BTreeMap::new()
            });
        let hub = Self {
            actor: Actor::Server,
            inner: Arc::new(Inner {
                application,
                application_digest,
                config,
                tracker_options,
                display_smoothing,
                store: state_dir.map(SessionStore::new),
                default_session: default_session.to_owned(),
                sessions: Mutex::new(BTreeMap::new()),
                clock: UnixClock::new(),
                // Device records live beside the session files.
                devices: Devices::new(
                    state_dir.map_or_else(DeviceRegistry::in_memory, DeviceRegistry::open),
                    device_steps,
                ),
                startup_alarms: Mutex::new(Vec::new()),
            }),
        };
        let cell = hub.open(default_session);
        if let Some(store) = &hub.inner.store {
            match store.load(default_session) {
                Ok(None) => {}
                Ok(Some(record)) => {
                    let restored = cell
                        .state()
                        .restore(record.clone(), &hub.inner.application_digest);
                    match restored {
                        Ok(()) => {
                            *cell.saved.lock().unwrap_or_else(PoisonError::into_inner) =
                                Some(record.clone());
                            let digest = record_digest(&record);
                            cell.audit(
                                Actor::Server,
                                "restored from the session file at start, not in force until resumed".to_owned(),
                                String::new(),
                                digest,
                            );
                            warn!(
                                session = default_session,
                                case = ?record.case.as_ref().map(|c| &c.case_id),
                                calibrations = record.calibrations.len(),
                                landmarks = record.landmarks.len(),
                                registration = record.registration.is_some(),
                                "session restored from its file, NOT in force: the operator resumes its case (surgnav session resume --case ID) or starts a new one"
                            );
                        }
                        Err(e) => hub.set_aside(store, default_session, &e.to_string()),
                    }
                }
                Err(e) => hub.set_aside(store, default_session, &e.to_string()),
            }
        }
        hub
    }

    fn set_aside(&self, store: &SessionStore, session_id: &str, why: &str) {
        let unix_ms = u64::try_from(self.inner.clock.now_ns() / 1_000_000).unwrap_or(0);
        let alarm = match store.set_aside(session_id, unix_ms) {
            Ok(aside) => format!(
                "session {session_id:?} NOT restored: {why}: the file is kept as {} and the session started empty",
                aside.display()
            ),
            Err(e) => format!(
                "session {session_id:?} NOT restored: {why}; and it could not be set aside: {e}"
            ),
        };
        error!(session = session_id, "{alarm}");
        self.inner
            .startup_alarms
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .push(alarm);
    }

    /// What went wrong reading the state directory at start (session and device files set
    /// aside), oldest first: kept for the server's lifetime and shown in every session's
    /// snapshot, so it cannot scroll away in a log.
    pub fn startup_alarms(&self) -> Vec<String> {
        let mut alarms = self
            .inner
            .startup_alarms
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone();
        alarms.extend(self.inner.devices.registry.startup_alarms().iter().cloned());
        alarms
    }

    /// What a headset of `session_id` is told as it joins, before any notice that follows: the
    /// server's alarms (the whole list, empty included, so a headset back from a restarted
    /// server drops alarms that are over) and the accepted point lists, when there are some.
    pub fn standing_notices(&self, session_id: &str) -> Vec<SessionNotice> {
        let Ok(cell) = self.session(session_id) else {
            return vec![SessionNotice::ServerAlarms(self.startup_alarms())];
        };
        let mut notices = vec![SessionNotice::ServerAlarms(self.session_alarms(&cell))];
        let points = cell.state().record().planned_points.clone();
        if !points.is_empty() {
            notices.push(SessionNotice::AcceptedPoints(points));
        }
        notices
    }

    /// The server's alarms as a session sees them: the start's, then the session's own (its
    /// file not saved).
    fn session_alarms(&self, cell: &SessionCell) -> Vec<String> {
        let mut alarms = self.startup_alarms();
        // Named by the session's own id, whatever name the caller reached it by ("" included).
        let session_id = cell.state().session_id().to_owned();
        alarms.extend(cell.save_alarm(&session_id));
        alarms
    }

    /// Tells the session's headsets the server's alarms when they differ from what they were
    /// last told (the whole list: an empty one clears their banners).
    fn tell_alarms(&self, cell: &SessionCell) {
        let alarms = self.session_alarms(cell);
        let mut told = cell
            .told_alarms
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        if *told != alarms {
            // No headset listening is not an error: each is told as it joins.
            let _ = cell
                .notices
                .send(SessionNotice::ServerAlarms(alarms.clone()));
            *told = alarms;
        }
    }

    /// Keeps a point list the operator accepted from a planning peer in the session's record
    /// (saved, audited, part of the case: a new case starts without it) and tells every headset
    /// of the session (each is sent all the lists accepted so far, and draws them).
    pub fn accept_points(
        &self,
        session_id: &str,
        list: PlannedPointList,
    ) -> Result<(), SessionError> {
        let cell = self.session(session_id)?;
        let (before, after, all) = {
            let mut state = cell.state();
            let before = record_digest(state.record());
            let all = state.accept_points(list)?.to_vec();
            (before, record_digest(state.record()), all)
        };
        cell.audit(
            self.actor.clone(),
            format!(
                "keep the accepted point list {} ({} lists in the case)",
                all.last().map_or("", |l| l.proposal_id.as_str()),
                all.len()
            ),
            before,
            after,
        );
        // No headset listening is not an error: each is told as it joins.
        let _ = cell.notices.send(SessionNotice::AcceptedPoints(all));
        cell.changed();
        cell.persist()
    }

    /// The point lists accepted in `session_id`, in acceptance order.
    pub fn accepted_points(&self, session_id: &str) -> Result<Vec<PlannedPointList>, SessionError> {
        Ok(self
            .session(session_id)?
            .state()
            .record()
            .planned_points
            .clone())
    }

    pub fn application(&self) -> &Application {
        &self.inner.application
    }

    /// Sets up the device steps (board, collector, time-offset limits). Call right after
    /// [`Self::new`], before the hub is cloned; on a shared hub it is refused (logged).
    pub fn with_device_steps(mut self, config: DeviceStepConfig) -> Self {
        match Arc::get_mut(&mut self.inner) {
            Some(inner) => inner.devices.config = config,
            None => error!("device step settings ignored: the session hub is already shared"),
        }
        self
    }

    pub(crate) fn tracker_options(&self) -> &TrackerOptions {
        &self.inner.tracker_options
    }

    /// Applies a change to a session's state and saves it (for the device steps).
    pub(crate) fn change_session<T>(
        &self,
        session_id: &str,
        action: String,
        f: impl FnOnce(&mut NavigationSession) -> Result<T, SessionError>,
    ) -> Result<T, SessionError> {
        self.change(session_id, action, f)
    }

    pub(crate) fn devices(&self) -> &Devices {
        &self.inner.devices
    }

    pub(crate) fn now_ns(&self) -> i64 {
        self.inner.clock.now_ns()
    }

    /// The clock every session of this hub reads: give it to the stream server
    /// (`StreamConfig::clock`) so capture, receive and step times share one base.
    pub fn clock(&self) -> UnixClock {
        self.inner.clock
    }

    pub fn default_session(&self) -> &str {
        &self.inner.default_session
    }

    fn open(&self, session_id: &str) -> Arc<SessionCell> {
        let mut sessions = self
            .inner
            .sessions
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        Arc::clone(sessions.entry(session_id.to_owned()).or_insert_with(|| {
            Arc::new(SessionCell {
                state: Mutex::new(NavigationSession::new(
                    session_id,
                    Arc::clone(&self.inner.application),
                    self.inner.config,
                )),
                progress: watch::channel(0).0,
                updates: broadcast::channel(UPDATE_QUEUE).0,
                notices: broadcast::channel(NOTICE_QUEUE).0,
                store: self.inner.store.clone(),
                saved: Mutex::new(None),
                save_failure: Mutex::new(None),
                told_alarms: Mutex::new(Vec::new()),
                audit: Mutex::new(self.open_audit(session_id)),
                clock: self.inner.clock,
            })
        }))
    }

    fn open_audit(&self, session_id: &str) -> AuditLog {
        let path = self
            .inner
            .store
            .as_ref()
            .and_then(|s| s.path(session_id).ok())
            .map(|p| p.with_extension("audit.jsonl"));
        AuditLog::open(path.clone()).unwrap_or_else(|e| {
            // The unreadable trail is left untouched; new entries go to a file beside it.
            let beside =
                path.map(|p| p.with_extension(format!("audit.{}.jsonl", self.now_unix_ms())));
            error!(
                session = session_id,
                "audit trail unreadable ({e}): left as it is, new entries go to {beside:?}"
            );
            AuditLog::open(beside).unwrap_or_else(|_| AuditLog::in_memory())
        })
    }

    /// The hub acting for `actor`: every change it makes is audited as theirs.
    pub fn acting(&self, actor: Actor) -> SessionHub {
        SessionHub {
            inner: Arc::clone(&self.inner),
            actor,
        }
    }

    /// The ids of the sessions the hub holds, in order.
    pub fn session_ids(&self) -> Vec<String> {
        self.inner
            .sessions
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .keys()
            .cloned()
            .collect()
    }

    /// SHA-256 of the application's files and landmarks as loaded, by name
    /// (`application <path>`, `mesh <path>`, `landmarks`): what a case is tied to.
    pub fn application_digest(&self) -> &BTreeMap<String, String> {
        &self.inner.application_digest
    }

    /// The named session (empty: the default one).
    pub fn session(&self, session_id: &str) -> Result<Arc<SessionCell>, SessionError> {
        let id = if session_id.is_empty() {
            self.inner.default_session.as_str()
        } else {
            session_id
        };
        let sessions = self
            .inner
            .sessions
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        sessions
            .get(id)
            .cloned()
            .ok_or_else(|| SessionError::UnknownSession {
                session_id: id.to_owned(),
                known: sessions.keys().cloned().collect(),
            })
    }

    /// The frame processor of a headset in `session_id`: the tracking
    /// pipeline, fed with what the session established, feeding the
    /// session with its raw measurements.
    pub fn processor(&self, device_id: &str, session_id: &str) -> Box<dyn FrameProcessor> {
        let cell = match self.session(session_id) {
            Ok(cell) => cell,
            Err(e) => return Box::new(Refusing(e.to_string())),
        };
        match Pipeline::new(&self.inner.application, self.inner.tracker_options.clone()) {
            Ok(pipeline) => {
                let pipeline = if self.inner.display_smoothing {
                    pipeline.with_display_smoothing()
                } else {
                    pipeline
                };
                Box::new(SessionProcessor {
                    pipeline,
                    cell,
                    device: self.device(device_id),
                    device_id: device_id.to_owned(),
                    applied_version: 0,
                })
            }
            Err(e) => Box::new(Refusing(e.to_string())),
        }
    }

    /// Fails steps that waited too long, writes again a session whose save failed, and tells
    /// headsets of a change in the server's alarms; call periodically.
    pub fn tick(&self) {
        let cells: Vec<Arc<SessionCell>> = self
            .inner
            .sessions
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .values()
            .cloned()
            .collect();
        let now_ns = self.inner.clock.now_ns();
        for cell in cells {
            if cell.state().tick(now_ns) {
                cell.changed();
            }
            cell.retry_save(now_ns);
            self.tell_alarms(&cell);
        }
        self.inner.devices.tick(now_ns);
    }

    /// Runs [`Self::tick`] every `period` until the hub is dropped.
    pub fn spawn_ticker(&self, period: Duration) {
        let weak = Arc::downgrade(&self.inner);
        tokio::spawn(async move {
            let mut interval = tokio::time::interval(period);
            loop {
                interval.tick().await;
                match weak.upgrade() {
                    Some(inner) => SessionHub {
                        inner,
                        actor: Actor::Server,
                    }
                    .tick(),
                    None => return,
                }
            }
        });
    }

    pub fn start_step(
        &self,
        session_id: &str,
        kind: StepKind,
        options: StepOptions,
    ) -> Result<StepStatus, SessionError> {
        let cell = self.session(session_id)?;
        let (status, digest) = {
            let mut state = cell.state();
            let status = state.start_with(kind, options, self.inner.clock.now_ns())?;
            (status, record_digest(state.record()))
        };
        let what = super::state::describe(&status.kind);
        info!(session = %session_id, step = %status.step_id, "{what}");
        cell.audit(
            self.actor.clone(),
            format!("start {what} ({})", status.step_id),
            digest.clone(),
            digest,
        );
        cell.changed();
        Ok(status)
    }

    /// Starts a tool calibration; it captures from the first headset that sees the tool (or
    /// only from the request's headset).
    pub fn start_calibration(
        &self,
        request: &StartCalibration,
    ) -> Result<StepStatus, SessionError> {
        if request.method != Method::Calibrator && request.hole.is_some() {
            return Err(SessionError::field(
                "calibrator_hole_id",
                "only a calibrator calibration names a hole",
            ));
        }
        let kind = StepKind::Calibration {
            tool_id: request.tool_id.clone(),
            method: request.method,
            hole: request.hole.clone(),
        };
        let options = StepOptions {
            duration_s: request.duration_s,
            device_id: request.device_id.clone(),
            review: request.review,
        };
        self.start_step(&request.session_id, kind, options)
    }

    /// The result of a calibration in force; refused while it runs or waits for a decision,
    /// and when it failed, was rejected or cancelled.
    pub fn calibration_result(
        &self,
        session_id: &str,
        step_id: &str,
    ) -> Result<CalibrationRecord, SessionError> {
        let status = self.step_status(session_id, step_id)?;
        match (status.phase, status.outcome) {
            (StepPhase::Accepted, Some(Outcome::Calibration(record))) => Ok(record),
            (StepPhase::Failed(failure), _) => Err(SessionError::StepFailed {
                step_id: status.step_id,
                failure,
            }),
            (phase, _) => Err(SessionError::NoResult {
                what: "calibration",
                step_id: status.step_id,
                phase: phase.name().to_owned(),
            }),
        }
    }

    pub fn step_status(&self, session_id: &str, step_id: &str) -> Result<StepStatus, SessionError> {
        self.session(session_id)?.state().status(step_id)
    }

    pub fn cancel_step(&self, session_id: &str, step_id: &str) -> Result<StepStatus, SessionError> {
        let cell = self.session(session_id)?;
        let (status, digest) = {
            let mut state = cell.state();
            let status = state.cancel(step_id)?;
            (status, record_digest(state.record()))
        };
        cell.audit(
            self.actor.clone(),
            format!("cancel step {step_id}"),
            digest.clone(),
            digest,
        );
        cell.changed();
        Ok(status)
    }

    /// Accepts a step's pending result: it goes in force (and is saved).
    pub fn accept_step(&self, session_id: &str, step_id: &str) -> Result<StepStatus, SessionError> {
        self.change(session_id, format!("accept step {step_id}"), |state| {
            state.accept_step(step_id)
        })
    }

    /// Rejects a step's pending result: it never goes in force.
    pub fn reject_step(&self, session_id: &str, step_id: &str) -> Result<StepStatus, SessionError> {
        self.change(session_id, format!("reject step {step_id}"), |state| {
            state.reject_step(step_id)
        })
    }

    /// A receiver woken whenever a step of the session changes.
    pub fn watch_steps(&self, session_id: &str) -> Result<watch::Receiver<u64>, SessionError> {
        Ok(self.session(session_id)?.progress.subscribe())
    }

    /// A receiver of the notices every headset of the session is given.
    pub fn watch_notices(
        &self,
        session_id: &str,
    ) -> Result<broadcast::Receiver<SessionNotice>, SessionError> {
        Ok(self.session(session_id)?.notices.subscribe())
    }

    /// Waits for a step to finish (done, failed or cancelled).
    pub async fn finished(
        &self,
        session_id: &str,
        step_id: &str,
    ) -> Result<StepStatus, SessionError> {
        let mut progress = self.watch_steps(session_id)?;
        loop {
            let status = self.step_status(session_id, step_id)?;
            if status.phase.is_terminal() {
                return Ok(status);
            }
            if progress.changed().await.is_err() {
                return Err(SessionError::UnknownSession {
                    session_id: session_id.to_owned(),
                    known: Vec::new(),
                });
            }
        }
    }

    /// Runs a landmark capture or verification to its end.
    async fn run_capture(
        &self,
        session_id: &str,
        kind: StepKind,
        duration_s: Option<f64>,
        device_id: Option<&str>,
    ) -> Result<Outcome, SessionError> {
        let options = StepOptions {
            duration_s,
            device_id: device_id.map(str::to_owned),
            review: false,
        };
        let status = self.start_step(session_id, kind, options)?;
        let status = self.finished(session_id, &status.step_id).await?;
        match (status.phase, status.outcome) {
            (StepPhase::Accepted, Some(outcome)) => {
                self.session(session_id)?.persist()?;
                Ok(outcome)
            }
            (StepPhase::Failed(failure), _) => Err(SessionError::StepFailed {
                step_id: status.step_id,
                failure,
            }),
            (StepPhase::Cancelled, _) => Err(SessionError::StepCancelled {
                step_id: status.step_id,
            }),
            (phase, _) => Err(SessionError::NoResult {
                what: "step",
                step_id: status.step_id,
                phase: phase.name().to_owned(),
            }),
        }
    }

    fn tool_or_pointer(&self, request: &CaptureLandmark) -> Result<String, SessionError> {
        match &request.tool_id {
            Some(t) => Ok(t.clone()),
            None => self.default_pointer(),
        }
    }

    /// The application's pointer: the tool on a pointer body (the first).
    pub fn default_pointer(&self) -> Result<String, SessionError> {
        let app = &self.inner.application;
        app.tools
            .iter()
            .find(|t| {
                app.bodies.iter().any(|b| {
                    b.name == t.body && matches!(b.kind, surgnav_config::BodyKind::Pointer)
                })
            })
            .map(|t| t.name.clone())
            .ok_or_else(|| SessionError::lacks("pointer tool: name the tool"))
    }

    /// Captures a landmark with a tool's tip (the application's pointer by default), to its
    /// end; the session keeps it.
    pub async fn capture_landmark(
        &self,
        request: &CaptureLandmark,
    ) -> Result<LandmarkRecord, SessionError> {
        let landmark_id = &request.landmark_id;
        let kind = StepKind::Landmark {
            landmark_id: landmark_id.clone(),
            tool_id: self.tool_or_pointer(request)?,
        };
        match self
            .run_capture(
                &request.session_id,
                kind,
                request.duration_s,
                request.device_id.as_deref(),
            )
            .await?
        {
            Outcome::Landmark(record) => Ok(record),
            _ => Err(SessionError::NoResult {
                what: "landmark capture",
                step_id: landmark_id.to_owned(),
                phase: "done without a landmark".to_owned(),
            }),
        }
    }

    /// Verifies a calibrated tool on a landmark against the registration in force.
    pub async fn verify_landmark(
        &self,
        request: &CaptureLandmark,
    ) -> Result<VerificationRecord, SessionError> {
        let landmark_id = &request.landmark_id;
        let kind = StepKind::Verification {
            landmark_id: landmark_id.clone(),
            tool_id: self.tool_or_pointer(request)?,
        };
        match self
            .run_capture(
                &request.session_id,
                kind,
                request.duration_s,
                request.device_id.as_deref(),
            )
            .await?
        {
            Outcome::Verification(record) => {
                // Every headset of the session is told, not only the one that asked: a tool
                // nobody should trust is everybody's concern, and so is its passing again. No
                // headset listening is no error: the record is kept and the asker answered.
                let notice = if record.within_tolerance {
                    SessionNotice::VerificationPassed(record.clone())
                } else {
                    warn!(tool = %record.tool_id, landmark = %record.landmark_id, error_mm = record.error_mm,
                        tolerance_mm = record.tolerance_mm, "tool verification failed: re-calibrate the tool");
                    SessionNotice::VerificationFailed(record.clone())
                };
                let _ = self.session(&request.session_id)?.notices.send(notice);
                Ok(record)
            }
            _ => Err(SessionError::NoResult {
                what: "verification",
                step_id: landmark_id.to_owned(),
                phase: "done without a verification".to_owned(),
            }),
        }
    }

    /// Applies a change to the session's state and saves it.
    fn change<T>(
        &self,
        session_id: &str,
        action: String,
        f: impl FnOnce(&mut NavigationSession) -> Result<T, SessionError>,
    ) -> Result<T, SessionError> {
        let cell = self.session(session_id)?;
        let (result, before, after) = {
            let mut state = cell.state();
            let before = record_digest(state.record());
            let result = f(&mut state)?;
            (result, before, record_digest(state.record()))
        };
        cell.changed();
        let saved = cell.persist();
        let action = match &saved {
            Ok(()) => action,
            Err(_) => format!("{action} (NOT SAVED)"),
        };
        cell.audit(self.actor.clone(), action, before, after);
        saved?;
        Ok(result)
    }

    pub fn undo_landmark(
        &self,
        session_id: &str,
        landmark_id: Option<&str>,
    ) -> Result<String, SessionError> {
        let action = format!(
            "undo landmark capture {}",
            landmark_id.unwrap_or("(the last)")
        );
        self.change(session_id, action, |s| s.undo_landmark(landmark_id))
    }

    pub fn compute_registration(
        &self,
        session_id: &str,
    ) -> Result<RegistrationRecord, SessionError> {
        self.change(
            session_id,
            "compute registration".to_owned(),
            NavigationSession::compute_registration,
        )
    }

    /// Starts a skin trace with a tool's tip (the application's pointer by default); it runs
    /// until finished ([`Self::finish_trace`]) or its duration ends.
    pub fn start_trace(
        &self,
        session_id: &str,
        tool_id: Option<&str>,
        duration_s: Option<f64>,
        device_id: Option<&str>,
    ) -> Result<StepStatus, SessionError> {
        let tool_id = match tool_id {
            Some(t) => t.to_owned(),
            None => self.default_pointer()?,
        };
        let options = StepOptions {
            duration_s,
            device_id: device_id.map(str::to_owned),
            review: false,
        };
        self.start_step(session_id, StepKind::Trace { tool_id }, options)
    }

    /// Ends a skin trace now; an accepted trace is kept (and saved).
    pub fn finish_trace(
        &self,
        session_id: &str,
        step_id: &str,
    ) -> Result<StepStatus, SessionError> {
        let now_ns = self.inner.clock.now_ns();
        self.change(session_id, format!("finish trace {step_id}"), |s| {
            s.finish_step(step_id, now_ns)
        })
    }

    /// Matches the kept skin trace to a model's surface; pending until accepted.
    pub fn compute_surface_registration(
        &self,
        session_id: &str,
        model_id: Option<&str>,
    ) -> Result<RegistrationRecord, SessionError> {
        self.change(session_id, "compute surface registration".to_owned(), |s| {
            s.compute_surface_registration(model_id)
        })
    }

    pub fn accept_registration(
        &self,
        session_id: &str,
        registration_id: &str,
    ) -> Result<RegistrationRecord, SessionError> {
        let now_unix_ms = self.now_unix_ms();
        let action = format!("accept registration {registration_id}");
        self.change(session_id, action, |s| {
            s.accept_registration(registration_id, now_unix_ms)
        })
    }

    /// Makes a registration computed by a planning peer the session's pending one (see
    /// `NavigationSession::adopt_registration`); the operator accepts or rejects it as usual.
    pub fn adopt_registration(
        &self,
        session_id: &str,
        reference_from_image: &nalgebra::Isometry3<f64>,
        proposed_by: &str,
    ) -> Result<RegistrationRecord, SessionError> {
        let action = format!("adopt the registration proposed by {proposed_by} as pending");
        self.change(session_id, action, |s| {
            s.adopt_registration(reference_from_image, proposed_by)
        })
    }

    pub fn reject_registration(
        &self,
        session_id: &str,
        registration_id: &str,
    ) -> Result<(), SessionError> {
        let action = format!("reject registration {registration_id}");
        self.change(session_id, action, |s| {
            s.reject_registration(registration_id)
        })
    }

    pub fn nudge(
        &self,
        session_id: &str,
        nudge: Nudge,
    ) -> Result<ActiveRegistration, SessionError> {
        let action = format!("nudge registration {nudge:?}");
        self.change(session_id, action, |s| s.nudge(nudge))
    }

    /// Starts a new case in the session: what it held or had in force is archived beside
    /// its file (`<session>.json.case-<old case>-<unix ms>`), never deleted, and the session
    /// starts empty for `case_id`.
    pub fn start_case(&self, session_id: &str, case_id: &str) -> Result<Snapshot, SessionError> {
        let cell = self.session(session_id)?;
        if case_id.trim().is_empty() {
            return Err(SessionError::field("case_id", "missing (name the case)"));
        }
        let now_unix_ms = self.now_unix_ms();
        let case = CaseRecord {
            case_id: case_id.trim().to_owned(),
            started_unix_ms: now_unix_ms,
            application_digest: self.inner.application_digest.clone(),
        };
        if let Some(store) = &cell.store {
            // A copy first: if anything below fails, the previous case is still on disk twice.
            let previous = cell.state().record().clone();
            store
                .archive(&previous, now_unix_ms)
                .map_err(|e| SessionError::NotKept {
                    what: "the previous case was not archived, so no new case started",
                    reason: e.to_string(),
                })?;
        }
        let before = record_digest(cell.state().record());
        cell.state().start_case(case)?;
        let after = record_digest(cell.state().record());
        cell.audit(
            self.actor.clone(),
            format!("start case {case_id}"),
            before,
            after,
        );
        warn!(
            session = session_id,
            case = case_id,
            "new case started: the session is empty"
        );
        // The new case has no planned points: headsets drop the old case's.
        let _ = cell.notices.send(SessionNotice::AcceptedPoints(Vec::new()));
        cell.changed();
        cell.persist()?;
        self.snapshot(session_id)
    }

    /// Puts a restored session back in force for its case.
    pub fn resume(
        &self,
        session_id: &str,
        case_id: &str,
    ) -> Result<(Snapshot, Resumed), SessionError> {
        let cell = self.session(session_id)?;
        let resumed = cell.state().resume(case_id, self.now_unix_ms())?;
        warn!(session = session_id, "{resumed}");
        let digest = record_digest(cell.state().record());
        cell.audit(
            self.actor.clone(),
            resumed.to_string(),
            digest.clone(),
            digest,
        );
        cell.changed();
        Ok((self.snapshot(session_id)?, resumed))
    }

    /// The session's audit trail, oldest first.
    pub fn audit(&self, session_id: &str) -> Result<Vec<AuditEntry>, SessionError> {
        Ok(self.session(session_id)?.audit_entries())
    }

    fn now_unix_ms(&self) -> u64 {
        u64::try_from(self.inner.clock.now_ns() / 1_000_000).unwrap_or(0)
    }

    pub fn snapshot(&self, session_id: &str) -> Result<Snapshot, SessionError> {
        let cell = self.session(session_id)?;
        let alarms = self.session_alarms(&cell);
        let state = cell.state();
        Ok(Snapshot {
            alarms,
            held: state.is_held(),
            stale_landmarks: state.stale_landmarks(),
            record: state.record().clone(),
            pending: state.pending_registration().cloned(),
            active: state.active_steps(),
            file: cell
                .store
                .as_ref()
                .and_then(|s| s.path(state.session_id()).ok()),
        })
    }

    /// Writes the session file now.
    pub fn save(&self, session_id: &str) -> Result<Snapshot, SessionError> {
        let cell = self.session(session_id)?;
        let store = cell.store.as_ref().ok_or(SessionError::NoStateDirectory)?;
        {
            // One writer per file, as `persist`: lock, then copy, then write.
            let mut saved = cell.saved.lock().unwrap_or_else(PoisonError::into_inner);
            let record = cell.state().record().clone();
            let written = store.save(&record);
            cell.note_save(written.as_ref().map(|_| ()).map_err(ToString::to_string));
            written.map_err(|e| SessionError::NotKept {
                what: "session not saved",
                reason: e.to_string(),
            })?;
            *saved = Some(record);
        }
        self.snapshot(session_id)
    }

    /// Whether what the session keeps differs from what its file holds: a write failed, or
    /// the server keeps no state directory (nothing survives a restart).
    pub fn unsaved(&self, session_id: &str) -> Result<bool, SessionError> {
        let cell = self.session(session_id)?;
        if cell.store.is_none() {
            return Ok(true);
        }
        let saved = cell.saved.lock().unwrap_or_else(PoisonError::into_inner);
        let record = cell.state().record().clone();
        Ok(match saved.as_ref() {
            Some(saved) => *saved != record,
            // Never written: unsaved once it holds anything worth keeping.
            None => {
                !(record.calibrations.is_empty()
                    && record.landmarks.is_empty()
                    && record.registration.is_none()
                    && record.verifications.is_empty()
                    && record.print_scale.is_empty())
            }
        })
    }

    /// Replaces the session's state with its file. A missing, unreadable
    /// or mismatched file is refused and the state stays as it was.
    pub fn load(&self, session_id: &str) -> Result<Snapshot, SessionError> {
        let cell = self.session(session_id)?;
        let store = cell.store.as_ref().ok_or(SessionError::NoStateDirectory)?;
        let id = cell.state().session_id().to_owned();
        let record = store
            .load(&id)
            .map_err(|e| SessionError::BadSessionFile {
                reason: e.to_string(),
            })?
            .ok_or(SessionError::NoSavedFile { session_id: id })?;
        let before = record_digest(cell.state().record());
        cell.state()
            .restore(record.clone(), &self.inner.application_digest)?;
        cell.audit(
            self.actor.clone(),
            "load the session file (restored, not in force until resumed)".to_owned(),
            before,
            record_digest(&record),
        );
        let _ = cell
            .notices
            .send(SessionNotice::AcceptedPoints(record.planned_points.clone()));
        *cell.saved.lock().unwrap_or_else(PoisonError::into_inner) = Some(record);
        cell.changed();
        self.snapshot(session_id)
    }

    /// Every tracking update of the session's headsets, as produced.
    pub fn watch_tracking(
        &self,
        session_id: &str,
    ) -> Result<broadcast::Receiver<(String, TrackingUpdate)>, SessionError> {
        Ok(self.session(session_id)?.updates.subscribe())
    }

    /// Records a decision taken outside the session's state (a proposal from a planning
    /// peer accepted or rejected) in the session's audit trail, as this handle's actor.
    pub fn audit_decision(&self, session_id: &str, action: String) -> Result<(), SessionError> {
        let cell = self.session(session_id)?;
        let digest = record_digest(cell.state().record());
        cell.audit(self.actor.clone(), action, digest.clone(), digest);
        Ok(())
    }
}

/// A headset's processor: the pipeline, kept in step with the session.
pub struct SessionProcessor {
    pipeline: Pipeline,
    cell: Arc<SessionCell>,
    /// The headset's own state: accepted intrinsics and time offset, its steps.
    device: Arc<DeviceCell>,
    device_id: String,
    applied_version: u64,
}

impl SessionProcessor {
    fn sync(&mut self) {
        let navigation = {
            let state = self.cell.state();
            if state.version() == self.applied_version {
                return;
            }
            state.navigation()
        };
        self.pipeline.apply_navigation(&navigation);
        self.applied_version = navigation.version;
    }
}

impl FrameProcessor for SessionProcessor {
    fn process(
        &mut self,
        mut frame: CameraFrame,
        announced: &Intrinsics,
    ) -> Result<TrackingUpdate, FrameError> {
        self.sync();
        let now_ns = self.cell.clock.now_ns();
        // The stream server already gave it the frame's pose; a processor driven directly
        // (tests, the offline tracker) gives it here (a repeated stamp is left out).
        self.device.frame_received(&frame);
        let intrinsics = self
            .device
            .prepare(&mut frame, announced, now_ns)
            .map_err(|e| FrameError {
                sequence: frame.sequence,
                message: e.to_string(),
            })?;
        self.device.start_work(now_ns);
        let output = self
            .pipeline
            .process(&frame, &intrinsics)
            .map_err(|e: PipelineError| FrameError {
                sequence: frame.sequence,
                message: e.to_string(),
            })?;
        if frame.world_tracking == WorldTracking::Lost {
            // Detected in the camera only: no capture, calibration or device step gets it
            // (each needs the camera's world pose, or the poses stream it feeds).
            if self.cell.updates.receiver_count() > 0 {
                let _ = self
                    .cell
                    .updates
                    .send((self.device_id.clone(), output.update.clone()));
            }
            return Ok(output.update);
        }
        // Calibrations and captures take raw poses, and only those the vision is sure of: a
        // single marker seen face-on has two poses that fit equally (IPPE's ambiguity); when no
        // prior told them apart, the pose may be the wrong one and is left out.
        let measured: Vec<(String, Isometry3<f64>)> = output
            .measurements
            .bodies
            .iter()
            .filter(|m| m.ambiguity != surgnav_vision::Ambiguity::Unresolved)
            .filter_map(|m| m.hmd_from_body.map(|pose| (m.body.clone(), pose)))
            .collect();
        let camera = CameraObservation {
            pinhole: surgnav_vision::pose::Pinhole::from_intrinsics(&intrinsics),
            bodies: &output.measurements.bodies,
        };
        self.cell.observe(
            &self.device_id,
            frame.capture_time_ns,
            &measured,
            Some(camera),
        );
        let camera_from_bodies: Vec<(String, Isometry3<f64>)> = output
            .measurements
            .bodies
            .iter()
            .filter(|m| m.ambiguity != surgnav_vision::Ambiguity::Unresolved)
            .map(|m| (m.body.clone(), m.camera_from_body))
            .collect();
        self.device
            .observe(frame.capture_time_ns, &camera_from_bodies, now_ns);
        // Copied for watchers only when there are some: this runs on every frame.
        if self.cell.updates.receiver_count() > 0 {
            let _ = self
                .cell
                .updates
                .send((self.device_id.clone(), output.update.clone()));
        }
        Ok(output.update)
    }
}

/// The application's ChArUco board as the camera calibration reads it.
fn board_of(
    board: &surgnav_config::CharucoBoard,
) -> surgnav_vision::camera_calibration::CharucoBoardConfig {
    surgnav_vision::camera_calibration::CharucoBoardConfig {
        squares_x: board.squares_x,
        squares_y: board.squares_y,
        square_mm: board.square_mm,
        marker_mm: board.marker_mm,
        family: board.family,
    }
}

/// Answers every frame with why the headset's processor could not be made.
struct Refusing(String);

impl FrameProcessor for Refusing {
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

impl crate::stream::ProcessorFactory for SessionHub {
    fn create(&self, device_id: &str) -> Box<dyn FrameProcessor> {
        self.processor(device_id, "")
    }

    fn create_in_session(&self, device_id: &str, session_id: &str) -> Box<dyn FrameProcessor> {
        self.processor(device_id, session_id)
    }

    fn frame_received(&self, device_id: &str, frame: &CameraFrame) {
        self.device(device_id).frame_received(frame);
    }

    fn devices(&self) -> Option<DeviceRegistry> {
        Some(self.inner.devices.registry.clone())
    }

    fn clock(&self) -> Option<UnixClock> {
        Some(self.inner.clock)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn application(board: Option<surgnav_config::CharucoBoard>) -> Arc<Application> {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../config/examples/minimal.toml"
        );
        let mut app = surgnav_config::load(std::path::Path::new(path)).unwrap();
        app.camera_calibration_board = board;
        Arc::new(app)
    }

    fn hub(app: Arc<Application>) -> SessionHub {
        SessionHub::new(
            app,
            SessionConfig::default(),
            TrackerOptions::default(),
            false,
            None,
            "default",
        )
    }

    #[test]
    fn the_camera_calibration_uses_the_applications_board_or_the_default() {
        let board = surgnav_config::CharucoBoard {
            squares_x: 9,
            squares_y: 6,
            square_mm: 25.0,
            marker_mm: 18.0,
            family: surgnav_config::MarkerFamily::Aruco {
                bits: 5,
                count: 100,
            },
        };
        let described = hub(application(Some(board))).inner.devices.config.board;
        assert_eq!(described, board_of(&board));
        assert_eq!(
            hub(application(None)).inner.devices.config.board,
            super::super::device_steps::DEFAULT_BOARD
        );
    }
}
