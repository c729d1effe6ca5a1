//! Detection on real photographs of tag36h11 markers (tests/data/apriltag-photos, see its README)
//! against the AprilTag library's reference corners.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests

mod common;

use std::path::PathBuf;

use bytes::Bytes;
use opencv::core::{Point2f, Vector};
use opencv::prelude::*;
use surgnav_config::MarkerFamily;
use surgnav_core::camera::Intrinsics;
use surgnav_core::frame::{FrameImage, ImageEncoding, PixelFormat};
use surgnav_vision::detect::opencv_dictionary;
use surgnav_vision::refine::edge_fit;
use surgnav_vision::{
    DetectorBackend, DetectorOptions, GrayImage, MarkerDetector, Tracker, TrackerOptions, to_gray,
};

/// The reference corners come from another detector (AprilTag 3 without edge refinement), not
/// a survey, so only agreement within a pixel is asked for.
const CORNER_TOLERANCE_PX: f64 = 1.0;
/// A detection belongs to a reference tag if their centres are this close, px.
const SAME_TAG_PX: f64 = 6.0;

const PHOTOS: [(&str, usize); 3] = [
    ("33369213973_9d9bb4cc96_c", 12),
    ("34085369442_304b6bafd9_c", 25),
    ("34139872896_defdb2f8d9_c", 10),
];

fn data_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/data/apriltag-photos")
}

fn load(name: &str) -> (GrayImage, Vec<[[f64; 2]; 4]>) {
    let dir = data_dir();
    let jpeg = std::fs::read(dir.join(format!("{name}.jpg"))).unwrap();
    let image = FrameImage::new(
        PixelFormat::Gray8,
        ImageEncoding::Jpeg,
        799,
        533,
        Bytes::from(jpeg),
    )
    .unwrap();
    let gray = to_gray(&image).unwrap();
    let text = std::fs::read_to_string(dir.join(format!("{name}.txt"))).unwrap();
    let references = text
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|line| {
            let numbers: Vec<f64> = line
                .split(|c: char| !(c.is_ascii_digit() || c == '.' || c == '-'))
                .filter(|s| !s.is_empty())
                .map(|s| s.parse().unwrap())
                .collect();
            assert_eq!(numbers.len(), 9, "{line}");
            assert_eq!(numbers[0], 0.0, "all reference tags are id 0");
            let p = |i: usize| [numbers[1 + 2 * i], numbers[2 + 2 * i]];
            // AprilTag order and half-integer pixel centres -> OpenCV's.
            surgnav_vision::detect::apriltag_to_opencv_corners([p(0), p(1), p(2), p(3)])
        })
        .collect();
    (gray, references)
}

fn centre(c: &[[f64; 2]; 4]) -> [f64; 2] {
    [
        c.iter().map(|p| p[0]).sum::<f64>() / 4.0,
        c.iter().map(|p| p[1]).sum::<f64>() / 4.0,
    ]
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

fn max_corner_error(a: &[[f64; 2]; 4], b: &[[f64; 2]; 4]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(p, q)| dist(*p, *q))
        .fold(0.0, f64::max)
}

#[derive(Debug, Default, Clone, Copy, PartialEq)]
struct Score {
    found: usize,
    missed: usize,
    invented: usize,
    worst_corner_px: f64,
}

/// Matches detections (corners in OpenCV convention) to references.
fn score(references: &[[[f64; 2]; 4]], detections: &[[[f64; 2]; 4]]) -> Score {
    let mut s = Score::default();
    for r in references {
        match detections
            .iter()
            .find(|d| dist(centre(d), centre(r)) < SAME_TAG_PX)
        {
            Some(d) => {
                s.found += 1;
                s.worst_corner_px = s.worst_corner_px.max(max_corner_error(d, r));
            }
            None => s.missed += 1,
        }
    }
    s.invented = detections
        .iter()
        .filter(|d| {
            !references
                .iter()
                .any(|r| dist(centre(d), centre(r)) < SAME_TAG_PX)
        })
        .count();
    s
}

