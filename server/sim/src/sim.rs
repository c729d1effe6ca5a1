//! The simulator: renders frames of a [`Scene`] in memory, with exact ground truth and what a
//! headset would report.
//!
//! Timing: a frame's `capture_time_ns` is the middle of the exposure of the middle row. With a
//! rolling shutter, row `r` is exposed `(r/(h−1) − ½)·readout` later; the exposure spans
//! `±exposure/2` about that. Ground truth (poses, corners) is at `capture_time_ns` exactly;
//! what the image shows at other rows and instants is the rolling-shutter and motion-blur error.
//!
//! Randomness: every random draw comes from ChaCha8 seeded by the sequence seed, one stream per
//! purpose and frame, so frame `k` is the same whether rendered alone, in order or in parallel.

use std::sync::Arc;

use nalgebra::{Isometry3, Point3, Translation3, Unit, UnitQuaternion, Vector3};
use rand::{Rng, RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use surgnav_config::MarkerFamily;
use surgnav_core::camera::{Distortion, Intrinsics, RadialTangential};

use crate::SimError;
use crate::camera::project;
use crate::image::GrayImage;
use crate::markers::{MarkerPattern, PatternCache};
use crate::scene::Scene;
use crate::settings::SimSettings;

/// White quiet zone around the black square, in cells of the code.
pub const QUIET_ZONE_CELLS: f64 = 1.5;
/// Plate margin beyond the quiet zone, as a fraction of the marker edge.
pub const PLATE_MARGIN_FRACTION: f64 = 0.06;

/// A rendered frame with what the headset reports and the exact truth.
#[derive(Debug, Clone)]
pub struct SimFrame {
    pub index: usize,
    pub image: GrayImage,
    pub capture_time_ns: i64,
    /// What the headset reports (with the SLAM errors and time offset).
    pub reported_hmd_from_camera: Isometry3<f64>,
    /// The camera's true pose at `capture_time_ns`.
    pub true_hmd_from_camera: Isometry3<f64>,
    /// What the headset reports (factory calibration).
    pub reported_intrinsics: Intrinsics,
    /// What rendered the image.
    pub true_intrinsics: Intrinsics,
    pub truth: FrameTruth,
}

/// Ground truth of one frame, at its capture time.
#[derive(Debug, Clone)]
pub struct FrameTruth {
    pub bodies: Vec<BodyTruth>,
    pub occluders: Vec<Occluder>,
}

/// A body's true pose and what of it the camera sees.
#[derive(Debug, Clone)]
pub struct BodyTruth {
    pub name: String,
    pub hmd_from_body: Isometry3<f64>,
    /// The tool tip in the headset's world, mm (tools and pointers).
    pub tip_mm: Option<Point3<f64>>,
    /// The label of the scripted segment in progress (a landmark touched, a hole, a trajectory).
    pub label: Option<String>,
    /// Markers whose four corners are in front of the camera.
    pub markers: Vec<MarkerTruth>,
}

/// A marker's true image corners.
#[derive(Debug, Clone)]
pub struct MarkerTruth {
    pub name: String,
    pub family: MarkerFamily,
    pub id: u32,
    /// Top-left, top-right, bottom-right, bottom-left of the printed marker (OpenCV's order),
    /// px, pixel centres at integers; projected with the true intrinsics.
    pub corners_px: [[f64; 2]; 4],
    /// Per corner: inside the image, on the marker's printed face as seen from the camera, and
    /// hidden by no other plate and no occluder.
    pub corners_visible: [bool; 4],
}

impl MarkerTruth {
    pub fn fully_visible(&self) -> bool {
        self.corners_visible.iter().all(|&v| v)
    }
}

/// An image-space disc in front of everything.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Occluder {
    pub center_px: [f64; 2],
    pub radius_px: f64,
}

/// One printed marker on its plate, as rendered.
#[derive(Debug, Clone)]
pub(crate) struct Plate {
    pub(crate) body: usize,
    pub(crate) marker: usize,
    pub(crate) body_from_marker: Isometry3<f64>,
    pub(crate) pattern: Arc<MarkerPattern>,
    /// Printed edge of the black square, mm.
    pub(crate) edge_mm: f64,
    pub(crate) cell_mm: f64,
    pub(crate) quiet_half_mm: f64,
    pub(crate) plate_half_mm: f64,
    pub(crate) bow_mm: f64,
}

