#![allow(clippy::unwrap_used, clippy::expect_used)] // tests
//! Every rejection `config check` must make, each located at FILE:LINE:COL with its reason.
//!
//! One helper, [`check`]: it loads a variant of a small valid configuration and asserts that a
//! diagnostic sits at the first occurrence of a marker string, names the key path and says what
//! is wrong.

use std::path::{Path, PathBuf};

use surgnav_config::mesh::{TriangleMesh, save_mesh};
use surgnav_config::{ConfigError, Diagnostic, MarkerFamily, parse_str};

const VALID: &str = r##"schema = 1
name = "Test"
coordinates = "LPS"

[[markers]]
name = "pointer"
family = "aruco_4x4_50"
id = 3
edge_mm = 50

[[markers]]
name = "reference"
family = "apriltag_36h11"
id = 7
edge_mm = 80

[[bodies]]
name = "pointer"
kind = "pointer"
tracking = "drop"
markers = [{ marker = "pointer", body_from_marker = {} }]

[[bodies]]
name = "reference"
kind = "patient_reference"
tracking = { hold_for_s = 2 }
markers = [{ marker = "reference", body_from_marker = { translation_mm = [0, 10, 0] } }]

[[tools]]
name = "pointer"
body = "pointer"
tip_mm = [0, -120, 0]

[[models]]
name = "skin"
file = "mesh.stl"
convention = "RAS"
colour = "#ff8800"
opacity = 0.5

[landmarks]
points = [
    { name = "a", position_mm = [0, 0, 0] },
    { name = "b", position_mm = [100, 0, 0] },
    { name = "c", position_mm = [0, 100, 0] },
    { name = "d", position_mm = [0, 0, 100] },
]
register = ["a", "b", "c"]

[[trajectories]]
name = "t"
entry_mm = [0, 0, 0]
exit_mm = [0, 0, 50]
guide_disks = [0.5]

[[incisions]]
name = "i"
start_mm = [0, 0, 0]
end_mm = [10, 0, 0]
"##;

/// A directory holding `mesh.stl`, so `VALID` loads from `dir/app.toml`.
fn fixture() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let mesh = TriangleMesh {
        positions_mm: vec![
            [0.0, 0.0, 0.0].into(),
            [10.0, 0.0, 0.0].into(),
            [0.0, 10.0, 0.0].into(),
        ],
        triangles: vec![[0, 1, 2]],
    };
    save_mesh(&dir.path().join("mesh.stl"), &mesh).unwrap();
    // The same triangle in metres.
    let in_metres = TriangleMesh {
        positions_mm: mesh.positions_mm.iter().map(|p| p / 1000.0).collect(),
        ..mesh
    };
    save_mesh(&dir.path().join("mesh_in_metres.stl"), &in_metres).unwrap();
    let origin = dir.path().join("app.toml");
    (dir, origin)
}

fn diagnostics(text: &str) -> Vec<Diagnostic> {
    let (_dir, origin) = fixture();
    match parse_str(text, &origin) {
        Ok(_) => panic!("expected a rejection of:\n{text}"),
        Err(error) => error.diagnostics().to_vec(),
    }
}

/// 1-based (line, column) of the first occurrence of `needle` in `text`.
fn position_of(text: &str, needle: &str) -> (usize, usize) {
    let offset = text
        .find(needle)
        .unwrap_or_else(|| panic!("`{needle}` not in text"));
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let column = before.rsplit('\n').next().unwrap().chars().count() + 1;
    (line, column)
}

