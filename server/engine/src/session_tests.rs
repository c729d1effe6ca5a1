use std::collections::BTreeMap;
use std::sync::Arc;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use surgnav_core::manual::Axis;
use surgnav_core::session::{
    CaseRecord, FailureCause, Method, Nudge, Outcome, SessionRecord, StepKind, StepPhase,
};

use super::*;

const S: i64 = 1_000_000_000;
/// Frames at 30 Hz.
const FRAME_NS: i64 = S / 30;
/// Geometry built from exact poses: only floating-point error remains.
const EXACT_MM: f64 = 1e-6;

fn application() -> Arc<Application> {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../config/examples/ventricular_catheter.toml"
    );
    Arc::new(surgnav_config::load(std::path::Path::new(path)).unwrap())
}

fn session() -> NavigationSession {
    NavigationSession::new("or-1", application(), SessionConfig::default())
}

fn pose(t: [f64; 3], r_deg: [f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_euler_angles(
            r_deg[0].to_radians(),
            r_deg[1].to_radians(),
            r_deg[2].to_radians(),
        ),
    )
}

/// Feeds one frame; returns the new time.
fn feed(s: &mut NavigationSession, device: &str, t_ns: i64, bodies: &[(&str, Isometry3<f64>)]) {
    let bodies: Vec<(String, Isometry3<f64>)> =
        bodies.iter().map(|(b, p)| ((*b).to_owned(), *p)).collect();
    s.observe(
        &Observation {
            device_id: device,
            capture_time_ns: t_ns,
            bodies: &bodies,
            camera: None,
        },
        t_ns,
    );
}

/// `hmd_from_tool` poses pivoting a tip at `tip_in_tool` about `pivot_in_hmd`.
fn pivoting(tip_in_tool: Vector3<f64>, pivot_in_hmd: Point3<f64>, n: usize) -> Vec<Isometry3<f64>> {
    (0..n)
        .map(|i| {
            let a = i as f64 / n as f64 * std::f64::consts::TAU;
            let r = UnitQuaternion::from_euler_angles(
                (30.0 * a.sin()).to_radians(),
                (30.0 * a.cos()).to_radians(),
                (10.0 * (2.0 * a).sin()).to_radians(),
            );
            Isometry3::from_parts(Translation3::from(pivot_in_hmd.coords - r * tip_in_tool), r)
        })
        .collect()
}

fn calibration(tool: &str, method: Method) -> StepKind {
    StepKind::Calibration {
        tool_id: tool.to_owned(),
        method,
        hole: None,
    }
}

fn run_pivot(s: &mut NavigationSession, device: &str, tip: Vector3<f64>, t0: i64) -> StepStatus {
    let started = s
        .start(
            calibration("pointer_80", Method::Pivot),
            Some(2.0),
            None,
            t0,
        )
        .unwrap();
    for (i, p) in pivoting(tip, Point3::new(10.0, -20.0, 450.0), 70)
        .iter()
        .enumerate()
    {
        feed(s, device, t0 + i as i64 * FRAME_NS, &[("pointer_80", *p)]);
    }
    s.status(&started.step_id).unwrap()
}

/// A pivot started for review: collected like any other, then held.
fn pivot_for_review(s: &mut NavigationSession, tip: Vector3<f64>) -> StepStatus {
    let options = StepOptions {
        duration_s: Some(2.0),
        device_id: None,
        review: true,
    };
    let started = s
        .start_with(calibration("pointer_80", Method::Pivot), options, 0)
        .unwrap();
    assert!(started.review);
    for (i, p) in pivoting(tip, Point3::new(10.0, -20.0, 450.0), 70)
        .iter()
        .enumerate()
    {
        feed(s, "hmd-a", i as i64 * FRAME_NS, &[("pointer_80", *p)]);
    }
    s.status(&started.step_id).unwrap()
}

#[test]
fn a_calibration_for_review_waits_pending_and_goes_in_force_only_when_accepted() {
    let mut s = session();
    let before = s.navigation();
    let kept = s.results_kept();
    let tip = Vector3::new(0.0, -150.0, -5.0);
    let status = pivot_for_review(&mut s, tip);
    assert_eq!(status.phase, StepPhase::Pending, "{status:?}");
    let Some(Outcome::Calibration(record)) = &status.outcome else {
        panic!("a pending step shows its result: {status:?}");
    };
    assert!((record.tip_offset() - tip).norm() < EXACT_MM);
    assert_eq!(s.navigation(), before, "nothing in force while pending");
    assert_eq!(s.results_kept(), kept);
    // The tool stays busy until the operator decides.
    assert!(matches!(
        s.start(calibration("pointer_80", Method::Pivot), None, None, 0),
        Err(SessionError::ToolBusy { .. })
    ));

    let accepted = s.accept_step(&status.step_id).unwrap();
    assert_eq!(accepted.phase, StepPhase::Accepted);
    assert!(s.navigation().body_from_tip.contains_key("pointer_80"));
    assert_eq!(s.results_kept(), kept + 1);
    assert!(matches!(
        s.accept_step(&status.step_id),
        Err(SessionError::Transition(_))
    ));
}

#[test]
fn a_rejected_calibration_changes_nothing_and_frees_the_tool() {
    let mut s = session();
    let before = s.navigation();
    let status = pivot_for_review(&mut s, Vector3::new(0.0, -150.0, -5.0));
    let rejected = s.reject_step(&status.step_id).unwrap();
    assert_eq!(rejected.phase, StepPhase::Rejected);
    assert!(
        rejected.outcome.is_some(),
        "the rejected result stays visible"
    );
    assert_eq!(s.navigation(), before);
    assert!(s.record().calibrations.is_empty());
    assert!(matches!(
        s.accept_step(&status.step_id),
        Err(SessionError::Transition(_))
    ));
    s.start(calibration("pointer_80", Method::Pivot), None, None, 0)
        .unwrap();
}

#[test]
fn a_collecting_step_cannot_be_accepted_and_a_pending_one_can_be_cancelled() {
    let mut s = session();
    let options = StepOptions {
        review: true,
        ..StepOptions::default()
    };
    let collecting = s
        .start_with(calibration("pointer_80", Method::Pivot), options, 0)
        .unwrap();
    assert!(matches!(
        s.accept_step(&collecting.step_id),
        Err(SessionError::Transition(_))
    ));
    s.cancel(&collecting.step_id).unwrap();
    let pending = pivot_for_review(&mut s, Vector3::new(0.0, -150.0, -5.0));
    assert_eq!(
        s.cancel(&pending.step_id).unwrap().phase,
        StepPhase::Cancelled
    );
    assert!(s.record().calibrations.is_empty());
    assert!(
        s.cancel(&pending.step_id).is_err(),
        "a cancelled step is not open"
    );
}

#[test]
fn pivot_calibration_installs_the_tip_for_every_headset() {
    let mut s = session();
    assert!(!s.navigation().body_from_tip.contains_key("pointer_80"));
    let version = s.version();
    let tip = Vector3::new(0.0, -150.0, -5.0);
    let status = run_pivot(&mut s, "hmd-a", tip, 0);
    assert_eq!(status.phase, StepPhase::Accepted, "{status:?}");
    assert_eq!(status.device_id.as_deref(), Some("hmd-a"));
    let Some(Outcome::Calibration(record)) = &status.outcome else {
        panic!("no calibration: {status:?}");
    };
    assert!((record.tip_offset() - tip).norm() < EXACT_MM);
    assert!(record.rotation_range_deg > 30.0);
    let navigation = s.navigation();
    assert!(navigation.version > version);
    let body_from_tip = navigation.body_from_tip["pointer_80"];
    assert!((body_from_tip.translation.vector - tip).norm() < EXACT_MM);
}

/// The headset's error in frame `i`: what it reports for every body seen in that frame is
/// off by the same rigid error (head-pose jitter, 0.5 mm / 0.1° in a fixed pattern).
fn head_error(i: usize) -> Isometry3<f64> {
    let s = |k: f64| ((i as f64 + 1.0) * k).sin();
    pose(
        [0.5 * s(1.3), 0.5 * s(2.7), 0.5 * s(0.9)],
        [0.1 * s(3.1), 0.1 * s(1.7), 0.1 * s(2.3)],
    )
}

