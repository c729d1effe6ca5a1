//! Time to render one frame: `cargo run --release -p surgnav-sim --example frame_timing [CONFIG]`.
//!
//! Renders the head-motion scenario of the ventricular-catheter example (6 bodies, 7 markers) at
//! 1920x1080 with the default anti-aliasing (4x4), once clean, once clean with the pixels on
//! marker boundaries point-sampled instead of integrated over their area (`boundary_depth` 0),
//! and once with every image error on, and prints the median of a few frames for 1 thread and
//! for all threads.

use std::time::Instant;

use surgnav_sim::camera::CameraPreset;
use surgnav_sim::{RenderSettings, ScenarioKind, ScenarioSettings, Scene, SimSettings, Simulator};

fn main() -> anyhow::Result<()> {
    let config = std::env::args().nth(1).unwrap_or_else(|| {
        concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config/examples/ventricular_catheter.toml"
        )
        .to_owned()
    });
    let app = surgnav_config::load(std::path::Path::new(&config))?;
    let scene =
        Scene::from_application(&app, ScenarioKind::HeadMotion, &ScenarioSettings::default())?;
    let intrinsics = CameraPreset::Hl2Pv1920x1080.intrinsics()?;
    let frames = 5;
    for (label, render) in [
        ("clean", RenderSettings::default()),
        (
            "clean, boundaries point-sampled",
            RenderSettings {
                boundary_depth: 0,
                ..RenderSettings::default()
            },
        ),
        (
            "noise+blur+gradient+exposure 8 ms+rolling shutter 20 ms",
            RenderSettings {
                noise_sigma: 2.0,
                blur_sigma_px: 0.7,
                illumination_gradient: 0.3,
                exposure_ms: 8.0,
                rolling_shutter_ms: 20.0,
                ..RenderSettings::default()
            },
        ),
    ] {
        for threads in [1, 0] {
            let settings = SimSettings {
                frames,
                render: RenderSettings {
                    threads,
                    ..render.clone()
                },
                ..SimSettings::default()
            };
            let sim = Simulator::new(scene.clone(), intrinsics, settings)?;
            let mut times: Vec<f64> = (0..frames)
                .map(|i| {
                    let start = Instant::now();
                    let frame = sim.frame(i);
                    std::hint::black_box(&frame.image);
                    start.elapsed().as_secs_f64() * 1e3
                })
                .collect();
            times.sort_by(f64::total_cmp);
            println!(
                "1920x1080, {label}, threads={}: median {:.1} ms (min {:.1}, max {:.1})",
                if threads == 0 {
                    "all".to_owned()
                } else {
                    threads.to_string()
                },
                times[frames / 2],
                times[0],
                times[frames - 1]
            );
        }
    }
    Ok(())
}
