//! Views: where an eye is in the headset's world and how it projects.
//!
//! The eye frame is the **OpenCV camera frame** (+x right, +y down, +z forward), millimetres,
//! like every camera in surgnav; `hmd_from_eye * point_in_eye = point_in_hmd`. A projection is
//! an off-axis frustum given by the tangents of its four edges in that frame, which covers a
//! pinhole camera (from [`Intrinsics`], pixel centres at integer coordinates as in OpenCV) and
//! an OpenXR view's `XrFovf` alike. The clip space is wgpu's: x and y in `[-1, 1]` with +y up,
//! depth in `[0, 1]`.

use nalgebra::{Isometry3, Matrix4, Point3, Translation3, Vector3};
use surgnav_core::camera::Intrinsics;

/// Why a projection or view was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ViewError {
    /// A value is NaN or infinite.
    #[error("projection value {what} is not finite")]
    NotFinite {
        /// Which value.
        what: &'static str,
    },
    /// The frustum is empty or inverted.
    #[error(
        "projection frustum is empty: need left < right and top < bottom tangents, got left {left_tan}, right {right_tan}, top {top_tan}, bottom {bottom_tan}"
    )]
    EmptyFrustum {
        /// Left edge tangent.
        left_tan: f64,
        /// Right edge tangent.
        right_tan: f64,
        /// Top edge tangent (OpenCV: negative above the axis).
        top_tan: f64,
        /// Bottom edge tangent.
        bottom_tan: f64,
    },
    /// Near and far planes are not `0 < near < far`.
    #[error("clip planes must satisfy 0 < near < far, got near {near_mm} mm, far {far_mm} mm")]
    ClipPlanes {
        /// Near plane, mm.
        near_mm: f64,
        /// Far plane, mm.
        far_mm: f64,
    },
}

/// Default near clip plane: closer than any tool a wearer holds (mm).
pub const DEFAULT_NEAR_MM: f64 = 50.0;
/// Default far clip plane: the far wall of an operating room (mm).
pub const DEFAULT_FAR_MM: f64 = 10_000.0;

/// An off-axis perspective projection in the OpenCV eye frame.
///
/// Each tangent is the slope of one frustum edge: `x / z` at the left and right edges, `y / z`
/// at the top and bottom edges (top is negative for a centred camera, since +y is down).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projection {
    left_tan: f64,
    right_tan: f64,
    top_tan: f64,
    bottom_tan: f64,
    near_mm: f64,
    far_mm: f64,
}

impl Projection {
    /// A frustum from its edge tangents and clip planes.
    ///
    /// # Errors
    /// [`ViewError`] for non-finite values, an empty frustum or bad clip planes.
    pub fn from_tangents(
        [left_tan, right_tan]: [f64; 2],
        [top_tan, bottom_tan]: [f64; 2],
        near_mm: f64,
        far_mm: f64,
    ) -> Result<Self, ViewError> {
        for (what, value) in [
            ("left tangent", left_tan),
            ("right tangent", right_tan),
            ("top tangent", top_tan),
            ("bottom tangent", bottom_tan),
            ("near plane", near_mm),
            ("far plane", far_mm),
        ] {
            if !value.is_finite() {
                return Err(ViewError::NotFinite { what });
            }
        }
        if left_tan >= right_tan || top_tan >= bottom_tan {
            return Err(ViewError::EmptyFrustum {
                left_tan,
                right_tan,
                top_tan,
                bottom_tan,
            });
        }
        if near_mm <= 0.0 || far_mm <= near_mm {
            return Err(ViewError::ClipPlanes { near_mm, far_mm });
        }
        Ok(Self {
            left_tan,
            right_tan,
            top_tan,
            bottom_tan,
            near_mm,
            far_mm,
        })
    }

