//! Photometric agreement between the frames of one window under candidate
//! poses: each frame's points (the model's depth, in its own camera) are
//! carried into another frame and the two images are compared there by
//! normalized cross-correlation.
//!
//! `rigid` uses it to choose how far the fused rig moves between timesteps
//! (`process --ego-length images`): the small models get the direction of
//! the ego motion right and its length wrong (model cards, "How the
//! predicted ego motion follows the true one"), and the length is one number
//! the images can settle, in the units of the model's depth. That depth's
//! own scale error is left in, which is why this is not the default
//! (docs/design-notes.md, "Trajectory length").
//!
//! `refine_window_poses` uses it to move the frames of a metadata-free
//! window to where their images agree with all the others' (of any
//! timestep), each frame on its own or each timestep's rig as one:
//! `process --pose-refinement images`, the default.

use std::collections::BTreeMap;

use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};
use rayon::prelude::*;

use super::decode::{DecodedFrame, WindowCameras};
use crate::camera::Intrinsics;
use crate::rig::{RigWindow, WindowFrame};

/// Fewest compared pixels for a pair to count: below this the correlation is
/// noise.
const MIN_PAIR_PIXELS: usize = 64;

/// Every this many pixels in x and y carries its point into the other frame:
/// a quarter of a 64x64 frame's pixels is still ~1000 per pair, plenty for a
/// correlation, at a quarter of the cost.
const POINT_STRIDE: usize = 2;

/// `PhotoView::on_ground` compares only pixels whose ray points at least
/// this far (degrees) below the horizon: nearer the horizon the road is far
/// away and a small pitch of the vehicle moves it a long way (at 6 degrees a
/// 1 degree pitch changes its distance by a sixth). 3 degrees scored half a
/// point higher on the validation logs, within their noise
/// (docs/design-notes.md, "Trajectory length").
pub const GROUND_MIN_DEPRESSION_DEG: f64 = 6.0;

/// Heights (metres) above the road at which a camera can be on a road
/// vehicle; outside them the road frame is wrong (`process --road-z`) and
/// no road view or depth scale is made.
pub const GROUND_CAMERA_HEIGHT_M: std::ops::RangeInclusive<f64> = 0.3..=10.0;

/// One frame as the comparison needs it, at model resolution.
#[derive(Debug, Clone)]
pub struct PhotoView {
    width: usize,
    height: usize,
    /// Grey level per pixel (mean of RGB), 0 in the padding.
    grey: Vec<f32>,
    valid: Vec<bool>,
    intrinsics: Intrinsics,
    /// The frame's points in its own camera (metres when the window is
    /// metric), with the grey level of their pixel.
    points: Vec<(Vector3<f64>, f32)>,
}

/// A window frame's size, grey levels (mean of RGB, 0 in the padding) and
/// valid pixels; None when its sizes disagree.
fn grey_levels(frame: &WindowFrame) -> Option<(usize, usize, Vec<f32>, Vec<bool>)> {
    let (width, height) = (
        frame.colors.width() as usize,
        frame.colors.height() as usize,
    );
    let pixels = width * height;
    if frame.valid.len() != pixels || frame.image.len() != 3 * pixels {
        return None;
    }
    let grey: Vec<f32> = (0..pixels)
        .map(|i| (frame.image[i] + frame.image[pixels + i] + frame.image[2 * pixels + i]) / 3.0)
        .collect();
    let valid: Vec<bool> = frame.valid.iter().map(|&v| v > 0).collect();
    Some((width, height, grey, valid))
}

impl PhotoView {
    /// The view of a decoded frame, before it is moved: its points are then
    /// the model's depth in the model's own camera. `intrinsics` are at
    /// model resolution. None when the frame's sizes disagree.
    pub fn new(
        frame: &WindowFrame,
        decoded: &DecodedFrame,
        intrinsics: Intrinsics,
    ) -> Option<PhotoView> {
        let (width, height, grey, valid) = grey_levels(frame)?;
        // decode_window keeps one point per valid pixel, in raster order.
        let valid_pixels: Vec<usize> = (0..width * height).filter(|&i| valid[i]).collect();
        if valid_pixels.len() != decoded.points_cam.len() {
            return None;
        }
        let points = valid_pixels
            .iter()
            .zip(&decoded.points_cam)
            .filter(|(&i, _)| (i % width) % POINT_STRIDE == 0 && (i / width) % POINT_STRIDE == 0)
            .filter(|(_, p)| p.iter().all(|c| c.is_finite()))
            .map(|(&i, p)| (Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64), grey[i]))
            .collect();
        Some(PhotoView {
            width,
            height,
            grey,
            valid,
            intrinsics,
            points,
        })
    }

    /// The view of a frame whose points are where its pixels' rays meet a
    /// flat road, z = 0 of the road frame (`road_from_cam`: the calibrated
    /// mounting above the road), for rays at least
    /// [`GROUND_MIN_DEPRESSION_DEG`] below the horizon; the model's depth is
    /// not used. None when the frame's sizes disagree or the camera is not
    /// [`GROUND_CAMERA_HEIGHT_M`] above the road.
    pub fn on_ground(
        frame: &WindowFrame,
        intrinsics: Intrinsics,
        road_from_cam: &Isometry3<f64>,
    ) -> Option<PhotoView> {
        let (width, height, grey, valid) = grey_levels(frame)?;
        Self::of_road(width, height, grey, valid, intrinsics, road_from_cam)
    }

    /// [`PhotoView::on_ground`] on grey levels and valid pixels.
    fn of_road(
        width: usize,
        height: usize,
        grey: Vec<f32>,
        valid: Vec<bool>,
        intrinsics: Intrinsics,
        road_from_cam: &Isometry3<f64>,
    ) -> Option<PhotoView> {
        let camera_height = road_from_cam.translation.z;
        if !GROUND_CAMERA_HEIGHT_M.contains(&camera_height)
            || grey.len() != width * height
            || valid.len() != width * height
        {
            return None;
        }
        let up = road_from_cam.rotation.inverse() * Vector3::z();
        let min_sin = GROUND_MIN_DEPRESSION_DEG.to_radians().sin();
        let mut points = Vec::new();
        for v in (0..height).step_by(POINT_STRIDE) {
            for u in (0..width).step_by(POINT_STRIDE) {
                let i = v * width + u;
                if !valid[i] {
                    continue;
                }
                let ray = intrinsics
                    .ray_at(u as f64 + 0.5, v as f64 + 0.5)
                    .normalize();
                let drop = -up.dot(&ray);
                if drop >= min_sin {
                    points.push((ray * (camera_height / drop), grey[i]));
                }
            }
        }
        Some(PhotoView {
            width,
            height,
            grey,
            valid,
            intrinsics,
            points,
        })
    }

    /// Bilinear grey level at continuous pixel coordinates (pixel centres at
    /// +0.5); None where any of the four neighbours is padding or off the image.
    fn sample(&self, x: f64, y: f64) -> Option<f32> {
        let (fx, fy) = (x - 0.5, y - 0.5);
        // Also refuses NaN and infinities before they are cast to indices.
        let inside = |f: f64, size: usize| f >= 0.0 && f < size.saturating_sub(1) as f64;
        if !(inside(fx, self.width) && inside(fy, self.height)) {
            return None;
        }
        let (x0, y0) = (fx.floor() as usize, fy.floor() as usize);
        let (ax, ay) = ((fx - x0 as f64) as f32, (fy - y0 as f64) as f32);
        let at = |u: usize, v: usize| {
            let i = v * self.width + u;
            self.valid[i].then_some(self.grey[i])
        };
        let (g00, g10) = (at(x0, y0)?, at(x0 + 1, y0)?);
        let (g01, g11) = (at(x0, y0 + 1)?, at(x0 + 1, y0 + 1)?);
        let top = g00 + (g10 - g00) * ax;
        let bottom = g01 + (g11 - g01) * ax;
        Some(top + (bottom - top) * ay)
    }
}

/// Side (pixels at model resolution) of the square blocks in which
/// [`unmoved_blocks`] compares two frames.
const STILL_BLOCK: usize = 8;

/// A block takes part where its grey levels (0 to 1) change by at least this
/// much on average one pixel over: a flat block (sky, a blank wall) looks
/// unmoved whatever the camera did.
const STILL_MIN_TEXTURE: f64 = 0.01;

/// Fewest textured blocks over a step's frame pairs for [`step_motion`] to
/// decide; fewer say nothing.
const STILL_MIN_BLOCKS: usize = 10;