/// `text` is rejected with a diagnostic at the `nth` occurrence of `at` (0 = first) whose key
/// path is `key_path` and whose message contains `message`.
fn check_nth(text: &str, at: &str, nth: usize, key_path: &str, message: &str) {
    let offset = text
        .match_indices(at)
        .nth(nth)
        .unwrap_or_else(|| panic!("`{at}` #{nth} not in text"))
        .0;
    let before = &text[..offset];
    let expected = (
        before.matches('\n').count() + 1,
        before.rsplit('\n').next().unwrap().chars().count() + 1,
    );
    let found = diagnostics(text);
    assert!(
        found.iter().any(|d| (d.line, d.column) == expected
            && d.key_path == key_path
            && d.message.contains(message)),
        "expected {}:{} {key_path}: …{message}…, got:\n{}",
        expected.0,
        expected.1,
        found
            .iter()
            .map(|d| format!("  {d}"))
            .collect::<Vec<_>>()
            .join("\n")
    );
}

fn check(text: &str, at: &str, key_path: &str, message: &str) {
    check_nth(text, at, 0, key_path, message);
}

fn replace(from: &str, to: &str) -> String {
    assert!(VALID.contains(from), "`{from}` not in VALID");
    VALID.replacen(from, to, 1)
}

#[test]
fn the_base_configuration_is_valid() {
    let (_dir, origin) = fixture();
    let app = parse_str(VALID, &origin).unwrap();
    assert_eq!(app.markers.len(), 2);
    assert_eq!(app.registration_landmarks().count(), 3);
}

#[test]
fn rejects_unknown_key() {
    let text = replace("edge_mm = 50", "edge_mm = 50\nshape = \"square\"");
    check(&text, "shape", "markers[0].shape", "unknown key `shape`");
}

#[test]
fn rejects_missing_unit_suffix_and_suggests_it() {
    let text = replace("edge_mm = 50", "edge = 50");
    check(
        &text,
        "edge",
        "markers[0].edge",
        "missing unit suffix, did you mean `edge_mm`",
    );
}

#[test]
fn rejects_wrong_unit_suffix() {
    let text = replace("edge_mm = 50", "edge_cm = 5");
    check(&text, "edge_cm", "markers[0].edge_cm", "write `edge_mm`");
}

#[test]
fn rejects_negative_edge_length() {
    let text = replace("edge_mm = 50", "edge_mm = -50");
    check(&text, "-50", "markers[0].edge_mm", "must be > 0, got -50");
}

#[test]
fn a_marker_edge_in_metres_is_refused_as_implausible() {
    let text = replace("edge_mm = 50", "edge_mm = 0.05");
    check(&text, "0.05", "markers[0].edge_mm", "is it in metres?");
    let text = replace("edge_mm = 50", "edge_mm = 50000");
    check(
        &text,
        "50000",
        "markers[0].edge_mm",
        "no printed marker's edge",
    );
}

#[test]
fn a_mesh_in_metres_is_refused_as_implausible() {
    let text = replace("file = \"mesh.stl\"", "file = \"mesh_in_metres.stl\"");
    check(
        &text,
        "\"mesh_in_metres.stl\"",
        "models[0].file",
        "is it in metres or micrometres?",
    );
}

#[test]
fn a_pivots_reference_body_is_read_and_must_be_a_reference() {
    let (_dir, origin) = fixture();
    let text = replace(
        "tip_mm = [0, -120, 0]",
        "tip_calibration = \"pivot\"\npivot_reference = \"reference\"",
    );
    let app = parse_str(&text, &origin).unwrap();
    assert_eq!(
        app.tools[0].tip,
        surgnav_config::Tip::Calibrate(surgnav_config::TipCalibration::Pivot {
            reference: Some("reference".into())
        })
    );
    let text = replace("tip_mm = [0, -120, 0]", "tip_calibration = \"pivot\"");
    assert_eq!(
        parse_str(&text, &origin).unwrap().tools[0].tip,
        surgnav_config::Tip::Calibrate(surgnav_config::TipCalibration::Pivot { reference: None })
    );
    let text = replace(
        "tip_mm = [0, -120, 0]",
        "tip_calibration = \"pivot\"\npivot_reference = \"pointer\"",
    );
    check(
        &text,
        "\"pointer\"\n\n[[models]]",
        "tools[0].pivot_reference",
        "kind `pointer`, expected `static_reference` or `patient_reference`",
    );
    let text = replace(
        "tip_mm = [0, -120, 0]",
        "tip_mm = [0, -120, 0]\npivot_reference = \"reference\"",
    );
    check(
        &text,
        "\"reference\"\n\n[[models]]",
        "tools[0].pivot_reference",
        "only allowed with tip_calibration = \"pivot\"",
    );
}

