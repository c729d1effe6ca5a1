//! Synthetic test frames made with OpenCV, exact ground truth.
//!
//! A marker is drawn by `aruco::drawMarker` (black border included), padded with a white quiet
//! zone, and warped into the image by the homography of its known pose, rendered at
//! `supersample`× resolution (bilinear on a bitmap finer than the supersampled pixel) and
//! reduced with `INTER_AREA`: an area-coverage anti-aliased image. Then optional Gaussian blur
//! and Gaussian noise. The supersampled grid is aligned so that both grids keep pixel centres at
//! integer coordinates: `U = S (u + ½) − ½`.
//!
//! Stand-in for `surgnav-sim` until it lands (it has no renderer yet).
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)] // test helper

pub mod baselines;

use nalgebra::{Isometry3, Matrix3, Point3, Translation3, UnitQuaternion, Vector3};
use opencv::core::{Mat, Rect, Scalar, Size};
use opencv::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use surgnav_config::{BodyKind, BodyMarker, Marker, MarkerFamily, RigidBody, TrackingPolicy};
use surgnav_core::camera::Intrinsics;
use surgnav_vision::detect::opencv_dictionary;
use surgnav_vision::pose::marker_object_points;

/// One marker in the scene.
#[derive(Debug, Clone)]
pub struct SceneMarker {
    pub family: MarkerFamily,
    pub id: u32,
    pub edge_mm: f64,
    pub camera_from_marker: Isometry3<f64>,
}

#[derive(Debug, Clone, Copy)]
pub struct RenderOptions {
    pub supersample: i32,
    pub noise_sigma: f64,
    pub blur_sigma: f64,
    /// White margin around the black square, in cells.
    pub quiet_zone_cells: i32,
    pub background: u8,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            supersample: 4,
            noise_sigma: 2.0,
            blur_sigma: 0.0,
            quiet_zone_cells: 2,
            background: 110,
        }
    }
}

/// Bitmap pixels per marker cell (fine enough that bilinear sampling is a sub-pixel blur).
const BITMAP_CELL_PX: i32 = 48;

/// Ground-truth corners (px, OpenCV order) of a marker at a pose.
pub fn truth_corners(intrinsics: &Intrinsics, m: &SceneMarker) -> [[f64; 2]; 4] {
    let [fx, fy] = intrinsics.focal_px();
    let [cx, cy] = intrinsics.principal_point_px();
    marker_object_points(m.edge_mm).map(|o| {
        let p = m.camera_from_marker * o;
        [fx * p.x / p.z + cx, fy * p.y / p.z + cy]
    })
}

/// A flat grey background.
pub fn flat_background(width: i32, height: i32, level: u8) -> Mat {
    Mat::new_rows_cols_with_default(
        height,
        width,
        opencv::core::CV_8UC1,
        Scalar::all(level as f64),
    )
    .unwrap()
}

/// A smooth random texture (blurred noise), deterministic from the seed.
pub fn textured_background(width: i32, height: i32, seed: u64) -> Mat {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let small_w = width / 8 + 2;
    let small_h = height / 8 + 2;
    let normal = Normal::<f64>::new(120.0, 35.0).unwrap();
    let data: Vec<u8> = (0..small_w * small_h)
        .map(|_| normal.sample(&mut rng).clamp(20.0, 230.0) as u8)
        .collect();
    let small = Mat::new_rows_cols_with_data(small_h, small_w, &data)
        .unwrap()
        .try_clone()
        .unwrap();
    let mut big = Mat::default();
    opencv::imgproc::resize(
        &small,
        &mut big,
        Size::new(width, height),
        0.0,
        0.0,
        opencv::imgproc::INTER_CUBIC,
    )
    .unwrap();
    let mut out = Mat::default();
    opencv::imgproc::gaussian_blur(
        &big,
        &mut out,
        Size::new(0, 0),
        3.0,
        0.0,
        opencv::core::BORDER_REFLECT,
    )
    .unwrap();
    out
}

