//! The end-to-end demo: the edge server, simulated headsets and a scripted
//! operator on one machine, through the real paths — QUIC with TLS and a
//! pinned certificate for the headsets, gRPC with TLS and the operator token
//! for the operator, through `surgnav`'s own client
//! (`surgnav_operator::client`). Nothing is shortcut: frames are rendered by
//! the synthetic camera, tracked by the server's pipeline, and every figure
//! in the report is measured against the simulator's ground truth in this run.
//!
//! The procedure (ventricular catheter application):
//! 1. pivot-calibrate the pointer (`pointer_80`) in a divot;
//! 2. calibrate the catheter's tip in a calibrator hole;
//! 3. touch each landmark with the pointer, register the head model, accept;
//! 4. insert the catheter along each planned trajectory, watched by every
//!    headset; the registration done through the first headset applies to
//!    the others, each in its own world.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow, bail};
use bytes::Bytes;
use clap::ValueEnum;
use nalgebra::{Isometry3, Point3};
use serde::Serialize;
use surgnav_config::Application;
use surgnav_core::session::{
    CalibrationRecord, LandmarkRecord, Method, Outcome, StepPhase, StepStatus,
};
use surgnav_hmd::client::{
    FrameSend, Headset, HeadsetConfig, HeadsetEvent, client_endpoint, connect,
};
use surgnav_hmd::encode::{Encoding, encode};
use surgnav_hmd::runner::camera_description;
use surgnav_hmd::source::{CameraSpec, CapturedFrame};
use surgnav_operator::client::{Client, ClientError, StartCalibration, StillCapture};
use surgnav_server::auth::{DeviceToken, OperatorToken};
use surgnav_server::control::{self, ControlService};
use surgnav_server::session::{SessionConfig, SessionHub};
use surgnav_server::stream::{ServerIdentity, StreamConfig, StreamServer, server_endpoint};
use surgnav_sim::camera::CameraPreset;
use surgnav_sim::cli::SimArgs;
use surgnav_sim::{ScenarioKind, Simulator};
use tokio::task::JoinHandle;
use tokio_util_free::Stop;
use tracing::info;

mod snapshot;

/// A cancellation flag without another dependency.
mod tokio_util_free {
    use std::sync::Arc;
    use tokio::sync::watch;

    #[derive(Clone)]
    pub struct Stop(Arc<watch::Sender<bool>>);

    impl Stop {
        pub fn new() -> Self {
            Self(Arc::new(watch::channel(false).0))
        }
        pub fn stop(&self) {
            self.0.send_replace(true);
        }
        pub async fn stopped(self) {
            let mut receiver = self.0.subscribe();
            let _ = receiver.wait_for(|stopped| *stopped).await;
        }
    }
}

/// The pointer that touches the landmarks: the small one, whose plate hides less of the patient
/// reference in the simulated scene.
const LANDMARK_POINTER: &str = "pointer_50";

/// How the demo runs.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// The application (the ventricular catheter example).
    pub config: PathBuf,
    /// Simulated headsets in the session (at least 1).
    pub headsets: usize,
    /// Trajectories to insert along (`None`: all).
    pub trajectories: Option<usize>,
    /// The synthetic camera (a `surgnav-server sim --camera` preset).
    pub camera: String,
    pub fps: f64,
    /// Send no faster than `fps` (the binary); `false` sends each frame as soon as the previous
    /// one is answered (tests): the results are the same, only the run is shorter.
    pub real_time: bool,
    pub supersample: u32,
    pub seed: u64,
    /// Scripted durations, s.
    pub pivot_s: f64,
    pub calibrator_s: f64,
    pub landmark_dwell_s: f64,
    pub insertion_s: f64,
    /// Sensor noise of the synthetic camera (grey levels, σ).
    pub noise_sigma: f64,
    /// Where PNG snapshots of the headsets' views go (`None`: none taken).
    pub snapshots: Option<PathBuf>,
    /// The first headset's newest update and camera pose, for a live view (`--window`): stored
    /// as each update arrives, its capture time re-based to the reader's clock.
    pub live_view: Option<LiveView>,
}

/// Where the first headset's view is published for a display running beside the demo.
#[derive(Clone)]
pub struct LiveView {
    pub inputs: Arc<surgnav_render::display::SharedInputs>,
    /// The display's clock: the published update's capture time is moved onto it, keeping the
    /// update's age.
    pub clock: Arc<dyn surgnav_render::display::Clock + Send + Sync>,
}

impl std::fmt::Debug for LiveView {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LiveView").finish_non_exhaustive()
    }
}

impl LiveView {
    /// Publishes `update` (captured at `capture_time_ns` on a headset clock reading `now_ns`)
    /// seen from `hmd_from_camera`.
    fn publish(
        &self,
        update: &surgnav_core::update::TrackingUpdate,
        hmd_from_camera: &Isometry3<f64>,
        headset_now_ns: i64,
    ) {
        let age_ns = headset_now_ns.saturating_sub(update.capture_time_ns).max(0);
        let captured_ns = self.clock.now_ns().saturating_sub(age_ns);
        let mut update = update.clone();
        update.capture_time_ns = captured_ns;
        self.inputs.tracking.store(update);
        self.inputs.head.store(surgnav_render::display::HeadPose {
            time_ns: captured_ns,
            hmd_from_head: *hmd_from_camera,
        });
    }
}

impl DemoOptions {
    fn pace(&self) -> Pace {
        if self.real_time {
            Pace::RealTime { fps: self.fps }
        } else {
            Pace::AsAnswered
        }
    }

