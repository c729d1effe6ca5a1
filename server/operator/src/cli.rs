//! The command line's shape (clap). Offline commands are verbs that take
//! files (`calibrate`, `register`); server commands are nouns with verbs
//! (`calibration start`, `registration compute`), one per call of the
//! control service. The connection options and `--session` are global, so
//! they may come before or after the command.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand, ValueEnum};

use crate::client::ServerTarget;

#[derive(Debug, Parser)]
#[command(
    name = "surgnav",
    version,
    about = "surgnav operator command line",
    long_about = "surgnav operator command line.\n\nServer commands call a running \
                  surgnav-server's control service over TLS with the operator token; \
                  `calibrate` and `register` work offline on files."
)]
pub struct Cli {
    /// Print results as JSON instead of text (streams: one JSON object per line).
    #[arg(long, global = true)]
    pub json: bool,
    #[command(flatten)]
    pub server: ServerArgs,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Clone, Args)]
pub struct ServerArgs {
    /// Address of the server's control service.
    #[arg(
        long,
        global = true,
        default_value = "127.0.0.1:7100",
        help_heading = "Server"
    )]
    pub server: String,
    /// File holding the operator token (the server creates it in its state directory).
    #[arg(
        long,
        global = true,
        default_value = "surgnav-state/operator.token",
        help_heading = "Server"
    )]
    pub token_file: PathBuf,
    /// The server's certificate (DER or PEM), the only one trusted; by
    /// default `quic-cert.der` beside the token file (the server's state
    /// directory).
    #[arg(long, global = true, help_heading = "Server")]
    pub server_cert: Option<PathBuf>,
    /// The session to act on; by default the server's default session.
    #[arg(
        long,
        global = true,
        default_value = "",
        hide_default_value = true,
        help_heading = "Server"
    )]
    pub session: String,
}

impl ServerArgs {
    pub fn target(&self) -> ServerTarget {
        ServerTarget {
            address: self.server.clone(),
            token_file: self.token_file.clone(),
            server_cert: self.server_cert.clone(),
        }
    }
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// [offline] Tool calibration from a pose file.
    Calibrate {
        #[command(subcommand)]
        method: CalibrateMethod,
    },
    /// [offline] Printable sheets: the application's markers at their true size, its ChArUco
    /// board, a scale bar to check the print.
    Print {
        #[command(subcommand)]
        what: PrintWhat,
    },
    /// [offline] Paired-point registration from two point files (matched by name), or surface
    /// registration of traced points to a mesh (`--surface`).
    Register(RegisterArgs),
    /// Who the server is: version, protocol, application, certificate.
    ServerInfo,
    /// The server's sessions and their headsets.
    Sessions,
    /// Headsets: connection, frame counters, round trip, server latency (of `--session`, or all).
    Devices,
    /// Live tracking, one line per update: bodies, tool tips, latency.
    Watch(WatchArgs),
    /// Tool calibrations run by the server on live tracking.
    Calibration {
        #[command(subcommand)]
        action: CalibrationAction,
    },
    /// Landmark captures with the pointer, for registration.
    Landmark {
        #[command(subcommand)]
        action: LandmarkAction,
    },
    /// Paired-point registration of the captured landmarks.
    Registration {
        #[command(subcommand)]
        action: RegistrationAction,
    },
    /// Verify a tool by touching a landmark: error against the tolerance
    /// (exit status 3 when FLAGGED).
    Verify(VerifyArgs),
    /// The session's calibrations, landmarks, registration and verifications.
    Session {
        #[command(subcommand)]
        action: SessionAction,
    },
    /// The session's audit trail: every change, who made it and when, oldest first.
    Audit,
    /// What planning peers (3D Slicer over OpenIGTLink) proposed: POINT lists and
    /// registrations, never in force until decided here (each decision is audited).
    Proposals {
        #[command(subcommand)]
        action: ProposalAction,
    },
    /// What the server keeps for a headset across sessions and restarts: sessions joined,
    /// accepted camera intrinsics and time offset, its latest device steps.
    Device {
        /// The headset's device id.
        device: String,
    },
    /// A headset's own camera calibration from a printed ChArUco board (kept per device).
    CameraCalibration {
        #[command(subcommand)]
        action: CameraCalibrationAction,
    },
    /// A headset's frame-to-pose time offset, from a static body in view while the wearer
    /// moves the head (kept per device).
    TimeOffset {
        #[command(subcommand)]
        action: TimeOffsetAction,
    },
    /// Marker print scale from a multi-marker body's own geometry, seen by a headset (kept per
    /// marker in the session; every headset's tracker uses the corrected edges).
    PrintScale {
        #[command(subcommand)]
        action: PrintScaleAction,
    },
    /// The server's recorder (MCAP, viewable in Foxglove): every headset's frames, poses and
    /// updates and the sessions' records, one file per recording in the server's folder.
    Record {
        #[command(subcommand)]
        action: RecordAction,
    },
    /// [offline] MCAP recordings: what one holds, and conversion to and from frame-sequence
    /// folders.
    Recording {
        #[command(subcommand)]
        action: RecordingAction,
    },
}

