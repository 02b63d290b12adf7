//! Output: the input log copied through unchanged, plus Rig3R's results as
//! new `/rig3r/` channels in Foxglove protobuf schemas, which both Foxglove
//! and Rerun's MCAP loader decode (DESIGN.md, "Output channels").
//!
//! Channels and frames (`<cam>` is the camera name, sanitised to
//! `[A-Za-z0-9_-]`):
//!
//! | topic | schema | frame_id | Rerun |
//! |---|---|---|---|
//! | `/rig3r/tf` | foxglove.FrameTransforms | `rig3r_world` → `rig3r_rig`, `rig3r_world` → `rig3r_<cam>` | Transform3D |
//! | `/rig3r/trajectory` | foxglove.PosesInFrame | `rig3r_world` | InstancePoses3D |
//! | `/rig3r/<cam>/points` | foxglove.PointCloud | `rig3r_<cam>` | Points3D with colours |
//! | `/rig3r/<cam>/calibration` | foxglove.CameraCalibration | `rig3r_<cam>` | Pinhole |
//! | `/rig3r/discovered_rig` | foxglove.FrameTransforms | `rig3r_rig` → `rig3r-discovered-<id>` | Transform3D |
//!
//! `/rig3r/discovered_rig` exists only when rig discovery ran: one message at
//! the first rig pose, the discovered cameras in metres when the run is
//! metric, else in rig units (the scale of the rig, not of the trajectory).
//!
//! The point cloud and the calibration of a camera share its frame_id, since
//! Rerun ties a calibration to data only through an identical frame_id.
//!
//! Camera frames: when an [`OutputCamera`] carries `rig_from_cam`, its frame
//! hangs under `rig3r_rig` with that fixed transform, so the viewer places the
//! camera with the rig pose (from [`OutputWriter::write_rig_pose`]) at the
//! frame's time. Without it, the frame hangs directly under `rig3r_world` with
//! each frame's own `world_from_cam`, which is exact per frame. The transform
//! is written with every frame, so any point in time finds one.
//!
//! The input is copied in [`OutputWriter::create`] and the results are
//! appended after it, so the data section is not in log-time order; MCAP
//! allows this and indexed readers (Foxglove, Rerun) order by log time.

mod copy;
mod encode;
pub mod filter;
#[cfg(feature = "rerun")]
pub mod rrd;
#[cfg(test)]
mod tests;

use std::collections::{BTreeMap, BTreeSet};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use nalgebra::Isometry3;

use crate::camera::Intrinsics;
use crate::log::write::{foxglove_schema, MessageType, TransformRecord, TypedWriter};
use crate::log::WireEncoding;
use crate::util::atomic_file::AtomicFile;

pub use copy::CopyStats;
use encode::Trajectory;
pub use filter::ConfidenceFilter;

/// Root frame of the results; unrelated to any world frame of the input.
pub const WORLD_FRAME: &str = "rig3r_world";
/// Frame of the rig, child of [`WORLD_FRAME`].
pub const RIG_FRAME: &str = "rig3r_rig";
/// Topic prefix of every channel we add.
pub const TOPIC_PREFIX: &str = "/rig3r/";
pub const TF_TOPIC: &str = "/rig3r/tf";
/// Rig discovery's cameras (`--metadata none`), one FrameTransforms message.
pub const DISCOVERED_RIG_TOPIC: &str = "/rig3r/discovered_rig";
pub const TRAJECTORY_TOPIC: &str = "/rig3r/trajectory";
/// Most poses in one trajectory message; longer trajectories are thinned so
/// that both memory and the output size stay bounded on long logs.
pub const TRAJECTORY_MAX_POSES: usize = 512;

/// Errors of writing the output log.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    /// Creating the output, including the refusal to overwrite the input.
    #[error("cannot write output {path}: {source}")]
    Create {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: cannot copy the input log: {detail}")]
    Input { path: PathBuf, detail: String },
    #[error("writing {path}: {source}")]
    Mcap {
        path: PathBuf,
        source: mcap::McapError,
    },
    #[error("bad camera list: {0}")]
    Cameras(String),
    #[error("bad frame for camera {camera} at {timestamp_ns} ns: {what}")]
    Frame {
        camera: usize,
        timestamp_ns: u64,
        what: String,
    },
    #[error("bad rig pose at {timestamp_ns} ns: {what}")]
    Pose { timestamp_ns: u64, what: String },
}

