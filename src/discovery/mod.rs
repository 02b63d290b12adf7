//! Rig discovery (paper §4.3): cluster the rig raymaps the model predicts for
//! unordered frames into physical cameras, without being told how many there
//! are, and estimate each camera's pose in the rig frame.
//!
//! Two levels, so a long log costs memory and time linear in its windows:
//! 1. per window, [`discover_window`] clusters the window's frames
//!    ([`cluster_window`]: the cut, then [`refine_by_size`] when the model's
//!    discovery config asks for it); centres are divided by the window's rig scale so
//!    windows with different depth normalization compare;
//! 2. [`RigDiscovery`] matches each window cluster to the run's clusters
//!    (nearest within the threshold, else a new one) and, at the end, merges
//!    run clusters that ended up within the threshold of each other.
//!
//! The rig frame is the window's first frame's camera (the reference camera
//! when cameras are known, DESIGN.md); the discovered camera 0 is the one at
//! the rig origin.

pub mod cluster;

use std::collections::{BTreeMap, BTreeSet};

use nalgebra::{Isometry3, Translation3};
use serde::Serialize;

pub use cluster::{
    cluster, cluster_distances, cluster_window, cluster_with_scale, distance, distance_matrix,
    refine_by_size, rig_scale, ClusterCamera, Clustering, DiscoveryConfig, DiscoveryConfigError,
    RigObservation, DISCOVERY_FILE,
};

use crate::pipeline::WindowCameras;

/// One window's clustering; `frames[k]` is the index into
/// `WindowCameras::frames` of observation k (frames without a rig raymap are
/// left out).
#[derive(Debug, Clone)]
pub struct WindowDiscovery {
    pub frames: Vec<usize>,
    /// Centres in the window's units (metres when the window is metric).
    pub clustering: Clustering,
    /// The window's metres per predicted unit, when metric.
    pub metres_per_unit: Option<f64>,
}

/// Observation of a decoded frame, centre in model units (mean scene depth 1),
/// so `DiscoveryConfig::min_rig_scale` means the same for metric and unscaled windows.
/// None without a rig raymap.
pub fn observation(
    frame: &crate::pipeline::DecodedFrame,
    metres_per_unit: Option<f64>,
) -> Option<RigObservation> {
    let mut rig_from_cam = frame.rig_from_cam?;
    if let Some(scale) = metres_per_unit.filter(|s| *s > 0.0 && s.is_finite()) {
        rig_from_cam.translation.vector /= scale;
    }
    let focal_per_width = frame
        .raymap_intrinsics
        .as_ref()
        .filter(|k| k.width > 0)
        .map(|k| k.fx / k.width as f64);
    Some(RigObservation::frame(rig_from_cam, focal_per_width))
}

/// Cluster one window's frames by their rig raymaps, then refine the cut by
/// cluster size when `config.size_merge_threshold` asks for it and the
/// window is synchronized ([`same_frames_per_channel`]).
pub fn discover_window(cameras: &WindowCameras, config: &DiscoveryConfig) -> WindowDiscovery {
    let mut frames = Vec::new();
    let mut observations = Vec::new();
    for (index, frame) in cameras.frames.iter().enumerate() {
        if let Some(o) = observation(frame, cameras.metres_per_unit) {
            frames.push(index);
            observations.push(o);
        }
    }
    let channels: Vec<usize> = frames.iter().map(|&f| cameras.frames[f].camera).collect();
    let mut clustering = if same_frames_per_channel(&channels) {
        cluster_window(&observations, config)
    } else {
        cluster(&observations, config)
    };
    // Back to the window's units.
    if let Some(scale) = cameras.metres_per_unit {
        for camera in &mut clustering.cameras {
            camera.rig_from_cam.translation.vector *= scale;
            camera.centre_spread *= scale;
        }
        clustering.rig_scale *= scale;
    }
    WindowDiscovery {
        frames,
        clustering,
        metres_per_unit: cameras.metres_per_unit,
    }
}

/// Whether every channel gives the window as many frames: the assumption of
/// the size refinement ([`refine_by_size`]). A channel at another rate, or a
/// frame lost, turns the refinement off for that window; which frame came
/// from which channel is never given to the clustering.
pub fn same_frames_per_channel(channels: &[usize]) -> bool {
    let mut counts: std::collections::BTreeMap<usize, usize> = Default::default();
    for &c in channels {
        *counts.entry(c).or_default() += 1;
    }
    let mut sizes = counts.values();
    let first = sizes.next();
    sizes.all(|s| Some(s) == first)
}

