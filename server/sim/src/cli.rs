//! `surgnav-server sim SCENARIO --config APP.toml --out DIR`: the command's arguments and its
//! body, so that the server binary only adds the subcommand:
//!
//! ```text
//! #[derive(clap::Subcommand)]
//! enum Command { /// Write a synthetic frame sequence.
//!     Sim(surgnav_sim::cli::SimArgs), /* … */ }
//! // …
//! Command::Sim(args) => surgnav_sim::cli::run(&args)?,
//! ```

use std::path::PathBuf;

use anyhow::Context;
use surgnav_core::camera::{Distortion, RadialTangential};

use crate::camera::{CameraPreset, with_distortion};
use crate::format::write_sequence;
use crate::scene::{ScenarioKind, ScenarioSettings, Scene};
use crate::settings::{HeadsetErrors, RenderSettings, SimSettings};
use crate::sim::Simulator;

/// Writes a synthetic headset-camera frame sequence (see proto/sequence/FORMAT.md).
#[derive(Debug, Clone, clap::Args)]
pub struct SimArgs {
    /// The scripted motion.
    #[arg(value_enum)]
    pub scenario: ScenarioKind,
    /// Application configuration (markers, bodies, tools, landmarks, trajectories).
    #[arg(long)]
    pub config: PathBuf,
    /// Output folder (created; existing files are overwritten).
    #[arg(long)]
    pub out: PathBuf,

    // --- Sequence -------------------------------------------------------------------------
    /// Number of frames.
    #[arg(long, default_value_t = 60)]
    pub frames: usize,
    /// Frame rate, Hz.
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
    /// Seeds layout, head motion, errors and noise: same seed, same bytes.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,

    // --- Camera ---------------------------------------------------------------------------
    /// Camera mode.
    #[arg(long, value_enum, default_value = "hl2-1280x720")]
    pub camera: CameraPreset,
    /// True lens distortion, OpenCV order: k1,k2,p1,p2[,k3[,k4,k5,k6]].
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub distortion: Option<Vec<f64>>,

    // --- Scene ----------------------------------------------------------------------------
    /// Camera to work-area distance, mm.
    #[arg(long, default_value_t = 500.0)]
    pub distance_mm: f64,
    /// Scales head sway, look-around and tremor (0: still head).
    #[arg(long, default_value_t = 1.0)]
    pub head_motion: f64,
    /// Largest tilt of static bodies away from facing the camera, degrees.
    #[arg(long, default_value_t = 20.0)]
    pub tilt_max_deg: f64,
    /// The moving tool (a [[tools]] name).
    #[arg(long)]
    pub tool: Option<String>,
    /// Only these bodies are in the scene (comma-separated; default: every body of the
    /// configuration). The server still tracks every configured body.
    #[arg(long, value_delimiter = ',')]
    pub bodies: Option<Vec<String>>,
    /// The patient reference body.
    #[arg(long)]
    pub reference: Option<String>,
    /// The calibrator body.
    #[arg(long)]
    pub calibrator: Option<String>,
    /// The trajectory to insert along.
    #[arg(long)]
    pub trajectory: Option<String>,

    // --- Rendering ------------------------------------------------------------------------
    /// Anti-aliasing: samples per pixel side.
    #[arg(long, default_value_t = 4)]
    pub supersample: u32,
    /// A still pixel on the boundaries of one plate is integrated over its area, halved into
    /// quadrants at most this many times (0: sampled at supersample² points like the others).
    #[arg(long, default_value_t = 4)]
    pub boundary_depth: u32,
    /// Sensor noise σ, grey levels.
    #[arg(long, default_value_t = 0.0)]
    pub noise_sigma: f64,
    /// Optical blur σ, px.
    #[arg(long, default_value_t = 0.0)]
    pub blur_sigma_px: f64,
    /// Illumination gradient: relative brightness change across the image.
    #[arg(long, default_value_t = 0.0)]
    pub illumination_gradient: f64,
    /// Per-frame probability of a partial occlusion of one marker.
    #[arg(long, default_value_t = 0.0)]
    pub occlusion_probability: f64,
    /// Occluder radius, fraction of the marker's projected edge.
    #[arg(long, default_value_t = 0.25)]
    pub occluder_radius: f64,
    /// Flat grey background instead of a texture.
    #[arg(long)]
    pub flat_background: bool,
    /// Rendering threads (0: all).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,

