//! Marker print scale: printers and copiers scale by a percent or so, and a marker printed `s`
//! times its configured size makes every pose `1/s` times too close (PnP with the configured
//! edge scales the marker's position about the camera centre).
//!
//! Two estimates:
//! - **From a body's own geometry** ([`scale_from_body`]): with several markers on one body, the
//!   markers' centres measured one by one (per-marker PnP with the configured edge) are the
//!   configured centres scaled by `1/s`; `s` is the ratio of the configured to the measured
//!   inter-marker distances, per frame, averaged over frames. Assumes the markers' *positions*
//!   come from the body's construction (CAD, drilled mounts) and only their print is off, and
//!   that one body's markers share one print.
//! - **From a known distance** ([`scale_from_known_distance`]): the pointer touches two divots of
//!   known spacing; the measured spacing is the known one over `s`. Assumes the pointer and the
//!   body the divots are measured in share one print and the tip was pivot-calibrated with it
//!   (then every tip position scales by `1/s` with the rest).
//!
//! The correction ([`PrintScaleCorrection`]) multiplies a marker's configured edge by `s`.

use nalgebra::Point3;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Scale error above which the wearer is warned, percent (0.5 %, the default warning
/// threshold; the operator's focal-length warning uses the same).
pub const DEFAULT_WARN_THRESHOLD_PCT: f64 = 0.5;

/// One marker's centre in one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct MarkerCentre {
    /// The marker's name (configuration).
    pub marker: String,
    /// Its configured centre in the body frame, mm.
    pub configured_in_body_mm: Point3<f64>,
    /// Its centre measured alone (per-marker PnP with the configured edge), camera frame, mm.
    pub measured_in_camera_mm: Point3<f64>,
}

/// How the scale was found.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub enum ScaleMethod {
    /// From the body's own inter-marker distances.
    BodyGeometry { body: String },
    /// From two touched divots of known spacing.
    KnownDistance,
}

/// An estimated print scale (printed size / configured size).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PrintScaleEstimate {
    pub method: ScaleMethod,
    pub scale: f64,
    /// Standard error of `scale`.
    pub uncertainty: f64,
    /// Frames (body geometry) or samples (known distance) used.
    pub samples_used: usize,
    /// The markers it applies to.
    pub markers: Vec<String>,
}

impl PrintScaleEstimate {
    /// Scale error, percent (`(s − 1) · 100`).
    pub fn error_pct(&self) -> f64 {
        (self.scale - 1.0) * 100.0
    }

    /// Whether the error exceeds `threshold_pct` (see [`DEFAULT_WARN_THRESHOLD_PCT`]).
    pub fn warrants_warning(&self, threshold_pct: f64) -> bool {
        self.error_pct().abs() > threshold_pct
    }

    /// The per-marker corrections to apply once the operator accepts.
    pub fn corrections(&self) -> Vec<PrintScaleCorrection> {
        self.markers
            .iter()
            .map(|m| PrintScaleCorrection {
                marker: m.clone(),
                scale: self.scale,
            })
            .collect()
    }
}

/// An accepted correction: the marker's printed edge is `scale` times the configured one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PrintScaleCorrection {
    pub marker: String,
    pub scale: f64,
}

impl PrintScaleCorrection {
    /// The edge to track the marker with, mm.
    pub fn corrected_edge_mm(&self, configured_edge_mm: f64) -> f64 {
        configured_edge_mm * self.scale
    }
}

/// Limits of the scale estimates.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PrintScaleConfig {
    /// Fewest frames (body geometry) or samples per divot (known distance). Default 10.
    pub min_samples: usize,
    /// Shortest configured distance between two markers (or divots) that counts, mm. Default
    /// 30 mm: the relative error of a distance grows as it shrinks.
    pub min_baseline_mm: f64,
    /// Largest accepted standard error of the scale. Default 0.001 (0.1 %).
    pub max_uncertainty: f64,
    /// Scales outside `1 ± max_deviation` are refused as a wrong body or board, not a print
    /// error. Default 0.1.
    pub max_deviation: f64,
}

impl Default for PrintScaleConfig {
    fn default() -> Self {
        Self {
            min_samples: 10,
            min_baseline_mm: 30.0,
            max_uncertainty: 0.001,
            max_deviation: 0.1,
        }
    }
}

/// Why no scale was estimated.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum PrintScaleError {
    #[error(
        "too few usable samples for the print scale: {actual}, {required} required (are two markers {min_baseline_mm} mm apart or more in view together?)"
    )]
    TooFewSamples {
        required: usize,
        actual: usize,
        min_baseline_mm: f64,
    },
    #[error("sample {index} is not finite")]
    NonFinite { index: usize },
    #[error("scale {scale:.4} ±{uncertainty:.4} is too uncertain (max ±{max_uncertainty})")]
    TooUncertain {
        scale: f64,
        uncertainty: f64,
        max_uncertainty: f64,
    },
    #[error(
        "scale {scale:.4} is implausible for a print error (max deviation {max_deviation}): wrong body, divots or configuration?"
    )]
    Implausible { scale: f64, max_deviation: f64 },
    #[error("known distance must be positive and finite, got {known_mm} mm")]
    BadKnownDistance { known_mm: f64 },
}

