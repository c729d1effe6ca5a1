//! Where a tool's tip frame sits on its body: shared by the pipeline (the tip it shows) and the
//! session (the tips it establishes).

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

/// The tip frame on a body: at `tip_in_body_mm`, +z along `shaft` when known.
pub fn body_from_tip(
    tip_in_body_mm: Vector3<f64>,
    shaft: Option<&nalgebra::Unit<Vector3<f64>>>,
) -> Isometry3<f64> {
    let rotation = match shaft {
        None => UnitQuaternion::identity(),
        // `None` only when antiparallel to +z: then a half turn about x.
        Some(s) => UnitQuaternion::rotation_between(&Vector3::z(), s).unwrap_or_else(|| {
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
        }),
    };
    Isometry3::from_parts(Translation3::from(tip_in_body_mm), rotation)
}
