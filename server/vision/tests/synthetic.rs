//! Detection, corner and pose accuracy, search regions and ambiguity resolution on synthetic
//! frames with exact ground truth (see `common`: OpenCV-drawn markers, anti-aliased, σ = 2 grey
//! levels of noise). Cameras are crops of the HoloLens 2 1080p camera (same focal length, a
//! smaller image around the optical axis) so the geometry is the benchmark's and tests are fast.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests

mod common;

use common::*;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use surgnav_config::MarkerFamily;
use surgnav_core::camera::Intrinsics;
use surgnav_vision::{
    Ambiguity, CornerRefinement, DetectorBackend, DetectorOptions, GrayImageView, MarkerDetector,
    RawDetection, Search, Tracker, TrackerOptions,
};

/// Target for corner RMS against ground truth, px.
const CORNER_RMS_TARGET_PX: f64 = 0.1;
/// Rotation RMS target for a single 80 mm marker at 0.5 m, degrees.
const SINGLE_MARKER_ROTATION_RMS_TARGET_DEG: f64 = 0.5;
/// Translation RMS target for a 3-marker body, mm.
const BODY_TRANSLATION_RMS_TARGET_MM: f64 = 0.3;
/// AprilTag 3's own corners (no refinement) are within this of the truth when the corner order
/// and pixel convention are right; a half-pixel convention error alone gives 0.71 px.
const APRILTAG_RAW_CORNER_TOLERANCE_PX: f64 = 0.45;
/// OpenCV's unrefined corners are integer contour points: up to √2/2 px off, plus noise.
const OPENCV_RAW_CORNER_TOLERANCE_PX: f64 = 0.8;
/// Edges are fitted as straight lines in ideal (undistorted) coordinates: measured 0.009 mm at
/// 0.5 m with ~2 px of distortion at the marker; fitting them in the distorted image instead
/// gave a 0.24 mm scale bias, which this bound catches.
const DISTORTED_TRANSLATION_TOLERANCE_MM: f64 = 0.05;
const FRAME_NS: i64 = 33_333_333;

const ARUCO: MarkerFamily = MarkerFamily::Aruco { bits: 4, count: 50 };
const TAG36: MarkerFamily = MarkerFamily::AprilTag36h11;

/// A crop of the HoloLens 2 1080p camera (64.69° over 1920 px), centred.
fn crop_camera(width: u32, height: u32) -> Intrinsics {
    let f = hololens_1080p().focal_px()[0];
    Intrinsics::new(
        width,
        height,
        [f, f],
        [
            (f64::from(width) - 1.0) / 2.0,
            (f64::from(height) - 1.0) / 2.0,
        ],
        surgnav_core::camera::Distortion::None,
    )
    .unwrap()
}

fn frame(
    intrinsics: &Intrinsics,
    markers: &[SceneMarker],
    seed: u64,
) -> (Vec<u8>, Vec<[[f64; 2]; 4]>) {
    let bg = flat_background(
        intrinsics.width_px() as i32,
        intrinsics.height_px() as i32,
        110,
    );
    render(intrinsics, &bg, markers, RenderOptions::default(), seed)
}

fn view<'a>(intrinsics: &Intrinsics, data: &'a [u8]) -> GrayImageView<'a> {
    GrayImageView::new(
        intrinsics.width_px(),
        intrinsics.height_px(),
        intrinsics.width_px() as usize,
        data,
    )
    .unwrap()
}

fn scene(family: MarkerFamily, id: u32, edge_mm: f64, pose: Isometry3<f64>) -> SceneMarker {
    SceneMarker {
        family,
        id,
        edge_mm,
        camera_from_marker: pose,
    }
}

/// Poses for corner tests: 0.4–0.7 m, tilts up to 40°, some roll, off-axis.
fn corner_test_poses() -> Vec<(f64, Isometry3<f64>)> {
    vec![
        (80.0, marker_pose(500.0, 0.0, 0.0, 0.0, 0.0, 0.0)),
        (80.0, marker_pose(500.0, 25.0, -10.0, 20.0, 10.0, -5.0)),
        (80.0, marker_pose(650.0, -35.0, 20.0, -70.0, -20.0, 10.0)),
        (50.0, marker_pose(400.0, 10.0, 35.0, 45.0, 5.0, 5.0)),
        (50.0, marker_pose(700.0, -15.0, -25.0, 150.0, 0.0, -10.0)),
    ]
}

