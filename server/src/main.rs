//! `surgnav-server`: the edge server and its offline tools.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use surgnav_core::stream::limits::StreamLimits;
use surgnav_server::auth::{DeviceToken, OperatorToken};
use surgnav_server::console::camera::{CameraTap, CameraViews};
use surgnav_server::console::{Console, ConsoleConfig};
use surgnav_server::control::{self, ControlService};
use surgnav_server::credentials::DeviceCredentials;
use surgnav_server::igtl;
use surgnav_server::pipeline::Pipeline;
use surgnav_server::recording::{self, Recorder, RecorderConfig, RecordingFactory};
use surgnav_server::session::proposals::ProposalBook;
use surgnav_server::session::{SessionConfig, SessionHub};
use surgnav_server::stream::{
    ServerIdentity, StreamConfig, StreamServer, pairing_string, server_endpoint,
};
use surgnav_vision::TrackerOptions;
use tokio_util::sync::CancellationToken;
use tracing::info;

#[derive(Parser)]
#[command(name = "surgnav-server", version, about = "surgnav edge server")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
// Parsed once at start: the size of `Serve`'s options costs nothing worth a box.
#[allow(clippy::large_enum_variant)]
enum Command {
    /// Application configuration files.
    Config {
        #[command(subcommand)]
        command: ConfigCommand,
    },
    /// Run the server for one surgical application.
    Serve {
        /// The application's configuration (TOML).
        #[arg(long)]
        config: PathBuf,
        /// Address of the operator's gRPC control service. Loopback by
        /// default: the server listens only where it is told to.
        #[arg(long, default_value = "127.0.0.1:7100")]
        control_listen: SocketAddr,
        /// Address of the operator's console in the browser (HTTPS with the server's
        /// certificate; log in with your name and the operator token). Loopback by default.
        #[arg(long, default_value = "127.0.0.1:7300")]
        console_listen: SocketAddr,
        /// Where the server keeps its state (operator and device tokens,
        /// the QUIC certificate, and each session's calibrations and
        /// registration in `sessions/<session>.json`).
        #[arg(long, default_value = "surgnav-state")]
        state_dir: PathBuf,
        /// Address of the QUIC headset endpoint (UDP). Loopback by default;
        /// give the OR network's address to serve headsets.
        #[arg(long, default_value = "127.0.0.1:7200")]
        quic_listen: SocketAddr,
        /// The token headsets join with; created in the state directory on
        /// first start. Copy it to each headset.
        #[arg(long)]
        device_token_file: Option<PathBuf>,
        /// Headsets connected at once.
        #[arg(long, default_value_t = StreamLimits::DEFAULT.max_headsets)]
        max_headsets: u32,
        /// Largest encoded camera frame, bytes.
        #[arg(long, default_value_t = StreamLimits::DEFAULT.max_frame_bytes)]
        max_frame_bytes: u32,
        /// Frame streams in flight per headset.
        #[arg(long, default_value_t = StreamLimits::DEFAULT.max_frames_in_flight)]
        max_frames_in_flight: u32,
        /// Smooth the poses headsets draw (One Euro filter). Calibration and
        /// registration always use the raw poses.
        #[arg(long)]
        display_smoothing: bool,
        /// A verified tool tip further than this from its landmark is
        /// flagged for re-calibration (mm).
        #[arg(long, default_value_t = SessionConfig::default().verification_tolerance_mm)]
        verification_tolerance_mm: f64,
        /// A calibration or capture fails when the bodies it needs are not
        /// seen for this long (s).
        #[arg(long, default_value_t = SessionConfig::default().wait_timeout_s)]
        step_timeout_s: f64,
        /// Serve OpenIGTLink (3D Slicer's OpenIGTLinkIF, PLUS clients) on this TCP address;
        /// `--igtl-listen` alone: 127.0.0.1:18944 (the port Slicer dials by default). Off
        /// unless given. What is published, under which names, and whether proposals are
        /// kept is the application file's `[openigtlink]` table.
        #[arg(long, num_args = 0..=1, default_missing_value = "127.0.0.1:18944")]
        igtl_listen: Option<SocketAddr>,
        /// Dial an OpenIGTLink server (a Slicer connector in server mode), HOST:PORT, and
        /// dial again whenever the connection drops. Off unless given.
        #[arg(long)]
        igtl_connect: Option<String>,
        /// Most OpenIGTLink transform sends per second to each peer.
        #[arg(long, default_value_t = 60.0)]
        igtl_rate_hz: f64,
        /// Serve one headset's camera frames as OpenIGTLink IMAGE (grey, 8 bit) on this TCP
        /// address; `--igtl-image-listen` alone: 127.0.0.1:18945 (PLUS's video port). Needs
        /// `--igtl-image-device`. Off unless given.
        #[arg(long, num_args = 0..=1, default_missing_value = "127.0.0.1:18945", requires = "igtl_image_device")]
        igtl_image_listen: Option<SocketAddr>,
        /// The headset (device id) whose camera frames `--igtl-image-listen` serves.
        #[arg(long)]
        igtl_image_device: Option<String>,
        /// Most IMAGE messages per second to each peer.
        #[arg(long, default_value_t = 10.0)]
        igtl_image_rate_hz: f64,
        /// Admit paired headsets only (`surgnav-server pair`): the shared device token
        /// then admits no one.
        #[arg(long)]
        require_paired: bool,
        /// Record from start to MCAP in this folder (one file per recording; the operator's
        /// `surgnav record start|stop` use it too). Without it, the operator's recordings go
        /// to `<state-dir>/recordings`.
        #[arg(long, value_name = "DIR")]
        record: Option<PathBuf>,
        /// A recording stops, with an alarm, when its file reaches this size (MiB).
        #[arg(long, value_name = "MIB")]
        record_budget_mib: Option<u64>,
        /// A recording stops, with an alarm, when the disk has less free space (MiB).
        #[arg(long, value_name = "MIB", default_value_t = 1024)]
        record_free_floor_mib: u64,
    },
    /// Pair a headset: a token of its own, bound to its device id (the server keeps its
    /// SHA-256 in the state directory). Prints the token once: put it in the headset's
    /// token file (`surgnav-hmd --token-file`). Pairing an id again replaces its token.
    Pair {
        /// The headset's device id (`surgnav-hmd --device-id`).
        #[arg(long)]
        device_id: String,
        #[arg(long, default_value = "surgnav-state")]
        state_dir: PathBuf,
        /// Write the token to this file (mode 0600) instead of printing it.
        #[arg(long)]
        token_out: Option<PathBuf>,
        /// Remove the pairing instead: the id's token stops working.
        #[arg(long)]
        remove: bool,
    },
    /// Write a synthetic headset camera sequence (frame-sequence folder).
    Sim(Box<surgnav_sim::cli::SimArgs>),
    /// Run the live pipeline over a recorded frame-sequence folder or an MCAP recording.
    Track {
        /// The application's configuration (TOML).
        #[arg(long)]
        config: PathBuf,
        /// The frame-sequence folder (frames.jsonl and its PNG frames).
        #[arg(
            long,
            required_unless_present = "recording",
            conflicts_with = "recording"
        )]
        frames: Option<PathBuf>,
        /// An MCAP recording (`serve --record`, `surgnav record start`): its frames go through
        /// the pipeline as they were received, and the updates are compared with the recorded
        /// ones (a summary of the pose differences per body).
        #[arg(long)]
        recording: Option<PathBuf>,
        /// The recorded headset to track (needed when the recording holds several).
        #[arg(long, requires = "recording")]
        device: Option<String>,
        /// Where to write the poses, one JSON line per frame and body.
        #[arg(long)]
        out: PathBuf,
        /// Also print where the time went: per stage (file load, decode, detect, pose,
        /// track, the pipeline's total) its p50, p90, p99, maximum and mean, ms.
        #[arg(long)]
        timings: bool,
    },
}

