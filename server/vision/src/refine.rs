//! Sub-pixel corner refinement by edge fitting.
//!
//! Method: each of the four outer edges of the black square is sampled along its length; at
//! each sample the grey-level profile across the edge (bilinear, from `w` px inside to `w` px
//! outside) locates the edge where the profile crosses midway between the local dark and light
//! levels, measured as the area under the normalised profile (robust to noise, unbiased for a
//! symmetric blur). A profile that falls back on its way out (a plate's dark edge lying in the
//! quiet zone) is not used. A total-least-squares line is fitted to each edge's points with MAD
//! outlier rejection, and the corners are the intersections of adjacent lines. Two passes, the second
//! with a narrower window around the first pass's lines; the first, which only places that
//! window, samples each edge at most 24 times, the second up to 96. Each edge's profile window
//! is sized by the cell across that edge (a tag seen 70–80° from its normal is several times
//! narrower one way than the other), and a marker whose cells are too small for any window to
//! stay inside its black border is reported as below the fit's resolution
//! ([`EdgeFit::BelowResolution`]), apart from a fit that failed ([`EdgeFit::Failed`]).
//!
//! Like the edge refinement of AprilTag 3 (`refine_edges`) and the line fitting of ArUco's
//! `CORNER_REFINE_CONTOUR`, it uses the whole edge rather than a window at the corner, which is
//! why it beats `cornerSubPix` (a saddle/gradient-orthogonality fit on a few pixels around each
//! corner, which a corner that is not a saddle — the marker's outer corner — biases).
//!
//! Assumes a dark square on a lighter quiet zone at least `w` px wide. Edges are straight in the
//! ideal pinhole image, so with a [`Lens`] the profiles are sampled in the real image but the
//! lines are fitted, and the corners returned, in ideal (undistorted) pixel coordinates.

use nalgebra::{Matrix2, Vector2};

use crate::image::GrayImageView;
use crate::lens::Lens;

/// How to refine detected corners to sub-pixel precision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CornerRefinement {
    /// The detector's corners as they are.
    None,
    /// OpenCV `cornerSubPix` with a `(2 half_window + 1)²` window.
    OpenCvSubPix { half_window: i32 },
    /// Edge fitting (this module).
    EdgeFit,
}

/// Minimum dark-to-light contrast (grey levels) of a profile used for fitting.
const MIN_CONTRAST: f64 = 12.0;
/// Largest fall of an edge profile on its way from dark to light, as a fraction of its
/// contrast, before it counts as something in the quiet zone (noise at σ = 2 grey levels on a
/// 150-level edge falls by about 0.05; on the real photos of the tests, 0.2 rejects good
/// profiles of JPEG-ringing edges).
const MAX_PROFILE_DIP: f64 = 0.25;
/// ... and never less than this many grey levels (low-contrast edges are noisier).
const MIN_DIP_GREY: f64 = 8.0;
/// Profile sample spacing, px.
const PROFILE_STEP_PX: f64 = 0.5;
/// Fewest points on one edge to fit a line.
const MIN_EDGE_POINTS: usize = 4;
/// Most profiles per edge: one per pixel of edge up to this (more buys little: the line error
/// falls as 1/√n and is already far below the corner target).
const MAX_EDGE_POINTS: usize = 96;
/// Most profiles per edge in the first, wide pass, which only places the second pass's narrow
/// window (±1.5–3 px) on the edge, so a line within a fraction of a pixel is enough; its
/// profiles are the long ones (up to 33 samples against 13), so with 96 it took two thirds of
/// the refinement's time.
const COARSE_EDGE_POINTS: usize = 24;

/// What the edge fit made of a marker's corners.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EdgeFit {
    /// The corners where the fitted edges meet.
    Fitted([[f64; 2]; 4]),
    /// The marker is too small, or seen too obliquely, for its edges to be fitted: a cell
    /// spans under [`MIN_CELL_ACROSS_PX`] across some edge (the profile would reach past the
    /// black border into the code), the cells average under [`MIN_MEAN_CELL_PX`], or an edge
    /// is too short to sample clear of its corners. Nothing is known about the corners beyond
    /// what the detector found.
    BelowResolution,
    /// The fit was attempted and did not hold: an edge without contrast or without enough
    /// clean profiles, or corners that moved further than a third of a cell. An edge is then
    /// hidden, or the detector's quad is not the marker's outline.
    Failed,
}

