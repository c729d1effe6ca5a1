#![allow(clippy::unwrap_used, clippy::expect_used)] // tests
//! The example configurations load, and their geometry is sensible for the phantoms: landmarks
//! and entry points on the skin mesh, trajectory targets in the ventricles, incision lines on
//! the torso.

use std::path::{Path, PathBuf};

use nalgebra::Point3;
use surgnav_config::mesh::TriangleMesh;
use surgnav_config::{Application, BodyKind, Convention, Shaft, Tip, TipCalibration, load};

/// Coordinates in the examples are rounded to 0.1 mm and the meshes are tessellations of the
/// analytic surfaces (sagitta below 0.5 mm): 1.5 mm covers both.
const ON_SURFACE_TOLERANCE_MM: f64 = 1.5;

fn example(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("examples")
        .join(name)
}

fn load_example(name: &str) -> Application {
    load(&example(name)).unwrap_or_else(|e| panic!("{name}:\n{e}"))
}

/// Closest point on triangle `abc` to `p` (Ericson, Real-Time Collision Detection, 5.1.5).
fn closest_on_triangle(
    p: Point3<f64>,
    a: Point3<f64>,
    b: Point3<f64>,
    c: Point3<f64>,
) -> Point3<f64> {
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(&ap), ac.dot(&ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return a;
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(&bp), ac.dot(&bp));
    if d3 >= 0.0 && d4 <= d3 {
        return b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return a + ab * (d1 / (d1 - d3));
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(&cp), ac.dot(&cp));
    if d6 >= 0.0 && d5 <= d6 {
        return c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return a + ac * (d2 / (d2 - d6));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        return b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6)));
    }
    let denominator = 1.0 / (va + vb + vc);
    a + ab * (vb * denominator) + ac * (vc * denominator)
}

fn distance_to_mesh(mesh: &TriangleMesh, p: Point3<f64>) -> f64 {
    let v = |i: u32| mesh.positions_mm[i as usize];
    mesh.triangles
        .iter()
        .map(|&[a, b, c]| (closest_on_triangle(p, v(a), v(b), v(c)) - p).norm())
        .fold(f64::INFINITY, f64::min)
}

fn model<'a>(app: &'a Application, name: &str) -> &'a TriangleMesh {
    &app.models.iter().find(|m| m.name == name).unwrap().mesh
}

#[test]
fn every_example_loads() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples");
    let mut count = 0;
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            load(&path).unwrap_or_else(|e| panic!("{}:\n{e}", path.display()));
            count += 1;
        }
    }
    assert_eq!(count, 3);
}

#[test]
fn examples_use_every_mesh_format() {
    let formats: Vec<String> = [
        "minimal.toml",
        "ventricular_catheter.toml",
        "rib_fracture.toml",
    ]
    .iter()
    .flat_map(|name| load_example(name).models)
    .map(|m| m.file.extension().unwrap().to_string_lossy().into_owned())
    .collect();
    for format in ["obj", "stl", "ply"] {
        assert!(formats.iter().any(|f| f == format), "{formats:?}");
    }
    for name in ["head_skin.obj", "ventricles.ply", "torso.stl", "cube.stl"] {
        let size = std::fs::metadata(example("meshes").join(name))
            .unwrap()
            .len();
        assert!(size < 1_000_000, "{name}: {size} bytes");
    }
}

#[test]
fn relative_paths_are_resolved_against_the_file() {
    let app = load_example("minimal.toml");
    assert_eq!(app.models[0].file, example("meshes/cube.stl"));
    assert_eq!(app.models[0].mesh.triangles.len(), 12);
}

#[test]
fn head_divots_lie_on_the_skin_and_six_register() {
    let app = load_example("ventricular_catheter.toml");
    assert_eq!(app.landmarks.len(), 10);
    assert_eq!(app.registration_landmarks().count(), 6);
    let skin = model(&app, "skin");
    for landmark in &app.landmarks {
        let d = distance_to_mesh(skin, landmark.position_mm);
        assert!(
            d < ON_SURFACE_TOLERANCE_MM,
            "{} is {d:.2} mm from the skin",
            landmark.name
        );
    }
    // The file is RAS; in LPS the nasion is anterior (-y) and the left tragus at +x.
    let nasion = app.landmark("nasion").unwrap();
    assert!(nasion.position_mm.y < -90.0);
    let tragus = app.landmark("tragus_left").unwrap();
    assert!(tragus.position_mm.x > 70.0);
}

