//! Training losses of paper §3.4 on candle tensors (differentiable).
//!
//! - Pointmap: confidence-weighted regression against depth-normalized
//!   targets, `C ‖X − X̄/z̄‖ − α log C`, averaged over the valid pixels
//!   (on the image, finite depth) of the window.
//! - Raymaps (pose head and rig head): `‖r − r̄‖` averaged over on-image
//!   pixels (sky included: rays are defined there) plus `β ‖c − c̄/z̄‖`
//!   averaged over frames; the predicted centre is the pixel mean of the
//!   head's centre channels (the head broadcasts one centre per frame).
//! - Optionally (γ > 0, not in the paper), the pose loss adds `γ` times the
//!   mean, over ordered frame pairs whose true centres differ, of
//!   `‖d − d̄‖` between unit directions from one frame's centre to the
//!   other's. Being scale-free, it does not reward shrinking the ego motion
//!   the way `‖c − c̄‖` does for frames whose place the model is unsure of;
//!   it scores what RTA measures.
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
    /// (N, N, 3): unit direction from frame i's true centre to frame j's (zero where masked).
    pub pair_directions: Tensor,
    /// (N, N): 1 for the ordered pairs whose true centres are apart.
    pub pair_mask: Tensor,
    point_count: f64,
    ray_count: f64,
    pair_count: f64,
}

/// Least distance between two true centres (depth-normalized) for their direction to count.
const MIN_PAIR_DISTANCE: f32 = 1e-3;
/// Softens the norm of a predicted centre difference, so that frames predicted at one
/// point give bounded gradients (depth-normalized units; rig baselines are about 0.1, so a
/// baseline shrunk tenfold still keeps 96% of its unit length).
const PAIR_DIRECTION_EPS: f64 = 3e-3;

/// Unit directions between the true centres of every ordered pair, and the pair mask.
fn pair_directions(centres: &[f32], n: usize) -> (Vec<f32>, Vec<f32>) {
    let mut directions = vec![0.0f32; n * n * 3];
    let mut mask = vec![0.0f32; n * n];
    for i in 0..n {
        for j in 0..n {
            let d: [f32; 3] = std::array::from_fn(|k| centres[3 * j + k] - centres[3 * i + k]);
            let length = d.iter().map(|x| x * x).sum::<f32>().sqrt();
            if i != j && length.is_finite() && length > MIN_PAIR_DISTANCE {
                for k in 0..3 {
                    directions[3 * (i * n + j) + k] = d[k] / length;
                }
                mask[i * n + j] = 1.0;
            }
        }
    }
    (directions, mask)
}

