//! Stitch: chain overlapping windows into one trajectory for the whole log.
//!
//! Each window's camera poses are expressed in its own reference frame (the
//! first frame's camera) and, without a metric rig, in its own scale. Window k
//! is mapped into the world of window 0 by the similarity that best agrees on
//! the frames it shares with earlier windows: rotation by the chordal mean of
//! the per-frame rotation offsets, scale from the spread of the shared camera
//! centres (or 1 when both are metric and the spread is too small to measure),
//! translation from the centroids. Frames keep the pose of the first window
//! that placed them. A window that shares no frame (the first after a gap in
//! the log, which no window spans) is carried on from the last placed frame
//! of one of its cameras at that camera's last velocity.

use std::collections::{BTreeMap, VecDeque};

use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};
use serde::Serialize;

use crate::geometry::{chordal_mean, Sim3};

/// One frame's pose within a window.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowFramePose {
    pub camera: usize,
    pub timestep: usize,
    pub timestamp_ns: u64,
    /// Pose in the window's reference frame.
    pub ref_from_cam: Isometry3<f64>,
}

/// The poses of one window.
#[derive(Debug, Clone)]
pub struct WindowPoses {
    pub index: usize,
    pub frames: Vec<WindowFramePose>,
    /// Whether the poses are in metres (scale restored from a metric rig).
    pub metric: bool,
}

/// A frame placed in the world.
#[derive(Debug, Clone, PartialEq)]
pub struct PlacedFrame {
    pub camera: usize,
    pub timestep: usize,
    pub timestamp_ns: u64,
    pub world_from_cam: Isometry3<f64>,
    /// The window that placed it and the similarity world_from_window used.
    pub window: usize,
    pub world_from_window: Sim3,
}

/// What happened to one window.
#[derive(Debug, Clone, Serialize)]
pub struct WindowAlignment {
    pub window: usize,
    pub shared_frames: usize,
    pub new_frames: usize,
    pub scale: f64,
    /// Mean distance between the shared frames' centres after alignment (world units).
    pub residual: f64,
    /// Why the window could not be aligned properly, if it could not.
    pub problem: Option<String>,
}

#[derive(Debug, Default)]
pub struct Stitcher {
    /// Placed frames that later windows may still share, by (timestep, camera).
    recent: BTreeMap<(usize, usize), Isometry3<f64>>,
    windows: usize,
    /// Scale of the previous window's similarity, used when a window cannot measure its own.
    last_scale: f64,
    world_metric: Option<bool>,
    /// Per camera, its latest placed frames (time, pose), oldest first: the
    /// velocity that carries the trajectory across a gap.
    tracks: BTreeMap<usize, VecDeque<(u64, Isometry3<f64>)>>,
}

/// How far back (s) [`Stitcher`] keeps each camera's placed frames for the
/// velocity across a gap: a chord over several steps, so that one step's
/// length error moves it little.
const TRACK_S: f64 = 2.0;

impl Stitcher {
    pub fn new() -> Stitcher {
        Stitcher {
            last_scale: 1.0,
            ..Stitcher::default()
        }
    }

