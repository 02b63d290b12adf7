//! Rig-rigid poses without a calibration: a log always says which channel
//! and which timestep a frame belongs to, even when it carries no extrinsics
//! (and the model was told nothing, `--metadata none`). The cameras of one
//! timestep are still one rigid body, so the window's poses are factored as
//! `ref_from_cam(t, k) = ref_from_rig(t) * rig_from_cam(k)`: one rig pose
//! per timestep and one mounting per channel, both estimated from the
//! window's own per-frame poses, and every frame is placed from the two.
//!
//! Rotations by alternating chordal means, then the frames whose rotation
//! is far from the fit (the model turned that one frame) are left out of the
//! fit and refitted; translations by alternating per-axis medians, so one
//! frame far off does not pull its timestep or its channel. The mounting's
//! gauge is the channel with the most frames (`rig_from_cam` = identity).
//! Units are the window's (model units, or metres in a metric window).
//! Trigger skew is not modelled: at a constant speed a channel's mounting
//! absorbs its own.

use std::cmp::Reverse;
use std::collections::{BTreeMap, BTreeSet};

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use crate::geometry::chordal_mean;
use crate::util::stats::median;

use super::decode::DecodedFrame;
use super::photometric::{step_motion, unmoved_blocks, GreyImage, StepMotion, UnmovedBlocks};
use super::rigid::{derivative_weights, median_vector, move_frame};

/// Alternations of each fit; a window of 5 timesteps settles in a few.
const ITERATIONS: usize = 12;
/// A frame whose rotation is this far (deg) from the fit, and 3x the
/// window's median residual, is left out of the refit.
const OUTLIER_MIN_DEG: f64 = 10.0;
const OUTLIER_MEDIAN_FACTOR: f64 = 3.0;

