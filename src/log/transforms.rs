//! The transform tree of a log: static extrinsics (rig/base frame from
//! camera) and the dynamic ego trajectory (world from base).

use std::collections::BTreeMap;

use nalgebra::Isometry3;
use serde::Serialize;

use super::messages::StampedTransform;

/// A pose at a time.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TimedPose {
    pub timestamp_ns: u64,
    pub pose: Isometry3<f64>,
}

#[derive(Debug, Clone, Default)]
struct Edge {
    /// Published on a topic marked static (`/tf_static` or a name containing "static").
    on_static_topic: bool,
    samples: Vec<TimedPose>,
}

/// REP 105's global frames: an edge below one of them on a plain topic is the
/// vehicle's pose, however still it stands (a parked car), never a mount.
const GLOBAL_FRAMES: [&str; 4] = ["world", "map", "odom", "earth"];

impl Edge {
    fn is_static(&self, parent: &str) -> bool {
        if self.on_static_topic {
            return true;
        }
        if GLOBAL_FRAMES.contains(&parent) {
            return false;
        }
        // A transform that never changes over several samples is a fixed mount.
        self.samples.len() > 1 && self.samples.windows(2).all(|w| w[0].pose == w[1].pose)
    }
}

/// All transforms of a log, keyed by (parent, child).
#[derive(Debug, Clone, Default)]
pub struct TransformTree {
    edges: BTreeMap<(String, String), Edge>,
}

impl TransformTree {
    pub fn add(&mut self, transform: StampedTransform, on_static_topic: bool) {
        let edge = self
            .edges
            .entry((transform.parent, transform.child))
            .or_default();
        edge.on_static_topic |= on_static_topic;
        // Static transforms are often republished: keep one sample per distinct value.
        if edge.on_static_topic
            && edge
                .samples
                .last()
                .is_some_and(|s| s.pose == transform.parent_from_child)
        {
            return;
        }
        edge.samples.push(TimedPose {
            timestamp_ns: transform.stamp_ns,
            pose: transform.parent_from_child,
        });
    }

    pub fn is_empty(&self) -> bool {
        self.edges.is_empty()
    }

    fn static_parent(&self, child: &str) -> Option<(&str, &Isometry3<f64>)> {
        self.edges
            .iter()
            .find(|((p, c), edge)| c == child && edge.is_static(p) && !edge.samples.is_empty())
            .and_then(|((p, _), edge)| edge.samples.last().map(|s| (p.as_str(), &s.pose)))
    }

    /// Follow static edges up from `frame` to the root of its static subtree: returns
    /// (root frame, root_from_frame). None when the frame has no static parent at all, or
    /// when its chain runs in a cycle (which has no root to give).
    pub fn static_root_from(&self, frame: &str) -> Option<(String, Isometry3<f64>)> {
        let mut current = frame.to_string();
        let mut root_from_frame = Isometry3::identity();
        let mut visited = std::collections::BTreeSet::from([current.clone()]);
        while let Some((parent, parent_from_current)) = self.static_parent(&current) {
            root_from_frame = parent_from_current * root_from_frame;
            current = parent.to_string();
            if !visited.insert(current.clone()) {
                tracing::warn!(
                    "the static transforms above {frame} run in a cycle through {current}; its mounting is not used"
                );
                return None;
            }
        }
        (visited.len() > 1).then_some((current, root_from_frame))
    }

    /// The dynamic transform whose child is `frame`: (parent frame, samples in time order).
    pub fn dynamic_parent(&self, frame: &str) -> Option<(String, Vec<TimedPose>)> {
        self.edges
            .iter()
            .filter(|((p, c), edge)| c == frame && !edge.is_static(p))
            .max_by_key(|(_, edge)| edge.samples.len())
            .map(|((p, _), edge)| {
                let mut samples = edge.samples.clone();
                samples.sort_by_key(|s| s.timestamp_ns);
                (p.clone(), samples)
            })
    }

