//! OpenCV's grid-board photograph (tests/data/real-photos/opencv-aruco-tutorial/gboriginal.png,
//! printed from the tutorial's own dictionary, see its README), through a configuration that
//! names that dictionary's file and lays the board out: the detector against the ids and
//! corners OpenCV's regression test asserts, plain OpenCV 4.6 on the same photo, and the
//! tracker's pose of the whole board.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests

mod common;

use std::collections::BTreeSet;
use std::path::PathBuf;

use opencv::core::{Point2f, Vector};
use opencv::prelude::*;
use surgnav_config::Application;
use surgnav_core::camera::{Distortion, Intrinsics};
use surgnav_vision::detect::opencv_custom_dictionary;
use surgnav_vision::image_calibration::decode_gray;
use surgnav_vision::{
    DetectorOptions, GrayImage, MarkerDetector, OpenCvTuning, Tracker, TrackerOptions,
};

/// Debian's OpenCV 4.6 against OpenCV 5.1's reference on these photos: corners a pixel off in
/// x and in y at most (see `real_photos_opencv.rs`).
const OPENCV_4_LIMIT_PX: f64 = 1.5;

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/data/real-photos/opencv-aruco-tutorial")
}

/// The tutorial's board: `GridBoard(5, 7, 0.04, 0.01)` of its own 35-marker dictionary, as
/// the tutorial's `create_board` sample makes it.
fn application() -> Application {
    application_with_separation(10.0)
}

fn application_with_separation(separation_mm: f64) -> Application {
    let text = r#"
schema = 1
name = "OpenCV's grid board"
coordinates = "LPS"

[[dictionaries]]
name = "tutorial"
file = "tutorial_dict.yml"

[[bodies]]
name = "board"
kind = "patient_reference"
tracking = "drop"
board = { layout = "grid", family = "tutorial", markers_x = 5, markers_y = 7, marker_mm = 40, separation_mm = 10 }
"#;
    let text = text.replace(
        "separation_mm = 10",
        &format!("separation_mm = {separation_mm}"),
    );
    surgnav_config::parse_str(&text, &dir().join("boards.toml")).unwrap()
}

fn photo(name: &str) -> GrayImage {
    decode_gray(&std::fs::read(dir().join(name)).unwrap()).unwrap()
}

/// OpenCV 5.1's markers on a photo: id → corners (TL, TR, BR, BL; pixel centres at integers).
fn reference(name: &str) -> Vec<(u32, [[f64; 2]; 4])> {
    common::baselines::opencv_reference(&dir(), name)
}

/// Exactly ids 0..=34, each corner within `tolerance_px` of OpenCV 5.1's; the largest
/// deviation.
fn check(who: &str, found: &[(u32, [[f64; 2]; 4])], tolerance_px: f64) -> f64 {
    let ids: BTreeSet<u32> = found.iter().map(|(id, _)| *id).collect();
    assert_eq!(ids, (0..35).collect::<BTreeSet<u32>>(), "{who}: ids");
    assert_eq!(found.len(), 35, "{who}: duplicates");
    let reference = reference("gboriginal.png");
    let mut worst = 0.0_f64;
    for (id, corners) in found {
        let (_, want) = reference.iter().find(|(r, _)| r == id).unwrap();
        for (got, want) in corners.iter().zip(want) {
            worst = worst.max((got[0] - want[0]).hypot(got[1] - want[1]));
        }
    }
    assert!(
        worst <= tolerance_px,
        "{who}: a corner {worst:.3} px from OpenCV's"
    );
    println!("{who}: 35 of 35 markers, 0 false, corners within {worst:.3} px of OpenCV 5.1's");
    worst
}

