//! Model-based value expansion (MVE, Feinberg et al. 2018) of SAC's critic targets, with the
//! paper's horizon H = 2 (section 3.2, after MBPO).
//!
//! Owns the target computation only: from each real transition (s, a, r, s') it imagines H model
//! steps from s' with policy actions, predicted rewards and the task's known termination function,
//! and returns the soft (entropy-regularised) target for Q(s, a) — plus, with TD-k, the imagined
//! pairs and their own targets, which SAC's critic loss then also regresses on
//! ([`crate::sac::Sac::update_with_target`]). It takes closures for the policy and the target
//! critics, and the model through the [`Dynamics`] trait, so it depends on none of SAC's types; it
//! must never update a network itself (the critic loss and its optimiser belong to SAC). Its random
//! draws (the rollout member, the transition noise) come from the caller's seeded generator.
//!
//! The soft value the expansion unrolls is SAC's: V(s) = Q(s, a) - alpha log pi(a|s) with a ~ pi,
//! and Q(s_k, a_k) = r_k + gamma (1 - done_{k+1}) V(s_{k+1}). So with s_0 = s':
//!
//! ```text
//! V_H = min(Q1', Q2')(s_H, a_H) - alpha log pi(a_H | s_H)
//! V_k = r_k - alpha log pi(a_k | s_k) + gamma (1 - done_{k+1}) V_{k+1}        k = H-1 .. 0
//! y   = r + gamma (1 - terminated) V_0                     (H = 0 is SAC's own target)
//! ```
//!
//! Choices the paper leaves open, each a field of [`MveConfig`] with its default and why:
//! which model drives the rollouts ([`RolloutModel`]), whether a member's transition is its mean or
//! a sample, whether the imagined pairs also train the critic (Feinberg's TD-k), and whether the
//! termination function masks the expansion. Discounting is SAC's gamma per step, model steps
//! included (Feinberg, eq. 3); the entropy bonus is taken at every imagined state, as the soft
//! value requires.
use rand::Rng as _;
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use crate::nn::Rng;

use crate::world_model::{Ensemble, WorldModelError};

/// Which model predicts each imagined transition.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RolloutModel {
    /// One member, drawn uniformly at random for every step of the rollout and used for the whole
    /// batch (paper, section 3.2: "a random model was selected"; DESIGN.md).
    RandomMemberPerStep,
    /// The mean of all members' predictions (removes the model noise the paper credits MVE's
    /// random member with, section 5; for ablations).
    EnsembleMean,
}

/// Hyper-parameters of the value expansion.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MveConfig {
    /// H, model steps imagined from s'. 2: paper, section 3.2 (the short horizon MBPO suggests).
    pub horizon: usize,
    /// Which model drives the rollouts. Random member per step: paper, section 3.2.
    pub rollout_model: RolloutModel,
    /// Sample each transition from the member's Gaussian instead of taking its mean. false:
    /// Feinberg et al. roll out a deterministic model; the paper does not say.
    pub sample_transitions: bool,
    /// Also regress Q on the imagined pairs (s_k, a_k), k < H, towards their own expanded targets
    /// (Feinberg's TD-k trick, section 3.1): SAC's critic loss becomes the mean over the real pair
    /// and the H imagined ones. true: the TD-k study of docs/results.md (HalfCheetah-v4, two
    /// seeds, higher on both); the paper describes only expanded targets for the real
    /// transitions, which is `--mve-td-k false`.
    pub td_k: bool,
    /// Stop the expansion at states the task's termination function marks as terminal. true:
    /// MBPO and Feinberg et al. use the known termination function; without it a fallen Hopper
    /// would keep collecting predicted reward.
    pub mask_termination: bool,
}

impl Default for MveConfig {
    fn default() -> Self {
        Self {
            horizon: 2,
            rollout_model: RolloutModel::RandomMemberPerStep,
            sample_transitions: false,
            td_k: true,
            mask_termination: true,
        }
    }
}

