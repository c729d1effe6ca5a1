//! Camera pixel formats to 8-bit grey, the only format the tracker needs.
//!
//! - `GREY`: copied row by row (the driver's stride dropped).
//! - `YUYV`, `UYVY` (packed 4:2:2): the luma byte of each pixel.
//! - `NV12`, `YU12`, `YV12` (planar 4:2:0): the luma plane, the first
//!   `height × stride` bytes.
//! - `MJPG`: decoded to luma only with zune-jpeg. UVC webcams usually leave
//!   the Huffman tables out of their frames (the AVI1 "motion JPEG"
//!   convention, which fixes them to the standard ones); a frame without a
//!   DHT segment gets the standard tables of ITU-T T.81 Annex K.3 inserted
//!   before its scan, as ffmpeg's `mjpeg2jpeg` does.
//!
//! Luma is taken as it comes: with limited-range ("video") quantisation
//! black is 16 and white 235, which marker detection does not mind (it
//! thresholds locally).

use zune_core::bytestream::ZCursor;
use zune_core::colorspace::ColorSpace;
use zune_core::options::DecoderOptions;
use zune_jpeg::JpegDecoder;

/// A pixel format this source converts, by its V4L2 four-character code.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CaptureFormat {
    Grey,
    Yuyv,
    Uyvy,
    Nv12,
    Yu12,
    Yv12,
    Mjpg,
}

impl CaptureFormat {
    /// In the order a webcam source prefers them when none is asked for:
    /// no conversion, then the cheapest.
    pub const PREFERENCE: [CaptureFormat; 7] = [
        CaptureFormat::Grey,
        CaptureFormat::Yuyv,
        CaptureFormat::Uyvy,
        CaptureFormat::Nv12,
        CaptureFormat::Yu12,
        CaptureFormat::Yv12,
        CaptureFormat::Mjpg,
    ];

    pub fn fourcc(self) -> [u8; 4] {
        match self {
            CaptureFormat::Grey => *b"GREY",
            CaptureFormat::Yuyv => *b"YUYV",
            CaptureFormat::Uyvy => *b"UYVY",
            CaptureFormat::Nv12 => *b"NV12",
            CaptureFormat::Yu12 => *b"YU12",
            CaptureFormat::Yv12 => *b"YV12",
            CaptureFormat::Mjpg => *b"MJPG",
        }
    }

    pub fn from_fourcc(fourcc: [u8; 4]) -> Option<Self> {
        Self::PREFERENCE.into_iter().find(|f| f.fourcc() == fourcc)
    }

    /// Bytes per pixel of the luma samples' row (the minimum stride).
    fn min_stride_bytes(self, width_px: u32) -> usize {
        let width = width_px as usize;
        match self {
            CaptureFormat::Yuyv | CaptureFormat::Uyvy => width * 2,
            _ => width,
        }
    }
}

impl std::fmt::Display for CaptureFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&String::from_utf8_lossy(&self.fourcc()))
    }
}

impl std::str::FromStr for CaptureFormat {
    type Err = String;

    /// A four-character code, case-insensitive (`yuyv`, `MJPG`).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let upper = s.to_ascii_uppercase();
        <[u8; 4]>::try_from(upper.as_bytes())
            .ok()
            .and_then(Self::from_fourcc)
            .ok_or_else(|| {
                let known: Vec<String> = Self::PREFERENCE.iter().map(ToString::to_string).collect();
                format!("unknown pixel format {s:?}; known: {}", known.join(", "))
            })
    }
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ConvertError {
    #[error(
        "{format} frame of {width_px}x{height_px}: stride {stride_bytes} bytes is below the {min_bytes} of a row"
    )]
    Stride {
        format: CaptureFormat,
        width_px: u32,
        height_px: u32,
        stride_bytes: usize,
        min_bytes: usize,
    },
    #[error(
        "{format} frame of {width_px}x{height_px} (stride {stride_bytes}): {got_bytes} bytes, at least {needed_bytes} needed"
    )]
    Truncated {
        format: CaptureFormat,
        width_px: u32,
        height_px: u32,
        stride_bytes: usize,
        needed_bytes: usize,
        got_bytes: usize,
    },
    #[error("MJPG frame: {0}")]
    Jpeg(String),
    #[error(
        "MJPG frame is {got_width_px}x{got_height_px}, the capture format {width_px}x{height_px}"
    )]
    JpegSize {
        width_px: u32,
        height_px: u32,
        got_width_px: u32,
        got_height_px: u32,
    },
}

