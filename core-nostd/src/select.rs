//! Bounded selection: which of the policy's candidate actions the agent executes.
//!
//! The one implementation of the selection rule, on plain slices, called by both the trainer's
//! exploration and the robot's [`Controller`](crate::Controller), so the two cannot disagree.
//! It follows DESIGN.md, "Bounded exploration", steps 2-5:
//!
//! 2. [`uncertainty`]: `u_n = sum_d Var_m[delta_{m,n,d}]`, the variance across the `M` members'
//!    normalised predicted deltas, summed over the `D` state dimensions (the paper's eq. 2,
//!    population variance with divisor `M`).
//! 3. [`gibbs`]: normalise `u` over the `N` candidates ([`Normalisation`], default min-max to
//!    `[0, 1]`), then `p_n = exp(u~_n / T) / sum_k exp(u~_k / T)`.
//! 4. draw `S` indices from `p`, with replacement ([`Sampler`]: by inverse CDF, the trainer's,
//!    or by the Gumbel-max race, the exporter's default for the robot; the same distribution);
//! 5. execute the drawn candidate closest (squared L2 in the `[-1, 1]` action space) to the policy
//!    mean `tanh(mu)`. Steps 4 and 5 are [`bounded`]: `S = 1` samples the Gibbs distribution,
//!    large `S` converges to the candidate closest to the mean (plain SAC's deterministic action).
//!
//! Alternatives: [`authors`], the rule of the authors' later library code (one draw from
//! `softmax((1 - b) softmax(log pi) + b softmax(u))`), never the default; and [`q_uncertainty`],
//! the QU baseline's `argmax_n [Q(s, a_n) + beta u_n]`.
//!
//! Conventions: softmaxes subtract the maximum logit first, so they never overflow and their
//! normaliser is at least 1; ties (in distance or in score) go to the lowest candidate index;
//! every slice length is checked and every non-finite input is an error, never a panic and never a
//! NaN index. Nothing here allocates; scratch space is the caller's.

use crate::rng::Rng;
use core::fmt;
use serde::{Deserialize, Serialize};

/// How the uncertainties are normalised over the `N` candidates before the Gibbs distribution.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Normalisation {
    /// `(u - min) / (max - min)`, to `[0, 1]` (the design's default); all zeros when `max == min`.
    #[default]
    MinMax,
    /// `(u - mean) / std` (population std); all zeros when `std == 0`.
    ZScore,
    /// Raw uncertainties.
    None,
}

/// Which selection rule turns candidates and uncertainties into one executed action.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum SelectionRule {
    /// The paper's rule: `S` Gibbs draws, closest to the mean ([`bounded`]).
    #[default]
    Paper,
    /// The authors' library rule: one draw from `softmax((1-b) softmax(log pi) + b softmax(u))` ([`authors`]).
    Authors,
}

/// How one index is drawn from a probability vector `p`. Both draw index `i` with probability
/// `p_i`, so the rule they carry out is the same; they differ in which index the same uniforms
/// give when `p` moves a little, which is what decides whether a robot whose `p` is rounded
/// (the int8 ensemble) makes the same choice as its float twin on the same random numbers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Sampler {
    /// One uniform `r` per draw; the first index whose cumulative mass passes `r`. A change of
    /// `p_i` shifts the interval of every index after `i`, so two nearly equal distributions on
    /// the same `r` disagree far more often than they differ (the trainer's sampler, and every
    /// weights file before format version 5).
    #[default]
    InverseCdf,
    /// One uniform `r_i` per index and draw; the index maximising `p_i / -ln r_i` (an
    /// exponential race, i.e. the Gumbel-max trick `argmax ln p_i + G_i`). A change of `p` moves
    /// the draw only where it changes the race's winner: two distributions on the same uniforms
    /// draw the same index with probability at least `sum min(p, q) / sum max(p, q)` (Moulton and
    /// Jiang, "Maximally consistent sampling", 2018), near their overlap `1 - TV`. Costs `N`
    /// uniforms and logarithms per draw.
    Gumbel,
}

