//! Camera presets and the exact projection model the renderer and the ground truth share.
//!
//! Pinhole with OpenCV's radial-tangential distortion (the rational model `k1..k6`, `p1 p2`; no
//! thin-prism or tilt terms), in the OpenCV camera frame (+x right, +y down, +z forward) with
//! pixel centres at integer coordinates: pixel `(i, j)` covers `[i − ½, i + ½] × [j − ½, j + ½]`.
//!
//! Projection is `distort` followed by `u = fx·x_d + cx`, as `cv::projectPoints` does (the tests
//! check it against OpenCV). Rendering needs the inverse — which ray a pixel sample sees — so
//! [`undistort_normalized`] inverts the distortion by Newton's method on the 2×2 system
//! `distort(x) − x_d = 0` with the analytic Jacobian, started at `x_d`, until the residual is
//! below 1e-14 (≈1e-11 px at f = 1500 px). Unlike OpenCV's fixed-point `undistortPoints` (5
//! iterations by default, not converged at strong distortion) it is exact to rounding; it fails,
//! and the renderer draws nothing there, where the distortion polynomial is not invertible
//! (far outside the calibrated field, where the Jacobian becomes singular).

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};
use surgnav_core::camera::{Distortion, Intrinsics, IntrinsicsError, RadialTangential};

/// Horizontal field of view of the HoloLens 2 photo-video camera in its video modes, degrees.
pub const HL2_PV_HORIZONTAL_FOV_DEG: f64 = 64.69;

/// Horizontal field of view used for the Magic Leap 2 RGB camera preset, degrees. A nominal
/// value, not a published calibration: replace it with the device's own intrinsics.
pub const ML2_RGB_HORIZONTAL_FOV_DEG: f64 = 75.0;

/// A headset camera mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum CameraPreset {
    /// HoloLens 2 photo-video camera, 1920x1080.
    #[value(name = "hl2-1920x1080")]
    #[serde(rename = "hl2-1920x1080")]
    Hl2Pv1920x1080,
    /// HoloLens 2 photo-video camera, 1280x720.
    #[value(name = "hl2-1280x720")]
    #[serde(rename = "hl2-1280x720")]
    Hl2Pv1280x720,
    /// HoloLens 2 photo-video camera, 760x428.
    #[value(name = "hl2-760x428")]
    #[serde(rename = "hl2-760x428")]
    Hl2Pv760x428,
    /// Magic Leap 2 RGB camera, 1920x1080 (nominal field of view, see
    /// [`ML2_RGB_HORIZONTAL_FOV_DEG`]).
    #[value(name = "ml2-1920x1080")]
    #[serde(rename = "ml2-1920x1080")]
    Ml2Rgb1920x1080,
    /// Magic Leap 2 RGB camera, 1440x1080 (4:3; nominal field of view).
    #[value(name = "ml2-1440x1080")]
    #[serde(rename = "ml2-1440x1080")]
    Ml2Rgb1440x1080,
}

impl CameraPreset {
    /// Image size, px.
    pub fn size_px(self) -> (u32, u32) {
        match self {
            CameraPreset::Hl2Pv1920x1080 | CameraPreset::Ml2Rgb1920x1080 => (1920, 1080),
            CameraPreset::Hl2Pv1280x720 => (1280, 720),
            CameraPreset::Hl2Pv760x428 => (760, 428),
            CameraPreset::Ml2Rgb1440x1080 => (1440, 1080),
        }
    }

    /// Horizontal field of view, degrees.
    pub fn horizontal_fov_deg(self) -> f64 {
        match self {
            CameraPreset::Hl2Pv1920x1080
            | CameraPreset::Hl2Pv1280x720
            | CameraPreset::Hl2Pv760x428 => HL2_PV_HORIZONTAL_FOV_DEG,
            CameraPreset::Ml2Rgb1920x1080 | CameraPreset::Ml2Rgb1440x1080 => {
                ML2_RGB_HORIZONTAL_FOV_DEG
            }
        }
    }

    /// Distortion-free intrinsics: square pixels, principal point at the image centre.
    pub fn intrinsics(self) -> Result<Intrinsics, IntrinsicsError> {
        let (w, h) = self.size_px();
        Intrinsics::from_horizontal_fov(w, h, self.horizontal_fov_deg())
    }
}

/// The same intrinsics with another distortion.
pub fn with_distortion(
    intrinsics: &Intrinsics,
    distortion: Distortion,
) -> Result<Intrinsics, IntrinsicsError> {
    Intrinsics::new(
        intrinsics.width_px(),
        intrinsics.height_px(),
        intrinsics.focal_px(),
        intrinsics.principal_point_px(),
        distortion,
    )
}

/// Applies the distortion to normalised image coordinates `(x/z, y/z)`.
pub fn distort_normalized(distortion: &Distortion, [x, y]: [f64; 2]) -> [f64; 2] {
    match distortion {
        Distortion::None => [x, y],
        Distortion::RadialTangential(d) => distort_rt(d, x, y).0,
    }
}

