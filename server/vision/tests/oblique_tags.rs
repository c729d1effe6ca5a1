//! Recall on oblique and small tag36h11 tags: photograph-like `surgnav-sim` renders (textured
//! background, illumination gradient, optical blur, sensor noise, JPEG) of tags seen 55–80°
//! from their normal and 25–90 px across, at 640x480. The full live tracker (a full-frame
//! search in the first frame, its predicted regions after) against plain AprilTag 3 at
//! `quad_decimate` 1 and 2 and plain OpenCV 4.6 on the same frames, judged by the renderer's
//! exact corners.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests

mod common;

use common::baselines::{self, Score, Tag};
use nalgebra::{Isometry3, Translation3, Unit, UnitQuaternion, Vector3};
use opencv::core::Vector;
use surgnav_config::MarkerFamily;
use surgnav_core::camera::Intrinsics;
use surgnav_sim::motion::{HeadMotion, Motion};
use surgnav_sim::scene::facing_rotation;
use surgnav_sim::{RenderSettings, Scene, SceneBody, SceneMarker, SimSettings, Simulator};
use surgnav_vision::image_calibration::decode_gray;
use surgnav_vision::{GrayImage, Tracker, TrackerOptions};

const FAMILY: MarkerFamily = MarkerFamily::AprilTag36h11;
/// Angles between the tag's normal and the line of sight, degrees.
const ANGLES_DEG: [f64; 6] = [55.0, 60.0, 65.0, 70.0, 75.0, 80.0];
/// The tag's black square, px across before foreshortening.
const SIZES_PX: [f64; 6] = [25.0, 35.0, 45.0, 60.0, 75.0, 90.0];
/// Tags per scene, on a 4 x 3 grid of 160 px cells.
const PER_SCENE: usize = 12;
const FRAMES_PER_SCENE: usize = 3;
const DISTANCE_MM: f64 = 500.0;
/// Frames 200 ms apart: in each, the tracker's search for the bodies it has not seen yet is due
/// (every 150 ms), as it is within five frames of a 30 fps stream; in between frames it
/// searches only where seen bodies are predicted, by design, so a tag unseen in one frame is
/// not looked for in the next few.
const FPS: f64 = 5.0;
/// A compressed frame as a webcam or headset stream delivers it.
const JPEG_QUALITY: i32 = 85;
/// The tracker's corners against the renderer's exact ones (a 4 px-narrow tag's corners are
/// the intersection of nearly parallel edges seen through JPEG blocks), px.
const CORNER_RMS_BOUND_PX: f64 = 0.5;

fn camera() -> Intrinsics {
    Intrinsics::from_horizontal_fov(640, 480, 60.0).unwrap()
}

/// One tag of the set: id, angle from the normal, size, tilt-axis direction and spin, deg.
struct Case {
    id: u32,
    angle_deg: f64,
    size_px: f64,
    axis_deg: f64,
    spin_deg: f64,
}

/// Every angle with every size, 36 tags, spread over scenes so that each has all sizes.
fn cases() -> Vec<Case> {
    (0..ANGLES_DEG.len() * SIZES_PX.len())
        .map(|t| {
            let a = t % ANGLES_DEG.len();
            let s = (a + t / ANGLES_DEG.len()) % SIZES_PX.len();
            Case {
                id: 3 + 7 * t as u32,
                angle_deg: ANGLES_DEG[a],
                size_px: SIZES_PX[s],
                axis_deg: (30 * t % 180) as f64,
                spin_deg: (17 * t % 360) as f64,
            }
        })
        .collect()
}

/// `camera_from_marker` for a tag centred on pixel `(u, v)` at `DISTANCE_MM`, turned
/// `angle_deg` from facing the camera.
fn pose(intrinsics: &Intrinsics, u: f64, v: f64, case: &Case) -> Isometry3<f64> {
    let [fx, fy] = intrinsics.focal_px();
    let [cx, cy] = intrinsics.principal_point_px();
    let centre = Vector3::new((u - cx) / fx, (v - cy) / fy, 1.0) * DISTANCE_MM;
    let to_camera = -centre.normalize();
    // Marker +z (out of the print) towards the camera, its +y up in the image.
    let facing = facing_rotation(&Vector3::z(), &Vector3::y(), &to_camera, &-Vector3::y());
    let spin = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), case.spin_deg.to_radians());
    // Tilt about an axis across the line of sight.
    let e1 = to_camera.cross(&Vector3::x()).normalize();
    let e2 = to_camera.cross(&e1);
    let phi = case.axis_deg.to_radians();
    let axis = Unit::new_normalize(e1 * phi.cos() + e2 * phi.sin());
    let tilt = UnitQuaternion::from_axis_angle(&axis, case.angle_deg.to_radians());
    Isometry3::from_parts(Translation3::from(centre), tilt * facing * spin)
}

fn edge_mm(intrinsics: &Intrinsics, case: &Case) -> f64 {
    case.size_px * DISTANCE_MM / intrinsics.focal_px()[0]
}

