//! Video see-through: the camera's image drawn behind the scene, undistorted on the GPU.
//!
//! On a desktop (a webcam, a recorded or simulated headset camera) the wearer's view is the
//! camera image with the overlay drawn over it. The overlay is drawn with the camera's *pinhole*
//! ([`crate::Projection::from_intrinsics`]), so the image is **undistorted** to match, not the
//! overlay distorted: every target pixel is the ideal pinhole pixel `(u, v)`, its ray
//! `((u − cx) / fx, (v − cy) / fy)` is pushed through OpenCV's radial-tangential model (rational
//! when `k4..k6` are set) to the distorted pixel that saw it, and that pixel is sampled
//! (bilinear). This is OpenCV's `initUndistortRectifyMap` with the same camera matrix, evaluated
//! per fragment; no iterative inversion is needed in this direction. Pixels whose source lies
//! outside the image are black.
//!
//! A target of another size than the image is covered by scaling (the projection from the same
//! intrinsics scales the same way, so overlay and image stay aligned).

use surgnav_core::camera::{Distortion, Intrinsics};

/// One grey camera frame to show behind the scene, with the intrinsics it was taken with.
#[derive(Debug, Clone, PartialEq)]
pub struct BackgroundImage {
    /// Identifies the frame (a new id uploads new pixels; the same id reuses them).
    pub frame_id: u64,
    /// The camera that took it (its size is the image's).
    pub intrinsics: Intrinsics,
    /// 8-bit grey, row-major, `intrinsics.width_px()` bytes per row; display (sRGB) values.
    pub gray: std::sync::Arc<[u8]>,
}

/// Why a background image was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BackgroundError {
    /// The pixel buffer does not match the intrinsics' size.
    #[error(
        "background frame {frame_id}: {actual} bytes, a {width}x{height} grey image has {expected}"
    )]
    Size {
        /// The frame.
        frame_id: u64,
        /// Width, px.
        width: u32,
        /// Height, px.
        height: u32,
        /// Bytes expected.
        expected: usize,
        /// Bytes given.
        actual: usize,
    },
}

impl BackgroundImage {
    /// Checks the buffer's length against the intrinsics' size.
    ///
    /// # Errors
    /// [`BackgroundError::Size`].
    pub fn check(&self) -> Result<(), BackgroundError> {
        let (width, height) = (self.intrinsics.width_px(), self.intrinsics.height_px());
        let expected = width as usize * height as usize;
        if self.gray.len() == expected {
            Ok(())
        } else {
            Err(BackgroundError::Size {
                frame_id: self.frame_id,
                width,
                height,
                expected,
                actual: self.gray.len(),
            })
        }
    }
}

/// The shader's `Camera` uniform.
#[repr(C)]
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct CameraUniform {
    pinhole: [f32; 4],
    k1k2p1p2: [f32; 4],
    k3k4k5k6: [f32; 4],
    sizes: [f32; 4],
}

fn uniform_for(intrinsics: &Intrinsics, target_px: (u32, u32)) -> CameraUniform {
    let [fx, fy] = intrinsics.focal_px();
    let [cx, cy] = intrinsics.principal_point_px();
    let d = match intrinsics.distortion() {
        Distortion::None => [0.0; 8],
        Distortion::RadialTangential(rt) => {
            [rt.k1, rt.k2, rt.p1, rt.p2, rt.k3, rt.k4, rt.k5, rt.k6]
        }
    };
    let f = |v: f64| v as f32;
    CameraUniform {
        pinhole: [f(fx), f(fy), f(cx), f(cy)],
        k1k2p1p2: [f(d[0]), f(d[1]), f(d[2]), f(d[3])],
        k3k4k5k6: [f(d[4]), f(d[5]), f(d[6]), f(d[7])],
        sizes: [
            intrinsics.width_px() as f32,
            intrinsics.height_px() as f32,
            target_px.0.max(1) as f32,
            target_px.1.max(1) as f32,
        ],
    }
}

struct Uploaded {
    frame_id: u64,
    intrinsics: Intrinsics,
    texture: wgpu::Texture,
    bind_group: wgpu::BindGroup,
}