/// Smallest cell, px, across an edge (measured towards the opposite edge) for that edge to be
/// fitted: the narrowest profile window, 1.5 px, then still ends inside the black border.
pub const MIN_CELL_ACROSS_PX: f64 = 1.5;
/// Smallest mean cell, px (the mean edge over the cells per side).
pub const MIN_MEAN_CELL_PX: f64 = 2.0;

/// Refines the four corners (image px, OpenCV order: clockwise in the image) of a dark square
/// whose data cells are `edge_cells` (= bits + 2) per side. Returns `None` if the marker is too
/// small to fit, an edge lacks contrast, or the result moved further than a third of a cell
/// from the input ([`fit_marker_edges`] tells these apart).
pub fn edge_fit(
    image: &GrayImageView<'_>,
    corners: &[[f64; 2]; 4],
    edge_cells: u32,
) -> Option<[[f64; 2]; 4]> {
    edge_fit_ideal(image, None, corners, edge_cells)
}

/// Like [`edge_fit`] for a camera with lens distortion: `corners` in image px, the result in
/// ideal pinhole px of the same camera matrix (`lens.distort` maps it back to the image).
pub fn edge_fit_ideal(
    image: &GrayImageView<'_>,
    lens: Option<&Lens>,
    corners: &[[f64; 2]; 4],
    edge_cells: u32,
) -> Option<[[f64; 2]; 4]> {
    match fit_marker_edges(image, lens, corners, edge_cells) {
        EdgeFit::Fitted(c) => Some(c),
        EdgeFit::BelowResolution | EdgeFit::Failed => None,
    }
}

/// [`edge_fit_ideal`] with the reason when there is no fit.
///
/// The fit starts from the detector's corners and, where that fails, from them grown by half a
/// pixel (see [`START_GROWTH_PX`]). The profile windows are first sized by the marker's mean
/// cell. Where that fit does not hold
/// and the mean cell's window reaches past the black border across some edge, that edge's
/// window is sized by the cell across it (the marker's extent towards the
/// opposite edge over the cells per side) and the fit is tried again: seen 70–80° from its
/// normal a tag is several times narrower one way than the other, and a window sized by the
/// mean reaches past the black border into the code across the long edges, where a white cell
/// makes the profile fall back and leaves too few points to fit. The mean-cell windows stay the
/// first choice because they average more of each edge's blur profile where they fit inside the
/// border (narrower ones moved a 50 mm marker's pose by 1 mm on simulated frames).
pub fn fit_marker_edges(
    image: &GrayImageView<'_>,
    lens: Option<&Lens>,
    corners: &[[f64; 2]; 4],
    edge_cells: u32,
) -> EdgeFit {
    let lens = lens.filter(|l| !l.is_identity());
    let c: Vec<Vector2<f64>> = corners
        .iter()
        .map(|p| {
            let v = Vector2::new(p[0], p[1]);
            lens.map_or(v, |l| l.undistort(v))
        })
        .collect();
    let c = [c[0], c[1], c[2], c[3]];
    let cells = f64::from(edge_cells.max(3));
    let mean_edge = (0..4).map(|i| (c[(i + 1) % 4] - c[i]).norm()).sum::<f64>() / 4.0;
    let cell = mean_edge / cells;
    if cell.is_nan() {
        return EdgeFit::Failed;
    }
    if cell < MIN_MEAN_CELL_PX {
        return EdgeFit::BelowResolution;
    }
    // OpenCV's contour corners lie on the marker's boundary pixels, up to half a pixel inside
    // its edges; where a small marker's profiles reach only 1.5 px either side, that can leave
    // an edge at the end of its profiles. A start grown by half a pixel is the second try.
    if let Some(fitted) = fit_with_windows(image, lens, &c, cell, &[cell; 4]) {
        return EdgeFit::Fitted(fitted);
    }
    let starts = [c, grown(&c, START_GROWTH_PX)];
    if let Some(fitted) = fit_with_windows(image, lens, &starts[1], cell, &[cell; 4]) {
        return EdgeFit::Fitted(fitted);
    }
    // The cell across each edge: the mean distance of the two opposite corners from its line.
    let mut cell_across = [0.0; 4];
    for (i, across) in cell_across.iter_mut().enumerate() {
        let (a, b) = (c[i], c[(i + 1) % 4]);
        let d = b - a;
        let length = d.norm();
        let n = Vector2::new(-d.y, d.x) / length;
        let depth = ((c[(i + 2) % 4] - a).dot(&n).abs() + (c[(i + 3) % 4] - a).dot(&n).abs()) / 2.0;
        *across = depth / cells;
        if !(across.is_finite() && *across >= MIN_CELL_ACROSS_PX) {
            return EdgeFit::BelowResolution;
        }
        // Every profile keeps clear of the corners, where the neighbouring edge's blur reaches.
        if (coarse_half_width(*across) + 1.5) / length >= MAX_CORNER_SKIP {
            return EdgeFit::BelowResolution;
        }
    }
    // Only the edges across which the mean cell's window reaches past the black border get the
    // narrower window; if there is none, the mean-cell fit's failure stands (a narrower window
    // elsewhere only holds fits that are off).
    let reaches_past_border = |across: f64| coarse_half_width(cell) > across;
    if !cell_across.iter().any(|&a| reaches_past_border(a)) {
        return EdgeFit::Failed;
    }
    let windows = cell_across.map(|a| if reaches_past_border(a) { a } else { cell });
    starts
        .iter()
        .find_map(|start| fit_with_windows(image, lens, start, cell, &windows))
        .map_or(EdgeFit::Failed, EdgeFit::Fitted)
}

