//! Demux: open an MCAP drive log and yield, per camera, time-stamped RGB
//! frames, plus the calibration and transforms that belong to each camera.
//!
//! Reading takes two streaming passes, each bounded in memory by one chunk
//! plus the frames in flight: `LogReader::open` scans every message except
//! image pixels (channels, calibration, transforms, timestamps, ground
//! truth), then `LogReader::frames` streams and decodes images in parallel
//! batches. A damaged file yields what can be read, with warnings.

pub mod bench;
mod cdr_reader;
pub mod inspect;
pub mod messages;
pub mod pixels;
pub mod ros2;
pub mod transforms;
pub mod write;

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use image::RgbImage;
use nalgebra::Isometry3;
use rayon::prelude::*;
use serde::Serialize;

use crate::camera::{Distortion, Intrinsics};
pub use messages::{ChannelKind, WireEncoding};
use messages::{ImagePayload, StampedTransform};
pub use transforms::{interpolate_pose, TimedPose, TransformTree};

/// Errors that stop a log from being read at all.
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a readable MCAP file: {detail}")]
    NotMcap { path: PathBuf, detail: String },
    #[error("{path}: no camera channels (channels: {channels})")]
    NoCameras { path: PathBuf, channels: String },
}

/// A frame that could not be read; the other frames still come out.
#[derive(Debug, Clone, thiserror::Error)]
#[error("{path}: channel {topic}, message {index} (log time {log_time_ns} ns): {what}")]
pub struct FrameError {
    pub path: PathBuf,
    pub topic: String,
    /// Index of the message within its channel, from 0.
    pub index: u64,
    pub log_time_ns: u64,
    pub what: String,
}

/// One channel of the log.
#[derive(Debug, Clone, Serialize)]
pub struct ChannelInfo {
    pub id: u16,
    pub topic: String,
    pub message_encoding: String,
    pub schema_name: String,
    #[serde(skip)]
    pub kind: ChannelKind,
    #[serde(skip)]
    pub wire: Option<WireEncoding>,
    pub message_count: u64,
}

/// A camera: one image channel, its calibration and its mounting.
#[derive(Debug, Clone, Serialize)]
pub struct CameraStream {
    /// Short name derived from the topic (e.g. "front" for /camera/front/image_compressed).
    pub name: String,
    pub topic: String,
    pub frame_id: String,
    pub frame_count: u64,
    /// Header timestamps of every frame in log order (ns).
    #[serde(skip)]
    pub timestamps_ns: Vec<u64>,
    /// Image size of the first frame.
    pub width: u32,
    pub height: u32,
    /// Latest calibration whose frame_id matches this camera.
    pub intrinsics: Option<Intrinsics>,
    pub calibration_topic: Option<String>,
    /// Whether the calibration changed over the log.
    pub calibration_changes: bool,
    /// Frame of the rig (root of the static transform tree above the camera).
    pub base_frame: Option<String>,
    pub base_from_cam: Option<Isometry3<f64>>,
}

impl CameraStream {
    pub fn first_ns(&self) -> Option<u64> {
        self.timestamps_ns.iter().copied().min()
    }
    pub fn last_ns(&self) -> Option<u64> {
        self.timestamps_ns.iter().copied().max()
    }
    /// Mean frame rate in Hz from the first and last timestamps.
    pub fn rate_hz(&self) -> Option<f64> {
        let (first, last) = (self.first_ns()?, self.last_ns()?);
        (last > first && self.frame_count > 1)
            .then(|| (self.frame_count - 1) as f64 / ((last - first) as f64 * 1e-9))
    }
}

/// Ground-truth point clouds found in the log.
#[derive(Debug, Clone, Serialize)]
pub struct PointCloudChannel {
    pub topic: String,
    pub frame_id: String,
    pub clouds: u64,
    pub points: u64,
}

/// Everything the scan learned about a log.
#[derive(Debug, Clone, Serialize)]
pub struct LogInfo {
    pub path: PathBuf,
    pub file_bytes: u64,
    pub has_summary: bool,
    pub channels: Vec<ChannelInfo>,
    pub cameras: Vec<CameraStream>,
    pub total_messages: u64,
    pub start_ns: Option<u64>,
    pub end_ns: Option<u64>,
    /// world_from_base over time, from dynamic transforms whose child is the rig frame.
    pub ego_trajectory: Vec<TimedPose>,
    pub world_frame: Option<String>,
    pub point_clouds: Vec<PointCloudChannel>,
    pub warnings: Vec<String>,
    #[serde(skip)]
    pub transforms: TransformTree,
}

