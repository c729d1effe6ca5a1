//! A desktop window (winit) showing one eye of a headset: each redraw takes the newest inputs
//! from the [`FrameLoop`]'s shared cells, asks its [`ViewSource`] for the eye (and, for video
//! see-through, the camera image behind the scene) and draws the scene with its overlay.
//! Presentation is FIFO (vsync), so the loop runs at the display's rate and never waits for
//! anything but the display.
//!
//! Keys: `m` models on/off, `o` model opacity, `t` trajectories on/off, `l` landmarks on/off,
//! `g` numeric guidance on/off, `n` next trajectory, `a` nearest trajectory, `s` screenshot
//! (PNG, with a JSON sidecar of what the frame showed), `q` or Esc closes.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use winit::application::ApplicationHandler;
use winit::event::{ElementState, KeyEvent, WindowEvent};
use winit::event_loop::{ActiveEventLoop, ControlFlow, EventLoop};
use winit::keyboard::{Key, NamedKey};
use winit::window::{Window, WindowId};

use crate::background::BackgroundImage;
use crate::camera::{DEFAULT_FAR_MM, DEFAULT_NEAR_MM, Projection, View};
use crate::display::{FrameInputs, FrameLoop};
use crate::renderer::{FrameReport, Gpu, RenderError, SceneRenderer, Target};
use crate::scene::{ItemId, ItemKind, SceneError, SceneState};

/// The eye one window frame is drawn for, and what is behind the scene.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameView {
    /// The eye (pose in the headset's world, projection).
    pub view: View,
    /// The camera image behind the scene (video see-through), or the background colour.
    pub background: Option<Arc<BackgroundImage>>,
    /// Facts about the frame for screenshot sidecars (`name`, JSON value), e.g. which camera
    /// frame and which update it shows.
    pub facts: Vec<(String, serde_json::Value)>,
}

/// Decides each window frame's eye: the simulated headset's head pose
/// ([`HeadView`]), or a headset client's camera with its image (video see-through).
pub trait ViewSource {
    /// Called once per frame, after [`FrameLoop::step`] and before drawing; may change the scene
    /// (status lines). `size_px` is the window's drawable size.
    ///
    /// # Errors
    /// A message when no view can be made (shown in the log; the frame is skipped).
    fn frame_view(
        &mut self,
        inputs: &FrameInputs,
        scene: &mut SceneState,
        size_px: (u32, u32),
    ) -> Result<FrameView, String>;
}

/// The newest head pose seen through a symmetric frustum (a simulated optical see-through eye).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadView {
    /// Horizontal field of view, degrees.
    pub horizontal_fov_deg: f64,
}

impl ViewSource for HeadView {
    fn frame_view(
        &mut self,
        inputs: &FrameInputs,
        _scene: &mut SceneState,
        (width, height): (u32, u32),
    ) -> Result<FrameView, String> {
        let hmd_from_eye = inputs
            .head
            .map_or_else(nalgebra::Isometry3::identity, |h| h.hmd_from_head);
        let projection = Projection::symmetric(
            self.horizontal_fov_deg,
            f64::from(width) / f64::from(height),
            DEFAULT_NEAR_MM,
            DEFAULT_FAR_MM,
        )
        .map_err(|e| e.to_string())?;
        Ok(FrameView {
            view: View {
                hmd_from_eye,
                projection,
            },
            background: None,
            facts: Vec::new(),
        })
    }
}

/// How the window looks.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowOptions {
    /// Title.
    pub title: String,
    /// Initial inner size, px.
    pub size_px: (u32, u32),
    /// Horizontal field of view of the simulated eye (degrees). HoloLens 2 is about 43°; a
    /// wider view helps on a desktop.
    pub horizontal_fov_deg: f64,
    /// Close after this many frames (for smoke tests), or run until closed.
    pub max_frames: Option<u64>,
    /// Background (linear RGBA): dark grey on a desktop, where black is not see-through.
    pub background: [f64; 4],
    /// Where screenshots go (`s`, or `screenshot_every_s`).
    pub screenshot_dir: PathBuf,
    /// Also take a screenshot every this many seconds (tests watch the screen this way).
    pub screenshot_every_s: Option<f64>,
}

