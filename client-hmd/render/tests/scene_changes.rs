#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic
//! Run-time changes (appearance, tracking state) show on the next frame; bad items fail alone.

mod common;

use common::*;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use surgnav_config::mesh::{MeshProblem, TriangleMesh};
use surgnav_config::{Colour, Convention, Material, TrackingPolicy};
use surgnav_core::update::TrackingState;
use surgnav_render::scene::{Appearance, ItemKind, SceneError, SceneState, Verdict};

const GREEN: Colour = Colour { r: 0, g: 255, b: 0 };
const BLUE: Colour = Colour { r: 0, g: 0, b: 255 };

fn cube(centre: Point3<f64>, half_mm: f64) -> TriangleMesh {
    let c = |x: f64, y: f64, z: f64| centre + Vector3::new(x, y, z) * half_mm;
    TriangleMesh {
        positions_mm: vec![
            c(-1.0, -1.0, -1.0),
            c(1.0, -1.0, -1.0),
            c(1.0, 1.0, -1.0),
            c(-1.0, 1.0, -1.0),
            c(-1.0, -1.0, 1.0),
            c(1.0, -1.0, 1.0),
            c(1.0, 1.0, 1.0),
            c(-1.0, 1.0, 1.0),
        ],
        triangles: vec![
            [0, 2, 1],
            [0, 3, 2],
            [4, 5, 6],
            [4, 6, 7],
            [0, 1, 5],
            [0, 5, 4],
            [2, 3, 7],
            [2, 7, 6],
            [1, 2, 6],
            [1, 6, 5],
            [0, 4, 7],
            [0, 7, 3],
        ],
    }
}

/// A scene with one cube at the view's centre, 500 mm ahead.
fn cube_scene(appearance: Appearance) -> (SceneState, surgnav_render::ItemId) {
    let mut scene = SceneState::new();
    let hmd_from_image = hmd_from_image_placing(Point3::origin(), Point3::new(0.0, 0.0, 500.0));
    let id = scene
        .add_model("cube", &cube(Point3::origin(), 40.0), appearance)
        .unwrap();
    scene.apply_update(&update(Some(hmd_from_image), &[], &[]));
    (scene, id)
}

fn centre_pixel(image: &image::RgbaImage) -> [u8; 4] {
    image.get_pixel(WIDTH / 2, HEIGHT / 2).0
}

#[test]
fn colour_visibility_and_opacity_changes_show_on_the_next_frame() {
    let mut r = geometry_renderer();
    let (mut scene, id) = cube_scene(Appearance::unlit(GREEN));
    assert_eq!(
        centre_pixel(&r.render(&scene, &view()).unwrap()),
        [0, 255, 0, 255]
    );

    scene.update_appearance(id, |a| a.colour = BLUE).unwrap();
    assert_eq!(
        centre_pixel(&r.render(&scene, &view()).unwrap()),
        [0, 0, 255, 255]
    );

    scene.update_appearance(id, |a| a.visible = false).unwrap();
    assert_eq!(
        centre_pixel(&r.render(&scene, &view()).unwrap())[..3],
        [0, 0, 0]
    );

    scene
        .update_appearance(id, |a| {
            a.visible = true;
            a.opacity = 0.5;
        })
        .unwrap();
    // Half of linear blue over black, back and front faces both blended: 1 − (1 − 0.5)² = 0.75
    // of linear full blue, which is sRGB 225.
    let blended = centre_pixel(&r.render(&scene, &view()).unwrap());
    assert_eq!(blended[..2], [0, 0]);
    assert!(blended[2].abs_diff(225) <= 2, "blended blue {}", blended[2]);

    assert!(matches!(
        scene.update_appearance(id, |a| a.opacity = 1.5),
        Err(SceneError::Opacity { .. })
    ));
}

