//! The QUIC headset endpoint: accepts headsets, admits them into sessions,
//! feeds each headset's newest frame to its own [`FrameProcessor`] and
//! returns the updates.
//!
//! Tasks (per connection, all ended when the connection ends):
//! - control reader: commands, Goodbye; malformed messages are reported;
//! - control writer: the only writer of the control stream, fed by a bounded
//!   queue (`try_send`: a headset that does not read loses messages, never
//!   blocks the server);
//! - frame acceptor: one reader task per frame stream (QUIC caps them at
//!   `max_frames_in_flight`), each with a size limit and a stall timeout;
//!   complete frames go into the headset's latest-wins slot;
//! - datagram reader: head poses, clock probes (answered at once);
//! - dispatcher: takes the newest frame, runs the processor on tokio's
//!   blocking pool, sends the update as a datagram (or, when too large, on a
//!   stream of its own).
//!
//! The first task to end decides why the connection closes; that reason is
//! logged once and given to the headset as the close reason.

use std::collections::{BTreeMap, HashMap};
use std::future::Future;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};

use bytes::Bytes;
use prost::Message;
use quinn::{ConnectionError, ReadError, ReadToEndError, VarInt};
use surgnav_core::camera::Intrinsics;
use surgnav_core::frame::{CameraFrame, HeadPose};
use surgnav_core::stream::admission::{Admission, PreHelloBudget, PreHelloLimits};
use surgnav_core::stream::capture_clock::CaptureClock;
use surgnav_core::stream::latest::{LatestSlot, Offer};
use surgnav_core::stream::limits::{LimitExceeded, StreamLimits};
use surgnav_core::stream::sessions::{ConnectionId, JoinError, Sessions};
use surgnav_core::stream::stats::{FrameTimes, HeadsetStats, Stage};
use surgnav_proto::clock::UnixClock;
use surgnav_proto::v1;
use surgnav_proto::v1::control_message::Message as Control;
use surgnav_proto::v1::datagram::Payload;
use tokio::sync::{Notify, Semaphore, broadcast, mpsc};
use tokio::task::JoinSet;
use tokio_util::sync::CancellationToken;
use tracing::{debug, error, info, warn};

use super::framing::{FramingError, read_message, write_message};
use super::processor::{CommandHandler, FrameProcessor, ProcessorFactory};
use crate::auth::DeviceToken;
use crate::credentials::Presented;

/// QUIC application close codes (the reason travels with them as text).
pub mod close_code {
    pub const NORMAL: u32 = 0;
    pub const REFUSED: u32 = 1;
    pub const PROTOCOL: u32 = 2;
    pub const REPLACED: u32 = 3;
    pub const SHUTTING_DOWN: u32 = 4;
    pub const INTERNAL: u32 = 5;
    /// Stream stop codes on frame streams.
    pub const FRAME_TOO_LARGE: u32 = 16;
    pub const FRAME_STALLED: u32 = 17;
}

/// Control messages queued for a headset before further ones are dropped.
const CONTROL_QUEUE: usize = 64;

/// Commands of one headset running at once (a wearer starts one step at a time; a few more
/// for a quick status or cancel while one runs).
const COMMANDS_IN_FLIGHT: usize = 8;
/// Stream events kept for a slow subscriber before it lags.
const EVENT_QUEUE: usize = 4096;

#[derive(Debug, Clone)]
pub struct StreamConfig {
    pub application_name: String,
    pub device_token: DeviceToken,
    pub limits: StreamLimits,
    /// The session headsets join when they name none.
    pub default_session: String,
    /// A connection must send its Hello within this.
    pub hello_timeout: Duration,
    /// Peers taken before their Hello (see `surgnav_core::stream::admission`).
    pub pre_hello: PreHelloLimits,
    /// A frame stream must complete within this of its first byte; a
    /// control write must complete within it (else the headset is not
    /// reading and is closed).
    pub frame_timeout: Duration,
    /// Graceful shutdown waits this long for frames in the pipeline.
    pub drain_timeout: Duration,
    /// How often per-headset statistics are logged.
    pub stats_interval: Duration,
    /// The device records (state directory): a device that joined a session in an earlier
    /// run of the server resumes there and its Welcome says `resumed`. `None`: joins are
    /// remembered for this run only.
    pub devices: Option<crate::devices::DeviceRegistry>,
    /// The clock receive and send times are stamped on, unless the processor factory has
    /// its own (`ProcessorFactory::clock`: the session hub's), which is then used.
    pub clock: UnixClock,
    /// Per-device credentials (state directory): a paired device must present its own token.
    /// `None`: every headset joins with the shared device token.
    pub credentials: Option<std::sync::Arc<crate::credentials::DeviceCredentials>>,
    /// Most device ids the server remembers for headsets on the shared token (each keeps a
    /// record, a file and statistics for the server's lifetime): a new id past it is refused,
    /// so that a peer holding the shared token cannot grow the server without bound by
    /// inventing ids. Paired devices (their own token) are not counted against it: the
    /// operator enrolled each.
    pub max_shared_token_devices: usize,
}

impl StreamConfig {
    pub fn new(application_name: impl Into<String>, device_token: DeviceToken) -> Self {
        Self {
            application_name: application_name.into(),
            device_token,
            limits: StreamLimits::DEFAULT,
            default_session: "default".to_owned(),
            // A Hello is one small message right after the handshake: seconds are plenty
            // even on a lossy link, and a silent peer gives its place back soon.
            hello_timeout: Duration::from_secs(3),
            pre_hello: PreHelloLimits::default(),
            frame_timeout: Duration::from_secs(2),
            drain_timeout: Duration::from_secs(3),
            stats_interval: Duration::from_secs(10),
            devices: None,
            clock: UnixClock::new(),
            credentials: None,
            // A busy lab's fleet, several times over.
            max_shared_token_devices: 256,
        }
    }
}

/// What happens on the endpoint, for observers (tests, the operator's
/// watch calls). Slow subscribers lag rather than slow the server.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StreamEvent {
    Joined {
        device_id: String,
        session_id: String,
        resumed: bool,
    },
    Refused {
        reason: v1::RefusalReason,
        message: String,
    },
    FrameQueued {
        device_id: String,
        sequence: u64,
    },
    FrameDropped {
        device_id: String,
        sequence: u64,
    },
    FrameRefused {
        device_id: String,
        message: String,
    },
    UpdateSent {
        device_id: String,
        sequence: u64,
    },
    DatagramMalformed {
        device_id: String,
    },
    Left {
        device_id: String,
        reason: String,
    },
}

