//! Cutting timesteps into overlapping windows of T timesteps × C cameras,
//! letterboxed to the model size with per-frame metadata.

use std::collections::{HashMap, VecDeque};

use image::RgbImage;
use nalgebra::Isometry3;
use rayon::prelude::*;
use serde::Serialize;

use super::letterbox::Letterbox;
use super::metadata::{MetadataSelection, RigGeometry};
use super::sync::Timestep;
use super::RigError;
use crate::camera::Intrinsics;
use crate::log::{CameraStream, Frame};
use crate::model::FrameMetadata;

/// Frames one model call takes by default (memory grows with it).
pub const DEFAULT_FRAME_BUDGET: usize = 24;

/// How windows are cut; see [`WindowConfig::plan`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WindowConfig {
    /// Timesteps per window; None: as many as the frame budget allows.
    pub timesteps: Option<usize>,
    /// Timesteps between consecutive window starts; None: half a window.
    pub stride: Option<usize>,
    /// Most frames (timesteps × cameras) in one window.
    pub frame_budget: usize,
}

impl Default for WindowConfig {
    fn default() -> Self {
        WindowConfig {
            timesteps: None,
            stride: None,
            frame_budget: DEFAULT_FRAME_BUDGET,
        }
    }
}

/// The resolved window shape.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WindowPlan {
    pub cameras: usize,
    pub timesteps: usize,
    pub stride: usize,
    pub frame_budget: usize,
    /// What was adjusted and why (e.g. a stride clamped to keep overlap).
    pub notes: Vec<String>,
}

impl WindowConfig {
    /// T = max(1, budget / C) unless given; stride clamped to [1, T - 1] so
    /// consecutive windows share at least one timestep (stride 1 when T = 1).
    pub fn plan(&self, cameras: usize) -> Result<WindowPlan, RigError> {
        if cameras == 0 {
            return Err(RigError::NoCameras);
        }
        let timesteps = self
            .timesteps
            .unwrap_or_else(|| (self.frame_budget / cameras).max(1));
        if timesteps == 0 {
            return Err(RigError::Window {
                why: "a window needs at least one timestep".into(),
            });
        }
        // Checked: a huge --window-timesteps must not wrap below the budget.
        let frames = timesteps.checked_mul(cameras);
        if frames.is_none_or(|frames| frames > self.frame_budget) {
            return Err(RigError::Window {
                why: format!(
                    "{timesteps} timesteps x {cameras} cameras = {} frames per window exceeds the frame budget of {}; raise the budget or use fewer timesteps",
                    frames.map_or_else(|| "more".to_string(), |f| f.to_string()),
                    self.frame_budget
                ),
            });
        }
        let mut notes = Vec::new();
        let most = timesteps.saturating_sub(1).max(1);
        let stride = match self.stride {
            None => timesteps.div_ceil(2).clamp(1, most),
            Some(0) => {
                notes.push("stride 0 is not a stride; using 1".to_string());
                1
            }
            Some(s) if s > most => {
                notes.push(if timesteps == 1 {
                    format!("stride {s} with 1-timestep windows would skip timesteps; using 1")
                } else {
                    format!(
                        "stride {s} with {timesteps}-timestep windows leaves no overlap between windows; using {most}"
                    )
                });
                most
            }
            Some(s) => s,
        };
        Ok(WindowPlan {
            cameras,
            timesteps,
            stride,
            frame_budget: self.frame_budget,
            notes,
        })
    }
}

/// One frame of a window, ready for the model (plain data, no tensors).
#[derive(Debug, Clone)]
pub struct WindowFrame {
    /// Index into `LogInfo::cameras`.
    pub camera: usize,
    /// `Timestep::index` of the frame's timestep.
    pub timestep: usize,
    pub timestamp_ns: u64,
    /// 3×H×W (CHW) in [0, 1], 0 in the letterbox padding.
    pub image: Vec<f32>,
    /// H×W, 1 where the pixel shows the camera image.
    pub valid: Vec<u8>,
    pub letterbox: Letterbox,
    /// Calibration at the frame's image size, when the log has one.
    pub source_intrinsics: Option<Intrinsics>,
    /// The same camera at model resolution (through the letterbox).
    pub model_intrinsics: Option<Intrinsics>,
    /// Metric pose in the rig frame (the reference camera's frame).
    pub ref_from_cam_rig: Option<Isometry3<f64>>,
    pub metadata: FrameMetadata,
    /// Letterboxed model-size RGB8, for colouring points.
    pub colors: RgbImage,
}