/// The share of a step's textured blocks that must be unmoved for the step
/// to be a standstill. Other traffic keeps moving past a waiting car; a
/// moving car leaves some far blocks unmoved. Synthetic 5-camera stop-and-go
/// logs (docs/design-notes.md, "Standstills"): at 2 Hz standing steps had
/// 0.72-1.0 and steps averaging 0.5 m/s or more at most 0.41; at 10 Hz
/// standing steps 0.84-1.0, those at 1.6 m/s or more at most 0.58.
pub const STILL_BLOCK_SHARE: f64 = 2.0 / 3.0;

/// Short of a standstill, the share of a step's textured blocks unmoved at
/// which the step is slow, and the road's search starts it at a quarter of
/// its length ([`best_step_factors`]), reaching down to a sixteenth: the
/// searched grid otherwise stops at a quarter, and a car slowing to a stop
/// comes out too fast. At 10 Hz steps at 3.3 m/s or less had 0.40 or more,
/// at 8 m/s 0.33 at most; at 2 Hz steps at 1 m/s or more 0.29 at most
/// (docs/design-notes.md, "Standstills").
pub const SLOW_BLOCK_SHARE: f64 = 0.4;

/// A frame's grey levels (0 to 1) and valid pixels at model resolution, in
/// raster order: all that [`unmoved_blocks`] reads, so the standstill test
/// needs no depth and no intrinsics.
#[derive(Debug, Clone, PartialEq)]
pub struct GreyImage {
    pub width: usize,
    pub height: usize,
    pub grey: Vec<f32>,
    pub valid: Vec<bool>,
}

impl GreyImage {
    /// The frame's image in grey; None when its sizes disagree.
    pub fn of(frame: &WindowFrame) -> Option<GreyImage> {
        let (width, height, grey, valid) = grey_levels(frame)?;
        Some(GreyImage {
            width,
            height,
            grey,
            valid,
        })
    }
}

/// How much of two frames of one camera, compared pixel for pixel, did not
/// move ([`unmoved_blocks`]).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct UnmovedBlocks {
    /// Blocks with texture enough to show a move, inside both images.
    pub textured: usize,
    /// Of those, blocks that moved by less than about half a pixel.
    pub unmoved: usize,
}

impl std::ops::AddAssign for UnmovedBlocks {
    fn add_assign(&mut self, other: UnmovedBlocks) {
        self.textured += other.textured;
        self.unmoved += other.unmoved;
    }
}

/// Compares `b` with `a` where they are, block by block: a block is unmoved
/// where its mean absolute grey difference is at most half of `a`'s own one
/// pixel over (the smaller of right and down; for a small shift the
/// difference grows about linearly, so that is about half a pixel). A
/// camera that stood still sees the same image up to noise, without any
/// depth. None when the frames' sizes differ.
pub fn unmoved_blocks(a: &GreyImage, b: &GreyImage) -> Option<UnmovedBlocks> {
    if (a.width, a.height) != (b.width, b.height) {
        return None;
    }
    let width = a.width;
    let mut counts = UnmovedBlocks::default();
    // Blocks end a pixel short of the right and bottom edges: each pixel
    // needs its neighbours to the right and below.
    for block_v in 0..a.height.saturating_sub(1) / STILL_BLOCK {
        for block_u in 0..width.saturating_sub(1) / STILL_BLOCK {
            let (mut moved, mut right, mut down) = (0.0f64, 0.0f64, 0.0f64);
            let mut complete = true;
            'block: for v in block_v * STILL_BLOCK..(block_v + 1) * STILL_BLOCK {
                for u in block_u * STILL_BLOCK..(block_u + 1) * STILL_BLOCK {
                    let i = v * width + u;
                    // Padding, or a pixel beside it, leaves the block out.
                    if !(a.valid[i] && b.valid[i] && a.valid[i + 1] && a.valid[i + width]) {
                        complete = false;
                        break 'block;
                    }
                    moved += (a.grey[i] - b.grey[i]).abs() as f64;
                    right += (a.grey[i] - a.grey[i + 1]).abs() as f64;
                    down += (a.grey[i] - a.grey[i + width]).abs() as f64;
                }
            }
            let pixels = (STILL_BLOCK * STILL_BLOCK) as f64;
            let one_pixel = right.min(down) / pixels;
            if !complete || one_pixel < STILL_MIN_TEXTURE {
                continue;
            }
            counts.textured += 1;
            if moved / pixels <= 0.5 * one_pixel {
                counts.unmoved += 1;
            }
        }
    }
    Some(counts)
}

/// What a step between timesteps looks like in its images before any
/// search ([`step_motion`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum StepMotion {
    /// Moving, or the images do not say.
    #[default]
    Moving,
    /// Moving slowly: the road's search starts the step short
    /// ([`best_step_factors`]).
    Slow,
    /// Standing still: the step's length is 0.
    Still,
}

/// What a step's frame pairs (one camera each, [`unmoved_blocks`] summed)
/// say of its motion: still where at least [`STILL_BLOCK_SHARE`] of at
/// least [`STILL_MIN_BLOCKS`] textured blocks are unmoved, slow where at
/// least [`SLOW_BLOCK_SHARE`] are; fewer textured blocks say nothing
/// (moving).
pub fn step_motion(blocks: UnmovedBlocks) -> StepMotion {
    if blocks.textured < STILL_MIN_BLOCKS {
        return StepMotion::Moving;
    }
    let share = blocks.unmoved as f64 / blocks.textured as f64;
    if share >= STILL_BLOCK_SHARE {
        StepMotion::Still
    } else if share >= SLOW_BLOCK_SHARE {
        StepMotion::Slow
    } else {
        StepMotion::Moving
    }
}

/// Agreement of one frame pair: pixels compared and their correlation.
#[derive(Debug, Clone, Copy, PartialEq)]
struct PairScore {
    pixels: usize,
    correlation: f64,
}

/// Carries `a`'s points into `b` (both posed in the window's frame) and
/// correlates the grey levels. None when too few points land on `b` or
/// either side is flat.
fn pair_score(
    a: &PhotoView,
    ref_from_a: &Isometry3<f64>,
    b: &PhotoView,
    ref_from_b: &Isometry3<f64>,
) -> Option<PairScore> {
    let b_from_a = ref_from_b.inverse() * ref_from_a;
    let (mut n, mut sa, mut sb, mut saa, mut sbb, mut sab) = (0usize, 0.0, 0.0, 0.0, 0.0, 0.0);
    for (p, grey_a) in &a.points {
        let in_b = b_from_a * Point3::from(*p);
        let Some((x, y)) = b.intrinsics.project(&in_b.coords) else {
            continue;
        };
        let Some(grey_b) = b.sample(x, y) else {
            continue;
        };
        let (ga, gb) = (*grey_a as f64, grey_b as f64);
        n += 1;
        sa += ga;
        sb += gb;
        saa += ga * ga;
        sbb += gb * gb;
        sab += ga * gb;
    }
    if n < MIN_PAIR_PIXELS {
        return None;
    }
    let count = n as f64;
    let var_a = saa / count - (sa / count).powi(2);
    let var_b = sbb / count - (sb / count).powi(2);
    let cov = sab / count - sa * sb / (count * count);
    // Also refuses NaN variances (a pose that is not finite).
    if !(var_a > 1e-8 && var_b > 1e-8) {
        return None;
    }
    let correlation = cov / (var_a * var_b).sqrt();
    correlation.is_finite().then_some(PairScore {
        pixels: n,
        correlation,
    })
}

/// Pixel-weighted mean of `1 - correlation` over the scored pairs; None when
/// no pair scored.
fn mean_dissimilarity(scores: impl IntoIterator<Item = PairScore>) -> Option<f64> {
    let (mut weighted, mut pixels) = (0.0, 0usize);
    for score in scores {
        weighted += (1.0 - score.correlation) * score.pixels as f64;
        pixels += score.pixels;
    }
    (pixels > 0).then(|| weighted / pixels as f64)
}

/// Posed frames of a window for one candidate: (timestep, index into the
/// views, ref_from_cam). Only frames of different timesteps are compared.
pub type PosedFrames = Vec<(usize, usize, Isometry3<f64>)>;

/// The coarse candidates of a window's trajectory stretch: the model's ego
/// gain times 2^(k/4), from a quarter of it to 8 times it (the gain is the
/// model's typical shrink; one window's can be far from it, model cards,
/// "Ego gain"). The minimum is then refined at an eighth of an octave.
fn coarse_stretches(ego_gain: f64) -> Vec<f64> {
    (-8..=12)
        .map(|k| ego_gain * 2f64.powf(k as f64 / 4.0))
        .collect()
}

/// Half the spacing of `coarse_stretches`, as a factor.
const FINE_STEP: f64 = 1.090_507_732_665_257_7; // 2^(1/8)

