//! Shared helpers for the cross-crate integration tests in `tests/tests/`:
//! a streaming server on 127.0.0.1:0, headset configurations, frames, and
//! test doubles for the frame pipeline (clearly not a pipeline: they echo
//! the frame's sequence and detect nothing).

#![allow(clippy::unwrap_used, clippy::expect_used)] // test harness: a failed setup should fail loudly

use std::net::SocketAddr;
use std::path::Path;
use std::sync::Mutex;
use std::sync::mpsc as std_mpsc;
use std::time::Duration;

use bytes::Bytes;
use nalgebra::Isometry3;
use surgnav_core::camera::Intrinsics;
use surgnav_core::frame::CameraFrame;
use surgnav_core::update::{StageTimings, TrackingUpdate};
use surgnav_hmd::client::{FrameSend, Headset, HeadsetConfig, HeadsetEvent, ReceivedUpdate};
use surgnav_hmd::encode::{Encoding, encode};
use surgnav_hmd::source::CapturedFrame;
use surgnav_proto::v1;
use surgnav_server::auth::DeviceToken;
use surgnav_server::stream::{
    FrameError, FrameProcessor, ProcessorFactory, ServerIdentity, StreamConfig, StreamEvent,
    StreamHandle, StreamServer, server_endpoint,
};
use tokio::sync::{broadcast, oneshot};

pub const TOKEN: &str = "test-device-token-0123456789";
/// Safety net for every wait: generous, since a test never sleeps on it
/// unless something is broken.
pub const WAIT: Duration = Duration::from_secs(10);
pub const WIDTH: u32 = 64;
pub const HEIGHT: u32 = 48;

/// How often [`eventually`] and [`send_when_possible`] look again: a
/// polling interval, not a wait for anything to happen.
const POLL: Duration = Duration::from_millis(2);

pub struct TestServer {
    pub address: SocketAddr,
    pub fingerprint: surgnav_hmd::Fingerprint,
    pub handle: StreamHandle,
    stop: Option<oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<()>,
    /// Subscribed before the server could accept anyone (see
    /// [`TestServer::events_from_start`]).
    first_events: Option<broadcast::Receiver<StreamEvent>>,
    /// How long a graceful shutdown may take by the server's own bounds.
    drain_limit: Duration,
}

/// A config with the test token. The frame timeout bounds frame-stream
/// reads, control writes and large-update sends, all of which a loaded
/// machine may slow: it is generous here; a test about a stalled stream
/// sets its own.
pub fn config() -> StreamConfig {
    let mut config = StreamConfig::new("streaming tests", DeviceToken::from_secret(TOKEN, "test"));
    config.frame_timeout = Duration::from_secs(5);
    config.drain_timeout = Duration::from_secs(2);
    config
}

/// `StreamServer::run`'s own bound on a graceful shutdown with `config`
/// (connections drained, then the endpoint closed): `TestServer::stop`
/// waits that long and more, so it never gives up on a slow drain.
pub(crate) fn drain_limit(config: &StreamConfig) -> Duration {
    config.drain_timeout + config.frame_timeout * 2 + Duration::from_secs(1)
}

/// Runs `server` on `endpoint` as a [`TestServer`]; its events are
/// subscribed to before it can accept a connection.
pub(crate) fn run_server(
    server: StreamServer,
    endpoint: quinn::Endpoint,
    fingerprint: surgnav_hmd::Fingerprint,
    drain_limit: Duration,
) -> TestServer {
    let address = endpoint.local_addr().unwrap();
    let handle = server.handle();
    let first_events = Some(handle.subscribe());
    let (stop, stopped) = oneshot::channel::<()>();
    let task = tokio::spawn(server.run(endpoint, async {
        let _ = stopped.await;
    }));
    TestServer {
        address,
        fingerprint,
        handle,
        stop: Some(stop),
        task,
        first_events,
        drain_limit,
    }
}

pub async fn start(config: StreamConfig, factory: impl ProcessorFactory) -> TestServer {
    start_with(
        config,
        factory,
        &ServerIdentity::generate().unwrap(),
        "127.0.0.1:0".parse().unwrap(),
    )
    .await
    .unwrap()
}

pub async fn start_in(
    config: StreamConfig,
    factory: impl ProcessorFactory,
    state_dir: &Path,
    address: SocketAddr,
) -> TestServer {
    try_start_in(config, factory, state_dir, address)
        .await
        .unwrap()
}