impl Plate {
    /// Hit of `ray` (camera frame, `z = 1`) on the plate: (depth along camera z, x, y in the marker
    /// frame), `None` if it misses the plate.
    pub(crate) fn intersect(
        &self,
        plate_from_camera: &Isometry3<f64>,
        ray: &Vector3<f64>,
    ) -> Option<(f64, f64, f64)> {
        let o = plate_from_camera.translation.vector;
        let d = plate_from_camera.rotation * ray;
        if d.z.abs() < 1e-15 {
            return None;
        }
        let mut t = -o.z / d.z;
        if self.bow_mm != 0.0 {
            for _ in 0..8 {
                t = (self.bow_z(o.x + t * d.x) - o.z) / d.z;
            }
        }
        if t.is_nan() || t <= 0.0 {
            return None;
        }
        let (x, y) = (o.x + t * d.x, o.y + t * d.y);
        if x.abs() > self.plate_half_mm || y.abs() > self.plate_half_mm {
            return None;
        }
        Some((t, x, y))
    }

    /// Surface height over the marker plane at `x`, mm.
    pub(crate) fn bow_z(&self, x: f64) -> f64 {
        if self.bow_mm == 0.0 {
            return 0.0;
        }
        let u = 2.0 * x / self.edge_mm;
        self.bow_mm * (1.0 - u * u)
    }

    /// Corners of the printed black square in the marker frame, OpenCV's order.
    pub(crate) fn corners(&self) -> [Point3<f64>; 4] {
        let h = self.edge_mm / 2.0;
        [(-h, h), (h, h), (h, -h), (-h, -h)].map(|(x, y)| Point3::new(x, y, self.bow_z(x)))
    }
}

const STREAM_JITTER: u64 = 1;
const STREAM_OCCLUDER: u64 = 2;
pub(crate) const STREAM_NOISE: u64 = 3;
const STREAM_SEQUENCE: u64 = 4;

pub(crate) fn rng_for(seed: u64, purpose: u64, frame: usize) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ purpose.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    rng.set_stream(frame as u64);
    rng
}

fn random_unit(rng: &mut impl Rng) -> Unit<Vector3<f64>> {
    loop {
        let v = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        let n = v.norm();
        if n > 0.1 && n <= 1.0 {
            return Unit::new_normalize(v);
        }
    }
}

/// Renders a scene frame by frame; see the module docs.
#[derive(Debug, Clone)]
pub struct Simulator {
    pub(crate) scene: Scene,
    pub(crate) settings: SimSettings,
    pub(crate) true_intrinsics: Intrinsics,
    reported_intrinsics: Intrinsics,
    pub(crate) plates: Vec<Plate>,
    drift_direction: Unit<Vector3<f64>>,
    drift_axis: Unit<Vector3<f64>>,
    /// Direction of the illumination gradient, radians.
    pub(crate) gradient_angle: f64,
    /// Undistorted normalised coordinates of each pixel centre (empty without distortion).
    pub(crate) ray_map: Vec<[f64; 2]>,
}

