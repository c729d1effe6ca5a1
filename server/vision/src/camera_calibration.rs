//! Headset camera calibration from a printed ChArUco board.
//!
//! Method: OpenCV's ChArUco pipeline (contrib `aruco`, OpenCV 4.6): markers by
//! `detectMarkers`, chessboard corners by `interpolateCornersCharuco` (local homographies from
//! the markers, then `cornerSubPix`), and Zhang's calibration with Levenberg–Marquardt by
//! `calibrateCameraCharuco` (`k1 k2 p1 p2`, `k3` fixed at 0: a few dozen views of one board do
//! not pin a sixth-order term; started from the headset's own intrinsics).
//!
//! Around it, what OpenCV leaves to the caller:
//! - [`CharucoDetector`] refuses a frame without the configured board, and names markers of the
//!   board's dictionary that the board does not have (another board in view).
//! - [`ViewCollector`] keeps views from the live stream and guides the wearer: which cells of a
//!   coarse grid over the image the board has covered, which tilts (board face turned left,
//!   right, up, down, from a pose with the headset's intrinsics) are still missing. It refuses a
//!   view with too few corners or too like one it has.
//! - [`ViewCollector::calibrate`] refuses too few views, too little coverage or tilt (a planar
//!   target needs non-parallel views), and a high reprojection error: views more than a factor
//!   above the median error are dropped once (a bad detection, motion blur), and if the RMS is
//!   still high the board is not flat or not the configured one.
//!
//! Nothing here mutates a calibration in force: results are returned, refusals are errors.

use nalgebra::{Rotation3, Vector3};
use opencv::core::{Mat, Point2f, Point3f, Ptr, Size, TermCriteria, Vector};
use opencv::prelude::*;
use surgnav_config::MarkerFamily;
use surgnav_core::camera::{Distortion, Intrinsics, IntrinsicsError, RadialTangential};
use thiserror::Error;

use crate::detect::opencv_dictionary;
use crate::image::GrayImageView;

/// What OpenCV 4's ChArUco corner interpolation adds to every corner, px: its corners come
/// out half a pixel right of and below the pixel-centre-at-integer convention (OpenCV 5
/// fixed it in `charuco_detector.cpp`; measured here on OpenCV's own ChArUco photos against
/// OpenCV 5.1's corners: +0.50 px in x and y, spread 0.02 px, see
/// `tests/real_calibration.rs`). Subtracted so corners follow the project's convention.
pub(crate) fn charuco_corner_offset_px() -> f64 {
    if opencv::core::get_version_major() >= 5 {
        0.0
    } else {
        0.5
    }
}

/// The ChArUco board the application prints.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CharucoBoardConfig {
    pub squares_x: u32,
    pub squares_y: u32,
    /// Square edge, mm.
    pub square_mm: f64,
    /// Marker edge, mm.
    pub marker_mm: f64,
    /// The markers' dictionary (an ArUco family).
    pub family: MarkerFamily,
}

impl CharucoBoardConfig {
    /// Markers on the board (ids `0..count`).
    pub fn marker_count(&self) -> u32 {
        (self.squares_x * self.squares_y) / 2
    }

    /// Chessboard corners (`(nx − 1)·(ny − 1)`).
    pub fn corner_count(&self) -> u32 {
        self.squares_x.saturating_sub(1) * self.squares_y.saturating_sub(1)
    }

    /// Corner `id` in the board frame (OpenCV's object frame), mm.
    pub fn corner_mm(&self, id: u32) -> Option<Vector3<f64>> {
        let nx = self.squares_x.checked_sub(1)?;
        if id >= self.corner_count() || nx == 0 {
            return None;
        }
        Some(Vector3::new(
            f64::from(id % nx + 1) * self.square_mm,
            f64::from(id / nx + 1) * self.square_mm,
            0.0,
        ))
    }
}