fn product_detector(backend: DetectorBackend) -> MarkerDetector {
    let options = DetectorOptions {
        backend_overrides: vec![(MarkerFamily::AprilTag36h11, backend)],
        ..DetectorOptions::default()
    };
    MarkerDetector::new(&[(MarkerFamily::AprilTag36h11, 0)], options).unwrap()
}

/// Plain OpenCV aruco with its default parameters, every id accepted.
fn opencv_all_ids(gray: &GrayImage) -> Vec<[[f64; 2]; 4]> {
    let mat = Mat::new_rows_cols_with_data(
        gray.height() as i32,
        gray.width() as i32,
        gray.view().data(),
    )
    .unwrap();
    let dict = opencv_dictionary(MarkerFamily::AprilTag36h11).unwrap();
    let params = opencv::aruco::DetectorParameters::create().unwrap();
    let mut corners = Vector::<Vector<Point2f>>::new();
    let mut ids = Vector::<i32>::new();
    let mut rejected = Vector::<Vector<Point2f>>::new();
    opencv::aruco::detect_markers(&mat, &dict, &mut corners, &mut ids, &params, &mut rejected)
        .unwrap();
    corners
        .iter()
        .map(|q| {
            let v: Vec<Point2f> = q.to_vec();
            // OpenCV 4 reports AprilTags turned by a half turn: back to the printed order.
            surgnav_vision::detect::opencv_to_printed_corners(
                MarkerFamily::AprilTag36h11,
                [0, 1, 2, 3].map(|k| [f64::from(v[k].x), f64::from(v[k].y)]),
            )
        })
        .collect()
}

/// AprilTag 3 as the reference was made (no decimation, no edge refinement), every id accepted.
fn apriltag_all_ids(gray: &GrayImage) -> Vec<[[f64; 2]; 4]> {
    let mut detector = apriltag::Detector::builder()
        .add_family_bits(apriltag::Family::tag_36h11(), 2)
        .build()
        .unwrap();
    detector.set_decimation(1.0);
    detector.set_refine_edges(false);
    let (w, h) = (gray.width() as usize, gray.height() as usize);
    let mut image = apriltag::Image::zeros_with_stride(w, h, w).unwrap();
    let stride = image.stride();
    for y in 0..h {
        image.as_slice_mut()[y * stride..y * stride + w].copy_from_slice(gray.view().row(y as u32));
    }
    detector
        .detect(&image)
        .iter()
        .map(|d| surgnav_vision::detect::apriltag_to_opencv_corners(d.corners()))
        .collect()
}

#[test]
fn apriltag3_finds_every_reference_tag_with_corners_within_one_pixel() {
    for (name, count) in PHOTOS {
        let (gray, references) = load(name);
        assert_eq!(references.len(), count, "{name}");
        let mut detector = product_detector(DetectorBackend::AprilTag3);
        let view = gray.view();
        let detections: Vec<_> = detector.detect(&view, view.full_rect(), 1).unwrap();
        let raw: Vec<_> = detections.iter().map(|d| d.corners_px).collect();
        let s = score(&references, &raw);
        println!("{name}: AprilTag 3 (product settings) {s:?}");
        assert_eq!(s.found, count, "{name}: {s:?}");
        assert_eq!(s.invented, 0, "{name}: {s:?}");
        assert!(s.worst_corner_px <= CORNER_TOLERANCE_PX, "{name}: {s:?}");
        // The edge-fitted corners (what the tracker uses) agree too.
        let refined: Vec<_> = raw
            .iter()
            .map(|c| edge_fit(&view, c, 8).unwrap_or(*c))
            .collect();
        let s = score(&references, &refined);
        println!("{name}: AprilTag 3 + edge fit {s:?}");
        assert_eq!(s.found, count, "{name}: {s:?}");
        assert!(s.worst_corner_px <= CORNER_TOLERANCE_PX, "{name}: {s:?}");
    }
}

