//! A server killed in the middle of a save (`SURGNAV_CRASH_AT`: the process aborts at a point of
//! the write, as `kill -9` would leave it) starts again with the old state or the new one, never
//! a torn or missing one, and without setting anything aside: for the session file, the device
//! credentials, the operator token and the server's key and certificate, at each point of the
//! write; and it leaves no crashed write's temporary behind.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

use std::io::BufRead;
use std::net::SocketAddr;
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use surgnav_proto::v1;
use surgnav_proto::v1::control_client::ControlClient;
use tonic::metadata::MetadataValue;
use tonic::transport::Channel;

const POINTS: [&str; 3] = ["temporary-half", "temporary-synced", "renamed"];
const WAIT: Duration = Duration::from_secs(30);
const SIGABRT: i32 = 6;

struct Serve {
    child: Child,
    control: SocketAddr,
    state: PathBuf,
}

impl Drop for Serve {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn server() -> Command {
    Command::new(env!("CARGO_BIN_EXE_surgnav-server"))
}

/// `surgnav-server serve` on `state`, crashing where `crash_at` says; `None` when it died
/// before it was ready (a crash at start), with how it ended.
fn serve(state: &Path, crash_at: Option<&str>) -> Result<Serve, ExitStatus> {
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/examples/minimal.toml");
    let control = SocketAddr::from(([127, 0, 0, 1], free_port()));
    let mut command = server();
    command
        .args(["serve", "--config"])
        .arg(&config)
        .arg("--state-dir")
        .arg(state)
        .arg("--control-listen")
        .arg(control.to_string())
        .args([
            "--quic-listen",
            "127.0.0.1:0",
            "--console-listen",
            "127.0.0.1:0",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::null());
    if let Some(at) = crash_at {
        command.env("SURGNAV_CRASH_AT", at);
    }
    let mut child = command.spawn().unwrap();
    let stdout = child.stdout.take().unwrap();
    let ready = std::io::BufReader::new(stdout)
        .lines()
        .map_while(Result::ok)
        .any(|line| line.starts_with("pairing: "));
    if !ready {
        return Err(child.wait().unwrap());
    }
    Ok(Serve {
        child,
        control,
        state: state.to_owned(),
    })
}

impl Serve {
    async fn client(&self) -> ControlClient<Channel> {
        let certificate = std::fs::read(self.state.join("quic-cert.der")).unwrap();
        let started = Instant::now();
        loop {
            match surgnav_proto::control_client::connect(&self.control.to_string(), &certificate)
                .await
            {
                Ok(client) => return client,
                Err(e) if started.elapsed() > WAIT => panic!("no control service: {e:?}"),
                Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
            }
        }
    }

    fn request<T>(&self, message: T) -> tonic::Request<T> {
        let secret = std::fs::read_to_string(self.state.join("operator.token")).unwrap();
        let mut request = tonic::Request::new(message);
        let bearer: MetadataValue<_> = format!("Bearer {}", secret.trim()).parse().unwrap();
        request.metadata_mut().insert("authorization", bearer);
        request
    }

    async fn snapshot(&self) -> v1::SessionSnapshot {
        let request = self.request(v1::GetSessionRequest::default());
        self.client()
            .await
            .get_session(request)
            .await
            .unwrap()
            .into_inner()
    }

    /// Waits for the process to end by itself.
    fn ended(mut self) -> ExitStatus {
        let started = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                return status;
            }
            assert!(started.elapsed() < WAIT, "the server did not crash");
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

fn stray_files(state: &Path) -> Vec<String> {
    let mut found = Vec::new();
    for dir in [state.to_owned(), state.join("sessions")] {
        for entry in std::fs::read_dir(dir).into_iter().flatten().flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            // Set aside, or a crashed write's temporary the next start did not sweep.
            if name.contains("unreadable") || name.contains(".tmp-") {
                found.push(name);
            }
        }
    }
    found
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_crash_in_a_session_save_leaves_the_old_or_the_new_session() {
    for point in POINTS {
        let dir = tempfile::tempdir().unwrap();
        let state = dir.path().join("state");
        // The old state: saved, no case.
        let first = serve(&state, None).unwrap();
        let request = first.request(v1::SaveSessionRequest::default());
        first.client().await.save_session(request).await.unwrap();
        drop(first);

        // The new state (a case started) is being saved when the server dies.
        let crashing = serve(&state, Some(&format!("{point}:default.json"))).unwrap();
        let request = crashing.request(v1::StartCaseRequest {
            session_id: String::new(),
            case_id: "case-1".into(),
        });
        let answer = crashing.client().await.start_case(request).await;
        assert!(
            answer.is_err(),
            "{point}: the call was answered: {answer:?}"
        );
        let ended = crashing.ended();
        assert_eq!(ended.signal(), Some(SIGABRT), "{point}: {ended:?}");

        let again = serve(&state, None).unwrap();
        let snapshot = again.snapshot().await;
        assert!(snapshot.alarms.is_empty(), "{point}: {:?}", snapshot.alarms);
        assert!(
            stray_files(&state).is_empty(),
            "{point}: {:?}",
            stray_files(&state)
        );
        // Renamed: the new file is whole (only the folder entry was not synced yet).
        let expected = if point == "renamed" { "case-1" } else { "" };
        assert_eq!(snapshot.case_id, expected, "{point}");
    }
}

#[test]
fn a_crash_in_a_pairing_leaves_the_old_or_the_new_credentials() {
    let pair = |state: &Path, device: &str, crash_at: Option<&str>| {
        let mut command = server();
        command
            .args(["pair", "--device-id", device, "--state-dir"])
            .arg(state)
            .stdout(Stdio::piped())
            .stderr(Stdio::null());
        if let Some(at) = crash_at {
            command.env("SURGNAV_CRASH_AT", at);
        }
        command.output().unwrap()
    };
    for point in POINTS {
        let dir = tempfile::tempdir().unwrap();
        let state = dir.path().join("state");
        let first = pair(&state, "hl2-a", None);
        assert!(first.status.success());
        let crashed = pair(
            &state,
            "hl2-b",
            Some(&format!("{point}:device-credentials.json")),
        );
        assert_eq!(crashed.status.signal(), Some(SIGABRT), "{point}");
        let text = std::fs::read_to_string(state.join("device-credentials.json")).unwrap();
        assert!(
            text.contains("hl2-a"),
            "{point}: the old pairing survives: {text}"
        );
        assert_eq!(
            text.contains("hl2-b"),
            point == "renamed",
            "{point}: {text}"
        );
        // The file reads back: pairing another works on top of it.
        assert!(pair(&state, "hl2-c", None).status.success(), "{point}");
    }
}

#[test]
fn a_crash_while_the_first_start_writes_the_operator_token_leaves_none_or_a_whole_one() {
    for point in POINTS {
        let dir = tempfile::tempdir().unwrap();
        let state = dir.path().join("state");
        let crashed = serve(&state, Some(&format!("{point}:operator.token")));
        let status = crashed.err().expect("the server crashed at start");
        assert_eq!(status.signal(), Some(SIGABRT), "{point}");
        let token = state.join("operator.token");
        let kept = std::fs::read_to_string(&token).ok();
        assert_eq!(kept.is_some(), point == "renamed", "{point}: {kept:?}");
        // The next start uses the whole token, or makes one.
        let again = serve(&state, None).unwrap();
        let after = std::fs::read_to_string(&token).unwrap();
        if let Some(kept) = kept {
            assert_eq!(after, kept, "{point}");
        }
        drop(again);
    }
}

#[test]
fn a_crash_while_the_first_start_writes_the_key_or_certificate_leaves_an_identity_that_starts() {
    for file in ["quic-key.der", "quic-cert.der"] {
        for point in POINTS {
            let dir = tempfile::tempdir().unwrap();
            let state = dir.path().join("state");
            let crashed = serve(&state, Some(&format!("{point}:{file}")));
            let status = crashed.err().expect("the server crashed at start");
            assert_eq!(status.signal(), Some(SIGABRT), "{file} {point}");
            let certificate = std::fs::read(state.join("quic-cert.der")).ok();
            assert_eq!(
                certificate.is_some(),
                file == "quic-cert.der" && point == "renamed",
                "{file} {point}"
            );
            // The next start has a whole identity: the one whose certificate was written, or
            // a new pair (no certificate was handed out without its key).
            let again = serve(&state, None).unwrap();
            let after = std::fs::read(state.join("quic-cert.der")).unwrap();
            if let Some(certificate) = certificate {
                assert_eq!(after, certificate, "{file} {point}: the identity was kept");
            }
            assert!(state.join("quic-key.der").exists(), "{file} {point}");
            assert!(
                stray_files(&state).is_empty(),
                "{file} {point}: {:?}",
                stray_files(&state)
            );
            drop(again);
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_refuses_the_change_with_a_clear_error_and_the_saved_session_stays() {
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("state");
    let first = serve(&state, None).unwrap();
    let request = first.request(v1::StartCaseRequest {
        session_id: String::new(),
        case_id: "case-1".into(),
    });
    first.client().await.start_case(request).await.unwrap();
    drop(first);
    let saved = std::fs::read(state.join("sessions/default.json")).unwrap();

    // Every write of the session file now fails as on a full disk.
    let full = serve(&state, Some("enospc:default.json")).unwrap();
    let request = full.request(v1::StartCaseRequest {
        session_id: String::new(),
        case_id: "case-2".into(),
    });
    let refused = full.client().await.start_case(request).await.unwrap_err();
    let message = refused.message();
    assert!(
        message.contains("default.json") && message.contains("No space left on device"),
        "{refused:?}"
    );
    // The server says the state is not on disk, and stays up for the operator.
    let snapshot = full.snapshot().await;
    assert!(
        snapshot
            .alarms
            .iter()
            .any(|a| a.contains("NOT saved") || a.contains("not saved")),
        "{:?}",
        snapshot.alarms
    );
    assert_eq!(
        std::fs::read(state.join("sessions/default.json")).unwrap(),
        saved,
        "the file on disk is the last one saved"
    );
    let leftovers: Vec<_> = std::fs::read_dir(state.join("sessions"))
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".tmp-"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    drop(full);
    let again = serve(&state, None).unwrap();
    assert_eq!(again.snapshot().await.case_id, "case-1");
}
