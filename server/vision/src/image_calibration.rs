//! Camera calibration from a set of still images of a chessboard or a ChArUco board (offline:
//! a lab's folder of photos), with what a person needs to judge the result.
//!
//! Method: Zhang's planar calibration as OpenCV 4.6 implements it (`calibrateCamera`:
//! closed-form start from the views' homographies, then Levenberg–Marquardt over intrinsics,
//! distortion and one pose per view). Board corners come from
//! - a chessboard: `findChessboardCorners` (adaptive threshold, normalised image, fast check)
//!   and `cornerSubPix` over an 11x11 window, as OpenCV's `samples/cpp/calibration.cpp` does;
//!   corner order is OpenCV's (row-major from the corner it finds first; the board is
//!   symmetric, so poses are defined up to that choice);
//! - a ChArUco board: [`CharucoDetector`] (markers, then corners interpolated between them),
//!   corner ids and the board frame as in OpenCV ≥ 4.6.
//!
//! What OpenCV leaves to the caller, done here:
//! - each image that cannot be used is refused with its reason (no board, too few corners,
//!   another size than the others), and the calibration goes on with the rest;
//! - per-view RMS and per-view board pose (`camera_from_board`, mm), so a bad view is visible;
//! - coverage: which cells of a grid over the image the corners fell in, the board's largest
//!   tilt from face-on and the spread of its tilt over the views. Views all (nearly) face-on
//!   leave the focal length unconstrained and are refused (below
//!   [`ImageCalibrationOptions::min_tilt_deg`]); views whose planes are nearly parallel
//!   constrain it only weakly (Zhang: a parallel plane adds no constraint) and are flagged
//!   with a [`CalibrationWarning`], as are low coverage, few views and a view far worse than
//!   the others;
//! - a reprojection RMS above [`ImageCalibrationOptions::max_rms_px`] is refused: the board is
//!   not flat, not the one described, or the images are blurred.
//!
//! Image decoding ([`decode_gray`]) takes bytes, not paths: this crate reads no files.

use std::str::FromStr;

use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};
use opencv::core::{Mat, Point2f, Point3f, Size, TermCriteria, Vector};
use opencv::prelude::*;
use surgnav_config::MarkerFamily;
use surgnav_core::camera::{Distortion, Intrinsics, RadialTangential};

use crate::camera_calibration::{
    CameraCalibrationError, CharucoBoardConfig, CharucoDetector, cv, read_camera, read_per_view,
};
use crate::image::{GrayImage, GrayImageView};

/// A printed chessboard, counted by its inner corners (OpenCV's pattern size).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChessboardConfig {
    /// Inner corners along a row.
    pub inner_cols: u32,
    /// Inner corners along a column.
    pub inner_rows: u32,
    /// Square edge, mm.
    pub square_mm: f64,
}

impl ChessboardConfig {
    /// Corner `index` (row-major) in the board frame, mm.
    pub fn corner_mm(&self, index: u32) -> Vector3<f64> {
        Vector3::new(
            f64::from(index % self.inner_cols) * self.square_mm,
            f64::from(index / self.inner_cols) * self.square_mm,
            0.0,
        )
    }
}

/// The board a set of images shows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CalibrationTarget {
    Chessboard(ChessboardConfig),
    Charuco(CharucoBoardConfig),
}

impl CalibrationTarget {
    /// Corners on the whole board.
    pub fn corner_count(&self) -> u32 {
        match self {
            CalibrationTarget::Chessboard(c) => c.inner_cols * c.inner_rows,
            CalibrationTarget::Charuco(c) => c.corner_count(),
        }
    }
}

/// Why a board description was not understood.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error(
    "board {spec:?}: {reason} (expected charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT or chessboard:COLSxROWS:SQUARE_MM)"
)]
pub struct TargetSpecError {
    pub spec: String,
    pub reason: String,
}

impl FromStr for CalibrationTarget {
    type Err = TargetSpecError;