/// Dissimilarity of all pairs of frames of different timesteps, both ways;
/// None when no pair scored.
fn window_dissimilarity(poses: &PosedFrames, views: &[Option<PhotoView>]) -> Option<f64> {
    let mut scores = Vec::new();
    for (i, (timestep_a, index_a, pose_a)) in poses.iter().enumerate() {
        for (timestep_b, index_b, pose_b) in &poses[i + 1..] {
            if timestep_a == timestep_b {
                continue;
            }
            let (Some(Some(a)), Some(Some(b))) = (views.get(*index_a), views.get(*index_b)) else {
                continue;
            };
            scores.extend(pair_score(a, pose_a, b, pose_b));
            scores.extend(pair_score(b, pose_b, a, pose_a));
        }
    }
    mean_dissimilarity(scores)
}

/// The stretch of the window's trajectory whose poses (`poses_at(stretch)`)
/// make frames of different timesteps agree best in the images. None when
/// some candidate cannot be scored or the curve has no clear interior
/// minimum (a trajectory that barely moves, which no stretch changes).
pub fn best_stretch(
    poses_at: impl Fn(f64) -> PosedFrames + Sync,
    views: &[Option<PhotoView>],
    ego_gain: f64,
) -> Option<f64> {
    let score = |stretches: &[f64]| -> Option<Vec<(f64, f64)>> {
        let costs: Vec<Option<f64>> = stretches
            .par_iter()
            .map(|&stretch| window_dissimilarity(&poses_at(stretch), views))
            .collect();
        // A candidate without a score would make the curve's shape a lie.
        stretches
            .iter()
            .zip(costs)
            .map(|(&stretch, cost)| Some((stretch, cost?)))
            .collect()
    };
    let coarse = score(&coarse_stretches(ego_gain))?;
    tracing::debug!(
        "photometric curve {}",
        coarse
            .iter()
            .map(|(s, c)| format!("{s:.2}:{c:.4}"))
            .collect::<Vec<_>>()
            .join(" ")
    );
    let k = interior_minimum(&coarse)?;
    let centre = coarse[k].0;
    let fine = score(&[centre / FINE_STEP, centre * FINE_STEP])?;
    let around = [coarse[k - 1], fine[0], coarse[k], fine[1], coarse[k + 1]];
    // The lowest of these is never an end: the ends are coarse points no lower than coarse[k].
    let j = (1..4)
        .min_by(|&a, &b| around[a].1.total_cmp(&around[b].1))
        .unwrap_or(2);
    let stretch = parabola_vertex(around[j - 1], around[j], around[j + 1]);
    tracing::debug!("photometric stretch {stretch:.3}");
    Some(stretch)
}

/// Where [`best_step_factors`] starts a slow step: the lower end of the
/// search's grid ([`coarse_stretches`] at 1 reaches a quarter).
const SLOW_START: f64 = 0.25;

/// Rounds of [`best_step_factors`] over all steps: a step searched first is
/// scored with the later ones still at the window's stretch, so a second
/// round moves it again (docs/design-notes.md, "Step lengths from the
/// road": one round to two).
pub const STEP_ROUNDS: usize = 2;

/// Each step's length of a trajectory from the images: `poses_at(factors)`
/// poses the window with the step between timesteps k - 1 and k scaled by
/// `factors[k]` (1 everywhere is the trajectory as it is; the timestep
/// `anchor` stays). The factors are searched one at a
/// time outwards from the anchor, [`STEP_ROUNDS`] times over, each by
/// [`best_stretch`]'s search on all pairs of frames of different timesteps
/// (block coordinate descent on the window's dissimilarity). A step whose
/// curve has no clear minimum keeps its factor, and so does a step that
/// `motion` says stood still ([`step_motion`]: its length is 0 already).
/// A slow step starts at factor 1/4.
/// Returns `timesteps` factors and how many steps the images set (in any
/// round).
///
/// One stretch for the whole window keeps the model's shape of the
/// trajectory, and that shape barely follows the true motion (model cards,
/// "How the predicted ego motion follows the true one"): a car that slows
/// down within the window, or the short steps of a 10 Hz log, need each
/// step's own length (docs/design-notes.md, "Step lengths from the road").
pub fn best_step_factors(
    poses_at: impl Fn(&[f64]) -> PosedFrames + Sync,
    views: &[Option<PhotoView>],
    timesteps: usize,
    anchor: usize,
    motion: &[StepMotion],
) -> (Vec<f64>, usize) {
    let motion_of = |k: usize| motion.get(k).copied().unwrap_or_default();
    let mut factors: Vec<f64> = (0..timesteps)
        .map(|k| match motion_of(k) {
            StepMotion::Slow => SLOW_START,
            _ => 1.0,
        })
        .collect();
    if anchor >= timesteps {
        return (factors, 0);
    }
    let mut set = vec![false; timesteps];
    let order: Vec<usize> = (anchor + 1..timesteps).chain((1..=anchor).rev()).collect();
    // A standstill's step is 0 whatever its factor: nothing to search.
    let order: Vec<usize> = order
        .into_iter()
        .filter(|&k| motion_of(k) != StepMotion::Still)
        .collect();
    for _ in 0..STEP_ROUNDS {
        for &k in &order {
            let found = best_stretch(
                |f| {
                    let mut trial = factors.clone();
                    trial[k] *= f;
                    poses_at(&trial)
                },
                views,
                1.0,
            );
            tracing::debug!("photometric step {k} factor {found:?}");
            if let Some(f) = found {
                factors[k] *= f;
                set[k] = true;
            }
        }
    }
    (factors, set.iter().filter(|&&s| s).count())
}

/// The shortest step (seconds) whose heading [`best_step_turns`] searches:
/// one on which the fastest yaw rate tried turns the rig by at least one
/// step of the turn's coarse grid (0.13 s). A 10 Hz log's steps are shorter;
/// the window's one rate serves them (searching them anyway cost the
/// 10 Hz logs 0.2 points, docs/design-notes.md, "Each step's turn").
pub const MIN_TURN_STEP_S: f64 = YAW_COARSE_TURN / MAX_YAW_RATE;

/// Each step's own turn about the vertical: `poses_at(turns)` poses the
/// window with the heading changed by `turns[k]` radians over the step
/// between timesteps k - 1 and k (0 everywhere is the trajectory as it is;
/// the timestep `anchor` stays), and `durations[k]` is that step's seconds.
/// The search is over each timestep's heading, one at a time outwards from
/// the anchor, [`STEP_ROUNDS`] times over, each by [`best_yaw_rate`]'s
/// search over the duration of the step that leads to it from the anchor's
/// side: a heading changes how that timestep's frames agree with the
/// others, where a step's turn would swing every timestep beyond it too
/// and settle more slowly. A heading whose search does not settle stays,
/// as does one whose step is shorter than [`MIN_TURN_STEP_S`]. Returns
/// `durations.len()` turns and how many timesteps the images set (the
/// anchor's is never searched).
pub fn best_step_turns(
    poses_at: impl Fn(&[f64]) -> PosedFrames + Sync,
    views: &[Option<PhotoView>],
    durations: &[f64],
    anchor: usize,
) -> (Vec<f64>, usize) {
    let timesteps = durations.len();
    let turns_of = |headings: &[f64]| -> Vec<f64> {
        (0..headings.len())
            .map(|k| {
                if k == 0 {
                    0.0
                } else {
                    headings[k] - headings[k - 1]
                }
            })
            .collect()
    };
    let mut headings = vec![0.0; timesteps];
    if anchor >= timesteps {
        return (turns_of(&headings), 0);
    }
    let mut set = vec![false; timesteps];
    let order: Vec<usize> = (anchor + 1..timesteps).chain((0..anchor).rev()).collect();
    for _ in 0..STEP_ROUNDS {
        for &k in &order {
            // The step between timestep k and its neighbour towards the anchor.
            let duration = if k > anchor {
                durations[k]
            } else {
                durations[k + 1]
            };
            if duration < MIN_TURN_STEP_S {
                continue;
            }
            let found = best_yaw_rate(
                |rate| {
                    let mut trial = headings.clone();
                    trial[k] += rate * duration;
                    poses_at(&turns_of(&trial))
                },
                views,
                duration,
            );
            tracing::debug!("photometric timestep {k} heading rate {found:?}");
            if let Some(rate) = found {
                headings[k] += rate * duration;
                set[k] = true;
            }
        }
    }
    (turns_of(&headings), set.iter().filter(|&&s| s).count())
}

/// How far [`refine_groups`] searches around each group's poses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseSearch {
    /// First translation step, as a fraction of the window's median point
    /// depth (the model's units); the search halves it down to 1/64 of it.
    pub translation_step: f64,
    /// First rotation step (radians) about each camera axis; 0 keeps the
    /// model's rotations.
    pub rotation_step_rad: f64,
    /// Passes over all frames: a frame moved early is scored against
    /// frames that have not moved yet, so one pass leaves some of the gain.
    pub rounds: usize,
}

