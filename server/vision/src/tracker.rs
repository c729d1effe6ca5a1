//! Per-frame measurement of every configured rigid body: detection (full frame or predicted
//! regions), corner refinement, per-body pose with the planar ambiguity resolved.
//!
//! Temporal coherence: once a body is seen, the next frame searches only the regions where its
//! markers are predicted (the previous pose, moved with the head if the frame's
//! `hmd_from_camera` is given, else at its last velocity in the camera frame; projected, widened by
//! a margin). A full-frame search runs every `full_search_interval_frames`; while a
//! configured body was not seen in the previous frame, one for its families' detectors every
//! `missing_body_search_interval_ms`; and at once in the same frame, for its families, when a
//! region search loses a body that was seen. Regions of ArUco and of AprilTag markers are
//! searched apart, each with its own detector (AprilTag 3 costs three times OpenCV's ArUco on
//! a 1280x720 frame, so it runs only where AprilTags are expected). Full frames
//! are searched at reduced resolution (half for 1280x720 and 1920x1080), regions at a reduction that keeps
//! their smallest predicted marker above `region_marker_min_px` (and, when it stays at least
//! 24 reduced px, without OpenCV's 3 px threshold window); overlapping regions merge only when
//! the merged rectangle is no larger than the two. Corners are always refined at full
//! resolution.
//!
//! Tracking state over time (tracked/extended/lost) is not kept here: the tracker returns
//! measurements; `surgnav-core` decides what to show. The only state is what prediction and
//! ambiguity resolution need: each body's last two observations.
//!
//! Stage timings use `std::time::Instant`: they are measurements reported to the caller and
//! never steer the computation, so the result for a given input sequence is deterministic.
//! Time that matters (the age of a prior) comes in as `frame_time_ns`.

use std::time::Instant;

use nalgebra::{Isometry3, Matrix6, Point2};
use opencv::core::{Size, TermCriteria, Vector};
use surgnav_config::{Application, CustomDictionary, MarkerFamily, RigidBody};
use surgnav_core::camera::Intrinsics;
use surgnav_core::update::PoseQuality;

use crate::detect::{DetectorError, DetectorOptions, MarkerDetector, RawDetection};
use crate::image::{GrayImageView, PixelRect};
use crate::lens::Lens;
use crate::pose::{self, Correspondence, Pinhole, PoseFit};
use crate::refine::{self, CornerRefinement};

/// Tracker settings. Defaults are those the benchmark measures.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackerOptions {
    pub detector: DetectorOptions,
    pub refinement: CornerRefinement,
    /// A full-frame search of every family at least every this many frames (1 = every frame).
    /// Seen bodies are measured in their regions and unseen ones are looked for by the
    /// missing-body search, so this is a safety net (it also counts duplicate prints of a
    /// marker): every 150 frames (5 s at 30 fps) keeps its 15–20 ms at 1280x720 out of the
    /// 99th latency percentile.
    pub full_search_interval_frames: u32,
    /// While a configured body is unseen, a full-frame search for the unseen bodies' marker
    /// families (seen bodies of other families keep their regions) at most this often, ms of
    /// frame time (0: every frame). An application configures more bodies than are in view at once
    /// (both pointers, the calibrator, the table reference), so searching every frame makes
    /// every frame a full search; 150 ms finds a body that comes into view within 5 frames at
    /// 30 fps. A body seen within `prior_max_age_ns` is searched where it is predicted in
    /// every frame regardless.
    pub missing_body_search_interval_ms: f64,
    /// Full frames are searched at `1/full_frame_downscale` of the resolution (corners are
    /// then refined at full resolution); `None`: the image width over 640 px, rounded down, from
    /// 1 to 2 (2 for 1280x720 and 1920x1080, 1 below 1280 px). A marker must span about 20
    /// reduced pixels to be found.
    pub full_frame_downscale: Option<u32>,
    /// A search region is reduced so that its smallest predicted marker spans at least this
    /// many pixels (at most 4x), px.
    pub region_marker_min_px: f64,
    /// Search-region margin around a predicted marker, as a fraction of its size in px.
    pub region_margin_fraction: f64,
    /// Smallest search-region margin, px.
    pub region_min_margin_px: f64,
    /// Floor of the corner noise σ used for pose uncertainty, px.
    pub corner_sigma_floor_px: f64,
    /// Two pose minima whose costs differ by less than this many σ² are indistinguishable by
    /// the data; the prior decides between them.
    pub ambiguity_chi2: f64,
    /// A body pose with a larger reprojection RMS is not reported, px; in a multi-marker body
    /// the marker that disagrees most is left out first. Edge-fitted corners fit a pose to
    /// 0.01–0.1 px; a corner hidden under another plate shows as 2–3 px.
    pub max_reprojection_rms_px: f64,
    /// A previous observation older than this is no prior, ns.
    pub prior_max_age_ns: i64,
    /// With [`CornerRefinement::EdgeFit`]: a marker whose edges could not be fitted is left out
    /// of its body's pose. A failed fit means an edge is hidden or has no contrast; the
    /// detector's quad is then often the outline of the marker merged with what hides it, off
    /// by a third of a cell at every corner while still fitting a single-marker pose to 2 px
    /// (a plate covering one corner of an 80 mm reference moved its pose 47 mm / 12°).
    /// A marker too small or too oblique for the fit to be tried
    /// ([`refine::EdgeFit::BelowResolution`]: cells under 2 px, or under 1.5 px across an edge)
    /// is kept with the detector's corners when its body has no fitted marker: dropping it lost
    /// a fifth of the tag36h11 tags that AprilTag 3 decodes on real photos (10–18 px tags) and
    /// on renders seen 70–80° from their normal. Beside a fitted marker of the same body it is
    /// left out, as its corners would only pull the fitted pose.
    pub drop_unrefined_markers: bool,
    /// Each search runs only the detectors of the families it looks for: a region those of
    /// the markers predicted in it (ArUco and AprilTag regions are kept apart), the
    /// missing-body search those of the unseen bodies, a lost body's search its own. `false`:
    /// every search runs every configured family's detector. Kept as the baseline of the
    /// benchmarks (`pipeline_speed`, `streaming_latency`).
    pub search_per_family: bool,
}

