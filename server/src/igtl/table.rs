//! What is published, computed from the session's tracking updates: each transform's
//! latest value and PLUS status, relative to the patient reference (mm).
//!
//! Pure: updates and the server time come in as arguments. Every headset sees the bodies in
//! its own world; the reference-relative transform it measures is
//! `reference_from_body = hmd_from_reference⁻¹ · hmd_from_body`, the same in every world.
//! When several headsets measure one transform, the best status wins (OK over OUT_OF_VIEW
//! over MISSING), then the freshest. The tip calibration (`StylusTipToStylus`) is the
//! pipeline's own `hmd_from_body⁻¹ · hmd_from_tip`, so it is exactly the tip drawn.
//!
//! `ImageToReference` maps the image's RAS coordinates (what 3D Slicer shows for a model it
//! loaded) to the reference: surgnav's image space is LPS, so the published matrix is
//! `reference_from_image_lps · lps_from_ras` ([`lps_from_ras`]); a model loaded in Slicer and
//! put under it lands where the headsets draw it.
//!
//! Status, as PLUS names it: both frames tracked in the frame → `OK`; one held from an
//! earlier frame (extended tracking) → `OUT_OF_VIEW`, with the held pose; one lost, or no
//! update for [`STALE_NS`] → `MISSING`, with the last value known (identity if none).

use std::collections::BTreeMap;

use nalgebra::Isometry3;
use surgnav_core::update::{TrackingState, TrackingUpdate};
use surgnav_igtl::Transform;

use super::names::Names;

/// A transform not refreshed for this long is MISSING: the headsets' silence cap.
pub const STALE_NS: i64 = 1_000_000_000;

/// The change of coordinates between the image's RAS and LPS, a half turn about z
/// (`diag(−1, −1, 1)`, its own inverse), exact in every entry.
pub fn lps_from_ras() -> Isometry3<f64> {
    Isometry3::from_parts(
        nalgebra::Translation3::identity(),
        nalgebra::UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(0.0, 0.0, 0.0, 1.0)),
    )
}

/// PLUS's `TransformStatus`, the subset surgnav's tracking states map to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum TransformStatus {
    Missing,
    OutOfView,
    Ok,
}

impl TransformStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Ok => "OK",
            Self::OutOfView => "OUT_OF_VIEW",
            Self::Missing => "MISSING",
        }
    }

    fn of(state: &TrackingState) -> Self {
        match state {
            TrackingState::Tracked => Self::Ok,
            TrackingState::Extended { .. } => Self::OutOfView,
            TrackingState::Lost { .. } => Self::Missing,
        }
    }
}

/// One transform as published.
#[derive(Debug, Clone, PartialEq)]
pub struct Entry {
    pub name: String,
    pub transform: Transform,
    pub status: TransformStatus,
    /// Capture time of the frame it was measured in (0: never measured).
    pub capture_time_ns: i64,
}

#[derive(Debug, Clone)]
struct Slot {
    b_from_a: Isometry3<f64>,
    status: TransformStatus,
    capture_time_ns: i64,
    refreshed_ns: i64,
    ever_measured: bool,
}

/// The transforms of one session.
#[derive(Debug, Clone)]
pub struct TransformTable {
    names: Names,
    /// name → device → its measurement.
    slots: BTreeMap<String, BTreeMap<String, Slot>>,
    headsets: Vec<String>,
    reference_from_image: Option<Isometry3<f64>>,
}

impl TransformTable {
    pub fn new(names: Names) -> Self {
        Self {
            names,
            slots: BTreeMap::new(),
            headsets: Vec::new(),
            reference_from_image: None,
        }
    }

    pub fn names(&self) -> &Names {
        &self.names
    }

    /// The headsets seen, in the order their frames were numbered (`Hmd1`...).
    pub fn headsets(&self) -> &[String] {
        &self.headsets
    }

    /// The registration in force (`None`: none).
    pub fn set_registration(&mut self, reference_from_image: Option<Isometry3<f64>>) {
        self.reference_from_image = reference_from_image;
    }

