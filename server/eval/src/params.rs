//! Every parameter of the experiments, with its default and its reason, settable from the
//! command line (`surgnav-eval --help` lists them).
//!
//! The default headset error model was chosen once, before the comparison tables were read,
//! so that the *published* method on the synthetic camera lands near the paper's own figures
//! (tool tip about 1 mm): sensor noise and blur of a small PV camera, a SLAM pose jitter of a
//! few tenths of a millimetre, a factory-intrinsics error of a few tenths of a percent and a
//! pixel, and slightly bowed prints. Ours runs on the very same frames.

use surgnav_sim::camera::CameraPreset;
use surgnav_sim::{HeadsetErrors, RenderSettings, SimSettings};

/// How the published method refines the detector's corners (OpenCV `cornerRefinementMethod`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PublishedCorners {
    /// `CORNER_REFINE_NONE`, OpenCV's default.
    None,
    /// `CORNER_REFINE_SUBPIX`, OpenCV's `cornerSubPix` on the detector's corners.
    Subpix,
}

/// Parameters shared by every experiment.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalParams {
    // --- Run -------------------------------------------------------------------------------
    /// Seeds every scene, motion, noise and error draw: same seed, same tables.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Repetitions per table cell.
    #[arg(long, default_value_t = 10)]
    pub repetitions: usize,
    /// Worker threads (repetitions run in parallel; each renders single-threaded).
    #[arg(long, default_value_t = 2)]
    pub threads: usize,

    // --- Cameras and scene -----------------------------------------------------------------
    /// The HoloLens-2-like camera mode.
    #[arg(long, value_enum, default_value = "hl2-1280x720")]
    pub hl2_camera: CameraPreset,
    /// The Magic-Leap-2-like camera mode.
    #[arg(long, value_enum, default_value = "ml2-1440x1080")]
    pub ml2_camera: CameraPreset,
    /// Scales both cameras' resolution (field of view kept); 1: the presets' own.
    #[arg(long, default_value_t = 1.0)]
    pub image_scale: f64,
    /// Camera to work-area distance, mm (arm's length).
    #[arg(long, default_value_t = 500.0)]
    pub distance_mm: f64,
    /// Camera to work-area distance during the catheter insertion, mm: the wearer stands back
    /// to keep the stylet's marker, which rides about 250 mm above the tip, in view (at 500 mm
    /// it leaves the top of a 16:9 image and the hand follows a stale tip).
    #[arg(long, default_value_t = 650.0)]
    pub insertion_distance_mm: f64,
    /// Scales the wearer's head sway, look-around and tremor (0: still head).
    #[arg(long, default_value_t = 1.0)]
    pub head_motion: f64,
    /// Largest tilt of static bodies away from facing the camera, degrees.
    #[arg(long, default_value_t = 20.0)]
    pub tilt_max_deg: f64,

    // --- Rendering -------------------------------------------------------------------------
    /// Anti-aliasing: samples per pixel side near markers.
    #[arg(long, default_value_t = 2)]
    pub supersample: u32,
    /// Textured background (value noise) instead of flat grey; costs about a third more
    /// render time.
    #[arg(long)]
    pub textured_background: bool,
    /// Sensor noise σ, grey levels.
    #[arg(long, default_value_t = 2.0)]
    pub noise_sigma: f64,
    /// Optical blur σ, px.
    #[arg(long, default_value_t = 0.6)]
    pub blur_sigma_px: f64,
    /// Exposure time, ms (motion blur; 0: instantaneous).
    #[arg(long, default_value_t = 0.0)]
    pub exposure_ms: f64,
    /// Rolling-shutter readout, first to last row, ms.
    #[arg(long, default_value_t = 0.0)]
    pub rolling_shutter_ms: f64,

    // --- Headset error model ---------------------------------------------------------------
    /// SLAM jitter of the reported camera pose, σ per axis, mm.
    #[arg(long, default_value_t = 0.3)]
    pub slam_jitter_mm: f64,
    /// SLAM jitter, σ per axis, degrees.
    #[arg(long, default_value_t = 0.05)]
    pub slam_jitter_deg: f64,
    /// SLAM drift, mm/s.
    #[arg(long, default_value_t = 0.0)]
    pub slam_drift_mm_per_s: f64,
    /// SLAM drift, degrees/s.
    #[arg(long, default_value_t = 0.0)]
    pub slam_drift_deg_per_s: f64,
    /// Frame-to-pose time offset, ms.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub time_offset_ms: f64,
    /// Reported focal length error, percent (factory calibration).
    #[arg(long, default_value_t = 0.3, allow_hyphen_values = true)]
    pub focal_error_pct: f64,
    /// Reported principal point error, px (x and y).
    #[arg(long, default_value_t = 1.0, allow_hyphen_values = true)]
    pub principal_point_error_px: f64,
    /// Printed marker size / configured size.
    #[arg(long, default_value_t = 1.0)]
    pub print_scale: f64,
    /// Plate bow at the marker centre, mm.
    #[arg(long, default_value_t = 0.2, allow_hyphen_values = true)]
    pub flatness_mm: f64,

    // --- Protocols (durations as the paper's; sampling rates chosen for run time) ----------
    /// Pivot calibration capture, s.
    #[arg(long, default_value_t = 40.0)]
    pub pivot_s: f64,
    /// Frames per second rendered during the pivot capture.
    #[arg(long, default_value_t = 0.6)]
    pub pivot_fps: f64,
    /// Calibrator capture, s.
    #[arg(long, default_value_t = 6.0)]
    pub calibrator_s: f64,
    /// Frames per second rendered during the calibrator capture.
    #[arg(long, default_value_t = 2.0)]
    pub calibrator_fps: f64,
    /// Marker-to-marker capture, s.
    #[arg(long, default_value_t = 6.0)]
    pub marker_to_marker_s: f64,
    /// Frames per second rendered during the marker-to-marker capture.
    #[arg(long, default_value_t = 2.0)]
    pub marker_to_marker_fps: f64,
    /// Landmark capture (pointer held still on a divot), s.
    #[arg(long, default_value_t = 2.0)]
    pub landmark_s: f64,
    /// Frames per second rendered during a landmark capture.
    #[arg(long, default_value_t = 5.0)]
    pub landmark_fps: f64,
    /// Catheter insertion (entry to target), s.
    #[arg(long, default_value_t = 4.0)]
    pub insertion_s: f64,
    /// Frames per second rendered during the insertion.
    #[arg(long, default_value_t = 5.0)]
    pub insertion_fps: f64,
    /// Repetitions of the rib-fracture experiment (its landmark sessions are the longest).
    #[arg(long, default_value_t = 5)]
    pub rib_repetitions: usize,

    /// Roll of the tool about its shaft while held still in the calibrator or the cylinder,
    /// peak, degrees (a hand holding still; the simulator's own calibrator script rolls 15°,
    /// which our still-window check refuses as motion).
    #[arg(long, default_value_t = 1.0)]
    pub hold_roll_deg: f64,
    /// Wobble of the shaft while aligned with the marker-to-marker cylinder, cone half-angle,
    /// degrees (the calibrator's hole holds the shaft: none there).
    #[arg(long, default_value_t = 0.3)]
    pub hold_wobble_deg: f64,
    /// The wearer looks this far above the work area's centre, mm (at the upper head or
    /// torso, where the pointer's marker is, so that it stays in view).
    #[arg(long, default_value_t = 70.0)]
    pub look_up_mm: f64,

    // --- Simulated hand --------------------------------------------------------------------
    /// Hand tremor amplitude perpendicular to the motion, mm (2–6 Hz).
    #[arg(long, default_value_t = 0.4)]
    pub hand_tremor_mm: f64,
    /// Time constant of the hand's following of the displayed guidance, s (first-order lag).
    #[arg(long, default_value_t = 0.25)]
    pub hand_reaction_s: f64,

    // --- Published method ------------------------------------------------------------------
    /// Corner refinement of the published method's detector.
    #[arg(long, value_enum, default_value = "subpix")]
    pub published_corners: PublishedCorners,
}

