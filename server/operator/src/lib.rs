//! The operator's command line, `surgnav`: calls to a running server's
//! control service (`surgnav.v1.Control`, TLS with the server's own
//! certificate, operator token), and offline calibration and registration
//! from files (for labs and for checking a system against another).
//!
//! # Commands
//!
//! Server commands are nouns with verbs, one per call; offline commands
//! are verbs that take files. Every command prints text, or JSON with
//! `--json` (streams: one object per line). A refusal prints
//! `error: <CODE>: <server's message>` (e.g. `FAILED_PRECONDITION`) and
//! exits with status 1; a verification over its tolerance exits with 3.
//!
//! | command | call |
//! |---|---|
//! | `server-info` | GetServerInfo |
//! | `sessions` | ListSessions |
//! | `devices [--session S]` | ListDevices |
//! | `watch [--device D] [--rate HZ] [--count N]` | WatchTracking |
//! | `calibration start --tool T --method pivot\|spin\|calibrator\|marker-to-marker [--hole H] [--duration S] [--device D] [--wait]` | StartCalibration (+ WatchCalibration with `--wait`) |
//! | `calibration watch ID` | WatchCalibration |
//! | `calibration cancel ID` | CancelCalibration |
//! | `calibration result ID` | GetCalibrationResult |
//! | `landmark capture NAME [--tool T] [--device D] [--duration S]` | CaptureLandmark |
//! | `landmark undo [NAME]` | UndoLandmark |
//! | `registration compute` | ComputeRegistration |
//! | `registration compute --surface [--model M]` | ComputeSurfaceRegistration |
//! | `registration trace start [--tool T] [--device D] [--duration S] [--wait]` | StartSurfaceTrace (+ WatchSurfaceTrace with `--wait`) |
//! | `registration trace watch\|finish\|cancel ID` | WatchSurfaceTrace / FinishSurfaceTrace / CancelSurfaceTrace |
//! | `registration accept ID` / `reject ID` | AcceptRegistration / RejectRegistration |
//! | `registration nudge --axis x\|y\|z (--translate-mm V \| --rotate-deg V)`, `--delta M00,…,M33`, `--undo` | NudgeRegistration |
//! | `verify NAME [--tool T] [--device D] [--duration S]` | VerifyLandmark |
//! | `session show\|save\|load` | GetSession / SaveSession / LoadSession |
//! | `device D` | GetDeviceRecord |
//! | `camera-calibration start --device D [--camera N] [--duration S] [--wait]` | StartCameraCalibration (+ WatchCameraCalibration) |
//! | `camera-calibration watch\|finish\|cancel\|accept\|reject\|show --device D` | WatchCameraCalibration / FinishCameraCalibration / CancelCameraCalibration / AcceptCameraCalibration / RejectCameraCalibration / GetDeviceRecord |
//! | `time-offset start --device D [--body B] [--duration S] [--wait]` | StartTimeOffset (+ WatchTimeOffset) |
//! | `time-offset watch\|cancel\|accept\|reject\|show --device D` | WatchTimeOffset / CancelTimeOffset / AcceptTimeOffset / RejectTimeOffset / GetDeviceRecord |
//! | `print-scale start --device D [--body B] [--frames N] [--divots A B --tool T] [--wait]` | StartPrintScale (+ WatchPrintScale) |
//! | `print-scale watch\|cancel\|accept\|reject\|show --device D` | WatchPrintScale / CancelPrintScale / AcceptPrintScale / RejectPrintScale / GetDeviceRecord |
//! | `record start\|stop\|status` | StartRecording / StopRecording / GetRecordingStatus |
//! | `recording info FILE` | offline |
//! | `recording export FILE [--device D] --out DIR`, `recording import DIR [--device D] --out FILE` | offline |
//! | `calibrate pivot --poses F [--spin-poses F] [--body B] [--min-samples N] [--max-residual-mm V] [--min-rotation-deg V] [--max-condition V] [--max-rejected-fraction V] [--min-spin-samples N]` | offline (overrides print a warning naming each) |
//! | `calibrate camera --images DIR --board charuco:…\|chessboard:… [--model pinhole\|radtan4\|radtan5\|rational] [--fix-aspect-ratio] [--max-rms-px PX] [--out FILE [--force]]` | offline |
//! | `print markers --config APP.toml --out SHEET.pdf\|SHEET.svg [--paper a4\|a3\|letter] [--force]` | offline |
//! | `register --model F --patient F [--targets F] [--csv-coordinates lps\|ras]` | offline |
//! | `register --surface TRACED.csv --mesh MODEL.stl [--initial REG.json] [--model F --patient F] [--targets F]` | offline |
//!
//! Global options: `--server HOST:PORT` (default `127.0.0.1:7100`),
//! `--token-file F` (default `surgnav-state/operator.token`),
//! `--server-cert F` (default `quic-cert.der` beside the token file),
//! `--session S` (default: the server's default session), `--json`.
//!
//! # Modules
//!
//! - [`cli`]: the clap definitions.
//! - [`client`]: all gRPC plumbing (connect, token, status → error) and the only code that sees
//!   `surgnav.v1` messages: it converts them to domain values.
//! - [`report`], [`device_report`]: answers (domain values) → JSON views and text, pure and unit-tested.
//! - [`offline`], [`pose_file`], [`surface_file`]: the offline commands; [`camera_images`]:
//!   `calibrate camera` from a folder of board photos; [`print_sheet`]: `print markers`;
//!   [`recording`]: the recorder's status
//!   and the offline `recording` commands.

pub mod camera_images;
pub mod cli;
pub mod client;
pub mod device_report;
pub mod offline;
pub mod pose_file;
pub mod print_sheet;
pub mod recording;
pub mod report;
pub mod surface_file;
