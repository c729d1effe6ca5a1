//! Grey-level images: a checked borrowed view the detectors read, an owned buffer, and the
//! conversion of a [`FrameImage`] (raw GRAY8/RGB/BGR/RGBA/BGRA/NV12, PNG, JPEG) to grey.
//!
//! Grey from colour uses OpenCV's `cvtColor` weights (ITU-R BT.601: 0.299 R + 0.587 G +
//! 0.114 B); NV12 is grey already in its Y plane. PNG and JPEG are decoded by OpenCV's
//! `imdecode` straight to grey; the decoded size must match the frame header.

use opencv::core::{Mat, Vector};
use opencv::prelude::*;
use surgnav_core::frame::{FrameImage, ImageEncoding, PixelFormat};

/// A borrowed 8-bit grey image, row-major, `stride` bytes from one row to the next.
///
/// **Invariant:** non-empty, `stride >= width`, and `data` holds every row:
/// `data.len() >= stride * (height - 1) + width`.
#[derive(Debug, Clone, Copy)]
pub struct GrayImageView<'a> {
    width: u32,
    height: u32,
    stride: usize,
    data: &'a [u8],
}

/// Why pixels could not be read as a grey image.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ImageError {
    #[error("image is empty ({width_px}x{height_px})")]
    Empty { width_px: u32, height_px: u32 },
    #[error("stride {stride_bytes} B is less than the width {width_px} px")]
    StrideTooSmall { stride_bytes: usize, width_px: u32 },
    #[error(
        "a {width_px}x{height_px} image with stride {stride_bytes} B needs {needed} B, got {actual} B"
    )]
    TooShort {
        width_px: u32,
        height_px: u32,
        stride_bytes: usize,
        needed: usize,
        actual: usize,
    },
    #[error("{encoding} payload could not be decoded")]
    Corrupt { encoding: &'static str },
    #[error(
        "{encoding} payload decodes to {decoded_width}x{decoded_height}, header says {width_px}x{height_px}"
    )]
    DecodedSizeMismatch {
        encoding: &'static str,
        decoded_width: u32,
        decoded_height: u32,
        width_px: u32,
        height_px: u32,
    },
    #[error("OpenCV failed converting the image: {0}")]
    OpenCv(String),
}

impl<'a> GrayImageView<'a> {
    /// Checks the size, stride and buffer length.
    pub fn new(width: u32, height: u32, stride: usize, data: &'a [u8]) -> Result<Self, ImageError> {
        if width == 0 || height == 0 {
            return Err(ImageError::Empty {
                width_px: width,
                height_px: height,
            });
        }
        if stride < width as usize {
            return Err(ImageError::StrideTooSmall {
                stride_bytes: stride,
                width_px: width,
            });
        }
        let needed = (height as usize - 1)
            .checked_mul(stride)
            .and_then(|n| n.checked_add(width as usize))
            .unwrap_or(usize::MAX);
        if data.len() < needed {
            return Err(ImageError::TooShort {
                width_px: width,
                height_px: height,
                stride_bytes: stride,
                needed,
                actual: data.len(),
            });
        }
        Ok(Self {
            width,
            height,
            stride,
            data,
        })
    }