impl LogInfo {
    pub fn duration_s(&self) -> f64 {
        match (self.start_ns, self.end_ns) {
            (Some(a), Some(b)) if b > a => (b - a) as f64 * 1e-9,
            _ => 0.0,
        }
    }

    /// Largest spread of camera timestamps within one trigger (nearest frames of each camera
    /// to each reference frame), in ns. None with fewer than two cameras.
    pub fn max_camera_skew_ns(&self) -> Option<u64> {
        if self.cameras.len() < 2 {
            return None;
        }
        let mut sorted: Vec<Vec<u64>> = self
            .cameras
            .iter()
            .map(|c| {
                let mut t = c.timestamps_ns.clone();
                t.sort_unstable();
                t
            })
            .collect();
        let reference_times = std::mem::take(&mut sorted[0]);
        let mut worst = 0u64;
        for &t in &reference_times {
            let (mut lo, mut hi) = (t, t);
            for times in sorted.iter().skip(1) {
                if let Some(nearest) = nearest(times, t) {
                    lo = lo.min(nearest);
                    hi = hi.max(nearest);
                }
            }
            worst = worst.max(hi - lo);
        }
        Some(worst)
    }

    pub fn has_ground_truth_poses(&self) -> bool {
        !self.ego_trajectory.is_empty()
    }

    pub fn camera_index(&self, topic: &str) -> Option<usize> {
        self.cameras.iter().position(|c| c.topic == topic)
    }
}

fn nearest(sorted: &[u64], t: u64) -> Option<u64> {
    let i = sorted.partition_point(|&x| x < t);
    let after = sorted.get(i).copied();
    let before = i.checked_sub(1).and_then(|j| sorted.get(j).copied());
    match (before, after) {
        (Some(b), Some(a)) => Some(if t - b <= a - t { b } else { a }),
        (b, a) => b.or(a),
    }
}

/// A decoded camera frame.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Index into `LogInfo::cameras`.
    pub camera: usize,
    pub frame_id: String,
    /// Header timestamp (log time when the header has none), ns.
    pub timestamp_ns: u64,
    pub log_time_ns: u64,
    /// Index of this frame within its channel, from 0.
    pub index: u64,
    pub image: RgbImage,
}

/// A `Read` that counts the bytes it has delivered, so a damaged file can say where it broke.
struct CountingReader<R> {
    inner: R,
    count: Arc<AtomicU64>,
}

impl<R: Read> Read for CountingReader<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.count.fetch_add(n as u64, Ordering::Relaxed);
        Ok(n)
    }
}

type Stream = mcap::io::MessageReader<CountingReader<BufReader<File>>>;

/// The longest MCAP record (or decompressed chunk) the readers accept. A corrupt length
/// field must give a damage warning, not an allocation of exabytes; real records of drive
/// logs are megabytes.
pub const RECORD_LENGTH_LIMIT: usize = 1 << 31;

/// Reader options for every linear read of an input log.
pub fn linear_reader_options() -> mcap::sans_io::LinearReaderOptions {
    mcap::sans_io::LinearReaderOptions::default().with_record_length_limit(RECORD_LENGTH_LIMIT)
}

fn open_stream(path: &Path) -> Result<(Stream, Arc<AtomicU64>), LogError> {
    let file = File::open(path).map_err(|source| LogError::Io {
        path: path.into(),
        source,
    })?;
    let count = Arc::new(AtomicU64::new(0));
    let reader = CountingReader {
        inner: BufReader::with_capacity(1 << 20, file),
        count: count.clone(),
    };
    Ok((
        mcap::io::MessageReader::new_with_options(reader, linear_reader_options()),
        count,
    ))
}

/// Short camera name from an image topic: drop generic path parts.
pub fn camera_name(topic: &str) -> String {
    const GENERIC: [&str; 10] = [
        "camera",
        "cameras",
        "image",
        "image_raw",
        "image_rect",
        "image_color",
        "compressed",
        "image_compressed",
        "raw",
        "image_rect_color",
    ];
    let parts: Vec<&str> = topic
        .split('/')
        .filter(|p| !p.is_empty() && !GENERIC.contains(p))
        .collect();
    if parts.is_empty() {
        topic.trim_matches('/').to_string()
    } else {
        parts.join("_")
    }
}

