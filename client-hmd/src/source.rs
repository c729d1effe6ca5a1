//! Camera sources: where a headset's frames come from.
//!
//! - [`ReplaySource`]: a frame-sequence folder (`proto/sequence/FORMAT.md`:
//!   `frames.jsonl` and 8-bit grey PNGs, read by `surgnav_sequence`), or
//!   frames already in memory; loops if asked, and then decodes every frame
//!   once, at open (up to [`REPLAY_DECODED_BUDGET_BYTES`]).
//! - [`RecordingSource`]: one headset of an MCAP recording (`surgnav record`), streamed
//!   from the file as if live; loops if asked.
//! - [`SimSource`]: the synthetic headset camera, rendered in memory by
//!   `surgnav_sim` on a thread of its own.
//! - [`WebcamSource`] (Linux): a V4L2 webcam, GREY, YUYV, UYVY, NV12,
//!   YU12, YV12 or MJPG converted to grey ([`convert`]); intrinsics from a
//!   calibration file or a field of view, identity `hmd_from_camera`
//!   (a webcam has no head pose; see [`webcam`]).
//!
//! Every source sends what a real headset knows: the *reported* pose and
//! intrinsics (for a recording, what was recorded), never the simulator's
//! truth. Frames are stamped with the headset clock when the streaming loop
//! takes them (`next_frame(now_ns)`), as a live camera would be; a
//! recording's own timestamps only set its frame rate
//! ([`CameraSource::frame_rate_hz`]).

use std::path::Path;

use bytes::Bytes;
use nalgebra::Isometry3;
use surgnav_core::camera::Intrinsics;
use surgnav_sequence::{RecordedFrame, SequenceError, load_gray, read_frames};

pub mod convert;
mod recording;
#[cfg(feature = "sim")]
mod sim;
#[cfg(target_os = "linux")]
pub mod webcam;

pub use convert::{CaptureFormat, ConvertError};
pub use recording::{RecordingSource, gray_pixels};
#[cfg(feature = "sim")]
pub use sim::{SIM_RENDER_AHEAD_FRAMES, SimSource, surgnav_sim};
#[cfg(target_os = "linux")]
pub use webcam::{WebcamError, WebcamIntrinsics, WebcamOptions, WebcamSource};

/// A camera as the Hello announces it.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraSpec {
    pub camera_id: u32,
    pub name: String,
    pub intrinsics: Intrinsics,
}

/// One grey frame as captured: row-major, `width_px` bytes per row.
#[derive(Debug, Clone, PartialEq)]
pub struct CapturedFrame {
    /// Headset clock.
    pub capture_time_ns: i64,
    /// The camera's pose in the headset's world at capture (OpenCV camera
    /// frame, mm).
    pub hmd_from_camera: Isometry3<f64>,
    pub width_px: u32,
    pub height_px: u32,
    pub gray: Bytes,
    /// Whether the headset knew the camera's pose (`Lost`: `hmd_from_camera` is the
    /// identity and the frame goes out flagged, without a pose).
    pub world_tracking: surgnav_core::frame::WorldTracking,
    /// The frame's own intrinsics, when the source reports them per frame and they differ
    /// from the camera's announced ones (an autofocus camera): sent as the frame's
    /// `intrinsics_override`.
    pub intrinsics: Option<surgnav_core::camera::Intrinsics>,
}

#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// A frame-sequence folder that cannot be read: names the file and, in
    /// `frames.jsonl`, the line. Not a `source`: its message already says
    /// all (an IO error's included), so an error chain does not repeat it.
    #[error("{0}")]
    Sequence(SequenceError),
    #[error("{0}")]
    Invalid(String),
    /// A V4L2 webcam that cannot be opened or read (boxed: it is large).
    #[cfg(target_os = "linux")]
    #[error(transparent)]
    Webcam(Box<WebcamError>),
}

impl From<SequenceError> for SourceError {
    fn from(error: SequenceError) -> Self {
        SourceError::Sequence(error)
    }
}