/// Why a frame, a view or a calibration was refused.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CameraCalibrationError {
    #[error("OpenCV failed {what}: {message}")]
    OpenCv { what: &'static str, message: String },
    #[error("invalid board: {reason}")]
    BadBoard { reason: String },
    #[error("no marker of the calibration board ({dictionary}) in view")]
    NoBoard { dictionary: String },
    #[error(
        "markers {foreign_ids:?} of {dictionary} are not on the configured {squares_x}x{squares_y} board (ids 0..{marker_count}): another board is in view"
    )]
    WrongBoard {
        dictionary: String,
        foreign_ids: Vec<u32>,
        squares_x: u32,
        squares_y: u32,
        marker_count: u32,
    },
    #[error(
        "only {found} board corners found, {required} required: bring more of the board into view"
    )]
    TooFewCorners { found: usize, required: usize },
    #[error(
        "the view is too like view {similar_to} (corners moved {mean_motion_px:.1} px on average, {required_px} px required): look from elsewhere"
    )]
    TooSimilar {
        similar_to: usize,
        mean_motion_px: f64,
        required_px: f64,
    },
    #[error(
        "the image is {width}x{height} px, the calibration is for {expected_width}x{expected_height}"
    )]
    ImageSize {
        width: u32,
        height: u32,
        expected_width: u32,
        expected_height: u32,
    },
    #[error("{have} views collected, {required} required")]
    TooFewViews { have: usize, required: usize },
    #[error("the board covered {covered_pct:.0}% of the image grid, {required_pct:.0}% required: show it near the edges and corners", covered_pct = .covered * 100.0, required_pct = .required * 100.0)]
    InsufficientCoverage { covered: f64, required: f64 },
    #[error(
        "tilts still missing: {missing:?} (turn the board, or the head, so its face points that way)"
    )]
    MissingTilts { missing: Vec<Tilt> },
    #[error(
        "reprojection error {rms_px:.2} px RMS > {max_px} px (worst views {worst_views:?}): the board is not flat or not the configured one"
    )]
    HighReprojection {
        rms_px: f64,
        max_px: f64,
        worst_views: Vec<usize>,
    },
    #[error(
        "the board is tilted at most {max_tilt_deg:.1}° from face-on in every view, {required_deg}° required in one at least: face-on views leave the focal length unconstrained; photograph it turned left, right, up and down"
    )]
    NoTiltedView {
        max_tilt_deg: f64,
        required_deg: f64,
    },
    #[error("calibration gave invalid intrinsics: {0}")]
    Intrinsics(#[from] IntrinsicsError),
}

pub(crate) fn cv(what: &'static str) -> impl Fn(opencv::Error) -> CameraCalibrationError {
    move |e| CameraCalibrationError::OpenCv {
        what,
        message: e.to_string(),
    }
}

/// The camera an OpenCV calibration returned.
pub(crate) struct CalibratedCamera {
    pub focal_px: [f64; 2],
    pub principal_point_px: [f64; 2],
    /// In OpenCV's order.
    pub coefficients: Vec<f64>,
}

/// Reads focal lengths and principal point from the camera matrix `k` (px), and the first
/// `max_coefficients` distortion coefficients of `d`, padded with zeros to that many.
pub(crate) fn read_camera(
    k: &Mat,
    d: &Mat,
    max_coefficients: usize,
) -> Result<CalibratedCamera, CameraCalibrationError> {
    let at = |r: i32, c: i32| -> Result<f64, CameraCalibrationError> {
        k.at_2d::<f64>(r, c)
            .copied()
            .map_err(cv("reading the camera matrix"))
    };
    let focal_px = [at(0, 0)?, at(1, 1)?];
    let principal_point_px = [at(0, 2)?, at(1, 2)?];
    let mut coefficients = Vec::new();
    for i in 0..(d.total()).min(max_coefficients) {
        coefficients.push(*d.at::<f64>(i as i32).map_err(cv("reading distortion"))?);
    }
    coefficients.resize(max_coefficients, 0.0);
    Ok(CalibratedCamera {
        focal_px,
        principal_point_px,
        coefficients,
    })
}