fn is_static_topic(topic: &str) -> bool {
    topic.contains("static")
}

/// A log opened for reading: the scan's findings plus the path to stream frames from.
pub struct LogReader {
    pub info: LogInfo,
}

struct ScanState {
    channels: BTreeMap<u16, ChannelInfo>,
    camera_of_channel: HashMap<u16, usize>,
    cameras: Vec<CameraStream>,
    calibrations: HashMap<String, (String, Intrinsics, bool)>,
    transforms: TransformTree,
    point_clouds: BTreeMap<u16, PointCloudChannel>,
    warnings: Vec<String>,
    total: u64,
    start_ns: Option<u64>,
    end_ns: Option<u64>,
    bad_messages: BTreeMap<u16, (u64, String)>,
}

impl LogReader {
    /// Open and scan a log. Fails only when nothing can be read; a log without cameras opens
    /// (use `require_cameras` where cameras are needed).
    pub fn open(path: impl AsRef<Path>) -> Result<LogReader, LogError> {
        let path = path.as_ref();
        let file_bytes = std::fs::metadata(path)
            .map_err(|source| LogError::Io {
                path: path.into(),
                source,
            })?
            .len();
        check_magic(path)?;
        let has_summary = read_summary(path).is_some();
        let (stream, count) = open_stream(path)?;
        let mut state = ScanState {
            channels: BTreeMap::new(),
            camera_of_channel: HashMap::new(),
            cameras: Vec::new(),
            calibrations: HashMap::new(),
            transforms: TransformTree::default(),
            point_clouds: BTreeMap::new(),
            warnings: Vec::new(),
            total: 0,
            start_ns: None,
            end_ns: None,
            bad_messages: BTreeMap::new(),
        };
        for message in stream {
            match message {
                Ok(message) => state.scan_message(&message),
                Err(e) => {
                    let read = count.load(Ordering::Relaxed).min(file_bytes);
                    state.warnings.push(format!(
                        "{}: the log is damaged or truncated ({e}); read {} messages from the first {} of {} bytes, the remaining {} bytes were skipped",
                        path.display(), state.total, read, file_bytes, file_bytes - read
                    ));
                    break;
                }
            }
        }
        Ok(LogReader {
            info: state.finish(path, file_bytes, has_summary),
        })
    }

    /// Error unless the log has at least one camera.
    pub fn require_cameras(&self) -> Result<(), LogError> {
        if self.info.cameras.is_empty() {
            let channels: Vec<String> = self
                .info
                .channels
                .iter()
                .map(|c| {
                    let schema = if c.schema_name.is_empty() {
                        "no schema"
                    } else {
                        &c.schema_name
                    };
                    // Say why an image channel gave no camera.
                    let image_schema = matches!(
                        messages::classify("protobuf", &c.schema_name).0,
                        ChannelKind::CompressedImage | ChannelKind::RawImage
                    );
                    let why = match (image_schema, c.wire) {
                        (true, None) => format!(
                            ": its message encoding '{}' is not read (protobuf and cdr are)",
                            c.message_encoding
                        ),
                        (true, Some(_)) if c.message_count == 0 => ": no messages".to_string(),
                        (true, Some(_)) => ": none of its messages could be decoded".to_string(),
                        (false, _) => String::new(),
                    };
                    format!("{} [{schema}]{why}", c.topic)
                })
                .collect();
            let mut channels = if channels.is_empty() {
                "none".to_string()
            } else {
                channels.join(", ")
            };
            // The scan's warnings (a damaged tail, undecodable messages) belong with the error.
            for warning in &self.info.warnings {
                channels.push_str("; ");
                channels.push_str(warning);
            }
            return Err(LogError::NoCameras {
                path: self.info.path.clone(),
                channels,
            });
        }
        Ok(())
    }

    /// Stream decoded frames of all cameras in log order. Frames that cannot be read come out
    /// as `Err` and the stream goes on.
    pub fn frames(&self) -> Result<FrameIter, LogError> {
        let (stream, _) = open_stream(&self.info.path)?;
        Ok(FrameIter::new(&self.info.path, stream, &self.info.cameras))
    }