/// Places each frame of the window from its timestep's fused rig pose and its
/// channel's estimated mounting. Needs two timesteps and two channels that
/// share one; a channel never seen beside the gauge channel keeps its own
/// poses. `ego_gain` stretches the rig trajectory about the reference
/// frame's timestep (1 leaves it; `EgoGain`). Returns how many frames were
/// placed.
pub fn fuse_estimated_rig(frames: &mut [DecodedFrame], ego_gain: f64) -> usize {
    let finite = |pose: &Isometry3<f64>| {
        pose.translation.vector.iter().all(|v| v.is_finite())
            && pose.rotation.coords.iter().all(|v| v.is_finite())
    };
    // (timestep, camera) -> frame index; a key seen twice keeps its first frame.
    let mut slots: BTreeMap<(usize, usize), usize> = BTreeMap::new();
    for (index, frame) in frames.iter().enumerate() {
        if finite(&frame.ref_from_cam) {
            slots.entry((frame.timestep, frame.camera)).or_insert(index);
        }
    }
    let timesteps: BTreeSet<usize> = slots.keys().map(|(t, _)| *t).collect();
    let cameras: BTreeSet<usize> = slots.keys().map(|(_, k)| *k).collect();
    if timesteps.len() < 2 || cameras.len() < 2 {
        return 0;
    }
    let frames_of = |camera: usize| slots.keys().filter(|(_, k)| *k == camera).count();
    let Some(gauge) = cameras
        .iter()
        .copied()
        .max_by_key(|&c| (frames_of(c), Reverse(c)))
    else {
        return 0;
    };
    let rotation_of = |key: &(usize, usize)| frames[slots[key]].ref_from_cam.rotation;
    let centre_of = |key: &(usize, usize)| frames[slots[key]].ref_from_cam.translation.vector;

    // Mountings' rotations to start from: each channel relative to the gauge
    // channel at the timesteps they share.
    let mut mount_rotation: BTreeMap<usize, UnitQuaternion<f64>> = BTreeMap::new();
    mount_rotation.insert(gauge, UnitQuaternion::identity());
    for &camera in cameras.iter().filter(|&&c| c != gauge) {
        let relative: Vec<UnitQuaternion<f64>> = timesteps
            .iter()
            .filter(|&&t| slots.contains_key(&(t, gauge)) && slots.contains_key(&(t, camera)))
            .map(|&t| rotation_of(&(t, gauge)).inverse() * rotation_of(&(t, camera)))
            .collect();
        if let Ok(rotation) = chordal_mean(&relative, None) {
            mount_rotation.insert(camera, rotation);
        }
    }
    let mut fitted: BTreeSet<(usize, usize)> = slots
        .keys()
        .filter(|(_, k)| mount_rotation.contains_key(k))
        .copied()
        .collect();
    let mut rig_rotation: BTreeMap<usize, UnitQuaternion<f64>> = BTreeMap::new();
    for pass in 0..2 {
        for _ in 0..ITERATIONS {
            rig_rotation = fit_rig_rotations(&fitted, &mount_rotation, &rotation_of);
            for (&camera, rotation) in mount_rotation.iter_mut().filter(|(c, _)| **c != gauge) {
                let estimates: Vec<UnitQuaternion<f64>> = fitted
                    .iter()
                    .filter(|(_, k)| *k == camera)
                    .filter_map(|key| Some(rig_rotation.get(&key.0)?.inverse() * rotation_of(key)))
                    .collect();
                if let Ok(mean) = chordal_mean(&estimates, None) {
                    *rotation = mean;
                }
            }
        }
        rig_rotation = fit_rig_rotations(&fitted, &mount_rotation, &rotation_of);
        if pass == 1 {
            break;
        }
        let residual = |key: &(usize, usize)| -> Option<f64> {
            let predicted = rig_rotation.get(&key.0)? * mount_rotation.get(&key.1)?;
            Some(predicted.angle_to(&rotation_of(key)).to_degrees())
        };
        let Some(median_residual) = median(fitted.iter().filter_map(residual)) else {
            return 0;
        };
        let limit = OUTLIER_MIN_DEG.max(OUTLIER_MEDIAN_FACTOR * median_residual);
        let inliers: BTreeSet<(usize, usize)> = fitted
            .iter()
            .filter(|key| residual(key).is_some_and(|r| r <= limit))
            .copied()
            .collect();
        // Keep the fit when dropping would leave a timestep or channel unfitted.
        let covers = |set: &BTreeSet<(usize, usize)>| {
            let t: BTreeSet<usize> = set.iter().map(|k| k.0).collect();
            let c: BTreeSet<usize> = set.iter().map(|k| k.1).collect();
            t.len() == rig_rotation.len() && c.len() == mount_rotation.len()
        };
        if inliers.len() == fitted.len() || !covers(&inliers) {
            break;
        }
        fitted = inliers;
    }

    // Frame times, seconds from the window's first frame (absolute ns do not
    // fit an f64 exactly): a channel fires up to tens of ms off its timestep
    // and the rig moves meanwhile, so each timestep's rig moves at a velocity
    // taken from its neighbours' positions (as `rigid` does).
    let first_ns = slots
        .values()
        .map(|&i| frames[i].timestamp_ns)
        .min()
        .unwrap_or(0);
    let seconds = |key: &(usize, usize)| {
        frames[slots[key]].timestamp_ns.saturating_sub(first_ns) as f64 * 1e-9
    };
    let mut timestep_time: BTreeMap<usize, Vec<f64>> = BTreeMap::new();
    for key in &fitted {
        timestep_time.entry(key.0).or_default().push(seconds(key));
    }
    let timestep_time: BTreeMap<usize, f64> = timestep_time
        .into_iter()
        .map(|(t, times)| (t, times.iter().sum::<f64>() / times.len() as f64))
        .collect();
    let skew =
        |key: &(usize, usize)| seconds(key) - timestep_time.get(&key.0).copied().unwrap_or(0.0);
    let mut velocity: BTreeMap<usize, Vector3<f64>> = BTreeMap::new();
    let mut rig_position = BTreeMap::new();
    let mut mount_offset = BTreeMap::new();
    for pass in 0..2 {
        // Each frame's centre moved to its timestep's mean time.
        let centres: BTreeMap<(usize, usize), Vector3<f64>> = fitted
            .iter()
            .map(|key| {
                let v = velocity.get(&key.0).copied().unwrap_or_else(Vector3::zeros);
                (*key, centre_of(key) - v * skew(key))
            })
            .collect();
        (rig_position, mount_offset) = fit_translations(&centres, gauge, &rig_rotation);
        if pass == 0 {
            velocity = rig_velocities(&rig_position, &timestep_time);
        }
    }

    // The reference frame (the window's first) keeps its place: the pointmap
    // is predicted in its frame.
    let anchor = frames
        .first()
        .and_then(|f| rig_position.get(&f.timestep))
        .or(rig_position.values().next())
        .copied();
    if let Some(anchor) = anchor.filter(|_| ego_gain != 1.0) {
        for position in rig_position.values_mut() {
            *position = anchor + (*position - anchor) * ego_gain;
        }
        for v in velocity.values_mut() {
            *v *= ego_gain;
        }
    }
    let skews: BTreeMap<(usize, usize), f64> = slots.keys().map(|key| (*key, skew(key))).collect();
    let mut placed = 0;
    for (&(timestep, camera), &index) in &slots {
        let (Some(rotation), Some(position), Some(mount), Some(offset)) = (
            rig_rotation.get(&timestep),
            rig_position.get(&timestep),
            mount_rotation.get(&camera),
            mount_offset.get(&camera),
        ) else {
            continue;
        };
        let v = velocity
            .get(&timestep)
            .copied()
            .unwrap_or_else(Vector3::zeros);
        let at_frame_time = position + v * skews[&(timestep, camera)];
        let ref_from_rig = Isometry3::from_parts(Translation3::from(at_frame_time), *rotation);
        let rig_from_cam = Isometry3::from_parts(Translation3::from(*offset), *mount);
        move_frame(&mut frames[index], ref_from_rig * rig_from_cam);
        placed += 1;
    }
    placed
}