#[test]
fn head_trajectories_enter_at_the_skin_and_end_in_the_ventricles() {
    let app = load_example("ventricular_catheter.toml");
    assert_eq!(app.trajectories.len(), 10);
    let skin = model(&app, "skin");
    let (lo, hi) = model(&app, "ventricles").bounds_mm().unwrap();
    let nasion = app
        .landmarks
        .iter()
        .find(|l| l.name == "nasion")
        .unwrap()
        .position_mm;
    for t in &app.trajectories {
        let d = distance_to_mesh(skin, t.entry_mm);
        assert!(
            d < ON_SURFACE_TOLERANCE_MM,
            "{} entry is {d:.2} mm from the skin",
            t.name
        );
        let e = t.exit_mm;
        assert!(
            e >= lo && e <= hi,
            "{} exit {e} outside the ventricles' bounds",
            t.name
        );
        assert!(e.x < 0.0, "{}: the right ventricle is at -x in LPS", t.name);
        assert!(
            (40.0..90.0).contains(&t.length_mm()),
            "{}: {} mm",
            t.name,
            t.length_mm()
        );
        if t.name.starts_with("kocher") {
            // About 3 cm right of the midline, well behind the nasion.
            assert!((t.entry_mm.x + 30.0).abs() < 1.0);
            assert!(t.entry_mm.y - nasion.y > 50.0);
        }
    }
    assert_eq!(
        app.trajectories
            .iter()
            .filter(|t| t.name.starts_with("kocher"))
            .count(),
        5
    );
    assert_eq!(
        app.trajectories
            .iter()
            .filter(|t| t.name.starts_with("keen"))
            .count(),
        5
    );
}

#[test]
fn head_example_describes_calibration_hardware() {
    let app = load_example("ventricular_catheter.toml");
    let Some(BodyKind::Calibrator { holes }) = app.body("calibrator").map(|b| &b.kind) else {
        panic!("no calibrator");
    };
    assert_eq!(holes.len(), 3);
    assert!(matches!(
        app.body("table_reference").map(|b| &b.kind),
        Some(BodyKind::StaticReference {
            body_from_divot: Some(_),
            cylinder: Some(_)
        })
    ));
    let edges: Vec<f64> = app.markers.iter().map(|m| m.edge_mm).collect();
    for edge in [50.0, 80.0, 120.0] {
        assert!(edges.contains(&edge));
    }
    let pointer = app.tool("pointer_50").unwrap();
    assert!(matches!(pointer.tip, Tip::Design { .. }));
    assert!(matches!(pointer.shaft, Shaft::Design { .. }));
    let catheter = app.tool("catheter").unwrap();
    assert_eq!(
        catheter.tip,
        Tip::Calibrate(TipCalibration::Calibrator {
            calibrator: "calibrator".to_owned()
        })
    );
}

#[test]
fn lookups_find_each_named_item_and_the_bodies_of_each_role() {
    let app = load_example("ventricular_catheter.toml");
    for tool in &app.tools {
        assert!(app.tool(&tool.name).is_some_and(|t| std::ptr::eq(t, tool)));
        assert_eq!(
            app.tool_on_body(&tool.body).map(|t| &t.body),
            Some(&tool.body)
        );
    }
    for landmark in &app.landmarks {
        assert!(
            app.landmark(&landmark.name)
                .is_some_and(|l| std::ptr::eq(l, landmark))
        );
    }
    for trajectory in &app.trajectories {
        assert!(
            app.trajectory(&trajectory.name)
                .is_some_and(|t| std::ptr::eq(t, trajectory))
        );
    }
    assert!(app.tool("no_such_tool").is_none());
    assert!(app.landmark("no_such_landmark").is_none());
    assert!(app.trajectory("no_such_trajectory").is_none());
    let reference = app.patient_reference().unwrap();
    assert!(matches!(reference.kind, BodyKind::PatientReference));
    let (calibrator, holes) = app.calibrator().unwrap();
    assert!(matches!(calibrator.kind, BodyKind::Calibrator { .. }));
    assert!(!holes.is_empty());
    assert!(app.reference_cylinder().is_some());
    // The rib application has neither a calibrator nor a cylinder.
    let ribs = load_example("rib_fracture.toml");
    assert!(ribs.calibrator().is_none());
    assert!(ribs.reference_cylinder().is_none());
}

#[test]
fn torso_fiducials_and_incisions_lie_on_the_skin() {
    let app = load_example("rib_fracture.toml");
    assert_eq!(app.coordinates, Convention::Ras);
    assert_eq!(app.landmarks.len(), 12);
    assert_eq!(app.registration_landmarks().count(), 8);
    assert_eq!(app.incisions.len(), 8);
    let torso = model(&app, "torso");
    let points = app
        .landmarks
        .iter()
        .map(|l| (l.name.as_str(), l.position_mm))
        .chain(
            app.incisions
                .iter()
                .flat_map(|i| i.points_mm.iter().map(|p| (i.name.as_str(), *p))),
        );
    for (name, p) in points {
        let d = distance_to_mesh(torso, p);
        assert!(
            d < ON_SURFACE_TOLERANCE_MM,
            "{name} is {d:.2} mm from the skin"
        );
        // Fiducials and incisions are on the front half: anterior is -y in LPS.
        assert!(p.y < 0.0, "{name}: {p}");
    }
    assert!(matches!(
        app.tools[0].tip,
        Tip::Calibrate(TipCalibration::MarkerToMarker { .. })
    ));
}

#[test]
fn summary_names_what_the_file_describes() {
    let summary = load_example("ventricular_catheter.toml").summary();
    for expected in [
        "Ventricular catheter placement",
        "markers: 7",
        "head_reference (patient_reference)",
        "tip by calibrator `calibrator`",
        "vertices",
        "landmarks: 10 (6 register",
        "trajectories: 10",
        "kocher_standard",
        "capture: pivot 20 s",
    ] {
        assert!(
            summary.contains(expected),
            "missing `{expected}` in:\n{summary}"
        );
    }
}
