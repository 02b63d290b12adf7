//! Which metadata fields go to the model, and the rig geometry behind the
//! rig raymaps (paper §3.2-3.3, appendix D).

use std::fmt;
use std::str::FromStr;

use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

use super::RigError;
use crate::camera::Intrinsics;
use crate::geometry::raymap::Raymap;
use crate::log::CameraStream;

/// One optional metadata field of the model (the frame index is always on).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum MetadataField {
    /// Camera id: the camera's index in `LogInfo::cameras`.
    Cam,
    /// Seconds since the window's first timestep.
    Time,
    /// Rig raymap from the calibration.
    Rig,
}

impl MetadataField {
    pub const ALL: [MetadataField; 3] =
        [MetadataField::Cam, MetadataField::Time, MetadataField::Rig];

    pub fn name(self) -> &'static str {
        match self {
            MetadataField::Cam => "cam",
            MetadataField::Time => "time",
            MetadataField::Rig => "rig",
        }
    }
}

impl FromStr for MetadataField {
    type Err = RigError;
    fn from_str(s: &str) -> Result<Self, RigError> {
        match s.trim().to_ascii_lowercase().as_str() {
            "cam" | "camera" => Ok(MetadataField::Cam),
            "time" => Ok(MetadataField::Time),
            "rig" => Ok(MetadataField::Rig),
            _ => Err(RigError::MetadataSelection {
                given: s.to_string(),
                why: format!(
                    "unknown metadata field {:?}; use \"all\", \"none\" or a comma list of cam, time, rig",
                    s.trim()
                ),
            }),
        }
    }
}

/// The metadata fields given to the model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct MetadataSelection {
    pub cam: bool,
    pub time: bool,
    pub rig: bool,
}

impl MetadataSelection {
    pub const ALL: MetadataSelection = MetadataSelection {
        cam: true,
        time: true,
        rig: true,
    };
    pub const NONE: MetadataSelection = MetadataSelection {
        cam: false,
        time: false,
        rig: false,
    };

    pub fn contains(&self, field: MetadataField) -> bool {
        match field {
            MetadataField::Cam => self.cam,
            MetadataField::Time => self.time,
            MetadataField::Rig => self.rig,
        }
    }

    pub fn with(mut self, field: MetadataField) -> Self {
        match field {
            MetadataField::Cam => self.cam = true,
            MetadataField::Time => self.time = true,
            MetadataField::Rig => self.rig = true,
        }
        self
    }

    /// Default for a log: `all` when every camera has intrinsics and a pose
    /// in the rig, `none` otherwise; with the reason in words.
    pub fn default_for(cameras: &[CameraStream], reference: usize) -> (MetadataSelection, String) {
        match rig_problem(cameras, reference) {
            None => (
                MetadataSelection::ALL,
                format!(
                    "metadata all: calibration and extrinsics found for all {} cameras",
                    cameras.len()
                ),
            ),
            Some(problem) => (
                MetadataSelection::NONE,
                format!("metadata none (unstructured): {problem}"),
            ),
        }
    }

    /// Error when `rig` is selected but some camera lacks calibration or
    /// extrinsics; the error names the camera.
    pub fn check(&self, cameras: &[CameraStream], reference: usize) -> Result<(), RigError> {
        if !self.rig {
            return Ok(());
        }
        match rig_problem(cameras, reference) {
            None => Ok(()),
            Some(problem) => Err(RigError::RigMetadataUnavailable { problem }),
        }
    }
}

impl FromStr for MetadataSelection {
    type Err = RigError;
    fn from_str(s: &str) -> Result<Self, RigError> {
        let trimmed = s.trim().to_ascii_lowercase();
        match trimmed.as_str() {
            "all" => return Ok(MetadataSelection::ALL),
            "none" => return Ok(MetadataSelection::NONE),
            "" => {
                return Err(RigError::MetadataSelection {
                    given: s.to_string(),
                    why: "empty metadata selection; use \"all\", \"none\" or a comma list of cam, time, rig".into(),
                })
            }
            _ => {}
        }
        let mut selection = MetadataSelection::NONE;
        for part in trimmed.split(',') {
            if part.trim().is_empty() {
                return Err(RigError::MetadataSelection {
                    given: s.to_string(),
                    why: "empty entry in the comma list (fields are cam, time, rig)".into(),
                });
            }
            if matches!(part.trim(), "all" | "none") {
                return Err(RigError::MetadataSelection {
                    given: s.to_string(),
                    why: format!("{:?} cannot be combined with other fields", part.trim()),
                });
            }
            selection = selection.with(part.parse()?);
        }
        Ok(selection)
    }
}