    /// Read all points of every ground-truth point cloud, each in its own frame_id.
    pub fn point_clouds(&self) -> Result<Vec<messages::PointCloudInfo>, LogError> {
        let (stream, _) = open_stream(&self.info.path)?;
        let mut clouds = Vec::new();
        for message in stream {
            let Ok(message) = message else { break };
            let schema = message
                .channel
                .schema
                .as_ref()
                .map(|s| s.name.as_str())
                .unwrap_or("");
            if let (ChannelKind::PointCloud, Some(wire)) =
                messages::classify(&message.channel.message_encoding, schema)
            {
                if let Ok(cloud) = messages::decode_point_cloud(wire, &message.data) {
                    clouds.push(cloud);
                }
            }
        }
        Ok(clouds)
    }
}

const MCAP_MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// Fail early, with a useful message, on files that are not MCAP at all.
fn check_magic(path: &Path) -> Result<(), LogError> {
    let mut head = [0u8; 8];
    let mut file = File::open(path).map_err(|source| LogError::Io {
        path: path.into(),
        source,
    })?;
    let n = read_up_to(&mut file, &mut head).map_err(|source| LogError::Io {
        path: path.into(),
        source,
    })?;
    if n == 8 && &head == MCAP_MAGIC {
        return Ok(());
    }
    let detail = if head.starts_with(b"version ") {
        "this is a Git LFS pointer, not the recording (fetch the content with `git lfs pull`)"
            .to_string()
    } else if n < 8 {
        format!("the file is only {n} bytes long")
    } else {
        "it does not start with the MCAP magic bytes".to_string()
    };
    Err(LogError::NotMcap {
        path: path.into(),
        detail,
    })
}

fn read_up_to(reader: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut filled = 0;
    while filled < buf.len() {
        match reader.read(&mut buf[filled..])? {
            0 => break,
            n => filled += n,
        }
    }
    Ok(filled)
}

fn read_summary(path: &Path) -> Option<mcap::Summary> {
    let file = File::open(path).ok()?;
    // SAFETY: the file is opened read-only and we never write to it; a concurrent truncation by
    // another process could fault, which the summary read of a drive log accepts as a risk.
    let map = unsafe { memmap2::Mmap::map(&file) }.ok()?;
    mcap::Summary::read(&map).ok().flatten()
}

impl ScanState {
    fn scan_message(&mut self, message: &mcap::Message) {
        let channel = &message.channel;
        self.total += 1;
        self.start_ns = Some(
            self.start_ns
                .map_or(message.log_time, |t| t.min(message.log_time)),
        );
        self.end_ns = Some(
            self.end_ns
                .map_or(message.log_time, |t| t.max(message.log_time)),
        );
        let info = self.channels.entry(channel.id).or_insert_with(|| {
            let schema_name = channel
                .schema
                .as_ref()
                .map(|s| s.name.clone())
                .unwrap_or_default();
            let (kind, wire) = messages::classify(&channel.message_encoding, &schema_name);
            ChannelInfo {
                id: channel.id,
                topic: channel.topic.clone(),
                message_encoding: channel.message_encoding.clone(),
                schema_name,
                kind,
                wire,
                message_count: 0,
            }
        });
        let index = info.message_count;
        info.message_count += 1;
        let (kind, Some(wire)) = (info.kind, info.wire) else {
            return;
        };
        let schema_name = info.schema_name.clone();
        let result = match kind {
            ChannelKind::CompressedImage | ChannelKind::RawImage => {
                // Only the first image of a camera is unwrapped whole (for its size); the rest
                // need just their header, which spares copying every image's bytes.
                if self.camera_of_channel.contains_key(&channel.id) {
                    messages::decode_image_header(kind, wire, &message.data).map(|(stamp_ns, _)| {
                        self.add_frame_time(channel.id, message.log_time, stamp_ns)
                    })
                } else {
                    messages::decode_image(kind, wire, &message.data).map(|payload| {
                        self.add_camera(channel.id, &channel.topic, message.log_time, payload)
                    })
                }
            }
            ChannelKind::Calibration => {
                messages::decode_calibration(wire, &message.data).map(|c| {
                    let entry = self.calibrations.entry(c.frame_id.clone());
                    match entry {
                        std::collections::hash_map::Entry::Occupied(mut e) => {
                            let changed = e.get().1 != c.intrinsics;
                            let value = e.get_mut();
                            value.2 |= changed;
                            value.1 = c.intrinsics;
                        }
                        std::collections::hash_map::Entry::Vacant(e) => {
                            e.insert((channel.topic.clone(), c.intrinsics, false));
                        }
                    }
                })
            }
            ChannelKind::Transforms => {
                messages::decode_transforms(&schema_name, wire, &message.data).and_then(
                    |(list, rejected)| {
                        let on_static = is_static_topic(&channel.topic);
                        for t in list {
                            let t = StampedTransform {
                                stamp_ns: if t.stamp_ns == 0 {
                                    message.log_time
                                } else {
                                    t.stamp_ns
                                },
                                ..t
                            };
                            self.transforms.add(t, on_static);
                        }
                        // The rest of the message is used; the channel's warning names what was not.
                        match rejected.first() {
                            Some(first) if rejected.len() > 1 => {
                                Err(format!("{first} (and {} more)", rejected.len() - 1))
                            }
                            Some(first) => Err(first.clone()),
                            None => Ok(()),
                        }
                    },
                )
            }
            ChannelKind::PointCloud => {
                messages::decode_point_cloud(wire, &message.data).map(|cloud| {
                    let entry =
                        self.point_clouds
                            .entry(channel.id)
                            .or_insert_with(|| PointCloudChannel {
                                topic: channel.topic.clone(),
                                frame_id: cloud.frame_id.clone(),
                                clouds: 0,
                                points: 0,
                            });
                    entry.clouds += 1;
                    entry.points += cloud.points.len() as u64;
                })
            }
            ChannelKind::Other => Ok(()),
        };
        if let Err(what) = result {
            let bad = self
                .bad_messages
                .entry(channel.id)
                .or_insert((0, String::new()));
            if bad.0 == 0 {
                bad.1 = format!("message {index} (log time {} ns): {what}", message.log_time);
            }
            bad.0 += 1;
        }
    }

