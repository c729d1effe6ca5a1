//! The applications and simulated scenes of the experiments: which bodies, markers and tools,
//! where they are, how they move, and at which instants frames are rendered.
//!
//! Calibration cells build their application by hand (a pointer with a tip known to the
//! simulator, a calibrator, a static reference); the registration, catheter and rib
//! experiments start from `config/examples/*.toml` and keep only the bodies they need.

use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Point3, Translation3, Unit, UnitQuaternion, Vector3};
use surgnav_config::{
    Application, BodyKind, BodyMarker, Capture, Convention, Cylinder, Hole, Marker, MarkerFamily,
    RigidBody, Shaft, Tip, Tool, TrackingPolicy,
};
use surgnav_core::camera::Intrinsics;
use surgnav_sim::camera::CameraPreset;
use surgnav_sim::motion::{Motion, Segment, SegmentKind};
use surgnav_sim::{ScenarioKind, ScenarioSettings, Scene, Simulator};

use crate::params::EvalParams;

/// Simulator frame rate used to place frames at arbitrary instants: frame `k` is at `k` ms.
pub const SIM_FPS: f64 = 1000.0;

/// The pointer's tip in its body frame, mm: 130 mm below the marker centre, on the shaft.
pub const POINTER_TIP_IN_BODY_MM: [f64; 3] = [0.0, -130.0, 0.0];
/// Shaft lean towards the camera of a hand-held tool, degrees (as the simulator's scenarios).
pub const SHAFT_LEAN_DEG: f64 = 35.0;

/// Marker dictionaries compared.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Family {
    /// `aruco_4x4_50`.
    Aruco,
    /// `apriltag_36h11`.
    AprilTag,
    /// `aruco_5x5_100` (the rib-fracture example's dictionary).
    Aruco5x5,
}

impl Family {
    pub fn marker_family(self) -> MarkerFamily {
        match self {
            Family::Aruco => MarkerFamily::Aruco { bits: 4, count: 50 },
            Family::AprilTag => MarkerFamily::AprilTag36h11,
            Family::Aruco5x5 => MarkerFamily::Aruco {
                bits: 5,
                count: 100,
            },
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Family::Aruco => "ArUco",
            Family::AprilTag => "AprilTag",
            Family::Aruco5x5 => "ArUco 5x5",
        }
    }
}

/// Headset cameras compared.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Headset {
    Hl2,
    Ml2,
}

impl Headset {
    pub fn name(self) -> &'static str {
        match self {
            Headset::Hl2 => "HL2",
            Headset::Ml2 => "ML2",
        }
    }
    pub fn preset(self, params: &EvalParams) -> CameraPreset {
        match self {
            Headset::Hl2 => params.hl2_camera,
            Headset::Ml2 => params.ml2_camera,
        }
    }
    /// The preset's distortion-free intrinsics at `params.image_scale` of its resolution.
    pub fn intrinsics(self, params: &EvalParams) -> Result<Intrinsics, crate::EvalError> {
        let preset = self.preset(params);
        let (w, h) = preset.size_px();
        let scale = |v: u32| ((f64::from(v) * params.image_scale).round() as u32).max(16);
        Intrinsics::from_horizontal_fov(scale(w), scale(h), preset.horizontal_fov_deg())
            .map_err(|e| crate::EvalError::Setup(format!("camera intrinsics: {e}")))
    }
}

/// Tool-tip calibration methods.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    Pivot,
    Calibrator,
    MarkerToMarker,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Pivot => "pivot",
            Method::Calibrator => "calibrator",
            Method::MarkerToMarker => "marker-to-marker",
        }
    }
}

fn marker(name: &str, family: MarkerFamily, id: u32, edge_mm: f64) -> Marker {
    Marker {
        name: name.into(),
        family,
        id,
        edge_mm,
    }
}

fn body(name: &str, kind: BodyKind, markers: Vec<(Marker, Isometry3<f64>)>) -> RigidBody {
    RigidBody {
        name: name.into(),
        kind,
        tracking: TrackingPolicy::Drop,
        markers: markers
            .into_iter()
            .map(|(marker, body_from_marker)| BodyMarker {
                marker,
                body_from_marker,
            })
            .collect(),
    }
}

