//! Camera sources: where a headset's frames come from.
//!
//! - [`ReplaySource`]: a frame-sequence folder (PNG frames and a
//!   `camera.json`), or frames already in memory; loops if asked.
//! - The synthetic headset camera (surgnav-sim) plugs in here when that
//!   crate lands.
//! - A V4L2 webcam source is not built: it needs a camera to test against.

use std::fs;
use std::path::{Path, PathBuf};

use bytes::Bytes;
use nalgebra::{Isometry3, Matrix4};
use serde::Deserialize;
use surgnav_core::camera::{Distortion, Intrinsics, RadialTangential};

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
}

#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },
    #[error("{0}")]
    Invalid(String),
}

/// A camera the headset streams from. `next_frame` may block (a real
/// camera waits for its next exposure); the streaming loop runs it on a
/// thread of its own.
pub trait CameraSource: Send + 'static {
    fn camera(&self) -> &CameraSpec;
    /// The next frame, captured at `now_ns` (headset clock); `None` when the
    /// source has ended.
    fn next_frame(&mut self, now_ns: i64) -> Result<Option<CapturedFrame>, SourceError>;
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
    /// A PNG file, decoded (to grey) when its turn comes.
    Png(PathBuf),
}

/// Replays a fixed sequence of frames.
#[derive(Debug)]
pub struct ReplaySource {
    camera: CameraSpec,
    frames: Vec<ReplayFrame>,
    next: usize,
    looping: bool,
}

/// `camera.json` of a frame-sequence folder.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FolderDescription {
    #[serde(default)]
    name: Option<String>,
    width_px: u32,
    height_px: u32,
    fx_px: f64,
    fy_px: f64,
    cx_px: f64,
    cy_px: f64,
    /// OpenCV radial-tangential coefficients; empty for none.
    #[serde(default)]
    distortion: Vec<f64>,
    /// In order; when absent, every `*.png` of the folder by name, with
    /// the camera at the world origin.
    #[serde(default)]
    frames: Option<Vec<FolderFrame>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FolderFrame {
    file: String,
    /// Row-major 4x4 `hmd_from_camera`, mm.
    #[serde(default)]
    hmd_from_camera: Option<[f64; 16]>,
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
        })
    }

    /// Opens a frame-sequence folder: `camera.json` (intrinsics, optional
    /// frame list with poses) and its PNG frames.
    pub fn open(folder: &Path, looping: bool) -> Result<Self, SourceError> {
        let path = folder.join("camera.json");
        let file_error = |path: &Path, message: String| SourceError::File {
            path: path.to_owned(),
            message,
        };
        let text = fs::read_to_string(&path).map_err(|e| file_error(&path, e.to_string()))?;
        let description: FolderDescription =
            serde_json::from_str(&text).map_err(|e| file_error(&path, e.to_string()))?;
        let distortion = if description.distortion.is_empty() {
            Distortion::None
        } else {
            Distortion::RadialTangential(
                RadialTangential::from_opencv(&description.distortion)
                    .map_err(|e| file_error(&path, format!("distortion: {e}")))?,
            )
        };
        let intrinsics = Intrinsics::new(
            description.width_px,
            description.height_px,
            [description.fx_px, description.fy_px],
            [description.cx_px, description.cy_px],
            distortion,
        )
        .map_err(|e| file_error(&path, e.to_string()))?;
        let frames = match description.frames {
            Some(frames) => frames
                .into_iter()
                .map(|f| {
                    let hmd_from_camera = match f.hmd_from_camera {
                        None => Isometry3::identity(),
                        Some(m) => isometry(&m).ok_or_else(|| {
                            file_error(&path, format!("{}: hmd_from_camera is not rigid", f.file))
                        })?,
                    };
                    Ok(ReplayFrame {
                        hmd_from_camera,
                        pixels: ReplayPixels::Png(folder.join(f.file)),
                    })
                })
                .collect::<Result<Vec<_>, SourceError>>()?,
            None => {
                let mut files: Vec<PathBuf> = fs::read_dir(folder)
                    .map_err(|e| file_error(folder, e.to_string()))?
                    .filter_map(|entry| entry.ok().map(|e| e.path()))
                    .filter(|p| p.extension().is_some_and(|x| x.eq_ignore_ascii_case("png")))
                    .collect();
                files.sort();
                files
                    .into_iter()
                    .map(|file| ReplayFrame {
                        hmd_from_camera: Isometry3::identity(),
                        pixels: ReplayPixels::Png(file),
                    })
                    .collect()
            }
        };
        let camera = CameraSpec {
            camera_id: 0,
            name: description.name.unwrap_or_else(|| "replay".to_owned()),
            intrinsics,
        };
        Self::from_frames(camera, frames, looping)
    }
}