    /// Align a window to the frames placed so far and place its new frames. Frames of earlier
    /// timesteps than `keep_from_timestep` are forgotten afterwards (they can no longer overlap).
    pub fn add(
        &mut self,
        window: &WindowPoses,
        keep_from_timestep: usize,
    ) -> (Vec<PlacedFrame>, WindowAlignment) {
        let first = self.windows == 0;
        self.windows += 1;
        let world_metric = *self.world_metric.get_or_insert(window.metric);
        let shared: Vec<(&WindowFramePose, Isometry3<f64>)> = window
            .frames
            .iter()
            .filter_map(|f| self.recent.get(&(f.timestep, f.camera)).map(|w| (f, *w)))
            .collect();
        let (world_from_window, problem) = if first {
            (Sim3::identity(), None)
        } else if shared.is_empty() {
            self.carry_across_gap(window)
        } else {
            self.align(&shared, window.metric && world_metric)
        };
        let residual = if shared.is_empty() {
            f64::NAN
        } else {
            shared
                .iter()
                .map(|(f, world_from_cam)| {
                    let mapped =
                        world_from_window.apply(&Point3::from(f.ref_from_cam.translation.vector));
                    (mapped.coords - world_from_cam.translation.vector).norm()
                })
                .sum::<f64>()
                / shared.len() as f64
        };
        let mut placed = Vec::new();
        for frame in &window.frames {
            let key = (frame.timestep, frame.camera);
            if self.recent.contains_key(&key) {
                continue;
            }
            let world_from_cam = world_from_window.transform_pose(&frame.ref_from_cam);
            self.recent.insert(key, world_from_cam);
            let track = self.tracks.entry(frame.camera).or_default();
            track.push_back((frame.timestamp_ns, world_from_cam));
            while track.len() > 2
                && track.front().is_some_and(|(first_ns, _)| {
                    frame.timestamp_ns.saturating_sub(*first_ns) as f64 * 1e-9 > TRACK_S
                })
            {
                track.pop_front();
            }
            placed.push(PlacedFrame {
                camera: frame.camera,
                timestep: frame.timestep,
                timestamp_ns: frame.timestamp_ns,
                world_from_cam,
                window: window.index,
                world_from_window,
            });
        }
        self.recent
            .retain(|(timestep, _), _| *timestep >= keep_from_timestep);
        self.last_scale = world_from_window.scale;
        let alignment = WindowAlignment {
            window: window.index,
            shared_frames: shared.len(),
            new_frames: placed.len(),
            scale: world_from_window.scale,
            residual,
            problem,
        };
        (placed, alignment)
    }

    /// A window that shares no frame with earlier ones (after a gap in the
    /// log): its earliest frame of a camera with a track is put where that
    /// camera's last placed frame moves at its last velocity in the time
    /// between, with its last orientation. Without any track, at the world
    /// origin.
    fn carry_across_gap(&self, window: &WindowPoses) -> (Sim3, Option<String>) {
        let carried = window
            .frames
            .iter()
            .filter_map(|frame| {
                let track = self.tracks.get(&frame.camera)?;
                let (first_ns, first) = track.front()?;
                let (last_ns, last) = track.back()?;
                let span_s = last_ns.checked_sub(*first_ns)? as f64 * 1e-9;
                let ahead_s = (frame.timestamp_ns as f64 - *last_ns as f64) * 1e-9;
                (span_s > 0.0 && ahead_s > 0.0).then(|| {
                    let velocity = (last.translation.vector - first.translation.vector) / span_s;
                    (frame, last, velocity, ahead_s)
                })
            })
            .min_by_key(|(frame, ..)| frame.timestamp_ns);
        let Some((frame, last, velocity, ahead_s)) = carried else {
            return (
                Sim3 {
                    scale: self.last_scale,
                    ..Sim3::identity()
                },
                Some("no frame shared with earlier windows, and no earlier motion to carry across: placed at the world origin".into()),
            );
        };
        let world_centre = last.translation.vector + velocity * ahead_s;
        let rotation = last.rotation * frame.ref_from_cam.rotation.inverse();
        let scale = self.last_scale;
        let translation = world_centre - scale * (rotation * frame.ref_from_cam.translation.vector);
        (
            Sim3 {
                scale,
                rotation,
                translation,
            },
            Some(format!(
                "no frame shared with earlier windows (a gap in the log): carried across it from camera {}'s last pose, {ahead_s:.2} s before, at its last velocity, {:.2} {}/s",
                frame.camera,
                velocity.norm(),
                if self.world_metric == Some(true) { "m" } else { "units" }
            )),
        )
    }