    // --- Headset error model --------------------------------------------------------------
    /// Exposure time, ms (motion blur from head and tool motion).
    #[arg(long, default_value_t = 0.0)]
    pub exposure_ms: f64,
    /// Rolling-shutter readout, first to last row, ms.
    #[arg(long, default_value_t = 0.0)]
    pub rolling_shutter_ms: f64,
    /// Time samples per pixel during the exposure.
    #[arg(long, default_value_t = 8)]
    pub motion_samples: u32,
    /// SLAM jitter of the reported hmd_from_camera, σ per axis, mm.
    #[arg(long, default_value_t = 0.0)]
    pub slam_jitter_mm: f64,
    /// SLAM jitter, σ per axis, degrees.
    #[arg(long, default_value_t = 0.0)]
    pub slam_jitter_deg: f64,
    /// SLAM drift rate, mm/s.
    #[arg(long, default_value_t = 0.0)]
    pub slam_drift_mm_per_s: f64,
    /// SLAM drift rate, degrees/s.
    #[arg(long, default_value_t = 0.0)]
    pub slam_drift_deg_per_s: f64,
    /// Frame-to-pose time offset, ms: a frame stamped t carries the pose of t + offset.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub time_offset_ms: f64,
    /// Reported focal length error, percent.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub focal_error_pct: f64,
    /// Reported principal point error, px: dx,dy.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub principal_point_error_px: Option<Vec<f64>>,
    /// Reported distortion error, OpenCV order k1,k2,p1,p2,k3.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub distortion_error: Option<Vec<f64>>,
    /// Printed marker size / configured size.
    #[arg(long, default_value_t = 1.0)]
    pub print_scale: f64,
    /// Plate flatness error: cylindrical bow at the marker centre, mm.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub flatness_mm: f64,
}

fn array<const N: usize>(flag: &str, v: &Option<Vec<f64>>) -> anyhow::Result<[f64; N]> {
    match v {
        None => Ok([0.0; N]),
        Some(v) => <[f64; N]>::try_from(v.as_slice()).map_err(|_| {
            anyhow::anyhow!("--{flag} takes {N} comma-separated values, got {}", v.len())
        }),
    }
}

impl SimArgs {
    /// What `surgnav-server sim SCENARIO --config CONFIG` runs with, every other option at its
    /// command-line default: the typed way for code to build a simulator (set the fields, then
    /// [`SimArgs::simulator`]). The defaults are the command's own, read from its definition;
    /// `out` (where `run` writes a sequence) is the current folder.
    pub fn new(scenario: ScenarioKind, config: impl Into<PathBuf>) -> Result<Self, clap::Error> {
        #[derive(clap::Parser)]
        struct Command {
            #[command(flatten)]
            args: SimArgs,
        }
        let config: PathBuf = config.into();
        let argv: [std::ffi::OsString; 6] = [
            "sim".into(),
            scenario.name().into(),
            "--config".into(),
            config.into(),
            "--out".into(),
            ".".into(),
        ];
        <Command as clap::Parser>::try_parse_from(argv).map(|command| command.args)
    }

    pub fn scenario_settings(&self) -> ScenarioSettings {
        ScenarioSettings {
            seed: self.seed,
            duration_s: self.frames as f64 / self.fps,
            distance_mm: self.distance_mm,
            head_motion_scale: self.head_motion,
            tilt_max_deg: self.tilt_max_deg,
            tool: self.tool.clone(),
            reference: self.reference.clone(),
            calibrator: self.calibrator.clone(),
            trajectory: self.trajectory.clone(),
            reference_from_image: None,
        }
    }

    pub fn sim_settings(&self) -> anyhow::Result<SimSettings> {
        Ok(SimSettings {
            seed: self.seed,
            frames: self.frames,
            fps: self.fps,
            start_time_ns: 0,
            render: RenderSettings {
                supersample: self.supersample,
                noise_sigma: self.noise_sigma,
                blur_sigma_px: self.blur_sigma_px,
                illumination_gradient: self.illumination_gradient,
                occlusion_probability: self.occlusion_probability,
                occluder_radius: self.occluder_radius,
                exposure_ms: self.exposure_ms,
                rolling_shutter_ms: self.rolling_shutter_ms,
                motion_samples: self.motion_samples,
                background_texture: !self.flat_background,
                threads: self.threads,
                adaptive: true,
                boundary_depth: self.boundary_depth,
            },
            errors: HeadsetErrors {
                slam_jitter_mm: self.slam_jitter_mm,
                slam_jitter_deg: self.slam_jitter_deg,
                slam_drift_mm_per_s: self.slam_drift_mm_per_s,
                slam_drift_deg_per_s: self.slam_drift_deg_per_s,
                time_offset_ms: self.time_offset_ms,
                focal_error_pct: self.focal_error_pct,
                principal_point_error_px: array(
                    "principal-point-error-px",
                    &self.principal_point_error_px,
                )?,
                distortion_error: array("distortion-error", &self.distortion_error)?,
                print_scale: self.print_scale,
                flatness_mm: self.flatness_mm,
            },
        })
    }
}

