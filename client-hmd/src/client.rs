//! The streaming client: connects to the edge server over QUIC (TLS 1.3,
//! pinned certificate), joins with a token, then sends frames and head
//! poses and receives tracking updates without ever waiting on the network:
//! every send returns at once, every update lands in a `watch` the renderer
//! reads at display rate.
//!
//! Tasks per connection: control reader (results, errors, Goodbye), control
//! writer (commands, Goodbye), datagram reader (updates, clock pongs),
//! stream reader (updates too large for a datagram), clock prober; one task
//! per frame in flight.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use bytes::Bytes;
use prost::Message;
use quinn::VarInt;
use surgnav_core::frame::HeadPose;
use surgnav_core::stream::clock::{ClockOffsetEstimator, ClockProbe, OffsetEstimate};
use surgnav_core::update::TrackingUpdate;
use surgnav_proto::v1;
use surgnav_proto::v1::control_message::Message as Control;
use surgnav_proto::v1::datagram::Payload;
use tokio::sync::{mpsc, oneshot, watch};
use tokio::task::JoinHandle;
use tracing::warn;

use crate::framing::{read_message, write_message};
use crate::pin::{ALPN, Fingerprint, PinnedServer};

/// The name the server's certificate carries (pinning makes it moot).
const SERVER_NAME: &str = "surgnav-server";
/// Largest control message or large update accepted from the server.
const MAX_MESSAGE_BYTES: u32 = 4 * 1024 * 1024;
/// Events kept for an application that does not read them, before dropping.
const EVENT_QUEUE: usize = 256;

/// Who the headset is and where it connects.
#[derive(Debug, Clone)]
pub struct HeadsetConfig {
    pub server: SocketAddr,
    pub fingerprint: Fingerprint,
    pub token: String,
    /// Stable per device: the server resumes a device by it.
    pub device_id: String,
    pub kind: v1::DeviceKind,
    /// Empty: the session this device was in, else the server's default.
    pub session_id: String,
    pub cameras: Vec<v1::CameraDescription>,
    /// How often a clock probe goes out.
    pub clock_probe_interval: Duration,
    /// The handshake (QUIC, TLS, Hello → Welcome) must finish within this.
    pub connect_timeout: Duration,
    /// The headset's clock: capture times, clock probes and update arrival
    /// are all read from it, across reconnects.
    pub clock: HeadsetClock,
}

