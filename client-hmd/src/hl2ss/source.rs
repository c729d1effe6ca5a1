//! [`Hl2ssSource`]: a HoloLens 2 running hl2ss as a camera source (`surgnav-hmd --hl2ss HOST`).
//!
//! Per connection (hl2ss serves one client per port, one TCP connection each):
//! 1. remote configuration (3809): the device's QPC clock probed [`CLOCK_PROBES`] times, the
//!    offset to this headset app's clock taken from the probe with the smallest round trip
//!    (`surgnav_core::stream::clock`), and the UTC offset logged; re-probed every
//!    [`CLOCK_RESYNC`] while streaming;
//! 2. PV (3810): start the subsystem, fetch the calibration once (mode 2: the distortion),
//!    then stream in mode 1 (frames with poses) in H264, realtime acquisition, keyframes every
//!    half second ([`PvStreamConfig::surgnav`]);
//! 3. each access unit decoded by OpenH264 to grey (its Y plane), its capture time mapped from
//!    QPC ticks to this app's clock, its pose converted by `frames::hmd_from_hl2ss_camera_mm`,
//!    and its own fx, fy, cx, cy (the PV camera's autofocus moves them) carried as the
//!    frame's intrinsics when they differ from the announced calibration.
//!
//! A receiver thread does this and keeps only the newest frame (the streaming loop takes one
//! per capture period: latest wins, as on a headset's own camera). When a connection drops
//! it reconnects with a doubling backoff (0.1 s to 2 s); the first connection's failure is
//! an error of [`Hl2ssSource::open`] that says what is wrong (host unreachable, port held by
//! another client, format refused).
//!
//! A frame whose pose is all zero (world tracking lost) cannot be placed in the world: it is
//! counted, reported through [`Hl2ssStatus`] (the display's banner) and streamed flagged
//! `WorldTracking::Lost`, without a pose (the server detects its markers and places nothing
//! from it). A pose that is not rigid or not finite is a device fault: counted, reported,
//! and the frame not streamed.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU8, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use bytes::Bytes;
use nalgebra::Isometry3;
use surgnav_core::camera::{Distortion, Intrinsics, RadialTangential};
use surgnav_core::frame::WorldTracking;
use surgnav_core::stream::clock::{ClockOffsetEstimator, ClockProbe, OffsetEstimate};
use tracing::{info, warn};

use super::wire::{
    self, MrcOptions, PACKET_HEADER_LEN, PV_CALIBRATION_LEN, PV_STOP_SUBSYSTEM, PacketHeader,
    PacketLimits, PvCalibration, PvFormat, PvPacket, PvStreamConfig, RC_GET_UTC_OFFSET,
    VideoProfile, WireError,
};
use crate::client::HeadsetClock;
use crate::frames::{Hl2ssCameraPose, PoseFault, hmd_from_hl2ss_camera_mm};
use crate::source::{CameraSource, CameraSpec, CapturedFrame, SourceError};

/// Clock probes per synchronisation.
pub const CLOCK_PROBES: usize = 8;
/// How often the clock offset is measured again while streaming.
pub const CLOCK_RESYNC: Duration = Duration::from_secs(10);

/// Where hl2ss listens and what to ask it for.
#[derive(Debug, Clone)]
pub struct Hl2ssOptions {
    pub host: String,
    pub rc_port: u16,
    pub pv_port: u16,
    pub format: PvFormat,
    pub profile: VideoProfile,
    pub mrc: MrcOptions,
    /// A TCP connect that takes longer fails.
    pub connect_timeout: Duration,
    /// A read that waits longer (for a packet, an answer) fails: the peer stopped sending.
    pub read_timeout: Duration,
    /// With no frame for this long, `next_frame` gives up (ending the stream).
    pub give_up_after: Duration,
}