fn application(name: &str, bodies: Vec<RigidBody>, tools: Vec<Tool>) -> Application {
    let mut markers: Vec<Marker> = Vec::new();
    for b in &bodies {
        for m in &b.markers {
            markers.push(m.marker.clone());
        }
    }
    Application {
        source: PathBuf::from(format!("<surgnav-eval {name}>")),
        name: name.into(),
        description: None,
        coordinates: Convention::Lps,
        markers,
        dictionaries: Vec::new(),
        bodies,
        tools,
        models: Vec::new(),
        landmarks: Vec::new(),
        trajectories: Vec::new(),
        incisions: Vec::new(),
        capture: Capture::default(),
        camera_calibration_board: None,
        wearer: surgnav_config::WearerPermissions::default(),
        nudge_limits: surgnav_config::NudgeLimits::default(),
        openigtlink: surgnav_config::OpenIgtlink::default(),
    }
}

/// The pointer body: one marker of `edge_mm`, or (`multi`) three, the centre one and two
/// beside it turned 20° inwards, like the multi-marker bodies the tracker is built for.
pub fn pointer_body(family: Family, id: u32, edge_mm: f64, multi: bool) -> RigidBody {
    let f = family.marker_family();
    let mut markers = vec![(marker("pointer", f, id, edge_mm), Isometry3::identity())];
    if multi {
        let offset = edge_mm * 1.6;
        for (k, side) in [(1u32, 1.0), (2, -1.0)] {
            markers.push((
                marker(&format!("pointer_{k}"), f, id + 10 + k, edge_mm),
                Isometry3::from_parts(
                    Translation3::new(side * offset, 0.0, -0.2 * edge_mm),
                    UnitQuaternion::from_axis_angle(&Vector3::y_axis(), -side * 20f64.to_radians()),
                ),
            ));
        }
    }
    body("pointer", BodyKind::Pointer, markers)
}

fn pointer_tool() -> Tool {
    Tool {
        name: "pointer".into(),
        body: "pointer".into(),
        tip: Tip::Design {
            tip_in_body_mm: Point3::from(POINTER_TIP_IN_BODY_MM),
        },
        shaft: Shaft::Design {
            direction_in_body: Vector3::y_axis(),
        },
        verification_tolerance_mm: None,
    }
}

/// The calibrator block of `config/examples/ventricular_catheter.toml` (two 50 mm markers) with
/// its 3 mm hole only.
pub fn calibrator_body(family: Family) -> RigidBody {
    let f = family.marker_family();
    let mut b = body(
        "calibrator",
        BodyKind::Calibrator {
            holes: vec![Hole {
                name: "hole_3mm".into(),
                body_from_hole: Isometry3::translation(0.0, 45.0, -40.0),
                diameter_mm: 3.0,
            }],
        },
        vec![
            (marker("calibrator_top", f, 3, 50.0), Isometry3::identity()),
            (
                marker("calibrator_front", f, 4, 50.0),
                Isometry3::from_parts(
                    Translation3::new(0.0, -40.0, -30.0),
                    UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 90f64.to_radians()),
                ),
            ),
        ],
    );
    b.tracking = TrackingPolicy::Drop;
    b
}

/// Where the marker-to-marker cylinder sits on a reference of edge `reference_mm` for a pointer
/// of edge `pointer_mm`: beside the reference marker (so the pointer's marker never covers
/// it), its axis up and leaning towards the viewer like a hand-held tool.
pub fn reference_from_cylinder(reference_mm: f64, pointer_mm: f64) -> Isometry3<f64> {
    let lean = SHAFT_LEAN_DEG.to_radians();
    let axis = Vector3::new(0.0, lean.cos(), lean.sin());
    let rotation = UnitQuaternion::rotation_between(&Vector3::z(), &axis)
        .unwrap_or_else(UnitQuaternion::identity);
    Isometry3::from_parts(
        Translation3::new(
            reference_mm / 2.0 + pointer_mm / 2.0 + 70.0,
            -reference_mm / 2.0,
            0.0,
        ),
        rotation,
    )
}

