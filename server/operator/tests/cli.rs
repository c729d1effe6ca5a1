//! `surgnav` offline commands run as a lab runs them: files in, results out.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: setup failures fail the test

use std::path::Path;
use std::process::{Command, Output};

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use surgnav_core::geometry::rigid_to_row_major;

/// Exact synthetic poses are recovered to rounding (printed with 17 digits).
const EXACT_MM: f64 = 1e-6;

fn surgnav(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_surgnav"))
        .args(args)
        .output()
        .unwrap()
}

fn json(output: &Output) -> serde_json::Value {
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    serde_json::from_slice(&output.stdout).unwrap()
}

fn vec3(value: &serde_json::Value) -> Vector3<f64> {
    let v: Vec<f64> = serde_json::from_value(value.clone()).unwrap();
    Vector3::new(v[0], v[1], v[2])
}

fn write_csv(path: &Path, poses: &[Isometry3<f64>]) {
    let text: String = poses
        .iter()
        .map(|p| {
            let row: Vec<String> = rigid_to_row_major(p)
                .iter()
                .map(|v| format!("{v:e}"))
                .collect();
            row.join(",") + "\n"
        })
        .collect();
    std::fs::write(path, text).unwrap();
}

const TIP_IN_TOOL_MM: [f64; 3] = [2.0, -5.0, -180.0];
const PIVOT_IN_WORLD_MM: [f64; 3] = [100.0, 50.0, 800.0];

/// The tool pivoting about its tip: tip fixed at the pivot point.
fn pivot_poses() -> Vec<Isometry3<f64>> {
    let tip = Vector3::from(TIP_IN_TOOL_MM);
    (0..60)
        .map(|i| {
            let a = (i as f64 / 60.0 * std::f64::consts::TAU).sin() * 40f64.to_radians();
            let b = (i as f64 / 60.0 * 2.0 * std::f64::consts::TAU).cos() * 35f64.to_radians();
            let rotation = UnitQuaternion::from_euler_angles(a, b, 0.3 * a);
            // world_from_tool * tip = pivot
            let translation = Vector3::from(PIVOT_IN_WORLD_MM) - rotation * tip;
            Isometry3::from_parts(Translation3::from(translation), rotation)
        })
        .collect()
}

/// The tool spinning about its shaft (the line from the tip to the tool origin).
fn spin_poses() -> Vec<Isometry3<f64>> {
    let tip = Vector3::from(TIP_IN_TOOL_MM);
    let shaft = nalgebra::Unit::new_normalize(-tip);
    let start = pivot_poses()[0];
    (0..40)
        .map(|i| {
            let angle = (i as f64 / 40.0) * 300f64.to_radians() - 150f64.to_radians();
            let about_shaft =
                Isometry3::from_parts(Translation3::from(tip), UnitQuaternion::identity())
                    * Isometry3::from_parts(
                        Translation3::identity(),
                        UnitQuaternion::from_axis_angle(&shaft, angle),
                    )
                    * Isometry3::from_parts(Translation3::from(-tip), UnitQuaternion::identity());
            start * about_shaft
        })
        .collect()
}

#[test]
fn pivot_and_spin_recover_the_tip_and_shaft_from_files() {
    let dir = tempfile::tempdir().unwrap();
    let (pivot, spin) = (dir.path().join("pivot.csv"), dir.path().join("spin.csv"));
    write_csv(&pivot, &pivot_poses());
    write_csv(&spin, &spin_poses());
    let report = json(&surgnav(&[
        "calibrate",
        "pivot",
        "--poses",
        pivot.to_str().unwrap(),
        "--spin-poses",
        spin.to_str().unwrap(),
        "--json",
    ]));
    let tip_error = (vec3(&report["tip_offset_in_tool_mm"]) - Vector3::from(TIP_IN_TOOL_MM)).norm();
    let pivot_error =
        (vec3(&report["pivot_in_world_mm"]) - Vector3::from(PIVOT_IN_WORLD_MM)).norm();
    assert!(tip_error < EXACT_MM, "tip error {tip_error} mm");
    assert!(pivot_error < EXACT_MM, "pivot error {pivot_error} mm");
    let shaft = vec3(&report["spin"]["shaft_direction_in_tool"]);
    let expected = -Vector3::from(TIP_IN_TOOL_MM).normalize();
    assert!(shaft.angle(&expected).to_degrees() < 1e-6, "shaft {shaft}");
}