    /// `charuco:5x7:40:20:DICT_6X6_250` (squares, square and marker edge in mm, dictionary by
    /// OpenCV's or the configuration's name) or `chessboard:9x6:25` (inner corners, square mm).
    fn from_str(spec: &str) -> Result<Self, Self::Err> {
        let fail = |reason: String| TargetSpecError {
            spec: spec.to_owned(),
            reason,
        };
        let parts: Vec<&str> = spec.split(':').collect();
        let size = |s: &str| -> Result<(u32, u32), TargetSpecError> {
            let (a, b) = s
                .split_once(['x', 'X'])
                .ok_or_else(|| fail(format!("size {s:?} is not COLSxROWS")))?;
            let n = |v: &str| {
                v.parse::<u32>()
                    .map_err(|_| fail(format!("{v:?} in {s:?} is not a whole number")))
            };
            Ok((n(a)?, n(b)?))
        };
        let mm = |what: &str, s: &str| -> Result<f64, TargetSpecError> {
            match s.parse::<f64>() {
                Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
                _ => Err(fail(format!("{what} {s:?} is not a positive length in mm"))),
            }
        };
        match parts.as_slice() {
            ["chessboard", dims, square] => {
                let (inner_cols, inner_rows) = size(dims)?;
                if inner_cols < 2 || inner_rows < 2 || inner_cols == inner_rows {
                    return Err(fail(format!(
                        "{inner_cols}x{inner_rows} inner corners: at least 2 each, and unequal (a square pattern has no defined orientation)"
                    )));
                }
                Ok(CalibrationTarget::Chessboard(ChessboardConfig {
                    inner_cols,
                    inner_rows,
                    square_mm: mm("square", square)?,
                }))
            }
            ["charuco", dims, square, marker, dictionary] => {
                let (squares_x, squares_y) = size(dims)?;
                let family = family_named(dictionary)
                    .ok_or_else(|| fail(format!("unknown dictionary {dictionary:?}")))?;
                let config = CharucoBoardConfig {
                    squares_x,
                    squares_y,
                    square_mm: mm("square", square)?,
                    marker_mm: mm("marker", marker)?,
                    family,
                };
                // The detector's own checks (sizes, marker < square, dictionary size).
                CharucoDetector::new(config).map_err(|e| fail(e.to_string()))?;
                Ok(CalibrationTarget::Charuco(config))
            }
            [kind, ..] if *kind != "charuco" && *kind != "chessboard" => {
                Err(fail(format!("unknown board kind {kind:?}")))
            }
            _ => Err(fail(format!("{} fields", parts.len()))),
        }
    }
}

/// A marker family by OpenCV's name (`DICT_6X6_250`) or the configuration's (`aruco_6x6_250`).
pub fn family_named(name: &str) -> Option<MarkerFamily> {
    MarkerFamily::from_config_name(&name.to_ascii_lowercase()).or_else(|| {
        MarkerFamily::all()
            .into_iter()
            .find(|f| f.opencv_name().eq_ignore_ascii_case(name))
    })
}

/// A board's corners found in one image.
#[derive(Debug, Clone, PartialEq)]
pub struct TargetView {
    /// Corner ids: ChArUco corner ids, or a chessboard's row-major index.
    pub corner_ids: Vec<u32>,
    /// The corners in the board frame, mm.
    pub corners_mm: Vec<Vector3<f64>>,
    /// Their image positions, px (pixel centres at integers, as seen: distorted).
    pub corners_px: Vec<[f64; 2]>,
    /// ChArUco markers found (none for a chessboard).
    pub markers_found: Option<usize>,
    pub image_width: u32,
    pub image_height: u32,
}

/// Finds a [`CalibrationTarget`] in grey images.
#[derive(Debug)]
pub struct TargetDetector {
    target: CalibrationTarget,
    charuco: Option<CharucoDetector>,
}

