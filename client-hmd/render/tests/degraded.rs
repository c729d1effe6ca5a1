#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic
//! The red banner says why the view cannot be trusted, checked on rendered frames: no server
//! answer (yet, or within the cap), the link to the server down, the headset's world tracking
//! lost (said by the platform, or no head pose within its cap), the patient reference hidden,
//! and no registration in force. Where the reason withdraws the overlay, the model is not drawn;
//! where it does not, what is known is still drawn.

mod common;

use std::sync::Arc;
use std::sync::atomic::{AtomicI64, Ordering};

use common::*;
use nalgebra::{Isometry3, Point3};
use surgnav_config::{Colour, TrackingPolicy};
use surgnav_core::update::TrackingState;
use surgnav_render::display::{
    Clock, DEFAULT_HEAD_SILENCE_CAP_S, DEFAULT_SILENCE_CAP_S, FrameLoop, HeadPose, ServerLink,
    SharedInputs, UntrustedTool, WorldTracking,
};
use surgnav_render::scene::{Appearance, SceneState};

const MS: i64 = 1_000_000;
/// When the frame is drawn, headset clock.
const NOW_NS: i64 = 10_000 * MS;
const MAGENTA: Colour = Colour {
    r: 255,
    g: 0,
    b: 255,
};

#[derive(Clone, Default)]
struct SetClock(Arc<AtomicI64>);

impl Clock for SetClock {
    fn now_ns(&self) -> i64 {
        self.0.load(Ordering::SeqCst)
    }
}

/// What the headset knows when the frame is drawn.
#[derive(Clone)]
struct Known {
    /// Since the newest answer's capture, ms (`None`: no answer yet).
    answer_age_ms: Option<i64>,
    /// The reference's state in the answer, and whether the answer carries a registration.
    reference: TrackingState,
    registered: bool,
    link: Option<ServerLink>,
    world: Option<WorldTracking>,
    /// Since the newest head pose, ms.
    head_age_ms: i64,
    /// Tools whose last verification failed.
    untrusted: Vec<UntrustedTool>,
    /// The server's standing alarms.
    server_alarms: Vec<String>,
}

impl Default for Known {
    fn default() -> Self {
        Self {
            answer_age_ms: Some(30),
            reference: TrackingState::Tracked,
            registered: true,
            link: Some(ServerLink::Connected),
            world: Some(WorldTracking::Tracked),
            head_age_ms: 10,
            untrusted: Vec::new(),
            server_alarms: Vec::new(),
        }
    }
}

/// A patient reference held for ever, and a landmark of the model at the registration's origin,
/// placed in front of the eye.
fn scene() -> SceneState {
    let mut scene = SceneState::new();
    scene.add_body("reference", "patient_reference", TrackingPolicy::Hold);
    scene.set_image_body(Some("reference"));
    scene
        .add_landmark("target", Point3::origin(), 15.0, Appearance::unlit(MAGENTA))
        .unwrap();
    scene
}

/// Draws one frame with what is `known`: the banner's lines, and whether the model is drawn.
fn draw(known: &Known) -> (Vec<String>, bool) {
    let clock = SetClock::default();
    clock.0.store(NOW_NS, Ordering::SeqCst);
    let inputs = SharedInputs::new();
    let mut frame_loop = FrameLoop::new(scene(), inputs.clone(), Box::new(clock));
    let centre_eye = Point3::new(0.0, 0.0, 400.0);
    let hmd_from_image = hmd_from_image_placing(Point3::origin(), centre_eye);
    if let Some(age_ms) = known.answer_age_ms {
        let pose = (!matches!(known.reference, TrackingState::Lost { .. }))
            .then(|| hmd_from_eye() * Isometry3::translation(0.0, 0.0, 400.0));
        let mut u = update(
            known.registered.then_some(hmd_from_image),
            &[("reference", known.reference, pose)],
            &[],
        );
        u.capture_time_ns = NOW_NS - age_ms * MS;
        inputs.tracking.store(u);
    }
    if let Some(link) = &known.link {
        inputs.link.store(link.clone());
    }
    if let Some(world) = known.world {
        inputs.world.store(world);
    }
    if !known.untrusted.is_empty() {
        inputs.untrusted_tools.store(known.untrusted.clone());
    }
    if !known.server_alarms.is_empty() {
        inputs.server_alarms.store(known.server_alarms.clone());
    }
    inputs.head.store(HeadPose {
        time_ns: NOW_NS - known.head_age_ms * MS,
        hmd_from_head: hmd_from_eye(),
    });
    let used = frame_loop.step();
    let mut r = renderer();
    let image = r.render(frame_loop.scene(), &view()).unwrap();
    let report = r.last_report();
    let banner: Vec<String> = report
        .warning
        .as_deref()
        .map(|w| w.split(" | ").map(str::to_owned).collect())
        .unwrap_or_default();
    // What the loop decided is what the frame shows, line for line.
    let reasons: Vec<String> = used.degraded.iter().map(ToString::to_string).collect();
    assert_eq!(banner, reasons);
    for line in &banner {
        assert!(
            report.texts.contains(line),
            "{line:?} not drawn: {:?}",
            report.texts
        );
    }
    if !banner.is_empty() {
        let top_left = image.get_pixel(1, 1).0;
        assert!(
            top_left[0] > 200 && top_left[1] < 80,
            "no red frame: {top_left:?}"
        );
    }
    let [u, v] = pinhole_px(&centre_eye);
    let model_drawn = image.get_pixel(u as u32, v as u32).0 == [255, 0, 255, 255];
    (banner, model_drawn)
}

