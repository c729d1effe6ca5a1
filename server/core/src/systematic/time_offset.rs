//! Frame-to-pose time offset from natural head motion while a static body is in view.
//!
//! Method: a static body's world pose `hmd_from_body_k = H(t_k − τ) · camera_from_body_k`,
//! with `H` the head pose stream interpolated at the frame's capture time less the candidate
//! offset `τ`, is constant only for the right `τ`; for a wrong one it moves with head velocity.
//! We track a few points of the body (its origin and points `lever_mm` along its axes, so that
//! rotation counts) and minimise the scatter of their world positions about their means over
//! `τ`: a coarse grid over `±max_offset`, then Gauss–Newton on the linearisation
//! `p_kj(τ + δ) ≈ p_kj(τ) + δ · ∂p_kj/∂τ` (central differences), i.e. the regression of the
//! world-pose residual on the (head-)velocity it would have. The uncertainty is the
//! heteroscedasticity-robust (sandwich) standard error of that regression, with each frame's
//! residuals as one unit (points of one frame share its noise).
//!
//! Assumes the body does not move, the head does (the information is the spread of the
//! velocities), and the offset is constant over the window. Pose jitter and detection noise
//! average out; systematic errors that are not correlated with velocity (a wrong scale or focal
//! length correlates with head *position*) do not bias it over a long enough window.

use nalgebra::{Isometry3, Point3, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::pose_stream::{PoseStream, PoseStreamError};
use crate::geometry::isometry_is_finite;

/// One frame's measurement of the static body.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StaticBodySample {
    /// The frame's capture time (the time it is stamped with), ns.
    pub capture_time_ns: i64,
    /// The body measured in the frame's camera (mm).
    pub camera_from_body: Isometry3<f64>,
}

/// Limits of [`estimate_time_offset`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TimeOffsetConfig {
    /// Largest offset searched, either sign, ms. Default 100 ms.
    pub max_offset_ms: f64,
    /// Fewest samples. Default 60 (2 s at 30 Hz).
    pub min_samples: usize,
    /// Smallest RMS speed of the tracked body points relative to the head-carried camera, mm/s,
    /// below which there is no head motion to learn from. Default 5 mm/s.
    pub min_rms_speed_mm_per_s: f64,
    /// Largest accepted standard error, ms. Default 3 ms.
    pub max_uncertainty_ms: f64,
    /// Largest accepted RMS scatter of the body's world points at the best offset, mm: more and
    /// the body moved. Default 3 mm.
    pub max_residual_rms_mm: f64,
    /// Lever of the rotation points, mm. Default 50 mm.
    pub lever_mm: f64,
}

impl Default for TimeOffsetConfig {
    fn default() -> Self {
        Self {
            max_offset_ms: 100.0,
            min_samples: 60,
            min_rms_speed_mm_per_s: 5.0,
            max_uncertainty_ms: 3.0,
            max_residual_rms_mm: 3.0,
            lever_mm: 50.0,
        }
    }
}

/// An estimated offset: the pose stamped `t` is the camera's pose at `t + offset`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TimeOffsetEstimate {
    pub offset_ms: f64,
    /// Standard error, ms.
    pub uncertainty_ms: f64,
    /// RMS scatter of the body's world points at the estimate, mm.
    pub residual_rms_mm: f64,
    /// RMS scatter without compensation (offset 0), mm.
    pub uncompensated_residual_rms_mm: f64,
    /// RMS speed that carried the information, mm/s.
    pub rms_speed_mm_per_s: f64,
    pub samples_used: usize,
}

impl TimeOffsetEstimate {
    /// The compensation this estimate stands for.
    pub fn compensation(&self) -> super::pose_stream::TimeOffsetCompensation {
        super::pose_stream::TimeOffsetCompensation {
            offset_ns: (self.offset_ms * 1e6).round() as i64,
        }
    }
}

