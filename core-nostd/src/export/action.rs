//! The map between the policy's `[-1, 1]` actions and a task's units, in one place.
//!
//! env action = `a * scale + bias`, with `scale = (high - low) / 2` and `bias = (high + low) / 2`
//! per dimension (Stable-Baselines3's `unscale_action`). The trainer's evaluation, the exporter
//! (which stores `scale` and `bias` in the weights file), the float policy file and firmware-sim's
//! float reference all use this type; the int8 controller applies the stored values itself.

use super::float::FloatActor;
use crate::weights::Model;
use serde::{Deserialize, Serialize};
use std::vec::Vec;

/// `env = a * scale + bias`, per action dimension.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ActionMap {
    /// Half the width of each action's range.
    pub scale: Vec<f32>,
    /// The middle of each action's range.
    pub bias: Vec<f32>,
}

impl ActionMap {
    /// The map onto the box `[low, high]` (a task's action bounds), computed in f64 and rounded
    /// to f32 once.
    pub fn from_bounds(low: &[f64], high: &[f64]) -> Self {
        let (scale, bias) = low
            .iter()
            .zip(high)
            .map(|(&low, &high)| (((high - low) / 2.0) as f32, ((high + low) / 2.0) as f32))
            .unzip();
        Self { scale, bias }
    }

    /// The map a weights file stores.
    pub fn of_model(model: &Model<'_>) -> Self {
        Self {
            scale: model.action_scale().iter().collect(),
            bias: model.action_bias().iter().collect(),
        }
    }

    /// Action dimensions.
    pub fn len(&self) -> usize {
        self.scale.len()
    }

    /// Whether the map has no dimensions.
    pub fn is_empty(&self) -> bool {
        self.scale.is_empty()
    }

    /// The task's action for policy action `a` in `[-1, 1]`.
    pub fn to_env(&self, a: &[f32]) -> Vec<f32> {
        a.iter()
            .zip(self.scale.iter().zip(&self.bias))
            .map(|(a, (s, b))| a * s + b)
            .collect()
    }

    /// The deterministic action of `actor` for `obs`, in task units: `tanh(mu) * scale + bias`.
    pub fn deterministic(&self, actor: &FloatActor, obs: &[f32]) -> Vec<f32> {
        let (mu, _log_std) = actor.forward(obs);
        let squashed: Vec<f32> = mu.iter().map(|m| m.tanh()).collect();
        self.to_env(&squashed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_unit_box_maps_onto_the_bounds() {
        let map = ActionMap::from_bounds(&[-3.0, 0.0], &[3.0, 1.0]);
        assert_eq!(map.to_env(&[-1.0, -1.0]), [-3.0, 0.0]);
        assert_eq!(map.to_env(&[1.0, 1.0]), [3.0, 1.0]);
        assert_eq!(map.to_env(&[0.0, 0.5]), [0.0, 0.75]);
    }
}