/// Rig positions and mounting offsets from the fitted frames' centres:
/// `centre(t, k) = rig_position(t) + rig_rotation(t) * mount_offset(k)`,
/// by alternating per-axis medians from the gauge channel's centres (its
/// offset is zero).
#[allow(clippy::type_complexity)]
fn fit_translations(
    centres: &BTreeMap<(usize, usize), Vector3<f64>>,
    gauge: usize,
    rig_rotation: &BTreeMap<usize, UnitQuaternion<f64>>,
) -> (BTreeMap<usize, Vector3<f64>>, BTreeMap<usize, Vector3<f64>>) {
    let cameras: BTreeSet<usize> = centres.keys().map(|(_, k)| *k).collect();
    let mut rig_position: BTreeMap<usize, Vector3<f64>> = centres
        .iter()
        .filter(|((_, k), _)| *k == gauge)
        .map(|((t, _), c)| (*t, *c))
        .collect();
    let mut mount_offset: BTreeMap<usize, Vector3<f64>> = BTreeMap::new();
    mount_offset.insert(gauge, Vector3::zeros());
    for _ in 0..ITERATIONS {
        for &camera in cameras.iter().filter(|&&c| c != gauge) {
            let estimates: Vec<Vector3<f64>> = centres
                .iter()
                .filter(|((_, k), _)| *k == camera)
                .filter_map(|((t, _), c)| {
                    Some(rig_rotation.get(t)?.inverse() * (c - rig_position.get(t)?))
                })
                .collect();
            if let Some(offset) = median_vector(&estimates) {
                mount_offset.insert(camera, offset);
            }
        }
        let mut estimates: BTreeMap<usize, Vec<Vector3<f64>>> = BTreeMap::new();
        for ((t, k), c) in centres {
            if let (Some(rotation), Some(offset)) = (rig_rotation.get(t), mount_offset.get(k)) {
                estimates.entry(*t).or_default().push(c - rotation * offset);
            }
        }
        rig_position = estimates
            .into_iter()
            .filter_map(|(t, positions)| Some((t, median_vector(&positions)?)))
            .collect();
    }
    (rig_position, mount_offset)
}