/// A camera the headset streams from. `next_frame` may block (a real
/// camera waits for its next exposure, the simulator for its render); the
/// streaming loop runs it on a thread of its own.
pub trait CameraSource: Send + 'static {
    fn camera(&self) -> &CameraSpec;
    /// The next frame, captured at `now_ns` (headset clock); `None` when the
    /// source has ended.
    fn next_frame(&mut self, now_ns: i64) -> Result<Option<CapturedFrame>, SourceError>;
    /// The rate the source was recorded or scripted at, Hz, if it has one:
    /// the streaming rate when none is asked for.
    fn frame_rate_hz(&self) -> Option<f64> {
        None
    }
}

/// One frame of a replay: its pose and where its pixels are.
#[derive(Debug, Clone)]
pub struct ReplayFrame {
    pub hmd_from_camera: Isometry3<f64>,
    pub pixels: ReplayPixels,
}

#[derive(Debug, Clone)]
pub enum ReplayPixels {
    /// Grey, row-major, `width_px` per row.
    InMemory(Bytes),
    /// A recorded frame's PNG, decoded (to grey, its size checked against
    /// its intrinsics) when its turn comes.
    Recorded(Box<RecordedFrame>),
}

/// The most grey pixels a looping folder replay keeps decoded in memory, bytes (a 60-frame
/// 1280x720 sequence takes 55 MiB); a longer one decodes each frame when its turn comes.
pub const REPLAY_DECODED_BUDGET_BYTES: u64 = 512 << 20;

/// Replays a fixed sequence of frames.
#[derive(Debug)]
pub struct ReplaySource {
    camera: CameraSpec,
    frames: Vec<ReplayFrame>,
    next: usize,
    looping: bool,
    frame_rate_hz: Option<f64>,
}

impl ReplaySource {
    pub fn from_frames(
        camera: CameraSpec,
        frames: Vec<ReplayFrame>,
        looping: bool,
    ) -> Result<Self, SourceError> {
        if frames.is_empty() {
            return Err(SourceError::Invalid(
                "a replay needs at least one frame".to_owned(),
            ));
        }
        Ok(Self {
            camera,
            frames,
            next: 0,
            looping,
            frame_rate_hz: None,
        })
    }

    /// Opens a frame-sequence folder (`proto/sequence/FORMAT.md`): each frame
    /// goes out with its recorded `hmd_from_camera`; the camera announced is
    /// the first frame's intrinsics, named for the folder.
    ///
    /// A sequence whose intrinsics change from frame to frame is refused
    /// (naming the first frame that differs): a replay announces one camera,
    /// and per-frame `intrinsics_override` is not sent by this client.
    pub fn open(folder: &Path, looping: bool) -> Result<Self, SourceError> {
        let recorded = read_frames(folder)?;
        let (Some(first), Some(last)) = (recorded.first(), recorded.last()) else {
            // read_frames refuses an empty sequence.
            return Err(SourceError::Invalid(format!(
                "{}: no frames",
                folder.display()
            )));
        };
        let intrinsics = first.intrinsics;
        if let Some(other) = recorded.iter().find(|f| f.intrinsics != intrinsics) {
            return Err(SourceError::Invalid(format!(
                "{}: frame {} ({}) has other intrinsics than frame {}; a replay streams one camera",
                folder.join("frames.jsonl").display(),
                other.index,
                other.image_path.display(),
                first.index,
            )));
        }
        // Mean spacing of the recorded timestamps (read_frames checks they
        // increase).
        let frame_rate_hz = (recorded.len() > 1).then(|| {
            (recorded.len() - 1) as f64 * 1e9 / (last.timestamp_ns - first.timestamp_ns) as f64
        });
        let name = folder
            .file_name()
            .map_or_else(|| "replay".to_owned(), |n| n.to_string_lossy().into_owned());
        let camera = CameraSpec {
            camera_id: 0,
            name,
            intrinsics,
        };
        // A looping replay decodes every frame once, here, when the grey frames fit in
        // REPLAY_DECODED_BUDGET_BYTES: decoding a 1280x720 PNG costs several ms, on the same
        // CPUs as everything else, every time the loop comes round to it.
        let decoded_bytes = recorded.len() as u64
            * u64::from(intrinsics.width_px())
            * u64::from(intrinsics.height_px());
        let decode_now = looping && decoded_bytes <= REPLAY_DECODED_BUDGET_BYTES;
        let frames = recorded
            .into_iter()
            .map(|frame| {
                let hmd_from_camera = frame.hmd_from_camera;
                let pixels = if decode_now {
                    ReplayPixels::InMemory(Bytes::from(load_gray(&frame)?.2))
                } else {
                    ReplayPixels::Recorded(Box::new(frame))
                };
                Ok(ReplayFrame {
                    hmd_from_camera,
                    pixels,
                })
            })
            .collect::<Result<Vec<_>, SourceError>>()?;
        let mut source = Self::from_frames(camera, frames, looping)?;
        source.frame_rate_hz = frame_rate_hz;
        Ok(source)
    }
}