impl Hl2ssOptions {
    pub fn new(host: impl Into<String>, format: PvFormat) -> Self {
        Self {
            host: host.into(),
            rc_port: wire::ports::REMOTE_CONFIGURATION,
            pv_port: wire::ports::PERSONAL_VIDEO,
            format,
            profile: VideoProfile::H264Base,
            mrc: MrcOptions::default(),
            connect_timeout: Duration::from_secs(3),
            read_timeout: Duration::from_secs(3),
            give_up_after: Duration::from_secs(60),
        }
    }
}

/// Why hl2ss could not be used.
#[derive(Debug, thiserror::Error)]
pub enum Hl2ssError {
    #[error("{host}: cannot resolve the HoloLens's address: {source}")]
    Resolve {
        host: String,
        source: std::io::Error,
    },
    #[error(
        "cannot connect to hl2ss's {what} port at {address}: {source} (is the hl2ss app running on the HoloLens, and is this its IP? Settings > Network & Internet > Wi-Fi > Properties)"
    )]
    Connect {
        what: &'static str,
        address: SocketAddr,
        source: std::io::Error,
    },
    #[error(
        "hl2ss's {what} port at {address} accepted but did not answer within {timeout:?}: another client probably holds it (hl2ss serves one client per port; close the other viewer or Unity scene)"
    )]
    PortBusy {
        what: &'static str,
        address: SocketAddr,
        timeout: Duration,
    },
    #[error(
        "hl2ss's PV port at {address} closed the stream after its configuration ({format}): this device or app version refused the format, or the PV subsystem is not running"
    )]
    Refused { address: SocketAddr, format: String },
    #[error("hl2ss's {what} port at {address}: {source}")]
    Io {
        what: &'static str,
        address: SocketAddr,
        source: std::io::Error,
    },
    #[error("hl2ss's {what} port at {address} sent bad bytes: {source}")]
    Wire {
        what: &'static str,
        address: SocketAddr,
        source: WireError,
    },
    #[error("hl2ss's calibration: {0}")]
    Calibration(surgnav_core::camera::IntrinsicsError),
    #[error("the H264 decoder: {0}")]
    Decoder(String),
}

impl From<Hl2ssError> for SourceError {
    fn from(error: Hl2ssError) -> Self {
        SourceError::Invalid(error.to_string())
    }
}

/// Counters of what the receiver saw, for reports and tests.
#[derive(Debug, Default)]
pub struct Hl2ssCounters {
    pub packets: AtomicU64,
    /// Packets with no video bytes (payload ≤ 80), skipped.
    pub empty_packets: AtomicU64,
    pub decoded: AtomicU64,
    /// Access units the decoder refused or produced no picture for.
    pub undecoded: AtomicU64,
    /// Frames whose pose said the world tracking was lost.
    pub tracking_lost: AtomicU64,
    /// Frames whose pose was not rigid (or not finite).
    pub bad_poses: AtomicU64,
    /// Frames replaced by a newer one before the streaming loop took them.
    pub replaced: AtomicU64,
    pub reconnects: AtomicU64,
}

/// What the newest frame's pose said.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WorldPose {
    Tracked,
    /// All zero: the headset had lost its world tracking.
    Lost,
    /// Not finite or not rigid.
    Refused,
}

/// The headset's world tracking as the newest frames report it, for the display.
#[derive(Debug, Default)]
pub struct Hl2ssStatus {
    /// The headset-clock capture time of the last frame with a tracked pose, and of the first
    /// frame of the current run without one (0: none).
    last_tracked_ns: AtomicI64,
    untracked_since_ns: AtomicI64,
    /// 0 tracked, 1 lost, 2 refused.
    newest: AtomicU8,
}

impl Hl2ssStatus {
    fn set_world_pose(&self, pose: WorldPose, capture_time_ns: i64) {
        let code = match pose {
            WorldPose::Tracked => 0,
            WorldPose::Lost => 1,
            WorldPose::Refused => 2,
        };
        if pose == WorldPose::Tracked {
            self.last_tracked_ns
                .store(capture_time_ns, Ordering::Relaxed);
            self.untracked_since_ns.store(0, Ordering::Relaxed);
        } else if self.newest.load(Ordering::Relaxed) == 0 {
            self.untracked_since_ns
                .store(capture_time_ns, Ordering::Relaxed);
        }
        self.newest.store(code, Ordering::Relaxed);
    }

