//! hl2ss's byte layouts, as bytes: no sockets, no clocks.
//!
//! Implemented from hl2ss's documented layouts (the protocol notes name the
//! reference file of each fact: `viewer/hl2ss.py`, `viewer/hl2ss_lnm.py` and
//! the C++ server in `hl2ss/hl2ss/`); no hl2ss code is copied. Everything is
//! little-endian.
//!
//! - Personal Video (PV, port 3810): the start and stop bytes of the camera
//!   subsystem ([`MrcOptions`]), the stream configuration
//!   ([`PvStreamConfig`], `14 + 16 n` bytes), the calibration request (mode
//!   2) and its 208-byte answer ([`PvCalibration`]), and the data packets:
//!   a 12-byte [`PacketHeader`], then a payload of one encoded access unit
//!   followed by 80 bytes of [`PvMetadata`], then in mode 1 the 64-byte pose
//!   ([`split_pv_packet`]).
//! - Remote configuration (port 3809): the device's QPC clock and UTC
//!   offset ([`rc_current_qpc`], [`RC_GET_UTC_OFFSET`]).
//!
//! A peer is untrusted: every length is checked against what was asked for
//! and a [`PacketLimits`], every fault is a [`WireError`] naming the field.

use bytes::Bytes;

/// hl2ss's ports (its `server_ports.h`).
pub mod ports {
    /// Remote configuration: clocks, camera controls.
    pub const REMOTE_CONFIGURATION: u16 = 3809;
    /// The front (PV) camera.
    pub const PERSONAL_VIDEO: u16 = 3810;
    /// PC → headset commands of the Unity sample's Remote Unity Scene.
    pub const UNITY_MESSAGE_QUEUE: u16 = 3816;
}

/// What went wrong in bytes from (or for) an hl2ss peer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WireError {
    #[error("{what}: {actual} bytes, expected {expected}")]
    Length {
        what: &'static str,
        expected: usize,
        actual: usize,
    },
    #[error("{what}: {actual} bytes, the limit is {limit}")]
    TooLarge {
        what: &'static str,
        actual: usize,
        limit: usize,
    },
    #[error("{field}: {value} is not valid: {reason}")]
    Field {
        field: &'static str,
        value: String,
        reason: &'static str,
    },
    #[error(
        "PV format {width_px}x{height_px}@{framerate_hz} is not one the HoloLens 2 camera offers (1920x1080, 1280x720, 760x428, … at 30, 15 or 5 fps; 1504x846 and 1952x1100 also at 60)"
    )]
    UnsupportedFormat {
        width_px: u16,
        height_px: u16,
        framerate_hz: u8,
    },
}

fn field(field: &'static str, value: impl std::fmt::Display, reason: &'static str) -> WireError {
    WireError::Field {
        field,
        value: value.to_string(),
        reason,
    }
}

fn exact<const N: usize>(what: &'static str, bytes: &[u8]) -> Result<[u8; N], WireError> {
    bytes.try_into().map_err(|_| WireError::Length {
        what,
        expected: N,
        actual: bytes.len(),
    })
}

/// Reads little-endian values in order from a buffer whose length was checked.
struct Reader<'a> {
    bytes: &'a [u8],
}

impl Reader<'_> {
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let mut out = [0u8; N];
        let n = N.min(self.bytes.len());
        out[..n].copy_from_slice(&self.bytes[..n]);
        self.bytes = &self.bytes[n..];
        out
    }
    fn u8(&mut self) -> u8 {
        self.take::<1>()[0]
    }
    fn u16(&mut self) -> u16 {
        u16::from_le_bytes(self.take())
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.take())
    }
    fn f32(&mut self) -> f32 {
        f32::from_le_bytes(self.take())
    }
    fn f32s<const N: usize>(&mut self) -> [f32; N] {
        std::array::from_fn(|_| self.f32())
    }
}

// ------------------------------------------------------------------------------------------------
// PV bring-up and configuration.

/// The mode byte's control bits (hl2ss server `Channel_PV::Run`): bit 2 opens the camera
/// subsystem, bit 3 closes it, the low two bits pick the operation (3: control only).
const PV_START: u8 = 0x04;
const PV_STOP: u8 = 0x08;
const PV_MODE_CONTROL: u8 = 0x03;

/// The one byte that stops the PV subsystem, on a connection of its own.
pub const PV_STOP_SUBSYSTEM: [u8; 1] = [PV_STOP | PV_MODE_CONTROL];

/// What a PV stream sends (the configuration's first byte).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StreamMode {
    /// Frames only.
    Video = 0,
    /// Frames, each followed by the camera's world pose at capture.
    VideoWithPose = 1,
    /// One calibration record, then the server closes.
    Calibration = 2,
}