fn check(known: Known, expected_banner: &[&str], model_drawn: bool) {
    let (banner, drawn) = draw(&known);
    assert_eq!(banner, expected_banner);
    assert_eq!(drawn, model_drawn, "{expected_banner:?}: model drawn");
}

#[test]
fn a_trustworthy_view_has_no_banner_and_shows_the_model() {
    check(Known::default(), &[], true);
}

#[test]
fn the_banner_names_the_server_when_it_has_not_answered_or_is_silent_past_the_cap() {
    check(
        Known {
            answer_age_ms: None,
            link: Some(ServerLink::Connecting),
            ..Known::default()
        },
        &["NO SERVER ANSWER YET: nothing is tracked"],
        false,
    );
    let silent_ms = (DEFAULT_SILENCE_CAP_S * 1e3) as i64 + 300;
    check(
        Known {
            answer_age_ms: Some(silent_ms),
            ..Known::default()
        },
        &["NO SERVER ANSWER FOR 1.3 s: overlay withdrawn"],
        false,
    );
    // The link dropped: said at once, with its reason; the overlay goes at the cap.
    let down = ServerLink::Down {
        reason: "connection lost: timed out; reconnecting (attempt 2)".to_owned(),
    };
    check(
        Known {
            link: Some(down.clone()),
            answer_age_ms: Some(200),
            reference: TrackingState::Tracked,
            ..Known::default()
        },
        &[
            "NO SERVER: connection lost: timed out; reconnecting (attempt 2)",
            "REFERENCE reference HIDDEN 0.2 s: model held",
        ],
        true,
    );
    check(
        Known {
            link: Some(down),
            answer_age_ms: Some(silent_ms),
            ..Known::default()
        },
        &[
            "NO SERVER ANSWER FOR 1.3 s: overlay withdrawn",
            "NO SERVER: connection lost: timed out; reconnecting (attempt 2)",
        ],
        false,
    );
}

#[test]
fn the_banner_says_the_headset_lost_its_world_and_the_overlay_is_withdrawn() {
    check(
        Known {
            world: Some(WorldTracking::Lost),
            ..Known::default()
        },
        &["HEADSET LOST ITS WORLD TRACKING: overlay withdrawn"],
        false,
    );
    // No platform report, but the head poses stopped.
    let stalled_ms = (DEFAULT_HEAD_SILENCE_CAP_S * 1e3) as i64 + 200;
    check(
        Known {
            world: None,
            head_age_ms: stalled_ms,
            ..Known::default()
        },
        &["NO HEAD POSE FOR 0.7 s: overlay withdrawn"],
        false,
    );
}

#[test]
fn the_banner_says_the_reference_is_hidden_held_or_withdrawn() {
    check(
        Known {
            reference: TrackingState::Extended { age_s: 0.4 },
            ..Known::default()
        },
        &["REFERENCE reference HIDDEN 0.4 s: model held"],
        true,
    );
    check(
        Known {
            reference: TrackingState::Lost { age_s: 2.0 },
            registered: false,
            ..Known::default()
        },
        &["REFERENCE reference HIDDEN: model withdrawn"],
        false,
    );
}

#[test]
fn the_banner_says_no_registration_is_in_force_when_the_reference_is_seen_without_one() {
    check(
        Known {
            registered: false,
            ..Known::default()
        },
        &["REGISTRATION NOT IN FORCE: no model shown"],
        false,
    );
}

#[test]
fn the_banner_names_a_tool_that_failed_its_verification_and_the_model_stays() {
    check(
        Known {
            untrusted: vec![UntrustedTool {
                tool_id: "pointer".into(),
                landmark_id: "nasion".into(),
                error_mm: 4.2,
                tolerance_mm: 2.0,
            }],
            ..Known::default()
        },
        &["TOOL pointer FAILED VERIFICATION (4.2 mm > 2.0 mm at nasion): do not trust its tip"],
        true,
    );
}

#[test]
fn the_banner_shows_every_server_alarm_before_the_tools_and_the_model_stays() {
    let set_aside = "session NOT restored: kept as default.json.unreadable-1";
    let first = format!("SERVER ALARM: {set_aside}");
    check(
        Known {
            server_alarms: vec![
                set_aside.into(),
                "device file hl2-a.json NOT restored".into(),
            ],
            untrusted: vec![UntrustedTool {
                tool_id: "pointer".into(),
                landmark_id: "nasion".into(),
                error_mm: 4.2,
                tolerance_mm: 2.0,
            }],
            ..Known::default()
        },
        &[
            first.as_str(),
            "SERVER ALARM: device file hl2-a.json NOT restored",
            "TOOL pointer FAILED VERIFICATION (4.2 mm > 2.0 mm at nasion): do not trust its tip",
        ],
        true,
    );
}
