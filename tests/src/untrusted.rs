//! Every decoder of bytes that reach the server from outside, as a function of the bytes
//! alone: what a headset sends (control messages, datagrams, camera frames and their images),
//! what the server reads back from disk (session and device records), what an OpenIGTLink
//! peer sends, and what an operator gives it (application files, meshes, landmark files,
//! pose files, MCAP recordings to replay).
//!
//! Each target must answer any input with a value or an error: never a panic, never a hang.
//! `tests/tests/untrusted_input.rs` runs every target over valid seeds and thousands of
//! deterministic mutations of them on the stable toolchain, in the ordinary test suite; a
//! fuzzer (cargo-fuzz's libFuzzer, on a nightly toolchain) can drive the same functions.

use std::io::Write;
use std::path::Path;

use prost::Message;
use surgnav_core::camera::Intrinsics;
use surgnav_core::frame::{CameraFrame, HeadPose};
use surgnav_core::session::{CaptureLandmark, SessionNotice, StartCalibration};
use surgnav_core::update::TrackingUpdate;
use surgnav_proto::v1;

/// A decoder of outside bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Target {
    /// A headset's control stream message and every domain value in it.
    HeadsetControl,
    /// A headset's datagram (head pose, clock probe) or the server's (tracking update).
    Datagram,
    /// A camera frame message through its domain conversion and its image decode.
    CameraFrame,
    /// Image bytes as a frame's JPEG or PNG payload.
    FrameImage,
    /// An application file.
    Application,
    /// A mesh file, by extension.
    Mesh(&'static str),
    /// A landmark file, by extension.
    Points(&'static str),
    /// A session file read back at start.
    SessionRecord,
    /// A device file read back at start.
    DeviceRecord,
    /// An MCAP recording read whole, as replay and `surgnav recording` read one, with every
    /// recorded update decoded.
    Recording,
    /// What an OpenIGTLink peer sends, as the server's stream decoder takes it.
    OpenIgtLink,
    /// A tracked pose file given to the offline calibrations, by extension.
    Poses(&'static str),
    /// A lab's marker dictionary file (OpenCV's), as an application names it, through to the
    /// detector's dictionary.
    Dictionary,
}

impl Target {
    pub const ALL: [Target; 18] = [
        Target::HeadsetControl,
        Target::Datagram,
        Target::CameraFrame,
        Target::FrameImage,
        Target::Application,
        Target::Mesh("obj"),
        Target::Mesh("stl"),
        Target::Mesh("ply"),
        Target::Points("csv"),
        Target::Points("fcsv"),
        Target::Points("mrk.json"),
        Target::SessionRecord,
        Target::DeviceRecord,
        Target::Recording,
        Target::OpenIgtLink,
        Target::Poses("csv"),
        Target::Poses("jsonl"),
        Target::Dictionary,
    ];

    /// The target's name, as its fuzz target (`fuzz/fuzz_targets/<name>.rs`) is called.
    pub fn name(self) -> String {
        match self {
            Target::HeadsetControl => "headset_control".into(),
            Target::Datagram => "datagram".into(),
            Target::CameraFrame => "camera_frame".into(),
            Target::FrameImage => "frame_image".into(),
            Target::Application => "application".into(),
            Target::Mesh(extension) => format!("mesh_{extension}"),
            Target::Points(extension) => format!("points_{}", extension.replace('.', "_")),
            Target::SessionRecord => "session_record".into(),
            Target::DeviceRecord => "device_record".into(),
            Target::Recording => "recording".into(),
            Target::OpenIgtLink => "openigtlink".into(),
            Target::Poses(extension) => format!("poses_{extension}"),
            Target::Dictionary => "dictionary".into(),
        }
    }

    /// Decodes `bytes` as this target does; `scratch` is a folder for the targets that read
    /// files. Returns whether the input was accepted (for the corpus test's counts).
    pub fn run(self, bytes: &[u8], scratch: &Path) -> bool {
        match self {
            Target::HeadsetControl => headset_control(bytes),
            Target::Datagram => datagram(bytes),
            Target::CameraFrame => camera_frame(bytes),
            Target::FrameImage => frame_image(bytes),
            Target::Application => application(bytes, scratch),
            Target::Mesh(extension) => mesh(bytes, scratch, extension),
            Target::Points(extension) => points(bytes, scratch, extension),
            Target::SessionRecord => session_record(bytes, scratch),
            Target::DeviceRecord => device_record(bytes, scratch),
            Target::Recording => recording(bytes),
            Target::OpenIgtLink => open_igt_link(bytes),
            Target::Poses(extension) => poses(bytes, scratch, extension),
            Target::Dictionary => dictionary(bytes),
        }
    }
}

fn headset_control(bytes: &[u8]) -> bool {
    use v1::control_message::Message as M;
    use v1::headset_command::Command as C;
    let Ok(message) = v1::ControlMessage::decode(bytes) else {
        return false;
    };
    match message.message {
        Some(M::Hello(hello)) => {
            let _ = surgnav_core::session::check_device_id(&hello.device_id);
            hello
                .cameras
                .iter()
                .filter_map(|c| c.intrinsics.as_ref())
                .all(|k| Intrinsics::try_from(k).is_ok())
        }
        Some(M::Command(command)) => match command.command {
            Some(C::StartCalibration(r)) => StartCalibration::try_from(&r).is_ok(),
            Some(C::CaptureLandmark(r)) => CaptureLandmark::try_from(&r).is_ok(),
            Some(C::VerifyLandmark(r)) => CaptureLandmark::try_from(&r).is_ok(),
            Some(C::NudgeRegistration(r)) => surgnav_core::session::Nudge::try_from(&r).is_ok(),
            Some(_) => true,
            None => false,
        },
        Some(M::Tracking(update)) => TrackingUpdate::try_from(&update).is_ok(),
        Some(M::Notice(notice)) => SessionNotice::try_from(&notice).is_ok(),
        Some(_) => true,
        None => false,
    }
}

fn datagram(bytes: &[u8]) -> bool {
    use v1::datagram::Payload;
    match v1::Datagram::decode(bytes).map(|d| d.payload) {
        Ok(Some(Payload::HeadPose(pose))) => HeadPose::try_from(&pose).is_ok(),
        Ok(Some(Payload::Tracking(update))) => TrackingUpdate::try_from(&update).is_ok(),
        Ok(Some(_)) => true,
        _ => false,
    }
}

fn camera_frame(bytes: &[u8]) -> bool {
    let Ok(wire) = v1::CameraFrame::decode(bytes) else {
        return false;
    };
    let Ok(frame) = CameraFrame::try_from(wire) else {
        return false;
    };
    surgnav_vision::to_gray(&frame.image).is_ok()
}

/// The bytes as a frame's payload, in the encoding their magic names (JPEG otherwise), of the
/// size their header declares (64x48 when it declares none): the header check, then the
/// decoder, as the server runs them.
fn frame_image(bytes: &[u8]) -> bool {
    use surgnav_core::frame::{FrameImage, ImageEncoding, PixelFormat, header};
    let encoding = if bytes.starts_with(b"\x89PNG") {
        ImageEncoding::Png
    } else {
        ImageEncoding::Jpeg
    };
    let (width_px, height_px) = header::declared_size(encoding, bytes)
        .ok()
        .flatten()
        .unwrap_or((64, 48));
    let Ok(image) = FrameImage::new(
        PixelFormat::Gray8,
        encoding,
        width_px,
        height_px,
        bytes::Bytes::copy_from_slice(bytes),
    ) else {
        return false;
    };
    surgnav_vision::to_gray(&image).is_ok()
}

fn write(path: &Path, bytes: &[u8]) {
    // A scratch file the test owns: a failure here is the test's, not the target's.
    let mut file = std::fs::File::create(path).expect("scratch file");
    file.write_all(bytes).expect("scratch file");
}

/// The bytes as an application file beside the examples (so that the minimal example's mesh
/// resolves, and mutants of its file names reach the mesh loaders).
fn application(bytes: &[u8], _scratch: &Path) -> bool {
    // Text only: a file that is not UTF-8 is refused before parsing, as `load` does.
    let Ok(text) = std::str::from_utf8(bytes) else {
        return false;
    };
    let origin = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/examples/fuzzed.toml");
    surgnav_config::parse_str(text, &origin).is_ok()
}

fn mesh(bytes: &[u8], scratch: &Path, extension: &str) -> bool {
    let path = scratch.join(format!("mesh.{extension}"));
    write(&path, bytes);
    surgnav_config::mesh::load_mesh(&path).is_ok()
}

fn points(bytes: &[u8], scratch: &Path, extension: &str) -> bool {
    let path = scratch.join(format!("points.{extension}"));
    write(&path, bytes);
    surgnav_config::read_points(&path, surgnav_config::Convention::Lps).is_ok()
}

fn session_record(bytes: &[u8], scratch: &Path) -> bool {
    let store = surgnav_server::session::store::SessionStore::new(scratch);
    let Ok(path) = store.path("default") else {
        return false;
    };
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).expect("scratch folder");
    }
    write(&path, bytes);
    let Ok(Some(record)) = store.load("default") else {
        return false;
    };
    // What a restart does with it: every check of the restore.
    static APPLICATION: std::sync::OnceLock<std::sync::Arc<surgnav_config::Application>> =
        std::sync::OnceLock::new();
    let application = APPLICATION
        .get_or_init(|| std::sync::Arc::new(minimal_application()))
        .clone();
    let mut session = surgnav_engine::session::NavigationSession::new(
        "default",
        application,
        surgnav_engine::session::SessionConfig::default(),
    );
    session
        .restore(record, &std::collections::BTreeMap::new())
        .is_ok()
}

