//! A simulated headset's world for the desktop window: the phantom (the application's models in
//! neutral grey at their true pose), each body's printed markers as white squares, a moving tool
//! with its shaft, a head moving round the phantom, and the server's answers with a small,
//! deliberate registration error, so a person can judge by eye how the overlay sits on the
//! world. The tool's marker is hidden for a while every cycle, so extended and lost states and
//! the held-pose warning show.
//!
//! Pure: everything is a function of the time `t_s`.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use surgnav_config::mesh::TriangleMesh;
use surgnav_config::{Application, Colour, Material};
use surgnav_core::update::{BodyUpdate, PoseQuality, ToolUpdate, TrackingState, TrackingUpdate};

use crate::display::HeadPose;
use crate::scene::{Anchor, Appearance, ItemKind, SceneError, SceneState};

/// Kind of the bodies that carry the simulated world (hidden from the status list).
pub const SIMULATED_KIND: &str = "simulated";
/// Where the phantom sits in front of the starting head (mm).
const PHANTOM_DISTANCE_MM: f64 = 650.0;
/// Length of a cycle of the scripted motion (s).
const CYCLE_S: f64 = 12.0;
/// The tool's marker is hidden in this part of the cycle (s): first extended, then lost.
const HIDDEN_S: std::ops::Range<f64> = 8.0..9.0;
/// Server answers per second.
pub const UPDATE_HZ: f64 = 30.0;

/// The scripted world.
#[derive(Debug, Clone)]
pub struct SimulatedWorld {
    hmd_from_image_true: Isometry3<f64>,
    registration_error: Isometry3<f64>,
    trajectory: Option<(Point3<f64>, Point3<f64>)>,
    tool: Option<(String, String)>,
    reference: Option<String>,
}

fn box_mesh(half_mm: Vector3<f64>) -> TriangleMesh {
    let c = |x: f64, y: f64, z: f64| Point3::new(x * half_mm.x, y * half_mm.y, z * half_mm.z);
    TriangleMesh {
        positions_mm: vec![
            c(-1.0, -1.0, -1.0),
            c(1.0, -1.0, -1.0),
            c(1.0, 1.0, -1.0),
            c(-1.0, 1.0, -1.0),
            c(-1.0, -1.0, 1.0),
            c(1.0, -1.0, 1.0),
            c(1.0, 1.0, 1.0),
            c(-1.0, 1.0, 1.0),
        ],
        triangles: vec![
            [0, 2, 1],
            [0, 3, 2],
            [4, 5, 6],
            [4, 6, 7],
            [0, 1, 5],
            [0, 5, 4],
            [2, 3, 7],
            [2, 7, 6],
            [1, 2, 6],
            [1, 6, 5],
            [0, 4, 7],
            [0, 7, 3],
        ],
    }
}

fn sim_body(name: &str) -> String {
    format!("sim:{name}")
}

