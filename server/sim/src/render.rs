//! The renderer: per-pixel ray casting with supersampling, time sampling for motion blur and a
//! per-row pose for the rolling shutter.
//!
//! For every sample, the pixel position is turned into a ray by inverting the true distortion
//! exactly ([`crate::camera::pixel_ray`]), the ray is intersected with every plate whose image
//! bounding box contains the pixel (a plane; with a flatness error, the bowed surface by
//! fixed-point iteration on the ray parameter), and the nearest hit is shaded by looking up the
//! printed cell. Rays that hit no plate see the background plane. Pixels far from every plate and
//! occluder (most of a frame) see only the smooth background texture and take one sample at the
//! pixel centre (through a precomputed undistortion map) per instant: every time slice, or the
//! first, middle and last of them when there are more than three.
//!
//! Samples sit on a rotated `n × n` grid inside the pixel (`[i − ½, i + ½]`): sample `(a, b)` at
//! `((a + (b + ½)/n)/n, (b + (a + ½)/n)/n)`, so that the `n²` samples have `n²` distinct x and
//! distinct y offsets. A regular grid has only `n` of each, and an edge nearly parallel to a pixel
//! axis is then quantised to `1/n` px along its whole length (a systematic shift of up to
//! `1/(2n)` px that no averaging removes); the rotated grid quantises it to `1/n²` px. With an
//! exposure, sample `q` is taken at time slice `5q mod m` of `m`, so each slice spans the pixel.
//! After sampling: illumination gain, separable Gaussian blur, Gaussian noise, rounding to u8.

use nalgebra::{Isometry3, Vector3};
use rand_distr::{Distribution, Normal};

use crate::camera::project;
use crate::image::GrayImage;
use crate::sim::{Occluder, Plate, STREAM_NOISE, SimFrame, Simulator, rng_for, seconds};

/// Grey level of the printed black (toner on paper is not 0).
pub const INK: f32 = 22.0;
/// Grey level of the white paper.
pub const PAPER: f32 = 232.0;
/// Grey level of the plate around the quiet zone.
pub const PLATE: f32 = 96.0;
/// Grey level of a plate seen from behind.
pub const PLATE_BACK: f32 = 70.0;
/// Grey level of an occluder (a gloved finger).
pub const OCCLUDER: f32 = 168.0;
/// Background without texture, or where the ray misses the background plane.
pub const BACKGROUND: f32 = 110.0;