    /// The newest frame's pose, and since when (headset clock) it has not been tracked.
    pub fn world_pose(&self) -> (WorldPose, Option<i64>) {
        let pose = match self.newest.load(Ordering::Relaxed) {
            0 => WorldPose::Tracked,
            1 => WorldPose::Lost,
            _ => WorldPose::Refused,
        };
        let since = self.untracked_since_ns.load(Ordering::Relaxed);
        (
            pose,
            (pose != WorldPose::Tracked && since != 0).then_some(since),
        )
    }
}

/// A decoded frame waiting for the streaming loop.
#[derive(Debug, Clone)]
pub struct Hl2ssFrame {
    pub frame: CapturedFrame,
    /// What the pose said: tracked, lost (all zero) or refused (not finite, not rigid). A
    /// lost one's frame carries the identity, is flagged `WorldTracking::Lost` and streamed
    /// (sent without a pose); a refused one's is not streamed.
    pub pose: Result<Hl2ssCameraPose, PoseFault>,
    /// The frame's own intrinsics (they follow the autofocus).
    pub intrinsics: Intrinsics,
    /// The device's capture time, ns of its QPC clock.
    pub device_time_ns: i64,
}

#[derive(Default)]
struct Slot {
    frame: Option<Hl2ssFrame>,
    /// Bumped for each frame put in.
    generation: u64,
}

struct Shared {
    status: Arc<Hl2ssStatus>,
    slot: Mutex<Slot>,
    ready: Condvar,
    stop: AtomicBool,
    counters: Hl2ssCounters,
}

/// hl2ss's PV camera as a [`CameraSource`].
pub struct Hl2ssSource {
    camera: CameraSpec,
    frame_rate_hz: f64,
    shared: Arc<Shared>,
    taken: u64,
    give_up_after: Duration,
    last_frame: Option<Hl2ssFrame>,
    receiver: Option<std::thread::JoinHandle<()>>,
}

impl Hl2ssSource {
    /// Connects (remote configuration, calibration, stream) and starts the receiver; the
    /// camera announced is the calibration at the format asked for.
    pub fn open(options: Hl2ssOptions, clock: HeadsetClock) -> Result<Self, Hl2ssError> {
        let peer = Peer::resolve(&options)?;
        let connection = Connection::open(&peer, &options, clock, None)?;
        let camera = CameraSpec {
            camera_id: 0,
            name: format!(
                "hl2ss PV {}x{}@{} ({})",
                options.format.width_px(),
                options.format.height_px(),
                options.format.framerate_hz(),
                options.host
            ),
            intrinsics: connection.intrinsics,
        };
        let shared = Arc::new(Shared {
            status: Arc::new(Hl2ssStatus::default()),
            slot: Mutex::new(Slot::default()),
            ready: Condvar::new(),
            stop: AtomicBool::new(false),
            counters: Hl2ssCounters::default(),
        });
        let frame_rate_hz = connection.config.frame_rate_hz();
        let give_up_after = options.give_up_after;
        let receiver = std::thread::Builder::new()
            .name("surgnav-hl2ss".into())
            .spawn({
                let shared = Arc::clone(&shared);
                move || receive_loop(connection, &peer, &options, clock, &shared)
            })
            .map_err(|e| Hl2ssError::Decoder(format!("starting the receiver thread: {e}")))?;
        Ok(Self {
            camera,
            frame_rate_hz,
            shared,
            taken: 0,
            give_up_after,
            last_frame: None,
            receiver: Some(receiver),
        })
    }

    pub fn counters(&self) -> &Hl2ssCounters {
        &self.shared.counters
    }

