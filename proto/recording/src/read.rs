//! Reading a recording: [`RecordingReader`] streams any `Read` once, from the start, so it
//! reads a file that has no summary (one cut short by a crash) as well as a finished one, and
//! needs no memory beyond one chunk. Every problem is an error that says where; a file cut
//! short yields every message before the cut, then [`RecordingError::Truncated`].

use std::collections::{BTreeMap, HashMap};
use std::io::Read;

use bytes::Bytes;
use mcap::records::Record;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use prost::Message;
use surgnav_core::camera::{Distortion, Intrinsics, RadialTangential};
use surgnav_core::frame::{CameraFrame, FrameImage, ImageEncoding, PixelFormat, WorldTracking};

use crate::RecordingError;
use crate::schema::{ChannelKind, foxglove, records};

/// The largest record (and chunk, compressed or not) a reader accepts: far above any frame,
/// far below what a corrupt length could make it allocate.
pub const MAX_RECORD_BYTES: usize = 256 * 1024 * 1024;

/// How far a unit quaternion read back may be from norm 1 (a writer stores a normalised one;
/// this allows only rounding).
const QUATERNION_NORM_TOLERANCE: f64 = 1e-9;

/// A channel as the recording defines it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelInfo {
    pub id: u16,
    pub topic: String,
    pub schema_name: String,
    pub schema_encoding: String,
    pub message_encoding: String,
    /// What the channel carries, when it is one of a surgnav recording's.
    pub kind: Option<ChannelKind>,
    pub device: Option<String>,
    pub metadata: BTreeMap<String, String>,
    /// Messages read so far on it.
    pub messages: u64,
}

/// A camera frame read back, as the server received it, with the intrinsics it applied.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedFrame {
    pub device: String,
    pub frame: CameraFrame,
    pub intrinsics: Intrinsics,
}

/// One thing a recording holds, in file order.
// Frames are most of a recording's entries and each is moved once to its reader: boxing the
// largest variant would add an allocation per frame to save a copy of a few hundred bytes.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq)]
pub enum Entry {
    Frame(RecordedFrame),
    /// An encoded `surgnav.v1.TrackingUpdate`.
    Update {
        device: String,
        log_time_ns: u64,
        wire: Bytes,
    },
    /// An encoded `surgnav.v1.HeadPose`.
    HeadPose {
        device: String,
        log_time_ns: u64,
        wire: Bytes,
    },
    Session {
        log_time_ns: u64,
        record: serde_json::Value,
    },
    Dropped {
        log_time_ns: u64,
        records: u64,
        frames: u64,
        records_total: u64,
    },
    /// A message of any other channel (transforms, calibrations, timings, foreign ones).
    Message {
        channel: u16,
        log_time_ns: u64,
        data: Bytes,
    },
    Metadata {
        name: String,
        entries: BTreeMap<String, String>,
    },
    Attachment {
        name: String,
        media_type: String,
        data: Bytes,
    },
}

struct PendingImage {
    log_time_ns: u64,
    encoding: &'static str,
    data: Bytes,
}

/// Streams a recording's entries. After the first error it yields nothing more.
pub struct RecordingReader<R: Read> {
    source: R,
    reader: LinearReader,
    schemas: HashMap<u16, (String, String)>,
    channels: BTreeMap<u16, ChannelInfo>,
    pending: HashMap<String, PendingImage>,
    offset: u64,
    messages: u64,
    finished: bool,
}

impl<R: Read> RecordingReader<R> {
    pub fn new(source: R) -> Self {
        let options = LinearReaderOptions::default()
            .with_record_length_limit(MAX_RECORD_BYTES)
            .with_validate_chunk_crcs(true);
        Self {
            source,
            reader: LinearReader::new_with_options(options),
            schemas: HashMap::new(),
            channels: BTreeMap::new(),
            pending: HashMap::new(),
            offset: 0,
            messages: 0,
            finished: false,
        }
    }

    /// The channels defined so far (all of them once the reader is done).
    pub fn channels(&self) -> &BTreeMap<u16, ChannelInfo> {
        &self.channels
    }

    /// Messages read so far.
    pub fn messages_read(&self) -> u64 {
        self.messages
    }

    fn fail(&mut self, error: RecordingError) -> Option<Result<Entry, RecordingError>> {
        self.finished = true;
        Some(Err(error))
    }

    fn mcap_error(&self, error: mcap::McapError) -> RecordingError {
        match error {
            mcap::McapError::UnexpectedEof | mcap::McapError::UnexpectedEoc => {
                RecordingError::Truncated {
                    offset: self.offset,
                    messages: self.messages,
                }
            }
            mcap::McapError::BadMagic => RecordingError::NotMcap,
            other => RecordingError::Corrupt {
                offset: self.offset,
                message: other.to_string(),
            },
        }
    }

