//! `surgnav device`, `camera-calibration` and `time-offset` against the real control service
//! (in-process, TLS, operator token) and a session hub over the ventricular-catheter example.
//! No headset streams: the hub is given the device's pose stream and static-body poses
//! directly, as its processor would, so the steps' refusals and a full time-offset estimate
//! with accept run through the command line.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::Arc;

use bytes::Bytes;
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use surgnav_core::frame::{CameraFrame, FrameImage, ImageEncoding, PixelFormat};
use surgnav_server::auth::{DeviceToken, OperatorToken};
use surgnav_server::control::{ControlService, serve};
use surgnav_server::session::{SessionConfig, SessionHub};
use surgnav_server::stream::{ServerIdentity, StreamConfig, StreamServer};
use surgnav_vision::TrackerOptions;

const SECRET: &str = "operator-secret-for-tests-0123456789";

/// A control service running on its own thread until dropped.
struct Server {
    address: String,
    hub: SessionHub,
    state_dir: tempfile::TempDir,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Server {
    fn start() -> Self {
        let state_dir = tempfile::tempdir().unwrap();
        let config = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../config/examples/ventricular_catheter.toml");
        let application = surgnav_config::load(&config).unwrap();
        // Writes quic-cert.der into the state directory, where the CLI looks.
        let identity = ServerIdentity::load_or_create(state_dir.path()).unwrap();
        let token_file = state_dir.path().join("operator.token");
        std::fs::write(&token_file, format!("{SECRET}\n")).unwrap();
        let token = OperatorToken::from_secret(SECRET, token_file.display().to_string());
        let hub = SessionHub::new(
            Arc::new(application.clone()),
            SessionConfig::default(),
            TrackerOptions::default(),
            false,
            Some(state_dir.path()),
            "default",
        );
        let hub_for_test = hub.clone();
        // Not run (no headsets): it answers the session and device listings.
        let streaming = StreamServer::new(
            StreamConfig::new(
                application.name.clone(),
                DeviceToken::from_secret("device-secret-for-tests", "test"),
            ),
            hub.clone(),
        );
        let service = ControlService::new(application.name.clone())
            .with_streaming(streaming.handle(), identity.fingerprint())
            .with_sessions(hub.clone());
        // Bound (and listening) before the CLI runs: its connection waits
        // in the backlog until the service accepts it.
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        listener.set_nonblocking(true).unwrap();
        let address = listener.local_addr().unwrap().to_string();
        let tls = identity.control_tls_config().unwrap();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let thread = std::thread::spawn(move || {
            let runtime = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .unwrap();
            runtime.block_on(async move {
                let listener = tokio::net::TcpListener::from_std(listener).unwrap();
                serve(listener, service, token, tls, async {
                    let _ = stopped.await;
                })
                .await
                .unwrap();
            });
        });
        Self {
            address,
            hub: hub_for_test,
            state_dir,
            stop: Some(stop),
            thread: Some(thread),
        }
    }

    fn token_file(&self) -> PathBuf {
        self.state_dir.path().join("operator.token")
    }

    /// Runs `surgnav ARGS --server … --token-file …`.
    fn surgnav(&self, args: &[&str]) -> Output {
        let token_file = self.token_file();
        Command::new(env!("CARGO_BIN_EXE_surgnav"))
            .args(args)
            .args(["--server", &self.address, "--token-file"])
            .arg(token_file)
            .output()
            .unwrap()
    }

    fn ok(&self, args: &[&str]) -> String {
        let output = self.surgnav(args);
        assert!(
            output.status.success(),
            "{args:?} failed: {}",
            String::from_utf8_lossy(&output.stderr)
        );
        String::from_utf8(output.stdout).unwrap()
    }

    fn json(&self, args: &[&str]) -> serde_json::Value {
        let mut with_json = args.to_vec();
        with_json.push("--json");
        let stdout = self.ok(&with_json);
        serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("{args:?}: {e}: {stdout}"))
    }

