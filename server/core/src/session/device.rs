//! What the server keeps per headset (device), across sessions and restarts: the sessions it
//! joined, its cameras' accepted intrinsics, its accepted frame-to-pose time offset; and how
//! the device's own calibration steps (headset camera calibration, time offset) progress.
//!
//! Plain serialisable data: the server's device registry keeps one [`DeviceRecord`] per
//! device in `<state-dir>/devices/<device>.json`, `surgnav-proto` converts these to the wire.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::step::StepPhase;
use crate::camera::Intrinsics;

/// Version of the device file format.
pub const DEVICE_FILE_SCHEMA: u32 = 1;

/// Longest device id, in bytes.
pub const MAX_DEVICE_ID_BYTES: usize = 64;

/// A device id that cannot name a device.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DeviceIdError {
    #[error("missing (each headset names itself)")]
    Empty,
    #[error("{bytes} bytes long, more than {MAX_DEVICE_ID_BYTES}")]
    TooLong { bytes: usize },
    #[error("{id:?} holds {found:?}: use letters, digits, '-' and '_' only")]
    Character { id: String, found: char },
}

/// Checks a device id: 1 to [`MAX_DEVICE_ID_BYTES`] of `[A-Za-z0-9_-]`.
///
/// An id names the device's file (`devices/<id>.json`), its audit entries and its log lines,
/// and every id a peer invents adds a record: a bounded alphabet and length keep each file
/// name valid on every filesystem, with nothing to escape, and bound what a peer can make the
/// server keep.
pub fn check_device_id(id: &str) -> Result<(), DeviceIdError> {
    if id.is_empty() {
        return Err(DeviceIdError::Empty);
    }
    if id.len() > MAX_DEVICE_ID_BYTES {
        return Err(DeviceIdError::TooLong { bytes: id.len() });
    }
    match id
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || *c == '-' || *c == '_'))
    {
        Some(found) => Err(DeviceIdError::Character {
            id: id.to_owned(),
            found,
        }),
        None => Ok(()),
    }
}

/// One session a device joined.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SessionJoin {
    pub session_id: String,
    pub first_joined_unix_ms: u64,
    pub last_joined_unix_ms: u64,
    /// Times the device joined it, over all server runs.
    pub joins: u64,
}

/// How a camera's intrinsics were estimated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum IntrinsicsMethod {
    /// ChArUco board views from the live stream, OpenCV `calibrateCameraCharuco`.
    Charuco,
}

impl IntrinsicsMethod {
    pub fn name(self) -> &'static str {
        match self {
            IntrinsicsMethod::Charuco => "charuco",
        }
    }
}

/// Accepted intrinsics of one camera of a device: used for its frames instead of the
/// intrinsics the headset announces.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraIntrinsicsRecord {
    pub camera_id: u32,
    pub intrinsics: Intrinsics,
    pub method: IntrinsicsMethod,
    /// The board it was estimated on, in words (`7x5 squares of 30 mm, ArUco 4x4_50`).
    pub board: String,
    pub reprojection_rms_px: f64,
    pub views_used: u32,
    /// Standard deviations of `fx fy cx cy`, px.
    pub intrinsics_std_px: [f64; 4],
    /// What the headset announced at the time, and how far it was off:
    /// `(announced − estimated) / estimated`, percent; announced minus estimated, px.
    pub announced: Intrinsics,
    pub announced_focal_error_pct: [f64; 2],
    pub announced_principal_point_error_px: [f64; 2],
    pub estimated_unix_ms: u64,
    pub accepted_unix_ms: u64,
}

/// The accepted frame-to-pose time offset: the pose a frame is stamped with at `t` is the
/// camera's pose at `t + offset` (positive: the pose is late).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TimeOffsetRecord {
    pub offset_ms: f64,
    pub uncertainty_ms: f64,
    /// RMS scatter of the static body's world points at the estimate, and without it, mm.
    pub residual_rms_mm: f64,
    pub uncompensated_residual_rms_mm: f64,
    pub rms_speed_mm_per_s: f64,
    pub samples_used: u32,
    /// The static body it was estimated on.
    pub body_id: String,
    pub estimated_unix_ms: u64,
    pub accepted_unix_ms: u64,
}

impl TimeOffsetRecord {
    pub fn offset_ns(&self) -> i64 {
        (self.offset_ms * 1e6).round() as i64
    }
}

/// Everything kept for one device.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DeviceRecord {
    pub schema: u32,
    pub device_id: String,
    /// Every session the device joined, by id.
    pub sessions: BTreeMap<String, SessionJoin>,
    /// The session it joined last (where it resumes when it names none).
    pub last_session: Option<String>,
    /// Accepted intrinsics per camera id.
    pub cameras: BTreeMap<u32, CameraIntrinsicsRecord>,
    pub time_offset: Option<TimeOffsetRecord>,
}

impl DeviceRecord {
    pub fn empty(device_id: &str) -> Self {
        Self {
            schema: DEVICE_FILE_SCHEMA,
            device_id: device_id.to_owned(),
            sessions: BTreeMap::new(),
            last_session: None,
            cameras: BTreeMap::new(),
            time_offset: None,
        }
    }

    /// Notes a join of `session_id`; returns whether the device had joined it before.
    pub fn join(&mut self, session_id: &str, unix_ms: u64) -> bool {
        self.last_session = Some(session_id.to_owned());
        match self.sessions.get_mut(session_id) {
            Some(join) => {
                join.last_joined_unix_ms = unix_ms;
                join.joins += 1;
                true
            }
            None => {
                self.sessions.insert(
                    session_id.to_owned(),
                    SessionJoin {
                        session_id: session_id.to_owned(),
                        first_joined_unix_ms: unix_ms,
                        last_joined_unix_ms: unix_ms,
                        joins: 1,
                    },
                );
                false
            }
        }
    }
}

