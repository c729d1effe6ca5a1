#![allow(clippy::unwrap_used, clippy::expect_used)] // tests
//! The video see-through frame path, rendered headless: a simulated sequence replayed through
//! `SeeThrough` (as the streaming loop feeds it), the server's answer to one frame, and the
//! window's `SeeThroughView` choosing background and eye for a display frame. In synchronised
//! mode the model's silhouette and a trajectory's entry and exit land within 2 px of their
//! projection with the frame's **true** camera pose (the simulator's ground truth), over the
//! undistorted camera image.
//!
//! The answer is what an exact server would send: `hmd_from_image` composed from the frame's
//! reported camera pose and the true camera-to-reference pose, so the test measures the display
//! path alone (pairing, pose, intrinsics, background), not the tracker's accuracy. The same path
//! in a window against a real server is `window_app.rs`.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use image::RgbaImage;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion};
use surgnav_config::mesh::load_mesh;
use surgnav_config::{Colour, Convention, TrackingPolicy};
use surgnav_core::camera::Intrinsics;
use surgnav_core::update::{BodyUpdate, PoseQuality, TrackingState, TrackingUpdate};
use surgnav_hmd::client::ReceivedUpdate;
use surgnav_hmd::runner::{ConnectionState, StreamObserver};
use surgnav_hmd::see_through::{SeeThrough, SeeThroughView, TimingMode};
use surgnav_hmd::source::{CameraSource, ReplaySource};
use surgnav_render::HeadlessRenderer;
use surgnav_render::display::{Clock, FrameLoop, SharedInputs};
use surgnav_render::scene::{Appearance, ItemKind, SceneState};
use surgnav_render::window::ViewSource;
use surgnav_sequence::records::{GroundTruthRecord, isometry_from_matrix};
use surgnav_sim::ScenarioKind;
use surgnav_sim::camera::CameraPreset;
use surgnav_sim::cli::SimArgs;

/// The brief's bound: overlay within 2 px of the true projection.
const OVERLAY_TOLERANCE_PX: i64 = 2;
const FRAMES: u64 = 6;
/// The frame the server's answer is for (newer frames were captured since).
const ANSWERED: u64 = 4;
const FRAME_PERIOD_NS: i64 = 33_333_333;

const MAGENTA: Colour = Colour {
    r: 255,
    g: 0,
    b: 255,
};
const GREEN: Colour = Colour { r: 0, g: 255, b: 0 };

fn example(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../config/examples")
        .join(name)
}

/// A moving head, a distorted lens, and the headset reporting its SLAM pose with jitter (so the
/// reported pose is not the truth).
fn write_sequence(out: &Path) {
    let config = example("minimal.toml");
    let mut args = SimArgs::new(ScenarioKind::HeadMotion, config).unwrap();
    args.out = out.to_owned();
    args.frames = FRAMES as usize;
    args.camera = CameraPreset::Hl2Pv760x428;
    args.supersample = 1;
    args.distortion = Some(vec![-0.12, 0.05, 0.001, -0.0005]);
    args.head_motion = 3.0;
    args.slam_jitter_mm = 2.0;
    surgnav_sim::cli::run(&args).unwrap();
}

