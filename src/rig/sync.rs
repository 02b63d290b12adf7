//! Streaming camera synchronization: frames in log order -> timesteps.
//!
//! Every reference-camera frame anchors a timestep. Any other frame joins
//! the nearest anchor within the tolerance; of two frames of one camera for
//! the same anchor the nearer stays and the other is dropped as a duplicate.
//! Frames near no anchor (the reference dropped a frame, or started late)
//! are grouped into timesteps without the reference: a group starts at its
//! earliest frame and takes frames up to one tolerance later.
//!
//! Streaming: frames of one camera come in increasing time, cameras only
//! roughly interleaved. The horizon is the oldest "latest timestamp" over
//! cameras that may still send frames; no future frame is older than it.
//! A frame is assigned once the horizon is more than one tolerance past it
//! (every anchor it could join has arrived), and a timestep is emitted once
//! the horizon is more than two tolerances past its time (every frame that
//! could join it is assigned). Cameras that delivered all the frames the scan
//! counted, or that lag the newest frame by more than `max_wait`, stop
//! holding the horizon back, so memory stays bounded by the frames in flight.
//! Processing is in (timestamp, camera, arrival) order in both modes, so the
//! streaming result equals the batch result (`synchronize_all`).

use std::collections::BTreeMap;

use serde::Serialize;

use crate::log::{CameraStream, Frame};

/// How cameras are matched into timesteps.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SyncConfig {
    /// Largest |frame time - timestep time| that joins a timestep; None
    /// derives it from the frame rate.
    pub tolerance_ns: Option<u64>,
    /// Tolerance as a fraction of the reference camera's median frame period.
    pub tolerance_fraction: f64,
    /// A camera whose latest frame is this far behind the newest frame of
    /// any camera no longer holds back emission; None: max(1 s, 20 periods).
    pub max_wait_ns: Option<u64>,
}

impl Default for SyncConfig {
    fn default() -> Self {
        SyncConfig {
            tolerance_ns: None,
            tolerance_fraction: 0.5,
            max_wait_ns: None,
        }
    }
}

/// Frames of all cameras taken at (about) the same time.
#[derive(Debug, Clone)]
pub struct Timestep {
    /// Position in the log's sequence of timesteps, from 0.
    pub index: usize,
    /// The reference camera's timestamp, or the mean of the frames' when the
    /// reference has no frame here.
    pub time_ns: u64,
    /// Indexed by camera (`LogInfo::cameras`); None where a camera is missing.
    pub frames: Vec<Option<Frame>>,
}

impl Timestep {
    pub fn is_complete(&self) -> bool {
        self.frames.iter().all(Option::is_some)
    }
    pub fn frame_count(&self) -> usize {
        self.frames.iter().flatten().count()
    }
}

/// What synchronization did, for logs and the JSON report.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct SyncReport {
    pub reference: usize,
    pub tolerance_ns: u64,
    pub frames_in: u64,
    pub frames_used: u64,
    pub timesteps: usize,
    pub complete_timesteps: usize,
    /// Timesteps with at least one camera missing.
    pub partial_timesteps: usize,
    /// Partial timesteps whose missing cameras include the reference.
    pub timesteps_without_reference: usize,
    /// Per camera, timesteps in which it has no frame.
    pub missing_per_camera: Vec<usize>,
    /// A second frame of one camera for one timestep (the nearer one stays).
    pub dropped_duplicates: u64,
    /// Frames that arrived after the timestep they belong to was emitted.
    pub dropped_late: u64,
    /// Frames whose camera index is not one of the cameras.
    pub dropped_unknown_camera: u64,
    pub dropped_per_camera: Vec<u64>,
    /// Largest spread of frame timestamps within one timestep.
    pub max_skew_ns: u64,
}

impl SyncReport {
    pub fn dropped_frames(&self) -> u64 {
        self.dropped_duplicates + self.dropped_late + self.dropped_unknown_camera
    }