/// Renders markers over `background` (copied); returns the grey image (continuous rows) and the
/// ground-truth corners per marker.
pub fn render(
    intrinsics: &Intrinsics,
    background: &Mat,
    markers: &[SceneMarker],
    options: RenderOptions,
    seed: u64,
) -> (Vec<u8>, Vec<[[f64; 2]; 4]>) {
    let mut frame = background.try_clone().unwrap();
    let (w, h) = (frame.cols(), frame.rows());
    let [fx, fy] = intrinsics.focal_px();
    let [cx, cy] = intrinsics.principal_point_px();
    let k = Matrix3::new(fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0);
    let s = f64::from(options.supersample);
    let mut truths = Vec::new();
    for m in markers {
        truths.push(truth_corners(intrinsics, m));
        let cells = i32::from(m.family.bits_per_side()) + 2;
        let dict = opencv_dictionary(m.family).unwrap();
        let mut square = Mat::default();
        opencv::aruco::draw_marker(&dict, m.id as i32, cells * BITMAP_CELL_PX, &mut square, 1)
            .unwrap();
        if matches!(
            m.family,
            MarkerFamily::AprilTag16h5 | MarkerFamily::AprilTag25h9 | MarkerFamily::AprilTag36h11
        ) {
            // OpenCV 4 draws AprilTags turned by a half turn from the official images: print the
            // official tag, as users do (and as the detector's corner order assumes).
            let mut official = Mat::default();
            opencv::core::rotate(&square, &mut official, opencv::core::ROTATE_180).unwrap();
            square = official;
        }
        let q = options.quiet_zone_cells * BITMAP_CELL_PX;
        let mut bitmap = Mat::default();
        opencv::core::copy_make_border(
            &square,
            &mut bitmap,
            q,
            q,
            q,
            q,
            opencv::core::BORDER_CONSTANT,
            Scalar::all(255.0),
        )
        .unwrap();
        let b = f64::from(bitmap.cols());
        let scale = m.edge_mm / f64::from(cells * BITMAP_CELL_PX);
        // bitmap px -> marker plane (x right, y up as printed)
        let plane_from_bitmap = Matrix3::new(
            scale,
            0.0,
            scale * (0.5 - b / 2.0),
            0.0,
            -scale,
            scale * (b / 2.0 - 0.5),
            0.0,
            0.0,
            1.0,
        );
        let r = m.camera_from_marker.rotation.to_rotation_matrix();
        let t = m.camera_from_marker.translation.vector;
        let rt = Matrix3::from_columns(&[
            r.matrix().column(0).into_owned(),
            r.matrix().column(1).into_owned(),
            t,
        ]);
        let image_from_bitmap = k * rt * plane_from_bitmap;
        // Bounding box in the image.
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for (bx, by) in [
            (-0.5, -0.5),
            (b - 0.5, -0.5),
            (b - 0.5, b - 0.5),
            (-0.5, b - 0.5),
        ] {
            let p = image_from_bitmap * Vector3::new(bx, by, 1.0);
            let (u, v) = (p.x / p.z, p.y / p.z);
            x0 = x0.min(u);
            y0 = y0.min(v);
            x1 = x1.max(u);
            y1 = y1.max(v);
        }
        let rx0 = (x0.floor() as i32 - 2).max(0);
        let ry0 = (y0.floor() as i32 - 2).max(0);
        let rx1 = (x1.ceil() as i32 + 2).min(w - 1);
        let ry1 = (y1.ceil() as i32 + 2).min(h - 1);
        if rx1 <= rx0 || ry1 <= ry0 {
            continue;
        }
        let roi = Rect::new(rx0, ry0, rx1 - rx0 + 1, ry1 - ry0 + 1);
        let region = Mat::roi(&frame, roi).unwrap().try_clone().unwrap();
        let mut hi = Mat::default();
        opencv::imgproc::resize(
            &region,
            &mut hi,
            Size::new(
                roi.width * options.supersample,
                roi.height * options.supersample,
            ),
            0.0,
            0.0,
            opencv::imgproc::INTER_NEAREST,
        )
        .unwrap();
        let hi_from_image = Matrix3::new(
            s,
            0.0,
            (s - 1.0) / 2.0 - s * f64::from(rx0),
            0.0,
            s,
            (s - 1.0) / 2.0 - s * f64::from(ry0),
            0.0,
            0.0,
            1.0,
        );
        let hm = hi_from_image * image_from_bitmap;
        let hmat = Mat::from_slice_2d(&[
            [hm[(0, 0)], hm[(0, 1)], hm[(0, 2)]],
            [hm[(1, 0)], hm[(1, 1)], hm[(1, 2)]],
            [hm[(2, 0)], hm[(2, 1)], hm[(2, 2)]],
        ])
        .unwrap();
        let hi_size = hi.size().unwrap();
        opencv::imgproc::warp_perspective(
            &bitmap,
            &mut hi,
            &hmat,
            hi_size,
            opencv::imgproc::INTER_LINEAR,
            opencv::core::BORDER_TRANSPARENT,
            Scalar::all(0.0),
        )
        .unwrap();
        let mut low = Mat::default();
        opencv::imgproc::resize(
            &hi,
            &mut low,
            Size::new(roi.width, roi.height),
            0.0,
            0.0,
            opencv::imgproc::INTER_AREA,
        )
        .unwrap();
        let mut dst = Mat::roi_mut(&mut frame, roi).unwrap();
        low.copy_to(&mut dst).unwrap();
    }
    if options.blur_sigma > 0.0 {
        let mut blurred = Mat::default();
        opencv::imgproc::gaussian_blur(
            &frame,
            &mut blurred,
            Size::new(0, 0),
            options.blur_sigma,
            0.0,
            opencv::core::BORDER_REFLECT,
        )
        .unwrap();
        frame = blurred;
    }
    let mut data = frame.data_bytes().unwrap().to_vec();
    if options.noise_sigma > 0.0 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let normal = Normal::<f64>::new(0.0, options.noise_sigma).unwrap();
        for v in &mut data {
            *v = (f64::from(*v) + normal.sample(&mut rng))
                .round()
                .clamp(0.0, 255.0) as u8;
        }
    }
    (data, truths)
}