    fn put(
        &mut self,
        name: &str,
        device_id: &str,
        measured: Option<Isometry3<f64>>,
        status: TransformStatus,
        capture_time_ns: i64,
        now_ns: i64,
    ) {
        let per_device = self.slots.entry(name.to_owned()).or_default();
        let slot = per_device.entry(device_id.to_owned()).or_insert(Slot {
            b_from_a: Isometry3::identity(),
            status,
            capture_time_ns,
            refreshed_ns: now_ns,
            ever_measured: false,
        });
        slot.refreshed_ns = now_ns;
        slot.capture_time_ns = capture_time_ns;
        match measured {
            Some(pose) => {
                slot.b_from_a = pose;
                slot.status = status;
                slot.ever_measured = true;
            }
            None => slot.status = TransformStatus::Missing,
        }
    }

    /// Takes in one headset's update, received at `now_ns` (server clock).
    pub fn apply(&mut self, device_id: &str, update: &TrackingUpdate, now_ns: i64) {
        if !self.headsets.iter().any(|h| h == device_id) {
            self.headsets.push(device_id.to_owned());
        }
        let time = update.capture_time_ns;
        let body = |id: &str| update.bodies.iter().find(|b| b.body_id == id);
        let Some(reference) = body(&self.names.reference_body) else {
            return;
        };
        let reference_status = TransformStatus::of(&reference.state);
        let hmd_from_reference = reference.hmd_from_body;
        let index = self
            .headsets
            .iter()
            .position(|h| h == device_id)
            .unwrap_or(0);
        let headset_name = self.names.reference_to_headset(index);
        self.put(
            &headset_name,
            device_id,
            hmd_from_reference,
            reference_status,
            time,
            now_ns,
        );
        let reference_from_hmd = hmd_from_reference.map(|p| p.inverse());
        let bodies = self.names.bodies.clone();
        for named in &bodies {
            let Some(b) = body(&named.body_id) else {
                continue;
            };
            let status = reference_status.min(TransformStatus::of(&b.state));
            let pose = reference_from_hmd.zip(b.hmd_from_body).map(|(r, b)| r * b);
            self.put(&named.to_reference, device_id, pose, status, time, now_ns);
        }
        let tools = self.names.tools.clone();
        for named in &tools {
            let Some(tool) = update.tools.iter().find(|t| t.tool_id == named.tool_id) else {
                continue;
            };
            let tool_status = TransformStatus::of(&tool.state);
            let status = reference_status.min(tool_status);
            let pose = reference_from_hmd
                .zip(tool.hmd_from_tip)
                .map(|(r, t)| r * t);
            self.put(
                &named.tip_to_reference,
                device_id,
                pose,
                status,
                time,
                now_ns,
            );
            let body_from_tip = body(&named.body_id)
                .and_then(|b| b.hmd_from_body)
                .zip(tool.hmd_from_tip)
                .map(|(b, t)| b.inverse() * t);
            // The calibration is a constant of the tool: OK whenever it could be read.
            let calibration_status = if body_from_tip.is_some() {
                TransformStatus::Ok
            } else {
                TransformStatus::Missing
            };
            self.put(
                &named.tip_to_body,
                device_id,
                body_from_tip,
                calibration_status,
                time,
                now_ns,
            );
        }
    }

    /// Every name this table publishes once measured: the bodies', the tools', the
    /// registration's, and one per headset seen (the first before any is).
    pub fn publishable(&self) -> Vec<String> {
        let mut out: Vec<String> = self
            .names
            .bodies
            .iter()
            .map(|b| b.to_reference.clone())
            .collect();
        for tool in &self.names.tools {
            out.push(tool.tip_to_reference.clone());
            out.push(tool.tip_to_body.clone());
        }
        out.push(self.names.image_to_reference.clone());
        for index in 0..self.headsets.len().max(1) {
            out.push(self.names.reference_to_headset(index));
        }
        out
    }

