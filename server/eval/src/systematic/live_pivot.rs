//! The live server's pivot step on the bench's frames: the tracked poses of each condition are
//! fed, frame by frame, to a `surgnav_engine::session::NavigationSession` (the session state the
//! server runs), which collects them and solves the pivot as it does live: relative to the
//! static reference when it is seen with the pointer in enough frames, else in the headset's
//! world. The world rows are the same frames with the reference left out of what the session is
//! given, so the step takes its fallback.
//!
//! What differs from the server: the poses come from the bench's tracker loop
//! ([`super::bench::track`]: `surgnav_vision::Tracker`, the condition's intrinsics, marker sizes
//! and head poses), not through `SessionProcessor`; like the server, only poses whose
//! single-marker ambiguity was resolved are given to the session. The session's pivot limits are
//! the defaults except the largest RMS residual (5 mm instead of 1 mm), because the headset's
//! pose jitter puts the world-frame residual at about 1.6 mm, which the default refuses.

use std::path::PathBuf;
use std::sync::Arc;

use nalgebra::{Isometry3, Vector3};
use surgnav_config::{Application, Capture, Shaft, Tip, TipCalibration, Tool};
use surgnav_core::calibration::reference_pivot::PivotFrame;
use surgnav_core::session::{Method, Outcome, StepKind, StepPhase};
use surgnav_engine::session::Observation;
use surgnav_engine::session::{NavigationSession, SessionConfig};

use super::bench::{self, POINTER, REFERENCE, TIP_IN_POINTER_MM, Tracked};

/// The bench's application: its bodies, and the pointer as a tool whose tip is pivot-calibrated
/// in a divot on the static reference (`pivot_reference`).
pub fn bench_application(bodies: &[surgnav_config::RigidBody]) -> Application {
    let mut markers: Vec<surgnav_config::Marker> = Vec::new();
    for b in bodies {
        for m in &b.markers {
            if !markers.iter().any(|x| x.name == m.marker.name) {
                markers.push(m.marker.clone());
            }
        }
    }
    Application {
        source: PathBuf::from("surgnav-systematic bench"),
        name: "systematic bench".into(),
        description: None,
        coordinates: surgnav_config::Convention::Lps,
        markers,
        dictionaries: Vec::new(),
        bodies: bodies.to_vec(),
        tools: vec![Tool {
            name: POINTER.into(),
            body: POINTER.into(),
            tip: Tip::Calibrate(TipCalibration::Pivot {
                reference: Some(REFERENCE.into()),
            }),
            shaft: Shaft::Unknown,
            verification_tolerance_mm: None,
        }],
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

/// The session limits of the measurement; see the module.
pub fn bench_session_config() -> SessionConfig {
    let mut config = SessionConfig::default();
    config.pivot.max_rms_residual_mm = 5.0;
    config
}

/// One frame's bodies as a session observes them: `(body, hmd_from_body)`.
type Bodies = Vec<(String, Isometry3<f64>)>;

/// One live pivot.
#[derive(Debug, Clone)]
pub struct LivePivot {
    /// The calibrated tip, pointer body frame, mm.
    pub tip_offset_mm: Vector3<f64>,
    pub tip_error_mm: f64,
    pub rms_residual_mm: f64,
    pub samples_used: u32,
    pub frame: PivotFrame,
}

/// Runs the session's pivot step over a tracked pivot capture; `with_reference: false` leaves
/// the reference out of every observation.
pub fn live_pivot(tracked: &Tracked, with_reference: bool) -> anyhow::Result<LivePivot> {
    let application = Arc::new(bench_application(&bench::configured_bodies()));
    let mut session = NavigationSession::new("bench", application, bench_session_config());
    // Frames in capture order, with the poses the server would give the session.
    let mut frames: std::collections::BTreeMap<(i64, usize), Bodies> = Default::default();
    for (body, seen) in tracked {
        if body != POINTER && (body != REFERENCE || !with_reference) {
            continue;
        }
        for s in seen.iter().filter(|s| s.resolved) {
            frames
                .entry((s.capture_time_ns, s.frame))
                .or_default()
                .push((body.clone(), s.hmd_from_body));
        }
    }
    let with_pointer: Vec<i64> = frames
        .iter()
        .filter(|(_, b)| b.iter().any(|(n, _)| n == POINTER))
        .map(|((t, _), _)| *t)
        .collect();
    let (Some(first), Some(last)) = (with_pointer.first(), with_pointer.last()) else {
        anyhow::bail!("the pointer is never tracked unambiguously in the pivot capture");
    };
    // The window ends at the last frame with the pointer, so every frame is used.
    let duration_s = ((last - first) as f64 * 1e-9 - 1e-6).max(1e-3);
    let step = session
        .start(
            StepKind::Calibration {
                tool_id: POINTER.into(),
                method: Method::Pivot,
                hole: None,
            },
            Some(duration_s),
            Some("bench-headset"),
            *first,
        )
        .map_err(|e| anyhow::anyhow!("pivot step refused: {e}"))?;
    for ((t, _), bodies) in &frames {
        session.observe(
            &Observation {
                device_id: "bench-headset",
                capture_time_ns: *t,
                bodies,
                camera: None,
            },
            *t,
        );
    }
    let status = session
        .status(&step.step_id)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    match (&status.phase, &status.outcome) {
        (StepPhase::Accepted, Some(Outcome::Calibration(record))) => Ok(LivePivot {
            tip_offset_mm: record.tip_offset(),
            tip_error_mm: (record.tip_offset() - Vector3::from(TIP_IN_POINTER_MM)).norm(),
            rms_residual_mm: record.rms_residual_mm,
            samples_used: record.samples_used,
            frame: record
                .pivot_frame
                .clone()
                .ok_or_else(|| anyhow::anyhow!("a pivot result without its frame"))?,
        }),
        (StepPhase::Failed(reason), _) => {
            anyhow::bail!("the session's pivot step failed: {reason}")
        }
        (phase, _) => anyhow::bail!("the session's pivot step did not finish: {}", phase.name()),
    }
}
