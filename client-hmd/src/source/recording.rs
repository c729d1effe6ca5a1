//! `--replay FILE.mcap`: one headset of a surgnav recording streamed again as if live.
//!
//! The file is read twice, never held in memory: [`RecordingSource::open`] scans it once to
//! choose the headset, check that its camera never changes and measure its frame rate; each
//! play then streams the frames in file order, one chunk in memory at a time, so an
//! hour-long recording replays as well as a short one. A recording cut short (a crash while
//! recording) plays up to its last complete chunk.
//!
//! Each frame goes out with its recorded `hmd_from_camera`, its pixels decoded to grey. A
//! JPEG's or PNG's size is read from its header when the frame is read and checked against
//! the camera before it is decoded, so a damaged file cannot make the headset allocate more
//! than one frame of the camera.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use bytes::Bytes;
use surgnav_core::camera::Intrinsics;
use surgnav_core::frame::FrameImage;
use surgnav_recording::{Entry, RecordedFrame, RecordingError, RecordingReader};

use super::{CameraSource, CameraSpec, CapturedFrame, SourceError};

/// What the scan saw of one headset.
struct DeviceScan {
    frames: usize,
    intrinsics: Intrinsics,
    first_ns: i64,
    last_ns: i64,
    /// The first frame whose intrinsics differ from the first frame's.
    changed_at: Option<u64>,
}

/// Streams one headset's frames of an MCAP recording.
pub struct RecordingSource {
    path: PathBuf,
    device: String,
    camera: CameraSpec,
    reader: RecordingReader<BufReader<File>>,
    looping: bool,
    frame_rate_hz: Option<f64>,
    /// Frames sent in the current play (a play that sends none ends the replay).
    sent_this_play: usize,
}

impl std::fmt::Debug for RecordingSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RecordingSource")
            .field("path", &self.path)
            .field("device", &self.device)
            .field("camera", &self.camera)
            .field("looping", &self.looping)
            .finish_non_exhaustive()
    }
}

impl RecordingSource {
    /// Opens `path` and replays headset `device`, or the recording's only headset when
    /// `device` is `None`. Refuses a file that is not a recording, one without frames of the
    /// headset (naming those it has), and a headset whose camera changes during the
    /// recording (a replay announces one camera).
    pub fn open(path: &Path, device: Option<&str>, looping: bool) -> Result<Self, SourceError> {
        let invalid =
            |message: String| SourceError::Invalid(format!("{}: {message}", path.display()));
        let mut devices: BTreeMap<String, DeviceScan> = BTreeMap::new();
        for entry in open_reader(path)? {
            let frame = match entry {
                Ok(Entry::Frame(frame)) => frame,
                Ok(_) => continue,
                // A cut file replays up to the cut; the play stops there the same way.
                Err(RecordingError::Truncated { .. }) => break,
                Err(error) => return Err(recording_error(path, error)),
            };
            let time_ns = frame.frame.capture_time_ns;
            match devices.get_mut(&frame.device) {
                Some(scan) => {
                    scan.frames += 1;
                    scan.last_ns = time_ns;
                    if scan.changed_at.is_none() && frame.intrinsics != scan.intrinsics {
                        scan.changed_at = Some(frame.frame.sequence);
                    }
                }
                None => {
                    devices.insert(
                        frame.device.clone(),
                        DeviceScan {
                            frames: 1,
                            intrinsics: frame.intrinsics,
                            first_ns: time_ns,
                            last_ns: time_ns,
                            changed_at: None,
                        },
                    );
                }
            }
        }
        let names = || devices.keys().cloned().collect::<Vec<_>>().join(", ");
        let device = match device {
            Some(device) if devices.contains_key(device) => device.to_owned(),
            Some(device) if devices.is_empty() => {
                return Err(invalid(format!(
                    "has no camera frames (asked for headset {device:?})"
                )));
            }
            Some(device) => {
                return Err(invalid(format!(
                    "has no frames of headset {device:?}; it has frames of {}",
                    names()
                )));
            }
            None => match devices.len() {
                0 => return Err(invalid("has no camera frames".to_owned())),
                1 => devices.keys().next().cloned().unwrap_or_default(),
                _ => {
                    return Err(invalid(format!(
                        "has frames of several headsets ({}): choose one with --replay-device",
                        names()
                    )));
                }
            },
        };
        let Some(scan) = devices.get(&device) else {
            return Err(invalid(format!("has no frames of headset {device:?}")));
        };
        if let Some(sequence) = scan.changed_at {
            return Err(invalid(format!(
                "headset {device:?}'s camera changes at frame {sequence}; a replay streams one camera"
            )));
        }
        let frame_rate_hz = (scan.frames > 1 && scan.last_ns > scan.first_ns)
            .then(|| (scan.frames - 1) as f64 * 1e9 / (scan.last_ns - scan.first_ns) as f64);
        let camera = CameraSpec {
            camera_id: 0,
            name: device.clone(),
            intrinsics: scan.intrinsics,
        };
        Ok(Self {
            reader: open_reader(path)?,
            path: path.to_path_buf(),
            device,
            camera,
            looping,
            frame_rate_hz,
            sent_this_play: 0,
        })
    }

