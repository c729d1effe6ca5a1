//! A V4L2 webcam (Linux) as the headset camera, for lab set-ups and demos
//! without a headset: capture through the `linuxvideo` crate (V4L2 ioctls,
//! memory-mapped streaming I/O), any format of [`super::convert`] converted
//! to grey.
//!
//! A webcam knows neither its intrinsics nor its pose:
//! - intrinsics come from a calibration file (the `{"intrinsics": …,
//!   "distortion": …}` object of `proto/sequence/FORMAT.md`, as in a sequence's
//!   `reported_intrinsics`) or, uncalibrated, from a horizontal field of
//!   view (no distortion: fine for trying things out, not for accuracy);
//!   with a file, the capture size is the calibration's;
//! - every frame is sent with the identity `hmd_from_camera`: the headset's
//!   world is the camera frame, so poses come back in camera coordinates
//!   (a fixed camera: its world does not move).
//!
//! Frames are stamped when the streaming loop takes them. The newest
//! filled buffer wins: buffers that waited while the loop was busy are
//! handed back unread. A camera that sends nothing for
//! [`FRAME_WAIT`] is an error, not a hang.

use std::path::{Path, PathBuf};
use std::time::Duration;

use bytes::Bytes;
use linuxvideo::format::{PixFormat, PixelFormat};
use linuxvideo::stream::ReadStream;
use linuxvideo::{BufType, CapabilityFlags, Device, Fract};
use nalgebra::Isometry3;
use serde::Deserialize;
use surgnav_core::camera::Intrinsics;
use surgnav_sequence::records::{DistortionRecord, IntrinsicsRecord, intrinsics_from_records};

use super::convert::{CaptureFormat, ConvertError, to_gray};
use super::{CameraSource, CameraSpec, CapturedFrame, SourceError};

/// The longest a frame may take to come.
pub const FRAME_WAIT: Duration = Duration::from_secs(2);

/// Where a webcam's intrinsics come from.
#[derive(Debug, Clone, PartialEq)]
pub enum WebcamIntrinsics {
    /// A calibration file: `{"intrinsics": {"width_px", "height_px",
    /// "fx_px", "fy_px", "cx_px", "cy_px"}, "distortion": {"model": …}}`
    /// (`distortion` may be left out: none). Fixes the capture size.
    File(PathBuf),
    /// Uncalibrated: a pinhole of this horizontal field of view, degrees,
    /// centred, without distortion, at the capture size.
    HorizontalFovDeg(f64),
}

/// How to open a webcam.
#[derive(Debug, Clone, PartialEq)]
pub struct WebcamOptions {
    /// The device node, e.g. `/dev/video0`.
    pub device: PathBuf,
    pub intrinsics: WebcamIntrinsics,
    /// The pixel format; `None`: the first the device offers in
    /// [`CaptureFormat::PREFERENCE`] order.
    pub format: Option<CaptureFormat>,
    /// Capture size, px. With a calibration file it must be the file's (or
    /// left out); with a field of view, `None` keeps the device's current
    /// size.
    pub size_px: Option<(u32, u32)>,
    /// Frame rate to ask the driver for; `None` keeps the device's.
    pub fps: Option<f64>,
}

