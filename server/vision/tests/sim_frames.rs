//! Cross-check on an independent renderer: `surgnav-sim` (exact ray-cast rendering, its own
//! marker patterns and ground truth), head-motion scenario of the minimal example configuration,
//! noise σ = 2 grey levels, no headset errors.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests

mod common;

use std::path::Path;

use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use surgnav_config::MarkerFamily;
use surgnav_core::camera::{Distortion, Intrinsics};
use surgnav_sim::motion::{HeadMotion, Motion};
use surgnav_sim::{
    RenderSettings, ScenarioKind, ScenarioSettings, Scene, SceneBody, SceneMarker, SimSettings,
    Simulator,
};
use surgnav_vision::{GrayImageView, Tracker, TrackerOptions};

/// Target for corner RMS against ground truth, px.
const CORNER_RMS_TARGET_PX: f64 = 0.1;
/// Rotation target for a single marker at 0.5 m, degrees.
const ROTATION_TARGET_DEG: f64 = 0.5;
/// Single markers at 0.5 m: depth is their weakest direction; well under the clinical 2 mm.
const TRANSLATION_BOUND_MM: f64 = 0.5;

/// Runs the head-motion scenario; returns (found, visible, corner RMS px, worst rotation deg,
/// worst translation mm).
fn run(render: RenderSettings, frames: usize) -> (usize, usize, f64, f64, f64) {
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/examples/minimal.toml");
    let app = surgnav_config::load(&config).unwrap();
    let scene =
        Scene::from_application(&app, ScenarioKind::HeadMotion, &ScenarioSettings::default())
            .unwrap();
    // A 960x540 crop of the HoloLens 2 1080p camera (same focal length): fast, same geometry.
    let f = 960.0 / (64.69f64.to_radians() / 2.0).tan();
    let intrinsics = Intrinsics::new(960, 540, [f, f], [479.5, 269.5], Distortion::None).unwrap();
    let settings = SimSettings {
        frames,
        render,
        ..SimSettings::default()
    };
    let sim = Simulator::new(scene, intrinsics, settings).unwrap();
    let mut tracker = Tracker::new(&app, TrackerOptions::default()).unwrap();
    let (mut corner_sq, mut corners, mut visible, mut found) = (0.0, 0, 0, 0);
    let (mut worst_rot, mut worst_trans): (f64, f64) = (0.0, 0.0);
    for frame in sim.frames() {
        let image = &frame.image;
        let view = GrayImageView::new(image.width, image.height, image.width as usize, &image.data)
            .unwrap();
        let result = tracker
            .process(
                &view,
                &frame.reported_intrinsics,
                frame.capture_time_ns,
                Some(&frame.reported_hmd_from_camera),
            )
            .unwrap();
        for body in &frame.truth.bodies {
            let seen_markers: Vec<_> = body.markers.iter().filter(|m| m.fully_visible()).collect();
            visible += seen_markers.len();
            let Some(measured) = result.bodies.iter().find(|b| b.body == body.name) else {
                continue;
            };
            for truth in seen_markers {
                if let Some(m) = measured.markers.iter().find(|m| m.id == truth.id) {
                    found += 1;
                    for (p, q) in m.corners_px.iter().zip(&truth.corners_px) {
                        corner_sq += (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2);
                        corners += 1;
                    }
                }
            }
            let hmd_from_body = measured.hmd_from_body.unwrap();
            worst_rot = worst_rot.max(
                hmd_from_body
                    .rotation
                    .angle_to(&body.hmd_from_body.rotation)
                    .to_degrees(),
            );
            worst_trans = worst_trans.max(
                (hmd_from_body.translation.vector - body.hmd_from_body.translation.vector).norm(),
            );
        }
    }
    let rms = (corner_sq / f64::from(corners.max(1))).sqrt();
    (found, visible, rms, worst_rot, worst_trans)
}

#[test]
fn tracker_meets_the_corner_and_pose_targets_on_surgnav_sim_frames() {
    let render = RenderSettings {
        noise_sigma: 2.0,
        ..RenderSettings::default()
    };
    let (found, visible, rms, worst_rot, worst_trans) = run(render, 6);
    println!(
        "surgnav-sim head motion: {found}/{visible} markers, corner RMS {rms:.4} px, worst body error {worst_rot:.3}° {worst_trans:.3} mm"
    );
    assert!(visible > 0);
    assert_eq!(found, visible);
    assert!(rms <= CORNER_RMS_TARGET_PX, "{rms:.4} px");
    assert!(worst_rot <= ROTATION_TARGET_DEG, "{worst_rot:.3}°");
    assert!(worst_trans <= TRANSLATION_BOUND_MM, "{worst_trans:.3} mm");
}

