//! The operator's console on a loopback socket for the browser tests and the console
//! benchmark: a session hub with a state directory, the headset endpoint with two simulated
//! headsets streaming frames, the gRPC control service and the console, and the driver of
//! `tests/console/console.test.mjs` in Debian's headless Chromium (playwright-core).

use std::io::{BufRead, BufReader, Write};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use surgnav_hmd::client::{Headset, HeadsetEvent, connect};
use surgnav_proto::v1;
use surgnav_server::auth::OperatorToken;
use surgnav_server::console::camera::{CameraTap, CameraViews};
use surgnav_server::console::{self, Console, ConsoleConfig};
use surgnav_server::control::ControlService;
use surgnav_server::recording::{Recorder, RecorderConfig, RecordingFactory};
use surgnav_server::session::{SessionConfig, SessionHub};
use surgnav_server::stream::ServerIdentity;
use tokio::net::TcpListener;
use tokio::sync::{oneshot, watch};

use crate::operator::{
    OPERATOR_SECRET, RunningControl, authorised, start_control, start_with_factory,
};
use crate::{TestServer, config, endpoint, frame, send_when_possible};

/// The simulated headsets' ids.
pub const HEADSETS: [&str; 2] = ["hl2-a", "hl2-b"];

/// How often each simulated headset sends a frame.
const FRAME_PERIOD: Duration = Duration::from_millis(40);

/// The simulated scenes' frame rate (their capture clock advances one period per frame).
const SCENE_FPS: f64 = 15.0;

/// A simulated scene rendered once and played in a loop: its frames and the camera it was
/// rendered with.
pub struct Scene {
    camera: surgnav_hmd::source::CameraSpec,
    frames: Vec<(nalgebra::Isometry3<f64>, u32, u32, bytes::Bytes)>,
    /// Per frame: every marker's id and true corners, px.
    truth: Vec<Vec<(u32, [[f64; 2]; 4])>>,
}

/// Frames sent, newest last: sequence, the scene and the frame's index in it.
type Sent = Arc<std::sync::Mutex<std::collections::VecDeque<(u64, Arc<Scene>, usize)>>>;

/// One headset's player: the scene to play (a generation and the scene), the generation whose
/// first frame has been answered, and the frames sent.
type Playing = (watch::Sender<(u64, Arc<Scene>)>, watch::Receiver<u64>, Sent);

/// Frames remembered per headset for the truth of a frame the console shows.
const SENT_KEPT: usize = 256;

/// Updates remembered, as the gRPC service's `WatchTracking` streamed them, by headset and
/// frame.
type Streamed = Arc<std::sync::Mutex<std::collections::VecDeque<(String, v1::TrackingUpdate)>>>;

/// Updates remembered from `WatchTracking` (both headsets).
const STREAMED_KEPT: usize = 1024;

/// Which part of a scenario a headset plays.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SceneChoice {
    /// All of `seconds` of a scenario (the pointer_80 for a pivot).
    Whole(surgnav_sim::ScenarioKind),
    /// The catheter held in a calibrator hole (the hold only, in a loop).
    CatheterInHole(String),
    /// The pointer_50 resting on a registration landmark (the hold only, in a loop).
    PointerOnLandmark(String),
}

/// The seed of every scene: one layout of the room, one reported camera.
const SEED: u64 = 7;