/// A camera of the output.
#[derive(Debug, Clone)]
pub struct OutputCamera {
    /// Short camera name, e.g. "front"; names the topics and the frame.
    pub name: String,
    /// The input camera's frame id (recorded in the `rig3r.output` metadata).
    pub frame_id: String,
    /// Fixed mounting on the rig, when known: the camera frame is then a child
    /// of `rig3r_rig` instead of `rig3r_world`.
    pub rig_from_cam: Option<Isometry3<f64>>,
}

impl OutputCamera {
    /// A camera placed under the world frame with each frame's pose.
    pub fn new(name: impl Into<String>, frame_id: impl Into<String>) -> Self {
        OutputCamera {
            name: name.into(),
            frame_id: frame_id.into(),
            rig_from_cam: None,
        }
    }

    /// Place the camera under the rig frame with a fixed mounting.
    pub fn with_rig_from_cam(mut self, rig_from_cam: Isometry3<f64>) -> Self {
        self.rig_from_cam = Some(rig_from_cam);
        self
    }
}

/// One camera's reconstruction at one time.
#[derive(Debug, Clone)]
pub struct OutputFrame {
    /// Index into the cameras given to [`OutputWriter::create`].
    pub camera: usize,
    pub timestamp_ns: u64,
    pub world_from_cam: Isometry3<f64>,
    /// At the source image size.
    pub intrinsics: Intrinsics,
    /// Points in the camera frame.
    pub points_cam: Vec<[f32; 3]>,
    pub colors: Vec<[u8; 3]>,
    pub confidence: Vec<f32>,
}

/// The rig's pose at one time.
#[derive(Debug, Clone, Copy)]
pub struct RigPose {
    pub timestamp_ns: u64,
    pub world_from_rig: Isometry3<f64>,
}

/// Channel ids and names of one output camera.
struct CameraChannels {
    camera: OutputCamera,
    frame: String,
    points_topic: String,
    calibration_topic: String,
    points: u16,
    calibration: u16,
}

/// What has been written so far.
#[derive(Debug, Clone, Default)]
pub struct OutputStats {
    pub copied: CopyStats,
    pub rig_poses: u64,
    pub frames: u64,
    pub points: u64,
    /// Points dropped for low confidence or non-finite values.
    pub points_dropped: u64,
    pub trajectory_messages: u64,
}

/// Streams the output log into a temporary file beside `output`; `finish`
/// renames it into place. Dropping it without `finish` removes the file.
pub struct OutputWriter {
    writer: TypedWriter<BufWriter<File>>,
    atomic: AtomicFile,
    output: PathBuf,
    cameras: Vec<CameraChannels>,
    tf: u16,
    trajectory_channel: u16,
    trajectory: Trajectory,
    point_filter: ConfidenceFilter,
    stats: OutputStats,
    warnings: Vec<String>,
    /// Log time of the first rig pose: where the discovered rig is written.
    first_rig_pose_ns: Option<u64>,
    discovered_rig_written: bool,
}

/// Camera names become topic and frame names: keep them to safe characters.
pub fn sanitize_name(name: &str) -> String {
    let clean: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '_' || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect();
    if clean.is_empty() {
        "camera".into()
    } else {
        clean
    }
}

/// Frame id of a camera in the output, e.g. "rig3r_front".
pub fn camera_frame(name: &str) -> String {
    format!("rig3r_{}", sanitize_name(name))
}

/// Frame id of rig discovery's camera `id`, e.g. "rig3r-discovered-2" (a hyphen
/// after "rig3r", so that no camera name gives the same frame).
pub fn discovered_frame(id: usize) -> String {
    format!("rig3r-discovered-{id}")
}

