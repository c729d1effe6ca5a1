//! Shared test helpers: a renderer that fails loudly without a Vulkan driver, a pinhole camera,
//! an independent CPU rasteriser, and pixel masks.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)] // tests may panic

use image::RgbaImage;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use surgnav_core::camera::{Distortion, Intrinsics};
use surgnav_core::update::{BodyUpdate, PoseQuality, ToolUpdate, TrackingState, TrackingUpdate};
use surgnav_render::overlay::OverlayOptions;
use surgnav_render::{HeadlessRenderer, Projection, View};

pub const WIDTH: u32 = 320;
pub const HEIGHT: u32 = 240;
pub const FOCAL_PX: f64 = 400.0;
pub const CX_PX: f64 = 159.5;
pub const CY_PX: f64 = 119.5;

/// A renderer, or a panic that names the package to install (tests never skip silently).
pub fn renderer() -> HeadlessRenderer {
    match HeadlessRenderer::new(WIDTH, HEIGHT) {
        Ok(r) => r,
        Err(e) => panic!("{e}"),
    }
}

/// A renderer without overlay, for pure geometry checks.
pub fn geometry_renderer() -> HeadlessRenderer {
    let mut r = renderer();
    r.renderer_mut().overlay_options = OverlayOptions {
        status_panel: false,
        guidance: false,
        text_px: None,
    };
    r
}

pub fn intrinsics() -> Intrinsics {
    Intrinsics::new(
        WIDTH,
        HEIGHT,
        [FOCAL_PX, FOCAL_PX],
        [CX_PX, CY_PX],
        Distortion::None,
    )
    .unwrap()
}

/// An eye somewhere in the headset's world, turned a little, looking roughly along +z.
pub fn hmd_from_eye() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(120.0, -40.0, 30.0),
        UnitQuaternion::from_euler_angles(0.1, -0.15, 0.05),
    )
}

pub fn view() -> View {
    View {
        hmd_from_eye: hmd_from_eye(),
        projection: Projection::from_intrinsics(&intrinsics(), 10.0, 5000.0).unwrap(),
    }
}

/// Pinhole projection of a point in the eye frame (OpenCV), independent of the renderer's matrix.
pub fn pinhole_px(p_eye: &Point3<f64>) -> [f64; 2] {
    [
        FOCAL_PX * p_eye.x / p_eye.z + CX_PX,
        FOCAL_PX * p_eye.y / p_eye.z + CY_PX,
    ]
}

/// The registration that puts image-space point `image_point` at `eye_point` in the eye frame,
/// with a rotation so that the whole chain is exercised.
pub fn hmd_from_image_placing(image_point: Point3<f64>, eye_point: Point3<f64>) -> Isometry3<f64> {
    let rotation = UnitQuaternion::from_euler_angles(0.4, 0.9, -0.3);
    let eye_from_image_rotated = Isometry3::from_parts(Translation3::identity(), rotation);
    let offset = eye_point - eye_from_image_rotated * image_point;
    let eye_from_image = Isometry3::from_parts(Translation3::from(offset), rotation);
    hmd_from_eye() * eye_from_image
}

pub fn update(
    hmd_from_image: Option<Isometry3<f64>>,
    bodies: &[(&str, TrackingState, Option<Isometry3<f64>>)],
    tools: &[(&str, &str, TrackingState, Option<Isometry3<f64>>)],
) -> TrackingUpdate {
    TrackingUpdate {
        frame_sequence: 1,
        capture_time_ns: 0,
        bodies: bodies
            .iter()
            .map(|(name, state, pose)| BodyUpdate {
                body_id: (*name).to_owned(),
                state: *state,
                hmd_from_body: *pose,
                quality: PoseQuality::default(),
            })
            .collect(),
        tools: tools
            .iter()
            .map(|(tool, body, state, pose)| ToolUpdate {
                tool_id: (*tool).to_owned(),
                body_id: (*body).to_owned(),
                state: *state,
                hmd_from_tip: *pose,
            })
            .collect(),
        hmd_from_image,
        timings: Default::default(),
        frames_dropped: 0,
        server_receive_ns: 0,
        server_send_ns: 0,
        camera_world_pose: Default::default(),
    }
}

