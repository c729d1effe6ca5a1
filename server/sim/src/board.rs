//! A printed ChArUco calibration board seen by the synthetic camera, with exact ground truth.
//!
//! The print is OpenCV's own (`cv::aruco::CharucoBoard::draw`, contrib `aruco` of OpenCV 4.6)
//! at a whole number of texels per marker cell, so the squares and the marker bits are OpenCV's
//! by construction; a white paper margin of one square surrounds it. Board frame: OpenCV 4.6's
//! object frame of the board — origin at the top-left outer corner of the chessboard as
//! printed, +x to the right and +y down on the print, +z into the board (away from the printed
//! face); chessboard corner `i` is OpenCV's `chessboardCorners[i]`, `((x+1)·L, (y+1)·L, 0)` for
//! `i = y·(nx−1) + x` (checked against OpenCV's detector in the tests).
//!
//! Rendering: per pixel, the ray of each supersample (distortion inverted exactly,
//! [`crate::camera::pixel_ray`]) meets the board plane (with a flatness error, a cylindrical
//! bow about the board's y axis by fixed-point iteration on the ray parameter, as the marker
//! renderer does); the texel there is ink or paper. A pixel whose centre and four corners see the
//! same texel colour takes that colour without supersampling. Then Gaussian noise, rounding.
//! The flatness error bends the print, the ground truth does not (it is the flat board), so a
//! bowed board shows as reprojection error of a calibration, as it would in the clinic.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use opencv::core::{Mat, Size};
use opencv::prelude::*;
use rand_distr::{Distribution, Normal};
use surgnav_config::MarkerFamily;
use surgnav_core::camera::Intrinsics;

use crate::SimError;
use crate::camera::{pixel_ray, project};
use crate::image::GrayImage;
use crate::markers::opencv_dictionary;
use crate::render::{BACKGROUND, INK, PAPER};
use crate::sim::rng_for;

/// Random stream of board noise (distinct from the scene's streams).
const STREAM_BOARD_NOISE: u64 = 11;

/// A ChArUco board as printed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CharucoBoardSpec {
    /// Squares along x and y.
    pub squares_x: u32,
    pub squares_y: u32,
    /// Printed square edge, mm.
    pub square_mm: f64,
    /// Printed marker edge, mm.
    pub marker_mm: f64,
    /// The markers' dictionary (an ArUco family).
    pub family: MarkerFamily,
}

impl CharucoBoardSpec {
    /// Chessboard (inner) corners in the board frame, OpenCV's order.
    pub fn chessboard_corners_mm(&self) -> Vec<Point3<f64>> {
        let mut out = Vec::new();
        for y in 0..self.squares_y.saturating_sub(1) {
            for x in 0..self.squares_x.saturating_sub(1) {
                out.push(Point3::new(
                    f64::from(x + 1) * self.square_mm,
                    f64::from(y + 1) * self.square_mm,
                    0.0,
                ));
            }
        }
        out
    }

    /// The board's centre in its own frame, mm.
    pub fn centre_mm(&self) -> Point3<f64> {
        Point3::new(
            f64::from(self.squares_x) * self.square_mm / 2.0,
            f64::from(self.squares_y) * self.square_mm / 2.0,
            0.0,
        )
    }
}

/// How one board view is rendered.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoardRenderSettings {
    /// Samples per pixel side near edges.
    pub supersample: u32,
    /// Gaussian sensor noise, grey levels.
    pub noise_sigma: f64,
    /// Flatness error: the centre of the board stands this far out of the plane, mm.
    pub bow_mm: f64,
    /// Seeds the noise (with the view index).
    pub seed: u64,
}

impl Default for BoardRenderSettings {
    fn default() -> Self {
        Self {
            supersample: 4,
            noise_sigma: 1.0,
            bow_mm: 0.0,
            seed: 0,
        }
    }
}

/// A rendered view with its truth.
#[derive(Debug, Clone)]
pub struct BoardView {
    pub image: GrayImage,
    pub camera_from_board: Isometry3<f64>,
    /// Every chessboard corner's true position, px (projected with the true intrinsics), or
    /// `None` outside the image or behind the camera.
    pub corners_px: Vec<Option<[f64; 2]>>,
}

/// Renders views of one printed board.
#[derive(Debug, Clone)]
pub struct BoardRenderer {
    spec: CharucoBoardSpec,
    texture: Vec<u8>,
    texture_w: usize,
    texture_h: usize,
    texels_per_mm: f64,
}