/// Pivots `pointer_80` in the table reference's divot with head jitter on every reported pose;
/// the reference is reported in the frames where `reference_seen` holds.
fn run_jittered_pivot(
    s: &mut NavigationSession,
    tip: Vector3<f64>,
    reference_seen: impl Fn(usize) -> bool,
) -> StepStatus {
    run_jittered_pivot_against(s, tip, "table_reference", reference_seen)
}

/// [`run_jittered_pivot`] with the divot on `reference`.
fn run_jittered_pivot_against(
    s: &mut NavigationSession,
    tip: Vector3<f64>,
    reference: &str,
    reference_seen: impl Fn(usize) -> bool,
) -> StepStatus {
    let started = s
        .start(calibration("pointer_80", Method::Pivot), Some(2.0), None, 0)
        .unwrap();
    let hmd_from_reference = pose([-60.0, 30.0, 520.0], [180.0, 10.0, 0.0]);
    let divot_in_reference = Point3::new(0.0, -90.0, 0.0);
    for (i, reference_from_tool) in pivoting(tip, divot_in_reference, 70).iter().enumerate() {
        let reported_reference = head_error(i) * hmd_from_reference;
        let reported_tool = reported_reference * reference_from_tool;
        let t = i as i64 * FRAME_NS;
        if reference_seen(i) {
            feed(
                s,
                "hmd-a",
                t,
                &[
                    ("pointer_80", reported_tool),
                    (reference, reported_reference),
                ],
            );
        } else {
            feed(s, "hmd-a", t, &[("pointer_80", reported_tool)]);
        }
    }
    s.status(&started.step_id).unwrap()
}

fn jitter_tolerant_session() -> NavigationSession {
    let mut config = SessionConfig::default();
    // The world-frame fallback's residual carries the head jitter.
    config.pivot.max_rms_residual_mm = 5.0;
    NavigationSession::new("or-1", application(), config)
}

fn pivot_record(status: &StepStatus) -> &surgnav_core::session::CalibrationRecord {
    match &status.outcome {
        Some(Outcome::Calibration(record)) => record,
        _ => panic!("no calibration: {status:?}"),
    }
}

#[test]
fn a_pivot_relative_to_the_table_reference_cancels_head_jitter() {
    use surgnav_core::calibration::reference_pivot::PivotFrame;
    let tip = Vector3::new(0.0, -150.0, -5.0);
    let mut relative = jitter_tolerant_session();
    let status = run_jittered_pivot(&mut relative, tip, |_| true);
    assert_eq!(status.phase, StepPhase::Accepted, "{status:?}");
    let record = pivot_record(&status);
    assert_eq!(
        record.pivot_frame,
        Some(PivotFrame::Reference {
            body: "table_reference".into(),
            frames: 62,
            tool_frames: 62,
        })
    );
    // Exact: the head error is the same for both bodies of a frame.
    assert!((record.tip_offset() - tip).norm() < EXACT_MM, "{record:?}");
    assert!(record.rms_residual_mm < EXACT_MM, "{record:?}");

    // The same frames without the reference: solved in the world, with the jitter in it.
    let mut world = jitter_tolerant_session();
    let status = run_jittered_pivot(&mut world, tip, |_| false);
    assert_eq!(status.phase, StepPhase::Accepted, "{status:?}");
    let record = pivot_record(&status);
    let Some(PivotFrame::World { reason }) = &record.pivot_frame else {
        panic!("expected the world frame: {record:?}");
    };
    assert!(
        reason.contains("no reference (table_reference, head_reference) seen"),
        "{reason}"
    );
    // 0.036 mm with this jitter pattern over 62 frames; relative to the reference, 1e-6.
    assert!((record.tip_offset() - tip).norm() > 0.01, "{record:?}");
    assert!(record.rms_residual_mm > 0.3, "{record:?}");
}

#[test]
fn a_pivot_whose_reference_is_mostly_hidden_falls_back_to_the_world() {
    use surgnav_core::calibration::reference_pivot::PivotFrame;
    let mut s = jitter_tolerant_session();
    // Seen in one frame of four (16 of 62 frames): under half, and under the 20 samples.
    let status = run_jittered_pivot(&mut s, Vector3::new(0.0, -150.0, -5.0), |i| i % 4 == 0);
    assert_eq!(status.phase, StepPhase::Accepted, "{status:?}");
    let record = pivot_record(&status);
    let Some(PivotFrame::World { reason }) = &record.pivot_frame else {
        panic!("expected the world frame: {record:?}");
    };
    assert!(
        reason.contains("table_reference seen with the tool in 16 of 62 frames, 31 needed"),
        "{reason}"
    );
    // Still in force: the fallback is a result, not a refusal.
    assert!(s.navigation().body_from_tip.contains_key("pointer_80"));
}

#[test]
fn a_pivot_whose_named_reference_is_hidden_uses_another_reference_seen_with_the_tool() {
    use surgnav_core::calibration::reference_pivot::PivotFrame;
    // The demo's case: the pointer's plate hides the table reference; the clamped head's
    // reference is in view.
    let mut s = jitter_tolerant_session();
    let tip = Vector3::new(0.0, -150.0, -5.0);
    let status = run_jittered_pivot_against(&mut s, tip, "head_reference", |_| true);
    let record = pivot_record(&status);
    assert!(
        matches!(&record.pivot_frame, Some(PivotFrame::Reference { body, .. }) if body == "head_reference"),
        "{record:?}"
    );
    assert!((record.tip_offset() - tip).norm() < EXACT_MM, "{record:?}");
}

#[test]
fn a_pivot_uses_any_reference_seen_when_the_application_names_none() {
    use surgnav_core::calibration::reference_pivot::PivotFrame;
    let mut app = (*application()).clone();
    for tool in &mut app.tools {
        if tool.name == "pointer_80" {
            tool.tip = Tip::Calibrate(TipCalibration::Pivot { reference: None });
        }
    }
    let mut config = SessionConfig::default();
    config.pivot.max_rms_residual_mm = 5.0;
    let mut s = NavigationSession::new("or-1", Arc::new(app), config);
    let tip = Vector3::new(0.0, -150.0, -5.0);
    let status = run_jittered_pivot(&mut s, tip, |_| true);
    let record = pivot_record(&status);
    assert!(
        matches!(&record.pivot_frame, Some(PivotFrame::Reference { body, .. }) if body == "table_reference"),
        "{record:?}"
    );
    assert!((record.tip_offset() - tip).norm() < EXACT_MM, "{record:?}");
}

#[test]
fn a_failed_calibration_keeps_the_one_in_force() {
    let mut s = session();
    let tip = Vector3::new(0.0, -150.0, -5.0);
    run_pivot(&mut s, "hmd-a", tip, 0);
    let before = s.navigation();
    let step = s
        .start(
            calibration("pointer_80", Method::Pivot),
            Some(1.0),
            None,
            10 * S,
        )
        .unwrap();
    // Held still: no rotation at all.
    let still = pose([0.0, 0.0, 400.0], [0.0, 0.0, 0.0]);
    for i in 0..40 {
        feed(
            &mut s,
            "hmd-a",
            10 * S + i * FRAME_NS,
            &[("pointer_80", still)],
        );
    }
    let status = s.status(&step.step_id).unwrap();
    let StepPhase::Failed(reason) = &status.phase else {
        panic!("expected a refusal: {status:?}");
    };
    assert_eq!(reason.cause, FailureCause::Refused);
    assert!(reason.detail.contains("rotation"), "{reason}");
    assert!(reason.detail.contains("nothing changed"), "{reason}");
    assert_eq!(s.navigation(), before);
}

#[test]
fn a_step_for_one_headset_ignores_the_others() {
    let mut s = session();
    let step = s
        .start(
            calibration("pointer_80", Method::Pivot),
            Some(1.0),
            Some("hmd-b"),
            0,
        )
        .unwrap();
    for (i, p) in pivoting(
        Vector3::new(0.0, -150.0, 0.0),
        Point3::new(0.0, 0.0, 400.0),
        40,
    )
    .iter()
    .enumerate()
    {
        feed(&mut s, "hmd-a", i as i64 * FRAME_NS, &[("pointer_80", *p)]);
    }
    let status = s.status(&step.step_id).unwrap();
    assert_eq!(status.phase, StepPhase::Collecting);
    assert_eq!(status.samples, 0);
}

