//! Wire round trips and conversion errors: every error names its field.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: a failed setup fails the test

use bytes::Bytes;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use proptest::prelude::*;
use prost::Message;
use surgnav_core::camera::{Distortion, Intrinsics, RadialTangential};
use surgnav_core::frame::{
    CameraFrame, FrameImage, HeadPose, ImageEncoding, PixelFormat, WorldTracking,
};
use surgnav_core::update::{
    BodyUpdate, CameraWorldPose, PoseQuality, StageTimings, ToolUpdate, TrackingState,
    TrackingUpdate,
};
use surgnav_proto::v1;
use surgnav_proto::{ConversionError, Fault};

/// f64 survives protobuf bit-exactly; the only loss is the quaternion ↔
/// matrix round trip, a few ulps.
const POSE_TOLERANCE: f64 = 1e-12;

fn pose(axis: [f64; 3], angle_deg: f64, translation_mm: [f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(Vector3::from(translation_mm)),
        UnitQuaternion::from_scaled_axis(Vector3::from(axis).normalize() * angle_deg.to_radians()),
    )
}

fn assert_pose_eq(a: &Isometry3<f64>, b: &Isometry3<f64>) {
    let d = (a.to_homogeneous() - b.to_homogeneous()).amax();
    assert!(d < POSE_TOLERANCE, "poses differ by {d}: {a} vs {b}");
}

fn hololens_intrinsics() -> Intrinsics {
    let rt = RadialTangential::from_opencv(&[-0.01, 0.002, 1e-4, -2e-4, 0.0005]).unwrap();
    Intrinsics::new(
        1280,
        720,
        [1010.5, 1011.2],
        [640.2, 359.7],
        Distortion::RadialTangential(rt),
    )
    .unwrap()
}

fn gray_frame() -> CameraFrame {
    let (w, h, stride) = (8u32, 4u32, 10u32);
    let data: Vec<u8> = (0..stride * h).map(|i| i as u8).collect();
    CameraFrame {
        sequence: 42,
        capture_time_ns: 1_700_000_000_123_456_789,
        hmd_from_camera: pose([0.2, 1.0, -0.3], 37.0, [12.5, -300.0, 1500.25]),
        camera_id: 1,
        intrinsics_override: Some(hololens_intrinsics()),
        image: FrameImage::new(
            PixelFormat::Gray8,
            ImageEncoding::Raw {
                stride_bytes: stride,
            },
            w,
            h,
            Bytes::from(data),
        )
        .unwrap(),
        world_tracking: Default::default(),
    }
}

/// Encodes and decodes through protobuf bytes, as the wire does.
fn through_bytes<M: Message + Default>(message: &M) -> M {
    M::decode(message.encode_to_vec().as_slice()).unwrap()
}

fn expect_error(result: Result<impl std::fmt::Debug, ConversionError>, field: &str) -> Fault {
    let error = result.expect_err("conversion should fail");
    assert_eq!(error.field, field, "wrong field in: {error}");
    assert!(
        error.to_string().starts_with(field),
        "message must lead with the field: {error}"
    );
    error.fault
}

#[test]
fn camera_frame_round_trips_through_bytes() {
    let frame = gray_frame();
    let wire = through_bytes(&v1::CameraFrame::from(&frame));
    let back = CameraFrame::try_from(wire).unwrap();
    assert_pose_eq(&back.hmd_from_camera, &frame.hmd_from_camera);
    assert_eq!(back.sequence, frame.sequence);
    assert_eq!(back.capture_time_ns, frame.capture_time_ns);
    assert_eq!(back.camera_id, frame.camera_id);
    assert_eq!(back.intrinsics_override, frame.intrinsics_override);
    assert_eq!(back.image, frame.image);
}

#[test]
fn head_pose_round_trips_through_bytes() {
    let head = HeadPose {
        timestamp_ns: -5,
        hmd_from_head: pose([1.0, 0.0, 0.0], 179.9, [0.0, 1.6e3, 0.0]),
    };
    let back = HeadPose::try_from(&through_bytes(&v1::HeadPose::from(&head))).unwrap();
    assert_eq!(back.timestamp_ns, head.timestamp_ns);
    assert_pose_eq(&back.hmd_from_head, &head.hmd_from_head);
}

fn tracking_update() -> TrackingUpdate {
    TrackingUpdate {
        frame_sequence: 7,
        capture_time_ns: 123,
        bodies: vec![
            BodyUpdate {
                body_id: "pointer".into(),
                state: TrackingState::Tracked,
                hmd_from_body: Some(pose([0.0, 0.0, 1.0], 90.0, [1.0, 2.0, 3.0])),
                quality: PoseQuality {
                    reprojection_rms_px: 0.21,
                    position_sigma_mm: 0.3,
                    rotation_sigma_deg: 0.12,
                    markers_used: 1,
                    corners_used: 4,
                },
            },
            BodyUpdate {
                body_id: "reference".into(),
                state: TrackingState::Extended { age_s: 0.75 },
                hmd_from_body: Some(pose([1.0, 1.0, 0.0], 10.0, [-1.0, 0.0, 700.0])),
                quality: PoseQuality::default(),
            },
            BodyUpdate {
                body_id: "calibrator".into(),
                state: TrackingState::Lost {
                    age_s: f64::INFINITY,
                },
                hmd_from_body: None,
                quality: PoseQuality::default(),
            },
        ],
        tools: vec![ToolUpdate {
            tool_id: "needle".into(),
            body_id: "pointer".into(),
            state: TrackingState::Extended { age_s: 0.5 },
            hmd_from_tip: Some(pose([0.0, 1.0, 0.0], 5.0, [0.0, 0.0, -150.0])),
        }],
        hmd_from_image: Some(pose([0.3, 0.3, 0.3], 45.0, [10.0, 20.0, 600.0])),
        timings: StageTimings {
            decode_us: 1,
            detect_us: 2,
            pose_us: 3,
            track_us: 4,
            total_us: 10,
        },
        frames_dropped: 2,
        server_receive_ns: 1_000,
        server_send_ns: 2_000,
        camera_world_pose: Default::default(),
    }
}

