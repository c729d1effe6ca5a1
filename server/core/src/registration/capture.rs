//! Landmark capture: the pointer tip held still on an anatomical landmark.
//!
//! Method: the capture is the arithmetic mean of the tip positions over the window (already in
//! the patient-reference frame: `reference_from_tool · tip_offset` per sample, computed by the
//! caller). Its spread (RMS and maximum distance from the mean) shows whether the pointer moved;
//! a moving pointer's mean is a point it merely passed through, so the capture is refused.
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
}

impl Default for CaptureConfig {
    fn default() -> Self {
        Self {
            min_samples: 10,
            max_spread_rms_mm: 0.5,
            max_deviation_mm: 1.5,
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
         (limits {max_spread_rms_mm} mm, {max_allowed_deviation_mm} mm)"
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
    let count = tip_in_reference_mm.len() as f64;
    let mean = tip_in_reference_mm
        .iter()
        .fold(Vector3::zeros(), |acc, p| acc + p.coords)
        / count;
    let mut sum_sq = 0.0;
    let mut max_deviation: f64 = 0.0;
    for p in tip_in_reference_mm {
        let d = (p.coords - mean).norm();
        sum_sq += d * d;
        max_deviation = max_deviation.max(d);
    }
    let spread_rms_mm = (sum_sq / count).sqrt();
    if spread_rms_mm > config.max_spread_rms_mm || max_deviation > config.max_deviation_mm {
        return Err(CaptureError::PointerMoved {
            spread_rms_mm,
            max_deviation_mm: max_deviation,
            max_spread_rms_mm: config.max_spread_rms_mm,
            max_allowed_deviation_mm: config.max_deviation_mm,
        });
    }
    Ok(Capture {
        position_mm: Point3::from(mean),
        spread_rms_mm,
        max_deviation_mm: max_deviation,
        sample_count: tip_in_reference_mm.len(),
    })
}