impl SimArgs {
    /// The simulator these arguments describe (configuration, scenario,
    /// camera, settings), rendering nothing yet.
    pub fn simulator(&self) -> anyhow::Result<Simulator> {
        self.simulator_with(|_| {})
    }

    /// [`Self::simulator`] with the scenario settings adjusted first (what no flag sets, such
    /// as [`ScenarioSettings::reference_from_image`]).
    pub fn simulator_with(
        &self,
        adjust: impl FnOnce(&mut ScenarioSettings),
    ) -> anyhow::Result<Simulator> {
        let mut app = surgnav_config::load(&self.config)
            .with_context(|| format!("loading {}", self.config.display()))?;
        if let Some(keep) = &self.bodies {
            for name in keep {
                if !app.bodies.iter().any(|b| &b.name == name) {
                    anyhow::bail!(
                        "--bodies: {} has no body {name:?} (it has {})",
                        self.config.display(),
                        app.bodies
                            .iter()
                            .map(|b| b.name.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    );
                }
            }
            app.bodies.retain(|b| keep.contains(&b.name));
            app.tools.retain(|t| keep.contains(&t.body));
        }
        let mut settings = self.scenario_settings();
        adjust(&mut settings);
        let scene = Scene::from_application(&app, self.scenario, &settings)?;
        let mut intrinsics = self.camera.intrinsics()?;
        if let Some(d) = &self.distortion {
            let rt = RadialTangential::from_opencv(d).context("--distortion")?;
            intrinsics = with_distortion(&intrinsics, Distortion::RadialTangential(rt))?;
        }
        Ok(Simulator::new(scene, intrinsics, self.sim_settings()?)?)
    }
}

/// Runs the command: loads the configuration, builds the scenario, writes the folder.
pub fn run(args: &SimArgs) -> anyhow::Result<()> {
    let scenario_settings = args.scenario_settings();
    let sim = args.simulator()?;
    let mut details = crate::sequence_details(&sim)?;
    details.insert("scenario".into(), serde_json::to_value(args.scenario)?);
    details.insert("config".into(), serde_json::to_value(&args.config)?);
    details.insert("camera".into(), serde_json::to_value(args.camera)?);
    details.insert(
        "scenario_settings".into(),
        serde_json::to_value(&scenario_settings)?,
    );
    let started = std::time::Instant::now();
    write_sequence(&sim, details, &args.out)
        .with_context(|| format!("writing {}", args.out.display()))?;
    println!(
        "{} frames of {} ({}x{}) written to {} in {:.1} s",
        sim.frame_count(),
        args.scenario.name(),
        sim.true_intrinsics().width_px(),
        sim.true_intrinsics().height_px(),
        args.out.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // tests may panic

    use super::*;

    fn minimal() -> PathBuf {
        PathBuf::from(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config/examples/minimal.toml"
        ))
    }

    #[test]
    fn typed_arguments_start_from_the_command_line_defaults_and_build_that_simulator() {
        let mut args = SimArgs::new(ScenarioKind::Pivot, minimal()).unwrap();
        assert_eq!(args.scenario, ScenarioKind::Pivot);
        assert_eq!(args.config, minimal());
        // The command's documented defaults.
        assert_eq!((args.frames, args.fps, args.seed), (60, 30.0, 0));
        assert_eq!(args.camera, CameraPreset::Hl2Pv1280x720);
        assert_eq!(args.supersample, 4);
        args.frames = 3;
        args.supersample = 1;
        let sim = args.simulator().unwrap();
        assert_eq!(sim.frame_count(), 3);
        assert_eq!(sim.reported_intrinsics().width_px(), 1280);
    }
}