    fn add_camera(&mut self, channel_id: u16, topic: &str, log_time: u64, payload: ImagePayload) {
        let (width, height) = pixels::peek_size(&payload).unwrap_or((0, 0));
        // Names key the output topics, so each must be unique: `/cam/front/image_raw` and its
        // `/compressed` twin both shorten to "front".
        let base_name = camera_name(topic);
        let mut name = base_name.clone();
        let mut suffix = 1;
        while self.cameras.iter().any(|c| c.name == name) {
            suffix += 1;
            name = format!("{base_name}_{suffix}");
        }
        self.cameras.push(CameraStream {
            name,
            topic: topic.to_string(),
            frame_id: payload.frame_id.clone(),
            frame_count: 0,
            timestamps_ns: Vec::new(),
            width,
            height,
            intrinsics: None,
            calibration_topic: None,
            calibration_changes: false,
            base_frame: None,
            base_from_cam: None,
        });
        self.camera_of_channel
            .insert(channel_id, self.cameras.len() - 1);
        self.add_frame_time(channel_id, log_time, payload.stamp_ns);
    }

    fn add_frame_time(&mut self, channel_id: u16, log_time: u64, stamp_ns: u64) {
        let Some(&camera) = self.camera_of_channel.get(&channel_id) else {
            return;
        };
        let stream = &mut self.cameras[camera];
        stream.frame_count += 1;
        stream
            .timestamps_ns
            .push(if stamp_ns == 0 { log_time } else { stamp_ns });
    }

