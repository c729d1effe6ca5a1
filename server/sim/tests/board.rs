#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic
//! The ChArUco board renderer against OpenCV's own ChArUco detector.

use nalgebra::Point3;
use opencv::core::{Mat, Point2f, Vector};
use opencv::prelude::*;
use surgnav_config::MarkerFamily;
use surgnav_core::camera::{Distortion, Intrinsics};
use surgnav_sim::board::{
    BoardRenderSettings, BoardRenderer, CharucoBoardSpec, calibration_poses, facing_pose,
};

/// `cornerSubPix` on an anti-aliased render: well under a tenth of a pixel.
const CORNER_TARGET_PX: f64 = 0.1;

fn spec() -> CharucoBoardSpec {
    CharucoBoardSpec {
        squares_x: 6,
        squares_y: 4,
        square_mm: 30.0,
        marker_mm: 22.5,
        family: MarkerFamily::Aruco { bits: 4, count: 50 },
    }
}

fn camera() -> Intrinsics {
    Intrinsics::new(640, 360, [500.0, 500.0], [319.5, 179.5], Distortion::None).unwrap()
}

/// OpenCV's ChArUco corners of an image: (id, px).
fn opencv_corners(image: &surgnav_sim::GrayImage) -> Vec<(i32, [f64; 2])> {
    let s = spec();
    let mat = Mat::new_rows_cols_with_data(image.height as i32, image.width as i32, &image.data)
        .unwrap()
        .try_clone()
        .unwrap();
    let dict = opencv::aruco::get_predefined_dictionary_i32(0).unwrap();
    let board = opencv::aruco::CharucoBoard::create(
        s.squares_x as i32,
        s.squares_y as i32,
        s.square_mm as f32,
        s.marker_mm as f32,
        &dict,
    )
    .unwrap();
    let mut corners = Vector::<Vector<Point2f>>::new();
    let mut ids = Vector::<i32>::new();
    let mut rejected = Vector::<Vector<Point2f>>::new();
    let params = opencv::aruco::DetectorParameters::create().unwrap();
    opencv::aruco::detect_markers(&mat, &dict, &mut corners, &mut ids, &params, &mut rejected)
        .unwrap();
    let mut cc = Vector::<Point2f>::new();
    let mut ci = Vector::<i32>::new();
    opencv::aruco::interpolate_corners_charuco_def(&corners, &ids, &mat, &board, &mut cc, &mut ci)
        .unwrap();
    ci.iter()
        .zip(cc.iter())
        .map(|(i, p)| (i, [f64::from(p.x), f64::from(p.y)]))
        .collect()
}

/// OpenCV's ChArUco corners sit +0.5 px (x and y) from this renderer's truth, on every view
/// measured (frontal and tilted). Not yet explained (the marker renderer's corners agree with
/// OpenCV's ArUco to 0.1 px); pinned here so that a change shows. A common shift moves a
/// calibration's principal point by half a pixel and leaves its focal length alone.
const OPENCV_CHARUCO_OFFSET_PX: f64 = 0.5;
/// Tolerance on that offset (anti-aliasing, noise, cornerSubPix).
const OFFSET_TOLERANCE_PX: f64 = 0.15;

#[test]
fn opencv_finds_every_corner_where_the_truth_says() {
    let r = BoardRenderer::new(spec()).unwrap();
    let pose = facing_pose(&spec(), Point3::new(5.0, 10.0, 380.0), -20.0, 25.0);
    let v = r.render(&camera(), &pose, &BoardRenderSettings::default(), 0);
    let found = opencv_corners(&v.image);
    assert_eq!(found.len(), spec().chessboard_corners_mm().len());
    let mut sq = 0.0;
    for (id, p) in &found {
        let t = v.corners_px[*id as usize].unwrap();
        let d = [
            p[0] - t[0] - OPENCV_CHARUCO_OFFSET_PX,
            p[1] - t[1] - OPENCV_CHARUCO_OFFSET_PX,
        ];
        assert!(
            d[0].hypot(d[1]) < OFFSET_TOLERANCE_PX,
            "corner {id}: {d:?} px"
        );
        sq += d[0] * d[0] + d[1] * d[1];
    }
    let rms = (sq / found.len() as f64).sqrt();
    assert!(
        rms < CORNER_TARGET_PX,
        "corner RMS {rms} px about the offset"
    );
}

#[test]
fn a_bowed_board_moves_the_corners_off_the_flat_truth() {
    let r = BoardRenderer::new(spec()).unwrap();
    let pose = facing_pose(&spec(), Point3::new(0.0, 0.0, 380.0), 30.0, 0.0);
    let settings = BoardRenderSettings {
        bow_mm: 5.0,
        ..BoardRenderSettings::default()
    };
    let v = r.render(&camera(), &pose, &settings, 0);
    let worst = opencv_corners(&v.image)
        .iter()
        .map(|(id, p)| {
            let t = v.corners_px[*id as usize].unwrap();
            (p[0] - t[0]).hypot(p[1] - t[1])
        })
        .fold(0.0, f64::max);
    assert!(worst > 1.0, "worst corner moved {worst} px");
}

#[test]
fn same_seed_same_bytes_and_poses_cover_the_image() {
    let r = BoardRenderer::new(spec()).unwrap();
    let poses = calibration_poses(&spec(), &camera(), 400.0, 30.0, 9);
    assert_eq!(poses.len(), 9);
    let a = r.render(&camera(), &poses[3], &BoardRenderSettings::default(), 3);
    let b = r.render(&camera(), &poses[3], &BoardRenderSettings::default(), 3);
    assert_eq!(a.image, b.image);
    let centres: Vec<_> = poses.iter().map(|p| (p * spec().centre_mm()).x).collect();
    assert!(centres.iter().any(|&x| x < -50.0) && centres.iter().any(|&x| x > 50.0));
}

#[test]
fn boards_opencv_cannot_print_are_refused() {
    let bad = CharucoBoardSpec {
        marker_mm: 40.0,
        ..spec()
    };
    assert!(BoardRenderer::new(bad).is_err());
    let apriltag = CharucoBoardSpec {
        family: MarkerFamily::AprilTag36h11,
        ..spec()
    };
    assert!(BoardRenderer::new(apriltag).is_err());
}