impl SimulatedWorld {
    /// The world of `app`, with its items added to `scene` (anchored to simulated bodies).
    ///
    /// # Errors
    /// [`SceneError`] if a model mesh is unusable (it is left out of the world).
    pub fn new(app: &Application, scene: &mut SceneState) -> Result<Self, SceneError> {
        let hmd_from_image_true = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, PHANTOM_DISTANCE_MM),
            // Image LPS superior (+z) up in the headset's view (−y), the face (anterior, −y)
            // towards the viewer (−z).
            UnitQuaternion::from_euler_angles(std::f64::consts::FRAC_PI_2, 0.0, 0.0),
        );
        let grey = Appearance {
            colour: Colour {
                r: 150,
                g: 150,
                b: 150,
            },
            opacity: 1.0,
            material: Material::Opaque,
            visible: true,
        };
        scene.add_body(
            &sim_body("phantom"),
            SIMULATED_KIND,
            surgnav_config::TrackingPolicy::Hold,
        );
        // The phantom's outer model only (the first); inner structures are not visible on a
        // real phantom either.
        if let Some(model) = app.models.first() {
            scene.add_mesh(
                &format!("phantom {}", model.name),
                ItemKind::World,
                Anchor::Body {
                    body: sim_body("phantom"),
                },
                &model.mesh,
                grey,
            )?;
        }
        for body in &app.bodies {
            scene.add_body(
                &sim_body(&body.name),
                SIMULATED_KIND,
                surgnav_config::TrackingPolicy::Hold,
            );
            for mounted in &body.markers {
                let half = mounted.marker.edge_mm / 2.0;
                let mut mesh = box_mesh(Vector3::new(half, half, 0.5));
                for p in &mut mesh.positions_mm {
                    *p = mounted.body_from_marker * *p;
                }
                scene.add_mesh(
                    &format!("marker {}", mounted.marker.name),
                    ItemKind::World,
                    Anchor::Body {
                        body: sim_body(&body.name),
                    },
                    &mesh,
                    Appearance::opaque(Colour {
                        r: 235,
                        g: 235,
                        b: 235,
                    }),
                )?;
            }
        }
        let tool = app.tools.first().map(|t| (t.name.clone(), t.body.clone()));
        if let Some((tool_name, _)) = &tool {
            // The real shaft: 120 mm of steel behind the tip (the extension continues in front).
            let mut shaft = box_mesh(Vector3::new(1.5, 1.5, 60.0));
            for p in &mut shaft.positions_mm {
                *p += Vector3::new(0.0, 0.0, 60.0);
            }
            scene.add_body(
                &sim_body(&format!("{tool_name} tip")),
                SIMULATED_KIND,
                surgnav_config::TrackingPolicy::Hold,
            );
            scene.add_mesh(
                &format!("shaft {tool_name}"),
                ItemKind::World,
                Anchor::Body {
                    body: sim_body(&format!("{tool_name} tip")),
                },
                &shaft,
                grey,
            )?;
        }
        Ok(Self {
            hmd_from_image_true,
            // 1.5 mm and 0.6°: what a good registration leaves, visible when one looks closely.
            registration_error: Isometry3::from_parts(
                Translation3::new(1.5, 0.0, 0.0),
                UnitQuaternion::from_euler_angles(0.0, 0.6f64.to_radians(), 0.0),
            ),
            trajectory: app.trajectories.first().map(|t| (t.entry_mm, t.exit_mm)),
            tool,
            reference: app
                .bodies
                .iter()
                .find(|b| matches!(b.kind, surgnav_config::BodyKind::PatientReference))
                .map(|b| b.name.clone()),
        })
    }

    /// The head at `t_s`: swaying round the phantom, looking at it.
    pub fn head_pose(&self, t_s: f64) -> HeadPose {
        let angle = 0.35 * (t_s * 0.4).sin();
        let target = self.hmd_from_image_true.translation.vector;
        let eye = target
            + Vector3::new(angle.sin(), -0.1 * (t_s * 0.3).sin(), -angle.cos())
                * PHANTOM_DISTANCE_MM;
        let forward = (target - eye).normalize();
        // OpenCV head axes: z forward, y down (world −y is up here).
        let rotation = UnitQuaternion::face_towards(&forward, &Vector3::new(0.0, -1.0, 0.0));
        // face_towards maps +z to forward with the given up as +y; flip y and x for y down.
        let rotation =
            rotation * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI);
        HeadPose {
            time_ns: (t_s * 1e9) as i64,
            hmd_from_head: Isometry3::from_parts(Translation3::from(eye), rotation),
        }
    }

    /// The tool's true tip frame at `t_s`: advancing along the first trajectory and back, slightly
    /// off its axis.
    fn hmd_from_tip_true(&self, t_s: f64) -> Option<Isometry3<f64>> {
        let (entry, exit) = self.trajectory?;
        let phase = (t_s % CYCLE_S) / CYCLE_S;
        let depth = (phase * std::f64::consts::TAU).sin().abs() * 1.1 - 0.3;
        let u = (exit - entry).normalize();
        let side = u
            .cross(&Vector3::z())
            .try_normalize(1e-9)
            .unwrap_or_else(Vector3::x);
        let wobble = 3.0 * (t_s * 0.9).sin();
        let tip_image = entry + (exit - entry) * depth + side * wobble;
        // Tip frame: −z along the pointing direction u.
        let rotation = UnitQuaternion::rotation_between(&Vector3::z(), &(-u))
            .unwrap_or_else(UnitQuaternion::identity);
        Some(
            self.hmd_from_image_true
                * Isometry3::from_parts(Translation3::from(tip_image.coords), rotation),
        )
    }

    /// The world's true poses and the server's answer for the frame captured at `t_s`.
    pub fn update_at(&self, t_s: f64, sequence: u64) -> TrackingUpdate {
        let time_ns = (t_s * 1e9) as i64;
        let tracked = |body_id: String, pose: Isometry3<f64>| BodyUpdate {
            body_id,
            state: TrackingState::Tracked,
            hmd_from_body: Some(pose),
            quality: PoseQuality::default(),
        };
        let mut bodies = vec![tracked(sim_body("phantom"), self.hmd_from_image_true)];
        let mut tools = Vec::new();
        let reference_pose = self.hmd_from_image_true * Isometry3::translation(120.0, 0.0, 60.0);
        if let Some(reference) = &self.reference {
            bodies.push(tracked(sim_body(reference), reference_pose));
            bodies.push(tracked(reference.clone(), reference_pose));
        }
        if let (Some((tool, body)), Some(tip)) = (&self.tool, self.hmd_from_tip_true(t_s)) {
            let hmd_from_body = tip * Isometry3::translation(0.0, 0.0, 130.0);
            bodies.push(tracked(sim_body(&format!("{tool} tip")), tip));
            bodies.push(tracked(sim_body(body), hmd_from_body));
            let hidden = HIDDEN_S.contains(&(t_s % CYCLE_S));
            if hidden {
                // The server holds the last pose seen at the start of the hidden span.
                let seen_s = t_s - (t_s % CYCLE_S - HIDDEN_S.start);
                let held_tip = self.hmd_from_tip_true(seen_s).unwrap_or(tip);
                let state = TrackingState::Extended {
                    age_s: t_s - seen_s,
                };
                bodies.push(BodyUpdate {
                    body_id: body.clone(),
                    state,
                    hmd_from_body: Some(held_tip * Isometry3::translation(0.0, 0.0, 130.0)),
                    quality: PoseQuality::default(),
                });
                tools.push(ToolUpdate {
                    tool_id: tool.clone(),
                    body_id: body.clone(),
                    state,
                    hmd_from_tip: Some(held_tip),
                });
            } else {
                bodies.push(tracked(body.clone(), hmd_from_body));
                tools.push(ToolUpdate {
                    tool_id: tool.clone(),
                    body_id: body.clone(),
                    state: TrackingState::Tracked,
                    hmd_from_tip: Some(tip),
                });
            }
        }
        TrackingUpdate {
            frame_sequence: sequence,
            capture_time_ns: time_ns,
            bodies,
            tools,
            hmd_from_image: Some(self.hmd_from_image_true * self.registration_error),
            timings: Default::default(),
            frames_dropped: 0,
            server_receive_ns: time_ns,
            server_send_ns: time_ns,
            camera_world_pose: Default::default(),
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

    use super::*;

    fn world() -> (SimulatedWorld, SceneState) {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../config/examples/ventricular_catheter.toml");
        let app = surgnav_config::load(&path).unwrap();
        let mut scene = SceneState::from_application(&app);
        let world = SimulatedWorld::new(&app, &mut scene).unwrap();
        (world, scene)
    }

    #[test]
    fn the_head_looks_at_the_phantom_with_its_y_axis_down() {
        let (world, _) = world();
        for t_s in [0.0, 1.3, 4.0, 7.7] {
            let head = world.head_pose(t_s).hmd_from_head;
            let centre =
                head.inverse() * Point3::from(world.hmd_from_image_true.translation.vector);
            assert!(centre.z > 500.0, "phantom ahead: {centre:?}");
            assert!(
                centre.x.abs() < 1e-6 && centre.y.abs() < 1e-6,
                "on the view axis: {centre:?}"
            );
            // World "up" is −y; the head's +y (down in the image) points away from it.
            let down = head.rotation * Vector3::y();
            assert!(down.dot(&Vector3::new(0.0, -1.0, 0.0)) < 0.0);
        }
    }

    #[test]
    fn the_tool_is_held_while_its_marker_is_hidden() {
        let (world, _) = world();
        let state = |t_s: f64| {
            let update = world.update_at(t_s, 0);
            update.tools.first().map(|t| t.state).unwrap()
        };
        assert_eq!(state(3.0), TrackingState::Tracked);
        let TrackingState::Extended { age_s } = state(HIDDEN_S.start + 0.4) else {
            panic!("expected extended");
        };
        assert!((age_s - 0.4).abs() < 1e-9);
        assert_eq!(state(HIDDEN_S.end + 0.1), TrackingState::Tracked);
    }
}
