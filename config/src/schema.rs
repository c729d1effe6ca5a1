//! The validated, typed model of one surgical application.
//!
//! Frames and units are in the names: `body_from_marker * point_in_marker = point_in_body`, all
//! lengths in millimetres, durations in seconds. Image-space coordinates (models, landmarks,
//! trajectories, incision lines) are **LPS** whatever convention the file was written in.
//! Every value here has passed validation: ids are in their dictionary, names are unique and
//! every reference resolves, directions are unit vectors, meshes are valid.

use std::path::PathBuf;

use nalgebra::{Isometry3, Point3, Unit, Vector3};

use crate::dictionary::CustomDictionary;
use crate::family::MarkerFamily;
use crate::mesh::{Convention, TriangleMesh};

/// The schema version this crate reads (`schema = 1`).
pub const SCHEMA_VERSION: i64 = 1;

/// One surgical application, as described by its configuration file.
#[derive(Debug, Clone)]
pub struct Application {
    /// The configuration file it was read from.
    pub source: PathBuf,
    /// Human-readable name.
    pub name: String,
    /// Optional longer description.
    pub description: Option<String>,
    /// The convention the file writes image-space coordinates in (they are stored as LPS).
    pub coordinates: Convention,
    /// Printed markers.
    pub markers: Vec<Marker>,
    /// The lab's own dictionaries the markers may be drawn from (`[[dictionaries]]`).
    pub dictionaries: Vec<CustomDictionary>,
    /// Rigid bodies carrying markers.
    pub bodies: Vec<RigidBody>,
    /// Tools: which body, and how tip and shaft are known.
    pub tools: Vec<Tool>,
    /// Preoperative models.
    pub models: Vec<Model>,
    /// Image-space landmarks, some of which register.
    pub landmarks: Vec<Landmark>,
    /// Planned trajectories.
    pub trajectories: Vec<Trajectory>,
    /// Planned incision lines.
    pub incisions: Vec<IncisionLine>,
    /// Capture durations.
    pub capture: Capture,
    /// The printed ChArUco board the headset cameras are calibrated on; `None`: the server's
    /// default board.
    pub camera_calibration_board: Option<CharucoBoard>,
    /// What a headset's wearer may do from the headset (`[wearer]`).
    pub wearer: WearerPermissions,
    /// How far a manual nudge may move the registration (`[nudge]`).
    pub nudge_limits: NudgeLimits,
    /// What OpenIGTLink peers (3D Slicer) get and may propose (`[openigtlink]`).
    pub openigtlink: OpenIgtlink,
}

/// `[openigtlink]`: which bodies and tools are published to OpenIGTLink peers, under which
/// frame names (PLUS's `AToB` transform names are made of them), and whether what a peer
/// sends back (POINT lists, a registration) is kept as a proposal for the operator. Where
/// the server listens or dials is the server's command line, not the application's.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct OpenIgtlink {
    /// Keep what peers send as proposals (never in force until the operator accepts).
    /// `false` by default: proposals are dropped with a log line.
    pub accept_proposals: bool,
    /// Let peers start and stop the server's recording (PLUS's `StartRecording`,
    /// `StopRecording`; `GetRecordingStatus`). `false` by default: an OpenIGTLink peer is not
    /// authenticated, so only a lab that trusts its network turns this on.
    pub recording_commands: bool,
    /// Ids of the bodies and tools published; `None`: all of them.
    pub publish: Option<Vec<String>>,
    /// Body id → frame name, replacing the default (`Reference` for the patient reference,
    /// the id in CamelCase otherwise).
    pub body_frames: Vec<(String, String)>,
    /// Tool id → frame name of its tip (default: the id in CamelCase + `Tip`).
    pub tip_frames: Vec<(String, String)>,
    /// Frame name of the model's image space (default `Image`).
    pub image_frame: Option<String>,
    /// Prefix of the headsets' frames (default `Hmd`: `Hmd1`, `Hmd2`...).
    pub headset_frame: Option<String>,
}

/// What the wearer may command from a headset; the operator may do everything. By default
/// only capture-type steps: the decisions on the registration stay with the operator.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WearerPermissions {
    /// Tool calibrations (start and cancel).
    pub calibrate: bool,
    /// Landmark captures and tool verifications.
    pub capture: bool,
    /// Camera calibration and time offset of the wearer's own headset.
    pub device_steps: bool,
    pub undo_landmark: bool,
    pub compute_registration: bool,
    /// Accept, reject and nudge the registration.
    pub decide_registration: bool,
}

