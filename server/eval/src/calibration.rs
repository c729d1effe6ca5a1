//! Tool-tip calibration: pivot, calibrator and marker-to-marker, as the paper runs them, on the
//! synthetic camera, with every tracking variant and both estimator sets on the same frames.
//!
//! A trial renders one capture (pivot: the tip in the reference's divot while the pointer
//! circles a 20° cone and spins; calibrator: the tip in the calibrator's hole; marker-to-marker:
//! the pointer held in the reference's cylinder), measures it with each [`Tracking`] variant,
//! and calibrates with the plain estimators (least-squares pivot, arithmetic means: the
//! published method's) and ours (3σ-robust pivot, Markley rotation average,
//! `surgnav_core::calibration`). Errors against the simulator's true tip (body frame): tip
//! distance, mm, and angle, degrees — for the calibrator and marker-to-marker the shaft
//! direction, for the pivot (which gives no shaft) the direction of the tip vector from the
//! marker origin.

use nalgebra::{Isometry3, Unit, Vector3};
use surgnav_config::BodyKind;
use surgnav_core::calibration::averaging::StillnessLimits;
use surgnav_core::calibration::calibrator::{CalibratorSample, calibrate_with_calibrator};
use surgnav_core::calibration::marker_to_marker::{
    MarkerToMarkerSample, calibrate_marker_to_marker,
};
use surgnav_core::calibration::pivot::{PivotConfig, calibrate_pivot};

use crate::measure::{Observation, Tracking, body_index, observe};
use crate::params::{EvalParams, frame_count};
use crate::published::{mean_tool_tip, pivot_least_squares};
use crate::scenes::{self, Family, Headset, Method};
use crate::{EvalError, derive_seed};

/// Which estimators turn the samples into a calibration.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Estimators {
    /// Least-squares pivot, arithmetic means (the published method's).
    Plain,
    /// 3σ-robust pivot, Markley average, refusals on motion (ours).
    Ours,
}

impl Estimators {
    pub const ALL: [Estimators; 2] = [Estimators::Plain, Estimators::Ours];
    pub fn index(self) -> usize {
        match self {
            Estimators::Plain => 0,
            Estimators::Ours => 1,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Estimators::Plain => "plain estimators",
            Estimators::Ours => "robust estimators",
        }
    }
}

/// One cell of the calibration table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cell {
    pub method: Method,
    pub headset: Headset,
    pub family: Family,
    pub pointer_mm: f64,
    pub reference_mm: f64,
    /// The pointer carries three markers instead of one (ablation).
    pub multi_marker: bool,
}

impl Cell {
    fn key(&self) -> u64 {
        let m = match self.method {
            Method::Pivot => 1,
            Method::Calibrator => 2,
            Method::MarkerToMarker => 3,
        };
        let h = match self.headset {
            Headset::Hl2 => 1,
            Headset::Ml2 => 2,
        };
        let f = match self.family {
            Family::Aruco => 1,
            Family::AprilTag => 2,
            Family::Aruco5x5 => 3,
        };
        m * 1_000_000
            + h * 100_000
            + f * 10_000
            + self.pointer_mm as u64 * 1_000
            + self.reference_mm as u64
            + u64::from(self.multi_marker) * 7_777_777
    }

    /// Capture duration and rendered frames.
    pub fn capture(&self, params: &EvalParams) -> (f64, usize) {
        let (s, fps) = match self.method {
            Method::Pivot => (params.pivot_s, params.pivot_fps),
            Method::Calibrator => (params.calibrator_s, params.calibrator_fps),
            Method::MarkerToMarker => (params.marker_to_marker_s, params.marker_to_marker_fps),
        };
        (s, frame_count(s, fps))
    }
}

/// The cells of the default table, one factor at a time from a base cell per method (HL2-like
/// camera, ArUco, 50 mm pointer, 80 mm reference): the 80 mm pointer, AprilTag, the
/// ML2-like camera, and for marker-to-marker (the only method that tracks the reference
/// during calibration) the 120 mm reference.
pub fn default_cells() -> Vec<Cell> {
    let mut cells = Vec::new();
    for method in [Method::Pivot, Method::Calibrator, Method::MarkerToMarker] {
        let base = Cell {
            method,
            headset: Headset::Hl2,
            family: Family::Aruco,
            pointer_mm: 50.0,
            reference_mm: 80.0,
            multi_marker: false,
        };
        cells.push(base);
        cells.push(Cell {
            pointer_mm: 80.0,
            ..base
        });
        cells.push(Cell {
            family: Family::AprilTag,
            ..base
        });
        cells.push(Cell {
            headset: Headset::Ml2,
            ..base
        });
        if method == Method::MarkerToMarker {
            cells.push(Cell {
                reference_mm: 120.0,
                ..base
            });
        }
    }
    cells
}

/// Errors of one calibration against the truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibrationError {
    pub tip_mm: f64,
    pub angle_deg: f64,
    /// The estimated tip (body frame), for later experiments.
    pub tip_in_body_mm: Vector3<f64>,
    /// The estimated shaft (body frame), when the method gives one.
    pub shaft_in_body: Option<Unit<Vector3<f64>>>,
}

/// One trial: per `[tracking][estimators]`, the errors or why there are none.
#[derive(Debug, Clone)]
pub struct Trial {
    pub results: [[Result<CalibrationError, String>; 2]; 3],
    pub frames: usize,
    /// Frames in which the published tracker found the pointer, and ours.
    pub pointer_seen: [usize; 3],
}

impl Trial {
    pub fn get(&self, t: Tracking, e: Estimators) -> Result<&CalibrationError, &String> {
        self.results[t.index()][e.index()].as_ref()
    }
}