    fn finish(mut self, path: &Path, file_bytes: u64, has_summary: bool) -> LogInfo {
        for (k, camera) in self.cameras.iter().enumerate() {
            if let Some(twin) = self.cameras[..k]
                .iter()
                .find(|c| !camera.frame_id.is_empty() && c.frame_id == camera.frame_id)
            {
                self.warnings.push(format!(
                    "{}: channels {} and {} share the frame_id '{}': they look like one camera, and both are used, as cameras {} and {}",
                    path.display(), twin.topic, camera.topic, camera.frame_id, twin.name, camera.name
                ));
            }
        }
        for (channel_id, (count, first)) in &self.bad_messages {
            let topic = self
                .channels
                .get(channel_id)
                .map(|c| c.topic.as_str())
                .unwrap_or("?");
            self.warnings.push(format!(
                "{}: channel {topic}: {count} message(s) could not be decoded; first: {first}",
                path.display()
            ));
        }
        let mut unmatched: Vec<(String, String)> = Vec::new();
        for (frame_id, (topic, intrinsics, changes)) in &self.calibrations {
            let matching: Vec<&mut CameraStream> = self
                .cameras
                .iter_mut()
                .filter(|c| &c.frame_id == frame_id)
                .collect();
            if matching.is_empty() {
                unmatched.push((topic.clone(), frame_id.clone()));
            }
            for camera in matching {
                if (camera.width, camera.height) != (intrinsics.width, intrinsics.height)
                    && camera.width != 0
                {
                    self.warnings.push(format!(
                        "{}: channel {}: calibration on {topic} is for {}x{} but the images are {}x{}",
                        path.display(), camera.topic, intrinsics.width, intrinsics.height, camera.width, camera.height
                    ));
                }
                if intrinsics.distortion != Distortion::None {
                    let (model, coefficients) = intrinsics.distortion.to_model();
                    self.warnings.push(format!(
                        "{}: channel {}: the calibration on {topic} has lens distortion ({model} {coefficients:?}); rig3r treats every camera as a pinhole, so rays far from the image centre are off by what it would undistort",
                        path.display(), camera.topic
                    ));
                }
                camera.intrinsics = Some(intrinsics.clone());
                camera.calibration_topic = Some(topic.clone());
                camera.calibration_changes = *changes;
            }
        }
        unmatched.sort();
        for (topic, frame_id) in unmatched {
            self.warnings.push(format!(
                "{}: channel {topic}: calibration frame_id '{frame_id}' matches no image channel",
                path.display()
            ));
        }
        for camera in &mut self.cameras {
            if camera.intrinsics.is_none() {
                self.warnings.push(format!(
                    "{}: channel {}: no calibration with frame_id '{}'",
                    path.display(),
                    camera.topic,
                    camera.frame_id
                ));
            }
            if let Some((root, base_from_cam)) = self.transforms.static_root_from(&camera.frame_id)
            {
                camera.base_frame = Some(root);
                camera.base_from_cam = Some(base_from_cam);
            }
            if camera.timestamps_ns.windows(2).any(|w| w[1] < w[0]) {
                self.warnings.push(format!(
                    "{}: channel {}: image timestamps are not in increasing order",
                    path.display(),
                    camera.topic
                ));
            }
        }
        let base_frame = self.cameras.iter().find_map(|c| c.base_frame.clone());
        let (world_frame, ego_trajectory) = base_frame
            .as_deref()
            .and_then(|base| self.transforms.dynamic_parent(base))
            .map(|(world, samples)| (Some(world), samples))
            .unwrap_or((None, Vec::new()));
        LogInfo {
            path: path.into(),
            file_bytes,
            has_summary,
            channels: self.channels.into_values().collect(),
            cameras: self.cameras,
            total_messages: self.total,
            start_ns: self.start_ns,
            end_ns: self.end_ns,
            ego_trajectory,
            world_frame,
            point_clouds: self.point_clouds.into_values().collect(),
            warnings: self.warnings,
            transforms: self.transforms,
        }
    }
}

/// Streams decoded frames; see `LogReader::frames`.
///
/// A reader thread walks the MCAP stream and unwraps image messages into
/// batches while the rayon pool decodes the previous batch, so reading and
/// decompression overlap pixel decoding. One batch waits in the channel and
/// one is decoded, each bounded by `BATCH_DECODED_BYTES`, which bounds memory.
pub struct FrameIter {
    path: PathBuf,
    /// (expected width, height) per camera, in the order of `LogInfo::cameras`.
    sizes: Vec<(u32, u32)>,
    batches: std::sync::mpsc::Receiver<Vec<Pending>>,
    ready: VecDeque<Result<Frame, FrameError>>,
}

struct Pending {
    camera: usize,
    topic: String,
    index: u64,
    log_time_ns: u64,
    payload: Result<ImagePayload, String>,
}

/// The reader thread's loop: route image messages to cameras and send them in batches.
/// Decoded pixels one batch may hold: batches of small images are long (each decode is only
/// tens of microseconds, so waking the pool per few frames would cost more than decoding),
/// batches of large images short (memory stays bounded).
const BATCH_DECODED_BYTES: u64 = 16 << 20;
const BATCH_MAX_FRAMES: usize = 256;

