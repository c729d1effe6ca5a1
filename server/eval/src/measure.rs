//! Renders frames and measures every body in them with each tracking variant, on the same
//! frames: ours through the server's own pipeline (`surgnav_engine::pipeline::Pipeline`, raw
//! unsmoothed measurements), an ablation of ours without the prior that resolves the planar
//! ambiguity, and the published tracker ([`crate::published`]).

use bytes::Bytes;
use nalgebra::Isometry3;
use surgnav_config::Application;
use surgnav_core::frame::{CameraFrame, FrameImage, ImageEncoding, PixelFormat};
use surgnav_engine::pipeline::Pipeline;
use surgnav_sim::{FrameTruth, Simulator};
use surgnav_vision::{GrayImageView, Tracker, TrackerOptions};

use crate::EvalError;
use crate::params::EvalParams;
use crate::published::PublishedTracker;

/// How body poses are measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Tracking {
    /// The published method: one marker, OpenCV corners, per-frame IPPE.
    Published,
    /// Our tracker (edge-fit corners, all markers of a body, Levenberg–Marquardt) choosing the
    /// best-fitting planar solution in every frame, without the previous frame's prior.
    OursWithoutPrior,
    /// Ours: the server pipeline's tracker with the ambiguity resolved by the prior.
    Ours,
}

impl Tracking {
    pub const ALL: [Tracking; 3] = [
        Tracking::Published,
        Tracking::OursWithoutPrior,
        Tracking::Ours,
    ];
    pub fn index(self) -> usize {
        match self {
            Tracking::Published => 0,
            Tracking::OursWithoutPrior => 1,
            Tracking::Ours => 2,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Tracking::Published => "published tracking",
            Tracking::OursWithoutPrior => "our tracker, no prior",
            Tracking::Ours => "our tracker",
        }
    }
}

/// One frame: the truth, what the headset reported, and each variant's body poses.
#[derive(Debug, Clone)]
pub struct Observation {
    pub time_ns: i64,
    pub truth: FrameTruth,
    pub true_hmd_from_camera: Isometry3<f64>,
    pub reported_hmd_from_camera: Isometry3<f64>,
    /// `[tracking.index()][body]`: `hmd_from_body` in the reported world, per body of the
    /// application in order; `None` when not measured (or the variant was not run).
    pub poses: [Vec<Option<Isometry3<f64>>>; 3],
}

impl Observation {
    /// A body's measured pose with one variant.
    pub fn pose(&self, tracking: Tracking, body: usize) -> Option<Isometry3<f64>> {
        self.poses[tracking.index()].get(body).copied().flatten()
    }

    /// `a_from_b` measured in this frame (both bodies seen).
    pub fn relative(&self, tracking: Tracking, a: usize, b: usize) -> Option<Isometry3<f64>> {
        Some(self.pose(tracking, a)?.inverse() * self.pose(tracking, b)?)
    }

    /// A body's true pose in the true world.
    pub fn true_pose(&self, name: &str) -> Option<Isometry3<f64>> {
        self.truth
            .bodies
            .iter()
            .find(|b| b.name == name)
            .map(|b| b.hmd_from_body)
    }
}

/// Index of a body in `app.bodies`.
pub fn body_index(app: &Application, name: &str) -> Result<usize, EvalError> {
    app.bodies
        .iter()
        .position(|b| b.name == name)
        .ok_or_else(|| EvalError::Setup(format!("no body {name} in {}", app.name)))
}

