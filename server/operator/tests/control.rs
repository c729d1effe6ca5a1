//! `surgnav` against the real control service, started in-process on
//! 127.0.0.1:0 with TLS, the operator token and a session hub over the
//! ventricular-catheter example. No headset connects, so no frames arrive:
//! these tests cover what the operator can do and be refused without one.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::Arc;

use surgnav_server::auth::{DeviceToken, OperatorToken};
use surgnav_server::control::{ControlService, serve};
use surgnav_server::session::{SessionConfig, SessionHub};
use surgnav_server::stream::{ServerIdentity, StreamConfig, StreamServer};
use surgnav_vision::TrackerOptions;

const SECRET: &str = "operator-secret-for-tests-0123456789";

/// A control service running on its own thread until dropped.
struct Server {
    address: String,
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
            .with_sessions(hub);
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

#[test]
fn session_show_is_empty_then_save_writes_the_file_it_names() {
    let server = Server::start();
    let shown = server.ok(&["session", "show"]);
    assert!(shown.contains("session default"), "{shown}");
    assert!(shown.contains("empty"), "{shown}");

    let file = server.state_dir.path().join("sessions/default.json");
    assert!(!file.exists());
    let saved = server.ok(&["session", "save"]);
    assert!(
        saved.contains(&format!("saved session default to {}", file.display())),
        "{saved}"
    );
    assert!(file.exists(), "{} not written", file.display());

    let loaded = server.ok(&["session", "load"]);
    assert!(loaded.contains("loaded session default from"), "{loaded}");
    let snapshot = server.json(&["session", "show"]);
    assert_eq!(snapshot["file"], file.display().to_string());
    assert_eq!(snapshot["calibrations"].as_array().unwrap().len(), 0);
    assert!(snapshot["registration"].is_null());
}

#[test]
fn an_unknown_session_is_not_found() {
    let server = Server::start();
    let stderr = server.refused(&["session", "show", "--session", "or-9"]);
    assert!(
        stderr.starts_with("error: NOT_FOUND: unknown session \"or-9\""),
        "{stderr}"
    );
}

#[test]
fn calibration_start_waits_for_the_tool_and_cancel_cancels_it() {
    let server = Server::start();
    let start = [
        "calibration",
        "start",
        "--tool",
        "pointer_80",
        "--method",
        "pivot",
        "--duration",
        "20",
    ];
    let text = server.ok(&start);
    assert!(
        text.contains("pointer_80 pivot: WAITING_FOR_TOOL"),
        "{text}"
    );
    assert!(text.contains("0.0/20.0 s"), "{text}");
    let id = text.split_whitespace().next().unwrap().to_owned();

    // The tool is busy with that step until it ends.
    let busy = server.refused(&start);
    assert!(busy.starts_with("error: FAILED_PRECONDITION:"), "{busy}");
    assert!(busy.contains("busy"), "{busy}");

    let cancelled = server.json(&["calibration", "cancel", &id]);
    assert_eq!(cancelled["calibration_id"], id);
    assert_eq!(cancelled["phase"], "cancelled");

    // Following a finished calibration reports how it ended.
    let watched = server.refused(&["calibration", "watch", &id]);
    assert!(
        watched.contains(&format!("calibration {id} was cancelled")),
        "{watched}"
    );
    let result = server.refused(&["calibration", "result", &id]);
    assert!(
        result.starts_with("error: FAILED_PRECONDITION:"),
        "{result}"
    );

    // The tool is free again; the new step is listed in the session.
    let started = server.json(&start);
    assert_eq!(started["phase"], "waiting_for_tool");
    assert_eq!(started["tool_id"], "pointer_80");
    assert_eq!(started["method"], "pivot");
    let session = server.json(&["session", "show"]);
    assert_eq!(
        session["active"][0]["calibration_id"],
        started["calibration_id"]
    );
}

struct KillOnDrop(std::process::Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn start_with_wait_follows_the_calibration_until_it_is_cancelled() {
    use std::io::BufRead;
    let server = Server::start();
    let child = Command::new(env!("CARGO_BIN_EXE_surgnav"))
        .args([
            "calibration",
            "start",
            "--tool",
            "pointer_80",
            "--method",
            "pivot",
            "--wait",
            "--json",
            "--server",
            &server.address,
            "--token-file",
        ])
        .arg(server.token_file())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Killed if an assertion fails, so the server's drain never waits on it.
    let mut child = KillOnDrop(child);
    let mut lines = std::io::BufReader::new(child.0.stdout.take().unwrap()).lines();
    // The first progress line is printed once the watch is open: the signal
    // that the calibration runs and is followed.
    let first: serde_json::Value = serde_json::from_str(&lines.next().unwrap().unwrap()).unwrap();
    assert_eq!(first["phase"], "waiting_for_tool");
    let id = first["calibration_id"].as_str().unwrap().to_owned();
    server.ok(&["calibration", "cancel", &id]);
    let last: serde_json::Value = serde_json::from_str(&lines.next().unwrap().unwrap()).unwrap();
    assert_eq!(last["phase"], "cancelled");
    assert!(lines.next().is_none(), "nothing follows the terminal phase");
    let status = child.0.wait().unwrap();
    assert_eq!(status.code(), Some(1));
    let mut stderr = String::new();
    std::io::Read::read_to_string(&mut child.0.stderr.take().unwrap(), &mut stderr).unwrap();
    assert!(
        stderr.contains(&format!("calibration {id} was cancelled")),
        "{stderr}"
    );
}

#[test]
fn a_calibration_of_an_unknown_tool_is_an_invalid_argument() {
    let server = Server::start();
    let stderr = server.refused(&[
        "calibration",
        "start",
        "--tool",
        "scalpel",
        "--method",
        "spin",
    ]);
    assert!(
        stderr.starts_with("error: INVALID_ARGUMENT: unknown tool \"scalpel\""),
        "{stderr}"
    );
}

#[test]
fn registration_compute_is_refused_with_too_few_point_pairs() {
    let server = Server::start();
    let stderr = server.refused(&["registration", "compute"]);
    assert!(
        stderr.starts_with("error: FAILED_PRECONDITION:"),
        "{stderr}"
    );
    assert!(stderr.contains("too few point pairs"), "{stderr}");
}

#[test]
fn landmark_undo_with_nothing_captured_is_refused() {
    let server = Server::start();
    let stderr = server.refused(&["landmark", "undo"]);
    assert!(
        stderr.starts_with("error: NOT_FOUND: no landmark has been captured"),
        "{stderr}"
    );
    let named = server.refused(&["landmark", "undo", "nasion"]);
    assert!(
        named.contains("\"nasion\" has not been captured"),
        "{named}"
    );
}

#[test]
fn captures_and_checks_that_cannot_start_say_why() {
    let server = Server::start();
    let uncalibrated = server.refused(&["landmark", "capture", "nasion", "--tool", "pointer_80"]);
    assert!(
        uncalibrated.contains("calibrate it first"),
        "{uncalibrated}"
    );
    let unknown = server.refused(&["landmark", "capture", "glabella_x"]);
    assert!(
        unknown.starts_with("error: INVALID_ARGUMENT: unknown landmark"),
        "{unknown}"
    );
    let verify = server.refused(&["verify", "nasion"]);
    assert!(verify.contains("no registration is in force"), "{verify}");
    let nudge = server.refused(&["registration", "nudge", "--axis", "z", "--rotate-deg", "2"]);
    assert!(
        nudge.contains("no registration is in force to nudge"),
        "{nudge}"
    );
    let accept = server.refused(&["registration", "accept", "reg-1"]);
    assert!(accept.starts_with("error: "), "{accept}");
}

#[test]
fn a_wrong_token_is_refused() {
    let server = Server::start();
    let other = tempfile::tempdir().unwrap();
    let wrong = other.path().join("operator.token");
    std::fs::write(&wrong, "not-the-operator-token-at-all\n").unwrap();
    let cert = server.state_dir.path().join("quic-cert.der");
    let output = Command::new(env!("CARGO_BIN_EXE_surgnav"))
        .args([
            "session",
            "show",
            "--server",
            &server.address,
            "--token-file",
        ])
        .arg(&wrong)
        .arg("--server-cert")
        .arg(&cert)
        .output()
        .unwrap();
    assert_eq!(output.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.starts_with("error: UNAUTHENTICATED: wrong operator token"),
        "{stderr}"
    );
}

#[test]
fn a_missing_token_file_is_named() {
    let server = Server::start();
    let output = Command::new(env!("CARGO_BIN_EXE_surgnav"))
        .args([
            "server-info",
            "--server",
            &server.address,
            "--token-file",
            "/nonexistent/operator.token",
        ])
        .output()
        .unwrap();
    assert_eq!(output.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("reading the operator token /nonexistent/operator.token"),
        "{stderr}"
    );
}

#[test]
fn json_output_parses_for_listings() {
    let server = Server::start();
    let info = server.json(&["server-info"]);
    assert_eq!(info["protocol_version"], surgnav_proto::PROTOCOL_VERSION);
    assert_eq!(info["certificate_sha256"].as_str().unwrap().len(), 64);
    let sessions = server.json(&["sessions"]);
    assert!(sessions["sessions"].is_array(), "{sessions}");
    let devices = server.json(&["devices"]);
    assert_eq!(devices["devices"].as_array().unwrap().len(), 0);
    let text = server.ok(&["devices"]);
    assert_eq!(text, "no devices\n");
}

#[test]
fn watch_with_a_negative_rate_is_an_invalid_argument() {
    let server = Server::start();
    let stderr = server.refused(&["watch", "--rate", "-1"]);
    assert!(stderr.starts_with("error: INVALID_ARGUMENT:"), "{stderr}");
    assert!(stderr.contains("max_rate_hz"), "{stderr}");
}

#[test]
fn a_server_with_another_certificate_is_not_trusted() {
    let server = Server::start();
    let other = tempfile::tempdir().unwrap();
    let impostor = other.path().join("impostor.der");
    let certificate = ServerIdentity::generate().unwrap().certificate().to_vec();
    std::fs::write(&impostor, certificate).unwrap();
    let output = server.surgnav(&["server-info", "--server-cert", impostor.to_str().unwrap()]);
    assert_eq!(output.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.starts_with(&format!("error: connecting to {} over TLS", server.address)),
        "{stderr}"
    );
}

#[test]
fn an_unreachable_server_is_named() {
    let server = Server::start();
    // A port that was just free: nothing listens there.
    let closed = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .to_string();
    let output = Command::new(env!("CARGO_BIN_EXE_surgnav"))
        .args(["sessions", "--server", &closed, "--token-file"])
        .arg(server.token_file())
        .output()
        .unwrap();
    assert_eq!(output.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.starts_with(&format!("error: connecting to {closed} over TLS")),
        "{stderr}"
    );
}
