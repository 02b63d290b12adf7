//! Training losses of paper §3.4 on candle tensors (differentiable).
//!
//! - Pointmap: confidence-weighted regression against depth-normalized
//!   targets, `C ‖X − X̄/z̄‖ − α log C`, averaged over the valid pixels
//!   (on the image, finite depth) of the window.
//! - Raymaps (pose head and rig head): `‖r − r̄‖` averaged over on-image
//!   pixels (sky included: rays are defined there) plus `β ‖c − c̄/z̄‖`
//!   averaged over frames; the predicted centre is the pixel mean of the
//!   head's centre channels (the head broadcasts one centre per frame).
//! - Total: `L_pmap + λ_p L_pose + λ_r L_rig`.
//!
//! Sums are normalized by pixel and frame counts so that the loss scale does
//! not depend on the image size or the frames per sample.

use candle_core::{Device, Tensor, D};

use super::config::LossWeights;
use super::sample::TrainingSample;
use super::TrainError;
use crate::model::Prediction;

/// Keeps the norm's gradient finite where prediction and target agree.
const NORM_EPS: f64 = 1e-12;

/// A sample's targets as tensors.
#[derive(Debug, Clone)]
pub struct Targets {
    /// (N, H, W, 3).
    pub pointmap: Tensor,
    /// (N, H, W).
    pub point_mask: Tensor,
    /// (N, H, W).
    pub ray_mask: Tensor,
    /// (N, H, W, 3).
    pub pose_directions: Tensor,
    /// (N, 3).
    pub pose_centres: Tensor,
    pub rig_directions: Tensor,
    pub rig_centres: Tensor,
    point_count: f64,
    ray_count: f64,
}

impl Targets {
    pub fn new(sample: &TrainingSample, device: &Device) -> Result<Self, TrainError> {
        let (n, h, w) = (sample.frame_count(), sample.height, sample.width);
        let t3 = |v: &[f32]| Tensor::from_slice(v, (n, h, w, 3), device);
        let t1 = |v: &[f32]| Tensor::from_slice(v, (n, h, w), device);
        let c = |v: &[f32]| Tensor::from_slice(v, (n, 3), device);
        Ok(Self {
            pointmap: t3(&sample.pointmap)?,
            point_mask: t1(&sample.point_mask)?,
            ray_mask: t1(&sample.ray_mask)?,
            pose_directions: t3(&sample.pose_directions)?,
            pose_centres: c(&sample.pose_centres)?,
            rig_directions: t3(&sample.rig_directions)?,
            rig_centres: c(&sample.rig_centres)?,
            point_count: sample.point_mask.iter().map(|&m| m as f64).sum::<f64>(),
            ray_count: sample.ray_mask.iter().map(|&m| m as f64).sum::<f64>(),
        })
    }
}

/// The loss terms as scalar tensors (graph attached).
#[derive(Debug, Clone)]
pub struct Losses {
    pub total: Tensor,
    pub pointmap: Tensor,
    pub pose: Tensor,
    pub rig: Tensor,
}

/// The loss terms as numbers.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct LossValues {
    pub total: f64,
    pub pointmap: f64,
    pub pose: f64,
    pub rig: f64,
}

impl Losses {
    pub fn values(&self) -> Result<LossValues, TrainError> {
        let v = |t: &Tensor| -> Result<f64, TrainError> { Ok(t.to_scalar::<f32>()? as f64) };
        Ok(LossValues {
            total: v(&self.total)?,
            pointmap: v(&self.pointmap)?,
            pose: v(&self.pose)?,
            rig: v(&self.rig)?,
        })
    }
}

/// Euclidean norm over the last dimension, smoothed at zero.
fn norm_last(xs: &Tensor) -> candle_core::Result<Tensor> {
    (xs.sqr()?.sum(D::Minus1)? + NORM_EPS)?.sqrt()
}

/// `Σ mask·values / count` (count clamped to 1 so empty masks give 0).
fn masked_mean(values: &Tensor, mask: &Tensor, count: f64) -> candle_core::Result<Tensor> {
    (values * mask)?.sum_all()? / count.max(1.0)
}

/// One raymap loss: `mean ‖r − r̄‖ + β mean ‖c − c̄‖`.
fn raymap_loss(
    predicted: &Tensor,
    directions: &Tensor,
    centres: &Tensor,
    mask: &Tensor,
    count: f64,
    beta: f64,
) -> candle_core::Result<Tensor> {
    let predicted_directions = predicted.narrow(3, 0, 3)?;
    let direction_error = norm_last(&(predicted_directions - directions)?)?;
    let direction_loss = masked_mean(&direction_error, mask, count)?;
    let predicted_centres = predicted.narrow(3, 3, 3)?.mean(2)?.mean(1)?;
    let centre_loss = norm_last(&(predicted_centres - centres)?)?.mean_all()?;
    direction_loss + (centre_loss * beta)?
}

/// The §3.4 losses of one window.
pub fn compute_losses(
    prediction: &Prediction,
    targets: &Targets,
    weights: &LossWeights,
) -> Result<Losses, TrainError> {
    let point_error = norm_last(&(&prediction.pointmap - &targets.pointmap)?)?;
    let confidence = &prediction.confidence;
    let point_terms = ((confidence * point_error)? - (confidence.log()? * weights.alpha)?)?;
    let pointmap = masked_mean(&point_terms, &targets.point_mask, targets.point_count)?;
    let pose = raymap_loss(
        &prediction.pose_raymap,
        &targets.pose_directions,
        &targets.pose_centres,
        &targets.ray_mask,
        targets.ray_count,
        weights.beta,
    )?;
    let rig = raymap_loss(
        &prediction.rig_raymap,
        &targets.rig_directions,
        &targets.rig_centres,
        &targets.ray_mask,
        targets.ray_count,
        weights.beta,
    )?;
    let total = ((&pointmap + (&pose * weights.lambda_pose)?)? + (&rig * weights.lambda_rig)?)?;
    Ok(Losses {
        total,
        pointmap,
        pose,
        rig,
    })
}