#[test]
fn the_grid_board_photo_gives_ids_0_to_34_from_the_lab_s_own_dictionary() {
    let app = application();
    let image = photo("gboriginal.png");
    let configured: Vec<_> = app.markers.iter().map(|m| (m.family, m.id)).collect();
    let mut detector = MarkerDetector::with_dictionaries(
        &configured,
        &app.dictionaries,
        DetectorOptions::default(),
    )
    .unwrap();
    let view = image.view();
    let found: Vec<_> = detector
        .detect(&view, view.full_rect(), 1)
        .unwrap()
        .into_iter()
        .map(|d| (d.id, d.corners_px))
        .collect();
    check("surgnav detector", &found, OPENCV_4_LIMIT_PX);

    // Plain OpenCV 4.6 with the same dictionary, the baseline.
    let dictionary = opencv_custom_dictionary(&app.dictionaries[0]).unwrap();
    let plain =
        common::baselines::opencv_aruco_with(&image, &dictionary, app.dictionaries[0].family());
    check("plain OpenCV 4.6", &plain, OPENCV_4_LIMIT_PX);

    // A predefined dictionary of the same size finds none of these markers.
    let other = [(
        surgnav_config::MarkerFamily::Aruco {
            bits: 6,
            count: 250,
        },
        0,
    )];
    let mut wrong = MarkerDetector::new(&other, DetectorOptions::default()).unwrap();
    assert!(wrong.detect(&view, view.full_rect(), 1).unwrap().is_empty());
}

/// The photo's focal length, px, as the board's own homography implies it: OpenCV's reference
/// corners of the tutorial's layout (`GridBoard(5, 7, 0.04, 0.01)`) mapped to the image, with
/// the principal point of the tutorial's camera file and square pixels, from the constraint
/// that the board's two axes are perpendicular (Zhang). The photo comes without a calibration;
/// the tutorial's camera file (fx 628) is that of its other photos and makes the board bend by
/// pixels.
fn focal_length_from_the_board(app: &Application, principal_px: [f64; 2]) -> f64 {
    let body = &app.bodies[0];
    let (mut board, mut image) = (Vector::<Point2f>::new(), Vector::<Point2f>::new());
    for (id, corners) in reference("gboriginal.png") {
        let on_body = body.markers.iter().find(|m| m.marker.id == id).unwrap();
        let h = on_body.marker.edge_mm / 2.0;
        for (k, [u, v]) in corners.iter().enumerate() {
            let corner = [[-h, h], [h, h], [h, -h], [-h, -h]][k];
            let p = on_body.body_from_marker * nalgebra::Point3::new(corner[0], corner[1], 0.0);
            board.push(Point2f::new(p.x as f32, p.y as f32));
            image.push(Point2f::new(
                (u - principal_px[0]) as f32,
                (v - principal_px[1]) as f32,
            ));
        }
    }
    let mut mask = opencv::core::Mat::default();
    let h = opencv::calib3d::find_homography(&board, &image, &mut mask, 0, 3.0).unwrap();
    let at = |r: i32, c: i32| *h.at_2d::<f64>(r, c).unwrap();
    // h1ᵀ K⁻ᵀK⁻¹ h2 = 0 with K = diag(f, f, 1).
    let f2 = -(at(0, 0) * at(0, 1) + at(1, 0) * at(1, 1)) / (at(2, 0) * at(2, 1));
    f2.sqrt()
}

#[test]
fn the_tracker_measures_the_whole_board_in_one_pose() {
    let app = application();
    let image = photo("gboriginal.png");
    let principal_px = [324.099, 260.908];
    let f = focal_length_from_the_board(&app, principal_px);
    println!("focal length from the board's homography: {f:.1} px");
    assert!((700.0..900.0).contains(&f), "{f}");
    let intrinsics = Intrinsics::new(
        image.width(),
        image.height(),
        [f, f],
        principal_px,
        Distortion::None,
    )
    .unwrap();
    let mut tracker = Tracker::new(&app, TrackerOptions::default()).unwrap();
    let result = tracker
        .process(&image.view(), &intrinsics, 0, None)
        .unwrap();
    println!(
        "left out: unrefined {:?}, inconsistent {:?}",
        result.unrefined_markers, result.inconsistent_markers
    );
    let board = result
        .bodies
        .iter()
        .find(|b| b.body == "board")
        .expect("the board is measured");
    println!(
        "board: {} markers, {} corners, reprojection RMS {:.3} px, σ {:.3} mm / {:.3}°, {:.0} mm away",
        board.quality.markers_used,
        board.quality.corners_used,
        board.quality.reprojection_rms_px,
        board.quality.position_sigma_mm,
        board.quality.rotation_sigma_deg,
        board.camera_from_body.translation.vector.norm()
    );
    // Every marker agrees with one pose of the configured layout.
    assert_eq!(board.quality.markers_used, 35, "{:?}", board.quality);
    assert!(
        board.quality.reprojection_rms_px < 1.5,
        "{:?}",
        board.quality
    );
    // A layout that is wrong leaves most markers out as inconsistent. (The print's own size is
    // not documented: with this focal length an 8 mm separation fits as well, so the photo pins
    // the layout to a couple of millimetres, not to the tutorial's figures.)
    let mut wrong = Tracker::new(
        &application_with_separation(12.0),
        TrackerOptions::default(),
    )
    .unwrap();
    let result = wrong.process(&image.view(), &intrinsics, 0, None).unwrap();
    assert!(result.inconsistent_markers.len() > 17, "{result:?}");
    // The board faces the camera: its z axis points back towards it.
    let normal = board.camera_from_body.rotation * nalgebra::Vector3::z();
    assert!(normal.z < -0.5, "board normal {normal}");
}

