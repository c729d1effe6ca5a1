//! The console's live camera view: a headset's newest frame with what the pipeline made of it.
//!
//! - [`CameraTap`] wraps the server's [`ProcessorFactory`]. Each headset's processor keeps a
//!   frame only when a viewer has asked for one since the last it kept: then it clones the
//!   [`CameraFrame`] before the pipeline takes it (the pixels are shared `Bytes`, never copied)
//!   and, once the pipeline has answered, publishes the frame with its update and intrinsics
//!   in the headset's latest-value slot. With no viewer the hot path costs one atomic swap and
//!   the store of the frame's camera pose (`hmd_from_camera`, its sequence) under an
//!   uncontended lock, which the live 3D view draws the headset at ([`CameraViews::camera_poses`]).
//! - [`CameraViews::newest`] asks for the next frame of a headset and waits for it (or gives the
//!   last one kept, when the headset is silent).
//! - [`overlay`] (pure) projects what the update says into the frame's pixels: the outline of
//!   every marker of each body measured in this frame where the estimated pose puts it, with
//!   its id, the body's axes and each tool's tip. The browser draws them over the image, which
//!   is sent as received (JPEG, PNG) or as 8-bit grey made only for the viewer (raw frames).

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use nalgebra::{Isometry3, Point3, Vector3};
use serde::Serialize;
use surgnav_core::camera::{Distortion, Intrinsics};
use surgnav_core::frame::{CameraFrame, ImageEncoding};
use surgnav_core::update::{TrackingState, TrackingUpdate};

use super::scene::CameraPose;
use crate::stream::{FrameError, FrameProcessor, ProcessorFactory};

/// Length of the axes drawn at each body's origin, mm.
pub const AXIS_LENGTH_MM: f64 = 30.0;

/// One frame kept for a viewer, with the update the pipeline made from it.
#[derive(Debug, Clone)]
pub struct ViewedFrame {
    pub device_id: String,
    pub frame: CameraFrame,
    pub intrinsics: Intrinsics,
    pub update: TrackingUpdate,
}

struct Slot {
    /// A viewer waits for a frame: the processor keeps the next one.
    wanted: AtomicBool,
    latest: tokio::sync::watch::Sender<Option<Arc<ViewedFrame>>>,
    /// The camera pose of the newest frame the pipeline took.
    camera_pose: Mutex<Option<CameraPose>>,
}

impl Slot {
    fn new() -> Self {
        Self {
            wanted: AtomicBool::new(false),
            latest: tokio::sync::watch::channel(None).0,
            camera_pose: Mutex::new(None),
        }
    }
}

/// Every headset's slot; cheap to clone.
#[derive(Clone, Default)]
pub struct CameraViews {
    slots: Arc<Mutex<BTreeMap<String, Arc<Slot>>>>,
}

impl std::fmt::Debug for CameraViews {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CameraViews").finish_non_exhaustive()
    }
}

impl CameraViews {
    pub fn new() -> Self {
        Self::default()
    }

    fn slot(&self, device_id: &str) -> Arc<Slot> {
        let mut slots = self.slots.lock().unwrap_or_else(PoisonError::into_inner);
        Arc::clone(
            slots
                .entry(device_id.to_owned())
                .or_insert_with(|| Arc::new(Slot::new())),
        )
    }

    /// The next frame `device_id`'s pipeline answers, or, when none comes within `wait`, the
    /// last one kept (`None`: none ever was).
    pub async fn newest(&self, device_id: &str, wait: Duration) -> Option<Arc<ViewedFrame>> {
        let slot = self.slot(device_id);
        let mut latest = slot.latest.subscribe();
        latest.mark_unchanged();
        slot.wanted.store(true, Ordering::Release);
        let _ = tokio::time::timeout(wait, latest.changed()).await;
        latest.borrow().clone()
    }

