//! The scene the wearer sees: items (models, landmarks, trajectories, incision lines, tool
//! extensions, and for simulated headsets the simulated world), each with its appearance and the
//! frame it is anchored to, plus every tracked body's state and the poses that place the anchors.
//!
//! A [`SceneState`] is plain data: built from an [`Application`], changed by
//! [`SceneState::apply_update`] (server answers, or their aged form from
//! [`crate::display::age_update`]) and by appearance changes, and read by the renderers. It does
//! no IO except [`SceneState::add_model_file`], which reads one mesh file.
//!
//! Frames: models, landmarks, trajectories and incision lines live in image space (LPS, mm) and
//! are placed by `hmd_from_image`; a tool's extension lives in its tip frame (origin at the tip,
//! +z along the shaft towards the handle, so the extension runs along −z) and is placed by
//! `hmd_from_tip`.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use nalgebra::{Isometry3, Point3, Unit, Vector3};
use surgnav_config::mesh::{MeshError, MeshProblem, TriangleMesh};
use surgnav_config::{Application, BodyKind, Colour, Convention, Material, Shaft, TrackingPolicy};
use surgnav_core::guidance::{
    self, PolylineDistance, Trajectory as GuidanceTrajectory, TrajectoryGuidance,
};
use surgnav_core::session::PlannedPointList;
use surgnav_core::update::{TrackingState, TrackingUpdate};

use crate::mesh::{MeshBuilder, RenderMesh};

/// Radius of a landmark sphere (mm): visible at arm's length, smaller than a divot's spacing.
pub const LANDMARK_RADIUS_MM: f64 = 2.5;
/// Radius of a trajectory tube (mm): a catheter's width.
pub const TRAJECTORY_RADIUS_MM: f64 = 1.0;
/// Radius of a guide disk (mm).
pub const GUIDE_DISK_RADIUS_MM: f64 = 5.0;
/// Thickness of a guide disk (mm).
pub const GUIDE_DISK_THICKNESS_MM: f64 = 0.6;
/// Radius of an incision line's tube (mm): about a surgical marker's stroke.
pub const INCISION_RADIUS_MM: f64 = 0.8;
/// Radius of a tool's virtual extension (mm).
pub const EXTENSION_RADIUS_MM: f64 = 0.6;
/// Default length of a tool's virtual extension beyond its tip (mm).
pub const DEFAULT_EXTENSION_LENGTH_MM: f64 = 150.0;

/// Radius of a planned point's sphere (mm): the size of an application landmark's.
pub const PLANNED_POINT_RADIUS_MM: f64 = 2.5;

/// The colour of planned points from a planning peer (magenta: told apart from the
/// application's landmarks at a glance).
pub const PLANNED_POINT_COLOUR: Colour = Colour {
    r: 230,
    g: 40,
    b: 230,
};

/// The colour of a tool extension while its tool's pose is held (the overlay's amber).
pub const HELD_COLOUR: Colour = Colour {
    r: 255,
    g: 171,
    b: 0,
};

/// Identifies an item of one scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ItemId(u32);

/// What an item is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ItemKind {
    /// A preoperative model.
    Model,
    /// A landmark sphere.
    Landmark,
    /// A planned trajectory with its guide disks.
    Trajectory,
    /// A planned incision line.
    Incision,
    /// A tool's virtual extension beyond its tip.
    ToolExtension,
    /// Part of a simulated world (phantom, tool bodies, markers) shown by simulated headsets.
    World,
    /// A planned point a planning peer (3D Slicer) proposed and the operator accepted.
    PlannedPoint,
}

/// The frame an item's geometry is given in.
#[derive(Debug, Clone, PartialEq)]
pub enum Anchor {
    /// Image space (LPS, mm), placed by the registration `hmd_from_image`.
    Image,
    /// A tool's tip frame, placed by that tool's `hmd_from_tip`.
    Tip {
        /// The tool's name.
        tool: String,
    },
    /// A rigid body's frame, placed by its `hmd_from_body`.
    Body {
        /// The body's name.
        body: String,
    },
    /// Fixed in the headset's world.
    World {
        /// The item's fixed pose.
        hmd_from_item: Isometry3<f64>,
    },
}

/// How an item is drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Appearance {
    /// sRGB colour.
    pub colour: Colour,
    /// Opacity in `[0, 1]`; below 1 the item is blended whatever its material.
    pub opacity: f64,
    /// Opaque and transparent are lit; unlit is flat colour.
    pub material: Material,
    /// Drawn at all.
    pub visible: bool,
}