/// `None` when `address` cannot be bound (yet).
pub async fn try_start_in(
    config: StreamConfig,
    factory: impl ProcessorFactory,
    state_dir: &Path,
    address: SocketAddr,
) -> Option<TestServer> {
    let identity = ServerIdentity::load_or_create(state_dir).unwrap();
    start_with(config, factory, &identity, address).await
}

/// A server whose headset commands (and session notices) go to `commands`.
pub async fn start_with_commands(
    config: StreamConfig,
    factory: impl ProcessorFactory,
    commands: std::sync::Arc<dyn surgnav_server::stream::CommandHandler>,
) -> TestServer {
    let identity = ServerIdentity::generate().unwrap();
    let endpoint =
        server_endpoint("127.0.0.1:0".parse().unwrap(), &identity, &config.limits).unwrap();
    let fingerprint = surgnav_hmd::Fingerprint(identity.fingerprint().0);
    let drain_limit = drain_limit(&config);
    let server = StreamServer::new(config, factory).with_commands(commands);
    run_server(server, endpoint, fingerprint, drain_limit)
}

async fn start_with(
    config: StreamConfig,
    factory: impl ProcessorFactory,
    identity: &ServerIdentity,
    address: SocketAddr,
) -> Option<TestServer> {
    let endpoint = server_endpoint(address, identity, &config.limits).ok()?;
    let fingerprint = surgnav_hmd::Fingerprint(identity.fingerprint().0);
    let drain_limit = drain_limit(&config);
    let server = StreamServer::new(config, factory);
    Some(run_server(server, endpoint, fingerprint, drain_limit))
}

impl TestServer {
    /// Graceful shutdown; returns when the server has drained.
    pub async fn stop(mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        tokio::time::timeout(self.drain_limit + WAIT, &mut self.task)
            .await
            .expect("server did not drain in time")
            .unwrap();
    }

    pub fn headset(&self, device_id: &str) -> HeadsetConfig {
        let mut config = HeadsetConfig::new(self.address, self.fingerprint, TOKEN, device_id);
        config.cameras = vec![camera()];
        config
    }

    /// Events from now on.
    pub fn events(&self) -> broadcast::Receiver<StreamEvent> {
        self.handle.subscribe()
    }

    /// Every event since the server started: subscribed before it could
    /// accept a connection, so no join is missed however fast a headset
    /// (one that reconnects on its own, say) comes in. Once per server.
    pub fn events_from_start(&mut self) -> broadcast::Receiver<StreamEvent> {
        self.first_events
            .take()
            .expect("events_from_start is taken once per server")
    }
}

pub fn endpoint() -> quinn::Endpoint {
    surgnav_hmd::client_endpoint("127.0.0.1:0".parse().unwrap()).unwrap()
}

pub fn intrinsics() -> Intrinsics {
    Intrinsics::from_horizontal_fov(WIDTH, HEIGHT, 60.0).unwrap()
}

pub fn camera() -> v1::CameraDescription {
    v1::CameraDescription {
        camera_id: 0,
        name: "test".to_owned(),
        intrinsics: Some((&intrinsics()).into()),
    }
}

/// A raw grey frame numbered `sequence`, captured now on `headset`'s clock.
pub fn frame(headset: &Headset, sequence: u64) -> v1::CameraFrame {
    sized_frame(headset, sequence, WIDTH, HEIGHT)
}

pub fn sized_frame(
    headset: &Headset,
    sequence: u64,
    width_px: u32,
    height_px: u32,
) -> v1::CameraFrame {
    let gray: Vec<u8> = (0..width_px * height_px).map(|i| (i % 251) as u8).collect();
    let captured = CapturedFrame {
        capture_time_ns: headset.clock().now_ns(),
        hmd_from_camera: Isometry3::identity(),
        width_px,
        height_px,
        gray: Bytes::from(gray),
        world_tracking: Default::default(),
        intrinsics: None,
    };
    encode(&captured, 0, sequence, Encoding::RawGray).unwrap()
}