#[derive(Debug, Clone, Subcommand)]
pub enum RecordAction {
    /// Start a new recording (refused while one runs).
    Start,
    /// Stop it and finish its file (indexes and summary).
    Stop,
    /// Whether it records, where, how much, what it dropped, and why the last one stopped.
    Status,
}

#[derive(Debug, Clone, Subcommand)]
pub enum RecordingAction {
    /// Channels (topic, schema, messages), metadata, attachments, time span; how the file
    /// ends (a recording cut by a crash reads up to its last complete chunk).
    Info { file: PathBuf },
    /// One headset's frames as a new frame-sequence folder (image files exactly as recorded).
    Export {
        file: PathBuf,
        /// The headset (needed when the recording holds several).
        #[arg(long)]
        device: Option<String>,
        /// The folder to write (must not exist).
        #[arg(long)]
        out: PathBuf,
    },
    /// A frame-sequence folder as a recording of one headset.
    Import {
        folder: PathBuf,
        /// The headset's name in the recording.
        #[arg(long, default_value = "replay")]
        device: String,
        /// The MCAP file to write (must not exist).
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Debug, Subcommand)]
pub enum PrintScaleAction {
    /// Start measuring the body's markers one by one in the headset's frames, or (with
    /// `--divots A B --tool T`) the pointer touching two divots of known spacing on the body.
    Start {
        #[arg(long)]
        device: String,
        /// A body with two markers or more (default: the application's first); with
        /// `--divots`, the body the divots are on (a calibrator, a static reference).
        #[arg(long)]
        body: Option<String>,
        /// Frames to measure (default 30); with `--divots`, still samples per divot (30).
        #[arg(long)]
        frames: Option<u32>,
        /// Two divots of the body (a calibrator's holes, a static reference's `divot`), touched
        /// in turn with the pointer and held still: the scale of the pointer's and the body's
        /// markers from their known spacing.
        #[arg(long, num_args = 2, value_names = ["A", "B"], requires = "tool")]
        divots: Option<Vec<String>>,
        /// The pointer tool touching the divots (its tip calibrated in the session).
        #[arg(long, requires = "divots")]
        tool: Option<String>,
        /// Follow it until it has a result or fails.
        #[arg(long)]
        wait: bool,
    },
    /// Follow it to its result or refusal.
    Watch {
        #[arg(long)]
        device: String,
    },
    /// Stop; the print scale in force stays.
    Cancel {
        #[arg(long)]
        device: String,
    },
    /// Put the pending scale in force for the body's markers (session record).
    Accept {
        #[arg(long)]
        device: String,
    },
    /// Discard the pending scale.
    Reject {
        #[arg(long)]
        device: String,
    },
    /// The latest estimate's status.
    Show {
        #[arg(long)]
        device: String,
    },
}