impl Appearance {
    /// A visible, opaque, lit item of this colour.
    pub fn opaque(colour: Colour) -> Self {
        Self {
            colour,
            opacity: 1.0,
            material: Material::Opaque,
            visible: true,
        }
    }

    /// A visible, flat-coloured item of this colour.
    pub fn unlit(colour: Colour) -> Self {
        Self {
            material: Material::Unlit,
            ..Self::opaque(colour)
        }
    }

    /// Whether it is drawn blended (after the opaque items, back to front).
    pub fn is_blended(&self) -> bool {
        self.material == Material::Transparent || self.opacity < 1.0
    }
}

/// A problem with one scene item or one change; the rest of the scene is unaffected.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    /// The mesh file could not be read or parsed.
    #[error("model {item:?}: {source}")]
    MeshFile {
        /// The item.
        item: String,
        /// What the loader said.
        #[source]
        source: MeshError,
    },
    /// The mesh's content is unusable (no triangles, non-finite vertex, bad index).
    #[error("model {item:?}: {problem}")]
    MeshContent {
        /// The item.
        item: String,
        /// What is wrong.
        problem: MeshProblem,
    },
    /// A coordinate or pose is NaN or infinite.
    #[error("{kind:?} {item:?}: {what} is not finite")]
    NonFinite {
        /// The item's kind.
        kind: ItemKind,
        /// The item.
        item: String,
        /// Which value.
        what: &'static str,
    },
    /// The geometry is degenerate (a zero-length trajectory, an incision with one point).
    #[error("{kind:?} {item:?}: {reason}")]
    Degenerate {
        /// The item's kind.
        kind: ItemKind,
        /// The item.
        item: String,
        /// What is degenerate.
        reason: &'static str,
    },
    /// An opacity outside `[0, 1]`.
    #[error("item {item:?}: opacity {opacity} is outside [0, 1]")]
    Opacity {
        /// The item.
        item: String,
        /// The refused value.
        opacity: f64,
    },
    /// No item has this id.
    #[error("no scene item {id:?}")]
    UnknownItem {
        /// The id.
        id: ItemId,
    },
}

/// One item of the scene.
#[derive(Debug, Clone)]
pub struct SceneItem {
    /// Its name (unique per kind in a configuration).
    pub name: String,
    /// What it is.
    pub kind: ItemKind,
    /// Where its geometry is given.
    pub anchor: Anchor,
    /// How it is drawn now.
    pub appearance: Appearance,
    /// Its geometry in the anchor's frame.
    pub mesh: Arc<RenderMesh>,
    /// For trajectories: the planned line in image space.
    pub trajectory: Option<GuidanceTrajectory>,
    /// For incision lines: the polyline in image space.
    pub polyline_mm: Option<Vec<Point3<f64>>>,
}

/// A tracked body's current state as shown.
#[derive(Debug, Clone, PartialEq)]
pub struct BodyStatus {
    /// The body's name.
    pub name: String,
    /// What it is (`"tool"`, `"patient_reference"`, ...).
    pub kind: &'static str,
    /// Its configured policy for when it is not seen.
    pub policy: TrackingPolicy,
    /// Its state as of the newest update (or as aged by the display loop).
    pub state: TrackingState,
    /// Its pose in the headset's world; `None` while lost.
    pub hmd_from_body: Option<Isometry3<f64>>,
}

/// A tool's current state.
#[derive(Debug, Clone, PartialEq)]
pub struct ToolStatus {
    /// The tool's name.
    pub name: String,
    /// Its body.
    pub body: String,
    /// Whether its shaft direction is known (by design or spin calibration); without it there is
    /// no angle and no extension.
    pub shaft_known: bool,
    /// Its state (its body's).
    pub state: TrackingState,
    /// Its tip frame in the headset's world; `None` while lost or not calibrated.
    pub hmd_from_tip: Option<Isometry3<f64>>,
}

/// How close counts as on plan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GuidanceTolerance {
    /// Largest acceptable distance from the planned axis (mm).
    pub distance_mm: f64,
    /// Largest acceptable angle to the planned axis (degrees).
    pub angle_deg: f64,
}

impl Default for GuidanceTolerance {
    /// 2 mm and 2°: well inside the 5 mm targeting error of the reference framework.
    fn default() -> Self {
        Self {
            distance_mm: 2.0,
            angle_deg: 2.0,
        }
    }
}

/// A figure's standing against its tolerance (the readout's colour).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Within tolerance (green).
    Within,
    /// Within twice the tolerance (amber).
    Near,
    /// Beyond (red).
    Outside,
}