/// Waits for the first event matching `want`.
pub async fn wait_for(
    events: &mut broadcast::Receiver<StreamEvent>,
    want: impl Fn(&StreamEvent) -> bool,
) -> StreamEvent {
    tokio::time::timeout(WAIT, async {
        loop {
            match events.recv().await {
                Ok(event) if want(&event) => return event,
                Ok(_) | Err(broadcast::error::RecvError::Lagged(_)) => {}
                Err(broadcast::error::RecvError::Closed) => panic!("server gone"),
            }
        }
    })
    .await
    .expect("event did not come")
}

/// Waits for the server's `UpdateSent` for `device_id`'s frame `sequence`:
/// it is emitted once the update is sent *and* the device's statistics
/// count it, so a test reads those only after this.
pub async fn update_sent(
    events: &mut broadcast::Receiver<StreamEvent>,
    device_id: &str,
    sequence: u64,
) {
    wait_for(events, |e| {
        matches!(e, StreamEvent::UpdateSent { device_id: d, sequence: s } if d == device_id && *s == sequence)
    })
    .await;
}

/// Looks at `check` every few ms until it says `Ok`, for at most [`WAIT`];
/// `Err` says what it saw, for the failure message. For state that has no
/// event to wait on (counters, estimates).
pub async fn eventually<T>(mut check: impl FnMut() -> Result<T, String>) -> T {
    let mut seen = String::new();
    let done = tokio::time::timeout(WAIT, async {
        loop {
            match check() {
                Ok(value) => return value,
                Err(now) => seen = now,
            }
            tokio::time::sleep(POLL).await;
        }
    })
    .await;
    match done {
        Ok(value) => value,
        Err(_) => panic!("not so within {WAIT:?}; last seen: {seen}"),
    }
}

/// Sends `frame` once the client's frames-in-flight limit lets it go (on a
/// lossy link a frame stays in flight until its retransmissions arrive).
pub async fn send_when_possible(headset: &Headset, frame: &v1::CameraFrame) {
    tokio::time::timeout(WAIT, async {
        loop {
            match headset.send_frame(frame) {
                FrameSend::Sent => return,
                FrameSend::DroppedInFlight => tokio::time::sleep(POLL).await,
                FrameSend::TooLarge { bytes, limit } => {
                    panic!("frame of {bytes} bytes over the server's {limit}")
                }
            }
        }
    })
    .await
    .expect("the frames in flight did not arrive");
}

/// How long [`updates_through`] waits for one frame's update before it
/// sends the next: the retry interval for a lost update, not
/// synchronisation (an update that comes later still counts).
const UPDATE_RETRY: Duration = Duration::from_millis(300);
/// [`updates_through`]'s budget per update it waits for, on top of
/// [`WAIT`]: a lossy link costs retries and retransmissions.
const PER_UPDATE: Duration = Duration::from_secs(1);

/// Over a link that loses datagrams (updates are datagrams, frames are
/// reliable streams): sends frames until `count` updates for frames
/// numbered `since` or later came back, and returns those. Updates for
/// older frames (answers to earlier frames that arrive late) are skipped.
/// Frames are numbered on from the headset's count of frames sent, so a
/// test sends all its frames with `send_frame` numbered 1, 2, ….
pub async fn updates_through(
    headset: &mut Headset,
    since: u64,
    count: usize,
) -> Vec<ReceivedUpdate> {
    let mut received = Vec::new();
    let mut sequence = headset.counters().frames_sent + 1;
    let budget = WAIT + PER_UPDATE * u32::try_from(count).unwrap();
    let done = tokio::time::timeout(budget, async {
        while received.len() < count {
            send_when_possible(headset, &frame(headset, sequence)).await;
            let deadline = tokio::time::Instant::now() + UPDATE_RETRY;
            // Waits for an update for this frame (or an earlier one of
            // this run) or gives up on it.
            while let Ok(update) = tokio::time::timeout_at(deadline, next_update(headset)).await {
                let answered = update.update.frame_sequence;
                assert!(
                    answered <= sequence,
                    "update for frame {answered}, never sent"
                );
                if answered >= since {
                    received.push(update);
                    break;
                }
            }
            sequence += 1;
        }
    })
    .await;
    assert!(
        done.is_ok(),
        "{} of {count} updates through the link within {budget:?}",
        received.len()
    );
    received
}

/// The headset's next event matching `want`.
pub async fn next_matching(
    headset: &mut Headset,
    want: impl Fn(&HeadsetEvent) -> bool,
) -> HeadsetEvent {
    tokio::time::timeout(WAIT, async {
        loop {
            match headset.next_event().await {
                Some(event) if want(&event) => return event,
                Some(_) => {}
                None => panic!("headset connection ended"),
            }
        }
    })
    .await
    .expect("headset event did not come")
}