/// Pixels that differ from the black background.
pub fn mask(image: &RgbaImage) -> Vec<bool> {
    image
        .pixels()
        .map(|p| p.0[0] > 0 || p.0[1] > 0 || p.0[2] > 0)
        .collect()
}

/// Pixels close to an sRGB colour.
pub fn mask_of(image: &RgbaImage, rgb: [u8; 3], tolerance: u8) -> Vec<bool> {
    image
        .pixels()
        .map(|p| (0..3).all(|c| p.0[c].abs_diff(rgb[c]) <= tolerance))
        .collect()
}

pub fn count(mask: &[bool]) -> usize {
    mask.iter().filter(|&&m| m).count()
}

pub fn iou(a: &[bool], b: &[bool]) -> f64 {
    let inter = a.iter().zip(b).filter(|(x, y)| **x && **y).count();
    let union = a.iter().zip(b).filter(|(x, y)| **x || **y).count();
    inter as f64 / union.max(1) as f64
}

/// Centroid (px) of a mask.
pub fn centroid(mask: &[bool]) -> [f64; 2] {
    let (mut sx, mut sy, mut n) = (0.0, 0.0, 0.0);
    for (i, _) in mask.iter().enumerate().filter(|(_, m)| **m) {
        sx += (i as u32 % WIDTH) as f64;
        sy += (i as u32 / WIDTH) as f64;
        n += 1.0;
    }
    [sx / n, sy / n]
}

/// An independent CPU rasteriser: projects every vertex through the pinhole model and marks each
/// pixel whose centre lies inside any triangle (either winding), like the GPU's coverage rule.
pub fn cpu_silhouette(positions_eye: &[Point3<f64>], triangles: &[[u32; 3]]) -> Vec<bool> {
    let mut out = vec![false; (WIDTH * HEIGHT) as usize];
    let projected: Vec<Option<[f64; 2]>> = positions_eye
        .iter()
        .map(|p| (p.z > 0.0).then(|| pinhole_px(p)))
        .collect();
    for t in triangles {
        let [Some(a), Some(b), Some(c)] = t.map(|i| projected[i as usize]) else {
            continue;
        };
        let edge = |p: [f64; 2], q: [f64; 2], r: [f64; 2]| {
            (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])
        };
        let area = edge(a, b, c);
        if area.abs() < 1e-12 {
            continue;
        }
        let min_x = a[0].min(b[0]).min(c[0]).floor().max(0.0) as u32;
        let max_x = a[0].max(b[0]).max(c[0]).ceil().min(WIDTH as f64 - 1.0) as u32;
        let min_y = a[1].min(b[1]).min(c[1]).floor().max(0.0) as u32;
        let max_y = a[1].max(b[1]).max(c[1]).ceil().min(HEIGHT as f64 - 1.0) as u32;
        for y in min_y..=max_y {
            for x in min_x..=max_x {
                // OpenCV convention: pixel (x, y) has its centre at (x, y).
                let p = [x as f64, y as f64];
                let (w0, w1, w2) = (edge(b, c, p), edge(c, a, p), edge(a, b, p));
                let inside = if area > 0.0 {
                    w0 >= 0.0 && w1 >= 0.0 && w2 >= 0.0
                } else {
                    w0 <= 0.0 && w1 <= 0.0 && w2 <= 0.0
                };
                if inside {
                    out[(y * WIDTH + x) as usize] = true;
                }
            }
        }
    }
    out
}

pub fn example(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../config/examples")
        .join(name)
}

pub fn unit(v: Vector3<f64>) -> Vector3<f64> {
    v.normalize()
}