    /// What the headset's own tracking says, shared with a display (`--display hl2ss` shows
    /// the banner from it).
    pub fn status(&self) -> Arc<Hl2ssStatus> {
        Arc::clone(&self.shared.status)
    }

    /// The newest frame after the last one taken, waiting up to `timeout`.
    pub fn next_hl2ss_frame(&mut self, timeout: Duration) -> Option<Hl2ssFrame> {
        let deadline = Instant::now() + timeout;
        let mut slot = self.shared.slot.lock().unwrap_or_else(|e| e.into_inner());
        loop {
            if slot.generation > self.taken {
                if let Some(frame) = slot.frame.take() {
                    self.taken = slot.generation;
                    return Some(frame);
                }
            }
            let left = deadline.checked_duration_since(Instant::now())?;
            slot = self
                .shared
                .ready
                .wait_timeout(slot, left)
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
    }

    /// The last frame [`CameraSource::next_frame`] returned, with what hl2ss said about it.
    pub fn last_frame(&self) -> Option<&Hl2ssFrame> {
        self.last_frame.as_ref()
    }
}

impl Drop for Hl2ssSource {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        // The receiver notices within a read timeout; not joined, so a drop never waits on
        // the network.
        drop(self.receiver.take());
    }
}

impl CameraSource for Hl2ssSource {
    fn camera(&self) -> &CameraSpec {
        &self.camera
    }

    fn frame_rate_hz(&self) -> Option<f64> {
        Some(self.frame_rate_hz)
    }

    fn next_frame(&mut self, _now_ns: i64) -> Result<Option<CapturedFrame>, SourceError> {
        match self.next_hl2ss_frame(self.give_up_after) {
            Some(frame) => {
                let captured = frame.frame.clone();
                self.last_frame = Some(frame);
                Ok(Some(captured))
            }
            None => Err(SourceError::Invalid(format!(
                "hl2ss: no frame for {:?} (the HoloLens is off the network, or its app stopped); giving up",
                self.give_up_after
            ))),
        }
    }
}

/// hl2ss's addresses.
#[derive(Debug, Clone, Copy)]
struct Peer {
    rc: SocketAddr,
    pv: SocketAddr,
}

impl Peer {
    fn resolve(options: &Hl2ssOptions) -> Result<Self, Hl2ssError> {
        let address = |port: u16| {
            (options.host.as_str(), port)
                .to_socket_addrs()
                .map_err(|source| Hl2ssError::Resolve {
                    host: options.host.clone(),
                    source,
                })?
                .next()
                .ok_or_else(|| Hl2ssError::Resolve {
                    host: options.host.clone(),
                    source: std::io::Error::new(std::io::ErrorKind::NotFound, "no address"),
                })
        };
        Ok(Self {
            rc: address(options.rc_port)?,
            pv: address(options.pv_port)?,
        })
    }
}

/// One TCP connection to an hl2ss port, its errors named for the port.
struct Port {
    what: &'static str,
    address: SocketAddr,
    stream: TcpStream,
    read_timeout: Duration,
}

impl Port {
    fn connect(
        what: &'static str,
        address: SocketAddr,
        options: &Hl2ssOptions,
    ) -> Result<Self, Hl2ssError> {
        let stream =
            TcpStream::connect_timeout(&address, options.connect_timeout).map_err(|source| {
                Hl2ssError::Connect {
                    what,
                    address,
                    source,
                }
            })?;
        let io = |source| Hl2ssError::Io {
            what,
            address,
            source,
        };
        stream.set_nodelay(true).map_err(io)?;
        stream
            .set_read_timeout(Some(options.read_timeout))
            .map_err(io)?;
        stream
            .set_write_timeout(Some(options.read_timeout))
            .map_err(io)?;
        Ok(Self {
            what,
            address,
            stream,
            read_timeout: options.read_timeout,
        })
    }

    fn io(&self, source: std::io::Error) -> Hl2ssError {
        Hl2ssError::Io {
            what: self.what,
            address: self.address,
            source,
        }
    }

