//! `surgnav calibrate camera` on real photographs (tests/data/real-photos): the report, the
//! calibration file the headset reads, and what is refused.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde::Deserialize;
use surgnav_sequence::records::{DistortionRecord, IntrinsicsRecord, intrinsics_from_records};

/// The published calibration of these photos (left_intrinsics.yml): fx = fy.
const PUBLISHED_F_PX: f64 = 535.915_733_961_632;
/// The target: within 0.5 %.
const FOCAL_TOLERANCE: f64 = 0.005;

fn photos(folder: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/data/real-photos")
        .join(folder)
}

fn surgnav(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_surgnav"))
        .args(args)
        .output()
        .unwrap()
}

/// The calibration file as `surgnav-hmd --intrinsics` reads it (its `CalibrationFile`:
/// exactly these two fields).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct HeadsetCalibrationFile {
    intrinsics: IntrinsicsRecord,
    distortion: DistortionRecord,
}

fn copy_images(from: &Path, to: &Path, count: usize) {
    let mut names: Vec<PathBuf> = std::fs::read_dir(from)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "jpg"))
        .collect();
    names.sort();
    for p in names.iter().take(count) {
        std::fs::copy(p, to.join(p.file_name().unwrap())).unwrap();
    }
}

#[test]
fn chessboard_photos_give_the_published_intrinsics_and_a_file_the_headset_reads() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("webcam.json");
    let images = photos("opencv-chessboard-left");
    let run = surgnav(&[
        "calibrate",
        "camera",
        "--images",
        images.to_str().unwrap(),
        "--board",
        "chessboard:9x6:25",
        "--fix-aspect-ratio",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    let fx = report["intrinsics"]["fx_px"].as_f64().unwrap();
    assert!(
        (fx - PUBLISHED_F_PX).abs() / PUBLISHED_F_PX <= FOCAL_TOLERANCE,
        "{fx}"
    );
    assert_eq!(report["views"].as_array().unwrap().len(), 13);
    assert_eq!(report["refused"].as_array().unwrap().len(), 0);
    let rms = report["rms_px"].as_f64().unwrap();
    assert!((0.35..=0.45).contains(&rms), "{rms}");
    assert!(
        report["views"][0]["camera_from_board_translation_mm"][2]
            .as_f64()
            .unwrap()
            > 300.0
    );
    let file: HeadsetCalibrationFile =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let k = intrinsics_from_records(&file.intrinsics, &file.distortion).unwrap();
    assert_eq!((k.width_px(), k.height_px()), (640, 480));
    assert_eq!(k.focal_px()[0], fx);
    assert!(
        matches!(file.distortion, DistortionRecord::RadialTangential { ref coefficients } if coefficients.len() == 5)
    );
}

#[test]
fn the_text_report_shows_per_view_errors_coverage_and_the_outlier_view() {
    let run = surgnav(&[
        "calibrate",
        "camera",
        "--images",
        photos("opencv-chessboard-left").to_str().unwrap(),
        "--board",
        "chessboard:9x6:25",
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let text = String::from_utf8(run.stdout).unwrap();
    assert!(text.contains("13 images used, 0 refused"), "{text}");
    assert!(text.contains("left14.jpg"), "{text}");
    assert!(text.contains("coverage:"), "{text}");
    assert!(text.contains("WARNING: view left02.jpg"), "{text}");
}

#[test]
fn an_existing_calibration_file_is_kept_without_force() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("webcam.json");
    std::fs::write(&out, "precious").unwrap();
    let args = |force: bool| {
        let mut a = vec![
            "calibrate",
            "camera",
            "--images",
            "",
            "--board",
            "charuco:5x7:40:20:DICT_6X6_250",
            "--out",
            out.to_str().unwrap(),
        ];
        if force {
            a.push("--force");
        }
        a.iter().map(|s| s.to_string()).collect::<Vec<_>>()
    };
    let images = photos("opencv-charuco-calib");
    let mut a = args(false);
    a[3] = images.to_str().unwrap().to_owned();
    let run = surgnav(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(!run.status.success());
    assert!(String::from_utf8_lossy(&run.stderr).contains("--force"));
    assert_eq!(std::fs::read_to_string(&out).unwrap(), "precious");
    let mut a = args(true);
    a[3] = images.to_str().unwrap().to_owned();
    let run = surgnav(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let file: HeadsetCalibrationFile =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert!((445.0..=470.0).contains(&file.intrinsics.fx_px));
}

#[test]
fn a_refused_calibration_names_the_unusable_images_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let images = dir.path().join("images");
    std::fs::create_dir(&images).unwrap();
    copy_images(&photos("opencv-chessboard-left"), &images, 3);
    std::fs::write(images.join("broken.jpg"), b"not a jpeg").unwrap();
    let out = dir.path().join("webcam.json");
    let run = surgnav(&[
        "calibrate",
        "camera",
        "--images",
        images.to_str().unwrap(),
        "--board",
        "chessboard:9x6:25",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!run.status.success());
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(stderr.contains("3 views collected, 4 required"), "{stderr}");
    assert!(
        stderr.contains("broken.jpg: OpenCV failed decoding the image"),
        "{stderr}"
    );
    assert!(!out.exists());
    let run = surgnav(&[
        "calibrate",
        "camera",
        "--images",
        images.to_str().unwrap(),
        "--board",
        "chessboard:9x6",
    ]);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        !run.status.success() && stderr.contains("board \"chessboard:9x6\""),
        "{stderr}"
    );
}
