//! The console's live 3D view: what the page draws, in the patient reference body's frame (mm),
//! so that the picture holds still while the head and the headsets move.
//!
//! Pure. Everything comes from what the hub already holds and reports through the gRPC
//! service: the registration in force (`reference_from_image`, nudges included) places the
//! application's models, planned landmarks and trajectories; the captured landmarks are the
//! session's own (`tip_in_reference_mm`); each headset's newest update gives the reference's
//! and each tool's pose in that headset's world, and the tool's tip in the reference frame is
//! `reference_from_tip = hmd_from_reference⁻¹ · hmd_from_tip` (as OpenIGTLink publishes it,
//! `igtl::table`). No headset's view is merged with another's: each headset's tool is drawn as
//! that headset sees it. A headset's own place is its camera's pose in its world for the frame
//! its newest update answers (`hmd_from_camera`, the OpenCV camera frame: +z the viewing
//! direction, +y down), `reference_from_camera = hmd_from_reference⁻¹ · hmd_from_camera`.
//!
//! The models are sent once ([`model_meshes`]), in image space; a model larger than
//! [`MAX_MODEL_TRIANGLES`] is decimated by vertex clustering ([`decimate`]).

use std::collections::{BTreeMap, HashMap, HashSet};

use nalgebra::{Isometry3, Matrix4, Point3};
use serde::Serialize;
use surgnav_config::mesh::TriangleMesh;
use surgnav_config::{Application, Colour};
use surgnav_core::session::{ActiveRegistration, LandmarkRecord};
use surgnav_core::update::TrackingState;

use super::view::LatestUpdate;

/// Length of the reference body's axes drawn at the scene's origin, mm.
pub const REFERENCE_AXIS_LENGTH_MM: f64 = 50.0;
/// Length of a tool's axis drawn from its tip towards its handle, mm.
pub const TOOL_AXIS_LENGTH_MM: f64 = 120.0;
/// Triangles a model is sent with at most: a few hundred kilobytes of JSON that a software
/// renderer (headless Chromium's SwiftShader) still draws at the push rate.
pub const MAX_MODEL_TRIANGLES: usize = 20_000;

/// A headset camera's pose in its world for one frame (`None`: the headset had lost its world
/// tracking, the pose means nothing).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraPose {
    pub frame_sequence: u64,
    pub hmd_from_camera: Option<Isometry3<f64>>,
}

/// A planned landmark placed by the registration.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlannedLandmark {
    pub name: String,
    /// One of the landmarks the registration uses (the others measure target error).
    pub register: bool,
    pub position_mm: [f64; 3],
}

/// A planned trajectory placed by the registration.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlacedTrajectory {
    pub name: String,
    /// `#rrggbb`.
    pub colour: String,
    pub entry_mm: [f64; 3],
    pub target_mm: [f64; 3],
}

/// A landmark the session captured (already in the reference frame).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CapturedLandmark {
    pub landmark_id: String,
    pub tool_id: String,
    pub device_id: String,
    pub position_mm: [f64; 3],
}

/// A tool as one headset sees it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ToolPose {
    pub device_id: String,
    pub tool_id: String,
    /// `tracked` (tool and reference seen in the frame) or `extended` (one of them held).
    pub state: &'static str,
    /// The frame the headset's update answers.
    pub frame_sequence: u64,
    pub tip_mm: [f64; 3],
    /// Unit vector from the tip towards the handle (the tip frame's +z).
    pub handle_direction: [f64; 3],
}

/// A headset's camera: where it is and where it looks.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HeadsetPose {
    pub device_id: String,
    /// The frame of the update the reference's pose comes from, and the frame of the camera
    /// pose (equal unless a newer frame arrived in between).
    pub frame_sequence: u64,
    pub camera_frame_sequence: u64,
    /// `tracked` or `extended`: how the reference was known in that update.
    pub reference_state: &'static str,
    pub position_mm: [f64; 3],
    /// Unit vectors: the viewing direction (camera +z) and the image's down (camera +y).
    pub forward: [f64; 3],
    pub down: [f64; 3],
}

