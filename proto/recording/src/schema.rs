//! The recording's schemas: Foxglove's well-known messages and `surgnav.recording.v1`, compiled
//! at build time, their descriptor sets, and the channel kinds a recording holds.

use std::collections::{BTreeSet, HashMap};

use prost::Message;
use prost_types::{FileDescriptorProto, FileDescriptorSet};

use crate::RecordingError;

/// Foxglove's well-known schemas (package `foxglove`).
#[allow(clippy::all, clippy::pedantic, missing_docs)] // generated code
pub mod foxglove {
    include!(concat!(env!("OUT_DIR"), "/foxglove.rs"));
}

/// The recording's own messages (package `surgnav.recording.v1`).
#[allow(clippy::all, clippy::pedantic, missing_docs)] // generated code
pub mod records {
    include!(concat!(env!("OUT_DIR"), "/surgnav.recording.v1.rs"));
}

/// Every file this crate compiles, with `google/protobuf/timestamp.proto`.
pub const DESCRIPTORS: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/recording_descriptors.bin"));

/// The descriptor set that defines `message` (fully qualified, without a leading dot): the file
/// that declares it and, before it, every file it imports, transitively, as `protoc
/// --include_imports` writes it (what MCAP's protobuf profile asks for).
pub fn descriptor_set_for(all: &[u8], message: &str) -> Result<Vec<u8>, RecordingError> {
    let schema_error = |text: String| RecordingError::Schema {
        name: message.to_string(),
        message: text,
    };
    let set = FileDescriptorSet::decode(all).map_err(|e| schema_error(e.to_string()))?;
    let by_name: HashMap<&str, &FileDescriptorProto> =
        set.file.iter().map(|f| (f.name(), f)).collect();
    let declaring = set
        .file
        .iter()
        .find(|f| {
            f.message_type.iter().any(|m| {
                let package = f.package();
                let full = if package.is_empty() {
                    m.name().to_string()
                } else {
                    format!("{package}.{}", m.name())
                };
                full == message
            })
        })
        .ok_or_else(|| schema_error("no file of the descriptor set declares it".into()))?;
    let mut ordered: Vec<FileDescriptorProto> = Vec::new();
    let mut seen = BTreeSet::new();
    // Depth-first, dependencies before dependents; imports form a DAG (protox checked it).
    fn visit<'a>(
        file: &'a FileDescriptorProto,
        by_name: &HashMap<&str, &'a FileDescriptorProto>,
        seen: &mut BTreeSet<String>,
        ordered: &mut Vec<FileDescriptorProto>,
    ) -> Result<(), String> {
        if !seen.insert(file.name().to_string()) {
            return Ok(());
        }
        for dependency in &file.dependency {
            let dep = by_name.get(dependency.as_str()).ok_or_else(|| {
                format!(
                    "{} imports {dependency}, which is not in the set",
                    file.name()
                )
            })?;
            visit(dep, by_name, seen, ordered)?;
        }
        // Comments are for the source, not for a reader of the recording.
        let mut file = file.clone();
        file.source_code_info = None;
        ordered.push(file);
        Ok(())
    }
    visit(declaring, &by_name, &mut seen, &mut ordered).map_err(schema_error)?;
    Ok(FileDescriptorSet { file: ordered }.encode_to_vec())
}

/// What a channel of a surgnav recording carries. Its name is the channel's `surgnav.kind`
/// metadata, which the reader trusts over the topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ChannelKind {
    CompressedImage,
    RawImage,
    Calibration,
    FrameInfo,
    Transforms,
    TrackingUpdate,
    HeadPose,
    Timings,
    Session,
    Dropped,
}

impl ChannelKind {
    pub const ALL: [Self; 10] = [
        Self::CompressedImage,
        Self::RawImage,
        Self::Calibration,
        Self::FrameInfo,
        Self::Transforms,
        Self::TrackingUpdate,
        Self::HeadPose,
        Self::Timings,
        Self::Session,
        Self::Dropped,
    ];