    /// Runs a command that must be refused; returns its stderr.
    fn refused(&self, args: &[&str]) -> String {
        let output = self.surgnav(args);
        assert_eq!(
            output.status.code(),
            Some(1),
            "{args:?} was not refused: {}",
            String::from_utf8_lossy(&output.stdout)
        );
        String::from_utf8(output.stderr).unwrap()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

fn frame(capture_time_ns: i64, hmd_from_camera: Isometry3<f64>) -> CameraFrame {
    CameraFrame {
        sequence: 1,
        camera_id: 0,
        capture_time_ns,
        hmd_from_camera,
        image: FrameImage::new(
            PixelFormat::Gray8,
            ImageEncoding::Raw { stride_bytes: 4 },
            4,
            4,
            Bytes::from(vec![0u8; 16]),
        )
        .unwrap(),
        intrinsics_override: None,
        world_tracking: Default::default(),
    }
}

fn head_pose(t_s: f64) -> Isometry3<f64> {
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

#[test]
fn device_steps_are_refused_with_the_reason_before_the_headset_streams() {
    let server = Server::start();
    let stderr = server.refused(&["device", "hl2-a"]);
    assert!(
        stderr.starts_with("error: NOT_FOUND: device \"hl2-a\""),
        "{stderr}"
    );
    server.hub.device("hl2-a");
    let stderr = server.refused(&["camera-calibration", "start", "--device", "hl2-a"]);
    assert!(
        stderr.starts_with("error: FAILED_PRECONDITION: device \"hl2-a\" has sent no frame yet"),
        "{stderr}"
    );
    let stderr = server.refused(&["camera-calibration", "accept", "--device", "hl2-a"]);
    assert!(stderr.starts_with("error: NOT_FOUND:"), "{stderr}");
    let stderr = server.refused(&[
        "time-offset",
        "start",
        "--device",
        "hl2-a",
        "--body",
        "nope",
    ]);
    assert!(
        stderr.starts_with("error: INVALID_ARGUMENT: unknown body \"nope\"; this application has"),
        "{stderr}"
    );
    let shown = server.ok(&["device", "hl2-a"]);
    assert!(shown.contains("none accepted"), "{shown}");
}

#[test]
fn a_time_offset_estimated_and_accepted_shows_in_the_device_record_and_its_file() {
    let server = Server::start();
    let device = server.hub.device("hl2-a");
    let started = server.json(&[
        "time-offset",
        "start",
        "--device",
        "hl2-a",
        "--body",
        "table_reference",
        "--duration",
        "4",
    ]);
    assert_eq!(started["phase"], "collecting");
    // A pending estimate cannot be accepted before it exists.
    let stderr = server.refused(&["time-offset", "accept", "--device", "hl2-a"]);
    assert!(
        stderr.contains("is collecting: nothing to accept"),
        "{stderr}"
    );
    // 30 Hz frames stamped with the pose 15 ms late; the static body 400 mm ahead.
    let hmd_from_body = Isometry3::translation(0.0, 30.0, 400.0);
    for k in 0..130 {
        let t_s = f64::from(k) / 30.0;
        let t_ns = (t_s * 1e9) as i64;
        device.frame_received(&frame(t_ns, head_pose(t_s + 0.015)));
        device.observe(
            t_ns,
            &[(
                "table_reference".to_owned(),
                head_pose(t_s).inverse() * hmd_from_body,
            )],
            0,
        );
    }
    let shown = server.json(&["time-offset", "show", "--device", "hl2-a"]);
    assert_eq!(shown["phase"], "pending", "{shown}");
    let offset_ms = shown["result"]["offset_ms"].as_f64().unwrap();
    assert!((offset_ms - 15.0).abs() < 2.0, "{shown}");
    let text = server.ok(&["time-offset", "accept", "--device", "hl2-a"]);
    assert!(text.contains("re-stamped from its pose stream"), "{text}");
    let record = server.json(&["device", "hl2-a"]);
    assert_eq!(
        record["time_offset"]["offset_ms"].as_f64().unwrap(),
        offset_ms
    );
    let file = record["file"].as_str().unwrap();
    assert!(Path::new(file).ends_with("devices/hl2-a.json"), "{record}");
    assert!(
        std::fs::read_to_string(file)
            .unwrap()
            .contains("\"time_offset\"")
    );
    let stderr = server.refused(&["time-offset", "reject", "--device", "hl2-a"]);
    assert!(
        stderr.contains("is accepted: nothing to reject"),
        "{stderr}"
    );
}

#[test]
fn a_print_scale_is_started_on_a_multi_marker_body_and_refused_on_a_single_marker_one() {
    let server = Server::start();
    server.hub.device("hl2-a");
    let stderr = server.refused(&[
        "print-scale",
        "start",
        "--device",
        "hl2-a",
        "--body",
        "pointer_50",
    ]);
    assert!(
        stderr.starts_with("error: INVALID_ARGUMENT: body_id: body \"pointer_50\" has 1 marker"),
        "{stderr}"
    );
    // By default the application's first multi-marker body: the calibrator.
    let started = server.json(&["print-scale", "start", "--device", "hl2-a"]);
    assert_eq!(started["body_id"], "calibrator", "{started}");
    assert_eq!(started["phase"], "collecting");
    assert_eq!(started["session_id"], "default");
    let stderr = server.refused(&["print-scale", "accept", "--device", "hl2-a"]);
    assert!(
        stderr.contains("is collecting: nothing to accept"),
        "{stderr}"
    );
    let cancelled = server.json(&["print-scale", "cancel", "--device", "hl2-a"]);
    assert_eq!(cancelled["phase"], "cancelled");
    let shown = server.ok(&["device", "hl2-a"]);
    assert!(
        shown.contains("latest print-scale estimate: scale-"),
        "{shown}"
    );
}