impl Simulator {
    /// A simulator of `scene` seen by a camera with `true_intrinsics`.
    pub fn new(
        scene: Scene,
        true_intrinsics: Intrinsics,
        settings: SimSettings,
    ) -> Result<Self, SimError> {
        let setting = |name: &'static str, value: f64, ok: bool, reason: &'static str| {
            if ok && value.is_finite() {
                Ok(())
            } else {
                Err(SimError::Setting {
                    name,
                    value: value.to_string(),
                    reason,
                })
            }
        };
        let r = &settings.render;
        let e = &settings.errors;
        setting("fps", settings.fps, settings.fps > 0.0, "must be positive")?;
        setting(
            "supersample",
            f64::from(r.supersample),
            (1..=16).contains(&r.supersample),
            "must be 1..=16",
        )?;
        setting(
            "boundary_depth",
            f64::from(r.boundary_depth),
            r.boundary_depth <= 8,
            "must be 0..=8",
        )?;
        setting(
            "noise_sigma",
            r.noise_sigma,
            r.noise_sigma >= 0.0,
            "must be ≥ 0",
        )?;
        setting(
            "blur_sigma_px",
            r.blur_sigma_px,
            (0.0..=20.0).contains(&r.blur_sigma_px),
            "must be in 0..=20",
        )?;
        setting(
            "exposure_ms",
            r.exposure_ms,
            r.exposure_ms >= 0.0,
            "must be ≥ 0",
        )?;
        setting(
            "rolling_shutter_ms",
            r.rolling_shutter_ms,
            r.rolling_shutter_ms >= 0.0,
            "must be ≥ 0",
        )?;
        setting(
            "occlusion_probability",
            r.occlusion_probability,
            (0.0..=1.0).contains(&r.occlusion_probability),
            "must be in 0..=1",
        )?;
        setting(
            "print_scale",
            e.print_scale,
            e.print_scale > 0.5 && e.print_scale < 2.0,
            "must be in (0.5, 2)",
        )?;
        setting(
            "slam_jitter_mm",
            e.slam_jitter_mm,
            e.slam_jitter_mm >= 0.0,
            "must be ≥ 0",
        )?;
        setting(
            "slam_jitter_deg",
            e.slam_jitter_deg,
            e.slam_jitter_deg >= 0.0,
            "must be ≥ 0",
        )?;

        let mut cache = PatternCache::default();
        let mut plates = Vec::new();
        for (b, body) in scene.bodies.iter().enumerate() {
            for (m, marker) in body.markers.iter().enumerate() {
                let pattern = cache.get(marker.family, marker.id, &scene.dictionaries)?;
                let edge = marker.edge_mm * e.print_scale;
                let cell = edge / pattern.cells() as f64;
                let quiet_half = edge / 2.0 + QUIET_ZONE_CELLS * cell;
                plates.push(Plate {
                    body: b,
                    marker: m,
                    body_from_marker: marker.body_from_marker,
                    pattern,
                    edge_mm: edge,
                    cell_mm: cell,
                    quiet_half_mm: quiet_half,
                    plate_half_mm: quiet_half + PLATE_MARGIN_FRACTION * edge,
                    bow_mm: e.flatness_mm,
                });
            }
        }

        let reported_intrinsics = reported_intrinsics(&true_intrinsics, e)?;
        let mut rng = rng_for(settings.seed, STREAM_SEQUENCE, 0);
        let drift_direction = random_unit(&mut rng);
        let drift_axis = random_unit(&mut rng);
        let gradient_angle = rng.random_range(0.0..std::f64::consts::TAU);

        let ray_map = match true_intrinsics.distortion() {
            Distortion::None => Vec::new(),
            distortion => {
                let [fx, fy] = true_intrinsics.focal_px();
                let [cx, cy] = true_intrinsics.principal_point_px();
                let (w, h) = (true_intrinsics.width_px(), true_intrinsics.height_px());
                let mut map = Vec::with_capacity(w as usize * h as usize);
                for y in 0..h {
                    for x in 0..w {
                        let p = [(f64::from(x) - cx) / fx, (f64::from(y) - cy) / fy];
                        map.push(
                            crate::camera::undistort_normalized(&distortion, p)
                                .unwrap_or([f64::NAN, f64::NAN]),
                        );
                    }
                }
                map
            }
        };

        Ok(Self {
            scene,
            settings,
            true_intrinsics,
            reported_intrinsics,
            plates,
            drift_direction,
            drift_axis,
            gradient_angle,
            ray_map,
        })
    }

    pub fn scene(&self) -> &Scene {
        &self.scene
    }
    pub fn settings(&self) -> &SimSettings {
        &self.settings
    }
    pub fn frame_count(&self) -> usize {
        self.settings.frames
    }
    pub fn true_intrinsics(&self) -> &Intrinsics {
        &self.true_intrinsics
    }
    pub fn reported_intrinsics(&self) -> &Intrinsics {
        &self.reported_intrinsics
    }

    /// Printed edge of each body's markers, mm, in scene order.
    pub fn printed_edge_mm(&self, body: usize, marker: usize) -> Option<f64> {
        self.plates
            .iter()
            .find(|p| p.body == body && p.marker == marker)
            .map(|p| p.edge_mm)
    }

    /// Timestamp of frame `index`, ns.
    pub fn timestamp_ns(&self, index: usize) -> i64 {
        self.settings.start_time_ns + (index as f64 * 1e9 / self.settings.fps).round() as i64
    }

    /// The camera's true pose at `t_ns`.
    pub fn true_hmd_from_camera(&self, t_ns: i64) -> Isometry3<f64> {
        self.scene.head.hmd_from_camera(seconds(t_ns))
    }