fn corner_rms(family: MarkerFamily, refinement: CornerRefinement) -> f64 {
    corner_rms_with(family, refinement, RenderOptions::default())
}

fn corner_rms_with(
    family: MarkerFamily,
    refinement: CornerRefinement,
    render_options: RenderOptions,
) -> f64 {
    let camera = crop_camera(480, 400);
    let mut sum = 0.0;
    let mut n = 0;
    for (k, (edge, pose)) in corner_test_poses().into_iter().enumerate() {
        let body = single_marker_body("m", family, 3, edge);
        let options = TrackerOptions {
            refinement,
            ..TrackerOptions::default()
        };
        let mut tracker = Tracker::from_bodies(&[body], options).unwrap();
        let bg = flat_background(camera.width_px() as i32, camera.height_px() as i32, 110);
        let (data, truth) = render(
            &camera,
            &bg,
            &[scene(family, 3, edge, pose)],
            render_options,
            100 + k as u64,
        );
        let result = tracker
            .process(&view(&camera, &data), &camera, 0, None)
            .unwrap();
        assert_eq!(result.bodies.len(), 1, "{family} pose {k}: {result:?}");
        let corners = result.bodies[0].markers[0].corners_px;
        sum += corner_sq_error(&corners, &truth[0]);
        n += 4;
    }
    (sum / f64::from(n)).sqrt()
}

#[test]
fn edge_fit_corners_meet_the_tenth_pixel_target_and_beat_corner_subpix() {
    for family in [ARUCO, TAG36] {
        let none = corner_rms(family, CornerRefinement::None);
        let subpix = corner_rms(family, CornerRefinement::OpenCvSubPix { half_window: 5 });
        let edge = corner_rms(family, CornerRefinement::EdgeFit);
        println!(
            "{family}: corner RMS none {none:.3} px, cornerSubPix(5) {subpix:.3} px, edge fit {edge:.3} px"
        );
        assert!(
            edge <= CORNER_RMS_TARGET_PX,
            "{family}: edge fit {edge:.3} px"
        );
        assert!(
            edge <= subpix,
            "{family}: edge fit {edge:.3} px, subpix {subpix:.3} px"
        );
    }
}

#[test]
fn edge_fit_corners_stay_within_target_on_optically_blurred_frames() {
    // A Gaussian blur of σ = 1 px (a slightly soft lens or focus) on top of the anti-aliasing.
    let blurred = RenderOptions {
        blur_sigma: 1.0,
        ..RenderOptions::default()
    };
    let edge = corner_rms_with(ARUCO, CornerRefinement::EdgeFit, blurred);
    let subpix = corner_rms_with(
        ARUCO,
        CornerRefinement::OpenCvSubPix { half_window: 5 },
        blurred,
    );
    println!("blur σ = 1 px: corner RMS edge fit {edge:.3} px, cornerSubPix(5) {subpix:.3} px");
    assert!(edge <= CORNER_RMS_TARGET_PX, "{edge:.3} px");
}

#[test]
fn both_backends_report_corners_in_opencv_order_and_pixel_convention() {
    let camera = crop_camera(560, 480);
    let pose = marker_pose(450.0, 15.0, -10.0, 30.0, 0.0, 0.0);
    let (data, truth) = frame(&camera, &[scene(TAG36, 5, 80.0, pose)], 7);
    for backend in [DetectorBackend::OpenCvAruco, DetectorBackend::AprilTag3] {
        let options = DetectorOptions {
            backend_overrides: vec![(TAG36, backend)],
            ..DetectorOptions::default()
        };
        let mut detector = MarkerDetector::new(&[(TAG36, 5)], options).unwrap();
        let v = view(&camera, &data);
        let found = detector.detect(&v, v.full_rect(), 1).unwrap();
        assert_eq!(found.len(), 1, "{backend:?}: {found:?}");
        let error = max_corner_error(&found[0].corners_px, &truth[0]);
        let tolerance = match backend {
            DetectorBackend::AprilTag3 => APRILTAG_RAW_CORNER_TOLERANCE_PX,
            DetectorBackend::OpenCvAruco => OPENCV_RAW_CORNER_TOLERANCE_PX,
        };
        assert!(
            error < tolerance,
            "{backend:?}: corners {:?} truth {:?}",
            found[0].corners_px,
            truth[0]
        );
    }
}

