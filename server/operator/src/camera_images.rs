//! `surgnav calibrate camera`: a camera's intrinsics from a folder of photos of a chessboard or
//! ChArUco board (`surgnav_vision::image_calibration` does the work), written as the
//! calibration file `surgnav-hmd --intrinsics FILE` reads (`{"intrinsics": …, "distortion":
//! …}`; the headset sends those intrinsics with every frame, so the server uses them too).
//!
//! Every image in the folder with an image extension is offered, in name order; the ones that
//! cannot be used are listed with their reason. The file is written only for an accepted
//! calibration, atomically (temporary file, fsync, rename), and an existing file is replaced
//! only with `--force`.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::Serialize;
use surgnav_sequence::records::{DistortionRecord, IntrinsicsRecord, intrinsics_records};
use surgnav_vision::image_calibration::{
    CalibrationTarget, ImageCalibration, ImageCalibrationOptions, LensModel, NamedDetection,
    TargetDetector, calibrate_images, decode_gray,
};

/// Extensions read as images (lower case).
const IMAGE_EXTENSIONS: [&str; 9] = [
    "jpg", "jpeg", "png", "bmp", "tif", "tiff", "pgm", "ppm", "webp",
];

/// The file `surgnav-hmd --intrinsics` reads.
#[derive(Debug, Serialize)]
pub struct IntrinsicsFile {
    pub intrinsics: IntrinsicsRecord,
    pub distortion: DistortionRecord,
}

#[derive(Debug, Serialize)]
pub struct ViewReport {
    pub image: String,
    pub corners: usize,
    pub rms_px: f64,
    /// Angle between the board's normal and the camera axis.
    pub tilt_deg: f64,
    /// `camera_from_board` as OpenCV's rotation vector, radians (board frame as OpenCV's).
    pub camera_from_board_rotation_vector_rad: [f64; 3],
    pub camera_from_board_translation_mm: [f64; 3],
}

#[derive(Debug, Serialize)]
pub struct RefusedReport {
    pub image: String,
    pub reason: String,
}

#[derive(Debug, Serialize)]
pub struct CoverageReport {
    pub grid_cols: u32,
    pub grid_rows: u32,
    /// One string per grid row, `#` where corners fell, `.` where none did.
    pub cells: Vec<String>,
    pub fraction: f64,
    pub max_tilt_deg: f64,
    pub tilt_spread_deg: f64,
}

/// What `calibrate camera` reports (text, or JSON with `--json`).
#[derive(Debug, Serialize)]
pub struct CameraCalibrationReport {
    pub board: String,
    pub model: &'static str,
    pub fix_aspect_ratio: bool,
    pub intrinsics: IntrinsicsRecord,
    pub distortion: DistortionRecord,
    /// Standard deviations of `fx fy cx cy`, px.
    pub intrinsics_std_px: [f64; 4],
    pub rms_px: f64,
    pub views: Vec<ViewReport>,
    pub refused: Vec<RefusedReport>,
    pub coverage: CoverageReport,
    pub warnings: Vec<String>,
    /// The calibration file written, if any.
    pub written: Option<PathBuf>,
}

pub fn model_name(model: LensModel) -> &'static str {
    match model {
        LensModel::Pinhole => "pinhole",
        LensModel::RadialTangential4 => "radtan4",
        LensModel::RadialTangential5 => "radtan5",
        LensModel::Rational => "rational",
    }
}

/// The folder's image files, in name order.
///
/// # Errors
/// The folder cannot be read, or holds no image.
pub fn image_files(folder: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(folder)
        .with_context(|| format!("reading the image folder {}", folder.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_file()
                && p.extension()
                    .and_then(|e| e.to_str())
                    .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
        })
        .collect();
    files.sort();
    if files.is_empty() {
        anyhow::bail!(
            "{}: no image files ({})",
            folder.display(),
            IMAGE_EXTENSIONS.join(", ")
        );
    }
    Ok(files)
}

