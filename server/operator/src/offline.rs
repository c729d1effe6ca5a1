//! Offline calibration and registration: the same core algorithms the
//! server runs, fed from files, reported as text or JSON.

use std::fmt::Write as _;

use nalgebra::{Isometry3, Point3};
use serde::Serialize;
use surgnav_core::calibration::pivot::{PivotCalibration, PivotConfig, calibrate_pivot};
use surgnav_core::calibration::spin::{SpinConfig, calibrate_spin};
use surgnav_core::geometry::rigid_to_row_major;
use surgnav_core::registration::paired_point::{RegistrationConfig, register_paired_points};
use surgnav_core::registration::surface::{
    LandmarkPairs, SurfaceConfig, SurfaceError, SurfaceMesh, register_surface_with_landmarks,
};

use crate::cli::PivotOverrides;

/// What `surgnav calibrate pivot` reports. Frames: tool = the tracked body
/// the poses describe; world = the frame the poses are given in.
#[derive(Debug, Serialize)]
pub struct PivotReport {
    pub tip_offset_in_tool_mm: [f64; 3],
    pub pivot_in_world_mm: [f64; 3],
    pub rms_residual_mm: f64,
    pub samples_used: usize,
    pub samples_rejected: usize,
    pub rotation_range_deg: f64,
    pub primary_axis_rms_deg: f64,
    pub secondary_axis_rms_deg: f64,
    pub condition_number: f64,
    /// Present when spin samples were given.
    pub spin: Option<SpinReport>,
    /// The live gates this estimate was allowed past (`--min-samples 12 (live 20)`, …); empty
    /// when every live gate held.
    pub overridden_gates: Vec<String>,
}

/// The pivot and spin configurations with the offline overrides applied, and a line per
/// override naming it and the live gate.
///
/// # Errors
/// An override outside what the algorithms can run with (fewer than 4 pivot or 3 spin
/// samples, a non-positive or non-finite limit).
pub fn pivot_configs(
    overrides: &PivotOverrides,
) -> anyhow::Result<(PivotConfig, SpinConfig, Vec<String>)> {
    let mut pivot = PivotConfig::default();
    let mut spin = SpinConfig::default();
    let mut notes = Vec::new();
    let positive = |name: &str, v: f64| {
        if v.is_finite() && v > 0.0 {
            Ok(v)
        } else {
            Err(anyhow::anyhow!("{name} {v}: must be a positive number"))
        }
    };
    if let Some(n) = overrides.min_samples {
        anyhow::ensure!(
            n >= 4,
            "--min-samples {n}: at least 4 samples are needed to estimate a pivot and its residual"
        );
        notes.push(format!("--min-samples {n} (live {})", pivot.min_samples));
        pivot.min_samples = n;
    }
    if let Some(v) = overrides.max_residual_mm {
        let v = positive("--max-residual-mm", v)?;
        notes.push(format!(
            "--max-residual-mm {v} (live {} mm)",
            pivot.max_rms_residual_mm
        ));
        pivot.max_rms_residual_mm = v;
    }
    if let Some(v) = overrides.min_rotation_deg {
        let v = positive("--min-rotation-deg", v)?;
        notes.push(format!(
            "--min-rotation-deg {v} (live {}°)",
            pivot.min_rotation_range_deg
        ));
        pivot.min_rotation_range_deg = v;
    }
    if let Some(v) = overrides.max_condition {
        let v = positive("--max-condition", v)?;
        notes.push(format!(
            "--max-condition {v} (live {})",
            pivot.max_condition_number
        ));
        pivot.max_condition_number = v;
    }
    if let Some(v) = overrides.max_rejected_fraction {
        anyhow::ensure!(
            v.is_finite() && (0.0..=1.0).contains(&v),
            "--max-rejected-fraction {v}: must lie in 0–1"
        );
        notes.push(format!(
            "--max-rejected-fraction {v} (live {})",
            pivot.max_rejected_fraction
        ));
        pivot.max_rejected_fraction = v;
    }
    if let Some(n) = overrides.min_spin_samples {
        anyhow::ensure!(
            n >= 3,
            "--min-spin-samples {n}: at least 3 samples are needed to fit a spin axis"
        );
        notes.push(format!(
            "--min-spin-samples {n} (live {})",
            spin.min_samples
        ));
        spin.min_samples = n;
    }
    Ok((pivot, spin, notes))
}