#[derive(Subcommand)]
enum ConfigCommand {
    /// Validate an application file and summarise what it describes.
    Check { file: PathBuf },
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
        Ok(code) => code,
        Err(error) => {
            eprintln!("error: {error:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::Config {
            command: ConfigCommand::Check { file },
        } => Ok(config_check(&file)),
        Command::Sim(args) => surgnav_sim::cli::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Track {
            config,
            frames,
            recording,
            device,
            out,
            timings,
        } => {
            let application = surgnav_config::load(&config).map_err(|e| anyhow::anyhow!("{e}"))?;
            let summary = match (&frames, &recording) {
                (Some(frames), _) => surgnav_server::track::track(&application, frames, &out)?,
                (None, Some(recording)) => {
                    let replay = surgnav_server::track::track_recording(
                        &application,
                        recording,
                        device.as_deref(),
                        &out,
                    )?;
                    print!("{}", replay.comparison.to_text());
                    replay.summary
                }
                (None, None) => anyhow::bail!("give --frames or --recording"),
            };
            println!(
                "{}: {} frames, {} failed",
                out.display(),
                summary.frames,
                summary.frames_failed
            );
            for (body, tracked) in &summary.tracked {
                println!(
                    "  {body}: tracked in {tracked} of {} frames",
                    summary.frames
                );
            }
            if timings {
                print!("{}", summary.timings_table());
            }
            Ok(if summary.frames_failed == 0 {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            })
        }
        Command::Serve {
            config,
            control_listen,
            console_listen,
            state_dir,
            quic_listen,
            device_token_file,
            max_headsets,
            max_frame_bytes,
            max_frames_in_flight,
            display_smoothing,
            verification_tolerance_mm,
            step_timeout_s,
            igtl_listen,
            igtl_connect,
            igtl_rate_hz,
            igtl_image_listen,
            igtl_image_device,
            igtl_image_rate_hz,
            require_paired,
            record,
            record_budget_mib,
            record_free_floor_mib,
        } => {
            let limits = StreamLimits {
                max_headsets,
                max_frame_bytes,
                max_frames_in_flight,
                ..StreamLimits::DEFAULT
            };
            let device_token_file =
                device_token_file.unwrap_or_else(|| state_dir.join("device.token"));
            const MIB: u64 = 1024 * 1024;
            let record_from_start = record.is_some();
            let mut recorder =
                RecorderConfig::new(record.unwrap_or_else(|| state_dir.join("recordings")));
            recorder.budget_bytes = record_budget_mib.map(|m| m.saturating_mul(MIB));
            recorder.free_space_floor_bytes = record_free_floor_mib.saturating_mul(MIB);
            serve(Serve {
                recorder,
                record_from_start,
                config,
                control_listen,
                console_listen,
                state_dir,
                quic_listen,
                device_token_file,
                limits,
                display_smoothing,
                require_paired,
                session: SessionConfig {
                    verification_tolerance_mm,
                    wait_timeout_s: step_timeout_s,
                    ..SessionConfig::default()
                },
                igtl_listen,
                igtl_connect,
                igtl_rate_hz,
                igtl_image: igtl_image_listen.zip(igtl_image_device),
                igtl_image_rate_hz,
            })
            .map(|()| ExitCode::SUCCESS)
        }
        Command::Pair {
            device_id,
            state_dir,
            token_out,
            remove,
        } => pair(&device_id, state_dir, token_out.as_deref(), remove),
    }
}

