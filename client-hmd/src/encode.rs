//! Frame encodings on the headset: raw grey, or JPEG at a chosen quality
//! (libjpeg-turbo through `turbojpeg`: baseline, one grey component). On a
//! 1280x720 frame at quality 90 it takes a third of the time of the pure-Rust
//! `jpeg-encoder` (2.4 against 7.6 ms on the 2-core VM, same size), and the
//! encoding is on every frame's path from capture to update, so a frame is
//! encoded in horizontal strips at once, on [`FrameEncoder`]'s own strip
//! threads, and the strips joined into one standard JPEG with restart
//! markers ([`crate::jpeg_strips`]); it decodes to the same pixels as one
//! encoding.
//!
//! The strip threads are the encoder's own, pinned, and woken by a channel
//! for each frame: on the 2-core VM rayon's pool, idle between frames 33 ms
//! apart, left the second strip to the thread that encoded the first
//! (1.65 ms for two strips against 1.53 for one).

use std::cell::RefCell;
use std::sync::mpsc;
use std::thread::JoinHandle;

use bytes::Bytes;
use surgnav_core::frame::{CameraFrame, FrameImage, ImageEncoding, PixelFormat};
use surgnav_proto::v1;

use crate::jpeg_strips::{join_strips, strip_plan};
use crate::source::CapturedFrame;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    RawGray,
    /// Quality 1–100, encoded in `strips` horizontal strips at once (1: on
    /// the capturing thread alone, as one scan).
    Jpeg {
        quality: u8,
        strips: u8,
    },
}

impl Encoding {
    /// JPEG at `quality`, in as many strips as this machine has cores (at
    /// most [`MAX_JPEG_STRIPS`]).
    pub fn jpeg(quality: u8) -> Self {
        let cores = std::thread::available_parallelism().map_or(1, usize::from);
        Self::Jpeg {
            quality,
            strips: cores.min(usize::from(MAX_JPEG_STRIPS)) as u8,
        }
    }
}

