//! What the camera sees: bodies carrying printed markers, each with its motion, the wearer's
//! head, and a textured background plane. [`Scene::from_application`] builds one of the
//! scripted scenarios from an application configuration; tests may also build a [`Scene`] by
//! hand.
//!
//! The world is the headset's world ("hmd"). The camera's nominal pose is at the origin looking
//! along +z with +y down; the work area is centred `distance_mm` ahead. Bodies that are not
//! moved by the scenario stand still around it, each facing the camera with a seeded tilt.

use nalgebra::{Isometry3, Point3, Rotation3, Translation3, Unit, UnitQuaternion, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use surgnav_config::{Application, BodyKind, MarkerFamily, RigidBody, Shaft, Tip};

use crate::SimError;
use crate::motion::{HeadMotion, Motion, Segment, SegmentKind, ToolMotion};

/// Tool tip assumed where the configuration leaves it to calibration, body frame, mm: 120 mm
/// below the marker centre (a typical pointer), recorded in the sequence's metadata.
pub const DEFAULT_TIP_IN_BODY_MM: [f64; 3] = [0.0, -120.0, 0.0];

/// A printed marker on a body.
#[derive(Debug, Clone, Serialize)]
pub struct SceneMarker {
    pub name: String,
    #[serde(serialize_with = "family_name")]
    pub family: MarkerFamily,
    pub id: u32,
    /// Configured edge of the black square, mm (the print may differ, see
    /// [`crate::HeadsetErrors::print_scale`]).
    pub edge_mm: f64,
    pub body_from_marker: Isometry3<f64>,
}

fn family_name<S: serde::Serializer>(f: &MarkerFamily, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(&f.config_name())
}

/// A rigid body and how it moves.
#[derive(Debug, Clone, Serialize)]
pub struct SceneBody {
    pub name: String,
    pub markers: Vec<SceneMarker>,
    pub motion: Motion,
    /// The true tool tip, body frame, mm (tools and pointers only).
    pub tip_in_body_mm: Option<Vector3<f64>>,
}

/// Everything the renderer needs besides the camera.
#[derive(Debug, Clone, Serialize)]
pub struct Scene {
    pub head: HeadMotion,
    pub bodies: Vec<SceneBody>,
    /// The background plane is `z = background_z_mm` in the world.
    pub background_z_mm: f64,
    /// Seed of the background texture.
    pub background_seed: u64,
    /// Where image space (the preoperative model's LPS frame) lies in the world, for the
    /// scenarios that use landmarks or trajectories.
    pub hmd_from_image: Option<Isometry3<f64>>,
    /// The codes of the custom dictionaries the markers may be drawn from.
    #[serde(skip)]
    pub dictionaries: Vec<surgnav_config::CustomDictionary>,
}

/// A scripted scenario.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum ScenarioKind {
    /// The wearer's head moves; every body stands still.
    HeadMotion,
    /// A tool pivots about its tip, held in a divot.
    Pivot,
    /// A tool's tip rests in each hole of a calibrator in turn.
    Calibrator,
    /// A pointer touches each registration landmark in turn.
    Landmarks,
    /// A tool is inserted free-hand along a planned trajectory.
    Insertion,
}

impl ScenarioKind {
    pub fn name(self) -> &'static str {
        match self {
            ScenarioKind::HeadMotion => "head-motion",
            ScenarioKind::Pivot => "pivot",
            ScenarioKind::Calibrator => "calibrator",
            ScenarioKind::Landmarks => "landmarks",
            ScenarioKind::Insertion => "insertion",
        }
    }
}