pub async fn next_update(headset: &mut Headset) -> ReceivedUpdate {
    match next_matching(headset, |e| matches!(e, HeadsetEvent::Update(_))).await {
        HeadsetEvent::Update(update) => *update,
        _ => unreachable!(),
    }
}

pub async fn next_error(headset: &mut Headset) -> v1::ErrorReport {
    match next_matching(headset, |e| matches!(e, HeadsetEvent::Error(_))).await {
        HeadsetEvent::Error(report) => report,
        _ => unreachable!(),
    }
}

fn empty_update(frame: &CameraFrame) -> TrackingUpdate {
    TrackingUpdate {
        frame_sequence: frame.sequence,
        capture_time_ns: frame.capture_time_ns,
        bodies: Vec::new(),
        tools: Vec::new(),
        hmd_from_image: None,
        timings: StageTimings::default(),
        frames_dropped: 0,
        server_receive_ns: 0,
        server_send_ns: 0,
        camera_world_pose: Default::default(),
    }
}

/// Test double: answers each frame at once with an update for its sequence
/// and nothing detected.
pub struct Echo;

impl FrameProcessor for Echo {
    fn process(
        &mut self,
        frame: CameraFrame,
        _: &Intrinsics,
    ) -> Result<TrackingUpdate, FrameError> {
        Ok(empty_update(&frame))
    }
}

pub fn echo() -> impl ProcessorFactory {
    |_: &str| Box::new(Echo) as Box<dyn FrameProcessor>
}

/// Test double: tells the test which frame it started on, then holds it
/// until the test releases it; lets a test keep the pipeline busy without
/// sleeping.
pub struct Gated {
    started: std_mpsc::Sender<u64>,
    release: std_mpsc::Receiver<()>,
}

impl FrameProcessor for Gated {
    fn process(
        &mut self,
        frame: CameraFrame,
        _: &Intrinsics,
    ) -> Result<TrackingUpdate, FrameError> {
        let _ = self.started.send(frame.sequence);
        // A dropped gate releases every frame.
        let _ = self.release.recv_timeout(WAIT);
        Ok(empty_update(&frame))
    }
}

/// The test's side of a [`Gated`] processor.
pub struct Gate {
    pub started: std_mpsc::Receiver<u64>,
    pub release: std_mpsc::Sender<()>,
}

impl Gate {
    /// The sequence of the next frame the pipeline starts on.
    pub async fn started(&self) -> u64 {
        let started = &self.started;
        tokio::task::block_in_place(|| started.recv_timeout(WAIT).expect("pipeline did not start"))
    }
    pub fn release(&self) {
        self.release.send(()).unwrap();
    }
}

/// A factory giving device `gated_device` a [`Gated`] processor and every
/// other device an [`Echo`].
pub fn gated(gated_device: &str) -> (impl ProcessorFactory, Gate) {
    let (started_tx, started) = std_mpsc::channel();
    let (release, release_rx) = std_mpsc::channel();
    let slot = Mutex::new(Some(Gated {
        started: started_tx,
        release: release_rx,
    }));
    let gated_device = gated_device.to_owned();
    let factory = move |device: &str| -> Box<dyn FrameProcessor> {
        if device == gated_device {
            if let Some(gated) = slot.lock().unwrap().take() {
                return Box::new(gated);
            }
        }
        Box::new(Echo)
    };
    (factory, Gate { started, release })
}

/// A headset speaking the protocol by hand (fault injection): the QUIC
/// connection and its control stream, after `hello` was sent.
pub struct RawHeadset {
    pub connection: quinn::Connection,
    pub send: quinn::SendStream,
    pub recv: quinn::RecvStream,
}

pub fn hello(device_id: &str) -> v1::Hello {
    v1::Hello {
        device_id: device_id.to_owned(),
        kind: v1::DeviceKind::Simulated.into(),
        protocol_version: surgnav_proto::PROTOCOL_VERSION,
        cameras: vec![camera()],
        auth_token: TOKEN.to_owned(),
        session_id: String::new(),
        software_version: "test".to_owned(),
    }
}

