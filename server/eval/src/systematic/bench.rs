//! The test bench of the systematic-error measurements: a hand-built scene (the published pivot
//! set-up: one 80 mm ArUco marker on a pointer, a 1920x1080 HoloLens 2 camera, ±30° pivoting,
//! slow head sway) with a static reference of four markers in view, rendered once per print
//! scale and then tracked under any combination of reported intrinsics, reported head poses and
//! configured marker sizes. Only the print scale changes pixels; every other systematic error
//! changes what the headset *reports*, so the same images serve every condition.

use nalgebra::{Isometry3, Point3, Translation3, Unit, UnitQuaternion, Vector3};
use surgnav_config::{BodyKind, BodyMarker, Marker, MarkerFamily, RigidBody, TrackingPolicy};
use surgnav_core::camera::Intrinsics;
use surgnav_sim::motion::{HeadMotion, Motion, Segment, SegmentKind, ToolMotion};
use surgnav_sim::{
    HeadsetErrors, RenderSettings, Scene, SceneBody, SceneMarker, SimFrame, SimSettings, Simulator,
};
use surgnav_vision::{GrayImageView, Tracker, TrackerOptions};

/// Name of the pivoting pointer.
pub const POINTER: &str = "pointer";
/// Name of the static four-marker reference (divots, time offset, print scale).
pub const REFERENCE: &str = "reference";
/// Name of the calibrator block (two markers, one hole the pointer rests in).
pub const CALIBRATOR: &str = "calibrator";
/// The pointer's marker, mm (the published set-up).
pub const POINTER_MARKER_MM: f64 = 80.0;
/// The reference's markers, mm.
pub const REFERENCE_MARKER_MM: f64 = 50.0;
/// Centre spacing of the reference's 2x2 markers, mm.
pub const REFERENCE_SPACING_MM: f64 = 80.0;
/// True tip in the pointer's body frame, mm.
pub const TIP_IN_POINTER_MM: [f64; 3] = [0.0, -120.0, 0.0];
/// Pivot cone half-angle, degrees (the published ±30°).
pub const PIVOT_CONE_DEG: f64 = 30.0;
/// Camera to work-area distance, mm.
pub const DISTANCE_MM: f64 = 500.0;
/// Frames per second of every capture.
pub const FPS: f64 = 30.0;

/// The two divots on the reference (reference body frame, mm), used for the known-distance
/// scale check and tool verification: 100 mm apart.
pub const DIVOTS_IN_REFERENCE_MM: [[f64; 3]; 2] = [[-50.0, -80.0, 0.0], [50.0, -80.0, 0.0]];

/// The HoloLens 2 photo-video camera at 1920x1080, no distortion (the truth).
pub fn true_intrinsics() -> Intrinsics {
    let f = 960.0 / (64.69f64.to_radians() / 2.0).tan();
    // The constants are valid; a failure here is a programming error caught by the tests.
    Intrinsics::new(
        1920,
        1080,
        [f, f],
        [959.5, 539.5],
        surgnav_core::camera::Distortion::None,
    )
    .unwrap_or_else(|_| unreachable_intrinsics())
}

#[allow(clippy::panic)] // constant input; cannot happen
fn unreachable_intrinsics() -> Intrinsics {
    panic!("the bench intrinsics are constants")
}

fn marker(name: &str, id: u32, edge_mm: f64) -> Marker {
    Marker {
        name: name.into(),
        family: MarkerFamily::Aruco { bits: 4, count: 50 },
        id,
        edge_mm,
    }
}

/// The configured bodies (what the application file says), every marker at its nominal size.
pub fn configured_bodies() -> Vec<RigidBody> {
    let h = REFERENCE_SPACING_MM / 2.0;
    let reference_markers = [(-h, h), (h, h), (h, -h), (-h, -h)]
        .iter()
        .enumerate()
        .map(|(k, &(x, y))| BodyMarker {
            marker: marker(&format!("reference_{k}"), 1 + k as u32, REFERENCE_MARKER_MM),
            body_from_marker: Isometry3::translation(x, y + 40.0, 0.0),
        })
        .collect();
    vec![
        RigidBody {
            name: POINTER.into(),
            kind: BodyKind::Pointer,
            tracking: TrackingPolicy::Drop,
            markers: vec![BodyMarker {
                marker: marker("pointer", 0, POINTER_MARKER_MM),
                body_from_marker: Isometry3::identity(),
            }],
        },
        RigidBody {
            name: REFERENCE.into(),
            kind: BodyKind::StaticReference {
                body_from_divot: Some(Isometry3::translation(
                    DIVOTS_IN_REFERENCE_MM[0][0],
                    DIVOTS_IN_REFERENCE_MM[0][1],
                    DIVOTS_IN_REFERENCE_MM[0][2],
                )),
                cylinder: None,
            },
            tracking: TrackingPolicy::Hold,
            markers: reference_markers,
        },
    ]
}

