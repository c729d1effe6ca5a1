#![allow(clippy::unwrap_used)] // test code: a failed setup should fail the test loudly

//! The operator's console in a real browser (Debian's headless Chromium, driven by
//! playwright-core from `tests/console/`) against a server with two simulated headsets: login
//! is needed for every page and action; a wrong token, a missing or wrong CSRF token and
//! cross-site requests are refused; the cookie's flags hold; an action is audited under the
//! operator's name; a refusal reads as the gRPC service's; a stopped server shows on the page
//! within 2 s and the page recovers when a new console on the same state directory returns,
//! with the login it had and its CSRF token still good. Screenshots of each step are kept in
//! `<target>/tmp/console-screenshots/`.

use surgnav_server::session::audit::Actor;
use surgnav_tests::console::ConsoleRig;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_console_needs_a_login_refuses_forgeries_audits_the_operator_and_survives_a_server_restart()
 {
    let mut rig = ConsoleRig::start().await;
    let artefacts = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("console-screenshots");
    let outcome = rig.drive_browser("test", &artefacts, &[]).await;
    let audit = rig.hub.audit("").unwrap();
    rig.stop().await;
    let output = outcome.unwrap_or_else(|failure| panic!("the browser test failed:\n{failure}"));
    assert!(output.contains("checks passed"), "{output}");
    // The case the console started is the operator's, by name, in the session's trail.
    let started = audit
        .iter()
        .find(|e| e.action.contains("case-42"))
        .unwrap_or_else(|| panic!("no audit entry for the console's case: {audit:?}"));
    assert_eq!(started.actor, Actor::Console("alice".to_owned()));
    // And the change made after the restart, with the login made before it.
    let after_restart = audit
        .iter()
        .find(|e| e.action.contains("case-43"))
        .unwrap_or_else(|| {
            panic!("no audit entry for the case started after the restart: {audit:?}")
        });
    assert_eq!(after_restart.actor, Actor::Console("alice".to_owned()));
    // Nothing the refused requests asked for happened.
    assert!(
        audit
            .iter()
            .all(|e| !e.action.contains("forged") && !e.action.contains("anon")),
        "{audit:?}"
    );
    for step in [
        "02-overview",
        "03-case-and-refusal",
        "04-server-stopped",
        "05-recovered",
    ] {
        assert!(
            artefacts.join(format!("{step}.png")).is_file(),
            "screenshot {step} missing"
        );
    }
}

/// The rest of a procedure clicked through the console while hl2-a watches it: the catheter
/// calibrated in the calibrator, six landmarks captured (one touched at the wrong place:
/// flagged as an outlier in the list, the table and the plot, the registration rejected and
/// the capture undone and taken again), the registration computed and accepted, verification
/// passing at the nasion and flagged at the vertex, the live 3D view (the models, the planned
/// and captured landmarks, hl2-a's pointer and camera where gRPC's values put them, the pixels
/// at the drawn points theirs), a recording started and stopped, and a camera calibration's
/// coverage grid; every value on the page equals the gRPC service's.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_procedure_clicked_through_the_console_shows_what_the_grpc_service_reports() {
    let mut rig = ConsoleRig::start().await;
    let artefacts = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("console-procedure");
    let outcome = rig.drive_browser("procedure", &artefacts, &[]).await;
    let audit = rig.hub.audit("").unwrap();
    let recording = rig.recorder.status();
    // Read before the rig goes (its state directory with it).
    let summary = recording
        .path
        .as_ref()
        .map(|path| surgnav_recording::read::summarise(std::fs::File::open(path).unwrap()));
    rig.stop().await;
    let output = outcome.unwrap_or_else(|failure| panic!("the browser test failed:\n{failure}"));
    assert!(output.contains("checks passed"), "{output}");
    // Each decision is the console operator's, by name, in the session's trail.
    let console = Actor::Console("alice".to_owned());
    for what in [
        "calibration",
        "landmark",
        "registration",
        "verif",
        "recording started",
        "recording stopped",
    ] {
        assert!(
            audit
                .iter()
                .any(|e| e.actor == console && e.action.to_lowercase().contains(what)),
            "no audit entry by the console's operator for {what}: {audit:#?}"
        );
    }
    // The recording the buttons made is a whole file holding what the page counted.
    let path = recording.path.expect("the recording's file");
    let summary = summary.expect("the recording's summary");
    assert!(
        summary.ended_with.is_none(),
        "{}: {:?}",
        path.display(),
        summary.ended_with
    );
    assert_eq!(
        (summary.frames, summary.updates),
        (recording.frames, recording.updates),
        "{}",
        path.display()
    );
    for step in [
        "10-catheter-result",
        "12-registration-outlier",
        "13-registration-accepted",
        "14-verification-flagged",
        "15-recording",
        "16-camera-calibration",
        "17-camera-view",
        "18-view3d",
        "19-view3d-all",
    ] {
        assert!(
            artefacts.join(format!("{step}.png")).is_file(),
            "screenshot {step} missing"
        );
    }
}