pub async fn raw_connect(
    server: &TestServer,
    endpoint: &quinn::Endpoint,
    hello: v1::Hello,
) -> RawHeadset {
    use prost::Message;
    let config = surgnav_hmd::client::pinned_client_config(server.fingerprint).unwrap();
    let connection = endpoint
        .connect_with(config, server.address, "surgnav-server")
        .unwrap()
        .await
        .unwrap();
    let (mut send, recv) = connection.open_bi().await.unwrap();
    let message = v1::ControlMessage {
        message: Some(v1::control_message::Message::Hello(hello)),
    };
    send.write_all(&message.encode_length_delimited_to_vec())
        .await
        .unwrap();
    RawHeadset {
        connection,
        send,
        recv,
    }
}

impl RawHeadset {
    /// The next control message from the server.
    pub async fn read(&mut self) -> v1::ControlMessage {
        tokio::time::timeout(
            WAIT,
            surgnav_hmd::framing::read_message(&mut self.recv, 1 << 20, "ControlMessage"),
        )
        .await
        .expect("no control message")
        .unwrap()
    }

    pub async fn welcome(&mut self) -> v1::Welcome {
        match self.read().await.message {
            Some(v1::control_message::Message::Welcome(welcome)) => welcome,
            other => panic!("expected Welcome, got {other:?}"),
        }
    }

    pub async fn refused(&mut self) -> v1::Refused {
        match self.read().await.message {
            Some(v1::control_message::Message::Refused(refused)) => refused,
            other => panic!("expected Refused, got {other:?}"),
        }
    }

    pub async fn error_report(&mut self) -> v1::ErrorReport {
        loop {
            if let Some(v1::control_message::Message::Error(report)) = self.read().await.message {
                return report;
            }
        }
    }

    /// Sends `bytes` as a frame stream.
    pub async fn send_frame_bytes(&self, bytes: &[u8]) {
        let mut stream = self.connection.open_uni().await.unwrap();
        // The server may stop the stream (size limit): not an error here.
        let _ = stream.write_all(bytes).await;
        let _ = stream.finish();
    }
}

/// A UDP relay between one headset and the server that drops every
/// `drop_every`-th packet in each direction (deterministic loss). Returns
/// the address headsets connect to.
pub async fn lossy_relay(server: SocketAddr, drop_every: u64) -> SocketAddr {
    use std::sync::Arc;
    use tokio::net::UdpSocket;
    let front = Arc::new(UdpSocket::bind("127.0.0.1:0").await.unwrap());
    let back = Arc::new(UdpSocket::bind("127.0.0.1:0").await.unwrap());
    back.connect(server).await.unwrap();
    let address = front.local_addr().unwrap();
    let (client_tx, mut client_rx) = tokio::sync::watch::channel(None::<SocketAddr>);
    let (f, b) = (Arc::clone(&front), Arc::clone(&back));
    tokio::spawn(async move {
        let mut buffer = vec![0u8; 65536];
        for n in 1u64.. {
            let Ok((len, from)) = f.recv_from(&mut buffer).await else {
                return;
            };
            client_tx.send_replace(Some(from));
            if n % drop_every != 0 {
                let _ = b.send(&buffer[..len]).await;
            }
        }
    });
    tokio::spawn(async move {
        let mut buffer = vec![0u8; 65536];
        for n in 1u64.. {
            let Ok(len) = back.recv(&mut buffer).await else {
                return;
            };
            let to = *client_rx.borrow_and_update();
            if let Some(to) = to.filter(|_| n % drop_every != 0) {
                let _ = front.send_to(&buffer[..len], to).await;
            }
        }
    });
    address
}

/// What an [`impaired_relay`] does to each UDP packet, each direction on
/// its own: lost with probability `loss`, else delivered after `delay` plus
/// a uniform `0..jitter` (so packets also reorder).
#[derive(Debug, Clone, Copy)]
pub struct Impairment {
    pub loss: f64,
    pub delay: Duration,
    pub jitter: Duration,
    /// Seeds the loss and jitter draws: the n-th packet of a direction
    /// always gets the same fate.
    pub seed: u64,
}

/// Packets an [`impaired_relay`] forwarded and dropped, both directions.
#[derive(Debug, Default)]
pub struct RelayCounters {
    pub forwarded: std::sync::atomic::AtomicU64,
    pub dropped: std::sync::atomic::AtomicU64,
    /// Signalled on every drop, so a test can wait for a blackout to bite.
    pub dropped_signal: tokio::sync::Notify,
}

