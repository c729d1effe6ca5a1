//! What the Unity sample of hl2ss can show of a surgnav scene, and the commands that bring its
//! scene from what it shows to what it should show. No IO.
//!
//! The sample draws primitives, 3-D text and head-locked objects, not arbitrary meshes, so:
//! trajectories are thin cylinders with their guide disks (flat cylinders), landmarks spheres,
//! the accepted planned points of a planning peer spheres of their own colour, each tool's tip a small sphere and its extension a thin cylinder, each tool's guidance
//! figures a text beside its tip facing the camera, and why the view cannot be trusted a red
//! head-locked banner. Models (meshes) are not shown; their landmarks are.
//!
//! [`SceneSync`] keeps what was sent under stable names; [`SceneSync::diff`] sends only what
//! changed, inside one display list (one Unity frame); an object that should not be seen now
//! is deactivated, not removed, so it returns without a round trip.

use std::collections::BTreeMap;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use surgnav_config::Application;
use surgnav_render::scene::{
    Appearance, EXTENSION_RADIUS_MM, GUIDE_DISK_RADIUS_MM, GUIDE_DISK_THICKNESS_MM, ItemKind,
    LANDMARK_RADIUS_MM, SceneState, TRAJECTORY_RADIUS_MM,
};

use super::umq::{Command, CommandBuffer, Primitive, TargetMode, UnityTransform};
use crate::frames::{openxr_view_from_opencv_camera, unity_pose_m};

/// Radius of the sphere drawn at a tool's tip.
pub const TIP_RADIUS_MM: f64 = 1.5;
/// Where a tool's guidance text floats: this far above its tip (world up, +y).
pub const GUIDANCE_OFFSET_MM: f64 = 40.0;
/// The banner's place in front of the eyes (Unity camera frame, metres: +z ahead).
pub const BANNER_POSITION_M: [f32; 3] = [0.0, 0.12, 1.0];
/// Font sizes (TextMeshPro units) of the guidance text and the banner.
pub const GUIDANCE_FONT_SIZE: f32 = 0.25;
pub const BANNER_FONT_SIZE: f32 = 0.35;
/// The banner's red.
pub const BANNER_RGBA: [f32; 4] = [1.0, 0.2, 0.15, 1.0];

/// How an object is placed.
#[derive(Debug, Clone, PartialEq)]
pub enum Placement {
    /// In the headset's world (mm), converted to Unity's frame when sent.
    World(Isometry3<f64>),
    /// Head-locked, in Unity's camera frame.
    HeadLocked(UnityTransform),
}

#[derive(Debug, Clone, PartialEq)]
pub enum Shape {
    /// A Unity primitive scaled by `scale` (its local units: a sphere is 1 across, a cylinder
    /// 1 across and 2 long along its local y).
    Primitive {
        primitive: Primitive,
        scale: [f32; 3],
    },
    Text {
        text: String,
        font_size: f32,
    },
}

/// One object that should be seen.
#[derive(Debug, Clone, PartialEq)]
pub struct Hologram {
    pub shape: Shape,
    pub placement: Placement,
    pub rgba: [f32; 4],
}

impl Hologram {
    fn transform(&self) -> (UnityTransform, bool) {
        let scale = match &self.shape {
            Shape::Primitive { scale, .. } => *scale,
            Shape::Text { .. } => [1.0; 3],
        };
        match &self.placement {
            Placement::World(hmd_from_object_mm) => {
                let (position_m, rotation_xyzw) = unity_pose_m(hmd_from_object_mm);
                (
                    UnityTransform {
                        position_m,
                        rotation_xyzw,
                        scale,
                    },
                    false,
                )
            }
            Placement::HeadLocked(transform) => (*transform, true),
        }
    }
}

fn rgba(appearance: &Appearance) -> [f32; 4] {
    let c = appearance.colour;
    [
        f32::from(c.r) / 255.0,
        f32::from(c.g) / 255.0,
        f32::from(c.b) / 255.0,
        appearance.opacity as f32,
    ]
}

fn mm_to_m(mm: f64) -> f32 {
    (mm / 1000.0) as f32
}