    /// Every frame id mentioned by any transform.
    pub fn frames(&self) -> Vec<String> {
        let mut frames: Vec<String> = self
            .edges
            .keys()
            .flat_map(|(p, c)| [p.clone(), c.clone()])
            .collect();
        frames.sort();
        frames.dedup();
        frames
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    fn tf(parent: &str, child: &str, x: f64, stamp_ns: u64) -> StampedTransform {
        StampedTransform {
            stamp_ns,
            parent: parent.into(),
            child: child.into(),
            parent_from_child: Isometry3::from_parts(
                Translation3::new(x, 0.0, 0.0),
                UnitQuaternion::from_euler_angles(0.0, 0.0, x),
            ),
        }
    }

    #[test]
    fn static_chain_composes_and_dynamic_edge_is_trajectory() {
        let mut tree = TransformTree::default();
        tree.add(tf("base_link", "roof", 1.0, 0), true);
        tree.add(tf("roof", "cam_front", 0.5, 0), true);
        tree.add(tf("world", "base_link", 0.0, 0), false);
        tree.add(tf("world", "base_link", 2.0, 100), false);
        let (root, base_from_cam) = tree.static_root_from("cam_front").unwrap();
        assert_eq!(root, "base_link");
        let expected = tf("", "", 1.0, 0).parent_from_child * tf("", "", 0.5, 0).parent_from_child;
        assert!((base_from_cam.to_homogeneous() - expected.to_homogeneous()).norm() < 1e-12);
        let (world, samples) = tree.dynamic_parent("base_link").unwrap();
        assert_eq!(world, "world");
        assert_eq!(samples.len(), 2);
        assert!(tree.static_root_from("world").is_none());
    }

    #[test]
    fn unchanging_transform_on_plain_topic_is_static() {
        let mut tree = TransformTree::default();
        tree.add(tf("base_link", "cam", 0.3, 0), false);
        tree.add(tf("base_link", "cam", 0.3, 10), false);
        assert!(tree.static_root_from("cam").is_some());
        assert!(tree.dynamic_parent("cam").is_none());
    }

    #[test]
    fn a_parked_vehicle_on_tf_is_still_a_trajectory() {
        let mut tree = TransformTree::default();
        tree.add(tf("base_link", "cam", 0.3, 0), true);
        tree.add(tf("odom", "base_link", 5.0, 0), false);
        tree.add(tf("odom", "base_link", 5.0, 100), false);
        let (root, _) = tree.static_root_from("cam").unwrap();
        assert_eq!(root, "base_link");
        let (parent, samples) = tree.dynamic_parent("base_link").unwrap();
        assert_eq!((parent.as_str(), samples.len()), ("odom", 2));
    }

    #[test]
    fn a_static_cycle_gives_no_mounting() {
        let mut tree = TransformTree::default();
        tree.add(tf("cam_front", "cam_front", 1.0, 0), true);
        assert!(tree.static_root_from("cam_front").is_none());
        tree.add(tf("a", "b", 1.0, 0), true);
        tree.add(tf("b", "a", 1.0, 0), true);
        assert!(tree.static_root_from("a").is_none());
        tree.add(tf("base", "cam", 1.0, 0), true);
        assert!(tree.static_root_from("cam").is_some());
    }
}

/// Pose at time `t_ns` from time-ordered samples: exact at a sample, linear in position and
/// spherical-linear in rotation between samples, None outside the sampled span.
pub fn interpolate_pose(samples: &[TimedPose], t_ns: u64) -> Option<Isometry3<f64>> {
    let i = samples.partition_point(|s| s.timestamp_ns < t_ns);
    let after = samples.get(i)?;
    if after.timestamp_ns == t_ns {
        return Some(after.pose);
    }
    let before = samples.get(i.checked_sub(1)?)?;
    let span = (after.timestamp_ns - before.timestamp_ns) as f64;
    let w = (t_ns - before.timestamp_ns) as f64 / span;
    let translation = before
        .pose
        .translation
        .vector
        .lerp(&after.pose.translation.vector, w);
    let rotation = before.pose.rotation.slerp(&after.pose.rotation, w);
    Some(Isometry3::from_parts(translation.into(), rotation))
}

#[cfg(test)]
mod interpolation_tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    #[test]
    fn interpolates_between_and_is_exact_at_samples() {
        let at = |t: u64, x: f64, yaw: f64| TimedPose {
            timestamp_ns: t,
            pose: Isometry3::from_parts(
                Translation3::new(x, 0.0, 0.0),
                UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
            ),
        };
        let samples = [at(10, 0.0, 0.0), at(20, 2.0, 0.4)];
        assert_eq!(interpolate_pose(&samples, 10), Some(samples[0].pose));
        let mid = interpolate_pose(&samples, 15).unwrap();
        assert!((mid.translation.x - 1.0).abs() < 1e-12);
        assert!((mid.rotation.angle() - 0.2).abs() < 1e-12);
        assert!(interpolate_pose(&samples, 5).is_none());
        assert!(interpolate_pose(&samples, 25).is_none());
    }
}