/// Distorted point and the Jacobian `∂(x_d, y_d)/∂(x, y)` as `[[a, b], [c, d]]`.
fn distort_rt(d: &RadialTangential, x: f64, y: f64) -> ([f64; 2], [[f64; 2]; 2]) {
    let r2 = x * x + y * y;
    let r4 = r2 * r2;
    let r6 = r4 * r2;
    let num = 1.0 + d.k1 * r2 + d.k2 * r4 + d.k3 * r6;
    let den = 1.0 + d.k4 * r2 + d.k5 * r4 + d.k6 * r6;
    let g = num / den;
    let dnum = d.k1 + 2.0 * d.k2 * r2 + 3.0 * d.k3 * r4;
    let dden = d.k4 + 2.0 * d.k5 * r2 + 3.0 * d.k6 * r4;
    // dg/d(r²)
    let dg = (dnum * den - num * dden) / (den * den);
    let xd = x * g + 2.0 * d.p1 * x * y + d.p2 * (r2 + 2.0 * x * x);
    let yd = y * g + d.p1 * (r2 + 2.0 * y * y) + 2.0 * d.p2 * x * y;
    let a = g + 2.0 * x * x * dg + 2.0 * d.p1 * y + 6.0 * d.p2 * x;
    let b = 2.0 * x * y * dg + 2.0 * d.p1 * x + 2.0 * d.p2 * y;
    let c = 2.0 * x * y * dg + 2.0 * d.p1 * x + 2.0 * d.p2 * y;
    let e = g + 2.0 * y * y * dg + 6.0 * d.p1 * y + 2.0 * d.p2 * x;
    ([xd, yd], [[a, b], [c, e]])
}

/// Residual below which Newton's iteration has converged (normalised coordinates).
const UNDISTORT_TOLERANCE: f64 = 1e-14;
/// Newton iterations before giving up; convergence is quadratic, typically 3–5 are needed.
const UNDISTORT_MAX_ITERATIONS: usize = 30;

/// Inverts [`distort_normalized`] (see the module docs); `None` where it does not converge.
pub fn undistort_normalized(distortion: &Distortion, [xd, yd]: [f64; 2]) -> Option<[f64; 2]> {
    let d = match distortion {
        Distortion::None => return Some([xd, yd]),
        Distortion::RadialTangential(d) => d,
    };
    let (mut x, mut y) = (xd, yd);
    for _ in 0..UNDISTORT_MAX_ITERATIONS {
        let ([fx, fy], [[a, b], [c, e]]) = distort_rt(d, x, y);
        let (rx, ry) = (fx - xd, fy - yd);
        if rx.abs() < UNDISTORT_TOLERANCE && ry.abs() < UNDISTORT_TOLERANCE {
            return Some([x, y]);
        }
        let det = a * e - b * c;
        if !det.is_finite() || det.abs() < 1e-12 {
            return None;
        }
        x -= (e * rx - b * ry) / det;
        y -= (a * ry - c * rx) / det;
        if !x.is_finite() || !y.is_finite() {
            return None;
        }
    }
    None
}

/// Projects a point in camera coordinates to pixels; `None` behind or on the camera plane.
pub fn project(intrinsics: &Intrinsics, p: &Point3<f64>) -> Option<[f64; 2]> {
    if p.z.is_nan() || p.z <= 0.0 {
        return None;
    }
    let [xd, yd] = distort_normalized(&intrinsics.distortion(), [p.x / p.z, p.y / p.z]);
    let [fx, fy] = intrinsics.focal_px();
    let [cx, cy] = intrinsics.principal_point_px();
    Some([fx * xd + cx, fy * yd + cy])
}

/// The ray `(x, y, 1)` in camera coordinates that pixel position `(u, v)` sees.
pub fn pixel_ray(intrinsics: &Intrinsics, [u, v]: [f64; 2]) -> Option<Vector3<f64>> {
    let [fx, fy] = intrinsics.focal_px();
    let [cx, cy] = intrinsics.principal_point_px();
    let [x, y] = undistort_normalized(&intrinsics.distortion(), [(u - cx) / fx, (v - cy) / fy])?;
    Some(Vector3::new(x, y, 1.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn strong() -> Distortion {
        Distortion::RadialTangential(RadialTangential {
            k1: -0.28,
            k2: 0.09,
            p1: 0.0012,
            p2: -0.0007,
            k3: -0.01,
            k4: 0.02,
            k5: 0.0,
            k6: 0.001,
        })
    }

    #[test]
    fn hololens_presets_share_the_field_of_view() {
        for preset in [
            CameraPreset::Hl2Pv1920x1080,
            CameraPreset::Hl2Pv1280x720,
            CameraPreset::Hl2Pv760x428,
        ] {
            let k = preset.intrinsics().unwrap();
            let (w, _) = preset.size_px();
            let fov = 2.0 * (f64::from(w) / 2.0 / k.focal_px()[0]).atan().to_degrees();
            assert!((fov - HL2_PV_HORIZONTAL_FOV_DEG).abs() < 1e-9);
        }
        let f = CameraPreset::Hl2Pv1920x1080
            .intrinsics()
            .unwrap()
            .focal_px()[0];
        assert!((f - 1516.0).abs() < 2.0, "{f}");
    }

    #[test]
    fn undistortion_inverts_distortion_across_the_field() {
        let d = strong();
        for i in -10..=10 {
            for j in -6..=6 {
                let p = [f64::from(i) * 0.06, f64::from(j) * 0.06];
                let back = undistort_normalized(&d, distort_normalized(&d, p)).unwrap();
                assert!((back[0] - p[0]).abs() < 1e-12 && (back[1] - p[1]).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let Distortion::RadialTangential(d) = strong() else {
            unreachable!()
        };
        let (x, y, h) = (0.31, -0.22, 1e-6);
        let (_, j) = distort_rt(&d, x, y);
        let dx = |dx: f64, dy: f64| distort_rt(&d, x + dx, y + dy).0;
        let (px, mx) = (dx(h, 0.0), dx(-h, 0.0));
        let (py, my) = (dx(0.0, h), dx(0.0, -h));
        let num = [
            [(px[0] - mx[0]) / (2.0 * h), (py[0] - my[0]) / (2.0 * h)],
            [(px[1] - mx[1]) / (2.0 * h), (py[1] - my[1]) / (2.0 * h)],
        ];
        for r in 0..2 {
            for c in 0..2 {
                assert!((num[r][c] - j[r][c]).abs() < 1e-7, "{r}{c}");
            }
        }
    }
}
