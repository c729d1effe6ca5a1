//! Detection on OpenCV's own ArUco tutorial photographs (tests/data/real-photos/
//! opencv-aruco-tutorial, see its README) against the values OpenCV's regression test asserts:
//! the project's detector and plain OpenCV on the same photos.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests

mod common;

use std::collections::BTreeSet;
use std::path::PathBuf;

use surgnav_config::MarkerFamily;
use surgnav_core::camera::{Distortion, Intrinsics};
use surgnav_vision::image_calibration::decode_gray;
use surgnav_vision::refine::edge_fit;
use surgnav_vision::{DetectorOptions, GrayImage, MarkerDetector, Tracker, TrackerOptions};

/// The known limit on these photos of OpenCV 4.6 (Debian's, what this project links) against
/// OpenCV 5.1's reference: one corner of `singlemarkersoriginal.jpg` lies one pixel off in x
/// and in y (1.41 px), for plain OpenCV 4.6 `detectMarkers` and for the project's detector
/// alike (the same pixels, decoded here); the 1 px is not met there. Pinned so a change
/// shows.
const OPENCV_4_LIMIT_PX: f64 = 1.5;

const DICT_6X6_250: MarkerFamily = MarkerFamily::Aruco {
    bits: 6,
    count: 250,
};

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/data/real-photos/opencv-aruco-tutorial")
}

/// The four photos of OpenCV's ChArUco calibration tutorial (the same board, DICT_6X6_250).
fn charuco_calib_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/data/real-photos/opencv-charuco-calib")
}

fn photo(name: &str) -> GrayImage {
    photo_in(&dir(), name)
}

fn photo_in(dir: &std::path::Path, name: &str) -> GrayImage {
    decode_gray(&std::fs::read(dir.join(name)).unwrap()).unwrap()
}

/// OpenCV 5.1's markers on a photo: id → corners (TL, TR, BR, BL; pixel centres at integers).
fn reference(name: &str) -> Vec<(u32, [[f64; 2]; 4])> {
    reference_in(&dir(), name)
}

fn reference_in(dir: &std::path::Path, name: &str) -> Vec<(u32, [[f64; 2]; 4])> {
    common::baselines::opencv_reference(dir, name)
}

/// Every marker of DICT_6X6_250 as the project's detector finds them; with `fit`, the corners
/// edge fitted as the tracker fits them (8 cells: 6 bits and the border).
fn project_detections(image: &GrayImage, fit: bool) -> Vec<(u32, [[f64; 2]; 4])> {
    let all: Vec<(MarkerFamily, u32)> = (0..250).map(|id| (DICT_6X6_250, id)).collect();
    let mut detector = MarkerDetector::new(&all, DetectorOptions::default()).unwrap();
    let view = image.view();
    detector
        .detect(&view, view.full_rect(), 1)
        .unwrap()
        .into_iter()
        .map(|d| {
            let corners = if fit {
                edge_fit(&view, &d.corners_px, 8).unwrap_or(d.corners_px)
            } else {
                d.corners_px
            };
            (d.id, corners)
        })
        .collect()
}

/// Plain OpenCV 4.6 `detectMarkers` with default parameters, the baseline.
fn opencv_detections(image: &GrayImage) -> Vec<(u32, [[f64; 2]; 4])> {
    common::baselines::opencv_aruco(image, DICT_6X6_250)
}

/// Checks a detector's output on `name` against the reference: exactly the expected ids, each
/// corner within `tolerance_px`. Returns the largest corner deviation.
fn check(
    who: &str,
    name: &str,
    found: &[(u32, [[f64; 2]; 4])],
    expected: &BTreeSet<u32>,
    tolerance_px: f64,
) -> f64 {
    let ids: BTreeSet<u32> = found.iter().map(|(id, _)| *id).collect();
    assert_eq!(&ids, expected, "{who} on {name}: ids");
    assert_eq!(found.len(), expected.len(), "{who} on {name}: duplicates");
    let reference = reference(name);
    let mut worst = 0.0_f64;
    for (id, corners) in found {
        let (_, want) = reference.iter().find(|(r, _)| r == id).unwrap();
        for (got, want) in corners.iter().zip(want) {
            worst = worst.max((got[0] - want[0]).hypot(got[1] - want[1]));
        }
    }
    assert!(
        worst <= tolerance_px,
        "{who} on {name}: a corner {worst:.3} px from OpenCV's"
    );
    eprintln!(
        "{who} on {name}: {} of {} markers, 0 false, corners within {worst:.3} px of OpenCV 5.1's",
        found.len(),
        expected.len()
    );
    worst
}