/// A row-major 4x4 rigid transform, if it is one (tolerance for values
/// written with ~7 significant digits).
fn isometry(m: &[f64; 16]) -> Option<Isometry3<f64>> {
    let matrix = Matrix4::from_row_slice(m);
    let rotation = matrix.fixed_view::<3, 3>(0, 0).into_owned();
    let deviation = (rotation.transpose() * rotation - nalgebra::Matrix3::identity())
        .abs()
        .max();
    let bottom = [
        matrix[(3, 0)],
        matrix[(3, 1)],
        matrix[(3, 2)],
        matrix[(3, 3)],
    ];
    if !(deviation < 1e-5 && rotation.determinant() > 0.0 && bottom == [0.0, 0.0, 0.0, 1.0]) {
        return None;
    }
    let rotation = nalgebra::UnitQuaternion::from_matrix(&rotation);
    let translation = nalgebra::Translation3::new(matrix[(0, 3)], matrix[(1, 3)], matrix[(2, 3)]);
    Some(Isometry3::from_parts(translation, rotation))
}

impl CameraSource for ReplaySource {
    fn camera(&self) -> &CameraSpec {
        &self.camera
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
            ReplayPixels::Png(path) => {
                let image = image::open(path)
                    .map_err(|e| SourceError::File {
                        path: path.clone(),
                        message: e.to_string(),
                    })?
                    .to_luma8();
                if image.dimensions() != (width_px, height_px) {
                    return Err(SourceError::File {
                        path: path.clone(),
                        message: format!(
                            "frame is {}x{}, the camera is {width_px}x{height_px}",
                            image.width(),
                            image.height()
                        ),
                    });
                }
                Bytes::from(image.into_raw())
            }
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
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replays_a_folder_in_order_and_loops() {
        let dir = tempfile::tempdir().unwrap();
        for (i, value) in [10u8, 20, 30].iter().enumerate() {
            image::GrayImage::from_pixel(4, 2, image::Luma([*value]))
                .save(dir.path().join(format!("{i:06}.png")))
                .unwrap();
        }
        fs::write(
            dir.path().join("camera.json"),
            r#"{"width_px": 4, "height_px": 2, "fx_px": 3.0, "fy_px": 3.0, "cx_px": 1.5, "cy_px": 0.5}"#,
        )
        .unwrap();
        let mut source = ReplaySource::open(dir.path(), true).unwrap();
        let firsts: Vec<u8> = (0..4)
            .map(|t| source.next_frame(t).unwrap().unwrap().gray[0])
            .collect();
        assert_eq!(firsts, [10, 20, 30, 10]);
    }

    #[test]
    fn a_frame_of_the_wrong_size_is_refused_with_its_path() {
        let dir = tempfile::tempdir().unwrap();
        image::GrayImage::new(5, 5)
            .save(dir.path().join("a.png"))
            .unwrap();
        fs::write(
            dir.path().join("camera.json"),
            r#"{"width_px": 4, "height_px": 2, "fx_px": 3.0, "fy_px": 3.0, "cx_px": 1.5, "cy_px": 0.5}"#,
        )
        .unwrap();
        let mut source = ReplaySource::open(dir.path(), false).unwrap();
        let error = source.next_frame(0).unwrap_err().to_string();
        assert!(error.contains("a.png") && error.contains("5x5"), "{error}");
    }
}