/// Grey level at `(x, y)` of the plate (marker frame), and a rank that breaks depth ties
/// between coplanar plates in favour of the printed area.
fn shade(plate: &Plate, x: f64, y: f64, front: bool) -> (f32, u8) {
    if !front {
        return (PLATE_BACK, 2);
    }
    let h = plate.edge_mm / 2.0;
    if x.abs() < h && y.abs() < h {
        let n = plate.pattern.cells();
        let col = (((x + h) / plate.cell_mm) as usize).min(n - 1);
        let row = (((h - y) / plate.cell_mm) as usize).min(n - 1);
        return (
            if plate.pattern.is_white(row, col) {
                PAPER
            } else {
                INK
            },
            0,
        );
    }
    if x.abs() <= plate.quiet_half_mm && y.abs() <= plate.quiet_half_mm {
        return (PAPER, 0);
    }
    (PLATE, 1)
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn lattice(ix: i64, iy: i64, seed: u64) -> f64 {
    let h = splitmix(
        seed ^ (ix as u64).wrapping_mul(0x9E37_79B1)
            ^ (iy as u64).wrapping_mul(0x85EB_CA77_C2B2_AE63),
    );
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Smooth value noise in [0, 1] with unit lattice spacing.
fn value_noise(x: f64, y: f64, seed: u64) -> f64 {
    let (xf, yf) = (x.floor(), y.floor());
    let (ix, iy) = (xf as i64, yf as i64);
    let s = |v: f64| v * v * (3.0 - 2.0 * v);
    let (u, v) = (s(x - xf), s(y - yf));
    let a = lattice(ix, iy, seed);
    let b = lattice(ix + 1, iy, seed);
    let c = lattice(ix, iy + 1, seed);
    let d = lattice(ix + 1, iy + 1, seed);
    (a + (b - a) * u) * (1.0 - v) + (c + (d - c) * u) * v
}

/// An axis-aligned square of the image, px, with the plate pieces at its corners (top-left,
/// top-right, bottom-left, bottom-right; `None`: off the plate).
#[derive(Clone, Copy)]
struct Square {
    u: f64,
    v: f64,
    side: f64,
    pieces: [Option<(u8, u32)>; 4],
}

/// Poses for one instant.
struct Slice {
    hmd_from_camera: Isometry3<f64>,
    plate_from_camera: Vec<Isometry3<f64>>,
}

struct Renderer<'a> {
    sim: &'a Simulator,
    occluders: &'a [Occluder],
    slices: Vec<Slice>,
    slices_per_group: usize,
    rows_vary: bool,
    /// Per plate: inclusive pixel bounding box, or `None` when it cannot be seen.
    boxes: Vec<Option<[i64; 4]>>,
}

impl Renderer<'_> {
    fn slice_at(&self, t_s: f64) -> Slice {
        let hmd_from_camera = self.sim.scene.head.hmd_from_camera(t_s);
        let camera_from_hmd = hmd_from_camera.inverse();
        let plate_from_camera = self
            .sim
            .plates
            .iter()
            .map(|p| {
                let hmd_from_body = self.sim.scene.bodies[p.body].motion.hmd_from_body(t_s);
                (camera_from_hmd * hmd_from_body * p.body_from_marker).inverse()
            })
            .collect();
        Slice {
            hmd_from_camera,
            plate_from_camera,
        }
    }

    fn background(&self, ray: &Vector3<f64>, hmd_from_camera: &Isometry3<f64>) -> f32 {
        if !self.sim.settings.render.background_texture {
            return BACKGROUND;
        }
        let o = hmd_from_camera.translation.vector;
        let d = hmd_from_camera.rotation * ray;
        if d.z < 1e-9 {
            return BACKGROUND;
        }
        let t = (self.sim.scene.background_z_mm - o.z) / d.z;
        if t.is_nan() || t <= 0.0 {
            return BACKGROUND;
        }
        let (x, y) = (o.x + t * d.x, o.y + t * d.y);
        let seed = self.sim.scene.background_seed;
        let n = 0.6 * value_noise(x / 45.0, y / 45.0, seed)
            + 0.4 * value_noise(x / 12.0, y / 12.0, seed ^ 1);
        (40.0 + 150.0 * n) as f32
    }

    /// Grey level of the nearest plate hit by `ray`, `None` if it hits none.
    fn hit_value(&self, ray: &Vector3<f64>, slice: &Slice, plates: &[usize]) -> Option<f32> {
        let mut best: Option<(f64, u8, f32)> = None;
        for &i in plates {
            let plate = &self.sim.plates[i];
            let pfc = &slice.plate_from_camera[i];
            if let Some((depth, x, y)) = plate.intersect(pfc, ray) {
                let (value, rank) = shade(plate, x, y, pfc.translation.vector.z > 0.0);
                let better = match best {
                    None => true,
                    Some((bd, br, _)) => {
                        if (depth - bd).abs() <= 1e-7 * bd {
                            rank < br
                        } else {
                            depth < bd
                        }
                    }
                };
                if better {
                    best = Some((depth, rank, value));
                }
            }
        }
        best.map(|(_, _, v)| v)
    }

    /// The convex piece of plate `i` that `ray` hits: a code cell, one of the four bands of the
    /// quiet zone or of the plate margin, or the back. Pixels whose four corners fall in the
    /// same piece are uniform (see [`Renderer::render_row`]).
    fn region(&self, ray: &Vector3<f64>, slice: &Slice, i: usize) -> Option<(u8, u32)> {
        let plate = &self.sim.plates[i];
        let pfc = &slice.plate_from_camera[i];
        let (_, x, y) = plate.intersect(pfc, ray)?;
        if pfc.translation.vector.z <= 0.0 {
            return Some((3, 0));
        }
        let h = plate.edge_mm / 2.0;
        if x.abs() < h && y.abs() < h {
            let n = plate.pattern.cells();
            let col = (((x + h) / plate.cell_mm) as usize).min(n - 1);
            let row = (((h - y) / plate.cell_mm) as usize).min(n - 1);
            return Some((0, (row * n + col) as u32));
        }
        let (kind, inner) = if x.abs() <= plate.quiet_half_mm && y.abs() <= plate.quiet_half_mm {
            (1, h)
        } else {
            (2, plate.quiet_half_mm)
        };
        let band = if y >= inner {
            0
        } else if y <= -inner {
            1
        } else if x >= inner {
            2
        } else {
            3
        };
        Some((kind, band))
    }

    /// The mean grey level over `square`, where plate `i` is the only plate that can be seen
    /// and nothing moves during the exposure: the square is split into quadrants until each lies
    /// in one piece of the plate (a piece is convex and uniform, so a quadrant whose corners
    /// fall in the same piece is inside it), down to `depth` halvings; a quadrant still
    /// straddling a boundary then takes the value at its centre.
    ///
    /// This is the pixel-area integral a camera's sensor makes, to within the area of the last
    /// quadrants along the boundaries (1/2^depth px wide). A fixed pattern of point samples
    /// misplaces an edge by a different amount at each of its positions within a pixel, and
    /// along an edge at 45° every pixel sees the same position: with the 2 × 2 rotated grid the
    /// edges of a marker turned 45° in the image were 0.15 px off (0.02 px turned 8°), which no
    /// fit along the edge averages out, and which tilted a face-on 50 mm tag at 650 mm by 4–10°.
    fn square_mean(
        &self,
        slice: &Slice,
        i: usize,
        background: &mut dyn FnMut() -> f32,
        square: Square,
        depth: u32,
    ) -> f32 {
        let Square { u, v, side, pieces } = square;
        let h = side / 2.0;
        let uniform = pieces[0].is_some() && pieces.iter().all(|p| *p == pieces[0]);
        let off_plate = pieces.iter().all(Option::is_none);
        if uniform || off_plate || depth == 0 {
            return self
                .ray(u + h, v + h)
                .and_then(|ray| self.hit_value(&ray, slice, &[i]))
                .unwrap_or_else(background);
        }
        let piece = |pu: f64, pv: f64| self.ray(pu, pv).and_then(|r| self.region(&r, slice, i));
        let [tl, tr, bl, br] = pieces;
        let (top, left, centre) = (piece(u + h, v), piece(u, v + h), piece(u + h, v + h));
        let (right, bottom) = (piece(u + side, v + h), piece(u + h, v + side));
        let quadrants = [
            (u, v, [tl, top, left, centre]),
            (u + h, v, [top, tr, centre, right]),
            (u, v + h, [left, centre, bl, bottom]),
            (u + h, v + h, [centre, right, bottom, br]),
        ];
        quadrants
            .into_iter()
            .map(|(qu, qv, pieces)| {
                let q = Square {
                    u: qu,
                    v: qv,
                    side: h,
                    pieces,
                };
                self.square_mean(slice, i, background, q, depth - 1)
            })
            .sum::<f32>()
            / 4.0
    }

    /// The ray through image point `(u, v)` px of the true camera (`None` where the lens model
    /// has no inverse).
    fn ray(&self, u: f64, v: f64) -> Option<Vector3<f64>> {
        let k = &self.sim.true_intrinsics;
        if self.sim.ray_map.is_empty() {
            let [fx, fy] = k.focal_px();
            let [cx, cy] = k.principal_point_px();
            Some(Vector3::new((u - cx) / fx, (v - cy) / fy, 1.0))
        } else {
            crate::camera::pixel_ray(k, [u, v])
        }
    }

    fn centre_ray(&self, x: u32, y: u32) -> Option<Vector3<f64>> {
        let k = &self.sim.true_intrinsics;
        if self.sim.ray_map.is_empty() {
            let [fx, fy] = k.focal_px();
            let [cx, cy] = k.principal_point_px();
            return Some(Vector3::new(
                (f64::from(x) - cx) / fx,
                (f64::from(y) - cy) / fy,
                1.0,
            ));
        }
        let [a, b] = *self
            .sim
            .ray_map
            .get(y as usize * k.width_px() as usize + x as usize)?;
        (a.is_finite() && b.is_finite()).then(|| Vector3::new(a, b, 1.0))
    }

    fn render_row(&self, y: u32, out: &mut [f32]) {
        let s = self.sim.settings.render.supersample.max(1) as usize;
        let m = self.slices_per_group;
        let group = if self.rows_vary { y as usize } else { 0 };
        let slices = &self.slices[group * m..(group + 1) * m];
        let yi = i64::from(y);
        let row_plates: Vec<(usize, [i64; 4])> = self
            .boxes
            .iter()
            .enumerate()
            .filter_map(|(i, b)| b.filter(|b| b[1] <= yi && yi <= b[3]).map(|b| (i, b)))
            .collect();
        let row_occluders: Vec<&Occluder> = self
            .occluders
            .iter()
            .filter(|o| (f64::from(y) - o.center_px[1]).abs() <= o.radius_px + 1.0)
            .collect();
        let mut plates = Vec::with_capacity(row_plates.len());
        let mut background: Vec<Option<f32>> = vec![None; m];
        type Corner = Option<((u8, u32), Vector3<f64>)>;
        let mut cached: Option<(usize, usize, (Corner, Corner))> = None;
        let bowed = self.sim.settings.errors.flatness_mm != 0.0;
        let adaptive = self.sim.settings.render.adaptive;
        for (x, px) in out.iter_mut().enumerate() {
            let xi = x as i64;
            plates.clear();
            plates.extend(
                row_plates
                    .iter()
                    .filter(|(_, b)| b[0] <= xi && xi <= b[2])
                    .map(|(i, _)| *i),
            );
            let near_occluder = row_occluders
                .iter()
                .any(|o| (x as f64 - o.center_px[0]).abs() <= o.radius_px + 1.0);
            if plates.is_empty() && !near_occluder {
                // The background is smooth (features of 10 px and more): the first, middle and
                // last instants of the exposure are enough to blur it.
                *px = match self.centre_ray(x as u32, y) {
                    Some(ray) if m <= 3 => {
                        slices
                            .iter()
                            .map(|sl| self.background(&ray, &sl.hmd_from_camera))
                            .sum::<f32>()
                            / m as f32
                    }
                    Some(ray) => {
                        [0, m / 2, m - 1]
                            .iter()
                            .map(|&j| self.background(&ray, &slices[j].hmd_from_camera))
                            .sum::<f32>()
                            / 3.0
                    }
                    None => 0.0,
                };
                continue;
            }
            // A pixel whose four corners fall in the same convex piece of its only plate is
            // uniform: under a homography the pixel maps to the quadrilateral of its corners,
            // which a convex piece containing them contains. (Lens distortion bends the pixel's
            // sides by ~1e-4 px, negligible; a bowed plate and motion blur take every sample.)
            if adaptive && plates.len() == 1 && !near_occluder && m == 1 && !bowed {
                let i = plates[0];
                let corner = |cu: f64, cv: f64| {
                    let ray = self.ray(cu, cv)?;
                    self.region(&ray, &slices[0], i).map(|r| (r, ray))
                };
                let (xf, yf) = (x as f64, f64::from(y));
                let right = (corner(xf + 0.5, yf - 0.5), corner(xf + 0.5, yf + 0.5));
                let left = match cached.take() {
                    Some((cx_, ci, l)) if cx_ + 1 == x && ci == i => l,
                    _ => (corner(xf - 0.5, yf - 0.5), corner(xf - 0.5, yf + 0.5)),
                };
                cached = Some((x, i, right));
                if let (Some((a, ray)), Some((b, _)), Some((c, _)), Some((d, _))) =
                    (left.0, left.1, right.0, right.1)
                {
                    if a == b && a == c && a == d {
                        if let Some(v) = self.hit_value(&ray, &slices[0], &plates) {
                            *px = v;
                            continue;
                        }
                    }
                }
                let depth = self.sim.settings.render.boundary_depth;
                let pieces = [left.0, right.0, left.1, right.1].map(|c| c.map(|(p, _)| p));
                if depth > 0 && s > 1 && pieces.iter().any(Option::is_some) {
                    let mut background_value = None;
                    let mut background = || {
                        *background_value.get_or_insert_with(|| {
                            self.centre_ray(x as u32, y)
                                .map_or(0.0, |c| self.background(&c, &slices[0].hmd_from_camera))
                        })
                    };
                    let square = Square {
                        u: xf - 0.5,
                        v: yf - 0.5,
                        side: 1.0,
                        pieces,
                    };
                    *px = self.square_mean(&slices[0], i, &mut background, square, depth);
                    continue;
                }
            } else {
                cached = None;
            }
            // Rays that miss every plate see the smooth background; it is evaluated once per
            // pixel and instant, at the pixel centre.
            background.iter_mut().for_each(|b| *b = None);
            let centre = self.centre_ray(x as u32, y);
            let mut sum = 0.0f32;
            for sy in 0..s {
                for sx in 0..s {
                    // Rotated grid ("n-rooks"): all n² samples have distinct x and distinct y.
                    let sf = s as f64;
                    let u = x as f64 - 0.5 + (sx as f64 + (sy as f64 + 0.5) / sf) / sf;
                    let v = f64::from(y) - 0.5 + (sy as f64 + (sx as f64 + 0.5) / sf) / sf;
                    if row_occluders
                        .iter()
                        .any(|o| (u - o.center_px[0]).hypot(v - o.center_px[1]) <= o.radius_px)
                    {
                        sum += OCCLUDER;
                        continue;
                    }
                    let Some(ray) = self.ray(u, v) else { continue };
                    let q = sy * s + sx;
                    let j = (q * 5) % m;
                    sum += match self.hit_value(&ray, &slices[j], &plates) {
                        Some(v) => v,
                        None => *background[j].get_or_insert_with(|| match &centre {
                            Some(c) => self.background(c, &slices[j].hmd_from_camera),
                            None => 0.0,
                        }),
                    };
                }
            }
            *px = sum / (s * s) as f32;
        }
    }
}

