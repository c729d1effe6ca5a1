//! Converting between recordings and frame-sequence folders (`proto/sequence/FORMAT.md`).
//!
//! Folder → recording: each frame's image file goes in unchanged (a PNG as a `png`
//! `CompressedImage`), with its timestamp, pose and intrinsics; `sequence.json` and, for a
//! simulated sequence, `ground_truth.jsonl` are attached whole. Recording → folder: one
//! headset's frames, each image file exactly the bytes recorded (`.png` or `.jpg`), and the
//! attachments written back, so folder → recording → folder gives the same image files.

use std::fs;
use std::io::{BufWriter, Read, Seek, Write};
use std::path::{Path, PathBuf};

use bytes::Bytes;
use surgnav_core::frame::{CameraFrame, FrameImage, ImageEncoding, PixelFormat};
use surgnav_sequence::read_frames;
use surgnav_sequence::records::{FrameRecord, intrinsics_records, matrix_from_isometry};

use crate::read::{Entry, RecordingReader};
use crate::write::RecordingWriter;

/// Files of a folder carried whole as attachments.
const ATTACHED_FILES: [&str; 2] = ["sequence.json", "ground_truth.jsonl"];

#[derive(Debug, thiserror::Error)]
pub enum FolderError {
    #[error(transparent)]
    Sequence(#[from] surgnav_sequence::SequenceError),
    #[error(transparent)]
    Recording(#[from] crate::RecordingError),
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {message}", path.display())]
    Image { path: PathBuf, message: String },
    #[error("frame {sequence}: {message}")]
    Frame { sequence: u64, message: String },
    #[error("the recording has no frames of headset {device:?} (it has: {found})")]
    NoFrames { device: String, found: String },
    #[error("{}: already exists; export writes a new folder", path.display())]
    Exists { path: PathBuf },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> FolderError + '_ {
    move |source| FolderError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Writes every frame of the folder into `writer` as headset `device`'s. Returns the number of
/// frames.
pub fn import_folder<W: Write + Seek>(
    folder: &Path,
    device: &str,
    writer: &mut RecordingWriter<W>,
) -> Result<usize, FolderError> {
    let frames = read_frames(folder)?;
    let first_ns = frames.first().map_or(0, |f| f.timestamp_ns);
    for name in ATTACHED_FILES {
        let path = folder.join(name);
        if path.exists() {
            let data = fs::read(&path).map_err(io(&path))?;
            let media_type = if name.ends_with(".jsonl") {
                "application/jsonl"
            } else {
                "application/json"
            };
            writer.attach(first_ns, name, media_type, &data)?;
        }
    }
    for recorded in &frames {
        let path = &recorded.image_path;
        let data = fs::read(path).map_err(io(path))?;
        let image = FrameImage::new(
            PixelFormat::Gray8,
            ImageEncoding::Png,
            recorded.intrinsics.width_px(),
            recorded.intrinsics.height_px(),
            Bytes::from(data),
        )
        .map_err(|e| FolderError::Image {
            path: path.clone(),
            message: e.to_string(),
        })?;
        let frame = CameraFrame {
            sequence: recorded.index as u64,
            capture_time_ns: recorded.timestamp_ns,
            hmd_from_camera: recorded.hmd_from_camera,
            camera_id: 0,
            intrinsics_override: Some(recorded.intrinsics),
            image,
            world_tracking: Default::default(),
        };
        writer.camera_frame(device, &frame, &recorded.intrinsics)?;
    }
    Ok(frames.len())
}

/// Writes headset `device`'s frames of a recording as a new frame-sequence folder `out`.
/// Returns the number of frames. A recording cut short is exported up to the cut, and the
/// error is returned after the folder is complete for what was read. Frames without a camera
/// pose (their headset had lost its world tracking) are left out: the folder's format needs one.
pub fn export_folder<R: Read>(source: R, device: &str, out: &Path) -> Result<usize, FolderError> {
    if out.exists() {
        return Err(FolderError::Exists {
            path: out.to_path_buf(),
        });
    }
    let frames_dir = out.join("frames");
    fs::create_dir_all(&frames_dir).map_err(io(&frames_dir))?;
    let lines_path = out.join("frames.jsonl");
    let lines_file = fs::File::create(&lines_path).map_err(io(&lines_path))?;
    let mut lines = BufWriter::new(lines_file);
    let mut count = 0usize;
    let mut devices = std::collections::BTreeSet::new();
    let mut wrote_sequence_json = false;
    let mut ended = None;
    for entry in RecordingReader::new(source) {
        match entry {
            Ok(Entry::Frame(recorded)) => {
                devices.insert(recorded.device.clone());
                if recorded.device != device {
                    continue;
                }
                let frame = &recorded.frame;
                // The folder's format has no frame without a camera pose: a frame whose
                // headset had lost its world tracking is left out (a replay of the folder
                // would otherwise place it at the identity).
                let Some(hmd_from_camera) = frame.known_hmd_from_camera() else {
                    continue;
                };
                // JPEG and PNG as received (no re-encoding); raw pixels as a lossless grey PNG,
                // the folder's format having no raw frames.
                let (extension, bytes) = match frame.image.encoding() {
                    ImageEncoding::Png => ("png", frame.image.data().to_vec()),
                    ImageEncoding::Jpeg => ("jpg", frame.image.data().to_vec()),
                    ImageEncoding::Raw { .. } => ("png", grey_png(&frame.image, frame.sequence)?),
                };
                let file = format!("frames/{:06}.{extension}", frame.sequence);
                let path = out.join(&file);
                fs::write(&path, bytes).map_err(io(&path))?;
                let (intrinsics, distortion) = intrinsics_records(&recorded.intrinsics);
                let record = FrameRecord {
                    index: frame.sequence as usize,
                    file,
                    timestamp_ns: frame.capture_time_ns,
                    intrinsics,
                    distortion,
                    hmd_from_camera: matrix_from_isometry(hmd_from_camera),
                };
                let line = serde_json::to_string(&record).map_err(|e| FolderError::Io {
                    path: lines_path.clone(),
                    source: e.into(),
                })?;
                writeln!(lines, "{line}").map_err(io(&lines_path))?;
                count += 1;
            }
            Ok(Entry::Attachment { name, data, .. }) if ATTACHED_FILES.contains(&name.as_str()) => {
                let path = out.join(&name);
                fs::write(&path, &data).map_err(io(&path))?;
                wrote_sequence_json |= name == "sequence.json";
            }
            Ok(_) => {}
            Err(e) => {
                ended = Some(e);
                break;
            }
        }
    }
    lines.flush().map_err(io(&lines_path))?;
    if count == 0 {
        return Err(FolderError::NoFrames {
            device: device.to_string(),
            found: devices.into_iter().collect::<Vec<_>>().join(", "),
        });
    }
    if !wrote_sequence_json {
        let path = out.join("sequence.json");
        let json = serde_json::json!({
            "format": surgnav_sequence::records::FORMAT_NAME,
            "version": surgnav_sequence::records::FORMAT_VERSION,
            "frame_count": count,
            "generator": format!("surgnav-recording {} (export of headset {device})", env!("CARGO_PKG_VERSION")),
        });
        fs::write(&path, format!("{json:#}\n")).map_err(io(&path))?;
    }
    match ended {
        Some(e) => Err(e.into()),
        None => Ok(count),
    }
}

/// A raw frame as an 8-bit grey PNG.
fn grey_png(
    image: &surgnav_core::frame::FrameImage,
    sequence: u64,
) -> Result<Vec<u8>, FolderError> {
    let invalid = |message: String| FolderError::Frame { sequence, message };
    let gray = surgnav_sequence::gray_pixels(image).map_err(invalid)?;
    let buffer = image::GrayImage::from_raw(image.width_px(), image.height_px(), gray)
        .ok_or_else(|| invalid("the grey pixels do not fill the frame".to_owned()))?;
    let mut png = Vec::new();
    buffer
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .map_err(|e| invalid(format!("PNG encoding: {e}")))?;
    Ok(png)
}
