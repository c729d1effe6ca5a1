//! The camera's lens distortion in pixel coordinates: OpenCV's radial-tangential (rational)
//! model, forward (`distort`: ideal pinhole pixel → image pixel) and inverse (`undistort`, by
//! the fixed-point iteration of OpenCV's `undistortPoints`).
//!
//! Edges of a marker are straight in the ideal pinhole image, not in the distorted one; the
//! edge fit samples the real image but fits its lines in ideal coordinates through this map.

use nalgebra::Vector2;
use surgnav_core::camera::{Distortion, Intrinsics, RadialTangential};

/// Iterations of the inverse map; OpenCV uses 5 by default, more converge further for the
/// stronger distortions near the image corners.
const UNDISTORT_ITERATIONS: usize = 20;

/// Maps between image pixels and ideal (undistorted) pinhole pixels of the same camera matrix.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lens {
    f: [f64; 2],
    c: [f64; 2],
    model: Option<RadialTangential>,
}

impl Lens {
    pub fn new(intrinsics: &Intrinsics) -> Self {
        Self {
            f: intrinsics.focal_px(),
            c: intrinsics.principal_point_px(),
            model: match intrinsics.distortion() {
                Distortion::None => None,
                Distortion::RadialTangential(rt) => Some(rt),
            },
        }
    }

    /// No distortion: both maps are the identity.
    pub fn is_identity(&self) -> bool {
        self.model.is_none()
    }

    /// Ideal pinhole pixel → image pixel.
    pub fn distort(&self, p: Vector2<f64>) -> Vector2<f64> {
        let Some(m) = self.model else { return p };
        let x = (p.x - self.c[0]) / self.f[0];
        let y = (p.y - self.c[1]) / self.f[1];
        let r2 = x * x + y * y;
        let radial = (1.0 + r2 * (m.k1 + r2 * (m.k2 + r2 * m.k3)))
            / (1.0 + r2 * (m.k4 + r2 * (m.k5 + r2 * m.k6)));
        let xd = x * radial + 2.0 * m.p1 * x * y + m.p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + m.p1 * (r2 + 2.0 * y * y) + 2.0 * m.p2 * x * y;
        Vector2::new(xd * self.f[0] + self.c[0], yd * self.f[1] + self.c[1])
    }

    /// Image pixel → ideal pinhole pixel.
    pub fn undistort(&self, p: Vector2<f64>) -> Vector2<f64> {
        let Some(m) = self.model else { return p };
        let xd = (p.x - self.c[0]) / self.f[0];
        let yd = (p.y - self.c[1]) / self.f[1];
        let (mut x, mut y) = (xd, yd);
        for _ in 0..UNDISTORT_ITERATIONS {
            let r2 = x * x + y * y;
            let inverse_radial = (1.0 + r2 * (m.k4 + r2 * (m.k5 + r2 * m.k6)))
                / (1.0 + r2 * (m.k1 + r2 * (m.k2 + r2 * m.k3)));
            let dx = 2.0 * m.p1 * x * y + m.p2 * (r2 + 2.0 * x * x);
            let dy = m.p1 * (r2 + 2.0 * y * y) + 2.0 * m.p2 * x * y;
            x = (xd - dx) * inverse_radial;
            y = (yd - dy) * inverse_radial;
        }
        Vector2::new(x * self.f[0] + self.c[0], y * self.f[1] + self.c[1])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lens() -> Lens {
        let rt = RadialTangential {
            k1: 0.12,
            k2: -0.05,
            p1: 0.0005,
            p2: -0.0003,
            k3: 0.01,
            ..RadialTangential::default()
        };
        let intrinsics = Intrinsics::new(
            1920,
            1080,
            [1516.0, 1516.0],
            [959.5, 539.5],
            Distortion::RadialTangential(rt),
        )
        .unwrap();
        Lens::new(&intrinsics)
    }

    #[test]
    fn undistort_inverts_distort_across_the_image() {
        let l = lens();
        for (x, y) in [(0.0, 0.0), (959.5, 539.5), (1919.0, 1079.0), (100.0, 900.0)] {
            let p = Vector2::new(x, y);
            let back = l.distort(l.undistort(p));
            assert!((back - p).norm() < 1e-6, "{p:?} -> {back:?}");
        }
    }

    #[test]
    fn a_camera_without_distortion_maps_pixels_to_themselves() {
        let intrinsics = Intrinsics::from_horizontal_fov(640, 480, 60.0).unwrap();
        let l = Lens::new(&intrinsics);
        let p = Vector2::new(12.25, 400.5);
        assert!(l.is_identity());
        assert_eq!(l.distort(p), p);
        assert_eq!(l.undistort(p), p);
    }
}
