//! Synthetic headset frames for the benchmarks: the simulator's
//! head-motion scenario of an application, rendered once into memory with
//! the pose the headset reports and the truth of each frame.

use std::path::Path;

use bytes::Bytes;
use surgnav_core::camera::Intrinsics;
use surgnav_hmd::source::surgnav_sim::camera::CameraPreset;
use surgnav_hmd::source::surgnav_sim::{ScenarioKind, ScenarioSettings, SimSettings, Simulator};
use surgnav_hmd::source::{CameraSpec, ReplayFrame, ReplayPixels, ReplaySource};

/// One rendered frame.
pub struct Frame {
    pub reported_hmd_from_camera: nalgebra::Isometry3<f64>,
    pub gray: Bytes,
    /// (body, true hmd_from_body) of the bodies in view.
    pub truth: Vec<(String, nalgebra::Isometry3<f64>)>,
}

pub struct Sequence {
    pub intrinsics: Intrinsics,
    pub frames: Vec<Frame>,
}

pub fn preset(width: u32, height: u32) -> CameraPreset {
    match (width, height) {
        (1920, 1080) => CameraPreset::Hl2Pv1920x1080,
        (760, 428) => CameraPreset::Hl2Pv760x428,
        _ => CameraPreset::Hl2Pv1280x720,
    }
}

/// `frames` frames of the head-motion scenario of `config` at 30 fps,
/// seen by the HoloLens 2 preset of that size (the simulator's defaults:
/// no headset errors, sensor noise off).
pub fn render(config: &Path, camera: CameraPreset, frames: usize) -> Sequence {
    let app = surgnav_config::load(config).unwrap();
    let fps = 30.0;
    let scene = surgnav_hmd::source::surgnav_sim::Scene::from_application(
        &app,
        ScenarioKind::HeadMotion,
        &ScenarioSettings {
            duration_s: frames as f64 / fps,
            ..ScenarioSettings::default()
        },
    )
    .unwrap();
    let simulator = Simulator::new(
        scene,
        camera.intrinsics().unwrap(),
        SimSettings {
            frames,
            fps,
            ..SimSettings::default()
        },
    )
    .unwrap();
    let intrinsics = *simulator.reported_intrinsics();
    let frames = (0..frames)
        .map(|index| {
            let frame = simulator.frame(index);
            Frame {
                reported_hmd_from_camera: frame.reported_hmd_from_camera,
                gray: Bytes::from(frame.image.data),
                truth: frame
                    .truth
                    .bodies
                    .iter()
                    .filter(|b| !b.markers.is_empty())
                    .map(|b| (b.name.clone(), b.hmd_from_body))
                    .collect(),
            }
        })
        .collect();
    Sequence { intrinsics, frames }
}

impl Sequence {
    /// A looping replay of the rendered frames, each with its reported pose.
    pub fn replay(&self) -> ReplaySource {
        ReplaySource::from_frames(
            CameraSpec {
                camera_id: 0,
                name: "sim head-motion".to_owned(),
                intrinsics: self.intrinsics,
            },
            self.frames
                .iter()
                .map(|f| ReplayFrame {
                    hmd_from_camera: f.reported_hmd_from_camera,
                    pixels: ReplayPixels::InMemory(f.gray.clone()),
                })
                .collect(),
            true,
        )
        .unwrap()
    }
}