impl WebcamOptions {
    pub fn new(device: impl Into<PathBuf>, intrinsics: WebcamIntrinsics) -> Self {
        Self {
            device: device.into(),
            intrinsics,
            format: None,
            size_px: None,
            fps: None,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum WebcamError {
    #[error("no such device {}", device.display())]
    NoSuchDevice { device: PathBuf },
    #[error("cannot open {}: {source}", device.display())]
    Open {
        device: PathBuf,
        source: std::io::Error,
    },
    #[error("{} is not a V4L2 device (VIDIOC_QUERYCAP: {source})", device.display())]
    NotV4l2 {
        device: PathBuf,
        source: std::io::Error,
    },
    #[error("{} ({card}, driver {driver}) is not a capture device (a webcam's metadata node, an output or a multi-planar device); its capabilities: {capabilities}", device.display())]
    NotCapture {
        device: PathBuf,
        card: String,
        driver: String,
        capabilities: String,
    },
    #[error("{} ({card}) has no streaming I/O", device.display())]
    NoStreaming { device: PathBuf, card: String },
    #[error("{} offers none of the formats this source converts ({known}); it offers {offered}", device.display())]
    NoUsableFormat {
        device: PathBuf,
        known: String,
        offered: String,
    },
    #[error("{}: {what}: {source}", device.display())]
    Device {
        device: PathBuf,
        what: &'static str,
        source: std::io::Error,
    },
    #[error("{}: asked for {asked}, the driver set {got}", device.display())]
    FormatRefused {
        device: PathBuf,
        asked: String,
        got: String,
    },
    #[error("intrinsics file {}: {message}", path.display())]
    IntrinsicsFile { path: PathBuf, message: String },
    #[error(
        "the intrinsics are for {intrinsics_width_px}x{intrinsics_height_px}, the capture size asked is {width_px}x{height_px}"
    )]
    SizeMismatch {
        intrinsics_width_px: u32,
        intrinsics_height_px: u32,
        width_px: u32,
        height_px: u32,
    },
    #[error("intrinsics: {0}")]
    Intrinsics(#[from] surgnav_core::camera::IntrinsicsError),
    #[error("{}: capturing: {source}", device.display())]
    Capture {
        device: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: no frame within {waited:?}", device.display())]
    NoFrame { device: PathBuf, waited: Duration },
    #[error("{}: {source}", device.display())]
    Convert {
        device: PathBuf,
        source: ConvertError,
    },
}

impl From<WebcamError> for SourceError {
    fn from(error: WebcamError) -> Self {
        SourceError::Webcam(Box::new(error))
    }
}

/// A calibration file's content.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CalibrationFile {
    intrinsics: IntrinsicsRecord,
    #[serde(default = "no_distortion")]
    distortion: DistortionRecord,
}

fn no_distortion() -> DistortionRecord {
    DistortionRecord::None
}

/// Reads a calibration file (see [`WebcamIntrinsics::File`]).
pub fn read_intrinsics_file(path: &Path) -> Result<Intrinsics, WebcamError> {
    let error = |message: String| WebcamError::IntrinsicsFile {
        path: path.to_owned(),
        message,
    };
    let text = std::fs::read_to_string(path).map_err(|e| error(e.to_string()))?;
    let file: CalibrationFile = serde_json::from_str(&text).map_err(|e| error(e.to_string()))?;
    intrinsics_from_records(&file.intrinsics, &file.distortion).map_err(|e| error(e.to_string()))
}

/// A webcam streaming (see the module documentation).
pub struct WebcamSource {
    camera: CameraSpec,
    device_path: PathBuf,
    format: CaptureFormat,
    stride_bytes: usize,
    frame_rate_hz: Option<f64>,
    stream: ReadStream,
    /// The newest buffer's bytes (its used part).
    scratch: Vec<u8>,
}

impl std::fmt::Debug for WebcamSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WebcamSource")
            .field("camera", &self.camera)
            .field("device", &self.device_path)
            .field("format", &self.format)
            .finish_non_exhaustive()
    }
}