#[test]
fn pivot_without_rotation_is_refused_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("still.csv");
    let still = Isometry3::translation(1.0, 2.0, 3.0);
    write_csv(&path, &vec![still; 50]);
    let output = surgnav(&["calibrate", "pivot", "--poses", path.to_str().unwrap()]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("pivot calibration refused"), "{stderr}");
    assert!(stderr.contains("rotation"), "{stderr}");
}

fn model_points() -> Vec<(String, Point3<f64>)> {
    [
        [0.0, -95.0, 10.0],
        [0.0, 90.0, 20.0],
        [70.0, 0.0, 15.0],
        [-70.0, 0.0, 15.0],
        [0.0, 0.0, 95.0],
        [40.0, -60.0, 60.0],
        [-40.0, 60.0, 55.0],
    ]
    .iter()
    .enumerate()
    .map(|(i, p)| (format!("divot_{i}"), Point3::from(*p)))
    .collect()
}

fn write_points_csv(path: &Path, points: &[(String, Point3<f64>)]) {
    let mut text = String::from("name,x_mm,y_mm,z_mm\n");
    for (name, p) in points {
        text += &format!("{name},{:e},{:e},{:e}\n", p.x, p.y, p.z);
    }
    std::fs::write(path, text).unwrap();
}

#[test]
fn register_recovers_a_rigid_transform_from_csv_and_slicer_files() {
    let dir = tempfile::tempdir().unwrap();
    let reference_from_image = Isometry3::new(
        Vector3::new(-20.0, 300.0, 45.0),
        Vector3::new(0.4, -0.2, 1.1),
    );
    let model = model_points();
    let patient: Vec<_> = model
        .iter()
        .map(|(n, p)| (n.clone(), reference_from_image * p))
        .collect();
    let model_path = dir.path().join("model.csv");
    write_points_csv(&model_path, &model);
    // Patient points as a 3D Slicer markups file, written in LPS.
    let control_points: Vec<_> = patient
        .iter()
        .map(|(n, p)| serde_json::json!({"label": n, "position": [p.x, p.y, p.z]}))
        .collect();
    let markups = serde_json::json!({"markups": [{"coordinateSystem": "LPS", "controlPoints": control_points}]});
    let patient_path = dir.path().join("patient.mrk.json");
    std::fs::write(
        &patient_path,
        serde_json::to_string_pretty(&markups).unwrap(),
    )
    .unwrap();
    let targets_path = dir.path().join("targets.csv");
    write_points_csv(
        &targets_path,
        &[("ventricle".into(), Point3::new(20.0, 10.0, 40.0))],
    );

    let report = json(&surgnav(&[
        "register",
        "--model",
        model_path.to_str().unwrap(),
        "--patient",
        patient_path.to_str().unwrap(),
        "--targets",
        targets_path.to_str().unwrap(),
        "--json",
    ]));
    assert!(report["fre_mm"].as_f64().unwrap() < EXACT_MM);
    let matrix: Vec<f64> = serde_json::from_value(report["reference_from_image"].clone()).unwrap();
    let expected = rigid_to_row_major(&reference_from_image);
    let worst = matrix
        .iter()
        .zip(expected)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(worst < EXACT_MM, "matrix differs by {worst}");
    assert_eq!(report["points"].as_array().unwrap().len(), model.len());
    assert_eq!(report["targets"][0]["name"], "ventricle");
}

#[test]
fn register_names_model_points_missing_on_the_patient() {
    let dir = tempfile::tempdir().unwrap();
    let model = model_points();
    let (model_path, patient_path) = (dir.path().join("model.csv"), dir.path().join("patient.csv"));
    write_points_csv(&model_path, &model);
    write_points_csv(&patient_path, &model[..5]);
    let output = surgnav(&[
        "register",
        "--model",
        model_path.to_str().unwrap(),
        "--patient",
        patient_path.to_str().unwrap(),
    ]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("divot_5, divot_6"), "{stderr}");
}

