//! `surgnav print markers`: the application's markers and ChArUco board as a sheet to print,
//! every marker at its configured size.
//!
//! Each configured marker is drawn with its black square exactly `edge_mm` on a side (border
//! included, as the detectors and the simulator measure it), cell by cell from the patterns the
//! simulator renders (`surgnav_sim::markers::MarkerPattern`: OpenCV's own ArUco drawing, the
//! AprilTag 3 library's tables in the official orientation), a white quiet zone of one cell
//! around it and its name, family, id and edge under it. A body of two or more markers in one
//! plane, facing one way (a grid board, a diamond's markers, a reference plate), is printed as
//! one plate with each marker where the body has it, so that the print is the body (marker by
//! marker when the plate is larger than the paper). The ChArUco
//! board, when configured,
//! has a page of its own (OpenCV 4.6's layout: the top-left square black, markers in the white
//! squares, ids row by row; the server's default board when none is configured) with the
//! `--board` text for `surgnav calibrate camera`. Every page
//! carries a 100 mm scale bar: a print that is not at 100 % shows at once, and the tracker's
//! accuracy depends on it (a 2 % scale error is a 2 % depth error).
//!
//! The layout is computed once in millimetres ([`Sheet`]) and written as SVG (one file per
//! page, user units mm) or PDF (one page each, points; PDF's standard Helvetica font, so
//! nothing is embedded). Black cells of a row are merged into one rectangle.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context;
use pdf_writer::{Content, Finish, Name, Pdf, Rect, Ref, Str};
use surgnav_config::{Application, CharucoBoard, CustomDictionary, MarkerFamily};
use surgnav_sim::markers::MarkerPattern;

/// Page sizes, mm (portrait).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Paper {
    A4,
    A3,
    Letter,
}

impl Paper {
    pub fn size_mm(self) -> (f64, f64) {
        match self {
            Paper::A4 => (210.0, 297.0),
            Paper::A3 => (297.0, 420.0),
            Paper::Letter => (215.9, 279.4),
        }
    }
}

/// Margin kept free on every side: most printers cannot print the outer 5 mm.
pub const MARGIN_MM: f64 = 12.0;
/// The scale bar's length.
pub const SCALE_BAR_MM: f64 = 100.0;
/// Height of a label line.
const LABEL_MM: f64 = 4.0;
/// Room under an item for its two label lines.
const LABELS_MM: f64 = 2.0 * LABEL_MM + 2.0;
/// Space between items.
const GAP_MM: f64 = 6.0;
/// White cells around a marker (the detectors need one).
const QUIET_CELLS: f64 = 1.0;
/// Space at the bottom of each page for the scale bar and its note.
const FOOTER_MM: f64 = 16.0;

/// A filled black rectangle, mm from the page's top-left corner.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Block {
    pub x_mm: f64,
    pub y_mm: f64,
    pub w_mm: f64,
    pub h_mm: f64,
}

