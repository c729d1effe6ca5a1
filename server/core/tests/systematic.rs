#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic
//! Systematic-error estimates on synthetic measurements with known truth.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use surgnav_core::systematic::pose_stream::{PoseStream, TimeOffsetCompensation};
use surgnav_core::systematic::print_scale::{
    MarkerCentre, PrintScaleConfig, PrintScaleError, scale_from_body, scale_from_known_distance,
};
use surgnav_core::systematic::time_offset::{
    StaticBodySample, TimeOffsetConfig, TimeOffsetError, estimate_time_offset,
};
use surgnav_core::systematic::verification::{VerificationConfig, VerificationError, verify_tool};

/// Deterministic Gaussian noise (SplitMix64 and Box–Muller; the core has no RNG dependency).
struct Noise {
    state: u64,
    sigma: f64,
}

impl Noise {
    fn new(seed: u64, sigma: f64) -> Self {
        Self { state: seed, sigma }
    }
    fn uniform(&mut self) -> f64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn sample(&mut self) -> f64 {
        let (u, v) = (self.uniform().max(1e-300), self.uniform());
        self.sigma * (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
    fn vector(&mut self) -> Vector3<f64> {
        Vector3::new(self.sample(), self.sample(), self.sample())
    }
}

/// The target for the estimated time offset, ms.
const OFFSET_TARGET_MS: f64 = 2.0;
/// Linear interpolation over 33 ms of this head motion (peak 160 mm/s²): a·dt²/8 ≈ 0.02 mm.
const LERP_TOLERANCE_MM: f64 = 0.05;
/// The target for the estimated print scale (0.2 %).
const SCALE_TARGET: f64 = 0.002;

fn head(t_s: f64, amplitude: f64) -> Isometry3<f64> {
    let tau = std::f64::consts::TAU;
    Isometry3::from_parts(
        Translation3::new(
            amplitude * 30.0 * (tau * 0.37 * t_s).sin(),
            amplitude * 20.0 * (tau * 0.29 * t_s + 1.0).sin(),
            amplitude * 10.0 * (tau * 0.23 * t_s).sin(),
        ),
        UnitQuaternion::from_euler_angles(
            amplitude * 0.05 * (tau * 0.31 * t_s).sin(),
            amplitude * 0.06 * (tau * 0.27 * t_s + 2.0).sin(),
            0.01 * amplitude * (tau * 0.13 * t_s).sin(),
        ),
    )
}

/// A static body seen by a moving head whose reported pose is `offset_ms` late, with Gaussian
/// noise of `noise_mm` on the measured body position.
fn capture(
    offset_ms: f64,
    amplitude: f64,
    noise_mm: f64,
    frames: usize,
) -> (Vec<StaticBodySample>, PoseStream) {
    let hmd_from_body = Isometry3::translation(20.0, -30.0, 500.0);
    let mut noise = Noise::new(7, noise_mm);
    let mut samples = Vec::new();
    let mut stream = PoseStream::new(frames, 0);
    for k in 0..frames {
        let t_ns = (k as f64 * 1e9 / 30.0).round() as i64;
        let t = t_ns as f64 * 1e-9;
        let reported = head(t + offset_ms * 1e-3, amplitude);
        stream.push(t_ns, reported).unwrap();
        let mut camera_from_body = head(t, amplitude).inverse() * hmd_from_body;
        camera_from_body.translation.vector += noise.vector();
        samples.push(StaticBodySample {
            capture_time_ns: t_ns,
            camera_from_body,
        });
    }
    (samples, stream)
}

#[test]
fn time_offset_is_recovered_from_head_motion() {
    for offset_ms in [-15.0, 0.0, 20.0] {
        let (samples, stream) = capture(offset_ms, 1.0, 0.1, 300);
        let e = estimate_time_offset(&samples, &stream, &TimeOffsetConfig::default()).unwrap();
        assert!(
            (e.offset_ms - offset_ms).abs() < OFFSET_TARGET_MS / 2.0,
            "{offset_ms}: {e:?}"
        );
        assert!(e.uncertainty_ms > 0.0 && e.uncertainty_ms < 1.0, "{e:?}");
        if offset_ms != 0.0 {
            assert!(e.residual_rms_mm < e.uncompensated_residual_rms_mm, "{e:?}");
        }
    }
}

#[test]
fn time_offset_uncertainty_covers_the_error() {
    // Noisy measurements: the error stays within a few standard errors.
    let (samples, stream) = capture(12.0, 1.0, 0.5, 300);
    let e = estimate_time_offset(&samples, &stream, &TimeOffsetConfig::default()).unwrap();
    assert!((e.offset_ms - 12.0).abs() < 4.0 * e.uncertainty_ms, "{e:?}");
}

#[test]
fn time_offset_is_refused_without_head_motion() {
    let (samples, stream) = capture(20.0, 0.0, 0.1, 300);
    let err = estimate_time_offset(&samples, &stream, &TimeOffsetConfig::default()).unwrap_err();
    assert!(matches!(err, TimeOffsetError::NoHeadMotion { .. }), "{err}");
}

#[test]
fn time_offset_is_refused_when_the_body_is_not_tracked() {
    let (samples, stream) = capture(20.0, 1.0, 0.1, 300);
    let err =
        estimate_time_offset(&samples[..10], &stream, &TimeOffsetConfig::default()).unwrap_err();
    assert!(
        matches!(err, TimeOffsetError::TooFewSamples { .. }),
        "{err}"
    );
}

#[test]
fn compensated_poses_match_the_truth() {
    let (samples, stream) = capture(20.0, 1.0, 0.0, 90);
    let c = TimeOffsetCompensation {
        offset_ns: 20_000_000,
    };
    for s in &samples[10..80] {
        let p = c.hmd_from_camera(&stream, s.capture_time_ns).unwrap();
        let truth = head(s.capture_time_ns as f64 * 1e-9, 1.0);
        assert!((p.translation.vector - truth.translation.vector).norm() < LERP_TOLERANCE_MM);
    }
}

fn body_frames(scale: f64, noise_mm: f64, frames: usize, markers: usize) -> Vec<Vec<MarkerCentre>> {
    let configured = [(-40.0, 40.0), (40.0, 40.0), (40.0, -40.0), (-40.0, -40.0)];
    let mut noise = Noise::new(3, noise_mm);
    (0..frames)
        .map(|k| {
            let camera_from_body = Isometry3::new(
                Vector3::new(10.0 * k as f64, 5.0, 450.0 + k as f64),
                Vector3::new(0.2, 0.1 * k as f64 / frames as f64, 0.0),
            );
            configured[..markers]
                .iter()
                .enumerate()
                .map(|(j, &(x, y))| {
                    let b = Point3::new(x, y, 0.0);
                    let mut c = (camera_from_body * b) / scale;
                    c.coords += noise.vector();
                    MarkerCentre {
                        marker: format!("m{j}"),
                        configured_in_body_mm: b,
                        measured_in_camera_mm: c,
                    }
                })
                .collect()
        })
        .collect()
}

#[test]
fn print_scale_is_recovered_from_a_multi_marker_body() {
    let frames = body_frames(1.01, 0.05, 30, 4);
    let e = scale_from_body("reference", &frames, &PrintScaleConfig::default()).unwrap();
    assert!((e.scale - 1.01).abs() < SCALE_TARGET / 4.0, "{e:?}");
    assert!(e.warrants_warning(0.5));
    assert_eq!(e.corrections().len(), 4);
    assert!((e.corrections()[0].corrected_edge_mm(50.0) - 50.0 * e.scale).abs() < 1e-12);
}

#[test]
fn print_scale_needs_two_markers_in_view() {
    let frames = body_frames(1.01, 0.05, 30, 1);
    let err = scale_from_body("pointer", &frames, &PrintScaleConfig::default()).unwrap_err();
    assert!(
        matches!(err, PrintScaleError::TooFewSamples { actual: 0, .. }),
        "{err}"
    );
}

#[test]
fn exact_print_gives_no_warning() {
    let frames = body_frames(1.0, 0.05, 30, 3);
    let e = scale_from_body("reference", &frames, &PrintScaleConfig::default()).unwrap();
    assert!(!e.warrants_warning(0.5), "{e:?}");
}

#[test]
fn print_scale_is_recovered_from_a_known_distance() {
    let mut noise = Noise::new(5, 0.1);
    let mut touch = |p: Point3<f64>| -> Vec<Point3<f64>> {
        (0..30).map(|_| p / 1.008 + noise.vector()).collect()
    };
    let a = touch(Point3::new(-50.0, 0.0, 0.0));
    let b = touch(Point3::new(50.0, 0.0, 0.0));
    let e = scale_from_known_distance(
        &a,
        &b,
        100.0,
        vec!["pointer".into()],
        &PrintScaleConfig::default(),
    )
    .unwrap();
    assert!((e.scale - 1.008).abs() < SCALE_TARGET / 2.0, "{e:?}");
    let err =
        scale_from_known_distance(&a, &b, 0.0, vec![], &PrintScaleConfig::default()).unwrap_err();
    assert!(matches!(err, PrintScaleError::BadKnownDistance { .. }));
    let err =
        scale_from_known_distance(&a, &b, 200.0, vec![], &PrintScaleConfig::default()).unwrap_err();
    assert!(matches!(err, PrintScaleError::Implausible { .. }), "{err}");
}

#[test]
fn verification_flags_a_tool_beyond_tolerance() {
    let divot = Point3::new(0.0, -80.0, 0.0);
    let near: Vec<_> = (0..20)
        .map(|k| divot + Vector3::new(0.5, 0.0, 0.01 * k as f64))
        .collect();
    let far: Vec<_> = (0..20)
        .map(|_| divot + Vector3::new(2.5, 0.0, 0.0))
        .collect();
    let config = VerificationConfig::with_tolerance_mm(2.0);
    let ok = verify_tool("pointer", "divot", &near, &divot, 5, &config).unwrap();
    assert!(ok.passed && (ok.tip_error_mm - 0.5).abs() < 0.1, "{ok:?}");
    let bad = verify_tool("pointer", "divot", &far, &divot, 5, &config).unwrap();
    assert!(!bad.passed && (bad.tip_error_mm - 2.5).abs() < 1e-9);
    let err = verify_tool("pointer", "divot", &far[..3], &divot, 5, &config).unwrap_err();
    assert!(matches!(
        err,
        VerificationError::TooFewSamples { actual: 3, .. }
    ));
    let wobbly: Vec<_> = (0..20)
        .map(|k| divot + Vector3::new(5.0 * (k % 2) as f64, 0.0, 0.0))
        .collect();
    let err = verify_tool("pointer", "divot", &wobbly, &divot, 5, &config).unwrap_err();
    assert!(matches!(err, VerificationError::NotHeld { .. }));
}
