//! `surgnav-server`: the edge server and its offline tools.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use surgnav_server::auth::OperatorToken;
use surgnav_server::control::{self, ControlService};
use tracing::info;

#[derive(Parser)]
#[command(name = "surgnav-server", version, about = "surgnav edge server")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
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
        /// Where the server keeps its state (operator token, later
        /// calibrations, registrations, certificates).
        #[arg(long, default_value = "surgnav-state")]
        state_dir: PathBuf,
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
        Command::Serve {
            config,
            control_listen,
            state_dir,
        } => serve(&config, control_listen, &state_dir).map(|()| ExitCode::SUCCESS),
    }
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

fn serve(
    config: &std::path::Path,
    control_listen: SocketAddr,
    state_dir: &std::path::Path,
) -> anyhow::Result<()> {
    let application = surgnav_config::load(config).map_err(|e| anyhow::anyhow!("{e}"))?;
    let token = OperatorToken::load_or_create(&state_dir.join("operator.token"))?;
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async {
        let listener = tokio::net::TcpListener::bind(control_listen)
            .await
            .with_context(|| format!("binding the control service to {control_listen}"))?;
        info!(
            application = %application.name,
            control = %listener.local_addr()?,
            operator_token = %token.origin(),
            "surgnav-server ready; stop with Ctrl-C"
        );
        let shutdown = async {
            // If the signal handler cannot be installed, run until killed.
            if tokio::signal::ctrl_c().await.is_err() {
                std::future::pending::<()>().await;
            }
            info!("shutting down: draining control calls");
        };
        control::serve(
            listener,
            ControlService::new(application.name.clone()),
            token,
            shutdown,
        )
        .await
        .context("control service")
    })
}
