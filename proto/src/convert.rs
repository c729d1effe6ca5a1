//! Conversions between `surgnav.v1` wire types and domain types.
//!
//! Wire → domain is `TryFrom` and checks everything a peer could get wrong;
//! every error names the failing field by its full protobuf path
//! (`surgnav.v1.CameraFrame.hmd_from_camera: rotation not orthonormal …`).
//! Domain → wire is `From` and cannot fail: domain values are valid by
//! construction.

use bytes::Bytes;
use nalgebra::{Isometry3, Point3, Vector3};
use surgnav_core::camera::{Distortion, Intrinsics, IntrinsicsError, RadialTangential};
use surgnav_core::frame::{
    CameraFrame, FrameImage, HeadPose, ImageEncoding, ImageError, PixelFormat, WorldTracking,
};
use surgnav_core::plausible::{self, Implausible};
use surgnav_core::update::{
    BodyUpdate, CameraWorldPose, PoseQuality, StageTimings, ToolUpdate, TrackingState,
    TrackingUpdate,
};

use crate::v1;

/// Largest |RᵀR − I| entry accepted as a rotation (see the core's reason).
pub use surgnav_core::geometry::ORTHONORMALITY_TOLERANCE;

/// A wire value that does not make a valid domain value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {fault}")]
pub struct ConversionError {
    /// Full protobuf path of the failing field, e.g.
    /// `surgnav.v1.TrackingUpdate.bodies[2].hmd_from_body`.
    pub field: String,
    pub fault: Fault,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Fault {
    #[error("missing")]
    Missing,
    #[error("expected {expected} values, got {actual}")]
    WrongLength { expected: usize, actual: usize },
    #[error("value [{index}] is not finite")]
    NotFinite { index: usize },
    #[error("rotation not orthonormal (largest |RᵀR − I| entry {deviation:.3e})")]
    NotOrthonormal { deviation: f64 },
    #[error("rotation is a reflection (determinant {determinant:.3})")]
    Reflection { determinant: f64 },
    #[error("last row must be 0 0 0 1, got {row:?}")]
    NotRigid { row: [f64; 4] },
    #[error("{value} is out of range: expected {expected}")]
    OutOfRange { value: f64, expected: &'static str },
    #[error("unknown enum value {value}")]
    UnknownEnum { value: i32 },
    #[error("must be set (UNSPECIFIED is not a value)")]
    Unspecified,
    #[error("unknown name {name:?}: expected {expected}")]
    UnknownName {
        name: String,
        expected: &'static str,
    },
    #[error("{0}")]
    Intrinsics(#[from] IntrinsicsError),
    #[error("{0}")]
    Image(#[from] ImageError),
    #[error("implausible: {0}")]
    Implausible(#[from] Implausible),
    #[error("present though {flag} is set: {why}")]
    Contradicts {
        flag: &'static str,
        why: &'static str,
    },
}

impl ConversionError {
    fn new(field: impl Into<String>, fault: Fault) -> Self {
        Self {
            field: field.into(),
            fault,
        }
    }

    /// Prefix the field path with the enclosing field.
    fn within(mut self, outer: &str) -> Self {
        self.field = if self.field.is_empty() {
            outer.to_owned()
        } else if self.field.starts_with('[') {
            format!("{outer}{}", self.field)
        } else {
            format!("{outer}.{}", self.field)
        };
        self
    }
}

/// Lifts a leaf fault to an error at `field`.
trait At<T> {
    fn at(self, field: &str) -> Result<T, ConversionError>;
}

impl<T> At<T> for Result<T, Fault> {
    fn at(self, field: &str) -> Result<T, ConversionError> {
        self.map_err(|fault| ConversionError::new(field, fault))
    }
}

impl<T> At<T> for Result<T, ConversionError> {
    fn at(self, field: &str) -> Result<T, ConversionError> {
        self.map_err(|e| e.within(field))
    }
}

fn required<'a, T>(value: &'a Option<T>, field: &str) -> Result<&'a T, ConversionError> {
    value
        .as_ref()
        .ok_or_else(|| ConversionError::new(field, Fault::Missing))
}

fn finite(values: &[f64]) -> Result<(), Fault> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(Fault::NotFinite { index }),
        None => Ok(()),
    }
}

// ---------------------------------------------------------------------------
// Geometry

impl TryFrom<&v1::RigidTransform> for Isometry3<f64> {
    type Error = ConversionError;

    fn try_from(wire: &v1::RigidTransform) -> Result<Self, ConversionError> {
        rigid(&wire.row_major).at("row_major")
    }
}

fn rigid(m: &[f64]) -> Result<Isometry3<f64>, Fault> {
    use surgnav_core::geometry::{RigidMatrixError as E, rigid_from_row_major};
    rigid_from_row_major(m).map_err(|e| match e {
        E::WrongLength { actual } => Fault::WrongLength {
            expected: 16,
            actual,
        },
        E::NotFinite { index } => Fault::NotFinite { index },
        E::NotOrthonormal { deviation } => Fault::NotOrthonormal { deviation },
        E::Reflection { determinant } => Fault::Reflection { determinant },
        E::NotRigid { row } => Fault::NotRigid { row },
    })
}

impl From<&Isometry3<f64>> for v1::RigidTransform {
    fn from(pose: &Isometry3<f64>) -> Self {
        Self {
            row_major: surgnav_core::geometry::rigid_to_row_major(pose).to_vec(),
        }
    }
}

impl TryFrom<&v1::Vec3> for Point3<f64> {
    type Error = ConversionError;

    fn try_from(v: &v1::Vec3) -> Result<Self, ConversionError> {
        finite(&[v.x, v.y, v.z]).at("")?;
        Ok(Point3::new(v.x, v.y, v.z))
    }
}

impl TryFrom<&v1::Vec3> for Vector3<f64> {
    type Error = ConversionError;

    fn try_from(v: &v1::Vec3) -> Result<Self, ConversionError> {
        Point3::try_from(v).map(|p| p.coords)
    }
}

impl From<&Point3<f64>> for v1::Vec3 {
    fn from(p: &Point3<f64>) -> Self {
        Self {
            x: p.x,
            y: p.y,
            z: p.z,
        }
    }
}

impl From<&Vector3<f64>> for v1::Vec3 {
    fn from(v: &Vector3<f64>) -> Self {
        Self {
            x: v.x,
            y: v.y,
            z: v.z,
        }
    }
}

fn pose_field(
    value: &Option<v1::RigidTransform>,
    field: &str,
) -> Result<Isometry3<f64>, ConversionError> {
    Isometry3::try_from(required(value, field)?).at(field)
}

// ---------------------------------------------------------------------------
// Camera

impl TryFrom<&v1::CameraIntrinsics> for Intrinsics {
    type Error = ConversionError;

    fn try_from(w: &v1::CameraIntrinsics) -> Result<Self, ConversionError> {
        let distortion = match &w.distortion {
            None => Distortion::None,
            Some(d) => distortion(d).at("distortion")?,
        };
        let intrinsics = Intrinsics::new(
            w.width_px,
            w.height_px,
            [w.fx_px, w.fy_px],
            [w.cx_px, w.cy_px],
            distortion,
        )
        .map_err(Fault::from)
        .at("")?;
        plausible::intrinsics(&intrinsics)
            .map_err(Fault::from)
            .at("")?;
        Ok(intrinsics)
    }
}

fn distortion(d: &v1::Distortion) -> Result<Distortion, ConversionError> {
    match v1::DistortionModel::try_from(d.model) {
        Ok(v1::DistortionModel::None) if d.coefficients.is_empty() => Ok(Distortion::None),
        Ok(v1::DistortionModel::None) => Err(Fault::WrongLength {
            expected: 0,
            actual: d.coefficients.len(),
        })
        .at("coefficients"),
        Ok(v1::DistortionModel::RadialTangential) => RadialTangential::from_opencv(&d.coefficients)
            .map(Distortion::RadialTangential)
            .map_err(Fault::from)
            .at("coefficients"),
        Ok(v1::DistortionModel::Unspecified) => Err(Fault::Unspecified).at("model"),
        Err(_) => Err(Fault::UnknownEnum { value: d.model }).at("model"),
    }
}

impl From<&Intrinsics> for v1::CameraIntrinsics {
    fn from(k: &Intrinsics) -> Self {
        let [fx_px, fy_px] = k.focal_px();
        let [cx_px, cy_px] = k.principal_point_px();
        let distortion = match k.distortion() {
            Distortion::None => v1::Distortion {
                model: v1::DistortionModel::None.into(),
                coefficients: Vec::new(),
            },
            Distortion::RadialTangential(rt) => v1::Distortion {
                model: v1::DistortionModel::RadialTangential.into(),
                coefficients: rt.to_opencv(),
            },
        };
        Self {
            width_px: k.width_px(),
            height_px: k.height_px(),
            fx_px,
            fy_px,
            cx_px,
            cy_px,
            distortion: Some(distortion),
        }
    }
}

fn pixel_format(value: i32) -> Result<PixelFormat, Fault> {
    use v1::PixelFormat as W;
    match W::try_from(value) {
        Ok(W::Gray8) => Ok(PixelFormat::Gray8),
        Ok(W::Rgb8) => Ok(PixelFormat::Rgb8),
        Ok(W::Bgr8) => Ok(PixelFormat::Bgr8),
        Ok(W::Rgba8) => Ok(PixelFormat::Rgba8),
        Ok(W::Bgra8) => Ok(PixelFormat::Bgra8),
        Ok(W::Nv12) => Ok(PixelFormat::Nv12),
        Ok(W::Unspecified) => Err(Fault::Unspecified),
        Err(_) => Err(Fault::UnknownEnum { value }),
    }
}

fn wire_pixel_format(format: PixelFormat) -> v1::PixelFormat {
    use v1::PixelFormat as W;
    match format {
        PixelFormat::Gray8 => W::Gray8,
        PixelFormat::Rgb8 => W::Rgb8,
        PixelFormat::Bgr8 => W::Bgr8,
        PixelFormat::Rgba8 => W::Rgba8,
        PixelFormat::Bgra8 => W::Bgra8,
        PixelFormat::Nv12 => W::Nv12,
    }
}

fn encoding(value: i32, stride_bytes: u32) -> Result<ImageEncoding, ConversionError> {
    use v1::ImageEncoding as W;
    match W::try_from(value) {
        Ok(W::Raw) => Ok(ImageEncoding::Raw { stride_bytes }),
        Ok(W::Png | W::Jpeg) if stride_bytes != 0 => Err(Fault::WrongLength {
            expected: 0,
            actual: stride_bytes as usize,
        })
        .at("stride_bytes"),
        Ok(W::Png) => Ok(ImageEncoding::Png),
        Ok(W::Jpeg) => Ok(ImageEncoding::Jpeg),
        Ok(W::Unspecified) => Err(Fault::Unspecified).at("encoding"),
        Err(_) => Err(Fault::UnknownEnum { value }).at("encoding"),
    }
}

const CAMERA_FRAME: &str = "surgnav.v1.CameraFrame";

impl TryFrom<v1::CameraFrame> for CameraFrame {
    type Error = ConversionError;