/// The part of a scenario `choice` names, rendered off the async threads. A hold is played
/// without its first and last fifth (the hand arriving and leaving).
pub async fn scene(choice: SceneChoice) -> Result<Scene, String> {
    tokio::task::spawn_blocking(move || {
        use surgnav_sim::ScenarioKind;
        let (scenario, seconds) = match &choice {
            SceneChoice::Whole(kind) => (*kind, 6.0),
            SceneChoice::CatheterInHole(_) => (ScenarioKind::Calibrator, 12.0),
            SceneChoice::PointerOnLandmark(_) => (ScenarioKind::Landmarks, 18.0),
        };
        let mut args = surgnav_sim::cli::SimArgs::new(
            scenario,
            repository().join("config/examples/ventricular_catheter.toml"),
        )
        .map_err(|e| e.to_string())?;
        args.frames = (seconds * SCENE_FPS).round() as usize;
        args.fps = SCENE_FPS;
        args.seed = SEED;
        // The demo's camera and rendering: a landmark capture's tip, 130 mm from a 50 mm
        // marker seen from 650 mm, holds still within the capture's 0.5 mm spread limit.
        args.camera = surgnav_sim::camera::CameraPreset::Hl2Pv760x428;
        args.supersample = 2;
        args.noise_sigma = 1.0;
        let held = match &choice {
            SceneChoice::Whole(kind) => {
                if *kind == ScenarioKind::Pivot {
                    args.tool = Some("pointer_80".to_owned());
                }
                None
            }
            SceneChoice::CatheterInHole(hole) => {
                args.tool = Some("catheter".to_owned());
                Some(("catheter", hole.clone()))
            }
            SceneChoice::PointerOnLandmark(landmark) => {
                // As the demo frames it: the pointer and the head with its reference, the other
                // instruments put away.
                args.tool = Some("pointer_50".to_owned());
                args.distance_mm = 650.0;
                args.bodies = Some(vec!["pointer_50".to_owned(), "head_reference".to_owned()]);
                // The simulator's own anti-aliasing: the tip's lever arm magnifies pose noise.
                args.supersample = 4;
                Some(("pointer_50", landmark.clone()))
            }
        };
        let sim = args.simulator().map_err(|e| e.to_string())?;
        let mut indices: Vec<usize> = (0..sim.frame_count()).collect();
        if let Some((body, label)) = &held {
            indices.retain(|&i| {
                sim.frame_truth(i)
                    .bodies
                    .iter()
                    .any(|b| b.name == *body && b.label.as_deref() == Some(label.as_str()))
            });
            let trim = indices.len() / 5;
            indices = indices[trim..indices.len() - trim].to_vec();
        }
        if indices.is_empty() {
            return Err(format!("the simulator has no frames for {choice:?}"));
        }
        let camera = surgnav_hmd::source::CameraSpec {
            camera_id: 0,
            name: "simulated".to_owned(),
            intrinsics: *sim.reported_intrinsics(),
        };
        let (frames, truth) = indices
            .into_iter()
            .map(|i| {
                let f = sim.frame(i);
                let truth = f
                    .truth
                    .bodies
                    .iter()
                    .flat_map(|b| b.markers.iter())
                    .filter(|m| m.fully_visible())
                    .map(|m| (m.id, m.corners_px))
                    .collect();
                (
                    (
                        f.reported_hmd_from_camera,
                        f.image.width,
                        f.image.height,
                        bytes::Bytes::from(f.image.data),
                    ),
                    truth,
                )
            })
            .unzip();
        Ok(Scene {
            camera,
            frames,
            truth,
        })
    })
    .await
    .map_err(|e| e.to_string())?
}

/// The repository's root.
pub fn repository() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

pub fn application() -> surgnav_config::Application {
    surgnav_config::load(&repository().join("config/examples/ventricular_catheter.toml")).unwrap()
}

pub struct ConsoleRig {
    pub hub: SessionHub,
    pub stream: TestServer,
    pub control: RunningControl,
    pub console: Console,
    pub address: SocketAddr,
    pub identity: ServerIdentity,
    pub recorder: Recorder,
    camera_views: CameraViews,
    /// Every update the gRPC service's `WatchTracking` streamed, newest last.
    streamed: Streamed,
    /// When the browser script said `@@mark NAME` (the benchmark's phases).
    pub marks: Vec<(String, std::time::Instant)>,
    stop_console: Option<(oneshot::Sender<()>, tokio::task::JoinHandle<()>)>,
    headsets_running: Arc<AtomicBool>,
    /// What each headset plays (a generation and the scene), by its index in [`HEADSETS`],
    /// and the generation whose first frame it has had answered.
    scenes: Vec<Playing>,
    rendered: Vec<(SceneChoice, Arc<Scene>)>,
    headsets: Vec<tokio::task::JoinHandle<()>>,
    _state: tempfile::TempDir,
}

