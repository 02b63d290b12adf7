//! Training samples with ground truth: the [`SampleSource`] interface and
//! its synthetic implementation, which renders windows on the fly.
//!
//! A sample is built in two phases so that the reordering invariants can be
//! tested on their own:
//! 1. [`SynthSource::render_frames`] draws a rig, camera subset, intrinsics
//!    (aspect-ratio crops, focal changes), trajectory, scene seed and
//!    timesteps, and renders every frame (RGB letterboxed to the model size,
//!    exact z-depth at the model's pixel centres).
//! 2. [`assemble`] puts the frames in a given order and expresses every
//!    target in the *first* frame's camera frame (pointmaps, pose raymaps)
//!    or the first frame's camera's rig frame (rig raymaps), normalized by
//!    the window's mean valid depth z̄ (paper §3.4), and attaches metadata.
//!
//! Every random choice comes from one generator seeded by
//! `(seed, step, index)`, so a sample is a pure function of those: resuming
//! a run regenerates exactly the samples it would have seen.

use candle_core::{Device, Tensor};
use nalgebra::{Isometry3, Point3};

use super::augment::augment_image;
use super::config::{SynthSampleConfig, EVAL_SEED_END, TRAIN_SEED_COUNT, TRAIN_SEED_START};
use super::TrainError;
use crate::camera::Intrinsics;
use crate::geometry::Raymap;
use crate::model::{FrameMetadata, ModelConfig, ModelInput};
use crate::rig::Letterbox;
use crate::synth::render::render_view;
use crate::synth::scene::{mix64, Rng, Scene};
use crate::synth::trajectory::{Trajectory, TrajectoryKind};
use crate::synth::RigPreset;

/// Camera frame rate of the synthetic rigs (Hz); timestep strides are
/// multiples of its period.
const FRAME_RATE_HZ: f64 = 10.0;
/// Width of the presets' wide cameras at scale 1 (pixels).
const PRESET_WIDE_WIDTH: f64 = 160.0;

/// Cruise speeds (m/s) of the training drives, drawn uniformly.
pub const TRAINING_CRUISE_SPEED_MPS: (f64, f64) = (3.0, 15.0);

/// Seconds into its drive at which a training window starts, drawn uniformly.
pub const TRAINING_START_S: (f64, f64) = (0.0, 4.0);

/// Span (s) over which [`mean_training_speed_mps`] averages each drive's
/// speed: about a held-out window's (the paper's 2 s samples).
const MEAN_SPEED_SPAN_S: f64 = 2.0;

/// The rig's mean ground speed (m/s) in the training windows: what a model
/// that learned only the prior would drive at, and the speed of `eval`'s
/// no-image "straight ahead" row (issue 5: "the mean training speed").
/// The expectation over the sampler's uniform draws of trajectory kind,
/// cruise speed and start time of the base's speed over the next
/// [`MEAN_SPEED_SPAN_S`], by the midpoint rule on a fixed grid and the first
/// training scene seeds. Below the mean cruise speed: stop-and-go drives
/// spend much of their time slow.
pub fn mean_training_speed_mps() -> f64 {
    const SPEEDS: usize = 12;
    const STARTS: usize = 8;
    const SEEDS: u64 = 4;
    const TIMES: usize = 11;
    let midpoint =
        |(lo, hi): (f64, f64), i: usize, n: usize| lo + (hi - lo) * (i as f64 + 0.5) / n as f64;
    let mut total = 0.0;
    let mut count = 0usize;
    for kind in TrajectoryKind::ALL {
        for seed in TRAIN_SEED_START..TRAIN_SEED_START + SEEDS {
            for i in 0..SPEEDS {
                let trajectory =
                    Trajectory::new(kind, midpoint(TRAINING_CRUISE_SPEED_MPS, i, SPEEDS), seed);
                for j in 0..STARTS {
                    let start = midpoint(TRAINING_START_S, j, STARTS);
                    for k in 0..TIMES {
                        total += trajectory
                            .speed(start + MEAN_SPEED_SPAN_S * k as f64 / (TIMES - 1) as f64);
                        count += 1;
                    }
                }
            }
        }
    }
    total / count as f64
}