/// Image bounding box of a plate over a set of instants, expanded by `margin` px; `None` if it
/// is behind the camera at every instant.
fn plate_box(
    sim: &Simulator,
    plate: &Plate,
    slices: &[&Isometry3<f64>],
    margin: f64,
) -> Option<[i64; 4]> {
    let k = &sim.true_intrinsics;
    let (w, h) = (i64::from(k.width_px()), i64::from(k.height_px()));
    let half = plate.plate_half_mm;
    let z_low = plate.bow_z(half).min(0.0);
    let z_high = plate.bow_mm.max(0.0);
    let mut bbox = [
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    ];
    let mut any = false;
    let mut behind = false;
    const STEPS: usize = 8;
    for pfc in slices {
        let camera_from_plate = pfc.inverse();
        for z in [z_low, z_high] {
            for e in 0..4 {
                for step in 0..STEPS {
                    let s = -half + 2.0 * half * step as f64 / STEPS as f64;
                    let (x, y) = match e {
                        0 => (s, half),
                        1 => (half, -s),
                        2 => (-s, -half),
                        _ => (-half, s),
                    };
                    let p = camera_from_plate * nalgebra::Point3::new(x, y, z);
                    if p.z <= 1.0 {
                        behind = true;
                        continue;
                    }
                    match project(k, &p) {
                        Some([u, v]) if u.is_finite() && v.is_finite() => {
                            any = true;
                            bbox[0] = bbox[0].min(u);
                            bbox[1] = bbox[1].min(v);
                            bbox[2] = bbox[2].max(u);
                            bbox[3] = bbox[3].max(v);
                        }
                        _ => behind = true,
                    }
                }
            }
        }
    }
    if behind {
        // Part of the plate is behind (or at) the camera plane: be conservative.
        return any.then_some([0, 0, w - 1, h - 1]);
    }
    if !any {
        return None;
    }
    let lo = |v: f64| (v - margin).floor().max(-1.0) as i64;
    let hi = |v: f64, n: i64| (v + margin).ceil().min(n as f64) as i64;
    let b = [lo(bbox[0]), lo(bbox[1]), hi(bbox[2], w), hi(bbox[3], h)];
    (b[2] >= 0 && b[3] >= 0 && b[0] < w && b[1] < h).then_some(b)
}