impl ConsoleRig {
    pub async fn start() -> Self {
        let state = tempfile::tempdir().unwrap();
        let application = application();
        let hub = SessionHub::new(
            Arc::new(application.clone()),
            SessionConfig::default(),
            surgnav_vision::TrackerOptions::default(),
            false,
            Some(state.path()),
            "default",
        );
        // The server's recorder, as `serve` wires it: around the hub's processors.
        let recorder = Recorder::new(
            RecorderConfig::new(state.path().join("recordings")),
            hub.clock(),
        )
        .with_sessions(hub.clone());
        // And the console's camera view around both, as `serve` wires it.
        let camera_views = CameraViews::new();
        let stream = start_with_factory(
            config(),
            hub.clone(),
            CameraTap::new(
                RecordingFactory::new(hub.clone(), recorder.clone()),
                camera_views.clone(),
            ),
        )
        .await;
        let control = start_control(
            ControlService::new(application.name.clone())
                .with_streaming(
                    stream.handle.clone(),
                    surgnav_server::stream::Fingerprint([0; 32]),
                )
                .with_sessions(hub.clone())
                .with_recorder(recorder.clone()),
        )
        .await;
        let console = new_console(&hub, &stream, &recorder, &camera_views, state.path());
        let streamed = Streamed::default();
        let mut tracking = control
            .client
            .clone()
            .watch_tracking(authorised(v1::WatchTrackingRequest {
                session_id: String::new(),
                device_id: String::new(),
                max_rate_hz: 0.0,
            }))
            .await
            .unwrap()
            .into_inner();
        let kept = Arc::clone(&streamed);
        tokio::spawn(async move {
            while let Ok(Some(event)) = tracking.message().await {
                let Some(update) = event.update else { continue };
                let mut kept = kept.lock().unwrap();
                kept.push_back((event.device_id, update));
                while kept.len() > STREAMED_KEPT {
                    kept.pop_front();
                }
            }
        });
        let identity = ServerIdentity::generate().unwrap();
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let address = listener.local_addr().unwrap();
        let headsets_running = Arc::new(AtomicBool::new(true));
        let mut rig = Self {
            hub,
            stream,
            control,
            console,
            address,
            identity,
            recorder,
            camera_views,
            streamed,
            marks: Vec::new(),
            stop_console: None,
            headsets_running,
            scenes: Vec::new(),
            rendered: Vec::new(),
            headsets: Vec::new(),
            _state: state,
        };
        rig.serve_console(listener);
        // The first headset watches a pointer pivoting in its divot, the second the still
        // scene from its moving head.
        let scenes = [
            (HEADSETS[0], surgnav_sim::ScenarioKind::Pivot),
            (HEADSETS[1], surgnav_sim::ScenarioKind::HeadMotion),
        ];
        for (device_id, scenario) in scenes {
            let scene = rig.rendered(SceneChoice::Whole(scenario)).await.unwrap();
            let mut config = rig.stream.headset(device_id);
            config.cameras = vec![surgnav_hmd::runner::camera_description(&scene.camera)];
            let headset = connect(&endpoint(), &config).await.unwrap();
            let (playing, scenes) = watch::channel((0, scene));
            let (answered, first_answered) = watch::channel(0);
            let sent = Sent::default();
            rig.scenes
                .push((playing, first_answered, Arc::clone(&sent)));
            rig.headsets.push(tokio::spawn(stream_scene(
                headset,
                scenes,
                answered,
                sent,
                rig.headsets_running.clone(),
            )));
        }
        rig
    }

    /// `choice`, rendered once.
    async fn rendered(&mut self, choice: SceneChoice) -> Result<Arc<Scene>, String> {
        if let Some((_, scene)) = self.rendered.iter().find(|(c, _)| *c == choice) {
            return Ok(Arc::clone(scene));
        }
        let rendered = Arc::new(scene(choice.clone()).await?);
        self.rendered.push((choice, Arc::clone(&rendered)));
        Ok(rendered)
    }

    /// Makes headset `device_id` play `choice` (every scene has the camera it announced: one
    /// seed, one reported camera); returns once the server has answered its first frame, so
    /// that every frame after holds the new scene.
    pub async fn play(&mut self, device_id: &str, choice: SceneChoice) -> Result<usize, String> {
        let index = HEADSETS
            .iter()
            .position(|h| *h == device_id)
            .ok_or_else(|| format!("no simulated headset {device_id}"))?;
        let scene = self.rendered(choice).await?;
        let frames = scene.frames.len();
        let (playing, answered, _) = &mut self.scenes[index];
        let generation = playing.borrow().0 + 1;
        playing.send_replace((generation, scene));
        answered
            .wait_for(|g| *g >= generation)
            .await
            .map_err(|_| format!("headset {device_id} stopped"))?;
        Ok(frames)
    }

