//! `surgnav print markers`: the printed sheet's markers measure their configured edges (the
//! files parsed), and decode back to their ids with the project's own detector once rasterised.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use surgnav_config::{Application, MarkerFamily};
use surgnav_vision::camera_calibration::{CharucoBoardConfig, CharucoDetector};
use surgnav_vision::{DetectorOptions, GrayImage, MarkerDetector};

/// Coordinates are written with 4 decimals (0.1 µm); the edge is a sum of cells.
const EDGE_TOLERANCE_MM: f64 = 0.001;
/// Raster resolution for decoding, px per mm (a 50 mm tag36h11 gets 50 px cells / 8 = 6 px).
const PX_PER_MM: f64 = 6.0;
/// A detected corner lies within this of the printed square's corner, px (one raster pixel
/// of edge placement plus sub-pixel refinement).
const CORNER_TOLERANCE_PX: f64 = 1.5;

fn example() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../config/examples/ventricular_catheter.toml")
}

fn surgnav(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_surgnav"))
        .args(args)
        .output()
        .unwrap()
}

fn print(out: &Path) {
    print_from(&example(), out);
}

fn print_from(config: &Path, out: &Path) {
    let run = surgnav(&[
        "print",
        "markers",
        "--config",
        config.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
}

/// `(id, [x, y, w, h] rects)` of each `<g id=…>` group of an SVG page, and the page size.
/// Each item's id and its rectangles `[x, y, w, h]`, mm.
type Groups = Vec<(String, Vec<[f64; 4]>)>;
/// A PDF page's size (mm) and each item's rectangles.
type PdfPage = ((f64, f64), Vec<Vec<[f64; 4]>>);

fn svg_groups(text: &str) -> ((f64, f64), Groups) {
    let attr = |tag: &str, name: &str| -> Option<String> {
        let start = tag.find(&format!(" {name}=\""))? + name.len() + 3;
        let end = tag[start..].find('"')? + start;
        Some(tag[start..end].to_owned())
    };
    let mut groups: Groups = Vec::new();
    let mut size = (0.0, 0.0);
    for tag in text.split('<').skip(1) {
        if tag.starts_with("svg ") {
            let view: Vec<f64> = attr(tag, "viewBox")
                .unwrap()
                .split(' ')
                .map(|v| v.parse().unwrap())
                .collect();
            size = (view[2], view[3]);
            assert_eq!(attr(tag, "width").unwrap(), format!("{}mm", view[2]));
        } else if tag.starts_with("g ") {
            groups.push((attr(tag, "id").unwrap(), Vec::new()));
        } else if tag.starts_with("rect ") {
            if let Some((_, rects)) = groups.last_mut() {
                let v = |n: &str| attr(tag, n).unwrap().parse::<f64>().unwrap();
                rects.push([v("x"), v("y"), v("width"), v("height")]);
            }
        }
    }
    (size, groups)
}

fn bbox(rects: &[[f64; 4]]) -> [f64; 4] {
    let x0 = rects.iter().map(|r| r[0]).fold(f64::INFINITY, f64::min);
    let y0 = rects.iter().map(|r| r[1]).fold(f64::INFINITY, f64::min);
    let x1 = rects
        .iter()
        .map(|r| r[0] + r[2])
        .fold(f64::NEG_INFINITY, f64::max);
    let y1 = rects
        .iter()
        .map(|r| r[1] + r[3])
        .fold(f64::NEG_INFINITY, f64::max);
    [x0, y0, x1 - x0, y1 - y0]
}

fn app() -> Application {
    surgnav_config::load(&example()).unwrap()
}

/// Checks the markers on a page: each measures its edge, and the detector finds exactly the
/// page's markers, with their corners on the printed square's corners.
fn check_page(app: &Application, image: &GrayImage, groups: &[(String, Vec<[f64; 4]>)]) -> usize {
    let markers: Vec<(MarkerFamily, u32)> = app.markers.iter().map(|m| (m.family, m.id)).collect();
    let mut detector =
        MarkerDetector::with_dictionaries(&markers, &app.dictionaries, DetectorOptions::default())
            .unwrap();
    let view = image.view();
    let found = detector.detect(&view, view.full_rect(), 1).unwrap();
    let mut checked = 0;
    for (id, rects) in groups {
        let Some(name) = id.strip_prefix("marker:") else {
            continue;
        };
        let m = app.markers.iter().find(|m| m.name == name).unwrap();
        let b = bbox(rects);
        assert!(
            (b[2] - m.edge_mm).abs() < EDGE_TOLERANCE_MM
                && (b[3] - m.edge_mm).abs() < EDGE_TOLERANCE_MM,
            "{name}: printed {:.4} x {:.4} mm, configured {} mm",
            b[2],
            b[3],
            m.edge_mm
        );
        let d = found
            .iter()
            .find(|d| d.family == m.family && d.id == m.id)
            .unwrap_or_else(|| {
                panic!(
                    "{name} ({} id {}) not decoded",
                    m.family.config_name(),
                    m.id
                )
            });
        // Printed corners, top-left first, clockwise as printed; pixel centres at integers.
        let px = |x: f64, y: f64| [x * PX_PER_MM - 0.5, y * PX_PER_MM - 0.5];
        let expected = [
            px(b[0], b[1]),
            px(b[0] + b[2], b[1]),
            px(b[0] + b[2], b[1] + b[3]),
            px(b[0], b[1] + b[3]),
        ];
        for (got, want) in d.corners_px.iter().zip(expected) {
            let e = (got[0] - want[0]).hypot(got[1] - want[1]);
            assert!(
                e < CORNER_TOLERANCE_PX,
                "{name}: corner {got:?}, printed at {want:?}"
            );
        }
        checked += 1;
    }
    // Nothing else decodes as a configured marker (the board's page has the board's markers,
    // whose ids the configured markers may share).
    if !groups.iter().any(|(id, _)| id == "charuco-board") {
        let on_page = groups
            .iter()
            .filter(|(id, _)| id.starts_with("marker:"))
            .count();
        assert_eq!(found.len(), on_page, "{found:?}");
    }
    checked
}

fn rasterise_svg(text: &str, size_mm: (f64, f64)) -> GrayImage {
    let tree = resvg::usvg::Tree::from_str(text, &resvg::usvg::Options::default()).unwrap();
    let (w, h) = (
        (size_mm.0 * PX_PER_MM).round() as u32,
        (size_mm.1 * PX_PER_MM).round() as u32,
    );
    let mut pixmap = resvg::tiny_skia::Pixmap::new(w, h).unwrap();
    let scale = (f64::from(w) / f64::from(tree.size().width())) as f32;
    resvg::render(
        &tree,
        resvg::tiny_skia::Transform::from_scale(scale, scale),
        &mut pixmap.as_mut(),
    );
    let grey = pixmap.data().chunks(4).map(|p| p[0]).collect();
    GrayImage::new(w, h, grey).unwrap()
}

fn check_board(app: &Application, image: &GrayImage) {
    let b = app
        .camera_calibration_board
        .as_ref()
        .unwrap_or(&surgnav_operator::print_sheet::SERVER_DEFAULT_BOARD);
    let config = CharucoBoardConfig {
        squares_x: b.squares_x,
        squares_y: b.squares_y,
        square_mm: b.square_mm,
        marker_mm: b.marker_mm,
        family: b.family,
    };
    let view = CharucoDetector::new(config)
        .unwrap()
        .detect(&image.view())
        .unwrap();
    assert_eq!(view.markers_found as u32, config.marker_count());
    assert_eq!(view.corner_ids.len() as u32, config.corner_count());
}

#[test]
fn the_svg_sheet_prints_every_marker_at_its_edge_and_decodes_back_to_its_id() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("sheet.svg");
    print(&out);
    check_svg_sheet(&app(), dir.path(), &out);
}

#[test]
fn a_board_of_a_lab_s_own_dictionary_prints_from_its_codes_and_decodes_back() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../../tests/data/real-photos/opencv-aruco-tutorial/tutorial_dict.yml"),
        dir.path().join("tutorial_dict.yml"),
    )
    .unwrap();
    let config = dir.path().join("lab.toml");
    std::fs::write(
        &config,
        r#"schema = 1
name = "lab"
coordinates = "LPS"

[[dictionaries]]
name = "tutorial"
file = "tutorial_dict.yml"

[[bodies]]
name = "board"
kind = "patient_reference"
tracking = "drop"
board = { layout = "grid", family = "tutorial", markers_x = 2, markers_y = 2, marker_mm = 40, separation_mm = 8, first_id = 31 }
"#,
    )
    .unwrap();
    let out = dir.path().join("sheet.svg");
    print_from(&config, &out);
    let app = surgnav_config::load(&config).unwrap();
    assert_eq!(app.markers.len(), 4);
    check_svg_sheet(&app, dir.path(), &out);
    // The body's markers lie in one plane: printed as one plate, each where the board has it
    // (x right, y down on the page: id 32 right of 31, 33 below it, 48 mm pitch).
    let text = std::fs::read_to_string(&out).unwrap();
    assert!(
        text.contains("one plate: 4 markers of tutorial"),
        "the plate's label names the dictionary"
    );
    let (_, groups) = svg_groups(&text);
    let centre = |id: u32| {
        let rects = &groups
            .iter()
            .find(|(g, _)| *g == format!("marker:board/{id}"))
            .unwrap()
            .1;
        let b = bbox(rects);
        [b[0] + b[2] / 2.0, b[1] + b[3] / 2.0]
    };
    let (a, right, below) = (centre(31), centre(32), centre(33));
    for (got, want) in [
        (right[0] - a[0], 48.0),
        (right[1] - a[1], 0.0),
        (below[0] - a[0], 0.0),
        (below[1] - a[1], 48.0),
    ] {
        // A marker's black cells' bounding box is its square (the border is whole).
        assert!(
            (got - want).abs() < EDGE_TOLERANCE_MM,
            "{got} mm, want {want} mm"
        );
    }
}

