//! Is the int8 bounded selection as faithful as float? The quantised controller against the f32
//! actor and ensemble it was built from, on the same candidate noise and the same selection
//! draws: one measurement, used by the exporter on held-out replay states.
//!
//! Per state, the controller's PRNG is copied before its tick, so the float reference draws the
//! same `eps` for its candidates `tanh(mu_f + sigma_f eps)` and then the same selection draws.
//! Two numbers say whether the robot explores as the trainer does:
//! - the Spearman rank correlation of the int8 `u_n` against the f32 ensemble's `u_n` on the same
//!   `N` candidates (the int8 tick's), median over states: the ensemble's own fidelity (the
//!   Gibbs weights depend on `u` through its ranks and gaps);
//! - the rate at which the int8 tick executes the same candidate index as the float pipeline
//!   (float actor, float ensemble, float rule, same draws): the whole tick's fidelity, the
//!   actor's error included.
//!
//! Two more separate the causes: the same rate with the float rule run on the int8 tick's own
//! candidates (the ensemble alone), and the Spearman correlation of the float pipeline's `u`
//! (on its own candidates) against the int8 `u`.
//!
//! And one is better posed than both where the candidates' `u` are nearly tied (a balanced
//! InvertedPendulum, whose ranks are noise at any precision the robot has): the **overlap**
//! `sum_i min(P_int8(i), P_f32(i))` of the exact distributions of the executed candidate under
//! the rule, int8 `u` against f32 `u` on the int8 tick's candidates, mean over states. It is `1 -`
//! their total variation distance: the largest same-candidate rate any sharing of the draws
//! could reach, with every disagreement weighted by the probability the rule gives it.

use super::float::{FloatActor, FloatEnsemble};
use crate::controller::{Error, HostController, Mode, squashed_log_density, squashed_sample};
use crate::select::{self, SelectionRule};
use crate::weights::Model;
use serde::Serialize;
use std::boxed::Box;
use std::vec;
use std::vec::Vec;

/// Median Spearman correlation below which an export warns.
pub const SPEARMAN_TARGET: f32 = 0.95;
/// Same-candidate rate below which an export warns.
pub const SAME_CANDIDATE_TARGET: f32 = 0.90;
/// Seed of the controller's PRNG during the measurement.
const SEED: u64 = 0xF1DE_11A7;

/// How closely int8 bounded selection follows the float rule.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct SelectionFidelity {
    /// States measured.
    pub states: usize,
    /// Candidates per state (`N`).
    pub candidates: usize,
    /// Median over states of Spearman's rank correlation of int8 `u` against f32 `u` on the
    /// same candidates.
    pub spearman_median: f32,
    /// Its 10th percentile over states (the bad tail).
    pub spearman_p10: f32,
    /// Fraction of states where the int8 tick and the float pipeline execute the same candidate.
    pub same_candidate: f32,
    /// The same with the float rule on the int8 candidates (the ensemble's share alone).
    pub same_candidate_ensemble: f32,
    /// Median Spearman correlation of the float pipeline's `u` (its own candidates) against int8.
    pub spearman_pipeline_median: f32,
    /// Mean over states of the overlap of the executed candidate's exact distributions under
    /// the rule, int8 `u` against f32 `u` on the int8 candidates ([`executed_distribution`]).
    pub overlap: f32,
}

impl SelectionFidelity {
    /// Whether both numbers reach their targets.
    pub fn meets_targets(&self) -> bool {
        self.spearman_median >= SPEARMAN_TARGET && self.same_candidate >= SAME_CANDIDATE_TARGET
    }
}

