//! Square-marker detection: OpenCV's ArUco module (every ArUco and AprilTag dictionary) and the
//! AprilTag 3 C library (`apriltag` crate), selectable per marker family.
//!
//! Both return corners in one convention: OpenCV's corner order (top-left, top-right,
//! bottom-right, bottom-left of the marker as printed) and pixel centres at integer
//! coordinates. AprilTag 3 reports corners with pixel centres at half-integer coordinates and
//! in its own order; [`apriltag_to_opencv_corners`] converts, checked against OpenCV and ground
//! truth on the same drawn markers by the tests.
//!
//! Only configured `(family, id)` pairs leave this module: everything else a detector reports is
//! dropped here.

use std::cell::RefCell;
use std::collections::HashSet;

use opencv::core::{Point2f, Ptr, Vector};
use opencv::prelude::*;
use surgnav_config::{CustomDictionary, MarkerFamily};

use crate::image::{GrayImageView, PixelRect};

/// Smallest marker, in reduced pixels, that [`MarkerDetector::detect_in_region`] is for.
pub const REGION_MIN_MARKER_PX: f64 = 24.0;

/// What a search looks for: markers of any size, or only large ones (a predicted region).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Search {
    Any,
    LargeMarkers,
}

/// Which detector finds markers of a family.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DetectorBackend {
    /// `cv::aruco::detectMarkers` with the family's predefined dictionary.
    OpenCvAruco,
    /// The AprilTag 3 detector (AprilTag families only).
    AprilTag3,
}

impl DetectorBackend {
    /// AprilTag 3 for AprilTag families (it finds tag36h11 tags OpenCV misses and invents fewer;
    /// see the real-photo tests), OpenCV for ArUco families.
    pub fn default_for(family: MarkerFamily) -> Self {
        if apriltag_family(family).is_some() {
            DetectorBackend::AprilTag3
        } else {
            DetectorBackend::OpenCvAruco
        }
    }
}

/// Detector settings.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct DetectorOptions {
    /// Per-family backend choice, overriding [`DetectorBackend::default_for`].
    pub backend_overrides: Vec<(MarkerFamily, DetectorBackend)>,
    /// Bit errors AprilTag 3 corrects; `None`: 0 for 16h5, 1 for 25h9, 2 for 36h11.
    pub apriltag_max_hamming: Option<u8>,
    /// OpenCV's own `cornerRefinementMethod` (`CORNER_REFINE_NONE` = 0, `_SUBPIX` = 1): used by
    /// the plain-OpenCV baseline; the tracker refines corners itself.
    pub opencv_corner_refinement: i32,
    /// OpenCV detector parameters set for a print or a camera; each `None` keeps OpenCV's
    /// default.
    pub opencv_tuning: OpenCvTuning,
}

/// The OpenCV `DetectorParameters` that decide whether a quad is a marker and how its cells
/// are read, for a lab matching a parameter file it already uses.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct OpenCvTuning {
    /// `polygonalApproxAccuracyRate` (OpenCV: 0.03): how far a contour may stray from its quad.
    pub polygonal_approx_accuracy_rate: Option<f64>,
    /// `perspectiveRemovePixelPerCell` (OpenCV: 4): pixels per cell when the marker is
    /// unwarped to read its bits.
    pub perspective_remove_pixel_per_cell: Option<i32>,
    /// `maxErroneousBitsInBorderRate` (OpenCV: 0.35): the share of the black border that may
    /// read white.
    pub max_erroneous_bits_in_border_rate: Option<f64>,
}

impl OpenCvTuning {
    fn apply(&self, parameters: &mut Ptr<opencv::aruco::DetectorParameters>) {
        if let Some(v) = self.polygonal_approx_accuracy_rate {
            parameters.set_polygonal_approx_accuracy_rate(v);
        }
        if let Some(v) = self.perspective_remove_pixel_per_cell {
            parameters.set_perspective_remove_pixel_per_cell(v);
        }
        if let Some(v) = self.max_erroneous_bits_in_border_rate {
            parameters.set_max_erroneous_bits_in_border_rate(v);
        }
    }
}