/// Everything the 3D view draws, in the reference body's frame, mm.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Scene {
    pub server_unix_ms: u64,
    /// The frame everything is in (`None`: the application has no patient reference).
    pub reference_body: Option<String>,
    pub registration_id: Option<String>,
    /// The session holds it but it is not in force (restored, the case not resumed).
    pub registration_held: bool,
    /// Row-major 4x4; `None`: no registration, the models and the plan are not placed.
    pub reference_from_image: Option<[f64; 16]>,
    pub planned_landmarks: Vec<PlannedLandmark>,
    pub trajectories: Vec<PlacedTrajectory>,
    pub captured_landmarks: Vec<CapturedLandmark>,
    pub tools: Vec<ToolPose>,
    pub headsets: Vec<HeadsetPose>,
    pub reference_axis_length_mm: f64,
    pub tool_axis_length_mm: f64,
}

/// What the scene is made from.
pub struct SceneInputs<'a> {
    pub application: &'a Application,
    pub registration: Option<&'a ActiveRegistration>,
    pub registration_held: bool,
    pub landmarks: &'a [LandmarkRecord],
    /// Each headset's newest update.
    pub latest: &'a BTreeMap<String, LatestUpdate>,
    /// Each headset's newest camera pose.
    pub cameras: &'a BTreeMap<String, CameraPose>,
    pub now_ns: i64,
}

fn state_name(state: &TrackingState) -> Option<&'static str> {
    match state {
        TrackingState::Tracked => Some("tracked"),
        TrackingState::Extended { .. } => Some("extended"),
        TrackingState::Lost { .. } => None,
    }
}

/// The less certain of two states.
fn both(a: &'static str, b: &'static str) -> &'static str {
    if a == "tracked" { b } else { a }
}

fn array(p: &Point3<f64>) -> [f64; 3] {
    [p.x, p.y, p.z]
}

pub fn hex_colour(c: &Colour) -> String {
    format!("#{:02x}{:02x}{:02x}", c.r, c.g, c.b)
}

pub fn scene(inputs: &SceneInputs<'_>) -> Scene {
    let application = inputs.application;
    let reference_body = inputs
        .registration
        .map(|r| r.registration.reference_body.clone())
        .or_else(|| application.patient_reference().map(|b| b.name.clone()));
    let reference_from_image = inputs
        .registration
        .map(|r| Matrix4::from_row_slice(&r.reference_from_image));
    let place = |p: &Point3<f64>| -> Option<[f64; 3]> {
        let m = reference_from_image?;
        Some(array(&Point3::from_homogeneous(m * p.to_homogeneous())?))
    };
    let planned_landmarks = application
        .landmarks
        .iter()
        .filter_map(|l| {
            Some(PlannedLandmark {
                name: l.name.clone(),
                register: l.register,
                position_mm: place(&l.position_mm)?,
            })
        })
        .collect();
    let trajectories = application
        .trajectories
        .iter()
        .filter_map(|t| {
            Some(PlacedTrajectory {
                name: t.name.clone(),
                colour: hex_colour(&t.colour),
                entry_mm: place(&t.entry_mm)?,
                target_mm: place(&t.exit_mm)?,
            })
        })
        .collect();
    let captured_landmarks = inputs
        .landmarks
        .iter()
        .map(|l| CapturedLandmark {
            landmark_id: l.landmark_id.clone(),
            tool_id: l.tool_id.clone(),
            device_id: l.device_id.clone(),
            position_mm: l.tip_in_reference_mm,
        })
        .collect();
    let mut tools = Vec::new();
    let mut headsets = Vec::new();
    for (device_id, latest) in inputs.latest {
        let update = &latest.update;
        let Some(reference) = reference_body
            .as_ref()
            .and_then(|name| update.bodies.iter().find(|b| &b.body_id == name))
        else {
            continue;
        };
        let (Some(reference_state), Some(hmd_from_reference)) =
            (state_name(&reference.state), reference.hmd_from_body)
        else {
            continue;
        };
        let reference_from_hmd = hmd_from_reference.inverse();
        for tool in &update.tools {
            let (Some(tool_state), Some(hmd_from_tip)) =
                (state_name(&tool.state), tool.hmd_from_tip)
            else {
                continue;
            };
            let reference_from_tip = reference_from_hmd * hmd_from_tip;
            let handle = reference_from_tip.rotation * nalgebra::Vector3::z();
            tools.push(ToolPose {
                device_id: device_id.clone(),
                tool_id: tool.tool_id.clone(),
                state: both(reference_state, tool_state),
                frame_sequence: update.frame_sequence,
                tip_mm: array(&Point3::from(reference_from_tip.translation.vector)),
                handle_direction: [handle.x, handle.y, handle.z],
            });
        }
        if let Some(CameraPose {
            frame_sequence: camera_frame_sequence,
            hmd_from_camera: Some(hmd_from_camera),
        }) = inputs.cameras.get(device_id)
        {
            let reference_from_camera = reference_from_hmd * hmd_from_camera;
            let forward = reference_from_camera.rotation * nalgebra::Vector3::z();
            let down = reference_from_camera.rotation * nalgebra::Vector3::y();
            headsets.push(HeadsetPose {
                device_id: device_id.clone(),
                frame_sequence: update.frame_sequence,
                camera_frame_sequence: *camera_frame_sequence,
                reference_state,
                position_mm: array(&Point3::from(reference_from_camera.translation.vector)),
                forward: [forward.x, forward.y, forward.z],
                down: [down.x, down.y, down.z],
            });
        }
    }
    Scene {
        server_unix_ms: u64::try_from(inputs.now_ns / 1_000_000).unwrap_or(0),
        reference_body,
        registration_id: inputs
            .registration
            .map(|r| r.registration.registration_id.clone()),
        registration_held: inputs.registration.is_some() && inputs.registration_held,
        reference_from_image: inputs.registration.map(|r| r.reference_from_image),
        planned_landmarks,
        trajectories,
        captured_landmarks,
        tools,
        headsets,
        reference_axis_length_mm: REFERENCE_AXIS_LENGTH_MM,
        tool_axis_length_mm: TOOL_AXIS_LENGTH_MM,
    }
}