#[test]
fn no_detection_where_there_is_no_tag() {
    for (name, _) in PHOTOS {
        let (gray, references) = load(name);
        // Paint every reference tag (and a margin) mid-grey: nothing is left to find.
        let (w, h) = (gray.width(), gray.height());
        let mut data = gray.clone().into_data();
        for r in &references {
            let c = centre(r);
            let half = r.iter().map(|p| dist(*p, c)).fold(0.0, f64::max) * 1.3;
            for y in ((c[1] - half).max(0.0) as u32)..((c[1] + half).min(f64::from(h - 1)) as u32) {
                for x in
                    ((c[0] - half).max(0.0) as u32)..((c[0] + half).min(f64::from(w - 1)) as u32)
                {
                    data[(y * w + x) as usize] = 128;
                }
            }
        }
        let masked = GrayImage::new(w, h, data).unwrap();
        for backend in [DetectorBackend::AprilTag3, DetectorBackend::OpenCvAruco] {
            let mut detector = product_detector(backend);
            let found = detector
                .detect(&masked.view(), masked.view().full_rect(), 1)
                .unwrap();
            assert!(
                found.is_empty(),
                "{name}: {backend:?} found {found:?} in the masked photo"
            );
        }
        assert!(
            apriltag_all_ids(&masked).is_empty(),
            "{name}: AprilTag 3 invents a tag of some id"
        );
    }
}

/// Pins the measured limit that motivates the AprilTag 3 default for AprilTag families:
/// OpenCV 4.6's aruco misses tags AprilTag 3 finds, or reports tags that are not there.
#[test]
fn opencv_aruco_misses_or_invents_tags_that_apriltag3_finds() {
    let mut opencv_total = Score::default();
    let mut apriltag_total = Score::default();
    for (name, _) in PHOTOS {
        let (gray, references) = load(name);
        let o = score(&references, &opencv_all_ids(&gray));
        let a = score(&references, &apriltag_all_ids(&gray));
        println!("{name}: OpenCV aruco {o:?}; AprilTag 3 {a:?}");
        for (t, s) in [(&mut opencv_total, o), (&mut apriltag_total, a)] {
            t.found += s.found;
            t.missed += s.missed;
            t.invented += s.invented;
            t.worst_corner_px = t.worst_corner_px.max(s.worst_corner_px);
        }
    }
    println!("total: OpenCV aruco {opencv_total:?}; AprilTag 3 {apriltag_total:?}");
    assert_eq!(
        apriltag_total.missed + apriltag_total.invented,
        0,
        "{apriltag_total:?}"
    );
    assert!(
        opencv_total.missed + opencv_total.invented > 0,
        "{opencv_total:?}"
    );
}

/// `gray` with every reference tag but `keep` painted mid-grey (each tag's outline grown by a
/// fifth about its centre, which covers its white border but not a neighbouring face's tag).
fn with_only(gray: &GrayImage, references: &[[[f64; 2]; 4]], keep: usize) -> GrayImage {
    let (w, h) = (gray.width(), gray.height());
    let mut data = gray.clone().into_data();
    for (i, r) in references.iter().enumerate() {
        if i == keep {
            continue;
        }
        let c = centre(r);
        let grown = r.map(|p| [c[0] + 1.2 * (p[0] - c[0]), c[1] + 1.2 * (p[1] - c[1])]);
        let (x0, x1) = grown
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p[0]), b.max(p[0])));
        let (y0, y1) = grown
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p[1]), b.max(p[1])));
        let inside = |x: f64, y: f64| {
            // Same side of every edge (the quad is convex; either winding).
            let sides: Vec<f64> = (0..4)
                .map(|k| {
                    let (a, b) = (grown[k], grown[(k + 1) % 4]);
                    (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0])
                })
                .collect();
            sides.iter().all(|s| *s >= 0.0) || sides.iter().all(|s| *s <= 0.0)
        };
        for y in (y0.max(0.0) as u32)..=(y1.min(f64::from(h - 1)) as u32) {
            for x in (x0.max(0.0) as u32)..=(x1.min(f64::from(w - 1)) as u32) {
                if inside(f64::from(x), f64::from(y)) {
                    data[(y * w + x) as usize] = 128;
                }
            }
        }
    }
    GrayImage::new(w, h, data).unwrap()
}

