//! `surgnav-eval`: the published framework's experiments on the synthetic headset camera,
//! ours beside the published method on the same frames; tables as text, CSV per table.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::Parser;
use surgnav_eval::params::EvalParams;
use surgnav_eval::report::Table;
use surgnav_eval::{catheter, paper, protocols, rib, tables};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Suite {
    /// The paper's tables: calibration, registration, catheter placement, rib incisions.
    Paper,
    /// Whole-pipeline measurements against their targets: calibration protocols,
    /// registration, TRE prediction.
    CalibrationProtocols,
    /// Only the TRE prediction study (predicted against measured TRE over
    /// `--prediction-trials` random landmark sessions).
    RegistrationPrediction,
    /// 6-point paired-point registration against the same refined by `--traced-points`
    /// traced skin points (surface registration), same frames.
    RegistrationSurface,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Experiment {
    Calibration,
    Registration,
    Catheter,
    Rib,
}

/// Runs the SurgNavAR experiments on the synthetic headset camera and prints the tables.
#[derive(Debug, Parser)]
#[command(name = "surgnav-eval", version)]
struct Args {
    /// Which set of tables.
    #[arg(long, value_enum, default_value = "paper")]
    suite: Suite,
    /// With `--suite paper`: only these experiments (comma-separated). Registration and the
    /// catheter use the calibration's pivot and calibrator trials, and run them if needed.
    #[arg(long, value_enum, value_delimiter = ',')]
    only: Option<Vec<Experiment>>,
    /// Folder for the CSV files and `report.md` (created).
    #[arg(long, default_value = "eval-out")]
    out: PathBuf,
    /// With `--suite calibration-protocols`: random registration trials of the TRE
    /// prediction study.
    #[arg(long, default_value_t = 100)]
    prediction_trials: usize,
    /// With `--suite calibration-protocols`: frames per second of the prediction study's
    /// landmark captures.
    #[arg(long, default_value_t = 2.5)]
    prediction_landmark_fps: f64,
    /// With the prediction study: standard uncertainty of the camera's focal length the
    /// first-order prediction assumes, percent (the headset's factory calibration accuracy);
    /// default: the size of the error model's `--focal-error-pct`, the factory error it
    /// simulates.
    #[arg(long)]
    prediction_focal_sigma_pct: Option<f64>,
    /// With the prediction study: standard uncertainty of each principal-point coordinate the
    /// first-order prediction assumes, px; default: the size of `--principal-point-error-px`.
    #[arg(long)]
    prediction_principal_point_sigma_px: Option<f64>,
    /// With `--suite registration-surface`: skin points traced per repetition.
    #[arg(long, default_value_t = 200)]
    traced_points: usize,
    #[command(flatten)]
    params: EvalParams,
}

fn prediction(args: &Args) -> anyhow::Result<Table> {
    let focal_sigma_pct = args
        .prediction_focal_sigma_pct
        .unwrap_or(args.params.focal_error_pct.abs());
    anyhow::ensure!(
        focal_sigma_pct.is_finite() && focal_sigma_pct >= 0.0,
        "--prediction-focal-sigma-pct must be a finite percentage ≥ 0, got {focal_sigma_pct}"
    );
    let principal_point_sigma_px = args
        .prediction_principal_point_sigma_px
        .unwrap_or(args.params.principal_point_error_px.abs());
    anyhow::ensure!(
        principal_point_sigma_px.is_finite() && principal_point_sigma_px >= 0.0,
        "--prediction-principal-point-sigma-px must be finite and ≥ 0, got {principal_point_sigma_px}"
    );
    let study = protocols::prediction_study(
        &args.params,
        args.prediction_trials,
        args.prediction_landmark_fps,
        focal_sigma_pct / 100.0,
        principal_point_sigma_px,
    )?;
    Ok(protocols::prediction_table(&study))
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let start = Instant::now();
    let p = &args.params;
    let mut out: Vec<Table> = Vec::new();
    match args.suite {
        Suite::Paper => {
            let wanted = |e: Experiment| args.only.as_ref().is_none_or(|o| o.contains(&e));
            let mut cells = Vec::new();
            if wanted(Experiment::Calibration) {
                cells = surgnav_eval::calibration::default_cells();
                cells.extend(tables::multi_marker_cells());
            } else if wanted(Experiment::Registration) || wanted(Experiment::Catheter) {
                cells = vec![tables::registration_pivot_cell()];
            }
            let calibration = tables::run_calibration(p, &cells);
            if wanted(Experiment::Calibration) {
                out.extend(tables::calibration_tables(p, &calibration));
            }
            let mut registration = None;
            if wanted(Experiment::Registration) || wanted(Experiment::Catheter) {
                let run = tables::run_registration(
                    p,
                    &calibration.pivot_tip_errors(surgnav_eval::scenes::Headset::Hl2),
                )?;
                if wanted(Experiment::Registration) {
                    out.extend(tables::registration_tables(p, &run));
                }
                registration = Some(run);
            }
            if wanted(Experiment::Catheter) {
                if let Some(reg) = &registration {
                    let run = catheter::run(p, reg)?;
                    out.extend(catheter::tables(p, &run));
                }
            }
            if wanted(Experiment::Rib) {
                let run = rib::run(p)?;
                out.extend(rib::tables(p, &run));
            }
        }
        Suite::CalibrationProtocols => {
            let cells = protocols::protocol_cells();
            let with_errors = tables::run_calibration(p, &cells);
            out.push(protocols::protocol_table(
                "protocol_calibration",
                "Calibration protocols through the pipeline, default headset error model",
                p,
                &with_errors,
            ));
            let clean_params = p.without_headset_errors();
            let clean = tables::run_calibration(&clean_params, &cells);
            out.push(protocols::protocol_table(
                "protocol_calibration_clean",
                "Calibration protocols through the pipeline, no headset errors (noise and blur only)",
                &clean_params,
                &clean,
            ));
            let registration = tables::run_registration(
                p,
                &with_errors.pivot_tip_errors(surgnav_eval::scenes::Headset::Hl2),
            )?;
            out.push(protocols::registration_protocol_table(&registration));
            out.push(prediction(&args)?);
        }
        Suite::RegistrationPrediction => out.push(prediction(&args)?),
        Suite::RegistrationSurface => {
            out.push(surgnav_eval::surface::surface_table(p, args.traced_points)?)
        }
    }
    let elapsed = start.elapsed().as_secs_f64();

    let mut text = String::from("# surgnav-eval\n\n");
    text.push_str(&format!(
        "Command: `{}`\n\n",
        std::env::args().collect::<Vec<_>>().join(" ")
    ));
    text.push_str("Parameters:\n\n");
    for line in p.describe() {
        text.push_str(&format!("- {line}\n"));
    }
    text.push_str("\nPaper figures (source):\n\n");
    for line in paper::sources() {
        text.push_str(&format!("- {line}\n"));
    }
    text.push('\n');
    for t in &out {
        text.push_str(&t.render());
        text.push('\n');
    }
    text.push_str(&format!("Total run time: {elapsed:.0} s\n"));
    print!("{text}");

    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    for t in &out {
        let path = args.out.join(format!("{}.csv", t.id));
        std::fs::write(&path, t.csv()).with_context(|| format!("writing {}", path.display()))?;
    }
    let path = args.out.join("report.md");
    std::fs::write(&path, &text).with_context(|| format!("writing {}", path.display()))?;
    eprintln!("[surgnav-eval] tables written to {}", args.out.display());
    Ok(())
}