/// One model as the page draws it: image space (LPS, mm), vertex positions rounded to `f32`
/// for the GPU (a ten-thousandth of a millimetre at 200 mm).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModelMesh {
    pub name: String,
    pub colour: String,
    pub opacity: f64,
    /// Blended with `opacity` (else drawn opaque).
    pub transparent: bool,
    pub visible: bool,
    /// `x y z` per vertex, flat.
    pub positions_mm: Vec<f32>,
    /// Counter-clockwise triangles, three vertex indices each, flat.
    pub triangles: Vec<u32>,
    /// The triangles of the application's mesh (more than sent when it was decimated).
    pub source_triangles: usize,
}

/// Every model of `application`, each decimated to at most `max_triangles`.
pub fn model_meshes(application: &Application, max_triangles: usize) -> Vec<ModelMesh> {
    application
        .models
        .iter()
        .map(|m| {
            let mesh = decimate(&m.mesh, max_triangles);
            ModelMesh {
                name: m.name.clone(),
                colour: hex_colour(&m.colour),
                opacity: m.opacity,
                transparent: matches!(m.material, surgnav_config::Material::Transparent),
                visible: m.visible,
                positions_mm: mesh
                    .positions_mm
                    .iter()
                    .flat_map(|p| [p.x as f32, p.y as f32, p.z as f32])
                    .collect(),
                triangles: mesh.triangles.iter().flatten().copied().collect(),
                source_triangles: m.mesh.triangles.len(),
            }
        })
        .collect()
}

/// Grid resolutions tried, finest first (cells along the mesh's longest side).
const CLUSTER_RESOLUTIONS: [u32; 12] = [256, 181, 128, 90, 64, 45, 32, 22, 16, 11, 8, 4];