impl DetectorOptions {
    pub fn backend_for(&self, family: MarkerFamily) -> DetectorBackend {
        self.backend_overrides
            .iter()
            .rev()
            .find(|(f, _)| *f == family)
            .map(|(_, b)| *b)
            .unwrap_or_else(|| DetectorBackend::default_for(family))
    }
}

/// A configured marker found in an image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RawDetection {
    pub family: MarkerFamily,
    pub id: u32,
    /// Full-image px, OpenCV order and pixel convention.
    pub corners_px: [[f64; 2]; 4],
    pub backend: DetectorBackend,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DetectorError {
    #[error("marker family {family} cannot be detected by {backend:?}")]
    UnsupportedFamily {
        family: MarkerFamily,
        backend: DetectorBackend,
    },
    #[error("markers of the {family} are configured without the dictionary's codes")]
    MissingDictionary { family: MarkerFamily },
    #[error("OpenCV: {0}")]
    OpenCv(String),
    #[error("AprilTag 3: {0}")]
    AprilTag(String),
}

impl From<opencv::Error> for DetectorError {
    fn from(e: opencv::Error) -> Self {
        DetectorError::OpenCv(e.to_string())
    }
}

struct ArucoDictionary {
    family: MarkerFamily,
    dictionary: Ptr<opencv::aruco::Dictionary>,
    /// Configured ids, with the configured family each belongs to.
    ids: Vec<(u32, MarkerFamily)>,
}

struct AprilTagDetector {
    family: MarkerFamily,
    hamming: u8,
    ids: HashSet<u32>,
}

thread_local! {
    /// AprilTag 3 detectors, one per (family, corrected bits) and thread. The C detector is not
    /// `Send` (raw pointers), so it lives with its thread and [`MarkerDetector`] stays `Send`
    /// (the server moves one per headset onto its blocking pool). Building one costs a few ms
    /// (the quick-decode table), once per thread.
    static APRILTAG_DETECTORS: RefCell<Vec<(MarkerFamily, u8, apriltag::Detector)>> =
        const { RefCell::new(Vec::new()) };
}

/// Runs `f` with this thread's AprilTag 3 detector for `family`, building it on first use.
fn with_apriltag_detector<R>(
    family: MarkerFamily,
    hamming: u8,
    f: impl FnOnce(&mut apriltag::Detector) -> R,
) -> Result<R, DetectorError> {
    APRILTAG_DETECTORS.with(|cell| {
        let mut detectors = cell
            .try_borrow_mut()
            .map_err(|_| DetectorError::AprilTag("detector re-entered".to_owned()))?;
        let index = match detectors
            .iter()
            .position(|(f, h, _)| *f == family && *h == hamming)
        {
            Some(i) => i,
            None => {
                let Some((tag_family, _)) = apriltag_family(family) else {
                    return Err(DetectorError::UnsupportedFamily {
                        family,
                        backend: DetectorBackend::AprilTag3,
                    });
                };
                let detector = apriltag::Detector::builder()
                    .add_family_bits(tag_family, usize::from(hamming))
                    .build()
                    .map_err(|e| DetectorError::AprilTag(e.to_string()))?;
                detectors.push((family, hamming, detector));
                detectors.len() - 1
            }
        };
        Ok(f(&mut detectors[index].2))
    })
}

/// Detects the configured markers.
pub struct MarkerDetector {
    aruco: Vec<ArucoDictionary>,
    aruco_parameters: Ptr<opencv::aruco::DetectorParameters>,
    /// For [`MarkerDetector::detect_in_region`].
    region_parameters: Ptr<opencv::aruco::DetectorParameters>,
    apriltag: Vec<AprilTagDetector>,
    options: DetectorOptions,
}