impl Default for WearerPermissions {
    fn default() -> Self {
        Self {
            calibrate: true,
            capture: true,
            device_steps: true,
            undo_landmark: false,
            compute_registration: false,
            decide_registration: false,
        }
    }
}

/// Bounds on manual positioning: per nudge, and in all from the computed registration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NudgeLimits {
    pub step_mm: f64,
    pub step_deg: f64,
    pub total_mm: f64,
    pub total_deg: f64,
}

impl Default for NudgeLimits {
    /// A nudge corrects a registration by a few millimetres; more is a new registration.
    fn default() -> Self {
        Self {
            step_mm: 5.0,
            step_deg: 5.0,
            total_mm: 10.0,
            total_deg: 10.0,
        }
    }
}

/// A printed ChArUco board: a chessboard of `squares_x × squares_y` squares with a marker of
/// an ArUco dictionary (ids from 0) in every white square.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CharucoBoard {
    pub squares_x: u32,
    pub squares_y: u32,
    /// Square edge, mm.
    pub square_mm: f64,
    /// Marker edge, mm (smaller than the square).
    pub marker_mm: f64,
    /// The markers' dictionary (an ArUco family with at least `squares_x · squares_y / 2`
    /// markers).
    pub family: MarkerFamily,
}

impl Application {
    /// The marker with this name.
    pub fn marker(&self, name: &str) -> Option<&Marker> {
        self.markers.iter().find(|m| m.name == name)
    }

    /// The body with this name.
    pub fn body(&self, name: &str) -> Option<&RigidBody> {
        self.bodies.iter().find(|b| b.name == name)
    }

    /// The tool with this name.
    pub fn tool(&self, name: &str) -> Option<&Tool> {
        self.tools.iter().find(|t| t.name == name)
    }

    /// The tool carried by this body, if the body is a tool's.
    pub fn tool_on_body(&self, body: &str) -> Option<&Tool> {
        self.tools.iter().find(|t| t.body == body)
    }

    /// The landmark with this name.
    pub fn landmark(&self, name: &str) -> Option<&Landmark> {
        self.landmarks.iter().find(|l| l.name == name)
    }

    /// The planned trajectory with this name.
    pub fn trajectory(&self, name: &str) -> Option<&Trajectory> {
        self.trajectories.iter().find(|t| t.name == name)
    }

    /// The patient reference body (the first in file order).
    pub fn patient_reference(&self) -> Option<&RigidBody> {
        self.bodies
            .iter()
            .find(|b| matches!(b.kind, BodyKind::PatientReference))
    }

    /// The calibrator body and its holes (the first calibrator in file order).
    pub fn calibrator(&self) -> Option<(&RigidBody, &[Hole])> {
        self.bodies.iter().find_map(|b| match &b.kind {
            BodyKind::Calibrator { holes } => Some((b, holes.as_slice())),
            _ => None,
        })
    }

    /// The cylinder of the first static reference that has one.
    pub fn reference_cylinder(&self) -> Option<&Cylinder> {
        self.reference_with_cylinder().map(|(_, c)| c)
    }

    /// The first static reference with a cylinder (marker-to-marker calibration), and it.
    pub fn reference_with_cylinder(&self) -> Option<(&RigidBody, &Cylinder)> {
        self.bodies.iter().find_map(|b| match &b.kind {
            BodyKind::StaticReference {
                cylinder: Some(c), ..
            } => Some((b, c)),
            _ => None,
        })
    }

    /// The landmarks used for registration, in file order.
    pub fn registration_landmarks(&self) -> impl Iterator<Item = &Landmark> {
        self.landmarks.iter().filter(|l| l.register)
    }
}

/// A printed square marker.
#[derive(Debug, Clone, PartialEq)]
pub struct Marker {
    /// Name other entries refer to it by.
    pub name: String,
    /// Dictionary.
    pub family: MarkerFamily,
    /// Id within the dictionary (`< family.marker_count()`).
    pub id: u32,
    /// Edge length of the black square (outer border of the code), mm.
    pub edge_mm: f64,
}