    /// One line per finding, naming cameras.
    pub fn summary(&self, cameras: &[CameraStream]) -> Vec<String> {
        let name = |c: usize| cameras.get(c).map_or("?", |s| s.name.as_str()).to_string();
        let mut lines = vec![format!(
            "{} timesteps ({} complete, {} partial) from {} frames, tolerance {:.1} ms, reference camera {}, largest skew {:.1} ms",
            self.timesteps,
            self.complete_timesteps,
            self.partial_timesteps,
            self.frames_in,
            self.tolerance_ns as f64 * 1e-6,
            name(self.reference),
            self.max_skew_ns as f64 * 1e-6
        )];
        for (camera, &missing) in self.missing_per_camera.iter().enumerate() {
            if missing > 0 {
                lines.push(format!(
                    "camera {} missing in {missing} timesteps",
                    name(camera)
                ));
            }
        }
        if self.dropped_frames() > 0 {
            let per_camera: Vec<String> = self
                .dropped_per_camera
                .iter()
                .enumerate()
                .filter(|(_, &n)| n > 0)
                .map(|(c, n)| format!("{} {n}", name(c)))
                .collect();
            lines.push(format!(
                "dropped {} frames ({} duplicates, {} late, {} of unknown cameras): {}",
                self.dropped_frames(),
                self.dropped_duplicates,
                self.dropped_late,
                self.dropped_unknown_camera,
                per_camera.join(", ")
            ));
        }
        lines
    }
}

/// Median difference between consecutive distinct sorted timestamps.
pub fn median_period_ns(timestamps_ns: &[u64]) -> Option<u64> {
    let mut sorted = timestamps_ns.to_vec();
    sorted.sort_unstable();
    let mut periods: Vec<u64> = sorted
        .windows(2)
        .map(|pair| pair[1] - pair[0])
        .filter(|&d| d > 0)
        .collect();
    if periods.is_empty() {
        return None;
    }
    let middle = periods.len() / 2;
    Some(*periods.select_nth_unstable(middle).1)
}

/// A timestep under construction, keyed by its anchor or group start.
#[derive(Debug)]
struct Slot {
    key_ns: u64,
    anchored: bool,
    frames: Vec<Option<Frame>>,
}

pub struct Synchronizer {
    reference: usize,
    tolerance_ns: u64,
    max_wait_ns: u64,
    /// Frame counts from the scan, to tell when a camera is done.
    expected: Vec<u64>,
    seen: Vec<u64>,
    latest: Vec<Option<u64>>,
    first_seen_ns: Option<u64>,
    newest_ns: Option<u64>,
    /// No future frame of a camera that can still hold emission back is
    /// older than this; only grows.
    horizon_ns: u64,
    finished: bool,
    /// Hold everything until `finish` (the batch reference behaviour).
    batch: bool,
    /// Non-reference frames not yet assigned, in processing order.
    pending: BTreeMap<(u64, usize, u64), Frame>,
    arrivals: u64,
    /// Open timesteps anchored by a reference frame, by anchor time.
    anchors: BTreeMap<u64, Slot>,
    /// Groups of frames near no anchor, in start order; the last may grow.
    groups: Vec<Slot>,
    last_emitted_key: Option<u64>,
    next_index: usize,
    report: SyncReport,
}