/// How far the second start moves each edge of the detector's quad outwards, px.
const START_GROWTH_PX: f64 = 0.5;

/// The quad `c` with each corner moved away from the centre along its diagonal so that every
/// edge of a square moves `px` outwards.
fn grown(c: &[Vector2<f64>; 4], px: f64) -> [Vector2<f64>; 4] {
    let centre = c.iter().sum::<Vector2<f64>>() / 4.0;
    c.map(|p| {
        let out = p - centre;
        let length = out.norm();
        if length > 0.0 {
            p + out / length * (px * std::f64::consts::SQRT_2)
        } else {
            p
        }
    })
}

/// The two passes of the edge fit from the corners `c` (ideal px), each edge's profile windows
/// sized by `window_cell_px[i]`; `None` if an edge or an intersection fails, or a corner moved
/// further than a third of the mean cell `cell_px`.
fn fit_with_windows(
    image: &GrayImageView<'_>,
    lens: Option<&Lens>,
    c: &[Vector2<f64>; 4],
    cell_px: f64,
    window_cell_px: &[f64; 4],
) -> Option<[[f64; 2]; 4]> {
    let mut current = *c;
    for pass in 0..2 {
        let mut lines = [(Vector2::zeros(), Vector2::zeros()); 4];
        for (i, line) in lines.iter_mut().enumerate() {
            let (half_width, max_points) = if pass == 0 {
                (coarse_half_width(window_cell_px[i]), COARSE_EDGE_POINTS)
            } else {
                ((0.3 * window_cell_px[i]).clamp(1.5, 3.0), MAX_EDGE_POINTS)
            };
            *line = fit_edge(image, lens, &current, i, half_width, max_points)?;
        }
        let mut next = current;
        for (i, corner) in next.iter_mut().enumerate() {
            *corner = intersect(lines[(i + 3) % 4], lines[i])?;
        }
        current = next;
    }
    let max_shift = (0..4)
        .map(|i| (current[i] - c[i]).norm())
        .fold(0.0, f64::max);
    if max_shift.is_nan() || max_shift > (cell_px / 3.0).max(1.5) {
        return None;
    }
    Some(current.map(|p| [p.x, p.y]))
}

/// Half-width of the first pass's profiles across an edge with cells `cell_across` px wide.
fn coarse_half_width(cell_across: f64) -> f64 {
    (0.45 * cell_across).clamp(1.5, 8.0)
}

/// Profiles keep clear of this fraction of an edge at each end at most.
const MAX_CORNER_SKIP: f64 = 0.4;