fn read_batches(
    mut stream: Stream,
    topics: Vec<String>,
    frame_bytes: Vec<u64>,
    sender: std::sync::mpsc::SyncSender<Vec<Pending>>,
) {
    let min_frames = rayon::current_num_threads().max(1) * 2;
    let mut batch_bytes = 0u64;
    let mut routes: HashMap<u16, Option<(usize, ChannelKind, WireEncoding)>> = HashMap::new();
    let mut counters: HashMap<u16, u64> = HashMap::new();
    let mut pending: Vec<Pending> = Vec::new();
    // The scan already warned about damage; the frame stream just ends at the first error.
    while let Some(Ok(message)) = stream.next() {
        let channel = &message.channel;
        let route = *routes.entry(channel.id).or_insert_with(|| {
            let schema = channel
                .schema
                .as_ref()
                .map(|s| s.name.as_str())
                .unwrap_or("");
            match messages::classify(&channel.message_encoding, schema) {
                (kind @ (ChannelKind::CompressedImage | ChannelKind::RawImage), Some(wire)) => {
                    topics
                        .iter()
                        .position(|topic| topic == &channel.topic)
                        .map(|camera| (camera, kind, wire))
                }
                _ => None,
            }
        });
        let Some((camera, kind, wire)) = route else {
            continue;
        };
        let counter = counters.entry(channel.id).or_insert(0);
        let index = *counter;
        *counter += 1;
        pending.push(Pending {
            camera,
            topic: channel.topic.clone(),
            index,
            log_time_ns: message.log_time,
            payload: messages::decode_image(kind, wire, &message.data),
        });
        batch_bytes += frame_bytes.get(camera).copied().unwrap_or(0);
        let full = pending.len() >= BATCH_MAX_FRAMES
            || (pending.len() >= min_frames && batch_bytes >= BATCH_DECODED_BYTES);
        if full {
            batch_bytes = 0;
            let full = std::mem::take(&mut pending);
            if sender.send(full).is_err() {
                // The consumer stopped listening: stop reading.
                return;
            }
        }
    }
    if !pending.is_empty() {
        let _ = sender.send(pending);
    }
}

impl FrameIter {
    fn new(path: &Path, stream: Stream, cameras: &[CameraStream]) -> FrameIter {
        let topics: Vec<String> = cameras.iter().map(|c| c.topic.clone()).collect();
        // RGB8 bytes of one decoded frame per camera (a guess of 1 MB when the size is unknown).
        let frame_bytes: Vec<u64> = cameras
            .iter()
            .map(|c| {
                if c.width == 0 {
                    1 << 20
                } else {
                    c.width as u64 * c.height as u64 * 3
                }
            })
            .collect();
        let (sender, batches) = std::sync::mpsc::sync_channel(1);
        std::thread::spawn(move || read_batches(stream, topics, frame_bytes, sender));
        FrameIter {
            path: path.to_path_buf(),
            sizes: cameras.iter().map(|c| (c.width, c.height)).collect(),
            batches,
            ready: VecDeque::new(),
        }
    }

    fn decode(&self, pending: Vec<Pending>) -> Vec<Result<Frame, FrameError>> {
        let path = &self.path;
        let sizes = &self.sizes;
        pending
            .into_par_iter()
            .map(|p| {
                let error = |what: String| FrameError {
                    path: path.clone(),
                    topic: p.topic.clone(),
                    index: p.index,
                    log_time_ns: p.log_time_ns,
                    what,
                };
                let payload = p
                    .payload
                    .as_ref()
                    .map_err(|e| error(format!("cannot decode message: {e}")))?;
                let image = pixels::decode_rgb(payload).map_err(error)?;
                let expected = sizes[p.camera];
                if expected != (0, 0) && image.dimensions() != expected {
                    return Err(error(format!(
                        "image is {}x{} but this channel's images are {}x{}; frame skipped",
                        image.width(),
                        image.height(),
                        expected.0,
                        expected.1
                    )));
                }
                Ok(Frame {
                    camera: p.camera,
                    frame_id: payload.frame_id.clone(),
                    timestamp_ns: if payload.stamp_ns == 0 {
                        p.log_time_ns
                    } else {
                        payload.stamp_ns
                    },
                    log_time_ns: p.log_time_ns,
                    index: p.index,
                    image,
                })
            })
            .collect()
    }
}

impl Iterator for FrameIter {
    type Item = Result<Frame, FrameError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.ready.is_empty() {
            let pending = self.batches.recv().ok()?;
            let decoded = self.decode(pending);
            self.ready.extend(decoded);
        }
        self.ready.pop_front()
    }
}