/// The search of `process --pose-refinement images`, chosen on the
/// validation logs (docs/design-notes.md, "Metadata-free poses from the
/// images").
pub const IMAGE_POSE_SEARCH: PoseSearch = PoseSearch {
    translation_step: 0.8,
    rotation_step_rad: 0.0,
    rounds: 3,
};

/// Where the search of a rig's trajectory starts after the rig is estimated
/// (`process --metadata none`): the trajectory at these multiples of the
/// ego gain's length, each searched; the result whose images agree best
/// ([`mean_agreement`] through the model's own depth) is kept. With one
/// start, a held-out window's search settled on a trajectory 2.8x too
/// short. Chosen on the validation logs (docs/design-notes.md,
/// "Metadata-free poses from the images").
pub const TRAJECTORY_STARTS: [f64; 3] = [1.0, 0.5, 2.0];

/// Pairs of each frame of `group` with every frame outside it, both ways,
/// that score at the current poses: (member, other frame, whether the
/// member is carried into the other, pixels compared). Pairs inside the
/// group do not change when it moves as one.
fn scored_pairs(
    group: &[usize],
    poses: &[Isometry3<f64>],
    views: &[Option<PhotoView>],
) -> Vec<(usize, usize, bool, f64)> {
    let mut pairs = Vec::new();
    for &member in group {
        let Some(Some(view)) = views.get(member) else {
            continue;
        };
        for (other, other_view) in views.iter().enumerate() {
            let Some(other_view) = other_view.as_ref().filter(|_| !group.contains(&other)) else {
                continue;
            };
            if let Some(s) = pair_score(view, &poses[member], other_view, &poses[other]) {
                pairs.push((member, other, true, s.pixels as f64));
            }
            if let Some(s) = pair_score(other_view, &poses[other], view, &poses[member]) {
                pairs.push((member, other, false, s.pixels as f64));
            }
        }
    }
    pairs
}

/// Dissimilarity of a group's frames, posed at `moved` (frame -> pose), with
/// the frames outside it: `1 - correlation` of `pairs`, weighted by their
/// pixel counts when the search began, so that a pose cannot win by looking
/// away from the others (a pair that no longer scores counts as
/// uncorrelated).
fn group_dissimilarity(
    moved: &BTreeMap<usize, Isometry3<f64>>,
    poses: &[Isometry3<f64>],
    views: &[Option<PhotoView>],
    pairs: &[(usize, usize, bool, f64)],
) -> f64 {
    let (mut weighted, mut total) = (0.0, 0.0);
    for &(member, other, forward, weight) in pairs {
        let (Some(Some(view)), Some(Some(other_view)), Some(pose)) =
            (views.get(member), views.get(other), moved.get(&member))
        else {
            continue;
        };
        let score = if forward {
            pair_score(view, pose, other_view, &poses[other])
        } else {
            pair_score(other_view, &poses[other], view, pose)
        };
        weighted += weight * (1.0 - score.map_or(0.0, |s| s.correlation));
        total += weight;
    }
    if total > 0.0 {
        weighted / total
    } else {
        0.0
    }
}

/// Moves every group of frames but the one holding `reference`, one group
/// at a time and all its frames by the same step (so that the group's
/// relative poses stay), to where its images agree best with all the other
/// frames' (of any timestep) through the model's depth: a pattern search
/// along the window frame's axes from `translation_step` (and about each
/// camera's axes from `search.rotation_step_rad`) down to 1/64 of it,
/// `search.rounds` times over. Frames without a view stay;
/// [`single_frames`] moves each frame on its own. Returns how many frames
/// moved.
pub fn refine_groups(
    poses: &mut [Isometry3<f64>],
    views: &[Option<PhotoView>],
    groups: &[Vec<usize>],
    reference: usize,
    translation_step: f64,
    search: &PoseSearch,
) -> usize {
    let directions = if search.rotation_step_rad > 0.0 {
        12
    } else {
        6
    };
    let mut moved_frames = vec![false; poses.len()];
    for _ in 0..search.rounds {
        for group in groups {
            if group.contains(&reference) || group.iter().any(|&k| k >= poses.len()) {
                continue;
            }
            let pairs = scored_pairs(group, poses, views);
            if pairs.is_empty() {
                continue;
            }
            let mut moved: BTreeMap<usize, Isometry3<f64>> =
                group.iter().map(|&k| (k, poses[k])).collect();
            let mut best = group_dissimilarity(&moved, poses, views, &pairs);
            let mut improved = false;
            let mut size = 1.0;
            while size > 1.0 / 64.0 {
                let candidates: Vec<BTreeMap<usize, Isometry3<f64>>> = (0..directions)
                    .map(|k| {
                        let mut axis = Vector3::zeros();
                        axis[(k / 2) % 3] = if k % 2 == 0 { size } else { -size };
                        moved
                            .iter()
                            .map(|(&frame, pose)| {
                                let mut candidate = *pose;
                                if k < 6 {
                                    candidate.translation.vector += axis * translation_step;
                                } else {
                                    candidate.rotation *= UnitQuaternion::from_scaled_axis(
                                        axis * search.rotation_step_rad,
                                    );
                                }
                                (frame, candidate)
                            })
                            .collect()
                    })
                    .collect();
                let costs: Vec<f64> = candidates
                    .par_iter()
                    .map(|c| group_dissimilarity(c, poses, views, &pairs))
                    .collect();
                match costs.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1)) {
                    Some((k, &cost)) if cost < best => {
                        best = cost;
                        moved = candidates[k].clone();
                        improved = true;
                    }
                    _ => size /= 2.0,
                }
            }
            for (frame, pose) in moved {
                poses[frame] = pose;
                moved_frames[frame] |= improved;
            }
        }
    }
    moved_frames.iter().filter(|&&m| m).count()
}

/// One group per frame, for [`refine_groups`]: each frame moves on its own.
pub fn single_frames(count: usize) -> Vec<Vec<usize>> {
    (0..count).map(|k| vec![k]).collect()
}

/// What [`refine_window_poses`] moves as one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Moves {
    /// Each frame on its own (frames of unknown timesteps).
    Frames,
    /// All frames of a timestep together: a rig placed as one rigid body
    /// keeps its shape, and only its trajectory is searched.
    Timesteps,
}

/// The window frame a decoded frame came from.
pub fn window_frame<'a>(window: &'a RigWindow, decoded: &DecodedFrame) -> Option<&'a WindowFrame> {
    window
        .frames
        .iter()
        .find(|f| f.timestep == decoded.timestep && f.camera == decoded.camera)
}

/// [`refine_groups`] on a decoded window, whose frames' model-resolution
/// images are in `window`, moving what `moves` says as one: the frame
/// nearest the window's reference frame (and its timestep, with
/// `Moves::Timesteps`) stays, the steps scale with the median depth of the
/// window's points. Returns how many frames moved (0 when the window has no
/// usable view).
pub fn refine_window_poses(
    cameras: &mut WindowCameras,
    window: &RigWindow,
    search: &PoseSearch,
    moves: Moves,
) -> usize {
    let views = window_views(cameras, window);
    let mut depths: Vec<f64> = cameras
        .frames
        .iter()
        .flat_map(|f| f.points_cam.iter().map(|p| p[2] as f64))
        .filter(|z| z.is_finite() && *z > 0.0)
        .collect();
    if depths.is_empty() {
        return 0;
    }
    let middle = depths.len() / 2;
    let depth = *depths
        .select_nth_unstable_by(middle, |a, b| a.total_cmp(b))
        .1;
    let mut poses: Vec<Isometry3<f64>> = cameras.frames.iter().map(|f| f.ref_from_cam).collect();
    let offset =
        |pose: &Isometry3<f64>| pose.translation.vector.norm() / depth + pose.rotation.angle();
    let Some(reference) =
        (0..poses.len()).min_by(|&a, &b| offset(&poses[a]).total_cmp(&offset(&poses[b])))
    else {
        return 0;
    };
    let groups: Vec<Vec<usize>> = match moves {
        Moves::Frames => single_frames(poses.len()),
        Moves::Timesteps => {
            let mut by_timestep: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
            for (k, frame) in cameras.frames.iter().enumerate() {
                by_timestep.entry(frame.timestep).or_default().push(k);
            }
            by_timestep.into_values().collect()
        }
    };
    let moved = refine_groups(
        &mut poses,
        &views,
        &groups,
        reference,
        search.translation_step * depth,
        search,
    );
    for (frame, pose) in cameras.frames.iter_mut().zip(poses) {
        frame.ref_from_cam = pose;
    }
    moved
}