/// What the expansion needs from a model: a transition in raw units, by one member or by all.
pub trait Dynamics {
    /// M.
    fn members(&self) -> usize;
    /// Member `member`'s transition: `obs[B, D]`, `act[B, A]` to `(next_obs[B, D], reward[B, 1])`;
    /// with `sample`, drawn from the member's predictive Gaussian with noise from that generator.
    fn step(
        &self,
        obs: &Tensor,
        act: &Tensor,
        member: usize,
        sample: Option<&mut Rng>,
    ) -> Result<(Tensor, Tensor), WorldModelError>;
    /// The mean over members of their mean transitions.
    fn step_mean(&self, obs: &Tensor, act: &Tensor) -> Result<(Tensor, Tensor), WorldModelError>;
}

impl Dynamics for Ensemble {
    fn members(&self) -> usize {
        Ensemble::members(self)
    }
    fn step(
        &self,
        obs: &Tensor,
        act: &Tensor,
        member: usize,
        sample: Option<&mut Rng>,
    ) -> Result<(Tensor, Tensor), WorldModelError> {
        Ensemble::step(self, obs, act, member, sample)
    }
    fn step_mean(&self, obs: &Tensor, act: &Tensor) -> Result<(Tensor, Tensor), WorldModelError> {
        Ensemble::step_mean(self, obs, act)
    }
}

/// One imagined pair for TD-k: Q(obs, act) regresses to `target` where `mask` is 1.
#[derive(Debug)]
pub struct ImaginedPair {
    /// s_k, `[B, D]`.
    pub obs: Tensor,
    /// a_k ~ pi(s_k), `[B, A]`.
    pub act: Tensor,
    /// r_k + gamma (1 - done_{k+1}) V_{k+1}, `[B, 1]`.
    pub target: Tensor,
    /// 1 where s_k is reachable (no termination before it, the real one included), else 0; `[B, 1]`.
    pub mask: Tensor,
}

/// The expanded critic targets of one batch.
#[derive(Debug)]
pub struct ValueExpansion {
    /// Target for Q(s, a) of the real transitions, `[B, 1]`.
    pub target: Tensor,
    /// The imagined pairs k = 0..H-1 when `td_k` is on, else empty.
    pub imagined: Vec<ImaginedPair>,
}

/// Why a target could not be computed.
#[derive(Debug, thiserror::Error)]
pub enum MveError {
    /// A closure or input returned a tensor whose shape would broadcast silently into a wrong target.
    #[error("MVE: {what} has shape {got:?}, expected {expected:?}")]
    Shape {
        what: &'static str,
        got: Vec<i64>,
        expected: Vec<i64>,
    },
    #[error(transparent)]
    WorldModel(#[from] WorldModelError),
}

fn check_shape(what: &'static str, t: &Tensor, expected: &[i64]) -> Result<(), MveError> {
    if t.size() == expected {
        Ok(())
    } else {
        Err(MveError::Shape {
            what,
            got: t.size(),
            expected: expected.to_vec(),
        })
    }
}

/// The real transitions and the SAC quantities the expansion needs.
#[derive(Debug)]
pub struct RealTransitions<'a> {
    /// r, `[B, 1]`.
    pub rewards: &'a Tensor,
    /// s', `[B, D]`.
    pub next_obs: &'a Tensor,
    /// 1 where s' is terminal (time-limit truncation is not termination), `[B, 1]`.
    pub terminated: &'a Tensor,
    /// SAC's discount gamma.
    pub gamma: f64,
    /// SAC's current entropy temperature alpha.
    pub alpha: f64,
}