#[test]
fn only_configured_ids_are_reported() {
    let camera = crop_camera(640, 320);
    let markers = [
        scene(
            ARUCO,
            3,
            50.0,
            marker_pose(500.0, 0.0, 0.0, 0.0, -70.0, 0.0),
        ),
        scene(ARUCO, 7, 50.0, marker_pose(500.0, 0.0, 0.0, 0.0, 70.0, 0.0)),
    ];
    let (data, truth) = frame(&camera, &markers, 3);
    let mut tracker = Tracker::from_bodies(
        &[single_marker_body("seven", ARUCO, 7, 50.0)],
        TrackerOptions::default(),
    )
    .unwrap();
    let result = tracker
        .process(&view(&camera, &data), &camera, 0, None)
        .unwrap();
    assert_eq!(result.bodies.len(), 1);
    assert_eq!(result.bodies[0].markers.len(), 1);
    assert_eq!(result.bodies[0].markers[0].id, 7);
    assert!(max_corner_error(&result.bodies[0].markers[0].corners_px, &truth[1]) < 0.3);
}

/// A sweep through face-on (tilt about y from -12° to +12°) at 0.5 m, 30 frames/s.
fn face_on_sweep(frames: usize) -> Vec<Isometry3<f64>> {
    (0..frames)
        .map(|i| {
            let s = i as f64 / (frames - 1) as f64;
            marker_pose(
                500.0,
                3.0 * (s * 6.0).sin(),
                -12.0 + 24.0 * s,
                10.0,
                5.0,
                -5.0,
            )
        })
        .collect()
}

#[test]
fn single_80mm_marker_at_half_metre_meets_rotation_target_through_face_on_views() {
    let camera = crop_camera(400, 400);
    let mut tracker = Tracker::from_bodies(
        &[single_marker_body("m", ARUCO, 1, 80.0)],
        TrackerOptions::default(),
    )
    .unwrap();
    let baseline = Baseline::new(&[ARUCO]);
    let (mut sq, mut sq_base, mut n) = (0.0, 0.0, 0);
    let mut worst: f64 = 0.0;
    let mut worst_base: f64 = 0.0;
    for (i, pose) in face_on_sweep(24).into_iter().enumerate() {
        let (data, _) = frame(&camera, &[scene(ARUCO, 1, 80.0, pose)], 1000 + i as u64);
        let result = tracker
            .process(&view(&camera, &data), &camera, i as i64 * FRAME_NS, None)
            .unwrap();
        assert_eq!(result.bodies.len(), 1, "frame {i}");
        let (rot, _) = pose_error(&result.bodies[0].camera_from_body, &pose);
        let b = baseline.frame(&data, 400, 400, &camera, &|_, id| (id == 1).then_some(80.0));
        let (rot_base, _) = pose_error(&b[0].camera_from_marker.unwrap(), &pose);
        sq += rot * rot;
        sq_base += rot_base * rot_base;
        worst = worst.max(rot);
        worst_base = worst_base.max(rot_base);
        n += 1;
    }
    let rms = (sq / f64::from(n)).sqrt();
    let rms_base = (sq_base / f64::from(n)).sqrt();
    println!(
        "single 80 mm at 0.5 m through face-on: rotation RMS {rms:.3}° (worst {worst:.3}°); baseline {rms_base:.3}° (worst {worst_base:.3}°)"
    );
    assert!(rms <= SINGLE_MARKER_ROTATION_RMS_TARGET_DEG, "{rms:.3}°");
}

#[test]
fn three_marker_body_meets_translation_target() {
    let camera = crop_camera(960, 800);
    let markers = three_marker_body();
    let mut tracker =
        Tracker::from_bodies(&[body("ref", &markers)], TrackerOptions::default()).unwrap();
    let (mut sq_t, mut sq_r, mut n) = (0.0, 0.0, 0);
    for i in 0..12 {
        let s = f64::from(i) / 11.0;
        let camera_from_body = marker_pose(
            450.0 + 200.0 * s,
            10.0 * (s * 4.0).sin(),
            -20.0 + 40.0 * s,
            5.0,
            0.0,
            15.0,
        );
        let scene_markers: Vec<_> = markers
            .iter()
            .map(|(f, id, e, body_from_marker)| {
                scene(*f, *id, *e, camera_from_body * body_from_marker)
            })
            .collect();
        let (data, _) = frame(&camera, &scene_markers, 2000 + i as u64);
        let result = tracker
            .process(
                &view(&camera, &data),
                &camera,
                i64::from(i) * FRAME_NS,
                None,
            )
            .unwrap();
        assert_eq!(result.bodies.len(), 1, "frame {i}: {result:?}");
        assert_eq!(result.bodies[0].quality.markers_used, 3);
        let (r, t) = pose_error(&result.bodies[0].camera_from_body, &camera_from_body);
        sq_t += t * t;
        sq_r += r * r;
        n += 1;
    }
    let t_rms = (sq_t / f64::from(n)).sqrt();
    let r_rms = (sq_r / f64::from(n)).sqrt();
    println!(
        "3-marker body at 0.45-0.65 m: translation RMS {t_rms:.3} mm, rotation RMS {r_rms:.3}°"
    );
    assert!(t_rms <= BODY_TRANSLATION_RMS_TARGET_MM, "{t_rms:.3} mm");
}