    /// The projection of a pinhole camera whose image is rendered at its own size: pixel `(u, v)`
    /// of the render is the camera's pixel `(u, v)` (centres at integer coordinates). Distortion
    /// is ignored (a display is not distorted; undistort camera images before overlaying).
    ///
    /// # Errors
    /// [`ViewError::ClipPlanes`] for bad clip planes.
    pub fn from_intrinsics(
        intrinsics: &Intrinsics,
        near_mm: f64,
        far_mm: f64,
    ) -> Result<Self, ViewError> {
        let [fx, fy] = intrinsics.focal_px();
        let [cx, cy] = intrinsics.principal_point_px();
        let (width, height) = (
            f64::from(intrinsics.width_px()),
            f64::from(intrinsics.height_px()),
        );
        Self::from_tangents(
            [(-0.5 - cx) / fx, (width - 0.5 - cx) / fx],
            [(-0.5 - cy) / fy, (height - 0.5 - cy) / fy],
            near_mm,
            far_mm,
        )
    }

    /// The projection of an OpenXR view's field of view (`XrFovf`, radians; OpenXR's view frame
    /// has +y up, so its up angle is positive above the axis).
    ///
    /// # Errors
    /// [`ViewError`] for an empty or non-finite field of view or bad clip planes.
    pub fn from_openxr_fov(
        [angle_left_rad, angle_right_rad]: [f64; 2],
        [angle_up_rad, angle_down_rad]: [f64; 2],
        near_mm: f64,
        far_mm: f64,
    ) -> Result<Self, ViewError> {
        Self::from_tangents(
            [angle_left_rad.tan(), angle_right_rad.tan()],
            [-angle_up_rad.tan(), -angle_down_rad.tan()],
            near_mm,
            far_mm,
        )
    }

    /// A symmetric frustum with this horizontal field of view and aspect ratio (width / height).
    ///
    /// # Errors
    /// [`ViewError`] for a field of view outside `(0°, 180°)`, a non-positive aspect or bad clip
    /// planes.
    pub fn symmetric(
        horizontal_fov_deg: f64,
        aspect: f64,
        near_mm: f64,
        far_mm: f64,
    ) -> Result<Self, ViewError> {
        let half_x = (horizontal_fov_deg.to_radians() / 2.0).tan();
        let half_y = half_x / aspect;
        Self::from_tangents([-half_x, half_x], [-half_y, half_y], near_mm, far_mm)
    }

    /// Edge tangents `[left, right, top, bottom]`.
    pub fn tangents(&self) -> [f64; 4] {
        [self.left_tan, self.right_tan, self.top_tan, self.bottom_tan]
    }

    /// Near and far clip planes, mm.
    pub fn clip_planes_mm(&self) -> [f64; 2] {
        [self.near_mm, self.far_mm]
    }

    /// The matrix from the OpenCV eye frame (mm) to wgpu clip space.
    pub fn clip_from_eye(&self) -> Matrix4<f64> {
        let (l, r, t, b) = (self.left_tan, self.right_tan, self.top_tan, self.bottom_tan);
        let (n, f) = (self.near_mm, self.far_mm);
        // x_ndc = (2 x/z − (r + l)) / (r − l); y_ndc = (2 y/z − (t + b)) / (t − b), which maps the
        // top edge (y/z = t) to +1; depth = f (z − n) / (z (f − n)); w = z.
        Matrix4::new(
            2.0 / (r - l),
            0.0,
            -(r + l) / (r - l),
            0.0,
            0.0,
            2.0 / (t - b),
            -(t + b) / (t - b),
            0.0,
            0.0,
            0.0,
            f / (f - n),
            -f * n / (f - n),
            0.0,
            0.0,
            1.0,
            0.0,
        )
    }
}

/// One eye's view: its pose in the headset's world and its projection.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    /// Maps the OpenCV eye frame (mm) to the headset's world (mm).
    pub hmd_from_eye: Isometry3<f64>,
    /// The eye's frustum.
    pub projection: Projection,
}

impl View {
    /// Projects a world point to render-target pixels (OpenCV convention: pixel centres at integer
    /// coordinates, +v down) of a `width` × `height` target, or `None` behind the eye.
    pub fn project_px(&self, point_hmd: &Point3<f64>, width: u32, height: u32) -> Option<[f64; 2]> {
        let eye = self.hmd_from_eye.inverse_transform_point(point_hmd);
        if eye.z <= 0.0 {
            return None;
        }
        let clip = self.projection.clip_from_eye() * eye.to_homogeneous();
        let (x_ndc, y_ndc) = (clip.x / clip.w, clip.y / clip.w);
        Some([
            (x_ndc + 1.0) / 2.0 * f64::from(width) - 0.5,
            (1.0 - y_ndc) / 2.0 * f64::from(height) - 0.5,
        ])
    }
}

