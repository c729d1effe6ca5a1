//! ChArUco diamonds: a 3x3 chessboard with a marker in each of its four white squares, named by
//! the four ids, whose pose comes from the chessboard's four inner corners (saddle points, found
//! to a fraction of a pixel, sharper than a marker's edges).
//!
//! Diamonds may share ids (a set printed from one dictionary repeats them), so they are found
//! among the markers of a frame by position: OpenCV's `detectCharucoDiamond` groups each
//! marker with its three nearest neighbours, interpolates the inner corners through the
//! markers' homography and refines them with `cornerSubPix`. OpenCV 4 returns those corners
//! half a pixel off the pixel-centre convention, as it does a ChArUco board's; the offset is
//! taken out as for the camera calibration's corners.

use opencv::core::{Mat, Point2f, Ptr, Vec4i, Vector};

use crate::camera_calibration::charuco_corner_offset_px;
use crate::detect::{DetectorError, RawDetection};
use crate::image::GrayImageView;

/// A diamond found in an image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Diamond {
    /// The ids of its markers: top, left, right, bottom, as OpenCV names a diamond.
    pub ids: [u32; 4],
    /// The chessboard's inner corners, image px, OpenCV's order and pixel convention.
    pub corners_px: [[f64; 2]; 4],
}

/// The diamonds among `markers` (all found in `image` with `dictionary`, repeats included),
/// printed with squares `square_to_marker` times the marker's edge.
///
/// # Errors
/// A ratio that is not above 1 (the marker must fit in its square), or an OpenCV failure.
pub fn detect_diamonds(
    image: &GrayImageView<'_>,
    markers: &[RawDetection],
    dictionary: Ptr<opencv::aruco::Dictionary>,
    square_to_marker: f64,
) -> Result<Vec<Diamond>, DetectorError> {
    if !(square_to_marker.is_finite() && square_to_marker > 1.0) {
        return Err(DetectorError::OpenCv(format!(
            "a diamond's square must be larger than its marker (ratio {square_to_marker})"
        )));
    }
    if markers.len() < 4 {
        return Ok(Vec::new());
    }
    let mat = image.copy_to_mat(image.full_rect())?;
    let mut corners = Vector::<Vector<Point2f>>::new();
    let mut ids = Vector::<i32>::new();
    for m in markers {
        let quad: Vector<Point2f> = m
            .corners_px
            .iter()
            .map(|[x, y]| Point2f::new(*x as f32, *y as f32))
            .collect();
        corners.push(quad);
        ids.push(i32::try_from(m.id).unwrap_or(i32::MAX));
    }
    let mut diamond_corners = Vector::<Vector<Point2f>>::new();
    let mut diamond_ids = Vector::<Vec4i>::new();
    opencv::aruco::detect_charuco_diamond(
        &mat,
        &corners,
        &ids,
        square_to_marker as f32,
        &mut diamond_corners,
        &mut diamond_ids,
        &Mat::default(),
        &Mat::default(),
        dictionary,
    )?;
    let offset = charuco_corner_offset_px();
    let mut found = Vec::with_capacity(diamond_ids.len());
    for (quad, id) in diamond_corners.iter().zip(diamond_ids.iter()) {
        if quad.len() != 4 {
            continue;
        }
        let corner = |i: usize| -> Result<[f64; 2], DetectorError> {
            let p = quad.get(i)?;
            Ok([f64::from(p.x) - offset, f64::from(p.y) - offset])
        };
        let id = |i: usize| u32::try_from(id[i]).unwrap_or(u32::MAX);
        found.push(Diamond {
            ids: [id(0), id(1), id(2), id(3)],
            corners_px: [corner(0)?, corner(1)?, corner(2)?, corner(3)?],
        });
    }
    Ok(found)
}