/// The per-view reprojection errors an OpenCV calibration returned (px).
pub(crate) fn read_per_view(per_view: &Mat) -> Result<Vec<f64>, CameraCalibrationError> {
    (0..per_view.total() as i32)
        .map(|i| {
            per_view
                .at::<f64>(i)
                .copied()
                .map_err(cv("reading per-view errors"))
        })
        .collect()
}

/// Board corners found in one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct CharucoView {
    /// Chessboard corner ids (OpenCV's), ascending.
    pub corner_ids: Vec<u32>,
    /// Their image positions, px (pixel centres at integers, as seen: distorted).
    pub corners_px: Vec<[f64; 2]>,
    /// Board markers found.
    pub markers_found: usize,
    pub image_width: u32,
    pub image_height: u32,
}

/// Finds the configured ChArUco board in grey frames.
pub struct CharucoDetector {
    config: CharucoBoardConfig,
    board: Ptr<opencv::aruco::CharucoBoard>,
    /// The same board as OpenCV's base class, for `refineDetectedMarkers`.
    board_base: Ptr<opencv::aruco::Board>,
    dictionary: Ptr<opencv::aruco::Dictionary>,
    parameters: Ptr<opencv::aruco::DetectorParameters>,
}

impl std::fmt::Debug for CharucoDetector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CharucoDetector")
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

impl CharucoDetector {
    /// A detector of `config`'s board.
    ///
    /// # Errors
    /// [`CameraCalibrationError::BadBoard`] for a board OpenCV cannot make.
    pub fn new(config: CharucoBoardConfig) -> Result<Self, CameraCalibrationError> {
        let bad = |reason: String| Err(CameraCalibrationError::BadBoard { reason });
        if !(2..=64).contains(&config.squares_x) || !(2..=64).contains(&config.squares_y) {
            return bad(format!(
                "{}x{} squares (2..=64 each)",
                config.squares_x, config.squares_y
            ));
        }
        if !(config.square_mm > 0.0
            && config.marker_mm > 0.0
            && config.marker_mm < config.square_mm)
        {
            return bad(format!(
                "marker {} mm, square {} mm (0 < marker < square)",
                config.marker_mm, config.square_mm
            ));
        }
        if !matches!(config.family, MarkerFamily::Aruco { .. }) {
            return bad(format!(
                "{} is not an ArUco dictionary",
                config.family.config_name()
            ));
        }
        if config.marker_count() > config.family.marker_count() {
            return bad(format!(
                "{} markers needed, {} has {}",
                config.marker_count(),
                config.family.config_name(),
                config.family.marker_count()
            ));
        }
        let dictionary = opencv_dictionary(config.family).map_err(cv("loading the dictionary"))?;
        let board = opencv::aruco::CharucoBoard::create(
            config.squares_x as i32,
            config.squares_y as i32,
            config.square_mm as f32,
            config.marker_mm as f32,
            &dictionary,
        )
        .map_err(cv("creating the ChArUco board"))?;
        let board_base = opencv::aruco::CharucoBoard::create(
            config.squares_x as i32,
            config.squares_y as i32,
            config.square_mm as f32,
            config.marker_mm as f32,
            &dictionary,
        )
        .map_err(cv("creating the ChArUco board"))?
        .into();
        let parameters =
            opencv::aruco::DetectorParameters::create().map_err(cv("creating parameters"))?;
        Ok(Self {
            config,
            board,
            board_base,
            dictionary,
            parameters,
        })
    }

    pub fn config(&self) -> &CharucoBoardConfig {
        &self.config
    }

