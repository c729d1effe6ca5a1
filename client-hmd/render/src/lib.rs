//! Headset rendering (wgpu): the scene the wearer sees, drawn at display rate.
//!
//! - [`scene`]: [`SceneState`], the items (models, landmarks, trajectories with guide disks,
//!   incision lines, tool extensions), their appearance, every body's tracking state and the
//!   guidance figures, built from a [`surgnav_config::Application`] and updated with
//!   [`surgnav_core::update::TrackingUpdate`]s.
//! - [`background`]: video see-through, the camera image behind the scene, undistorted on the
//!   GPU to the pinhole the overlay is drawn with.
//! - [`camera`]: [`View`]s (OpenCV eye frame, mm) with off-axis [`Projection`]s; [`StereoView`].
//! - [`renderer`]: [`SceneRenderer`], drawing a scene for one or more views into colour targets.
//! - [`headless`]: [`HeadlessRenderer`], offscreen to images and PNG (Mesa's lavapipe works).
//! - [`overlay`], [`text`]: state list, numeric guidance and the held-pose warning, with real
//!   glyphs from an embedded font.
//! - [`mesh`]: render meshes from configuration meshes and generated shapes.
//! - [`display`]: the display-rate loop: [`SharedInputs`] (latest-value cells the network side
//!   and the head tracker write, never waited on), [`FrameLoop`] (newest inputs per frame, server
//!   answers aged on the headset: tracked → extended → lost by each body's policy).
//! - [`window`]: a desktop window (winit) showing a (simulated) headset's view, or a headset
//!   client's video see-through view (its [`ViewSource`] gives each frame's eye and camera
//!   image), with screenshots; [`sim`]: the simulated world for it. `xr` (feature `openxr`): the OpenXR backend.
//!
//! Frames and units: millimetres; eyes in the OpenCV frame (`hmd_from_eye`); models, landmarks,
//! trajectories and incision lines in image space (LPS), placed by `hmd_from_image`; tool
//! extensions in the tip frame, placed by `hmd_from_tip`.
//!
//! Use from the headset client:
//!
//! ```no_run
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! use surgnav_render::display::{FrameLoop, MonotonicClock, SharedInputs};
//! use surgnav_render::{SceneState, WindowOptions, run_window};
//!
//! let app = surgnav_config::load(std::path::Path::new("config/examples/minimal.toml"))?;
//! let scene = SceneState::from_application(&app); // scene.rejected(): items left out, and why
//! let inputs = SharedInputs::new();
//! // Network thread: inputs.tracking.store(update); head tracker: inputs.head.store(pose);
//! // operator: inputs.push_change(SceneChange::Visible { .. }).
//! let frame_loop = FrameLoop::new(scene, inputs.clone(), Box::new(MonotonicClock::starting_at(0)));
//! run_window(frame_loop, WindowOptions::default())?; // on the main thread
//! # Ok(())
//! # }
//! ```

pub mod background;
pub mod camera;
pub mod display;
pub mod headless;
pub mod mesh;
pub mod overlay;
pub mod renderer;
pub mod scene;
pub mod sim;
pub mod text;
pub mod window;

pub use background::{BackgroundError, BackgroundImage};
pub use camera::{Projection, StereoView, View, ViewError};
pub use display::{
    Degraded, FrameLoop, HeadPose, Latest, SceneChange, ServerLink, SharedInputs, UntrustedTool,
    WorldTracking,
};
pub use headless::{HeadlessRenderer, save_png};
pub use renderer::{FrameReport, Gpu, RenderError, SceneRenderer, Target};
pub use scene::{Appearance, ItemId, ItemKind, SceneError, SceneState};
pub use window::{FrameView, HeadView, ViewSource, WindowOptions, run_window, run_window_with};

#[cfg(feature = "openxr")]
pub mod xr;