impl BoardRenderer {
    /// Prints `spec` with OpenCV.
    ///
    /// # Errors
    /// [`SimError::Setting`] for a board OpenCV cannot make, [`SimError::OpenCv`] when drawing
    /// fails.
    pub fn new(spec: CharucoBoardSpec) -> Result<Self, SimError> {
        if spec.squares_x < 2 || spec.squares_y < 2 || spec.squares_x > 64 || spec.squares_y > 64 {
            return Err(SimError::Setting {
                name: "squares",
                value: format!("{}x{}", spec.squares_x, spec.squares_y),
                reason: "must be 2..=64 each",
            });
        }
        if !(spec.square_mm > 0.0 && spec.marker_mm > 0.0 && spec.marker_mm < spec.square_mm) {
            return Err(SimError::Setting {
                name: "marker_mm",
                value: format!("{} (square {})", spec.marker_mm, spec.square_mm),
                reason: "0 < marker < square",
            });
        }
        if !matches!(spec.family, MarkerFamily::Aruco { .. }) {
            return Err(SimError::Setting {
                name: "family",
                value: spec.family.config_name(),
                reason: "ChArUco boards use ArUco dictionaries",
            });
        }
        let cells = f64::from(spec.family.bits_per_side()) + 2.0;
        // Texels per square such that a marker is a whole number of texels per cell.
        let ratio = spec.marker_mm / spec.square_mm;
        let per_square = (100..=600)
            .find(|&p| {
                let m = f64::from(p) * ratio / cells;
                (m - m.round()).abs() < 1e-9
            })
            .unwrap_or(480);
        let opencv_err = |e: opencv::Error| SimError::OpenCv {
            what: "drawing the ChArUco board".into(),
            message: e.to_string(),
        };
        let predefined = opencv_dictionary(spec.family).ok_or_else(|| SimError::CustomFamily {
            family: spec.family.opencv_name(),
        })?;
        let dictionary =
            opencv::aruco::get_predefined_dictionary_i32(predefined).map_err(opencv_err)?;
        let mut board = opencv::aruco::CharucoBoard::create(
            spec.squares_x as i32,
            spec.squares_y as i32,
            spec.square_mm as f32,
            spec.marker_mm as f32,
            &dictionary,
        )
        .map_err(opencv_err)?;
        let (w, h) = (
            spec.squares_x as i32 * per_square,
            spec.squares_y as i32 * per_square,
        );
        let mut img = Mat::default();
        board
            .draw(Size::new(w, h), &mut img, 0, 1)
            .map_err(opencv_err)?;
        let mut texture = Vec::with_capacity((w * h) as usize);
        for row in 0..h {
            for col in 0..w {
                texture.push(*img.at_2d::<u8>(row, col).map_err(opencv_err)?);
            }
        }
        Ok(Self {
            spec,
            texture,
            texture_w: w as usize,
            texture_h: h as usize,
            texels_per_mm: f64::from(per_square) / spec.square_mm,
        })
    }

    pub fn spec(&self) -> &CharucoBoardSpec {
        &self.spec
    }

    fn bow_z(&self, x: f64, bow_mm: f64) -> f64 {
        if bow_mm == 0.0 {
            return 0.0;
        }
        let half = f64::from(self.spec.squares_x) * self.spec.square_mm / 2.0;
        let u = (x - half) / half;
        // Towards the viewer: −z in the board frame.
        -bow_mm * (1.0 - u * u)
    }

    /// Grey level where `ray` (camera frame) meets the board; `None` if it misses the sheet.
    fn sample(
        &self,
        board_from_camera: &Isometry3<f64>,
        ray: &Vector3<f64>,
        bow_mm: f64,
    ) -> Option<f32> {
        let o = board_from_camera.translation.vector;
        let d = board_from_camera.rotation * ray;
        if d.z.abs() < 1e-15 {
            return None;
        }
        let mut t = -o.z / d.z;
        if bow_mm != 0.0 {
            for _ in 0..8 {
                t = (self.bow_z(o.x + t * d.x, bow_mm) - o.z) / d.z;
            }
        }
        if t.is_nan() || t <= 0.0 {
            return None;
        }
        let (x, y) = (o.x + t * d.x, o.y + t * d.y);
        let (w_mm, h_mm) = (
            f64::from(self.spec.squares_x) * self.spec.square_mm,
            f64::from(self.spec.squares_y) * self.spec.square_mm,
        );
        let margin = self.spec.square_mm;
        if x < -margin || y < -margin || x > w_mm + margin || y > h_mm + margin {
            return None;
        }
        if x < 0.0 || y < 0.0 || x >= w_mm || y >= h_mm {
            return Some(PAPER);
        }
        let col = ((x * self.texels_per_mm) as usize).min(self.texture_w - 1);
        let row = ((y * self.texels_per_mm) as usize).min(self.texture_h - 1);
        Some(if self.texture[row * self.texture_w + col] > 127 {
            PAPER
        } else {
            INK
        })
    }

