//! Metrics of the paper's protocol (§4), in the convention of the
//! PoseDiffusion / VGGT evaluation code it cites:
//!
//! - Pose: for every frame pair (i, j), i < j, the relative pose
//!   `cam_i_from_cam_j = world_from_cam_i⁻¹ · world_from_cam_j` of prediction
//!   and ground truth are compared. Rotation error: the angle of
//!   `R_gt⁻¹ R_pred`. Translation error: the angle between the relative
//!   translation directions, folded to [0°, 90°] (`min(θ, 180° − θ)`, the
//!   sign ambiguity of VGGT's `translation_angle`), so it ignores scale.
//!   RRA@τ / RTA@τ: percent of pairs with error below τ.
//!   mAA@30: the mean over integer thresholds τ = 1..=30 of the percent of
//!   pairs whose max(rotation error, translation error) is below τ (VGGT's
//!   `calculate_auc_np`: a 1°-bin histogram whose last bin also holds 30°
//!   exactly, so the last threshold counts errors ≤ 30°).
//! - Points: accuracy = mean distance from each predicted point to the
//!   nearest ground-truth point; completeness = the same from ground truth to
//!   prediction; Chamfer = their average (paper §4.2). Nearest neighbours via
//!   a k-d tree.
//! - Rig: rig ID accuracy = percent of frames whose predicted cluster is
//!   matched to their true camera by an optimal one-to-one (Hungarian)
//!   assignment of clusters to cameras; rig mAA = pose mAA@30 over the
//!   cameras' rig-relative poses `rig_from_cam`.
//!
//! All percentages are 0-100.

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::geometry::{umeyama_sim3, GeometryError, Sim3};
use crate::util::stats::median;

/// Relative translations shorter than this are "no motion": their direction
/// is undefined (see [`translation_angle_deg`]).
const ZERO_TRANSLATION: f64 = 1e-12;

/// Error for a pair whose errors cannot be computed (non-finite poses): the
/// worst possible angle, so the pair fails every threshold.
const WORST_ANGLE_DEG: f64 = 180.0;

/// Why a metric could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MetricsError {
    #[error("{what}: prediction has {pred} elements, ground truth {gt}")]
    LengthMismatch {
        what: &'static str,
        pred: usize,
        gt: usize,
    },
    #[error("{what}: needs at least {needed} elements, got {got}")]
    TooFew {
        what: &'static str,
        needed: usize,
        got: usize,
    },
    #[error("{what}: {why}")]
    InvalidInput {
        what: &'static str,
        why: &'static str,
    },
    #[error(transparent)]
    Geometry(#[from] GeometryError),
}

/// Angle of a rotation, degrees in [0, 180].
pub fn rotation_angle_deg(rotation: &UnitQuaternion<f64>) -> f64 {
    rotation.angle().to_degrees()
}

/// Angle of the rotation taking `a` to `b`, degrees in [0, 180].
pub fn rotation_error_deg(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    a.angle_to(b).to_degrees()
}

/// Angle between two translation directions in degrees, folded to [0, 90]
/// (a direction and its opposite count as equal, as in VGGT). When both are
/// zero the error is 0; when only one is, its direction is undefined and the
/// error is 90 (VGGT's value for a zero vector).
pub fn translation_angle_deg(gt: &Vector3<f64>, pred: &Vector3<f64>) -> f64 {
    let gt_norm = gt.norm();
    let pred_norm = pred.norm();
    if !(gt_norm.is_finite() && pred_norm.is_finite()) {
        return WORST_ANGLE_DEG;
    }
    match (gt_norm < ZERO_TRANSLATION, pred_norm < ZERO_TRANSLATION) {
        (true, true) => 0.0,
        (true, false) | (false, true) => 90.0,
        (false, false) => {
            // atan2 of |a x b| and a . b keeps precision near 0 and 180 degrees.
            let angle = gt.cross(pred).norm().atan2(gt.dot(pred)).to_degrees();
            angle.min(180.0 - angle)
        }
    }
}

/// (rotation error, translation direction error) in degrees for every frame
/// pair (i, j), i < j, in the order (0,1), (0,2), ..., (1,2), ... Poses are
/// `world_from_cam`; the prediction's world frame and scale are free
/// (relative poses do not depend on them). Non-finite poses give 180 degrees.
pub fn pose_pair_errors(
    pred_world_from_cam: &[Isometry3<f64>],
    gt_world_from_cam: &[Isometry3<f64>],
) -> Result<Vec<(f64, f64)>, MetricsError> {
    const WHAT: &str = "pose pair errors";
    if pred_world_from_cam.len() != gt_world_from_cam.len() {
        return Err(MetricsError::LengthMismatch {
            what: WHAT,
            pred: pred_world_from_cam.len(),
            gt: gt_world_from_cam.len(),
        });
    }
    let count = gt_world_from_cam.len();
    let mut errors = Vec::with_capacity(count * count.saturating_sub(1) / 2);
    for i in 0..count {
        for j in i + 1..count {
            let pred_i_from_j = pred_world_from_cam[i].inverse() * pred_world_from_cam[j];
            let gt_i_from_j = gt_world_from_cam[i].inverse() * gt_world_from_cam[j];
            let rotation = rotation_error_deg(&gt_i_from_j.rotation, &pred_i_from_j.rotation);
            let rotation = if rotation.is_finite() {
                rotation
            } else {
                WORST_ANGLE_DEG
            };
            let translation = translation_angle_deg(
                &gt_i_from_j.translation.vector,
                &pred_i_from_j.translation.vector,
            );
            errors.push((rotation, translation));
        }
    }
    Ok(errors)
}

