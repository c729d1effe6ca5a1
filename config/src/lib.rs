//! Application configuration: one TOML file per surgical application.
//!
//! The file describes the markers, the rigid bodies that carry them, the tools and how their
//! tips are known, the preoperative models, landmarks, trajectories, incision lines and capture
//! durations (the paper's "configuration manager"). It is versioned (`schema = 1`) and strict:
//! an unknown key is an error, lengths, angles and durations carry their unit in the key name
//! (`_mm`, `_deg`, `_s`), relative paths are resolved against the file's directory, and every
//! problem is reported as `FILE:LINE:COL: key.path: message`. The program only reads this file;
//! results (calibrations, registrations) are written elsewhere, so the author's comments stay.
//!
//! [`load`] is the entry point; [`Application`] the validated result, with poses as
//! `nalgebra::Isometry3<f64>` in millimetres and image-space coordinates in LPS (see [`mesh`]).
//! The file format is documented in `config/README.md`.

mod diagnostic;
mod dictionary;
mod family;
mod landmarks_file;
pub mod mesh;
mod parse;
mod reader;
mod schema;
mod summary;

use std::path::Path;

use nalgebra::Point3;

pub use diagnostic::{ConfigError, Diagnostic};
pub use dictionary::{CUSTOM_BITS, CUSTOM_MAX_MARKERS, CustomDictionary};
pub use family::{CodeSet, CustomFamily, MarkerFamily};
pub use mesh::Convention;
pub use reader::pose_from_euler_deg;
pub use schema::{
    Application, BodyKind, BodyMarker, Capture, CharucoBoard, Colour, Cylinder, Hole, IncisionLine,
    Landmark, Marker, Material, Model, NudgeLimits, OpenIgtlink, RigidBody, SCHEMA_VERSION, Shaft,
    Tip, TipCalibration, Tool, TrackingPolicy, Trajectory, WearerPermissions,
};

/// Reads, parses strictly, validates and loads (meshes, landmarks file) the configuration at
/// `path`. Relative paths in it are resolved against `path`'s directory.
pub fn load(path: &Path) -> Result<Application, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
        path: path.to_owned(),
        source,
    })?;
    parse_str(&text, path)
}

/// Like [`load`], for text already in memory; `origin` is the path used in messages and to
/// resolve relative paths (it need not exist, but the files it names must).
pub fn parse_str(text: &str, origin: &Path) -> Result<Application, ConfigError> {
    parse::parse(text, origin)
}

/// Named points — landmarks, fiducials, pointer captures — from a file, as
/// labs export them: 3D Slicer markups (`.mrk.json`, `.fcsv`) or a plain
/// `.csv` (`name,x_mm,y_mm,z_mm`, coordinates in `csv_convention`).
/// Returned in LPS, millimetres, in file order; problems are located at the
/// file's line and column.
pub fn read_points(
    path: &Path,
    csv_convention: Convention,
) -> Result<Vec<(String, Point3<f64>)>, ConfigError> {
    use landmarks_file::LandmarksFileError as E;
    match landmarks_file::read(path, csv_convention) {
        Ok(points) => Ok(points
            .into_iter()
            .map(|p| (p.name, p.position_mm))
            .collect()),
        Err(E::Io(source)) => Err(ConfigError::Io {
            path: path.to_owned(),
            source,
        }),
        Err(E::Invalid(diagnostics)) => Err(ConfigError::Invalid { diagnostics }),
        Err(E::UnsupportedFormat) => Err(ConfigError::Invalid {
            diagnostics: vec![Diagnostic {
                file: path.to_owned(),
                line: 1,
                column: 1,
                key_path: String::new(),
                message: "unsupported point file: expected .mrk.json, .fcsv or .csv".into(),
            }],
        }),
    }
}
