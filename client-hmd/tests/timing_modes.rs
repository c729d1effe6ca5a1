#![allow(clippy::unwrap_used, clippy::expect_used)] // tests
//! Low-latency against synchronised: the overlay error at display time, against the
//! simulator's truth, for a moving head.
//!
//! The headset camera captures at 30 Hz with the simulator's head motion (`surgnav_sim`'s
//! `HeadMotion`, turned up to a wearer looking round the field: about 20°/s at its fastest);
//! each frame reaches the display `CAPTURE_TO_DISPLAY` after its exposure and the server's
//! answer `PIPELINE` after it. Frames and answers go through `SeeThrough` as the streaming loop
//! hands them over, and a 60 Hz display asks `SeeThroughView` which pose to draw from, at each
//! display time, in each mode. The error is where a point of the patient (500 mm ahead, on a
//! 100 mm grid) is drawn against where the true camera at display time sees it, in pixels of
//! the HoloLens 2 1280x720 camera. The tracking is exact: what is measured is timing alone.
//!
//! Run with `-- --nocapture` to see the figures (BENCHMARKS.md records them).

use std::sync::Arc;

use bytes::Bytes;
use nalgebra::{Isometry3, Point3};
use surgnav_core::camera::{Distortion, Intrinsics};
use surgnav_core::update::TrackingUpdate;
use surgnav_hmd::client::ReceivedUpdate;
use surgnav_hmd::runner::StreamObserver;
use surgnav_hmd::see_through::{SeeThrough, SeeThroughView, TimingMode};
use surgnav_hmd::source::CapturedFrame;
use surgnav_render::display::SharedInputs;
use surgnav_sim::motion::HeadMotion;

const MS: i64 = 1_000_000;
const CAMERA_PERIOD_NS: i64 = 33_333_333;
const DISPLAY_PERIOD_NS: i64 = 16_666_667;
/// Exposure to the frame in the headset app (readout, transfer).
const CAPTURE_TO_DISPLAY_NS: i64 = 10 * MS;
const DURATION_NS: i64 = 20_000 * MS;

fn camera() -> Intrinsics {
    // HoloLens 2 PV camera at 1280x720, about 64° across.
    Intrinsics::new(
        1280,
        720,
        [1000.0, 1000.0],
        [639.5, 359.5],
        Distortion::None,
    )
    .unwrap()
}

fn head() -> HeadMotion {
    HeadMotion {
        eye_mm: Point3::origin(),
        target_mm: Point3::new(0.0, 0.0, 500.0),
        sway_mm: 60.0,
        look_deg: 20.0,
        tremor_deg: 0.05,
        phases: [0.3, 1.1, 2.0, 4.2, 0.7, 5.1, 1.9, 3.3, 0.2, 2.8, 4.4, 1.5],
    }
}

fn pose_at(head: &HeadMotion, t_ns: i64) -> Isometry3<f64> {
    head.hmd_from_camera(t_ns as f64 / 1e9)
}

/// Patient points: a 100 mm grid round the looked-at point.
fn patient_points() -> Vec<Point3<f64>> {
    let mut points = Vec::new();
    for x in [-50.0, 0.0, 50.0] {
        for y in [-50.0, 0.0, 50.0] {
            for z in [450.0, 500.0, 550.0] {
                points.push(Point3::new(x, y, z));
            }
        }
    }
    points
}

fn project(k: &Intrinsics, hmd_from_camera: &Isometry3<f64>, p: &Point3<f64>) -> [f64; 2] {
    let c = hmd_from_camera.inverse_transform_point(p);
    let [fx, fy] = k.focal_px();
    let [cx, cy] = k.principal_point_px();
    [fx * c.x / c.z + cx, fy * c.y / c.z + cy]
}

#[derive(Debug, Clone, Copy)]
struct Errors {
    mean_px: f64,
    p95_px: f64,
    max_px: f64,
}