/// One headset as the status call reports it.
#[derive(Debug, Clone)]
pub struct HeadsetStatus {
    pub device_id: String,
    pub kind: v1::DeviceKind,
    pub session_id: String,
    pub connected: bool,
    pub round_trip: Option<Duration>,
    pub stats: HeadsetStats,
}

struct Headset {
    kind: v1::DeviceKind,
    session_id: String,
    connection: Option<quinn::Connection>,
    stats: HeadsetStats,
}

struct State {
    sessions: Sessions,
    /// Kept after a headset leaves, so a reconnect resumes its counters.
    headsets: BTreeMap<String, Headset>,
}

struct Shared {
    config: StreamConfig,
    factory: Box<dyn ProcessorFactory>,
    commands: Option<Arc<dyn CommandHandler>>,
    state: Mutex<State>,
    events: broadcast::Sender<StreamEvent>,
    clock: UnixClock,
    /// Peers in their handshake or before their Hello.
    pre_hello: Mutex<PreHelloBudget>,
}

/// A peer's place in the pre-Hello budget, given back when it is admitted or gone.
struct PreHelloPlace {
    shared: Arc<Shared>,
    address: std::net::IpAddr,
}

impl Drop for PreHelloPlace {
    fn drop(&mut self) {
        self.shared
            .pre_hello
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .release(self.address);
    }
}

impl Shared {
    fn state(&self) -> MutexGuard<'_, State> {
        // A panic while holding the lock cannot leave the registry
        // half-updated in a way that matters more than losing the server.
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }

    fn emit(&self, event: StreamEvent) {
        // No subscriber is fine.
        let _ = self.events.send(event);
    }

    fn with_stats(&self, device_id: &str, f: impl FnOnce(&mut HeadsetStats)) {
        if let Some(headset) = self.state().headsets.get_mut(device_id) {
            f(&mut headset.stats);
        }
    }
}

/// The headset endpoint, before and while it runs.
pub struct StreamServer {
    shared: Arc<Shared>,
}

/// Status and events of a running [`StreamServer`], cheap to clone.
#[derive(Clone)]
pub struct StreamHandle {
    shared: Arc<Shared>,
}

impl StreamServer {
    pub fn new(mut config: StreamConfig, factory: impl ProcessorFactory) -> Self {
        if config.devices.is_none() {
            config.devices = factory.devices();
        }
        // A factory with a clock of its own (the session hub) stamps on the same one.
        let clock = factory.clock().unwrap_or(config.clock);
        let (events, _) = broadcast::channel(EVENT_QUEUE);
        let pre_hello = config.pre_hello;
        let mut sessions = Sessions::new(config.default_session.clone());
        if let Some(devices) = &config.devices {
            for (device_id, session_id) in devices.last_sessions() {
                sessions.remember(&device_id, &session_id);
            }
        }
        Self {
            shared: Arc::new(Shared {
                config,
                factory: Box::new(factory),
                commands: None,
                state: Mutex::new(State {
                    sessions,
                    headsets: BTreeMap::new(),
                }),
                events,
                clock,
                pre_hello: Mutex::new(PreHelloBudget::new(pre_hello)),
            }),
        }
    }

    /// Answers headset commands with `handler` (without one, each command
    /// is answered with an error saying so).
    pub fn with_commands(mut self, handler: Arc<dyn CommandHandler>) -> Self {
        if let Some(shared) = Arc::get_mut(&mut self.shared) {
            shared.commands = Some(handler);
        }
        self
    }

    pub fn handle(&self) -> StreamHandle {
        StreamHandle {
            shared: Arc::clone(&self.shared),
        }
    }

    /// Serves headsets on `endpoint` until `shutdown` resolves, then drains:
    /// no new connections or frames, frames in the pipeline answered,
    /// Goodbye sent, connections closed.
    pub async fn run(self, endpoint: quinn::Endpoint, shutdown: impl Future<Output = ()>) {
        let shared = self.shared;
        let stop = CancellationToken::new();
        let mut connections = JoinSet::new();
        // Connections being set up or served; beyond this, refused at the
        // QUIC layer before any TLS work.
        let cap = (shared.config.limits.max_headsets as usize)
            .saturating_add(shared.config.pre_hello.max_total);
        let mut ticker = tokio::time::interval(shared.config.stats_interval);
        ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        ticker.tick().await;
        tokio::pin!(shutdown);
        loop {
            tokio::select! {
                () = &mut shutdown => break,
                incoming = endpoint.accept() => match incoming {
                    Some(incoming) if connections.len() >= cap => {
                        warn!(remote = %incoming.remote_address(), cap, "too many connections: refused");
                        incoming.refuse();
                    }
                    Some(incoming) => {
                        let address = incoming.remote_address().ip();
                        let admission = shared
                            .pre_hello
                            .lock()
                            .unwrap_or_else(PoisonError::into_inner)
                            .admit(address, incoming.remote_address_validated());
                        match admission {
                            Admission::Admit => {
                                let place = PreHelloPlace { shared: Arc::clone(&shared), address };
                                connections.spawn(serve_connection(
                                    Arc::clone(&shared),
                                    incoming,
                                    place,
                                    stop.child_token(),
                                ));
                            }
                            Admission::Validate => {
                                debug!(%address, "under load: asking the peer to prove its address (Retry)");
                                if let Err(e) = incoming.retry() {
                                    e.into_incoming().refuse();
                                }
                            }
                            Admission::Refuse(why) => {
                                warn!(%address, "connection refused before its handshake: {why}");
                                incoming.refuse();
                            }
                        }
                    }
                    None => break,
                },
                Some(done) = connections.join_next() => {
                    if let Err(e) = done {
                        error!("a connection task failed: {e}");
                    }
                }
                _ = ticker.tick() => log_stats(&shared),
            }
        }
        info!(
            connections = connections.len(),
            "shutting down: draining headsets"
        );
        endpoint.set_server_config(None);
        stop.cancel();
        let drain = async {
            while let Some(done) = connections.join_next().await {
                if let Err(e) = done {
                    error!("a connection task failed: {e}");
                }
            }
        };
        // Each connection bounds its own drain; this is a safety net.
        let limit = shared.config.drain_timeout + shared.config.frame_timeout * 2;
        if tokio::time::timeout(limit, drain).await.is_err() {
            warn!("connections still open after {limit:?}: closing them");
            connections.abort_all();
        }
        endpoint.close(
            VarInt::from_u32(close_code::SHUTTING_DOWN),
            b"server shutting down",
        );
        let _ = tokio::time::timeout(Duration::from_secs(1), endpoint.wait_idle()).await;
        log_stats(&shared);
    }
}