/// The two views of one stereo frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StereoView {
    /// Left eye.
    pub left: View,
    /// Right eye.
    pub right: View,
}

impl StereoView {
    /// Views for a head at `hmd_from_head` (OpenCV axes: +x towards the right eye, +y down, +z
    /// forward) with the eyes `ipd_mm` apart on its x axis, each with its own (off-axis)
    /// projection. An OpenXR runtime gives each eye's pose directly; this is for simulated
    /// headsets.
    pub fn from_head(
        hmd_from_head: &Isometry3<f64>,
        ipd_mm: f64,
        left: Projection,
        right: Projection,
    ) -> Self {
        let eye = |x_mm: f64| hmd_from_head * Translation3::from(Vector3::new(x_mm, 0.0, 0.0));
        Self {
            left: View {
                hmd_from_eye: eye(-ipd_mm / 2.0),
                projection: left,
            },
            right: View {
                hmd_from_eye: eye(ipd_mm / 2.0),
                projection: right,
            },
        }
    }

    /// Both views, left first.
    pub fn views(&self) -> [View; 2] {
        [self.left, self.right]
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // tests may panic

    use super::*;
    use surgnav_core::camera::Distortion;

    #[test]
    fn intrinsics_projection_maps_points_to_their_pinhole_pixels() {
        let k =
            Intrinsics::new(320, 240, [300.0, 310.0], [150.5, 121.0], Distortion::None).unwrap();
        let view = View {
            hmd_from_eye: Isometry3::identity(),
            projection: Projection::from_intrinsics(&k, 10.0, 1000.0).unwrap(),
        };
        for p in [
            Point3::new(0.0, 0.0, 400.0),
            Point3::new(-50.0, 30.0, 250.0),
            Point3::new(80.0, -60.0, 600.0),
        ] {
            let [u, v] = view.project_px(&p, 320, 240).unwrap();
            assert!((u - (300.0 * p.x / p.z + 150.5)).abs() < 1e-9);
            assert!((v - (310.0 * p.y / p.z + 121.0)).abs() < 1e-9);
        }
    }

    #[test]
    fn depth_spans_zero_at_near_to_one_at_far() {
        let projection = Projection::symmetric(60.0, 4.0 / 3.0, 10.0, 1000.0).unwrap();
        let depth = |z: f64| {
            let clip = projection.clip_from_eye() * Point3::new(0.0, 0.0, z).to_homogeneous();
            clip.z / clip.w
        };
        assert!(depth(10.0).abs() < 1e-12);
        assert!((depth(1000.0) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn openxr_fov_up_is_minus_y_in_the_opencv_eye() {
        let p = Projection::from_openxr_fov([-0.7, 0.6], [0.5, -0.4], 10.0, 100.0).unwrap();
        let [l, r, t, b] = p.tangents();
        assert!((l - (-0.7f64).tan()).abs() < 1e-12 && (r - 0.6f64.tan()).abs() < 1e-12);
        assert!((t + 0.5f64.tan()).abs() < 1e-12 && (b - 0.4f64.tan()).abs() < 1e-12);
    }

    #[test]
    fn bad_frustums_are_refused() {
        assert!(matches!(
            Projection::from_tangents([0.5, -0.5], [-0.5, 0.5], 1.0, 2.0),
            Err(ViewError::EmptyFrustum { .. })
        ));
        assert!(matches!(
            Projection::from_tangents([-0.5, 0.5], [-0.5, 0.5], 0.0, 2.0),
            Err(ViewError::ClipPlanes { .. })
        ));
        assert!(matches!(
            Projection::from_tangents([f64::NAN, 0.5], [-0.5, 0.5], 1.0, 2.0),
            Err(ViewError::NotFinite { .. })
        ));
    }
}
