//! Rotation helpers: projection onto SO(3), weighted Kabsch/Arun rotation
//! between paired directions, and chordal L2 rotation averaging.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use super::GeometryError;

/// Iteration cap for the 3x3 SVDs; they converge in a handful of sweeps, the
/// cap only guards against looping forever on pathological input.
const SVD_MAX_ITERATIONS: usize = 200;

/// Singular values below this fraction of the largest count as zero when
/// deciding whether a cross-covariance determines a rotation.
const RANK_TOLERANCE: f64 = 1e-10;

/// `(U, singular values, V^T)` of a 3x3 matrix.
pub(crate) type Svd3 = (Matrix3<f64>, Vector3<f64>, Matrix3<f64>);

/// SVD of a 3x3 matrix with ordered singular values, or an error instead of a
/// hang or panic on non-finite input.
pub(crate) fn svd3(matrix: &Matrix3<f64>, what: &'static str) -> Result<Svd3, GeometryError> {
    if matrix.iter().any(|value| !value.is_finite()) {
        return Err(GeometryError::Degenerate {
            what,
            why: "non-finite values",
        });
    }
    let svd = matrix
        .try_svd(true, true, f64::EPSILON, SVD_MAX_ITERATIONS)
        .ok_or(GeometryError::SvdFailed { what })?;
    match (svd.u, svd.v_t) {
        (Some(u), Some(v_t)) => Ok((u, svd.singular_values, v_t)),
        _ => Err(GeometryError::SvdFailed { what }),
    }
}

/// The rotation R maximising tr(R^T M), i.e. the closest rotation to M in the
/// Frobenius norm. Needs rank(M) >= 2; with rank 2 the result is still unique
/// because the determinant fixes the third axis.
pub fn project_to_so3(
    matrix: &Matrix3<f64>,
    what: &'static str,
) -> Result<Rotation3<f64>, GeometryError> {
    let (u, singular_values, v_t) = svd3(matrix, what)?;
    let largest = singular_values[0];
    if !positive_finite(largest) {
        return Err(GeometryError::Degenerate {
            what,
            why: "zero matrix",
        });
    }
    if singular_values[1] <= RANK_TOLERANCE * largest {
        return Err(GeometryError::Degenerate {
            what,
            why: "rank below 2 (rotation not determined)",
        });
    }
    // Flip the axis of the smallest singular value when U V^T is a reflection.
    let reflection_fix = (u * v_t).determinant().signum();
    let correction = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, reflection_fix));
    Ok(Rotation3::from_matrix_unchecked(u * correction * v_t))
}

/// Weighted least-squares rotation R with `dst_i ≈ R src_i` for paired unit
/// directions (Arun et al. 1987 / Kabsch, without centring: directions have no
/// translation). Pairs with non-finite values or non-positive weights are
/// skipped. Needs two non-parallel usable pairs.
pub fn rotation_between_directions(
    src: &[Vector3<f64>],
    dst: &[Vector3<f64>],
    weights: Option<&[f64]>,
) -> Result<UnitQuaternion<f64>, GeometryError> {
    const WHAT: &str = "rotation between directions";
    if src.len() != dst.len() {
        return Err(GeometryError::LengthMismatch {
            what: WHAT,
            expected: src.len(),
            got: dst.len(),
        });
    }
    check_weights(weights, src.len(), WHAT)?;
    let mut cross_covariance = Matrix3::zeros();
    let mut used = 0usize;
    for (index, (from, to)) in src.iter().zip(dst).enumerate() {
        let weight = weight_at(weights, index);
        if weight <= 0.0 || !all_finite(from) || !all_finite(to) {
            continue;
        }
        cross_covariance += weight * to * from.transpose();
        used += 1;
    }
    if used < 2 {
        return Err(GeometryError::TooFew {
            what: WHAT,
            needed: 2,
            got: used,
        });
    }
    let rotation = project_to_so3(&cross_covariance, WHAT)?;
    Ok(UnitQuaternion::from_rotation_matrix(&rotation))
}

/// Chordal L2 mean of rotations: the rotation closest (Frobenius) to the
/// weighted sum of rotation matrices (Hartley et al., "Rotation averaging").
/// For estimates scattered symmetrically around a centre it returns the centre.
/// Errors when there are no usable estimates or they cancel out (e.g. two
/// rotations 180 degrees apart).
pub fn chordal_mean(
    rotations: &[UnitQuaternion<f64>],
    weights: Option<&[f64]>,
) -> Result<UnitQuaternion<f64>, GeometryError> {
    const WHAT: &str = "chordal rotation mean";
    check_weights(weights, rotations.len(), WHAT)?;
    let mut sum = Matrix3::zeros();
    let mut used = 0usize;
    for (index, rotation) in rotations.iter().enumerate() {
        let weight = weight_at(weights, index);
        let matrix = rotation.to_rotation_matrix().into_inner();
        if weight <= 0.0 || matrix.iter().any(|value| !value.is_finite()) {
            continue;
        }
        sum += weight * matrix;
        used += 1;
    }
    if used == 0 {
        return Err(GeometryError::TooFew {
            what: WHAT,
            needed: 1,
            got: 0,
        });
    }
    let rotation = project_to_so3(&sum, WHAT)?;
    Ok(UnitQuaternion::from_rotation_matrix(&rotation))
}

/// Weight of element `index`; invalid weights (negative, NaN) count as zero so
/// one bad confidence value cannot poison an estimate.
pub(crate) fn weight_at(weights: Option<&[f64]>, index: usize) -> f64 {
    match weights {
        None => 1.0,
        Some(values) => match values.get(index) {
            Some(value) if value.is_finite() && *value > 0.0 => *value,
            _ => 0.0,
        },
    }
}

