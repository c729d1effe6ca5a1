//! Test helpers: a tiny seeded generator (SplitMix64) with Gaussian samples, so the synthetic
//! data is deterministic without a rand dependency.

#![allow(dead_code)] // each test binary uses a different subset

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

/// SplitMix64 (Steele, Lea & Flood 2014): tiny, fast, good enough for test noise.
pub struct TestRng(u64);

impl TestRng {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Standard normal (Box–Muller).
    pub fn gaussian(&mut self) -> f64 {
        let u1 = self.uniform().max(f64::MIN_POSITIVE);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// Isotropic Gaussian vector with per-axis standard deviation `sigma`.
    pub fn gaussian_vector(&mut self, sigma: f64) -> Vector3<f64> {
        Vector3::new(self.gaussian(), self.gaussian(), self.gaussian()) * sigma
    }

    /// A uniformly distributed random direction.
    pub fn direction(&mut self) -> Vector3<f64> {
        loop {
            let v = self.gaussian_vector(1.0);
            if v.norm() > 1e-6 {
                return v.normalize();
            }
        }
    }

    /// A random rotation (uniform axis, angle uniform in [0, π)).
    pub fn rotation(&mut self) -> UnitQuaternion<f64> {
        let axis = self.direction();
        UnitQuaternion::from_scaled_axis(axis * self.range(0.0, std::f64::consts::PI))
    }

    /// A point uniform in the cube [-half, half]³.
    pub fn point_in_cube(&mut self, half_mm: f64) -> Point3<f64> {
        Point3::new(
            self.range(-half_mm, half_mm),
            self.range(-half_mm, half_mm),
            self.range(-half_mm, half_mm),
        )
    }
}

/// Small random rotation with per-axis rotation-vector standard deviation `sigma_deg`.
pub fn rotation_noise(rng: &mut TestRng, sigma_deg: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_scaled_axis(rng.gaussian_vector(sigma_deg.to_radians()))
}

/// The pose that puts `tip_in_tool` on `pivot_in_world` with orientation `rotation`.
pub fn pose_about_pivot(
    rotation: UnitQuaternion<f64>,
    tip_in_tool: &Vector3<f64>,
    pivot_in_world: &Point3<f64>,
) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(pivot_in_world.coords - rotation * tip_in_tool),
        rotation,
    )
}

/// Angle between two vectors in degrees (atan2 form, accurate near 0).
pub fn angle_between_deg(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.cross(b).norm().atan2(a.dot(b)).to_degrees()
}