#[test]
fn regions_follow_a_tracked_marker_and_full_search_runs_at_the_interval() {
    let camera = crop_camera(640, 400);
    let options = TrackerOptions {
        full_search_interval_frames: 4,
        ..TrackerOptions::default()
    };
    let mut tracker =
        Tracker::from_bodies(&[single_marker_body("m", ARUCO, 2, 50.0)], options).unwrap();
    let mut kinds = Vec::new();
    for i in 0..9 {
        let pose = marker_pose(500.0, 10.0, 5.0, 0.0, -60.0 + 12.0 * f64::from(i), 0.0);
        let (data, _) = frame(&camera, &[scene(ARUCO, 2, 50.0, pose)], i as u64);
        let result = tracker
            .process(
                &view(&camera, &data),
                &camera,
                i64::from(i) * FRAME_NS,
                None,
            )
            .unwrap();
        assert_eq!(result.bodies.len(), 1, "frame {i}");
        kinds.push(match result.search {
            Search::FullFrame => 'F',
            Search::Regions(_) => 'R',
            Search::RegionsThenFullFrame(_) => 'X',
            Search::RegionsAndFullFrameFor { .. } => 'M',
        });
    }
    assert_eq!(kinds.iter().collect::<String>(), "FRRRFRRRF");
}

#[test]
fn a_body_lost_by_its_region_is_found_by_a_full_search_in_the_same_frame() {
    let camera = crop_camera(640, 400);
    let mut tracker = Tracker::from_bodies(
        &[single_marker_body("m", ARUCO, 2, 50.0)],
        TrackerOptions::default(),
    )
    .unwrap();
    // The marker (152 px) jumps 300 px, out of its search region (margin 91 px).
    let left = marker_pose(500.0, 0.0, 0.0, 0.0, -50.0, 0.0);
    let right = marker_pose(500.0, 0.0, 0.0, 0.0, 50.0, 0.0);
    let (a, _) = frame(&camera, &[scene(ARUCO, 2, 50.0, left)], 1);
    let (b, _) = frame(&camera, &[scene(ARUCO, 2, 50.0, right)], 2);
    tracker
        .process(&view(&camera, &a), &camera, 0, None)
        .unwrap();
    let result = tracker
        .process(&view(&camera, &b), &camera, FRAME_NS, None)
        .unwrap();
    assert!(
        matches!(result.search, Search::RegionsThenFullFrame(_)),
        "{:?}",
        result.search
    );
    let (_, t) = pose_error(&result.bodies[0].camera_from_body, &right);
    assert!(t < 2.0, "{t} mm");
}

