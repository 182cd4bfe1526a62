//! Order statistics of per-tick costs (latency in microseconds, instruction counts).
//!
//! Owns the one definition of p50/p99 used in every table and report: nearest rank on the
//! sorted samples, so a reported percentile is always a cost that was actually observed.

use serde::Serialize;

/// p50, p99, max and mean of a sample.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Summary {
    /// Median (nearest rank).
    pub p50: f64,
    /// 99th percentile (nearest rank).
    pub p99: f64,
    /// Largest sample.
    pub max: f64,
    /// Arithmetic mean.
    pub mean: f64,
    /// Number of samples.
    pub count: usize,
}

impl Summary {
    /// Summarises `samples`; `None` when there are none.
    pub fn of(samples: &[f64]) -> Option<Self> {
        if samples.is_empty() {
            return None;
        }
        let mut sorted = samples.to_vec();
        sorted.sort_by(f64::total_cmp);
        let rank =
            |p: f64| sorted[((p * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1];
        Some(Self {
            p50: rank(0.50),
            p99: rank(0.99),
            max: sorted[sorted.len() - 1],
            mean: sorted.iter().sum::<f64>() / sorted.len() as f64,
            count: sorted.len(),
        })
    }

    /// The same summary with every statistic multiplied by `factor` (unit conversion).
    pub fn scaled(&self, factor: f64) -> Self {
        Self {
            p50: self.p50 * factor,
            p99: self.p99 * factor,
            max: self.max * factor,
            mean: self.mean * factor,
            ..*self
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_nearest_rank_samples() {
        let samples: Vec<f64> = (1..=200).map(f64::from).rev().collect();
        let s = Summary::of(&samples).unwrap();
        assert_eq!((s.p50, s.p99, s.max, s.count), (100.0, 198.0, 200.0, 200));
        assert!((s.mean - 100.5).abs() < 1e-12);
    }

    #[test]
    fn a_single_sample_is_every_percentile() {
        let s = Summary::of(&[7.0]).unwrap();
        assert_eq!((s.p50, s.p99, s.max), (7.0, 7.0, 7.0));
    }

    #[test]
    fn no_samples_have_no_summary() {
        assert!(Summary::of(&[]).is_none());
    }
}