/// The mixed-reality-capture options sent when the PV subsystem starts (27 bytes after the
/// start byte; hl2ss server `ReceiveMRCVideoOptions`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MrcOptions {
    /// Composite holograms into the video (off: markers must be seen unobstructed).
    pub enable_mrc: bool,
    pub hologram_composition: bool,
    pub recording_indicator: bool,
    pub video_stabilization: bool,
    pub blank_protected: bool,
    pub show_mesh: bool,
    /// Shared read-only camera access: the format cannot then be chosen.
    pub shared: bool,
    pub global_opacity: f32,
    pub output_width: f32,
    pub output_height: f32,
    pub video_stabilization_length: u32,
    /// 0: holograms rendered from the display, 1: from the PV camera.
    pub hologram_perspective: u32,
}

impl Default for MrcOptions {
    /// hl2ss's client defaults: no holograms in the video, exclusive camera access.
    fn default() -> Self {
        Self {
            enable_mrc: false,
            hologram_composition: true,
            recording_indicator: false,
            video_stabilization: false,
            blank_protected: false,
            show_mesh: false,
            shared: false,
            global_opacity: 0.9,
            output_width: 0.0,
            output_height: 0.0,
            video_stabilization_length: 0,
            hologram_perspective: 1,
        }
    }
}

/// Length of the start-subsystem message: the mode byte and the MRC options.
pub const PV_START_LEN: usize = 28;

impl MrcOptions {
    /// The start-subsystem message: `0x07` and the options.
    pub fn start_subsystem_bytes(&self) -> [u8; PV_START_LEN] {
        let mut out = Vec::with_capacity(PV_START_LEN);
        out.push(PV_START | PV_MODE_CONTROL);
        for flag in [
            self.enable_mrc,
            self.hologram_composition,
            self.recording_indicator,
            self.video_stabilization,
            self.blank_protected,
            self.show_mesh,
            self.shared,
        ] {
            out.push(u8::from(flag));
        }
        for value in [self.global_opacity, self.output_width, self.output_height] {
            out.extend_from_slice(&value.to_le_bytes());
        }
        out.extend_from_slice(&self.video_stabilization_length.to_le_bytes());
        out.extend_from_slice(&self.hologram_perspective.to_le_bytes());
        let mut bytes = [0u8; PV_START_LEN];
        bytes.copy_from_slice(&out);
        bytes
    }

    /// Reads a start-subsystem message (what a fake hl2ss server receives).
    pub fn parse_start_subsystem(bytes: &[u8]) -> Result<Self, WireError> {
        let bytes: [u8; PV_START_LEN] = exact("PV start-subsystem message", bytes)?;
        let mut r = Reader { bytes: &bytes };
        let mode = r.u8();
        if mode != PV_START | PV_MODE_CONTROL {
            return Err(field(
                "PV start-subsystem mode",
                format!("{mode:#04x}"),
                "expected 0x07 (start, control only)",
            ));
        }
        let mut flag = || r.u8() != 0;
        Ok(Self {
            enable_mrc: flag(),
            hologram_composition: flag(),
            recording_indicator: flag(),
            video_stabilization: flag(),
            blank_protected: flag(),
            show_mesh: flag(),
            shared: flag(),
            global_opacity: r.f32(),
            output_width: r.f32(),
            output_height: r.f32(),
            video_stabilization_length: r.u32(),
            hologram_perspective: r.u32(),
        })
    }
}

/// A PV resolution and rate the HoloLens 2 camera offers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PvFormat {
    width_px: u16,
    height_px: u16,
    framerate_hz: u8,
}

/// Resolutions offered at 30, 15 and 5 fps (hl2ss `etc/pv_configurations.txt`).
const PV_RESOLUTIONS: [(u16, u16); 10] = [
    (1920, 1080),
    (1952, 1100),
    (1504, 846),
    (1280, 720),
    (1128, 636),
    (960, 540),
    (760, 428),
    (640, 360),
    (500, 282),
    (424, 240),
];

impl PvFormat {
    /// A format the camera offers, or [`WireError::UnsupportedFormat`] (the server would
    /// drop the connection without a word).
    pub fn new(width_px: u16, height_px: u16, framerate_hz: u8) -> Result<Self, WireError> {
        let listed = PV_RESOLUTIONS.contains(&(width_px, height_px));
        let supported = match framerate_hz {
            30 | 15 | 5 => listed,
            60 => matches!((width_px, height_px), (1504, 846) | (1952, 1100)),
            _ => false,
        };
        if !supported {
            return Err(WireError::UnsupportedFormat {
                width_px,
                height_px,
                framerate_hz,
            });
        }
        Ok(Self {
            width_px,
            height_px,
            framerate_hz,
        })
    }
    pub fn width_px(&self) -> u16 {
        self.width_px
    }
    pub fn height_px(&self) -> u16 {
        self.height_px
    }
    pub fn framerate_hz(&self) -> u8 {
        self.framerate_hz
    }
}

impl std::str::FromStr for PvFormat {
    type Err = String;

