//! Randomly initialised float networks, for tests, fuzzing seeds and benchmarks.
//!
//! Initialisation is torch's `nn.Linear` default (weights and biases uniform in
//! `+-1/sqrt(in_dim)`), drawn from the crate's [`Rng`] so a seed fixes the network.

use super::float::{FloatActor, FloatEnsemble, FloatLayer, FloatMlp};
use crate::rng::Rng;
use std::vec::Vec;

impl FloatLayer {
    /// A layer with torch's default initialisation.
    pub fn random(in_dim: usize, out_dim: usize, rng: &mut Rng) -> Self {
        let bound = 1.0 / libm::sqrtf(in_dim.max(1) as f32);
        let mut draw = || (2.0 * rng.uniform() - 1.0) * bound;
        let weights = (0..in_dim * out_dim).map(|_| draw()).collect();
        let bias = (0..out_dim).map(|_| draw()).collect();
        Self {
            in_dim,
            out_dim,
            weights,
            bias,
        }
    }
}

impl FloatMlp {
    /// An MLP with layer widths `widths[0] -> widths[1] -> ... -> widths[last]`.
    pub fn random(widths: &[usize], rng: &mut Rng) -> Self {
        Self {
            layers: widths
                .windows(2)
                .map(|w| FloatLayer::random(w[0], w[1], rng))
                .collect(),
        }
    }
}

impl FloatActor {
    /// An actor `obs_dim -> hidden... -> (action_dim, action_dim)`.
    pub fn random(obs_dim: usize, hidden: &[usize], action_dim: usize, rng: &mut Rng) -> Self {
        let widths: Vec<usize> = core::iter::once(obs_dim)
            .chain(hidden.iter().copied())
            .collect();
        let features = *widths.last().unwrap_or(&obs_dim);
        let trunk = FloatMlp::random(&widths, rng);
        Self {
            trunk,
            mean: FloatLayer::random(features, action_dim, rng),
            log_std: FloatLayer::random(features, action_dim, rng),
        }
    }
}

impl FloatEnsemble {
    /// `members` MLPs `obs_dim + action_dim -> hidden... -> obs_dim`.
    pub fn random(
        members: usize,
        obs_dim: usize,
        hidden: &[usize],
        action_dim: usize,
        rng: &mut Rng,
    ) -> Self {
        let widths: Vec<usize> = core::iter::once(obs_dim + action_dim)
            .chain(hidden.iter().copied())
            .chain(core::iter::once(obs_dim))
            .collect();
        Self {
            members: (0..members)
                .map(|_| FloatMlp::random(&widths, rng))
                .collect(),
        }
    }
}