/// Percent of errors strictly below `threshold_deg` (0 for no errors).
pub fn accuracy_at(errors: impl IntoIterator<Item = f64>, threshold_deg: f64) -> f64 {
    let (mut below, mut total) = (0usize, 0usize);
    for error in errors {
        total += 1;
        if error < threshold_deg {
            below += 1;
        }
    }
    percent(below, total)
}

/// Mean average accuracy up to `max_threshold_deg`: the mean over integer
/// thresholds τ = 1..=max of the percent of pairs with
/// max(rotation, translation) error < τ (≤ τ for the last threshold, as in
/// VGGT's histogram). 0 for no pairs or a zero threshold.
pub fn maa(pair_errors: &[(f64, f64)], max_threshold_deg: u32) -> f64 {
    if pair_errors.is_empty() || max_threshold_deg == 0 {
        return 0.0;
    }
    let worst: Vec<f64> = pair_errors
        .iter()
        .map(|(rotation, translation)| rotation.max(*translation))
        .collect();
    let mut sum = 0.0;
    for threshold in 1..=max_threshold_deg {
        let threshold = threshold as f64;
        let below = if threshold == max_threshold_deg as f64 {
            worst.iter().filter(|error| **error <= threshold).count()
        } else {
            worst.iter().filter(|error| **error < threshold).count()
        };
        sum += percent(below, worst.len());
    }
    sum / max_threshold_deg as f64
}

/// The paper's pose metrics (percent).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseMetrics {
    pub rra15: f64,
    pub rta15: f64,
    pub rra5: f64,
    pub rta5: f64,
    pub maa30: f64,
    /// Median relative rotation error over the pairs (degrees): unlike the
    /// thresholded scores it moves while errors are still above 15 degrees,
    /// so training runs show progress on it first.
    #[serde(default)]
    pub rotation_error_median_deg: f64,
    /// Ego-motion scale: median over pairs of frames of different timesteps
    /// of the predicted over the true distance between their camera centres
    /// (see [`ego_motion_scale`]). Only for metric windows (the rig
    /// calibration was given); 1 is right, below 1 the motion is shrunk. The
    /// direction scores cannot show it on same-camera pairs.
    #[serde(default)]
    pub ego_motion_scale: Option<f64>,
    /// RTA@15 over the pairs of frames of one timestep (the rig's shape)
    /// and over the pairs of different timesteps (mostly the ego motion);
    /// see [`translation_accuracy_by_timestep`]. None without such pairs.
    #[serde(default)]
    pub rta15_one_timestep: Option<f64>,
    #[serde(default)]
    pub rta15_across_timesteps: Option<f64>,
    /// Number of frame pairs scored.
    pub pairs: usize,
}

/// Pose metrics from per-pair errors (see [`pose_pair_errors`]).
pub fn pose_metrics_from_errors(pair_errors: &[(f64, f64)]) -> Result<PoseMetrics, MetricsError> {
    if pair_errors.is_empty() {
        return Err(MetricsError::TooFew {
            what: "pose metrics (frame pairs)",
            needed: 1,
            got: 0,
        });
    }
    let rotations = || pair_errors.iter().map(|(rotation, _)| *rotation);
    let translations = || pair_errors.iter().map(|(_, translation)| *translation);
    Ok(PoseMetrics {
        rra15: accuracy_at(rotations(), 15.0),
        rta15: accuracy_at(translations(), 15.0),
        rra5: accuracy_at(rotations(), 5.0),
        rta5: accuracy_at(translations(), 5.0),
        maa30: maa(pair_errors, 30),
        rotation_error_median_deg: median(rotations()).unwrap_or(f64::NAN),
        ego_motion_scale: None,
        rta15_one_timestep: None,
        rta15_across_timesteps: None,
        pairs: pair_errors.len(),
    })
}

/// RTA at `threshold_deg` over the frame pairs of one timestep and over
/// those of different timesteps (`timesteps[k]` of frame k; pairs in the
/// order of [`pose_pair_errors`]): whether a prediction gets the rig's shape
/// or its motion wrong. None for a kind without pairs.
pub fn translation_accuracy_by_timestep(
    pair_errors: &[(f64, f64)],
    timesteps: &[usize],
    threshold_deg: f64,
) -> (Option<f64>, Option<f64>) {
    let (mut one, mut across) = (Vec::new(), Vec::new());
    let mut pair = 0;
    for i in 0..timesteps.len() {
        for j in i + 1..timesteps.len() {
            let Some(&(_, translation)) = pair_errors.get(pair) else {
                break;
            };
            pair += 1;
            if timesteps[i] == timesteps[j] {
                one.push(translation);
            } else {
                across.push(translation);
            }
        }
    }
    let score = |errors: Vec<f64>| (!errors.is_empty()).then(|| accuracy_at(errors, threshold_deg));
    (score(one), score(across))
}

/// RRA/RTA at 15° and 5° and mAA@30 over all frame pairs of `world_from_cam`
/// poses. Needs at least two frames.
pub fn pose_metrics(
    pred_world_from_cam: &[Isometry3<f64>],
    gt_world_from_cam: &[Isometry3<f64>],
) -> Result<PoseMetrics, MetricsError> {
    pose_metrics_from_errors(&pose_pair_errors(pred_world_from_cam, gt_world_from_cam)?)
}

/// Pairs whose true centres are closer than this (m) are left out of
/// [`ego_motion_scale`]: their ratio is dominated by noise.
pub const EGO_SCALE_MIN_DISTANCE_M: f64 = 0.5;