    fn wire(&self, source: WireError) -> Hl2ssError {
        Hl2ssError::Wire {
            what: self.what,
            address: self.address,
            source,
        }
    }

    fn send(&mut self, bytes: &[u8]) -> Result<(), Hl2ssError> {
        self.stream.write_all(bytes).map_err(|e| self.io(e))
    }

    /// Reads exactly `out.len()` bytes; a peer that says nothing for the read timeout is
    /// `PortBusy` when `first` (nothing was ever read: another client is being served), an
    /// IO error otherwise.
    fn read(&mut self, out: &mut [u8], first: bool) -> Result<(), Hl2ssError> {
        match self.stream.read_exact(out) {
            Ok(()) => Ok(()),
            Err(e)
                if first
                    && matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) =>
            {
                Err(Hl2ssError::PortBusy {
                    what: self.what,
                    address: self.address,
                    timeout: self.read_timeout,
                })
            }
            Err(e) => Err(self.io(e)),
        }
    }

    fn read_u64(&mut self, first: bool) -> Result<u64, Hl2ssError> {
        let mut bytes = [0u8; 8];
        self.read(&mut bytes, first)?;
        Ok(u64::from_le_bytes(bytes))
    }
}

/// The remote-configuration connection: the device's clock.
struct RemoteConfiguration {
    port: Port,
    estimator: ClockOffsetEstimator,
    last_sync: Instant,
}

impl RemoteConfiguration {
    fn open(peer: &Peer, options: &Hl2ssOptions, clock: HeadsetClock) -> Result<Self, Hl2ssError> {
        let mut port = Port::connect("remote configuration", peer.rc, options)?;
        port.send(&RC_GET_UTC_OFFSET)?;
        let utc_offset = port.read_u64(true)?;
        info!(utc_offset_100ns = utc_offset, "hl2ss: device clock");
        let mut rc = Self {
            port,
            estimator: ClockOffsetEstimator::new(4 * CLOCK_PROBES),
            last_sync: Instant::now(),
        };
        rc.probe(clock)?;
        Ok(rc)
    }

    /// Probes the device's QPC clock; the estimate keeps the smallest round trip of the window.
    fn probe(&mut self, clock: HeadsetClock) -> Result<(), Hl2ssError> {
        for _ in 0..CLOCK_PROBES {
            let client_send_ns = clock.now_ns();
            self.port.send(&wire::rc_current_qpc())?;
            let ticks = self.port.read_u64(false)?;
            let client_receive_ns = clock.now_ns();
            let device_ns = wire::ticks_to_ns(ticks).map_err(|e| self.port.wire(e))?;
            let probe = ClockProbe {
                client_send_ns,
                server_receive_ns: device_ns,
                server_send_ns: device_ns,
                client_receive_ns,
            };
            if let Err(e) = self.estimator.add(probe) {
                warn!("hl2ss: clock probe refused: {e}");
            }
        }
        self.last_sync = Instant::now();
        Ok(())
    }

    fn estimate(&self) -> Option<OffsetEstimate> {
        self.estimator.estimate()
    }
}

/// A connected PV stream with its clock.
struct Connection {
    rc: RemoteConfiguration,
    pv: Port,
    config: PvStreamConfig,
    intrinsics: Intrinsics,
    /// The first packet of this connection has not been read yet.
    first: bool,
}