#[derive(Debug, Serialize)]
pub struct SpinReport {
    /// Unit vector in the tool frame, from the tip towards the handle.
    pub shaft_direction_in_tool: [f64; 3],
    /// Row-major 4x4, mm.
    pub tool_from_tip: [f64; 16],
    pub spin_range_deg: f64,
    pub off_axis_rms_deg: f64,
}

pub fn pivot(
    pivot_poses: &[Isometry3<f64>],
    spin_poses: Option<&[Isometry3<f64>]>,
    overrides: &PivotOverrides,
) -> anyhow::Result<PivotReport> {
    let (pivot_config, spin_config, overridden_gates) = pivot_configs(overrides)?;
    let PivotCalibration {
        tip_offset_mm,
        pivot_mm,
        rms_residual_mm,
        samples_used,
        samples_rejected,
        rotation_coverage,
        condition_number,
        ..
    } = calibrate_pivot(pivot_poses, &pivot_config)
        .map_err(|e| anyhow::anyhow!("pivot calibration refused: {e}"))?;
    let spin = spin_poses
        .map(|poses| {
            calibrate_spin(poses, &tip_offset_mm, &spin_config)
                .map_err(|e| anyhow::anyhow!("spin calibration refused: {e}"))
        })
        .transpose()?
        .map(|s| SpinReport {
            shaft_direction_in_tool: s.shaft_direction_in_tool.into_inner().into(),
            tool_from_tip: rigid_to_row_major(&s.tool_from_tip),
            spin_range_deg: s.spin_range_deg,
            off_axis_rms_deg: s.off_axis_rms_deg,
        });
    Ok(PivotReport {
        tip_offset_in_tool_mm: tip_offset_mm.into(),
        pivot_in_world_mm: pivot_mm.coords.into(),
        rms_residual_mm,
        samples_used,
        samples_rejected,
        rotation_range_deg: rotation_coverage.max_angle_deg,
        primary_axis_rms_deg: rotation_coverage.primary_axis_rms_deg,
        secondary_axis_rms_deg: rotation_coverage.secondary_axis_rms_deg,
        condition_number,
        spin,
        overridden_gates,
    })
}

impl PivotReport {
    pub fn to_text(&self) -> String {
        let [x, y, z] = self.tip_offset_in_tool_mm;
        let [px, py, pz] = self.pivot_in_world_mm;
        let mut out = overrides_banner(&self.overridden_gates);
        let _ = write!(
            out,
            "pivot calibration\n  tip offset (tool)   [{x:.3}, {y:.3}, {z:.3}] mm\n  pivot point (world) [{px:.3}, {py:.3}, {pz:.3}] mm\n  RMS residual        {:.3} mm\n  samples             {} used, {} rejected\n  rotation            {:.1}° range; {:.1}° / {:.1}° RMS about the two main axes\n  condition number    {:.1}\n",
            self.rms_residual_mm,
            self.samples_used,
            self.samples_rejected,
            self.rotation_range_deg,
            self.primary_axis_rms_deg,
            self.secondary_axis_rms_deg,
            self.condition_number,
        );
        if let Some(spin) = &self.spin {
            let [dx, dy, dz] = spin.shaft_direction_in_tool;
            let _ = write!(
                out,
                "spin calibration\n  shaft (tool)        [{dx:.4}, {dy:.4}, {dz:.4}]\n  spin range          {:.1}°, off-axis RMS {:.2}°\n",
                spin.spin_range_deg, spin.off_axis_rms_deg
            );
        }
        out
    }
}

/// What `surgnav register` reports. Frames: image = the model points' space
/// (LPS, mm); reference = the patient points' space.
#[derive(Debug, Serialize)]
pub struct RegistrationReport {
    /// Row-major 4x4, mm.
    pub reference_from_image: [f64; 16],
    pub fre_mm: f64,
    pub estimated_fle_mm: f64,
    pub points: Vec<PointReport>,
    pub targets: Vec<TargetReport>,
}

#[derive(Debug, Serialize)]
pub struct PointReport {
    pub name: String,
    pub residual_mm: f64,
    /// Absent with only 3 points (leaving one out leaves too few).
    pub leave_one_out_error_mm: Option<f64>,
    pub outlier: bool,
}

#[derive(Debug, Serialize)]
pub struct TargetReport {
    pub name: String,
    /// Fitzpatrick, West & Maurer (1998), from the estimated FLE.
    pub predicted_tre_mm: f64,
    pub target_in_reference_mm: [f64; 3],
}

type Named = (String, Point3<f64>);