#[test]
fn a_step_whose_tool_is_never_seen_fails_after_the_timeout() {
    let mut s = session();
    let step = s
        .start(calibration("pointer_80", Method::Pivot), None, None, 0)
        .unwrap();
    assert!(!s.tick(29 * S));
    assert!(s.tick(31 * S));
    let StepPhase::Failed(reason) = s.status(&step.step_id).unwrap().phase else {
        panic!("expected a failure");
    };
    assert_eq!(reason.cause, FailureCause::NotSeen);
    assert_eq!(reason.bodies, ["pointer_80"]);
    assert!(
        reason.detail.contains("pointer_80") && reason.detail.contains("not seen"),
        "{reason}"
    );
}

#[test]
fn requests_naming_what_the_application_lacks_are_refused() {
    let mut s = session();
    // Each refusal is the variant that names what was wrong, and its text says so.
    let check = |result: Result<StepStatus, SessionError>,
                 is: fn(&SessionError) -> bool,
                 expected: &str| {
        let error = result.unwrap_err();
        assert!(is(&error), "{error:?}");
        let text = error.to_string();
        assert!(
            text.contains(expected),
            "{text:?} should mention {expected:?}"
        );
    };
    check(
        s.start(calibration("scalpel", Method::Pivot), None, None, 0),
        |e| matches!(e, SessionError::Unknown { what: Named::Tool, name, .. } if name == "scalpel"),
        "unknown tool \"scalpel\"",
    );
    check(
        s.start(calibration("pointer_80", Method::Spin), None, None, 0),
        |e| matches!(e, SessionError::NeedsPivot { tool_id } if tool_id == "pointer_80"),
        "pivot-calibrate",
    );
    check(
        s.start(calibration("catheter", Method::Calibrator), None, None, 0),
        |e| matches!(e, SessionError::InvalidField { field, .. } if field == "calibrator_hole_id"),
        "names its hole",
    );
    check(
        s.start(
            StepKind::Calibration {
                tool_id: "catheter".to_owned(),
                method: Method::Calibrator,
                hole: Some("hole_9mm".to_owned()),
            },
            None,
            None,
            0,
        ),
        |e| matches!(e, SessionError::InvalidField { field, .. } if field == "calibrator_hole_id"),
        "no hole \"hole_9mm\"",
    );
    check(
        s.start(
            StepKind::Landmark {
                landmark_id: "chin".to_owned(),
                tool_id: "pointer_50".to_owned(),
            },
            None,
            None,
            0,
        ),
        |e| matches!(e, SessionError::Unknown { what: Named::Landmark, name, .. } if name == "chin"),
        "unknown landmark \"chin\"",
    );
    check(
        s.start(
            StepKind::Landmark {
                landmark_id: "nasion".to_owned(),
                tool_id: "pointer_80".to_owned(),
            },
            None,
            None,
            0,
        ),
        |e| matches!(e, SessionError::NotCalibrated { tool_id } if tool_id == "pointer_80"),
        "no tip yet",
    );
    check(
        s.start(
            StepKind::Verification {
                landmark_id: "nasion".to_owned(),
                tool_id: "pointer_50".to_owned(),
            },
            None,
            None,
            0,
        ),
        |e| matches!(e, SessionError::NoRegistration { .. }),
        "no registration",
    );
    check(
        s.start(
            calibration("pointer_80", Method::Pivot),
            Some(-1.0),
            None,
            0,
        ),
        |e| matches!(e, SessionError::InvalidField { field, .. } if field == "duration_s"),
        "duration_s",
    );
    s.start(calibration("pointer_80", Method::Pivot), None, None, 0)
        .unwrap();
    check(
        s.start(calibration("pointer_80", Method::Pivot), None, None, 0),
        |e| matches!(e, SessionError::ToolBusy { tool_id, .. } if tool_id == "pointer_80"),
        "busy",
    );
}

/// The patient: `hmd_from_reference`, and the true `reference_from_image`.
struct Patient {
    hmd_from_reference: Isometry3<f64>,
    reference_from_image: Isometry3<f64>,
}

fn patient() -> Patient {
    Patient {
        hmd_from_reference: pose([40.0, -30.0, 500.0], [170.0, 10.0, 5.0]),
        reference_from_image: pose([5.0, 120.0, -60.0], [0.0, 90.0, 20.0]),
    }
}

/// The design-tip pointer (`pointer_50`, tip [0, -130, -5]) touching `point_in_image`.
fn touching(patient: &Patient, point_in_image: Point3<f64>, tilt_deg: f64) -> Isometry3<f64> {
    let tip = Vector3::new(0.0, -130.0, -5.0);
    let target = patient.hmd_from_reference * (patient.reference_from_image * point_in_image);
    let r = UnitQuaternion::from_euler_angles(tilt_deg.to_radians(), 0.3, 0.0);
    Isometry3::from_parts(Translation3::from(target.coords - r * tip), r)
}

fn capture(
    s: &mut NavigationSession,
    patient: &Patient,
    landmark: &str,
    t0: i64,
    offset_mm: Vector3<f64>,
) -> StepStatus {
    capture_with(s, patient, landmark, t0, offset_mm, |s, t, bodies| {
        feed(s, "hmd-a", t, bodies);
    })
}

/// [`capture`], each frame fed by `frame`.
fn capture_with(
    s: &mut NavigationSession,
    patient: &Patient,
    landmark: &str,
    t0: i64,
    offset_mm: Vector3<f64>,
    frame: impl Fn(&mut NavigationSession, i64, &[(&str, Isometry3<f64>)]),
) -> StepStatus {
    let position = s
        .application
        .landmarks
        .iter()
        .find(|l| l.name == landmark)
        .unwrap()
        .position_mm;
    let step = s
        .start(
            StepKind::Landmark {
                landmark_id: landmark.to_owned(),
                tool_id: "pointer_50".to_owned(),
            },
            Some(0.5),
            None,
            t0,
        )
        .unwrap();
    for i in 0..20 {
        let pointer = touching(patient, position + offset_mm, 0.0);
        frame(
            s,
            t0 + i * FRAME_NS,
            &[
                ("pointer_50", pointer),
                ("head_reference", patient.hmd_from_reference),
            ],
        );
    }
    s.status(&step.step_id).unwrap()
}

/// The landmarks [`registered`] captures.
const REGISTERED: [&str; 6] = [
    "nasion",
    "vertex",
    "inion",
    "tragus_left",
    "tragus_right",
    "frontal_left",
];

fn registered(s: &mut NavigationSession, patient: &Patient) -> RegistrationRecord {
    let mut t = 0;
    for landmark in REGISTERED {
        let status = capture(s, patient, landmark, t, Vector3::zeros());
        assert_eq!(status.phase, StepPhase::Accepted, "{landmark}: {status:?}");
        t += S;
    }
    s.compute_registration().unwrap()
}

#[test]
fn registration_from_captured_landmarks_recovers_the_patient_pose() {
    let mut s = session();
    let patient = patient();
    // A held-out landmark, touched 1 mm off: its measured error shows it.
    let held_out = s
        .application
        .landmarks
        .iter()
        .find(|l| !l.register)
        .unwrap()
        .name
        .clone();
    let status = capture(&mut s, &patient, &held_out, 0, Vector3::new(1.0, 0.0, 0.0));
    assert_eq!(status.phase, StepPhase::Accepted);
    let pending = registered(&mut s, &patient);
    assert!(pending.fre_mm < EXACT_MM, "FRE {}", pending.fre_mm);
    assert_eq!(pending.points.len(), 6);
    let target = pending
        .targets
        .iter()
        .find(|t| t.target_id == held_out)
        .unwrap();
    let measured = target.measured_error_mm.unwrap();
    assert!((measured - 1.0).abs() < 1e-3, "{measured}");
    assert!(
        pending
            .targets
            .iter()
            .any(|t| t.target_id == "kocher_standard.exit")
    );
    // Pending: nothing is shown until it is accepted.
    assert!(s.navigation().registration.is_none());
    let accepted = s
        .accept_registration(&pending.registration_id, ACCEPTED_MS)
        .unwrap();
    assert!(accepted.accepted);
    let (body, reference_from_image) = s.navigation().registration.unwrap();
    assert_eq!(body, "head_reference");
    let error = (reference_from_image.inverse() * patient.reference_from_image)
        .translation
        .vector
        .norm();
    assert!(error < EXACT_MM, "{error}");
}