    /// The true corners of every fully visible marker in frame `sequence` of `device_id`, as
    /// JSON `[{"id", "corners_px"}]` (null: not among the frames remembered).
    fn truth(&self, device_id: &str, sequence: u64) -> serde_json::Value {
        let Some(index) = HEADSETS.iter().position(|h| *h == device_id) else {
            return serde_json::Value::Null;
        };
        let sent = self.scenes[index].2.lock().unwrap();
        let Some((_, scene, frame)) = sent.iter().find(|(s, _, _)| *s == sequence) else {
            return serde_json::Value::Null;
        };
        serde_json::Value::Array(
            scene.truth[*frame]
                .iter()
                .map(|(id, corners)| serde_json::json!({ "id": id, "corners_px": corners }))
                .collect(),
        )
    }

    /// The session as the gRPC service reports it, in the terms the browser script compares.
    async fn grpc_session(&mut self) -> serde_json::Value {
        use serde_json::json;
        let session = self
            .control
            .client
            .get_session(authorised(v1::GetSessionRequest {
                session_id: String::new(),
            }))
            .await
            .unwrap()
            .into_inner();
        // NaN (not computable) reads as null, as the console's JSON has it.
        let number = |v: f64| if v.is_finite() { json!(v) } else { json!(null) };
        let registration = |r: &v1::RegistrationResult| {
            json!({
                "registration_id": r.registration_id,
                "fre_mm": r.fre_mm,
                "expected_fre_mm": number(r.expected_fre_mm),
                "estimated_fle_mm": number(r.estimated_fle_mm),
                "points": r.points.iter().map(|p| json!({
                    "landmark_id": p.landmark_id,
                    "residual_mm": p.residual_mm,
                    "leave_one_out_error_mm": number(p.leave_one_out_error_mm),
                    "outlier": p.outlier,
                })).collect::<Vec<_>>(),
                "targets": r.predicted_tre.iter().map(|t| json!({
                    "target_id": t.target_id,
                    "predicted_tre_mm": t.predicted_tre_mm,
                    "measured_error_mm": if t.measured { number(t.measured_error_mm) } else { json!(null) },
                })).collect::<Vec<_>>(),
            })
        };
        json!({
            "landmarks": session.landmarks.iter().map(|l| json!({
                "landmark_id": l.landmark_id,
                "tool_id": l.tool_id,
                "spread_mm": l.spread_mm,
                "samples": l.samples,
            })).collect::<Vec<_>>(),
            "pending": session.pending_registration.as_ref().map(registration),
            "registration": session.registration.as_ref().map(registration),
            "verifications": session.verifications.iter().map(|v| json!({
                "landmark_id": v.landmark_id,
                "tool_id": v.tool_id,
                "error_mm": v.error_mm,
                "tolerance_mm": v.tolerance_mm,
                "within_tolerance": v.within_tolerance,
            })).collect::<Vec<_>>(),
        })
    }

    /// The recorder's status as `surgnav record status` gets it.
    async fn grpc_recording(&mut self) -> serde_json::Value {
        let s = self
            .control
            .client
            .get_recording_status(authorised(v1::GetRecordingStatusRequest {}))
            .await
            .unwrap()
            .into_inner();
        serde_json::json!({
            "recording": s.recording, "path": s.path, "frames": s.frames, "updates": s.updates,
            "records_dropped": s.records_dropped, "frames_dropped": s.frames_dropped,
            "bytes_written": s.bytes_written, "stopped": s.stopped,
        })
    }

    /// A headset's camera calibration as `surgnav camera-calibration watch` gets it first.
    async fn grpc_camera_calibration(&mut self, device_id: &str) -> serde_json::Value {
        let mut watch = self
            .control
            .client
            .watch_camera_calibration(authorised(v1::DeviceRef {
                device_id: device_id.to_owned(),
            }))
            .await
            .unwrap()
            .into_inner();
        let Ok(Some(s)) = watch.message().await else {
            return serde_json::Value::Null;
        };
        serde_json::json!({
            "calibration_id": s.calibration_id, "views_accepted": s.views_accepted,
            "views_required": s.views_required, "grid_cols": s.grid_cols, "grid_rows": s.grid_rows,
            "covered_cells": s.covered_cells, "coverage": s.coverage,
            "required_coverage": s.required_coverage, "missing_tilts": s.missing_tilts,
        })
    }

