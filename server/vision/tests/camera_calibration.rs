#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic
//! Headset camera calibration on ChArUco boards rendered by `surgnav-sim` (exact ground truth).

use nalgebra::Point3;
use surgnav_config::MarkerFamily;
use surgnav_core::camera::{Distortion, Intrinsics, RadialTangential};
use surgnav_sim::board::{
    BoardRenderSettings, BoardRenderer, BoardView, CharucoBoardSpec, calibration_poses, facing_pose,
};
use surgnav_vision::GrayImageView;
use surgnav_vision::camera_calibration::{
    CameraCalibrationError, CharucoBoardConfig, CharucoDetector, CollectorConfig, Tilt,
    ViewCollector,
};

/// Target for the estimated intrinsics: focal length within 0.3 % of the truth.
const FOCAL_TARGET: f64 = 0.003;
/// Principal point: about 3σ of OpenCV's own standard deviation (≈1.4 px) with 15 views at
/// 640x360 (plus the half-pixel ChArUco offset).
const PRINCIPAL_POINT_TARGET_PX: f64 = 4.0;
/// ChArUco corners from `cornerSubPix` on an anti-aliased, lightly noisy render.
const CORNER_TARGET_PX: f64 = 0.15;

const ARUCO_4X4_50: MarkerFamily = MarkerFamily::Aruco { bits: 4, count: 50 };

fn spec() -> CharucoBoardSpec {
    CharucoBoardSpec {
        squares_x: 7,
        squares_y: 5,
        square_mm: 30.0,
        marker_mm: 22.5,
        family: ARUCO_4X4_50,
    }
}

fn config_of(s: &CharucoBoardSpec) -> CharucoBoardConfig {
    CharucoBoardConfig {
        squares_x: s.squares_x,
        squares_y: s.squares_y,
        square_mm: s.square_mm,
        marker_mm: s.marker_mm,
        family: s.family,
    }
}

/// A small headset-like camera with mild barrel distortion (the truth).
fn true_camera() -> Intrinsics {
    Intrinsics::new(
        640,
        360,
        [505.0, 505.0],
        [322.0, 177.5],
        Distortion::RadialTangential(RadialTangential {
            k1: -0.06,
            k2: 0.02,
            ..RadialTangential::default()
        }),
    )
    .unwrap()
}

/// What the headset reports: 1.5 % focal, 5 px principal point, no distortion.
fn reported_camera() -> Intrinsics {
    Intrinsics::new(
        640,
        360,
        [512.575, 512.575],
        [327.0, 182.5],
        Distortion::None,
    )
    .unwrap()
}

fn render(
    renderer: &BoardRenderer,
    pose: &nalgebra::Isometry3<f64>,
    bow_mm: f64,
    i: usize,
) -> BoardView {
    renderer.render(
        &true_camera(),
        pose,
        &BoardRenderSettings {
            supersample: 3,
            noise_sigma: 1.0,
            bow_mm,
            seed: 4,
        },
        i,
    )
}

fn view_of(v: &BoardView) -> GrayImageView<'_> {
    GrayImageView::new(
        v.image.width,
        v.image.height,
        v.image.width as usize,
        &v.image.data,
    )
    .unwrap()
}

fn collect(
    spec: CharucoBoardSpec,
    bow_mm: f64,
    count: usize,
) -> (ViewCollector, Vec<CameraCalibrationError>) {
    let renderer = BoardRenderer::new(spec).unwrap();
    let detector = CharucoDetector::new(config_of(&spec)).unwrap();
    let mut collector = ViewCollector::new(
        config_of(&spec),
        reported_camera(),
        CollectorConfig::default(),
    );
    let mut refusals = Vec::new();
    for (i, pose) in calibration_poses(&spec, &true_camera(), 420.0, 30.0, count)
        .iter()
        .enumerate()
    {
        let v = render(&renderer, pose, bow_mm, i);
        match detector
            .detect(&view_of(&v))
            .and_then(|d| collector.offer(d))
        {
            Ok(_) => {}
            Err(e) => refusals.push(e),
        }
    }
    (collector, refusals)
}

#[test]
fn detected_corners_match_the_rendered_truth() {
    let renderer = BoardRenderer::new(spec()).unwrap();
    let detector = CharucoDetector::new(config_of(&spec())).unwrap();
    let pose = facing_pose(&spec(), Point3::new(10.0, -5.0, 400.0), 20.0, -15.0);
    let v = render(&renderer, &pose, 0.0, 0);
    let d = detector.detect(&view_of(&v)).unwrap();
    assert!(d.corner_ids.len() >= 20, "{} corners", d.corner_ids.len());
    let mut sq = 0.0;
    for (id, p) in d.corner_ids.iter().zip(&d.corners_px) {
        let t = v.corners_px[*id as usize].unwrap();
        // OpenCV 4's +0.5 px ChArUco offset is removed by the detector (surgnav-sim's board
        // tests pin it for raw OpenCV): corners and truth share the pixel-centre convention.
        sq += (p[0] - t[0]).powi(2) + (p[1] - t[1]).powi(2);
    }
    let rms = (sq / d.corner_ids.len() as f64).sqrt();
    assert!(rms < CORNER_TARGET_PX, "corner RMS {rms} px");
}