/// Fits edge `i` (from corner `i` to corner `i + 1`, ideal px): returns a point on the line and
/// its unit direction, ideal px.
fn fit_edge(
    image: &GrayImageView<'_>,
    lens: Option<&Lens>,
    corners: &[Vector2<f64>; 4],
    i: usize,
    half_width: f64,
    max_points: usize,
) -> Option<(Vector2<f64>, Vector2<f64>)> {
    let a = corners[i];
    let b = corners[(i + 1) % 4];
    let centre = corners.iter().sum::<Vector2<f64>>() / 4.0;
    let length = (b - a).norm();
    let d = (b - a) / length;
    let mut n = Vector2::new(-d.y, d.x);
    if n.dot(&((a + b) / 2.0 - centre)) < 0.0 {
        n = -n;
    }
    // Keep clear of the corners, where the neighbouring edge's blur reaches.
    let skip = (half_width + 1.5) / length;
    if skip >= MAX_CORNER_SKIP {
        return None;
    }
    let samples = ((length * (1.0 - 2.0 * skip)) as usize).clamp(MIN_EDGE_POINTS, max_points);
    let steps = (half_width / PROFILE_STEP_PX).round() as i32;
    let ends = 2.min(steps as usize);
    let mut points = Vec::with_capacity(samples);
    let mut profile = Vec::with_capacity(2 * steps as usize + 1);
    for k in 0..samples {
        let t = skip + (1.0 - 2.0 * skip) * (k as f64 + 0.5) / samples as f64;
        let ideal = a + (b - a) * t;
        // Where the sample and its normal fall in the real image.
        let (p, n) = match lens {
            None => (ideal, n),
            Some(l) => {
                let p = l.distort(ideal);
                let along = l.distort(ideal + n) - p;
                (p, along / along.norm())
            }
        };
        profile.clear();
        let mut inside = true;
        for j in -steps..=steps {
            let q = p + n * (f64::from(j) * PROFILE_STEP_PX);
            match image.bilinear(q.x, q.y) {
                Some(v) => profile.push(v),
                None => {
                    inside = false;
                    break;
                }
            }
        }
        if !inside {
            continue;
        }
        let dark = profile[..ends].iter().sum::<f64>() / ends as f64;
        let light = profile[profile.len() - ends..].iter().sum::<f64>() / ends as f64;
        let contrast = light - dark;
        if contrast < MIN_CONTRAST {
            continue;
        }
        // A blurred step rises monotonically (up to noise). A profile that falls back on its
        // way out has something else in the quiet zone — the dark edge of a plate lying over
        // it — which would pull the edge outwards: such profiles are not used.
        let dip_limit = (MAX_PROFILE_DIP * contrast).max(MIN_DIP_GREY);
        let mut highest = f64::MIN;
        let falls_back = profile.iter().any(|&v| {
            highest = highest.max(v);
            highest - v > dip_limit
        });
        if falls_back {
            continue;
        }
        // Area under the normalised profile from -w to +w (midpoint rule over bins of one
        // step) is w - s_edge for an ideal step at s_edge.
        let area: f64 =
            profile.iter().map(|v| (v - dark) / contrast).sum::<f64>() * PROFILE_STEP_PX;
        let span = (f64::from(steps) + 0.5) * PROFILE_STEP_PX;
        let s_edge = span - area;
        if s_edge.abs() > half_width {
            continue;
        }
        let found = p + n * s_edge;
        points.push(lens.map_or(found, |l| l.undistort(found)));
    }
    let mut line = fit_line(&points)?;
    // One round of outlier rejection (occlusion, glare, neighbouring structure).
    let residuals: Vec<f64> = points.iter().map(|p| distance(line, p)).collect();
    let mut sorted = residuals.clone();
    sorted.sort_by(f64::total_cmp);
    let mad = sorted[sorted.len() / 2] * 1.4826;
    let limit = (3.0 * mad).max(0.05);
    let kept: Vec<Vector2<f64>> = points
        .iter()
        .zip(&residuals)
        .filter(|(_, r)| **r <= limit)
        .map(|(p, _)| *p)
        .collect();
    if kept.len() < points.len() {
        line = fit_line(&kept)?;
    }
    Some(line)
}

fn distance((p0, d): (Vector2<f64>, Vector2<f64>), p: &Vector2<f64>) -> f64 {
    let v = p - p0;
    (v.x * d.y - v.y * d.x).abs()
}

/// Total-least-squares line: centroid and principal direction.
fn fit_line(points: &[Vector2<f64>]) -> Option<(Vector2<f64>, Vector2<f64>)> {
    if points.len() < MIN_EDGE_POINTS {
        return None;
    }
    let mean = points.iter().sum::<Vector2<f64>>() / points.len() as f64;
    let mut scatter = Matrix2::zeros();
    for p in points {
        let v = p - mean;
        scatter += v * v.transpose();
    }
    let eig = scatter.symmetric_eigen();
    let k = if eig.eigenvalues[0] > eig.eigenvalues[1] {
        0
    } else {
        1
    };
    let d = eig.eigenvectors.column(k).into_owned();
    Some((mean, d))
}

fn intersect(
    (p, d): (Vector2<f64>, Vector2<f64>),
    (q, e): (Vector2<f64>, Vector2<f64>),
) -> Option<Vector2<f64>> {
    // p + s d = q + t e
    let m = Matrix2::new(d.x, -e.x, d.y, -e.y);
    let det = m.determinant();
    if det.abs() < 1e-6 {
        return None;
    }
    let st = m.try_inverse()? * (q - p);
    Some(p + d * st.x)
}
