#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

//! The server restarts (graceful: it drains and says Goodbye) while several
//! headsets stream through the headset's own reconnect loop
//! (`surgnav_hmd::runner::stream`): every one of them comes back to the
//! new server, into the session it was in, and is served again. The new server knows them
//! from their device records (`<state-dir>/devices/`), so its Welcome says `resumed`.

use std::collections::BTreeSet;
use std::time::Duration;

use bytes::Bytes;
use surgnav_hmd::encode::Encoding;
use surgnav_hmd::runner::{StreamOptions, StreamReport, stream};
use surgnav_hmd::source::{CameraSpec, ReplayFrame, ReplayPixels, ReplaySource};
use surgnav_server::devices::DeviceRegistry;
use surgnav_server::stream::{StreamConfig, StreamEvent};
use surgnav_tests::*;
use tokio::sync::broadcast;

const DEVICES: [&str; 3] = ["hl2-a", "hl2-b", "ml2-c"];
/// Updates each server must have sent each device before the test goes on:
/// many more than the few that may be lost in the air at each stop (a
/// headset has at most four frames in flight).
const UPDATES_PER_SERVER: usize = 20;

fn replay() -> ReplaySource {
    ReplaySource::from_frames(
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
    .unwrap()
}

/// The test config, keeping device records under `state`.
fn config_in(state: &std::path::Path) -> StreamConfig {
    let mut config = config();
    config.devices = Some(DeviceRegistry::open(state));
    config
}

/// Waits until the server has sent `count` updates to every device in
/// `DEVICES`.
async fn every_device_served(events: &mut broadcast::Receiver<StreamEvent>, count: usize) {
    let mut served = std::collections::BTreeMap::<String, usize>::new();
    while served.len() < DEVICES.len() || served.values().any(|&n| n < count) {
        if let StreamEvent::UpdateSent { device_id, .. } =
            wait_for(events, |e| matches!(e, StreamEvent::UpdateSent { .. })).await
        {
            *served.entry(device_id).or_default() += 1;
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_headset_comes_back_into_its_session_after_a_server_restart() {
    let state = tempfile::tempdir().unwrap();
    let first = start_in(
        config_in(state.path()),
        echo(),
        state.path(),
        "127.0.0.1:0".parse().unwrap(),
    )
    .await;
    let address = first.address;
    let mut events = first.events();
    let mut stops = Vec::new();
    let mut headsets = Vec::new();
    for device in DEVICES {
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        stops.push(stop);
        let config = first.headset(device);
        headsets.push(tokio::spawn(async move {
            let endpoint = endpoint();
            stream(
                &endpoint,
                config,
                Box::new(replay()),
                StreamOptions {
                    fps: 100.0,
                    encoding: Encoding::RawGray,
                    max_frames: None,
                    linger: Duration::from_millis(100),
                },
                async {
                    let _ = stopped.await;
                },
            )
            .await
        }));
    }
    every_device_served(&mut events, UPDATES_PER_SERVER).await;
    assert_eq!(
        first.handle.sessions(),
        [(
            "default".to_owned(),
            DEVICES.iter().map(|d| d.to_string()).collect::<Vec<_>>()
        )]
    );
    first.stop().await;

    // Same state directory and address: same certificate, so the pinned
    // fingerprint holds. The port may take a moment to come free.
    let mut second = tokio::time::timeout(WAIT, async {
        loop {
            match try_start_in(config_in(state.path()), echo(), state.path(), address).await {
                Some(server) => return server,
                // Looks again shortly (a polling interval).
                None => tokio::time::sleep(Duration::from_millis(5)).await,
            }
        }
    })
    .await
    .expect("the port did not come free");
    // The headsets reconnect on their own, maybe before this line: events
    // from the server's start, so no join is missed.
    let mut events = second.events_from_start();
    let mut joined = BTreeSet::new();
    while joined.len() < DEVICES.len() {
        if let StreamEvent::Joined {
            device_id,
            session_id,
            resumed,
        } = wait_for(&mut events, |e| matches!(e, StreamEvent::Joined { .. })).await
        {
            // The session it was in (the headset names it on reconnect).
            assert_eq!(session_id, "default", "{device_id}");
            // The new server process read the device's record.
            assert!(resumed, "{device_id}");
            joined.insert(device_id);
        }
    }
    every_device_served(&mut events, UPDATES_PER_SERVER).await;
    for stop in stops {
        stop.send(()).unwrap();
    }
    for headset in headsets {
        let report: StreamReport = tokio::time::timeout(WAIT, headset)
            .await
            .unwrap()
            .unwrap()
            .unwrap();
        assert!(report.reconnects >= 1, "{report:?}");
        // Updates are datagrams: those in the air when a server or the
        // headset stops may be lost, not most of the ones sent.
        assert!(report.updates >= UPDATES_PER_SERVER as u64, "{report:?}");
        assert!(report.resumed, "{report:?}");
    }
    assert!(
        second
            .handle
            .headsets()
            .iter()
            .all(|h| h.stats.frames_processed > 0)
    );
    second.stop().await;
}
