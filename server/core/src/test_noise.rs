//! Seeded, dependency-free Gaussian noise for the crate's tests (SplitMix64 and Box–Muller;
//! the core has no RNG dependency).

use nalgebra::Vector3;

pub(crate) struct Noise(pub(crate) u64);

impl Noise {
    pub(crate) fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }

    /// A normal draw of standard deviation `sigma`.
    pub(crate) fn gauss(&mut self, sigma: f64) -> f64 {
        let (u, v) = (self.uniform().max(1e-300), self.uniform());
        sigma * (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }

    /// A standard normal draw.
    pub(crate) fn draw(&mut self) -> f64 {
        self.gauss(1.0)
    }

    /// Three independent draws of standard deviation `sigma`.
    pub(crate) fn vector(&mut self, sigma: f64) -> Vector3<f64> {
        Vector3::new(self.gauss(sigma), self.gauss(sigma), self.gauss(sigma))
    }
}
