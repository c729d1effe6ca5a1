//! Camera calibration from real photographs (tests/data/real-photos, see its README) against
//! OpenCV's published calibrations of the same photos.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests

use std::path::PathBuf;

use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};
use opencv::core::{FileStorage, FileStorage_READ, Mat};
use opencv::prelude::*;
use surgnav_core::camera::{Distortion, Intrinsics, RadialTangential};
use surgnav_vision::camera_calibration::CameraCalibrationError;
use surgnav_vision::image_calibration::{
    CalibrationTarget, CalibrationWarning, ImageCalibrationOptions, LensModel, NamedDetection,
    TargetDetector, TargetView, calibrate_images, decode_gray,
};

fn data(folder: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/data/real-photos")
        .join(folder)
}

const LEFT: [&str; 13] = [
    "left01", "left02", "left03", "left04", "left05", "left06", "left07", "left08", "left09",
    "left11", "left12", "left13", "left14",
];

/// The published chessboard calibration's fx = fy (left_intrinsics.yml).
const PUBLISHED_CHESSBOARD_F_PX: f64 = 535.915_733_961_632;
const PUBLISHED_CHESSBOARD_C_PX: [f64; 2] = [342.283_154_733_083_7, 235.570_829_097_881_7];
/// The targets: focal length within 0.5 %, principal point within 2 px, per-view
/// poses within 0.5° and 1 mm of the published ones.
const FOCAL_TOLERANCE: f64 = 0.005;
const PRINCIPAL_POINT_TOLERANCE_PX: f64 = 2.0;
const POSE_TOLERANCE_DEG: f64 = 0.5;
const POSE_TOLERANCE_MM: f64 = 1.0;
/// The shared README: OpenCV 5.1's corners are reproduced within 0.1–0.2 px by another
/// OpenCV version's detector.
const CHESSBOARD_CORNER_TOLERANCE_PX: f64 = 0.2;
/// The shared README: ChArUco corners within 0.25 px of OpenCV 5.1's (safe 0.5 px).
const CHARUCO_CORNER_TOLERANCE_PX: f64 = 0.5;

fn detect_folder(folder: &str, names: &[&str], spec: &str) -> Vec<NamedDetection> {
    let detector = TargetDetector::new(spec.parse::<CalibrationTarget>().unwrap()).unwrap();
    names
        .iter()
        .map(|name| {
            let bytes = std::fs::read(data(folder).join(format!("{name}.jpg"))).unwrap();
            let image = decode_gray(&bytes).unwrap();
            ((*name).to_owned(), detector.detect(&image.view()))
        })
        .collect()
}

fn reference_json(folder: &str, file: &str) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(data(folder).join(file)).unwrap()).unwrap()
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// The published poses (`extrinsic_parameters`: rvec, tvec in metres per view), as mm.
fn published_chessboard_poses() -> Vec<Isometry3<f64>> {
    let path = data("opencv-chessboard-left").join("left_intrinsics.yml");
    let storage = FileStorage::new(path.to_str().unwrap(), FileStorage_READ, "").unwrap();
    let m: Mat = storage.get("extrinsic_parameters").unwrap().mat().unwrap();
    (0..m.rows())
        .map(|r| {
            let v = |c: i32| *m.at_2d::<f64>(r, c).unwrap();
            Isometry3::from_parts(
                Translation3::new(v(3) * 1000.0, v(4) * 1000.0, v(5) * 1000.0),
                UnitQuaternion::from_rotation_matrix(&Rotation3::new(Vector3::new(
                    v(0),
                    v(1),
                    v(2),
                ))),
            )
        })
        .collect()
}

#[test]
fn chessboard_photos_give_every_corner_where_opencv_found_it() {
    let detections = detect_folder("opencv-chessboard-left", &LEFT, "chessboard:9x6:25");
    let reference = reference_json("opencv-chessboard-left", "reference_corners_opencv.json");
    for (name, detection) in detections {
        let view = detection.unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(view.corners_px.len(), 54, "{name}");
        let expected: Vec<[f64; 2]> = reference["images"][format!("{name}.jpg")]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| [p[0].as_f64().unwrap(), p[1].as_f64().unwrap()])
            .collect();
        // The same grid, possibly numbered from the opposite corner.
        let forward = (0..54)
            .map(|i| dist(view.corners_px[i], expected[i]))
            .fold(0.0, f64::max);
        let reversed = (0..54)
            .map(|i| dist(view.corners_px[i], expected[53 - i]))
            .fold(0.0, f64::max);
        let worst = forward.min(reversed);
        assert!(
            worst <= CHESSBOARD_CORNER_TOLERANCE_PX,
            "{name}: corners up to {worst:.3} px from OpenCV 5.1's"
        );
    }
}

