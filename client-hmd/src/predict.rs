//! Head pose prediction for the low-latency display: constant-velocity extrapolation of the two
//! newest poses of the head pose stream to the display time.
//!
//! Method: the increment between the two newest samples, `Δ = later ∘ earlier⁻¹` (a world-frame
//! increment), is taken as steady: the pose at `t` is `Δ^s ∘ later` with
//! `s = (t − t_later) / (t_later − t_earlier)`, the rotation raised with the quaternion power
//! (slerp beyond its end) and the translation extrapolated linearly, as in the constant-velocity
//! model of the dead-reckoning literature (e.g. LaValle et al., "Head tracking for the Oculus
//! Rift", ICRA 2014, whose constant-velocity predictor this is without the gyroscope). It
//! assumes samples close in time (camera frames) and a horizon of tens of milliseconds; past
//! `max_horizon_s` the head is held where it was predicted to be then (a stream that stopped is
//! not extrapolated into the distance).

use nalgebra::{Isometry3, Translation3};

/// One sample of the head pose stream: a pose at a headset-clock time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseSample {
    /// Headset clock, ns.
    pub time_ns: i64,
    /// The tracked frame (the camera) in the headset's world, mm.
    pub hmd_from_tracked: Isometry3<f64>,
}

/// Default longest extrapolation, s: a few camera frames, past which a velocity estimate from
/// two frames is not worth trusting.
pub const DEFAULT_MAX_HORIZON_S: f64 = 0.1;

/// The pose at `at_ns` predicted from `earlier` and `later` (see the module documentation).
/// Without a usable interval (`later` not after `earlier`) or for a time before `later`, the
/// newest pose itself.
pub fn extrapolate(
    earlier: &PoseSample,
    later: &PoseSample,
    at_ns: i64,
    max_horizon_s: f64,
) -> Isometry3<f64> {
    let interval_ns = later.time_ns.saturating_sub(earlier.time_ns);
    let ahead_ns = at_ns.saturating_sub(later.time_ns);
    if interval_ns <= 0 || ahead_ns <= 0 {
        return later.hmd_from_tracked;
    }
    let ahead_s = (ahead_ns as f64 / 1e9).min(max_horizon_s.max(0.0));
    let s = ahead_s / (interval_ns as f64 / 1e9);
    let rotation_step =
        later.hmd_from_tracked.rotation * earlier.hmd_from_tracked.rotation.inverse();
    let rotation = rotation_step.powf(s) * later.hmd_from_tracked.rotation;
    let velocity_step =
        later.hmd_from_tracked.translation.vector - earlier.hmd_from_tracked.translation.vector;
    let translation = later.hmd_from_tracked.translation.vector + velocity_step * s;
    Isometry3::from_parts(Translation3::from(translation), rotation)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};

    const MS: i64 = 1_000_000;

    /// A head turning at 90°/s about a tilted axis while walking at 0.5 m/s: exact at any time.
    fn moving(t_ns: i64) -> Isometry3<f64> {
        let t = t_ns as f64 / 1e9;
        let axis = nalgebra::Unit::new_normalize(Vector3::new(0.2, 1.0, 0.1));
        Isometry3::from_parts(
            Translation3::new(100.0 + 500.0 * t, -20.0, 300.0 - 100.0 * t),
            UnitQuaternion::from_axis_angle(&axis, std::f64::consts::FRAC_PI_2 * t)
                * UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3),
        )
    }

    fn sample(t_ns: i64) -> PoseSample {
        PoseSample {
            time_ns: t_ns,
            hmd_from_tracked: moving(t_ns),
        }
    }

    fn check(predicted: &Isometry3<f64>, truth: &Isometry3<f64>) {
        let error = predicted.inverse() * truth;
        assert!(
            error.translation.vector.norm() < 1e-6 && error.rotation.angle() < 1e-9,
            "{predicted:?} vs {truth:?}"
        );
    }

    #[test]
    fn steady_motion_is_predicted_exactly_ahead_of_the_newest_sample() {
        let (a, b) = (sample(1_000 * MS), sample(1_033 * MS));
        for ahead_ms in [0, 5, 16, 50, 99] {
            let at = 1_033 * MS + ahead_ms * MS;
            check(&extrapolate(&a, &b, at, 0.1), &moving(at));
        }
    }

    #[test]
    fn a_stalled_stream_is_held_at_the_horizon() {
        let (a, b) = (sample(0), sample(33 * MS));
        let at_horizon = extrapolate(&a, &b, 33 * MS + 100 * MS, 0.1);
        check(&extrapolate(&a, &b, 33 * MS + 5_000 * MS, 0.1), &at_horizon);
        check(&at_horizon, &moving(133 * MS));
    }

    #[test]
    fn without_an_interval_or_looking_back_the_newest_pose_is_used() {
        let b = sample(33 * MS);
        check(&extrapolate(&b, &b, 50 * MS, 0.1), &b.hmd_from_tracked);
        let a = sample(0);
        check(&extrapolate(&a, &b, 20 * MS, 0.1), &b.hmd_from_tracked);
    }
}
