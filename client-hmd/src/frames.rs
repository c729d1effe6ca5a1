//! The one place where platform (OpenXR) conventions meet surgnav's.
//!
//! surgnav everywhere else: lengths in millimetres; camera frames in the
//! OpenCV convention (+x right, +y down, +z forward, out of the lens).
//! OpenXR (and the HoloLens 2 / Magic Leap 2 platform APIs): lengths in
//! metres; view and camera frames +x right, +y up, −z forward.
//! Both keep the headset's world axes as they are (its SLAM frame); only the
//! unit differs there.

use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// Millimetres per metre.
const MM_PER_M: f64 = 1000.0;

/// `openxr_view_from_opencv_camera`: a half turn about +x (y and z flip).
pub fn openxr_view_from_opencv_camera() -> UnitQuaternion<f64> {
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_axis_angle(
        &Vector3::x_axis(),
        std::f64::consts::PI,
    ))
}

/// A camera pose reported by the platform (OpenXR convention, metres) as
/// surgnav's `hmd_from_camera` (OpenCV camera frame, millimetres).
pub fn hmd_from_opencv_camera_mm(world_from_openxr_camera_m: &Isometry3<f64>) -> Isometry3<f64> {
    let mut hmd_from_camera = world_from_openxr_camera_m
        * Isometry3::from_parts(Translation3::identity(), openxr_view_from_opencv_camera());
    hmd_from_camera.translation.vector *= MM_PER_M;
    hmd_from_camera
}

/// A surgnav pose in the headset's world (millimetres) as an OpenXR pose in
/// the same world (metres), for rendering. Body frames are not camera frames,
/// so their axes are kept.
pub fn openxr_pose_m(hmd_from_body_mm: &Isometry3<f64>) -> Isometry3<f64> {
    let mut pose = *hmd_from_body_mm;
    pose.translation.vector /= MM_PER_M;
    pose
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use nalgebra::Point3;

    #[test]
    fn a_point_ahead_of_the_openxr_camera_is_ahead_of_the_opencv_camera() {
        // Platform camera 1.5 m up, looking along the world's −z.
        let world_from_xr_camera = Isometry3::translation(0.0, 1.5, 0.0);
        let hmd_from_camera = hmd_from_opencv_camera_mm(&world_from_xr_camera);
        // 2 m ahead and 0.1 m above the camera, in the world, in mm.
        let point_in_hmd = Point3::new(0.0, 1600.0, -2000.0);
        let point_in_camera = hmd_from_camera.inverse() * point_in_hmd;
        // OpenCV: ahead is +z, above is −y.
        assert_relative_eq!(
            point_in_camera,
            Point3::new(0.0, -100.0, 2000.0),
            epsilon = 1e-9
        );
    }

    #[test]
    fn metres_and_millimetres_round_trip() {
        let pose_mm = Isometry3::new(
            Vector3::new(12.0, -340.0, 5600.0),
            Vector3::new(0.1, 0.2, 0.3),
        );
        let pose_m = openxr_pose_m(&pose_mm);
        assert_relative_eq!(
            pose_m.translation.vector,
            Vector3::new(0.012, -0.34, 5.6),
            epsilon = 1e-12
        );
        assert_relative_eq!(pose_m.rotation, pose_mm.rotation);
    }
}