impl Synchronizer {
    /// `reference` indexes `cameras`; an out-of-range reference is clamped
    /// to camera 0 (see `reference_camera`).
    pub fn new(cameras: &[CameraStream], reference: usize, config: SyncConfig) -> Synchronizer {
        let count = cameras.len().max(1);
        let reference = if reference < cameras.len() {
            reference
        } else {
            0
        };
        let period = cameras
            .get(reference)
            .and_then(|c| median_period_ns(&c.timestamps_ns))
            .or_else(|| {
                // The reference has < 2 frames: fall back to the fastest camera.
                cameras
                    .iter()
                    .filter_map(|c| median_period_ns(&c.timestamps_ns))
                    .min()
            });
        let tolerance_ns = config.tolerance_ns.unwrap_or_else(|| match period {
            Some(p) => (p as f64 * config.tolerance_fraction).round() as u64,
            // No camera has two frames: everything is one moment.
            None => u64::MAX / 4,
        });
        let max_wait_ns = config
            .max_wait_ns
            .unwrap_or_else(|| period.map_or(1_000_000_000, |p| (20 * p).max(1_000_000_000)));
        Synchronizer {
            reference,
            tolerance_ns,
            max_wait_ns,
            expected: (0..count)
                .map(|c| cameras.get(c).map_or(0, |s| s.frame_count))
                .collect(),
            seen: vec![0; count],
            latest: vec![None; count],
            first_seen_ns: None,
            newest_ns: None,
            horizon_ns: 0,
            finished: false,
            batch: false,
            pending: BTreeMap::new(),
            arrivals: 0,
            anchors: BTreeMap::new(),
            groups: Vec::new(),
            last_emitted_key: None,
            next_index: 0,
            report: SyncReport {
                reference,
                tolerance_ns,
                missing_per_camera: vec![0; count],
                dropped_per_camera: vec![0; count],
                ..SyncReport::default()
            },
        }
    }

    pub fn tolerance_ns(&self) -> u64 {
        self.tolerance_ns
    }

    pub fn reference(&self) -> usize {
        self.reference
    }

    /// Frames held, waiting for their timestep to complete.
    pub fn frames_in_flight(&self) -> usize {
        self.pending.len()
            + self
                .anchors
                .values()
                .chain(self.groups.iter())
                .map(|s| s.frames.iter().flatten().count())
                .sum::<usize>()
    }

    pub fn report(&self) -> SyncReport {
        self.report.clone()
    }

    /// Add one frame; returns the timesteps it completed, in time order.
    pub fn push(&mut self, frame: Frame) -> Vec<Timestep> {
        self.report.frames_in += 1;
        let camera = frame.camera;
        let t = frame.timestamp_ns;
        if camera >= self.seen.len() {
            self.report.dropped_unknown_camera += 1;
            return self.advance();
        }
        self.seen[camera] += 1;
        self.latest[camera] = Some(self.latest[camera].map_or(t, |l| l.max(t)));
        self.first_seen_ns.get_or_insert(t);
        self.newest_ns = Some(self.newest_ns.map_or(t, |n| n.max(t)));

        if self
            .last_emitted_key
            .is_some_and(|k| t <= k.saturating_add(self.tolerance_ns))
        {
            // Only a camera that stalled past max_wait gets here: its
            // timestep has been emitted already.
            self.drop_frame(camera, Drop::Late);
        } else if camera == self.reference {
            if self.anchors.contains_key(&t) {
                self.drop_frame(camera, Drop::Duplicate);
            } else {
                let mut frames = vec![None; self.seen.len()];
                frames[camera] = Some(frame);
                self.anchors.insert(
                    t,
                    Slot {
                        key_ns: t,
                        anchored: true,
                        frames,
                    },
                );
            }
        } else {
            self.pending.insert((t, camera, self.arrivals), frame);
        }
        self.arrivals += 1;
        self.advance()
    }

    /// A frame of `camera` that could not be read (a `FrameError`): it
    /// still counts towards the camera's frames from the scan, so the
    /// camera stops holding back emission after its last frame.
    pub fn skip_unreadable(&mut self, camera: usize) -> Vec<Timestep> {
        if let Some(seen) = self.seen.get_mut(camera) {
            *seen += 1;
        }
        self.advance()
    }

    /// No more frames: emit everything still open.
    pub fn finish(&mut self) -> Vec<Timestep> {
        self.finished = true;
        self.advance()
    }

    /// Whether everything within `margin` after `t` is known.
    fn settled(&self, t: u64, margin: u64) -> bool {
        self.finished || (!self.batch && t.saturating_add(margin) < self.horizon_ns)
    }