/// Each decoded frame's view as it is now (None where its image is not in
/// `window` or its sizes disagree).
pub fn window_views(cameras: &WindowCameras, window: &RigWindow) -> Vec<Option<PhotoView>> {
    cameras
        .frames
        .iter()
        .map(|decoded| {
            let frame = window_frame(window, decoded)?;
            PhotoView::new(
                frame,
                decoded,
                frame.letterbox.intrinsics_to_model(&decoded.intrinsics),
            )
        })
        .collect()
}

/// Mean correlation, by compared pixels, of every ordered pair of `views`
/// posed at `poses` that overlap; None where no pair does.
pub fn mean_agreement(poses: &[Isometry3<f64>], views: &[Option<PhotoView>]) -> Option<f64> {
    let pairs: Vec<(usize, usize)> = (0..poses.len())
        .flat_map(|a| {
            (0..poses.len())
                .filter(move |&b| b != a)
                .map(move |b| (a, b))
        })
        .collect();
    let scores: Vec<PairScore> = pairs
        .par_iter()
        .filter_map(|&(a, b)| {
            let (Some(Some(view_a)), Some(Some(view_b))) = (views.get(a), views.get(b)) else {
                return None;
            };
            pair_score(view_a, &poses[a], view_b, &poses[b])
        })
        .collect();
    mean_dissimilarity(scores).map(|dissimilarity| 1.0 - dissimilarity)
}

/// Fastest yaw (rad/s, either way) [`best_yaw_rate`] tries: 0.6 rad/s is
/// 34 deg/s, a tight turn at town speed.
pub const MAX_YAW_RATE: f64 = 0.6;

/// How far (radians) one step of `best_yaw_rate`'s coarse grid turns the
/// window's last timestep from its first: 4.6 degrees, about 5 pixels of a
/// 64-pixel frame with a 60 degree field of view. The images tell turns
/// apart, not rates, so a window spanning less time gets a coarser grid of
/// rates (2 s windows: 0.04 rad/s).
const YAW_COARSE_TURN: f64 = 0.08;

/// The fine grid's step, as a fraction of the coarse one.
const YAW_FINE_FRACTION: f64 = 0.25;

/// The yaw rate (rad/s) whose poses (`poses_at(rate)`) make frames of
/// different timesteps agree best in the images, for a window whose
/// timesteps span `span_s` seconds: a coarse grid over +-[`MAX_YAW_RATE`],
/// a fine grid around its minimum, then the vertex of the parabola through
/// the fine minimum and its neighbours. None when a candidate cannot be
/// scored, the span is not positive, or the minimum is at the grid's end (a
/// turn faster than any tried, or a curve that does not settle it).
pub fn best_yaw_rate(
    poses_at: impl Fn(f64) -> PosedFrames + Sync,
    views: &[Option<PhotoView>],
    span_s: f64,
) -> Option<f64> {
    // Also refuses NaN.
    if span_s.is_nan() || span_s <= 0.0 {
        return None;
    }
    let score = |rates: &[f64]| -> Option<Vec<f64>> {
        rates
            .par_iter()
            .map(|&rate| window_dissimilarity(&poses_at(rate), views))
            .collect()
    };
    let coarse_step = YAW_COARSE_TURN / span_s;
    let steps = (MAX_YAW_RATE / coarse_step).ceil().max(1.0) as i32;
    let coarse: Vec<f64> = (-steps..=steps).map(|k| k as f64 * coarse_step).collect();
    let coarse_costs = score(&coarse)?;
    let k = lowest(&coarse_costs)?;
    if k == 0 || k + 1 == coarse.len() {
        return None;
    }
    let fine_step = coarse_step * YAW_FINE_FRACTION;
    let span = (1.0 / YAW_FINE_FRACTION).round() as i32;
    let fine: Vec<f64> = (-span..=span)
        .map(|j| coarse[k] + j as f64 * fine_step)
        .collect();
    let fine_costs = score(&fine)?;
    let j = lowest(&fine_costs)?;
    if j == 0 || j + 1 == fine.len() {
        return Some(fine[j]);
    }
    let (left, middle, right) = (fine_costs[j - 1], fine_costs[j], fine_costs[j + 1]);
    let curvature = left - 2.0 * middle + right;
    let offset = if curvature > 0.0 {
        (0.5 * (left - right) / curvature).clamp(-1.0, 1.0)
    } else {
        0.0
    };
    let rate = fine[j] + offset * fine_step;
    tracing::debug!("photometric yaw rate {rate:.4} rad/s");
    Some(rate)
}

/// Index of the smallest of `values` (None when empty).
fn lowest(values: &[f64]) -> Option<usize> {
    (0..values.len()).min_by(|&a, &b| values[a].total_cmp(&values[b]))
}

/// Least photometric dissimilarity this far below both ends of the curve
/// counts as a minimum; a flatter curve (a trajectory that barely moves, so
/// stretching it changes nothing) leaves the stretch to the ego gain.
const MIN_CURVE_DEPTH: f64 = 0.005;

/// Index of the curve's minimum when it is interior and at least
/// `MIN_CURVE_DEPTH` below both ends.
fn interior_minimum(curve: &[(f64, f64)]) -> Option<usize> {
    let (k, &(_, lowest)) = curve
        .iter()
        .enumerate()
        .min_by(|a, b| a.1 .1.total_cmp(&b.1 .1))?;
    if k == 0 || k + 1 == curve.len() {
        return None;
    }
    let ends = curve[0].1.min(curve[curve.len() - 1].1);
    (ends - lowest >= MIN_CURVE_DEPTH).then_some(k)
}