impl TargetDetector {
    /// # Errors
    /// [`CameraCalibrationError::BadBoard`] for a board that cannot be made.
    pub fn new(target: CalibrationTarget) -> Result<Self, CameraCalibrationError> {
        let charuco = match target {
            CalibrationTarget::Charuco(c) => Some(CharucoDetector::new(c)?),
            CalibrationTarget::Chessboard(c) => {
                if c.inner_cols < 2
                    || c.inner_rows < 2
                    || c.square_mm.is_nan()
                    || c.square_mm <= 0.0
                {
                    return Err(CameraCalibrationError::BadBoard {
                        reason: format!(
                            "chessboard {}x{} inner corners, square {} mm",
                            c.inner_cols, c.inner_rows, c.square_mm
                        ),
                    });
                }
                None
            }
        };
        Ok(Self { target, charuco })
    }

    pub fn target(&self) -> CalibrationTarget {
        self.target
    }

    /// The board's corners in `image`.
    ///
    /// # Errors
    /// [`CameraCalibrationError::NoBoard`] (chessboard: not every inner corner found, as
    /// OpenCV's detector needs the whole pattern), and the ChArUco detector's refusals.
    pub fn detect(&self, image: &GrayImageView<'_>) -> Result<TargetView, CameraCalibrationError> {
        match (&self.target, &self.charuco) {
            (CalibrationTarget::Charuco(board), Some(detector)) => {
                let view = detector.detect(image)?;
                let corners_mm = view
                    .corner_ids
                    .iter()
                    .filter_map(|&id| board.corner_mm(id))
                    .collect();
                Ok(TargetView {
                    corner_ids: view.corner_ids,
                    corners_mm,
                    corners_px: view.corners_px,
                    markers_found: Some(view.markers_found),
                    image_width: view.image_width,
                    image_height: view.image_height,
                })
            }
            (CalibrationTarget::Chessboard(board), _) => detect_chessboard(board, image),
            (CalibrationTarget::Charuco(_), None) => Err(CameraCalibrationError::BadBoard {
                reason: "ChArUco detector missing".to_owned(),
            }),
        }
    }
}

fn detect_chessboard(
    board: &ChessboardConfig,
    image: &GrayImageView<'_>,
) -> Result<TargetView, CameraCalibrationError> {
    let mat = image
        .copy_to_mat(image.full_rect())
        .map_err(cv("copying the image"))?;
    let pattern = Size::new(board.inner_cols as i32, board.inner_rows as i32);
    let mut corners = Vector::<Point2f>::new();
    let found = opencv::calib3d::find_chessboard_corners(
        &mat,
        pattern,
        &mut corners,
        opencv::calib3d::CALIB_CB_ADAPTIVE_THRESH
            | opencv::calib3d::CALIB_CB_NORMALIZE_IMAGE
            | opencv::calib3d::CALIB_CB_FAST_CHECK,
    )
    .map_err(cv("finding the chessboard"))?;
    let expected = (board.inner_cols * board.inner_rows) as usize;
    if !found || corners.len() != expected {
        return Err(CameraCalibrationError::NoBoard {
            dictionary: format!(
                "chessboard with {}x{} inner corners",
                board.inner_cols, board.inner_rows
            ),
        });
    }
    let criteria = TermCriteria::new(
        opencv::core::TermCriteria_COUNT + opencv::core::TermCriteria_EPS,
        30,
        0.01,
    )
    .map_err(cv("making the criteria"))?;
    opencv::imgproc::corner_sub_pix(
        &mat,
        &mut corners,
        Size::new(11, 11),
        Size::new(-1, -1),
        criteria,
    )
    .map_err(cv("refining the chessboard corners"))?;
    let n = expected as u32;
    Ok(TargetView {
        corner_ids: (0..n).collect(),
        corners_mm: (0..n).map(|i| board.corner_mm(i)).collect(),
        corners_px: corners
            .iter()
            .map(|p| [f64::from(p.x), f64::from(p.y)])
            .collect(),
        markers_found: None,
        image_width: image.width(),
        image_height: image.height(),
    })
}

