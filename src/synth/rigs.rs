//! Camera rig presets for synthetic logs.
//!
//! `base_from_cam` maps the OpenCV camera frame (x right, y down, z forward)
//! into the vehicle base frame (ROS base_link: x forward, y left, z up,
//! origin on the ground under the rear axle). The first camera of every
//! preset is the forward-looking reference camera.

use std::f64::consts::PI;
use std::fmt;
use std::str::FromStr;

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::camera::Intrinsics;

/// One camera of a rig.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraSpec {
    /// Short name, e.g. "front".
    pub name: String,
    /// TF frame id, e.g. "cam_front".
    pub frame_id: String,
    pub intrinsics: Intrinsics,
    pub base_from_cam: Isometry3<f64>,
    /// Trigger time of this camera relative to the rig's nominal frame time.
    pub trigger_skew_ns: i64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RigPreset {
    /// One forward camera.
    Mono,
    /// Forward stereo pair, 0.5 m baseline.
    Stereo,
    /// Front camera plus front-left/front-right at +-45 degrees.
    Front3,
    /// Waymo-like: front, front corners at +-45, sides at +-90 degrees.
    Five,
    /// Argoverse-like ring of seven cameras (portrait front centre).
    Seven,
}

impl RigPreset {
    pub const ALL: [RigPreset; 5] = [
        RigPreset::Mono,
        RigPreset::Stereo,
        RigPreset::Front3,
        RigPreset::Five,
        RigPreset::Seven,
    ];

    pub fn name(&self) -> &'static str {
        match self {
            RigPreset::Mono => "mono",
            RigPreset::Stereo => "stereo",
            RigPreset::Front3 => "3cam",
            RigPreset::Five => "5cam",
            RigPreset::Seven => "7cam",
        }
    }

    /// Cameras of this rig; `scale` scales every image size (1.0 = the small defaults).
    pub fn cameras(&self, scale: f64) -> Vec<CameraSpec> {
        let scale = if scale.is_finite() && scale > 0.0 {
            scale
        } else {
            1.0
        };
        let deg = PI / 180.0;
        let mount = |name: &str,
                     size: (u32, u32),
                     focal: f64,
                     position: [f64; 3],
                     yaw_deg: f64,
                     pitch_down_deg: f64,
                     skew: bool| {
            let yaw = yaw_deg * deg;
            CameraSpec {
                name: name.to_string(),
                frame_id: format!("cam_{name}"),
                intrinsics: scaled_intrinsics(size.0, size.1, focal, scale),
                base_from_cam: base_from_cam(position, yaw, pitch_down_deg * deg),
                // Cameras fire as a 10 Hz spinning lidar sweeps past them (left first).
                trigger_skew_ns: if skew {
                    (-yaw / (2.0 * PI) * 1e8).round() as i64
                } else {
                    0
                },
            }
        };
        const WIDE: (u32, u32) = (160, 96);
        const SIDE: (u32, u32) = (128, 96);
        match self {
            RigPreset::Mono => vec![mount(
                "front",
                WIDE,
                130.0,
                [1.8, 0.0, 1.55],
                0.0,
                0.0,
                false,
            )],
            RigPreset::Stereo => vec![
                mount(
                    "front_left",
                    WIDE,
                    130.0,
                    [1.8, 0.25, 1.55],
                    0.0,
                    0.0,
                    false,
                ),
                mount(
                    "front_right",
                    WIDE,
                    130.0,
                    [1.8, -0.25, 1.55],
                    0.0,
                    0.0,
                    false,
                ),
            ],
            RigPreset::Front3 => vec![
                mount("front", WIDE, 130.0, [1.8, 0.0, 1.55], 0.0, 0.0, false),
                mount(
                    "front_left",
                    WIDE,
                    110.0,
                    [1.7, 0.3, 1.55],
                    45.0,
                    0.0,
                    false,
                ),
                mount(
                    "front_right",
                    WIDE,
                    110.0,
                    [1.7, -0.3, 1.55],
                    -45.0,
                    0.0,
                    false,
                ),
            ],
            RigPreset::Five => vec![
                mount("front", WIDE, 130.0, [1.7, 0.0, 1.9], 0.0, 0.0, true),
                mount("front_left", WIDE, 110.0, [1.6, 0.35, 1.9], 45.0, 0.0, true),
                mount(
                    "front_right",
                    WIDE,
                    110.0,
                    [1.6, -0.35, 1.9],
                    -45.0,
                    0.0,
                    true,
                ),
                mount("side_left", SIDE, 75.0, [1.2, 0.6, 1.85], 90.0, 5.0, true),
                mount(
                    "side_right",
                    SIDE,
                    75.0,
                    [1.2, -0.6, 1.85],
                    -90.0,
                    5.0,
                    true,
                ),
            ],
            RigPreset::Seven => {
                // Ring of radius 0.3 m around a roof-top centre.
                let ring = |yaw_deg: f64| {
                    let yaw = yaw_deg * deg;
                    [1.3 + 0.3 * yaw.cos(), 0.3 * yaw.sin(), 1.7]
                };
                const RING: (u32, u32) = (144, 96);
                vec![
                    mount(
                        "ring_front_center",
                        (96, 144),
                        100.0,
                        ring(0.0),
                        0.0,
                        0.0,
                        true,
                    ),
                    mount("ring_front_left", RING, 90.0, ring(45.0), 45.0, 2.0, true),
                    mount(
                        "ring_front_right",
                        RING,
                        90.0,
                        ring(-45.0),
                        -45.0,
                        2.0,
                        true,
                    ),
                    mount("ring_side_left", RING, 90.0, ring(99.0), 99.0, 2.0, true),
                    mount("ring_side_right", RING, 90.0, ring(-99.0), -99.0, 2.0, true),
                    mount("ring_rear_left", RING, 90.0, ring(153.0), 153.0, 2.0, true),
                    mount(
                        "ring_rear_right",
                        RING,
                        90.0,
                        ring(-153.0),
                        -153.0,
                        2.0,
                        true,
                    ),
                ]
            }
        }
    }
}

