#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic
//! Where things land: rendered geometry against independent projections of the same input.

mod common;

use common::*;
use nalgebra::{Isometry3, Point3, Vector3};
use surgnav_config::mesh::load_mesh;
use surgnav_config::{Colour, Convention, Material};
use surgnav_render::scene::{Appearance, SceneState};

/// Rasterisation puts a pixel inside when its centre is: an edge is found to half a pixel, and
/// the tube's end cap, seen nearly edge-on, adds a tenth.
const ENDPOINT_TOLERANCE_PX: f64 = 1.0;
/// Silhouette overlap (IoU) against the independent rasterisation required for an exact pose.
const MIN_SILHOUETTE_IOU: f64 = 0.98;

const MAGENTA: Colour = Colour {
    r: 255,
    g: 0,
    b: 255,
};

#[test]
fn trajectory_entry_and_exit_land_within_a_pixel_of_their_projection() {
    let mut r = geometry_renderer();
    // In the eye frame: a trajectory across the view at 300 mm, slanted.
    let entry_eye = Point3::new(-60.0, -25.0, 300.0);
    let exit_eye = Point3::new(55.0, 30.0, 320.0);
    let entry_image = Point3::new(10.0, -20.0, 35.0);
    let hmd_from_image = hmd_from_image_placing(entry_image, entry_eye);
    let eye_from_image = hmd_from_eye().inverse() * hmd_from_image;
    let exit_image = eye_from_image.inverse() * exit_eye;

    let mut scene = SceneState::new();
    scene
        .add_trajectory(
            "t",
            entry_image,
            exit_image,
            &[],
            Appearance::unlit(MAGENTA),
        )
        .unwrap();
    scene.apply_update(&update(Some(hmd_from_image), &[], &[]));
    let image = r.render(&scene, &view()).unwrap();
    let drawn = mask_of(&image, [255, 0, 255], 8);
    assert!(count(&drawn) > 100, "trajectory not drawn");

    let [eu, ev] = pinhole_px(&entry_eye);
    let [xu, xv] = pinhole_px(&exit_eye);
    let axis = Vector3::new(xu - eu, xv - ev, 0.0);
    let length_px = axis.norm();
    let axis = axis / length_px;
    let along: Vec<f64> = drawn
        .iter()
        .enumerate()
        .filter(|(_, m)| **m)
        .map(|(i, _)| {
            let (x, y) = ((i as u32 % WIDTH) as f64, (i as u32 / WIDTH) as f64);
            (x - eu) * axis.x + (y - ev) * axis.y
        })
        .collect();
    let first = along.iter().copied().fold(f64::INFINITY, f64::min);
    let last = along.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    assert!(
        first.abs() <= ENDPOINT_TOLERANCE_PX,
        "entry off by {first} px"
    );
    assert!(
        (last - length_px).abs() <= ENDPOINT_TOLERANCE_PX,
        "exit off by {} px",
        last - length_px
    );
    // And the tube is centred on the projected axis.
    let [cu, cv] = centroid(&drawn);
    let off_axis = (cu - eu) * -axis.y + (cv - ev) * axis.x;
    assert!(off_axis.abs() <= 0.5, "tube {off_axis} px off its axis");
}

fn silhouette_iou(convention: Convention) -> f64 {
    let path = example("meshes/head_skin.obj");
    let mesh_lps = load_mesh(&path).unwrap().to_lps(convention);
    let (lo, hi) = mesh_lps.bounds_mm().unwrap();
    let centre = Point3::from((lo.coords + hi.coords) / 2.0);
    let hmd_from_image = hmd_from_image_placing(centre, Point3::new(8.0, -5.0, 600.0));

    let mut r = geometry_renderer();
    let mut scene = SceneState::new();
    scene
        .add_model_file("skin", &path, convention, Appearance::unlit(MAGENTA))
        .unwrap();
    scene.apply_update(&update(Some(hmd_from_image), &[], &[]));
    let image = r.render(&scene, &view()).unwrap();

    let eye_from_image = hmd_from_eye().inverse() * hmd_from_image;
    let positions_eye: Vec<Point3<f64>> = mesh_lps
        .positions_mm
        .iter()
        .map(|p| eye_from_image * p)
        .collect();
    let cpu = cpu_silhouette(&positions_eye, &mesh_lps.triangles);
    let gpu = mask(&image);
    assert!(
        count(&cpu) > 5_000,
        "model too small to judge: {} px",
        count(&cpu)
    );
    iou(&gpu, &cpu)
}