/// One item on a page: a marker, the ChArUco board or the scale bar.
#[derive(Debug, Clone, PartialEq)]
pub struct Item {
    /// `marker:NAME`, `charuco-board` or `scale-bar`.
    pub id: String,
    /// Its black rectangles.
    pub blocks: Vec<Block>,
    /// Text lines `(x_mm, baseline y_mm, size_mm, text)`.
    pub labels: Vec<(f64, f64, f64, String)>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Page {
    pub width_mm: f64,
    pub height_mm: f64,
    pub items: Vec<Item>,
}

/// The whole print.
#[derive(Debug, Clone, PartialEq)]
pub struct Sheet {
    pub pages: Vec<Page>,
}

/// A marker's black square, cell by cell, at `(x, y)` with `edge_mm`.
fn pattern_blocks(pattern: &MarkerPattern, x_mm: f64, y_mm: f64, edge_mm: f64) -> Vec<Block> {
    let cells = pattern.cells();
    let cell = edge_mm / cells as f64;
    let mut blocks = Vec::new();
    for row in 0..cells {
        let mut col = 0;
        while col < cells {
            if pattern.is_white(row, col) {
                col += 1;
                continue;
            }
            let start = col;
            while col < cells && !pattern.is_white(row, col) {
                col += 1;
            }
            blocks.push(Block {
                x_mm: x_mm + start as f64 * cell,
                y_mm: y_mm + row as f64 * cell,
                w_mm: (col - start) as f64 * cell,
                h_mm: cell,
            });
        }
    }
    blocks
}

/// The pattern of `id` of `family`, from its codes in `app`'s dictionaries if it is a custom one.
fn pattern(app: &Application, family: MarkerFamily, id: u32) -> anyhow::Result<MarkerPattern> {
    match CustomDictionary::of(&app.dictionaries, family) {
        Some(dictionary) => MarkerPattern::custom(dictionary, id),
        None => MarkerPattern::new(family, id),
    }
    .map_err(|e| anyhow::anyhow!("drawing {} id {id}: {e}", family_label(app, family)))
}

/// The family as the application's file names it (a custom dictionary by its own name).
fn family_label(app: &Application, family: MarkerFamily) -> String {
    CustomDictionary::of(&app.dictionaries, family)
        .map_or_else(|| family.config_name(), |d| d.name.clone())
}

/// The board the server's live camera calibration uses when the application configures none
/// (`surgnav_engine::device_steps::DEFAULT_BOARD`; a test keeps the two equal).
pub const SERVER_DEFAULT_BOARD: CharucoBoard = CharucoBoard {
    squares_x: 7,
    squares_y: 5,
    square_mm: 30.0,
    marker_mm: 22.5,
    family: MarkerFamily::Aruco { bits: 4, count: 50 },
};

/// The `--board` text of `surgnav calibrate camera` for a board.
pub fn board_spec(b: &CharucoBoard) -> String {
    format!(
        "charuco:{}x{}:{}:{}:{}",
        b.squares_x,
        b.squares_y,
        b.square_mm,
        b.marker_mm,
        b.family.opencv_name()
    )
}

fn charuco_item(b: &CharucoBoard, x_mm: f64, y_mm: f64) -> anyhow::Result<Item> {
    let mut blocks = Vec::new();
    let mut next_id = 0u32;
    let inset = (b.square_mm - b.marker_mm) / 2.0;
    for sy in 0..b.squares_y {
        for sx in 0..b.squares_x {
            let (x, y) = (
                x_mm + f64::from(sx) * b.square_mm,
                y_mm + f64::from(sy) * b.square_mm,
            );
            if (sx + sy) % 2 == 0 {
                blocks.push(Block {
                    x_mm: x,
                    y_mm: y,
                    w_mm: b.square_mm,
                    h_mm: b.square_mm,
                });
            } else {
                let p = MarkerPattern::new(b.family, next_id)
                    .map_err(|e| anyhow::anyhow!("drawing {} id {next_id}: {e}", b.family))?;
                blocks.extend(pattern_blocks(&p, x + inset, y + inset, b.marker_mm));
                next_id += 1;
            }
        }
    }
    let below = y_mm + f64::from(b.squares_y) * b.square_mm + LABEL_MM + 1.0;
    Ok(Item {
        id: "charuco-board".to_owned(),
        blocks,
        labels: vec![
            (
                x_mm,
                below,
                3.5,
                format!(
                    "ChArUco board {}x{} squares of {} mm, markers {} mm, {} (ids 0-{})",
                    b.squares_x,
                    b.squares_y,
                    b.square_mm,
                    b.marker_mm,
                    b.family.opencv_name(),
                    next_id.saturating_sub(1)
                ),
            ),
            (
                x_mm,
                below + LABEL_MM + 1.0,
                3.5,
                format!(
                    "surgnav calibrate camera --images DIR --board {}  (glue it flat on card)",
                    board_spec(b)
                ),
            ),
        ],
    })
}

fn scale_bar(page_h: f64) -> Item {
    let (x, y) = (MARGIN_MM, page_h - MARGIN_MM - 6.0);
    let mut blocks = vec![Block {
        x_mm: x,
        y_mm: y,
        w_mm: SCALE_BAR_MM,
        h_mm: 0.5,
    }];
    for i in 0..=10 {
        let h = if i % 5 == 0 { 4.0 } else { 2.5 };
        blocks.push(Block {
            x_mm: x + f64::from(i) * 10.0 - 0.15,
            y_mm: y - h,
            w_mm: 0.3,
            h_mm: h,
        });
    }
    Item {
        id: "scale-bar".to_owned(),
        blocks,
        labels: vec![(
            x,
            y + 5.0,
            3.0,
            format!(
                "{SCALE_BAR_MM} mm: check it with a ruler. Print at 100 % (\"actual size\", no fit to page); a wrong scale is a wrong distance."
            ),
        )],
    }
}

/// Items placed left to right on shelves down the printable area of a page, a shelf as tall as
/// its tallest item.
struct Shelves {
    usable_w: f64,
    usable_h: f64,
    x: f64,
    y: f64,
    shelf: f64,
}

impl Shelves {
    fn new(usable_w: f64, usable_h: f64) -> Self {
        Self {
            usable_w,
            usable_h,
            x: MARGIN_MM,
            y: MARGIN_MM,
            shelf: 0.0,
        }
    }