/// Detects the board in every image of `folder` and calibrates.
///
/// # Errors
/// An unreadable folder or board, or a refused calibration (the message lists the images
/// that could not be used and why).
pub fn calibrate_folder(
    folder: &Path,
    board_spec: &str,
    options: &ImageCalibrationOptions,
) -> anyhow::Result<CameraCalibrationReport> {
    let target: CalibrationTarget = board_spec.parse()?;
    let detector = TargetDetector::new(target)?;
    let mut detections: Vec<NamedDetection> = Vec::new();
    for path in image_files(folder)? {
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let detection = match std::fs::read(&path) {
            Ok(bytes) => decode_gray(&bytes).and_then(|image| detector.detect(&image.view())),
            Err(e) => Err(
                surgnav_vision::camera_calibration::CameraCalibrationError::OpenCv {
                    what: "reading the file",
                    message: e.to_string(),
                },
            ),
        };
        detections.push((name, detection));
    }
    let refused_before: Vec<String> = detections
        .iter()
        .filter_map(|(name, d)| d.as_ref().err().map(|e| format!("  {name}: {e}")))
        .collect();
    let total = detections.len();
    let calibration = calibrate_images(detections, options).map_err(|e| {
        let mut message = format!("camera calibration from {} refused: {e}", folder.display());
        if !refused_before.is_empty() {
            message.push_str(&format!(
                "\n{} of {total} images could not be used:\n{}",
                refused_before.len(),
                refused_before.join("\n")
            ));
        }
        anyhow::anyhow!(message)
    })?;
    Ok(report(board_spec, &calibration))
}

fn report(board: &str, c: &ImageCalibration) -> CameraCalibrationReport {
    let (intrinsics, distortion) = intrinsics_records(&c.intrinsics);
    let cols = c.coverage.grid_cols as usize;
    let cells = c
        .coverage
        .covered_cells
        .chunks(cols.max(1))
        .map(|row| row.iter().map(|&on| if on { '#' } else { '.' }).collect())
        .collect();
    CameraCalibrationReport {
        board: board.to_owned(),
        model: model_name(c.model),
        fix_aspect_ratio: c.fix_aspect_ratio,
        intrinsics,
        distortion,
        intrinsics_std_px: c.intrinsics_std_px,
        rms_px: c.rms_px,
        views: c
            .views
            .iter()
            .map(|v| {
                let r = v.camera_from_board.rotation.scaled_axis();
                let t = v.camera_from_board.translation.vector;
                ViewReport {
                    image: v.name.clone(),
                    corners: v.corners,
                    rms_px: v.rms_px,
                    tilt_deg: v.tilt_deg,
                    camera_from_board_rotation_vector_rad: [r.x, r.y, r.z],
                    camera_from_board_translation_mm: [t.x, t.y, t.z],
                }
            })
            .collect(),
        refused: c
            .refused
            .iter()
            .map(|r| RefusedReport {
                image: r.name.clone(),
                reason: r.reason.to_string(),
            })
            .collect(),
        coverage: CoverageReport {
            grid_cols: c.coverage.grid_cols,
            grid_rows: c.coverage.grid_rows,
            cells,
            fraction: c.coverage.fraction,
            max_tilt_deg: c.coverage.max_tilt_deg,
            tilt_spread_deg: c.coverage.tilt_spread_deg,
        },
        warnings: c.warnings.iter().map(ToString::to_string).collect(),
        written: None,
    }
}

/// Writes the calibration file atomically; an existing file only with `force`.
///
/// # Errors
/// The file exists (without `force`), or cannot be written.
pub fn write_intrinsics_file(
    path: &Path,
    report: &CameraCalibrationReport,
    force: bool,
) -> anyhow::Result<()> {
    if path.exists() && !force {
        anyhow::bail!(
            "{} exists: not replaced (give --force to replace it, or another --out)",
            path.display()
        );
    }
    let file = IntrinsicsFile {
        intrinsics: report.intrinsics.clone(),
        distortion: report.distortion.clone(),
    };
    let mut text = serde_json::to_string_pretty(&file)?;
    text.push('\n');
    write_atomically(path, text.as_bytes()).with_context(|| format!("writing {}", path.display()))
}

