//! AdamW of our own: candle_nn's keeps its moments private, so they could
//! not be checkpointed and a resumed run would not continue exactly.

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};

use super::config::OptimizerConfig;
use super::TrainError;

/// One trainable parameter with its moments.
#[derive(Debug)]
pub struct ParamState {
    pub name: String,
    pub var: Var,
    /// First moment (same shape as the parameter).
    pub m: Tensor,
    /// Second moment.
    pub v: Tensor,
    /// Whether weight decay applies (rank >= 2: weights, not biases/norms).
    pub decay: bool,
}

/// AdamW (Loshchilov & Hutter) with decoupled weight decay and optional
/// global gradient-norm clipping. Parameters are kept sorted by name, so
/// updates run in a fixed order.
#[derive(Debug)]
pub struct AdamW {
    pub params: Vec<ParamState>,
    /// Number of updates applied so far (the bias-correction exponent).
    pub step: u64,
    pub config: OptimizerConfig,
}

/// What one update did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UpdateStats {
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    pub lr: f64,
}

impl AdamW {
    /// Fresh optimizer state (zero moments) for `vars` (any order).
    pub fn new(mut vars: Vec<(String, Var)>, config: OptimizerConfig) -> Result<Self, TrainError> {
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let params = vars
            .into_iter()
            .map(|(name, var)| {
                let m = var.as_tensor().zeros_like()?;
                let v = var.as_tensor().zeros_like()?;
                let decay = var.as_tensor().rank() >= 2;
                Ok(ParamState {
                    name,
                    var,
                    m,
                    v,
                    decay,
                })
            })
            .collect::<Result<Vec<_>, TrainError>>()?;
        Ok(Self {
            params,
            step: 0,
            config,
        })
    }

    /// Gradients per parameter in `params` order; a parameter the loss does
    /// not reach gets zeros (its moments then only decay).
    pub fn collect_grads(&self, grads: &GradStore) -> Result<Vec<Tensor>, TrainError> {
        self.params
            .iter()
            .map(|p| match grads.get(p.var.as_tensor()) {
                Some(g) => Ok(g.detach()),
                None => Ok(p.var.as_tensor().zeros_like()?),
            })
            .collect()
    }

    /// Applies one update with learning rate `lr` from `grads` (in `params`
    /// order, as from [`AdamW::collect_grads`]).
    pub fn update(&mut self, grads: &[Tensor], lr: f64) -> Result<UpdateStats, TrainError> {
        if grads.len() != self.params.len() {
            return Err(TrainError::Optimizer(format!(
                "{} gradients for {} parameters",
                grads.len(),
                self.params.len()
            )));
        }
        let mut squared = 0f64;
        for g in grads {
            squared += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        }
        let grad_norm = squared.sqrt();
        if !grad_norm.is_finite() {
            return Err(TrainError::Optimizer(format!(
                "gradient norm is {grad_norm} at step {}",
                self.step
            )));
        }
        let cfg = &self.config;
        let clip = if cfg.max_grad_norm > 0.0 && grad_norm > cfg.max_grad_norm {
            cfg.max_grad_norm / grad_norm
        } else {
            1.0
        };
        self.step += 1;
        let t = self.step as i32;
        let bias1 = 1.0 - cfg.beta1.powi(t);
        let bias2 = 1.0 - cfg.beta2.powi(t);
        for (param, grad) in self.params.iter_mut().zip(grads) {
            let grad = if clip != 1.0 {
                (grad * clip)?
            } else {
                grad.clone()
            };
            let m = ((&param.m * cfg.beta1)? + (&grad * (1.0 - cfg.beta1))?)?;
            let v = ((&param.v * cfg.beta2)? + (grad.sqr()? * (1.0 - cfg.beta2))?)?;
            let m_hat = (&m / bias1)?;
            let v_hat = (&v / bias2)?;
            let step = (m_hat / (v_hat.sqrt()? + cfg.eps)?)?;
            let theta = param.var.as_tensor();
            let decayed = if param.decay && cfg.weight_decay > 0.0 {
                (theta * (1.0 - lr * cfg.weight_decay))?
            } else {
                theta.clone()
            };
            let updated = (decayed - (step * lr)?)?;
            param.var.set(&updated.detach())?;
            param.m = m.detach();
            param.v = v.detach();
        }
        Ok(UpdateStats { grad_norm, lr })
    }
}