    /// Each headset's camera pose in its world for the newest frame its pipeline took.
    pub fn camera_poses(&self) -> BTreeMap<String, CameraPose> {
        let slots = self.slots.lock().unwrap_or_else(PoisonError::into_inner);
        slots
            .iter()
            .filter_map(|(device_id, slot)| {
                let pose = *slot
                    .camera_pose
                    .lock()
                    .unwrap_or_else(PoisonError::into_inner);
                Some((device_id.clone(), pose?))
            })
            .collect()
    }
}

/// The server's processor factory with the camera view's taps.
pub struct CameraTap<F> {
    inner: F,
    views: CameraViews,
}

impl<F> CameraTap<F> {
    pub fn new(inner: F, views: CameraViews) -> Self {
        Self { inner, views }
    }
}

struct Tapped {
    device_id: String,
    inner: Box<dyn FrameProcessor>,
    slot: Arc<Slot>,
}

impl FrameProcessor for Tapped {
    fn process(
        &mut self,
        frame: CameraFrame,
        intrinsics: &Intrinsics,
    ) -> Result<TrackingUpdate, FrameError> {
        *self
            .slot
            .camera_pose
            .lock()
            .unwrap_or_else(PoisonError::into_inner) = Some(CameraPose {
            frame_sequence: frame.sequence,
            hmd_from_camera: frame.known_hmd_from_camera().copied(),
        });
        if !self.slot.wanted.swap(false, Ordering::AcqRel) {
            return self.inner.process(frame, intrinsics);
        }
        // Shares the pixels: a `Bytes` clone, no copy.
        let kept = frame.clone();
        let result = self.inner.process(frame, intrinsics);
        match &result {
            Ok(update) => {
                self.slot.latest.send_replace(Some(Arc::new(ViewedFrame {
                    device_id: self.device_id.clone(),
                    frame: kept,
                    intrinsics: *intrinsics,
                    update: update.clone(),
                })));
            }
            // A frame the pipeline refused is not shown: the viewer gets the next one.
            Err(_) => self.slot.wanted.store(true, Ordering::Release),
        }
        result
    }
}

impl<F: ProcessorFactory> ProcessorFactory for CameraTap<F> {
    fn create(&self, device_id: &str) -> Box<dyn FrameProcessor> {
        self.tap(device_id, self.inner.create(device_id))
    }

    fn create_in_session(&self, device_id: &str, session_id: &str) -> Box<dyn FrameProcessor> {
        self.tap(
            device_id,
            self.inner.create_in_session(device_id, session_id),
        )
    }

    fn frame_received(&self, device_id: &str, frame: &CameraFrame) {
        self.inner.frame_received(device_id, frame);
    }

    fn head_pose_received(&self, device_id: &str, pose: &surgnav_core::frame::HeadPose) {
        self.inner.head_pose_received(device_id, pose);
    }

    fn devices(&self) -> Option<crate::devices::DeviceRegistry> {
        self.inner.devices()
    }

    fn clock(&self) -> Option<surgnav_proto::clock::UnixClock> {
        self.inner.clock()
    }
}

impl<F> CameraTap<F> {
    fn tap(&self, device_id: &str, inner: Box<dyn FrameProcessor>) -> Box<dyn FrameProcessor> {
        Box::new(Tapped {
            device_id: device_id.to_owned(),
            inner,
            slot: self.views.slot(device_id),
        })
    }
}

/// A marker outlined where its body's estimated pose puts it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MarkerOutline {
    pub body_id: String,
    pub marker: String,
    pub id: u32,
    /// Top-left, top-right, bottom-right, bottom-left as printed, px.
    pub corners_px: Vec<[f64; 2]>,
}

