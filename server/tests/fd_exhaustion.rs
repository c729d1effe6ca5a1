//! `surgnav-server serve` run with few file descriptors (`prlimit`, as a tight systemd
//! `LimitNOFILE` would) while a flood of idle TCP connections from several addresses hits its
//! control port: the server runs out of descriptors while the flood holds, stays up, and once
//! the flood stops the operator gets in and a save (which needs descriptors of its own) lands.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

use std::io::BufRead;
use std::net::{Ipv4Addr, SocketAddr};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use surgnav_proto::v1;
use tonic::metadata::MetadataValue;

/// Descriptors the server may hold: what it opens at start and a few dozen more, well below
/// the listener's default connection cap (64) plus what it holds already.
const NOFILE: u32 = 72;
/// Flood sources: more addresses than the per-address cap needs to fill the overall cap.
const FLOOD_ADDRESSES: u8 = 12;
const FLOOD_PER_ADDRESS: usize = 24;
const WAIT: Duration = Duration::from_secs(30);

struct Serve(Child);

impl Drop for Serve {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn open_descriptors(pid: u32) -> usize {
    std::fs::read_dir(format!("/proc/{pid}/fd")).map_or(0, |d| d.count())
}

async fn flood(control: SocketAddr) -> Vec<tokio::net::TcpStream> {
    let mut held = Vec::new();
    for source in 2..2 + FLOOD_ADDRESSES {
        for _ in 0..FLOOD_PER_ADDRESS {
            let socket = tokio::net::TcpSocket::new_v4().unwrap();
            socket
                .bind(SocketAddr::from((Ipv4Addr::new(127, 0, 0, source), 0)))
                .unwrap();
            // The kernel completes connections the server has not accepted yet, up to its
            // backlog; past it a connect may hang: those are given up.
            if let Ok(Ok(stream)) =
                tokio::time::timeout(Duration::from_millis(200), socket.connect(control)).await
            {
                held.push(stream);
            }
        }
    }
    held
}

async fn save_session(control: SocketAddr, certificate: &[u8], secret: &str) -> Result<(), String> {
    let mut client = surgnav_proto::control_client::connect(&control.to_string(), certificate)
        .await
        .map_err(|e| format!("connect: {e:?}"))?;
    let mut request = tonic::Request::new(v1::SaveSessionRequest {
        session_id: String::new(),
    });
    let bearer: MetadataValue<_> = format!("Bearer {secret}").parse().unwrap();
    request.metadata_mut().insert("authorization", bearer);
    client
        .save_session(request)
        .await
        .map(|_| ())
        .map_err(|e| format!("save: {e}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_descriptor_flood_on_the_control_port_passes_and_the_operator_then_saves() {
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("state");
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/examples/minimal.toml");
    let control = SocketAddr::from(([127, 0, 0, 1], free_port()));
    let mut child = Command::new("prlimit")
        .arg(format!("--nofile={NOFILE}:{NOFILE}"))
        .arg("--")
        .arg(env!("CARGO_BIN_EXE_surgnav-server"))
        .args(["serve", "--config"])
        .arg(&config)
        .arg("--state-dir")
        .arg(&state)
        .arg("--control-listen")
        .arg(control.to_string())
        .args([
            "--quic-listen",
            "127.0.0.1:0",
            "--console-listen",
            "127.0.0.1:0",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("prlimit (util-linux) runs surgnav-server");
    let stdout = child.stdout.take().unwrap();
    let server = Serve(child);
    let ready = std::io::BufReader::new(stdout)
        .lines()
        .map_while(Result::ok)
        .any(|line| line.starts_with("pairing: "));
    assert!(ready, "the server stopped before it was ready");
    let pid = server.0.id();
    let at_start = open_descriptors(pid);
    assert!(
        at_start < NOFILE as usize,
        "{at_start} descriptors open at start"
    );

    let held = flood(control).await;
    assert!(
        held.len() > NOFILE as usize,
        "the flood reached only {} connections",
        held.len()
    );
    // The server takes what its descriptors allow (it hits its limit) and stays up.
    let deadline = Instant::now() + Duration::from_secs(3);
    let mut most = 0;
    while Instant::now() < deadline {
        most = most.max(open_descriptors(pid));
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(
        most + 4 >= NOFILE as usize,
        "the flood never brought the server near its descriptor limit ({most} of {NOFILE})"
    );
    drop(held);

    let certificate = std::fs::read(state.join("quic-cert.der")).unwrap();
    let secret = std::fs::read_to_string(state.join("operator.token")).unwrap();
    let started = Instant::now();
    let mut last = String::new();
    while started.elapsed() < WAIT {
        match save_session(control, &certificate, secret.trim()).await {
            Ok(()) => break,
            Err(e) => last = e,
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    assert!(
        started.elapsed() < WAIT,
        "the operator never got in after the flood: {last}"
    );
    assert!(
        state.join("sessions/default.json").exists(),
        "the save landed"
    );
    let mut server = server;
    assert!(
        server.0.try_wait().unwrap().is_none(),
        "the server is still running"
    );
}
