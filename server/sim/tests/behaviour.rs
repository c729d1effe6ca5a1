#![allow(clippy::unwrap_used, clippy::expect_used)] // tests
//! What each knob of the simulator does, and does not do.

mod common;

use common::*;
use nalgebra::Point3;
use surgnav_sequence::records::{
    FrameRecord, GroundTruthRecord, SequenceRecord, isometry_from_matrix,
};
use surgnav_sim::motion::Motion;
use surgnav_sim::{HeadsetErrors, ScenarioKind, ScenarioSettings, Scene, SimSettings, Simulator};

/// Rounding of the pose arithmetic, mm or matrix entries.
const EXACT: f64 = 1e-9;

fn with_errors(errors: HeadsetErrors) -> SimSettings {
    SimSettings {
        errors,
        ..clean_settings(3)
    }
}

fn corners(sim: &Simulator, frame: usize) -> Vec<[[f64; 2]; 4]> {
    sim.frame_truth(frame)
        .bodies
        .iter()
        .flat_map(|b| b.markers.iter().map(|m| m.corners_px))
        .collect()
}

fn moving_scene() -> Scene {
    let app = surgnav_config::load(&config_path("ventricular_catheter.toml")).unwrap();
    Scene::from_application(
        &app,
        ScenarioKind::Pivot,
        &ScenarioSettings {
            seed: 3,
            duration_s: 1.0,
            ..ScenarioSettings::default()
        },
    )
    .unwrap()
}

#[test]
fn same_seed_gives_identical_bytes_whatever_the_order_or_threads() {
    let settings = |threads| SimSettings {
        seed: 42,
        render: surgnav_sim::RenderSettings {
            noise_sigma: 2.0,
            occlusion_probability: 0.5,
            threads,
            ..clean_settings(3).render
        },
        ..clean_settings(3)
    };
    let a = simulator(moving_scene(), settings(1));
    let b = simulator(moving_scene(), settings(3));
    let fa: Vec<_> = a.frames().collect();
    assert_eq!(
        b.frame(2).image,
        fa[2].image,
        "frame 2 rendered alone, other thread count"
    );
    assert_eq!(b.frame(0).image, fa[0].image);
    let c = simulator(
        moving_scene(),
        SimSettings {
            seed: 43,
            ..settings(1)
        },
    );
    assert_ne!(c.frame(0).image, fa[0].image, "another seed, other noise");
}

#[test]
fn time_offset_reports_the_true_pose_at_the_offset_time_and_changes_nothing_else() {
    let offset_ms = 33.0;
    let base = simulator(moving_scene(), with_errors(HeadsetErrors::default()));
    let shifted = simulator(
        moving_scene(),
        with_errors(HeadsetErrors {
            time_offset_ms: offset_ms,
            ..HeadsetErrors::default()
        }),
    );
    for k in 0..3 {
        let t = shifted.timestamp_ns(k);
        let expected = shifted.true_hmd_from_camera(t + 33_000_000);
        assert!(max_abs_diff(&shifted.reported_hmd_from_camera(k), &expected) < EXACT);
        assert!(
            max_abs_diff(
                &base.reported_hmd_from_camera(k),
                &base.true_hmd_from_camera(t)
            ) < EXACT
        );
        assert!(
            max_abs_diff(
                &shifted.reported_hmd_from_camera(k),
                &base.reported_hmd_from_camera(k)
            ) > 1e-3
        );
        assert_eq!(corners(&base, k), corners(&shifted, k));
    }
    assert_eq!(base.frame(1).image, shifted.frame(1).image);
}

