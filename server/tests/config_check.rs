//! `surgnav-server config check`, run as the operator runs it: every example
//! passes with a summary; each kind of mistake fails with FILE:LINE:COL and
//! the reason.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: setup failures fail the test

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn examples() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/examples")
}

fn config_check(file: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_surgnav-server"))
        .args(["config", "check"])
        .arg(file)
        .output()
        .unwrap()
}

#[test]
fn accepts_every_example_and_summarises_it() {
    for (file, expected) in [
        ("minimal.toml", "Minimal"),
        ("ventricular_catheter.toml", "trajectories: 10"),
        ("rib_fracture.toml", "incision lines: 8"),
    ] {
        let output = config_check(&examples().join(file));
        let stdout = String::from_utf8_lossy(&output.stdout);
        assert!(
            output.status.success(),
            "{file}: {}",
            String::from_utf8_lossy(&output.stderr)
        );
        assert!(
            stdout.contains(expected),
            "{file} summary lacks {expected:?}:\n{stdout}"
        );
    }
}

/// Writes the minimal example with `edit` applied next to its meshes, runs
/// `config check`, and asserts the failure names `line:column` and `reason`.
fn check_rejects(edit: impl Fn(&str) -> String, line: usize, column: usize, reason: &str) {
    let original = std::fs::read_to_string(examples().join("minimal.toml")).unwrap();
    let edited = edit(&original);
    assert_ne!(edited, original, "the edit must change the file");
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("meshes")).unwrap();
    std::fs::copy(
        examples().join("meshes/cube.stl"),
        dir.path().join("meshes/cube.stl"),
    )
    .unwrap();
    let file = dir.path().join("app.toml");
    std::fs::write(&file, &edited).unwrap();

    let output = config_check(&file);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "accepted a bad file:\n{edited}");
    let location = format!("{}:{line}:{column}:", file.display());
    let diagnostic = stderr
        .lines()
        .find(|l| l.starts_with(&location))
        .unwrap_or_else(|| panic!("no diagnostic at {location} in:\n{stderr}"));
    assert!(
        diagnostic.contains(reason),
        "{diagnostic:?} does not say {reason:?}"
    );
}

/// 1-based line of the first line of `text` that starts with `prefix`.
fn line_of(text: &str, prefix: &str) -> usize {
    text.lines().position(|l| l.starts_with(prefix)).unwrap() + 1
}

#[test]
fn rejects_an_unknown_key() {
    let original = std::fs::read_to_string(examples().join("minimal.toml")).unwrap();
    let line = line_of(&original, "name = \"Minimal\"") + 1;
    check_rejects(
        |t| {
            t.replacen(
                "name = \"Minimal\"\n",
                "name = \"Minimal\"\nsurgeon = \"X\"\n",
                1,
            )
        },
        line,
        1,
        "unknown key",
    );
}

#[test]
fn rejects_a_missing_unit_suffix() {
    let original = std::fs::read_to_string(examples().join("minimal.toml")).unwrap();
    let line = line_of(&original, "edge_mm = 50");
    check_rejects(
        |t| t.replacen("edge_mm = 50", "edge = 50", 1),
        line,
        1,
        "edge_mm",
    );
}

#[test]
fn rejects_a_negative_edge_length() {
    let original = std::fs::read_to_string(examples().join("minimal.toml")).unwrap();
    let line = line_of(&original, "edge_mm = 50");
    check_rejects(
        |t| t.replacen("edge_mm = 50", "edge_mm = -50", 1),
        line,
        11,
        "-50",
    );
}

#[test]
fn rejects_a_marker_id_outside_its_dictionary() {
    let original = std::fs::read_to_string(examples().join("minimal.toml")).unwrap();
    let line = line_of(&original, "id = 0");
    check_rejects(|t| t.replacen("id = 0", "id = 60", 1), line, 6, "60");
}

#[test]
fn rejects_two_bodies_sharing_a_marker() {
    let original = std::fs::read_to_string(examples().join("minimal.toml")).unwrap();
    let line = line_of(&original, "markers = [{ marker = \"reference\"");
    check_rejects(
        |t| {
            t.replacen(
                "markers = [{ marker = \"reference\"",
                "markers = [{ marker = \"pointer\"",
                1,
            )
        },
        line,
        23,
        "pointer",
    );
}

#[test]
fn rejects_a_missing_mesh_file() {
    let original = std::fs::read_to_string(examples().join("minimal.toml")).unwrap();
    let line = line_of(&original, "file = \"meshes/cube.stl\"");
    check_rejects(
        |t| t.replacen("meshes/cube.stl", "meshes/nowhere.stl", 1),
        line,
        8,
        "nowhere.stl",
    );
}
