//! Agglomerative clustering of rig-frame camera observations into physical
//! cameras, without knowing how many there are.
//!
//! Distance between two observations (each: `rig_from_cam` and a focal length
//! in image widths) combines three terms, each divided by its tolerance:
//!
//! ```text
//! d = sqrt( (angle(R_a, R_b) / rotation_tol)²
//!         + (|c_a - c_b| / (centre_tol · rig_scale))²
//!         + (ln(f_a / f_b) / ln(1 + focal_tol))² )
//! ```
//!
//! so d = 1 means "one tolerance apart". Clusters merge by weighted average
//! linkage (UPGMA) while the closest pair is below `threshold`; a rig whose
//! frames all agree (a monocular or unordered input, whose rig raymaps are
//! all the identity) stays one cluster.
//!
//! A window of a synchronized rig holds the same number of frames of every
//! camera. With `size_merge_threshold` set, [`refine_by_size`] uses that after
//! the cut: the model splits off a frame or two of a camera more often than it
//! mixes two cameras, and such a split is a cluster too small to be a camera.

use std::path::Path;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::geometry::chordal_mean;

/// One frame's camera as the rig raymap gives it.
#[derive(Debug, Clone, PartialEq)]
pub struct RigObservation {
    /// Pose in the rig frame (the reference camera), in any consistent unit.
    pub rig_from_cam: Isometry3<f64>,
    /// Focal length over image width (resolution-free); None when unknown.
    pub focal_per_width: Option<f64>,
    /// How many frames this observation stands for (1 for a frame; more for a
    /// prototype of an earlier clustering).
    pub weight: f64,
}

impl RigObservation {
    pub fn frame(rig_from_cam: Isometry3<f64>, focal_per_width: Option<f64>) -> Self {
        RigObservation {
            rig_from_cam,
            focal_per_width,
            weight: 1.0,
        }
    }
}

/// Tolerances of the distance and the merge threshold. A model directory may
/// carry its own in `discovery.json` ([`DiscoveryConfig::for_model_dir`]):
/// how far one camera's frames spread in the rig raymaps depends on the model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DiscoveryConfig {
    /// Rotation difference (degrees) that counts as one unit of distance.
    pub rotation_tolerance_deg: f64,
    /// Centre distance, as a fraction of the rig scale, that counts as one unit.
    pub centre_tolerance: f64,
    /// Relative focal length difference that counts as one unit (0.2 = 20%).
    pub focal_tolerance: f64,
    /// Clusters closer than this (in tolerance units) merge.
    pub threshold: f64,
    /// Smallest rig scale, in the observations' unit: keeps the centre term
    /// from blowing noise up when every camera sits at the reference (mono).
    pub min_rig_scale: f64,
    /// Run level: a camera found in fewer than this share of the windows is
    /// taken for a split of another (a physical camera is in nearly every
    /// window) and its frames go to the nearest camera found in more. 0 keeps
    /// every camera.
    pub min_window_share: f64,
    /// Per window, for a synchronized rig: after the cut, clusters whose
    /// sizes add up to at most the window's camera size (the cluster size
    /// that holds the most frames) merge while their average linkage is below
    /// this (tolerance units), and frames then move out of clusters larger
    /// than that size into smaller ones ([`refine_by_size`]). 0 (the default)
    /// switches it off; a window whose channels do not give it as many frames
    /// each keeps the cut alone (`discover_window`).
    pub size_merge_threshold: f64,
}

impl Default for DiscoveryConfig {
    fn default() -> Self {
        // Rig cameras differ by tens of degrees (surround rigs) or by a baseline
        // comparable to the rig scale (stereo); frames of one camera by the model's
        // noise, a few degrees and a few percent.
        DiscoveryConfig {
            rotation_tolerance_deg: 10.0,
            centre_tolerance: 0.5,
            focal_tolerance: 0.2,
            threshold: 1.0,
            // In model units (mean scene depth = 1): 5% of the depth, 0.5 m in a
            // street 10 m deep; a stereo pair of 0.5 m still separates (distance 2).
            min_rig_scale: 0.05,
            min_window_share: 0.25,
            size_merge_threshold: 0.0,
        }
    }
}

/// File in a model directory with that model's [`DiscoveryConfig`]; fields
/// left out keep their defaults.
pub const DISCOVERY_FILE: &str = "discovery.json";

/// A discovery config file (a model directory's `discovery.json`, or
/// `--discovery FILE`) that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum DiscoveryConfigError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: {reason}")]
    Invalid { path: String, reason: String },
}