impl Verdict {
    /// The verdict of `value` against `tolerance`.
    pub fn of(value: f64, tolerance: f64) -> Self {
        if value <= tolerance {
            Verdict::Within
        } else if value <= 2.0 * tolerance {
            Verdict::Near
        } else {
            Verdict::Outside
        }
    }
}

/// A body whose pose is held (extended), seen `age_s` ago.
#[derive(Debug, Clone, PartialEq)]
pub struct HeldBody {
    /// The body.
    pub body: String,
    /// Seconds since it was last seen.
    pub age_s: f64,
}

/// Guidance for one tool, in the headset's world.
#[derive(Debug, Clone, PartialEq)]
pub struct ToolGuidance {
    /// The tool.
    pub tool: String,
    /// The tip's position (mm).
    pub tip_hmd_mm: Point3<f64>,
    /// The trajectory guided to, with the figures (angle meaningful only when the shaft is
    /// known).
    pub trajectory: Option<(String, TrajectoryGuidance)>,
    /// Distance verdict against the tolerance.
    pub distance_verdict: Option<Verdict>,
    /// Angle verdict; `None` without a known shaft.
    pub angle_verdict: Option<Verdict>,
    /// The nearest incision line and the distance to it.
    pub incision: Option<(String, PolylineDistance)>,
    /// Bodies this guidance relies on whose pose is held, not seen: the wearer must be warned.
    pub held: Vec<HeldBody>,
}

/// Everything the renderers draw.
#[derive(Debug, Clone, Default)]
pub struct SceneState {
    items: Vec<SceneItem>,
    next_id: u32,
    ids: Vec<ItemId>,
    bodies: BTreeMap<String, BodyStatus>,
    tools: BTreeMap<String, ToolStatus>,
    hmd_from_image: Option<Isometry3<f64>>,
    /// The body the registration is held to (the patient reference).
    image_body: Option<String>,
    tolerance: GuidanceTolerance,
    active_trajectory: Option<ItemId>,
    rejected: Vec<Arc<SceneError>>,
    revision: u64,
    /// Why the view cannot be trusted as a whole (no server answer, no world, no reference, no
    /// registration), most severe first, shown above everything.
    alarms: Vec<String>,
    /// The client's own status (connection, registration, latency), shown with the states.
    status_lines: Vec<(String, Colour)>,
    /// The planned points drawn, by item name, in image space (mm).
    planned_points: Vec<(String, Point3<f64>)>,
}

fn finite_point(p: &Point3<f64>) -> bool {
    p.coords.iter().all(|c| c.is_finite())
}

fn finite_pose(pose: &Isometry3<f64>) -> bool {
    pose.translation.vector.iter().all(|c| c.is_finite())
        && pose.rotation.coords.iter().all(|c| c.is_finite())
}

impl SceneState {
    /// An empty scene.
    pub fn new() -> Self {
        Self::default()
    }

    /// The scene of an application: its models, landmarks, trajectories (with guide disks),
    /// incision lines and tools' extensions, appearances as configured, and its bodies (all lost
    /// until an update arrives). An item that cannot be built is left out and its error kept in
    /// [`SceneState::rejected`]; the rest is built.
    pub fn from_application(app: &Application) -> Self {
        let mut scene = Self::new();
        for body in &app.bodies {
            scene.add_body(&body.name, body.kind.name(), body.tracking);
            if matches!(body.kind, BodyKind::PatientReference) && scene.image_body.is_none() {
                scene.image_body = Some(body.name.clone());
            }
        }
        for tool in &app.tools {
            scene.add_tool(
                &tool.name,
                &tool.body,
                !matches!(tool.shaft, Shaft::Unknown),
            );
        }
        for model in &app.models {
            let appearance = Appearance {
                colour: model.colour,
                opacity: model.opacity,
                material: model.material,
                visible: model.visible,
            };
            if let Err(e) = scene.add_model(&model.name, &model.mesh, appearance) {
                scene.rejected.push(Arc::new(e));
            }
        }
        for landmark in &app.landmarks {
            let colour = if landmark.register {
                Colour {
                    r: 255,
                    g: 214,
                    b: 0,
                }
            } else {
                Colour {
                    r: 255,
                    g: 110,
                    b: 64,
                }
            };
            if let Err(e) = scene.add_landmark(
                &landmark.name,
                landmark.position_mm,
                LANDMARK_RADIUS_MM,
                Appearance::opaque(colour),
            ) {
                scene.rejected.push(Arc::new(e));
            }
        }
        for trajectory in &app.trajectories {
            if let Err(e) = scene.add_trajectory(
                &trajectory.name,
                trajectory.entry_mm,
                trajectory.exit_mm,
                &trajectory.guide_disks,
                Appearance::opaque(trajectory.colour),
            ) {
                scene.rejected.push(Arc::new(e));
            }
        }
        for incision in &app.incisions {
            if let Err(e) = scene.add_incision(
                &incision.name,
                &incision.points_mm,
                Appearance::opaque(incision.colour),
            ) {
                scene.rejected.push(Arc::new(e));
            }
        }
        scene
    }