/// How a scenario is laid out.
#[derive(Debug, Clone, Serialize)]
pub struct ScenarioSettings {
    pub seed: u64,
    /// Length of the scripted motion, s (the frames span it).
    pub duration_s: f64,
    /// Camera to work-area distance, mm.
    pub distance_mm: f64,
    /// Scales head sway, look-around and tremor (0: the head is still).
    pub head_motion_scale: f64,
    /// Largest tilt of a static body away from facing the camera, degrees.
    pub tilt_max_deg: f64,
    /// The moving tool (a `[[tools]]` name); default: the first that suits the scenario.
    pub tool: Option<String>,
    /// The patient reference (landmarks, insertion); default: the first.
    pub reference: Option<String>,
    /// The calibrator body; default: the first.
    pub calibrator: Option<String>,
    /// The trajectory (insertion); default: the first.
    pub trajectory: Option<String>,
    /// Pins the patient to its reference: the image (preoperative model) placed at this pose in
    /// the patient reference's frame (`reference`, default the first patient reference), as
    /// in another scene of the same patient, instead of a seeded placement. Landmarks and
    /// insertion only.
    pub reference_from_image: Option<Isometry3<f64>>,
}

impl Default for ScenarioSettings {
    fn default() -> Self {
        Self {
            seed: 0,
            duration_s: 2.0,
            distance_mm: 500.0,
            head_motion_scale: 1.0,
            tilt_max_deg: 20.0,
            tool: None,
            reference: None,
            calibrator: None,
            trajectory: None,
            reference_from_image: None,
        }
    }
}

/// The rotation that turns `normal_b` towards `toward` and `up_b` as close to `up` as it can.
pub fn facing_rotation(
    normal_b: &Vector3<f64>,
    up_b: &Vector3<f64>,
    toward: &Vector3<f64>,
    up: &Vector3<f64>,
) -> UnitQuaternion<f64> {
    let frame = |n: &Vector3<f64>, u: &Vector3<f64>| -> Option<Rotation3<f64>> {
        let n = n.try_normalize(1e-12)?;
        let u = (u - n * n.dot(u)).try_normalize(1e-9)?;
        Some(Rotation3::from_basis_unchecked(&[n, u, n.cross(&u)]))
    };
    let fallback = |n: &Vector3<f64>| {
        let helper = if n.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        frame(n, &helper)
    };
    let body = frame(normal_b, up_b).or_else(|| fallback(normal_b));
    let world = frame(toward, up).or_else(|| fallback(toward));
    match (body, world) {
        (Some(b), Some(w)) => UnitQuaternion::from_rotation_matrix(&(w * b.transpose())),
        _ => UnitQuaternion::identity(),
    }
}

fn mean_normal(body: &RigidBody) -> Vector3<f64> {
    let sum: Vector3<f64> = body
        .markers
        .iter()
        .map(|m| m.body_from_marker.rotation * Vector3::z())
        .sum();
    sum.try_normalize(1e-9).unwrap_or_else(Vector3::z)
}

fn first_marker_up(body: &RigidBody) -> Vector3<f64> {
    body.markers
        .first()
        .map(|m| m.body_from_marker.rotation * Vector3::y())
        .unwrap_or_else(Vector3::y)
}

fn tip_of(app: &Application, body: &str) -> Option<(Vector3<f64>, Unit<Vector3<f64>>)> {
    let tool = app.tool_on_body(body)?;
    let tip = match &tool.tip {
        Tip::Design { tip_in_body_mm } => tip_in_body_mm.coords,
        Tip::Calibrate(_) => Vector3::from(DEFAULT_TIP_IN_BODY_MM),
    };
    let shaft = match &tool.shaft {
        Shaft::Design { direction_in_body } => *direction_in_body,
        _ => Unit::try_new(-tip, 1e-9).unwrap_or_else(Vector3::y_axis),
    };
    Some((tip, shaft))
}