/// A cylinder from `a` to `b` (headset world, mm) `diameter_mm` across: Unity's cylinder is
/// 2 long along its local y, so its y is turned onto `b − a` and scaled by half the length.
fn segment(a: Point3<f64>, b: Point3<f64>, diameter_mm: f64) -> Option<(Isometry3<f64>, [f32; 3])> {
    let axis = b - a;
    let length_mm = axis.norm();
    if length_mm.is_nan() || length_mm <= 1e-9 {
        return None;
    }
    let rotation = UnitQuaternion::rotation_between(&Vector3::y(), &axis).unwrap_or_else(|| {
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
    });
    let centre = a + axis / 2.0;
    Some((
        Isometry3::from_parts(Translation3::from(centre.coords), rotation),
        [
            mm_to_m(diameter_mm),
            mm_to_m(length_mm / 2.0),
            mm_to_m(diameter_mm),
        ],
    ))
}

fn sphere(at: Point3<f64>, radius_mm: f64, rgba: [f32; 4]) -> Hologram {
    let d = mm_to_m(2.0 * radius_mm);
    Hologram {
        shape: Shape::Primitive {
            primitive: Primitive::Sphere,
            scale: [d; 3],
        },
        placement: Placement::World(Isometry3::from_parts(
            Translation3::from(at.coords),
            UnitQuaternion::identity(),
        )),
        rgba,
    }
}

fn cylinder(pose: Isometry3<f64>, scale: [f32; 3], rgba: [f32; 4]) -> Hologram {
    Hologram {
        shape: Shape::Primitive {
            primitive: Primitive::Cylinder,
            scale,
        },
        placement: Placement::World(pose),
        rgba,
    }
}