impl fmt::Display for RigPreset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for RigPreset {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        RigPreset::ALL
            .iter()
            .copied()
            .find(|preset| preset.name() == s)
            .ok_or_else(|| {
                format!("unknown rig '{s}' (expected one of: mono, stereo, 3cam, 5cam, 7cam)")
            })
    }
}

/// Roof lidar mount (sensor frame x forward, y left, z up), above every
/// preset's cameras, for `Scene::lidar_points`.
pub fn base_from_lidar() -> Isometry3<f64> {
    Isometry3::translation(1.3, 0.0, 2.05)
}

/// Square pixels, principal point at the image centre, sizes rounded after scaling.
fn scaled_intrinsics(width: u32, height: u32, focal: f64, scale: f64) -> Intrinsics {
    let scaled_width = ((width as f64 * scale).round() as u32).max(8);
    let scaled_height = ((height as f64 * scale).round() as u32).max(8);
    let fx = focal * scaled_width as f64 / width as f64;
    let fy = focal * scaled_height as f64 / height as f64;
    Intrinsics::centered(scaled_width, scaled_height, fx, fy)
}

/// Camera mounted at `position` (base frame), turned left by `yaw` and down by `pitch_down`.
fn base_from_cam(position: [f64; 3], yaw: f64, pitch_down: f64) -> Isometry3<f64> {
    // Columns: camera x (right) -> base -y, camera y (down) -> base -z, camera z (forward) -> base x.
    let forward_camera = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
    let turn = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw)
        * Rotation3::from_axis_angle(&Vector3::y_axis(), pitch_down)
        * Rotation3::from_matrix_unchecked(forward_camera);
    Isometry3::from_parts(
        Translation3::new(position[0], position[1], position[2]),
        UnitQuaternion::from_rotation_matrix(&turn),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;

    #[test]
    fn presets_have_expected_cameras() {
        let counts = [1, 2, 3, 5, 7];
        for (preset, count) in RigPreset::ALL.iter().zip(counts) {
            let cameras = preset.cameras(1.0);
            assert_eq!(cameras.len(), count, "{preset}");
            let names: HashSet<_> = cameras.iter().map(|c| c.name.clone()).collect();
            let frames: HashSet<_> = cameras.iter().map(|c| c.frame_id.clone()).collect();
            assert_eq!(names.len(), count);
            assert_eq!(frames.len(), count);
            for camera in &cameras {
                let r = camera
                    .base_from_cam
                    .rotation
                    .to_rotation_matrix()
                    .into_inner();
                assert!((r.transpose() * r - Matrix3::identity()).norm() < 1e-12);
                assert!((r.determinant() - 1.0).abs() < 1e-12);
                // Image rows point down in the world: camera y has a negative base z.
                assert!((r * Vector3::y()).z < -0.9, "{}", camera.name);
                let k = &camera.intrinsics;
                assert!(k.width >= 64 && k.width <= 192 && k.height >= 64 && k.height <= 192);
                assert!(camera.base_from_cam.translation.z > 1.0);
                assert!(camera.trigger_skew_ns.abs() <= 50_000_000);
            }
            // Reference camera first, looking along base +x.
            let reference = &cameras[0];
            assert!(reference.name.contains("front"));
            let forward = reference.base_from_cam.rotation * Vector3::z();
            assert!(
                (forward - Vector3::x()).norm() < 1e-12,
                "{preset}: {forward:?}"
            );
            let right = reference.base_from_cam.rotation * Vector3::x();
            assert!((right + Vector3::y()).norm() < 1e-12);
        }
    }

    #[test]
    fn stereo_baseline_and_yaws() {
        let stereo = RigPreset::Stereo.cameras(1.0);
        let baseline =
            stereo[0].base_from_cam.translation.vector - stereo[1].base_from_cam.translation.vector;
        assert!((baseline.norm() - 0.5).abs() < 1e-12);
        // Left camera of the pair is at +y (base left), i.e. at -x of the right camera's frame.
        assert!(baseline.y > 0.0);
        let five = RigPreset::Five.cameras(1.0);
        let yaw = |c: &CameraSpec| {
            let forward = c.base_from_cam.rotation * Vector3::z();
            forward.y.atan2(forward.x).to_degrees()
        };
        let yaws: Vec<f64> = five.iter().map(yaw).collect();
        for (got, want) in yaws.iter().zip([0.0, 45.0, -45.0, 90.0, -90.0]) {
            assert!((got - want).abs() < 1e-9, "{yaws:?}");
        }
    }

    #[test]
    fn names_parse_and_scale_applies() {
        for preset in RigPreset::ALL {
            assert_eq!(preset.to_string().parse::<RigPreset>(), Ok(preset));
        }
        assert!("4cam".parse::<RigPreset>().is_err());
        let big = RigPreset::Mono.cameras(2.0);
        assert_eq!(
            (big[0].intrinsics.width, big[0].intrinsics.height),
            (320, 192)
        );
        assert!((big[0].intrinsics.fx - 260.0).abs() < 1e-12);
        assert!((big[0].intrinsics.cx - 160.0).abs() < 1e-12);
    }
}