#[test]
fn tracking_update_round_trips_through_bytes() {
    let update = tracking_update();
    let back =
        TrackingUpdate::try_from(&through_bytes(&v1::TrackingUpdate::from(&update))).unwrap();
    // Poses round-trip within POSE_TOLERANCE, everything else exactly.
    let strip = |mut u: TrackingUpdate| {
        u.bodies.iter_mut().for_each(|b| b.hmd_from_body = None);
        u.tools.iter_mut().for_each(|t| t.hmd_from_tip = None);
        u.hmd_from_image = None;
        u
    };
    for (a, b) in update.bodies.iter().zip(&back.bodies) {
        match (&a.hmd_from_body, &b.hmd_from_body) {
            (Some(a), Some(b)) => assert_pose_eq(a, b),
            (None, None) => {}
            other => panic!("pose presence changed: {other:?}"),
        }
    }
    assert_pose_eq(
        back.tools[0].hmd_from_tip.as_ref().unwrap(),
        update.tools[0].hmd_from_tip.as_ref().unwrap(),
    );
    assert_pose_eq(
        back.hmd_from_image.as_ref().unwrap(),
        update.hmd_from_image.as_ref().unwrap(),
    );
    assert_eq!(strip(back), strip(update));
}

#[test]
fn control_envelopes_round_trip_through_bytes() {
    let hello = v1::ControlMessage {
        message: Some(v1::control_message::Message::Hello(v1::Hello {
            device_id: "hl2-0042".into(),
            kind: v1::DeviceKind::Hololens2.into(),
            protocol_version: surgnav_proto::PROTOCOL_VERSION,
            cameras: vec![v1::CameraDescription {
                camera_id: 1,
                name: "pv".into(),
                intrinsics: Some((&hololens_intrinsics()).into()),
            }],
            auth_token: "secret".into(),
            session_id: String::new(),
            software_version: "0.1.0".into(),
        })),
    };
    assert_eq!(through_bytes(&hello), hello);
    let command = v1::ControlMessage {
        message: Some(v1::control_message::Message::Command(v1::HeadsetCommand {
            command_id: 9,
            command: Some(v1::headset_command::Command::NudgeRegistration(
                v1::NudgeRegistration {
                    session_id: "s".into(),
                    adjustment: Some(v1::nudge_registration::Adjustment::SingleAxis(
                        v1::SingleAxis {
                            axis: v1::NudgeAxis::Z.into(),
                            amount: Some(v1::single_axis::Amount::TranslateMm(-0.5)),
                        },
                    )),
                },
            )),
        })),
    };
    assert_eq!(through_bytes(&command), command);
    let datagram = v1::Datagram {
        payload: Some(v1::datagram::Payload::Pong(v1::ClockPong {
            id: 3,
            client_send_ns: 1,
            server_receive_ns: 2,
            server_send_ns: 3,
        })),
    };
    assert_eq!(through_bytes(&datagram), datagram);
}