impl Connection {
    fn open(
        peer: &Peer,
        options: &Hl2ssOptions,
        clock: HeadsetClock,
        intrinsics: Option<Intrinsics>,
    ) -> Result<Self, Hl2ssError> {
        let rc = RemoteConfiguration::open(peer, options, clock)?;
        // Start the subsystem on a connection of its own; hl2ss serves the next connection
        // once the camera is open.
        let mut start = Port::connect("PV", peer.pv, options)?;
        start.send(&options.mrc.start_subsystem_bytes())?;
        drop(start);
        let intrinsics = match intrinsics {
            Some(intrinsics) => intrinsics,
            None => {
                let mut calibration = Port::connect("PV", peer.pv, options)?;
                calibration.send(&wire::pv_calibration_request(options.format))?;
                let mut bytes = [0u8; PV_CALIBRATION_LEN];
                calibration.read(&mut bytes, true)?;
                let calibration = PvCalibration::parse(&bytes).map_err(|e| calibration.wire(e))?;
                intrinsics_of(&calibration, options.format)?
            }
        };
        let config = PvStreamConfig::surgnav(options.format, options.profile);
        let bytes = config.to_bytes().map_err(|source| Hl2ssError::Wire {
            what: "PV",
            address: peer.pv,
            source,
        })?;
        let mut pv = Port::connect("PV", peer.pv, options)?;
        pv.send(&bytes)?;
        info!(
            address = %peer.pv,
            format = %format_name(options.format),
            "hl2ss: streaming"
        );
        Ok(Self {
            rc,
            pv,
            config,
            intrinsics,
            first: true,
        })
    }

    /// The next packet with video bytes.
    fn next_packet(&mut self) -> Result<PvPacket, Hl2ssError> {
        let limits = PacketLimits::pv(self.config.format);
        loop {
            let mut header = [0u8; PACKET_HEADER_LEN];
            match self.pv.read(&mut header, self.first) {
                Err(Hl2ssError::Io { source, .. })
                    if self.first && source.kind() == std::io::ErrorKind::UnexpectedEof =>
                {
                    return Err(Hl2ssError::Refused {
                        address: self.pv.address,
                        format: format_name(self.config.format),
                    });
                }
                other => other?,
            }
            self.first = false;
            let header = PacketHeader::parse(&header, limits).map_err(|e| self.pv.wire(e))?;
            let mut body = vec![0u8; header.body_len(self.config.mode)];
            self.pv.read(&mut body, false)?;
            match wire::split_pv_packet(
                header,
                Bytes::from(body),
                self.config.mode,
                self.config.format,
            )
            .map_err(|e| self.pv.wire(e))?
            {
                Some(packet) => return Ok(packet),
                None => continue,
            }
        }
    }

    /// Stops the PV subsystem (best effort: the device may be gone).
    fn stop(peer: &Peer, options: &Hl2ssOptions) {
        if let Ok(mut stop) = Port::connect("PV", peer.pv, options) {
            let _ = stop.send(&PV_STOP_SUBSYSTEM);
        }
    }
}

fn format_name(format: PvFormat) -> String {
    format!(
        "{}x{}@{}",
        format.width_px(),
        format.height_px(),
        format.framerate_hz()
    )
}

/// The announced camera: the calibration's focal length, principal point and distortion.
fn intrinsics_of(calibration: &PvCalibration, format: PvFormat) -> Result<Intrinsics, Hl2ssError> {
    let [k1, k2, k3] = calibration.radial_distortion.map(f64::from);
    let [p1, p2] = calibration.tangential_distortion.map(f64::from);
    let distortion = if [k1, k2, k3, p1, p2].iter().all(|c| *c == 0.0) {
        Distortion::None
    } else {
        Distortion::RadialTangential(RadialTangential {
            k1,
            k2,
            p1,
            p2,
            k3,
            ..RadialTangential::default()
        })
    };
    Intrinsics::new(
        u32::from(format.width_px()),
        u32::from(format.height_px()),
        calibration.focal_length_px.map(f64::from),
        calibration.principal_point_px.map(f64::from),
        distortion,
    )
    .map_err(Hl2ssError::Calibration)
}

/// A frame's reported intrinsics differ from the announced ones when fx, fy, cx or cy moved by
/// more than this, px: both are f32 on the wire, so equal values read back equal; a focus
/// change moves fx by pixels.
const INTRINSICS_CHANGE_PX: f64 = 1e-3;