impl Default for WindowOptions {
    fn default() -> Self {
        Self {
            title: "surgnav: simulated headset view".into(),
            size_px: (1280, 720),
            horizontal_fov_deg: 60.0,
            max_frames: None,
            background: [0.02, 0.02, 0.025, 1.0],
            screenshot_dir: PathBuf::from("."),
            screenshot_every_s: None,
        }
    }
}

struct Running {
    window: Arc<Window>,
    surface: wgpu::Surface<'static>,
    config: wgpu::SurfaceConfiguration,
    gpu: Gpu,
    renderer: SceneRenderer,
}

struct App {
    frame_loop: FrameLoop,
    source: Box<dyn ViewSource>,
    options: WindowOptions,
    screenshot_requested: bool,
    screenshots_taken: u64,
    last_screenshot: Option<std::time::Instant>,
    running: Option<Running>,
    error: Option<RenderError>,
    frames: u64,
    active_trajectory: Option<usize>,
}

impl App {
    fn start(&mut self, event_loop: &ActiveEventLoop) -> Result<Running, RenderError> {
        let (width, height) = self.options.size_px;
        let attributes = Window::default_attributes()
            .with_title(self.options.title.clone())
            .with_inner_size(winit::dpi::PhysicalSize::new(width, height));
        let window = Arc::new(
            event_loop
                .create_window(attributes)
                .map_err(|e| RenderError::Surface(e.to_string()))?,
        );
        let instance = Gpu::default_instance();
        let surface = instance
            .create_surface(window.clone())
            .map_err(|e| RenderError::Surface(e.to_string()))?;
        let gpu = Gpu::new(instance, Some(&surface))?;
        let caps = surface.get_capabilities(&gpu.adapter);
        let format = caps
            .formats
            .iter()
            .copied()
            .find(wgpu::TextureFormat::is_srgb)
            .or_else(|| caps.formats.first().copied())
            .ok_or_else(|| RenderError::Surface("the surface supports no format".into()))?;
        let size = window.inner_size();
        // Screenshots copy the presented image itself where the surface allows it.
        let usage = if caps.usages.contains(wgpu::TextureUsages::COPY_SRC) {
            wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC
        } else {
            wgpu::TextureUsages::RENDER_ATTACHMENT
        };
        let config = wgpu::SurfaceConfiguration {
            usage,
            format,
            width: size.width.max(1),
            height: size.height.max(1),
            desired_maximum_frame_latency: 2,
            present_mode: wgpu::PresentMode::Fifo,
            alpha_mode: caps
                .alpha_modes
                .first()
                .copied()
                .unwrap_or(wgpu::CompositeAlphaMode::Auto),
            view_formats: vec![],
        };
        surface.configure(&gpu.device, &config);
        let samples = if gpu.supports_msaa4(format) { 4 } else { 1 };
        let mut renderer = SceneRenderer::with_samples(&gpu.device, &gpu.queue, format, samples)?;
        renderer.background = self.options.background;
        tracing::info!(
            adapter = gpu.adapter_description(),
            ?format,
            "window started"
        );
        Ok(Running {
            window,
            surface,
            config,
            gpu,
            renderer,
        })
    }

