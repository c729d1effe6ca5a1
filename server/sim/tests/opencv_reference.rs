#![allow(clippy::unwrap_used, clippy::expect_used)] // tests
//! The simulator against OpenCV: its detector finds the rendered markers where the ground truth
//! says they are, and its projection agrees with ours.

mod common;

use common::*;
use nalgebra::{Point3, Vector3};
use opencv::core::{Mat, Point2d, Point2f, Point3d, Vec3d, Vector};
use opencv::prelude::*;
use surgnav_core::camera::{Distortion, Intrinsics, RadialTangential};
use surgnav_sim::camera::{project, with_distortion};
use surgnav_sim::markers::opencv_dictionary;
use surgnav_sim::{GrayImage, MarkerTruth};

/// OpenCV's corners (cornerSubPix, 9x9 window) on a clean frame of markers tilted 10–30°: its
/// refinement is biased at corners whose angle is not 90° (measured 0.25 px for the 4x4 ArUco and
/// 0.41 px for tag36h11 in this scene, the same at 4x4 and 8x8 samples). The renderer's own edges
/// meet within 0.025 px of the truth (`rendered_edges_meet_at_the_true_corners`); this bound pins
/// the corner order and the pixel-centre convention (either mistake costs ≥ 0.5 px).
const DETECTED_CORNER_TOLERANCE_PX: f64 = 0.5;
/// Face-on, OpenCV's corners lie 0.15–0.27 px inside the true square (the inward pull of
/// cornerSubPix at an L-corner, nearly symmetric here: measured centroid offset 0.04 px), so
/// their centroid must match the truth's far below the 0.5 px a convention error would cost.
const FACE_ON_CENTROID_TOLERANCE_PX: f64 = 0.08;
/// Our projection and cv::projectPoints compute the same polynomial in the same order.
const PROJECTION_TOLERANCE_PX: f64 = 1e-9;

fn mat(image: &GrayImage) -> Mat {
    Mat::new_rows_cols_with_data(image.height as i32, image.width as i32, &image.data)
        .unwrap()
        .try_clone()
        .unwrap()
}

/// Detected markers of `family`: (id, corners).
fn detect(image: &GrayImage, family: surgnav_config::MarkerFamily) -> Vec<(i32, [[f64; 2]; 4])> {
    let dictionary =
        opencv::aruco::get_predefined_dictionary_i32(opencv_dictionary(family).unwrap()).unwrap();
    let mut params = opencv::aruco::DetectorParameters::create().unwrap();
    params.set_corner_refinement_method(opencv::aruco::CORNER_REFINE_SUBPIX);
    params.set_corner_refinement_win_size(4);
    params.set_corner_refinement_min_accuracy(0.001);
    params.set_corner_refinement_max_iterations(100);
    let mut corners: Vector<Vector<Point2f>> = Vector::new();
    let mut ids: Vector<i32> = Vector::new();
    let mut rejected: Vector<Vector<Point2f>> = Vector::new();
    opencv::aruco::detect_markers(
        &mat(image),
        &dictionary,
        &mut corners,
        &mut ids,
        &params,
        &mut rejected,
    )
    .unwrap();
    ids.iter()
        .zip(corners.iter())
        .map(|(id, c)| {
            let c: Vec<Point2f> = c.to_vec();
            (
                id,
                std::array::from_fn(|i| [f64::from(c[i].x), f64::from(c[i].y)]),
            )
        })
        .collect()
}

/// OpenCV 4.6 draws its `DICT_APRILTAG_*` markers rotated by half a turn from the AprilTag 3
/// library (`apriltag_to_image`, the official tag images), and its detector reports their corners
/// in that rotation. The ground truth follows the printed (official) tag, so OpenCV's corner `i`
/// of an AprilTag is the truth's corner `i + 2`.
fn opencv_corner_shift(family: surgnav_config::MarkerFamily) -> usize {
    use surgnav_config::MarkerFamily::*;
    match family {
        AprilTag16h5 | AprilTag25h9 | AprilTag36h11 => 2,
        Aruco { .. } | ArucoOriginal | Custom(_) => 0,
    }
}

/// Largest distance between OpenCV's corners and the truth's, in OpenCV's order.
fn corner_error(
    family: surgnav_config::MarkerFamily,
    detected: &[[f64; 2]; 4],
    truth: &[[f64; 2]; 4],
) -> f64 {
    let shift = opencv_corner_shift(family);
    (0..4)
        .map(|i| {
            let (d, t) = (detected[i], truth[(i + shift) % 4]);
            (d[0] - t[0]).hypot(d[1] - t[1])
        })
        .fold(0.0, f64::max)
}

fn truth_of<'a>(truth: &'a surgnav_sim::FrameTruth, name: &str) -> &'a MarkerTruth {
    &truth
        .bodies
        .iter()
        .find(|b| b.name == name)
        .unwrap()
        .markers[0]
}

