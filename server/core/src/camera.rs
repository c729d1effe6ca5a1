//! Pinhole camera model of a headset camera, in the OpenCV camera frame
//! (+x right, +y down, +z forward; pixel centres at integer coordinates).
//!
//! Constructed only through [`Intrinsics::new`], so every value in the core
//! has a positive focal length, a principal point inside the image and
//! finite distortion coefficients.

use serde::{Deserialize, Serialize};

/// OpenCV's radial-tangential model: `k1 k2 p1 p2 k3 k4 k5 k6`
/// (the rational model when any of `k4..k6` is non-zero).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct RadialTangential {
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    pub k3: f64,
    pub k4: f64,
    pub k5: f64,
    pub k6: f64,
}

impl RadialTangential {
    /// From OpenCV's coefficient vector of 4, 5 or 8 values.
    pub fn from_opencv(coefficients: &[f64]) -> Result<Self, IntrinsicsError> {
        let c = |i: usize| coefficients.get(i).copied().unwrap_or(0.0);
        if !matches!(coefficients.len(), 4 | 5 | 8) {
            return Err(IntrinsicsError::DistortionLength {
                actual: coefficients.len(),
            });
        }
        if let Some(index) = coefficients.iter().position(|v| !v.is_finite()) {
            return Err(IntrinsicsError::NotFinite {
                what: "distortion coefficient",
                index,
            });
        }
        Ok(Self {
            k1: c(0),
            k2: c(1),
            p1: c(2),
            p2: c(3),
            k3: c(4),
            k4: c(5),
            k5: c(6),
            k6: c(7),
        })
    }

    /// OpenCV's coefficient vector: 5 values, or 8 for the rational model.
    pub fn to_opencv(&self) -> Vec<f64> {
        let mut out = vec![self.k1, self.k2, self.p1, self.p2, self.k3];
        if self.k4 != 0.0 || self.k5 != 0.0 || self.k6 != 0.0 {
            out.extend([self.k4, self.k5, self.k6]);
        }
        out
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub enum Distortion {
    #[default]
    None,
    RadialTangential(RadialTangential),
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    width_px: u32,
    height_px: u32,
    fx_px: f64,
    fy_px: f64,
    cx_px: f64,
    cy_px: f64,
    distortion: Distortion,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IntrinsicsError {
    #[error("image size must be non-zero, got {width_px}x{height_px}")]
    EmptyImage { width_px: u32, height_px: u32 },
    #[error("{what} {index} is not finite")]
    NotFinite { what: &'static str, index: usize },
    #[error("focal length must be positive, got fx={fx_px} fy={fy_px} px")]
    NonPositiveFocal { fx_px: f64, fy_px: f64 },
    #[error("principal point ({cx_px}, {cy_px}) px lies outside the {width_px}x{height_px} image")]
    PrincipalPointOutside {
        cx_px: f64,
        cy_px: f64,
        width_px: u32,
        height_px: u32,
    },
    #[error("distortion needs 4, 5 or 8 coefficients, got {actual}")]
    DistortionLength { actual: usize },
}

impl Intrinsics {
    pub fn new(
        width_px: u32,
        height_px: u32,
        [fx_px, fy_px]: [f64; 2],
        [cx_px, cy_px]: [f64; 2],
        distortion: Distortion,
    ) -> Result<Self, IntrinsicsError> {
        if width_px == 0 || height_px == 0 {
            return Err(IntrinsicsError::EmptyImage {
                width_px,
                height_px,
            });
        }
        let values = [fx_px, fy_px, cx_px, cy_px];
        if let Some(index) = values.iter().position(|v| !v.is_finite()) {
            return Err(IntrinsicsError::NotFinite {
                what: "intrinsic (fx, fy, cx, cy)",
                index,
            });
        }
        if fx_px <= 0.0 || fy_px <= 0.0 {
            return Err(IntrinsicsError::NonPositiveFocal { fx_px, fy_px });
        }
        let inside = |c: f64, size: u32| (0.0..=f64::from(size)).contains(&c);
        if !inside(cx_px, width_px) || !inside(cy_px, height_px) {
            return Err(IntrinsicsError::PrincipalPointOutside {
                cx_px,
                cy_px,
                width_px,
                height_px,
            });
        }
        Ok(Self {
            width_px,
            height_px,
            fx_px,
            fy_px,
            cx_px,
            cy_px,
            distortion,
        })
    }

    /// A distortion-free camera of the given size and horizontal field of
    /// view, principal point at the image centre, square pixels.
    pub fn from_horizontal_fov(
        width_px: u32,
        height_px: u32,
        horizontal_fov_deg: f64,
    ) -> Result<Self, IntrinsicsError> {
        let f_px = f64::from(width_px) / 2.0 / (horizontal_fov_deg.to_radians() / 2.0).tan();
        Self::new(
            width_px,
            height_px,
            [f_px, f_px],
            [
                (f64::from(width_px) - 1.0) / 2.0,
                (f64::from(height_px) - 1.0) / 2.0,
            ],
            Distortion::None,
        )
    }

    pub fn width_px(&self) -> u32 {
        self.width_px
    }
    pub fn height_px(&self) -> u32 {
        self.height_px
    }
    pub fn focal_px(&self) -> [f64; 2] {
        [self.fx_px, self.fy_px]
    }
    pub fn principal_point_px(&self) -> [f64; 2] {
        [self.cx_px, self.cy_px]
    }
    pub fn distortion(&self) -> Distortion {
        self.distortion
    }
}