fn pair(
    device_id: &str,
    state_dir: PathBuf,
    token_out: Option<&std::path::Path>,
    remove: bool,
) -> anyhow::Result<ExitCode> {
    let credentials = DeviceCredentials::new(state_dir, false);
    if remove {
        let removed = credentials.unpair(device_id)?;
        println!(
            "{device_id}: {}",
            if removed {
                "unpaired; its token no longer admits it"
            } else {
                "was not paired"
            }
        );
        return Ok(ExitCode::SUCCESS);
    }
    let now_unix_ms =
        u64::try_from(surgnav_proto::clock::UnixClock::new().now_ns() / 1_000_000).unwrap_or(0);
    let issued = credentials.pair(device_id, now_unix_ms)?;
    if issued.replaced {
        eprintln!("{device_id}: paired again; its earlier token no longer admits it");
    }
    match token_out {
        Some(path) => {
            surgnav_server::state_dir::write_atomic(
                path,
                format!("{}\n", issued.token).as_bytes(),
                surgnav_server::state_dir::Access::Private,
            )
            .with_context(|| format!("writing the token to {}", path.display()))?;
            println!(
                "{device_id}: paired; its token is in {} (give it to the headset: surgnav-hmd --device-id {device_id} --token-file FILE)",
                path.display()
            );
        }
        None => println!("{}", issued.token),
    }
    Ok(ExitCode::SUCCESS)
}