/// Every page of the SVG sheet at `out`: its scale bar, each marker at its edge decoding to its
/// id, and the ChArUco board.
fn check_svg_sheet(app: &Application, dir: &Path, out: &Path) {
    let mut checked = 0;
    let mut board = false;
    let mut page = 1;
    loop {
        let path = if page == 1 {
            out.to_owned()
        } else {
            dir.join(format!("sheet-{page}.svg"))
        };
        if !path.exists() {
            break;
        }
        let text = std::fs::read_to_string(&path).unwrap();
        let (size, groups) = svg_groups(&text);
        assert!(
            groups.iter().any(|(id, _)| id == "scale-bar"),
            "page {page}"
        );
        let bar = bbox(&groups.iter().find(|(id, _)| id == "scale-bar").unwrap().1);
        assert!(
            (bar[2] - 100.3).abs() < EDGE_TOLERANCE_MM,
            "scale bar {bar:?}"
        ); // 100 mm + tick width
        let image = rasterise_svg(&text, size);
        checked += check_page(app, &image, &groups);
        if groups.iter().any(|(id, _)| id == "charuco-board") {
            check_board(app, &image);
            board = true;
        }
        page += 1;
    }
    assert_eq!(checked, app.markers.len());
    assert!(board);
}

/// A minimal reader of the PDF this crate writes (uncompressed content streams of `re`
/// rectangles in marked-content sequences after one `cm`): the rectangles of each item, mm.
fn pdf_pages(bytes: &[u8]) -> Vec<PdfPage> {
    let text = String::from_utf8_lossy(bytes);
    let mut pages = Vec::new();
    let mut rest = &text[..];
    while let Some(i) = rest.find("/MediaBox [") {
        let after = &rest[i + 11..];
        let nums: Vec<f64> = after[..after.find(']').unwrap()]
            .split_whitespace()
            .map(|v| v.parse().unwrap())
            .collect();
        pages.push((nums[2], nums[3]));
        rest = after;
    }
    let mut out = Vec::new();
    let mut streams = text.split("\nstream\n").skip(1);
    for (w_pt, h_pt) in pages {
        let content = streams.next().unwrap();
        let content = &content[..content.find("endstream").unwrap()];
        let mut stack: Vec<f64> = Vec::new();
        let mut items: Vec<Vec<[f64; 4]>> = Vec::new();
        let mut scale = 1.0;
        for token in content.split_whitespace() {
            if let Ok(v) = token.parse::<f64>() {
                stack.push(v);
                continue;
            }
            match token {
                "cm" => scale = stack[0],
                "BMC" => items.push(Vec::new()),
                "re" => {
                    let n = stack.len();
                    items.last_mut().unwrap().push([
                        stack[n - 4],
                        stack[n - 3],
                        stack[n - 2],
                        stack[n - 1],
                    ]);
                }
                _ => {}
            }
            if !token.starts_with('/') {
                stack.clear();
            }
        }
        let mm = 25.4 / 72.0;
        assert!((scale - 1.0 / mm).abs() < 1e-4, "{scale}");
        out.push(((w_pt * mm, h_pt * mm), items));
    }
    out
}