/// Each timestep's rig velocity: the derivative of the quadratic through it
/// and its neighbours (one-sided at the ends; linear with two timesteps).
fn rig_velocities(
    rig_position: &BTreeMap<usize, Vector3<f64>>,
    timestep_time: &BTreeMap<usize, f64>,
) -> BTreeMap<usize, Vector3<f64>> {
    let samples: Vec<(usize, f64, Vector3<f64>)> = rig_position
        .iter()
        .filter_map(|(t, p)| Some((*t, *timestep_time.get(t)?, *p)))
        .collect();
    let n = samples.len();
    let mut velocity = BTreeMap::new();
    if n < 2 {
        return velocity;
    }
    for (k, (timestep, time, _)) in samples.iter().enumerate() {
        let first = if n == 2 {
            0
        } else {
            k.saturating_sub(1).min(n - 3)
        };
        let stencil = &samples[first..(first + 3).min(n)];
        let times: Vec<f64> = stencil.iter().map(|s| s.1).collect();
        if let Some(weights) = derivative_weights(&times, *time) {
            let v = stencil.iter().zip(weights).map(|(s, w)| s.2 * w).sum();
            velocity.insert(*timestep, v);
        }
    }
    velocity
}

/// Each timestep's rig rotation: the chordal mean of its fitted frames'
/// `ref_from_cam * cam_from_rig`.
fn fit_rig_rotations(
    fitted: &BTreeSet<(usize, usize)>,
    mount_rotation: &BTreeMap<usize, UnitQuaternion<f64>>,
    rotation_of: &impl Fn(&(usize, usize)) -> UnitQuaternion<f64>,
) -> BTreeMap<usize, UnitQuaternion<f64>> {
    let mut estimates: BTreeMap<usize, Vec<UnitQuaternion<f64>>> = BTreeMap::new();
    for key in fitted {
        if let Some(mount) = mount_rotation.get(&key.1) {
            estimates
                .entry(key.0)
                .or_default()
                .push(rotation_of(key) * mount.inverse());
        }
    }
    estimates
        .into_iter()
        .filter_map(|(t, rotations)| Some((t, chordal_mean(&rotations, None).ok()?)))
        .collect()
}