fn config_check(file: &std::path::Path) -> ExitCode {
    match surgnav_config::load(file) {
        Ok(application) => {
            println!("{}: ok", file.display());
            println!("{}", application.summary());
            ExitCode::SUCCESS
        }
        Err(error) => {
            eprintln!("{error}");
            ExitCode::FAILURE
        }
    }
}

struct Serve {
    recorder: RecorderConfig,
    record_from_start: bool,
    config: PathBuf,
    control_listen: SocketAddr,
    console_listen: SocketAddr,
    state_dir: PathBuf,
    quic_listen: SocketAddr,
    device_token_file: PathBuf,
    limits: StreamLimits,
    display_smoothing: bool,
    require_paired: bool,
    session: SessionConfig,
    igtl_listen: Option<SocketAddr>,
    igtl_connect: Option<String>,
    igtl_rate_hz: f64,
    /// Where to serve IMAGE, and of which headset.
    igtl_image: Option<(SocketAddr, String)>,
    igtl_image_rate_hz: f64,
}

fn serve(args: Serve) -> anyhow::Result<()> {
    let application = surgnav_config::load(&args.config).map_err(|e| anyhow::anyhow!("{e}"))?;
    let tracker_options = TrackerOptions::default();
    // Fail at start-up, not per headset, if the application cannot be tracked.
    Pipeline::new(&application, tracker_options.clone())?;
    // Held until the process ends: one server per state directory.
    let _state = surgnav_server::state_dir::StateLock::acquire(&args.state_dir)?;
    let token = OperatorToken::load_or_create(&args.state_dir.join("operator.token"))?;
    let device_token = DeviceToken::load_or_create(&args.device_token_file)?;
    let identity = ServerIdentity::load_or_create(&args.state_dir)?;
    let fingerprint = identity.fingerprint();
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async {
        let listener = tokio::net::TcpListener::bind(args.control_listen)
            .await
            .with_context(|| format!("binding the control service to {}", args.control_listen))?;
        let endpoint = server_endpoint(args.quic_listen, &identity, &args.limits)
            .with_context(|| format!("binding the headset endpoint to {}", args.quic_listen))?;
        let quic_address = endpoint.local_addr()?;
        let mut stream_config = StreamConfig::new(application.name.clone(), device_token.clone());
        stream_config.limits = args.limits;
        stream_config.credentials = Some(std::sync::Arc::new(DeviceCredentials::new(
            args.state_dir.clone(),
            args.require_paired,
        )));
        // Sessions keep their calibrations and registration in the state
        // directory; the default session resumes from its file. A file the disk will not
        // give back (a permission, an I/O error) stops the start here: starting empty would
        // hide what it holds from the operator.
        surgnav_server::session::store::SessionStore::new(&args.state_dir)
            .check_readable(&stream_config.default_session)
            .context("refusing to start: the session file cannot be read (nothing was changed; fix the cause and start again)")?;
        surgnav_server::devices::DeviceRegistry::check_readable(&args.state_dir)
            .context("refusing to start: a device file cannot be read (nothing was changed; fix the cause and start again)")?;
        let hub = SessionHub::new(
            std::sync::Arc::new(application.clone()),
            args.session,
            tracker_options,
            args.display_smoothing,
            Some(&args.state_dir),
            &stream_config.default_session,
        );
        hub.spawn_ticker(std::time::Duration::from_millis(250));
        for alarm in hub.startup_alarms() {
            eprintln!("ALARM: {alarm}");
        }
        let stop = CancellationToken::new();
        let proposals = std::sync::Arc::new(ProposalBook::new());
        let mut recorder_config = args.recorder.clone();
        recorder_config.meta.application =
            Some(recording::application_record(hub.application_digest()));
        let recorder = Recorder::new(recorder_config, hub.clock()).with_sessions(hub.clone());
        if args.record_from_start {
            let path = recorder.start()?;
            println!("recording: {}", path.display());
        }
        let mut igtl = start_igtl(&args, &hub, &proposals, &recorder, &stop).await?;
        // The recorder sees every frame the pipeline takes, the image tap those it publishes;
        // the console's camera view keeps one when a viewer asks.
        let camera_views = CameraViews::new();
        let streaming = match &args.igtl_image {
            Some((address, device_id)) => {
                let (tap, frames) = igtl::image::ImageTap::new(hub.clone(), device_id.clone());
                igtl.push(
                    start_igtl_images(*address, device_id, frames, &args, &hub, &stop).await?,
                );
                StreamServer::new(
                    stream_config,
                    CameraTap::new(
                        RecordingFactory::new(tap, recorder.clone()),
                        camera_views.clone(),
                    ),
                )
            }
            None => StreamServer::new(
                stream_config,
                CameraTap::new(
                    RecordingFactory::new(hub.clone(), recorder.clone()),
                    camera_views.clone(),
                ),
            ),
        }
        .with_commands(std::sync::Arc::new(hub.clone()));
        let console = start_console(
            &args,
            Console::new(hub.clone(), token.clone(), ConsoleConfig::default())
                .with_state_dir(&args.state_dir)
                .with_streaming(streaming.handle())
                .with_recorder(recorder.clone())
                .with_camera_views(camera_views),
            &identity,
            &stop,
        )
        .await?;
        let service = ControlService::new(application.name.clone())
            .with_streaming(streaming.handle(), fingerprint)
            .with_sessions(hub)
            .with_proposals(proposals)
            .with_recorder(recorder.clone());
        // Installed before the server says it is ready (see `stop_requested`).
        let stop_signal = stop_requested();
        println!("certificate sha256: {fingerprint}");
        println!("pairing: {}", pairing_string(quic_address, fingerprint));
        info!(
            application = %application.name,
            control = %listener.local_addr()?,
            headsets = %quic_address,
            operator_token = %token.origin(),
            device_token = %device_token.origin(),
            "surgnav-server ready; stop with Ctrl-C"
        );
        let signal = stop.clone();
        tokio::spawn(async move {
            stop_signal.await;
            info!("shutting down: draining headsets and control calls");
            signal.cancel();
        });
        let headsets = tokio::spawn(streaming.run(endpoint, stop.clone().cancelled_owned()));
        let control = control::serve(
            listener,
            service,
            token,
            identity.control_tls_config()?,
            stop.clone().cancelled_owned(),
        )
        .await;
        stop.cancel();
        headsets.await.context("headset endpoint")?;
        console.await.context("console")?;
        for task in igtl {
            task.await.context("OpenIGTLink")?;
        }
        if recorder.is_recording() {
            let status = recorder.stop()?;
            if let Some(path) = &status.path {
                info!(path = %path.display(), frames = status.frames, "recording finished");
            }
        }
        control.context("control service")
    })
}