/// One captured buffer in `format`, `width_px × height_px`, rows
/// `stride_bytes` apart (V4L2's `bytesperline`; 0: packed). For `MJPG`,
/// `data` is the compressed frame (the buffer's `bytesused`) and the stride
/// is ignored. Returns the grey image, `width_px` bytes per row.
pub fn to_gray(
    format: CaptureFormat,
    width_px: u32,
    height_px: u32,
    stride_bytes: usize,
    data: &[u8],
) -> Result<Vec<u8>, ConvertError> {
    if format == CaptureFormat::Mjpg {
        return decode_mjpg(width_px, height_px, data);
    }
    let (width, height) = (width_px as usize, height_px as usize);
    let min_bytes = format.min_stride_bytes(width_px);
    let stride = if stride_bytes == 0 {
        min_bytes
    } else {
        stride_bytes
    };
    if stride < min_bytes {
        return Err(ConvertError::Stride {
            format,
            width_px,
            height_px,
            stride_bytes: stride,
            min_bytes,
        });
    }
    // The last row need not be padded to the stride.
    let needed_bytes = if height == 0 {
        0
    } else {
        (height - 1) * stride + min_bytes
    };
    if data.len() < needed_bytes {
        return Err(ConvertError::Truncated {
            format,
            width_px,
            height_px,
            stride_bytes: stride,
            needed_bytes,
            got_bytes: data.len(),
        });
    }
    let mut gray = Vec::with_capacity(width * height);
    let rows = data.chunks(stride).take(height);
    match format {
        CaptureFormat::Yuyv => rows.for_each(|row| gray.extend(row[..min_bytes].iter().step_by(2))),
        CaptureFormat::Uyvy => {
            rows.for_each(|row| gray.extend(row[1..min_bytes].iter().step_by(2)));
        }
        _ => rows.for_each(|row| gray.extend_from_slice(&row[..min_bytes])),
    }
    Ok(gray)
}

fn decode_mjpg(width_px: u32, height_px: u32, data: &[u8]) -> Result<Vec<u8>, ConvertError> {
    let with_tables;
    let data = match insert_standard_huffman_tables(data)? {
        Some(completed) => {
            with_tables = completed;
            with_tables.as_slice()
        }
        None => data,
    };
    let options = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::Luma);
    let mut decoder = JpegDecoder::new_with_options(ZCursor::new(data), options);
    let gray = decoder
        .decode()
        .map_err(|e| ConvertError::Jpeg(e.to_string()))?;
    let info = decoder
        .info()
        .ok_or_else(|| ConvertError::Jpeg("no frame header".to_owned()))?;
    let (got_width_px, got_height_px) = (u32::from(info.width), u32::from(info.height));
    if (got_width_px, got_height_px) != (width_px, height_px)
        || gray.len() != width_px as usize * height_px as usize
    {
        return Err(ConvertError::JpegSize {
            width_px,
            height_px,
            got_width_px,
            got_height_px,
        });
    }
    Ok(gray)
}

const SOI: u8 = 0xd8;
const DHT: u8 = 0xc4;
const SOS: u8 = 0xda;