fn mean_and_standard_error(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    (mean, (var / n).sqrt())
}

fn check(
    method: ScaleMethod,
    scale: f64,
    uncertainty: f64,
    samples_used: usize,
    markers: Vec<String>,
    config: &PrintScaleConfig,
) -> Result<PrintScaleEstimate, PrintScaleError> {
    if !scale.is_finite() || (scale - 1.0).abs() > config.max_deviation {
        return Err(PrintScaleError::Implausible {
            scale,
            max_deviation: config.max_deviation,
        });
    }
    if !uncertainty.is_finite() || uncertainty > config.max_uncertainty {
        return Err(PrintScaleError::TooUncertain {
            scale,
            uncertainty,
            max_uncertainty: config.max_uncertainty,
        });
    }
    Ok(PrintScaleEstimate {
        method,
        scale,
        uncertainty,
        samples_used,
        markers,
    })
}

/// Print scale of `body`'s markers from their measured centres, one slice per frame; see the
/// module docs.
///
/// # Errors
/// [`PrintScaleError`] as documented on its variants.
pub fn scale_from_body(
    body: &str,
    frames: &[Vec<MarkerCentre>],
    config: &PrintScaleConfig,
) -> Result<PrintScaleEstimate, PrintScaleError> {
    let mut per_frame = Vec::new();
    let mut markers: Vec<String> = Vec::new();
    for (index, frame) in frames.iter().enumerate() {
        if frame.iter().any(|c| {
            !c.configured_in_body_mm.coords.iter().all(|v| v.is_finite())
                || !c.measured_in_camera_mm.coords.iter().all(|v| v.is_finite())
        }) {
            return Err(PrintScaleError::NonFinite { index });
        }
        let (mut configured, mut measured) = (0.0, 0.0);
        for (i, a) in frame.iter().enumerate() {
            for b in &frame[i + 1..] {
                let d = (a.configured_in_body_mm - b.configured_in_body_mm).norm();
                if d >= config.min_baseline_mm {
                    configured += d;
                    measured += (a.measured_in_camera_mm - b.measured_in_camera_mm).norm();
                    for m in [&a.marker, &b.marker] {
                        if !markers.contains(m) {
                            markers.push(m.clone());
                        }
                    }
                }
            }
        }
        if configured > 0.0 && measured > 0.0 {
            per_frame.push(configured / measured);
        }
    }
    let required = config.min_samples.max(2);
    if per_frame.len() < required {
        return Err(PrintScaleError::TooFewSamples {
            required,
            actual: per_frame.len(),
            min_baseline_mm: config.min_baseline_mm,
        });
    }
    let (scale, uncertainty) = mean_and_standard_error(&per_frame);
    check(
        ScaleMethod::BodyGeometry { body: body.into() },
        scale,
        uncertainty,
        per_frame.len(),
        markers,
        config,
    )
}

/// Print scale from the tip positions measured while touching divot A and divot B (any one
/// frame, e.g. the reference body's, mm) and their known spacing; `markers` are the markers the
/// result applies to (the pointer's and the reference's). See the module docs.
///
/// # Errors
/// [`PrintScaleError`] as documented on its variants.
pub fn scale_from_known_distance(
    tip_at_a_mm: &[Point3<f64>],
    tip_at_b_mm: &[Point3<f64>],
    known_mm: f64,
    markers: Vec<String>,
    config: &PrintScaleConfig,
) -> Result<PrintScaleEstimate, PrintScaleError> {
    if !(known_mm.is_finite() && known_mm > 0.0) {
        return Err(PrintScaleError::BadKnownDistance { known_mm });
    }
    let required = config.min_samples.max(2);
    let actual = tip_at_a_mm.len().min(tip_at_b_mm.len());
    if actual < required || known_mm < config.min_baseline_mm {
        return Err(PrintScaleError::TooFewSamples {
            required,
            actual,
            min_baseline_mm: config.min_baseline_mm,
        });
    }
    for (index, p) in tip_at_a_mm.iter().chain(tip_at_b_mm).enumerate() {
        if !p.coords.iter().all(|v| v.is_finite()) {
            return Err(PrintScaleError::NonFinite { index });
        }
    }
    let mean = |ps: &[Point3<f64>]| {
        ps.iter().map(|p| p.coords).sum::<nalgebra::Vector3<f64>>() / ps.len() as f64
    };
    let (a, b) = (mean(tip_at_a_mm), mean(tip_at_b_mm));
    let d = b - a;
    let measured = d.norm();
    let u = d / measured.max(1e-12);
    // Variance of the mean along the baseline, each end.
    let var_mean = |ps: &[Point3<f64>], m: &nalgebra::Vector3<f64>| {
        let n = ps.len() as f64;
        ps.iter()
            .map(|p| (p.coords - m).dot(&u).powi(2))
            .sum::<f64>()
            / (n - 1.0).max(1.0)
            / n
    };
    let sigma_d = (var_mean(tip_at_a_mm, &a) + var_mean(tip_at_b_mm, &b)).sqrt();
    let scale = known_mm / measured;
    check(
        ScaleMethod::KnownDistance,
        scale,
        scale * sigma_d / measured,
        actual,
        markers,
        config,
    )
}