    fn update_horizon(&mut self) {
        let Some(newest) = self.newest_ns else { return };
        let mut horizon = u64::MAX;
        for camera in 0..self.seen.len() {
            let done = self.seen[camera] >= self.expected[camera];
            let since = self.latest[camera].or(self.first_seen_ns).unwrap_or(newest);
            let stalled = newest.saturating_sub(since) > self.max_wait_ns;
            if done || stalled {
                continue;
            }
            horizon = horizon.min(self.latest[camera].unwrap_or(0));
        }
        self.horizon_ns = self.horizon_ns.max(horizon);
    }

    fn advance(&mut self) -> Vec<Timestep> {
        self.update_horizon();
        // Assign settled frames in (time, camera, arrival) order.
        while let Some(&(t, _, _)) = self.pending.keys().next() {
            if !self.settled(t, self.tolerance_ns) {
                break;
            }
            if let Some((_, frame)) = self.pending.pop_first() {
                self.assign(frame);
            }
        }
        self.emit_ready()
    }

    fn assign(&mut self, frame: Frame) {
        let (t, camera, tolerance) = (frame.timestamp_ns, frame.camera, self.tolerance_ns);
        let range = t.saturating_sub(tolerance)..=t.saturating_add(tolerance);
        // Nearest anchor; on a tie the earlier one (first seen while scanning).
        let nearest = self
            .anchors
            .range(range)
            .map(|(&key, _)| key)
            .min_by_key(|&key| key.abs_diff(t));
        let slot = match nearest {
            Some(key) => self.anchors.get_mut(&key),
            None => {
                let joins_last = self
                    .groups
                    .last()
                    .is_some_and(|g| t <= g.key_ns.saturating_add(tolerance));
                if !joins_last {
                    self.groups.push(Slot {
                        key_ns: t,
                        anchored: false,
                        frames: vec![None; self.seen.len()],
                    });
                }
                self.groups.last_mut()
            }
        };
        let Some(slot) = slot else { return };
        let key = slot.key_ns;
        let kept = match &slot.frames[camera] {
            None => true,
            // Strictly nearer replaces; a tie keeps the earlier frame.
            Some(existing) => t.abs_diff(key) < existing.timestamp_ns.abs_diff(key),
        };
        if kept {
            let replaced = slot.frames[camera].replace(frame).is_some();
            if replaced {
                self.drop_frame(camera, Drop::Duplicate);
            }
        } else {
            self.drop_frame(camera, Drop::Duplicate);
        }
    }

    fn emit_ready(&mut self) -> Vec<Timestep> {
        let two_tolerances = self.tolerance_ns.saturating_mul(2);
        let mut out = Vec::new();
        loop {
            let anchor_key = self.anchors.keys().next().copied();
            let group_key = self.groups.first().map(|g| g.key_ns);
            let (key, from_anchor) = match (anchor_key, group_key) {
                (Some(a), Some(g)) if g < a => (g, false),
                (Some(a), _) => (a, true),
                (None, Some(g)) => (g, false),
                (None, None) => break,
            };
            if !self.settled(key, two_tolerances) {
                break;
            }
            let slot = if from_anchor {
                self.anchors.remove(&key)
            } else {
                Some(self.groups.remove(0))
            };
            let Some(slot) = slot else { break };
            out.push(self.make_timestep(slot));
        }
        out
    }