#[test]
fn a_capture_while_the_pointer_moves_is_refused_and_not_kept() {
    let mut s = session();
    let patient = patient();
    let step = s
        .start(
            StepKind::Landmark {
                landmark_id: "nasion".to_owned(),
                tool_id: "pointer_50".to_owned(),
            },
            Some(0.5),
            None,
            0,
        )
        .unwrap();
    let nasion = s.application.landmarks[0].position_mm;
    for i in 0..20 {
        // Sliding 0.5 mm per frame.
        let p = nasion + Vector3::new(0.5 * i as f64, 0.0, 0.0);
        feed(
            &mut s,
            "hmd-a",
            i * FRAME_NS,
            &[
                ("pointer_50", touching(&patient, p, 0.0)),
                ("head_reference", patient.hmd_from_reference),
            ],
        );
    }
    let StepPhase::Failed(reason) = s.status(&step.step_id).unwrap().phase else {
        panic!("expected a refusal");
    };
    assert_eq!(reason.cause, FailureCause::Refused);
    assert!(reason.detail.contains("moved"), "{reason}");
    assert!(s.record().landmarks.is_empty());
}

#[test]
fn a_capture_needs_the_patient_reference_in_the_same_frame() {
    let mut s = session();
    let patient = patient();
    let step = s
        .start(
            StepKind::Landmark {
                landmark_id: "nasion".to_owned(),
                tool_id: "pointer_50".to_owned(),
            },
            Some(0.5),
            None,
            0,
        )
        .unwrap();
    let nasion = s.application.landmarks[0].position_mm;
    for i in 0..20 {
        feed(
            &mut s,
            "hmd-a",
            i * FRAME_NS,
            &[("pointer_50", touching(&patient, nasion, 0.0))],
        );
    }
    assert_eq!(
        s.status(&step.step_id).unwrap().phase,
        StepPhase::Collecting
    );
}

#[test]
fn too_few_landmarks_refuse_registration_and_keep_the_one_in_force() {
    let mut s = session();
    let patient = patient();
    let first = registered(&mut s, &patient);
    s.accept_registration(&first.registration_id, ACCEPTED_MS)
        .unwrap();
    let before = s.navigation();
    for _ in 0..5 {
        s.undo_landmark(None).unwrap();
    }
    let error = s.compute_registration().unwrap_err();
    assert!(
        matches!(&error, SessionError::Refused { what: "registration", reason } if reason.contains("too few point pairs")),
        "{error:?}"
    );
    assert_eq!(s.navigation(), before);
    assert!(s.undo_landmark(Some("vertex")).is_err());
}

#[test]
fn nudges_move_the_registration_and_undo_restores_it() {
    let mut s = session();
    let patient = patient();
    let pending = registered(&mut s, &patient);
    s.accept_registration(&pending.registration_id, ACCEPTED_MS)
        .unwrap();
    let (_, before) = s.navigation().registration.unwrap();
    let active = s
        .nudge(Nudge::Translate {
            axis: Axis::X,
            distance_mm: 2.0,
        })
        .unwrap();
    assert_eq!(active.undo.len(), 1);
    let (_, after) = s.navigation().registration.unwrap();
    // 2 mm along the model's own x axis.
    let moved = after.translation.vector - before.translation.vector;
    assert!((moved - before.rotation * Vector3::new(2.0, 0.0, 0.0)).norm() < EXACT_MM);
    s.nudge(Nudge::Rotate {
        axis: Axis::Z,
        angle_deg: 1.0,
    })
    .unwrap();
    s.nudge(Nudge::Undo).unwrap();
    s.nudge(Nudge::Undo).unwrap();
    let (_, undone) = s.navigation().registration.unwrap();
    assert!((undone.translation.vector - before.translation.vector).norm() < EXACT_MM);
    assert!(s.nudge(Nudge::Undo).is_err());
}

#[test]
fn rejecting_a_pending_registration_keeps_the_one_in_force() {
    let mut s = session();
    let patient = patient();
    let first = registered(&mut s, &patient);
    s.accept_registration(&first.registration_id, ACCEPTED_MS)
        .unwrap();
    let before = s.navigation();
    let second = s.compute_registration().unwrap();
    assert!(s.accept_registration("reg-999", ACCEPTED_MS).is_err());
    s.reject_registration(&second.registration_id).unwrap();
    assert_eq!(s.navigation(), before);
    assert!(s.pending_registration().is_none());
}

#[test]
fn verification_reports_the_tip_error_against_the_tolerance() {
    let mut s = session();
    let patient = patient();
    let pending = registered(&mut s, &patient);
    s.accept_registration(&pending.registration_id, ACCEPTED_MS)
        .unwrap();
    let vertex = s
        .application
        .landmarks
        .iter()
        .find(|l| l.name == "vertex")
        .unwrap()
        .position_mm;
    for (offset_mm, within) in [(0.5, true), (3.0, false)] {
        let step = s
            .start(
                StepKind::Verification {
                    landmark_id: "vertex".to_owned(),
                    tool_id: "pointer_50".to_owned(),
                },
                Some(0.5),
                None,
                100 * S,
            )
            .unwrap();
        for i in 0..20 {
            let p = vertex + Vector3::new(0.0, offset_mm, 0.0);
            feed(
                &mut s,
                "hmd-a",
                100 * S + i * FRAME_NS,
                &[
                    ("pointer_50", touching(&patient, p, 5.0)),
                    ("head_reference", patient.hmd_from_reference),
                ],
            );
        }
        let status = s.status(&step.step_id).unwrap();
        let Some(Outcome::Verification(v)) = status.outcome else {
            panic!("no verification: {status:?}");
        };
        assert!((v.error_mm - offset_mm).abs() < 1e-3, "{v:?}");
        assert_eq!(v.within_tolerance, within);
    }
    assert_eq!(s.record().verifications.len(), 2);
}

#[test]
fn a_tools_own_verification_tolerance_comes_before_the_servers() {
    let mut app = (*application()).clone();
    app.tools
        .iter_mut()
        .find(|t| t.name == "pointer_50")
        .unwrap()
        .verification_tolerance_mm = Some(4.0);
    let mut s = NavigationSession::new("or-1", Arc::new(app), SessionConfig::default());
    let patient = patient();
    let pending = registered(&mut s, &patient);
    s.accept_registration(&pending.registration_id, ACCEPTED_MS)
        .unwrap();
    let vertex = s
        .application
        .landmarks
        .iter()
        .find(|l| l.name == "vertex")
        .unwrap()
        .position_mm;
    let step = s
        .start(
            StepKind::Verification {
                landmark_id: "vertex".to_owned(),
                tool_id: "pointer_50".to_owned(),
            },
            Some(0.5),
            None,
            100 * S,
        )
        .unwrap();
    for i in 0..20 {
        let p = vertex + Vector3::new(0.0, 3.0, 0.0);
        feed(
            &mut s,
            "hmd-a",
            100 * S + i * FRAME_NS,
            &[
                ("pointer_50", touching(&patient, p, 5.0)),
                ("head_reference", patient.hmd_from_reference),
            ],
        );
    }
    let Some(Outcome::Verification(v)) = s.status(&step.step_id).unwrap().outcome else {
        panic!("no verification");
    };
    // 3 mm: over the server's 2 mm default, within the tool's 4 mm.
    assert_eq!(v.tolerance_mm, 4.0);
    assert!(v.within_tolerance, "{v:?}");
}

