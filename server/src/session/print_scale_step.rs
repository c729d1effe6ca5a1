//! The print-scale device step: a multi-marker body's markers measured one by one (per-marker
//! PnP with the configured edge, by a tracker that sees each marker as a body of its own)
//! frame after frame, then `surgnav-core::systematic::print_scale::scale_from_body`. The
//! estimate is reported with a warning above the threshold (issue 8: 0.5 %); accepted, it
//! becomes one correction per marker of the body in the session record.

use nalgebra::Point3;
use surgnav_config::{Application, BodyKind, RigidBody, TrackingPolicy};
use surgnav_core::session::{DevicePhase, PrintScaleEstimateRecord, PrintScaleStatus};
use surgnav_core::systematic::print_scale::{
    DEFAULT_WARN_THRESHOLD_PCT, MarkerCentre, PrintScaleConfig, scale_from_body,
};
use surgnav_vision::{FrameResult, Tracker, TrackerOptions};

/// Frames with two or more of the body's markers measured, by default.
pub const DEFAULT_PRINT_SCALE_FRAMES: usize = 30;

/// The name the split tracker gives marker `marker` of body `body`.
fn split_name(body: &str, marker: &str) -> String {
    format!("{body}/{marker}")
}

/// `application` with `body` replaced by one single-marker body per marker (and no other
/// body, tool or model), for measuring each marker on its own.
pub fn split_application(application: &Application, body: &RigidBody) -> Application {
    Application {
        bodies: body
            .markers
            .iter()
            .map(|m| RigidBody {
                name: split_name(&body.name, &m.marker.name),
                kind: BodyKind::Tool,
                tracking: TrackingPolicy::Drop,
                markers: vec![surgnav_config::BodyMarker {
                    marker: m.marker.clone(),
                    body_from_marker: nalgebra::Isometry3::identity(),
                }],
            })
            .collect(),
        tools: Vec::new(),
        models: Vec::new(),
        ..application.clone()
    }
}

/// A print-scale estimate in progress or finished.
pub struct PrintScaleRun {
    estimate_id: String,
    device_id: String,
    session_id: String,
    body: RigidBody,
    tracker: Tracker,
    config: PrintScaleConfig,
    frames: Vec<Vec<MarkerCentre>>,
    frames_required: usize,
    phase: DevicePhase,
    result: Option<PrintScaleEstimateRecord>,
}

impl std::fmt::Debug for PrintScaleRun {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PrintScaleRun")
            .field("estimate_id", &self.estimate_id)
            .field("phase", &self.phase)
            .finish_non_exhaustive()
    }
}

impl PrintScaleRun {
    /// A run on `body` (it must have two markers or more).
    pub fn new(
        estimate_id: String,
        device_id: &str,
        session_id: &str,
        application: &Application,
        body: &RigidBody,
        frames_required: usize,
        options: TrackerOptions,
    ) -> Result<Self, String> {
        if body.markers.len() < 2 {
            return Err(format!(
                "body {:?} has {} marker: a print scale from a body's geometry needs two or more (touch two divots of known spacing instead)",
                body.name,
                body.markers.len()
            ));
        }
        let tracker =
            Tracker::new(&split_application(application, body), options).map_err(|e| {
                format!(
                    "cannot track the markers of {:?} one by one: {e}",
                    body.name
                )
            })?;
        let config = PrintScaleConfig::default();
        Ok(Self {
            estimate_id,
            device_id: device_id.to_owned(),
            session_id: session_id.to_owned(),
            body: body.clone(),
            tracker,
            frames_required: frames_required.max(config.min_samples),
            config,
            frames: Vec::new(),
            phase: DevicePhase::Collecting,
            result: None,
        })
    }

    pub fn estimate_id(&self) -> &str {
        &self.estimate_id
    }

    pub fn session_id(&self) -> &str {
        &self.session_id
    }

    pub fn is_collecting(&self) -> bool {
        self.phase == DevicePhase::Collecting
    }

    /// The split tracker, to run on the device's frame.
    pub fn tracker(&mut self) -> &mut Tracker {
        &mut self.tracker
    }

    /// One frame's per-marker measurements (from [`Self::tracker`]). Returns whether the
    /// status changed.
    pub fn offer(&mut self, measured: &FrameResult) -> bool {
        if !self.is_collecting() {
            return false;
        }
        let centres: Vec<MarkerCentre> = self
            .body
            .markers
            .iter()
            .filter_map(|m| {
                let name = split_name(&self.body.name, &m.marker.name);
                let found = measured.bodies.iter().find(|b| b.body == name)?;
                Some(MarkerCentre {
                    marker: m.marker.name.clone(),
                    configured_in_body_mm: m.body_from_marker * Point3::origin(),
                    measured_in_camera_mm: found.camera_from_body * Point3::origin(),
                })
            })
            .collect();
        self.offer_centres(centres)
    }