/// `mesh` with at most `max_triangles` triangles (unchanged when it has no more).
///
/// Vertex clustering (Rossignac & Borrel, "Multi-resolution 3D approximations for rendering
/// complex scenes", 1993): the bounding box is cut into cubic cells, every vertex in a cell is
/// replaced by the cell's mean vertex, and triangles whose corners fall in fewer than three
/// cells disappear (as do duplicates). The finest grid of [`CLUSTER_RESOLUTIONS`] that brings
/// the count under the limit is used; the coarsest if none does. It keeps the shape to within
/// a cell's diagonal and the winding of every triangle kept; it does not keep the topology
/// (thin parts may close), which a picture for orientation does not need.
pub fn decimate(mesh: &TriangleMesh, max_triangles: usize) -> TriangleMesh {
    if mesh.triangles.len() <= max_triangles || mesh.positions_mm.is_empty() {
        return mesh.clone();
    }
    let mut low = mesh.positions_mm[0];
    let mut high = low;
    for p in &mesh.positions_mm {
        low = low.inf(p);
        high = high.sup(p);
    }
    let extent = (high - low).max().max(f64::MIN_POSITIVE);
    let mut coarsest = mesh.clone();
    for resolution in CLUSTER_RESOLUTIONS {
        let cell_mm = extent / f64::from(resolution);
        let clustered = cluster(mesh, low, cell_mm);
        if clustered.triangles.len() <= max_triangles {
            return clustered;
        }
        coarsest = clustered;
    }
    coarsest
}

