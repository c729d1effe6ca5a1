//! Debug: how many frames of each landmark window see the pointer and the reference.
use surgnav_eval::measure::{Tracking, body_index};
use surgnav_eval::params::EvalParams;
use surgnav_eval::registration;
use surgnav_eval::scenes::Headset;

fn main() -> anyhow::Result<()> {
    let params = EvalParams::defaults();

    let app = registration::head_app()?;
    let input = registration::TrialInput {
        app: app.clone(),
        pointer: registration::POINTER.into(),
        reference: registration::REFERENCE.into(),
        headset: Headset::Hl2,
        pivot_tip_error: [None; 3],
        trackings: vec![Tracking::Ours, Tracking::Published],
        surface_points: Vec::new(),
    };
    let s = registration::session(&input, &params, 7)?;
    let p = body_index(&app, registration::POINTER)?;
    let r = body_index(&app, registration::REFERENCE)?;
    for (label, w) in &s.windows {
        let seen = |t: Tracking, b: usize| {
            w.iter()
                .filter(|&&i| s.observations[i].pose(t, b).is_some())
                .count()
        };
        let truth = &s.observations[w[0]].truth;
        let vis: Vec<String> = truth
            .bodies
            .iter()
            .map(|b| {
                format!(
                    "{}:{}",
                    b.name,
                    b.markers
                        .iter()
                        .map(|m| m.corners_visible.iter().filter(|v| **v).count())
                        .sum::<usize>()
                )
            })
            .collect();
        let tips = registration::window_tips(&s, w, Tracking::Ours, p, r, &s.true_tip);
        let cap = surgnav_core::registration::capture::capture_landmark(
            &tips,
            &registration::capture_config(&params),
        );
        println!(
            "  capture: {:?}",
            cap.map(|c| (c.spread_rms_mm, c.max_deviation_mm))
        );
        println!(
            "{label}: {} frames, ours pointer {} ref {}, published pointer {} ref {}; truth label {:?}; visible corners {:?}",
            w.len(),
            seen(Tracking::Ours, p),
            seen(Tracking::Ours, r),
            seen(Tracking::Published, p),
            seen(Tracking::Published, r),
            truth
                .bodies
                .iter()
                .map(|b| b.label.clone())
                .collect::<Vec<_>>(),
            vis
        );
    }
    Ok(())
}