fn scene(intrinsics: &Intrinsics, cases: &[Case]) -> Scene {
    // A 4 x 3 grid over the image.
    let cell_x = f64::from(intrinsics.width_px()) / 4.0;
    let cell_y = f64::from(intrinsics.height_px()) / 3.0;
    let bodies = cases
        .iter()
        .enumerate()
        .map(|(k, case)| {
            let (u, v) = (
                cell_x * ((k % 4) as f64 + 0.5),
                cell_y * ((k / 4) as f64 + 0.5),
            );
            let name = format!("tag-{}", case.id);
            SceneBody {
                name: name.clone(),
                markers: vec![SceneMarker {
                    name,
                    family: FAMILY,
                    id: case.id,
                    edge_mm: edge_mm(intrinsics, case),
                    body_from_marker: Isometry3::identity(),
                }],
                // The camera is the headset's world (a still head at the origin looking +z).
                motion: Motion::Static(pose(intrinsics, u, v, case)),
                tip_in_body_mm: None,
            }
        })
        .collect();
    Scene {
        head: HeadMotion::still(DISTANCE_MM),
        bodies,
        background_z_mm: 1500.0,
        background_seed: 11,
        hmd_from_image: None,
        dictionaries: Vec::new(),
    }
}

fn jpeg(image: &surgnav_sim::GrayImage) -> GrayImage {
    let mat = opencv::core::Mat::new_rows_cols_with_data(
        image.height as i32,
        image.width as i32,
        &image.data,
    )
    .unwrap();
    let mut bytes = Vector::<u8>::new();
    let params =
        Vector::<i32>::from_slice(&[opencv::imgcodecs::IMWRITE_JPEG_QUALITY, JPEG_QUALITY]);
    opencv::imgcodecs::imencode(".jpg", &mat, &mut bytes, &params).unwrap();
    decode_gray(bytes.as_slice()).unwrap()
}

#[derive(Default)]
struct Scores {
    tracker: Score,
    apriltag_d1: Score,
    apriltag_d2: Score,
    opencv: Score,
}

/// Renders the set and runs every detector on every frame.
fn measure(render: RenderSettings) -> Scores {
    let intrinsics = camera();
    let all = cases();
    let mut scores = Scores::default();
    for (k, chunk) in all.chunks(PER_SCENE).enumerate() {
        let settings = SimSettings {
            seed: 40 + k as u64,
            frames: FRAMES_PER_SCENE,
            fps: FPS,
            render: render.clone(),
            ..SimSettings::default()
        };
        let sim = Simulator::new(scene(&intrinsics, chunk), intrinsics, settings).unwrap();
        let bodies: Vec<_> = chunk
            .iter()
            .map(|c| {
                common::single_marker_body(
                    &format!("tag-{}", c.id),
                    FAMILY,
                    c.id,
                    edge_mm(&intrinsics, c),
                )
            })
            .collect();
        let mut tracker = Tracker::from_bodies(&bodies, TrackerOptions::default()).unwrap();
        for frame in sim.frames() {
            let truth: Vec<Tag> = frame
                .truth
                .bodies
                .iter()
                .flat_map(|b| &b.markers)
                .filter(|m| m.fully_visible())
                .map(|m| (m.id, m.corners_px))
                .collect();
            assert_eq!(truth.len(), chunk.len(), "every tag is in view");
            let gray = jpeg(&frame.image);
            let result = tracker
                .process(&gray.view(), &intrinsics, frame.capture_time_ns, None)
                .unwrap();
            let found: Vec<Tag> = result
                .bodies
                .iter()
                .flat_map(|b| &b.markers)
                .map(|m| (m.id, m.corners_px))
                .collect();
            let s = Score::of(&truth, &found);
            let d1 = baselines::apriltag3(&gray, 1.0);
            for (t, c) in truth.iter().zip(chunk) {
                if !found.iter().any(|f| f.0 == t.0) {
                    let name = format!("tag-{}-{}", c.id, c.id);
                    let why = if result.unrefined_markers.contains(&name) {
                        "detected, edges not fitted"
                    } else {
                        "not detected, or its pose refused"
                    };
                    println!(
                        "scene {k} frame {}: tracker misses id {} at {}° / {} px: {why} (AprilTag 3 at decimate 1 finds it: {})",
                        frame.index,
                        c.id,
                        c.angle_deg,
                        c.size_px,
                        d1.iter().any(|d| d.0 == c.id)
                    );
                }
            }
            scores.tracker.add(s);
            scores.apriltag_d1.add(Score::of(&truth, &d1));
            scores
                .apriltag_d2
                .add(Score::of(&truth, &baselines::apriltag3(&gray, 2.0)));
            scores
                .opencv
                .add(Score::of(&truth, &baselines::opencv_aruco(&gray, FAMILY)));
        }
    }
    println!("tracker:               {}", scores.tracker);
    println!("AprilTag 3 decimate 1: {}", scores.apriltag_d1);
    println!("AprilTag 3 decimate 2: {}", scores.apriltag_d2);
    println!("OpenCV 4.6 aruco:      {}", scores.opencv);
    scores
}

fn photograph_like() -> RenderSettings {
    RenderSettings {
        noise_sigma: 2.5,
        blur_sigma_px: 0.8,
        illumination_gradient: 0.3,
        ..RenderSettings::default()
    }
}

#[test]
fn the_tracker_finds_every_oblique_small_tag_that_plain_apriltag3_or_opencv_finds() {
    let s = measure(photograph_like());
    assert!(
        s.apriltag_d1.found > s.apriltag_d2.found,
        "the set has tags a decimated search misses: {} vs {}",
        s.apriltag_d1,
        s.apriltag_d2
    );
    assert!(
        s.tracker.found >= s.apriltag_d1.found,
        "tracker {} against AprilTag 3 at full resolution {}",
        s.tracker,
        s.apriltag_d1
    );
    assert!(
        s.tracker.found >= s.opencv.found,
        "tracker {} against OpenCV {}",
        s.tracker,
        s.opencv
    );
    assert_eq!(s.tracker.invented, 0, "{}", s.tracker);
    assert!(
        s.tracker.corner_rms_px() <= CORNER_RMS_BOUND_PX,
        "{}",
        s.tracker
    );
}
