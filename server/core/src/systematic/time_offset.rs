//! Frame-to-pose time offset from natural head motion while a static body is in view.
//!
//! Method: a static body's world pose `hmd_from_body_k = H(t_k − τ) · camera_from_body_k`,
//! with `H` the head pose stream at the frame's capture time less the candidate offset `τ`, is
//! constant only for the right `τ`; for a wrong one it moves with head velocity. We track a few
//! points of the body (its origin and points `lever_mm` along its axes, so that rotation
//! counts) and minimise the scatter of their world positions about their means over `τ`: a
//! coarse grid over `±max_offset`, then Gauss–Newton on the linearisation
//! `p_kj(τ + δ) ≈ p_kj(τ) + δ · ∂p_kj/∂τ` (central differences), i.e. the regression of the
//! world-pose residual on the (head-)velocity it would have.
//!
//! The head pose stream is read *smoothed* (a local-linear Gaussian kernel of one sample
//! spacing, [`PoseStream::smoothed`]), not interpolated: a headset's per-sample pose jitter,
//! interpolated between two samples, has a variance that depends on where between them the
//! shifted time falls (lowest half-way), and with jitter of 0.5 mm / 0.1° that term dominated
//! the scatter, pulling the estimate toward half a sample period (16.7 ms at 30 Hz: a true
//! 0 ms read +13 ms, a true 20 ms 17.7 ms). The velocity the residual is regressed on is read
//! from a stream smoothed four times more (an instrument: the jitter's own τ-derivative would
//! otherwise inflate the apparent information, and the standard error with it would be too
//! small). The uncertainty is the heteroscedasticity-robust (sandwich) standard error of that
//! regression, with blocks of consecutive frames of at least a second as units (neighbouring
//! frames share smoothed jitter and slow systematic errors).
//!
//! Assumes the body does not move, the head does (the information is the spread of the
//! velocities), the offset is constant over the window, and the stream's jitter is not
//! correlated over much more than a sample. Pose jitter and detection noise average out;
//! systematic errors that are not correlated with velocity (a wrong scale or focal length
//! correlates with head *position*) do not bias it over a long enough window.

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

/// Smoothing of the velocity the residual is regressed on, in units of the stream's
/// smoothing: see the module docs.
const INSTRUMENT_SMOOTHING: f64 = 4.0;
/// Shortest block of consecutive frames in the standard error, s.
const BLOCK_S: f64 = 1.0;
/// Fewest blocks in the standard error.
const MIN_BLOCKS: usize = 8;

/// Per frame, the four tracked points' residuals (or velocities), mm (or mm/ns).
type PerFrame = Vec<[Vector3<f64>; 4]>;

struct Problem<'a> {
    samples: Vec<StaticBodySample>,
    stream: &'a PoseStream,
    points: [Point3<f64>; 4],
    /// Smoothing of the head pose stream, ns (see [`PoseStream::smoothed`]).
    smoothing_ns: f64,
}

