//! Writing a recording: [`RecordingWriter`] over any `Write + Seek` (a buffered file, or memory
//! in tests). It does no IO of its own beyond writing to it, reads no clock (every time is an
//! argument), and never re-encodes a frame.

use std::collections::{BTreeMap, HashMap};
use std::io::{Seek, Write};

use nalgebra::Isometry3;
use prost::Message;
use surgnav_core::camera::{Distortion, Intrinsics};
use surgnav_core::frame::{CameraFrame, HeadPose, ImageEncoding, PixelFormat};
use surgnav_core::update::TrackingUpdate;

use crate::schema::{
    ChannelKind, DESCRIPTORS, SESSION_JSON_SCHEMA, descriptor_set_for, foxglove, records,
};
use crate::{FORMAT_VERSION, METADATA_NAME, PROFILE, RecordingError};

/// Millimetres per metre: Foxglove's transforms are in metres.
const MM_PER_M: f64 = 1000.0;

/// How chunks are cut. A chunk is closed when it holds `chunk_bytes` (uncompressed) or spans
/// `chunk_duration_ns` of log time, whichever comes first: a crash loses at most the open chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WriterOptions {
    pub chunk_bytes: u64,
    pub chunk_duration_ns: u64,
    /// zstd level; 0 is the library's default (3). Frames are JPEG already, so higher levels
    /// buy little.
    pub zstd_level: u32,
}

impl Default for WriterOptions {
    fn default() -> Self {
        Self {
            chunk_bytes: 4 * 1024 * 1024,
            chunk_duration_ns: 1_000_000_000,
            zstd_level: 1,
        }
    }
}

/// A protobuf message defined outside this crate (the wire protocol's `surgnav.v1`): its fully
/// qualified name and a descriptor set that declares it with its imports.
#[derive(Debug, Clone, Copy)]
pub struct WireSchema {
    pub name: &'static str,
    pub descriptor_set: &'static [u8],
}

/// One encoded message of a [`WireSchema`].
#[derive(Debug, Clone, Copy)]
pub struct WireMessage<'a> {
    pub schema: WireSchema,
    pub bytes: &'a [u8],
}

/// The application file a recording was made with, and its meshes, by SHA-256.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ApplicationRecord {
    pub path: String,
    pub sha256: String,
    /// `(path, sha256)` of each mesh it refers to.
    pub meshes: Vec<(String, String)>,
}

/// What a recording says about itself (its `surgnav` metadata record).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct RecordingMeta {
    /// The recording program and its version, e.g. `surgnav-server 0.1.0`.
    pub writer: String,
    pub case_id: Option<String>,
    pub application: Option<ApplicationRecord>,
    /// When recording began, ns since 1970.
    pub started_ns: i64,
    /// Anything else worth keeping (free text).
    pub extra: BTreeMap<String, String>,
}

/// Counts of what a writer wrote.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct WriterStats {
    pub messages: u64,
    pub frames: u64,
    pub updates: u64,
    /// Message payload bytes before compression.
    pub payload_bytes: u64,
    pub chunks_closed: u64,
}

/// Writes one recording. Call [`RecordingWriter::finish`] at the end: it writes the summary
/// (indexes, statistics) that lets a viewer seek; a file without it is still read linearly.
pub struct RecordingWriter<W: Write + Seek> {
    mcap: mcap::Writer<W>,
    schemas: HashMap<String, u16>,
    channels: HashMap<(Option<String>, ChannelKind), u16>,
    sequences: HashMap<u16, u32>,
    chunk_started_ns: Option<u64>,
    options: WriterOptions,
    stats: WriterStats,
}

fn log_time(what: &'static str, time_ns: i64) -> Result<u64, RecordingError> {
    u64::try_from(time_ns).map_err(|_| RecordingError::NegativeTime { what, time_ns })
}

fn timestamp(time_ns: u64) -> prost_types::Timestamp {
    // Both fit: u64 ns / 1e9 < 2^35, the remainder < 1e9.
    prost_types::Timestamp {
        seconds: (time_ns / 1_000_000_000) as i64,
        nanos: (time_ns % 1_000_000_000) as i32,
    }
}

/// The exact pose record: translation in mm and the unit quaternion as held.
pub(crate) fn pose_record(pose: &Isometry3<f64>) -> records::Pose {
    let t = pose.translation.vector;
    let q = pose.rotation.coords; // [i, j, k, w]
    records::Pose {
        x_mm: t.x,
        y_mm: t.y,
        z_mm: t.z,
        qx: q[0],
        qy: q[1],
        qz: q[2],
        qw: q[3],
    }
}