impl std::fmt::Debug for MarkerDetector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MarkerDetector")
            .field(
                "aruco",
                &self.aruco.iter().map(|d| d.family).collect::<Vec<_>>(),
            )
            .field(
                "apriltag",
                &self.apriltag.iter().map(|d| d.family).collect::<Vec<_>>(),
            )
            .field("options", &self.options)
            .finish()
    }
}

/// The AprilTag 3 family for a configured family, if it is one.
fn apriltag_family(family: MarkerFamily) -> Option<(apriltag::Family, u8)> {
    match family {
        MarkerFamily::AprilTag16h5 => Some((apriltag::Family::tag_16h5(), 0)),
        MarkerFamily::AprilTag25h9 => Some((apriltag::Family::tag_25h9(), 1)),
        MarkerFamily::AprilTag36h11 => Some((apriltag::Family::tag_36h11(), 2)),
        _ => None,
    }
}

/// OpenCV's predefined dictionary for a family (an error for a custom one: see
/// [`opencv_custom_dictionary`]).
pub fn opencv_dictionary(
    family: MarkerFamily,
) -> Result<Ptr<opencv::aruco::Dictionary>, opencv::Error> {
    use opencv::aruco::PREDEFINED_DICTIONARY_NAME as D;
    let name = match family {
        MarkerFamily::Custom(_) => {
            return Err(opencv::Error::new(
                opencv::core::StsBadArg,
                format!("the {} is built from its codes", family.opencv_name()),
            ));
        }
        MarkerFamily::ArucoOriginal => D::DICT_ARUCO_ORIGINAL,
        MarkerFamily::AprilTag16h5 => D::DICT_APRILTAG_16h5,
        MarkerFamily::AprilTag25h9 => D::DICT_APRILTAG_25h9,
        MarkerFamily::AprilTag36h11 => D::DICT_APRILTAG_36h11,
        MarkerFamily::Aruco { bits, count } => {
            // OpenCV numbers them DICT_4X4_50 = 0, _100, _250, _1000, DICT_5X5_50 = 4, ...
            let size_index = i32::from(bits.clamp(4, 7)) - 4;
            let count_index = match count {
                50 => 0,
                100 => 1,
                250 => 2,
                _ => 3,
            };
            return opencv::aruco::get_predefined_dictionary_i32(size_index * 4 + count_index);
        }
    };
    opencv::aruco::get_predefined_dictionary(name)
}

/// An OpenCV dictionary of a custom dictionary's codes (OpenCV's byte list, each code's four
/// turns, built by OpenCV from the cells).
pub fn opencv_custom_dictionary(
    dictionary: &CustomDictionary,
) -> Result<Ptr<opencv::aruco::Dictionary>, opencv::Error> {
    let bits = i32::from(dictionary.bits);
    let mut rows = Vector::<opencv::core::Mat>::new();
    for id in 0..dictionary.codes.len() {
        let mut cells = opencv::core::Mat::new_rows_cols_with_default(
            bits,
            bits,
            opencv::core::CV_8UC1,
            opencv::core::Scalar::all(0.0),
        )?;
        for row in 0..dictionary.bits {
            for col in 0..dictionary.bits {
                *cells.at_2d_mut::<u8>(i32::from(row), i32::from(col))? =
                    u8::from(dictionary.is_white(id as u32, row, col));
            }
        }
        rows.push(opencv::aruco::Dictionary::get_byte_list_from_bits(&cells)?);
    }
    let mut bytes_list = opencv::core::Mat::default();
    opencv::core::vconcat(&rows, &mut bytes_list)?;
    Ok(Ptr::new(opencv::aruco::Dictionary::new(
        &bytes_list,
        bits,
        i32::from(dictionary.max_correction_bits),
    )?))
}