#[test]
fn opencv_finds_the_rendered_markers_at_the_true_corners() {
    let families = [
        (
            "aruco",
            surgnav_config::MarkerFamily::Aruco { bits: 4, count: 50 },
            3,
        ),
        ("apriltag", surgnav_config::MarkerFamily::AprilTag36h11, 17),
        ("aruco", surgnav_config::MarkerFamily::ArucoOriginal, 100),
        ("apriltag", surgnav_config::MarkerFamily::AprilTag16h5, 4),
        (
            "aruco",
            surgnav_config::MarkerFamily::Aruco {
                bits: 6,
                count: 250,
            },
            201,
        ),
        ("apriltag", surgnav_config::MarkerFamily::AprilTag25h9, 30),
    ];
    let mut worst: f64 = 0.0;
    for pair in families.chunks(2) {
        let mut scene = two_marker_scene();
        for (body, &(_, family, id)) in scene.bodies.iter_mut().zip(pair) {
            body.markers[0].family = family;
            body.markers[0].id = id;
        }
        let frame = simulator(scene, clean_settings(1)).frame(0);
        for &(name, family, id) in pair {
            let truth = truth_of(&frame.truth, name);
            assert!(truth.fully_visible());
            let found = detect(&frame.image, family);
            let (_, corners) = found
                .iter()
                .find(|(i, _)| *i == id as i32)
                .unwrap_or_else(|| panic!("{family:?} {id}: OpenCV found {found:?}"));
            let err = corner_error(family, corners, &truth.corners_px);
            eprintln!("{family:?} id {id}: largest corner error {err:.3} px");
            assert!(
                err < DETECTED_CORNER_TOLERANCE_PX,
                "{family:?} {id}: {corners:?} vs {:?}",
                truth.corners_px
            );
            worst = worst.max(err);
        }
    }
    eprintln!("worst detected-corner error: {worst:.3} px");
}

#[test]
fn opencv_agrees_on_the_centre_of_face_on_markers() {
    let mut scene = two_marker_scene();
    scene.bodies[0].motion =
        surgnav_sim::motion::Motion::Static(pose([-80.0, 3.3, 400.0], [180.0, 0.0, 11.0]));
    scene.bodies[1].motion =
        surgnav_sim::motion::Motion::Static(pose([80.7, -5.2, 400.0], [180.0, 0.0, -7.0]));
    let frame = simulator(scene, clean_settings(1)).frame(0);
    let centroid = |c: &[[f64; 2]; 4]| {
        [
            c.iter().map(|p| p[0]).sum::<f64>() / 4.0,
            c.iter().map(|p| p[1]).sum::<f64>() / 4.0,
        ]
    };
    for (name, family, id) in [
        (
            "aruco",
            surgnav_config::MarkerFamily::Aruco { bits: 4, count: 50 },
            3,
        ),
        ("apriltag", surgnav_config::MarkerFamily::AprilTag36h11, 17),
    ] {
        let found = detect(&frame.image, family);
        let (_, corners) = found
            .iter()
            .find(|(i, _)| *i == id)
            .unwrap_or_else(|| panic!("{found:?}"));
        let truth = truth_of(&frame.truth, name).corners_px;
        let err = corner_error(family, corners, &truth);
        assert!(err < DETECTED_CORNER_TOLERANCE_PX, "{name}: {err}");
        let (d, t) = (centroid(corners), centroid(&truth));
        let off = (d[0] - t[0]).hypot(d[1] - t[1]);
        eprintln!("face-on {name}: corners within {err:.3} px, centroid within {off:.4} px");
        assert!(
            off < FACE_ON_CENTROID_TOLERANCE_PX,
            "{name}: centroid {d:?} vs {t:?}"
        );
    }
}

#[test]
fn pinhole_projection_matches_the_hand_computation() {
    let k = Intrinsics::new(640, 480, [1000.0, 990.0], [320.0, 240.0], Distortion::None).unwrap();
    let [u, v] = project(&k, &Point3::new(10.0, -20.0, 500.0)).unwrap();
    assert_eq!(
        [u, v],
        [1000.0 * 10.0 / 500.0 + 320.0, 990.0 * -20.0 / 500.0 + 240.0]
    );
    assert_eq!([u, v], [340.0, 200.4]);
    assert!(project(&k, &Point3::new(1.0, 1.0, -5.0)).is_none());
}