    fn redraw(&mut self, event_loop: &ActiveEventLoop) -> Result<(), RenderError> {
        let Some(running) = &mut self.running else {
            return Ok(());
        };
        let frame = match running.surface.get_current_texture() {
            wgpu::CurrentSurfaceTexture::Success(frame)
            | wgpu::CurrentSurfaceTexture::Suboptimal(frame) => frame,
            wgpu::CurrentSurfaceTexture::Outdated | wgpu::CurrentSurfaceTexture::Lost => {
                running
                    .surface
                    .configure(&running.gpu.device, &running.config);
                running.window.request_redraw();
                return Ok(());
            }
            wgpu::CurrentSurfaceTexture::Timeout
            | wgpu::CurrentSurfaceTexture::Occluded
            | wgpu::CurrentSurfaceTexture::Validation => {
                running.window.request_redraw();
                return Ok(());
            }
        };
        // The newest head pose and tracking, read after the (possibly waiting) acquire, as late
        // as possible before drawing.
        let inputs = self.frame_loop.step();
        let (width, height) = (running.config.width, running.config.height);
        let frame_view =
            match self
                .source
                .frame_view(&inputs, self.frame_loop.scene_mut(), (width, height))
            {
                Ok(view) => view,
                Err(reason) => {
                    tracing::warn!(reason, "no view for this frame");
                    running.window.request_redraw();
                    return Ok(());
                }
            };
        if let Err(error) = running
            .renderer
            .set_background_image(frame_view.background.as_deref())
        {
            tracing::warn!(%error, "camera image not shown");
            let _ = running.renderer.set_background_image(None);
        }
        let colour = frame.texture.create_view(&Default::default());
        let target = Target {
            view: frame_view.view,
            colour: &colour,
            size_px: (width, height),
        };
        let (report, _) = running.renderer.render(self.frame_loop.scene(), &[target]);
        let periodic = self.options.screenshot_every_s.is_some_and(|every_s| {
            self.last_screenshot
                .is_none_or(|t| t.elapsed().as_secs_f64() >= every_s)
        });
        if self.screenshot_requested || periodic {
            self.screenshot_requested = false;
            self.last_screenshot = Some(std::time::Instant::now());
            self.screenshots_taken += 1;
            let stem = self
                .options
                .screenshot_dir
                .join(format!("surgnav-{:05}", self.screenshots_taken));
            let facts = Facts {
                window_frame: self.frames,
                now_ns: inputs.now_ns,
                report: &report,
                view: &frame_view,
                scene: self.frame_loop.scene(),
            };
            match screenshot(
                &running.gpu,
                &frame.texture,
                running.config.format,
                &stem,
                &facts,
            ) {
                Ok(path) => tracing::info!(path = %path.display(), "screenshot"),
                Err(error) => tracing::warn!(%error, "screenshot failed"),
            }
        }
        running.window.pre_present_notify();
        frame.present();
        self.frames += 1;
        if self
            .options
            .max_frames
            .is_some_and(|max| self.frames >= max)
        {
            event_loop.exit();
        } else {
            running.window.request_redraw();
        }
        Ok(())
    }

    /// The wearer's controls (see the module documentation).
    fn key(&mut self, event_loop: &ActiveEventLoop, key: &str) {
        match key {
            "q" => return event_loop.exit(),
            "s" => {
                self.screenshot_requested = true;
                return;
            }
            "g" => {
                if let Some(running) = &mut self.running {
                    let options = &mut running.renderer.overlay_options;
                    options.guidance = !options.guidance;
                }
                return;
            }
            _ => {}
        }
        if let Err(error) = scene_key(
            self.frame_loop.scene_mut(),
            key,
            &mut self.active_trajectory,
        ) {
            tracing::warn!(%error, key, "key refused");
        }
    }

    fn fail(&mut self, event_loop: &ActiveEventLoop, error: RenderError) {
        self.error = Some(error);
        event_loop.exit();
    }
}

impl ApplicationHandler for App {
    fn resumed(&mut self, event_loop: &ActiveEventLoop) {
        if self.running.is_some() {
            return;
        }
        match self.start(event_loop) {
            Ok(running) => {
                running.window.request_redraw();
                self.running = Some(running);
            }
            Err(error) => self.fail(event_loop, error),
        }
    }

    fn window_event(&mut self, event_loop: &ActiveEventLoop, _id: WindowId, event: WindowEvent) {
        match event {
            WindowEvent::CloseRequested => event_loop.exit(),
            WindowEvent::KeyboardInput {
                event:
                    KeyEvent {
                        logical_key: Key::Named(NamedKey::Escape),
                        state: ElementState::Pressed,
                        ..
                    },
                ..
            } => event_loop.exit(),
            WindowEvent::KeyboardInput {
                event:
                    KeyEvent {
                        logical_key: Key::Character(key),
                        state: ElementState::Pressed,
                        ..
                    },
                ..
            } => self.key(event_loop, key.as_str()),
            WindowEvent::Resized(size) => {
                if let Some(running) = &mut self.running {
                    running.config.width = size.width.max(1);
                    running.config.height = size.height.max(1);
                    running
                        .surface
                        .configure(&running.gpu.device, &running.config);
                    running.window.request_redraw();
                }
            }
            WindowEvent::RedrawRequested => {
                if let Err(error) = self.redraw(event_loop) {
                    self.fail(event_loop, error);
                }
            }
            _ => {}
        }
    }
}