/// Pairs the points by name (model order) and registers them.
pub fn register(
    model: &[Named],
    patient: &[Named],
    targets: &[Named],
) -> anyhow::Result<RegistrationReport> {
    let missing: Vec<&str> = model
        .iter()
        .filter(|(name, _)| !patient.iter().any(|(n, _)| n == name))
        .map(|(name, _)| name.as_str())
        .collect();
    if !missing.is_empty() {
        anyhow::bail!(
            "model points without a patient point of the same name: {}",
            missing.join(", ")
        );
    }
    let names: Vec<&String> = model.iter().map(|(n, _)| n).collect();
    let image: Vec<Point3<f64>> = model.iter().map(|(_, p)| *p).collect();
    let reference: Vec<Point3<f64>> = names
        .iter()
        .filter_map(|name| patient.iter().find(|(n, _)| n == *name).map(|(_, p)| *p))
        .collect();
    let registration = register_paired_points(&image, &reference, &RegistrationConfig::default())
        .map_err(|e| anyhow::anyhow!("registration refused: {e}"))?;
    let points = names
        .iter()
        .enumerate()
        .map(|(i, name)| PointReport {
            name: (*name).clone(),
            residual_mm: registration.residuals_mm[i],
            leave_one_out_error_mm: registration.leave_one_out_errors_mm[i],
            outlier: registration.outliers.contains(&i),
        })
        .collect();
    let targets = targets
        .iter()
        .map(|(name, target)| TargetReport {
            name: name.clone(),
            predicted_tre_mm: registration.predicted_tre_mm(target),
            target_in_reference_mm: (registration.reference_from_image * target).coords.into(),
        })
        .collect();
    Ok(RegistrationReport {
        reference_from_image: rigid_to_row_major(&registration.reference_from_image),
        fre_mm: registration.fre_mm,
        estimated_fle_mm: registration.estimated_fle_mm,
        points,
        targets,
    })
}

impl RegistrationReport {
    pub fn to_text(&self) -> String {
        let mut out = format!(
            "paired-point registration ({} points)\n  FRE (RMS)      {:.3} mm\n  estimated FLE  {:.3} mm\n  reference_from_image (row-major, mm):\n",
            self.points.len(),
            self.fre_mm,
            self.estimated_fle_mm
        );
        for row in self.reference_from_image.chunks(4) {
            let _ = writeln!(
                out,
                "    {:>10.4} {:>10.4} {:>10.4} {:>10.3}",
                row[0], row[1], row[2], row[3]
            );
        }
        let _ = writeln!(
            out,
            "  {:<16} {:>10} {:>14}",
            "point", "residual", "leave-one-out"
        );
        for p in &self.points {
            let loo = p
                .leave_one_out_error_mm
                .map_or_else(|| "-".to_owned(), |e| format!("{e:.3} mm"));
            let flag = if p.outlier { "  OUTLIER" } else { "" };
            let _ = writeln!(
                out,
                "  {:<16} {:>7.3} mm {:>14}{flag}",
                p.name, p.residual_mm, loo
            );
        }
        for t in &self.targets {
            let _ = writeln!(
                out,
                "  target {:<16} predicted TRE {:.3} mm",
                t.name, t.predicted_tre_mm
            );
        }
        out
    }
}

/// The banner that heads an estimate made past the live gates: what was overridden, and that
/// the estimate must not be used where the live gates apply.
pub fn overrides_banner(overridden: &[String]) -> String {
    if overridden.is_empty() {
        return String::new();
    }
    let mut out = String::from(
        "!!! WARNING: live gates overridden; this estimate would be refused in the OR !!!\n",
    );
    for o in overridden {
        let _ = writeln!(out, "!!!   {o}");
    }
    out
}

/// Where the surface registration started.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SurfaceStart {
    /// A `reference_from_image` read from a file.
    File,
    /// The paired-point registration of the given landmarks.
    PairedPoint,
}

