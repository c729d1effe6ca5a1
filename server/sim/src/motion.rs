//! Scripted motions: the camera's pose in the headset's world and each body's pose, as smooth,
//! deterministic functions of time (seconds). Nothing here draws random numbers: randomness
//! (phases, tilts) is fixed when the scene is built, so any frame can be rendered on its own.
//!
//! Tool motions are written in terms of the tool's tip and shaft: a [`ToolState`] (tip position,
//! shaft direction, spin about the shaft) becomes a pose by rotating the body's shaft onto the
//! wanted direction and then spinning about it so that the body's markers face the camera as well
//! as they can ([`tool_pose`]), plus the scripted spin. The tip is therefore exact by
//! construction: `world_from_body · tip_in_body = tip` to rounding.

use std::f64::consts::TAU;

use nalgebra::{Isometry3, Point3, Rotation3, Translation3, Unit, UnitQuaternion, Vector3};
use serde::Serialize;

/// The wearer's head: the camera's pose in the headset's world over time.
///
/// A sum of slow sinusoids (0.05–0.4 Hz: sway and looking about the field), a small roll, and
/// a physiological tremor (4–5 Hz, hundredths of a degree): smooth (C∞), bounded, and never
/// periodic over a sequence. The camera looks at `target_mm` plus a wander; +y of the world is
/// "down" for the camera's nominal pose.
#[derive(Debug, Clone, Serialize)]
pub struct HeadMotion {
    /// Nominal camera position, mm.
    pub eye_mm: Point3<f64>,
    /// Nominal point looked at, mm.
    pub target_mm: Point3<f64>,
    /// Head sway amplitude, mm (0 holds the head still).
    pub sway_mm: f64,
    /// Look-around amplitude, degrees.
    pub look_deg: f64,
    /// Tremor amplitude, degrees.
    pub tremor_deg: f64,
    /// Phases of the sinusoids, radians.
    pub phases: [f64; 12],
}

impl HeadMotion {
    /// Sway (x, y, z): (frequency Hz, relative amplitude) pairs.
    const SWAY: [[(f64, f64); 2]; 3] = [
        [(0.11, 0.6), (0.37, 0.4)],
        [(0.07, 0.6), (0.29, 0.4)],
        [(0.05, 0.3), (0.23, 0.2)],
    ];

    /// A head that does not move: the camera at the world's origin, looking along +z at
    /// `distance_mm` (the camera frame is the headset's world).
    pub fn still(distance_mm: f64) -> Self {
        Self {
            eye_mm: Point3::origin(),
            target_mm: Point3::new(0.0, 0.0, distance_mm),
            sway_mm: 0.0,
            look_deg: 0.0,
            tremor_deg: 0.0,
            phases: [0.0; 12],
        }
    }

    /// `hmd_from_camera` at `t_s`.
    pub fn hmd_from_camera(&self, t_s: f64) -> Isometry3<f64> {
        let p = &self.phases;
        let s = |f: f64, ph: f64| (TAU * f * t_s + ph).sin();
        let mut eye = self.eye_mm.coords;
        for (axis, terms) in Self::SWAY.iter().enumerate() {
            eye[axis] += self.sway_mm
                * terms
                    .iter()
                    .enumerate()
                    .map(|(k, &(f, a))| a * s(f, p[axis * 2 + k]))
                    .sum::<f64>();
        }
        let distance = (self.target_mm - self.eye_mm).norm();
        let look = distance * self.look_deg.to_radians().tan();
        let target = self.target_mm.coords
            + Vector3::new(
                look * (0.7 * s(0.09, p[6]) + 0.3 * s(0.31, p[7])),
                look * (0.7 * s(0.06, p[8]) + 0.3 * s(0.27, p[9])),
                0.0,
            );
        let roll = 0.5 * self.look_deg.to_radians() * s(0.13, p[10]);
        let tremor = self.tremor_deg.to_radians();
        let r = look_at(&eye, &target, roll)
            * UnitQuaternion::from_euler_angles(
                tremor * s(4.1, p[11]),
                tremor * s(5.3, p[0] + p[11]),
                0.0,
            );
        Isometry3::from_parts(Translation3::from(eye), r)
    }
}

