//! The one place where platform (OpenXR) conventions meet surgnav's.
//!
//! surgnav everywhere else: lengths in millimetres; camera frames in the
//! OpenCV convention (+x right, +y down, +z forward, out of the lens).
//! OpenXR (and the HoloLens 2 / Magic Leap 2 platform APIs): lengths in
//! metres; view and camera frames +x right, +y up, −z forward.
//! Both keep the headset's world axes as they are (its SLAM frame); only the
//! unit differs there.
//!
//! hl2ss (`surgnav-hmd --hl2ss`): poses are 16 f32 in System.Numerics'
//! row-vector layout (`p' = p · M`, translation in floats 12–14), metres, the
//! PV camera +x right, +y up, −z forward (OpenXR's axes); an all-zero matrix
//! means the headset lost its world tracking. Its Unity sample draws in
//! Unity's left-handed world: hl2ss's with z flipped.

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

/// Tolerance on `Rᵀ R = I` and `det R = 1` for a pose sent as f32: a rotation rounded to f32
/// is orthonormal to ~1e-7; 1e-4 also passes one composed of a few f32 products, and refuses a
/// scaled or sheared matrix (a scale of 1.0001 is 2e-4).
pub const HL2SS_RIGID_TOLERANCE: f64 = 1e-4;

/// What an hl2ss camera pose says.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Hl2ssCameraPose {
    /// `hmd_from_camera`: OpenCV camera frame, millimetres, in the headset's world.
    Tracked(Isometry3<f64>),
    /// All zero: the headset had lost its world tracking at capture.
    Lost,
}

/// A pose matrix that is neither rigid nor the "lost" zero matrix.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum PoseFault {
    #[error("pose has a NaN or infinite element")]
    NotFinite,
    #[error(
        "pose is not rigid: its rotation is off orthonormal by {error:.2e} (tolerance {HL2SS_RIGID_TOLERANCE:e})"
    )]
    NotRigid { error: f64 },
    #[error("pose's projective part is {row:?}, a rigid transform's is [0, 0, 0, 1]")]
    NotAffine { row: [f32; 4] },
}

/// An hl2ss PV pose (row-vector layout, PV camera → world, metres) as surgnav's
/// `hmd_from_camera` (OpenCV camera, mm). Read column-major, the 16 floats are the
/// column-vector `world_from_camera` (the transpose of the row-vector matrix).
pub fn hmd_from_hl2ss_camera_mm(pose: &[f32; 16]) -> Result<Hl2ssCameraPose, PoseFault> {
    if pose.iter().any(|v| !v.is_finite()) {
        return Err(PoseFault::NotFinite);
    }
    if pose[15] == 0.0 {
        return Ok(Hl2ssCameraPose::Lost);
    }
    // Row-vector M: rows 0–2 are the images of the axes, row 3 the translation; its column 3
    // (floats 3, 7, 11, 15) is the projective part.
    let row = [pose[3], pose[7], pose[11], pose[15]];
    if row != [0.0, 0.0, 0.0, 1.0] {
        return Err(PoseFault::NotAffine { row });
    }
    let world_from_camera = nalgebra::Matrix4::from_column_slice(pose).cast::<f64>();
    let rotation = world_from_camera.fixed_view::<3, 3>(0, 0).into_owned();
    let orthonormality = (rotation.transpose() * rotation - nalgebra::Matrix3::identity()).amax();
    let determinant = (rotation.determinant() - 1.0).abs();
    let error = orthonormality.max(determinant);
    if error > HL2SS_RIGID_TOLERANCE {
        return Err(PoseFault::NotRigid { error });
    }
    let world_from_camera_m = Isometry3::from_parts(
        Translation3::from(world_from_camera.fixed_view::<3, 1>(0, 3).into_owned()),
        UnitQuaternion::from_matrix(&rotation),
    );
    Ok(Hl2ssCameraPose::Tracked(hmd_from_opencv_camera_mm(
        &world_from_camera_m,
    )))
}

/// The inverse of [`hmd_from_hl2ss_camera_mm`] for a tracked pose: what hl2ss would send for
/// the camera at `hmd_from_camera_mm` (a fake hl2ss server's poses).
pub fn hl2ss_camera_pose(hmd_from_camera_mm: &Isometry3<f64>) -> [f32; 16] {
    let mut world_from_xr_camera = hmd_from_camera_mm
        * Isometry3::from_parts(
            Translation3::identity(),
            openxr_view_from_opencv_camera().inverse(),
        );
    world_from_xr_camera.translation.vector /= MM_PER_M;
    let matrix = world_from_xr_camera.to_homogeneous();
    std::array::from_fn(|i| matrix.as_slice()[i] as f32)
}

/// A pose in the headset's world (mm) as the Unity sample places objects: position in metres
/// and rotation quaternion `(x, y, z, w)`, in Unity's left-handed world (z flipped). The
/// object's local axes are mirrored the same way (its local z flips), so a shape symmetric
/// about its local xy plane, or drawn along its local y, looks the same.
pub fn unity_pose_m(hmd_from_object_mm: &Isometry3<f64>) -> ([f32; 3], [f32; 4]) {
    let t = hmd_from_object_mm.translation.vector / MM_PER_M;
    let q = hmd_from_object_mm.rotation.quaternion();
    (
        [t.x as f32, t.y as f32, -t.z as f32],
        [-q.i as f32, -q.j as f32, q.k as f32, q.w as f32],
    )
}

