//! The simulated headset's view in a desktop window: the application's phantom, markers and a
//! moving tool (the simulated world) with the overlay on top, fed by a simulated headset and
//! server on another thread at 30 updates per second; the head sways round the phantom.
//!
//! `cargo run -p surgnav-render --example window_demo -- config/examples/ventricular_catheter.toml`
//! (Esc closes). With `--png OUT_DIR` it renders frames of the same script headless instead
//! (t = 0, 3, 8.1 and 8.7 s: tracked, tracked, the tool marker hidden and its pose held, then past its 0.5 s hold and lost).

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicI64, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use surgnav_render::display::{Clock, FrameLoop, MonotonicClock, SharedInputs};
use surgnav_render::scene::SceneState;
use surgnav_render::sim::{SimulatedWorld, UPDATE_HZ};
use surgnav_render::window::{WindowOptions, run_window};
use surgnav_render::{HeadlessRenderer, Projection, View, save_png};

struct ScriptClock(Arc<AtomicI64>);

impl Clock for ScriptClock {
    fn now_ns(&self) -> i64 {
        self.0.load(Ordering::SeqCst)
    }
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let config = PathBuf::from(
        args.first()
            .context("usage: window_demo APP.toml [--png OUT_DIR]")?,
    );
    let app = surgnav_config::load(&config)?;
    let mut scene = SceneState::from_application(&app);
    let world = SimulatedWorld::new(&app, &mut scene)?;
    let inputs = SharedInputs::new();

    if let Some(out) = args
        .iter()
        .position(|a| a == "--png")
        .and_then(|i| args.get(i + 1))
    {
        let out = PathBuf::from(out);
        std::fs::create_dir_all(&out)?;
        let now = Arc::new(AtomicI64::new(0));
        let mut frame_loop =
            FrameLoop::new(scene, inputs.clone(), Box::new(ScriptClock(now.clone())));
        let mut renderer = HeadlessRenderer::new(960, 540)?;
        renderer.renderer_mut().background = [0.02, 0.02, 0.025, 1.0];
        let projection = Projection::symmetric(60.0, 960.0 / 540.0, 50.0, 10_000.0)?;
        for t_s in [0.0, 3.0, 8.1, 8.7] {
            // Updates up to t, as the server would have sent them.
            let sequence = (t_s * UPDATE_HZ) as u64;
            inputs
                .tracking
                .store(world.update_at(sequence as f64 / UPDATE_HZ, sequence));
            inputs.head.store(world.head_pose(t_s));
            now.store((t_s * 1e9) as i64, Ordering::SeqCst);
            let used = frame_loop.step();
            let view = View {
                hmd_from_eye: used.head.context("no head pose")?.hmd_from_head,
                projection,
            };
            let image = renderer.render(frame_loop.scene(), &view)?;
            save_png(&image, &out.join(format!("sim_t{t_s:04.1}.png")))?;
        }
        eprintln!("wrote {}", out.display());
        return Ok(());
    }

    // The simulated headset and server: head poses at 250 Hz, server answers at 30 Hz.
    let stop = Arc::new(AtomicBool::new(false));
    let feeder = {
        let inputs = inputs.clone();
        let stop = stop.clone();
        std::thread::spawn(move || {
            let start = Instant::now();
            let mut sequence = 0u64;
            while !stop.load(Ordering::Relaxed) {
                let t_s = start.elapsed().as_secs_f64();
                inputs.head.store(world.head_pose(t_s));
                if t_s * UPDATE_HZ >= sequence as f64 {
                    inputs.tracking.store(world.update_at(t_s, sequence));
                    sequence += 1;
                }
                // Pacing of a simulated device, not synchronisation.
                std::thread::sleep(Duration::from_millis(4));
            }
        })
    };
    let frame_loop = FrameLoop::new(scene, inputs, Box::new(MonotonicClock::starting_at(0)));
    let frames = run_window(frame_loop, WindowOptions::default());
    stop.store(true, Ordering::Relaxed);
    let _ = feeder.join();
    eprintln!("{} frames", frames?);
    Ok(())
}