/// T timesteps × C cameras for one model call.
#[derive(Debug, Clone)]
pub struct RigWindow {
    pub index: usize,
    /// `Timestep::index` of the window's first timestep.
    pub first_timestep: usize,
    pub timesteps: Vec<usize>,
    /// The reference camera at the first timestep first (when present),
    /// then timestep-major in camera order; missing frames skipped.
    pub frames: Vec<WindowFrame>,
}

struct PreparedTimestep {
    index: usize,
    time_ns: u64,
    frames: Vec<WindowFrame>,
}

/// Streaming windows: push timesteps, get windows as soon as they are full.
pub struct Windower {
    plan: WindowPlan,
    reference: usize,
    model_width: u32,
    model_height: u32,
    selection: MetadataSelection,
    /// Calibration per camera (as logged, at the calibration's size).
    calibrations: Vec<Option<Intrinsics>>,
    rig: RigGeometry,
    /// Rig raymaps by (camera, source width, source height).
    raymaps: HashMap<(usize, u32, u32), Vec<f32>>,
    buffer: VecDeque<PreparedTimestep>,
    /// Stream position of `buffer[0]`.
    buffer_start: usize,
    pushed: usize,
    next_start: usize,
    /// Position one past the last emitted window's last timestep.
    emitted_end: usize,
    next_window: usize,
    warnings: Vec<String>,
    /// A step between timesteps longer than this is a gap in the log, which
    /// no window spans ([`gap_threshold_ns`]).
    gap_ns: u64,
    /// Stream position of the first timestep after the last gap.
    segment_start: usize,
}

/// The longest step between timesteps (s) that a window may span whatever
/// the frame rate: the model was trained on steps of up to 0.8 s.
pub const GAP_MIN_S: f64 = 1.0;
/// ... and in frame periods of the reference camera, for slow logs.
pub const GAP_PERIODS: f64 = 3.0;

/// The step between timesteps beyond which the log has a gap: the longer of
/// [`GAP_MIN_S`] and [`GAP_PERIODS`] of the reference camera's median frame
/// period. Frames seconds apart share nothing a window could use, and the
/// placement's road steps and speed hold assume the car moved a step's
/// worth between them.
pub fn gap_threshold_ns(reference: &CameraStream) -> u64 {
    let period_ns = super::sync::median_period_ns(&reference.timestamps_ns).unwrap_or(0);
    (GAP_MIN_S * 1e9).max(GAP_PERIODS * period_ns as f64) as u64
}

impl Windower {
    /// Fails when the window shape does not fit the budget or `rig`
    /// metadata is selected without calibration and extrinsics.
    pub fn new(
        cameras: &[CameraStream],
        reference: usize,
        config: &WindowConfig,
        model_width: usize,
        model_height: usize,
        metadata: MetadataSelection,
    ) -> Result<Windower, RigError> {
        if reference >= cameras.len() {
            return Err(RigError::BadReference {
                reference,
                cameras: cameras.len(),
            });
        }
        let plan = config.plan(cameras.len())?;
        metadata.check(cameras, reference)?;
        let model_size = |size: usize| {
            u32::try_from(size)
                .ok()
                .filter(|&s| s > 0)
                .ok_or_else(|| RigError::ImageSize {
                    what: format!("model input size {model_width}x{model_height} is not usable"),
                })
        };
        Ok(Windower {
            plan,
            reference,
            model_width: model_size(model_width)?,
            model_height: model_size(model_height)?,
            selection: metadata,
            calibrations: cameras.iter().map(|c| c.intrinsics.clone()).collect(),
            rig: RigGeometry::from_cameras(cameras, reference),
            raymaps: HashMap::new(),
            buffer: VecDeque::new(),
            buffer_start: 0,
            pushed: 0,
            next_start: 0,
            emitted_end: 0,
            next_window: 0,
            warnings: Vec::new(),
            gap_ns: gap_threshold_ns(&cameras[reference]),
            segment_start: 0,
        })
    }

