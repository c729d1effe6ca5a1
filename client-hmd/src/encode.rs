//! Frame encodings on the headset: raw grey, or JPEG at a chosen quality
//! (libjpeg-turbo through `turbojpeg`: baseline, one grey component). On a
//! 1280x720 frame at quality 90 it takes a third of the time of the pure-Rust
//! `jpeg-encoder` (2.4 against 7.6 ms on the 2-core VM, same size), and the
//! encoding is on every frame's path from capture to update.

use std::cell::RefCell;

use bytes::Bytes;
use surgnav_core::frame::{CameraFrame, FrameImage, ImageEncoding, PixelFormat};
use surgnav_proto::v1;

use crate::source::CapturedFrame;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    RawGray,
    /// Quality 1–100.
    Jpeg {
        quality: u8,
    },
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    #[error("JPEG: {0}")]
    Jpeg(String),
    #[error("JPEG frames are at most 65535 px a side, got {width_px}x{height_px}")]
    TooLargeForJpeg { width_px: u32, height_px: u32 },
    #[error("frame: {0}")]
    Image(#[from] surgnav_core::frame::ImageError),
}

/// The wire frame for `captured`, numbered `sequence`, from camera `camera_id`.
pub fn encode(
    captured: &CapturedFrame,
    camera_id: u32,
    sequence: u64,
    encoding: Encoding,
) -> Result<v1::CameraFrame, EncodeError> {
    let (encoding, data) = match encoding {
        Encoding::RawGray => (
            ImageEncoding::Raw {
                stride_bytes: captured.width_px,
            },
            captured.gray.clone(),
        ),
        Encoding::Jpeg { quality } => {
            let too_large = || EncodeError::TooLargeForJpeg {
                width_px: captured.width_px,
                height_px: captured.height_px,
            };
            if captured.width_px > u32::from(u16::MAX) || captured.height_px > u32::from(u16::MAX) {
                return Err(too_large());
            }
            let jpeg = jpeg_gray(
                &captured.gray,
                captured.width_px as usize,
                captured.height_px as usize,
                quality,
            )?;
            (ImageEncoding::Jpeg, Bytes::from(jpeg))
        }
    };
    let image = FrameImage::new(
        PixelFormat::Gray8,
        encoding,
        captured.width_px,
        captured.height_px,
        data,
    )?;
    let frame = CameraFrame {
        sequence,
        capture_time_ns: captured.capture_time_ns,
        hmd_from_camera: captured.hmd_from_camera,
        camera_id,
        intrinsics_override: None,
        image,
    };
    Ok(v1::CameraFrame::from(&frame))
}

thread_local! {
    /// One libjpeg-turbo compressor per thread (it is not `Send`), built on first use.
    static COMPRESSOR: RefCell<Option<turbojpeg::Compressor>> = const { RefCell::new(None) };
}

/// `gray` (`width × height`, rows packed) as a baseline grey JPEG at `quality` (clamped to
/// 1–100).
fn jpeg_gray(
    gray: &[u8],
    width: usize,
    height: usize,
    quality: u8,
) -> Result<Vec<u8>, EncodeError> {
    let jpeg_error = |e: turbojpeg::Error| EncodeError::Jpeg(e.to_string());
    if gray.len() != width * height {
        return Err(EncodeError::Jpeg(format!(
            "{} bytes of pixels for a {width}x{height} grey frame",
            gray.len()
        )));
    }
    COMPRESSOR.with(|cell| {
        let mut slot = cell
            .try_borrow_mut()
            .map_err(|_| EncodeError::Jpeg("compressor re-entered".to_owned()))?;
        let compressor = match &mut *slot {
            Some(c) => c,
            None => {
                let mut c = turbojpeg::Compressor::new().map_err(jpeg_error)?;
                c.set_subsamp(turbojpeg::Subsamp::Gray)
                    .map_err(jpeg_error)?;
                slot.insert(c)
            }
        };
        compressor
            .set_quality(i32::from(quality.clamp(1, 100)))
            .map_err(jpeg_error)?;
        compressor
            .compress_to_vec(turbojpeg::Image {
                pixels: gray,
                width,
                pitch: width,
                height,
                format: turbojpeg::PixelFormat::GRAY,
            })
            .map_err(jpeg_error)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Isometry3;

    fn captured() -> CapturedFrame {
        let gray: Vec<u8> = (0..64u32 * 48).map(|i| (i % 64 * 4) as u8).collect();
        CapturedFrame {
            capture_time_ns: 123,
            hmd_from_camera: Isometry3::translation(1.0, 2.0, 3.0),
            width_px: 64,
            height_px: 48,
            gray: Bytes::from(gray),
        }
    }

    #[test]
    fn raw_frames_carry_the_pixels_and_jpeg_frames_are_smaller() {
        let raw = encode(&captured(), 0, 7, Encoding::RawGray).unwrap();
        assert_eq!(raw.sequence, 7);
        assert_eq!(raw.stride_bytes, 64);
        assert_eq!(raw.data.len(), 64 * 48);
        let jpeg = encode(&captured(), 0, 8, Encoding::Jpeg { quality: 80 }).unwrap();
        assert_eq!(jpeg.encoding, v1::ImageEncoding::Jpeg as i32);
        assert!(jpeg.data.starts_with(&[0xff, 0xd8]));
        assert!(jpeg.data.len() < raw.data.len());
    }

    #[test]
    fn jpeg_frames_decode_to_the_captured_pixels_within_the_quality_loss() {
        use crate::source::convert::{CaptureFormat, to_gray};
        let frame = captured();
        let mut sizes = Vec::new();
        for (quality, max_error) in [(50u8, 40u8), (95, 8)] {
            let jpeg = encode(&frame, 0, 1, Encoding::Jpeg { quality }).unwrap();
            let gray = to_gray(CaptureFormat::Mjpg, 64, 48, 64, &jpeg.data).unwrap();
            let worst = gray
                .iter()
                .zip(frame.gray.iter())
                .map(|(a, b)| a.abs_diff(*b))
                .max()
                .unwrap();
            assert!(worst <= max_error, "quality {quality}: off by {worst}");
            sizes.push(jpeg.data.len());
        }
        assert!(sizes[0] < sizes[1], "{sizes:?}");
    }

    #[test]
    fn a_frame_too_large_for_jpeg_is_refused() {
        let frame = CapturedFrame {
            width_px: 70_000,
            height_px: 1,
            gray: Bytes::from(vec![0u8; 70_000]),
            ..captured()
        };
        assert_eq!(
            encode(&frame, 0, 1, Encoding::Jpeg { quality: 90 }),
            Err(EncodeError::TooLargeForJpeg {
                width_px: 70_000,
                height_px: 1
            })
        );
    }
}