impl Problem<'_> {
    /// World points of frame `k` for offset `tau_ns`.
    fn world(
        &self,
        k: usize,
        tau_ns: f64,
        smoothing_ns: f64,
    ) -> Result<[Vector3<f64>; 4], PoseStreamError> {
        let s = &self.samples[k];
        let h = self
            .stream
            .smoothed(s.capture_time_ns - tau_ns.round() as i64, smoothing_ns)?;
        let m = h * s.camera_from_body;
        Ok(self.points.map(|p| (m * p).coords))
    }

    /// Per-frame residuals from the means and the total squared scatter.
    fn residuals(&self, tau_ns: f64) -> Result<(PerFrame, f64), PoseStreamError> {
        self.residuals_smoothed(tau_ns, self.smoothing_ns)
    }

    /// As [`Self::residuals`] with another smoothing of the head pose stream.
    fn residuals_smoothed(
        &self,
        tau_ns: f64,
        smoothing_ns: f64,
    ) -> Result<(PerFrame, f64), PoseStreamError> {
        let world = (0..self.samples.len())
            .map(|k| self.world(k, tau_ns, smoothing_ns))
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
    // One sample spacing of smoothing: the jitter of the stream no longer depends on where
    // between two samples a shifted time falls (module docs).
    let smoothing_ns = stream.median_spacing_ns().unwrap_or(0) as f64;
    let reach = max_ns as i64 + 2 * h_ns as i64 + (3.0 * smoothing_ns).ceil() as i64;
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
        smoothing_ns,
    };
    let fail = |_: PoseStreamError| TimeOffsetError::TooFewSamples {
        required,
        actual: 0,
    };
    let n = problem.samples.len();
    let points = (n * 4) as f64;

    // Information: spread of the velocities at τ = 0.
    let velocity_smoothed = |tau: f64, smoothing: f64| -> Result<PerFrame, TimeOffsetError> {
        let (plus, _) = problem
            .residuals_smoothed(tau + h_ns, smoothing)
            .map_err(fail)?;
        let (minus, _) = problem
            .residuals_smoothed(tau - h_ns, smoothing)
            .map_err(fail)?;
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
    let velocity = |tau: f64| velocity_smoothed(tau, smoothing_ns);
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
    // Blocks of the sandwich variance: at least `BLOCK_S` and 10 samples long, at least
    // `MIN_BLOCKS` of them.
    let t0 = problem
        .samples
        .iter()
        .map(|s| s.capture_time_ns)
        .min()
        .unwrap_or(0);
    let t1 = problem
        .samples
        .iter()
        .map(|s| s.capture_time_ns)
        .max()
        .unwrap_or(0);
    let span_ns = (t1 - t0).max(1) as f64;
    let block_ns = (BLOCK_S * 1e9)
        .max(10.0 * span_ns / n as f64)
        .min(span_ns / MIN_BLOCKS as f64)
        .max(1.0);
    let blocks = (span_ns / block_ns).floor() as usize + 1;
    let block_of: Vec<usize> = problem
        .samples
        .iter()
        .map(|s| (((s.capture_time_ns - t0) as f64 / block_ns) as usize).min(blocks - 1))
        .collect();
    // Gauss–Newton.
    let mut tau = best.0;
    let mut sigma_ns = f64::INFINITY;
    for _ in 0..20 {
        let (r, _) = problem.residuals(tau).map_err(fail)?;
        let g = velocity(tau)?;
        let z = velocity_smoothed(tau, INSTRUMENT_SMOOTHING * smoothing_ns)?;
        let (mut num, mut den) = (0.0, 0.0);
        for ((rk, gk), zk) in r.iter().zip(&g).zip(&z) {
            for ((rj, gj), zj) in rk.iter().zip(gk).zip(zk) {
                num += rj.dot(zj);
                den += gj.dot(zj);
            }
        }
        if den <= 0.0 {
            break;
        }
        let delta = -num / den;
        tau = (tau + delta).clamp(-max_ns, max_ns);
        // Sandwich variance with the residuals after the step (linearised), the scores summed
        // over blocks of consecutive frames (batch means): neighbouring frames share the
        // smoothed head-pose jitter and slow systematic errors, so single frames are not
        // independent units.
        let mut block_scores = vec![0.0; blocks];
        for (((rk, gk), zk), b) in r.iter().zip(&g).zip(&z).zip(&block_of) {
            let e: f64 = rk
                .iter()
                .zip(gk)
                .zip(zk)
                .map(|((rj, gj), zj)| (rj + gj * delta).dot(zj))
                .sum();
            block_scores[*b] += e;
        }
        let used = block_scores.iter().filter(|e| **e != 0.0).count().max(2) as f64;
        let meat: f64 = block_scores.iter().map(|e| e * e).sum();
        sigma_ns = meat.sqrt() / den * (used / (used - 1.0)).sqrt();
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_noise::Noise;
    use nalgebra::{Translation3, UnitQuaternion};

    /// Slow head sway (0.1–0.4 Hz, 30 mm, a few degrees), as the simulator's head model.
    fn head(t_s: f64) -> Isometry3<f64> {
        let tau = std::f64::consts::TAU;
        Isometry3::from_parts(
            Translation3::new(
                18.0 * (tau * 0.11 * t_s).sin() + 12.0 * (tau * 0.37 * t_s + 1.0).sin(),
                18.0 * (tau * 0.07 * t_s + 2.0).sin() + 12.0 * (tau * 0.29 * t_s).sin(),
                9.0 * (tau * 0.05 * t_s).sin() + 6.0 * (tau * 0.23 * t_s + 0.5).sin(),
            ),
            UnitQuaternion::from_euler_angles(
                0.05 * (tau * 0.09 * t_s + 0.3).sin() + 0.02 * (tau * 0.31 * t_s).sin(),
                0.05 * (tau * 0.06 * t_s + 1.3).sin() + 0.02 * (tau * 0.27 * t_s).sin(),
                0.02 * (tau * 0.13 * t_s).sin(),
            ),
        )
    }

    /// A static body 500 mm away, seen exactly, by a head whose reported pose (30 Hz, stamped
    /// with the frame) is `offset_ms` late and carries per-frame jitter in the camera frame, as
    /// the simulator's headset error model does.
    fn capture(
        offset_ms: f64,
        jitter_mm: f64,
        jitter_deg: f64,
        frames: usize,
        seed: u64,
    ) -> (Vec<StaticBodySample>, PoseStream) {
        let hmd_from_body = Isometry3::translation(-170.0, 20.0, 520.0);
        let mut noise = Noise(seed);
        let mut stamped = Vec::new();
        let mut samples = Vec::new();
        for k in 0..frames {
            let t_ns = (k as f64 * 1e9 / 30.0).round() as i64;
            let t_s = t_ns as f64 * 1e-9;
            let jitter = Isometry3::new(
                noise.vector(jitter_mm),
                noise.vector(jitter_deg.to_radians()),
            );
            stamped.push((t_ns, head(t_s + offset_ms * 1e-3) * jitter));
            samples.push(StaticBodySample {
                capture_time_ns: t_ns,
                camera_from_body: head(t_s).inverse() * hmd_from_body,
            });
        }
        let stream = PoseStream::from_samples(&stamped, 0).unwrap();
        (samples, stream)
    }

    /// Bias bound of the mean over `SEEDS` captures, ms: the spread of one 600-frame estimate
    /// under this jitter is ≈1.3 ms, of the mean ≈0.5 ms; the bias this guards against (the
    /// estimate pulled toward half a frame, 16.7 ms at 30 Hz) was +13 ms at a true 0 ms.
    const MEAN_BIAS_BOUND_MS: f64 = 1.5;
    const SEEDS: u64 = 8;

    fn estimates(offset_ms: f64) -> Vec<TimeOffsetEstimate> {
        (0..SEEDS)
            .map(|seed| {
                let (s, st) = capture(offset_ms, 0.5, 0.1, 600, 100 + seed);
                estimate_time_offset(&s, &st, &TimeOffsetConfig::default()).unwrap()
            })
            .collect()
    }

    #[test]
    fn head_pose_jitter_does_not_pull_the_offset_toward_half_a_frame() {
        for offset_ms in [0.0, 20.0, -15.0] {
            let e = estimates(offset_ms);
            let mean = e.iter().map(|e| e.offset_ms).sum::<f64>() / e.len() as f64;
            assert!(
                (mean - offset_ms).abs() < MEAN_BIAS_BOUND_MS,
                "{offset_ms} ms: mean {mean:.2} ms over {SEEDS} seeds"
            );
        }
    }

    #[test]
    fn uncertainty_under_head_pose_jitter_matches_the_spread() {
        // The standard error is used as such: the RMS of error / σ over seeds stays near 1
        // (1.15 over 30 seeds of 900 frames; per-frame units gave 1.4, and without the
        // instrument 1.4 too).
        let e = estimates(20.0);
        let z_rms = (e
            .iter()
            .map(|e| ((e.offset_ms - 20.0) / e.uncertainty_ms).powi(2))
            .sum::<f64>()
            / e.len() as f64)
            .sqrt();
        assert!(z_rms > 0.5 && z_rms < 1.8, "z RMS {z_rms:.2}");
    }

    #[test]
    fn smoothed_stream_follows_smooth_motion_and_averages_jitter() {
        let (_, exact) = capture(0.0, 0.0, 0.0, 90, 1);
        let (_, noisy) = capture(0.0, 0.5, 0.0, 90, 1);
        let sigma = exact.median_spacing_ns().unwrap() as f64;
        assert!((sigma - 1e9 / 30.0).abs() < 1.0);
        let (mut bias, mut raw, mut smooth) = (0.0f64, 0.0, 0.0);
        let times: Vec<i64> = (20..70).map(|k| k * 33_333_333 + 11_000_000).collect();
        for &t in &times {
            let truth = head(t as f64 * 1e-9).translation.vector;
            let s = exact.smoothed(t, sigma).unwrap();
            bias = bias.max((s.translation.vector - truth).norm());
            raw += (noisy.interpolate(t).unwrap().translation.vector - truth).norm_squared();
            smooth += (noisy.smoothed(t, sigma).unwrap().translation.vector - truth).norm_squared();
        }
        // Sway acceleration ≤ 70 mm/s², σ = 33 ms: bias ≈ a·σ²/2 < 0.05 mm.
        assert!(bias < 0.05, "bias {bias} mm");
        // White jitter: variance at σ = Δ about 0.28 of one sample's (interpolated: 0.5–1).
        assert!(
            smooth < 0.6 * raw,
            "smoothed {smooth} vs interpolated {raw}"
        );
    }
}