/// The live tracker, fresh (so a full-frame search), on one photo with one tag36h11 id 0 body.
fn tracker_on(gray: &GrayImage) -> Vec<common::baselines::Tag> {
    // The photos come without a calibration; the pose is not judged, only that the tracker
    // reports the tag (its reprojection gate barely depends on the focal length).
    let intrinsics = Intrinsics::from_horizontal_fov(gray.width(), gray.height(), 60.0).unwrap();
    let body = common::single_marker_body("cube", MarkerFamily::AprilTag36h11, 0, 50.0);
    let mut tracker = Tracker::from_bodies(&[body], TrackerOptions::default()).unwrap();
    let result = tracker.process(&gray.view(), &intrinsics, 0, None).unwrap();
    result
        .bodies
        .iter()
        .flat_map(|b| &b.markers)
        .map(|m| (m.id, m.corners_px))
        .collect()
}

/// Every tag of these photos is id 0, and the tracker reports one instance of a configured
/// marker per frame, so it is run once per tag, on the photo with the other tags painted out;
/// plain AprilTag 3 (quad_decimate 1 and 2) and plain OpenCV 4.6 run on the same images.
#[test]
fn the_tracker_finds_every_photo_tag_that_plain_apriltag3_or_opencv_finds() {
    use common::baselines::{Score, apriltag3, opencv_aruco};
    let (mut tracker, mut d1, mut d2, mut opencv) = (
        Score::default(),
        Score::default(),
        Score::default(),
        Score::default(),
    );
    for (name, _) in PHOTOS {
        let (gray, references) = load(name);
        let mut per_photo = [Score::default(); 4];
        for (i, r) in references.iter().enumerate() {
            let alone = with_only(&gray, &references, i);
            let truth = [(0, *r)];
            let scores = [
                Score::of(&truth, &tracker_on(&alone)),
                Score::of(&truth, &apriltag3(&alone, 1.0)),
                Score::of(&truth, &apriltag3(&alone, 2.0)),
                Score::of(&truth, &opencv_aruco(&alone, MarkerFamily::AprilTag36h11)),
            ];
            if scores[0].found == 0 {
                println!("{name}: the tracker misses tag {i} ({:?})", centre(r));
            }
            for (t, s) in per_photo.iter_mut().zip(scores) {
                t.add(s);
            }
        }
        println!(
            "{name}:\n  tracker {}\n  AprilTag 3 decimate 1 {}\n  AprilTag 3 decimate 2 {}\n  OpenCV 4.6 {}",
            per_photo[0], per_photo[1], per_photo[2], per_photo[3]
        );
        for (t, s) in [&mut tracker, &mut d1, &mut d2, &mut opencv]
            .into_iter()
            .zip(per_photo)
        {
            t.add(s);
        }
    }
    println!(
        "all photos:\n  tracker {tracker}\n  AprilTag 3 decimate 1 {d1}\n  AprilTag 3 decimate 2 {d2}\n  OpenCV 4.6 {opencv}"
    );
    assert!(
        tracker.found >= d1.found,
        "tracker {tracker}, AprilTag 3 {d1}"
    );
    assert!(
        tracker.found >= opencv.found,
        "tracker {tracker}, OpenCV {opencv}"
    );
    assert_eq!(tracker.invented, 0, "{tracker}");
    assert!(tracker.worst_corner_px <= CORNER_TOLERANCE_PX, "{tracker}");
}