/// A source of training windows with ground truth. Implementations must be
/// pure functions of `(seed, step, index)` so that a resumed run sees
/// exactly the samples an uninterrupted one would. Synthetic rendering is
/// the one implementation; a source reading MCAP logs with ground truth
/// (`eval`'s channels) fits the same interface.
pub trait SampleSource: Send + Sync {
    /// Sample `index` (0-based within the step) of optimizer step `step`.
    fn sample(&self, seed: u64, step: u64, index: usize) -> Result<TrainingSample, TrainError>;
    /// One line for logs.
    fn describe(&self) -> String;
}

/// One training window: model input and targets, all at the model size.
/// Layouts are row-major, channels last except `images` (CHW per frame).
#[derive(Debug, Clone)]
pub struct TrainingSample {
    pub height: usize,
    pub width: usize,
    /// N×3×H×W RGB in [0, 1], zero in the letterbox padding.
    pub images: Vec<f32>,
    /// Model metadata per frame (after dropout).
    pub metadata: Vec<FrameMetadata>,
    /// N×H×W×3 ground-truth points in the first frame's camera frame, / z̄.
    pub pointmap: Vec<f32>,
    /// N×H×W: 1 where the pointmap loss applies (on the image, finite depth).
    pub point_mask: Vec<f32>,
    /// N×H×W: 1 where the raymap loss applies (on the image, sky included).
    pub ray_mask: Vec<f32>,
    /// N×H×W×3 unit ray directions in the first frame's camera frame.
    pub pose_directions: Vec<f32>,
    /// N×3 camera centres in the first frame's camera frame, / z̄.
    pub pose_centres: Vec<f32>,
    /// N×H×W×3 unit ray directions in the rig frame.
    pub rig_directions: Vec<f32>,
    /// N×3 camera centres in the rig frame, / z̄.
    pub rig_centres: Vec<f32>,
    /// z̄: mean z-depth (metres) of the valid finite-depth pixels of all frames.
    pub mean_depth: f64,
    /// Where each frame came from, same order.
    pub frames: Vec<SampleFrame>,
    /// Scene seed of the window (always in the training range).
    pub scene_seed: u64,
    /// One line: rig, scene seed, trajectory.
    pub description: String,
}

/// Provenance and exact geometry of one frame of a sample.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleFrame {
    /// Index of the physical camera in the rig preset.
    pub camera: usize,
    pub timestep: usize,
    /// Trigger time in scene seconds.
    pub time_s: f64,
    pub world_from_cam: Isometry3<f64>,
    /// Camera pose in the vehicle base frame (extrinsics).
    pub base_from_cam: Isometry3<f64>,
    /// Intrinsics as seen through the letterboxed model image.
    pub model_intrinsics: Intrinsics,
}

/// The rendered frames of one window, in rig order, before shuffling.
#[derive(Debug, Clone)]
pub struct RenderedWindow {
    pub frames: Vec<RenderedFrame>,
    pub scene_seed: u64,
    pub description: String,
}

/// A rendered frame before ordering: image, masks and depth at model size.
#[derive(Debug, Clone)]
pub struct RenderedFrame {
    pub info: SampleFrame,
    /// 3×H×W in [0, 1].
    pub image: Vec<f32>,
    /// H×W, 1 on the source image.
    pub valid: Vec<u8>,
    /// H×W z-depth at the model's pixel centres; infinite for sky.
    pub depth: Vec<f32>,
}

/// Metadata labels and dropout decisions for one sample.
#[derive(Debug, Clone, PartialEq)]
pub struct MetadataPlan {
    /// Frame index label per position; position 0 (the reference) gets 0.
    pub frame_labels: Vec<usize>,
    /// Camera id label per physical camera index of the rig.
    pub camera_labels: Vec<usize>,
    pub keep_camera: bool,
    pub keep_time: bool,
    pub keep_rig: bool,
}

impl TrainingSample {
    pub fn frame_count(&self) -> usize {
        self.metadata.len()
    }

    /// The model input (images and metadata) on `device`.
    pub fn to_input(&self, device: &Device) -> Result<ModelInput, TrainError> {
        let n = self.frame_count();
        let images = Tensor::from_slice(&self.images, (n, 3, self.height, self.width), device)?;
        Ok(ModelInput {
            images,
            frames: self.metadata.clone(),
        })
    }
}

/// Draws `count` distinct labels from `lo..hi` (partial Fisher-Yates).
fn distinct_labels(rng: &mut Rng, lo: usize, hi: usize, count: usize) -> Vec<usize> {
    let mut pool: Vec<usize> = (lo..hi).collect();
    let count = count.min(pool.len());
    for i in 0..count {
        let j = i + (rng.next_u64() % (pool.len() - i) as u64) as usize;
        pool.swap(i, j);
    }
    pool.truncate(count);
    pool
}