/// Parameters of bounded selection, stored in the weights file and in the trainer's config.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct SelectionParams {
    /// `N`, candidates drawn from the policy per step (the paper's example: 100).
    pub candidates: u16,
    /// `S`, Gibbs draws per step, with replacement. The paper names the knob ("if S is high, the
    /// agent chooses actions close to the original SAC actions") but gives no value; the default
    /// is ours, and the trainer's docs say how it was chosen. Large `S` stays near SAC.
    pub draws: u16,
    /// `T`, Gibbs temperature of `exp(u~ / T)`. The paper's equation has none, i.e. `T = 1`.
    pub temperature: f32,
    /// Normalisation of `u` over the candidates. The paper applies "a normalization" without
    /// naming it; the default is ours (the trainer's docs say how it was chosen).
    pub normalisation: Normalisation,
    /// Selection rule (default the paper's).
    pub rule: SelectionRule,
    /// `b`, weight of the uncertainty distribution in the authors' rule; read by no other rule
    /// (no published default: 0.5 weighs policy and uncertainty equally).
    pub mix: f32,
    /// How each of the rule's draws is made (the same distribution either way).
    pub sampler: Sampler,
}

/// The rule's neutral values for hand-built files and tests: N = 100, S = 5, T = 1, min-max, the
/// paper's rule. The trainer's defaults are the ablation's choice (z-score, T = 0.25, S = 1;
/// host-trainer's `config.rs`, docs/results.md), and every exported file stores its run's own
/// parameters, so a robot never falls back on these.
impl Default for SelectionParams {
    fn default() -> Self {
        Self {
            candidates: 100,
            draws: 5,
            temperature: 1.0,
            normalisation: Normalisation::MinMax,
            rule: SelectionRule::Paper,
            mix: 0.5,
            sampler: Sampler::InverseCdf,
        }
    }
}

impl SelectionParams {
    /// Checks every field is usable: `N >= 1`, `S >= 1`, `T` finite and positive, `b` in `[0, 1]`.
    pub fn validate(&self) -> Result<(), SelectError> {
        if self.candidates == 0 {
            return Err(SelectError::NoCandidates);
        }
        if self.draws == 0 {
            return Err(SelectError::NoDraws);
        }
        check_temperature(self.temperature)?;
        check_mix(self.mix)
    }
}

/// Why a selection could not be made. Each variant is a caller's mistake or a non-finite input.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum SelectError {
    /// A slice does not have the length the other arguments imply.
    Length {
        /// Which argument.
        what: &'static str,
        /// The length it must have (for scratch: at least this).
        expected: usize,
        /// The length it has.
        got: usize,
    },
    /// There are no candidates (`N = 0`) or no members.
    NoCandidates,
    /// `S = 0` draws were asked for.
    NoDraws,
    /// The temperature is not finite and positive.
    Temperature,
    /// The mixing weight `b` is not in `[0, 1]`.
    Mix,
    /// An input (or a value derived from it, like `u / T`) is NaN or infinite.
    NonFinite {
        /// Which argument.
        what: &'static str,
    },
}

impl fmt::Display for SelectError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Length {
                what,
                expected,
                got,
            } => {
                write!(f, "`{what}` has length {got}, expected {expected}")
            }
            Self::NoCandidates => {
                f.write_str("selection needs at least one candidate and one member")
            }
            Self::NoDraws => f.write_str("bounded selection needs at least one draw (S >= 1)"),
            Self::Temperature => f.write_str("the Gibbs temperature must be finite and positive"),
            Self::Mix => f.write_str("the authors' mixing weight must lie in [0, 1]"),
            Self::NonFinite { what } => write!(f, "`{what}` holds a NaN or infinite value"),
        }
    }
}

impl core::error::Error for SelectError {}

fn check_len(what: &'static str, slice_len: usize, expected: usize) -> Result<(), SelectError> {
    if slice_len == expected {
        Ok(())
    } else {
        Err(SelectError::Length {
            what,
            expected,
            got: slice_len,
        })
    }
}

fn check_scratch(slice_len: usize, needed: usize) -> Result<(), SelectError> {
    if slice_len >= needed {
        Ok(())
    } else {
        Err(SelectError::Length {
            what: "scratch",
            expected: needed,
            got: slice_len,
        })
    }
}