    /// The board's corners in `image`.
    ///
    /// # Errors
    /// [`CameraCalibrationError::NoBoard`], [`CameraCalibrationError::WrongBoard`] (markers of
    /// the dictionary that the board does not have), [`CameraCalibrationError::TooFewCorners`]
    /// when no corner can be interpolated.
    pub fn detect(&self, image: &GrayImageView<'_>) -> Result<CharucoView, CameraCalibrationError> {
        let mat = image
            .copy_to_mat(image.full_rect())
            .map_err(cv("copying the image"))?;
        let mut corners = Vector::<Vector<Point2f>>::new();
        let mut ids = Vector::<i32>::new();
        let mut rejected = Vector::<Vector<Point2f>>::new();
        opencv::aruco::detect_markers(
            &mat,
            &self.dictionary,
            &mut corners,
            &mut ids,
            &self.parameters,
            &mut rejected,
        )
        .map_err(cv("detecting markers"))?;
        // Board-aware recovery of markers the plain detection missed (OpenCV's
        // `refineDetectedMarkers`: projects the board from the markers found and re-reads the
        // candidates near each missing marker's predicted place).
        opencv::aruco::refine_detected_markers(
            &mat,
            &self.board_base,
            &mut corners,
            &mut ids,
            &mut rejected,
            &opencv::core::no_array(),
            &opencv::core::no_array(),
            10.0,
            3.0,
            true,
            &mut opencv::core::no_array(),
            &self.parameters,
        )
        .map_err(cv("recovering board markers"))?;
        let count = self.config.marker_count();
        let mut board_corners = Vector::<Vector<Point2f>>::new();
        let mut board_ids = Vector::<i32>::new();
        let mut foreign_ids = Vec::new();
        for (quad, id) in corners.iter().zip(ids.iter()) {
            match u32::try_from(id) {
                Ok(i) if i < count => {
                    board_corners.push(quad);
                    board_ids.push(id);
                }
                Ok(i) => foreign_ids.push(i),
                Err(_) => {}
            }
        }
        let dictionary = self.config.family.config_name();
        if !foreign_ids.is_empty() {
            foreign_ids.sort_unstable();
            return Err(CameraCalibrationError::WrongBoard {
                dictionary,
                foreign_ids,
                squares_x: self.config.squares_x,
                squares_y: self.config.squares_y,
                marker_count: count,
            });
        }
        if board_ids.is_empty() {
            return Err(CameraCalibrationError::NoBoard { dictionary });
        }
        let mut charuco_corners = Vector::<Point2f>::new();
        let mut charuco_ids = Vector::<i32>::new();
        opencv::aruco::interpolate_corners_charuco(
            &board_corners,
            &board_ids,
            &mat,
            &self.board,
            &mut charuco_corners,
            &mut charuco_ids,
            &opencv::core::no_array(),
            &opencv::core::no_array(),
            2,
        )
        .map_err(cv("interpolating ChArUco corners"))?;
        let offset = charuco_corner_offset_px();
        let mut pairs: Vec<(u32, [f64; 2])> = charuco_ids
            .iter()
            .zip(charuco_corners.iter())
            .filter_map(|(id, p)| {
                Some((
                    u32::try_from(id).ok()?,
                    [f64::from(p.x) - offset, f64::from(p.y) - offset],
                ))
            })
            .collect();
        pairs.sort_by_key(|(id, _)| *id);
        if pairs.is_empty() {
            return Err(CameraCalibrationError::TooFewCorners {
                found: 0,
                required: 1,
            });
        }
        Ok(CharucoView {
            corner_ids: pairs.iter().map(|(i, _)| *i).collect(),
            corners_px: pairs.iter().map(|(_, p)| *p).collect(),
            markers_found: board_ids.len(),
            image_width: image.width(),
            image_height: image.height(),
        })
    }
}

/// Which way a view's board face points, seen from the camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Tilt {
    Frontal,
    Left,
    Right,
    Up,
    Down,
}

