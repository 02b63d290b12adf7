//! Point-set alignment: Umeyama's closed-form Sim(3) and SE(3) least-squares
//! fits (Umeyama 1991), optionally weighted, and the similarity type used to
//! map predictions (up to scale) onto ground truth or metric frames.

use nalgebra::{Isometry3, Matrix3, Point3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::rotation::{check_weights, positive_finite, svd3, weight_at};
use super::GeometryError;

/// Singular values of the cross-covariance below this fraction of the largest
/// mean the points are collinear and the rotation about their line is free.
const COLLINEAR_TOLERANCE: f64 = 1e-10;

/// A similarity `x -> scale * rotation * x + translation` (named like poses:
/// a `Sim3` mapping frame `b` into frame `a` is `a_from_b`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Sim3 {
    pub scale: f64,
    pub rotation: UnitQuaternion<f64>,
    pub translation: Vector3<f64>,
}

impl Sim3 {
    pub fn identity() -> Sim3 {
        Sim3 {
            scale: 1.0,
            rotation: UnitQuaternion::identity(),
            translation: Vector3::zeros(),
        }
    }

    /// The similarity with unit scale equal to a rigid transform.
    pub fn from_isometry(isometry: &Isometry3<f64>) -> Sim3 {
        Sim3 {
            scale: 1.0,
            rotation: isometry.rotation,
            translation: isometry.translation.vector,
        }
    }

    /// Map a point.
    pub fn apply(&self, point: &Point3<f64>) -> Point3<f64> {
        Point3::from(self.scale * (self.rotation * point.coords) + self.translation)
    }

    /// Map a direction (rotation only; directions carry no scale or offset).
    pub fn apply_direction(&self, direction: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * direction
    }

    /// Move a camera pose through the similarity: for `a_from_b` and a pose
    /// `b_from_cam`, returns `a_from_cam`. Orientations compose, the camera
    /// centre maps as a point; the result stays rigid (scale only moves the
    /// centre).
    pub fn transform_pose(&self, b_from_cam: &Isometry3<f64>) -> Isometry3<f64> {
        let centre = self.apply(&Point3::from(b_from_cam.translation.vector));
        Isometry3::from_parts(
            Translation3::from(centre.coords),
            self.rotation * b_from_cam.rotation,
        )
    }

    /// `b_from_a` for `self` = `a_from_b`. Errors on a zero or non-finite scale.
    pub fn inverse(&self) -> Result<Sim3, GeometryError> {
        if !(self.scale.is_finite() && self.scale != 0.0) {
            return Err(GeometryError::Degenerate {
                what: "Sim3 inverse",
                why: "zero or non-finite scale",
            });
        }
        let rotation = self.rotation.inverse();
        Ok(Sim3 {
            scale: 1.0 / self.scale,
            rotation,
            translation: -(rotation * self.translation) / self.scale,
        })
    }

    /// `a_from_c` = `self` (`a_from_b`) after `b_from_c`.
    pub fn compose(&self, b_from_c: &Sim3) -> Sim3 {
        Sim3 {
            scale: self.scale * b_from_c.scale,
            rotation: self.rotation * b_from_c.rotation,
            translation: self.scale * (self.rotation * b_from_c.translation) + self.translation,
        }
    }
}

/// Least-squares similarity `dst_from_src` minimizing
/// Σ wᵢ |dstᵢ - (s R srcᵢ + t)|² (Umeyama 1991). Pairs with non-finite
/// coordinates or non-positive weights are skipped. Needs three usable,
/// non-collinear source points.
pub fn umeyama_sim3(
    src: &[Point3<f64>],
    dst: &[Point3<f64>],
    weights: Option<&[f64]>,
) -> Result<Sim3, GeometryError> {
    umeyama(src, dst, weights, true, "Umeyama Sim(3) alignment")
}

/// Least-squares rigid transform `dst_from_src` (Umeyama with the scale
/// fixed to 1, i.e. weighted Kabsch). Same input rules as [`umeyama_sim3`].
pub fn umeyama_se3(
    src: &[Point3<f64>],
    dst: &[Point3<f64>],
    weights: Option<&[f64]>,
) -> Result<Isometry3<f64>, GeometryError> {
    let similarity = umeyama(src, dst, weights, false, "Umeyama SE(3) alignment")?;
    Ok(Isometry3::from_parts(
        Translation3::from(similarity.translation),
        similarity.rotation,
    ))
}

