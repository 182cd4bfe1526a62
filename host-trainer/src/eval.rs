//! Evaluation: the deterministic policy tanh(mu) for whole episodes, through the one map from the
//! policy's [-1, 1] actions to the task's units (`bex_core::export::ActionMap`).
//!
//! This module runs episodes and reports returns; it never trains or writes files.
use crate::nn;
use crate::sac::Actor;
use crate::tasks::{Task, TaskError, TaskInfo};

pub use bex_core::export::ActionMap;

/// The map from the policy's `[-1, 1]` onto `info`'s action bounds (SB3's `unscale_action`).
pub fn action_map(info: &TaskInfo) -> ActionMap {
    ActionMap::from_bounds(&info.action_low, &info.action_high)
}

/// The returns of `episodes` deterministic episodes; episode `k` resets with `seed + k`.
pub fn evaluate(
    actor: &Actor,
    task: &mut Task,
    episodes: usize,
    seed: u64,
) -> Result<Vec<f64>, TaskError> {
    let map = action_map(task.info());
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
