#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

//! OpenIGTLink against an independent peer (pyigtl 0.3.4, see `surgnav_tests::peers`) and
//! against bad input: pyigtl clients receive the transforms the gRPC API reports, in header
//! versions 1 and 2, and send a POINT list that arrives as a proposal; surgnav dials a
//! pyigtl server and dials again when it restarts; a peer that sends bytes that are not
//! OpenIGTLink, or stops reading, is closed while another keeps receiving.

use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Child, ChildStdout, Command, Stdio};
use std::sync::Arc;
use std::time::Duration;

use nalgebra::{Isometry3, Matrix4, Translation3, UnitQuaternion};
use surgnav_core::update::{BodyUpdate, PoseQuality, ToolUpdate, TrackingState, TrackingUpdate};
use surgnav_hmd::encode::{Encoding, encode};
use surgnav_hmd::source::CapturedFrame;
use surgnav_hmd::source::surgnav_sim::camera::CameraPreset;
use surgnav_hmd::source::surgnav_sim::{ScenarioKind, ScenarioSettings, SimSettings, Simulator};
use surgnav_igtl::{
    Command as IgtlCommand, Content, DecodeError, Decoder, HEADER_SIZE, Message, QueryKind,
};
use surgnav_proto::clock::UnixClock;
use surgnav_proto::v1;
use surgnav_server::control::ControlService;
use surgnav_server::igtl::{
    self, IgtlOptions, PeerContext, PeerEnd, Published, TransformTable, run_peer, spawn_publisher,
};
use surgnav_server::session::proposals::ProposalBook;
use surgnav_server::session::{SessionConfig, SessionHub};
use surgnav_tests::operator::{authorised, start_control, start_with_sessions};
use surgnav_tests::peers::peers_python;
use surgnav_tests::{WAIT, config, echo, endpoint, send_when_possible, start};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{broadcast, watch};
use tokio_util::sync::CancellationToken;

/// f32 on the wire: about 1e-7 relative, so 1e-4 mm on translations of a few hundred mm and
/// 1e-6 on rotation entries.
const WIRE_TRANSLATION_MM: f64 = 1e-3;
const WIRE_ROTATION: f64 = 1e-5;

/// The ventricular-catheter application with the pointer published under PLUS's stylus
/// names and proposals accepted; the pointer's tip known by design (as if calibrated), so
/// its tip is tracked from the first frame.
fn application() -> surgnav_config::Application {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/examples/ventricular_catheter.toml"
    );
    let mut app = surgnav_config::load(Path::new(path)).unwrap();
    let pointer = app
        .tools
        .iter_mut()
        .find(|t| t.name == "pointer_80")
        .unwrap();
    pointer.tip = surgnav_config::Tip::Design {
        tip_in_body_mm: nalgebra::Point3::new(0.0, -150.0, -5.0),
    };
    app.openigtlink = surgnav_config::OpenIgtlink {
        accept_proposals: true,
        recording_commands: false,
        publish: Some(vec!["pointer_80".into()]),
        body_frames: vec![("pointer_80".into(), "Stylus".into())],
        tip_frames: vec![("pointer_80".into(), "StylusTip".into())],
        image_frame: None,
        headset_frame: None,
    };
    app
}

const NAMES: [&str; 4] = [
    "StylusToReference",
    "StylusTipToReference",
    "StylusTipToStylus",
    "ReferenceToHmd1",
];

fn matrix_of(t: &v1::RigidTransform) -> Matrix4<f64> {
    Matrix4::from_row_slice(&t.row_major)
}

fn close(received: &Matrix4<f64>, expected: &Matrix4<f64>) -> Result<(), String> {
    for r in 0..4 {
        for c in 0..4 {
            let tolerance = if c == 3 {
                WIRE_TRANSLATION_MM
            } else {
                WIRE_ROTATION
            };
            let d = (received[(r, c)] - expected[(r, c)]).abs();
            if d > tolerance {
                return Err(format!("({r},{c}) differs by {d}:\n{received}\n{expected}"));
            }
        }
    }
    Ok(())
}

/// A pyigtl script run in the peers' venv, its stdout read line by line.
struct Peer {
    child: Child,
    lines: BufReader<ChildStdout>,
}