    /// By value, so the pixel payload moves instead of being copied.
    fn try_from(w: v1::CameraFrame) -> Result<Self, ConversionError> {
        let in_frame = |e: ConversionError| e.within(CAMERA_FRAME);
        let (hmd_from_camera, world_tracking) = if w.world_tracking_lost {
            if w.hmd_from_camera.is_some() {
                return Err(in_frame(ConversionError::new(
                    "hmd_from_camera",
                    Fault::Contradicts {
                        flag: "world_tracking_lost",
                        why: "a headset that lost its world tracking has no camera pose to send",
                    },
                )));
            }
            (Isometry3::identity(), WorldTracking::Lost)
        } else {
            let hmd_from_camera =
                pose_field(&w.hmd_from_camera, "hmd_from_camera").map_err(in_frame)?;
            plausible::hmd_from_camera(&hmd_from_camera)
                .map_err(Fault::from)
                .at("hmd_from_camera")
                .map_err(in_frame)?;
            (hmd_from_camera, WorldTracking::Tracked)
        };
        let intrinsics_override = w
            .intrinsics_override
            .as_ref()
            .map(|k| Intrinsics::try_from(k).at("intrinsics_override"))
            .transpose()
            .map_err(in_frame)?;
        let format = pixel_format(w.pixel_format)
            .at("pixel_format")
            .map_err(in_frame)?;
        let encoding = encoding(w.encoding, w.stride_bytes).map_err(in_frame)?;
        let image = FrameImage::new(format, encoding, w.width_px, w.height_px, w.data)
            .map_err(Fault::from)
            .at("data")
            .map_err(in_frame)?;
        Ok(Self {
            sequence: w.sequence,
            capture_time_ns: w.capture_time_ns,
            hmd_from_camera,
            camera_id: w.camera_id,
            intrinsics_override,
            image,
            world_tracking,
        })
    }
}

impl From<&CameraFrame> for v1::CameraFrame {
    fn from(f: &CameraFrame) -> Self {
        let (encoding, stride_bytes) = match f.image.encoding() {
            ImageEncoding::Raw { stride_bytes } => (v1::ImageEncoding::Raw, stride_bytes),
            ImageEncoding::Png => (v1::ImageEncoding::Png, 0),
            ImageEncoding::Jpeg => (v1::ImageEncoding::Jpeg, 0),
        };
        Self {
            sequence: f.sequence,
            capture_time_ns: f.capture_time_ns,
            hmd_from_camera: f.known_hmd_from_camera().map(Into::into),
            camera_id: f.camera_id,
            intrinsics_override: f.intrinsics_override.as_ref().map(Into::into),
            pixel_format: wire_pixel_format(f.image.format()).into(),
            encoding: encoding.into(),
            width_px: f.image.width_px(),
            height_px: f.image.height_px(),
            stride_bytes,
            data: Bytes::clone(f.image.data()),
            world_tracking_lost: f.world_tracking == WorldTracking::Lost,
        }
    }
}

impl TryFrom<&v1::HeadPose> for HeadPose {
    type Error = ConversionError;

    fn try_from(w: &v1::HeadPose) -> Result<Self, ConversionError> {
        let in_pose = |e: ConversionError| e.within("surgnav.v1.HeadPose");
        let hmd_from_head = pose_field(&w.hmd_from_head, "hmd_from_head").map_err(in_pose)?;
        plausible::hmd_from_camera(&hmd_from_head)
            .map_err(Fault::from)
            .at("hmd_from_head")
            .map_err(in_pose)?;
        Ok(Self {
            timestamp_ns: w.timestamp_ns,
            hmd_from_head,
        })
    }
}

impl From<&HeadPose> for v1::HeadPose {
    fn from(p: &HeadPose) -> Self {
        Self {
            timestamp_ns: p.timestamp_ns,
            hmd_from_head: Some((&p.hmd_from_head).into()),
        }
    }
}

// ---------------------------------------------------------------------------
// Tracking updates

fn state(value: i32, age_s: f64) -> Result<TrackingState, ConversionError> {
    use v1::TrackingState as W;
    // +inf is allowed: a body lost since the start was never seen.
    if age_s.is_nan() || age_s < 0.0 {
        return Err(Fault::OutOfRange {
            value: age_s,
            expected: "a non-negative number of seconds",
        })
        .at("age_s");
    }
    match W::try_from(value) {
        Ok(W::Tracked) => Ok(TrackingState::Tracked),
        Ok(W::Extended) => Ok(TrackingState::Extended { age_s }),
        Ok(W::Lost) => Ok(TrackingState::Lost { age_s }),
        Ok(W::Unspecified) => Err(Fault::Unspecified).at("state"),
        Err(_) => Err(Fault::UnknownEnum { value }).at("state"),
    }
}

fn wire_state(state: TrackingState) -> (v1::TrackingState, f64) {
    match state {
        TrackingState::Tracked => (v1::TrackingState::Tracked, 0.0),
        TrackingState::Extended { age_s } => (v1::TrackingState::Extended, age_s),
        TrackingState::Lost { age_s } => (v1::TrackingState::Lost, age_s),
    }
}

/// A pose that must be present unless the state is lost.
fn state_pose(
    state: TrackingState,
    value: &Option<v1::RigidTransform>,
    field: &str,
) -> Result<Option<Isometry3<f64>>, ConversionError> {
    match (state, value) {
        // A lost body has no pose, whatever the sender attached.
        (TrackingState::Lost { .. }, _) => Ok(None),
        (_, None) => Err(ConversionError::new(field, Fault::Missing)),
        (_, Some(pose)) => Isometry3::try_from(pose).at(field).map(Some),
    }
}

fn body(w: &v1::BodyState) -> Result<BodyUpdate, ConversionError> {
    let state = state(w.state, w.age_s)?;
    let q = w.quality.unwrap_or_default();
    finite(&[
        q.reprojection_rms_px,
        q.position_sigma_mm,
        q.rotation_sigma_deg,
    ])
    .at("quality")?;
    Ok(BodyUpdate {
        body_id: w.body_id.clone(),
        state,
        hmd_from_body: state_pose(state, &w.hmd_from_body, "hmd_from_body")?,
        quality: PoseQuality {
            reprojection_rms_px: q.reprojection_rms_px,
            position_sigma_mm: q.position_sigma_mm,
            rotation_sigma_deg: q.rotation_sigma_deg,
            markers_used: q.markers_used,
            corners_used: q.corners_used,
        },
    })
}

fn tool(w: &v1::ToolState) -> Result<ToolUpdate, ConversionError> {
    let state = state(w.state, w.age_s)?;
    Ok(ToolUpdate {
        tool_id: w.tool_id.clone(),
        body_id: w.body_id.clone(),
        state,
        // Optional even while tracked: an uncalibrated tool has no tip.
        hmd_from_tip: match (state, &w.hmd_from_tip) {
            (TrackingState::Lost { .. }, _) | (_, None) => None,
            (_, Some(pose)) => Some(Isometry3::try_from(pose).at("hmd_from_tip")?),
        },
    })
}

fn indexed<W, T>(
    items: &[W],
    field: &str,
    convert: impl Fn(&W) -> Result<T, ConversionError>,
) -> Result<Vec<T>, ConversionError> {
    items
        .iter()
        .enumerate()
        .map(|(i, item)| convert(item).at(&format!("{field}[{i}]")))
        .collect()
}

impl TryFrom<&v1::TrackingUpdate> for TrackingUpdate {
    type Error = ConversionError;