    /// Sets or clears the view-wide alarm (one reason).
    pub fn set_alarm(&mut self, alarm: Option<String>) {
        self.set_alarms(alarm.into_iter().collect());
    }

    /// Sets the view-wide alarms, most severe first (empty: none).
    pub fn set_alarms(&mut self, alarms: Vec<String>) {
        if self.alarms != alarms {
            self.alarms = alarms;
            self.revision += 1;
        }
    }

    /// The most severe view-wide alarm, if any.
    pub fn alarm(&self) -> Option<&str> {
        self.alarms.first().map(String::as_str)
    }

    /// Every view-wide alarm, most severe first.
    pub fn alarms(&self) -> &[String] {
        &self.alarms
    }

    /// Sets the client's status lines (connection, registration, latency), shown under the
    /// body states, each in its colour.
    pub fn set_status_lines(&mut self, lines: Vec<(String, Colour)>) {
        if self.status_lines != lines {
            self.status_lines = lines;
            self.revision += 1;
        }
    }

    /// The client's status lines.
    pub fn status_lines(&self) -> &[(String, Colour)] {
        &self.status_lines
    }

    /// Items that could not be built by [`SceneState::from_application`], with the reason.
    pub fn rejected(&self) -> &[Arc<SceneError>] {
        &self.rejected
    }

    /// Counts every change; renderers may use it to skip unchanged work.
    pub fn revision(&self) -> u64 {
        self.revision
    }

    fn push(&mut self, item: SceneItem) -> ItemId {
        let id = ItemId(self.next_id);
        self.next_id += 1;
        self.items.push(item);
        self.ids.push(id);
        self.revision += 1;
        id
    }

    fn check_opacity(name: &str, appearance: &Appearance) -> Result<(), SceneError> {
        if (0.0..=1.0).contains(&appearance.opacity) {
            Ok(())
        } else {
            Err(SceneError::Opacity {
                item: name.to_owned(),
                opacity: appearance.opacity,
            })
        }
    }

    /// Registers a tracked body (lost until an update says otherwise).
    pub fn add_body(&mut self, name: &str, kind: &'static str, policy: TrackingPolicy) {
        self.bodies.insert(
            name.to_owned(),
            BodyStatus {
                name: name.to_owned(),
                kind,
                policy,
                state: TrackingState::Lost {
                    age_s: f64::INFINITY,
                },
                hmd_from_body: None,
            },
        );
        self.revision += 1;
    }

    /// Sets the body whose pose the registration is held to (the patient reference): guidance
    /// warns while it is extended.
    pub fn set_image_body(&mut self, body: Option<&str>) {
        self.image_body = body.map(str::to_owned);
    }

    /// Registers a tool on a body; with a known shaft it gets a virtual extension of
    /// [`DEFAULT_EXTENSION_LENGTH_MM`] beyond its tip (coloured white, unlit).
    pub fn add_tool(&mut self, name: &str, body: &str, shaft_known: bool) {
        self.tools.insert(
            name.to_owned(),
            ToolStatus {
                name: name.to_owned(),
                body: body.to_owned(),
                shaft_known,
                state: TrackingState::Lost {
                    age_s: f64::INFINITY,
                },
                hmd_from_tip: None,
            },
        );
        if shaft_known {
            let mut builder = MeshBuilder::new();
            builder.tube(
                Point3::origin(),
                Point3::new(0.0, 0.0, -DEFAULT_EXTENSION_LENGTH_MM),
                EXTENSION_RADIUS_MM,
            );
            self.push(SceneItem {
                name: name.to_owned(),
                kind: ItemKind::ToolExtension,
                anchor: Anchor::Tip {
                    tool: name.to_owned(),
                },
                appearance: Appearance::unlit(Colour {
                    r: 240,
                    g: 240,
                    b: 255,
                }),
                mesh: builder.build(),
                trajectory: None,
                polyline_mm: None,
            });
        }
        self.revision += 1;
    }

