//! The server commands: turn the arguments into a call of [`Client`] and
//! print the [`report`] view of its answer.

use std::io::{IsTerminal, Write};
use std::process::ExitCode;

use surgnav_core::manual::Axis as NudgeAxis;
use surgnav_core::session::{Method as CalibrationMethod, Nudge, PrintScaleStatus, StepPhase};
use surgnav_operator::cli::{
    Axis, CalibrationAction, CameraCalibrationAction, Command, LandmarkAction, Method, NudgeArgs,
    PrintScaleAction, ProposalAction, RecordAction, RegistrationAction, ServerArgs, SessionAction,
    TimeOffsetAction, TraceAction, VerifyArgs, WatchArgs,
};
use surgnav_operator::client::{
    Client, ClientError, StartCalibration, StartPrintScale, StillCapture,
};
use surgnav_operator::device_report::{
    CameraCalibrationReport, DeviceRecordReport, PrintScaleReport, TimeOffsetReport,
};
use surgnav_operator::recording::RecordingStatusReport;
use surgnav_operator::report::{
    AuditReport, CalibrationReport, DevicesReport, LandmarkReport, ProgressReport, ProposalsReport,
    RegistrationReport, RejectReport, ServerInfoReport, SessionReport, SessionsReport, TraceReport,
    TrackingLine, UndoReport, VerificationReport,
};

/// Exit status of a verification that completed but exceeded its tolerance.
const EXIT_FLAGGED: u8 = 3;

fn print<T: serde::Serialize>(json: bool, report: &T, text: impl FnOnce(&T) -> String) {
    if json {
        match serde_json::to_string_pretty(report) {
            Ok(s) => println!("{s}"),
            Err(e) => eprintln!("error: the result could not be written as JSON: {e}"),
        }
    } else {
        print!("{}", text(report));
    }
}

/// One JSON object on one line (streams).
fn print_json_line<T: serde::Serialize>(report: &T) {
    match serde_json::to_string(report) {
        Ok(s) => println!("{s}"),
        Err(e) => eprintln!("error: the result could not be written as JSON: {e}"),
    }
}

fn method(method: Method) -> CalibrationMethod {
    match method {
        Method::Pivot => CalibrationMethod::Pivot,
        Method::Spin => CalibrationMethod::Spin,
        Method::Calibrator => CalibrationMethod::Calibrator,
        Method::MarkerToMarker => CalibrationMethod::MarkerToMarker,
    }
}

