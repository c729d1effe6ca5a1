//! The headset's streaming loop: capture at a fixed rate on a thread of its
//! own, send each frame as it comes (dropping, never queueing, when the
//! server is behind or unreachable), record every update's end-to-end
//! latency, and reconnect, resuming the same session, when the connection
//! drops. A [`StreamObserver`] sees every frame captured, every update received and the
//! connection's state as they happen (the display side of the headset app).

use std::future::Future;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use surgnav_core::stream::stats::{LatencyHistogram, Percentiles};
use surgnav_proto::v1;
use tokio::sync::mpsc;
use tracing::{info, warn};

use crate::client::{
    ConnectError, FrameSend, HeadsetClock, HeadsetConfig, HeadsetEvent, ReceivedUpdate, connect,
};
use crate::encode::{Encoding, FrameEncoder};
use crate::source::{CameraSource, CameraSpec, CapturedFrame};

/// Where the streaming loop stands with the server.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ConnectionState {
    /// Joining (first attempt, or again after `attempt − 1` failures).
    Connecting {
        /// Attempts so far, this one included.
        attempt: u32,
    },
    /// Joined a session.
    Connected {
        /// The session joined.
        session_id: String,
        /// The server resumed this device's session.
        resumed: bool,
    },
    /// The connection dropped; the loop is reconnecting.
    Disconnected {
        /// Why it dropped.
        reason: String,
    },
    /// The server refused this headset for good (token, fingerprint, version, session).
    Refused {
        /// What the refusal said.
        reason: String,
    },
    /// The loop has stopped (source ended or shutdown).
    Stopped,
}

/// Told what the streaming loop does, as it does it: frames on the capture thread, updates and
/// connection changes on the network task. Implementations must return at once (store into a
/// latest-value cell); the default methods do nothing.
pub trait StreamObserver: Send + Sync {
    /// A frame was captured and is about to be encoded and sent as `sequence`.
    fn frame_captured(&self, _sequence: u64, _frame: &CapturedFrame) {}
    /// An update arrived.
    fn update_received(&self, _update: &ReceivedUpdate) {}
    /// The connection changed.
    fn connection(&self, _state: ConnectionState) {}
    /// The session told every headset something (a tool's verification failed or passed).
    fn notice(&self, _notice: &surgnav_core::session::SessionNotice) {}
}

/// Observes nothing.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoObserver;

impl StreamObserver for NoObserver {}

#[derive(Debug, Clone, Copy)]
pub struct StreamOptions {
    pub fps: f64,
    pub encoding: Encoding,
    /// Stop after this many frames captured.
    pub max_frames: Option<u64>,
    /// After the source ends (or `max_frames`), wait this long for the last
    /// updates.
    pub linger: Duration,
}

/// What a streaming run did.
#[derive(Debug, Clone, Default)]
pub struct StreamReport {
    pub frames_captured: u64,
    pub frames_sent: u64,
    /// Dropped on the headset: server behind (in flight), disconnected, or
    /// capture faster than sending.
    pub frames_dropped: u64,
    pub updates: u64,
    /// Frames the server reported dropping (latest wins).
    pub frames_dropped_by_server: u64,
    pub bytes_sent: u64,
    pub reconnects: u64,
    pub resumed: bool,
    // The latencies below are over the whole run, in fixed memory (`LatencyHistogram`), so a
    // headset streaming for hours keeps no growing list of samples.
    /// Capture to update received.
    pub end_to_end: Option<Percentiles>,
    /// Server time per frame (queue + pipeline + reply), as reported.
    pub server: Option<Percentiles>,
    /// Capture to the frame handed to QUIC (encoding included).
    pub capture_to_send: Option<Percentiles>,
    /// Frame handed to QUIC to update received, less the server's time
    /// (queue + pipeline + reply): both directions on the network, and the
    /// server receiving the frame's bytes.
    pub network: Option<Percentiles>,
    /// End-to-end less the pipeline (decode, detect, pose, track): what
    /// the protocol costs.
    pub overhead: Option<Percentiles>,
    pub duration: Duration,
    pub clock_uncertainty_ns: Option<i64>,
}

pub fn camera_description(camera: &CameraSpec) -> v1::CameraDescription {
    v1::CameraDescription {
        camera_id: camera.camera_id,
        name: camera.name.clone(),
        intrinsics: Some((&camera.intrinsics).into()),
    }
}