/// Median over frame pairs of different timesteps (`timesteps[k]` of frame
/// k) of |c_i - c_j| predicted over |c_i - c_j| true, for pairs at least
/// [`EGO_SCALE_MIN_DISTANCE_M`] apart in truth; centres in the same unit
/// (metres). Same-timestep pairs are left out: with the rig calibration
/// given they keep the calibrated baseline. None without such a pair.
pub fn ego_motion_scale(
    pred_world_from_cam: &[Isometry3<f64>],
    gt_world_from_cam: &[Isometry3<f64>],
    timesteps: &[usize],
) -> Option<f64> {
    let count = gt_world_from_cam
        .len()
        .min(pred_world_from_cam.len())
        .min(timesteps.len());
    let centre = |poses: &[Isometry3<f64>], k: usize| poses[k].translation.vector;
    let mut ratios = Vec::new();
    for i in 0..count {
        for j in i + 1..count {
            if timesteps[i] == timesteps[j] {
                continue;
            }
            let truth = (centre(gt_world_from_cam, i) - centre(gt_world_from_cam, j)).norm();
            if !truth.is_finite() || truth < EGO_SCALE_MIN_DISTANCE_M {
                continue;
            }
            let predicted =
                (centre(pred_world_from_cam, i) - centre(pred_world_from_cam, j)).norm();
            ratios.push(predicted / truth);
        }
    }
    median(ratios)
}

/// Rig mAA@30: pose mAA over pairs of rig-relative poses, one `rig_from_cam`
/// per camera, index k of both slices being the same camera (match predicted
/// clusters to cameras first, e.g. with [`cluster_assignment`]). Per-camera
/// rather than per-frame poses, because two frames of one camera have zero
/// relative translation, whose direction is undefined. Needs two cameras.
pub fn rig_maa(
    pred_rig_from_cam: &[Isometry3<f64>],
    gt_rig_from_cam: &[Isometry3<f64>],
) -> Result<f64, MetricsError> {
    let errors = pose_pair_errors(pred_rig_from_cam, gt_rig_from_cam)?;
    if errors.is_empty() {
        return Err(MetricsError::TooFew {
            what: "rig mAA (cameras)",
            needed: 2,
            got: gt_rig_from_cam.len(),
        });
    }
    Ok(maa(&errors, 30))
}

/// Point-cloud reconstruction metrics (in the units of the ground truth).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PointMetrics {
    /// Mean distance from predicted points to their nearest ground-truth point.
    pub accuracy: f64,
    /// Mean distance from ground-truth points to their nearest predicted point.
    pub completeness: f64,
    /// (accuracy + completeness) / 2.
    pub chamfer: f64,
}

/// Accuracy, completeness and Chamfer distance between two point sets as
/// they are (no alignment). Non-finite points are dropped; each set needs
/// one finite point.
pub fn point_metrics(
    pred: &[Point3<f64>],
    gt: &[Point3<f64>],
) -> Result<PointMetrics, MetricsError> {
    let pred = finite_points(pred, "point metrics (prediction)")?;
    let gt = finite_points(gt, "point metrics (ground truth)")?;
    let accuracy = mean_nearest_distance(&pred, &gt);
    let completeness = mean_nearest_distance(&gt, &pred);
    Ok(PointMetrics {
        accuracy,
        completeness,
        chamfer: (accuracy + completeness) / 2.0,
    })
}

/// Point metrics after aligning the prediction to the ground truth by the
/// (weighted) Umeyama similarity fitted on corresponding points
/// (`gt_corresponding[i]` is the ground truth of `pred[i]`, e.g. the same
/// pixel of a pointmap). Returns the metrics and `gt_from_pred`.
pub fn point_metrics_aligned(
    pred: &[Point3<f64>],
    gt_corresponding: &[Point3<f64>],
    weights: Option<&[f64]>,
) -> Result<(PointMetrics, Sim3), MetricsError> {
    let gt_from_pred = umeyama_sim3(pred, gt_corresponding, weights)?;
    let aligned: Vec<Point3<f64>> = pred.iter().map(|p| gt_from_pred.apply(p)).collect();
    Ok((point_metrics(&aligned, gt_corresponding)?, gt_from_pred))
}

fn finite_points(
    points: &[Point3<f64>],
    what: &'static str,
) -> Result<Vec<[f64; 3]>, MetricsError> {
    let finite: Vec<[f64; 3]> = points
        .iter()
        .filter(|p| p.iter().all(|value| value.is_finite()))
        .map(|p| [p.x, p.y, p.z])
        .collect();
    if finite.is_empty() {
        return Err(MetricsError::TooFew {
            what,
            needed: 1,
            got: 0,
        });
    }
    Ok(finite)
}

/// Mean over `queries` of the distance to the nearest of `targets` (both non-empty).
fn mean_nearest_distance(queries: &[[f64; 3]], targets: &[[f64; 3]]) -> f64 {
    let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(targets);
    let total: f64 = queries
        .par_iter()
        .map(|query| tree.nearest_one::<SquaredEuclidean>(query).distance.sqrt())
        .sum();
    total / queries.len() as f64
}