    /// `WIDTHxHEIGHT@FPS`, e.g. `1280x720@30`.
    fn from_str(text: &str) -> Result<Self, String> {
        let invalid = || format!("{text:?}: give WIDTHxHEIGHT@FPS, e.g. 1280x720@30");
        let (size, fps) = text.split_once('@').ok_or_else(invalid)?;
        let (w, h) = size.split_once('x').ok_or_else(invalid)?;
        let (w, h, fps) = (
            w.parse().map_err(|_| invalid())?,
            h.parse().map_err(|_| invalid())?,
            fps.parse().map_err(|_| invalid())?,
        );
        Self::new(w, h, fps).map_err(|e| e.to_string())
    }
}

/// The encoder profile asked for (hl2ss `VideoProfile`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VideoProfile {
    H264Base = 0,
    H264Main = 1,
    H264High = 2,
    H265Main = 3,
    Raw = 0xFF,
}

impl VideoProfile {
    fn from_u8(value: u8) -> Option<Self> {
        Some(match value {
            0 => Self::H264Base,
            1 => Self::H264Main,
            2 => Self::H264High,
            3 => Self::H265Main,
            0xFF => Self::Raw,
            _ => return None,
        })
    }
}

/// Encoder option keys (hl2ss `H26xEncoderProperty`): Media Foundation `CODECAPI` properties
/// and hl2ss's own.
pub mod option {
    /// `CODECAPI_AVEncMPVDefaultBPictureCount`: B-frames reorder, so none.
    pub const B_PICTURE_COUNT: u64 = 9;
    /// `CODECAPI_AVEncMPVGOPSize`: frames from one keyframe to the next.
    pub const GOP_SIZE: u64 = 10;
    /// `CODECAPI_AVLowLatencyMode`.
    pub const LOW_LATENCY: u64 = 16;
    /// `HL2SSAPI_AcquisitionMode` (PV only): value 0 is Realtime acquisition (frames dropped,
    /// never queued, when the network is slower than the camera), 1 Buffered.
    pub const ACQUISITION_MODE: u64 = 0xFFFF_FFFF_FFFF_FFFD;
}

/// Encoder level byte: the encoder chooses.
pub const LEVEL_DEFAULT: u8 = 0xFF;

/// The most encoder options a configuration may carry (the count is a `u8`).
const MAX_OPTIONS: usize = 255;

/// The PV stream configuration (hl2ss server `Channel_PV::Execute_Mode0`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PvStreamConfig {
    pub mode: StreamMode,
    pub format: PvFormat,
    /// The server sends every `divisor`-th frame.
    pub divisor: u8,
    pub profile: VideoProfile,
    pub level: u8,
    pub bitrate_bps: u32,
    /// `(key, value)` pairs, sent in order.
    pub options: Vec<(u64, u64)>,
}

/// Bytes of the configuration before its options.
pub const PV_CONFIG_HEADER_LEN: usize = 14;
/// Bytes per encoder option.
pub const PV_CONFIG_OPTION_LEN: usize = 16;

impl PvStreamConfig {
    /// What surgnav asks for: `format` in H264 `profile` with the camera pose, every frame,
    /// hl2ss's bitrate rule for H264 (`width·height·fps·12/75`), realtime acquisition, no
    /// B-frames and a keyframe every half second, so a decoder that lost a frame (or a new
    /// connection) shows a picture again within 0.5 s.
    pub fn surgnav(format: PvFormat, profile: VideoProfile) -> Self {
        let fps = u32::from(format.framerate_hz);
        let bitrate_bps = u32::from(format.width_px) * u32::from(format.height_px) * fps * 12 / 75;
        Self {
            mode: StreamMode::VideoWithPose,
            format,
            divisor: 1,
            profile,
            level: LEVEL_DEFAULT,
            bitrate_bps,
            options: vec![
                (option::GOP_SIZE, u64::from((fps / 2).max(1))),
                (option::B_PICTURE_COUNT, 0),
                (option::ACQUISITION_MODE, 0),
            ],
        }
    }

    /// Frames per second the server sends.
    pub fn frame_rate_hz(&self) -> f64 {
        f64::from(self.format.framerate_hz) / f64::from(self.divisor.max(1))
    }

    /// The configuration bytes, `14 + 16 n`.
    pub fn to_bytes(&self) -> Result<Vec<u8>, WireError> {
        if self.options.len() > MAX_OPTIONS {
            return Err(WireError::TooLarge {
                what: "PV encoder options",
                actual: self.options.len(),
                limit: MAX_OPTIONS,
            });
        }
        if self.divisor == 0 {
            return Err(field("PV divisor", 0, "must be at least 1"));
        }
        if self.bitrate_bps == 0 {
            return Err(field("PV bitrate_bps", 0, "must be more than 0"));
        }
        let mut out = Vec::with_capacity(PV_CONFIG_HEADER_LEN + 16 * self.options.len());
        out.push(self.mode as u8);
        out.extend_from_slice(&self.format.width_px.to_le_bytes());
        out.extend_from_slice(&self.format.height_px.to_le_bytes());
        out.push(self.format.framerate_hz);
        out.push(self.divisor);
        out.push(self.profile as u8);
        out.push(self.level);
        out.extend_from_slice(&self.bitrate_bps.to_le_bytes());
        out.push(self.options.len() as u8);
        for (key, value) in &self.options {
            out.extend_from_slice(&key.to_le_bytes());
            out.extend_from_slice(&value.to_le_bytes());
        }
        Ok(out)
    }