    fn make_timestep(&mut self, slot: Slot) -> Timestep {
        let times: Vec<u64> = slot
            .frames
            .iter()
            .flatten()
            .map(|f| f.timestamp_ns)
            .collect();
        let time_ns = if slot.anchored {
            slot.key_ns
        } else {
            (times.iter().map(|&t| t as u128).sum::<u128>() / times.len().max(1) as u128) as u64
        };
        let report = &mut self.report;
        report.timesteps += 1;
        report.frames_used += times.len() as u64;
        if let (Some(lo), Some(hi)) = (times.iter().min(), times.iter().max()) {
            report.max_skew_ns = report.max_skew_ns.max(hi - lo);
        }
        if slot.frames.iter().all(Option::is_some) {
            report.complete_timesteps += 1;
        } else {
            report.partial_timesteps += 1;
            if !slot.anchored {
                report.timesteps_without_reference += 1;
            }
            for (camera, frame) in slot.frames.iter().enumerate() {
                if frame.is_none() {
                    report.missing_per_camera[camera] += 1;
                }
            }
        }
        self.last_emitted_key = Some(slot.key_ns);
        let index = self.next_index;
        self.next_index += 1;
        Timestep {
            index,
            time_ns,
            frames: slot.frames,
        }
    }

    fn drop_frame(&mut self, camera: usize, why: Drop) {
        match why {
            Drop::Duplicate => self.report.dropped_duplicates += 1,
            Drop::Late => self.report.dropped_late += 1,
        }
        if let Some(n) = self.report.dropped_per_camera.get_mut(camera) {
            *n += 1;
        }
    }
}

enum Drop {
    Duplicate,
    Late,
}

