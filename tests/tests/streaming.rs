#![allow(clippy::unwrap_used, clippy::expect_used)] // tests

//! Headset ↔ server streaming over QUIC on loopback: joining, latest wins,
//! clock offset, sessions and resumption, graceful shutdown, status.

use surgnav_hmd::client::{FrameSend, HeadsetEvent, connect};
use surgnav_proto::v1;
use surgnav_server::stream::StreamEvent;
use surgnav_tests::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn headset_joins_and_every_frame_is_answered_in_order() {
    let server = start(config(), echo()).await;
    let endpoint = endpoint();
    let mut headset = connect(&endpoint, &server.headset("hl2-a")).await.unwrap();
    let welcome = headset.welcome().clone();
    assert_eq!(welcome.protocol_version, surgnav_proto::PROTOCOL_VERSION);
    assert_eq!(welcome.session_id, "default");
    assert!(!welcome.resumed);
    assert_eq!(welcome.application_name, "streaming tests");
    let limits = welcome.limits.unwrap();
    assert!(limits.max_frame_bytes > 0 && limits.max_frames_in_flight > 0);
    for sequence in 1..=5 {
        assert_eq!(
            headset.send_frame(&frame(&headset, sequence)),
            FrameSend::Sent
        );
        let update = next_update(&mut headset).await;
        assert_eq!(update.update.frame_sequence, sequence);
        assert!(update.update.bodies.is_empty());
        assert!(update.end_to_end_ns() > 0);
        let t = update.timings;
        assert!(update.update.server_send_ns >= update.update.server_receive_ns);
        // Server stages are bounded by the end-to-end time they are part of.
        let server_us = t.queue_us + t.total_us + t.reply_us;
        assert!(server_us * 1000 <= update.end_to_end_ns() as u64, "{t:?}");
    }
    assert_eq!(
        headset
            .latest()
            .borrow()
            .as_ref()
            .map(|u| u.update.frame_sequence),
        Some(5)
    );
    headset.close("done").await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn latest_frame_wins_when_the_server_is_busy() {
    let (factory, gate) = gated("hl2-a");
    let server = start(config(), factory).await;
    let mut events = server.events();
    let endpoint = endpoint();
    let mut headset = connect(&endpoint, &server.headset("hl2-a")).await.unwrap();
    headset.send_frame(&frame(&headset, 1));
    assert_eq!(gate.started().await, 1);
    // The pipeline is busy with 1: 2, 3 and 4 arrive; only 4 may survive.
    for sequence in 2..=4 {
        let frame = frame(&headset, sequence);
        // Sequentially, so that arrival order is known.
        send_when_possible(&headset, &frame).await;
        wait_for(
            &mut events,
            |e| matches!(e, StreamEvent::FrameQueued { sequence: s, .. } if *s == sequence),
        )
        .await;
    }
    gate.release();
    let first = next_update(&mut headset).await;
    assert_eq!(
        (first.update.frame_sequence, first.update.frames_dropped),
        (1, 0)
    );
    assert_eq!(gate.started().await, 4);
    gate.release();
    let second = next_update(&mut headset).await;
    assert_eq!(second.update.frame_sequence, 4);
    assert_eq!(
        second.update.frames_dropped, 2,
        "frames 2 and 3 dropped, never processed"
    );
    // The update can arrive before the server has counted it.
    update_sent(&mut events, "hl2-a", 4).await;
    let status = server.handle.headsets();
    let stats = &status[0].stats;
    assert_eq!(
        (
            stats.frames_received,
            stats.frames_processed,
            stats.frames_dropped
        ),
        (4, 2, 2)
    );
    headset.close("done").await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clock_offset_is_estimated_over_datagrams() {
    let server = start(config(), echo()).await;
    let endpoint = endpoint();
    let mut config = server.headset("hl2-a");
    config.clock_probe_interval = std::time::Duration::from_millis(5);
    let headset = connect(&endpoint, &config).await.unwrap();
    // The estimate keeps the least delayed probe of its window: one probe
    // held up on a busy machine gives a loose first estimate, so wait (at
    // most WAIT) for a probe that makes it tight.
    let estimate = eventually(|| match headset.clock_offset() {
        Some(estimate) if estimate.uncertainty_ns < 50_000_000 => Ok(estimate),
        other => Err(format!("{other:?}")),
    })
    .await;
    // Both clocks read the same machine's clock, started ms apart: the
    // offset is what separates their bases, within the probe's bound plus
    // the difference between the two clocks' starts (tests start both
    // within WAIT, far less in practice).
    assert!(estimate.round_trip_ns >= 0);
    assert!(estimate.offset_ns.abs() < 1_000_000_000, "{estimate:?}");
    headset.close("done").await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn several_headsets_share_a_session_and_each_gets_its_own_updates() {
    let server = start(config(), echo()).await;
    let endpoint = endpoint();
    let mut a = connect(&endpoint, &server.headset("hl2-a")).await.unwrap();
    let mut b = connect(&endpoint, &server.headset("ml2-b")).await.unwrap();
    assert_eq!(a.welcome().session_id, b.welcome().session_id);
    a.send_frame(&frame(&a, 10));
    b.send_frame(&frame(&b, 20));
    assert_eq!(next_update(&mut a).await.update.frame_sequence, 10);
    assert_eq!(next_update(&mut b).await.update.frame_sequence, 20);
    let sessions = server.handle.sessions();
    assert_eq!(
        sessions,
        vec![(
            "default".to_owned(),
            vec!["hl2-a".to_owned(), "ml2-b".to_owned()]
        )]
    );
    a.close("done").await;
    b.close("done").await;
    server.stop().await;
}

/// A server whose headsets may be paired, with "hl2-a" paired: its own token.
fn paired_config(state_dir: &std::path::Path) -> (surgnav_server::stream::StreamConfig, String) {
    let credentials =
        surgnav_server::credentials::DeviceCredentials::new(state_dir.to_owned(), false);
    let issued = credentials.pair("hl2-a", 1).unwrap();
    let mut config = config();
    config.credentials = Some(std::sync::Arc::new(credentials));
    (config, issued.token)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_paired_headset_that_reconnects_replaces_its_connection_and_resumes_with_its_counters() {
    let state = tempfile::tempdir().unwrap();
    let (config, token) = paired_config(state.path());
    let server = start(config, echo()).await;
    let mut events = server.events();
    let endpoint = endpoint();
    let mut headset = server.headset("hl2-a");
    headset.token = token;
    let mut first = connect(&endpoint, &headset).await.unwrap();
    first.send_frame(&frame(&first, 1));
    next_update(&mut first).await;
    // The app restarts without a goodbye: proven by its own token, the new connection
    // replaces the old one at once, without waiting for it to time out.
    let mut second = connect(&endpoint, &headset).await.unwrap();
    assert!(second.welcome().resumed);
    assert_eq!(second.welcome().session_id, "default");
    next_matching(
        &mut first,
        |e| matches!(e, HeadsetEvent::Closed(r) if r.contains("replaced")),
    )
    .await;
    wait_for(&mut events, |e| matches!(e, StreamEvent::Left { .. })).await;
    second.send_frame(&frame(&second, 2));
    assert_eq!(next_update(&mut second).await.update.frame_sequence, 2);
    update_sent(&mut events, "hl2-a", 2).await;
    let status = server.handle.headsets();
    assert_eq!(status.len(), 1);
    assert!(
        status[0].connected,
        "the old connection's end leaves the new one connected"
    );
    assert_eq!(status[0].stats.frames_processed, 2);
    second.close("done").await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_headset_claiming_a_connected_id_is_refused_and_the_first_keeps_streaming() {
    let state = tempfile::tempdir().unwrap();
    let (config, token) = paired_config(state.path());
    let server = start(config, echo()).await;
    let endpoint = endpoint();
    // Unpaired, on the shared token: a second live claim of "webcam" is refused, naming why.
    let mut first = connect(&endpoint, &server.headset("webcam")).await.unwrap();
    let mut intruder = raw_connect(&server, &endpoint, hello("webcam")).await;
    let refused = intruder.refused().await;
    assert_eq!(refused.reason(), v1::RefusalReason::DeviceIdInUse);
    assert!(
        refused.message.contains("\"webcam\" is connected already"),
        "{}",
        refused.message
    );
    first.send_frame(&frame(&first, 3));
    assert_eq!(next_update(&mut first).await.update.frame_sequence, 3);

    // A paired id admits only its own token: not the shared one, even when it is offline.
    let mut shared = raw_connect(&server, &endpoint, hello("hl2-a")).await;
    let refused = shared.refused().await;
    assert_eq!(refused.reason(), v1::RefusalReason::BadToken);
    assert!(
        refused.message.contains("joins with its own token"),
        "{}",
        refused.message
    );
    let mut own = hello("hl2-a");
    own.auth_token = token;
    let mut paired = raw_connect(&server, &endpoint, own).await;
    paired.welcome().await;
    assert_eq!(
        server
            .handle
            .headsets()
            .iter()
            .filter(|h| h.connected)
            .count(),
        2
    );
    first.close("done").await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_hello_without_a_device_id_or_with_an_unsafe_one_is_refused() {
    let server = start(config(), echo()).await;
    let endpoint = endpoint();
    let mut anonymous = raw_connect(&server, &endpoint, hello("")).await;
    let refused = anonymous.refused().await;
    assert_eq!(refused.reason(), v1::RefusalReason::BadHello);
    assert!(refused.message.contains("device_id"), "{}", refused.message);
    // An id must be a file name on every filesystem and bounded: no path, no escapes.
    let long = "x".repeat(65);
    for (id, why) in [
        ("../devices/hl2-a", "'.'"),
        ("hl2 a", "' '"),
        (long.as_str(), "more than 64"),
    ] {
        let mut claimed = raw_connect(&server, &endpoint, hello(id)).await;
        let refused = claimed.refused().await;
        assert_eq!(refused.reason(), v1::RefusalReason::BadHello, "{id}");
        assert!(refused.message.contains(why), "{id}: {}", refused.message);
    }
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn graceful_shutdown_answers_the_frame_in_the_pipeline_then_says_goodbye() {
    let (factory, gate) = gated("hl2-a");
    let server = start(config(), factory).await;
    let endpoint = endpoint();
    let mut headset = connect(&endpoint, &server.headset("hl2-a")).await.unwrap();
    headset.send_frame(&frame(&headset, 7));
    assert_eq!(gate.started().await, 7);
    let stopping = tokio::spawn(server.stop());
    // Release only once the server is draining: the frame must still be answered.
    gate.release();
    // The update may go as a datagram (the frame finished before the drain
    // began) and the Goodbye on the control stream: either can reach the
    // headset first, and both must.
    let (mut answered, mut goodbye) = (None, None);
    tokio::time::timeout(WAIT, async {
        while answered.is_none() || goodbye.is_none() {
            match headset.next_event().await {
                Some(HeadsetEvent::Update(update)) => {
                    answered.get_or_insert(update.update.frame_sequence);
                }
                Some(HeadsetEvent::Goodbye(reason)) => goodbye = Some(reason),
                Some(_) => {}
                None => {
                    panic!("the connection ended with update {answered:?} and goodbye {goodbye:?}")
                }
            }
        }
    })
    .await
    .expect("no update and Goodbye");
    assert_eq!(answered, Some(7));
    assert_eq!(goodbye.as_deref(), Some("server shutting down"));
    tokio::time::timeout(WAIT, stopping).await.unwrap().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn status_reports_counts_and_stage_percentiles() {
    let server = start(config(), echo()).await;
    let mut events = server.events();
    let endpoint = endpoint();
    let mut headset = connect(&endpoint, &server.headset("hl2-a")).await.unwrap();
    for sequence in 1..=20 {
        headset.send_frame(&frame(&headset, sequence));
        next_update(&mut headset).await;
    }
    update_sent(&mut events, "hl2-a", 20).await;
    let status = server.handle.headsets();
    let s = &status[0].stats;
    assert_eq!(
        (s.frames_received, s.frames_processed, s.frames_dropped),
        (20, 20, 0)
    );
    use surgnav_core::stream::stats::Stage;
    let server_share = s.percentiles(Stage::Server).unwrap();
    assert_eq!(server_share.samples, 20);
    assert!(
        server_share.p50_us <= server_share.p95_us && server_share.p95_us <= server_share.p99_us
    );
    assert!(status[0].round_trip.is_some());
    headset.close("done").await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn updates_too_large_for_a_datagram_come_on_a_stream() {
    use surgnav_core::update::{BodyUpdate, PoseQuality, TrackingState};
    struct ManyBodies;
    impl surgnav_server::stream::FrameProcessor for ManyBodies {
        fn process(
            &mut self,
            frame: surgnav_core::frame::CameraFrame,
            _: &surgnav_core::camera::Intrinsics,
        ) -> Result<surgnav_core::update::TrackingUpdate, surgnav_server::stream::FrameError>
        {
            // Test double: 200 bodies at the origin, far over ~1200 bytes.
            let bodies = (0..200)
                .map(|i| BodyUpdate {
                    body_id: format!("body-{i:03}"),
                    state: TrackingState::Tracked,
                    hmd_from_body: Some(nalgebra::Isometry3::identity()),
                    quality: PoseQuality::default(),
                })
                .collect();
            Ok(surgnav_core::update::TrackingUpdate {
                frame_sequence: frame.sequence,
                capture_time_ns: frame.capture_time_ns,
                bodies,
                tools: Vec::new(),
                hmd_from_image: None,
                timings: Default::default(),
                frames_dropped: 0,
                server_receive_ns: 0,
                server_send_ns: 0,
                camera_world_pose: Default::default(),
            })
        }
    }
    let server = start(config(), |_: &str| {
        Box::new(ManyBodies) as Box<dyn surgnav_server::stream::FrameProcessor>
    })
    .await;
    let endpoint = endpoint();
    let mut headset = connect(&endpoint, &server.headset("hl2-a")).await.unwrap();
    headset.send_frame(&frame(&headset, 1));
    let update = next_update(&mut headset).await;
    assert!(update.via_stream);
    assert_eq!(update.update.bodies.len(), 200);
    headset.close("done").await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn operator_status_call_lists_devices_with_counts_and_latencies() {
    use surgnav_server::control::ControlService;
    use surgnav_server::stream::Fingerprint;
    use surgnav_tests::operator::{authorised, start_control};

    let server = start(config(), echo()).await;
    let mut events = server.events();
    let endpoint = endpoint();
    let mut headset = connect(&endpoint, &server.headset("hl2-a")).await.unwrap();
    for sequence in 1..=3 {
        headset.send_frame(&frame(&headset, sequence));
        next_update(&mut headset).await;
    }
    update_sent(&mut events, "hl2-a", 3).await;
    let service = ControlService::new("streaming tests")
        .with_streaming(server.handle.clone(), Fingerprint(server.fingerprint.0));
    let mut control = start_control(service).await;
    let client = &mut control.client;
    let info = client
        .get_server_info(authorised(v1::GetServerInfoRequest {}))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.certificate_sha256, server.fingerprint.to_string());
    let devices = client
        .list_devices(tonic::Request::new(v1::ListDevicesRequest::default()))
        .await;
    assert!(devices.is_err(), "the status call needs the operator token");
    let devices = client
        .list_devices(authorised(v1::ListDevicesRequest::default()))
        .await
        .unwrap()
        .into_inner()
        .devices;
    assert_eq!(devices.len(), 1);
    let device = &devices[0];
    assert_eq!(
        (device.device_id.as_str(), device.session_id.as_str()),
        ("hl2-a", "default")
    );
    assert!(device.connected);
    assert_eq!(
        (
            device.frames_received,
            device.frames_processed,
            device.frames_dropped
        ),
        (3, 3, 0)
    );
    let stages: Vec<&str> = device.latencies.iter().map(|l| l.stage.as_str()).collect();
    assert_eq!(stages, ["receive", "queue", "pipeline", "reply", "server"]);
    assert!(
        device
            .latencies
            .iter()
            .all(|l| l.samples == 3 && l.p50_us <= l.p99_us)
    );
    control.stop().await;
    headset.close("done").await;
    server.stop().await;
}

/// The stream server's side of session notices, without a session behind it: notices of the
/// default session only.
struct NoticeBoard(tokio::sync::broadcast::Sender<surgnav_core::session::SessionNotice>);

impl surgnav_server::stream::CommandHandler for NoticeBoard {
    fn handle(
        &self,
        _device_id: &str,
        _session_id: &str,
        command: v1::HeadsetCommand,
    ) -> std::pin::Pin<Box<dyn std::future::Future<Output = v1::CommandResult> + Send>> {
        Box::pin(async move {
            v1::CommandResult {
                command_id: command.command_id,
                outcome: Some(v1::command_result::Outcome::Ok(true)),
            }
        })
    }

    fn notices(
        &self,
        session_id: &str,
    ) -> Option<tokio::sync::broadcast::Receiver<surgnav_core::session::SessionNotice>> {
        (session_id == "default").then(|| self.0.subscribe())
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_verification_reaches_every_headset_of_the_session() {
    let board = tokio::sync::broadcast::channel(8).0;
    let server = start_with_commands(
        config(),
        echo(),
        std::sync::Arc::new(NoticeBoard(board.clone())),
    )
    .await;
    let endpoint = endpoint();
    let mut asker = connect(&endpoint, &server.headset("hl2-a")).await.unwrap();
    let mut other_wearer = connect(&endpoint, &server.headset("hl2-b")).await.unwrap();
    // Both are in, and subscribed, once they have been answered.
    for headset in [&asker, &other_wearer] {
        headset.send_frame(&frame(headset, 1));
    }
    for headset in [&mut asker, &mut other_wearer] {
        next_update(headset).await;
    }
    let failed = surgnav_core::session::VerificationRecord {
        landmark_id: "nasion".into(),
        tool_id: "pointer".into(),
        error_mm: 4.2,
        tolerance_mm: 2.0,
        within_tolerance: false,
        device_id: "hl2-a".into(),
        completed_unix_ms: 1,
    };
    board
        .send(surgnav_core::session::SessionNotice::VerificationFailed(
            failed.clone(),
        ))
        .unwrap();
    for headset in [&mut asker, &mut other_wearer] {
        let HeadsetEvent::Notice(notice) =
            next_matching(headset, |e| matches!(e, HeadsetEvent::Notice(_))).await
        else {
            unreachable!()
        };
        assert_eq!(
            surgnav_core::session::SessionNotice::try_from(&notice).unwrap(),
            surgnav_core::session::SessionNotice::VerificationFailed(failed.clone())
        );
    }
    for headset in [asker, other_wearer] {
        headset.close("done").await;
    }
    server.stop().await;
}

/// Commands that never finish: each holds its place until the headset leaves.
struct NeverAnswers;

impl surgnav_server::stream::CommandHandler for NeverAnswers {
    fn handle(
        &self,
        _device_id: &str,
        _session_id: &str,
        _command: v1::HeadsetCommand,
    ) -> std::pin::Pin<Box<dyn std::future::Future<Output = v1::CommandResult> + Send>> {
        Box::pin(std::future::pending())
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_headset_cannot_make_the_server_hold_unbounded_commands() {
    let server = start_with_commands(config(), echo(), std::sync::Arc::new(NeverAnswers)).await;
    let endpoint = endpoint();
    let mut headset = connect(&endpoint, &server.headset("hl2-a")).await.unwrap();
    // Eight run (and never answer); the ninth is refused at once, saying why.
    for command_id in 1..=9 {
        assert!(headset.send_command(v1::HeadsetCommand {
            command_id,
            command: Some(v1::headset_command::Command::ComputeRegistration(
                v1::ComputeRegistration::default()
            )),
        }));
    }
    let HeadsetEvent::CommandResult(result) = next_matching(&mut headset, |e| {
        matches!(e, HeadsetEvent::CommandResult(_))
    })
    .await
    else {
        unreachable!()
    };
    assert_eq!(result.command_id, 9);
    let Some(v1::command_result::Outcome::Error(reason)) = result.outcome else {
        panic!("expected a refusal: {result:?}");
    };
    assert!(reason.contains("still running"), "{reason}");
    // The headset still streams.
    headset.send_frame(&frame(&headset, 1));
    assert_eq!(next_update(&mut headset).await.update.frame_sequence, 1);
    headset.close("done").await;
    server.stop().await;
}