impl fmt::Display for MetadataSelection {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let on: Vec<&str> = MetadataField::ALL
            .iter()
            .filter(|field| self.contains(**field))
            .map(|field| field.name())
            .collect();
        match on.len() {
            0 => write!(f, "none"),
            3 => write!(f, "all"),
            _ => write!(f, "{}", on.join(",")),
        }
    }
}

/// The default metadata selection for a log and why (see
/// [`MetadataSelection::default_for`]).
pub fn default_metadata(cameras: &[CameraStream], reference: usize) -> (MetadataSelection, String) {
    MetadataSelection::default_for(cameras, reference)
}

/// Pose of `camera` in the rig frame (the reference camera's frame), metric.
/// The reference itself is the identity even without extrinsics.
pub fn ref_from_cam(
    cameras: &[CameraStream],
    reference: usize,
    camera: usize,
) -> Option<Isometry3<f64>> {
    if camera == reference {
        return Some(Isometry3::identity());
    }
    let (reference_stream, stream) = (cameras.get(reference)?, cameras.get(camera)?);
    if reference_stream.base_frame != stream.base_frame {
        return None;
    }
    Some(reference_stream.base_from_cam?.inverse() * stream.base_from_cam?)
}

/// Why the rig metadata cannot be built, naming the first camera lacking
/// something; None when every camera has it.
fn rig_problem(cameras: &[CameraStream], reference: usize) -> Option<String> {
    if cameras.is_empty() {
        return Some("the log has no cameras".into());
    }
    let reference_name = cameras.get(reference).map_or("?", |c| c.name.as_str());
    for (index, camera) in cameras.iter().enumerate() {
        if camera.intrinsics.is_none() {
            return Some(format!(
                "camera {} ({}) has no calibration (intrinsics)",
                camera.name, camera.topic
            ));
        }
        if index == reference {
            continue;
        }
        if camera.base_from_cam.is_none() {
            return Some(format!(
                "camera {} ({}) has no extrinsics (no static transform from frame {:?} to the rig)",
                camera.name, camera.topic, camera.frame_id
            ));
        }
        if cameras[reference].base_from_cam.is_none() {
            return Some(format!(
                "reference camera {reference_name} has no extrinsics, so camera {} cannot be placed in the rig",
                camera.name
            ));
        }
        if camera.base_frame != cameras[reference].base_frame {
            return Some(format!(
                "camera {} is mounted on frame {:?} but the reference camera {reference_name} on {:?}",
                camera.name, camera.base_frame, cameras[reference].base_frame
            ));
        }
    }
    None
}

/// The rig's camera poses in the rig frame, metric and normalized.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RigGeometry {
    pub reference: usize,
    /// Metres per normalized unit: the mean distance of the other cameras
    /// from the reference camera (1 when there are none or all coincide).
    /// Multiply normalized positions by it to get metres.
    pub scale_m_per_unit: f64,
    /// Per camera, metric `ref_from_cam`; None without extrinsics.
    pub ref_from_cam: Vec<Option<Isometry3<f64>>>,
    /// Per camera, `ref_from_cam` with the translation divided by the scale.
    pub ref_from_cam_normalized: Vec<Option<Isometry3<f64>>>,
}

/// Mean distances below this (metres) count as all cameras at one position.
const COINCIDENT_M: f64 = 1e-9;

