//! `surgnav-systematic`: measurements of systematic headset errors on the synthetic
//! camera: each error alone (the reproduction), then the combined error model without and with
//! each remedy and with all, on the same frames.
//!
//! Run in release (a few minutes on 2 cores):
//! `cargo run --release -p surgnav-eval --bin surgnav-systematic`
//! Only the live pivot table (board, survey and pivot rendered; no divot touches, landmarks,
//! reproduction or jitter study):
//! `cargo run --release -p surgnav-eval --bin surgnav-systematic -- --pivot-only`

use std::time::Instant;

use clap::Parser;
use surgnav_eval::systematic::experiments::{self, Remedies};
use surgnav_eval::systematic::{jitter, landmarks, live_pivot};

#[derive(Parser, Debug)]
#[command(about = "Systematic headset errors: each alone, and the remedies")]
struct Args {
    /// Seed of the scene, head motion, noise and jitter.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Frames of the pivot capture.
    #[arg(long, default_value_t = experiments::PIVOT_FRAMES)]
    pivot_frames: usize,
    /// Frames of the survey capture (time offset, print scale).
    #[arg(long, default_value_t = experiments::SURVEY_FRAMES)]
    survey_frames: usize,
    /// Skip the each-error-alone reproduction.
    #[arg(long)]
    skip_reproduce: bool,
    /// Seeds of the jitter study (pivot under jitter alone from the truth, no rendering; 0
    /// skips it).
    #[arg(long, default_value_t = 40)]
    jitter_seeds: u64,
    /// Skip the time offset with one error at a time (renders the survey once more).
    #[arg(long)]
    skip_offset_diagnosis: bool,
    /// Only the landmark session under the combined model, as reported: per-divot captures.
    #[arg(long)]
    landmarks_only: bool,
    /// Only the live pivot table (the server's session pivot step, world and
    /// reference-relative, without and with each remedy); implies the skips above.
    #[arg(long)]
    pivot_only: bool,
}

fn live_cell(r: &Result<live_pivot::LivePivot, String>) -> String {
    match r {
        Ok(p) => format!(
            "{:.3} | {:.3} | {} | {}",
            p.tip_error_mm,
            p.rms_residual_mm,
            p.samples_used,
            p.frame.describe()
        ),
        Err(e) => format!("refused: {e} | | |"),
    }
}

