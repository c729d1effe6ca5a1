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
//!
//! Over an MCAP recording ([`track_recording`]) the same lines come from one headset's
//! recorded frames (`frame` is the frame's sequence number), each with the intrinsics the server
//! applied to it live, and the new updates are compared with the recorded ones
//! ([`Comparison`]): the same version gives identical updates; a newer one, the pose
//! differences per body that a lab reviews.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::fs::File;
use std::io::{BufReader, BufWriter, Write};
use std::path::Path;

use anyhow::Context;
use serde_json::{Value, json};
use surgnav_config::Application;
use surgnav_core::update::{StageTimings, TrackingState, TrackingUpdate};
use surgnav_recording::schema::ChannelKind;
use surgnav_recording::{Entry, RecordingReader};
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
    /// Each tracked frame's stage times, in order.
    pub times: Vec<FrameTimes>,
}

/// Where one frame's time went, µs: `load` is reading and decoding its file (a folder's PNG;
/// 0 for a recording, whose frames come decoded from the file's chunks), the rest the
/// pipeline's own stages as it reports them in every update.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct FrameTimes {
    pub load_us: u64,
    pub timings: StageTimings,
}

impl TrackSummary {
    /// The stage times as a table: per stage its median, 90th and 99th percentile, maximum
    /// and mean over the frames, ms (nearest-rank percentiles).
    pub fn timings_table(&self) -> String {
        type Stage = (&'static str, fn(&FrameTimes) -> u64);
        let stages: [Stage; 6] = [
            ("load (file)", |t| t.load_us),
            ("decode", |t| t.timings.decode_us),
            ("detect", |t| t.timings.detect_us),
            ("pose", |t| t.timings.pose_us),
            ("track", |t| t.timings.track_us),
            ("pipeline total", |t| t.timings.total_us),
        ];
        let mut out = format!(
            "stage times over {} frames, ms\n  {:<16} {:>8} {:>8} {:>8} {:>8} {:>8}\n",
            self.times.len(),
            "stage",
            "p50",
            "p90",
            "p99",
            "max",
            "mean"
        );
        if self.times.is_empty() {
            return out;
        }
        for (name, of) in stages {
            let mut values: Vec<u64> = self.times.iter().map(of).collect();
            values.sort_unstable();
            let rank = |q: f64| {
                let index = ((q * values.len() as f64).ceil() as usize).clamp(1, values.len()) - 1;
                values[index] as f64 / 1000.0
            };
            let mean = values.iter().sum::<u64>() as f64 / values.len() as f64 / 1000.0;
            let _ = std::fmt::Write::write_fmt(
                &mut out,
                format_args!(
                    "  {name:<16} {:>8.2} {:>8.2} {:>8.2} {:>8.2} {mean:>8.2}\n",
                    rank(0.5),
                    rank(0.9),
                    rank(0.99),
                    rank(1.0),
                ),
            );
        }
        out
    }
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
            Ok((output, load_us)) => {
                count_tracked(&mut summary, &output.update);
                summary.times.push(FrameTimes {
                    load_us,
                    timings: output.update.timings,
                });
                body_lines(recorded.index as u64, recorded.timestamp_ns, &output)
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

/// The frame's output, and how long loading its file took (µs).
fn process(
    pipeline: &mut Pipeline,
    recorded: &RecordedFrame,
) -> anyhow::Result<(PipelineOutput, u64)> {
    let started = std::time::Instant::now();
    let frame = load_camera_frame(recorded)?;
    let load_us = u64::try_from(started.elapsed().as_micros()).unwrap_or(u64::MAX);
    Ok((pipeline.process(&frame, &recorded.intrinsics)?, load_us))
}

fn count_tracked(summary: &mut TrackSummary, update: &TrackingUpdate) {
    for body in &update.bodies {
        if body.state == TrackingState::Tracked
            && let Some((_, count)) = summary.tracked.iter_mut().find(|(n, _)| n == &body.body_id)
        {
            *count += 1;
        }
    }
}

/// How the replayed updates differ from the recorded ones. Stage times, server stamps and
/// drop counts are not compared (they measure the machine, not the result).
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Comparison {
    /// Frames whose recorded update was found and compared.
    pub compared: usize,
    /// Of which every body, tool tip and the registered image are identical.
    pub identical: usize,
    /// Frames replayed without a recorded update (the recorder dropped it, or the live
    /// pipeline refused the frame).
    pub without_recorded: usize,
    pub bodies: BTreeMap<String, BodyDifference>,
}

/// One body's differences over the compared frames.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct BodyDifference {
    /// Frames in which its state (tracked, extended, lost) differs.
    pub state_changed: usize,
    /// Largest differences where both have a pose.
    pub max_translation_mm: f64,
    pub max_rotation_deg: f64,
}

impl Comparison {
    fn note(&mut self, recorded: &TrackingUpdate, replayed: &TrackingUpdate) {
        self.compared += 1;
        let same = recorded.bodies == replayed.bodies
            && recorded.tools == replayed.tools
            && recorded.hmd_from_image == replayed.hmd_from_image;
        self.identical += usize::from(same);
        for body in &replayed.bodies {
            let difference = self.bodies.entry(body.body_id.clone()).or_default();
            let Some(before) = recorded.bodies.iter().find(|b| b.body_id == body.body_id) else {
                difference.state_changed += 1;
                continue;
            };
            if std::mem::discriminant(&before.state) != std::mem::discriminant(&body.state) {
                difference.state_changed += 1;
            }
            if let (Some(a), Some(b)) = (&before.hmd_from_body, &body.hmd_from_body) {
                let delta = a.inverse() * b;
                difference.max_translation_mm = difference
                    .max_translation_mm
                    .max(delta.translation.vector.norm());
                difference.max_rotation_deg = difference
                    .max_rotation_deg
                    .max(delta.rotation.angle().to_degrees());
            }
        }
    }

    pub fn to_text(&self) -> String {
        let mut text = format!(
            "compared with the recording: {} of {} updates identical",
            self.identical, self.compared
        );
        if self.without_recorded > 0 {
            let _ = write!(
                text,
                ", {} frames without a recorded update",
                self.without_recorded
            );
        }
        text.push('\n');
        for (body, d) in &self.bodies {
            let _ = writeln!(
                text,
                "  {body}: state differs in {} frames; pose differs by up to {:.6} mm, {:.6} deg",
                d.state_changed, d.max_translation_mm, d.max_rotation_deg
            );
        }
        text
    }
}

/// What [`track_recording`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordingReplay {
    pub device: String,
    pub summary: TrackSummary,
    pub comparison: Comparison,
    /// The replayed updates, as a headset would receive them, in frame order.
    pub updates: Vec<TrackingUpdate>,
}

/// The headsets whose camera frames a recording holds.
pub fn recorded_devices(recording: &Path) -> anyhow::Result<Vec<String>> {
    let file = File::open(recording).with_context(|| format!("opening {}", recording.display()))?;
    let summary = surgnav_recording::read::summarise(BufReader::new(file));
    if let Some(e) = summary.ended_with
        && summary.frames == 0
    {
        return Err(anyhow::anyhow!("{}: {e}", recording.display()));
    }
    let mut devices: Vec<String> = summary
        .channels
        .iter()
        .filter(|c| {
            matches!(
                c.kind,
                Some(ChannelKind::CompressedImage | ChannelKind::RawImage)
            )
        })
        .filter_map(|c| c.device.clone())
        .collect();
    devices.sort();
    devices.dedup();
    Ok(devices)
}

/// Tracks headset `device`'s frames of an MCAP recording (the only headset when `None`),
/// writes the same JSON lines as [`track`] to `out`, and compares the updates with the
/// recorded ones. A recording cut short is tracked up to the cut, and then the error is
/// returned.
pub fn track_recording(
    application: &Application,
    recording: &Path,
    device: Option<&str>,
    out: &Path,
) -> anyhow::Result<RecordingReplay> {
    let devices = recorded_devices(recording)?;
    let device = match (device, devices.as_slice()) {
        (Some(d), _) if devices.iter().any(|x| x == d) => d.to_string(),
        (Some(d), _) => anyhow::bail!(
            "{}: no frames of headset {d:?} (it has: {})",
            recording.display(),
            devices.join(", ")
        ),
        (None, [only]) => only.clone(),
        (None, []) => anyhow::bail!(
            "{}: the recording holds no camera frames",
            recording.display()
        ),
        (None, _) => anyhow::bail!(
            "{}: the recording holds several headsets ({}); choose one with --device",
            recording.display(),
            devices.join(", ")
        ),
    };
    let mut pipeline = Pipeline::new(application, TrackerOptions::default())?;
    let file = File::open(recording).with_context(|| format!("opening {}", recording.display()))?;
    let output = File::create(out).with_context(|| format!("creating {}", out.display()))?;
    let mut writer = BufWriter::new(output);
    let mut summary = TrackSummary {
        tracked: application
            .bodies
            .iter()
            .map(|b| (b.name.clone(), 0))
            .collect(),
        ..TrackSummary::default()
    };
    let mut recorded: BTreeMap<u64, TrackingUpdate> = BTreeMap::new();
    let mut replayed: Vec<TrackingUpdate> = Vec::new();
    let mut cut = None;
    for entry in RecordingReader::new(BufReader::new(file)) {
        let lines = match entry {
            Ok(Entry::Frame(frame)) if frame.device == device => {
                summary.frames += 1;
                let (sequence, time_ns) = (frame.frame.sequence, frame.frame.capture_time_ns);
                match pipeline.process(&frame.frame, &frame.intrinsics) {
                    Ok(output) => {
                        count_tracked(&mut summary, &output.update);
                        summary.times.push(FrameTimes {
                            load_us: 0,
                            timings: output.update.timings,
                        });
                        let lines = body_lines(sequence, time_ns, &output);
                        replayed.push(
                            crate::recording::as_received(&output.update)
                                .map_err(|e| anyhow::anyhow!("frame {sequence}: {e}"))?,
                        );
                        lines
                    }
                    Err(error) => {
                        summary.frames_failed += 1;
                        vec![json!({
                            "frame": sequence,
                            "timestamp_ns": time_ns,
                            "error": format!("{error:#}"),
                        })]
                    }
                }
            }
            Ok(Entry::Update {
                device: d, wire, ..
            }) if d == device => {
                let update = crate::recording::decode_update(&wire)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", recording.display()))?;
                recorded.insert(update.frame_sequence, update);
                Vec::new()
            }
            Ok(_) => Vec::new(),
            Err(e) => {
                cut = Some(e);
                break;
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
    let mut comparison = Comparison::default();
    for update in &replayed {
        match recorded.get(&update.frame_sequence) {
            Some(before) => comparison.note(before, update),
            None => comparison.without_recorded += 1,
        }
    }
    if let Some(e) = cut {
        return Err(anyhow::anyhow!(
            "{}: read up to a damaged or missing part ({} frames tracked): {e}",
            recording.display(),
            summary.frames
        ));
    }
    Ok(RecordingReplay {
        device,
        summary,
        comparison,
        updates: replayed,
    })
}

fn body_lines(frame: u64, timestamp_ns: i64, output: &PipelineOutput) -> Vec<Value> {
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
                "frame": frame,
                "timestamp_ns": timestamp_ns,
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

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
    use surgnav_core::update::{BodyUpdate, PoseQuality};

    fn update(bodies: Vec<(&str, Option<Isometry3<f64>>)>) -> TrackingUpdate {
        TrackingUpdate {
            frame_sequence: 7,
            capture_time_ns: 1,
            bodies: bodies
                .into_iter()
                .map(|(id, pose)| BodyUpdate {
                    body_id: id.into(),
                    state: if pose.is_some() {
                        TrackingState::Tracked
                    } else {
                        TrackingState::Lost { age_s: 0.5 }
                    },
                    hmd_from_body: pose,
                    quality: PoseQuality::default(),
                })
                .collect(),
            tools: Vec::new(),
            hmd_from_image: None,
            timings: StageTimings::default(),
            frames_dropped: 0,
            server_receive_ns: 0,
            server_send_ns: 0,
            camera_world_pose: Default::default(),
        }
    }

    #[test]
    fn identical_updates_count_as_identical_whatever_their_stage_times() {
        let pose = Isometry3::translation(10.0, 20.0, 300.0);
        let recorded = update(vec![("pointer", Some(pose))]);
        let mut replayed = recorded.clone();
        replayed.timings.total_us = 12_345;
        let mut comparison = Comparison::default();
        comparison.note(&recorded, &replayed);
        assert_eq!((comparison.compared, comparison.identical), (1, 1));
        assert!(
            comparison
                .to_text()
                .starts_with("compared with the recording: 1 of 1")
        );
    }

    #[test]
    fn a_newer_pipelines_differences_are_summarised_per_body() {
        let before = Isometry3::translation(10.0, 20.0, 300.0);
        let after = Isometry3::from_parts(
            Translation3::new(10.0, 21.0, 300.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 2f64.to_radians()),
        );
        let mut comparison = Comparison::default();
        comparison.note(
            &update(vec![("pointer", Some(before)), ("reference", Some(before))]),
            &update(vec![("pointer", Some(after)), ("reference", None)]),
        );
        assert_eq!((comparison.compared, comparison.identical), (1, 0));
        let pointer = &comparison.bodies["pointer"];
        assert_eq!(pointer.state_changed, 0);
        assert!(
            (pointer.max_translation_mm - 1.0).abs() < 1e-9,
            "{pointer:?}"
        );
        assert!((pointer.max_rotation_deg - 2.0).abs() < 1e-9, "{pointer:?}");
        assert_eq!(comparison.bodies["reference"].state_changed, 1);
        let text = comparison.to_text();
        assert!(text.contains("pointer: state differs in 0 frames; pose differs by up to 1.000000 mm, 2.000000 deg"), "{text}");
        assert!(
            text.contains("reference: state differs in 1 frames"),
            "{text}"
        );
    }

    #[test]
    fn the_timings_table_gives_each_stages_percentiles_over_the_frames() {
        // Detect times 1..=100 ms: p50 50, p90 90, p99 99, max 100, mean 50.5.
        let summary = TrackSummary {
            times: (1..=100u64)
                .map(|i| FrameTimes {
                    load_us: 2_000,
                    timings: StageTimings {
                        detect_us: i * 1000,
                        total_us: i * 1000 + 500,
                        ..StageTimings::default()
                    },
                })
                .collect(),
            ..TrackSummary::default()
        };
        let table = summary.timings_table();
        assert!(
            table.starts_with("stage times over 100 frames, ms"),
            "{table}"
        );
        let row = |stage: &str| -> Vec<f64> {
            let line = table
                .lines()
                .find(|l| l.trim_start().starts_with(stage))
                .unwrap();
            line[line.find(stage).unwrap() + stage.len()..]
                .split_whitespace()
                .map(|v| v.parse().unwrap())
                .collect()
        };
        assert_eq!(row("detect"), [50.0, 90.0, 99.0, 100.0, 50.5]);
        assert_eq!(row("load (file)"), [2.0, 2.0, 2.0, 2.0, 2.0]);
        assert_eq!(row("pipeline total"), [50.5, 90.5, 99.5, 100.5, 51.0]);
        assert!(
            TrackSummary::default()
                .timings_table()
                .contains("over 0 frames")
        );
    }
}