    pub fn width(&self) -> u32 {
        self.width
    }
    pub fn height(&self) -> u32 {
        self.height
    }
    pub fn stride(&self) -> usize {
        self.stride
    }
    pub fn data(&self) -> &'a [u8] {
        self.data
    }

    /// Row `y` (`width` bytes). `y < height`.
    pub fn row(&self, y: u32) -> &'a [u8] {
        let start = y as usize * self.stride;
        &self.data[start..start + self.width as usize]
    }

    /// Grey level at integer pixel `(x, y)`, or `None` outside the image.
    pub fn get(&self, x: i64, y: i64) -> Option<u8> {
        if x < 0 || y < 0 || x >= i64::from(self.width) || y >= i64::from(self.height) {
            return None;
        }
        self.data
            .get(y as usize * self.stride + x as usize)
            .copied()
    }

    /// Bilinear grey level at `(x, y)`, pixel centres at integer coordinates; `None` unless the
    /// four neighbours lie inside the image.
    pub fn bilinear(&self, x: f64, y: f64) -> Option<f64> {
        if !(x >= 0.0 && y >= 0.0) {
            return None;
        }
        // Truncation is the floor for x, y ≥ 0 (and saturates for huge values, which the
        // bounds check then refuses); it compiles to one instruction where `floor` is a call.
        let (xi, yi) = (x as usize, y as usize);
        if xi.saturating_add(1) >= self.width as usize
            || yi.saturating_add(1) >= self.height as usize
        {
            return None;
        }
        let (ax, ay) = (x - xi as f64, y - yi as f64);
        let i = yi * self.stride + xi;
        let p = |k: usize| f64::from(self.data[k]);
        let top = p(i) * (1.0 - ax) + p(i + 1) * ax;
        let bottom = p(i + self.stride) * (1.0 - ax) + p(i + self.stride + 1) * ax;
        Some(top * (1.0 - ay) + bottom * ay)
    }

    /// Copies the rectangle `[x, x + w) x [y, y + h)` (clipped by the caller) into a
    /// continuous OpenCV matrix.
    pub(crate) fn copy_to_mat(&self, rect: PixelRect) -> Result<Mat, opencv::Error> {
        let mut mat = Mat::new_rows_cols_with_default(
            rect.height as i32,
            rect.width as i32,
            opencv::core::CV_8UC1,
            opencv::core::Scalar::all(0.0),
        )?;
        let out = mat.data_bytes_mut()?;
        let w = rect.width as usize;
        for row in 0..rect.height {
            let src = &self.row(rect.y + row)[rect.x as usize..rect.x as usize + w];
            out[row as usize * w..(row as usize + 1) * w].copy_from_slice(src);
        }
        Ok(mat)
    }

    /// The whole image as a rectangle.
    pub fn full_rect(&self) -> PixelRect {
        PixelRect {
            x: 0,
            y: 0,
            width: self.width,
            height: self.height,
        }
    }
}

/// An axis-aligned rectangle of whole pixels inside an image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PixelRect {
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
}

impl PixelRect {
    /// The pixels whose centres lie in `[x0, x1] x [y0, y1]`, clipped to a `width x height`
    /// image; `None` when nothing is left.
    pub fn clipped(x0: f64, y0: f64, x1: f64, y1: f64, width: u32, height: u32) -> Option<Self> {
        if !(x0.is_finite() && y0.is_finite() && x1.is_finite() && y1.is_finite()) {
            return None;
        }
        let lo_x = x0.ceil().max(0.0);
        let lo_y = y0.ceil().max(0.0);
        let hi_x = x1.floor().min(f64::from(width) - 1.0);
        let hi_y = y1.floor().min(f64::from(height) - 1.0);
        if hi_x < lo_x || hi_y < lo_y {
            return None;
        }
        Some(Self {
            x: lo_x as u32,
            y: lo_y as u32,
            width: (hi_x - lo_x) as u32 + 1,
            height: (hi_y - lo_y) as u32 + 1,
        })
    }

    pub fn area(&self) -> u64 {
        u64::from(self.width) * u64::from(self.height)
    }

    /// Whether the two rectangles share a pixel.
    pub fn intersects(&self, other: &Self) -> bool {
        self.x < other.x + other.width
            && other.x < self.x + self.width
            && self.y < other.y + other.height
            && other.y < self.y + self.height
    }

    /// The smallest rectangle holding both.
    pub fn union(&self, other: &Self) -> Self {
        let x = self.x.min(other.x);
        let y = self.y.min(other.y);
        let x1 = (self.x + self.width).max(other.x + other.width);
        let y1 = (self.y + self.height).max(other.y + other.height);
        Self {
            x,
            y,
            width: x1 - x,
            height: y1 - y,
        }
    }
}

/// An owned 8-bit grey image, continuous rows (`stride == width`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GrayImage {
    width: u32,
    height: u32,
    data: Vec<u8>,
}

impl GrayImage {
    /// `data.len()` must be `width * height`.
    pub fn new(width: u32, height: u32, data: Vec<u8>) -> Result<Self, ImageError> {
        GrayImageView::new(width, height, width as usize, &data)?;
        if data.len() != width as usize * height as usize {
            return Err(ImageError::TooShort {
                width_px: width,
                height_px: height,
                stride_bytes: width as usize,
                needed: width as usize * height as usize,
                actual: data.len(),
            });
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }

    pub fn view(&self) -> GrayImageView<'_> {
        GrayImageView {
            width: self.width,
            height: self.height,
            stride: self.width as usize,
            data: &self.data,
        }
    }