/// Fisher-Yates shuffle.
pub fn shuffle<T>(rng: &mut Rng, items: &mut [T]) {
    for i in (1..items.len()).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        items.swap(i, j);
    }
}

/// Which (timestep, camera) pairs make a window: all of them, or a random
/// `frames` of them when the grid is larger; sorted by timestep, camera.
pub fn window_slots(
    rng: &mut Rng,
    timesteps: usize,
    cameras: &[usize],
    frames: usize,
) -> Vec<(usize, usize)> {
    let mut slots: Vec<(usize, usize)> = (0..timesteps)
        .flat_map(|t| cameras.iter().map(move |&c| (t, c)))
        .collect();
    shuffle(rng, &mut slots);
    slots.truncate(frames);
    slots.sort_unstable();
    slots
}

/// Frames of one sample: `frames_per_sample`, or a uniform draw from
/// `config.min_frames..=frames_per_sample` when `min_frames` is set (drawn
/// only then, so that configs without it see the same samples).
pub fn sample_frame_count(
    rng: &mut Rng,
    config: &SynthSampleConfig,
    frames_per_sample: usize,
) -> usize {
    let min = config.min_frames;
    if min == 0 || min >= frames_per_sample {
        return frames_per_sample;
    }
    min + (rng.next_u64() % (frames_per_sample - min + 1) as u64) as usize
}

/// Synthetic training windows rendered with the procedural street scene.
#[derive(Debug, Clone)]
pub struct SynthSource {
    pub height: usize,
    pub width: usize,
    pub frames_per_sample: usize,
    pub config: SynthSampleConfig,
}

impl SynthSource {
    pub fn new(model: &ModelConfig, frames_per_sample: usize, config: SynthSampleConfig) -> Self {
        Self {
            height: model.image_height,
            width: model.image_width,
            frames_per_sample,
            config,
        }
    }

    /// The generator of sample `(seed, step, index)`.
    pub fn rng(seed: u64, step: u64, index: usize) -> Rng {
        Rng::new(mix64(mix64(seed ^ 0x7EA1_5A3F) ^ step) ^ (index as u64).wrapping_mul(0x9E37))
    }