fn ground_truth(folder: &Path) -> Vec<GroundTruthRecord> {
    std::fs::read_to_string(folder.join("ground_truth.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

struct FixedClock(i64);

impl Clock for FixedClock {
    fn now_ns(&self) -> i64 {
        self.0
    }
}

/// Where the model sits on the patient reference (the registration, in the reference's frame).
fn reference_from_image() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(10.0, -20.0, -70.0),
        UnitQuaternion::from_euler_angles(0.3, -0.4, 0.2),
    )
}

fn pinhole_px(intrinsics: &Intrinsics, p: &Point3<f64>) -> [f64; 2] {
    let [fx, fy] = intrinsics.focal_px();
    let [cx, cy] = intrinsics.principal_point_px();
    [fx * p.x / p.z + cx, fy * p.y / p.z + cy]
}

/// Independent CPU rasterisation (pixel centres at integers, either winding).
fn cpu_silhouette(
    intrinsics: &Intrinsics,
    positions_eye: &[Point3<f64>],
    triangles: &[[u32; 3]],
) -> Vec<bool> {
    let (w, h) = (intrinsics.width_px(), intrinsics.height_px());
    let mut out = vec![false; (w * h) as usize];
    let projected: Vec<[f64; 2]> = positions_eye
        .iter()
        .map(|p| pinhole_px(intrinsics, p))
        .collect();
    let edge = |p: [f64; 2], q: [f64; 2], r: [f64; 2]| {
        (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])
    };
    for t in triangles {
        let [a, b, c] = t.map(|i| projected[i as usize]);
        let area = edge(a, b, c);
        if area.abs() < 1e-12 {
            continue;
        }
        let lo_x = a[0].min(b[0]).min(c[0]).floor().max(0.0) as u32;
        let hi_x = a[0].max(b[0]).max(c[0]).ceil().min(f64::from(w) - 1.0) as u32;
        let lo_y = a[1].min(b[1]).min(c[1]).floor().max(0.0) as u32;
        let hi_y = a[1].max(b[1]).max(c[1]).ceil().min(f64::from(h) - 1.0) as u32;
        for y in lo_y..=hi_y {
            for x in lo_x..=hi_x {
                let p = [f64::from(x), f64::from(y)];
                let ws = [edge(b, c, p), edge(c, a, p), edge(a, b, p)];
                if ws.iter().all(|&v| v * area.signum() >= 0.0) {
                    out[(y * w + x) as usize] = true;
                }
            }
        }
    }
    out
}

fn mask_of(image: &RgbaImage, rgb: [u8; 3]) -> Vec<bool> {
    image
        .pixels()
        .map(|p| (0..3).all(|c| p.0[c].abs_diff(rgb[c]) <= 8))
        .collect()
}

/// Whether every pixel of `a` is within `radius` px (chessboard distance) of a pixel of `b`.
fn within(a: &[bool], b: &[bool], width: u32, radius: i64) -> Result<(), (u32, u32)> {
    let height = (a.len() / width as usize) as i64;
    for (i, _) in a.iter().enumerate().filter(|(_, m)| **m) {
        let (x, y) = ((i as u32 % width) as i64, (i as u32 / width) as i64);
        let near = (-radius..=radius).any(|dy| {
            (-radius..=radius).any(|dx| {
                let (nx, ny) = (x + dx, y + dy);
                nx >= 0
                    && ny >= 0
                    && nx < i64::from(width)
                    && ny < height
                    && b[(ny * i64::from(width) + nx) as usize]
            })
        });
        if !near {
            return Err((x as u32, y as u32));
        }
    }
    Ok(())
}

