//! A fake hl2ss (the HoloLens 2 sensor-streaming app) for the tests of `surgnav-hmd --hl2ss`
//! and `--display hl2ss`: written from hl2ss's byte layouts (`surgnav_hmd::hl2ss::wire` and
//! `umq`), on 127.0.0.1 with one listener per port, one client at a time per port as hl2ss.
//!
//! - Remote configuration: answers the UTC offset and the current QPC time of its own device
//!   clock (100 ns ticks since a made-up boot).
//! - PV: checks the start-subsystem message, answers the calibration request, reads the stream
//!   configuration (recorded), then plays its script for that connection: frames H264-encoded
//!   with OpenH264 (each access unit prefixed with the AUD the HoloLens encoder writes), with
//!   the pose in hl2ss's conventions (row-vector layout, camera looking down −z, metres) and
//!   a QPC capture time [`FakeHl2ss::CAPTURE_DELAY`] before the send; or faults.
//! - Unity message queue: a model of the Unity sample's scene (objects, transforms, colours,
//!   texts), one `u32` answer per message, and every message recorded.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use nalgebra::Isometry3;
use surgnav_core::camera::Intrinsics;
use surgnav_hmd::frames::hl2ss_camera_pose;
use surgnav_hmd::hl2ss::umq::{Command, MESSAGE_HEADER_LEN, Primitive, TargetMode, UnityTransform};
use surgnav_hmd::hl2ss::wire::{
    self, ACCESS_UNIT_DELIMITER, MrcOptions, PV_CONFIG_HEADER_LEN, PacketHeader, PvCalibration,
    PvMetadata, PvStreamConfig, option,
};

/// The pose a fake frame carries.
#[derive(Debug, Clone, Copy)]
pub enum FakePose {
    /// The camera at this `hmd_from_camera` (OpenCV camera frame, mm), sent in hl2ss's form.
    Camera(Isometry3<f64>),
    /// All zero: world tracking lost.
    Lost,
    /// These 16 floats as they are.
    Raw([f32; 16]),
}

/// What the fake sends on a stream connection, in order.
#[derive(Debug, Clone)]
pub enum FakePacket {
    /// A grey frame of the stream's size; its metadata reports `intrinsics` (an autofocus
    /// change) or, when `None`, the configured ones.
    Frame {
        gray: Arc<Vec<u8>>,
        pose: FakePose,
        intrinsics: Option<Intrinsics>,
    },
    /// A packet whose payload is the 80 bytes of metadata alone.
    Empty,
    /// A header announcing this many payload bytes, then nothing more: the connection closes.
    Truncated { payload_bytes: u32 },
    /// Closes the connection.
    Close,
    /// Sends nothing more, keeping the connection open until the client gives up.
    Stall,
}

/// What the fake was sent.
#[derive(Debug, Default)]
pub struct Recorded {
    pub starts: Vec<MrcOptions>,
    pub calibration_requests: Vec<[u8; 6]>,
    pub configs: Vec<PvStreamConfig>,
    pub stops: usize,
    pub clock_probes: usize,
    pub utc_requests: usize,
    /// Frames sent, with the QPC time each carried.
    pub frames_sent: Vec<u64>,
    pub scene: UnityScene,
}

/// One object of the Unity sample's scene.
#[derive(Debug, Clone, PartialEq)]
pub struct UnityObject {
    /// `None`: a text object.
    pub primitive: Option<Primitive>,
    pub active: bool,
    /// `(transform, head-locked)`.
    pub transform: Option<(UnityTransform, bool)>,
    pub rgba: Option<[f32; 4]>,
    pub text: Option<String>,
}

/// The Unity sample's scene as `RemoteUnityScene.cs` keeps it.
#[derive(Debug, Default)]
pub struct UnityScene {
    pub objects: std::collections::BTreeMap<u32, UnityObject>,
    next_key: u32,
    last_created: Option<u32>,
    use_last: bool,
    in_display_list: bool,
    /// Every message, in order.
    pub messages: Vec<Command>,
    /// Display lists completed.
    pub display_lists: usize,
    /// Messages that arrived outside a display list (each costs a Unity frame).
    pub outside_display_lists: usize,
    pub connections: usize,
    pub disconnects: usize,
    pub spoken: Vec<String>,
}