/// Renders frame `index` stamped `t_ns` (see the module docs).
pub(crate) fn render(
    sim: &Simulator,
    index: usize,
    t_ns: i64,
    occluders: &[Occluder],
) -> GrayImage {
    let k = &sim.true_intrinsics;
    let (w, h) = (k.width_px(), k.height_px());
    let r = &sim.settings.render;
    let n = (r.supersample.max(1) as usize).pow(2);
    let exposure_ns = r.exposure_ms * 1e6;
    let readout_ns = r.rolling_shutter_ms * 1e6;
    let m = if exposure_ns > 0.0 {
        (r.motion_samples.max(1) as usize).min(n)
    } else {
        1
    };
    let rows_vary = readout_ns > 0.0 && h > 1;
    let groups = if rows_vary { h as usize } else { 1 };
    let mut renderer = Renderer {
        sim,
        occluders,
        slices: Vec::new(),
        slices_per_group: m,
        rows_vary,
        boxes: Vec::new(),
    };
    let t0 = seconds(t_ns);
    let mut slices = Vec::with_capacity(groups * m);
    for g in 0..groups {
        let row_ns = if rows_vary {
            (g as f64 / f64::from(h - 1) - 0.5) * readout_ns
        } else {
            0.0
        };
        for j in 0..m {
            let dt = row_ns + ((j as f64 + 0.5) / m as f64 - 0.5) * exposure_ns;
            slices.push(renderer.slice_at(t0 + dt * 1e-9));
        }
    }
    // Bounding boxes over the whole time span the frame integrates.
    let span_ns = readout_ns + exposure_ns;
    let extremes: Vec<Slice> = (0..5)
        .map(|j| renderer.slice_at(t0 + (j as f64 / 4.0 - 0.5) * span_ns * 1e-9))
        .collect();
    renderer.boxes = sim
        .plates
        .iter()
        .enumerate()
        .map(|(i, plate)| {
            let poses: Vec<&Isometry3<f64>> =
                extremes.iter().map(|s| &s.plate_from_camera[i]).collect();
            plate_box(sim, plate, &poses, 2.0)
        })
        .collect();
    renderer.slices = slices;

    let mut radiance = vec![0.0f32; w as usize * h as usize];
    let threads = if r.threads == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        r.threads
    }
    .clamp(1, 64);
    let rows_per_band = (h as usize).div_ceil(threads).max(1);
    let renderer = &renderer;
    std::thread::scope(|scope| {
        for (band, chunk) in radiance.chunks_mut(rows_per_band * w as usize).enumerate() {
            scope.spawn(move || {
                for (i, row) in chunk.chunks_mut(w as usize).enumerate() {
                    renderer.render_row((band * rows_per_band + i) as u32, row);
                }
            });
        }
    });

    if r.illumination_gradient != 0.0 {
        let (c, s) = (sim.gradient_angle.cos(), sim.gradient_angle.sin());
        let g = r.illumination_gradient;
        let (wd, hd) = (f64::from(w.max(2) - 1), f64::from(h.max(2) - 1));
        for (i, v) in radiance.iter_mut().enumerate() {
            let (x, y) = ((i % w as usize) as f64, (i / w as usize) as f64);
            let gain = 1.0 + g * ((x / wd - 0.5) * c + (y / hd - 0.5) * s);
            *v *= gain as f32;
        }
    }
    if r.blur_sigma_px > 0.0 {
        gaussian_blur(&mut radiance, w as usize, h as usize, r.blur_sigma_px);
    }
    let mut data = Vec::with_capacity(radiance.len());
    let noise = Normal::new(0.0, r.noise_sigma)
        .ok()
        .filter(|_| r.noise_sigma > 0.0);
    match noise {
        Some(noise) => {
            let mut rng = rng_for(sim.settings.seed, STREAM_NOISE, index);
            for v in &radiance {
                let x = f64::from(*v) + noise.sample(&mut rng);
                data.push(x.round().clamp(0.0, 255.0) as u8);
            }
        }
        None => data.extend(radiance.iter().map(|v| v.round().clamp(0.0, 255.0) as u8)),
    }
    GrayImage {
        width: w,
        height: h,
        data,
    }
}

