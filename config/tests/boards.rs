#![allow(clippy::unwrap_used, clippy::expect_used)] // tests
//! A lab's own dictionary (`[[dictionaries]]`, OpenCV's file) and bodies whose markers a
//! `board` lays out: OpenCV's grid board and ChArUco diamond, placed as OpenCV places them.

use nalgebra::{Point3, Vector3};
use surgnav_config::{MarkerFamily, parse_str};

/// OpenCV's tutorial dictionary (35 markers of 6x6 bits), the one its grid-board and diamond
/// photos are printed from.
fn tutorial_dictionary() -> String {
    std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../tests/data/real-photos/opencv-aruco-tutorial/tutorial_dict.yml"
    ))
    .unwrap()
}

fn load(body: &str) -> Result<surgnav_config::Application, String> {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("tutorial_dict.yml"), tutorial_dictionary()).unwrap();
    let text = format!(
        "schema = 1\nname = \"boards\"\ncoordinates = \"LPS\"\n\n\
         [[dictionaries]]\nname = \"tutorial\"\nfile = \"tutorial_dict.yml\"\n\n{body}"
    );
    parse_str(&text, &dir.path().join("app.toml")).map_err(|e| e.to_string())
}

const GRID: &str = r#"
[[bodies]]
name = "board"
kind = "patient_reference"
tracking = "drop"
board = { layout = "grid", family = "tutorial", markers_x = 5, markers_y = 7, marker_mm = 40, separation_mm = 10 }
"#;

#[test]
fn a_grid_board_places_its_markers_as_opencv_s_grid_board_does() {
    let app = load(GRID).unwrap();
    let body = &app.bodies[0];
    assert_eq!(body.markers.len(), 35);
    let family = app.dictionaries[0].family();
    assert!(matches!(family, MarkerFamily::Custom(_)));
    assert_eq!((family.bits_per_side(), family.marker_count()), (6, 35));
    // OpenCV's GridBoard: origin at the bottom-left, y up, id 0 at the top-left; the board is
    // 5*40 + 4*10 = 240 mm wide and 7*40 + 6*10 = 340 mm tall.
    for (m, expected_tl) in [
        (0u32, [0.0, 340.0]),
        (4, [200.0, 340.0]),
        (5, [0.0, 290.0]),
        (34, [200.0, 40.0]),
    ] {
        let on_body = body.markers.iter().find(|b| b.marker.id == m).unwrap();
        assert_eq!(on_body.marker.family, family);
        assert_eq!(on_body.marker.edge_mm, 40.0);
        assert_eq!(on_body.marker.name, format!("board/{m}"));
        let top_left = on_body.body_from_marker * Point3::new(-20.0, 20.0, 0.0);
        assert!(
            (top_left - Point3::new(expected_tl[0], expected_tl[1], 0.0)).norm() < 1e-9,
            "{m}: {top_left}"
        );
        assert!((on_body.body_from_marker.rotation * Vector3::z() - Vector3::z()).norm() < 1e-12);
    }
    // The board's markers join the application's, for the sheet and the checks.
    assert_eq!(app.markers.len(), 35);
}

#[test]
fn a_diamond_puts_its_four_ids_in_the_white_squares() {
    let app = load(
        r#"
[[bodies]]
name = "diamond"
kind = "tool"
tracking = "drop"
board = { layout = "charuco_diamond", family = "tutorial", square_mm = 40, marker_mm = 25, ids = [10, 4, 11, 12], body_from_board = { translation_mm = [-60, -60, 0] } }
"#,
    )
    .unwrap();
    let markers = &app.bodies[0].markers;
    let centre = |id: u32| {
        let m = markers.iter().find(|m| m.marker.id == id).unwrap();
        m.body_from_marker.translation.vector
    };
    // Top, left, right, bottom of a 3x3 chessboard of 40 mm centred on the body's origin.
    assert!((centre(10) - Vector3::new(0.0, 40.0, 0.0)).norm() < 1e-9);
    assert!((centre(4) - Vector3::new(-40.0, 0.0, 0.0)).norm() < 1e-9);
    assert!((centre(11) - Vector3::new(40.0, 0.0, 0.0)).norm() < 1e-9);
    assert!((centre(12) - Vector3::new(0.0, -40.0, 0.0)).norm() < 1e-9);
}