/// Measures `model`'s bounded selection against `actor` and `ensemble` (the float networks it was
/// quantised from) on every row of `states` (`K x D`, row-major, `K >= 1`). The model must hold
/// an ensemble.
pub fn compare_selection(
    model: &Model<'_>,
    actor: &FloatActor,
    ensemble: &FloatEnsemble,
    states: &[f32],
) -> Result<SelectionFidelity, Error> {
    let (d, a) = (model.obs_dim(), model.action_dim());
    let params = model.selection();
    let n = usize::from(params.candidates);
    let (obs_mean, obs_std): (Vec<f32>, Vec<f32>) = (
        model.obs_mean().iter().collect(),
        model.obs_std().iter().collect(),
    );
    let mut controller = Box::new(HostController::new(model.clone(), SEED)?);
    let (mut spearman, mut spearman_pipeline) = (Vec::new(), Vec::new());
    let (mut same, mut same_ensemble, mut overlap) = (0usize, 0usize, 0.0f64);
    let mut u_same = vec![0.0; n];
    let twin = FloatTwin {
        params,
        actor,
        ensemble,
        obs_mean: &obs_mean,
        obs_std: &obs_std,
    };
    for obs in states.chunks_exact(d) {
        let rng_before = controller.rng_mut().clone();
        controller.act(obs, Mode::Bounded)?;
        let tick = controller.last_selection();

        // The float pipeline on the same draws: candidates, u, then steps 3-5.
        let mut rng = rng_before;
        let float = twin.tick(obs, &mut rng)?;
        let (chosen, u_float, selection_draws) = (float.chosen, float.u, float.selection_draws);
        same += usize::from(tick.chosen == Some(chosen));
        spearman_pipeline.push(spearman_rho(tick.uncertainty, &u_float));

        // The float ensemble on the int8 tick's own candidates, mean and log-densities: the
        // ensemble's share alone.
        let (own, u_own) = (tick.candidates, &mut u_same[..tick.uncertainty.len()]);
        twin.uncertainty(obs, own, u_own)?;
        let mut rng = selection_draws;
        let alone = select_float(&params, own, a, tick.mean, u_own, tick.log_pi, &mut rng)?;
        same_ensemble += usize::from(tick.chosen == Some(alone));
        spearman.push(spearman_rho(tick.uncertainty, u_own));
        let quantised =
            executed_distribution(&params, own, a, tick.mean, tick.uncertainty, tick.log_pi)?;
        let float = executed_distribution(&params, own, a, tick.mean, u_own, tick.log_pi)?;
        overlap += quantised
            .iter()
            .zip(&float)
            .map(|(p, q)| f64::from(p.min(*q)))
            .sum::<f64>();
    }
    let states = spearman.len();
    spearman.sort_by(f32::total_cmp);
    spearman_pipeline.sort_by(f32::total_cmp);
    let rate = |k: usize| k as f32 / states.max(1) as f32;
    Ok(SelectionFidelity {
        states,
        candidates: n,
        spearman_median: quantile(&spearman, 0.5),
        spearman_p10: quantile(&spearman, 0.1),
        same_candidate: rate(same),
        same_candidate_ensemble: rate(same_ensemble),
        spearman_pipeline_median: quantile(&spearman_pipeline, 0.5),
        overlap: (overlap / states.max(1) as f64) as f32,
    })
}

/// The float pipeline of a model's rule (`params`): the f32 actor and ensemble (with the
/// ensemble's observation normalisation) and the float rule, drawing from a given PRNG state as
/// the int8 tick does, so the two can be compared on the same draws (here, and by a trainer with
/// the controller in its loop).
pub struct FloatTwin<'a> {
    /// The rule's parameters (a model's [`Model::selection`]).
    pub params: crate::SelectionParams,
    /// The f32 actor.
    pub actor: &'a FloatActor,
    /// The f32 ensemble.
    pub ensemble: &'a FloatEnsemble,
    /// The ensemble's observation mean, `D` values.
    pub obs_mean: &'a [f32],
    /// Its standard deviation.
    pub obs_std: &'a [f32],
}

/// One state's float tick ([`FloatTwin::tick`]).
#[derive(Clone, Debug, PartialEq)]
pub struct FloatTick {
    /// The `N` candidates, `N x A`.
    pub candidates: Vec<f32>,
    /// Their uncertainties.
    pub u: Vec<f32>,
    /// The executed candidate's index.
    pub chosen: usize,
    /// The PRNG as it was after the candidates' noise, before the selection's draws.
    pub selection_draws: crate::Rng,
}