#[test]
fn a_tools_verification_tolerance_is_read_and_must_be_positive() {
    let (_dir, origin) = fixture();
    let text = replace(
        "tip_mm = [0, -120, 0]",
        "tip_mm = [0, -120, 0]\nverification_tolerance_mm = 1.5",
    );
    let app = parse_str(&text, &origin).unwrap();
    assert_eq!(app.tools[0].verification_tolerance_mm, Some(1.5));
    assert_eq!(
        parse_str(VALID, &origin).unwrap().tools[0].verification_tolerance_mm,
        None
    );
    let text = replace(
        "tip_mm = [0, -120, 0]",
        "tip_mm = [0, -120, 0]\nverification_tolerance_mm = -1.5",
    );
    check(
        &text,
        "-1.5",
        "tools[0].verification_tolerance_mm",
        "must be > 0, got -1.5",
    );
}

#[test]
fn rejects_marker_id_outside_dictionary() {
    let text = replace("id = 3", "id = 60");
    check(
        &text,
        "60",
        "markers[0].id",
        "id 60 is outside dictionary aruco_4x4_50",
    );
}

#[test]
fn rejects_apriltag_id_outside_dictionary() {
    let text = replace(
        "family = \"apriltag_36h11\"\nid = 7",
        "family = \"apriltag_16h5\"\nid = 30",
    );
    check(
        &text,
        "30",
        "markers[1].id",
        "outside dictionary apriltag_16h5 (valid ids 0..=29)",
    );
}

#[test]
fn rejects_unknown_marker_family() {
    let text = replace("\"aruco_4x4_50\"", "\"DICT_4X4_50\"");
    check(
        &text,
        "\"DICT_4X4_50\"",
        "markers[0].family",
        "expected one of `aruco_4x4_50`",
    );
}

#[test]
fn rejects_two_bodies_sharing_a_marker() {
    let text = replace(
        "{ marker = \"reference\", body_from_marker = {",
        "{ marker = \"pointer\", body_from_marker = {",
    );
    check_nth(
        &text,
        "\"pointer\", body_from_marker",
        1,
        "bodies[1].markers[0].marker",
        "already on body `pointer`",
    );
}

#[test]
fn rejects_two_markers_with_the_same_family_and_id() {
    let text = replace(
        "family = \"apriltag_36h11\"\nid = 7",
        "family = \"aruco_4x4_50\"\nid = 3",
    );
    check(
        &text,
        "3\nedge_mm = 80",
        "markers[1].id",
        "same printed marker as `pointer`",
    );
}

#[test]
fn rejects_same_id_in_aruco_dictionaries_sharing_codes() {
    let text = replace(
        "family = \"apriltag_36h11\"\nid = 7",
        "family = \"aruco_4x4_1000\"\nid = 3",
    );
    check(
        &text,
        "3\nedge_mm = 80",
        "markers[1].id",
        "same printed marker",
    );
}

#[test]
fn rejects_missing_mesh_file() {
    let text = replace("file = \"mesh.stl\"", "file = \"missing.stl\"");
    check(
        &text,
        "\"missing.stl\"",
        "models[0].file",
        "cannot load mesh",
    );
}

#[test]
fn rejects_unreadable_mesh_file() {
    let text = replace("file = \"mesh.stl\"", "file = \"app.toml\"");
    check(
        &text,
        "\"app.toml\"",
        "models[0].file",
        "unsupported mesh format",
    );
}