    /// How many option bytes follow a configuration header (its last byte is the count).
    pub fn options_len(header: &[u8; PV_CONFIG_HEADER_LEN]) -> usize {
        usize::from(header[PV_CONFIG_HEADER_LEN - 1]) * PV_CONFIG_OPTION_LEN
    }

    /// Reads a whole configuration (what a fake hl2ss server receives).
    pub fn parse(bytes: &[u8]) -> Result<Self, WireError> {
        let Some(header) = bytes.get(..PV_CONFIG_HEADER_LEN) else {
            return Err(WireError::Length {
                what: "PV stream configuration",
                expected: PV_CONFIG_HEADER_LEN,
                actual: bytes.len(),
            });
        };
        let n = usize::from(header[PV_CONFIG_HEADER_LEN - 1]);
        let expected = PV_CONFIG_HEADER_LEN + n * PV_CONFIG_OPTION_LEN;
        if bytes.len() != expected {
            return Err(WireError::Length {
                what: "PV stream configuration",
                expected,
                actual: bytes.len(),
            });
        }
        let mut r = Reader { bytes };
        let mode = match r.u8() {
            0 => StreamMode::Video,
            1 => StreamMode::VideoWithPose,
            other => return Err(field("PV mode", other, "a stream is mode 0 or 1")),
        };
        let (w, h, fps) = (r.u16(), r.u16(), r.u8());
        let format = PvFormat::new(w, h, fps)?;
        let divisor = r.u8();
        if divisor == 0 {
            return Err(field("PV divisor", 0, "must be at least 1"));
        }
        let profile_byte = r.u8();
        let profile = VideoProfile::from_u8(profile_byte)
            .ok_or_else(|| field("PV profile", profile_byte, "not 0, 1, 2, 3 or 0xFF"))?;
        let level = r.u8();
        let bitrate_bps = r.u32();
        if bitrate_bps == 0 {
            return Err(field("PV bitrate_bps", 0, "must be more than 0"));
        }
        let _count = r.u8();
        let options = (0..n).map(|_| (r.u64(), r.u64())).collect();
        Ok(Self {
            mode,
            format,
            divisor,
            profile,
            level,
            bitrate_bps,
            options,
        })
    }
}

/// The calibration request (mode 2): `u8 2, u16 width, u16 height, u8 fps`.
pub fn pv_calibration_request(format: PvFormat) -> [u8; 6] {
    let [w0, w1] = format.width_px.to_le_bytes();
    let [h0, h1] = format.height_px.to_le_bytes();
    [
        StreamMode::Calibration as u8,
        w0,
        w1,
        h0,
        h1,
        format.framerate_hz,
    ]
}

/// Bytes of the mode-2 answer: 52 f32.
pub const PV_CALIBRATION_LEN: usize = 208;

/// The PV camera's calibration at the format asked for (mode 2): pixels, Brown–Conrady
/// coefficients as Windows' `CameraIntrinsics` gives them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PvCalibration {
    pub focal_length_px: [f32; 2],
    pub principal_point_px: [f32; 2],
    /// k1, k2, k3.
    pub radial_distortion: [f32; 3],
    /// p1, p2.
    pub tangential_distortion: [f32; 2],
    /// `UndistortedProjectionTransform`, row-vector layout.
    pub projection: [f32; 16],
    /// PV camera → rig node, row-vector layout.
    pub extrinsics: [f32; 16],
}

impl PvCalibration {
    pub fn parse(bytes: &[u8]) -> Result<Self, WireError> {
        let bytes: [u8; PV_CALIBRATION_LEN] = exact("PV calibration", bytes)?;
        let mut r = Reader { bytes: &bytes };
        let calibration = Self {
            focal_length_px: r.f32s(),
            principal_point_px: r.f32s(),
            radial_distortion: r.f32s(),
            tangential_distortion: r.f32s(),
            projection: r.f32s(),
            extrinsics: r.f32s(),
        };
        let [fx, fy] = calibration.focal_length_px;
        if !(fx.is_finite() && fy.is_finite() && fx > 0.0 && fy > 0.0) {
            return Err(field(
                "PV calibration focal_length_px",
                format!("{fx}, {fy}"),
                "must be finite and positive",
            ));
        }
        let coefficients = calibration
            .radial_distortion
            .iter()
            .chain(&calibration.tangential_distortion);
        if coefficients.clone().any(|c| !c.is_finite()) {
            return Err(field(
                "PV calibration distortion",
                format!("{:?}", coefficients.collect::<Vec<_>>()),
                "must be finite",
            ));
        }
        Ok(calibration)
    }