impl UnityScene {
    /// Applies one message; returns the sample's answer.
    fn apply(&mut self, command: Command) -> u32 {
        if !self.in_display_list && !matches!(command, Command::BeginDisplayList) {
            self.outside_display_lists += 1;
        }
        let answer = self.answer(&command);
        self.messages.push(command);
        answer
    }

    fn target(&self, key: u32) -> Option<u32> {
        if self.use_last {
            self.last_created
        } else {
            Some(key)
        }
    }

    fn answer(&mut self, command: &Command) -> u32 {
        let mut create = |primitive| {
            self.next_key += 1;
            let key = self.next_key;
            self.objects.insert(
                key,
                UnityObject {
                    primitive,
                    active: primitive.is_none(),
                    transform: None,
                    rgba: None,
                    text: None,
                },
            );
            self.last_created = Some(key);
            key
        };
        match command {
            Command::CreatePrimitive(p) => return create(Some(*p)),
            Command::CreateText => return create(None),
            Command::BeginDisplayList => self.in_display_list = true,
            Command::EndDisplayList => {
                self.in_display_list = false;
                self.display_lists += 1;
            }
            Command::SetTargetMode(mode) => self.use_last = *mode == TargetMode::UseLast,
            Command::RemoveAll => {
                self.objects.clear();
            }
            Command::Say(text) => self.spoken.push(text.clone()),
            Command::Other { .. } => return 0,
            _ => {
                let key = match command {
                    Command::SetActive { key, .. }
                    | Command::SetWorldTransform { key, .. }
                    | Command::SetLocalTransform { key, .. }
                    | Command::SetColor { key, .. }
                    | Command::SetTexture { key, .. }
                    | Command::SetText { key, .. }
                    | Command::Remove(key) => *key,
                    _ => return 0,
                };
                let Some(key) = self.target(key) else {
                    return 0;
                };
                if let Command::Remove(_) = command {
                    return u32::from(self.objects.remove(&key).is_some());
                }
                let Some(object) = self.objects.get_mut(&key) else {
                    return 0;
                };
                match command {
                    Command::SetActive { active, .. } => object.active = *active,
                    Command::SetWorldTransform { transform, .. } => {
                        object.transform = Some((*transform, false));
                    }
                    Command::SetLocalTransform { transform, .. } => {
                        object.transform = Some((*transform, true));
                    }
                    Command::SetColor { rgba, .. } => object.rgba = Some(*rgba),
                    Command::SetText { text, rgba, .. } => {
                        object.text = Some(text.clone());
                        object.rgba = Some(*rgba);
                    }
                    _ => {}
                }
            }
        }
        1
    }
}

/// How the fake behaves.
#[derive(Debug, Clone)]
pub struct FakeHl2ssConfig {
    /// The camera's calibration (fx, fy, cx, cy and distortion), sent in mode 2 and as every
    /// frame's metadata.
    pub intrinsics: Intrinsics,
    /// One script per stream connection, in order; connections past the last get `Stall`.
    pub scripts: Vec<Vec<FakePacket>>,
    /// Frames per second the script plays at.
    pub fps: f64,
    /// The device clock's reading when the fake starts, 100 ns ticks (its "uptime").
    pub boot_ticks: u64,
}

/// The fake, serving until dropped.
pub struct FakeHl2ss {
    pub rc_port: u16,
    pub pv_port: u16,
    pub umq_port: u16,
    pub recorded: Arc<(Mutex<Recorded>, Condvar)>,
    epoch: Instant,
    boot_ticks: u64,
}

impl FakeHl2ss {
    /// How long before the send a frame was "captured": the camera-to-send delay of the
    /// device (hl2ss users report about 80 ms; any value tests the mapping).
    pub const CAPTURE_DELAY: Duration = Duration::from_millis(40);

    pub fn start(config: FakeHl2ssConfig) -> Self {
        let listen = || TcpListener::bind("127.0.0.1:0").unwrap();
        let (rc, pv, umq) = (listen(), listen(), listen());
        let recorded = Arc::new((Mutex::new(Recorded::default()), Condvar::new()));
        let epoch = Instant::now();
        let fake = Self {
            rc_port: rc.local_addr().unwrap().port(),
            pv_port: pv.local_addr().unwrap().port(),
            umq_port: umq.local_addr().unwrap().port(),
            recorded: Arc::clone(&recorded),
            epoch,
            boot_ticks: config.boot_ticks,
        };
        let clock = DeviceClock {
            epoch,
            boot_ticks: config.boot_ticks,
        };
        spawn("fake-hl2ss-rc", {
            let recorded = Arc::clone(&recorded);
            move || serve_rc(&rc, clock, &recorded)
        });
        spawn("fake-hl2ss-pv", {
            let recorded = Arc::clone(&recorded);
            move || serve_pv(&pv, &config, clock, &recorded)
        });
        spawn("fake-hl2ss-umq", {
            let recorded = Arc::clone(&recorded);
            move || serve_umq(&umq, &recorded)
        });
        fake
    }