impl FloatTwin<'_> {
    /// The f32 ensemble's `u` of `candidates` (`N' x A`, one `u` each) at `obs`.
    pub fn uncertainty(&self, obs: &[f32], candidates: &[f32], u: &mut [f32]) -> Result<(), Error> {
        let (d, m) = (obs.len(), self.ensemble.members.len());
        let a = candidates.len() / u.len().max(1);
        let z = obs
            .iter()
            .zip(self.obs_mean.iter().zip(self.obs_std))
            .map(|(s, (mean, std))| (s - mean) / std);
        let mut input: Vec<f32> = z.chain(core::iter::repeat_n(0.0, a)).collect();
        let mut predictions = vec![0.0; m * d];
        for (candidate, u) in candidates.chunks_exact(a.max(1)).zip(u) {
            input[d..].copy_from_slice(candidate);
            for (out, member) in predictions.chunks_exact_mut(d).zip(&self.ensemble.members) {
                out.copy_from_slice(&member.forward(&input));
            }
            select::uncertainty(&predictions, m, 1, d, core::slice::from_mut(u))?;
        }
        Ok(())
    }

    /// The whole float tick at `obs`, drawing from `rng` as the int8 tick draws from its own:
    /// `N` candidates `tanh(mu + sigma eps)`, their `u`, then the rule's draws.
    pub fn tick(&self, obs: &[f32], rng: &mut crate::Rng) -> Result<FloatTick, Error> {
        let n = usize::from(self.params.candidates);
        let (mu, log_std) = self.actor.forward(obs);
        let a = mu.len();
        let sigma: Vec<f32> = log_std.iter().map(|l| libm::expf(*l)).collect();
        let mean: Vec<f32> = mu.iter().map(|x| libm::tanhf(*x)).collect();
        let (mut eps, mut candidates, mut log_pi) = (vec![0.0; a], vec![0.0; n * a], vec![0.0; n]);
        for (candidate, log_pi) in candidates.chunks_exact_mut(a.max(1)).zip(&mut log_pi) {
            eps.iter_mut().for_each(|e| *e = rng.normal());
            squashed_sample(&mu, &sigma, &eps, candidate);
            *log_pi = squashed_log_density(&sigma, &eps, candidate);
        }
        let selection_draws = rng.clone();
        let mut u = vec![0.0; n];
        self.uncertainty(obs, &candidates, &mut u)?;
        let chosen = select_float(&self.params, &candidates, a, &mean, &u, &log_pi, rng)?;
        Ok(FloatTick {
            candidates,
            u,
            chosen,
            selection_draws,
        })
    }
}

/// The exact probability with which the model's rule executes each of the `N` candidates
/// (`N x A`, with their `u` and `log_pi`), over the selection draws. The paper's rule: `S` draws
/// from the Gibbs probabilities `p`, the one closest to `mean` executed (ties to the lower
/// index), so with `F` the mass of the candidates before `i` in that order, `i` is executed
/// with probability `(1 - F)^S - (1 - F - p_i)^S`. The authors' rule: its one mixed distribution.
pub fn executed_distribution(
    params: &crate::SelectionParams,
    candidates: &[f32],
    a: usize,
    mean: &[f32],
    u: &[f32],
    log_pi: &[f32],
) -> Result<Vec<f32>, Error> {
    let n = u.len();
    let mut p = vec![0.0f32; n];
    match params.rule {
        SelectionRule::Paper => {
            select::gibbs(u, params.temperature, params.normalisation, &mut p)?;
            let distance: Vec<f32> = candidates
                .chunks_exact(a.max(1))
                .map(|c| select::closest_to_mean_distance(c, mean))
                .chain(core::iter::repeat(f32::INFINITY))
                .take(n)
                .collect();
            let mut order: Vec<usize> = (0..n).collect();
            order.sort_by(|&i, &j| distance[i].total_cmp(&distance[j]).then(i.cmp(&j)));
            let draws = i32::from(params.draws);
            let mut out = vec![0.0f32; n];
            let mut before = 0.0f64;
            for &i in &order {
                let pi = f64::from(p[i]);
                let reach = |mass: f64| (1.0 - mass).max(0.0).powi(draws);
                out[i] = (reach(before) - reach(before + pi)) as f32;
                before += pi;
            }
            Ok(out)
        }
        SelectionRule::Authors => {
            // As `select::authors`, in the same order of operations.
            p.copy_from_slice(log_pi.get(..n).unwrap_or(&[]));
            softmax(&mut p);
            let u_max = u.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let u_sum: f32 = u.iter().map(|x| libm::expf(x - u_max)).sum();
            for (p, x) in p.iter_mut().zip(u) {
                *p = (1.0 - params.mix) * *p + params.mix * libm::expf(x - u_max) / u_sum;
            }
            softmax(&mut p);
            Ok(p)
        }
    }
}

