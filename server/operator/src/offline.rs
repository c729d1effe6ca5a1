//! Offline calibration and registration: the same core algorithms the
//! server runs, fed from files, reported as text or JSON.

use std::fmt::Write as _;

use nalgebra::{Isometry3, Point3};
use serde::Serialize;
use surgnav_core::calibration::pivot::{PivotCalibration, PivotConfig, calibrate_pivot};
use surgnav_core::calibration::spin::{SpinConfig, calibrate_spin};
use surgnav_core::geometry::rigid_to_row_major;
use surgnav_core::registration::paired_point::{RegistrationConfig, register_paired_points};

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
) -> anyhow::Result<PivotReport> {
    let PivotCalibration {
        tip_offset_mm,
        pivot_mm,
        rms_residual_mm,
        samples_used,
        samples_rejected,
        rotation_coverage,
        condition_number,
        ..
    } = calibrate_pivot(pivot_poses, &PivotConfig::default())
        .map_err(|e| anyhow::anyhow!("pivot calibration refused: {e}"))?;
    let spin = spin_poses
        .map(|poses| {
            calibrate_spin(poses, &tip_offset_mm, &SpinConfig::default())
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
    })
}

impl PivotReport {
    pub fn to_text(&self) -> String {
        let [x, y, z] = self.tip_offset_in_tool_mm;
        let [px, py, pz] = self.pivot_in_world_mm;
        let mut out = format!(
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