/// The wearer's keys that change the scene (see the module documentation): `m`, `t`, `l`
/// toggle models, trajectories, landmarks (all shown when any was hidden, else all hidden), `o`
/// steps the models' opacity, `n` guides to the next trajectory (the first on the first press;
/// `active` is the one guided to), `a` to the nearest. Other keys change nothing.
///
/// # Errors
/// A [`SceneError`] the scene gave (the change is not made).
pub fn scene_key(
    scene: &mut SceneState,
    key: &str,
    active: &mut Option<usize>,
) -> Result<(), SceneError> {
    let of_kind = |kind: ItemKind| -> Vec<ItemId> {
        scene
            .items()
            .filter(|(_, item)| item.kind == kind)
            .map(|(id, _)| id)
            .collect()
    };
    let models = of_kind(ItemKind::Model);
    let trajectories = of_kind(ItemKind::Trajectory);
    let landmarks = of_kind(ItemKind::Landmark);
    let toggle = |scene: &mut SceneState, ids: &[ItemId]| {
        let show = ids
            .iter()
            .any(|&id| scene.item(id).is_some_and(|i| !i.appearance.visible));
        ids.iter()
            .try_for_each(|&id| scene.update_appearance(id, |a| a.visible = show))
    };
    match key {
        "m" => toggle(scene, &models),
        "t" => toggle(scene, &trajectories),
        "l" => toggle(scene, &landmarks),
        "o" => models.iter().try_for_each(|&id| {
            scene.update_appearance(id, |a| {
                a.opacity = match a.opacity {
                    o if o > 0.75 => 0.5,
                    o if o > 0.35 => 0.2,
                    _ => 1.0,
                };
            })
        }),
        "n" if !trajectories.is_empty() => {
            let next = active.map_or(0, |i| (i + 1) % trajectories.len());
            *active = Some(next);
            scene.set_active_trajectory(trajectories.get(next).copied())
        }
        "a" => {
            *active = None;
            scene.set_active_trajectory(None)
        }
        _ => Ok(()),
    }
}

/// Opens the window and runs the display loop until it is closed (or `max_frames` is reached).
/// Must be called on the main thread (a platform rule); the network side writes into
/// `frame_loop.inputs()` from other threads.
///
/// # Errors
/// [`RenderError::Surface`] when no window can be opened (no display), or any error of
/// [`Gpu::new`] and [`SceneRenderer::new`].
pub fn run_window(frame_loop: FrameLoop, options: WindowOptions) -> Result<u64, RenderError> {
    let source = HeadView {
        horizontal_fov_deg: options.horizontal_fov_deg,
    };
    run_window_with(frame_loop, options, Box::new(source))
}

/// Like [`run_window`], with each frame's eye and background decided by `source` (a headset
/// client's video see-through).
///
/// # Errors
/// As [`run_window`].
pub fn run_window_with(
    frame_loop: FrameLoop,
    options: WindowOptions,
    source: Box<dyn ViewSource>,
) -> Result<u64, RenderError> {
    let event_loop = EventLoop::new().map_err(|e| RenderError::Surface(e.to_string()))?;
    event_loop.set_control_flow(ControlFlow::Poll);
    let mut app = App {
        frame_loop,
        source,
        options,
        screenshot_requested: false,
        screenshots_taken: 0,
        last_screenshot: None,
        running: None,
        error: None,
        frames: 0,
        active_trajectory: None,
    };
    event_loop
        .run_app(&mut app)
        .map_err(|e| RenderError::Surface(e.to_string()))?;
    match app.error {
        Some(error) => Err(error),
        None => Ok(app.frames),
    }
}

/// What a screenshot's sidecar records.
struct Facts<'a> {
    window_frame: u64,
    now_ns: i64,
    report: &'a FrameReport,
    view: &'a FrameView,
    scene: &'a SceneState,
}