/// AprilTag 3 corners to OpenCV's convention. AprilTag's `p[0..4]` are the printed tag's
/// bottom-left, bottom-right, top-right and top-left corners (tag coordinates (−1, 1), (1, 1),
/// (1, −1), (−1, −1), with the tag's y along its bit rows, down the official image), with pixel
/// centres at half-integers; OpenCV's order is top-left, top-right, bottom-right, bottom-left
/// with centres at integers. "Printed" means the official AprilTag images
/// (AprilRobotics/apriltag-imgs), which `surgnav-sim` prints too.
pub fn apriltag_to_opencv_corners(p: [[f64; 2]; 4]) -> [[f64; 2]; 4] {
    let f = |q: [f64; 2]| [q[0] - 0.5, q[1] - 0.5];
    [f(p[3]), f(p[2]), f(p[1]), f(p[0])]
}

/// OpenCV 4's AprilTag dictionaries are the official tags turned by a half turn (OpenCV draws
/// them so, and reports an official print's top-left corner third; fixed only in OpenCV 5,
/// opencv/opencv#28823). Turns OpenCV's corners of an AprilTag family back to the printed
/// order; other families pass unchanged.
pub fn opencv_to_printed_corners(family: MarkerFamily, c: [[f64; 2]; 4]) -> [[f64; 2]; 4] {
    match family {
        MarkerFamily::AprilTag16h5 | MarkerFamily::AprilTag25h9 | MarkerFamily::AprilTag36h11 => {
            [c[2], c[3], c[0], c[1]]
        }
        _ => c,
    }
}

impl MarkerDetector {
    /// A detector for the given configured markers `(family, id)` of predefined families.
    pub fn new(
        markers: &[(MarkerFamily, u32)],
        options: DetectorOptions,
    ) -> Result<Self, DetectorError> {
        Self::with_dictionaries(markers, &[], options)
    }

    /// A detector for the given configured markers `(family, id)`, the codes of custom
    /// families taken from `dictionaries`.
    pub fn with_dictionaries(
        markers: &[(MarkerFamily, u32)],
        dictionaries: &[CustomDictionary],
        options: DetectorOptions,
    ) -> Result<Self, DetectorError> {
        let dictionary_of = |family: MarkerFamily| match family {
            MarkerFamily::Custom(_) => match CustomDictionary::of(dictionaries, family) {
                Some(d) => Ok(opencv_custom_dictionary(d)?),
                None => Err(DetectorError::MissingDictionary { family }),
            },
            _ => Ok(opencv_dictionary(family)?),
        };
        let mut aruco: Vec<ArucoDictionary> = Vec::new();
        let mut apriltag: Vec<AprilTagDetector> = Vec::new();
        for &(family, id) in markers {
            match options.backend_for(family) {
                DetectorBackend::OpenCvAruco => {
                    // Families sharing codes (DICT_4X4_50 and DICT_4X4_1000) share one
                    // dictionary, the largest configured.
                    let set = family.code_set();
                    if let Some(d) = aruco.iter_mut().find(|d| d.family.code_set() == set) {
                        if family.marker_count() > d.family.marker_count() {
                            d.family = family;
                            d.dictionary = dictionary_of(family)?;
                        }
                        d.ids.push((id, family));
                    } else {
                        aruco.push(ArucoDictionary {
                            family,
                            dictionary: dictionary_of(family)?,
                            ids: vec![(id, family)],
                        });
                    }
                }
                DetectorBackend::AprilTag3 => {
                    let Some((_, default_hamming)) = apriltag_family(family) else {
                        return Err(DetectorError::UnsupportedFamily {
                            family,
                            backend: DetectorBackend::AprilTag3,
                        });
                    };
                    if let Some(d) = apriltag.iter_mut().find(|d| d.family == family) {
                        d.ids.insert(id);
                        continue;
                    }
                    let hamming = options.apriltag_max_hamming.unwrap_or(default_hamming);
                    // Build this thread's detector now, so that a bad family fails here.
                    with_apriltag_detector(family, hamming, |_| ())?;
                    apriltag.push(AprilTagDetector {
                        family,
                        hamming,
                        ids: HashSet::from([id]),
                    });
                }
            }
        }
        let mut aruco_parameters = opencv::aruco::DetectorParameters::create()?;
        aruco_parameters.set_corner_refinement_method(options.opencv_corner_refinement);
        let mut region_parameters = opencv::aruco::DetectorParameters::create()?;
        region_parameters.set_corner_refinement_method(options.opencv_corner_refinement);
        region_parameters.set_adaptive_thresh_win_size_min(13);
        region_parameters.set_adaptive_thresh_win_size_max(23);
        region_parameters.set_adaptive_thresh_win_size_step(10);
        options.opencv_tuning.apply(&mut aruco_parameters);
        options.opencv_tuning.apply(&mut region_parameters);
        Ok(Self {
            aruco,
            aruco_parameters,
            region_parameters,
            apriltag,
            options,
        })
    }