impl Default for TrackerOptions {
    fn default() -> Self {
        Self {
            detector: DetectorOptions::default(),
            refinement: CornerRefinement::EdgeFit,
            full_search_interval_frames: 150,
            missing_body_search_interval_ms: 150.0,
            full_frame_downscale: None,
            region_marker_min_px: 48.0,
            region_margin_fraction: 0.4,
            region_min_margin_px: 24.0,
            corner_sigma_floor_px: 0.05,
            ambiguity_chi2: 9.0,
            max_reprojection_rms_px: 1.5,
            prior_max_age_ns: 500_000_000,
            drop_unrefined_markers: true,
            search_per_family: true,
        }
    }
}

/// Why a tracker could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrackerError {
    #[error("no rigid body has markers to track")]
    NoBodies,
    #[error("marker {family} id {id} is on body {first} and on body {second}")]
    MarkerOnTwoBodies {
        family: MarkerFamily,
        id: u32,
        first: String,
        second: String,
    },
    #[error("marker {marker} has edge {edge_mm} mm; it must be positive and finite")]
    BadEdge { marker: String, edge_mm: f64 },
    #[error(transparent)]
    Detector(#[from] DetectorError),
}

/// Why one frame could not be processed. The tracker is unchanged and takes the next frame.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameError {
    #[error(
        "image is {image_width}x{image_height} px but the intrinsics are for {intrinsics_width}x{intrinsics_height}"
    )]
    SizeMismatch {
        image_width: u32,
        image_height: u32,
        intrinsics_width: u32,
        intrinsics_height: u32,
    },
    #[error(
        "intrinsics give a horizontal field of view of {fov_deg:.3}°, outside {min_deg}..{max_deg}°"
    )]
    AbsurdFieldOfView {
        fov_deg: f64,
        min_deg: f64,
        max_deg: f64,
    },
    #[error("intrinsics have pixel aspect fy/fx = {aspect:.3}, outside {min}..{max}")]
    AbsurdAspect { aspect: f64, min: f64, max: f64 },
    #[error("hmd_from_camera is not finite")]
    BadCameraPose,
    #[error(transparent)]
    Detector(#[from] DetectorError),
    #[error("OpenCV: {0}")]
    OpenCv(String),
}

impl From<opencv::Error> for FrameError {
    fn from(e: opencv::Error) -> Self {
        FrameError::OpenCv(e.to_string())
    }
}

/// Plausible horizontal fields of view of a headset camera, degrees.
const FOV_RANGE_DEG: (f64, f64) = (5.0, 170.0);
/// Plausible pixel aspect ratios.
const ASPECT_RANGE: (f64, f64) = (0.5, 2.0);
/// Region seeds closer than this in rotation (deg) and translation (mm) are one seed.
const SEED_DEDUP: (f64, f64) = (0.5, 1.0);
/// Two minima further apart than this in rotation (deg) are distinct solutions.
const DISTINCT_MINIMUM_DEG: f64 = 1.0;

/// How the choice between the two planar solutions was made.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ambiguity {
    /// Only one minimum, or one fits clearly better.
    ResolvedByFit,
    /// Two minima fit equally; the one nearer the previous pose was taken.
    ResolvedByPrior,
    /// Two minima fit equally and there is no prior: the better-fitting one, which may be wrong.
    Unresolved,
}

/// Corners of one marker as measured in this frame.
#[derive(Debug, Clone, PartialEq)]
pub struct MarkerMeasurement {
    pub marker: String,
    pub family: MarkerFamily,
    pub id: u32,
    /// Image px (distorted, as seen), OpenCV order, pixel centres at integers.
    pub corners_px: [[f64; 2]; 4],
    /// Whether sub-pixel refinement succeeded (else the detector's corners).
    pub refined: bool,
}

/// One body's pose in this frame.
#[derive(Debug, Clone, PartialEq)]
pub struct BodyMeasurement {
    pub body: String,
    /// Maps body coordinates (mm) to camera coordinates (mm, OpenCV camera frame).
    pub camera_from_body: Isometry3<f64>,
    /// `hmd_from_camera · camera_from_body` when the frame's camera pose was given.
    pub hmd_from_body: Option<Isometry3<f64>>,
    pub quality: PoseQuality,
    /// Covariance of `[δθ (rad); δt (mm)]`, camera frame, left perturbation.
    pub covariance: Matrix6<f64>,
    pub ambiguity: Ambiguity,
    pub markers: Vec<MarkerMeasurement>,
}

/// Where this frame was searched.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Search {
    /// The whole frame, every configured family.
    FullFrame,
    /// Only where seen bodies were predicted.
    Regions(Vec<PixelRect>),
    /// The whole frame for the families of the bodies not seen in the last frame (the search
    /// for missing bodies, every `missing_body_search_interval_ms`), and the regions of seen
    /// bodies of the other families.
    RegionsAndFullFrameFor {
        regions: Vec<PixelRect>,
        families: Vec<MarkerFamily>,
    },
    /// Regions, then the full frame for the families of a body seen before that its region
    /// lost.
    RegionsThenFullFrame(Vec<PixelRect>),
}