impl Facts<'_> {
    fn to_json(&self) -> serde_json::Value {
        let m = self.view.view.hmd_from_eye.to_homogeneous();
        let rows: Vec<Vec<f64>> = (0..4)
            .map(|r| (0..4).map(|c| m[(r, c)]).collect())
            .collect();
        let mut object = serde_json::Map::new();
        object.insert("window_frame".into(), self.window_frame.into());
        object.insert("now_ns".into(), self.now_ns.into());
        object.insert("hmd_from_eye".into(), rows.into());
        object.insert(
            "tangents".into(),
            self.view.view.projection.tangents().to_vec().into(),
        );
        object.insert("texts".into(), self.report.texts.clone().into());
        object.insert(
            "warning".into(),
            self.report
                .warning
                .clone()
                .map_or(serde_json::Value::Null, Into::into),
        );
        object.insert(
            "alarm".into(),
            self.scene
                .alarm()
                .map_or(serde_json::Value::Null, |a| a.to_owned().into()),
        );
        object.insert("alarms".into(), self.scene.alarms().to_vec().into());
        object.insert(
            "registration_shown".into(),
            self.scene.hmd_from_image().is_some().into(),
        );
        for (name, value) in &self.view.facts {
            object.insert(name.clone(), value.clone());
        }
        serde_json::Value::Object(object)
    }
}

