//! `surgnav-hmd`: the headset thin client, here as a headless streamer for
//! tests, benchmarks and the demo. Its camera is a frame-sequence folder
//! (`--replay DIR`, proto/sequence/FORMAT.md) or the synthetic headset camera
//! (`--sim SCENARIO --config APP.toml [-- SIMULATOR OPTIONS]`), rendered in
//! memory by surgnav-sim when built with the feature `sim`.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use clap::{Parser, ValueEnum};
use surgnav_hmd::client::{HeadsetConfig, client_endpoint};
use surgnav_hmd::encode::Encoding;
use surgnav_hmd::runner::{StreamOptions, stream};
use surgnav_hmd::source::{CameraSource, ReplaySource};
use surgnav_hmd::{Fingerprint, Pairing};

/// A `--sim` scenario: one the simulator knows, or without the simulator any name (refused).
#[cfg(feature = "sim")]
type Scenario = surgnav_hmd::source::surgnav_sim::ScenarioKind;
#[cfg(not(feature = "sim"))]
type Scenario = String;

#[derive(Parser)]
#[command(name = "surgnav-hmd", version, about = "surgnav headset thin client")]
struct Cli {
    /// The pairing string the server printed (surgnav://ADDRESS?sha256=…).
    #[arg(long, conflicts_with_all = ["server", "fingerprint"])]
    pair: Option<Pairing>,
    /// The server's headset endpoint (with --fingerprint).
    #[arg(long, requires = "fingerprint")]
    server: Option<SocketAddr>,
    /// SHA-256 of the server's certificate, as the server printed it.
    #[arg(long, requires = "server")]
    fingerprint: Option<Fingerprint>,
    /// File holding the device token (the server's device.token).
    #[arg(long)]
    token_file: PathBuf,
    /// Stable id of this device, unique among the server's headsets (its record, accepted
    /// intrinsics and time offset are kept under it). No default: two headsets that both used
    /// one would share a record and apply each other's calibrations.
    #[arg(long)]
    device_id: String,
    /// Session to join; empty: the server's default.
    #[arg(long, default_value = "")]
    session: String,
    /// Camera: a frame-sequence folder (frames.jsonl and PNG frames,
    /// proto/sequence/FORMAT.md), each frame sent with its recorded pose.
    #[arg(long, conflicts_with_all = ["sim", "webcam"])]
    replay: Option<PathBuf>,
    /// Camera: a V4L2 webcam (e.g. /dev/video0), for bench tests without a
    /// headset. A webcam has no pose: frames go out with identity
    /// hmd_from_camera. Give its intrinsics with --intrinsics or --hfov-deg.
    #[arg(long, conflicts_with = "sim")]
    webcam: Option<PathBuf>,
    /// The webcam's calibration file (`{"intrinsics": …, "distortion": …}`).
    #[arg(long, requires = "webcam", conflicts_with = "hfov_deg")]
    intrinsics: Option<PathBuf>,
    /// Uncalibrated webcam: a centred pinhole of this horizontal field of
    /// view, degrees.
    #[arg(long, requires = "webcam")]
    hfov_deg: Option<f64>,
    /// Camera: the synthetic headset camera playing this scenario (with
    /// --config), sending the pose and intrinsics the simulated headset
    /// reports. Frames are rendered on a thread, in order, at most two
    /// ahead; when rendering is slower than --fps the stream is too.
    /// Needs a build with the feature `sim` (`cargo build -p surgnav-hmd --features sim`).
    #[arg(long, value_name = "SCENARIO", requires = "config")]
    sim: Option<Scenario>,
    /// Application configuration of the --sim scene (markers, bodies, tools).
    #[arg(long, requires = "sim")]
    config: Option<PathBuf>,
    /// Simulator options after `--`, as `surgnav-server sim` takes them
    /// (e.g. `-- --camera hl2-760x428 --seed 3 --slam-jitter-mm 0.5`; see
    /// `-- --help`). --frames and --fps go on either side of `--`, not both.
    #[arg(last = true, value_name = "SIMULATOR OPTIONS", requires = "sim")]
    sim_options: Vec<String>,
    /// Play the folder or the scenario in a loop.
    #[arg(long)]
    r#loop: bool,
    /// Capture rate, Hz; default: the recording's rate (mean spacing of its
    /// timestamps), else 30.
    #[arg(long)]
    fps: Option<f64>,
    #[arg(long, value_enum, default_value_t = EncodingArg::Jpeg)]
    encoding: EncodingArg,
    #[arg(long, default_value_t = 90)]
    jpeg_quality: u8,
    /// Encode each JPEG frame in this many strips at once (1: one thread);
    /// default: one per core, at most 4.
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=64))]
    jpeg_strips: Option<u8>,
    /// Stop after this many frames. With --sim, also the length of the
    /// scenario (default 60 frames; --loop repeats it).
    #[arg(long)]
    frames: Option<u64>,
}