/// Synchronize a whole list of frames at once (everything held until the
/// end); the reference behaviour the streaming `Synchronizer` reproduces.
pub fn synchronize_all(
    cameras: &[CameraStream],
    reference: usize,
    config: SyncConfig,
    frames: impl IntoIterator<Item = Frame>,
) -> (Vec<Timestep>, SyncReport) {
    let mut synchronizer = Synchronizer::new(cameras, reference, config);
    synchronizer.batch = true;
    let mut timesteps = Vec::new();
    for frame in frames {
        timesteps.extend(synchronizer.push(frame));
    }
    timesteps.extend(synchronizer.finish());
    (timesteps, synchronizer.report())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use image::RgbImage;

    pub(crate) fn camera(name: &str, timestamps_ns: Vec<u64>) -> CameraStream {
        CameraStream {
            name: name.to_string(),
            topic: format!("/camera/{name}/image"),
            frame_id: format!("{name}_optical"),
            frame_count: timestamps_ns.len() as u64,
            timestamps_ns,
            width: 4,
            height: 4,
            intrinsics: None,
            calibration_topic: None,
            calibration_changes: false,
            base_frame: None,
            base_from_cam: None,
        }
    }

    pub(crate) fn frame(camera: usize, timestamp_ns: u64) -> Frame {
        Frame {
            camera,
            frame_id: String::new(),
            timestamp_ns,
            log_time_ns: timestamp_ns,
            index: 0,
            image: RgbImage::new(4, 4),
        }
    }

    const MS: u64 = 1_000_000;

    /// Three cameras at 10 Hz: camera 1 skewed +8 ms, camera 2 skewed -12 ms
    /// and missing at t = 300 ms; camera 1 sends a second frame for 500 ms.
    fn skewed_rig() -> (Vec<CameraStream>, Vec<Frame>) {
        let mut times: Vec<Vec<u64>> = vec![Vec::new(); 3];
        let mut frames = Vec::new();
        for step in 0..10u64 {
            let t = 1_000 * MS + step * 100 * MS;
            let mut push = |camera: usize, ts: u64| {
                times[camera].push(ts);
                frames.push(frame(camera, ts));
            };
            push(0, t);
            push(1, t + 8 * MS);
            if step == 5 {
                push(1, t + 30 * MS); // duplicate: farther than the +8 ms one
            }
            if step != 3 {
                push(2, t - 12 * MS);
            }
        }
        let cameras = vec![
            camera("front", times[0].clone()),
            camera("left", times[1].clone()),
            camera("right", times[2].clone()),
        ];
        (cameras, frames)
    }

    fn summary(timesteps: &[Timestep]) -> Vec<(usize, u64, Vec<Option<u64>>)> {
        timesteps
            .iter()
            .map(|ts| {
                (
                    ts.index,
                    ts.time_ns,
                    ts.frames
                        .iter()
                        .map(|f| f.as_ref().map(|f| f.timestamp_ns))
                        .collect(),
                )
            })
            .collect()
    }

    #[test]
    fn median_period_and_default_tolerance() {
        assert_eq!(median_period_ns(&[0, 100, 200, 310, 400]), Some(100));
        assert_eq!(median_period_ns(&[5]), None);
        let (cameras, _) = skewed_rig();
        let sync = Synchronizer::new(&cameras, 0, SyncConfig::default());
        assert_eq!(sync.tolerance_ns(), 50 * MS);
        let sync = Synchronizer::new(
            &cameras,
            0,
            SyncConfig {
                tolerance_ns: Some(20 * MS),
                ..SyncConfig::default()
            },
        );
        assert_eq!(sync.tolerance_ns(), 20 * MS);
    }

    #[test]
    fn skew_duplicate_and_missing_camera_are_reported() {
        let (cameras, frames) = skewed_rig();
        let (timesteps, report) = synchronize_all(&cameras, 0, SyncConfig::default(), frames);
        assert_eq!(timesteps.len(), 10);
        assert_eq!(report.timesteps, 10);
        assert_eq!(report.complete_timesteps, 9);
        assert_eq!(report.partial_timesteps, 1);
        assert_eq!(report.timesteps_without_reference, 0);
        assert_eq!(report.missing_per_camera, vec![0, 0, 1]);
        assert_eq!(report.dropped_duplicates, 1);
        assert_eq!(report.dropped_per_camera, vec![0, 1, 0]);
        assert_eq!(report.frames_in, 30);
        assert_eq!(report.frames_used, 29);
        assert_eq!(report.max_skew_ns, 20 * MS);
        for (step, ts) in timesteps.iter().enumerate() {
            let t = 1_000 * MS + step as u64 * 100 * MS;
            assert_eq!(ts.index, step);
            assert_eq!(ts.time_ns, t);
            let left = ts.frames[1].as_ref().expect("left present");
            assert_eq!(left.timestamp_ns, t + 8 * MS, "nearer duplicate kept");
            assert_eq!(ts.frames[2].is_none(), step == 3);
        }
        let lines = report.summary(&cameras);
        assert!(lines.iter().any(|l| l.contains("right missing in 1")));
        assert!(lines.iter().any(|l| l.contains("1 duplicates")));
    }

    #[test]
    fn missing_reference_frame_makes_a_timestep_without_it() {
        let (cameras, frames) = skewed_rig();
        let frames: Vec<Frame> = frames
            .into_iter()
            .filter(|f| !(f.camera == 0 && f.timestamp_ns == 1_600 * MS))
            .collect();
        let (timesteps, report) = synchronize_all(&cameras, 0, SyncConfig::default(), frames);
        assert_eq!(timesteps.len(), 10);
        assert_eq!(report.timesteps_without_reference, 1);
        let orphan = &timesteps[6];
        assert!(orphan.frames[0].is_none());
        // Mean of the +8 ms and -12 ms frames.
        assert_eq!(orphan.time_ns, 1_598 * MS);
        assert_eq!(report.missing_per_camera, vec![1, 0, 1]);
    }

    #[test]
    fn streaming_equals_batch_and_bounds_memory() {
        let (cameras, frames) = skewed_rig();
        // Log order only roughly by time: swap neighbours across cameras.
        let mut shuffled = frames.clone();
        for i in (0..shuffled.len() - 1).step_by(3) {
            if shuffled[i].camera != shuffled[i + 1].camera {
                shuffled.swap(i, i + 1);
            }
        }
        let (batch, batch_report) =
            synchronize_all(&cameras, 0, SyncConfig::default(), shuffled.clone());
        let mut sync = Synchronizer::new(&cameras, 0, SyncConfig::default());
        let mut streamed = Vec::new();
        let mut emitted_before_end = 0;
        let mut most_in_flight = 0;
        for frame in shuffled {
            let out = sync.push(frame);
            emitted_before_end += out.len();
            streamed.extend(out);
            most_in_flight = most_in_flight.max(sync.frames_in_flight());
        }
        streamed.extend(sync.finish());
        assert_eq!(summary(&streamed), summary(&batch));
        assert_eq!(sync.report(), batch_report);
        // Streaming really streams: timesteps came out before the end, and
        // only a few timesteps' frames were ever held.
        assert!(emitted_before_end >= 7, "{emitted_before_end}");
        assert!(most_in_flight <= 4 * 3, "{most_in_flight}");
        // Also without trusting the scan's frame counts (no camera is ever
        // "done": only the horizon of latest timestamps releases frames).
        let unknown_counts: Vec<CameraStream> = cameras
            .iter()
            .map(|c| CameraStream {
                frame_count: u64::MAX,
                ..c.clone()
            })
            .collect();
        let mut sync = Synchronizer::new(&unknown_counts, 0, SyncConfig::default());
        let mut streamed = Vec::new();
        for frame in frames.clone() {
            streamed.extend(sync.push(frame));
        }
        streamed.extend(sync.finish());
        let (batch, _) = synchronize_all(&cameras, 0, SyncConfig::default(), frames);
        assert_eq!(summary(&streamed), summary(&batch));
    }

    #[test]
    fn stalled_camera_does_not_hold_everything() {
        // Camera 1 sends one frame and then nothing: after max_wait the
        // others' timesteps come out without it.
        let ref_times: Vec<u64> = (0..40).map(|i| i * 100 * MS).collect();
        let cameras = vec![
            camera("front", ref_times.clone()),
            camera("rear", vec![0, 100 * MS, 200 * MS]),
        ];
        let mut sync = Synchronizer::new(&cameras, 0, SyncConfig::default());
        let mut out = sync.push(frame(1, 0));
        for &t in &ref_times {
            out.extend(sync.push(frame(0, t)));
        }
        assert!(out.len() > 10, "{}", out.len());
        assert!(sync.frames_in_flight() < 25);
        // A frame from the stalled camera for an emitted timestep is late.
        out.extend(sync.push(frame(1, 100 * MS)));
        out.extend(sync.finish());
        assert_eq!(out.len(), 40);
        assert_eq!(sync.report().dropped_late, 1);
        assert_eq!(sync.report().missing_per_camera, vec![0, 39]);
    }

    #[test]
    fn finished_and_empty_cameras_do_not_hold_emission() {
        // Camera 1 has no frames in the log; camera 0's last frame cannot be
        // decoded. Everything comes out without finish().
        let times: Vec<u64> = (0..5).map(|i| i * 100 * MS).collect();
        let cameras = vec![camera("front", times.clone()), camera("rear", vec![])];
        let mut sync = Synchronizer::new(&cameras, 0, SyncConfig::default());
        let mut out = Vec::new();
        for &t in &times[..4] {
            out.extend(sync.push(frame(0, t)));
        }
        assert!(out.len() < 4);
        out.extend(sync.skip_unreadable(0));
        assert_eq!(out.len(), 4);
        assert!(sync.finish().is_empty());
    }

    #[test]
    fn unknown_camera_and_duplicate_reference_are_dropped() {
        let cameras = vec![camera("front", vec![0, 100 * MS])];
        let (timesteps, report) = synchronize_all(
            &cameras,
            0,
            SyncConfig::default(),
            vec![frame(0, 0), frame(0, 0), frame(7, 0), frame(0, 100 * MS)],
        );
        assert_eq!(timesteps.len(), 2);
        assert_eq!(report.dropped_duplicates, 1);
        assert_eq!(report.dropped_unknown_camera, 1);
        assert_eq!(report.complete_timesteps, 2);
    }
}