// Out of line, like the other shared helpers here: one copy, not one unrolled loop per caller.
#[inline(never)]
fn check_finite(what: &'static str, xs: &[f32]) -> Result<(), SelectError> {
    if xs.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(SelectError::NonFinite { what })
    }
}

fn check_temperature(t: f32) -> Result<(), SelectError> {
    if t.is_finite() && t > 0.0 {
        Ok(())
    } else {
        Err(SelectError::Temperature)
    }
}

fn check_mix(b: f32) -> Result<(), SelectError> {
    if (0.0..=1.0).contains(&b) {
        Ok(())
    } else {
        Err(SelectError::Mix)
    }
}

/// Step 2, the paper's eq. 2: `out[n] = sum_d Var_m predictions[(m * candidates + n) * state_dim + d]`.
///
/// `predictions` holds member `m`'s normalised predicted delta for candidate `n`; the variance is
/// the population variance across the `members` (divisor `M`), computed in two passes (mean, then
/// squared deviations) so it stays accurate when the deltas are large and close together.
#[inline(never)]
pub fn uncertainty(
    predictions: &[f32],
    members: usize,
    candidates: usize,
    state_dim: usize,
    out: &mut [f32],
) -> Result<(), SelectError> {
    if members == 0 || candidates == 0 {
        return Err(SelectError::NoCandidates);
    }
    let expected = members
        .checked_mul(candidates)
        .and_then(|x| x.checked_mul(state_dim))
        .ok_or(SelectError::Length {
            what: "predictions",
            expected: usize::MAX,
            got: predictions.len(),
        })?;
    check_len("predictions", predictions.len(), expected)?;
    check_len("out", out.len(), candidates)?;
    check_finite("predictions", predictions)?;
    let inv_m = 1.0 / members as f32;
    for (n, u) in out.iter_mut().enumerate() {
        let mut total = 0.0f32;
        for d in 0..state_dim {
            // Member m's value is at (m * candidates + n) * state_dim + d: a strided walk, which
            // has no index to check (the length is checked above) and so no panic path.
            let first = predictions.get(n * state_dim + d..).unwrap_or(&[]);
            let column = first
                .iter()
                .step_by((candidates * state_dim).max(1))
                .take(members);
            let mean = column.clone().sum::<f32>() * inv_m;
            let var = column.map(|x| (x - mean) * (x - mean)).sum::<f32>() * inv_m;
            total += var;
        }
        *u = total;
    }
    check_finite("uncertainty", out)
}

/// Step 3: the Gibbs distribution over the normalised uncertainties, written to `probs`.
pub fn gibbs(
    uncertainty: &[f32],
    temperature: f32,
    norm: Normalisation,
    probs: &mut [f32],
) -> Result<(), SelectError> {
    let n = uncertainty.len();
    if n == 0 {
        return Err(SelectError::NoCandidates);
    }
    check_len("probs", probs.len(), n)?;
    check_temperature(temperature)?;
    check_finite("uncertainty", uncertainty)?;
    // Affine map u~ = (u - shift) * gain, then the logits u~ / T.
    let (shift, gain) = affine(uncertainty, norm);
    for (p, u) in probs.iter_mut().zip(uncertainty) {
        *p = (u - shift) * gain / temperature;
    }
    check_finite("uncertainty / temperature", probs)?;
    softmax_in_place(probs);
    Ok(())
}

/// The `(shift, gain)` with which `(x - shift) * gain` is `norm` of the non-empty, finite `xs`.
fn affine(xs: &[f32], norm: Normalisation) -> (f32, f32) {
    match norm {
        Normalisation::MinMax => {
            let lo = xs.iter().copied().fold(f32::INFINITY, f32::min);
            let hi = xs.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let range = hi - lo;
            (lo, if range > 0.0 { 1.0 / range } else { 0.0 })
        }
        Normalisation::ZScore => {
            let n = xs.len() as f32;
            let mean = xs.iter().sum::<f32>() / n;
            let var = xs.iter().map(|x| (x - mean) * (x - mean)).sum::<f32>() / n;
            let std = crate::math::sqrt(var);
            (mean, if std > 0.0 { 1.0 / std } else { 0.0 })
        }
        Normalisation::None => (0.0, 1.0),
    }
}