/// Decodes an image file's bytes (JPEG, PNG, BMP, TIFF, … as OpenCV reads them) to grey.
///
/// # Errors
/// [`CameraCalibrationError::OpenCv`] when the bytes are not an image.
pub fn decode_gray(bytes: &[u8]) -> Result<GrayImage, CameraCalibrationError> {
    let buffer = Vector::<u8>::from_slice(bytes);
    let mat = opencv::imgcodecs::imdecode(&buffer, opencv::imgcodecs::IMREAD_GRAYSCALE)
        .map_err(cv("decoding the image"))?;
    if mat.empty() || mat.typ() != opencv::core::CV_8UC1 {
        return Err(CameraCalibrationError::OpenCv {
            what: "decoding the image",
            message: "not an image OpenCV can read".to_owned(),
        });
    }
    let (w, h) = (mat.cols() as u32, mat.rows() as u32);
    let mat = if mat.is_continuous() {
        mat
    } else {
        mat.try_clone().map_err(cv("copying the image"))?
    };
    let data = mat.data_bytes().map_err(cv("reading the pixels"))?.to_vec();
    GrayImage::new(w, h, data).map_err(|e| CameraCalibrationError::OpenCv {
        what: "decoding the image",
        message: e.to_string(),
    })
}

/// The lens model fitted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LensModel {
    /// No distortion (an already rectified stream).
    Pinhole,
    /// `k1 k2 p1 p2` (`k3` fixed at 0): for few views or a narrow lens.
    RadialTangential4,
    /// `k1 k2 p1 p2 k3`: OpenCV's default.
    RadialTangential5,
    /// `k1 k2 p1 p2 k3 k4 k5 k6`: OpenCV's rational model, for wide lenses with many views.
    Rational,
}

/// How images are judged and calibrated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageCalibrationOptions {
    pub model: LensModel,
    /// Square pixels: `fx = fy` (OpenCV's `CALIB_FIX_ASPECT_RATIO` with ratio 1).
    pub fix_aspect_ratio: bool,
    /// Fewest corners for a view to be used. Default 6.
    pub min_corners: usize,
    /// Fewest usable views. Default 4: calibrations from 4 views are published (OpenCV's ChArUco
    /// tutorial), though 10 or more pin the focal length far better.
    pub min_views: usize,
    /// Largest accepted reprojection RMS, px. Default 0.6: a flat printed board on a sharp
    /// sensor gives 0.1–0.4 px (OpenCV's sample chessboard gives 0.39); above this the board is
    /// not flat, not the one described, or the images blurred.
    pub max_rms_px: f64,
    /// The board must be tilted at least this far from face-on in one view, degrees.
    /// Default 10°: face-on views leave the focal length unconstrained.
    pub min_tilt_deg: f64,
    /// Below this spread of the board's normals over the views, degrees, the result is flagged
    /// as weakly constrained. Default 10°.
    pub warn_tilt_spread_deg: f64,
    /// Below this fraction of grid cells covered the result is flagged (distortion is
    /// extrapolated where no corner fell). Default 0.5.
    pub warn_coverage: f64,
    /// Fewer views than this are flagged. Default 10.
    pub warn_views: usize,
    /// A view whose RMS exceeds this factor times the median is flagged. Default 3.
    pub warn_outlier_factor: f64,
    /// Coverage grid over the image, cells. Default 4 x 3.
    pub grid_cols: u32,
    pub grid_rows: u32,
}

impl Default for ImageCalibrationOptions {
    fn default() -> Self {
        Self {
            model: LensModel::RadialTangential5,
            fix_aspect_ratio: false,
            min_corners: 6,
            min_views: 4,
            max_rms_px: 0.6,
            min_tilt_deg: 10.0,
            warn_tilt_spread_deg: 10.0,
            warn_coverage: 0.5,
            warn_views: 10,
            warn_outlier_factor: 3.0,
            grid_cols: 4,
            grid_rows: 3,
        }
    }
}

/// An image that was not used, and why.
#[derive(Debug, Clone, PartialEq)]
pub struct RefusedView {
    pub name: String,
    pub reason: CameraCalibrationError,
}