#[test]
fn lit_and_unlit_materials_differ_and_lighting_follows_the_surface() {
    let mut r = geometry_renderer();
    let (mut scene, id) = cube_scene(Appearance::opaque(GREEN));
    let lit = r.render(&scene, &view()).unwrap();
    scene
        .update_appearance(id, |a| a.material = Material::Unlit)
        .unwrap();
    let unlit = r.render(&scene, &view()).unwrap();
    assert_eq!(count(&mask(&lit)), count(&mask(&unlit)), "same silhouette");
    // Unlit is one flat colour; lit faces at different angles to the eye get different shades.
    let shades = |img: &image::RgbaImage| {
        img.pixels()
            .filter(|p| p.0[1] > 0)
            .map(|p| p.0[1])
            .collect::<std::collections::BTreeSet<_>>()
            .len()
    };
    assert_eq!(shades(&unlit), 1);
    assert!(shades(&lit) >= 3);
}

fn tool_scene() -> SceneState {
    let mut scene = SceneState::new();
    scene.add_body("reference", "patient_reference", TrackingPolicy::Hold);
    scene.set_image_body(Some("reference"));
    scene.add_body(
        "catheter",
        "tool",
        TrackingPolicy::HoldFor { duration_s: 0.2 },
    );
    scene.add_tool("catheter", "catheter", true);
    // Trajectory straight ahead, from 400 to 520 mm in the eye frame (image = eye frame here).
    scene
        .add_trajectory(
            "plan",
            Point3::new(0.0, 0.0, 400.0),
            Point3::new(0.0, 0.0, 520.0),
            &[0.5],
            Appearance::opaque(GREEN),
        )
        .unwrap();
    scene
}

/// The tip 1.5 mm off the axis, 30 mm before the entry, pointing along the trajectory (+z):
/// the shaft (tip → handle) is −z.
fn hmd_from_tip() -> Isometry3<f64> {
    hmd_from_eye()
        * Isometry3::from_parts(
            Translation3::new(1.5, 0.0, 370.0),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
        )
}

#[test]
fn guidance_shows_the_core_figures_colour_coded() {
    let mut r = renderer();
    let mut scene = tool_scene();
    scene.apply_update(&update(
        Some(hmd_from_eye()),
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
            Some(hmd_from_tip()),
        )],
    ));
    let guidance = scene.guidance();
    let g = &guidance[0];
    let (name, figures) = g.trajectory.as_ref().unwrap();
    assert_eq!(name, "plan");
    assert!((figures.distance_from_axis_mm - 1.5).abs() < 1e-9);
    assert!(figures.angle_to_trajectory_deg.abs() < 1e-6);
    assert!((figures.tip_to_exit_mm - (150.0f64.powi(2) + 1.5f64.powi(2)).sqrt()).abs() < 1e-9);
    assert_eq!(g.distance_verdict, Some(Verdict::Within));
    assert_eq!(g.angle_verdict, Some(Verdict::Within));
    assert!(g.held.is_empty());

    r.render(&scene, &view()).unwrap();
    let texts = &r.last_report().texts;
    for expected in [
        "plan",
        "exit   150.0 mm",
        "axis     1.5 mm",
        "angle    0.0°",
    ] {
        assert!(
            texts.iter().any(|t| t == expected),
            "{expected:?} not in {texts:?}"
        );
    }
    assert!(r.last_report().warning.is_none());

    // 3.5 mm off: beyond 2 mm but within 4 mm: amber; 5 mm: red.
    scene.set_tolerance(surgnav_render::scene::GuidanceTolerance {
        distance_mm: 2.0,
        angle_deg: 2.0,
    });
    for (offset_mm, verdict) in [(3.5, Verdict::Near), (5.0, Verdict::Outside)] {
        let tip = hmd_from_eye()
            * Isometry3::from_parts(
                Translation3::new(offset_mm, 0.0, 370.0),
                UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
            );
        scene.apply_update(&update(
            Some(hmd_from_eye()),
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
            &[("catheter", "catheter", TrackingState::Tracked, Some(tip))],
        ));
        assert_eq!(scene.guidance()[0].distance_verdict, Some(verdict));
    }
}