/// Turns decoded packets into frames: the decoder of one connection.
pub struct FrameDecoder {
    decoder: openh264::decoder::Decoder,
    format: PvFormat,
    /// The camera as announced (the calibration of the first connection): its distortion
    /// applies to every frame, and a frame whose metadata differs carries its own.
    announced: Intrinsics,
}

impl FrameDecoder {
    pub fn new(format: PvFormat, announced: Intrinsics) -> Result<Self, Hl2ssError> {
        let decoder =
            openh264::decoder::Decoder::new().map_err(|e| Hl2ssError::Decoder(e.to_string()))?;
        Ok(Self {
            decoder,
            format,
            announced,
        })
    }

    /// Decodes one access unit to grey, row-major; `Ok(None)` while the decoder has no
    /// picture (before the first keyframe).
    pub fn decode_gray(&mut self, access_unit: &[u8]) -> Result<Option<Vec<u8>>, Hl2ssError> {
        use openh264::formats::YUVSource;
        let decoded = self
            .decoder
            .decode(access_unit)
            .map_err(|e| Hl2ssError::Decoder(e.to_string()))?;
        let Some(yuv) = decoded else {
            return Ok(None);
        };
        let (width, height) = yuv.dimensions();
        let (w, h) = (
            usize::from(self.format.width_px()),
            usize::from(self.format.height_px()),
        );
        if (width, height) != (w, h) {
            return Err(Hl2ssError::Decoder(format!(
                "decoded a {width}x{height} picture from a {w}x{h} stream"
            )));
        }
        let stride = yuv.strides().0;
        let y = yuv.y();
        let mut gray = Vec::with_capacity(w * h);
        for row in 0..h {
            let Some(line) = y.get(row * stride..row * stride + w) else {
                return Err(Hl2ssError::Decoder("Y plane shorter than its size".into()));
            };
            gray.extend_from_slice(line);
        }
        Ok(Some(gray))
    }

    /// A packet as a frame: decoded, its time on this app's clock, its pose converted.
    pub fn frame(
        &mut self,
        packet: &PvPacket,
        offset: Option<OffsetEstimate>,
    ) -> Result<Option<Hl2ssFrame>, Hl2ssError> {
        let Some(gray) = self.decode_gray(&packet.access_unit)? else {
            return Ok(None);
        };
        let device_time_ns = wire::ticks_to_ns(packet.timestamp_ticks)
            .map_err(|source| Hl2ssError::Decoder(format!("packet timestamp: {source}")))?;
        let capture_time_ns = offset.map_or(device_time_ns, |o| o.client_time_ns(device_time_ns));
        let pose = packet
            .pose
            .as_ref()
            .map_or(Ok(Hl2ssCameraPose::Lost), hmd_from_hl2ss_camera_mm);
        let (hmd_from_camera, world_tracking) = match pose {
            Ok(Hl2ssCameraPose::Tracked(pose)) => (pose, WorldTracking::Tracked),
            _ => (Isometry3::identity(), WorldTracking::Lost),
        };
        let m = &packet.metadata;
        let intrinsics = Intrinsics::new(
            u32::from(self.format.width_px()),
            u32::from(self.format.height_px()),
            m.focal_length_px.map(f64::from),
            m.principal_point_px.map(f64::from),
            self.announced.distortion(),
        )
        .map_err(Hl2ssError::Calibration)?;
        let announced = &self.announced;
        let moved = intrinsics
            .focal_px()
            .iter()
            .chain(&intrinsics.principal_point_px())
            .zip(
                announced
                    .focal_px()
                    .iter()
                    .chain(&announced.principal_point_px()),
            )
            .any(|(a, b)| (a - b).abs() > INTRINSICS_CHANGE_PX);
        Ok(Some(Hl2ssFrame {
            frame: CapturedFrame {
                capture_time_ns,
                hmd_from_camera,
                width_px: u32::from(self.format.width_px()),
                height_px: u32::from(self.format.height_px()),
                gray: Bytes::from(gray),
                world_tracking,
                intrinsics: moved.then_some(intrinsics),
            },
            pose,
            intrinsics,
            device_time_ns,
        }))
    }
}