/// The frame with a DHT segment of the standard tables inserted before its
/// first scan, or `None` when it has Huffman tables of its own.
pub fn insert_standard_huffman_tables(jpeg: &[u8]) -> Result<Option<Vec<u8>>, ConvertError> {
    let bad = |what: &str| ConvertError::Jpeg(what.to_owned());
    if jpeg.get(..2) != Some(&[0xff, SOI]) {
        return Err(bad("does not start with a JPEG start-of-image marker"));
    }
    let mut at = 2;
    loop {
        let (Some(&0xff), Some(&marker)) = (jpeg.get(at), jpeg.get(at + 1)) else {
            return Err(bad("ends, or has a stray byte, before its scan"));
        };
        match marker {
            // Fill bytes before a marker.
            0xff => at += 1,
            DHT => return Ok(None),
            SOS => {
                let mut completed = Vec::with_capacity(jpeg.len() + STANDARD_DHT_BYTES);
                completed.extend_from_slice(&jpeg[..at]);
                push_standard_dht(&mut completed);
                completed.extend_from_slice(&jpeg[at..]);
                return Ok(Some(completed));
            }
            // Markers without a length.
            0x01 | 0xd0..=0xd7 => at += 2,
            _ => {
                let (Some(&high), Some(&low)) = (jpeg.get(at + 2), jpeg.get(at + 3)) else {
                    return Err(bad("a segment header is cut short"));
                };
                at += 2 + usize::from(u16::from_be_bytes([high, low]));
            }
        }
    }
}

/// (table class and id, code counts per length 1–16, symbols): ITU-T T.81
/// Annex K.3, tables K.3 to K.6.
const STANDARD_TABLES: [(u8, [u8; 16], &[u8]); 4] = [
    (0x00, LUMA_DC_COUNTS, &DC_SYMBOLS),
    (0x10, LUMA_AC_COUNTS, &LUMA_AC_SYMBOLS),
    (0x01, CHROMA_DC_COUNTS, &DC_SYMBOLS),
    (0x11, CHROMA_AC_COUNTS, &CHROMA_AC_SYMBOLS),
];
/// Marker, length, and per table its class/id, 16 counts and 12 or 162 symbols.
const STANDARD_DHT_BYTES: usize = 2 + 2 + 4 * (1 + 16) + 2 * 12 + 2 * 162;

fn push_standard_dht(out: &mut Vec<u8>) {
    let length = (STANDARD_DHT_BYTES - 2) as u16;
    out.extend_from_slice(&[0xff, DHT]);
    out.extend_from_slice(&length.to_be_bytes());
    for (class_id, counts, symbols) in STANDARD_TABLES {
        out.push(class_id);
        out.extend_from_slice(&counts);
        out.extend_from_slice(symbols);
    }
}