fn softmax(x: &mut [f32]) {
    let max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    x.iter_mut().for_each(|v| *v = libm::expf(*v - max));
    let sum: f32 = x.iter().sum();
    x.iter_mut().for_each(|v| *v /= sum);
}

/// Steps 3-5 of the model's rule in float, from the candidates' `u` (and `log_pi`).
fn select_float(
    params: &crate::SelectionParams,
    candidates: &[f32],
    a: usize,
    mean: &[f32],
    u: &[f32],
    log_pi: &[f32],
    rng: &mut crate::Rng,
) -> Result<usize, Error> {
    let mut scratch = vec![0.0; u.len()];
    Ok(match params.rule {
        SelectionRule::Paper => select::bounded(candidates, a, mean, u, params, rng, &mut scratch)?,
        SelectionRule::Authors => {
            select::authors(log_pi, u, params.mix, params.sampler, rng, &mut scratch)?
        }
    })
}

/// The `q`-quantile of sorted `xs` (nearest rank below; 0 for none).
fn quantile(sorted: &[f32], q: f32) -> f32 {
    if sorted.is_empty() {
        return 0.0;
    }
    let at = ((sorted.len() - 1) as f32 * q).floor() as usize;
    sorted[at]
}

/// Spearman's rho of `x` against `y` (the Pearson correlation of their ranks, ties averaged);
/// 1 when both are constant, 0 when one alone is. Compares the common prefix.
pub fn spearman_rho(x: &[f32], y: &[f32]) -> f32 {
    let n = x.len().min(y.len());
    let (rx, ry) = (ranks(&x[..n]), ranks(&y[..n]));
    let mean = (n as f64 + 1.0) / 2.0;
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (a, b) in rx.iter().zip(&ry) {
        let (a, b) = (a - mean, b - mean);
        sxy += a * b;
        sxx += a * a;
        syy += b * b;
    }
    match (sxx > 0.0, syy > 0.0) {
        (true, true) => (sxy / (sxx * syy).sqrt()) as f32,
        (false, false) => 1.0,
        _ => 0.0,
    }
}