#[test]
fn rejects_wrong_schema_version() {
    let text = replace("schema = 1", "schema = 2");
    check(&text, "2", "schema", "unsupported schema version 2");
}

#[test]
fn rejects_missing_schema() {
    let text = replace("schema = 1\n", "");
    check(&text, "name", "", "missing key `schema`");
}

#[test]
fn rejects_duplicate_names() {
    let text = replace("name = \"reference\"\nfamily", "name = \"pointer\"\nfamily");
    check_nth(
        &text,
        "\"pointer\"",
        1,
        "markers[1].name",
        "duplicate marker name `pointer` (first defined on line 6)",
    );
}

#[test]
fn rejects_reference_to_undefined_marker() {
    let text = replace("{ marker = \"reference\"", "{ marker = \"nope\"");
    check(
        &text,
        "\"nope\"",
        "bodies[1].markers[0].marker",
        "undefined marker `nope`",
    );
}

#[test]
fn rejects_reference_to_undefined_body() {
    let text = replace("body = \"pointer\"", "body = \"stylus\"");
    check(
        &text,
        "\"stylus\"",
        "tools[0].body",
        "undefined body `stylus`",
    );
}

#[test]
fn rejects_tool_on_a_body_of_the_wrong_kind() {
    let text = replace("body = \"pointer\"", "body = \"reference\"");
    check(
        &text,
        "\"reference\"\ntip",
        "tools[0].body",
        "kind `patient_reference`, expected `tool` or `pointer`",
    );
}

#[test]
fn rejects_calibration_with_undefined_calibrator() {
    let text = replace(
        "tip_mm = [0, -120, 0]",
        "tip_calibration = \"calibrator\"\ncalibrator = \"block\"",
    );
    check(
        &text,
        "\"block\"",
        "tools[0].calibrator",
        "undefined body `block`",
    );
}

#[test]
fn rejects_tool_without_tip() {
    let text = replace("tip_mm = [0, -120, 0]\n", "");
    check(&text, "[[tools]]", "tools[0]", "missing tip");
}

#[test]
fn rejects_reference_to_undefined_landmark() {
    let text = replace(
        "register = [\"a\", \"b\", \"c\"]",
        "register = [\"a\", \"b\", \"z\"]",
    );
    check(
        &text,
        "\"z\"",
        "landmarks.register[2]",
        "undefined landmark `z`",
    );
}

#[test]
fn rejects_nan_and_infinity() {
    let text = replace("exit_mm = [0, 0, 50]", "exit_mm = [0, nan, 50]");
    check(
        &text,
        "nan",
        "trajectories[0].exit_mm[1]",
        "must be a finite number",
    );
    let text = replace("edge_mm = 50", "edge_mm = inf");
    check(
        &text,
        "inf",
        "markers[0].edge_mm",
        "must be a finite number, got inf",
    );
}

#[test]
fn rejects_opacity_out_of_range() {
    let text = replace("opacity = 0.5", "opacity = 1.5");
    check(
        &text,
        "1.5",
        "models[0].opacity",
        "must be in [0, 1], got 1.5",
    );
}

#[test]
fn rejects_guide_disk_fraction_out_of_range() {
    let text = replace("guide_disks = [0.5]", "guide_disks = [0.5, -0.25]");
    check(
        &text,
        "-0.25",
        "trajectories[0].guide_disks[1]",
        "must be in [0, 1]",
    );
}

#[test]
fn rejects_registration_with_fewer_than_three_landmarks() {
    let text = replace(
        "register = [\"a\", \"b\", \"c\"]",
        "register = [\"a\", \"b\"]",
    );
    check(
        &text,
        "[\"a\", \"b\"]",
        "landmarks.register",
        "at least 3 landmarks, got 2",
    );
}