impl WebcamSource {
    /// Opens the device, checks it can capture, sets the format, size and
    /// rate, and starts streaming.
    pub fn open(options: &WebcamOptions) -> Result<Self, WebcamError> {
        let device_path = options.device.clone();
        // The lens first: a bad file or angle is reported without a camera.
        let lens = Lens::of(&options.intrinsics)?;
        if let (Some(lens_size), Some(size)) = (lens.size_px(), options.size_px) {
            if lens_size != size {
                return Err(WebcamError::SizeMismatch {
                    intrinsics_width_px: lens_size.0,
                    intrinsics_height_px: lens_size.1,
                    width_px: size.0,
                    height_px: size.1,
                });
            }
        }
        let device = open_capture_device(&device_path)?;
        let on_device = |what: &'static str| {
            let device = device_path.clone();
            move |source| WebcamError::Device {
                device,
                what,
                source,
            }
        };
        let offered = device
            .formats(BufType::VIDEO_CAPTURE)
            .map(|d| d.map(|d| d.pixel_format().as_fourcc()))
            .collect::<Result<Vec<[u8; 4]>, _>>()
            .map_err(on_device("listing its formats"))?;
        let format = choose_format(&device_path, options.format, &offered)?;
        let current = match device
            .format(BufType::VIDEO_CAPTURE)
            .map_err(on_device("reading its format"))?
        {
            linuxvideo::format::Format::VideoCapture(pix) => Some((pix.width(), pix.height())),
            _ => None,
        };
        let Some((width_px, height_px)) = lens.size_px().or(options.size_px).or(current) else {
            return Err(WebcamError::FormatRefused {
                device: device_path,
                asked: "a single-planar capture format".to_owned(),
                got: "another kind".to_owned(),
            });
        };
        let asked = PixFormat::new(
            width_px,
            height_px,
            PixelFormat::from_fourcc(format.fourcc()),
        );
        let capture = device
            .video_capture(asked)
            .map_err(on_device("setting the format"))?;
        let set = capture.format();
        if (set.width(), set.height(), set.pixel_format().as_fourcc())
            != (width_px, height_px, format.fourcc())
        {
            return Err(WebcamError::FormatRefused {
                device: device_path,
                asked: format!("{format} {width_px}x{height_px}"),
                got: format!(
                    "{} {}x{}",
                    String::from_utf8_lossy(&set.pixel_format().as_fourcc()),
                    set.width(),
                    set.height()
                ),
            });
        }
        let stride_bytes = set.bytes_per_line() as usize;
        let frame_rate_hz = match options.fps {
            Some(fps) => {
                // V4L2 takes a frame interval; webcams offer whole frames
                // per second.
                let fps = fps.round().clamp(1.0, 1000.0) as u32;
                let interval = capture
                    .set_frame_interval(Fract::new(1, fps))
                    .map_err(on_device("setting the frame rate"))?;
                (interval.numerator() > 0)
                    .then(|| f64::from(interval.denominator()) / f64::from(interval.numerator()))
            }
            None => None,
        };
        let intrinsics = lens.at(width_px, height_px)?;
        let stream = capture
            .into_stream()
            .map_err(on_device("starting the stream"))?;
        Ok(Self {
            camera: CameraSpec {
                camera_id: 0,
                name: format!("webcam {}", device_path.display()),
                intrinsics,
            },
            format,
            stride_bytes,
            frame_rate_hz,
            stream,
            scratch: Vec::new(),
            device_path,
        })
    }

    /// The pixel format captured.
    pub fn format(&self) -> CaptureFormat {
        self.format
    }

    /// Whether a filled buffer is ready within `wait`.
    fn frame_ready(&self, wait: Duration) -> Result<bool, WebcamError> {
        use rustix::event::{PollFd, PollFlags, Timespec, poll};
        let timeout = Timespec {
            tv_sec: i64::try_from(wait.as_secs()).unwrap_or(i64::MAX),
            tv_nsec: i64::from(wait.subsec_nanos()),
        };
        let mut fds = [PollFd::new(&self.stream, PollFlags::IN)];
        poll(&mut fds, Some(&timeout))
            .map(|ready| ready > 0)
            .map_err(|e| WebcamError::Capture {
                device: self.device_path.clone(),
                source: e.into(),
            })
    }
}

/// The intrinsics, before the capture size is known.
enum Lens {
    Calibrated(Intrinsics),
    HorizontalFovDeg(f64),
}

impl Lens {
    fn of(intrinsics: &WebcamIntrinsics) -> Result<Self, WebcamError> {
        Ok(match intrinsics {
            WebcamIntrinsics::File(path) => Lens::Calibrated(read_intrinsics_file(path)?),
            WebcamIntrinsics::HorizontalFovDeg(fov_deg) => {
                // Checked now, at a typical size.
                Intrinsics::from_horizontal_fov(640, 480, *fov_deg)?;
                Lens::HorizontalFovDeg(*fov_deg)
            }
        })
    }

    fn size_px(&self) -> Option<(u32, u32)> {
        match self {
            Lens::Calibrated(k) => Some((k.width_px(), k.height_px())),
            Lens::HorizontalFovDeg(_) => None,
        }
    }

    fn at(self, width_px: u32, height_px: u32) -> Result<Intrinsics, WebcamError> {
        match self {
            Lens::Calibrated(k) => Ok(k),
            Lens::HorizontalFovDeg(fov_deg) => Ok(Intrinsics::from_horizontal_fov(
                width_px, height_px, fov_deg,
            )?),
        }
    }
}