/// The most strips [`Encoding::jpeg`] picks: each strip has fixed costs (a
/// compressor run with its own headers, a hand-off to its thread) while a
/// 1280x720 frame has only 90 block rows. Measured up to 4 strips only.
pub const MAX_JPEG_STRIPS: u8 = 4;

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    #[error("JPEG: {0}")]
    Jpeg(String),
    #[error("joining JPEG strips: {0}")]
    Strips(#[from] crate::jpeg_strips::JoinError),
    #[error("JPEG frames are at most 65535 px a side, got {width_px}x{height_px}")]
    TooLargeForJpeg { width_px: u32, height_px: u32 },
    #[error("frame: {0}")]
    Image(#[from] surgnav_core::frame::ImageError),
}

/// The wire frame for `captured`, numbered `sequence`, from camera
/// `camera_id`: a one-off (its strip threads, if any, start and stop here);
/// a stream of frames goes through one [`FrameEncoder`].
pub fn encode(
    captured: &CapturedFrame,
    camera_id: u32,
    sequence: u64,
    encoding: Encoding,
) -> Result<v1::CameraFrame, EncodeError> {
    FrameEncoder::new(encoding).encode(captured, camera_id, sequence)
}

/// Encodes frames one after another with one [`Encoding`]. A JPEG encoding
/// of two or more strips keeps a thread of its own per strip (stopped and
/// joined when it is dropped), each kept to one CPU of those this process
/// may use (Linux), in turn; the thread that calls [`FrameEncoder::encode`]
/// hands the strips out and waits.
///
/// Why pinned: in a VM, Linux wakes a thread on the waker's own CPU rather
/// than on one whose virtual CPU the host has descheduled while idle, so on
/// the 2-core VM a strip thread woken after the 33 ms between frames ran
/// after the capturing thread's strip instead of beside it (measured with a
/// C probe: 0.34 ms of work each, 0.68 ms unpinned, 0.40 pinned).
pub struct FrameEncoder {
    encoding: Encoding,
    workers: Vec<StripWorker>,
}

struct StripJob {
    rows: Bytes,
    width: usize,
    quality: u8,
}

struct StripWorker {
    /// `None` once dropping: the thread's `recv` fails and it ends.
    jobs: Option<mpsc::Sender<StripJob>>,
    strips: mpsc::Receiver<Result<Vec<u8>, EncodeError>>,
    thread: Option<JoinHandle<()>>,
}

impl StripWorker {
    fn spawn(index: usize) -> std::io::Result<Self> {
        let (jobs, job_rx) = mpsc::channel::<StripJob>();
        let (strip_tx, strips) = mpsc::channel();
        let thread = std::thread::Builder::new()
            .name(format!("jpeg-strip-{index}"))
            .spawn(move || {
                pin_to_cpu(index);
                for job in job_rx {
                    let height = job.rows.len() / job.width.max(1);
                    let strip = jpeg_gray(&job.rows, job.width, height, job.quality);
                    if strip_tx.send(strip).is_err() {
                        return;
                    }
                }
            })?;
        Ok(Self {
            jobs: Some(jobs),
            strips,
            thread: Some(thread),
        })
    }
}

impl Drop for StripWorker {
    fn drop(&mut self) {
        self.jobs = None;
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

impl FrameEncoder {
    /// Starts the strip threads `encoding` needs; one that cannot start
    /// leaves its strips to the others (logged).
    pub fn new(encoding: Encoding) -> Self {
        let threads = match encoding {
            Encoding::Jpeg { strips, .. } if strips >= 2 => usize::from(strips),
            _ => 0,
        };
        let workers = (0..threads)
            .filter_map(|i| {
                StripWorker::spawn(i)
                    .map_err(|e| tracing::warn!("JPEG strip thread {i} did not start: {e}"))
                    .ok()
            })
            .collect();
        Self { encoding, workers }
    }

    pub fn encoding(&self) -> Encoding {
        self.encoding
    }

    /// The wire frame for `captured`, numbered `sequence`, from camera `camera_id`.
    pub fn encode(
        &mut self,
        captured: &CapturedFrame,
        camera_id: u32,
        sequence: u64,
    ) -> Result<v1::CameraFrame, EncodeError> {
        let (encoding, data) = match self.encoding {
            Encoding::RawGray => (
                ImageEncoding::Raw {
                    stride_bytes: captured.width_px,
                },
                captured.gray.clone(),
            ),
            Encoding::Jpeg { quality, strips } => {
                if captured.width_px > u32::from(u16::MAX)
                    || captured.height_px > u32::from(u16::MAX)
                {
                    return Err(EncodeError::TooLargeForJpeg {
                        width_px: captured.width_px,
                        height_px: captured.height_px,
                    });
                }
                let jpeg = self.jpeg_in_strips(
                    &captured.gray,
                    captured.width_px as usize,
                    captured.height_px as usize,
                    quality,
                    usize::from(strips),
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
            intrinsics_override: captured.intrinsics,
            image,
            world_tracking: captured.world_tracking,
        };
        Ok(v1::CameraFrame::from(&frame))
    }

    /// `gray` (`width × height`, rows packed, at most 65535 a side) as one
    /// baseline grey JPEG at `quality`, in the strips of [`strip_plan`],
    /// strip `i` encoded by strip thread `i mod threads` (by this thread
    /// when there are none, or that thread is gone). As one scan on this
    /// thread when the frame is too small to cut.
    fn jpeg_in_strips(
        &mut self,
        gray: &Bytes,
        width: usize,
        height: usize,
        quality: u8,
        strips: usize,
    ) -> Result<Vec<u8>, EncodeError> {
        let Some(plan) = strip_plan(width, height, strips) else {
            return jpeg_gray(gray, width, height, quality);
        };
        check_pixels(gray, width, height)?;
        let strip_bytes = plan.rows_per_strip * width;
        let rows = |i: usize| gray.slice(i * strip_bytes..((i + 1) * strip_bytes).min(gray.len()));
        let worker = |i: usize| self.workers.get(i % self.workers.len().max(1));
        let handed: Vec<bool> = (0..plan.strips)
            .map(|i| {
                worker(i).and_then(|w| w.jobs.as_ref()).is_some_and(|jobs| {
                    jobs.send(StripJob {
                        rows: rows(i),
                        width,
                        quality,
                    })
                    .is_ok()
                })
            })
            .collect();
        let mut encoded: Vec<Option<Vec<u8>>> = vec![None; plan.strips];
        let mut failure = None;
        for (i, strip) in encoded.iter_mut().enumerate() {
            if !handed[i] {
                let pixels = rows(i);
                match jpeg_gray(&pixels, width, pixels.len() / width, quality) {
                    Ok(jpeg) => *strip = Some(jpeg),
                    Err(e) => failure = failure.or(Some(e)),
                }
            }
        }
        // Every handed-out strip's result is read, even after an error, so
        // that none is left over for the next frame.
        for (i, strip) in encoded.iter_mut().enumerate() {
            let Some(worker) = worker(i).filter(|_| handed[i]) else {
                continue;
            };
            match worker.strips.recv() {
                Ok(Ok(jpeg)) => *strip = Some(jpeg),
                Ok(Err(e)) => failure = failure.or(Some(e)),
                Err(_) => {
                    failure = failure.or(Some(EncodeError::Jpeg(format!(
                        "JPEG strip thread {} stopped",
                        i % self.workers.len()
                    ))))
                }
            }
        }
        if let Some(e) = failure {
            return Err(e);
        }
        let encoded: Vec<Vec<u8>> = encoded.into_iter().flatten().collect();
        let height = u16::try_from(height).map_err(|_| EncodeError::TooLargeForJpeg {
            width_px: width as u32,
            height_px: height as u32,
        })?;
        Ok(join_strips(&encoded, height, &plan)?)
    }
}

/// Keeps this thread to the `index`-th (wrapping) of the CPUs it may use.
/// Best effort: a thread left unpinned still encodes its strips.
#[cfg(target_os = "linux")]
fn pin_to_cpu(index: usize) {
    use rustix::thread::{CpuSet, sched_getaffinity, sched_setaffinity};
    let Ok(allowed) = sched_getaffinity(None) else {
        return;
    };
    let cpus: Vec<usize> = (0..CpuSet::MAX_CPU)
        .filter(|&c| allowed.is_set(c))
        .collect();
    if cpus.len() < 2 {
        return;
    }
    let mut only = CpuSet::new();
    only.set(cpus[index % cpus.len()]);
    if let Err(e) = sched_setaffinity(None, &only) {
        tracing::debug!("JPEG strip thread {index} not pinned: {e}");
    }
}

#[cfg(not(target_os = "linux"))]
fn pin_to_cpu(_index: usize) {}

fn check_pixels(gray: &[u8], width: usize, height: usize) -> Result<(), EncodeError> {
    if gray.len() == width * height {
        Ok(())
    } else {
        Err(EncodeError::Jpeg(format!(
            "{} bytes of pixels for a {width}x{height} grey frame",
            gray.len()
        )))
    }
}

thread_local! {
    /// One libjpeg-turbo compressor per thread (it is not `Send`), built on first use.
    static COMPRESSOR: RefCell<Option<turbojpeg::Compressor>> = const { RefCell::new(None) };
}

/// `gray` (`width × height`, rows packed) as a baseline grey JPEG at `quality` (clamped to
/// 1–100), on this thread.
fn jpeg_gray(
    gray: &[u8],
    width: usize,
    height: usize,
    quality: u8,
) -> Result<Vec<u8>, EncodeError> {
    let jpeg_error = |e: turbojpeg::Error| EncodeError::Jpeg(e.to_string());
    check_pixels(gray, width, height)?;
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
            world_tracking: Default::default(),
            intrinsics: None,
        }
    }

    #[test]
    fn raw_frames_carry_the_pixels_and_jpeg_frames_are_smaller() {
        let raw = encode(&captured(), 0, 7, Encoding::RawGray).unwrap();
        assert_eq!(raw.sequence, 7);
        assert_eq!(raw.stride_bytes, 64);
        assert_eq!(raw.data.len(), 64 * 48);
        let jpeg = encode(
            &captured(),
            0,
            8,
            Encoding::Jpeg {
                quality: 80,
                strips: 1,
            },
        )
        .unwrap();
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
            let jpeg = encode(&frame, 0, 1, Encoding::Jpeg { quality, strips: 1 }).unwrap();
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
            encode(
                &frame,
                0,
                1,
                Encoding::Jpeg {
                    quality: 90,
                    strips: 2
                }
            ),
            Err(EncodeError::TooLargeForJpeg {
                width_px: 70_000,
                height_px: 1
            })
        );
    }

    /// `frame` as JPEG q90 in `strips` strips.
    fn q90(frame: &CapturedFrame, strips: u8) -> v1::CameraFrame {
        encode(
            frame,
            0,
            1,
            Encoding::Jpeg {
                quality: 90,
                strips,
            },
        )
        .unwrap()
    }

    /// A frame with edges and texture everywhere, its size not a multiple of 8.
    fn textured(width: u32, height: u32) -> CapturedFrame {
        let gray: Vec<u8> = (0..height)
            .flat_map(|y| {
                (0..width).map(move |x| {
                    let checker = if (x / 13 + y / 11) % 2 == 0 { 40 } else { 210 };
                    (checker + (x * 7 + y * 3) % 23) as u8
                })
            })
            .collect();
        CapturedFrame {
            width_px: width,
            height_px: height,
            gray: Bytes::from(gray),
            ..captured()
        }
    }

    /// `jpeg` decoded by zune-jpeg and by libjpeg-turbo (their IDCTs round
    /// differently, so each is compared with itself).
    fn decoded(jpeg: &[u8], width: u32, height: u32) -> (Vec<u8>, Vec<u8>) {
        use crate::source::convert::{CaptureFormat, to_gray};
        let zune = to_gray(CaptureFormat::Mjpg, width, height, width as usize, jpeg).unwrap();
        let turbo: turbojpeg::Image<Vec<u8>> =
            turbojpeg::decompress(jpeg, turbojpeg::PixelFormat::GRAY).unwrap();
        assert_eq!(
            (turbo.width, turbo.height),
            (width as usize, height as usize)
        );
        (zune.to_vec(), turbo.pixels)
    }

    #[test]
    fn a_frame_encoded_in_strips_decodes_to_exactly_the_pixels_of_one_encoding() {
        for (width, height) in [(322u32, 245u32), (160, 16), (64, 47)] {
            let frame = textured(width, height);
            let one = q90(&frame, 1);
            let one_pixels = decoded(&one.data, width, height);
            for strips in [2u8, 3, 4] {
                let cut = q90(&frame, strips);
                assert_ne!(cut.data, one.data, "{width}x{height} in {strips}: not cut");
                assert_eq!(
                    decoded(&cut.data, width, height),
                    one_pixels,
                    "{width}x{height} in {strips} strips"
                );
                // One restart interval less than strips, RST0, RST1, ... in order.
                let plan =
                    strip_plan(width as usize, height as usize, usize::from(strips)).unwrap();
                let restarts: Vec<u8> = cut
                    .data
                    .windows(2)
                    .filter(|w| w[0] == 0xff && (0xd0..=0xd7).contains(&w[1]))
                    .map(|w| w[1] - 0xd0)
                    .collect();
                let expected: Vec<u8> = (0..plan.strips - 1).map(|i| (i % 8) as u8).collect();
                assert_eq!(restarts, expected, "{width}x{height} in {strips} strips");
                // The cost of cutting: one marker and a partly filled byte per strip.
                assert!(
                    cut.data.len() < one.data.len() + 8 * plan.strips,
                    "{width}x{height}"
                );
            }
        }
    }

    #[test]
    fn a_frame_too_small_to_cut_is_one_scan() {
        let frame = textured(64, 8);
        let cut = q90(&frame, 4);
        let one = q90(&frame, 1);
        assert_eq!(cut.data, one.data);
    }

    #[test]
    fn the_default_jpeg_uses_the_cores_up_to_the_most_strips() {
        let Encoding::Jpeg { quality, strips } = Encoding::jpeg(85) else {
            panic!("not JPEG");
        };
        assert_eq!(quality, 85);
        assert!((1..=MAX_JPEG_STRIPS).contains(&strips));
    }

    #[test]
    fn a_frame_encoder_reuses_its_strip_threads_across_frames_of_any_size() {
        let mut encoder = FrameEncoder::new(Encoding::Jpeg {
            quality: 90,
            strips: 3,
        });
        for (width, height) in [(322u32, 245u32), (64, 47), (160, 8), (322, 245)] {
            let frame = textured(width, height);
            let streamed = encoder.encode(&frame, 0, 1).unwrap();
            let once = encode(&frame, 0, 1, encoder.encoding()).unwrap();
            assert_eq!(streamed.data, once.data, "{width}x{height}");
            let one = q90(&frame, 1);
            assert_eq!(
                decoded(&streamed.data, width, height),
                decoded(&one.data, width, height)
            );
        }
        // Pixels that do not fill the frame are refused, and the threads still serve.
        let short = CapturedFrame {
            gray: Bytes::from(vec![0u8; 100]),
            ..textured(64, 48)
        };
        assert!(matches!(
            encoder.encode(&short, 0, 1),
            Err(EncodeError::Jpeg(_))
        ));
        let frame = textured(64, 48);
        assert!(encoder.encode(&frame, 0, 2).is_ok());
    }
}