/// Writes `bytes` to `path` through a temporary file in the same folder (fsync, rename, folder
/// fsync): a reader sees the old file or the new one, never half of one.
///
/// # Errors
/// The folder cannot be written.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .ok_or_else(|| std::io::Error::new(std::io::ErrorKind::InvalidInput, "not a file name"))?;
    let temporary = dir.join(format!(
        ".{}.tmp-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let result = (|| -> std::io::Result<()> {
        let mut f = std::fs::File::create(&temporary)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&temporary, path)?;
        if let Ok(d) = std::fs::File::open(dir) {
            // Best effort: the rename is durable once the folder is synced.
            let _ = d.sync_all();
        }
        Ok(())
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&temporary);
    }
    result
}

impl CameraCalibrationReport {
    pub fn to_text(&self) -> String {
        let k = &self.intrinsics;
        let s = self.intrinsics_std_px;
        let mut out = format!(
            "camera calibration: {} images used, {} refused (board {}, model {}{})\n",
            self.views.len(),
            self.refused.len(),
            self.board,
            self.model,
            if self.fix_aspect_ratio {
                ", fx = fy"
            } else {
                ""
            }
        );
        out.push_str(&format!(
            "  image {}x{} px\n  fx {:.3} ± {:.3} px   fy {:.3} ± {:.3} px\n  cx {:.3} ± {:.3} px   cy {:.3} ± {:.3} px\n",
            k.width_px, k.height_px, k.fx_px, s[0], k.fy_px, s[1], k.cx_px, s[2], k.cy_px, s[3]
        ));
        match &self.distortion {
            DistortionRecord::None => out.push_str("  distortion: none\n"),
            DistortionRecord::RadialTangential { coefficients } => out.push_str(&format!(
                "  distortion (k1 k2 p1 p2 k3{}): {}\n",
                if coefficients.len() > 5 {
                    " k4 k5 k6"
                } else {
                    ""
                },
                coefficients
                    .iter()
                    .map(|c| format!("{c:.6}"))
                    .collect::<Vec<_>>()
                    .join(" ")
            )),
        }
        out.push_str(&format!("  reprojection RMS {:.3} px\n", self.rms_px));
        out.push_str("  views (RMS, tilt from face-on, board position in the camera):\n");
        for v in &self.views {
            let t = v.camera_from_board_translation_mm;
            out.push_str(&format!(
                "    {:<24} {:>3} corners  {:.3} px  tilt {:>5.1}°  at ({:.1}, {:.1}, {:.1}) mm\n",
                v.image, v.corners, v.rms_px, v.tilt_deg, t[0], t[1], t[2]
            ));
        }
        if !self.refused.is_empty() {
            out.push_str("  refused:\n");
            for r in &self.refused {
                out.push_str(&format!("    {}: {}\n", r.image, r.reason));
            }
        }
        let c = &self.coverage;
        out.push_str(&format!(
            "  coverage: {:.0}% of a {}x{} grid, largest tilt {:.1}°, tilt spread {:.1}°\n",
            c.fraction * 100.0,
            c.grid_cols,
            c.grid_rows,
            c.max_tilt_deg,
            c.tilt_spread_deg
        ));
        for row in &c.cells {
            out.push_str(&format!("    {row}\n"));
        }
        for w in &self.warnings {
            out.push_str(&format!("  WARNING: {w}\n"));
        }
        if let Some(path) = &self.written {
            out.push_str(&format!(
                "wrote {} (give it to surgnav-hmd --intrinsics {})\n",
                path.display(),
                path.display()
            ));
        }
        out
    }
}
