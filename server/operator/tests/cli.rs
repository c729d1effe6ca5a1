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