    fn align(
        &self,
        shared: &[(&WindowFramePose, Isometry3<f64>)],
        both_metric: bool,
    ) -> (Sim3, Option<String>) {
        // world_from_window rotation from each shared frame: R_world_cam * R_window_cam^-1.
        let offsets: Vec<UnitQuaternion<f64>> = shared
            .iter()
            .map(|(f, w)| w.rotation * f.ref_from_cam.rotation.inverse())
            .collect();
        let mut problem = None;
        let rotation = match chordal_mean(&offsets, None) {
            Ok(r) => r,
            Err(e) => {
                problem = Some(format!(
                    "rotation offsets of the shared frames do not agree ({e})"
                ));
                offsets[0]
            }
        };
        let window_centres: Vec<Vector3<f64>> = shared
            .iter()
            .map(|(f, _)| f.ref_from_cam.translation.vector)
            .collect();
        let world_centres: Vec<Vector3<f64>> =
            shared.iter().map(|(_, w)| w.translation.vector).collect();
        let mean = |v: &[Vector3<f64>]| v.iter().sum::<Vector3<f64>>() / v.len() as f64;
        let (window_mean, world_mean) = (mean(&window_centres), mean(&world_centres));
        let spread =
            |v: &[Vector3<f64>], m: &Vector3<f64>| v.iter().map(|c| (c - m).norm()).sum::<f64>();
        let (window_spread, world_spread) = (
            spread(&window_centres, &window_mean),
            spread(&world_centres, &world_mean),
        );
        let scale = if both_metric {
            1.0
        } else if window_spread > 1e-9 && world_spread > 1e-9 {
            world_spread / window_spread
        } else {
            problem.get_or_insert_with(|| {
                "shared frames have coincident centres, so the window's scale cannot be measured: kept the previous window's".to_string()
            });
            self.last_scale
        };
        let translation = world_mean - scale * (rotation * window_mean);
        (
            Sim3 {
                scale,
                rotation,
                translation,
            },
            problem,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Translation3;

    fn pose(x: f64, y: f64, yaw: f64) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(x, y, 0.3 * yaw),
            UnitQuaternion::from_euler_angles(0.1 * yaw, 0.0, yaw),
        )
    }

    /// A ground-truth world: 2 cameras, 10 timesteps, each windows expressed in its own frame
    /// and scale.
    fn world_from_cam(timestep: usize, camera: usize) -> Isometry3<f64> {
        let t = timestep as f64;
        pose(2.0 * t, 0.1 * t * t, 0.05 * t) * pose(0.0, camera as f64 * 0.5, camera as f64 * 0.8)
    }

    fn window(
        index: usize,
        timesteps: std::ops::Range<usize>,
        scale: f64,
        metric: bool,
    ) -> WindowPoses {
        let first = timesteps.start;
        let world_from_ref = world_from_cam(first, 0);
        let frames = timesteps
            .flat_map(|t| (0..2).map(move |c| (t, c)))
            .map(|(timestep, camera)| {
                let mut ref_from_cam = world_from_ref.inverse() * world_from_cam(timestep, camera);
                ref_from_cam.translation.vector *= scale;
                WindowFramePose {
                    camera,
                    timestep,
                    timestamp_ns: timestep as u64,
                    ref_from_cam,
                }
            })
            .collect();
        WindowPoses {
            index,
            frames,
            metric,
        }
    }

    #[test]
    fn chained_windows_recover_the_trajectory_up_to_the_first_frame() {
        let mut stitcher = Stitcher::new();
        let mut placed = Vec::new();
        let windows = [
            window(0, 0..4, 0.3, false),
            window(1, 3..7, 2.0, false),
            window(2, 6..10, 0.7, false),
        ];
        for w in &windows {
            let keep = w.frames.iter().map(|f| f.timestep).max().unwrap_or(0);
            let (new, alignment) = stitcher.add(w, keep);
            assert!(alignment.problem.is_none(), "{alignment:?}");
            placed.extend(new);
        }
        assert_eq!(placed.len(), 20, "every frame placed once");
        let world_from_ref = world_from_cam(0, 0);
        for frame in &placed {
            let expected = world_from_ref.inverse() * world_from_cam(frame.timestep, frame.camera);
            // World of window 0 has its scale (0.3).
            let expected_centre = expected.translation.vector * 0.3;
            assert!((frame.world_from_cam.translation.vector - expected_centre).norm() < 1e-9);
            assert!(frame.world_from_cam.rotation.angle_to(&expected.rotation) < 1e-9);
        }
    }