    pub fn plan(&self) -> &WindowPlan {
        &self.plan
    }

    /// Rig poses and the normalization scale (metres per rig unit).
    pub fn rig(&self) -> &RigGeometry {
        &self.rig
    }

    /// Metres per normalized rig unit, to restore metric scale downstream.
    pub fn rig_scale_m_per_unit(&self) -> f64 {
        self.rig.scale_m_per_unit
    }

    pub fn metadata(&self) -> MetadataSelection {
        self.selection
    }

    /// Frames that could not be prepared (skipped), in words.
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }

    /// Add the next timestep; returns the windows it completed.
    /// After a gap ([`gap_threshold_ns`]) the timesteps before it are
    /// finished as at the log's end and windows start afresh.
    pub fn push(&mut self, timestep: Timestep) -> Vec<RigWindow> {
        let mut windows = Vec::new();
        // The buffer always holds the last timestep pushed.
        if let Some(last_ns) = self.buffer.back().map(|t| t.time_ns) {
            let step_ns = timestep.time_ns.saturating_sub(last_ns);
            if step_ns > self.gap_ns {
                windows.extend(self.finish());
                self.warnings.push(format!(
                    "gap of {:.2} s in the log before timestep {} (longer than {:.2} s): no window spans it, and the trajectory is carried across it at the last velocity",
                    step_ns as f64 * 1e-9,
                    timestep.index,
                    self.gap_ns as f64 * 1e-9
                ));
                self.buffer.clear();
                self.buffer_start = self.pushed;
                self.segment_start = self.pushed;
                self.next_start = self.pushed;
            }
        }
        let prepared = self.prepare(timestep);
        self.buffer.push_back(prepared);
        self.pushed += 1;
        while self.next_start + self.plan.timesteps <= self.pushed {
            let start = self.next_start;
            windows.extend(self.cut(start, start + self.plan.timesteps));
            self.next_start += self.plan.stride;
        }
        // Only the last T timesteps can still be part of a window.
        let keep_from = self.pushed.saturating_sub(self.plan.timesteps);
        while self.buffer_start < keep_from && !self.buffer.is_empty() {
            self.buffer.pop_front();
            self.buffer_start += 1;
        }
        windows
    }

    /// No more timesteps: a last window ending at the last timestep, if the
    /// regular windows did not reach it.
    pub fn finish(&mut self) -> Vec<RigWindow> {
        if self.pushed == 0 || self.emitted_end == self.pushed {
            return Vec::new();
        }
        let start = self
            .pushed
            .saturating_sub(self.plan.timesteps)
            .max(self.segment_start);
        self.cut(start, self.pushed).into_iter().collect()
    }

    fn source_intrinsics(&self, camera: usize, width: u32, height: u32) -> Option<Intrinsics> {
        let calibration = self.calibrations.get(camera)?.as_ref()?;
        let (cw, ch) = (calibration.width, calibration.height);
        Some(if cw == 0 || ch == 0 || (cw, ch) == (width, height) {
            Intrinsics {
                width,
                height,
                ..calibration.clone()
            }
        } else {
            // Calibrated at another resolution (e.g. images published
            // downscaled): the same optics at the image's size.
            calibration.scaled_and_shifted(
                width as f64 / cw as f64,
                height as f64 / ch as f64,
                0.0,
                0.0,
                width,
                height,
            )
        })
    }

    fn prepare(&mut self, timestep: Timestep) -> PreparedTimestep {
        // Raymaps depend only on camera and image size: build missing ones
        // here, serially, so the parallel part below only reads the cache.
        if self.selection.rig {
            for frame in timestep.frames.iter().flatten() {
                let key = (frame.camera, frame.image.width(), frame.image.height());
                if self.raymaps.contains_key(&key) {
                    continue;
                }
                let raymap = Letterbox::new(key.1, key.2, self.model_width, self.model_height)
                    .ok()
                    .zip(self.source_intrinsics(key.0, key.1, key.2))
                    .and_then(|(letterbox, source)| {
                        self.rig
                            .rig_raymap(key.0, &letterbox.intrinsics_to_model(&source))
                    });
                if let Some(raymap) = raymap {
                    self.raymaps.insert(key, raymap);
                }
            }
        }
        let index = timestep.index;
        let results: Vec<Result<WindowFrame, String>> = timestep
            .frames
            .into_par_iter()
            .flatten()
            .map(|frame| self.prepare_frame(index, frame))
            .collect();
        let mut frames = Vec::with_capacity(results.len());
        for result in results {
            match result {
                Ok(frame) => frames.push(frame),
                Err(warning) => self.warnings.push(warning),
            }
        }
        PreparedTimestep {
            index,
            time_ns: timestep.time_ns,
            frames,
        }
    }

    fn prepare_frame(&self, timestep: usize, frame: Frame) -> Result<WindowFrame, String> {
        let (width, height) = (frame.image.width(), frame.image.height());
        let skipped = |why: String| {
            format!(
                "camera {} frame {} (timestamp {} ns) skipped: {why}",
                frame.camera, frame.index, frame.timestamp_ns
            )
        };
        let letterbox = Letterbox::new(width, height, self.model_width, self.model_height)
            .map_err(|e| skipped(e.to_string()))?;
        let boxed = letterbox
            .apply(&frame.image)
            .map_err(|e| skipped(e.to_string()))?;
        let source_intrinsics = self.source_intrinsics(frame.camera, width, height);
        let model_intrinsics = source_intrinsics
            .as_ref()
            .map(|source| letterbox.intrinsics_to_model(source));
        let rig_raymap = if self.selection.rig {
            // Windower::new checked calibration and extrinsics for every camera.
            Some(
                self.raymaps
                    .get(&(frame.camera, width, height))
                    .cloned()
                    .ok_or_else(|| skipped("no rig raymap for this camera".into()))?,
            )
        } else {
            None
        };
        Ok(WindowFrame {
            camera: frame.camera,
            timestep,
            timestamp_ns: frame.timestamp_ns,
            image: boxed.image,
            valid: boxed.valid,
            letterbox,
            source_intrinsics,
            model_intrinsics,
            ref_from_cam_rig: self.rig.ref_from_cam.get(frame.camera).copied().flatten(),
            metadata: FrameMetadata {
                frame_index: 0,
                camera_id: None,
                time_s: None,
                rig_raymap,
            },
            colors: boxed.colors,
        })
    }

    /// The window over stream positions [start, end).
    fn cut(&mut self, start: usize, end: usize) -> Option<RigWindow> {
        let first = start.checked_sub(self.buffer_start)?;
        let last = end.checked_sub(self.buffer_start)?;
        let timesteps: Vec<&PreparedTimestep> = self.buffer.range(first..last).collect();
        let first_time_ns = timesteps.first()?.time_ns;
        // Reference camera at the first timestep first, the rest in order.
        let mut ordered: Vec<&WindowFrame> = Vec::new();
        let lead = timesteps[0]
            .frames
            .iter()
            .position(|f| f.camera == self.reference);
        if let Some(lead) = lead {
            ordered.push(&timesteps[0].frames[lead]);
        }
        for (position, timestep) in timesteps.iter().enumerate() {
            for (slot, frame) in timestep.frames.iter().enumerate() {
                if !(position == 0 && Some(slot) == lead) {
                    ordered.push(frame);
                }
            }
        }
        self.emitted_end = end;
        if ordered.is_empty() {
            self.warnings.push(format!(
                "window over timesteps {}..={} has no usable frames; skipped",
                timesteps[0].index,
                timesteps[timesteps.len() - 1].index
            ));
            return None;
        }
        let frames = ordered
            .into_iter()
            .enumerate()
            .map(|(frame_index, frame)| {
                let mut frame = frame.clone();
                frame.metadata.frame_index = frame_index;
                if self.selection.cam {
                    frame.metadata.camera_id = Some(frame.camera);
                }
                if self.selection.time {
                    // Signed: a camera may fire slightly before the reference.
                    let offset_ns = frame.timestamp_ns as i128 - first_time_ns as i128;
                    frame.metadata.time_s = Some(offset_ns as f64 / 1e9);
                }
                frame
            })
            .collect();
        let window = RigWindow {
            index: self.next_window,
            first_timestep: timesteps[0].index,
            timesteps: timesteps.iter().map(|t| t.index).collect(),
            frames,
        };
        self.next_window += 1;
        Some(window)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::raymap::Raymap;
    use crate::rig::sync::tests::{camera, frame};
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    const MS: u64 = 1_000_000;

    fn rig_cameras() -> Vec<CameraStream> {
        let base_from = |x: f64, yaw: f64| {
            Isometry3::from_parts(
                Translation3::new(x, 0.3, 1.4),
                UnitQuaternion::from_axis_angle(&Vector3::y_axis(), yaw),
            )
        };
        ["front", "left", "right"]
            .iter()
            .enumerate()
            .map(|(i, name)| CameraStream {
                intrinsics: Some(Intrinsics::centered(96, 144, 70.0, 70.0)),
                base_frame: Some("base_link".into()),
                base_from_cam: Some(base_from(i as f64, i as f64 * 0.8)),
                width: 96,
                height: 144,
                ..camera(name, vec![])
            })
            .collect()
    }

    fn timestep(index: usize, cameras: usize, missing: Option<usize>) -> Timestep {
        let time_ns = 1_000 * MS + index as u64 * 100 * MS;
        Timestep {
            index,
            time_ns,
            frames: (0..cameras)
                .map(|c| {
                    (Some(c) != missing).then(|| Frame {
                        image: RgbImage::from_pixel(96, 144, image::Rgb([10 * c as u8, 0, 0])),
                        ..frame(c, time_ns + c as u64 * MS)
                    })
                })
                .collect(),
        }
    }

    /// A windower over [`rig_cameras`] with windows of `timesteps` at
    /// `stride`, and a frame budget they fill exactly.
    fn rig_windower(
        reference: usize,
        timesteps: usize,
        stride: usize,
        selection: MetadataSelection,
    ) -> Windower {
        let cameras = rig_cameras();
        let config = WindowConfig {
            timesteps: Some(timesteps),
            stride: Some(stride),
            frame_budget: timesteps * cameras.len(),
        };
        Windower::new(&cameras, reference, &config, 64, 64, selection).expect("windower")
    }

    fn run(windower: &mut Windower, timesteps: Vec<Timestep>) -> Vec<RigWindow> {
        let mut windows = Vec::new();
        for timestep in timesteps {
            windows.extend(windower.push(timestep));
        }
        windows.extend(windower.finish());
        windows
    }

    #[test]
    fn plan_sizes_and_stride_clamping() {
        let config = WindowConfig::default();
        let plan = config.plan(6).expect("plan");
        assert_eq!((plan.timesteps, plan.stride), (4, 2));
        assert!(plan.notes.is_empty());
        let plan = config.plan(1).expect("plan");
        assert_eq!((plan.timesteps, plan.stride), (24, 12));
        let too_many = config.plan(30).expect_err("too many").to_string();
        assert!(too_many.contains("budget"), "{too_many}");
        // Timesteps times cameras past usize::MAX is refused, not wrapped below the budget.
        let wrapping = WindowConfig {
            timesteps: Some(1 << 63),
            frame_budget: 4,
            ..WindowConfig::default()
        };
        let err = wrapping.plan(2).expect_err("overflow").to_string();
        assert!(err.contains("budget"), "{err}");

        let clamped = WindowConfig {
            timesteps: Some(4),
            stride: Some(4),
            ..WindowConfig::default()
        }
        .plan(3)
        .expect("plan");
        assert_eq!(clamped.stride, 3);
        assert!(
            clamped.notes[0].contains("no overlap"),
            "{:?}",
            clamped.notes
        );
        let single = WindowConfig {
            timesteps: Some(1),
            stride: Some(3),
            ..WindowConfig::default()
        }
        .plan(3)
        .expect("plan");
        assert_eq!(single.stride, 1);
        assert_eq!(single.notes.len(), 1);
        let zero = WindowConfig {
            stride: Some(0),
            ..WindowConfig::default()
        }
        .plan(3)
        .expect("plan");
        assert_eq!(zero.stride, 1);
        assert!(WindowConfig {
            timesteps: Some(9),
            ..WindowConfig::default()
        }
        .plan(3)
        .is_err());
    }

    #[test]
    fn windows_overlap_start_with_reference_and_reach_the_end() {
        let mut windower = rig_windower(1, 4, 3, MetadataSelection::ALL);
        let windows = run(
            &mut windower,
            (0..12)
                .map(|i| timestep(i, 3, (i == 5).then_some(2)))
                .collect(),
        );
        let starts: Vec<usize> = windows.iter().map(|w| w.first_timestep).collect();
        // Regular starts 0, 3, 6 (ending at 9); the last window ends at 11.
        assert_eq!(starts, vec![0, 3, 6, 8]);
        for (i, window) in windows.iter().enumerate() {
            assert_eq!(window.index, i);
            assert_eq!(window.timesteps.len(), 4);
            assert!(window.frames.len() <= windower.plan().frame_budget);
            let first = &window.frames[0];
            assert_eq!((first.camera, first.timestep), (1, window.first_timestep));
            assert_eq!(first.metadata.time_s, Some(0.001)); // camera 1 fires 1 ms late
            for (k, frame) in window.frames.iter().enumerate() {
                assert_eq!(frame.metadata.frame_index, k);
                assert_eq!(frame.metadata.camera_id, Some(frame.camera));
                assert_eq!(frame.image.len(), 3 * 64 * 64);
                assert_eq!(frame.valid.len(), 64 * 64);
                assert_eq!(frame.colors.dimensions(), (64, 64));
            }
            // Timestep-major after the lead frame.
            let order: Vec<(usize, usize)> = window.frames[1..]
                .iter()
                .map(|f| (f.timestep, f.camera))
                .collect();
            let mut sorted = order.clone();
            sorted.sort();
            assert_eq!(order, sorted);
            if i > 0 {
                let previous = &windows[i - 1].timesteps;
                let overlap = window
                    .timesteps
                    .iter()
                    .filter(|t| previous.contains(t))
                    .count();
                assert!(overlap >= 1, "window {i} overlap {overlap}");
            }
        }
        assert_eq!(windows.last().and_then(|w| w.timesteps.last()), Some(&11));
        // The partial timestep 5 lacks camera 2: 11 frames in window 1 (3..=6).
        assert_eq!(windows[1].frames.len(), 11);
        assert_eq!(windows[0].frames.len(), 12);
        // Time relative to the window's first timestep.
        let later = windows[1]
            .frames
            .iter()
            .find(|f| f.timestep == 5 && f.camera == 0);
        assert_eq!(later.and_then(|f| f.metadata.time_s), Some(0.2));
    }

    #[test]
    fn short_logs_and_exact_fits() {
        let mut windower = rig_windower(0, 4, 2, MetadataSelection::NONE);
        let windows = run(
            &mut windower,
            (0..2).map(|i| timestep(i, 3, None)).collect(),
        );
        assert_eq!(windows.len(), 1);
        assert_eq!(windows[0].timesteps, vec![0, 1]);
        let frame = &windows[0].frames[0];
        assert_eq!(frame.metadata.camera_id, None);
        assert_eq!(frame.metadata.time_s, None);
        assert_eq!(frame.metadata.rig_raymap, None);

        // 6 timesteps, T 4, stride 2: windows 0..4 and 2..6, nothing extra.
        let mut windower = rig_windower(0, 4, 2, MetadataSelection::NONE);
        let windows = run(
            &mut windower,
            (0..6).map(|i| timestep(i, 3, None)).collect(),
        );
        let starts: Vec<usize> = windows.iter().map(|w| w.first_timestep).collect();
        assert_eq!(starts, vec![0, 2]);
        // Memory: only a window's worth of timesteps is held.
        assert!(windower.buffer.len() <= 4);
    }

    #[test]
    fn no_window_spans_a_gap_in_the_log() {
        let cameras = rig_cameras();
        let mut windower = rig_windower(0, 4, 2, MetadataSelection::ALL);
        // Timesteps 0-6 at 10 Hz, then 3 s without frames, then 7-12.
        let after_gap = |mut timestep: Timestep| {
            timestep.time_ns += 3_000 * MS;
            for frame in timestep.frames.iter_mut().flatten() {
                frame.timestamp_ns += 3_000 * MS;
            }
            timestep
        };
        let timesteps = (0..13)
            .map(|i| timestep(i, 3, None))
            .map(|t| if t.index >= 7 { after_gap(t) } else { t })
            .collect();
        let windows = run(&mut windower, timesteps);
        let spans: Vec<Vec<usize>> = windows.iter().map(|w| w.timesteps.clone()).collect();
        // Before the gap the last window reaches timestep 6, as at a log's
        // end; after it windows start afresh at 7.
        assert_eq!(
            spans,
            vec![
                vec![0, 1, 2, 3],
                vec![2, 3, 4, 5],
                vec![3, 4, 5, 6],
                vec![7, 8, 9, 10],
                vec![9, 10, 11, 12],
            ]
        );
        // Times restart with each window: the first after the gap at 0.
        let first_after = &windows[3].frames[0];
        assert_eq!(first_after.metadata.time_s, Some(0.0));
        let warning = windower.warnings().join("; ");
        assert!(
            warning.contains("gap of 3.10 s") && warning.contains("timestep 7"),
            "{warning}"
        );
        // A step of 0.5 s at 10 Hz is no gap.
        assert_eq!(gap_threshold_ns(&cameras[0]), 1_000 * MS);
        let ten_hz = CameraStream {
            timestamps_ns: (0..10).map(|i| i * 100 * MS).collect(),
            ..cameras[0].clone()
        };
        assert_eq!(gap_threshold_ns(&ten_hz), 1_000 * MS);
        // At 0.5 Hz three periods: 6 s.
        let slow = CameraStream {
            timestamps_ns: (0..10).map(|i| i * 2_000 * MS).collect(),
            ..cameras[0].clone()
        };
        assert_eq!(gap_threshold_ns(&slow), 6_000 * MS);
    }

    #[test]
    fn window_frames_carry_geometry() {
        let cameras = rig_cameras();
        let mut windower = rig_windower(0, 2, 1, MetadataSelection::ALL);
        let windows = run(
            &mut windower,
            (0..2).map(|i| timestep(i, 3, None)).collect(),
        );
        let rig = windower.rig().clone();
        assert!((rig.scale_m_per_unit - 1.5).abs() < 1e-12);
        for frame in &windows[0].frames {
            let model = frame.model_intrinsics.clone().expect("model intrinsics");
            assert_eq!(
                model,
                frame
                    .letterbox
                    .intrinsics_to_model(&cameras[frame.camera].intrinsics.clone().expect("k"))
            );
            let pose = rig.ref_from_cam_normalized[frame.camera].expect("pose");
            let expected = Raymap::from_camera(&model, &pose).to_f32();
            assert_eq!(frame.metadata.rig_raymap.as_ref(), Some(&expected));
            assert_eq!(frame.ref_from_cam_rig, rig.ref_from_cam[frame.camera]);
            // Portrait 96x144 in 64x64, centred exactly: 42 valid columns of 64 rows.
            assert_eq!(frame.valid.iter().filter(|&&v| v == 1).count(), 42 * 64);
        }
        // Reference frame: identity raymap.
        let lead = &windows[0].frames[0];
        assert_eq!(lead.camera, 0);
        let identity = Raymap::identity(lead.model_intrinsics.as_ref().expect("k")).to_f32();
        assert_eq!(lead.metadata.rig_raymap.as_ref(), Some(&identity));
    }

    #[test]
    fn rig_without_extrinsics_is_an_error_naming_the_camera() {
        let mut cameras = rig_cameras();
        cameras[2].base_from_cam = None;
        let error = Windower::new(
            &cameras,
            0,
            &WindowConfig::default(),
            64,
            64,
            MetadataSelection::ALL,
        )
        .err()
        .expect("error");
        assert!(error.to_string().contains("right"), "{error}");
        assert!(Windower::new(
            &cameras,
            0,
            &WindowConfig::default(),
            64,
            64,
            "cam,time".parse().expect("parse"),
        )
        .is_ok());
    }
}