#[test]
fn model_silhouette_matches_an_independent_cpu_rasterisation() {
    let iou = silhouette_iou(Convention::Lps);
    eprintln!("LPS silhouette IoU {iou:.4}");
    assert!(iou >= MIN_SILHOUETTE_IOU, "IoU {iou}");
}

#[test]
fn ras_models_are_converted_before_placement() {
    // The same file read as RAS is a different (mirrored) object in LPS; it must still match
    // the CPU projection of the converted points.
    let iou = silhouette_iou(Convention::Ras);
    eprintln!("RAS silhouette IoU {iou:.4}");
    assert!(iou >= MIN_SILHOUETTE_IOU, "IoU {iou}");
}

#[test]
fn stereo_views_show_the_disparity_of_their_baseline() {
    let mut r = geometry_renderer();
    let mut scene = SceneState::new();
    let point_eye = Point3::new(10.0, 5.0, 400.0);
    let hmd_from_image = hmd_from_image_placing(Point3::origin(), point_eye);
    scene
        .add_landmark("l", Point3::origin(), 4.0, Appearance::unlit(MAGENTA))
        .unwrap();
    scene.apply_update(&update(Some(hmd_from_image), &[], &[]));
    let ipd_mm = 64.0;
    let projection = view().projection;
    // The head sits so that the left eye is where `view()` is.
    let hmd_from_head = hmd_from_eye() * Isometry3::translation(ipd_mm / 2.0, 0.0, 0.0);
    let stereo =
        surgnav_render::StereoView::from_head(&hmd_from_head, ipd_mm, projection, projection);
    let [left, right] = r.render_stereo(&scene, &stereo).unwrap();
    let [lu, lv] = centroid(&mask(&left));
    let [ru, rv] = centroid(&mask(&right));
    let expected = FOCAL_PX * ipd_mm / point_eye.z;
    assert!(
        ((lu - ru) - expected).abs() < 0.5,
        "disparity {} px, expected {expected}",
        lu - ru
    );
    assert!((lv - rv).abs() < 0.5);
    let [pu, pv] = pinhole_px(&point_eye);
    assert!((lu - pu).abs() < 0.5 && (lv - pv).abs() < 0.5);
}

#[test]
fn transparent_items_blend_in_depth_order_whatever_their_insertion_order() {
    let render = |reverse: bool| {
        let mut r = geometry_renderer();
        let mut scene = SceneState::new();
        let hmd_from_image = hmd_from_image_placing(Point3::origin(), Point3::new(0.0, 0.0, 500.0));
        let red = Appearance {
            colour: Colour { r: 255, g: 0, b: 0 },
            opacity: 0.5,
            material: Material::Transparent,
            visible: true,
        };
        let blue = Appearance {
            colour: Colour { r: 0, g: 0, b: 255 },
            ..red
        };
        let eye_from_image = hmd_from_eye().inverse() * hmd_from_image;
        let image_at = |z: f64| eye_from_image.inverse() * Point3::new(0.0, 0.0, z);
        let mut add = |name: &str, z: f64, appearance| {
            scene
                .add_landmark(name, image_at(z), 30.0, appearance)
                .unwrap();
        };
        if reverse {
            add("far", 600.0, blue);
            add("near", 450.0, red);
        } else {
            add("near", 450.0, red);
            add("far", 600.0, blue);
        }
        scene.apply_update(&update(Some(hmd_from_image), &[], &[]));
        r.render(&scene, &view()).unwrap()
    };
    let a = render(false);
    let b = render(true);
    let centre = a.get_pixel(160, 120).0;
    assert_eq!(
        centre,
        b.get_pixel(160, 120).0,
        "order of insertion changed the blend"
    );
    // Red in front over blue behind: more red than blue at the centre.
    assert!(centre[0] > centre[2] && centre[2] > 0, "centre {centre:?}");
}