/// Holds the standstills of a window placed as a rig by channel and
/// timestep: where the step from one timestep to the next stands still in
/// its images (`photometric::step_motion` on each channel's two frames,
/// `greys[i]` being frame i's image), every frame of the later timestep is
/// moved by the one rigid motion that puts a channel's camera where it was
/// the timestep before (the frames of a timestep move as one, so any
/// channel's serves). The search through the model's depth cannot tell a
/// standing step from a short one (docs/design-notes.md, "Standstills").
/// The timestep of frame 0, whose frame the pointmap is in, stays. Returns
/// the steps held.
pub fn hold_standstills(frames: &mut [DecodedFrame], greys: &[Option<GreyImage>]) -> usize {
    let mut by_timestep: BTreeMap<usize, BTreeMap<usize, usize>> = BTreeMap::new();
    for (index, frame) in frames.iter().enumerate() {
        by_timestep
            .entry(frame.timestep)
            .or_default()
            .entry(frame.camera)
            .or_insert(index);
    }
    let anchor = frames.first().map(|f| f.timestep);
    let steps: Vec<(usize, usize)> = by_timestep
        .keys()
        .zip(by_timestep.keys().skip(1))
        .map(|(&before, &after)| (before, after))
        .collect();
    let mut held = 0;
    for (before, after) in steps {
        if Some(after) == anchor {
            continue;
        }
        let (earlier, later) = (&by_timestep[&before], &by_timestep[&after]);
        let shared: Vec<(usize, usize)> = earlier
            .iter()
            .filter_map(|(camera, &a)| Some((a, *later.get(camera)?)))
            .collect();
        let mut blocks = UnmovedBlocks::default();
        for &(a, b) in &shared {
            let grey = |i: usize| greys.get(i).and_then(Option::as_ref);
            if let Some(counts) = grey(a).zip(grey(b)).and_then(|(a, b)| unmoved_blocks(a, b)) {
                blocks += counts;
            }
        }
        let Some(&(a, b)) = shared.first() else {
            continue;
        };
        if step_motion(blocks) != StepMotion::Still {
            continue;
        }
        let back = frames[a].ref_from_cam * frames[b].ref_from_cam.inverse();
        for frame in frames.iter_mut().filter(|f| f.timestep == after) {
            let ref_from_cam = back * frame.ref_from_cam;
            move_frame(frame, ref_from_cam);
        }
        held += 1;
    }
    held
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::test_util::{assert_poses_near, frame, pose};
    use nalgebra::Point3;

    /// 4 cameras x 5 timesteps of a rig driving +z and turning; each frame's
    /// pose is off by a small error of its own (a deterministic pattern), and
    /// frame (2, 1) is turned 40 degrees.
    fn noisy_window() -> (Vec<DecodedFrame>, Vec<Isometry3<f64>>) {
        let rig_from_cam = [
            pose(0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            pose(0.5, 0.1, 0.3, 0.0, 1.5, 0.0),
            pose(-0.5, 0.1, 0.3, 0.0, -1.5, 0.0),
            pose(0.0, 0.0, -1.5, 0.0, 3.1, 0.0),
        ];
        let mut frames = Vec::new();
        let mut truth = Vec::new();
        for t in 0..5 {
            let ref_from_rig = pose(
                0.1 * t as f64,
                0.0,
                1.0 * t as f64,
                0.0,
                0.05 * t as f64,
                0.0,
            );
            for (k, mount) in rig_from_cam.iter().enumerate() {
                let i = (t * 4 + k) as f64;
                let wobble = |s: f64| 0.05 * (1.7 * i + s).sin();
                let mut error = pose(
                    wobble(0.0),
                    wobble(1.0),
                    wobble(2.0),
                    0.02 * (2.3 * i).sin(),
                    0.02 * (3.1 * i).cos(),
                    0.0,
                );
                if (t, k) == (2, 1) {
                    error = pose(0.0, 0.0, 0.0, 0.0, 40f64.to_radians(), 0.0);
                }
                let exact = ref_from_rig * mount;
                frames.push(frame(t, k, exact * error));
                truth.push(exact);
            }
        }
        (frames, truth)
    }

    /// A 32x32 grey image of stripes at `phase` pixels (texture in both
    /// directions): the same phase is the same image.
    fn striped(phase: f64) -> Option<GreyImage> {
        let size = 32;
        let grey = (0..size * size)
            .map(|i| {
                let (u, v) = ((i % size) as f64, (i / size) as f64);
                (0.5 + 0.2 * ((u + phase) * 0.9).sin() + 0.2 * (v * 0.7).cos()) as f32
            })
            .collect();
        Some(GreyImage {
            width: size,
            height: size,
            grey,
            valid: vec![true; size * size],
        })
    }

    #[test]
    fn a_timestep_whose_images_did_not_change_is_put_back_where_the_one_before_was() {
        // Two cameras over three timesteps; the rig stood still from 0 to 1
        // (the same images), then moved (stripes shifted by 3 pixels). The
        // search put timestep 1 a metre on and turned it.
        let rig_from_cam = [
            pose(0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            pose(0.4, 0.0, 0.2, 0.0, 1.5, 0.0),
        ];
        let ref_from_rig = [
            pose(0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            pose(0.0, 0.0, 1.0, 0.0, 0.1, 0.0),
            pose(0.0, 0.0, 3.0, 0.0, 0.0, 0.0),
        ];
        let mut frames = Vec::new();
        let mut greys = Vec::new();
        for (t, rig) in ref_from_rig.iter().enumerate() {
            for (k, mount) in rig_from_cam.iter().enumerate() {
                let mut decoded = frame(t, k, rig * mount);
                decoded.points_cam = vec![[0.0, 0.0, 5.0]];
                frames.push(decoded);
                greys.push(striped(k as f64 * 10.0 + if t == 2 { 3.0 } else { 0.0 }));
            }
        }
        let points_before: Vec<Point3<f64>> = frames
            .iter()
            .map(|f| f.ref_from_cam * Point3::new(0.0, 0.0, 5.0))
            .collect();
        assert_eq!(hold_standstills(&mut frames, &greys), 1);
        let truth: Vec<Isometry3<f64>> = [0, 0, 2]
            .iter()
            .flat_map(|&t| rig_from_cam.iter().map(move |m| ref_from_rig[t] * m))
            .collect();
        assert_poses_near(&frames, &truth, 1e-9, 1e-9);
        // Each point stays where the model put it in the window's frame.
        for (f, before) in frames.iter().zip(&points_before) {
            let p = f.points_cam[0];
            let now = f.ref_from_cam * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            assert!((now - before).norm() < 1e-4, "{now} against {before}");
        }
        // Without the images nothing says the rig stood still.
        let mut untouched = frames.clone();
        assert_eq!(hold_standstills(&mut untouched, &[]), 0);
    }

    /// `noisy_window` with every frame at its true pose.
    fn exact_window() -> (Vec<DecodedFrame>, Vec<Isometry3<f64>>) {
        let (mut frames, truth) = noisy_window();
        for (f, exact) in frames.iter_mut().zip(&truth) {
            f.ref_from_cam = *exact;
        }
        (frames, truth)
    }

    #[test]
    fn a_window_without_calibration_gets_one_rig_per_timestep_and_one_mounting_per_channel() {
        let (mut frames, truth) = noisy_window();
        frames[5].points_cam = vec![[1.0, 2.0, 10.0]];
        let point_in_window = frames[5].ref_from_cam * Point3::new(1.0, 2.0, 10.0);
        let errors = |frames: &[DecodedFrame]| -> (f64, f64) {
            // The fit's gauge is not the truth's: compare the relative poses
            // of every frame pair (largest rotation error, RMS translation error).
            let mut rotation: f64 = 0.0;
            let mut squared = 0.0;
            let mut pairs = 0.0;
            for (i, (fi, ti)) in frames.iter().zip(&truth).enumerate() {
                for (fj, tj) in frames.iter().zip(&truth).skip(i + 1) {
                    let estimated = fi.ref_from_cam.inverse() * fj.ref_from_cam;
                    let expected = ti.inverse() * tj;
                    rotation = rotation.max(estimated.rotation.angle_to(&expected.rotation));
                    squared +=
                        (estimated.translation.vector - expected.translation.vector).norm_squared();
                    pairs += 1.0;
                }
            }
            (rotation.to_degrees(), (squared / pairs).sqrt())
        };
        let (rotation_before, centre_before) = errors(&frames);
        assert_eq!(fuse_estimated_rig(&mut frames, 1.0), 20);
        let (rotation_after, centre_after) = errors(&frames);
        assert!(rotation_before > 35.0, "{rotation_before}");
        // The turned frame is placed from its timestep's rig and its channel.
        assert!(rotation_after < 4.0, "{rotation_after}");
        assert!(
            centre_after < 0.5 * centre_before,
            "{centre_after} vs {centre_before}"
        );
        // Every timestep sees each channel at the same mounting.
        let mounting =
            |t: usize| frames[t * 4].ref_from_cam.inverse() * frames[t * 4 + 3].ref_from_cam;
        for t in 1..5 {
            let d = mounting(0).inverse() * mounting(t);
            assert!(d.translation.vector.norm() < 1e-9 && d.rotation.angle() < 1e-9);
        }
        let p = frames[5].points_cam[0];
        let moved = frames[5].ref_from_cam * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        assert!(
            (moved - point_in_window).norm() < 1e-5,
            "points stay in the window frame"
        );
    }

    #[test]
    fn exact_poses_stay_exact() {
        let (mut frames, truth) = exact_window();
        assert_eq!(fuse_estimated_rig(&mut frames, 1.0), 20);
        assert_poses_near(&frames, &truth, 1e-9, 1e-9);
    }

    #[test]
    fn trigger_skew_is_taken_out_with_the_rigs_velocity() {
        // The rig drives along +z at 10 m/s; the channels fire 0-40 ms
        // after their timestep. Exact per-frame poses stay exact.
        let rig_from_cam = [
            pose(0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            pose(0.5, 0.1, 0.3, 0.0, 1.5, 0.0),
            pose(-0.5, 0.1, 0.3, 0.0, -1.5, 0.0),
        ];
        let mut frames = Vec::new();
        let mut truth = Vec::new();
        for timestep in 0..4 {
            for (camera, mount) in rig_from_cam.iter().enumerate() {
                let t = timestep as f64 * 0.5 + camera as f64 * 0.02;
                let exact = pose(0.0, 0.0, 10.0 * t, 0.0, 0.0, 0.0) * mount;
                let mut f = frame(timestep, camera, exact);
                f.timestamp_ns = 1_700_000_000_000_000_000 + (t * 1e9).round() as u64;
                frames.push(f);
                truth.push(exact);
            }
        }
        assert_eq!(fuse_estimated_rig(&mut frames, 1.0), 12);
        assert_poses_near(&frames, &truth, 1e-6, 1e-9);
    }

    #[test]
    fn an_ego_gain_stretches_the_trajectory_about_the_reference_frame() {
        let (mut frames, truth) = exact_window();
        assert_eq!(fuse_estimated_rig(&mut frames, 2.0), 20);
        // Camera 0 (mounted at the rig origin) of timestep 0 is the reference frame.
        assert!(
            (frames[0].ref_from_cam.translation.vector - truth[0].translation.vector).norm() < 1e-9
        );
        for t in 1..5 {
            let stretched = frames[t * 4].ref_from_cam.translation.vector
                - frames[0].ref_from_cam.translation.vector;
            let exact = truth[t * 4].translation.vector - truth[0].translation.vector;
            assert!((stretched - exact * 2.0).norm() < 1e-9, "{t}");
            // The mounting does not stretch.
            let mount = |poses: &[Isometry3<f64>]| poses[t * 4].inverse() * poses[t * 4 + 3];
            let placed: Vec<Isometry3<f64>> = frames.iter().map(|f| f.ref_from_cam).collect();
            assert!(
                (mount(&placed).translation.vector - mount(&truth).translation.vector).norm()
                    < 1e-9
            );
        }
    }

    #[test]
    fn one_channel_or_one_timestep_is_left_alone() {
        let (frames, _) = noisy_window();
        let mut one_channel: Vec<DecodedFrame> =
            frames.iter().filter(|f| f.camera == 1).cloned().collect();
        assert_eq!(fuse_estimated_rig(&mut one_channel, 1.0), 0);
        let mut one_timestep: Vec<DecodedFrame> =
            frames.iter().filter(|f| f.timestep == 3).cloned().collect();
        let before: Vec<Isometry3<f64>> = one_timestep.iter().map(|f| f.ref_from_cam).collect();
        assert_eq!(fuse_estimated_rig(&mut one_timestep, 1.0), 0);
        for (f, b) in one_timestep.iter().zip(&before) {
            assert_eq!(f.ref_from_cam, *b);
        }
        let mut with_nan = frames.clone();
        with_nan[0].ref_from_cam.translation.vector.x = f64::NAN;
        // The non-finite frame is neither fitted nor placed.
        assert_eq!(fuse_estimated_rig(&mut with_nan, 1.0), 19);
        assert!(with_nan[0].ref_from_cam.translation.vector.x.is_nan());
    }
}
