//! Whole-log trajectory accuracy: how far the poses `process` writes (the
//! windows stitched into one world, `/rig3r/tf`) are from the truth over a
//! whole log, in metres. The paper's tables score each window on its own,
//! by relative poses and up to scale; a team that post-processes drive logs
//! uses the stitched trajectory, where the errors of the windows add up.
//!
//! - ATE: root mean square distance of the written camera centres from the
//!   true ones after the similarity that best aligns them (Umeyama), and,
//!   for a metric run, after the best rigid alignment alone: the metres a
//!   user gets without rescaling anything.
//! - Length ratio, for a metric run: written over true length, the inverse
//!   of that similarity's scale (1 is right). A run up to scale has units of
//!   its own, so its ratio says nothing (a mono log's is about 0.02).
//! - Rotation: median angle between each written camera orientation and the
//!   true one, after the one rotation that best aligns the orientations
//!   (their chordal mean offset): how far they drift over the log, apart
//!   from where the centres went.

use std::collections::BTreeMap;

use nalgebra::{Isometry3, Point3, UnitQuaternion};
use serde::{Deserialize, Serialize};

use super::metrics::{rotation_error_deg, MetricsError};
use crate::geometry::{chordal_mean, umeyama_se3, umeyama_sim3};
use crate::util::stats::median;

/// One written frame and its truth (both `world_from_cam`, each in its own world).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectoryFrame {
    pub camera: usize,
    pub timestamp_ns: u64,
    pub written: Isometry3<f64>,
    pub truth: Isometry3<f64>,
}

/// Accuracy of one log's written trajectory (metres and degrees).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryMetrics {
    pub frames: usize,
    /// Distance driven: the longest path of one camera's true centres in
    /// time order.
    pub path_m: f64,
    /// RMSE of the camera centres after the best similarity.
    pub ate_m: f64,
    /// `ate_m` as percent of `path_m`; None for a log that does not move.
    pub ate_percent: Option<f64>,
    /// A metric run's written over true length (the inverse of the
    /// similarity's scale); None for a run up to scale.
    pub length_ratio: Option<f64>,
    /// Median rotation error after the rotation that best aligns the
    /// orientations.
    pub rotation_median_deg: f64,
    /// A metric run's RMSE of the camera centres after the best rigid
    /// alignment alone (no scale); None for a run up to scale.
    pub ate_metric_m: Option<f64>,
}

/// Paths shorter than this (m) count as standing: no percent of them.
const MIN_PATH_M: f64 = 1e-3;

/// [`TrajectoryMetrics`] of `frames`; `metric`: whether the written poses
/// are in metres. Needs three frames whose centres are not collinear (two
/// cameras over two timesteps do).
pub fn trajectory_metrics(
    frames: &[TrajectoryFrame],
    metric: bool,
) -> Result<TrajectoryMetrics, MetricsError> {
    let written: Vec<Point3<f64>> = frames
        .iter()
        .map(|f| Point3::from(f.written.translation.vector))
        .collect();
    let truth: Vec<Point3<f64>> = frames
        .iter()
        .map(|f| Point3::from(f.truth.translation.vector))
        .collect();
    let truth_from_written = umeyama_sim3(&written, &truth, None)?;
    if !(truth_from_written.scale.is_finite() && truth_from_written.scale > 0.0) {
        return Err(MetricsError::InvalidInput {
            what: "trajectory alignment",
            why: "the written centres have no spread to scale",
        });
    }
    let rmse = |residuals: Vec<f64>| {
        (residuals.iter().map(|r| r * r).sum::<f64>() / residuals.len().max(1) as f64).sqrt()
    };
    let ate_m = rmse(
        written
            .iter()
            .zip(&truth)
            .map(|(w, t)| (truth_from_written.apply(w) - t).norm())
            .collect(),
    );
    let ate_metric_m = if metric {
        let rigid = umeyama_se3(&written, &truth, None)?;
        Some(rmse(
            written
                .iter()
                .zip(&truth)
                .map(|(w, t)| (rigid * w - t).norm())
                .collect(),
        ))
    } else {
        None
    };
    let offsets: Vec<UnitQuaternion<f64>> = frames
        .iter()
        .map(|f| f.truth.rotation * f.written.rotation.inverse())
        .collect();
    let turn = chordal_mean(&offsets, None)?;
    let rotation_median_deg = median(
        frames
            .iter()
            .map(|f| rotation_error_deg(&f.truth.rotation, &(turn * f.written.rotation))),
    )
    .unwrap_or(f64::NAN);
    let path_m = path_length(frames);
    Ok(TrajectoryMetrics {
        frames: frames.len(),
        path_m,
        ate_m,
        ate_percent: (path_m >= MIN_PATH_M).then(|| 100.0 * ate_m / path_m),
        length_ratio: metric.then(|| 1.0 / truth_from_written.scale),
        rotation_median_deg,
        ate_metric_m,
    })
}

