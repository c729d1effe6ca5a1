#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic
//! Window smoke test: starts a virtual X display (Xvfb), opens the simulated headset's window on
//! it with the ventricular-catheter application's simulated world, and runs the display loop
//! for a number of frames fed by a simulated headset thread. Fails (never skips) without Xvfb
//! or a Vulkan driver, naming the package.
//!
//! Its own `main` (harness = false): winit must run on the main thread.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

use surgnav_render::display::{FrameLoop, MonotonicClock, SharedInputs};
use surgnav_render::scene::SceneState;
use surgnav_render::sim::SimulatedWorld;
use surgnav_render::window::{WindowOptions, run_window};

const FRAMES: u64 = 20;

/// Set in the child process that opens the window.
const CHILD: &str = "SURGNAV_RENDER_WINDOW_TEST_CHILD";

/// The one test, under the name test runners list and filter by.
const NAME: &str = "window_shows_the_simulated_headset_view_on_a_virtual_display";

fn main() {
    if std::env::var_os(CHILD).is_some() {
        run_child();
        return;
    }
    // Speak enough of libtest's command line for cargo test and cargo nextest: `--list`
    // (`--format terse`; nothing under `--ignored`), and a name filter (`--exact` or substring).
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.iter().any(|a| a == "--list") {
        if !args.iter().any(|a| a == "--ignored") {
            println!("{NAME}: test");
        }
        return;
    }
    let exact = args.iter().any(|a| a == "--exact");
    let filters: Vec<&String> = args.iter().filter(|a| !a.starts_with("--")).collect();
    let selected = filters.is_empty()
        || filters.iter().any(|f| {
            if exact {
                f.as_str() == NAME
            } else {
                NAME.contains(f.as_str())
            }
        });
    if !selected {
        println!("running 0 tests");
        return;
    }
    // Xvfb prints its display number on the descriptor given to -displayfd once it accepts
    // connections: the signal to go on, no waiting on a guess.
    let mut xvfb = Command::new("Xvfb")
        .args(["-displayfd", "1", "-screen", "0", "640x480x24", "-nolisten", "tcp"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| {
            panic!("cannot start Xvfb ({e}); install it: apt-get install xvfb (deploy/install-deps.sh does)")
        });
    let mut line = String::new();
    BufReader::new(xvfb.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let display = format!(":{}", line.trim());
    // The window runs in a child process whose environment names the virtual display (and no
    // Wayland compositor), so nothing here has to change this process's environment.
    let status = Command::new(std::env::current_exe().unwrap())
        .env(CHILD, "1")
        .env("DISPLAY", &display)
        .env_remove("WAYLAND_DISPLAY")
        .status();
    let _ = xvfb.kill();
    let _ = xvfb.wait();
    assert!(
        status.unwrap().success(),
        "the window process failed (see its output above)"
    );
    println!("test {NAME} ... ok");
}

fn run_child() {
    let config = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../config/examples/ventricular_catheter.toml");
    let app = surgnav_config::load(&config).unwrap();
    let mut scene = SceneState::from_application(&app);
    let world = SimulatedWorld::new(&app, &mut scene).unwrap();
    let inputs = SharedInputs::new();
    inputs.head.store(world.head_pose(0.0));
    inputs.tracking.store(world.update_at(0.0, 0));
    let frame_loop = FrameLoop::new(scene, inputs, Box::new(MonotonicClock::starting_at(0)));
    let frames = run_window(
        frame_loop,
        WindowOptions {
            size_px: (320, 240),
            max_frames: Some(FRAMES),
            ..WindowOptions::default()
        },
    )
    .unwrap_or_else(|e| panic!("window failed: {e}"));
    assert_eq!(frames, FRAMES);
}