/// 1-based ranks, ties given their average rank.
fn ranks(xs: &[f32]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..xs.len()).collect();
    order.sort_by(|&i, &j| xs[i].total_cmp(&xs[j]));
    let mut ranks = vec![0.0; xs.len()];
    let mut start = 0;
    while start < order.len() {
        let mut end = start + 1;
        while end < order.len() && xs[order[end]] == xs[order[start]] {
            end += 1;
        }
        let rank = (start + end + 1) as f64 / 2.0;
        for &i in &order[start..end] {
            ranks[i] = rank;
        }
        start = end;
    }
    ranks
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::export::{ModelSpec, build};
    use crate::{Rng, SelectionParams};

    #[test]
    fn spearman_is_one_for_monotone_minus_one_for_reversed_and_averages_ties() {
        let x = [0.1, 0.5, 0.2, 0.9];
        assert_eq!(spearman_rho(&x, &[1.0, 50.0, 4.0, 81.0]), 1.0);
        assert_eq!(spearman_rho(&x, &[-1.0, -5.0, -2.0, -9.0]), -1.0);
        assert_eq!(ranks(&[3.0, 1.0, 3.0, 2.0]), [3.5, 1.0, 3.5, 2.0]);
        // By the textbook formula: d^2 sums to 4 over n = 5, so rho = 1 - 6 * 4 / (5 * 24) = 0.8.
        let rho = spearman_rho(&[1.0, 2.0, 3.0, 4.0, 5.0], &[2.0, 1.0, 4.0, 3.0, 5.0]);
        assert!((rho - 0.8).abs() < 1e-6, "{rho}");
        assert_eq!(spearman_rho(&[1.0, 1.0], &[1.0, 1.0]), 1.0);
        assert_eq!(spearman_rho(&[1.0, 1.0], &[1.0, 2.0]), 0.0);
    }

    /// The exact distribution is what the rule's draws give: frequencies over many draws agree
    /// with it, for the paper's rule (S = 3) and the authors'.
    #[test]
    fn executed_distribution_matches_the_rules_draws() {
        let mut rng = Rng::new(3);
        let (n, a) = (6, 2);
        let candidates: Vec<f32> = (0..n * a).map(|_| rng.uniform() * 2.0 - 1.0).collect();
        let u: Vec<f32> = (0..n).map(|_| rng.uniform()).collect();
        let log_pi: Vec<f32> = (0..n).map(|_| rng.normal()).collect();
        let mean = [0.1, -0.2];
        for rule in [SelectionRule::Paper, SelectionRule::Authors] {
            let params = SelectionParams {
                candidates: n as u16,
                draws: 3,
                rule,
                ..SelectionParams::default()
            };
            let p = executed_distribution(&params, &candidates, a, &mean, &u, &log_pi).unwrap();
            assert!((p.iter().sum::<f32>() - 1.0).abs() < 1e-5, "{p:?}");
            let trials = 40_000;
            let mut counts = vec![0usize; n];
            for _ in 0..trials {
                let i = select_float(&params, &candidates, a, &mean, &u, &log_pi, &mut rng);
                counts[i.unwrap()] += 1;
            }
            for (c, p) in counts.iter().zip(&p) {
                let f = *c as f32 / trials as f32;
                assert!((f - p).abs() < 0.01, "{rule:?}: {counts:?} vs {p:?}");
            }
        }
    }

    fn model_of(actor: &FloatActor, ensemble: &FloatEnsemble, calibration: &[f32]) -> Vec<u8> {
        // Min-max pinned: its nearly uniform Gibbs weights hide small u errors. Under z-score
        // with T = 1 the same int8 copy (Spearman 0.99) picks float's candidate only ~70 % of
        // the time: a sharper rule is less robust to quantisation, and the export says so.
        let selection = SelectionParams {
            candidates: 16,
            normalisation: crate::Normalisation::MinMax,
            ..SelectionParams::default()
        };
        let spec = ModelSpec::unit("t", actor, Some(ensemble), selection, calibration);
        build(&spec).unwrap().bytes
    }

    #[test]
    fn an_int8_copy_of_its_own_networks_is_faithful_and_other_networks_are_not() {
        let mut rng = Rng::new(11);
        let actor = FloatActor::random(5, &[32, 32], 2, &mut rng);
        let ensemble = FloatEnsemble::random(4, 5, &[32, 32], 2, &mut rng);
        let states: Vec<f32> = (0..64 * 5).map(|_| rng.normal()).collect();
        let bytes = model_of(&actor, &ensemble, &states);
        let model = Model::from_bytes(&bytes).unwrap();
        let own = compare_selection(&model, &actor, &ensemble, &states).unwrap();
        assert_eq!((own.states, own.candidates), (64, 16));
        assert!(own.meets_targets(), "{own:?}");
        assert!(own.overlap > 0.95, "{own:?}");

        // An unrelated float ensemble ranks the candidates differently: the measurement sees it.
        let other = FloatEnsemble::random(4, 5, &[32, 32], 2, &mut rng);
        let wrong = compare_selection(&model, &actor, &other, &states).unwrap();
        assert!(wrong.spearman_median < 0.5, "{wrong:?}");
        assert!(wrong.overlap < own.overlap, "{wrong:?}");
        assert!(!wrong.meets_targets(), "{wrong:?}");
    }
}