/// What `surgnav register --surface` reports. Frames: image = the mesh's space (LPS, mm);
/// reference = the traced points' space.
#[derive(Debug, Serialize)]
pub struct SurfaceReport {
    /// Row-major 4x4, mm.
    pub reference_from_image: [f64; 16],
    /// Row-major 4x4, mm: the start.
    pub initial_reference_from_image: [f64; 16],
    pub start: SurfaceStart,
    /// The paired-point start's FRE, when it was one (mm).
    pub start_fre_mm: Option<f64>,
    pub traced_points: usize,
    pub used_points: usize,
    pub used_fraction: f64,
    /// RMS distance of the used points to the surface (mm).
    pub rms_distance_mm: f64,
    /// Smallest over largest eigenvalue of the fit's normal matrix (0–1).
    pub conditioning: f64,
    /// The pose change the surface fixes least (reference frame).
    pub weakest_translation_direction: [f64; 3],
    pub weakest_rotation_axis: [f64; 3],
    pub weakest_translation_share: f64,
    /// Standard deviation of the motion along the weakest direction (mm, 1σ).
    pub weak_motion_mm: f64,
    pub iterations: usize,
    pub converged: bool,
    pub change_translation_mm: f64,
    pub change_rotation_deg: f64,
    /// Landmarks given with `--initial`: not used by the fit, so their errors measure it.
    /// With a paired-point start they were used for the start only.
    pub landmarks: Vec<LandmarkCheck>,
    pub landmarks_held_out: bool,
    /// Landmarks fitted together with the surface (0 with `--initial`).
    pub landmarks_fitted: usize,
    pub targets: Vec<SurfaceTargetReport>,
}

#[derive(Debug, Serialize)]
pub struct LandmarkCheck {
    pub name: String,
    /// Distance between the registered model landmark and its capture (mm).
    pub error_mm: f64,
}

#[derive(Debug, Serialize)]
pub struct SurfaceTargetReport {
    pub name: String,
    /// First order from the surface fit's residuals and conditioning (a lower bound).
    pub predicted_tre_mm: f64,
    pub target_in_reference_mm: [f64; 3],
}

/// Registers traced points (reference frame) to a mesh (image frame), from `initial` or from
/// the paired-point registration of `landmarks` (model, patient), and checks the landmarks.
///
/// # Errors
/// No start, a refused paired-point start, or a refused surface match (its reason, with the
/// direction an ill-conditioned trace cannot fix).
pub fn register_to_surface(
    positions_mm: &[Point3<f64>],
    triangles: &[[u32; 3]],
    traced_mm: &[Point3<f64>],
    initial: Option<Isometry3<f64>>,
    landmarks: Option<(&[Named], &[Named])>,
    targets: &[Named],
) -> anyhow::Result<SurfaceReport> {
    let paired = landmarks.map(|(m, p)| pair(m, p)).transpose()?;
    let (start, start_kind, start_fre_mm, fle_mm) = match (initial, &paired) {
        (Some(i), _) => (i, SurfaceStart::File, None, None),
        (None, Some((_, image, reference))) => {
            let r = register_paired_points(image, reference, &RegistrationConfig::default())
                .map_err(|e| anyhow::anyhow!("paired-point start refused: {e}"))?;
            (
                r.reference_from_image,
                SurfaceStart::PairedPoint,
                Some(r.fre_mm),
                Some(r.estimated_fle_mm),
            )
        }
        (None, None) => anyhow::bail!(
            "surface registration needs a start: --initial reg.json, or --model and --patient (three coarse landmarks are enough)"
        ),
    };
    let mesh = SurfaceMesh::new(positions_mm, triangles)
        .map_err(|e| anyhow::anyhow!("mesh refused: {e}"))?;
    // With a paired-point start the landmarks are fitted with the surface (they fix what a
    // smooth skin leaves loose); with `--initial` they are held out and measure the result.
    let fitted = match (&paired, fle_mm) {
        (Some((_, image, reference)), Some(fle)) => Some(LandmarkPairs {
            image_mm: image,
            reference_mm: reference,
            sigma_mm: (fle / 3f64.sqrt()).max(0.15),
        }),
        _ => None,
    };
    let landmarks_fitted = fitted.map_or(0, |l| l.image_mm.len());
    let registration = register_surface_with_landmarks(
        &mesh,
        traced_mm,
        &start,
        fitted,
        &SurfaceConfig::default(),
    )
    .map_err(|e| match e {
        SurfaceError::IllConditioned { .. } => {
            anyhow::anyhow!("surface registration refused (ill-conditioned): {e}")
        }
        other => anyhow::anyhow!("surface registration refused: {other}"),
    })?;
    let landmarks = paired
        .map(|(names, image, reference)| {
            names
                .into_iter()
                .zip(image.iter().zip(&reference))
                .map(|(name, (i, r))| LandmarkCheck {
                    name,
                    error_mm: (registration.reference_from_image * i - r).norm(),
                })
                .collect()
        })
        .unwrap_or_default();
    let weakest = registration.conditioning.weakest;
    Ok(SurfaceReport {
        reference_from_image: rigid_to_row_major(&registration.reference_from_image),
        initial_reference_from_image: rigid_to_row_major(&start),
        start: start_kind,
        start_fre_mm,
        traced_points: traced_mm.len(),
        used_points: registration.used_points,
        used_fraction: registration.used_fraction,
        rms_distance_mm: registration.rms_distance_mm,
        conditioning: registration.conditioning.conditioning,
        weakest_translation_direction: weakest.translation_direction.into(),
        weakest_rotation_axis: weakest.rotation_axis.into(),
        weakest_translation_share: weakest.translation_share,
        weak_motion_mm: registration.conditioning.weak_motion_mm,
        iterations: registration.iterations,
        converged: registration.converged,
        change_translation_mm: registration.change_translation_mm,
        change_rotation_deg: registration.change_rotation_deg,
        landmarks,
        landmarks_held_out: start_kind == SurfaceStart::File,
        landmarks_fitted,
        targets: targets
            .iter()
            .map(|(name, target)| SurfaceTargetReport {
                name: name.clone(),
                predicted_tre_mm: registration.predicted_tre_mm(target),
                target_in_reference_mm: (registration.reference_from_image * target).coords.into(),
            })
            .collect(),
    })
}