    /// The device clock now, ticks.
    pub fn qpc_now(&self) -> u64 {
        DeviceClock {
            epoch: self.epoch,
            boot_ticks: self.boot_ticks,
        }
        .now()
    }

    /// Waits (up to `timeout`) until `check` holds for what was recorded, then returns what it
    /// returned.
    pub fn wait_for<T>(
        &self,
        timeout: Duration,
        mut check: impl FnMut(&Recorded) -> Option<T>,
    ) -> Result<T, String> {
        let (lock, changed) = &*self.recorded;
        let deadline = Instant::now() + timeout;
        let mut recorded = lock.lock().unwrap();
        loop {
            if let Some(value) = check(&recorded) {
                return Ok(value);
            }
            let Some(left) = deadline.checked_duration_since(Instant::now()) else {
                return Err(format!("not seen within {timeout:?}: {recorded:#?}"));
            };
            recorded = changed.wait_timeout(recorded, left).unwrap().0;
        }
    }

    pub fn with_recorded<T>(&self, read: impl FnOnce(&Recorded) -> T) -> T {
        read(&self.recorded.0.lock().unwrap())
    }
}

fn spawn(name: &str, run: impl FnOnce() + Send + 'static) {
    std::thread::Builder::new()
        .name(name.into())
        .spawn(run)
        .unwrap();
}

fn record(recorded: &(Mutex<Recorded>, Condvar), change: impl FnOnce(&mut Recorded)) {
    change(&mut recorded.0.lock().unwrap());
    recorded.1.notify_all();
}

#[derive(Debug, Clone, Copy)]
struct DeviceClock {
    epoch: Instant,
    boot_ticks: u64,
}

impl DeviceClock {
    fn now(&self) -> u64 {
        self.boot_ticks + (self.epoch.elapsed().as_nanos() / 100) as u64
    }
}

fn serve_rc(listener: &TcpListener, clock: DeviceClock, recorded: &(Mutex<Recorded>, Condvar)) {
    for stream in listener.incoming() {
        let Ok(mut stream) = stream else { continue };
        let _ = stream.set_nodelay(true);
        let mut id = [0u8; 1];
        while stream.read_exact(&mut id).is_ok() {
            let answer = match id[0] {
                0x01 => {
                    record(recorded, |r| r.utc_requests += 1);
                    // Any FILETIME offset: the client logs it.
                    133_000_000_000_000_000u64
                }
                0x18 => {
                    let mut source = [0u8; 4];
                    if stream.read_exact(&mut source).is_err() {
                        break;
                    }
                    record(recorded, |r| r.clock_probes += 1);
                    clock.now()
                }
                _ => break,
            };
            if stream.write_all(&answer.to_le_bytes()).is_err() {
                break;
            }
        }
    }
}

fn serve_pv(
    listener: &TcpListener,
    config: &FakeHl2ssConfig,
    clock: DeviceClock,
    recorded: &(Mutex<Recorded>, Condvar),
) {
    let mut scripts = config.scripts.iter();
    for stream in listener.incoming() {
        let Ok(mut stream) = stream else { continue };
        let _ = stream.set_nodelay(true);
        let mut mode = [0u8; 1];
        if stream.read_exact(&mut mode).is_err() {
            continue;
        }
        match mode[0] {
            0x07 => {
                let mut bytes = [0u8; wire::PV_START_LEN];
                bytes[0] = mode[0];
                if stream.read_exact(&mut bytes[1..]).is_ok() {
                    let options = MrcOptions::parse_start_subsystem(&bytes).unwrap();
                    record(recorded, |r| r.starts.push(options));
                }
            }
            0x0B => record(recorded, |r| r.stops += 1),
            0x02 => {
                let mut bytes = [0u8; 6];
                bytes[0] = mode[0];
                if stream.read_exact(&mut bytes[1..]).is_err() {
                    continue;
                }
                record(recorded, |r| r.calibration_requests.push(bytes));
                let _ = stream.write_all(&calibration(&config.intrinsics).to_bytes());
            }
            0x00 | 0x01 => {
                let mut header = [0u8; PV_CONFIG_HEADER_LEN];
                header[0] = mode[0];
                if stream.read_exact(&mut header[1..]).is_err() {
                    continue;
                }
                let mut bytes = header.to_vec();
                bytes.resize(
                    PV_CONFIG_HEADER_LEN + PvStreamConfig::options_len(&header),
                    0,
                );
                if stream
                    .read_exact(&mut bytes[PV_CONFIG_HEADER_LEN..])
                    .is_err()
                {
                    continue;
                }
                let Ok(stream_config) = PvStreamConfig::parse(&bytes) else {
                    // hl2ss drops a connection it cannot serve.
                    continue;
                };
                record(recorded, |r| r.configs.push(stream_config.clone()));
                let script = scripts
                    .next()
                    .cloned()
                    .unwrap_or_else(|| vec![FakePacket::Stall]);
                play(
                    &mut stream,
                    &stream_config,
                    &script,
                    config,
                    clock,
                    recorded,
                );
            }
            _ => {}
        }
    }
}