/// Where to search for the markers predicted there.
struct Region {
    rect: PixelRect,
    /// The smallest predicted marker's size, px.
    smallest_marker_px: f64,
    /// `None` without [`TrackerOptions::search_per_family`]: every region merges with any.
    backend: Option<crate::detect::DetectorBackend>,
    families: Vec<MarkerFamily>,
}

/// Stage times of one frame, µs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct VisionTimings {
    pub detect_us: u64,
    pub refine_us: u64,
    pub pose_us: u64,
    pub total_us: u64,
}

/// Everything measured in one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameResult {
    pub frame_index: u64,
    pub frame_time_ns: i64,
    pub search: Search,
    /// Bodies seen, in configuration order.
    pub bodies: Vec<BodyMeasurement>,
    /// Configured bodies not seen (or rejected by `max_reprojection_rms_px`).
    pub missing: Vec<String>,
    /// Extra instances of a configured marker that were dropped (one physical marker per id).
    pub duplicate_markers: u32,
    /// Configured markers detected but left out because their edges could not be fitted
    /// ([`TrackerOptions::drop_unrefined_markers`]): hidden in part, or without contrast; or
    /// too small or oblique for the fit beside a fitted marker of the same body.
    pub unrefined_markers: Vec<String>,
    /// Markers left out of a multi-marker body's pose because their corners disagreed with the
    /// body's other markers beyond `max_reprojection_rms_px`.
    pub inconsistent_markers: Vec<String>,
    pub timings: VisionTimings,
}

struct TrackedMarker {
    name: String,
    family: MarkerFamily,
    id: u32,
    edge_mm: f64,
    body_from_marker: Isometry3<f64>,
}

struct Observation {
    time_ns: i64,
    frame_index: u64,
    camera_from_body: Isometry3<f64>,
    hmd_from_body: Option<Isometry3<f64>>,
}

struct BodyTrack {
    name: String,
    markers: Vec<TrackedMarker>,
    last: Option<Observation>,
    previous: Option<Observation>,
}

/// The per-frame measurement pipeline. `Send`: one per headset can move to a worker thread.
#[derive(Debug)]
pub struct Tracker {
    detector: MarkerDetector,
    bodies: Vec<BodyTrack>,
    options: TrackerOptions,
    /// Every configured family, in configuration order.
    families: Vec<MarkerFamily>,
    frame_index: u64,
    last_full_search: Option<u64>,
    /// Frame time of the last full search made while a body was unseen, ns.
    last_missing_search_ns: Option<i64>,
}

impl BodyTrack {
    /// Whether the body was seen in frame `index`.
    fn seen_in(&self, index: u64) -> bool {
        self.last.as_ref().is_some_and(|o| o.frame_index == index)
    }
}

impl std::fmt::Debug for BodyTrack {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BodyTrack")
            .field("name", &self.name)
            .field("markers", &self.markers.len())
            .field("seen", &self.last.is_some())
            .finish()
    }
}

struct Located {
    detection: RawDetection,
    body: usize,
    marker: usize,
    /// Image px.
    corners_px: [[f64; 2]; 4],
    /// Ideal (undistorted) pinhole px, when the refinement produced them.
    ideal_px: Option<[[f64; 2]; 4]>,
    refined: bool,
    /// Too small or too oblique for the edge fit ([`refine::EdgeFit::BelowResolution`]): the
    /// detector's corners are used as they are.
    below_resolution: bool,
}

impl Tracker {
    /// A tracker for every body of the application.
    pub fn new(app: &Application, options: TrackerOptions) -> Result<Self, TrackerError> {
        Self::with_dictionaries(&app.bodies, &app.dictionaries, options)
    }

    /// A tracker for the given bodies of predefined marker families.
    pub fn from_bodies(
        bodies: &[RigidBody],
        options: TrackerOptions,
    ) -> Result<Self, TrackerError> {
        Self::with_dictionaries(bodies, &[], options)
    }

    /// A tracker for the given bodies, the codes of custom marker families taken from
    /// `dictionaries`.
    pub fn with_dictionaries(
        bodies: &[RigidBody],
        dictionaries: &[CustomDictionary],
        options: TrackerOptions,
    ) -> Result<Self, TrackerError> {
        let mut tracks: Vec<BodyTrack> = Vec::new();
        let mut configured: Vec<(MarkerFamily, u32)> = Vec::new();
        for body in bodies {
            if body.markers.is_empty() {
                continue;
            }
            let mut markers = Vec::new();
            for bm in &body.markers {
                let m = &bm.marker;
                if !(m.edge_mm.is_finite() && m.edge_mm > 0.0) {
                    return Err(TrackerError::BadEdge {
                        marker: m.name.clone(),
                        edge_mm: m.edge_mm,
                    });
                }
                for other in &tracks {
                    if let Some(o) = other
                        .markers
                        .iter()
                        .find(|o| o.family.code_set() == m.family.code_set() && o.id == m.id)
                    {
                        return Err(TrackerError::MarkerOnTwoBodies {
                            family: o.family,
                            id: o.id,
                            first: other.name.clone(),
                            second: body.name.clone(),
                        });
                    }
                }
                configured.push((m.family, m.id));
                markers.push(TrackedMarker {
                    name: m.name.clone(),
                    family: m.family,
                    id: m.id,
                    edge_mm: m.edge_mm,
                    body_from_marker: bm.body_from_marker,
                });
            }
            tracks.push(BodyTrack {
                name: body.name.clone(),
                markers,
                last: None,
                previous: None,
            });
        }
        if tracks.is_empty() {
            return Err(TrackerError::NoBodies);
        }
        let detector =
            MarkerDetector::with_dictionaries(&configured, dictionaries, options.detector.clone())?;
        let families = families_of(tracks.iter());
        Ok(Self {
            detector,
            bodies: tracks,
            families,
            options,
            frame_index: 0,
            last_full_search: None,
            last_missing_search_ns: None,
        })
    }