    /// Every transform's current value, in a stable order.
    pub fn current(&self, now_ns: i64) -> Vec<Entry> {
        let mut out = Vec::with_capacity(self.slots.len() + 1);
        for (name, per_device) in &self.slots {
            let best = per_device
                .values()
                .map(|slot| {
                    let status = if now_ns - slot.refreshed_ns > STALE_NS {
                        TransformStatus::Missing
                    } else {
                        slot.status
                    };
                    (status, slot)
                })
                .max_by_key(|(status, slot)| (*status, slot.ever_measured, slot.refreshed_ns));
            if let Some((status, slot)) = best {
                out.push(Entry {
                    name: name.clone(),
                    transform: Transform::from_isometry(&slot.b_from_a),
                    status,
                    capture_time_ns: slot.capture_time_ns,
                });
            }
        }
        out.push(Entry {
            name: self.names.image_to_reference.clone(),
            transform: Transform::from_isometry(
                &self
                    .reference_from_image
                    .map_or_else(Isometry3::identity, |r| r * lps_from_ras()),
            ),
            status: if self.reference_from_image.is_some() {
                TransformStatus::Ok
            } else {
                TransformStatus::Missing
            },
            capture_time_ns: 0,
        });
        out
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::{Translation3, UnitQuaternion};
    use surgnav_core::update::{BodyUpdate, PoseQuality, ToolUpdate};

    use super::*;
    use crate::igtl::names::FrameNames;

    fn names() -> Names {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../config/examples/minimal.toml"
        );
        let app = surgnav_config::load(std::path::Path::new(path)).unwrap();
        let frames = FrameNames {
            bodies: [("pointer".to_owned(), "Stylus".to_owned())].into(),
            tips: [("pointer".to_owned(), "StylusTip".to_owned())].into(),
            ..FrameNames::default()
        };
        Names::new(&app, &frames, None).unwrap()
    }

