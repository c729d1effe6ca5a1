#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

//! A headset behind a lossy, delaying, reordering link (an in-process UDP
//! relay with a fixed seed): it joins, its updates keep coming, its clock
//! offset estimate stays within the round trip, a link that goes dark and
//! comes back does not cost it its connection, and a headset on a clean
//! link beside it is not affected.

use std::time::Duration;

use surgnav_hmd::Headset;
use surgnav_hmd::client::connect;
use surgnav_tests::*;

/// One way: 15 ms + 0–10 ms, 10 % lost (each direction).
const IMPAIRMENT: Impairment = Impairment {
    loss: 0.10,
    delay: Duration::from_millis(15),
    jitter: Duration::from_millis(10),
    seed: 0x5eed_0004,
};

/// Sends frames until `count` updates came back (updates are datagrams: a
/// lost one only costs another frame); returns them.
async fn updates_through(headset: &mut Headset, count: usize) -> Vec<surgnav_hmd::ReceivedUpdate> {
    let mut received = Vec::new();
    let mut sequence = headset.counters().frames_sent;
    tokio::time::timeout(WAIT, async {
        while received.len() < count {
            sequence += 1;
            headset.send_frame(&frame(headset, sequence));
            // Waits for this frame's update or gives up on it: the wait is
            // the retry interval, not synchronisation.
            if let Ok(update) =
                tokio::time::timeout(Duration::from_millis(300), next_update(headset)).await
            {
                assert!(update.update.frame_sequence <= sequence);
                received.push(update);
            }
        }
    })
    .await
    .expect("too few updates through the impaired link");
    received
}

/// A headset on a clean link streams while the other suffers: every frame
/// answered, in order.
async fn bystander_streams(server: &TestServer, endpoint: &quinn::Endpoint, frames: u64) {
    let mut other = connect(endpoint, &server.headset("bystander"))
        .await
        .unwrap();
    for sequence in 1..=frames {
        other.send_frame(&frame(&other, sequence));
        assert_eq!(
            next_update(&mut other).await.update.frame_sequence,
            sequence
        );
    }
    other.close("done").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn loss_and_delay_still_deliver_updates_with_a_sane_clock_offset() {
    let server = start(config(), echo()).await;
    let relay = impaired_relay(server.address, IMPAIRMENT).await;
    let endpoint = endpoint();
    let mut config = server.headset("hl2-far");
    config.server = relay.address;
    // Many probes, so the estimate has choice.
    config.clock_probe_interval = Duration::from_millis(20);
    let mut headset = connect(&endpoint, &config).await.unwrap();

    let (updates, ()) = tokio::join!(
        updates_through(&mut headset, 20),
        bystander_streams(&server, &endpoint, 20)
    );
    // Every update crossed the delay twice: at least 2 x 15 ms.
    let min_e2e_ms = updates.iter().map(|u| u.end_to_end_ns()).min().unwrap() as f64 / 1e6;
    assert!(
        min_e2e_ms >= 29.0,
        "{min_e2e_ms} ms: the relay did not delay"
    );
    assert!(relay.dropped() > 0, "the relay lost nothing");

    // Both clocks are this machine's, so the true offset is ~0: the
    // estimate must hold it within its stated uncertainty (half the round
    // trip of its best probe), and that must reflect the link (RTT 30–50 ms).
    let offset = headset.clock_offset().expect("no clock offset estimate");
    assert!(
        offset.offset_ns.abs() <= offset.uncertainty_ns + 1_000_000,
        "{offset:?}"
    );
    assert!(
        (25_000_000..=60_000_000).contains(&offset.round_trip_ns),
        "{offset:?}"
    );
    // The server sees the same link.
    let far = server
        .handle
        .headsets()
        .into_iter()
        .find(|h| h.device_id == "hl2-far")
        .unwrap();
    assert!(far.connected);
    assert!(
        far.round_trip.unwrap() >= Duration::from_millis(25),
        "{far:?}"
    );
    let bystander = server
        .handle
        .headsets()
        .into_iter()
        .find(|h| h.device_id == "bystander")
        .unwrap();
    assert_eq!(
        (
            bystander.stats.frames_received,
            bystander.stats.frames_processed
        ),
        (20, 20),
        "{bystander:?}"
    );
    assert_eq!(
        bystander.stats.frames_dropped + bystander.stats.frames_refused,
        0
    );
    headset.close("done").await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_link_that_goes_dark_and_comes_back_keeps_its_connection() {
    let server = start(config(), echo()).await;
    let relay = impaired_relay(
        server.address,
        Impairment {
            loss: 0.05,
            ..IMPAIRMENT
        },
    )
    .await;
    let endpoint = endpoint();
    let mut config = server.headset("hl2-wifi");
    config.server = relay.address;
    config.clock_probe_interval = Duration::from_millis(20);
    let mut headset = connect(&endpoint, &config).await.unwrap();
    updates_through(&mut headset, 3).await;

    // Dark: frames go out and are lost; wait until the link has eaten them
    // (the frames' packets, clock probes; congestion control then holds
    // further sends back), well short of the 5 s idle timeout.
    relay.set_blackout(true);
    let before = relay.dropped();
    let sent = headset.counters().frames_sent;
    for sequence in sent + 1..=sent + 3 {
        headset.send_frame(&frame(&headset, sequence));
    }
    relay.wait_dropped(before + 10).await;
    let other = tokio::spawn({
        let endpoint = endpoint.clone();
        let bystander = server.headset("bystander");
        async move {
            // The server serves others while one link is dark.
            let mut other = connect(&endpoint, &bystander).await.unwrap();
            other.send_frame(&frame(&other, 1));
            assert_eq!(next_update(&mut other).await.update.frame_sequence, 1);
            other.close("done").await;
        }
    });
    other.await.unwrap();

    // Back: QUIC retransmits, the same connection carries new updates.
    relay.set_blackout(false);
    let updates = updates_through(&mut headset, 3).await;
    assert!(updates.iter().all(|u| u.update.frame_sequence > sent));
    assert!(headset.connection().close_reason().is_none());
    let status = server
        .handle
        .headsets()
        .into_iter()
        .find(|h| h.device_id == "hl2-wifi")
        .unwrap();
    assert!(status.connected);
    headset.close("done").await;
    server.stop().await;
}
