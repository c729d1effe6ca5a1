//! Guidance figures: where the tool tip is relative to a planned trajectory or incision line.
//!
//! Method: plain Euclidean geometry in one frame (world, mm). For a trajectory from `entry` to
//! `exit` with unit direction `u = (exit − entry) / |exit − entry|`, the tip's depth is the
//! signed projection `(tip − entry) · u` (negative before the entry), the remaining distance is
//! `length − depth`, and the distance from the axis is the perpendicular distance to the
//! infinite line. The angle compares the tool's pointing direction with `u`.
//!
//! Shaft convention (shared with [`crate::calibration`]): `shaft_direction` points along the
//! shaft from the tip towards the handle, so the tool *points* along `−shaft_direction`. An
//! angle of 0° means the tool points along the trajectory from entry to exit.
//!
//! For an incision polyline, the distance is to the closest point of the closest segment.

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::geometry::point_is_finite;

/// Shortest accepted trajectory or shaft vector (mm, or unit-less for the shaft); below it the
/// direction is numerically meaningless.
const MIN_DIRECTION_NORM: f64 = 1e-9;

/// A planned straight trajectory (world frame, mm).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    /// Entry point (mm).
    pub entry_mm: Point3<f64>,
    /// Exit (target) point (mm).
    pub exit_mm: Point3<f64>,
}

/// Figures for a tool relative to a trajectory.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TrajectoryGuidance {
    /// Distance from the tip to the entry point (mm).
    pub tip_to_entry_mm: f64,
    /// Distance from the tip to the exit point (mm).
    pub tip_to_exit_mm: f64,
    /// Perpendicular distance from the tip to the trajectory's (infinite) axis (mm).
    pub distance_from_axis_mm: f64,
    /// Signed depth of the tip along the trajectory, from the entry towards the exit (mm).
    pub depth_mm: f64,
    /// Signed distance still to go along the trajectory to the exit, `length − depth` (mm).
    pub remaining_to_exit_mm: f64,
    /// Angle between the tool's pointing direction and the trajectory direction (degrees).
    pub angle_to_trajectory_deg: f64,
}

/// Distance from the tip to a polyline.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PolylineDistance {
    /// Distance from the tip to the closest point (mm).
    pub distance_mm: f64,
    /// Index of the closest segment (from vertex `i` to `i + 1`; 0 for a single vertex).
    pub segment_index: usize,
    /// The closest point on the polyline (mm).
    pub closest_point_mm: Point3<f64>,
}

/// Why guidance figures could not be computed.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum GuidanceError {
    /// An input holds NaN or infinity.
    #[error("guidance input is not finite")]
    NonFinite,
    /// Entry and exit coincide.
    #[error("trajectory entry and exit coincide")]
    DegenerateTrajectory,
    /// The shaft direction is zero.
    #[error("shaft direction is zero")]
    ZeroShaftDirection,
    /// The polyline has no vertices.
    #[error("incision line has no vertices")]
    EmptyPolyline,
}

/// Computes the guidance figures of a tool (tip and shaft direction, world) for a trajectory.
///
/// # Errors
/// [`GuidanceError`] for non-finite input, a zero-length trajectory or a zero shaft direction.
pub fn trajectory_guidance(
    tip_mm: &Point3<f64>,
    shaft_direction: &Vector3<f64>,
    trajectory: &Trajectory,
) -> Result<TrajectoryGuidance, GuidanceError> {
    if !point_is_finite(tip_mm)
        || !shaft_direction.iter().all(|v| v.is_finite())
        || !point_is_finite(&trajectory.entry_mm)
        || !point_is_finite(&trajectory.exit_mm)
    {
        return Err(GuidanceError::NonFinite);
    }
    let along = trajectory.exit_mm - trajectory.entry_mm;
    let length_mm = along.norm();
    if length_mm < MIN_DIRECTION_NORM {
        return Err(GuidanceError::DegenerateTrajectory);
    }
    let shaft_norm = shaft_direction.norm();
    if shaft_norm < MIN_DIRECTION_NORM {
        return Err(GuidanceError::ZeroShaftDirection);
    }
    let u = along / length_mm;
    let pointing = -shaft_direction / shaft_norm;
    let from_entry = tip_mm - trajectory.entry_mm;
    let depth_mm = from_entry.dot(&u);
    let distance_from_axis_mm = (from_entry - u * depth_mm).norm();
    // atan2 of |cross| and dot is accurate at small and near-180° angles, unlike acos.
    let angle_to_trajectory_deg = pointing
        .cross(&u)
        .norm()
        .atan2(pointing.dot(&u))
        .to_degrees();
    Ok(TrajectoryGuidance {
        tip_to_entry_mm: from_entry.norm(),
        tip_to_exit_mm: (tip_mm - trajectory.exit_mm).norm(),
        distance_from_axis_mm,
        depth_mm,
        remaining_to_exit_mm: length_mm - depth_mm,
        angle_to_trajectory_deg,
    })
}

/// Distance from the tip to an incision line given as a polyline of vertices (world, mm).
///
/// # Errors
/// [`GuidanceError::EmptyPolyline`] or [`GuidanceError::NonFinite`].
pub fn distance_to_polyline(
    tip_mm: &Point3<f64>,
    polyline_mm: &[Point3<f64>],
) -> Result<PolylineDistance, GuidanceError> {
    if !point_is_finite(tip_mm) || !polyline_mm.iter().all(point_is_finite) {
        return Err(GuidanceError::NonFinite);
    }
    let first = polyline_mm.first().ok_or(GuidanceError::EmptyPolyline)?;
    let mut best = PolylineDistance {
        distance_mm: (tip_mm - first).norm(),
        segment_index: 0,
        closest_point_mm: *first,
    };
    for (index, segment) in polyline_mm.windows(2).enumerate() {
        let (a, b) = (segment[0], segment[1]);
        let ab = b - a;
        let length_sq = ab.norm_squared();
        let t = if length_sq > 0.0 {
            ((tip_mm - a).dot(&ab) / length_sq).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let closest = a + ab * t;
        let distance_mm = (tip_mm - closest).norm();
        if distance_mm < best.distance_mm {
            best = PolylineDistance {
                distance_mm,
                segment_index: index,
                closest_point_mm: closest,
            };
        }
    }
    Ok(best)
}