/// How views are collected and judged.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CollectorConfig {
    /// Fewest corners per view. Default 12.
    pub min_corners: usize,
    /// Fewest views to calibrate. Default 12.
    pub min_views: usize,
    /// Most views kept (later ones are refused). Default 60.
    pub max_views: usize,
    /// Coverage grid over the image, cells. Default 4 x 3.
    pub grid_cols: u32,
    pub grid_rows: u32,
    /// Fraction of grid cells a corner must have fallen in. Default 0.75.
    pub min_coverage: f64,
    /// Tilt from frontal that counts as tilted, degrees. Default 15°.
    pub min_tilt_deg: f64,
    /// A view whose shared corners moved less than this fraction of the image diagonal on
    /// average from an earlier view is too like it. Default 0.015 (33 px at 1920x1080).
    pub min_motion_fraction: f64,
    /// Largest accepted reprojection RMS, px. Default 0.25 px: a flat, well-printed board gives
    /// well under that on sharp frames; a board bowed by 4 mm over 210 mm gives 0.4 px (and
    /// focal lengths 8 % off, so the limit must stay tight).
    pub max_rms_px: f64,
    /// A view whose error exceeds this factor times the median is dropped once. Default 3.
    pub outlier_factor: f64,
}

impl Default for CollectorConfig {
    fn default() -> Self {
        Self {
            min_corners: 12,
            min_views: 12,
            max_views: 60,
            grid_cols: 4,
            grid_rows: 3,
            min_coverage: 0.75,
            min_tilt_deg: 15.0,
            min_motion_fraction: 0.015,
            max_rms_px: 0.25,
            outlier_factor: 3.0,
        }
    }
}

/// What the wearer is shown.
#[derive(Debug, Clone, PartialEq)]
pub struct Guidance {
    pub views: usize,
    pub views_required: usize,
    /// Row-major `grid_rows x grid_cols`: whether a board corner has been seen in the cell.
    pub covered_cells: Vec<bool>,
    pub grid_cols: u32,
    pub grid_rows: u32,
    pub coverage: f64,
    /// Tilts not yet seen (at least one about each image axis is needed; all four is better).
    pub missing_tilts: Vec<Tilt>,
    /// Enough to calibrate.
    pub ready: bool,
}

#[derive(Debug, Clone)]
struct Collected {
    view: CharucoView,
    tilt: Tilt,
}

/// The result of a calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraCalibration {
    /// The estimate, to be used for this device once accepted.
    pub intrinsics: Intrinsics,
    pub reprojection_rms_px: f64,
    /// Per view used (collected order, dropped views left out), its RMS reprojection error, px.
    pub per_view_rms_px: Vec<f64>,
    pub views_used: usize,
    /// Views dropped as outliers (indices into the collected views).
    pub views_dropped: Vec<usize>,
    /// Standard deviations of `fx fy cx cy`, px (OpenCV's).
    pub intrinsics_std_px: [f64; 4],
    /// How far the headset's reported focal lengths were off: `(reported − estimated) /
    /// estimated`, percent.
    pub reported_focal_error_pct: [f64; 2],
    /// Reported minus estimated principal point, px.
    pub reported_principal_point_error_px: [f64; 2],
}

/// Collects ChArUco views from the live stream; see the module docs.
#[derive(Debug, Clone)]
pub struct ViewCollector {
    board: CharucoBoardConfig,
    reported: Intrinsics,
    config: CollectorConfig,
    views: Vec<Collected>,
}

impl ViewCollector {
    /// A collector for `board` seen by a camera that reports `reported` intrinsics (used for
    /// the tilts and as the starting point of the calibration).
    pub fn new(board: CharucoBoardConfig, reported: Intrinsics, config: CollectorConfig) -> Self {
        Self {
            board,
            reported,
            config,
            views: Vec::new(),
        }
    }

    pub fn len(&self) -> usize {
        self.views.len()
    }

    pub fn is_empty(&self) -> bool {
        self.views.is_empty()
    }

