use std::path::PathBuf;

/// Why a scene or a sequence cannot be built or written.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("marker id {id} is not in dictionary {family}")]
    UnknownMarkerId { family: String, id: u32 },
    #[error("the {family} is drawn from its codes (MarkerPattern::custom), not by family")]
    CustomFamily { family: String },
    #[error("OpenCV failed {what}: {message}")]
    OpenCv { what: String, message: String },
    #[error("invalid intrinsics: {0}")]
    Intrinsics(#[from] surgnav_core::camera::IntrinsicsError),
    #[error("scenario {scenario}: {reason}")]
    Scenario {
        scenario: &'static str,
        reason: String,
    },
    #[error("setting {name} = {value}: {reason}")]
    Setting {
        name: &'static str,
        value: String,
        reason: &'static str,
    },
    #[error("writing {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("encoding {path}: {message}")]
    Encode { path: PathBuf, message: String },
}