#[test]
fn slam_jitter_and_drift_move_only_the_reported_pose() {
    let base = simulator(moving_scene(), with_errors(HeadsetErrors::default()));
    let noisy = simulator(
        moving_scene(),
        with_errors(HeadsetErrors {
            slam_jitter_mm: 0.5,
            slam_jitter_deg: 0.1,
            slam_drift_mm_per_s: 10.0,
            slam_drift_deg_per_s: 1.0,
            ..HeadsetErrors::default()
        }),
    );
    for k in 0..3 {
        let t = noisy.timestamp_ns(k);
        let err = noisy.reported_hmd_from_camera(k).inverse() * noisy.true_hmd_from_camera(t);
        let mm = err.translation.vector.norm();
        assert!(mm > 1e-3 && mm < 5.0, "frame {k}: {mm} mm");
        assert_eq!(corners(&base, k), corners(&noisy, k));
    }
    // Drift grows with time: after 10 s the reported world is ~100 mm and ~10° off.
    let drift = noisy.drift(10_000_000_000);
    assert!((drift.translation.vector.norm() - 100.0).abs() < 1e-9);
    assert!((drift.rotation.angle().to_degrees() - 10.0).abs() < 1e-9);
    assert_eq!(base.frame(2).image, noisy.frame(2).image);
}

#[test]
fn reported_intrinsics_differ_while_truth_and_image_use_the_true_ones() {
    let errors = HeadsetErrors {
        focal_error_pct: 1.5,
        principal_point_error_px: [3.0, -2.0],
        distortion_error: [0.02, 0.0, 0.0, 0.0, 0.0],
        ..HeadsetErrors::default()
    };
    let base = simulator(two_marker_scene(), with_errors(HeadsetErrors::default()));
    let off = simulator(two_marker_scene(), with_errors(errors));
    let (t, r) = (off.true_intrinsics(), off.reported_intrinsics());
    assert_eq!(*t, small_camera());
    assert!((r.focal_px()[0] / t.focal_px()[0] - 1.015).abs() < 1e-12);
    assert_eq!(r.principal_point_px()[0], t.principal_point_px()[0] + 3.0);
    assert_ne!(r.distortion(), t.distortion());
    let frame = off.frame(0);
    assert_eq!(frame.true_intrinsics, *t);
    assert_eq!(frame.reported_intrinsics, *r);
    assert_eq!(corners(&base, 0), corners(&off, 0));
    assert_eq!(base.frame(0).image, frame.image);
}

#[test]
fn print_scale_moves_true_corners_but_not_the_configured_geometry() {
    let base = simulator(two_marker_scene(), with_errors(HeadsetErrors::default()));
    let scaled = simulator(
        two_marker_scene(),
        with_errors(HeadsetErrors {
            print_scale: 1.02,
            ..HeadsetErrors::default()
        }),
    );
    assert_eq!(scaled.scene().bodies[0].markers[0].edge_mm, 60.0);
    assert!((scaled.printed_edge_mm(0, 0).unwrap() - 61.2).abs() < 1e-12);
    let (a, b) = (base.frame_truth(0), scaled.frame_truth(0));
    for (ba, bb) in a.bodies.iter().zip(&b.bodies) {
        assert!(max_abs_diff(&ba.hmd_from_body, &bb.hmd_from_body) == 0.0);
        let (ca, cb) = (ba.markers[0].corners_px, bb.markers[0].corners_px);
        // The printed square grows by 2 %: each projected edge grows by about as much.
        let edge = |c: [[f64; 2]; 4]| (c[0][0] - c[1][0]).hypot(c[0][1] - c[1][1]);
        let ratio = edge(cb) / edge(ca);
        assert!((ratio - 1.02).abs() < 0.003, "{ratio}");
    }
    assert_ne!(base.frame(0).image, scaled.frame(0).image);
}

#[test]
fn flatness_bends_the_image_but_keeps_the_corners() {
    let base = simulator(two_marker_scene(), with_errors(HeadsetErrors::default()));
    let bent = simulator(
        two_marker_scene(),
        with_errors(HeadsetErrors {
            flatness_mm: 1.5,
            ..HeadsetErrors::default()
        }),
    );
    assert_eq!(corners(&base, 0), corners(&bent, 0));
    assert_ne!(base.frame(0).image, bent.frame(0).image);
}