/// A discovered camera of the run.
#[derive(Debug, Clone, Serialize)]
pub struct DiscoveredCamera {
    pub id: usize,
    pub frames: usize,
    /// rig_from_cam (rig = the camera at the origin, id 0): translation in
    /// `DiscoveredRig::units`, rotation quaternion x, y, z, w.
    pub translation: [f64; 3],
    pub rotation_xyzw: [f64; 4],
    /// Focal length over image width.
    pub focal_per_width: Option<f64>,
    /// Median angle (deg) of the member window clusters from the mean rotation.
    pub rotation_spread_deg: f64,
    /// The log camera (channel) most of its frames came from, and the share of
    /// its frames that came from it: an audit only, clustering never sees channels.
    pub log_camera: Option<String>,
    pub log_camera_share_percent: Option<f64>,
}

impl DiscoveredCamera {
    pub fn rig_from_cam(&self) -> Isometry3<f64> {
        let [x, y, z, w] = self.rotation_xyzw;
        let [tx, ty, tz] = self.translation;
        Isometry3::from_parts(
            Translation3::new(tx, ty, tz),
            nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z)),
        )
    }
}

/// Which discovered camera a frame was assigned to.
#[derive(Debug, Clone, Serialize)]
pub struct FrameAssignment {
    pub timestamp_ns: u64,
    /// The channel the frame came from (for audit; not used by the clustering).
    pub log_camera: String,
    /// None when the frame had no usable rig raymap.
    pub camera: Option<usize>,
}

/// The rig discovered over a run.
#[derive(Debug, Clone, Serialize)]
pub struct DiscoveredRig {
    pub cameras: Vec<DiscoveredCamera>,
    pub metric: bool,
    /// "metres", or "rig units" (the mean distance of the other cameras from
    /// camera 0 is 1).
    pub units: String,
    pub windows: usize,
    /// Percent of frames whose discovered camera is matched (one-to-one, the
    /// best matching) to their channel: rig ID accuracy against the log's channels.
    pub channel_agreement_percent: Option<f64>,
    /// Clusters left out because no frame was assigned to them (every frame
    /// they held was first seen, and assigned, in another cluster).
    pub dropped_cameras: usize,
    /// Clusters found in fewer than `clustering.min_window_share` of the
    /// windows, whose frames went to the nearest camera found in more.
    pub absorbed_cameras: usize,
    pub frames: Vec<FrameAssignment>,
    /// The clustering that found these cameras (so an audit can rerun it).
    pub clustering: DiscoveryConfig,
}

/// A run cluster: its member window clusters, normalized by their window's rig scale.
#[derive(Debug, Clone, Default)]
struct RunCluster {
    /// (normalized prototype, metres per normalized unit when metric).
    members: Vec<(RigObservation, Option<f64>)>,
    /// Running prototype for matching.
    prototype: Option<RigObservation>,
    /// Frames per log camera.
    channels: BTreeMap<usize, usize>,
    /// Ordinals of the windows that had a member here.
    windows: BTreeSet<usize>,
}

impl RunCluster {
    fn add(&mut self, member: RigObservation, metres: Option<f64>, channels: &[usize]) {
        for &c in channels {
            *self.channels.entry(c).or_default() += 1;
        }
        self.members.push((member, metres));
        let refs: Vec<&RigObservation> = self.members.iter().map(|(o, _)| o).collect();
        let summary = cluster::summarize(&refs);
        self.prototype = Some(RigObservation {
            rig_from_cam: summary.rig_from_cam,
            focal_per_width: summary.focal_per_width,
            weight: summary.frames,
        });
    }
}

/// Window-by-window rig discovery over a run.
pub struct RigDiscovery {
    config: DiscoveryConfig,
    clusters: Vec<RunCluster>,
    /// (timestep, camera) → (timestamp, run cluster); the first window that saw a frame decides.
    frames: BTreeMap<(usize, usize), (u64, Option<usize>)>,
    windows: usize,
    all_metric: bool,
}

/// Member prototypes kept per run cluster for its summary; older ones are
/// thinned so a long log keeps bounded memory per cluster.
const MAX_MEMBERS: usize = 512;

impl RigDiscovery {
    pub fn new(config: DiscoveryConfig) -> Self {
        RigDiscovery {
            config,
            clusters: Vec::new(),
            frames: BTreeMap::new(),
            windows: 0,
            all_metric: true,
        }
    }