/// The static reference body of a calibration cell: one marker of `reference_mm`, a divot
/// below it (the pivot point) and the marker-to-marker cylinder.
pub fn reference_body(family: Family, reference_mm: f64, pointer_mm: f64) -> RigidBody {
    body(
        "reference",
        BodyKind::StaticReference {
            body_from_divot: Some(Isometry3::translation(
                0.0,
                -(reference_mm / 2.0 + 40.0),
                0.0,
            )),
            cylinder: Some(Cylinder {
                body_from_cylinder: reference_from_cylinder(reference_mm, pointer_mm),
                diameter_mm: 6.0,
            }),
        },
        vec![(
            marker("reference", family.marker_family(), 5, reference_mm),
            Isometry3::identity(),
        )],
    )
}

/// One calibration cell's application: the pointer and what its method needs.
pub fn calibration_app(
    method: Method,
    family: Family,
    pointer_mm: f64,
    reference_mm: f64,
    multi_marker_pointer: bool,
) -> Application {
    let pointer = pointer_body(family, 0, pointer_mm, multi_marker_pointer);
    let other = match method {
        Method::Pivot | Method::MarkerToMarker => reference_body(family, reference_mm, pointer_mm),
        Method::Calibrator => calibrator_body(family),
    };
    application(method.name(), vec![pointer, other], vec![pointer_tool()])
}

fn scenario_settings(params: &EvalParams, seed: u64, duration_s: f64) -> ScenarioSettings {
    ScenarioSettings {
        seed,
        duration_s,
        distance_mm: params.distance_mm,
        head_motion_scale: params.head_motion,
        tilt_max_deg: params.tilt_max_deg,
        ..ScenarioSettings::default()
    }
}

fn scene_error(e: impl std::fmt::Display) -> crate::EvalError {
    crate::EvalError::Setup(format!("scene: {e}"))
}

/// The scene of a calibration capture of `duration_s` for `app` (from [`calibration_app`]).
pub fn calibration_scene(
    app: &Application,
    method: Method,
    params: &EvalParams,
    seed: u64,
    duration_s: f64,
) -> Result<Scene, crate::EvalError> {
    let kind = match method {
        Method::Pivot | Method::MarkerToMarker => ScenarioKind::Pivot,
        Method::Calibrator => ScenarioKind::Calibrator,
    };
    let mut scene =
        Scene::from_application(app, kind, &scenario_settings(params, seed, duration_s))
            .map_err(scene_error)?;
    if method == Method::Calibrator {
        still_hold(&mut scene, "pointer", params.hold_roll_deg, 0.0);
    }
    if method == Method::MarkerToMarker {
        // The user holds the pointer in the reference's cylinder.
        let reference = scene
            .bodies
            .iter()
            .find(|b| b.name == "reference")
            .and_then(|b| match &b.motion {
                Motion::Static(p) => Some(*p),
                Motion::Tool(_) => None,
            })
            .ok_or_else(|| scene_error("the reference is not static"))?;
        let cylinder = app
            .body("reference")
            .and_then(|b| match &b.kind {
                BodyKind::StaticReference {
                    cylinder: Some(c), ..
                } => Some(c.body_from_cylinder),
                _ => None,
            })
            .ok_or_else(|| scene_error("the reference has no cylinder"))?;
        let hmd_from_cylinder = reference * cylinder;
        set_tool_segments(
            &mut scene,
            "pointer",
            vec![Segment {
                start_s: 0.0,
                end_s: duration_s,
                label: Some("cylinder".into()),
                kind: SegmentKind::Hold {
                    tip_mm: hmd_from_cylinder * Point3::origin(),
                    axis: Unit::new_normalize(hmd_from_cylinder.rotation * Vector3::z()),
                    cone_deg: params.hold_wobble_deg,
                    spin_deg: params.hold_roll_deg,
                    period_s: 3.0,
                    phase: seed as f64 * 0.37,
                },
            }],
        )?;
    }
    Ok(scene)
}

/// Makes every hold of a tool's motion a still hold: roll about the shaft and shaft wobble
/// limited to the given peaks, degrees.
pub fn still_hold(scene: &mut Scene, body: &str, roll_deg: f64, wobble_deg: f64) {
    if let Some(b) = scene.bodies.iter_mut().find(|b| b.name == body)
        && let Motion::Tool(m) = &mut b.motion
    {
        for s in &mut m.segments {
            if let SegmentKind::Hold {
                cone_deg, spin_deg, ..
            } = &mut s.kind
            {
                *cone_deg = cone_deg.min(wobble_deg);
                *spin_deg = spin_deg.min(roll_deg);
            }
        }
    }
}