    fn serve_console(&mut self, listener: TcpListener) {
        let (stop, stopped) = oneshot::channel::<()>();
        let tls = self.identity.control_tls_config().unwrap();
        let console = self.console.clone();
        let task = tokio::spawn(async move {
            console::serve(listener, console, &tls, async {
                let _ = stopped.await;
            })
            .await
            .unwrap();
        });
        self.stop_console = Some((stop, task));
    }

    /// Stops the console's listener (the rest of the server runs on).
    pub async fn stop_console(&mut self) {
        if let Some((stop, task)) = self.stop_console.take() {
            let _ = stop.send(());
            task.await.unwrap();
        }
    }

    /// Serves the console again on its address.
    pub async fn restart_console(&mut self) {
        let listener = TcpListener::bind(self.address).await.unwrap();
        self.serve_console(listener);
    }

    /// Serves a new console on the same address and state directory, as a restarted server
    /// would: it knows nothing but what the state directory holds (its logins among it).
    pub async fn replace_console(&mut self) {
        self.stop_console().await;
        self.console = new_console(
            &self.hub,
            &self.stream,
            &self.recorder,
            &self.camera_views,
            self._state.path(),
        );
        self.restart_console().await;
    }

    /// What the 3D view should draw for the poses the page drew (`drawn`: `{"tools": [{device_id,
    /// tool_id, frame_sequence}], "headsets": [{device_id, frame_sequence,
    /// camera_frame_sequence}]}`), computed here from what the gRPC service reports (the
    /// registration, the captures, the streamed updates of those frames) and the frames the
    /// headsets sent, by nalgebra: a computation of its own, not the console's.
    async fn grpc_scene(&mut self, drawn: &serde_json::Value) -> serde_json::Value {
        use nalgebra::{Isometry3, Point3, Vector3};
        use serde_json::json;
        let session = self
            .control
            .client
            .get_session(authorised(v1::GetSessionRequest {
                session_id: String::new(),
            }))
            .await
            .unwrap()
            .into_inner();
        let isometry = |t: &Option<v1::RigidTransform>| -> Option<Isometry3<f64>> {
            t.as_ref().and_then(|t| Isometry3::try_from(t).ok())
        };
        let registration = session.registration.as_ref();
        let reference_body =
            registration.map_or("head_reference".to_owned(), |r| r.reference_body.clone());
        let reference_from_image = registration.and_then(|r| isometry(&r.reference_from_image));
        let xyz = |p: Point3<f64>| json!([p.x, p.y, p.z]);
        let planned: Vec<_> = match reference_from_image {
            Some(m) => application()
                .landmarks
                .iter()
                .map(|l| json!({ "name": l.name, "position_mm": xyz(m * l.position_mm) }))
                .collect(),
            None => Vec::new(),
        };
        let captured: Vec<_> = session
            .landmarks
            .iter()
            .map(|l| {
                let p = l.tip_in_reference_mm.unwrap_or_default();
                json!({ "landmark_id": l.landmark_id, "position_mm": [p.x, p.y, p.z] })
            })
            .collect();
        let streamed = self.streamed.lock().unwrap().clone();
        let update = |device: &str, sequence: u64| {
            streamed
                .iter()
                .rev()
                .find(|(d, u)| d == device && u.frame_sequence == sequence)
                .map(|(_, u)| u.clone())
        };
        let reference_from_hmd = |u: &v1::TrackingUpdate| {
            u.bodies
                .iter()
                .find(|b| b.body_id == reference_body)
                .and_then(|b| isometry(&b.hmd_from_body))
                .map(|p| p.inverse())
        };
        let field =
            |v: &serde_json::Value, key: &str| v[key].as_str().unwrap_or_default().to_owned();
        let tools: Vec<_> = drawn["tools"]
            .as_array()
            .cloned()
            .unwrap_or_default()
            .iter()
            .map(|t| {
                let (device, tool) = (field(t, "device_id"), field(t, "tool_id"));
                let sequence = t["frame_sequence"].as_u64().unwrap_or(0);
                let expected = update(&device, sequence).and_then(|u| {
                    let hmd_from_tip = u
                        .tools
                        .iter()
                        .find(|x| x.tool_id == tool)
                        .and_then(|x| isometry(&x.hmd_from_tip))?;
                    let reference_from_tip = reference_from_hmd(&u)? * hmd_from_tip;
                    let handle = reference_from_tip.rotation * Vector3::z();
                    Some(json!({
                        "tip_mm": xyz(Point3::from(reference_from_tip.translation.vector)),
                        "handle_direction": [handle.x, handle.y, handle.z],
                    }))
                });
                json!({ "device_id": device, "tool_id": tool, "frame_sequence": sequence, "expected": expected })
            })
            .collect();
        let headsets: Vec<_> = drawn["headsets"]
            .as_array()
            .cloned()
            .unwrap_or_default()
            .iter()
            .map(|h| {
                let device = field(h, "device_id");
                let sequence = h["frame_sequence"].as_u64().unwrap_or(0);
                let camera_sequence = h["camera_frame_sequence"].as_u64().unwrap_or(0);
                let hmd_from_camera = self.sent_hmd_from_camera(&device, camera_sequence);
                let expected = update(&device, sequence)
                    .and_then(|u| reference_from_hmd(&u))
                    .zip(hmd_from_camera)
                    .map(|(reference_from_hmd, hmd_from_camera)| {
                        let reference_from_camera = reference_from_hmd * hmd_from_camera;
                        let forward = reference_from_camera.rotation * Vector3::z();
                        json!({
                            "position_mm": xyz(Point3::from(reference_from_camera.translation.vector)),
                            "forward": [forward.x, forward.y, forward.z],
                        })
                    });
                json!({ "device_id": device, "frame_sequence": sequence, "expected": expected })
            })
            .collect();
        json!({
            "registration_id": registration.map(|r| r.registration_id.clone()),
            "planned_landmarks": planned,
            "captured_landmarks": captured,
            "tools": tools,
            "headsets": headsets,
        })
    }

