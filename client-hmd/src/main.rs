//! `surgnav-hmd`: the headset thin client, here as a headless streamer
//! (a replay folder as its camera) for tests, benchmarks and the demo.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use clap::{Parser, ValueEnum};
use surgnav_hmd::client::{HeadsetConfig, client_endpoint};
use surgnav_hmd::encode::Encoding;
use surgnav_hmd::runner::{StreamOptions, stream};
use surgnav_hmd::source::ReplaySource;
use surgnav_hmd::{Fingerprint, Pairing};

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
    /// Stable id of this device (used to resume its place).
    #[arg(long, default_value = "surgnav-hmd")]
    device_id: String,
    /// Session to join; empty: the server's default.
    #[arg(long, default_value = "")]
    session: String,
    /// Camera: a frame-sequence folder (camera.json and PNG frames).
    #[arg(long)]
    replay: Option<PathBuf>,
    /// Run a simulated headset (synthetic camera).
    #[arg(long)]
    sim: bool,
    /// Replay the folder in a loop.
    #[arg(long)]
    r#loop: bool,
    #[arg(long, default_value_t = 30.0)]
    fps: f64,
    #[arg(long, value_enum, default_value_t = EncodingArg::Jpeg)]
    encoding: EncodingArg,
    #[arg(long, default_value_t = 90)]
    jpeg_quality: u8,
    /// Stop after this many frames.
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
    if cli.sim {
        anyhow::bail!(
            "--sim needs the synthetic headset camera (surgnav-sim), which is not built into this client yet; use --replay FOLDER"
        );
    }
    let folder = cli
        .replay
        .context("give a camera: --replay FOLDER (camera.json and PNG frames)")?;
    let source = ReplaySource::open(&folder, cli.r#loop)?;
    let token = std::fs::read_to_string(&cli.token_file)
        .with_context(|| format!("reading the device token {}", cli.token_file.display()))?
        .trim()
        .to_owned();
    let mut config = HeadsetConfig::new(server, fingerprint, token, cli.device_id);
    config.session_id = cli.session;
    let encoding = match cli.encoding {
        EncodingArg::Raw => Encoding::RawGray,
        EncodingArg::Jpeg => Encoding::Jpeg {
            quality: cli.jpeg_quality,
        },
    };
    let options = StreamOptions {
        fps: cli.fps,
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
        let report = stream(&endpoint, config, Box::new(source), options, shutdown).await?;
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