    #[test]
    fn metric_windows_keep_unit_scale_and_gaps_are_reported() {
        let mut stitcher = Stitcher::new();
        let (_, a) = stitcher.add(&window(0, 0..3, 1.0, true), 2);
        assert!(a.problem.is_none());
        let (_, b) = stitcher.add(&window(1, 2..5, 1.0, true), 4);
        assert_eq!(b.shared_frames, 2);
        assert!((b.scale - 1.0).abs() < 1e-12 && b.residual < 1e-9);
        let (placed, c) = stitcher.add(&window(2, 7..9, 1.0, true), 8);
        assert_eq!(placed.len(), 4);
        assert!(
            c.problem
                .as_deref()
                .unwrap_or("")
                .contains("no frame shared"),
            "{c:?}"
        );
    }

    #[test]
    fn a_window_after_a_gap_is_carried_on_at_the_last_velocity() {
        // Straight at 2 units per timestep, one window placed, then one after a
        // gap of three timesteps in its own frame.
        let straight = |timestep: usize, camera: usize| {
            Isometry3::from_parts(
                Translation3::new(2.0 * timestep as f64, 0.5 * camera as f64, 0.0),
                UnitQuaternion::from_euler_angles(0.0, 0.0, 0.8 * camera as f64),
            )
        };
        let window = |index: usize, timesteps: std::ops::Range<usize>| {
            let world_from_ref = straight(timesteps.start, 0);
            WindowPoses {
                index,
                frames: timesteps
                    .flat_map(|t| (0..2).map(move |c| (t, c)))
                    .map(|(timestep, camera)| WindowFramePose {
                        camera,
                        timestep,
                        timestamp_ns: timestep as u64 * 1_000_000_000,
                        ref_from_cam: world_from_ref.inverse() * straight(timestep, camera),
                    })
                    .collect(),
                metric: true,
            }
        };
        let mut stitcher = Stitcher::new();
        stitcher.add(&window(0, 0..4), 3);
        let (placed, after) = stitcher.add(&window(1, 7..10), 9);
        let problem = after.problem.unwrap_or_default();
        assert!(problem.contains("carried across"), "{problem}");
        assert_eq!(after.shared_frames, 0);
        for frame in &placed {
            let expected = straight(frame.timestep, frame.camera);
            let error =
                (frame.world_from_cam.translation.vector - expected.translation.vector).norm();
            assert!(
                error < 1e-9,
                "timestep {} camera {}: {error}",
                frame.timestep,
                frame.camera
            );
            assert!(frame.world_from_cam.rotation.angle_to(&expected.rotation) < 1e-9);
        }
        // With nothing placed before, nothing to carry: at the origin, and said so.
        let mut fresh = Stitcher::new();
        fresh.windows = 1;
        let (_, lone) = fresh.add(&window(0, 7..10), 9);
        assert!(lone.problem.unwrap_or_default().contains("origin"));
    }

    #[test]
    fn single_shared_frame_without_metric_scale_keeps_previous_scale_and_says_so() {
        let mut stitcher = Stitcher::new();
        let mono = |w: WindowPoses| WindowPoses {
            frames: w.frames.into_iter().filter(|f| f.camera == 0).collect(),
            ..w
        };
        stitcher.add(&mono(window(0, 0..3, 1.0, false)), 2);
        let (_, b) = stitcher.add(&mono(window(1, 2..5, 1.0, false)), 4);
        assert_eq!(b.shared_frames, 1);
        assert!(
            b.problem
                .as_deref()
                .unwrap_or("")
                .contains("scale cannot be measured"),
            "{b:?}"
        );
    }
}
