//! `rig3r inspect`: a summary of a drive log for people and machines.

use std::fmt;

use serde::Serialize;

use super::LogInfo;

#[derive(Debug, Serialize)]
pub struct CameraReport {
    pub name: String,
    pub topic: String,
    pub frame_id: String,
    pub width: u32,
    pub height: u32,
    pub frames: u64,
    pub rate_hz: Option<f64>,
    pub calibration: bool,
    pub calibration_topic: Option<String>,
    pub fx: Option<f64>,
    pub fy: Option<f64>,
    pub extrinsics: bool,
    pub base_frame: Option<String>,
    /// base_from_cam translation (m).
    pub position_m: Option<[f64; 3]>,
}

#[derive(Debug, Serialize)]
pub struct ChannelReport {
    pub topic: String,
    pub schema: String,
    pub encoding: String,
    pub messages: u64,
}

#[derive(Debug, Serialize)]
pub struct InspectReport {
    pub path: String,
    pub bytes: u64,
    pub summary_section: bool,
    pub messages: u64,
    pub duration_s: f64,
    pub channels: Vec<ChannelReport>,
    pub cameras: Vec<CameraReport>,
    pub max_camera_skew_ms: Option<f64>,
    pub ground_truth_ego_poses: usize,
    pub world_frame: Option<String>,
    pub ground_truth_point_clouds: Vec<super::PointCloudChannel>,
    pub warnings: Vec<String>,
}

impl From<&LogInfo> for InspectReport {
    fn from(info: &LogInfo) -> Self {
        InspectReport {
            path: info.path.display().to_string(),
            bytes: info.file_bytes,
            summary_section: info.has_summary,
            messages: info.total_messages,
            duration_s: info.duration_s(),
            channels: info
                .channels
                .iter()
                .map(|c| ChannelReport {
                    topic: c.topic.clone(),
                    schema: c.schema_name.clone(),
                    encoding: c.message_encoding.clone(),
                    messages: c.message_count,
                })
                .collect(),
            cameras: info
                .cameras
                .iter()
                .map(|c| CameraReport {
                    name: c.name.clone(),
                    topic: c.topic.clone(),
                    frame_id: c.frame_id.clone(),
                    width: c.width,
                    height: c.height,
                    frames: c.frame_count,
                    rate_hz: c.rate_hz(),
                    calibration: c.intrinsics.is_some(),
                    calibration_topic: c.calibration_topic.clone(),
                    fx: c.intrinsics.as_ref().map(|k| k.fx),
                    fy: c.intrinsics.as_ref().map(|k| k.fy),
                    extrinsics: c.base_from_cam.is_some(),
                    base_frame: c.base_frame.clone(),
                    position_m: c.base_from_cam.map(|p| {
                        let t = p.translation.vector;
                        [t.x, t.y, t.z]
                    }),
                })
                .collect(),
            max_camera_skew_ms: info.max_camera_skew_ns().map(|ns| ns as f64 * 1e-6),
            ground_truth_ego_poses: info.ego_trajectory.len(),
            world_frame: info.world_frame.clone(),
            ground_truth_point_clouds: info.point_clouds.clone(),
            warnings: info.warnings.clone(),
        }
    }
}

fn yes_no(b: bool) -> &'static str {
    if b {
        "yes"
    } else {
        "no"
    }
}

impl fmt::Display for InspectReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "{}: {:.1} MB, {} messages, {:.2} s, summary section: {}",
            self.path,
            self.bytes as f64 / 1e6,
            self.messages,
            self.duration_s,
            yes_no(self.summary_section)
        )?;
        writeln!(f, "\nchannels:")?;
        for c in &self.channels {
            let schema = if c.schema.is_empty() {
                "(no schema)"
            } else {
                &c.schema
            };
            writeln!(
                f,
                "  {:<36} {:<34} {:<9} {:>7} msgs",
                c.topic, schema, c.encoding, c.messages
            )?;
        }
        writeln!(f, "\ncameras: {}", self.cameras.len())?;
        for c in &self.cameras {
            let rate = c
                .rate_hz
                .map(|r| format!("{r:.1} Hz"))
                .unwrap_or_else(|| "-".into());
            let calibration = match (c.fx, c.fy) {
                (Some(fx), Some(fy)) => format!("yes (fx {fx:.1}, fy {fy:.1})"),
                _ => "no".into(),
            };
            let extrinsics = match c.position_m {
                Some(p) => format!(
                    "yes ({} from cam at [{:.2}, {:.2}, {:.2}] m)",
                    c.base_frame.as_deref().unwrap_or("?"),
                    p[0],
                    p[1],
                    p[2]
                ),
                None => "no".into(),
            };
            writeln!(f, "  {:<18} {:<30} {}x{} {:>5} frames {:>8}  calibration: {calibration}  extrinsics: {extrinsics}", c.name, c.topic, c.width, c.height, c.frames, rate)?;
        }
        match self.max_camera_skew_ms {
            Some(ms) => writeln!(f, "max timestamp skew between cameras: {ms:.2} ms")?,
            None => writeln!(
                f,
                "max timestamp skew between cameras: - (fewer than two cameras)"
            )?,
        }
        let gt_points: u64 = self
            .ground_truth_point_clouds
            .iter()
            .map(|c| c.clouds)
            .sum();
        writeln!(
            f,
            "ground truth: ego poses {} ({}), point clouds {}",
            if self.ground_truth_ego_poses > 0 {
                format!("yes, {}", self.ground_truth_ego_poses)
            } else {
                "no".into()
            },
            self.world_frame
                .as_deref()
                .map(|w| format!("frame {w}"))
                .unwrap_or_else(|| "-".into()),
            if gt_points > 0 {
                format!(
                    "yes, {gt_points} on {}",
                    self.ground_truth_point_clouds
                        .iter()
                        .map(|c| c.topic.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            } else {
                "no".into()
            }
        )?;
        if !self.warnings.is_empty() {
            writeln!(f, "\nwarnings:")?;
            for w in &self.warnings {
                writeln!(f, "  {w}")?;
            }
        }
        Ok(())
    }
}