#[test]
fn a_configured_body_that_is_missing_is_searched_for_in_full_every_interval_and_found_when_it_appears()
 {
    let camera = crop_camera(480, 320);
    let bodies = [
        single_marker_body("seen", ARUCO, 2, 50.0),
        single_marker_body("absent", ARUCO, 4, 50.0),
    ];
    let pose = marker_pose(500.0, -60.0, 0.0, 0.0, 0.0, 0.0);
    let later = marker_pose(500.0, 60.0, 0.0, 0.0, 0.0, 0.0);
    // With no interval every frame is a full search.
    let mut every = Tracker::from_bodies(
        &bodies,
        TrackerOptions {
            missing_body_search_interval_ms: 0.0,
            ..TrackerOptions::default()
        },
    )
    .unwrap();
    let mut tracker = Tracker::from_bodies(&bodies, TrackerOptions::default()).unwrap();
    let interval_ms = TrackerOptions::default().missing_body_search_interval_ms;
    let mut full_frames = Vec::new();
    let mut found_at = None;
    // The second body comes into view at frame 7 (233 ms).
    for i in 0..12u64 {
        let mut markers = vec![scene(ARUCO, 2, 50.0, pose)];
        if i >= 7 {
            markers.push(scene(ARUCO, 4, 50.0, later));
        }
        let (data, _) = frame(&camera, &markers, i);
        let t = i as i64 * FRAME_NS;
        let all = every
            .process(&view(&camera, &data), &camera, t, None)
            .unwrap();
        assert_eq!(all.search, Search::FullFrame, "frame {i}");
        let result = tracker
            .process(&view(&camera, &data), &camera, t, None)
            .unwrap();
        if result.search == Search::FullFrame {
            full_frames.push(i);
        }
        if found_at.is_none() && result.bodies.iter().any(|b| b.body == "absent") {
            found_at = Some(i);
        }
        if i < 7 {
            assert_eq!(result.missing, vec!["absent".to_owned()], "frame {i}");
        }
    }
    // 150 ms at 33.3 ms a frame: frames 0 and 5 search in full, those between their regions.
    assert_eq!(full_frames[..2], [0, 5], "interval {interval_ms} ms");
    let found_at = found_at.expect("the body that came into view was never found");
    let delay_ms = (found_at - 7) as f64 * FRAME_NS as f64 / 1e6;
    assert!(
        delay_ms <= interval_ms,
        "found {delay_ms} ms after it appeared"
    );
}

#[test]
fn a_missing_body_is_searched_for_with_its_own_family_while_the_seen_one_keeps_its_region() {
    let camera = crop_camera(640, 320);
    let bodies = [
        single_marker_body("aruco", ARUCO, 2, 50.0),
        single_marker_body("tag", TAG36, 17, 50.0),
    ];
    let aruco_pose = marker_pose(500.0, 0.0, 0.0, 0.0, -55.0, 0.0);
    let tag_pose = marker_pose(500.0, 0.0, 0.0, 0.0, 55.0, 0.0);
    let mut tracker = Tracker::from_bodies(&bodies, TrackerOptions::default()).unwrap();
    let mut searches = Vec::new();
    let mut tag_found_at = None;
    // The tag comes into view at frame 7.
    for i in 0..12u64 {
        let mut markers = vec![scene(ARUCO, 2, 50.0, aruco_pose)];
        if i >= 7 {
            markers.push(scene(TAG36, 17, 50.0, tag_pose));
        }
        let (data, _) = frame(&camera, &markers, 300 + i);
        let result = tracker
            .process(&view(&camera, &data), &camera, i as i64 * FRAME_NS, None)
            .unwrap();
        assert!(
            result.bodies.iter().any(|b| b.body == "aruco"),
            "frame {i}: the seen body was lost ({:?})",
            result.search
        );
        if tag_found_at.is_none() && result.bodies.iter().any(|b| b.body == "tag") {
            tag_found_at = Some(i);
        }
        searches.push(result.search);
    }
    // Frame 0 searches everything; frame 5 (150 ms later) the whole frame for AprilTags only,
    // and the ArUco body where it is predicted.
    assert_eq!(searches[0], Search::FullFrame);
    match &searches[5] {
        Search::RegionsAndFullFrameFor { regions, families } => {
            assert_eq!(families, &vec![TAG36]);
            assert_eq!(regions.len(), 1, "{regions:?}");
        }
        other => panic!("frame 5: {other:?}"),
    }
    assert!(
        searches[1..5]
            .iter()
            .all(|s| matches!(s, Search::Regions(_))),
        "{searches:?}"
    );
    let found = tag_found_at.expect("the tag that came into view was never found");
    assert!(found <= 7 + 5, "found at frame {found}");
}

#[test]
fn a_detector_limited_to_some_families_reports_only_those() {
    let camera = crop_camera(640, 320);
    let markers = [
        scene(
            ARUCO,
            2,
            50.0,
            marker_pose(500.0, 0.0, 0.0, 0.0, -55.0, 0.0),
        ),
        scene(
            TAG36,
            17,
            50.0,
            marker_pose(500.0, 0.0, 0.0, 0.0, 55.0, 0.0),
        ),
    ];
    let (data, _) = frame(&camera, &markers, 77);
    let image = view(&camera, &data);
    let mut detector =
        MarkerDetector::new(&[(ARUCO, 2), (TAG36, 17)], DetectorOptions::default()).unwrap();
    let families = |d: &[RawDetection]| d.iter().map(|d| d.family).collect::<Vec<_>>();
    let all = detector.detect(&image, image.full_rect(), 1).unwrap();
    assert_eq!(all.len(), 2, "{all:?}");
    let aruco = detector
        .detect_families(&image, image.full_rect(), 1, Some(&[ARUCO]))
        .unwrap();
    assert_eq!(families(&aruco), vec![ARUCO]);
    let tags = detector
        .detect_families(&image, image.full_rect(), 1, Some(&[TAG36]))
        .unwrap();
    assert_eq!(families(&tags), vec![TAG36]);
    // DICT_4X4_1000 shares DICT_4X4_50's codes, so it finds the same marker.
    let same_codes = detector
        .detect_families(
            &image,
            image.full_rect(),
            1,
            Some(&[MarkerFamily::Aruco {
                bits: 4,
                count: 1000,
            }]),
        )
        .unwrap();
    assert_eq!(families(&same_codes), vec![ARUCO]);
}