    /// A body's true pose at `t_ns`.
    pub fn true_hmd_from_body(&self, body: usize, t_ns: i64) -> Option<Isometry3<f64>> {
        Some(
            self.scene
                .bodies
                .get(body)?
                .motion
                .hmd_from_body(seconds(t_ns)),
        )
    }

    /// The SLAM drift at `t_ns`: maps the true world to the reported one.
    pub fn drift(&self, t_ns: i64) -> Isometry3<f64> {
        let e = &self.settings.errors;
        let t = seconds(t_ns - self.settings.start_time_ns);
        Isometry3::from_parts(
            Translation3::from(self.drift_direction.into_inner() * e.slam_drift_mm_per_s * t),
            UnitQuaternion::from_axis_angle(
                &self.drift_axis,
                e.slam_drift_deg_per_s.to_radians() * t,
            ),
        )
    }

    /// What the headset reports for frame `index`:
    /// `drift(t) · hmd_from_camera(t + offset) · jitter_k`, jitter in the camera frame.
    pub fn reported_hmd_from_camera(&self, index: usize) -> Isometry3<f64> {
        let e = &self.settings.errors;
        let t = self.timestamp_ns(index);
        let offset_ns = (e.time_offset_ms * 1e6).round() as i64;
        let mut jitter = Isometry3::identity();
        if e.slam_jitter_mm > 0.0 || e.slam_jitter_deg > 0.0 {
            let mut rng = rng_for(self.settings.seed, STREAM_JITTER, index);
            let mut draw = |sigma: f64| match Normal::new(0.0, sigma) {
                Ok(n) if sigma > 0.0 => n.sample(&mut rng),
                _ => 0.0,
            };
            let tr = Vector3::new(
                draw(e.slam_jitter_mm),
                draw(e.slam_jitter_mm),
                draw(e.slam_jitter_mm),
            );
            let s = e.slam_jitter_deg.to_radians();
            let rot = Vector3::new(draw(s), draw(s), draw(s));
            jitter = Isometry3::new(tr, rot);
        }
        self.drift(t) * self.true_hmd_from_camera(t + offset_ns) * jitter
    }

    /// Ground truth of frame `index`, without rendering.
    pub fn frame_truth(&self, index: usize) -> FrameTruth {
        let t = self.timestamp_ns(index);
        let camera_from_hmd = self.true_hmd_from_camera(t).inverse();
        let mut truth = self.visible_truth(t, &camera_from_hmd, &[]);
        let occluders = self.occluders(index, &truth);
        if !occluders.is_empty() {
            truth = self.visible_truth(t, &camera_from_hmd, &occluders);
        }
        FrameTruth {
            bodies: truth,
            occluders,
        }
    }

    fn visible_truth(
        &self,
        t: i64,
        camera_from_hmd: &Isometry3<f64>,
        occluders: &[Occluder],
    ) -> Vec<BodyTruth> {
        let t_s = seconds(t);
        let k = &self.true_intrinsics;
        let (w, h) = (f64::from(k.width_px()), f64::from(k.height_px()));
        let plate_from_camera: Vec<Isometry3<f64>> = self
            .plates
            .iter()
            .map(|p| {
                let hmd_from_body = self.scene.bodies[p.body].motion.hmd_from_body(t_s);
                (camera_from_hmd * hmd_from_body * p.body_from_marker).inverse()
            })
            .collect();
        let mut bodies = Vec::new();
        for (b, body) in self.scene.bodies.iter().enumerate() {
            let hmd_from_body = body.motion.hmd_from_body(t_s);
            let mut markers = Vec::new();
            for (i, plate) in self.plates.iter().enumerate().filter(|(_, p)| p.body == b) {
                let camera_from_marker = plate_from_camera[i].inverse();
                let corners = plate.corners().map(|c| camera_from_marker * c);
                if corners.iter().any(|c| c.z <= 0.0) {
                    continue;
                }
                let facing = plate_from_camera[i].translation.vector.z > 0.0;
                let mut corners_px = [[0.0; 2]; 4];
                let mut visible = [false; 4];
                for (j, c) in corners.iter().enumerate() {
                    let Some(px) = project(k, c) else { continue };
                    corners_px[j] = px;
                    let inside =
                        px[0] >= -0.5 && px[0] <= w - 0.5 && px[1] >= -0.5 && px[1] <= h - 0.5;
                    let ray = c.coords / c.z;
                    let hidden_by_plate = self.plates.iter().enumerate().any(|(o, other)| {
                        o != i
                            && other
                                .intersect(&plate_from_camera[o], &ray)
                                .is_some_and(|(depth, _, _)| depth < c.z * (1.0 - 1e-9))
                    });
                    let hidden_by_occluder = occluders.iter().any(|oc| {
                        (px[0] - oc.center_px[0]).hypot(px[1] - oc.center_px[1]) <= oc.radius_px
                    });
                    visible[j] = inside && facing && !hidden_by_plate && !hidden_by_occluder;
                }
                let marker = &body.markers[plate.marker];
                markers.push(MarkerTruth {
                    name: marker.name.clone(),
                    family: marker.family,
                    id: marker.id,
                    corners_px,
                    corners_visible: visible,
                });
            }
            bodies.push(BodyTruth {
                name: body.name.clone(),
                hmd_from_body,
                tip_mm: body
                    .tip_in_body_mm
                    .map(|tip| hmd_from_body * Point3::from(tip)),
                label: body.motion.label(t_s).map(str::to_owned),
                markers,
            });
        }
        bodies
    }