#[test]
fn register_prints_a_readable_table() {
    let dir = tempfile::tempdir().unwrap();
    let model = model_points();
    let (model_path, patient_path) = (dir.path().join("model.csv"), dir.path().join("patient.csv"));
    write_points_csv(&model_path, &model);
    let shifted: Vec<_> = model
        .iter()
        .map(|(n, p)| (n.clone(), p + Vector3::new(5.0, 0.0, 0.0)))
        .collect();
    write_points_csv(&patient_path, &shifted);
    let output = surgnav(&[
        "register",
        "--model",
        model_path.to_str().unwrap(),
        "--patient",
        patient_path.to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    assert!(stdout.contains("FRE (RMS)"), "{stdout}");
    assert!(stdout.contains("divot_6"), "{stdout}");
}

/// A lab's 12-frame pose file with tracker noise (± `noise_mm` on every translation).
fn noisy_short_pivot(noise_mm: f64) -> Vec<Isometry3<f64>> {
    pivot_poses()
        .into_iter()
        .step_by(5)
        .enumerate()
        .map(|(i, p)| {
            let n = ((i as f64) * 2.1).sin() * noise_mm;
            Isometry3::from_parts(
                Translation3::from(p.translation.vector + Vector3::new(n, -n, 0.5 * n)),
                p.rotation,
            )
        })
        .collect()
}

#[test]
fn pivot_below_the_live_sample_gate_is_refused_unless_overridden_and_then_warned() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("lab.csv");
    let poses = noisy_short_pivot(0.0);
    assert_eq!(poses.len(), 12);
    write_csv(&path, &poses);
    let refused = surgnav(&["calibrate", "pivot", "--poses", path.to_str().unwrap()]);
    assert!(!refused.status.success());
    assert!(
        String::from_utf8_lossy(&refused.stderr).contains("20 required"),
        "{}",
        String::from_utf8_lossy(&refused.stderr)
    );

    let text = surgnav(&[
        "calibrate",
        "pivot",
        "--poses",
        path.to_str().unwrap(),
        "--min-samples",
        "10",
    ]);
    assert!(
        text.status.success(),
        "{}",
        String::from_utf8_lossy(&text.stderr)
    );
    let stdout = String::from_utf8_lossy(&text.stdout);
    assert!(
        stdout.starts_with("!!! WARNING: live gates overridden"),
        "{stdout}"
    );
    assert!(stdout.contains("--min-samples 10 (live 20)"), "{stdout}");

    let output = surgnav(&[
        "calibrate",
        "pivot",
        "--poses",
        path.to_str().unwrap(),
        "--min-samples",
        "10",
        "--json",
    ]);
    let report = json(&output);
    assert_eq!(report["overridden_gates"][0], "--min-samples 10 (live 20)");
    assert!(String::from_utf8_lossy(&output.stderr).contains("WARNING"));
    let tip_error = (vec3(&report["tip_offset_in_tool_mm"]) - Vector3::from(TIP_IN_TOOL_MM)).norm();
    assert!(tip_error < EXACT_MM, "tip error {tip_error} mm");
}

#[test]
fn a_noisy_tracker_passes_with_a_residual_override_and_nonsense_overrides_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("em.csv");
    let mut poses = noisy_short_pivot(2.5);
    poses.extend(noisy_short_pivot(-2.5));
    write_csv(&path, &poses);
    let p = path.to_str().unwrap();
    let refused = surgnav(&["calibrate", "pivot", "--poses", p, "--min-samples", "10"]);
    assert!(!refused.status.success());
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(stderr.contains("pivot calibration refused"), "{stderr}");
    let report = json(&surgnav(&[
        "calibrate",
        "pivot",
        "--poses",
        p,
        "--min-samples",
        "10",
        "--max-residual-mm",
        "5",
        "--max-rejected-fraction",
        "0.5",
        "--json",
    ]));
    assert!(report["rms_residual_mm"].as_f64().unwrap() > 1.0);
    assert_eq!(report["overridden_gates"].as_array().unwrap().len(), 3);
    for bad in [
        ["--min-samples", "2"],
        ["--max-residual-mm", "-1"],
        ["--max-rejected-fraction", "1.5"],
    ] {
        let output = surgnav(&["calibrate", "pivot", "--poses", p, bad[0], bad[1]]);
        assert!(!output.status.success(), "{bad:?}");
        assert!(
            String::from_utf8_lossy(&output.stderr).contains(bad[0]),
            "{bad:?}: {}",
            String::from_utf8_lossy(&output.stderr)
        );
    }
}