    /// The 208 bytes (a fake hl2ss server's answer); the raw Media Foundation tail is zero.
    pub fn to_bytes(&self) -> [u8; PV_CALIBRATION_LEN] {
        let floats = self
            .focal_length_px
            .iter()
            .chain(&self.principal_point_px)
            .chain(&self.radial_distortion)
            .chain(&self.tangential_distortion)
            .chain(&self.projection)
            .chain(&self.extrinsics);
        let mut out = [0u8; PV_CALIBRATION_LEN];
        for (chunk, value) in out.chunks_exact_mut(4).zip(floats) {
            chunk.copy_from_slice(&value.to_le_bytes());
        }
        out
    }
}

// ------------------------------------------------------------------------------------------------
// Data packets.

/// Bytes of a packet header: `u64 timestamp, u32 payload_size`.
pub const PACKET_HEADER_LEN: usize = 12;
/// Bytes of PV metadata at the end of each payload.
pub const PV_METADATA_LEN: usize = 80;
/// Bytes of a pose (16 f32).
pub const POSE_LEN: usize = 64;

/// A data packet's header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PacketHeader {
    /// Capture time, 100 ns ticks of the device's QPC clock (since boot).
    pub timestamp_ticks: u64,
    /// Bytes of payload (the pose, in mode 1, follows and is not counted).
    pub payload_bytes: u32,
}

/// Bounds on what a peer may announce.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PacketLimits {
    pub max_payload_bytes: usize,
}

impl PacketLimits {
    /// For a PV stream of `format`: four times a raw NV12 frame at the largest stride, which
    /// no H264 access unit at hl2ss's bitrates approaches (a keyframe of 1080p is ~200 kB).
    pub fn pv(format: PvFormat) -> Self {
        let stride = (usize::from(format.width_px) + 63) & !63;
        Self {
            max_payload_bytes: 4 * stride * usize::from(format.height_px) * 3 / 2 + PV_METADATA_LEN,
        }
    }
}

impl PacketHeader {
    /// Reads a header, refusing a payload over `limits`.
    pub fn parse(bytes: &[u8], limits: PacketLimits) -> Result<Self, WireError> {
        let bytes: [u8; PACKET_HEADER_LEN] = exact("packet header", bytes)?;
        let mut r = Reader { bytes: &bytes };
        let header = Self {
            timestamp_ticks: r.u64(),
            payload_bytes: r.u32(),
        };
        let payload = header.payload_bytes as usize;
        if payload > limits.max_payload_bytes {
            return Err(WireError::TooLarge {
                what: "packet payload",
                actual: payload,
                limit: limits.max_payload_bytes,
            });
        }
        Ok(header)
    }

    pub fn to_bytes(&self) -> [u8; PACKET_HEADER_LEN] {
        let mut out = [0u8; PACKET_HEADER_LEN];
        out[..8].copy_from_slice(&self.timestamp_ticks.to_le_bytes());
        out[8..].copy_from_slice(&self.payload_bytes.to_le_bytes());
        out
    }

    /// Bytes that follow the header in `mode`: the payload, and the pose in mode 1.
    pub fn body_len(&self, mode: StreamMode) -> usize {
        self.payload_bytes as usize
            + if mode == StreamMode::VideoWithPose {
                POSE_LEN
            } else {
                0
            }
    }
}

/// The 80 bytes after each PV frame (hl2ss server `PV_Metadata`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PvMetadata {
    /// Of this frame (they follow the autofocus).
    pub focal_length_px: [f32; 2],
    pub principal_point_px: [f32; 2],
    /// 100 ns units.
    pub exposure_time_100ns: u64,
    pub exposure_compensation: [u64; 2],
    pub lens_position: u32,
    pub focus_state: u32,
    pub iso_speed: u32,
    pub white_balance: u32,
    pub iso_gains: [f32; 2],
    pub white_balance_gains: [f32; 3],
    pub width_px: u16,
    pub height_px: u16,
}

impl PvMetadata {
    /// Reads the metadata of a frame of a stream of `format`: the intrinsics must be finite
    /// and positive, the size the format's.
    pub fn parse(bytes: &[u8], format: PvFormat) -> Result<Self, WireError> {
        let bytes: [u8; PV_METADATA_LEN] = exact("PV metadata", bytes)?;
        let mut r = Reader { bytes: &bytes };
        let metadata = Self {
            focal_length_px: r.f32s(),
            principal_point_px: r.f32s(),
            exposure_time_100ns: r.u64(),
            exposure_compensation: [r.u64(), r.u64()],
            lens_position: r.u32(),
            focus_state: r.u32(),
            iso_speed: r.u32(),
            white_balance: r.u32(),
            iso_gains: r.f32s(),
            white_balance_gains: r.f32s(),
            width_px: r.u16(),
            height_px: r.u16(),
        };
        let [fx, fy] = metadata.focal_length_px;
        if !(fx.is_finite() && fy.is_finite() && fx > 0.0 && fy > 0.0) {
            return Err(field(
                "PV metadata focal_length_px",
                format!("{fx}, {fy}"),
                "must be finite and positive",
            ));
        }
        let [cx, cy] = metadata.principal_point_px;
        if !(cx.is_finite() && cy.is_finite()) {
            return Err(field(
                "PV metadata principal_point_px",
                format!("{cx}, {cy}"),
                "must be finite",
            ));
        }
        if (metadata.width_px, metadata.height_px) != (format.width_px, format.height_px) {
            return Err(field(
                "PV metadata resolution",
                format!("{}x{}", metadata.width_px, metadata.height_px),
                "differs from the format asked for (shared camera access?)",
            ));
        }
        Ok(metadata)
    }