fn both(name: &str, expected: &[u32]) {
    let expected: BTreeSet<u32> = expected.iter().copied().collect();
    let image = photo(name);
    check(
        "surgnav detector",
        name,
        &project_detections(&image, false),
        &expected,
        OPENCV_4_LIMIT_PX,
    );
    // The tracker's edge-fitted corners: reported (OpenCV's are not ground truth; they are
    // pixel-level contour corners without sub-pixel refinement).
    check(
        "surgnav detector + edge fit",
        name,
        &project_detections(&image, true),
        &expected,
        f64::INFINITY,
    );
    check(
        "plain OpenCV 4.6",
        name,
        &opencv_detections(&image),
        &expected,
        OPENCV_4_LIMIT_PX,
    );
}

#[test]
fn the_single_markers_photo_gives_exactly_opencvs_six_ids_and_corners() {
    // Ids 62 and 124 are printed turned: their corners come in the marker's own order.
    both("singlemarkersoriginal.jpg", &[23, 40, 62, 98, 124, 203]);
}

#[test]
fn the_charuco_photo_gives_every_board_marker() {
    both("choriginal.jpg", &(0..17).collect::<Vec<u32>>());
}

#[test]
fn the_occluded_charuco_photo_gives_exactly_the_markers_the_hand_leaves_visible() {
    both(
        "chocclusion_original.jpg",
        &[0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 12, 15],
    );
}

/// The full live tracker (fresh, so its first frame is a full-frame search; one body per id of
/// DICT_6X6_250) against plain OpenCV 4.6 on the same photos (the tutorial's, and the ChArUco
/// calibration photos but img_01.jpg, which is choriginal.jpg), scored against OpenCV 5.1's
/// markers: recall, false positives, and how far the tracker's edge-fitted corners lie from
/// OpenCV's pixel-level ones (reported, not bounded: neither is ground truth).
#[test]
fn the_tracker_finds_every_tutorial_marker_that_plain_opencv_finds() {
    use common::baselines::Score;
    // The tutorial's camera (tutorial_camera_params.yml), its mild distortion left out: the
    // pose is not judged, only that the tracker reports each marker.
    let intrinsics = Intrinsics::new(
        640,
        480,
        [628.158, 628.156],
        [324.099, 260.908],
        Distortion::None,
    )
    .unwrap();
    let bodies: Vec<_> = (0..250)
        .map(|id| common::single_marker_body(&format!("m{id}"), DICT_6X6_250, id, 50.0))
        .collect();
    let (mut tracker_total, mut opencv_total) = (Score::default(), Score::default());
    let (tutorial, calib) = (dir(), charuco_calib_dir());
    for (folder, name) in [
        (&tutorial, "singlemarkersoriginal.jpg"),
        (&tutorial, "choriginal.jpg"),
        (&tutorial, "chocclusion_original.jpg"),
        (&calib, "img_00.jpg"),
        (&calib, "img_02.jpg"),
        (&calib, "img_03.jpg"),
    ] {
        let image = photo_in(folder, name);
        let truth = reference_in(folder, name);
        let mut tracker = Tracker::from_bodies(&bodies, TrackerOptions::default()).unwrap();
        let result = tracker
            .process(&image.view(), &intrinsics, 0, None)
            .unwrap();
        let found: Vec<_> = result
            .bodies
            .iter()
            .flat_map(|b| &b.markers)
            .map(|m| (m.id, m.corners_px))
            .collect();
        let t = Score::of(&truth, &found);
        let o = Score::of(&truth, &opencv_detections(&image));
        println!(
            "{name}:\n  tracker {t} (edges not fitted, left out: {:?})\n  plain OpenCV 4.6 {o}",
            result.unrefined_markers
        );
        tracker_total.add(t);
        opencv_total.add(o);
    }
    println!("all these photos:\n  tracker {tracker_total}\n  plain OpenCV 4.6 {opencv_total}");
    // Two of these ChArUco markers (m8 on choriginal.jpg, m1 on img_02.jpg, 3 px cells) fit
    // only from a start grown by half a pixel: OpenCV's corners lie on the boundary pixels.
    assert!(
        tracker_total.found >= opencv_total.found,
        "tracker {tracker_total}, OpenCV {opencv_total}"
    );
    assert_eq!(tracker_total.invented, 0, "{tracker_total}");
}
