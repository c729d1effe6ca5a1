//! The size an encoded image declares in its own header, read without decoding it: the JPEG
//! frame header (`SOFn`, ITU-T T.81 §B.2.2) and the PNG `IHDR` chunk (PNG spec §11.2.2). A frame
//! is refused before any decoder sees it when its bytes are not of the declared format or
//! declare another size than the frame's: so a header cannot send another format to a
//! different decoder, and a small payload cannot make the server allocate a huge image.
//!
//! Written here (a few dozen lines, bounds-checked, no allocation) because the decoders read the
//! whole stream first; this runs on every frame from outside.

use super::ImageEncoding;

/// Why an encoded image's header was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum HeaderError {
    #[error("not a {0} (its first bytes are not the {0} signature)")]
    Signature(&'static str),
    #[error("the {encoding} header ends before {what}")]
    Truncated {
        encoding: &'static str,
        what: &'static str,
    },
    #[error("the JPEG has no frame header (SOF) before its first scan")]
    NoJpegFrame,
    #[error("malformed JPEG marker segment at byte {offset}")]
    BadSegment { offset: usize },
}

/// (width, height) in pixels declared by a PNG or JPEG; `None` for raw pixels.
pub fn declared_size(
    encoding: ImageEncoding,
    data: &[u8],
) -> Result<Option<(u32, u32)>, HeaderError> {
    match encoding {
        ImageEncoding::Raw { .. } => Ok(None),
        ImageEncoding::Png => png_size(data).map(Some),
        ImageEncoding::Jpeg => jpeg_size(data).map(Some),
    }
}

const PNG_SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a];

fn be32(b: &[u8]) -> u32 {
    u32::from_be_bytes([b[0], b[1], b[2], b[3]])
}

fn png_size(data: &[u8]) -> Result<(u32, u32), HeaderError> {
    if data.len() < 8 || data[..8] != PNG_SIGNATURE {
        return Err(HeaderError::Signature("PNG"));
    }
    // The first chunk must be IHDR: length (4), type (4), width (4), height (4).
    let ihdr = data.get(8..24).ok_or(HeaderError::Truncated {
        encoding: "PNG",
        what: "its IHDR chunk",
    })?;
    if &ihdr[4..8] != b"IHDR" {
        return Err(HeaderError::Truncated {
            encoding: "PNG",
            what: "its IHDR chunk (the first chunk is another)",
        });
    }
    Ok((be32(&ihdr[8..12]), be32(&ihdr[12..16])))
}