/// Opens `path` and checks it is a single-planar V4L2 capture device with
/// streaming I/O.
pub fn open_capture_device(path: &Path) -> Result<Device, WebcamError> {
    let device = Device::open(path).map_err(|source| {
        if source.kind() == std::io::ErrorKind::NotFound {
            WebcamError::NoSuchDevice {
                device: path.to_owned(),
            }
        } else if rustix::io::Errno::from_io_error(&source) == Some(rustix::io::Errno::NOTTY) {
            // It opened, but does not answer VIDIOC_QUERYCAP.
            WebcamError::NotV4l2 {
                device: path.to_owned(),
                source,
            }
        } else {
            WebcamError::Open {
                device: path.to_owned(),
                source,
            }
        }
    })?;
    let caps = device
        .capabilities()
        .map_err(|source| WebcamError::NotV4l2 {
            device: path.to_owned(),
            source,
        })?;
    let flags = caps.device_capabilities();
    if !flags.contains(CapabilityFlags::VIDEO_CAPTURE) {
        return Err(WebcamError::NotCapture {
            device: path.to_owned(),
            card: caps.card().to_owned(),
            driver: caps.driver().to_owned(),
            capabilities: format!("{flags:?}"),
        });
    }
    if !flags.contains(CapabilityFlags::STREAMING) {
        return Err(WebcamError::NoStreaming {
            device: path.to_owned(),
            card: caps.card().to_owned(),
        });
    }
    Ok(device)
}

/// The format to capture: the one asked for if offered, else the first
/// offered in preference order.
fn choose_format(
    device: &Path,
    asked: Option<CaptureFormat>,
    offered: &[[u8; 4]],
) -> Result<CaptureFormat, WebcamError> {
    let candidates: &[CaptureFormat] = match &asked {
        Some(format) => std::slice::from_ref(format),
        None => &CaptureFormat::PREFERENCE,
    };
    candidates
        .iter()
        .copied()
        .find(|f| offered.contains(&f.fourcc()))
        .ok_or_else(|| WebcamError::NoUsableFormat {
            device: device.to_owned(),
            known: candidates
                .iter()
                .map(ToString::to_string)
                .collect::<Vec<_>>()
                .join(", "),
            offered: if offered.is_empty() {
                "none".to_owned()
            } else {
                offered
                    .iter()
                    .map(|f| String::from_utf8_lossy(f).into_owned())
                    .collect::<Vec<_>>()
                    .join(", ")
            },
        })
}

impl CameraSource for WebcamSource {
    fn camera(&self) -> &CameraSpec {
        &self.camera
    }

    fn frame_rate_hz(&self) -> Option<f64> {
        self.frame_rate_hz
    }

