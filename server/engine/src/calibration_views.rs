//! Synthetic views of a ChArUco calibration board, rendered by `surgnav-sim` (OpenCV's own
//! print, ray-cast with exact truth): what a wearer's headset camera shows during a camera
//! calibration, for tests and rehearsals of the device step without a headset.

use nalgebra::Isometry3;
use surgnav_core::camera::Intrinsics;
use surgnav_sim::GrayImage;
use surgnav_sim::board::{BoardRenderSettings, BoardRenderer, CharucoBoardSpec};
use surgnav_vision::camera_calibration::CharucoBoardConfig;

/// The simulator's description of `board`.
pub fn spec_of(board: &CharucoBoardConfig) -> CharucoBoardSpec {
    CharucoBoardSpec {
        squares_x: board.squares_x,
        squares_y: board.squares_y,
        square_mm: board.square_mm,
        marker_mm: board.marker_mm,
        family: board.family,
    }
}

/// `count` views of `board` through a camera with `truth` intrinsics, at `distance_mm`, tilted
/// by `tilt_deg` in turn left, right, up and down and moved over the image
/// (`surgnav_sim::board::calibration_poses`), the print bowed by `bow_mm` (0: flat).
///
/// # Errors
/// The simulator's, for a board it cannot print.
pub fn charuco_views(
    board: &CharucoBoardConfig,
    truth: &Intrinsics,
    distance_mm: f64,
    tilt_deg: f64,
    count: usize,
    bow_mm: f64,
) -> Result<Vec<(Isometry3<f64>, GrayImage)>, surgnav_sim::SimError> {
    let spec = spec_of(board);
    let renderer = BoardRenderer::new(spec)?;
    let settings = BoardRenderSettings {
        supersample: 2,
        noise_sigma: 1.0,
        bow_mm,
        seed: 3,
    };
    Ok(
        surgnav_sim::board::calibration_poses(&spec, truth, distance_mm, tilt_deg, count)
            .into_iter()
            .enumerate()
            .map(|(i, pose)| {
                let image = renderer.render(truth, &pose, &settings, i).image;
                (pose, image)
            })
            .collect(),
    )
}