pub(crate) fn intrinsics_record(k: &Intrinsics) -> records::Intrinsics {
    let [fx_px, fy_px] = k.focal_px();
    let [cx_px, cy_px] = k.principal_point_px();
    records::Intrinsics {
        width_px: k.width_px(),
        height_px: k.height_px(),
        fx_px,
        fy_px,
        cx_px,
        cy_px,
        distortion: match k.distortion() {
            Distortion::None => Vec::new(),
            Distortion::RadialTangential(rt) => rt.to_opencv(),
        },
    }
}

pub(crate) fn pixel_format_name(format: PixelFormat) -> &'static str {
    match format {
        PixelFormat::Gray8 => "gray8",
        PixelFormat::Rgb8 => "rgb8",
        PixelFormat::Bgr8 => "bgr8",
        PixelFormat::Rgba8 => "rgba8",
        PixelFormat::Bgra8 => "bgra8",
        PixelFormat::Nv12 => "nv12",
    }
}

/// Foxglove's RawImage encoding name for a pixel format.
fn foxglove_raw_encoding(format: PixelFormat) -> &'static str {
    match format {
        PixelFormat::Gray8 => "mono8",
        PixelFormat::Rgb8 => "rgb8",
        PixelFormat::Bgr8 => "bgr8",
        PixelFormat::Rgba8 => "rgba8",
        PixelFormat::Bgra8 => "bgra8",
        PixelFormat::Nv12 => "nv12",
    }
}

fn transform(
    time_ns: u64,
    parent: &str,
    child: String,
    parent_from_child: &Isometry3<f64>,
) -> foxglove::FrameTransform {
    let t = parent_from_child.translation.vector / MM_PER_M;
    let q = parent_from_child.rotation.coords;
    foxglove::FrameTransform {
        timestamp: Some(timestamp(time_ns)),
        parent_frame_id: parent.to_string(),
        child_frame_id: child,
        translation: Some(foxglove::Vector3 {
            x: t.x,
            y: t.y,
            z: t.z,
        }),
        rotation: Some(foxglove::Quaternion {
            x: q[0],
            y: q[1],
            z: q[2],
            w: q[3],
        }),
    }
}

/// The frame id of a headset's camera.
pub fn camera_frame_id(device: &str) -> String {
    format!("{device}/Camera")
}

/// The frame id of a body, tip or image as seen by a headset.
pub fn frame_id(device: &str, name: &str) -> String {
    format!("{device}/{name}")
}

impl<W: Write + Seek> RecordingWriter<W> {
    /// Starts a recording: header, the `surgnav` metadata record.
    pub fn new(
        out: W,
        meta: &RecordingMeta,
        options: WriterOptions,
    ) -> Result<Self, RecordingError> {
        let mcap = mcap::WriteOptions::new()
            .profile(PROFILE)
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(options.zstd_level)
            // One thread: the recorder shares the machine with the pipeline.
            .compression_threads(0)
            .chunk_size(Some(options.chunk_bytes))
            .create(out)
            .map_err(RecordingError::mcap("starting the recording"))?;
        let mut writer = Self {
            mcap,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            sequences: HashMap::new(),
            chunk_started_ns: None,
            options,
            stats: WriterStats::default(),
        };
        writer.write_meta(meta)?;
        Ok(writer)
    }

    fn write_meta(&mut self, meta: &RecordingMeta) -> Result<(), RecordingError> {
        let mut entries = BTreeMap::new();
        entries.insert("format_version".into(), FORMAT_VERSION.to_string());
        entries.insert("writer".into(), meta.writer.clone());
        entries.insert("started_ns".into(), meta.started_ns.to_string());
        entries.insert("transforms_length_unit".into(), "m".into());
        entries.insert("surgnav_length_unit".into(), "mm".into());
        entries.insert(
            "frame_ids".into(),
            "world <device>, camera <device>/Camera, body <device>/<body>, tool tip <device>/<tool>Tip, registered image <device>/Image; parent B, child A is PLUS's AToB".into(),
        );
        if let Some(case) = &meta.case_id {
            entries.insert("case_id".into(), case.clone());
        }
        if let Some(app) = &meta.application {
            entries.insert("application_path".into(), app.path.clone());
            entries.insert("application_sha256".into(), app.sha256.clone());
            for (i, (path, sha)) in app.meshes.iter().enumerate() {
                entries.insert(format!("mesh.{i}.path"), path.clone());
                entries.insert(format!("mesh.{i}.sha256"), sha.clone());
            }
        }
        for (key, value) in &meta.extra {
            entries
                .entry(format!("extra.{key}"))
                .or_insert_with(|| value.clone());
        }
        self.mcap
            .write_metadata(&mcap::records::Metadata {
                name: METADATA_NAME.into(),
                metadata: entries,
            })
            .map_err(RecordingError::mcap("writing the recording's metadata"))
    }

