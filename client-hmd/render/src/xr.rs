//! OpenXR backend (cargo feature `openxr`): a session on the system's OpenXR runtime rendering
//! the two stereo views into the runtime's swapchains at the display's rate.
//!
//! The OpenXR loader is loaded at run time (`libopenxr_loader.so.1`, Debian's
//! `libopenxr-loader1`), so nothing is needed to build. Without a loader or a runtime,
//! [`run_openxr`] returns [`XrError::NoRuntime`] ("no OpenXR runtime found").
//!
//! Vulkan interop: wgpu creates its Vulkan instance and device as usual; the adapter chosen is
//! the physical device the runtime asks for (`xrGetVulkanGraphicsDevice*KHR`), and the session
//! is created from wgpu's raw handles (`XR_KHR_vulkan_enable2`, else `_enable`). Swapchain
//! images (one swapchain per eye, sRGB) are wrapped as wgpu textures and drawn by the same
//! [`SceneRenderer`] as every other target. Poses: OpenXR gives each eye's pose in its space
//! (metres, +y up, −z forward); the caller converts them with the one conversion the code base
//! has (`surgnav_hmd::frames::hmd_from_opencv_camera_mm`), passed in as `hmd_from_eye`, so this
//! module does not convert conventions itself.
//!
//! Not verified against a real runtime here (none is available on the build machine); the
//! missing-runtime path is.
#![allow(unsafe_code)] // FFI with the OpenXR runtime and wgpu-hal; each block says why it is sound.

use ash::vk::Handle;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use openxr as xr;

use crate::camera::{DEFAULT_FAR_MM, DEFAULT_NEAR_MM, Projection, View};
use crate::display::{FrameLoop, WorldTracking};
use crate::renderer::{Gpu, RenderError, SceneRenderer, Target};

/// Vulkan's `VK_FORMAT_R8G8B8A8_SRGB`.
const VK_FORMAT_R8G8B8A8_SRGB: u32 = 43;
/// Vulkan's `VK_FORMAT_B8G8R8A8_SRGB`.
const VK_FORMAT_B8G8R8A8_SRGB: u32 = 50;
const VIEW_TYPE: xr::ViewConfigurationType = xr::ViewConfigurationType::PRIMARY_STEREO;

/// Why the OpenXR backend stopped.
#[derive(Debug, thiserror::Error)]
pub enum XrError {
    /// No loader or no runtime.
    #[error("no OpenXR runtime found: {reason}")]
    NoRuntime {
        /// What failed.
        reason: String,
    },
    /// The runtime has no head-mounted display.
    #[error("OpenXR runtime has no head-mounted display: {0}")]
    NoHeadset(xr::sys::Result),
    /// The runtime cannot work with Vulkan, or the Vulkan device does not fit it.
    #[error("OpenXR Vulkan interop: {0}")]
    Vulkan(String),
    /// An OpenXR call failed.
    #[error("OpenXR {call} failed: {result}")]
    Call {
        /// The call.
        call: &'static str,
        /// Its result.
        result: xr::sys::Result,
    },
    /// Rendering failed.
    #[error(transparent)]
    Render(#[from] RenderError),
}

fn call(name: &'static str) -> impl Fn(xr::sys::Result) -> XrError {
    move |result| XrError::Call { call: name, result }
}

/// How the OpenXR loop runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct XrOptions {
    /// Stop after this many rendered frames (smoke tests), or run until the runtime ends the
    /// session.
    pub max_frames: Option<u64>,
}

