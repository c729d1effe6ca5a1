//! Landmark capture: the pointer tip held still on an anatomical landmark.
//!
//! Method: the capture is the arithmetic mean of the tip positions over the window (already in
//! the patient-reference frame: `reference_from_tool · tip_offset` per sample, computed by the
//! caller). Its spread (RMS and maximum distance from the mean) shows whether the pointer moved;
//! a moving pointer's mean is a point it merely passed through, so the capture is refused.
//!
//! A real hand is not still for a whole window, and one bad frame (a marker half hidden at a
//! tragus, a blurred frame) spoils the maximum deviation of an otherwise still hold. So a
//! window that fails the spread checks is tried twice more before it is refused, as a person
//! reading the samples would, and the capture says which applied ([`CaptureSelection`]):
//! 1. outlier frames left out: samples farther from the window's coordinate-wise median than
//!    `outlier_factor` × 1.4826 × the median distance (a MAD scale; not below
//!    `outlier_floor_mm`), when at least `min_kept_fraction` of the window stays;
//! 2. the stillest contiguous run of `min_kept_fraction` of the window (the hand settled late
//!    or slipped at the end): the run with the smallest RMS spread.
//!
//! Either must pass the same spread limits as the whole window; a pointer that moved
//! throughout is still refused.
//!
//! Assumes tracking noise is zero-mean over the window; a systematic tip error (bad tool
//! calibration) is not visible here.

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::geometry::point_is_finite;

/// When a landmark capture is accepted.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CaptureConfig {
    /// Fewest tip samples in the window. Default 10 (a third of a second at 30 Hz).
    pub min_samples: usize,
    /// Largest accepted RMS distance of the samples from their mean (mm). Default 0.5 mm: the
    /// capture's own error should stay well below the ~1 mm landmark localisation error.
    pub max_spread_rms_mm: f64,
    /// Largest accepted distance of any one sample from the mean (mm). Default 1.5 mm: catches a
    /// brief slip that the RMS would average away.
    pub max_deviation_mm: f64,
    /// Fewest samples a capture may keep, as a fraction of the window, when it leaves outlier
    /// frames out or takes the stillest run. Default 0.6: most of the hold.
    #[serde(default = "default_min_kept_fraction")]
    pub min_kept_fraction: f64,
    /// Outlier rule: factor over the MAD scale of the distances from the median. Default 3.
    #[serde(default = "default_outlier_factor")]
    pub outlier_factor: f64,
    /// Outlier rule: no sample closer than this to the median is an outlier (mm). Default
    /// 0.5 mm, the spread limit: tremor is never an outlier.
    #[serde(default = "default_outlier_floor_mm")]
    pub outlier_floor_mm: f64,
}

fn default_min_kept_fraction() -> f64 {
    0.6
}
fn default_outlier_factor() -> f64 {
    3.0
}
fn default_outlier_floor_mm() -> f64 {
    0.5
}

impl Default for CaptureConfig {
    fn default() -> Self {
        Self {
            min_samples: 10,
            max_spread_rms_mm: 0.5,
            max_deviation_mm: 1.5,
            min_kept_fraction: default_min_kept_fraction(),
            outlier_factor: default_outlier_factor(),
            outlier_floor_mm: default_outlier_floor_mm(),
        }
    }
}

/// An accepted landmark capture.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Capture {
    /// Mean tip position (mm, patient-reference frame).
    pub position_mm: Point3<f64>,
    /// RMS distance of the samples from the mean (mm).
    pub spread_rms_mm: f64,
    /// Largest distance of a sample from the mean (mm).
    pub max_deviation_mm: f64,
    /// Samples averaged.
    pub sample_count: usize,
    /// Which samples of the window were averaged.
    pub selection: CaptureSelection,
}

/// Which samples of the window a capture averaged (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CaptureSelection {
    /// Every sample.
    WholeWindow,
    /// All but `left_out` outlier samples.
    OutliersLeftOut { left_out: usize },
    /// The stillest contiguous run: `count` samples from sample `first`.
    StillestRun { first: usize, count: usize },
}

impl std::fmt::Display for CaptureSelection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CaptureSelection::WholeWindow => write!(f, "the whole window"),
            CaptureSelection::OutliersLeftOut { left_out } => {
                write!(f, "{left_out} outlier frame(s) left out")
            }
            CaptureSelection::StillestRun { first, count } => {
                write!(f, "the stillest {count} samples (from sample {first})")
            }
        }
    }
}

