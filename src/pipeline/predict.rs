//! The model stage behind one trait, so the pipeline can run the network or
//! a test double that returns ground-truth raymaps.

use std::path::Path;

use candle_core::Tensor;
use nalgebra::Isometry3;

use crate::geometry::Raymap;
use crate::log::{interpolate_pose, LogInfo, TimedPose};
use crate::model::{FramePrediction, ModelConfig, ModelInput, Rig3r};
use crate::rig::RigWindow;

use super::PipelineError;

/// Turns a window into one prediction per frame, in the window's frame order.
pub trait WindowPredictor {
    /// What ran (model name, or the test double).
    fn name(&self) -> String;
    fn config(&self) -> &ModelConfig;
    fn predict(&mut self, window: &RigWindow) -> Result<Vec<FramePrediction>, PipelineError>;
    /// Whether the pointmap is the scene's depth, so that frames can be
    /// compared through it (`EgoLength::Images`).
    fn predicts_depth(&self) -> bool {
        true
    }
}

/// The Rig3R network.
pub struct ModelPredictor {
    pub model: Rig3r,
    pub name: String,
}

/// A model directory loaded: the network, the rig discovery clustering
/// tuned for it (the directory's `discovery.json`, else the defaults) and its
/// ego gain (`ego_gain.json`, else 1).
pub struct LoadedModel {
    pub predictor: ModelPredictor,
    pub discovery: crate::discovery::DiscoveryConfig,
    pub ego_gain: super::EgoGain,
}

impl LoadedModel {
    pub fn load_dir(
        dir: &Path,
        device: &candle_core::Device,
    ) -> Result<LoadedModel, PipelineError> {
        let discovery = Self::check_dir(dir)?;
        let ego_gain = super::EgoGain::for_model_dir(dir).map_err(PipelineError::Model)?;
        let model = Rig3r::load_dir(dir, device)
            .map_err(|e| PipelineError::Model(format!("loading {}: {e}", dir.display())))?;
        Ok(LoadedModel {
            predictor: ModelPredictor {
                model,
                name: dir.display().to_string(),
            },
            discovery,
            ego_gain,
        })
    }

    /// The directory holds a model config, and its discovery clustering (returned) is valid.
    fn check_dir(dir: &Path) -> Result<crate::discovery::DiscoveryConfig, PipelineError> {
        if !dir.join(crate::model::CONFIG_FILE).exists() {
            return Err(PipelineError::Model(format!(
                "no model at {} (a model directory holds config.json and model.safetensors): pass --model DIR, or --random-weights to check the plumbing",
                dir.display()
            )));
        }
        crate::discovery::DiscoveryConfig::for_model_dir(dir)
            .map_err(|e| PipelineError::Model(e.to_string()))
    }
}

impl WindowPredictor for ModelPredictor {
    fn name(&self) -> String {
        self.name.clone()
    }

    fn config(&self) -> &ModelConfig {
        self.model.config()
    }

    fn predict(&mut self, window: &RigWindow) -> Result<Vec<FramePrediction>, PipelineError> {
        let cfg = self.model.config();
        let (height, width) = (cfg.image_height, cfg.image_width);
        let mut pixels = Vec::with_capacity(window.frames.len() * 3 * height * width);
        for frame in &window.frames {
            if frame.image.len() != 3 * height * width {
                return Err(PipelineError::Internal(format!(
                    "window {} frame of camera {}: image has {} values, the model takes 3x{height}x{width}",
                    window.index,
                    frame.camera,
                    frame.image.len()
                )));
            }
            pixels.extend_from_slice(&frame.image);
        }
        let images = Tensor::from_vec(
            pixels,
            (window.frames.len(), 3, height, width),
            self.model.device(),
        )
        .map_err(|e| PipelineError::Model(e.to_string()))?;
        let input = ModelInput {
            images,
            frames: window.frames.iter().map(|f| f.metadata.clone()).collect(),
        };
        let prediction = self
            .model
            .forward(&input)
            .map_err(|e| PipelineError::Model(e.to_string()))?;
        prediction
            .to_frames()
            .map_err(|e| PipelineError::Model(e.to_string()))
    }
}

