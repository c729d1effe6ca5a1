//! Plain-library detectors as baselines, and recall scoring against reference tags.
//!
//! Baselines: AprilTag 3 with its defaults (edge refinement and decode sharpening on) at a
//! chosen `quad_decimate`, and OpenCV 4.6 `detectMarkers` with its default parameters, every id
//! of the family accepted. Both report corners in the project's convention (printed order,
//! pixel centres at integers), so one scoring serves every detector.

use opencv::core::{Mat, Point2f, Ptr, Vector};
use opencv::prelude::*;
use surgnav_config::MarkerFamily;
use surgnav_vision::GrayImage;
use surgnav_vision::detect::{
    apriltag_to_opencv_corners, opencv_dictionary, opencv_to_printed_corners,
};

/// A detected or reference tag: id and corners (px, printed order, pixel centres at integers).
pub type Tag = (u32, [[f64; 2]; 4]);

/// Plain AprilTag 3 for tag36h11 (2 bits corrected, its default) at `quad_decimate`.
pub fn apriltag3(image: &GrayImage, quad_decimate: f32) -> Vec<Tag> {
    let mut detector = apriltag::Detector::builder()
        .add_family_bits(apriltag::Family::tag_36h11(), 2)
        .build()
        .unwrap();
    detector.set_decimation(quad_decimate);
    let image = image.view();
    let (w, h) = (image.width() as usize, image.height() as usize);
    let mut buffer = apriltag::Image::zeros_with_stride(w, h, w).unwrap();
    let stride = buffer.stride();
    for y in 0..h {
        buffer.as_slice_mut()[y * stride..y * stride + w].copy_from_slice(image.row(y as u32));
    }
    detector
        .detect(&buffer)
        .iter()
        .map(|d| (d.id() as u32, apriltag_to_opencv_corners(d.corners())))
        .collect()
}

/// Plain OpenCV 4.6 `detectMarkers`, default parameters, with `family`'s predefined dictionary.
pub fn opencv_aruco(image: &GrayImage, family: MarkerFamily) -> Vec<Tag> {
    opencv_aruco_with(image, &opencv_dictionary(family).unwrap(), family)
}

/// [`opencv_aruco`] with the OpenCV dictionary of `family` given (a custom one).
pub fn opencv_aruco_with(
    image: &GrayImage,
    dict: &Ptr<opencv::aruco::Dictionary>,
    family: MarkerFamily,
) -> Vec<Tag> {
    let mat = Mat::new_rows_cols_with_data(
        image.height() as i32,
        image.width() as i32,
        image.view().data(),
    )
    .unwrap();
    let params = opencv::aruco::DetectorParameters::create().unwrap();
    let mut corners = Vector::<Vector<Point2f>>::new();
    let mut ids = Vector::<i32>::new();
    let mut rejected = Vector::<Vector<Point2f>>::new();
    opencv::aruco::detect_markers(&mat, dict, &mut corners, &mut ids, &params, &mut rejected)
        .unwrap();
    corners
        .iter()
        .zip(ids.iter())
        .map(|(q, id)| {
            let v: Vec<Point2f> = q.to_vec();
            let c = [0, 1, 2, 3].map(|k| [f64::from(v[k].x), f64::from(v[k].y)]);
            (id as u32, opencv_to_printed_corners(family, c))
        })
        .collect()
}

/// OpenCV 5.1's markers on a photo of a folder with a `reference_opencv.json` (the real-photo
/// sets' READMEs): id and corners (TL, TR, BR, BL; pixel centres at integers).
pub fn opencv_reference(dir: &std::path::Path, name: &str) -> Vec<Tag> {
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("reference_opencv.json")).unwrap())
            .unwrap();
    json["images"][name]["markers"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| {
            let c = |i: usize| {
                [
                    m["corners"][i][0].as_f64().unwrap(),
                    m["corners"][i][1].as_f64().unwrap(),
                ]
            };
            (m["id"].as_u64().unwrap() as u32, [c(0), c(1), c(2), c(3)])
        })
        .collect()
}

pub fn centre(c: &[[f64; 2]; 4]) -> [f64; 2] {
    [
        c.iter().map(|p| p[0]).sum::<f64>() / 4.0,
        c.iter().map(|p| p[1]).sum::<f64>() / 4.0,
    ]
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// A detection is of a reference tag if the ids agree and the centres are this close, as a
/// fraction of the reference's smallest edge (a tag seen edge-on has a short side of a few px).
const SAME_TAG_FRACTION: f64 = 0.5;

fn smallest_edge(c: &[[f64; 2]; 4]) -> f64 {
    (0..4)
        .map(|i| dist(c[i], c[(i + 1) % 4]))
        .fold(f64::INFINITY, f64::min)
}

fn same_tag(d: &Tag, r: &Tag) -> bool {
    d.0 == r.0
        && dist(centre(&d.1), centre(&r.1)) < SAME_TAG_FRACTION * smallest_edge(&r.1).max(2.0)
}

/// Recall, false positives and corner agreement of detections against references.
#[derive(Debug, Default, Clone, Copy, PartialEq)]
pub struct Score {
    pub references: usize,
    pub found: usize,
    /// Detections that are no reference tag (wrong id, or nowhere near one).
    pub invented: usize,
    /// Over the found tags: sum of squared corner errors and count, px², and the worst, px.
    pub corner_sq_sum: f64,
    pub corners: usize,
    pub worst_corner_px: f64,
}

impl Score {
    pub fn of(references: &[Tag], detections: &[Tag]) -> Score {
        let mut s = Score {
            references: references.len(),
            ..Score::default()
        };
        for r in references {
            if let Some(d) = detections.iter().find(|d| same_tag(d, r)) {
                s.found += 1;
                for (p, q) in d.1.iter().zip(&r.1) {
                    let e = dist(*p, *q);
                    s.corner_sq_sum += e * e;
                    s.corners += 1;
                    s.worst_corner_px = s.worst_corner_px.max(e);
                }
            }
        }
        s.invented = detections
            .iter()
            .filter(|d| !references.iter().any(|r| same_tag(d, r)))
            .count();
        s
    }

    pub fn add(&mut self, other: Score) {
        self.references += other.references;
        self.found += other.found;
        self.invented += other.invented;
        self.corner_sq_sum += other.corner_sq_sum;
        self.corners += other.corners;
        self.worst_corner_px = self.worst_corner_px.max(other.worst_corner_px);
    }

    pub fn corner_rms_px(&self) -> f64 {
        (self.corner_sq_sum / self.corners.max(1) as f64).sqrt()
    }

    pub fn recall(&self) -> f64 {
        self.found as f64 / self.references.max(1) as f64
    }
}

impl std::fmt::Display for Score {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} / {} found ({:.1} %), {} false, corners RMS {:.3} px, worst {:.3} px",
            self.found,
            self.references,
            100.0 * self.recall(),
            self.invented,
            self.corner_rms_px(),
            self.worst_corner_px
        )
    }
}