    /// Adds a preoperative model from a mesh in image space (LPS, mm).
    ///
    /// # Errors
    /// [`SceneError::MeshContent`] for an empty mesh, a non-finite vertex or a bad index;
    /// [`SceneError::Opacity`].
    pub fn add_model(
        &mut self,
        name: &str,
        mesh_lps: &TriangleMesh,
        appearance: Appearance,
    ) -> Result<ItemId, SceneError> {
        self.add_mesh(name, ItemKind::Model, Anchor::Image, mesh_lps, appearance)
    }

    /// Adds a preoperative model from a mesh file (OBJ, STL, PLY) written in `convention`.
    ///
    /// # Errors
    /// [`SceneError::MeshFile`] for a missing or corrupt file, otherwise as
    /// [`SceneState::add_model`].
    pub fn add_model_file(
        &mut self,
        name: &str,
        path: &Path,
        convention: Convention,
        appearance: Appearance,
    ) -> Result<ItemId, SceneError> {
        let mesh = surgnav_config::mesh::load_mesh(path)
            .map_err(|source| SceneError::MeshFile {
                item: name.to_owned(),
                source,
            })?
            .to_lps(convention);
        self.add_model(name, &mesh, appearance)
    }

    /// Adds any mesh anchored anywhere (the simulated world uses it).
    ///
    /// # Errors
    /// As [`SceneState::add_model`], and [`SceneError::NonFinite`] for a non-finite fixed pose.
    pub fn add_mesh(
        &mut self,
        name: &str,
        kind: ItemKind,
        anchor: Anchor,
        mesh: &TriangleMesh,
        appearance: Appearance,
    ) -> Result<ItemId, SceneError> {
        Self::check_opacity(name, &appearance)?;
        if let Anchor::World { hmd_from_item } = &anchor {
            if !finite_pose(hmd_from_item) {
                return Err(SceneError::NonFinite {
                    kind,
                    item: name.to_owned(),
                    what: "pose",
                });
            }
        }
        let mesh =
            RenderMesh::from_triangle_mesh(mesh).map_err(|problem| SceneError::MeshContent {
                item: name.to_owned(),
                problem,
            })?;
        Ok(self.push(SceneItem {
            name: name.to_owned(),
            kind,
            anchor,
            appearance,
            mesh,
            trajectory: None,
            polyline_mm: None,
        }))
    }

    /// Adds a landmark sphere in image space.
    ///
    /// # Errors
    /// [`SceneError::NonFinite`], [`SceneError::Opacity`].
    pub fn add_landmark(
        &mut self,
        name: &str,
        position_mm: Point3<f64>,
        radius_mm: f64,
        appearance: Appearance,
    ) -> Result<ItemId, SceneError> {
        Self::check_opacity(name, &appearance)?;
        if !finite_point(&position_mm) || !radius_mm.is_finite() {
            return Err(SceneError::NonFinite {
                kind: ItemKind::Landmark,
                item: name.to_owned(),
                what: "position",
            });
        }
        let mut builder = MeshBuilder::new();
        // A landmark is a few millimetres: 12 x 8 is round at any size it is seen at.
        builder.resolution(12, 8).sphere(position_mm, radius_mm);
        Ok(self.push(SceneItem {
            name: name.to_owned(),
            kind: ItemKind::Landmark,
            anchor: Anchor::Image,
            appearance,
            mesh: builder.build(),
            trajectory: None,
            polyline_mm: None,
        }))
    }

    /// Replaces the planned points (every earlier one removed) with a sphere per point of
    /// `lists`, in image space (placed by the registration like the landmarks), named
    /// `PROPOSAL/POINT`. A point that cannot be drawn (not finite) is left out and its error
    /// returned; the others are drawn.
    pub fn set_planned_points(&mut self, lists: &[PlannedPointList]) -> Vec<SceneError> {
        let kept: Vec<bool> = self
            .items
            .iter()
            .map(|item| item.kind != ItemKind::PlannedPoint)
            .collect();
        let mut keep = kept.iter();
        self.ids.retain(|_| keep.next().copied().unwrap_or(true));
        let mut keep = kept.iter();
        self.items.retain(|_| keep.next().copied().unwrap_or(true));
        self.planned_points.clear();
        self.revision += 1;
        let mut errors = Vec::new();
        for list in lists {
            for point in &list.points {
                let name = format!("{}/{}", list.proposal_id, point.name);
                let added = self.add_landmark(
                    &name,
                    point.position_image_mm,
                    PLANNED_POINT_RADIUS_MM,
                    Appearance::unlit(PLANNED_POINT_COLOUR),
                );
                match added {
                    Ok(id) => {
                        if let Some(index) = self.ids.iter().position(|i| *i == id) {
                            self.items[index].kind = ItemKind::PlannedPoint;
                        }
                        self.planned_points.push((name, point.position_image_mm));
                    }
                    Err(e) => errors.push(e),
                }
            }
        }
        errors
    }