/// Streams `source` to the server until it ends, `max_frames` are captured
/// or `shutdown` resolves. Gives up only on a permanent refusal (wrong
/// token, fingerprint, protocol version or session).
pub async fn stream(
    endpoint: &quinn::Endpoint,
    config: HeadsetConfig,
    source: Box<dyn CameraSource>,
    options: StreamOptions,
    shutdown: impl Future<Output = ()>,
) -> Result<StreamReport, ConnectError> {
    stream_observed(
        endpoint,
        config,
        source,
        options,
        Arc::new(NoObserver),
        shutdown,
    )
    .await
}

/// [`stream`], telling `observer` every frame, update and connection change.
pub async fn stream_observed(
    endpoint: &quinn::Endpoint,
    mut config: HeadsetConfig,
    source: Box<dyn CameraSource>,
    options: StreamOptions,
    observer: Arc<dyn StreamObserver>,
    shutdown: impl Future<Output = ()>,
) -> Result<StreamReport, ConnectError> {
    let result = stream_inner(endpoint, &mut config, source, options, &observer, shutdown).await;
    match &result {
        Ok(_) => observer.connection(ConnectionState::Stopped),
        Err(e) => observer.connection(ConnectionState::Refused {
            reason: e.to_string(),
        }),
    }
    result
}

async fn stream_inner(
    endpoint: &quinn::Endpoint,
    config: &mut HeadsetConfig,
    source: Box<dyn CameraSource>,
    options: StreamOptions,
    observer: &Arc<dyn StreamObserver>,
    shutdown: impl Future<Output = ()>,
) -> Result<StreamReport, ConnectError> {
    let camera = source.camera().clone();
    if config.cameras.is_empty() {
        config.cameras.push(camera_description(&camera));
    }
    let clock = config.clock;
    let dropped_at_capture = Arc::new(AtomicU64::new(0));
    let (frames_tx, mut frames) = mpsc::channel::<v1::CameraFrame>(1);
    let capture = std::thread::spawn({
        let dropped = Arc::clone(&dropped_at_capture);
        let observer = Arc::clone(observer);
        move || {
            capture_loop(
                source,
                camera.camera_id,
                options,
                clock,
                &frames_tx,
                &dropped,
                observer.as_ref(),
            )
        }
    });
    let started = Instant::now();
    let mut report = StreamReport::default();
    let mut end_to_end = LatencyHistogram::new();
    let mut server = LatencyHistogram::new();
    let mut capture_to_send = LatencyHistogram::new();
    let mut network = LatencyHistogram::new();
    let mut overhead = LatencyHistogram::new();
    // (sequence, headset clock when handed to QUIC) of recent frames.
    let mut sent_at: std::collections::VecDeque<(u64, i64)> = std::collections::VecDeque::new();
    let us = |ns: i64| u64::try_from(ns / 1000).unwrap_or(0);
    let mut backoff = Duration::from_millis(50);
    let mut source_done = false;
    let mut attempt = 0u32;
    tokio::pin!(shutdown);
    'connections: loop {
        attempt += 1;
        observer.connection(ConnectionState::Connecting { attempt });
        let connected = tokio::select! {
            connected = connect(endpoint, config) => connected,
            () = &mut shutdown => break 'connections,
        };
        let mut headset = match connected {
            Ok(headset) => headset,
            Err(e) if e.is_permanent() => return Err(e),
            Err(e) => {
                warn!("cannot join the server, retrying in {backoff:?}: {e}");
                tokio::select! {
                    () = tokio::time::sleep(backoff) => {}
                    () = &mut shutdown => break 'connections,
                }
                backoff = (backoff * 2).min(Duration::from_secs(2));
                continue;
            }
        };
        backoff = Duration::from_millis(50);
        attempt = 0;
        let welcome = headset.welcome().clone();
        info!(session = %welcome.session_id, resumed = welcome.resumed, "joined");
        observer.connection(ConnectionState::Connected {
            session_id: welcome.session_id.clone(),
            resumed: welcome.resumed,
        });
        report.resumed |= welcome.resumed;
        // Reconnect into the same session.
        config.session_id = welcome.session_id.clone();
        let linger = tokio::time::sleep(Duration::MAX);
        tokio::pin!(linger);
        loop {
            tokio::select! {
                frame = frames.recv(), if !source_done => match frame {
                    Some(frame) => {
                        let bytes = frame.data.len() as u64;
                        match headset.send_frame(&frame) {
                            FrameSend::Sent => {
                                let now_ns = clock.now_ns();
                                capture_to_send.record(us(now_ns - frame.capture_time_ns));
                                if sent_at.len() == 64 {
                                    sent_at.pop_front();
                                }
                                sent_at.push_back((frame.sequence, now_ns));
                                report.frames_sent += 1;
                                report.bytes_sent += bytes;
                            }
                            FrameSend::DroppedInFlight | FrameSend::TooLarge { .. } => {
                                report.frames_dropped += 1;
                            }
                        }
                    }
                    None => {
                        source_done = true;
                        linger.as_mut().reset(tokio::time::Instant::now() + options.linger);
                    }
                },
                event = headset.next_event() => match event {
                    Some(HeadsetEvent::Update(update)) => {
                        observer.update_received(&update);
                        report.updates += 1;
                        report.frames_dropped_by_server += update.update.frames_dropped;
                        let e2e_us = us(update.end_to_end_ns());
                        end_to_end.record(e2e_us);
                        let t = update.timings;
                        let server_us = t.queue_us + t.total_us + t.reply_us;
                        server.record(server_us);
                        overhead.record(e2e_us.saturating_sub(t.total_us));
                        let sequence = update.update.frame_sequence;
                        if let Some(&(_, sent_ns)) = sent_at.iter().find(|(s, _)| *s == sequence) {
                            network.record(us(update.received_ns - sent_ns).saturating_sub(server_us));
                        }
                    }
                    Some(HeadsetEvent::Error(error)) => warn!("server: {}", error.message),
                    Some(HeadsetEvent::Notice(notice)) => {
                        match surgnav_core::session::SessionNotice::try_from(&notice) {
                            Ok(notice) => observer.notice(&notice),
                            Err(e) => warn!("server sent a notice that is not one: {e}"),
                        }
                    }
                    Some(HeadsetEvent::Closed(reason)) | Some(HeadsetEvent::Goodbye(reason)) => {
                        warn!("disconnected: {reason}; reconnecting");
                        observer.connection(ConnectionState::Disconnected { reason });
                        report.reconnects += 1;
                        continue 'connections;
                    }
                    Some(_) => {}
                    None => {
                        observer.connection(ConnectionState::Disconnected {
                            reason: "connection ended".to_owned(),
                        });
                        report.reconnects += 1;
                        continue 'connections;
                    }
                },
                () = &mut linger => {
                    report.clock_uncertainty_ns = headset.clock_offset().map(|o| o.uncertainty_ns);
                    headset.close("source ended").await;
                    break 'connections;
                }
                () = &mut shutdown => {
                    headset.close("headset stopping").await;
                    break 'connections;
                }
            }
        }
    }
    drop(frames);
    let captured = tokio::task::spawn_blocking(move || capture.join().unwrap_or(0))
        .await
        .unwrap_or(0);
    report.frames_captured = captured;
    report.frames_dropped += dropped_at_capture.load(Ordering::Relaxed);
    report.end_to_end = end_to_end.percentiles();
    report.server = server.percentiles();
    report.capture_to_send = capture_to_send.percentiles();
    report.network = network.percentiles();
    report.overhead = overhead.percentiles();
    report.duration = started.elapsed();
    Ok(report)
}