impl Targets {
    pub fn new(sample: &TrainingSample, device: &Device) -> Result<Self, TrainError> {
        let (n, h, w) = (sample.frame_count(), sample.height, sample.width);
        let t3 = |v: &[f32]| Tensor::from_slice(v, (n, h, w, 3), device);
        let t1 = |v: &[f32]| Tensor::from_slice(v, (n, h, w), device);
        let c = |v: &[f32]| Tensor::from_slice(v, (n, 3), device);
        let (directions, mask) = pair_directions(&sample.pose_centres, n);
        Ok(Self {
            pair_directions: Tensor::from_slice(&directions, (n, n, 3), device)?,
            pair_mask: Tensor::from_slice(&mask, (n, n), device)?,
            pair_count: mask.iter().map(|&m| m as f64).sum::<f64>(),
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

/// Mean `‖d − d̄‖` over the masked ordered pairs, `d` the softened unit direction between
/// two frames' predicted centres (the pixel mean of the raymap's centre channels).
fn centre_direction_loss(predicted: &Tensor, targets: &Targets) -> candle_core::Result<Tensor> {
    let centres = predicted.narrow(3, 3, 3)?.mean(2)?.mean(1)?;
    // differences[i][j] = c_j − c_i
    let differences = centres
        .unsqueeze(0)?
        .broadcast_sub(&centres.unsqueeze(1)?)?;
    let lengths =
        (differences.sqr()?.sum_keepdim(D::Minus1)? + PAIR_DIRECTION_EPS.powi(2))?.sqrt()?;
    let directions = differences.broadcast_div(&lengths)?;
    let error = norm_last(&(directions - &targets.pair_directions)?)?;
    masked_mean(&error, &targets.pair_mask, targets.pair_count)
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
    let pose = if weights.gamma > 0.0 {
        (pose + (centre_direction_loss(&prediction.pose_raymap, targets)? * weights.gamma)?)?
    } else {
        pose
    };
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

    /// Targets for frames with the given true centres (only the pair terms are used).
    fn pair_targets(centres: &[f32]) -> Targets {
        let n = centres.len() / 3;
        let (directions, mask) = pair_directions(centres, n);
        let device = Device::Cpu;
        let zeros = |shape: &[usize]| Tensor::zeros(shape, candle_core::DType::F32, &device);
        Targets {
            pointmap: zeros(&[n, 1, 1, 3]).expect("zeros"),
            point_mask: zeros(&[n, 1, 1]).expect("zeros"),
            ray_mask: zeros(&[n, 1, 1]).expect("zeros"),
            pose_directions: zeros(&[n, 1, 1, 3]).expect("zeros"),
            pose_centres: Tensor::from_slice(centres, (n, 3), &device).expect("centres"),
            rig_directions: zeros(&[n, 1, 1, 3]).expect("zeros"),
            rig_centres: zeros(&[n, 3]).expect("zeros"),
            pair_directions: Tensor::from_slice(&directions, (n, n, 3), &device).expect("pairs"),
            pair_mask: Tensor::from_slice(&mask, (n, n), &device).expect("mask"),
            point_count: 0.0,
            ray_count: 0.0,
            pair_count: mask.iter().map(|&m| m as f64).sum(),
        }
    }

    /// A (N, 2, 2, 6) raymap whose every pixel carries its frame's centre.
    fn raymap_with_centres(centres: &[f32]) -> Tensor {
        let n = centres.len() / 3;
        let mut values = Vec::with_capacity(n * 4 * 6);
        for frame in 0..n {
            for _ in 0..4 {
                values.extend_from_slice(&[0.0, 0.0, 1.0]);
                values.extend_from_slice(&centres[3 * frame..3 * frame + 3]);
            }
        }
        Tensor::from_slice(&values, (n, 2, 2, 6), &Device::Cpu).expect("raymap")
    }

    fn loss_for(predicted: &[f32], truth: &[f32]) -> f32 {
        let targets = pair_targets(truth);
        centre_direction_loss(&raymap_with_centres(predicted), &targets)
            .and_then(|l| l.to_scalar::<f32>())
            .expect("loss")
    }

    // Two cameras 0.1 apart, then two frames 1.0 ahead of the first that coincide in
    // truth, so the pair of the last two is left out.
    const TRUTH: [f32; 12] = [0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0];

    #[test]
    fn the_centre_direction_term_is_scale_free_and_scores_collapse_and_reversal() {
        let (_, mask) = pair_directions(&TRUTH, 4);
        assert_eq!(
            mask.iter().sum::<f32>(),
            10.0,
            "12 ordered pairs less the coincident two"
        );
        let shrunk: Vec<f32> = TRUTH.iter().map(|c| c * 0.1).collect();
        let reversed: Vec<f32> = TRUTH.iter().map(|c| -c).collect();
        assert!(loss_for(&TRUTH, &TRUTH) < 1e-3);
        // a tenth of the motion costs the centre term 90% of it, this term almost nothing
        assert!(
            loss_for(&shrunk, &TRUTH) < 0.02,
            "{}",
            loss_for(&shrunk, &TRUTH)
        );
        let collapsed = loss_for(&[0.3; 12], &TRUTH);
        assert!((collapsed - 1.0).abs() < 1e-4, "{collapsed}");
        assert!((loss_for(&reversed, &TRUTH) - 2.0).abs() < 1e-3);
    }

    #[test]
    fn the_centre_direction_term_has_a_gradient_that_spreads_collapsed_frames() {
        let targets = pair_targets(&TRUTH);
        let collapsed: Vec<f32> = (0..12).map(|i| 0.01 * (i % 3) as f32).collect();
        let raymap = Var::from_tensor(&raymap_with_centres(&collapsed)).expect("var");
        let loss = centre_direction_loss(raymap.as_tensor(), &targets).expect("loss");
        let grads = loss.backward().expect("backward");
        let grad = grads
            .get(raymap.as_tensor())
            .expect("gradient reaches the raymap");
        let direction_grad = grad
            .narrow(3, 0, 3)
            .and_then(|g| g.abs()?.sum_all())
            .expect("sum");
        assert_eq!(direction_grad.to_scalar::<f32>().expect("scalar"), 0.0);
        // the gradient is on the centres only, and a small step against it lowers the loss
        let step = (raymap.as_tensor() - (grad * 0.01).expect("scale")).expect("step");
        let after = centre_direction_loss(&step, &targets)
            .and_then(|l| l.to_scalar::<f32>())
            .expect("loss");
        let before = loss.to_scalar::<f32>().expect("scalar");
        assert!(after < before, "{after} !< {before}");
    }
}