#[derive(Clone, Copy, ValueEnum)]
enum EncodingArg {
    Raw,
    Jpeg,
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("error: {error:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    let (server, fingerprint) = match (cli.pair, cli.server, cli.fingerprint) {
        (Some(pairing), _, _) => (pairing.server, pairing.fingerprint),
        (None, Some(server), Some(fingerprint)) => (server, fingerprint),
        _ => anyhow::bail!("give --pair, or --server with --fingerprint"),
    };
    let source: Box<dyn CameraSource> = match (cli.sim, &cli.config, &cli.replay) {
        #[cfg(feature = "sim")]
        (Some(scenario), Some(config), _) => Box::new(sim::source(
            scenario,
            config,
            cli.frames,
            cli.fps,
            &cli.sim_options,
            cli.r#loop,
        )?),
        #[cfg(not(feature = "sim"))]
        (Some(_), Some(_), _) => anyhow::bail!(
            "this surgnav-hmd was built without the simulated camera: build it with `cargo build -p surgnav-hmd --features sim` for --sim"
        ),
        (_, _, Some(folder)) => Box::new(
            ReplaySource::open(folder, cli.r#loop)
                .with_context(|| format!("opening the replay {}", folder.display()))?,
        ),
        #[cfg(target_os = "linux")]
        _ if cli.webcam.is_some() => {
            use surgnav_hmd::source::{WebcamIntrinsics, WebcamOptions, WebcamSource};
            let device = cli.webcam.clone().unwrap_or_default();
            let intrinsics = match (&cli.intrinsics, cli.hfov_deg) {
                (Some(file), _) => WebcamIntrinsics::File(file.clone()),
                (None, Some(deg)) => WebcamIntrinsics::HorizontalFovDeg(deg),
                (None, None) => anyhow::bail!(
                    "a webcam has no intrinsics of its own: give --intrinsics FILE or --hfov-deg DEG"
                ),
            };
            let mut options = WebcamOptions::new(&device, intrinsics);
            options.fps = cli.fps;
            Box::new(
                WebcamSource::open(&options)
                    .with_context(|| format!("opening the webcam {}", device.display()))?,
            )
        }
        _ => anyhow::bail!(
            "give a camera: --replay FOLDER (frames.jsonl and PNG frames), --sim SCENARIO --config APP.toml, or --webcam /dev/videoN"
        ),
    };
    let fps = cli.fps.or(source.frame_rate_hz()).unwrap_or(30.0);
    let token = std::fs::read_to_string(&cli.token_file)
        .with_context(|| format!("reading the device token {}", cli.token_file.display()))?
        .trim()
        .to_owned();
    let mut config = HeadsetConfig::new(server, fingerprint, token, cli.device_id);
    config.session_id = cli.session;
    let encoding = match cli.encoding {
        EncodingArg::Raw => Encoding::RawGray,
        EncodingArg::Jpeg => match cli.jpeg_strips {
            Some(strips) => Encoding::Jpeg {
                quality: cli.jpeg_quality,
                strips,
            },
            None => Encoding::jpeg(cli.jpeg_quality),
        },
    };
    let options = StreamOptions {
        fps,
        encoding,
        max_frames: cli.frames,
        linger: Duration::from_millis(500),
    };
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async {
        let bind: SocketAddr = if server.is_ipv6() {
            "[::]:0".parse()?
        } else {
            "0.0.0.0:0".parse()?
        };
        let endpoint = client_endpoint(bind).context("opening the QUIC endpoint")?;
        let shutdown = async {
            if tokio::signal::ctrl_c().await.is_err() {
                std::future::pending::<()>().await;
            }
        };
        let report = stream(&endpoint, config, source, options, shutdown).await?;
        let ms = |p: Option<surgnav_core::stream::stats::Percentiles>| {
            p.map(|p| {
                format!(
                    "p50 {:.2} ms, p95 {:.2} ms, p99 {:.2} ms",
                    p.p50_us as f64 / 1e3,
                    p.p95_us as f64 / 1e3,
                    p.p99_us as f64 / 1e3
                )
            })
            .unwrap_or_else(|| "no updates".to_owned())
        };
        println!(
            "frames captured {}, sent {}, dropped here {}, dropped by the server {}, updates {}, reconnects {}",
            report.frames_captured,
            report.frames_sent,
            report.frames_dropped,
            report.frames_dropped_by_server,
            report.updates,
            report.reconnects
        );
        println!("capture → update received: {}", ms(report.end_to_end));
        println!("server share: {}", ms(report.server));
        endpoint.wait_idle().await;
        Ok(())
    })
}

