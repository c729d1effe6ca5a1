//! The whole tracking pipeline end to end, through the binaries a lab uses:
//! `surgnav-server sim` writes a synthetic sequence, `surgnav-server track`
//! tracks it, and every body's pose is checked against the ground truth.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: setup failures fail the test

use std::path::Path;
use std::process::Command;

use nalgebra::{Matrix4, Point3};

/// Error bounds for a single 50 mm marker at 0.5 m in a small 760x428 frame
/// with sensor noise (σ = 2 grey levels): the marker is ~60 px wide, so depth
/// is only known to ~Z·σ/size ≈ 500 mm · 0.1 px / 60 px ≈ 0.8 mm and its
/// tilt to a similar fraction of a degree (measured here: ≤ 0.7 mm, ≤ 0.9°;
/// the 80 mm reference ≤ 0.2 mm, ≤ 0.1°). A wrong frame, pose or corner
/// order gives errors of centimetres or tens of degrees.
const MAX_POSITION_ERROR_MM: f64 = 1.5;
const MAX_ROTATION_ERROR_DEG: f64 = 1.5;

fn server(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_surgnav-server"))
        .args(args)
        .output()
        .unwrap()
}

fn matrix(value: &serde_json::Value) -> Matrix4<f64> {
    let rows: Vec<Vec<f64>> = serde_json::from_value(value.clone()).unwrap();
    Matrix4::from_fn(|r, c| rows[r][c])
}

fn lines(path: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn tracked_poses_match_the_simulated_ground_truth() {
    let dir = tempfile::tempdir().unwrap();
    let sequence = dir.path().join("sequence");
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/examples/minimal.toml");
    let config = config.to_str().unwrap();
    let sim = server(&[
        "sim",
        "head-motion",
        "--config",
        config,
        "--out",
        sequence.to_str().unwrap(),
        "--frames",
        "4",
        "--camera",
        "hl2-760x428",
        "--supersample",
        "2",
        "--noise-sigma",
        "2",
    ]);
    assert!(
        sim.status.success(),
        "{}",
        String::from_utf8_lossy(&sim.stderr)
    );

    let poses = dir.path().join("poses.jsonl");
    let track = server(&[
        "track",
        "--config",
        config,
        "--frames",
        sequence.to_str().unwrap(),
        "--out",
        poses.to_str().unwrap(),
    ]);
    assert!(
        track.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&track.stdout),
        String::from_utf8_lossy(&track.stderr)
    );

    let truth = lines(&sequence.join("ground_truth.jsonl"));
    let tracked = lines(&poses);
    assert_eq!(
        tracked.len(),
        truth.len() * 2,
        "one line per frame and body (pointer, reference)"
    );
    for line in &tracked {
        let frame = line["frame"].as_u64().unwrap() as usize;
        let body = line["body"].as_str().unwrap();
        assert_eq!(line["state"], "tracked", "frame {frame}, {body}");
        let expected = truth[frame]["bodies"]
            .as_array()
            .unwrap()
            .iter()
            .find(|b| b["name"] == body)
            .unwrap_or_else(|| panic!("no truth for {body}"));
        let estimate = matrix(&line["hmd_from_body"]);
        let reference = matrix(&expected["hmd_from_body"]);
        let position_error_mm = (estimate.transform_point(&Point3::origin())
            - reference.transform_point(&Point3::origin()))
        .norm();
        let relative =
            estimate.fixed_view::<3, 3>(0, 0).transpose() * reference.fixed_view::<3, 3>(0, 0);
        let rotation_error_deg = ((relative.trace() - 1.0) / 2.0)
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees();
        assert!(
            position_error_mm < MAX_POSITION_ERROR_MM,
            "frame {frame} {body}: {position_error_mm} mm"
        );
        assert!(
            rotation_error_deg < MAX_ROTATION_ERROR_DEG,
            "frame {frame} {body}: {rotation_error_deg}°"
        );
        assert_eq!(line["markers"].as_array().unwrap().len(), 1);
    }
}

#[test]
fn a_missing_sequence_is_refused_with_the_file() {
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/examples/minimal.toml");
    let dir = tempfile::tempdir().unwrap();
    let output = server(&[
        "track",
        "--config",
        config.to_str().unwrap(),
        "--frames",
        "/nonexistent/seq",
        "--out",
        dir.path().join("p.jsonl").to_str().unwrap(),
    ]);
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("/nonexistent/seq/frames.jsonl"));
}