    /// Waits (at most [`FRAME_WAIT`]) for the camera's next frame; never
    /// ends on its own.
    fn next_frame(&mut self, now_ns: i64) -> Result<Option<CapturedFrame>, SourceError> {
        if !self.frame_ready(FRAME_WAIT)? {
            return Err(WebcamError::NoFrame {
                device: self.device_path.clone(),
                waited: FRAME_WAIT,
            }
            .into());
        }
        let capture_error = |device: &Path| {
            let device = device.to_owned();
            move |source| WebcamError::Capture { device, source }
        };
        // Copy the buffer out (cheap next to converting it), and again if a
        // newer one was filled meanwhile: only the newest is converted.
        let scratch = &mut self.scratch;
        loop {
            self.stream
                .dequeue(|buffer| {
                    scratch.clear();
                    scratch.extend_from_slice(&buffer);
                    Ok(())
                })
                .map_err(capture_error(&self.device_path))?;
            if self
                .stream
                .will_block()
                .map_err(capture_error(&self.device_path))?
            {
                break;
            }
        }
        let (width_px, height_px) = (
            self.camera.intrinsics.width_px(),
            self.camera.intrinsics.height_px(),
        );
        let gray = to_gray(
            self.format,
            width_px,
            height_px,
            self.stride_bytes,
            &self.scratch,
        )
        .map_err(|source| WebcamError::Convert {
            device: self.device_path.clone(),
            source,
        })?;
        Ok(Some(CapturedFrame {
            capture_time_ns: now_ns,
            hmd_from_camera: Isometry3::identity(),
            width_px,
            height_px,
            gray: Bytes::from(gray),
            world_tracking: Default::default(),
            intrinsics: None,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn open_error(device: &Path, intrinsics: WebcamIntrinsics) -> String {
        WebcamSource::open(&WebcamOptions::new(device, intrinsics))
            .unwrap_err()
            .to_string()
    }

    fn calibration(dir: &Path, text: &str) -> PathBuf {
        let path = dir.join("webcam.json");
        std::fs::write(&path, text).unwrap();
        path
    }

    const CALIBRATION: &str = r#"{
        "intrinsics": {"width_px": 1280, "height_px": 720, "fx_px": 900.0, "fy_px": 901.0, "cx_px": 639.5, "cy_px": 359.5},
        "distortion": {"model": "radial_tangential", "coefficients": [-0.1, 0.02, 0.0, 0.0, 0.0]}
    }"#;

    #[test]
    fn a_missing_device_is_named() {
        let error = open_error(
            Path::new("/dev/video-does-not-exist-93"),
            WebcamIntrinsics::HorizontalFovDeg(60.0),
        );
        assert_eq!(error, "no such device /dev/video-does-not-exist-93");
    }

    #[test]
    fn a_file_that_is_not_a_v4l2_device_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("video0");
        std::fs::write(&file, b"not a camera").unwrap();
        for path in [file.as_path(), Path::new("/dev/null")] {
            if !path.exists() {
                continue;
            }
            let error = open_error(path, WebcamIntrinsics::HorizontalFovDeg(60.0));
            assert!(
                error.contains(&path.display().to_string())
                    && error.contains("is not a V4L2 device"),
                "{error}"
            );
        }
    }

    #[test]
    fn calibration_files_give_the_intrinsics_and_bad_ones_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let k = read_intrinsics_file(&calibration(dir.path(), CALIBRATION)).unwrap();
        assert_eq!((k.width_px(), k.height_px()), (1280, 720));
        assert_eq!(k.focal_px(), [900.0, 901.0]);
        assert!(matches!(
            k.distortion(),
            surgnav_core::camera::Distortion::RadialTangential(_)
        ));
        // Distortion may be left out.
        let k = read_intrinsics_file(&calibration(
            dir.path(),
            r#"{"intrinsics": {"width_px": 640, "height_px": 480, "fx_px": 500, "fy_px": 500, "cx_px": 319.5, "cy_px": 239.5}}"#,
        ))
        .unwrap();
        assert_eq!(k.distortion(), surgnav_core::camera::Distortion::None);
        for (text, says) in [
            (r#"{"intrinsics": {"width_px": 640}}"#, "missing field"),
            (
                r#"{"intrinsics": {"width_px": 640, "height_px": 480, "fx_px": -5, "fy_px": 500, "cx_px": 319.5, "cy_px": 239.5}}"#,
                "focal length must be positive",
            ),
            (r#"{"intrinsic": {}}"#, "unknown field"),
        ] {
            let path = calibration(dir.path(), text);
            let error = read_intrinsics_file(&path).unwrap_err().to_string();
            assert!(
                error.starts_with(&format!("intrinsics file {}: ", path.display()))
                    && error.contains(says),
                "{error}"
            );
        }
        let missing = dir.path().join("nope.json");
        let error = open_error(Path::new("/dev/null"), WebcamIntrinsics::File(missing));
        assert!(error.contains("nope.json"), "{error}");
    }

    #[test]
    fn a_capture_size_other_than_the_calibrations_is_refused_before_opening() {
        let dir = tempfile::tempdir().unwrap();
        let mut options = WebcamOptions::new(
            "/dev/video-does-not-exist-93",
            WebcamIntrinsics::File(calibration(dir.path(), CALIBRATION)),
        );
        options.size_px = Some((640, 480));
        let error = WebcamSource::open(&options).unwrap_err().to_string();
        assert!(
            error.contains("1280x720") && error.contains("640x480"),
            "{error}"
        );
        let error = open_error(
            Path::new("/dev/video-does-not-exist-93"),
            WebcamIntrinsics::HorizontalFovDeg(200.0),
        );
        assert!(error.starts_with("intrinsics: "), "{error}");
    }

    #[test]
    fn the_asked_format_or_the_preferred_one_is_chosen_from_those_offered() {
        let device = Path::new("/dev/video0");
        let offered = [*b"MJPG", *b"YUYV"];
        assert_eq!(
            choose_format(device, None, &offered).unwrap(),
            CaptureFormat::Yuyv
        );
        assert_eq!(
            choose_format(device, Some(CaptureFormat::Mjpg), &offered).unwrap(),
            CaptureFormat::Mjpg
        );
        let error = choose_format(device, None, &[*b"RGB3", *b"H264"])
            .unwrap_err()
            .to_string();
        assert!(
            error.contains("/dev/video0") && error.contains("RGB3, H264") && error.contains("YUYV"),
            "{error}"
        );
        let error = choose_format(device, Some(CaptureFormat::Grey), &offered)
            .unwrap_err()
            .to_string();
        assert!(
            error.contains("(GREY)") && error.contains("MJPG, YUYV"),
            "{error}"
        );
    }
}