#[cfg(feature = "sim")]
mod sim {
    use clap::{CommandFactory, FromArgMatches, Parser, ValueEnum};
    use surgnav_hmd::source::SimSource;
    use surgnav_hmd::source::surgnav_sim::ScenarioKind;
    use surgnav_hmd::source::surgnav_sim::cli::SimArgs;

    /// The synthetic headset camera: `scenario` of `config`, with the simulator
    /// options `surgnav-server sim` takes (parsed by its own `SimArgs`, so names,
    /// defaults and checks are the same), `frames` long at `fps`.
    pub fn source(
        scenario: ScenarioKind,
        config: &std::path::Path,
        frames: Option<u64>,
        fps: Option<f64>,
        options: &[String],
        looping: bool,
    ) -> anyhow::Result<SimSource> {
        #[derive(Parser)]
        #[command(
            name = "surgnav-hmd",
            about = "Simulator options of surgnav-hmd --sim (those of surgnav-server sim)",
            override_usage = "surgnav-hmd --sim SCENARIO --config APP.toml [OPTIONS] -- [SIMULATOR OPTIONS]"
        )]
        struct SimCommand {
            #[command(flatten)]
            args: SimArgs,
        }
        // The scenario, configuration, length and rate are this command's;
        // --out has no use (frames stay in memory).
        let command = ["scenario", "config", "out", "frames", "fps"]
            .into_iter()
            .fold(SimCommand::command(), |command, id| {
                command.mut_arg(id, |arg| arg.hide(true))
            });
        let mut argv: Vec<std::ffi::OsString> = vec![
            "surgnav-hmd".into(),
            scenario.name().into(),
            "--config".into(),
            config.into(),
            "--out".into(),
            "unused".into(),
        ];
        if let Some(frames) = frames {
            argv.extend(["--frames".into(), frames.to_string().into()]);
        }
        if let Some(fps) = fps {
            argv.extend(["--fps".into(), fps.to_string().into()]);
        }
        argv.extend(options.iter().map(Into::into));
        let parsed = command
            .try_get_matches_from(argv)
            .and_then(|matches| SimArgs::from_arg_matches(&matches));
        let args = match parsed {
            Ok(args) => args,
            Err(e) if !e.use_stderr() => e.exit(),
            Err(e) => anyhow::bail!("simulator options: {e}"),
        };
        let simulator = args.simulator()?;
        let camera = args
            .camera
            .to_possible_value()
            .map_or_else(String::new, |v| v.get_name().to_owned());
        let name = format!("sim {} {camera}", args.scenario.name());
        Ok(SimSource::new(simulator, name, looping)?)
    }
}