/// A view used in the calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibratedView {
    pub name: String,
    pub corners: usize,
    /// RMS reprojection error of this view's corners, px.
    pub rms_px: f64,
    /// The board's pose: `camera_from_board * point_in_board_mm = point_in_camera_mm`.
    pub camera_from_board: Isometry3<f64>,
    /// Angle between the board's normal and the camera's axis, degrees.
    pub tilt_deg: f64,
}

/// Where the corners fell in the image, and how much the views' tilts differ.
#[derive(Debug, Clone, PartialEq)]
pub struct Coverage {
    pub grid_cols: u32,
    pub grid_rows: u32,
    /// Row-major `grid_rows x grid_cols`: whether a used corner fell in the cell.
    pub covered_cells: Vec<bool>,
    /// Fraction of cells covered.
    pub fraction: f64,
    /// The board's largest tilt from face-on over the views, degrees.
    pub max_tilt_deg: f64,
    /// Largest angle between two views' board normals, degrees.
    pub tilt_spread_deg: f64,
}

/// The result of [`calibrate_images`].
#[derive(Debug, Clone, PartialEq)]
pub struct ImageCalibration {
    pub intrinsics: Intrinsics,
    pub model: LensModel,
    pub fix_aspect_ratio: bool,
    /// RMS reprojection error over every corner used, px (OpenCV's figure).
    pub rms_px: f64,
    /// Standard deviations of `fx fy cx cy`, px (OpenCV's, from the Jacobian).
    pub intrinsics_std_px: [f64; 4],
    /// The views used, in the order given.
    pub views: Vec<CalibratedView>,
    /// The views refused before calibrating, in the order given.
    pub refused: Vec<RefusedView>,
    pub coverage: Coverage,
    /// What makes the result less trustworthy than its RMS suggests.
    pub warnings: Vec<CalibrationWarning>,
}

/// A weakness of a calibration that is not a reason to refuse it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrationWarning {
    #[error(
        "the board's planes differ by at most {spread_deg:.1}° between views: the focal length is weakly constrained (add views with the board turned other ways)"
    )]
    NearlyParallelViews { spread_deg: f64 },
    #[error(
        "corners fell in {covered_pct:.0}% of the image grid: distortion near the edges is extrapolated (add views with the board near the edges and corners)",
        covered_pct = .fraction * 100.0
    )]
    LowCoverage { fraction: f64 },
    #[error("only {views} views: 10 or more pin the focal length and distortion far better")]
    FewViews { views: usize },
    #[error(
        "view {name}: {rms_px:.2} px RMS, {factor:.1}x the median {median_px:.2} px (blur or a misdetected corner?)"
    )]
    OutlierView {
        name: String,
        rms_px: f64,
        median_px: f64,
        factor: f64,
    },
}

/// A named image's detection, as offered to [`calibrate_images`].
pub type NamedDetection = (String, Result<TargetView, CameraCalibrationError>);

