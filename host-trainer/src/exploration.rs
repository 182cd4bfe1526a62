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
use bex_core::Rng;
use bex_core::select::{self, SelectError, SelectionParams, SelectionRule};
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::world_model::{Ensemble, WorldModelError};

/// Hyper-parameters of QU selection.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct QuConfig {
    /// beta, the weight of the uncertainty in argmax_n [min(Q1, Q2)(s, a_n) + beta u_n]. 1: neither
    /// the paper nor the authors' library (`threshold`, a required argument there) publishes a value;
    /// 1 adds the uncertainty in its own units.
    pub beta: f32,
}

impl Default for QuConfig {
    fn default() -> Self {
        Self { beta: 1.0 }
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
    /// Mean of u over the N candidates.
    pub mean_uncertainty: f32,
    /// Largest u over the N candidates.
    pub max_uncertainty: f32,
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
        let index = match self.params.rule {
            SelectionRule::Paper => {
                copy_into("mean", mean, &[self.action_dim as i64], &mut self.mean)?;
                select::bounded(
                    &self.candidates,
                    self.action_dim,
                    &self.mean,
                    &self.uncertainty,
                    &self.params,
                    rng,
                    &mut self.scratch,
                )?
            }
            SelectionRule::Authors => {
                let n = self.uncertainty.len() as i64;
                copy_into("log_pi", log_pi, &[n], &mut self.log_pi)?;
                select::authors(
                    &self.log_pi,
                    &self.uncertainty,
                    self.params.mix,
                    rng,
                    &mut self.scratch,
                )?
            }
        };
        Ok(self.choice(index))
    }

    /// QU: `obs[D]`, `candidates[N, A]` and the critics' `min_q[N]` = min(Q1, Q2)(s, a_n) to
    /// argmax_n [min_q_n + beta u_n].
    pub fn q_uncertainty(
        &mut self,
        ensemble: &Ensemble,
        obs: &Tensor,
        candidates: &Tensor,
        min_q: &Tensor,
        config: &QuConfig,
    ) -> Result<Choice, ExplorationError> {
        self.compute_uncertainty(ensemble, obs, candidates)?;
        let n = self.uncertainty.len() as i64;
        copy_into("min_q", min_q, &[n], &mut self.q)?;
        let index = select::q_uncertainty(&self.q, &self.uncertainty, config.beta)?;
        Ok(self.choice(index))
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

    fn choice(&self, index: usize) -> Choice {
        let u = &self.uncertainty;
        Choice {
            index,
            chosen_uncertainty: u[index],
            mean_uncertainty: u.iter().sum::<f32>() / u.len() as f32,
            max_uncertainty: u.iter().copied().fold(f32::NEG_INFINITY, f32::max),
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
    use bex_core::Normalisation;

    const D: i64 = 4;
    const A: i64 = 2;
    const N: i64 = 16;

    fn setup(seed: i64) -> (Ensemble, Tensor, Tensor, Tensor, Tensor) {
        tch::manual_seed(seed);
        let config = WorldModelConfig {
            hidden: vec![16, 16],
            ..WorldModelConfig::default()
        };
        let ensemble = Ensemble::new(D as usize, A as usize, &config, Device::Cpu).unwrap();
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
            for rule in [SelectionRule::Paper, SelectionRule::Authors] {
                let p = params(5, 1.0, rule);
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
                    SelectionRule::Authors => {
                        select::authors(&flat(&log_pi), &u, p.mix, &mut rng, &mut scratch)
                    }
                }
                .unwrap();
                assert_eq!(choice.index, direct, "seed {seed}, rule {rule:?}");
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
                    &min_q,
                    &QuConfig { beta: 0.7 },
                )
                .unwrap();
            let direct = select::q_uncertainty(&flat(&min_q), &u, 0.7).unwrap();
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
        let (ensemble, obs, candidates, _, _) = setup(13);
        let mut explorer = Explorer::new(params(5, 1.0, SelectionRule::Paper), &ensemble).unwrap();
        let min_q = Tensor::randn([N], (Kind::Float, Device::Cpu));
        let best_q = min_q.argmax(0, false).int64_value(&[]) as usize;
        let greedy = explorer
            .q_uncertainty(
                &ensemble,
                &obs,
                &candidates,
                &min_q,
                &QuConfig { beta: 0.0 },
            )
            .unwrap();
        assert_eq!(greedy.index, best_q);
        let curious = explorer
            .q_uncertainty(
                &ensemble,
                &obs,
                &candidates,
                &min_q,
                &QuConfig { beta: 1e9 },
            )
            .unwrap();
        assert_eq!(curious.chosen_uncertainty, curious.max_uncertainty);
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