/// The stretch at the vertex of the parabola through three (stretch, cost)
/// points in log stretch, kept between the outer two; the middle one's
/// stretch where they do not bend upwards.
fn parabola_vertex(left: (f64, f64), middle: (f64, f64), right: (f64, f64)) -> f64 {
    let (x0, x1, x2) = (left.0.ln(), middle.0.ln(), right.0.ln());
    let (y0, y1, y2) = (left.1, middle.1, right.1);
    let denominator = (x0 - x1) * (x0 - x2) * (x1 - x2);
    let a = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / denominator;
    let b = (x2 * x2 * (y0 - y1) + x1 * x1 * (y2 - y0) + x0 * x0 * (y1 - y2)) / denominator;
    let vertex = if a > 0.0 && a.is_finite() {
        -b / (2.0 * a)
    } else {
        x1
    };
    vertex.clamp(x0, x2).exp()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Translation3;

    const SIZE: usize = 64;
    /// Depth of the textured wall the test cameras look at (metres).
    const WALL_Z: f64 = 12.0;

    fn intrinsics() -> Intrinsics {
        Intrinsics::centered(SIZE as u32, SIZE as u32, 40.0, 40.0)
    }

    /// Grey level of the wall at (x, y): smooth, so bilinear sampling is
    /// close to exact, and not periodic within the views.
    fn texture(x: f64, y: f64) -> f32 {
        (0.5 + 0.2 * (1.3 * x).sin() + 0.2 * (0.9 * y + 0.4 * x).cos() + 0.1 * (0.31 * x * y).sin())
            as f32
    }

    /// A camera at `centre` (no rotation) looking at the wall z = WALL_Z.
    fn wall_view(centre: Vector3<f64>) -> PhotoView {
        posed_wall_view(&Isometry3::translation(centre.x, centre.y, centre.z))
    }

    /// A camera at `world_from_cam` looking at the wall z = WALL_Z.
    fn posed_wall_view(world_from_cam: &Isometry3<f64>) -> PhotoView {
        let k = intrinsics();
        let centre = world_from_cam.translation.vector;
        let mut grey = Vec::with_capacity(SIZE * SIZE);
        let mut points = Vec::new();
        for v in 0..SIZE {
            for u in 0..SIZE {
                let ray = k.ray_at(u as f64 + 0.5, v as f64 + 0.5);
                let world_ray = world_from_cam.rotation * ray;
                let world = centre + world_ray * ((WALL_Z - centre.z) / world_ray.z);
                let local = world_from_cam.inverse() * Point3::from(world);
                let local = local.coords;
                let level = texture(world.x, world.y);
                grey.push(level);
                if u % POINT_STRIDE == 0 && v % POINT_STRIDE == 0 {
                    points.push((local, level));
                }
            }
        }
        PhotoView {
            width: SIZE,
            height: SIZE,
            grey,
            valid: vec![true; SIZE * SIZE],
            intrinsics: k,
            points,
        }
    }

    /// Frames at `true_centres` (one per timestep), posed by `predicted`
    /// centres stretched about the first: what `best_stretch` sees.
    fn stretch_for(true_centres: &[Vector3<f64>], predicted: &[Vector3<f64>]) -> Option<f64> {
        let views: Vec<Option<PhotoView>> =
            true_centres.iter().map(|c| Some(wall_view(*c))).collect();
        let anchor = predicted[0];
        let poses_at = |stretch: f64| -> PosedFrames {
            predicted
                .iter()
                .enumerate()
                .map(|(t, c)| {
                    let position = anchor + (c - anchor) * stretch;
                    (
                        t,
                        t,
                        Isometry3::from_parts(Translation3::from(position), Default::default()),
                    )
                })
                .collect()
        };
        best_stretch(poses_at, &views, 1.0)
    }

    /// Frames 1.2 m apart along the wall, one per timestep 0.5 s apart,
    /// truly turning about the vertical (camera -y) at `true_rate` rad/s; the
    /// "model" poses them at the right centres without a turn.
    fn yaw_rate_for(true_rate: f64) -> Option<f64> {
        let up = -Vector3::y();
        let at = |k: usize, rate: f64| {
            Isometry3::from_parts(
                Translation3::new(1.2 * k as f64, 0.0, 0.0),
                UnitQuaternion::from_scaled_axis(up * (rate * 0.5 * k as f64)),
            )
        };
        let views: Vec<Option<PhotoView>> = (0..4)
            .map(|k| Some(posed_wall_view(&at(k, true_rate))))
            .collect();
        best_yaw_rate(
            |rate| (0..4).map(|k| (k, k, at(k, rate))).collect(),
            &views,
            1.5,
        )
    }

    #[test]
    fn a_turn_the_model_missed_is_found_in_the_images() {
        for true_rate in [0.2, -0.35] {
            let rate = yaw_rate_for(true_rate).expect("a clear minimum");
            assert!((rate - true_rate).abs() < 0.01, "{true_rate}: {rate}");
        }
        let rate = yaw_rate_for(0.0).expect("a clear minimum");
        assert!(rate.abs() < 0.01, "straight: {rate}");
    }

    #[test]
    fn each_step_of_a_lane_change_gets_its_own_turn_from_the_images() {
        // Frames 1.2 m apart along the wall, 0.5 s apart, whose heading turns
        // one way and back (no single yaw rate fits); the "model" poses them
        // at the right centres without a turn, the anchor first.
        let up = -Vector3::y();
        let true_turns = [0.0, 0.1, 0.05, -0.12];
        let at = |turns: &[f64], k: usize| {
            let heading: f64 = turns[1..=k].iter().sum();
            Isometry3::from_parts(
                Translation3::new(1.2 * k as f64, 0.0, 0.0),
                UnitQuaternion::from_scaled_axis(up * heading),
            )
        };
        let views: Vec<Option<PhotoView>> = (0..4)
            .map(|k| Some(posed_wall_view(&at(&true_turns, k))))
            .collect();
        let (turns, set) = best_step_turns(
            |turns| (0..4).map(|k| (k, k, at(turns, k))).collect(),
            &views,
            &[0.0, 0.5, 0.5, 0.5],
            0,
        );
        assert_eq!(set, 3);
        // Each timestep's heading within 0.015 rad (0.9 deg; the one-rate
        // search above is within 0.01 rad/s, 0.015 rad over its 1.5 s).
        for k in 1..4 {
            let heading: f64 = turns[1..=k].iter().sum();
            let truth: f64 = true_turns[1..=k].iter().sum();
            assert!((heading - truth).abs() < 0.015, "timestep {k}: {turns:?}");
        }
        assert_eq!(turns[0], 0.0);
    }

    #[test]
    fn a_turn_is_not_searched_where_no_pair_scores() {
        // Untextured frames: no pair has a correlation, so no rate is chosen.
        let flat = |x: f64| {
            let mut view = wall_view(Vector3::new(x, 0.0, 0.0));
            view.grey.iter_mut().for_each(|g| *g = 0.5);
            view.points.iter_mut().for_each(|p| p.1 = 0.5);
            Some(view)
        };
        let views = vec![flat(0.0), flat(1.0)];
        let poses_at = |rate: f64| -> PosedFrames {
            (0..2)
                .map(|k| {
                    let pose = Isometry3::from_parts(
                        Translation3::new(k as f64, 0.0, 0.0),
                        UnitQuaternion::from_scaled_axis(Vector3::y() * rate * k as f64),
                    );
                    (k, k, pose)
                })
                .collect()
        };
        assert_eq!(best_yaw_rate(poses_at, &views, 1.0), None);
        // Nor where the window spans no time.
        let textured = vec![
            Some(wall_view(Vector3::zeros())),
            Some(wall_view(Vector3::x())),
        ];
        assert_eq!(best_yaw_rate(poses_at, &textured, 0.0), None);
    }

    #[test]
    fn a_frame_compared_with_itself_correlates_fully() {
        let view = wall_view(Vector3::zeros());
        let pose = Isometry3::identity();
        let score = pair_score(&view, &pose, &view, &pose).expect("scored");
        // Points on the image's first row and column may round off it.
        let points = (SIZE / POINT_STRIDE).pow(2);
        assert!(
            score.pixels * 10 >= points * 9,
            "{} of {points}",
            score.pixels
        );
        assert!(score.correlation > 0.999, "{}", score.correlation);
    }

    #[test]
    fn a_shrunk_sideways_trajectory_is_stretched_back() {
        // The cameras move 1.2 m per timestep along the wall; the "model" says 0.6.
        let truth: Vec<Vector3<f64>> = (0..4)
            .map(|t| Vector3::new(1.2 * t as f64, 0.0, 0.0))
            .collect();
        let predicted: Vec<Vector3<f64>> = truth.iter().map(|c| c * 0.5).collect();
        let stretch = stretch_for(&truth, &predicted).expect("a clear minimum");
        assert!((stretch - 2.0).abs() < 0.06, "stretch {stretch}");
    }

    #[test]
    fn an_overshot_forward_trajectory_is_shrunk_back() {
        // Towards the wall, 1.5 m per timestep; the "model" says 3 m.
        let truth: Vec<Vector3<f64>> = (0..3)
            .map(|t| Vector3::new(0.0, 0.0, 1.5 * t as f64))
            .collect();
        let predicted: Vec<Vector3<f64>> = truth.iter().map(|c| c * 2.0).collect();
        let stretch = stretch_for(&truth, &predicted).expect("a clear minimum");
        assert!((stretch - 0.5).abs() < 0.02, "stretch {stretch}");
    }

    #[test]
    fn a_trajectory_that_does_not_move_leaves_the_stretch_to_the_gain() {
        // The rig truly moves, but the "model" puts every timestep at the
        // anchor: no stretch changes the poses, so the curve is flat.
        let truth: Vec<Vector3<f64>> = (0..3)
            .map(|t| Vector3::new(1.0 * t as f64, 0.0, 0.0))
            .collect();
        let predicted = vec![Vector3::zeros(); 3];
        assert_eq!(stretch_for(&truth, &predicted), None);
    }

    /// Camera height above the road in the road tests (metres).
    const ROAD_CAMERA_HEIGHT: f64 = 1.6;

    /// A camera `forward` metres along the road, 1.6 m up, looking ahead and
    /// 10 degrees down (camera x right, y down, z ahead; road x ahead, z up).
    fn road_from_camera(forward: f64) -> Isometry3<f64> {
        let ahead = nalgebra::Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
        let rotation = nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), 10f64.to_radians())
            * nalgebra::Rotation3::from_matrix_unchecked(ahead);
        Isometry3::from_parts(
            Translation3::new(forward, 0.0, ROAD_CAMERA_HEIGHT),
            nalgebra::UnitQuaternion::from_rotation_matrix(&rotation),
        )
    }

    /// The road view of a camera at `road_from_cam` over a road textured
    /// like the wall; the sky is flat.
    fn road_view(road_from_cam: &Isometry3<f64>) -> PhotoView {
        let k = intrinsics();
        let mut grey = Vec::with_capacity(SIZE * SIZE);
        for v in 0..SIZE {
            for u in 0..SIZE {
                let ray = road_from_cam.rotation * k.ray_at(u as f64 + 0.5, v as f64 + 0.5);
                grey.push(if ray.z < -1e-6 {
                    let hit = road_from_cam.translation.vector - ray * (ROAD_CAMERA_HEIGHT / ray.z);
                    texture(hit.x, hit.y)
                } else {
                    0.9
                });
            }
        }
        PhotoView::of_road(SIZE, SIZE, grey, vec![true; SIZE * SIZE], k, road_from_cam)
            .expect("a road view")
    }

    #[test]
    fn road_views_put_their_points_on_the_road_below_the_horizon() {
        let road_from_cam = road_from_camera(0.0);
        let view = road_view(&road_from_cam);
        assert!(view.points.len() > 300, "{} points", view.points.len());
        let min_sin = GROUND_MIN_DEPRESSION_DEG.to_radians().sin();
        for (point, _) in &view.points {
            let on_road = road_from_cam * Point3::from(*point);
            assert!(on_road.z.abs() < 1e-9, "{on_road}");
            let ray = road_from_cam.rotation * point.normalize();
            assert!(-ray.z >= min_sin - 1e-12, "{ray}");
        }
        // A base frame that is not on the road (a camera 0.1 m up) gives no view.
        let low = Isometry3::from_parts(Translation3::new(0.0, 0.0, 0.1), road_from_cam.rotation);
        let grey = vec![0.5; SIZE * SIZE];
        assert!(PhotoView::of_road(
            SIZE,
            SIZE,
            grey,
            vec![true; SIZE * SIZE],
            intrinsics(),
            &low
        )
        .is_none());
    }

    #[test]
    fn the_road_stretches_a_shrunk_forward_trajectory_back() {
        // 2 m per timestep along the road; the "model" says 0.8 m.
        let truth: Vec<Isometry3<f64>> = (0..3).map(|t| road_from_camera(2.0 * t as f64)).collect();
        let views: Vec<Option<PhotoView>> = truth.iter().map(|p| Some(road_view(p))).collect();
        let poses_at = |stretch: f64| -> PosedFrames {
            truth
                .iter()
                .enumerate()
                .map(|(t, road_from_cam)| {
                    let mut ref_from_cam = truth[0].inverse() * road_from_cam;
                    ref_from_cam.translation.vector *= 0.4 * stretch;
                    (t, t, ref_from_cam)
                })
                .collect()
        };
        let stretch = best_stretch(poses_at, &views, 1.0).expect("a clear minimum");
        assert!((stretch - 2.5).abs() < 0.1, "stretch {stretch}");
    }

    /// The grey image of a road camera `along` metres down the road.
    fn road_grey(along: f64) -> GreyImage {
        let view = road_view(&road_from_camera(along));
        GreyImage {
            width: view.width,
            height: view.height,
            grey: view.grey,
            valid: view.valid,
        }
    }

    /// The view of a camera at `road_from_cam` over a flat grey road.
    fn flat_road_view(road_from_cam: &Isometry3<f64>) -> Option<PhotoView> {
        PhotoView::of_road(
            SIZE,
            SIZE,
            vec![0.5; SIZE * SIZE],
            vec![true; SIZE * SIZE],
            intrinsics(),
            road_from_cam,
        )
    }

    /// Road cameras `along` metres down the road, and their views.
    fn road_cameras_at(along: &[f64]) -> (Vec<Isometry3<f64>>, Vec<Option<PhotoView>>) {
        let truth: Vec<Isometry3<f64>> = along.iter().map(|&x| road_from_camera(x)).collect();
        let views = truth.iter().map(|p| Some(road_view(p))).collect();
        (truth, views)
    }

    /// A road camera per timestep whose "model" steps 1 m along the road,
    /// each step scaled by its factor, in the first camera's frame.
    fn one_metre_steps(truth: &[Isometry3<f64>], factors: &[f64]) -> PosedFrames {
        let mut x = 0.0;
        (0..truth.len())
            .map(|t| {
                if t > 0 {
                    x += factors[t];
                }
                (t, t, truth[0].inverse() * road_from_camera(x))
            })
            .collect()
    }

    #[test]
    fn each_step_of_a_slowing_trajectory_gets_its_own_length_from_the_road() {
        // 2.5 m, then 1 m, then 0.4 m along the road; the "model" says 1 m each.
        let along = [0.0, 2.5, 3.5, 3.9];
        let (truth, views) = road_cameras_at(&along);
        let poses_at = |factors: &[f64]| one_metre_steps(&truth, factors);
        let (factors, set) = best_step_factors(poses_at, &views, truth.len(), 0, &[]);
        assert_eq!(set, 3, "{factors:?}");
        assert_eq!(factors[0], 1.0);
        // Each timestep within 5 cm of where it is (the "model" put them 1.5 m,
        // 1.5 m and 0.9 m off; its steps are 1 m, so the factors are metres).
        let mut x = 0.0;
        for k in 1..along.len() {
            x += factors[k];
            assert!((x - along[k]).abs() < 0.05, "timestep {k}: {factors:?}");
        }
    }

    #[test]
    fn a_camera_that_stood_still_is_told_from_one_that_crept_forward() {
        let here = road_grey(0.0);
        let still = unmoved_blocks(&here, &road_grey(0.0)).expect("same size");
        assert!(still.textured >= STILL_MIN_BLOCKS, "{still:?}");
        assert_eq!(still.unmoved, still.textured);
        assert_eq!(step_motion(still), StepMotion::Still);
        // 30 cm ahead (0.6 m/s at 2 Hz) the road near the camera moves by pixels.
        let crept = unmoved_blocks(&here, &road_grey(0.3)).expect("same size");
        assert_eq!(crept.textured, still.textured);
        assert_eq!(step_motion(crept), StepMotion::Moving, "{crept:?}");
    }

    #[test]
    fn a_standstill_is_kept_where_traffic_passes_and_noise_is_not_motion() {
        let here = road_grey(0.0);
        let mut again = road_grey(0.0);
        // Noise of a third of a grey level, and a car over three blocks.
        for (i, grey) in again.grey.iter_mut().enumerate() {
            *grey += if i % 2 == 0 { 0.0013 } else { -0.0013 };
            if (SIZE * 24..SIZE * 32).contains(&i) && i % SIZE < 24 {
                *grey = 1.0 - *grey;
            }
        }
        let blocks = unmoved_blocks(&here, &again).expect("same size");
        assert!(blocks.unmoved < blocks.textured, "{blocks:?}");
        assert_eq!(step_motion(blocks), StepMotion::Still, "{blocks:?}");
    }

    #[test]
    fn flat_images_or_different_sizes_say_nothing_of_a_standstill() {
        let flat = |width: usize| GreyImage {
            width,
            height: SIZE,
            grey: vec![0.5; width * SIZE],
            valid: vec![true; width * SIZE],
        };
        let blocks = unmoved_blocks(&flat(SIZE), &flat(SIZE)).expect("same size");
        assert_eq!(blocks.textured, 0);
        assert_eq!(step_motion(blocks), StepMotion::Moving);
        assert_eq!(unmoved_blocks(&flat(SIZE), &flat(SIZE / 2)), None);
    }

    #[test]
    fn a_standing_step_is_not_searched_and_keeps_its_factor() {
        use StepMotion::{Moving, Still};
        // 2 m, then nothing; the "model" says 1 m each. The standstill is
        // placed by its caller (factor 0 there): here step 2 is left alone.
        let along = [0.0, 2.0, 2.0];
        let (truth, views) = road_cameras_at(&along);
        let poses_at = |factors: &[f64]| {
            let mut zeroed = factors.to_vec();
            zeroed[2] = 0.0;
            one_metre_steps(&truth, &zeroed)
        };
        let (factors, set) =
            best_step_factors(poses_at, &views, truth.len(), 0, &[Moving, Moving, Still]);
        assert_eq!(set, 1, "{factors:?}");
        assert_eq!(factors[2], 1.0);
        assert!((factors[1] - 2.0).abs() < 0.05, "{factors:?}");
    }

    #[test]
    fn slow_steps_start_short_and_reach_what_the_grid_alone_cannot() {
        use StepMotion::{Moving, Slow};
        // 0.8 m per step where the "model" says 4 m: a fifth, below the
        // grid's lower end (a quarter), so unmarked steps find no minimum.
        let along = [0.0, 0.8, 1.6];
        let (truth, views) = road_cameras_at(&along);
        let poses_at = |factors: &[f64]| {
            let metres: Vec<f64> = factors.iter().map(|f| 4.0 * f).collect();
            one_metre_steps(&truth, &metres)
        };
        let (factors, _) = best_step_factors(poses_at, &views, truth.len(), 0, &[]);
        assert!(factors[1] >= 0.25 && factors[2] >= 0.25, "{factors:?}");
        let slow = [Moving, Slow, Slow];
        let (factors, set) = best_step_factors(poses_at, &views, truth.len(), 0, &slow);
        assert_eq!(set, 2, "{factors:?}");
        for k in 1..3 {
            assert!(
                (4.0 * factors[k] - 0.8).abs() < 0.05,
                "step {k}: {factors:?}"
            );
        }
    }

    #[test]
    fn a_step_the_images_cannot_settle_keeps_its_length() {
        // A flat grey road: no pair can be scored (a flat image has no
        // correlation), so no step's curve exists.
        let truth: Vec<Isometry3<f64>> = (0..3).map(|t| road_from_camera(t as f64)).collect();
        let views: Vec<Option<PhotoView>> = truth.iter().map(flat_road_view).collect();
        let poses_at = |factors: &[f64]| one_metre_steps(&truth, factors);
        let (factors, set) = best_step_factors(poses_at, &views, truth.len(), 0, &[]);
        assert_eq!((factors, set), (vec![1.0; 3], 0));
    }

    /// Centres of four cameras along the wall and the "model's" guesses:
    /// the first (the reference) right, the others off by up to 0.8 m.
    fn displaced_centres() -> (Vec<Vector3<f64>>, Vec<Isometry3<f64>>) {
        let truth: Vec<Vector3<f64>> = (0..4)
            .map(|t| Vector3::new(1.2 * t as f64, 0.3 * t as f64, 0.0))
            .collect();
        let errors = [
            Vector3::zeros(),
            Vector3::new(0.6, -0.3, 0.0),
            Vector3::new(-0.5, 0.4, 0.8),
            Vector3::new(0.3, 0.5, -0.6),
        ];
        let guesses = truth
            .iter()
            .zip(errors)
            .map(|(c, e)| Isometry3::from_parts(Translation3::from(c + e), Default::default()))
            .collect();
        (truth, guesses)
    }

    #[test]
    fn refinement_moves_displaced_centres_back_to_where_the_images_agree() {
        let (truth, mut poses) = displaced_centres();
        let views: Vec<Option<PhotoView>> = truth.iter().map(|c| Some(wall_view(*c))).collect();
        let error = |poses: &[Isometry3<f64>]| -> Vec<f64> {
            poses
                .iter()
                .zip(&truth)
                .map(|(p, c)| (p.translation.vector - c).norm())
                .collect()
        };
        let before = error(&poses);
        let search = PoseSearch {
            translation_step: 0.1,
            rotation_step_rad: 0.0,
            // Each frame is first scored against others still off: after two
            // rounds they agree with each other about 0.1 m from the reference.
            rounds: 4,
        };
        let moved = refine_groups(
            &mut poses,
            &views,
            &single_frames(4),
            0,
            search.translation_step * WALL_Z,
            &search,
        );
        let after = error(&poses);
        assert_eq!(moved, 3, "every frame but the reference moves");
        assert_eq!(after[0], 0.0, "the reference stays");
        for (k, (b, a)) in before.iter().zip(&after).enumerate().skip(1) {
            // The finest step is 1.2 m / 64, about 2 cm.
            assert!(
                *a < 0.1 && *a < b / 5.0,
                "frame {k}: {b:.3} m off before, {a:.3} m after"
            );
        }
        for pose in &poses {
            assert_eq!(pose.rotation, UnitQuaternion::identity(), "rotations stay");
        }
    }

    #[test]
    fn refinement_leaves_frames_without_a_view_and_correct_poses_alone() {
        let (truth, guesses) = displaced_centres();
        // Frame 2 has no view: it stays, and the others still agree with each other.
        let mut poses = guesses.clone();
        let views: Vec<Option<PhotoView>> = truth
            .iter()
            .enumerate()
            .map(|(k, c)| (k != 2).then(|| wall_view(*c)))
            .collect();
        refine_groups(
            &mut poses,
            &views,
            &single_frames(4),
            0,
            1.2,
            &IMAGE_POSE_SEARCH,
        );
        assert_eq!(poses[2], guesses[2]);
        assert!((poses[1].translation.vector - truth[1]).norm() < 0.1);
        // Poses that already agree are not moved.
        let mut exact: Vec<Isometry3<f64>> = truth
            .iter()
            .map(|c| Isometry3::from_parts(Translation3::from(*c), Default::default()))
            .collect();
        let all_views: Vec<Option<PhotoView>> = truth.iter().map(|c| Some(wall_view(*c))).collect();
        refine_groups(
            &mut exact,
            &all_views,
            &single_frames(4),
            0,
            1.2,
            &IMAGE_POSE_SEARCH,
        );
        for (pose, c) in exact.iter().zip(&truth) {
            assert!((pose.translation.vector - c).norm() < 0.05, "{pose:?}");
        }
    }

    #[test]
    fn a_group_moves_as_one_and_keeps_its_shape() {
        // Two "timesteps" of two cameras each; the second timestep is off by
        // one common offset, and its two cameras' relative pose is right.
        let truth = [
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(0.4, 0.0, 0.0),
            Vector3::new(1.2, 0.3, 0.0),
            Vector3::new(1.6, 0.3, 0.0),
        ];
        let offset = Vector3::new(0.5, -0.4, 0.6);
        let mut poses: Vec<Isometry3<f64>> = truth
            .iter()
            .enumerate()
            .map(|(k, c)| {
                let off = if k >= 2 { offset } else { Vector3::zeros() };
                Isometry3::from_parts(Translation3::from(c + off), Default::default())
            })
            .collect();
        let views: Vec<Option<PhotoView>> = truth.iter().map(|c| Some(wall_view(*c))).collect();
        let groups = vec![vec![0, 1], vec![2, 3]];
        let search = PoseSearch {
            translation_step: 0.1,
            rotation_step_rad: 0.0,
            rounds: 2,
        };
        let moved = refine_groups(
            &mut poses,
            &views,
            &groups,
            1,
            search.translation_step * WALL_Z,
            &search,
        );
        assert_eq!(moved, 2, "the group without the reference moves");
        for k in 0..2 {
            assert_eq!(
                poses[k].translation.vector, truth[k],
                "frame {k} of the reference group stays"
            );
        }
        let error = (poses[2].translation.vector - truth[2]).norm();
        assert!(
            error < 0.1 && error < offset.norm() / 5.0,
            "{error:.3} m off"
        );
        let shape = poses[3].translation.vector - poses[2].translation.vector;
        assert!(
            (shape - (truth[3] - truth[2])).norm() < 1e-12,
            "the group kept its shape: {shape:?}"
        );
    }

    #[test]
    fn views_posed_where_they_were_taken_agree_best() {
        let truth = [
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(0.5, 0.0, 0.0),
            Vector3::new(1.0, 0.2, 0.0),
        ];
        let views: Vec<Option<PhotoView>> = truth.iter().map(|c| Some(wall_view(*c))).collect();
        let posed = |scale: f64| -> Vec<Isometry3<f64>> {
            truth
                .iter()
                .map(|c| Isometry3::from_parts(Translation3::from(c * scale), Default::default()))
                .collect()
        };
        let at_truth = mean_agreement(&posed(1.0), &views).expect("the views overlap");
        let short = mean_agreement(&posed(0.3), &views).expect("the views overlap");
        let long = mean_agreement(&posed(2.0), &views).expect("the views overlap");
        assert!(at_truth > 0.9, "{at_truth}");
        assert!(
            at_truth > short && at_truth > long,
            "{at_truth} {short} {long}"
        );
        assert_eq!(mean_agreement(&posed(1.0), &[None, None, None]), None);
    }

    #[test]
    fn frames_without_views_give_no_stretch() {
        let truth: Vec<Vector3<f64>> = (0..3)
            .map(|t| Vector3::new(1.0 * t as f64, 0.0, 0.0))
            .collect();
        let views: Vec<Option<PhotoView>> = vec![None, None, None];
        let poses_at = |_: f64| -> PosedFrames {
            truth
                .iter()
                .enumerate()
                .map(|(t, c)| {
                    (
                        t,
                        t,
                        Isometry3::from_parts(Translation3::from(*c), Default::default()),
                    )
                })
                .collect()
        };
        assert_eq!(best_stretch(poses_at, &views, 1.0), None);
    }

    #[test]
    fn samples_off_the_image_or_not_finite_are_refused() {
        let view = wall_view(Vector3::zeros());
        assert!(view.sample(32.0, 32.0).is_some());
        for (x, y) in [
            (f64::NAN, 10.0),
            (f64::INFINITY, 10.0),
            (10.0, f64::NEG_INFINITY),
            (0.2, 10.0),
            (SIZE as f64, 10.0),
            (10.0, SIZE as f64 - 0.2),
        ] {
            assert_eq!(view.sample(x, y), None, "({x}, {y})");
        }
    }

    #[test]
    fn the_parabola_finds_the_vertex_between_samples() {
        // cost = (ln s - ln 1.7)^2 sampled at 1.5, 1.6, 2.0.
        let cost = |s: f64| (s.ln() - 1.7f64.ln()).powi(2);
        let at = |s: f64| (s, cost(s));
        let vertex = parabola_vertex(at(1.5), at(1.6), at(2.0));
        assert!((vertex - 1.7).abs() < 1e-9, "{vertex}");
        // Not bending upwards: the middle sample.
        assert_eq!(parabola_vertex((1.0, 0.0), (2.0, 1.0), (4.0, 0.0)), 2.0);
    }
}
