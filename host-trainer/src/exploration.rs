//! Bounded exploration (BE, the paper's section 3) and Q-value-and-uncertainty selection (QU, after
//! Yao et al. 2021) for the training loop.
//!
//! Owns the tensor-to-slice bridge: from the actor's candidates a_n = tanh(mu + sigma eps_n) it gets
//! every member's normalised delta for (s, a_n) in one batched ensemble pass, then hands plain slices
//! to `bex_core::select` — the uncertainty u_n (paper, eq. 2), the Gibbs distribution, the S draws
//! and the closest-to-mean rule (or the authors' rule, or the QU argmax). It must never implement
//! any part of the selection rule itself: that exists once, in core-nostd, so the robot and the
//! trainer cannot disagree. It never draws candidates either (the actor does) and is not used in
//! evaluation, which executes tanh(mu).
//!
//! Each choice also reports what tells a reader whether the uncertainty acted at all ([`Choice`]):
//! the executed candidate's rank in u, whether the decision differs from the same rule with the
//! uncertainty taken away (the same S draws under uniform probabilities for BE, argmax Q for QU),
//! and the executed action's distance to tanh(mu) next to a plain policy sample's.
use bex_core::select::{self, SelectError, SelectionParams, SelectionRule};
use bex_core::{Normalisation, Rng};
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::world_model::{Ensemble, WorldModelError};

/// Hyper-parameters of QU selection.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct QuConfig {
    /// beta, the weight of the uncertainty in argmax_n [Q~_n + beta u~_n]. 1: neither the paper
    /// nor the authors' library (`threshold`, a required argument there) publishes a value.
    pub beta: f32,
    /// How Q and u are each normalised over the candidates before they are added. z-score: ours.
    /// Raw Q (return units) against raw u (squared normalised-delta units) makes any beta near 1
    /// argmax Q; z-scored, beta = 1 weighs one standard deviation of each alike.
    pub normalisation: Normalisation,
}

impl Default for QuConfig {
    fn default() -> Self {
        Self {
            beta: 1.0,
            normalisation: Normalisation::ZScore,
        }
    }
}

