//! Offscreen rendering to images: tests, reports, benchmarks (Mesa's lavapipe works).

use std::path::Path;

use image::RgbaImage;

use crate::camera::{StereoView, View};
use crate::renderer::{FrameReport, Gpu, RenderError, SceneRenderer, Target};
use crate::scene::SceneState;

/// The offscreen colour format: sRGB, so images hold display values.
pub const HEADLESS_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8UnormSrgb;

const BYTES_PER_PIXEL: u32 = 4;

/// When a frame left the CPU and when the GPU had finished it, from the start of the call (s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameTimes {
    /// Until `queue.submit` returned.
    pub submit_s: f64,
    /// Until the GPU reported the frame complete.
    pub complete_s: f64,
}

/// Renders scenes into images of a fixed size.
#[derive(Debug)]
pub struct HeadlessRenderer {
    gpu: Gpu,
    renderer: SceneRenderer,
    width: u32,
    height: u32,
    targets: [(wgpu::Texture, wgpu::TextureView); 2],
    readback: wgpu::Buffer,
    padded_row_bytes: u32,
    last_report: FrameReport,
}

impl HeadlessRenderer {
    /// A renderer for `width` × `height` images on the default adapter.
    ///
    /// # Errors
    /// [`RenderError::NoAdapter`] (naming the driver package to install), [`RenderError::Device`],
    /// [`RenderError::TargetSize`].
    pub fn new(width: u32, height: u32) -> Result<Self, RenderError> {
        let gpu = Gpu::new(Gpu::default_instance(), None)?;
        Self::with_gpu(gpu, width, height)
    }

    /// A renderer on a given device.
    ///
    /// # Errors
    /// [`RenderError::TargetSize`], [`RenderError::Text`].
    pub fn with_gpu(gpu: Gpu, width: u32, height: u32) -> Result<Self, RenderError> {
        Self::with_gpu_samples(gpu, width, height, 1)
    }

    /// A renderer with 4x multisampling where the adapter supports it (as the window and the
    /// OpenXR backend use), for reports that should look like the headset.
    ///
    /// # Errors
    /// As [`HeadlessRenderer::new`].
    pub fn new_multisampled(width: u32, height: u32) -> Result<Self, RenderError> {
        let gpu = Gpu::new(Gpu::default_instance(), None)?;
        let samples = if gpu.supports_msaa4(HEADLESS_FORMAT) {
            4
        } else {
            1
        };
        Self::with_gpu_samples(gpu, width, height, samples)
    }