    fn try_from(w: &v1::TrackingUpdate) -> Result<Self, ConversionError> {
        let convert = || -> Result<Self, ConversionError> {
            let t = w.timings.unwrap_or_default();
            Ok(Self {
                frame_sequence: w.frame_sequence,
                capture_time_ns: w.capture_time_ns,
                bodies: indexed(&w.bodies, "bodies", body)?,
                tools: indexed(&w.tools, "tools", tool)?,
                hmd_from_image: match &w.hmd_from_image {
                    None => None,
                    Some(pose) => Some(Isometry3::try_from(pose).at("hmd_from_image")?),
                },
                timings: StageTimings {
                    decode_us: t.decode_us,
                    detect_us: t.detect_us,
                    pose_us: t.pose_us,
                    track_us: t.track_us,
                    total_us: t.total_us,
                },
                frames_dropped: w.frames_dropped,
                server_receive_ns: w.server_receive_ns,
                server_send_ns: w.server_send_ns,
                camera_world_pose: if w.world_tracking_lost {
                    CameraWorldPose::Lost {
                        bodies_seen: w.bodies_seen_without_world_pose.clone(),
                    }
                } else {
                    CameraWorldPose::Known
                },
            })
        };
        convert().map_err(|e| e.within("surgnav.v1.TrackingUpdate"))
    }
}

impl From<&TrackingUpdate> for v1::TrackingUpdate {
    fn from(u: &TrackingUpdate) -> Self {
        let bodies = u
            .bodies
            .iter()
            .map(|b| {
                let (state, age_s) = wire_state(b.state);
                v1::BodyState {
                    body_id: b.body_id.clone(),
                    state: state.into(),
                    age_s,
                    hmd_from_body: b.hmd_from_body.as_ref().map(Into::into),
                    quality: Some(v1::PoseQuality {
                        reprojection_rms_px: b.quality.reprojection_rms_px,
                        position_sigma_mm: b.quality.position_sigma_mm,
                        rotation_sigma_deg: b.quality.rotation_sigma_deg,
                        markers_used: b.quality.markers_used,
                        corners_used: b.quality.corners_used,
                    }),
                }
            })
            .collect();
        let tools = u
            .tools
            .iter()
            .map(|t| {
                let (state, age_s) = wire_state(t.state);
                v1::ToolState {
                    tool_id: t.tool_id.clone(),
                    body_id: t.body_id.clone(),
                    state: state.into(),
                    hmd_from_tip: t.hmd_from_tip.as_ref().map(Into::into),
                    age_s,
                }
            })
            .collect();
        let t = u.timings;
        Self {
            frame_sequence: u.frame_sequence,
            capture_time_ns: u.capture_time_ns,
            bodies,
            tools,
            hmd_from_image: u.hmd_from_image.as_ref().map(Into::into),
            timings: Some(v1::StageTimings {
                decode_us: t.decode_us,
                detect_us: t.detect_us,
                pose_us: t.pose_us,
                track_us: t.track_us,
                total_us: t.total_us,
                // receive, queue and reply are measured by the server shell.
                ..Default::default()
            }),
            frames_dropped: u.frames_dropped,
            server_receive_ns: u.server_receive_ns,
            server_send_ns: u.server_send_ns,
            world_tracking_lost: u.camera_world_pose != CameraWorldPose::Known,
            bodies_seen_without_world_pose: match &u.camera_world_pose {
                CameraWorldPose::Known => Vec::new(),
                CameraWorldPose::Lost { bodies_seen } => bodies_seen.clone(),
            },
        }
    }
}

// ---------------------------------------------------------------------------
// Steps: why one ended without a result

mod step {
    use surgnav_core::session::{FailureCause, StepFailure};

    use super::Fault;
    use crate::v1;

    impl From<&StepFailure> for v1::StepFailure {
        fn from(f: &StepFailure) -> Self {
            let cause = match f.cause {
                FailureCause::NotSeen => v1::StepFailureCause::NotSeen,
                FailureCause::Lost => v1::StepFailureCause::Lost,
                FailureCause::Incomplete => v1::StepFailureCause::Incomplete,
                FailureCause::Refused => v1::StepFailureCause::Refused,
            };
            Self {
                cause: cause.into(),
                bodies: f.bodies.clone(),
                detail: f.detail.clone(),
            }
        }
    }

    /// The failure a FAILED step carries: its `failed` message; from a peer that sends only
    /// the `failure` text, that text as a refusal.
    pub fn failure(failed: Option<&v1::StepFailure>, text: &str) -> Result<StepFailure, Fault> {
        let Some(w) = failed else {
            return Ok(StepFailure::new(FailureCause::Refused, text));
        };
        let cause = match v1::StepFailureCause::try_from(w.cause) {
            Ok(v1::StepFailureCause::NotSeen) => FailureCause::NotSeen,
            Ok(v1::StepFailureCause::Lost) => FailureCause::Lost,
            Ok(v1::StepFailureCause::Incomplete) => FailureCause::Incomplete,
            Ok(v1::StepFailureCause::Refused) => FailureCause::Refused,
            Ok(v1::StepFailureCause::Unspecified) => return Err(Fault::Unspecified),
            Err(_) => return Err(Fault::UnknownEnum { value: w.cause }),
        };
        Ok(StepFailure::tracking(
            cause,
            w.bodies.clone(),
            w.detail.clone(),
        ))
    }

    /// The wire's `failure` text and `failed` message of a phase.
    pub fn wire_failure(
        phase: &surgnav_core::session::StepPhase,
    ) -> (String, Option<v1::StepFailure>) {
        match phase {
            surgnav_core::session::StepPhase::Failed(f) => {
                (f.detail.clone(), Some(v1::StepFailure::from(f)))
            }
            _ => (String::new(), None),
        }
    }
}

// ---------------------------------------------------------------------------
// Session: calibrations, captures, registration, verification

mod session {
    use nalgebra::Isometry3;
    use surgnav_core::calibration::reference_pivot::PivotFrame;
    use surgnav_core::manual::Axis;
    use surgnav_core::session::{
        ActiveRegistration, CalibrationRecord, LandmarkRecord, Method, Nudge, Outcome,
        PlannedPoint, PlannedPointList, PointResidualRecord, RegistrationRecord, SessionNotice,
        StepKind, StepPhase, StepStatus, SurfaceFitRecord, TargetRecord, VerificationRecord,
    };

    use super::step::{failure, wire_failure};
    use super::{At, ConversionError, Fault, indexed, rigid};
    use crate::v1;
    use nalgebra::Point3;

    fn wire_method(method: Method) -> v1::CalibrationMethod {
        match method {
            Method::Pivot => v1::CalibrationMethod::Pivot,
            Method::Spin => v1::CalibrationMethod::Spin,
            Method::Calibrator => v1::CalibrationMethod::Calibrator,
            Method::MarkerToMarker => v1::CalibrationMethod::MarkerToMarker,
        }
    }

    impl From<Method> for v1::CalibrationMethod {
        fn from(method: Method) -> Self {
            wire_method(method)
        }
    }

    /// `surgnav.v1.CalibrationMethod` (an enum field's raw value).
    pub fn method(value: i32) -> Result<Method, Fault> {
        match v1::CalibrationMethod::try_from(value) {
            Ok(v1::CalibrationMethod::Pivot) => Ok(Method::Pivot),
            Ok(v1::CalibrationMethod::Spin) => Ok(Method::Spin),
            Ok(v1::CalibrationMethod::Calibrator) => Ok(Method::Calibrator),
            Ok(v1::CalibrationMethod::MarkerToMarker) => Ok(Method::MarkerToMarker),
            Ok(v1::CalibrationMethod::Unspecified) => Err(Fault::Unspecified),
            Err(_) => Err(Fault::UnknownEnum { value }),
        }
    }

    impl From<&CalibrationRecord> for v1::CalibrationResult {
        fn from(r: &CalibrationRecord) -> Self {
            Self {
                calibration_id: r.calibration_id.clone(),
                tool_id: r.tool_id.clone(),
                method: wire_method(r.method).into(),
                tip_offset_mm: Some(v1::Vec3::from(&r.tip_offset())),
                shaft_direction: r.shaft().map(|s| v1::Vec3::from(&s.into_inner())),
                rms_residual_mm: r.rms_residual_mm,
                angular_spread_deg: r.angular_spread_deg,
                samples_used: r.samples_used,
                samples_rejected: r.samples_rejected,
                rotation_range_deg: r.rotation_range_deg,
                device_id: r.device_id.clone(),
                completed_unix_ms: r.completed_unix_ms,
                pivot_frame: r.pivot_frame.as_ref().map(v1::PivotFrame::from),
            }
        }
    }

    impl From<&surgnav_core::calibration::reference_pivot::PivotFrame> for v1::PivotFrame {
        fn from(f: &surgnav_core::calibration::reference_pivot::PivotFrame) -> Self {
            use surgnav_core::calibration::reference_pivot::PivotFrame;
            let count = |n: usize| u32::try_from(n).unwrap_or(u32::MAX);
            match f {
                PivotFrame::Reference {
                    body,
                    frames,
                    tool_frames,
                } => Self {
                    reference_body: body.clone(),
                    reference_frames: count(*frames),
                    tool_frames: count(*tool_frames),
                    world_reason: String::new(),
                },
                PivotFrame::World { reason } => Self {
                    reference_body: String::new(),
                    reference_frames: 0,
                    tool_frames: 0,
                    world_reason: reason.clone(),
                },
            }
        }
    }

