//! A frame's own intrinsics: a camera whose autofocus moves (the HoloLens 2 PV camera; hl2ss
//! reports fx, fy, cx, cy with every frame) images each frame through a slightly different
//! pinhole, and a pose solved with the announced one is off by the focal change along the
//! viewing ray (1 % of fx is 1 % of the distance: 5 mm at half a metre).
//!
//! Method: the device's report is trusted for the *change* it describes, from the intrinsics
//! it announced for the camera (the Hello) to this frame's; the change is applied to the
//! intrinsics in force for the camera (an accepted calibration, else the announced ones):
//! focal lengths scaled by the reported ratio, the principal point shifted by the reported
//! shift, the distortion of the intrinsics in force kept (a focus change moves the focal
//! length much more than the lens' distortion). Without a calibration the result is the
//! report itself.
//!
//! A focus change moves a focal length by a few per cent at most and the principal point by
//! a few pixels; a report beyond [`DriftBound`] is not a focus change (another resolution, a
//! unit mistake, a corrupted packet) and the frame is refused, with the value, the reference
//! and the bound.

use crate::camera::{Intrinsics, IntrinsicsError};

/// How far a frame's reported intrinsics may move from the announced ones.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriftBound {
    /// Largest relative change of fx or fy (0.05: 5 %).
    pub max_focal_change: f64,
    /// Largest shift of cx (cy) as a fraction of the image width (height).
    pub max_principal_point_shift: f64,
}

/// The HoloLens 2 PV camera's focus moves fx by under 1 % across its range; 5 % leaves room
/// for other autofocus cameras and still refuses a wrong resolution (a factor of 1.5 or 2)
/// or a focal length in other units. 3 % of the width is ~38 px at 1280 px, an order of
/// magnitude beyond a focus-induced principal-point shift.
pub const DEFAULT_DRIFT_BOUND: DriftBound = DriftBound {
    max_focal_change: 0.05,
    max_principal_point_shift: 0.03,
};

/// Why a frame's reported intrinsics were refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IntrinsicsDrift {
    #[error(
        "intrinsics_override is for {reported_width}x{reported_height} px, the camera was announced at {announced_width}x{announced_height} px"
    )]
    SizeChanged {
        reported_width: u32,
        reported_height: u32,
        announced_width: u32,
        announced_height: u32,
    },
    #[error(
        "intrinsics_override f{axis} {reported_px:.2} px is {change_pct:.1} % from the announced {announced_px:.2} px (a focus change moves it {bound_pct:.1} % at most): frame refused"
    )]
    FocalMoved {
        axis: char,
        reported_px: f64,
        announced_px: f64,
        change_pct: f64,
        bound_pct: f64,
    },
    #[error(
        "intrinsics_override c{axis} {reported_px:.2} px is {shift_px:.1} px from the announced {announced_px:.2} px (a focus change moves it {bound_px:.1} px at most): frame refused"
    )]
    PrincipalPointMoved {
        axis: char,
        reported_px: f64,
        announced_px: f64,
        shift_px: f64,
        bound_px: f64,
    },
    #[error("intrinsics_override applied to the accepted intrinsics: {0}")]
    Invalid(#[from] IntrinsicsError),
}