    pub fn options(&self) -> &TrackerOptions {
        &self.options
    }

    /// Forgets every body's history: the next frame is searched in full.
    pub fn reset(&mut self) {
        for b in &mut self.bodies {
            b.last = None;
            b.previous = None;
        }
        self.last_full_search = None;
        self.last_missing_search_ns = None;
    }

    /// Measures every body in one frame. `hmd_from_camera`, when given, predicts static bodies
    /// through head motion and yields `hmd_from_body`.
    pub fn process(
        &mut self,
        image: &GrayImageView<'_>,
        intrinsics: &Intrinsics,
        frame_time_ns: i64,
        hmd_from_camera: Option<&Isometry3<f64>>,
    ) -> Result<FrameResult, FrameError> {
        let start = Instant::now();
        let pinhole = check_intrinsics(image, intrinsics)?;
        let finite = |p: &Isometry3<f64>| {
            p.translation.vector.iter().all(|v| v.is_finite())
                && p.rotation.coords.iter().all(|v| v.is_finite())
        };
        if hmd_from_camera.is_some_and(|p| !finite(p)) {
            return Err(FrameError::BadCameraPose);
        }
        let index = self.frame_index;
        self.frame_index += 1;

        // Where to search.
        let predictions = self.predict(&pinhole, frame_time_ns, hmd_from_camera);
        let mut unseen_families = families_of(
            self.bodies
                .iter()
                .filter(|b| !b.seen_in(index.wrapping_sub(1))),
        );
        let any_unseen = !unseen_families.is_empty();
        if any_unseen && !self.options.search_per_family {
            unseen_families.clone_from(&self.families);
        }
        let full_due = self.last_full_search.is_none_or(|f| {
            index - f >= u64::from(self.options.full_search_interval_frames.max(1))
        });
        let missing_due = any_unseen
            && self.last_missing_search_ns.is_none_or(|t| {
                (frame_time_ns - t) as f64 >= self.options.missing_body_search_interval_ms * 1e6
                    || frame_time_ns < t
            });
        let regions = merge_regions(predictions);
        let full_downscale = self
            .options
            .full_frame_downscale
            .unwrap_or((image.width() / 640).clamp(1, 2))
            .max(1);
        // The missing-body search looks for the unseen bodies' families only; when those are
        // every configured family it is a full search.
        let full = full_due
            || regions.is_empty()
            || (missing_due && covers(&unseen_families, &self.families));

        let t_detect = Instant::now();
        let mut detections = Vec::new();
        let mut search;
        // Families searched over the whole frame in this frame.
        let mut full_families: Vec<MarkerFamily> = Vec::new();
        if full {
            detections = self
                .detector
                .detect(image, image.full_rect(), full_downscale)?;
            full_families.clone_from(&self.families);
            search = Search::FullFrame;
        } else {
            if missing_due {
                detections.extend(self.detector.detect_families(
                    image,
                    image.full_rect(),
                    full_downscale,
                    Some(&unseen_families),
                )?);
                full_families.clone_from(&unseen_families);
            }
            let mut searched = Vec::new();
            for region in &regions {
                let wanted = if self.options.search_per_family {
                    &region.families
                } else {
                    &self.families
                };
                let families: Vec<MarkerFamily> = wanted
                    .iter()
                    .copied()
                    .filter(|f| !covers(&full_families, &[*f]))
                    .collect();
                if families.is_empty() {
                    continue;
                }
                let k = ((region.smallest_marker_px / self.options.region_marker_min_px).floor()
                    as u32)
                    .clamp(1, 4);
                // A region of markers that stay large once reduced skips the thresholds meant
                // for tiny ones.
                let found = if region.smallest_marker_px / f64::from(k)
                    >= crate::detect::REGION_MIN_MARKER_PX
                {
                    self.detector
                        .detect_in_region(image, region.rect, k, Some(&families))?
                } else {
                    self.detector
                        .detect_families(image, region.rect, k, Some(&families))?
                };
                detections.extend(found);
                searched.push(region.rect);
            }
            search = if missing_due {
                Search::RegionsAndFullFrameFor {
                    regions: searched,
                    families: full_families.clone(),
                }
            } else {
                Search::Regions(searched)
            };
        }
        let mut located = self.locate(detections);
        if !full {
            // A body seen in the last frame that its region lost is looked for in the whole
            // frame at once, with its families' detectors.
            let mut lost_families: Vec<MarkerFamily> =
                families_of(self.bodies.iter().enumerate().filter_map(|(bi, b)| {
                    (b.seen_in(index.wrapping_sub(1)) && !located.iter().any(|l| l.body == bi))
                        .then_some(b)
                }))
                .into_iter()
                .filter(|f| !covers(&full_families, &[*f]))
                .collect();
            if !lost_families.is_empty() && !self.options.search_per_family {
                lost_families.clone_from(&self.families);
            }
            if !lost_families.is_empty() {
                let more = self.detector.detect_families(
                    image,
                    image.full_rect(),
                    full_downscale,
                    Some(&lost_families),
                )?;
                located.extend(self.locate(more));
                let regions = match search {
                    Search::Regions(r)
                    | Search::RegionsAndFullFrameFor { regions: r, .. }
                    | Search::RegionsThenFullFrame(r) => r,
                    Search::FullFrame => Vec::new(),
                };
                search = Search::RegionsThenFullFrame(regions);
            }
        }
        if full {
            self.last_full_search = Some(index);
        }
        if any_unseen && (full || missing_due) {
            self.last_missing_search_ns = Some(frame_time_ns);
        }
        let detect_us = t_detect.elapsed().as_micros() as u64;

        // Refine.
        let t_refine = Instant::now();
        let (located, duplicates) = dedupe(located);
        let mut located = located;
        let lens = Lens::new(intrinsics);
        self.refine(image, &lens, &mut located)?;
        let mut unrefined_markers = Vec::new();
        if self.options.drop_unrefined_markers
            && self.options.refinement == CornerRefinement::EdgeFit
        {
            // The detector's corners are the fallback of a body with no fitted marker: beside a
            // fitted one they only pull the pose (an oblique marker's 0.2–0.8 px corners moved
            // a two-marker calibrator 2 mm).
            let fitted_bodies: std::collections::BTreeSet<usize> = located
                .iter()
                .filter(|l| l.refined)
                .map(|l| l.body)
                .collect();
            located.retain(|l| {
                let keep = l.refined || (l.below_resolution && !fitted_bodies.contains(&l.body));
                if !keep {
                    unrefined_markers.push(self.bodies[l.body].markers[l.marker].name.clone());
                }
                keep
            });
        }
        let refine_us = t_refine.elapsed().as_micros() as u64;

        // Pose.
        let t_pose = Instant::now();
        let undistorted = undistort(&located, &lens);
        let mut bodies = Vec::new();
        let mut missing = Vec::new();
        let mut inconsistent_markers = Vec::new();
        for bi in 0..self.bodies.len() {
            let mut observed: Vec<(usize, &Located, [Point2<f64>; 4])> = located
                .iter()
                .zip(&undistorted)
                .filter(|(l, _)| l.body == bi)
                .map(|(l, u)| (l.marker, l, *u))
                .collect();
            let prior = self.prior(bi, frame_time_ns, hmd_from_camera);
            let mut fit = if observed.is_empty() {
                None
            } else {
                self.body_pose(bi, &pinhole, &observed, prior.as_ref())?
            };
            // A marker that does not agree with the others (hidden in part, its corners
            // wrong) is left out, worst first, while more than one remains.
            while let Some((f, _)) = fit
                && f.reprojection_rms_px > self.options.max_reprojection_rms_px
                && observed.len() > 1
            {
                let worst = observed
                    .iter()
                    .map(|o| self.marker_rms_px(bi, &pinhole, &f, o))
                    .enumerate()
                    .max_by(|(_, a), (_, b)| a.total_cmp(b))
                    .map(|(i, _)| i);
                let Some(worst) = worst else { break };
                let (mi, _, _) = observed.remove(worst);
                inconsistent_markers.push(self.bodies[bi].markers[mi].name.clone());
                fit = self.body_pose(bi, &pinhole, &observed, prior.as_ref())?;
            }
            let track = &mut self.bodies[bi];
            match fit {
                Some((fit, ambiguity))
                    if fit.reprojection_rms_px <= self.options.max_reprojection_rms_px =>
                {
                    let hmd_from_body = hmd_from_camera.map(|h| h * fit.camera_from_body);
                    track.previous = track.last.take();
                    track.last = Some(Observation {
                        time_ns: frame_time_ns,
                        frame_index: index,
                        camera_from_body: fit.camera_from_body,
                        hmd_from_body,
                    });
                    bodies.push(BodyMeasurement {
                        body: track.name.clone(),
                        camera_from_body: fit.camera_from_body,
                        hmd_from_body,
                        quality: PoseQuality {
                            reprojection_rms_px: fit.reprojection_rms_px,
                            position_sigma_mm: fit.position_sigma_mm(),
                            rotation_sigma_deg: fit.rotation_sigma_deg(),
                            markers_used: observed.len() as u32,
                            corners_used: 4 * observed.len() as u32,
                        },
                        covariance: fit.covariance,
                        ambiguity,
                        markers: observed
                            .iter()
                            .map(|(mi, l, _)| {
                                let m = &track.markers[*mi];
                                MarkerMeasurement {
                                    marker: m.name.clone(),
                                    family: m.family,
                                    id: m.id,
                                    corners_px: l.corners_px,
                                    refined: l.refined,
                                }
                            })
                            .collect(),
                    });
                }
                _ => missing.push(track.name.clone()),
            }
        }
        let pose_us = t_pose.elapsed().as_micros() as u64;
        Ok(FrameResult {
            frame_index: index,
            frame_time_ns,
            search,
            bodies,
            missing,
            duplicate_markers: duplicates,
            unrefined_markers,
            inconsistent_markers,
            timings: VisionTimings {
                detect_us,
                refine_us,
                pose_us,
                total_us: start.elapsed().as_micros() as u64,
            },
        })
    }