/// Rotation of a camera at `eye` looking at `target` (+z forward, +y towards world +y, i.e.
/// "down"), rolled by `roll_rad` about its optical axis.
pub fn look_at(eye: &Vector3<f64>, target: &Vector3<f64>, roll_rad: f64) -> UnitQuaternion<f64> {
    let z = (target - eye)
        .try_normalize(1e-12)
        .unwrap_or_else(Vector3::z);
    let x = Vector3::y()
        .cross(&z)
        .try_normalize(1e-9)
        .unwrap_or_else(Vector3::x);
    let y = z.cross(&x);
    let r = Rotation3::from_basis_unchecked(&[x, y, z]);
    UnitQuaternion::from_rotation_matrix(&r) * UnitQuaternion::from_euler_angles(0.0, 0.0, roll_rad)
}

/// How one body moves.
#[derive(Debug, Clone, Serialize)]
pub enum Motion {
    /// Fixed in the world.
    Static(Isometry3<f64>),
    /// A hand-held tool, scripted by its tip and shaft.
    Tool(ToolMotion),
}

impl Motion {
    /// `hmd_from_body` at `t_s`.
    pub fn hmd_from_body(&self, t_s: f64) -> Isometry3<f64> {
        match self {
            Motion::Static(pose) => *pose,
            Motion::Tool(m) => m.hmd_from_body(t_s),
        }
    }

    /// The label of the segment in progress (e.g. the landmark being touched).
    pub fn label(&self, t_s: f64) -> Option<&str> {
        match self {
            Motion::Static(_) => None,
            Motion::Tool(m) => m.segment_at(t_s).and_then(|s| s.label.as_deref()),
        }
    }
}

/// Tip, shaft direction (tip towards handle) and extra spin of a tool, in the world.
#[derive(Debug, Clone, Copy)]
pub struct ToolState {
    pub tip_mm: Point3<f64>,
    pub axis: Unit<Vector3<f64>>,
    pub spin_rad: f64,
}

/// A tool's scripted motion: consecutive segments, each a function of time.
#[derive(Debug, Clone, Serialize)]
pub struct ToolMotion {
    /// Tool tip in the body frame, mm (the true one, whatever the configuration says).
    pub tip_in_body_mm: Vector3<f64>,
    /// Shaft direction in the body frame, from the tip towards the handle.
    pub shaft_in_body: Unit<Vector3<f64>>,
    /// Mean outward normal of the body's markers, body frame.
    pub normal_in_body: Unit<Vector3<f64>>,
    /// Direction from the work area towards the camera, world frame.
    pub toward_camera: Unit<Vector3<f64>>,
    /// In time order; before the first and after the last, the nearest end holds.
    pub segments: Vec<Segment>,
}

/// One piece of a tool motion.
#[derive(Debug, Clone, Serialize)]
pub struct Segment {
    pub start_s: f64,
    pub end_s: f64,
    /// Shown in the ground truth while the segment runs (e.g. a landmark name).
    pub label: Option<String>,
    pub kind: SegmentKind,
}

/// What a segment does.
#[derive(Debug, Clone, Serialize)]
pub enum SegmentKind {
    /// Tip fixed at `tip_mm`; the shaft circles a cone of half-angle `cone_deg` (varying by
    /// ±20 %) about `axis` once per `period_s`, and spins by up to ±`spin_deg`.
    Hold {
        tip_mm: Point3<f64>,
        axis: Unit<Vector3<f64>>,
        cone_deg: f64,
        spin_deg: f64,
        period_s: f64,
        phase: f64,
    },
    /// From the end state of the previous segment to the start state of the next one, along a
    /// smooth (smoothstep) path lifted by `lift_mm` at mid-way along `lift_direction`.
    Transit {
        lift_mm: f64,
        lift_direction: Unit<Vector3<f64>>,
    },
    /// Tip from `from_mm` to `to_mm` (smoothstep in time), shaft along `axis`, with a hand
    /// tremor of amplitude `tremor_mm` perpendicular to the line (2–6 Hz).
    Line {
        from_mm: Point3<f64>,
        to_mm: Point3<f64>,
        axis: Unit<Vector3<f64>>,
        tremor_mm: f64,
        phase: f64,
    },
}