    /// The headset replayed.
    pub fn device(&self) -> &str {
        &self.device
    }

    /// The next recorded frame of the headset, `None` at the end of the file.
    fn next_recorded(&mut self) -> Result<Option<RecordedFrame>, SourceError> {
        for entry in self.reader.by_ref() {
            match entry {
                Ok(Entry::Frame(frame)) if frame.device == self.device => return Ok(Some(frame)),
                Ok(_) => {}
                Err(RecordingError::Truncated { .. }) => return Ok(None),
                Err(error) => return Err(recording_error(&self.path, error)),
            }
        }
        Ok(None)
    }
}

impl CameraSource for RecordingSource {
    fn camera(&self) -> &CameraSpec {
        &self.camera
    }

    fn frame_rate_hz(&self) -> Option<f64> {
        self.frame_rate_hz
    }

    fn next_frame(&mut self, now_ns: i64) -> Result<Option<CapturedFrame>, SourceError> {
        let recorded = match self.next_recorded()? {
            Some(recorded) => recorded,
            None if self.looping && self.sent_this_play > 0 => {
                self.reader = open_reader(&self.path)?;
                self.sent_this_play = 0;
                match self.next_recorded()? {
                    Some(recorded) => recorded,
                    None => return Ok(None),
                }
            }
            None => return Ok(None),
        };
        self.sent_this_play += 1;
        let (width_px, height_px) = (
            self.camera.intrinsics.width_px(),
            self.camera.intrinsics.height_px(),
        );
        let gray = gray_pixels(&recorded.frame.image, width_px, height_px).map_err(|message| {
            SourceError::Invalid(format!(
                "{}: frame {} of headset {:?}: {message}",
                self.path.display(),
                recorded.frame.sequence,
                self.device
            ))
        })?;
        Ok(Some(CapturedFrame {
            capture_time_ns: now_ns,
            hmd_from_camera: recorded.frame.hmd_from_camera,
            width_px,
            height_px,
            gray: Bytes::from(gray),
            world_tracking: Default::default(),
            intrinsics: None,
        }))
    }
}

fn open_reader(path: &Path) -> Result<RecordingReader<BufReader<File>>, SourceError> {
    let file = File::open(path)
        .map_err(|e| SourceError::Invalid(format!("{}: cannot open: {e}", path.display())))?;
    Ok(RecordingReader::new(BufReader::new(file)))
}

fn recording_error(path: &Path, error: RecordingError) -> SourceError {
    SourceError::Invalid(format!("{}: {error}", path.display()))
}

/// A recorded image as 8-bit grey for a camera of `width_px` × `height_px`
/// ([`surgnav_sequence::gray_pixels`], after checking the size).
pub fn gray_pixels(image: &FrameImage, width_px: u32, height_px: u32) -> Result<Vec<u8>, String> {
    if (image.width_px(), image.height_px()) != (width_px, height_px) {
        return Err(format!(
            "image is {}x{}, the camera is {width_px}x{height_px}",
            image.width_px(),
            image.height_px()
        ));
    }
    surgnav_sequence::gray_pixels(image)
}