    /// Search regions around every marker of every body seen in the previous frame.
    fn predict(
        &self,
        pinhole: &Pinhole,
        time_ns: i64,
        hmd_from_camera: Option<&Isometry3<f64>>,
    ) -> Vec<Region> {
        let mut out = Vec::new();
        for (bi, b) in self.bodies.iter().enumerate() {
            // A body seen within the prior's age is looked for where it should be, even if the
            // last frame missed it (a hand passing over it, a marker left out as unfitted).
            let Some(pred) = self.prior(bi, time_ns, hmd_from_camera) else {
                continue;
            };
            for m in &b.markers {
                let camera_from_marker = pred * m.body_from_marker;
                let px: Option<Vec<Point2<f64>>> = pose::marker_object_points(m.edge_mm)
                    .iter()
                    .map(|o| pinhole.project(&(camera_from_marker * o)))
                    .collect();
                let Some(px) = px else { continue };
                let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
                for p in &px {
                    x0 = x0.min(p.x);
                    y0 = y0.min(p.y);
                    x1 = x1.max(p.x);
                    y1 = y1.max(p.y);
                }
                let size = (x1 - x0).max(y1 - y0);
                let margin = (self.options.region_margin_fraction * size)
                    .max(self.options.region_min_margin_px);
                let rect = PixelRect::clipped(
                    x0 - margin,
                    y0 - margin,
                    x1 + margin,
                    y1 + margin,
                    pinhole.width,
                    pinhole.height,
                );
                out.extend(
                    rect.filter(|r| r.width >= 16 && r.height >= 16)
                        .map(|rect| Region {
                            rect,
                            smallest_marker_px: size,
                            backend: self
                                .options
                                .search_per_family
                                .then(|| self.detector.options().backend_for(m.family)),
                            families: vec![m.family],
                        }),
                );
            }
        }
        out
    }