impl StreamHandle {
    pub fn subscribe(&self) -> broadcast::Receiver<StreamEvent> {
        self.shared.events.subscribe()
    }

    /// Every headset the server has seen, connected or not.
    pub fn headsets(&self) -> Vec<HeadsetStatus> {
        self.shared
            .state()
            .headsets
            .iter()
            .map(|(device_id, h)| HeadsetStatus {
                device_id: device_id.clone(),
                kind: h.kind,
                session_id: h.session_id.clone(),
                connected: h.connection.is_some(),
                round_trip: h.connection.as_ref().map(quinn::Connection::rtt),
                stats: h.stats.clone(),
            })
            .collect()
    }

    /// Sessions with their devices.
    pub fn sessions(&self) -> Vec<(String, Vec<String>)> {
        self.shared
            .state()
            .sessions
            .sessions()
            .map(|s| (s.session_id.clone(), s.devices.keys().cloned().collect()))
            .collect()
    }

    pub fn application_name(&self) -> &str {
        &self.shared.config.application_name
    }
}

fn log_stats(shared: &Shared) {
    let state = shared.state();
    // Departed headsets were logged when they left.
    for (device_id, headset) in state
        .headsets
        .iter()
        .filter(|(_, h)| h.connection.is_some())
    {
        log_headset(device_id, headset, "headset statistics");
    }
}

fn log_headset(device_id: &str, headset: &Headset, what: &str) {
    let s = &headset.stats;
    let ms = |stage| {
        s.percentiles(stage)
            .map(|p| {
                format!(
                    "{:.1}/{:.1}/{:.1}",
                    p.p50_us as f64 / 1e3,
                    p.p95_us as f64 / 1e3,
                    p.p99_us as f64 / 1e3
                )
            })
            .unwrap_or_else(|| "-".to_owned())
    };
    info!(
        device = device_id,
        session = %headset.session_id,
        connected = headset.connection.is_some(),
        received = s.frames_received,
        processed = s.frames_processed,
        dropped = s.frames_dropped,
        refused = s.frames_refused,
        failed = s.frames_failed,
        datagrams = s.datagrams_received,
        malformed_datagrams = s.datagrams_malformed,
        queue_ms_p50_p95_p99 = %ms(Stage::Queue),
        pipeline_ms_p50_p95_p99 = %ms(Stage::Pipeline),
        server_ms_p50_p95_p99 = %ms(Stage::Server),
        "{what}"
    );
}

/// Why a headset's connection ended.
#[derive(Debug)]
enum End {
    ShuttingDown,
    Goodbye(String),
    Lost(ConnectionError),
    Protocol(String),
    Internal(String),
}

impl End {
    fn describe(&self) -> String {
        match self {
            End::ShuttingDown => "server shutting down".to_owned(),
            End::Goodbye(reason) => format!("headset said goodbye: {reason}"),
            End::Lost(e) => format!("connection lost: {e}"),
            End::Protocol(message) => format!("protocol error: {message}"),
            End::Internal(message) => format!("internal error: {message}"),
        }
    }
}

struct Admitted {
    device_id: String,
    connection_id: ConnectionId,
    session_id: String,
    cameras: HashMap<u32, Intrinsics>,
    send: quinn::SendStream,
    recv: quinn::RecvStream,
}

async fn serve_connection(
    shared: Arc<Shared>,
    incoming: quinn::Incoming,
    place: PreHelloPlace,
    stop: CancellationToken,
) {
    let remote = incoming.remote_address();
    let connection = match incoming.await {
        Ok(connection) => connection,
        Err(e) => {
            // A headset that does not accept our certificate (wrong pinned
            // fingerprint) ends up here, with its TLS alert.
            warn!(%remote, "QUIC handshake failed: {e}");
            return;
        }
    };
    let admitted = tokio::select! {
        admitted = tokio::time::timeout(shared.config.hello_timeout, admit(&shared, &connection)) => admitted,
        () = stop.cancelled() => {
            connection.close(VarInt::from_u32(close_code::SHUTTING_DOWN), b"server shutting down");
            return;
        }
    };
    // Admitted, refused or silent: the place before the Hello is free again.
    drop(place);
    match admitted {
        Ok(Some(admitted)) => serve_headset(shared, connection, admitted, stop).await,
        // Refused: already logged and closed.
        Ok(None) => {}
        Err(_) => {
            let message = format!("no Hello within {:?}", shared.config.hello_timeout);
            warn!(%remote, "{message}");
            connection.close(VarInt::from_u32(close_code::PROTOCOL), message.as_bytes());
        }
    }
}

/// Reads the Hello, admits the headset or refuses it with a reason.
async fn admit(shared: &Shared, connection: &quinn::Connection) -> Option<Admitted> {
    let remote = connection.remote_address();
    let (mut send, mut recv) = match connection.accept_bi().await {
        Ok(streams) => streams,
        Err(e) => {
            info!(%remote, "connection ended before its control stream: {e}");
            return None;
        }
    };
    let limit = shared.config.limits.max_control_message_bytes;
    let refusal = match read_message::<v1::ControlMessage>(
        &mut recv,
        limit,
        "surgnav.v1.ControlMessage",
    )
    .await
    {
        Ok(v1::ControlMessage {
            message: Some(Control::Hello(hello)),
        }) => match check_hello(shared, connection, &hello) {
            Ok((joined, cameras)) => {
                let welcome = v1::ControlMessage {
                    message: Some(Control::Welcome(v1::Welcome {
                        protocol_version: surgnav_proto::PROTOCOL_VERSION,
                        session_id: joined.0.clone(),
                        resumed: joined.2,
                        limits: Some(v1::Limits {
                            max_frame_bytes: shared.config.limits.max_frame_bytes,
                            max_frames_in_flight: shared.config.limits.max_frames_in_flight,
                            max_datagram_bytes: connection
                                .max_datagram_size()
                                .map_or(0, |n| u32::try_from(n).unwrap_or(u32::MAX)),
                        }),
                        application_name: shared.config.application_name.clone(),
                        server_time_ns: shared.clock.now_ns(),
                    })),
                };
                // Until now the peer could open no frame stream and send little: open them
                // before the Welcome, so its first frame finds them.
                open_windows(shared, connection);
                if let Err(e) = write_message(&mut send, &welcome).await {
                    info!(%remote, device = %hello.device_id, "headset left before its Welcome: {e}");
                    leave(
                        shared,
                        &hello.device_id,
                        joined.1,
                        "left before its Welcome",
                    );
                    return None;
                }
                info!(
                    %remote, device = %hello.device_id, session = %joined.0, resumed = joined.2,
                    "headset joined"
                );
                shared.emit(StreamEvent::Joined {
                    device_id: hello.device_id.clone(),
                    session_id: joined.0.clone(),
                    resumed: joined.2,
                });
                return Some(Admitted {
                    device_id: hello.device_id,
                    connection_id: joined.1,
                    session_id: joined.0,
                    cameras,
                    send,
                    recv,
                });
            }
            Err(refusal) => refusal,
        },
        Ok(_) => (
            v1::RefusalReason::BadHello,
            "the first control message must be a Hello".to_owned(),
        ),
        Err(e) => (
            v1::RefusalReason::BadHello,
            format!("reading the Hello: {e}"),
        ),
    };
    refuse(shared, connection, send, refusal).await;
    None
}