#[cfg(test)]
mod tests {
    use std::io::Cursor;

    use nalgebra::{Isometry3, Vector3};
    use surgnav_core::camera::Distortion;
    use surgnav_core::frame::{CameraFrame, ImageEncoding, PixelFormat};
    use surgnav_recording::{RecordingMeta, RecordingWriter, WriterOptions};

    use super::*;

    const T0_NS: i64 = 1_700_000_000_000_000_000;
    const FRAME_NS: i64 = 33_333_333;

    fn intrinsics(width_px: u32, height_px: u32) -> Intrinsics {
        Intrinsics::new(
            width_px,
            height_px,
            [50.0, 50.0],
            [width_px as f64 / 2.0, height_px as f64 / 2.0],
            Distortion::None,
        )
        .unwrap()
    }

    fn pose(i: usize) -> Isometry3<f64> {
        Isometry3::translation(i as f64, 2.0 * i as f64, 300.0)
    }

    /// A grey test image whose pixels tell frame `i` apart.
    fn pixels(i: usize, width: u32, height: u32) -> Vec<u8> {
        (0..width * height)
            .map(|p| ((p as usize * 7 + i * 31) % 251) as u8)
            .collect()
    }

    fn jpeg(gray: &[u8], width: u32, height: u32) -> Vec<u8> {
        let mut out = Vec::new();
        jpeg_encoder::Encoder::new(&mut out, 100)
            .encode(
                gray,
                width as u16,
                height as u16,
                jpeg_encoder::ColorType::Luma,
            )
            .unwrap();
        out
    }

    fn frame(i: usize, image: FrameImage) -> CameraFrame {
        CameraFrame {
            sequence: i as u64,
            capture_time_ns: T0_NS + i as i64 * FRAME_NS,
            hmd_from_camera: pose(i),
            camera_id: 0,
            intrinsics_override: None,
            image,
            world_tracking: Default::default(),
        }
    }

    fn raw(i: usize, width: u32, height: u32) -> FrameImage {
        FrameImage::new(
            PixelFormat::Gray8,
            ImageEncoding::Raw {
                stride_bytes: width,
            },
            width,
            height,
            Bytes::from(pixels(i, width, height)),
        )
        .unwrap()
    }

    /// Writes a recording: `frames` raw frames of each of `devices` (32x24), interleaved.
    fn record(devices: &[&str], frames: usize, finish: bool) -> Vec<u8> {
        let meta = RecordingMeta {
            writer: "surgnav-hmd tests".into(),
            started_ns: T0_NS,
            ..RecordingMeta::default()
        };
        let mut writer =
            RecordingWriter::new(Cursor::new(Vec::new()), &meta, WriterOptions::default()).unwrap();
        for i in 0..frames {
            for device in devices {
                writer
                    .camera_frame(device, &frame(i, raw(i, 32, 24)), &intrinsics(32, 24))
                    .unwrap();
            }
        }
        if finish {
            writer.finish().unwrap().0.into_inner()
        } else {
            writer.abandon().unwrap().into_inner()
        }
    }

    fn write(dir: &tempfile::TempDir, bytes: &[u8]) -> PathBuf {
        let path = dir.path().join("session.mcap");
        std::fs::write(&path, bytes).unwrap();
        path
    }

    fn play(source: &mut RecordingSource, limit: usize) -> Vec<CapturedFrame> {
        let mut out = Vec::new();
        while out.len() < limit {
            match source.next_frame(out.len() as i64).unwrap() {
                Some(frame) => out.push(frame),
                None => break,
            }
        }
        out
    }