    /// The pose this body is expected to have now, from its last sightings.
    fn prior(
        &self,
        bi: usize,
        time_ns: i64,
        hmd_from_camera: Option<&Isometry3<f64>>,
    ) -> Option<Isometry3<f64>> {
        let b = &self.bodies[bi];
        let last = b.last.as_ref()?;
        if (time_ns - last.time_ns).abs() > self.options.prior_max_age_ns {
            return None;
        }
        if let (Some(h), Some(hmd_from_body)) = (hmd_from_camera, last.hmd_from_body) {
            // The body is assumed static in the headset's world; the head's motion is known.
            return Some(h.inverse() * hmd_from_body);
        }
        match &b.previous {
            Some(prev) if prev.frame_index + 1 == last.frame_index => {
                // Constant velocity in the camera frame.
                let step = last.camera_from_body * prev.camera_from_body.inverse();
                Some(step * last.camera_from_body)
            }
            _ => Some(last.camera_from_body),
        }
    }

    /// Assigns detections to configured markers.
    fn locate(&self, detections: Vec<RawDetection>) -> Vec<Located> {
        let mut out = Vec::new();
        for d in detections {
            for (bi, b) in self.bodies.iter().enumerate() {
                if let Some(mi) = b
                    .markers
                    .iter()
                    .position(|m| m.family.code_set() == d.family.code_set() && m.id == d.id)
                {
                    out.push(Located {
                        detection: d,
                        body: bi,
                        marker: mi,
                        corners_px: d.corners_px,
                        ideal_px: None,
                        refined: false,
                        below_resolution: false,
                    });
                }
            }
        }
        out
    }

    fn refine(
        &self,
        image: &GrayImageView<'_>,
        lens: &Lens,
        located: &mut [Located],
    ) -> Result<(), FrameError> {
        match self.options.refinement {
            CornerRefinement::None => {}
            CornerRefinement::EdgeFit => {
                for l in located.iter_mut() {
                    let cells = u32::from(l.detection.family.bits_per_side()) + 2;
                    match refine::fit_marker_edges(image, Some(lens), &l.corners_px, cells) {
                        refine::EdgeFit::Fitted(ideal) => {
                            l.corners_px = ideal.map(|p| {
                                let d = lens.distort(nalgebra::Vector2::new(p[0], p[1]));
                                [d.x, d.y]
                            });
                            l.ideal_px = Some(ideal);
                            l.refined = true;
                        }
                        refine::EdgeFit::BelowResolution => l.below_resolution = true,
                        refine::EdgeFit::Failed => {}
                    }
                }
            }
            CornerRefinement::OpenCvSubPix { half_window } => {
                if located.is_empty() {
                    return Ok(());
                }
                let mat = image.copy_to_mat(image.full_rect())?;
                for l in located.iter_mut() {
                    let mut pts: Vector<opencv::core::Point2f> = l
                        .corners_px
                        .iter()
                        .map(|p| opencv::core::Point2f::new(p[0] as f32, p[1] as f32))
                        .collect();
                    opencv::imgproc::corner_sub_pix(
                        &mat,
                        &mut pts,
                        Size::new(half_window, half_window),
                        Size::new(-1, -1),
                        TermCriteria::new(
                            opencv::core::TermCriteria_COUNT + opencv::core::TermCriteria_EPS,
                            30,
                            0.01,
                        )?,
                    )?;
                    for (k, p) in pts.iter().enumerate().take(4) {
                        l.corners_px[k] = [f64::from(p.x), f64::from(p.y)];
                    }
                    l.refined = true;
                }
            }
        }
        Ok(())
    }