#[derive(clap::Parser)]
struct DefaultsOnly {
    #[command(flatten)]
    params: EvalParams,
}

impl EvalParams {
    /// The command line's defaults (one source of truth: the `#[arg]` attributes).
    #[allow(clippy::missing_panics_doc)]
    pub fn defaults() -> Self {
        use clap::Parser;
        match DefaultsOnly::try_parse_from(["surgnav-eval"]) {
            Ok(d) => d.params,
            // The attributes above are constant; parsing no arguments cannot fail.
            Err(e) => unreachable_defaults(&e),
        }
    }

    /// Simulator settings for one sequence of `frames` frames at `fps`.
    pub fn sim_settings(&self, seed: u64, frames: usize, fps: f64) -> SimSettings {
        SimSettings {
            seed,
            frames,
            fps,
            start_time_ns: 0,
            render: RenderSettings {
                supersample: self.supersample,
                noise_sigma: self.noise_sigma,
                blur_sigma_px: self.blur_sigma_px,
                exposure_ms: self.exposure_ms,
                rolling_shutter_ms: self.rolling_shutter_ms,
                // Parallelism is across repetitions.
                threads: 1,
                background_texture: self.textured_background,
                ..RenderSettings::default()
            },
            errors: self.headset_errors(),
        }
    }