/// Renders `frames` of `sim` (in order) and measures them with `trackings` (each with its own
/// state, as if it alone had seen the sequence).
pub fn observe(
    sim: &Simulator,
    app: &Application,
    frames: &[usize],
    params: &EvalParams,
    trackings: &[Tracking],
) -> Result<Vec<Observation>, EvalError> {
    let setup = |e: String| EvalError::Setup(e);
    let tracked = crate::scenes::tracker_app(app);
    let app = &tracked;
    let mut published = if trackings.contains(&Tracking::Published) {
        Some(
            PublishedTracker::new(app, params.published_corners)
                .map_err(|e| setup(e.to_string()))?,
        )
    } else {
        None
    };
    let mut without_prior = if trackings.contains(&Tracking::OursWithoutPrior) {
        let options = TrackerOptions {
            // A rival minimum is never "indistinguishable": the better fit always wins.
            ambiguity_chi2: 0.0,
            ..TrackerOptions::default()
        };
        Some(Tracker::new(app, options).map_err(|e| setup(e.to_string()))?)
    } else {
        None
    };
    let mut ours = if trackings.contains(&Tracking::Ours) {
        Some(Pipeline::new(app, TrackerOptions::default()).map_err(|e| setup(e.to_string()))?)
    } else {
        None
    };
    let names: Vec<&str> = app.bodies.iter().map(|b| b.name.as_str()).collect();
    let by_name = |found: &[(String, Option<Isometry3<f64>>)]| -> Vec<Option<Isometry3<f64>>> {
        names
            .iter()
            .map(|n| found.iter().find(|(b, _)| b == n).and_then(|(_, p)| *p))
            .collect()
    };
    let mut out = Vec::with_capacity(frames.len());
    for (sequence, &index) in frames.iter().enumerate() {
        let frame = sim.frame(index);
        let (w, h) = (frame.image.width, frame.image.height);
        let intrinsics = frame.reported_intrinsics;
        let hmd_from_camera = frame.reported_hmd_from_camera;
        let mut poses: [Vec<Option<Isometry3<f64>>>; 3] = [
            vec![None; names.len()],
            vec![None; names.len()],
            vec![None; names.len()],
        ];
        let view = GrayImageView::new(w, h, w as usize, &frame.image.data)
            .map_err(|e| setup(format!("frame {index}: {e}")))?;
        if let Some(p) = published.as_mut() {
            let found = p
                .process(&view, &intrinsics)
                .map_err(|e| EvalError::Frame {
                    index,
                    message: e.to_string(),
                })?;
            let world: Vec<(String, Option<Isometry3<f64>>)> = found
                .into_iter()
                .map(|(n, c)| (n, c.map(|c| hmd_from_camera * c)))
                .collect();
            poses[Tracking::Published.index()] = by_name(&world);
        }
        if let Some(t) = without_prior.as_mut() {
            let result = t
                .process(
                    &view,
                    &intrinsics,
                    frame.capture_time_ns,
                    Some(&hmd_from_camera),
                )
                .map_err(|e| EvalError::Frame {
                    index,
                    message: e.to_string(),
                })?;
            let found: Vec<(String, Option<Isometry3<f64>>)> = result
                .bodies
                .into_iter()
                .map(|b| (b.body, b.hmd_from_body))
                .collect();
            poses[Tracking::OursWithoutPrior.index()] = by_name(&found);
        }
        if let Some(pipeline) = ours.as_mut() {
            let image = FrameImage::new(
                PixelFormat::Gray8,
                ImageEncoding::Raw { stride_bytes: w },
                w,
                h,
                Bytes::from(frame.image.data.clone()),
            )
            .map_err(|e| setup(format!("frame {index}: {e}")))?;
            let camera_frame = CameraFrame {
                sequence: sequence as u64,
                capture_time_ns: frame.capture_time_ns,
                hmd_from_camera,
                camera_id: 0,
                intrinsics_override: None,
                image,
                world_tracking: Default::default(),
            };
            let output =
                pipeline
                    .process(&camera_frame, &intrinsics)
                    .map_err(|e| EvalError::Frame {
                        index,
                        message: e.to_string(),
                    })?;
            let found: Vec<(String, Option<Isometry3<f64>>)> = output
                .measurements
                .bodies
                .into_iter()
                .map(|b| (b.body, b.hmd_from_body))
                .collect();
            poses[Tracking::Ours.index()] = by_name(&found);
        }
        out.push(Observation {
            time_ns: frame.capture_time_ns,
            truth: frame.truth,
            true_hmd_from_camera: frame.true_hmd_from_camera,
            reported_hmd_from_camera: hmd_from_camera,
            poses,
        });
    }
    Ok(out)
}

/// Runs `job(i)` for `i in 0..count` on `threads` worker threads; results in order.
pub fn parallel<T: Send>(count: usize, threads: usize, job: impl Fn(usize) -> T + Sync) -> Vec<T> {
    let threads = threads.clamp(1, count.max(1));
    let next = std::sync::atomic::AtomicUsize::new(0);
    let mut results: Vec<(usize, T)> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|_| {
                s.spawn(|| {
                    let mut mine = Vec::new();
                    loop {
                        let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        if i >= count {
                            break;
                        }
                        mine.push((i, job(i)));
                    }
                    mine
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| match h.join() {
                Ok(v) => v,
                Err(panic) => std::panic::resume_unwind(panic),
            })
            .collect()
    });
    results.sort_by_key(|(i, _)| *i);
    results.into_iter().map(|(_, r)| r).collect()
}
