//! `surgnav-hmd`: the headset app. It captures (a frame-sequence folder
//! `--replay DIR`, proto/sequence/FORMAT.md; an MCAP recording `--replay FILE.mcap`; a
//! V4L2 `--webcam`; a HoloLens 2 running hl2ss, `--hl2ss HOST`; or the
//! synthetic headset camera `--sim SCENARIO --config APP.toml [-- SIMULATOR
//! OPTIONS]` with the feature `sim`), streams to the edge server, and shows
//! the overlay at display rate:
//! - `--display none`: a headless streamer (tests, benchmarks, the demo);
//! - `--display window`: video see-through on a desktop, the camera image
//!   undistorted behind the overlay, in the `--timing` mode chosen
//!   (`synchronised` or `low-latency`, see `surgnav_hmd::see_through`);
//! - `--display openxr` (feature `openxr`): the stereo path on an OpenXR
//!   runtime, fed by the same client;
//! - `--display hl2ss`: holograms drawn by hl2ss's Unity sample on the HoloLens (`--hl2ss`).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use std::sync::Arc;

use anyhow::Context;
use clap::{Parser, ValueEnum};
use surgnav_hmd::client::{HeadsetConfig, client_endpoint};
use surgnav_hmd::encode::Encoding;
use surgnav_hmd::runner::{
    NoObserver, StreamObserver, StreamOptions, StreamReport, stream_observed,
};
use surgnav_hmd::see_through::{DisplayClock, SeeThrough, SeeThroughView, TimingMode};
use surgnav_hmd::source::{CameraSource, RecordingSource, ReplaySource};
use surgnav_hmd::{Fingerprint, Pairing};
use surgnav_render::display::{FrameLoop, SharedInputs};
use surgnav_render::overlay::colours;
use surgnav_render::scene::SceneState;
use surgnav_render::window::{WindowOptions, run_window_with};

/// What to tell a person whose webcam has no calibration yet.
const FIRST_RUN_CALIBRATION: &str = "a webcam needs its intrinsics for the overlay to land on the markers. \
Calibrate it once: print the ChArUco board (`surgnav print markers --config APP.toml --out sheet.pdf`, \
its last page), take 15-20 photos of it flat on a table at the size this app captures (near the edges and \
corners of the image, turned left, right, up and down), then \
`surgnav calibrate camera --images DIR --board charuco:7x5:30:22.5:DICT_4X4_50 --out webcam.json` \
(the board text is printed under the board) and start this app with --intrinsics webcam.json. \
The live alternative: `surgnav camera-calibration start --device ID --wait` while you show the board, \
then `surgnav camera-calibration accept --device ID`. \
To try it uncalibrated, give --hfov-deg DEG (the camera's horizontal field of view, about 60 for a laptop camera)";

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
    /// proto/sequence/FORMAT.md) or an MCAP recording (`surgnav record`, a file), each frame
    /// sent with its recorded pose.
    #[arg(long, conflicts_with_all = ["sim", "webcam"])]
    replay: Option<PathBuf>,
    /// Which headset of a recording with several to replay (its device id).
    #[arg(long, requires = "replay")]
    replay_device: Option<String>,
    /// Camera: a V4L2 webcam (e.g. /dev/video0), for bench tests without a
    /// headset. A webcam has no pose: frames go out with identity
    /// hmd_from_camera. Give its intrinsics with --intrinsics or --hfov-deg.
    #[arg(long, conflicts_with = "sim")]
    webcam: Option<PathBuf>,
    /// Camera: a HoloLens 2 running hl2ss (its Unity sample, or the standalone app) at this
    /// host: the PV camera with its pose, H264, realtime acquisition (README: "A HoloLens 2
    /// through hl2ss").
    #[arg(long, value_name = "HOST", conflicts_with_all = ["sim", "webcam", "replay"])]
    hl2ss: Option<String>,
    /// The PV format asked of hl2ss, WIDTHxHEIGHT@FPS (1920x1080, 1280x720, 760x428, … at 30,
    /// 15 or 5 fps).
    #[arg(long, default_value = "1280x720@30", requires = "hl2ss")]
    hl2ss_format: surgnav_hmd::hl2ss::wire::PvFormat,
    /// hl2ss's ports: remote configuration, PV, Unity message queue.
    #[arg(long, value_delimiter = ',', default_values_t = [3809u16, 3810, 3816])]
    hl2ss_ports: Vec<u16>,
    /// The webcam's calibration file (`{"intrinsics": …, "distortion": …}`, as `surgnav
    /// calibrate camera` writes it).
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
    /// Application configuration (APP.toml): the --sim scene (markers, bodies, tools) and
    /// what the display draws (models, landmarks, trajectories, tools).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Where the overlay is shown: none (a headless streamer), window (video see-through on a
    /// desktop), openxr (a headset's OpenXR runtime; build with the feature `openxr`) or hl2ss
    /// (hl2ss's Unity sample on the HoloLens given by --hl2ss, through its port 3816).
    #[arg(long, value_enum, default_value_t = DisplayArg::None)]
    display: DisplayArg,
    /// How --display window pairs camera frames and updates: synchronised (each frame with
    /// the update that answered it, from its pose: no swimming, one pipeline latency behind)
    /// or low-latency (newest frame, newest update, pose predicted to the display time).
    #[arg(long, value_enum, default_value_t = TimingArg::Synchronised)]
    timing: TimingArg,
    /// The window's size, WIDTHxHEIGHT px; default: the camera's.
    #[arg(long, value_parser = parse_size)]
    window_size: Option<(u32, u32)>,
    /// Folder for screenshots (key `s`, or --screenshot-every-s): PNG and a JSON sidecar of
    /// what the frame showed.
    #[arg(long, default_value = ".")]
    screenshots: PathBuf,
    /// Also take a screenshot every this many seconds.
    #[arg(long)]
    screenshot_every_s: Option<f64>,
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

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum DisplayArg {
    None,
    Window,
    Openxr,
    Hl2ss,
}

