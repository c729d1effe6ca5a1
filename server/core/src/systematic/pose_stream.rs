//! The head pose stream and the frame-to-pose time-offset compensator.
//!
//! A headset stamps each frame with a pose; when its pose is `offset` late (the pose stamped
//! `t` is the camera's true pose at `t + offset`), the camera's pose at a frame's capture time
//! `t` is the stream's pose at `t − offset`. The stream is interpolated between its two
//! neighbouring samples: translation linearly, rotation by slerp (shortest arc). Nothing is
//! extrapolated beyond the newest or oldest sample by more than a configured margin.

use std::collections::VecDeque;

use nalgebra::{Isometry3, Translation3};
use serde::Serialize;
use thiserror::Error;

use crate::geometry::isometry_is_finite;

/// A sample this far behind the newest one comes from a headset clock that restarted: frames
/// on one clock arrive out of order by milliseconds, never by this much.
pub const CLOCK_RESTART_NS: i64 = 10_000_000_000;

/// Why a pose could not be given for a time.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum PoseStreamError {
    /// The stream has no sample yet.
    #[error("the head pose stream is empty")]
    Empty,
    /// The time lies outside the stream (beyond the extrapolation margin).
    #[error("time {time_ns} ns lies outside the head pose stream [{first_ns}, {last_ns}] ns")]
    OutOfRange {
        time_ns: i64,
        first_ns: i64,
        last_ns: i64,
    },
    /// A pushed sample is older than the newest one, or not finite.
    #[error("head pose sample at {time_ns} ns rejected: {reason}")]
    BadSample { time_ns: i64, reason: &'static str },
}

/// Recent `hmd_from_camera` samples in time order, bounded in number.
#[derive(Debug, Clone)]
pub struct PoseStream {
    samples: VecDeque<(i64, Isometry3<f64>)>,
    capacity: usize,
    /// How far beyond either end a query may reach, holding the end pose, ns.
    margin_ns: i64,
}

impl PoseStream {
    /// A stream keeping the newest `capacity` samples (at least 2); queries may reach
    /// `margin_ns` beyond either end, where the end pose is held.
    pub fn new(capacity: usize, margin_ns: i64) -> Self {
        Self {
            samples: VecDeque::with_capacity(capacity.max(2)),
            capacity: capacity.max(2),
            margin_ns: margin_ns.max(0),
        }
    }

    /// A stream of the given samples (sorted by time, strictly increasing).
    ///
    /// # Errors
    /// [`PoseStreamError::BadSample`] for a sample out of order or not finite.
    pub fn from_samples(
        samples: &[(i64, Isometry3<f64>)],
        margin_ns: i64,
    ) -> Result<Self, PoseStreamError> {
        let mut s = Self::new(samples.len(), margin_ns);
        for (t, p) in samples {
            s.push(*t, *p)?;
        }
        Ok(s)
    }

    /// Appends the newest sample; the oldest is dropped beyond the capacity. A sample more
    /// than [`CLOCK_RESTART_NS`] behind the newest starts the stream afresh.
    ///
    /// # Errors
    /// [`PoseStreamError::BadSample`] if `time_ns` is not after the newest sample or the pose
    /// is not finite; the stream is unchanged.
    pub fn push(
        &mut self,
        time_ns: i64,
        hmd_from_camera: Isometry3<f64>,
    ) -> Result<(), PoseStreamError> {
        if !isometry_is_finite(&hmd_from_camera) {
            return Err(PoseStreamError::BadSample {
                time_ns,
                reason: "pose not finite",
            });
        }
        if let Some(&(newest_ns, _)) = self.samples.back() {
            // Far behind the newest: the headset's clock restarted, and its old samples are on
            // a time base that no longer exists. Keeping them would refuse every new one.
            if time_ns < newest_ns.saturating_sub(CLOCK_RESTART_NS) {
                self.samples.clear();
            } else if newest_ns >= time_ns {
                return Err(PoseStreamError::BadSample {
                    time_ns,
                    reason: "not after the newest sample",
                });
            }
        }
        if self.samples.len() == self.capacity {
            self.samples.pop_front();
        }
        self.samples.push_back((time_ns, hmd_from_camera));
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Oldest and newest sample times, ns.
    pub fn span_ns(&self) -> Option<(i64, i64)> {
        Some((self.samples.front()?.0, self.samples.back()?.0))
    }

    /// `hmd_from_camera` at `time_ns`, interpolated (see the module docs).
    ///
    /// # Errors
    /// [`PoseStreamError::Empty`], or [`PoseStreamError::OutOfRange`] beyond the margin.
    pub fn interpolate(&self, time_ns: i64) -> Result<Isometry3<f64>, PoseStreamError> {
        let (first_ns, last_ns) = self.span_ns().ok_or(PoseStreamError::Empty)?;
        if time_ns < first_ns - self.margin_ns || time_ns > last_ns + self.margin_ns {
            return Err(PoseStreamError::OutOfRange {
                time_ns,
                first_ns,
                last_ns,
            });
        }
        let after = self.samples.partition_point(|(t, _)| *t <= time_ns);
        let (Some(a), Some(b)) = (
            self.samples.get(after.saturating_sub(1)),
            self.samples.get(after.min(self.samples.len() - 1)),
        ) else {
            return Err(PoseStreamError::Empty);
        };
        if after == 0 {
            return Ok(a.1);
        }
        if after == self.samples.len() || b.0 == a.0 {
            return Ok(a.1);
        }
        let s = (time_ns - a.0) as f64 / (b.0 - a.0) as f64;
        Ok(interpolate_pose(&a.1, &b.1, s))
    }
}

impl PoseStream {
    /// Median spacing of consecutive samples, ns (`None` with fewer than two samples).
    pub fn median_spacing_ns(&self) -> Option<i64> {
        let mut gaps: Vec<i64> = self
            .samples
            .iter()
            .zip(self.samples.iter().skip(1))
            .map(|(a, b)| b.0 - a.0)
            .collect();
        if gaps.is_empty() {
            return None;
        }
        let mid = gaps.len() / 2;
        Some(*gaps.select_nth_unstable(mid).1)
    }