/// The frame streams and receive window of an admitted headset (see `tls::transport_config`
/// for what a peer gets before its Hello).
fn open_windows(shared: &Shared, connection: &quinn::Connection) {
    let limits = &shared.config.limits;
    let in_flight = u64::from(limits.max_frames_in_flight.max(1));
    let window = u64::from(limits.max_frame_bytes).saturating_mul(in_flight);
    connection.set_max_concurrent_uni_streams(VarInt::from_u64(in_flight).unwrap_or(VarInt::MAX));
    connection.set_receive_window(VarInt::from_u64(window).unwrap_or(VarInt::MAX));
}

type Refusal = (v1::RefusalReason, String);

/// Checks a Hello and joins its headset: ((session, connection, resumed),
/// cameras) or the refusal.
#[allow(clippy::type_complexity)] // used once, right above
fn check_hello(
    shared: &Shared,
    connection: &quinn::Connection,
    hello: &v1::Hello,
) -> Result<((String, ConnectionId, bool), HashMap<u32, Intrinsics>), Refusal> {
    if hello.protocol_version != surgnav_proto::PROTOCOL_VERSION {
        return Err((
            v1::RefusalReason::UnsupportedProtocolVersion,
            format!(
                "protocol version {} is not supported: this server speaks surgnav.v{}",
                hello.protocol_version,
                surgnav_proto::PROTOCOL_VERSION
            ),
        ));
    }
    if let Err(e) = surgnav_core::session::check_device_id(&hello.device_id) {
        return Err((
            v1::RefusalReason::BadHello,
            format!("surgnav.v1.Hello.device_id: {e}"),
        ));
    }
    let presented = match &shared.config.credentials {
        Some(credentials) => credentials
            .check(
                &hello.device_id,
                &hello.auth_token,
                &shared.config.device_token,
            )
            .map_err(|refusal| (v1::RefusalReason::BadToken, refusal.to_string()))?,
        None if shared.config.device_token.matches(&hello.auth_token) => Presented::Shared,
        None => {
            return Err((
                v1::RefusalReason::BadToken,
                "wrong or missing device token (the server keeps it in its state directory, device.token)"
                    .to_owned(),
            ));
        }
    };
    let mut cameras = HashMap::new();
    for (i, camera) in hello.cameras.iter().enumerate() {
        let field = format!("surgnav.v1.Hello.cameras[{i}].intrinsics");
        let intrinsics = camera
            .intrinsics
            .as_ref()
            .ok_or_else(|| (v1::RefusalReason::BadHello, format!("{field}: missing")))?;
        let intrinsics = Intrinsics::try_from(intrinsics)
            .map_err(|e| (v1::RefusalReason::BadHello, format!("{field}: {e}")))?;
        cameras.insert(camera.camera_id, intrinsics);
    }
    let kind = v1::DeviceKind::try_from(hello.kind).unwrap_or(v1::DeviceKind::Unspecified);
    let mut state = shared.state();
    // A second live connection claiming an id is the same device only when it proved it with
    // its own credential (a restarted app); on the shared token anyone could claim it.
    if presented == Presented::Shared {
        if let Some(live) = state
            .headsets
            .get(&hello.device_id)
            .and_then(|h| h.connection.as_ref())
            .filter(|c| c.close_reason().is_none())
        {
            return Err((
                v1::RefusalReason::DeviceIdInUse,
                format!(
                    "device id {:?} is connected already (from {}): give each headset its own --device-id, or pair it (surgnav-server pair --device-id ID) so that it may replace its own connection",
                    hello.device_id,
                    live.remote_address()
                ),
            ));
        }
    }
    if presented == Presented::Shared {
        let known_here = state.headsets.contains_key(&hello.device_id);
        let registry = shared.config.devices.as_ref();
        let known_before = registry.is_some_and(|d| d.get(&hello.device_id).is_some());
        let known = state
            .headsets
            .len()
            .max(registry.map_or(0, crate::devices::DeviceRegistry::len));
        if !known_here && !known_before && known >= shared.config.max_shared_token_devices {
            return Err((
                v1::RefusalReason::ServerFull,
                format!(
                    "the server knows {known} devices already, the most it takes on the shared device token; pair this headset (surgnav-server pair --device-id {}) so it joins with its own token",
                    hello.device_id
                ),
            ));
        }
    }
    let joined = state
        .sessions
        .join(&hello.device_id, &hello.session_id, &shared.config.limits)
        .map_err(|e| {
            let reason = match e {
                JoinError::EmptyDeviceId => v1::RefusalReason::BadHello,
                JoinError::UnknownSession { .. } => v1::RefusalReason::UnknownSession,
                JoinError::Limit(LimitExceeded::Headsets { .. }) => v1::RefusalReason::ServerFull,
                JoinError::Limit(_) => v1::RefusalReason::Unspecified,
            };
            (reason, e.to_string())
        })?;
    let headset = state
        .headsets
        .entry(hello.device_id.clone())
        .or_insert_with(|| Headset {
            kind,
            session_id: joined.session_id.clone(),
            connection: None,
            stats: HeadsetStats::default(),
        });
    headset.kind = kind;
    headset.session_id = joined.session_id.clone();
    let replaced = headset.connection.replace(connection.clone());
    drop(state);
    let known = shared
        .config
        .devices
        .as_ref()
        .is_some_and(|devices| devices.joined(&hello.device_id, &joined.session_id));
    if let Some(old) = replaced {
        info!(device = %hello.device_id, "a new connection of this device replaces its old one");
        old.close(
            VarInt::from_u32(close_code::REPLACED),
            b"replaced by a newer connection of this device",
        );
    }
    Ok((
        (
            joined.session_id,
            joined.connection,
            joined.resumed || known,
        ),
        cameras,
    ))
}