/// Captures at `fps` until the source ends, `max_frames`, or the receiver
/// goes; returns the frames captured. A frame the sender has not taken by
/// the next capture is dropped (latest wins on the headset too).
fn capture_loop(
    mut source: Box<dyn CameraSource>,
    camera_id: u32,
    options: StreamOptions,
    clock: HeadsetClock,
    frames: &mpsc::Sender<v1::CameraFrame>,
    dropped: &AtomicU64,
    observer: &dyn StreamObserver,
) -> u64 {
    let period = Duration::from_secs_f64(1.0 / options.fps.max(0.1));
    let mut encoder = FrameEncoder::new(options.encoding);
    let start = Instant::now();
    let mut captured = 0u64;
    loop {
        if options.max_frames.is_some_and(|max| captured >= max) || frames.is_closed() {
            return captured;
        }
        // Pace the capture: the camera's frame clock, not synchronisation.
        let due = start + period.mul_f64(captured as f64);
        if let Some(wait) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        let frame = match source.next_frame(clock.now_ns()) {
            Ok(Some(frame)) => frame,
            Ok(None) => return captured,
            Err(e) => {
                warn!("camera source: {e}");
                return captured;
            }
        };
        captured += 1;
        observer.frame_captured(captured, &frame);
        match encoder.encode(&frame, camera_id, captured) {
            Ok(wire) => {
                if frames.try_send(wire).is_err() {
                    dropped.fetch_add(1, Ordering::Relaxed);
                }
            }
            Err(e) => {
                warn!("encoding frame {captured}: {e}");
                dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}