/// Steps 3-5, the paper's rule: Gibbs probabilities over `uncertainty`, `params.draws` draws with
/// replacement, and the index of the drawn candidate closest to `mean`.
///
/// `candidates` is `N x action_dim`, row-major, in `[-1, 1]`; `mean` is `tanh(mu)`; `N` is the
/// length of `uncertainty` (`params.candidates` is how many the caller drew). `scratch` needs
/// `N` values and holds the Gibbs probabilities afterwards.
pub fn bounded(
    candidates: &[f32],
    action_dim: usize,
    mean: &[f32],
    uncertainty: &[f32],
    params: &SelectionParams,
    rng: &mut Rng,
    scratch: &mut [f32],
) -> Result<usize, SelectError> {
    let n = uncertainty.len();
    if n == 0 {
        return Err(SelectError::NoCandidates);
    }
    if params.draws == 0 {
        return Err(SelectError::NoDraws);
    }
    let expected = n.saturating_mul(action_dim);
    check_len("candidates", candidates.len(), expected)?;
    check_len("mean", mean.len(), action_dim)?;
    check_scratch(scratch.len(), n)?;
    check_finite("candidates", candidates)?;
    check_finite("mean", mean)?;
    let probs = &mut scratch[..n];
    gibbs(uncertainty, params.temperature, params.normalisation, probs)?;

    let mut best: Option<(f32, usize)> = None;
    for _ in 0..params.draws {
        let drawn = draw(probs, params.sampler, rng);
        // `drawn < n` and the length is checked above, so this is the whole candidate.
        let candidate = candidates
            .get(drawn * action_dim..)
            .and_then(|c| c.get(..action_dim))
            .unwrap_or(&[]);
        let distance = closest_to_mean_distance(candidate, mean);
        let better = match best {
            None => true,
            Some((d, i)) => distance < d || (distance == d && drawn < i),
        };
        if better {
            best = Some((distance, drawn));
        }
    }
    // draws >= 1, so `best` is set; the fallback keeps the function total without a panic path.
    Ok(best.map_or(0, |(_, i)| i))
}

/// Squared L2 distance of one candidate to the policy mean (step 5's criterion).
pub fn closest_to_mean_distance(candidate: &[f32], mean: &[f32]) -> f32 {
    candidate
        .iter()
        .zip(mean)
        .map(|(a, m)| (a - m) * (a - m))
        .sum()
}

/// The authors' rule: one draw from `softmax((1 - mix) softmax(log_pi) + mix softmax(uncertainty))`.
///
/// `log_pi[n]` is the policy's log-density of candidate `n`; `scratch` needs `N` values.
pub fn authors(
    log_pi: &[f32],
    uncertainty: &[f32],
    mix: f32,
    sampler: Sampler,
    rng: &mut Rng,
    scratch: &mut [f32],
) -> Result<usize, SelectError> {
    let n = uncertainty.len();
    if n == 0 {
        return Err(SelectError::NoCandidates);
    }
    check_len("log_pi", log_pi.len(), n)?;
    check_scratch(scratch.len(), n)?;
    check_mix(mix)?;
    check_finite("log_pi", log_pi)?;
    check_finite("uncertainty", uncertainty)?;
    let mixed = &mut scratch[..n];
    mixed.copy_from_slice(log_pi);
    softmax_in_place(mixed);
    let u_max = uncertainty
        .iter()
        .copied()
        .fold(f32::NEG_INFINITY, f32::max);
    let u_sum: f32 = uncertainty
        .iter()
        .map(|u| crate::math::exp(u - u_max))
        .sum();
    for (p, u) in mixed.iter_mut().zip(uncertainty) {
        *p = (1.0 - mix) * *p + mix * crate::math::exp(u - u_max) / u_sum;
    }
    softmax_in_place(mixed);
    Ok(draw(mixed, sampler, rng))
}