#[test]
fn tracking_state_changes_show_and_held_guidance_warns() {
    let mut r = renderer();
    let mut scene = tool_scene();
    let tracked = [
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
    ];
    let tool = |state| [("catheter", "catheter", state, Some(hmd_from_tip()))];
    scene.apply_update(&update(
        Some(hmd_from_eye()),
        &tracked,
        &tool(TrackingState::Tracked),
    ));
    let image = r.render(&scene, &view()).unwrap();
    let texts = r.last_report().texts.clone();
    assert!(texts.contains(&"catheter TRACKED".to_owned()), "{texts:?}");
    assert!(r.last_report().warning.is_none());
    let top_row_red = |img: &image::RgbaImage| {
        (0..WIDTH)
            .filter(|&x| img.get_pixel(x, 1).0[..3] == [255, 23, 68])
            .count()
    };
    assert_eq!(top_row_red(&image), 0);

    // The tool's marker is hidden: extended with its age, and guidance on a held pose warns.
    let extended = TrackingState::Extended { age_s: 0.12 };
    scene.apply_update(&update(
        Some(hmd_from_eye()),
        &[
            tracked[0],
            ("catheter", extended, Some(Isometry3::identity())),
        ],
        &tool(extended),
    ));
    let image = r.render(&scene, &view()).unwrap();
    let report = r.last_report().clone();
    assert!(
        report.texts.contains(&"catheter EXTENDED 0.1 s".to_owned()),
        "{:?}",
        report.texts
    );
    assert_eq!(
        report.warning.as_deref(),
        Some("HELD POSE: catheter unseen 0.1 s")
    );
    assert_eq!(
        top_row_red(&image),
        WIDTH as usize,
        "a red frame across the whole top"
    );
    // The extension is still drawn while extended, in amber at the tool itself.
    let extension_drawn = report.items_drawn[0];
    let extension = scene.find(ItemKind::ToolExtension, "catheter").unwrap();
    assert_eq!(
        scene
            .display_appearance(scene.item(extension).unwrap())
            .colour,
        surgnav_render::scene::HELD_COLOUR
    );

    // Lost: no pose, no extension, no guidance, no warning (nothing is shown as if it were
    // known), and the state says so.
    let lost = TrackingState::Lost { age_s: 0.3 };
    scene.apply_update(&update(
        Some(hmd_from_eye()),
        &[tracked[0], ("catheter", lost, None)],
        &[("catheter", "catheter", lost, None)],
    ));
    r.render(&scene, &view()).unwrap();
    let report = r.last_report().clone();
    assert!(report.texts.contains(&"catheter LOST 0.3 s".to_owned()));
    assert!(report.warning.is_none());
    assert_eq!(report.items_drawn[0], extension_drawn - 1, "extension gone");
    assert!(!report.texts.iter().any(|t| t.starts_with("axis")));

    // A held registration (reference extended) warns too.
    scene.apply_update(&update(
        Some(hmd_from_eye()),
        &[
            (
                "reference",
                TrackingState::Extended { age_s: 2.0 },
                Some(Isometry3::identity()),
            ),
            tracked[1],
        ],
        &tool(TrackingState::Tracked),
    ));
    r.render(&scene, &view()).unwrap();
    assert_eq!(
        r.last_report().warning.as_deref(),
        Some("HELD POSE: reference unseen 2.0 s")
    );
}