    /// Renders the board at `camera_from_board` through `intrinsics` (the true ones).
    pub fn render(
        &self,
        intrinsics: &Intrinsics,
        camera_from_board: &Isometry3<f64>,
        settings: &BoardRenderSettings,
        view_index: usize,
    ) -> BoardView {
        let (w, h) = (intrinsics.width_px(), intrinsics.height_px());
        let board_from_camera = camera_from_board.inverse();
        let n = settings.supersample.clamp(1, 16);
        let look = |u: f64, v: f64| -> f32 {
            match pixel_ray(intrinsics, [u, v]) {
                Some(ray) => self
                    .sample(&board_from_camera, &ray, settings.bow_mm)
                    .unwrap_or(BACKGROUND),
                None => BACKGROUND,
            }
        };
        let render_row = |y: u32, out: &mut [f32]| {
            let yf = f64::from(y);
            for (x, px) in out.iter_mut().enumerate() {
                let xf = x as f64;
                let centre = look(xf, yf);
                let same = [(-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5)]
                    .iter()
                    .all(|(dx, dy)| look(xf + dx, yf + dy) == centre);
                if same || n == 1 {
                    *px = centre;
                    continue;
                }
                let nf = f64::from(n);
                let mut sum = 0.0;
                for a in 0..n {
                    for b in 0..n {
                        let (af, bf) = (f64::from(a), f64::from(b));
                        let sx = (af + (bf + 0.5) / nf) / nf - 0.5;
                        let sy = (bf + (af + 0.5) / nf) / nf - 0.5;
                        sum += look(xf + sx, yf + sy);
                    }
                }
                *px = sum / (n * n) as f32;
            }
        };
        let mut level = vec![0f32; w as usize * h as usize];
        let threads = std::thread::available_parallelism()
            .map(|t| t.get())
            .unwrap_or(1)
            .clamp(1, 16);
        let rows_per = (h as usize).div_ceil(threads).max(1);
        std::thread::scope(|s| {
            for (chunk_index, chunk) in level.chunks_mut(rows_per * w as usize).enumerate() {
                let render_row = &render_row;
                s.spawn(move || {
                    for (r, row) in chunk.chunks_mut(w as usize).enumerate() {
                        render_row((chunk_index * rows_per + r) as u32, row);
                    }
                });
            }
        });
        let mut rng = rng_for(settings.seed, STREAM_BOARD_NOISE, view_index);
        let noise = Normal::new(0.0, settings.noise_sigma.max(0.0)).ok();
        let data = level
            .iter()
            .map(|&v| {
                let e = match &noise {
                    Some(n) if settings.noise_sigma > 0.0 => n.sample(&mut rng) as f32,
                    _ => 0.0,
                };
                (v + e).round().clamp(0.0, 255.0) as u8
            })
            .collect();
        let corners_px = self
            .spec
            .chessboard_corners_mm()
            .iter()
            .map(|c| {
                let p = camera_from_board * c;
                project(intrinsics, &p).filter(|px| {
                    px[0] >= 0.0
                        && px[1] >= 0.0
                        && px[0] <= f64::from(w) - 1.0
                        && px[1] <= f64::from(h) - 1.0
                })
            })
            .collect();
        BoardView {
            image: GrayImage {
                width: w,
                height: h,
                data,
            },
            camera_from_board: *camera_from_board,
            corners_px,
        }
    }
}

/// The board's pose with its centre at `centre_in_camera_mm`, facing the camera, tilted by
/// `tilt_x_deg` about the camera's x axis and `tilt_y_deg` about its y axis.
pub fn facing_pose(
    spec: &CharucoBoardSpec,
    centre_in_camera_mm: Point3<f64>,
    tilt_x_deg: f64,
    tilt_y_deg: f64,
) -> Isometry3<f64> {
    // Facing the camera, the board's axes are the camera's (x right, y down, z away).
    let r = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), tilt_x_deg.to_radians())
        * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), tilt_y_deg.to_radians());
    Isometry3::from_parts(
        Translation3::from(centre_in_camera_mm.coords - r * spec.centre_mm().coords),
        r,
    )
}

/// A calibration session's views: the board at about `distance_mm` (±15 % by round), its centre on a 3x3 grid over
/// the image, and tilted up, down, left and right by `tilt_deg` (plus a frontal view), in the
/// order a wearer would look about: `count` views (cycling when more than 45).
pub fn calibration_poses(
    spec: &CharucoBoardSpec,
    intrinsics: &Intrinsics,
    distance_mm: f64,
    tilt_deg: f64,
    count: usize,
) -> Vec<Isometry3<f64>> {
    let [fx, fy] = intrinsics.focal_px();
    let (w, h) = (
        f64::from(intrinsics.width_px()),
        f64::from(intrinsics.height_px()),
    );
    let tilts = [
        (0.0, 0.0),
        (tilt_deg, 0.0),
        (-tilt_deg, 0.0),
        (0.0, tilt_deg),
        (0.0, -tilt_deg),
    ];
    let mut out = Vec::with_capacity(count);
    let grid = [0.3, 0.5, 0.7];
    let mut k = 0usize;
    while out.len() < count {
        let cell = k % 9;
        let tilt = tilts[(k / 9 + cell) % 5];
        let (gx, gy) = (grid[cell % 3], grid[cell / 3]);
        // Each round of the grid a little nearer or farther, so that no two views repeat.
        let d = distance_mm * [1.0, 0.85, 1.15][(k / 9) % 3];
        let centre = Point3::new((gx - 0.5) * w / fx * d, (gy - 0.5) * h / fy * d, d);
        out.push(facing_pose(spec, centre, tilt.0, tilt.1));
        k += 1;
    }
    out
}