fn calibration(intrinsics: &Intrinsics) -> PvCalibration {
    let coefficients = match intrinsics.distortion() {
        surgnav_core::camera::Distortion::RadialTangential(d) => [d.k1, d.k2, d.k3, d.p1, d.p2],
        surgnav_core::camera::Distortion::None => [0.0; 5],
    };
    PvCalibration {
        focal_length_px: intrinsics.focal_px().map(|v| v as f32),
        principal_point_px: intrinsics.principal_point_px().map(|v| v as f32),
        radial_distortion: [
            coefficients[0] as f32,
            coefficients[1] as f32,
            coefficients[2] as f32,
        ],
        tangential_distortion: [coefficients[3] as f32, coefficients[4] as f32],
        projection: [0.0; 16],
        extrinsics: [0.0; 16],
    }
}

fn metadata(intrinsics: &Intrinsics) -> PvMetadata {
    PvMetadata {
        focal_length_px: intrinsics.focal_px().map(|v| v as f32),
        principal_point_px: intrinsics.principal_point_px().map(|v| v as f32),
        exposure_time_100ns: 100_000,
        exposure_compensation: [0, 0],
        lens_position: 500,
        focus_state: 3,
        iso_speed: 200,
        white_balance: 5000,
        iso_gains: [1.0, 1.0],
        white_balance_gains: [1.0, 1.0, 1.0],
        width_px: intrinsics.width_px() as u16,
        height_px: intrinsics.height_px() as u16,
    }
}

/// An H264 encoder that honours the configuration's GOP (keyframe period).
pub fn encoder(config: &PvStreamConfig) -> openh264::encoder::Encoder {
    use openh264::encoder::{
        BitRate, Encoder, EncoderConfig, FrameRate, IntraFramePeriod, RateControlMode,
    };
    let gop = config
        .options
        .iter()
        .find(|(key, _)| *key == option::GOP_SIZE)
        .map_or(30, |(_, v)| *v as u32);
    let encoder_config = EncoderConfig::new()
        // Well above hl2ss's rule, so compression costs the markers little.
        .bitrate(BitRate::from_bps(config.bitrate_bps.saturating_mul(4)))
        .max_frame_rate(FrameRate::from_hz(config.frame_rate_hz() as f32))
        .rate_control_mode(RateControlMode::Bitrate)
        .intra_frame_period(IntraFramePeriod::from_num_frames(gop))
        .skip_frames(false);
    Encoder::with_api_config(openh264::OpenH264API::from_source(), encoder_config).unwrap()
}

/// One grey frame as the HoloLens encoder's access unit: AUD, then OpenH264's NAL units.
pub fn encode_gray(
    encoder: &mut openh264::encoder::Encoder,
    gray: &[u8],
    width: usize,
    height: usize,
) -> Vec<u8> {
    let mut yuv = gray.to_vec();
    yuv.resize(width * height * 3 / 2, 128);
    let source = openh264::formats::YUVBuffer::from_vec(yuv, width, height);
    let mut access_unit = ACCESS_UNIT_DELIMITER.to_vec();
    encoder.encode(&source).unwrap().write_vec(&mut access_unit);
    access_unit
}

