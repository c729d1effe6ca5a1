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

/// The link's longest round trip: each way, the delay plus all the jitter.
const MAX_LINK_ROUND_TRIP: Duration = IMPAIRMENT
    .delay
    .saturating_add(IMPAIRMENT.jitter)
    .saturating_mul(2);
/// What a busy machine may add to a probe's round trip: the relay's timers
/// and both endpoints' tasks wait for a CPU. Generous: the bound is there
/// to catch an estimate that is not a round trip at all.
const SCHEDULING_ALLOWANCE: Duration = Duration::from_millis(150);

/// The number of the next frame `headset` sends (every frame these tests
/// send goes through `send_frame`).
fn next_sequence(headset: &Headset) -> u64 {
    headset.counters().frames_sent + 1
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
    let mut events = server.events();
    let relay = impaired_relay(server.address, IMPAIRMENT).await;
    let endpoint = endpoint();
    let mut config = server.headset("hl2-far");
    config.server = relay.address;
    // Many probes, so the estimate has choice.
    config.clock_probe_interval = Duration::from_millis(20);
    let mut headset = connect(&endpoint, &config).await.unwrap();

    let (updates, ()) = tokio::join!(
        updates_through(&mut headset, 1, 20),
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
    // trip of its best probe), and that must reflect the link: never under
    // its delay (RTT 30–50 ms), not over it by more than scheduling adds.
    let offset = headset.clock_offset().expect("no clock offset estimate");
    assert!(
        offset.offset_ns.abs() <= offset.uncertainty_ns + 1_000_000,
        "{offset:?}"
    );
    let most = (MAX_LINK_ROUND_TRIP + SCHEDULING_ALLOWANCE).as_nanos() as i64;
    assert!(
        (25_000_000..=most).contains(&offset.round_trip_ns),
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
    // Its last update can arrive before the server has counted it.
    update_sent(&mut events, "bystander", 20).await;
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
    let first = next_sequence(&headset);
    updates_through(&mut headset, first, 3).await;

    // Dark: frames go out and are lost; the blackout ends as soon as the
    // link has eaten them (the frames' packets, clock probes). It must stay
    // short whatever the machine's speed: QUIC's probes back off while it
    // lasts, and a blackout plus the next probe's wait past the 5 s idle
    // timeout would lose the connection for a reason that is not the test's.
    relay.set_blackout(true);
    let before = relay.dropped();
    let dark = next_sequence(&headset);
    for sequence in dark..dark + 3 {
        headset.send_frame(&frame(&headset, sequence));
    }
    relay.wait_dropped(before + 10).await;
    relay.set_blackout(false);

    // Back: QUIC retransmits, the same connection carries updates for frames
    // sent since the link went dark; meanwhile the server serves a headset
    // that comes in while this link catches up.
    let (updates, ()) = tokio::join!(
        updates_through(&mut headset, dark, 3),
        bystander_streams(&server, &endpoint, 3)
    );
    assert_eq!(updates.len(), 3);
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
