#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

//! The demo's guided insertions (`bash deploy/run.sh`: the ventricular catheter example, its
//! default seed, both headsets) through the server's pipeline without sockets: the catheter's
//! displayed tip against the displayed plan, as the demo's report measures it, on every
//! trajectory. The simulator is set up as the demo sets it up (same scenes, seeds, camera,
//! noise and frame rate), with the true tip and the true registration so that only tracking
//! is judged.

use std::path::PathBuf;

use bytes::Bytes;
use nalgebra::{Isometry3, Point3, Translation3, Vector3};
use surgnav_core::frame::{CameraFrame, FrameImage, ImageEncoding, PixelFormat};
use surgnav_engine::pipeline::Pipeline;
use surgnav_sim::camera::CameraPreset;
use surgnav_sim::cli::SimArgs;
use surgnav_sim::{ScenarioKind, Simulator};
use surgnav_vision::TrackerOptions;

/// The target for every trajectory of the demo, at entry and exit (mm).
const TARGET_MM: f64 = 1.5;
/// The demo's defaults (`surgnav_demo::DemoOptions::new`).
const SEED: u64 = 7;
const FPS: f64 = 15.0;
const INSERTION_S: f64 = 4.0;
const REFERENCE: &str = "head_reference";
const CATHETER: &str = "catheter";

fn config() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../config/examples/ventricular_catheter.toml")
}

fn args(scenario: ScenarioKind, seconds: f64, seed: u64) -> SimArgs {
    let mut a = SimArgs::new(scenario, config()).unwrap();
    a.frames = (seconds * FPS).round().max(1.0) as usize;
    a.fps = FPS;
    a.seed = seed;
    a.camera = <CameraPreset as clap::ValueEnum>::from_str("hl2-760x428", false).unwrap();
    a.supersample = 2;
    a.noise_sigma = 1.0;
    a
}

fn body(sim: &Simulator, name: &str) -> usize {
    sim.scene()
        .bodies
        .iter()
        .position(|b| b.name == name)
        .unwrap()
}

/// The patient as the demo's landmark scene places it (`reference_from_image`).
fn true_reference_from_image() -> Isometry3<f64> {
    let app = surgnav_config::load(&config()).unwrap();
    let mut a = args(
        ScenarioKind::Landmarks,
        3.0 * app.landmarks.len() as f64,
        SEED + 2,
    );
    a.tool = Some("pointer_50".into());
    a.distance_mm = 650.0;
    a.bodies = Some(vec!["pointer_50".into(), REFERENCE.into()]);
    let sim = a.simulator_with(|_| {}).unwrap();
    let hmd_from_reference = sim.true_hmd_from_body(body(&sim, REFERENCE), 0).unwrap();
    hmd_from_reference.inverse() * sim.scene().hmd_from_image.unwrap()
}

/// One headset's insertion as the demo reports it, with what explains it.
#[derive(Debug)]
struct Insertion {
    /// Mean miss at the entry and at the exit (mm).
    entry_mm: f64,
    exit_mm: f64,
    /// Median angle between the catheter tag's normal and the line of sight (degrees).
    median_view_deg: f64,
    /// Frames whose rotation error lies beyond 3σ of the tracker's reported covariance, as a
    /// fraction of the frames measured.
    beyond_3_sigma: f64,
}