/// A running impaired relay: where headsets connect, its counters, and a
/// switch that drops everything (a link that goes dark) while on.
pub struct ImpairedRelay {
    pub address: SocketAddr,
    pub counters: std::sync::Arc<RelayCounters>,
    blackout: std::sync::Arc<std::sync::atomic::AtomicBool>,
}

impl ImpairedRelay {
    pub fn set_blackout(&self, on: bool) {
        self.blackout.store(on, std::sync::atomic::Ordering::SeqCst);
    }

    pub fn dropped(&self) -> u64 {
        self.counters
            .dropped
            .load(std::sync::atomic::Ordering::SeqCst)
    }

    /// Waits until at least `count` packets have been dropped in all.
    pub async fn wait_dropped(&self, count: u64) {
        tokio::time::timeout(WAIT, async {
            loop {
                let signalled = self.counters.dropped_signal.notified();
                if self.dropped() >= count {
                    return;
                }
                signalled.await;
            }
        })
        .await
        .expect("the relay did not drop that many packets");
    }
}

/// SplitMix64: a tiny seeded generator, enough for test impairments.
struct SplitMix(u64);

impl SplitMix {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// A UDP relay between one headset and the server that loses, delays and
/// reorders packets as `impairment` says (see [`Impairment`]). The delay is
/// the simulated network, not synchronisation: each delivered packet waits
/// on its own timer.
pub async fn impaired_relay(server: SocketAddr, impairment: Impairment) -> ImpairedRelay {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    use tokio::net::UdpSocket;
    let front = Arc::new(UdpSocket::bind("127.0.0.1:0").await.unwrap());
    let back = Arc::new(UdpSocket::bind("127.0.0.1:0").await.unwrap());
    back.connect(server).await.unwrap();
    let address = front.local_addr().unwrap();
    let counters = Arc::new(RelayCounters::default());
    let blackout = Arc::new(AtomicBool::new(false));
    let (client_tx, client_rx) = tokio::sync::watch::channel(None::<SocketAddr>);
    // The fate of one packet: `None` dropped, else its delay.
    let fate = {
        let counters = Arc::clone(&counters);
        let blackout = Arc::clone(&blackout);
        move |rng: &mut SplitMix| {
            let lost = rng.next_f64() < impairment.loss;
            let delay = impairment.delay + impairment.jitter.mul_f64(rng.next_f64());
            if lost || blackout.load(Ordering::SeqCst) {
                counters.dropped.fetch_add(1, Ordering::SeqCst);
                counters.dropped_signal.notify_waiters();
                None
            } else {
                counters.forwarded.fetch_add(1, Ordering::SeqCst);
                Some(delay)
            }
        }
    };
    // Headset → server.
    {
        let (front, back, fate) = (Arc::clone(&front), Arc::clone(&back), fate.clone());
        tokio::spawn(async move {
            let mut rng = SplitMix(impairment.seed);
            let mut buffer = vec![0u8; 65536];
            loop {
                let Ok((len, from)) = front.recv_from(&mut buffer).await else {
                    return;
                };
                client_tx.send_replace(Some(from));
                if let Some(delay) = fate(&mut rng) {
                    let packet = buffer[..len].to_vec();
                    let back = Arc::clone(&back);
                    tokio::spawn(async move {
                        tokio::time::sleep(delay).await;
                        let _ = back.send(&packet).await;
                    });
                }
            }
        });
    }
    // Server → headset.
    tokio::spawn(async move {
        let mut rng = SplitMix(impairment.seed ^ 0x5eed_5eed_5eed_5eed);
        let mut buffer = vec![0u8; 65536];
        loop {
            let Ok(len) = back.recv(&mut buffer).await else {
                return;
            };
            let to = *client_rx.borrow();
            if let (Some(to), Some(delay)) = (to, fate(&mut rng)) {
                let packet = buffer[..len].to_vec();
                let front = Arc::clone(&front);
                tokio::spawn(async move {
                    tokio::time::sleep(delay).await;
                    let _ = front.send_to(&packet, to).await;
                });
            }
        }
    });
    ImpairedRelay {
        address,
        counters,
        blackout,
    }
}

pub mod console;
pub mod hl2ss;
pub mod operator;
pub mod peers;
pub mod untrusted;
