//! The server commands: build the wire request from the arguments, make
//! the call through [`Client`], print the [`report`] view.

use std::io::{IsTerminal, Write};
use std::process::ExitCode;

use surgnav_operator::cli::{
    Axis, CalibrationAction, CameraCalibrationAction, Command, LandmarkAction, Method, NudgeArgs,
    PrintScaleAction, RegistrationAction, ServerArgs, SessionAction, TimeOffsetAction, VerifyArgs,
    WatchArgs,
};
use surgnav_operator::client::Client;
use surgnav_operator::device_report::{
    CameraCalibrationReport, DeviceRecordReport, PrintScaleReport, TimeOffsetReport,
};
use surgnav_operator::report::{
    CalibrationReport, DevicesReport, LandmarkReport, ProgressReport, RegistrationReport,
    RejectReport, ServerInfoReport, SessionReport, SessionsReport, TrackingLine, UndoReport,
    VerificationReport,
};
use surgnav_proto::v1;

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

fn seconds(duration_s: Option<f64>) -> f64 {
    // 0 on the wire asks for the application's duration.
    duration_s.unwrap_or(0.0)
}

fn method(method: Method) -> v1::CalibrationMethod {
    match method {
        Method::Pivot => v1::CalibrationMethod::Pivot,
        Method::Spin => v1::CalibrationMethod::Spin,
        Method::Calibrator => v1::CalibrationMethod::Calibrator,
        Method::MarkerToMarker => v1::CalibrationMethod::MarkerToMarker,
    }
}

