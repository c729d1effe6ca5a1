#![allow(clippy::unwrap_used, clippy::expect_used)] // tests

//! Faults and bad input on the headset endpoint. Each gives a clear error or
//! recovers; never a panic; other headsets are unaffected.

use std::sync::Arc;
use std::time::Duration;

use bytes::Bytes;
use prost::Message;
use surgnav_hmd::client::{ConnectError, FrameSend, HeadsetEvent, connect};
use surgnav_proto::v1;
use surgnav_server::stream::StreamEvent;
use surgnav_tests::*;

/// Another headset streams normally: the fault did not reach it.
async fn other_headset_is_fine(server: &TestServer, endpoint: &quinn::Endpoint) {
    let mut other = connect(endpoint, &server.headset("bystander"))
        .await
        .unwrap();
    for sequence in 1..=3 {
        other.send_frame(&frame(&other, sequence));
        assert_eq!(
            next_update(&mut other).await.update.frame_sequence,
            sequence
        );
    }
    other.close("done").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wrong_token_is_refused_with_a_reason() {
    let server = start(config(), echo()).await;
    let endpoint = endpoint();
    let mut config = server.headset("hl2-a");
    config.token = "not-the-token-0000000000".to_owned();
    let error = connect(&endpoint, &config).await.err().unwrap();
    match &error {
        ConnectError::Refused { reason, message } => {
            assert_eq!(*reason, v1::RefusalReason::BadToken);
            assert!(message.contains("device token"), "{message}");
        }
        other => panic!("{other}"),
    }
    assert!(error.is_permanent());
    other_headset_is_fine(&server, &endpoint).await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unknown_protocol_version_is_refused_with_a_reason() {
    let server = start(config(), echo()).await;
    let endpoint = endpoint();
    let mut hello = hello("hl2-a");
    hello.protocol_version = 99;
    let mut raw = raw_connect(&server, &endpoint, hello).await;
    let refused = raw.refused().await;
    assert_eq!(
        refused.reason,
        v1::RefusalReason::UnsupportedProtocolVersion as i32
    );
    assert!(
        refused.message.contains("99") && refused.message.contains("surgnav.v1"),
        "{}",
        refused.message
    );
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_hello_is_refused_naming_the_field() {
    let server = start(config(), echo()).await;
    let endpoint = endpoint();
    let mut hello = hello("hl2-a");
    hello.cameras[0].intrinsics.as_mut().unwrap().fx_px = -1.0;
    let mut raw = raw_connect(&server, &endpoint, hello).await;
    let refused = raw.refused().await;
    assert_eq!(refused.reason, v1::RefusalReason::BadHello as i32);
    assert!(
        refused
            .message
            .contains("surgnav.v1.Hello.cameras[0].intrinsics"),
        "{}",
        refused.message
    );
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wrong_fingerprint_is_refused_by_the_headset_and_the_server_goes_on() {
    let server = start(config(), echo()).await;
    let endpoint = endpoint();
    let mut config = server.headset("hl2-a");
    config.fingerprint = surgnav_hmd::Fingerprint([7; 32]);
    let error = connect(&endpoint, &config).await.err().unwrap();
    let text = error.to_string();
    assert!(
        matches!(error, ConnectError::WrongFingerprint { .. }),
        "{text}"
    );
    assert!(
        text.contains(&server.fingerprint.to_string()) && text.contains(&"07".repeat(32)),
        "{text}"
    );
    assert!(error.is_permanent());
    other_headset_is_fine(&server, &endpoint).await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_headset_past_the_limit_is_refused_as_server_full() {
    let mut config = config();
    config.limits.max_headsets = 1;
    let server = start(config, echo()).await;
    let endpoint = endpoint();
    let first = connect(&endpoint, &server.headset("hl2-a")).await.unwrap();
    let error = connect(&endpoint, &server.headset("ml2-b"))
        .await
        .err()
        .unwrap();
    match &error {
        ConnectError::Refused { reason, message } => {
            assert_eq!(*reason, v1::RefusalReason::ServerFull);
            assert!(message.contains("at most 1 headsets"), "{message}");
        }
        other => panic!("{other}"),
    }
    assert!(!error.is_permanent(), "a full server may have room later");
    first.close("done").await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unknown_session_is_refused_with_the_known_ones() {
    let server = start(config(), echo()).await;
    let endpoint = endpoint();
    let mut config = server.headset("hl2-a");
    config.session_id = "or-3".to_owned();
    match connect(&endpoint, &config).await.err().unwrap() {
        ConnectError::Refused { reason, message } => {
            assert_eq!(reason, v1::RefusalReason::UnknownSession);
            assert!(
                message.contains("\"or-3\"") && message.contains("default"),
                "{message}"
            );
        }
        other => panic!("{other}"),
    }
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_frame_protobuf_is_reported_and_the_stream_goes_on() {
    let server = start(config(), echo()).await;
    let endpoint = endpoint();
    let mut headset = connect(&endpoint, &server.headset("hl2-a")).await.unwrap();
    let mut garbage = headset.connection().open_uni().await.unwrap();
    garbage.write_all(&[0xff; 64]).await.unwrap();
    garbage.finish().unwrap();
    let report = next_error(&mut headset).await;
    assert!(
        report.message.contains("malformed surgnav.v1.CameraFrame"),
        "{}",
        report.message
    );
    // A well-formed frame with a bad field: the error names it.
    let mut bad = frame(&headset, 3);
    bad.stride_bytes = 1;
    headset.send_frame(&bad);
    let report = next_error(&mut headset).await;
    assert_eq!(report.frame_sequence, 3);
    assert!(
        report.message.contains("surgnav.v1.CameraFrame.data"),
        "{}",
        report.message
    );
    headset.send_frame(&frame(&headset, 4));
    assert_eq!(next_update(&mut headset).await.update.frame_sequence, 4);
    assert_eq!(server.handle.headsets()[0].stats.frames_refused, 2);
    headset.close("done").await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_capture_time_that_cannot_be_true_is_refused_and_the_stream_goes_on() {
    let server = start(config(), echo()).await;
    let endpoint = endpoint();
    let mut headset = connect(&endpoint, &server.headset("hl2-a")).await.unwrap();
    headset.send_frame(&frame(&headset, 1));
    assert_eq!(next_update(&mut headset).await.update.frame_sequence, 1);
    for (sequence, capture_time_ns, why) in [
        (2, i64::MAX, "clock jumped by"),
        (3, 0, "not a time"),
        (4, i64::MIN, "not a time"),
    ] {
        let mut bad = frame(&headset, sequence);
        bad.capture_time_ns = capture_time_ns;
        headset.send_frame(&bad);
        let report = next_error(&mut headset).await;
        assert_eq!(report.frame_sequence, sequence);
        assert!(report.message.contains(why), "{}", report.message);
    }
    // Honest stamps after them are answered, in order.
    for sequence in 5..=6 {
        headset.send_frame(&frame(&headset, sequence));
        assert_eq!(
            next_update(&mut headset).await.update.frame_sequence,
            sequence
        );
    }
    other_headset_is_fine(&server, &endpoint).await;
    headset.close("done").await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_control_message_is_reported_and_the_headset_stays() {
    let server = start(config(), echo()).await;
    let endpoint = endpoint();
    let mut raw = raw_connect(&server, &endpoint, hello("hl2-a")).await;
    raw.welcome().await;
    // A correctly framed message that is not a ControlMessage.
    raw.send.write_all(&[3, 0xff, 0xff, 0xff]).await.unwrap();
    let report = raw.error_report().await;
    assert!(
        report
            .message
            .contains("malformed surgnav.v1.ControlMessage"),
        "{}",
        report.message
    );
    // Still served.
    let mut events = server.events();
    let headset_frame = {
        let endpoint2 = endpoint.clone();
        let tmp = connect(&endpoint2, &server.headset("clock-source"))
            .await
            .unwrap();
        let f = frame(&tmp, 1);
        tmp.close("done").await;
        f
    };
    raw.send_frame_bytes(&headset_frame.encode_to_vec()).await;
    wait_for(
        &mut events,
        |e| matches!(e, StreamEvent::UpdateSent { device_id, .. } if device_id == "hl2-a"),
    )
    .await;
    // A length prefix past the limit loses the framing: the connection is closed with the reason.
    raw.send
        .write_all(&[0xff, 0xff, 0xff, 0xff, 0x0f])
        .await
        .unwrap();
    let closed = tokio::time::timeout(WAIT, raw.connection.closed())
        .await
        .unwrap();
    assert!(closed.to_string().contains("over the"), "{closed}");
    other_headset_is_fine(&server, &endpoint).await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frame_stream_that_stops_midway_is_reported_and_the_next_frame_is_served() {
    // A stall is a frame stream that does not complete within the frame
    // timeout: short here so the test need not wait long for one, long
    // enough for this test's small frames and reports on a busy machine.
    let mut config = config();
    config.frame_timeout = Duration::from_secs(1);
    let server = start(config, echo()).await;
    let endpoint = endpoint();
    let mut headset = connect(&endpoint, &server.headset("hl2-a")).await.unwrap();
    let bytes = frame(&headset, 1).encode_to_vec();
    // Reset half-way.
    let mut stream = headset.connection().open_uni().await.unwrap();
    stream.write_all(&bytes[..bytes.len() / 2]).await.unwrap();
    stream.reset(quinn::VarInt::from_u32(9)).unwrap();
    let report = next_error(&mut headset).await;
    assert!(
        report.message.contains("reset by the headset"),
        "{}",
        report.message
    );
    // Stalled half-way: stopped after the frame timeout.
    let mut stalled = headset.connection().open_uni().await.unwrap();
    stalled.write_all(&bytes[..bytes.len() / 2]).await.unwrap();
    let report = next_error(&mut headset).await;
    assert!(report.message.contains("incomplete"), "{}", report.message);
    // Cut short and finished: malformed.
    let mut cut = headset.connection().open_uni().await.unwrap();
    cut.write_all(&bytes[..bytes.len() / 2]).await.unwrap();
    cut.finish().unwrap();
    let report = next_error(&mut headset).await;
    assert!(report.message.contains("malformed"), "{}", report.message);
    headset.send_frame(&frame(&headset, 2));
    assert_eq!(next_update(&mut headset).await.update.frame_sequence, 2);
    headset.close("done").await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frame_over_the_size_limit_is_refused_with_the_limit() {
    let mut config = config();
    config.limits.max_frame_bytes = 8 * 1024;
    let server = start(config, echo()).await;
    let endpoint = endpoint();
    let mut headset = connect(&endpoint, &server.headset("hl2-a")).await.unwrap();
    let large = sized_frame(&headset, 1, 128, 128);
    // The client knows the limit and does not send it...
    assert!(matches!(
        headset.send_frame(&large),
        FrameSend::TooLarge { limit: 8192, .. }
    ));
    // ...and the server refuses one sent anyway.
    let mut stream = headset.connection().open_uni().await.unwrap();
    let _ = stream.write_all(&large.encode_to_vec()).await;
    let _ = stream.finish();
    let report = next_error(&mut headset).await;
    assert!(
        report.message.contains("size limit") && report.message.contains("8192"),
        "{}",
        report.message
    );
    headset.send_frame(&frame(&headset, 2));
    assert_eq!(next_update(&mut headset).await.update.frame_sequence, 2);
    headset.close("done").await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn datagram_flood_is_counted_and_other_headsets_are_unaffected() {
    let server = start(config(), echo()).await;
    let endpoint = endpoint();
    let mut flooder = connect(&endpoint, &server.headset("flooder"))
        .await
        .unwrap();
    let connection = flooder.connection().clone();
    let flood = tokio::spawn(async move {
        let garbage = Bytes::from_static(&[0xff; 200]);
        let mut sent = 0u64;
        for _ in 0..20_000 {
            if connection.send_datagram(garbage.clone()).is_ok() {
                sent += 1;
            }
            tokio::task::yield_now().await;
        }
        sent
    });
    // On its own socket, as another device is: the flood and its
    // acknowledgements do not share its buffers.
    other_headset_is_fine(&server, &surgnav_tests::endpoint()).await;
    assert!(flood.await.unwrap() > 0);
    let report = next_error(&mut flooder).await;
    assert!(
        report.message.contains("malformed surgnav.v1.Datagram"),
        "{}",
        report.message
    );
    // The server counts a bad datagram before it reports it: the count is
    // there by now.
    let malformed = server
        .handle
        .headsets()
        .into_iter()
        .find(|h| h.device_id == "flooder")
        .unwrap()
        .stats
        .datagrams_malformed;
    assert!(malformed > 0);
    // The flooder itself is still served.
    flooder.send_frame(&frame(&flooder, 1));
    assert_eq!(next_update(&mut flooder).await.update.frame_sequence, 1);
    flooder.close("done").await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_headset_that_never_reads_does_not_stall_the_server() {
    let server = start(config(), echo()).await;
    let mut events = server.events();
    let endpoint = endpoint();
    // Joins, then sends frames and bad datagrams, never reading anything.
    let mut raw = raw_connect(&server, &endpoint, hello("deaf")).await;
    raw.welcome().await;
    let template = {
        let tmp = connect(&endpoint, &server.headset("clock-source"))
            .await
            .unwrap();
        let f = frame(&tmp, 0);
        tmp.close("done").await;
        f
    };
    for sequence in 1..=30 {
        let mut f = template.clone();
        f.sequence = sequence;
        raw.send_frame_bytes(&f.encode_to_vec()).await;
        let _ = raw
            .connection
            .send_datagram(Bytes::from_static(&[0xff; 16]));
        raw.send_frame_bytes(&[0xff; 32]).await;
    }
    wait_for(
        &mut events,
        |e| matches!(e, StreamEvent::UpdateSent { device_id, .. } if device_id == "deaf"),
    )
    .await;
    other_headset_is_fine(&server, &endpoint).await;
    // Shutdown drains without waiting on it forever.
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_pipeline_that_panics_closes_only_its_headset() {
    struct Panics;
    impl surgnav_server::stream::FrameProcessor for Panics {
        fn process(
            &mut self,
            _: surgnav_core::frame::CameraFrame,
            _: &surgnav_core::camera::Intrinsics,
        ) -> Result<surgnav_core::update::TrackingUpdate, surgnav_server::stream::FrameError>
        {
            panic!("test double: a pipeline bug");
        }
    }
    let server = start(
        config(),
        |device: &str| -> Box<dyn surgnav_server::stream::FrameProcessor> {
            if device == "unlucky" {
                Box::new(Panics)
            } else {
                Box::new(Echo)
            }
        },
    )
    .await;
    let endpoint = endpoint();
    let mut unlucky = connect(&endpoint, &server.headset("unlucky"))
        .await
        .unwrap();
    unlucky.send_frame(&frame(&unlucky, 1));
    let closed = next_matching(&mut unlucky, |e| matches!(e, HeadsetEvent::Closed(_))).await;
    assert!(
        format!("{closed:?}").contains("pipeline failed on frame 1"),
        "{closed:?}"
    );
    other_headset_is_fine(&server, &endpoint).await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn server_restart_headset_reconnects_into_its_session() {
    use surgnav_hmd::encode::Encoding;
    use surgnav_hmd::runner::{StreamOptions, stream};
    use surgnav_hmd::source::{CameraSpec, ReplayFrame, ReplayPixels, ReplaySource};

    let state = tempfile::tempdir().unwrap();
    let first = start_in(
        config(),
        echo(),
        state.path(),
        "127.0.0.1:0".parse().unwrap(),
    )
    .await;
    let address = first.address;
    let mut events = first.events();
    let source = ReplaySource::from_frames(
        CameraSpec {
            camera_id: 0,
            name: "replay".to_owned(),
            intrinsics: intrinsics(),
        },
        vec![ReplayFrame {
            hmd_from_camera: nalgebra::Isometry3::identity(),
            pixels: ReplayPixels::InMemory(Bytes::from(vec![128u8; (WIDTH * HEIGHT) as usize])),
        }],
        true,
    )
    .unwrap();
    let (stop_headset, headset_stopped) = tokio::sync::oneshot::channel::<()>();
    let config_a = first.headset("hl2-a");
    let headset = tokio::spawn(async move {
        let endpoint = endpoint();
        stream(
            &endpoint,
            config_a,
            Box::new(source),
            StreamOptions {
                fps: 200.0,
                encoding: Encoding::Jpeg {
                    quality: 80,
                    strips: 2,
                },
                max_frames: None,
                linger: Duration::from_millis(100),
            },
            async {
                let _ = headset_stopped.await;
            },
        )
        .await
    });
    for _ in 0..UPDATES_PER_SERVER {
        wait_for(&mut events, |e| matches!(e, StreamEvent::UpdateSent { .. })).await;
    }
    first.stop().await;
    // Same state directory, same address: same certificate, so the pinned
    // fingerprint still holds. The port may take a moment to be free.
    let mut second = tokio::time::timeout(WAIT, async {
        loop {
            match try_start_in(config(), echo(), state.path(), address).await {
                Some(server) => return server,
                // Looks again shortly (a polling interval).
                None => tokio::time::sleep(Duration::from_millis(5)).await,
            }
        }
    })
    .await
    .expect("the port did not come free");
    // The headset reconnects on its own, maybe before this line: events
    // from the server's start, so its join is not missed.
    let mut events = second.events_from_start();
    let joined = wait_for(&mut events, |e| matches!(e, StreamEvent::Joined { .. })).await;
    // Back in the same (default) session. The restarted server does not
    // remember the device (sessions are not persisted yet), so not "resumed".
    assert_eq!(
        joined,
        StreamEvent::Joined {
            device_id: "hl2-a".to_owned(),
            session_id: "default".to_owned(),
            resumed: false
        }
    );
    for _ in 0..UPDATES_PER_SERVER {
        wait_for(&mut events, |e| matches!(e, StreamEvent::UpdateSent { .. })).await;
    }
    stop_headset.send(()).unwrap();
    let report = tokio::time::timeout(WAIT, headset)
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    assert!(report.reconnects >= 1, "{report:?}");
    // Updates are datagrams: those in the air when a server stops, or when
    // the headset stops, may be lost (a few: the headset has at most four
    // frames in flight), not most of the ones the servers sent.
    assert!(report.updates >= UPDATES_PER_SERVER as u64, "{report:?}");
    second.stop().await;
}

/// Updates the restart tests wait for each server to send before going on:
/// many more than the few that may be lost in the air at each stop.
const UPDATES_PER_SERVER: usize = 20;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lossy_link_still_joins_and_delivers_updates() {
    let server = start(config(), echo()).await;
    // 1 packet in 7 lost each way.
    let relay = lossy_relay(server.address, 7).await;
    let endpoint = endpoint();
    let mut config = server.headset("hl2-lossy");
    config.server = relay;
    let mut headset = connect(&endpoint, &config).await.unwrap();
    // Frames travel on reliable streams; updates are datagrams, so some are
    // lost: send until ten have come back (a lost update only costs a retry).
    let updates = updates_through(&mut headset, 1, 10).await;
    assert_eq!(updates.len(), 10);
    other_headset_is_fine(&server, &endpoint).await;
    headset.close("done").await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn peers_that_never_say_hello_cannot_lock_a_reconnecting_headset_out() {
    let mut config = config();
    config.pre_hello = surgnav_core::stream::admission::PreHelloLimits {
        max_total: 6,
        max_per_address: 3,
        validate_above: 2,
    };
    config.hello_timeout = Duration::from_secs(1);
    let server = start(config, echo()).await;
    // The flood: handshakes from another address that never send a Hello.
    let flood = surgnav_hmd::client_endpoint("127.0.0.2:0".parse().unwrap()).unwrap();
    let client_config = surgnav_hmd::client::pinned_client_config(server.fingerprint).unwrap();
    let silent_peer = || async {
        flood
            .connect_with(client_config.clone(), server.address, "surgnav-server")
            .unwrap()
            .await
    };
    let mut silent = Vec::new();
    for _ in 0..3 {
        silent.push(silent_peer().await.unwrap());
    }
    // One address may hold no more places.
    assert!(
        silent_peer().await.is_err(),
        "a fourth silent peer from one address was taken"
    );
    // A headset from elsewhere joins (proving its address first, under this load) and streams.
    let endpoint = endpoint();
    let mut headset = connect(&endpoint, &server.headset("hl2-a")).await.unwrap();
    headset.send_frame(&frame(&headset, 1));
    assert_eq!(next_update(&mut headset).await.update.frame_sequence, 1);
    // The silent peers are closed at the Hello deadline, and give their places back.
    for peer in silent {
        tokio::time::timeout(WAIT, peer.closed())
            .await
            .expect("a peer without a Hello was kept past the deadline");
    }
    silent_peer().await.unwrap();
    headset.close("done").await;
    server.stop().await;
}

/// A QUIC Initial as a real headset sends its first one, to `server`, each with its own
/// connection id: taken by pointing a headset's endpoint at a socket that never answers.
async fn initials(server: &TestServer, n: usize) -> Vec<Vec<u8>> {
    let capture = tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let to = capture.local_addr().unwrap();
    let client = surgnav_hmd::client_endpoint("127.0.0.1:0".parse().unwrap()).unwrap();
    let client_config = surgnav_hmd::client::pinned_client_config(server.fingerprint).unwrap();
    let mut seen = std::collections::HashSet::new();
    let mut initials = Vec::new();
    // Every connection is kept until the end: one dropped before its first packet would send
    // an Initial that only closes it, and a forged copy of that is no connection attempt.
    let mut attempts = Vec::new();
    let mut buffer = [0u8; 2048];
    while initials.len() < n {
        attempts.push(
            client
                .connect_with(client_config.clone(), to, "surgnav-server")
                .unwrap(),
        );
        // The new attempt's Initial: long header, type Initial, with a destination id (after
        // the version and its length byte) not seen before; older attempts' retransmissions
        // carry ids already seen.
        loop {
            let (len, _) = tokio::time::timeout(WAIT, capture.recv_from(&mut buffer))
                .await
                .expect("the headset sent no Initial")
                .unwrap();
            let packet = &buffer[..len];
            if packet[0] & 0xb0 == 0x80 && len > 6 {
                let id_len = usize::from(packet[5]);
                if seen.insert(packet[6..(6 + id_len).min(len)].to_vec()) {
                    initials.push(packet.to_vec());
                    break;
                }
            }
        }
    }
    client.close(0u32.into(), b"captured");
    drop(attempts);
    initials
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn spoofed_initials_are_asked_to_prove_their_address_and_a_headset_joins_through_them() {
    let limits = surgnav_core::stream::admission::PreHelloLimits {
        max_total: 16,
        max_per_address: 4,
        validate_above: 4,
    };
    let mut config = config();
    config.pre_hello = limits;
    let server = start(config, echo()).await;
    // Forged sources: addresses that will never finish a handshake (here, sockets that only
    // listen, so the test sees what the server sends them).
    const ADDRESSES: u8 = 40;
    const PER_ADDRESS: usize = 5;
    let initials = initials(&server, usize::from(ADDRESSES) * PER_ADDRESS).await;
    let mut spoofers = Vec::new();
    for i in 0..ADDRESSES {
        let source = std::net::Ipv4Addr::new(127, 0, 1, 1 + i);
        spoofers.push(Arc::new(
            tokio::net::UdpSocket::bind((source, 0)).await.unwrap(),
        ));
    }
    // What the server answered each forged Initial: a Retry (stateless), a refusal (a short
    // Initial closing the connection, stateless too) or the start of a handshake (an Initial
    // carrying the server's certificate, a place held until it times out). Stateless answers
    // are best-effort (a busy server drops them rather than queue them), so each forged peer
    // sends an unanswered Initial again, as a real client would on its timer.
    let mut answered = std::collections::HashMap::new();
    for _ in 0..5 {
        let mut unanswered = 0;
        for (socket, batch) in spoofers.iter().zip(initials.chunks(PER_ADDRESS)) {
            for initial in batch {
                if !answered.keys().any(|(_, id)| *id == source_id(initial)) {
                    socket.send_to(initial, server.address).await.unwrap();
                    unanswered += 1;
                }
            }
        }
        if unanswered == 0 {
            break;
        }
        let listening: Vec<_> = spoofers
            .iter()
            .map(|socket| tokio::spawn(answers(Arc::clone(socket))))
            .collect();
        for listen in listening {
            for (key, long) in listen.await.unwrap() {
                answered.entry(key).or_insert(long);
            }
        }
    }
    let (mut retries, mut refusals, mut handshakes) = (0usize, 0usize, 0usize);
    for (&(kind, _), &long) in &answered {
        match (kind, long) {
            (3, _) => retries += 1,
            (0, true) => handshakes += 1,
            (0, false) => refusals += 1,
            _ => {}
        }
    }
    assert!(
        handshakes <= limits.validate_above,
        "{handshakes} forged Initials were given a handshake, more than the {} taken before \
         addresses must be proved",
        limits.validate_above
    );
    assert!(
        retries >= initials.len() * 8 / 10 && retries + refusals + handshakes == initials.len(),
        "{retries} Retries, {refusals} refusals and {handshakes} handshakes for {} forged Initials",
        initials.len()
    );
    // A real headset proves its address (one more round trip) and joins, under the flood.
    let endpoint = endpoint();
    let mut headset = connect(&endpoint, &server.headset("hl2-a")).await.unwrap();
    headset.send_frame(&frame(&headset, 1));
    assert_eq!(next_update(&mut headset).await.update.frame_sequence, 1);
    headset.close("done").await;
    server.stop().await;
}

/// The source connection id of a QUIC long-header packet: the id its answers are sent to.
fn source_id(packet: &[u8]) -> &[u8] {
    let destination_len = usize::from(packet[5]);
    let at = 6 + destination_len;
    let source_len = usize::from(packet[at]);
    &packet[at + 1..at + 1 + source_len]
}

/// The QUIC v1 long-header answers `socket` receives until it has been quiet for half a
/// second, keyed by packet type and the connection id they are addressed to (so that
/// retransmissions count once), each with whether its first packet was a long one (600
/// bytes or more: a handshake's certificate rather than a refusal).
async fn answers(socket: Arc<tokio::net::UdpSocket>) -> Vec<((u8, Vec<u8>), bool)> {
    let mut buffer = [0u8; 2048];
    let mut answered = std::collections::HashMap::new();
    while let Ok(Ok((len, _))) =
        tokio::time::timeout(Duration::from_millis(500), socket.recv_from(&mut buffer)).await
    {
        let packet = &buffer[..len];
        // Not version negotiation (version 0).
        if packet[0] & 0x80 == 0 || len < 7 || packet[1..5] == [0, 0, 0, 0] {
            continue;
        }
        let kind = (packet[0] >> 4) & 0x3;
        let id_len = usize::from(packet[5]);
        let id = packet[6..(6 + id_len).min(len)].to_vec();
        answered.entry((kind, id)).or_insert(len >= 600);
    }
    answered.into_iter().collect()
}

/// The process's resident memory, KiB (Linux).
fn rss_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .unwrap_or_default()
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap_or(0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn distinct_device_ids_past_the_bound_are_refused_and_known_ones_still_join() {
    // `SURGNAV_DISTINCT_IDS=10000` for the measured run in BENCHMARKS.md.
    let ids: usize = std::env::var("SURGNAV_DISTINCT_IDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(40);
    const BOUND: usize = 3;
    let mut config = config();
    config.max_shared_token_devices = BOUND;
    let server = start(config, echo()).await;
    let endpoint = endpoint();
    let before_kib = rss_kib();
    let mut refused = 0;
    for i in 0..ids {
        match connect(&endpoint, &server.headset(&format!("hl2-{i}"))).await {
            Ok(headset) => {
                assert!(i < BOUND, "id {i} past the bound of {BOUND} joined");
                headset.close("next").await;
            }
            Err(ConnectError::Refused { reason, message }) => {
                assert!(i >= BOUND, "id {i} within the bound was refused: {message}");
                assert_eq!(reason, v1::RefusalReason::ServerFull);
                assert!(message.contains("pair this headset"), "{message}");
                refused += 1;
            }
            Err(other) => panic!("id {i}: {other}"),
        }
    }
    assert_eq!(refused, ids - BOUND);
    let after_kib = rss_kib();
    println!("{ids} distinct device ids: {refused} refused, RSS {before_kib} -> {after_kib} KiB");
    // A device the server knows is not counted against the bound: it joins again.
    let mut again = connect(&endpoint, &server.headset("hl2-0")).await.unwrap();
    again.send_frame(&frame(&again, 1));
    assert_eq!(next_update(&mut again).await.update.frame_sequence, 1);
    again.close("done").await;
    server.stop().await;
}