    pub fn to_bytes(&self) -> [u8; PV_METADATA_LEN] {
        let mut out = Vec::with_capacity(PV_METADATA_LEN);
        for v in self.focal_length_px.iter().chain(&self.principal_point_px) {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&self.exposure_time_100ns.to_le_bytes());
        for v in self.exposure_compensation {
            out.extend_from_slice(&v.to_le_bytes());
        }
        for v in [
            self.lens_position,
            self.focus_state,
            self.iso_speed,
            self.white_balance,
        ] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        for v in self.iso_gains.iter().chain(&self.white_balance_gains) {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&self.width_px.to_le_bytes());
        out.extend_from_slice(&self.height_px.to_le_bytes());
        let mut bytes = [0u8; PV_METADATA_LEN];
        bytes.copy_from_slice(&out);
        bytes
    }
}

/// A pose as sent: 16 f32 in System.Numerics' row-vector layout (translation in floats 12–14).
/// `surgnav_hmd::frames::hmd_from_hl2ss_camera_mm` reads it.
pub type RowVectorPose = [f32; 16];

/// Reads a pose's 64 bytes.
pub fn parse_pose(bytes: &[u8]) -> Result<RowVectorPose, WireError> {
    let bytes: [u8; POSE_LEN] = exact("pose", bytes)?;
    let mut r = Reader { bytes: &bytes };
    Ok(r.f32s())
}

pub fn pose_bytes(pose: &RowVectorPose) -> [u8; POSE_LEN] {
    let mut out = [0u8; POSE_LEN];
    for (chunk, value) in out.chunks_exact_mut(4).zip(pose) {
        chunk.copy_from_slice(&value.to_le_bytes());
    }
    out
}

/// One PV frame as received, not yet decoded.
#[derive(Debug, Clone, PartialEq)]
pub struct PvPacket {
    pub timestamp_ticks: u64,
    /// One H264 access unit (Annex B, starting with an access unit delimiter).
    pub access_unit: Bytes,
    pub metadata: PvMetadata,
    /// In mode 1.
    pub pose: Option<RowVectorPose>,
}

/// Splits a packet's body (`header.body_len(mode)` bytes) into the access unit, metadata and
/// pose. `Ok(None)`: a packet with no video bytes (payload ≤ 80), which hl2ss's own client
/// skips too.
pub fn split_pv_packet(
    header: PacketHeader,
    body: Bytes,
    mode: StreamMode,
    format: PvFormat,
) -> Result<Option<PvPacket>, WireError> {
    let expected = header.body_len(mode);
    if body.len() != expected {
        return Err(WireError::Length {
            what: "PV packet body",
            expected,
            actual: body.len(),
        });
    }
    let payload = header.payload_bytes as usize;
    if payload <= PV_METADATA_LEN {
        return Ok(None);
    }
    let encoded = payload - PV_METADATA_LEN;
    let metadata = PvMetadata::parse(&body[encoded..payload], format)?;
    let pose = match mode {
        StreamMode::VideoWithPose => Some(parse_pose(&body[payload..])?),
        _ => None,
    };
    Ok(Some(PvPacket {
        timestamp_ticks: header.timestamp_ticks,
        access_unit: body.slice(..encoded),
        metadata,
        pose,
    }))
}

/// The 6-byte access unit delimiter Media Foundation's encoder starts each payload with.
pub const ACCESS_UNIT_DELIMITER: [u8; 6] = [0, 0, 0, 1, 0x09, 0x10];

// ------------------------------------------------------------------------------------------------
// Remote configuration (port 3809).

/// Asks for the offset from the device's QPC clock to UTC (Windows FILETIME, 100 ns); the
/// answer is a u64.
pub const RC_GET_UTC_OFFSET: [u8; 1] = [0x01];

/// Asks for the device's current QPC time (source 0); the answer is a u64 of 100 ns ticks.
pub fn rc_current_qpc() -> [u8; 5] {
    [0x18, 0, 0, 0, 0]
}

/// Nanoseconds per QPC tick.
pub const NS_PER_TICK: i64 = 100;