    /// Phase 1: draws the window's rig, cameras, scene and timesteps from
    /// `rng` and renders its frames (in rig order, not yet shuffled).
    pub fn render_frames(&self, rng: &mut Rng) -> Result<RenderedWindow, TrainError> {
        let cfg = &self.config;
        let rig = *rng.pick(&RigPreset::ALL);
        let kind = *rng.pick(&TrajectoryKind::ALL);
        let speed = rng.range(TRAINING_CRUISE_SPEED_MPS.0, TRAINING_CRUISE_SPEED_MPS.1);
        let scene_seed = TRAIN_SEED_START + rng.next_u64() % TRAIN_SEED_COUNT;
        // The held-out evaluation scenes must never be trained on.
        debug_assert!(scene_seed >= EVAL_SEED_END);
        let source_scale = self.width.max(self.height) as f64 / PRESET_WIDE_WIDTH
            * rng.range(1.0, cfg.max_source_scale.max(1.0));
        let mut cameras = rig.cameras(source_scale);
        if cameras.is_empty() {
            return Err(TrainError::Sample(format!(
                "rig {} has no cameras",
                rig.name()
            )));
        }

        // Camera subset: the front (reference) camera always, others at random.
        let frames = sample_frame_count(rng, cfg, self.frames_per_sample);
        let camera_count = 1 + (rng.next_u64() % cameras.len().min(frames) as u64) as usize;
        let mut chosen = vec![0usize];
        chosen.extend(
            distinct_labels(rng, 1, cameras.len(), camera_count - 1)
                .into_iter()
                .collect::<Vec<_>>(),
        );
        chosen.sort_unstable();
        // Per physical camera: centred aspect-ratio crop and focal change.
        for camera in &mut cameras {
            let source = &camera.intrinsics;
            let (mut crop_w, mut crop_h) = (1.0, 1.0);
            if rng.chance(cfg.crop_probability) {
                crop_w = rng.range(cfg.min_crop, 1.0);
                crop_h = rng.range(cfg.min_crop, 1.0);
            }
            let zoom = rng.range(-1.0, 1.0) * cfg.focal_jitter.ln();
            let zoom = zoom.exp();
            let width = ((source.width as f64 * crop_w).round() as u32).max(4);
            let height = ((source.height as f64 * crop_h).round() as u32).max(4);
            camera.intrinsics =
                Intrinsics::centered(width, height, source.fx * zoom, source.fy * zoom);
        }

        let timesteps = frames.div_ceil(chosen.len());
        let stride = 1 + (rng.next_u64() % cfg.max_stride.max(1) as u64) as usize;
        let dt = stride as f64 / FRAME_RATE_HZ;
        let start_s = rng.range(TRAINING_START_S.0, TRAINING_START_S.1);
        let end_s = start_s + timesteps as f64 * dt + 0.5;
        let trajectory = Trajectory::new(kind, speed, scene_seed);
        let scene = Scene::generate(scene_seed, &trajectory, end_s);

        let slots = window_slots(rng, timesteps, &chosen, frames);

        let mut rendered = Vec::with_capacity(slots.len());
        for (timestep, camera) in slots {
            let spec = &cameras[camera];
            let time_s = start_s + timestep as f64 * dt + spec.trigger_skew_ns as f64 * 1e-9;
            let world_from_cam = trajectory.world_from_base(time_s) * spec.base_from_cam;
            let mut view = render_view(&scene, &spec.intrinsics, &world_from_cam, time_s);
            if cfg.augment {
                augment_image(&mut view.rgb, rng);
            }
            let letterbox = Letterbox::new(
                spec.intrinsics.width,
                spec.intrinsics.height,
                self.width as u32,
                self.height as u32,
            )?;
            let boxed = letterbox.apply(&view.rgb)?;
            let model_intrinsics = letterbox.intrinsics_to_model(&spec.intrinsics);
            // Exact depth at the model's pixel centres: render the model view
            // itself instead of resampling depth (which would blend edges).
            let depth = render_view(&scene, &model_intrinsics, &world_from_cam, time_s).depth;
            rendered.push(RenderedFrame {
                info: SampleFrame {
                    camera,
                    timestep,
                    time_s,
                    world_from_cam,
                    base_from_cam: spec.base_from_cam,
                    model_intrinsics,
                },
                image: boxed.image,
                valid: boxed.valid,
                depth,
            });
        }
        let description = format!(
            "rig {} cameras {:?}, scene seed {scene_seed}, {} at {speed:.1} m/s, stride {stride}",
            rig.name(),
            chosen,
            kind.name()
        );
        Ok(RenderedWindow {
            frames: rendered,
            scene_seed,
            description,
        })
    }

    /// Draws labels and dropout for `frames` frames of a rig with
    /// `rig_cameras` cameras.
    pub fn metadata_plan(&self, rng: &mut Rng, frames: usize, rig_cameras: usize) -> MetadataPlan {
        metadata_plan(rng, &self.config, frames, rig_cameras)
    }
}

/// Labels and dropout decisions for `frames` frames of a rig with
/// `rig_cameras` cameras (shared by every sample source).
pub fn metadata_plan(
    rng: &mut Rng,
    config: &SynthSampleConfig,
    frames: usize,
    rig_cameras: usize,
) -> MetadataPlan {
    let range = config.label_range.max(frames).max(rig_cameras);
    // The reference keeps label 0 as at inference (the rig stage numbers
    // frames 0..N); the others get distinct labels from the larger
    // range, ascending in window order like the inference numbering.
    let mut rest = distinct_labels(rng, 1, range.max(frames), frames.saturating_sub(1));
    rest.sort_unstable();
    let mut frame_labels = vec![0];
    frame_labels.extend(rest);
    let camera_labels = distinct_labels(rng, 0, range, rig_cameras);
    let p = config.metadata_dropout;
    let (keep_camera, keep_time, keep_rig) = (!rng.chance(p), !rng.chance(p), !rng.chance(p));
    // Drawn only when enabled, so that older configs see the same samples.
    let drop_all =
        config.no_metadata_probability > 0.0 && rng.chance(config.no_metadata_probability);
    MetadataPlan {
        frame_labels,
        camera_labels,
        keep_camera: keep_camera && !drop_all,
        keep_time: keep_time && !drop_all,
        keep_rig: keep_rig && !drop_all,
    }
}

impl SampleSource for SynthSource {
    fn sample(&self, seed: u64, step: u64, index: usize) -> Result<TrainingSample, TrainError> {
        let mut rng = Self::rng(seed, step, index);
        let window = self.render_frames(&mut rng)?;
        shuffle_and_assemble(&mut rng, window, &self.config, self.height, self.width)
    }