/// Why no offset was estimated.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum TimeOffsetError {
    #[error(
        "too few frames of the static body for the time offset: {actual} usable, {required} required (is it tracked, and the head pose stream covering the frames?)"
    )]
    TooFewSamples { required: usize, actual: usize },
    #[error("static-body sample {index} is not finite")]
    NonFinite { index: usize },
    #[error(
        "no head motion: RMS speed {rms_speed_mm_per_s:.2} mm/s < {required_mm_per_s} mm/s; move the head naturally while looking at the static body"
    )]
    NoHeadMotion {
        rms_speed_mm_per_s: f64,
        required_mm_per_s: f64,
    },
    #[error(
        "time offset {offset_ms:.1} ms is too uncertain: ±{uncertainty_ms:.2} ms > {max_uncertainty_ms} ms (more, livelier head motion needed)"
    )]
    TooUncertain {
        offset_ms: f64,
        uncertainty_ms: f64,
        max_uncertainty_ms: f64,
    },
    #[error(
        "the body moved: world scatter {residual_rms_mm:.2} mm RMS at the best offset > {max_residual_rms_mm} mm"
    )]
    BodyMoved {
        residual_rms_mm: f64,
        max_residual_rms_mm: f64,
    },
    #[error("best offset lies at the edge of the ±{max_offset_ms} ms search")]
    AtSearchEdge { max_offset_ms: f64 },
}

/// Per frame, the four tracked points' residuals (or velocities), mm (or mm/ns).
type PerFrame = Vec<[Vector3<f64>; 4]>;

struct Problem<'a> {
    samples: Vec<StaticBodySample>,
    stream: &'a PoseStream,
    points: [Point3<f64>; 4],
}

impl Problem<'_> {
    /// World points of frame `k` for offset `tau_ns`.
    fn world(&self, k: usize, tau_ns: f64) -> Result<[Vector3<f64>; 4], PoseStreamError> {
        let s = &self.samples[k];
        let h = self
            .stream
            .interpolate(s.capture_time_ns - tau_ns.round() as i64)?;
        let m = h * s.camera_from_body;
        Ok(self.points.map(|p| (m * p).coords))
    }

    /// Per-frame residuals from the means and the total squared scatter.
    fn residuals(&self, tau_ns: f64) -> Result<(PerFrame, f64), PoseStreamError> {
        let world = (0..self.samples.len())
            .map(|k| self.world(k, tau_ns))
            .collect::<Result<Vec<_>, _>>()?;
        let n = world.len().max(1) as f64;
        let mut mean = [Vector3::zeros(); 4];
        for w in &world {
            for (m, p) in mean.iter_mut().zip(w) {
                *m += p / n;
            }
        }
        let mut sum = 0.0;
        let r = world
            .iter()
            .map(|w| {
                let mut r = [Vector3::zeros(); 4];
                for ((r, p), m) in r.iter_mut().zip(w).zip(&mean) {
                    *r = p - m;
                    sum += r.norm_squared();
                }
                r
            })
            .collect();
        Ok((r, sum))
    }
}

