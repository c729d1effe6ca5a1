#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

//! A real case from the head phantom: while the pointer touches the right tragus, its plate
//! covers one corner of the 80 mm head reference. OpenCV's detector then returns the outline of
//! the marker merged with the plate's edge, 9–20 px off at every corner, and a single-marker
//! pose still fits it to 2 px: the reference moves 47 mm / 12°, and every capture against it is
//! refused as "pointer moved". The tracker leaves out a marker whose edges it cannot fit.

use surgnav_eval::measure::Tracking;
use surgnav_eval::params::EvalParams;
use surgnav_eval::registration::{self, TrialInput};
use surgnav_eval::scenes::{self, Headset};
use surgnav_vision::{GrayImageView, Tracker, TrackerOptions};

/// The raw seed (as `registration::session` takes it) and the capture window in which the
/// pointer's plate hides the reference's corner.
const SEED: u64 = 7;
const WINDOW: &str = "tragus_right";

/// Worst error of the head reference's reported pose (camera frame) over the window's frames,
/// mm, and how many frames left the marker out as unfitted.
fn worst_reference_error_mm(options: TrackerOptions) -> (f64, usize, usize) {
    let params = EvalParams::defaults();
    let app = registration::head_app().unwrap();
    let input = TrialInput {
        app: app.clone(),
        pointer: registration::POINTER.into(),
        reference: registration::REFERENCE.into(),
        headset: Headset::Hl2,
        pivot_tip_error: [None; 3],
        trackings: vec![Tracking::Ours],
        surface_points: Vec::new(),
    };
    let scene = registration::landmark_scene(&input, &params, SEED).unwrap();
    let (_, frames) = scene.windows.iter().find(|(l, _)| l == WINDOW).unwrap();
    let mut tracker = Tracker::new(&scenes::tracker_app(&app), options).unwrap();
    let (mut worst, mut reported, mut unfitted) = (0.0f64, 0, 0);
    for &index in frames {
        let frame = scene.sim.frame(index);
        let image = &frame.image;
        let view = GrayImageView::new(image.width, image.height, image.width as usize, &image.data)
            .unwrap();
        let result = tracker
            .process(
                &view,
                &frame.reported_intrinsics,
                frame.capture_time_ns,
                Some(&frame.reported_hmd_from_camera),
            )
            .unwrap();
        unfitted += usize::from(
            result
                .unrefined_markers
                .iter()
                .any(|m| m == "head_reference"),
        );
        let truth = frame
            .truth
            .bodies
            .iter()
            .find(|b| b.name == registration::REFERENCE)
            .unwrap();
        if let Some(b) = result
            .bodies
            .iter()
            .find(|b| b.body == registration::REFERENCE)
        {
            let camera_from_true = frame.true_hmd_from_camera.inverse() * truth.hmd_from_body;
            let error = (b.camera_from_body.inverse() * camera_from_true)
                .translation
                .vector
                .norm();
            worst = worst.max(error);
            reported += 1;
        }
    }
    (worst, reported, unfitted)
}

#[test]
fn a_reference_marker_half_hidden_by_the_pointer_plate_is_left_out_not_posed_from_its_merged_outline()
 {
    // The case is still in the scene: with unfitted markers kept and poses accepted up to
    // 3 px reprojection RMS, the jump comes back.
    let (kept_worst, _, _) = worst_reference_error_mm(TrackerOptions {
        drop_unrefined_markers: false,
        max_reprojection_rms_px: 3.0,
        ..TrackerOptions::default()
    });
    assert!(
        kept_worst > 10.0,
        "the scene no longer hides the reference's corner (worst {kept_worst:.1} mm): this test lost its case"
    );

    let (worst, reported, unfitted) = worst_reference_error_mm(TrackerOptions::default());
    assert!(unfitted > 0, "the merged outline was not recognised");
    assert!(
        reported > 0,
        "the reference was never reported in the window"
    );
    assert!(
        worst < 3.0,
        "head reference reported {worst:.1} mm off while half hidden"
    );
}