/// Landmark names with their model (image) and patient (reference) positions, pairwise.
type Pairs = (Vec<String>, Vec<Point3<f64>>, Vec<Point3<f64>>);

/// Model and patient landmarks paired by name (model order).
fn pair(model: &[Named], patient: &[Named]) -> anyhow::Result<Pairs> {
    let mut names = Vec::new();
    let mut image = Vec::new();
    let mut reference = Vec::new();
    let mut missing = Vec::new();
    for (name, p) in model {
        match patient.iter().find(|(n, _)| n == name) {
            Some((_, r)) => {
                names.push(name.clone());
                image.push(*p);
                reference.push(*r);
            }
            None => missing.push(name.as_str()),
        }
    }
    if !missing.is_empty() {
        anyhow::bail!(
            "model points without a patient point of the same name: {}",
            missing.join(", ")
        );
    }
    Ok((names, image, reference))
}

impl SurfaceReport {
    pub fn to_text(&self) -> String {
        let start = match (self.start, self.start_fre_mm) {
            (SurfaceStart::PairedPoint, Some(fre)) => {
                format!("paired-point registration (FRE {fre:.3} mm)")
            }
            _ => "the --initial transform".to_owned(),
        };
        let mut out = format!(
            "surface registration ({} traced points, from {start})\n  RMS distance to surface  {:.3} mm\n  points used              {} ({:.0} %)\n  conditioning             {:.2e} (smallest/largest eigenvalue)\n  weakest direction        slide ({:.2}, {:.2}, {:.2}), turn about ({:.2}, {:.2}, {:.2}); {:.0} % translation; {:.2} mm (1σ)\n  change from start        {:.3} mm, {:.3}°\n  iterations               {}{}\n  reference_from_image (row-major, mm):\n",
            self.traced_points,
            self.rms_distance_mm,
            self.used_points,
            self.used_fraction * 100.0,
            self.conditioning,
            self.weakest_translation_direction[0],
            self.weakest_translation_direction[1],
            self.weakest_translation_direction[2],
            self.weakest_rotation_axis[0],
            self.weakest_rotation_axis[1],
            self.weakest_rotation_axis[2],
            self.weakest_translation_share * 100.0,
            self.weak_motion_mm,
            self.change_translation_mm,
            self.change_rotation_deg,
            self.iterations,
            if self.converged {
                ""
            } else {
                " (NOT converged)"
            },
        );
        for row in self.reference_from_image.chunks(4) {
            let _ = writeln!(
                out,
                "    {:>10.4} {:>10.4} {:>10.4} {:>10.3}",
                row[0], row[1], row[2], row[3]
            );
        }
        if !self.landmarks.is_empty() {
            let _ = writeln!(
                out,
                "  landmarks ({})",
                if self.landmarks_held_out {
                    "held out of the fit: measured error"
                } else {
                    "fitted with the surface: residuals"
                }
            );
            for l in &self.landmarks {
                let _ = writeln!(out, "    {:<16} {:>7.3} mm", l.name, l.error_mm);
            }
        }
        for t in &self.targets {
            let _ = writeln!(
                out,
                "  target {:<16} predicted TRE {:.3} mm (first order, a lower bound)",
                t.name, t.predicted_tre_mm
            );
        }
        out
    }
}
