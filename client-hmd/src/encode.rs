//! Frame encodings on the headset: raw grey, or JPEG at a chosen quality
//! (jpeg-encoder, baseline, 4:2:0 irrelevant for grey).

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
            let width = u16::try_from(captured.width_px).map_err(|_| too_large())?;
            let height = u16::try_from(captured.height_px).map_err(|_| too_large())?;
            let mut jpeg = Vec::with_capacity(captured.gray.len() / 4);
            jpeg_encoder::Encoder::new(&mut jpeg, quality.clamp(1, 100))
                .encode(&captured.gray, width, height, jpeg_encoder::ColorType::Luma)
                .map_err(|e| EncodeError::Jpeg(e.to_string()))?;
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
}
