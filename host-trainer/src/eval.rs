//! Evaluation: the deterministic policy tanh(mu) for whole episodes, and the map from the policy's
//! [-1, 1] actions to the task's units.
//!
//! This module runs episodes and reports returns; it never trains or writes files.
use crate::nn;
use crate::sac::Actor;
use crate::tasks::{Task, TaskError, TaskInfo};

/// env action = low + (a + 1) / 2 (high - low), per dimension (SB3's `unscale_action`).
#[derive(Clone, Debug)]
pub struct ActionMap {
    pub scale: Vec<f32>,
    pub bias: Vec<f32>,
}

impl ActionMap {
    pub fn new(info: &TaskInfo) -> Self {
        let (scale, bias) = info
            .action_low
            .iter()
            .zip(&info.action_high)
            .map(|(&low, &high)| (((high - low) / 2.0) as f32, ((high + low) / 2.0) as f32))
            .unzip();
        Self { scale, bias }
    }

    /// The task's action for policy action `a` in [-1, 1].
    pub fn to_env(&self, a: &[f32]) -> Vec<f32> {
        a.iter()
            .zip(self.scale.iter().zip(&self.bias))
            .map(|(a, (s, b))| a * s + b)
            .collect()
    }
}

/// The returns of `episodes` deterministic episodes; episode `k` resets with `seed + k`.
pub fn evaluate(
    actor: &Actor,
    task: &mut Task,
    episodes: usize,
    seed: u64,
) -> Result<Vec<f64>, TaskError> {
    let map = ActionMap::new(task.info());
    (0..episodes as u64)
        .map(|k| {
            let mut obs = f32s(&task.reset(Some(seed.wrapping_add(k))));
            let mut total = 0.0;
            loop {
                let step = task.step(&map.to_env(&actor.act_deterministic(&obs)))?;
                total += step.reward;
                if step.terminated || step.truncated {
                    return Ok(total);
                }
                obs = f32s(&step.obs);
            }
        })
        .collect()
}

/// An observation as the networks take it.
pub fn f32s(obs: &[f64]) -> Vec<f32> {
    obs.iter().map(|&v| v as f32).collect()
}

/// A seed for the `k`-th evaluation of a run, unrelated to the training streams.
pub fn eval_seed(run_seed: u64, k: u64) -> u64 {
    use rand::RngCore;
    nn::rng(run_seed, 0xE7A1 + k).next_u64()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn action_map_sends_the_unit_box_onto_the_bounds() {
        let info = TaskInfo {
            id: "test",
            obs_dim: 1,
            action_dim: 2,
            action_low: vec![-3.0, 0.0],
            action_high: vec![3.0, 1.0],
            dt: 0.01,
            max_episode_steps: 10,
            frame_skip: 1,
        };
        let map = ActionMap::new(&info);
        assert_eq!(map.to_env(&[-1.0, -1.0]), vec![-3.0, 0.0]);
        assert_eq!(map.to_env(&[1.0, 1.0]), vec![3.0, 1.0]);
        assert_eq!(map.to_env(&[0.0, 0.5]), vec![0.0, 0.75]);
    }
}