#[test]
fn synchronised_overlay_lands_on_the_true_projection_over_the_undistorted_frame() {
    let dir = tempfile::tempdir().unwrap();
    write_sequence(dir.path());
    let truth = ground_truth(dir.path());
    let mut source = ReplaySource::open(dir.path(), false).unwrap();
    let camera = source.camera().clone();
    let intrinsics = camera.intrinsics;
    let (width, height) = (intrinsics.width_px(), intrinsics.height_px());

    // The capture thread's side: every frame of the sequence, in order.
    let inputs = SharedInputs::new();
    let shared = SeeThrough::new(intrinsics, Arc::clone(&inputs));
    let mut reported = Vec::new();
    for sequence in 1..=FRAMES {
        let frame = source
            .next_frame(sequence as i64 * FRAME_PERIOD_NS)
            .unwrap()
            .unwrap();
        reported.push(frame.hmd_from_camera);
        shared.frame_captured(sequence, &frame);
    }
    shared.connection(ConnectionState::Connected {
        session_id: "default".to_owned(),
        resumed: false,
    });

    // The network side: the answer to frame ANSWERED, from an exact server.
    let index = (ANSWERED - 1) as usize;
    let gt = &truth[index];
    let true_hmd_from_camera = isometry_from_matrix(&gt.hmd_from_camera).unwrap();
    let reference = gt.bodies.iter().find(|b| b.name == "reference").unwrap();
    let true_hmd_from_reference = isometry_from_matrix(&reference.hmd_from_body).unwrap();
    assert_ne!(
        reported[index], true_hmd_from_camera,
        "the headset reports its own (jittered) pose"
    );
    let camera_from_reference = true_hmd_from_camera.inverse() * true_hmd_from_reference;
    let hmd_from_reference = reported[index] * camera_from_reference;
    let capture_time_ns = ANSWERED as i64 * FRAME_PERIOD_NS;
    let update = TrackingUpdate {
        frame_sequence: ANSWERED,
        capture_time_ns,
        hmd_from_image: Some(hmd_from_reference * reference_from_image()),
        bodies: vec![BodyUpdate {
            body_id: "reference".to_owned(),
            state: TrackingState::Tracked,
            hmd_from_body: Some(hmd_from_reference),
            quality: PoseQuality::default(),
        }],
        tools: Vec::new(),
        timings: Default::default(),
        frames_dropped: 0,
        server_receive_ns: 0,
        server_send_ns: 0,
        camera_world_pose: Default::default(),
    };
    shared.update_received(&ReceivedUpdate {
        update,
        timings: Default::default(),
        received_ns: capture_time_ns + 45_000_000,
        via_stream: false,
    });

    // The scene: a 100 mm cube and a trajectory, flat colours so that they are found by colour
    // over the camera image.
    let mut scene = SceneState::new();
    scene.add_body("reference", "patient_reference", TrackingPolicy::Hold);
    scene.set_image_body(Some("reference"));
    let cube_path = example("meshes/cube.stl");
    scene
        .add_model_file(
            "cube",
            &cube_path,
            Convention::Lps,
            Appearance::unlit(MAGENTA),
        )
        .unwrap();
    let (entry_image, exit_image) = (
        Point3::new(-40.0, 90.0, 60.0),
        Point3::new(80.0, 30.0, -30.0),
    );
    scene
        .add_trajectory("t", entry_image, exit_image, &[], Appearance::unlit(GREEN))
        .unwrap();

    // A display frame 60 ms after the answered capture: the window's steps.
    let now_ns = capture_time_ns + 60_000_000;
    let mut frame_loop = FrameLoop::new(scene, inputs, Box::new(FixedClock(now_ns)));
    let frame_inputs = frame_loop.step();
    let mut view_source = SeeThroughView::new(shared, TimingMode::Synchronised);
    let frame_view = view_source
        .frame_view(&frame_inputs, frame_loop.scene_mut(), (width, height))
        .unwrap();
    let fact = |name: &str| {
        frame_view
            .facts
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v.clone())
            .unwrap()
    };
    assert_eq!(
        fact("frame_sequence"),
        ANSWERED,
        "the answered frame is shown"
    );
    assert_eq!(frame_view.view.hmd_from_eye, reported[index]);
    let background = frame_view.background.clone().unwrap();
    assert_eq!(background.frame_id, ANSWERED);

    let mut renderer = HeadlessRenderer::new(width, height).unwrap_or_else(|e| panic!("{e}"));
    renderer
        .renderer_mut()
        .set_background_image(Some(&background))
        .unwrap();
    // The status as the wearer sees it.
    renderer
        .render(frame_loop.scene(), &frame_view.view)
        .unwrap();
    let texts = renderer.last_report().texts.clone();
    for expected in [
        "reference TRACKED",
        "server: connected, session default",
        "registration: in force, shown",
        "latency: answer 45 ms after capture, drawn 60 ms after",
        "display: synchronised, frame 4",
    ] {
        assert!(
            texts.iter().any(|t| t == expected),
            "{expected:?} not in {texts:?}"
        );
    }

    // Geometry, without the text panels over it.
    renderer.renderer_mut().overlay_options.status_panel = false;
    renderer.renderer_mut().overlay_options.guidance = false;
    let true_eye_from_image = camera_from_reference * reference_from_image();
    let trajectory = frame_loop.scene().find(ItemKind::Trajectory, "t").unwrap();
    let cube = frame_loop.scene().find(ItemKind::Model, "cube").unwrap();

    frame_loop
        .scene_mut()
        .update_appearance(trajectory, |a| a.visible = false)
        .unwrap();
    let image = renderer
        .render(frame_loop.scene(), &frame_view.view)
        .unwrap();
    let drawn = mask_of(&image, [255, 0, 255]);
    let mesh = load_mesh(&cube_path).unwrap().to_lps(Convention::Lps);
    let positions_eye: Vec<Point3<f64>> = mesh
        .positions_mm
        .iter()
        .map(|p| true_eye_from_image * p)
        .collect();
    let expected = cpu_silhouette(&intrinsics, &positions_eye, &mesh.triangles);
    let area = expected.iter().filter(|m| **m).count();
    assert!(area > 2_000, "the cube is too small to judge: {area} px");
    within(&drawn, &expected, width, OVERLAY_TOLERANCE_PX)
        .unwrap_or_else(|(x, y)| panic!("drawn pixel ({x}, {y}) is off the true silhouette"));
    within(&expected, &drawn, width, OVERLAY_TOLERANCE_PX)
        .unwrap_or_else(|(x, y)| panic!("true silhouette pixel ({x}, {y}) is not drawn"));
    // Behind the overlay, the camera image (grey, not the clear colour).
    let grey = image
        .pixels()
        .zip(&drawn)
        .filter(|(p, m)| !**m && p.0[0] == p.0[1] && p.0[1] == p.0[2] && p.0[0] > 20)
        .count();
    assert!(
        grey > (width * height) as usize / 2,
        "no camera image behind: {grey} px"
    );

    frame_loop
        .scene_mut()
        .update_appearance(trajectory, |a| a.visible = true)
        .unwrap();
    frame_loop
        .scene_mut()
        .update_appearance(cube, |a| a.visible = false)
        .unwrap();
    let image = renderer
        .render(frame_loop.scene(), &frame_view.view)
        .unwrap();
    let drawn = mask_of(&image, [0, 255, 0]);
    let [eu, ev] = pinhole_px(&intrinsics, &(true_eye_from_image * entry_image));
    let [xu, xv] = pinhole_px(&intrinsics, &(true_eye_from_image * exit_image));
    for [u, v] in [[eu, ev], [xu, xv]] {
        assert!(
            u > 0.0 && v > 0.0 && u < f64::from(width) && v < f64::from(height),
            "trajectory end ({u}, {v}) outside the view"
        );
    }
    let length_px = ((xu - eu).powi(2) + (xv - ev).powi(2)).sqrt();
    let axis = [(xu - eu) / length_px, (xv - ev) / length_px];
    let along: Vec<f64> = drawn
        .iter()
        .enumerate()
        .filter(|(_, m)| **m)
        .map(|(i, _)| {
            let (x, y) = (f64::from(i as u32 % width), f64::from(i as u32 / width));
            (x - eu) * axis[0] + (y - ev) * axis[1]
        })
        .collect();
    assert!(along.len() > 50, "trajectory not drawn");
    let first = along.iter().copied().fold(f64::INFINITY, f64::min);
    let last = along.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let tolerance = OVERLAY_TOLERANCE_PX as f64;
    assert!(first.abs() <= tolerance, "entry off by {first} px");
    assert!(
        (last - length_px).abs() <= tolerance,
        "exit off by {} px",
        last - length_px
    );
}