    /// One frame's marker centres (two or more count).
    pub fn offer_centres(&mut self, centres: Vec<MarkerCentre>) -> bool {
        if !self.is_collecting() || centres.len() < 2 {
            return false;
        }
        self.frames.push(centres);
        if self.frames.len() >= self.frames_required {
            match scale_from_body(&self.body.name, &self.frames, &self.config) {
                Ok(e) => {
                    self.result = Some(PrintScaleEstimateRecord {
                        body_id: self.body.name.clone(),
                        scale: e.scale,
                        uncertainty: e.uncertainty,
                        samples_used: u32::try_from(e.samples_used).unwrap_or(u32::MAX),
                        markers: e.markers.clone(),
                        warning: e.warrants_warning(DEFAULT_WARN_THRESHOLD_PCT),
                        warn_threshold_pct: DEFAULT_WARN_THRESHOLD_PCT,
                    });
                    self.phase = DevicePhase::Pending;
                }
                Err(e) => {
                    self.phase = DevicePhase::Failed(format!(
                        "{e}; the print scale in force stays ({} frames)",
                        self.frames.len()
                    ));
                }
            }
        }
        true
    }

    pub fn cancel(&mut self) -> Result<(), String> {
        if !self.phase.is_open() {
            return Err(format!(
                "print-scale estimate {} is already {}",
                self.estimate_id,
                self.phase.name()
            ));
        }
        self.phase = DevicePhase::Cancelled;
        Ok(())
    }

    pub fn accept(&mut self) -> Result<PrintScaleEstimateRecord, String> {
        match (&self.phase, &self.result) {
            (DevicePhase::Pending, Some(result)) => {
                self.phase = DevicePhase::Accepted;
                Ok(result.clone())
            }
            (phase, _) => Err(format!(
                "print-scale estimate {} is {}: nothing to accept",
                self.estimate_id,
                phase.name()
            )),
        }
    }

    pub fn reject(&mut self) -> Result<(), String> {
        if self.phase != DevicePhase::Pending {
            return Err(format!(
                "print-scale estimate {} is {}: nothing to reject",
                self.estimate_id,
                self.phase.name()
            ));
        }
        self.phase = DevicePhase::Rejected;
        Ok(())
    }

    pub fn status(&self) -> PrintScaleStatus {
        PrintScaleStatus {
            estimate_id: self.estimate_id.clone(),
            device_id: self.device_id.clone(),
            session_id: self.session_id.clone(),
            body_id: self.body.name.clone(),
            phase: self.phase.clone(),
            frames: u32::try_from(self.frames.len()).unwrap_or(u32::MAX),
            frames_required: u32::try_from(self.frames_required).unwrap_or(u32::MAX),
            result: self.result.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Isometry3;

    fn application() -> Application {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../config/examples/ventricular_catheter.toml"
        );
        surgnav_config::load(std::path::Path::new(path)).unwrap()
    }

    fn multi_marker_body(app: &Application) -> RigidBody {
        app.bodies
            .iter()
            .find(|b| b.markers.len() >= 2)
            .expect("a multi-marker body in the example")
            .clone()
    }

    /// The body's marker centres as measured when printed `scale` times the configured size:
    /// every measured position is the true one over `scale`.
    fn centres(
        body: &RigidBody,
        scale: f64,
        camera_from_body: &Isometry3<f64>,
    ) -> Vec<MarkerCentre> {
        body.markers
            .iter()
            .map(|m| {
                let configured = m.body_from_marker * Point3::origin();
                MarkerCentre {
                    marker: m.marker.name.clone(),
                    configured_in_body_mm: configured,
                    measured_in_camera_mm: Point3::from(
                        (camera_from_body * configured).coords / scale,
                    ),
                }
            })
            .collect()
    }

    fn run(app: &Application, body: &RigidBody) -> PrintScaleRun {
        PrintScaleRun::new(
            "scale-1".to_owned(),
            "hl2-a",
            "default",
            app,
            body,
            12,
            TrackerOptions::default(),
        )
        .unwrap()
    }

    #[test]
    fn a_body_printed_one_percent_large_is_estimated_and_warned_about() {
        let app = application();
        let body = multi_marker_body(&app);
        let mut run = run(&app, &body);
        for k in 0..12 {
            let pose = Isometry3::translation(f64::from(k), -20.0, 450.0 + f64::from(k));
            assert!(run.offer_centres(centres(&body, 1.01, &pose)));
        }
        let status = run.status();
        assert_eq!(status.phase, DevicePhase::Pending, "{status:?}");
        let result = status.result.unwrap();
        assert!((result.scale - 1.01).abs() < 1e-6, "{result:?}");
        assert!(result.warning);
        assert_eq!(result.markers.len(), body.markers.len());
        assert_eq!(run.accept().unwrap().scale, result.scale);
        assert!(run.reject().is_err());
    }

    #[test]
    fn a_good_print_is_not_warned_about_and_a_single_marker_body_is_refused() {
        let app = application();
        let body = multi_marker_body(&app);
        let mut run = run(&app, &body);
        // A frame with one marker only does not count.
        let one = centres(&body, 1.0, &Isometry3::translation(0.0, 0.0, 400.0))[..1].to_vec();
        assert!(!run.offer_centres(one));
        for k in 0..12 {
            let pose = Isometry3::translation(0.0, f64::from(k), 400.0);
            run.offer_centres(centres(&body, 1.001, &pose));
        }
        assert!(!run.status().result.unwrap().warning);
        let single = app.bodies.iter().find(|b| b.markers.len() == 1).unwrap();
        let refused = PrintScaleRun::new(
            "scale-2".to_owned(),
            "hl2-a",
            "default",
            &app,
            single,
            12,
            TrackerOptions::default(),
        )
        .unwrap_err();
        assert!(refused.contains("needs two or more"), "{refused}");
    }
}