    impl From<&StepStatus> for v1::CalibrationProgress {
        fn from(s: &StepStatus) -> Self {
            let phase = match s.phase {
                StepPhase::Collecting if s.samples == 0 => v1::CalibrationPhase::WaitingForTool,
                StepPhase::Collecting => v1::CalibrationPhase::Capturing,
                StepPhase::Pending => v1::CalibrationPhase::Pending,
                StepPhase::Accepted => v1::CalibrationPhase::Done,
                StepPhase::Rejected => v1::CalibrationPhase::Rejected,
                StepPhase::Failed(_) => v1::CalibrationPhase::Failed,
                StepPhase::Cancelled => v1::CalibrationPhase::Cancelled,
            };
            let (failure, failed) = wire_failure(&s.phase);
            let method = match &s.kind {
                StepKind::Calibration { method, .. } => wire_method(*method),
                _ => v1::CalibrationMethod::Unspecified,
            };
            let result = match &s.outcome {
                Some(Outcome::Calibration(record)) => Some(v1::CalibrationResult::from(record)),
                _ => None,
            };
            Self {
                calibration_id: s.step_id.clone(),
                phase: phase.into(),
                samples: s.samples,
                elapsed_s: s.elapsed_s,
                rotation_range_deg: s.rotation_range_deg,
                failure,
                tool_id: s.kind.tool_id().to_owned(),
                method: method.into(),
                device_id: s.device_id.clone().unwrap_or_default(),
                duration_s: s.duration_s,
                result,
                failed,
                review: s.review,
            }
        }
    }

    impl From<&LandmarkRecord> for v1::LandmarkCapture {
        fn from(r: &LandmarkRecord) -> Self {
            Self {
                landmark_id: r.landmark_id.clone(),
                tip_in_reference_mm: Some(v1::Vec3::from(&r.position())),
                spread_mm: r.spread_mm,
                samples: r.samples,
                tool_id: r.tool_id.clone(),
                device_id: r.device_id.clone(),
                tip_calibration_id: r.tip_calibration_id.clone().unwrap_or_default(),
                selection: r.selection.clone().unwrap_or_default(),
            }
        }
    }

    impl From<&VerificationRecord> for v1::Verification {
        fn from(r: &VerificationRecord) -> Self {
            Self {
                landmark_id: r.landmark_id.clone(),
                error_mm: r.error_mm,
                within_tolerance: r.within_tolerance,
                tolerance_mm: r.tolerance_mm,
                tool_id: r.tool_id.clone(),
                device_id: r.device_id.clone(),
                completed_unix_ms: r.completed_unix_ms,
            }
        }
    }

    impl From<&RegistrationRecord> for v1::RegistrationResult {
        fn from(r: &RegistrationRecord) -> Self {
            Self {
                registration_id: r.registration_id.clone(),
                reference_from_image: Some(v1::RigidTransform {
                    row_major: r.reference_from_image.to_vec(),
                }),
                fre_mm: r.fre_mm,
                points: r
                    .points
                    .iter()
                    .map(|p| v1::PointResidual {
                        landmark_id: p.landmark_id.clone(),
                        residual_mm: p.residual_mm,
                        leave_one_out_error_mm: p.leave_one_out_error_mm.unwrap_or(f64::NAN),
                        outlier: p.outlier,
                    })
                    .collect(),
                estimated_fle_mm: r.estimated_fle_mm,
                predicted_tre: r
                    .targets
                    .iter()
                    .map(|t| v1::TargetPrediction {
                        target_id: t.target_id.clone(),
                        predicted_tre_mm: t.predicted_tre_mm,
                        measured: t.measured_error_mm.is_some(),
                        measured_error_mm: t.measured_error_mm.unwrap_or(0.0),
                    })
                    .collect(),
                accepted: r.accepted,
                reference_body: r.reference_body.clone(),
                nudges: 0,
                tre_model: r.tre_model.clone(),
                expected_fre_mm: r.expected_fre_mm.unwrap_or(f64::NAN),
                proposed_by: r.proposed_by.clone().unwrap_or_default(),
                surface: r.surface.as_ref().map(v1::SurfaceFit::from),
            }
        }
    }

    impl From<&SurfaceFitRecord> for v1::SurfaceFit {
        fn from(f: &SurfaceFitRecord) -> Self {
            let v = |a: [f64; 3]| v1::Vec3 {
                x: a[0],
                y: a[1],
                z: a[2],
            };
            Self {
                trace_id: f.trace_id.clone(),
                model_id: f.model_id.clone(),
                start: f.start.clone(),
                traced_points: f.traced_points,
                used_points: f.used_points,
                used_fraction: f.used_fraction,
                rms_distance_mm: f.rms_distance_mm,
                conditioning: f.conditioning,
                weakest_translation_direction: Some(v(f.weakest_translation_direction)),
                weakest_rotation_axis: Some(v(f.weakest_rotation_axis)),
                weakest_translation_share: f.weakest_translation_share,
                weak_motion_mm: f.weak_motion_mm,
                landmarks_fitted: f.landmarks_fitted,
                change_translation_mm: f.change_translation_mm,
                change_rotation_deg: f.change_rotation_deg,
                converged: f.converged,
            }
        }
    }

    fn surface_fit(w: &v1::SurfaceFit) -> Result<SurfaceFitRecord, ConversionError> {
        for (value, field) in [
            (w.used_fraction, "used_fraction"),
            (w.conditioning, "conditioning"),
            (w.weakest_translation_share, "weakest_translation_share"),
        ] {
            if !(0.0..=1.0).contains(&value) {
                return Err(Fault::OutOfRange {
                    value,
                    expected: "a fraction in 0-1",
                })
                .at(field);
            }
        }
        for (value, field) in [
            (w.rms_distance_mm, "rms_distance_mm"),
            (w.change_translation_mm, "change_translation_mm"),
            (w.change_rotation_deg, "change_rotation_deg"),
            (w.weak_motion_mm, "weak_motion_mm"),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(Fault::OutOfRange {
                    value,
                    expected: "a finite, non-negative number",
                })
                .at(field);
            }
        }
        Ok(SurfaceFitRecord {
            trace_id: w.trace_id.clone(),
            model_id: w.model_id.clone(),
            start: w.start.clone(),
            traced_points: w.traced_points,
            used_points: w.used_points,
            used_fraction: w.used_fraction,
            rms_distance_mm: w.rms_distance_mm,
            conditioning: w.conditioning,
            weakest_translation_direction: vec3(
                &w.weakest_translation_direction,
                "weakest_translation_direction",
            )?,
            weakest_rotation_axis: vec3(&w.weakest_rotation_axis, "weakest_rotation_axis")?,
            weakest_translation_share: w.weakest_translation_share,
            weak_motion_mm: w.weak_motion_mm,
            landmarks_fitted: w.landmarks_fitted,
            change_translation_mm: w.change_translation_mm,
            change_rotation_deg: w.change_rotation_deg,
            converged: w.converged,
        })
    }

    /// A skin trace's progress (a [`StepKind::Trace`] step); its skipped-frame counts once
    /// done.
    impl From<&StepStatus> for v1::SurfaceTraceStatus {
        fn from(s: &StepStatus) -> Self {
            let phase = match s.phase {
                StepPhase::Collecting if s.samples == 0 => v1::CalibrationPhase::WaitingForTool,
                StepPhase::Collecting => v1::CalibrationPhase::Capturing,
                StepPhase::Pending => v1::CalibrationPhase::Pending,
                StepPhase::Accepted => v1::CalibrationPhase::Done,
                StepPhase::Rejected => v1::CalibrationPhase::Rejected,
                StepPhase::Failed(_) => v1::CalibrationPhase::Failed,
                StepPhase::Cancelled => v1::CalibrationPhase::Cancelled,
            };
            let (failure, failed) = wire_failure(&s.phase);
            let refused = match &s.outcome {
                Some(Outcome::Trace(t)) => t.refused,
                _ => surgnav_core::session::TraceRefusals::default(),
            };
            Self {
                trace_id: s.step_id.clone(),
                phase: phase.into(),
                points: s.samples,
                elapsed_s: s.elapsed_s,
                duration_s: s.duration_s,
                tool_id: s.kind.tool_id().to_owned(),
                device_id: s.device_id.clone().unwrap_or_default(),
                failure,
                failed,
                skipped_too_close: refused.too_close,
                skipped_too_fast: refused.too_fast,
                skipped_uncertain: refused.uncertain,
            }
        }
    }

    /// The registration in force: its pose includes the manual nudges.
    impl From<&ActiveRegistration> for v1::RegistrationResult {
        fn from(a: &ActiveRegistration) -> Self {
            Self {
                reference_from_image: Some(v1::RigidTransform {
                    row_major: a.reference_from_image.to_vec(),
                }),
                nudges: u32::try_from(a.undo.len()).unwrap_or(u32::MAX),
                ..Self::from(&a.registration)
            }
        }
    }

    fn axis(value: i32) -> Result<Axis, Fault> {
        match v1::NudgeAxis::try_from(value) {
            Ok(v1::NudgeAxis::X) => Ok(Axis::X),
            Ok(v1::NudgeAxis::Y) => Ok(Axis::Y),
            Ok(v1::NudgeAxis::Z) => Ok(Axis::Z),
            Ok(v1::NudgeAxis::Unspecified) => Err(Fault::Unspecified),
            Err(_) => Err(Fault::UnknownEnum { value }),
        }
    }

    fn finite_amount(value: f64, limit: f64, expected: &'static str) -> Result<f64, Fault> {
        if !value.is_finite() {
            return Err(Fault::NotFinite { index: 0 });
        }
        if value.abs() > limit {
            return Err(Fault::OutOfRange { value, expected });
        }
        Ok(value)
    }

    fn wire_axis(axis: Axis) -> v1::NudgeAxis {
        match axis {
            Axis::X => v1::NudgeAxis::X,
            Axis::Y => v1::NudgeAxis::Y,
            Axis::Z => v1::NudgeAxis::Z,
        }
    }