#[test]
fn rejects_collinear_registration_landmarks() {
    let text = replace("[0, 100, 0] }", "[200, 0, 0] }");
    check(
        &text,
        "[\"a\", \"b\", \"c\"]",
        "landmarks.register",
        "collinear",
    );
}

#[test]
fn rejects_trajectory_with_entry_equal_to_exit() {
    let text = replace("exit_mm = [0, 0, 50]", "exit_mm = [0, 0, 0]");
    check(
        &text,
        "[0, 0, 0]\nguide",
        "trajectories[0].exit_mm",
        "exit_mm must differ from entry_mm",
    );
}

#[test]
fn rejects_zero_shaft_direction() {
    let text = replace(
        "tip_mm = [0, -120, 0]",
        "tip_mm = [0, -120, 0]\nshaft_direction = [0, 0, 0]",
    );
    check(
        &text,
        "[0, 0, 0]\n\n[[models]]",
        "tools[0].shaft_direction",
        "non-zero direction",
    );
}

#[test]
fn rejects_kind_specific_key_on_another_kind() {
    let text = replace(
        "kind = \"pointer\"",
        "kind = \"pointer\"\nbody_from_divot = {}",
    );
    check(
        &text,
        "{}\ntracking",
        "bodies[0].body_from_divot",
        "only allowed with kind = \"static_reference\"",
    );
}

#[test]
fn rejects_wrong_value_type() {
    let text = replace("id = 3", "id = \"3\"");
    check(
        &text,
        "\"3\"",
        "markers[0].id",
        "expected an integer, found string",
    );
}

#[test]
fn reports_toml_syntax_errors_with_location() {
    let text = replace("id = 3", "id = = 3");
    let found = diagnostics(&text);
    let (line, _) = position_of(&text, "id = =");
    assert!(found.iter().any(|d| d.line == line), "{found:?}");
}

#[test]
fn reports_every_problem_not_only_the_first() {
    let text = replace("edge_mm = 50", "edge = 50").replacen("opacity = 0.5", "opacity = 2", 1);
    let found = diagnostics(&text);
    assert!(
        found.iter().any(|d| d.key_path == "markers[0].edge"),
        "{found:?}"
    );
    assert!(
        found.iter().any(|d| d.key_path == "models[0].opacity"),
        "{found:?}"
    );
    // The missing `edge_mm` is reported once, as the missing unit suffix of `edge`.
    assert!(
        !found
            .iter()
            .any(|d| d.message.contains("missing key `edge_mm`")),
        "{found:?}"
    );
}

#[test]
fn display_lists_each_diagnostic_as_file_line_column() {
    let (_dir, origin) = fixture();
    let text = replace("edge_mm = 50", "edge_mm = -50");
    let error = parse_str(&text, &origin).unwrap_err();
    let (line, column) = position_of(&text, "-50");
    let expected = format!(
        "{}:{line}:{column}: markers[0].edge_mm: must be > 0, got -50",
        origin.display()
    );
    assert_eq!(error.to_string(), expected);
}

#[test]
fn io_error_names_the_file() {
    let path = Path::new("/nonexistent/dir/app.toml");
    let error = surgnav_config::load(path).unwrap_err();
    assert!(matches!(error, ConfigError::Io { .. }));
    assert!(
        error.to_string().starts_with("/nonexistent/dir/app.toml: "),
        "{error}"
    );
}

#[test]
fn errors_in_a_landmarks_file_are_located_in_that_file() {
    let (dir, origin) = fixture();
    std::fs::write(
        dir.path().join("points.csv"),
        "name,x_mm,y_mm,z_mm\na,0,0,0\nb,1,oops,0\n",
    )
    .unwrap();
    let start = VALID.find("points = [").unwrap();
    let end = VALID.find("register").unwrap();
    let text = format!(
        "{}file = \"points.csv\"\n{}",
        &VALID[..start],
        &VALID[end..]
    );
    let error = parse_str(&text, &origin).unwrap_err();
    let d = &error.diagnostics()[0];
    assert_eq!(d.file, dir.path().join("points.csv"));
    assert_eq!((d.line, d.column), (3, 5));
}