#[test]
fn chessboard_photos_calibrate_to_opencvs_published_intrinsics_and_poses() {
    let detections = detect_folder("opencv-chessboard-left", &LEFT, "chessboard:9x6:25");
    // As the published calibration was made: CALIB_FIX_ASPECT_RATIO, 5 coefficients.
    let options = ImageCalibrationOptions {
        fix_aspect_ratio: true,
        ..ImageCalibrationOptions::default()
    };
    let c = calibrate_images(detections, &options).unwrap();
    assert!(c.refused.is_empty(), "{:?}", c.refused);
    let [fx, fy] = c.intrinsics.focal_px();
    let [cx, cy] = c.intrinsics.principal_point_px();
    for f in [fx, fy] {
        assert!(
            (f - PUBLISHED_CHESSBOARD_F_PX).abs() / PUBLISHED_CHESSBOARD_F_PX <= FOCAL_TOLERANCE,
            "focal {f:.2} px, published {PUBLISHED_CHESSBOARD_F_PX:.2}"
        );
    }
    assert!(
        (cx - PUBLISHED_CHESSBOARD_C_PX[0]).abs() <= PRINCIPAL_POINT_TOLERANCE_PX
            && (cy - PUBLISHED_CHESSBOARD_C_PX[1]).abs() <= PRINCIPAL_POINT_TOLERANCE_PX,
        "principal point ({cx:.2}, {cy:.2}), published {PUBLISHED_CHESSBOARD_C_PX:?}"
    );
    // Published 0.393 px; the shared README's reproduction 0.409.
    assert!((0.35..=0.45).contains(&c.rms_px), "RMS {:.3}", c.rms_px);
    // left02 is the published worst view (1.18 px against 0.16–0.38 for the others).
    let worst = c
        .views
        .iter()
        .max_by(|a, b| a.rms_px.total_cmp(&b.rms_px))
        .unwrap();
    assert_eq!(worst.name, "left02");
    assert!(worst.rms_px > 0.9, "{:.3}", worst.rms_px);
    let published = published_chessboard_poses();
    assert_eq!(published.len(), c.views.len());
    let (mut worst_deg, mut worst_mm) = (0.0_f64, 0.0_f64);
    for (view, expected) in c.views.iter().zip(&published) {
        let delta = expected.inverse() * view.camera_from_board;
        let angle_deg = delta.rotation.angle().to_degrees();
        let offset_mm =
            (view.camera_from_board.translation.vector - expected.translation.vector).norm();
        assert!(
            angle_deg <= POSE_TOLERANCE_DEG && offset_mm <= POSE_TOLERANCE_MM,
            "{}: pose {angle_deg:.3}° and {offset_mm:.3} mm from the published one",
            view.name
        );
        worst_deg = worst_deg.max(angle_deg);
        worst_mm = worst_mm.max(offset_mm);
    }
    eprintln!(
        "chessboard: fx = fy {fx:.3} px (published {PUBLISHED_CHESSBOARD_F_PX:.3}), c ({cx:.3}, {cy:.3}) px, RMS {:.4} px; poses within {worst_deg:.3} deg and {worst_mm:.3} mm of the published ones",
        c.rms_px
    );
    assert!(c.coverage.fraction >= 0.75, "{:?}", c.coverage);
    assert!(c.coverage.tilt_spread_deg > 30.0, "{:?}", c.coverage);
    assert!(
        matches!(c.warnings.as_slice(), [CalibrationWarning::OutlierView { name, .. }] if name == "left02"),
        "{:?}",
        c.warnings
    );
}