/// What should be seen now: `scene` as the display loop left it (aged, withdrawn where the view
/// is degraded), `application` for the geometry the scene keeps as meshes (landmark centres,
/// guide disks), the camera's pose (OpenCV frame) to turn texts towards, and the banner's
/// lines (most severe first).
pub fn holograms(
    application: &Application,
    scene: &SceneState,
    hmd_from_camera: Option<&Isometry3<f64>>,
    banner: &[String],
) -> BTreeMap<String, Hologram> {
    let mut out = BTreeMap::new();
    let visible = |kind, name: &str| {
        scene
            .find(kind, name)
            .and_then(|id| scene.item(id))
            .map(|item| scene.display_appearance(item))
            .filter(|a| a.visible)
    };
    if let Some(hmd_from_image) = scene.hmd_from_image() {
        for landmark in &application.landmarks {
            if let Some(appearance) = visible(ItemKind::Landmark, &landmark.name) {
                out.insert(
                    format!("landmark:{}", landmark.name),
                    sphere(
                        hmd_from_image * landmark.position_mm,
                        LANDMARK_RADIUS_MM,
                        rgba(&appearance),
                    ),
                );
            }
        }
        for (name, position_image_mm) in scene.planned_points() {
            if let Some(appearance) = visible(ItemKind::PlannedPoint, name) {
                out.insert(
                    format!("planned:{name}"),
                    sphere(
                        hmd_from_image * *position_image_mm,
                        surgnav_render::scene::PLANNED_POINT_RADIUS_MM,
                        rgba(&appearance),
                    ),
                );
            }
        }
        for trajectory in &application.trajectories {
            let Some(appearance) = visible(ItemKind::Trajectory, &trajectory.name) else {
                continue;
            };
            let (entry, exit) = (
                hmd_from_image * trajectory.entry_mm,
                hmd_from_image * trajectory.exit_mm,
            );
            if let Some((pose, scale)) = segment(entry, exit, 2.0 * TRAJECTORY_RADIUS_MM) {
                out.insert(
                    format!("trajectory:{}", trajectory.name),
                    cylinder(pose, scale, rgba(&appearance)),
                );
            }
            let axis = exit - entry;
            for (i, fraction) in trajectory.guide_disks.iter().enumerate() {
                let centre = entry + axis * *fraction;
                let half = axis.normalize() * GUIDE_DISK_THICKNESS_MM / 2.0;
                if let Some((pose, scale)) =
                    segment(centre - half, centre + half, 2.0 * GUIDE_DISK_RADIUS_MM)
                {
                    out.insert(
                        format!("disk:{}:{i}", trajectory.name),
                        cylinder(pose, scale, rgba(&appearance)),
                    );
                }
            }
        }
    }
    let text_rotation = hmd_from_camera
        .map(|pose| pose.rotation * openxr_view_from_opencv_camera().inverse())
        .unwrap_or_else(UnitQuaternion::identity);
    let guidance = scene.guidance();
    for tool in scene.tools() {
        let Some(hmd_from_tip) = tool.hmd_from_tip else {
            continue;
        };
        let tip = hmd_from_tip * Point3::origin();
        out.insert(
            format!("tip:{}", tool.name),
            sphere(tip, TIP_RADIUS_MM, [1.0, 1.0, 1.0, 1.0]),
        );
        if let Some(appearance) = visible(ItemKind::ToolExtension, &tool.name) {
            let end = hmd_from_tip
                * Point3::new(
                    0.0,
                    0.0,
                    -surgnav_render::scene::DEFAULT_EXTENSION_LENGTH_MM,
                );
            if let Some((pose, scale)) = segment(tip, end, 2.0 * EXTENSION_RADIUS_MM) {
                out.insert(
                    format!("extension:{}", tool.name),
                    cylinder(pose, scale, rgba(&appearance)),
                );
            }
        }
        let Some(figures) = guidance.iter().find(|g| g.tool == tool.name) else {
            continue;
        };
        let mut lines = Vec::new();
        if let Some((name, t)) = &figures.trajectory {
            lines.push(format!(
                "{name}: {:.1} mm off axis, {:.1}°, {:.1} mm to target",
                t.distance_from_axis_mm, t.angle_to_trajectory_deg, t.remaining_to_exit_mm
            ));
        }
        if let Some((name, d)) = &figures.incision {
            lines.push(format!("{name}: {:.1} mm", d.distance_mm));
        }
        for held in &figures.held {
            lines.push(format!("{} held {:.1} s", held.body, held.age_s));
        }
        if lines.is_empty() {
            continue;
        }
        let at = tip + Vector3::new(0.0, GUIDANCE_OFFSET_MM, 0.0);
        out.insert(
            format!("guidance:{}", tool.name),
            Hologram {
                shape: Shape::Text {
                    text: lines.join("\n"),
                    font_size: GUIDANCE_FONT_SIZE,
                },
                placement: Placement::World(Isometry3::from_parts(
                    Translation3::from(at.coords),
                    text_rotation,
                )),
                rgba: [1.0, 1.0, 1.0, 1.0],
            },
        );
    }
    if !banner.is_empty() {
        out.insert(
            "banner".to_owned(),
            Hologram {
                shape: Shape::Text {
                    text: banner.join("\n"),
                    font_size: BANNER_FONT_SIZE,
                },
                placement: Placement::HeadLocked(UnityTransform {
                    position_m: BANNER_POSITION_M,
                    rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
                    scale: [1.0; 3],
                }),
                rgba: BANNER_RGBA,
            },
        );
    }
    out
}

/// What was sent under one name.
#[derive(Debug, Clone, PartialEq)]
struct Sent {
    key: u32,
    hologram: Hologram,
    active: bool,
}

/// One display list and what its answers mean.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Batch {
    pub buffer: CommandBuffer,
    /// `(index of the create command's answer, name, hologram)`.
    creates: Vec<(usize, String, Hologram)>,
    /// Objects updated, shown or hidden: `(name, hologram, active)`.
    changes: Vec<(String, Hologram, bool)>,
}

impl Batch {
    pub fn is_empty(&self) -> bool {
        self.buffer.is_empty()
    }
}

/// A create that did not give a key.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SyncError {
    #[error("the Unity sample answered {actual} of {expected} commands")]
    Answers { expected: usize, actual: usize },
    #[error("the Unity sample did not create `{name}` (answer 0)")]
    NotCreated { name: String },
}

/// The Unity scene as this client made it.
#[derive(Debug, Clone, Default)]
pub struct SceneSync {
    sent: BTreeMap<String, Sent>,
}

/// Transform values closer than this are the same (f32 metres and quaternion parts: 1 µm).
const SAME: f32 = 1e-6;