/// Loads the loader and creates an instance with Vulkan support.
///
/// # Errors
/// [`XrError::NoRuntime`] without a loader or runtime; [`XrError::Vulkan`] if the runtime
/// offers no Vulkan extension.
pub fn create_instance() -> Result<xr::Instance, XrError> {
    // SAFETY: the library loaded is the system's OpenXR loader (libopenxr_loader.so.1), which
    // implements the OpenXR specification's entry points that `Entry` calls.
    let entry = unsafe { xr::Entry::load(&()) }.map_err(|e| XrError::NoRuntime {
        reason: format!(
            "the OpenXR loader libopenxr_loader.so.1 could not be loaded ({e}); install libopenxr-loader1 and a runtime such as Monado"
        ),
    })?;
    let available = entry
        .enumerate_extensions()
        .map_err(|result| XrError::NoRuntime {
            reason: format!("the loader found no active runtime ({result})"),
        })?;
    let mut extensions = xr::ExtensionSet::default();
    if available.khr_vulkan_enable2 {
        extensions.khr_vulkan_enable2 = true;
    } else if available.khr_vulkan_enable {
        extensions.khr_vulkan_enable = true;
    } else {
        return Err(XrError::Vulkan(
            "the runtime offers neither XR_KHR_vulkan_enable2 nor XR_KHR_vulkan_enable".into(),
        ));
    }
    entry
        .create_instance(
            &xr::ApplicationInfo {
                application_name: "surgnav",
                application_version: 1,
                engine_name: "surgnav-render",
                engine_version: 1,
                api_version: xr::Version::new(1, 0, 0),
            },
            &extensions,
            &[],
            &(),
        )
        .map_err(|result| match result {
            xr::sys::Result::ERROR_RUNTIME_UNAVAILABLE | xr::sys::Result::ERROR_RUNTIME_FAILURE => {
                XrError::NoRuntime {
                    reason: format!("xrCreateInstance: {result}"),
                }
            }
            other => XrError::Call {
                call: "xrCreateInstance",
                result: other,
            },
        })
}

fn hmd_from_xr_pose_m(pose: &xr::Posef) -> Isometry3<f64> {
    let q = pose.orientation;
    let p = pose.position;
    Isometry3::from_parts(
        Translation3::new(f64::from(p.x), f64::from(p.y), f64::from(p.z)),
        UnitQuaternion::from_quaternion(Quaternion::new(
            f64::from(q.w),
            f64::from(q.x),
            f64::from(q.y),
            f64::from(q.z),
        )),
    )
}

/// Fields drop in order: the wgpu views of the runtime's images before the swapchain.
struct EyeSwapchain {
    views: Vec<wgpu::TextureView>,
    handle: xr::Swapchain<xr::Vulkan>,
    size_px: (u32, u32),
}

/// Finds the wgpu adapter on the physical device the runtime wants and opens it.
fn open_gpu(instance: &xr::Instance, system: xr::SystemId) -> Result<Gpu, XrError> {
    let wgpu_instance = Gpu::default_instance();
    // SAFETY: the instance was created with the Vulkan backend; the returned reference lives
    // only inside this block while `wgpu_instance` is alive.
    let raw_instance = unsafe {
        wgpu_instance
            .as_hal::<wgpu::hal::api::Vulkan>()
            .map(|hal| hal.shared_instance().raw_instance().handle().as_raw())
    }
    .ok_or_else(|| XrError::Vulkan("wgpu has no Vulkan instance".into()))?;
    // SAFETY: `raw_instance` is a live VkInstance owned by `wgpu_instance`, which outlives the
    // call.
    let wanted = unsafe { instance.vulkan_graphics_device(system, raw_instance as _) }
        .map_err(call("xrGetVulkanGraphicsDeviceKHR"))? as u64;
    let adapters = pollster::block_on(wgpu_instance.enumerate_adapters(wgpu::Backends::VULKAN));
    let adapter = adapters
        .into_iter()
        .find(|adapter| {
            // SAFETY: the adapter is a Vulkan adapter of this instance; the handle is only read.
            unsafe {
                adapter
                    .as_hal::<wgpu::hal::api::Vulkan>()
                    .is_some_and(|hal| hal.raw_physical_device().as_raw() == wanted)
            }
        })
        .ok_or_else(|| {
            XrError::Vulkan("no wgpu adapter is the physical device the runtime asks for".into())
        })?;
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("surgnav-render openxr"),
        required_limits: wgpu::Limits::downlevel_defaults().using_resolution(adapter.limits()),
        ..Default::default()
    }))
    .map_err(RenderError::from)?;
    Ok(Gpu {
        instance: wgpu_instance,
        adapter,
        device,
        queue,
    })
}