fn receive_loop(
    connection: Connection,
    peer: &Peer,
    options: &Hl2ssOptions,
    clock: HeadsetClock,
    shared: &Shared,
) {
    let intrinsics = connection.intrinsics;
    let mut connection = Some(connection);
    let mut backoff = Duration::from_millis(100);
    loop {
        if let Some(mut current) = connection.take() {
            if let Err(e) = stream_connection(&mut current, options, clock, shared) {
                warn!("hl2ss: {e}; reconnecting");
            }
            // Closed before the next connection: hl2ss serves one client per port, so a
            // connection still open would hold the new one off.
            drop(current);
        }
        if shared.stop.load(Ordering::Relaxed) {
            Connection::stop(peer, options);
            return;
        }
        std::thread::sleep(backoff);
        if shared.stop.load(Ordering::Relaxed) {
            return;
        }
        shared.counters.reconnects.fetch_add(1, Ordering::Relaxed);
        match Connection::open(peer, options, clock, Some(intrinsics)) {
            Ok(next) => {
                connection = Some(next);
                backoff = Duration::from_millis(100);
            }
            Err(e) => {
                warn!("hl2ss: reconnecting: {e}; again in {backoff:?}");
                backoff = (backoff * 2).min(Duration::from_secs(2));
            }
        }
    }
}

/// Streams one connection until it fails or the source is dropped.
fn stream_connection(
    connection: &mut Connection,
    options: &Hl2ssOptions,
    clock: HeadsetClock,
    shared: &Shared,
) -> Result<(), Hl2ssError> {
    let mut decoder = FrameDecoder::new(options.format, connection.intrinsics)?;
    let counters = &shared.counters;
    while !shared.stop.load(Ordering::Relaxed) {
        if connection.rc.last_sync.elapsed() >= CLOCK_RESYNC {
            connection.rc.probe(clock)?;
        }
        let packet = connection.next_packet()?;
        counters.packets.fetch_add(1, Ordering::Relaxed);
        let frame = match decoder.frame(&packet, connection.rc.estimate()) {
            Ok(Some(frame)) => frame,
            Ok(None) => {
                counters.undecoded.fetch_add(1, Ordering::Relaxed);
                continue;
            }
            Err(e) => {
                // A corrupt access unit: the next keyframe (half a second) recovers.
                warn!("hl2ss: frame at {} ticks: {e}", packet.timestamp_ticks);
                counters.undecoded.fetch_add(1, Ordering::Relaxed);
                continue;
            }
        };
        counters.decoded.fetch_add(1, Ordering::Relaxed);
        let world_pose = match &frame.pose {
            Ok(Hl2ssCameraPose::Tracked(_)) => WorldPose::Tracked,
            Ok(Hl2ssCameraPose::Lost) => {
                counters.tracking_lost.fetch_add(1, Ordering::Relaxed);
                WorldPose::Lost
            }
            Err(fault) => {
                warn!("hl2ss: frame at {} ticks: {fault}", packet.timestamp_ticks);
                counters.bad_poses.fetch_add(1, Ordering::Relaxed);
                WorldPose::Refused
            }
        };
        shared
            .status
            .set_world_pose(world_pose, frame.frame.capture_time_ns);
        if world_pose == WorldPose::Refused {
            // Not streamed: a pose that is not one is a fault of the device, not a lost world.
            // A lost world's frame goes out flagged, without a pose: the server still detects
            // its markers but places nothing in the world from it.
            continue;
        }
        let mut slot = shared.slot.lock().unwrap_or_else(|e| e.into_inner());
        if slot.frame.replace(frame).is_some() {
            counters.replaced.fetch_add(1, Ordering::Relaxed);
        }
        slot.generation += 1;
        drop(slot);
        shared.ready.notify_all();
    }
    Ok(())
}