    /// A registration in force for the benchmark's 3D view: adopted as a planning peer's and
    /// accepted (the image 150 mm in front of the reference marker; it has only to be drawn).
    fn bench_registration(&self) -> String {
        let reference_from_image = nalgebra::Isometry3::translation(0.0, 0.0, 150.0);
        let adopted = self
            .hub
            .adopt_registration("", &reference_from_image, "the console benchmark")
            .and_then(|r| self.hub.accept_registration("", &r.registration_id));
        match adopted {
            Ok(_) => "ok".to_owned(),
            Err(e) => format!("error {e}"),
        }
    }

    /// The camera pose headset `device_id` sent with frame `sequence` (if still remembered).
    fn sent_hmd_from_camera(
        &self,
        device_id: &str,
        sequence: u64,
    ) -> Option<nalgebra::Isometry3<f64>> {
        let index = HEADSETS.iter().position(|h| *h == device_id)?;
        let sent = self.scenes[index].2.lock().unwrap();
        let (_, scene, frame) = sent.iter().find(|(s, _, _)| *s == sequence)?;
        Some(scene.frames[*frame].0)
    }

    /// Runs the browser script in `mode` (`test` or `bench`), answering its requests; returns
    /// its output, or the output with the reason it failed.
    pub async fn drive_browser(
        &mut self,
        mode: &str,
        artefacts: &Path,
        extra_env: &[(&str, String)],
    ) -> Result<String, String> {
        let script_dir = repository().join("tests/console");
        if !script_dir.join("node_modules/playwright-core").is_dir() {
            return Err(format!(
                "playwright-core is not installed: run `npm ci --prefix {}` (deploy/test.sh does)",
                script_dir.display()
            ));
        }
        let certificate = base64(self.identity.certificate().as_ref());
        let mut command = Command::new("node");
        command
            .arg(script_dir.join("console.test.mjs"))
            .current_dir(&script_dir)
            .env("CONSOLE_URL", format!("https://{}/", self.address))
            .env("OPERATOR_TOKEN", OPERATOR_SECRET)
            .env("CERTIFICATE_DER_BASE64", certificate)
            .env("ARTEFACTS", artefacts)
            .env("MODE", mode)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        for (key, value) in extra_env {
            command.env(key, value);
        }
        let mut child = command.spawn().map_err(|e| format!("starting node: {e}"))?;
        let mut stdin = child.stdin.take().unwrap();
        let stdout = child.stdout.take().unwrap();
        let stderr = child.stderr.take().unwrap();
        // The script's lines, read off the async threads.
        let (lines, mut requests) = tokio::sync::mpsc::unbounded_channel::<String>();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if lines.send(line).is_err() {
                    return;
                }
            }
        });
        let errors = std::thread::spawn(move || {
            let mut text = String::new();
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                text.push_str(&line);
                text.push('\n');
            }
            text
        });
        let mut output = String::new();
        while let Some(line) = requests.recv().await {
            let Some(request) = line.strip_prefix("@@") else {
                println!("{line}");
                output.push_str(&line);
                output.push('\n');
                continue;
            };
            let (command, argument) = request.split_once(' ').unwrap_or((request, ""));
            let answer = match command {
                "stop" => {
                    self.stop_console().await;
                    "ok".to_owned()
                }
                "start" => {
                    self.restart_console().await;
                    "ok".to_owned()
                }
                "restart" => {
                    self.replace_console().await;
                    "ok".to_owned()
                }
                "bench-registration" => self.bench_registration(),
                "grpc-scene" => {
                    let drawn = serde_json::from_str(argument).unwrap_or_default();
                    self.grpc_scene(&drawn).await.to_string()
                }
                "case" => {
                    let changed_ms = unix_ms();
                    self.control
                        .client
                        .start_case(authorised(v1::StartCaseRequest {
                            session_id: String::new(),
                            case_id: argument.to_owned(),
                        }))
                        .await
                        .unwrap();
                    format!("ok {changed_ms:.3}")
                }
                "grpc-tip" => {
                    let session = self
                        .control
                        .client
                        .get_session(authorised(v1::GetSessionRequest {
                            session_id: String::new(),
                        }))
                        .await
                        .unwrap()
                        .into_inner();
                    session
                        .calibrations
                        .iter()
                        .find(|c| c.tool_id == argument)
                        .and_then(|c| c.tip_offset_mm.as_ref().map(|t| (t, c.rms_residual_mm)))
                        .map_or("none".to_owned(), |(t, rms)| {
                            format!("{} {} {} {}", t.x, t.y, t.z, rms)
                        })
                }
                "scene" => {
                    // `scene DEVICE hole|landmark NAME`
                    let mut words = argument.split(' ');
                    let (device, what, name) = (
                        words.next().unwrap_or_default(),
                        words.next().unwrap_or_default(),
                        words.next().unwrap_or_default().to_owned(),
                    );
                    let choice = match what {
                        "hole" => Ok(SceneChoice::CatheterInHole(name)),
                        "landmark" => Ok(SceneChoice::PointerOnLandmark(name)),
                        other => Err(format!("no scene {other}")),
                    };
                    match choice {
                        Ok(choice) => match self.play(device, choice).await {
                            Ok(frames) => format!("ok {frames}"),
                            Err(e) => format!("error {e}"),
                        },
                        Err(e) => format!("error {e}"),
                    }
                }
                "truth" => {
                    // `truth DEVICE SEQUENCE`
                    let (device, sequence) = argument.split_once(' ').unwrap_or((argument, ""));
                    self.truth(device, sequence.parse().unwrap_or(0))
                        .to_string()
                }
                "mark" => {
                    self.marks
                        .push((argument.to_owned(), std::time::Instant::now()));
                    "ok".to_owned()
                }
                "grpc-session" => self.grpc_session().await.to_string(),
                "grpc-recording" => self.grpc_recording().await.to_string(),
                "grpc-camera-calibration" => {
                    self.grpc_camera_calibration(argument).await.to_string()
                }
                "grpc-compute" => match self
                    .control
                    .client
                    .compute_registration(authorised(v1::ComputeRegistration {
                        session_id: String::new(),
                    }))
                    .await
                {
                    Ok(_) => "computed".to_owned(),
                    Err(status) => status.message().to_owned(),
                },
                other => format!("unknown request {other}"),
            };
            writeln!(stdin, "{answer}").map_err(|e| format!("answering the script: {e}"))?;
        }
        let status = child.wait().map_err(|e| e.to_string())?;
        let errors = errors.join().unwrap_or_default();
        if status.success() {
            Ok(output)
        } else {
            Err(format!("{output}\n{errors}"))
        }
    }

    pub async fn stop(mut self) {
        self.headsets_running.store(false, Ordering::Relaxed);
        for task in std::mem::take(&mut self.headsets) {
            let _ = task.await;
        }
        self.stop_console().await;
        self.control.stop().await;
        self.stream.stop().await;
    }
}