/// The intrinsics for a frame whose device `reported` its own, given those `announced` for
/// its camera and those `in_force` (an accepted calibration, or the announced ones). See the
/// module documentation.
pub fn frame_intrinsics(
    in_force: &Intrinsics,
    announced: &Intrinsics,
    reported: &Intrinsics,
    bound: &DriftBound,
) -> Result<Intrinsics, IntrinsicsDrift> {
    let size = |k: &Intrinsics| (k.width_px(), k.height_px());
    if size(reported) != size(announced) {
        return Err(IntrinsicsDrift::SizeChanged {
            reported_width: reported.width_px(),
            reported_height: reported.height_px(),
            announced_width: announced.width_px(),
            announced_height: announced.height_px(),
        });
    }
    let [fx_r, fy_r] = reported.focal_px();
    let [fx_a, fy_a] = announced.focal_px();
    for (axis, r, a) in [('x', fx_r, fx_a), ('y', fy_r, fy_a)] {
        let change = (r / a - 1.0).abs();
        if change > bound.max_focal_change {
            return Err(IntrinsicsDrift::FocalMoved {
                axis,
                reported_px: r,
                announced_px: a,
                change_pct: 100.0 * change,
                bound_pct: 100.0 * bound.max_focal_change,
            });
        }
    }
    let [cx_r, cy_r] = reported.principal_point_px();
    let [cx_a, cy_a] = announced.principal_point_px();
    let sizes = [
        f64::from(announced.width_px()),
        f64::from(announced.height_px()),
    ];
    for ((axis, r, a), size_px) in [('x', cx_r, cx_a), ('y', cy_r, cy_a)]
        .into_iter()
        .zip(sizes)
    {
        let bound_px = bound.max_principal_point_shift * size_px;
        if (r - a).abs() > bound_px {
            return Err(IntrinsicsDrift::PrincipalPointMoved {
                axis,
                reported_px: r,
                announced_px: a,
                shift_px: (r - a).abs(),
                bound_px,
            });
        }
    }
    if size(in_force) != size(announced) {
        // Intrinsics in force for another size do not describe this camera mode.
        return Ok(*reported);
    }
    let [fx_f, fy_f] = in_force.focal_px();
    let [cx_f, cy_f] = in_force.principal_point_px();
    Ok(Intrinsics::new(
        in_force.width_px(),
        in_force.height_px(),
        [fx_f * fx_r / fx_a, fy_f * fy_r / fy_a],
        [cx_f + (cx_r - cx_a), cy_f + (cy_r - cy_a)],
        in_force.distortion(),
    )?)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;
    use crate::camera::{Distortion, RadialTangential};

    fn k(f: [f64; 2], c: [f64; 2]) -> Intrinsics {
        Intrinsics::new(1280, 720, f, c, Distortion::None).unwrap()
    }

    const EPS: f64 = 1e-9;

    fn close(a: &Intrinsics, b: &Intrinsics) -> bool {
        a.focal_px()
            .iter()
            .chain(&a.principal_point_px())
            .zip(b.focal_px().iter().chain(&b.principal_point_px()))
            .all(|(x, y)| (x - y).abs() < EPS)
    }

    #[test]
    fn without_a_calibration_the_frame_gets_what_the_device_reported() {
        let announced = k([1000.0, 1000.0], [640.0, 360.0]);
        let reported = k([1008.0, 1007.5], [641.0, 359.0]);
        let got =
            frame_intrinsics(&announced, &announced, &reported, &DEFAULT_DRIFT_BOUND).unwrap();
        assert!(close(&got, &reported), "{got:?}");
    }

    #[test]
    fn the_reported_change_is_applied_to_the_accepted_calibration_with_its_distortion() {
        let announced = k([1000.0, 1000.0], [640.0, 360.0]);
        let distortion = Distortion::RadialTangential(
            RadialTangential::from_opencv(&[0.1, -0.05, 0.0, 0.0]).unwrap(),
        );
        let accepted =
            Intrinsics::new(1280, 720, [1010.0, 1012.0], [636.0, 362.0], distortion).unwrap();
        // Focus moved fx and fy by +1 %, the principal point by (+2, −1) px.
        let reported = k([1010.0, 1010.0], [642.0, 359.0]);
        let got = frame_intrinsics(&accepted, &announced, &reported, &DEFAULT_DRIFT_BOUND).unwrap();
        let expected =
            Intrinsics::new(1280, 720, [1020.1, 1022.12], [638.0, 361.0], distortion).unwrap();
        assert!(close(&got, &expected), "{got:?}");
        assert_eq!(got.distortion(), distortion);
    }

    #[test]
    fn a_report_beyond_the_bound_is_refused_naming_the_value_and_the_bound() {
        let announced = k([1000.0, 1000.0], [640.0, 360.0]);
        let check = |reported: Intrinsics, expected: &str| {
            let e = frame_intrinsics(&announced, &announced, &reported, &DEFAULT_DRIFT_BOUND)
                .unwrap_err()
                .to_string();
            assert!(e.contains(expected), "{e}");
        };
        // fx for a camera at twice the resolution.
        check(
            k([2000.0, 1000.0], [640.0, 360.0]),
            "fx 2000.00 px is 100.0 %",
        );
        check(
            k([1000.0, 1060.0], [640.0, 360.0]),
            "(a focus change moves it 5.0 % at most)",
        );
        check(
            k([1000.0, 1000.0], [700.0, 360.0]),
            "cx 700.00 px is 60.0 px",
        );
        check(
            k([1000.0, 1000.0], [640.0, 400.0]),
            "at most): frame refused",
        );
        let other_size =
            Intrinsics::new(760, 428, [600.0, 600.0], [380.0, 214.0], Distortion::None).unwrap();
        check(
            other_size,
            "760x428 px, the camera was announced at 1280x720",
        );
        // Just inside the bound is a focus change.
        assert!(
            frame_intrinsics(
                &announced,
                &announced,
                &k([1049.0, 951.0], [678.0, 339.0]),
                &DEFAULT_DRIFT_BOUND
            )
            .is_ok()
        );
    }
}
