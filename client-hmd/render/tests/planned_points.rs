#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic
//! Point lists the operator accepted from a planning peer (3D Slicer's markups over
//! OpenIGTLink) are drawn where the registration places image space, checked on rendered
//! frames: each point a sphere of the planned colour at its projection, none while no
//! registration is in force, and a newer set of lists replacing the older.

mod common;

use std::sync::Arc;
use std::sync::atomic::{AtomicI64, Ordering};

use common::*;
use nalgebra::{Isometry3, Point3};
use surgnav_config::TrackingPolicy;
use surgnav_core::session::{PlannedPoint, PlannedPointList};
use surgnav_core::update::TrackingState;
use surgnav_render::display::{Clock, FrameLoop, HeadPose, SharedInputs};
use surgnav_render::scene::{PLANNED_POINT_COLOUR, SceneState};

const MS: i64 = 1_000_000;
const NOW_NS: i64 = 10_000 * MS;

#[derive(Clone, Default)]
struct SetClock(Arc<AtomicI64>);

impl Clock for SetClock {
    fn now_ns(&self) -> i64 {
        self.0.load(Ordering::SeqCst)
    }
}

fn list(proposal_id: &str, points: &[(&str, Point3<f64>)]) -> PlannedPointList {
    PlannedPointList {
        proposal_id: proposal_id.into(),
        proposed_by: "openigtlink 127.0.0.1:50312 (Slicer)".into(),
        points: points
            .iter()
            .map(|(name, p)| PlannedPoint {
                name: (*name).into(),
                group: "plan".into(),
                position_image_mm: *p,
            })
            .collect(),
    }
}

const PLANNED: [u8; 3] = [
    PLANNED_POINT_COLOUR.r,
    PLANNED_POINT_COLOUR.g,
    PLANNED_POINT_COLOUR.b,
];

/// Draws one frame of a patient reference in view, registered (or not), after `lists` were
/// accepted; returns the image's planned-colour mask.
fn draw(
    hmd_from_image: &Isometry3<f64>,
    registered: bool,
    accepted: &[Vec<PlannedPointList>],
) -> Vec<bool> {
    let clock = SetClock::default();
    clock.0.store(NOW_NS, Ordering::SeqCst);
    let inputs = SharedInputs::new();
    let mut scene = SceneState::new();
    scene.add_body("reference", "patient_reference", TrackingPolicy::Hold);
    scene.set_image_body(Some("reference"));
    let mut frame_loop = FrameLoop::new(scene, inputs.clone(), Box::new(clock));
    let mut u = update(
        registered.then_some(*hmd_from_image),
        &[(
            "reference",
            TrackingState::Tracked,
            Some(hmd_from_eye() * Isometry3::translation(0.0, 0.0, 400.0)),
        )],
        &[],
    );
    u.capture_time_ns = NOW_NS - 30 * MS;
    inputs.tracking.store(u);
    inputs.head.store(HeadPose {
        time_ns: NOW_NS - 10 * MS,
        hmd_from_head: hmd_from_eye(),
    });
    for lists in accepted {
        inputs.planned_points.store(lists.clone());
        frame_loop.step();
    }
    let mut r = geometry_renderer();
    let image = r.render(frame_loop.scene(), &view()).unwrap();
    mask_of(&image, PLANNED, 0)
}

/// Where an image-space point is seen, px.
fn seen_at(hmd_from_image: &Isometry3<f64>, image_point: Point3<f64>) -> [f64; 2] {
    pinhole_px(&(hmd_from_eye().inverse() * hmd_from_image * image_point))
}

fn at(mask: &[bool], [u, v]: [f64; 2]) -> bool {
    mask[(v.round() as u32 * WIDTH + u.round() as u32) as usize]
}

/// A 2.5 mm sphere at 400 mm is ~5 px across at f = 400 px: its centroid is within a pixel.
const CENTROID_PX: f64 = 1.0;

#[test]
fn accepted_points_are_drawn_where_the_registration_places_them() {
    let entry = Point3::new(0.0, 0.0, 0.0);
    let target = Point3::new(30.0, -20.0, 10.0);
    let hmd_from_image = hmd_from_image_placing(entry, Point3::new(0.0, 0.0, 400.0));
    let mask = draw(
        &hmd_from_image,
        true,
        &[vec![list(
            "proposal-1",
            &[("entry", entry), ("target", target)],
        )]],
    );
    for point in [entry, target] {
        let px = seen_at(&hmd_from_image, point);
        assert!(at(&mask, px), "no planned point drawn at {px:?}");
    }
    // Nothing else of that colour: each sphere is where its point projects.
    let entry_px = seen_at(&hmd_from_image, entry);
    let near_entry: Vec<bool> = mask
        .iter()
        .enumerate()
        .map(|(i, &m)| {
            let (u, v) = ((i as u32 % WIDTH) as f64, (i as u32 / WIDTH) as f64);
            m && (u - entry_px[0]).hypot(v - entry_px[1]) < 20.0
        })
        .collect();
    let centroid = centroid(&near_entry);
    assert!(
        (centroid[0] - entry_px[0]).hypot(centroid[1] - entry_px[1]) < CENTROID_PX,
        "entry drawn at {centroid:?}, projects to {entry_px:?}"
    );
    assert!(
        count(&near_entry) < count(&mask),
        "the target is drawn apart"
    );
}

#[test]
fn no_planned_point_is_drawn_without_a_registration_in_force() {
    let entry = Point3::origin();
    let hmd_from_image = hmd_from_image_placing(entry, Point3::new(0.0, 0.0, 400.0));
    let mask = draw(
        &hmd_from_image,
        false,
        &[vec![list("proposal-1", &[("entry", entry)])]],
    );
    assert_eq!(count(&mask), 0);
}

#[test]
fn a_newer_set_of_accepted_lists_replaces_the_points_drawn_before() {
    let first = Point3::new(-25.0, 0.0, 0.0);
    let second = Point3::new(25.0, 10.0, 0.0);
    let hmd_from_image = hmd_from_image_placing(Point3::origin(), Point3::new(0.0, 0.0, 400.0));
    let mask = draw(
        &hmd_from_image,
        true,
        &[
            vec![list("proposal-1", &[("a", first)])],
            vec![list("proposal-2", &[("b", second)])],
        ],
    );
    assert!(
        !at(&mask, seen_at(&hmd_from_image, first)),
        "the old point stayed"
    );
    assert!(at(&mask, seen_at(&hmd_from_image, second)));
}
