//! `--window`: the first headset's view in a desktop window while the demo runs. winit wants
//! the main thread, so the demo runs on a thread of its own and publishes hmd-1's updates and
//! camera poses to the window's display loop (`surgnav-render`), which never waits on it.

use std::sync::Arc;

use anyhow::{Context, anyhow};
use surgnav_demo::{DemoOptions, LiveView, Report, run};
use surgnav_render::display::{FrameLoop, MonotonicClock, SharedInputs};
use surgnav_render::scene::SceneState;
use surgnav_render::window::{WindowOptions, run_window};

/// Runs the demo with a live window. `finish` takes the demo's outcome on the demo's thread as
/// soon as it ends; its answer is returned once the window is closed too.
pub fn run_with_window<T: Send + 'static>(
    runtime: tokio::runtime::Runtime,
    mut options: DemoOptions,
    finish: impl FnOnce(anyhow::Result<Report>) -> T + Send + 'static,
) -> anyhow::Result<T> {
    let application = surgnav_config::load(&options.config)
        .map_err(|e| anyhow!("{}: {e}", options.config.display()))?;
    let camera: surgnav_sim::camera::CameraPreset =
        clap::ValueEnum::from_str(&options.camera, true)
            .map_err(|e| anyhow!("--camera {}: {e}", options.camera))?;
    let inputs = SharedInputs::new();
    let clock = MonotonicClock::starting_at(0);
    options.live_view = Some(LiveView {
        inputs: inputs.clone(),
        clock: Arc::new(clock),
    });
    let demo = std::thread::Builder::new()
        .name("demo".into())
        .spawn(move || {
            let answer = finish(runtime.block_on(run(&options)));
            eprintln!("demo finished: close the window to exit");
            answer
        })
        .context("starting the demo thread")?;
    let frame_loop = FrameLoop::new(
        SceneState::from_application(&application),
        inputs,
        Box::new(clock),
    );
    let window = run_window(
        frame_loop,
        WindowOptions {
            title: "surgnav demo: hmd-1's view".into(),
            horizontal_fov_deg: camera.horizontal_fov_deg(),
            ..WindowOptions::default()
        },
    );
    if let Err(e) = &window {
        // Said at once; the demo itself goes on to its report.
        eprintln!("error: the headset window: {e}; the demo goes on without it");
    }
    let report = demo
        .join()
        .map_err(|_| anyhow!("the demo thread panicked"))?;
    window.map_err(|e| anyhow!("the headset window: {e}"))?;
    Ok(report)
}
