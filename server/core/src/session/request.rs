//! The session layer's requests as domain values, whoever sent them (the operator's gRPC
//! call or a wearer's headset command): `surgnav-proto` converts the wire forms, the
//! server's session hub serves them. A `session_id` of `""` names the server's default
//! session; `None` leaves a choice to the server (its default duration, the sending headset,
//! the application's pointer).

use super::record::Method;

/// Start a tool calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct StartCalibration {
    pub session_id: String,
    pub tool_id: String,
    pub method: Method,
    /// The calibrator hole, for [`Method::Calibrator`] only.
    pub hole: Option<String>,
    pub duration_s: Option<f64>,
    /// Capture only from this headset.
    pub device_id: Option<String>,
    /// Hold the result pending until the operator accepts or rejects it.
    pub review: bool,
}

/// Capture a landmark with a tool's tip, or verify a calibrated tool on one.
#[derive(Debug, Clone, PartialEq)]
pub struct CaptureLandmark {
    pub session_id: String,
    pub landmark_id: String,
    /// `None`: the application's pointer.
    pub tool_id: Option<String>,
    pub duration_s: Option<f64>,
    pub device_id: Option<String>,
}

/// Start a calibration of a headset's camera from ChArUco views in its own stream.
#[derive(Debug, Clone, PartialEq)]
pub struct StartCameraCalibration {
    /// `None`: the headset sending the command.
    pub device_id: Option<String>,
    /// `None`: the headset's only camera.
    pub camera_id: Option<u32>,
    pub duration_s: Option<f64>,
}

/// Start an estimate of a headset's frame-to-pose time offset on a static body.
#[derive(Debug, Clone, PartialEq)]
pub struct StartTimeOffset {
    pub device_id: Option<String>,
    /// `None`: the application's static reference (else its patient reference).
    pub body_id: Option<String>,
    pub duration_s: Option<f64>,
}

/// How a print-scale estimate measures.
#[derive(Debug, Clone, PartialEq)]
pub enum PrintScaleSource {
    /// The spacing of a multi-marker body's markers, each tracked on its own.
    BodyGeometry {
        /// `None`: the application's first body with two markers or more.
        body_id: Option<String>,
        frames: Option<usize>,
    },
    /// Two divots of known spacing on `body_id`, touched with `tool_id`'s tip.
    Divots {
        body_id: String,
        tool_id: String,
        divots: [String; 2],
        samples_per_divot: Option<usize>,
    },
}

/// Start a marker print-scale estimate seen by one headset; accepted, it is kept in the
/// session.
#[derive(Debug, Clone, PartialEq)]
pub struct StartPrintScale {
    pub session_id: String,
    pub device_id: String,
    pub source: PrintScaleSource,
}
