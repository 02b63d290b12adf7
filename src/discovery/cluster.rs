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
    let mut groups: Vec<usize> = (0..count).filter(|&i| active[i]).collect();
    groups.sort_unstable();
    let members = |g: usize| -> Vec<&RigObservation> {
        (0..count)
            .filter(|&i| root[i] == g)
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
            // Every root is one of the groups.
            let group = groups.binary_search(&root[i]).unwrap_or(0);
            new_label[group]
        })
        .collect();
    let cameras = order.iter().map(|&k| cameras[k].clone()).collect();
    Clustering {
        labels,
        cameras,
        rig_scale: scale,
    }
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
