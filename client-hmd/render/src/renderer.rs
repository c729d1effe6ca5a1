//! The GPU half: draws a [`SceneState`] for one or more [`View`]s into colour targets the caller
//! owns (an offscreen texture, a window's surface, an OpenXR swapchain image).
//!
//! Per view, in one render pass: opaque items with depth writes (back faces culled only for
//! meshes found closed and outward-wound, see [`RenderMesh::closed_outward`]); then blended items (transparent
//! material or opacity below 1) sorted back to front by their centroid's depth, each drawn
//! twice, back faces then front faces, depth-tested without writing depth, so a closed
//! transparent surface blends correctly over itself and over what is behind it; then the
//! overlay without depth. Lines (incision lines, tool extensions) are thin tubes, so they are
//! depth tested like every surface. Items of a simulated world ([`ItemKind::World`]) are drawn
//! first in a pass of their own; the overlay items then get a fresh depth buffer, as an optical
//! see-through display draws over reality and is never hidden by it. Transforms are composed in `f64` on the CPU
//! (`eye_from_item = eye_from_hmd * hmd_from_anchor`) and only the result is cast to `f32`,
//! so large world coordinates lose no precision.
//!
//! Colour targets should be sRGB formats (`*UnormSrgb`): shaders write linear colour.

use std::collections::HashMap;
use std::sync::Arc;

use nalgebra::Matrix4;
use surgnav_config::Material;
use wgpu::util::DeviceExt;

use crate::background::{BackgroundError, BackgroundImage, BackgroundPass};
use crate::camera::View;
use crate::mesh::RenderMesh;
use crate::overlay::{OverlayOptions, OverlayVertex, build_overlay, linear_rgba};
use crate::scene::{ItemKind, SceneState};
use crate::text::{ATLAS_SIZE, TextAtlas, TextError};

/// Depth buffer format.
pub const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;

/// The package that provides a software Vulkan driver on Debian (named in adapter errors).
pub const SOFTWARE_VULKAN_PACKAGE: &str = "mesa-vulkan-drivers";

/// Why rendering could not start or a frame could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// No adapter: no Vulkan driver is installed (or none that wgpu can use).
    #[error(
        "no GPU adapter found ({reason}); install a Vulkan driver, e.g. Mesa's software renderer: apt-get install {SOFTWARE_VULKAN_PACKAGE} libvulkan1 (deploy/install-deps.sh does)"
    )]
    NoAdapter {
        /// What wgpu said.
        reason: String,
    },
    /// The adapter refused a device.
    #[error("GPU device request failed: {0}")]
    Device(#[from] wgpu::RequestDeviceError),
    /// The text system could not start.
    #[error(transparent)]
    Text(#[from] TextError),
    /// Reading a frame back failed.
    #[error("reading the frame back failed: {0}")]
    Readback(String),
    /// A target size of zero or beyond the device's limit.
    #[error("render target {width}x{height} is empty or larger than the device allows ({max})")]
    TargetSize {
        /// Width, px.
        width: u32,
        /// Height, px.
        height: u32,
        /// The device's largest 2D texture side.
        max: u32,
    },
    /// The window or surface failed.
    #[error("surface: {0}")]
    Surface(String),
    /// Writing an image failed.
    #[error("writing {path}: {reason}")]
    Image {
        /// The file.
        path: String,
        /// Why.
        reason: String,
    },
}

/// A device and its queue, with the adapter's description.
#[derive(Debug, Clone)]
pub struct Gpu {
    /// The instance (needed to create surfaces).
    pub instance: wgpu::Instance,
    /// The adapter.
    pub adapter: wgpu::Adapter,
    /// The device.
    pub device: wgpu::Device,
    /// Its queue.
    pub queue: wgpu::Queue,
}

impl Gpu {
    /// Opens the first suitable adapter (Vulkan unless `WGPU_BACKEND` says otherwise), compatible
    /// with `surface` when one is given.
    ///
    /// # Errors
    /// [`RenderError::NoAdapter`] naming the package to install; [`RenderError::Device`].
    pub fn new(
        instance: wgpu::Instance,
        surface: Option<&wgpu::Surface<'_>>,
    ) -> Result<Self, RenderError> {
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: surface,
        }))
        .map_err(|e| RenderError::NoAdapter {
            reason: e.to_string(),
        })?;
        let (device, queue) =
            pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
                label: Some("surgnav-render"),
                required_features: wgpu::Features::empty(),
                required_limits:
                    wgpu::Limits::downlevel_defaults().using_resolution(adapter.limits()),
                ..Default::default()
            }))?;
        Ok(Self {
            instance,
            adapter,
            device,
            queue,
        })
    }

    /// An instance for the default backends (Vulkan; `WGPU_BACKEND` overrides).
    pub fn default_instance() -> wgpu::Instance {
        let mut descriptor = wgpu::InstanceDescriptor::new_without_display_handle();
        descriptor.backends = wgpu::Backends::from_env().unwrap_or(wgpu::Backends::VULKAN);
        wgpu::Instance::new(descriptor)
    }

    /// Whether 4x multisampling works with this colour format (and the depth format).
    pub fn supports_msaa4(&self, colour_format: wgpu::TextureFormat) -> bool {
        [colour_format, DEPTH_FORMAT].iter().all(|&format| {
            self.adapter
                .get_texture_format_features(format)
                .flags
                .sample_count_supported(4)
        })
    }

    /// The adapter's name and driver, for reports.
    pub fn adapter_description(&self) -> String {
        let info = self.adapter.get_info();
        format!("{} ({:?}, {})", info.name, info.backend, info.driver_info)
    }
}