#[test]
fn blur_shutter_and_noise_change_the_image_only() {
    let base = simulator(moving_scene(), clean_settings(2));
    let mut settings = clean_settings(2);
    settings.render.exposure_ms = 10.0;
    settings.render.rolling_shutter_ms = 20.0;
    settings.render.noise_sigma = 2.0;
    settings.render.blur_sigma_px = 0.8;
    settings.render.illumination_gradient = 0.3;
    let degraded = simulator(moving_scene(), settings);
    assert_eq!(corners(&base, 1), corners(&degraded, 1));
    assert!(
        max_abs_diff(
            &base.reported_hmd_from_camera(1),
            &degraded.reported_hmd_from_camera(1)
        ) == 0.0
    );
    let (a, b) = (base.frame(1).image, degraded.frame(1).image);
    let diff: f64 = a
        .data
        .iter()
        .zip(&b.data)
        .map(|(x, y)| f64::from(x.abs_diff(*y)))
        .sum::<f64>()
        / a.data.len() as f64;
    assert!(diff > 1.0, "mean change {diff}");
}

#[test]
fn noise_has_the_requested_sigma() {
    let mut scene = two_marker_scene();
    scene.bodies.clear();
    let mut settings = clean_settings(1);
    settings.render.background_texture = false;
    let flat = simulator(scene.clone(), settings.clone());
    settings.render.noise_sigma = 3.0;
    let noisy = simulator(scene, settings);
    let (a, b) = (flat.frame(0).image, noisy.frame(0).image);
    let n = a.data.len() as f64;
    let var = a
        .data
        .iter()
        .zip(&b.data)
        .map(|(x, y)| (f64::from(*y) - f64::from(*x)).powi(2))
        .sum::<f64>()
        / n;
    // Rounding adds 1/12 to the variance.
    assert!(
        (var.sqrt() - (9.0f64 + 1.0 / 12.0).sqrt()).abs() < 0.05,
        "{}",
        var.sqrt()
    );
}

#[test]
fn occluders_hide_the_corners_they_cover() {
    let mut settings = clean_settings(20);
    settings.render.occlusion_probability = 1.0;
    settings.render.occluder_radius = 0.6;
    let sim = simulator(two_marker_scene(), settings);
    let mut hidden = 0;
    for k in 0..20 {
        let truth = sim.frame_truth(k);
        assert_eq!(truth.occluders.len(), 1);
        let o = truth.occluders[0];
        for m in truth.bodies.iter().flat_map(|b| &b.markers) {
            for (c, &visible) in m.corners_px.iter().zip(&m.corners_visible) {
                let inside = (c[0] - o.center_px[0]).hypot(c[1] - o.center_px[1]) <= o.radius_px;
                assert_eq!(visible, !inside);
                hidden += usize::from(inside);
            }
        }
    }
    assert!(hidden > 0);
}

#[test]
fn pivot_keeps_the_tip_fixed_while_the_tool_turns() {
    let scene = moving_scene();
    let tool = scene
        .bodies
        .iter()
        .find(|b| matches!(b.motion, Motion::Tool(_)))
        .unwrap();
    let tip = Point3::from(tool.tip_in_body_mm.unwrap());
    let at = |t: f64| tool.motion.hmd_from_body(t);
    let p0 = at(0.0) * tip;
    let mut largest_turn: f64 = 0.0;
    for i in 0..=200 {
        let t = i as f64 * 0.005;
        assert!(point_distance(&(at(t) * tip), &p0) < 1e-9, "t = {t}");
        largest_turn = largest_turn.max(at(0.0).rotation.angle_to(&at(t).rotation).to_degrees());
    }
    assert!(largest_turn > 10.0, "{largest_turn}°");
    // The pivot is the static reference's divot.
    let app = surgnav_config::load(&config_path("ventricular_catheter.toml")).unwrap();
    let surgnav_config::BodyKind::StaticReference {
        body_from_divot: Some(divot),
        ..
    } = &app.body("table_reference").unwrap().kind
    else {
        panic!("example changed")
    };
    let table = scene
        .bodies
        .iter()
        .find(|b| b.name == "table_reference")
        .unwrap();
    assert!(
        point_distance(
            &(table.motion.hmd_from_body(0.0) * divot * Point3::origin()),
            &p0
        ) < 1e-9
    );
}