/// Weights, when given, must have one value per element.
pub(crate) fn check_weights(
    weights: Option<&[f64]>,
    expected: usize,
    what: &'static str,
) -> Result<(), GeometryError> {
    match weights {
        Some(values) if values.len() != expected => Err(GeometryError::LengthMismatch {
            what,
            expected,
            got: values.len(),
        }),
        _ => Ok(()),
    }
}

/// True for finite values above zero (false for NaN).
pub(crate) fn positive_finite(value: f64) -> bool {
    value.is_finite() && value > 0.0
}

pub(crate) fn all_finite(vector: &Vector3<f64>) -> bool {
    vector.iter().all(|value| value.is_finite())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn angle_deg(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
        a.angle_to(b).to_degrees()
    }

    #[test]
    fn kabsch_recovers_known_rotation() {
        let truth = UnitQuaternion::from_euler_angles(0.3, -1.1, 2.0);
        let src: Vec<Vector3<f64>> = (0..20)
            .map(|i| {
                let t = i as f64;
                Vector3::new(t.sin(), (1.7 * t).cos(), 0.3 * t - 2.0).normalize()
            })
            .collect();
        let dst: Vec<Vector3<f64>> = src.iter().map(|v| truth * v).collect();
        let estimate = rotation_between_directions(&src, &dst, None).unwrap();
        assert!(angle_deg(&estimate, &truth) < 1e-9);
    }

    #[test]
    fn kabsch_with_two_directions_is_unique() {
        // Rank 2 cross-covariance: the determinant fixes the third axis.
        let truth = UnitQuaternion::from_euler_angles(-0.4, 0.2, 0.9);
        let src = vec![Vector3::x(), Vector3::y()];
        let dst: Vec<Vector3<f64>> = src.iter().map(|v| truth * v).collect();
        let estimate = rotation_between_directions(&src, &dst, None).unwrap();
        assert!(angle_deg(&estimate, &truth) < 1e-9);
    }

    #[test]
    fn kabsch_rejects_parallel_and_zero_weight_input() {
        let src = vec![Vector3::z(); 5];
        let dst = vec![Vector3::x(); 5];
        assert!(matches!(
            rotation_between_directions(&src, &dst, None),
            Err(GeometryError::Degenerate { .. })
        ));
        let src = vec![Vector3::x(), Vector3::y(), Vector3::z()];
        assert!(matches!(
            rotation_between_directions(&src, &src, Some(&[0.0, 0.0, 0.0])),
            Err(GeometryError::TooFew { .. })
        ));
        assert!(matches!(
            rotation_between_directions(&src, &src[..2], None),
            Err(GeometryError::LengthMismatch { .. })
        ));
        let nan = vec![Vector3::new(f64::NAN, 0.0, 1.0); 3];
        assert!(rotation_between_directions(&nan, &nan, None).is_err());
    }

    #[test]
    fn chordal_mean_of_symmetric_perturbations_is_centre() {
        let centre = UnitQuaternion::from_euler_angles(0.7, -0.2, 1.4);
        let mut rotations = Vec::new();
        for axis in [
            Vector3::x(),
            Vector3::y(),
            Vector3::z(),
            Vector3::new(1.0, 1.0, 0.0),
        ] {
            for angle in [0.1, 0.35] {
                let axis = nalgebra::Unit::new_normalize(axis);
                // Perturb on the right and its mirror image: symmetric about the centre.
                rotations.push(centre * UnitQuaternion::from_axis_angle(&axis, angle));
                rotations.push(centre * UnitQuaternion::from_axis_angle(&axis, -angle));
            }
        }
        let mean = chordal_mean(&rotations, None).unwrap();
        assert!(angle_deg(&mean, &centre) < 1e-9);
        // Left perturbations too (the chordal mean is bi-invariant).
        let left: Vec<_> = rotations
            .iter()
            .map(|r| centre * (centre.inverse() * r) * centre.inverse())
            .map(|perturbation| perturbation * centre)
            .collect();
        let mean = chordal_mean(&left, None).unwrap();
        assert!(angle_deg(&mean, &centre) < 1e-9);
        // An unbalanced set is pulled off the centre, so the check above is not vacuous.
        let unbalanced = chordal_mean(&rotations[1..], None).unwrap();
        assert!(angle_deg(&unbalanced, &centre) > 1e-3);
    }

    #[test]
    fn chordal_mean_respects_weights() {
        let a = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.0);
        let b = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.5);
        let only_b = chordal_mean(&[a, b], Some(&[0.0, 2.0])).unwrap();
        assert!(angle_deg(&only_b, &b) < 1e-9);
        // Equal weights: halfway (by symmetry about the midpoint).
        let half = chordal_mean(&[a, b], Some(&[1.0, 1.0])).unwrap();
        let midpoint = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.25);
        assert!(angle_deg(&half, &midpoint) < 1e-9);
        // Unequal weights pull towards the heavier estimate.
        let towards_b = chordal_mean(&[a, b], Some(&[1.0, 3.0])).unwrap();
        assert!(angle_deg(&towards_b, &b) < angle_deg(&towards_b, &a));
    }

    #[test]
    fn chordal_mean_degenerate_inputs() {
        assert!(chordal_mean(&[], None).is_err());
        let a = UnitQuaternion::identity();
        // Two rotations 180 degrees apart about z cancel in the x-y block.
        let b = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI);
        assert!(matches!(
            chordal_mean(&[a, b], None),
            Err(GeometryError::Degenerate { .. })
        ));
        assert!(chordal_mean(&[a, b], Some(&[1.0])).is_err());
    }
}