#[repr(C)]
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct DrawUniform {
    clip_from_item: [[f32; 4]; 4],
    eye_from_item: [[f32; 4]; 4],
    colour: [f32; 4],
    params: [f32; 4],
}

#[repr(C)]
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ScreenUniform {
    size_px: [f32; 2],
    pad: [f32; 2],
}

#[repr(C)]
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct MeshVertex {
    position: [f32; 3],
    normal: [f32; 3],
}

struct GpuMesh {
    vertices: wgpu::Buffer,
    indices: wgpu::Buffer,
    index_count: u32,
    used_in_frame: u64,
}

/// One colour target to draw a view into.
#[derive(Debug, Clone, Copy)]
pub struct Target<'a> {
    /// The view to draw.
    pub view: View,
    /// The colour attachment (format as given to [`SceneRenderer::new`]).
    pub colour: &'a wgpu::TextureView,
    /// Its size, px.
    pub size_px: (u32, u32),
}

/// What one frame drew (for tests, logs and benchmarks).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FrameReport {
    /// Items drawn per view.
    pub items_drawn: Vec<usize>,
    /// Triangles submitted per view.
    pub triangles: Vec<usize>,
    /// The held-pose warning shown, if any.
    pub warning: Option<String>,
    /// The overlay's text lines of the first view.
    pub texts: Vec<String>,
}

struct PlannedDraw {
    mesh_id: u64,
    uniform_index: u32,
    blended: bool,
    /// Part of the simulated world (drawn first, in its own depth pass).
    world: bool,
    /// Back faces may be culled (closed, outward mesh).
    cull: bool,
}

/// Draws scenes with wgpu into caller-owned colour targets.
pub struct SceneRenderer {
    device: wgpu::Device,
    queue: wgpu::Queue,
    colour_format: wgpu::TextureFormat,
    opaque: wgpu::RenderPipeline,
    opaque_culled: wgpu::RenderPipeline,
    blended_back: wgpu::RenderPipeline,
    blended_front: wgpu::RenderPipeline,
    overlay_pipeline: wgpu::RenderPipeline,
    draw_layout: wgpu::BindGroupLayout,
    draw_buffer: wgpu::Buffer,
    draw_capacity: u64,
    draw_bind_group: wgpu::BindGroup,
    uniform_stride: u64,
    overlay_layout: wgpu::BindGroupLayout,
    screen_buffer: wgpu::Buffer,
    screen_capacity: u64,
    atlas_texture: wgpu::Texture,
    atlas_view: wgpu::TextureView,
    atlas_sampler: wgpu::Sampler,
    overlay_bind_group: wgpu::BindGroup,
    overlay_buffer: Option<(wgpu::Buffer, u64)>,
    meshes: HashMap<u64, GpuMesh>,
    depth: HashMap<(u32, u32), wgpu::TextureView>,
    /// Multisampled colour buffers per target size (only with `samples > 1`).
    msaa: HashMap<(u32, u32), wgpu::TextureView>,
    samples: u32,
    text: TextAtlas,
    frame: u64,
    /// The camera image behind the scene (video see-through), when one is set.
    background_image: BackgroundPass,
    /// Background (linear RGBA). Black is see-through on an optical see-through display.
    pub background: [f64; 4],
    /// What the overlay shows.
    pub overlay_options: OverlayOptions,
}

