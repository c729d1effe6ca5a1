#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

//! Navigation sessions through the real paths: a wearer's commands over the
//! QUIC control stream, the operator's calls over gRPC + TLS, tracking
//! watched live, and a session that survives a restart through its file.

use std::path::Path;
use std::sync::Arc;

use std::collections::BTreeMap;

use surgnav_core::session::{CalibrationRecord, CaseRecord, Method, SessionRecord};
use surgnav_hmd::HeadsetEvent;
use surgnav_proto::v1;
use surgnav_server::control::ControlService;
use surgnav_server::session::case::application_digest;
use surgnav_server::session::store::SessionStore;
use surgnav_server::session::{SessionConfig, SessionHub};
use surgnav_tests::operator::{authorised, start_control, start_with_sessions};
use surgnav_tests::{WAIT, config, endpoint, frame, next_matching};

fn application() -> surgnav_config::Application {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/examples/ventricular_catheter.toml"
    );
    surgnav_config::load(Path::new(path)).unwrap()
}

fn hub(state_dir: Option<&Path>) -> SessionHub {
    SessionHub::new(
        Arc::new(application()),
        SessionConfig::default(),
        surgnav_vision::TrackerOptions::default(),
        false,
        state_dir,
        "default",
    )
}

async fn command_result(headset: &mut surgnav_hmd::Headset, command_id: u64) -> v1::CommandResult {
    match next_matching(
        headset,
        |e| matches!(e, HeadsetEvent::CommandResult(r) if r.command_id == command_id),
    )
    .await
    {
        HeadsetEvent::CommandResult(result) => *result,
        other => panic!("not a command result: {other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_wearers_commands_act_in_the_session_the_operator_sees() {
    let hub = hub(None);
    let server = start_with_sessions(config(), hub.clone()).await;
    let endpoint = endpoint();
    let mut headset = surgnav_hmd::connect(&endpoint, &server.headset("hl2-a"))
        .await
        .unwrap();

    // Refused with the reason, nothing changed.
    assert!(headset.send_command(v1::HeadsetCommand {
        command_id: 1,
        command: Some(v1::headset_command::Command::ComputeRegistration(
            v1::ComputeRegistration::default()
        )),
    }));
    let result = command_result(&mut headset, 1).await;
    let Some(v1::command_result::Outcome::Error(reason)) = result.outcome else {
        panic!("expected a refusal: {result:?}");
    };
    // The registration's decisions stay with the operator (the application's [wearer] table).
    assert!(
        reason.contains("may not compute the registration"),
        "{reason}"
    );
    for (id, command) in [
        (
            10,
            v1::headset_command::Command::NudgeRegistration(v1::NudgeRegistration::default()),
        ),
        (
            11,
            v1::headset_command::Command::AcceptRegistration(v1::RegistrationRef::default()),
        ),
        (
            12,
            v1::headset_command::Command::StartCalibration(v1::StartCalibration {
                tool_id: "pointer_80".into(),
                method: v1::CalibrationMethod::Pivot.into(),
                device_id: "hl2-b".into(),
                ..Default::default()
            }),
        ),
    ] {
        assert!(headset.send_command(v1::HeadsetCommand {
            command_id: id,
            command: Some(command),
        }));
        let result = command_result(&mut headset, id).await;
        let Some(v1::command_result::Outcome::Error(reason)) = result.outcome else {
            panic!("expected a refusal: {result:?}");
        };
        assert!(
            reason.contains("may not") && (id != 12 || reason.contains("acts only on itself")),
            "{reason}"
        );
    }

    // A calibration the wearer starts captures from the wearer's headset.
    assert!(headset.send_command(v1::HeadsetCommand {
        command_id: 2,
        command: Some(v1::headset_command::Command::StartCalibration(
            v1::StartCalibration {
                tool_id: "pointer_80".into(),
                method: v1::CalibrationMethod::Pivot.into(),
                ..Default::default()
            }
        )),
    }));
    let result = command_result(&mut headset, 2).await;
    let Some(v1::command_result::Outcome::Calibration(progress)) = result.outcome else {
        panic!("expected progress: {result:?}");
    };
    assert_eq!(progress.phase(), v1::CalibrationPhase::WaitingForTool);
    assert_eq!(progress.device_id, "hl2-a");

    let mut control = start_control(ControlService::new("test").with_sessions(hub.clone())).await;
    let session = control
        .client
        .get_session(authorised(v1::GetSessionRequest::default()))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(session.active.len(), 1);
    assert_eq!(session.active[0].calibration_id, progress.calibration_id);
    let cancelled = control
        .client
        .cancel_calibration(authorised(v1::CalibrationRef {
            session_id: String::new(),
            calibration_id: progress.calibration_id.clone(),
        }))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(cancelled.phase(), v1::CalibrationPhase::Cancelled);
    // A cancelled step has nothing to accept or reject: the lifecycle refuses, naming why.
    let reference = v1::CalibrationRef {
        session_id: String::new(),
        calibration_id: progress.calibration_id.clone(),
    };
    let accepted = control
        .client
        .accept_calibration(authorised(reference.clone()))
        .await
        .unwrap_err();
    assert_eq!(accepted.code(), tonic::Code::FailedPrecondition);
    assert!(
        accepted.message().contains("cancelled: nothing to accept"),
        "{}",
        accepted.message()
    );
    let rejected = control
        .client
        .reject_calibration(authorised(reference))
        .await
        .unwrap_err();
    assert_eq!(rejected.code(), tonic::Code::FailedPrecondition);
    let missing = control
        .client
        .get_calibration_result(authorised(v1::CalibrationRef {
            session_id: String::new(),
            calibration_id: progress.calibration_id,
        }))
        .await
        .unwrap_err();
    assert_eq!(missing.code(), tonic::Code::FailedPrecondition);
    control.stop().await;
    headset.close("done").await;
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_operator_watches_a_headsets_tracking_live() {
    let hub = hub(None);
    let server = start_with_sessions(config(), hub.clone()).await;
    let mut control = start_control(ControlService::new("test").with_sessions(hub)).await;
    let mut watch = control
        .client
        .watch_tracking(authorised(v1::WatchTrackingRequest {
            device_id: "hl2-a".into(),
            ..Default::default()
        }))
        .await
        .unwrap()
        .into_inner();
    let endpoint = endpoint();
    let headset = surgnav_hmd::connect(&endpoint, &server.headset("hl2-a"))
        .await
        .unwrap();
    headset.send_frame(&frame(&headset, 1));
    let event = tokio::time::timeout(WAIT, watch.message())
        .await
        .expect("no tracking event")
        .unwrap()
        .unwrap();
    assert_eq!(event.device_id, "hl2-a");
    let update = event.update.unwrap();
    assert_eq!(update.frame_sequence, 1);
    // Every configured body is reported (none is in this blank frame).
    assert_eq!(update.bodies.len(), application().bodies.len());
    control.stop().await;
    headset.close("done").await;
    server.stop().await;
}

fn calibrated_record() -> SessionRecord {
    let mut record = SessionRecord::empty("default", &application().name);
    record.calibrations.insert(
        "pointer_80".into(),
        CalibrationRecord {
            calibration_id: "cal-7".into(),
            tool_id: "pointer_80".into(),
            method: Method::Pivot,
            tip_offset_mm: [0.0, -150.0, -5.0],
            shaft_direction: None,
            rms_residual_mm: 0.2,
            angular_spread_deg: 0.0,
            samples_used: 300,
            samples_rejected: 2,
            rotation_range_deg: 55.0,
            device_id: "hl2-a".into(),
            completed_unix_ms: 1,
            pivot_frame: None,
        },
    );
    record
}

fn case(case_id: &str, application_digest: BTreeMap<String, String>) -> CaseRecord {
    CaseRecord {
        case_id: case_id.to_owned(),
        started_unix_ms: 1,
        application_digest,
    }
}

#[tokio::test]
async fn a_restarted_server_holds_the_case_until_the_operator_resumes_it() {
    let dir = tempfile::tempdir().unwrap();
    let mut record = calibrated_record();
    record.case = Some(case("case-1", application_digest(&application()).unwrap()));
    SessionStore::new(dir.path()).save(&record).unwrap();
    let restarted = hub(Some(dir.path()));
    let snapshot = restarted.snapshot("").unwrap();
    assert!(snapshot.held, "restored, not in force");
    assert_eq!(
        snapshot.record.calibrations["pointer_80"].calibration_id,
        "cal-7"
    );
    let mut control = start_control(ControlService::new("test").with_sessions(restarted)).await;
    let session = control
        .client
        .get_session(authorised(v1::GetSessionRequest::default()))
        .await
        .unwrap()
        .into_inner();
    assert!(session.restored_not_in_force);
    assert_eq!(session.case_id, "case-1");
    // Nothing changes before the operator resumes the case.
    let refused = control
        .client
        .compute_registration(authorised(v1::ComputeRegistration::default()))
        .await
        .unwrap_err();
    assert_eq!(refused.code(), tonic::Code::FailedPrecondition);
    assert!(
        refused.message().contains("resume case \"case-1\""),
        "{refused:?}"
    );
    let wrong = control
        .client
        .resume_session(authorised(v1::ResumeSessionRequest {
            session_id: String::new(),
            case_id: "case-2".into(),
        }))
        .await
        .unwrap_err();
    assert_eq!(wrong.code(), tonic::Code::InvalidArgument, "{wrong:?}");
    let resumed = control
        .client
        .resume_session(authorised(v1::ResumeSessionRequest {
            session_id: String::new(),
            case_id: "case-1".into(),
        }))
        .await
        .unwrap()
        .into_inner();
    assert!(!resumed.restored_not_in_force);
    assert_eq!(resumed.calibrations.len(), 1);
    // A new case archives this one beside its file and starts empty.
    let fresh = control
        .client
        .start_case(authorised(v1::StartCaseRequest {
            session_id: String::new(),
            case_id: "case-2".into(),
        }))
        .await
        .unwrap()
        .into_inner();
    assert!(fresh.calibrations.is_empty());
    assert_eq!(fresh.case_id, "case-2");
    let archived: Vec<String> = std::fs::read_dir(dir.path().join("sessions"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n.contains(".case-case-1-"))
        .collect();
    assert_eq!(archived.len(), 1, "{archived:?}");
    // Every change is in the trail, in order, with its actor; and it survives a restart.
    let trail = control
        .client
        .get_audit(authorised(v1::GetAuditRequest::default()))
        .await
        .unwrap()
        .into_inner()
        .entries;
    let summary: Vec<(&str, &str)> = trail
        .iter()
        .map(|e| (e.actor.as_str(), e.action.as_str()))
        .collect();
    assert_eq!(summary.len(), 3, "{summary:?}");
    assert_eq!(summary[0].0, "server");
    assert!(summary[0].1.contains("restored"), "{summary:?}");
    assert_eq!(summary[1].0, "operator");
    assert!(
        summary[1].1.starts_with("resumed case \"case-1\""),
        "{summary:?}"
    );
    assert_eq!(summary[2], ("operator", "start case case-2"));
    assert!(trail.windows(2).all(|w| w[0].seq + 1 == w[1].seq));
    assert_eq!(trail[2].before_sha256, trail[1].after_sha256);
    control.stop().await;
    let again = hub(Some(dir.path()));
    assert_eq!(
        again.audit("").unwrap().len(),
        4,
        "the restart is one more entry"
    );
}

#[tokio::test]
async fn a_case_whose_application_changed_is_not_restored() {
    let dir = tempfile::tempdir().unwrap();
    let mut digest = application_digest(&application()).unwrap();
    let mesh = digest
        .keys()
        .find(|k| k.starts_with("mesh "))
        .unwrap()
        .clone();
    digest.insert(mesh.clone(), "0".repeat(64));
    let mut record = calibrated_record();
    record.case = Some(case("case-3", digest));
    let store = SessionStore::new(dir.path());
    store.save(&record).unwrap();
    let restarted = hub(Some(dir.path()));
    let snapshot = restarted.snapshot("").unwrap();
    assert!(!snapshot.held && snapshot.record.calibrations.is_empty());
    // The file is kept aside, with what changed in the log; nothing of it is in force.
    let aside: Vec<_> = std::fs::read_dir(dir.path().join("sessions"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n.contains("unreadable"))
        .collect();
    assert_eq!(aside.len(), 1, "{aside:?}");
    let error = restarted.load("").unwrap_err();
    assert!(
        matches!(
            error,
            surgnav_server::session::SessionError::NoSavedFile { .. }
        ),
        "{error:?}"
    );
    store.save(&record).unwrap();
    let error = restarted.load("").unwrap_err().to_string();
    assert!(error.contains(&format!("{mesh} changed")), "{error}");
}

#[tokio::test]
async fn an_unreadable_session_file_is_set_aside_and_a_bad_load_changes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let store = SessionStore::new(dir.path());
    let path = store.path("default").unwrap();
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(&path, "{ truncated").unwrap();
    let hub = hub(Some(dir.path()));
    // Started empty; the bad file kept aside for the operator.
    assert!(hub.snapshot("").unwrap().record.calibrations.is_empty());
    let aside: Vec<_> = std::fs::read_dir(path.parent().unwrap())
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n.contains("unreadable"))
        .collect();
    assert_eq!(aside.len(), 1, "{aside:?}");
    // An alarm in every snapshot for the server's lifetime, naming where the file went.
    let alarms = hub.snapshot("").unwrap().alarms;
    assert_eq!(alarms.len(), 1, "{alarms:?}");
    assert!(
        alarms[0].contains("NOT restored") && alarms[0].contains(&aside[0]),
        "{alarms:?}"
    );
    // A file that reads but is not a record is no reason to refuse the start.
    std::fs::write(&path, "{ truncated").unwrap();
    store.check_readable("default").unwrap();

    // A good state, then a file naming a tool this application lacks.
    store.save(&calibrated_record()).unwrap();
    hub.load("").unwrap();
    let mut bad = calibrated_record();
    let mut scalpel = bad.calibrations["pointer_80"].clone();
    scalpel.tool_id = "scalpel".into();
    bad.calibrations.insert("scalpel".into(), scalpel);
    store.save(&bad).unwrap();
    let error = hub.load("").unwrap_err().to_string();
    assert!(error.contains("scalpel"), "{error}");
    assert_eq!(hub.snapshot("").unwrap().record.calibrations.len(), 1);
}

#[tokio::test]
async fn a_failed_save_is_an_alarm_until_the_server_retries_it_successfully() {
    let dir = tempfile::tempdir().unwrap();
    let hub = hub(Some(dir.path()));
    // A file where the sessions folder should be: every write fails.
    let sessions = dir.path().join("sessions");
    std::fs::write(&sessions, "in the way").unwrap();
    let error = hub.save("").unwrap_err().to_string();
    assert!(error.contains("sessions"), "{error}");
    let alarms = hub.snapshot("").unwrap().alarms;
    assert!(
        alarms.len() == 1 && alarms[0].contains("is NOT saved") && alarms[0].contains("retries"),
        "{alarms:?}"
    );
    // The cause goes away; the next retry writes the file and the alarm clears.
    std::fs::remove_file(&sessions).unwrap();
    hub.tick();
    assert_eq!(
        hub.snapshot("").unwrap().alarms.len(),
        1,
        "not retried before its time"
    );
    tokio::time::sleep(std::time::Duration::from_millis(2100)).await;
    hub.tick();
    assert!(hub.snapshot("").unwrap().alarms.is_empty());
    assert!(sessions.join("default.json").exists());
}

/// The next list of the server's alarms the headset is told.
async fn next_alarms(headset: &mut surgnav_hmd::Headset) -> Vec<String> {
    loop {
        let HeadsetEvent::Notice(notice) =
            next_matching(headset, |e| matches!(e, HeadsetEvent::Notice(_))).await
        else {
            unreachable!()
        };
        if let surgnav_core::session::SessionNotice::ServerAlarms(alarms) =
            surgnav_core::session::SessionNotice::try_from(&notice).unwrap()
        {
            return alarms;
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_save_failing_while_headsets_run_reaches_their_banners_and_clears_when_saved() {
    let dir = tempfile::tempdir().unwrap();
    let hub = hub(Some(dir.path()));
    let server = start_with_sessions(config(), hub.clone()).await;
    let endpoint = endpoint();
    let mut headset = surgnav_hmd::connect(&endpoint, &server.headset("hl2-a"))
        .await
        .unwrap();
    // As it joins: nothing is wrong.
    assert_eq!(next_alarms(&mut headset).await, Vec::<String>::new());
    // A file where the sessions folder should be: the operator's save fails while the
    // headset runs, and the wearer is told without rejoining.
    let sessions = dir.path().join("sessions");
    std::fs::write(&sessions, "in the way").unwrap();
    hub.save("").unwrap_err();
    hub.tick();
    let alarms = next_alarms(&mut headset).await;
    assert!(
        alarms.len() == 1 && alarms[0].contains("is NOT saved"),
        "{alarms:?}"
    );
    assert_eq!(
        alarms,
        hub.snapshot("").unwrap().alarms,
        "the operator's list"
    );
    // Once a retry writes the file, the banner clears.
    std::fs::remove_file(&sessions).unwrap();
    tokio::time::sleep(std::time::Duration::from_millis(2100)).await;
    hub.tick();
    assert_eq!(next_alarms(&mut headset).await, Vec::<String>::new());
    assert!(sessions.join("default.json").exists());
    headset.close("done").await;
    server.stop().await;
}

#[tokio::test]
async fn a_session_file_changed_on_disk_is_not_restored_but_set_aside_with_an_alarm() {
    let dir = tempfile::tempdir().unwrap();
    let store = SessionStore::new(dir.path());
    let path = store.save(&calibrated_record()).unwrap();
    // One digit of the tip offset changed after the server wrote the file: still a valid
    // record, a different tip; the checksum tells.
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(text.contains("-150.0"), "{text}");
    std::fs::write(&path, text.replacen("-150.0", "-151.0", 1)).unwrap();
    store.check_readable("default").unwrap();
    let hub = hub(Some(dir.path()));
    let snapshot = hub.snapshot("").unwrap();
    assert!(snapshot.record.calibrations.is_empty() && !snapshot.held);
    let alarms = snapshot.alarms;
    assert_eq!(alarms.len(), 1, "{alarms:?}");
    assert!(alarms[0].contains("checksum"), "{alarms:?}");
    let aside: Vec<_> = std::fs::read_dir(path.parent().unwrap())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.to_string_lossy().contains("unreadable"))
        .collect();
    assert_eq!(aside.len(), 1, "{aside:?}");
    assert!(
        std::fs::read_to_string(&aside[0])
            .unwrap()
            .contains("-151.0"),
        "kept as found"
    );
}

#[test]
fn a_state_file_the_disk_will_not_give_back_refuses_the_start_and_is_left_in_place() {
    // A directory where the file should be: reading it is an I/O error (as a permission or
    // a failing disk would be; permissions do not stop root, who runs the tests in CI).
    let dir = tempfile::tempdir().unwrap();
    let store = SessionStore::new(dir.path());
    let path = store.path("default").unwrap();
    std::fs::create_dir_all(&path).unwrap();
    let error = store.check_readable("default").unwrap_err();
    assert!(error.is_io(), "{error:?}");
    assert!(
        error.to_string().contains(&path.display().to_string()),
        "{error}"
    );
    assert!(path.is_dir(), "left in place");
    // No file at all is a first start.
    store.check_readable("other").unwrap();

    let devices = dir.path().join("devices");
    std::fs::create_dir_all(devices.join("hl2-a.json")).unwrap();
    let error = surgnav_server::devices::DeviceRegistry::check_readable(dir.path()).unwrap_err();
    assert!(
        error.is_io() && error.to_string().contains("hl2-a.json"),
        "{error}"
    );
    assert!(devices.join("hl2-a.json").is_dir(), "left in place");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_state_file_set_aside_at_start_is_on_every_headset_s_banner() {
    use surgnav_hmd::runner::StreamObserver;
    use surgnav_render::display::{FrameLoop, SharedInputs};
    let dir = tempfile::tempdir().unwrap();
    let store = SessionStore::new(dir.path());
    let path = store.path("default").unwrap();
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(&path, "{ truncated").unwrap();
    let hub = hub(Some(dir.path()));
    let alarms = hub.startup_alarms();
    assert_eq!(alarms.len(), 1, "{alarms:?}");
    let server = start_with_sessions(config(), hub).await;
    let endpoint = endpoint();
    // Both headsets in at once: each is told as it joins, unasked.
    let mut headsets = Vec::new();
    for device in ["hl2-a", "hl2-b"] {
        headsets.push(
            surgnav_hmd::client::connect(&endpoint, &server.headset(device))
                .await
                .unwrap(),
        );
    }
    for headset in &mut headsets {
        let HeadsetEvent::Notice(notice) =
            next_matching(headset, |e| matches!(e, HeadsetEvent::Notice(_))).await
        else {
            unreachable!()
        };
        let notice = surgnav_core::session::SessionNotice::try_from(&notice).unwrap();
        assert_eq!(
            notice,
            surgnav_core::session::SessionNotice::ServerAlarms(alarms.clone())
        );
        // The wearer's banner, as the headset app's display loop makes it from the notice.
        let inputs = SharedInputs::new();
        let intrinsics =
            surgnav_core::camera::Intrinsics::from_horizontal_fov(640, 480, 60.0).unwrap();
        let see_through = surgnav_hmd::see_through::SeeThrough::new(intrinsics, inputs.clone());
        see_through.notice(&notice);
        let mut frame_loop = FrameLoop::new(
            surgnav_render::scene::SceneState::new(),
            inputs,
            Box::new(surgnav_hmd::see_through::DisplayClock(
                surgnav_hmd::HeadsetClock::new(),
            )),
        );
        let degraded = frame_loop.step().degraded;
        let banner = frame_loop.scene().alarms();
        let line = format!("SERVER ALARM: {}", alarms[0]);
        assert!(banner.contains(&line), "{banner:?}");
        assert!(
            line.contains("NOT restored") && line.contains(".unreadable"),
            "{line}"
        );
        assert!(
            degraded
                .iter()
                .any(|d| matches!(d, surgnav_render::display::Degraded::ServerAlarm(_)))
        );
    }
    for headset in headsets {
        headset.close("done").await;
    }
    server.stop().await;
}