    /// The operator's side of `NudgeRegistration`: the session is the request's.
    impl From<&Nudge> for v1::nudge_registration::Adjustment {
        fn from(nudge: &Nudge) -> Self {
            use v1::nudge_registration::Adjustment;
            use v1::single_axis::Amount;
            let single = |axis: Axis, amount: Amount| {
                Adjustment::SingleAxis(v1::SingleAxis {
                    axis: wire_axis(axis).into(),
                    amount: Some(amount),
                })
            };
            match *nudge {
                Nudge::SixDof(delta) => Adjustment::DeltaImageFromImage((&delta).into()),
                Nudge::Translate { axis, distance_mm } => {
                    single(axis, Amount::TranslateMm(distance_mm))
                }
                Nudge::Rotate { axis, angle_deg } => single(axis, Amount::RotateDeg(angle_deg)),
                Nudge::Undo => Adjustment::Undo(true),
            }
        }
    }

    impl TryFrom<&v1::NudgeRegistration> for Nudge {
        type Error = ConversionError;

        fn try_from(wire: &v1::NudgeRegistration) -> Result<Self, ConversionError> {
            use v1::nudge_registration::Adjustment;
            use v1::single_axis::Amount;
            let at = |field: &str| format!("surgnav.v1.NudgeRegistration.{field}");
            match &wire.adjustment {
                None => Err(ConversionError::new(at("adjustment"), Fault::Missing)),
                Some(Adjustment::Undo(true)) => Ok(Nudge::Undo),
                Some(Adjustment::Undo(false)) => Err(ConversionError::new(
                    at("undo"),
                    Fault::OutOfRange {
                        value: 0.0,
                        expected: "true (false asks for nothing)",
                    },
                )),
                Some(Adjustment::DeltaImageFromImage(delta)) => {
                    let delta: Isometry3<f64> =
                        rigid(&delta.row_major).at(&at("delta_image_from_image.row_major"))?;
                    Ok(Nudge::SixDof(delta))
                }
                Some(Adjustment::SingleAxis(single)) => {
                    let axis = axis(single.axis).at(&at("single_axis.axis"))?;
                    match single.amount {
                        Some(Amount::TranslateMm(mm)) => Ok(Nudge::Translate {
                            axis,
                            distance_mm: finite_amount(mm, 50.0, "|translate_mm| <= 50")
                                .at(&at("single_axis.translate_mm"))?,
                        }),
                        Some(Amount::RotateDeg(deg)) => Ok(Nudge::Rotate {
                            axis,
                            angle_deg: finite_amount(deg, 45.0, "|rotate_deg| <= 45")
                                .at(&at("single_axis.rotate_deg"))?,
                        }),
                        None => Err(ConversionError::new(
                            at("single_axis.amount"),
                            Fault::Missing,
                        )),
                    }
                }
            }
        }
    }

    // -- wire → domain (the operator's side of the session calls) --------------------------
    //
    // Each message's fields are converted by a function with paths relative to the message;
    // the `TryFrom` impls prefix the message's name, so a nested result reads
    // `surgnav.v1.CalibrationProgress.result.tip_offset_mm`.

    const CALIBRATION_RESULT: &str = "surgnav.v1.CalibrationResult";
    const CALIBRATION_PROGRESS: &str = "surgnav.v1.CalibrationProgress";
    const LANDMARK_CAPTURE: &str = "surgnav.v1.LandmarkCapture";
    const VERIFICATION: &str = "surgnav.v1.Verification";
    const REGISTRATION_RESULT: &str = "surgnav.v1.RegistrationResult";

    /// Largest |‖d‖ − 1| accepted for a shaft direction: the server sends a normalised f64
    /// vector, a few ulps off; anything further is not a direction.
    pub const UNIT_TOLERANCE: f64 = 1e-6;

    fn vec3(value: &Option<v1::Vec3>, field: &str) -> Result<[f64; 3], ConversionError> {
        let v = super::required(value, field)?;
        super::finite(&[v.x, v.y, v.z]).at(field)?;
        Ok([v.x, v.y, v.z])
    }

    fn unit_vec3(v: &v1::Vec3, field: &str) -> Result<[f64; 3], ConversionError> {
        super::finite(&[v.x, v.y, v.z]).at(field)?;
        let norm = (v.x * v.x + v.y * v.y + v.z * v.z).sqrt();
        if (norm - 1.0).abs() > UNIT_TOLERANCE {
            return Err(Fault::OutOfRange {
                value: norm,
                expected: "a unit vector (norm 1)",
            })
            .at(field);
        }
        Ok([v.x, v.y, v.z])
    }

    fn non_empty(value: &str) -> Option<String> {
        (!value.is_empty()).then(|| value.to_owned())
    }

    fn count(value: u32) -> usize {
        usize::try_from(value).unwrap_or(usize::MAX)
    }

    fn pivot_frame(w: &v1::PivotFrame) -> PivotFrame {
        if w.reference_body.is_empty() {
            PivotFrame::World {
                reason: w.world_reason.clone(),
            }
        } else {
            PivotFrame::Reference {
                body: w.reference_body.clone(),
                frames: count(w.reference_frames),
                tool_frames: count(w.tool_frames),
            }
        }
    }

    fn calibration(w: &v1::CalibrationResult) -> Result<CalibrationRecord, ConversionError> {
        Ok(CalibrationRecord {
            calibration_id: w.calibration_id.clone(),
            tool_id: w.tool_id.clone(),
            method: method(w.method).at("method")?,
            tip_offset_mm: vec3(&w.tip_offset_mm, "tip_offset_mm")?,
            shaft_direction: w
                .shaft_direction
                .as_ref()
                .map(|d| unit_vec3(d, "shaft_direction"))
                .transpose()?,
            rms_residual_mm: w.rms_residual_mm,
            angular_spread_deg: w.angular_spread_deg,
            samples_used: w.samples_used,
            samples_rejected: w.samples_rejected,
            rotation_range_deg: w.rotation_range_deg,
            device_id: w.device_id.clone(),
            completed_unix_ms: w.completed_unix_ms,
            pivot_frame: w.pivot_frame.as_ref().map(pivot_frame),
        })
    }

    impl TryFrom<&v1::CalibrationResult> for CalibrationRecord {
        type Error = ConversionError;

        fn try_from(w: &v1::CalibrationResult) -> Result<Self, ConversionError> {
            calibration(w).map_err(|e| e.within(CALIBRATION_RESULT))
        }
    }

    /// `surgnav.v1.CalibrationPhase` (an enum field's raw value) with the failure it carries
    /// (`failed`, `failure`). `WAITING_FOR_TOOL` and `CAPTURING` are both collecting (with and
    /// without samples); `DONE` is accepted. `COMPUTING` has no [`StepPhase`]: the session
    /// computes within the step that captured, and the server never sends it.
    pub fn calibration_phase(
        value: i32,
        failed: Option<&v1::StepFailure>,
        text: &str,
    ) -> Result<StepPhase, Fault> {
        use v1::CalibrationPhase as W;
        match W::try_from(value) {
            Ok(W::WaitingForTool | W::Capturing) => Ok(StepPhase::Collecting),
            Ok(W::Pending) => Ok(StepPhase::Pending),
            Ok(W::Done) => Ok(StepPhase::Accepted),
            Ok(W::Rejected) => Ok(StepPhase::Rejected),
            Ok(W::Failed) => Ok(StepPhase::Failed(failure(failed, text)?)),
            Ok(W::Cancelled) => Ok(StepPhase::Cancelled),
            Ok(W::Computing) => Err(Fault::OutOfRange {
                value: f64::from(value),
                expected: "a phase a session step has (COMPUTING is not one)",
            }),
            Ok(W::Unspecified) => Err(Fault::Unspecified),
            Err(_) => Err(Fault::UnknownEnum { value }),
        }
    }

    /// A calibration's progress. Landmark captures and verifications in progress travel as
    /// `CalibrationProgress` too, with no method and without their landmark: no [`StepKind`]
    /// can be made of them, so they fail here on `method` (UNSPECIFIED).
    impl TryFrom<&v1::CalibrationProgress> for StepStatus {
        type Error = ConversionError;

        fn try_from(w: &v1::CalibrationProgress) -> Result<Self, ConversionError> {
            let convert = || -> Result<Self, ConversionError> {
                Ok(StepStatus {
                    step_id: w.calibration_id.clone(),
                    kind: StepKind::Calibration {
                        tool_id: w.tool_id.clone(),
                        method: method(w.method).at("method")?,
                        // Not on the wire.
                        hole: None,
                    },
                    phase: calibration_phase(w.phase, w.failed.as_ref(), &w.failure).at("phase")?,
                    review: w.review,
                    samples: w.samples,
                    elapsed_s: w.elapsed_s,
                    duration_s: w.duration_s,
                    rotation_range_deg: w.rotation_range_deg,
                    device_id: non_empty(&w.device_id),
                    outcome: w
                        .result
                        .as_ref()
                        .map(|r| calibration(r).at("result").map(Outcome::Calibration))
                        .transpose()?,
                })
            };
            convert().map_err(|e| e.within(CALIBRATION_PROGRESS))
        }
    }

    impl TryFrom<&v1::LandmarkCapture> for LandmarkRecord {
        type Error = ConversionError;