const BOARD: &str = "\n[camera_calibration_board]\nsquares_x = 7\nsquares_y = 5\nsquare_mm = 30\nmarker_mm = 22.5\nfamily = \"aruco_4x4_50\"\n";

#[test]
fn a_camera_calibration_board_is_read() {
    let (_dir, origin) = fixture();
    assert_eq!(
        parse_str(VALID, &origin).unwrap().camera_calibration_board,
        None
    );
    let app = parse_str(&format!("{VALID}{BOARD}"), &origin).unwrap();
    let board = app.camera_calibration_board.unwrap();
    assert_eq!((board.squares_x, board.squares_y), (7, 5));
    assert_eq!((board.square_mm, board.marker_mm), (30.0, 22.5));
    assert_eq!(board.family, MarkerFamily::Aruco { bits: 4, count: 50 });
}

#[test]
fn a_camera_calibration_board_that_cannot_be_printed_is_rejected_with_the_reason() {
    let board = |from: &str, to: &str| format!("{VALID}{}", BOARD.replacen(from, to, 1));
    let text = board("marker_mm = 22.5", "marker_mm = 30");
    check(
        &text,
        "30\nfamily",
        "camera_calibration_board.marker_mm",
        "a marker must be smaller than its square (30 mm), got 30 mm",
    );
    let text = board("squares_x = 7", "squares_x = 2");
    check(
        &text,
        "2\nsquares_y",
        "camera_calibration_board.squares_x",
        "from 3 to 64, got 2",
    );
    let text = board(
        "squares_x = 7\nsquares_y = 5",
        "squares_x = 12\nsquares_y = 10",
    );
    let last = |text: &str, at: &str| text.matches(at).count() - 1;
    let at = "\"aruco_4x4_50\"";
    check_nth(
        &text,
        at,
        last(&text, at),
        "camera_calibration_board.family",
        "a 12x10 board needs 60 markers; aruco_4x4_50 has 50",
    );
    let text = board("\"aruco_4x4_50\"", "\"apriltag_36h11\"");
    let at = "\"apriltag_36h11\"";
    check_nth(
        &text,
        at,
        last(&text, at),
        "camera_calibration_board.family",
        "",
    );
}

#[test]
fn wearer_permissions_and_nudge_bounds_default_to_the_safe_side_and_can_be_set() {
    let (_dir, origin) = fixture();
    let app = parse_str(VALID, &origin).unwrap();
    assert!(app.wearer.capture && !app.wearer.decide_registration);
    assert_eq!(app.nudge_limits.total_mm, 10.0);
    let text = format!(
        "{VALID}\n[wearer]\ndecide_registration = true\ncapture = false\n\n[nudge]\nstep_mm = 2\ntotal_deg = 4\n"
    );
    let app = parse_str(&text, &origin).unwrap();
    assert!(app.wearer.decide_registration && !app.wearer.capture);
    assert_eq!(
        (app.nudge_limits.step_mm, app.nudge_limits.total_deg),
        (2.0, 4.0)
    );
    assert_eq!(app.nudge_limits.step_deg, 5.0);
}

#[test]
fn rejects_a_wearer_permission_that_is_not_a_boolean_and_an_unknown_one() {
    let text = format!("{VALID}\n[wearer]\ncapture = \"yes\"\n");
    check(&text, "\"yes\"", "wearer.capture", "true or false");
    let text = format!("{VALID}\n[wearer]\nregister = true\n");
    check(
        &text,
        "register = true",
        "wearer.register",
        "unknown key `register`",
    );
    let text = format!("{VALID}\n[nudge]\nstep_mm = -1\n");
    let last = text.matches("-1").count() - 1;
    check_nth(&text, "-1", last, "nudge.step_mm", "must be > 0");
}
