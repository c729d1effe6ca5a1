//! `surgnav`: the operator's command line.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use surgnav_config::Convention;
use surgnav_operator::{offline, pose_file};
use surgnav_proto::v1;

#[derive(Parser)]
#[command(name = "surgnav", version, about = "surgnav operator command line")]
struct Cli {
    /// Print results as JSON instead of text.
    #[arg(long, global = true)]
    json: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Offline tool calibration from a pose file.
    Calibrate {
        #[command(subcommand)]
        method: CalibrateMethod,
    },
    /// Offline paired-point registration from two point files (matched by name).
    Register {
        /// Model landmarks in image space (.mrk.json, .fcsv, or .csv `name,x_mm,y_mm,z_mm`).
        #[arg(long)]
        model: PathBuf,
        /// The same landmarks as touched on the patient (same formats).
        #[arg(long)]
        patient: PathBuf,
        /// Targets in image space for predicted TRE (same formats).
        #[arg(long)]
        targets: Option<PathBuf>,
        /// Convention of coordinates in plain .csv point files.
        #[arg(long, value_enum, default_value = "lps")]
        csv_coordinates: CsvConvention,
    },
    /// Ask a running server who it is.
    ServerInfo {
        #[command(flatten)]
        server: ServerArgs,
    },
}

#[derive(Subcommand)]
enum CalibrateMethod {
    /// Pivot calibration (tip offset), optionally followed by spin calibration (shaft axis).
    Pivot {
        /// Poses of the tool pivoting about its tip (.csv/.txt 16 numbers a line, or .jsonl).
        #[arg(long)]
        poses: PathBuf,
        /// Poses of the tool spinning about its shaft with the tip in the pivot.
        #[arg(long)]
        spin_poses: Option<PathBuf>,
        /// For .jsonl objects that name a body: use only this body's lines.
        #[arg(long)]
        body: Option<String>,
    },
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum CsvConvention {
    Lps,
    Ras,
}

#[derive(clap::Args)]
struct ServerArgs {
    /// Address of the server's control service.
    #[arg(long, default_value = "127.0.0.1:7100")]
    server: String,
    /// File holding the operator token (the server creates it in its state directory).
    #[arg(long, default_value = "surgnav-state/operator.token")]
    token_file: PathBuf,
    /// The server's certificate (DER or PEM), the only one trusted; by
    /// default `quic-cert.der` beside the token file (the server's state
    /// directory).
    #[arg(long)]
    server_cert: Option<PathBuf>,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(&cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("error: {error:#}");
            ExitCode::FAILURE
        }
    }
}

fn print<T: serde::Serialize>(
    json: bool,
    report: &T,
    text: impl FnOnce(&T) -> String,
) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(report)?);
    } else {
        print!("{}", text(report));
    }
    Ok(())
}

fn run(cli: &Cli) -> anyhow::Result<()> {
    match &cli.command {
        Command::Calibrate {
            method:
                CalibrateMethod::Pivot {
                    poses,
                    spin_poses,
                    body,
                },
        } => {
            let pivot_poses = pose_file::read_poses(poses, body.as_deref())?;
            let spin = spin_poses
                .as_ref()
                .map(|p| pose_file::read_poses(p, body.as_deref()))
                .transpose()?;
            let report = offline::pivot(&pivot_poses, spin.as_deref())?;
            print(cli.json, &report, offline::PivotReport::to_text)
        }
        Command::Register {
            model,
            patient,
            targets,
            csv_coordinates,
        } => {
            let convention = match csv_coordinates {
                CsvConvention::Lps => Convention::Lps,
                CsvConvention::Ras => Convention::Ras,
            };
            let read = |path: &PathBuf| {
                surgnav_config::read_points(path, convention).map_err(|e| anyhow::anyhow!("{e}"))
            };
            let targets = targets.as_ref().map(read).transpose()?.unwrap_or_default();
            let report = offline::register(&read(model)?, &read(patient)?, &targets)?;
            print(cli.json, &report, offline::RegistrationReport::to_text)
        }
        Command::ServerInfo { server } => {
            let info = server_info(server)?;
            let report = serde_json::json!({
                "server_version": info.server_version,
                "protocol_version": info.protocol_version,
                "application_name": info.application_name,
                "certificate_sha256": info.certificate_sha256,
            });
            print(cli.json, &report, |_| {
                format!(
                    "server {} (protocol v{}), application: {}\ncertificate SHA-256: {}\n",
                    info.server_version,
                    info.protocol_version,
                    info.application_name,
                    if info.certificate_sha256.is_empty() {
                        "none"
                    } else {
                        &info.certificate_sha256
                    }
                )
            })
        }
    }
}

fn server_info(server: &ServerArgs) -> anyhow::Result<v1::ServerInfo> {
    let token = std::fs::read_to_string(&server.token_file)
        .with_context(|| format!("reading the operator token {}", server.token_file.display()))?;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    runtime.block_on(async {
        let cert_path = server.server_cert.clone().unwrap_or_else(|| {
            server
                .token_file
                .parent()
                .unwrap_or(std::path::Path::new("."))
                .join("quic-cert.der")
        });
        let certificate = std::fs::read(&cert_path).with_context(|| {
            format!("reading the server certificate {}", cert_path.display())
        })?;
        let mut client = surgnav_proto::control_client::connect(&server.server, &certificate)
            .await
            .with_context(|| format!("connecting to {} over TLS", server.server))?;
        let mut request = tonic::Request::new(v1::GetServerInfoRequest {});
        let value = format!("Bearer {}", token.trim())
            .parse()
            .context("the operator token holds characters a header cannot carry")?;
        request.metadata_mut().insert("authorization", value);
        let info = client
            .get_server_info(request)
            .await
            .map_err(|status| anyhow::anyhow!("{}: {}", status.code(), status.message()))?;
        Ok(info.into_inner())
    })
}