        /// `fle` stays `None`: the capture's error model is not on the wire.
        fn try_from(w: &v1::LandmarkCapture) -> Result<Self, ConversionError> {
            let convert = || -> Result<Self, ConversionError> {
                Ok(LandmarkRecord {
                    landmark_id: w.landmark_id.clone(),
                    tool_id: w.tool_id.clone(),
                    tip_in_reference_mm: vec3(&w.tip_in_reference_mm, "tip_in_reference_mm")?,
                    spread_mm: w.spread_mm,
                    samples: w.samples,
                    device_id: w.device_id.clone(),
                    fle: None,
                    tip_calibration_id: (!w.tip_calibration_id.is_empty())
                        .then(|| w.tip_calibration_id.clone()),
                    selection: (!w.selection.is_empty()).then(|| w.selection.clone()),
                })
            };
            convert().map_err(|e| e.within(LANDMARK_CAPTURE))
        }
    }

    impl From<&SessionNotice> for v1::SessionNotice {
        fn from(notice: &SessionNotice) -> Self {
            use v1::session_notice::Notice;
            Self {
                notice: Some(match notice {
                    SessionNotice::VerificationFailed(record) => {
                        Notice::VerificationFailed(record.into())
                    }
                    SessionNotice::VerificationPassed(record) => {
                        Notice::VerificationPassed(record.into())
                    }
                    SessionNotice::ServerAlarms(alarms) => Notice::ServerAlarms(v1::ServerAlarms {
                        alarms: alarms.clone(),
                    }),
                    SessionNotice::AcceptedPoints(lists) => {
                        Notice::AcceptedPoints(v1::AcceptedPointLists {
                            lists: lists.iter().map(wire_point_list).collect(),
                        })
                    }
                }),
            }
        }
    }

    impl TryFrom<&v1::SessionNotice> for SessionNotice {
        type Error = ConversionError;

        fn try_from(w: &v1::SessionNotice) -> Result<Self, ConversionError> {
            use v1::session_notice::Notice;
            match &w.notice {
                Some(Notice::VerificationFailed(v)) => {
                    VerificationRecord::try_from(v).map(SessionNotice::VerificationFailed)
                }
                Some(Notice::VerificationPassed(v)) => {
                    VerificationRecord::try_from(v).map(SessionNotice::VerificationPassed)
                }
                Some(Notice::ServerAlarms(a)) => Ok(SessionNotice::ServerAlarms(a.alarms.clone())),
                Some(Notice::AcceptedPoints(a)) => indexed(&a.lists, "lists", point_list)
                    .map(SessionNotice::AcceptedPoints)
                    .map_err(|e| e.within("surgnav.v1.SessionNotice.accepted_points")),
                None => Err(ConversionError::new(
                    "surgnav.v1.SessionNotice.notice",
                    Fault::Missing,
                )),
            }
        }
    }

    fn wire_point_list(list: &PlannedPointList) -> v1::PlannedPointList {
        v1::PlannedPointList {
            proposal_id: list.proposal_id.clone(),
            proposed_by: list.proposed_by.clone(),
            points: list
                .points
                .iter()
                .map(|p| v1::PlannedPoint {
                    name: p.name.clone(),
                    group: p.group.clone(),
                    position_image_mm: Some(v1::Vec3::from(&p.position_image_mm)),
                })
                .collect(),
        }
    }

    fn point_list(w: &v1::PlannedPointList) -> Result<PlannedPointList, ConversionError> {
        let point = |p: &v1::PlannedPoint| -> Result<PlannedPoint, ConversionError> {
            let position = p
                .position_image_mm
                .as_ref()
                .ok_or_else(|| ConversionError::new("position_image_mm", Fault::Missing))?;
            Ok(PlannedPoint {
                name: p.name.clone(),
                group: p.group.clone(),
                position_image_mm: Point3::try_from(position).at("position_image_mm")?,
            })
        };
        Ok(PlannedPointList {
            proposal_id: w.proposal_id.clone(),
            proposed_by: w.proposed_by.clone(),
            points: indexed(&w.points, "points", point)?,
        })
    }

    impl TryFrom<&v1::Verification> for VerificationRecord {
        type Error = ConversionError;

        fn try_from(w: &v1::Verification) -> Result<Self, ConversionError> {
            if !w.error_mm.is_finite() {
                return Err(ConversionError::new(
                    format!("{VERIFICATION}.error_mm"),
                    Fault::NotFinite { index: 0 },
                ));
            }
            Ok(VerificationRecord {
                landmark_id: w.landmark_id.clone(),
                tool_id: w.tool_id.clone(),
                error_mm: w.error_mm,
                tolerance_mm: w.tolerance_mm,
                within_tolerance: w.within_tolerance,
                device_id: w.device_id.clone(),
                completed_unix_ms: w.completed_unix_ms,
            })
        }
    }

    /// A `surgnav.v1.RegistrationResult` as it arrives where it may hold manual nudges (the
    /// answer to accepting or nudging one, a session's registration in force). The wire sends
    /// the pose with the nudges in it and how many there were, but neither the pose as
    /// computed nor the undo stack, so this is less than an [`ActiveRegistration`]; without
    /// nudges it is all of one.
    #[derive(Debug, Clone, PartialEq)]
    pub struct ReceivedRegistration {
        /// The registration's figures, its `reference_from_image` the pose **in force**: the
        /// pose as computed only while `nudges` is 0.
        pub registration: RegistrationRecord,
        /// Manual nudges applied since it was computed.
        pub nudges: u32,
    }

    fn registration(w: &v1::RegistrationResult) -> Result<RegistrationRecord, ConversionError> {
        let pose = super::required(&w.reference_from_image, "reference_from_image")?;
        // Checked rigid, kept as sent: the numbers the server computed, bit for bit.
        rigid(&pose.row_major).at("reference_from_image.row_major")?;
        let reference_from_image: [f64; 16] =
            pose.row_major.as_slice().try_into().map_err(|_| {
                ConversionError::new(
                    "reference_from_image.row_major",
                    Fault::WrongLength {
                        expected: 16,
                        actual: pose.row_major.len(),
                    },
                )
            })?;
        // NaN says "none"; proto3 reads 0 from a server that does not send it.
        let expected_fre_mm = match w.expected_fre_mm {
            v if v.is_nan() || v == 0.0 => None,
            v if v.is_finite() && v > 0.0 => Some(v),
            value => {
                return Err(Fault::OutOfRange {
                    value,
                    expected: "a positive number of mm (NaN or 0 for none)",
                })
                .at("expected_fre_mm");
            }
        };
        Ok(RegistrationRecord {
            registration_id: w.registration_id.clone(),
            reference_body: w.reference_body.clone(),
            reference_from_image,
            fre_mm: w.fre_mm,
            points: super::indexed(&w.points, "points", |p| {
                Ok(PointResidualRecord {
                    landmark_id: p.landmark_id.clone(),
                    residual_mm: p.residual_mm,
                    leave_one_out_error_mm: (!p.leave_one_out_error_mm.is_nan())
                        .then_some(p.leave_one_out_error_mm),
                    outlier: p.outlier,
                })
            })?,
            estimated_fle_mm: w.estimated_fle_mm,
            targets: super::indexed(&w.predicted_tre, "predicted_tre", |t| {
                Ok(TargetRecord {
                    target_id: t.target_id.clone(),
                    predicted_tre_mm: t.predicted_tre_mm,
                    measured_error_mm: t.measured.then_some(t.measured_error_mm),
                })
            })?,
            accepted: w.accepted,
            tre_model: w.tre_model.clone(),
            expected_fre_mm,
            proposed_by: (!w.proposed_by.is_empty()).then(|| w.proposed_by.clone()),
            surface: w
                .surface
                .as_ref()
                .map(|f| surface_fit(f).at("surface"))
                .transpose()?,
        })
    }

    /// A registration as computed (pending, or in force and never nudged). One with nudges is
    /// refused on `nudges`: its pose is not the computed one (see [`ReceivedRegistration`]).
    impl TryFrom<&v1::RegistrationResult> for RegistrationRecord {
        type Error = ConversionError;

        fn try_from(w: &v1::RegistrationResult) -> Result<Self, ConversionError> {
            let convert = || -> Result<Self, ConversionError> {
                if w.nudges != 0 {
                    return Err(Fault::OutOfRange {
                        value: f64::from(w.nudges),
                        expected: "0 (a nudged registration's computed pose is not on the wire)",
                    })
                    .at("nudges");
                }
                registration(w)
            };
            convert().map_err(|e| e.within(REGISTRATION_RESULT))
        }
    }

    impl TryFrom<&v1::RegistrationResult> for ReceivedRegistration {
        type Error = ConversionError;

        fn try_from(w: &v1::RegistrationResult) -> Result<Self, ConversionError> {
            Ok(ReceivedRegistration {
                registration: registration(w).map_err(|e| e.within(REGISTRATION_RESULT))?,
                nudges: w.nudges,
            })
        }
    }
}

pub use session::method as calibration_method;
pub use session::{ReceivedRegistration, UNIT_TOLERANCE, calibration_phase};

/// A device's record and calibration steps (surgnav.v1 device.proto): server → operator only.
mod device {
    use surgnav_core::camera::Intrinsics;
    use surgnav_core::session::{
        CameraCalibrationStatus, CameraIntrinsicsRecord, DEVICE_FILE_SCHEMA, DeviceRecord,
        IntrinsicsMethod, PrintScaleEstimateRecord, PrintScaleRecord, PrintScaleStatus,
        RefusedView, SessionJoin, StepPhase, TimeOffsetRecord, TimeOffsetStatus,
    };