/// Minimum-cost assignment of rows to columns (Hungarian / Kuhn-Munkres with
/// potentials, O(n² m)). The matrix may be rectangular: every row gets a
/// distinct column when rows ≤ columns; otherwise the surplus rows get
/// `None`. Errors on ragged rows or non-finite costs.
pub fn hungarian(cost: &[Vec<f64>]) -> Result<Vec<Option<usize>>, MetricsError> {
    const WHAT: &str = "Hungarian assignment";
    let rows = cost.len();
    let columns = cost.first().map_or(0, Vec::len);
    if cost.iter().any(|row| row.len() != columns) {
        return Err(MetricsError::InvalidInput {
            what: WHAT,
            why: "rows of different lengths",
        });
    }
    if cost.iter().flatten().any(|value| !value.is_finite()) {
        return Err(MetricsError::InvalidInput {
            what: WHAT,
            why: "non-finite cost",
        });
    }
    if rows == 0 || columns == 0 {
        return Ok(vec![None; rows]);
    }
    if rows <= columns {
        return Ok(assign_rows(cost, rows, columns)
            .into_iter()
            .map(Some)
            .collect());
    }
    // More rows than columns: assign columns to rows on the transpose.
    let transposed: Vec<Vec<f64>> = (0..columns)
        .map(|column| cost.iter().map(|row| row[column]).collect())
        .collect();
    let mut assignment = vec![None; rows];
    for (column, row) in assign_rows(&transposed, columns, rows)
        .into_iter()
        .enumerate()
    {
        assignment[row] = Some(column);
    }
    Ok(assignment)
}

/// Shortest augmenting path Hungarian algorithm for rows ≤ columns with
/// finite costs; returns the column of each row. Indices are 1-based inside
/// (0 is the virtual start column).
fn assign_rows(cost: &[Vec<f64>], rows: usize, columns: usize) -> Vec<usize> {
    let mut row_potential = vec![0.0; rows + 1];
    let mut column_potential = vec![0.0; columns + 1];
    // row_of_column[j]: the row assigned to column j (0 = none).
    let mut row_of_column = vec![0usize; columns + 1];
    let mut previous_column = vec![0usize; columns + 1];
    for row in 1..=rows {
        row_of_column[0] = row;
        let mut current_column = 0usize;
        let mut min_slack = vec![f64::INFINITY; columns + 1];
        let mut visited = vec![false; columns + 1];
        loop {
            visited[current_column] = true;
            let current_row = row_of_column[current_column];
            let mut delta = f64::INFINITY;
            let mut next_column = 0usize;
            for column in 1..=columns {
                if visited[column] {
                    continue;
                }
                let slack = cost[current_row - 1][column - 1]
                    - row_potential[current_row]
                    - column_potential[column];
                if slack < min_slack[column] {
                    min_slack[column] = slack;
                    previous_column[column] = current_column;
                }
                if min_slack[column] < delta {
                    delta = min_slack[column];
                    next_column = column;
                }
            }
            if next_column == 0 {
                // Unreachable with rows <= columns and finite costs; stop
                // rather than loop if it ever happens.
                break;
            }
            for column in 0..=columns {
                if visited[column] {
                    row_potential[row_of_column[column]] += delta;
                    column_potential[column] -= delta;
                } else {
                    min_slack[column] -= delta;
                }
            }
            current_column = next_column;
            if row_of_column[current_column] == 0 {
                break;
            }
        }
        // Flip the augmenting path back to the start.
        while current_column != 0 {
            let previous = previous_column[current_column];
            row_of_column[current_column] = row_of_column[previous];
            current_column = previous;
        }
    }
    let mut column_of_row = vec![0usize; rows];
    for column in 1..=columns {
        if row_of_column[column] != 0 {
            column_of_row[row_of_column[column] - 1] = column - 1;
        }
    }
    column_of_row
}

/// The one-to-one matching of predicted cluster labels to true camera labels
/// that agrees on the most frames, as (predicted label, true label) pairs
/// sorted by predicted label. Labels are arbitrary values; the numbers of
/// clusters and cameras may differ (unmatched clusters are left out).
pub fn cluster_assignment(
    pred_labels: &[usize],
    true_labels: &[usize],
) -> Result<Vec<(usize, usize)>, MetricsError> {
    if pred_labels.len() != true_labels.len() {
        return Err(MetricsError::LengthMismatch {
            what: "cluster labels",
            pred: pred_labels.len(),
            gt: true_labels.len(),
        });
    }
    let pred_values = distinct_sorted(pred_labels);
    let true_values = distinct_sorted(true_labels);
    // Contingency table: frames per (cluster, camera).
    let mut counts = vec![vec![0usize; true_values.len()]; pred_values.len()];
    for (pred, truth) in pred_labels.iter().zip(true_labels) {
        // Both searches succeed: the values were collected from these labels.
        if let (Ok(row), Ok(column)) = (
            pred_values.binary_search(pred),
            true_values.binary_search(truth),
        ) {
            counts[row][column] += 1;
        }
    }
    // Maximize agreement = minimize the negated counts.
    let cost: Vec<Vec<f64>> = counts
        .iter()
        .map(|row| row.iter().map(|count| -(*count as f64)).collect())
        .collect();
    let assignment = hungarian(&cost)?;
    Ok(assignment
        .iter()
        .enumerate()
        .filter_map(|(row, column)| column.map(|column| (pred_values[row], true_values[column])))
        .collect())
}

/// Rig ID accuracy (percent): frames whose predicted cluster is matched, by
/// [`cluster_assignment`], to their true camera. Surplus clusters (or
/// cameras) stay unmatched, so their frames count as wrong.
pub fn rig_id_accuracy(pred_labels: &[usize], true_labels: &[usize]) -> Result<f64, MetricsError> {
    let matching = cluster_assignment(pred_labels, true_labels)?;
    if pred_labels.is_empty() {
        return Err(MetricsError::TooFew {
            what: "rig ID accuracy (frames)",
            needed: 1,
            got: 0,
        });
    }
    let correct = pred_labels
        .iter()
        .zip(true_labels)
        .filter(|(pred, truth)| matching.iter().any(|(p, t)| p == *pred && t == *truth))
        .count();
    Ok(percent(correct, pred_labels.len()))
}

fn distinct_sorted(labels: &[usize]) -> Vec<usize> {
    let mut values = labels.to_vec();
    values.sort_unstable();
    values.dedup();
    values
}