    fn pose(x: f64, yaw: f64) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(x, 2.0 * x, -x),
            UnitQuaternion::from_euler_angles(0.2, -0.1, yaw),
        )
    }

    fn body(id: &str, state: TrackingState, p: Option<Isometry3<f64>>) -> BodyUpdate {
        BodyUpdate {
            body_id: id.into(),
            state,
            hmd_from_body: p,
            quality: PoseQuality::default(),
        }
    }

    fn update(
        reference: BodyUpdate,
        pointer: BodyUpdate,
        tip: Option<Isometry3<f64>>,
    ) -> TrackingUpdate {
        TrackingUpdate {
            frame_sequence: 1,
            capture_time_ns: 5_000,
            tools: vec![ToolUpdate {
                tool_id: "pointer".into(),
                body_id: "pointer".into(),
                state: pointer.state,
                hmd_from_tip: tip,
            }],
            bodies: vec![pointer, reference],
            hmd_from_image: None,
            timings: Default::default(),
            frames_dropped: 0,
            server_receive_ns: 0,
            server_send_ns: 0,
            camera_world_pose: Default::default(),
        }
    }

    fn entry<'a>(entries: &'a [Entry], name: &str) -> &'a Entry {
        entries.iter().find(|e| e.name == name).unwrap()
    }

    fn close(a: &Transform, b: &Isometry3<f64>) -> bool {
        (a.matrix() - b.to_homogeneous()).abs().max() < 1e-4
    }

    #[test]
    fn reference_relative_transforms_are_the_same_in_every_headsets_world() {
        let hmd_from_reference = pose(100.0, 0.3);
        let reference_from_pointer = pose(-20.0, 1.2);
        let pointer_from_tip = Isometry3::translation(0.0, -130.0, -5.0);
        let mut table = TransformTable::new(names());
        for (device, world) in [("a", pose(0.0, 0.0)), ("b", pose(500.0, 2.5))] {
            let hmd_from_pointer = world * hmd_from_reference * reference_from_pointer;
            table.apply(
                device,
                &update(
                    body(
                        "reference",
                        TrackingState::Tracked,
                        Some(world * hmd_from_reference),
                    ),
                    body("pointer", TrackingState::Tracked, Some(hmd_from_pointer)),
                    Some(hmd_from_pointer * pointer_from_tip),
                ),
                10,
            );
            let now = table.current(10);
            assert!(close(
                &entry(&now, "StylusToReference").transform,
                &reference_from_pointer
            ));
            assert!(close(
                &entry(&now, "StylusTipToReference").transform,
                &(reference_from_pointer * pointer_from_tip)
            ));
            assert!(close(
                &entry(&now, "StylusTipToStylus").transform,
                &pointer_from_tip
            ));
            assert_eq!(entry(&now, "StylusToReference").status, TransformStatus::Ok);
            assert_eq!(entry(&now, "StylusToReference").capture_time_ns, 5_000);
        }
        let now = table.current(10);
        // Each headset's own world: `world · hmd_from_reference`.
        assert!(close(
            &entry(&now, "ReferenceToHmd1").transform,
            &(pose(0.0, 0.0) * hmd_from_reference)
        ));
        assert!(close(
            &entry(&now, "ReferenceToHmd2").transform,
            &(pose(500.0, 2.5) * hmd_from_reference)
        ));
        assert_eq!(table.headsets(), ["a", "b"]);
        assert_eq!(
            table.publishable(),
            [
                "StylusToReference",
                "StylusTipToReference",
                "StylusTipToStylus",
                "ImageToReference",
                "ReferenceToHmd1",
                "ReferenceToHmd2"
            ]
        );
    }

    #[test]
    fn status_follows_the_tracking_state_and_staleness() {
        let mut table = TransformTable::new(names());
        let seen = Some(pose(1.0, 0.0));
        table.apply(
            "a",
            &update(
                body("reference", TrackingState::Extended { age_s: 0.2 }, seen),
                body("pointer", TrackingState::Tracked, seen),
                seen,
            ),
            0,
        );
        assert_eq!(
            entry(&table.current(0), "StylusToReference").status,
            TransformStatus::OutOfView
        );
        table.apply(
            "a",
            &update(
                body("reference", TrackingState::Tracked, seen),
                body("pointer", TrackingState::Lost { age_s: 1.0 }, None),
                None,
            ),
            1,
        );
        let now = table.current(1);
        let lost = entry(&now, "StylusToReference");
        assert_eq!(lost.status, TransformStatus::Missing);
        // The last value is kept.
        assert!(close(&lost.transform, &Isometry3::identity()));
        assert_eq!(entry(&now, "ReferenceToHmd1").status, TransformStatus::Ok);
        assert_eq!(
            entry(&table.current(1 + STALE_NS + 1), "ReferenceToHmd1").status,
            TransformStatus::Missing
        );
    }

    #[test]
    fn the_best_headset_wins_and_the_registration_is_published() {
        let mut table = TransformTable::new(names());
        let seen = Some(pose(1.0, 0.0));
        table.apply(
            "a",
            &update(
                body("reference", TrackingState::Tracked, seen),
                body("pointer", TrackingState::Tracked, seen),
                seen,
            ),
            0,
        );
        table.apply(
            "b",
            &update(
                body("reference", TrackingState::Tracked, seen),
                body("pointer", TrackingState::Lost { age_s: 9.0 }, None),
                None,
            ),
            1,
        );
        assert_eq!(
            entry(&table.current(1), "StylusToReference").status,
            TransformStatus::Ok
        );
        assert_eq!(
            entry(&table.current(1), "ImageToReference").status,
            TransformStatus::Missing
        );
        let reference_from_image = pose(3.0, 0.7);
        table.set_registration(Some(reference_from_image));
        let image = entry(&table.current(1), "ImageToReference").clone();
        assert_eq!(image.status, TransformStatus::Ok);
        assert!(close(
            &image.transform,
            &(reference_from_image * lps_from_ras())
        ));
        // A point at RAS (1, 2, 3) is LPS (−1, −2, 3).
        let ras = nalgebra::Point3::new(1.0, 2.0, 3.0);
        let lps = lps_from_ras() * ras;
        assert!((lps.coords - nalgebra::Vector3::new(-1.0, -2.0, 3.0)).norm() < 1e-15);
    }
}
