//! The synthetic headset camera as a camera source (feature `sim`): it links the simulator's
//! renderer (and through it OpenCV), which a headset streaming real frames does not need.

use std::sync::mpsc;
use std::thread::JoinHandle;

use bytes::Bytes;
use nalgebra::Isometry3;
use surgnav_sim::Simulator;

use super::{CameraSource, CameraSpec, CapturedFrame, SourceError};

/// The simulator crate [`SimSource`] renders with, so a caller builds its
/// [`Simulator`] (e.g. through `surgnav_sim::cli::SimArgs`) against the same
/// version.
pub use surgnav_sim;

/// Frames the render thread may have ready ahead of the streaming loop.
pub const SIM_RENDER_AHEAD_FRAMES: usize = 2;

/// The synthetic headset camera: frame `k` of a [`Simulator`] (its scripted
/// motion at `k / fps`), with the pose and intrinsics the simulated headset
/// *reports*.
///
/// A thread renders frames in order, up to [`SIM_RENDER_AHEAD_FRAMES`]
/// ahead of the streaming loop, so rendering overlaps encoding and
/// sending. Rendering is not sped up: when a frame takes longer than the
/// streaming period (a 1280x720 frame takes 100–300 ms on a loaded 2-core
/// machine), `next_frame` waits for it and the stream runs below the asked
/// rate, the scripted motion in slow motion — no frame is skipped, so a
/// seed and a frame count give the same frames at any speed.
#[derive(Debug)]
pub struct SimSource {
    camera: CameraSpec,
    frame_rate_hz: f64,
    rendered: mpsc::Receiver<RenderedFrame>,
    /// Frames in one pass of the sequence, and whether it repeats: a render
    /// thread that stops before the end has failed.
    frame_count: usize,
    looping: bool,
    delivered: usize,
    /// Kept to show the thread's lifetime: it ends at its next send once the
    /// receiver is dropped.
    _renderer: JoinHandle<()>,
}

#[derive(Debug)]
struct RenderedFrame {
    reported_hmd_from_camera: Isometry3<f64>,
    width_px: u32,
    height_px: u32,
    gray: Vec<u8>,
}

impl SimSource {
    /// Streams `simulator`'s frames `0..frame_count`, again from 0 if
    /// `looping`; announces its reported intrinsics as camera 0, `name`.
    pub fn new(simulator: Simulator, name: String, looping: bool) -> Result<Self, SourceError> {
        let count = simulator.frame_count();
        if count == 0 {
            return Err(SourceError::Invalid(
                "a simulated camera needs at least one frame".to_owned(),
            ));
        }
        let camera = CameraSpec {
            camera_id: 0,
            name,
            intrinsics: *simulator.reported_intrinsics(),
        };
        let frame_rate_hz = simulator.settings().fps;
        let (tx, rendered) = mpsc::sync_channel(SIM_RENDER_AHEAD_FRAMES.saturating_sub(1));
        let renderer = std::thread::Builder::new()
            .name("sim-camera".to_owned())
            .spawn(move || {
                let indices = (0..count)
                    .cycle()
                    .take(if looping { usize::MAX } else { count });
                for index in indices {
                    let frame = simulator.frame(index);
                    let rendered = RenderedFrame {
                        reported_hmd_from_camera: frame.reported_hmd_from_camera,
                        width_px: frame.image.width,
                        height_px: frame.image.height,
                        gray: frame.image.data,
                    };
                    if tx.send(rendered).is_err() {
                        return;
                    }
                }
            })
            .map_err(|e| SourceError::Invalid(format!("starting the render thread: {e}")))?;
        Ok(Self {
            camera,
            frame_rate_hz,
            rendered,
            frame_count: count,
            looping,
            delivered: 0,
            _renderer: renderer,
        })
    }
}

impl CameraSource for SimSource {
    fn camera(&self) -> &CameraSpec {
        &self.camera
    }

    fn frame_rate_hz(&self) -> Option<f64> {
        Some(self.frame_rate_hz)
    }

    fn next_frame(&mut self, now_ns: i64) -> Result<Option<CapturedFrame>, SourceError> {
        let Ok(frame) = self.rendered.recv() else {
            if self.looping || self.delivered < self.frame_count {
                return Err(SourceError::Invalid(format!(
                    "the simulator's render thread stopped after {} frames",
                    self.delivered
                )));
            }
            return Ok(None);
        };
        self.delivered += 1;
        Ok(Some(CapturedFrame {
            capture_time_ns: now_ns,
            hmd_from_camera: frame.reported_hmd_from_camera,
            width_px: frame.width_px,
            height_px: frame.height_px,
            gray: Bytes::from(frame.gray),
            world_tracking: Default::default(),
            intrinsics: None,
        }))
    }
}
