//! One baseline JPEG from horizontal strips encoded apart (in parallel), so
//! that encoding a frame takes a fraction of one core's time.
//!
//! A grey baseline JPEG is a header (quantisation and Huffman tables, the
//! frame size) and one entropy-coded scan of 8x8 blocks, left to right, top
//! to bottom. Two things tie a block to the ones before it: the DC predictor
//! and the bit position. A restart marker resets both, so a scan cut at a
//! block row into intervals, each closed by `RSTn`, can be coded interval by
//! interval, independently. That is what the strips are: each is encoded as
//! a JPEG of its own (same quality, so the same standard tables), and
//! [`join_strips`] keeps the first strip's header, with the frame's full
//! height and a restart interval of one strip (`DRI`), and concatenates the
//! strips' scans with `RST0..RST7` between them. The result is one standard
//! JPEG that any decoder reads, decoding to exactly the pixels a single
//! encoding of the frame gives: the blocks, their quantisation and their
//! codes are the same; only the DC predictor restarts at each strip.
//!
//! Written here because libjpeg-turbo encodes a frame on one thread only, and
//! on the headset the encoding is on every frame's path from capture to
//! update. Free of IO.

/// How a frame is cut into strips.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StripPlan {
    /// Pixel rows of every strip but the last (a multiple of 8); the last
    /// has what is left.
    pub rows_per_strip: usize,
    pub strips: usize,
    /// 8x8 blocks per strip: the restart interval written in `DRI`.
    pub restart_interval_blocks: u16,
}

/// The plan for a `width × height` grey frame in about `strips` strips: whole
/// block rows, as even as whole rows allow, and at most 65535 blocks each
/// (`DRI`'s field). `None` when one strip is all there is (one asked for, or
/// fewer than two block rows) or the frame is empty.
pub fn strip_plan(width: usize, height: usize, strips: usize) -> Option<StripPlan> {
    let blocks_per_row = width.div_ceil(8);
    let block_rows = height.div_ceil(8);
    if strips < 2 || block_rows < 2 || blocks_per_row == 0 || blocks_per_row > usize::from(u16::MAX)
    {
        return None;
    }
    let most_rows = usize::from(u16::MAX) / blocks_per_row;
    let block_rows_per_strip = block_rows.div_ceil(strips.min(block_rows)).min(most_rows);
    let strips = block_rows.div_ceil(block_rows_per_strip);
    let restart_interval_blocks = u16::try_from(block_rows_per_strip * blocks_per_row).ok()?;
    (strips >= 2).then_some(StripPlan {
        rows_per_strip: block_rows_per_strip * 8,
        strips,
        restart_interval_blocks,
    })
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum JoinError {
    #[error("strip {strip}: {what} at byte {offset}")]
    Malformed {
        strip: usize,
        offset: usize,
        what: &'static str,
    },
    #[error("strip {strip}'s tables differ from strip 0's: it cannot share their header")]
    DifferentTables { strip: usize },
    #[error("strip {strip} already has restart markers")]
    AlreadyRestarted { strip: usize },
    #[error("no strips to join")]
    Empty,
}

const SOI: u8 = 0xd8;
const EOI: u8 = 0xd9;
const SOS: u8 = 0xda;
const DRI: u8 = 0xdd;
const SOF0: u8 = 0xc0;
const RST0: u8 = 0xd0;

/// A baseline JPEG cut at its scan: the header's segments (marker and body)
/// and the entropy-coded bytes between the scan header and `EOI`.
struct Parsed<'a> {
    /// (marker, the segment's bytes from its 0xFF to its end).
    segments: Vec<(u8, &'a [u8])>,
    scan: &'a [u8],
}

fn parse(jpeg: &[u8], strip: usize) -> Result<Parsed<'_>, JoinError> {
    let malformed = |offset, what| JoinError::Malformed {
        strip,
        offset,
        what,
    };
    if jpeg.get(..2) != Some(&[0xff, SOI]) {
        return Err(malformed(0, "no SOI"));
    }
    let mut segments = Vec::new();
    let mut at = 2;
    loop {
        let (Some(&0xff), Some(&marker)) = (jpeg.get(at), jpeg.get(at + 1)) else {
            return Err(malformed(at, "expected a marker"));
        };
        // Markers without a length: the image ends or restarts before any scan.
        if marker == EOI || marker == SOI || (RST0..=RST0 + 7).contains(&marker) {
            return Err(malformed(at, "no scan"));
        }
        let length = jpeg
            .get(at + 2..at + 4)
            .map(|b| usize::from(u16::from_be_bytes([b[0], b[1]])))
            .ok_or_else(|| malformed(at, "segment length cut off"))?;
        let end = at + 2 + length;
        if length < 2 || end > jpeg.len() {
            return Err(malformed(at, "segment runs past the end"));
        }
        segments.push((marker, &jpeg[at..end]));
        at = end;
        if marker == SOS {
            break;
        }
    }
    let Some(scan_end) = jpeg.len().checked_sub(2).filter(|&e| e >= at) else {
        return Err(malformed(at, "scan cut off"));
    };
    if jpeg[scan_end..] != [0xff, EOI] {
        return Err(malformed(
            scan_end,
            "does not end with EOI after its one scan",
        ));
    }
    Ok(Parsed {
        segments,
        scan: &jpeg[at..scan_end],
    })
}