fn smoothstep(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * (3.0 - 2.0 * s)
}

/// Two unit vectors perpendicular to `a` and to each other.
fn perpendiculars(a: &Unit<Vector3<f64>>) -> (Vector3<f64>, Vector3<f64>) {
    let helper = if a.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let e1 = a.cross(&helper).normalize();
    let e2 = a.cross(&e1);
    (e1, e2)
}

impl ToolMotion {
    fn segment_index(&self, t_s: f64) -> Option<usize> {
        if self.segments.is_empty() {
            return None;
        }
        Some(
            self.segments
                .iter()
                .position(|s| t_s < s.end_s)
                .unwrap_or(self.segments.len() - 1),
        )
    }

    fn segment_at(&self, t_s: f64) -> Option<&Segment> {
        self.segments.get(self.segment_index(t_s)?)
    }

    /// The tool's state at `t_s`.
    pub fn state(&self, t_s: f64) -> Option<ToolState> {
        let i = self.segment_index(t_s)?;
        self.state_in(i, t_s)
    }

    fn state_in(&self, i: usize, t_s: f64) -> Option<ToolState> {
        let seg = self.segments.get(i)?;
        let t = t_s.clamp(seg.start_s, seg.end_s);
        match &seg.kind {
            SegmentKind::Hold {
                tip_mm,
                axis,
                cone_deg,
                spin_deg,
                period_s,
                phase,
            } => {
                let w = TAU / period_s.max(1e-3);
                let (e1, e2) = perpendiculars(axis);
                let around = w * t + phase;
                let u = Unit::new_normalize(e1 * around.cos() + e2 * around.sin());
                let angle = cone_deg.to_radians() * (0.8 + 0.2 * (w / 2.3 * t + 2.0 * phase).sin());
                let tilted = UnitQuaternion::from_axis_angle(&u, angle) * *axis;
                Some(ToolState {
                    tip_mm: *tip_mm,
                    axis: tilted,
                    spin_rad: spin_deg.to_radians() * (w / 1.7 * t + phase).sin(),
                })
            }
            SegmentKind::Transit {
                lift_mm,
                lift_direction,
            } => {
                let before = i.checked_sub(1).and_then(|j| {
                    let s = self.segments.get(j)?;
                    self.state_in(j, s.end_s)
                });
                let after = self
                    .segments
                    .get(i + 1)
                    .and_then(|s| self.state_in(i + 1, s.start_s));
                let (a, b) = match (before, after) {
                    (Some(a), Some(b)) => (a, b),
                    (Some(a), None) => (a, a),
                    (None, Some(b)) => (b, b),
                    (None, None) => return None,
                };
                let span = (seg.end_s - seg.start_s).max(1e-9);
                let s = smoothstep((t - seg.start_s) / span);
                let lift = lift_mm * (std::f64::consts::PI * s).sin();
                let tip = a.tip_mm + (b.tip_mm - a.tip_mm) * s + lift_direction.into_inner() * lift;
                let turn = UnitQuaternion::rotation_between(&a.axis, &b.axis)
                    .unwrap_or_else(UnitQuaternion::identity);
                let axis = UnitQuaternion::identity().slerp(&turn, s) * a.axis;
                Some(ToolState {
                    tip_mm: tip,
                    axis,
                    spin_rad: a.spin_rad + (b.spin_rad - a.spin_rad) * s,
                })
            }
            SegmentKind::Line {
                from_mm,
                to_mm,
                axis,
                tremor_mm,
                phase,
            } => {
                let span = (seg.end_s - seg.start_s).max(1e-9);
                let s = smoothstep((t - seg.start_s) / span);
                let (e1, e2) = perpendiculars(axis);
                let tremor = |f: f64, k: f64| (TAU * f * t + phase * k).sin();
                let offset = e1 * *tremor_mm * (0.7 * tremor(2.3, 1.0) + 0.3 * tremor(5.9, 2.0))
                    + e2 * *tremor_mm * (0.7 * tremor(3.1, 3.0) + 0.3 * tremor(4.7, 4.0));
                let wobble = UnitQuaternion::from_axis_angle(
                    &Unit::new_normalize(e1),
                    (0.5f64).to_radians() * tremor(1.3, 5.0),
                );
                Some(ToolState {
                    tip_mm: from_mm + (to_mm - from_mm) * s + offset,
                    axis: wobble * *axis,
                    spin_rad: 0.0,
                })
            }
        }
    }