    /// Where the next item of `w` x `h` mm goes (its top-left corner), and whether it starts a
    /// new page.
    fn place(&mut self, w: f64, h: f64) -> ([f64; 2], bool) {
        if self.x + w > MARGIN_MM + self.usable_w + 1e-9 {
            self.x = MARGIN_MM;
            self.y += self.shelf + GAP_MM;
            self.shelf = 0.0;
        }
        let next_page = self.y + h > MARGIN_MM + self.usable_h + 1e-9;
        if next_page {
            *self = Self::new(self.usable_w, self.usable_h);
        }
        ([self.x, self.y], next_page)
    }

    /// Moves past the item just placed.
    fn advance(&mut self, w: f64, h: f64) {
        self.x += w + GAP_MM;
        self.shelf = self.shelf.max(h);
    }
}

/// A body whose markers lie in one plane, facing one way: printed as one piece, each marker
/// where the body has it, so that the print is the body (a grid board, a diamond's markers, a
/// reference plate).
struct Plate<'a> {
    body: String,
    /// Each marker and its black square's top-left corner on the plate, mm (x right, y down).
    markers: Vec<(&'a surgnav_config::Marker, [f64; 2])>,
    width_mm: f64,
    height_mm: f64,
}

/// The application's bodies of two or more markers that are coplanar and face one way
/// (rotations within 10⁻⁶ rad, offsets along the face within 10⁻³ mm), with a quiet zone of
/// one cell around each marker.
fn plates(app: &Application) -> Vec<Plate<'_>> {
    let mut plates = Vec::new();
    for body in &app.bodies {
        let Some(first) = body.markers.first() else {
            continue;
        };
        if body.markers.len() < 2 {
            continue;
        }
        let plane_from_body = first.body_from_marker.rotation.inverse();
        let facing_one_way = body
            .markers
            .iter()
            .all(|m| (plane_from_body * m.body_from_marker.rotation).angle() < 1e-6);
        let in_plane: Vec<_> = body
            .markers
            .iter()
            .map(|m| plane_from_body * m.body_from_marker.translation.vector)
            .collect();
        let one_plane = in_plane.iter().all(|p| (p.z - in_plane[0].z).abs() < 1e-3);
        if !(facing_one_way && one_plane) {
            continue;
        }
        let quiet = |m: &surgnav_config::Marker| {
            QUIET_CELLS * m.edge_mm / (f64::from(m.family.bits_per_side()) + 2.0)
        };
        let (mut left, mut right, mut bottom, mut top) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for (m, p) in body.markers.iter().zip(&in_plane) {
            let reach = m.marker.edge_mm / 2.0 + quiet(&m.marker);
            left = left.min(p.x - reach);
            right = right.max(p.x + reach);
            bottom = bottom.min(p.y - reach);
            top = top.max(p.y + reach);
        }
        plates.push(Plate {
            body: body.name.clone(),
            markers: body
                .markers
                .iter()
                .zip(&in_plane)
                .map(|(m, p)| {
                    let h = m.marker.edge_mm / 2.0;
                    (&m.marker, [p.x - h - left, top - (p.y + h)])
                })
                .collect(),
            width_mm: right - left,
            height_mm: top - bottom,
        });
    }
    plates
}