#[test]
fn the_pdf_sheet_prints_every_marker_at_its_edge_and_decodes_back_to_its_id() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("sheet.pdf");
    print(&out);
    let bytes = std::fs::read(&out).unwrap();
    assert!(bytes.starts_with(b"%PDF-"));
    let app = app();
    let mut checked = 0;
    let mut board = false;
    for (size, items) in pdf_pages(&bytes) {
        assert!(
            (size.0 - 210.0).abs() < 0.01 || (size.0 - 297.0).abs() < 0.01,
            "{size:?}"
        );
        // Item order on a page: the scale bar, then markers in configuration order or the board.
        let mut groups = vec![("scale-bar".to_owned(), items[0].clone())];
        let big = items.iter().skip(1).any(|r| r.len() > 100);
        if big {
            groups.push(("charuco-board".to_owned(), items[1].clone()));
        } else {
            let before: usize = checked;
            for (k, rects) in items.iter().skip(1).enumerate() {
                groups.push((
                    format!("marker:{}", app.markers[before + k].name),
                    rects.clone(),
                ));
            }
        }
        // Rasterise the parsed rectangles: a pixel is black when its centre is in one.
        let (w, h) = (
            (size.0 * PX_PER_MM).round() as u32,
            (size.1 * PX_PER_MM).round() as u32,
        );
        let mut grey = vec![255u8; (w * h) as usize];
        for (_, rects) in &groups {
            for r in rects {
                let (x0, y0) = (
                    (r[0] * PX_PER_MM - 0.5).ceil().max(0.0) as u32,
                    (r[1] * PX_PER_MM - 0.5).ceil().max(0.0) as u32,
                );
                let (x1, y1) = (
                    ((r[0] + r[2]) * PX_PER_MM - 0.5).ceil() as u32,
                    ((r[1] + r[3]) * PX_PER_MM - 0.5).ceil() as u32,
                );
                for y in y0..y1.min(h) {
                    for x in x0..x1.min(w) {
                        grey[(y * w + x) as usize] = 0;
                    }
                }
            }
        }
        let image = GrayImage::new(w, h, grey).unwrap();
        checked += check_page(&app, &image, &groups);
        if big {
            check_board(&app, &image);
            board = true;
        }
    }
    assert_eq!(checked, app.markers.len());
    assert!(board);
}

#[test]
fn a_marker_too_big_for_the_paper_is_refused_with_its_name() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("big.toml");
    std::fs::write(
        &config,
        "schema = 1\nname = \"Big\"\ncoordinates = \"LPS\"\n\n[[markers]]\nname = \"wall\"\nfamily = \"aruco_4x4_50\"\nid = 3\nedge_mm = 400\n",
    )
    .unwrap();
    let out = dir.path().join("sheet.pdf");
    let run = surgnav(&[
        "print",
        "markers",
        "--config",
        config.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        !run.status.success()
            && stderr.contains("marker \"wall\"")
            && stderr.contains("does not fit"),
        "{stderr}"
    );
    assert!(!out.exists());
    let run = surgnav(&[
        "print",
        "markers",
        "--config",
        example().to_str().unwrap(),
        "--out",
        dir.path().join("sheet.png").to_str().unwrap(),
    ]);
    assert!(String::from_utf8_lossy(&run.stderr).contains(".svg or .pdf"));
}