/// Calibrates from named detections (see the module docs). Views that fail detection, have
/// fewer than `min_corners` corners or another size than the first usable view are refused
/// and listed; the rest are calibrated together.
///
/// # Errors
/// [`CameraCalibrationError::TooFewViews`], [`CameraCalibrationError::NoTiltedView`],
/// [`CameraCalibrationError::HighReprojection`], or an OpenCV failure.
pub fn calibrate_images(
    detections: Vec<NamedDetection>,
    options: &ImageCalibrationOptions,
) -> Result<ImageCalibration, CameraCalibrationError> {
    let mut used: Vec<(String, TargetView)> = Vec::new();
    let mut refused = Vec::new();
    let mut size: Option<(u32, u32)> = None;
    for (name, detection) in detections {
        let view = match detection {
            Ok(v) => v,
            Err(reason) => {
                refused.push(RefusedView { name, reason });
                continue;
            }
        };
        if view.corner_ids.len() < options.min_corners {
            refused.push(RefusedView {
                name,
                reason: CameraCalibrationError::TooFewCorners {
                    found: view.corner_ids.len(),
                    required: options.min_corners,
                },
            });
            continue;
        }
        let this = (view.image_width, view.image_height);
        match size {
            Some((w, h)) if this != (w, h) => {
                refused.push(RefusedView {
                    name,
                    reason: CameraCalibrationError::ImageSize {
                        width: this.0,
                        height: this.1,
                        expected_width: w,
                        expected_height: h,
                    },
                });
                continue;
            }
            _ => size = Some(this),
        }
        used.push((name, view));
    }
    let (Some((width, height)), true) = (size, used.len() >= options.min_views.max(1)) else {
        return Err(CameraCalibrationError::TooFewViews {
            have: used.len(),
            required: options.min_views.max(1),
        });
    };
    let fit = run_opencv(&used, width, height, options)?;
    let views: Vec<CalibratedView> = used
        .iter()
        .zip(&fit.poses)
        .zip(&fit.per_view_rms)
        .map(|(((name, view), pose), rms)| CalibratedView {
            name: name.clone(),
            corners: view.corner_ids.len(),
            rms_px: *rms,
            camera_from_board: *pose,
            tilt_deg: normal_in_camera(pose).angle(&-Vector3::z()).to_degrees(),
        })
        .collect();
    let coverage = coverage(&used, &fit.poses, width, height, options);
    if coverage.max_tilt_deg < options.min_tilt_deg {
        return Err(CameraCalibrationError::NoTiltedView {
            max_tilt_deg: coverage.max_tilt_deg,
            required_deg: options.min_tilt_deg,
        });
    }
    if !fit.rms.is_finite() || fit.rms > options.max_rms_px {
        let mut worst: Vec<(usize, f64)> = fit.per_view_rms.iter().copied().enumerate().collect();
        worst.sort_by(|a, b| b.1.total_cmp(&a.1));
        return Err(CameraCalibrationError::HighReprojection {
            rms_px: fit.rms,
            max_px: options.max_rms_px,
            worst_views: worst.iter().take(3).map(|(i, _)| *i).collect(),
        });
    }
    let warnings = warnings(&views, &coverage, options);
    Ok(ImageCalibration {
        intrinsics: fit.intrinsics,
        model: options.model,
        fix_aspect_ratio: options.fix_aspect_ratio,
        rms_px: fit.rms,
        intrinsics_std_px: fit.std,
        views,
        refused,
        coverage,
        warnings,
    })
}

fn warnings(
    views: &[CalibratedView],
    coverage: &Coverage,
    options: &ImageCalibrationOptions,
) -> Vec<CalibrationWarning> {
    let mut out = Vec::new();
    if coverage.tilt_spread_deg < options.warn_tilt_spread_deg {
        out.push(CalibrationWarning::NearlyParallelViews {
            spread_deg: coverage.tilt_spread_deg,
        });
    }
    if coverage.fraction < options.warn_coverage {
        out.push(CalibrationWarning::LowCoverage {
            fraction: coverage.fraction,
        });
    }
    if views.len() < options.warn_views {
        out.push(CalibrationWarning::FewViews { views: views.len() });
    }
    let mut sorted: Vec<f64> = views.iter().map(|v| v.rms_px).collect();
    sorted.sort_by(f64::total_cmp);
    let median_px = sorted.get(sorted.len() / 2).copied().unwrap_or(0.0);
    for v in views {
        if median_px > 0.0 && v.rms_px > options.warn_outlier_factor * median_px {
            out.push(CalibrationWarning::OutlierView {
                name: v.name.clone(),
                rms_px: v.rms_px,
                median_px,
                factor: v.rms_px / median_px,
            });
        }
    }
    out
}

/// The board's normal (its +z, out of the printed face towards the camera when seen) in the
/// camera frame. OpenCV's board frames have +z into the board, so the face normal is −z.
fn normal_in_camera(camera_from_board: &Isometry3<f64>) -> Vector3<f64> {
    camera_from_board.rotation * -Vector3::z()
}