    /// Reprojection RMS of one observed marker's corners under a body pose, px.
    fn marker_rms_px(
        &self,
        bi: usize,
        pinhole: &Pinhole,
        fit: &PoseFit,
        (mi, _, px): &(usize, &Located, [Point2<f64>; 4]),
    ) -> f64 {
        let m = &self.bodies[bi].markers[*mi];
        let sum: f64 = pose::marker_object_points(m.edge_mm)
            .iter()
            .zip(px)
            .map(|(o, p)| {
                let in_camera = fit.camera_from_body * (m.body_from_marker * o);
                pinhole
                    .project(&in_camera)
                    .map_or(f64::INFINITY, |q| (q - p).norm_squared())
            })
            .sum();
        (sum / 4.0).sqrt()
    }

    /// One pose from all corners of the body's visible markers, ambiguity resolved.
    fn body_pose(
        &self,
        bi: usize,
        pinhole: &Pinhole,
        observed: &[(usize, &Located, [Point2<f64>; 4])],
        prior: Option<&Isometry3<f64>>,
    ) -> Result<Option<(PoseFit, Ambiguity)>, FrameError> {
        let body = &self.bodies[bi];
        let mut correspondences = Vec::with_capacity(4 * observed.len());
        for (mi, _, px) in observed {
            let m = &body.markers[*mi];
            for (o, p) in pose::marker_object_points(m.edge_mm).iter().zip(px) {
                correspondences.push(Correspondence {
                    point_in_body: m.body_from_marker * o,
                    image_px: *p,
                });
            }
        }
        let mut seeds: Vec<Isometry3<f64>> = Vec::new();
        for (mi, _, px) in observed {
            let m = &body.markers[*mi];
            for c in pose::ippe_square(pinhole, m.edge_mm, px)? {
                seeds.push(c.camera_from_marker * m.body_from_marker.inverse());
            }
        }
        if let Some(p) = prior {
            seeds.push(*p);
        }
        let mut unique: Vec<Isometry3<f64>> = Vec::new();
        for s in seeds {
            if !unique
                .iter()
                .any(|u| close(u, &s, SEED_DEDUP.0, SEED_DEDUP.1))
            {
                unique.push(s);
            }
        }
        let mut fits: Vec<PoseFit> = unique
            .iter()
            .filter_map(|s| {
                pose::refine_pose(
                    pinhole,
                    &correspondences,
                    s,
                    self.options.corner_sigma_floor_px,
                )
            })
            .collect();
        fits.sort_by(|a, b| a.cost_px2.total_cmp(&b.cost_px2));
        let Some(best) = fits.first().copied() else {
            return Ok(None);
        };
        let rival = fits.iter().skip(1).find(|f| {
            pose::rotation_angle_deg(
                &f.camera_from_body.rotation,
                &best.camera_from_body.rotation,
            ) > DISTINCT_MINIMUM_DEG
        });
        let sigma2 = best.corner_sigma_px * best.corner_sigma_px;
        match rival {
            Some(r) if r.cost_px2 - best.cost_px2 < self.options.ambiguity_chi2 * sigma2 => {
                match prior {
                    Some(p) => {
                        let d_best =
                            pose::rotation_angle_deg(&best.camera_from_body.rotation, &p.rotation);
                        let d_rival =
                            pose::rotation_angle_deg(&r.camera_from_body.rotation, &p.rotation);
                        let chosen = if d_rival < d_best { *r } else { best };
                        Ok(Some((chosen, Ambiguity::ResolvedByPrior)))
                    }
                    None => Ok(Some((best, Ambiguity::Unresolved))),
                }
            }
            _ => Ok(Some((best, Ambiguity::ResolvedByFit))),
        }
    }
}

fn close(a: &Isometry3<f64>, b: &Isometry3<f64>, deg: f64, mm: f64) -> bool {
    pose::rotation_angle_deg(&a.rotation, &b.rotation) < deg
        && (a.translation.vector - b.translation.vector).norm() < mm
}

/// Keeps one instance per configured marker: the first of detections of the same marker whose
/// centres nearly coincide (two backends, overlapping regions), and of distinct instances the
/// largest.
fn dedupe(located: Vec<Located>) -> (Vec<Located>, u32) {
    let mut out: Vec<Located> = Vec::new();
    let mut duplicates = 0;
    for l in located {
        if let Some(existing) = out
            .iter_mut()
            .find(|o| o.body == l.body && o.marker == l.marker)
        {
            let same_place = distance(&centre(&existing.corners_px), &centre(&l.corners_px))
                < 0.25 * size(&l.corners_px);
            if !same_place {
                duplicates += 1;
                if size(&l.corners_px) > size(&existing.corners_px) {
                    *existing = l;
                }
            }
        } else {
            out.push(l);
        }
    }
    (out, duplicates)
}

fn centre(c: &[[f64; 2]; 4]) -> [f64; 2] {
    [
        c.iter().map(|p| p[0]).sum::<f64>() / 4.0,
        c.iter().map(|p| p[1]).sum::<f64>() / 4.0,
    ]
}
fn distance(a: &[f64; 2], b: &[f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}
fn size(c: &[[f64; 2]; 4]) -> f64 {
    (0..4)
        .map(|i| distance(&c[i], &c[(i + 1) % 4]))
        .sum::<f64>()
        / 4.0
}

/// The distinct marker families of `bodies`, in configuration order.
fn families_of<'a>(bodies: impl Iterator<Item = &'a BodyTrack>) -> Vec<MarkerFamily> {
    let mut out: Vec<MarkerFamily> = Vec::new();
    for m in bodies.flat_map(|b| &b.markers) {
        if !out.contains(&m.family) {
            out.push(m.family);
        }
    }
    out
}

/// Whether searching for `searched` finds every family of `wanted` (a family is found by the
/// detector of its code set).
fn covers(searched: &[MarkerFamily], wanted: &[MarkerFamily]) -> bool {
    wanted
        .iter()
        .all(|w| searched.iter().any(|s| s.code_set() == w.code_set()))
}