/// A QPC tick count as nanoseconds of the device's clock, refusing one that does not fit.
pub fn ticks_to_ns(ticks: u64) -> Result<i64, WireError> {
    i64::try_from(ticks)
        .ok()
        .and_then(|t| t.checked_mul(NS_PER_TICK))
        .ok_or_else(|| field("timestamp_ticks", ticks, "beyond 29 000 years of uptime"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hex(bytes: &[u8]) -> String {
        bytes
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect::<Vec<_>>()
            .join(" ")
    }

    fn format_1080p30() -> PvFormat {
        PvFormat::new(1920, 1080, 30).unwrap()
    }

    #[test]
    fn the_default_start_subsystem_message_is_hl2ss_lnm_s_28_bytes() {
        let bytes = MrcOptions::default().start_subsystem_bytes();
        assert_eq!(
            hex(&bytes),
            "07 00 01 00 00 00 00 00 66 66 66 3f 00 00 00 00 00 00 00 00 00 00 00 00 01 00 00 00"
        );
        assert_eq!(
            MrcOptions::parse_start_subsystem(&bytes).unwrap(),
            MrcOptions::default()
        );
    }

    #[test]
    fn the_stop_message_is_0x0b() {
        assert_eq!(PV_STOP_SUBSYSTEM, [0x0B]);
    }

    #[test]
    fn the_1080p30_h264_main_mode_1_configuration_is_the_documented_30_bytes() {
        let config = PvStreamConfig {
            mode: StreamMode::VideoWithPose,
            format: format_1080p30(),
            divisor: 1,
            profile: VideoProfile::H264Main,
            level: LEVEL_DEFAULT,
            bitrate_bps: 1920 * 1080 * 30 * 12 / 75,
            options: vec![(option::GOP_SIZE, 30)],
        };
        let bytes = config.to_bytes().unwrap();
        assert_eq!(
            hex(&bytes),
            "01 80 07 38 04 1e 01 01 ff 00 e0 97 00 01 0a 00 00 00 00 00 00 00 1e 00 00 00 00 00 00 00"
        );
        assert_eq!(PvStreamConfig::parse(&bytes).unwrap(), config);
    }

    #[test]
    fn surgnav_asks_for_realtime_acquisition_no_b_frames_and_a_half_second_gop() {
        let config =
            PvStreamConfig::surgnav(PvFormat::new(640, 360, 30).unwrap(), VideoProfile::H264Main);
        let bytes = config.to_bytes().unwrap();
        assert_eq!(bytes.len(), 14 + 3 * 16);
        // Header: mode 1, 640x360@30, divisor 1, Main, default level, 1 105 920 bit/s, 3 options.
        assert_eq!(
            hex(&bytes[..14]),
            "01 80 02 68 01 1e 01 01 ff 00 e0 10 00 03"
        );
        assert_eq!(
            hex(&bytes[14..]),
            "0a 00 00 00 00 00 00 00 0f 00 00 00 00 00 00 00 \
             09 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 \
             fd ff ff ff ff ff ff ff 00 00 00 00 00 00 00 00"
        );
    }

    #[test]
    fn the_calibration_request_for_1080p30_is_six_bytes() {
        assert_eq!(
            hex(&pv_calibration_request(format_1080p30())),
            "02 80 07 38 04 1e"
        );
    }

    #[test]
    fn rc_clock_commands_are_their_documented_bytes() {
        assert_eq!(hex(&rc_current_qpc()), "18 00 00 00 00");
        assert_eq!(RC_GET_UTC_OFFSET, [0x01]);
    }

    #[test]
    fn formats_the_camera_does_not_offer_are_refused_by_name() {
        for (w, h, fps) in [(1280, 720, 60), (1000, 700, 30), (1920, 1080, 24)] {
            let error = PvFormat::new(w, h, fps).unwrap_err();
            assert_eq!(
                error,
                WireError::UnsupportedFormat {
                    width_px: w,
                    height_px: h,
                    framerate_hz: fps
                }
            );
        }
        for (w, h, fps) in [
            (1280, 720, 30),
            (760, 428, 15),
            (1920, 1080, 5),
            (1504, 846, 60),
        ] {
            assert!(PvFormat::new(w, h, fps).is_ok(), "{w}x{h}@{fps}");
        }
        assert!("1280x720@30".parse::<PvFormat>().is_ok());
        let text = "1280x720@60".parse::<PvFormat>().unwrap_err();
        assert!(text.contains("1280x720@60"), "{text}");
    }

    fn metadata(format: PvFormat) -> PvMetadata {
        PvMetadata {
            focal_length_px: [1000.5, 1001.25],
            principal_point_px: [640.0, 360.5],
            exposure_time_100ns: 80_000,
            exposure_compensation: [1, 2],
            lens_position: 300,
            focus_state: 3,
            iso_speed: 400,
            white_balance: 5000,
            iso_gains: [1.0, 2.0],
            white_balance_gains: [0.5, 0.6, 0.7],
            width_px: format.width_px,
            height_px: format.height_px,
        }
    }

    fn packet(format: PvFormat, au: &[u8], pose: &RowVectorPose) -> (PacketHeader, Bytes) {
        let mut body = au.to_vec();
        body.extend_from_slice(&metadata(format).to_bytes());
        let header = PacketHeader {
            timestamp_ticks: 123_456_789,
            payload_bytes: body.len() as u32,
        };
        body.extend_from_slice(&pose_bytes(pose));
        (header, Bytes::from(body))
    }

    #[test]
    fn a_mode_1_packet_splits_into_access_unit_metadata_and_pose() {
        let format = PvFormat::new(1280, 720, 30).unwrap();
        let mut pose = [0.0f32; 16];
        pose[0] = 1.0;
        pose[5] = 1.0;
        pose[10] = 1.0;
        pose[12] = 0.25;
        pose[15] = 1.0;
        let (header, body) = packet(format, &[0, 0, 0, 1, 9, 0x10, 0xAA], &pose);
        let parsed = PacketHeader::parse(&header.to_bytes(), PacketLimits::pv(format)).unwrap();
        assert_eq!(parsed, header);
        let packet = split_pv_packet(header, body, StreamMode::VideoWithPose, format)
            .unwrap()
            .unwrap();
        assert_eq!(&packet.access_unit[..], &[0, 0, 0, 1, 9, 0x10, 0xAA]);
        assert_eq!(packet.metadata, metadata(format));
        assert_eq!(packet.pose, Some(pose));
        assert_eq!(packet.timestamp_ticks, 123_456_789);
    }

    #[test]
    fn a_packet_with_no_video_bytes_is_skipped() {
        let format = PvFormat::new(1280, 720, 30).unwrap();
        let (header, body) = packet(format, &[], &[0.0; 16]);
        assert_eq!(header.payload_bytes, 80);
        assert_eq!(
            split_pv_packet(header, body, StreamMode::VideoWithPose, format),
            Ok(None)
        );
    }

    #[test]
    fn a_truncated_packet_is_an_error_naming_its_lengths() {
        let format = PvFormat::new(1280, 720, 30).unwrap();
        let (header, body) = packet(format, &[1, 2, 3], &[0.0; 16]);
        let short = body.slice(..body.len() - 1);
        assert_eq!(
            split_pv_packet(header, short, StreamMode::VideoWithPose, format),
            Err(WireError::Length {
                what: "PV packet body",
                expected: 3 + 80 + 64,
                actual: 3 + 80 + 63
            })
        );
        assert!(matches!(
            PacketHeader::parse(&[0; 11], PacketLimits::pv(format)),
            Err(WireError::Length { expected: 12, .. })
        ));
    }

    #[test]
    fn a_payload_over_the_limit_is_refused_before_it_is_read() {
        let format = PvFormat::new(640, 360, 30).unwrap();
        let limits = PacketLimits::pv(format);
        let header = PacketHeader {
            timestamp_ticks: 1,
            payload_bytes: u32::MAX,
        };
        assert_eq!(
            PacketHeader::parse(&header.to_bytes(), limits),
            Err(WireError::TooLarge {
                what: "packet payload",
                actual: u32::MAX as usize,
                limit: limits.max_payload_bytes
            })
        );
    }

    #[test]
    fn metadata_with_nan_intrinsics_or_another_size_is_refused() {
        let format = PvFormat::new(1280, 720, 30).unwrap();
        let mut nan = metadata(format);
        nan.focal_length_px[1] = f32::NAN;
        let error = PvMetadata::parse(&nan.to_bytes(), format).unwrap_err();
        assert!(
            matches!(
                error,
                WireError::Field {
                    field: "PV metadata focal_length_px",
                    ..
                }
            ),
            "{error}"
        );
        let mut other = metadata(format);
        other.width_px = 1920;
        let error = PvMetadata::parse(&other.to_bytes(), format).unwrap_err();
        assert!(error.to_string().contains("1920x720"), "{error}");
    }

    #[test]
    fn calibration_round_trips_and_refuses_nan_distortion() {
        let calibration = PvCalibration {
            focal_length_px: [1000.0, 1000.0],
            principal_point_px: [640.0, 360.0],
            radial_distortion: [0.1, -0.02, 0.003],
            tangential_distortion: [0.001, -0.002],
            projection: [0.0; 16],
            extrinsics: [0.0; 16],
        };
        assert_eq!(
            PvCalibration::parse(&calibration.to_bytes()).unwrap(),
            calibration
        );
        let mut bad = calibration;
        bad.radial_distortion[0] = f32::NAN;
        assert!(PvCalibration::parse(&bad.to_bytes()).is_err());
        assert!(matches!(
            PvCalibration::parse(&[0; 200]),
            Err(WireError::Length {
                expected: 208,
                actual: 200,
                ..
            })
        ));
    }

    #[test]
    fn configurations_with_bad_fields_are_refused_by_field() {
        let config = PvStreamConfig::surgnav(format_1080p30(), VideoProfile::H264Base);
        let mut bytes = config.to_bytes().unwrap();
        bytes[7] = 7;
        assert!(matches!(
            PvStreamConfig::parse(&bytes),
            Err(WireError::Field {
                field: "PV profile",
                ..
            })
        ));
        let bytes = config.to_bytes().unwrap();
        assert!(matches!(
            PvStreamConfig::parse(&bytes[..bytes.len() - 1]),
            Err(WireError::Length { .. })
        ));
    }

    #[test]
    fn qpc_ticks_are_100_ns() {
        assert_eq!(ticks_to_ns(3), Ok(300));
        assert!(ticks_to_ns(u64::MAX).is_err());
    }
}