#[test]
fn a_saved_record_restores_what_the_session_established() {
    let mut s = session();
    s.start_case(case("case-1")).unwrap();
    let patient = patient();
    run_pivot(&mut s, "hmd-a", Vector3::new(0.0, -150.0, -5.0), 0);
    let pending = registered(&mut s, &patient);
    s.accept_registration(&pending.registration_id, ACCEPTED_MS)
        .unwrap();
    s.nudge(Nudge::Translate {
        axis: Axis::Y,
        distance_mm: 1.0,
    })
    .unwrap();
    let record = s.record().clone();
    let text = serde_json::to_string(&record).unwrap();

    let mut restarted = session();
    restarted
        .restore(serde_json::from_str(&text).unwrap(), &digest())
        .unwrap();
    // Restored, not in force: no registration, no calibrated tip, and nothing changes.
    assert!(restarted.is_held());
    let held = restarted.navigation();
    assert!(held.registration.is_none());
    assert!(
        !held.body_from_tip.contains_key("pointer_80"),
        "{:?}",
        held.body_from_tip.keys()
    );
    assert!(matches!(
        restarted.compute_registration(),
        Err(SessionError::NotResumed { case_id: Some(c) }) if c == "case-1"
    ));
    assert!(matches!(
        restarted.resume("case-2", ACCEPTED_MS + 1_000),
        Err(SessionError::WrongCase { .. })
    ));
    let resumed = restarted.resume("case-1", ACCEPTED_MS + 1_000).unwrap();
    assert_eq!(resumed.registration_accepted_unix_ms, Some(ACCEPTED_MS));
    assert!(
        resumed.to_string().contains("resumed case \"case-1\""),
        "{resumed}"
    );
    let (a, b) = (s.navigation(), restarted.navigation());
    assert_eq!(
        a.body_from_tip.keys().collect::<Vec<_>>(),
        b.body_from_tip.keys().collect::<Vec<_>>()
    );
    let (_, pose_a) = a.registration.unwrap();
    let (_, pose_b) = b.registration.unwrap();
    assert!((pose_a.translation.vector - pose_b.translation.vector).norm() < 1e-9);
    // The nudge survives, and so does its undo.
    restarted.nudge(Nudge::Undo).unwrap();
    // New ids do not collide with saved ones.
    let next = restarted.compute_registration().unwrap();
    assert_ne!(next.registration_id, pending.registration_id);
}

#[test]
fn a_record_naming_an_unknown_tool_is_refused_and_changes_nothing() {
    let mut s = session();
    run_pivot(&mut s, "hmd-a", Vector3::new(0.0, -150.0, -5.0), 0);
    let before = s.navigation();
    let mut record = s.record().clone();
    let mut calibration = record.calibrations["pointer_80"].clone();
    calibration.tool_id = "scalpel".to_owned();
    record
        .calibrations
        .insert("scalpel".to_owned(), calibration);
    let error = s.restore(record, &digest()).unwrap_err();
    assert!(
        matches!(&error, SessionError::BadSessionFile { reason } if reason.contains("calibrations.scalpel")),
        "{error:?}"
    );
    assert_eq!(s.navigation(), before);
}

#[test]
fn a_record_that_no_longer_passes_its_accept_gates_is_refused_naming_the_gate() {
    let mut s = session();
    s.start_case(case("case-1")).unwrap();
    let patient = patient();
    run_pivot(&mut s, "hmd-a", Vector3::new(0.0, -150.0, -5.0), 0);
    let pending = registered(&mut s, &patient);
    s.accept_registration(&pending.registration_id, ACCEPTED_MS)
        .unwrap();
    let good = s.record().clone();
    session().restore(good.clone(), &digest()).unwrap();

    let refused = |record: SessionRecord| {
        let mut fresh = session();
        let before = fresh.navigation();
        let error = fresh.restore(record, &digest()).unwrap_err();
        assert_eq!(fresh.navigation(), before, "nothing changes on a refusal");
        match error {
            SessionError::BadSessionFile { reason } => reason,
            other => panic!("{other:?}"),
        }
    };
    let limit = SessionConfig::default().pivot.max_rms_residual_mm;
    let mut slid = good.clone();
    slid.calibrations
        .get_mut("pointer_80")
        .unwrap()
        .rms_residual_mm = limit * 1.5;
    let reason = refused(slid);
    assert!(
        reason.contains("calibrations.pointer_80") && reason.contains("RMS residual"),
        "{reason}"
    );
    let mut few = good.clone();
    few.calibrations.get_mut("pointer_80").unwrap().samples_used = 3;
    assert!(refused(few).contains("3 samples <"));

    let mut shaky = good.clone();
    shaky.landmarks[0].spread_mm = 5.0;
    let reason = refused(shaky);
    assert!(
        reason.contains("landmarks[0]") && reason.contains("spread 5.000 mm"),
        "{reason}"
    );

    let mut unaccepted = good.clone();
    unaccepted
        .registration
        .as_mut()
        .unwrap()
        .registration
        .accepted = false;
    assert!(refused(unaccepted).contains("not marked accepted"));
    let mut two = good.clone();
    two.registration
        .as_mut()
        .unwrap()
        .registration
        .points
        .truncate(2);
    assert!(refused(two).contains("at least 3 points"));

    let mut verified = good;
    verified.verifications.push(VerificationRecord {
        landmark_id: "nasion".into(),
        tool_id: "pointer_80".into(),
        error_mm: 6.0,
        tolerance_mm: 2.0,
        within_tolerance: true,
        device_id: "hmd-a".into(),
        completed_unix_ms: 1,
    });
    assert!(refused(verified).contains("says otherwise"));
}

#[test]
fn accepted_print_scale_corrections_are_kept_per_marker_and_reach_the_pipelines() {
    let mut s = session();
    let before = s.navigation().version;
    let record = |marker: &str, scale: f64| surgnav_core::session::PrintScaleRecord {
        marker: marker.to_owned(),
        body_id: "calibrator".to_owned(),
        scale,
        uncertainty: 0.0005,
        samples_used: 30,
        device_id: "hmd-a".to_owned(),
        accepted_unix_ms: 1,
    };
    let unknown = s
        .accept_print_scale(vec![record("nope", 1.01)])
        .unwrap_err();
    assert!(
        matches!(&unknown, SessionError::Unknown { what: Named::Marker, name, .. } if name == "nope"),
        "{unknown:?}"
    );
    assert!(
        s.accept_print_scale(vec![record("calibrator_top", 0.0)])
            .is_err()
    );
    assert!(s.record().print_scale.is_empty());
    s.accept_print_scale(vec![
        record("calibrator_top", 1.01),
        record("calibrator_front", 1.01),
    ])
    .unwrap();
    let navigation = s.navigation();
    assert!(navigation.version > before);
    assert_eq!(navigation.marker_scale.get("calibrator_top"), Some(&1.01));
    assert_eq!(navigation.marker_scale.len(), 2);
    // Kept in the session file's record: a restored session applies it again.
    let mut saved = s.record().clone();
    saved.case = Some(case("case-1"));
    let mut restored = session();
    restored.restore(saved, &digest()).unwrap();
    assert!(
        restored.navigation().marker_scale.is_empty(),
        "held: not in force"
    );
    restored.resume("case-1", ACCEPTED_MS).unwrap();
    assert_eq!(restored.navigation().marker_scale, navigation.marker_scale);
}

/// Feeds one frame with its camera-frame measurements (camera at the headset's origin, each
/// pose with the same small covariance), as the live pipeline does.
fn feed_with_camera(s: &mut NavigationSession, t_ns: i64, bodies: &[(&str, Isometry3<f64>)]) {
    let listed: Vec<(String, Isometry3<f64>)> =
        bodies.iter().map(|(b, p)| ((*b).to_owned(), *p)).collect();
    let covariance = nalgebra::Matrix6::from_diagonal(&nalgebra::Vector6::new(
        1e-7, 1e-7, 1e-7, 1e-3, 1e-3, 1e-2,
    ));
    let measured: Vec<surgnav_vision::BodyMeasurement> = bodies
        .iter()
        .map(|(b, p)| surgnav_vision::BodyMeasurement {
            body: (*b).to_owned(),
            camera_from_body: *p,
            hmd_from_body: Some(*p),
            quality: Default::default(),
            covariance,
            ambiguity: surgnav_vision::Ambiguity::ResolvedByFit,
            markers: Vec::new(),
        })
        .collect();
    s.observe(
        &Observation {
            device_id: "hmd-a",
            capture_time_ns: t_ns,
            bodies: &listed,
            camera: Some(CameraObservation {
                pinhole: surgnav_vision::pose::Pinhole {
                    fx: 1000.0,
                    fy: 1000.0,
                    cx: 639.5,
                    cy: 359.5,
                    width: 1280,
                    height: 720,
                },
                bodies: &measured,
            }),
        },
        t_ns,
    );
}