/// The longest path of one camera's true centres in time order.
fn path_length(frames: &[TrajectoryFrame]) -> f64 {
    let mut by_camera: BTreeMap<usize, Vec<&TrajectoryFrame>> = BTreeMap::new();
    for frame in frames {
        by_camera.entry(frame.camera).or_default().push(frame);
    }
    by_camera
        .into_values()
        .map(|mut camera| {
            camera.sort_by_key(|f| f.timestamp_ns);
            camera
                .windows(2)
                .map(|pair| {
                    (pair[1].truth.translation.vector - pair[0].truth.translation.vector).norm()
                })
                .sum::<f64>()
        })
        .fold(0.0, f64::max)
}

/// The mean of each figure over logs (`length_ratio` and `ate_metric_m`
/// over the metric ones, `ate_percent` over those that moved); None without
/// logs.
pub fn mean_trajectory(logs: &[TrajectoryMetrics]) -> Option<TrajectoryMetrics> {
    if logs.is_empty() {
        return None;
    }
    let mean = |values: Vec<f64>| {
        (!values.is_empty()).then(|| values.iter().sum::<f64>() / values.len() as f64)
    };
    let all = |figure: fn(&TrajectoryMetrics) -> f64| {
        mean(logs.iter().map(figure).collect()).unwrap_or(f64::NAN)
    };
    Some(TrajectoryMetrics {
        frames: logs.iter().map(|m| m.frames).sum(),
        path_m: all(|m| m.path_m),
        ate_m: all(|m| m.ate_m),
        ate_percent: mean(logs.iter().filter_map(|m| m.ate_percent).collect()),
        length_ratio: mean(logs.iter().filter_map(|m| m.length_ratio).collect()),
        rotation_median_deg: all(|m| m.rotation_median_deg),
        ate_metric_m: mean(logs.iter().filter_map(|m| m.ate_metric_m).collect()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, Vector3};

    /// Two cameras 1.5 m apart on a rig driving a curve for 4 s at 10 Hz.
    fn curve() -> Vec<(usize, u64, Isometry3<f64>)> {
        let rig_from_cams = [
            Isometry3::translation(1.5, 0.0, 1.6),
            Isometry3::from_parts(
                Translation3::new(0.0, 0.75, 1.6),
                UnitQuaternion::from_euler_angles(0.0, 0.0, 1.2),
            ),
        ];
        let mut frames = Vec::new();
        for k in 0..40u64 {
            let t = k as f64 * 0.1;
            let heading = 0.1 * t;
            let world_from_rig = Isometry3::from_parts(
                Translation3::new(8.0 * t, 0.4 * t * t, 0.0),
                UnitQuaternion::from_euler_angles(0.0, 0.0, heading),
            );
            for (camera, rig_from_cam) in rig_from_cams.iter().enumerate() {
                frames.push((camera, k * 100_000_000, world_from_rig * rig_from_cam));
            }
        }
        frames
    }

    fn written_as(
        truth: &[(usize, u64, Isometry3<f64>)],
        written: impl Fn(&Isometry3<f64>) -> Isometry3<f64>,
    ) -> Vec<TrajectoryFrame> {
        truth
            .iter()
            .map(|(camera, timestamp_ns, pose)| TrajectoryFrame {
                camera: *camera,
                timestamp_ns: *timestamp_ns,
                written: written(pose),
                truth: *pose,
            })
            .collect()
    }

    #[test]
    fn the_truth_in_another_world_scores_zero() {
        let truth = curve();
        let other_world = Isometry3::from_parts(
            Translation3::new(-30.0, 4.0, 2.0),
            UnitQuaternion::from_euler_angles(0.1, -0.2, 2.5),
        );
        let metrics =
            trajectory_metrics(&written_as(&truth, |pose| other_world * pose), true).unwrap();
        assert_eq!(metrics.frames, 80);
        assert!(metrics.ate_m < 1e-9, "{metrics:?}");
        assert!(metrics.ate_metric_m.unwrap() < 1e-9, "{metrics:?}");
        assert!(
            (metrics.length_ratio.unwrap() - 1.0).abs() < 1e-9,
            "{metrics:?}"
        );
        assert!(metrics.rotation_median_deg < 1e-6, "{metrics:?}");
        // 8 m/s plus the sideways 0.8 t: a bit over 32 m in 3.9 s.
        assert!(
            metrics.path_m > 31.0 && metrics.path_m < 36.0,
            "{metrics:?}"
        );
    }

    #[test]
    fn a_trajectory_written_too_long_keeps_its_shape_but_misses_in_metres() {
        let truth = curve();
        let stretched = |pose: &Isometry3<f64>| {
            Isometry3::from_parts(
                Translation3::from(pose.translation.vector * 1.25),
                pose.rotation,
            )
        };
        let metrics = trajectory_metrics(&written_as(&truth, stretched), true).unwrap();
        assert!(
            (metrics.length_ratio.unwrap() - 1.25).abs() < 1e-9,
            "{metrics:?}"
        );
        assert!(metrics.ate_m < 1e-9, "{metrics:?}");
        // Over 32 m a quarter too long is metres off however it is laid.
        let metric = metrics.ate_metric_m.unwrap();
        assert!(metric > 1.0, "{metrics:?}");
        // A run up to scale has units of its own: no length, and no metric ATE.
        let up_to_scale = trajectory_metrics(&written_as(&truth, stretched), false).unwrap();
        assert_eq!(up_to_scale.ate_metric_m, None);
        assert_eq!(up_to_scale.length_ratio, None);
        assert!(up_to_scale.ate_m < 1e-9, "{up_to_scale:?}");
        // The mean length is the metric logs' alone.
        let mean = mean_trajectory(&[metrics, up_to_scale]).unwrap();
        assert_eq!(mean.length_ratio, metrics.length_ratio);
    }

    #[test]
    fn a_drift_shows_in_the_ate_and_in_percent_of_the_path() {
        let truth = curve();
        // The written trajectory curls sideways, 0.5 m at 10 m along x and 5 m at
        // 32 m: a bend, which no similarity takes out.
        let drifting = |pose: &Isometry3<f64>| {
            let c = pose.translation.vector;
            Isometry3::from_parts(
                Translation3::from(c + Vector3::new(0.0, 0.005 * c.x * c.x, 0.0)),
                pose.rotation,
            )
        };
        let metrics = trajectory_metrics(&written_as(&truth, drifting), true).unwrap();
        assert!(metrics.ate_m > 0.2, "{metrics:?}");
        let percent = metrics.ate_percent.unwrap();
        assert!((percent - 100.0 * metrics.ate_m / metrics.path_m).abs() < 1e-12);
        assert!(metrics.ate_metric_m.unwrap() >= metrics.ate_m - 1e-12);
        let mean = mean_trajectory(&[metrics, metrics]).unwrap();
        assert!((mean.ate_m - metrics.ate_m).abs() < 1e-12);
        assert_eq!(mean.frames, 160);
        assert_eq!(mean_trajectory(&[]), None);
    }

    #[test]
    fn a_heading_that_drifts_shows_in_the_rotation_error_and_one_turn_does_not() {
        let truth = curve();
        // One turn of every orientation is where the world is put: no error.
        let turned = |pose: &Isometry3<f64>| {
            UnitQuaternion::from_euler_angles(0.0, 0.0, 0.3) * pose.rotation
        };
        let frames = |rotation: &dyn Fn(usize, &Isometry3<f64>) -> UnitQuaternion<f64>| {
            truth
                .iter()
                .enumerate()
                .map(|(k, (camera, timestamp_ns, pose))| TrajectoryFrame {
                    camera: *camera,
                    timestamp_ns: *timestamp_ns,
                    written: Isometry3::from_parts(pose.translation, rotation(k, pose)),
                    truth: *pose,
                })
                .collect::<Vec<_>>()
        };
        let once = trajectory_metrics(&frames(&|_, pose| turned(pose)), true).unwrap();
        assert!(once.rotation_median_deg < 1e-6, "{once:?}");
        // The heading drifts by 0.1 degrees a timestep, 3.9 over the 40: after the best
        // common turn (the middle one) the median frame is about a quarter of that off.
        let drifting = |k: usize, pose: &Isometry3<f64>| {
            let drift = (k / 2) as f64 * 0.1f64.to_radians();
            UnitQuaternion::from_euler_angles(0.0, 0.0, drift) * pose.rotation
        };
        let drift = trajectory_metrics(&frames(&drifting), true).unwrap();
        assert!(
            drift.rotation_median_deg > 0.8 && drift.rotation_median_deg < 1.2,
            "{drift:?}"
        );
    }

    #[test]
    fn collinear_or_standing_centres_are_an_error_not_a_figure() {
        let truth: Vec<(usize, u64, Isometry3<f64>)> = (0..10)
            .map(|k| {
                (
                    0,
                    k * 100_000_000,
                    Isometry3::translation(k as f64, 0.0, 0.0),
                )
            })
            .collect();
        assert!(trajectory_metrics(&written_as(&truth, |pose| *pose), true).is_err());
        let standing: Vec<TrajectoryFrame> = written_as(&truth, |_| Isometry3::identity());
        assert!(trajectory_metrics(&standing, true).is_err());
    }
}