    pub fn new(config: PathBuf) -> Self {
        Self {
            config,
            headsets: 2,
            trajectories: None,
            camera: "hl2-760x428".to_owned(),
            fps: 15.0,
            real_time: true,
            supersample: 2,
            seed: 7,
            pivot_s: 12.0,
            calibrator_s: 12.0,
            landmark_dwell_s: 3.0,
            insertion_s: 4.0,
            noise_sigma: 1.0,
            snapshots: None,
            live_view: None,
        }
    }
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct Stat {
    pub n: usize,
    pub mean: f64,
    pub std: f64,
    pub max: f64,
}

impl Stat {
    fn of(values: &[f64]) -> Self {
        let n = values.len();
        if n == 0 {
            return Self::default();
        }
        let mean = values.iter().sum::<f64>() / n as f64;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64;
        Self {
            n,
            mean,
            std: var.sqrt(),
            max: values.iter().copied().fold(0.0, f64::max),
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct CalibrationFigures {
    pub tool: String,
    pub method: String,
    /// |shown tip − true tip| in the headset's world over the frames after calibration.
    pub tip_error_mm: Stat,
    pub rms_residual_mm: f64,
    pub samples_used: u32,
}

#[derive(Debug, Clone, Serialize)]
pub struct TargetingFigures {
    pub device_id: String,
    pub trajectory: String,
    pub entry_mm: Stat,
    pub exit_mm: Stat,
    pub axis_mm: Stat,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct LatencyFigures {
    pub updates: usize,
    pub p50_ms: f64,
    pub p99_ms: f64,
}

/// What the run measured.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub calibrations: Vec<CalibrationFigures>,
    pub landmarks_captured: Vec<String>,
    pub landmarks_refused: Vec<(String, String)>,
    pub fre_mm: f64,
    /// Measured at the held-out landmarks by the server (touch error, mm).
    pub held_out_tre_mm: Vec<(String, f64)>,
    /// Against the simulator's truth at the trajectories' entry and exit points.
    pub registration_error_at_targets_mm: Stat,
    pub predicted_tre_mm: Stat,
    pub targeting: Vec<TargetingFigures>,
    /// Per headset: updates that carried the registered model.
    pub registered_updates: BTreeMap<String, usize>,
    pub latency: LatencyFigures,
    /// Per step and headset: updates, and the fraction with each body tracked.
    pub tracking: Vec<(String, String, PhaseTracking)>,
    /// Why the registration was refused, if it was.
    pub registration_refused: Option<String>,
    /// PNG snapshots written, or why none could be.
    pub snapshots: Vec<PathBuf>,
    pub snapshots_unavailable: Option<String>,
    pub elapsed_s: f64,
    pub options: String,
}

struct System {
    /// The operator's client, as `surgnav` uses it (TLS, operator token).
    control: Client,
    quic: SocketAddr,
    fingerprint: surgnav_proto::quic::Fingerprint,
    device_token: String,
    stop: Stop,
    tasks: Vec<JoinHandle<()>>,
    _state: tempfile::TempDir,
}

async fn start_system(application: &Application) -> anyhow::Result<System> {
    let state = tempfile::tempdir().context("making the demo's state directory")?;
    let operator_token = "demo-operator-token-0123456789abcdef".to_owned();
    let device_token = "demo-device-token-0123456789abcdef".to_owned();
    let identity = ServerIdentity::load_or_create(state.path())?;
    let fingerprint = identity.fingerprint();
    let hub = SessionHub::new(
        Arc::new(application.clone()),
        SessionConfig::default(),
        surgnav_vision::TrackerOptions::default(),
        false,
        Some(state.path()),
        "default",
    );
    hub.spawn_ticker(Duration::from_millis(250));
    let limits = surgnav_core::stream::limits::StreamLimits::DEFAULT;
    let endpoint = server_endpoint("127.0.0.1:0".parse()?, &identity, &limits)?;
    let quic = endpoint.local_addr()?;
    let mut stream_config = StreamConfig::new(
        application.name.clone(),
        DeviceToken::from_secret(&device_token, "demo"),
    );
    stream_config.limits = limits;
    let streaming =
        StreamServer::new(stream_config, hub.clone()).with_commands(Arc::new(hub.clone()));
    let service = ControlService::new(application.name.clone())
        .with_streaming(streaming.handle(), fingerprint)
        .with_sessions(hub);
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let control_address = listener.local_addr()?;
    let stop = Stop::new();
    let mut tasks = Vec::new();
    tasks.push(tokio::spawn(
        streaming.run(endpoint, stop.clone().stopped()),
    ));
    let token = OperatorToken::from_secret(&operator_token, "demo");
    let tls = identity.control_tls_config()?;
    let control_stop = stop.clone();
    tasks.push(tokio::spawn(async move {
        if let Err(e) = control::serve(listener, service, token, tls, control_stop.stopped()).await
        {
            tracing::error!("control service: {e}");
        }
    }));
    let control = Client::connect_in_memory(
        &control_address.to_string(),
        identity.certificate().as_ref(),
        &operator_token,
    )
    .await
    .context("connecting the operator to the control service")?;
    Ok(System {
        control,
        quic,
        fingerprint,
        device_token,
        stop,
        tasks,
        _state: state,
    })
}

impl System {
    async fn shutdown(self) {
        self.stop.stop();
        for task in self.tasks {
            let _ = task.await;
        }
    }
}

/// The simulator of one scripted scenario: `seconds` of it at the demo's rate, with the demo's
/// camera and image settings; `set` adjusts the scenario's own options.
fn simulator(
    options: &DemoOptions,
    scenario: ScenarioKind,
    seconds: f64,
    seed: u64,
    set: impl FnOnce(&mut SimArgs),
) -> anyhow::Result<Simulator> {
    simulator_with(options, scenario, seconds, seed, set, |_| {})
}

/// [`simulator`] with the scenario settings adjusted (the patient pinned to its reference).
fn simulator_with(
    options: &DemoOptions,
    scenario: ScenarioKind,
    seconds: f64,
    seed: u64,
    set: impl FnOnce(&mut SimArgs),
    adjust: impl FnOnce(&mut surgnav_sim::ScenarioSettings),
) -> anyhow::Result<Simulator> {
    let mut args =
        SimArgs::new(scenario, &options.config).map_err(|e| anyhow!("simulator settings: {e}"))?;
    args.frames = (seconds * options.fps).round().max(1.0) as usize;
    args.fps = options.fps;
    args.seed = seed;
    args.camera = CameraPreset::from_str(&options.camera, false)
        .map_err(|e| anyhow!("camera {:?}: {e}", options.camera))?;
    args.supersample = options.supersample;
    args.noise_sigma = options.noise_sigma;
    set(&mut args);
    args.simulator_with(adjust)
}

fn body_index(sim: &Simulator, name: &str) -> anyhow::Result<usize> {
    sim.scene()
        .bodies
        .iter()
        .position(|b| b.name == name)
        .ok_or_else(|| anyhow!("the simulated scene has no body {name:?}"))
}

/// What a headset last saw and was told: for snapshots.
#[derive(Clone)]
struct LastView {
    update: surgnav_core::update::TrackingUpdate,
    hmd_from_camera: Isometry3<f64>,
    gray: Bytes,
}

/// How long a simulated headset waits for the server's answer to one frame before the run fails.
/// Far above any frame's processing time: it only ends a run whose server stopped answering.
const ANSWER_TIMEOUT: Duration = Duration::from_secs(30);

/// Simulated time between two scenes of the procedure (one step ends, the next begins).
const SCENE_GAP: Duration = Duration::from_secs(5);

/// One simulated headset connected to the server.
///
/// It runs in lockstep with the server: each frame is sent only once the previous one has been
/// answered, and frames are stamped on a simulated clock that advances one frame period per
/// frame. So every frame reaches the pipeline (latest-wins never drops one) and every window
/// measured on capture times (calibrations, captures) holds the same frames on any machine at
/// any load; a slow machine only takes longer. Each scene starts [`SCENE_GAP`] after the last.
struct SimHeadset {
    device_id: String,
    headset: Headset,
    sequence: u64,
    /// The simulated capture clock: the next frame's capture time (headset clock, ns).
    next_capture_ns: i64,
    frame_period_ns: i64,
    /// Per update: from sending its frame to receiving the update (headset clock, ns).
    latencies_ns: Vec<i64>,
    last_view: Option<LastView>,
    /// Where this headset's view is published live, if it is.
    live: Option<LiveView>,
    /// Per body, updates in which it was tracked, since the last `take_tracking`.
    tracked: BTreeMap<String, usize>,
    updates: usize,
}

/// How fast the simulated headsets send: either way each frame waits for the previous one's
/// answer and carries the simulated clock's capture time, so the results are the same.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pace {
    /// No faster than the scene's frame rate, as a real headset (live views, latency figures).
    RealTime { fps: f64 },
    /// As fast as the server answers (tests).
    AsAnswered,
}

impl Pace {
    fn period(self) -> Option<Duration> {
        match self {
            Self::RealTime { fps } => Some(Duration::from_secs_f64(1.0 / fps)),
            Self::AsAnswered => None,
        }
    }
}

/// A simulated scene played frame by frame, rendering one frame ahead of sending.
struct Playback {
    sim: Arc<Simulator>,
    /// The frame period when paced at the scene's rate; `None` sends each frame as soon as the
    /// previous one is answered.
    period: Option<Duration>,
    started: Instant,
    index: usize,
    next: Option<JoinHandle<surgnav_sim::SimFrame>>,
}

impl Playback {
    fn new(sim: &Arc<Simulator>, pace: Pace) -> Self {
        let mut playback = Self {
            sim: Arc::clone(sim),
            period: pace.period(),
            started: Instant::now(),
            index: 0,
            next: None,
        };
        playback.next = playback.render(0);
        playback
    }

    fn render(&self, index: usize) -> Option<JoinHandle<surgnav_sim::SimFrame>> {
        (index < self.sim.frame_count()).then(|| {
            let sim = Arc::clone(&self.sim);
            tokio::task::spawn_blocking(move || sim.frame(index))
        })
    }

    /// The next frame, not before its due time at the scene's rate; `None` after the last.
    async fn next(&mut self) -> anyhow::Result<Option<surgnav_sim::SimFrame>> {
        let Some(rendering) = self.next.take() else {
            return Ok(None);
        };
        let frame = rendering.await.context("rendering a frame")?;
        self.next = self.render(self.index + 1);
        if let Some(period) = self.period {
            tokio::time::sleep_until((self.started + period.mul_f64(self.index as f64)).into())
                .await;
        }
        self.index += 1;
        Ok(Some(frame))
    }
}

impl SimHeadset {
    async fn connect(
        system: &System,
        device_id: &str,
        camera: &CameraSpec,
        fps: f64,
    ) -> anyhow::Result<Self> {
        let endpoint = client_endpoint("127.0.0.1:0".parse()?)?;
        let mut config = HeadsetConfig::new(
            system.quic,
            system.fingerprint,
            system.device_token.clone(),
            device_id,
        );
        config.cameras.push(camera_description(camera));
        let headset = connect(&endpoint, &config)
            .await
            .with_context(|| format!("headset {device_id} joining"))?;
        Ok(Self {
            device_id: device_id.to_owned(),
            next_capture_ns: headset.clock().now_ns(),
            frame_period_ns: (1e9 / fps).round() as i64,
            headset,
            sequence: 0,
            latencies_ns: Vec::new(),
            last_view: None,
            live: None,
            tracked: BTreeMap::new(),
            updates: 0,
        })
    }

    /// Starts playing a new scene. The simulated clock first moves on by [`SCENE_GAP`], as a
    /// real procedure's clock does between steps: the server's tracker must not take the last
    /// scene's poses for priors of this one, as it would one frame period later.
    fn playback(&mut self, sim: &Arc<Simulator>, pace: Pace) -> Playback {
        self.next_capture_ns += i64::try_from(SCENE_GAP.as_nanos()).unwrap_or(i64::MAX);
        Playback::new(sim, pace)
    }

    /// Sends `frame` and waits for the server's answer to it: its update, which goes to
    /// `on_update(update, truth of the frame)`, or an error report, which is logged.
    async fn exchange(
        &mut self,
        frame: surgnav_sim::SimFrame,
        mut on_update: impl FnMut(&surgnav_core::update::TrackingUpdate, &surgnav_sim::FrameTruth),
    ) -> anyhow::Result<()> {
        self.sequence += 1;
        let sequence = self.sequence;
        let gray = Bytes::from(frame.image.data);
        let captured = CapturedFrame {
            capture_time_ns: self.next_capture_ns,
            hmd_from_camera: frame.reported_hmd_from_camera,
            width_px: frame.image.width,
            height_px: frame.image.height,
            gray: gray.clone(),
            world_tracking: Default::default(),
            intrinsics: None,
        };
        self.next_capture_ns += self.frame_period_ns;
        let wire = encode(&captured, 0, sequence, Encoding::RawGray)?;
        let clock = self.headset.clock();
        let sent_ns = clock.now_ns();
        match self.headset.send_frame(&wire) {
            FrameSend::Sent => {}
            FrameSend::DroppedInFlight => {
                bail!(
                    "headset {}: frame {sequence} dropped in flight",
                    self.device_id
                )
            }
            FrameSend::TooLarge { bytes, limit } => bail!(
                "headset {}: frame {sequence} is {bytes} bytes, over the server's {limit}",
                self.device_id
            ),
        }
        let deadline = Instant::now() + ANSWER_TIMEOUT;
        loop {
            let event = tokio::time::timeout_at(deadline.into(), self.headset.next_event())
                .await
                .map_err(|_| {
                    anyhow!(
                        "headset {}: no answer to frame {sequence} in {ANSWER_TIMEOUT:?}",
                        self.device_id
                    )
                })?;
            match event {
                Some(HeadsetEvent::Update(update)) => {
                    if update.update.frame_sequence != sequence {
                        continue;
                    }
                    let round_trip_ns = update.received_ns - sent_ns;
                    self.latencies_ns.push(round_trip_ns);
                    self.updates += 1;
                    for body in &update.update.bodies {
                        if body.state == surgnav_core::update::TrackingState::Tracked {
                            *self.tracked.entry(body.body_id.clone()).or_default() += 1;
                        }
                    }
                    on_update(&update.update, &frame.truth);
                    if let Some(live) = &self.live {
                        // The update's age on the simulated clock is its round trip.
                        let now_ns = update.update.capture_time_ns + round_trip_ns;
                        live.publish(&update.update, &frame.reported_hmd_from_camera, now_ns);
                    }
                    self.last_view = Some(LastView {
                        update: update.update,
                        hmd_from_camera: frame.reported_hmd_from_camera,
                        gray,
                    });
                    return Ok(());
                }
                Some(HeadsetEvent::Error(e)) => {
                    tracing::debug!(device = %self.device_id, "server: {}", e.message);
                    if e.frame_sequence == sequence {
                        return Ok(());
                    }
                }
                Some(HeadsetEvent::Closed(reason) | HeadsetEvent::Goodbye(reason)) => {
                    bail!("headset {}: disconnected: {reason}", self.device_id)
                }
                Some(_) => {}
                None => bail!("headset {}: connection gone", self.device_id),
            }
        }
    }

    /// Streams every frame of `sim`, each answered before the next.
    async fn play(
        &mut self,
        sim: &Arc<Simulator>,
        pace: Pace,
        mut on_update: impl FnMut(&surgnav_core::update::TrackingUpdate, &surgnav_sim::FrameTruth),
    ) -> anyhow::Result<()> {
        let mut playback = self.playback(sim, pace);
        while let Some(frame) = playback.next().await? {
            self.exchange(frame, &mut on_update).await?;
        }
        Ok(())
    }
}

impl SimHeadset {
    /// `(updates, per body: fraction of them in which it was tracked)`, and resets.
    fn take_tracking(&mut self) -> PhaseTracking {
        let updates = std::mem::take(&mut self.updates);
        let tracked = std::mem::take(&mut self.tracked)
            .into_iter()
            .map(|(body, n)| (body, n as f64 / updates.max(1) as f64))
            .collect();
        PhaseTracking { updates, tracked }
    }
}

/// How well the bodies were seen during a step.
#[derive(Debug, Clone, Serialize)]
pub struct PhaseTracking {
    pub updates: usize,
    pub tracked: BTreeMap<String, f64>,
}

fn tip_truth(truth: &surgnav_sim::FrameTruth, body: &str) -> Option<Point3<f64>> {
    truth.bodies.iter().find(|b| b.name == body)?.tip_mm
}

fn label(truth: &surgnav_sim::FrameTruth, body: &str) -> Option<String> {
    truth.bodies.iter().find(|b| b.name == body)?.label.clone()
}

/// The default session's calibration `calibration_id` once it is done, failed or cancelled.
async fn watch_to_end(control: &mut Client, calibration_id: &str) -> anyhow::Result<StepStatus> {
    Ok(control
        .follow_calibration("", calibration_id, |_| {})
        .await?)
}

/// Runs a calibration while `headset` plays `sim`: the operator starts it before the first
/// frame for which `start_when(truth)` holds is sent. Returns the finished progress and, per
/// update that showed the tool's tip, its distance from the true tip.
async fn calibrate_during(
    system: &System,
    headset: &mut SimHeadset,
    sim: Arc<Simulator>,
    pace: Pace,
    request: StartCalibration,
    start_when: impl Fn(&surgnav_sim::FrameTruth) -> bool,
) -> anyhow::Result<(StepStatus, Vec<f64>)> {
    let tool_id = request.tool_id.clone();
    let mut tip_errors = Vec::new();
    let mut control = system.control.clone();
    let mut calibration_id = None;
    let mut playback = headset.playback(&sim, pace);
    while let Some(frame) = playback.next().await? {
        if calibration_id.is_none() && start_when(&frame.truth) {
            let progress = control.start_calibration("", &request).await?;
            calibration_id = Some(progress.step_id);
        }
        headset
            .exchange(frame, |update, truth| {
                // Once calibrated, the tip the headset is shown against the true tip, both in
                // the headset's world: what the calibration is worth, in any body frame.
                let shown = update
                    .tools
                    .iter()
                    .find(|t| t.tool_id == tool_id)
                    .and_then(|t| t.hmd_from_tip);
                if let (Some(shown), Some(true_tip)) = (shown, tip_truth(truth, &tool_id)) {
                    tip_errors.push((Point3::from(shown.translation.vector) - true_tip).norm());
                }
            })
            .await?;
    }
    let calibration_id = calibration_id.ok_or_else(|| {
        anyhow!("calibration of {tool_id}: the scenario ended before it could start")
    })?;
    // Its window closed on one of the frames sent, or it waits for the verdict.
    let progress = watch_to_end(&mut control, &calibration_id).await?;
    Ok((progress, tip_errors))
}

fn calibration_result(progress: &StepStatus) -> anyhow::Result<CalibrationRecord> {
    match (&progress.outcome, &progress.phase) {
        (Some(Outcome::Calibration(record)), _) => Ok(record.clone()),
        (_, phase) => Err(anyhow!(
            "calibration {} of {} failed: {}",
            progress.step_id,
            progress.kind.tool_id(),
            match phase {
                StepPhase::Failed(why) => why.detail.as_str(),
                _ => "",
            }
        )),
    }
}

/// A landmark capture call in flight (it answers once the capture has finished).
type CaptureTask = JoinHandle<Result<LandmarkRecord, ClientError>>;

/// How long a capture whose window has closed may take to answer before the next landmark's
/// capture counts it as still running.
const CAPTURE_REPLY_GRACE: Duration = Duration::from_secs(5);

/// Calls `CaptureLandmark` and returns once the server is collecting for it (or the call has
/// already answered), so the capture sees the very next frame the headset sends.
async fn start_capture(system: &System, capture: StillCapture) -> anyhow::Result<CaptureTask> {
    let tool_id = capture.tool_id.clone().unwrap_or_default();
    let mut control = system.control.clone();
    let task = tokio::spawn(async move { control.capture_landmark("", &capture).await });
    let mut control = system.control.clone();
    let deadline = Instant::now() + ANSWER_TIMEOUT;
    while !task.is_finished() {
        let session = control.get_session("").await?;
        if session.active.iter().any(|step| step.tool_id() == tool_id) {
            break;
        }
        if Instant::now() > deadline {
            bail!("the capture with {tool_id} did not start in {ANSWER_TIMEOUT:?}");
        }
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    Ok(task)
}

/// Runs the whole procedure and measures it.
pub async fn run(options: &DemoOptions) -> anyhow::Result<Report> {
    let began = Instant::now();
    if options.headsets == 0 {
        bail!("the demo needs at least one headset");
    }
    let application = surgnav_config::load(&options.config).map_err(|e| anyhow!("{e}"))?;
    let system = start_system(&application).await?;
    let camera_sim = simulator(options, ScenarioKind::HeadMotion, 0.1, options.seed, |_| {})?;
    let camera = CameraSpec {
        camera_id: 0,
        name: options.camera.clone(),
        intrinsics: *camera_sim.reported_intrinsics(),
    };
    let mut headsets = Vec::new();
    for i in 0..options.headsets {
        let mut headset =
            SimHeadset::connect(&system, &format!("hmd-{}", i + 1), &camera, options.fps).await?;
        if i == 0 {
            headset.live = options.live_view.clone();
        }
        headsets.push(headset);
    }
    let mut snapshots = options
        .snapshots
        .as_ref()
        .map(|out| snapshot::Snapshots::new(&application, camera.intrinsics, out));
    let mut snap = |name: &str, headset: &SimHeadset, report: &mut Report| {
        let Some(snapshots) = snapshots.as_mut() else {
            return;
        };
        if let Some(why) = snapshots.unavailable() {
            report.snapshots_unavailable = Some(why.to_owned());
            return;
        }
        let Some(view) = &headset.last_view else {
            return;
        };
        let name = format!("{name}-{}", headset.device_id);
        match snapshots.take(&name, &view.update, &view.hmd_from_camera, &view.gray) {
            Ok(()) => report.snapshots = snapshots.written.clone(),
            Err(e) => report.snapshots_unavailable = Some(e),
        }
    };
    let mut report = Report {
        calibrations: Vec::new(),
        landmarks_captured: Vec::new(),
        landmarks_refused: Vec::new(),
        fre_mm: f64::NAN,
        held_out_tre_mm: Vec::new(),
        registration_error_at_targets_mm: Stat::default(),
        predicted_tre_mm: Stat::default(),
        targeting: Vec::new(),
        registered_updates: BTreeMap::new(),
        latency: LatencyFigures::default(),
        tracking: Vec::new(),
        registration_refused: None,
        snapshots: Vec::new(),
        snapshots_unavailable: None,
        elapsed_s: 0.0,
        options: format!("{options:?}"),
    };

    // 1. Pivot calibration of the pointer.
    info!("step 1: pivot calibration of pointer_80");
    let sim = Arc::new(simulator(
        options,
        ScenarioKind::Pivot,
        options.pivot_s,
        options.seed,
        |a| a.tool = Some("pointer_80".to_owned()),
    )?);
    let (progress, tip_errors) = calibrate_during(
        &system,
        &mut headsets[0],
        Arc::clone(&sim),
        options.pace(),
        StartCalibration {
            tool_id: "pointer_80".to_owned(),
            method: Method::Pivot,
            hole: None,
            duration_s: Some(options.pivot_s * 0.8),
            device_id: None,
            review: false,
        },
        |_| true,
    )
    .await?;
    let result = calibration_result(&progress)?;
    report.calibrations.push(CalibrationFigures {
        tool: "pointer_80".to_owned(),
        method: "pivot".to_owned(),
        tip_error_mm: Stat::of(&tip_errors),
        rms_residual_mm: result.rms_residual_mm,
        samples_used: result.samples_used,
    });

    snap("1-pivot", &headsets[0], &mut report);
    report.tracking.push((
        "pivot".into(),
        headsets[0].device_id.clone(),
        headsets[0].take_tracking(),
    ));

    // 2. Calibrator calibration of the catheter.
    info!("step 2: calibrator calibration of the catheter");
    let sim = Arc::new(simulator(
        options,
        ScenarioKind::Calibrator,
        options.calibrator_s,
        options.seed + 1,
        |a| a.tool = Some("catheter".to_owned()),
    )?);
    let hole = application
        .calibrator()
        .and_then(|(_, holes)| holes.first())
        .map(|h| h.name.clone())
        .ok_or_else(|| anyhow!("the application has no calibrator hole"))?;
    let hole_label = hole.clone();
    let (progress, tip_errors) = calibrate_during(
        &system,
        &mut headsets[0],
        Arc::clone(&sim),
        options.pace(),
        StartCalibration {
            tool_id: "catheter".to_owned(),
            method: Method::Calibrator,
            hole: Some(hole.clone()),
            duration_s: Some((options.calibrator_s / 3.0 * 0.35).max(0.8)),
            device_id: None,
            review: false,
        },
        move |truth| label(truth, "catheter").as_deref() == Some(hole_label.as_str()),
    )
    .await?;
    let result = calibration_result(&progress)?;
    report.calibrations.push(CalibrationFigures {
        tool: "catheter".to_owned(),
        method: format!("calibrator ({hole})"),
        tip_error_mm: Stat::of(&tip_errors),
        rms_residual_mm: result.rms_residual_mm,
        samples_used: result.samples_used,
    });

    snap("2-calibrator", &headsets[0], &mut report);
    report.tracking.push((
        "calibrator".into(),
        headsets[0].device_id.clone(),
        headsets[0].take_tracking(),
    ));

    // 3. Landmarks and registration.
    info!("step 3: landmark capture and registration");
    let reference = application
        .patient_reference()
        .map(|b| b.name.clone())
        .ok_or_else(|| anyhow!("the application has no patient reference"))?;
    let landmarks = application.landmarks.len() as f64;
    let sim = Arc::new(simulator(
        options,
        ScenarioKind::Landmarks,
        options.landmark_dwell_s * landmarks,
        options.seed + 2,
        // The pointer and the head with its reference: the other instruments lie out of
        // view while the landmarks are touched (on a ring around the head they would be
        // hidden by the pointer half the time, and the capture would wait for them).
        |a| {
            a.tool = Some(LANDMARK_POINTER.to_owned());
            a.distance_mm = 650.0;
            a.bodies = Some(vec![LANDMARK_POINTER.to_owned(), reference.clone()]);
        },
    )?);
    // The patient as the simulator placed it: the same head on the same reference in every
    // later scene.
    let true_reference_from_image = sim
        .true_hmd_from_body(body_index(&sim, &reference)?, 0)
        .zip(sim.scene().hmd_from_image)
        .map(|(hmd_from_reference, hmd_from_image)| hmd_from_reference.inverse() * hmd_from_image)
        .ok_or_else(|| anyhow!("the simulator has no true registration"))?;
    let names: Vec<String> = application
        .landmarks
        .iter()
        .map(|l| l.name.clone())
        .collect();
    let captures = {
        // Long enough for the server's sample minimum at this frame rate, with a few frames
        // to spare for those where a body is not measured.
        let min_samples = surgnav_core::registration::capture::CaptureConfig::default().min_samples;
        let capture_s =
            (options.landmark_dwell_s * 0.3).max((min_samples + 4) as f64 / options.fps);
        // The operator waits for the hand to settle on a landmark before capturing it.
        let settle_frames = (options.landmark_dwell_s * 0.1 * options.fps).round() as usize;
        let mut results: Vec<(String, Result<LandmarkRecord, ClientError>)> = Vec::new();
        let mut running: Option<(String, CaptureTask)> = None;
        // The landmark the pointer is on, and the frame it arrived on, until it is captured.
        let mut current: Option<String> = None;
        let mut waiting: Option<(String, usize)> = None;
        let mut playback = headsets[0].playback(&sim, options.pace());
        while let Some(frame) = playback.next().await? {
            let now = label(&frame.truth, LANDMARK_POINTER).filter(|l| names.contains(l));
            if now != current {
                waiting = now.clone().map(|landmark| (landmark, frame.index));
                current = now;
            }
            if let Some((landmark, _)) =
                waiting.take_if(|(_, arrived)| frame.index >= *arrived + settle_frames)
            {
                // One capture at a time, as an operator does: a landmark reached while the
                // previous capture still runs is skipped (and reported).
                if let Some((previous, mut task)) = running.take() {
                    match tokio::time::timeout(CAPTURE_REPLY_GRACE, &mut task).await {
                        Ok(result) => results.push((previous, result.context("capture task")?)),
                        Err(_) => {
                            running = Some((previous, task));
                            results.push((
                                landmark.clone(),
                                Err(ClientError::Status {
                                    code: tonic::Code::Aborted,
                                    message: "skipped: the previous capture was still running"
                                        .to_owned(),
                                }),
                            ));
                        }
                    }
                }
                if running.is_none() {
                    let capture = StillCapture {
                        landmark_id: landmark.clone(),
                        tool_id: Some(LANDMARK_POINTER.to_owned()),
                        device_id: Some(headsets[0].device_id.clone()),
                        duration_s: Some(capture_s),
                    };
                    let task = start_capture(&system, capture).await?;
                    running = Some((landmark, task));
                }
            }
            headsets[0].exchange(frame, |_, _| {}).await?;
        }
        if let Some((landmark, task)) = running {
            results.push((landmark, task.await.context("capture task")?));
        }
        results
    };
    for (landmark, result) in captures {
        match result {
            Ok(_) => report.landmarks_captured.push(landmark),
            Err(error) => report
                .landmarks_refused
                .push((landmark, error.server_message())),
        }
    }
    let mut control = system.control.clone();
    let computed = control.compute_registration("").await;
    match computed {
        Err(error) => report.registration_refused = Some(error.server_message()),
        Ok(registration) => {
            control
                .accept_registration("", &registration.registration_id)
                .await?;
            report.fre_mm = registration.fre_mm;
            report.held_out_tre_mm = registration
                .targets
                .iter()
                .filter_map(|t| Some((t.target_id.clone(), t.measured_error_mm?)))
                .collect();
            report.predicted_tre_mm = Stat::of(
                &registration
                    .targets
                    .iter()
                    .map(|t| t.predicted_tre_mm)
                    .collect::<Vec<_>>(),
            );
            let reference_from_image: Isometry3<f64> =
                registration.pose().map_err(|e| anyhow!("{e}"))?;
            let target_points: Vec<Point3<f64>> = application
                .trajectories
                .iter()
                .flat_map(|t| [t.entry_mm, t.exit_mm])
                .collect();
            report.registration_error_at_targets_mm = Stat::of(
                &target_points
                    .iter()
                    .map(|p| (reference_from_image * p - true_reference_from_image * p).norm())
                    .collect::<Vec<_>>(),
            );
        }
    }
    snap("3-landmarks", &headsets[0], &mut report);
    report.tracking.push((
        "landmarks".into(),
        headsets[0].device_id.clone(),
        headsets[0].take_tracking(),
    ));

    // 4. Insertions along the trajectories, seen by every headset.
    info!("step 4: guided insertions");
    let trajectories: Vec<&surgnav_config::Trajectory> = application
        .trajectories
        .iter()
        .take(options.trajectories.unwrap_or(usize::MAX))
        .collect();
    for trajectory in trajectories {
        let mut plays = Vec::new();
        for (i, mut headset) in std::mem::take(&mut headsets).into_iter().enumerate() {
            let sim = Arc::new(simulator_with(
                options,
                ScenarioKind::Insertion,
                options.insertion_s,
                options.seed + 10 + i as u64,
                // The catheter and the head with its reference, framed from 650 mm: the
                // calibrator, the table reference and the pointers are put away, as they are
                // while a catheter goes in (on a ring around the head they hide the stylet's
                // marker).
                |a| {
                    a.trajectory = Some(trajectory.name.clone());
                    a.tool = Some("catheter".to_owned());
                    a.distance_mm = 650.0;
                    a.bodies = Some(vec!["catheter".to_owned(), reference.clone()]);
                },
                |s| s.reference_from_image = Some(true_reference_from_image),
            )?);
            let hmd_from_image_true = sim
                .scene()
                .hmd_from_image
                .ok_or_else(|| anyhow!("the insertion scene has no image pose"))?;
            let entry = trajectory.entry_mm;
            let exit = trajectory.exit_mm;
            let pace = options.pace();
            plays.push(tokio::spawn(async move {
                let mut entry_errors = Vec::new();
                let mut exit_errors = Vec::new();
                let mut axis_errors = Vec::new();
                let mut registered = 0usize;
                let result = headset
                    .play(&sim, pace, |update, truth| {
                        let Some(hmd_from_image) = update.hmd_from_image else {
                            return;
                        };
                        registered += 1;
                        let Some(tip) = update
                            .tools
                            .iter()
                            .find(|t| t.tool_id == "catheter")
                            .and_then(|t| t.hmd_from_tip)
                        else {
                            return;
                        };
                        let Some(true_tip) = tip_truth(truth, "catheter") else {
                            return;
                        };
                        let shown_tip = Point3::from(tip.translation.vector);
                        // What a hand that lines up the shown tip with the
                        // shown target misses by: the relative display error.
                        let miss = |target: &Point3<f64>| {
                            ((shown_tip - hmd_from_image * target)
                                - (true_tip - hmd_from_image_true * target))
                                .norm()
                        };
                        entry_errors.push(miss(&entry));
                        exit_errors.push(miss(&exit));
                        let axis = |tip: &Point3<f64>, a: Point3<f64>, b: Point3<f64>| {
                            let d = (b - a).normalize();
                            let v = tip - a;
                            (v - d * v.dot(&d)).norm()
                        };
                        let shown = axis(&shown_tip, hmd_from_image * entry, hmd_from_image * exit);
                        let real = axis(
                            &true_tip,
                            hmd_from_image_true * entry,
                            hmd_from_image_true * exit,
                        );
                        axis_errors.push((shown - real).abs());
                    })
                    .await;
                (
                    headset,
                    result,
                    entry_errors,
                    exit_errors,
                    axis_errors,
                    registered,
                )
            }));
        }
        for play in plays {
            let (headset, result, entry, exit, axis, registered) =
                play.await.context("insertion task")?;
            result?;
            *report
                .registered_updates
                .entry(headset.device_id.clone())
                .or_default() += registered;
            report.targeting.push(TargetingFigures {
                device_id: headset.device_id.clone(),
                trajectory: trajectory.name.clone(),
                entry_mm: Stat::of(&entry),
                exit_mm: Stat::of(&exit),
                axis_mm: Stat::of(&axis),
            });
            headsets.push(headset);
        }
        headsets.sort_by(|a, b| a.device_id.cmp(&b.device_id));
        for headset in &mut headsets {
            snap(
                &format!("4-insertion-{}", trajectory.name),
                headset,
                &mut report,
            );
            let tracking = headset.take_tracking();
            report.tracking.push((
                format!("insertion {}", trajectory.name),
                headset.device_id.clone(),
                tracking,
            ));
        }
    }

    let mut latencies: Vec<i64> = headsets
        .iter()
        .flat_map(|h| h.latencies_ns.clone())
        .collect();
    latencies.sort_unstable();
    let pick = |q: f64| {
        latencies
            .get(((latencies.len() as f64 - 1.0) * q).round() as usize)
            .map_or(f64::NAN, |ns| *ns as f64 / 1e6)
    };
    report.latency = LatencyFigures {
        updates: latencies.len(),
        p50_ms: pick(0.5),
        p99_ms: pick(0.99),
    };
    for headset in headsets {
        headset.headset.close("demo finished").await;
    }
    system.shutdown().await;
    report.elapsed_s = began.elapsed().as_secs_f64();
    Ok(report)
}

impl Report {
    /// The report as text.
    pub fn text(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "surgnav demo report (measured in this run against the simulator's truth)"
        );
        let _ = writeln!(s, "\nTool calibration");
        for c in &self.calibrations {
            let _ = writeln!(
                s,
                "  {:<10} {:<22} tip error {:.2} ({:.2}) mm over {} frames   (residual {:.2} mm, {} samples)",
                c.tool,
                c.method,
                c.tip_error_mm.mean,
                c.tip_error_mm.std,
                c.tip_error_mm.n,
                c.rms_residual_mm,
                c.samples_used
            );
        }
        for (step, device, tracking) in &self.tracking {
            let bodies: Vec<String> = tracking
                .tracked
                .iter()
                .map(|(b, f)| format!("{b} {:.0}%", f * 100.0))
                .collect();
            let _ = writeln!(
                s,
                "  seen during {step} by {device} ({} updates): {}",
                tracking.updates,
                bodies.join(", ")
            );
        }
        if let Some(why) = &self.registration_refused {
            let _ = writeln!(s, "\nRegistration refused: {why}");
        }
        let _ = writeln!(
            s,
            "\nRegistration: {} landmarks captured, {} refused; FRE {:.2} mm",
            self.landmarks_captured.len(),
            self.landmarks_refused.len(),
            self.fre_mm
        );
        for (l, why) in &self.landmarks_refused {
            let _ = writeln!(s, "  refused {l}: {why}");
        }
        for (l, e) in &self.held_out_tre_mm {
            let _ = writeln!(
                s,
                "  held-out landmark {l}: touched {e:.2} mm from the registered model"
            );
        }
        let r = &self.registration_error_at_targets_mm;
        let _ = writeln!(
            s,
            "  true registration error at the trajectories' entries and exits: {:.2} ({:.2}) mm, max {:.2} mm; predicted TRE {:.2} mm",
            r.mean, r.std, r.max, self.predicted_tre_mm.mean
        );
        let _ = writeln!(
            s,
            "\nGuided insertion (targeting error if the hand lines up the shown tip with the shown target)"
        );
        let _ = writeln!(
            s,
            "  {:<8} {:<18} {:>14} {:>14} {:>14}",
            "headset", "trajectory", "entry mm", "exit mm", "axis mm"
        );
        for t in &self.targeting {
            let _ = writeln!(
                s,
                "  {:<8} {:<18} {:>6.2} ({:.2}) {:>6.2} ({:.2}) {:>6.2} ({:.2})",
                t.device_id,
                t.trajectory,
                t.entry_mm.mean,
                t.entry_mm.std,
                t.exit_mm.mean,
                t.exit_mm.std,
                t.axis_mm.mean,
                t.axis_mm.std
            );
        }
        for (device, n) in &self.registered_updates {
            let _ = writeln!(s, "  {device}: {n} updates carried the registered model");
        }
        let _ = writeln!(
            s,
            "\nRound trip (frame sent to its update received, lockstep): p50 {:.1} ms, p99 {:.1} ms over {} updates",
            self.latency.p50_ms, self.latency.p99_ms, self.latency.updates
        );
        if !self.snapshots.is_empty() {
            let _ = writeln!(
                s,
                "Snapshots of the headsets' views: {} PNG files",
                self.snapshots.len()
            );
        }
        if let Some(why) = &self.snapshots_unavailable {
            let _ = writeln!(s, "Snapshots not taken: {why}");
        }
        let _ = writeln!(s, "Run took {:.1} s", self.elapsed_s);
        s
    }
}

/// Writes `report.txt` and `report.json` into `out`.
pub fn write_report(report: &Report, out: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    std::fs::write(out.join("report.txt"), report.text())?;
    std::fs::write(
        out.join("report.json"),
        serde_json::to_string_pretty(report)?,
    )?;
    Ok(())
}

#[cfg(test)]
mod live_view_tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

    use super::*;
    use surgnav_render::display::{Clock, SharedInputs};

    struct Fixed(i64);
    impl Clock for Fixed {
        fn now_ns(&self) -> i64 {
            self.0
        }
    }

    #[test]
    fn a_published_update_keeps_its_age_on_the_display_clock_and_the_camera_pose_is_the_eye() {
        let live = LiveView {
            inputs: SharedInputs::new(),
            clock: Arc::new(Fixed(10_000_000_000)),
        };
        let update = surgnav_core::update::TrackingUpdate {
            frame_sequence: 7,
            capture_time_ns: 2_000_000,
            bodies: Vec::new(),
            tools: Vec::new(),
            hmd_from_image: None,
            timings: surgnav_core::update::StageTimings::default(),
            frames_dropped: 0,
            server_receive_ns: 0,
            server_send_ns: 0,
            camera_world_pose: Default::default(),
        };
        let camera = Isometry3::translation(10.0, -20.0, 30.0);
        // Captured 40 ms before the headset clock's now.
        live.publish(&update, &camera, 42_000_000);
        let shown = live.inputs.tracking.load().unwrap();
        assert_eq!(shown.frame_sequence, 7);
        assert_eq!(shown.capture_time_ns, 10_000_000_000 - 40_000_000);
        let head = live.inputs.head.load().unwrap();
        assert_eq!(head.hmd_from_head, camera);
        assert_eq!(head.time_ns, shown.capture_time_ns);
    }
}