/// The operator's console in the browser, on `--console-listen`, until `stop`.
async fn start_console(
    args: &Serve,
    console: Console,
    identity: &ServerIdentity,
    stop: &CancellationToken,
) -> anyhow::Result<tokio::task::JoinHandle<()>> {
    let listener = tokio::net::TcpListener::bind(args.console_listen)
        .await
        .with_context(|| format!("binding the console to {}", args.console_listen))?;
    info!(
        console = %format!("https://{}/", listener.local_addr()?),
        "operator console ready (the browser trusts the certificate by its sha256, printed as `certificate sha256:`)"
    );
    let tls = identity.control_tls_config()?;
    let stop = stop.clone();
    Ok(tokio::spawn(async move {
        if let Err(e) =
            surgnav_server::console::serve(listener, console, &tls, stop.cancelled_owned()).await
        {
            tracing::error!("console: {e}");
        }
    }))
}

/// The OpenIGTLink listener and outgoing connection the command line asks for (none by
/// default), publishing the default session.
async fn start_igtl(
    args: &Serve,
    hub: &SessionHub,
    proposals: &std::sync::Arc<ProposalBook>,
    recorder: &Recorder,
    stop: &CancellationToken,
) -> anyhow::Result<Vec<tokio::task::JoinHandle<()>>> {
    let mut tasks = Vec::new();
    if args.igtl_listen.is_none() && args.igtl_connect.is_none() {
        return Ok(tasks);
    }
    let options = igtl::IgtlOptions {
        rate_hz: args.igtl_rate_hz,
        recorder: Some(recorder.clone()),
        ..igtl::IgtlOptions::default()
    };
    if let Some(address) = args.igtl_listen {
        let listener = tokio::net::TcpListener::bind(address)
            .await
            .with_context(|| format!("binding the OpenIGTLink listener to {address}"))?;
        let context = igtl::session_context(hub, proposals.clone(), &options, stop.clone())?;
        let names = igtl::application_names(hub.application())?;
        if !names.left_out.is_empty() {
            tracing::warn!(
                left_out = ?names.left_out,
                "OpenIGTLink: these default names do not fit 20 bytes and are not published; name their frames in the application's [openigtlink] table"
            );
        }
        info!(
            address = %listener.local_addr()?,
            transforms = ?names.all(),
            proposals = context.proposals.is_some(),
            "OpenIGTLink server ready (3D Slicer: OpenIGTLinkIF, client connector to this port)"
        );
        tasks.push(tokio::spawn(igtl::serve(
            listener,
            context,
            igtl::DEFAULT_MAX_CLIENTS,
            stop.clone(),
        )));
    }
    if let Some(address) = args.igtl_connect.clone() {
        let options = igtl::IgtlOptions {
            initial_version: 2,
            ..options
        };
        let context = igtl::session_context(hub, proposals.clone(), &options, stop.clone())?;
        tasks.push(tokio::spawn(igtl::connect(
            address,
            context,
            std::time::Duration::from_secs(1),
            stop.clone(),
        )));
    }
    Ok(tasks)
}