impl HeadsetConfig {
    pub fn new(
        server: SocketAddr,
        fingerprint: Fingerprint,
        token: impl Into<String>,
        device_id: impl Into<String>,
    ) -> Self {
        Self {
            server,
            fingerprint,
            token: token.into(),
            device_id: device_id.into(),
            kind: v1::DeviceKind::Simulated,
            session_id: String::new(),
            cameras: Vec::new(),
            clock_probe_interval: Duration::from_millis(200),
            connect_timeout: Duration::from_secs(5),
            clock: HeadsetClock::new(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ConnectError {
    #[error("refusing the server: {server}")]
    WrongFingerprint { server: String },
    #[error("the server refused this headset ({reason:?}): {message}")]
    Refused {
        reason: v1::RefusalReason,
        message: String,
    },
    #[error("connecting: {0}")]
    Connect(#[from] quinn::ConnectError),
    #[error("connection: {0}")]
    Connection(#[from] quinn::ConnectionError),
    #[error("control stream: {0}")]
    Control(String),
    #[error("no Welcome within {0:?}")]
    Timeout(Duration),
    #[error("TLS configuration: {0}")]
    Tls(String),
}

impl ConnectError {
    /// Whether trying again cannot help (wrong token, fingerprint, version,
    /// session): a reconnect loop stops on these.
    pub fn is_permanent(&self) -> bool {
        match self {
            ConnectError::WrongFingerprint { .. } | ConnectError::Tls(_) => true,
            // An id in use frees itself once the server sees the old connection gone (a
            // restarted app whose old connection has not timed out yet).
            ConnectError::Refused { reason, .. } => !matches!(
                reason,
                v1::RefusalReason::ServerFull
                    | v1::RefusalReason::ShuttingDown
                    | v1::RefusalReason::DeviceIdInUse
            ),
            _ => false,
        }
    }
}

/// The headset's clock, in which capture times are given (the protocol's time base).
pub type HeadsetClock = surgnav_proto::clock::UnixClock;

/// An update as the headset received it.
#[derive(Debug, Clone, PartialEq)]
pub struct ReceivedUpdate {
    pub update: TrackingUpdate,
    /// All stage times, including the shell's (receive, queue, reply).
    pub timings: v1::StageTimings,
    /// Headset clock when the update arrived.
    pub received_ns: i64,
    /// Came on a stream (too large for a datagram).
    pub via_stream: bool,
}

impl ReceivedUpdate {
    /// Capture to update received, on the headset's own clock.
    pub fn end_to_end_ns(&self) -> i64 {
        self.received_ns - self.update.capture_time_ns
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum HeadsetEvent {
    Update(Box<ReceivedUpdate>),
    /// The server's report on something this headset sent.
    Error(v1::ErrorReport),
    CommandResult(Box<v1::CommandResult>),
    Scene(v1::SceneUpdate),
    /// The server is going away (it closes the connection next).
    Goodbye(String),
    /// The connection ended, with why.
    Closed(String),
    /// Something every headset of the session is told as it happens (a failed verification:
    /// the tool's tip is not to be trusted).
    Notice(v1::SessionNotice),
}

/// What [`Headset::send_frame`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameSend {
    /// On its way, on its own stream.
    Sent,
    /// Dropped here: the server's frames-in-flight limit is reached (the
    /// next frame will be newer anyway).
    DroppedInFlight,
    /// Dropped here: larger than the server's frame limit.
    TooLarge { bytes: usize, limit: u32 },
}

#[derive(Debug, Default)]
struct Counters {
    frames_sent: AtomicU64,
    frames_dropped: AtomicU64,
    frames_failed: AtomicU64,
    updates: AtomicU64,
    events_dropped: AtomicU64,
}

/// Counters of one connection.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ConnectionCounters {
    pub frames_sent: u64,
    /// Dropped before sending (in-flight or size limit).
    pub frames_dropped: u64,
    /// Streams that failed (server stopped them, connection lost).
    pub frames_failed: u64,
    pub updates: u64,
    /// Events the application did not take in time.
    pub events_dropped: u64,
}

/// A headset joined to a server.
pub struct Headset {
    connection: quinn::Connection,
    welcome: v1::Welcome,
    clock: HeadsetClock,
    in_flight: Arc<AtomicU32>,
    counters: Arc<Counters>,
    offset: Arc<Mutex<ClockOffsetEstimator>>,
    control: mpsc::Sender<v1::ControlMessage>,
    events: mpsc::Receiver<HeadsetEvent>,
    latest: watch::Receiver<Option<ReceivedUpdate>>,
    tasks: Vec<JoinHandle<()>>,
}

impl Drop for Headset {
    fn drop(&mut self) {
        self.tasks.iter().for_each(JoinHandle::abort);
    }
}

/// A client endpoint bound to `bind` (e.g. 127.0.0.1:0 or 0.0.0.0:0).
pub fn client_endpoint(bind: SocketAddr) -> std::io::Result<quinn::Endpoint> {
    let (socket, _) = surgnav_proto::quic::udp_socket(bind)?;
    quinn::Endpoint::new(
        quinn::EndpointConfig::default(),
        None,
        socket,
        Arc::new(quinn::TokioRuntime),
    )
}

/// The quinn client configuration that pins `fingerprint` (TLS 1.3 only),
/// for tools and tests that speak the protocol by hand.
pub fn pinned_client_config(fingerprint: Fingerprint) -> Result<quinn::ClientConfig, ConnectError> {
    let provider = crypto_provider();
    client_config(Arc::new(PinnedServer::new(fingerprint, &provider)))
}

fn client_config(pin: Arc<PinnedServer>) -> Result<quinn::ClientConfig, ConnectError> {
    let provider = Arc::new(crypto_provider());
    let mut tls = rustls::ClientConfig::builder_with_provider(provider)
        .with_protocol_versions(&[&rustls::version::TLS13])
        .map_err(|e| ConnectError::Tls(e.to_string()))?
        .dangerous()
        .with_custom_certificate_verifier(pin)
        .with_no_client_auth();
    tls.alpn_protocols = vec![ALPN.to_vec()];
    let crypto = quinn::crypto::rustls::QuicClientConfig::try_from(tls)
        .map_err(|e| ConnectError::Tls(e.to_string()))?;
    let mut config = quinn::ClientConfig::new(Arc::new(crypto));
    let mut transport = quinn::TransportConfig::default();
    transport
        .keep_alive_interval(Some(Duration::from_secs(1)))
        .max_idle_timeout(Some(Duration::from_secs(5).try_into().map_err(
            |e: quinn::VarIntBoundsExceeded| ConnectError::Tls(e.to_string()),
        )?))
        // Updates: the newest matters; a backlog is dropped by quinn.
        .datagram_receive_buffer_size(Some(256 * 1024));
    config.transport_config(Arc::new(transport));
    Ok(config)
}

/// Connects, sends the Hello and waits for the Welcome (or the refusal).
pub async fn connect(
    endpoint: &quinn::Endpoint,
    config: &HeadsetConfig,
) -> Result<Headset, ConnectError> {
    let provider = crypto_provider();
    let pin = Arc::new(PinnedServer::new(config.fingerprint, &provider));
    let mismatch = pin.mismatch();
    let connecting = endpoint.connect_with(client_config(pin)?, config.server, SERVER_NAME)?;
    let handshake = async {
        let connection = match connecting.await {
            Ok(connection) => connection,
            Err(e) => {
                let presented = *mismatch.lock().unwrap_or_else(PoisonError::into_inner);
                return Err(match presented {
                    Some(presented) => ConnectError::WrongFingerprint {
                        server: format!(
                            "{}'s certificate sha256 {presented} is not the pinned {}",
                            config.server, config.fingerprint
                        ),
                    },
                    None => ConnectError::Connection(e),
                });
            }
        };
        let (mut send, mut recv) = connection.open_bi().await?;
        let clock = config.clock;
        let hello = v1::ControlMessage {
            message: Some(Control::Hello(v1::Hello {
                device_id: config.device_id.clone(),
                kind: config.kind.into(),
                protocol_version: surgnav_proto::PROTOCOL_VERSION,
                cameras: config.cameras.clone(),
                auth_token: config.token.clone(),
                session_id: config.session_id.clone(),
                software_version: env!("CARGO_PKG_VERSION").to_owned(),
            })),
        };
        write_message(&mut send, &hello)
            .await
            .map_err(|e| ConnectError::Control(e.to_string()))?;
        let answer = read_message::<v1::ControlMessage>(
            &mut recv,
            MAX_MESSAGE_BYTES,
            "surgnav.v1.ControlMessage",
        )
        .await;
        match answer {
            Ok(v1::ControlMessage {
                message: Some(Control::Welcome(welcome)),
            }) => Ok((connection, welcome, send, recv, clock)),
            Ok(v1::ControlMessage {
                message: Some(Control::Refused(refused)),
            }) => {
                connection.close(VarInt::from_u32(0), b"refused");
                Err(ConnectError::Refused {
                    reason: v1::RefusalReason::try_from(refused.reason)
                        .unwrap_or(v1::RefusalReason::Unspecified),
                    message: refused.message,
                })
            }
            Ok(_) => Err(ConnectError::Control(
                "the server's first message is neither Welcome nor Refused".to_owned(),
            )),
            Err(e) => Err(match connection.close_reason() {
                Some(reason) => ConnectError::Connection(reason),
                None => ConnectError::Control(e.to_string()),
            }),
        }
    };
    let (connection, welcome, send, recv, clock) =
        tokio::time::timeout(config.connect_timeout, handshake)
            .await
            .map_err(|_| ConnectError::Timeout(config.connect_timeout))??;
    Ok(Headset::start(
        connection, welcome, send, recv, clock, config,
    ))
}

impl Headset {
    fn start(
        connection: quinn::Connection,
        welcome: v1::Welcome,
        send: quinn::SendStream,
        recv: quinn::RecvStream,
        clock: HeadsetClock,
        config: &HeadsetConfig,
    ) -> Self {
        let (events_tx, events) = mpsc::channel(EVENT_QUEUE);
        let (latest_tx, latest) = watch::channel(None);
        let (control, control_rx) = mpsc::channel(16);
        let counters = Arc::new(Counters::default());
        let offset = Arc::new(Mutex::new(ClockOffsetEstimator::default()));
        let sink = Sink {
            events: events_tx,
            latest: Arc::new(latest_tx),
            counters: Arc::clone(&counters),
            clock,
        };
        let (goodbye_tx, goodbye_rx) = oneshot::channel();
        let tasks = vec![
            tokio::spawn(read_control(
                connection.clone(),
                recv,
                sink.clone(),
                goodbye_tx,
            )),
            tokio::spawn(write_control(send, control_rx)),
            tokio::spawn(read_datagrams(
                connection.clone(),
                sink.clone(),
                Arc::clone(&offset),
                goodbye_rx,
            )),
            tokio::spawn(read_streams(connection.clone(), sink)),
            tokio::spawn(probe_clock(
                connection.clone(),
                clock,
                config.clock_probe_interval,
            )),
        ];
        Self {
            connection,
            welcome,
            clock,
            in_flight: Arc::new(AtomicU32::new(0)),
            counters,
            offset,
            control,
            events,
            latest,
            tasks,
        }
    }

    pub fn welcome(&self) -> &v1::Welcome {
        &self.welcome
    }

    /// The clock capture times must be given in.
    pub fn clock(&self) -> HeadsetClock {
        self.clock
    }

    /// The QUIC connection (fault-injection tests, diagnostics).
    pub fn connection(&self) -> &quinn::Connection {
        &self.connection
    }

    /// Sends a frame on its own stream without waiting. Drops it instead
    /// when the server's frames-in-flight or size limit would be exceeded.
    pub fn send_frame(&self, frame: &v1::CameraFrame) -> FrameSend {
        let limits = self.welcome.limits.unwrap_or_default();
        let mut chunks = surgnav_proto::quic::camera_frame_chunks(frame);
        let bytes = chunks.iter().map(Bytes::len).sum::<usize>();
        if bytes > limits.max_frame_bytes as usize {
            self.counters.frames_dropped.fetch_add(1, Ordering::Relaxed);
            return FrameSend::TooLarge {
                bytes,
                limit: limits.max_frame_bytes,
            };
        }
        let max = limits.max_frames_in_flight.max(1);
        if self
            .in_flight
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| {
                (n < max).then_some(n + 1)
            })
            .is_err()
        {
            self.counters.frames_dropped.fetch_add(1, Ordering::Relaxed);
            return FrameSend::DroppedInFlight;
        }
        let connection = self.connection.clone();
        let in_flight = Arc::clone(&self.in_flight);
        let counters = Arc::clone(&self.counters);
        counters.frames_sent.fetch_add(1, Ordering::Relaxed);
        tokio::spawn(async move {
            let sent = async {
                let mut stream = connection.open_uni().await.ok()?;
                // Chunks, not a slice: QUIC keeps the pixels without copying them.
                stream.write_all_chunks(&mut chunks).await.ok()?;
                stream.finish().ok()?;
                // In flight until the server has all of it.
                stream.stopped().await.ok()?.is_none().then_some(())
            };
            if sent.await.is_none() {
                counters.frames_failed.fetch_add(1, Ordering::Relaxed);
            }
            in_flight.fetch_sub(1, Ordering::AcqRel);
        });
        FrameSend::Sent
    }

    /// Sends the head pose as a datagram (lost ones are superseded).
    pub fn send_head_pose(&self, pose: &HeadPose) -> Result<(), quinn::SendDatagramError> {
        let datagram = v1::Datagram {
            payload: Some(Payload::HeadPose(v1::HeadPose::from(pose))),
        };
        self.connection
            .send_datagram(Bytes::from(datagram.encode_to_vec()))
    }

    /// Queues a command; false if the control queue is full.
    pub fn send_command(&self, command: v1::HeadsetCommand) -> bool {
        self.control
            .try_send(v1::ControlMessage {
                message: Some(Control::Command(command)),
            })
            .is_ok()
    }

    /// The next event; `None` once the connection's tasks have ended.
    pub async fn next_event(&mut self) -> Option<HeadsetEvent> {
        self.events.recv().await
    }

    /// The newest update, for the renderer (never waits).
    pub fn latest(&self) -> watch::Receiver<Option<ReceivedUpdate>> {
        self.latest.clone()
    }

    pub fn clock_offset(&self) -> Option<OffsetEstimate> {
        self.offset
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .estimate()
    }

    pub fn counters(&self) -> ConnectionCounters {
        let c = &self.counters;
        ConnectionCounters {
            frames_sent: c.frames_sent.load(Ordering::Relaxed),
            frames_dropped: c.frames_dropped.load(Ordering::Relaxed),
            frames_failed: c.frames_failed.load(Ordering::Relaxed),
            updates: c.updates.load(Ordering::Relaxed),
            events_dropped: c.events_dropped.load(Ordering::Relaxed),
        }
    }

    /// Says goodbye and closes.
    pub async fn close(self, reason: &str) {
        let goodbye = v1::ControlMessage {
            message: Some(Control::Goodbye(v1::Goodbye {
                reason: reason.to_owned(),
            })),
        };
        if self.control.send(goodbye).await.is_ok() {
            // The server closes once it has read the Goodbye.
            let _ = tokio::time::timeout(Duration::from_secs(1), self.connection.closed()).await;
        }
        self.connection
            .close(VarInt::from_u32(0), reason.as_bytes());
    }
}

/// Where a connection's readers put what they receive.
#[derive(Clone)]
struct Sink {
    events: mpsc::Sender<HeadsetEvent>,
    latest: Arc<watch::Sender<Option<ReceivedUpdate>>>,
    counters: Arc<Counters>,
    clock: HeadsetClock,
}

impl Sink {
    fn event(&self, event: HeadsetEvent) {
        if self.events.try_send(event).is_err() {
            self.counters.events_dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    fn update(&self, wire: &v1::TrackingUpdate, via_stream: bool) {
        let received_ns = self.clock.now_ns();
        match TrackingUpdate::try_from(wire) {
            Ok(update) => {
                let received = ReceivedUpdate {
                    update,
                    timings: wire.timings.unwrap_or_default(),
                    received_ns,
                    via_stream,
                };
                self.counters.updates.fetch_add(1, Ordering::Relaxed);
                // Keep the newest: an update for an older frame arriving late
                // (datagrams reorder) does not replace a newer one.
                self.latest.send_if_modified(|latest| {
                    let newer = latest
                        .as_ref()
                        .is_none_or(|l| l.update.frame_sequence < received.update.frame_sequence);
                    if newer {
                        *latest = Some(received.clone());
                    }
                    newer
                });
                self.event(HeadsetEvent::Update(Box::new(received)));
            }
            Err(e) => self.event(HeadsetEvent::Error(v1::ErrorReport {
                message: format!("the server sent an invalid update: {e}"),
                frame_sequence: wire.frame_sequence,
            })),
        }
    }
}

fn close_description(connection: &quinn::Connection) -> String {
    match connection.close_reason() {
        Some(quinn::ConnectionError::ApplicationClosed(close)) => format!(
            "closed by the server: {}",
            String::from_utf8_lossy(&close.reason)
        ),
        Some(reason) => reason.to_string(),
        None => "control stream ended".to_owned(),
    }
}

async fn read_control(
    connection: quinn::Connection,
    mut recv: quinn::RecvStream,
    sink: Sink,
    goodbye_tx: oneshot::Sender<String>,
) {
    loop {
        let message = read_message::<v1::ControlMessage>(
            &mut recv,
            MAX_MESSAGE_BYTES,
            "surgnav.v1.ControlMessage",
        )
        .await;
        match message {
            Ok(v1::ControlMessage { message: Some(m) }) => match m {
                Control::Error(report) => sink.event(HeadsetEvent::Error(report)),
                Control::Result(result) => {
                    sink.event(HeadsetEvent::CommandResult(Box::new(result)))
                }
                Control::Scene(scene) => sink.event(HeadsetEvent::Scene(scene)),
                Control::Tracking(update) => sink.update(&update, true),
                Control::Notice(notice) => {
                    if let Some(v1::session_notice::Notice::VerificationFailed(v)) = &notice.notice
                    {
                        warn!(tool = %v.tool_id, landmark = %v.landmark_id, error_mm = v.error_mm,
                            tolerance_mm = v.tolerance_mm,
                            "the session's verification of a tool failed: do not trust its tip until it is calibrated again");
                    }
                    if let Some(v1::session_notice::Notice::ServerAlarms(a)) = &notice.notice {
                        for alarm in &a.alarms {
                            warn!("SERVER ALARM: {alarm}");
                        }
                    }
                    sink.event(HeadsetEvent::Notice(notice));
                }
                Control::Goodbye(goodbye) => {
                    sink.event(HeadsetEvent::Goodbye(goodbye.reason.clone()));
                    // The datagram reader takes the updates already here,
                    // then closes.
                    let _ = goodbye_tx.send(goodbye.reason);
                    return;
                }
                Control::Hello(_)
                | Control::Welcome(_)
                | Control::Refused(_)
                | Control::Command(_) => {
                    sink.event(HeadsetEvent::Error(v1::ErrorReport {
                        message: "unexpected control message from the server".to_owned(),
                        frame_sequence: 0,
                    }));
                }
            },
            Ok(v1::ControlMessage { message: None }) => {}
            Err(_) => {
                // Let the connection settle its close reason, if it is closing.
                let reason = tokio::time::timeout(Duration::from_millis(500), connection.closed())
                    .await
                    .map(|_| close_description(&connection))
                    .unwrap_or_else(|_| "control stream broken".to_owned());
                sink.event(HeadsetEvent::Closed(reason));
                return;
            }
        }
    }
}

async fn write_control(mut send: quinn::SendStream, mut queue: mpsc::Receiver<v1::ControlMessage>) {
    while let Some(message) = queue.recv().await {
        if write_message(&mut send, &message).await.is_err() {
            return;
        }
    }
    let _ = send.finish();
}

async fn read_datagrams(
    connection: quinn::Connection,
    sink: Sink,
    offset: Arc<Mutex<ClockOffsetEstimator>>,
    goodbye: oneshot::Receiver<String>,
) {
    tokio::pin!(goodbye);
    loop {
        let bytes = tokio::select! {
            bytes = connection.read_datagram() => match bytes {
                Ok(bytes) => bytes,
                Err(_) => return,
            },
            reason = &mut goodbye => {
                // Updates that arrived before the Goodbye still count.
                while let Ok(Ok(bytes)) =
                    tokio::time::timeout(Duration::ZERO, connection.read_datagram()).await
                {
                    handle_datagram(bytes, &sink, &offset);
                }
                connection.close(VarInt::from_u32(0), b"goodbye");
                if let Ok(reason) = reason {
                    sink.event(HeadsetEvent::Closed(format!("server said goodbye: {reason}")));
                }
                return;
            }
        };
        handle_datagram(bytes, &sink, &offset);
    }
}

fn handle_datagram(bytes: Bytes, sink: &Sink, offset: &Mutex<ClockOffsetEstimator>) {
    {
        let received_ns = sink.clock.now_ns();
        match v1::Datagram::decode(bytes) {
            Ok(v1::Datagram {
                payload: Some(Payload::Tracking(update)),
            }) => sink.update(&update, false),
            Ok(v1::Datagram {
                payload: Some(Payload::Pong(pong)),
            }) => {
                let probe = ClockProbe {
                    client_send_ns: pong.client_send_ns,
                    server_receive_ns: pong.server_receive_ns,
                    server_send_ns: pong.server_send_ns,
                    client_receive_ns: received_ns,
                };
                // An inconsistent probe is ignored; the next one counts.
                let _ = offset
                    .lock()
                    .unwrap_or_else(PoisonError::into_inner)
                    .add(probe);
            }
            _ => sink.event(HeadsetEvent::Error(v1::ErrorReport {
                message: "the server sent a datagram that is neither an update nor a pong"
                    .to_owned(),
                frame_sequence: 0,
            })),
        }
    }
}

async fn read_streams(connection: quinn::Connection, sink: Sink) {
    while let Ok(mut recv) = connection.accept_uni().await {
        let sink = sink.clone();
        tokio::spawn(async move {
            let Ok(bytes) = recv.read_to_end(MAX_MESSAGE_BYTES as usize).await else {
                return;
            };
            match v1::ControlMessage::decode(bytes.as_slice()) {
                Ok(v1::ControlMessage {
                    message: Some(Control::Tracking(update)),
                }) => sink.update(&update, true),
                _ => sink.event(HeadsetEvent::Error(v1::ErrorReport {
                    message: "the server sent a stream that is not a tracking update".to_owned(),
                    frame_sequence: 0,
                })),
            }
        });
    }
}

async fn probe_clock(connection: quinn::Connection, clock: HeadsetClock, interval: Duration) {
    let mut ticker = tokio::time::interval(interval);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    for id in 0u64.. {
        ticker.tick().await;
        let ping = v1::Datagram {
            payload: Some(Payload::Ping(v1::ClockPing {
                id,
                client_send_ns: clock.now_ns(),
            })),
        };
        if let Err(quinn::SendDatagramError::ConnectionLost(_)) =
            connection.send_datagram(Bytes::from(ping.encode_to_vec()))
        {
            return;
        }
    }
}

/// rustls with ring. ring has no post-quantum key exchange (hence rustls's
/// deprecation note); aws-lc-rs has, but needs cmake and a C toolchain the
/// deployment does not carry. Revisit when ring or rustls offers one.
#[allow(deprecated)] // see above: ring is a deliberate choice
fn crypto_provider() -> rustls::crypto::CryptoProvider {
    rustls::crypto::ring::default_provider()
}