#[test]
fn charuco_photos_give_all_corners_and_calibrate_within_the_published_spread() {
    let names = ["img_00", "img_01", "img_02", "img_03"];
    let detections = detect_folder(
        "opencv-charuco-calib",
        &names,
        "charuco:5x7:40:20:DICT_6X6_250",
    );
    let reference = reference_json("opencv-charuco-calib", "reference_opencv.json");
    let mut worst_px = 0.0_f64;
    for (name, detection) in &detections {
        let view = detection.as_ref().unwrap();
        assert_eq!(view.markers_found, Some(17), "{name}");
        assert_eq!(view.corner_ids, (0..24).collect::<Vec<u32>>(), "{name}");
        for corner in reference["images"][format!("{name}.jpg")]["charuco"]
            .as_array()
            .unwrap()
        {
            let id = corner["id"].as_u64().unwrap() as usize;
            let xy = [
                corner["xy"][0].as_f64().unwrap(),
                corner["xy"][1].as_f64().unwrap(),
            ];
            let d = dist(view.corners_px[id], xy);
            worst_px = worst_px.max(d);
            assert!(
                d <= CHARUCO_CORNER_TOLERANCE_PX,
                "{name} corner {id}: {d:.3} px from OpenCV 5.1's"
            );
        }
    }
    let c = calibrate_images(detections, &ImageCalibrationOptions::default()).unwrap();
    let [fx, fy] = c.intrinsics.focal_px();
    let [cx, cy] = c.intrinsics.principal_point_px();
    // The shared README's bounds: with 4 views fx spreads 452–460 across OpenCV versions.
    assert!((445.0..=470.0).contains(&fx), "fx {fx:.2}");
    assert!((450.0..=475.0).contains(&fy), "fy {fy:.2}");
    assert!((312.0..=324.0).contains(&cx), "cx {cx:.2}");
    assert!((270.0..=284.0).contains(&cy), "cy {cy:.2}");
    assert!(c.rms_px < 0.3, "RMS {:.3}", c.rms_px);
    assert_eq!(c.views.len(), 4);
    eprintln!(
        "charuco: fx {fx:.3} fy {fy:.3} cx {cx:.3} cy {cy:.3} px, RMS {:.4} px; corners within {worst_px:.3} px of OpenCV 5.1's",
        c.rms_px
    );
    // Four views whose planes are nearly parallel: said, not hidden.
    assert!(
        c.warnings
            .iter()
            .any(|w| matches!(w, CalibrationWarning::NearlyParallelViews { .. }))
    );
    assert!(
        c.warnings
            .contains(&CalibrationWarning::FewViews { views: 4 })
    );
}

/// A view projected through a known camera: `camera_from_board` for each view.
fn projected_views(k: &Intrinsics, poses: &[Isometry3<f64>]) -> Vec<NamedDetection> {
    let board = surgnav_vision::image_calibration::ChessboardConfig {
        inner_cols: 9,
        inner_rows: 6,
        square_mm: 25.0,
    };
    poses
        .iter()
        .enumerate()
        .map(|(i, pose)| {
            let corners_mm: Vec<Vector3<f64>> = (0..54).map(|j| board.corner_mm(j)).collect();
            let corners_px = corners_mm
                .iter()
                .map(|p| {
                    let q = pose * nalgebra::Point3::from(*p);
                    let [fx, fy] = k.focal_px();
                    let [cx, cy] = k.principal_point_px();
                    let ideal = nalgebra::Vector2::new(fx * q.x / q.z + cx, fy * q.y / q.z + cy);
                    let d = surgnav_vision::lens::Lens::new(k).distort(ideal);
                    [d.x, d.y]
                })
                .collect();
            (
                format!("view{i}"),
                Ok(TargetView {
                    corner_ids: (0..54).collect(),
                    corners_mm,
                    corners_px,
                    markers_found: None,
                    image_width: k.width_px(),
                    image_height: k.height_px(),
                }),
            )
        })
        .collect()
}

fn pose(rx_deg: f64, ry_deg: f64, t_mm: [f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(t_mm[0], t_mm[1], t_mm[2]),
        UnitQuaternion::from_euler_angles(rx_deg.to_radians(), ry_deg.to_radians(), 0.0),
    )
}

fn camera() -> Intrinsics {
    Intrinsics::new(
        640,
        480,
        [600.0, 605.0],
        [321.0, 242.0],
        Distortion::RadialTangential(
            RadialTangential::from_opencv(&[-0.2, 0.05, 0.001, -0.0005, 0.0]).unwrap(),
        ),
    )
    .unwrap()
}