fn same_transform(a: &(UnityTransform, bool), b: &(UnityTransform, bool)) -> bool {
    let close = |x: &[f32], y: &[f32]| x.iter().zip(y).all(|(p, q)| (p - q).abs() <= SAME);
    a.1 == b.1
        && close(&a.0.position_m, &b.0.position_m)
        && close(&a.0.rotation_xyzw, &b.0.rotation_xyzw)
        && close(&a.0.scale, &b.0.scale)
}

fn place(key: u32, transform: (UnityTransform, bool)) -> Command {
    if transform.1 {
        Command::SetLocalTransform {
            key,
            transform: transform.0,
        }
    } else {
        Command::SetWorldTransform {
            key,
            transform: transform.0,
        }
    }
}

fn appearance(key: u32, hologram: &Hologram) -> Command {
    match &hologram.shape {
        Shape::Text { text, font_size } => Command::SetText {
            key,
            font_size: *font_size,
            rgba: hologram.rgba,
            text: text.clone(),
        },
        Shape::Primitive { .. } => Command::SetColor {
            key,
            rgba: hologram.rgba,
        },
    }
}

impl SceneSync {
    pub fn new() -> Self {
        Self::default()
    }

    /// How many objects this client has in the Unity scene.
    pub fn len(&self) -> usize {
        self.sent.len()
    }

    pub fn is_empty(&self) -> bool {
        self.sent.is_empty()
    }

    /// The key of the object sent under `name`.
    pub fn key(&self, name: &str) -> Option<u32> {
        self.sent.get(name).map(|s| s.key)
    }

    /// The display list that makes the Unity scene show `desired`: new objects created and set
    /// up (without waiting for their keys: target mode UseLast), changed ones updated, ones not
    /// desired now deactivated. Empty when nothing changed.
    pub fn diff(&self, desired: &BTreeMap<String, Hologram>) -> Batch {
        let mut commands = Vec::new();
        let mut creates = Vec::new();
        let mut changes = Vec::new();
        for (name, hologram) in desired {
            let transform = hologram.transform();
            let kind_changed = self.sent.get(name).is_some_and(|s| {
                std::mem::discriminant(&s.hologram.shape) != std::mem::discriminant(&hologram.shape)
                    || matches!((&s.hologram.shape, &hologram.shape),
                        (Shape::Primitive { primitive: a, .. }, Shape::Primitive { primitive: b, .. }) if a != b)
            });
            match self.sent.get(name).filter(|_| !kind_changed) {
                None => {
                    if let Some(old) = self.sent.get(name) {
                        commands.push(Command::Remove(old.key));
                    }
                    // Answer index: one per command, the display list's begin first.
                    creates.push((commands.len() + 1, name.clone(), hologram.clone()));
                    commands.push(match &hologram.shape {
                        Shape::Primitive { primitive, .. } => Command::CreatePrimitive(*primitive),
                        Shape::Text { .. } => Command::CreateText,
                    });
                    commands.push(Command::SetTargetMode(TargetMode::UseLast));
                    commands.push(place(0, transform));
                    commands.push(appearance(0, hologram));
                    commands.push(Command::SetActive {
                        key: 0,
                        active: true,
                    });
                    commands.push(Command::SetTargetMode(TargetMode::UseId));
                }
                Some(sent) => {
                    let mut changed = false;
                    if !same_transform(&sent.hologram.transform(), &transform) {
                        commands.push(place(sent.key, transform));
                        changed = true;
                    }
                    if sent.hologram.rgba != hologram.rgba || sent.hologram.shape != hologram.shape
                    {
                        commands.push(appearance(sent.key, hologram));
                        changed = true;
                    }
                    if !sent.active {
                        commands.push(Command::SetActive {
                            key: sent.key,
                            active: true,
                        });
                        changed = true;
                    }
                    if changed {
                        changes.push((name.clone(), hologram.clone(), true));
                    }
                }
            }
        }
        for (name, sent) in &self.sent {
            if sent.active && !desired.contains_key(name) {
                commands.push(Command::SetActive {
                    key: sent.key,
                    active: false,
                });
                changes.push((name.clone(), sent.hologram.clone(), false));
            }
        }
        if commands.is_empty() {
            return Batch::default();
        }
        Batch {
            buffer: CommandBuffer::display_list(commands),
            creates,
            changes,
        }
    }