/// Estimates the frame-to-pose time offset; see the module docs.
///
/// `stream` holds the head poses as the headset stamped them (`hmd_from_camera` per stamp);
/// samples whose shifted times fall outside it are left out.
///
/// # Errors
/// [`TimeOffsetError`] as documented on its variants.
pub fn estimate_time_offset(
    samples: &[StaticBodySample],
    stream: &PoseStream,
    config: &TimeOffsetConfig,
) -> Result<TimeOffsetEstimate, TimeOffsetError> {
    if let Some(index) = samples
        .iter()
        .position(|s| !isometry_is_finite(&s.camera_from_body))
    {
        return Err(TimeOffsetError::NonFinite { index });
    }
    let max_ns = config.max_offset_ms.abs() * 1e6;
    let h_ns = 1e6; // central-difference step, 1 ms
    let reach = max_ns as i64 + 2 * h_ns as i64;
    let usable: Vec<StaticBodySample> = samples
        .iter()
        .filter(|s| {
            stream.interpolate(s.capture_time_ns - reach).is_ok()
                && stream.interpolate(s.capture_time_ns + reach).is_ok()
        })
        .copied()
        .collect();
    let required = config.min_samples.max(3);
    if usable.len() < required {
        return Err(TimeOffsetError::TooFewSamples {
            required,
            actual: usable.len(),
        });
    }
    let l = config.lever_mm;
    let problem = Problem {
        samples: usable,
        stream,
        points: [
            Point3::origin(),
            Point3::new(l, 0.0, 0.0),
            Point3::new(0.0, l, 0.0),
            Point3::new(0.0, 0.0, l),
        ],
    };
    let fail = |_: PoseStreamError| TimeOffsetError::TooFewSamples {
        required,
        actual: 0,
    };
    let n = problem.samples.len();
    let points = (n * 4) as f64;

    // Information: spread of the velocities at τ = 0.
    let velocity = |tau: f64| -> Result<PerFrame, TimeOffsetError> {
        let (plus, _) = problem.residuals(tau + h_ns).map_err(fail)?;
        let (minus, _) = problem.residuals(tau - h_ns).map_err(fail)?;
        Ok(plus
            .iter()
            .zip(&minus)
            .map(|(p, m)| {
                // d p / d τ in mm per ns (centred: residuals are already mean-free).
                let mut g = [Vector3::zeros(); 4];
                for ((g, p), m) in g.iter_mut().zip(p).zip(m) {
                    *g = (p - m) / (2.0 * h_ns);
                }
                g
            })
            .collect())
    };
    let g0 = velocity(0.0)?;
    let speed_sq: f64 = g0.iter().flatten().map(|g| g.norm_squared()).sum::<f64>() / points;
    let rms_speed_mm_per_s = speed_sq.sqrt() * 1e9;
    if rms_speed_mm_per_s < config.min_rms_speed_mm_per_s {
        return Err(TimeOffsetError::NoHeadMotion {
            rms_speed_mm_per_s,
            required_mm_per_s: config.min_rms_speed_mm_per_s,
        });
    }
    let (_, scatter0) = problem.residuals(0.0).map_err(fail)?;

    // Coarse grid, 2 ms steps.
    let step_ns = 2e6;
    let steps = (max_ns / step_ns).ceil() as i64;
    let mut best = (0.0, f64::INFINITY);
    for k in -steps..=steps {
        let tau = (k as f64 * step_ns).clamp(-max_ns, max_ns);
        let (_, s) = problem.residuals(tau).map_err(fail)?;
        if s < best.1 {
            best = (tau, s);
        }
    }
    // Gauss–Newton.
    let mut tau = best.0;
    let mut sigma_ns = f64::INFINITY;
    for _ in 0..20 {
        let (r, _) = problem.residuals(tau).map_err(fail)?;
        let g = velocity(tau)?;
        let (mut num, mut den) = (0.0, 0.0);
        for (rk, gk) in r.iter().zip(&g) {
            for (rj, gj) in rk.iter().zip(gk) {
                num += rj.dot(gj);
                den += gj.norm_squared();
            }
        }
        if den <= 0.0 {
            break;
        }
        let delta = -num / den;
        tau = (tau + delta).clamp(-max_ns, max_ns);
        // Sandwich variance with the residuals after the step (linearised).
        let mut meat = 0.0;
        for (rk, gk) in r.iter().zip(&g) {
            let e: f64 = rk
                .iter()
                .zip(gk)
                .map(|(rj, gj)| (rj + gj * delta).dot(gj))
                .sum();
            meat += e * e;
        }
        sigma_ns = meat.sqrt() / den * (n as f64 / (n as f64 - 1.0)).sqrt();
        if delta.abs() < 1e3 {
            break;
        }
    }
    let offset_ms = tau * 1e-6;
    if tau.abs() >= max_ns - 0.5e6 {
        return Err(TimeOffsetError::AtSearchEdge {
            max_offset_ms: config.max_offset_ms,
        });
    }
    let (_, scatter) = problem.residuals(tau).map_err(fail)?;
    let residual_rms_mm = (scatter / points).sqrt();
    if residual_rms_mm > config.max_residual_rms_mm {
        return Err(TimeOffsetError::BodyMoved {
            residual_rms_mm,
            max_residual_rms_mm: config.max_residual_rms_mm,
        });
    }
    let uncertainty_ms = sigma_ns * 1e-6;
    if !uncertainty_ms.is_finite() || uncertainty_ms > config.max_uncertainty_ms {
        return Err(TimeOffsetError::TooUncertain {
            offset_ms,
            uncertainty_ms,
            max_uncertainty_ms: config.max_uncertainty_ms,
        });
    }
    Ok(TimeOffsetEstimate {
        offset_ms,
        uncertainty_ms,
        residual_rms_mm,
        uncompensated_residual_rms_mm: (scatter0 / points).sqrt(),
        rms_speed_mm_per_s,
        samples_used: n,
    })
}
