//! The float networks the trainer hands over, and their f32 reference forward passes.
//!
//! These are the definitions the quantizer reads and the accuracy tests compare against; they
//! mirror the trainer's torch modules exactly (`weights` is `torch.nn.Linear.weight`, `[out][in]`).

/// One fully connected layer, `y = W x + b`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FloatLayer {
    /// Input width.
    pub in_dim: usize,
    /// Output width.
    pub out_dim: usize,
    /// Row-major `[out_dim][in_dim]` (= torch `Linear.weight`).
    pub weights: Vec<f32>,
    /// `[out_dim]`.
    pub bias: Vec<f32>,
}

impl FloatLayer {
    /// `W x + b`. `x` must have `in_dim` values (shorter inputs are read as zero-padded).
    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        (0..self.out_dim)
            .map(|o| {
                let row = &self.weights[o * self.in_dim..][..self.in_dim];
                row.iter().zip(x).map(|(w, x)| w * x).sum::<f32>() + self.bias[o]
            })
            .collect()
    }

    /// Checks `weights` and `bias` have the sizes the dims imply and hold finite values.
    pub(crate) fn check(&self, what: &'static str) -> Result<(), super::BuildError> {
        if self.in_dim == 0
            || self.out_dim == 0
            || self.weights.len() != self.in_dim * self.out_dim
            || self.bias.len() != self.out_dim
        {
            return Err(super::BuildError::Shape { what });
        }
        if !self.weights.iter().chain(&self.bias).all(|x| x.is_finite()) {
            return Err(super::BuildError::NonFinite { what });
        }
        Ok(())
    }
}

/// A multilayer perceptron: ReLU between layers, none after the last.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FloatMlp {
    /// The layers, input first.
    pub layers: Vec<FloatLayer>,
}

impl FloatMlp {
    /// The output of the last layer (no activation after it).
    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        self.forward_trace(x).pop().unwrap_or_else(|| x.to_vec())
    }

    /// Every layer's output (post-ReLU for hidden layers, raw for the last).
    pub fn forward_trace(&self, x: &[f32]) -> Vec<Vec<f32>> {
        let mut outs: Vec<Vec<f32>> = Vec::with_capacity(self.layers.len());
        for (i, layer) in self.layers.iter().enumerate() {
            let input = outs.last().map_or(x, |v| v.as_slice());
            let mut y = layer.forward(input);
            if i + 1 < self.layers.len() {
                relu(&mut y);
            }
            outs.push(y);
        }
        outs
    }
}

/// The SAC actor: a ReLU trunk and two linear heads.
///
/// Input is the raw observation (SB3 does not normalise); the deterministic action is
/// `tanh(mean) * action_scale + action_bias`; `log_std` is clamped to `[-20, 2]` (SB3).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FloatActor {
    /// Hidden layers, ReLU after every one.
    pub trunk: FloatMlp,
    /// Head for the Gaussian mean `mu` (pre-tanh).
    pub mean: FloatLayer,
    /// Head for `log sigma` (clamped afterwards).
    pub log_std: FloatLayer,
}

use crate::{LOG_STD_MAX, LOG_STD_MIN};
use std::vec::Vec;

impl FloatActor {
    /// `(mu, log_std)` for one raw observation; `log_std` is clamped to `[LOG_STD_MIN, LOG_STD_MAX]`.
    pub fn forward(&self, obs: &[f32]) -> (Vec<f32>, Vec<f32>) {
        let features = self.features(obs);
        let mu = self.mean.forward(&features);
        let mut log_std = self.log_std.forward(&features);
        for v in &mut log_std {
            *v = v.clamp(LOG_STD_MIN, LOG_STD_MAX);
        }
        (mu, log_std)
    }

    /// The trunk's output (after its last ReLU); the observation itself for an empty trunk.
    pub fn features(&self, obs: &[f32]) -> Vec<f32> {
        let mut x = obs.to_vec();
        for layer in &self.trunk.layers {
            x = layer.forward(&x);
            relu(&mut x);
        }
        x
    }

    /// Input width (the observation dimension).
    pub fn obs_dim(&self) -> usize {
        self.trunk
            .layers
            .first()
            .map_or(self.mean.in_dim, |l| l.in_dim)
    }
}

/// The world-model ensemble: `M` members of the same shape.
///
/// Member input is `concat((s - obs_mean) / obs_std, a)` with `a` in `[-1, 1]`; output is the
/// normalised state delta (the `D` state values only; the reward head is not exported).
#[derive(Clone, Debug, PartialEq)]
pub struct FloatEnsemble {
    /// The members.
    pub members: Vec<FloatMlp>,
}

impl FloatEnsemble {
    /// Every member's predicted normalised delta for one (normalised state, action) input.
    pub fn forward(&self, input: &[f32]) -> Vec<Vec<f32>> {
        self.members.iter().map(|m| m.forward(input)).collect()
    }
}

pub(crate) fn relu(x: &mut [f32]) {
    for v in x {
        *v = v.max(0.0);
    }
}