    /// The channel's `surgnav.kind` metadata.
    pub fn name(self) -> &'static str {
        match self {
            Self::CompressedImage => "camera.image",
            Self::RawImage => "camera.raw_image",
            Self::Calibration => "camera.calibration",
            Self::FrameInfo => "camera.frame",
            Self::Transforms => "transforms",
            Self::TrackingUpdate => "tracking",
            Self::HeadPose => "head",
            Self::Timings => "timings",
            Self::Session => "session",
            Self::Dropped => "dropped",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == name)
    }

    /// The topic of this kind for headset `device` (`None` for the session-wide kinds).
    pub fn topic(self, device: Option<&str>) -> String {
        let suffix = match self {
            Self::CompressedImage | Self::RawImage => "camera/image",
            Self::Calibration => "camera/calibration",
            Self::FrameInfo => "camera/frame",
            Self::Transforms => "tf",
            Self::TrackingUpdate => "tracking",
            Self::HeadPose => "head",
            Self::Timings => "timings",
            Self::Session => return "/session".into(),
            Self::Dropped => return "/recorder/dropped".into(),
        };
        match device {
            Some(d) => format!("/{d}/{suffix}"),
            None => format!("/{suffix}"),
        }
    }

    /// The schema name a channel of this kind must have.
    pub fn schema_name(self) -> &'static str {
        match self {
            Self::CompressedImage => "foxglove.CompressedImage",
            Self::RawImage => "foxglove.RawImage",
            Self::Calibration => "foxglove.CameraCalibration",
            Self::FrameInfo => "surgnav.recording.v1.FrameInfo",
            Self::Transforms => "foxglove.FrameTransforms",
            Self::TrackingUpdate => "surgnav.v1.TrackingUpdate",
            Self::HeadPose => "surgnav.v1.HeadPose",
            Self::Timings => "surgnav.recording.v1.StageTimings",
            Self::Session => "surgnav.SessionRecord",
            Self::Dropped => "surgnav.recording.v1.Dropped",
        }
    }

    /// The schema's encoding (`protobuf`, or `jsonschema` for the session channel).
    pub fn schema_encoding(self) -> &'static str {
        match self {
            Self::Session => "jsonschema",
            _ => "protobuf",
        }
    }

    /// The channel's message encoding.
    pub fn message_encoding(self) -> &'static str {
        match self {
            Self::Session => "json",
            _ => "protobuf",
        }
    }

    /// Whether the channel belongs to one headset.
    pub fn per_device(self) -> bool {
        !matches!(self, Self::Session | Self::Dropped)
    }
}

/// The JSON Schema of the session channel's messages: `{"kind", "time_ns", "record"}`.
pub const SESSION_JSON_SCHEMA: &str = r#"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "surgnav.SessionRecord",
  "description": "A session's record as the server keeps it: a calibration, capture, registration, verification, device step or audit entry.",
  "type": "object",
  "properties": {
    "kind": {"type": "string", "description": "calibration, capture, registration, verification, device_step, audit, operator, ..."},
    "session_id": {"type": "string"},
    "time_ns": {"type": "integer", "description": "server time, ns since 1970"},
    "record": {"description": "the record, as the server's session files hold it"}
  },
  "required": ["kind", "time_ns", "record"]
}"#;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_schemas_descriptor_set_holds_its_file_after_its_imports() {
        let bytes = descriptor_set_for(DESCRIPTORS, "foxglove.FrameTransforms").unwrap();
        let set = FileDescriptorSet::decode(bytes.as_slice()).unwrap();
        let names: Vec<&str> = set.file.iter().map(|f| f.name()).collect();
        assert_eq!(names.last(), Some(&"foxglove/FrameTransforms.proto"));
        for needed in [
            "foxglove/FrameTransform.proto",
            "foxglove/Vector3.proto",
            "foxglove/Quaternion.proto",
            "google/protobuf/timestamp.proto",
        ] {
            assert!(names.contains(&needed), "{needed} missing from {names:?}");
        }
        let position = |n: &str| names.iter().position(|x| *x == n).unwrap();
        assert!(position("foxglove/Vector3.proto") < position("foxglove/FrameTransform.proto"));
        assert!(
            !names.contains(&"foxglove/RawImage.proto"),
            "unrelated files left in"
        );
    }

    #[test]
    fn an_undeclared_message_is_refused_by_name() {
        let error = descriptor_set_for(DESCRIPTORS, "foxglove.Nope").unwrap_err();
        assert!(
            matches!(error, RecordingError::Schema { ref name, .. } if name == "foxglove.Nope")
        );
    }

    #[test]
    fn every_kind_round_trips_its_name() {
        for kind in ChannelKind::ALL {
            assert_eq!(ChannelKind::from_name(kind.name()), Some(kind));
        }
    }
}