fn play(
    stream: &mut TcpStream,
    stream_config: &PvStreamConfig,
    script: &[FakePacket],
    config: &FakeHl2ssConfig,
    clock: DeviceClock,
    recorded: &(Mutex<Recorded>, Condvar),
) {
    let (width, height) = (
        config.intrinsics.width_px() as usize,
        config.intrinsics.height_px() as usize,
    );
    let mut encoder = encoder(stream_config);
    let period = Duration::from_secs_f64(1.0 / config.fps);
    let start = Instant::now();
    let delay_ticks = (FakeHl2ss::CAPTURE_DELAY.as_nanos() / 100) as u64;
    for (index, packet) in script.iter().enumerate() {
        // The camera's frame clock.
        if let Some(wait) = (start + period * index as u32).checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        // Encoded first, then stamped: the delay between the stamp and the send is the
        // device's alone (`CAPTURE_DELAY`), not this machine's encoder.
        let encoded = match packet {
            FakePacket::Frame { gray, .. } => Some(encode_gray(&mut encoder, gray, width, height)),
            _ => None,
        };
        let timestamp_ticks = clock.now() - delay_ticks;
        let mut bytes = Vec::new();
        match packet {
            FakePacket::Frame {
                pose, intrinsics, ..
            } => {
                let mut payload = encoded.unwrap_or_default();
                let reported = intrinsics.as_ref().unwrap_or(&config.intrinsics);
                payload.extend_from_slice(&metadata(reported).to_bytes());
                let header = PacketHeader {
                    timestamp_ticks,
                    payload_bytes: payload.len() as u32,
                };
                bytes.extend_from_slice(&header.to_bytes());
                bytes.extend_from_slice(&payload);
                let pose = match pose {
                    FakePose::Camera(hmd_from_camera) => hl2ss_camera_pose(hmd_from_camera),
                    FakePose::Lost => [0.0; 16],
                    FakePose::Raw(raw) => *raw,
                };
                bytes.extend_from_slice(&wire::pose_bytes(&pose));
                record(recorded, |r| r.frames_sent.push(timestamp_ticks));
            }
            FakePacket::Empty => {
                let header = PacketHeader {
                    timestamp_ticks,
                    payload_bytes: wire::PV_METADATA_LEN as u32,
                };
                bytes.extend_from_slice(&header.to_bytes());
                bytes.extend_from_slice(&metadata(&config.intrinsics).to_bytes());
                bytes.extend_from_slice(&[0u8; wire::POSE_LEN]);
            }
            FakePacket::Truncated { payload_bytes } => {
                let header = PacketHeader {
                    timestamp_ticks,
                    payload_bytes: *payload_bytes,
                };
                let _ = stream.write_all(&header.to_bytes());
                let _ = stream.write_all(&[0u8; 16]);
                return;
            }
            FakePacket::Close => return,
            FakePacket::Stall => {
                // Until the client closes its end.
                let mut sink = [0u8; 64];
                while matches!(stream.read(&mut sink), Ok(n) if n > 0) {}
                return;
            }
        }
        if stream.write_all(&bytes).is_err() {
            return;
        }
    }
    let mut sink = [0u8; 64];
    while matches!(stream.read(&mut sink), Ok(n) if n > 0) {}
}

fn serve_umq(listener: &TcpListener, recorded: &(Mutex<Recorded>, Condvar)) {
    for stream in listener.incoming() {
        let Ok(mut stream) = stream else { continue };
        let _ = stream.set_nodelay(true);
        record(recorded, |r| r.scene.connections += 1);
        loop {
            let mut header = [0u8; MESSAGE_HEADER_LEN];
            if stream.read_exact(&mut header).is_err() {
                break;
            }
            let id = u32::from_le_bytes([header[0], header[1], header[2], header[3]]);
            let size = u32::from_le_bytes([header[4], header[5], header[6], header[7]]) as usize;
            let mut params = vec![0u8; size];
            if stream.read_exact(&mut params).is_err() {
                break;
            }
            let command = Command::decode(id, &params).unwrap_or(Command::Other { id, params });
            let mut answer = 0;
            record(recorded, |r| answer = r.scene.apply(command));
            if stream.write_all(&answer.to_le_bytes()).is_err() {
                break;
            }
        }
        // The sample's MSG_Disconnect resets its queue; objects stay.
        record(recorded, |r| {
            r.scene.disconnects += 1;
            r.scene.in_display_list = false;
            r.scene.use_last = false;
        });
    }
}