/// OpenCV 5.1's diamonds on `diamondmarkers.png`: ids and inner corners.
fn reference_diamonds() -> Vec<([u32; 4], [[f64; 2]; 4])> {
    let json: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir().join("reference_opencv.json")).unwrap(),
    )
    .unwrap();
    json["images"]["diamondmarkers.png"]["diamonds"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| {
            let id = |i: usize| d["ids"][i].as_u64().unwrap() as u32;
            let c = |i: usize| {
                [
                    d["corners"][i][0].as_f64().unwrap(),
                    d["corners"][i][1].as_f64().unwrap(),
                ]
            };
            ([id(0), id(1), id(2), id(3)], [c(0), c(1), c(2), c(3)])
        })
        .collect()
}

#[test]
fn the_diamond_photo_gives_its_three_diamonds_within_half_a_pixel() {
    let app = application();
    let dictionary = &app.dictionaries[0];
    let family = dictionary.family();
    let image = photo("diamondmarkers.png");
    let all: Vec<_> = (0..35).map(|id| (family, id)).collect();
    // The parameter file OpenCV's test reads with this photo (detector_params.yml); OpenCV 4.6
    // finds 10 of the 12 markers with its defaults.
    let options = DetectorOptions {
        opencv_tuning: OpenCvTuning {
            polygonal_approx_accuracy_rate: Some(0.05),
            perspective_remove_pixel_per_cell: Some(8),
            max_erroneous_bits_in_border_rate: Some(0.04),
        },
        ..DetectorOptions::default()
    };
    let mut detector =
        MarkerDetector::with_dictionaries(&all, std::slice::from_ref(dictionary), options).unwrap();
    let view = image.view();
    let markers = detector.detect(&view, view.full_rect(), 1).unwrap();
    let mut ids: Vec<u32> = markers.iter().map(|m| m.id).collect();
    ids.sort_unstable();
    // The README's multiset: three diamonds share ids 10, 11 and 12.
    assert_eq!(ids, [2, 3, 4, 10, 10, 10, 11, 11, 11, 12, 12, 12]);
    // CharucoBoard(3x3, 0.4, 0.25): squares 1.6 times the marker.
    let diamonds = surgnav_vision::diamond::detect_diamonds(
        &view,
        &markers,
        opencv_custom_dictionary(dictionary).unwrap(),
        0.4 / 0.25,
    )
    .unwrap();
    let reference = reference_diamonds();
    assert_eq!(diamonds.len(), reference.len(), "{diamonds:?}");
    let mut worst = 0.0_f64;
    for (ids, corners) in &reference {
        let found = diamonds
            .iter()
            .find(|d| d.ids == *ids)
            .unwrap_or_else(|| panic!("diamond {ids:?} not found in {diamonds:?}"));
        for (got, want) in found.corners_px.iter().zip(corners) {
            worst = worst.max((got[0] - want[0]).hypot(got[1] - want[1]));
        }
    }
    println!("3 of 3 diamonds, corners within {worst:.3} px of OpenCV 5.1's");
    assert!(worst <= 0.5, "a diamond corner {worst:.3} px from OpenCV's");
}