    /// Offers a detected view; it is kept unless refused (the collector is unchanged then).
    ///
    /// # Errors
    /// [`CameraCalibrationError::ImageSize`], [`CameraCalibrationError::TooFewCorners`],
    /// [`CameraCalibrationError::TooSimilar`], or [`CameraCalibrationError::TooFewViews`] with
    /// `have == required` when the collector is full.
    pub fn offer(&mut self, view: CharucoView) -> Result<Guidance, CameraCalibrationError> {
        let (w, h) = (self.reported.width_px(), self.reported.height_px());
        if (view.image_width, view.image_height) != (w, h) {
            return Err(CameraCalibrationError::ImageSize {
                width: view.image_width,
                height: view.image_height,
                expected_width: w,
                expected_height: h,
            });
        }
        if view.corner_ids.len() < self.config.min_corners {
            return Err(CameraCalibrationError::TooFewCorners {
                found: view.corner_ids.len(),
                required: self.config.min_corners,
            });
        }
        if self.views.len() >= self.config.max_views {
            return Err(CameraCalibrationError::TooFewViews {
                have: self.views.len(),
                required: self.config.max_views,
            });
        }
        let required_px = self.config.min_motion_fraction * f64::from(w).hypot(f64::from(h));
        for (k, c) in self.views.iter().enumerate() {
            let motion = mean_motion_px(&c.view, &view).unwrap_or(f64::INFINITY);
            if motion < required_px {
                return Err(CameraCalibrationError::TooSimilar {
                    similar_to: k,
                    mean_motion_px: motion,
                    required_px,
                });
            }
        }
        let tilt = self.tilt_of(&view)?;
        self.views.push(Collected { view, tilt });
        Ok(self.guidance())
    }

    fn tilt_of(&self, view: &CharucoView) -> Result<Tilt, CameraCalibrationError> {
        let object: Vector<Point3f> = view
            .corner_ids
            .iter()
            .filter_map(|&id| self.board.corner_mm(id))
            .map(|p| Point3f::new(p.x as f32, p.y as f32, 0.0))
            .collect();
        let image: Vector<Point2f> = view
            .corners_px
            .iter()
            .map(|p| Point2f::new(p[0] as f32, p[1] as f32))
            .collect();
        let (k, d) = camera_mats(&self.reported).map_err(cv("building the camera matrix"))?;
        let mut rvec = Mat::default();
        let mut tvec = Mat::default();
        let ok = opencv::calib3d::solve_pnp(
            &object,
            &image,
            &k,
            &d,
            &mut rvec,
            &mut tvec,
            false,
            opencv::calib3d::SOLVEPNP_ITERATIVE,
        )
        .map_err(cv("estimating the board pose"))?;
        if !ok {
            return Ok(Tilt::Frontal);
        }
        let r = [
            *rvec.at::<f64>(0).map_err(cv("reading rvec"))?,
            *rvec.at::<f64>(1).map_err(cv("reading rvec"))?,
            *rvec.at::<f64>(2).map_err(cv("reading rvec"))?,
        ];
        let rotation = Rotation3::new(Vector3::new(r[0], r[1], r[2]));
        // The board's face normal in the camera (board +z points into the board), pointing
        // towards the camera when frontal.
        let n = -(rotation * Vector3::z());
        let toward = -n.z;
        let ax = n.x.atan2(toward).to_degrees();
        let ay = n.y.atan2(toward).to_degrees();
        let min = self.config.min_tilt_deg;
        Ok(if ax.abs() < min && ay.abs() < min {
            Tilt::Frontal
        } else if ax.abs() >= ay.abs() {
            if ax < 0.0 { Tilt::Left } else { Tilt::Right }
        } else if ay < 0.0 {
            Tilt::Up
        } else {
            Tilt::Down
        })
    }