/// Why a capture was refused.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CaptureError {
    /// Too few samples in the window.
    #[error("too few tip samples for a capture: {actual} given, {required} required")]
    TooFewSamples {
        /// Minimum from [`CaptureConfig::min_samples`].
        required: usize,
        /// Samples given.
        actual: usize,
    },
    /// A sample holds NaN or infinity.
    #[error("tip sample {index} is not finite")]
    NonFinite {
        /// Index of the first offending sample.
        index: usize,
    },
    /// The pointer moved during the window.
    #[error(
        "pointer moved during capture: spread {spread_rms_mm:.3} mm RMS, {max_deviation_mm:.3} mm max \
         (limits {max_spread_rms_mm} mm, {max_allowed_deviation_mm} mm), and neither leaving outlier \
         frames out nor the stillest run of the window passed"
    )]
    PointerMoved {
        /// Measured RMS spread (mm).
        spread_rms_mm: f64,
        /// Measured largest deviation (mm).
        max_deviation_mm: f64,
        /// Limit from [`CaptureConfig::max_spread_rms_mm`].
        max_spread_rms_mm: f64,
        /// Limit from [`CaptureConfig::max_deviation_mm`].
        max_allowed_deviation_mm: f64,
    },
}

/// Averages a still window of tip positions (mm, patient-reference frame) into a capture.
///
/// # Errors
/// [`CaptureError`] as documented on its variants.
pub fn capture_landmark(
    tip_in_reference_mm: &[Point3<f64>],
    config: &CaptureConfig,
) -> Result<Capture, CaptureError> {
    if let Some(index) = tip_in_reference_mm.iter().position(|p| !point_is_finite(p)) {
        return Err(CaptureError::NonFinite { index });
    }
    let required = config.min_samples.max(1);
    if tip_in_reference_mm.len() < required {
        return Err(CaptureError::TooFewSamples {
            required,
            actual: tip_in_reference_mm.len(),
        });
    }
    let passes = |s: &Spread| {
        s.rms_mm <= config.max_spread_rms_mm && s.max_deviation_mm <= config.max_deviation_mm
    };
    let capture = |s: Spread, selection| Capture {
        position_mm: s.mean,
        spread_rms_mm: s.rms_mm,
        max_deviation_mm: s.max_deviation_mm,
        sample_count: s.count,
        selection,
    };
    let whole = spread(tip_in_reference_mm);
    if passes(&whole) {
        return Ok(capture(whole, CaptureSelection::WholeWindow));
    }
    let n = tip_in_reference_mm.len();
    let min_kept = required.max((config.min_kept_fraction * n as f64).ceil() as usize);

    // 1. Outlier frames left out.
    let median = coordinate_median(tip_in_reference_mm);
    let distances: Vec<f64> = tip_in_reference_mm
        .iter()
        .map(|p| (p - median).norm())
        .collect();
    let mut sorted = distances.clone();
    sorted.sort_by(f64::total_cmp);
    let mad_scale = 1.4826 * sorted[sorted.len() / 2];
    let threshold = (config.outlier_factor * mad_scale).max(config.outlier_floor_mm);
    let kept: Vec<Point3<f64>> = tip_in_reference_mm
        .iter()
        .zip(&distances)
        .filter(|(_, d)| **d <= threshold)
        .map(|(p, _)| *p)
        .collect();
    if kept.len() >= min_kept && kept.len() < n {
        let s = spread(&kept);
        if passes(&s) {
            let left_out = n - kept.len();
            return Ok(capture(s, CaptureSelection::OutliersLeftOut { left_out }));
        }
    }

    // 2. The stillest contiguous run.
    if min_kept < n {
        let best = (0..=n - min_kept)
            .map(|first| (first, spread(&tip_in_reference_mm[first..first + min_kept])))
            .min_by(|a, b| a.1.rms_mm.total_cmp(&b.1.rms_mm));
        if let Some((first, s)) = best {
            if passes(&s) {
                let count = s.count;
                return Ok(capture(s, CaptureSelection::StillestRun { first, count }));
            }
        }
    }
    Err(CaptureError::PointerMoved {
        spread_rms_mm: whole.rms_mm,
        max_deviation_mm: whole.max_deviation_mm,
        max_spread_rms_mm: config.max_spread_rms_mm,
        max_allowed_deviation_mm: config.max_deviation_mm,
    })
}

/// Mean and spread of a non-empty set of samples.
struct Spread {
    mean: Point3<f64>,
    rms_mm: f64,
    max_deviation_mm: f64,
    count: usize,
}

fn spread(samples: &[Point3<f64>]) -> Spread {
    let count = samples.len().max(1) as f64;
    let mean = samples
        .iter()
        .fold(Vector3::zeros(), |acc, p| acc + p.coords)
        / count;
    let mut sum_sq = 0.0;
    let mut max_deviation: f64 = 0.0;
    for p in samples {
        let d = (p.coords - mean).norm();
        sum_sq += d * d;
        max_deviation = max_deviation.max(d);
    }
    Spread {
        mean: Point3::from(mean),
        rms_mm: (sum_sq / count).sqrt(),
        max_deviation_mm: max_deviation,
        count: samples.len(),
    }
}

/// The coordinate-wise median of a non-empty set (robust to a minority of outliers).
fn coordinate_median(samples: &[Point3<f64>]) -> Point3<f64> {
    let axis = |k: usize| {
        let mut v: Vec<f64> = samples.iter().map(|p| p[k]).collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    Point3::new(axis(0), axis(1), axis(2))
}