    /// The headset error model these parameters describe.
    pub fn headset_errors(&self) -> HeadsetErrors {
        HeadsetErrors {
            slam_jitter_mm: self.slam_jitter_mm,
            slam_jitter_deg: self.slam_jitter_deg,
            slam_drift_mm_per_s: self.slam_drift_mm_per_s,
            slam_drift_deg_per_s: self.slam_drift_deg_per_s,
            time_offset_ms: self.time_offset_ms,
            focal_error_pct: self.focal_error_pct,
            principal_point_error_px: [
                self.principal_point_error_px,
                -self.principal_point_error_px,
            ],
            distortion_error: [0.0; 5],
            print_scale: self.print_scale,
            flatness_mm: self.flatness_mm,
        }
    }

    /// The same parameters with every headset error off (the camera is still noisy and
    /// blurred): what the tracker achieves against a perfectly calibrated, jitter-free headset.
    pub fn without_headset_errors(&self) -> Self {
        Self {
            slam_jitter_mm: 0.0,
            slam_jitter_deg: 0.0,
            slam_drift_mm_per_s: 0.0,
            slam_drift_deg_per_s: 0.0,
            time_offset_ms: 0.0,
            focal_error_pct: 0.0,
            principal_point_error_px: 0.0,
            print_scale: 1.0,
            flatness_mm: 0.0,
            ..self.clone()
        }
    }

    /// One line per group, for the report.
    pub fn describe(&self) -> Vec<String> {
        vec![
            format!(
                "seed {}, {} repetitions per cell, {} worker threads",
                self.seed, self.repetitions, self.threads
            ),
            format!(
                "cameras: HL2-like {:?}, ML2-like {:?}, resolution ×{}; work area at {} mm ({} mm during the insertion); head motion ×{}; static tilt ≤ {}°",
                self.hl2_camera,
                self.ml2_camera,
                self.image_scale,
                self.distance_mm,
                self.insertion_distance_mm,
                self.head_motion,
                self.tilt_max_deg
            ),
            format!(
                "render: {}x{} supersampling near markers, {} background, noise σ {} grey levels, blur σ {} px, exposure {} ms, rolling shutter {} ms",
                self.supersample,
                self.supersample,
                if self.textured_background {
                    "textured"
                } else {
                    "flat"
                },
                self.noise_sigma,
                self.blur_sigma_px,
                self.exposure_ms,
                self.rolling_shutter_ms
            ),
            format!(
                "headset errors: SLAM jitter {} mm / {}° σ per axis, drift {} mm/s / {}°/s, time offset {} ms, focal error {} %, principal point error ({}, {}) px, print scale {}, plate bow {} mm",
                self.slam_jitter_mm,
                self.slam_jitter_deg,
                self.slam_drift_mm_per_s,
                self.slam_drift_deg_per_s,
                self.time_offset_ms,
                self.focal_error_pct,
                self.principal_point_error_px,
                -self.principal_point_error_px,
                self.print_scale,
                self.flatness_mm
            ),
            format!(
                "protocols: pivot {} s @ {} fps ({} frames), calibrator {} s @ {} fps ({} frames), marker-to-marker {} s @ {} fps ({} frames), landmark {} s @ {} fps ({} frames each), insertion {} s @ {} fps ({} frames)",
                self.pivot_s,
                self.pivot_fps,
                frame_count(self.pivot_s, self.pivot_fps),
                self.calibrator_s,
                self.calibrator_fps,
                frame_count(self.calibrator_s, self.calibrator_fps),
                self.marker_to_marker_s,
                self.marker_to_marker_fps,
                frame_count(self.marker_to_marker_s, self.marker_to_marker_fps),
                self.landmark_s,
                self.landmark_fps,
                frame_count(self.landmark_s, self.landmark_fps),
                self.insertion_s,
                self.insertion_fps,
                frame_count(self.insertion_s, self.insertion_fps)
            ),
            format!(
                "hand: tremor {} mm, following lag {} s; still holds roll {}°, wobble {}°; wearer looks {} mm above the centre in the landmark and insertion scenes; published corners: {:?}",
                self.hand_tremor_mm,
                self.hand_reaction_s,
                self.hold_roll_deg,
                self.hold_wobble_deg,
                self.look_up_mm,
                self.published_corners
            ),
        ]
    }
}

#[cold]
fn unreachable_defaults(e: &clap::Error) -> ! {
    // Only reachable if an `#[arg]` default above stops parsing, which the tests catch.
    panic!("surgnav-eval parameter defaults do not parse: {e}")
}

/// Frames in a capture of `duration_s` at `fps` (at least one).
pub fn frame_count(duration_s: f64, fps: f64) -> usize {
    ((duration_s * fps).round() as usize).max(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_parse_and_describe_every_group() {
        let p = EvalParams::defaults();
        assert_eq!(p.repetitions, 10);
        assert_eq!(p.describe().len(), 6);
        assert_eq!(frame_count(40.0, 0.6), 24);
    }
}