impl CameraSource for ReplaySource {
    fn camera(&self) -> &CameraSpec {
        &self.camera
    }

    fn frame_rate_hz(&self) -> Option<f64> {
        self.frame_rate_hz
    }

    fn next_frame(&mut self, now_ns: i64) -> Result<Option<CapturedFrame>, SourceError> {
        if self.next == self.frames.len() {
            if !self.looping {
                return Ok(None);
            }
            self.next = 0;
        }
        let Some(frame) = self.frames.get(self.next) else {
            return Ok(None);
        };
        self.next += 1;
        let (width_px, height_px) = (
            self.camera.intrinsics.width_px(),
            self.camera.intrinsics.height_px(),
        );
        let gray = match &frame.pixels {
            ReplayPixels::InMemory(gray) => gray.clone(),
            ReplayPixels::Recorded(recorded) => Bytes::from(load_gray(recorded)?.2),
        };
        if gray.len() != width_px as usize * height_px as usize {
            return Err(SourceError::Invalid(format!(
                "frame has {} bytes, a {width_px}x{height_px} grey image has {}",
                gray.len(),
                width_px as usize * height_px as usize
            )));
        }
        Ok(Some(CapturedFrame {
            capture_time_ns: now_ns,
            hmd_from_camera: frame.hmd_from_camera,
            width_px,
            height_px,
            gray,
            world_tracking: Default::default(),
            intrinsics: None,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera(width_px: u32, height_px: u32) -> CameraSpec {
        let intrinsics = Intrinsics::new(
            width_px,
            height_px,
            [3.0, 3.0],
            [1.5, 0.5],
            surgnav_core::camera::Distortion::None,
        )
        .unwrap();
        CameraSpec {
            camera_id: 0,
            name: "test".to_owned(),
            intrinsics,
        }
    }

    fn in_memory(value: u8, x_mm: f64) -> ReplayFrame {
        ReplayFrame {
            hmd_from_camera: Isometry3::translation(x_mm, 0.0, 0.0),
            pixels: ReplayPixels::InMemory(Bytes::from(vec![value; 8])),
        }
    }

    #[test]
    fn replays_frames_in_order_with_their_poses_and_loops() {
        let frames = vec![in_memory(10, 1.0), in_memory(20, 2.0), in_memory(30, 3.0)];
        let mut source = ReplaySource::from_frames(camera(4, 2), frames, true).unwrap();
        let sent: Vec<(u8, f64, i64)> = (0..4)
            .map(|t| {
                let frame = source.next_frame(t).unwrap().unwrap();
                (
                    frame.gray[0],
                    frame.hmd_from_camera.translation.x,
                    frame.capture_time_ns,
                )
            })
            .collect();
        assert_eq!(
            sent,
            [(10, 1.0, 0), (20, 2.0, 1), (30, 3.0, 2), (10, 1.0, 3)]
        );
    }

    #[test]
    fn a_replay_without_loop_ends_after_its_last_frame() {
        let mut source =
            ReplaySource::from_frames(camera(4, 2), vec![in_memory(10, 0.0)], false).unwrap();
        assert!(source.next_frame(0).unwrap().is_some());
        assert!(source.next_frame(1).unwrap().is_none());
    }

    #[test]
    fn an_in_memory_frame_of_the_wrong_size_is_refused() {
        let mut source =
            ReplaySource::from_frames(camera(5, 5), vec![in_memory(10, 0.0)], false).unwrap();
        let error = source.next_frame(0).unwrap_err().to_string();
        assert!(
            error.contains("8 bytes") && error.contains("5x5"),
            "{error}"
        );
    }
}
