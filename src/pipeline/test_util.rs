//! Decoded frames and poses for the tests of the stages after decoding.

use nalgebra::{Isometry3, Translation3, UnitQuaternion};

use super::DecodedFrame;
use crate::camera::Intrinsics;

/// A decoded frame without points, fired at `timestep` ns.
pub(crate) fn frame(timestep: usize, camera: usize, ref_from_cam: Isometry3<f64>) -> DecodedFrame {
    DecodedFrame {
        camera,
        timestep,
        timestamp_ns: timestep as u64,
        ref_from_cam,
        intrinsics: Intrinsics::centered(64, 64, 50.0, 50.0),
        raymap_intrinsics: None,
        rig_from_cam: None,
        rig_intrinsics: None,
        points_cam: Vec::new(),
        colors: Vec::new(),
        confidence: Vec::new(),
    }
}

/// A pose from a translation and Euler angles (radians).
pub(crate) fn pose(x: f64, y: f64, z: f64, roll: f64, pitch: f64, yaw: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_euler_angles(roll, pitch, yaw),
    )
}

/// Each frame's pose is within `translation` (window units) and `rotation`
/// (radians) of the pose beside it in `truth`.
pub(crate) fn assert_poses_near(
    frames: &[DecodedFrame],
    truth: &[Isometry3<f64>],
    translation: f64,
    rotation: f64,
) {
    assert_eq!(frames.len(), truth.len());
    for (f, expected) in frames.iter().zip(truth) {
        let error = expected.inverse() * f.ref_from_cam;
        assert!(error.translation.vector.norm() < translation, "{error}");
        assert!(error.rotation.angle() < rotation, "{error}");
    }
}