/// The live pivot table: every condition's frames through the session's pivot step.
fn print_live_pivot_table(
    captures: &experiments::Captures,
    all: &experiments::Estimates,
) -> anyhow::Result<()> {
    println!(
        "\n### Live pivot (the server's session step), same frames: world vs reference-relative\n"
    );
    println!(
        "| remedies | world tip error mm | world RMS residual mm | world samples | solved in | reference-relative tip error mm | RMS residual mm | samples | solved in |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    let mut tips: Vec<(Remedies, f64, f64)> = Vec::new();
    for remedies in [
        Remedies::NONE,
        Remedies {
            intrinsics: true,
            ..Remedies::NONE
        },
        Remedies {
            print_scale: true,
            ..Remedies::NONE
        },
        Remedies {
            time_offset: true,
            ..Remedies::NONE
        },
        Remedies::ALL,
    ] {
        let row = experiments::live_pivot_condition(captures, remedies, all)?;
        println!(
            "| {} | {} | {} |",
            remedies.label(),
            live_cell(&row.world),
            live_cell(&row.relative)
        );
        let tip = |r: &Result<live_pivot::LivePivot, String>| {
            r.as_ref().map_or(f64::NAN, |p| p.tip_error_mm)
        };
        tips.push((remedies, tip(&row.world), tip(&row.relative)));
    }
    let find = |r: Remedies| tips.iter().find(|t| t.0 == r).copied();
    if let (Some(none), Some(all)) = (find(Remedies::NONE), find(Remedies::ALL)) {
        println!(
            "\nLive pivot under the combined model, no remedy (world frame: the system without the reference-relative pivot) {:.3} mm → all remedies with the reference-relative pivot {:.3} mm: {:.1}x. In the world frame alone: {:.3} → {:.3} mm ({:.1}x); reference-relative alone: {:.3} → {:.3} mm ({:.1}x).",
            none.1,
            all.2,
            none.1 / all.2,
            none.1,
            all.1,
            none.1 / all.1,
            none.2,
            all.2,
            none.2 / all.2,
        );
    }
    Ok(())
}

fn print_captures(o: &landmarks::RegistrationOutcome) {
    for (name, n, refusal) in &o.captures {
        match refusal {
            None => println!("- {name}: {n} frames, captured"),
            Some(r) => println!("- {name}: {n} frames, refused: {r}"),
        }
    }
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let start = Instant::now();
    if args.landmarks_only {
        let o = landmarks::landmarks_as_reported(args.seed, experiments::combined_error())?;
        print_captures(&o);
        println!("true tip: {:?}\npivot tip: {:?}", o.true_tip, o.pivot_tip);
        return Ok(());
    }
    if args.pivot_only {
        let errors = experiments::combined_error();
        let captures = experiments::render_pivot_captures(
            args.seed,
            errors,
            args.survey_frames,
            args.pivot_frames,
        )?;
        println!(
            "Combined error model; {} board views, survey {} frames, pivot {} frames (rendered in {:.0} s)",
            captures.board.len(),
            captures.survey.len(),
            captures.pivot.len(),
            start.elapsed().as_secs_f64()
        );
        let all = experiments::estimate_all(&captures)?;
        print_live_pivot_table(&captures, &all)?;
        println!("\nTotal {:.0} s.", start.elapsed().as_secs_f64());
        return Ok(());
    }
    if !args.skip_reproduce {
        println!(
            "## Each systematic error alone (pivot, 80 mm marker, 1920x1080, {} frames, surgnav tracker + surgnav pivot)\n",
            args.pivot_frames
        );
        println!("| condition | tip error mm | RMS residual mm | frames used |");
        println!("|---|---|---|---|");
        for o in experiments::reproduce(args.seed, args.pivot_frames)? {
            println!(
                "| {} | {:.3} | {:.3} | {} |",
                o.label, o.tip_error_mm, o.rms_residual_mm, o.frames_used
            );
        }
        println!("\n({:.0} s so far)\n", start.elapsed().as_secs_f64());
    }

    if args.jitter_seeds > 0 {
        println!(
            "## Pivot under head-pose jitter alone: ideal tracking (the truth in the camera), {} seeds\n",
            args.jitter_seeds
        );
        println!(
            "| jitter | frames | mean tip error mm | RMS tip error mm | mean RMS residual mm | mean frames used |"
        );
        println!("|---|---|---|---|---|---|");
        for r in jitter::jitter_study(args.jitter_seeds, &[60, 120, 240, 480])? {
            println!(
                "| {} | {} | {:.3} | {:.3} | {:.3} | {:.1} |",
                r.label,
                r.frames,
                r.mean_tip_error_mm,
                r.rms_tip_error_mm,
                r.mean_residual_mm,
                r.mean_frames_used
            );
        }
        println!("\n({:.0} s so far)\n", start.elapsed().as_secs_f64());
    }

    let errors = experiments::combined_error();
    let captures = experiments::render_captures(
        args.seed,
        errors.clone(),
        args.survey_frames,
        args.pivot_frames,
    )?;
    println!(
        "## Combined error model: focal +{} %, principal point +{:?} px, print scale {}, jitter {} mm / {}°, offset {} ms\n",
        errors.focal_error_pct,
        errors.principal_point_error_px,
        errors.print_scale,
        errors.slam_jitter_mm,
        errors.slam_jitter_deg,
        errors.time_offset_ms
    );
    println!(
        "Captures: {} ChArUco views, survey {} frames, pivot {} frames, 2 x {} divot frames (rendered in {:.0} s)\n",
        captures.board.len(),
        captures.survey.len(),
        captures.pivot.len(),
        captures.touch.first().map_or(0, Vec::len),
        start.elapsed().as_secs_f64()
    );
    let all = experiments::estimate_all(&captures)?;
    let truth_k = surgnav_eval::systematic::bench::true_intrinsics();
    println!("### Estimates against the truth\n");
    if let Some(cam) = &all.camera {
        let [fx, fy] = cam.intrinsics.focal_px();
        let [cx, cy] = cam.intrinsics.principal_point_px();
        let [tfx, tfy] = truth_k.focal_px();
        let [tcx, tcy] = truth_k.principal_point_px();
        println!(
            "- intrinsics: fx {:+.3} %, fy {:+.3} % of the truth; principal point ({:+.2}, {:+.2}) px; reprojection RMS {:.3} px over {} views; reported intrinsics were off by focal ({:.2}, {:.2}) %, principal point ({:.2}, {:.2}) px",
            (fx / tfx - 1.0) * 100.0,
            (fy / tfy - 1.0) * 100.0,
            cx - tcx,
            cy - tcy,
            cam.reprojection_rms_px,
            cam.views_used,
            cam.reported_focal_error_pct[0],
            cam.reported_focal_error_pct[1],
            cam.reported_principal_point_error_px[0],
            cam.reported_principal_point_error_px[1],
        );
    }
    if let Some(s) = &all.print_scale {
        println!(
            "- print scale: {:.5} ± {:.6} (truth {}; error {:+.3} %), {} frames",
            s.scale,
            s.uncertainty,
            errors.print_scale,
            (s.scale / errors.print_scale - 1.0) * 100.0,
            s.samples_used
        );
    }
    if let Some(t) = &all.time_offset {
        println!(
            "- time offset: {:.2} ± {:.2} ms (truth {} ms; error {:+.2} ms), world scatter {:.2} mm → {:.2} mm RMS, {} frames",
            t.offset_ms,
            t.uncertainty_ms,
            errors.time_offset_ms,
            t.offset_ms - errors.time_offset_ms,
            t.uncompensated_residual_rms_mm,
            t.residual_rms_mm,
            t.samples_used
        );
    }
    if !args.skip_offset_diagnosis {
        println!(
            "\n### Time offset ({} ms) with one other error at a time, survey of {} frames\n",
            errors.time_offset_ms,
            captures.survey.len()
        );
        println!("| errors | offset ms | σ ms | error ms | scatter mm (0 → best) |");
        println!("|---|---|---|---|---|");
        for (label, e) in experiments::offset_one_error_at_a_time(&captures)? {
            match e {
                Ok(t) => println!(
                    "| {label} | {:.2} | {:.2} | {:+.2} | {:.2} → {:.2} |",
                    t.offset_ms,
                    t.uncertainty_ms,
                    t.offset_ms - errors.time_offset_ms,
                    t.uncompensated_residual_rms_mm,
                    t.residual_rms_mm
                ),
                Err(e) => println!("| {label} | refused: {e} | | | |"),
            }
        }
        println!("\n({:.0} s so far)", start.elapsed().as_secs_f64());
    }
    println!("\n### Tip, pointing and registration errors, same frames\n");
    println!(
        "| remedies | pivot tip error mm | pivot RMS residual mm | calibrator tip error mm | pointing error at divot B mm | TRE mm (pivot tip) | target error mm (pivot tip) | FRE mm (pivot tip) | TRE mm (true tip) |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    let conditions = [
        Remedies::NONE,
        Remedies {
            intrinsics: true,
            ..Remedies::NONE
        },
        Remedies {
            print_scale: true,
            ..Remedies::NONE
        },
        Remedies {
            time_offset: true,
            ..Remedies::NONE
        },
        Remedies::ALL,
        Remedies {
            relative_pivot: true,
            ..Remedies::NONE
        },
        Remedies::ALL_RELATIVE,
    ];
    let mut none_tip = f64::NAN;
    let mut all_tip = f64::NAN;
    let mut relative_tip = f64::NAN;
    for remedies in conditions {
        let (o, _) = experiments::run_condition(&captures, remedies, &all)?;
        let fig = |r: &Result<landmarks::Figures, landmarks::RefusedRegistration>,
                   f: fn(&landmarks::Figures) -> f64| match r {
            Ok(x) => format!("{:.3}", f(x)),
            Err(e) => format!("refused ({} captures)", e.refused_captures),
        };
        let reg = &o.registration;
        println!(
            "| {} | {:.3} | {:.3} | {:.3} | {:.3} | {} | {} | {} | {} |",
            remedies.label(),
            o.pivot.tip_error_mm,
            o.pivot.rms_residual_mm,
            o.calibrator_tip_error_mm,
            o.pointing_error_mm,
            fig(&reg.pivot_tip, |x| x.tre_mm),
            fig(&reg.pivot_tip, |x| x.target_mm),
            fig(&reg.pivot_tip, |x| x.fre_mm),
            fig(&reg.true_tip, |x| x.tre_mm),
        );
        if remedies == Remedies::NONE {
            println!("\nLandmark captures without remedy (true tip):\n");
            print_captures(reg);
            println!();
            none_tip = o.pivot.tip_error_mm;
        }
        if remedies == Remedies::ALL {
            all_tip = o.pivot.tip_error_mm;
        }
        if remedies == Remedies::ALL_RELATIVE {
            relative_tip = o.pivot.tip_error_mm;
        }
    }
    println!(
        "\nThe three remedies cut the pivot tip error {:.1}x; with the reference-relative pivot as well {:.1}x.",
        none_tip / all_tip,
        none_tip / relative_tip,
    );
    print_live_pivot_table(&captures, &all)?;
    println!("\nTotal {:.0} s.", start.elapsed().as_secs_f64());
    Ok(())
}