/// Why a candidate could not be chosen.
#[derive(Debug, thiserror::Error)]
pub enum ExplorationError {
    #[error("{what} has shape {got:?}, expected {expected:?}")]
    Shape {
        what: &'static str,
        got: Vec<i64>,
        expected: Vec<i64>,
    },
    #[error("the selection rule rejected its input: {0}")]
    Select(#[from] SelectError),
    #[error(transparent)]
    WorldModel(#[from] WorldModelError),
    #[error(transparent)]
    Torch(#[from] tch::TchError),
}

/// The executed candidate and what the ensemble thought of the candidates (for the metrics).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Choice {
    /// Row of the candidates tensor to execute.
    pub index: usize,
    /// u of the executed candidate.
    pub chosen_uncertainty: f32,
    /// Mean of u over the N candidates: the ensemble's disagreement at the visited state.
    pub mean_uncertainty: f32,
    /// Largest u over the N candidates.
    pub max_uncertainty: f32,
    /// Fraction of the other candidates whose u is below the executed one's (ties count half):
    /// 0.5 on average when u plays no part, 1 when the most uncertain is always executed.
    pub percentile: f32,
    /// Whether the uncertainty changed the decision: the executed candidate differs from the one
    /// the same rule picks with u constant (BE: the same S draws under uniform probabilities;
    /// the authors' rule: the same draw without the u term; QU: argmax Q).
    pub changed: bool,
    /// Euclidean distance of the executed action to tanh(mu), in the [-1, 1] action space.
    pub executed_distance: f32,
    /// The same distance for a plain policy sample (candidate 0: the candidates are i.i.d. draws).
    pub policy_distance: f32,
}

/// Preallocated slices for one selection per environment step.
#[derive(Debug)]
pub struct Explorer {
    params: SelectionParams,
    members: usize,
    obs_dim: usize,
    action_dim: usize,
    predictions: Vec<f32>,
    uncertainty: Vec<f32>,
    candidates: Vec<f32>,
    mean: Vec<f32>,
    log_pi: Vec<f32>,
    q: Vec<f32>,
    scratch: Vec<f32>,
    /// All zeros: the uncertainty of the counterfactual "u plays no part" choice.
    constant: Vec<f32>,
}

impl Explorer {
    /// Buffers for `params.candidates` candidates of `ensemble`'s dimensions.
    pub fn new(params: SelectionParams, ensemble: &Ensemble) -> Result<Self, ExplorationError> {
        params.validate()?;
        let (members, obs_dim, action_dim) = (
            ensemble.members(),
            ensemble.obs_dim(),
            ensemble.action_dim(),
        );
        let n = usize::from(params.candidates);
        Ok(Self {
            params,
            members,
            obs_dim,
            action_dim,
            predictions: vec![0.0; members * n * obs_dim],
            uncertainty: vec![0.0; n],
            candidates: vec![0.0; n * action_dim],
            mean: vec![0.0; action_dim],
            log_pi: vec![0.0; n],
            q: vec![0.0; n],
            scratch: vec![0.0; n],
            constant: vec![0.0; n],
        })
    }

    pub fn params(&self) -> &SelectionParams {
        &self.params
    }

    /// The u_n of the latest selection, one per candidate.
    pub fn uncertainty(&self) -> &[f32] {
        &self.uncertainty
    }

    /// Bounded exploration: `obs[D]` (or `[1, D]`), `candidates[N, A]` in [-1, 1], `mean[A]` = tanh(mu) and
    /// `log_pi[N]` (read by the authors' rule only) to the index of the candidate to execute, by
    /// `params.rule`.
    pub fn bounded(
        &mut self,
        ensemble: &Ensemble,
        obs: &Tensor,
        candidates: &Tensor,
        mean: &Tensor,
        log_pi: &Tensor,
        rng: &mut Rng,
    ) -> Result<Choice, ExplorationError> {
        self.compute_uncertainty(ensemble, obs, candidates)?;
        copy_into("mean", mean, &[self.action_dim as i64], &mut self.mean)?;
        if self.params.rule == SelectionRule::Authors {
            let n = self.uncertainty.len() as i64;
            copy_into("log_pi", log_pi, &[n], &mut self.log_pi)?;
        }
        // The counterfactual runs on a copy of the generator, so it sees the very draws the real
        // choice consumes next (each draw takes the same number of uniforms whatever the
        // probabilities: one by inverse CDF, N by the Gumbel race).
        let without_u = self.select_bounded(false, &mut rng.clone())?;
        let index = self.select_bounded(true, rng)?;
        Ok(self.choice(index, without_u))
    }

    /// The configured bounded rule on the latest uncertainties, or on constant ones.
    fn select_bounded(&mut self, with_u: bool, rng: &mut Rng) -> Result<usize, SelectError> {
        let u = if with_u {
            &self.uncertainty
        } else {
            &self.constant
        };
        match self.params.rule {
            SelectionRule::Paper => select::bounded(
                &self.candidates,
                self.action_dim,
                &self.mean,
                u,
                &self.params,
                rng,
                &mut self.scratch,
            ),
            SelectionRule::Authors => select::authors(
                &self.log_pi,
                u,
                self.params.mix,
                self.params.sampler,
                rng,
                &mut self.scratch,
            ),
        }
    }

    /// QU: `obs[D]`, `candidates[N, A]`, `mean[A]` = tanh(mu) (for the diagnostics) and the
    /// critics' `min_q[N]` = min(Q1, Q2)(s, a_n) to argmax_n [Q~_n + beta u~_n].
    pub fn q_uncertainty(
        &mut self,
        ensemble: &Ensemble,
        obs: &Tensor,
        candidates: &Tensor,
        mean: &Tensor,
        min_q: &Tensor,
        config: &QuConfig,
    ) -> Result<Choice, ExplorationError> {
        self.compute_uncertainty(ensemble, obs, candidates)?;
        copy_into("mean", mean, &[self.action_dim as i64], &mut self.mean)?;
        let n = self.uncertainty.len() as i64;
        copy_into("min_q", min_q, &[n], &mut self.q)?;
        let norm = config.normalisation;
        let index = select::q_uncertainty(&self.q, &self.uncertainty, config.beta, norm)?;
        let argmax_q = select::q_uncertainty(&self.q, &self.uncertainty, 0.0, norm)?;
        Ok(self.choice(index, argmax_q))
    }

    /// Steps 1-2 of Figure 3: every member's normalised delta for (s, a_n), `[M, N, D]` in one
    /// batched pass, then u_n = sum_d Var_m (paper, eq. 2) in core-nostd.
    fn compute_uncertainty(
        &mut self,
        ensemble: &Ensemble,
        obs: &Tensor,
        candidates: &Tensor,
    ) -> Result<(), ExplorationError> {
        let (d, a) = (self.obs_dim as i64, self.action_dim as i64);
        let n = i64::from(self.params.candidates);
        // One observation, as `[D]` or as a batch of one `[1, D]`.
        let obs = if obs.size() == [1, d] {
            obs.view([d])
        } else {
            obs.shallow_clone()
        };
        check_shape("obs", &obs, &[d])?;
        copy_into("candidates", candidates, &[n, a], &mut self.candidates)?;
        let predictions = ensemble
            .predict_delta_normalised(&obs.view([1, d]).expand([n, d], false), candidates)?;
        copy_into(
            "predictions",
            &predictions,
            &[self.members as i64, n, d],
            &mut self.predictions,
        )?;
        select::uncertainty(
            &self.predictions,
            self.members,
            n as usize,
            self.obs_dim,
            &mut self.uncertainty,
        )?;
        Ok(())
    }

    /// The executed `index` and its diagnostics; `without_u` is the choice with u taken away.
    fn choice(&self, index: usize, without_u: usize) -> Choice {
        let u = &self.uncertainty;
        let chosen = u[index];
        let (below, ties) = u.iter().enumerate().filter(|&(i, _)| i != index).fold(
            (0usize, 0usize),
            |(below, ties), (_, &x)| {
                (
                    below + usize::from(x < chosen),
                    ties + usize::from(x == chosen),
                )
            },
        );
        let others = (u.len() - 1).max(1) as f32;
        let a = self.action_dim;
        // Step 5's own criterion, as a Euclidean distance.
        let distance = |n: usize| {
            select::closest_to_mean_distance(&self.candidates[n * a..][..a], &self.mean).sqrt()
        };
        Choice {
            index,
            chosen_uncertainty: chosen,
            mean_uncertainty: u.iter().sum::<f32>() / u.len() as f32,
            max_uncertainty: u.iter().copied().fold(f32::NEG_INFINITY, f32::max),
            percentile: (below as f32 + 0.5 * ties as f32) / others,
            changed: index != without_u,
            executed_distance: distance(index),
            policy_distance: distance(0),
        }
    }
}

fn check_shape(what: &'static str, t: &Tensor, expected: &[i64]) -> Result<(), ExplorationError> {
    if t.size() == expected {
        Ok(())
    } else {
        Err(ExplorationError::Shape {
            what,
            got: t.size(),
            expected: expected.to_vec(),
        })
    }
}

/// Copies a tensor of shape `expected` into `out` without allocating on the CPU path.
fn copy_into(
    what: &'static str,
    t: &Tensor,
    expected: &[i64],
    out: &mut [f32],
) -> Result<(), ExplorationError> {
    check_shape(what, t, expected)?;
    let t = t.to_device(Device::Cpu).to_kind(Kind::Float).contiguous();
    t.f_copy_data(out, out.len())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world_model::WorldModelConfig;
    use bex_core::{Normalisation, Sampler};

    const D: i64 = 4;
    const A: i64 = 2;
    const N: i64 = 16;

    fn setup(seed: i64) -> (Ensemble, Tensor, Tensor, Tensor, Tensor) {
        tch::manual_seed(seed);
        let config = WorldModelConfig {
            hidden: vec![16, 16],
            ..WorldModelConfig::default()
        };
        let ensemble = Ensemble::new(
            D as usize,
            A as usize,
            &config,
            &mut crate::nn::rng(seed as u64, 0),
            Device::Cpu,
        )
        .unwrap();
        let opts = (Kind::Float, Device::Cpu);
        let obs = Tensor::randn([D], opts);
        let mu = Tensor::randn([A], opts) * 0.3;
        let candidates = (&mu + Tensor::randn([N, A], opts) * 0.5).tanh();
        let log_pi = Tensor::randn([N], opts);
        (ensemble, obs, candidates, mu.tanh(), log_pi)
    }

    fn params(draws: u16, temperature: f32, rule: SelectionRule) -> SelectionParams {
        SelectionParams {
            candidates: N as u16,
            draws,
            temperature,
            normalisation: Normalisation::MinMax,
            rule,
            mix: 0.5,
            sampler: Sampler::InverseCdf,
        }
    }

    fn flat(t: &Tensor) -> Vec<f32> {
        Vec::<f32>::try_from(t.contiguous().view(-1)).unwrap()
    }

    /// The core functions called directly on the ensemble's predictions, as the robot would.
    fn direct_uncertainty(ensemble: &Ensemble, obs: &Tensor, candidates: &Tensor) -> Vec<f32> {
        let predictions = ensemble
            .predict_delta_normalised(&obs.view([1, D]).expand([N, D], false), candidates)
            .unwrap();
        let mut u = vec![0.0; N as usize];
        select::uncertainty(
            &flat(&predictions),
            ensemble.members(),
            N as usize,
            D as usize,
            &mut u,
        )
        .unwrap();
        u
    }

    #[test]
    fn trainer_path_agrees_with_direct_core_calls_for_every_rule() {
        for seed in 0..5 {
            let (ensemble, obs, candidates, mean, log_pi) = setup(seed);
            let u = direct_uncertainty(&ensemble, &obs, &candidates);
            let mut scratch = vec![0.0; N as usize];
            let rules = [SelectionRule::Paper, SelectionRule::Authors];
            let samplers = [Sampler::InverseCdf, Sampler::Gumbel];
            for (rule, sampler) in rules.into_iter().flat_map(|r| samplers.map(|s| (r, s))) {
                let p = SelectionParams {
                    sampler,
                    ..params(5, 1.0, rule)
                };
                let mut explorer = Explorer::new(p, &ensemble).unwrap();
                let mut rng = Rng::new(seed as u64);
                let choice = explorer
                    .bounded(&ensemble, &obs, &candidates, &mean, &log_pi, &mut rng)
                    .unwrap();
                assert_eq!(explorer.uncertainty(), u.as_slice());
                let mut rng = Rng::new(seed as u64);
                let direct = match rule {
                    SelectionRule::Paper => select::bounded(
                        &flat(&candidates),
                        A as usize,
                        &flat(&mean),
                        &u,
                        &p,
                        &mut rng,
                        &mut scratch,
                    ),
                    SelectionRule::Authors => select::authors(
                        &flat(&log_pi),
                        &u,
                        p.mix,
                        p.sampler,
                        &mut rng,
                        &mut scratch,
                    ),
                }
                .unwrap();
                assert_eq!(
                    choice.index, direct,
                    "seed {seed}, rule {rule:?}, {sampler:?}"
                );
                assert_eq!(choice.chosen_uncertainty, u[direct]);
            }
            let min_q = Tensor::randn([N], (Kind::Float, Device::Cpu));
            let mut explorer =
                Explorer::new(params(5, 1.0, SelectionRule::Paper), &ensemble).unwrap();
            let choice = explorer
                .q_uncertainty(
                    &ensemble,
                    &obs,
                    &candidates,
                    &mean,
                    &min_q,
                    &QuConfig {
                        beta: 0.7,
                        ..QuConfig::default()
                    },
                )
                .unwrap();
            let direct =
                select::q_uncertainty(&flat(&min_q), &u, 0.7, Normalisation::ZScore).unwrap();
            assert_eq!(choice.index, direct, "seed {seed}, QU");
        }
    }

    #[test]
    fn near_zero_temperature_executes_the_most_uncertain_candidate() {
        let (ensemble, obs, candidates, mean, log_pi) = setup(11);
        let mut explorer = Explorer::new(params(5, 1e-4, SelectionRule::Paper), &ensemble).unwrap();
        let mut rng = Rng::new(3);
        for _ in 0..20 {
            let choice = explorer
                .bounded(&ensemble, &obs, &candidates, &mean, &log_pi, &mut rng)
                .unwrap();
            assert_eq!(choice.chosen_uncertainty, choice.max_uncertainty);
        }
    }

    #[test]
    fn large_s_converges_to_the_candidate_closest_to_the_mean() {
        let (ensemble, obs, candidates, mean, log_pi) = setup(12);
        let closest = (&candidates - &mean)
            .square()
            .sum_dim_intlist(1, false, Kind::Float)
            .argmin(0, false);
        let closest = closest.int64_value(&[]) as usize;
        let mut explorer =
            Explorer::new(params(2000, 1.0, SelectionRule::Paper), &ensemble).unwrap();
        let choice = explorer
            .bounded(
                &ensemble,
                &obs,
                &candidates,
                &mean,
                &log_pi,
                &mut Rng::new(5),
            )
            .unwrap();
        assert_eq!(choice.index, closest);
    }

    #[test]
    fn qu_trades_q_against_uncertainty_by_beta() {
        let (ensemble, obs, candidates, mean, _) = setup(13);
        let mut explorer = Explorer::new(params(5, 1.0, SelectionRule::Paper), &ensemble).unwrap();
        let min_q = Tensor::randn([N], (Kind::Float, Device::Cpu));
        let best_q = min_q.argmax(0, false).int64_value(&[]) as usize;
        let greedy = explorer
            .q_uncertainty(
                &ensemble,
                &obs,
                &candidates,
                &mean,
                &min_q,
                &QuConfig {
                    beta: 0.0,
                    ..QuConfig::default()
                },
            )
            .unwrap();
        assert_eq!(greedy.index, best_q);
        assert!(!greedy.changed, "beta 0 is argmax Q: nothing changed");
        let curious = explorer
            .q_uncertainty(
                &ensemble,
                &obs,
                &candidates,
                &mean,
                &min_q,
                &QuConfig {
                    beta: 1e9,
                    ..QuConfig::default()
                },
            )
            .unwrap();
        assert_eq!(curious.chosen_uncertainty, curious.max_uncertainty);
        assert_eq!(curious.percentile, 1.0);
        assert_eq!(curious.changed, curious.index != best_q);
    }

    #[test]
    fn diagnostics_say_when_the_uncertainty_acted() {
        let (ensemble, obs, candidates, mean, log_pi) = setup(15);
        // Near-zero T: the most uncertain candidate always; its percentile is 1.
        let mut greedy = Explorer::new(params(1, 1e-4, SelectionRule::Paper), &ensemble).unwrap();
        // S = N^2: every draw set holds the closest candidate with or without u, so u never acts.
        let mut inert = Explorer::new(params(4000, 1.0, SelectionRule::Paper), &ensemble).unwrap();
        let mut rng = Rng::new(8);
        let (mut changed, mut inert_changed) = (0, 0);
        for _ in 0..50 {
            let c = greedy
                .bounded(&ensemble, &obs, &candidates, &mean, &log_pi, &mut rng)
                .unwrap();
            assert_eq!(c.percentile, 1.0);
            changed += usize::from(c.changed);
            let i = inert
                .bounded(&ensemble, &obs, &candidates, &mean, &log_pi, &mut rng)
                .unwrap();
            inert_changed += usize::from(i.changed);
            assert!(i.executed_distance <= i.policy_distance + 1e-6);
        }
        // Without u one of the 16 is drawn uniformly: the most uncertain only about 1/16 of the time.
        assert!(changed >= 40, "{changed} of 50");
        assert_eq!(inert_changed, 0);
    }

    #[test]
    fn counterfactual_consumes_the_same_draws_as_the_choice() {
        // "Changed" compares with the core's rule on uniform probabilities, run from the generator
        // state the real choice starts from.
        let (ensemble, obs, candidates, mean, log_pi) = setup(16);
        let mut explorer = Explorer::new(params(3, 1.0, SelectionRule::Paper), &ensemble).unwrap();
        let mut rng = Rng::new(21);
        let mut copy = rng.clone();
        let choice = explorer
            .bounded(&ensemble, &obs, &candidates, &mean, &log_pi, &mut rng)
            .unwrap();
        let zeros = vec![0.0; N as usize];
        let mut scratch = vec![0.0; N as usize];
        let uniform = select::bounded(
            &flat(&candidates),
            A as usize,
            &flat(&mean),
            &zeros,
            &params(3, 1.0, SelectionRule::Paper),
            &mut copy,
            &mut scratch,
        )
        .unwrap();
        assert_eq!(choice.changed, choice.index != uniform);
    }

    #[test]
    fn candidates_of_the_wrong_shape_are_rejected() {
        let (ensemble, obs, candidates, mean, log_pi) = setup(14);
        let mut explorer = Explorer::new(params(5, 1.0, SelectionRule::Paper), &ensemble).unwrap();
        let too_few = candidates.narrow(0, 0, N - 1);
        let err = explorer
            .bounded(&ensemble, &obs, &too_few, &mean, &log_pi, &mut Rng::new(0))
            .unwrap_err();
        assert!(
            matches!(
                err,
                ExplorationError::Shape {
                    what: "candidates",
                    ..
                }
            ),
            "{err}"
        );
        let err = Explorer::new(params(0, 1.0, SelectionRule::Paper), &ensemble).unwrap_err();
        assert!(matches!(err, ExplorationError::Select(_)), "{err}");
    }
}