/// A rigid body: one or more markers fixed to one object.
#[derive(Debug, Clone)]
pub struct RigidBody {
    /// Name.
    pub name: String,
    /// What it is, with kind-specific geometry.
    pub kind: BodyKind,
    /// What to show when none of its markers is seen.
    pub tracking: TrackingPolicy,
    /// Its markers and their poses on the body.
    pub markers: Vec<BodyMarker>,
}

/// A marker mounted on a body.
#[derive(Debug, Clone)]
pub struct BodyMarker {
    /// The marker (copied from [`Application::markers`]).
    pub marker: Marker,
    /// Maps marker coordinates (origin at the marker centre, z out of the printed face) to body
    /// coordinates.
    pub body_from_marker: Isometry3<f64>,
}

/// What a rigid body is.
#[derive(Debug, Clone)]
pub enum BodyKind {
    /// A tracked instrument.
    Tool,
    /// A pointer (stylus) used to touch landmarks.
    Pointer,
    /// A reference fixed to the patient; the model is registered to it.
    PatientReference,
    /// A calibration block with holes of known pose.
    Calibrator {
        /// Its holes.
        holes: Vec<Hole>,
    },
    /// A static reference with a divot and/or a cylinder of known pose.
    StaticReference {
        /// Pivot point: origin of the divot frame.
        body_from_divot: Option<Isometry3<f64>>,
        /// A cylinder for spin calibration.
        cylinder: Option<Cylinder>,
    },
}

impl BodyKind {
    /// The name used in configuration files.
    pub fn name(&self) -> &'static str {
        match self {
            BodyKind::Tool => "tool",
            BodyKind::Pointer => "pointer",
            BodyKind::PatientReference => "patient_reference",
            BodyKind::Calibrator { .. } => "calibrator",
            BodyKind::StaticReference { .. } => "static_reference",
        }
    }
}

/// A hole in a calibrator.
#[derive(Debug, Clone)]
pub struct Hole {
    /// Name.
    pub name: String,
    /// Hole frame: origin at the bottom of the hole (where a tool tip rests), +z along the hole
    /// axis pointing out of the hole.
    pub body_from_hole: Isometry3<f64>,
    /// Diameter, mm.
    pub diameter_mm: f64,
}

/// A cylinder on a static reference.
#[derive(Debug, Clone)]
pub struct Cylinder {
    /// Cylinder frame: origin at the bottom, +z along the axis pointing out.
    pub body_from_cylinder: Isometry3<f64>,
    /// Inner diameter, mm.
    pub diameter_mm: f64,
}

/// Extended-tracking policy: what to do with a body's pose when it is not seen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TrackingPolicy {
    /// Keep the last pose indefinitely.
    Hold,
    /// Keep the last pose for this long, then drop it.
    HoldFor {
        /// How long, s.
        duration_s: f64,
    },
    /// Drop the pose at once.
    Drop,
}

/// A tool: a body whose tip (and possibly shaft) is used.
#[derive(Debug, Clone)]
pub struct Tool {
    /// Name.
    pub name: String,
    /// The body (kind tool or pointer).
    pub body: String,
    /// How the tip is known.
    pub tip: Tip,
    /// How the shaft direction is known.
    pub shaft: Shaft,
    /// Largest tip error at a verification divot before the tool is flagged for
    /// re-calibration, mm (`None`: the server's default).
    pub verification_tolerance_mm: Option<f64>,
}

/// How a tool's tip offset is known.
#[derive(Debug, Clone, PartialEq)]
pub enum Tip {
    /// By design.
    Design {
        /// Tip position in the body frame, mm.
        tip_in_body_mm: Point3<f64>,
    },
    /// By calibration.
    Calibrate(TipCalibration),
}

/// Tip calibration method.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TipCalibration {
    /// Pivot the tip in a divot.
    Pivot {
        /// The body the divot is on (a static or patient reference), when the file names it:
        /// the pivot is then solved on the tool's pose relative to that body seen in the same
        /// frame, where the headset's own pose errors cancel. `None`: any reference seen with
        /// the tool, else the headset's world.
        reference: Option<String>,
    },
    /// Put the tip into a calibrator's holes.
    Calibrator {
        /// The calibrator body.
        calibrator: String,
    },
    /// Touch the divot of a static reference seen together with the tool.
    MarkerToMarker {
        /// The static reference body.
        reference: String,
    },
}