/// Lays out every marker of `app` (and its ChArUco board) on pages of `paper`.
///
/// # Errors
/// A marker or the board larger than the printable area (the message says which, and which
/// paper would take it), or a pattern that cannot be drawn.
pub fn layout(app: &Application, paper: Paper) -> anyhow::Result<Sheet> {
    let (pw, ph) = paper.size_mm();
    let usable_w = pw - 2.0 * MARGIN_MM;
    let usable_h = ph - 2.0 * MARGIN_MM - FOOTER_MM;
    let mut pages: Vec<Page> = Vec::new();
    let new_page = |w: f64, h: f64| Page {
        width_mm: w,
        height_mm: h,
        items: vec![scale_bar(h)],
    };
    let mut page = new_page(pw, ph);
    let mut shelves = Shelves::new(usable_w, usable_h);
    // A plate larger than the paper is printed marker by marker instead, as any other body.
    let plates: Vec<Plate<'_>> = plates(app)
        .into_iter()
        .filter(|p| p.width_mm <= usable_w && p.height_mm + LABELS_MM <= usable_h)
        .collect();
    let on_plates: Vec<&str> = plates
        .iter()
        .flat_map(|p| p.markers.iter().map(|(m, _)| m.name.as_str()))
        .collect();
    for plate in &plates {
        let (w, h) = (plate.width_mm, plate.height_mm + LABELS_MM);
        let ([x, y], next_page) = shelves.place(w, h);
        if next_page {
            pages.push(std::mem::replace(&mut page, new_page(pw, ph)));
        }
        for (m, [left, top]) in &plate.markers {
            let p = pattern(app, m.family, m.id)?;
            page.items.push(Item {
                id: format!("marker:{}", m.name),
                blocks: pattern_blocks(&p, x + left, y + top, m.edge_mm),
                labels: Vec::new(),
            });
        }
        let mut families: Vec<String> = Vec::new();
        for (m, _) in &plate.markers {
            let f = family_label(app, m.family);
            if !families.contains(&f) {
                families.push(f);
            }
        }
        page.items.push(Item {
            id: format!("plate:{}", plate.body),
            blocks: Vec::new(),
            labels: vec![
                (x, y + plate.height_mm + LABEL_MM, 3.5, plate.body.clone()),
                (
                    x,
                    y + plate.height_mm + 2.0 * LABEL_MM + 0.5,
                    2.8,
                    format!(
                        "one plate: {} markers of {}, as laid out on the body; keep it flat",
                        plate.markers.len(),
                        families.join(", ")
                    ),
                ),
            ],
        });
        shelves.advance(w, h);
    }
    for m in app
        .markers
        .iter()
        .filter(|m| !on_plates.contains(&m.name.as_str()))
    {
        let p = pattern(app, m.family, m.id)?;
        let quiet = QUIET_CELLS * m.edge_mm / p.cells() as f64;
        let w = m.edge_mm + 2.0 * quiet;
        let h = w + LABELS_MM;
        let label_w = 2.0 * LABEL_MM * 0.5 * 30.0; // room for the label's ~30 characters
        let cell_w = w.max(label_w.min(usable_w));
        if w > usable_w || h > usable_h {
            anyhow::bail!(
                "marker {:?} ({} mm with its quiet zone) does not fit on {paper:?} paper ({usable_w:.0} x {usable_h:.0} mm printable): use --paper a3 or a smaller edge_mm",
                m.name,
                w.ceil()
            );
        }
        let ([x, y], next_page) = shelves.place(cell_w, h);
        if next_page {
            pages.push(std::mem::replace(&mut page, new_page(pw, ph)));
        }
        let (mx, my) = (x + quiet, y + quiet);
        page.items.push(Item {
            id: format!("marker:{}", m.name),
            blocks: pattern_blocks(&p, mx, my, m.edge_mm),
            labels: vec![
                (x, y + w + LABEL_MM, 3.5, m.name.clone()),
                (
                    x,
                    y + w + 2.0 * LABEL_MM + 0.5,
                    2.8,
                    format!(
                        "{} id {}, {} mm",
                        family_label(app, m.family),
                        m.id,
                        m.edge_mm
                    ),
                ),
            ],
        });
        shelves.advance(cell_w, h);
    }
    if page.items.len() > 1 {
        pages.push(page);
    }
    {
        let b = app
            .camera_calibration_board
            .as_ref()
            .unwrap_or(&SERVER_DEFAULT_BOARD);
        let bw = f64::from(b.squares_x) * b.square_mm;
        let bh = f64::from(b.squares_y) * b.square_mm + 3.0 * LABEL_MM;
        // Portrait or landscape, whichever takes the board.
        let (w, h) = if bw <= usable_w && bh <= usable_h {
            (pw, ph)
        } else {
            (ph, pw)
        };
        if bw > w - 2.0 * MARGIN_MM || bh > h - 2.0 * MARGIN_MM - FOOTER_MM {
            anyhow::bail!(
                "the ChArUco board ({bw:.0} x {bh:.0} mm) does not fit on {paper:?} paper in either orientation: use --paper a3"
            );
        }
        let mut board_page = new_page(w, h);
        board_page
            .items
            .push(charuco_item(b, MARGIN_MM, MARGIN_MM)?);
        pages.push(board_page);
    }
    Ok(Sheet { pages })
}