#[derive(Debug, Subcommand)]
pub enum CameraCalibrationAction {
    /// Start collecting board views from the headset's frames; prints the first status.
    Start {
        /// The headset.
        #[arg(long)]
        device: String,
        /// Its camera (default: its only camera).
        #[arg(long)]
        camera: Option<u32>,
        /// Longest collection, seconds (default: the server's, 120 s).
        #[arg(long)]
        duration: Option<f64>,
        /// Follow it until it has a result or fails.
        #[arg(long)]
        wait: bool,
    },
    /// Follow it: views, coverage, missing tilts, refusals; then the result.
    Watch {
        #[arg(long)]
        device: String,
    },
    /// Calibrate now with the views so far.
    Finish {
        #[arg(long)]
        device: String,
    },
    /// Stop collecting; the intrinsics in force stay.
    Cancel {
        #[arg(long)]
        device: String,
    },
    /// Put the pending intrinsics in force for the headset (kept in its device record).
    Accept {
        #[arg(long)]
        device: String,
    },
    /// Discard the pending intrinsics; those in force stay.
    Reject {
        #[arg(long)]
        device: String,
    },
    /// The latest camera calibration's status.
    Show {
        #[arg(long)]
        device: String,
    },
}

#[derive(Debug, Subcommand)]
pub enum TimeOffsetAction {
    /// Start collecting the static body's poses from the headset's frames.
    Start {
        #[arg(long)]
        device: String,
        /// The static body (default: the application's static reference, else its
        /// patient reference).
        #[arg(long)]
        body: Option<String>,
        /// Span of headset time to collect, seconds (default 6 s).
        #[arg(long)]
        duration: Option<f64>,
        /// Follow it until it has a result or fails.
        #[arg(long)]
        wait: bool,
    },
    /// Follow it to its result or refusal.
    Watch {
        #[arg(long)]
        device: String,
    },
    /// Stop collecting; the offset in force stays.
    Cancel {
        #[arg(long)]
        device: String,
    },
    /// Put the pending offset in force: the headset's frames are re-stamped from its pose
    /// stream (kept in its device record).
    Accept {
        #[arg(long)]
        device: String,
    },
    /// Discard the pending offset; the one in force stays.
    Reject {
        #[arg(long)]
        device: String,
    },
    /// The latest estimate's status.
    Show {
        #[arg(long)]
        device: String,
    },
}

#[derive(Debug, Subcommand)]
pub enum CalibrateMethod {
    /// Pivot calibration (tip offset), optionally followed by spin calibration (shaft axis).
    Pivot {
        /// Poses of the tool pivoting about its tip (.csv/.txt 16 numbers a line, or .jsonl).
        #[arg(long)]
        poses: PathBuf,
        /// Poses of the tool spinning about its shaft with the tip in the pivot.
        #[arg(long)]
        spin_poses: Option<PathBuf>,
        /// For .jsonl objects that name a body: use only this body's lines.
        #[arg(long)]
        body: Option<String>,
        /// Overrides of the live step's gates, for lab data (the estimate is printed with a
        /// warning naming each override).
        #[command(flatten)]
        overrides: PivotOverrides,
    },
    /// Camera intrinsics from a folder of photos of a chessboard or ChArUco board, with
    /// per-view errors and poses, refused images and coverage; writes the calibration file
    /// `surgnav-hmd --intrinsics FILE` reads.
    Camera(CalibrateCameraArgs),
}

