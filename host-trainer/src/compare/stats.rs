//! The statistics `bex compare` prints beside Welch's interval, as pure functions of final returns:
//! percentile and stratified bootstrap intervals, the interquartile mean and the probability of
//! improvement (Agarwal et al. 2021, "Deep RL at the edge of the statistical precipice"), the
//! seeds a test would need (normal approximation of the power of a two-sample test), and Fisher's
//! exact test of a 2 × 2 table (escape rates of a bimodal outcome).
//!
//! Every bootstrap draws from its own generator seeded with [`BOOTSTRAP_SEED`], so the same runs
//! print the same intervals, whatever else is compared beside them.
use rand::{Rng as _, SeedableRng as _};
use rand_pcg::Pcg64Mcg;

/// Resamples of every bootstrap `bex compare` prints.
pub const RESAMPLES: usize = 10_000;

/// The seed of every bootstrap's generator.
pub const BOOTSTRAP_SEED: u64 = 2021;

/// z_{0.975}, two-sided α = 0.05, as the normal approximation of power is written.
const Z_ALPHA: f64 = 1.96;
/// z_{0.80}, power 0.8.
const Z_POWER: f64 = 0.84;

/// A confidence interval's bounds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Interval {
    pub low: f64,
    pub high: f64,
}

impl Interval {
    pub fn contains(&self, x: f64) -> bool {
        self.low <= x && x <= self.high
    }
}

fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len() as f64
}

/// The `p` quantile of ascending `sorted` values, linear between order statistics (Hyndman and
/// Fan's type 7, the default of R and NumPy).
pub fn quantile(sorted: &[f64], p: f64) -> f64 {
    let h = (sorted.len() - 1) as f64 * p;
    let below = h.floor() as usize;
    let above = (below + 1).min(sorted.len() - 1);
    sorted[below] + (h - below as f64) * (sorted[above] - sorted[below])
}

/// The percentile bootstrap interval at `level` (e.g. 0.95) of `statistic` over `strata`: each
/// resample draws every sample `strata[s][g]` (stratum s, e.g. a task; group g, e.g. a method)
/// with replacement at its own size, independently of the others, so every stratum and group
/// keeps its run count. One stratum of two groups is the ordinary two-sample bootstrap.
/// Deterministic: the generator is seeded with `seed`.
pub fn stratified_bootstrap(
    strata: &[Vec<&[f64]>],
    statistic: impl Fn(&[Vec<Vec<f64>>]) -> f64,
    resamples: usize,
    level: f64,
    seed: u64,
) -> Interval {
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let mut resample: Vec<Vec<Vec<f64>>> = strata
        .iter()
        .map(|groups| groups.iter().map(|g| Vec::with_capacity(g.len())).collect())
        .collect();
    let mut statistics: Vec<f64> = (0..resamples)
        .map(|_| {
            for (groups, drawn) in strata.iter().zip(&mut resample) {
                for (sample, drawn) in groups.iter().zip(drawn) {
                    drawn.clear();
                    drawn.extend(
                        (0..sample.len()).map(|_| sample[rng.random_range(0..sample.len())]),
                    );
                }
            }
            statistic(&resample)
        })
        .collect();
    statistics.sort_by(f64::total_cmp);
    let tail = (1.0 - level) / 2.0;
    Interval {
        low: quantile(&statistics, tail),
        high: quantile(&statistics, 1.0 - tail),
    }
}

/// The percentile bootstrap interval of mean(a) - mean(b), each group resampled with replacement
/// at its own size. With 3-5 seeds it is too narrow (it takes the seeds for the population):
/// print it beside Welch's interval, never instead of it.
pub fn bootstrap_difference(a: &[f64], b: &[f64], resamples: usize, level: f64) -> Interval {
    stratified_bootstrap(
        &[vec![a, b]],
        |s| mean(&s[0][0]) - mean(&s[0][1]),
        resamples,
        level,
        BOOTSTRAP_SEED,
    )
}

/// The interquartile mean: the mean of the middle 50 % of the values. Each of the n sorted values
/// holds 1/n of the probability mass and weighs by the part of it between the 25 % and 75 %
/// points, so a count that is not a multiple of 4 gives the values at the cuts a fractional
/// weight (n = 5: weights 0, 3/4, 1, 3/4, 0). NaN for no values.
pub fn interquartile_mean(xs: &[f64]) -> f64 {
    let mut sorted = xs.to_vec();
    sorted.sort_by(f64::total_cmp);
    // In units of one value's mass, the middle half is [n/4, 3n/4]; value i holds [i, i + 1].
    let n = sorted.len() as f64;
    let (low, high) = (0.25 * n, 0.75 * n);
    let (mut sum, mut weight) = (0.0, 0.0);
    for (i, x) in sorted.iter().enumerate() {
        let w = ((i as f64 + 1.0).min(high) - (i as f64).max(low)).max(0.0);
        sum += w * x;
        weight += w;
    }
    sum / weight
}

