//! Writing a simulated run as a frame-sequence folder (`surgnav-sequence`'s `FORMAT.md`): the
//! frames the headset would send, and the ground truth beside them.

use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use nalgebra::Isometry3;
use serde::Serialize;
use surgnav_core::camera::Intrinsics;
use surgnav_sequence::records::{
    BodyRecord, FORMAT_NAME, FORMAT_VERSION, FrameRecord, GroundTruthRecord, MarkerRecord,
    OccluderRecord, SequenceRecord, intrinsics_records, matrix_from_isometry,
};

use crate::SimError;
use crate::sim::{FrameTruth, SimFrame, Simulator};

/// The frame's line of `frames.jsonl`.
pub fn frame_record(frame: &SimFrame, file: &str) -> FrameRecord {
    let (intrinsics, distortion) = intrinsics_records(&frame.reported_intrinsics);
    FrameRecord {
        index: frame.index,
        file: file.to_owned(),
        timestamp_ns: frame.capture_time_ns,
        intrinsics,
        distortion,
        hmd_from_camera: matrix_from_isometry(&frame.reported_hmd_from_camera),
    }
}

/// The frame's line of `ground_truth.jsonl`.
pub fn ground_truth_record(
    index: usize,
    timestamp_ns: i64,
    hmd_from_camera: &Isometry3<f64>,
    intrinsics: &Intrinsics,
    truth: &FrameTruth,
) -> GroundTruthRecord {
    let (k, d) = intrinsics_records(intrinsics);
    GroundTruthRecord {
        index,
        timestamp_ns,
        hmd_from_camera: matrix_from_isometry(hmd_from_camera),
        intrinsics: k,
        distortion: d,
        bodies: truth
            .bodies
            .iter()
            .map(|b| BodyRecord {
                name: b.name.clone(),
                hmd_from_body: matrix_from_isometry(&b.hmd_from_body),
                tip_mm: b.tip_mm.map(|p| [p.x, p.y, p.z]),
                label: b.label.clone(),
                markers: b
                    .markers
                    .iter()
                    .map(|m| MarkerRecord {
                        name: m.name.clone(),
                        family: m.family.config_name(),
                        id: m.id,
                        corners_px: m.corners_px,
                        corners_visible: m.corners_visible,
                    })
                    .collect(),
            })
            .collect(),
        occluders: truth
            .occluders
            .iter()
            .map(|o| OccluderRecord {
                center_px: o.center_px,
                radius_px: o.radius_px,
            })
            .collect(),
    }
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> SimError + '_ {
    move |source| SimError::Io {
        path: path.to_owned(),
        source,
    }
}

fn json_line<T: Serialize>(out: &mut impl Write, value: &T, path: &Path) -> Result<(), SimError> {
    serde_json::to_writer(&mut *out, value).map_err(|e| SimError::Encode {
        path: path.to_owned(),
        message: e.to_string(),
    })?;
    out.write_all(b"\n").map_err(io(path))
}

/// Writes every frame of `sim` to `dir` (created if needed): `sequence.json` with `details`,
/// `frames/NNNNNN.png`, `frames.jsonl`, `ground_truth.jsonl`. Returns the folder.
pub fn write_sequence(
    sim: &Simulator,
    details: serde_json::Map<String, serde_json::Value>,
    dir: &Path,
) -> Result<PathBuf, SimError> {
    let frames_dir = dir.join("frames");
    fs::create_dir_all(&frames_dir).map_err(io(&frames_dir))?;
    let sequence = SequenceRecord {
        format: FORMAT_NAME.to_owned(),
        version: FORMAT_VERSION,
        frame_count: sim.frame_count(),
        generator: Some(format!("surgnav-sim {}", env!("CARGO_PKG_VERSION"))),
        details,
    };
    let seq_path = dir.join("sequence.json");
    let text = serde_json::to_string_pretty(&sequence).map_err(|e| SimError::Encode {
        path: seq_path.clone(),
        message: e.to_string(),
    })?;
    fs::write(&seq_path, text + "\n").map_err(io(&seq_path))?;

    let frames_path = dir.join("frames.jsonl");
    let truth_path = dir.join("ground_truth.jsonl");
    let mut frames = BufWriter::new(fs::File::create(&frames_path).map_err(io(&frames_path))?);
    let mut truth = BufWriter::new(fs::File::create(&truth_path).map_err(io(&truth_path))?);
    for frame in sim.frames() {
        let file = format!("frames/{:06}.png", frame.index);
        let png_path = dir.join(&file);
        let png = frame.image.to_png().map_err(|e| SimError::Encode {
            path: png_path.clone(),
            message: e.to_string(),
        })?;
        fs::write(&png_path, png).map_err(io(&png_path))?;
        json_line(&mut frames, &frame_record(&frame, &file), &frames_path)?;
        let gt = ground_truth_record(
            frame.index,
            frame.capture_time_ns,
            &frame.true_hmd_from_camera,
            &frame.true_intrinsics,
            &frame.truth,
        );
        json_line(&mut truth, &gt, &truth_path)?;
    }
    frames.flush().map_err(io(&frames_path))?;
    truth.flush().map_err(io(&truth_path))?;
    Ok(dir.to_owned())
}