/// Separable Gaussian blur, edges clamped.
fn gaussian_blur(img: &mut [f32], w: usize, h: usize, sigma: f64) {
    let radius = (3.0 * sigma).ceil() as usize;
    let mut kernel: Vec<f32> = (0..=2 * radius)
        .map(|i| {
            let d = i as f64 - radius as f64;
            (-(d * d) / (2.0 * sigma * sigma)).exp() as f32
        })
        .collect();
    let total: f32 = kernel.iter().sum();
    kernel.iter_mut().for_each(|k| *k /= total);
    let mut tmp = vec![0.0f32; img.len()];
    for y in 0..h {
        for x in 0..w {
            let mut acc = 0.0;
            for (i, k) in kernel.iter().enumerate() {
                let xx = (x + i).saturating_sub(radius).min(w - 1);
                acc += k * img[y * w + xx];
            }
            tmp[y * w + x] = acc;
        }
    }
    for y in 0..h {
        for x in 0..w {
            let mut acc = 0.0;
            for (i, k) in kernel.iter().enumerate() {
                let yy = (y + i).saturating_sub(radius).min(h - 1);
                acc += k * tmp[yy * w + x];
            }
            img[y * w + x] = acc;
        }
    }
}

impl Simulator {
    /// Renders frame `index`.
    pub fn frame(&self, index: usize) -> SimFrame {
        let t = self.timestamp_ns(index);
        let truth = self.frame_truth(index);
        let image = render(self, index, t, &truth.occluders);
        SimFrame {
            index,
            image,
            capture_time_ns: t,
            reported_hmd_from_camera: self.reported_hmd_from_camera(index),
            true_hmd_from_camera: self.true_hmd_from_camera(t),
            reported_intrinsics: *self.reported_intrinsics(),
            true_intrinsics: *self.true_intrinsics(),
            truth,
        }
    }

    /// All frames in order.
    pub fn frames(&self) -> impl Iterator<Item = SimFrame> + '_ {
        (0..self.frame_count()).map(|i| self.frame(i))
    }
}