#[test]
fn blur_and_an_illumination_gradient_keep_corners_within_target() {
    let render = RenderSettings {
        noise_sigma: 2.0,
        blur_sigma_px: 1.0,
        illumination_gradient: 0.4,
        ..RenderSettings::default()
    };
    let (found, visible, rms, worst_rot, worst_trans) = run(render, 4);
    println!(
        "surgnav-sim, blur σ 1 px, gradient 0.4: {found}/{visible} markers, corner RMS {rms:.4} px, worst body error {worst_rot:.3}° {worst_trans:.3} mm"
    );
    assert_eq!(found, visible);
    assert!(rms <= CORNER_RMS_TARGET_PX, "{rms:.4} px");
}

/// Edge-fit corner RMS (px) of a 50 mm tag36h11 seen 3° from face-on at 650 mm (45 px across),
/// turned `roll_deg` in the image, over sub-pixel positions, rendered at 2 × 2 supersampling.
fn face_on_corner_rms(roll_deg: f64, boundary_depth: u32) -> f64 {
    let intrinsics =
        Intrinsics::new(320, 240, [600.0, 600.0], [159.5, 119.5], Distortion::None).unwrap();
    let mut tracker = Tracker::from_bodies(
        &[common::single_marker_body(
            "tag",
            MarkerFamily::AprilTag36h11,
            17,
            50.0,
        )],
        TrackerOptions::default(),
    )
    .unwrap();
    let (mut sum, mut n) = (0.0, 0);
    for k in 0..6 {
        // Marker +z towards the camera, tilted 3° about y, turned about its normal.
        let hmd_from_body = Isometry3::from_parts(
            Translation3::new(0.37 * f64::from(k), -0.23 * f64::from(k), 650.0),
            UnitQuaternion::from_euler_angles(std::f64::consts::PI, 3f64.to_radians(), 0.0)
                * UnitQuaternion::from_euler_angles(0.0, 0.0, roll_deg.to_radians()),
        );
        let scene = Scene {
            head: HeadMotion::still(500.0),
            bodies: vec![SceneBody {
                name: "tag".into(),
                markers: vec![SceneMarker {
                    name: "tag".into(),
                    family: MarkerFamily::AprilTag36h11,
                    id: 17,
                    edge_mm: 50.0,
                    body_from_marker: Isometry3::identity(),
                }],
                motion: Motion::Static(hmd_from_body),
                tip_in_body_mm: None,
            }],
            background_z_mm: 1500.0,
            background_seed: 3 + k as u64,
            hmd_from_image: None,
            dictionaries: Vec::new(),
        };
        let settings = SimSettings {
            frames: 1,
            seed: 11 + k as u64,
            render: RenderSettings {
                supersample: 2,
                noise_sigma: 1.0,
                boundary_depth,
                ..RenderSettings::default()
            },
            ..SimSettings::default()
        };
        let sim = Simulator::new(scene, intrinsics, settings).unwrap();
        let frame = sim.frame(0);
        let image = &frame.image;
        let view = GrayImageView::new(image.width, image.height, image.width as usize, &image.data)
            .unwrap();
        let result = tracker
            .process(&view, &frame.reported_intrinsics, 0, None)
            .unwrap();
        let measured = &result.bodies[0].markers[0];
        assert!(measured.refined, "roll {roll_deg}° position {k}");
        let truth = &frame.truth.bodies[0].markers[0].corners_px;
        sum += common::corner_sq_error(&measured.corners_px, truth);
        n += 4;
    }
    (sum / f64::from(n)).sqrt()
}

/// A camera integrates light over each pixel. A still pixel on a marker's boundaries is
/// integrated over its area, so a marker's edges are where they are at any angle in the image;
/// the 2 × 2 point pattern alone misplaced edges turned 45° (every pixel along such an edge
/// sees the same position within its pattern), which tilted face-on tags by degrees.
#[test]
fn edges_turned_45_degrees_in_the_image_are_rendered_where_they_are() {
    let integrated_45 = face_on_corner_rms(45.0, 4);
    let integrated_8 = face_on_corner_rms(8.0, 4);
    let sampled_45 = face_on_corner_rms(45.0, 0);
    println!(
        "face-on tag, corner RMS: turned 45° {integrated_45:.4} px integrated, \
         {sampled_45:.4} px point-sampled; turned 8° {integrated_8:.4} px integrated"
    );
    assert!(integrated_45 <= 0.04, "{integrated_45:.4} px");
    assert!(integrated_8 <= 0.04, "{integrated_8:.4} px");
    assert!(
        sampled_45 > 2.0 * integrated_45,
        "{sampled_45:.4} vs {integrated_45:.4} px"
    );
}
