//! Headset rendering (wgpu): the scene the wearer sees, drawn at display rate.
//!
//! - [`scene`]: [`SceneState`], the items (models, landmarks, trajectories with guide disks,
//!   incision lines, tool extensions), their appearance, every body's tracking state and the
//!   guidance figures, built from a [`surgnav_config::Application`] and updated with
//!   [`surgnav_core::update::TrackingUpdate`]s.
//! - [`camera`]: [`View`]s (OpenCV eye frame, mm) with off-axis [`Projection`]s; [`StereoView`].
//! - [`renderer`]: [`SceneRenderer`], drawing a scene for one or more views into colour targets.
//! - [`headless`]: [`HeadlessRenderer`], offscreen to images and PNG (Mesa's lavapipe works).
//! - [`overlay`], [`text`]: state list, numeric guidance and the held-pose warning, with real
//!   glyphs from an embedded font.
//! - [`mesh`]: render meshes from configuration meshes and generated shapes.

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

pub use camera::{Projection, StereoView, View, ViewError};
pub use display::{FrameLoop, HeadPose, Latest, SceneChange, SharedInputs};
pub use headless::{HeadlessRenderer, save_png};
pub use renderer::{FrameReport, Gpu, RenderError, SceneRenderer, Target};
pub use scene::{Appearance, ItemId, ItemKind, SceneError, SceneState};
pub use window::{WindowOptions, run_window};

#[cfg(feature = "openxr")]
pub mod xr;
