//! Recordings from the operator's side: the server recorder's status as a report, and the
//! offline `recording` commands over MCAP files (`surgnav-recording`): what a file holds, and
//! conversion to and from frame-sequence folders (image files byte for byte).

use std::fmt::Write as _;
use std::fs::File;
use std::io::{BufReader, BufWriter};
use std::path::Path;

use serde::Serialize;
use surgnav_recording::read::summarise;
use surgnav_recording::schema::ChannelKind;
use surgnav_recording::{RecordingMeta, RecordingWriter, WriterOptions};

use crate::client::RecordingStatus;

#[derive(Debug, thiserror::Error)]
pub enum RecordingCommandError {
    #[error("{}: {source}", path.display())]
    Io {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {source}", path.display())]
    Recording {
        path: std::path::PathBuf,
        #[source]
        source: surgnav_recording::RecordingError,
    },
    #[error(transparent)]
    Folder(#[from] surgnav_recording::folder::FolderError),
    #[error("{}: no camera frames", path.display())]
    NoFrames { path: std::path::PathBuf },
    #[error("{}: several headsets ({devices}); choose one with --device", path.display())]
    SeveralDevices {
        path: std::path::PathBuf,
        devices: String,
    },
}

/// The recorder's status (`record start|stop|status`).
#[derive(Debug, Serialize)]
pub struct RecordingStatusReport {
    pub recording: bool,
    pub path: Option<String>,
    pub frames: u64,
    pub updates: u64,
    pub records_dropped: u64,
    pub frames_dropped: u64,
    pub bytes_written: u64,
    pub stopped: Option<String>,
    pub alarm: bool,
}

impl From<&RecordingStatus> for RecordingStatusReport {
    fn from(s: &RecordingStatus) -> Self {
        Self {
            recording: s.recording,
            path: s.path.clone(),
            frames: s.frames,
            updates: s.updates,
            records_dropped: s.records_dropped,
            frames_dropped: s.frames_dropped,
            bytes_written: s.bytes_written,
            stopped: s.stopped.clone(),
            alarm: s.alarm,
        }
    }
}

impl RecordingStatusReport {
    pub fn to_text(&self) -> String {
        let Some(path) = &self.path else {
            return "not recording (no recording yet)\n".to_owned();
        };
        let mut text = format!(
            "{} {path}: {} frames, {} updates, {} B",
            if self.recording {
                "recording to"
            } else {
                "not recording; last"
            },
            self.frames,
            self.updates,
            self.bytes_written
        );
        if self.records_dropped > 0 {
            let _ = write!(
                text,
                ", {} records dropped ({} frames) to keep up",
                self.records_dropped, self.frames_dropped
            );
        }
        text.push('\n');
        if let Some(stopped) = &self.stopped {
            let _ = writeln!(text, "{stopped}");
        }
        text
    }
}

/// One channel of a recording.
#[derive(Debug, Serialize)]
pub struct ChannelReport {
    pub topic: String,
    pub schema: String,
    pub encoding: String,
    pub messages: u64,
}

/// What a recording holds (`recording info`).
#[derive(Debug, Serialize)]
pub struct RecordingInfoReport {
    pub file: String,
    pub channels: Vec<ChannelReport>,
    pub metadata: Vec<(String, std::collections::BTreeMap<String, String>)>,
    pub attachments: Vec<(String, String, usize)>,
    pub frames: u64,
    pub updates: u64,
    pub messages: u64,
    pub duration_s: f64,
    /// Why reading stopped before the file's end (a cut or damaged file); `None`: complete.
    pub damaged: Option<String>,
}

impl RecordingInfoReport {
    pub fn to_text(&self) -> String {
        let mut text = format!(
            "{}: {} messages over {:.3} s ({} frames, {} updates)\n",
            self.file, self.messages, self.duration_s, self.frames, self.updates
        );
        for c in &self.channels {
            let _ = writeln!(
                text,
                "  {:<32} {:<34} {:>8} messages ({})",
                c.topic, c.schema, c.messages, c.encoding
            );
        }
        for (name, entries) in &self.metadata {
            let _ = writeln!(text, "metadata {name}:");
            for (k, v) in entries {
                let _ = writeln!(text, "  {k}: {v}");
            }
        }
        for (name, media_type, size) in &self.attachments {
            let _ = writeln!(text, "attachment {name} ({media_type}, {size} B)");
        }
        match &self.damaged {
            Some(e) => {
                let _ = writeln!(text, "read up to a damaged or missing part: {e}");
            }
            None => text.push_str("complete\n"),
        }
        text
    }
}

fn open(path: &Path) -> Result<BufReader<File>, RecordingCommandError> {
    File::open(path)
        .map(BufReader::new)
        .map_err(|source| RecordingCommandError::Io {
            path: path.to_path_buf(),
            source,
        })
}

/// Reads a recording whole for its report.
pub fn info(path: &Path) -> Result<RecordingInfoReport, RecordingCommandError> {
    let summary = summarise(open(path)?);
    let duration_s = match (summary.first_ns, summary.last_ns) {
        (Some(first), Some(last)) => last.saturating_sub(first) as f64 * 1e-9,
        _ => 0.0,
    };
    Ok(RecordingInfoReport {
        file: path.display().to_string(),
        channels: summary
            .channels
            .iter()
            .map(|c| ChannelReport {
                topic: c.topic.clone(),
                schema: c.schema_name.clone(),
                encoding: c.message_encoding.clone(),
                messages: c.messages,
            })
            .collect(),
        metadata: summary.metadata,
        attachments: summary.attachments,
        frames: summary.frames,
        updates: summary.updates,
        messages: summary.messages,
        duration_s,
        damaged: summary.ended_with.map(|e| e.to_string()),
    })
}

/// Writes one headset's frames of a recording as a new folder; returns the device and frames.
pub fn export(
    path: &Path,
    device: Option<&str>,
    out: &Path,
) -> Result<(String, usize), RecordingCommandError> {
    let device = match device {
        Some(d) => d.to_owned(),
        None => {
            let summary = summarise(open(path)?);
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
            devices.dedup();
            match devices.as_slice() {
                [only] => only.clone(),
                [] => {
                    return Err(RecordingCommandError::NoFrames {
                        path: path.to_path_buf(),
                    });
                }
                _ => {
                    return Err(RecordingCommandError::SeveralDevices {
                        path: path.to_path_buf(),
                        devices: devices.join(", "),
                    });
                }
            }
        }
    };
    let frames = surgnav_recording::folder::export_folder(open(path)?, &device, out)?;
    Ok((device, frames))
}

/// Writes a frame-sequence folder as a new recording of headset `device`; returns the frames.
pub fn import(folder: &Path, device: &str, out: &Path) -> Result<usize, RecordingCommandError> {
    let io = |source| RecordingCommandError::Io {
        path: out.to_path_buf(),
        source,
    };
    let recording = |source| RecordingCommandError::Recording {
        path: out.to_path_buf(),
        source,
    };
    let file = File::create_new(out).map_err(io)?;
    let meta = RecordingMeta {
        writer: format!("surgnav {} (recording import)", env!("CARGO_PKG_VERSION")),
        extra: [("source_folder".to_owned(), folder.display().to_string())].into(),
        ..RecordingMeta::default()
    };
    let mut writer = RecordingWriter::new(BufWriter::new(file), &meta, WriterOptions::default())
        .map_err(recording)?;
    let frames = surgnav_recording::folder::import_folder(folder, device, &mut writer)?;
    let (mut out_file, _) = writer.finish().map_err(recording)?;
    std::io::Write::flush(&mut out_file).map_err(io)?;
    Ok(frames)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn status(recording: bool, stopped: Option<&str>, alarm: bool) -> RecordingStatusReport {
        RecordingStatusReport::from(&RecordingStatus {
            recording,
            path: Some("/r/surgnav-1.mcap".into()),
            frames: 30,
            updates: 30,
            records_dropped: 0,
            frames_dropped: 0,
            bytes_written: 1000,
            stopped: stopped.map(str::to_owned),
            alarm,
        })
    }

    #[test]
    fn a_running_recording_names_its_file_and_counts() {
        assert_eq!(
            status(true, None, false).to_text(),
            "recording to /r/surgnav-1.mcap: 30 frames, 30 updates, 1000 B\n"
        );
    }

    #[test]
    fn a_recording_that_stopped_by_itself_says_why() {
        let text = status(
            false,
            Some("ALARM: the recording reached its disk budget of 10 B"),
            true,
        )
        .to_text();
        assert!(text.starts_with("not recording; last /r/surgnav-1.mcap"));
        assert!(text.contains("ALARM: the recording reached its disk budget"));
    }
}
