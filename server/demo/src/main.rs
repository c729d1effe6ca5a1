//! `surgnav-demo`: the whole system on one machine, with no hardware. See
//! the library documentation for the procedure.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use surgnav_demo::{DemoOptions, run, write_report};

mod window;

#[derive(Parser)]
#[command(
    name = "surgnav-demo",
    version,
    about = "surgnav end-to-end demo (simulated headsets, real network paths)"
)]
struct Cli {
    /// The application (default: the ventricular catheter example).
    #[arg(long, default_value = "config/examples/ventricular_catheter.toml")]
    config: PathBuf,
    /// Where the report goes (report.txt, report.json).
    #[arg(long, default_value = "demo-out")]
    out: PathBuf,
    /// Simulated headsets in the session.
    #[arg(long, default_value_t = 2)]
    headsets: usize,
    /// Insert along only the first N trajectories (default: all).
    #[arg(long)]
    trajectories: Option<usize>,
    /// Synthetic camera preset (see `surgnav-server sim --help`).
    #[arg(long, default_value = "hl2-760x428")]
    camera: String,
    #[arg(long, default_value_t = 15.0)]
    fps: f64,
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Open a window with the first headset's view, live (what its wearer sees drawn: the
    /// registered model, trajectories, tools and the guidance overlay). Needs a display.
    #[arg(long)]
    window: bool,
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,quinn=warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let mut options = DemoOptions::new(cli.config);
    options.headsets = cli.headsets;
    options.trajectories = cli.trajectories;
    options.camera = cli.camera;
    options.fps = cli.fps;
    options.seed = cli.seed;
    options.snapshots = Some(cli.out.join("snapshots"));
    let runtime = match tokio::runtime::Runtime::new() {
        Ok(runtime) => runtime,
        Err(e) => {
            eprintln!("error: starting the async runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    let out = cli.out.clone();
    if cli.window {
        // The report is printed as soon as the demo ends; the window stays until closed.
        match window::run_with_window(runtime, options, move |outcome| finish(outcome, &out)) {
            Ok(code) => code,
            Err(e) => {
                eprintln!("error: {e:#}");
                ExitCode::FAILURE
            }
        }
    } else {
        finish(runtime.block_on(run(&options)), &out)
    }
}

/// Prints and writes the report, or the error.
fn finish(outcome: anyhow::Result<surgnav_demo::Report>, out: &std::path::Path) -> ExitCode {
    match outcome {
        Ok(report) => {
            print!("{}", report.text());
            if let Err(e) = write_report(&report, out) {
                eprintln!("error: writing the report: {e:#}");
                return ExitCode::FAILURE;
            }
            println!("report written to {}", out.display());
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
