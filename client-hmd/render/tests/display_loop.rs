#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic
//! The display loop keeps its rate when the network stalls; states turn extended, then lost,
//! and past the silence cap everything is lost and the rendered view says why.

mod common;

use std::sync::Arc;
use std::sync::atomic::{AtomicI64, Ordering};

use common::*;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use surgnav_config::{Colour, TrackingPolicy};
use surgnav_core::update::TrackingState;
use surgnav_render::display::{
    Clock, DEFAULT_SILENCE_CAP_S, FrameLoop, HeadPose, SceneChange, SharedInputs,
};
use surgnav_render::scene::{Appearance, ItemKind, SceneState};
use surgnav_render::{HeadlessRenderer, StereoView};

/// A clock the test sets.
#[derive(Clone, Default)]
struct SimClock(Arc<AtomicI64>);

impl Clock for SimClock {
    fn now_ns(&self) -> i64 {
        self.0.load(Ordering::SeqCst)
    }
}

const DISPLAY_HZ: i64 = 60;
const CAMERA_EVERY_FRAMES: i64 = 2; // 30 Hz updates
const STALL_AT_FRAME: i64 = 60; // 1 s
const FRAMES: i64 = 150; // 2.5 s
const NS_PER_FRAME: i64 = 1_000_000_000 / DISPLAY_HZ;
const TOOL_HOLD_S: f64 = 0.2;

fn scene() -> SceneState {
    let mut scene = SceneState::new();
    scene.add_body("reference", "patient_reference", TrackingPolicy::Hold);
    scene.add_body(
        "catheter",
        "tool",
        TrackingPolicy::HoldFor {
            duration_s: TOOL_HOLD_S,
        },
    );
    scene.add_tool("catheter", "catheter", true);
    scene
        .add_trajectory(
            "plan",
            Point3::new(0.0, 0.0, 400.0),
            Point3::new(0.0, 0.0, 520.0),
            &[0.5],
            Appearance::opaque(Colour { r: 0, g: 200, b: 0 }),
        )
        .unwrap();
    scene
}

fn head_at(frame: i64) -> Isometry3<f64> {
    let t = frame as f64 / DISPLAY_HZ as f64;
    Isometry3::from_parts(
        Translation3::new(20.0 * t.sin(), 0.0, 0.0),
        UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.05 * t.cos()),
    )
}