impl OutputWriter {
    /// Copy every input message (same channel ids, topics, schemas, encodings,
    /// channel metadata, log/publish times, sequence numbers and bytes), the
    /// input's metadata records and attachments into a new file beside
    /// `output`, and register the `/rig3r/` channels. Input channels already
    /// under `/rig3r/` (an earlier run's output) are left out, so results never
    /// mix. Refuses `output` equal to `input`.
    pub fn create(
        input: &Path,
        output: &Path,
        cameras: Vec<OutputCamera>,
        point_filter: ConfidenceFilter,
    ) -> Result<Self, OutputError> {
        let mut seen = BTreeSet::new();
        for camera in &cameras {
            if !seen.insert(sanitize_name(&camera.name)) {
                return Err(OutputError::Cameras(format!(
                    "two cameras named {:?} (after sanitising)",
                    camera.name
                )));
            }
        }
        let (atomic, file) =
            AtomicFile::create(output, &[input]).map_err(|source| OutputError::Create {
                path: output.to_path_buf(),
                source,
            })?;
        let mcap_error = |source| OutputError::Mcap {
            path: output.to_path_buf(),
            source,
        };
        // Protobuf only picks the profile (""), which fits a file of mixed encodings.
        let mut writer = TypedWriter::new(file, WireEncoding::Protobuf).map_err(mcap_error)?;
        let mut warnings = Vec::new();
        let copied = copy::copy_input(input, &mut writer.mcap, &mut warnings)?;

        // Registered after the copy so that the input's channel ids stay free.
        let tf = writer
            .channel(TF_TOPIC, MessageType::Transforms)
            .map_err(mcap_error)?;
        let trajectory_channel = {
            let schema = foxglove_schema::<foxglove::messages::PosesInFrame>();
            let schema_id = writer
                .mcap
                .add_schema(&schema.0, "protobuf", &schema.1)
                .map_err(mcap_error)?;
            writer
                .mcap
                .add_channel(schema_id, TRAJECTORY_TOPIC, "protobuf", &BTreeMap::new())
                .map_err(mcap_error)?
        };
        let mut channels = Vec::with_capacity(cameras.len());
        for camera in cameras {
            let name = sanitize_name(&camera.name);
            let points_topic = format!("{TOPIC_PREFIX}{name}/points");
            let calibration_topic = format!("{TOPIC_PREFIX}{name}/calibration");
            let points = writer
                .channel(&points_topic, MessageType::PointCloud)
                .map_err(mcap_error)?;
            let calibration = writer
                .channel(&calibration_topic, MessageType::Calibration)
                .map_err(mcap_error)?;
            channels.push(CameraChannels {
                frame: camera_frame(&camera.name),
                camera,
                points_topic,
                calibration_topic,
                points,
                calibration,
            });
        }
        Ok(OutputWriter {
            writer,
            atomic,
            output: output.to_path_buf(),
            cameras: channels,
            tf,
            trajectory_channel,
            trajectory: Trajectory::new(TRAJECTORY_MAX_POSES),
            point_filter,
            stats: OutputStats {
                copied,
                ..Default::default()
            },
            warnings,
            first_rig_pose_ns: None,
            discovered_rig_written: false,
        })
    }