fn create_swapchains(
    instance: &xr::Instance,
    system: xr::SystemId,
    session: &xr::Session<xr::Vulkan>,
    gpu: &Gpu,
) -> Result<(Vec<EyeSwapchain>, wgpu::TextureFormat), XrError> {
    let formats = session
        .enumerate_swapchain_formats()
        .map_err(call("xrEnumerateSwapchainFormats"))?;
    let (vk_format, format) = if formats.contains(&VK_FORMAT_R8G8B8A8_SRGB) {
        (VK_FORMAT_R8G8B8A8_SRGB, wgpu::TextureFormat::Rgba8UnormSrgb)
    } else if formats.contains(&VK_FORMAT_B8G8R8A8_SRGB) {
        (VK_FORMAT_B8G8R8A8_SRGB, wgpu::TextureFormat::Bgra8UnormSrgb)
    } else {
        return Err(XrError::Vulkan(format!(
            "the runtime offers no 8-bit sRGB swapchain format (offers {formats:?})"
        )));
    };
    let configuration = instance
        .enumerate_view_configuration_views(system, VIEW_TYPE)
        .map_err(call("xrEnumerateViewConfigurationViews"))?;
    let mut eyes = Vec::new();
    for view in configuration.iter().take(2) {
        let (width, height) = (
            view.recommended_image_rect_width,
            view.recommended_image_rect_height,
        );
        let handle = session
            .create_swapchain(&xr::SwapchainCreateInfo {
                create_flags: xr::SwapchainCreateFlags::EMPTY,
                usage_flags: xr::SwapchainUsageFlags::COLOR_ATTACHMENT,
                format: vk_format,
                sample_count: 1,
                width,
                height,
                face_count: 1,
                array_size: 1,
                mip_count: 1,
            })
            .map_err(call("xrCreateSwapchain"))?;
        let images = handle
            .enumerate_images()
            .map_err(call("xrEnumerateSwapchainImages"))?;
        let size = wgpu::Extent3d {
            width,
            height,
            depth_or_array_layers: 1,
        };
        let mut views = Vec::with_capacity(images.len());
        for image in images {
            // SAFETY: `image` is a VkImage the runtime created for this session's device with
            // the format, size and colour-attachment usage described here; `External` memory
            // and the drop callback leave image and memory to the runtime, and the textures are
            // dropped before the swapchain (`run_openxr` drops the eyes first).
            let texture = unsafe {
                let hal_device = gpu
                    .device
                    .as_hal::<wgpu::hal::api::Vulkan>()
                    .ok_or_else(|| XrError::Vulkan("wgpu has no Vulkan device".into()))?;
                let hal_texture = hal_device.texture_from_raw(
                    ash::vk::Image::from_raw(image),
                    &wgpu::hal::TextureDescriptor {
                        label: Some("openxr swapchain image"),
                        size,
                        mip_level_count: 1,
                        sample_count: 1,
                        dimension: wgpu::TextureDimension::D2,
                        format,
                        usage: wgpu::TextureUses::COLOR_TARGET,
                        memory_flags: wgpu::hal::MemoryFlags::empty(),
                        view_formats: vec![],
                    },
                    // A drop callback marks the image as not wgpu's: without one wgpu-hal would
                    // destroy the runtime's image when the texture goes.
                    Some(Box::new(|| {})),
                    wgpu::hal::vulkan::TextureMemory::External,
                );
                drop(hal_device);
                gpu.device
                    .create_texture_from_hal::<wgpu::hal::api::Vulkan>(
                        hal_texture,
                        &wgpu::TextureDescriptor {
                            label: Some("openxr swapchain image"),
                            size,
                            mip_level_count: 1,
                            sample_count: 1,
                            dimension: wgpu::TextureDimension::D2,
                            format,
                            usage: wgpu::TextureUsages::RENDER_ATTACHMENT,
                            view_formats: &[],
                        },
                    )
            };
            views.push(texture.create_view(&Default::default()));
        }
        eyes.push(EyeSwapchain {
            views,
            handle,
            size_px: (width, height),
        });
    }
    if eyes.len() != 2 {
        return Err(XrError::Vulkan(format!(
            "primary stereo has {} views, expected 2",
            configuration.len()
        )));
    }
    Ok((eyes, format))
}