/// Runs a server command (`main` runs the offline ones).
pub async fn run(command: &Command, server: &ServerArgs, json: bool) -> anyhow::Result<ExitCode> {
    let mut client = Client::connect(&server.target()).await?;
    let session_id = server.session.clone();
    match command {
        Command::Calibrate { .. }
        | Command::Print { .. }
        | Command::Register(_)
        | Command::Recording { .. } => {
            anyhow::bail!(
                "`calibrate`, `register` and `recording` are offline commands; they call no server"
            )
        }
        Command::Record { action } => {
            let status = match action {
                RecordAction::Start => client.start_recording().await?,
                RecordAction::Stop => client.stop_recording().await?,
                RecordAction::Status => client.recording_status().await?,
            };
            let report = RecordingStatusReport::from(&status);
            print(json, &report, RecordingStatusReport::to_text);
            if status.alarm && !status.recording {
                return Ok(ExitCode::FAILURE);
            }
        }
        Command::ServerInfo => {
            let info = client.server_info().await?;
            print(
                json,
                &ServerInfoReport::from(&info),
                ServerInfoReport::to_text,
            );
        }
        Command::Sessions => {
            let sessions = client.list_sessions().await?;
            print(
                json,
                &SessionsReport::from(&sessions[..]),
                SessionsReport::to_text,
            );
        }
        Command::Devices => {
            let devices = client.list_devices(&session_id).await?;
            print(
                json,
                &DevicesReport::from(&devices[..]),
                DevicesReport::to_text,
            );
        }
        Command::Watch(args) => watch(&mut client, session_id, args, json).await?,
        Command::Calibration { action } => {
            return calibration(&mut client, session_id, action, json).await;
        }
        Command::Landmark { action } => landmark(&mut client, session_id, action, json).await?,
        Command::Registration { action } => {
            registration(&mut client, session_id, action, json).await?;
        }
        Command::Verify(args) => return verify(&mut client, session_id, args, json).await,
        Command::Audit => {
            let entries = client.audit(&session_id).await?;
            print(json, &AuditReport::from(&entries[..]), AuditReport::to_text);
        }
        Command::Proposals { action } => {
            let proposals = match action {
                ProposalAction::List => client.list_proposals(&session_id).await?,
                ProposalAction::Accept { id } => {
                    vec![client.decide_proposal(&session_id, id, true).await?]
                }
                ProposalAction::Reject { id } => {
                    vec![client.decide_proposal(&session_id, id, false).await?]
                }
            };
            let report = ProposalsReport::from(&proposals[..]);
            print(json, &report, ProposalsReport::to_text);
        }
        Command::Device { device } => {
            let record = client.get_device_record(device).await?;
            print(
                json,
                &DeviceRecordReport::from(&record),
                DeviceRecordReport::to_text,
            );
        }
        Command::CameraCalibration { action } => {
            return camera_calibration(&mut client, action, json).await;
        }
        Command::TimeOffset { action } => return time_offset(&mut client, action, json).await,
        Command::PrintScale { action } => {
            return print_scale(&mut client, session_id, action, json).await;
        }
        Command::Session { action } => {
            let snapshot = match &action {
                SessionAction::Show => client.get_session(&session_id).await?,
                SessionAction::Save => client.save_session(&session_id).await?,
                SessionAction::Load => client.load_session(&session_id).await?,
                SessionAction::StartCase { case_id } => {
                    client.start_case(&session_id, case_id).await?
                }
                SessionAction::Resume { case_id } => {
                    client.resume_session(&session_id, case_id).await?
                }
            };
            let report = SessionReport::from(&snapshot);
            let file = report.file.clone().unwrap_or_default();
            print(json, &report, |r| {
                let heading = match action {
                    SessionAction::Show => String::new(),
                    SessionAction::Save => format!("saved session {} to {file}\n", r.session_id),
                    SessionAction::Load => {
                        format!("loaded session {} from {file}\n", r.session_id)
                    }
                    SessionAction::StartCase { case_id } => {
                        format!("started case {case_id} in session {}\n", r.session_id)
                    }
                    SessionAction::Resume { case_id } => {
                        format!("resumed case {case_id} in session {}\n", r.session_id)
                    }
                };
                heading + &r.to_text()
            });
        }
    }
    Ok(ExitCode::SUCCESS)
}

async fn watch(
    client: &mut Client,
    session_id: String,
    args: &WatchArgs,
    json: bool,
) -> anyhow::Result<()> {
    if args.count == Some(0) {
        return Ok(());
    }
    let mut stream = client
        .watch_tracking(&session_id, args.device.as_deref(), args.rate)
        .await?;
    if std::io::stderr().is_terminal() {
        eprintln!("watching tracking; Ctrl-C stops");
    }
    let mut received = 0u64;
    while let Some(event) = stream.next().await? {
        let line = TrackingLine::from(&event);
        if json {
            print_json_line(&line);
        } else {
            print!("{}", line.to_text());
        }
        received += 1;
        if args.count.is_some_and(|n| received >= n) {
            break;
        }
    }
    Ok(())
}