/// The GPU half: one pipeline, the newest frame's texture, one uniform slot per target.
pub(crate) struct BackgroundPass {
    pipeline: wgpu::RenderPipeline,
    layout: wgpu::BindGroupLayout,
    sampler: wgpu::Sampler,
    uniforms: wgpu::Buffer,
    uniform_stride: u64,
    uniform_slots: u64,
    uploaded: Option<Uploaded>,
    /// Whether a frame is shown (set with the image, cleared without one).
    pub(crate) shown: bool,
}

impl BackgroundPass {
    pub(crate) fn new(
        device: &wgpu::Device,
        colour_format: wgpu::TextureFormat,
        depth_format: wgpu::TextureFormat,
        multisample: wgpu::MultisampleState,
        uniform_stride: u64,
    ) -> Self {
        let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("background.wgsl"),
            source: wgpu::ShaderSource::Wgsl(include_str!("shaders/background.wgsl").into()),
        });
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("background"),
            entries: &[
                wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: true,
                        min_binding_size: wgpu::BufferSize::new(
                            std::mem::size_of::<CameraUniform>() as u64,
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
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("background"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("background"),
            layout: Some(&pipeline_layout),
            vertex: wgpu::VertexState {
                module: &shader,
                entry_point: Some("vs"),
                compilation_options: Default::default(),
                buffers: &[],
            },
            primitive: wgpu::PrimitiveState::default(),
            depth_stencil: Some(wgpu::DepthStencilState {
                format: depth_format,
                depth_write_enabled: Some(false),
                depth_compare: Some(wgpu::CompareFunction::Always),
                stencil: Default::default(),
                bias: Default::default(),
            }),
            multisample,
            fragment: Some(wgpu::FragmentState {
                module: &shader,
                entry_point: Some("fs"),
                compilation_options: Default::default(),
                targets: &[Some(wgpu::ColorTargetState {
                    format: colour_format,
                    blend: None,
                    write_mask: wgpu::ColorWrites::ALL,
                })],
            }),
            multiview_mask: None,
            cache: None,
        });
        let sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            label: Some("background"),
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            ..Default::default()
        });
        let uniform_slots = 2;
        let uniforms = Self::uniform_buffer(device, uniform_slots * uniform_stride);
        Self {
            pipeline,
            layout,
            sampler,
            uniforms,
            uniform_stride,
            uniform_slots,
            uploaded: None,
            shown: false,
        }
    }

    fn uniform_buffer(device: &wgpu::Device, size: u64) -> wgpu::Buffer {
        device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("background cameras"),
            size,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    /// Shows `image` from the next frame on (uploading its pixels unless its id is the one
    /// shown), or nothing.
    pub(crate) fn set(
        &mut self,
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        image: Option<&BackgroundImage>,
    ) -> Result<(), BackgroundError> {
        let Some(image) = image else {
            self.shown = false;
            return Ok(());
        };
        image.check()?;
        let (width, height) = (image.intrinsics.width_px(), image.intrinsics.height_px());
        if self
            .uploaded
            .as_ref()
            .is_some_and(|u| u.frame_id == image.frame_id && u.intrinsics == image.intrinsics)
        {
            self.shown = true;
            return Ok(());
        }
        let same_size = self
            .uploaded
            .as_ref()
            .is_some_and(|u| u.texture.width() == width && u.texture.height() == height);
        if !same_size {
            let texture = device.create_texture(&wgpu::TextureDescriptor {
                label: Some("camera image"),
                size: wgpu::Extent3d {
                    width,
                    height,
                    depth_or_array_layers: 1,
                },
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format: wgpu::TextureFormat::R8Unorm,
                usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
                view_formats: &[],
            });
            let bind_group = self.bind_group(device, &texture);
            self.uploaded = Some(Uploaded {
                frame_id: image.frame_id,
                intrinsics: image.intrinsics,
                texture,
                bind_group,
            });
        }
        if let Some(uploaded) = &mut self.uploaded {
            uploaded.frame_id = image.frame_id;
            uploaded.intrinsics = image.intrinsics;
            queue.write_texture(
                wgpu::TexelCopyTextureInfo {
                    texture: &uploaded.texture,
                    mip_level: 0,
                    origin: wgpu::Origin3d::ZERO,
                    aspect: wgpu::TextureAspect::All,
                },
                &image.gray,
                wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some(width),
                    rows_per_image: Some(height),
                },
                wgpu::Extent3d {
                    width,
                    height,
                    depth_or_array_layers: 1,
                },
            );
        }
        self.shown = true;
        Ok(())
    }

    fn bind_group(&self, device: &wgpu::Device, texture: &wgpu::Texture) -> wgpu::BindGroup {
        let view = texture.create_view(&Default::default());
        device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("background"),
            layout: &self.layout,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: &self.uniforms,
                        offset: 0,
                        size: wgpu::BufferSize::new(std::mem::size_of::<CameraUniform>() as u64),
                    }),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: wgpu::BindingResource::TextureView(&view),
                },
                wgpu::BindGroupEntry {
                    binding: 2,
                    resource: wgpu::BindingResource::Sampler(&self.sampler),
                },
            ],
        })
    }

    /// Writes each target's camera uniform (before the frame's passes are recorded).
    pub(crate) fn prepare(
        &mut self,
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        target_sizes: &[(u32, u32)],
    ) {
        if !self.shown {
            return;
        }
        let needed = target_sizes.len().max(1) as u64;
        if needed > self.uniform_slots {
            self.uniform_slots = needed.next_power_of_two();
            self.uniforms = Self::uniform_buffer(device, self.uniform_slots * self.uniform_stride);
            if let Some(uploaded) = &self.uploaded {
                let bind_group = self.bind_group(device, &uploaded.texture);
                if let Some(uploaded) = &mut self.uploaded {
                    uploaded.bind_group = bind_group;
                }
            }
        }
        let Some(uploaded) = &self.uploaded else {
            return;
        };
        let stride = self.uniform_stride as usize;
        let mut bytes = vec![0u8; target_sizes.len() * stride];
        for (i, size) in target_sizes.iter().enumerate() {
            let uniform = uniform_for(&uploaded.intrinsics, *size);
            if let Some(slot) =
                bytes.get_mut(i * stride..i * stride + std::mem::size_of::<CameraUniform>())
            {
                slot.copy_from_slice(bytemuck::bytes_of(&uniform));
            }
        }
        if !bytes.is_empty() {
            queue.write_buffer(&self.uniforms, 0, &bytes);
        }
    }

    /// Draws the image into target `index`'s pass (first, before the scene).
    pub(crate) fn draw(&self, pass: &mut wgpu::RenderPass<'_>, index: usize) {
        if !self.shown {
            return;
        }
        let Some(uploaded) = &self.uploaded else {
            return;
        };
        let offset = u32::try_from(index as u64 * self.uniform_stride).unwrap_or(u32::MAX);
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &uploaded.bind_group, &[offset]);
        pass.draw(0..3, 0..1);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use surgnav_core::camera::RadialTangential;

    #[test]
    fn a_frame_of_the_wrong_size_is_refused_naming_both_sizes() {
        let intrinsics = Intrinsics::new(4, 3, [10.0, 10.0], [1.5, 1.0], Distortion::None).unwrap();
        let image = BackgroundImage {
            frame_id: 7,
            intrinsics,
            gray: vec![0u8; 11].into(),
        };
        assert_eq!(
            image.check(),
            Err(BackgroundError::Size {
                frame_id: 7,
                width: 4,
                height: 3,
                expected: 12,
                actual: 11
            })
        );
    }

    #[test]
    fn the_uniform_carries_every_coefficient_in_opencv_order() {
        let rt = RadialTangential::from_opencv(&[0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8]).unwrap();
        let intrinsics = Intrinsics::new(
            640,
            480,
            [500.0, 501.0],
            [319.0, 241.0],
            Distortion::RadialTangential(rt),
        )
        .unwrap();
        let u = uniform_for(&intrinsics, (1280, 960));
        assert_eq!(u.pinhole, [500.0, 501.0, 319.0, 241.0]);
        assert_eq!(u.k1k2p1p2, [0.1, 0.2, 0.3, 0.4]);
        assert_eq!(u.k3k4k5k6, [0.5, 0.6, 0.7, 0.8]);
        assert_eq!(u.sizes, [640.0, 480.0, 1280.0, 960.0]);
    }
}