async fn refuse(
    shared: &Shared,
    connection: &quinn::Connection,
    mut send: quinn::SendStream,
    (reason, message): Refusal,
) {
    warn!(remote = %connection.remote_address(), ?reason, "headset refused: {message}");
    shared.emit(StreamEvent::Refused {
        reason,
        message: message.clone(),
    });
    let refused = v1::ControlMessage {
        message: Some(Control::Refused(v1::Refused {
            reason: reason.into(),
            message: message.clone(),
        })),
    };
    if write_message(&mut send, &refused).await.is_ok() && send.finish().is_ok() {
        // The headset closes once it has read the refusal; the close below
        // is for one that does not.
        let _ = tokio::time::timeout(Duration::from_secs(2), connection.closed()).await;
    }
    connection.close(VarInt::from_u32(close_code::REFUSED), message.as_bytes());
}

fn leave(shared: &Shared, device_id: &str, connection_id: ConnectionId, reason: &str) {
    let mut state = shared.state();
    if state.sessions.leave(device_id, connection_id) {
        if let Some(headset) = state.headsets.get_mut(device_id) {
            headset.connection = None;
            log_headset(device_id, headset, "headset left");
        }
    }
    drop(state);
    shared.emit(StreamEvent::Left {
        device_id: device_id.to_owned(),
        reason: reason.to_owned(),
    });
}

/// A frame waiting for the pipeline.
struct Pending {
    frame: CameraFrame,
    intrinsics: Intrinsics,
    received_ns: i64,
    received_at: Instant,
    receive_us: u64,
}

/// One connected headset's state shared by its tasks.
struct Link {
    shared: Arc<Shared>,
    device_id: String,
    session_id: String,
    connection: quinn::Connection,
    control: mpsc::Sender<v1::ControlMessage>,
    cameras: HashMap<u32, Intrinsics>,
    slot: Mutex<LatestSlot<Pending>>,
    wake: Notify,
    head_pose: Mutex<Option<HeadPose>>,
    /// This connection's time base, to refuse capture stamps that cannot be true.
    capture_clock: Mutex<CaptureClock>,
    /// Places for this headset's commands that have not been answered yet.
    commands_in_flight: Arc<Semaphore>,
    large_update_in_flight: AtomicBool,
    reported_malformed_datagram: AtomicBool,
}

impl Link {
    fn slot(&self) -> MutexGuard<'_, LatestSlot<Pending>> {
        self.slot.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Queues a control message; drops it (counted) if the headset is not
    /// reading its control stream.
    fn send_control(&self, message: Control) {
        if self
            .control
            .try_send(v1::ControlMessage {
                message: Some(message),
            })
            .is_err()
        {
            debug!(device = %self.device_id, "control queue full: message dropped");
            self.shared
                .with_stats(&self.device_id, |s| s.updates_lost += 1);
        }
    }

    fn report(&self, frame_sequence: u64, message: String) {
        self.send_control(Control::Error(v1::ErrorReport {
            message,
            frame_sequence,
        }));
    }

    fn refuse_frame(&self, frame_sequence: u64, message: String) {
        let mut first = false;
        self.shared.with_stats(&self.device_id, |s| {
            s.frames_refused += 1;
            first = s.frames_refused == 1;
        });
        if first {
            warn!(device = %self.device_id, "frame refused: {message} (further refusals are logged at debug level and counted)");
        } else {
            debug!(device = %self.device_id, "frame refused: {message}");
        }
        self.shared.emit(StreamEvent::FrameRefused {
            device_id: self.device_id.clone(),
            message: message.clone(),
        });
        self.report(frame_sequence, message);
    }
}