    fn occluders(&self, index: usize, truth: &[BodyTruth]) -> Vec<Occluder> {
        let r = &self.settings.render;
        if r.occlusion_probability <= 0.0 {
            return Vec::new();
        }
        let mut rng = rng_for(self.settings.seed, STREAM_OCCLUDER, index);
        if rng.random_range(0.0..1.0) >= r.occlusion_probability {
            return Vec::new();
        }
        let candidates: Vec<&MarkerTruth> = truth
            .iter()
            .flat_map(|b| b.markers.iter())
            .filter(|m| m.fully_visible())
            .collect();
        if candidates.is_empty() {
            return Vec::new();
        }
        let m = candidates[rng.random_range(0..candidates.len())];
        let (a, b): (f64, f64) = (rng.random_range(0.0..1.0), rng.random_range(0.0..1.0));
        let c = &m.corners_px;
        let lerp =
            |p: [f64; 2], q: [f64; 2], s: f64| [p[0] + (q[0] - p[0]) * s, p[1] + (q[1] - p[1]) * s];
        let center = lerp(lerp(c[0], c[1], a), lerp(c[3], c[2], a), b);
        let edge = (0..4)
            .map(|j| {
                let (p, q) = (c[j], c[(j + 1) % 4]);
                (p[0] - q[0]).hypot(p[1] - q[1])
            })
            .sum::<f64>()
            / 4.0;
        vec![Occluder {
            center_px: center,
            radius_px: r.occluder_radius * edge,
        }]
    }
}

pub(crate) fn seconds(t_ns: i64) -> f64 {
    t_ns as f64 * 1e-9
}

/// The intrinsics the headset reports: the true ones with the factory-calibration errors.
pub fn reported_intrinsics(
    true_intrinsics: &Intrinsics,
    e: &crate::settings::HeadsetErrors,
) -> Result<Intrinsics, SimError> {
    let [fx, fy] = true_intrinsics.focal_px();
    let [cx, cy] = true_intrinsics.principal_point_px();
    let s = 1.0 + e.focal_error_pct / 100.0;
    let de = e.distortion_error;
    let distortion = match (true_intrinsics.distortion(), de.iter().all(|&v| v == 0.0)) {
        (d, true) => d,
        (Distortion::None, false) => Distortion::RadialTangential(RadialTangential {
            k1: de[0],
            k2: de[1],
            p1: de[2],
            p2: de[3],
            k3: de[4],
            ..RadialTangential::default()
        }),
        (Distortion::RadialTangential(d), false) => {
            Distortion::RadialTangential(RadialTangential {
                k1: d.k1 + de[0],
                k2: d.k2 + de[1],
                p1: d.p1 + de[2],
                p2: d.p2 + de[3],
                k3: d.k3 + de[4],
                ..d
            })
        }
    };
    Ok(Intrinsics::new(
        true_intrinsics.width_px(),
        true_intrinsics.height_px(),
        [fx * s, fy * s],
        [
            cx + e.principal_point_error_px[0],
            cy + e.principal_point_error_px[1],
        ],
        distortion,
    )?)
}
