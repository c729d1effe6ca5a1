#![allow(clippy::unwrap_used, clippy::expect_used)] // tests
// Shared by the integration tests (each includes it with `mod common;`).
#![allow(dead_code)]

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use surgnav_config::MarkerFamily;
use surgnav_core::camera::Intrinsics;
use surgnav_sim::motion::{HeadMotion, Motion};
use surgnav_sim::{RenderSettings, Scene, SceneBody, SceneMarker, SimSettings, Simulator};

pub fn config_path(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../config/examples")
        .join(name)
}

pub fn still_head() -> HeadMotion {
    HeadMotion::still(500.0)
}

pub fn pose(t: [f64; 3], euler_deg: [f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_euler_angles(
            euler_deg[0].to_radians(),
            euler_deg[1].to_radians(),
            euler_deg[2].to_radians(),
        ),
    )
}

/// A body with one marker at its origin, standing at `hmd_from_body`.
pub fn marker_body(
    name: &str,
    family: MarkerFamily,
    id: u32,
    edge_mm: f64,
    hmd_from_body: Isometry3<f64>,
) -> SceneBody {
    SceneBody {
        name: name.into(),
        markers: vec![SceneMarker {
            name: name.into(),
            family,
            id,
            edge_mm,
            body_from_marker: Isometry3::identity(),
        }],
        motion: Motion::Static(hmd_from_body),
        tip_in_body_mm: None,
    }
}

/// A still camera looking at an ArUco 4x4 marker and a tag36h11, both tilted.
pub fn two_marker_scene() -> Scene {
    Scene {
        head: still_head(),
        bodies: vec![
            marker_body(
                "aruco",
                MarkerFamily::Aruco { bits: 4, count: 50 },
                3,
                60.0,
                // Marker +z towards the camera: a half turn about x, then tilts.
                pose([-85.0, 5.0, 420.0], [180.0 + 12.0, 28.0, 7.0]),
            ),
            marker_body(
                "apriltag",
                MarkerFamily::AprilTag36h11,
                17,
                60.0,
                pose([85.0, -10.0, 400.0], [180.0 - 22.0, -10.0, -15.0]),
            ),
        ],
        background_z_mm: 1200.0,
        background_seed: 7,
        hmd_from_image: None,
        dictionaries: Vec::new(),
    }
}

/// 640x360 with the HoloLens 2 photo-video field of view.
pub fn small_camera() -> Intrinsics {
    Intrinsics::from_horizontal_fov(640, 360, surgnav_sim::camera::HL2_PV_HORIZONTAL_FOV_DEG)
        .unwrap()
}

pub fn clean_settings(frames: usize) -> SimSettings {
    SimSettings {
        frames,
        render: RenderSettings {
            threads: 2,
            ..RenderSettings::default()
        },
        ..SimSettings::default()
    }
}

pub fn simulator(scene: Scene, settings: SimSettings) -> Simulator {
    Simulator::new(scene, small_camera(), settings).unwrap()
}

pub fn max_abs_diff(a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
    (a.to_homogeneous() - b.to_homogeneous()).abs().max()
}

pub fn point_distance(a: &Point3<f64>, b: &Point3<f64>) -> f64 {
    (a - b).norm()
}

pub fn unit(v: [f64; 3]) -> Vector3<f64> {
    Vector3::from(v).normalize()
}