    use super::step::{failure, wire_failure};
    use super::{At, ConversionError, Fault};
    use crate::v1;

    /// A device step's wire phase, with its failure text and message.
    fn phase(p: &StepPhase) -> (v1::DeviceStepPhase, String, Option<v1::StepFailure>) {
        let wire = match p {
            StepPhase::Collecting => v1::DeviceStepPhase::Collecting,
            StepPhase::Pending => v1::DeviceStepPhase::Pending,
            StepPhase::Accepted => v1::DeviceStepPhase::Accepted,
            StepPhase::Rejected => v1::DeviceStepPhase::Rejected,
            StepPhase::Failed(_) => v1::DeviceStepPhase::Failed,
            StepPhase::Cancelled => v1::DeviceStepPhase::Cancelled,
        };
        let (text, failed) = wire_failure(p);
        (wire, text, failed)
    }

    impl From<&CameraIntrinsicsRecord> for v1::CameraIntrinsicsEstimate {
        fn from(r: &CameraIntrinsicsRecord) -> Self {
            Self {
                camera_id: r.camera_id,
                intrinsics: Some(v1::CameraIntrinsics::from(&r.intrinsics)),
                method: r.method.name().to_owned(),
                board: r.board.clone(),
                reprojection_rms_px: r.reprojection_rms_px,
                views_used: r.views_used,
                intrinsics_std_px: r.intrinsics_std_px.to_vec(),
                announced: Some(v1::CameraIntrinsics::from(&r.announced)),
                announced_focal_error_pct: r.announced_focal_error_pct.to_vec(),
                announced_principal_point_error_px: r.announced_principal_point_error_px.to_vec(),
                estimated_unix_ms: r.estimated_unix_ms,
                accepted_unix_ms: r.accepted_unix_ms,
            }
        }
    }

    impl From<&TimeOffsetRecord> for v1::TimeOffsetEstimate {
        fn from(r: &TimeOffsetRecord) -> Self {
            Self {
                offset_ms: r.offset_ms,
                uncertainty_ms: r.uncertainty_ms,
                residual_rms_mm: r.residual_rms_mm,
                uncompensated_residual_rms_mm: r.uncompensated_residual_rms_mm,
                rms_speed_mm_per_s: r.rms_speed_mm_per_s,
                samples_used: r.samples_used,
                body_id: r.body_id.clone(),
                estimated_unix_ms: r.estimated_unix_ms,
                accepted_unix_ms: r.accepted_unix_ms,
            }
        }
    }

    impl From<&CameraCalibrationStatus> for v1::CameraCalibrationStatus {
        fn from(s: &CameraCalibrationStatus) -> Self {
            let (phase, failure, failed) = phase(&s.phase);
            Self {
                calibration_id: s.calibration_id.clone(),
                device_id: s.device_id.clone(),
                camera_id: s.camera_id,
                phase: phase.into(),
                failure,
                failed,
                frames_seen: s.frames_seen,
                views_accepted: s.views_accepted,
                views_required: s.views_required,
                views_refused: s.views_refused,
                recent_refusals: s
                    .recent_refusals
                    .iter()
                    .map(|r| v1::RefusedView {
                        frame_sequence: r.frame_sequence,
                        reason: r.reason.clone(),
                    })
                    .collect(),
                covered_cells: s.covered_cells.clone(),
                grid_cols: s.grid_cols,
                grid_rows: s.grid_rows,
                coverage: s.coverage,
                required_coverage: s.required_coverage,
                missing_tilts: s.missing_tilts.clone(),
                elapsed_s: s.elapsed_s,
                duration_s: s.duration_s,
                result: s.result.as_ref().map(v1::CameraIntrinsicsEstimate::from),
            }
        }
    }

    impl From<&TimeOffsetStatus> for v1::TimeOffsetStatus {
        fn from(s: &TimeOffsetStatus) -> Self {
            let (phase, failure, failed) = phase(&s.phase);
            Self {
                estimate_id: s.estimate_id.clone(),
                device_id: s.device_id.clone(),
                body_id: s.body_id.clone(),
                phase: phase.into(),
                failure,
                failed,
                samples: s.samples,
                samples_required: s.samples_required,
                elapsed_s: s.elapsed_s,
                duration_s: s.duration_s,
                result: s.result.as_ref().map(v1::TimeOffsetEstimate::from),
            }
        }
    }

    impl From<&PrintScaleEstimateRecord> for v1::PrintScaleEstimate {
        fn from(r: &PrintScaleEstimateRecord) -> Self {
            Self {
                body_id: r.body_id.clone(),
                scale: r.scale,
                uncertainty: r.uncertainty,
                samples_used: r.samples_used,
                markers: r.markers.clone(),
                warning: r.warning,
                warn_threshold_pct: r.warn_threshold_pct,
            }
        }
    }

    impl From<&PrintScaleRecord> for v1::PrintScaleCorrection {
        fn from(r: &PrintScaleRecord) -> Self {
            Self {
                marker: r.marker.clone(),
                body_id: r.body_id.clone(),
                scale: r.scale,
                uncertainty: r.uncertainty,
                samples_used: r.samples_used,
                device_id: r.device_id.clone(),
                accepted_unix_ms: r.accepted_unix_ms,
            }
        }
    }

    impl From<&PrintScaleStatus> for v1::PrintScaleStatus {
        fn from(s: &PrintScaleStatus) -> Self {
            let (phase, failure, failed) = phase(&s.phase);
            Self {
                estimate_id: s.estimate_id.clone(),
                device_id: s.device_id.clone(),
                session_id: s.session_id.clone(),
                body_id: s.body_id.clone(),
                phase: phase.into(),
                failure,
                failed,
                frames: s.frames,
                frames_required: s.frames_required,
                result: s.result.as_ref().map(v1::PrintScaleEstimate::from),
            }
        }
    }

    impl From<&DeviceRecord> for v1::DeviceRecord {
        /// The record alone: `file` and the steps are the server's to fill in.
        fn from(r: &DeviceRecord) -> Self {
            Self {
                device_id: r.device_id.clone(),
                sessions: r
                    .sessions
                    .values()
                    .map(|j| v1::SessionJoin {
                        session_id: j.session_id.clone(),
                        first_joined_unix_ms: j.first_joined_unix_ms,
                        last_joined_unix_ms: j.last_joined_unix_ms,
                        joins: j.joins,
                    })
                    .collect(),
                last_session: r.last_session.clone().unwrap_or_default(),
                cameras: r
                    .cameras
                    .values()
                    .map(v1::CameraIntrinsicsEstimate::from)
                    .collect(),
                time_offset: r.time_offset.as_ref().map(v1::TimeOffsetEstimate::from),
                file: String::new(),
                camera_calibration: None,
                time_offset_estimate: None,
                print_scale: None,
            }
        }
    }

    // -- wire → domain (the operator's side of the device calls) ---------------------------

    const CAMERA_INTRINSICS_ESTIMATE: &str = "surgnav.v1.CameraIntrinsicsEstimate";
    const TIME_OFFSET_ESTIMATE: &str = "surgnav.v1.TimeOffsetEstimate";
    const CAMERA_CALIBRATION_STATUS: &str = "surgnav.v1.CameraCalibrationStatus";
    const TIME_OFFSET_STATUS: &str = "surgnav.v1.TimeOffsetStatus";
    const PRINT_SCALE_ESTIMATE: &str = "surgnav.v1.PrintScaleEstimate";
    const PRINT_SCALE_STATUS: &str = "surgnav.v1.PrintScaleStatus";
    const PRINT_SCALE_CORRECTION: &str = "surgnav.v1.PrintScaleCorrection";
    const DEVICE_RECORD: &str = "surgnav.v1.DeviceRecord";

    /// `surgnav.v1.DeviceStepPhase` (an enum field's raw value) with the failure it carries
    /// (`failed`, `failure`).
    pub fn device_phase(
        value: i32,
        failed: Option<&v1::StepFailure>,
        text: &str,
    ) -> Result<StepPhase, Fault> {
        use v1::DeviceStepPhase as W;
        match W::try_from(value) {
            Ok(W::Collecting) => Ok(StepPhase::Collecting),
            Ok(W::Pending) => Ok(StepPhase::Pending),
            Ok(W::Accepted) => Ok(StepPhase::Accepted),
            Ok(W::Rejected) => Ok(StepPhase::Rejected),
            Ok(W::Failed) => Ok(StepPhase::Failed(failure(failed, text)?)),
            Ok(W::Cancelled) => Ok(StepPhase::Cancelled),
            Ok(W::Unspecified) => Err(Fault::Unspecified),
            Err(_) => Err(Fault::UnknownEnum { value }),
        }
    }

    /// Exactly `N` finite values.
    fn fixed<const N: usize>(values: &[f64]) -> Result<[f64; N], Fault> {
        let array: [f64; N] = values.try_into().map_err(|_| Fault::WrongLength {
            expected: N,
            actual: values.len(),
        })?;
        super::finite(&array)?;
        Ok(array)
    }

    fn intrinsics_method(name: &str) -> Result<IntrinsicsMethod, Fault> {
        match name {
            n if n == IntrinsicsMethod::Charuco.name() => Ok(IntrinsicsMethod::Charuco),
            _ => Err(Fault::UnknownName {
                name: name.to_owned(),
                expected: "charuco",
            }),
        }
    }

    fn intrinsics(
        value: &Option<v1::CameraIntrinsics>,
        field: &str,
    ) -> Result<Intrinsics, ConversionError> {
        Intrinsics::try_from(super::required(value, field)?).at(field)
    }