    /// Coverage, tilts and readiness so far.
    pub fn guidance(&self) -> Guidance {
        let (cols, rows) = (self.config.grid_cols.max(1), self.config.grid_rows.max(1));
        let (w, h) = (
            f64::from(self.reported.width_px()),
            f64::from(self.reported.height_px()),
        );
        let mut covered = vec![false; (cols * rows) as usize];
        for c in &self.views {
            for p in &c.view.corners_px {
                let col =
                    ((p[0] / w * f64::from(cols)).floor() as i64).clamp(0, i64::from(cols) - 1);
                let row =
                    ((p[1] / h * f64::from(rows)).floor() as i64).clamp(0, i64::from(rows) - 1);
                covered[(row * i64::from(cols) + col) as usize] = true;
            }
        }
        let coverage = covered.iter().filter(|&&c| c).count() as f64 / covered.len() as f64;
        let missing_tilts: Vec<Tilt> =
            [Tilt::Frontal, Tilt::Left, Tilt::Right, Tilt::Up, Tilt::Down]
                .into_iter()
                .filter(|t| !self.views.iter().any(|c| c.tilt == *t))
                .collect();
        let ready = self.views.len() >= self.config.min_views
            && coverage >= self.config.min_coverage
            && tilts_sufficient(&missing_tilts);
        Guidance {
            views: self.views.len(),
            views_required: self.config.min_views,
            covered_cells: covered,
            grid_cols: cols,
            grid_rows: rows,
            coverage,
            missing_tilts,
            ready,
        }
    }

    /// Calibrates from the views collected; see the module docs.
    ///
    /// # Errors
    /// [`CameraCalibrationError`]: too few views, coverage or tilts; high reprojection error.
    pub fn calibrate(&self) -> Result<CameraCalibration, CameraCalibrationError> {
        let g = self.guidance();
        if g.views < self.config.min_views {
            return Err(CameraCalibrationError::TooFewViews {
                have: g.views,
                required: self.config.min_views,
            });
        }
        if g.coverage < self.config.min_coverage {
            return Err(CameraCalibrationError::InsufficientCoverage {
                covered: g.coverage,
                required: self.config.min_coverage,
            });
        }
        if !tilts_sufficient(&g.missing_tilts) {
            return Err(CameraCalibrationError::MissingTilts {
                missing: g.missing_tilts,
            });
        }
        let all: Vec<usize> = (0..self.views.len()).collect();
        let first = self.run(&all)?;
        let mut dropped = Vec::new();
        let mut result = first;
        if result.0 > self.config.max_rms_px {
            let mut sorted = result.1.clone();
            sorted.sort_by(f64::total_cmp);
            let median = sorted.get(sorted.len() / 2).copied().unwrap_or(0.0);
            let keep: Vec<usize> = all
                .iter()
                .copied()
                .filter(|&i| result.1[i] <= self.config.outlier_factor * median)
                .collect();
            dropped = all.iter().copied().filter(|i| !keep.contains(i)).collect();
            if !dropped.is_empty() && keep.len() >= self.config.min_views {
                result = self.run(&keep)?;
            } else {
                dropped.clear();
            }
        }
        let (rms, per_view, intrinsics, std) = result;
        if rms.is_nan() || rms > self.config.max_rms_px {
            let mut worst: Vec<(usize, f64)> = per_view.iter().copied().enumerate().collect();
            worst.sort_by(|a, b| b.1.total_cmp(&a.1));
            return Err(CameraCalibrationError::HighReprojection {
                rms_px: rms,
                max_px: self.config.max_rms_px,
                worst_views: worst.iter().take(3).map(|(i, _)| *i).collect(),
            });
        }
        let [fx, fy] = intrinsics.focal_px();
        let [cx, cy] = intrinsics.principal_point_px();
        let [rfx, rfy] = self.reported.focal_px();
        let [rcx, rcy] = self.reported.principal_point_px();
        Ok(CameraCalibration {
            intrinsics,
            reprojection_rms_px: rms,
            views_used: per_view.len(),
            per_view_rms_px: per_view,
            views_dropped: dropped,
            intrinsics_std_px: std,
            reported_focal_error_pct: [(rfx - fx) / fx * 100.0, (rfy - fy) / fy * 100.0],
            reported_principal_point_error_px: [rcx - cx, rcy - cy],
        })
    }