/// The OpenIGTLink IMAGE listener: `device_id`'s camera frames, at most
/// `--igtl-image-rate-hz` to each client.
async fn start_igtl_images(
    address: SocketAddr,
    device_id: &str,
    frames: tokio::sync::watch::Receiver<Option<surgnav_core::frame::CameraFrame>>,
    args: &Serve,
    hub: &SessionHub,
    stop: &CancellationToken,
) -> anyhow::Result<tokio::task::JoinHandle<()>> {
    let rate_hz = args.igtl_image_rate_hz;
    anyhow::ensure!(
        rate_hz.is_finite() && rate_hz > 0.0,
        "--igtl-image-rate-hz {rate_hz}: must be a positive number"
    );
    let min_interval = std::time::Duration::from_secs_f64(1.0 / rate_hz);
    let listener = tokio::net::TcpListener::bind(address)
        .await
        .with_context(|| format!("binding the OpenIGTLink image listener to {address}"))?;
    let published = igtl::image::spawn_image_publisher(
        frames,
        igtl::image::DEVICE_NAME.to_owned(),
        min_interval,
        stop.clone(),
    );
    let context = std::sync::Arc::new(igtl::PeerContext {
        session_id: hub.default_session().to_owned(),
        published,
        proposals: None,
        registration_name: String::new(),
        min_interval,
        write_timeout: igtl::DEFAULT_WRITE_TIMEOUT,
        max_body_bytes: igtl::DEFAULT_MAX_BODY_BYTES,
        initial_version: 1,
        clock: hub.clock(),
        recorder: None,
    });
    info!(
        address = %listener.local_addr()?,
        headset = device_id,
        image = igtl::image::DEVICE_NAME,
        rate_hz,
        "OpenIGTLink image server ready"
    );
    Ok(tokio::spawn(igtl::serve(
        listener,
        context,
        igtl::DEFAULT_MAX_CLIENTS,
        stop.clone(),
    )))
}

/// Ctrl-C, or SIGTERM (how systemd stops the service). The handlers are installed when this
/// is called, not when the future is first polled, so a signal that comes the moment the
/// server says it is ready stops it cleanly instead of killing it. If no handler can be
/// installed, never: the server then runs until killed.
fn stop_requested() -> impl std::future::Future<Output = ()> {
    #[cfg(unix)]
    let mut terminate =
        tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
    #[cfg(unix)]
    let mut interrupt =
        tokio::signal::unix::signal(tokio::signal::unix::SignalKind::interrupt()).ok();
    async move {
        #[cfg(unix)]
        {
            let terminate = async {
                match terminate.as_mut() {
                    Some(stream) => {
                        stream.recv().await;
                    }
                    None => std::future::pending::<()>().await,
                }
            };
            let interrupt = async {
                match interrupt.as_mut() {
                    Some(stream) => {
                        stream.recv().await;
                    }
                    None => std::future::pending::<()>().await,
                }
            };
            tokio::select! {
                () = interrupt => {}
                () = terminate => {}
            }
        }
        #[cfg(not(unix))]
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    }
}
