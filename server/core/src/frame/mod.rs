//! Camera frames and head poses as the core receives them: already decoded
//! from the wire, checked for consistency, not yet decoded as pixels.

use bytes::Bytes;
use nalgebra::Isometry3;

use crate::camera::Intrinsics;

pub mod header;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelFormat {
    Gray8,
    Rgb8,
    Bgr8,
    Rgba8,
    Bgra8,
    /// Y plane then interleaved UV at half resolution.
    Nv12,
}

impl PixelFormat {
    /// Bytes per pixel of the first plane.
    pub fn bytes_per_pixel(self) -> u32 {
        match self {
            Self::Gray8 | Self::Nv12 => 1,
            Self::Rgb8 | Self::Bgr8 => 3,
            Self::Rgba8 | Self::Bgra8 => 4,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageEncoding {
    Raw { stride_bytes: u32 },
    Png,
    Jpeg,
}

/// Pixel data with a size, format and encoding that agree with each other.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameImage {
    format: PixelFormat,
    encoding: ImageEncoding,
    width_px: u32,
    height_px: u32,
    data: Bytes,
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ImageError {
    #[error("image size must be non-zero, got {width_px}x{height_px}")]
    Empty { width_px: u32, height_px: u32 },
    #[error("stride {stride_bytes} B is less than a row ({row_bytes} B)")]
    StrideTooSmall { stride_bytes: u32, row_bytes: u64 },
    #[error("NV12 needs an even width and height, got {width_px}x{height_px}")]
    OddNv12 { width_px: u32, height_px: u32 },
    #[error("raw image needs {expected} B, payload has {actual} B")]
    PayloadSize { expected: u64, actual: u64 },
    #[error("encoded image has an empty payload")]
    EmptyPayload,
    #[error("{0}")]
    Header(#[from] header::HeaderError),
    #[error(
        "the {encoding} declares {declared_width}x{declared_height} px, the frame {width_px}x{height_px}"
    )]
    HeaderSizeMismatch {
        encoding: &'static str,
        declared_width: u32,
        declared_height: u32,
        width_px: u32,
        height_px: u32,
    },
}

impl FrameImage {
    pub fn new(
        format: PixelFormat,
        encoding: ImageEncoding,
        width_px: u32,
        height_px: u32,
        data: Bytes,
    ) -> Result<Self, ImageError> {
        if width_px == 0 || height_px == 0 {
            return Err(ImageError::Empty {
                width_px,
                height_px,
            });
        }
        match encoding {
            ImageEncoding::Raw { stride_bytes } => {
                let row_bytes = u64::from(width_px) * u64::from(format.bytes_per_pixel());
                if u64::from(stride_bytes) < row_bytes {
                    return Err(ImageError::StrideTooSmall {
                        stride_bytes,
                        row_bytes,
                    });
                }
                let rows = match format {
                    PixelFormat::Nv12 => {
                        if width_px % 2 != 0 || height_px % 2 != 0 {
                            return Err(ImageError::OddNv12 {
                                width_px,
                                height_px,
                            });
                        }
                        u64::from(height_px) * 3 / 2
                    }
                    _ => u64::from(height_px),
                };
                let expected = u64::from(stride_bytes) * rows;
                let actual = data.len() as u64;
                if actual != expected {
                    return Err(ImageError::PayloadSize { expected, actual });
                }
            }
            ImageEncoding::Png | ImageEncoding::Jpeg => {
                if data.is_empty() {
                    return Err(ImageError::EmptyPayload);
                }
                // Before any decoder: the bytes are of the declared format and size.
                if let Some((w, h)) = header::declared_size(encoding, &data)? {
                    if (w, h) != (width_px, height_px) {
                        return Err(ImageError::HeaderSizeMismatch {
                            encoding: if encoding == ImageEncoding::Png {
                                "PNG"
                            } else {
                                "JPEG"
                            },
                            declared_width: w,
                            declared_height: h,
                            width_px,
                            height_px,
                        });
                    }
                }
            }
        }
        Ok(Self {
            format,
            encoding,
            width_px,
            height_px,
            data,
        })
    }

    pub fn format(&self) -> PixelFormat {
        self.format
    }
    pub fn encoding(&self) -> ImageEncoding {
        self.encoding
    }
    pub fn width_px(&self) -> u32 {
        self.width_px
    }
    pub fn height_px(&self) -> u32 {
        self.height_px
    }
    pub fn data(&self) -> &Bytes {
        &self.data
    }
}

/// Whether the headset knew where its camera was in its world when it captured a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum WorldTracking {
    /// It did: `hmd_from_camera` is the camera's pose.
    #[default]
    Tracked,
    /// The headset had lost its world tracking (hl2ss sends an all-zero pose): the frame's
    /// pixels are good, its camera pose is unknown.
    Lost,
}

/// One camera frame with the camera's pose in the headset's world at capture
/// time. Lengths in mm, times in ns of the headset's clock.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraFrame {
    pub sequence: u64,
    pub capture_time_ns: i64,
    /// The identity, meaning nothing, when `world_tracking` is `Lost`: read it through
    /// [`CameraFrame::known_hmd_from_camera`] wherever a world pose is made from it.
    pub hmd_from_camera: Isometry3<f64>,
    pub camera_id: u32,
    pub intrinsics_override: Option<Intrinsics>,
    pub image: FrameImage,
    pub world_tracking: WorldTracking,
}

impl CameraFrame {
    /// The camera's pose in the headset's world, when the headset knew it.
    pub fn known_hmd_from_camera(&self) -> Option<&Isometry3<f64>> {
        (self.world_tracking == WorldTracking::Tracked).then_some(&self.hmd_from_camera)
    }
}

/// The wearer's head pose in the headset's world (mm, ns).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadPose {
    pub timestamp_ns: i64,
    pub hmd_from_head: Isometry3<f64>,
}