#[test]
fn captures_with_their_error_model_predict_the_tre_to_first_order() {
    let mut s = session();
    let patient = patient();
    let mut t = 0;
    for landmark in REGISTERED {
        let status = capture_with(
            &mut s,
            &patient,
            landmark,
            t,
            Vector3::zeros(),
            |s, t, b| {
                feed_with_camera(s, t, b);
            },
        );
        assert_eq!(status.phase, StepPhase::Accepted);
        t += S;
    }
    let fle = s.record().landmarks[0]
        .fle
        .clone()
        .expect("capture error model kept");
    assert!(fle.frames >= 15, "{} frames", fle.frames);
    let pending = s.compute_registration().unwrap();
    assert!(
        pending.tre_model.contains("Danilchenko"),
        "{}",
        pending.tre_model
    );
    assert!(pending.expected_fre_mm.is_some_and(|f| f > 0.0));
    // Exact captures: FRE is zero, so FLE-from-FRE would predict no error at all; the
    // shared intrinsics uncertainty (0.3 %, 1 px) does not average away.
    assert!(pending.fre_mm < EXACT_MM);
    let entry = pending
        .targets
        .iter()
        .find(|t| t.target_id == "kocher_standard.entry")
        .unwrap();
    assert!(
        entry.predicted_tre_mm > 0.05 && entry.predicted_tre_mm < 5.0,
        "{entry:?}"
    );
    // The kept model survives the session file.
    let json = serde_json::to_string(s.record()).unwrap();
    let back: surgnav_core::session::SessionRecord = serde_json::from_str(&json).unwrap();
    assert_eq!(back.landmarks[0].fle, s.record().landmarks[0].fle);
}

#[test]
fn captures_without_camera_measurements_fall_back_to_fitzpatrick_west_maurer() {
    let mut s = session();
    let pending = registered(&mut s, &patient());
    assert!(s.record().landmarks.iter().all(|l| l.fle.is_none()));
    assert!(
        pending.tre_model.starts_with("Fitzpatrick"),
        "{}",
        pending.tre_model
    );
    assert_eq!(pending.expected_fre_mm, None);
}

/// When the session's registrations are accepted in these tests, unix ms.
const ACCEPTED_MS: u64 = 1_800_000_000_000;

fn digest() -> BTreeMap<String, String> {
    BTreeMap::from([
        ("application app.toml".to_owned(), "aa".to_owned()),
        ("landmarks".to_owned(), "bb".to_owned()),
    ])
}

fn case(case_id: &str) -> CaseRecord {
    CaseRecord {
        case_id: case_id.to_owned(),
        started_unix_ms: ACCEPTED_MS,
        application_digest: digest(),
    }
}

/// A registered case, saved: its record.
fn saved_case(case_id: &str) -> SessionRecord {
    let mut s = session();
    s.start_case(case(case_id)).unwrap();
    let pending = registered(&mut s, &patient());
    s.accept_registration(&pending.registration_id, ACCEPTED_MS)
        .unwrap();
    s.record().clone()
}

#[test]
fn a_case_whose_application_files_changed_is_not_restored_and_says_which() {
    let record = saved_case("case-7");
    let mut changed = digest();
    changed.insert("landmarks".to_owned(), "cc".to_owned());
    let mut s = session();
    let before = s.navigation();
    let error = s.restore(record, &changed).unwrap_err();
    assert!(
        matches!(&error, SessionError::BadSessionFile { reason } if reason.contains("landmarks changed") && reason.contains("case-7")),
        "{error:?}"
    );
    assert!(!s.is_held());
    assert_eq!(s.navigation(), before);
}

#[test]
fn an_expired_or_undated_registration_is_not_resumed() {
    let record = saved_case("case-8");
    let mut s = session();
    s.restore(record.clone(), &digest()).unwrap();
    let a_day_later = ACCEPTED_MS + 25 * 3600 * 1000;
    assert!(matches!(
        s.resume("case-8", a_day_later),
        Err(SessionError::RegistrationExpired {
            accepted_unix_ms: ACCEPTED_MS,
            ..
        })
    ));
    assert!(s.is_held() && s.navigation().registration.is_none());
    let mut undated = record;
    if let Some(active) = undated.registration.as_mut() {
        active.accepted_unix_ms = 0;
    }
    let mut s = session();
    s.restore(undated, &digest()).unwrap();
    assert!(matches!(
        s.resume("case-8", ACCEPTED_MS),
        Err(SessionError::RegistrationExpired {
            accepted_unix_ms: 0,
            ..
        })
    ));
}

#[test]
fn a_new_case_starts_empty_and_returns_what_the_old_one_had() {
    let record = saved_case("case-9");
    let mut s = session();
    s.restore(record.clone(), &digest()).unwrap();
    let previous = s.start_case(case("case-10")).unwrap();
    assert_eq!(previous.registration, record.registration);
    assert!(!s.is_held());
    assert!(s.record().registration.is_none() && s.record().landmarks.is_empty());
    assert_eq!(s.case().map(|c| c.case_id.as_str()), Some("case-10"));
    assert!(matches!(
        s.resume("case-10", ACCEPTED_MS),
        Err(SessionError::NothingToResume)
    ));
    assert!(matches!(
        s.start_case(case(" ")),
        Err(SessionError::InvalidField { field, .. }) if field == "case_id"
    ));
}

#[test]
fn nudges_are_bounded_per_call_and_in_all_and_a_refused_one_changes_nothing() {
    let mut s = session();
    let pending = registered(&mut s, &patient());
    s.accept_registration(&pending.registration_id, ACCEPTED_MS)
        .unwrap();
    let before = s.navigation();
    let metre = s.nudge(Nudge::Translate {
        axis: Axis::X,
        distance_mm: 1000.0,
    });
    assert!(
        matches!(
            metre,
            Err(SessionError::NudgeTooLarge { in_all: false, .. })
        ),
        "{metre:?}"
    );
    assert_eq!(s.navigation(), before);
    // 4 mm steps are allowed one by one until they add up past the 10 mm in all.
    for _ in 0..2 {
        s.nudge(Nudge::Translate {
            axis: Axis::X,
            distance_mm: 4.0,
        })
        .unwrap();
    }
    let third = s.nudge(Nudge::Translate {
        axis: Axis::X,
        distance_mm: 4.0,
    });
    assert!(
        matches!(third, Err(SessionError::NudgeTooLarge { in_all: true, moved_mm, .. }) if (moved_mm - 12.0).abs() < 1e-6),
        "{third:?}"
    );
    assert_eq!(s.record().registration.as_ref().unwrap().undo.len(), 2);
    // Back the other way is fine.
    s.nudge(Nudge::Translate {
        axis: Axis::X,
        distance_mm: -4.0,
    })
    .unwrap();
}

#[test]
fn recalibrating_the_pointer_makes_its_earlier_captures_stale_until_captured_again() {
    let mut s = session();
    let patient = patient();
    let first = registered(&mut s, &patient);
    s.accept_registration(&first.registration_id, ACCEPTED_MS)
        .unwrap();
    assert!(s.stale_landmarks().is_empty());
    // The captures used pointer_50's design tip; now it is pivot-calibrated.
    let t0 = 100 * S;
    let started = s
        .start(
            calibration("pointer_50", Method::Pivot),
            Some(2.0),
            None,
            t0,
        )
        .unwrap();
    for (i, p) in pivoting(
        Vector3::new(0.0, -130.0, -5.0),
        Point3::new(10.0, -20.0, 450.0),
        70,
    )
    .iter()
    .enumerate()
    {
        feed(
            &mut s,
            "hmd-a",
            t0 + i as i64 * FRAME_NS,
            &[("pointer_50", *p)],
        );
    }
    assert_eq!(
        s.status(&started.step_id).unwrap().phase,
        StepPhase::Accepted
    );
    let stale = s.stale_landmarks();
    assert_eq!(stale.len(), 6, "{stale:?}");
    let refused = s.compute_registration().unwrap_err();
    assert!(
        matches!(&refused, SessionError::StaleCaptures { landmarks } if landmarks.len() == 6),
        "{refused:?}"
    );
    // Captured again with the new tip, each is current; registering works again.
    let mut t = 200 * S;
    for landmark in REGISTERED {
        let status = capture(&mut s, &patient, landmark, t, Vector3::zeros());
        assert_eq!(status.phase, StepPhase::Accepted, "{landmark}: {status:?}");
        t += S;
    }
    assert!(s.stale_landmarks().is_empty());
    s.compute_registration().unwrap();
}