/// Depth that the double pretends is the window's mean scene depth (m): predictions are
/// normalized by it, like the model's.
pub const GROUND_TRUTH_SCENE_DEPTH_M: f64 = 10.0;

/// A test double of the model stage: the exact raymaps of the log's ground truth (ego poses and
/// extrinsics), in the model's conventions. It proves windows, decoding, letterbox, scale and
/// stitching right independently of model quality.
pub struct GroundTruthPredictor {
    config: ModelConfig,
    ego: Vec<TimedPose>,
    base_from_cam: Vec<Option<Isometry3<f64>>>,
    intrinsics_known: Vec<bool>,
}

impl GroundTruthPredictor {
    pub fn new(info: &LogInfo, config: ModelConfig) -> Result<Self, PipelineError> {
        if info.ego_trajectory.is_empty() {
            return Err(PipelineError::Input(format!(
                "{}: the ground-truth predictor needs ego poses (dynamic transforms to the rig frame)",
                info.path.display()
            )));
        }
        Ok(GroundTruthPredictor {
            config,
            ego: info.ego_trajectory.clone(),
            base_from_cam: info.cameras.iter().map(|c| c.base_from_cam).collect(),
            intrinsics_known: info
                .cameras
                .iter()
                .map(|c| c.intrinsics.is_some())
                .collect(),
        })
    }

    fn world_from_cam(&self, camera: usize, t_ns: u64) -> Result<Isometry3<f64>, PipelineError> {
        let base_from_cam = self
            .base_from_cam
            .get(camera)
            .copied()
            .flatten()
            .ok_or_else(|| {
                PipelineError::Input(format!(
                    "camera {camera} has no extrinsics for the ground-truth predictor"
                ))
            })?;
        let world_from_base = interpolate_pose(&self.ego, t_ns).ok_or_else(|| {
            PipelineError::Input(format!("no ground-truth ego pose at {t_ns} ns"))
        })?;
        Ok(world_from_base * base_from_cam)
    }
}

impl WindowPredictor for GroundTruthPredictor {
    fn name(&self) -> String {
        "ground-truth raymaps (test double)".into()
    }

    /// Its points sit one unit along each ray, not on the scene.
    fn predicts_depth(&self) -> bool {
        false
    }

    fn config(&self) -> &ModelConfig {
        &self.config
    }

    fn predict(&mut self, window: &RigWindow) -> Result<Vec<FramePrediction>, PipelineError> {
        let first = window
            .frames
            .first()
            .ok_or_else(|| PipelineError::Internal("empty window".into()))?;
        let world_from_ref = self.world_from_cam(first.camera, first.timestamp_ns)?;
        let scale = 1.0 / GROUND_TRUTH_SCENE_DEPTH_M;
        window
            .frames
            .iter()
            .map(|frame| {
                let intrinsics = frame
                    .model_intrinsics
                    .clone()
                    .filter(|_| {
                        self.intrinsics_known
                            .get(frame.camera)
                            .copied()
                            .unwrap_or(false)
                    })
                    .ok_or_else(|| {
                        PipelineError::Input(format!(
                            "camera {} has no calibration for the ground-truth predictor",
                            frame.camera
                        ))
                    })?;
                let mut ref_from_cam = world_from_ref.inverse()
                    * self.world_from_cam(frame.camera, frame.timestamp_ns)?;
                ref_from_cam.translation.vector *= scale;
                let pose = Raymap::from_camera(&intrinsics, &ref_from_cam);
                let rig_from_cam = frame.ref_from_cam_rig.map(|mut p| {
                    p.translation.vector *= scale;
                    p
                });
                let rig = Raymap::from_camera(
                    &intrinsics,
                    &rig_from_cam.unwrap_or_else(Isometry3::identity),
                );
                let pixels = pose.width * pose.height;
                let mut pointmap = Vec::with_capacity(pixels * 3);
                for value in &pose.data {
                    // A point one normalized unit along each ray.
                    for k in 0..3 {
                        pointmap.push((value[3 + k] + value[k]) as f32);
                    }
                }
                Ok(FramePrediction {
                    height: pose.height,
                    width: pose.width,
                    pointmap,
                    confidence: vec![2.0; pixels],
                    pose_raymap: pose.to_f32(),
                    rig_raymap: rig.to_f32(),
                })
            })
            .collect()
    }
}
