//! Shared rigid-geometry helpers: finiteness checks, rotation angles, quaternion averaging and
//! the least-squares rigid fit. One implementation of each; the calibration and registration
//! modules build on these.
//!
//! - Quaternion averaging: Markley, Cheng, Crassidis & Oshman (2007), "Averaging Quaternions",
//!   J. Guidance, Control, and Dynamics 30(4). The average is the eigenvector of the largest
//!   eigenvalue of `M = Σ q_i q_iᵀ` (4×4), which is sign-invariant (q and −q are the same
//!   rotation) and minimises the sum of squared chordal (Frobenius) distances of the rotation
//!   matrices. It is not the component-wise mean of the quaternions.
//! - Rigid fit: Arun, Huang & Blostein (1987), "Least-squares fitting of two 3-D point sets",
//!   IEEE PAMI 9(5), with Umeyama's (1991) reflection correction (IEEE PAMI 13(4)): the sign of
//!   the singular vector of the smallest singular value is chosen so that `det R = +1`. No scale.
//!
//! Assumptions: all quantities are f64; lengths in mm where they are lengths.

use nalgebra::{
    Isometry3, Matrix3, Matrix4, Point3, Quaternion, Rotation3, Translation3, UnitQuaternion,
};

/// True when every component of the isometry is finite.
#[must_use]
pub fn isometry_is_finite(pose: &Isometry3<f64>) -> bool {
    pose.translation.vector.iter().all(|v| v.is_finite())
        && pose.rotation.coords.iter().all(|v| v.is_finite())
}

/// True when every coordinate of the point is finite.
#[must_use]
pub fn point_is_finite(point: &Point3<f64>) -> bool {
    point.coords.iter().all(|v| v.is_finite())
}

/// Angle in degrees of the relative rotation between two orientations (0..=180).
#[must_use]
pub fn rotation_angle_between_deg(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    a.angle_to(b).to_degrees()
}

/// Markley average of unit quaternions (eigenvector of the largest eigenvalue of `Σ q qᵀ`).
///
/// Returns `None` for an empty slice or non-finite input. The result's sign is chosen with a
/// non-negative scalar part so that it is deterministic.
#[must_use]
pub fn markley_average(rotations: &[UnitQuaternion<f64>]) -> Option<UnitQuaternion<f64>> {
    if rotations.is_empty() {
        return None;
    }
    let mut accumulator = Matrix4::<f64>::zeros();
    for rotation in rotations {
        let q = rotation.coords;
        if !q.iter().all(|v| v.is_finite()) {
            return None;
        }
        accumulator += q * q.transpose();
    }
    let eigen = accumulator.symmetric_eigen();
    let (best_index, _) = eigen.eigenvalues.iter().enumerate().fold(
        (0, f64::NEG_INFINITY),
        |best, (index, &value)| {
            if value > best.1 { (index, value) } else { best }
        },
    );
    let mut coords = eigen.eigenvectors.column(best_index).into_owned();
    // coords are (i, j, k, w); keep w >= 0 for a deterministic sign.
    if coords[3] < 0.0 {
        coords = -coords;
    }
    let norm = coords.norm();
    if !norm.is_finite() || norm < f64::EPSILON {
        return None;
    }
    Some(UnitQuaternion::from_quaternion(Quaternion::from(coords)))
}

/// Least-squares rigid transform `target_from_source` with `target ≈ R · source + t`
/// (Arun 1987 / Umeyama 1991, rotation forced proper: `det R = +1`, no scale).
///
/// Returns `None` when the slices differ in length, hold fewer than 3 points, or the SVD fails.
/// Degeneracy (collinear points) is not checked here; callers check the configuration first.
#[must_use]
pub fn fit_rigid(source: &[Point3<f64>], target: &[Point3<f64>]) -> Option<Isometry3<f64>> {
    if source.len() != target.len() || source.len() < 3 {
        return None;
    }
    let source_centroid = centroid(source)?;
    let target_centroid = centroid(target)?;
    let mut covariance = Matrix3::<f64>::zeros();
    for (s, t) in source.iter().zip(target) {
        covariance += (t - target_centroid) * (s - source_centroid).transpose();
    }
    let svd = covariance.svd(true, true);
    let u = svd.u?;
    let v_t = svd.v_t?;
    let mut correction = Matrix3::<f64>::identity();
    if (u * v_t).determinant() < 0.0 {
        // Flip the singular direction with the smallest singular value (Umeyama eq. 39–43).
        let smallest = svd
            .singular_values
            .iter()
            .enumerate()
            .fold((0, f64::INFINITY), |best, (index, &value)| {
                if value < best.1 { (index, value) } else { best }
            })
            .0;
        correction[(smallest, smallest)] = -1.0;
    }
    // U·D·Vᵀ is orthonormal with det +1 by construction; convert directly. (The iterative
    // `UnitQuaternion::from_matrix` never terminates on an improper matrix, so it is avoided.)
    let rotation_matrix = Rotation3::from_matrix_unchecked(u * correction * v_t);
    let rotation = UnitQuaternion::from_quaternion(
        *UnitQuaternion::from_rotation_matrix(&rotation_matrix).quaternion(),
    );
    let translation = target_centroid.coords - rotation * source_centroid.coords;
    Some(Isometry3::from_parts(
        Translation3::from(translation),
        rotation,
    ))
}

/// Arithmetic mean of points; `None` when empty.
#[must_use]
pub fn centroid(points: &[Point3<f64>]) -> Option<Point3<f64>> {
    if points.is_empty() {
        return None;
    }
    let sum = points
        .iter()
        .fold(nalgebra::Vector3::zeros(), |acc, p| acc + p.coords);
    let count = points.len() as f64;
    Some(Point3::from(sum / count))
}