#[test]
fn an_adopted_registration_is_measured_at_the_captures_and_in_force_only_once_accepted() {
    let mut s = session();
    let patient = patient();
    let mut t = 0;
    for landmark in REGISTERED {
        // One capture touched 6 mm off: an outlier against a good registration.
        let offset = if landmark == "inion" {
            Vector3::new(0.0, 6.0, 0.0)
        } else {
            Vector3::zeros()
        };
        assert_eq!(
            capture(&mut s, &patient, landmark, t, offset).phase,
            StepPhase::Accepted
        );
        t += S;
    }
    // The peer's registration: the truth, shifted by 1 mm along x of the image.
    let proposed = patient.reference_from_image * Isometry3::translation(1.0, 0.0, 0.0);
    let adopted = s
        .adopt_registration(&proposed, "openigtlink 127.0.0.1:5 (ImageToReference)")
        .unwrap();
    assert_eq!(
        adopted.proposed_by.as_deref(),
        Some("openigtlink 127.0.0.1:5 (ImageToReference)")
    );
    assert!(
        !adopted.accepted && adopted.targets.is_empty(),
        "{adopted:?}"
    );
    assert_eq!(adopted.points.len(), REGISTERED.len());
    for point in &adopted.points {
        if point.landmark_id == "inion" {
            assert!(point.outlier && point.residual_mm > 5.0, "{point:?}");
        } else {
            assert!(
                !point.outlier && (point.residual_mm - 1.0).abs() < 1e-3,
                "{point:?}"
            );
        }
    }
    let rms = (adopted
        .points
        .iter()
        .map(|p| p.residual_mm.powi(2))
        .sum::<f64>()
        / adopted.points.len() as f64)
        .sqrt();
    assert!((adopted.fre_mm - rms).abs() < 1e-12);
    // Pending like a computed one: nothing shown until the operator accepts it.
    assert!(s.navigation().registration.is_none());
    assert_eq!(s.pending_registration(), Some(&adopted));
    s.accept_registration(&adopted.registration_id, ACCEPTED_MS)
        .unwrap();
    let (_, in_force) = s.navigation().registration.unwrap();
    assert!((in_force.translation.vector - proposed.translation.vector).norm() < EXACT_MM);
    // A pose that is not a number is refused, and what is in force stays.
    let mut broken = proposed;
    broken.translation.vector.x = f64::NAN;
    assert!(s.adopt_registration(&broken, "peer").is_err());
    assert!(s.navigation().registration.is_some());
}

/// Skin vertices of the head model above 30 mm below its equator, in a raster order a hand
/// could glide along: every `step`-th such vertex.
fn skin_path(s: &NavigationSession, step: usize) -> Vec<Point3<f64>> {
    let skin = &s.application.models[0].mesh.positions_mm;
    let (lo, hi) = s.application.models[0].mesh.bounds_mm().unwrap();
    let mid_z = (lo.z + hi.z) / 2.0;
    let mut upper: Vec<Point3<f64>> = skin
        .iter()
        .filter(|p| p.z > mid_z - 30.0)
        .copied()
        .collect();
    // Raster: bands of z, each band ordered by azimuth.
    upper.sort_by(|a, b| {
        let band = |p: &Point3<f64>| ((p.z - mid_z) / 10.0).floor() as i64;
        band(a)
            .cmp(&band(b))
            .then(a.y.atan2(a.x).total_cmp(&b.y.atan2(b.x)))
    });
    upper.into_iter().step_by(step).collect()
}

/// Starts a trace with `pointer_50` and feeds the tip along `path` (image frame) at about
/// `speed_mm_s`; returns the step and the time after the last frame.
fn trace_along(
    s: &mut NavigationSession,
    patient: &Patient,
    path: &[Point3<f64>],
    speed_mm_s: f64,
    t0: i64,
) -> (StepStatus, i64) {
    let step = s
        .start(
            StepKind::Trace {
                tool_id: "pointer_50".to_owned(),
            },
            Some(600.0),
            None,
            t0,
        )
        .unwrap();
    let mut t = t0;
    let mut previous: Option<Point3<f64>> = None;
    for p in path {
        let dt_ns = previous.map_or(FRAME_NS, |q| {
            (((p - q).norm() / speed_mm_s) * 1e9).max(FRAME_NS as f64) as i64
        });
        t += dt_ns;
        previous = Some(*p);
        let pointer = touching(patient, *p, 0.0);
        feed(
            s,
            "hmd-a",
            t,
            &[
                ("pointer_50", pointer),
                ("head_reference", patient.hmd_from_reference),
            ],
        );
    }
    (step, t)
}

#[test]
fn a_skin_trace_takes_spaced_points_while_the_tip_glides_and_skips_jumps() {
    let mut s = session();
    let patient = patient();
    let mut path = skin_path(&s, 15);
    // The tip lingers: the same point five times (one is taken).
    let linger = path[10];
    path.splice(10..10, std::iter::repeat_n(linger, 4));
    let (step, t) = trace_along(&mut s, &patient, &path, 60.0, 0);
    // A jump of 200 mm in one frame: skipped as too fast.
    let far = touching(&patient, path[0] + Vector3::new(0.0, 0.0, 200.0), 0.0);
    let t = t + S;
    feed(
        &mut s,
        "hmd-a",
        t,
        &[
            ("pointer_50", touching(&patient, path[0], 0.0)),
            ("head_reference", patient.hmd_from_reference),
        ],
    );
    feed(
        &mut s,
        "hmd-a",
        t + FRAME_NS,
        &[
            ("pointer_50", far),
            ("head_reference", patient.hmd_from_reference),
        ],
    );
    let status = s.status(&step.step_id).unwrap();
    assert_eq!(
        status.phase,
        StepPhase::Collecting,
        "a trace runs until finished"
    );
    let done = s.finish_step(&step.step_id, t + 2 * FRAME_NS).unwrap();
    assert_eq!(done.phase, StepPhase::Accepted, "{done:?}");
    let trace = s.record().surface_trace.clone().unwrap();
    assert!(trace.refused.too_close >= 4, "{:?}", trace.refused);
    assert_eq!(trace.refused.too_fast, 1, "{:?}", trace.refused);
    let points = trace.points();
    assert!(
        points.len() + 5 >= path.len(),
        "{} of {}",
        points.len(),
        path.len()
    );
    assert!(
        points
            .windows(2)
            .all(|w| (w[1] - w[0]).norm() >= TraceConfig::default().min_spacing_mm)
    );
    // The points are the skin in the reference frame.
    let on_skin = patient.reference_from_image * path[0];
    assert!((points[0] - on_skin).norm() < EXACT_MM);
}

#[test]
fn a_trace_with_too_few_points_fails_and_keeps_the_earlier_trace() {
    let mut s = session();
    let patient = patient();
    let path = skin_path(&s, 15);
    let (first, t) = trace_along(&mut s, &patient, &path, 60.0, 0);
    s.finish_step(&first.step_id, t).unwrap();
    let kept = s.record().surface_trace.clone().unwrap();
    let (second, t) = trace_along(&mut s, &patient, &path[..10], 60.0, t + S);
    let failed = s.finish_step(&second.step_id, t).unwrap();
    let StepPhase::Failed(failure) = &failed.phase else {
        panic!("{failed:?}");
    };
    assert_eq!(failure.cause, FailureCause::Incomplete);
    assert!(
        failure.detail.contains("10 points traced, 30 required"),
        "{failure:?}"
    );
    assert_eq!(s.record().surface_trace.as_ref(), Some(&kept));
}