impl Peer {
    fn start(script: &str, args: &[String]) -> Self {
        let mut child = Command::new(peers_python())
            .arg("-u")
            .arg("-c")
            .arg(script)
            .args(args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("start the pyigtl peer");
        let lines = BufReader::new(child.stdout.take().unwrap());
        Self { child, lines }
    }

    /// The next line the script prints (blocking: call from spawn_blocking).
    fn line(&mut self) -> String {
        let mut line = String::new();
        self.lines.read_line(&mut line).unwrap();
        assert!(!line.is_empty(), "the pyigtl peer exited early");
        line.trim().to_owned()
    }

    async fn next_line(mut self) -> (Self, String) {
        tokio::time::timeout(
            WAIT * 3,
            tokio::task::spawn_blocking(move || {
                let line = self.line();
                (self, line)
            }),
        )
        .await
        .expect("the pyigtl peer said nothing in time")
        .unwrap()
    }

    fn tell(&mut self, line: &str) {
        let stdin = self.child.stdin.as_mut().unwrap();
        writeln!(stdin, "{line}").unwrap();
        stdin.flush().unwrap();
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A pyigtl client: handshake with a command (which also announces its header version),
/// `ready`, then one JSON line with the first `OK` message of each name, then (on
/// `points` from stdin) sends a POINT list.
const CLIENT: &str = r#"
import json, sys, time
import numpy as np
import pyigtl
port, version = int(sys.argv[1]), int(sys.argv[2])
names = sys.argv[3].split(",")
client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=port)
hello = pyigtl.StringMessage('<Command Name="RequestChannelIds"/>', device_name="CMD_1")
hello.header_version = version
if version >= 2:
    hello.metadata = {"MRMLNodeName": "hello"}
client.send_message(hello)
ack = client.wait_for_message("ACK_1", timeout=20)
print(json.dumps({"ack": ack.string, "version": ack.header_version}))
print("ready")
out = {}
deadline = time.time() + 30
while len(out) < len(names) and time.time() < deadline:
    for name in names:
        if name in out:
            continue
        m = client.wait_for_message(name, timeout=0.05)
        if m is None:
            continue
        if version >= 2 and m.metadata.get("TransformStatus") != "OK":
            continue
        out[name] = {"matrix": m.matrix.tolist(), "metadata": dict(m.metadata), "version": m.header_version}
print(json.dumps(out))
if sys.stdin.readline().strip() == "points":
    points = pyigtl.PointMessage(
        positions=[[10.5, -20.0, 30.25], [1.0, 2.0, 3.0]],
        names=["Entry", "Target"],
        device_name="Plan",
    )
    points.header_version = version
    client.send_message(points)
    print("sent")
    sys.stdin.readline()
client.stop()
"#;

/// Renders head-motion frames of `app` and returns the first in which the pointer and the
/// patient reference are both in view, with its intrinsics.
fn frame_with_pointer_and_reference(
    app: &surgnav_config::Application,
) -> (surgnav_core::camera::Intrinsics, CapturedFrame) {
    let frames = 60;
    let scene = surgnav_hmd::source::surgnav_sim::Scene::from_application(
        app,
        ScenarioKind::HeadMotion,
        &ScenarioSettings {
            duration_s: 2.0,
            ..ScenarioSettings::default()
        },
    )
    .unwrap();
    let camera = CameraPreset::Hl2Pv760x428;
    let simulator = Simulator::new(
        scene,
        camera.intrinsics().unwrap(),
        SimSettings {
            frames,
            fps: 30.0,
            ..SimSettings::default()
        },
    )
    .unwrap();
    let intrinsics = *simulator.reported_intrinsics();
    for index in 0..frames {
        let frame = simulator.frame(index);
        let seen = |id: &str| {
            frame
                .truth
                .bodies
                .iter()
                .any(|b| b.name == id && !b.markers.is_empty())
        };
        if seen("pointer_80") && seen("head_reference") {
            return (
                intrinsics,
                CapturedFrame {
                    capture_time_ns: 0,
                    hmd_from_camera: frame.reported_hmd_from_camera,
                    width_px: intrinsics.width_px(),
                    height_px: intrinsics.height_px(),
                    gray: bytes::Bytes::from(frame.image.data),
                    world_tracking: Default::default(),
                    intrinsics: None,
                },
            );
        }
    }
    panic!("no simulated frame shows both the pointer and the reference");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pyigtl_clients_receive_the_transforms_the_grpc_api_reports_and_propose_points() {
    let app = application();
    let (intrinsics, captured) = frame_with_pointer_and_reference(&app);
    let hub = SessionHub::new(
        Arc::new(app),
        SessionConfig::default(),
        surgnav_vision::TrackerOptions::default(),
        false,
        None,
        "default",
    );
    let book = Arc::new(ProposalBook::new());
    let stop = CancellationToken::new();
    let context =
        igtl::session_context(&hub, book.clone(), &IgtlOptions::default(), stop.clone()).unwrap();
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let port = listener.local_addr().unwrap().port();
    let serving = tokio::spawn(igtl::serve(listener, context, 8, stop.clone()));

    let server = start_with_sessions(config(), hub.clone()).await;
    let mut control = start_control(
        ControlService::new("test")
            .with_sessions(hub.clone())
            .with_proposals(book),
    )
    .await;
    let mut watch = control
        .client
        .watch_tracking(authorised(v1::WatchTrackingRequest {
            device_id: "hl2-a".into(),
            ..Default::default()
        }))
        .await
        .unwrap()
        .into_inner();

    // Both clients connected and their header versions known before any tracking.
    let names = NAMES.join(",");
    let mut peers = Vec::new();
    for version in [1, 2] {
        let peer = Peer::start(
            CLIENT,
            &[port.to_string(), version.to_string(), names.clone()],
        );
        let (peer, ack) = peer.next_line().await;
        let ack: serde_json::Value = serde_json::from_str(&ack).unwrap();
        assert_eq!(
            ack["ack"],
            r#"<CommandReply Status="SUCCESS" Message="surgnav"/>"#
        );
        assert_eq!(ack["version"], version, "replies in the client's version");
        let (peer, ready) = peer.next_line().await;
        assert_eq!(ready, "ready");
        peers.push(peer);
    }

    let mut headset_config = server.headset("hl2-a");
    headset_config.cameras = vec![v1::CameraDescription {
        camera_id: 0,
        name: "sim".into(),
        intrinsics: Some((&intrinsics).into()),
    }];
    let endpoint = endpoint();
    let headset = surgnav_hmd::connect(&endpoint, &headset_config)
        .await
        .unwrap();
    // One frame at a time until one is tracked: that update is the last one published.
    let mut reported = None;
    for sequence in 1..=5 {
        let frame = CapturedFrame {
            capture_time_ns: headset.clock().now_ns(),
            ..captured.clone()
        };
        headset.send_frame(&encode(&frame, 0, sequence, Encoding::RawGray).unwrap());
        let event = loop {
            let event = tokio::time::timeout(WAIT, watch.message())
                .await
                .expect("no tracking event")
                .unwrap()
                .unwrap();
            if event.update.as_ref().unwrap().frame_sequence == sequence {
                break event;
            }
        };
        let update = event.update.unwrap();
        let tracked = |id: &str| {
            update
                .bodies
                .iter()
                .any(|b| b.body_id == id && b.state() == v1::TrackingState::Tracked)
        };
        if tracked("pointer_80") && tracked("head_reference") {
            reported = Some(update);
            break;
        }
    }
    let update = reported.expect("the pointer and the reference were never tracked");
    let body = |id: &str| {
        matrix_of(
            update
                .bodies
                .iter()
                .find(|b| b.body_id == id)
                .unwrap()
                .hmd_from_body
                .as_ref()
                .unwrap(),
        )
    };
    let hmd_from_tip = matrix_of(
        update
            .tools
            .iter()
            .find(|t| t.tool_id == "pointer_80")
            .unwrap()
            .hmd_from_tip
            .as_ref()
            .unwrap(),
    );
    let reference_from_hmd = body("head_reference").try_inverse().unwrap();
    let expected = [
        ("StylusToReference", reference_from_hmd * body("pointer_80")),
        ("StylusTipToReference", reference_from_hmd * hmd_from_tip),
        (
            "StylusTipToStylus",
            body("pointer_80").try_inverse().unwrap() * hmd_from_tip,
        ),
        ("ReferenceToHmd1", body("head_reference")),
    ];

    let mut received = Vec::new();
    for (peer, version) in peers.into_iter().zip([1, 2]) {
        let (peer, line) = peer.next_line().await;
        let messages: serde_json::Value = serde_json::from_str(&line).unwrap();
        for (name, matrix) in &expected {
            let m = &messages[name];
            assert!(m.is_object(), "v{version}: {name} not received: {line}");
            let rows: Vec<f64> = m["matrix"]
                .as_array()
                .unwrap()
                .iter()
                .flat_map(|row| row.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()))
                .collect();
            close(&Matrix4::from_row_slice(&rows), matrix)
                .unwrap_or_else(|e| panic!("v{version} {name}: {e}"));
            assert_eq!(m["version"], version);
            if version == 2 {
                assert_eq!(m["metadata"]["TransformStatus"], "OK", "{name}");
                assert_eq!(m["metadata"]["TransformValid"], "true", "{name}");
            } else {
                assert_eq!(
                    m["metadata"],
                    serde_json::json!({}),
                    "v1 carries no metadata"
                );
            }
        }
        received.push(peer);
    }

    // A POINT list from the v2 client is a proposal, not in force, until accepted.
    let mut v2 = received.pop().unwrap();
    v2.tell("points");
    let (mut v2, sent) = v2.next_line().await;
    assert_eq!(sent, "sent");
    let listed = tokio::time::timeout(WAIT, async {
        loop {
            let listed = control
                .client
                .list_proposals(authorised(v1::ListProposalsRequest::default()))
                .await
                .unwrap()
                .into_inner()
                .proposals;
            if !listed.is_empty() {
                break listed;
            }
            // A polling interval (the API has no watch of proposals), under a deadline.
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    })
    .await
    .expect("the POINT list never arrived as a proposal");
    assert_eq!(listed.len(), 1);
    let proposal = &listed[0];
    assert_eq!(proposal.decision, "pending");
    assert_eq!(proposal.device_name, "Plan");
    let Some(v1::proposal::Content::Points(points)) = &proposal.content else {
        panic!("not a point list: {proposal:?}");
    };
    let names: Vec<&str> = points.points.iter().map(|p| p.name.as_str()).collect();
    assert_eq!(names, ["Entry", "Target"]);
    let entry = points.points[0].position_mm.unwrap();
    assert_eq!((entry.x, entry.y, entry.z), (10.5, -20.0, 30.25));
    let accepted = control
        .client
        .accept_proposal(authorised(v1::ProposalRef {
            session_id: String::new(),
            proposal_id: proposal.proposal_id.clone(),
        }))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(accepted.decision, "accepted");
    let again = control
        .client
        .reject_proposal(authorised(v1::ProposalRef {
            session_id: String::new(),
            proposal_id: proposal.proposal_id.clone(),
        }))
        .await
        .unwrap_err();
    assert_eq!(again.code(), tonic::Code::FailedPrecondition);
    let audit = control
        .client
        .get_audit(authorised(v1::GetAuditRequest::default()))
        .await
        .unwrap()
        .into_inner();
    assert!(
        audit.entries.iter().any(|e| e.actor == "operator"
            && e.action
                .starts_with(&format!("accept {}", proposal.proposal_id))),
        "{:?}",
        audit.entries
    );
    v2.tell("done");
    drop(v2);
    drop(received);

    stop.cancel();
    serving.await.unwrap();
    control.stop().await;
    headset.close("done").await;
    server.stop().await;
}

// ------------------------------------------------------------------ a test publisher

fn pose(x: f64, yaw: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(x, 2.0 * x - 40.0, 300.0 - x),
        UnitQuaternion::from_euler_angles(0.2, -0.1, yaw),
    )
}

/// An update in which the pointer sits at `reference_from_pointer` from the reference.
fn update(sequence: u64, reference_from_pointer: Isometry3<f64>) -> TrackingUpdate {
    let hmd_from_reference = pose(120.0, 0.4);
    let hmd_from_pointer = hmd_from_reference * reference_from_pointer;
    let body = |id: &str, p: Isometry3<f64>| BodyUpdate {
        body_id: id.into(),
        state: TrackingState::Tracked,
        hmd_from_body: Some(p),
        quality: PoseQuality::default(),
    };
    TrackingUpdate {
        frame_sequence: sequence,
        capture_time_ns: 1_766_000_000_000_000_000 + sequence as i64,
        bodies: vec![
            body("pointer_80", hmd_from_pointer),
            body("head_reference", hmd_from_reference),
        ],
        tools: vec![ToolUpdate {
            tool_id: "pointer_80".into(),
            body_id: "pointer_80".into(),
            state: TrackingState::Tracked,
            hmd_from_tip: Some(hmd_from_pointer * Isometry3::translation(0.0, -150.0, -5.0)),
        }],
        hmd_from_image: None,
        timings: Default::default(),
        frames_dropped: 0,
        server_receive_ns: 0,
        server_send_ns: 0,
        camera_world_pose: Default::default(),
    }
}

struct Feed {
    updates: broadcast::Sender<(String, TrackingUpdate)>,
    published: watch::Receiver<Arc<Published>>,
    context: Arc<PeerContext>,
    stop: CancellationToken,
    _registration: watch::Sender<Option<Isometry3<f64>>>,
}

/// A publisher fed by the test instead of a hub.
fn feed(min_interval: Duration, write_timeout: Duration, initial_version: u16) -> Feed {
    let names = igtl::application_names(&application()).unwrap();
    let (updates, receiver) = broadcast::channel(1024);
    let (registration, registration_rx) = watch::channel(None);
    let stop = CancellationToken::new();
    let published = spawn_publisher(
        TransformTable::new(names),
        receiver,
        registration_rx,
        UnixClock::new(),
        stop.clone(),
    );
    let context = Arc::new(PeerContext {
        session_id: "default".into(),
        published: published.clone(),
        proposals: None,
        registration_name: "ImageToReference".into(),
        min_interval,
        write_timeout,
        max_body_bytes: 1 << 20,
        initial_version,
        clock: UnixClock::new(),
        recorder: None,
    });
    Feed {
        updates,
        published,
        context,
        stop,
        _registration: registration,
    }
}

impl Feed {
    /// Sends an update and waits until the publisher has taken it in.
    async fn push(&mut self, sequence: u64, reference_from_pointer: Isometry3<f64>) {
        let before = self.published.borrow_and_update().sequence;
        self.updates
            .send(("hl2-a".into(), update(sequence, reference_from_pointer)))
            .unwrap();
        tokio::time::timeout(WAIT, async {
            while self.published.borrow_and_update().sequence == before {
                self.published.changed().await.unwrap();
            }
        })
        .await
        .expect("the publisher took no update");
    }
}

/// Reads messages from `stream` until one named `name` satisfies `want`.
async fn read_until(
    stream: &mut TcpStream,
    decoder: &mut Decoder,
    mut want: impl FnMut(&Message) -> bool,
) -> Message {
    let mut buffer = vec![0u8; 16 * 1024];
    tokio::time::timeout(WAIT, async {
        loop {
            while let Some(message) = decoder.next_message().unwrap() {
                if want(&message) {
                    return message;
                }
            }
            let n = stream.read(&mut buffer).await.unwrap();
            assert!(n > 0, "closed by the server");
            decoder.push(&buffer[..n]);
        }
    })
    .await
    .expect("the awaited message never came")
}

fn stylus_at(message: &Message, expected: &Isometry3<f64>) -> bool {
    message.device_name == "StylusToReference"
        && matches!(&message.content, Content::Transform(t)
            if close(&t.matrix(), &expected.to_homogeneous()).is_ok())
}

/// Accepts one connection and runs it, returning why it ended.
async fn accept_one(
    listener: &TcpListener,
    context: Arc<PeerContext>,
    stop: CancellationToken,
) -> tokio::task::JoinHandle<PeerEnd> {
    let (stream, address) = listener.accept().await.unwrap();
    tokio::spawn(run_peer(stream, format!("client {address}"), context, stop))
}

fn header(type_name: &str, body_size: u64, crc: u64) -> Vec<u8> {
    let mut out = vec![0u8; HEADER_SIZE];
    out[1] = 1;
    out[2..2 + type_name.len()].copy_from_slice(type_name.as_bytes());
    out[14..19].copy_from_slice(b"Probe");
    out[42..50].copy_from_slice(&body_size.to_be_bytes());
    out[50..58].copy_from_slice(&crc.to_be_bytes());
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_closes_only_its_connection_and_a_good_client_keeps_receiving() {
    let mut feed = feed(Duration::ZERO, Duration::from_secs(2), 1);
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let address = listener.local_addr().unwrap();

    let mut good = TcpStream::connect(address).await.unwrap();
    let good_end = accept_one(&listener, feed.context.clone(), feed.stop.clone()).await;
    let mut good_decoder = Decoder::default();
    let first = pose(10.0, 0.1);
    feed.push(1, first).await;
    read_until(&mut good, &mut good_decoder, |m| stylus_at(m, &first)).await;

    let mut valid = Message::new(
        "Probe",
        Content::Query {
            kind: QueryKind::Get,
            of: "STATUS".into(),
            body: vec![],
        },
    )
    .encode()
    .unwrap();
    let mut wrong_crc = Message::new(
        "Probe",
        Content::Transform(surgnav_igtl::Transform::IDENTITY),
    )
    .encode()
    .unwrap();
    wrong_crc[HEADER_SIZE + 1] ^= 0xff;
    type Case = (&'static str, Vec<u8>, fn(&PeerEnd) -> bool);
    let cases: Vec<Case> = vec![
        (
            "wrong CRC",
            wrong_crc,
            |e| matches!(e, PeerEnd::Invalid(DecodeError::Crc { type_name, .. }) if type_name == "TRANSFORM"),
        ),
        (
            "a body of 4 GB",
            header("IMAGE", 4 << 30, 0),
            |e| matches!(e, PeerEnd::Invalid(DecodeError::BodyTooLarge { body_size, .. }) if *body_size == 4 << 30),
        ),
        ("a truncated header", valid[..30].to_vec(), |e| {
            matches!(
                e,
                PeerEnd::Invalid(DecodeError::Truncated {
                    part: "header",
                    have: 30,
                    ..
                })
            )
        }),
        (
            "not OpenIGTLink",
            b"GET / HTTP/1.1\r\nHost: x\r\n\r\n".repeat(3),
            |e| {
                matches!(
                    e,
                    PeerEnd::Invalid(
                        DecodeError::UnsupportedVersion { .. } | DecodeError::BadTypeName { .. }
                    )
                )
            },
        ),
    ];
    for (what, bytes, expected) in cases {
        let mut bad = TcpStream::connect(address).await.unwrap();
        let end = accept_one(&listener, feed.context.clone(), feed.stop.clone()).await;
        bad.write_all(&bytes).await.unwrap();
        if what == "a truncated header" {
            bad.shutdown().await.unwrap();
        }
        let end = tokio::time::timeout(WAIT, end)
            .await
            .unwrap_or_else(|_| panic!("{what}: the connection stayed open"))
            .unwrap();
        assert!(expected(&end), "{what}: ended as {end:?}");
        // Closed on the server's side: the peer reads end of stream (or a reset).
        let mut rest = Vec::new();
        let _ = tokio::time::timeout(WAIT, bad.read_to_end(&mut rest))
            .await
            .unwrap();
    }

    // An unknown type (PLUS's CLIENTINFO) is skipped by its size; the connection stays.
    let mut plus = TcpStream::connect(address).await.unwrap();
    let _plus_end = accept_one(&listener, feed.context.clone(), feed.stop.clone()).await;
    let mut client_info = Message::new(
        "Client",
        Content::Unknown {
            type_name: "CLIENTINFO".into(),
            body: b"<ClientInfo><MessageTypes/></ClientInfo>".to_vec(),
        },
    )
    .encode()
    .unwrap();
    client_info.append(&mut valid);
    plus.write_all(&client_info).await.unwrap();
    let mut plus_decoder = Decoder::default();
    let pong = read_until(&mut plus, &mut plus_decoder, |m| {
        matches!(m.content, Content::Status(_))
    })
    .await;
    assert_eq!(pong.device_name, "Probe");

    // Tracking went on, and the good client has every change.
    let second = pose(-35.0, 1.3);
    feed.push(2, second).await;
    read_until(&mut good, &mut good_decoder, |m| stylus_at(m, &second)).await;
    assert!(!good_end.is_finished());
    feed.stop.cancel();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_that_never_reads_is_closed_and_tracking_and_the_others_go_on() {
    let mut feed = feed(Duration::ZERO, Duration::from_millis(300), 1);
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let address = listener.local_addr().unwrap();
    let mut good = TcpStream::connect(address).await.unwrap();
    let good_end = accept_one(&listener, feed.context.clone(), feed.stop.clone()).await;

    let socket = tokio::net::TcpSocket::new_v4().unwrap();
    socket.set_recv_buffer_size(4096).unwrap();
    let _silent = socket.connect(address).await.unwrap();
    let (stream, silent_address) = listener.accept().await.unwrap();
    socket2::SockRef::from(&stream)
        .set_send_buffer_size(8192)
        .unwrap();
    let silent_end = tokio::spawn(run_peer(
        stream,
        format!("client {silent_address}"),
        feed.context.clone(),
        feed.stop.clone(),
    ));

    // The good client reads everything while updates pour in until the silent one is closed.
    let mut good_decoder = Decoder::default();
    let mut sequence: u32 = 0;
    while !silent_end.is_finished() {
        sequence += 1;
        assert!(sequence < 100_000, "the silent client was never closed");
        let p = pose(f64::from(sequence % 200), 0.01 * f64::from(sequence % 100));
        feed.push(u64::from(sequence), p).await;
        read_until(&mut good, &mut good_decoder, |m| stylus_at(m, &p)).await;
    }
    let end = silent_end.await.unwrap();
    assert!(matches!(end, PeerEnd::Stalled), "{end:?}");
    let last = pose(77.0, 2.0);
    feed.push(u64::from(sequence) + 1, last).await;
    read_until(&mut good, &mut good_decoder, |m| stylus_at(m, &last)).await;
    assert!(!good_end.is_finished());
    feed.stop.cancel();
}

/// A pyigtl server on `port`: prints `ready` once listening, then one JSON line with the first
/// StylusToReference it receives whose x translation is `argv[2]` (what the client held from
/// before, sent as it connects, may come first), or the last one it received within 30 s.
const SERVER: &str = r#"
import json, sys, time
import pyigtl
server = pyigtl.OpenIGTLinkServer(port=int(sys.argv[1]), local_server=True)
print("ready")
wanted_x = float(sys.argv[2])
deadline = time.monotonic() + 30
m = None
while time.monotonic() < deadline:
    received = server.wait_for_message("StylusToReference", timeout=max(0.1, deadline - time.monotonic()))
    if received is not None:
        m = received
        if abs(m.matrix[0][3] - wanted_x) < 1e-3:
            break
print(json.dumps({"matrix": m.matrix.tolist(), "metadata": dict(m.metadata), "version": m.header_version} if m else None))
server.stop()
"#;

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn client_mode_sends_to_a_pyigtl_server_and_dials_again_when_it_restarts() {
    let mut feed = feed(Duration::from_millis(10), Duration::from_secs(2), 2);
    let port = free_port();
    let dialing = tokio::spawn(igtl::connect(
        format!("127.0.0.1:{port}"),
        feed.context.clone(),
        Duration::from_millis(50),
        feed.stop.clone(),
    ));
    for (round, reference_from_pointer) in
        [pose(5.0, 0.2), pose(-60.0, 2.2)].into_iter().enumerate()
    {
        let wanted_x = reference_from_pointer.translation.x.to_string();
        let server = Peer::start(SERVER, &[port.to_string(), wanted_x]);
        let (server, ready) = server.next_line().await;
        assert_eq!(ready, "ready");
        feed.push(round as u64 + 1, reference_from_pointer).await;
        // Keep the transform fresh while the server waits for it.
        let pushing = {
            let updates = feed.updates.clone();
            tokio::spawn(async move {
                for i in 0.. {
                    let _ = updates.send(("hl2-a".into(), update(100 + i, reference_from_pointer)));
                    tokio::time::sleep(Duration::from_millis(20)).await;
                }
            })
        };
        let (server, line) = server.next_line().await;
        pushing.abort();
        let m: serde_json::Value = serde_json::from_str(&line).unwrap();
        assert!(m.is_object(), "round {round}: nothing received");
        let rows: Vec<f64> = m["matrix"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|row| row.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()))
            .collect();
        close(
            &Matrix4::from_row_slice(&rows),
            &reference_from_pointer.to_homogeneous(),
        )
        .unwrap_or_else(|e| panic!("round {round}: {e}"));
        assert_eq!(m["version"], 2);
        assert_eq!(m["metadata"]["TransformStatus"], "OK");
        drop(server);
    }
    feed.stop.cancel();
    tokio::time::timeout(WAIT, dialing).await.unwrap().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn commands_get_the_published_transform_as_string_and_as_command() {
    let mut feed = feed(Duration::ZERO, Duration::from_secs(2), 1);
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let mut client = TcpStream::connect(listener.local_addr().unwrap())
        .await
        .unwrap();
    let _end = accept_one(&listener, feed.context.clone(), feed.stop.clone()).await;
    let reference_from_stylus = pose(12.0, 0.3);
    feed.push(1, reference_from_stylus).await;
    let numbers_in = |reply: &str| -> Matrix4<f64> {
        assert!(reply.contains(r#"Status="SUCCESS""#), "{reply}");
        let message = reply
            .split("Message=\"")
            .nth(1)
            .unwrap()
            .split('"')
            .next()
            .unwrap();
        let numbers: Vec<f64> = message.split(' ').map(|n| n.parse().unwrap()).collect();
        Matrix4::from_row_slice(&numbers)
    };
    let text = r#"<Command Name="GetTransform" TransformName="StylusToReference"/>"#;

    // PLUS's legacy form: STRING CMD_<uid>, answered by STRING ACK_<uid> (header v1).
    let legacy = Message::new("CMD_17", Content::String(surgnav_igtl::Text::utf8(text)));
    client.write_all(&legacy.encode().unwrap()).await.unwrap();
    let mut decoder = Decoder::default();
    let ack = read_until(&mut client, &mut decoder, |m| m.device_name == "ACK_17").await;
    assert_eq!(ack.version, 1);
    let Content::String(reply) = &ack.content else {
        panic!("{ack:?}")
    };
    close(
        &numbers_in(&reply.text),
        &reference_from_stylus.to_homogeneous(),
    )
    .unwrap();

    // Protocol v3: COMMAND, answered by RTS_COMMAND with its id and name, in header v2 now
    // that the client has sent v2.
    let mut command = Message::new(
        "Slicer",
        Content::Command(IgtlCommand {
            command_id: 9,
            name: "GetTransform".into(),
            encoding: 3,
            text: text.into(),
        }),
    );
    command.version = 2;
    client.write_all(&command.encode().unwrap()).await.unwrap();
    let answer = read_until(&mut client, &mut decoder, |m| {
        matches!(m.content, Content::CommandReply(_))
    })
    .await;
    assert_eq!(answer.version, 2);
    let Content::CommandReply(reply) = &answer.content else {
        unreachable!()
    };
    assert_eq!((reply.command_id, reply.name.as_str()), (9, "GetTransform"));
    close(
        &numbers_in(&reply.text),
        &reference_from_stylus.to_homogeneous(),
    )
    .unwrap();

    // Recording is not served: the reply says so.
    let mut start = command.clone();
    start.content = Content::Command(IgtlCommand {
        command_id: 10,
        name: "StartRecording".into(),
        encoding: 3,
        text: r#"<Command Name="StartRecording" OutputFilename="x.mha"/>"#.into(),
    });
    client.write_all(&start.encode().unwrap()).await.unwrap();
    let refused = read_until(
        &mut client,
        &mut decoder,
        |m| matches!(&m.content, Content::CommandReply(c) if c.command_id == 10),
    )
    .await;
    let Content::CommandReply(reply) = &refused.content else {
        unreachable!()
    };
    assert!(
        reply.text.contains(r#"Status="FAIL""#) && reply.text.contains("recording_commands is off"),
        "{}",
        reply.text
    );
    feed.stop.cancel();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_peer_allowed_to_starts_and_stops_the_servers_recording() {
    use surgnav_server::recording::{Recorder, RecorderConfig};
    let feed = feed(Duration::ZERO, Duration::from_secs(2), 1);
    let state = tempfile::tempdir().unwrap();
    let mut config = RecorderConfig::new(state.path().join("recordings"));
    config.free_space_floor_bytes = 0;
    let recorder = Recorder::new(config, UnixClock::new());
    let context = Arc::new(PeerContext {
        recorder: Some(recorder.clone()),
        ..(*feed.context).clone()
    });
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let mut client = TcpStream::connect(listener.local_addr().unwrap())
        .await
        .unwrap();
    let _end = accept_one(&listener, context, feed.stop.clone()).await;
    let mut decoder = Decoder::default();
    let mut ask = async |uid: u32, name: &str| -> String {
        let text = format!(r#"<Command Name="{name}"/>"#);
        let legacy = Message::new(
            format!("CMD_{uid}"),
            Content::String(surgnav_igtl::Text::utf8(text)),
        );
        client.write_all(&legacy.encode().unwrap()).await.unwrap();
        let ack = read_until(&mut client, &mut decoder, |m| {
            m.device_name == format!("ACK_{uid}")
        })
        .await;
        let Content::String(reply) = ack.content else {
            panic!("{ack:?}")
        };
        reply.text
    };

    let started = ask(1, "StartRecording").await;
    assert!(started.contains(r#"Status="SUCCESS""#), "{started}");
    assert!(recorder.is_recording());
    let path = recorder.status().path.unwrap();
    assert!(started.contains(&path.display().to_string()), "{started}");
    let again = ask(2, "StartRecording").await;
    assert!(
        again.contains(r#"Status="FAIL""#),
        "a second start: {again}"
    );
    let status = ask(3, "GetRecordingStatus").await;
    assert!(
        status.contains(r#"Status="SUCCESS" Message="recording "#),
        "{status}"
    );
    let stopped = ask(4, "StopRecording").await;
    assert!(
        stopped.contains(r#"Status="SUCCESS" Message="not recording; last "#),
        "{stopped}"
    );
    assert!(!recorder.is_recording());
    // The file is finished: it has its summary.
    assert!(surgnav_server::track::recorded_devices(&path).is_ok());
    let not_recording = ask(5, "StopRecording").await;
    assert!(
        not_recording.contains(r#"Status="FAIL""#),
        "{not_recording}"
    );
    feed.stop.cancel();
}

/// A pyigtl client: `ready`, then one JSON line with the first `HmdCamera` IMAGE.
const IMAGE_CLIENT: &str = r#"
import json, sys
import pyigtl
client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=int(sys.argv[1]))
print("ready")
m = client.wait_for_message("HmdCamera", timeout=30)
print(json.dumps(None if m is None else {"shape": list(m.image.shape), "pixels": [int(v) for v in m.image.flatten()]}))
client.stop()
"#;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_chosen_headsets_camera_frames_reach_pyigtl_and_our_decoder_as_image() {
    use surgnav_server::igtl::image::{DEVICE_NAME, ImageTap, spawn_image_publisher};
    let (tap, frames) = ImageTap::new(echo(), "hl2-a".to_owned());
    let server = start(config(), tap).await;
    let stop = CancellationToken::new();
    let published = spawn_image_publisher(
        frames,
        DEVICE_NAME.to_owned(),
        Duration::from_millis(10),
        stop.clone(),
    );
    let context = Arc::new(PeerContext {
        session_id: "default".into(),
        published,
        proposals: None,
        registration_name: String::new(),
        min_interval: Duration::from_millis(10),
        write_timeout: Duration::from_secs(2),
        max_body_bytes: 1 << 20,
        initial_version: 1,
        clock: UnixClock::new(),
        recorder: None,
    });
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let address = listener.local_addr().unwrap();
    let serving = tokio::spawn(igtl::serve(listener, context, 4, stop.clone()));
    let peer = Peer::start(IMAGE_CLIENT, &[address.port().to_string()]);
    let (peer, ready) = peer.next_line().await;
    assert_eq!(ready, "ready");
    let mut ours = TcpStream::connect(address).await.unwrap();

    let endpoint = endpoint();
    let headset = surgnav_hmd::connect(&endpoint, &server.headset("hl2-a"))
        .await
        .unwrap();
    send_when_possible(&headset, &surgnav_tests::frame(&headset, 1)).await;
    // The test frame's pixel (x, y) is (y * width + x) % 251.
    let (width, height) = (surgnav_tests::WIDTH, surgnav_tests::HEIGHT);
    let expected: Vec<u8> = (0..width * height).map(|i| (i % 251) as u8).collect();

    let (_peer, line) = peer.next_line().await;
    let m: serde_json::Value = serde_json::from_str(&line).unwrap();
    assert!(m.is_object(), "pyigtl received no image");
    let pixels: Vec<u8> = m["pixels"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| u8::try_from(v.as_u64().unwrap()).unwrap())
        .collect();
    assert_eq!(pixels, expected, "pyigtl's image, shape {}", m["shape"]);

    // Our decoder checks the CRC pyigtl does not.
    let mut decoder = Decoder::default();
    let image = read_until(&mut ours, &mut decoder, |m| m.device_name == DEVICE_NAME).await;
    let Content::Image(image) = image.content else {
        panic!("not an IMAGE")
    };
    assert_eq!(image.size, [width as u16, height as u16, 1]);
    assert_eq!((image.components, image.pixels), (1, expected));

    stop.cancel();
    serving.await.unwrap();
    headset.close("done").await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_registration_from_the_peer_is_a_pending_proposal_in_lps_and_a_non_rigid_one_is_refused()
{
    let feed = feed(Duration::ZERO, Duration::from_secs(2), 1);
    let book = Arc::new(ProposalBook::new());
    let context = Arc::new(PeerContext {
        proposals: Some(book.clone()),
        ..(*feed.context).clone()
    });
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let mut client = TcpStream::connect(listener.local_addr().unwrap())
        .await
        .unwrap();
    let end = accept_one(&listener, context, feed.stop.clone()).await;

    let mut sheared = surgnav_igtl::Transform::IDENTITY;
    sheared.rows[0][1] = 0.5;
    let reference_from_image_ras = pose(40.0, 0.9);
    let mut bytes = Message::new("ImageToReference", Content::Transform(sheared))
        .encode()
        .unwrap();
    bytes.extend(
        Message::new(
            "ImageToReference",
            Content::Transform(surgnav_igtl::Transform::from_isometry(
                &reference_from_image_ras,
            )),
        )
        .encode()
        .unwrap(),
    );
    client.write_all(&bytes).await.unwrap();
    let listed = tokio::time::timeout(WAIT, async {
        loop {
            let listed = book.list("default");
            if !listed.is_empty() {
                break listed;
            }
            // The book has no watch: a polling interval, under a deadline.
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    })
    .await
    .expect("no proposal");
    assert_eq!(
        listed.len(),
        1,
        "the sheared matrix is not proposed: {listed:?}"
    );
    let proposal = &listed[0];
    assert_eq!(
        proposal.decision,
        surgnav_server::session::proposals::Decision::Pending
    );
    let surgnav_server::session::proposals::ProposalContent::Registration {
        reference_from_image,
    } = &proposal.content
    else {
        panic!("not a registration: {proposal:?}")
    };
    let expected = reference_from_image_ras * surgnav_server::igtl::table::lps_from_ras();
    close(
        &reference_from_image.to_homogeneous(),
        &expected.to_homogeneous(),
    )
    .unwrap();
    assert!(
        !end.is_finished(),
        "a refused proposal does not close the connection"
    );
    feed.stop.cancel();

    // The operator accepts it: it becomes the session's pending registration, named for
    // the peer, and goes in force only when the operator accepts that too.
    let hub = SessionHub::new(
        Arc::new(application()),
        SessionConfig::default(),
        surgnav_vision::TrackerOptions::default(),
        false,
        None,
        "default",
    );
    let decided = book
        .decide(&hub, "default", &proposal.proposal_id, true, 7)
        .unwrap();
    let surgnav_server::session::proposals::Decision::Accepted {
        registration_id: Some(registration_id),
        ..
    } = &decided.decision
    else {
        panic!("no registration made of it: {decided:?}")
    };
    let snapshot = hub.snapshot("default").unwrap();
    let pending = snapshot.pending.expect("no pending registration");
    assert_eq!(&pending.registration_id, registration_id);
    assert!(
        pending
            .proposed_by
            .as_deref()
            .is_some_and(|p| p.contains("ImageToReference")),
        "{pending:?}"
    );
    assert!(
        snapshot.record.registration.is_none(),
        "in force before the operator accepted it"
    );
    hub.accept_registration("default", registration_id).unwrap();
    let in_force = hub
        .snapshot("default")
        .unwrap()
        .record
        .registration
        .unwrap();
    let pose =
        surgnav_core::geometry::rigid_from_row_major(&in_force.reference_from_image).unwrap();
    close(&pose.to_homogeneous(), &expected.to_homogeneous()).unwrap();
    let audit: Vec<String> = hub
        .audit("default")
        .unwrap()
        .into_iter()
        .map(|e| e.action)
        .collect();
    assert!(
        audit
            .iter()
            .any(|a| a.contains(&format!("now pending as registration {registration_id}"))),
        "{audit:?}"
    );
    assert!(
        book.decide(&hub, "default", &proposal.proposal_id, false, 8)
            .is_err(),
        "decided twice"
    );
}

/// The next notice a headset is given that `matches`.
async fn next_notice(
    headset: &mut surgnav_hmd::Headset,
    matches: impl Fn(&surgnav_core::session::SessionNotice) -> bool,
) -> surgnav_core::session::SessionNotice {
    tokio::time::timeout(WAIT, async {
        loop {
            match headset.next_event().await {
                Some(surgnav_hmd::HeadsetEvent::Notice(notice)) => {
                    let notice = surgnav_core::session::SessionNotice::try_from(&notice).unwrap();
                    if matches(&notice) {
                        return notice;
                    }
                }
                Some(_) => {}
                None => panic!("the headset's connection ended"),
            }
        }
    })
    .await
    .expect("no such notice")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_accepted_point_list_reaches_every_headset_in_image_space_and_is_drawn_there() {
    use surgnav_core::session::{PlannedPointList, SessionNotice};
    use surgnav_hmd::runner::StreamObserver;
    let feed = feed(Duration::ZERO, Duration::from_secs(2), 1);
    let book = Arc::new(ProposalBook::new());
    let context = Arc::new(PeerContext {
        proposals: Some(book.clone()),
        ..(*feed.context).clone()
    });
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let mut client = TcpStream::connect(listener.local_addr().unwrap())
        .await
        .unwrap();
    let _end = accept_one(&listener, context, feed.stop.clone()).await;
    // Two markups in Slicer's world (the image's RAS), and one owned by another image.
    let point = |name: &str, ras: [f32; 3], owner: &str| surgnav_igtl::Point {
        name: name.into(),
        group: "Fiducial".into(),
        rgba: [255, 0, 0, 255],
        position_mm: ras,
        diameter_mm: 2.0,
        owner: owner.into(),
    };
    let bytes = Message::new(
        "Plan",
        Content::Point(vec![
            point("entry", [10.0, 20.0, 30.0], ""),
            point("target", [-5.0, 0.5, 12.0], ""),
            point("elsewhere", [1.0, 1.0, 1.0], "OtherImage"),
        ]),
    )
    .encode()
    .unwrap();
    client.write_all(&bytes).await.unwrap();
    let proposal = tokio::time::timeout(WAIT, async {
        loop {
            if let Some(p) = book.list("default").into_iter().next() {
                break p;
            }
            // The book has no watch: a polling interval, under a deadline.
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    })
    .await
    .expect("no proposal");
    feed.stop.cancel();

    let hub = SessionHub::new(
        Arc::new(application()),
        SessionConfig::default(),
        surgnav_vision::TrackerOptions::default(),
        false,
        None,
        "default",
    );
    let server = start_with_sessions(config(), hub.clone()).await;
    let endpoint = endpoint();
    let mut before = surgnav_hmd::client::connect(&endpoint, &server.headset("hl2-a"))
        .await
        .unwrap();
    // Joined: told the standing state (no alarms, no points yet).
    assert_eq!(
        next_notice(&mut before, |_| true).await,
        SessionNotice::ServerAlarms(Vec::new())
    );
    book.decide(&hub, "default", &proposal.proposal_id, true, 7)
        .unwrap();
    let is_points = |n: &SessionNotice| matches!(n, SessionNotice::AcceptedPoints(_));
    let told = next_notice(&mut before, is_points).await;
    // A headset joining later is told too.
    let mut after = surgnav_hmd::client::connect(&endpoint, &server.headset("hl2-b"))
        .await
        .unwrap();
    assert_eq!(next_notice(&mut after, is_points).await, told);
    let SessionNotice::AcceptedPoints(lists) = &told else {
        unreachable!()
    };
    let expected: Vec<(&str, nalgebra::Point3<f64>)> = vec![
        ("entry", nalgebra::Point3::new(-10.0, -20.0, 30.0)),
        ("target", nalgebra::Point3::new(5.0, -0.5, 12.0)),
    ];
    let [
        PlannedPointList {
            proposal_id,
            proposed_by,
            points,
        },
    ] = lists.as_slice()
    else {
        panic!("{lists:?}")
    };
    assert_eq!(proposal_id, &proposal.proposal_id);
    assert!(proposed_by.contains("Plan"), "{proposed_by}");
    // In image space (LPS); the point owned by another image is not drawn.
    assert_eq!(points.len(), expected.len(), "{points:?}");
    for (point, (name, lps)) in points.iter().zip(&expected) {
        assert_eq!(point.name, *name);
        assert!(
            (point.position_image_mm - lps).norm() < WIRE_TRANSLATION_MM,
            "{point:?}"
        );
    }

    // The headset app draws them where the registration places image space.
    let inputs = surgnav_render::display::SharedInputs::new();
    let see_through = surgnav_hmd::see_through::SeeThrough::new(
        surgnav_core::camera::Intrinsics::from_horizontal_fov(640, 480, 60.0).unwrap(),
        inputs.clone(),
    );
    see_through.notice(&told);
    let clock = surgnav_hmd::HeadsetClock::new();
    let mut scene = surgnav_render::scene::SceneState::new();
    scene.add_body(
        "head_reference",
        "patient_reference",
        surgnav_config::TrackingPolicy::Hold,
    );
    scene.set_image_body(Some("head_reference"));
    let mut frame_loop = surgnav_render::display::FrameLoop::new(
        scene,
        inputs.clone(),
        Box::new(surgnav_hmd::see_through::DisplayClock(clock)),
    );
    let hmd_from_image = pose(-50.0, 0.2);
    let mut answer = update(1, Isometry3::identity());
    answer.capture_time_ns = clock.now_ns();
    answer.hmd_from_image = Some(hmd_from_image);
    inputs.tracking.store(answer);
    inputs.head.store(surgnav_render::HeadPose {
        time_ns: clock.now_ns(),
        hmd_from_head: Isometry3::identity(),
    });
    frame_loop.step();
    let scene = frame_loop.scene();
    let placed = scene
        .hmd_from_anchor(&surgnav_render::scene::Anchor::Image)
        .expect("image space placed");
    assert_eq!(scene.planned_points().len(), expected.len());
    for ((name, drawn), (expected_name, lps)) in scene.planned_points().iter().zip(&expected) {
        assert!(name.ends_with(expected_name), "{name}");
        let in_world = placed * drawn;
        assert!(
            (in_world - hmd_from_image * lps).norm() < WIRE_TRANSLATION_MM,
            "{name} drawn at {in_world}"
        );
    }
    for headset in [before, after] {
        headset.close("done").await;
    }
    server.stop().await;
}