/// A view the collector refused and why.
#[derive(Debug, Clone, PartialEq)]
pub struct RefusedView {
    pub frame_sequence: u64,
    pub reason: String,
}

/// Progress of a headset camera calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraCalibrationStatus {
    pub calibration_id: String,
    pub device_id: String,
    pub camera_id: u32,
    pub phase: StepPhase,
    pub frames_seen: u64,
    /// Frames in which the board was found with enough corners.
    pub views_accepted: u32,
    pub views_required: u32,
    /// Views refused by the collector (too few corners, too like another, wrong board…).
    pub views_refused: u32,
    /// The last few refusals, newest last.
    pub recent_refusals: Vec<RefusedView>,
    /// Row-major `grid_rows x grid_cols`: whether the board has covered the cell.
    pub covered_cells: Vec<bool>,
    pub grid_cols: u32,
    pub grid_rows: u32,
    pub coverage: f64,
    pub required_coverage: f64,
    /// Tilts still missing, by name (`left`, `right`, `up`, `down`, `frontal`).
    pub missing_tilts: Vec<String>,
    pub elapsed_s: f64,
    pub duration_s: f64,
    /// The estimate, once computed (pending, accepted or rejected).
    pub result: Option<CameraIntrinsicsRecord>,
}

/// A print-scale estimate from a multi-marker body's own geometry, waiting for the operator.
#[derive(Debug, Clone, PartialEq)]
pub struct PrintScaleEstimateRecord {
    pub body_id: String,
    pub scale: f64,
    pub uncertainty: f64,
    pub samples_used: u32,
    /// The markers it applies to (one body's markers share one print).
    pub markers: Vec<String>,
    /// `|scale − 1|` exceeds the warning threshold.
    pub warning: bool,
    pub warn_threshold_pct: f64,
}

/// Progress of a print-scale estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct PrintScaleStatus {
    pub estimate_id: String,
    pub device_id: String,
    pub session_id: String,
    pub body_id: String,
    pub phase: StepPhase,
    /// Frames with at least two of the body's markers measured.
    pub frames: u32,
    pub frames_required: u32,
    pub result: Option<PrintScaleEstimateRecord>,
}

/// Progress of a frame-to-pose time-offset estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct TimeOffsetStatus {
    pub estimate_id: String,
    pub device_id: String,
    pub body_id: String,
    pub phase: StepPhase,
    pub samples: u32,
    pub samples_required: u32,
    pub elapsed_s: f64,
    pub duration_s: f64,
    /// The estimate, once computed.
    pub result: Option<TimeOffsetRecord>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_record_remembers_the_sessions_it_joined() {
        let mut record = DeviceRecord::empty("hl2-a");
        assert!(!record.join("default", 10));
        assert!(record.join("default", 20));
        assert!(!record.join("or-2", 30));
        assert_eq!(record.last_session.as_deref(), Some("or-2"));
        let join = &record.sessions["default"];
        assert_eq!(
            (
                join.first_joined_unix_ms,
                join.last_joined_unix_ms,
                join.joins
            ),
            (10, 20, 2)
        );
    }

    /// Accepted calibrations come back from the device file bit for bit (serde_json's
    /// `float_roundtrip`: its default parser can be one ulp off).
    #[test]
    fn figures_read_back_from_json_exactly() {
        let mut state = 0x2545_f491_4f6c_dd1d_u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            // Millisecond-scale figures with every mantissa bit used.
            (state >> 11) as f64 / (1u64 << 53) as f64 * 40.0 - 20.0
        };
        for _ in 0..2000 {
            let record = TimeOffsetRecord {
                offset_ms: next(),
                uncertainty_ms: next(),
                residual_rms_mm: next(),
                uncompensated_residual_rms_mm: next(),
                rms_speed_mm_per_s: next() * 1e3,
                samples_used: 90,
                body_id: "head_reference".to_owned(),
                estimated_unix_ms: 1,
                accepted_unix_ms: 2,
            };
            let json = serde_json::to_string(&record).unwrap();
            let back: TimeOffsetRecord = serde_json::from_str(&json).unwrap();
            assert_eq!(back, record, "{json}");
        }
    }
}

#[cfg(test)]
mod device_id_tests {
    use super::*;

    #[test]
    fn device_ids_are_short_and_of_a_safe_alphabet() {
        for good in ["hl2-a", "ML2_03", "sim-0", &"x".repeat(MAX_DEVICE_ID_BYTES)] {
            assert_eq!(check_device_id(good), Ok(()), "{good}");
        }
        assert_eq!(check_device_id(""), Err(DeviceIdError::Empty));
        assert_eq!(
            check_device_id(&"x".repeat(MAX_DEVICE_ID_BYTES + 1)),
            Err(DeviceIdError::TooLong { bytes: 65 })
        );
        for (bad, found) in [
            ("../etc", '.'),
            ("hl2 a", ' '),
            ("hl2/a", '/'),
            ("hé", 'é'),
            ("a\n", '\n'),
        ] {
            assert!(
                matches!(check_device_id(bad), Err(DeviceIdError::Character { found: f, .. }) if f == found),
                "{bad:?}"
            );
        }
    }
}
