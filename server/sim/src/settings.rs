//! Every knob of a simulated sequence. All of them are recorded in the sequence folder.

use serde::Serialize;

/// How frames are rendered: optics and sensor.
#[derive(Debug, Clone, Serialize)]
pub struct RenderSettings {
    /// Samples per pixel side (`n²` per pixel) where a plate or an occluder is near; 1 turns
    /// anti-aliasing off.
    pub supersample: u32,
    /// Gaussian sensor noise, σ in grey levels (added after blur, before rounding).
    pub noise_sigma: f64,
    /// Gaussian optical blur, σ in pixels (0: none).
    pub blur_sigma_px: f64,
    /// Illumination gradient: brightness goes from `1 − g/2` to `1 + g/2` across the image, along
    /// a seeded direction.
    pub illumination_gradient: f64,
    /// Per frame, the probability that a disc (a finger, a glove) hides part of one marker.
    pub occlusion_probability: f64,
    /// Occluder radius as a fraction of the marker's projected edge length.
    pub occluder_radius: f64,
    /// Exposure time, ms (0: instantaneous). Motion during it blurs the image.
    pub exposure_ms: f64,
    /// Rolling shutter: time from the first row's exposure to the last row's, ms (0: global
    /// shutter).
    pub rolling_shutter_ms: f64,
    /// Time samples per pixel while the exposure is open (clamped to `supersample²`).
    pub motion_samples: u32,
    /// Textured background (otherwise flat grey).
    pub background_texture: bool,
    /// Rendering threads (0: all available). Results do not depend on it.
    pub threads: usize,
    /// Skip the samples of pixels that lie inside one printed cell (exact; `false` takes every
    /// sample of every pixel near a plate, as a reference).
    pub adaptive: bool,
    /// With `adaptive` and `supersample` above 1: a still pixel that straddles the boundaries
    /// of one plate is integrated over its area by halving it into quadrants until each lies in
    /// one printed piece, at most this many times (1/2^n px along the boundaries); 0 samples it
    /// at `supersample²` points like every other pixel. A fixed point pattern misplaces edges
    /// turned 45° in the image by up to a tenth of a pixel.
    pub boundary_depth: u32,
}

impl Default for RenderSettings {
    fn default() -> Self {
        Self {
            supersample: 4,
            noise_sigma: 0.0,
            blur_sigma_px: 0.0,
            illumination_gradient: 0.0,
            occlusion_probability: 0.0,
            occluder_radius: 0.25,
            exposure_ms: 0.0,
            rolling_shutter_ms: 0.0,
            motion_samples: 8,
            background_texture: true,
            threads: 0,
            adaptive: true,
            boundary_depth: 4,
        }
    }
}

/// The headset error model. The ground truth never includes these errors; what the headset
/// *reports* (pose, intrinsics) and what is *printed* do.
#[derive(Debug, Clone, Serialize)]
pub struct HeadsetErrors {
    /// SLAM jitter of the reported `hmd_from_camera`: per-frame white noise, σ per axis, mm.
    pub slam_jitter_mm: f64,
    /// SLAM jitter, rotation σ per axis, degrees.
    pub slam_jitter_deg: f64,
    /// Slow SLAM drift: the reported world moves away from the true one at this rate along a
    /// seeded direction, mm/s.
    pub slam_drift_mm_per_s: f64,
    /// Slow SLAM drift: rotation rate about a seeded axis, degrees/s.
    pub slam_drift_deg_per_s: f64,
    /// The reported pose of a frame stamped `t` is the true pose at `t + time_offset_ms`.
    pub time_offset_ms: f64,
    /// Reported focal lengths are the true ones × (1 + pct/100).
    pub focal_error_pct: f64,
    /// Reported principal point minus the true one, px.
    pub principal_point_error_px: [f64; 2],
    /// Reported distortion minus the true one, OpenCV order `k1 k2 p1 p2 k3`.
    pub distortion_error: [f64; 5],
    /// Printed size / configured size of every marker (1: exact print).
    pub print_scale: f64,
    /// Flatness error: each plate bows cylindrically about the marker's y axis, its centre
    /// `flatness_mm` towards the viewer, the marker's left and right edges (and so its corners)
    /// in the plane.
    pub flatness_mm: f64,
}

impl Default for HeadsetErrors {
    fn default() -> Self {
        Self {
            slam_jitter_mm: 0.0,
            slam_jitter_deg: 0.0,
            slam_drift_mm_per_s: 0.0,
            slam_drift_deg_per_s: 0.0,
            time_offset_ms: 0.0,
            focal_error_pct: 0.0,
            principal_point_error_px: [0.0; 2],
            distortion_error: [0.0; 5],
            print_scale: 1.0,
            flatness_mm: 0.0,
        }
    }
}

/// One sequence: how many frames, when, and how they are made.
#[derive(Debug, Clone, Serialize)]
pub struct SimSettings {
    /// Seeds every random choice (jitter, occluders, noise); same seed, same bytes.
    pub seed: u64,
    pub frames: usize,
    pub fps: f64,
    /// Timestamp of frame 0, ns.
    pub start_time_ns: i64,
    pub render: RenderSettings,
    pub errors: HeadsetErrors,
}

impl Default for SimSettings {
    fn default() -> Self {
        Self {
            seed: 0,
            frames: 30,
            fps: 30.0,
            start_time_ns: 0,
            render: RenderSettings::default(),
            errors: HeadsetErrors::default(),
        }
    }
}