    /// Add one window; returns its own clustering (for per-window scoring).
    pub fn add(&mut self, cameras: &WindowCameras) -> WindowDiscovery {
        let window = discover_window(cameras, &self.config);
        self.windows += 1;
        self.all_metric &= cameras.metric;
        let scale = window.clustering.rig_scale;
        let mut run_of_label = Vec::with_capacity(window.clustering.cameras.len());
        for (label, camera) in window.clustering.cameras.iter().enumerate() {
            let mut normalized = camera.rig_from_cam;
            normalized.translation.vector /= scale;
            let member = RigObservation {
                rig_from_cam: normalized,
                focal_per_width: camera.focal_per_width,
                weight: camera.frames,
            };
            let nearest = self
                .clusters
                .iter()
                .enumerate()
                .filter_map(|(k, c)| {
                    let p = c.prototype.as_ref()?;
                    Some((k, distance(&member, p, 1.0, &self.config)))
                })
                .min_by(|a, b| a.1.total_cmp(&b.1));
            let target = match nearest {
                Some((k, d)) if d < self.config.threshold => k,
                _ => {
                    self.clusters.push(RunCluster::default());
                    self.clusters.len() - 1
                }
            };
            let channels: Vec<usize> = window
                .frames
                .iter()
                .zip(&window.clustering.labels)
                .filter(|(_, l)| **l == label)
                .map(|(&f, _)| cameras.frames[f].camera)
                .collect();
            let cluster = &mut self.clusters[target];
            if cluster.members.len() >= MAX_MEMBERS {
                // Keep every other member: the summary stays representative of the whole run.
                let mut keep = false;
                cluster.members.retain(|_| {
                    keep = !keep;
                    keep
                });
            }
            cluster.add(member, Some(scale).filter(|_| cameras.metric), &channels);
            cluster.windows.insert(self.windows);
            run_of_label.push(target);
        }
        let mut labelled = vec![None; cameras.frames.len()];
        for (&f, &label) in window.frames.iter().zip(&window.clustering.labels) {
            labelled[f] = run_of_label.get(label).copied();
        }
        for (frame, run) in cameras.frames.iter().zip(labelled) {
            self.frames
                .entry((frame.timestep, frame.camera))
                .or_insert((frame.timestamp_ns, run));
        }
        window
    }