/// How a tool's shaft direction is known.
#[derive(Debug, Clone, PartialEq)]
pub enum Shaft {
    /// By design.
    Design {
        /// Unit vector in the body frame, from the tip towards the handle.
        direction_in_body: Unit<Vector3<f64>>,
    },
    /// By spinning the tool about its shaft.
    Spin,
    /// Not known and not needed.
    Unknown,
}

/// A preoperative model.
#[derive(Debug, Clone)]
pub struct Model {
    /// Name.
    pub name: String,
    /// The mesh file, resolved against the configuration file's directory.
    pub file: PathBuf,
    /// The convention the mesh file is written in (`mesh` is already LPS).
    pub convention: Convention,
    /// Display colour.
    pub colour: Colour,
    /// Opacity in `[0, 1]`.
    pub opacity: f64,
    /// How it is rendered.
    pub material: Material,
    /// Shown at start.
    pub visible: bool,
    /// The mesh, in image-space LPS, mm.
    pub mesh: TriangleMesh,
}

/// An sRGB colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Colour {
    /// Red.
    pub r: u8,
    /// Green.
    pub g: u8,
    /// Blue.
    pub b: u8,
}

impl Colour {
    /// Parses `#rrggbb`.
    pub fn from_hex(s: &str) -> Option<Colour> {
        let hex = s.strip_prefix('#')?;
        if hex.len() != 6 || !hex.is_ascii() {
            return None;
        }
        let channel = |i: usize| u8::from_str_radix(hex.get(i..i + 2)?, 16).ok();
        Some(Colour {
            r: channel(0)?,
            g: channel(2)?,
            b: channel(4)?,
        })
    }
}

impl std::fmt::Display for Colour {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "#{:02x}{:02x}{:02x}", self.r, self.g, self.b)
    }
}

/// Model rendering material.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Material {
    /// Lit, depth-writing.
    Opaque,
    /// Lit, blended with `opacity`.
    Transparent,
    /// Flat colour, no lighting.
    Unlit,
}

/// A point in image space.
#[derive(Debug, Clone, PartialEq)]
pub struct Landmark {
    /// Name.
    pub name: String,
    /// Position, image-space LPS, mm.
    pub position_mm: Point3<f64>,
    /// Whether it is one of the landmarks used for registration (others measure target error).
    pub register: bool,
}

/// A planned straight trajectory.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// Name.
    pub name: String,
    /// Entry point, image-space LPS, mm.
    pub entry_mm: Point3<f64>,
    /// Exit (target) point, image-space LPS, mm.
    pub exit_mm: Point3<f64>,
    /// Display colour.
    pub colour: Colour,
    /// Guide disks at these fractions of the entry→exit length (0 = entry, 1 = exit).
    pub guide_disks: Vec<f64>,
}

impl Trajectory {
    /// Entry→exit length, mm.
    pub fn length_mm(&self) -> f64 {
        (self.exit_mm - self.entry_mm).norm()
    }
}

/// A planned incision line: a polyline on the skin.
#[derive(Debug, Clone, PartialEq)]
pub struct IncisionLine {
    /// Name.
    pub name: String,
    /// At least two points, image-space LPS, mm.
    pub points_mm: Vec<Point3<f64>>,
    /// Display colour.
    pub colour: Colour,
}

impl IncisionLine {
    /// Length along the polyline, mm.
    pub fn length_mm(&self) -> f64 {
        self.points_mm
            .windows(2)
            .map(|w| (w[1] - w[0]).norm())
            .sum()
    }
}

/// How long each capture lasts, s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Capture {
    /// Pivot calibration.
    pub pivot_s: f64,
    /// Spin (shaft) calibration.
    pub spin_s: f64,
    /// Calibrator calibration, per hole.
    pub calibrator_s: f64,
    /// Marker-to-marker calibration.
    pub marker_to_marker_s: f64,
    /// Registration, per landmark.
    pub landmark_s: f64,
}

impl Default for Capture {
    fn default() -> Self {
        Capture {
            pivot_s: 20.0,
            spin_s: 10.0,
            calibrator_s: 3.0,
            marker_to_marker_s: 3.0,
            landmark_s: 2.0,
        }
    }
}