    /// `hmd_from_camera` at `time_ns`, smoothed: a local-linear fit (Gaussian weights of
    /// standard deviation `sigma_ns` in time, cut at ±3σ) of the translation and of the rotation
    /// (in the tangent space at the sample nearest `time_ns`), evaluated at `time_ns`.
    ///
    /// Why: per-sample pose jitter, *interpolated* between two samples, has a variance that
    /// depends on where between them the time falls (at half-way the two samples' jitter
    /// averages to half the variance). Anything that compares poses at shifted times (the
    /// time-offset estimate) is then pulled toward half a sample period. With `sigma_ns` of
    /// at least one sample spacing the smoothed pose's noise no longer depends on that phase
    /// (the modulation falls as `exp(−2π²σ²/Δ²)`, 3·10⁻⁹ at σ = Δ) and white jitter is
    /// averaged over a few samples. The price: motion faster than about `1/(2πσ)` (5 Hz at
    /// σ = 33 ms) is attenuated, without phase shift (the kernel is symmetric away from the
    /// ends of the stream). `sigma_ns <= 0` is plain interpolation.
    ///
    /// # Errors
    /// As [`Self::interpolate`].
    pub fn smoothed(&self, time_ns: i64, sigma_ns: f64) -> Result<Isometry3<f64>, PoseStreamError> {
        let nearest = self.interpolate(time_ns)?;
        if sigma_ns.is_nan() || sigma_ns <= 0.0 {
            return Ok(nearest);
        }
        let reach = (3.0 * sigma_ns).ceil() as i64;
        let lo = self
            .samples
            .partition_point(|(t, _)| *t < time_ns.saturating_sub(reach));
        let hi = self
            .samples
            .partition_point(|(t, _)| *t <= time_ns.saturating_add(reach));
        let window = self.samples.range(lo..hi.max(lo));
        let reference = nearest.rotation;
        // Weighted sums for the local-linear fit y(u) = a + b·u, u = (t_i − t)/σ.
        let (mut s0, mut s1, mut s2) = (0.0, 0.0, 0.0);
        let (mut y0, mut y1) = ([0.0; 6], [0.0; 6]);
        for (t, pose) in window {
            let u = (*t - time_ns) as f64 / sigma_ns;
            let w = (-0.5 * u * u).exp();
            let v = pose.translation.vector;
            let r = (reference.inverse() * pose.rotation).scaled_axis();
            let y = [v.x, v.y, v.z, r.x, r.y, r.z];
            s0 += w;
            s1 += w * u;
            s2 += w * u * u;
            for j in 0..6 {
                y0[j] += w * y[j];
                y1[j] += w * u * y[j];
            }
        }
        let det = s0 * s2 - s1 * s1;
        if s0 <= 0.0 {
            return Ok(nearest);
        }
        let fit = |j: usize| {
            if det > 1e-9 * s0 * s0 {
                (s2 * y0[j] - s1 * y1[j]) / det
            } else {
                y0[j] / s0
            }
        };
        let t = nalgebra::Vector3::new(fit(0), fit(1), fit(2));
        let r = nalgebra::Vector3::new(fit(3), fit(4), fit(5));
        Ok(Isometry3::from_parts(
            Translation3::from(t),
            reference * nalgebra::UnitQuaternion::from_scaled_axis(r),
        ))
    }
}

/// `a` at `s = 0`, `b` at `s = 1`: translation lerp, rotation slerp along the shortest arc.
pub fn interpolate_pose(a: &Isometry3<f64>, b: &Isometry3<f64>, s: f64) -> Isometry3<f64> {
    let t = a.translation.vector.lerp(&b.translation.vector, s);
    // `try_slerp` fails only for antipodal rotations (half a turn apart between samples).
    let r = a
        .rotation
        .try_slerp(&b.rotation, s, 1e-12)
        .unwrap_or(if s < 0.5 { a.rotation } else { b.rotation });
    Isometry3::from_parts(Translation3::from(t), r)
}

/// An accepted frame-to-pose time offset, ns: the pose stamped `t` is the camera's pose at
/// `t + offset_ns` (positive: the pose is late).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TimeOffsetCompensation {
    pub offset_ns: i64,
}