impl std::fmt::Debug for SceneRenderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SceneRenderer")
            .field("colour_format", &self.colour_format)
            .field("meshes", &self.meshes.len())
            .finish_non_exhaustive()
    }
}

fn to_f32(m: &Matrix4<f64>) -> [[f32; 4]; 4] {
    // nalgebra is column-major, as WGSL's mat4x4 expects.
    let c = m.cast::<f32>();
    [
        [c[(0, 0)], c[(1, 0)], c[(2, 0)], c[(3, 0)]],
        [c[(0, 1)], c[(1, 1)], c[(2, 1)], c[(3, 1)]],
        [c[(0, 2)], c[(1, 2)], c[(2, 2)], c[(3, 2)]],
        [c[(0, 3)], c[(1, 3)], c[(2, 3)], c[(3, 3)]],
    ]
}

impl SceneRenderer {
    /// Pipelines for colour targets of `colour_format`.
    ///
    /// # Errors
    /// [`RenderError::Text`] if the embedded font does not load.
    pub fn new(
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        colour_format: wgpu::TextureFormat,
    ) -> Result<Self, RenderError> {
        Self::with_samples(device, queue, colour_format, 1)
    }

    /// Like [`SceneRenderer::new`], multisampled with `samples` per pixel (1 or 4; resolved into
    /// the targets). Thin tubes and glyph edges are smoother; headless tests use 1, where
    /// coverage is exact.
    ///
    /// # Errors
    /// [`RenderError::Text`] if the embedded font does not load.
    pub fn with_samples(
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        colour_format: wgpu::TextureFormat,
        samples: u32,
    ) -> Result<Self, RenderError> {
        let samples = if samples >= 4 { 4 } else { 1 };
        let multisample = wgpu::MultisampleState {
            count: samples,
            ..Default::default()
        };
        let text = TextAtlas::new()?;
        let mesh_shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("mesh.wgsl"),
            source: wgpu::ShaderSource::Wgsl(include_str!("shaders/mesh.wgsl").into()),
        });
        let overlay_shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("overlay.wgsl"),
            source: wgpu::ShaderSource::Wgsl(include_str!("shaders/overlay.wgsl").into()),
        });
        let alignment = u64::from(device.limits().min_uniform_buffer_offset_alignment);
        let uniform_stride =
            (std::mem::size_of::<DrawUniform>() as u64).div_ceil(alignment) * alignment;
        let draw_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("draw"),
            entries: &[wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::VERTEX_FRAGMENT,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Uniform,
                    has_dynamic_offset: true,
                    min_binding_size: wgpu::BufferSize::new(
                        std::mem::size_of::<DrawUniform>() as u64
                    ),
                },
                count: None,
            }],
        });
        let overlay_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("overlay"),
            entries: &[
                wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: wgpu::ShaderStages::VERTEX,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: true,
                        min_binding_size: wgpu::BufferSize::new(
                            std::mem::size_of::<ScreenUniform>() as u64,
                        ),
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 1,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Float { filterable: true },
                        view_dimension: wgpu::TextureViewDimension::D2,
                        multisampled: false,
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 2,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Filtering),
                    count: None,
                },
            ],
        });
        let mesh_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("mesh"),
            bind_group_layouts: &[Some(&draw_layout)],
            immediate_size: 0,
        });
        let overlay_pipeline_layout =
            device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some("overlay"),
                bind_group_layouts: &[Some(&overlay_layout)],
                immediate_size: 0,
            });
        let mesh_attributes = wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3];
        let mesh_pipeline = |label: &str, cull: Option<wgpu::Face>, blended: bool| {
            device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
                label: Some(label),
                layout: Some(&mesh_layout),
                vertex: wgpu::VertexState {
                    module: &mesh_shader,
                    entry_point: Some("vs"),
                    compilation_options: Default::default(),
                    buffers: &[wgpu::VertexBufferLayout {
                        array_stride: std::mem::size_of::<MeshVertex>() as u64,
                        step_mode: wgpu::VertexStepMode::Vertex,
                        attributes: &mesh_attributes,
                    }],
                },
                primitive: wgpu::PrimitiveState {
                    topology: wgpu::PrimitiveTopology::TriangleList,
                    front_face: wgpu::FrontFace::Ccw,
                    cull_mode: cull,
                    ..Default::default()
                },
                depth_stencil: Some(wgpu::DepthStencilState {
                    format: DEPTH_FORMAT,
                    depth_write_enabled: Some(!blended),
                    depth_compare: Some(wgpu::CompareFunction::Less),
                    stencil: Default::default(),
                    bias: Default::default(),
                }),
                multisample,
                fragment: Some(wgpu::FragmentState {
                    module: &mesh_shader,
                    entry_point: Some("fs"),
                    compilation_options: Default::default(),
                    targets: &[Some(wgpu::ColorTargetState {
                        format: colour_format,
                        blend: blended.then_some(wgpu::BlendState::ALPHA_BLENDING),
                        write_mask: wgpu::ColorWrites::ALL,
                    })],
                }),
                multiview_mask: None,
                cache: None,
            })
        };
        // Opaque meshes are not culled: a mesh file's winding is not always consistent, and the
        // depth test hides back faces anyway.
        let opaque = mesh_pipeline("opaque", None, false);
        // Closed, outward meshes never show their back faces: skip them.
        let opaque_culled = mesh_pipeline("opaque culled", Some(wgpu::Face::Back), false);
        let blended_back = mesh_pipeline("blended back faces", Some(wgpu::Face::Front), true);
        let blended_front = mesh_pipeline("blended front faces", Some(wgpu::Face::Back), true);
        let overlay_attributes = wgpu::vertex_attr_array![
            0 => Float32x2, 1 => Float32x2, 2 => Float32x4, 3 => Float32
        ];
        let overlay_pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("overlay"),
            layout: Some(&overlay_pipeline_layout),
            vertex: wgpu::VertexState {
                module: &overlay_shader,
                entry_point: Some("vs"),
                compilation_options: Default::default(),
                buffers: &[wgpu::VertexBufferLayout {
                    array_stride: std::mem::size_of::<OverlayVertex>() as u64,
                    step_mode: wgpu::VertexStepMode::Vertex,
                    attributes: &overlay_attributes,
                }],
            },
            primitive: wgpu::PrimitiveState::default(),
            depth_stencil: Some(wgpu::DepthStencilState {
                format: DEPTH_FORMAT,
                depth_write_enabled: Some(false),
                depth_compare: Some(wgpu::CompareFunction::Always),
                stencil: Default::default(),
                bias: Default::default(),
            }),
            multisample,
            fragment: Some(wgpu::FragmentState {
                module: &overlay_shader,
                entry_point: Some("fs"),
                compilation_options: Default::default(),
                targets: &[Some(wgpu::ColorTargetState {
                    format: colour_format,
                    blend: Some(wgpu::BlendState::ALPHA_BLENDING),
                    write_mask: wgpu::ColorWrites::ALL,
                })],
            }),
            multiview_mask: None,
            cache: None,
        });
        let draw_capacity = 64;
        let draw_buffer = Self::uniform_buffer(device, "draws", draw_capacity * uniform_stride);
        let draw_bind_group = Self::draw_bind_group(device, &draw_layout, &draw_buffer);
        let atlas_texture = device.create_texture(&wgpu::TextureDescriptor {
            label: Some("glyph atlas"),
            size: wgpu::Extent3d {
                width: ATLAS_SIZE,
                height: ATLAS_SIZE,
                depth_or_array_layers: 1,
            },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: wgpu::TextureFormat::R8Unorm,
            usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
            view_formats: &[],
        });
        let atlas_view = atlas_texture.create_view(&Default::default());
        let atlas_sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            label: Some("glyph atlas"),
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            ..Default::default()
        });
        let screen_capacity = 4;
        let screen_buffer =
            Self::uniform_buffer(device, "screens", screen_capacity * uniform_stride);
        let overlay_bind_group = Self::overlay_bind_group(
            device,
            &overlay_layout,
            &screen_buffer,
            &atlas_view,
            &atlas_sampler,
        );
        let background_image = BackgroundPass::new(
            device,
            colour_format,
            DEPTH_FORMAT,
            multisample,
            uniform_stride,
        );
        Ok(Self {
            device: device.clone(),
            queue: queue.clone(),
            colour_format,
            opaque,
            opaque_culled,
            blended_back,
            blended_front,
            overlay_pipeline,
            draw_layout,
            draw_buffer,
            draw_capacity,
            draw_bind_group,
            uniform_stride,
            overlay_layout,
            screen_buffer,
            screen_capacity,
            atlas_texture,
            atlas_view,
            atlas_sampler,
            overlay_bind_group,
            overlay_buffer: None,
            meshes: HashMap::new(),
            depth: HashMap::new(),
            msaa: HashMap::new(),
            samples,
            text,
            frame: 0,
            background_image,
            background: [0.0, 0.0, 0.0, 1.0],
            overlay_options: OverlayOptions::default(),
        })
    }

    /// Shows `image` behind the scene in every target from the next frame on, undistorted to the
    /// pinhole of its intrinsics (see [`crate::background`]); `None` shows the background colour.
    /// Views should use [`crate::Projection::from_intrinsics`] of the same intrinsics.
    ///
    /// # Errors
    /// [`BackgroundError::Size`] when the pixels do not match the intrinsics (nothing changes).
    pub fn set_background_image(
        &mut self,
        image: Option<&BackgroundImage>,
    ) -> Result<(), BackgroundError> {
        self.background_image.set(&self.device, &self.queue, image)
    }

    /// The colour format the pipelines write.
    pub fn colour_format(&self) -> wgpu::TextureFormat {
        self.colour_format
    }

    fn uniform_buffer(device: &wgpu::Device, label: &str, size: u64) -> wgpu::Buffer {
        device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    fn draw_bind_group(
        device: &wgpu::Device,
        layout: &wgpu::BindGroupLayout,
        buffer: &wgpu::Buffer,
    ) -> wgpu::BindGroup {
        device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("draws"),
            layout,
            entries: &[wgpu::BindGroupEntry {
                binding: 0,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer,
                    offset: 0,
                    size: wgpu::BufferSize::new(std::mem::size_of::<DrawUniform>() as u64),
                }),
            }],
        })
    }

    fn overlay_bind_group(
        device: &wgpu::Device,
        layout: &wgpu::BindGroupLayout,
        screen: &wgpu::Buffer,
        atlas: &wgpu::TextureView,
        sampler: &wgpu::Sampler,
    ) -> wgpu::BindGroup {
        device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("overlay"),
            layout,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: screen,
                        offset: 0,
                        size: wgpu::BufferSize::new(std::mem::size_of::<ScreenUniform>() as u64),
                    }),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: wgpu::BindingResource::TextureView(atlas),
                },
                wgpu::BindGroupEntry {
                    binding: 2,
                    resource: wgpu::BindingResource::Sampler(sampler),
                },
            ],
        })
    }

    fn upload_mesh(&mut self, mesh: &Arc<RenderMesh>) {
        let frame = self.frame;
        if let Some(gpu) = self.meshes.get_mut(&mesh.id()) {
            gpu.used_in_frame = frame;
            return;
        }
        let vertices: Vec<MeshVertex> = mesh
            .positions_mm
            .iter()
            .zip(&mesh.normals)
            .map(|(&position, &normal)| MeshVertex { position, normal })
            .collect();
        let vertices = self
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("mesh vertices"),
                contents: bytemuck::cast_slice(&vertices),
                usage: wgpu::BufferUsages::VERTEX,
            });
        let indices = self
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("mesh indices"),
                contents: bytemuck::cast_slice(&mesh.indices),
                usage: wgpu::BufferUsages::INDEX,
            });
        self.meshes.insert(
            mesh.id(),
            GpuMesh {
                vertices,
                indices,
                index_count: u32::try_from(mesh.indices.len()).unwrap_or(u32::MAX),
                used_in_frame: frame,
            },
        );
    }

    fn depth_view(&mut self, (width, height): (u32, u32)) -> wgpu::TextureView {
        self.depth
            .entry((width, height))
            .or_insert_with(|| {
                self.device
                    .create_texture(&wgpu::TextureDescriptor {
                        label: Some("depth"),
                        size: wgpu::Extent3d {
                            width,
                            height,
                            depth_or_array_layers: 1,
                        },
                        mip_level_count: 1,
                        sample_count: self.samples,
                        dimension: wgpu::TextureDimension::D2,
                        format: DEPTH_FORMAT,
                        usage: wgpu::TextureUsages::RENDER_ATTACHMENT,
                        view_formats: &[],
                    })
                    .create_view(&Default::default())
            })
            .clone()
    }

    fn msaa_view(&mut self, (width, height): (u32, u32)) -> Option<wgpu::TextureView> {
        if self.samples <= 1 {
            return None;
        }
        Some(
            self.msaa
                .entry((width, height))
                .or_insert_with(|| {
                    self.device
                        .create_texture(&wgpu::TextureDescriptor {
                            label: Some("multisampled colour"),
                            size: wgpu::Extent3d {
                                width,
                                height,
                                depth_or_array_layers: 1,
                            },
                            mip_level_count: 1,
                            sample_count: self.samples,
                            dimension: wgpu::TextureDimension::D2,
                            format: self.colour_format,
                            usage: wgpu::TextureUsages::RENDER_ATTACHMENT,
                            view_formats: &[],
                        })
                        .create_view(&Default::default())
                })
                .clone(),
        )
    }

    /// Draws `scene` into every target (one render pass each) and submits one command buffer.
    /// Returns what was drawn and the submission, so a caller can wait for it.
    pub fn render(
        &mut self,
        scene: &SceneState,
        targets: &[Target<'_>],
    ) -> (FrameReport, wgpu::SubmissionIndex) {
        self.frame += 1;
        let mut report = FrameReport::default();
        // Meshes of visible items with a pose.
        let mut placed = Vec::new();
        for (_, item) in scene.items() {
            if !item.appearance.visible || item.appearance.opacity <= 0.0 {
                continue;
            }
            if let Some(hmd_from_anchor) = scene.hmd_from_anchor(&item.anchor) {
                self.upload_mesh(&item.mesh);
                placed.push((item, hmd_from_anchor));
            }
        }
        let frame = self.frame;
        self.meshes.retain(|_, m| m.used_in_frame == frame);

        let mut uniforms: Vec<DrawUniform> = Vec::new();
        let mut plans: Vec<Vec<PlannedDraw>> = Vec::new();
        let mut overlays: Vec<Vec<OverlayVertex>> = Vec::new();
        for (target_index, target) in targets.iter().enumerate() {
            let eye_from_hmd = target.view.hmd_from_eye.inverse();
            let clip_from_eye = target.view.projection.clip_from_eye();
            let mut opaque = Vec::new();
            let mut blended = Vec::new();
            let mut triangles = 0;
            for (item, hmd_from_anchor) in &placed {
                let eye_from_item = (eye_from_hmd * hmd_from_anchor).to_homogeneous();
                let clip_from_item = clip_from_eye * eye_from_item;
                let appearance = scene.display_appearance(item);
                let lit = appearance.material != Material::Unlit;
                let alpha = if appearance.is_blended() {
                    appearance.opacity as f32
                } else {
                    1.0
                };
                let uniform_index = u32::try_from(uniforms.len()).unwrap_or(u32::MAX);
                uniforms.push(DrawUniform {
                    clip_from_item: to_f32(&clip_from_item),
                    eye_from_item: to_f32(&eye_from_item),
                    colour: linear_rgba(appearance.colour, alpha),
                    params: [if lit { 1.0 } else { 0.0 }, 0.0, 0.0, 0.0],
                });
                triangles += item.mesh.triangle_count();
                let draw = PlannedDraw {
                    mesh_id: item.mesh.id(),
                    uniform_index,
                    blended: appearance.is_blended(),
                    world: item.kind == ItemKind::World,
                    cull: item.mesh.closed_outward,
                };
                if draw.blended {
                    let depth = (eye_from_item * item.mesh.centroid_mm.to_homogeneous()).z;
                    blended.push((depth, draw));
                } else {
                    opaque.push(draw);
                }
            }
            // Back to front: the farthest centroid first.
            blended.sort_by(|a, b| b.0.total_cmp(&a.0));
            report.items_drawn.push(opaque.len() + blended.len());
            report.triangles.push(triangles);
            opaque.extend(blended.into_iter().map(|(_, d)| d));
            // The simulated world first; the stable sort keeps opaque-then-sorted-blended order
            // within each layer.
            opaque.sort_by_key(|d| !d.world);
            plans.push(opaque);
            let (width, height) = target.size_px;
            let overlay = build_overlay(
                scene,
                &target.view,
                width,
                height,
                &self.overlay_options,
                &mut self.text,
            );
            if target_index == 0 {
                report.warning = overlay.warning.clone();
                report.texts = overlay.texts.iter().map(|t| t.text.clone()).collect();
            }
            overlays.push(overlay.vertices);
        }

        self.write_uniforms(&uniforms, targets);
        let sizes: Vec<(u32, u32)> = targets.iter().map(|t| t.size_px).collect();
        self.background_image
            .prepare(&self.device, &self.queue, &sizes);
        let overlay_ranges = self.write_overlays(&overlays);
        if self.text.take_dirty() {
            self.queue.write_texture(
                wgpu::TexelCopyTextureInfo {
                    texture: &self.atlas_texture,
                    mip_level: 0,
                    origin: wgpu::Origin3d::ZERO,
                    aspect: wgpu::TextureAspect::All,
                },
                self.text.coverage(),
                wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some(ATLAS_SIZE),
                    rows_per_image: Some(ATLAS_SIZE),
                },
                wgpu::Extent3d {
                    width: ATLAS_SIZE,
                    height: ATLAS_SIZE,
                    depth_or_array_layers: 1,
                },
            );
        }

        let mut encoder = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("frame"),
            });
        let [r, g, b, a] = self.background;
        for (index, (target, plan)) in targets.iter().zip(&plans).enumerate() {
            let depth = self.depth_view(target.size_px);
            let msaa = self.msaa_view(target.size_px);
            // Two layers: the simulated world, then the overlay on top of it with a fresh depth
            // buffer (an optical see-through display draws over reality, it cannot be hidden by
            // it). Without world items, one pass.
            let world_count = plan.iter().take_while(|d| d.world).count();
            let (world, overlay_items) = plan.split_at(world_count);
            let layers: Vec<(&[PlannedDraw], bool)> = if world.is_empty() {
                vec![(overlay_items, true)]
            } else {
                vec![(world, false), (overlay_items, true)]
            };
            for (layer_index, (draws, last)) in layers.into_iter().enumerate() {
                let colour_load = if layer_index == 0 {
                    wgpu::LoadOp::Clear(wgpu::Color { r, g, b, a })
                } else {
                    wgpu::LoadOp::Load
                };
                let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                    label: Some("view"),
                    color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                        view: msaa.as_ref().unwrap_or(target.colour),
                        depth_slice: None,
                        resolve_target: msaa.as_ref().map(|_| target.colour),
                        ops: wgpu::Operations {
                            load: colour_load,
                            store: wgpu::StoreOp::Store,
                        },
                    })],
                    depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                        view: &depth,
                        depth_ops: Some(wgpu::Operations {
                            load: wgpu::LoadOp::Clear(1.0),
                            store: wgpu::StoreOp::Discard,
                        }),
                        stencil_ops: None,
                    }),
                    timestamp_writes: None,
                    occlusion_query_set: None,
                    multiview_mask: None,
                });
                if layer_index == 0 {
                    self.background_image.draw(&mut pass, index);
                }
                for draw in draws {
                    let Some(mesh) = self.meshes.get(&draw.mesh_id) else {
                        continue;
                    };
                    let offset = u32::try_from(u64::from(draw.uniform_index) * self.uniform_stride)
                        .unwrap_or(u32::MAX);
                    pass.set_bind_group(0, &self.draw_bind_group, &[offset]);
                    pass.set_vertex_buffer(0, mesh.vertices.slice(..));
                    pass.set_index_buffer(mesh.indices.slice(..), wgpu::IndexFormat::Uint32);
                    let pipelines: &[&wgpu::RenderPipeline] = if draw.blended {
                        &[&self.blended_back, &self.blended_front]
                    } else if draw.cull {
                        &[&self.opaque_culled]
                    } else {
                        &[&self.opaque]
                    };
                    for pipeline in pipelines {
                        pass.set_pipeline(pipeline);
                        pass.draw_indexed(0..mesh.index_count, 0, 0..1);
                    }
                }
                if !last {
                    continue;
                }
                if let (Some((buffer, _)), Some(range)) =
                    (&self.overlay_buffer, overlay_ranges.get(index))
                {
                    if !range.is_empty() {
                        let offset =
                            u32::try_from(index as u64 * self.uniform_stride).unwrap_or(u32::MAX);
                        pass.set_pipeline(&self.overlay_pipeline);
                        pass.set_bind_group(0, &self.overlay_bind_group, &[offset]);
                        pass.set_vertex_buffer(0, buffer.slice(..));
                        pass.draw(range.clone(), 0..1);
                    }
                }
            }
        }
        let submission = self.queue.submit([encoder.finish()]);
        // Buffers of sizes no target has now (a resized window) are let go.
        self.depth.retain(|size, _| sizes.contains(size));
        self.msaa.retain(|size, _| sizes.contains(size));
        (report, submission)
    }

    /// Queues an extra command buffer after a frame (readbacks), in submission order.
    pub fn queue(&self) -> &wgpu::Queue {
        &self.queue
    }

    fn write_uniforms(&mut self, uniforms: &[DrawUniform], targets: &[Target<'_>]) {
        let needed = uniforms.len().max(1) as u64;
        if needed > self.draw_capacity {
            self.draw_capacity = needed.next_power_of_two();
            self.draw_buffer = Self::uniform_buffer(
                &self.device,
                "draws",
                self.draw_capacity * self.uniform_stride,
            );
            self.draw_bind_group =
                Self::draw_bind_group(&self.device, &self.draw_layout, &self.draw_buffer);
        }
        let stride = self.uniform_stride as usize;
        let mut bytes = vec![0u8; uniforms.len() * stride];
        for (i, u) in uniforms.iter().enumerate() {
            if let Some(slot) =
                bytes.get_mut(i * stride..i * stride + std::mem::size_of::<DrawUniform>())
            {
                slot.copy_from_slice(bytemuck::bytes_of(u));
            }
        }
        if !bytes.is_empty() {
            self.queue.write_buffer(&self.draw_buffer, 0, &bytes);
        }

        let screens = targets.len().max(1) as u64;
        if screens > self.screen_capacity {
            self.screen_capacity = screens.next_power_of_two();
            self.screen_buffer = Self::uniform_buffer(
                &self.device,
                "screens",
                self.screen_capacity * self.uniform_stride,
            );
            self.overlay_bind_group = Self::overlay_bind_group(
                &self.device,
                &self.overlay_layout,
                &self.screen_buffer,
                &self.atlas_view,
                &self.atlas_sampler,
            );
        }
        let mut bytes = vec![0u8; targets.len() * stride];
        for (i, t) in targets.iter().enumerate() {
            let screen = ScreenUniform {
                size_px: [t.size_px.0 as f32, t.size_px.1 as f32],
                pad: [0.0; 2],
            };
            if let Some(slot) =
                bytes.get_mut(i * stride..i * stride + std::mem::size_of::<ScreenUniform>())
            {
                slot.copy_from_slice(bytemuck::bytes_of(&screen));
            }
        }
        if !bytes.is_empty() {
            self.queue.write_buffer(&self.screen_buffer, 0, &bytes);
        }
    }

    fn write_overlays(&mut self, overlays: &[Vec<OverlayVertex>]) -> Vec<std::ops::Range<u32>> {
        let mut all: Vec<OverlayVertex> = Vec::new();
        let mut ranges = Vec::new();
        for vertices in overlays {
            let start = u32::try_from(all.len()).unwrap_or(u32::MAX);
            all.extend_from_slice(vertices);
            ranges.push(start..u32::try_from(all.len()).unwrap_or(u32::MAX));
        }
        if all.is_empty() {
            return ranges;
        }
        let size = (all.len() * std::mem::size_of::<OverlayVertex>()) as u64;
        let too_small = self
            .overlay_buffer
            .as_ref()
            .is_none_or(|(_, cap)| *cap < size);
        if too_small {
            let capacity = size.next_power_of_two();
            self.overlay_buffer = Some((
                self.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("overlay vertices"),
                    size: capacity,
                    usage: wgpu::BufferUsages::VERTEX | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                }),
                capacity,
            ));
        }
        if let Some((buffer, _)) = &self.overlay_buffer {
            self.queue
                .write_buffer(buffer, 0, bytemuck::cast_slice(&all));
        }
        ranges
    }
}