fn recording(bytes: &[u8]) -> bool {
    use surgnav_recording::{Entry, RecordingReader};
    let mut accepted = true;
    for entry in RecordingReader::new(bytes) {
        match entry {
            Ok(Entry::Update { wire, .. }) => {
                accepted &= surgnav_server::recording::decode_update(&wire).is_ok();
            }
            Ok(_) => {}
            Err(_) => accepted = false,
        }
    }
    accepted
}

fn open_igt_link(bytes: &[u8]) -> bool {
    let mut decoder = surgnav_igtl::Decoder::new(surgnav_igtl::DEFAULT_MAX_BODY_BYTES);
    decoder.push(bytes);
    loop {
        match decoder.next_message() {
            Ok(Some(_)) => {}
            Ok(None) => return decoder.finish().is_ok(),
            Err(_) => return false,
        }
    }
}

fn poses(bytes: &[u8], scratch: &Path, extension: &str) -> bool {
    let path = scratch.join(format!("poses.{extension}"));
    write(&path, bytes);
    surgnav_operator::pose_file::read_poses(&path, None).is_ok()
}

fn dictionary(bytes: &[u8]) -> bool {
    let Ok(text) = std::str::from_utf8(bytes) else {
        return false;
    };
    match surgnav_config::CustomDictionary::from_opencv_yaml("fuzzed", text) {
        Ok(dictionary) => surgnav_vision::detect::opencv_custom_dictionary(&dictionary).is_ok(),
        Err(_) => false,
    }
}

fn device_record(bytes: &[u8], scratch: &Path) -> bool {
    let store = surgnav_server::devices::DeviceStore::new(scratch);
    let Ok(path) = store.path("hl2-a") else {
        return false;
    };
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).expect("scratch folder");
    }
    write(&path, bytes);
    matches!(store.load("hl2-a"), Ok(Some(_)))
}

/// The example application every record target is checked against.
pub fn minimal_application() -> surgnav_config::Application {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/examples/minimal.toml");
    surgnav_config::load(&path).expect("the minimal example loads")
}