impl RigGeometry {
    pub fn from_cameras(cameras: &[CameraStream], reference: usize) -> RigGeometry {
        let ref_from_cam: Vec<Option<Isometry3<f64>>> = (0..cameras.len())
            .map(|camera| ref_from_cam(cameras, reference, camera))
            .collect();
        // Appendix D: mean distance of the rig's (other) cameras from the
        // reference is 1. The reference's own zero distance is left out.
        let distances: Vec<f64> = ref_from_cam
            .iter()
            .enumerate()
            .filter(|(camera, _)| *camera != reference)
            .filter_map(|(_, pose)| pose.map(|p| p.translation.vector.norm()))
            .collect();
        let mean = distances.iter().sum::<f64>() / distances.len().max(1) as f64;
        let scale_m_per_unit = if mean > COINCIDENT_M { mean } else { 1.0 };
        let ref_from_cam_normalized = ref_from_cam
            .iter()
            .map(|pose| {
                pose.map(|mut p| {
                    p.translation.vector /= scale_m_per_unit;
                    p
                })
            })
            .collect();
        RigGeometry {
            reference,
            scale_m_per_unit,
            ref_from_cam,
            ref_from_cam_normalized,
        }
    }

    /// Rig raymap (H×W×6 f32) of `camera` with the given model-image
    /// intrinsics, in normalized rig units; None without extrinsics.
    pub fn rig_raymap(&self, camera: usize, model_intrinsics: &Intrinsics) -> Option<Vec<f32>> {
        let pose = self.ref_from_cam_normalized.get(camera)?.as_ref()?;
        Some(Raymap::from_camera(model_intrinsics, pose).to_f32())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::sync::tests::camera;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    fn calibrated(name: &str, base_from_cam: Isometry3<f64>) -> CameraStream {
        CameraStream {
            intrinsics: Some(Intrinsics::centered(8, 8, 6.0, 6.0)),
            base_frame: Some("base_link".into()),
            base_from_cam: Some(base_from_cam),
            ..camera(name, vec![0, 100])
        }
    }

    fn pose(x: f64, y: f64, z: f64, yaw: f64) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(x, y, z),
            UnitQuaternion::from_axis_angle(&Vector3::y_axis(), yaw),
        )
    }

    #[test]
    fn parses_selections() {
        assert_eq!(
            "all".parse::<MetadataSelection>().ok(),
            Some(MetadataSelection::ALL)
        );
        assert_eq!(
            " None ".parse::<MetadataSelection>().ok(),
            Some(MetadataSelection::NONE)
        );
        assert_eq!(
            "cam,rig".parse::<MetadataSelection>().ok(),
            Some(MetadataSelection {
                cam: true,
                time: false,
                rig: true
            })
        );
        assert_eq!(
            "time, cam".parse::<MetadataSelection>().ok(),
            Some(MetadataSelection {
                cam: true,
                time: true,
                rig: false
            })
        );
        for bad in ["", "cam,,rig", "cam,lidar", "all,rig", "foo"] {
            let error = bad.parse::<MetadataSelection>().expect_err(bad).to_string();
            assert!(
                error.contains("cam, time, rig") || error.contains("combined"),
                "{bad}: {error}"
            );
        }
        assert!("cam,lidar"
            .parse::<MetadataSelection>()
            .expect_err("lidar")
            .to_string()
            .contains("lidar"));
        for text in ["all", "none", "cam,time", "rig"] {
            let parsed: MetadataSelection = text.parse().expect("parse");
            assert_eq!(parsed.to_string(), text);
        }
    }

    #[test]
    fn default_needs_calibration_and_extrinsics_everywhere() {
        let mut cameras = vec![
            calibrated("front", pose(1.5, 0.0, 0.0, 0.0)),
            calibrated("left", pose(1.0, 0.5, 0.0, 1.0)),
        ];
        let (selection, reason) = MetadataSelection::default_for(&cameras, 0);
        assert_eq!(selection, MetadataSelection::ALL);
        assert!(reason.contains("all 2 cameras"), "{reason}");
        assert!(MetadataSelection::ALL.check(&cameras, 0).is_ok());

        cameras[1].base_from_cam = None;
        let (selection, reason) = MetadataSelection::default_for(&cameras, 0);
        assert_eq!(selection, MetadataSelection::NONE);
        assert!(
            reason.contains("left") && reason.contains("extrinsics"),
            "{reason}"
        );
        let error = MetadataSelection::ALL.check(&cameras, 0).expect_err("rig");
        assert!(error.to_string().contains("left"), "{error}");
        // Without rig, nothing is required.
        assert!("cam,time"
            .parse::<MetadataSelection>()
            .expect("parse")
            .check(&cameras, 0)
            .is_ok());

        cameras[1] = calibrated("left", pose(1.0, 0.5, 0.0, 1.0));
        cameras[0].intrinsics = None;
        let error = MetadataSelection::ALL.check(&cameras, 0).expect_err("rig");
        assert!(error.to_string().contains("front") && error.to_string().contains("calibration"));

        // One camera: intrinsics suffice, the rig frame is its own frame.
        let mono = vec![CameraStream {
            base_from_cam: None,
            ..calibrated("front", Isometry3::identity())
        }];
        assert_eq!(
            MetadataSelection::default_for(&mono, 0).0,
            MetadataSelection::ALL
        );
    }

    #[test]
    fn rig_positions_are_normalized_to_mean_distance_one() {
        let base_from_front = pose(1.5, 0.2, 1.0, 0.3);
        let cameras = vec![
            calibrated("front", base_from_front),
            calibrated("left", base_from_front * pose(2.0, 0.0, 0.0, 1.2)),
            calibrated("rear", base_from_front * pose(0.0, 0.0, -4.0, 3.1)),
        ];
        let rig = RigGeometry::from_cameras(&cameras, 0);
        assert!((rig.scale_m_per_unit - 3.0).abs() < 1e-12);
        let distances: Vec<f64> = rig.ref_from_cam_normalized[1..]
            .iter()
            .map(|p| p.expect("pose").translation.vector.norm())
            .collect();
        let mean = distances.iter().sum::<f64>() / distances.len() as f64;
        assert!((mean - 1.0).abs() < 1e-12);
        let front = rig.ref_from_cam_normalized[0].expect("reference");
        assert!(front.translation.vector.norm() < 1e-12 && front.rotation.angle() < 1e-12);
        // Metric pose: the relative mounting, rotation kept.
        let left = rig.ref_from_cam[1].expect("left");
        assert!((left.translation.vector - Vector3::new(2.0, 0.0, 0.0)).norm() < 1e-12);
        assert!((left.rotation.angle() - 1.2).abs() < 1e-12);

        // The rig raymap is the raymap of the normalized pose.
        let model = Intrinsics::centered(8, 8, 6.0, 6.0);
        let expected = Raymap::from_camera(&model, &rig.ref_from_cam_normalized[2].expect("rear"));
        assert_eq!(rig.rig_raymap(2, &model), Some(expected.to_f32()));
        // The camera centre channel is the normalized position (4 m / 3).
        let raymap = rig.rig_raymap(2, &model).expect("raymap");
        assert!((raymap[5] as f64 + 4.0 / 3.0).abs() < 1e-6);
    }

    #[test]
    fn mono_and_coincident_rigs() {
        let mono = vec![calibrated("front", pose(2.0, 1.0, 1.0, 0.5))];
        let rig = RigGeometry::from_cameras(&mono, 0);
        assert_eq!(rig.scale_m_per_unit, 1.0);
        let model = Intrinsics::centered(8, 8, 6.0, 6.0);
        assert_eq!(
            rig.rig_raymap(0, &model),
            Some(Raymap::identity(&model).to_f32())
        );

        let same_place = vec![
            calibrated("front", pose(1.0, 0.0, 0.0, 0.0)),
            calibrated("front_wide", pose(1.0, 0.0, 0.0, 0.4)),
        ];
        let rig = RigGeometry::from_cameras(&same_place, 0);
        assert_eq!(rig.scale_m_per_unit, 1.0);
        assert!(
            rig.ref_from_cam_normalized[1]
                .expect("pose")
                .translation
                .vector
                .norm()
                < 1e-12
        );
    }
}