impl Scene {
    /// Builds `kind` from `app` (see the module docs and [`ScenarioKind`]).
    pub fn from_application(
        app: &Application,
        kind: ScenarioKind,
        settings: &ScenarioSettings,
    ) -> Result<Scene, SimError> {
        let fail = |reason: String| SimError::Scenario {
            scenario: kind.name(),
            reason,
        };
        if app.bodies.is_empty() {
            return Err(fail("the configuration has no bodies".into()));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(settings.seed ^ 0x5CE7_E5CE_7E5C_E7E5);
        let d = settings.distance_mm;
        let centre = Point3::new(0.0, 0.0, d);
        let toward_camera = -Vector3::z_axis();
        let up = -Vector3::y();
        let scale = settings.head_motion_scale;
        let mut phases = [0.0; 12];
        for p in &mut phases {
            *p = rng.random_range(0.0..std::f64::consts::TAU);
        }
        let head = HeadMotion {
            eye_mm: Point3::origin(),
            target_mm: centre,
            sway_mm: 30.0 * scale,
            look_deg: 3.0 * scale,
            tremor_deg: 0.03 * scale,
            phases,
        };

        // The moving body, if any.
        let tool_name = |pred: &dyn Fn(&BodyKind) -> bool| -> Result<String, SimError> {
            if let Some(name) = &settings.tool {
                let tool = app
                    .tool(name)
                    .ok_or_else(|| fail(format!("no tool named {name:?}")))?;
                return Ok(tool.body.clone());
            }
            app.tools
                .iter()
                .find(|t| app.body(&t.body).is_some_and(|b| pred(&b.kind)))
                .or_else(|| app.tools.first())
                .map(|t| t.body.clone())
                .ok_or_else(|| fail("the configuration has no tools".into()))
        };
        let moving = match kind {
            ScenarioKind::HeadMotion => None,
            ScenarioKind::Pivot | ScenarioKind::Calibrator => Some(tool_name(&|k| {
                matches!(k, BodyKind::Tool | BodyKind::Pointer)
            })?),
            ScenarioKind::Landmarks => Some(tool_name(&|k| matches!(k, BodyKind::Pointer))?),
            ScenarioKind::Insertion => Some(tool_name(&|k| matches!(k, BodyKind::Tool))?),
        };

        // Static layout: one body at the centre (unless a tool moves there), the rest on an
        // ellipse that fits a 16:9 view at 64°.
        let statics: Vec<&RigidBody> = app
            .bodies
            .iter()
            .filter(|b| Some(&b.name) != moving.as_ref())
            .collect();
        let mut slots = Vec::new();
        if moving.is_none() {
            slots.push(Vector3::zeros());
        }
        let ring = statics.len().saturating_sub(slots.len()).max(1);
        for k in 0..ring {
            let a = std::f64::consts::TAU * k as f64 / ring as f64 + std::f64::consts::PI;
            slots.push(Vector3::new(0.32 * d * a.cos(), 0.19 * d * a.sin(), 0.0));
        }
        let mut poses = Vec::new();
        for (body, slot) in statics.iter().zip(slots) {
            let face = facing_rotation(
                &mean_normal(body),
                &first_marker_up(body),
                &toward_camera,
                &up,
            );
            let tilt_axis = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                0.0,
            )
            .try_normalize(1e-9)
            .unwrap_or_else(Vector3::x);
            let tilt = UnitQuaternion::from_axis_angle(
                &Unit::new_unchecked(tilt_axis),
                rng.random_range(0.0..=1.0) * settings.tilt_max_deg.to_radians(),
            );
            let pose = Isometry3::from_parts(Translation3::from(centre.coords + slot), tilt * face);
            poses.push((body.name.clone(), pose));
        }
        let static_pose = |name: &str| poses.iter().find(|(n, _)| n == name).map(|(_, p)| *p);

        // Image space in the world: the landmarks' centroid 60 mm behind the work area's centre,
        // anterior towards the camera, superior up, turned by a few seeded degrees.
        let needs_image = matches!(kind, ScenarioKind::Landmarks | ScenarioKind::Insertion);
        let hmd_from_image = if needs_image {
            let points: Vec<Point3<f64>> = app.landmarks.iter().map(|l| l.position_mm).collect();
            let centroid = if points.is_empty() {
                Vector3::zeros()
            } else {
                points.iter().map(|p| p.coords).sum::<Vector3<f64>>() / points.len() as f64
            };
            let lps_to_world =
                Rotation3::from_basis_unchecked(&[Vector3::x(), Vector3::z(), -Vector3::y()]);
            let turn = UnitQuaternion::from_euler_angles(
                rng.random_range(-0.15..0.15),
                rng.random_range(-0.15..0.15),
                rng.random_range(-0.15..0.15),
            );
            let rotation = turn * UnitQuaternion::from_rotation_matrix(&lps_to_world);
            let at = centre.coords + Vector3::new(0.0, 0.0, 60.0);
            let seeded =
                Isometry3::from_parts(Translation3::from(at - rotation * centroid), rotation);
            match &settings.reference_from_image {
                None => Some(seeded),
                Some(reference_from_image) => {
                    let reference = match &settings.reference {
                        Some(name) => name.clone(),
                        None => app
                            .patient_reference()
                            .map(|b| b.name.clone())
                            .ok_or_else(|| {
                                fail("the image is pinned to a patient reference, but the configuration has none".into())
                            })?,
                    };
                    let hmd_from_reference = static_pose(&reference).ok_or_else(|| {
                        fail(format!(
                            "the image is pinned to {reference:?}, which is not a static body of this scene"
                        ))
                    })?;
                    Some(hmd_from_reference * reference_from_image)
                }
            }
        } else {
            None
        };

        let duration = settings.duration_s.max(1e-3);
        // Nominal shaft direction of a hand-held tool: up, leaning 35° towards the camera.
        let lean = 35f64.to_radians();
        let nominal_axis =
            Unit::new_normalize(up * lean.cos() + toward_camera.into_inner() * lean.sin());
        let phase = rng.random_range(0.0..std::f64::consts::TAU);

        let mut bodies = Vec::new();
        for body in &app.bodies {
            let markers = body
                .markers
                .iter()
                .map(|m| SceneMarker {
                    name: m.marker.name.clone(),
                    family: m.marker.family,
                    id: m.marker.id,
                    edge_mm: m.marker.edge_mm,
                    body_from_marker: m.body_from_marker,
                })
                .collect();
            let tip = tip_of(app, &body.name);
            let motion = if Some(&body.name) == moving.as_ref() {
                let (tip_in_body, shaft) =
                    tip.ok_or_else(|| fail(format!("body {} is not a tool", body.name)))?;
                let segments = match kind {
                    ScenarioKind::Pivot => {
                        let pivot = app
                            .bodies
                            .iter()
                            .find_map(|b| match &b.kind {
                                BodyKind::StaticReference {
                                    body_from_divot: Some(divot),
                                    ..
                                } => static_pose(&b.name).map(|p| p * divot * Point3::origin()),
                                _ => None,
                            })
                            .unwrap_or(centre + Vector3::new(0.0, 0.08 * d, 0.0));
                        vec![Segment {
                            start_s: 0.0,
                            end_s: duration,
                            label: None,
                            kind: SegmentKind::Hold {
                                tip_mm: pivot,
                                axis: nominal_axis,
                                cone_deg: 20.0,
                                spin_deg: 25.0,
                                period_s: (duration / 2.0).clamp(1.0, 5.0),
                                phase,
                            },
                        }]
                    }
                    ScenarioKind::Calibrator => {
                        let cal = match &settings.calibrator {
                            Some(name) => app.body(name),
                            None => app.calibrator().map(|(body, _)| body),
                        }
                        .ok_or_else(|| fail("no calibrator body".into()))?;
                        let BodyKind::Calibrator { holes } = &cal.kind else {
                            return Err(fail(format!("body {} is not a calibrator", cal.name)));
                        };
                        if holes.is_empty() {
                            return Err(fail(format!("calibrator {} has no holes", cal.name)));
                        }
                        let cal_pose = static_pose(&cal.name).ok_or_else(|| {
                            fail("the calibrator cannot be the moving tool".into())
                        })?;
                        let per = duration / holes.len() as f64;
                        let mut segments = Vec::new();
                        for (j, hole) in holes.iter().enumerate() {
                            let t0 = j as f64 * per;
                            let hmd_from_hole = cal_pose * hole.body_from_hole;
                            if j > 0 {
                                segments.push(Segment {
                                    start_s: t0,
                                    end_s: t0 + 0.25 * per,
                                    label: None,
                                    kind: SegmentKind::Transit {
                                        lift_mm: 40.0,
                                        lift_direction: toward_camera,
                                    },
                                });
                            }
                            let start = if j > 0 { t0 + 0.25 * per } else { t0 };
                            segments.push(Segment {
                                start_s: start,
                                end_s: t0 + per,
                                label: Some(hole.name.clone()),
                                kind: SegmentKind::Hold {
                                    tip_mm: hmd_from_hole * Point3::origin(),
                                    axis: Unit::new_normalize(
                                        hmd_from_hole.rotation * Vector3::z(),
                                    ),
                                    cone_deg: 0.0,
                                    spin_deg: 15.0,
                                    period_s: 2.0,
                                    phase: phase + j as f64,
                                },
                            });
                        }
                        segments
                    }
                    ScenarioKind::Landmarks => {
                        let world = hmd_from_image.unwrap_or_else(Isometry3::identity);
                        let mut targets: Vec<_> = app.registration_landmarks().collect();
                        if targets.is_empty() {
                            targets = app.landmarks.iter().collect();
                        }
                        if targets.is_empty() {
                            return Err(fail("the configuration has no landmarks".into()));
                        }
                        let per = duration / targets.len() as f64;
                        let mut segments = Vec::new();
                        for (j, l) in targets.iter().enumerate() {
                            let t0 = j as f64 * per;
                            if j > 0 {
                                segments.push(Segment {
                                    start_s: t0,
                                    end_s: t0 + 0.3 * per,
                                    label: None,
                                    kind: SegmentKind::Transit {
                                        lift_mm: 30.0,
                                        lift_direction: toward_camera,
                                    },
                                });
                            }
                            segments.push(Segment {
                                start_s: if j > 0 { t0 + 0.3 * per } else { t0 },
                                end_s: t0 + per,
                                label: Some(l.name.clone()),
                                kind: SegmentKind::Hold {
                                    tip_mm: world * l.position_mm,
                                    axis: nominal_axis,
                                    cone_deg: 4.0,
                                    spin_deg: 5.0,
                                    period_s: 1.5,
                                    phase: phase + j as f64,
                                },
                            });
                        }
                        segments
                    }
                    ScenarioKind::Insertion => {
                        let world = hmd_from_image.unwrap_or_else(Isometry3::identity);
                        let trajectory = match &settings.trajectory {
                            Some(name) => app.trajectories.iter().find(|t| &t.name == name),
                            None => app.trajectories.first(),
                        }
                        .ok_or_else(|| fail("no trajectory".into()))?;
                        let entry = world * trajectory.entry_mm;
                        let exit = world * trajectory.exit_mm;
                        let back = Unit::try_new(entry - exit, 1e-9).ok_or_else(|| {
                            fail(format!("trajectory {} has zero length", trajectory.name))
                        })?;
                        vec![Segment {
                            start_s: 0.0,
                            end_s: duration,
                            label: Some(trajectory.name.clone()),
                            kind: SegmentKind::Line {
                                from_mm: entry + back.into_inner() * 25.0,
                                to_mm: exit,
                                axis: back,
                                tremor_mm: 0.4,
                                phase,
                            },
                        }]
                    }
                    ScenarioKind::HeadMotion => Vec::new(),
                };
                Motion::Tool(ToolMotion {
                    tip_in_body_mm: tip_in_body,
                    shaft_in_body: shaft,
                    normal_in_body: Unit::new_normalize(mean_normal(body)),
                    toward_camera,
                    segments,
                })
            } else {
                Motion::Static(static_pose(&body.name).unwrap_or_else(Isometry3::identity))
            };
            bodies.push(SceneBody {
                name: body.name.clone(),
                markers,
                motion,
                tip_in_body_mm: tip.map(|(t, _)| t),
            });
        }
        Ok(Scene {
            head,
            bodies,
            background_z_mm: d + 700.0,
            background_seed: settings.seed,
            hmd_from_image,
            dictionaries: app.dictionaries.clone(),
        })
    }
}