/// QU: `argmax_n [q~[n] + beta * u~[n]]`, lowest index on ties, where `q~` and `u~` are `q` and
/// `uncertainty` each normalised over the `N` candidates by `norm`.
///
/// `q[n]` is `min(Q1, Q2)(s, a_n)`. Q is in return units (hundreds to thousands) and u in squared
/// normalised-delta units (around 1e-3 to 1), so with [`Normalisation::None`] any `beta` near 1
/// makes QU argmax Q; normalising both (z-score: one standard deviation of Q across the candidates
/// weighs as much as one of u when `beta = 1`) makes `beta` a scale-free trade-off.
pub fn q_uncertainty(
    q: &[f32],
    uncertainty: &[f32],
    beta: f32,
    norm: Normalisation,
) -> Result<usize, SelectError> {
    let n = uncertainty.len();
    if n == 0 {
        return Err(SelectError::NoCandidates);
    }
    check_len("q", q.len(), n)?;
    check_finite("q", q)?;
    check_finite("uncertainty", uncertainty)?;
    if !beta.is_finite() {
        return Err(SelectError::NonFinite { what: "beta" });
    }
    let (q_shift, q_gain) = affine(q, norm);
    let (u_shift, u_gain) = affine(uncertainty, norm);
    let mut best = (f32::NEG_INFINITY, 0);
    for (i, (q, u)) in q.iter().zip(uncertainty).enumerate() {
        let score = (q - q_shift) * q_gain + beta * ((u - u_shift) * u_gain);
        if !score.is_finite() {
            return Err(SelectError::NonFinite {
                what: "q + beta * uncertainty",
            });
        }
        // Strictly greater: an equal later score keeps the lower index.
        if score > best.0 {
            best = (score, i);
        }
    }
    Ok(best.1)
}

/// Numerically stable softmax of finite logits, in place: the largest term is `exp(0) = 1`, so
/// the normaliser is in `[1, N]` and nothing overflows or divides by zero.
#[inline(never)]
fn softmax_in_place(x: &mut [f32]) {
    let max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0f32;
    for v in x.iter_mut() {
        *v = crate::math::exp(*v - max);
        sum += *v;
    }
    let inv = 1.0 / sum;
    for v in x.iter_mut() {
        *v *= inv;
    }
}

/// One index drawn from the probabilities `p` (non-negative, summing to about 1) by `sampler`.
#[inline(never)]
fn draw(p: &[f32], sampler: Sampler, rng: &mut Rng) -> usize {
    match sampler {
        Sampler::InverseCdf => draw_inverse_cdf(p, rng),
        Sampler::Gumbel => draw_gumbel(p, rng),
    }
}

/// [`Sampler::Gumbel`]: `argmax_i p_i / E_i` with `E_i = -ln r_i`, i.i.d. Exp(1) (`r_i` uniform
/// on `[0, 1)`, so `E_i > 0`; `r_i = 0`, probability `2^-24`, makes `E_i` infinite and the key
/// 0), one uniform per index whatever `p` is. A key is positive only where `p_i > 0`, so a
/// zero-mass index never wins; ties go to the lowest index, and all-zero `p` (not a Gibbs
/// output, whose maximum is at least `1 / N`) gives index 0.
fn draw_gumbel(p: &[f32], rng: &mut Rng) -> usize {
    let mut best = (0.0f32, 0usize);
    for (i, &pi) in p.iter().enumerate() {
        let key = pi / -crate::math::ln(rng.uniform());
        if key > best.0 {
            best = (key, i);
        }
    }
    best.1
}