/// Runs a server command (`main` runs the offline ones).
pub async fn run(command: &Command, server: &ServerArgs, json: bool) -> anyhow::Result<ExitCode> {
    let mut client = Client::connect(&server.target()).await?;
    let session_id = server.session.clone();
    match command {
        Command::Calibrate { .. } | Command::Register(_) => {
            anyhow::bail!("`calibrate` and `register` are offline commands; they call no server")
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
                &SessionsReport::from(&sessions),
                SessionsReport::to_text,
            );
        }
        Command::Devices => {
            let devices = client
                .list_devices(v1::ListDevicesRequest { session_id })
                .await?;
            print(json, &DevicesReport::from(&devices), DevicesReport::to_text);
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
            let snapshot = match action {
                SessionAction::Show => {
                    client
                        .get_session(v1::GetSessionRequest { session_id })
                        .await?
                }
                SessionAction::Save => {
                    client
                        .save_session(v1::SaveSessionRequest { session_id })
                        .await?
                }
                SessionAction::Load => {
                    client
                        .load_session(v1::LoadSessionRequest { session_id })
                        .await?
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
        .watch_tracking(v1::WatchTrackingRequest {
            session_id,
            device_id: args.device.clone().unwrap_or_default(),
            max_rate_hz: args.rate,
        })
        .await?;
    if std::io::stderr().is_terminal() {
        eprintln!("watching tracking; Ctrl-C stops");
    }
    let mut received = 0u64;
    while let Some(event) = stream
        .message()
        .await
        .map_err(surgnav_operator::client::ClientError::from)?
    {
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
    let reference = |id: &str| v1::CalibrationRef {
        session_id: session_id.clone(),
        calibration_id: id.to_owned(),
    };
    match action {
        CalibrationAction::Start {
            tool,
            method: m,
            hole,
            duration,
            device,
            wait,
        } => {
            let progress = client
                .start_calibration(v1::StartCalibration {
                    session_id: session_id.clone(),
                    tool_id: tool.clone(),
                    method: method(*m).into(),
                    duration_s: seconds(*duration),
                    calibrator_hole_id: hole.clone().unwrap_or_default(),
                    device_id: device.clone().unwrap_or_default(),
                })
                .await?;
            if *wait {
                return follow(client, reference(&progress.calibration_id), json).await;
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
        CalibrationAction::Watch { id } => return follow(client, reference(id), json).await,
        CalibrationAction::Cancel { id } => {
            let progress = client.cancel_calibration(reference(id)).await?;
            print(
                json,
                &ProgressReport::from(&progress),
                ProgressReport::to_text,
            );
        }
        CalibrationAction::Result { id } => {
            let result = client.calibration_result(reference(id)).await?;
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
    reference: v1::CalibrationRef,
    json: bool,
) -> anyhow::Result<ExitCode> {
    let id = reference.calibration_id.clone();
    let in_place = !json && std::io::stdout().is_terminal();
    let last = client
        .follow_calibration(reference, |progress| {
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
    match last.phase() {
        v1::CalibrationPhase::Done => {
            if !json {
                if let Some(result) = &last.result {
                    print!("{}", CalibrationReport::from(result).to_text());
                }
            }
            Ok(ExitCode::SUCCESS)
        }
        v1::CalibrationPhase::Failed => anyhow::bail!(
            "calibration {id} failed: {}; the calibration in force (if any) stays",
            last.failure
        ),
        v1::CalibrationPhase::Cancelled => {
            anyhow::bail!("calibration {id} was cancelled; the calibration in force (if any) stays")
        }
        phase => anyhow::bail!("calibration {id} ended in phase {phase:?}"),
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
                .capture_landmark(v1::CaptureLandmark {
                    session_id,
                    landmark_id: name.clone(),
                    tool_id: tool.clone().unwrap_or_default(),
                    device_id: device.clone().unwrap_or_default(),
                    duration_s: seconds(*duration),
                })
                .await?;
            print(
                json,
                &LandmarkReport::from(&capture),
                LandmarkReport::to_text,
            );
        }
        LandmarkAction::Undo { name } => {
            client
                .undo_landmark(v1::UndoLandmark {
                    session_id,
                    landmark_id: name.clone().unwrap_or_default(),
                })
                .await?;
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
    let reference = |id: &str| v1::RegistrationRef {
        session_id: session_id.clone(),
        registration_id: id.to_owned(),
    };
    let result = match action {
        RegistrationAction::Compute => {
            client
                .compute_registration(v1::ComputeRegistration {
                    session_id: session_id.clone(),
                })
                .await?
        }
        RegistrationAction::Accept { id } => client.accept_registration(reference(id)).await?,
        RegistrationAction::Reject { id } => {
            client.reject_registration(reference(id)).await?;
            let report = RejectReport {
                registration_id: id.clone(),
                rejected: true,
            };
            print(json, &report, RejectReport::to_text);
            return Ok(());
        }
        RegistrationAction::Nudge(args) => {
            client
                .nudge_registration(v1::NudgeRegistration {
                    session_id: session_id.clone(),
                    adjustment: Some(adjustment(args)?),
                })
                .await?
        }
    };
    print(
        json,
        &RegistrationReport::from(&result),
        RegistrationReport::to_text,
    );
    Ok(())
}

/// The wire adjustment of `surgnav registration nudge`; the server checks
/// the amounts and the matrix.
fn adjustment(args: &NudgeArgs) -> anyhow::Result<v1::nudge_registration::Adjustment> {
    use v1::nudge_registration::Adjustment;
    use v1::single_axis::Amount;
    if args.undo {
        return Ok(Adjustment::Undo(true));
    }
    if let Some(delta) = &args.delta {
        if delta.len() != 16 {
            anyhow::bail!(
                "--delta: a row-major 4x4 matrix is 16 comma-separated numbers, got {}",
                delta.len()
            );
        }
        return Ok(Adjustment::DeltaImageFromImage(v1::RigidTransform {
            row_major: delta.clone(),
        }));
    }
    let axis = match args.axis {
        Some(Axis::X) => v1::NudgeAxis::X,
        Some(Axis::Y) => v1::NudgeAxis::Y,
        Some(Axis::Z) => v1::NudgeAxis::Z,
        None => anyhow::bail!("--axis: name the axis of the adjustment (x, y or z)"),
    };
    let amount = match (args.translate_mm, args.rotate_deg) {
        (Some(mm), None) => Amount::TranslateMm(mm),
        (None, Some(deg)) => Amount::RotateDeg(deg),
        _ => anyhow::bail!("give exactly one of --translate-mm and --rotate-deg"),
    };
    Ok(Adjustment::SingleAxis(v1::SingleAxis {
        axis: axis.into(),
        amount: Some(amount),
    }))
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
        .verify_landmark(v1::VerifyLandmark {
            session_id,
            landmark_id: args.name.clone(),
            tool_id: args.tool.clone().unwrap_or_default(),
            device_id: args.device.clone().unwrap_or_default(),
            duration_s: seconds(args.duration),
        })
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
                .start_camera_calibration(v1::StartCameraCalibration {
                    device_id: device.clone(),
                    camera_id: *camera,
                    duration_s: seconds(*duration),
                })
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
    match last.phase() {
        v1::DeviceStepPhase::Failed => anyhow::bail!(
            "camera calibration {} failed: {}",
            last.calibration_id,
            last.failure
        ),
        v1::DeviceStepPhase::Cancelled => anyhow::bail!(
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
                .start_time_offset(v1::StartTimeOffset {
                    device_id: device.clone(),
                    body_id: body.clone().unwrap_or_default(),
                    duration_s: seconds(*duration),
                })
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
    match last.phase() {
        v1::DeviceStepPhase::Failed => anyhow::bail!(
            "time-offset estimate {} failed: {}",
            last.estimate_id,
            last.failure
        ),
        v1::DeviceStepPhase::Cancelled => anyhow::bail!(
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
) -> anyhow::Result<v1::PrintScaleStatus> {
    let lines = Lines::new(json);
    let last = client
        .follow_print_scale(device, |s| {
            let report = PrintScaleReport::from(s);
            lines.show(&report, report.to_line());
        })
        .await;
    lines.end();
    Ok(last?)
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
            let (divot_a, divot_b) = match divots.as_deref() {
                Some([a, b]) => (a.clone(), b.clone()),
                _ => (String::new(), String::new()),
            };
            let touching = !divot_a.is_empty();
            let status = client
                .start_print_scale(v1::StartPrintScale {
                    session_id,
                    device_id: device.clone(),
                    body_id: body.clone().unwrap_or_default(),
                    frames: frames.unwrap_or(0),
                    divot_a,
                    divot_b,
                    tool_id: tool.clone().unwrap_or_default(),
                })
                .await?;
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
    if status.phase() == v1::DeviceStepPhase::Failed {
        anyhow::bail!(
            "print-scale estimate {} failed: {}",
            status.estimate_id,
            status.failure
        );
    }
    Ok(ExitCode::SUCCESS)
}
