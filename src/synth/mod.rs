//! Synthetic rig logs with ground truth: a procedural street scene along an
//! ego trajectory, rendered by ray casting for each camera of a rig preset,
//! written as MCAP in Foxglove protobuf or ROS 2 CDR.

pub mod render;
pub mod rigs;
pub mod scene;
pub mod trajectory;
pub mod write;

pub use rigs::{CameraSpec, RigPreset};
pub use trajectory::TrajectoryKind;
pub use write::{synthesize, SynthConfig, SynthManifest};