/// Merges overlapping regions of the same detector backend, while the merged rectangle is no
/// larger than the two apart, keeping the smallest marker size of each and the families of all.
/// Regions of different backends stay apart: a small AprilTag region overlapping a large ArUco
/// one must not make AprilTag 3 run over both. Two regions whose bounding rectangle is larger
/// than both together (diagonal neighbours; a chain of bodies across the view) stay apart too:
/// merged, they can grow into most of the frame, searched at the reduction of its smallest
/// marker; apart, only their overlap is searched twice, and a marker found in both is one
/// detection ([`dedupe`]).
fn merge_regions(mut regions: Vec<Region>) -> Vec<Region> {
    loop {
        let mut merged = false;
        'outer: for i in 0..regions.len() {
            for j in i + 1..regions.len() {
                let (a, b) = (&regions[i].rect, &regions[j].rect);
                if regions[i].backend == regions[j].backend
                    && a.intersects(b)
                    && a.union(b).area() <= a.area() + b.area()
                {
                    let other = regions.swap_remove(j);
                    let r = &mut regions[i];
                    r.rect = r.rect.union(&other.rect);
                    r.smallest_marker_px = r.smallest_marker_px.min(other.smallest_marker_px);
                    for f in other.families {
                        if !r.families.contains(&f) {
                            r.families.push(f);
                        }
                    }
                    merged = true;
                    break 'outer;
                }
            }
        }
        if !merged {
            return regions;
        }
    }
}

/// Pinhole parameters after checking the intrinsics against the image.
fn check_intrinsics(
    image: &GrayImageView<'_>,
    intrinsics: &Intrinsics,
) -> Result<Pinhole, FrameError> {
    if (image.width(), image.height()) != (intrinsics.width_px(), intrinsics.height_px()) {
        return Err(FrameError::SizeMismatch {
            image_width: image.width(),
            image_height: image.height(),
            intrinsics_width: intrinsics.width_px(),
            intrinsics_height: intrinsics.height_px(),
        });
    }
    let [fx, fy] = intrinsics.focal_px();
    let [cx, cy] = intrinsics.principal_point_px();
    let fov_deg = 2.0 * (f64::from(image.width()) / 2.0 / fx).atan().to_degrees();
    if !(FOV_RANGE_DEG.0..=FOV_RANGE_DEG.1).contains(&fov_deg) {
        return Err(FrameError::AbsurdFieldOfView {
            fov_deg,
            min_deg: FOV_RANGE_DEG.0,
            max_deg: FOV_RANGE_DEG.1,
        });
    }
    let aspect = fy / fx;
    if !(ASPECT_RANGE.0..=ASPECT_RANGE.1).contains(&aspect) {
        return Err(FrameError::AbsurdAspect {
            aspect,
            min: ASPECT_RANGE.0,
            max: ASPECT_RANGE.1,
        });
    }
    Ok(Pinhole {
        fx,
        fy,
        cx,
        cy,
        width: image.width(),
        height: image.height(),
    })
}

/// Corners in undistorted pixel coordinates (the pinhole model the pose uses).
fn undistort(located: &[Located], lens: &Lens) -> Vec<[Point2<f64>; 4]> {
    located
        .iter()
        .map(|l| {
            let ideal = l.ideal_px.unwrap_or_else(|| {
                l.corners_px.map(|p| {
                    let u = lens.undistort(nalgebra::Vector2::new(p[0], p[1]));
                    [u.x, u.y]
                })
            });
            ideal.map(|p| Point2::new(p[0], p[1]))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::detect::DetectorBackend;

    fn region(x: u32, y: u32, width: u32, height: u32) -> Region {
        Region {
            rect: PixelRect {
                x,
                y,
                width,
                height,
            },
            smallest_marker_px: f64::from(width.min(height)) / 2.0,
            backend: Some(DetectorBackend::OpenCvAruco),
            families: vec![MarkerFamily::Aruco { bits: 4, count: 50 }],
        }
    }

    fn rects(regions: Vec<Region>) -> Vec<(u32, u32, u32, u32)> {
        let mut out: Vec<_> = regions
            .iter()
            .map(|r| (r.rect.x, r.rect.y, r.rect.width, r.rect.height))
            .collect();
        out.sort_unstable();
        out
    }

    #[test]
    fn regions_that_mostly_overlap_merge_into_one() {
        let merged = merge_regions(vec![region(100, 100, 200, 200), region(150, 120, 200, 200)]);
        assert_eq!(rects(merged), [(100, 100, 250, 220)]);
    }

    #[test]
    fn diagonal_neighbours_whose_bounding_box_is_larger_than_both_stay_apart() {
        // Touching at one corner: merged they would search 400x400 = 160000 px instead of
        // 2 x 40000.
        let apart = merge_regions(vec![region(0, 0, 200, 200), region(190, 190, 200, 200)]);
        assert_eq!(rects(apart), [(0, 0, 200, 200), (190, 190, 200, 200)]);
    }

    #[test]
    fn a_chain_of_regions_does_not_grow_into_the_whole_frame() {
        let chain: Vec<Region> = (0..6).map(|i| region(i * 180, i * 100, 200, 120)).collect();
        let merged = merge_regions(chain);
        let searched: u64 = merged.iter().map(|r| r.rect.area()).sum();
        assert!(
            searched <= 6 * 200 * 120,
            "{searched} px searched for 6 regions of 24000 px"
        );
    }
}