    /// Records what a batch did, from its answers (one per command, in order).
    pub fn commit(&mut self, batch: Batch, answers: &[u32]) -> Result<(), SyncError> {
        if answers.len() != batch.buffer.len() {
            return Err(SyncError::Answers {
                expected: batch.buffer.len(),
                actual: answers.len(),
            });
        }
        for (name, hologram, active) in batch.changes {
            if let Some(sent) = self.sent.get_mut(&name) {
                sent.hologram = hologram;
                sent.active = active;
            }
        }
        for (index, name, hologram) in batch.creates {
            let key = answers.get(index).copied().unwrap_or(0);
            if key == 0 {
                self.sent.remove(&name);
                return Err(SyncError::NotCreated { name });
            }
            self.sent.insert(
                name,
                Sent {
                    key,
                    hologram,
                    active: true,
                },
            );
        }
        Ok(())
    }

    /// Removes every object this client made (a display list), and forgets them.
    pub fn remove_all(&mut self) -> CommandBuffer {
        let keys: Vec<u32> = self.sent.values().map(|s| s.key).collect();
        self.sent.clear();
        CommandBuffer::display_list(keys.into_iter().map(Command::Remove))
    }

    /// Forgets every object (a new connection to a Unity sample that cleared its scene).
    pub fn forget(&mut self) {
        self.sent.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ball(x_mm: f64) -> Hologram {
        sphere(Point3::new(x_mm, 0.0, -500.0), 2.0, [1.0, 0.0, 0.0, 1.0])
    }

    fn desired(items: &[(&str, Hologram)]) -> BTreeMap<String, Hologram> {
        items
            .iter()
            .map(|(n, h)| ((*n).to_owned(), h.clone()))
            .collect()
    }

    /// Answers a batch as the Unity sample would: keys from `next_key` for creates, 1 else.
    fn answers(batch: &Batch, mut next_key: u32) -> Vec<u32> {
        batch
            .buffer
            .commands()
            .iter()
            .map(|c| match c {
                Command::CreatePrimitive(_) | Command::CreateText => {
                    next_key += 1;
                    next_key
                }
                _ => 1,
            })
            .collect()
    }

    #[test]
    fn accepted_planned_points_are_spheres_where_the_registration_places_them() {
        use surgnav_core::session::{PlannedPoint, PlannedPointList};
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../config/examples/ventricular_catheter.toml"
        );
        let app = surgnav_config::load(std::path::Path::new(path)).unwrap();
        let mut scene = SceneState::from_application(&app);
        let entry = Point3::new(12.0, -30.0, 45.0);
        assert!(
            scene
                .set_planned_points(&[PlannedPointList {
                    proposal_id: "proposal-1".into(),
                    proposed_by: "openigtlink 127.0.0.1:50312 (Plan)".into(),
                    points: vec![PlannedPoint {
                        name: "entry".into(),
                        group: "plan".into(),
                        position_image_mm: entry,
                    }],
                }])
                .is_empty()
        );
        let name = "planned:proposal-1/entry";
        // Not registered: not shown.
        assert!(!holograms(&app, &scene, None, &[]).contains_key(name));
        let hmd_from_image = Isometry3::from_parts(
            Translation3::new(30.0, -80.0, 450.0),
            UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1),
        );
        scene.apply_update(&surgnav_core::update::TrackingUpdate {
            frame_sequence: 1,
            capture_time_ns: 0,
            bodies: Vec::new(),
            tools: Vec::new(),
            hmd_from_image: Some(hmd_from_image),
            timings: Default::default(),
            frames_dropped: 0,
            server_receive_ns: 0,
            server_send_ns: 0,
            camera_world_pose: Default::default(),
        });
        let shown = holograms(&app, &scene, None, &[]);
        let sphere = shown.get(name).expect("the planned point is shown");
        let Placement::World(pose) = &sphere.placement else {
            panic!("{sphere:?}")
        };
        let expected = hmd_from_image * entry;
        assert!((pose.translation.vector - expected.coords).norm() < 1e-9);
        let c = surgnav_render::scene::PLANNED_POINT_COLOUR;
        assert_eq!(
            sphere.rgba[..3],
            [c.r, c.g, c.b].map(|v| f32::from(v) / 255.0)
        );
    }

    #[test]
    fn a_new_object_is_created_and_set_up_in_one_display_list() {
        let sync = SceneSync::new();
        let batch = sync.diff(&desired(&[("a", ball(0.0))]));
        let commands = batch.buffer.commands();
        assert_eq!(commands.first(), Some(&Command::BeginDisplayList));
        assert_eq!(commands.last(), Some(&Command::EndDisplayList));
        assert_eq!(commands[1], Command::CreatePrimitive(Primitive::Sphere));
        assert_eq!(commands[2], Command::SetTargetMode(TargetMode::UseLast));
        assert!(matches!(
            commands[3],
            Command::SetWorldTransform { key: 0, .. }
        ));
        assert_eq!(commands[6], Command::SetTargetMode(TargetMode::UseId));
        let mut sync = sync;
        let answers = answers(&batch, 40);
        sync.commit(batch, &answers).unwrap();
        assert_eq!(sync.key("a"), Some(41));
    }

    #[test]
    fn only_what_changed_is_sent_and_nothing_when_nothing_changed() {
        let mut sync = SceneSync::new();
        let first = desired(&[("a", ball(0.0)), ("b", ball(10.0))]);
        let batch = sync.diff(&first);
        let a = answers(&batch, 0);
        sync.commit(batch, &a).unwrap();
        assert!(sync.diff(&first).is_empty());
        let moved = desired(&[("a", ball(0.0)), ("b", ball(12.0))]);
        let batch = sync.diff(&moved);
        let key_b = sync.key("b").unwrap();
        assert_eq!(batch.buffer.len(), 3, "{:?}", batch.buffer);
        assert!(matches!(
            batch.buffer.commands()[1],
            Command::SetWorldTransform { key, .. } if key == key_b
        ));
    }

    #[test]
    fn an_object_not_desired_is_hidden_then_shown_again_without_a_new_create() {
        let mut sync = SceneSync::new();
        let both = desired(&[("a", ball(0.0))]);
        let batch = sync.diff(&both);
        let a = answers(&batch, 0);
        sync.commit(batch, &a).unwrap();
        let batch = sync.diff(&BTreeMap::new());
        assert_eq!(
            batch.buffer.commands()[1],
            Command::SetActive {
                key: 1,
                active: false
            }
        );
        let a = answers(&batch, 100);
        sync.commit(batch, &a).unwrap();
        let batch = sync.diff(&both);
        assert_eq!(
            batch.buffer.commands()[1..batch.buffer.len() - 1],
            [Command::SetActive {
                key: 1,
                active: true
            }]
        );
    }

    #[test]
    fn a_create_the_sample_refused_is_an_error_and_not_remembered() {
        let mut sync = SceneSync::new();
        let batch = sync.diff(&desired(&[("a", ball(0.0))]));
        let zeros = vec![0; batch.buffer.len()];
        assert_eq!(
            sync.commit(batch, &zeros),
            Err(SyncError::NotCreated { name: "a".into() })
        );
        assert!(sync.is_empty());
    }

    #[test]
    fn a_segment_s_cylinder_spans_its_ends() {
        let (a, b) = (
            Point3::new(10.0, 20.0, 30.0),
            Point3::new(10.0, 20.0, 130.0),
        );
        let (pose, scale) = segment(a, b, 2.0).unwrap();
        // Unity's cylinder: local y from −1 to +1, scaled by half the length (m).
        let half_mm = f64::from(scale[1]) * 1000.0;
        let top = pose * Point3::new(0.0, half_mm, 0.0);
        let bottom = pose * Point3::new(0.0, -half_mm, 0.0);
        assert!(
            (top - b).norm() < 1e-3 && (bottom - a).norm() < 1e-3,
            "{top} {bottom}"
        );
        assert!((scale[0] - 0.002).abs() < 1e-7);
    }
}