    /// The planned points drawn (item name, position in image space, mm), in list order.
    pub fn planned_points(&self) -> &[(String, Point3<f64>)] {
        &self.planned_points
    }

    /// Adds a planned trajectory in image space: a tube from entry to exit and a guide disk
    /// (perpendicular to it) at each fraction of its length.
    ///
    /// # Errors
    /// [`SceneError::NonFinite`], [`SceneError::Degenerate`] for coinciding ends,
    /// [`SceneError::Opacity`].
    pub fn add_trajectory(
        &mut self,
        name: &str,
        entry_mm: Point3<f64>,
        exit_mm: Point3<f64>,
        guide_disks: &[f64],
        appearance: Appearance,
    ) -> Result<ItemId, SceneError> {
        Self::check_opacity(name, &appearance)?;
        let non_finite = |what| SceneError::NonFinite {
            kind: ItemKind::Trajectory,
            item: name.to_owned(),
            what,
        };
        if !finite_point(&entry_mm) || !finite_point(&exit_mm) {
            return Err(non_finite("entry or exit"));
        }
        if !guide_disks.iter().all(|f| f.is_finite()) {
            return Err(non_finite("guide disk fraction"));
        }
        let Some(axis) = Unit::try_new(exit_mm - entry_mm, 1e-6) else {
            return Err(SceneError::Degenerate {
                kind: ItemKind::Trajectory,
                item: name.to_owned(),
                reason: "entry and exit coincide",
            });
        };
        let mut builder = MeshBuilder::new();
        builder.tube(entry_mm, exit_mm, TRAJECTORY_RADIUS_MM);
        for &fraction in guide_disks {
            builder.disk(
                entry_mm + (exit_mm - entry_mm) * fraction,
                &axis,
                GUIDE_DISK_RADIUS_MM,
                GUIDE_DISK_THICKNESS_MM,
            );
        }
        Ok(self.push(SceneItem {
            name: name.to_owned(),
            kind: ItemKind::Trajectory,
            anchor: Anchor::Image,
            appearance,
            mesh: builder.build(),
            trajectory: Some(GuidanceTrajectory { entry_mm, exit_mm }),
            polyline_mm: None,
        }))
    }

    /// Adds a planned incision line (a polyline on the skin, image space) drawn as a thin,
    /// depth-tested tube.
    ///
    /// # Errors
    /// [`SceneError::NonFinite`], [`SceneError::Degenerate`] for fewer than two points,
    /// [`SceneError::Opacity`].
    pub fn add_incision(
        &mut self,
        name: &str,
        points_mm: &[Point3<f64>],
        appearance: Appearance,
    ) -> Result<ItemId, SceneError> {
        Self::check_opacity(name, &appearance)?;
        if !points_mm.iter().all(finite_point) {
            return Err(SceneError::NonFinite {
                kind: ItemKind::Incision,
                item: name.to_owned(),
                what: "point",
            });
        }
        if points_mm.len() < 2 {
            return Err(SceneError::Degenerate {
                kind: ItemKind::Incision,
                item: name.to_owned(),
                reason: "an incision line needs at least two points",
            });
        }
        let mut builder = MeshBuilder::new();
        builder.polyline(points_mm, INCISION_RADIUS_MM);
        Ok(self.push(SceneItem {
            name: name.to_owned(),
            kind: ItemKind::Incision,
            anchor: Anchor::Image,
            appearance,
            mesh: builder.build(),
            trajectory: None,
            polyline_mm: Some(points_mm.to_vec()),
        }))
    }

    /// The items with their ids, in insertion order.
    pub fn items(&self) -> impl Iterator<Item = (ItemId, &SceneItem)> {
        self.ids.iter().copied().zip(self.items.iter())
    }

    /// The item with this id.
    pub fn item(&self, id: ItemId) -> Option<&SceneItem> {
        self.ids
            .iter()
            .position(|&i| i == id)
            .and_then(|index| self.items.get(index))
    }

    /// The first item of this kind and name.
    pub fn find(&self, kind: ItemKind, name: &str) -> Option<ItemId> {
        self.items()
            .find(|(_, item)| item.kind == kind && item.name == name)
            .map(|(id, _)| id)
    }

