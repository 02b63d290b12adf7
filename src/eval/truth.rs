//! Ground truth of a log for evaluation and training: ego trajectory,
//! extrinsics, intrinsics, the rig (reference camera) frame, and the lidar
//! scans placed in the world.

use std::path::Path;

use nalgebra::{Isometry3, Point3};

use super::run::EvalError;
use crate::camera::Intrinsics;
use crate::log::{interpolate_pose, LogInfo, LogReader, TimedPose};
use crate::rig::reference_camera;

/// Ground truth of one log.
#[derive(Debug, Clone)]
pub struct GroundTruth {
    pub ego: Vec<TimedPose>,
    pub base_from_cam: Vec<Isometry3<f64>>,
    pub intrinsics: Vec<Option<Intrinsics>>,
    /// Ground-truth rig_from_cam (rig = reference camera).
    pub rig_from_cam: Vec<Isometry3<f64>>,
    /// Lidar scans in the world: (stamp, points).
    pub lidar_world: Vec<(u64, Vec<Point3<f64>>)>,
}

impl GroundTruth {
    /// Reads a log's ground truth; also returns the log's scan and notes
    /// (e.g. point clouds that could not be placed in the world).
    pub fn load(path: &Path) -> Result<(GroundTruth, LogInfo, Vec<String>), EvalError> {
        let reader = LogReader::open(path)?;
        let info = reader.info.clone();
        let mut notes = Vec::new();
        if info.ego_trajectory.is_empty() {
            return Err(EvalError::Input(format!(
                "{}: no ground-truth ego poses (a dynamic transform to the rig's base frame); eval and training need ground truth",
                path.display()
            )));
        }
        let mut base_from_cam = Vec::new();
        for camera in &info.cameras {
            base_from_cam.push(camera.base_from_cam.ok_or_else(|| {
                EvalError::Input(format!(
                    "{}: camera {} has no extrinsics; eval and training need ground-truth extrinsics",
                    path.display(),
                    camera.name
                ))
            })?);
        }
        let reference = reference_camera(&info.cameras);
        let base_from_ref = base_from_cam[reference];
        let rig_from_cam = base_from_cam
            .iter()
            .map(|b| base_from_ref.inverse() * b)
            .collect();
        let base_frame = info.cameras.iter().find_map(|c| c.base_frame.clone());
        let mut lidar_world = Vec::new();
        let clouds = reader.point_clouds()?;
        let mut skipped = 0usize;
        for cloud in clouds {
            let world_from_sensor = match info.transforms.static_root_from(&cloud.frame_id) {
                Some((root, base_from_sensor)) if Some(&root) == base_frame.as_ref() => {
                    interpolate_pose(&info.ego_trajectory, cloud.stamp_ns)
                        .map(|world_from_base| world_from_base * base_from_sensor)
                }
                _ if Some(&cloud.frame_id) == info.world_frame.as_ref() => {
                    Some(Isometry3::identity())
                }
                _ if Some(&cloud.frame_id) == base_frame.as_ref() => {
                    interpolate_pose(&info.ego_trajectory, cloud.stamp_ns)
                }
                _ => None,
            };
            let Some(world_from_sensor) = world_from_sensor else {
                skipped += 1;
                continue;
            };
            let points = cloud
                .points
                .iter()
                .map(|p| world_from_sensor * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64))
                .collect();
            lidar_world.push((cloud.stamp_ns, points));
        }
        if skipped > 0 {
            notes.push(format!(
                "{}: {skipped} point clouds could not be placed in the world (frame not linked to the ego pose)",
                path.display()
            ));
        }
        Ok((
            GroundTruth {
                ego: info.ego_trajectory.clone(),
                base_from_cam,
                intrinsics: info.cameras.iter().map(|c| c.intrinsics.clone()).collect(),
                rig_from_cam,
                lidar_world,
            },
            info,
            notes,
        ))
    }

    pub fn world_from_base(&self, t_ns: u64) -> Option<Isometry3<f64>> {
        interpolate_pose(&self.ego, t_ns)
    }

    pub fn world_from_cam(&self, camera: usize, t_ns: u64) -> Option<Isometry3<f64>> {
        Some(self.world_from_base(t_ns)? * self.base_from_cam.get(camera)?)
    }
}