impl DiscoveryConfig {
    /// The config of the model in `dir`: its `discovery.json`, or the defaults
    /// when it has none.
    pub fn for_model_dir(dir: &Path) -> Result<Self, DiscoveryConfigError> {
        let path = dir.join(DISCOVERY_FILE);
        if !path.exists() {
            return Ok(Self::default());
        }
        Self::from_file(&path)
    }

    /// A config file (JSON; fields left out keep their defaults), validated.
    pub fn from_file(path: &Path) -> Result<Self, DiscoveryConfigError> {
        let shown = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| DiscoveryConfigError::Io {
            path: shown.clone(),
            source,
        })?;
        let config: DiscoveryConfig =
            serde_json::from_str(&text).map_err(|e| DiscoveryConfigError::Invalid {
                path: shown.clone(),
                reason: e.to_string(),
            })?;
        config
            .validate()
            .map_err(|reason| DiscoveryConfigError::Invalid {
                path: shown,
                reason,
            })?;
        Ok(config)
    }

    /// Every tolerance and the threshold must be positive and finite (a zero
    /// tolerance would divide by zero, a zero threshold split every frame).
    pub fn validate(&self) -> Result<(), String> {
        let fields = [
            ("rotation_tolerance_deg", self.rotation_tolerance_deg),
            ("centre_tolerance", self.centre_tolerance),
            ("focal_tolerance", self.focal_tolerance),
            ("threshold", self.threshold),
            ("min_rig_scale", self.min_rig_scale),
        ];
        if let Some((name, value)) = fields.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
            return Err(format!("{name} must be a positive number, not {value}"));
        }
        if !(self.size_merge_threshold.is_finite() && self.size_merge_threshold >= 0.0) {
            return Err(format!(
                "size_merge_threshold must be 0 (off) or a positive number, not {}",
                self.size_merge_threshold
            ));
        }
        if !(0.0..=1.0).contains(&self.min_window_share) {
            return Err(format!(
                "min_window_share must be in [0, 1], not {}",
                self.min_window_share
            ));
        }
        Ok(())
    }
}

/// A cluster's representative camera, in the observations' unit.
#[derive(Debug, Clone, PartialEq)]
pub struct ClusterCamera {
    /// Chordal mean rotation and per-axis median centre of the members.
    pub rig_from_cam: Isometry3<f64>,
    pub focal_per_width: Option<f64>,
    /// Total weight (frames) of the members.
    pub frames: f64,
    /// Weighted median angle (deg) of the members from the mean rotation.
    pub rotation_spread_deg: f64,
    /// Weighted median distance of the members from the median centre.
    pub centre_spread: f64,
}

/// Labels per observation and the cameras they point to. Labels are canonical:
/// 0 is the camera nearest the rig origin (the reference), the rest ordered by
/// the azimuth of their optical axis in the rig frame (left to right), so the
/// result does not depend on the input order.
#[derive(Debug, Clone, PartialEq)]
pub struct Clustering {
    pub labels: Vec<usize>,
    pub cameras: Vec<ClusterCamera>,
    /// The rig scale used for the centre term.
    pub rig_scale: f64,
}

/// Rig scale of a set of observations: their weighted mean distance from the
/// rig origin, at least `min_rig_scale`.
pub fn rig_scale(observations: &[RigObservation], min_rig_scale: f64) -> f64 {
    let (mut sum, mut weight) = (0.0, 0.0);
    for o in observations {
        let norm = o.rig_from_cam.translation.vector.norm();
        if norm.is_finite() && o.weight > 0.0 {
            sum += o.weight * norm;
            weight += o.weight;
        }
    }
    let mean = if weight > 0.0 { sum / weight } else { 0.0 };
    mean.max(min_rig_scale)
}

/// Distance between two observations in tolerance units (see the module docs).
pub fn distance(
    a: &RigObservation,
    b: &RigObservation,
    rig_scale: f64,
    config: &DiscoveryConfig,
) -> f64 {
    let angle = a
        .rig_from_cam
        .rotation
        .angle_to(&b.rig_from_cam.rotation)
        .to_degrees();
    let centre =
        (a.rig_from_cam.translation.vector - b.rig_from_cam.translation.vector).norm() / rig_scale;
    let focal = match (a.focal_per_width, b.focal_per_width) {
        (Some(fa), Some(fb)) if fa > 0.0 && fb > 0.0 => (fa / fb).ln().abs(),
        // Unknown focal length: no evidence either way.
        _ => 0.0,
    };
    let terms = [
        angle / config.rotation_tolerance_deg,
        centre / config.centre_tolerance,
        focal / (1.0 + config.focal_tolerance).ln(),
    ];
    let d = terms.iter().map(|t| t * t).sum::<f64>().sqrt();
    // Non-finite observations are infinitely far from everything (their own cluster).
    if d.is_finite() {
        d
    } else {
        f64::INFINITY
    }
}