/// Runs an OpenXR session until the runtime ends it (or `max_frames`): each frame takes the
/// newest tracking from `frame_loop`, locates both eyes at the predicted display time, and
/// renders the scene into the runtime's swapchains. `hmd_from_eye` converts an eye's OpenXR
/// pose (its space, metres, +y up, −z forward) to surgnav's (OpenCV eye frame, mm): pass
/// `surgnav_hmd::frames::hmd_from_opencv_camera_mm`.
///
/// # Errors
/// [`XrError::NoRuntime`] ("no OpenXR runtime found") without loader or runtime, and the
/// other [`XrError`]s for a runtime that refuses the session.
pub fn run_openxr(
    mut frame_loop: FrameLoop,
    hmd_from_eye: impl Fn(&Isometry3<f64>) -> Isometry3<f64>,
    options: XrOptions,
) -> Result<u64, XrError> {
    let instance = create_instance()?;
    let system = instance
        .system(xr::FormFactor::HEAD_MOUNTED_DISPLAY)
        .map_err(XrError::NoHeadset)?;
    let _requirements = instance
        .graphics_requirements::<xr::Vulkan>(system)
        .map_err(call("xrGetVulkanGraphicsRequirementsKHR"))?;
    let gpu = open_gpu(&instance, system)?;
    // SAFETY: the handles are wgpu's live Vulkan instance, physical device and device, which
    // `gpu` keeps alive for as long as the session (dropped first, below).
    let session_info = unsafe {
        let hal = gpu
            .device
            .as_hal::<wgpu::hal::api::Vulkan>()
            .ok_or_else(|| XrError::Vulkan("wgpu has no Vulkan device".into()))?;
        xr::vulkan::SessionCreateInfo {
            instance: hal.shared_instance().raw_instance().handle().as_raw() as _,
            physical_device: hal.raw_physical_device().as_raw() as _,
            device: hal.raw_device().handle().as_raw() as _,
            queue_family_index: hal.queue_family_index(),
            queue_index: 0,
        }
    };
    // SAFETY: `session_info` names live handles of one device (see above) created for the
    // physical device the runtime asked for.
    let (session, mut frame_waiter, mut frame_stream) =
        unsafe { instance.create_session::<xr::Vulkan>(system, &session_info) }
            .map_err(call("xrCreateSession"))?;
    let space = session
        .create_reference_space(xr::ReferenceSpaceType::LOCAL, xr::Posef::IDENTITY)
        .map_err(call("xrCreateReferenceSpace"))?;
    let blend_mode = instance
        .enumerate_environment_blend_modes(system, VIEW_TYPE)
        .map_err(call("xrEnumerateEnvironmentBlendModes"))?
        .first()
        .copied()
        .unwrap_or(xr::EnvironmentBlendMode::ADDITIVE);
    let (mut eyes, format) = create_swapchains(&instance, system, &session, &gpu)?;
    let samples = if gpu.supports_msaa4(format) { 4 } else { 1 };
    let mut renderer = SceneRenderer::with_samples(&gpu.device, &gpu.queue, format, samples)?;
    let mut events = xr::EventDataBuffer::new();
    let mut running = false;
    let mut frames = 0u64;
    'session: loop {
        while let Some(event) = instance
            .poll_event(&mut events)
            .map_err(call("xrPollEvent"))?
        {
            match event {
                xr::Event::SessionStateChanged(change) => match change.state() {
                    xr::SessionState::READY => {
                        session.begin(VIEW_TYPE).map_err(call("xrBeginSession"))?;
                        running = true;
                    }
                    xr::SessionState::STOPPING => {
                        session.end().map_err(call("xrEndSession"))?;
                        running = false;
                    }
                    xr::SessionState::EXITING | xr::SessionState::LOSS_PENDING => break 'session,
                    _ => {}
                },
                xr::Event::InstanceLossPending(_) => break 'session,
                _ => {}
            }
        }
        if !running {
            // The runtime paces us through xrWaitFrame once running; until then poll its events
            // (READY comes when the headset is worn) without spinning a core.
            std::thread::sleep(std::time::Duration::from_millis(10));
            continue;
        }
        let state = frame_waiter.wait().map_err(call("xrWaitFrame"))?;
        frame_stream.begin().map_err(call("xrBeginFrame"))?;
        if !state.should_render {
            frame_stream
                .end(state.predicted_display_time, blend_mode, &[])
                .map_err(call("xrEndFrame"))?;
            continue;
        }
        let (view_flags, located) = session
            .locate_views(VIEW_TYPE, state.predicted_display_time, &space)
            .map_err(call("xrLocateViews"))?;
        // The runtime says whether it tracks the head in its world (a pose only inferred, as
        // after losing the map, is not tracked); without it nothing placed in that world can be
        // drawn (the frame loop withdraws the overlay and says why).
        let world_known = view_flags.contains(xr::ViewStateFlags::POSITION_TRACKED)
            && view_flags.contains(xr::ViewStateFlags::ORIENTATION_TRACKED);
        frame_loop.inputs().world.store(if world_known {
            WorldTracking::Tracked
        } else {
            WorldTracking::Lost
        });
        frame_loop.step();
        let mut image_indices = Vec::with_capacity(2);
        for eye in &mut eyes {
            let index = eye
                .handle
                .acquire_image()
                .map_err(call("xrAcquireSwapchainImage"))?;
            eye.handle
                .wait_image(xr::Duration::INFINITE)
                .map_err(call("xrWaitSwapchainImage"))?;
            image_indices.push(index as usize);
        }
        let mut targets = Vec::with_capacity(2);
        for ((eye, view), index) in eyes.iter().zip(&located).zip(&image_indices) {
            let projection = Projection::from_openxr_fov(
                [
                    f64::from(view.fov.angle_left),
                    f64::from(view.fov.angle_right),
                ],
                [f64::from(view.fov.angle_up), f64::from(view.fov.angle_down)],
                DEFAULT_NEAR_MM,
                DEFAULT_FAR_MM,
            )
            .map_err(|e| XrError::Vulkan(format!("runtime field of view: {e}")))?;
            let colour = eye
                .views
                .get(*index)
                .ok_or_else(|| XrError::Vulkan("swapchain image index out of range".into()))?;
            targets.push(Target {
                view: View {
                    hmd_from_eye: hmd_from_eye(&hmd_from_xr_pose_m(&view.pose)),
                    projection,
                },
                colour,
                size_px: eye.size_px,
            });
        }
        renderer.render(frame_loop.scene(), &targets);
        for eye in &mut eyes {
            eye.handle
                .release_image()
                .map_err(call("xrReleaseSwapchainImage"))?;
        }
        let rect = |eye: &EyeSwapchain| xr::Rect2Di {
            offset: xr::Offset2Di { x: 0, y: 0 },
            extent: xr::Extent2Di {
                width: i32::try_from(eye.size_px.0).unwrap_or(i32::MAX),
                height: i32::try_from(eye.size_px.1).unwrap_or(i32::MAX),
            },
        };
        let projection_views: Vec<xr::CompositionLayerProjectionView<'_, xr::Vulkan>> = eyes
            .iter()
            .zip(&located)
            .map(|(eye, view)| {
                xr::CompositionLayerProjectionView::new()
                    .pose(view.pose)
                    .fov(view.fov)
                    .sub_image(
                        xr::SwapchainSubImage::new()
                            .swapchain(&eye.handle)
                            .image_array_index(0)
                            .image_rect(rect(eye)),
                    )
            })
            .collect();
        let layer = xr::CompositionLayerProjection::new()
            .space(&space)
            .views(&projection_views);
        frame_stream
            .end(state.predicted_display_time, blend_mode, &[&layer])
            .map_err(call("xrEndFrame"))?;
        frames += 1;
        if options.max_frames.is_some_and(|max| frames >= max) {
            break;
        }
    }
    // The runtime's handles go before the Vulkan device they use.
    drop(eyes);
    drop(frame_stream);
    drop(frame_waiter);
    drop(space);
    drop(session);
    Ok(frames)
}