    /// The discovered rig; `camera_names` are the log's channel names (audit only).
    pub fn finish(self, camera_names: &[String]) -> DiscoveredRig {
        let metric = self.all_metric && self.windows > 0;
        // Merge run clusters that drifted within the threshold of each other.
        let live: Vec<usize> = (0..self.clusters.len())
            .filter(|&k| self.clusters[k].prototype.is_some())
            .collect();
        let prototypes: Vec<RigObservation> = live
            .iter()
            .filter_map(|&k| self.clusters[k].prototype.clone())
            .collect();
        let merged = cluster_with_scale(&prototypes, 1.0, &self.config);
        let mut merged_of_run: BTreeMap<usize, usize> = BTreeMap::new();
        for (&k, &label) in live.iter().zip(&merged.labels) {
            merged_of_run.insert(k, label);
        }
        // A physical camera is in nearly every window; one found in fewer than
        // `min_window_share` of them is a split of another (frames the model placed
        // off their camera), so its frames go to the nearest camera found in more.
        // Camera 0 (the rig origin, the reference) always stays.
        let count = merged.cameras.len();
        let mut seen: Vec<BTreeSet<usize>> = vec![BTreeSet::new(); count];
        for (&k, &m) in &merged_of_run {
            if let Some(windows) = seen.get_mut(m) {
                windows.extend(self.clusters[k].windows.iter().copied());
            }
        }
        let needed = self.config.min_window_share * self.windows as f64;
        let supported: Vec<bool> = (0..count)
            .map(|m| m == 0 || seen[m].len() as f64 >= needed)
            .collect();
        let as_observation = |m: usize| {
            RigObservation::frame(
                merged.cameras[m].rig_from_cam,
                merged.cameras[m].focal_per_width,
            )
        };
        let home: Vec<usize> = (0..count)
            .map(|m| {
                if supported[m] {
                    return m;
                }
                (0..count)
                    .filter(|&s| supported[s])
                    .min_by(|&a, &b| {
                        let d = |s: usize| {
                            distance(&as_observation(m), &as_observation(s), 1.0, &self.config)
                        };
                        d(a).total_cmp(&d(b))
                    })
                    .unwrap_or(m)
            })
            .collect();
        let absorbed_cameras = (0..count).filter(|&m| home[m] != m).count();
        // A camera can also end up with no frame: each of its frames was first seen, and
        // assigned, in an earlier window where it fell into another cluster. Such a camera
        // has nothing to show, so it is left out and the others keep their order.
        let mut assigned = vec![0usize; count];
        for &(_, run) in self.frames.values() {
            if let Some(&m) = run.and_then(|r| merged_of_run.get(&r)) {
                assigned[home[m]] += 1;
            }
        }
        let kept: Vec<usize> = (0..count)
            .filter(|&m| home[m] == m && (m == 0 || assigned[m] > 0))
            .collect();
        let dropped_cameras = count - absorbed_cameras - kept.len();
        let final_of_run: BTreeMap<usize, usize> = merged_of_run
            .iter()
            .filter_map(|(&k, &m)| kept.binary_search(&home[m]).ok().map(|id| (k, id)))
            .collect();
        let mut cameras = Vec::with_capacity(kept.len());
        for (id, &m) in kept.iter().enumerate() {
            let runs: Vec<&RunCluster> = live
                .iter()
                .filter(|k| merged_of_run.get(k) == Some(&m))
                .map(|&k| &self.clusters[k])
                .collect();
            let members: Vec<&(RigObservation, Option<f64>)> =
                runs.iter().flat_map(|c| c.members.iter()).collect();
            // Metric: each member back in metres; else the normalized members.
            let in_units: Vec<RigObservation> = members
                .iter()
                .map(|(o, metres)| {
                    let mut o = o.clone();
                    if metric {
                        o.rig_from_cam.translation.vector *= metres.unwrap_or(1.0);
                    }
                    o
                })
                .collect();
            let summary = cluster::summarize(&in_units.iter().collect::<Vec<_>>());
            // Frames come from its own runs and from those of the cameras it absorbed.
            let mut channels: BTreeMap<usize, usize> = BTreeMap::new();
            for run in live
                .iter()
                .filter(|k| merged_of_run.get(k).map(|&o| home[o]) == Some(m))
                .map(|&k| &self.clusters[k])
            {
                for (&c, &n) in &run.channels {
                    *channels.entry(c).or_default() += n;
                }
            }
            let total: usize = channels.values().sum();
            let top = channels.iter().max_by_key(|(_, n)| **n);
            let t = summary.rig_from_cam.translation.vector;
            let q = summary.rig_from_cam.rotation;
            cameras.push(DiscoveredCamera {
                id,
                frames: 0,
                translation: [t.x, t.y, t.z],
                rotation_xyzw: [q.i, q.j, q.k, q.w],
                focal_per_width: summary.focal_per_width,
                rotation_spread_deg: summary.rotation_spread_deg,
                log_camera: top.and_then(|(c, _)| camera_names.get(*c).cloned()),
                log_camera_share_percent: top
                    .filter(|_| total > 0)
                    .map(|(_, n)| 100.0 * *n as f64 / total as f64),
            });
        }
        if !metric {
            // DESIGN.md's rig normalization: the other cameras' mean distance from camera 0 is 1.
            let distances: Vec<f64> = cameras
                .iter()
                .skip(1)
                .map(|c| c.rig_from_cam().translation.vector.norm())
                .collect();
            let mean = distances.iter().sum::<f64>() / distances.len().max(1) as f64;
            if mean > 1e-12 && mean.is_finite() {
                for c in &mut cameras {
                    c.translation.iter_mut().for_each(|v| *v /= mean);
                }
            }
        }
        let mut frames = Vec::with_capacity(self.frames.len());
        let mut predicted = Vec::new();
        let mut truth = Vec::new();
        for (&(_, camera), &(timestamp_ns, run)) in &self.frames {
            let id = run.and_then(|r| final_of_run.get(&r).copied());
            if let Some(id) = id {
                if let Some(c) = cameras.get_mut(id) {
                    c.frames += 1;
                }
                predicted.push(id);
                truth.push(camera);
            }
            frames.push(FrameAssignment {
                timestamp_ns,
                log_camera: camera_names.get(camera).cloned().unwrap_or_default(),
                camera: id,
            });
        }
        frames.sort_by(|a, b| {
            a.timestamp_ns
                .cmp(&b.timestamp_ns)
                .then(a.log_camera.cmp(&b.log_camera))
        });
        let channel_agreement_percent = (!predicted.is_empty())
            .then(|| crate::eval::metrics::rig_id_accuracy(&predicted, &truth).ok())
            .flatten()
            .map(|accuracy| accuracy * predicted.len() as f64 / frames.len().max(1) as f64);
        DiscoveredRig {
            cameras,
            metric,
            units: if metric {
                "metres".into()
            } else {
                "rig units (the mean distance of the other cameras from camera 0 is 1)".into()
            },
            windows: self.windows,
            channel_agreement_percent,
            dropped_cameras,
            absorbed_cameras,
            frames,
            clustering: self.config,
        }
    }
}

#[cfg(test)]
mod tests;