#[test]
fn distorted_projection_matches_opencv_project_points() {
    let rt = RadialTangential {
        k1: -0.21,
        k2: 0.07,
        p1: 0.0011,
        p2: -0.0009,
        k3: -0.012,
        ..RadialTangential::default()
    };
    let k = with_distortion(&small_camera(), Distortion::RadialTangential(rt)).unwrap();
    let sim = surgnav_sim::Simulator::new(two_marker_scene(), k, clean_settings(1)).unwrap();
    let truth = sim.frame_truth(0);
    let [fx, fy] = k.focal_px();
    let [cx, cy] = k.principal_point_px();
    let camera = Mat::from_slice_2d(&[[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]).unwrap();
    let dist = Mat::from_slice(&rt.to_opencv())
        .unwrap()
        .try_clone()
        .unwrap();
    for body in &sim.scene().bodies {
        let camera_from_marker = sim.true_hmd_from_camera(0).inverse()
            * body.motion.hmd_from_body(0.0)
            * body.markers[0].body_from_marker;
        let s = body.markers[0].edge_mm / 2.0;
        let object: Vector<Point3d> = [(-s, s), (s, s), (s, -s), (-s, -s)]
            .iter()
            .map(|&(x, y)| Point3d::new(x, y, 0.0))
            .collect();
        let r: Vector3<f64> = camera_from_marker.rotation.scaled_axis();
        let t = camera_from_marker.translation.vector;
        let rvec = Vec3d::from([r.x, r.y, r.z]);
        let tvec = Vec3d::from([t.x, t.y, t.z]);
        let mut image_points: Vector<Point2d> = Vector::new();
        let mut jacobian = Mat::default();
        opencv::calib3d::project_points(
            &object,
            &rvec,
            &tvec,
            &camera,
            &dist,
            &mut image_points,
            &mut jacobian,
            0.0,
        )
        .unwrap();
        let ours = truth_of(&truth, &body.name).corners_px;
        for (cv, us) in image_points.iter().zip(&ours) {
            assert!(
                (cv.x - us[0]).abs() < PROJECTION_TOLERANCE_PX,
                "{cv:?} vs {us:?}"
            );
            assert!(
                (cv.y - us[1]).abs() < PROJECTION_TOLERANCE_PX,
                "{cv:?} vs {us:?}"
            );
        }
    }
    // And the renderer draws them there: OpenCV still finds the marker corners under distortion.
    let frame = sim.frame(0);
    for (name, family, id) in [
        (
            "aruco",
            surgnav_config::MarkerFamily::Aruco { bits: 4, count: 50 },
            3,
        ),
        ("apriltag", surgnav_config::MarkerFamily::AprilTag36h11, 17),
    ] {
        let found = detect(&frame.image, family);
        let (_, corners) = found
            .iter()
            .find(|(i, _)| *i == id)
            .unwrap_or_else(|| panic!("{found:?}"));
        let err = corner_error(family, corners, &truth_of(&truth, name).corners_px);
        eprintln!("distorted {name}: largest corner error {err:.3} px");
        assert!(err < DETECTED_CORNER_TOLERANCE_PX);
    }
}

/// The AprilTag 3 detector (C library) finds the rendered tags with the ids printed, and two
/// conventions of its output are pinned here: its corners run from the printed tag's bottom-left
/// (AprilTag's corner `i` is the truth's, OpenCV-order, corner `3 − i`), and its pixel
/// coordinates put pixel centres at `i + ½` (its corners are the truth's plus (½, ½) px).
#[test]
fn apriltag3_finds_the_rendered_tags_with_their_printed_orientation() {
    /// AprilTag's pixel-centre convention, px.
    const APRILTAG_PIXEL_OFFSET: f64 = 0.5;
    /// Its corners (edge refinement on, no decimation) on this clean frame, once offset.
    const APRILTAG_CORNER_TOLERANCE_PX: f64 = 0.3;
    let mut scene = two_marker_scene();
    // The body named "aruco" carries a tag16h5 here.
    scene.bodies[0].markers[0].family = surgnav_config::MarkerFamily::AprilTag16h5;
    scene.bodies[0].markers[0].id = 4;
    let frame = simulator(scene, clean_settings(1)).frame(0);
    let mut image = apriltag::Image::zeros_with_alignment(
        frame.image.width as usize,
        frame.image.height as usize,
        96,
    )
    .unwrap();
    for y in 0..frame.image.height {
        for x in 0..frame.image.width {
            image[(x as usize, y as usize)] = frame.image.get(x, y).unwrap();
        }
    }
    for (name, family, id) in [
        ("aruco", apriltag::Family::tag_16h5(), 4),
        ("apriltag", apriltag::Family::tag_36h11(), 17),
    ] {
        let mut detector = apriltag::DetectorBuilder::new()
            .add_family_bits(family, 1)
            .build()
            .unwrap();
        detector.set_decimation(1.0);
        let found = detector.detect(&image);
        let tag = found
            .iter()
            .find(|d| d.id() == id)
            .unwrap_or_else(|| panic!("{name}: none with id {id}"));
        let truth = truth_of(&frame.truth, name).corners_px;
        let corners = tag.corners();
        let err = (0..4)
            .map(|i| {
                let (x, y) = (
                    corners[i][0] - APRILTAG_PIXEL_OFFSET,
                    corners[i][1] - APRILTAG_PIXEL_OFFSET,
                );
                (x - truth[3 - i][0]).hypot(y - truth[3 - i][1])
            })
            .fold(0.0, f64::max);
        eprintln!(
            "AprilTag 3, {name} id {id}: largest corner error {err:.3} px ({corners:?} vs {truth:?})"
        );
        assert!(err < APRILTAG_CORNER_TOLERANCE_PX, "{name}");
    }
}