/// The strips of `plan` (each a baseline JPEG of its rows, encoded with the
/// same settings), joined into one JPEG of `height` rows.
pub fn join_strips(
    strips: &[Vec<u8>],
    height: u16,
    plan: &StripPlan,
) -> Result<Vec<u8>, JoinError> {
    let parsed: Vec<Parsed> = strips
        .iter()
        .enumerate()
        .map(|(i, jpeg)| parse(jpeg, i))
        .collect::<Result<_, _>>()?;
    let first = parsed.first().ok_or(JoinError::Empty)?;
    // The SOF segment: FF C0, length (2), precision (1), height (2), ...
    let same_header = |p: &Parsed| {
        p.segments.len() == first.segments.len()
            && p.segments
                .iter()
                .zip(&first.segments)
                .all(|((m, a), (n, b))| {
                    m == n
                        && a.len() == b.len()
                        && if *m == SOF0 {
                            a.len() >= 7 && a[..5] == b[..5] && a[7..] == b[7..]
                        } else {
                            a == b
                        }
                })
    };
    for (i, p) in parsed.iter().enumerate() {
        if p.segments.iter().any(|(m, _)| *m == DRI) {
            return Err(JoinError::AlreadyRestarted { strip: i });
        }
        if !same_header(p) {
            return Err(JoinError::DifferentTables { strip: i });
        }
    }
    if !first
        .segments
        .iter()
        .any(|(m, s)| *m == SOF0 && s.len() >= 7)
    {
        return Err(JoinError::Malformed {
            strip: 0,
            offset: 2,
            what: "no baseline SOF0 frame header",
        });
    }
    let scans: usize = parsed.iter().map(|p| p.scan.len() + 2).sum();
    let mut out = Vec::with_capacity(strips[0].len() + scans + 8);
    out.extend_from_slice(&[0xff, SOI]);
    for (marker, segment) in &first.segments {
        match *marker {
            SOF0 => {
                out.extend_from_slice(&segment[..5]);
                out.extend_from_slice(&height.to_be_bytes());
                out.extend_from_slice(&segment[7..]);
            }
            SOS => {
                out.extend_from_slice(&[0xff, DRI, 0, 4]);
                out.extend_from_slice(&plan.restart_interval_blocks.to_be_bytes());
                out.extend_from_slice(segment);
            }
            _ => out.extend_from_slice(segment),
        }
    }
    for (i, p) in parsed.iter().enumerate() {
        if i > 0 {
            out.extend_from_slice(&[0xff, RST0 + ((i - 1) % 8) as u8]);
        }
        out.extend_from_slice(p.scan);
    }
    out.extend_from_slice(&[0xff, EOI]);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strips_are_whole_block_rows_and_cover_the_frame() {
        for (width, height, asked) in [
            (1280, 720, 2),
            (1280, 720, 3),
            (1920, 1080, 2),
            (1920, 1080, 4),
            (64, 47, 2),
            (61, 17, 8),
            (8192, 4000, 2),
        ] {
            let plan = strip_plan(width, height, asked).unwrap();
            assert_eq!(plan.rows_per_strip % 8, 0, "{width}x{height}");
            // More than asked only where one strip of the asked height would
            // be over DRI's 65535 blocks.
            let most_blocks = usize::from(u16::MAX);
            assert!(
                plan.strips >= 2
                    && (plan.strips <= asked
                        || height.div_ceil(8).div_ceil(asked) * width.div_ceil(8) > most_blocks),
                "{plan:?}"
            );
            // Every strip has rows, and together they are the frame.
            assert!(plan.rows_per_strip * (plan.strips - 1) < height, "{plan:?}");
            assert!(plan.rows_per_strip * plan.strips >= height, "{plan:?}");
            assert_eq!(
                usize::from(plan.restart_interval_blocks),
                plan.rows_per_strip / 8 * width.div_ceil(8)
            );
        }
        // 1080 rows are 135 block rows: 68 and 67.
        assert_eq!(strip_plan(1920, 1080, 2).unwrap().rows_per_strip, 544);
        // 8192 px wide: 1024 blocks a row, at most 63 rows of blocks per interval.
        assert!(strip_plan(8192, 4000, 2).unwrap().strips > 2);
    }

    #[test]
    fn one_strip_or_one_block_row_is_no_plan() {
        assert_eq!(strip_plan(1280, 720, 1), None);
        assert_eq!(strip_plan(1280, 8, 4), None);
        assert_eq!(strip_plan(0, 720, 2), None);
        assert_eq!(strip_plan(1280, 0, 2), None);
    }

    #[test]
    fn strips_that_are_not_jpeg_are_refused_with_where() {
        let plan = strip_plan(64, 64, 2).unwrap();
        assert_eq!(
            join_strips(&[vec![0xff, SOI, 0xff, 0xdb, 0x00], vec![]], 64, &plan),
            Err(JoinError::Malformed {
                strip: 0,
                offset: 2,
                what: "segment length cut off"
            })
        );
        assert_eq!(join_strips(&[], 64, &plan), Err(JoinError::Empty));
        assert!(matches!(
            join_strips(&[vec![1, 2, 3]], 64, &plan),
            Err(JoinError::Malformed {
                strip: 0,
                offset: 0,
                ..
            })
        ));
    }
}