#[test]
fn bad_items_fail_alone_with_a_clear_error_and_the_rest_renders() {
    let dir = tempfile::tempdir().unwrap();
    let corrupt = dir.path().join("corrupt.stl");
    std::fs::write(&corrupt, b"solid x\nfacet normal 0 0 oops\n").unwrap();
    let missing = dir.path().join("missing.ply");

    let (mut scene, _) = cube_scene(Appearance::unlit(GREEN));
    let errors = [
        scene
            .add_model_file(
                "missing",
                &missing,
                Convention::Lps,
                Appearance::unlit(BLUE),
            )
            .unwrap_err(),
        scene
            .add_model_file(
                "corrupt",
                &corrupt,
                Convention::Lps,
                Appearance::unlit(BLUE),
            )
            .unwrap_err(),
        scene
            .add_model(
                "nan",
                &TriangleMesh {
                    positions_mm: vec![
                        Point3::origin(),
                        Point3::new(f64::NAN, 0.0, 0.0),
                        Point3::new(0.0, 1.0, 0.0),
                    ],
                    triangles: vec![[0, 1, 2]],
                },
                Appearance::unlit(BLUE),
            )
            .unwrap_err(),
        scene
            .add_model(
                "empty",
                &TriangleMesh {
                    positions_mm: vec![],
                    triangles: vec![],
                },
                Appearance::unlit(BLUE),
            )
            .unwrap_err(),
        scene
            .add_trajectory(
                "zero",
                Point3::origin(),
                Point3::origin(),
                &[],
                Appearance::unlit(BLUE),
            )
            .unwrap_err(),
        scene
            .add_landmark(
                "nowhere",
                Point3::new(f64::INFINITY, 0.0, 0.0),
                2.0,
                Appearance::unlit(BLUE),
            )
            .unwrap_err(),
    ];
    let messages: Vec<String> = errors.iter().map(ToString::to_string).collect();
    assert!(
        messages[0].contains("\"missing\"") && messages[0].contains("missing.ply"),
        "{}",
        messages[0]
    );
    assert!(
        messages[1].contains("\"corrupt\"")
            && messages[1].contains("corrupt.stl")
            && messages[1].contains("parse"),
        "{}",
        messages[1]
    );
    assert!(matches!(
        errors[2],
        SceneError::MeshContent {
            problem: MeshProblem::NonFiniteVertex { vertex: 1 },
            ..
        }
    ));
    assert!(
        messages[2].contains("\"nan\"") && messages[2].contains("vertex 1"),
        "{}",
        messages[2]
    );
    assert!(matches!(
        errors[3],
        SceneError::MeshContent {
            problem: MeshProblem::NoTriangles,
            ..
        }
    ));
    assert!(matches!(
        errors[4],
        SceneError::Degenerate {
            kind: ItemKind::Trajectory,
            ..
        }
    ));
    assert!(matches!(
        errors[5],
        SceneError::NonFinite {
            kind: ItemKind::Landmark,
            ..
        }
    ));

    // The good model still renders.
    let mut r = geometry_renderer();
    assert_eq!(
        centre_pixel(&r.render(&scene, &view()).unwrap()),
        [0, 255, 0, 255]
    );
}

#[test]
fn an_application_with_one_bad_model_builds_the_rest_and_reports_it() {
    let mut app = surgnav_config::load(&example("ventricular_catheter.toml")).unwrap();
    let good_models = app.models.len();
    let mut bad = app.models[0].clone();
    bad.name = "broken".into();
    bad.mesh.positions_mm[3].y = f64::NAN;
    app.models.push(bad);
    let scene = SceneState::from_application(&app);
    assert_eq!(scene.rejected().len(), 1);
    assert!(scene.rejected()[0].to_string().contains("\"broken\""));
    let models = scene
        .items()
        .filter(|(_, i)| i.kind == ItemKind::Model)
        .count();
    assert_eq!(models, good_models);
    assert_eq!(
        scene
            .items()
            .filter(|(_, i)| i.kind == ItemKind::Trajectory)
            .count(),
        app.trajectories.len()
    );
    assert_eq!(
        scene
            .items()
            .filter(|(_, i)| i.kind == ItemKind::Landmark)
            .count(),
        app.landmarks.len()
    );

    // And the overlay says what is not shown.
    let mut r = renderer();
    let mut scene = scene;
    scene.apply_update(&update(
        Some(hmd_from_image_placing(
            Point3::origin(),
            Point3::new(0.0, 0.0, 600.0),
        )),
        &[],
        &[],
    ));
    r.render(&scene, &view()).unwrap();
    assert!(
        r.last_report()
            .texts
            .iter()
            .any(|t| t.starts_with("not shown: model \"broken\"")),
        "{:?}",
        r.last_report().texts
    );
}
