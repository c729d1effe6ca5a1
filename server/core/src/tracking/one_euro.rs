//! Display smoothing of rigid poses with the One Euro filter.
//!
//! Casiez, Roussel & Vogel (2012), "1€ Filter: A Simple Speed-based Low-pass
//! Filter for Noisy Input in Interactive Systems", CHI. A first-order
//! low-pass filter whose cutoff rises with the (low-passed) speed:
//! `cutoff = min_cutoff + beta·|speed|`, `alpha = 1 / (1 + 1/(2π·cutoff·dt))`.
//! Slow motion is smoothed hard (jitter disappears), fast motion passes with
//! little lag.
//!
//! Applied to poses: the translation is filtered as a 3-vector with its speed
//! in mm/s; the rotation by spherical interpolation from the previous output
//! towards the new sample, with its angular speed in deg/s. Each has its own
//! parameters. Time is the sample's capture time, passed in.
//!
//! This is for what the wearer sees only. Calibration and registration read
//! the raw observations; nothing filtered is ever fed back.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

const NS_PER_S: f64 = 1e9;

/// Parameters of one One Euro filter channel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OneEuroParameters {
    /// Cutoff at rest, Hz: lower removes more jitter when still.
    pub min_cutoff_hz: f64,
    /// Cutoff increase per unit of speed (per mm/s or per deg/s): higher
    /// lags less when moving.
    pub beta: f64,
    /// Cutoff of the speed estimate, Hz.
    pub derivative_cutoff_hz: f64,
}

/// Defaults for head-mounted display of tracked tools: jitter of a
/// sub-millimetre tracker smoothed at rest, little lag at hand speeds.
pub const POSITION_DEFAULTS: OneEuroParameters = OneEuroParameters {
    min_cutoff_hz: 1.0,
    beta: 0.02,
    derivative_cutoff_hz: 1.0,
};
pub const ROTATION_DEFAULTS: OneEuroParameters = OneEuroParameters {
    min_cutoff_hz: 1.0,
    beta: 0.01,
    derivative_cutoff_hz: 1.0,
};

/// A gap longer than this restarts the filter instead of blending across it.
pub const RESTART_GAP_S: f64 = 0.5;

fn alpha(cutoff_hz: f64, dt_s: f64) -> f64 {
    let tau_s = 1.0 / (2.0 * std::f64::consts::PI * cutoff_hz);
    1.0 / (1.0 + tau_s / dt_s)
}

#[derive(Debug, Clone, Copy)]
struct Last {
    time_ns: i64,
    pose: Isometry3<f64>,
    speed_mm_s: f64,
    angular_speed_deg_s: f64,
}

/// One Euro filter over a stream of poses of one body.
#[derive(Debug, Clone)]
pub struct OneEuroPoseFilter {
    position: OneEuroParameters,
    rotation: OneEuroParameters,
    last: Option<Last>,
}

impl Default for OneEuroPoseFilter {
    fn default() -> Self {
        Self::new(POSITION_DEFAULTS, ROTATION_DEFAULTS)
    }
}

impl OneEuroPoseFilter {
    pub fn new(position: OneEuroParameters, rotation: OneEuroParameters) -> Self {
        Self {
            position,
            rotation,
            last: None,
        }
    }

    /// Forgets the history, e.g. when the body was lost.
    pub fn reset(&mut self) {
        self.last = None;
    }

    /// Filters the pose sampled at `time_ns`. The first sample, a sample
    /// after a gap of more than [`RESTART_GAP_S`], and a sample not newer than
    /// the previous one pass through unchanged (and restart the filter).
    pub fn filter(&mut self, time_ns: i64, pose: Isometry3<f64>) -> Isometry3<f64> {
        let restart = |pose| Last {
            time_ns,
            pose,
            speed_mm_s: 0.0,
            angular_speed_deg_s: 0.0,
        };
        let Some(last) = self.last else {
            self.last = Some(restart(pose));
            return pose;
        };
        let dt_s = time_ns.saturating_sub(last.time_ns) as f64 / NS_PER_S;
        if !(dt_s > 0.0 && dt_s <= RESTART_GAP_S) {
            self.last = Some(restart(pose));
            return pose;
        }

        let step_mm: Vector3<f64> = pose.translation.vector - last.pose.translation.vector;
        let speed_mm_s = blend(
            last.speed_mm_s,
            step_mm.norm() / dt_s,
            alpha(self.position.derivative_cutoff_hz, dt_s),
        );
        let a = alpha(
            self.position.min_cutoff_hz + self.position.beta * speed_mm_s,
            dt_s,
        );
        let translation = last.pose.translation.vector + step_mm * a;

        let turn_deg = last.pose.rotation.angle_to(&pose.rotation).to_degrees();
        let angular_speed_deg_s = blend(
            last.angular_speed_deg_s,
            turn_deg / dt_s,
            alpha(self.rotation.derivative_cutoff_hz, dt_s),
        );
        let a = alpha(
            self.rotation.min_cutoff_hz + self.rotation.beta * angular_speed_deg_s,
            dt_s,
        );
        // Half-turn ambiguity cannot arise between consecutive samples a
        // fraction of a second apart; fall back to the sample if it does.
        let rotation: UnitQuaternion<f64> = last
            .pose
            .rotation
            .try_slerp(&pose.rotation, a, 1e-9)
            .unwrap_or(pose.rotation);

        let filtered = Isometry3::from_parts(Translation3::from(translation), rotation);
        self.last = Some(Last {
            time_ns,
            pose: filtered,
            speed_mm_s,
            angular_speed_deg_s,
        });
        filtered
    }
}