/// [`Sampler::InverseCdf`]: by inverting the cumulative sum; rounding that leaves the uniform
/// past the last partial sum falls back to the last index with non-zero probability.
fn draw_inverse_cdf(p: &[f32], rng: &mut Rng) -> usize {
    let total: f32 = p.iter().sum();
    let r = rng.uniform() * total;
    let mut cumulative = 0.0f32;
    let mut last_positive = 0;
    for (i, &pi) in p.iter().enumerate() {
        if pi > 0.0 {
            cumulative += pi;
            last_positive = i;
            if r < cumulative {
                return i;
            }
        }
    }
    last_positive
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uncertainty_is_population_variance_summed_over_dims() {
        // 2 members, 1 candidate, 2 dims: values (1, 3) and (0, 4): variances 1 and 4.
        let predictions = [1.0, 0.0, 3.0, 4.0];
        let mut out = [0.0];
        uncertainty(&predictions, 2, 1, 2, &mut out).unwrap();
        assert_eq!(out, [5.0]);
    }

    #[test]
    fn uncertainty_checks_lengths() {
        let mut out = [0.0; 2];
        let err = uncertainty(&[0.0; 5], 2, 2, 1, &mut out).unwrap_err();
        assert!(matches!(
            err,
            SelectError::Length {
                what: "predictions",
                ..
            }
        ));
    }

    #[test]
    fn gibbs_min_max_maps_extremes_to_zero_and_one_over_t() {
        let mut p = [0.0; 3];
        gibbs(&[2.0, 4.0, 3.0], 0.5, Normalisation::MinMax, &mut p).unwrap();
        let e = libm::expf;
        let z = e(0.0) + e(2.0) + e(1.0);
        for (got, want) in p.iter().zip([e(0.0) / z, e(2.0) / z, e(1.0) / z]) {
            assert!((got - want).abs() < 1e-6);
        }
    }

    #[test]
    fn gibbs_of_equal_uncertainties_is_uniform_under_every_normalisation() {
        for norm in [
            Normalisation::MinMax,
            Normalisation::ZScore,
            Normalisation::None,
        ] {
            let mut p = [0.0; 4];
            gibbs(&[7.0; 4], 1.0, norm, &mut p).unwrap();
            assert!(
                p.iter().all(|&x| (x - 0.25).abs() < 1e-6),
                "{norm:?}: {p:?}"
            );
        }
    }

    #[test]
    fn gibbs_survives_huge_raw_uncertainties() {
        let mut p = [0.0; 2];
        gibbs(&[1e30, 0.0], 1e-5, Normalisation::MinMax, &mut p).unwrap();
        assert_eq!(p, [1.0, 0.0]);
        assert!(gibbs(&[f32::MAX, 0.0], 1e-30, Normalisation::None, &mut p).is_err());
    }

    #[test]
    fn non_finite_inputs_are_errors() {
        let mut p = [0.0; 2];
        assert!(matches!(
            gibbs(&[f32::NAN, 0.0], 1.0, Normalisation::MinMax, &mut p),
            Err(SelectError::NonFinite { .. })
        ));
        assert_eq!(
            gibbs(&[0.0, 0.0], 0.0, Normalisation::MinMax, &mut p),
            Err(SelectError::Temperature)
        );
        assert!(q_uncertainty(&[f32::INFINITY], &[0.0], 1.0, Normalisation::None).is_err());
    }

    #[test]
    fn q_uncertainty_takes_argmax_and_lowest_index_on_ties() {
        for norm in [
            Normalisation::None,
            Normalisation::MinMax,
            Normalisation::ZScore,
        ] {
            assert_eq!(
                q_uncertainty(&[1.0, 2.0, 1.5], &[0.0, 0.0, 3.0], 1.0, norm),
                Ok(2),
                "{norm:?}"
            );
            assert_eq!(q_uncertainty(&[1.0, 1.0], &[0.0, 0.0], 1.0, norm), Ok(0));
        }
    }

    #[test]
    fn normalised_q_uncertainty_is_scale_free_and_raw_is_not() {
        // Q in return units dwarfs u unless both are normalised over the candidates.
        let q = [1000.0, 1010.0, 1005.0];
        let u = [0.01, 0.02, 0.08];
        assert_eq!(q_uncertainty(&q, &u, 1.0, Normalisation::None), Ok(1));
        assert_eq!(q_uncertainty(&q, &u, 1.0, Normalisation::ZScore), Ok(2));
        // Rescaling Q or u does not change a normalised choice.
        let q_scaled = q.map(|x| x * 1e-3);
        let u_scaled = u.map(|x| x * 1e3);
        for norm in [Normalisation::MinMax, Normalisation::ZScore] {
            assert_eq!(
                q_uncertainty(&q, &u, 1.0, norm),
                q_uncertainty(&q_scaled, &u_scaled, 1.0, norm)
            );
        }
    }

    #[test]
    fn bounded_ties_in_distance_go_to_the_lowest_index() {
        // Two identical candidates, both at the mean: whichever is drawn, index 0 wins if drawn.
        let candidates = [0.5, 0.5, 0.5];
        let mut rng = Rng::new(9);
        let params = SelectionParams {
            draws: 50,
            ..SelectionParams::default()
        };
        let mut scratch = [0.0; 3];
        let i = bounded(
            &candidates,
            1,
            &[0.5],
            &[0.0; 3],
            &params,
            &mut rng,
            &mut scratch,
        )
        .unwrap();
        assert_eq!(i, 0);
    }

    #[test]
    fn authors_with_full_mix_on_one_hot_uncertainty_prefers_it() {
        let mut rng = Rng::new(5);
        let mut scratch = [0.0; 3];
        let mut hits = 0;
        for _ in 0..1000 {
            if authors(
                &[0.0; 3],
                &[0.0, 50.0, 0.0],
                1.0,
                Sampler::InverseCdf,
                &mut rng,
                &mut scratch,
            )
            .unwrap()
                == 1
            {
                hits += 1;
            }
        }
        // softmax(u) is one-hot, so the mixed logits are (0, 1, 0): p_1 = e / (e + 2) ~ 0.576.
        assert!((hits as f32 / 1000.0 - 0.576).abs() < 0.06, "{hits}");
    }

    #[test]
    fn both_samplers_draw_the_distribution_and_never_a_zero_mass_index() {
        let p = [0.1, 0.0, 0.6, 0.3];
        for sampler in [Sampler::InverseCdf, Sampler::Gumbel] {
            let mut rng = Rng::new(8);
            let mut counts = [0usize; 4];
            let trials = 40_000;
            for _ in 0..trials {
                counts[draw(&p, sampler, &mut rng)] += 1;
            }
            assert_eq!(counts[1], 0, "{sampler:?}");
            for (c, p) in counts.iter().zip(p) {
                // 4 standard errors of a frequency near 0.5 over 40 000 draws: 0.01.
                let f = *c as f32 / trials as f32;
                assert!((f - p).abs() < 0.01, "{sampler:?}: {counts:?}");
            }
        }
    }

    #[test]
    fn a_gumbel_draw_takes_n_uniforms_whatever_the_probabilities() {
        let mut a = Rng::new(3);
        let mut b = a.clone();
        draw(&[1.0, 0.0, 0.0], Sampler::Gumbel, &mut a);
        draw(&[0.2, 0.3, 0.5], Sampler::Gumbel, &mut b);
        let mut c = Rng::new(3);
        (0..3).for_each(|_| {
            c.uniform();
        });
        assert_eq!((a.state(), b.state()), (c.state(), c.state()));
    }

    #[test]
    fn on_shared_uniforms_the_race_follows_a_nearby_distribution_and_the_inverse_cdf_does_not() {
        // p uniform over 100 candidates, q the same with every mass moved by up to +-5 %: a
        // rounded copy of p. Sum min / sum max, the race's lower bound on drawing the same index
        // on the same uniforms, is about 0.975 here; the inverse CDF on one shared uniform
        // disagrees wherever the accumulated shifts move an interval's edge past it.
        let n = 100;
        let mut noise = Rng::new(1);
        let p = std::vec![1.0 / n as f32; n];
        let mut q: std::vec::Vec<f32> = p
            .iter()
            .map(|x| x * (1.0 + 0.1 * (noise.uniform() - 0.5)))
            .collect();
        let total: f32 = q.iter().sum();
        q.iter_mut().for_each(|x| *x /= total);
        let (min, max) = p.iter().zip(&q).fold((0.0, 0.0), |(lo, hi), (a, b)| {
            (lo + a.min(*b), hi + a.max(*b))
        });
        let bound = min / max;
        let rate = |sampler| {
            let mut rng = Rng::new(2);
            let trials = 4000;
            let same = (0..trials)
                .filter(|_| {
                    let mut copy = rng.clone();
                    draw(&p, sampler, &mut rng) == draw(&q, sampler, &mut copy)
                })
                .count();
            same as f32 / trials as f32
        };
        let (race, inverse) = (rate(Sampler::Gumbel), rate(Sampler::InverseCdf));
        // 3 standard errors of a rate near 0.97 over 4 000 trials: 0.008.
        assert!(race >= bound - 0.008, "race {race}, bound {bound}");
        // Measured: 0.985 against 0.908, the inverse CDF disagreeing nearly four times as often.
        assert!(inverse < race - 0.05, "inverse CDF {inverse}, race {race}");
    }
}