/// Principal axes of a point cloud: the RMS extents of the centred points along their principal
/// axes (descending; these are the singular values of the centred point matrix divided by √n)
/// and the axes themselves as the columns of the matrix, in the same order.
#[must_use]
pub(crate) fn principal_axes(points: &[Point3<f64>]) -> Option<([f64; 3], Matrix3<f64>)> {
    let mean = centroid(points)?;
    let mut scatter = Matrix3::<f64>::zeros();
    for p in points {
        let d = p - mean;
        scatter += d * d.transpose();
    }
    let count = points.len() as f64;
    scatter /= count;
    let eigen = scatter.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eigen.eigenvalues[b].total_cmp(&eigen.eigenvalues[a]));
    let mut axes = Matrix3::<f64>::zeros();
    let mut extents = [0.0; 3];
    for (slot, &index) in order.iter().enumerate() {
        axes.set_column(slot, &eigen.eigenvectors.column(index));
        extents[slot] = eigen.eigenvalues[index].max(0.0).sqrt();
    }
    Some((extents, axes))
}

/// Largest |RᵀR − I| entry accepted as a rotation. Headsets and trackers
/// compute poses in f32 (≈ 1e-7 relative error, accumulated over a few
/// products) and files print a limited number of digits; anything past this
/// is a wrong matrix, not rounding. Accepted matrices are projected onto the
/// nearest rotation.
pub const ORTHONORMALITY_TOLERANCE: f64 = 1e-5;

/// Why 16 numbers are not a rigid transform.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RigidMatrixError {
    #[error("expected 16 values, got {actual}")]
    WrongLength { actual: usize },
    #[error("value [{index}] is not finite")]
    NotFinite { index: usize },
    #[error("rotation not orthonormal (largest |RᵀR − I| entry {deviation:.3e})")]
    NotOrthonormal { deviation: f64 },
    #[error("rotation is a reflection (determinant {determinant:.3})")]
    Reflection { determinant: f64 },
    #[error("last row must be 0 0 0 1, got {row:?}")]
    NotRigid { row: [f64; 4] },
}

/// A rigid transform from a row-major 4x4 homogeneous matrix (translation
/// in the matrix's unit), checked: 16 finite values, last row 0 0 0 1, a
/// proper rotation within [`ORTHONORMALITY_TOLERANCE`].
pub fn rigid_from_row_major(m: &[f64]) -> Result<Isometry3<f64>, RigidMatrixError> {
    if m.len() != 16 {
        return Err(RigidMatrixError::WrongLength { actual: m.len() });
    }
    if let Some(index) = m.iter().position(|v| !v.is_finite()) {
        return Err(RigidMatrixError::NotFinite { index });
    }
    let row = [m[12], m[13], m[14], m[15]];
    if row != [0.0, 0.0, 0.0, 1.0] {
        return Err(RigidMatrixError::NotRigid { row });
    }
    let r = Matrix3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]);
    let deviation = (r.transpose() * r - Matrix3::identity()).amax();
    if deviation > ORTHONORMALITY_TOLERANCE {
        return Err(RigidMatrixError::NotOrthonormal { deviation });
    }
    let determinant = r.determinant();
    if determinant < 0.0 {
        return Err(RigidMatrixError::Reflection { determinant });
    }
    // Near-orthonormal and proper: the quaternion of the nearest rotation.
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Ok(Isometry3::from_parts(
        Translation3::new(m[3], m[7], m[11]),
        rotation,
    ))
}

/// The row-major 4x4 homogeneous matrix of a rigid transform.
#[must_use]
pub fn rigid_to_row_major(pose: &Isometry3<f64>) -> [f64; 16] {
    let m = pose.to_homogeneous();
    std::array::from_fn(|i| m[(i / 4, i % 4)])
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn markley_average_of_identical_rotations_is_that_rotation() {
        let r = UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1);
        let average = markley_average(&[r, r, r]).unwrap();
        assert!(average.angle_to(&r) < 1e-12);
    }

    #[test]
    fn markley_average_ignores_quaternion_sign() {
        let r = UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1);
        let negated = UnitQuaternion::new_unchecked(-r.into_inner());
        let average = markley_average(&[r, negated]).unwrap();
        assert!(average.angle_to(&r) < 1e-12);
    }

    #[test]
    fn markley_average_of_nothing_is_none() {
        assert!(markley_average(&[]).is_none());
    }

    #[test]
    fn fit_rigid_recovers_a_known_transform() {
        let source = [
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(100.0, 0.0, 0.0),
            Point3::new(0.0, 50.0, 0.0),
            Point3::new(0.0, 0.0, 30.0),
        ];
        let truth = Isometry3::new(Vector3::new(10.0, -5.0, 2.0), Vector3::new(0.1, 0.7, -0.3));
        let target: Vec<_> = source.iter().map(|p| truth * p).collect();
        let fit = fit_rigid(&source, &target).unwrap();
        assert!((fit.to_homogeneous() - truth.to_homogeneous()).norm() < 1e-9);
    }

    #[test]
    fn principal_axes_of_a_line_have_two_zero_extents() {
        let points: Vec<_> = (0..5)
            .map(|i| Point3::new(f64::from(i), 0.0, 0.0))
            .collect();
        let (extents, _) = principal_axes(&points).unwrap();
        assert!(extents[0] > 1.0 && extents[1] < 1e-12 && extents[2] < 1e-12);
    }
}