    fn record(&mut self, record: Record<'_>) -> Result<Option<Entry>, RecordingError> {
        match record {
            Record::Schema { header, .. } => {
                self.schemas
                    .insert(header.id, (header.name, header.encoding));
                Ok(None)
            }
            Record::Channel(channel) => {
                let (schema_name, schema_encoding) = self
                    .schemas
                    .get(&channel.schema_id)
                    .cloned()
                    .unwrap_or_default();
                let kind = channel
                    .metadata
                    .get("surgnav.kind")
                    .and_then(|k| ChannelKind::from_name(k));
                if let Some(kind) = kind
                    && (schema_name != kind.schema_name()
                        || schema_encoding != kind.schema_encoding())
                {
                    return Err(RecordingError::WrongSchema {
                        topic: channel.topic,
                        expected: kind.schema_name(),
                        actual: schema_name,
                        actual_encoding: schema_encoding,
                    });
                }
                let info = ChannelInfo {
                    id: channel.id,
                    device: channel.metadata.get("surgnav.device").cloned(),
                    topic: channel.topic,
                    schema_name,
                    schema_encoding,
                    message_encoding: channel.message_encoding,
                    kind,
                    metadata: channel.metadata,
                    messages: 0,
                };
                self.channels.insert(info.id, info);
                Ok(None)
            }
            Record::Message { header, data } => {
                self.messages += 1;
                let offset = self.offset;
                let channel = self.channels.get_mut(&header.channel_id).ok_or(
                    RecordingError::UnknownChannel {
                        channel_id: header.channel_id,
                        offset,
                    },
                )?;
                channel.messages += 1;
                let channel = channel.clone();
                self.message(
                    &channel,
                    header.sequence,
                    header.log_time,
                    Bytes::copy_from_slice(&data),
                )
            }
            Record::Metadata(m) => Ok(Some(Entry::Metadata {
                name: m.name,
                entries: m.metadata,
            })),
            Record::Attachment { header, data, .. } => Ok(Some(Entry::Attachment {
                name: header.name,
                media_type: header.media_type,
                data: Bytes::copy_from_slice(&data),
            })),
            _ => Ok(None),
        }
    }

    fn message(
        &mut self,
        channel: &ChannelInfo,
        sequence: u32,
        log_time_ns: u64,
        data: Bytes,
    ) -> Result<Option<Entry>, RecordingError> {
        let Some(kind) = channel.kind else {
            return Ok(Some(Entry::Message {
                channel: channel.id,
                log_time_ns,
                data,
            }));
        };
        let invalid = |message: String| RecordingError::Invalid {
            topic: channel.topic.clone(),
            sequence,
            message,
        };
        let decode_error = |schema: &'static str| {
            let topic = channel.topic.clone();
            move |e: prost::DecodeError| RecordingError::Decode {
                topic,
                sequence,
                schema,
                message: e.to_string(),
            }
        };
        let device = || {
            channel.device.clone().ok_or_else(|| {
                invalid("the channel names no device (metadata surgnav.device)".into())
            })
        };
        match kind {
            ChannelKind::CompressedImage => {
                let image = foxglove::CompressedImage::decode(data)
                    .map_err(decode_error(kind.schema_name()))?;
                let encoding = match image.format.as_str() {
                    "jpeg" => "jpeg",
                    "png" => "png",
                    other => {
                        return Err(invalid(format!(
                            "image format {other:?}: a surgnav frame is jpeg or png"
                        )));
                    }
                };
                self.pending.insert(
                    device()?,
                    PendingImage {
                        log_time_ns,
                        encoding,
                        data: image.data,
                    },
                );
                Ok(None)
            }
            ChannelKind::RawImage => {
                let image =
                    foxglove::RawImage::decode(data).map_err(decode_error(kind.schema_name()))?;
                self.pending.insert(
                    device()?,
                    PendingImage {
                        log_time_ns,
                        encoding: "raw",
                        data: image.data,
                    },
                );
                Ok(None)
            }
            ChannelKind::FrameInfo => {
                let info =
                    records::FrameInfo::decode(data).map_err(decode_error(kind.schema_name()))?;
                let device = device()?;
                let image = self
                    .pending
                    .remove(&device)
                    .filter(|p| p.log_time_ns == log_time_ns)
                    .ok_or_else(|| {
                        invalid(format!(
                            "frame {} has no image before it at the same time",
                            info.sequence
                        ))
                    })?;
                let frame = frame_from_info(info, image).map_err(invalid)?;
                Ok(Some(Entry::Frame(RecordedFrame {
                    device,
                    frame: frame.0,
                    intrinsics: frame.1,
                })))
            }
            ChannelKind::TrackingUpdate => Ok(Some(Entry::Update {
                device: device()?,
                log_time_ns,
                wire: data,
            })),
            ChannelKind::HeadPose => Ok(Some(Entry::HeadPose {
                device: device()?,
                log_time_ns,
                wire: data,
            })),
            ChannelKind::Session => {
                let record =
                    serde_json::from_slice(&data).map_err(|e| invalid(format!("not JSON: {e}")))?;
                Ok(Some(Entry::Session {
                    log_time_ns,
                    record,
                }))
            }
            ChannelKind::Dropped => {
                let d = records::Dropped::decode(data).map_err(decode_error(kind.schema_name()))?;
                Ok(Some(Entry::Dropped {
                    log_time_ns,
                    records: d.records,
                    frames: d.frames,
                    records_total: d.records_total,
                }))
            }
            ChannelKind::Calibration | ChannelKind::Transforms | ChannelKind::Timings => {
                Ok(Some(Entry::Message {
                    channel: channel.id,
                    log_time_ns,
                    data,
                }))
            }
        }
    }
}

