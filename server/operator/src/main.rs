//! `surgnav`: the operator's command line (see the library's docs for the
//! command table).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;
use surgnav_config::Convention;
use surgnav_operator::cli::{
    CalibrateCameraArgs, CalibrateMethod, Cli, Command, CsvConvention, LensModelArg, PaperArg,
    PrintWhat, RecordingAction, RegisterArgs,
};
use surgnav_operator::{camera_images, offline, pose_file, print_sheet, recording, surface_file};
use surgnav_vision::image_calibration::{ImageCalibrationOptions, LensModel};

mod live;

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(&cli) {
        Ok(code) => code,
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

fn run(cli: &Cli) -> anyhow::Result<ExitCode> {
    match &cli.command {
        Command::Calibrate {
            method:
                CalibrateMethod::Pivot {
                    poses,
                    spin_poses,
                    body,
                    overrides,
                },
        } => {
            let pivot_poses = pose_file::read_poses(poses, body.as_deref())?;
            let spin = spin_poses
                .as_ref()
                .map(|p| pose_file::read_poses(p, body.as_deref()))
                .transpose()?;
            let report = offline::pivot(&pivot_poses, spin.as_deref(), overrides)?;
            if cli.json {
                // The text report carries the banner itself; JSON readers get it on stderr too.
                eprint!("{}", offline::overrides_banner(&report.overridden_gates));
            }
            print(cli.json, &report, offline::PivotReport::to_text)?;
        }
        Command::Calibrate {
            method: CalibrateMethod::Camera(args),
        } => calibrate_camera(args, cli.json)?,
        Command::Print {
            what:
                PrintWhat::Markers {
                    config,
                    out,
                    paper,
                    force,
                },
        } => {
            print_sheet::format_of(out)?;
            let app = surgnav_config::load(config).map_err(|e| anyhow::anyhow!("{e}"))?;
            let paper = match paper {
                PaperArg::A4 => print_sheet::Paper::A4,
                PaperArg::A3 => print_sheet::Paper::A3,
                PaperArg::Letter => print_sheet::Paper::Letter,
            };
            let sheet = print_sheet::layout(&app, paper)?;
            let written = print_sheet::write(&sheet, out, *force)?;
            for path in &written {
                println!("wrote {}", path.display());
            }
            println!(
                "{} markers and the ChArUco board{} on {} page(s): print at 100 % (actual size) and check the 100 mm scale bar with a ruler",
                app.markers.len(),
                if app.camera_calibration_board.is_some() {
                    ""
                } else {
                    " (the server's default: none is configured)"
                },
                sheet.pages.len()
            );
        }
        Command::Register(RegisterArgs {
            model,
            patient,
            targets,
            csv_coordinates,
            surface,
            mesh,
            initial,
        }) => {
            let convention = match csv_coordinates {
                CsvConvention::Lps => Convention::Lps,
                CsvConvention::Ras => Convention::Ras,
            };
            let read = |path: &PathBuf| {
                surgnav_config::read_points(path, convention).map_err(|e| anyhow::anyhow!("{e}"))
            };
            let targets = targets.as_ref().map(read).transpose()?.unwrap_or_default();
            let landmarks = match (model, patient) {
                (Some(m), Some(p)) => Some((read(m)?, read(p)?)),
                _ => None,
            };
            match (surface, mesh) {
                (Some(surface), Some(mesh)) => {
                    let traced = surface_file::read_traced_points(surface)?;
                    let mesh = surgnav_config::mesh::load_mesh(mesh)
                        .map_err(|e| anyhow::anyhow!("{e}"))?
                        .to_lps(convention);
                    let initial = initial
                        .as_ref()
                        .map(|p| surface_file::read_initial(p))
                        .transpose()?;
                    let report = offline::register_to_surface(
                        &mesh.positions_mm,
                        &mesh.triangles,
                        &traced,
                        initial,
                        landmarks
                            .as_ref()
                            .map(|(m, p)| (m.as_slice(), p.as_slice())),
                        &targets,
                    )?;
                    print(cli.json, &report, offline::SurfaceReport::to_text)?;
                }
                _ => {
                    let Some((model, patient)) = landmarks else {
                        anyhow::bail!(
                            "register needs --model and --patient, or --surface and --mesh"
                        );
                    };
                    let report = offline::register(&model, &patient, &targets)?;
                    print(cli.json, &report, offline::RegistrationReport::to_text)?;
                }
            }
        }
        Command::Recording { action } => match action {
            RecordingAction::Info { file } => {
                let report = recording::info(file)?;
                print(cli.json, &report, recording::RecordingInfoReport::to_text)?;
                if report.damaged.is_some() {
                    return Ok(ExitCode::FAILURE);
                }
            }
            RecordingAction::Export { file, device, out } => {
                let (device, frames) = recording::export(file, device.as_deref(), out)?;
                println!("{}: {frames} frames of headset {device}", out.display());
            }
            RecordingAction::Import {
                folder,
                device,
                out,
            } => {
                let frames = recording::import(folder, device, out)?;
                println!("{}: {frames} frames as headset {device}", out.display());
            }
        },
        server_command => {
            let runtime = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .context("starting the async runtime")?;
            return runtime.block_on(live::run(server_command, &cli.server, cli.json));
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn calibrate_camera(args: &CalibrateCameraArgs, json: bool) -> anyhow::Result<()> {
    let options = ImageCalibrationOptions {
        model: match args.model {
            LensModelArg::Pinhole => LensModel::Pinhole,
            LensModelArg::Radtan4 => LensModel::RadialTangential4,
            LensModelArg::Radtan5 => LensModel::RadialTangential5,
            LensModelArg::Rational => LensModel::Rational,
        },
        fix_aspect_ratio: args.fix_aspect_ratio,
        max_rms_px: args.max_rms_px,
        ..ImageCalibrationOptions::default()
    };
    let mut report = camera_images::calibrate_folder(&args.images, &args.board, &options)?;
    if let Some(out) = &args.out {
        camera_images::write_intrinsics_file(out, &report, args.force)?;
        report.written = Some(out.clone());
    }
    print(
        json,
        &report,
        camera_images::CameraCalibrationReport::to_text,
    )
}
