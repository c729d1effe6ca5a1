//! A desktop window (winit) showing one eye of a (simulated) headset: each redraw takes the
//! newest head pose and tracking from the [`FrameLoop`]'s shared inputs and draws the scene
//! with its overlay. Presentation is FIFO (vsync), so the loop runs at the display's rate and
//! never waits for anything but the display. Keys: `m` models on/off, `o` model opacity,
//! `n` next trajectory, `a` nearest trajectory, Esc closes.

use std::sync::Arc;

use winit::application::ApplicationHandler;
use winit::event::{ElementState, KeyEvent, WindowEvent};
use winit::event_loop::{ActiveEventLoop, ControlFlow, EventLoop};
use winit::keyboard::{Key, NamedKey};
use winit::window::{Window, WindowId};

use crate::camera::{DEFAULT_FAR_MM, DEFAULT_NEAR_MM, Projection, View};
use crate::display::FrameLoop;
use crate::renderer::{Gpu, RenderError, SceneRenderer, Target};
use crate::scene::{ItemId, ItemKind};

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
}

impl Default for WindowOptions {
    fn default() -> Self {
        Self {
            title: "surgnav: simulated headset view".into(),
            size_px: (1280, 720),
            horizontal_fov_deg: 60.0,
            max_frames: None,
            background: [0.02, 0.02, 0.025, 1.0],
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
    options: WindowOptions,
    running: Option<Running>,
    error: Option<RenderError>,
    frames: u64,
    active_trajectory: usize,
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
        let config = wgpu::SurfaceConfiguration {
            usage: wgpu::TextureUsages::RENDER_ATTACHMENT,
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
        let hmd_from_eye = inputs
            .head
            .map_or_else(nalgebra::Isometry3::identity, |h| h.hmd_from_head);
        let (width, height) = (running.config.width, running.config.height);
        let projection = Projection::symmetric(
            self.options.horizontal_fov_deg,
            f64::from(width) / f64::from(height),
            DEFAULT_NEAR_MM,
            DEFAULT_FAR_MM,
        )
        .map_err(|e| RenderError::Surface(e.to_string()))?;
        let colour = frame.texture.create_view(&Default::default());
        let target = Target {
            view: View {
                hmd_from_eye,
                projection,
            },
            colour: &colour,
            size_px: (width, height),
        };
        running.renderer.render(self.frame_loop.scene(), &[target]);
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

    /// The wearer's controls: `m` shows or hides the models, `o` cycles their opacity,
    /// `n` guides to the next trajectory, `a` back to the nearest one.
    fn key(&mut self, key: &str) {
        let scene = self.frame_loop.scene_mut();
        let models: Vec<ItemId> = scene
            .items()
            .filter(|(_, item)| item.kind == ItemKind::Model)
            .map(|(id, _)| id)
            .collect();
        let trajectories: Vec<ItemId> = scene
            .items()
            .filter(|(_, item)| item.kind == ItemKind::Trajectory)
            .map(|(id, _)| id)
            .collect();
        let result = match key {
            "m" => models
                .iter()
                .try_for_each(|&id| scene.update_appearance(id, |a| a.visible = !a.visible)),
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
                self.active_trajectory = (self.active_trajectory + 1) % trajectories.len();
                scene.set_active_trajectory(trajectories.get(self.active_trajectory).copied())
            }
            "a" => scene.set_active_trajectory(None),
            _ => Ok(()),
        };
        if let Err(error) = result {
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
            } => self.key(key.as_str()),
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

/// Opens the window and runs the display loop until it is closed (or `max_frames` is reached).
/// Must be called on the main thread (a platform rule); the network side writes into
/// `frame_loop.inputs()` from other threads.
///
/// # Errors
/// [`RenderError::Surface`] when no window can be opened (no display), or any error of
/// [`Gpu::new`] and [`SceneRenderer::new`].
pub fn run_window(frame_loop: FrameLoop, options: WindowOptions) -> Result<u64, RenderError> {
    let event_loop = EventLoop::new().map_err(|e| RenderError::Surface(e.to_string()))?;
    event_loop.set_control_flow(ControlFlow::Poll);
    let mut app = App {
        frame_loop,
        options,
        running: None,
        error: None,
        frames: 0,
        active_trajectory: 0,
    };
    event_loop
        .run_app(&mut app)
        .map_err(|e| RenderError::Surface(e.to_string()))?;
    match app.error {
        Some(error) => Err(error),
        None => Ok(app.frames),
    }
}