fn insertion(trajectory: &str, headset: u64, reference_from_image: Isometry3<f64>) -> Insertion {
    let app = surgnav_config::load(&config()).unwrap();
    let plan = app
        .trajectories
        .iter()
        .find(|t| t.name == trajectory)
        .unwrap()
        .clone();
    let mut a = args(ScenarioKind::Insertion, INSERTION_S, SEED + 10 + headset);
    a.trajectory = Some(trajectory.into());
    a.tool = Some(CATHETER.into());
    a.distance_mm = 650.0;
    a.bodies = Some(vec![CATHETER.into(), REFERENCE.into()]);
    let sim = a
        .simulator_with(|s| s.reference_from_image = Some(reference_from_image))
        .unwrap();
    let hmd_from_image_true = sim.scene().hmd_from_image.unwrap();
    let catheter = &sim.scene().bodies[body(&sim, CATHETER)];
    let tip_in_body = catheter.tip_in_body_mm.unwrap();
    let mut pipeline = Pipeline::new(&app, TrackerOptions::default()).unwrap();
    pipeline
        .set_tool_tip(
            CATHETER,
            Isometry3::from_parts(Translation3::from(tip_in_body), Default::default()),
        )
        .unwrap();
    pipeline.set_registration(REFERENCE, reference_from_image);
    let (mut entry, mut exit) = (Vec::new(), Vec::new());
    let mut views_deg = Vec::new();
    let (mut measured, mut beyond_3_sigma) = (0usize, 0usize);
    for index in 0..sim.frame_count() {
        let frame = sim.frame(index);
        let (w, h) = (frame.image.width, frame.image.height);
        let camera_frame = CameraFrame {
            sequence: index as u64,
            capture_time_ns: frame.capture_time_ns,
            hmd_from_camera: frame.reported_hmd_from_camera,
            camera_id: 0,
            intrinsics_override: None,
            world_tracking: surgnav_core::frame::WorldTracking::Tracked,
            image: FrameImage::new(
                PixelFormat::Gray8,
                ImageEncoding::Raw { stride_bytes: w },
                w,
                h,
                Bytes::from(frame.image.data.clone()),
            )
            .unwrap(),
        };
        let out = pipeline
            .process(&camera_frame, &frame.reported_intrinsics)
            .unwrap();
        if let Some(m) = out.measurements.bodies.iter().find(|b| b.body == CATHETER) {
            let truth = frame
                .truth
                .bodies
                .iter()
                .find(|b| b.name == CATHETER)
                .unwrap();
            let true_camera_from_body = frame.true_hmd_from_camera.inverse() * truth.hmd_from_body;
            let normal = true_camera_from_body.rotation * Vector3::z();
            let toward = -true_camera_from_body.translation.vector.normalize();
            views_deg.push(normal.dot(&toward).clamp(-1.0, 1.0).acos().to_degrees());
            let error = (m.camera_from_body.rotation * true_camera_from_body.rotation.inverse())
                .scaled_axis();
            let covariance = m.covariance.fixed_view::<3, 3>(0, 0).into_owned();
            let chi2 = covariance
                .try_inverse()
                .map_or(f64::INFINITY, |info| error.dot(&(info * error)));
            // 3σ in three dimensions: χ²(3) above 14.16 has probability 0.27 %.
            if chi2 > 14.16 {
                beyond_3_sigma += 1;
            }
            measured += 1;
        }
        let update = out.update;
        let (Some(hmd_from_image), Some(tip)) = (
            update.hmd_from_image,
            update
                .tools
                .iter()
                .find(|t| t.tool_id == CATHETER)
                .and_then(|t| t.hmd_from_tip),
        ) else {
            continue;
        };
        let true_tip = frame
            .truth
            .bodies
            .iter()
            .find(|b| b.name == CATHETER)
            .and_then(|b| b.tip_mm)
            .unwrap();
        let shown_tip = Point3::from(tip.translation.vector);
        let miss = |target: &Point3<f64>| {
            ((shown_tip - hmd_from_image * target) - (true_tip - hmd_from_image_true * target))
                .norm()
        };
        entry.push(miss(&plan.entry_mm));
        exit.push(miss(&plan.exit_mm));
    }
    assert!(
        !entry.is_empty(),
        "{trajectory}: the catheter was never shown"
    );
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    views_deg.sort_by(f64::total_cmp);
    Insertion {
        entry_mm: mean(&entry),
        exit_mm: mean(&exit),
        median_view_deg: views_deg
            .get(views_deg.len() / 2)
            .copied()
            .unwrap_or(f64::NAN),
        beyond_3_sigma: beyond_3_sigma as f64 / measured.max(1) as f64,
    }
}

/// Each headset's insertion along `trajectory`, printed.
fn insertions(trajectory: &str) -> Vec<Insertion> {
    let reference_from_image = true_reference_from_image();
    (0..2)
        .map(|headset| {
            let i = insertion(trajectory, headset, reference_from_image);
            println!("hmd-{} {trajectory}: {i:?}", headset + 1);
            i
        })
        .collect()
}

/// Every trajectory of one approach, both headsets, within the target at entry and exit.
fn assert_within_target(trajectories: &[&str]) {
    for trajectory in trajectories {
        for (h, i) in insertions(trajectory).iter().enumerate() {
            assert!(
                i.entry_mm <= TARGET_MM && i.exit_mm <= TARGET_MM,
                "hmd-{} {trajectory}: {i:?} (target {TARGET_MM} mm)",
                h + 1
            );
        }
    }
}

#[test]
fn every_kocher_trajectory_of_the_demo_is_shown_within_target_on_both_headsets() {
    assert_within_target(&[
        "kocher_standard",
        "kocher_anterior",
        "kocher_posterior",
        "kocher_medial",
        "kocher_lateral",
    ]);
}

#[test]
fn every_keen_trajectory_of_the_demo_is_shown_within_target_on_both_headsets() {
    assert_within_target(&[
        "keen_standard",
        "keen_anterior",
        "keen_superior",
        "keen_inferior",
    ]);
}

/// Keen's posterior trajectory is the demo's hardest: both headsets see the catheter's single
/// 50 mm tag 2–6° from face-on from 650 mm, with its edges turned about 45° in the image, and
/// the 120 mm lever from the tag to the tip multiplies its tilt error. It was shown 7.7 mm
/// (hmd-1) and 5.2 mm (hmd-2) off while the simulator point-sampled boundary pixels on a fixed
/// 2 × 2 pattern, which put such edges 0.15 px off; a camera integrates over the pixel. The
/// tilt must be within the target at the tip, and its error within the tracker's reported
/// covariance: beyond 3σ in at most 5 % of the frames (0.27 % expected).
#[test]
fn the_demos_face_on_keen_posterior_insertion_is_within_target_and_its_covariance_holds() {
    for (h, i) in insertions("keen_posterior").iter().enumerate() {
        assert!(i.median_view_deg < 10.0, "hmd-{}: {i:?}", h + 1);
        assert!(
            i.entry_mm <= TARGET_MM && i.exit_mm <= TARGET_MM,
            "hmd-{}: {i:?} (target {TARGET_MM} mm)",
            h + 1
        );
        assert!(i.beyond_3_sigma <= 0.05, "hmd-{}: {i:?}", h + 1);
    }
}