#[test]
fn head_motion_from_hmd_from_camera_predicts_the_region_and_gives_hmd_from_body() {
    let camera = crop_camera(960, 400);
    let mut tracker = Tracker::from_bodies(
        &[single_marker_body("m", ARUCO, 2, 50.0)],
        TrackerOptions::default(),
    )
    .unwrap();
    let hmd_from_body = marker_pose(500.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for i in 0..3 {
        // The head turns 5° a frame about its vertical axis (the marker moves ~130 px, beyond
        // the region margin); the body stays put in the world.
        let hmd_from_camera = Isometry3::rotation(Vector3::y() * (5.0 * f64::from(i)).to_radians());
        let camera_from_body = hmd_from_camera.inverse() * hmd_from_body;
        let (data, _) = frame(
            &camera,
            &[scene(ARUCO, 2, 50.0, camera_from_body)],
            50 + i as u64,
        );
        let result = tracker
            .process(
                &view(&camera, &data),
                &camera,
                i64::from(i) * FRAME_NS,
                Some(&hmd_from_camera),
            )
            .unwrap();
        if i > 0 {
            assert!(
                matches!(result.search, Search::Regions(_)),
                "frame {i}: {:?}",
                result.search
            );
        }
        let (r, t) = pose_error(
            result.bodies[0].hmd_from_body.as_ref().unwrap(),
            &hmd_from_body,
        );
        assert!(r < 1.0 && t < 1.0, "frame {i}: {r}° {t} mm");
    }
}

#[test]
fn reported_uncertainty_matches_the_scatter_of_repeated_measurements() {
    // A 3-marker body: 24 residuals for 6 parameters, so the measured corner noise is a fair
    // estimate (a single marker leaves 2 degrees of freedom; there the floor decides).
    let camera = crop_camera(960, 800);
    let markers = three_marker_body();
    let camera_from_body = marker_pose(550.0, 10.0, 15.0, 5.0, 0.0, 15.0);
    let scene_markers: Vec<_> = markers
        .iter()
        .map(|(f, id, e, body_from_marker)| scene(*f, *id, *e, camera_from_body * body_from_marker))
        .collect();
    let options = TrackerOptions {
        corner_sigma_floor_px: 0.0,
        ..TrackerOptions::default()
    };
    let (mut sq_r, mut sq_t, mut sigma_r, mut sigma_t) = (0.0, 0.0, 0.0, 0.0);
    let n = 12;
    for i in 0..n {
        // A fresh tracker per frame: no prior, each frame independent.
        let mut tracker = Tracker::from_bodies(&[body("ref", &markers)], options.clone()).unwrap();
        let (data, _) = frame(&camera, &scene_markers, 300 + i);
        let result = tracker
            .process(&view(&camera, &data), &camera, 0, None)
            .unwrap();
        let b = &result.bodies[0];
        assert_eq!(
            b.ambiguity,
            Ambiguity::ResolvedByFit,
            "three tilted markers are unambiguous"
        );
        let (r, t) = pose_error(&b.camera_from_body, &camera_from_body);
        sq_r += r * r;
        sq_t += t * t;
        sigma_r += b.quality.rotation_sigma_deg;
        sigma_t += b.quality.position_sigma_mm;
    }
    let n = n as f64;
    let (rms_r, rms_t) = ((sq_r / n).sqrt(), (sq_t / n).sqrt());
    let (mean_sigma_r, mean_sigma_t) = (sigma_r / n, sigma_t / n);
    println!(
        "3-marker body: rotation RMS error {rms_r:.4}°, mean σ {mean_sigma_r:.4}°; position RMS {rms_t:.4} mm, mean σ {mean_sigma_t:.4} mm"
    );
    // Twelve samples of a 3-d error: agreement within a factor of 3 either way.
    assert!(
        mean_sigma_r >= rms_r / 3.0 && mean_sigma_r <= rms_r * 3.0,
        "{mean_sigma_r} vs {rms_r}"
    );
    assert!(
        mean_sigma_t >= rms_t / 3.0 && mean_sigma_t <= rms_t * 3.0,
        "{mean_sigma_t} vs {rms_t}"
    );
}

#[test]
fn reprojection_rms_is_reported_per_body() {
    let camera = crop_camera(400, 400);
    let pose = marker_pose(500.0, 20.0, 10.0, 0.0, 0.0, 0.0);
    let (data, _) = frame(&camera, &[scene(TAG36, 0, 80.0, pose)], 9);
    let mut tracker = Tracker::from_bodies(
        &[single_marker_body("m", TAG36, 0, 80.0)],
        TrackerOptions::default(),
    )
    .unwrap();
    let result = tracker
        .process(&view(&camera, &data), &camera, 0, None)
        .unwrap();
    let q = result.bodies[0].quality;
    assert!(
        q.reprojection_rms_px > 0.0 && q.reprojection_rms_px < 0.2,
        "{q:?}"
    );
    assert_eq!((q.markers_used, q.corners_used), (1, 4));
}

/// Rotation error above which a pose counts as the flipped planar solution, deg.
const FLIP_DEG: f64 = 1.0;

#[test]
fn other_markers_of_a_body_resolve_the_planar_flip_without_a_prior() {
    // Nearly face-on (2°), far (0.7 m), noisy (σ = 8 grey levels) and blurred: the two planar
    // solutions of each marker alone are about 4° apart and fit nearly equally well.
    let camera = crop_camera(640, 400);
    let noisy = RenderOptions {
        noise_sigma: 8.0,
        blur_sigma: 0.8,
        ..RenderOptions::default()
    };
    let offset =
        |x: f64| Isometry3::from_parts(Translation3::new(x, 0.0, 0.0), UnitQuaternion::identity());
    let markers = vec![
        (ARUCO, 20, 50.0, offset(-60.0)),
        (ARUCO, 21, 50.0, offset(60.0)),
    ];
    let camera_from_body = marker_pose(700.0, 2.0, 1.0, 0.0, 0.0, 0.0);
    let scene_markers: Vec<_> = markers
        .iter()
        .map(|(f, id, e, m)| scene(*f, *id, *e, camera_from_body * m))
        .collect();
    let bg = flat_background(640, 400, 110);
    let (mut worst_body, mut worst_single, mut unresolved_single): (f64, f64, usize) =
        (0.0, 0.0, 0);
    for seed in 0..8 {
        let (data, _) = render(&camera, &bg, &scene_markers, noisy, 500 + seed);
        // Each frame from a fresh tracker: no prior.
        let mut two =
            Tracker::from_bodies(&[body("two", &markers)], TrackerOptions::default()).unwrap();
        let result = two
            .process(&view(&camera, &data), &camera, 0, None)
            .unwrap();
        assert_eq!(
            result.bodies[0].ambiguity,
            Ambiguity::ResolvedByFit,
            "seed {seed}"
        );
        worst_body =
            worst_body.max(pose_error(&result.bodies[0].camera_from_body, &camera_from_body).0);
        let mut one = Tracker::from_bodies(
            &[single_marker_body("one", ARUCO, 20, 50.0)],
            TrackerOptions::default(),
        )
        .unwrap();
        let single = one
            .process(&view(&camera, &data), &camera, 0, None)
            .unwrap();
        let truth_single = camera_from_body * markers[0].3;
        worst_single =
            worst_single.max(pose_error(&single.bodies[0].camera_from_body, &truth_single).0);
        unresolved_single += usize::from(single.bodies[0].ambiguity == Ambiguity::Unresolved);
    }
    println!(
        "2° from face-on at 0.7 m, σ = 8, 8 frames without prior: two-marker body worst {worst_body:.3}°; one marker worst {worst_single:.3}°, unresolved {unresolved_single}"
    );
    assert!(worst_body < FLIP_DEG, "{worst_body:.3}°");
}

#[test]
fn lens_distortion_is_undone_before_the_pose() {
    use opencv::core::{Mat, Scalar};
    use opencv::prelude::*;
    use surgnav_core::camera::{Distortion, RadialTangential};
    let pinhole = crop_camera(960, 720);
    let [f, _] = pinhole.focal_px();
    let [cx, cy] = pinhole.principal_point_px();
    // Radial distortion of a typical headset camera's size: ~2 px at the marker.
    let rt = RadialTangential {
        k1: 0.12,
        k2: -0.05,
        p1: 0.0005,
        p2: -0.0003,
        ..RadialTangential::default()
    };
    let distorted =
        Intrinsics::new(960, 720, [f, f], [cx, cy], Distortion::RadialTangential(rt)).unwrap();
    let truth = marker_pose(500.0, 10.0, 15.0, 0.0, 70.0, 45.0);
    let (ideal, _) = frame(&pinhole, &[scene(ARUCO, 1, 80.0, truth)], 77);
    // Distort: each pixel of the distorted image samples the ideal image where its ray lands.
    let k = Mat::from_slice_2d(&[[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]]).unwrap();
    let coefficients = rt.to_opencv();
    let d = Mat::from_slice(&coefficients).unwrap();
    // For every distorted pixel, where it lies in the ideal image: undistortPoints on the grid.
    let grid: opencv::core::Vector<opencv::core::Point2f> = (0..720)
        .flat_map(|y| (0..960).map(move |x| opencv::core::Point2f::new(x as f32, y as f32)))
        .collect();
    let mut ideal_positions = opencv::core::Vector::<opencv::core::Point2f>::new();
    opencv::calib3d::undistort_points(&grid, &mut ideal_positions, &k, &d, &Mat::default(), &k)
        .unwrap();
    let xs: Vec<f32> = ideal_positions.iter().map(|p| p.x).collect();
    let ys: Vec<f32> = ideal_positions.iter().map(|p| p.y).collect();
    let map1 = Mat::new_rows_cols_with_data(720, 960, &xs).unwrap();
    let map2 = Mat::new_rows_cols_with_data(720, 960, &ys).unwrap();
    let src = Mat::new_rows_cols_with_data(720, 960, &ideal).unwrap();
    let mut out = Mat::default();
    opencv::imgproc::remap(
        &src,
        &mut out,
        &map1,
        &map2,
        opencv::imgproc::INTER_LINEAR,
        opencv::core::BORDER_CONSTANT,
        Scalar::all(110.0),
    )
    .unwrap();
    let data = out.data_bytes().unwrap().to_vec();
    let measure = |intrinsics: &Intrinsics| {
        let mut tracker = Tracker::from_bodies(
            &[single_marker_body("m", ARUCO, 1, 80.0)],
            TrackerOptions::default(),
        )
        .unwrap();
        let result = tracker
            .process(&view(intrinsics, &data), intrinsics, 0, None)
            .unwrap();
        assert_eq!(
            result.bodies.len(),
            1,
            "{:?} {:?}",
            intrinsics.distortion(),
            result.missing
        );
        pose_error(&result.bodies[0].camera_from_body, &truth)
    };
    let (r_model, t_model) = measure(&distorted);
    let (r_ignored, t_ignored) = measure(&pinhole);
    println!(
        "distorted frame: with the model {r_model:.3}° {t_model:.3} mm; ignoring it {r_ignored:.3}° {t_ignored:.3} mm"
    );
    assert!(
        r_model < SINGLE_MARKER_ROTATION_RMS_TARGET_DEG
            && t_model < DISTORTED_TRANSLATION_TOLERANCE_MM,
        "{r_model}° {t_model} mm"
    );
    assert!(t_model < t_ignored / 3.0, "{t_model} vs {t_ignored} mm");
}

#[test]
fn a_tracker_moved_to_another_thread_still_finds_apriltags() {
    // The AprilTag 3 detector is per thread; the tracker builds one where it runs.
    let camera = crop_camera(400, 400);
    let pose = marker_pose(500.0, 20.0, 10.0, 0.0, 0.0, 0.0);
    let (data, _) = frame(&camera, &[scene(TAG36, 4, 80.0, pose)], 19);
    let mut tracker = Tracker::from_bodies(
        &[single_marker_body("m", TAG36, 4, 80.0)],
        TrackerOptions::default(),
    )
    .unwrap();
    let found = std::thread::spawn(move || {
        let result = tracker
            .process(&view(&camera, &data), &camera, 0, None)
            .unwrap();
        result.bodies.len()
    })
    .join()
    .unwrap();
    assert_eq!(found, 1);
}
