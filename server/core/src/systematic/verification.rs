//! Tool verification: before navigation the wearer rests the calibrated tool's tip in a divot
//! of known position; the tip error is the distance from the mean measured tip to the divot, in
//! the frame of the body that carries the divot, and a tool beyond the application's tolerance
//! must be re-calibrated.
//!
//! The configuration schema has no tolerance field yet, so the tolerance is an argument.

use nalgebra::{Point3, Vector3};
use serde::Serialize;
use thiserror::Error;

/// Limits of [`verify_tool`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct VerificationConfig {
    /// The application's tip tolerance, mm.
    pub tolerance_mm: f64,
    /// Fewest samples. Default 10.
    pub min_samples: usize,
    /// Largest RMS scatter of the tip samples about their mean, mm: more and the tip was not
    /// held in the divot. Default 1 mm.
    pub max_spread_rms_mm: f64,
}

impl VerificationConfig {
    pub fn with_tolerance_mm(tolerance_mm: f64) -> Self {
        Self {
            tolerance_mm,
            min_samples: 10,
            max_spread_rms_mm: 1.0,
        }
    }
}

/// The outcome, for the display and the session log.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ToolVerification {
    pub tool: String,
    /// The divot touched (its name in the configuration).
    pub divot: String,
    /// When the capture ended, ns (the caller's clock).
    pub time_ns: i64,
    /// Distance from the mean measured tip to the divot, mm.
    pub tip_error_mm: f64,
    /// Mean measured tip minus the divot, in the divot's body frame, mm.
    pub tip_error_vector_mm: Vector3<f64>,
    /// RMS scatter of the tip samples, mm.
    pub spread_rms_mm: f64,
    pub samples_used: usize,
    pub tolerance_mm: f64,
    /// `tip_error_mm <= tolerance_mm`. A failed tool must be re-calibrated.
    pub passed: bool,
}

/// Why a verification could not be made (a failed tool is not an error: see
/// [`ToolVerification::passed`]).
#[derive(Debug, Clone, PartialEq, Error)]
pub enum VerificationError {
    #[error(
        "too few tip samples in the divot: {actual}, {required} required (is the tool tracked?)"
    )]
    TooFewSamples { required: usize, actual: usize },
    #[error("tip sample {index} is not finite")]
    NonFinite { index: usize },
    #[error(
        "the tip was not held still in the divot: scatter {spread_rms_mm:.2} mm RMS > {max_spread_rms_mm} mm"
    )]
    NotHeld {
        spread_rms_mm: f64,
        max_spread_rms_mm: f64,
    },
    #[error("tolerance must be positive and finite, got {tolerance_mm} mm")]
    BadTolerance { tolerance_mm: f64 },
}

/// Verifies `tool` from its tip samples and the divot, both in the divot's body frame (mm).
///
/// # Errors
/// [`VerificationError`] as documented on its variants.
pub fn verify_tool(
    tool: &str,
    divot: &str,
    tip_samples_mm: &[Point3<f64>],
    divot_mm: &Point3<f64>,
    time_ns: i64,
    config: &VerificationConfig,
) -> Result<ToolVerification, VerificationError> {
    if !(config.tolerance_mm.is_finite() && config.tolerance_mm > 0.0) {
        return Err(VerificationError::BadTolerance {
            tolerance_mm: config.tolerance_mm,
        });
    }
    let required = config.min_samples.max(1);
    if tip_samples_mm.len() < required {
        return Err(VerificationError::TooFewSamples {
            required,
            actual: tip_samples_mm.len(),
        });
    }
    if let Some(index) = tip_samples_mm
        .iter()
        .position(|p| !p.coords.iter().all(|v| v.is_finite()))
    {
        return Err(VerificationError::NonFinite { index });
    }
    let n = tip_samples_mm.len() as f64;
    let mean = tip_samples_mm
        .iter()
        .map(|p| p.coords)
        .sum::<Vector3<f64>>()
        / n;
    let spread_rms_mm = (tip_samples_mm
        .iter()
        .map(|p| (p.coords - mean).norm_squared())
        .sum::<f64>()
        / n)
        .sqrt();
    if spread_rms_mm > config.max_spread_rms_mm {
        return Err(VerificationError::NotHeld {
            spread_rms_mm,
            max_spread_rms_mm: config.max_spread_rms_mm,
        });
    }
    let error = mean - divot_mm.coords;
    Ok(ToolVerification {
        tool: tool.into(),
        divot: divot.into(),
        time_ns,
        tip_error_mm: error.norm(),
        tip_error_vector_mm: error,
        spread_rms_mm,
        samples_used: tip_samples_mm.len(),
        tolerance_mm: config.tolerance_mm,
        passed: error.norm() <= config.tolerance_mm,
    })
}