/// Cluster observations into cameras; see the module docs. Empty input gives
/// no clusters.
pub fn cluster(observations: &[RigObservation], config: &DiscoveryConfig) -> Clustering {
    let scale = rig_scale(observations, config.min_rig_scale);
    cluster_with_scale(observations, scale, config)
}

/// One window's clustering: the [`cluster`] cut, then [`refine_by_size`]
/// (which leaves it as it is unless `config.size_merge_threshold` is set).
/// For observations of single frames (weight 1).
pub fn cluster_window(observations: &[RigObservation], config: &DiscoveryConfig) -> Clustering {
    let scale = rig_scale(observations, config.min_rig_scale);
    let distances = distance_matrix(observations, scale, config);
    let cut = cluster_distances(observations, distances.clone(), scale, config);
    refine_by_size(observations, &distances, cut, config)
}

/// [`cluster`] with a given rig scale (e.g. 1 for centres already divided by it).
pub fn cluster_with_scale(
    observations: &[RigObservation],
    scale: f64,
    config: &DiscoveryConfig,
) -> Clustering {
    cluster_distances(
        observations,
        distance_matrix(observations, scale, config),
        scale,
        config,
    )
}

/// Pairwise [`distance`]s of the observations (symmetric, zero diagonal).
pub fn distance_matrix(
    observations: &[RigObservation],
    scale: f64,
    config: &DiscoveryConfig,
) -> Vec<Vec<f64>> {
    let count = observations.len();
    let mut d = vec![vec![0.0f64; count]; count];
    for i in 0..count {
        for j in i + 1..count {
            let value = distance(&observations[i], &observations[j], scale, config);
            d[i][j] = value;
            d[j][i] = value;
        }
    }
    d
}

/// [`cluster_with_scale`] on given pairwise distances `d` of the observations
/// (e.g. averaged over several model passes); the observations still give
/// the clusters' cameras. A `d` that is not `observations.len()` square is
/// replaced by [`distance_matrix`].
pub fn cluster_distances(
    observations: &[RigObservation],
    mut d: Vec<Vec<f64>>,
    scale: f64,
    config: &DiscoveryConfig,
) -> Clustering {
    let count = observations.len();
    if count == 0 {
        return Clustering {
            labels: Vec::new(),
            cameras: Vec::new(),
            rig_scale: scale,
        };
    }
    if d.len() != count || d.iter().any(|row| row.len() != count) {
        debug_assert!(false, "distance matrix does not match the observations");
        d = distance_matrix(observations, scale, config);
    }
    // Lance-Williams updates for weighted average linkage.
    let mut weight: Vec<f64> = observations.iter().map(|o| o.weight.max(1e-12)).collect();
    let mut active: Vec<bool> = vec![true; count];
    let mut root: Vec<usize> = (0..count).collect();
    loop {
        let mut best: Option<(f64, usize, usize)> = None;
        for i in 0..count {
            if !active[i] {
                continue;
            }
            for j in i + 1..count {
                if active[j] && best.is_none_or(|(b, _, _)| d[i][j] < b) {
                    best = Some((d[i][j], i, j));
                }
            }
        }
        let Some((closest, i, j)) = best else { break };
        if closest >= config.threshold {
            break;
        }
        // Merge j into i.
        let (wi, wj) = (weight[i], weight[j]);
        for k in 0..count {
            if active[k] && k != i && k != j {
                let merged = (wi * d[i][k] + wj * d[j][k]) / (wi + wj);
                d[i][k] = merged;
                d[k][i] = merged;
            }
        }
        weight[i] = wi + wj;
        active[j] = false;
        for r in root.iter_mut() {
            if *r == j {
                *r = i;
            }
        }
    }
    labelled(observations, &root, scale, config)
}