/// A pose looking at the marker from `distance_mm`, tilted by `tilt_deg` about x then y, with
/// the marker centre offset `(dx, dy)` mm in the camera frame.
pub fn marker_pose(
    distance_mm: f64,
    tilt_x_deg: f64,
    tilt_y_deg: f64,
    roll_deg: f64,
    dx: f64,
    dy: f64,
) -> Isometry3<f64> {
    // Marker +z points to the camera: rotate 180° about x (marker y up -> image y down).
    let facing = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
    let tilt = UnitQuaternion::from_euler_angles(
        tilt_x_deg.to_radians(),
        tilt_y_deg.to_radians(),
        roll_deg.to_radians(),
    );
    Isometry3::from_parts(Translation3::new(dx, dy, distance_mm), tilt * facing)
}

/// A one-marker body.
pub fn single_marker_body(name: &str, family: MarkerFamily, id: u32, edge_mm: f64) -> RigidBody {
    body(name, &[(family, id, edge_mm, Isometry3::identity())])
}

/// A body with markers at given poses.
pub fn body(name: &str, markers: &[(MarkerFamily, u32, f64, Isometry3<f64>)]) -> RigidBody {
    RigidBody {
        name: name.to_owned(),
        kind: BodyKind::Tool,
        tracking: TrackingPolicy::Drop,
        markers: markers
            .iter()
            .map(|(family, id, edge_mm, body_from_marker)| BodyMarker {
                marker: Marker {
                    name: format!("{name}-{id}"),
                    family: *family,
                    id: *id,
                    edge_mm: *edge_mm,
                },
                body_from_marker: *body_from_marker,
            })
            .collect(),
    }
}

/// HoloLens 2 photo-video camera, 1920x1080, 64.69° horizontal field of view.
pub fn hololens_1080p() -> Intrinsics {
    Intrinsics::from_horizontal_fov(1920, 1080, 64.69).unwrap()
}

/// A small camera for fast tests (same field of view).
pub fn small_camera(width: u32, height: u32) -> Intrinsics {
    Intrinsics::from_horizontal_fov(width, height, 64.69).unwrap()
}

/// Largest corner distance between two corner sets, px.
pub fn max_corner_error(a: &[[f64; 2]; 4], b: &[[f64; 2]; 4]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(p, q)| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt())
        .fold(0.0, f64::max)
}

/// Sum of squared corner distances, px².
pub fn corner_sq_error(a: &[[f64; 2]; 4], b: &[[f64; 2]; 4]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(p, q)| (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2))
        .sum()
}

/// Rotation angle between two poses (deg) and translation distance (mm).
pub fn pose_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    (
        a.rotation.angle_to(&b.rotation).to_degrees(),
        (a.translation.vector - b.translation.vector).norm(),
    )
}

pub fn point(x: f64, y: f64, z: f64) -> Point3<f64> {
    Point3::new(x, y, z)
}

/// The plain-OpenCV baseline: `detectMarkers` with `CORNER_REFINE_SUBPIX` on the full frame,
/// then `solvePnP(SOLVEPNP_IPPE_SQUARE)` per marker.
pub struct Baseline {
    dictionaries: Vec<(MarkerFamily, opencv::core::Ptr<opencv::aruco::Dictionary>)>,
    parameters: opencv::core::Ptr<opencv::aruco::DetectorParameters>,
}

