#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

//! `surgnav-hmd` refuses a camera it cannot open, or a display it cannot show, with a message
//! naming it, before it connects.

use std::process::Command;

const FINGERPRINT: &str = "0000000000000000000000000000000000000000000000000000000000000000";

fn hmd(args: &[&str]) -> (bool, String) {
    let output = Command::new(env!("CARGO_BIN_EXE_surgnav-hmd"))
        .args([
            "--server",
            "127.0.0.1:9",
            "--fingerprint",
            FINGERPRINT,
            "--token-file",
            "/nonexistent/token",
            "--device-id",
            "hl2-test",
        ])
        .args(args)
        .output()
        .unwrap();
    (
        output.status.success(),
        String::from_utf8_lossy(&output.stderr).into_owned(),
    )
}

#[cfg(target_os = "linux")]
#[test]
fn a_missing_webcam_is_named() {
    let (ok, stderr) = hmd(&["--webcam", "/dev/video-surgnav-none", "--hfov-deg", "60"]);
    assert!(!ok);
    assert!(stderr.contains("/dev/video-surgnav-none"), "{stderr}");
}

#[cfg(target_os = "linux")]
#[test]
fn a_webcam_without_intrinsics_is_refused_with_what_to_give() {
    let (ok, stderr) = hmd(&["--webcam", "/dev/video-surgnav-none"]);
    assert!(!ok);
    assert!(
        stderr.contains("--intrinsics") && stderr.contains("--hfov-deg"),
        "{stderr}"
    );
}

#[test]
fn a_headset_without_a_device_id_is_refused_naming_it() {
    let output = Command::new(env!("CARGO_BIN_EXE_surgnav-hmd"))
        .args([
            "--server",
            "127.0.0.1:9",
            "--fingerprint",
            FINGERPRINT,
            "--token-file",
            "/nonexistent/token",
            "--replay",
            "/nonexistent/sequence",
        ])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("--device-id"), "{stderr}");
}

#[test]
fn no_camera_is_refused_with_the_choices() {
    let (ok, stderr) = hmd(&[]);
    assert!(!ok);
    assert!(
        stderr.contains("--replay") && stderr.contains("--webcam"),
        "{stderr}"
    );
}

#[test]
fn openxr_without_the_feature_or_a_runtime_is_refused_before_anything_opens() {
    // The replay does not exist: the refusal must come first, naming OpenXR.
    let (ok, stderr) = hmd(&["--display", "openxr", "--replay", "/nonexistent/sequence"]);
    assert!(!ok);
    assert!(
        stderr.contains("built without OpenXR") || stderr.contains("no OpenXR runtime found"),
        "{stderr}"
    );
    assert!(!stderr.contains("/nonexistent/sequence"), "{stderr}");
}