#[test]
fn incision_lines_are_depth_tested_against_the_model() {
    // An opaque plate at 500 mm; one incision line 10 mm in front of it, one 10 mm behind.
    let mut r = geometry_renderer();
    let mut scene = SceneState::new();
    let hmd_from_image = hmd_from_eye(); // image space = eye frame
    let plate = surgnav_config::mesh::TriangleMesh {
        positions_mm: vec![
            Point3::new(-100.0, -100.0, 500.0),
            Point3::new(100.0, -100.0, 500.0),
            Point3::new(100.0, 100.0, 500.0),
            Point3::new(-100.0, 100.0, 500.0),
        ],
        triangles: vec![[0, 1, 2], [0, 2, 3]],
    };
    let grey = Colour {
        r: 128,
        g: 128,
        b: 128,
    };
    scene
        .add_model("plate", &plate, Appearance::unlit(grey))
        .unwrap();
    let front = [
        Point3::new(-40.0, -20.0, 490.0),
        Point3::new(40.0, -20.0, 490.0),
    ];
    let behind = [
        Point3::new(-40.0, 20.0, 510.0),
        Point3::new(40.0, 20.0, 510.0),
    ];
    scene
        .add_incision("front", &front, Appearance::unlit(MAGENTA))
        .unwrap();
    scene
        .add_incision(
            "behind",
            &behind,
            Appearance::unlit(Colour {
                r: 0,
                g: 255,
                b: 255,
            }),
        )
        .unwrap();
    scene.apply_update(&update(Some(hmd_from_image), &[], &[]));
    let image = r.render(&scene, &view()).unwrap();
    let drawn = mask_of(&image, [255, 0, 255], 8);
    assert!(count(&drawn) > 50, "the line in front is drawn");
    let [_, v] = centroid(&drawn);
    assert!(
        (v - pinhole_px(&front[0])[1]).abs() < 0.5,
        "at its projection"
    );
    assert_eq!(
        count(&mask_of(&image, [0, 255, 255], 8)),
        0,
        "the line behind is hidden"
    );
}

#[test]
fn overlay_items_are_drawn_over_the_simulated_world() {
    use surgnav_render::scene::{Anchor, ItemKind};
    let mut r = geometry_renderer();
    let mut scene = SceneState::new();
    let near_plate = surgnav_config::mesh::TriangleMesh {
        positions_mm: vec![
            Point3::new(-100.0, -100.0, 300.0),
            Point3::new(100.0, -100.0, 300.0),
            Point3::new(100.0, 100.0, 300.0),
            Point3::new(-100.0, 100.0, 300.0),
        ],
        triangles: vec![[0, 1, 2], [0, 2, 3]],
    };
    // The world's plate is nearer than the model, yet the model shows: a see-through display
    // draws over reality.
    scene
        .add_mesh(
            "world plate",
            ItemKind::World,
            Anchor::World {
                hmd_from_item: hmd_from_eye(),
            },
            &near_plate,
            Appearance::unlit(Colour {
                r: 128,
                g: 128,
                b: 128,
            }),
        )
        .unwrap();
    scene
        .add_landmark(
            "target",
            Point3::new(0.0, 0.0, 600.0),
            20.0,
            Appearance::unlit(MAGENTA),
        )
        .unwrap();
    scene.apply_update(&update(Some(hmd_from_eye()), &[], &[]));
    let image = r.render(&scene, &view()).unwrap();
    assert_eq!(image.get_pixel(WIDTH / 2, HEIGHT / 2).0, [255, 0, 255, 255]);
    assert_eq!(
        image.get_pixel(40, 20).0,
        [128, 128, 128, 255],
        "the world is drawn"
    );
}

#[test]
fn multisampling_smooths_edges_without_moving_them() {
    let scene_for = || {
        let mut scene = SceneState::new();
        let mesh_lps = load_mesh(&example("meshes/head_skin.obj")).unwrap();
        let (lo, hi) = mesh_lps.bounds_mm().unwrap();
        let centre = Point3::from((lo.coords + hi.coords) / 2.0);
        scene
            .add_model("skin", &mesh_lps, Appearance::unlit(MAGENTA))
            .unwrap();
        scene.apply_update(&update(
            Some(hmd_from_image_placing(centre, Point3::new(0.0, 0.0, 600.0))),
            &[],
            &[],
        ));
        scene
    };
    let scene = scene_for();
    let exact = geometry_renderer().render(&scene, &view()).unwrap();
    let mut r = surgnav_render::HeadlessRenderer::new_multisampled(WIDTH, HEIGHT).unwrap();
    r.renderer_mut().overlay_options = geometry_renderer().renderer_mut().overlay_options;
    let smooth = r.render(&scene, &view()).unwrap();
    let half: Vec<bool> = smooth.pixels().map(|p| p.0[0] >= 128).collect();
    let iou = iou(&half, &mask(&exact));
    assert!(iou >= MIN_SILHOUETTE_IOU, "IoU {iou}");
    let partial = smooth
        .pixels()
        .filter(|p| p.0[0] > 20 && p.0[0] < 235)
        .count();
    assert!(
        partial > 50,
        "only {partial} partially covered edge pixels: not multisampled"
    );
}