/// The clustering that groups the observations by `group` (any ids; one
/// per observation): each group's camera, canonically ordered.
fn labelled(
    observations: &[RigObservation],
    group: &[usize],
    scale: f64,
    config: &DiscoveryConfig,
) -> Clustering {
    let count = observations.len();
    let mut groups: Vec<usize> = group.to_vec();
    groups.sort_unstable();
    groups.dedup();
    let members = |g: usize| -> Vec<&RigObservation> {
        (0..count)
            .filter(|&i| group[i] == g)
            .map(|i| &observations[i])
            .collect()
    };
    let cameras: Vec<ClusterCamera> = groups.iter().map(|&g| summarize(&members(g))).collect();
    // Canonical order: reference first, then by azimuth.
    let mut order: Vec<usize> = (0..cameras.len()).collect();
    let reference = (0..cameras.len()).min_by(|&a, &b| {
        origin_distance(&cameras[a], scale, config).total_cmp(&origin_distance(
            &cameras[b],
            scale,
            config,
        ))
    });
    order.sort_by(|&a, &b| {
        let key = |k: usize| (Some(k) != reference, azimuth_deg(&cameras[k]));
        let (ra, aa) = key(a);
        let (rb, ab) = key(b);
        ra.cmp(&rb).then(aa.total_cmp(&ab)).then_with(|| {
            let ca = cameras[a].rig_from_cam.translation.vector;
            let cb = cameras[b].rig_from_cam.translation.vector;
            ca.x.total_cmp(&cb.x)
                .then(ca.y.total_cmp(&cb.y))
                .then(ca.z.total_cmp(&cb.z))
        })
    });
    let mut new_label = vec![0usize; cameras.len()];
    for (new, &old) in order.iter().enumerate() {
        new_label[old] = new;
    }
    let labels = (0..count)
        .map(|i| {
            // Every group id is in `groups`.
            let index = groups.binary_search(&group[i]).unwrap_or(0);
            new_label[index]
        })
        .collect();
    let cameras = order.iter().map(|&k| cameras[k].clone()).collect();
    Clustering {
        labels,
        cameras,
        rig_scale: scale,
    }
}

/// Size-aware refinement of a window's cut (`size_merge_threshold` in
/// [`DiscoveryConfig`]; returns `clustering` as it is when that is 0 or the
/// cut has one cluster). The window's camera size T is the cluster size that
/// holds the most frames (ties: the larger). Then:
/// 1. clusters whose sizes add up to at most T merge, closest average
///    linkage of `d` first, while it is below the threshold: one camera's
///    split-off frames come back together;
/// 2. while a cluster holds more than T frames and another fewer, the frame
///    whose move costs least (its mean distance to the smaller cluster's
///    members minus that to its own cluster's others) moves.
///
/// `d` are the pairwise distances the cut was made on.
pub fn refine_by_size(
    observations: &[RigObservation],
    d: &[Vec<f64>],
    clustering: Clustering,
    config: &DiscoveryConfig,
) -> Clustering {
    let count = observations.len();
    if config.size_merge_threshold <= 0.0
        || clustering.cameras.len() < 2
        || clustering.labels.len() != count
        || d.len() != count
        || d.iter().any(|row| row.len() != count)
    {
        return clustering;
    }
    let mut members: Vec<Vec<usize>> = vec![Vec::new(); clustering.cameras.len()];
    for (i, &label) in clustering.labels.iter().enumerate() {
        if let Some(m) = members.get_mut(label) {
            m.push(i);
        }
    }
    let mut frames_of_size: std::collections::BTreeMap<usize, usize> = Default::default();
    for m in &members {
        *frames_of_size.entry(m.len()).or_default() += m.len();
    }
    let Some(target) = frames_of_size
        .iter()
        .max_by(|a, b| a.1.cmp(b.1).then(a.0.cmp(b.0)))
        .map(|(size, _)| *size)
    else {
        return clustering;
    };
    // 1. Merges within the camera size.
    loop {
        let mut best: Option<(f64, usize, usize)> = None;
        for a in 0..members.len() {
            for b in a + 1..members.len() {
                let (ma, mb) = (&members[a], &members[b]);
                if ma.is_empty() || mb.is_empty() || ma.len() + mb.len() > target {
                    continue;
                }
                let sum: f64 = ma
                    .iter()
                    .flat_map(|&i| mb.iter().map(move |&j| d[i][j]))
                    .sum();
                let link = sum / (ma.len() * mb.len()) as f64;
                if link < config.size_merge_threshold && best.is_none_or(|(l, _, _)| link < l) {
                    best = Some((link, a, b));
                }
            }
        }
        let Some((_, a, b)) = best else { break };
        let moved = std::mem::take(&mut members[b]);
        members[a].extend(moved);
    }
    members.retain(|m| !m.is_empty());
    let mut group = vec![0usize; count];
    for (g, m) in members.iter().enumerate() {
        for &i in m {
            group[i] = g;
        }
    }
    // 2. Moves out of oversized clusters; each move shrinks the excess, so at
    // most `count` of them.
    let mut sizes: Vec<usize> = members.iter().map(Vec::len).collect();
    for _ in 0..count {
        let mean_to = |i: usize, g: usize| -> f64 {
            let (mut sum, mut n) = (0.0, 0usize);
            for j in (0..count).filter(|&j| j != i && group[j] == g) {
                sum += d[i][j];
                n += 1;
            }
            if n == 0 {
                0.0
            } else {
                sum / n as f64
            }
        };
        let mut best: Option<(f64, usize, usize)> = None;
        for i in (0..count).filter(|&i| sizes[group[i]] > target) {
            let own = mean_to(i, group[i]);
            for g in (0..sizes.len()).filter(|&g| sizes[g] < target) {
                let cost = mean_to(i, g) - own;
                if cost.is_finite() && best.is_none_or(|(c, _, _)| cost < c) {
                    best = Some((cost, i, g));
                }
            }
        }
        let Some((_, i, g)) = best else { break };
        sizes[group[i]] -= 1;
        sizes[g] += 1;
        group[i] = g;
    }
    labelled(observations, &group, clustering.rig_scale, config)
}

