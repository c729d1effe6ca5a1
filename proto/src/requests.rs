//! Wire requests → the session layer's domain requests (`surgnav_core::session`).
//!
//! Only what the wire can get wrong is checked here (required strings, enum values, counts);
//! whether the application can serve the request is the session layer's to say. Empty
//! strings and zero numbers are the wire's "not given" and become `None`; errors name the
//! field by its full protobuf path.

use surgnav_core::session::{
    CaptureLandmark, PrintScaleSource, StartCalibration, StartCameraCalibration, StartPrintScale,
    StartTimeOffset,
};

use crate::convert::{ConversionError, Fault, calibration_method};
use crate::v1;

fn given(s: &str) -> Option<String> {
    (!s.is_empty()).then(|| s.to_owned())
}

/// 0 (the wire's default) leaves the duration to the server.
fn duration(duration_s: f64) -> Option<f64> {
    (duration_s != 0.0).then_some(duration_s)
}

fn count(n: u32) -> Option<usize> {
    (n != 0).then(|| usize::try_from(n).unwrap_or(usize::MAX))
}

fn required(value: &str, field: &str) -> Result<String, ConversionError> {
    given(value).ok_or_else(|| ConversionError {
        field: field.to_owned(),
        fault: Fault::Missing,
    })
}

impl TryFrom<&v1::StartCalibration> for StartCalibration {
    type Error = ConversionError;

    fn try_from(w: &v1::StartCalibration) -> Result<Self, ConversionError> {
        Ok(Self {
            session_id: w.session_id.clone(),
            tool_id: required(&w.tool_id, "surgnav.v1.StartCalibration.tool_id")?,
            method: calibration_method(w.method).map_err(|fault| ConversionError {
                field: "surgnav.v1.StartCalibration.method".to_owned(),
                fault,
            })?,
            hole: given(&w.calibrator_hole_id),
            duration_s: duration(w.duration_s),
            device_id: given(&w.device_id),
            review: w.review,
        })
    }
}

impl TryFrom<&v1::CaptureLandmark> for CaptureLandmark {
    type Error = ConversionError;

    fn try_from(w: &v1::CaptureLandmark) -> Result<Self, ConversionError> {
        Ok(Self {
            session_id: w.session_id.clone(),
            landmark_id: required(&w.landmark_id, "surgnav.v1.CaptureLandmark.landmark_id")?,
            tool_id: given(&w.tool_id),
            duration_s: duration(w.duration_s),
            device_id: given(&w.device_id),
        })
    }
}

/// A verification names the same things as a capture.
impl TryFrom<&v1::VerifyLandmark> for CaptureLandmark {
    type Error = ConversionError;

    fn try_from(w: &v1::VerifyLandmark) -> Result<Self, ConversionError> {
        Ok(Self {
            session_id: w.session_id.clone(),
            landmark_id: required(&w.landmark_id, "surgnav.v1.VerifyLandmark.landmark_id")?,
            tool_id: given(&w.tool_id),
            duration_s: duration(w.duration_s),
            device_id: given(&w.device_id),
        })
    }
}

impl From<&v1::StartCameraCalibration> for StartCameraCalibration {
    fn from(w: &v1::StartCameraCalibration) -> Self {
        Self {
            device_id: given(&w.device_id),
            camera_id: w.camera_id,
            duration_s: duration(w.duration_s),
        }
    }
}

impl From<&v1::StartTimeOffset> for StartTimeOffset {
    fn from(w: &v1::StartTimeOffset) -> Self {
        Self {
            device_id: given(&w.device_id),
            body_id: given(&w.body_id),
            duration_s: duration(w.duration_s),
        }
    }
}

/// Naming either divot asks for a two-divot estimate, which then needs both divots, the
/// body and the tool.
impl TryFrom<&v1::StartPrintScale> for StartPrintScale {
    type Error = ConversionError;

    fn try_from(w: &v1::StartPrintScale) -> Result<Self, ConversionError> {
        let field = |name: &str| format!("surgnav.v1.StartPrintScale.{name}");
        let source = if w.divot_a.is_empty() && w.divot_b.is_empty() {
            PrintScaleSource::BodyGeometry {
                body_id: given(&w.body_id),
                frames: count(w.frames),
            }
        } else {
            PrintScaleSource::Divots {
                divots: [
                    required(&w.divot_a, &field("divot_a"))?,
                    required(&w.divot_b, &field("divot_b"))?,
                ],
                body_id: required(&w.body_id, &field("body_id"))?,
                tool_id: required(&w.tool_id, &field("tool_id"))?,
                samples_per_divot: count(w.frames),
            }
        };
        Ok(Self {
            session_id: w.session_id.clone(),
            device_id: required(&w.device_id, &field("device_id"))?,
            source,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use surgnav_core::session::Method;

    #[test]
    fn empty_wire_strings_and_zero_durations_are_left_to_the_server() {
        let r = StartCalibration::try_from(&v1::StartCalibration {
            tool_id: "pointer".to_owned(),
            method: v1::CalibrationMethod::Pivot.into(),
            ..Default::default()
        })
        .unwrap();
        assert_eq!(r.method, Method::Pivot);
        assert_eq!((r.hole, r.duration_s, r.device_id), (None, None, None));
    }

    #[test]
    fn a_missing_tool_or_method_names_its_field() {
        let e = StartCalibration::try_from(&v1::StartCalibration::default()).unwrap_err();
        assert_eq!(e.field, "surgnav.v1.StartCalibration.tool_id");
        let e = StartCalibration::try_from(&v1::StartCalibration {
            tool_id: "pointer".to_owned(),
            ..Default::default()
        })
        .unwrap_err();
        assert_eq!(e.field, "surgnav.v1.StartCalibration.method");
        assert_eq!(e.fault, Fault::Unspecified);
    }

    #[test]
    fn one_divot_asks_for_the_other_and_the_tool() {
        let e = StartPrintScale::try_from(&v1::StartPrintScale {
            device_id: "hmd-1".to_owned(),
            body_id: "calibrator".to_owned(),
            divot_a: "d1".to_owned(),
            ..Default::default()
        })
        .unwrap_err();
        assert_eq!(e.field, "surgnav.v1.StartPrintScale.divot_b");
        let r = StartPrintScale::try_from(&v1::StartPrintScale {
            device_id: "hmd-1".to_owned(),
            frames: 40,
            ..Default::default()
        })
        .unwrap();
        assert_eq!(
            r.source,
            PrintScaleSource::BodyGeometry {
                body_id: None,
                frames: Some(40)
            }
        );
    }
}