#[test]
fn a_stalled_network_keeps_the_frame_rate_and_turns_states_extended_then_lost() {
    let clock = SimClock::default();
    let inputs = SharedInputs::new();
    let mut frame_loop = FrameLoop::new(scene(), inputs.clone(), Box::new(clock.clone()));
    let mut renderer = HeadlessRenderer::new(160, 120).unwrap_or_else(|e| panic!("{e}"));
    let projection = surgnav_render::Projection::symmetric(40.0, 4.0 / 3.0, 10.0, 5000.0).unwrap();

    // An operator thread holds the change queue for the whole test (a stalled writer): the loop
    // must not wait for it.
    let (locked_tx, locked_rx) = std::sync::mpsc::channel();
    let (release_tx, release_rx) = std::sync::mpsc::channel::<()>();
    let stalled = {
        let inputs = inputs.clone();
        std::thread::spawn(move || {
            let _guard = inputs.changes_lock();
            locked_tx.send(()).unwrap();
            let _ = release_rx.recv();
        })
    };
    locked_rx.recv().unwrap();

    let mut frames_rendered = 0;
    let mut states = Vec::new();
    for frame in 0..FRAMES {
        let now_ns = frame * NS_PER_FRAME;
        clock.0.store(now_ns, Ordering::SeqCst);
        // Head tracking runs on the headset: a new pose every display frame, network or not.
        inputs.head.store(HeadPose {
            time_ns: now_ns,
            hmd_from_head: head_at(frame),
        });
        // The server answers at 30 Hz until the stall.
        if frame < STALL_AT_FRAME && frame % CAMERA_EVERY_FRAMES == 0 {
            let mut u = update(
                Some(Isometry3::identity()),
                &[
                    (
                        "reference",
                        TrackingState::Tracked,
                        Some(Isometry3::identity()),
                    ),
                    (
                        "catheter",
                        TrackingState::Tracked,
                        Some(Isometry3::identity()),
                    ),
                ],
                &[(
                    "catheter",
                    "catheter",
                    TrackingState::Tracked,
                    Some(Isometry3::translation(1.0, 0.0, 380.0)),
                )],
            );
            u.frame_sequence = frame as u64;
            u.capture_time_ns = now_ns;
            inputs.tracking.store(u);
        }
        let used = frame_loop.step();
        assert_eq!(
            used.head.unwrap().time_ns,
            now_ns,
            "frame {frame} drew an old head pose"
        );
        let stereo = StereoView::from_head(
            &used.head.unwrap().hmd_from_head,
            64.0,
            projection,
            projection,
        );
        // Rendering every frame keeps the test honest but slow on lavapipe; every tenth frame
        // and every frame around the transitions is drawn.
        let silence_cap_frame = STALL_AT_FRAME + (DEFAULT_SILENCE_CAP_S * DISPLAY_HZ as f64) as i64;
        let warning = if frame % 10 == 0
            || (STALL_AT_FRAME..STALL_AT_FRAME + 20).contains(&frame)
            || (silence_cap_frame - 4..silence_cap_frame + 4).contains(&frame)
        {
            renderer
                .render_only(frame_loop.scene(), &stereo.views())
                .unwrap();
            frames_rendered += 1;
            Some(renderer.last_report().warning.clone())
        } else {
            None
        };
        let scene = frame_loop.scene();
        states.push((
            frame,
            scene.body("catheter").unwrap().state,
            scene.body("reference").unwrap().state,
            scene.guidance().first().map(|g| !g.held.is_empty()),
            scene.hmd_from_image().is_some(),
            warning,
        ));
    }
    release_tx.send(()).unwrap();
    stalled.join().unwrap();

    assert_eq!(states.len() as i64, FRAMES, "one step per display tick");
    assert!(frames_rendered > 20);
    let last_update_ns = (STALL_AT_FRAME - CAMERA_EVERY_FRAMES) * NS_PER_FRAME;
    let mut silent_frames_drawn = 0;
    for (frame, catheter, reference, held, registered, warning) in states {
        let since = (frame * NS_PER_FRAME - last_update_ns) as f64 / 1e9;
        if since > DEFAULT_SILENCE_CAP_S + 1e-9 {
            // No server answer past the cap: nothing is drawn as known, even the held reference.
            assert!(
                matches!(reference, TrackingState::Lost { .. }),
                "frame {frame}: {reference:?}"
            );
            assert!(matches!(catheter, TrackingState::Lost { .. }));
            assert!(!registered, "frame {frame}: the model must not be drawn");
            if let Some(warning) = warning {
                let warning = warning.unwrap_or_default();
                assert!(
                    warning.starts_with("NO SERVER ANSWER FOR"),
                    "frame {frame}: {warning:?}"
                );
                silent_frames_drawn += 1;
            }
            continue;
        }
        if let Some(Some(w)) = &warning {
            assert!(!w.starts_with("NO SERVER"), "frame {frame}: {w}");
        }
        if frame < STALL_AT_FRAME || since <= 0.1 {
            assert_eq!(catheter, TrackingState::Tracked, "frame {frame}");
            assert_eq!(held, Some(false));
        } else if since <= TOOL_HOLD_S + 1e-9 {
            let TrackingState::Extended { age_s } = catheter else {
                panic!("frame {frame}: catheter {catheter:?}, expected extended");
            };
            assert!((age_s - since).abs() < 1e-6);
            assert_eq!(
                held,
                Some(true),
                "frame {frame}: guidance on a held pose must warn"
            );
            assert!(matches!(reference, TrackingState::Extended { .. }));
        } else {
            assert!(
                matches!(catheter, TrackingState::Lost { .. }),
                "frame {frame}: {catheter:?}"
            );
            assert_eq!(held, None, "no guidance from a lost tool");
            // The reference is held while the silence is shorter than the cap.
            let TrackingState::Extended { age_s } = reference else {
                panic!("frame {frame}: reference {reference:?}");
            };
            assert!((age_s - since).abs() < 1e-6);
            assert!(registered);
        }
    }
    assert!(silent_frames_drawn > 3, "{silent_frames_drawn}");
}

#[test]
fn queued_changes_apply_on_the_next_frame() {
    let clock = SimClock::default();
    let inputs = SharedInputs::new();
    let mut frame_loop = FrameLoop::new(scene(), inputs.clone(), Box::new(clock));
    frame_loop.step();
    let id = frame_loop
        .scene()
        .find(ItemKind::Trajectory, "plan")
        .unwrap();
    assert!(frame_loop.scene().item(id).unwrap().appearance.visible);
    inputs.push_change(SceneChange::Visible {
        kind: ItemKind::Trajectory,
        name: "plan".into(),
        visible: false,
    });
    assert_eq!(frame_loop.step().changes_applied, 1);
    assert!(!frame_loop.scene().item(id).unwrap().appearance.visible);
}