/// How far a camera is from the rig origin (identity pose), in tolerance units.
fn origin_distance(camera: &ClusterCamera, scale: f64, config: &DiscoveryConfig) -> f64 {
    let identity = RigObservation::frame(Isometry3::identity(), None);
    let this = RigObservation::frame(camera.rig_from_cam, None);
    distance(&this, &identity, scale, config)
}

/// Azimuth (deg) of the optical axis in the rig frame: 0 ahead, negative to the
/// left (x right, z forward).
fn azimuth_deg(camera: &ClusterCamera) -> f64 {
    let axis = camera.rig_from_cam.rotation * Vector3::z();
    axis.x.atan2(axis.z).to_degrees()
}

/// Weighted median of (value, weight) pairs; None when empty.
pub fn weighted_median(mut values: Vec<(f64, f64)>) -> Option<f64> {
    values.retain(|(v, w)| v.is_finite() && *w > 0.0);
    if values.is_empty() {
        return None;
    }
    values.sort_by(|a, b| a.0.total_cmp(&b.0));
    let total: f64 = values.iter().map(|(_, w)| w).sum();
    let mut running = 0.0;
    for (value, w) in &values {
        running += w;
        if running >= total / 2.0 {
            return Some(*value);
        }
    }
    values.last().map(|(v, _)| *v)
}

/// Representative camera of a group: chordal mean rotation, per-axis weighted
/// median centre (robust to the odd bad frame), weighted median focal length.
pub fn summarize(members: &[&RigObservation]) -> ClusterCamera {
    let rotations: Vec<UnitQuaternion<f64>> =
        members.iter().map(|o| o.rig_from_cam.rotation).collect();
    let weights: Vec<f64> = members.iter().map(|o| o.weight).collect();
    let rotation = chordal_mean(&rotations, Some(&weights))
        .ok()
        .or_else(|| rotations.first().copied())
        .unwrap_or_else(UnitQuaternion::identity);
    let axis = |k: usize| {
        weighted_median(
            members
                .iter()
                .map(|o| (o.rig_from_cam.translation.vector[k], o.weight))
                .collect(),
        )
        .unwrap_or(0.0)
    };
    let centre = Vector3::new(axis(0), axis(1), axis(2));
    let focal_per_width = weighted_median(
        members
            .iter()
            .filter_map(|o| o.focal_per_width.map(|f| (f, o.weight)))
            .collect(),
    );
    let rotation_spread_deg = weighted_median(
        members
            .iter()
            .map(|o| {
                (
                    o.rig_from_cam.rotation.angle_to(&rotation).to_degrees(),
                    o.weight,
                )
            })
            .collect(),
    )
    .unwrap_or(0.0);
    let centre_spread = weighted_median(
        members
            .iter()
            .map(|o| {
                (
                    (o.rig_from_cam.translation.vector - centre).norm(),
                    o.weight,
                )
            })
            .collect(),
    )
    .unwrap_or(0.0);
    ClusterCamera {
        rig_from_cam: Isometry3::from_parts(Translation3::from(centre), rotation),
        focal_per_width,
        frames: weights.iter().sum(),
        rotation_spread_deg,
        centre_spread,
    }
}