/// Soft MVE targets (module doc) for a batch of real transitions, computed without gradients.
///
/// `policy(obs[B, D]) -> (action[B, A], log_pi[B, 1])` samples the current actor,
/// `target_min_q(obs, act) -> [B, 1]` is min of the target critics, and
/// `terminated_fn(obs[B, D]) -> [B, 1]` is the task's known termination function (nonzero = done),
/// and `rng` draws the rollout members and, with `sample_transitions`, the transition noise.
#[allow(clippy::too_many_arguments)]
pub fn value_expansion_target(
    config: &MveConfig,
    model: &impl Dynamics,
    real: &RealTransitions<'_>,
    mut policy: impl FnMut(&Tensor) -> (Tensor, Tensor),
    mut target_min_q: impl FnMut(&Tensor, &Tensor) -> Tensor,
    mut terminated_fn: impl FnMut(&Tensor) -> Tensor,
    rng: &mut Rng,
) -> Result<ValueExpansion, MveError> {
    let _guard = tch::no_grad_guard();
    let batch = real.next_obs.size().first().copied().unwrap_or(0);
    let column = [batch, 1];
    check_shape("rewards", real.rewards, &column)?;
    check_shape("terminated", real.terminated, &column)?;
    let alive =
        |done: &Tensor| -> Tensor { 1.0 - done.to_kind(Kind::Float).ne(0.0).to_kind(Kind::Float) };
    let alpha = real.alpha;

    // Imagine H steps from s' (s_0), remembering each state, action, entropy bonus and reward.
    let mut states = vec![real.next_obs.shallow_clone()];
    let mut actions = Vec::with_capacity(config.horizon);
    let mut rewards = Vec::with_capacity(config.horizon);
    // alive[k] = 1 - done_k: whether s_k is a state the episode can be in, s' from the real flag.
    let mut alive_at: Vec<Tensor> = vec![alive(real.terminated)];
    let mut soft_bonus = Vec::with_capacity(config.horizon);
    for k in 0..config.horizon {
        let (action, log_pi) = policy(&states[k]);
        check_shape("the policy's log_pi", &log_pi, &column)?;
        let (next, reward) = match config.rollout_model {
            RolloutModel::RandomMemberPerStep => {
                let member = rng.random_range(0..model.members());
                let noise = config.sample_transitions.then_some(&mut *rng);
                model.step(&states[k], &action, member, noise)?
            }
            RolloutModel::EnsembleMean => model.step_mean(&states[k], &action)?,
        };
        check_shape("the model's reward", &reward, &column)?;
        let next_alive = if config.mask_termination {
            let done = terminated_fn(&next);
            check_shape("the termination function's output", &done, &column)?;
            alive(&done)
        } else {
            alive_at[k].ones_like()
        };
        soft_bonus.push(log_pi * -alpha);
        rewards.push(reward);
        actions.push(action);
        // Once terminated, stay terminated: a state after a terminal one is never reached.
        alive_at.push(&alive_at[k] * next_alive);
        states.push(next);
    }

    // V_H from the target critics, then back up through the imagined rewards.
    let (last_action, last_log_pi) = policy(&states[config.horizon]);
    let last_q = target_min_q(&states[config.horizon], &last_action);
    check_shape("the policy's log_pi", &last_log_pi, &column)?;
    check_shape("the target critic's min Q", &last_q, &column)?;
    let mut value = last_q - last_log_pi * alpha;
    let mut imagined = Vec::new();
    for k in (0..config.horizon).rev() {
        // alive_at[k + 1] / alive_at[k] is (1 - done_{k+1}) wherever s_k is itself reachable;
        // the product form keeps unreachable rows at zero either way.
        let q_target = &rewards[k] + &alive_at[k + 1] * &value * real.gamma;
        if config.td_k {
            imagined.push(ImaginedPair {
                obs: states[k].shallow_clone(),
                act: actions[k].shallow_clone(),
                target: q_target.shallow_clone(),
                mask: alive_at[k].shallow_clone(),
            });
        }
        value = q_target + &soft_bonus[k];
    }
    imagined.reverse();
    let target = real.rewards + &alive_at[0] * value * real.gamma;
    Ok(ValueExpansion { target, imagined })
}