    fn describe(&self) -> String {
        format!(
            "synthetic windows, {} frames at {}x{}, scene seeds {}..{}",
            self.frames_per_sample,
            self.width,
            self.height,
            TRAIN_SEED_START,
            TRAIN_SEED_START + TRAIN_SEED_COUNT
        )
    }
}

/// Phase 2 of every sample source: shuffles the frames (a random order,
/// and with it a random reference frame, paper §3.4), draws labels and
/// dropout, and assembles the targets.
pub fn shuffle_and_assemble(
    rng: &mut Rng,
    mut window: RenderedWindow,
    config: &SynthSampleConfig,
    height: usize,
    width: usize,
) -> Result<TrainingSample, TrainError> {
    shuffle(rng, &mut window.frames);
    let rig_cameras = window
        .frames
        .iter()
        .map(|f| f.info.camera + 1)
        .max()
        .unwrap_or(1);
    let plan = metadata_plan(rng, config, window.frames.len(), rig_cameras);
    assemble(&window, &plan, height, width)
}

/// Pushes a raymap's directions (H×W×3) to `out` and returns its centre.
fn push_directions(raymap: &Raymap, out: &mut Vec<f32>) {
    for pixel in &raymap.data {
        out.extend([pixel[0] as f32, pixel[1] as f32, pixel[2] as f32]);
    }
}