    pub fn width(&self) -> u32 {
        self.width
    }
    pub fn height(&self) -> u32 {
        self.height
    }
    pub fn into_data(self) -> Vec<u8> {
        self.data
    }

    /// From a continuous single-channel 8-bit OpenCV matrix.
    pub(crate) fn from_mat(mat: &Mat) -> Result<Self, ImageError> {
        if mat.typ() != opencv::core::CV_8UC1 || mat.empty() {
            return Err(ImageError::OpenCv(format!(
                "expected a non-empty CV_8UC1 matrix, got type {}",
                mat.typ()
            )));
        }
        let mat = if mat.is_continuous() {
            mat.clone()
        } else {
            mat.try_clone().map_err(cv_err)?
        };
        let bytes = mat.data_bytes().map_err(cv_err)?.to_vec();
        Self::new(mat.cols() as u32, mat.rows() as u32, bytes)
    }
}

fn cv_err(e: opencv::Error) -> ImageError {
    ImageError::OpenCv(e.to_string())
}

/// Decodes a frame's pixels to grey. Raw layouts were checked by [`FrameImage::new`]; encoded
/// payloads are checked here against the header's size.
pub fn to_gray(image: &FrameImage) -> Result<GrayImage, ImageError> {
    let (width, height) = (image.width_px(), image.height_px());
    let data: &[u8] = image.data();
    match image.encoding() {
        ImageEncoding::Raw { stride_bytes } => {
            let stride = stride_bytes as usize;
            let (w, h) = (width as usize, height as usize);
            let bpp = image.format().bytes_per_pixel() as usize;
            let needed = stride * h;
            if data.len() < needed || stride < w * bpp {
                return Err(ImageError::TooShort {
                    width_px: width,
                    height_px: height,
                    stride_bytes: stride,
                    needed,
                    actual: data.len(),
                });
            }
            let mut out = Vec::with_capacity(w * h);
            let weights = |r: u8, g: u8, b: u8| -> u8 {
                // BT.601 in fixed point, as OpenCV's cvtColor (rounding to nearest).
                ((u32::from(r) * 4899 + u32::from(g) * 9617 + u32::from(b) * 1868 + 8192) >> 14)
                    as u8
            };
            for y in 0..h {
                let row = &data[y * stride..y * stride + w * bpp];
                match image.format() {
                    PixelFormat::Gray8 | PixelFormat::Nv12 => out.extend_from_slice(row),
                    PixelFormat::Rgb8 => {
                        out.extend(row.chunks_exact(3).map(|p| weights(p[0], p[1], p[2])))
                    }
                    PixelFormat::Bgr8 => {
                        out.extend(row.chunks_exact(3).map(|p| weights(p[2], p[1], p[0])))
                    }
                    PixelFormat::Rgba8 => {
                        out.extend(row.chunks_exact(4).map(|p| weights(p[0], p[1], p[2])))
                    }
                    PixelFormat::Bgra8 => {
                        out.extend(row.chunks_exact(4).map(|p| weights(p[2], p[1], p[0])))
                    }
                }
            }
            GrayImage::new(width, height, out)
        }
        ImageEncoding::Png | ImageEncoding::Jpeg => {
            let encoding = if image.encoding() == ImageEncoding::Png {
                "PNG"
            } else {
                "JPEG"
            };
            let buf = Vector::<u8>::from_slice(data);
            let mat = opencv::imgcodecs::imdecode(&buf, opencv::imgcodecs::IMREAD_GRAYSCALE)
                .map_err(|_| ImageError::Corrupt { encoding })?;
            if mat.empty() {
                return Err(ImageError::Corrupt { encoding });
            }
            let (dw, dh) = (mat.cols() as u32, mat.rows() as u32);
            if (dw, dh) != (width, height) {
                return Err(ImageError::DecodedSizeMismatch {
                    encoding,
                    decoded_width: dw,
                    decoded_height: dh,
                    width_px: width,
                    height_px: height,
                });
            }
            GrayImage::from_mat(&mat)
        }
    }
}
