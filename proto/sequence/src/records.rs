//! The lines of a frame-sequence folder (`FORMAT.md`) and their conversions to and from the
//! core's types. Written by the simulator and by recorders, read by the tracker and the replay
//! source: every record is `Serialize` and `Deserialize`.

use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};
use surgnav_core::camera::{Distortion, Intrinsics, RadialTangential};

/// Format name in `sequence.json`.
pub const FORMAT_NAME: &str = "surgnav-frame-sequence";
/// Format version in `sequence.json`.
pub const FORMAT_VERSION: u32 = 1;

/// A rigid transform as a 4x4 matrix, row-major (`m[row][col]`), translation in mm.
pub type Matrix4Record = [[f64; 4]; 4];

pub fn matrix_from_isometry(pose: &Isometry3<f64>) -> Matrix4Record {
    let m = pose.to_homogeneous();
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
}

/// The rigid transform a record holds; `None` if it is not rigid or not
/// finite (the core's one check, `geometry::rigid_from_row_major`).
pub fn isometry_from_matrix(m: &Matrix4Record) -> Option<Isometry3<f64>> {
    surgnav_core::geometry::rigid_from_row_major(&m.concat()).ok()
}

/// Pinhole intrinsics, px (pixel centres at integer coordinates).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IntrinsicsRecord {
    pub width_px: u32,
    pub height_px: u32,
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
}

/// Lens distortion.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "model", rename_all = "snake_case")]
pub enum DistortionRecord {
    None,
    /// OpenCV's coefficient vector: `k1 k2 p1 p2 k3` or `k1 k2 p1 p2 k3 k4 k5 k6`.
    RadialTangential {
        coefficients: Vec<f64>,
    },
}

pub fn intrinsics_records(k: &Intrinsics) -> (IntrinsicsRecord, DistortionRecord) {
    let [fx, fy] = k.focal_px();
    let [cx, cy] = k.principal_point_px();
    let d = match k.distortion() {
        Distortion::None => DistortionRecord::None,
        Distortion::RadialTangential(rt) => DistortionRecord::RadialTangential {
            coefficients: rt.to_opencv(),
        },
    };
    (
        IntrinsicsRecord {
            width_px: k.width_px(),
            height_px: k.height_px(),
            fx_px: fx,
            fy_px: fy,
            cx_px: cx,
            cy_px: cy,
        },
        d,
    )
}

pub fn intrinsics_from_records(
    k: &IntrinsicsRecord,
    d: &DistortionRecord,
) -> Result<Intrinsics, surgnav_core::camera::IntrinsicsError> {
    let distortion = match d {
        DistortionRecord::None => Distortion::None,
        DistortionRecord::RadialTangential { coefficients } => {
            Distortion::RadialTangential(RadialTangential::from_opencv(coefficients)?)
        }
    };
    Intrinsics::new(
        k.width_px,
        k.height_px,
        [k.fx_px, k.fy_px],
        [k.cx_px, k.cy_px],
        distortion,
    )
}

/// One line of `frames.jsonl`: what the headset sent with the frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameRecord {
    pub index: usize,
    /// Image path relative to the sequence folder (8-bit grey PNG).
    pub file: String,
    pub timestamp_ns: i64,
    pub intrinsics: IntrinsicsRecord,
    pub distortion: DistortionRecord,
    pub hmd_from_camera: Matrix4Record,
}

/// One line of `ground_truth.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroundTruthRecord {
    pub index: usize,
    pub timestamp_ns: i64,
    /// The camera's true pose.
    pub hmd_from_camera: Matrix4Record,
    /// The camera's true intrinsics.
    pub intrinsics: IntrinsicsRecord,
    pub distortion: DistortionRecord,
    pub bodies: Vec<BodyRecord>,
    #[serde(default)]
    pub occluders: Vec<OccluderRecord>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BodyRecord {
    pub name: String,
    pub hmd_from_body: Matrix4Record,
    /// Tool tip in the headset's world, mm.
    #[serde(default)]
    pub tip_mm: Option<[f64; 3]>,
    /// What the scripted motion is doing (landmark touched, calibrator hole, trajectory).
    #[serde(default)]
    pub label: Option<String>,
    pub markers: Vec<MarkerRecord>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MarkerRecord {
    pub name: String,
    /// Configuration name of the dictionary, e.g. `aruco_4x4_50`.
    pub family: String,
    pub id: u32,
    /// Top-left, top-right, bottom-right, bottom-left of the printed marker, px.
    pub corners_px: [[f64; 2]; 4],
    pub corners_visible: [bool; 4],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OccluderRecord {
    pub center_px: [f64; 2],
    pub radius_px: f64,
}

/// `sequence.json`: what made the sequence. Only `format`, `version` and `frame_count` are
/// required of a real recording; the rest describes a simulated one.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SequenceRecord {
    pub format: String,
    pub version: u32,
    pub frame_count: usize,
    #[serde(default)]
    pub generator: Option<String>,
    /// Everything else (scenario, seed, settings, error model, scene).
    #[serde(default, flatten)]
    pub details: serde_json::Map<String, serde_json::Value>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matrices_round_trip_and_refuse_non_rigid() {
        let pose = Isometry3::new(
            nalgebra::Vector3::new(1.0, -2.0, 300.0),
            nalgebra::Vector3::new(0.3, -0.2, 0.1),
        );
        let m = matrix_from_isometry(&pose);
        let back = isometry_from_matrix(&m).unwrap();
        assert!((back.to_homogeneous() - pose.to_homogeneous()).abs().max() < 1e-12);
        let mut scaled = m;
        scaled[0][0] *= 1.01;
        assert!(isometry_from_matrix(&scaled).is_none());
        let mut nan = m;
        nan[1][3] = f64::NAN;
        assert!(isometry_from_matrix(&nan).is_none());
    }
}
