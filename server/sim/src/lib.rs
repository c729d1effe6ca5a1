//! Synthetic headset camera: marker rendering with exact ground truth and a headset error model.
//!
//! A [`Scene`] (bodies carrying printed markers, each with a scripted [`motion::Motion`], the
//! wearer's head, a textured background) is rendered by a [`Simulator`] into [`SimFrame`]s: an
//! 8-bit grey image, what the headset would report with it (`hmd_from_camera`, intrinsics), and
//! the exact truth (the camera's and every body's pose, every marker's corners in pixels).
//! [`format::write_sequence`] writes a frame-sequence folder (`surgnav-sequence`); [`cli`] is the
//! `surgnav-server sim` command.
//!
//! Conventions: lengths mm, times ns (`i64`) at the API and s (`f64`) inside motions, transforms
//! `a_from_b`. Camera frame: OpenCV's (+x right, +y down, +z forward), pixel centres at integer
//! coordinates. Marker frame: OpenCV's ArUco object points — origin at the centre of the black
//! square, +x to the right and +y up on the printed marker, +z out of the printed face towards
//! the viewer; corners `(−s/2, s/2)`, `(s/2, s/2)`, `(s/2, −s/2)`, `(−s/2, −s/2)`, i.e. top-left,
//! top-right, bottom-right, bottom-left.
//!
//! **Invariant:** the ground truth never sees an error source; only what the headset reports and
//! what is printed do. **Invariant:** nothing reads a clock or the thread's RNG: a seed and a
//! frame index determine every byte.

pub mod board;
pub mod camera;
pub mod cli;
mod error;
pub mod format;
mod image;
pub mod markers;
pub mod motion;
mod render;
pub mod scene;
mod settings;
mod sim;

pub use error::SimError;
pub use image::GrayImage;
pub use scene::{ScenarioKind, ScenarioSettings, Scene, SceneBody, SceneMarker};
pub use settings::{HeadsetErrors, RenderSettings, SimSettings};
pub use sim::{
    BodyTruth, FrameTruth, MarkerTruth, Occluder, PLATE_MARGIN_FRACTION, QUIET_ZONE_CELLS,
    SimFrame, Simulator, reported_intrinsics,
};

/// What `sequence.json` records about a simulated sequence besides format and frame count:
/// settings (render, error model), true and reported intrinsics, and the scene (bodies with their
/// configured and printed marker sizes, true tool tips, motions, image-space placement).
pub fn sequence_details(
    sim: &Simulator,
) -> Result<serde_json::Map<String, serde_json::Value>, serde_json::Error> {
    use serde_json::{Value, json};
    let mut details = serde_json::Map::new();
    details.insert("seed".into(), json!(sim.settings().seed));
    details.insert("fps".into(), json!(sim.settings().fps));
    details.insert("settings".into(), serde_json::to_value(sim.settings())?);
    for (key, k) in [
        ("true_intrinsics", sim.true_intrinsics()),
        ("reported_intrinsics", sim.reported_intrinsics()),
    ] {
        let (i, d) = surgnav_sequence::records::intrinsics_records(k);
        details.insert(key.into(), json!({ "intrinsics": i, "distortion": d }));
    }
    let bodies: Vec<Value> = sim
        .scene()
        .bodies
        .iter()
        .enumerate()
        .map(|(b, body)| {
            let markers: Vec<Value> = body
                .markers
                .iter()
                .enumerate()
                .map(|(m, marker)| {
                    json!({
                        "name": marker.name,
                        "family": marker.family.config_name(),
                        "id": marker.id,
                        "configured_edge_mm": marker.edge_mm,
                        "printed_edge_mm": sim.printed_edge_mm(b, m),
                        "body_from_marker": surgnav_sequence::records::matrix_from_isometry(&marker.body_from_marker),
                    })
                })
                .collect();
            json!({
                "name": body.name,
                "markers": markers,
                "tip_in_body_mm": body.tip_in_body_mm.map(|t| [t.x, t.y, t.z]),
            })
        })
        .collect();
    details.insert("bodies".into(), Value::Array(bodies));
    details.insert(
        "hmd_from_image".into(),
        json!(
            sim.scene()
                .hmd_from_image
                .as_ref()
                .map(surgnav_sequence::records::matrix_from_isometry)
        ),
    );
    details.insert("scene".into(), serde_json::to_value(sim.scene())?);
    Ok(details)
}

/// Grey levels the renderer prints with (before illumination, blur and noise).
pub mod render_levels {
    pub use crate::render::{BACKGROUND, INK, OCCLUDER, PAPER, PLATE, PLATE_BACK};
}