    /// Problems met while copying the input (e.g. a damaged tail), each once.
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }

    pub fn stats(&self) -> &OutputStats {
        &self.stats
    }

    fn mcap_error(&self, source: mcap::McapError) -> OutputError {
        OutputError::Mcap {
            path: self.output.clone(),
            source,
        }
    }

    /// Write world_from_rig as a `rig3r_world` → `rig3r_rig` transform on
    /// `/rig3r/tf`, and the trajectory so far on `/rig3r/trajectory` (thinned
    /// to at most [`TRAJECTORY_MAX_POSES`] poses; see `Trajectory`).
    pub fn write_rig_pose(&mut self, pose: &RigPose) -> Result<(), OutputError> {
        if !encode::is_finite(&pose.world_from_rig) {
            return Err(OutputError::Pose {
                timestamp_ns: pose.timestamp_ns,
                what: "non-finite world_from_rig".into(),
            });
        }
        self.writer
            .transforms(
                self.tf,
                pose.timestamp_ns,
                &[TransformRecord {
                    stamp_ns: pose.timestamp_ns,
                    parent: WORLD_FRAME,
                    child: RIG_FRAME,
                    parent_from_child: pose.world_from_rig,
                }],
            )
            .map_err(|e| self.mcap_error(e))?;
        self.stats.rig_poses += 1;
        self.first_rig_pose_ns.get_or_insert(pose.timestamp_ns);
        if self.trajectory.push(*pose) {
            self.write_trajectory()?;
        }
        Ok(())
    }

    fn write_trajectory(&mut self) -> Result<(), OutputError> {
        let Some((timestamp_ns, bytes)) = self.trajectory.encode(WORLD_FRAME) else {
            return Ok(());
        };
        self.writer
            .write(self.trajectory_channel, timestamp_ns, &bytes)
            .map_err(|e| self.mcap_error(e))?;
        self.trajectory.mark_written();
        self.stats.trajectory_messages += 1;
        Ok(())
    }

    /// Write one camera's results: its frame transform on `/rig3r/tf`, its
    /// estimated calibration and the finite points its confidence filter
    /// keeps, both in frame `rig3r_<cam>`.
    pub fn write_frame(&mut self, frame: &OutputFrame) -> Result<(), OutputError> {
        let bad = |what: String| OutputError::Frame {
            camera: frame.camera,
            timestamp_ns: frame.timestamp_ns,
            what,
        };
        let Some(camera) = self.cameras.get(frame.camera) else {
            return Err(bad(format!(
                "no such camera ({} cameras)",
                self.cameras.len()
            )));
        };
        let n = frame.points_cam.len();
        if frame.colors.len() != n || frame.confidence.len() != n {
            return Err(bad(format!(
                "{n} points but {} colours and {} confidences",
                frame.colors.len(),
                frame.confidence.len()
            )));
        }
        if !encode::is_finite(&frame.world_from_cam) {
            return Err(bad("non-finite world_from_cam".into()));
        }
        let (parent, parent_from_cam) = match camera.camera.rig_from_cam {
            Some(rig_from_cam) => (RIG_FRAME, rig_from_cam),
            None => (WORLD_FRAME, frame.world_from_cam),
        };
        let (frame_id, points_channel, calibration_channel) =
            (camera.frame.clone(), camera.points, camera.calibration);
        let t = frame.timestamp_ns;
        self.writer
            .transforms(
                self.tf,
                t,
                &[TransformRecord {
                    stamp_ns: t,
                    parent,
                    child: &frame_id,
                    parent_from_child: parent_from_cam,
                }],
            )
            .map_err(|e| self.mcap_error(e))?;
        self.writer
            .calibration(calibration_channel, t, &frame_id, &frame.intrinsics)
            .map_err(|e| self.mcap_error(e))?;
        let (bytes, kept) = encode::point_cloud(
            frame,
            &frame_id,
            self.point_filter.frame_threshold(&frame.confidence),
        );
        self.writer
            .write(points_channel, t, &bytes)
            .map_err(|e| self.mcap_error(e))?;
        self.stats.frames += 1;
        self.stats.points += kept as u64;
        self.stats.points_dropped += (n - kept) as u64;
        Ok(())
    }

    /// Write rig discovery's cameras, `(id, rig_from_cam)`, as `rig3r_rig` →
    /// `rig3r-discovered-<id>` transforms in one message on
    /// [`DISCOVERED_RIG_TOPIC`] at the first rig pose's time, so a viewer
    /// shows them on the rig from the start. Returns the ids left out for a
    /// non-finite pose. Without any rig pose there is no rig to hang them on
    /// and nothing is written.
    pub fn write_discovered_rig(
        &mut self,
        cameras: &[(usize, Isometry3<f64>)],
    ) -> Result<Vec<usize>, OutputError> {
        let Some(t) = self.first_rig_pose_ns else {
            return Ok(Vec::new());
        };
        let (finite, left_out): (Vec<_>, Vec<_>) = cameras
            .iter()
            .partition(|(_, rig_from_cam)| encode::is_finite(rig_from_cam));
        let left_out: Vec<usize> = left_out.into_iter().map(|(id, _)| id).collect();
        if finite.is_empty() {
            return Ok(left_out);
        }
        let frames: Vec<(String, Isometry3<f64>)> = finite
            .into_iter()
            .map(|(id, rig_from_cam)| (discovered_frame(id), rig_from_cam))
            .collect();
        let records: Vec<TransformRecord> = frames
            .iter()
            .map(|(child, rig_from_cam)| TransformRecord {
                stamp_ns: t,
                parent: RIG_FRAME,
                child,
                parent_from_child: *rig_from_cam,
            })
            .collect();
        let channel = self
            .writer
            .channel(DISCOVERED_RIG_TOPIC, MessageType::Transforms)
            .map_err(|e| self.mcap_error(e))?;
        self.writer
            .transforms(channel, t, &records)
            .map_err(|e| self.mcap_error(e))?;
        self.discovered_rig_written = true;
        Ok(left_out)
    }

    /// Write the last trajectory if not yet written, a `rig3r.output` metadata
    /// record (frames, topics, threshold, counts), the caller's metadata
    /// records, the summary, then rename the file into place.
    pub fn finish(
        mut self,
        metadata: &[(String, BTreeMap<String, String>)],
    ) -> Result<(), OutputError> {
        if self.trajectory.pending() {
            self.write_trajectory()?;
        }
        let own = self.output_metadata();
        for (name, map) in std::iter::once(&own).chain(metadata) {
            let record = mcap::records::Metadata {
                name: name.clone(),
                metadata: map.clone(),
            };
            self.writer
                .mcap
                .write_metadata(&record)
                .map_err(|e| self.mcap_error(e))?;
        }
        let OutputWriter {
            writer,
            atomic,
            output,
            ..
        } = self;
        let io = |source| OutputError::Io {
            path: output.clone(),
            source,
        };
        let buffered = writer.finish().map_err(|source| OutputError::Mcap {
            path: output.clone(),
            source,
        })?;
        let file = buffered.into_inner().map_err(|e| io(e.into_error()))?;
        file.sync_all().map_err(io)?;
        atomic.commit().map_err(io)?;
        Ok(())
    }

    fn output_metadata(&self) -> (String, BTreeMap<String, String>) {
        let mut map = BTreeMap::new();
        let mut put = |k: String, v: String| {
            map.insert(k, v);
        };
        put("world_frame".into(), WORLD_FRAME.into());
        put("rig_frame".into(), RIG_FRAME.into());
        put("tf_topic".into(), TF_TOPIC.into());
        if self.discovered_rig_written {
            put("discovered_rig_topic".into(), DISCOVERED_RIG_TOPIC.into());
        }
        put("trajectory_topic".into(), TRAJECTORY_TOPIC.into());
        put(
            "point_confidence_filter".into(),
            self.point_filter.to_string(),
        );
        put(
            "cameras".into(),
            self.cameras
                .iter()
                .map(|c| sanitize_name(&c.camera.name))
                .collect::<Vec<_>>()
                .join(","),
        );
        for c in &self.cameras {
            let key = sanitize_name(&c.camera.name);
            put(format!("{key}.frame_id"), c.frame.clone());
            put(format!("{key}.source_frame_id"), c.camera.frame_id.clone());
            put(format!("{key}.points_topic"), c.points_topic.clone());
            put(
                format!("{key}.calibration_topic"),
                c.calibration_topic.clone(),
            );
            put(
                format!("{key}.parent_frame"),
                if c.camera.rig_from_cam.is_some() {
                    RIG_FRAME
                } else {
                    WORLD_FRAME
                }
                .into(),
            );
        }
        let s = &self.stats;
        put("copied_messages".into(), s.copied.messages.to_string());
        put("rig_poses".into(), s.rig_poses.to_string());
        put("frames".into(), s.frames.to_string());
        put("points".into(), s.points.to_string());
        put("points_dropped".into(), s.points_dropped.to_string());
        ("rig3r.output".into(), map)
    }
}