fn cluster(mesh: &TriangleMesh, low: Point3<f64>, cell_mm: f64) -> TriangleMesh {
    let mut cells: HashMap<[i64; 3], u32> = HashMap::new();
    let mut sums: Vec<(nalgebra::Vector3<f64>, u32)> = Vec::new();
    let new_index: Vec<u32> = mesh
        .positions_mm
        .iter()
        .map(|p| {
            let cell = ((p - low) / cell_mm).map(|c| c.floor() as i64);
            let index = *cells.entry([cell.x, cell.y, cell.z]).or_insert_with(|| {
                sums.push((nalgebra::Vector3::zeros(), 0));
                (sums.len() - 1) as u32
            });
            let (sum, count) = &mut sums[index as usize];
            *sum += p.coords;
            *count += 1;
            index
        })
        .collect();
    let mut seen = HashSet::new();
    let mut triangles = Vec::new();
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| new_index.get(i as usize).copied().unwrap_or(0));
        if a == b || b == c || a == c {
            continue;
        }
        // The same triangle, whichever corner it starts at (the winding kept).
        let key = if a < b && a < c {
            [a, b, c]
        } else if b < c {
            [b, c, a]
        } else {
            [c, a, b]
        };
        if seen.insert(key) {
            triangles.push([a, b, c]);
        }
    }
    TriangleMesh {
        positions_mm: sums
            .into_iter()
            .map(|(sum, count)| Point3::from(sum / f64::from(count.max(1))))
            .collect(),
        triangles,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};
    use surgnav_core::update::{BodyUpdate, PoseQuality, ToolUpdate, TrackingUpdate};

    /// Composing two rigid transforms and placing points: round-off only.
    const MM_TOLERANCE: f64 = 1e-9;

    fn application() -> Application {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../config/examples/ventricular_catheter.toml");
        surgnav_config::load(&path).unwrap()
    }

    fn pose(t: [f64; 3], axis: Vector3<f64>, angle: f64) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(t[0], t[1], t[2]),
            UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle),
        )
    }

    fn row_major(p: &Isometry3<f64>) -> [f64; 16] {
        let m = p.to_homogeneous();
        let mut out = [0.0; 16];
        for r in 0..4 {
            for c in 0..4 {
                out[4 * r + c] = m[(r, c)];
            }
        }
        out
    }

    fn close(a: [f64; 3], b: Point3<f64>) -> bool {
        (Point3::from(a) - b).norm() < MM_TOLERANCE
    }

    fn update(
        sequence: u64,
        hmd_from_reference: Isometry3<f64>,
        hmd_from_tip: Isometry3<f64>,
    ) -> LatestUpdate {
        LatestUpdate {
            update: TrackingUpdate {
                frame_sequence: sequence,
                capture_time_ns: 0,
                bodies: vec![BodyUpdate {
                    body_id: "head_reference".to_owned(),
                    state: TrackingState::Tracked,
                    hmd_from_body: Some(hmd_from_reference),
                    quality: PoseQuality::default(),
                }],
                tools: vec![
                    ToolUpdate {
                        tool_id: "pointer_50".to_owned(),
                        body_id: "pointer_50".to_owned(),
                        state: TrackingState::Extended { age_s: 0.1 },
                        hmd_from_tip: Some(hmd_from_tip),
                    },
                    ToolUpdate {
                        tool_id: "catheter".to_owned(),
                        body_id: "catheter".to_owned(),
                        state: TrackingState::Lost { age_s: 1.0 },
                        hmd_from_tip: None,
                    },
                ],
                hmd_from_image: None,
                timings: Default::default(),
                frames_dropped: 0,
                server_receive_ns: 0,
                server_send_ns: 0,
                camera_world_pose: Default::default(),
            },
            received_ns: 0,
            rate_hz: None,
        }
    }

    #[test]
    fn the_scene_is_in_the_reference_frame_whatever_the_headsets_world() {
        let application = application();
        let reference_from_image = pose([10.0, -20.0, 300.0], Vector3::new(1.0, 2.0, 3.0), 0.7);
        let registration: ActiveRegistration = serde_json::from_value(serde_json::json!({
            "registration": {
                "registration_id": "reg-1", "reference_body": "head_reference",
                "reference_from_image": row_major(&reference_from_image), "fre_mm": 0.5,
                "points": [], "estimated_fle_mm": 0.4, "targets": [], "accepted": true,
            },
            "reference_from_image": row_major(&reference_from_image),
            "undo": [],
        }))
        .unwrap();
        // The same patient and tool seen by two headsets with unrelated worlds.
        let reference_from_tip = pose([5.0, 60.0, -40.0], Vector3::new(0.0, 1.0, 0.2), 1.1);
        let camera_in_reference = pose([0.0, -400.0, 100.0], Vector3::new(1.0, 0.0, 0.0), -1.4);
        let worlds = [
            pose([100.0, 0.0, 0.0], Vector3::z(), 0.3),
            pose([-5.0, 900.0, 40.0], Vector3::new(1.0, -1.0, 0.5), 2.0),
        ];
        let mut latest = BTreeMap::new();
        let mut cameras = BTreeMap::new();
        for (i, hmd_from_reference) in worlds.iter().enumerate() {
            let device = format!("hl2-{i}");
            latest.insert(
                device.clone(),
                update(
                    7,
                    *hmd_from_reference,
                    hmd_from_reference * reference_from_tip,
                ),
            );
            cameras.insert(
                device,
                CameraPose {
                    frame_sequence: 7,
                    hmd_from_camera: Some(hmd_from_reference * camera_in_reference),
                },
            );
        }
        let scene = scene(&SceneInputs {
            application: &application,
            registration: Some(&registration),
            registration_held: false,
            landmarks: &[],
            latest: &latest,
            cameras: &cameras,
            now_ns: 0,
        });
        assert_eq!(scene.reference_body.as_deref(), Some("head_reference"));
        assert_eq!(scene.planned_landmarks.len(), application.landmarks.len());
        for (drawn, planned) in scene.planned_landmarks.iter().zip(&application.landmarks) {
            assert!(close(
                drawn.position_mm,
                reference_from_image * planned.position_mm
            ));
        }
        let kocher = &scene.trajectories[0];
        assert!(close(
            kocher.target_mm,
            reference_from_image * application.trajectories[0].exit_mm
        ));
        // Each headset's tool where the tool is; a lost tool is not drawn.
        assert_eq!(scene.tools.len(), 2);
        for tool in &scene.tools {
            assert_eq!(
                (tool.tool_id.as_str(), tool.state),
                ("pointer_50", "extended")
            );
            assert!(close(
                tool.tip_mm,
                Point3::from(reference_from_tip.translation.vector)
            ));
            let handle = reference_from_tip.rotation * Vector3::z();
            assert!(close(tool.handle_direction, Point3::from(handle)));
        }
        for headset in &scene.headsets {
            assert!(close(
                headset.position_mm,
                Point3::from(camera_in_reference.translation.vector)
            ));
            let forward = camera_in_reference.rotation * Vector3::z();
            assert!(close(headset.forward, Point3::from(forward)));
        }
        assert_eq!(scene.headsets.len(), 2);
    }

    #[test]
    fn without_a_registration_nothing_planned_is_placed_and_live_poses_still_are() {
        let application = application();
        let mut latest = BTreeMap::new();
        let hmd_from_reference = pose([0.0, 0.0, 500.0], Vector3::x(), 0.2);
        latest.insert(
            "hl2-a".to_owned(),
            update(3, hmd_from_reference, hmd_from_reference),
        );
        // A frame without its world pose: the headset is not drawn.
        let cameras = BTreeMap::from([(
            "hl2-a".to_owned(),
            CameraPose {
                frame_sequence: 3,
                hmd_from_camera: None,
            },
        )]);
        let scene = scene(&SceneInputs {
            application: &application,
            registration: None,
            registration_held: false,
            landmarks: &[],
            latest: &latest,
            cameras: &cameras,
            now_ns: 5_000_000,
        });
        assert!(scene.reference_from_image.is_none());
        assert!(scene.planned_landmarks.is_empty() && scene.trajectories.is_empty());
        assert_eq!(scene.tools.len(), 1);
        assert!(close(scene.tools[0].tip_mm, Point3::origin()));
        assert!(scene.headsets.is_empty());
        assert_eq!(scene.server_unix_ms, 5);
    }

    /// A sphere of `rings x segments` quads, radius `r`.
    fn sphere(r: f64, rings: u32, segments: u32) -> TriangleMesh {
        let mut positions_mm = Vec::new();
        for i in 0..=rings {
            let theta = std::f64::consts::PI * f64::from(i) / f64::from(rings);
            for j in 0..segments {
                let phi = 2.0 * std::f64::consts::PI * f64::from(j) / f64::from(segments);
                positions_mm.push(Point3::new(
                    r * theta.sin() * phi.cos(),
                    r * theta.sin() * phi.sin(),
                    r * theta.cos(),
                ));
            }
        }
        let mut triangles = Vec::new();
        for i in 0..rings {
            for j in 0..segments {
                let a = i * segments + j;
                let b = i * segments + (j + 1) % segments;
                let (c, d) = (a + segments, b + segments);
                triangles.push([a, c, b]);
                triangles.push([b, c, d]);
            }
        }
        TriangleMesh {
            positions_mm,
            triangles,
        }
    }

    #[test]
    fn a_large_mesh_is_decimated_under_the_limit_and_keeps_its_shape() {
        let radius_mm = 100.0;
        let fine = sphere(radius_mm, 300, 300);
        assert!(fine.triangles.len() > 150_000);
        let coarse = decimate(&fine, MAX_MODEL_TRIANGLES);
        assert!(coarse.triangles.len() <= MAX_MODEL_TRIANGLES);
        assert!(
            coarse.triangles.len() > MAX_MODEL_TRIANGLES / 10,
            "{}",
            coarse.triangles.len()
        );
        coarse.validate().unwrap();
        // Every vertex within a cell's diagonal of the sphere (the finest grid that fits is
        // at most 2 * 200 mm / 90 ≈ 4.4 mm a cell).
        let cell_diagonal_mm = (2.0 * radius_mm / 90.0) * 3f64.sqrt();
        for p in &coarse.positions_mm {
            assert!(
                (p.coords.norm() - radius_mm).abs() < cell_diagonal_mm,
                "{p}"
            );
        }
        // The winding is kept: normals still point out.
        let outward = coarse
            .triangles
            .iter()
            .filter(|t| {
                let [a, b, c] = t.map(|i| coarse.positions_mm[i as usize]);
                (b - a)
                    .cross(&(c - a))
                    .dot(&(a.coords + b.coords + c.coords))
                    > 0.0
            })
            .count();
        assert!(
            outward as f64 > 0.99 * coarse.triangles.len() as f64,
            "{outward}"
        );
        // A mesh within the limit is sent as it is.
        let small = sphere(radius_mm, 10, 10);
        assert_eq!(decimate(&small, MAX_MODEL_TRIANGLES), small);
    }

    #[test]
    fn the_models_are_sent_in_image_space_with_their_look() {
        let application = application();
        let meshes = model_meshes(&application, MAX_MODEL_TRIANGLES);
        assert_eq!(meshes.len(), application.models.len());
        for (sent, model) in meshes.iter().zip(&application.models) {
            assert_eq!(sent.positions_mm.len(), 3 * model.mesh.positions_mm.len());
            assert_eq!(sent.triangles.len(), 3 * model.mesh.triangles.len());
            assert_eq!(sent.colour, hex_colour(&model.colour));
            let first = model.mesh.positions_mm[0];
            assert!((f64::from(sent.positions_mm[0]) - first.x).abs() < 1e-4);
        }
        assert!(meshes.iter().any(|m| m.name == "skin" && m.transparent));
    }
}