    fn item_mut(&mut self, id: ItemId) -> Result<&mut SceneItem, SceneError> {
        let index = self
            .ids
            .iter()
            .position(|&i| i == id)
            .ok_or(SceneError::UnknownItem { id })?;
        self.items
            .get_mut(index)
            .ok_or(SceneError::UnknownItem { id })
    }

    /// Replaces an item's appearance; the next rendered frame shows it.
    ///
    /// # Errors
    /// [`SceneError::UnknownItem`], [`SceneError::Opacity`].
    pub fn set_appearance(&mut self, id: ItemId, appearance: Appearance) -> Result<(), SceneError> {
        let item = self.item_mut(id)?;
        Self::check_opacity(&item.name, &appearance)?;
        item.appearance = appearance;
        self.revision += 1;
        Ok(())
    }

    /// Changes one part of an item's appearance.
    ///
    /// # Errors
    /// As [`SceneState::set_appearance`].
    pub fn update_appearance(
        &mut self,
        id: ItemId,
        change: impl FnOnce(&mut Appearance),
    ) -> Result<(), SceneError> {
        let mut appearance = self
            .item(id)
            .ok_or(SceneError::UnknownItem { id })?
            .appearance;
        change(&mut appearance);
        self.set_appearance(id, appearance)
    }

    /// Guide to this trajectory (else to the one nearest the tip's axis).
    ///
    /// # Errors
    /// [`SceneError::UnknownItem`] if it is not a trajectory of this scene.
    pub fn set_active_trajectory(&mut self, id: Option<ItemId>) -> Result<(), SceneError> {
        if let Some(id) = id {
            if self.item(id).and_then(|i| i.trajectory).is_none() {
                return Err(SceneError::UnknownItem { id });
            }
        }
        self.active_trajectory = id;
        self.revision += 1;
        Ok(())
    }

    /// The guidance tolerance.
    pub fn tolerance(&self) -> GuidanceTolerance {
        self.tolerance
    }

    /// Sets the guidance tolerance.
    pub fn set_tolerance(&mut self, tolerance: GuidanceTolerance) {
        self.tolerance = tolerance;
        self.revision += 1;
    }

    /// Applies a tracking update: each body's and tool's state and pose, and the registration.
    /// Bodies and tools the scene does not know are added (bodies with a hold policy, tools
    /// without a shaft), so nothing the server reports is hidden. Non-finite poses are treated
    /// as absent.
    pub fn apply_update(&mut self, update: &TrackingUpdate) {
        for body in &update.bodies {
            let status = self
                .bodies
                .entry(body.body_id.clone())
                .or_insert_with(|| BodyStatus {
                    name: body.body_id.clone(),
                    kind: "unknown",
                    policy: TrackingPolicy::Hold,
                    state: body.state,
                    hmd_from_body: None,
                });
            status.state = body.state;
            status.hmd_from_body = body.hmd_from_body.filter(finite_pose);
        }
        for tool in &update.tools {
            let status = self
                .tools
                .entry(tool.tool_id.clone())
                .or_insert_with(|| ToolStatus {
                    name: tool.tool_id.clone(),
                    body: tool.body_id.clone(),
                    shaft_known: false,
                    state: tool.state,
                    hmd_from_tip: None,
                });
            status.state = tool.state;
            status.hmd_from_tip = tool.hmd_from_tip.filter(finite_pose);
        }
        self.hmd_from_image = update.hmd_from_image.filter(finite_pose);
        self.revision += 1;
    }

    /// The registration, if any.
    pub fn hmd_from_image(&self) -> Option<Isometry3<f64>> {
        self.hmd_from_image
    }

    /// The trajectory guidance is given to (`None`: the visible one nearest each tool).
    pub fn active_trajectory(&self) -> Option<ItemId> {
        self.active_trajectory
    }

    /// The body the registration is held to (the patient reference), if the scene has one.
    pub fn image_body(&self) -> Option<&str> {
        self.image_body.as_deref()
    }

    /// Every body's status, by name.
    pub fn bodies(&self) -> impl Iterator<Item = &BodyStatus> {
        self.bodies.values()
    }

    /// One body's status.
    pub fn body(&self, name: &str) -> Option<&BodyStatus> {
        self.bodies.get(name)
    }

    /// Every tool's status, by name.
    pub fn tools(&self) -> impl Iterator<Item = &ToolStatus> {
        self.tools.values()
    }