/// The wearer looks `up_mm` above the scene's nominal target (world −y is up).
pub fn look_up(scene: &mut Scene, up_mm: f64) {
    scene.head.target_mm.y -= up_mm;
}

/// The application the trackers are given: the same as the simulator's. (AprilTag prints once
/// needed a half turn here; the tracker now reads official prints as printed.)
pub fn tracker_app(app: &Application) -> Application {
    app.clone()
}

/// Replaces the scripted segments of a tool's motion.
pub fn set_tool_segments(
    scene: &mut Scene,
    body: &str,
    segments: Vec<Segment>,
) -> Result<(), crate::EvalError> {
    let b = scene
        .bodies
        .iter_mut()
        .find(|b| b.name == body)
        .ok_or_else(|| scene_error(format!("no body {body}")))?;
    match &mut b.motion {
        Motion::Tool(m) => {
            m.segments = segments;
            Ok(())
        }
        Motion::Static(_) => Err(scene_error(format!("{body} does not move"))),
    }
}

/// A simulator of `scene` whose frame `k` is at `k` ms ([`SIM_FPS`]).
pub fn simulator(
    scene: Scene,
    intrinsics: Intrinsics,
    params: &EvalParams,
    seed: u64,
    last_time_s: f64,
) -> Result<Simulator, crate::EvalError> {
    let frames = (last_time_s * SIM_FPS).ceil() as usize + 1;
    Simulator::new(
        scene,
        intrinsics,
        params.sim_settings(seed, frames, SIM_FPS),
    )
    .map_err(|e| crate::EvalError::Setup(format!("simulator: {e}")))
}

/// Frame indices (at [`SIM_FPS`]) of `count` instants spread evenly over `[start_s, end_s]`.
pub fn frames_between(start_s: f64, end_s: f64, count: usize) -> Vec<usize> {
    let count = count.max(1);
    (0..count)
        .map(|i| {
            let t = if count == 1 {
                (start_s + end_s) / 2.0
            } else {
                start_s + (end_s - start_s) * i as f64 / (count - 1) as f64
            };
            (t * SIM_FPS).round().max(0.0) as usize
        })
        .collect()
}

/// The hold windows `(label, start_s, end_s)` of a tool's scripted motion.
pub fn hold_windows(scene: &Scene, body: &str) -> Vec<(String, f64, f64)> {
    scene
        .bodies
        .iter()
        .find(|b| b.name == body)
        .and_then(|b| match &b.motion {
            Motion::Tool(m) => Some(
                m.segments
                    .iter()
                    .filter(|s| matches!(s.kind, SegmentKind::Hold { .. }))
                    .map(|s| (s.label.clone().unwrap_or_default(), s.start_s, s.end_s))
                    .collect(),
            ),
            Motion::Static(_) => None,
        })
        .unwrap_or_default()
}

/// The example application files shipped with the repository.
pub fn example_config(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../config/examples")
        .join(name)
}

/// Loads an example application.
pub fn load_example(name: &str) -> Result<Application, crate::EvalError> {
    let path = example_config(name);
    surgnav_config::load(&path)
        .map_err(|e| crate::EvalError::Setup(format!("loading {}: {e}", path.display())))
}

/// `app` with only the named bodies and the tools on them.
pub fn keep_bodies(app: &Application, names: &[&str]) -> Application {
    let mut out = app.clone();
    out.bodies.retain(|b| names.contains(&b.name.as_str()));
    out.tools.retain(|t| names.contains(&t.body.as_str()));
    out
}

/// The true tip (body frame) and shaft of the moving tool of a scene.
pub fn true_tip(scene: &Scene, body: &str) -> Option<(Vector3<f64>, Unit<Vector3<f64>>)> {
    let b = scene.bodies.iter().find(|b| b.name == body)?;
    match &b.motion {
        Motion::Tool(m) => Some((m.tip_in_body_mm, m.shaft_in_body)),
        Motion::Static(_) => None,
    }
}

/// The static pose of a body in a scene.
pub fn static_pose(scene: &Scene, body: &str) -> Option<Isometry3<f64>> {
    match &scene.bodies.iter().find(|b| b.name == body)?.motion {
        Motion::Static(p) => Some(*p),
        Motion::Tool(_) => None,
    }
}