/// A task's per-observation termination function (e.g. `Task::terminated_from_obs`) over a batch:
/// `obs[B, D]` to `[B, 1]` of 0.0 / 1.0 on `obs`'s device, the shape `value_expansion_target` wants.
pub fn terminated_batch(obs: &Tensor, terminated: impl Fn(&[f32]) -> bool) -> Tensor {
    let size = obs.size();
    let (batch, dim) = (size[0], size.get(1).copied().unwrap_or(1).max(1) as usize);
    let flat = obs
        .to_device(tch::Device::Cpu)
        .to_kind(Kind::Float)
        .contiguous()
        .view(-1);
    let mut values = vec![0f32; flat.numel()];
    let numel = values.len();
    flat.copy_data(&mut values, numel);
    let done: Vec<f32> = values
        .chunks(dim)
        .map(|row| f32::from(u8::from(terminated(row))))
        .collect();
    Tensor::from_slice(&done)
        .view([batch, 1])
        .to_device(obs.device())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cell::RefCell;
    use tch::Device;

    /// s' = s + a + offset * member, r = s (per row, first dimension), identical members when
    /// offset is 0; records which member each call used.
    struct FakeModel {
        members: usize,
        offset: f64,
        calls: RefCell<Vec<usize>>,
    }

    impl Dynamics for FakeModel {
        fn members(&self) -> usize {
            self.members
        }
        fn step(
            &self,
            obs: &Tensor,
            act: &Tensor,
            member: usize,
            _sample: Option<&mut Rng>,
        ) -> Result<(Tensor, Tensor), WorldModelError> {
            self.calls.borrow_mut().push(member);
            Ok((
                obs + act + self.offset * member as f64,
                obs.narrow(1, 0, 1).shallow_clone(),
            ))
        }
        fn step_mean(
            &self,
            obs: &Tensor,
            act: &Tensor,
        ) -> Result<(Tensor, Tensor), WorldModelError> {
            let mean_member = (self.members - 1) as f64 / 2.0;
            Ok((
                obs + act + self.offset * mean_member,
                obs.narrow(1, 0, 1).shallow_clone(),
            ))
        }
    }

    fn fake(offset: f64) -> FakeModel {
        FakeModel {
            members: 5,
            offset,
            calls: RefCell::new(Vec::new()),
        }
    }

    fn col(values: &[f32]) -> Tensor {
        Tensor::from_slice(values).view([values.len() as i64, 1])
    }

    /// a = 1 with log pi = -0.5 everywhere; Q'(s, a) = 10 s + a.
    fn policy(obs: &Tensor) -> (Tensor, Tensor) {
        (obs.ones_like(), obs.ones_like() * -0.5)
    }
    fn target_q(obs: &Tensor, act: &Tensor) -> Tensor {
        obs * 10.0 + act
    }
    fn never(obs: &Tensor) -> Tensor {
        obs.narrow(1, 0, 1).zeros_like()
    }

    fn expand(
        config: &MveConfig,
        model: &FakeModel,
        terminated: &[f32],
        done: impl FnMut(&Tensor) -> Tensor,
    ) -> ValueExpansion {
        let rewards = col(&[1.0, 1.0]);
        let next_obs = col(&[0.0, 0.0]);
        let terminated = col(terminated);
        let real = RealTransitions {
            rewards: &rewards,
            next_obs: &next_obs,
            terminated: &terminated,
            gamma: 0.5,
            alpha: 0.2,
        };
        let mut rng = crate::nn::rng(7, 0);
        value_expansion_target(config, model, &real, policy, target_q, done, &mut rng).unwrap()
    }

    fn values(t: &Tensor) -> Vec<f32> {
        Vec::<f32>::try_from(t.view(-1)).unwrap()
    }

    fn assert_close(got: &[f32], expected: &[f32]) {
        assert_eq!(got.len(), expected.len());
        for (g, e) in got.iter().zip(expected) {
            assert!((g - e).abs() < 1e-5, "got {got:?}, expected {expected:?}");
        }
    }

    // By hand, gamma 0.5, alpha 0.2 (so -alpha log pi = 0.1), r = 1, s' = 0:
    // s_0 = 0, r_0 = 0; s_1 = 1, r_1 = 1; s_2 = 2, V_2 = Q'(2, 1) + 0.1 = 21.1;
    // V_1 = 1 + 0.1 + 0.5 * 21.1 = 11.65; V_0 = 0 + 0.1 + 0.5 * 11.65 = 5.925; y = 1 + 0.5 * 5.925.
    #[test]
    fn two_step_expansion_matches_the_hand_computed_soft_target() {
        let plain = MveConfig {
            td_k: false,
            ..MveConfig::default()
        };
        let out = expand(&plain, &fake(0.0), &[0.0, 1.0], never);
        // The second row's s' is terminal: its target is r alone; without TD-k no imagined pairs.
        assert_close(&values(&out.target), &[3.9625, 1.0]);
        assert!(out.imagined.is_empty());
    }

    #[test]
    fn zero_horizon_is_the_plain_sac_target() {
        let config = MveConfig {
            horizon: 0,
            ..MveConfig::default()
        };
        let out = expand(&config, &fake(0.0), &[0.0, 0.0], never);
        // y = r + gamma (Q'(s', a') - alpha log pi) = 1 + 0.5 * (1 + 0.1).
        assert_close(&values(&out.target), &[1.55, 1.55]);
    }

    #[test]
    fn known_termination_stops_the_expansion() {
        // s_2 = 2 is terminal: V_1 = 1 + 0.1, V_0 = 0.1 + 0.5 * 1.1 = 0.65, y = 1 + 0.325.
        let done = |obs: &Tensor| obs.narrow(1, 0, 1).ge(1.5).to_kind(Kind::Float);
        let out = expand(&MveConfig::default(), &fake(0.0), &[0.0, 0.0], done);
        assert_close(&values(&out.target), &[1.325, 1.325]);
        let unmasked = MveConfig {
            mask_termination: false,
            ..MveConfig::default()
        };
        let out = expand(&unmasked, &fake(0.0), &[0.0, 0.0], done);
        assert_close(&values(&out.target), &[3.9625, 3.9625]);
    }

    #[test]
    fn td_k_returns_each_imagined_pair_with_its_own_target() {
        let config = MveConfig {
            td_k: true,
            ..MveConfig::default()
        };
        let out = expand(&config, &fake(0.0), &[0.0, 1.0], never);
        assert_eq!(out.imagined.len(), 2);
        // Q(s_0, a_0) -> r_0 + gamma V_1 = 0 + 0.5 * 11.65; Q(s_1, a_1) -> 1 + 0.5 * 21.1.
        assert_close(&values(&out.imagined[0].target)[..1], &[5.825]);
        assert_close(&values(&out.imagined[1].target)[..1], &[11.55]);
        assert_close(&values(&out.imagined[0].obs), &[0.0, 0.0]);
        assert_close(&values(&out.imagined[1].obs), &[1.0, 1.0]);
        // The real-terminal row imagines from a terminal state: masked out.
        assert_close(&values(&out.imagined[0].mask), &[1.0, 0.0]);
        assert_close(&values(&out.imagined[1].mask), &[1.0, 0.0]);
    }

    #[test]
    fn one_random_member_drives_each_step_for_the_whole_batch() {
        let model = fake(100.0);
        let config = MveConfig {
            horizon: 1,
            ..MveConfig::default()
        };
        let mut seen = [0usize; 5];
        for seed in 0..200 {
            model.calls.borrow_mut().clear();
            let rewards = col(&[0.0, 0.0, 0.0]);
            let next_obs = col(&[0.0, 0.0, 0.0]);
            let terminated = col(&[0.0, 0.0, 0.0]);
            let real = RealTransitions {
                rewards: &rewards,
                next_obs: &next_obs,
                terminated: &terminated,
                gamma: 1.0,
                alpha: 0.0,
            };
            let mut rng = crate::nn::rng(seed, 0);
            let out =
                value_expansion_target(&config, &model, &real, policy, target_q, never, &mut rng)
                    .unwrap();
            let calls = model.calls.borrow();
            assert_eq!(calls.len(), 1, "one model call per step");
            seen[calls[0]] += 1;
            // y = r_0 + Q'(s_1, 1) with s_1 = 1 + 100 m, identical across the batch.
            let expected = 10.0 * (1.0 + 100.0 * calls[0] as f32) + 1.0;
            assert_close(&values(&out.target), &[expected; 3]);
        }
        assert!(
            seen.iter().all(|&n| n > 20),
            "members not uniform: {seen:?}"
        );
    }

    #[test]
    fn ensemble_mean_rollouts_use_every_member() {
        let config = MveConfig {
            horizon: 1,
            rollout_model: RolloutModel::EnsembleMean,
            ..MveConfig::default()
        };
        let model = fake(100.0);
        let out = expand(&config, &model, &[0.0, 0.0], never);
        assert!(model.calls.borrow().is_empty());
        // s_1 = 0 + 1 + 100 * 2; y = 1 + 0.5 * (0 + 0.1 + 0.5 * (10 * 201 + 1 + 0.1)).
        let expected = 1.0 + 0.5 * (0.1 + 0.5 * (2011.1));
        assert_close(&values(&out.target), &[expected, expected]);
    }

    #[test]
    fn per_observation_termination_is_lifted_to_a_batch_column() {
        let obs = Tensor::from_slice(&[0.0f32, 1.0, 2.0, 3.0, 4.0, 5.0]).view([3, 2]);
        let done = terminated_batch(&obs, |row| row[1] > 2.0);
        assert_eq!(done.size(), vec![3, 1]);
        assert_eq!(values(&done), vec![0.0, 1.0, 1.0]);
    }

    #[test]
    fn real_ensemble_expansion_has_the_batch_shape() {
        let ensemble = Ensemble::new(
            3,
            2,
            &crate::world_model::WorldModelConfig {
                hidden: vec![8],
                ..Default::default()
            },
            &mut crate::nn::rng(0, 0),
            Device::Cpu,
        )
        .unwrap();
        let rewards = Tensor::zeros([4, 1], (Kind::Float, Device::Cpu));
        let next_obs = Tensor::zeros([4, 3], (Kind::Float, Device::Cpu));
        let real = RealTransitions {
            rewards: &rewards,
            next_obs: &next_obs,
            terminated: &rewards,
            gamma: 0.99,
            alpha: 0.1,
        };
        let policy = |obs: &Tensor| (obs.narrow(1, 0, 2).tanh(), obs.narrow(1, 0, 1) * 0.0);
        let q = |obs: &Tensor, _: &Tensor| obs.sum_dim_intlist(1, true, Kind::Float);
        let out = value_expansion_target(
            &MveConfig::default(),
            &ensemble,
            &real,
            policy,
            q,
            never,
            &mut crate::nn::rng(1, 0),
        )
        .unwrap();
        assert_eq!(out.target.size(), vec![4, 1]);
        assert!(bool::try_from(out.target.isfinite().all()).unwrap());

        // A termination function returning [B, D] instead of [B, 1] is an error, not a broadcast.
        let wide = |obs: &Tensor| obs.zeros_like();
        let err = value_expansion_target(
            &MveConfig::default(),
            &ensemble,
            &real,
            policy,
            q,
            wide,
            &mut crate::nn::rng(1, 0),
        )
        .unwrap_err();
        assert!(err.to_string().contains("termination function"), "{err}");
    }
}