#[test]
fn exact_projections_calibrate_back_to_the_camera_that_made_them() {
    let k = camera();
    let poses = [
        pose(-20.0, 0.0, [-100.0, -60.0, 450.0]),
        pose(20.0, 0.0, [-100.0, -60.0, 450.0]),
        pose(0.0, -25.0, [-120.0, -70.0, 500.0]),
        pose(0.0, 25.0, [-80.0, -60.0, 420.0]),
        pose(10.0, 15.0, [-40.0, -20.0, 380.0]),
        pose(-15.0, -10.0, [-180.0, -100.0, 520.0]),
    ];
    let c = calibrate_images(
        projected_views(&k, &poses),
        &ImageCalibrationOptions::default(),
    )
    .unwrap();
    let [fx, fy] = c.intrinsics.focal_px();
    let [cx, cy] = c.intrinsics.principal_point_px();
    // Corners pass through f32 in OpenCV: a few thousandths of a pixel.
    assert!(
        (fx - 600.0).abs() < 0.05 && (fy - 605.0).abs() < 0.05,
        "{fx} {fy}"
    );
    assert!(
        (cx - 321.0).abs() < 0.05 && (cy - 242.0).abs() < 0.05,
        "{cx} {cy}"
    );
    assert!(c.rms_px < 0.01, "{}", c.rms_px);
    for (view, truth) in c.views.iter().zip(&poses) {
        let delta = truth.inverse() * view.camera_from_board;
        assert!(delta.rotation.angle().to_degrees() < 0.01, "{}", view.name);
        assert!(delta.translation.vector.norm() < 0.05, "{}", view.name);
    }
}

#[test]
fn face_on_views_only_are_refused_as_parallel() {
    let k = camera();
    let poses: Vec<Isometry3<f64>> = (0..5)
        .map(|i| pose(2.0, 0.0, [-150.0 + 20.0 * f64::from(i), -60.0, 450.0]))
        .collect();
    let error = calibrate_images(
        projected_views(&k, &poses),
        &ImageCalibrationOptions::default(),
    )
    .unwrap_err();
    assert!(
        matches!(error, CameraCalibrationError::NoTiltedView { max_tilt_deg, .. } if max_tilt_deg < 10.0)
            || matches!(error, CameraCalibrationError::OpenCv { .. }),
        "{error}"
    );
}

#[test]
fn unusable_images_are_refused_with_their_reason_and_the_rest_calibrate() {
    let mut detections = detect_folder("opencv-chessboard-left", &LEFT, "chessboard:9x6:25");
    let detector = TargetDetector::new("chessboard:9x6:25".parse().unwrap()).unwrap();
    let blank = surgnav_vision::GrayImage::new(640, 480, vec![128; 640 * 480]).unwrap();
    detections.insert(2, ("blank".to_owned(), detector.detect(&blank.view())));
    let mut small = detections[0].1.clone().unwrap();
    small.image_width = 320;
    small.image_height = 240;
    detections.push(("small".to_owned(), Ok(small)));
    detections.push((
        "garbage".to_owned(),
        decode_gray(b"not a jpeg").and_then(|i| detector.detect(&i.view())),
    ));
    let c = calibrate_images(detections, &ImageCalibrationOptions::default()).unwrap();
    assert_eq!(c.views.len(), 13);
    let refused: Vec<(&str, &CameraCalibrationError)> = c
        .refused
        .iter()
        .map(|r| (r.name.as_str(), &r.reason))
        .collect();
    assert!(matches!(
        refused.as_slice(),
        [
            ("blank", CameraCalibrationError::NoBoard { .. }),
            (
                "small",
                CameraCalibrationError::ImageSize { width: 320, .. }
            ),
            ("garbage", CameraCalibrationError::OpenCv { .. }),
        ]
    ));
}

#[test]
fn too_few_usable_views_are_refused() {
    let detections = detect_folder("opencv-chessboard-left", &LEFT[..3], "chessboard:9x6:25");
    let error = calibrate_images(detections, &ImageCalibrationOptions::default()).unwrap_err();
    assert_eq!(
        error,
        CameraCalibrationError::TooFewViews {
            have: 3,
            required: 4
        }
    );
    let _ = LensModel::Pinhole;
}