/// P(X > Y): the fraction of pairs (x from `x`, y from `y`) with x > y, ties counting 1/2 (the
/// Mann-Whitney U statistic over the number of pairs).
pub fn probability_of_improvement(x: &[f64], y: &[f64]) -> f64 {
    let wins: f64 = x
        .iter()
        .flat_map(|a| {
            y.iter().map(move |b| match a.partial_cmp(b) {
                Some(std::cmp::Ordering::Greater) => 1.0,
                Some(std::cmp::Ordering::Equal) => 0.5,
                _ => 0.0,
            })
        })
        .sum();
    wins / (x.len() * y.len()) as f64
}

/// The pooled standard deviation of two samples, sqrt(((n_a - 1) s_a² + (n_b - 1) s_b²) /
/// (n_a + n_b - 2)), s the sample standard deviations.
pub fn pooled_std(a: &[f64], b: &[f64]) -> f64 {
    let squares = |xs: &[f64]| {
        let m = mean(xs);
        xs.iter().map(|x| (x - m).powi(2)).sum::<f64>()
    };
    ((squares(a) + squares(b)) / (a.len() + b.len() - 2) as f64).sqrt()
}

/// Seeds per group a two-sided test at α = 0.05 needs to detect a difference `delta` with power
/// 0.8, given the standard deviation `sigma`: the normal approximation n = 2 (1.96 + 0.84)² σ² /
/// Δ², rounded up (the exact t calculation adds 1-3 seeds when n is small), and at least 2, the
/// fewest a standard deviation needs. None when Δ = 0 (no number of seeds detects it).
pub fn seeds_for_power(delta: f64, sigma: f64) -> Option<u64> {
    if delta == 0.0 || !delta.is_finite() || !sigma.is_finite() {
        return None;
    }
    let n = 2.0 * (Z_ALPHA + Z_POWER).powi(2) * sigma * sigma / (delta * delta);
    // A relative allowance, so float rounding just above an exact integer does not add a seed.
    Some(((n * (1.0 - 1e-12)).ceil() as u64).max(2))
}

/// [`seeds_for_power`] at the observed difference mean(a) - mean(b) and pooled standard deviation;
/// None when either group has fewer than 2 seeds or the difference is 0.
pub fn seeds_for_observed_power(a: &[f64], b: &[f64]) -> Option<u64> {
    if a.len() < 2 || b.len() < 2 {
        return None;
    }
    seeds_for_power(mean(a) - mean(b), pooled_std(a, b))
}

/// ln C(n, k).
fn ln_choose(n: u64, k: u64) -> f64 {
    use super::ln_gamma;
    ln_gamma(n as f64 + 1.0) - ln_gamma(k as f64 + 1.0) - ln_gamma((n - k) as f64 + 1.0)
}