/// One marker as the baseline sees it.
#[derive(Debug, Clone, Copy)]
pub struct BaselineMarker {
    pub family: MarkerFamily,
    pub id: u32,
    pub corners_px: [[f64; 2]; 4],
    pub camera_from_marker: Option<Isometry3<f64>>,
}

impl Baseline {
    pub fn new(families: &[MarkerFamily]) -> Self {
        let mut parameters = opencv::aruco::DetectorParameters::create().unwrap();
        parameters.set_corner_refinement_method(opencv::aruco::CORNER_REFINE_SUBPIX);
        Self {
            dictionaries: families
                .iter()
                .map(|f| (*f, opencv_dictionary(*f).unwrap()))
                .collect(),
            parameters,
        }
    }

    /// `edge_mm(family, id)`: the configured edge, `None` for markers not configured.
    pub fn frame(
        &self,
        data: &[u8],
        width: i32,
        height: i32,
        intrinsics: &Intrinsics,
        edge_mm: &dyn Fn(MarkerFamily, u32) -> Option<f64>,
    ) -> Vec<BaselineMarker> {
        use opencv::core::{Point2f, Point3f, Vector};
        let mat = Mat::new_rows_cols_with_data(height, width, data).unwrap();
        let [fx, fy] = intrinsics.focal_px();
        let [cx, cy] = intrinsics.principal_point_px();
        let k = Mat::from_slice_2d(&[[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]).unwrap();
        let mut out = Vec::new();
        for (family, dict) in &self.dictionaries {
            let mut corners = Vector::<Vector<Point2f>>::new();
            let mut ids = Vector::<i32>::new();
            let mut rejected = Vector::<Vector<Point2f>>::new();
            opencv::aruco::detect_markers(
                &mat,
                dict,
                &mut corners,
                &mut ids,
                &self.parameters,
                &mut rejected,
            )
            .unwrap();
            for (quad, id) in corners.iter().zip(ids.iter()) {
                let id = id as u32;
                let Some(edge) = edge_mm(*family, id) else {
                    continue;
                };
                let v = quad.to_vec();
                let corners_px = [0, 1, 2, 3].map(|i| [f64::from(v[i].x), f64::from(v[i].y)]);
                let obj: Vector<Point3f> = marker_object_points(edge)
                    .iter()
                    .map(|p| Point3f::new(p.x as f32, p.y as f32, p.z as f32))
                    .collect();
                let mut rvec = Mat::default();
                let mut tvec = Mat::default();
                let ok = opencv::calib3d::solve_pnp(
                    &obj,
                    &quad,
                    &k,
                    &Mat::default(),
                    &mut rvec,
                    &mut tvec,
                    false,
                    opencv::calib3d::SOLVEPNP_IPPE_SQUARE,
                )
                .unwrap_or(false);
                let camera_from_marker = ok.then(|| {
                    let r = [0, 1, 2].map(|i| *rvec.at::<f64>(i).unwrap());
                    let t = [0, 1, 2].map(|i| *tvec.at::<f64>(i).unwrap());
                    Isometry3::from_parts(
                        Translation3::new(t[0], t[1], t[2]),
                        UnitQuaternion::from_scaled_axis(Vector3::new(r[0], r[1], r[2])),
                    )
                });
                out.push(BaselineMarker {
                    family: *family,
                    id,
                    corners_px,
                    camera_from_marker,
                });
            }
        }
        out
    }
}

/// The 3-marker body of the accuracy test and the benchmark: three 50 mm
/// ArUco 4x4 markers (ids 10–12), two tilted ±15° about y.
pub fn three_marker_body() -> Vec<(MarkerFamily, u32, f64, Isometry3<f64>)> {
    let tilt = |deg: f64| UnitQuaternion::from_axis_angle(&Vector3::y_axis(), deg.to_radians());
    vec![
        (
            MarkerFamily::Aruco { bits: 4, count: 50 },
            10,
            50.0,
            Isometry3::from_parts(Translation3::new(-60.0, 0.0, 0.0), tilt(15.0)),
        ),
        (
            MarkerFamily::Aruco { bits: 4, count: 50 },
            11,
            50.0,
            Isometry3::from_parts(Translation3::new(60.0, 0.0, 0.0), tilt(-15.0)),
        ),
        (
            MarkerFamily::Aruco { bits: 4, count: 50 },
            12,
            50.0,
            Isometry3::from_parts(Translation3::new(0.0, 70.0, 10.0), tilt(0.0)),
        ),
    ]
}