    fn intrinsics_estimate(
        w: &v1::CameraIntrinsicsEstimate,
    ) -> Result<CameraIntrinsicsRecord, ConversionError> {
        Ok(CameraIntrinsicsRecord {
            camera_id: w.camera_id,
            intrinsics: intrinsics(&w.intrinsics, "intrinsics")?,
            method: intrinsics_method(&w.method).at("method")?,
            board: w.board.clone(),
            reprojection_rms_px: w.reprojection_rms_px,
            views_used: w.views_used,
            intrinsics_std_px: fixed(&w.intrinsics_std_px).at("intrinsics_std_px")?,
            announced: intrinsics(&w.announced, "announced")?,
            announced_focal_error_pct: fixed(&w.announced_focal_error_pct)
                .at("announced_focal_error_pct")?,
            announced_principal_point_error_px: fixed(&w.announced_principal_point_error_px)
                .at("announced_principal_point_error_px")?,
            estimated_unix_ms: w.estimated_unix_ms,
            accepted_unix_ms: w.accepted_unix_ms,
        })
    }

    impl TryFrom<&v1::CameraIntrinsicsEstimate> for CameraIntrinsicsRecord {
        type Error = ConversionError;

        fn try_from(w: &v1::CameraIntrinsicsEstimate) -> Result<Self, ConversionError> {
            intrinsics_estimate(w).map_err(|e| e.within(CAMERA_INTRINSICS_ESTIMATE))
        }
    }

    fn time_offset_estimate(
        w: &v1::TimeOffsetEstimate,
    ) -> Result<TimeOffsetRecord, ConversionError> {
        // Frames are re-stamped with it.
        super::finite(&[w.offset_ms]).at("offset_ms")?;
        Ok(TimeOffsetRecord {
            offset_ms: w.offset_ms,
            uncertainty_ms: w.uncertainty_ms,
            residual_rms_mm: w.residual_rms_mm,
            uncompensated_residual_rms_mm: w.uncompensated_residual_rms_mm,
            rms_speed_mm_per_s: w.rms_speed_mm_per_s,
            samples_used: w.samples_used,
            body_id: w.body_id.clone(),
            estimated_unix_ms: w.estimated_unix_ms,
            accepted_unix_ms: w.accepted_unix_ms,
        })
    }

    impl TryFrom<&v1::TimeOffsetEstimate> for TimeOffsetRecord {
        type Error = ConversionError;

        fn try_from(w: &v1::TimeOffsetEstimate) -> Result<Self, ConversionError> {
            time_offset_estimate(w).map_err(|e| e.within(TIME_OFFSET_ESTIMATE))
        }
    }

    fn camera_calibration(
        w: &v1::CameraCalibrationStatus,
    ) -> Result<CameraCalibrationStatus, ConversionError> {
        Ok(CameraCalibrationStatus {
            calibration_id: w.calibration_id.clone(),
            device_id: w.device_id.clone(),
            camera_id: w.camera_id,
            phase: device_phase(w.phase, w.failed.as_ref(), &w.failure).at("phase")?,
            frames_seen: w.frames_seen,
            views_accepted: w.views_accepted,
            views_required: w.views_required,
            views_refused: w.views_refused,
            recent_refusals: w
                .recent_refusals
                .iter()
                .map(|r| RefusedView {
                    frame_sequence: r.frame_sequence,
                    reason: r.reason.clone(),
                })
                .collect(),
            covered_cells: w.covered_cells.clone(),
            grid_cols: w.grid_cols,
            grid_rows: w.grid_rows,
            coverage: w.coverage,
            required_coverage: w.required_coverage,
            missing_tilts: w.missing_tilts.clone(),
            elapsed_s: w.elapsed_s,
            duration_s: w.duration_s,
            result: w
                .result
                .as_ref()
                .map(|r| intrinsics_estimate(r).at("result"))
                .transpose()?,
        })
    }

    impl TryFrom<&v1::CameraCalibrationStatus> for CameraCalibrationStatus {
        type Error = ConversionError;

        fn try_from(w: &v1::CameraCalibrationStatus) -> Result<Self, ConversionError> {
            camera_calibration(w).map_err(|e| e.within(CAMERA_CALIBRATION_STATUS))
        }
    }

    fn time_offset(w: &v1::TimeOffsetStatus) -> Result<TimeOffsetStatus, ConversionError> {
        Ok(TimeOffsetStatus {
            estimate_id: w.estimate_id.clone(),
            device_id: w.device_id.clone(),
            body_id: w.body_id.clone(),
            phase: device_phase(w.phase, w.failed.as_ref(), &w.failure).at("phase")?,
            samples: w.samples,
            samples_required: w.samples_required,
            elapsed_s: w.elapsed_s,
            duration_s: w.duration_s,
            result: w
                .result
                .as_ref()
                .map(|r| time_offset_estimate(r).at("result"))
                .transpose()?,
        })
    }

    impl TryFrom<&v1::TimeOffsetStatus> for TimeOffsetStatus {
        type Error = ConversionError;

        fn try_from(w: &v1::TimeOffsetStatus) -> Result<Self, ConversionError> {
            time_offset(w).map_err(|e| e.within(TIME_OFFSET_STATUS))
        }
    }

    fn positive_scale(scale: f64) -> Result<f64, Fault> {
        if scale.is_finite() && scale > 0.0 {
            Ok(scale)
        } else {
            Err(Fault::OutOfRange {
                value: scale,
                expected: "a positive scale",
            })
        }
    }

    fn print_scale_estimate(
        w: &v1::PrintScaleEstimate,
    ) -> Result<PrintScaleEstimateRecord, ConversionError> {
        Ok(PrintScaleEstimateRecord {
            body_id: w.body_id.clone(),
            scale: positive_scale(w.scale).at("scale")?,
            uncertainty: w.uncertainty,
            samples_used: w.samples_used,
            markers: w.markers.clone(),
            warning: w.warning,
            warn_threshold_pct: w.warn_threshold_pct,
        })
    }

    impl TryFrom<&v1::PrintScaleEstimate> for PrintScaleEstimateRecord {
        type Error = ConversionError;

        fn try_from(w: &v1::PrintScaleEstimate) -> Result<Self, ConversionError> {
            print_scale_estimate(w).map_err(|e| e.within(PRINT_SCALE_ESTIMATE))
        }
    }

    fn print_scale(w: &v1::PrintScaleStatus) -> Result<PrintScaleStatus, ConversionError> {
        Ok(PrintScaleStatus {
            estimate_id: w.estimate_id.clone(),
            device_id: w.device_id.clone(),
            session_id: w.session_id.clone(),
            body_id: w.body_id.clone(),
            phase: device_phase(w.phase, w.failed.as_ref(), &w.failure).at("phase")?,
            frames: w.frames,
            frames_required: w.frames_required,
            result: w
                .result
                .as_ref()
                .map(|r| print_scale_estimate(r).at("result"))
                .transpose()?,
        })
    }

    impl TryFrom<&v1::PrintScaleStatus> for PrintScaleStatus {
        type Error = ConversionError;

        fn try_from(w: &v1::PrintScaleStatus) -> Result<Self, ConversionError> {
            print_scale(w).map_err(|e| e.within(PRINT_SCALE_STATUS))
        }
    }

    impl TryFrom<&v1::PrintScaleCorrection> for PrintScaleRecord {
        type Error = ConversionError;

        fn try_from(w: &v1::PrintScaleCorrection) -> Result<Self, ConversionError> {
            Ok(PrintScaleRecord {
                marker: w.marker.clone(),
                body_id: w.body_id.clone(),
                scale: positive_scale(w.scale)
                    .at("scale")
                    .map_err(|e| e.within(PRINT_SCALE_CORRECTION))?,
                uncertainty: w.uncertainty,
                samples_used: w.samples_used,
                device_id: w.device_id.clone(),
                accepted_unix_ms: w.accepted_unix_ms,
            })
        }
    }

    /// The record alone: `file` and the latest steps (`camera_calibration`,
    /// `time_offset_estimate`, `print_scale`) are not part of a [`DeviceRecord`]; convert
    /// them with their own `TryFrom`s.
    impl TryFrom<&v1::DeviceRecord> for DeviceRecord {
        type Error = ConversionError;

        fn try_from(w: &v1::DeviceRecord) -> Result<Self, ConversionError> {
            let convert = || -> Result<Self, ConversionError> {
                let cameras = super::indexed(&w.cameras, "cameras", intrinsics_estimate)?;
                Ok(DeviceRecord {
                    schema: DEVICE_FILE_SCHEMA,
                    device_id: w.device_id.clone(),
                    sessions: w
                        .sessions
                        .iter()
                        .map(|j| {
                            let join = SessionJoin {
                                session_id: j.session_id.clone(),
                                first_joined_unix_ms: j.first_joined_unix_ms,
                                last_joined_unix_ms: j.last_joined_unix_ms,
                                joins: j.joins,
                            };
                            (j.session_id.clone(), join)
                        })
                        .collect(),
                    last_session: (!w.last_session.is_empty()).then(|| w.last_session.clone()),
                    cameras: cameras.into_iter().map(|c| (c.camera_id, c)).collect(),
                    time_offset: w
                        .time_offset
                        .as_ref()
                        .map(|t| time_offset_estimate(t).at("time_offset"))
                        .transpose()?,
                })
            };
            convert().map_err(|e| e.within(DEVICE_RECORD))
        }
    }
}

pub use device::device_phase;
