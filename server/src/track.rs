//! The offline tracker, `surgnav-server track`: the live server's pipeline
//! run over a recorded frame-sequence folder (proto/sequence/FORMAT.md), so a
//! lab can track its own recordings and compare them with ground truth.
//!
//! Output: JSON lines, one per frame and configured body, in frame order:
//! `{"frame", "timestamp_ns", "body", "state", "age_s", "hmd_from_body",
//! "quality", "markers"}`. `hmd_from_body` is a 4x4 row-major matrix
//! (rows of 4, mm) or null when lost; `age_s` is null for a body never
//! seen; `markers` lists each detected marker with its refined corners (px,
//! OpenCV order). A frame that cannot be processed gives one line
//! `{"frame", "timestamp_ns", "error"}` and the next frame goes on.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use anyhow::Context;
use serde_json::{Value, json};
use surgnav_config::Application;
use surgnav_core::update::TrackingState;
use surgnav_sequence::records::matrix_from_isometry;
use surgnav_sequence::{RecordedFrame, load_camera_frame, read_frames};
use surgnav_vision::TrackerOptions;

use crate::pipeline::{Pipeline, PipelineOutput};

/// What a run did, for the closing message.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct TrackSummary {
    pub frames: usize,
    pub frames_failed: usize,
    /// Per configured body: frames in which it was tracked.
    pub tracked: Vec<(String, usize)>,
}

/// Tracks every frame of `frames_dir` and writes the JSON lines to `out`.
pub fn track(
    application: &Application,
    frames_dir: &Path,
    out: &Path,
) -> anyhow::Result<TrackSummary> {
    let frames = read_frames(frames_dir)?;
    let mut pipeline = Pipeline::new(application, TrackerOptions::default())?;
    let file = File::create(out).with_context(|| format!("creating {}", out.display()))?;
    let mut writer = BufWriter::new(file);
    let mut summary = TrackSummary {
        tracked: application
            .bodies
            .iter()
            .map(|b| (b.name.clone(), 0))
            .collect(),
        ..TrackSummary::default()
    };
    for recorded in &frames {
        summary.frames += 1;
        let lines = match process(&mut pipeline, recorded) {
            Ok(output) => {
                for body in &output.update.bodies {
                    if body.state == TrackingState::Tracked
                        && let Some((_, count)) =
                            summary.tracked.iter_mut().find(|(n, _)| n == &body.body_id)
                    {
                        *count += 1;
                    }
                }
                body_lines(recorded, &output)
            }
            Err(error) => {
                summary.frames_failed += 1;
                vec![json!({
                    "frame": recorded.index,
                    "timestamp_ns": recorded.timestamp_ns,
                    "error": format!("{error:#}"),
                })]
            }
        };
        for line in lines {
            serde_json::to_writer(&mut writer, &line)?;
            writer.write_all(b"\n")?;
        }
    }
    writer
        .flush()
        .with_context(|| format!("writing {}", out.display()))?;
    Ok(summary)
}

fn process(pipeline: &mut Pipeline, recorded: &RecordedFrame) -> anyhow::Result<PipelineOutput> {
    let frame = load_camera_frame(recorded)?;
    Ok(pipeline.process(&frame, &recorded.intrinsics)?)
}

fn body_lines(recorded: &RecordedFrame, output: &PipelineOutput) -> Vec<Value> {
    output
        .update
        .bodies
        .iter()
        .map(|body| {
            let (state, age_s) = match body.state {
                TrackingState::Tracked => ("tracked", Some(0.0)),
                TrackingState::Extended { age_s } => ("extended", Some(age_s)),
                TrackingState::Lost { age_s } => ("lost", age_s.is_finite().then_some(age_s)),
            };
            let markers: Vec<Value> = output
                .measurements
                .bodies
                .iter()
                .filter(|m| m.body == body.body_id)
                .flat_map(|m| &m.markers)
                .map(|m| json!({"marker": m.marker, "id": m.id, "corners_px": m.corners_px}))
                .collect();
            let q = &body.quality;
            json!({
                "frame": recorded.index,
                "timestamp_ns": recorded.timestamp_ns,
                "body": body.body_id,
                "state": state,
                "age_s": age_s,
                "hmd_from_body": body.hmd_from_body.as_ref().map(matrix_from_isometry),
                "quality": {
                    "reprojection_rms_px": q.reprojection_rms_px,
                    "position_sigma_mm": q.position_sigma_mm,
                    "rotation_sigma_deg": q.rotation_sigma_deg,
                    "markers_used": q.markers_used,
                    "corners_used": q.corners_used,
                },
                "markers": markers,
            })
        })
        .collect()
}