impl TimeOffsetCompensation {
    /// No compensation.
    pub const NONE: Self = Self { offset_ns: 0 };

    /// The camera's pose at a frame's capture time: the stream at `capture_time_ns − offset`.
    ///
    /// # Errors
    /// [`PoseStreamError`] when the stream does not cover that time.
    pub fn hmd_from_camera(
        &self,
        stream: &PoseStream,
        capture_time_ns: i64,
    ) -> Result<Isometry3<f64>, PoseStreamError> {
        stream.interpolate(capture_time_ns - self.offset_ns)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};

    fn pose(t_s: f64) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(10.0 * t_s, -5.0 * t_s, 2.0),
            UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.3 * t_s),
        )
    }

    #[test]
    fn interpolation_between_samples_follows_uniform_motion() {
        let samples: Vec<_> = (0..5)
            .map(|k| (k * 100_000_000, pose(k as f64 * 0.1)))
            .collect();
        let s = PoseStream::from_samples(&samples, 0).unwrap();
        let p = s.interpolate(150_000_000).unwrap();
        let truth = pose(0.15);
        assert!((p.translation.vector - truth.translation.vector).norm() < 1e-12);
        assert!(p.rotation.angle_to(&truth.rotation) < 1e-12);
    }

    #[test]
    fn a_clock_that_restarts_lower_starts_the_stream_afresh() {
        let mut s = PoseStream::new(16, 0);
        let second = 1_000_000_000;
        s.push(5_000 * second, pose(0.0)).unwrap();
        s.push(5_000 * second + 33_000_000, pose(0.1)).unwrap();
        // Out of order by milliseconds: refused, the stream keeps its samples.
        assert!(s.push(5_000 * second + 20_000_000, pose(0.2)).is_err());
        assert_eq!(s.len(), 2);
        // The headset restarted: its clock reads 2 s. Taken, the old time base dropped.
        s.push(2 * second, pose(0.3)).unwrap();
        s.push(2 * second + 33_000_000, pose(0.4)).unwrap();
        assert_eq!(s.len(), 2);
        assert!(s.interpolate(2 * second + 10_000_000).is_ok());
    }

    #[test]
    fn queries_beyond_the_margin_are_refused() {
        let s = PoseStream::from_samples(&[(0, pose(0.0)), (10, pose(0.1))], 5).unwrap();
        assert!(s.interpolate(14).is_ok());
        assert!(matches!(
            s.interpolate(16),
            Err(PoseStreamError::OutOfRange { .. })
        ));
        assert!(matches!(
            PoseStream::new(4, 0).interpolate(0),
            Err(PoseStreamError::Empty)
        ));
    }

    #[test]
    fn out_of_order_samples_leave_the_stream_unchanged() {
        let mut s = PoseStream::new(3, 0);
        s.push(10, pose(0.0)).unwrap();
        assert!(s.push(10, pose(0.1)).is_err());
        assert_eq!(s.len(), 1);
        for k in 2..6 {
            s.push(k * 10, pose(0.0)).unwrap();
        }
        assert_eq!(s.span_ns(), Some((30, 50)));
    }

    #[test]
    fn compensation_reads_the_stream_earlier_by_the_offset() {
        let samples: Vec<_> = (0..5)
            .map(|k| (k * 100_000_000, pose(k as f64 * 0.1)))
            .collect();
        let s = PoseStream::from_samples(&samples, 0).unwrap();
        let c = TimeOffsetCompensation {
            offset_ns: 20_000_000,
        };
        let p = c.hmd_from_camera(&s, 220_000_000).unwrap();
        assert!((p.translation.vector - pose(0.2).translation.vector).norm() < 1e-12);
    }
}