async fn serve_headset(
    shared: Arc<Shared>,
    connection: quinn::Connection,
    admitted: Admitted,
    stop: CancellationToken,
) {
    let Admitted {
        device_id,
        connection_id,
        session_id,
        cameras,
        send,
        recv,
    } = admitted;
    let (control, control_queue) = mpsc::channel(CONTROL_QUEUE);
    let finish_control = CancellationToken::new();
    let mut writer = tokio::spawn(write_control(
        send,
        control_queue,
        finish_control.clone(),
        shared.config.frame_timeout,
    ));
    let link = Arc::new(Link {
        shared: Arc::clone(&shared),
        device_id: device_id.clone(),
        session_id: session_id.clone(),
        connection: connection.clone(),
        control,
        cameras,
        slot: Mutex::new(LatestSlot::new()),
        wake: Notify::new(),
        head_pose: Mutex::new(None),
        capture_clock: Mutex::new(CaptureClock::new()),
        commands_in_flight: Arc::new(Semaphore::new(COMMANDS_IN_FLIGHT)),
        large_update_in_flight: AtomicBool::new(false),
        reported_malformed_datagram: AtomicBool::new(false),
    });
    let mut readers = JoinSet::new();
    readers.spawn(read_control(Arc::clone(&link), recv));
    readers.spawn(accept_frames(Arc::clone(&link)));
    readers.spawn(read_datagrams(Arc::clone(&link)));
    if let Some(handler) = shared.commands.as_ref() {
        // Subscribed before the standing state is sent: a change between the two reaches the
        // headset after it (each notice carries its whole state, so a repeat is harmless).
        let notices = handler.notices(&session_id);
        for notice in handler.standing_notices(&session_id) {
            link.send_control(Control::Notice((&notice).into()));
        }
        if let Some(notices) = notices {
            readers.spawn(forward_notices(Arc::clone(&link), notices));
        }
    }
    let processor = shared.factory.create_in_session(&device_id, &session_id);
    let draining = CancellationToken::new();
    let mut dispatcher = tokio::spawn(dispatch(Arc::clone(&link), processor, draining.clone()));
    // A finished JoinHandle must not be polled again: remember which ended.
    let mut dispatcher_done = false;
    let mut writer_done = false;
    let end = tokio::select! {
        Some(done) = readers.join_next() => done.unwrap_or_else(|e| End::Internal(e.to_string())),
        done = &mut dispatcher => {
            dispatcher_done = true;
            done.unwrap_or_else(|e| End::Internal(e.to_string()))
        }
        done = &mut writer => {
            writer_done = true;
            match done {
                Ok(Ok(())) => End::Internal("control writer ended".to_owned()),
                Ok(Err(message)) => End::Protocol(message),
                Err(e) => End::Internal(e.to_string()),
            }
        }
        () = stop.cancelled() => End::ShuttingDown,
        e = connection.closed() => End::Lost(e),
    };
    // No more input from this headset.
    readers.abort_all();
    if matches!(end, End::ShuttingDown) && !dispatcher_done {
        // Drain: answer the frame in the pipeline, then say goodbye.
        draining.cancel();
        if tokio::time::timeout(shared.config.drain_timeout, &mut dispatcher)
            .await
            .is_err()
        {
            warn!(device = %device_id, "pipeline still busy after {:?}: not waiting", shared.config.drain_timeout);
        }
        link.send_control(Control::Goodbye(v1::Goodbye {
            reason: "server shutting down".to_owned(),
        }));
    }
    dispatcher.abort();
    finish_control.cancel();
    if !writer_done {
        let _ = tokio::time::timeout(shared.config.frame_timeout, &mut writer).await;
        writer.abort();
    }
    let reason = end.describe();
    match &end {
        End::Lost(_) => {}
        End::ShuttingDown => {
            // The headset closes when it reads the Goodbye; wait for it so
            // the last update and the Goodbye are delivered.
            let _ = tokio::time::timeout(Duration::from_secs(1), connection.closed()).await;
            connection.close(
                VarInt::from_u32(close_code::SHUTTING_DOWN),
                reason.as_bytes(),
            );
        }
        End::Goodbye(_) => connection.close(VarInt::from_u32(close_code::NORMAL), b"goodbye"),
        End::Protocol(_) => {
            connection.close(VarInt::from_u32(close_code::PROTOCOL), reason.as_bytes());
        }
        End::Internal(_) => {
            error!(device = %device_id, session = %session_id, "{reason}");
            connection.close(VarInt::from_u32(close_code::INTERNAL), reason.as_bytes());
        }
    }
    info!(device = %device_id, session = %session_id, "connection closed: {reason}");
    leave(&shared, &device_id, connection_id, &reason);
}

/// Gives the headset every notice of its session, on its control stream. Never ends the
/// connection: a session without notices any more leaves the headset connected.
async fn forward_notices(
    link: Arc<Link>,
    mut notices: tokio::sync::broadcast::Receiver<surgnav_core::session::SessionNotice>,
) -> End {
    use tokio::sync::broadcast::error::RecvError;
    loop {
        match notices.recv().await {
            Ok(notice) => link.send_control(Control::Notice((&notice).into())),
            Err(RecvError::Lagged(missed)) => {
                warn!(device = %link.device_id, missed, "headset missed session notices: its control queue was full");
            }
            Err(RecvError::Closed) => return std::future::pending().await,
        }
    }
}

/// The control stream's only writer. Returns an error when the headset does
/// not take a message within the frame timeout (it is not reading).
async fn write_control(
    mut send: quinn::SendStream,
    mut queue: mpsc::Receiver<v1::ControlMessage>,
    finish: CancellationToken,
    timeout: Duration,
) -> Result<(), String> {
    loop {
        tokio::select! {
            biased;
            message = queue.recv() => match message {
                Some(message) => write_timed(&mut send, &message, timeout).await?,
                None => break,
            },
            () = finish.cancelled() => {
                while let Ok(message) = queue.try_recv() {
                    write_timed(&mut send, &message, timeout).await?;
                }
                break;
            }
        }
    }
    let _ = send.finish();
    Ok(())
}

async fn write_timed(
    send: &mut quinn::SendStream,
    message: &v1::ControlMessage,
    timeout: Duration,
) -> Result<(), String> {
    match tokio::time::timeout(timeout, write_message(send, message)).await {
        Ok(Ok(())) => Ok(()),
        Ok(Err(e)) => Err(format!("control stream: {e}")),
        Err(_) => Err(format!(
            "the headset has not read its control stream for {timeout:?}"
        )),
    }
}

async fn read_control(link: Arc<Link>, mut recv: quinn::RecvStream) -> End {
    let limit = link.shared.config.limits.max_control_message_bytes;
    loop {
        match read_message::<v1::ControlMessage>(&mut recv, limit, "surgnav.v1.ControlMessage").await {
            Ok(v1::ControlMessage {
                message: Some(Control::Command(command)),
            }) => match &link.shared.commands {
                Some(handler) => {
                    // A capture takes seconds: answer from its own task, a bounded number of
                    // them per headset (a headset cannot make the server hold unbounded work).
                    let Ok(permit) = Arc::clone(&link.commands_in_flight).try_acquire_owned()
                    else {
                        link.send_control(Control::Result(v1::CommandResult {
                            command_id: command.command_id,
                            outcome: Some(v1::command_result::Outcome::Error(format!(
                                "{COMMANDS_IN_FLIGHT} commands of this headset are still running: wait for an answer before sending more"
                            ))),
                        }));
                        continue;
                    };
                    let answer = handler.handle(&link.device_id, &link.session_id, command);
                    let link = Arc::clone(&link);
                    tokio::spawn(async move {
                        let result = answer.await;
                        drop(permit);
                        link.send_control(Control::Result(result));
                    });
                }
                None => link.send_control(Control::Result(v1::CommandResult {
                    command_id: command.command_id,
                    outcome: Some(v1::command_result::Outcome::Error(
                        "this server takes no headset commands".to_owned(),
                    )),
                })),
            },
            Ok(v1::ControlMessage {
                message: Some(Control::Goodbye(goodbye)),
            }) => return End::Goodbye(goodbye.reason),
            Ok(_) => link.report(
                0,
                "unexpected control message: a headset sends only commands and Goodbye after its Hello"
                    .to_owned(),
            ),
            // Framing intact: report and go on.
            Err(e @ FramingError::Decode { .. }) => {
                warn!(device = %link.device_id, "{e}");
                link.report(0, e.to_string());
            }
            Err(FramingError::Closed) => return End::Goodbye("control stream finished".to_owned()),
            Err(FramingError::Read(quinn::ReadExactError::ReadError(ReadError::ConnectionLost(
                e,
            )))) => return End::Lost(e),
            // Framing lost (bad length, over the limit, reset): cannot go on.
            Err(e) => {
                link.report(0, e.to_string());
                return End::Protocol(format!("control stream: {e}"));
            }
        }
    }
}