fn blend(previous: f64, sample: f64, alpha: f64) -> f64 {
    previous + alpha * (sample - previous)
}

#[cfg(test)]
mod tests {
    use super::*;

    const FRAME_NS: i64 = 33_333_333;

    /// A deterministic jitter sequence in [-1, 1] (no RNG dependency needed).
    fn jitter(i: usize) -> f64 {
        ((i as f64 * 12.9898).sin() * 43758.5453).rem_euclid(1.0) * 2.0 - 1.0
    }

    fn rms(values: &[f64]) -> f64 {
        (values.iter().map(|v| v * v).sum::<f64>() / values.len() as f64).sqrt()
    }

    #[test]
    fn jitter_of_a_still_body_is_reduced() {
        let mut filter = OneEuroPoseFilter::default();
        let (mut raw, mut smoothed) = (Vec::new(), Vec::new());
        for i in 0..300 {
            let x_mm = 0.5 * jitter(i);
            let out = filter.filter(
                i as i64 * FRAME_NS,
                Isometry3::translation(x_mm, 0.0, 500.0),
            );
            if i >= 30 {
                raw.push(x_mm);
                smoothed.push(out.translation.vector.x);
            }
        }
        // At 1 Hz cutoff and 30 Hz sampling the noise power falls ~ 5x.
        assert!(
            rms(&smoothed) < 0.5 * rms(&raw),
            "{} vs {}",
            rms(&smoothed),
            rms(&raw)
        );
    }

    #[test]
    fn fast_motion_passes_with_little_lag() {
        let mut filter = OneEuroPoseFilter::default();
        let speed_mm_s = 300.0;
        let mut lag_mm = 0.0;
        for i in 0..60 {
            let t_s = i as f64 * FRAME_NS as f64 / NS_PER_S;
            let x_mm = speed_mm_s * t_s;
            let out = filter.filter(i as i64 * FRAME_NS, Isometry3::translation(x_mm, 0.0, 0.0));
            lag_mm = x_mm - out.translation.vector.x;
        }
        // Without the speed term (1 Hz cutoff) the lag would be ~ v·τ ≈ 48 mm.
        assert!(lag_mm < 10.0, "lag {lag_mm} mm at {speed_mm_s} mm/s");
    }

    #[test]
    fn rotation_is_smoothed_towards_the_samples() {
        let mut filter = OneEuroPoseFilter::default();
        let mut last = Isometry3::identity();
        for i in 0..120 {
            let angle = 0.2 * jitter(i);
            let pose = Isometry3::rotation(Vector3::z() * angle.to_radians());
            last = filter.filter(i as i64 * FRAME_NS, pose);
        }
        assert!(last.rotation.angle().to_degrees() < 0.2);
        let turned = Isometry3::rotation(Vector3::z() * 30f64.to_radians());
        let mut out = last;
        for i in 120..180 {
            out = filter.filter(i as i64 * FRAME_NS, turned);
        }
        assert!((out.rotation.angle().to_degrees() - 30.0).abs() < 0.5);
    }

    #[test]
    fn a_gap_restarts_the_filter() {
        let mut filter = OneEuroPoseFilter::default();
        filter.filter(0, Isometry3::translation(0.0, 0.0, 0.0));
        let after_gap = Isometry3::translation(100.0, 0.0, 0.0);
        let out = filter.filter(2 * 1_000_000_000, after_gap);
        assert_eq!(out, after_gap);
    }
}