fn angle_deg(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    let c = a.dot(b) / (a.norm() * b.norm());
    c.clamp(-1.0, 1.0).acos().to_degrees()
}

/// Runs one trial of `cell` with the given `trackings` (others are reported as not run).
pub fn run_trial(
    cell: &Cell,
    params: &EvalParams,
    repetition: usize,
    trackings: &[Tracking],
) -> Result<Trial, EvalError> {
    let seed = derive_seed(params.seed, &[cell.key(), repetition as u64]);
    let app = scenes::calibration_app(
        cell.method,
        cell.family,
        cell.pointer_mm,
        cell.reference_mm,
        cell.multi_marker,
    );
    let (duration_s, count) = cell.capture(params);
    let scene = scenes::calibration_scene(&app, cell.method, params, seed, duration_s)?;
    let (tip_true, shaft_true) = scenes::true_tip(&scene, "pointer")
        .ok_or_else(|| EvalError::Setup("the pointer does not move".into()))?;
    let intrinsics = cell.headset.intrinsics(params)?;
    let sim = scenes::simulator(scene, intrinsics, params, seed, duration_s)?;
    let frames = scenes::frames_between(0.0, duration_s, count);
    let observations = observe(&sim, &app, &frames, params, trackings)?;
    let pointer = body_index(&app, "pointer")?;
    let other_name = match cell.method {
        Method::Calibrator => "calibrator",
        _ => "reference",
    };
    let other = body_index(&app, other_name)?;
    let other_from_target = match (&app.bodies[other].kind, cell.method) {
        (BodyKind::Calibrator { holes }, Method::Calibrator) => {
            holes.first().map(|h| h.body_from_hole)
        }
        (BodyKind::StaticReference { cylinder, .. }, Method::MarkerToMarker) => {
            cylinder.as_ref().map(|c| c.body_from_cylinder)
        }
        _ => None,
    };
    let not_run = || Err("not run".to_owned());
    let mut results: [[Result<CalibrationError, String>; 2]; 3] = [
        [not_run(), not_run()],
        [not_run(), not_run()],
        [not_run(), not_run()],
    ];
    let mut pointer_seen = [0; 3];
    for &t in trackings {
        pointer_seen[t.index()] = observations
            .iter()
            .filter(|o| o.pose(t, pointer).is_some())
            .count();
        for e in Estimators::ALL {
            results[t.index()][e.index()] = calibrate(
                cell.method,
                &observations,
                t,
                e,
                pointer,
                other,
                other_from_target.as_ref(),
            )
            .map(|(tip, shaft)| CalibrationError {
                tip_mm: (tip - tip_true).norm(),
                angle_deg: match shaft {
                    Some(s) => angle_deg(&s, &shaft_true),
                    None => angle_deg(&tip, &tip_true),
                },
                tip_in_body_mm: tip,
                shaft_in_body: shaft,
            });
        }
    }
    Ok(Trial {
        results,
        frames: frames.len(),
        pointer_seen,
    })
}

type TipAndShaft = (Vector3<f64>, Option<Unit<Vector3<f64>>>);

/// One calibration from the observations.
pub fn calibrate(
    method: Method,
    observations: &[Observation],
    t: Tracking,
    e: Estimators,
    pointer: usize,
    other: usize,
    other_from_target: Option<&Isometry3<f64>>,
) -> Result<TipAndShaft, String> {
    match method {
        Method::Pivot => {
            let samples: Vec<Isometry3<f64>> = observations
                .iter()
                .filter_map(|o| o.pose(t, pointer))
                .collect();
            match e {
                Estimators::Plain => pivot_least_squares(&samples)
                    .map(|(tip, _)| (tip, None))
                    .ok_or_else(|| format!("least squares failed on {} samples", samples.len())),
                Estimators::Ours => calibrate_pivot(&samples, &PivotConfig::default())
                    .map(|c| (c.tip_offset_mm, None))
                    .map_err(|e| e.to_string()),
            }
        }
        Method::Calibrator | Method::MarkerToMarker => {
            let target = other_from_target.ok_or("no calibrator hole or cylinder")?;
            let pairs: Vec<(Isometry3<f64>, Isometry3<f64>)> = observations
                .iter()
                .filter_map(|o| Some((o.pose(t, pointer)?, o.pose(t, other)?)))
                .collect();
            match e {
                Estimators::Plain => {
                    let per_sample: Vec<Isometry3<f64>> = pairs
                        .iter()
                        .map(|(tool, other)| tool.inverse() * other * target)
                        .collect();
                    mean_tool_tip(&per_sample)
                        .map(|(tip, shaft)| (tip, Some(shaft)))
                        .ok_or_else(|| "no sample with both bodies".to_owned())
                }
                Estimators::Ours => {
                    let limits = StillnessLimits::default();
                    let calibration = if method == Method::Calibrator {
                        let samples: Vec<CalibratorSample> = pairs
                            .iter()
                            .map(|(tool, other)| CalibratorSample {
                                world_from_tool: *tool,
                                world_from_hole: other * target,
                            })
                            .collect();
                        calibrate_with_calibrator(&samples, &limits)
                    } else {
                        let samples: Vec<MarkerToMarkerSample> = pairs
                            .iter()
                            .map(|(tool, other)| MarkerToMarkerSample {
                                world_from_tool: *tool,
                                world_from_reference: *other,
                            })
                            .collect();
                        calibrate_marker_to_marker(&samples, target, &limits)
                    };
                    calibration
                        .map(|c| (c.tip_offset_mm, Some(c.shaft_direction_in_tool)))
                        .map_err(|e| e.to_string())
                }
            }
        }
    }
}