#[test]
fn calibration_recovers_the_true_intrinsics_and_the_reported_error() {
    let (collector, refusals) = collect(spec(), 0.0, 18);
    assert!(
        collector.guidance().ready,
        "{:?} {refusals:?}",
        collector.guidance()
    );
    let c = collector.calibrate().unwrap();
    let truth = true_camera();
    for axis in 0..2 {
        let f = c.intrinsics.focal_px()[axis];
        assert!(
            (f / truth.focal_px()[axis] - 1.0).abs() < FOCAL_TARGET,
            "{c:?}"
        );
        let p = c.intrinsics.principal_point_px()[axis];
        assert!(
            (p - truth.principal_point_px()[axis]).abs() < PRINCIPAL_POINT_TARGET_PX,
            "{c:?}"
        );
        assert!(
            (c.reported_focal_error_pct[axis] - 1.5).abs() < 0.3,
            "{c:?}"
        );
        assert!(
            (c.reported_principal_point_error_px[axis] - 5.0).abs() < PRINCIPAL_POINT_TARGET_PX,
            "{c:?}"
        );
    }
    assert!(c.reprojection_rms_px < 0.2, "{c:?}");
}

#[test]
fn guidance_lists_missing_tilts_and_calibration_refuses_without_them() {
    let s = spec();
    let renderer = BoardRenderer::new(s).unwrap();
    let detector = CharucoDetector::new(config_of(&s)).unwrap();
    let mut collector =
        ViewCollector::new(config_of(&s), reported_camera(), CollectorConfig::default());
    // Frontal views only, all over the image.
    let k = true_camera();
    for (i, (x, y)) in [
        (-120.0, -60.0),
        (0.0, -60.0),
        (120.0, -60.0),
        (-120.0, 60.0),
        (0.0, 60.0),
        (120.0, 60.0),
    ]
    .iter()
    .enumerate()
    {
        let pose = facing_pose(&s, Point3::new(*x, *y, 420.0), 0.0, 0.0);
        let v = renderer.render(&k, &pose, &BoardRenderSettings::default(), i);
        let _ = detector
            .detect(&view_of(&v))
            .and_then(|d| collector.offer(d));
    }
    let g = collector.guidance();
    assert!(!g.ready);
    for t in [Tilt::Left, Tilt::Right, Tilt::Up, Tilt::Down] {
        assert!(g.missing_tilts.contains(&t), "{g:?}");
    }
    let err = collector.calibrate().unwrap_err();
    assert!(
        matches!(err, CameraCalibrationError::TooFewViews { .. }),
        "{err}"
    );
}

#[test]
fn a_repeated_view_is_refused_as_too_similar() {
    let renderer = BoardRenderer::new(spec()).unwrap();
    let detector = CharucoDetector::new(config_of(&spec())).unwrap();
    let mut collector = ViewCollector::new(
        config_of(&spec()),
        reported_camera(),
        CollectorConfig::default(),
    );
    let pose = facing_pose(&spec(), Point3::new(0.0, 0.0, 420.0), 10.0, 0.0);
    let v = render(&renderer, &pose, 0.0, 0);
    let d = detector.detect(&view_of(&v)).unwrap();
    collector.offer(d.clone()).unwrap();
    let err = collector.offer(d).unwrap_err();
    assert!(
        matches!(
            err,
            CameraCalibrationError::TooSimilar { similar_to: 0, .. }
        ),
        "{err}"
    );
    assert_eq!(collector.len(), 1);
}

#[test]
fn a_frame_without_the_board_or_with_another_board_is_refused() {
    let detector = CharucoDetector::new(config_of(&spec())).unwrap();
    let blank = vec![128u8; 640 * 360];
    let err = detector
        .detect(&GrayImageView::new(640, 360, 640, &blank).unwrap())
        .unwrap_err();
    assert!(
        matches!(err, CameraCalibrationError::NoBoard { .. }),
        "{err}"
    );
    // A bigger board of the same dictionary: its markers beyond the configured ids give it away.
    let other = CharucoBoardSpec {
        squares_x: 9,
        squares_y: 7,
        square_mm: 24.0,
        marker_mm: 18.0,
        ..spec()
    };
    let renderer = BoardRenderer::new(other).unwrap();
    let pose = facing_pose(&other, Point3::new(0.0, 0.0, 420.0), 0.0, 0.0);
    let v = render(&renderer, &pose, 0.0, 0);
    let err = detector.detect(&view_of(&v)).unwrap_err();
    assert!(
        matches!(err, CameraCalibrationError::WrongBoard { .. }),
        "{err}"
    );
}

#[test]
fn a_bowed_board_is_refused_for_its_reprojection_error() {
    let (collector, _) = collect(spec(), 4.0, 18);
    let err = collector.calibrate().unwrap_err();
    assert!(
        matches!(err, CameraCalibrationError::HighReprojection { .. }),
        "{err}"
    );
}