/// The same bodies with every marker's edge multiplied by `scale` (a print-scale correction).
pub fn scaled_bodies(bodies: &[RigidBody], scale: f64) -> Vec<RigidBody> {
    bodies
        .iter()
        .map(|b| {
            let mut b = b.clone();
            for m in &mut b.markers {
                m.marker.edge_mm *= scale;
            }
            b
        })
        .collect()
}

/// Every marker of `bodies` as its own one-marker body named `body/marker` (per-marker poses
/// for the print-scale estimate).
pub fn split_bodies(bodies: &[RigidBody]) -> Vec<RigidBody> {
    bodies
        .iter()
        .flat_map(|b| {
            b.markers.iter().map(move |m| RigidBody {
                name: format!("{}/{}", b.name, m.marker.name),
                kind: BodyKind::Tool,
                tracking: TrackingPolicy::Drop,
                markers: vec![BodyMarker {
                    marker: m.marker.clone(),
                    body_from_marker: Isometry3::identity(),
                }],
            })
        })
        .collect()
}

/// What a capture does.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Activity {
    /// The pointer pivots in the divot (±30°).
    Pivot,
    /// The pointer's tip rests in divot `k` of the reference (a hold with a little wobble).
    TouchDivot(usize),
    /// The pointer is out of view; the head looks at the static reference.
    Survey,
}

fn head(seed: u64, scale: f64) -> HeadMotion {
    let mut phases = [0.0; 12];
    for (k, p) in phases.iter_mut().enumerate() {
        // Deterministic, well-spread phases from the seed (golden-ratio sequence).
        let x = (seed as f64 * 0.754_877_666 + k as f64 * 0.618_033_988_7).fract();
        *p = x * std::f64::consts::TAU;
    }
    HeadMotion {
        eye_mm: Point3::origin(),
        target_mm: Point3::new(0.0, 0.0, DISTANCE_MM),
        sway_mm: 30.0 * scale,
        look_deg: 3.0 * scale,
        tremor_deg: 0.03 * scale,
        phases,
    }
}

/// Where the reference stands: left of the work area's centre, facing the camera, tilted 15°.
pub fn hmd_from_reference() -> Isometry3<f64> {
    let face = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
    let tilt = UnitQuaternion::from_axis_angle(
        &Unit::new_normalize(Vector3::new(1.0, 1.0, 0.0)),
        15f64.to_radians(),
    );
    Isometry3::from_parts(
        Translation3::new(-170.0, 20.0, DISTANCE_MM + 20.0),
        tilt * face,
    )
}

/// The true position of divot `k` in the world, mm.
pub fn divot_in_hmd(k: usize) -> Point3<f64> {
    let d = DIVOTS_IN_REFERENCE_MM[k.min(1)];
    hmd_from_reference() * Point3::new(d[0], d[1], d[2])
}

/// The scene of one capture, `duration_s` long.
pub fn scene(activity: Activity, seed: u64, duration_s: f64) -> Scene {
    let toward_camera = -Vector3::z_axis();
    let up = -Vector3::y();
    let lean = 35f64.to_radians();
    let axis = Unit::new_normalize(up * lean.cos() + toward_camera.into_inner() * lean.sin());
    let pivot_tip = Point3::new(60.0, 60.0, DISTANCE_MM);
    let (tip, cone, spin, period) = match activity {
        Activity::Pivot => (
            pivot_tip,
            PIVOT_CONE_DEG,
            25.0,
            (duration_s / 2.0).clamp(1.0, 5.0),
        ),
        // Held in the divot: a fraction of a degree of wobble and spin.
        Activity::TouchDivot(k) => (divot_in_hmd(k), 0.5, 0.5, 1.5),
        // Far out of view, behind the camera.
        Activity::Survey => (Point3::new(0.0, 0.0, -2000.0), 0.0, 0.0, 1.0),
    };
    let bodies = configured_bodies();
    let scene_markers = |b: &RigidBody| -> Vec<SceneMarker> {
        b.markers
            .iter()
            .map(|m| SceneMarker {
                name: m.marker.name.clone(),
                family: m.marker.family,
                id: m.marker.id,
                edge_mm: m.marker.edge_mm,
                body_from_marker: m.body_from_marker,
            })
            .collect()
    };
    let tip_in_body = Vector3::from(TIP_IN_POINTER_MM);
    let pointer = SceneBody {
        name: POINTER.into(),
        markers: scene_markers(&bodies[0]),
        motion: Motion::Tool(ToolMotion {
            tip_in_body_mm: tip_in_body,
            shaft_in_body: Unit::new_normalize(-tip_in_body),
            normal_in_body: Vector3::z_axis(),
            toward_camera,
            segments: vec![Segment {
                start_s: 0.0,
                end_s: duration_s,
                label: None,
                kind: SegmentKind::Hold {
                    tip_mm: tip,
                    axis,
                    cone_deg: cone,
                    spin_deg: spin,
                    period_s: period,
                    phase: 0.3 + seed as f64,
                },
            }],
        }),
        tip_in_body_mm: Some(tip_in_body),
    };
    let reference = SceneBody {
        name: REFERENCE.into(),
        markers: scene_markers(&bodies[1]),
        motion: Motion::Static(hmd_from_reference()),
        tip_in_body_mm: None,
    };
    Scene {
        head: head(seed, 1.0),
        bodies: vec![pointer, reference],
        background_z_mm: DISTANCE_MM + 700.0,
        background_seed: seed,
        hmd_from_image: None,
        dictionaries: Vec::new(),
    }
}