#[derive(Clone, Copy, ValueEnum)]
enum TimingArg {
    Synchronised,
    LowLatency,
}

fn parse_size(text: &str) -> Result<(u32, u32), String> {
    let invalid = || format!("{text:?}: give WIDTHxHEIGHT in pixels, e.g. 1280x720");
    let (w, h) = text.split_once('x').ok_or_else(invalid)?;
    let (w, h): (u32, u32) = (
        w.parse().map_err(|_| invalid())?,
        h.parse().map_err(|_| invalid())?,
    );
    if w == 0 || h == 0 {
        return Err(invalid());
    }
    Ok((w, h))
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
    if cli.display == DisplayArg::Openxr {
        // Said before any camera is opened or anything connects.
        openxr_available()?;
    }
    let (server, fingerprint) = match (cli.pair, cli.server, cli.fingerprint) {
        (Some(pairing), _, _) => (pairing.server, pairing.fingerprint),
        (None, Some(server), Some(fingerprint)) => (server, fingerprint),
        _ => anyhow::bail!("give --pair, or --server with --fingerprint"),
    };
    if cli.display == DisplayArg::Hl2ss && cli.hl2ss.is_none() {
        anyhow::bail!(
            "--display hl2ss needs --hl2ss HOST (the HoloLens running hl2ss's Unity sample)"
        );
    }
    let [_, _, _] = cli.hl2ss_ports[..] else {
        anyhow::bail!(
            "--hl2ss-ports takes three ports, RC,PV,UMQ (e.g. 3809,3810,3816), got {:?}",
            cli.hl2ss_ports
        );
    };
    let hmd_clock = surgnav_hmd::HeadsetClock::new();
    let mut hl2ss_status = None;
    let source: Box<dyn CameraSource> = match (cli.sim, &cli.config, &cli.replay) {
        _ if cli.hl2ss.is_some() => {
            let host = cli.hl2ss.clone().unwrap_or_default();
            let mut options = surgnav_hmd::hl2ss::Hl2ssOptions::new(&host, cli.hl2ss_format);
            options.rc_port = cli.hl2ss_ports[0];
            options.pv_port = cli.hl2ss_ports[1];
            let source = surgnav_hmd::hl2ss::Hl2ssSource::open(options, hmd_clock)
                .with_context(|| format!("opening hl2ss at {host}"))?;
            hl2ss_status = Some(source.status());
            Box::new(source)
        }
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
        (Some(_), None, _) => anyhow::bail!("--sim needs --config APP.toml (the simulated scene)"),
        (_, _, Some(file)) if file.is_file() => Box::new(
            RecordingSource::open(file, cli.replay_device.as_deref(), cli.r#loop)
                .with_context(|| format!("opening the recording {}", file.display()))?,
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
                    "a webcam has no intrinsics of its own: give --intrinsics FILE or --hfov-deg DEG. {FIRST_RUN_CALIBRATION}"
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
            "give a camera: --replay FOLDER (frames.jsonl and PNG frames) or --replay FILE.mcap, --sim SCENARIO --config APP.toml, or --webcam /dev/videoN"
        ),
    };
    let uncalibrated = cli.webcam.is_some() && cli.intrinsics.is_none();
    if uncalibrated {
        tracing::warn!("uncalibrated webcam: {FIRST_RUN_CALIBRATION}");
    }
    let fps = cli.fps.or(source.frame_rate_hz()).unwrap_or(30.0);
    let token = std::fs::read_to_string(&cli.token_file)
        .with_context(|| format!("reading the device token {}", cli.token_file.display()))?
        .trim()
        .to_owned();
    let mut config = HeadsetConfig::new(server, fingerprint, token, cli.device_id);
    // The clock hl2ss's capture times were mapped onto.
    config.clock = hmd_clock;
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
    let streaming = Streaming {
        server,
        config,
        source,
        options,
    };
    match cli.display {
        DisplayArg::None => {
            let report = streaming.run(Arc::new(NoObserver), ctrl_c())?;
            print_report(&report);
            Ok(())
        }
        DisplayArg::Hl2ss => {
            let host = cli.hl2ss.clone().unwrap_or_default();
            let address =
                std::net::ToSocketAddrs::to_socket_addrs(&(host.as_str(), cli.hl2ss_ports[2]))
                    .with_context(|| format!("resolving {host}"))?
                    .next()
                    .with_context(|| format!("{host} has no address"))?;
            let application = match &cli.config {
                Some(path) => surgnav_config::load(path).map_err(|e| anyhow::anyhow!("{e}"))?,
                None => anyhow::bail!("--display hl2ss needs --config APP.toml (what to draw)"),
            };
            run_hl2ss(streaming, application, hl2ss_status, address)
        }
        DisplayArg::Window | DisplayArg::Openxr => {
            let display = Display {
                display: cli.display,
                timing: match cli.timing {
                    TimingArg::Synchronised => TimingMode::Synchronised,
                    TimingArg::LowLatency => TimingMode::LowLatency,
                },
                application: cli.config.clone(),
                window_size: cli.window_size,
                screenshots: cli.screenshots.clone(),
                screenshot_every_s: cli.screenshot_every_s,
                uncalibrated,
            };
            display.run(streaming)
        }
    }
}

/// Resolves on Ctrl-C (never, where no handler can be installed).
async fn ctrl_c() {
    if tokio::signal::ctrl_c().await.is_err() {
        std::future::pending::<()>().await;
    }
}

/// The streaming half of the app: source → server → updates.
struct Streaming {
    server: SocketAddr,
    config: HeadsetConfig,
    source: Box<dyn CameraSource>,
    options: StreamOptions,
}

impl Streaming {
    /// Streams until the source ends, a permanent refusal, or `shutdown`; on its own runtime.
    fn run(
        self,
        observer: Arc<dyn StreamObserver>,
        shutdown: impl std::future::Future<Output = ()>,
    ) -> anyhow::Result<StreamReport> {
        let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
        runtime.block_on(async {
            let bind: SocketAddr = if self.server.is_ipv6() {
                "[::]:0".parse()?
            } else {
                "0.0.0.0:0".parse()?
            };
            let endpoint = client_endpoint(bind).context("opening the QUIC endpoint")?;
            let report = stream_observed(
                &endpoint,
                self.config,
                self.source,
                self.options,
                observer,
                shutdown,
            )
            .await?;
            endpoint.wait_idle().await;
            Ok(report)
        })
    }
}

fn print_report(report: &StreamReport) {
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
}

/// The display half: the scene of the application, the display loop on the main thread, the
/// streaming on a thread of its own feeding it through latest-value cells.
struct Display {
    display: DisplayArg,
    timing: TimingMode,
    application: Option<PathBuf>,
    window_size: Option<(u32, u32)>,
    screenshots: PathBuf,
    screenshot_every_s: Option<f64>,
    uncalibrated: bool,
}

impl Display {
    fn run(self, streaming: Streaming) -> anyhow::Result<()> {
        let mut notes = Vec::new();
        let scene = match &self.application {
            Some(path) => {
                let application = surgnav_config::load(path).map_err(|e| anyhow::anyhow!("{e}"))?;
                let scene = SceneState::from_application(&application);
                for rejected in scene.rejected() {
                    tracing::warn!("not shown: {rejected}");
                }
                scene
            }
            None => {
                notes.push((
                    "no application (--config APP.toml): nothing to draw".to_owned(),
                    colours::AMBER,
                ));
                SceneState::new()
            }
        };
        if self.uncalibrated {
            notes.push((
                "uncalibrated camera (--hfov-deg): calibrate, then --intrinsics FILE".to_owned(),
                colours::AMBER,
            ));
        }
        let camera = streaming.source.camera().clone();
        let clock = streaming.config.clock;
        let inputs = SharedInputs::new();
        let shared = SeeThrough::new(camera.intrinsics, Arc::clone(&inputs));
        let frame_loop = FrameLoop::new(scene, inputs, Box::new(DisplayClock(clock)));
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let observer: Arc<dyn StreamObserver> = shared.clone();
        let network = std::thread::Builder::new()
            .name("surgnav-stream".into())
            .spawn(move || {
                streaming.run(observer, async {
                    tokio::select! {
                        _ = stopped => {}
                        () = ctrl_c() => {}
                    }
                })
            })
            .context("starting the streaming thread")?;
        let shown = match self.display {
            DisplayArg::Openxr => run_openxr(frame_loop),
            _ => {
                let mut view = SeeThroughView::new(shared, self.timing);
                view.notes = notes;
                let size_px = self
                    .window_size
                    .unwrap_or((camera.intrinsics.width_px(), camera.intrinsics.height_px()));
                let options = WindowOptions {
                    title: format!("surgnav: {} ({})", camera.name, self.timing.name()),
                    size_px,
                    screenshot_dir: self.screenshots.clone(),
                    screenshot_every_s: self.screenshot_every_s,
                    ..WindowOptions::default()
                };
                run_window_with(frame_loop, options, Box::new(view))
                    .map_err(|e| anyhow::anyhow!("the window: {e}"))
            }
        };
        // The display is gone: stop streaming (a send to a finished stream does nothing).
        let _ = stop.send(());
        let report = network
            .join()
            .map_err(|_| anyhow::anyhow!("the streaming thread panicked"))??;
        let frames = shown?;
        println!("frames shown {frames}");
        print_report(&report);
        Ok(())
    }
}

/// `--display hl2ss`: the display loop on this thread drawing through hl2ss's Unity sample, the
/// streaming on a thread of its own; the display stops (removing its holograms) when the
/// streaming does.
fn run_hl2ss(
    streaming: Streaming,
    application: surgnav_config::Application,
    world: Option<Arc<surgnav_hmd::hl2ss::Hl2ssStatus>>,
    address: SocketAddr,
) -> anyhow::Result<()> {
    let scene = SceneState::from_application(&application);
    let camera = streaming.source.camera().clone();
    let clock = streaming.config.clock;
    let inputs = SharedInputs::new();
    let shared = SeeThrough::new(camera.intrinsics, Arc::clone(&inputs));
    let frame_loop = FrameLoop::new(scene, inputs, Box::new(DisplayClock(clock)));
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let observer: Arc<dyn StreamObserver> = shared;
    let (display_gone, gone) = tokio::sync::oneshot::channel::<()>();
    let network = std::thread::Builder::new()
        .name("surgnav-stream".into())
        .spawn({
            let stop = Arc::clone(&stop);
            move || {
                let report = streaming.run(observer, async {
                    tokio::select! {
                        _ = gone => {}
                        () = ctrl_c() => {}
                    }
                });
                stop.store(true, std::sync::atomic::Ordering::Relaxed);
                report
            }
        })
        .context("starting the streaming thread")?;
    let options = surgnav_hmd::hl2ss::Hl2ssDisplayOptions::new(address);
    let shown =
        surgnav_hmd::hl2ss::run_hl2ss_display(frame_loop, &application, world, &options, &stop);
    // The display is gone (or never came): stop streaming.
    let _ = display_gone.send(());
    let report = network
        .join()
        .map_err(|_| anyhow::anyhow!("the streaming thread panicked"))??;
    let shown = shown?;
    println!(
        "display lists sent {}, commands {}, reconnects {}",
        shown.display_lists, shown.commands, shown.reconnects
    );
    print_report(&report);
    Ok(())
}

/// The OpenXR display: the renderer's stereo path on the system's runtime, eyes converted from
/// OpenXR's convention by `surgnav_hmd::frames`.
#[cfg(feature = "openxr")]
fn run_openxr(frame_loop: FrameLoop) -> anyhow::Result<u64> {
    surgnav_render::xr::run_openxr(
        frame_loop,
        surgnav_hmd::frames::hmd_from_opencv_camera_mm,
        surgnav_render::xr::XrOptions::default(),
    )
    .map_err(|e| anyhow::anyhow!("--display openxr: {e}"))
}

#[cfg(not(feature = "openxr"))]
fn run_openxr(_frame_loop: FrameLoop) -> anyhow::Result<u64> {
    openxr_available().map(|()| 0)
}

/// Whether `--display openxr` can run: this build has OpenXR, and the system has a loader and
/// a runtime (an instance can be created); otherwise the error says which is missing.
#[cfg(feature = "openxr")]
fn openxr_available() -> anyhow::Result<()> {
    surgnav_render::xr::create_instance()
        .map(drop)
        .map_err(|e| anyhow::anyhow!("--display openxr: {e}"))
}

#[cfg(not(feature = "openxr"))]
fn openxr_available() -> anyhow::Result<()> {
    anyhow::bail!(
        "this surgnav-hmd was built without OpenXR: build it with `cargo build -p surgnav-hmd --features openxr` for --display openxr"
    )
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