    #[test]
    fn a_headset_replays_with_its_recorded_poses_pixels_and_rate() {
        let dir = tempfile::tempdir().unwrap();
        let path = write(&dir, &record(&["Hmd1", "Hmd2"], 5, true));
        let mut source = RecordingSource::open(&path, Some("Hmd2"), false).unwrap();
        assert_eq!(source.device(), "Hmd2");
        assert_eq!(source.camera().intrinsics, intrinsics(32, 24));
        let rate = source.frame_rate_hz().unwrap();
        assert!((rate - 1e9 / FRAME_NS as f64).abs() < 1e-6, "{rate}");
        let frames = play(&mut source, 100);
        assert_eq!(frames.len(), 5);
        for (i, frame) in frames.iter().enumerate() {
            assert_eq!(frame.hmd_from_camera, pose(i));
            assert_eq!(frame.gray.as_ref(), pixels(i, 32, 24).as_slice());
            // Stamped by the streaming loop's clock, as a live camera is.
            assert_eq!(frame.capture_time_ns, i as i64);
        }
    }

    #[test]
    fn several_headsets_need_a_choice_and_an_unknown_one_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = write(&dir, &record(&["Hmd1", "Hmd2"], 2, true));
        let error = RecordingSource::open(&path, None, false)
            .unwrap_err()
            .to_string();
        assert!(
            error.contains("Hmd1, Hmd2") && error.contains("--replay-device"),
            "{error}"
        );
        let error = RecordingSource::open(&path, Some("Hmd9"), false)
            .unwrap_err()
            .to_string();
        assert!(
            error.contains("\"Hmd9\"") && error.contains("Hmd1, Hmd2"),
            "{error}"
        );
        // One headset needs no choice.
        let path = write(&dir, &record(&["Solo"], 2, true));
        assert_eq!(
            RecordingSource::open(&path, None, false).unwrap().device(),
            "Solo"
        );
    }

    #[test]
    fn looping_starts_the_file_again_and_a_cut_file_plays_to_its_cut() {
        let dir = tempfile::tempdir().unwrap();
        let path = write(&dir, &record(&["Hmd1"], 3, true));
        let mut source = RecordingSource::open(&path, None, true).unwrap();
        let poses: Vec<_> = play(&mut source, 7)
            .iter()
            .map(|f| f.hmd_from_camera)
            .collect();
        let expected: Vec<_> = [0, 1, 2, 0, 1, 2, 0].into_iter().map(pose).collect();
        assert_eq!(poses, expected);

        // What a crash leaves: no summary, the last chunk cut in half.
        let whole = record(&["Hmd1"], 40, false);
        let path = write(&dir, &whole[..whole.len() * 3 / 4]);
        let mut source = RecordingSource::open(&path, None, false).unwrap();
        let frames = play(&mut source, 100);
        assert!(!frames.is_empty() && frames.len() < 40, "{}", frames.len());
        for (i, frame) in frames.iter().enumerate() {
            assert_eq!(frame.hmd_from_camera, pose(i));
        }
    }

    #[test]
    fn a_camera_that_changes_and_a_file_that_is_not_a_recording_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let meta = RecordingMeta::default();
        let mut writer =
            RecordingWriter::new(Cursor::new(Vec::new()), &meta, WriterOptions::default()).unwrap();
        writer
            .camera_frame("Hmd1", &frame(0, raw(0, 32, 24)), &intrinsics(32, 24))
            .unwrap();
        writer
            .camera_frame("Hmd1", &frame(1, raw(1, 40, 30)), &intrinsics(40, 30))
            .unwrap();
        let path = write(&dir, &writer.finish().unwrap().0.into_inner());
        let error = RecordingSource::open(&path, None, false)
            .unwrap_err()
            .to_string();
        assert!(error.contains("changes at frame 1"), "{error}");

        let path = write(&dir, b"frames.jsonl is not a recording");
        let error = RecordingSource::open(&path, None, false)
            .unwrap_err()
            .to_string();
        assert!(error.contains("session.mcap"), "{error}");
        let error = RecordingSource::open(&dir.path().join("absent.mcap"), None, false)
            .unwrap_err()
            .to_string();
        assert!(error.contains("cannot open"), "{error}");
    }

    #[test]
    fn jpeg_png_and_colour_frames_decode_to_the_recorded_grey() {
        let (w, h) = (32, 24);
        let gray = pixels(3, w, h);
        let jpeg_image = FrameImage::new(
            PixelFormat::Gray8,
            ImageEncoding::Jpeg,
            w,
            h,
            Bytes::from(jpeg(&gray, w, h)),
        )
        .unwrap();
        let decoded = gray_pixels(&jpeg_image, w, h).unwrap();
        let worst = decoded
            .iter()
            .zip(&gray)
            .map(|(a, b)| a.abs_diff(*b))
            .max()
            .unwrap();
        assert!(worst <= 8, "JPEG quality 100 differs by {worst}");

        let mut png = Vec::new();
        image::GrayImage::from_raw(w, h, gray.clone())
            .unwrap()
            .write_to(&mut Cursor::new(&mut png), image::ImageFormat::Png)
            .unwrap();
        let png_image = FrameImage::new(
            PixelFormat::Gray8,
            ImageEncoding::Png,
            w,
            h,
            Bytes::from(png),
        )
        .unwrap();
        assert_eq!(gray_pixels(&png_image, w, h).unwrap(), gray);

        // Padded rows of BGR: grey is the luma, the padding dropped.
        let stride = w * 3 + 5;
        let mut bgr = vec![0u8; (stride * h) as usize];
        for row in 0..h as usize {
            for col in 0..w as usize {
                let p = row * stride as usize + col * 3;
                bgr[p..p + 3].copy_from_slice(&[10, 200, 40]);
            }
        }
        let bgr_image = FrameImage::new(
            PixelFormat::Bgr8,
            ImageEncoding::Raw {
                stride_bytes: stride,
            },
            w,
            h,
            Bytes::from(bgr),
        )
        .unwrap();
        let luma = (0.299f32 * 40.0 + 0.587 * 200.0 + 0.114 * 10.0).round() as u8;
        assert!(
            gray_pixels(&bgr_image, w, h)
                .unwrap()
                .iter()
                .all(|&p| p == luma)
        );
    }

    #[test]
    fn a_frame_of_another_size_than_the_camera_is_refused_before_it_is_decoded() {
        // A JPEG whose header disagrees with its frame never becomes a frame image (the
        // reader refuses it), so the decoder only meets sizes it was told.
        let inside = jpeg(&pixels(0, 64, 48), 64, 48);
        assert!(
            FrameImage::new(
                PixelFormat::Gray8,
                ImageEncoding::Jpeg,
                32,
                24,
                Bytes::from(inside.clone())
            )
            .is_err()
        );
        let image = FrameImage::new(
            PixelFormat::Gray8,
            ImageEncoding::Jpeg,
            64,
            48,
            Bytes::from(inside),
        )
        .unwrap();
        let error = gray_pixels(&image, 32, 24).unwrap_err();
        assert!(
            error.contains("image is 64x48, the camera is 32x24"),
            "{error}"
        );
        let error = gray_pixels(&raw(0, 32, 24), 40, 30).unwrap_err();
        assert!(error.contains("the camera is 40x30"), "{error}");
    }

    #[test]
    fn a_pose_in_the_file_is_sent_unchanged() {
        // Rotations survive the file bit for bit (the server's world poses depend on them).
        let dir = tempfile::tempdir().unwrap();
        let rotated = Isometry3::new(Vector3::new(1.5, -2.0, 400.0), Vector3::new(0.1, -0.7, 0.3));
        let mut writer = RecordingWriter::new(
            Cursor::new(Vec::new()),
            &RecordingMeta::default(),
            WriterOptions::default(),
        )
        .unwrap();
        let mut f = frame(0, raw(0, 32, 24));
        f.hmd_from_camera = rotated;
        writer
            .camera_frame("Hmd1", &f, &intrinsics(32, 24))
            .unwrap();
        let path = write(&dir, &writer.finish().unwrap().0.into_inner());
        let mut source = RecordingSource::open(&path, None, false).unwrap();
        let sent = source.next_frame(0).unwrap().unwrap().hmd_from_camera;
        assert!((sent.translation.vector - rotated.translation.vector).norm() < 1e-9);
        assert!(sent.rotation.angle_to(&rotated.rotation) < 1e-9);
    }
}