async fn accept_frames(link: Arc<Link>) -> End {
    let mut readers = JoinSet::new();
    loop {
        tokio::select! {
            stream = link.connection.accept_uni() => match stream {
                Ok(recv) => {
                    readers.spawn(read_frame(Arc::clone(&link), recv));
                }
                Err(e) => return End::Lost(e),
            },
            Some(_) = readers.join_next() => {}
        }
    }
}

/// A stream's bytes to its end, at most `limit`: the chunks QUIC received,
/// in order, joined once (a stream of one chunk is taken as it is). quinn's
/// `read_to_end` zero-fills a buffer of the whole length first; for a raw
/// 1280x720 frame that was a quarter of the server's copying.
async fn read_stream_bytes(
    recv: &mut quinn::RecvStream,
    limit: usize,
) -> Result<Bytes, ReadToEndError> {
    let mut chunks = Vec::new();
    let mut total = 0usize;
    while let Some(chunk) = recv
        .read_chunk(usize::MAX, true)
        .await
        .map_err(ReadToEndError::Read)?
    {
        total += chunk.bytes.len();
        if total > limit {
            return Err(ReadToEndError::TooLong);
        }
        chunks.push(chunk.bytes);
    }
    Ok(match chunks.len() {
        0 => Bytes::new(),
        1 => chunks.swap_remove(0),
        _ => {
            let mut joined = bytes::BytesMut::with_capacity(total);
            for chunk in &chunks {
                joined.extend_from_slice(chunk);
            }
            joined.freeze()
        }
    })
}

async fn read_frame(link: Arc<Link>, mut recv: quinn::RecvStream) {
    let config = &link.shared.config;
    let limit = config.limits.max_frame_bytes;
    let started = Instant::now();
    let bytes = match tokio::time::timeout(
        config.frame_timeout,
        read_stream_bytes(&mut recv, limit as usize),
    )
    .await
    {
        Ok(Ok(bytes)) => bytes,
        Ok(Err(ReadToEndError::TooLong)) => {
            let _ = recv.stop(VarInt::from_u32(close_code::FRAME_TOO_LARGE));
            return link.refuse_frame(0, LimitExceeded::FrameBytes { limit }.to_string());
        }
        Ok(Err(ReadToEndError::Read(ReadError::ConnectionLost(_)))) => return,
        Ok(Err(ReadToEndError::Read(ReadError::Reset(code)))) => {
            return link.refuse_frame(
                0,
                format!("frame stream reset by the headset (code {code}) before it was complete"),
            );
        }
        Ok(Err(e)) => return link.refuse_frame(0, format!("frame stream: {e}")),
        Err(_) => {
            let _ = recv.stop(VarInt::from_u32(close_code::FRAME_STALLED));
            return link.refuse_frame(
                0,
                format!(
                    "frame stream incomplete {:?} after it opened: stopped",
                    config.frame_timeout
                ),
            );
        }
    };
    let received_ns = link.shared.clock.now_ns();
    let received_at = Instant::now();
    let receive_us = micros(received_at - started);
    let wire = match v1::CameraFrame::decode(bytes) {
        Ok(wire) => wire,
        Err(e) => return link.refuse_frame(0, format!("malformed surgnav.v1.CameraFrame: {e}")),
    };
    let sequence = wire.sequence;
    let frame = match CameraFrame::try_from(wire) {
        Ok(frame) => frame,
        Err(e) => return link.refuse_frame(sequence, format!("frame {sequence}: {e}")),
    };
    // Before the pose stream sees it: one false stamp would refuse every true one after it.
    let stamped = link
        .capture_clock
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .check(frame.capture_time_ns, received_ns);
    if let Err(e) = stamped {
        warn!(device = %link.device_id, "frame {sequence}: {e}");
        return link.refuse_frame(sequence, format!("frame {sequence}: {e}"));
    }
    // Every frame's stamped pose, dropped or not, feeds the device's pose stream.
    link.shared.factory.frame_received(&link.device_id, &frame);
    // The camera's announced intrinsics; a frame's own (`intrinsics_override`) are applied as
    // a change from them by the processor (within a bound), or stand alone for a camera the
    // Hello did not announce.
    let intrinsics = match link
        .cameras
        .get(&frame.camera_id)
        .copied()
        .or(frame.intrinsics_override)
    {
        Some(intrinsics) => intrinsics,
        None => {
            let mut announced: Vec<_> = link.cameras.keys().copied().collect();
            announced.sort_unstable();
            return link.refuse_frame(
                sequence,
                format!(
                    "frame {sequence}: camera_id {} was not announced in the Hello (announced: {announced:?}) and the frame has no intrinsics_override",
                    frame.camera_id
                ),
            );
        }
    };
    let offer = link.slot().offer(
        sequence,
        Pending {
            frame,
            intrinsics,
            received_ns,
            received_at,
            receive_us,
        },
    );
    let dropped = match offer {
        Offer::Queued => None,
        Offer::Replaced { dropped_sequence } => Some(dropped_sequence),
        Offer::Stale { .. } => Some(sequence),
    };
    link.shared.with_stats(&link.device_id, |s| {
        s.frames_received += 1;
        s.frames_dropped += u64::from(dropped.is_some());
    });
    if !matches!(offer, Offer::Stale { .. }) {
        link.shared.emit(StreamEvent::FrameQueued {
            device_id: link.device_id.clone(),
            sequence,
        });
    }
    if let Some(sequence) = dropped {
        link.shared.emit(StreamEvent::FrameDropped {
            device_id: link.device_id.clone(),
            sequence,
        });
    }
    link.wake.notify_one();
}

