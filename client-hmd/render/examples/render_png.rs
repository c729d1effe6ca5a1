//! Renders an application's scene, as a headset would see it with a tool near the first
//! trajectory, to PNG: `cargo run -p surgnav-render --example render_png -- APP.toml OUT_DIR
//! [WIDTH HEIGHT]`. Writes `mono.png`, `left.png`, `right.png` and `held.png` (the tool's marker
//! hidden: the held-pose warning).

use std::path::PathBuf;

use anyhow::Context;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use surgnav_core::update::{BodyUpdate, PoseQuality, ToolUpdate, TrackingState, TrackingUpdate};
use surgnav_render::scene::SceneState;
use surgnav_render::{HeadlessRenderer, Projection, StereoView, View, save_png};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let config = PathBuf::from(
        args.first()
            .context("usage: render_png APP.toml OUT_DIR [W H]")?,
    );
    let out = PathBuf::from(
        args.get(1)
            .context("usage: render_png APP.toml OUT_DIR [W H]")?,
    );
    let width: u32 = args.get(2).map_or(Ok(960), |s| s.parse())?;
    let height: u32 = args.get(3).map_or(Ok(720), |s| s.parse())?;
    std::fs::create_dir_all(&out)?;
    let app = surgnav_config::load(&config)?;
    let mut scene = SceneState::from_application(&app);
    for e in scene.rejected() {
        eprintln!("not shown: {e}");
    }
    // Image space 550 mm in front of the eye, superior up, anterior towards the viewer.
    let (lo, hi) = app
        .models
        .first()
        .and_then(|m| m.mesh.bounds_mm())
        .context("the application has no model")?;
    let centre = (lo.coords + hi.coords) / 2.0;
    let rotation = UnitQuaternion::from_euler_angles(std::f64::consts::FRAC_PI_2, 0.0, 0.0)
        * UnitQuaternion::from_euler_angles(0.0, 0.0, 0.5);
    let hmd_from_image = Isometry3::from_parts(
        Translation3::from(Vector3::new(0.0, 0.0, 550.0) - rotation * centre),
        rotation,
    );
    let reference = app
        .bodies
        .iter()
        .find(|b| matches!(b.kind, surgnav_config::BodyKind::PatientReference))
        .map(|b| b.name.clone());
    let tool = app.tools.first();
    let tip = app.trajectories.first().map(|t| {
        let u = (t.exit_mm - t.entry_mm).normalize();
        let tip_image = t.entry_mm - u * 20.0 + Vector3::new(1.2, 0.8, 0.0);
        let pointing = UnitQuaternion::rotation_between(&Vector3::z(), &(-u)).unwrap_or_default()
            * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 1.5f64.to_radians());
        hmd_from_image * Isometry3::from_parts(Translation3::from(tip_image.coords), pointing)
    });
    let make_update = |tool_state: TrackingState| TrackingUpdate {
        frame_sequence: 1,
        capture_time_ns: 0,
        bodies: reference
            .iter()
            .map(|r| (r.clone(), TrackingState::Tracked))
            .chain(tool.map(|t| (t.body.clone(), tool_state)))
            .map(|(body_id, state)| BodyUpdate {
                body_id,
                state,
                hmd_from_body: Some(Isometry3::identity()),
                quality: PoseQuality::default(),
            })
            .collect(),
        tools: tool
            .map(|t| ToolUpdate {
                tool_id: t.name.clone(),
                body_id: t.body.clone(),
                state: tool_state,
                hmd_from_tip: tip,
            })
            .into_iter()
            .collect(),
        hmd_from_image: Some(hmd_from_image),
        timings: Default::default(),
        frames_dropped: 0,
        server_receive_ns: 0,
        server_send_ns: 0,
        camera_world_pose: Default::default(),
    };
    scene.apply_update(&make_update(TrackingState::Tracked));
    let mut renderer = HeadlessRenderer::new_multisampled(width, height)?;
    eprintln!("adapter: {}", renderer.adapter_description());
    let projection =
        Projection::symmetric(43.0, f64::from(width) / f64::from(height), 50.0, 5000.0)?;
    let view = View {
        hmd_from_eye: Isometry3::identity(),
        projection,
    };
    save_png(&renderer.render(&scene, &view)?, &out.join("mono.png"))?;
    let stereo = StereoView::from_head(&Isometry3::identity(), 63.0, projection, projection);
    let [left, right] = renderer.render_stereo(&scene, &stereo)?;
    save_png(&left, &out.join("left.png"))?;
    save_png(&right, &out.join("right.png"))?;
    scene.apply_update(&make_update(TrackingState::Extended { age_s: 0.15 }));
    save_png(&renderer.render(&scene, &view)?, &out.join("held.png"))?;
    eprintln!("wrote {}", out.display());
    Ok(())
}