#[test]
fn calibrator_hold_keeps_the_tip_in_each_hole() {
    let app = surgnav_config::load(&config_path("ventricular_catheter.toml")).unwrap();
    let settings = ScenarioSettings {
        seed: 5,
        duration_s: 3.0,
        tool: Some("catheter".into()),
        ..ScenarioSettings::default()
    };
    let scene = Scene::from_application(&app, ScenarioKind::Calibrator, &settings).unwrap();
    let cal = scene
        .bodies
        .iter()
        .find(|b| b.name == "calibrator")
        .unwrap();
    let tool = scene.bodies.iter().find(|b| b.name == "catheter").unwrap();
    let tip = Point3::from(tool.tip_in_body_mm.unwrap());
    let surgnav_config::BodyKind::Calibrator { holes } = &app.body("calibrator").unwrap().kind
    else {
        panic!("example changed")
    };
    let mut seen = Vec::new();
    for i in 0..300 {
        let t = i as f64 * 0.01;
        let Some(label) = tool.motion.label(t) else {
            continue;
        };
        let hole = holes.iter().find(|h| h.name == label).unwrap();
        let hole_mm = cal.motion.hmd_from_body(t) * hole.body_from_hole * Point3::origin();
        assert!(point_distance(&(tool.motion.hmd_from_body(t) * tip), &hole_mm) < 1e-9);
        if !seen.contains(&label) {
            seen.push(label);
        }
    }
    assert_eq!(seen, ["hole_2mm", "hole_3mm", "hole_5mm"]);
}

#[test]
fn pointer_touches_each_registration_landmark() {
    let app = surgnav_config::load(&config_path("ventricular_catheter.toml")).unwrap();
    let settings = ScenarioSettings {
        duration_s: 6.0,
        ..ScenarioSettings::default()
    };
    let scene = Scene::from_application(&app, ScenarioKind::Landmarks, &settings).unwrap();
    let hmd_from_image = scene.hmd_from_image.unwrap();
    let pointer = scene
        .bodies
        .iter()
        .find(|b| matches!(b.motion, Motion::Tool(_)))
        .unwrap();
    let tip = Point3::from(pointer.tip_in_body_mm.unwrap());
    let mut touched = Vec::new();
    for i in 0..600 {
        let t = i as f64 * 0.01;
        if let Some(label) = pointer.motion.label(t) {
            let l = app.landmarks.iter().find(|l| l.name == label).unwrap();
            let expected = hmd_from_image * l.position_mm;
            assert!(point_distance(&(pointer.motion.hmd_from_body(t) * tip), &expected) < 1e-9);
            if touched.last() != Some(&label) {
                touched.push(label);
            }
        }
    }
    let registration: Vec<_> = app
        .registration_landmarks()
        .map(|l| l.name.as_str())
        .collect();
    assert_eq!(touched, registration);
}

#[test]
fn insertion_follows_the_trajectory_within_the_hand_tremor() {
    let app = surgnav_config::load(&config_path("ventricular_catheter.toml")).unwrap();
    let settings = ScenarioSettings {
        duration_s: 4.0,
        ..ScenarioSettings::default()
    };
    let scene = Scene::from_application(&app, ScenarioKind::Insertion, &settings).unwrap();
    let w = scene.hmd_from_image.unwrap();
    let traj = &app.trajectories[0];
    let (entry, exit) = (w * traj.entry_mm, w * traj.exit_mm);
    let dir = (exit - entry).normalize();
    let tool = scene.bodies.iter().find(|b| b.name == "catheter").unwrap();
    let tip = Point3::from(tool.tip_in_body_mm.unwrap());
    let at = |t: f64| tool.motion.hmd_from_body(t) * tip;
    for i in 0..=400 {
        let p = at(i as f64 * 0.01);
        let v = p - entry;
        let off_line = (v - dir * v.dot(&dir)).norm();
        assert!(off_line < 0.4 * 1.5, "{off_line} mm off the line");
    }
    assert!(point_distance(&at(4.0), &exit) < 0.6);
    assert!(
        (at(0.0) - entry).dot(&dir) < -20.0,
        "starts outside the entry point"
    );
}