/// Phase 2: the sample with `frames` in this order; the first frame is the
/// reference. Targets depend on the order only through the reference.
pub fn assemble(
    window: &RenderedWindow,
    plan: &MetadataPlan,
    height: usize,
    width: usize,
) -> Result<TrainingSample, TrainError> {
    let frames = &window.frames;
    let Some(reference) = frames.first() else {
        return Err(TrainError::Sample(
            "a sample needs at least one frame".into(),
        ));
    };
    let pixels = height * width;
    for frame in frames {
        if frame.image.len() != 3 * pixels
            || frame.valid.len() != pixels
            || frame.depth.len() != pixels
        {
            return Err(TrainError::Sample(format!(
                "frame of camera {} is not {width}x{height}",
                frame.info.camera
            )));
        }
    }
    if plan.frame_labels.len() != frames.len() {
        return Err(TrainError::Sample(
            "one frame label per frame is needed".into(),
        ));
    }

    // z̄ over every frame's valid finite-depth pixels (order-independent).
    let (mut depth_sum, mut depth_count) = (0f64, 0usize);
    for frame in frames {
        for (d, v) in frame.depth.iter().zip(&frame.valid) {
            if *v != 0 && d.is_finite() {
                depth_sum += *d as f64;
                depth_count += 1;
            }
        }
    }
    let mean_depth = if depth_count > 0 && depth_sum > 0.0 {
        depth_sum / depth_count as f64
    } else {
        1.0
    };
    let inv_depth = 1.0 / mean_depth;

    let ref_from_world = reference.info.world_from_cam.inverse();
    let refcam_from_base = reference.info.base_from_cam.inverse();
    // Metadata rig raymaps: rig positions normalized so the mean distance of
    // the sample's other cameras from the reference camera is 1 (appendix D,
    // as RigGeometry does for logs).
    let mut rig_poses: Vec<(usize, f64)> = frames
        .iter()
        .filter(|f| f.info.camera != reference.info.camera)
        .map(|f| {
            let rig_from_cam = refcam_from_base * f.info.base_from_cam;
            (f.info.camera, rig_from_cam.translation.vector.norm())
        })
        .collect();
    rig_poses.sort_by_key(|(camera, _)| *camera);
    rig_poses.dedup_by_key(|(camera, _)| *camera);
    let mean_rig_distance = if rig_poses.is_empty() {
        1.0
    } else {
        rig_poses.iter().map(|(_, d)| d).sum::<f64>() / rig_poses.len() as f64
    };
    let rig_unit = if mean_rig_distance > 1e-9 {
        mean_rig_distance
    } else {
        1.0
    };

    let n = frames.len();
    let mut sample = TrainingSample {
        height,
        width,
        images: Vec::with_capacity(n * 3 * pixels),
        metadata: Vec::with_capacity(n),
        pointmap: Vec::with_capacity(n * pixels * 3),
        point_mask: Vec::with_capacity(n * pixels),
        ray_mask: Vec::with_capacity(n * pixels),
        pose_directions: Vec::with_capacity(n * pixels * 3),
        pose_centres: Vec::with_capacity(n * 3),
        rig_directions: Vec::with_capacity(n * pixels * 3),
        rig_centres: Vec::with_capacity(n * 3),
        mean_depth,
        frames: Vec::with_capacity(n),
        scene_seed: window.scene_seed,
        description: window.description.clone(),
    };
    for (position, frame) in frames.iter().enumerate() {
        let info = &frame.info;
        let intrinsics = &info.model_intrinsics;
        let ref_from_cam = ref_from_world * info.world_from_cam;
        let rig_from_cam = refcam_from_base * info.base_from_cam;
        sample.images.extend_from_slice(&frame.image);

        for v in 0..height {
            for u in 0..width {
                let index = v * width + u;
                let on_image = frame.valid[index] != 0;
                let depth = frame.depth[index];
                sample.ray_mask.push(on_image as u8 as f32);
                if on_image && depth.is_finite() {
                    let ray = intrinsics.pixel_ray(u as u32, v as u32);
                    let point_cam = Point3::from(ray * (depth as f64 / ray.z));
                    let point_ref = ref_from_cam * point_cam;
                    sample.pointmap.extend([
                        (point_ref.x * inv_depth) as f32,
                        (point_ref.y * inv_depth) as f32,
                        (point_ref.z * inv_depth) as f32,
                    ]);
                    sample.point_mask.push(1.0);
                } else {
                    sample.pointmap.extend([0.0; 3]);
                    sample.point_mask.push(0.0);
                }
            }
        }

        push_directions(
            &Raymap::from_camera(intrinsics, &ref_from_cam),
            &mut sample.pose_directions,
        );
        let centre = ref_from_cam.translation.vector * inv_depth;
        sample
            .pose_centres
            .extend([centre.x as f32, centre.y as f32, centre.z as f32]);
        push_directions(
            &Raymap::from_camera(intrinsics, &rig_from_cam),
            &mut sample.rig_directions,
        );
        let centre = rig_from_cam.translation.vector * inv_depth;
        sample
            .rig_centres
            .extend([centre.x as f32, centre.y as f32, centre.z as f32]);

        let mut normalized_rig = rig_from_cam;
        normalized_rig.translation.vector /= rig_unit;
        sample.metadata.push(FrameMetadata {
            frame_index: plan.frame_labels[position],
            camera_id: if plan.keep_camera {
                plan.camera_labels.get(info.camera).copied()
            } else {
                None
            },
            // Signed seconds from the reference frame, which need not be the
            // earliest after shuffling.
            time_s: plan
                .keep_time
                .then_some(info.time_s - reference.info.time_s),
            rig_raymap: plan
                .keep_rig
                .then(|| Raymap::from_camera(intrinsics, &normalized_rig).to_f32()),
        });
        sample.frames.push(info.clone());
    }
    Ok(sample)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_training_speed_matches_random_draws_of_the_sampler_and_is_below_the_mean_cruise() {
        let speed = mean_training_speed_mps();
        // Independent check: random drives drawn as `render_frames` draws them,
        // each at a random time of its window.
        let mut rng = Rng::new(0x5EED);
        let draws = 3000;
        let mut total = 0.0;
        for _ in 0..draws {
            let kind = *rng.pick(&TrajectoryKind::ALL);
            let cruise = rng.range(TRAINING_CRUISE_SPEED_MPS.0, TRAINING_CRUISE_SPEED_MPS.1);
            let seed = TRAIN_SEED_START + rng.next_u64() % TRAIN_SEED_COUNT;
            let time = rng.range(TRAINING_START_S.0, TRAINING_START_S.1)
                + rng.range(0.0, MEAN_SPEED_SPAN_S);
            total += Trajectory::new(kind, cruise, seed).speed(time);
        }
        let sampled = total / draws as f64;
        assert!(
            (speed - sampled).abs() < 0.03 * sampled,
            "quadrature {speed} against random draws {sampled}"
        );
        let mean_cruise = 0.5 * (TRAINING_CRUISE_SPEED_MPS.0 + TRAINING_CRUISE_SPEED_MPS.1);
        // Stop-and-go drives are slow for part of their time; the others cruise.
        assert!(
            speed > TRAINING_CRUISE_SPEED_MPS.0 && speed < mean_cruise - 0.5,
            "mean training speed {speed} against a mean cruise of {mean_cruise}"
        );
    }
}