#[derive(Debug, Subcommand)]
pub enum PrintWhat {
    /// Every configured marker at its true size with its name and id, the ChArUco board (own
    /// page), a 100 mm scale bar on every page.
    Markers {
        /// The application file.
        #[arg(long)]
        config: PathBuf,
        /// `SHEET.pdf` (one page each) or `SHEET.svg` (one file per page: SHEET.svg,
        /// SHEET-2.svg, …).
        #[arg(long)]
        out: PathBuf,
        #[arg(long, value_enum, default_value = "a4")]
        paper: PaperArg,
        /// Replace existing files.
        #[arg(long)]
        force: bool,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PaperArg {
    A4,
    A3,
    Letter,
}

/// The lens model `calibrate camera` fits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LensModelArg {
    /// No distortion (an already rectified stream).
    Pinhole,
    /// k1 k2 p1 p2 (k3 fixed at 0): few views or a narrow lens.
    Radtan4,
    /// k1 k2 p1 p2 k3: OpenCV's default.
    Radtan5,
    /// k1 k2 p1 p2 k3 k4 k5 k6: wide lenses, many views.
    Rational,
}

#[derive(Debug, Args)]
pub struct CalibrateCameraArgs {
    /// Folder of photos of the board (jpg, png, bmp, tif, pgm, ppm, webp; every one is offered,
    /// in name order).
    #[arg(long)]
    pub images: PathBuf,
    /// The board: `charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT` (squares; DICT as
    /// DICT_6X6_250 or aruco_6x6_250) or `chessboard:COLSxROWS:SQUARE_MM` (inner corners).
    #[arg(long)]
    pub board: String,
    #[arg(long, value_enum, default_value = "radtan5")]
    pub model: LensModelArg,
    /// Square pixels: fit one focal length (fx = fy).
    #[arg(long)]
    pub fix_aspect_ratio: bool,
    /// Refuse a calibration whose reprojection RMS exceeds this, px.
    #[arg(long, default_value_t = 0.6)]
    pub max_rms_px: f64,
    /// Where to write the calibration file for `surgnav-hmd --intrinsics` (nothing is written
    /// without it, or for a refused calibration).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Replace an existing --out file.
    #[arg(long)]
    pub force: bool,
}

/// Offline overrides of the pivot and spin gates the live steps keep.
#[derive(Debug, Clone, Copy, Default, Args)]
pub struct PivotOverrides {
    /// Fewest pivot samples (live gate 20; at least 4).
    #[arg(long)]
    pub min_samples: Option<usize>,
    /// Largest RMS residual of the pivot fit, mm (live gate 1.0).
    #[arg(long, allow_negative_numbers = true)]
    pub max_residual_mm: Option<f64>,
    /// Smallest rotation range, degrees (live gate 30).
    #[arg(long, allow_negative_numbers = true)]
    pub min_rotation_deg: Option<f64>,
    /// Largest condition number (live gate 100).
    #[arg(long, allow_negative_numbers = true)]
    pub max_condition: Option<f64>,
    /// Largest fraction of samples rejected as outliers (live gate 0.25).
    #[arg(long, allow_negative_numbers = true)]
    pub max_rejected_fraction: Option<f64>,
    /// Fewest spin samples (live gate 10; at least 3).
    #[arg(long)]
    pub min_spin_samples: Option<usize>,
}

#[derive(Debug, Args)]
pub struct RegisterArgs {
    /// Model landmarks in image space (.mrk.json, .fcsv, or .csv `name,x_mm,y_mm,z_mm`).
    /// With `--surface`: the paired-point start, or, with `--initial`, landmarks held out.
    #[arg(long, required_unless_present = "surface", requires = "patient")]
    pub model: Option<PathBuf>,
    /// The same landmarks as touched on the patient (same formats).
    #[arg(long, required_unless_present = "surface", requires = "model")]
    pub patient: Option<PathBuf>,
    /// Targets in image space for predicted TRE (same formats).
    #[arg(long)]
    pub targets: Option<PathBuf>,
    /// Convention of coordinates in plain .csv point files and in the mesh.
    #[arg(long, value_enum, default_value = "lps")]
    pub csv_coordinates: CsvConvention,
    /// Points traced on the patient's skin (reference frame, mm): .csv, `x,y,z` a line.
    #[arg(long, requires = "mesh")]
    pub surface: Option<PathBuf>,
    /// The model's skin surface in image space (.stl, .obj, .ply).
    #[arg(long, requires = "surface")]
    pub mesh: Option<PathBuf>,
    /// The start: a JSON file with `reference_from_image` (16 numbers, row-major), such as
    /// `surgnav register --json` writes. Without it, the paired-point registration of
    /// `--model`/`--patient` (three coarse landmarks are enough).
    #[arg(long, requires = "surface")]
    pub initial: Option<PathBuf>,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum CsvConvention {
    Lps,
    Ras,
}

#[derive(Debug, Args)]
pub struct WatchArgs {
    /// Only this headset's updates.
    #[arg(long)]
    pub device: Option<String>,
    /// At most this many updates per second per headset (0: every one).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub rate: f64,
    /// Stop after this many updates (default: until the server ends the stream or Ctrl-C).
    #[arg(long)]
    pub count: Option<u64>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Method {
    Pivot,
    Spin,
    Calibrator,
    MarkerToMarker,
}

#[derive(Debug, Subcommand)]
pub enum CalibrationAction {
    /// Start a calibration; prints its id and first status.
    Start {
        /// The tool to calibrate.
        #[arg(long)]
        tool: String,
        #[arg(long, value_enum)]
        method: Method,
        /// For `--method calibrator`: the calibrator hole the tip is in.
        #[arg(long)]
        hole: Option<String>,
        /// Capture window in seconds (default: the application's).
        #[arg(long)]
        duration: Option<f64>,
        /// Capture only from this headset (default: the first that sees the tool).
        #[arg(long)]
        device: Option<String>,
        /// Follow the calibration to its end and print the result or the failure.
        #[arg(long)]
        wait: bool,
        /// Hold the result pending until `surgnav calibration accept|reject ID` (otherwise it
        /// goes in force as soon as it passed its checks).
        #[arg(long)]
        review: bool,
    },
    /// Follow a calibration to its end.
    Watch { id: String },
    /// Cancel a calibration in progress or pending; what was in force stays.
    Cancel { id: String },
    /// Put a pending calibration (started with --review) in force.
    Accept { id: String },
    /// Reject a pending calibration: it never goes in force.
    Reject { id: String },
    /// The result of a finished calibration.
    Result { id: String },
}

#[derive(Debug, Subcommand)]
pub enum LandmarkAction {
    /// Capture a landmark with the pointer tip (waits for the still window).
    Capture {
        /// The landmark's name in the application.
        name: String,
        /// The pointer tool (default: the application's pointer).
        #[arg(long)]
        tool: Option<String>,
        /// Capture only from this headset.
        #[arg(long)]
        device: Option<String>,
        /// Still window in seconds (default: the application's).
        #[arg(long)]
        duration: Option<f64>,
    },
    /// Undo a capture (default: the most recent).
    Undo { name: Option<String> },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Axis {
    X,
    Y,
    Z,
}

#[derive(Debug, Subcommand)]
pub enum ProposalAction {
    /// Every proposal of the session, oldest first, with its decision.
    List,
    /// Accept a pending proposal.
    Accept { id: String },
    /// Reject a pending proposal.
    Reject { id: String },
}

#[derive(Debug, Subcommand)]
pub enum RegistrationAction {
    /// Register the captured landmarks: FRE, residuals, leave-one-out, predicted TRE; with
    /// `--surface`, match the kept skin trace to the model instead (from the pending or
    /// in-force registration, or the captured landmarks). The result is pending until accepted.
    Compute {
        /// Match the skin trace (`registration trace start`) to the model's surface.
        #[arg(long)]
        surface: bool,
        /// With `--surface`: the model to match (default: the application's first, the skin).
        #[arg(long, requires = "surface")]
        model: Option<String>,
    },
    /// Trace the skin with the pointer for surface registration.
    Trace {
        #[command(subcommand)]
        action: TraceAction,
    },
    /// Put a computed registration in force.
    Accept { id: String },
    /// Discard a computed registration; what is in force stays.
    Reject { id: String },
    /// Adjust the registration in force by hand (image space), or undo the last adjustment.
    Nudge(NudgeArgs),
}

#[derive(Debug, Subcommand)]
pub enum TraceAction {
    /// Start tracing: glide the tip over the skin; prints the trace id (with `--wait`, follows
    /// it until it ends).
    Start {
        /// The tool (default: the application's pointer).
        #[arg(long)]
        tool: Option<String>,
        /// Trace only from this headset.
        #[arg(long)]
        device: Option<String>,
        /// End after this many seconds (default 60).
        #[arg(long)]
        duration: Option<f64>,
        #[arg(long)]
        wait: bool,
    },
    /// Follow a trace until it ends.
    Watch { id: String },
    /// End a trace now and keep its points.
    Finish { id: String },
    /// Drop a trace; nothing of it is kept.
    Cancel { id: String },
}

#[derive(Debug, Args)]
#[command(group(
    clap::ArgGroup::new("adjustment")
        .required(true)
        .args(["translate_mm", "rotate_deg", "undo", "delta"])
))]
pub struct NudgeArgs {
    /// The image axis of a single-axis adjustment.
    #[arg(long, value_enum, required_unless_present_any = ["undo", "delta"], conflicts_with_all = ["undo", "delta"])]
    pub axis: Option<Axis>,
    /// Translate along `--axis` by this many mm (|v| <= 50).
    #[arg(long, allow_negative_numbers = true)]
    pub translate_mm: Option<f64>,
    /// Rotate about `--axis` by this many degrees (|v| <= 45).
    #[arg(long, allow_negative_numbers = true)]
    pub rotate_deg: Option<f64>,
    /// A full 6-DoF delta, 16 comma-separated numbers (row-major 4x4, mm),
    /// applied as reference_from_image * delta.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, num_args = 1)]
    pub delta: Option<Vec<f64>>,
    /// Undo the last nudge.
    #[arg(long)]
    pub undo: bool,
}

#[derive(Debug, Args)]
pub struct VerifyArgs {
    /// The landmark touched.
    pub name: String,
    /// The tool touching it (default: the application's pointer).
    #[arg(long)]
    pub tool: Option<String>,
    /// Capture only from this headset.
    #[arg(long)]
    pub device: Option<String>,
    /// Still window in seconds (default: the application's).
    #[arg(long)]
    pub duration: Option<f64>,
}

#[derive(Debug, Clone, Subcommand)]
pub enum SessionAction {
    /// What the session holds, and where its file is.
    Show,
    /// Write the session file now.
    Save,
    /// Replace the session's state with its file (refused if missing or unreadable); it comes
    /// back restored, not in force, until resumed.
    Load,
    /// Start a new case: the session's state is archived beside its file and it starts empty.
    StartCase {
        /// The case id (as the hospital names the case).
        #[arg(long = "case")]
        case_id: String,
    },
    /// Put a session restored from its file back in force for its case (refused for another
    /// case, a changed application, or an expired registration).
    Resume {
        #[arg(long = "case")]
        case_id: String,
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(args: &[&str]) -> Result<Cli, clap::Error> {
        Cli::try_parse_from(std::iter::once("surgnav").chain(args.iter().copied()))
    }

    #[test]
    fn the_command_line_is_consistent() {
        use clap::CommandFactory;
        Cli::command().debug_assert();
    }

    #[test]
    fn server_options_may_follow_the_command() {
        let cli = parse(&[
            "session",
            "show",
            "--server",
            "10.0.0.2:7100",
            "--session",
            "or-2",
        ])
        .unwrap();
        assert_eq!(cli.server.server, "10.0.0.2:7100");
        assert_eq!(cli.server.session, "or-2");
    }

    #[test]
    fn a_nudge_takes_exactly_one_adjustment() {
        let cli = parse(&[
            "registration",
            "nudge",
            "--axis",
            "x",
            "--translate-mm",
            "-1.5",
        ])
        .unwrap();
        let Command::Registration {
            action: RegistrationAction::Nudge(nudge),
        } = cli.command
        else {
            panic!("not a nudge");
        };
        assert_eq!(nudge.axis, Some(Axis::X));
        assert_eq!(nudge.translate_mm, Some(-1.5));
        assert!(parse(&["registration", "nudge", "--undo"]).is_ok());
        for refused in [
            &["registration", "nudge"][..],
            &["registration", "nudge", "--translate-mm", "1"],
            &[
                "registration",
                "nudge",
                "--axis",
                "x",
                "--translate-mm",
                "1",
                "--rotate-deg",
                "2",
            ],
            &["registration", "nudge", "--axis", "x", "--undo"],
        ] {
            assert!(parse(refused).is_err(), "{refused:?} was accepted");
        }
    }

    #[test]
    fn a_delta_is_a_comma_separated_matrix() {
        let cli = parse(&[
            "registration",
            "nudge",
            "--delta",
            "1,0,0,-2.5,0,1,0,0,0,0,1,0,0,0,0,1",
        ])
        .unwrap();
        let Command::Registration {
            action: RegistrationAction::Nudge(nudge),
        } = cli.command
        else {
            panic!("not a nudge");
        };
        let delta = nudge.delta.unwrap();
        assert_eq!(delta.len(), 16);
        assert_eq!(delta[3], -2.5);
    }

    #[test]
    fn methods_are_spelled_as_documented() {
        let cli = parse(&[
            "calibration",
            "start",
            "--tool",
            "catheter",
            "--method",
            "marker-to-marker",
        ])
        .unwrap();
        assert!(matches!(
            cli.command,
            Command::Calibration {
                action: CalibrationAction::Start {
                    method: Method::MarkerToMarker,
                    ..
                }
            }
        ));
    }
}