    pub fn options(&self) -> &DetectorOptions {
        &self.options
    }

    /// Detects configured markers in `rect` of `image`, searching quads at `1/downscale` of
    /// the resolution (OpenCV: the region reduced with `INTER_AREA`; AprilTag 3: its
    /// `quad_decimate`, decoding at full resolution). Corners are in full-image coordinates,
    /// as precise as the reduced image allows: refine them afterwards.
    pub fn detect(
        &mut self,
        image: &GrayImageView<'_>,
        rect: PixelRect,
        downscale: u32,
    ) -> Result<Vec<RawDetection>, DetectorError> {
        self.detect_families(image, rect, downscale, None)
    }

    /// [`Self::detect`] with only the detectors of `families` (`None`: all); a family shares
    /// its detector with every family of its code set. A region predicted for one ArUco
    /// marker then skips AprilTag 3, which costs three times OpenCV's ArUco on a full
    /// 1280x720 frame.
    pub fn detect_families(
        &mut self,
        image: &GrayImageView<'_>,
        rect: PixelRect,
        downscale: u32,
        families: Option<&[MarkerFamily]>,
    ) -> Result<Vec<RawDetection>, DetectorError> {
        self.detect_with(image, rect, downscale, families, Search::Any)
    }

    /// [`Self::detect_families`] in a region predicted around markers that span at least
    /// [`REGION_MIN_MARKER_PX`] reduced pixels (the tracker's search regions, reduced by
    /// `downscale` accordingly): OpenCV thresholds with windows of 13 and 23 px only, not
    /// also 3 px, the window for markers of a few pixels a cell, which on a region of large
    /// markers thresholds only noise and texture into contours to follow. A third less
    /// thresholding and contour following per region; AprilTag 3 is unchanged.
    pub fn detect_in_region(
        &mut self,
        image: &GrayImageView<'_>,
        rect: PixelRect,
        downscale: u32,
        families: Option<&[MarkerFamily]>,
    ) -> Result<Vec<RawDetection>, DetectorError> {
        self.detect_with(image, rect, downscale, families, Search::LargeMarkers)
    }