/// A body's origin and the ends of its axes ([`AXIS_LENGTH_MM`]), px; an end behind the camera
/// is left out.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AxesOverlay {
    pub body_id: String,
    pub origin_px: [f64; 2],
    pub x_px: Option<[f64; 2]>,
    pub y_px: Option<[f64; 2]>,
    pub z_px: Option<[f64; 2]>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TipOverlay {
    pub tool_id: String,
    pub tip_px: [f64; 2],
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BodyState {
    pub body_id: String,
    /// `tracked` (measured in this frame), `extended` or `lost`.
    pub state: &'static str,
}

/// What the browser draws over one frame, in its pixels.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Overlay {
    pub device_id: String,
    pub sequence: u64,
    pub capture_time_ns: i64,
    pub width_px: u32,
    pub height_px: u32,
    /// How the pixels that follow are encoded: `jpeg`, `png` (as received) or `gray8`.
    pub encoding: &'static str,
    pub markers: Vec<MarkerOutline>,
    pub axes: Vec<AxesOverlay>,
    pub tips: Vec<TipOverlay>,
    pub bodies: Vec<BodyState>,
}

/// `viewed`'s overlay: markers and axes of the bodies measured in this frame, the tips of their
/// tools, projected with the frame's intrinsics (lens distortion included).
pub fn overlay(
    application: &surgnav_config::Application,
    viewed: &ViewedFrame,
    encoding: &'static str,
) -> Overlay {
    let camera_from_hmd = viewed.frame.hmd_from_camera.inverse();
    let project = |p: Point3<f64>| project_px(&viewed.intrinsics, &p);
    let mut markers = Vec::new();
    let mut axes = Vec::new();
    let mut measured = Vec::new();
    for body in &viewed.update.bodies {
        let (TrackingState::Tracked, Some(hmd_from_body)) = (&body.state, body.hmd_from_body)
        else {
            continue;
        };
        measured.push(body.body_id.as_str());
        let camera_from_body: Isometry3<f64> = camera_from_hmd * hmd_from_body;
        if let Some(config) = application.body(&body.body_id) {
            for m in &config.markers {
                let h = m.marker.edge_mm / 2.0;
                let corners: Option<Vec<[f64; 2]>> = [[-h, h], [h, h], [h, -h], [-h, -h]]
                    .iter()
                    .map(|[x, y]| {
                        project(camera_from_body * (m.body_from_marker * Point3::new(*x, *y, 0.0)))
                    })
                    .collect();
                if let Some(corners_px) = corners {
                    markers.push(MarkerOutline {
                        body_id: body.body_id.clone(),
                        marker: m.marker.name.clone(),
                        id: m.marker.id,
                        corners_px,
                    });
                }
            }
        }
        let axis = |v: Vector3<f64>| project(camera_from_body * Point3::from(v * AXIS_LENGTH_MM));
        if let Some(origin_px) = project(camera_from_body * Point3::origin()) {
            axes.push(AxesOverlay {
                body_id: body.body_id.clone(),
                origin_px,
                x_px: axis(Vector3::x()),
                y_px: axis(Vector3::y()),
                z_px: axis(Vector3::z()),
            });
        }
    }
    let tips = viewed
        .update
        .tools
        .iter()
        .filter(|t| measured.contains(&t.body_id.as_str()))
        .filter_map(|t| {
            let hmd_from_tip = t.hmd_from_tip?;
            Some(TipOverlay {
                tool_id: t.tool_id.clone(),
                tip_px: project(camera_from_hmd * (hmd_from_tip * Point3::origin()))?,
            })
        })
        .collect();
    Overlay {
        device_id: viewed.device_id.clone(),
        sequence: viewed.frame.sequence,
        capture_time_ns: viewed.frame.capture_time_ns,
        width_px: viewed.frame.image.width_px(),
        height_px: viewed.frame.image.height_px(),
        encoding,
        markers,
        axes,
        tips,
        bodies: viewed
            .update
            .bodies
            .iter()
            .map(|b| BodyState {
                body_id: b.body_id.clone(),
                state: match b.state {
                    TrackingState::Tracked => "tracked",
                    TrackingState::Extended { .. } => "extended",
                    TrackingState::Lost { .. } => "lost",
                },
            })
            .collect(),
    }
}