async fn calibration(
    client: &mut Client,
    session_id: String,
    action: &CalibrationAction,
    json: bool,
) -> anyhow::Result<ExitCode> {
    match action {
        CalibrationAction::Start {
            tool,
            method: m,
            hole,
            duration,
            device,
            wait,
            review,
        } => {
            let start = StartCalibration {
                tool_id: tool.clone(),
                method: method(*m),
                hole: hole.clone(),
                duration_s: *duration,
                device_id: device.clone(),
                review: *review,
            };
            let progress = client.start_calibration(&session_id, &start).await?;
            if *wait {
                return follow(client, &session_id, &progress.step_id, json).await;
            }
            let report = ProgressReport::from(&progress);
            print(json, &report, |r| {
                format!(
                    "{}follow: surgnav calibration watch {id}; cancel: surgnav calibration cancel {id}\n",
                    r.to_text(),
                    id = r.calibration_id
                )
            });
        }
        CalibrationAction::Watch { id } => return follow(client, &session_id, id, json).await,
        CalibrationAction::Cancel { id } => {
            let progress = client.cancel_calibration(&session_id, id).await?;
            print(
                json,
                &ProgressReport::from(&progress),
                ProgressReport::to_text,
            );
        }
        CalibrationAction::Accept { id } => {
            let progress = client.accept_calibration(&session_id, id).await?;
            print(
                json,
                &ProgressReport::from(&progress),
                ProgressReport::to_text,
            );
        }
        CalibrationAction::Reject { id } => {
            let progress = client.reject_calibration(&session_id, id).await?;
            print(
                json,
                &ProgressReport::from(&progress),
                ProgressReport::to_text,
            );
        }
        CalibrationAction::Result { id } => {
            let result = client.calibration_result(&session_id, id).await?;
            print(
                json,
                &CalibrationReport::from(&result),
                CalibrationReport::to_text,
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// Follows a calibration: one updating line on a terminal, a line per
/// change otherwise (JSON: an object per change); then the result, or an
/// error naming why it failed.
async fn follow(
    client: &mut Client,
    session_id: &str,
    id: &str,
    json: bool,
) -> anyhow::Result<ExitCode> {
    let in_place = !json && std::io::stdout().is_terminal();
    let last = client
        .follow_calibration(session_id, id, |progress| {
            let report = ProgressReport::from(progress);
            if json {
                print_json_line(&report);
            } else if in_place {
                // Carriage return and erase-line: rewrite the status in place.
                print!("\r\x1b[2K{}", report.to_line());
                let _ = std::io::stdout().flush();
            } else {
                println!("{}", report.to_line());
            }
        })
        .await;
    if in_place {
        println!();
    }
    let last = last?;
    match &last.phase {
        StepPhase::Accepted => {
            if !json {
                if let Some(result) = &ProgressReport::from(&last).result {
                    print!("{}", result.to_text());
                }
            }
            Ok(ExitCode::SUCCESS)
        }
        StepPhase::Pending => {
            if !json {
                if let Some(result) = &ProgressReport::from(&last).result {
                    print!("{}", result.to_text());
                }
                println!(
                    "pending: not in force until `surgnav calibration accept {id}` (or reject {id})"
                );
            }
            Ok(ExitCode::SUCCESS)
        }
        StepPhase::Failed(why) => {
            anyhow::bail!("calibration {id} failed: {why}; the calibration in force (if any) stays")
        }
        StepPhase::Cancelled => {
            anyhow::bail!("calibration {id} was cancelled; the calibration in force (if any) stays")
        }
        phase => anyhow::bail!("calibration {id} ended {}", phase.name()),
    }
}

async fn landmark(
    client: &mut Client,
    session_id: String,
    action: &LandmarkAction,
    json: bool,
) -> anyhow::Result<()> {
    match action {
        LandmarkAction::Capture {
            name,
            tool,
            device,
            duration,
        } => {
            if std::io::stderr().is_terminal() {
                eprintln!("capturing {name}: hold the pointer tip still on it");
            }
            let capture = client
                .capture_landmark(
                    &session_id,
                    &StillCapture {
                        landmark_id: name.clone(),
                        tool_id: tool.clone(),
                        device_id: device.clone(),
                        duration_s: *duration,
                    },
                )
                .await?;
            print(
                json,
                &LandmarkReport::from(&capture),
                LandmarkReport::to_text,
            );
        }
        LandmarkAction::Undo { name } => {
            client.undo_landmark(&session_id, name.as_deref()).await?;
            let report = UndoReport {
                landmark_id: name.clone(),
                undone: true,
            };
            print(json, &report, UndoReport::to_text);
        }
    }
    Ok(())
}

async fn registration(
    client: &mut Client,
    session_id: String,
    action: &RegistrationAction,
    json: bool,
) -> anyhow::Result<()> {
    let report = match action {
        RegistrationAction::Compute { surface: false, .. } => {
            RegistrationReport::from(&client.compute_registration(&session_id).await?)
        }
        RegistrationAction::Compute {
            surface: true,
            model,
        } => RegistrationReport::from(
            &client
                .compute_surface_registration(&session_id, model.as_deref())
                .await?,
        ),
        RegistrationAction::Trace { action } => {
            let progress = match action {
                TraceAction::Start {
                    tool,
                    device,
                    duration,
                    wait,
                } => {
                    let started = client
                        .start_surface_trace(
                            &session_id,
                            tool.as_deref(),
                            device.as_deref(),
                            *duration,
                        )
                        .await?;
                    if *wait {
                        client
                            .follow_surface_trace(&session_id, &started.trace_id, |p| {
                                if !json {
                                    eprint!("{}", TraceReport::from(p).to_text());
                                }
                            })
                            .await?
                    } else {
                        started
                    }
                }
                TraceAction::Watch { id } => {
                    client
                        .follow_surface_trace(&session_id, id, |p| {
                            if !json {
                                eprint!("{}", TraceReport::from(p).to_text());
                            }
                        })
                        .await?
                }
                TraceAction::Finish { id } => {
                    client.end_surface_trace(&session_id, id, false).await?
                }
                TraceAction::Cancel { id } => {
                    client.end_surface_trace(&session_id, id, true).await?
                }
            };
            print(json, &TraceReport::from(&progress), TraceReport::to_text);
            return Ok(());
        }
        RegistrationAction::Accept { id } => {
            RegistrationReport::from(&client.accept_registration(&session_id, id).await?)
        }
        RegistrationAction::Reject { id } => {
            client.reject_registration(&session_id, id).await?;
            let report = RejectReport {
                registration_id: id.clone(),
                rejected: true,
            };
            print(json, &report, RejectReport::to_text);
            return Ok(());
        }
        RegistrationAction::Nudge(args) => RegistrationReport::from(
            &client
                .nudge_registration(&session_id, &nudge(args)?)
                .await?,
        ),
    };
    print(json, &report, RegistrationReport::to_text);
    Ok(())
}

/// The adjustment of `surgnav registration nudge`. The delta must be rigid; the server checks
/// the amounts.
fn nudge(args: &NudgeArgs) -> anyhow::Result<Nudge> {
    if args.undo {
        return Ok(Nudge::Undo);
    }
    if let Some(delta) = &args.delta {
        if delta.len() != 16 {
            anyhow::bail!(
                "--delta: a row-major 4x4 matrix is 16 comma-separated numbers, got {}",
                delta.len()
            );
        }
        let delta = surgnav_core::geometry::rigid_from_row_major(delta)
            .map_err(|e| anyhow::anyhow!("--delta: {e}"))?;
        return Ok(Nudge::SixDof(delta));
    }
    let axis = match args.axis {
        Some(Axis::X) => NudgeAxis::X,
        Some(Axis::Y) => NudgeAxis::Y,
        Some(Axis::Z) => NudgeAxis::Z,
        None => anyhow::bail!("--axis: name the axis of the adjustment (x, y or z)"),
    };
    match (args.translate_mm, args.rotate_deg) {
        (Some(distance_mm), None) => Ok(Nudge::Translate { axis, distance_mm }),
        (None, Some(angle_deg)) => Ok(Nudge::Rotate { axis, angle_deg }),
        _ => anyhow::bail!("give exactly one of --translate-mm and --rotate-deg"),
    }
}

async fn verify(
    client: &mut Client,
    session_id: String,
    args: &VerifyArgs,
    json: bool,
) -> anyhow::Result<ExitCode> {
    if std::io::stderr().is_terminal() {
        eprintln!("verifying at {}: hold the tip still on it", args.name);
    }
    let verification = client
        .verify_landmark(
            &session_id,
            &StillCapture {
                landmark_id: args.name.clone(),
                tool_id: args.tool.clone(),
                device_id: args.device.clone(),
                duration_s: args.duration,
            },
        )
        .await?;
    let report = VerificationReport::from(&verification);
    print(json, &report, VerificationReport::to_text);
    Ok(if report.within_tolerance {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(EXIT_FLAGGED)
    })
}

/// Prints a stream of statuses: JSON lines, one line rewritten in place on a terminal, or a
/// line per change.
struct Lines {
    json: bool,
    in_place: bool,
}

impl Lines {
    fn new(json: bool) -> Self {
        Self {
            json,
            in_place: !json && std::io::stdout().is_terminal(),
        }
    }
    fn show<T: serde::Serialize>(&self, report: &T, line: String) {
        if self.json {
            print_json_line(report);
        } else if self.in_place {
            print!("\r\x1b[2K{line}");
            let _ = std::io::stdout().flush();
        } else {
            println!("{line}");
        }
    }
    fn end(&self) {
        if self.in_place {
            println!();
        }
    }
}

async fn camera_calibration(
    client: &mut Client,
    action: &CameraCalibrationAction,
    json: bool,
) -> anyhow::Result<ExitCode> {
    use CameraCalibrationAction as A;
    let status = match action {
        A::Start {
            device,
            camera,
            duration,
            wait,
        } => {
            let status = client
                .start_camera_calibration(device, *camera, *duration)
                .await?;
            if !*wait {
                print(json, &CameraCalibrationReport::from(&status), |r| {
                    format!(
                        "{}show the board from several sides; follow: surgnav camera-calibration watch --device {device}\n",
                        r.to_text()
                    )
                });
                return Ok(ExitCode::SUCCESS);
            }
            return follow_camera(client, device, json).await;
        }
        A::Watch { device } => return follow_camera(client, device, json).await,
        A::Finish { device } => client.finish_camera_calibration(device).await?,
        A::Cancel { device } => client.cancel_camera_calibration(device).await?,
        A::Reject { device } => client.reject_camera_calibration(device).await?,
        A::Accept { device } => {
            let record = client.accept_camera_calibration(device).await?;
            print(json, &DeviceRecordReport::from(&record), |r| {
                format!("accepted: in force for {device}'s frames\n{}", r.to_text())
            });
            return Ok(ExitCode::SUCCESS);
        }
        A::Show { device } => {
            let record = client.get_device_record(device).await?;
            let status = record.camera_calibration.ok_or_else(|| {
                anyhow::anyhow!(
                    "device {device} has had no camera calibration since the server started"
                )
            })?;
            print(
                json,
                &CameraCalibrationReport::from(&status),
                CameraCalibrationReport::to_text,
            );
            return Ok(ExitCode::SUCCESS);
        }
    };
    print(
        json,
        &CameraCalibrationReport::from(&status),
        CameraCalibrationReport::to_text,
    );
    Ok(ExitCode::SUCCESS)
}

async fn follow_camera(client: &mut Client, device: &str, json: bool) -> anyhow::Result<ExitCode> {
    let lines = Lines::new(json);
    let last = client
        .follow_camera_calibration(device, |s| {
            let report = CameraCalibrationReport::from(s);
            lines.show(&report, report.to_line());
        })
        .await;
    lines.end();
    let last = last?;
    let report = CameraCalibrationReport::from(&last);
    if !json {
        print!("{}", report.to_text());
    }
    match &last.phase {
        StepPhase::Failed(why) => {
            anyhow::bail!("camera calibration {} failed: {why}", last.calibration_id)
        }
        StepPhase::Cancelled => anyhow::bail!(
            "camera calibration {} was cancelled; the intrinsics in force stay",
            last.calibration_id
        ),
        _ => Ok(ExitCode::SUCCESS),
    }
}

async fn time_offset(
    client: &mut Client,
    action: &TimeOffsetAction,
    json: bool,
) -> anyhow::Result<ExitCode> {
    use TimeOffsetAction as A;
    let status = match action {
        A::Start {
            device,
            body,
            duration,
            wait,
        } => {
            let status = client
                .start_time_offset(device, body.as_deref(), *duration)
                .await?;
            if !*wait {
                print(json, &TimeOffsetReport::from(&status), |r| {
                    format!(
                        "{}look at the static body and move the head naturally; follow: surgnav time-offset watch --device {device}\n",
                        r.to_text()
                    )
                });
                return Ok(ExitCode::SUCCESS);
            }
            return follow_offset(client, device, json).await;
        }
        A::Watch { device } => return follow_offset(client, device, json).await,
        A::Cancel { device } => client.cancel_time_offset(device).await?,
        A::Reject { device } => client.reject_time_offset(device).await?,
        A::Accept { device } => {
            let record = client.accept_time_offset(device).await?;
            print(json, &DeviceRecordReport::from(&record), |r| {
                format!(
                    "accepted: {device}'s frames are re-stamped from its pose stream\n{}",
                    r.to_text()
                )
            });
            return Ok(ExitCode::SUCCESS);
        }
        A::Show { device } => {
            let record = client.get_device_record(device).await?;
            let status = record.time_offset_estimate.ok_or_else(|| {
                anyhow::anyhow!(
                    "device {device} has had no time-offset estimate since the server started"
                )
            })?;
            print(
                json,
                &TimeOffsetReport::from(&status),
                TimeOffsetReport::to_text,
            );
            return Ok(ExitCode::SUCCESS);
        }
    };
    print(
        json,
        &TimeOffsetReport::from(&status),
        TimeOffsetReport::to_text,
    );
    Ok(ExitCode::SUCCESS)
}

async fn follow_offset(client: &mut Client, device: &str, json: bool) -> anyhow::Result<ExitCode> {
    let lines = Lines::new(json);
    let last = client
        .follow_time_offset(device, |s| {
            let report = TimeOffsetReport::from(s);
            lines.show(&report, report.to_line());
        })
        .await;
    lines.end();
    let last = last?;
    if !json {
        print!("{}", TimeOffsetReport::from(&last).to_text());
    }
    match &last.phase {
        StepPhase::Failed(why) => {
            anyhow::bail!("time-offset estimate {} failed: {why}", last.estimate_id)
        }
        StepPhase::Cancelled => anyhow::bail!(
            "time-offset estimate {} was cancelled; the offset in force stays",
            last.estimate_id
        ),
        _ => Ok(ExitCode::SUCCESS),
    }
}

async fn follow_scale(
    client: &mut Client,
    device: &str,
    json: bool,
) -> Result<PrintScaleStatus, ClientError> {
    let lines = Lines::new(json);
    let last = client
        .follow_print_scale(device, |s| {
            let report = PrintScaleReport::from(s);
            lines.show(&report, report.to_line());
        })
        .await;
    lines.end();
    last
}

async fn print_scale(
    client: &mut Client,
    session_id: String,
    action: &PrintScaleAction,
    json: bool,
) -> anyhow::Result<ExitCode> {
    use PrintScaleAction as A;
    let status = match action {
        A::Start {
            device,
            body,
            frames,
            divots,
            tool,
            wait,
        } => {
            let divots = match divots.as_deref() {
                Some([a, b]) => Some([a.clone(), b.clone()]),
                _ => None,
            };
            let touching = divots.as_ref().is_some_and(|[a, _]| !a.is_empty());
            let start = StartPrintScale {
                device_id: device.clone(),
                body_id: body.clone(),
                frames: *frames,
                divots,
                tool_id: tool.clone(),
            };
            let status = client.start_print_scale(&session_id, &start).await?;
            if !*wait {
                print(json, &PrintScaleReport::from(&status), |r| {
                    let what = if touching {
                        "touch each divot with the pointer and hold it still (about a second each)"
                    } else {
                        "keep the body in view"
                    };
                    format!(
                        "{}{what}; follow: surgnav print-scale watch --device {device}\n",
                        r.to_text()
                    )
                });
                return Ok(ExitCode::SUCCESS);
            }
            follow_scale(client, device, json).await?
        }
        A::Watch { device } => follow_scale(client, device, json).await?,
        A::Cancel { device } => client.cancel_print_scale(device).await?,
        A::Accept { device } => client.accept_print_scale(device).await?,
        A::Reject { device } => client.reject_print_scale(device).await?,
        A::Show { device } => {
            let record = client.get_device_record(device).await?;
            record.print_scale.ok_or_else(|| {
                anyhow::anyhow!(
                    "device {device} has had no print-scale estimate since the server started"
                )
            })?
        }
    };
    print(
        json,
        &PrintScaleReport::from(&status),
        PrintScaleReport::to_text,
    );
    if let StepPhase::Failed(why) = &status.phase {
        anyhow::bail!("print-scale estimate {} failed: {why}", status.estimate_id);
    }
    Ok(ExitCode::SUCCESS)
}
