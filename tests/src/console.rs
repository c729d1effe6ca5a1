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
use surgnav_server::console::{self, Console, ConsoleConfig};
use surgnav_server::control::ControlService;
use surgnav_server::session::{SessionConfig, SessionHub};
use surgnav_server::stream::ServerIdentity;
use tokio::net::TcpListener;
use tokio::sync::oneshot;

use crate::operator::{
    OPERATOR_SECRET, RunningControl, authorised, start_control, start_with_sessions,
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
struct Scene {
    camera: surgnav_hmd::source::CameraSpec,
    frames: Vec<(nalgebra::Isometry3<f64>, u32, u32, bytes::Bytes)>,
}

/// `seconds` of `scenario` (the pointer_80 for a pivot), rendered off the async threads.
async fn scene(scenario: surgnav_sim::ScenarioKind, seconds: f64, seed: u64) -> Scene {
    tokio::task::spawn_blocking(move || {
        let mut args = surgnav_sim::cli::SimArgs::new(
            scenario,
            repository().join("config/examples/ventricular_catheter.toml"),
        )
        .unwrap();
        args.frames = (seconds * SCENE_FPS).round() as usize;
        args.fps = SCENE_FPS;
        args.seed = seed;
        args.supersample = 1;
        if scenario == surgnav_sim::ScenarioKind::Pivot {
            args.tool = Some("pointer_80".to_owned());
        }
        let sim = args.simulator().unwrap();
        let camera = surgnav_hmd::source::CameraSpec {
            camera_id: 0,
            name: "simulated".to_owned(),
            intrinsics: *sim.reported_intrinsics(),
        };
        let frames = (0..sim.frame_count())
            .map(|i| {
                let f = sim.frame(i);
                (
                    f.reported_hmd_from_camera,
                    f.image.width,
                    f.image.height,
                    bytes::Bytes::from(f.image.data),
                )
            })
            .collect();
        Scene { camera, frames }
    })
    .await
    .unwrap()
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
    stop_console: Option<(oneshot::Sender<()>, tokio::task::JoinHandle<()>)>,
    headsets_running: Arc<AtomicBool>,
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
        let stream = start_with_sessions(config(), hub.clone()).await;
        let control = start_control(
            ControlService::new(application.name.clone())
                .with_streaming(
                    stream.handle.clone(),
                    surgnav_server::stream::Fingerprint([0; 32]),
                )
                .with_sessions(hub.clone()),
        )
        .await;
        let console = Console::new(
            hub.clone(),
            OperatorToken::from_secret(OPERATOR_SECRET, "test"),
            ConsoleConfig::default(),
        )
        .with_streaming(stream.handle.clone());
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
            stop_console: None,
            headsets_running,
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
            let scene = scene(scenario, 6.0, 7).await;
            let mut config = rig.stream.headset(device_id);
            config.cameras = vec![surgnav_hmd::runner::camera_description(&scene.camera)];
            let headset = connect(&endpoint(), &config).await.unwrap();
            rig.headsets.push(tokio::spawn(stream_scene(
                headset,
                scene,
                rig.headsets_running.clone(),
            )));
        }
        rig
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
async fn stream_scene(mut headset: Headset, scene: Scene, running: Arc<AtomicBool>) {
    let mut sequence = 0;
    let period_ns = (1e9 / SCENE_FPS) as i64;
    let mut capture_time_ns = headset.clock().now_ns();
    let _ = frame;
    while running.load(Ordering::Relaxed) {
        let (hmd_from_camera, width_px, height_px, gray) =
            scene.frames[sequence as usize % scene.frames.len()].clone();
        sequence += 1;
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
        tokio::time::sleep(FRAME_PERIOD).await;
    }
    headset.close("test over").await;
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