/// Copies the presented image to `STEM.png` (and the frame's facts to `STEM.json`); returns the
/// PNG's path. Waits for the GPU: a screenshot costs the display loop one frame.
fn screenshot(
    gpu: &Gpu,
    texture: &wgpu::Texture,
    format: wgpu::TextureFormat,
    stem: &Path,
    facts: &Facts<'_>,
) -> Result<PathBuf, RenderError> {
    if !texture.usage().contains(wgpu::TextureUsages::COPY_SRC) {
        return Err(RenderError::Readback(
            "this window's surface cannot be copied (no COPY_SRC)".into(),
        ));
    }
    let swap_red_blue = match format {
        wgpu::TextureFormat::Bgra8Unorm | wgpu::TextureFormat::Bgra8UnormSrgb => true,
        wgpu::TextureFormat::Rgba8Unorm | wgpu::TextureFormat::Rgba8UnormSrgb => false,
        other => {
            return Err(RenderError::Readback(format!(
                "screenshots of a {other:?} surface are not supported"
            )));
        }
    };
    let (width, height) = (texture.width(), texture.height());
    let row = width * 4;
    let padded =
        row.div_ceil(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT) * wgpu::COPY_BYTES_PER_ROW_ALIGNMENT;
    let buffer = gpu.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("screenshot"),
        size: u64::from(padded) * u64::from(height),
        usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
        mapped_at_creation: false,
    });
    let mut encoder = gpu
        .device
        .create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("screenshot"),
        });
    encoder.copy_texture_to_buffer(
        wgpu::TexelCopyTextureInfo {
            texture,
            mip_level: 0,
            origin: wgpu::Origin3d::ZERO,
            aspect: wgpu::TextureAspect::All,
        },
        wgpu::TexelCopyBufferInfo {
            buffer: &buffer,
            layout: wgpu::TexelCopyBufferLayout {
                offset: 0,
                bytes_per_row: Some(padded),
                rows_per_image: Some(height),
            },
        },
        wgpu::Extent3d {
            width,
            height,
            depth_or_array_layers: 1,
        },
    );
    let submission = gpu.queue.submit([encoder.finish()]);
    let slice = buffer.slice(..);
    let (sender, receiver) = std::sync::mpsc::channel();
    slice.map_async(wgpu::MapMode::Read, move |result| {
        let _ = sender.send(result);
    });
    gpu.device
        .poll(wgpu::PollType::Wait {
            submission_index: Some(submission),
            timeout: None,
        })
        .map_err(|e| RenderError::Readback(e.to_string()))?;
    receiver
        .recv()
        .map_err(|e| RenderError::Readback(e.to_string()))?
        .map_err(|e| RenderError::Readback(e.to_string()))?;
    let mut pixels = Vec::with_capacity(row as usize * height as usize);
    {
        let data = slice.get_mapped_range();
        for y in 0..height as usize {
            let start = y * padded as usize;
            let bytes = data
                .get(start..start + row as usize)
                .ok_or_else(|| RenderError::Readback("mapped range too short".into()))?;
            pixels.extend_from_slice(bytes);
        }
    }
    buffer.unmap();
    if swap_red_blue {
        for pixel in pixels.chunks_exact_mut(4) {
            pixel.swap(0, 2);
        }
    }
    // The presented image is opaque whatever alpha the shaders left.
    for pixel in pixels.chunks_exact_mut(4) {
        pixel[3] = 255;
    }
    let image = image::RgbaImage::from_raw(width, height, pixels)
        .ok_or_else(|| RenderError::Readback("image size mismatch".into()))?;
    let png = stem.with_extension("png");
    let json = stem.with_extension("json");
    let write_err = |path: &Path, e: &dyn std::fmt::Display| RenderError::Image {
        path: path.display().to_string(),
        reason: e.to_string(),
    };
    // Each file is written whole under a temporary name, then renamed; the sidecar last, so a
    // reader that finds it finds the complete PNG beside it.
    let png_partial = stem.with_extension("partial.png");
    crate::headless::save_png(&image, &png_partial)?;
    std::fs::rename(&png_partial, &png).map_err(|e| write_err(&png, &e))?;
    let text = serde_json::to_string_pretty(&facts.to_json()).map_err(|e| write_err(&json, &e))?;
    let json_partial = stem.with_extension("partial.json");
    std::fs::write(&json_partial, text).map_err(|e| write_err(&json, &e))?;
    std::fs::rename(&json_partial, &json).map_err(|e| write_err(&json, &e))?;
    Ok(png)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::Appearance;
    use nalgebra::Point3;
    use surgnav_config::Colour;

    fn scene() -> SceneState {
        let mut scene = SceneState::new();
        let grey = Appearance::opaque(Colour {
            r: 128,
            g: 128,
            b: 128,
        });
        for name in ["one", "two"] {
            scene
                .add_trajectory(
                    name,
                    Point3::origin(),
                    Point3::new(0.0, 0.0, 100.0),
                    &[],
                    grey,
                )
                .unwrap();
        }
        scene
            .add_landmark("nasion", Point3::origin(), 3.0, grey)
            .unwrap();
        scene
    }

    fn visible(scene: &SceneState, kind: ItemKind, name: &str) -> bool {
        let id = scene.find(kind, name).unwrap();
        scene.item(id).unwrap().appearance.visible
    }

    #[test]
    fn layer_keys_hide_then_show_their_kind_only() {
        let mut scene = scene();
        let mut active = None;
        scene_key(&mut scene, "t", &mut active).unwrap();
        assert!(!visible(&scene, ItemKind::Trajectory, "one"));
        assert!(!visible(&scene, ItemKind::Trajectory, "two"));
        assert!(visible(&scene, ItemKind::Landmark, "nasion"));
        scene_key(&mut scene, "t", &mut active).unwrap();
        assert!(visible(&scene, ItemKind::Trajectory, "one"));
        scene_key(&mut scene, "l", &mut active).unwrap();
        assert!(!visible(&scene, ItemKind::Landmark, "nasion"));
        assert!(visible(&scene, ItemKind::Trajectory, "two"));
    }

    #[test]
    fn next_trajectory_starts_at_the_first_and_cycles_and_a_returns_to_the_nearest() {
        let mut scene = scene();
        let mut active = None;
        let one = scene.find(ItemKind::Trajectory, "one");
        let two = scene.find(ItemKind::Trajectory, "two");
        let guided = |scene: &SceneState| scene.active_trajectory();
        scene_key(&mut scene, "n", &mut active).unwrap();
        assert_eq!(guided(&scene), one);
        scene_key(&mut scene, "n", &mut active).unwrap();
        assert_eq!(guided(&scene), two);
        scene_key(&mut scene, "n", &mut active).unwrap();
        assert_eq!(guided(&scene), one);
        scene_key(&mut scene, "a", &mut active).unwrap();
        assert_eq!(guided(&scene), None);
        assert_eq!(active, None);
    }
}