    /// What was written so far.
    pub fn stats(&self) -> WriterStats {
        self.stats
    }

    fn schema_id(
        &mut self,
        name: &str,
        encoding: &str,
        descriptors: &[u8],
    ) -> Result<u16, RecordingError> {
        if let Some(id) = self.schemas.get(name) {
            return Ok(*id);
        }
        let data = if encoding == "protobuf" {
            descriptor_set_for(descriptors, name)?
        } else {
            descriptors.to_vec()
        };
        let id = self
            .mcap
            .add_schema(name, encoding, &data)
            .map_err(RecordingError::mcap("adding a schema"))?;
        self.schemas.insert(name.to_string(), id);
        Ok(id)
    }

    fn channel(
        &mut self,
        device: Option<&str>,
        kind: ChannelKind,
        wire: Option<WireSchema>,
    ) -> Result<u16, RecordingError> {
        let key = (device.map(str::to_string), kind);
        if let Some(id) = self.channels.get(&key) {
            return Ok(*id);
        }
        let descriptors: &[u8] = match (kind, wire) {
            (ChannelKind::Session, _) => SESSION_JSON_SCHEMA.as_bytes(),
            (_, Some(w)) => {
                if w.name != kind.schema_name() {
                    return Err(RecordingError::Schema {
                        name: w.name.to_string(),
                        message: format!("a {} channel needs {}", kind.name(), kind.schema_name()),
                    });
                }
                w.descriptor_set
            }
            (_, None) => DESCRIPTORS,
        };
        let schema = self.schema_id(kind.schema_name(), kind.schema_encoding(), descriptors)?;
        let mut metadata = BTreeMap::new();
        metadata.insert("surgnav.kind".to_string(), kind.name().to_string());
        if let Some(d) = device {
            metadata.insert("surgnav.device".to_string(), d.to_string());
        }
        match kind {
            ChannelKind::Transforms => {
                metadata.insert("unit".into(), "m".into());
            }
            ChannelKind::TrackingUpdate | ChannelKind::HeadPose | ChannelKind::FrameInfo => {
                metadata.insert("unit".into(), "mm".into());
            }
            _ => {}
        }
        let id = self
            .mcap
            .add_channel(
                schema,
                &kind.topic(device),
                kind.message_encoding(),
                &metadata,
            )
            .map_err(RecordingError::mcap("adding a channel"))?;
        self.channels.insert(key, id);
        Ok(id)
    }