const LUMA_DC_COUNTS: [u8; 16] = [0, 1, 5, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0];
const CHROMA_DC_COUNTS: [u8; 16] = [0, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0];
const DC_SYMBOLS: [u8; 12] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11];
const LUMA_AC_COUNTS: [u8; 16] = [0, 2, 1, 3, 3, 2, 4, 3, 5, 5, 4, 4, 0, 0, 1, 0x7d];
const CHROMA_AC_COUNTS: [u8; 16] = [0, 2, 1, 2, 4, 4, 3, 4, 7, 5, 4, 4, 0, 1, 2, 0x77];
#[rustfmt::skip]
const LUMA_AC_SYMBOLS: [u8; 162] = [
    0x01, 0x02, 0x03, 0x00, 0x04, 0x11, 0x05, 0x12, 0x21, 0x31, 0x41, 0x06, 0x13, 0x51, 0x61, 0x07,
    0x22, 0x71, 0x14, 0x32, 0x81, 0x91, 0xA1, 0x08, 0x23, 0x42, 0xB1, 0xC1, 0x15, 0x52, 0xD1, 0xF0,
    0x24, 0x33, 0x62, 0x72, 0x82, 0x09, 0x0A, 0x16, 0x17, 0x18, 0x19, 0x1A, 0x25, 0x26, 0x27, 0x28,
    0x29, 0x2A, 0x34, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3A, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48, 0x49,
    0x4A, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5A, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68, 0x69,
    0x6A, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7A, 0x83, 0x84, 0x85, 0x86, 0x87, 0x88, 0x89,
    0x8A, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9A, 0xA2, 0xA3, 0xA4, 0xA5, 0xA6, 0xA7,
    0xA8, 0xA9, 0xAA, 0xB2, 0xB3, 0xB4, 0xB5, 0xB6, 0xB7, 0xB8, 0xB9, 0xBA, 0xC2, 0xC3, 0xC4, 0xC5,
    0xC6, 0xC7, 0xC8, 0xC9, 0xCA, 0xD2, 0xD3, 0xD4, 0xD5, 0xD6, 0xD7, 0xD8, 0xD9, 0xDA, 0xE1, 0xE2,
    0xE3, 0xE4, 0xE5, 0xE6, 0xE7, 0xE8, 0xE9, 0xEA, 0xF1, 0xF2, 0xF3, 0xF4, 0xF5, 0xF6, 0xF7, 0xF8,
    0xF9, 0xFA,
];
#[rustfmt::skip]
const CHROMA_AC_SYMBOLS: [u8; 162] = [
    0x00, 0x01, 0x02, 0x03, 0x11, 0x04, 0x05, 0x21, 0x31, 0x06, 0x12, 0x41, 0x51, 0x07, 0x61, 0x71,
    0x13, 0x22, 0x32, 0x81, 0x08, 0x14, 0x42, 0x91, 0xA1, 0xB1, 0xC1, 0x09, 0x23, 0x33, 0x52, 0xF0,
    0x15, 0x62, 0x72, 0xD1, 0x0A, 0x16, 0x24, 0x34, 0xE1, 0x25, 0xF1, 0x17, 0x18, 0x19, 0x1A, 0x26,
    0x27, 0x28, 0x29, 0x2A, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3A, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48,
    0x49, 0x4A, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5A, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68,
    0x69, 0x6A, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7A, 0x82, 0x83, 0x84, 0x85, 0x86, 0x87,
    0x88, 0x89, 0x8A, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9A, 0xA2, 0xA3, 0xA4, 0xA5,
    0xA6, 0xA7, 0xA8, 0xA9, 0xAA, 0xB2, 0xB3, 0xB4, 0xB5, 0xB6, 0xB7, 0xB8, 0xB9, 0xBA, 0xC2, 0xC3,
    0xC4, 0xC5, 0xC6, 0xC7, 0xC8, 0xC9, 0xCA, 0xD2, 0xD3, 0xD4, 0xD5, 0xD6, 0xD7, 0xD8, 0xD9, 0xDA,
    0xE2, 0xE3, 0xE4, 0xE5, 0xE6, 0xE7, 0xE8, 0xE9, 0xEA, 0xF2, 0xF3, 0xF4, 0xF5, 0xF6, 0xF7, 0xF8,
    0xF9, 0xFA,
];

#[cfg(test)]
mod tests {
    use super::*;

    /// A grey test pattern (gradient and a dark square), `width × height`.
    fn pattern(width: u32, height: u32) -> Vec<u8> {
        (0..height)
            .flat_map(|y| {
                (0..width).map(move |x| {
                    if (8..24).contains(&x) && (8..24).contains(&y) {
                        20
                    } else {
                        (40 + x * 3 + y) as u8
                    }
                })
            })
            .collect()
    }

    fn jpeg(gray: &[u8], width: u32, height: u32, quality: u8) -> Vec<u8> {
        let mut out = Vec::new();
        jpeg_encoder::Encoder::new(&mut out, quality)
            .encode(
                gray,
                width as u16,
                height as u16,
                jpeg_encoder::ColorType::Luma,
            )
            .unwrap();
        out
    }

    /// Removes every DHT segment, as a UVC webcam sends its frames.
    fn strip_dht(jpeg: &[u8]) -> Vec<u8> {
        let mut out = jpeg[..2].to_vec();
        let mut at = 2;
        while jpeg[at + 1] != SOS {
            let length = usize::from(u16::from_be_bytes([jpeg[at + 2], jpeg[at + 3]]));
            if jpeg[at + 1] != DHT {
                out.extend_from_slice(&jpeg[at..at + 2 + length]);
            }
            at += 2 + length;
        }
        out.extend_from_slice(&jpeg[at..]);
        out
    }

    fn max_difference(a: &[u8], b: &[u8]) -> u8 {
        a.iter().zip(b).map(|(a, b)| a.abs_diff(*b)).max().unwrap()
    }