/// The head phantom's skin (an ellipsoid, 75 × 95 × 110 mm) as an STL, and `count` points on
/// its upper, facing part mapped by `reference_from_image`.
fn write_skin_and_trace(
    dir: &Path,
    reference_from_image: &Isometry3<f64>,
    count: usize,
) -> (std::path::PathBuf, std::path::PathBuf) {
    let (a, b, c) = (75.0, 95.0, 110.0);
    let (segments, rings) = (96u32, 48u32);
    let point = |i: u32, j: u32| {
        let theta = std::f64::consts::PI * j as f64 / rings as f64;
        let phi = std::f64::consts::TAU * i as f64 / segments as f64;
        Point3::new(
            a * theta.sin() * phi.cos(),
            b * theta.sin() * phi.sin(),
            c * theta.cos(),
        )
    };
    let mut positions = Vec::new();
    for j in 0..=rings {
        for i in 0..segments {
            positions.push(point(i, j));
        }
    }
    let index = |i: u32, j: u32| j * segments + (i % segments);
    let mut triangles = Vec::new();
    for j in 0..rings {
        for i in 0..segments {
            triangles.push([index(i, j), index(i, j + 1), index(i + 1, j + 1)]);
            triangles.push([index(i, j), index(i + 1, j + 1), index(i + 1, j)]);
        }
    }
    let mesh = surgnav_config::mesh::TriangleMesh {
        positions_mm: positions,
        triangles,
    };
    let stl = dir.join("skin.stl");
    surgnav_config::mesh::save_mesh(&stl, &mesh).unwrap();
    // Traced points: over the front and top (θ < 100°, φ in the front half), exact on the
    // ellipsoid (between the mesh's vertices, so the faceting shows).
    let mut text = String::from("x_mm,y_mm,z_mm\n");
    for k in 0..count {
        let theta = (10.0 + 90.0 * ((k * 37) % count) as f64 / count as f64).to_radians();
        let phi = (-170.0 + 160.0 * ((k * 61) % count) as f64 / count as f64).to_radians();
        let p = Point3::new(
            a * theta.sin() * phi.cos(),
            b * theta.sin() * phi.sin(),
            c * theta.cos(),
        );
        let q = reference_from_image * p;
        text.push_str(&format!("{},{},{}\n", q.x, q.y, q.z));
    }
    let traced = dir.join("traced.csv");
    std::fs::write(&traced, text).unwrap();
    (stl, traced)
}

#[test]
fn register_surface_refines_a_start_from_a_file_and_reports_its_conditioning() {
    let dir = tempfile::tempdir().unwrap();
    let truth = Isometry3::from_parts(
        Translation3::new(30.0, -20.0, 400.0),
        UnitQuaternion::from_euler_angles(0.4, -0.2, 1.0),
    );
    let (stl, traced) = write_skin_and_trace(dir.path(), &truth, 300);
    let start = Isometry3::from_parts(
        Translation3::new(2.0, -1.5, 1.0),
        UnitQuaternion::from_euler_angles(0.02, 0.01, -0.015),
    ) * truth;
    let initial = dir.path().join("reg.json");
    let matrix: Vec<String> = rigid_to_row_major(&start)
        .iter()
        .map(|v| format!("{v:e}"))
        .collect();
    std::fs::write(
        &initial,
        format!("{{\"reference_from_image\": [{}]}}", matrix.join(",")),
    )
    .unwrap();
    let report = json(&surgnav(&[
        "register",
        "--surface",
        traced.to_str().unwrap(),
        "--mesh",
        stl.to_str().unwrap(),
        "--initial",
        initial.to_str().unwrap(),
        "--json",
    ]));
    let m: Vec<f64> = serde_json::from_value(report["reference_from_image"].clone()).unwrap();
    let estimate = surgnav_core::geometry::rigid_from_row_major(&m).unwrap();
    // The mesh's faceting (96 × 48 on a 75–110 mm ellipsoid: chords ≤ 0.3 mm off the true
    // surface) bounds how exactly exact points are matched.
    let error =
        (estimate * Point3::new(0.0, 0.0, 30.0) - truth * Point3::new(0.0, 0.0, 30.0)).norm();
    assert!(error < 0.3, "error {error} mm: {report}");
    assert_eq!(report["start"], "file");
    assert_eq!(report["traced_points"], 300);
    assert!(report["used_fraction"].as_f64().unwrap() > 0.95, "{report}");
    assert!(
        report["rms_distance_mm"].as_f64().unwrap() < 0.3,
        "{report}"
    );
    assert!(report["weak_motion_mm"].as_f64().unwrap() < 1.0, "{report}");
}

#[test]
fn register_surface_needs_a_start_and_names_a_bad_trace_line() {
    let dir = tempfile::tempdir().unwrap();
    let (stl, traced) = write_skin_and_trace(dir.path(), &Isometry3::identity(), 50);
    let output = surgnav(&[
        "register",
        "--surface",
        traced.to_str().unwrap(),
        "--mesh",
        stl.to_str().unwrap(),
    ]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("needs a start"), "{stderr}");

    let bad = dir.path().join("bad.csv");
    std::fs::write(&bad, "x,y,z\n1,2,3\n4,oops,6\n").unwrap();
    let output = surgnav(&[
        "register",
        "--surface",
        bad.to_str().unwrap(),
        "--mesh",
        stl.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("bad.csv:3: not a list of numbers"),
        "{stderr}"
    );
}