/// The inverse of [`unity_pose_m`] (what a fake Unity sample's scene means in the headset's
/// world, mm).
pub fn hmd_pose_from_unity_mm(position_m: [f32; 3], rotation_xyzw: [f32; 4]) -> Isometry3<f64> {
    let [x, y, z] = position_m.map(f64::from);
    let [qx, qy, qz, qw] = rotation_xyzw.map(f64::from);
    Isometry3::from_parts(
        Translation3::new(x * MM_PER_M, y * MM_PER_M, -z * MM_PER_M),
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(qw, -qx, -qy, qz)),
    )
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

    fn row_vector(world_from_camera_m: &Isometry3<f64>) -> [f32; 16] {
        // System.Numerics stores M with M41..M43 the translation: the transpose of the
        // column-vector matrix, row by row, is the column-vector matrix column by column.
        let m = world_from_camera_m.to_homogeneous().transpose();
        std::array::from_fn(|i| m[(i / 4, i % 4)] as f32)
    }

    #[test]
    fn an_hl2ss_camera_looking_down_minus_z_sees_ahead_on_plus_z_in_millimetres() {
        // The PV camera 1.6 m up, turned 90° left (about +y): it looks along world −x.
        let world_from_camera_m = Isometry3::new(
            Vector3::new(0.0, 1.6, 0.0),
            Vector3::y() * std::f64::consts::FRAC_PI_2,
        );
        let pose = row_vector(&world_from_camera_m);
        assert_eq!(&pose[12..15], &[0.0, 1.6, 0.0]);
        let Ok(Hl2ssCameraPose::Tracked(hmd_from_camera)) = hmd_from_hl2ss_camera_mm(&pose) else {
            panic!("a rigid pose is tracked");
        };
        // 2 m along world −x and 0.1 m higher: ahead and above the camera.
        let point_in_camera = hmd_from_camera.inverse() * Point3::new(-2000.0, 1700.0, 0.0);
        assert_relative_eq!(
            point_in_camera,
            Point3::new(0.0, -100.0, 2000.0),
            epsilon = 1e-3
        );
        // And back.
        let again = hl2ss_camera_pose(&hmd_from_camera);
        for (a, b) in again.iter().zip(&pose) {
            assert!((a - b).abs() < 1e-6, "{again:?} {pose:?}");
        }
    }

    #[test]
    fn an_all_zero_pose_is_lost_tracking() {
        assert_eq!(
            hmd_from_hl2ss_camera_mm(&[0.0; 16]),
            Ok(Hl2ssCameraPose::Lost)
        );
    }

    #[test]
    fn nan_scaled_or_projective_poses_are_refused() {
        let mut pose = row_vector(&Isometry3::identity());
        pose[13] = f32::NAN;
        assert_eq!(hmd_from_hl2ss_camera_mm(&pose), Err(PoseFault::NotFinite));
        let mut scaled = row_vector(&Isometry3::identity());
        scaled[0] = 1.01;
        assert!(matches!(
            hmd_from_hl2ss_camera_mm(&scaled),
            Err(PoseFault::NotRigid { .. })
        ));
        let mut projective = row_vector(&Isometry3::identity());
        projective[3] = 0.5;
        assert!(matches!(
            hmd_from_hl2ss_camera_mm(&projective),
            Err(PoseFault::NotAffine { .. })
        ));
    }

    #[test]
    fn a_unity_pose_is_the_same_place_with_z_flipped() {
        let hmd_from_object = Isometry3::new(
            Vector3::new(100.0, 200.0, -1500.0),
            Vector3::new(0.3, -0.2, 0.5),
        );
        let (position, rotation) = unity_pose_m(&hmd_from_object);
        assert_relative_eq!(position[2], 1.5, epsilon = 1e-6);
        // A point on the object's local x axis lands, in Unity, on the mirror image of where it
        // lands in the headset's world.
        let in_hmd = hmd_from_object * Point3::new(50.0, 0.0, 0.0);
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            f64::from(rotation[3]),
            f64::from(rotation[0]),
            f64::from(rotation[1]),
            f64::from(rotation[2]),
        ));
        let p = Vector3::new(
            f64::from(position[0]),
            f64::from(position[1]),
            f64::from(position[2]),
        );
        let in_unity_m = q * Vector3::new(0.05, 0.0, 0.0) + p;
        assert_relative_eq!(
            in_unity_m,
            Vector3::new(in_hmd.x, in_hmd.y, -in_hmd.z) / 1000.0,
            epsilon = 1e-6
        );
        let back = hmd_pose_from_unity_mm(position, rotation);
        assert_relative_eq!(
            back.translation.vector,
            hmd_from_object.translation.vector,
            epsilon = 1e-3
        );
        assert!(back.rotation.angle_to(&hmd_from_object.rotation) < 1e-6);
    }
}
