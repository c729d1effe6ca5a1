//! Where a calibration trial's time goes: render, published tracker, our tracker, per frame.
//! `cargo run --release -p surgnav-eval --example frame_cost`
use std::time::Instant;

use surgnav_eval::measure::{Tracking, observe};
use surgnav_eval::params::EvalParams;
use surgnav_eval::scenes::{self, Family, Headset, Method};

fn main() -> anyhow::Result<()> {
    let params = EvalParams::defaults();
    let app = scenes::calibration_app(Method::Pivot, Family::Aruco, 50.0, 80.0, false);
    let scene = scenes::calibration_scene(&app, Method::Pivot, &params, 3, 40.0)?;
    let sim = scenes::simulator(scene, Headset::Hl2.intrinsics(&params)?, &params, 3, 40.0)?;
    let frames = scenes::frames_between(0.0, 40.0, 8);
    for (flat, ss, blur, noise) in [
        (false, 3, 0.6, 2.0),
        (true, 3, 0.6, 2.0),
        (true, 2, 0.6, 2.0),
        (true, 2, 0.0, 0.0),
    ] {
        let mut s = params.sim_settings(3, sim.frame_count(), scenes::SIM_FPS);
        s.render.background_texture = !flat;
        s.render.supersample = ss;
        s.render.blur_sigma_px = blur;
        s.render.noise_sigma = noise;
        let sim2 = surgnav_sim::Simulator::new(sim.scene().clone(), *sim.true_intrinsics(), s)?;
        let t = Instant::now();
        for &f in &frames[..4] {
            std::hint::black_box(sim2.frame(f));
        }
        println!(
            "flat {flat} ss {ss} blur {blur} noise {noise}: {:.1} ms/frame",
            t.elapsed().as_secs_f64() * 1e3 / 4.0
        );
    }
    let t = Instant::now();
    for &f in &frames {
        std::hint::black_box(sim.frame(f));
    }
    println!(
        "render: {:.1} ms/frame",
        t.elapsed().as_secs_f64() * 1e3 / 8.0
    );
    for tracking in Tracking::ALL {
        let t = Instant::now();
        let obs = observe(&sim, &app, &frames, &params, &[tracking])?;
        let seen = obs.iter().filter(|o| o.pose(tracking, 0).is_some()).count();
        println!(
            "render + {}: {:.1} ms/frame, pointer seen {seen}/8",
            tracking.name(),
            t.elapsed().as_secs_f64() * 1e3 / 8.0
        );
    }
    Ok(())
}