/// The overlay error of `mode` over the run, with answers `pipeline_ns` after capture.
fn measure(mode: TimingMode, pipeline_ns: i64) -> Errors {
    let head = head();
    let k = camera();
    let points = patient_points();
    let shared = SeeThrough::new(k, SharedInputs::new());
    let view = SeeThroughView::new(Arc::clone(&shared), mode);
    let gray = Bytes::from(vec![0u8; (k.width_px() * k.height_px()) as usize]);
    // Events in time order: frames arriving, answers arriving, display frames.
    let mut next_frame = 1u64;
    let mut next_answer = 1u64;
    let mut errors = Vec::new();
    let mut t_display = 500 * MS;
    while t_display < DURATION_NS {
        loop {
            let capture = next_frame as i64 * CAMERA_PERIOD_NS;
            if capture + CAPTURE_TO_DISPLAY_NS > t_display {
                break;
            }
            shared.frame_captured(
                next_frame,
                &CapturedFrame {
                    capture_time_ns: capture,
                    hmd_from_camera: pose_at(&head, capture),
                    width_px: k.width_px(),
                    height_px: k.height_px(),
                    gray: gray.clone(),
                    world_tracking: Default::default(),
                    intrinsics: None,
                },
            );
            next_frame += 1;
        }
        let mut update_sequence = None;
        loop {
            let capture = next_answer as i64 * CAMERA_PERIOD_NS;
            if capture + pipeline_ns > t_display || next_answer >= next_frame {
                break;
            }
            shared.update_received(&ReceivedUpdate {
                update: TrackingUpdate {
                    frame_sequence: next_answer,
                    capture_time_ns: capture,
                    hmd_from_image: Some(Isometry3::identity()),
                    bodies: Vec::new(),
                    tools: Vec::new(),
                    timings: Default::default(),
                    frames_dropped: 0,
                    server_receive_ns: 0,
                    server_send_ns: 0,
                    camera_world_pose: Default::default(),
                },
                timings: Default::default(),
                received_ns: capture + pipeline_ns,
                via_stream: false,
            });
            update_sequence = Some(next_answer);
            next_answer += 1;
        }
        let update_sequence = update_sequence.or((next_answer > 1).then(|| next_answer - 1));
        if update_sequence.is_some() {
            let chosen = view.choose(t_display, update_sequence);
            let truth = pose_at(&head, t_display);
            for p in &points {
                let [u, v] = project(&k, &chosen.hmd_from_eye, p);
                let [tu, tv] = project(&k, &truth, p);
                errors.push(((u - tu).powi(2) + (v - tv).powi(2)).sqrt());
            }
        }
        t_display += DISPLAY_PERIOD_NS;
    }
    errors.sort_by(f64::total_cmp);
    Errors {
        mean_px: errors.iter().sum::<f64>() / errors.len() as f64,
        p95_px: errors[(errors.len() as f64 * 0.95) as usize],
        max_px: *errors.last().unwrap(),
    }
}

#[test]
fn low_latency_overlay_error_is_smaller_than_synchronised_for_a_moving_head() {
    println!(
        "| pipeline latency | synchronised mean / p95 / max px | low-latency mean / p95 / max px |"
    );
    println!("|---|---|---|");
    for pipeline_ms in [40, 80, 150] {
        let sync = measure(TimingMode::Synchronised, pipeline_ms * MS);
        let low = measure(TimingMode::LowLatency, pipeline_ms * MS);
        println!(
            "| {pipeline_ms} ms | {:.2} / {:.2} / {:.2} | {:.2} / {:.2} / {:.2} |",
            sync.mean_px, sync.p95_px, sync.max_px, low.mean_px, low.p95_px, low.max_px
        );
        assert!(
            low.mean_px < sync.mean_px && low.p95_px < sync.p95_px,
            "{pipeline_ms} ms: low-latency {low:?} vs synchronised {sync:?}"
        );
        // The head does move: synchronised lags visibly.
        assert!(sync.p95_px > 2.0, "{sync:?}");
    }
}