pub(crate) fn isometry_from_record(p: &records::Pose) -> Result<Isometry3<f64>, String> {
    let values = [p.x_mm, p.y_mm, p.z_mm, p.qx, p.qy, p.qz, p.qw];
    if values.iter().any(|v| !v.is_finite()) {
        return Err("hmd_from_camera is not finite".into());
    }
    let q = Quaternion::new(p.qw, p.qx, p.qy, p.qz);
    if (q.norm() - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
        return Err(format!(
            "hmd_from_camera's rotation has norm {}, not 1",
            q.norm()
        ));
    }
    // Unchecked keeps the recorded components bit for bit (normalising again could change the
    // last bit, and a replay must see exactly what the pipeline saw).
    Ok(Isometry3::from_parts(
        Translation3::new(p.x_mm, p.y_mm, p.z_mm),
        UnitQuaternion::new_unchecked(q),
    ))
}

pub(crate) fn intrinsics_from_record(k: &records::Intrinsics) -> Result<Intrinsics, String> {
    let distortion = if k.distortion.is_empty() {
        Distortion::None
    } else {
        Distortion::RadialTangential(
            RadialTangential::from_opencv(&k.distortion).map_err(|e| format!("intrinsics: {e}"))?,
        )
    };
    Intrinsics::new(
        k.width_px,
        k.height_px,
        [k.fx_px, k.fy_px],
        [k.cx_px, k.cy_px],
        distortion,
    )
    .map_err(|e| format!("intrinsics: {e}"))
}

fn frame_from_info(
    info: records::FrameInfo,
    image: PendingImage,
) -> Result<(CameraFrame, Intrinsics), String> {
    // No pose: the headset had lost its world tracking for this frame.
    let (hmd_from_camera, world_tracking) = match info.hmd_from_camera.as_ref() {
        Some(pose) => (isometry_from_record(pose)?, WorldTracking::Tracked),
        None => (Isometry3::identity(), WorldTracking::Lost),
    };
    let intrinsics = intrinsics_from_record(
        info.intrinsics
            .as_ref()
            .ok_or("frame info has no intrinsics")?,
    )?;
    let format = match info.pixel_format.as_str() {
        "gray8" => PixelFormat::Gray8,
        "rgb8" => PixelFormat::Rgb8,
        "bgr8" => PixelFormat::Bgr8,
        "rgba8" => PixelFormat::Rgba8,
        "bgra8" => PixelFormat::Bgra8,
        "nv12" => PixelFormat::Nv12,
        other => return Err(format!("unknown pixel format {other:?}")),
    };
    let encoding = match (info.encoding.as_str(), image.encoding) {
        ("jpeg", "jpeg") => ImageEncoding::Jpeg,
        ("png", "png") => ImageEncoding::Png,
        ("raw", "raw") => ImageEncoding::Raw {
            stride_bytes: info.stride_bytes,
        },
        (said, found) => return Err(format!("frame info says {said:?}, its image is {found:?}")),
    };
    let image = FrameImage::new(format, encoding, info.width_px, info.height_px, image.data)
        .map_err(|e| format!("frame {}: {e}", info.sequence))?;
    let frame = CameraFrame {
        sequence: info.sequence,
        capture_time_ns: info.capture_time_ns,
        hmd_from_camera,
        camera_id: info.camera_id,
        intrinsics_override: info.intrinsics_from_frame.then_some(intrinsics),
        image,
        world_tracking,
    };
    Ok((frame, intrinsics))
}