    /// One OpenCV calibration of the given views: (RMS, per-view RMS, intrinsics, std).
    fn run(
        &self,
        which: &[usize],
    ) -> Result<(f64, Vec<f64>, Intrinsics, [f64; 4]), CameraCalibrationError> {
        let mut corners = Vector::<Vector<Point2f>>::new();
        let mut ids = Vector::<Vector<i32>>::new();
        for &i in which {
            let Some(c) = self.views.get(i) else { continue };
            corners.push(
                c.view
                    .corners_px
                    .iter()
                    .map(|p| Point2f::new(p[0] as f32, p[1] as f32))
                    .collect(),
            );
            ids.push(c.view.corner_ids.iter().map(|&id| id as i32).collect());
        }
        let detector = CharucoDetector::new(self.board)?;
        let (mut k, mut d) =
            camera_mats(&self.reported).map_err(cv("building the camera matrix"))?;
        let mut rvecs = Vector::<Mat>::new();
        let mut tvecs = Vector::<Mat>::new();
        let mut std_in = Mat::default();
        let mut std_ex = Mat::default();
        let mut per_view = Mat::default();
        let size = Size::new(
            self.reported.width_px() as i32,
            self.reported.height_px() as i32,
        );
        let flags = opencv::calib3d::CALIB_USE_INTRINSIC_GUESS | opencv::calib3d::CALIB_FIX_K3;
        let criteria = TermCriteria::new(
            opencv::core::TermCriteria_COUNT + opencv::core::TermCriteria_EPS,
            100,
            1e-12,
        )
        .map_err(cv("making the criteria"))?;
        let rms = opencv::aruco::calibrate_camera_charuco_extended(
            &corners,
            &ids,
            &detector.board,
            size,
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
        let camera = read_camera(&k, &d, 5)?;
        let distortion =
            Distortion::RadialTangential(RadialTangential::from_opencv(&camera.coefficients)?);
        let intrinsics = Intrinsics::new(
            self.reported.width_px(),
            self.reported.height_px(),
            camera.focal_px,
            camera.principal_point_px,
            distortion,
        )?;
        let errors = read_per_view(&per_view)?;
        let mut std = [0.0; 4];
        for (i, s) in std.iter_mut().enumerate() {
            *s = std_in.at::<f64>(i as i32).copied().unwrap_or(f64::NAN);
        }
        Ok((rms, errors, intrinsics, std))
    }
}

fn tilts_sufficient(missing: &[Tilt]) -> bool {
    let about_y = !(missing.contains(&Tilt::Left) && missing.contains(&Tilt::Right));
    let about_x = !(missing.contains(&Tilt::Up) && missing.contains(&Tilt::Down));
    about_x && about_y
}

/// Mean motion of the corners two views share, px; `None` when they share fewer than half of
/// the new view's corners (then they are different views).
fn mean_motion_px(a: &CharucoView, b: &CharucoView) -> Option<f64> {
    let mut sum = 0.0;
    let mut n = 0usize;
    for (id, p) in b.corner_ids.iter().zip(&b.corners_px) {
        if let Ok(i) = a.corner_ids.binary_search(id) {
            let q = a.corners_px[i];
            sum += (p[0] - q[0]).hypot(p[1] - q[1]);
            n += 1;
        }
    }
    (n * 2 >= b.corner_ids.len() && n > 0).then(|| sum / n as f64)
}

fn camera_mats(k: &Intrinsics) -> Result<(Mat, Mat), opencv::Error> {
    let [fx, fy] = k.focal_px();
    let [cx, cy] = k.principal_point_px();
    let m = Mat::from_slice_2d(&[[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])?;
    let coefficients = match k.distortion() {
        Distortion::None => vec![0.0; 5],
        Distortion::RadialTangential(rt) => rt.to_opencv(),
    };
    let d = Mat::from_slice(&coefficients)?.try_clone()?;
    Ok((m, d))
}