/// Plays `scene` in a loop, a frame every [`FRAME_PERIOD`] at most, each answered (or given up
/// on) before the next, stamped on a capture clock that advances one scene period per frame.
async fn stream_scene(
    mut headset: Headset,
    mut scenes: watch::Receiver<(u64, Arc<Scene>)>,
    answered: watch::Sender<u64>,
    sent: Sent,
    running: Arc<AtomicBool>,
) {
    let mut sequence = 0;
    let (mut generation, mut scene) = scenes.borrow_and_update().clone();
    // Frames into the scene playing: a new scene starts at its first frame.
    let mut played = 0usize;
    let period_ns = (1e9 / SCENE_FPS) as i64;
    let mut capture_time_ns = headset.clock().now_ns();
    let _ = frame;
    while running.load(Ordering::Relaxed) {
        if scenes.has_changed().unwrap_or(false) {
            (generation, scene) = scenes.borrow_and_update().clone();
            played = 0;
        }
        let index = played % scene.frames.len();
        let (hmd_from_camera, width_px, height_px, gray) = scene.frames[index].clone();
        played += 1;
        sequence += 1;
        {
            let mut sent = sent.lock().unwrap();
            sent.push_back((sequence, Arc::clone(&scene), index));
            while sent.len() > SENT_KEPT {
                sent.pop_front();
            }
        }
        capture_time_ns += period_ns;
        let captured = surgnav_hmd::source::CapturedFrame {
            capture_time_ns,
            hmd_from_camera,
            width_px,
            height_px,
            gray,
            world_tracking: Default::default(),
            intrinsics: None,
        };
        let wire = surgnav_hmd::encode::encode(
            &captured,
            0,
            sequence,
            surgnav_hmd::encode::Encoding::RawGray,
        )
        .unwrap();
        send_when_possible(&headset, &wire).await;
        let _ = tokio::time::timeout(Duration::from_secs(2), async {
            loop {
                match headset.next_event().await {
                    Some(HeadsetEvent::Update(u)) if u.update.frame_sequence == sequence => {
                        return;
                    }
                    Some(HeadsetEvent::Closed(_) | HeadsetEvent::Goodbye(_)) | None => return,
                    Some(_) => {}
                }
            }
        })
        .await;
        if played == 1 {
            answered.send_replace(generation);
        }
        tokio::time::sleep(FRAME_PERIOD).await;
    }
    headset.close("test over").await;
}

/// The console as the server makes it, on the rig's hub, headsets, recorder, camera views and
/// state directory.
fn new_console(
    hub: &SessionHub,
    stream: &TestServer,
    recorder: &Recorder,
    camera_views: &CameraViews,
    state_dir: &Path,
) -> Console {
    Console::new(
        hub.clone(),
        OperatorToken::from_secret(OPERATOR_SECRET, "test"),
        ConsoleConfig::default(),
    )
    .with_state_dir(state_dir)
    .with_streaming(stream.handle.clone())
    .with_recorder(recorder.clone())
    .with_camera_views(camera_views.clone())
}

fn unix_ms() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64() * 1e3)
}

fn base64(bytes: &[u8]) -> String {
    const ALPHABET: &[u8] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::new();
    for chunk in bytes.chunks(3) {
        let b = [
            chunk[0],
            *chunk.get(1).unwrap_or(&0),
            *chunk.get(2).unwrap_or(&0),
        ];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for i in 0..4 {
            if i <= chunk.len() {
                out.push(ALPHABET[((n >> (18 - 6 * i)) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}
