//! Reading a frame-sequence folder (`FORMAT.md`): what the offline tracker
//! and the headset's replay source consume, from the simulator or from a
//! real recording. Every problem names the file and, for `frames.jsonl`,
//! the line.

use std::fs;
use std::path::{Path, PathBuf};

use bytes::Bytes;
use nalgebra::Isometry3;
use surgnav_core::camera::Intrinsics;
use surgnav_core::frame::{CameraFrame, FrameImage, ImageEncoding, PixelFormat};
use surgnav_core::geometry::rigid_from_row_major;

use crate::records::{FrameRecord, intrinsics_from_records};

/// One frame as recorded: what the headset sent with it, and where its
/// pixels are.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedFrame {
    pub index: usize,
    pub timestamp_ns: i64,
    pub intrinsics: Intrinsics,
    pub hmd_from_camera: Isometry3<f64>,
    /// The frame's 8-bit grey PNG.
    pub image_path: PathBuf,
}

#[derive(Debug, thiserror::Error)]
pub enum SequenceError {
    /// Not a `source`: the message already says it, and error chains would
    /// print it twice.
    #[error("{}: {error}", path.display())]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{}:{line}: {message}", path.display())]
    Line {
        path: PathBuf,
        line: usize,
        message: String,
    },
    #[error("{}: no frames", path.display())]
    Empty { path: PathBuf },
    #[error("{}: {message}", path.display())]
    Image { path: PathBuf, message: String },
}

/// Reads `frames.jsonl` of the folder, in order. Images are not opened.
pub fn read_frames(folder: &Path) -> Result<Vec<RecordedFrame>, SequenceError> {
    let path = folder.join("frames.jsonl");
    let text = fs::read_to_string(&path).map_err(|error| SequenceError::Io {
        path: path.clone(),
        error,
    })?;
    let line_error = |line: usize, message: String| SequenceError::Line {
        path: path.clone(),
        line,
        message,
    };
    let mut frames = Vec::new();
    for (index, raw) in text.lines().enumerate() {
        let line = index + 1;
        if raw.trim().is_empty() {
            continue;
        }
        let record: FrameRecord =
            serde_json::from_str(raw).map_err(|e| line_error(line, e.to_string()))?;
        let intrinsics = intrinsics_from_records(&record.intrinsics, &record.distortion)
            .map_err(|e| line_error(line, format!("intrinsics: {e}")))?;
        let hmd_from_camera = rigid_from_row_major(&record.hmd_from_camera.concat())
            .map_err(|e| line_error(line, format!("hmd_from_camera: {e}")))?;
        if let Some(previous) = frames.last().map(|f: &RecordedFrame| f.timestamp_ns)
            && record.timestamp_ns <= previous
        {
            return Err(line_error(
                line,
                format!(
                    "timestamp_ns {} is not after the previous frame's {previous}",
                    record.timestamp_ns
                ),
            ));
        }
        frames.push(RecordedFrame {
            index: record.index,
            timestamp_ns: record.timestamp_ns,
            intrinsics,
            hmd_from_camera,
            image_path: folder.join(&record.file),
        });
    }
    if frames.is_empty() {
        return Err(SequenceError::Empty { path });
    }
    Ok(frames)
}

/// Loads a frame's image as 8-bit grey: `(width, height, pixels)`, row-major
/// without padding. Checks the size against the frame's intrinsics.
pub fn load_gray(frame: &RecordedFrame) -> Result<(u32, u32, Vec<u8>), SequenceError> {
    let path = &frame.image_path;
    let image_error = |message: String| SequenceError::Image {
        path: path.clone(),
        message,
    };
    let decoded = image::open(path).map_err(|e| image_error(e.to_string()))?;
    let gray = decoded.into_luma8();
    let (width, height) = gray.dimensions();
    let (expected_w, expected_h) = (frame.intrinsics.width_px(), frame.intrinsics.height_px());
    if (width, height) != (expected_w, expected_h) {
        return Err(image_error(format!(
            "image is {width}x{height}, its intrinsics say {expected_w}x{expected_h}"
        )));
    }
    Ok((width, height, gray.into_raw()))
}

/// A recorded frame as the server receives it: raw 8-bit grey pixels with
/// the recorded capture time and `hmd_from_camera`; `sequence` is the
/// frame's index.
pub fn load_camera_frame(frame: &RecordedFrame) -> Result<CameraFrame, SequenceError> {
    let (width, height, pixels) = load_gray(frame)?;
    let image = FrameImage::new(
        PixelFormat::Gray8,
        ImageEncoding::Raw {
            stride_bytes: width,
        },
        width,
        height,
        Bytes::from(pixels),
    )
    .map_err(|e| SequenceError::Image {
        path: frame.image_path.clone(),
        message: e.to_string(),
    })?;
    Ok(CameraFrame {
        sequence: frame.index as u64,
        capture_time_ns: frame.timestamp_ns,
        hmd_from_camera: frame.hmd_from_camera,
        camera_id: 0,
        intrinsics_override: None,
        image,
        world_tracking: Default::default(),
    })
}
