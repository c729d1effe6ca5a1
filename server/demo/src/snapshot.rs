//! PNG snapshots of a headset's view: the headset's camera image with the
//! overlay drawn by the headset renderer (`surgnav-render`, wgpu) for the
//! same camera pose and the update the headset received. An optical
//! see-through display adds its light to the world, so the overlay is added
//! to the camera image, as the wearer would see it.

use std::path::{Path, PathBuf};

use nalgebra::Isometry3;
use surgnav_config::Application;
use surgnav_core::camera::Intrinsics;
use surgnav_core::update::TrackingUpdate;
use surgnav_render::{HeadlessRenderer, Projection, SceneState, View};

/// Near and far clip planes of the snapshot camera (mm).
const CLIP_MM: [f64; 2] = [20.0, 5000.0];

pub struct Snapshots {
    renderer: Result<HeadlessRenderer, String>,
    scene: SceneState,
    intrinsics: Intrinsics,
    out: PathBuf,
    pub written: Vec<PathBuf>,
}

impl Snapshots {
    pub fn new(application: &Application, intrinsics: Intrinsics, out: &Path) -> Self {
        let renderer = HeadlessRenderer::new(intrinsics.width_px(), intrinsics.height_px())
            .map_err(|e| e.to_string());
        Self {
            renderer,
            scene: SceneState::from_application(application),
            intrinsics,
            out: out.to_owned(),
            written: Vec::new(),
        }
    }

    /// Why no snapshot can be taken (no Vulkan driver), if so.
    pub fn unavailable(&self) -> Option<&str> {
        self.renderer.as_ref().err().map(String::as_str)
    }

    /// Writes `<out>/<name>.png`: `gray` (the camera frame, `width` × `height`)
    /// seen from `hmd_from_camera`, with the overlay for `update`.
    pub fn take(
        &mut self,
        name: &str,
        update: &TrackingUpdate,
        hmd_from_camera: &Isometry3<f64>,
        gray: &[u8],
    ) -> Result<(), String> {
        let renderer = self.renderer.as_mut().map_err(|e| e.clone())?;
        self.scene.apply_update(update);
        let projection = Projection::from_intrinsics(&self.intrinsics, CLIP_MM[0], CLIP_MM[1])
            .map_err(|e| e.to_string())?;
        let view = View {
            hmd_from_eye: *hmd_from_camera,
            projection,
        };
        let mut image = renderer
            .render(&self.scene, &view)
            .map_err(|e| e.to_string())?;
        let (width, height) = image.dimensions();
        if gray.len() != (width as usize) * (height as usize) {
            return Err(format!(
                "camera frame has {} bytes for a {width}x{height} view",
                gray.len()
            ));
        }
        for (pixel, &g) in image.pixels_mut().zip(gray) {
            for c in 0..3 {
                pixel.0[c] = pixel.0[c].saturating_add(g);
            }
            pixel.0[3] = 255;
        }
        std::fs::create_dir_all(&self.out).map_err(|e| format!("{}: {e}", self.out.display()))?;
        let path = self.out.join(format!("{name}.png"));
        surgnav_render::save_png(&image, &path).map_err(|e| e.to_string())?;
        self.written.push(path);
        Ok(())
    }
}