    fn detect_with(
        &mut self,
        image: &GrayImageView<'_>,
        rect: PixelRect,
        downscale: u32,
        families: Option<&[MarkerFamily]>,
        search: Search,
    ) -> Result<Vec<RawDetection>, DetectorError> {
        let parameters = match search {
            Search::Any => &self.aruco_parameters,
            Search::LargeMarkers => &self.region_parameters,
        };
        let wanted = |family: MarkerFamily| {
            families.is_none_or(|fs| fs.iter().any(|f| f.code_set() == family.code_set()))
        };
        let mut out = Vec::new();
        let (ox, oy) = (f64::from(rect.x), f64::from(rect.y));
        let k = downscale.clamp(1, 8);
        if self.aruco.iter().any(|d| wanted(d.family)) {
            let full = image.copy_to_mat(rect)?;
            let (small_w, small_h) = ((rect.width / k).max(1), (rect.height / k).max(1));
            let mat = if k > 1 {
                let mut small = opencv::core::Mat::default();
                opencv::imgproc::resize(
                    &full,
                    &mut small,
                    opencv::core::Size::new(small_w as i32, small_h as i32),
                    0.0,
                    0.0,
                    opencv::imgproc::INTER_AREA,
                )?;
                small
            } else {
                full
            };
            // Reduced pixel centres sit at k (u + ½) − ½ in the full grid (exact when the
            // region's size is a multiple of k; otherwise off by under a pixel, which the
            // refinement absorbs).
            let sx = f64::from(rect.width) / f64::from(small_w);
            let sy = f64::from(rect.height) / f64::from(small_h);
            for dict in self.aruco.iter().filter(|d| wanted(d.family)) {
                let mut corners = Vector::<Vector<Point2f>>::new();
                let mut ids = Vector::<i32>::new();
                let mut rejected = Vector::<Vector<Point2f>>::new();
                opencv::aruco::detect_markers(
                    &mat,
                    &dict.dictionary,
                    &mut corners,
                    &mut ids,
                    parameters,
                    &mut rejected,
                )?;
                for (quad, id) in corners.iter().zip(ids.iter()) {
                    let Ok(id) = u32::try_from(id) else { continue };
                    let Some(&(_, family)) = dict.ids.iter().find(|(i, _)| *i == id) else {
                        continue;
                    };
                    if quad.len() != 4 {
                        continue;
                    }
                    let mut c = [[0.0; 2]; 4];
                    for (j, p) in quad.iter().enumerate().take(4) {
                        c[j] = [
                            (f64::from(p.x) + 0.5) * sx - 0.5 + ox,
                            (f64::from(p.y) + 0.5) * sy - 0.5 + oy,
                        ];
                    }
                    out.push(RawDetection {
                        family,
                        id,
                        corners_px: opencv_to_printed_corners(family, c),
                        backend: DetectorBackend::OpenCvAruco,
                    });
                }
            }
        }
        if self.apriltag.iter().any(|d| wanted(d.family)) {
            let mut buffer = apriltag::Image::zeros_with_stride(
                rect.width as usize,
                rect.height as usize,
                rect.width as usize,
            )
            .map_err(|e| DetectorError::AprilTag(e.to_string()))?;
            {
                let stride = buffer.stride();
                let dst = buffer.as_slice_mut();
                let w = rect.width as usize;
                for row in 0..rect.height as usize {
                    let src = &image.row(rect.y + row as u32)[rect.x as usize..rect.x as usize + w];
                    dst[row * stride..row * stride + w].copy_from_slice(src);
                }
            }
            let decimate = k as f32;
            for d in self.apriltag.iter().filter(|d| wanted(d.family)) {
                let detections = with_apriltag_detector(d.family, d.hamming, |detector| {
                    detector.set_decimation(decimate.max(1.0));
                    // AprilTag's own edge refinement is for decimated quads; without decimation
                    // it loses a real-photo tag (24 of 25 found) and our edge fit follows anyway.
                    detector.set_refine_edges(decimate > 1.0);
                    detector
                        .detect(&buffer)
                        .iter()
                        .map(|det| (det.id(), det.corners()))
                        .collect::<Vec<_>>()
                })?;
                for (id, corners) in detections {
                    let Ok(id) = u32::try_from(id) else {
                        continue;
                    };
                    if !d.ids.contains(&id) {
                        continue;
                    }
                    let c = apriltag_to_opencv_corners(corners).map(|p| [p[0] + ox, p[1] + oy]);
                    out.push(RawDetection {
                        family: d.family,
                        id,
                        corners_px: c,
                        backend: DetectorBackend::AprilTag3,
                    });
                }
            }
        }
        Ok(out)
    }
}