    fn with_gpu_samples(
        gpu: Gpu,
        width: u32,
        height: u32,
        samples: u32,
    ) -> Result<Self, RenderError> {
        let max = gpu.device.limits().max_texture_dimension_2d;
        if width == 0 || height == 0 || width > max || height > max {
            return Err(RenderError::TargetSize { width, height, max });
        }
        let renderer =
            SceneRenderer::with_samples(&gpu.device, &gpu.queue, HEADLESS_FORMAT, samples)?;
        let target = || {
            let texture = gpu.device.create_texture(&wgpu::TextureDescriptor {
                label: Some("headless colour"),
                size: wgpu::Extent3d {
                    width,
                    height,
                    depth_or_array_layers: 1,
                },
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format: HEADLESS_FORMAT,
                usage: wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
                view_formats: &[],
            });
            let view = texture.create_view(&Default::default());
            (texture, view)
        };
        let padded_row_bytes = (width * BYTES_PER_PIXEL)
            .div_ceil(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT)
            * wgpu::COPY_BYTES_PER_ROW_ALIGNMENT;
        let readback = gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: u64::from(padded_row_bytes) * u64::from(height) * 2,
            usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
            mapped_at_creation: false,
        });
        Ok(Self {
            targets: [target(), target()],
            gpu,
            renderer,
            width,
            height,
            readback,
            padded_row_bytes,
            last_report: FrameReport::default(),
        })
    }

    /// Image size, px.
    pub fn size_px(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    /// The adapter in use, for reports.
    pub fn adapter_description(&self) -> String {
        self.gpu.adapter_description()
    }

    /// The scene renderer (background, overlay options).
    pub fn renderer_mut(&mut self) -> &mut SceneRenderer {
        &mut self.renderer
    }

    /// What the last frame drew.
    pub fn last_report(&self) -> &FrameReport {
        &self.last_report
    }

    /// Renders one view and reads it back.
    ///
    /// # Errors
    /// [`RenderError::Readback`].
    pub fn render(&mut self, scene: &SceneState, view: &View) -> Result<RgbaImage, RenderError> {
        let mut images = self.render_views(scene, std::slice::from_ref(view))?;
        images
            .pop()
            .ok_or_else(|| RenderError::Readback("no image".into()))
    }

    /// Renders both eyes of a stereo frame in one submission and reads them back, left first.
    ///
    /// # Errors
    /// [`RenderError::Readback`].
    pub fn render_stereo(
        &mut self,
        scene: &SceneState,
        stereo: &StereoView,
    ) -> Result<[RgbaImage; 2], RenderError> {
        let mut images = self.render_views(scene, &stereo.views())?.into_iter();
        match (images.next(), images.next()) {
            (Some(left), Some(right)) => Ok([left, right]),
            _ => Err(RenderError::Readback("stereo frame incomplete".into())),
        }
    }

    /// Renders without reading back (what a display does) and waits until the GPU finished, so
    /// timings measure the whole frame. Returns when the frame was submitted and when it was
    /// complete, measured from the call.
    ///
    /// # Errors
    /// [`RenderError::Readback`] if waiting for the device fails.
    pub fn render_only(
        &mut self,
        scene: &SceneState,
        views: &[View],
    ) -> Result<FrameTimes, RenderError> {
        let start = std::time::Instant::now();
        let targets = targets_for(&self.targets, views, (self.width, self.height));
        let (report, submission) = self.renderer.render(scene, &targets);
        let submitted = start.elapsed();
        self.last_report = report;
        self.gpu
            .device
            .poll(wgpu::PollType::Wait {
                submission_index: Some(submission),
                timeout: None,
            })
            .map_err(|e| RenderError::Readback(e.to_string()))?;
        Ok(FrameTimes {
            submit_s: submitted.as_secs_f64(),
            complete_s: start.elapsed().as_secs_f64(),
        })
    }

    fn render_views(
        &mut self,
        scene: &SceneState,
        views: &[View],
    ) -> Result<Vec<RgbaImage>, RenderError> {
        let views = &views[..views.len().min(2)];
        let targets = targets_for(&self.targets, views, (self.width, self.height));
        let (report, _) = self.renderer.render(scene, &targets);
        self.last_report = report;
        let mut encoder = self
            .gpu
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("readback"),
            });
        let image_bytes = u64::from(self.padded_row_bytes) * u64::from(self.height);
        for (index, (texture, _)) in self.targets.iter().take(views.len()).enumerate() {
            encoder.copy_texture_to_buffer(
                wgpu::TexelCopyTextureInfo {
                    texture,
                    mip_level: 0,
                    origin: wgpu::Origin3d::ZERO,
                    aspect: wgpu::TextureAspect::All,
                },
                wgpu::TexelCopyBufferInfo {
                    buffer: &self.readback,
                    layout: wgpu::TexelCopyBufferLayout {
                        offset: index as u64 * image_bytes,
                        bytes_per_row: Some(self.padded_row_bytes),
                        rows_per_image: Some(self.height),
                    },
                },
                wgpu::Extent3d {
                    width: self.width,
                    height: self.height,
                    depth_or_array_layers: 1,
                },
            );
        }
        let submission = self.gpu.queue.submit([encoder.finish()]);
        let slice = self.readback.slice(..);
        let (sender, receiver) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |result| {
            let _ = sender.send(result);
        });
        self.gpu
            .device
            .poll(wgpu::PollType::Wait {
                submission_index: Some(submission),
                timeout: None,
            })
            .map_err(|e| RenderError::Readback(e.to_string()))?;
        receiver
            .recv()
            .map_err(|e| RenderError::Readback(e.to_string()))?
            .map_err(|e| RenderError::Readback(e.to_string()))?;
        let mut images = Vec::with_capacity(views.len());
        {
            let data = slice.get_mapped_range();
            let row = (self.width * BYTES_PER_PIXEL) as usize;
            for index in 0..views.len() {
                let mut pixels = Vec::with_capacity(row * self.height as usize);
                for y in 0..self.height as usize {
                    let start = index * image_bytes as usize + y * self.padded_row_bytes as usize;
                    let bytes = data
                        .get(start..start + row)
                        .ok_or_else(|| RenderError::Readback("mapped range too short".into()))?;
                    pixels.extend_from_slice(bytes);
                }
                images.push(
                    RgbaImage::from_raw(self.width, self.height, pixels)
                        .ok_or_else(|| RenderError::Readback("image size mismatch".into()))?,
                );
            }
        }
        self.readback.unmap();
        Ok(images)
    }
}

fn targets_for<'a>(
    textures: &'a [(wgpu::Texture, wgpu::TextureView)],
    views: &[View],
    size_px: (u32, u32),
) -> Vec<Target<'a>> {
    views
        .iter()
        .zip(textures)
        .map(|(view, (_, colour))| Target {
            view: *view,
            colour,
            size_px,
        })
        .collect()
}

/// Writes an image as PNG.
///
/// # Errors
/// [`RenderError::Image`] naming the file.
pub fn save_png(image: &RgbaImage, path: &Path) -> Result<(), RenderError> {
    image.save(path).map_err(|e| RenderError::Image {
        path: path.display().to_string(),
        reason: e.to_string(),
    })
}