fn escape(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// One SVG document per page (user units mm, so a viewer's "actual size" is the true size).
pub fn to_svg(sheet: &Sheet) -> Vec<String> {
    sheet
        .pages
        .iter()
        .map(|page| {
            let mut s = String::new();
            let _ = writeln!(
                s,
                r#"<?xml version="1.0" encoding="UTF-8"?>
<svg xmlns="http://www.w3.org/2000/svg" width="{w}mm" height="{h}mm" viewBox="0 0 {w} {h}">
<rect x="0" y="0" width="{w}" height="{h}" fill="white"/>"#,
                w = page.width_mm,
                h = page.height_mm
            );
            for item in &page.items {
                let _ = writeln!(s, r#"<g id="{}" fill="black">"#, escape(&item.id));
                for b in &item.blocks {
                    let _ = writeln!(
                        s,
                        r#"<rect x="{:.4}" y="{:.4}" width="{:.4}" height="{:.4}"/>"#,
                        b.x_mm, b.y_mm, b.w_mm, b.h_mm
                    );
                }
                for (x, y, size, text) in &item.labels {
                    let _ = writeln!(
                        s,
                        r#"<text x="{x:.3}" y="{y:.3}" font-family="Helvetica, Arial, sans-serif" font-size="{size}">{}</text>"#,
                        escape(text)
                    );
                }
                s.push_str("</g>\n");
            }
            s.push_str("</svg>\n");
            s
        })
        .collect()
}

const PT_PER_MM: f64 = 72.0 / 25.4;

/// Text as PDF's WinAnsi bytes (the standard fonts' encoding): non-Latin-1 characters as `?`.
fn win_ansi(text: &str) -> Vec<u8> {
    text.chars()
        .map(|c| u8::try_from(u32::from(c)).unwrap_or(b'?'))
        .collect()
}

/// A PDF with one page per sheet page; each item in a marked-content sequence tagged with its
/// index on the page (`/Item0`, `/Item1`, …) so a reader can tell the markers apart.
pub fn to_pdf(sheet: &Sheet) -> Vec<u8> {
    let mut pdf = Pdf::new();
    let catalog = Ref::new(1);
    let tree = Ref::new(2);
    let font = Ref::new(3);
    let mut next = 4;
    let mut page_refs = Vec::new();
    let font_name = Name(b"F1");
    for page in &sheet.pages {
        let (page_ref, content_ref) = (Ref::new(next), Ref::new(next + 1));
        next += 2;
        page_refs.push(page_ref);
        let (w, h) = (
            (page.width_mm * PT_PER_MM) as f32,
            (page.height_mm * PT_PER_MM) as f32,
        );
        let mut content = Content::new();
        // Millimetres from the top-left corner: scale, then flip y.
        let s = PT_PER_MM as f32;
        content.transform([s, 0.0, 0.0, -s, 0.0, h]);
        for (i, item) in page.items.iter().enumerate() {
            let tag = format!("Item{i}");
            content.begin_marked_content(Name(tag.as_bytes()));
            content.set_fill_gray(0.0);
            for b in &item.blocks {
                content.rect(b.x_mm as f32, b.y_mm as f32, b.w_mm as f32, b.h_mm as f32);
            }
            if !item.blocks.is_empty() {
                content.fill_nonzero();
            }
            for (x, y, size, text) in &item.labels {
                content.begin_text();
                // Undo the flip for glyphs.
                content.set_text_matrix([1.0, 0.0, 0.0, -1.0, *x as f32, *y as f32]);
                content.set_font(font_name, *size as f32);
                content.show(Str(&win_ansi(text)));
                content.end_text();
            }
            content.end_marked_content();
        }
        let mut p = pdf.page(page_ref);
        p.media_box(Rect::new(0.0, 0.0, w, h));
        p.parent(tree);
        p.contents(content_ref);
        p.resources().fonts().pair(font_name, font);
        p.finish();
        pdf.stream(content_ref, &content.finish());
    }
    pdf.catalog(catalog).pages(tree);
    pdf.pages(tree)
        .kids(page_refs.iter().copied())
        .count(page_refs.len() as i32);
    pdf.type1_font(font)
        .base_font(Name(b"Helvetica"))
        .encoding_predefined(Name(b"WinAnsiEncoding"));
    pdf.finish()
}

/// What a sheet is written as.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Svg,
    Pdf,
}

/// The format `out`'s extension asks for.
///
/// # Errors
/// Neither `.svg` nor `.pdf`.
pub fn format_of(out: &Path) -> anyhow::Result<Format> {
    match out
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .as_deref()
    {
        Some("pdf") => Ok(Format::Pdf),
        Some("svg") => Ok(Format::Svg),
        _ => anyhow::bail!("{}: give a file ending in .svg or .pdf", out.display()),
    }
}

/// Writes `sheet` to `out` (`.svg`: one file per page, `NAME-2.svg`… after the first; `.pdf`:
/// one file), each atomically; existing files are replaced only with `force`. Returns the
/// files written.
///
/// # Errors
/// Another extension, an existing file without `force`, or a failed write.
pub fn write(sheet: &Sheet, out: &Path, force: bool) -> anyhow::Result<Vec<PathBuf>> {
    let files: Vec<(PathBuf, Vec<u8>)> = match format_of(out)? {
        Format::Pdf => vec![(out.to_owned(), to_pdf(sheet))],
        Format::Svg => {
            let stem = out
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            to_svg(sheet)
                .into_iter()
                .enumerate()
                .map(|(i, text)| {
                    let path = if i == 0 {
                        out.to_owned()
                    } else {
                        out.with_file_name(format!("{stem}-{}.svg", i + 1))
                    };
                    (path, text.into_bytes())
                })
                .collect()
        }
    };
    if !force {
        if let Some((p, _)) = files.iter().find(|(p, _)| p.exists()) {
            anyhow::bail!(
                "{} exists: not replaced (give --force to replace it, or another --out)",
                p.display()
            );
        }
    }
    for (path, bytes) in &files {
        crate::camera_images::write_atomically(path, bytes)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(files.into_iter().map(|(p, _)| p).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A patient reference of two 40 mm markers side by side, `gap_mm` apart.
    fn two_marker_plate(gap_mm: f64) -> Application {
        let text = format!(
            r#"schema = 1
name = "plate"
coordinates = "LPS"

[[markers]]
name = "left"
family = "aruco_4x4_50"
id = 1
edge_mm = 40

[[markers]]
name = "right"
family = "aruco_4x4_50"
id = 2
edge_mm = 40

[[bodies]]
name = "reference"
kind = "patient_reference"
tracking = "drop"
markers = [
    {{ marker = "left", body_from_marker = {{}} }},
    {{ marker = "right", body_from_marker = {{ translation_mm = [{gap_mm}, 0, 0] }} }},
]
"#
        );
        surgnav_config::parse_str(&text, Path::new("plate.toml")).unwrap()
    }

    fn first_page_items(app: &Application) -> Vec<String> {
        layout(app, Paper::A4).unwrap().pages[0]
            .items
            .iter()
            .map(|i| i.id.clone())
            .collect()
    }

    #[test]
    fn a_plate_that_fits_is_one_piece_and_one_that_does_not_prints_marker_by_marker() {
        let items = first_page_items(&two_marker_plate(60.0));
        assert!(items.contains(&"plate:reference".to_owned()), "{items:?}");
        let sheet = layout(&two_marker_plate(60.0), Paper::A4).unwrap();
        let block_x = |name: &str| {
            let item = sheet.pages[0].items.iter().find(|i| i.id == name).unwrap();
            item.blocks.iter().map(|b| b.x_mm).fold(f64::MAX, f64::min)
        };
        // The black squares' left edges are the markers' offset apart.
        assert!((block_x("marker:right") - block_x("marker:left") - 60.0).abs() < 1e-9);
        // A label-only item writes in both formats.
        assert!(to_pdf(&sheet).starts_with(b"%PDF-"));
        assert!(to_svg(&sheet)[0].contains("one plate: 2 markers of aruco_4x4_50"));
        // 400 mm apart is wider than A4: two markers, each with its own label.
        let items = first_page_items(&two_marker_plate(400.0));
        assert!(!items.iter().any(|i| i.starts_with("plate:")), "{items:?}");
        assert!(
            items.contains(&"marker:left".to_owned()) && items.contains(&"marker:right".to_owned())
        );
    }

    #[test]
    fn the_default_board_is_the_one_the_server_calibrates_with() {
        let d = surgnav_engine::device_steps::DEFAULT_BOARD;
        let b = SERVER_DEFAULT_BOARD;
        assert_eq!(
            (d.squares_x, d.squares_y, d.square_mm, d.marker_mm, d.family),
            (b.squares_x, b.squares_y, b.square_mm, b.marker_mm, b.family)
        );
    }
}