#[test]
fn only_a_trace_is_finished_by_hand() {
    let mut s = session();
    let step = s
        .start(
            StepKind::Landmark {
                landmark_id: "nasion".to_owned(),
                tool_id: "pointer_50".to_owned(),
            },
            None,
            None,
            0,
        )
        .unwrap();
    assert!(matches!(
        s.finish_step(&step.step_id, S),
        Err(SessionError::Transition(_))
    ));
    assert_eq!(
        s.status(&step.step_id).unwrap().phase,
        StepPhase::Collecting
    );
}

#[test]
fn surface_registration_refines_three_coarse_landmarks_to_the_skin() {
    let mut s = session();
    let patient = patient();
    // Three landmarks touched 2–3 mm off: a coarse start.
    let mut t = 0;
    for (landmark, off) in [
        ("nasion", Vector3::new(2.0, -1.0, 1.0)),
        ("vertex", Vector3::new(-1.5, 2.0, 0.0)),
        ("tragus_left", Vector3::new(0.0, 1.5, -2.5)),
    ] {
        let status = capture(&mut s, &patient, landmark, t, off);
        assert_eq!(status.phase, StepPhase::Accepted, "{status:?}");
        t += S;
    }
    let path = skin_path(&s, 5);
    let (trace, t) = trace_along(&mut s, &patient, &path, 60.0, t);
    s.finish_step(&trace.step_id, t).unwrap();
    let points = s
        .record()
        .surface_trace
        .as_ref()
        .unwrap()
        .points_in_reference_mm
        .len();
    assert!(points >= 150, "{points} traced");

    let pending = s.compute_surface_registration(None).unwrap();
    let fit = pending.surface.clone().unwrap();
    assert_eq!(fit.start, "landmarks");
    assert_eq!(fit.model_id, "skin");
    assert_eq!(pending.tre_model, SURFACE_TRE_MODEL);
    assert!(fit.rms_distance_mm < 0.2, "{fit:?}");
    assert!(fit.weak_motion_mm < 1.0, "{fit:?}");
    // The skin fixes the pose far better than the three coarse landmarks did.
    let application = s.application.clone();
    let error_at = |pose: &Isometry3<f64>| {
        application
            .trajectories
            .iter()
            .map(|tr| (pose * tr.exit_mm - patient.reference_from_image * tr.exit_mm).norm())
            .fold(0.0, f64::max)
    };
    let surface_error = error_at(&pending.pose().unwrap());
    assert!(surface_error < 0.3, "surface {surface_error} mm");
    assert!(fit.change_translation_mm > 0.5, "{fit:?}");

    // Pending like a paired-point registration: nothing in force until accepted.
    assert!(s.navigation().registration.is_none());
    s.accept_registration(&pending.registration_id, ACCEPTED_MS)
        .unwrap();
    let (_, in_force) = s.navigation().registration.unwrap();
    assert!(error_at(&in_force) < 0.3);
    assert!(
        s.record()
            .registration
            .as_ref()
            .unwrap()
            .registration
            .surface
            .is_some()
    );
}

#[test]
fn surface_registration_without_a_trace_is_refused_and_nothing_changes() {
    let mut s = session();
    let patient = patient();
    let pending = registered(&mut s, &patient);
    assert!(matches!(
        s.compute_surface_registration(None),
        Err(SessionError::Refused { what: "surface registration", reason }) if reason.contains("no skin trace")
    ));
    assert_eq!(s.pending_registration(), Some(&pending));
    assert!(matches!(
        s.compute_surface_registration(Some("bone")),
        Err(SessionError::Refused { .. } | SessionError::Unknown { .. })
    ));
}

#[test]
fn a_trace_on_a_ridge_alone_is_refused_as_ill_conditioned() {
    let mut s = session();
    let patient = patient();
    // A registration in force, its landmark captures undone: the trace stands alone (captured
    // landmarks would be fitted with it and fix what it leaves loose).
    let pending = registered(&mut s, &patient);
    s.accept_registration(&pending.registration_id, ACCEPTED_MS)
        .unwrap();
    while s.undo_landmark(None).is_ok() {}
    assert!(s.record().landmarks.is_empty());
    // Points along one narrow band over the top of the head (a curve, not a surface): the
    // match cannot fix the motion along the band.
    let skin = &s.application.models[0].mesh.positions_mm;
    let (lo, hi) = s.application.models[0].mesh.bounds_mm().unwrap();
    let mid_x = (lo.x + hi.x) / 2.0;
    let mut band: Vec<Point3<f64>> = skin
        .iter()
        .filter(|p| (p.x - mid_x).abs() < 1.0 && p.z > (lo.z + hi.z) / 2.0)
        .copied()
        .collect();
    band.sort_by(|a, b| a.y.total_cmp(&b.y));
    let (trace, t) = trace_along(&mut s, &patient, &band, 60.0, 100 * S);
    let done = s.finish_step(&trace.step_id, t).unwrap();
    if done.phase != StepPhase::Accepted {
        // Too few vertices on the band for a trace: nothing to check here.
        panic!(
            "band trace not accepted ({} vertices): {done:?}",
            band.len()
        );
    }
    let error = s.compute_surface_registration(None).unwrap_err();
    assert!(
        matches!(&error, SessionError::Refused { reason, .. } if reason.contains("does not constrain")),
        "{error}"
    );
}

#[test]
fn a_capture_with_one_glitch_frame_is_taken_without_it_and_says_so() {
    let mut s = session();
    let patient = patient();
    let position = s.application.landmark("nasion").unwrap().position_mm;
    let step = s
        .start(
            StepKind::Landmark {
                landmark_id: "nasion".to_owned(),
                tool_id: "pointer_50".to_owned(),
            },
            Some(0.5),
            None,
            0,
        )
        .unwrap();
    for i in 0..20 {
        // Frame 7: a bad pose 3 mm off (a half-hidden marker), the rest still.
        let glitch = if i == 7 {
            Vector3::new(0.0, 0.0, 3.0)
        } else {
            Vector3::zeros()
        };
        feed(
            &mut s,
            "hmd-a",
            i * FRAME_NS,
            &[
                ("pointer_50", touching(&patient, position + glitch, 0.0)),
                ("head_reference", patient.hmd_from_reference),
            ],
        );
    }
    let status = s.status(&step.step_id).unwrap();
    assert_eq!(status.phase, StepPhase::Accepted, "{status:?}");
    let capture = s.record().landmarks.last().unwrap();
    assert_eq!(
        capture.selection.as_deref(),
        Some("1 outlier frame(s) left out")
    );
    let expected = patient.reference_from_image * position;
    assert!((capture.position() - expected).norm() < EXACT_MM);
}

#[test]
fn accepted_point_lists_are_part_of_the_case_kept_across_a_restore_and_cleared_by_a_new_case() {
    use surgnav_core::session::{PlannedPoint, PlannedPointList};
    let list = |id: &str, x: f64| PlannedPointList {
        proposal_id: id.to_owned(),
        proposed_by: "openigtlink 127.0.0.1:5 (Slicer)".to_owned(),
        points: vec![PlannedPoint {
            name: "F-1".to_owned(),
            group: "F".to_owned(),
            position_image_mm: Point3::new(x, 2.0, 3.0),
        }],
    };
    let mut s = session();
    s.start_case(case("case-1")).unwrap();
    s.accept_points(list("p-1", 1.0)).unwrap();
    s.accept_points(list("p-2", 5.0)).unwrap();
    // Accepted again under its id: replaces, and moves to the end.
    let kept = s.accept_points(list("p-1", 9.0)).unwrap().to_vec();
    assert_eq!(
        kept.iter()
            .map(|l| l.proposal_id.as_str())
            .collect::<Vec<_>>(),
        ["p-2", "p-1"]
    );
    assert_eq!(kept[1].points[0].position_image_mm.x, 9.0);
    let error = s.accept_points(list("p-3", f64::NAN)).unwrap_err();
    assert!(
        error.to_string().contains("not a finite position"),
        "{error}"
    );

    let text = serde_json::to_string(s.record()).unwrap();
    let mut restarted = session();
    restarted
        .restore(serde_json::from_str(&text).unwrap(), &digest())
        .unwrap();
    assert_eq!(restarted.record().planned_points, kept);

    s.start_case(case("case-2")).unwrap();
    assert!(s.record().planned_points.is_empty());
}
