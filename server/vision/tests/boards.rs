//! Bodies laid out by a board (a grid board, a ChArUco diamond) of a lab's own dictionary,
//! rendered by the simulator from that dictionary's codes and tracked from the same
//! configuration: each body's pose against the truth.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests

use std::path::PathBuf;

use surgnav_core::camera::Intrinsics;
use surgnav_sim::{ScenarioKind, ScenarioSettings, Scene, SimSettings, Simulator};
use surgnav_vision::{GrayImage, Tracker, TrackerOptions};

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/data/real-photos/opencv-aruco-tutorial")
}

fn application() -> surgnav_config::Application {
    let text = r#"
schema = 1
name = "boards"
coordinates = "LPS"

[[dictionaries]]
name = "tutorial"
file = "tutorial_dict.yml"

[[bodies]]
name = "grid"
kind = "patient_reference"
tracking = "drop"
board = { layout = "grid", family = "tutorial", markers_x = 3, markers_y = 2, marker_mm = 30, separation_mm = 6, first_id = 20 }

[[bodies]]
name = "diamond"
kind = "tool"
tracking = "drop"
board = { layout = "charuco_diamond", family = "tutorial", square_mm = 40, marker_mm = 25, ids = [30, 31, 32, 33] }
"#;
    surgnav_config::parse_str(text, &dir().join("boards.toml")).unwrap()
}

/// The simulator's image as the tracker takes it.
fn gray(image: &surgnav_sim::GrayImage) -> GrayImage {
    GrayImage::new(image.width, image.height, image.data.clone()).unwrap()
}

#[test]
fn a_grid_board_and_a_diamond_of_a_custom_dictionary_are_tracked_to_their_true_poses() {
    let app = application();
    let scene = Scene::from_application(
        &app,
        ScenarioKind::HeadMotion,
        &ScenarioSettings {
            seed: 5,
            duration_s: 1.0,
            ..ScenarioSettings::default()
        },
    )
    .unwrap();
    let intrinsics = Intrinsics::from_horizontal_fov(960, 540, 64.7).unwrap();
    let settings = SimSettings {
        frames: 6,
        ..SimSettings::default()
    };
    let sim = Simulator::new(scene, intrinsics, settings).unwrap();
    let mut tracker = Tracker::new(&app, TrackerOptions::default()).unwrap();
    for (name, markers) in [("grid", 6), ("diamond", 4)] {
        let (mut measured, mut worst_mm, mut worst_deg) = (0, 0.0_f64, 0.0_f64);
        for frame in sim.frames() {
            let truth = frame.truth.bodies.iter().find(|b| b.name == name).unwrap();
            if truth.markers.iter().filter(|m| m.fully_visible()).count() < markers {
                continue;
            }
            let result = tracker
                .process(
                    &gray(&frame.image).view(),
                    &frame.reported_intrinsics,
                    frame.capture_time_ns,
                    Some(&frame.reported_hmd_from_camera),
                )
                .unwrap();
            let body = result
                .bodies
                .iter()
                .find(|b| b.body == name)
                .unwrap_or_else(|| panic!("{name} is measured in every frame that shows it"));
            assert_eq!(
                body.quality.markers_used as usize, markers,
                "{:?}",
                body.quality
            );
            let error = body.hmd_from_body.unwrap().inverse() * truth.hmd_from_body;
            worst_mm = worst_mm.max(error.translation.vector.norm());
            worst_deg = worst_deg.max(error.rotation.angle().to_degrees());
            measured += 1;
        }
        println!(
            "{name}: {measured} frames, within {worst_mm:.3} mm and {worst_deg:.3} degrees of the truth"
        );
        assert!(measured >= 4, "{measured} frames showed the {name}");
        assert!(
            worst_mm < 1.0 && worst_deg < 0.5,
            "{name}: {worst_mm} mm, {worst_deg} degrees"
        );
    }
}