    #[test]
    fn yuyv_and_uyvy_keep_the_luma_bytes_and_drop_the_stride_padding() {
        // 2x2 pixels, rows padded to 6 bytes: Y0 U Y1 V | pad pad.
        let yuyv = [10, 128, 20, 129, 0, 0, 30, 130, 40, 131, 0, 0];
        assert_eq!(
            to_gray(CaptureFormat::Yuyv, 2, 2, 6, &yuyv).unwrap(),
            [10, 20, 30, 40]
        );
        let uyvy = [128, 10, 129, 20, 0, 0, 130, 30, 131, 40];
        // The last row without its padding is enough.
        assert_eq!(
            to_gray(CaptureFormat::Uyvy, 2, 2, 6, &uyvy).unwrap(),
            [10, 20, 30, 40]
        );
    }

    #[test]
    fn grey_and_planar_formats_copy_the_luma_rows() {
        let grey = [1, 2, 9, 3, 4, 9];
        assert_eq!(
            to_gray(CaptureFormat::Grey, 2, 2, 3, &grey).unwrap(),
            [1, 2, 3, 4]
        );
        // NV12: the 2x2 luma plane, then interleaved chroma.
        let nv12 = [1, 2, 3, 4, 128, 128];
        assert_eq!(
            to_gray(CaptureFormat::Nv12, 2, 2, 0, &nv12).unwrap(),
            [1, 2, 3, 4]
        );
    }

    #[test]
    fn a_short_buffer_or_stride_is_an_error_naming_the_sizes() {
        let error = to_gray(CaptureFormat::Yuyv, 4, 2, 0, &[0; 12])
            .unwrap_err()
            .to_string();
        assert!(
            error.contains("YUYV") && error.contains("4x2") && error.contains("16"),
            "{error}"
        );
        let error = to_gray(CaptureFormat::Yuyv, 4, 2, 6, &[0; 16])
            .unwrap_err()
            .to_string();
        assert!(error.contains("stride 6") && error.contains("8"), "{error}");
    }

    /// JPEG's loss, for the pattern at quality 95 (grey levels).
    const JPEG_TOLERANCE: u8 = 12;

    #[test]
    fn mjpg_frames_decode_to_grey_with_or_without_huffman_tables() {
        let (width, height) = (64, 48);
        let gray = pattern(width, height);
        let full = jpeg(&gray, width, height, 95);
        let decoded = to_gray(CaptureFormat::Mjpg, width, height, 0, &full).unwrap();
        assert!(max_difference(&decoded, &gray) <= JPEG_TOLERANCE);
        // jpeg-encoder writes the standard tables, so the webcam form of the
        // same frame decodes to the same pixels.
        let webcam = strip_dht(&full);
        assert!(webcam.len() < full.len());
        assert!(insert_standard_huffman_tables(&full).unwrap().is_none());
        assert_eq!(
            to_gray(CaptureFormat::Mjpg, width, height, 0, &webcam).unwrap(),
            decoded
        );
    }

    #[test]
    fn bad_mjpg_frames_are_errors_not_panics() {
        let (width, height) = (64, 48);
        let full = jpeg(&pattern(width, height), width, height, 90);
        for bad in [&full[..0], &full[..1], &full[..40], &[0u8; 64][..]] {
            assert!(to_gray(CaptureFormat::Mjpg, width, height, 0, bad).is_err());
        }
        let error = to_gray(CaptureFormat::Mjpg, 32, 24, 0, &full)
            .unwrap_err()
            .to_string();
        assert!(
            error.contains("64x48") && error.contains("32x24"),
            "{error}"
        );
    }

    #[test]
    fn pixel_formats_parse_from_their_four_character_codes() {
        assert_eq!("yuyv".parse::<CaptureFormat>(), Ok(CaptureFormat::Yuyv));
        assert_eq!(CaptureFormat::Mjpg.to_string(), "MJPG");
        let error = "RGB3".parse::<CaptureFormat>().unwrap_err();
        assert!(error.contains("RGB3") && error.contains("MJPG"), "{error}");
    }
}