#[test]
fn bad_boards_and_dictionaries_say_what_is_wrong() {
    let error = |body: &str| load(body).unwrap_err();
    let e = error(&GRID.replace("markers_x = 5", "markers_x = 8"));
    assert!(
        e.contains("id 35 is outside dictionary tutorial (valid ids 0..=34)"),
        "{e}"
    );
    let e = error(&GRID.replace("separation_mm = 10 }", "separation_mm = 10 }\nmarkers = []"));
    assert!(e.contains("either `markers` or `board`"), "{e}");
    let e = error(&GRID.replace("layout = \"grid\"", "layout = \"hex\""));
    assert!(e.contains("hex"), "{e}");
    let e = error(&GRID.replace("family = \"tutorial\"", "family = \"lab\""));
    assert!(
        e.contains("tutorial"),
        "the options name the dictionary: {e}"
    );
    let diamond = r#"
[[bodies]]
name = "diamond"
kind = "tool"
tracking = "drop"
board = { layout = "charuco_diamond", family = "tutorial", square_mm = 40, marker_mm = 25, ids = [10, 4, 11] }
"#;
    assert!(error(diamond).contains("a diamond has 4 ids"));
    let twice = diamond.replace("[10, 4, 11]", "[10, 4, 11, 10]");
    assert!(error(&twice).contains("the board has id 10 twice"));
    // Two boards sharing a printed marker.
    let two = format!(
        "{GRID}{}",
        GRID.replace("name = \"board\"", "name = \"second\"")
    );
    assert!(error(&two).contains("same printed marker as `board/0`"));
    // A dictionary named like a predefined family, and one whose file is missing.
    let dir = tempfile::tempdir().unwrap();
    let text = "schema = 1\nname = \"x\"\ncoordinates = \"LPS\"\n\
                [[dictionaries]]\nname = \"aruco_4x4_50\"\nfile = \"a.yml\"\n\
                [[dictionaries]]\nname = \"lab\"\nfile = \"missing.yml\"\n";
    let e = parse_str(text, &dir.path().join("app.toml"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("`aruco_4x4_50` is a predefined family"), "{e}");
    assert!(
        e.contains("cannot read dictionary file") && e.contains("missing.yml"),
        "{e}"
    );
    // A damaged file names its line.
    std::fs::write(
        dir.path().join("bad.yml"),
        tutorial_dictionary().replace("marker_3: \"", "marker_3: \"2"),
    )
    .unwrap();
    let text = "schema = 1\nname = \"x\"\ncoordinates = \"LPS\"\n\
                [[dictionaries]]\nname = \"lab\"\nfile = \"bad.yml\"\n";
    let e = parse_str(text, &dir.path().join("app.toml"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("bad.yml: line 7: marker_3 must be 36 characters of 0 and 1"),
        "{e}"
    );
}

#[test]
fn markers_may_name_a_custom_dictionary() {
    let app = load(
        r#"
[[markers]]
name = "lab"
family = "tutorial"
id = 34
edge_mm = 30

[[bodies]]
name = "tool"
kind = "tool"
tracking = "drop"
markers = [{ marker = "lab", body_from_marker = {} }]
"#,
    )
    .unwrap();
    assert_eq!(app.markers[0].family, app.dictionaries[0].family());
    let e = load("[[markers]]\nname = \"lab\"\nfamily = \"tutorial\"\nid = 35\nedge_mm = 30\n")
        .unwrap_err();
    assert!(e.contains("id 35 is outside dictionary"), "{e}");
}