async fn read_datagrams(link: Arc<Link>) -> End {
    loop {
        let bytes = match link.connection.read_datagram().await {
            Ok(bytes) => bytes,
            Err(e) => return End::Lost(e),
        };
        let received_ns = link.shared.clock.now_ns();
        let problem = match v1::Datagram::decode(bytes) {
            Ok(v1::Datagram {
                payload: Some(Payload::Ping(ping)),
            }) => {
                let pong = v1::Datagram {
                    payload: Some(Payload::Pong(v1::ClockPong {
                        id: ping.id,
                        client_send_ns: ping.client_send_ns,
                        server_receive_ns: received_ns,
                        server_send_ns: link.shared.clock.now_ns(),
                    })),
                };
                // A full send buffer drops the pong; the next ping retries.
                let _ = link
                    .connection
                    .send_datagram(Bytes::from(pong.encode_to_vec()));
                None
            }
            Ok(v1::Datagram {
                payload: Some(Payload::HeadPose(pose)),
            }) => match HeadPose::try_from(&pose) {
                Ok(pose) => {
                    link.shared
                        .factory
                        .head_pose_received(&link.device_id, &pose);
                    // Kept for the pipeline's motion prediction (not used yet).
                    *link
                        .head_pose
                        .lock()
                        .unwrap_or_else(PoisonError::into_inner) = Some(pose);
                    None
                }
                Err(e) => Some(e.to_string()),
            },
            Ok(_) => {
                Some("a headset sends only head poses and clock pings as datagrams".to_owned())
            }
            Err(e) => Some(format!("malformed surgnav.v1.Datagram: {e}")),
        };
        let malformed = problem.is_some();
        link.shared.with_stats(&link.device_id, |s| {
            s.datagrams_received += 1;
            s.datagrams_malformed += u64::from(malformed);
        });
        if let Some(problem) = problem {
            link.shared.emit(StreamEvent::DatagramMalformed {
                device_id: link.device_id.clone(),
            });
            // Reported once per connection; the rest are counted.
            if !link
                .reported_malformed_datagram
                .swap(true, Ordering::Relaxed)
            {
                warn!(device = %link.device_id, "{problem} (further bad datagrams are counted)");
                link.report(
                    0,
                    format!("{problem} (further bad datagrams are counted, not reported)"),
                );
            }
        }
    }
}

/// Runs the newest frame through the pipeline, one at a time. When
/// `draining`, finishes the frame in progress and stops.
async fn dispatch(
    link: Arc<Link>,
    mut processor: Box<dyn FrameProcessor>,
    draining: CancellationToken,
) -> End {
    loop {
        let taken = loop {
            if draining.is_cancelled() {
                return End::ShuttingDown;
            }
            if let Some(taken) = link.slot().take() {
                break taken;
            }
            tokio::select! {
                () = link.wake.notified() => {}
                () = draining.cancelled() => return End::ShuttingDown,
            }
        };
        let sequence = taken.sequence;
        let Pending {
            frame,
            intrinsics,
            received_ns,
            received_at,
            receive_us,
        } = taken.item;
        let capture_time_ns = frame.capture_time_ns;
        let started = Instant::now();
        let job = tokio::task::spawn_blocking(move || {
            let result = processor.process(frame, &intrinsics);
            (processor, result)
        });
        let result = match job.await {
            Ok((returned, result)) => {
                processor = returned;
                result
            }
            Err(e) => {
                return End::Internal(format!(
                    "the frame pipeline failed on frame {sequence}: {e}"
                ));
            }
        };
        let finished = Instant::now();
        let update = match result {
            Ok(update) => update,
            Err(e) => {
                link.shared
                    .with_stats(&link.device_id, |s| s.frames_failed += 1);
                debug!(device = %link.device_id, "{e}");
                link.report(sequence, e.to_string());
                continue;
            }
        };
        let pipeline_us = micros(finished - started);
        let mut wire = v1::TrackingUpdate::from(&update);
        // The update answers this frame, whatever the processor wrote.
        wire.frame_sequence = sequence;
        wire.capture_time_ns = capture_time_ns;
        wire.frames_dropped = taken.dropped_before;
        wire.server_receive_ns = received_ns;
        let timings = wire.timings.get_or_insert_with(Default::default);
        if timings.total_us == 0 {
            timings.total_us = pipeline_us;
        }
        timings.receive_us = receive_us;
        timings.queue_us = micros(started - received_at);
        let reply_us = micros(finished.elapsed());
        timings.reply_us = reply_us;
        wire.server_send_ns = link.shared.clock.now_ns();
        let times = FrameTimes {
            receive_us,
            queue_us: micros(started - received_at),
            pipeline_us,
            reply_us,
        };
        let sent = if draining.is_cancelled() {
            // The last update before the Goodbye goes on the control stream,
            // so it cannot arrive after the Goodbye (a datagram could).
            link.send_control(Control::Tracking(wire));
            true
        } else {
            send_update(&link, wire)
        };
        link.shared.with_stats(&link.device_id, |s| {
            s.record(times);
            s.updates_lost += u64::from(!sent);
        });
        link.shared.emit(StreamEvent::UpdateSent {
            device_id: link.device_id.clone(),
            sequence,
        });
    }
}

/// Sends an update as a datagram, or on a stream of its own when larger
/// than the connection's datagram limit. Never waits: a stream send runs in
/// its own task, one at a time; an update that finds one still in flight is
/// lost (the next update supersedes it). Returns whether it was handed over.
fn send_update(link: &Arc<Link>, update: v1::TrackingUpdate) -> bool {
    let datagram = v1::Datagram {
        payload: Some(Payload::Tracking(update)),
    };
    let fits = link
        .connection
        .max_datagram_size()
        .is_some_and(|max| datagram.encoded_len() <= max);
    if fits {
        return link
            .connection
            .send_datagram(Bytes::from(datagram.encode_to_vec()))
            .is_ok();
    }
    let Some(Payload::Tracking(update)) = datagram.payload else {
        return false;
    };
    if link.large_update_in_flight.swap(true, Ordering::AcqRel) {
        return false;
    }
    let bytes = v1::ControlMessage {
        message: Some(Control::Tracking(update)),
    }
    .encode_to_vec();
    let link = Arc::clone(link);
    tokio::spawn(async move {
        let timeout = link.shared.config.frame_timeout;
        let send = async {
            let mut stream = link
                .connection
                .open_uni()
                .await
                .map_err(|e| e.to_string())?;
            stream.write_all(&bytes).await.map_err(|e| e.to_string())?;
            stream.finish().map_err(|e| e.to_string())
        };
        match tokio::time::timeout(timeout, send).await {
            Ok(Ok(())) => {}
            Ok(Err(e)) => debug!(device = %link.device_id, "large update lost: {e}"),
            Err(_) => debug!(device = %link.device_id, "large update not taken within {timeout:?}"),
        }
        link.large_update_in_flight.store(false, Ordering::Release);
    });
    true
}

fn micros(duration: Duration) -> u64 {
    u64::try_from(duration.as_micros()).unwrap_or(u64::MAX)
}