    /// `hmd_from_body` at `t_s`.
    pub fn hmd_from_body(&self, t_s: f64) -> Isometry3<f64> {
        match self.state(t_s) {
            Some(state) => tool_pose(
                &state,
                &self.tip_in_body_mm,
                &self.shaft_in_body,
                &self.normal_in_body,
                &self.toward_camera,
            ),
            None => Isometry3::identity(),
        }
    }
}

/// The body pose that puts the tip at `state.tip_mm` and the shaft along `state.axis`, spun
/// about the shaft so that `normal_in_body` faces `toward_camera` as well as it can, then by
/// `state.spin_rad`.
pub fn tool_pose(
    state: &ToolState,
    tip_in_body: &Vector3<f64>,
    shaft_in_body: &Unit<Vector3<f64>>,
    normal_in_body: &Unit<Vector3<f64>>,
    toward_camera: &Unit<Vector3<f64>>,
) -> Isometry3<f64> {
    let align = UnitQuaternion::rotation_between(shaft_in_body, &state.axis).unwrap_or_else(|| {
        // Antiparallel: half a turn about any perpendicular.
        let (e1, _) = perpendiculars(shaft_in_body);
        UnitQuaternion::from_axis_angle(&Unit::new_normalize(e1), std::f64::consts::PI)
    });
    let a = state.axis.into_inner();
    let n = align * normal_in_body.into_inner();
    let n_perp = n - a * a.dot(&n);
    let c_perp = toward_camera.into_inner() - a * a.dot(toward_camera);
    let best = if n_perp.norm() > 1e-9 && c_perp.norm() > 1e-9 {
        let sin = a.dot(&n_perp.cross(&c_perp));
        let cos = n_perp.dot(&c_perp);
        sin.atan2(cos)
    } else {
        0.0
    };
    let rotation = UnitQuaternion::from_axis_angle(&state.axis, best + state.spin_rad) * align;
    let translation = state.tip_mm.coords - rotation * tip_in_body;
    Isometry3::from_parts(Translation3::from(translation), rotation)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn look_at_identity_looks_along_z_with_y_down() {
        let r = look_at(&Vector3::zeros(), &Vector3::new(0.0, 0.0, 10.0), 0.0);
        assert!(r.angle() < 1e-12);
    }

    #[test]
    fn tool_pose_puts_tip_and_shaft_where_asked() {
        let state = ToolState {
            tip_mm: Point3::new(10.0, 20.0, 400.0),
            axis: Unit::new_normalize(Vector3::new(0.2, -1.0, -0.4)),
            spin_rad: 0.3,
        };
        let tip = Vector3::new(0.0, -120.0, 3.0);
        let shaft = Unit::new_normalize(Vector3::new(0.0, 1.0, 0.0));
        let pose = tool_pose(
            &state,
            &tip,
            &shaft,
            &Vector3::z_axis(),
            &-Vector3::z_axis(),
        );
        assert!((pose * Point3::from(tip) - state.tip_mm).norm() < 1e-12);
        assert!((pose.rotation * shaft.into_inner() - state.axis.into_inner()).norm() < 1e-12);
    }
}