/// Bytes asked of the source at a time when the reader's hint is smaller.
const READ_BLOCK: usize = 64 * 1024;

impl<R: Read> Iterator for RecordingReader<R> {
    type Item = Result<Entry, RecordingError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.finished {
            return None;
        }
        loop {
            let event = match self.reader.next_event() {
                None => {
                    self.finished = true;
                    return None;
                }
                Some(Err(e)) => {
                    let error = self.mcap_error(e);
                    return self.fail(error);
                }
                Some(Ok(event)) => event,
            };
            match event {
                LinearReadEvent::ReadRequest(need) => {
                    let want = need.clamp(READ_BLOCK.min(need.max(1)), MAX_RECORD_BYTES);
                    let buffer = self.reader.insert(want);
                    let read = loop {
                        match self.source.read(buffer) {
                            Ok(n) => break n,
                            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                            Err(source) => {
                                self.finished = true;
                                return Some(Err(RecordingError::Io {
                                    what: "reading the recording",
                                    source,
                                }));
                            }
                        }
                    };
                    self.reader.notify_read(read);
                    self.offset += read as u64;
                }
                LinearReadEvent::Record { data, opcode } => {
                    // Every length inside the record within the record, before the parser
                    // reserves what a prefix claims.
                    if let Err(message) = crate::lengths::check(opcode, data) {
                        let error = RecordingError::Corrupt {
                            offset: self.offset,
                            message,
                        };
                        return self.fail(error);
                    }
                    let parsed = mcap::parse_record(opcode, data).map(Record::into_owned);
                    let record = match parsed {
                        Ok(r) => r,
                        Err(e) => {
                            let error = self.mcap_error(e);
                            return self.fail(error);
                        }
                    };
                    match self.record(record) {
                        Ok(Some(entry)) => return Some(Ok(entry)),
                        Ok(None) => {}
                        Err(e) => return self.fail(e),
                    }
                }
            }
        }
    }
}

/// What [`summarise`] found: channels with their message counts, the metadata, attachments'
/// names, and how the file ended.
#[derive(Debug)]
pub struct RecordingSummary {
    pub channels: Vec<ChannelInfo>,
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    pub attachments: Vec<(String, String, usize)>,
    pub frames: u64,
    pub updates: u64,
    pub messages: u64,
    pub first_ns: Option<u64>,
    pub last_ns: Option<u64>,
    /// `Some` when the file could not be read to its end (a truncated file): everything before
    /// was counted.
    pub ended_with: Option<RecordingError>,
}

/// Reads a whole recording for its summary (`surgnav recording info`). A truncated or damaged
/// file still gives what comes before the damage, with the error in `ended_with`.
pub fn summarise<R: Read>(source: R) -> RecordingSummary {
    let mut reader = RecordingReader::new(source);
    let mut summary = RecordingSummary {
        channels: Vec::new(),
        metadata: Vec::new(),
        attachments: Vec::new(),
        frames: 0,
        updates: 0,
        messages: 0,
        first_ns: None,
        last_ns: None,
        ended_with: None,
    };
    let note = |t: u64, s: &mut RecordingSummary| {
        s.first_ns = Some(s.first_ns.map_or(t, |f| f.min(t)));
        s.last_ns = Some(s.last_ns.map_or(t, |l| l.max(t)));
    };
    for entry in reader.by_ref() {
        match entry {
            Ok(Entry::Frame(f)) => {
                summary.frames += 1;
                if let Ok(t) = u64::try_from(f.frame.capture_time_ns) {
                    note(t, &mut summary);
                }
            }
            Ok(Entry::Update { log_time_ns, .. }) => {
                summary.updates += 1;
                note(log_time_ns, &mut summary);
            }
            Ok(
                Entry::HeadPose { log_time_ns, .. }
                | Entry::Session { log_time_ns, .. }
                | Entry::Dropped { log_time_ns, .. }
                | Entry::Message { log_time_ns, .. },
            ) => note(log_time_ns, &mut summary),
            Ok(Entry::Metadata { name, entries }) => summary.metadata.push((name, entries)),
            Ok(Entry::Attachment {
                name,
                media_type,
                data,
            }) => summary.attachments.push((name, media_type, data.len())),
            Err(e) => summary.ended_with = Some(e),
        }
    }
    summary.messages = reader.messages_read();
    summary.channels = reader.channels().values().cloned().collect();
    summary
}