fn percent(part: usize, total: usize) -> f64 {
    if total == 0 {
        0.0
    } else {
        100.0 * part as f64 / total as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::testing::GaussianNoise;
    use nalgebra::Translation3;
    use proptest::prelude::*;

    fn pose(roll: f64, pitch: f64, yaw: f64, centre: Vector3<f64>) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::from(centre),
            UnitQuaternion::from_euler_angles(roll, pitch, yaw),
        )
    }

    fn trajectory(count: usize) -> Vec<Isometry3<f64>> {
        (0..count)
            .map(|k| {
                let t = k as f64;
                pose(
                    0.1 * t,
                    -0.05 * t,
                    0.3 * t,
                    Vector3::new(2.0 * t, t.sin(), 0.5 * t * t),
                )
            })
            .collect()
    }

    #[test]
    fn angles() {
        let quarter =
            UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.5 * std::f64::consts::PI);
        assert!((rotation_angle_deg(&quarter) - 90.0).abs() < 1e-12);
        assert!((rotation_error_deg(&quarter, &UnitQuaternion::identity()) - 90.0).abs() < 1e-12);
        let x = Vector3::x();
        assert!(translation_angle_deg(&x, &(3.0 * x)).abs() < 1e-12);
        // Opposite directions are folded to 0 (sign ambiguity).
        assert!(translation_angle_deg(&x, &-x).abs() < 1e-12);
        assert!((translation_angle_deg(&x, &Vector3::new(1.0, 1.0, 0.0)) - 45.0).abs() < 1e-12);
        assert!((translation_angle_deg(&x, &Vector3::new(-1.0, 1.0, 0.0)) - 45.0).abs() < 1e-12);
        assert!((translation_angle_deg(&x, &Vector3::y()) - 90.0).abs() < 1e-12);
        assert_eq!(
            translation_angle_deg(&Vector3::zeros(), &Vector3::zeros()),
            0.0
        );
        assert_eq!(translation_angle_deg(&Vector3::zeros(), &x), 90.0);
        assert_eq!(translation_angle_deg(&x, &Vector3::zeros()), 90.0);
        assert_eq!(
            translation_angle_deg(&x, &Vector3::new(f64::NAN, 0.0, 0.0)),
            180.0
        );
    }

    #[test]
    fn identical_poses_score_100() {
        let gt = trajectory(6);
        let metrics = pose_metrics(&gt, &gt).unwrap();
        assert_eq!(metrics.pairs, 15);
        for value in [
            metrics.rra15,
            metrics.rta15,
            metrics.rra5,
            metrics.rta5,
            metrics.maa30,
        ] {
            assert!((value - 100.0).abs() < 1e-12, "{metrics:?}");
        }
        assert!(metrics.rotation_error_median_deg.abs() < 1e-9);
    }

    #[test]
    fn metrics_ignore_world_frame_and_scale() {
        // Any similarity of the whole prediction leaves relative poses'
        // rotations and translation directions unchanged.
        let gt = trajectory(5);
        let pred_from_gt = Sim3 {
            scale: 0.01,
            rotation: UnitQuaternion::from_euler_angles(2.0, -0.5, 1.0),
            translation: Vector3::new(100.0, -4.0, 3.0),
        };
        let pred: Vec<_> = gt.iter().map(|p| pred_from_gt.transform_pose(p)).collect();
        for (rotation, translation) in pose_pair_errors(&pred, &gt).unwrap() {
            assert!(rotation < 1e-6 && translation < 1e-6);
        }
        assert!((pose_metrics(&pred, &gt).unwrap().maa30 - 100.0).abs() < 1e-12);
    }

    #[test]
    fn one_rotated_frame_gives_hand_computed_scores() {
        // Five cameras along x, all looking the same way; frame 2 turns
        // 10.5 degrees about its own y axis (centre unchanged).
        let gt: Vec<_> = (0..5)
            .map(|k| pose(0.0, 0.0, 0.0, Vector3::new(k as f64, 0.0, 0.0)))
            .collect();
        let mut pred = gt.clone();
        let turn = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 10.5f64.to_radians());
        pred[2].rotation *= turn;
        let errors = pose_pair_errors(&pred, &gt).unwrap();
        // Pair order: (0,1) (0,2) (0,3) (0,4) (1,2) (1,3) (1,4) (2,3) (2,4) (3,4).
        let expected = [
            (0.0, 0.0),
            (10.5, 0.0), // frame 2's centre seen from 0 is unchanged
            (0.0, 0.0),
            (0.0, 0.0),
            (10.5, 0.0),
            (0.0, 0.0),
            (0.0, 0.0),
            (10.5, 10.5), // seen from the turned camera, x turns by 10.5 degrees
            (10.5, 10.5),
            (0.0, 0.0),
        ];
        for ((rotation, translation), (rotation_expected, translation_expected)) in
            errors.iter().zip(expected)
        {
            assert!((rotation - rotation_expected).abs() < 1e-9);
            assert!((translation - translation_expected).abs() < 1e-9);
        }
        let metrics = pose_metrics(&pred, &gt).unwrap();
        assert!((metrics.rra15 - 100.0).abs() < 1e-12);
        assert!((metrics.rra5 - 60.0).abs() < 1e-12); // 4 of 10 pairs involve frame 2
        assert!((metrics.rta15 - 100.0).abs() < 1e-12);
        assert!((metrics.rta5 - 80.0).abs() < 1e-12); // only (2,3) and (2,4)
                                                      // Thresholds 1..=10: 6/10 pairs pass; 11..=30: all pass.
        let expected_maa = (10.0 * 60.0 + 20.0 * 100.0) / 30.0;
        assert!((metrics.maa30 - expected_maa).abs() < 1e-9, "{metrics:?}");
    }

    #[test]
    fn maa_matches_vggt_histogram() {
        // max errors 0.5, 2.5, 29.5, 45 (one via translation):
        // τ = 1, 2: 1/4; τ = 3..=29: 2/4; τ = 30: 3/4.
        let errors = [(0.5, 0.1), (1.0, 2.5), (29.5, 3.0), (45.0, 0.0)];
        let expected = (2.0 * 25.0 + 27.0 * 50.0 + 75.0) / 30.0;
        assert!((maa(&errors, 30) - expected).abs() < 1e-12);
        // Rotation errors 0.5, 1.0, 29.5, 45: median (1.0 + 29.5) / 2.
        let metrics = pose_metrics_from_errors(&errors).unwrap();
        assert!((metrics.rotation_error_median_deg - 15.25).abs() < 1e-12);
        let odd = pose_metrics_from_errors(&errors[..3]).unwrap();
        assert!((odd.rotation_error_median_deg - 1.0).abs() < 1e-12);
        // 30 exactly counts at the last threshold, like numpy's last bin.
        assert!((maa(&[(30.0, 0.0)], 30) - 100.0 / 30.0).abs() < 1e-12);
        assert_eq!(maa(&[], 30), 0.0);
        assert_eq!(maa(&errors, 0), 0.0);
        assert!((accuracy_at([1.0, 5.0, 4.999], 5.0) - 200.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn pose_metric_errors() {
        let gt = trajectory(3);
        assert!(matches!(
            pose_metrics(&gt[..2], &gt),
            Err(MetricsError::LengthMismatch { .. })
        ));
        assert!(matches!(
            pose_metrics(&gt[..1], &gt[..1]),
            Err(MetricsError::TooFew { .. })
        ));
        assert!(rig_maa(&gt[..1], &gt[..1]).is_err());
        // A NaN prediction fails every threshold instead of panicking.
        let mut pred = gt.clone();
        pred[1].translation.vector.x = f64::NAN;
        let metrics = pose_metrics(&pred, &gt).unwrap();
        assert!(metrics.rta15 < 100.0 && metrics.maa30 < 100.0);
    }

    #[test]
    fn ego_motion_scale_compares_motion_between_timesteps_only() {
        let at = |x: f64, z: f64| pose(0.0, 0.0, 0.0, Vector3::new(x, 0.0, z));
        // Camera 0 at timesteps 0, 1, 2 driving 5 m a step, predicted at half
        // the motion; camera 1 at timestep 0, 1 m beside it, predicted 100 m off.
        let truth = [at(0.0, 0.0), at(0.0, 5.0), at(0.0, 10.0), at(1.0, 0.0)];
        let predicted = [at(0.0, 0.0), at(0.0, 2.5), at(0.0, 5.0), at(100.0, 0.0)];
        let timesteps = [0, 1, 2, 0];
        // Ratios 0.5, 0.5, 0.5 and two large ones: the median is 0.5, and the
        // same-timestep pair (baseline 1 m against 100 m) does not count.
        let scale = ego_motion_scale(&predicted, &truth, &timesteps).expect("pairs");
        assert!((scale - 0.5).abs() < 1e-12, "{scale}");
        let shrunk_baseline = [at(0.0, 0.0), at(0.0, 5.0), at(0.0, 10.0), at(0.3, 0.0)];
        let scale = ego_motion_scale(&shrunk_baseline, &truth, &timesteps).expect("pairs");
        assert!((scale - 1.0).abs() < 0.01, "{scale}");
        // One timestep, or true motion below the minimum distance: no ratio.
        assert_eq!(ego_motion_scale(&predicted, &truth, &[0, 0, 0, 0]), None);
        let creeping = [at(0.0, 0.0), at(0.0, 0.1), at(0.0, 0.2), at(0.0, 0.3)];
        assert_eq!(ego_motion_scale(&predicted, &creeping, &timesteps), None);
    }

    #[test]
    fn translation_accuracy_splits_pairs_of_one_timestep_from_the_others() {
        let at = |x: f64, z: f64| pose(0.0, 0.0, 0.0, Vector3::new(x, 0.0, z));
        // Two cameras 1 m apart driving 5 m a step, over two timesteps; the
        // prediction has the rig's shape right and does not move.
        let truth = [at(0.0, 0.0), at(1.0, 0.0), at(0.0, 5.0), at(1.0, 5.0)];
        let still = [at(0.0, 0.0), at(1.0, 0.0), at(0.0, 0.0), at(1.0, 0.0)];
        let timesteps = [0, 0, 1, 1];
        let errors = pose_pair_errors(&still, &truth).unwrap();
        let (one, across) = translation_accuracy_by_timestep(&errors, &timesteps, 15.0);
        assert_eq!(
            one,
            Some(100.0),
            "both pairs of one timestep keep the baseline"
        );
        // Across timesteps: camera 0 to camera 1 of the next step is predicted
        // along the baseline (x) but truly mostly along z; the same camera's
        // two frames coincide (90 degrees). None is within 15 degrees.
        assert_eq!(across, Some(0.0));
        // The truth itself scores 100 on both, and a single timestep has no
        // pairs across.
        let errors = pose_pair_errors(&truth, &truth).unwrap();
        assert_eq!(
            translation_accuracy_by_timestep(&errors, &timesteps, 15.0),
            (Some(100.0), Some(100.0))
        );
        let errors = pose_pair_errors(&truth[..2], &truth[..2]).unwrap();
        assert_eq!(
            translation_accuracy_by_timestep(&errors, &[0, 0], 15.0),
            (Some(100.0), None)
        );
    }

    #[test]
    fn rig_maa_scores_rig_relative_poses() {
        let gt_rig_from_cam = vec![
            Isometry3::identity(),
            pose(0.0, 0.8, 0.0, Vector3::new(0.5, 0.0, -1.0)),
            pose(0.0, -0.8, 0.0, Vector3::new(-0.5, 0.0, -1.0)),
            pose(0.0, std::f64::consts::PI, 0.0, Vector3::new(0.0, 0.0, -2.0)),
        ];
        assert!((rig_maa(&gt_rig_from_cam, &gt_rig_from_cam).unwrap() - 100.0).abs() < 1e-12);
        // Scale of the predicted rig does not matter.
        let scaled: Vec<_> = gt_rig_from_cam
            .iter()
            .map(|p| {
                Isometry3::from_parts(Translation3::from(p.translation.vector * 3.0), p.rotation)
            })
            .collect();
        assert!((rig_maa(&scaled, &gt_rig_from_cam).unwrap() - 100.0).abs() < 1e-9);
        // Camera 3 turned by 40 degrees: its 3 pairs fail every threshold.
        let mut wrong = gt_rig_from_cam.clone();
        wrong[3].rotation *=
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 40f64.to_radians());
        assert!((rig_maa(&wrong, &gt_rig_from_cam).unwrap() - 50.0).abs() < 1e-9);
    }

    #[test]
    fn chamfer_of_identical_and_shifted_sets() {
        let grid: Vec<Point3<f64>> = (0..6)
            .flat_map(|x| {
                (0..5).flat_map(move |y| {
                    (0..4).map(move |z| Point3::new(x as f64, y as f64, z as f64))
                })
            })
            .collect();
        let same = point_metrics(&grid, &grid).unwrap();
        assert_eq!(
            (same.accuracy, same.completeness, same.chamfer),
            (0.0, 0.0, 0.0)
        );
        // A shift smaller than half the spacing: every nearest neighbour is
        // the point's own original, at distance |shift|.
        let shift = Vector3::new(0.1, 0.2, 0.05);
        let shifted: Vec<_> = grid.iter().map(|p| p + shift).collect();
        let metrics = point_metrics(&shifted, &grid).unwrap();
        for value in [metrics.accuracy, metrics.completeness, metrics.chamfer] {
            assert!((value - shift.norm()).abs() < 1e-12, "{metrics:?}");
        }
        // Asymmetric: the prediction misses one far ground-truth point.
        let mut gt = grid.clone();
        gt.push(Point3::new(15.0, 0.0, 0.0)); // 10 from the nearest grid point (5, 0, 0)
        let partial = point_metrics(&grid, &gt).unwrap();
        assert_eq!(partial.accuracy, 0.0);
        assert!((partial.completeness - 10.0 / gt.len() as f64).abs() < 1e-12);
        assert!((partial.chamfer - partial.completeness / 2.0).abs() < 1e-12);
    }

    #[test]
    fn point_metrics_edge_cases() {
        let point = Point3::new(1.0, 2.0, 3.0);
        assert!(point_metrics(&[], &[point]).is_err());
        assert!(point_metrics(&[Point3::new(f64::NAN, 0.0, 0.0)], &[point]).is_err());
        // NaN points are dropped, duplicates are fine.
        let pred = vec![point, point, point, Point3::new(f64::INFINITY, 0.0, 0.0)];
        let metrics = point_metrics(&pred, &[Point3::new(1.0, 2.0, 4.0)]).unwrap();
        assert!((metrics.chamfer - 1.0).abs() < 1e-12);
        // Many points on one plane (a kd-tree stress case).
        let flat: Vec<_> = (0..2000)
            .map(|i| Point3::new((i % 50) as f64, (i / 50) as f64, 0.0))
            .collect();
        assert_eq!(point_metrics(&flat, &flat).unwrap().chamfer, 0.0);
    }

    #[test]
    fn aligned_point_metrics_undo_a_similarity() {
        let mut noise = GaussianNoise::new(11);
        let gt: Vec<Point3<f64>> = (0..200)
            .map(|_| Point3::from(noise.normal_vector() * 5.0))
            .collect();
        let pred_from_gt = Sim3 {
            scale: 0.2,
            rotation: UnitQuaternion::from_euler_angles(0.3, 1.0, -2.0),
            translation: Vector3::new(1.0, 2.0, 3.0),
        };
        let pred: Vec<_> = gt.iter().map(|p| pred_from_gt.apply(p)).collect();
        assert!(point_metrics(&pred, &gt).unwrap().chamfer > 1.0);
        let (metrics, gt_from_pred) = point_metrics_aligned(&pred, &gt, None).unwrap();
        assert!(metrics.chamfer < 1e-9, "{metrics:?}");
        assert!((gt_from_pred.scale - 5.0).abs() < 1e-9);
        assert!(point_metrics_aligned(&pred[..2], &gt[..2], None).is_err());
    }

    #[test]
    fn hungarian_hand_example() {
        // Optimal: row 0 -> 1 (1), row 1 -> 0 (2), row 2 -> 2 (2); total 5.
        let cost = vec![
            vec![4.0, 1.0, 3.0],
            vec![2.0, 0.0, 5.0],
            vec![3.0, 2.0, 2.0],
        ];
        assert_eq!(hungarian(&cost).unwrap(), vec![Some(1), Some(0), Some(2)]);
        // Rectangular both ways.
        let wide = vec![vec![9.0, 1.0, 9.0, 9.0], vec![1.0, 9.0, 9.0, 9.0]];
        assert_eq!(hungarian(&wide).unwrap(), vec![Some(1), Some(0)]);
        let tall = vec![vec![5.0], vec![1.0], vec![3.0]];
        assert_eq!(hungarian(&tall).unwrap(), vec![None, Some(0), None]);
        assert_eq!(hungarian(&[]).unwrap(), Vec::<Option<usize>>::new());
        assert_eq!(hungarian(&[vec![], vec![]]).unwrap(), vec![None, None]);
        assert!(hungarian(&[vec![1.0, 2.0], vec![1.0]]).is_err());
        assert!(hungarian(&[vec![1.0, f64::NAN]]).is_err());
    }

    /// Brute-force optimum over all injective row -> column maps.
    fn brute_force_cost(cost: &[Vec<f64>]) -> f64 {
        fn search(cost: &[Vec<f64>], row: usize, used: &mut Vec<bool>, remaining: usize) -> f64 {
            if row == cost.len() || remaining == 0 {
                return 0.0;
            }
            let mut best = f64::INFINITY;
            // When rows outnumber columns, a row may stay unassigned.
            if cost.len() - row > remaining {
                best = search(cost, row + 1, used, remaining);
            }
            for column in 0..used.len() {
                if !used[column] {
                    used[column] = true;
                    best = best.min(cost[row][column] + search(cost, row + 1, used, remaining - 1));
                    used[column] = false;
                }
            }
            best
        }
        let columns = cost[0].len();
        search(cost, 0, &mut vec![false; columns], columns.min(cost.len()))
    }

    proptest! {
        #![proptest_config(ProptestConfig {
            cases: 64,
            failure_persistence: None,
            ..ProptestConfig::default()
        })]

        #[test]
        fn hungarian_is_optimal(
            rows in 1usize..6,
            columns in 1usize..6,
            values in proptest::collection::vec(-10.0f64..10.0, 36),
        ) {
            let cost: Vec<Vec<f64>> = (0..rows)
                .map(|r| (0..columns).map(|c| values[r * 6 + c].round()).collect())
                .collect();
            let assignment = hungarian(&cost).unwrap();
            prop_assert_eq!(assignment.len(), rows);
            let mut used = vec![false; columns];
            let mut total = 0.0;
            for (row, column) in assignment.iter().enumerate() {
                if let Some(column) = column {
                    prop_assert!(!used[*column], "column used twice");
                    used[*column] = true;
                    total += cost[row][*column];
                }
            }
            prop_assert_eq!(assignment.iter().flatten().count(), rows.min(columns));
            prop_assert!((total - brute_force_cost(&cost)).abs() < 1e-9);
        }

        #[test]
        fn kd_tree_matches_brute_force(count_pred in 1usize..80, count_gt in 1usize..80, seed in any::<u64>()) {
            let mut noise = GaussianNoise::new(seed);
            let pred: Vec<Point3<f64>> = (0..count_pred).map(|_| Point3::from(noise.normal_vector())).collect();
            let gt: Vec<Point3<f64>> = (0..count_gt).map(|_| Point3::from(noise.normal_vector())).collect();
            let nearest_mean = |from: &[Point3<f64>], to: &[Point3<f64>]| {
                from.iter()
                    .map(|p| to.iter().map(|q| (p - q).norm()).fold(f64::INFINITY, f64::min))
                    .sum::<f64>() / from.len() as f64
            };
            let metrics = point_metrics(&pred, &gt).unwrap();
            prop_assert!((metrics.accuracy - nearest_mean(&pred, &gt)).abs() < 1e-12);
            prop_assert!((metrics.completeness - nearest_mean(&gt, &pred)).abs() < 1e-12);
        }
    }

    #[test]
    fn rig_id_accuracy_handles_permutations_and_cluster_counts() {
        let truth = [0, 0, 0, 1, 1, 1, 2, 2, 2, 2];
        // Same partition, arbitrary label values.
        let permuted = [7, 7, 7, 100, 100, 100, 3, 3, 3, 3];
        assert!((rig_id_accuracy(&permuted, &truth).unwrap() - 100.0).abs() < 1e-12);
        assert_eq!(
            cluster_assignment(&permuted, &truth).unwrap(),
            vec![(3, 2), (7, 0), (100, 1)]
        );
        // One camera split into two clusters: the smaller part is unmatched.
        let split = [0, 0, 0, 1, 1, 1, 2, 2, 5, 5];
        assert!((rig_id_accuracy(&split, &truth).unwrap() - 80.0).abs() < 1e-12);
        // Two cameras merged into one cluster: only one of them is matched.
        let merged = [0, 0, 0, 0, 0, 0, 2, 2, 2, 2];
        assert!((rig_id_accuracy(&merged, &truth).unwrap() - 70.0).abs() < 1e-12);
        // Everything in one cluster (monocular answer on a rig): the largest camera.
        assert!((rig_id_accuracy(&[4; 10], &truth).unwrap() - 40.0).abs() < 1e-12);
        // Greedy matching fails here: cluster 9 overlaps camera 0 most (3
        // frames), but pairing 9 with camera 1 (2) and 8 with camera 0 (2)
        // matches 4 of 7 frames instead of 3.
        let truth_greedy = [0, 0, 0, 1, 1, 0, 0];
        let pred_greedy = [9, 9, 9, 9, 9, 8, 8];
        let score = rig_id_accuracy(&pred_greedy, &truth_greedy).unwrap();
        assert!((score - 400.0 / 7.0).abs() < 1e-12, "{score}");
        assert_eq!(
            cluster_assignment(&pred_greedy, &truth_greedy).unwrap(),
            vec![(8, 0), (9, 1)]
        );
        assert!(rig_id_accuracy(&[0, 1], &[0]).is_err());
        assert!(rig_id_accuracy(&[], &[]).is_err());
    }
}