fn coverage(
    used: &[(String, TargetView)],
    poses: &[Isometry3<f64>],
    width: u32,
    height: u32,
    options: &ImageCalibrationOptions,
) -> Coverage {
    let (cols, rows) = (options.grid_cols.max(1), options.grid_rows.max(1));
    let mut covered = vec![false; (cols * rows) as usize];
    for (_, view) in used {
        for p in &view.corners_px {
            let col = ((p[0] / f64::from(width) * f64::from(cols)).floor() as i64)
                .clamp(0, i64::from(cols) - 1);
            let row = ((p[1] / f64::from(height) * f64::from(rows)).floor() as i64)
                .clamp(0, i64::from(rows) - 1);
            covered[(row * i64::from(cols) + col) as usize] = true;
        }
    }
    let normals: Vec<Vector3<f64>> = poses.iter().map(normal_in_camera).collect();
    let mut spread = 0.0_f64;
    for (i, a) in normals.iter().enumerate() {
        for b in &normals[i + 1..] {
            spread = spread.max(a.angle(b).to_degrees());
        }
    }
    Coverage {
        grid_cols: cols,
        grid_rows: rows,
        fraction: covered.iter().filter(|&&c| c).count() as f64 / covered.len() as f64,
        covered_cells: covered,
        max_tilt_deg: normals
            .iter()
            .map(|n| n.angle(&-Vector3::z()).to_degrees())
            .fold(0.0, f64::max),
        tilt_spread_deg: spread,
    }
}

struct Fit {
    rms: f64,
    per_view_rms: Vec<f64>,
    poses: Vec<Isometry3<f64>>,
    intrinsics: Intrinsics,
    std: [f64; 4],
}