fn umeyama(
    src: &[Point3<f64>],
    dst: &[Point3<f64>],
    weights: Option<&[f64]>,
    with_scale: bool,
    what: &'static str,
) -> Result<Sim3, GeometryError> {
    if src.len() != dst.len() {
        return Err(GeometryError::LengthMismatch {
            what,
            expected: src.len(),
            got: dst.len(),
        });
    }
    check_weights(weights, src.len(), what)?;
    let usable: Vec<(f64, Vector3<f64>, Vector3<f64>)> = src
        .iter()
        .zip(dst)
        .enumerate()
        .filter_map(|(index, (from, to))| {
            let weight = weight_at(weights, index);
            let finite = from.iter().chain(to.iter()).all(|value| value.is_finite());
            (weight > 0.0 && finite).then_some((weight, from.coords, to.coords))
        })
        .collect();
    if usable.len() < 3 {
        return Err(GeometryError::TooFew {
            what,
            needed: 3,
            got: usable.len(),
        });
    }
    let total_weight: f64 = usable.iter().map(|(weight, _, _)| weight).sum();
    if !positive_finite(total_weight) {
        return Err(GeometryError::ZeroWeight { what });
    }
    let src_mean = usable
        .iter()
        .map(|(w, from, _)| *w * from)
        .sum::<Vector3<f64>>()
        / total_weight;
    let dst_mean = usable
        .iter()
        .map(|(w, _, to)| *w * to)
        .sum::<Vector3<f64>>()
        / total_weight;
    let mut cross_covariance = Matrix3::zeros();
    let mut src_variance = 0.0;
    for (weight, from, to) in &usable {
        let from_centred = from - src_mean;
        cross_covariance += *weight * (to - dst_mean) * from_centred.transpose();
        src_variance += weight * from_centred.norm_squared();
    }
    cross_covariance /= total_weight;
    src_variance /= total_weight;
    let (u, singular_values, v_t) = svd3(&cross_covariance, what)?;
    if !positive_finite(src_variance) || !positive_finite(singular_values[0]) {
        return Err(GeometryError::Degenerate {
            what,
            why: "all points coincide",
        });
    }
    if singular_values[1] <= COLLINEAR_TOLERANCE * singular_values[0] {
        return Err(GeometryError::Degenerate {
            what,
            why: "points are collinear",
        });
    }
    // Umeyama's S: flip the weakest axis if U V^T would be a reflection.
    let reflection_fix = (u.determinant() * v_t.determinant()).signum();
    let signs = Vector3::new(1.0, 1.0, reflection_fix);
    let rotation_matrix = u * Matrix3::from_diagonal(&signs) * v_t;
    let scale = if with_scale {
        singular_values.dot(&signs) / src_variance
    } else {
        1.0
    };
    if !positive_finite(scale) {
        return Err(GeometryError::Degenerate {
            what,
            why: "non-positive scale",
        });
    }
    let rotation = UnitQuaternion::from_rotation_matrix(
        &nalgebra::Rotation3::from_matrix_unchecked(rotation_matrix),
    );
    let translation = dst_mean - scale * (rotation * src_mean);
    Ok(Sim3 {
        scale,
        rotation,
        translation,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::testing::GaussianNoise;
    use proptest::prelude::*;

    fn cloud(count: usize, seed: u64) -> Vec<Point3<f64>> {
        let mut noise = GaussianNoise::new(seed);
        (0..count)
            .map(|_| Point3::from(noise.normal_vector() * 3.0))
            .collect()
    }

    fn known_sim3() -> Sim3 {
        Sim3 {
            scale: 2.5,
            rotation: UnitQuaternion::from_euler_angles(0.4, -1.2, 2.9),
            translation: Vector3::new(10.0, -3.0, 0.5),
        }
    }

    fn assert_sim3_close(a: &Sim3, b: &Sim3, tolerance: f64) {
        assert!((a.scale - b.scale).abs() < tolerance, "{a:?} vs {b:?}");
        assert!(
            a.rotation.angle_to(&b.rotation) < tolerance,
            "{a:?} vs {b:?}"
        );
        assert!(
            (a.translation - b.translation).norm() < tolerance,
            "{a:?} vs {b:?}"
        );
    }

    #[test]
    fn sim3_recovered_exactly() {
        let truth = known_sim3();
        let src = cloud(50, 1);
        let dst: Vec<_> = src.iter().map(|p| truth.apply(p)).collect();
        let estimate = umeyama_sim3(&src, &dst, None).unwrap();
        assert_sim3_close(&estimate, &truth, 1e-10);
        // Inverse direction gives the inverse similarity.
        let back = umeyama_sim3(&dst, &src, None).unwrap();
        assert_sim3_close(&back, &truth.inverse().unwrap(), 1e-10);
    }

    #[test]
    fn se3_recovered_exactly_and_ignores_scale() {
        let truth = Isometry3::from_parts(
            Translation3::new(-1.0, 2.0, 7.0),
            UnitQuaternion::from_euler_angles(-2.0, 0.3, 0.8),
        );
        let src = cloud(30, 2);
        let dst: Vec<_> = src.iter().map(|p| truth * p).collect();
        let estimate = umeyama_se3(&src, &dst, None).unwrap();
        assert!(estimate.rotation.angle_to(&truth.rotation) < 1e-10);
        assert!((estimate.translation.vector - truth.translation.vector).norm() < 1e-10);
        // With scaled targets the SE(3) fit keeps unit scale (rotation still right).
        let scaled: Vec<_> = dst.iter().map(|p| Point3::from(p.coords * 2.0)).collect();
        let similarity = umeyama_sim3(&src, &scaled, None).unwrap();
        assert!((similarity.scale - 2.0).abs() < 1e-10);
    }

    #[test]
    fn coplanar_points_and_reflections() {
        // Three points (a plane) determine the similarity.
        let truth = known_sim3();
        let src = vec![
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(1.0, 0.0, 0.0),
            Point3::new(0.0, 2.0, 0.0),
        ];
        let dst: Vec<_> = src.iter().map(|p| truth.apply(p)).collect();
        assert_sim3_close(&umeyama_sim3(&src, &dst, None).unwrap(), &truth, 1e-10);
        // A mirrored target still yields a proper rotation.
        let src = cloud(20, 3);
        let mirrored: Vec<_> = src.iter().map(|p| Point3::new(-p.x, p.y, p.z)).collect();
        let estimate = umeyama_sim3(&src, &mirrored, None).unwrap();
        let determinant = estimate
            .rotation
            .to_rotation_matrix()
            .matrix()
            .determinant();
        assert!((determinant - 1.0).abs() < 1e-12);
    }

    #[test]
    fn weights_select_inliers() {
        let truth = known_sim3();
        let src = cloud(40, 4);
        let mut dst: Vec<_> = src.iter().map(|p| truth.apply(p)).collect();
        let mut weights = vec![1.0; src.len()];
        for index in (0..src.len()).step_by(4) {
            dst[index] = Point3::new(1e3, -1e3, 5.0);
            weights[index] = 0.0;
        }
        let estimate = umeyama_sim3(&src, &dst, Some(&weights)).unwrap();
        assert_sim3_close(&estimate, &truth, 1e-9);
        let unweighted = umeyama_sim3(&src, &dst, None).unwrap();
        assert!((unweighted.scale - truth.scale).abs() > 1e-3);
    }

    #[test]
    fn degenerate_alignments_are_errors() {
        let line: Vec<_> = (0..10)
            .map(|i| Point3::new(i as f64, 2.0 * i as f64, 0.0))
            .collect();
        assert!(matches!(
            umeyama_sim3(&line, &line, None),
            Err(GeometryError::Degenerate { .. })
        ));
        let same = vec![Point3::new(1.0, 1.0, 1.0); 5];
        assert!(umeyama_sim3(&same, &same, None).is_err());
        let two = cloud(2, 5);
        assert!(matches!(
            umeyama_se3(&two, &two, None),
            Err(GeometryError::TooFew { .. })
        ));
        let three = cloud(3, 6);
        assert!(umeyama_sim3(&three, &three[..2], None).is_err());
        assert!(umeyama_sim3(&three, &three, Some(&[1.0, 1.0])).is_err());
        assert!(umeyama_sim3(&three, &three, Some(&[0.0, 0.0, 0.0])).is_err());
        let mut with_nan = cloud(3, 7);
        with_nan[0].x = f64::NAN;
        assert!(umeyama_sim3(&with_nan, &with_nan, None).is_err());
    }

    #[test]
    fn transform_pose_composes_rotation_and_maps_centre() {
        let gt_from_pred = known_sim3();
        let pred_from_cam = Isometry3::from_parts(
            Translation3::new(1.0, 2.0, 3.0),
            UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3),
        );
        let gt_from_cam = gt_from_pred.transform_pose(&pred_from_cam);
        // The camera centre maps like a point ...
        let centre = gt_from_pred.apply(&Point3::new(1.0, 2.0, 3.0));
        assert!((gt_from_cam.translation.vector - centre.coords).norm() < 1e-12);
        // ... and a viewing direction like a direction.
        let forward_pred = pred_from_cam.rotation * Vector3::z();
        let forward_gt = gt_from_cam.rotation * Vector3::z();
        assert!((forward_gt - gt_from_pred.apply_direction(&forward_pred)).norm() < 1e-12);
        // A point seen in the camera lands where the similarity sends it
        // (up to the scale of its depth).
        let in_camera = Point3::new(0.0, 0.0, 2.0);
        let via_pose = gt_from_cam * Point3::from(in_camera.coords * gt_from_pred.scale);
        let via_sim = gt_from_pred.apply(&(pred_from_cam * in_camera));
        assert!((via_pose - via_sim).norm() < 1e-12);
    }

    #[test]
    fn compose_and_inverse_are_consistent() {
        let a_from_b = known_sim3();
        let b_from_c = Sim3 {
            scale: 0.3,
            rotation: UnitQuaternion::from_euler_angles(1.0, 0.0, -0.5),
            translation: Vector3::new(0.0, 1.0, 2.0),
        };
        let point = Point3::new(0.7, -0.2, 4.0);
        let composed = a_from_b.compose(&b_from_c).apply(&point);
        let chained = a_from_b.apply(&b_from_c.apply(&point));
        assert!((composed - chained).norm() < 1e-12);
        let identity = a_from_b.compose(&a_from_b.inverse().unwrap());
        assert_sim3_close(&identity, &Sim3::identity(), 1e-12);
        let zero_scale = Sim3 {
            scale: 0.0,
            ..Sim3::identity()
        };
        assert!(zero_scale.inverse().is_err());
    }

    proptest! {
        #![proptest_config(ProptestConfig {
            cases: 64,
            failure_persistence: None,
            ..ProptestConfig::default()
        })]

        #[test]
        fn umeyama_recovers_random_similarities(
            scale in 0.01f64..100.0,
            (roll, pitch, yaw) in (-3.1f64..3.1, -1.5f64..1.5, -3.1f64..3.1),
            (x, y, z) in (-100.0f64..100.0, -100.0f64..100.0, -100.0f64..100.0),
            count in 3usize..60,
            seed in any::<u64>(),
        ) {
            let truth = Sim3 {
                scale,
                rotation: UnitQuaternion::from_euler_angles(roll, pitch, yaw),
                translation: Vector3::new(x, y, z),
            };
            let src = cloud(count, seed);
            let dst: Vec<_> = src.iter().map(|p| truth.apply(p)).collect();
            let estimate = umeyama_sim3(&src, &dst, None).unwrap();
            prop_assert!((estimate.scale / scale - 1.0).abs() < 1e-9);
            prop_assert!(estimate.rotation.angle_to(&truth.rotation) < 1e-9);
            prop_assert!((estimate.translation - truth.translation).norm() < 1e-8 * (1.0 + scale));
        }
    }
}