#[test]
fn scene_update_round_trips_through_bytes() {
    let scene = v1::SceneUpdate {
        revision: 4,
        change: Some(v1::scene_update::Change::Full(v1::Scene {
            models: vec![v1::Model {
                id: "head".into(),
                mesh: Some(v1::Mesh {
                    positions_mm_f32le: [0f32, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
                        .iter()
                        .flat_map(|v| v.to_le_bytes())
                        .collect(),
                    triangle_indices_u32le: [0u32, 1, 2]
                        .iter()
                        .flat_map(|v| v.to_le_bytes())
                        .collect(),
                }),
                appearance: Some(v1::Appearance {
                    red: 0.9,
                    green: 0.8,
                    blue: 0.7,
                    opacity: 0.5,
                    material: v1::Material::Transparent.into(),
                    visible: true,
                }),
            }],
            trajectories: vec![v1::Trajectory {
                id: "kocher-1".into(),
                entry_image_mm: Some((&Point3::new(1.0, 2.0, 3.0)).into()),
                exit_image_mm: Some((&Point3::new(4.0, 5.0, 6.0)).into()),
                guide_disk_fractions: vec![0.25, 0.5],
                appearance: None,
            }],
            ..Default::default()
        })),
    };
    assert_eq!(through_bytes(&scene), scene);
}

fn wire_pose(row_major: Vec<f64>) -> v1::RigidTransform {
    v1::RigidTransform { row_major }
}

fn identity_values() -> Vec<f64> {
    v1::RigidTransform::from(&Isometry3::identity()).row_major
}

#[test]
fn rigid_transform_rejects_wrong_length() {
    let fault = expect_error(Isometry3::try_from(&wire_pose(vec![1.0; 12])), "row_major");
    assert_eq!(
        fault,
        Fault::WrongLength {
            expected: 16,
            actual: 12
        }
    );
}

#[test]
fn rigid_transform_rejects_nan() {
    let mut m = identity_values();
    m[7] = f64::NAN;
    let fault = expect_error(Isometry3::try_from(&wire_pose(m)), "row_major");
    assert_eq!(fault, Fault::NotFinite { index: 7 });
}

#[test]
fn rigid_transform_rejects_non_orthonormal_rotation() {
    let mut m = identity_values();
    m[0] = 1.01; // a 1 % scale, as a wrong-unit or scaled matrix would carry
    let fault = expect_error(Isometry3::try_from(&wire_pose(m)), "row_major");
    assert!(matches!(fault, Fault::NotOrthonormal { deviation } if deviation > 0.01));
}

#[test]
fn rigid_transform_rejects_reflection() {
    let mut m = identity_values();
    m[10] = -1.0;
    let fault = expect_error(Isometry3::try_from(&wire_pose(m)), "row_major");
    assert!(matches!(fault, Fault::Reflection { .. }));
}

#[test]
fn rigid_transform_rejects_projective_last_row() {
    let mut m = identity_values();
    m[14] = 0.001;
    let fault = expect_error(Isometry3::try_from(&wire_pose(m)), "row_major");
    assert_eq!(
        fault,
        Fault::NotRigid {
            row: [0.0, 0.0, 0.001, 1.0]
        }
    );
}

#[test]
fn rigid_transform_accepts_f32_rounded_rotation() {
    let p = pose([0.3, -0.5, 0.8], 63.0, [100.0, 200.0, 300.0]);
    let m: Vec<f64> = v1::RigidTransform::from(&p)
        .row_major
        .iter()
        .map(|&v| f64::from(v as f32))
        .collect();
    let back = Isometry3::try_from(&wire_pose(m)).unwrap();
    assert!((back.rotation.angle_to(&p.rotation)).to_degrees() < 1e-4);
}

#[test]
fn camera_frame_error_names_missing_pose() {
    let mut wire = v1::CameraFrame::from(&gray_frame());
    wire.hmd_from_camera = None;
    let fault = expect_error(
        CameraFrame::try_from(wire),
        "surgnav.v1.CameraFrame.hmd_from_camera",
    );
    assert_eq!(fault, Fault::Missing);
}

#[test]
fn camera_frame_error_names_non_orthonormal_pose() {
    let mut wire = v1::CameraFrame::from(&gray_frame());
    if let Some(p) = wire.hmd_from_camera.as_mut() {
        p.row_major[1] += 0.2;
    }
    let fault = expect_error(
        CameraFrame::try_from(wire),
        "surgnav.v1.CameraFrame.hmd_from_camera.row_major",
    );
    assert!(matches!(fault, Fault::NotOrthonormal { .. }));
}

#[test]
fn camera_frame_error_names_short_payload() {
    let mut wire = v1::CameraFrame::from(&gray_frame());
    wire.data = wire.data.slice(..10);
    let fault = expect_error(CameraFrame::try_from(wire), "surgnav.v1.CameraFrame.data");
    assert!(fault.to_string().contains("needs 40 B"), "{fault}");
}

#[test]
fn camera_frame_error_names_stride_below_row() {
    let mut wire = v1::CameraFrame::from(&gray_frame());
    wire.pixel_format = v1::PixelFormat::Rgb8.into();
    let fault = expect_error(CameraFrame::try_from(wire), "surgnav.v1.CameraFrame.data");
    assert!(
        fault
            .to_string()
            .contains("stride 10 B is less than a row (24 B)"),
        "{fault}"
    );
}

#[test]
fn camera_frame_error_names_unspecified_pixel_format() {
    let mut wire = v1::CameraFrame::from(&gray_frame());
    wire.pixel_format = 0;
    let fault = expect_error(
        CameraFrame::try_from(wire),
        "surgnav.v1.CameraFrame.pixel_format",
    );
    assert_eq!(fault, Fault::Unspecified);
}

#[test]
fn camera_frame_error_names_unknown_encoding() {
    let mut wire = v1::CameraFrame::from(&gray_frame());
    wire.encoding = 99;
    let fault = expect_error(
        CameraFrame::try_from(wire),
        "surgnav.v1.CameraFrame.encoding",
    );
    assert_eq!(fault, Fault::UnknownEnum { value: 99 });
}

#[test]
fn intrinsics_errors_name_their_field() {
    let check = |edit: fn(&mut v1::CameraIntrinsics), field: &str, needle: &str| {
        let mut wire = v1::CameraFrame::from(&gray_frame());
        if let Some(k) = wire.intrinsics_override.as_mut() {
            edit(k);
        }
        let fault = expect_error(CameraFrame::try_from(wire), field);
        assert!(fault.to_string().contains(needle), "{field}: {fault}");
    };
    let field = "surgnav.v1.CameraFrame.intrinsics_override";
    check(|k| k.fx_px = 0.0, field, "focal length must be positive");
    check(|k| k.cy_px = f64::NAN, field, "not finite");
    check(|k| k.cx_px = 5000.0, field, "outside the 1280x720 image");
    check(|k| k.width_px = 0, field, "non-zero");
    check(
        |k| {
            if let Some(d) = k.distortion.as_mut() {
                d.coefficients.truncate(3);
            }
        },
        "surgnav.v1.CameraFrame.intrinsics_override.distortion.coefficients",
        "4, 5 or 8 coefficients, got 3",
    );
}

#[test]
fn intrinsics_in_the_wrong_unit_are_refused_as_implausible() {
    let check = |edit: fn(&mut v1::CameraIntrinsics), needle: &str| {
        let mut wire = v1::CameraFrame::from(&gray_frame());
        if let Some(k) = wire.intrinsics_override.as_mut() {
            edit(k);
        }
        let fault = expect_error(
            CameraFrame::try_from(wire),
            "surgnav.v1.CameraFrame.intrinsics_override",
        );
        assert!(matches!(fault, Fault::Implausible(_)), "{fault}");
        assert!(fault.to_string().contains(needle), "{fault}");
    };
    // A 4 mm lens's focal length in mm, not pixels.
    check(
        |k| {
            k.fx_px = 4.0;
            k.fy_px = 4.0;
        },
        "horizontal field of view",
    );
    // fy for another resolution.
    check(|k| k.fy_px = k.fx_px * 3.0, "different resolutions");
}

#[test]
fn a_camera_pose_in_another_scale_is_refused_as_implausible() {
    let mut frame = gray_frame();
    // Micrometres: 1.5 m reads as 1.5 km.
    frame.hmd_from_camera = pose([0.0, 1.0, 0.0], 10.0, [0.0, 1.5e6, -3.0e5]);
    let fault = expect_error(
        CameraFrame::try_from(v1::CameraFrame::from(&frame)),
        "surgnav.v1.CameraFrame.hmd_from_camera",
    );
    assert!(fault.to_string().contains("not in millimetres"), "{fault}");
    let pose_in_micrometres = v1::HeadPose::from(&HeadPose {
        timestamp_ns: 1,
        hmd_from_head: frame.hmd_from_camera,
    });
    let fault = expect_error(
        HeadPose::try_from(&pose_in_micrometres),
        "surgnav.v1.HeadPose.hmd_from_head",
    );
    assert!(matches!(fault, Fault::Implausible(_)), "{fault}");
}

#[test]
fn tracking_update_error_names_body_index() {
    let mut wire = v1::TrackingUpdate::from(&tracking_update());
    wire.bodies[1].hmd_from_body = None;
    let fault = expect_error(
        TrackingUpdate::try_from(&wire),
        "surgnav.v1.TrackingUpdate.bodies[1].hmd_from_body",
    );
    assert_eq!(fault, Fault::Missing);

    let mut wire = v1::TrackingUpdate::from(&tracking_update());
    wire.bodies[0].age_s = -1.0;
    let fault = expect_error(
        TrackingUpdate::try_from(&wire),
        "surgnav.v1.TrackingUpdate.bodies[0].age_s",
    );
    assert!(matches!(fault, Fault::OutOfRange { .. }));

    let mut wire = v1::TrackingUpdate::from(&tracking_update());
    wire.tools[0].state = 0;
    let fault = expect_error(
        TrackingUpdate::try_from(&wire),
        "surgnav.v1.TrackingUpdate.tools[0].state",
    );
    assert_eq!(fault, Fault::Unspecified);
}

#[test]
fn vec3_rejects_infinity() {
    let v = v1::Vec3 {
        x: 0.0,
        y: f64::INFINITY,
        z: 0.0,
    };
    assert_eq!(
        Point3::try_from(&v).unwrap_err().fault,
        Fault::NotFinite { index: 1 }
    );
}

proptest! {
    #[test]
    fn random_rigid_transforms_round_trip(
        axis in prop::array::uniform3(-1.0f64..1.0),
        angle_deg in -180.0f64..180.0,
        t in prop::array::uniform3(-5e3f64..5e3),
    ) {
        prop_assume!(Vector3::from(axis).norm() > 1e-3);
        let p = pose(axis, angle_deg, t);
        let back = Isometry3::try_from(&through_bytes(&v1::RigidTransform::from(&p))).unwrap();
        assert_pose_eq(&back, &p);
    }
}

// ---------------------------------------------------------------------------
// Session and device results: what the operator reads back

use std::collections::BTreeMap;
use surgnav_core::calibration::reference_pivot::PivotFrame;
use surgnav_core::geometry::rigid_to_row_major;
use surgnav_core::session::{
    ActiveRegistration, CalibrationRecord, CameraCalibrationStatus, CameraIntrinsicsRecord,
    DEVICE_FILE_SCHEMA, DeviceRecord, FailureCause, IntrinsicsMethod, LandmarkRecord, Method,
    Outcome, PointResidualRecord, PrintScaleEstimateRecord, PrintScaleRecord, PrintScaleStatus,
    RefusedView, RegistrationRecord, SessionJoin, StepFailure, StepKind, StepPhase, StepStatus,
    TargetRecord, TimeOffsetRecord, TimeOffsetStatus, VerificationRecord,
};
use surgnav_proto::convert::ReceivedRegistration;

/// Domain → wire → bytes → wire → domain gives the value back exactly.
fn round_trip<D, W>(domain: &D) -> D
where
    D: std::fmt::Debug + PartialEq,
    W: Message + Default + for<'a> From<&'a D>,
    for<'a> D: TryFrom<&'a W, Error = ConversionError>,
{
    let back = D::try_from(&through_bytes(&W::from(domain))).unwrap();
    assert_eq!(&back, domain);
    back
}

fn pivot_record() -> CalibrationRecord {
    CalibrationRecord {
        calibration_id: "cal-1".into(),
        tool_id: "pointer_80".into(),
        method: Method::Pivot,
        tip_offset_mm: [0.25, -1.5, -150.125],
        shaft_direction: None,
        rms_residual_mm: 0.31,
        angular_spread_deg: 41.5,
        samples_used: 118,
        samples_rejected: 2,
        rotation_range_deg: 62.0,
        device_id: "hmd-1".into(),
        completed_unix_ms: 1_797_275_045_000,
        pivot_frame: Some(PivotFrame::Reference {
            body: "table_reference".into(),
            frames: 110,
            tool_frames: 120,
        }),
    }
}

fn spin_record() -> CalibrationRecord {
    CalibrationRecord {
        calibration_id: "cal-2".into(),
        method: Method::Spin,
        // Exactly unit, so that the wire's normalisation keeps every bit.
        shaft_direction: Some([0.0, 0.0, 1.0]),
        pivot_frame: None,
        ..pivot_record()
    }
}

fn registration_record() -> RegistrationRecord {
    RegistrationRecord {
        registration_id: "reg-2".into(),
        reference_body: "head_reference".into(),
        reference_from_image: rigid_to_row_major(&pose([0.3, -0.2, 0.9], 23.0, [5.0, -7.5, 60.0])),
        fre_mm: 0.8,
        points: vec![
            PointResidualRecord {
                landmark_id: "nasion".into(),
                residual_mm: 0.5,
                leave_one_out_error_mm: Some(0.75),
                outlier: false,
            },
            PointResidualRecord {
                landmark_id: "tragus_left".into(),
                residual_mm: 2.5,
                leave_one_out_error_mm: None,
                outlier: true,
            },
        ],
        estimated_fle_mm: 0.9,
        targets: vec![
            TargetRecord {
                target_id: "kocher.entry".into(),
                predicted_tre_mm: 1.1,
                measured_error_mm: None,
            },
            TargetRecord {
                target_id: "check_point".into(),
                predicted_tre_mm: 1.2,
                measured_error_mm: Some(1.4),
            },
        ],
        accepted: false,
        tre_model: "Danilchenko-Fitzpatrick 2011 (first order)".into(),
        expected_fre_mm: Some(0.21),
        proposed_by: None,
        surface: None,
    }
}

fn intrinsics_record() -> CameraIntrinsicsRecord {
    CameraIntrinsicsRecord {
        camera_id: 0,
        intrinsics: hololens_intrinsics(),
        method: IntrinsicsMethod::Charuco,
        board: "7x5 squares of 30 mm, ArUco 4x4_50".into(),
        reprojection_rms_px: 0.12,
        views_used: 14,
        intrinsics_std_px: [0.5, 0.6, 0.25, 0.3],
        announced: Intrinsics::new(
            1280,
            720,
            [1000.0, 1000.0],
            [640.0, 360.0],
            Distortion::None,
        )
        .unwrap(),
        announced_focal_error_pct: [-1.04, -1.11],
        announced_principal_point_error_px: [-0.2, 0.3],
        estimated_unix_ms: 1_797_275_000_000,
        accepted_unix_ms: 0,
    }
}

fn time_offset_record() -> TimeOffsetRecord {
    TimeOffsetRecord {
        offset_ms: 16.625,
        uncertainty_ms: 0.75,
        residual_rms_mm: 0.4,
        uncompensated_residual_rms_mm: 2.25,
        rms_speed_mm_per_s: 310.0,
        samples_used: 90,
        body_id: "head_reference".into(),
        estimated_unix_ms: 10,
        accepted_unix_ms: 20,
    }
}

fn camera_calibration_status() -> CameraCalibrationStatus {
    CameraCalibrationStatus {
        calibration_id: "camera-1".into(),
        device_id: "hmd-1".into(),
        camera_id: 0,
        phase: StepPhase::Pending,
        frames_seen: 400,
        views_accepted: 14,
        views_required: 12,
        views_refused: 3,
        recent_refusals: vec![RefusedView {
            frame_sequence: 7,
            reason: "only 4 board corners found".into(),
        }],
        covered_cells: vec![true, false, true, true, true, true],
        grid_cols: 3,
        grid_rows: 2,
        coverage: 5.0 / 6.0,
        required_coverage: 0.75,
        missing_tilts: vec!["left".into()],
        elapsed_s: 42.5,
        duration_s: 120.0,
        result: Some(intrinsics_record()),
    }
}

fn device_record() -> DeviceRecord {
    let mut record = DeviceRecord::empty("hmd-1");
    record.join("default", 10);
    record.join("or-2", 30);
    record.join("default", 40);
    record.cameras.insert(0, intrinsics_record());
    record.time_offset = Some(time_offset_record());
    record
}

#[test]
fn session_results_round_trip_through_bytes() {
    round_trip::<CalibrationRecord, v1::CalibrationResult>(&pivot_record());
    round_trip::<CalibrationRecord, v1::CalibrationResult>(&spin_record());
    round_trip::<CalibrationRecord, v1::CalibrationResult>(&CalibrationRecord {
        pivot_frame: Some(PivotFrame::World {
            reason: "table_reference seen in 3 of 120 frames".into(),
        }),
        ..pivot_record()
    });
    round_trip::<LandmarkRecord, v1::LandmarkCapture>(&LandmarkRecord {
        landmark_id: "nasion".into(),
        tool_id: "pointer_80".into(),
        tip_in_reference_mm: [12.5, -80.25, 33.0],
        spread_mm: 0.35,
        samples: 31,
        device_id: "hmd-1".into(),
        // The capture's error model stays on the server.
        fle: None,
        tip_calibration_id: Some("cal-4".into()),
        selection: Some("1 outlier frame(s) left out".into()),
    });
    round_trip::<VerificationRecord, v1::Verification>(&VerificationRecord {
        landmark_id: "divot_3".into(),
        tool_id: "pointer_80".into(),
        error_mm: 0.84,
        tolerance_mm: 2.0,
        within_tolerance: true,
        device_id: "hmd-1".into(),
        completed_unix_ms: 1_797_275_045_000,
    });
    round_trip::<RegistrationRecord, v1::RegistrationResult>(&registration_record());
    // Fitzpatrick-West-Maurer: no model name, no expected FRE.
    round_trip::<RegistrationRecord, v1::RegistrationResult>(&RegistrationRecord {
        tre_model: String::new(),
        expected_fre_mm: None,
        proposed_by: None,
        accepted: true,
        ..registration_record()
    });
    round_trip::<PrintScaleRecord, v1::PrintScaleCorrection>(&PrintScaleRecord {
        marker: "calibrator_top".into(),
        body_id: "calibrator".into(),
        scale: 1.012,
        uncertainty: 0.0005,
        samples_used: 30,
        device_id: "hmd-1".into(),
        accepted_unix_ms: 1_797_275_045_000,
    });
}

#[test]
fn calibration_progress_round_trips_in_every_phase() {
    let status = |phase: StepPhase, outcome: Option<Outcome>| StepStatus {
        step_id: "cal-3".into(),
        kind: StepKind::Calibration {
            tool_id: "pointer_80".into(),
            method: Method::Pivot,
            hole: None,
        },
        phase,
        review: true,
        samples: 12,
        elapsed_s: 2.5,
        duration_s: 40.0,
        rotation_range_deg: 9.0,
        device_id: Some("hmd-1".into()),
        outcome,
    };
    for phase in [
        StepPhase::Collecting,
        StepPhase::Failed(StepFailure::new(
            FailureCause::Refused,
            "too little rotation: 9° of 30°",
        )),
        StepPhase::Failed(StepFailure::tracking(
            FailureCause::NotSeen,
            vec!["pointer_80".into()],
            "body \"pointer_80\" was not seen by any headset of the session for 30 s",
        )),
        StepPhase::Cancelled,
    ] {
        round_trip::<StepStatus, v1::CalibrationProgress>(&status(phase, None));
    }
    for phase in [StepPhase::Pending, StepPhase::Accepted, StepPhase::Rejected] {
        round_trip::<StepStatus, v1::CalibrationProgress>(&status(
            phase,
            Some(Outcome::Calibration(pivot_record())),
        ));
    }
    round_trip::<StepStatus, v1::CalibrationProgress>(&StepStatus {
        device_id: None,
        samples: 0,
        review: false,
        ..status(StepPhase::Collecting, None)
    });
}

#[test]
fn a_nudged_registration_arrives_with_its_pose_in_force_and_its_nudge_count() {
    let computed = registration_record();
    let nudged = pose([0.0, 0.0, 1.0], 2.0, [6.0, -7.5, 60.0]) * computed.pose().unwrap();
    let active = ActiveRegistration {
        registration: RegistrationRecord {
            accepted: true,
            ..computed.clone()
        },
        reference_from_image: rigid_to_row_major(&nudged),
        undo: vec![computed.reference_from_image; 2],
        accepted_unix_ms: 5,
    };
    let wire = through_bytes(&v1::RegistrationResult::from(&active));
    let received = ReceivedRegistration::try_from(&wire).unwrap();
    assert_eq!(received.nudges, 2);
    assert_eq!(
        received.registration,
        RegistrationRecord {
            reference_from_image: active.reference_from_image,
            ..active.registration.clone()
        }
    );
    // Not the computed pose, so not a RegistrationRecord.
    let fault = expect_error(
        RegistrationRecord::try_from(&wire),
        "surgnav.v1.RegistrationResult.nudges",
    );
    assert!(matches!(fault, Fault::OutOfRange { value, .. } if value == 2.0));
    // Without nudges it is the registration as computed.
    let fresh = ActiveRegistration {
        undo: Vec::new(),
        reference_from_image: computed.reference_from_image,
        ..active
    };
    let received = ReceivedRegistration::try_from(&v1::RegistrationResult::from(&fresh)).unwrap();
    assert_eq!(received.nudges, 0);
    assert_eq!(received.registration, fresh.registration);
}

#[test]
fn device_results_round_trip_through_bytes() {
    round_trip::<CameraIntrinsicsRecord, v1::CameraIntrinsicsEstimate>(&intrinsics_record());
    round_trip::<TimeOffsetRecord, v1::TimeOffsetEstimate>(&time_offset_record());
    round_trip::<CameraCalibrationStatus, v1::CameraCalibrationStatus>(&camera_calibration_status());
    round_trip::<CameraCalibrationStatus, v1::CameraCalibrationStatus>(&CameraCalibrationStatus {
        phase: StepPhase::Failed(StepFailure::new(
            FailureCause::Refused,
            "only 5 views of 12",
        )),
        result: None,
        ..camera_calibration_status()
    });
    for phase in [
        StepPhase::Collecting,
        StepPhase::Pending,
        StepPhase::Accepted,
        StepPhase::Rejected,
        StepPhase::Failed(StepFailure::tracking(
            FailureCause::Lost,
            vec!["reference".into()],
            "the body moved",
        )),
        StepPhase::Cancelled,
    ] {
        round_trip::<TimeOffsetStatus, v1::TimeOffsetStatus>(&TimeOffsetStatus {
            estimate_id: "offset-1".into(),
            device_id: "hmd-1".into(),
            body_id: "head_reference".into(),
            phase,
            samples: 90,
            samples_required: 60,
            elapsed_s: 6.0,
            duration_s: 6.0,
            result: Some(time_offset_record()),
        });
    }
    round_trip::<PrintScaleStatus, v1::PrintScaleStatus>(&PrintScaleStatus {
        estimate_id: "scale-1".into(),
        device_id: "hmd-1".into(),
        session_id: "default".into(),
        body_id: "calibrator".into(),
        phase: StepPhase::Pending,
        frames: 30,
        frames_required: 30,
        result: Some(PrintScaleEstimateRecord {
            body_id: "calibrator".into(),
            scale: 1.012,
            uncertainty: 0.0005,
            samples_used: 30,
            markers: vec!["calibrator_top".into(), "calibrator_side".into()],
            warning: true,
            warn_threshold_pct: 0.5,
        }),
    });
    let record = round_trip::<DeviceRecord, v1::DeviceRecord>(&device_record());
    assert_eq!(record.schema, DEVICE_FILE_SCHEMA);
    assert_eq!(record.sessions["default"].joins, 2);
    let empty = round_trip::<DeviceRecord, v1::DeviceRecord>(&DeviceRecord::empty("hmd-2"));
    assert_eq!(empty.sessions, BTreeMap::<String, SessionJoin>::new());
}

#[test]
fn malformed_session_results_name_their_field() {
    let calibration = v1::CalibrationResult::from(&pivot_record());
    let fault = expect_error(
        CalibrationRecord::try_from(&v1::CalibrationResult {
            tip_offset_mm: None,
            ..calibration.clone()
        }),
        "surgnav.v1.CalibrationResult.tip_offset_mm",
    );
    assert_eq!(fault, Fault::Missing);
    let fault = expect_error(
        CalibrationRecord::try_from(&v1::CalibrationResult {
            method: 99,
            ..calibration.clone()
        }),
        "surgnav.v1.CalibrationResult.method",
    );
    assert_eq!(fault, Fault::UnknownEnum { value: 99 });
    let fault = expect_error(
        CalibrationRecord::try_from(&v1::CalibrationResult {
            shaft_direction: Some(v1::Vec3 {
                x: 0.0,
                y: 0.0,
                z: 2.0,
            }),
            ..calibration.clone()
        }),
        "surgnav.v1.CalibrationResult.shaft_direction",
    );
    assert!(matches!(fault, Fault::OutOfRange { value, .. } if value == 2.0));

    let progress = v1::CalibrationProgress {
        result: Some(v1::CalibrationResult {
            tip_offset_mm: Some(v1::Vec3 {
                x: f64::NAN,
                y: 0.0,
                z: 0.0,
            }),
            ..calibration
        }),
        ..v1::CalibrationProgress {
            calibration_id: "cal-1".into(),
            phase: v1::CalibrationPhase::Done.into(),
            method: v1::CalibrationMethod::Pivot.into(),
            ..Default::default()
        }
    };
    let fault = expect_error(
        StepStatus::try_from(&progress),
        "surgnav.v1.CalibrationProgress.result.tip_offset_mm",
    );
    assert_eq!(fault, Fault::NotFinite { index: 0 });
    let fault = expect_error(
        StepStatus::try_from(&v1::CalibrationProgress {
            phase: 42,
            ..progress.clone()
        }),
        "surgnav.v1.CalibrationProgress.phase",
    );
    assert_eq!(fault, Fault::UnknownEnum { value: 42 });
    // The session has no COMPUTING phase.
    let fault = expect_error(
        StepStatus::try_from(&v1::CalibrationProgress {
            phase: v1::CalibrationPhase::Computing.into(),
            ..progress.clone()
        }),
        "surgnav.v1.CalibrationProgress.phase",
    );
    assert!(matches!(fault, Fault::OutOfRange { .. }));
    // A landmark capture in progress has no method: not a calibration step.
    let fault = expect_error(
        StepStatus::try_from(&v1::CalibrationProgress {
            method: v1::CalibrationMethod::Unspecified.into(),
            result: None,
            ..progress
        }),
        "surgnav.v1.CalibrationProgress.method",
    );
    assert_eq!(fault, Fault::Unspecified);

    let fault = expect_error(
        LandmarkRecord::try_from(&v1::LandmarkCapture {
            landmark_id: "nasion".into(),
            ..Default::default()
        }),
        "surgnav.v1.LandmarkCapture.tip_in_reference_mm",
    );
    assert_eq!(fault, Fault::Missing);

    let registration = v1::RegistrationResult::from(&registration_record());
    let mut skewed = registration.clone();
    if let Some(p) = skewed.reference_from_image.as_mut() {
        p.row_major[1] += 0.2;
    }
    let fault = expect_error(
        RegistrationRecord::try_from(&skewed),
        "surgnav.v1.RegistrationResult.reference_from_image.row_major",
    );
    assert!(matches!(fault, Fault::NotOrthonormal { .. }));
    let fault = expect_error(
        ReceivedRegistration::try_from(&v1::RegistrationResult {
            reference_from_image: None,
            ..registration.clone()
        }),
        "surgnav.v1.RegistrationResult.reference_from_image",
    );
    assert_eq!(fault, Fault::Missing);
    let fault = expect_error(
        RegistrationRecord::try_from(&v1::RegistrationResult {
            expected_fre_mm: -1.0,
            ..registration
        }),
        "surgnav.v1.RegistrationResult.expected_fre_mm",
    );
    assert!(matches!(fault, Fault::OutOfRange { .. }));

    let fault = expect_error(
        PrintScaleRecord::try_from(&v1::PrintScaleCorrection {
            marker: "calibrator_top".into(),
            scale: 0.0,
            ..Default::default()
        }),
        "surgnav.v1.PrintScaleCorrection.scale",
    );
    assert!(matches!(fault, Fault::OutOfRange { .. }));
}

#[test]
fn an_older_server_without_an_expected_fre_reads_as_none() {
    let wire = v1::RegistrationResult {
        expected_fre_mm: 0.0,
        tre_model: String::new(),
        ..v1::RegistrationResult::from(&registration_record())
    };
    let record = RegistrationRecord::try_from(&wire).unwrap();
    assert_eq!(record.expected_fre_mm, None);
}

#[test]
fn malformed_device_results_name_their_field() {
    let record = v1::DeviceRecord::from(&device_record());
    let mut no_intrinsics = record.clone();
    no_intrinsics.cameras[0].intrinsics = None;
    let fault = expect_error(
        DeviceRecord::try_from(&no_intrinsics),
        "surgnav.v1.DeviceRecord.cameras[0].intrinsics",
    );
    assert_eq!(fault, Fault::Missing);
    let mut wrong_method = record.clone();
    wrong_method.cameras[0].method = "zhang".into();
    let fault = expect_error(
        DeviceRecord::try_from(&wrong_method),
        "surgnav.v1.DeviceRecord.cameras[0].method",
    );
    assert_eq!(
        fault,
        Fault::UnknownName {
            name: "zhang".into(),
            expected: "charuco"
        }
    );
    let mut short_std = record.clone();
    short_std.cameras[0].intrinsics_std_px.truncate(3);
    let fault = expect_error(
        DeviceRecord::try_from(&short_std),
        "surgnav.v1.DeviceRecord.cameras[0].intrinsics_std_px",
    );
    assert_eq!(
        fault,
        Fault::WrongLength {
            expected: 4,
            actual: 3
        }
    );
    let mut bad_focal = record;
    if let Some(k) = bad_focal.cameras[0].announced.as_mut() {
        k.fx_px = -1.0;
    }
    let fault = expect_error(
        DeviceRecord::try_from(&bad_focal),
        "surgnav.v1.DeviceRecord.cameras[0].announced",
    );
    assert!(fault.to_string().contains("focal length"), "{fault}");

    let status = v1::CameraCalibrationStatus::from(&camera_calibration_status());
    let fault = expect_error(
        CameraCalibrationStatus::try_from(&v1::CameraCalibrationStatus {
            phase: 0,
            ..status.clone()
        }),
        "surgnav.v1.CameraCalibrationStatus.phase",
    );
    assert_eq!(fault, Fault::Unspecified);
    let mut no_result_intrinsics = status;
    if let Some(r) = no_result_intrinsics.result.as_mut() {
        r.intrinsics = None;
    }
    let fault = expect_error(
        CameraCalibrationStatus::try_from(&no_result_intrinsics),
        "surgnav.v1.CameraCalibrationStatus.result.intrinsics",
    );
    assert_eq!(fault, Fault::Missing);
    let fault = expect_error(
        TimeOffsetStatus::try_from(&v1::TimeOffsetStatus {
            phase: 17,
            ..Default::default()
        }),
        "surgnav.v1.TimeOffsetStatus.phase",
    );
    assert_eq!(fault, Fault::UnknownEnum { value: 17 });
    let fault = expect_error(
        PrintScaleStatus::try_from(&v1::PrintScaleStatus {
            phase: v1::DeviceStepPhase::Pending.into(),
            result: Some(v1::PrintScaleEstimate {
                scale: f64::NAN,
                ..Default::default()
            }),
            ..Default::default()
        }),
        "surgnav.v1.PrintScaleStatus.result.scale",
    );
    assert!(matches!(fault, Fault::OutOfRange { .. }));
}

#[test]
fn nudges_round_trip_through_bytes() {
    use surgnav_core::manual::Axis;
    use surgnav_core::session::Nudge;
    for nudge in [
        Nudge::Translate {
            axis: Axis::Z,
            distance_mm: -0.5,
        },
        Nudge::Rotate {
            axis: Axis::X,
            angle_deg: 2.0,
        },
        Nudge::Undo,
    ] {
        let wire = v1::NudgeRegistration {
            session_id: "or-2".into(),
            adjustment: Some((&nudge).into()),
        };
        assert_eq!(Nudge::try_from(&through_bytes(&wire)).unwrap(), nudge);
    }
    let delta = pose([0.0, 1.0, 0.0], 1.5, [0.5, 0.0, -1.0]);
    let wire = v1::NudgeRegistration {
        session_id: String::new(),
        adjustment: Some((&Nudge::SixDof(delta)).into()),
    };
    match Nudge::try_from(&through_bytes(&wire)).unwrap() {
        Nudge::SixDof(back) => assert_pose_eq(&back, &delta),
        other => panic!("not a 6-DoF nudge: {other:?}"),
    }
}

#[test]
fn a_frame_without_a_world_pose_travels_flagged_and_without_a_pose() {
    let frame = CameraFrame {
        hmd_from_camera: Isometry3::identity(),
        world_tracking: WorldTracking::Lost,
        ..gray_frame()
    };
    let wire = through_bytes(&v1::CameraFrame::from(&frame));
    assert!(wire.world_tracking_lost);
    assert_eq!(
        wire.hmd_from_camera, None,
        "no pose is sent for a lost world"
    );
    let back = CameraFrame::try_from(wire).unwrap();
    assert_eq!(back.world_tracking, WorldTracking::Lost);
    assert_eq!(back.known_hmd_from_camera(), None);
    assert_eq!(back.image, frame.image);
    // A tracked frame says it is (the default an older headset sends).
    let tracked = through_bytes(&v1::CameraFrame::from(&gray_frame()));
    assert!(!tracked.world_tracking_lost);
    let back = CameraFrame::try_from(tracked).unwrap();
    assert_eq!(back.world_tracking, WorldTracking::Tracked);
    assert!(back.known_hmd_from_camera().is_some());
}

#[test]
fn a_frame_flagged_lost_that_still_carries_a_pose_is_refused_naming_the_field() {
    let mut wire = v1::CameraFrame::from(&gray_frame());
    wire.world_tracking_lost = true;
    let fault = expect_error(
        CameraFrame::try_from(wire),
        "surgnav.v1.CameraFrame.hmd_from_camera",
    );
    assert!(
        matches!(
            fault,
            Fault::Contradicts {
                flag: "world_tracking_lost",
                ..
            }
        ),
        "{fault:?}"
    );
    // And a tracked frame without a pose is refused as before.
    let mut wire = v1::CameraFrame::from(&gray_frame());
    wire.hmd_from_camera = None;
    let fault = expect_error(
        CameraFrame::try_from(wire),
        "surgnav.v1.CameraFrame.hmd_from_camera",
    );
    assert_eq!(fault, Fault::Missing);
}

#[test]
fn an_update_for_a_frame_without_a_world_pose_names_the_bodies_seen() {
    let update = TrackingUpdate {
        camera_world_pose: CameraWorldPose::Lost {
            bodies_seen: vec!["pointer".into(), "reference".into()],
        },
        ..tracking_update()
    };
    let wire = through_bytes(&v1::TrackingUpdate::from(&update));
    assert!(wire.world_tracking_lost);
    assert_eq!(
        wire.bodies_seen_without_world_pose,
        ["pointer", "reference"]
    );
    let back = TrackingUpdate::try_from(&wire).unwrap();
    assert_eq!(back.camera_world_pose, update.camera_world_pose);
    let known = through_bytes(&v1::TrackingUpdate::from(&tracking_update()));
    assert!(!known.world_tracking_lost);
    assert_eq!(
        TrackingUpdate::try_from(&known).unwrap().camera_world_pose,
        CameraWorldPose::Known
    );
}

#[test]
fn server_alarms_and_accepted_point_lists_round_trip_as_notices() {
    use surgnav_core::session::{PlannedPoint, PlannedPointList, SessionNotice};
    let notices = [
        SessionNotice::ServerAlarms(vec!["session \"default\" NOT restored".into()]),
        SessionNotice::ServerAlarms(Vec::new()),
        SessionNotice::AcceptedPoints(vec![PlannedPointList {
            proposal_id: "proposal-3".into(),
            proposed_by: "openigtlink 127.0.0.1:50312 (Slicer)".into(),
            points: vec![PlannedPoint {
                name: "entry".into(),
                group: "plan".into(),
                position_image_mm: Point3::new(-12.5, 40.0, 7.25),
            }],
        }]),
    ];
    for notice in notices {
        let wire = through_bytes(&v1::SessionNotice::from(&notice));
        assert_eq!(SessionNotice::try_from(&wire).unwrap(), notice);
    }
    // A point without its position is refused, naming it.
    let wire = v1::SessionNotice {
        notice: Some(v1::session_notice::Notice::AcceptedPoints(
            v1::AcceptedPointLists {
                lists: vec![v1::PlannedPointList {
                    points: vec![v1::PlannedPoint::default()],
                    ..Default::default()
                }],
            },
        )),
    };
    let error = SessionNotice::try_from(&wire).unwrap_err();
    assert_eq!(
        error.field,
        "surgnav.v1.SessionNotice.accepted_points.lists[0].points[0].position_image_mm"
    );
}