fn run_opencv(
    used: &[(String, TargetView)],
    width: u32,
    height: u32,
    options: &ImageCalibrationOptions,
) -> Result<Fit, CameraCalibrationError> {
    let mut object = Vector::<Vector<Point3f>>::new();
    let mut image = Vector::<Vector<Point2f>>::new();
    for (_, view) in used {
        object.push(
            view.corners_mm
                .iter()
                .map(|p| Point3f::new(p.x as f32, p.y as f32, p.z as f32))
                .collect(),
        );
        image.push(
            view.corners_px
                .iter()
                .map(|p| Point2f::new(p[0] as f32, p[1] as f32))
                .collect(),
        );
    }
    let mut flags = match options.model {
        LensModel::Pinhole => {
            opencv::calib3d::CALIB_FIX_K1
                | opencv::calib3d::CALIB_FIX_K2
                | opencv::calib3d::CALIB_FIX_K3
                | opencv::calib3d::CALIB_ZERO_TANGENT_DIST
        }
        LensModel::RadialTangential4 => opencv::calib3d::CALIB_FIX_K3,
        LensModel::RadialTangential5 => 0,
        LensModel::Rational => opencv::calib3d::CALIB_RATIONAL_MODEL,
    };
    if options.fix_aspect_ratio {
        flags |= opencv::calib3d::CALIB_FIX_ASPECT_RATIO;
    }
    // Without an intrinsic guess OpenCV starts from the views' homographies and, with a fixed
    // aspect ratio, keeps the ratio of this matrix's fx/fy: 1.
    let mut k = Mat::from_slice_2d(&[[1.0_f64, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        .map_err(cv("building the camera matrix"))?;
    let coefficients = if options.model == LensModel::Rational {
        8
    } else {
        5
    };
    let mut d = Mat::from_slice(&vec![0.0_f64; coefficients])
        .and_then(|m| m.try_clone())
        .map_err(cv("building the distortion vector"))?;
    let mut rvecs = Vector::<Mat>::new();
    let mut tvecs = Vector::<Mat>::new();
    let mut std_in = Mat::default();
    let mut std_ex = Mat::default();
    let mut per_view = Mat::default();
    let criteria = TermCriteria::new(
        opencv::core::TermCriteria_COUNT + opencv::core::TermCriteria_EPS,
        100,
        f64::EPSILON,
    )
    .map_err(cv("making the criteria"))?;
    let rms = opencv::calib3d::calibrate_camera_extended(
        &object,
        &image,
        Size::new(width as i32, height as i32),
        &mut k,
        &mut d,
        &mut rvecs,
        &mut tvecs,
        &mut std_in,
        &mut std_ex,
        &mut per_view,
        flags,
        criteria,
    )
    .map_err(cv("calibrating"))?;
    let coefficients = match options.model {
        LensModel::Rational => 8,
        _ => 5,
    };
    let camera = read_camera(&k, &d, coefficients)?;
    let distortion = match options.model {
        LensModel::Pinhole => Distortion::None,
        _ => Distortion::RadialTangential(RadialTangential::from_opencv(&camera.coefficients)?),
    };
    let intrinsics = Intrinsics::new(
        width,
        height,
        camera.focal_px,
        camera.principal_point_px,
        distortion,
    )?;
    let per_view_rms = read_per_view(&per_view)?;
    let mut poses = Vec::new();
    for (r, t) in rvecs.iter().zip(tvecs.iter()) {
        let v = |m: &Mat, i: i32| m.at::<f64>(i).copied().map_err(cv("reading a pose"));
        let rotation = Rotation3::new(Vector3::new(v(&r, 0)?, v(&r, 1)?, v(&r, 2)?));
        poses.push(Isometry3::from_parts(
            Translation3::new(v(&t, 0)?, v(&t, 1)?, v(&t, 2)?),
            UnitQuaternion::from_rotation_matrix(&rotation),
        ));
    }
    let mut std = [0.0; 4];
    for (i, s) in std.iter_mut().enumerate() {
        *s = std_in.at::<f64>(i as i32).copied().unwrap_or(f64::NAN);
    }
    if options.fix_aspect_ratio {
        // fx is fy times the fixed ratio: OpenCV reports 0 for the parameter it did not fit.
        std[0] = std[1];
    }
    Ok(Fit {
        rms,
        per_view_rms,
        poses,
        intrinsics,
        std,
    })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn check(spec: &str, expected: Result<CalibrationTarget, &str>) {
        let got = spec.parse::<CalibrationTarget>();
        match (got, expected) {
            (Ok(g), Ok(e)) => assert_eq!(g, e, "{spec}"),
            (Err(g), Err(says)) => assert!(g.to_string().contains(says), "{spec}: {g}"),
            (g, e) => panic!("{spec}: got {g:?}, expected {e:?}"),
        }
    }

    #[test]
    fn board_descriptions_parse_and_bad_ones_say_what_is_wrong() {
        check(
            "chessboard:9x6:25",
            Ok(CalibrationTarget::Chessboard(ChessboardConfig {
                inner_cols: 9,
                inner_rows: 6,
                square_mm: 25.0,
            })),
        );
        let charuco = Ok(CalibrationTarget::Charuco(CharucoBoardConfig {
            squares_x: 5,
            squares_y: 7,
            square_mm: 40.0,
            marker_mm: 20.0,
            family: MarkerFamily::Aruco {
                bits: 6,
                count: 250,
            },
        }));
        check("charuco:5x7:40:20:DICT_6X6_250", charuco);
        check("charuco:5x7:40:20:aruco_6x6_250", charuco);
        check("chessboard:9x6", Err("2 fields"));
        check("chessboard:9by6:25", Err("is not COLSxROWS"));
        check("chessboard:9x6:-3", Err("not a positive length"));
        check("chessboard:6x6:25", Err("unequal"));
        check("charuco:5x7:40:20:DICT_9X9_1", Err("unknown dictionary"));
        check("charuco:5x7:20:40:DICT_6X6_250", Err("0 < marker < square"));
        check("circles:4x11:20", Err("unknown board kind"));
    }

    #[test]
    fn bytes_that_are_not_an_image_are_refused() {
        assert!(matches!(
            decode_gray(b"not an image"),
            Err(CameraCalibrationError::OpenCv { .. })
        ));
    }
}