/// A camera-frame point in pixels with OpenCV's lens model (`projectPoints`: the
/// radial-tangential, rational when `k4..k6` are set, distortion of the normalised point, then
/// the camera matrix); `None` behind or on the camera plane.
pub fn project_px(intrinsics: &Intrinsics, p: &Point3<f64>) -> Option<[f64; 2]> {
    if p.z.is_nan() || p.z <= 0.0 {
        return None;
    }
    let (x, y) = (p.x / p.z, p.y / p.z);
    let (xd, yd) = match intrinsics.distortion() {
        Distortion::None => (x, y),
        Distortion::RadialTangential(d) => {
            let r2 = x * x + y * y;
            let (r4, r6) = (r2 * r2, r2 * r2 * r2);
            let g = (1.0 + d.k1 * r2 + d.k2 * r4 + d.k3 * r6)
                / (1.0 + d.k4 * r2 + d.k5 * r4 + d.k6 * r6);
            (
                x * g + 2.0 * d.p1 * x * y + d.p2 * (r2 + 2.0 * x * x),
                y * g + d.p1 * (r2 + 2.0 * y * y) + 2.0 * d.p2 * x * y,
            )
        }
    };
    let [fx, fy] = intrinsics.focal_px();
    let [cx, cy] = intrinsics.principal_point_px();
    let [u, v] = [fx * xd + cx, fy * yd + cy];
    (u.is_finite() && v.is_finite()).then_some([u, v])
}

/// The frame's pixels for the browser: JPEG and PNG as received (no re-encoding), anything
/// else as 8-bit grey, made here, for this viewer only.
pub fn pixels(frame: &CameraFrame) -> Result<(&'static str, bytes::Bytes), String> {
    match frame.image.encoding() {
        ImageEncoding::Jpeg => Ok(("jpeg", frame.image.data().clone())),
        ImageEncoding::Png => Ok(("png", frame.image.data().clone())),
        ImageEncoding::Raw { .. } => Ok((
            "gray8",
            bytes::Bytes::from(surgnav_sequence::gray::gray_pixels(&frame.image)?),
        )),
    }
}

