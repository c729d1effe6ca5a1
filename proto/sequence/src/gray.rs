//! A frame image as 8-bit grey, whatever its encoding: what a frame-sequence folder stores and
//! what a replay sends. JPEG and PNG are decoded (their size was checked against the frame's
//! when the [`FrameImage`] was made, so a decoder never meets a size it was not told); raw grey
//! is copied without its row padding, the luma plane of NV12 taken as is, and colour converted
//! with the Rec. 601 weights (the grey JPEG itself uses).

use surgnav_core::frame::{FrameImage, ImageEncoding, PixelFormat};

/// `image` as grey, row-major without padding, `width_px × height_px` bytes.
pub fn gray_pixels(image: &FrameImage) -> Result<Vec<u8>, String> {
    let (width_px, height_px) = (image.width_px(), image.height_px());
    let (w, h) = (width_px as usize, height_px as usize);
    let decode = |format: image::ImageFormat, name: &str| -> Result<Vec<u8>, String> {
        let decoded = image::load_from_memory_with_format(image.data(), format)
            .map_err(|e| format!("{name} does not decode: {e}"))?
            .into_luma8();
        if decoded.dimensions() != (width_px, height_px) {
            return Err(format!(
                "{name} is {}x{}, the frame says {width_px}x{height_px}",
                decoded.width(),
                decoded.height()
            ));
        }
        Ok(decoded.into_raw())
    };
    match image.encoding() {
        ImageEncoding::Jpeg => decode(image::ImageFormat::Jpeg, "JPEG"),
        ImageEncoding::Png => decode(image::ImageFormat::Png, "PNG"),
        ImageEncoding::Raw { stride_bytes } => {
            let bpp = image.format().bytes_per_pixel() as usize;
            let stride = stride_bytes as usize;
            let data = image.data();
            let mut gray = Vec::with_capacity(w * h);
            for row in 0..h {
                // FrameImage::new checked that every row lies inside the data.
                let Some(pixels) = data.get(row * stride..row * stride + w * bpp) else {
                    return Err(format!(
                        "row {row} lies outside the frame's {} bytes",
                        data.len()
                    ));
                };
                match image.format() {
                    PixelFormat::Gray8 | PixelFormat::Nv12 => gray.extend_from_slice(pixels),
                    PixelFormat::Rgb8 => {
                        gray.extend(pixels.chunks_exact(3).map(|p| luma(p[0], p[1], p[2])))
                    }
                    PixelFormat::Bgr8 => {
                        gray.extend(pixels.chunks_exact(3).map(|p| luma(p[2], p[1], p[0])))
                    }
                    PixelFormat::Rgba8 => {
                        gray.extend(pixels.chunks_exact(4).map(|p| luma(p[0], p[1], p[2])))
                    }
                    PixelFormat::Bgra8 => {
                        gray.extend(pixels.chunks_exact(4).map(|p| luma(p[2], p[1], p[0])))
                    }
                }
            }
            Ok(gray)
        }
    }
}

fn luma(r: u8, g: u8, b: u8) -> u8 {
    let y = 0.299 * f32::from(r) + 0.587 * f32::from(g) + 0.114 * f32::from(b);
    y.round().clamp(0.0, 255.0) as u8
}