/// Render settings of every capture: anti-aliased, mild sensor noise, no blur or occlusion.
pub fn render_settings() -> RenderSettings {
    RenderSettings {
        supersample: 4,
        noise_sigma: 1.0,
        ..RenderSettings::default()
    }
}

/// A simulator of `activity` with `errors` (what the headset reports and what is printed).
pub fn simulator(
    activity: Activity,
    seed: u64,
    frames: usize,
    errors: HeadsetErrors,
) -> Result<Simulator, surgnav_sim::SimError> {
    let duration_s = frames as f64 / FPS;
    Simulator::new(
        scene(activity, seed, duration_s),
        true_intrinsics(),
        SimSettings {
            seed,
            frames,
            fps: FPS,
            start_time_ns: 0,
            render: render_settings(),
            errors,
        },
    )
}

/// Rendered frames of one capture.
pub fn render(sim: &Simulator) -> Vec<SimFrame> {
    sim.frames().collect()
}

/// What the headset reports for each frame of a capture under `errors` (poses and intrinsics),
/// without rendering: the images depend only on the print scale.
#[derive(Debug, Clone)]
pub struct Reported {
    pub intrinsics: Intrinsics,
    pub hmd_from_camera: Vec<Isometry3<f64>>,
    pub capture_time_ns: Vec<i64>,
}

/// See [`Reported`].
pub fn reported(
    activity: Activity,
    seed: u64,
    frames: usize,
    errors: HeadsetErrors,
) -> Result<Reported, surgnav_sim::SimError> {
    let sim = simulator(activity, seed, frames, errors)?;
    Ok(Reported {
        intrinsics: *sim.reported_intrinsics(),
        hmd_from_camera: (0..frames)
            .map(|i| sim.reported_hmd_from_camera(i))
            .collect(),
        capture_time_ns: (0..frames).map(|i| sim.timestamp_ns(i)).collect(),
    })
}

/// One body measured in one frame.
#[derive(Debug, Clone, Copy)]
pub struct Seen {
    pub frame: usize,
    pub capture_time_ns: i64,
    pub camera_from_body: Isometry3<f64>,
    pub hmd_from_body: Isometry3<f64>,
    /// The vision told the single-marker pose ambiguity apart (or there was none): what the
    /// live server requires of a pose before a session step takes it.
    pub resolved: bool,
}

/// Per body name, its measurement in every frame where it was found.
pub type Tracked = std::collections::BTreeMap<String, Vec<Seen>>;

/// Tracks `frames` with the given reported intrinsics, per-frame head poses and body
/// configuration.
pub fn track(
    frames: &[SimFrame],
    intrinsics: &Intrinsics,
    hmd_from_camera: &[Isometry3<f64>],
    bodies: &[RigidBody],
) -> anyhow::Result<Tracked> {
    let mut tracker = Tracker::from_bodies(bodies, TrackerOptions::default())?;
    let mut out = Tracked::new();
    for (frame, pose) in frames.iter().zip(hmd_from_camera) {
        let img = &frame.image;
        let view = GrayImageView::new(img.width, img.height, img.width as usize, &img.data)?;
        let result = tracker.process(&view, intrinsics, frame.capture_time_ns, Some(pose))?;
        for b in result.bodies {
            out.entry(b.body.clone()).or_default().push(Seen {
                frame: frame.index,
                capture_time_ns: frame.capture_time_ns,
                camera_from_body: b.camera_from_body,
                hmd_from_body: pose * b.camera_from_body,
                resolved: b.ambiguity != surgnav_vision::Ambiguity::Unresolved,
            });
        }
    }
    Ok(out)
}

/// The world poses of `body` in a tracked capture.
pub fn hmd_from(tracked: &Tracked, body: &str) -> Vec<Isometry3<f64>> {
    tracked
        .get(body)
        .map(|v| v.iter().map(|s| s.hmd_from_body).collect())
        .unwrap_or_default()
}