/// The two-sided p of Fisher's exact test on the 2 × 2 table [[a, b], [c, d]]: under the
/// hypergeometric law of tables with the observed margins, the total probability of the tables no
/// more probable than the observed one (as R's `fisher.test`, with its relative tolerance of 1e-7
/// for tables as probable as the observed one).
pub fn fisher_exact(a: u64, b: u64, c: u64, d: u64) -> f64 {
    let (row, col, n) = (a + b, a + c, a + b + c + d);
    let probability =
        |k: u64| (ln_choose(col, k) + ln_choose(n - col, row - k) - ln_choose(n, row)).exp();
    let observed = probability(a);
    let p: f64 = (row.saturating_sub(n - col)..=row.min(col))
        .map(probability)
        .filter(|&p| p <= observed * (1.0 + 1e-7))
        .sum();
    p.min(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantile_interpolates_between_order_statistics() {
        let xs = [1.0, 2.0, 4.0, 8.0];
        assert_eq!(quantile(&xs, 0.0), 1.0);
        assert_eq!(quantile(&xs, 1.0), 8.0);
        // h = 3 p: p = 0.5 -> between 2 and 4; p = 0.9 -> 4 + 0.7 (8 - 4).
        assert_eq!(quantile(&xs, 0.5), 3.0);
        assert!((quantile(&xs, 0.9) - 6.8).abs() < 1e-12);
        assert_eq!(quantile(&[5.0], 0.975), 5.0);
    }

    #[test]
    fn fisher_exact_matches_the_hypergeometric_sums() {
        // [[3, 0], [0, 3]]: P(a = k) = C(3, k) C(3, 3 - k) / 20 = 1, 9, 9, 1 (/ 20): 2 / 20.
        assert!((fisher_exact(3, 0, 0, 3) - 0.1).abs() < 1e-12);
        // [[8, 0], [0, 8]]: 2 / C(16, 8) = 2 / 12870.
        assert!((fisher_exact(8, 0, 0, 8) - 2.0 / 12870.0).abs() < 1e-12);
        assert!((fisher_exact(0, 8, 8, 0) - 2.0 / 12870.0).abs() < 1e-12);
        // Fisher's tea: [[3, 1], [1, 3]], P = 1, 16, 36, 16, 1 (/ 70): all but the middle one.
        assert!((fisher_exact(3, 1, 1, 3) - 34.0 / 70.0).abs() < 1e-12);
        // An unbalanced table (R: fisher.test(matrix(c(1, 11, 9, 3), 2))$p.value = 0.002759456).
        assert!((fisher_exact(1, 9, 11, 3) - 0.002_759_456).abs() < 1e-9);
        // Nothing to tell apart: every table is the observed one.
        assert_eq!(fisher_exact(3, 0, 3, 0), 1.0);
        assert_eq!(fisher_exact(0, 0, 0, 0), 1.0);
        assert!((fisher_exact(2, 1, 1, 2) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn interquartile_mean_weighs_the_cuts() {
        // A multiple of 4: the middle two of four, the middle four of eight.
        assert_eq!(interquartile_mean(&[4.0, 1.0, 3.0, 100.0]), 3.5);
        assert_eq!(
            interquartile_mean(&[0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 1000.0]),
            3.5
        );
        // n = 5: weights 0, 3/4, 1, 3/4, 0 over a total of 5/2.
        let five = interquartile_mean(&[10.0, 0.0, 1.0, 2.0, 3.0]);
        assert!((five - (0.75 * 1.0 + 2.0 + 0.75 * 3.0) / 2.5).abs() < 1e-12);
        // n = 6: weights 0, 1/2, 1, 1, 1/2, 0 over 3 (a 25 % trimmed mean dropping one value
        // from each end would give (0 + 0 + 1 + 10) / 4 = 2.75).
        let six = interquartile_mean(&[0.0, 0.0, 0.0, 1.0, 10.0, 100.0]);
        assert!((six - 2.0).abs() < 1e-12, "{six}");
        // n = 3: weights 1/4, 1, 1/4 over 3/2.
        let three = interquartile_mean(&[0.0, 1.0, 10.0]);
        assert!((three - 3.5 / 1.5).abs() < 1e-12, "{three}");
        assert_eq!(interquartile_mean(&[7.0]), 7.0);
    }

    #[test]
    fn probability_of_improvement_counts_ties_as_half() {
        // Pairs: 3 > 1, 3 = 3, 4 > 1, 4 > 3.
        assert_eq!(
            probability_of_improvement(&[3.0, 4.0], &[1.0, 3.0]),
            3.5 / 4.0
        );
        assert_eq!(
            probability_of_improvement(&[1.0, 3.0], &[3.0, 4.0]),
            0.5 / 4.0
        );
        assert_eq!(probability_of_improvement(&[2.0, 2.0], &[2.0]), 0.5);
        assert_eq!(
            probability_of_improvement(&[5.0, 6.0, 7.0], &[1.0, 2.0]),
            1.0
        );
    }

    #[test]
    fn seeds_for_power_by_the_normal_approximation() {
        // 2 (1.96 + 0.84)² = 15.68: σ = 10, Δ = 5 gives 62.72, so 63 seeds.
        assert_eq!(seeds_for_power(5.0, 10.0), Some(63));
        assert_eq!(seeds_for_power(-5.0, 10.0), Some(63));
        // Exactly 15.68 · 5.5² / 1.4² = 242, which floats compute as 242.00000000000003:
        // rounding up must not add a seed.
        assert_eq!(seeds_for_power(1.4, 5.5), Some(242));
        assert_eq!(seeds_for_power(1.0, 5.0), Some(392));
        // σ = Δ: 15.68, 16 seeds; a large effect still needs 2.
        assert_eq!(seeds_for_power(3.0, 3.0), Some(16));
        assert_eq!(seeds_for_power(100.0, 1.0), Some(2));
        assert_eq!(seeds_for_power(0.0, 1.0), None);
        // Pooled: a = 1, 2, 3 (s² = 1), b = 4, 6, 8 (s² = 4), σ² = 5 / 2, Δ = -4:
        // 15.68 · 2.5 / 16 = 2.45, 3 seeds.
        assert!((pooled_std(&[1.0, 2.0, 3.0], &[4.0, 6.0, 8.0]) - 2.5f64.sqrt()).abs() < 1e-12);
        assert_eq!(
            seeds_for_observed_power(&[1.0, 2.0, 3.0], &[4.0, 6.0, 8.0]),
            Some(3)
        );
        // Unequal sizes weigh each variance by its degrees of freedom: (2 · 1 + 1 · 8) / 3.
        assert!((pooled_std(&[1.0, 2.0, 3.0], &[0.0, 4.0]) - (10.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(seeds_for_observed_power(&[1.0], &[2.0, 3.0]), None);
        assert_eq!(seeds_for_observed_power(&[1.0, 3.0], &[3.0, 1.0]), None);
    }

    #[test]
    fn bootstrap_of_a_difference_is_deterministic_and_covers_the_estimate() {
        let (a, b) = ([12.0, 15.0, 11.0, 14.0, 18.0], [10.0, 9.0, 13.0, 8.0, 11.0]);
        let ci = bootstrap_difference(&a, &b, RESAMPLES, 0.95);
        assert_eq!(ci, bootstrap_difference(&a, &b, RESAMPLES, 0.95));
        let estimate = mean(&a) - mean(&b);
        assert!(ci.contains(estimate) && ci.low < ci.high, "{ci:?}");
        // The bootstrap takes the seeds for the population: with n = 5 its interval is narrower
        // than Welch's.
        let welch = super::super::welch(&a, &b, 0.95);
        assert!(
            welch.low < ci.low && ci.high < welch.high,
            "{ci:?} {welch:?}"
        );
        // Constant groups have one resample: the interval is the point.
        let point = bootstrap_difference(&[3.0, 3.0], &[1.0, 1.0, 1.0], RESAMPLES, 0.95);
        assert_eq!(
            point,
            Interval {
                low: 2.0,
                high: 2.0
            }
        );
        // a = 0, 1 resamples to a mean of 0, 1/2, 1 (probabilities 1/4, 1/2, 1/4): the 2.5 and
        // 97.5 percentiles are 0 and 1.
        let two = bootstrap_difference(&[0.0, 1.0], &[0.0], RESAMPLES, 0.95);
        assert_eq!(
            two,
            Interval {
                low: 0.0,
                high: 1.0
            }
        );
    }

    #[test]
    fn bootstrap_approaches_the_normal_interval_for_many_seeds() {
        // 40 values 0..39 against 40 zeros: the plug-in standard error of the difference of means
        // is the population sd of 0..39 over sqrt(40), sqrt((40² - 1) / 12 / 40) = 3.6510; the
        // percentile interval is close to the estimate ± 1.96 of it.
        let a: Vec<f64> = (0..40).map(f64::from).collect();
        let b = vec![0.0; 40];
        let ci = bootstrap_difference(&a, &b, RESAMPLES, 0.95);
        let se = ((1600.0f64 - 1.0) / 12.0 / 40.0).sqrt();
        for (bound, expected) in [(ci.low, 19.5 - 1.96 * se), (ci.high, 19.5 + 1.96 * se)] {
            assert!((bound - expected).abs() < 0.05 * 1.96 * se, "{ci:?}");
        }
    }

    #[test]
    fn stratified_bootstrap_resamples_within_each_stratum() {
        // Two strata whose values never mix: every resample keeps one value from each, so the
        // mean of a resample of {0, 0} and {10, 10} is always 5; were strata pooled, some resamples
        // would draw two tens or two zeros.
        let strata: Vec<Vec<&[f64]>> = vec![vec![&[0.0, 0.0]], vec![&[10.0, 10.0]]];
        let pooled_mean = |s: &[Vec<Vec<f64>>]| {
            let all: Vec<f64> = s.iter().flat_map(|t| t[0].iter().copied()).collect();
            mean(&all)
        };
        let ci = stratified_bootstrap(&strata, pooled_mean, 1000, 0.95, 7);
        assert_eq!(
            ci,
            Interval {
                low: 5.0,
                high: 5.0
            }
        );
        // Stratum sizes are kept: {0, 1} and {0, 0, 0, 1} resample to means in [0, 1].
        let strata: Vec<Vec<&[f64]>> = vec![vec![&[0.0, 1.0]], vec![&[0.0, 0.0, 0.0, 1.0]]];
        let sizes = stratified_bootstrap(
            &strata,
            |s| (s[0][0].len() * 10 + s[1][0].len()) as f64,
            100,
            0.95,
            7,
        );
        assert_eq!(
            sizes,
            Interval {
                low: 24.0,
                high: 24.0
            }
        );
        // A different seed is a different interval; the same seed the same one.
        let strata: Vec<Vec<&[f64]>> = vec![vec![&[0.0, 1.0, 2.0, 5.0]], vec![&[1.0, 3.0, 9.0]]];
        let run = |seed| stratified_bootstrap(&strata, pooled_mean, 200, 0.9, seed);
        assert_eq!(run(1), run(1));
        assert_ne!(run(1), run(2));
    }
}