#[test]
fn head_motion_is_smooth_and_wearer_sized() {
    let app = surgnav_config::load(&config_path("minimal.toml")).unwrap();
    let scene =
        Scene::from_application(&app, ScenarioKind::HeadMotion, &ScenarioSettings::default())
            .unwrap();
    let dt = 1e-3;
    let pose = |t: f64| scene.head.hmd_from_camera(t);
    let mut max_speed: f64 = 0.0;
    let mut max_accel: f64 = 0.0;
    let mut travel: f64 = 0.0;
    let p0 = pose(0.0).translation.vector;
    for i in 1..5000 {
        let t = i as f64 * dt;
        let (a, b, c) = (pose(t - dt), pose(t), pose(t + dt));
        let v = (c.translation.vector - a.translation.vector).norm() / (2.0 * dt);
        let acc = (c.translation.vector - 2.0 * b.translation.vector + a.translation.vector).norm()
            / (dt * dt);
        let w = a.rotation.angle_to(&c.rotation).to_degrees() / (2.0 * dt);
        max_speed = max_speed.max(v);
        max_accel = max_accel.max(acc);
        assert!(w < 30.0, "angular speed {w}°/s at {t}");
        travel = travel.max((b.translation.vector - p0).norm());
    }
    // A wearer looking at a surgical field: tens of mm, below ~0.2 m/s and 1 m/s².
    assert!(travel > 5.0 && travel < 80.0, "{travel}");
    assert!(max_speed < 200.0, "{max_speed} mm/s");
    assert!(max_accel < 1000.0, "{max_accel} mm/s²");
    // Bodies stand still.
    for b in &scene.bodies {
        assert!(max_abs_diff(&b.motion.hmd_from_body(0.0), &b.motion.hmd_from_body(3.0)) == 0.0);
    }
}

#[test]
fn every_scenario_builds_from_the_examples() {
    let app = surgnav_config::load(&config_path("ventricular_catheter.toml")).unwrap();
    for kind in [
        ScenarioKind::HeadMotion,
        ScenarioKind::Pivot,
        ScenarioKind::Calibrator,
        ScenarioKind::Landmarks,
        ScenarioKind::Insertion,
    ] {
        let scene = Scene::from_application(&app, kind, &ScenarioSettings::default()).unwrap();
        let sim = Simulator::new(scene, small_camera(), clean_settings(2)).unwrap();
        let truth = sim.frame_truth(1);
        let visible = truth
            .bodies
            .iter()
            .flat_map(|b| &b.markers)
            .filter(|m| m.fully_visible())
            .count();
        let report: Vec<String> = truth
            .bodies
            .iter()
            .flat_map(|b| &b.markers)
            .map(|m| format!("{} {:?} {:?}", m.name, m.corners_visible, m.corners_px[0]))
            .collect();
        assert!(
            visible >= 3,
            "{kind:?}: {visible} markers fully visible: {report:#?}"
        );
    }
    let minimal = surgnav_config::load(&config_path("minimal.toml")).unwrap();
    assert!(
        Scene::from_application(
            &minimal,
            ScenarioKind::Calibrator,
            &ScenarioSettings::default()
        )
        .is_err()
    );
}