/// One answer to the browser: the overlay's JSON length (4 bytes, little-endian), the JSON,
/// then the pixels.
pub fn encode_view(overlay: &Overlay, pixels: &[u8]) -> Result<Vec<u8>, serde_json::Error> {
    let json = serde_json::to_vec(overlay)?;
    let length = u32::try_from(json.len()).unwrap_or(u32::MAX);
    let mut out = Vec::with_capacity(4 + json.len() + pixels.len());
    out.extend_from_slice(&length.to_le_bytes());
    out.extend_from_slice(&json);
    out.extend_from_slice(pixels);
    Ok(out)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // test code

    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};
    use surgnav_core::frame::{FrameImage, PixelFormat};
    use surgnav_core::update::{BodyUpdate, PoseQuality, StageTimings, ToolUpdate};

    /// Projections are compared to a plain pinhole to well below a pixel.
    const PX_TOLERANCE: f64 = 1e-9;

    fn application() -> surgnav_config::Application {
        surgnav_config::load(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../config/examples/ventricular_catheter.toml"),
        )
        .unwrap()
    }

    fn intrinsics() -> Intrinsics {
        Intrinsics::new(640, 480, [500.0, 510.0], [320.0, 240.0], Distortion::None).unwrap()
    }

    fn frame(sequence: u64) -> CameraFrame {
        CameraFrame {
            sequence,
            capture_time_ns: 1_000 * sequence as i64,
            hmd_from_camera: Isometry3::translation(10.0, 0.0, 0.0),
            camera_id: 0,
            intrinsics_override: None,
            world_tracking: surgnav_core::frame::WorldTracking::Tracked,
            image: FrameImage::new(
                PixelFormat::Gray8,
                ImageEncoding::Raw { stride_bytes: 4 },
                4,
                2,
                bytes::Bytes::from(vec![7u8; 8]),
            )
            .unwrap(),
        }
    }

    fn body(body_id: &str, state: TrackingState, hmd_from_body: Isometry3<f64>) -> BodyUpdate {
        BodyUpdate {
            body_id: body_id.to_owned(),
            state,
            hmd_from_body: Some(hmd_from_body),
            quality: PoseQuality {
                reprojection_rms_px: 0.2,
                position_sigma_mm: 0.1,
                rotation_sigma_deg: 0.1,
                markers_used: 1,
                corners_used: 4,
            },
        }
    }

    fn update(bodies: Vec<BodyUpdate>, tools: Vec<ToolUpdate>) -> TrackingUpdate {
        TrackingUpdate {
            frame_sequence: 1,
            capture_time_ns: 1_000,
            bodies,
            tools,
            hmd_from_image: None,
            timings: StageTimings::default(),
            frames_dropped: 0,
            server_receive_ns: 0,
            server_send_ns: 0,
            camera_world_pose: surgnav_core::update::CameraWorldPose::Known,
        }
    }

    fn pinhole(p: Point3<f64>) -> [f64; 2] {
        [500.0 * p.x / p.z + 320.0, 510.0 * p.y / p.z + 240.0]
    }

    fn near(a: [f64; 2], b: [f64; 2]) -> bool {
        (a[0] - b[0]).abs() < PX_TOLERANCE && (a[1] - b[1]).abs() < PX_TOLERANCE
    }

    #[test]
    fn a_measured_bodys_markers_axes_and_tip_are_drawn_where_its_pose_puts_them() {
        let application = application();
        let hmd_from_body = Isometry3::from_parts(
            Translation3::new(30.0, -20.0, 400.0),
            UnitQuaternion::from_euler_angles(0.3, -0.2, 0.1),
        );
        let hmd_from_tip = hmd_from_body * Isometry3::translation(0.0, -130.0, -5.0);
        let viewed = ViewedFrame {
            device_id: "hl2-a".to_owned(),
            frame: frame(1),
            intrinsics: intrinsics(),
            update: update(
                vec![
                    body("pointer_50", TrackingState::Tracked, hmd_from_body),
                    // Held from an earlier frame: not measured here, not outlined.
                    body(
                        "head_reference",
                        TrackingState::Extended { age_s: 0.1 },
                        hmd_from_body,
                    ),
                ],
                vec![ToolUpdate {
                    tool_id: "pointer_50".to_owned(),
                    body_id: "pointer_50".to_owned(),
                    state: TrackingState::Tracked,
                    hmd_from_tip: Some(hmd_from_tip),
                }],
            ),
        };
        let overlay = overlay(&application, &viewed, "gray8");
        let camera_from_body = Isometry3::translation(-10.0, 0.0, 0.0) * hmd_from_body;
        let config = application.body("pointer_50").unwrap();
        assert_eq!(overlay.markers.len(), config.markers.len());
        for (outline, m) in overlay.markers.iter().zip(&config.markers) {
            assert_eq!(
                (outline.body_id.as_str(), outline.id),
                ("pointer_50", m.marker.id)
            );
            let h = m.marker.edge_mm / 2.0;
            let expected = [[-h, h], [h, h], [h, -h], [-h, -h]].map(|[x, y]| {
                pinhole(camera_from_body * m.body_from_marker * Point3::new(x, y, 0.0))
            });
            for (shown, want) in outline.corners_px.iter().zip(expected) {
                assert!(near(*shown, want), "{shown:?} vs {want:?}");
            }
        }
        assert_eq!(overlay.axes.len(), 1);
        let axes = &overlay.axes[0];
        assert!(near(
            axes.origin_px,
            pinhole(camera_from_body * Point3::origin())
        ));
        assert!(near(
            axes.x_px.unwrap(),
            pinhole(camera_from_body * Point3::new(AXIS_LENGTH_MM, 0.0, 0.0))
        ));
        let tip =
            pinhole(Isometry3::translation(-10.0, 0.0, 0.0) * hmd_from_tip * Point3::origin());
        assert_eq!(overlay.tips.len(), 1);
        assert!(near(overlay.tips[0].tip_px, tip));
        assert_eq!(
            overlay.bodies.iter().map(|b| b.state).collect::<Vec<_>>(),
            ["tracked", "extended"]
        );
    }

    #[test]
    fn lens_distortion_moves_an_off_axis_point_as_opencv_does() {
        let d = surgnav_core::camera::RadialTangential {
            k1: -0.2,
            k2: 0.05,
            p1: 0.001,
            p2: -0.002,
            ..Default::default()
        };
        let distorted = Intrinsics::new(
            640,
            480,
            [500.0, 500.0],
            [320.0, 240.0],
            Distortion::RadialTangential(d),
        )
        .unwrap();
        // x = 0.4, y = -0.2 on the normalised plane; OpenCV's formula written out.
        let (x, y) = (0.4, -0.2);
        let r2: f64 = x * x + y * y;
        let g = 1.0 + d.k1 * r2 + d.k2 * r2 * r2;
        let xd = x * g + 2.0 * d.p1 * x * y + d.p2 * (r2 + 2.0 * x * x);
        let yd = y * g + d.p1 * (r2 + 2.0 * y * y) + 2.0 * d.p2 * x * y;
        let shown = project_px(&distorted, &Point3::new(x * 300.0, y * 300.0, 300.0)).unwrap();
        assert!(
            near(shown, [500.0 * xd + 320.0, 500.0 * yd + 240.0]),
            "{shown:?}"
        );
        assert_eq!(project_px(&distorted, &Point3::new(0.0, 0.0, -1.0)), None);
    }

    /// The pipeline stand-in: answers every frame with the same update.
    struct Answer(TrackingUpdate);

    impl FrameProcessor for Answer {
        fn process(
            &mut self,
            frame: CameraFrame,
            _: &Intrinsics,
        ) -> Result<TrackingUpdate, FrameError> {
            Ok(TrackingUpdate {
                frame_sequence: frame.sequence,
                ..self.0.clone()
            })
        }
    }

    struct Factory;

    impl ProcessorFactory for Factory {
        fn create(&self, _: &str) -> Box<dyn FrameProcessor> {
            Box::new(Answer(update(Vec::new(), Vec::new())))
        }
    }

    #[tokio::test]
    async fn a_frame_is_kept_only_when_a_viewer_asks_and_its_pixels_are_shared_not_copied() {
        let views = CameraViews::new();
        let tap = CameraTap::new(Factory, views.clone());
        let mut processor = tap.create("hl2-a");
        for sequence in 1..=3 {
            processor.process(frame(sequence), &intrinsics()).unwrap();
        }
        // Nobody asked: nothing was kept.
        assert!(views.slot("hl2-a").latest.borrow().is_none());
        let asking = tokio::spawn({
            let views = views.clone();
            async move { views.newest("hl2-a", Duration::from_secs(30)).await }
        });
        // The viewer's request is in once its slot wants a frame.
        while !views.slot("hl2-a").wanted.load(Ordering::Acquire) {
            tokio::task::yield_now().await;
        }
        let sent = frame(4);
        let pixels = sent.image.data().as_ptr();
        processor.process(sent, &intrinsics()).unwrap();
        let viewed = asking.await.unwrap().unwrap();
        assert_eq!(
            (viewed.frame.sequence, viewed.update.frame_sequence),
            (4, 4)
        );
        assert_eq!(
            viewed.frame.image.data().as_ptr(),
            pixels,
            "the pixels were copied"
        );
        // One frame per request: the next is not kept until a viewer asks again.
        processor.process(frame(5), &intrinsics()).unwrap();
        assert!(!views.slot("hl2-a").wanted.load(Ordering::Acquire));
        let last = views
            .newest("hl2-a", Duration::from_millis(1))
            .await
            .unwrap();
        assert_eq!(last.frame.sequence, 4);
    }
}