    fn write(&mut self, channel: u16, time_ns: u64, data: &[u8]) -> Result<(), RecordingError> {
        if let Some(started) = self.chunk_started_ns
            && time_ns.abs_diff(started) >= self.options.chunk_duration_ns
        {
            self.flush()?;
        }
        let sequence = self.sequences.entry(channel).or_insert(0);
        *sequence = sequence.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: *sequence,
            log_time: time_ns,
            publish_time: time_ns,
        };
        self.mcap
            .write_to_known_channel(&header, data)
            .map_err(RecordingError::mcap("writing a message"))?;
        self.chunk_started_ns.get_or_insert(time_ns);
        self.stats.messages += 1;
        self.stats.payload_bytes += data.len() as u64;
        Ok(())
    }

    /// Closes the open chunk and flushes it to the output, so it survives a crash.
    pub fn flush(&mut self) -> Result<(), RecordingError> {
        if self.chunk_started_ns.take().is_some() {
            self.stats.chunks_closed += 1;
        }
        self.mcap
            .flush()
            .map_err(RecordingError::mcap("closing a chunk"))
    }

    /// A camera frame of `device` as received, with the intrinsics applied to it: its bytes on
    /// the image channel (JPEG and PNG unchanged as `CompressedImage`, raw as `RawImage`), its
    /// calibration, its exact `FrameInfo` and the camera's pose. Logged at its capture time.
    pub fn camera_frame(
        &mut self,
        device: &str,
        frame: &CameraFrame,
        intrinsics: &Intrinsics,
    ) -> Result<(), RecordingError> {
        let time_ns = log_time("a frame's capture time", frame.capture_time_ns)?;
        let image = &frame.image;
        let camera = camera_frame_id(device);
        let (encoding, stride_bytes) = match image.encoding() {
            ImageEncoding::Jpeg => ("jpeg", 0),
            ImageEncoding::Png => ("png", 0),
            ImageEncoding::Raw { stride_bytes } => ("raw", stride_bytes),
        };
        if encoding == "raw" {
            let msg = foxglove::RawImage {
                timestamp: Some(timestamp(time_ns)),
                frame_id: camera.clone(),
                width: image.width_px(),
                height: image.height_px(),
                encoding: foxglove_raw_encoding(image.format()).into(),
                step: stride_bytes,
                data: image.data().clone(),
            };
            let channel = self.channel(Some(device), ChannelKind::RawImage, None)?;
            self.write(channel, time_ns, &msg.encode_to_vec())?;
        } else {
            let msg = foxglove::CompressedImage {
                timestamp: Some(timestamp(time_ns)),
                frame_id: camera.clone(),
                data: image.data().clone(),
                format: encoding.into(),
            };
            let channel = self.channel(Some(device), ChannelKind::CompressedImage, None)?;
            self.write(channel, time_ns, &msg.encode_to_vec())?;
        }
        let info = records::FrameInfo {
            sequence: frame.sequence,
            capture_time_ns: frame.capture_time_ns,
            camera_id: frame.camera_id,
            // None for a frame without a world pose (its headset had lost world tracking).
            hmd_from_camera: frame.known_hmd_from_camera().map(pose_record),
            intrinsics: Some(intrinsics_record(intrinsics)),
            intrinsics_from_frame: frame.intrinsics_override.is_some(),
            pixel_format: pixel_format_name(image.format()).into(),
            encoding: encoding.into(),
            width_px: image.width_px(),
            height_px: image.height_px(),
            stride_bytes,
        };
        let channel = self.channel(Some(device), ChannelKind::FrameInfo, None)?;
        self.write(channel, time_ns, &info.encode_to_vec())?;

        let [fx, fy] = intrinsics.focal_px();
        let [cx, cy] = intrinsics.principal_point_px();
        let (model, d) = match intrinsics.distortion() {
            Distortion::None => ("plumb_bob", vec![0.0; 5]),
            Distortion::RadialTangential(rt) => {
                let d = rt.to_opencv();
                (
                    if d.len() == 8 {
                        "rational_polynomial"
                    } else {
                        "plumb_bob"
                    },
                    d,
                )
            }
        };
        let calibration = foxglove::CameraCalibration {
            timestamp: Some(timestamp(time_ns)),
            frame_id: camera.clone(),
            width: intrinsics.width_px(),
            height: intrinsics.height_px(),
            distortion_model: model.into(),
            d,
            k: vec![fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
            r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: vec![fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        };
        let channel = self.channel(Some(device), ChannelKind::Calibration, None)?;
        self.write(channel, time_ns, &calibration.encode_to_vec())?;

        if let Some(hmd_from_camera) = frame.known_hmd_from_camera() {
            let tf = foxglove::FrameTransforms {
                transforms: vec![transform(time_ns, device, camera, hmd_from_camera)],
            };
            let channel = self.channel(Some(device), ChannelKind::Transforms, None)?;
            self.write(channel, time_ns, &tf.encode_to_vec())?;
        }
        self.stats.frames += 1;
        Ok(())
    }

    /// The update the server answered a frame of `device` with: the wire message whole (which
    /// the caller encoded), every tracked body's, tip's and the registered image's pose as
    /// transforms (a lost one has none), and the stage times. Logged at the frame's capture time.
    pub fn tracking_update(
        &mut self,
        device: &str,
        update: &TrackingUpdate,
        wire: WireMessage<'_>,
    ) -> Result<(), RecordingError> {
        let time_ns = log_time("an update's capture time", update.capture_time_ns)?;
        let channel = self.channel(Some(device), ChannelKind::TrackingUpdate, Some(wire.schema))?;
        self.write(channel, time_ns, wire.bytes)?;

        let mut transforms = Vec::new();
        for body in &update.bodies {
            if let Some(pose) = &body.hmd_from_body {
                transforms.push(transform(
                    time_ns,
                    device,
                    frame_id(device, &body.body_id),
                    pose,
                ));
            }
        }
        for tool in &update.tools {
            if let Some(pose) = &tool.hmd_from_tip {
                let name = format!("{}Tip", tool.tool_id);
                transforms.push(transform(time_ns, device, frame_id(device, &name), pose));
            }
        }
        if let Some(pose) = &update.hmd_from_image {
            transforms.push(transform(time_ns, device, frame_id(device, "Image"), pose));
        }
        if !transforms.is_empty() {
            let channel = self.channel(Some(device), ChannelKind::Transforms, None)?;
            self.write(
                channel,
                time_ns,
                &foxglove::FrameTransforms { transforms }.encode_to_vec(),
            )?;
        }
        let t = update.timings;
        let timings = records::StageTimings {
            frame_sequence: update.frame_sequence,
            decode_us: t.decode_us,
            detect_us: t.detect_us,
            pose_us: t.pose_us,
            track_us: t.track_us,
            total_us: t.total_us,
        };
        let channel = self.channel(Some(device), ChannelKind::Timings, None)?;
        self.write(channel, time_ns, &timings.encode_to_vec())?;
        self.stats.updates += 1;
        Ok(())
    }

    /// A head pose of `device` (the wire message, encoded by the caller), with its transform
    /// `D/Head`.
    pub fn head_pose(
        &mut self,
        device: &str,
        pose: &HeadPose,
        wire: WireMessage<'_>,
    ) -> Result<(), RecordingError> {
        let time_ns = log_time("a head pose's time", pose.timestamp_ns)?;
        let channel = self.channel(Some(device), ChannelKind::HeadPose, Some(wire.schema))?;
        self.write(channel, time_ns, wire.bytes)?;
        let tf = foxglove::FrameTransforms {
            transforms: vec![transform(
                time_ns,
                device,
                frame_id(device, "Head"),
                &pose.hmd_from_head,
            )],
        };
        let channel = self.channel(Some(device), ChannelKind::Transforms, None)?;
        self.write(channel, time_ns, &tf.encode_to_vec())
    }

    /// A session record (`kind`: calibration, capture, registration, verification,
    /// device_step, audit, ...) at server time `time_ns`.
    pub fn session_record(
        &mut self,
        time_ns: i64,
        kind: &str,
        session_id: Option<&str>,
        record: &serde_json::Value,
    ) -> Result<(), RecordingError> {
        let t = log_time("a session record's time", time_ns)?;
        let mut object = serde_json::Map::new();
        object.insert("kind".into(), kind.into());
        if let Some(id) = session_id {
            object.insert("session_id".into(), id.into());
        }
        object.insert("time_ns".into(), time_ns.into());
        object.insert("record".into(), record.clone());
        let bytes = serde_json::to_vec(&serde_json::Value::Object(object)).map_err(|e| {
            RecordingError::Schema {
                name: "surgnav.SessionRecord".into(),
                message: e.to_string(),
            }
        })?;
        let channel = self.channel(None, ChannelKind::Session, None)?;
        self.write(channel, t, &bytes)
    }

    /// Records the recorder dropped (queue full): `records` since the last such message, of
    /// which `frames` camera frames, `records_total` since the start.
    pub fn dropped(
        &mut self,
        time_ns: i64,
        records: u64,
        frames: u64,
        records_total: u64,
    ) -> Result<(), RecordingError> {
        let t = log_time("a drop report's time", time_ns)?;
        let msg = records::Dropped {
            records,
            frames,
            records_total,
        };
        let channel = self.channel(None, ChannelKind::Dropped, None)?;
        self.write(channel, t, &msg.encode_to_vec())
    }

    /// Attaches a file (e.g. the application file) to the recording.
    pub fn attach(
        &mut self,
        time_ns: i64,
        name: &str,
        media_type: &str,
        data: &[u8],
    ) -> Result<(), RecordingError> {
        let t = log_time("an attachment's time", time_ns)?;
        self.mcap
            .attach(&mcap::Attachment {
                log_time: t,
                create_time: t,
                name: name.into(),
                media_type: media_type.into(),
                data: std::borrow::Cow::Borrowed(data),
            })
            .map_err(RecordingError::mcap("attaching a file"))
    }

    /// Writes the summary (schemas, channels, statistics, chunk and attachment indexes) and the
    /// footer, and returns the output.
    pub fn finish(mut self) -> Result<(W, WriterStats), RecordingError> {
        if self.chunk_started_ns.take().is_some() {
            self.stats.chunks_closed += 1;
        }
        self.mcap
            .finish()
            .map_err(RecordingError::mcap("finishing the recording"))?;
        let stats = self.stats;
        Ok((self.mcap.into_inner(), stats))
    }

    /// The output, without a summary: what a crash leaves (for tests of that case).
    pub fn abandon(mut self) -> Result<W, RecordingError> {
        self.flush()?;
        Ok(self.mcap.into_inner())
    }
}