    /// Where an anchor is now, or `None` when its pose is unknown (unregistered, lost).
    pub fn hmd_from_anchor(&self, anchor: &Anchor) -> Option<Isometry3<f64>> {
        match anchor {
            Anchor::Image => self.hmd_from_image,
            Anchor::Tip { tool } => self.tools.get(tool).and_then(|t| t.hmd_from_tip),
            Anchor::Body { body } => self.bodies.get(body).and_then(|b| b.hmd_from_body),
            Anchor::World { hmd_from_item } => Some(*hmd_from_item),
        }
    }

    /// The appearance an item is drawn with now: its own, except that a tool extension whose
    /// tool is held (extended) turns amber, so the state shows at the tool itself.
    pub fn display_appearance(&self, item: &SceneItem) -> Appearance {
        if let (ItemKind::ToolExtension, Anchor::Tip { tool }) = (item.kind, &item.anchor) {
            if matches!(
                self.tools.get(tool).map(|t| t.state),
                Some(TrackingState::Extended { .. })
            ) {
                return Appearance {
                    colour: HELD_COLOUR,
                    ..item.appearance
                };
            }
        }
        item.appearance
    }

    fn held(&self, body: &str) -> Option<HeldBody> {
        match self.bodies.get(body)?.state {
            TrackingState::Extended { age_s } => Some(HeldBody {
                body: body.to_owned(),
                age_s,
            }),
            _ => None,
        }
    }

    /// Guidance for every tool with a known tip pose: figures for the active trajectory (or the
    /// visible one nearest the tip's axis), the nearest visible incision line, the verdicts, and
    /// the held bodies it relies on.
    pub fn guidance(&self) -> Vec<ToolGuidance> {
        let mut out = Vec::new();
        for tool in self.tools.values() {
            let Some(hmd_from_tip) = tool.hmd_from_tip else {
                continue;
            };
            let tip_hmd_mm = hmd_from_tip * Point3::origin();
            let shaft_hmd = hmd_from_tip * Vector3::z();
            let mut trajectory: Option<(String, TrajectoryGuidance)> = None;
            let mut incision: Option<(String, PolylineDistance)> = None;
            if let Some(hmd_from_image) = self.hmd_from_image {
                for (id, item) in self.items() {
                    if !item.appearance.visible {
                        continue;
                    }
                    if let Some(planned) = item.trajectory {
                        if self.active_trajectory.is_some_and(|a| a != id) {
                            continue;
                        }
                        let in_hmd = GuidanceTrajectory {
                            entry_mm: hmd_from_image * planned.entry_mm,
                            exit_mm: hmd_from_image * planned.exit_mm,
                        };
                        if let Ok(figures) =
                            guidance::trajectory_guidance(&tip_hmd_mm, &shaft_hmd, &in_hmd)
                        {
                            let better = trajectory.as_ref().is_none_or(|(_, best)| {
                                figures.distance_from_axis_mm < best.distance_from_axis_mm
                            });
                            if better {
                                trajectory = Some((item.name.clone(), figures));
                            }
                        }
                    }
                    if let Some(points) = &item.polyline_mm {
                        let in_hmd: Vec<Point3<f64>> =
                            points.iter().map(|p| hmd_from_image * p).collect();
                        if let Ok(distance) = guidance::distance_to_polyline(&tip_hmd_mm, &in_hmd) {
                            let better = incision
                                .as_ref()
                                .is_none_or(|(_, best)| distance.distance_mm < best.distance_mm);
                            if better {
                                incision = Some((item.name.clone(), distance));
                            }
                        }
                    }
                }
            }
            let mut held: Vec<HeldBody> = self.held(&tool.body).into_iter().collect();
            if trajectory.is_some() || incision.is_some() {
                if let Some(image_body) = &self.image_body {
                    held.extend(self.held(image_body));
                }
            }
            let distance_verdict = trajectory
                .as_ref()
                .map(|(_, g)| Verdict::of(g.distance_from_axis_mm, self.tolerance.distance_mm))
                .or_else(|| {
                    incision
                        .as_ref()
                        .map(|(_, d)| Verdict::of(d.distance_mm, self.tolerance.distance_mm))
                });
            let angle_verdict = trajectory
                .as_ref()
                .filter(|_| tool.shaft_known)
                .map(|(_, g)| Verdict::of(g.angle_to_trajectory_deg, self.tolerance.angle_deg));
            out.push(ToolGuidance {
                tool: tool.name.clone(),
                tip_hmd_mm,
                trajectory,
                distance_verdict,
                angle_verdict,
                incision,
                held,
            });
        }
        out
    }
}
