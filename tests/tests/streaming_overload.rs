#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

//! A flood of *well-formed* datagrams: clock pings (each one makes the
//! server send a pong, the amplification path) and head poses. The
//! garbage-datagram flood is in `streaming_faults.rs`. The server answers
//! what its send buffer takes, drops the rest, and keeps serving the
//! flooder and everyone else.

use bytes::Bytes;
use prost::Message;
use surgnav_hmd::client::connect;
use surgnav_proto::v1;
use surgnav_tests::*;

const FLOOD: u64 = 20_000;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flood_of_valid_pings_and_head_poses_is_absorbed_and_others_are_served() {
    let server = start(config(), echo()).await;
    let endpoint = endpoint();
    let mut flooder = connect(&endpoint, &server.headset("flooder"))
        .await
        .unwrap();
    let connection = flooder.connection().clone();
    let clock = flooder.clock();
    let flood = tokio::spawn(async move {
        let pose = v1::Datagram {
            payload: Some(v1::datagram::Payload::HeadPose(v1::HeadPose::from(
                &surgnav_core::frame::HeadPose {
                    timestamp_ns: clock.now_ns(),
                    hmd_from_head: nalgebra::Isometry3::identity(),
                },
            ))),
        };
        let pose = Bytes::from(pose.encode_to_vec());
        let mut sent = 0u64;
        for id in 0..FLOOD {
            let ping = v1::Datagram {
                payload: Some(v1::datagram::Payload::Ping(v1::ClockPing {
                    id: 1_000_000 + id,
                    client_send_ns: clock.now_ns(),
                })),
            };
            let datagram = if id % 2 == 0 {
                Bytes::from(ping.encode_to_vec())
            } else {
                pose.clone()
            };
            if connection.send_datagram(datagram).is_ok() {
                sent += 1;
            }
            tokio::task::yield_now().await;
        }
        sent
    });
    // Someone else streams during the flood: every frame answered, in order.
    // On a socket of its own, as another device is: the flood's pongs do not
    // share its receive buffer.
    let mut other = connect(&surgnav_tests::endpoint(), &server.headset("bystander"))
        .await
        .unwrap();
    for sequence in 1..=10 {
        other.send_frame(&frame(&other, sequence));
        assert_eq!(
            next_update(&mut other).await.update.frame_sequence,
            sequence
        );
    }
    other.close("done").await;
    assert!(flood.await.unwrap() > 0);
    // The flood is queued, not yet all delivered: the server counts what
    // it has read, as it reads it. Well-formed: counted, none malformed
    // (loopback may drop some).
    let flooder_stats = || {
        server
            .handle
            .headsets()
            .into_iter()
            .find(|h| h.device_id == "flooder")
            .unwrap()
            .stats
    };
    eventually(|| {
        let stats = flooder_stats();
        if stats.datagrams_received > 1000 {
            Ok(())
        } else {
            Err(format!("{stats:?}"))
        }
    })
    .await;
    // The flooder is still served (its updates are datagrams, and the
    // flood's last pongs may still fill the buffers they pass through: a
    // lost one only costs another frame), and its clock estimate is still
    // good.
    updates_through(&mut flooder, 1, 1).await;
    let offset = flooder.clock_offset().expect("no clock offset estimate");
    assert!(
        offset.offset_ns.abs() <= offset.uncertainty_ns + 1_000_000,
        "{offset:?}"
    );
    let stats = flooder_stats();
    assert!(stats.datagrams_received > 1000, "{stats:?}");
    assert_eq!(stats.datagrams_malformed, 0, "{stats:?}");
    flooder.close("done").await;
    server.stop().await;
}