fn jpeg_size(data: &[u8]) -> Result<(u32, u32), HeaderError> {
    if data.len() < 3 || data[..3] != [0xff, 0xd8, 0xff] {
        return Err(HeaderError::Signature("JPEG"));
    }
    let truncated = HeaderError::Truncated {
        encoding: "JPEG",
        what: "its frame header",
    };
    let mut at = 2;
    loop {
        // A marker: one or more 0xFF fill bytes, then its code.
        if *data.get(at).ok_or(truncated.clone())? != 0xff {
            return Err(HeaderError::BadSegment { offset: at });
        }
        while data.get(at) == Some(&0xff) {
            at += 1;
        }
        let code = *data.get(at).ok_or(truncated.clone())?;
        at += 1;
        match code {
            // Markers without a segment: TEM, RSTn, SOI.
            0x01 | 0xd0..=0xd8 => continue,
            // Start of scan or end of image before any frame header.
            0xd9 | 0xda => return Err(HeaderError::NoJpegFrame),
            _ => {}
        }
        let length = data.get(at..at + 2).ok_or(truncated.clone())?;
        let length = usize::from(u16::from_be_bytes([length[0], length[1]]));
        if length < 2 {
            return Err(HeaderError::BadSegment { offset: at });
        }
        // SOF0..SOF15 but DHT (C4), JPG (C8) and DAC (CC): precision, height, width.
        if matches!(code, 0xc0..=0xcf) && !matches!(code, 0xc4 | 0xc8 | 0xcc) {
            let sof = data.get(at + 2..at + 7).ok_or(truncated)?;
            let height = u32::from(u16::from_be_bytes([sof[1], sof[2]]));
            let width = u32::from(u16::from_be_bytes([sof[3], sof[4]]));
            return Ok((width, height));
        }
        at += length;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// SOI, an APP0 segment, a DQT-sized dummy segment, SOF0 of `w`x`h`, then SOS.
    fn jpeg_header(w: u16, h: u16) -> Vec<u8> {
        let mut b = vec![0xff, 0xd8];
        b.extend([0xff, 0xe0, 0x00, 0x10]);
        b.extend(b"JFIF\0\x01\x01\x00\x00\x01\x00\x01\x00\x00");
        b.extend([0xff, 0xdb, 0x00, 0x04, 0x00, 0x01]);
        b.extend([0xff, 0xff, 0xc0, 0x00, 0x0b, 0x08]);
        b.extend(h.to_be_bytes());
        b.extend(w.to_be_bytes());
        b.extend([0x01, 0x01, 0x11, 0x00]);
        b.extend([0xff, 0xda, 0x00, 0x08, 0x01, 0x01, 0x00, 0x00, 0x3f, 0x00]);
        b
    }

    fn png_header(w: u32, h: u32) -> Vec<u8> {
        let mut b = PNG_SIGNATURE.to_vec();
        b.extend(13u32.to_be_bytes());
        b.extend(b"IHDR");
        b.extend(w.to_be_bytes());
        b.extend(h.to_be_bytes());
        b.extend([8, 0, 0, 0, 0]);
        b
    }

    #[test]
    fn the_declared_size_is_read_from_the_jpeg_frame_header_and_the_png_ihdr() {
        assert_eq!(jpeg_size(&jpeg_header(1280, 720)), Ok((1280, 720)));
        assert_eq!(png_size(&png_header(32_000, 32_000)), Ok((32_000, 32_000)));
    }

    #[test]
    fn another_format_or_a_header_without_a_frame_is_refused() {
        let tiff = b"II*\0\x08\0\0\0";
        assert_eq!(jpeg_size(tiff), Err(HeaderError::Signature("JPEG")));
        assert_eq!(
            png_size(&jpeg_header(8, 8)),
            Err(HeaderError::Signature("PNG"))
        );
        assert_eq!(
            jpeg_size(&png_header(8, 8)),
            Err(HeaderError::Signature("JPEG"))
        );
        let mut scan_first = jpeg_header(8, 8);
        let sof = scan_first
            .windows(2)
            .position(|w| w == [0xff, 0xc0])
            .unwrap();
        scan_first[sof + 1] = 0xda;
        assert_eq!(jpeg_size(&scan_first), Err(HeaderError::NoJpegFrame));
    }

    #[test]
    fn every_truncation_and_random_bytes_give_an_error_not_a_panic() {
        let jpeg = jpeg_header(640, 480);
        let sof_end = jpeg.windows(2).position(|w| w == [0xff, 0xc0]).unwrap() + 9;
        for n in 0..sof_end {
            assert!(jpeg_size(&jpeg[..n]).is_err(), "{n} bytes");
        }
        let png = png_header(640, 480);
        for n in 0..24 {
            assert!(png_size(&png[..n]).is_err(), "{n} bytes");
        }
        // A small linear congruential generator: the same 20 000 inputs every run.
        let mut state: u64 = 0x5eed;
        let mut next = || {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1);
            (state >> 33) as u8
        };
        for len in 0..20_000usize {
            let mut bytes: Vec<u8> = (0..len % 64).map(|_| next()).collect();
            if len % 2 == 0 && bytes.len() >= 3 {
                bytes[..3].copy_from_slice(&[0xff, 0xd8, 0xff]);
            }
            let _ = jpeg_size(&bytes);
            let _ = png_size(&bytes);
        }
    }
}