#[test]
fn cli_writes_a_sequence_folder_that_reads_back() {
    use clap::Parser;
    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        sim: surgnav_sim::cli::SimArgs,
    }
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("seq");
    let config = config_path("minimal.toml");
    let cli = Cli::parse_from([
        "sim",
        "head-motion",
        "--config",
        config.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--frames",
        "2",
        "--camera",
        "hl2-760x428",
        "--supersample",
        "2",
        "--noise-sigma",
        "2",
        "--time-offset-ms",
        "-12.5",
        "--distortion",
        "-0.05,0.01,0,0,0",
        "--principal-point-error-px",
        "1.5,-0.5",
    ]);
    surgnav_sim::cli::run(&cli.sim).unwrap();
    let seq: SequenceRecord =
        serde_json::from_str(&std::fs::read_to_string(out.join("sequence.json")).unwrap()).unwrap();
    assert_eq!(
        (seq.format.as_str(), seq.version, seq.frame_count),
        ("surgnav-frame-sequence", 1, 2)
    );
    assert_eq!(seq.details["settings"]["errors"]["time_offset_ms"], -12.5);
    let frames: Vec<FrameRecord> = std::fs::read_to_string(out.join("frames.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let truth: Vec<GroundTruthRecord> = std::fs::read_to_string(out.join("ground_truth.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!((frames.len(), truth.len()), (2, 2));
    assert_eq!(frames[1].timestamp_ns, 33_333_333);
    assert_eq!(frames[0].intrinsics.cx_px, truth[0].intrinsics.cx_px + 1.5);
    assert!(isometry_from_matrix(&frames[0].hmd_from_camera).is_some());
    let png = image::open(out.join(&frames[1].file)).unwrap().to_luma8();
    assert_eq!(png.dimensions(), (760, 428));
    assert_eq!(truth[0].bodies.len(), 2);
    assert!(truth[0].bodies.iter().all(|b| {
        b.markers
            .iter()
            .all(|m| m.corners_visible.iter().all(|&v| v))
    }));
}

/// Where the rendered image puts the edge between `a` and `b` (the black square's side, black on
/// the side of `inside`), measured independently of any detector: across the edge, the sum of
/// black coverage `(PAPER − I)/(PAPER − INK)` over a window of pixels is the distance from the
/// window's outer end to the edge (exact for an area-sampled straight step edge). Returns the line
/// fitted to those positions as `(point, direction)`.
fn measured_edge(
    image: &surgnav_sim::GrayImage,
    a: [f64; 2],
    b: [f64; 2],
    inside: [f64; 2],
) -> ([f64; 2], [f64; 2]) {
    use surgnav_sim::render_levels::{INK, PAPER};
    let (paper, ink) = (f64::from(PAPER), f64::from(INK));
    let horizontal = (b[0] - a[0]).abs() > (b[1] - a[1]).abs();
    // Along-axis coordinate s, across-axis coordinate r.
    let (sa, ra, sb, rb, si, ri) = if horizontal {
        (a[0], a[1], b[0], b[1], inside[0], inside[1])
    } else {
        (a[1], a[0], b[1], b[0], inside[1], inside[0])
    };
    let black_after = {
        let r_line = ra + (rb - ra) * (si - sa) / (sb - sa);
        ri > r_line
    };
    let (lo, hi) = (sa.min(sb), sa.max(sb));
    let mut pts = Vec::new();
    const HALF: i64 = 5;
    for s in (lo + 6.0).ceil() as i64..=(hi - 6.0).floor() as i64 {
        let r_line = ra + (rb - ra) * (s as f64 - sa) / (sb - sa);
        let (r0, r1) = (r_line.round() as i64 - HALF, r_line.round() as i64 + HALF);
        let mut black = 0.0;
        for r in r0..=r1 {
            let (x, y) = if horizontal { (s, r) } else { (r, s) };
            let v = f64::from(image.get(x as u32, y as u32).unwrap());
            black += ((paper - v) / (paper - ink)).clamp(0.0, 1.0);
        }
        let edge = if black_after {
            r1 as f64 + 0.5 - black
        } else {
            r0 as f64 - 0.5 + black
        };
        pts.push((s as f64, edge));
    }
    // Least-squares r = m s + k.
    let n = pts.len() as f64;
    let (ms, mr) = (
        pts.iter().map(|p| p.0).sum::<f64>() / n,
        pts.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let m = pts.iter().map(|p| (p.0 - ms) * (p.1 - mr)).sum::<f64>()
        / pts.iter().map(|p| (p.0 - ms).powi(2)).sum::<f64>();
    if horizontal {
        ([ms, mr], [1.0, m])
    } else {
        ([mr, ms], [m, 1.0])
    }
}

fn intersect_lines(p: ([f64; 2], [f64; 2]), q: ([f64; 2], [f64; 2])) -> [f64; 2] {
    let ((p0, d0), (p1, d1)) = (p, q);
    let det = d0[0] * -d1[1] - d0[1] * -d1[0];
    let (rx, ry) = (p1[0] - p0[0], p1[1] - p0[1]);
    let t = (rx * -d1[1] - ry * -d1[0]) / det;
    [p0[0] + t * d0[0], p0[1] + t * d0[1]]
}

/// Anti-aliased edges recovered from intensities land within this of the true lines, for `n × n`
/// rotated-grid samples: an edge nearly parallel to a pixel axis is quantised to `1/n²` px, a
/// shift of at most `1/(2n²)`; plus 0.005 px for the measurement itself (its window catches the
/// next cells' blur at the ends).
fn edge_tolerance_px(n: u32) -> f64 {
    0.5 / f64::from(n * n) + 0.005
}

#[test]
fn rendered_edges_meet_at_the_true_corners() {
    for n in [4, 8] {
        let mut settings = clean_settings(1);
        settings.render.background_texture = false;
        settings.render.supersample = n;
        let sim = simulator(two_marker_scene(), settings);
        let frame = sim.frame(0);
        let mut worst: f64 = 0.0;
        for body in &frame.truth.bodies {
            let c = body.markers[0].corners_px;
            let centre = [
                c.iter().map(|p| p[0]).sum::<f64>() / 4.0,
                c.iter().map(|p| p[1]).sum::<f64>() / 4.0,
            ];
            let edges: Vec<_> = (0..4)
                .map(|i| measured_edge(&frame.image, c[i], c[(i + 1) % 4], centre))
                .collect();
            for i in 0..4 {
                // Corner i lies on edges i−1 and i.
                let corner = intersect_lines(edges[(i + 3) % 4], edges[i]);
                let err = (corner[0] - c[i][0]).hypot(corner[1] - c[i][1]);
                worst = worst.max(err);
                assert!(
                    err < edge_tolerance_px(n),
                    "{n}x{n}: {} corner {i}: {err} px",
                    body.name
                );
            }
        }
        eprintln!("{n}x{n} samples: worst corner from rendered edges {worst:.4} px");
    }
}

#[test]
fn rolling_shutter_rows_show_the_scene_at_their_own_time() {
    // Row 0 is exposed readout/2 before the timestamp, the last row readout/2 after it.
    let readout_ms = 20.0;
    let mut settings = clean_settings(1);
    settings.render.rolling_shutter_ms = readout_ms;
    // Flat: far from plates a pixel takes one sample, near them n², and the plates' boxes differ
    // between the two renders.
    settings.render.background_texture = false;
    settings.start_time_ns = 500_000_000;
    let rolling = simulator(moving_scene(), settings.clone());
    let image = rolling.frame(0).image;
    let w = image.width as usize;
    let h = image.height as usize;
    for (row, shift_ns) in [(0, -10_000_000), (h - 1, 10_000_000)] {
        let mut global = settings.clone();
        global.render.rolling_shutter_ms = 0.0;
        global.start_time_ns += shift_ns;
        let at_row_time = simulator(moving_scene(), global).frame(0).image;
        let (a, b) = (
            &image.data[row * w..(row + 1) * w],
            &at_row_time.data[row * w..(row + 1) * w],
        );
        let differing = a.iter().zip(b).filter(|(x, y)| x != y).count();
        assert!(
            a.iter().zip(b).all(|(x, y)| x.abs_diff(*y) <= 1),
            "row {row}"
        );
        assert!(
            differing <= w / 100,
            "row {row}: {differing} pixels differ by one level"
        );
    }
    let mut global = settings;
    global.render.rolling_shutter_ms = 0.0;
    assert_ne!(simulator(moving_scene(), global).frame(0).image, image);
}

mod properties {
    use nalgebra::{Point3, Unit, Vector3};
    use proptest::prelude::*;
    use surgnav_core::camera::{Distortion, RadialTangential};
    use surgnav_sim::camera::{distort_normalized, undistort_normalized};
    use surgnav_sim::motion::{ToolState, tool_pose};

    proptest! {
        #[test]
        fn undistortion_inverts_distortion(
            k1 in -0.3f64..0.3, k2 in -0.1f64..0.1, p1 in -0.002f64..0.002, p2 in -0.002f64..0.002,
            x in -0.6f64..0.6, y in -0.35f64..0.35,
        ) {
            let d = Distortion::RadialTangential(RadialTangential { k1, k2, p1, p2, ..RadialTangential::default() });
            let back = undistort_normalized(&d, distort_normalized(&d, [x, y])).unwrap();
            prop_assert!((back[0] - x).abs() < 1e-12 && (back[1] - y).abs() < 1e-12);
        }

        #[test]
        fn tool_pose_puts_the_tip_and_shaft_exactly(
            tip in prop::array::uniform3(-200.0f64..200.0),
            axis in prop::array::uniform3(-1.0f64..1.0),
            shaft in prop::array::uniform3(-1.0f64..1.0),
            spin in -3.0f64..3.0,
        ) {
            let (Some(axis), Some(shaft)) =
                (Unit::try_new(Vector3::from(axis), 0.1), Unit::try_new(Vector3::from(shaft), 0.1))
            else {
                return Ok(());
            };
            let state = ToolState { tip_mm: Point3::new(10.0, -20.0, 450.0), axis, spin_rad: spin };
            let tip_b = Vector3::from(tip);
            let pose = tool_pose(&state, &tip_b, &shaft, &Vector3::z_axis(), &-Vector3::z_axis());
            prop_assert!((pose * Point3::from(tip_b) - state.tip_mm).norm() < 1e-9);
            prop_assert!((pose.rotation * shaft.into_inner() - axis.into_inner()).norm() < 1e-9);
        }
    }
}

#[test]
fn skipping_uniform_pixels_changes_no_byte() {
    // Boundary pixels are point-sampled here as in the reference, so that only the skipping of
    // uniform pixels is compared.
    let mut settings = clean_settings(2);
    settings.render.background_texture = false;
    settings.render.boundary_depth = 0;
    let fast = simulator(moving_scene(), settings.clone());
    settings.render.adaptive = false;
    let reference = simulator(moving_scene(), settings);
    assert_eq!(fast.frame(1).image, reference.frame(1).image);
    let mut settings = clean_settings(1);
    settings.render.background_texture = false;
    settings.render.boundary_depth = 0;
    let distorted = surgnav_core::camera::Distortion::RadialTangential(
        surgnav_core::camera::RadialTangential {
            k1: -0.2,
            k2: 0.05,
            ..Default::default()
        },
    );
    let k = surgnav_sim::camera::with_distortion(&small_camera(), distorted).unwrap();
    let fast = Simulator::new(two_marker_scene(), k, settings.clone()).unwrap();
    settings.render.adaptive = false;
    let reference = Simulator::new(two_marker_scene(), k, settings).unwrap();
    assert_eq!(fast.frame(0).image, reference.frame(0).image);
}

/// Pixels on the markers' boundaries take the mean over their area, as a camera's pixels do:
/// against 16 × 16 point samples per pixel, 2 × 2 samples with area integration at the
/// boundaries are within a grey level on average, point samples alone several times further.
#[test]
fn boundary_pixels_are_integrated_over_their_area() {
    let mut settings = clean_settings(1);
    settings.render.background_texture = false;
    settings.render.supersample = 2;
    let integrated = simulator(two_marker_scene(), settings.clone())
        .frame(0)
        .image;
    settings.render.boundary_depth = 0;
    let sampled = simulator(two_marker_scene(), settings.clone())
        .frame(0)
        .image;
    settings.render.supersample = 16;
    settings.render.adaptive = false;
    let reference = simulator(two_marker_scene(), settings).frame(0).image;
    let (w, h) = (reference.width as usize, reference.height as usize);
    let at = |image: &surgnav_sim::GrayImage, x: usize, y: usize| f64::from(image.data[y * w + x]);
    let (mut integrated_error, mut sampled_error, mut boundary) = (0.0, 0.0, 0usize);
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let r = at(&reference, x, y);
            let on_boundary = [(x - 1, y), (x + 1, y), (x, y - 1), (x, y + 1)]
                .iter()
                .any(|&(nx, ny)| (at(&reference, nx, ny) - r).abs() > 10.0);
            if on_boundary {
                boundary += 1;
                integrated_error += (at(&integrated, x, y) - r).abs();
                sampled_error += (at(&sampled, x, y) - r).abs();
            }
        }
    }
    let (integrated_error, sampled_error) = (
        integrated_error / boundary as f64,
        sampled_error / boundary as f64,
    );
    println!(
        "{boundary} boundary pixels: mean error {integrated_error:.2} grey levels integrated, \
         {sampled_error:.2} point-sampled"
    );
    assert!(boundary > 1000, "{boundary}");
    assert!(integrated_error <= 1.0, "{integrated_error:.2}");
    assert!(sampled_error > 3.0 * integrated_error, "{sampled_error:.2}");
}
