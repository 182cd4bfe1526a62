//! Error-compensating rounding of a layer's integer weights (GPTQ: Frantar et al., "GPTQ: Accurate
//! Post-Training Quantization for Generative Pre-trained Transformers", ICLR 2023).
//!
//! Rounding each weight to its nearest level minimises each weight's own error; what the robot
//! sees is the layer's output `W x`. GPTQ rounds a row's columns in order and spreads each
//! column's rounding error over the columns not yet rounded, weighted by the inverse of the
//! calibration inputs' second moment `H = sum x x^T`, which greedily minimises the row's output
//! error `sum_x (w x - q x)^2` on the calibration set. The grid (each row's scale, each column's
//! unit) is unchanged, so the file, the reader and the kernels are too. Measured on trained runs
//! (core README, "Faithfulness on trained runs"), the ensemble's 8-bit weights were what limited
//! its fidelity, and this rounding removes most of that error.

use std::vec;
use std::vec::Vec;

/// Dampening added to `H`'s diagonal, as a fraction of its mean diagonal (the paper's 1 %): keeps
/// the inverse well conditioned where inputs are nearly collinear or rarely non-zero.
const DAMPING: f64 = 0.01;

/// How one layer's rows are rounded onto their grid.
pub(super) struct Rounding {
    n: usize,
    /// Upper Cholesky factor `U` of `H^-1 = U^T U` (`n x n`, row-major); `None` rounds to nearest.
    factor: Option<Vec<f64>>,
}

impl Rounding {
    /// Round to nearest (format version 1's quantiser).
    pub(super) fn nearest(n: usize) -> Self {
        Self { n, factor: None }
    }

    /// GPTQ against `inputs`, the layer's calibration inputs in the units its folded weights
    /// multiply (`n` values each). Falls back to nearest when there are none or `H` is not
    /// positive definite even dampened (it always is once dampened, short of NaNs).
    pub(super) fn gptq<'a>(n: usize, inputs: impl IntoIterator<Item = &'a [f64]>) -> Self {
        let mut h = vec![0.0f64; n * n];
        let mut count = 0usize;
        for x in inputs {
            count += 1;
            for (i, &xi) in x.iter().enumerate().take(n) {
                // Post-ReLU inputs are often zero: skip their rows of the outer product.
                if xi == 0.0 {
                    continue;
                }
                for (hij, &xj) in h[i * n..(i + 1) * n].iter_mut().zip(x) {
                    *hij += xi * xj;
                }
            }
        }
        if count == 0 || n == 0 {
            return Self::nearest(n);
        }
        let factor = inverse_factor(&mut h, n);
        Self { n, factor }
    }

    /// `row` (`n` folded weights) as integer levels of `units[k]` per column, each in
    /// `[-max_level, max_level]` (127 for int8 weights, `2^(W-1) - 1` for `W`-bit ones).
    pub(super) fn round(&self, row: &[f64], units: &[f64], max_level: i32) -> Vec<i32> {
        self.round_within(row, units, &vec![max_level; row.len()])
    }

    /// [`Self::round`] with a bound per column, `[-max_levels[k], max_levels[k]]`.
    pub(super) fn round_within(&self, row: &[f64], units: &[f64], max_levels: &[i32]) -> Vec<i32> {
        let level = |w: f64, unit: f64, max: i32| {
            let max = f64::from(max);
            (w / unit).round().clamp(-max, max)
        };
        let Some(u) = &self.factor else {
            return row
                .iter()
                .zip(units)
                .zip(max_levels)
                .map(|((&w, &unit), &max)| level(w, unit, max) as i32)
                .collect();
        };
        let n = self.n;
        let mut w = row.to_vec();
        let mut q = Vec::with_capacity(n);
        for j in 0..n {
            let l = level(w[j], units[j], max_levels[j]);
            q.push(l as i32);
            let error = (w[j] - l * units[j]) / u[j * n + j];
            for (wk, &ujk) in w[j + 1..].iter_mut().zip(&u[j * n + j + 1..(j + 1) * n]) {
                *wk -= error * ujk;
            }
        }
        q
    }
}

/// The upper Cholesky factor of the inverse of the dampened `h` (`n x n`, symmetric positive
/// semi-definite; modified in place); `None` if a pivot is not positive.
fn inverse_factor(h: &mut [f64], n: usize) -> Option<Vec<f64>> {
    let mean_diagonal = (0..n).map(|i| h[i * n + i]).sum::<f64>() / n as f64;
    for i in 0..n {
        // An input that is zero on every calibration state: its weight is rounded alone.
        if h[i * n + i] == 0.0 {
            h[i * n + i] = 1.0;
        }
        h[i * n + i] += DAMPING * mean_diagonal;
    }
    let l = cholesky(h, n)?;
    // L^-1 (lower triangular), then H^-1 = L^-T L^-1.
    let mut inv = vec![0.0; n * n];
    for i in 0..n {
        inv[i * n + i] = 1.0 / l[i * n + i];
        for j in 0..i {
            let s: f64 = (j..i).map(|k| l[i * n + k] * inv[k * n + j]).sum();
            inv[i * n + j] = -s / l[i * n + i];
        }
    }
    let mut h_inv = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..n {
            h_inv[i * n + j] = (i.max(j)..n).map(|k| inv[k * n + i] * inv[k * n + j]).sum();
        }
    }
    // H^-1 = L' L'^T with L' lower, so U = L'^T is upper and H^-1 = U^T U.
    let lower = cholesky(&h_inv, n)?;
    let mut u = vec![0.0; n * n];
    for i in 0..n {
        for j in i..n {
            u[i * n + j] = lower[j * n + i];
        }
    }
    Some(u)
}

/// The lower Cholesky factor `L` of `a = L L^T`; `None` if a pivot is not positive.
fn cholesky(a: &[f64], n: usize) -> Option<Vec<f64>> {
    let mut l = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..=i {
            let s = a[i * n + j] - (0..j).map(|k| l[i * n + k] * l[j * n + k]).sum::<f64>();
            if i == j {
                if s.is_nan() || s <= 0.0 {
                    return None;
                }
                l[i * n + i] = s.sqrt();
            } else {
                l[i * n + j] = s / l[j * n + j];
            }
        }
    }
    Some(l)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Rng;

    /// On correlated inputs, GPTQ's rounding of a row gives a smaller output error over those
    /// inputs than rounding each weight to nearest, on the same grid and within int8.
    #[test]
    fn gptq_rounding_has_a_smaller_output_error_than_nearest() {
        let (n, k) = (24, 400);
        let mut rng = Rng::new(5);
        // Inputs with a shared component (trained layers' inputs are strongly correlated).
        let inputs: Vec<Vec<f64>> = (0..k)
            .map(|_| {
                let common = f64::from(rng.normal());
                (0..n)
                    .map(|_| (common + 0.3 * f64::from(rng.normal())).max(0.0) * 100.0)
                    .collect()
            })
            .collect();
        let gptq = Rounding::gptq(n, inputs.iter().map(Vec::as_slice));
        let nearest = Rounding::nearest(n);
        let (mut better, rows) = (0, 20);
        for _ in 0..rows {
            let row: Vec<f64> = (0..n).map(|_| f64::from(rng.normal())).collect();
            let max = row.iter().fold(0.0f64, |m, w| m.max(w.abs()));
            let units = vec![max / 127.0; n];
            let error = |q: &[i32]| -> f64 {
                inputs
                    .iter()
                    .map(|x| {
                        let e: f64 = (0..n)
                            .map(|j| (row[j] - f64::from(q[j]) * units[j]) * x[j])
                            .sum();
                        e * e
                    })
                    .sum()
            };
            let (g, r) = (
                gptq.round(&row, &units, 127),
                nearest.round(&row, &units, 127),
            );
            assert!(g.iter().all(|&q| (-127..=127).contains(&q)));
            better += usize::from(error(&g) < 0.5 * error(&r));
        }
        assert!(better >= rows * 3 / 4, "{better} of {rows}");
    }

    #[test]
    fn no_inputs_or_a_constant_zero_input_still_round() {
        let none = Rounding::gptq(3, core::iter::empty());
        assert_eq!(
            none.round(&[1.0, -2.0, 0.26], &[1.0, 1.0, 0.5], 127),
            [1, -2, 1]
        );
        // The level bound is the grid's: 12-bit weights reach 2047, int8 ones stop at 127.
        assert_eq!(
            none.round(&[300.0, -3000.0], &[1.0, 1.0], 2047),
            [300, -2047]
        );
        assert_eq!(none.round(&[300.0, -3000.0], &[1.0, 1.0], 127), [127, -127]);
        let zeros = [vec![0.0, 1.0], vec![0.0, 2.0]];
        let r = Rounding::gptq(2, zeros.iter().map(Vec::as_slice));
        assert_eq!(r.round(&[3.0, 5.0], &[1.0, 1.0], 127), [3, 5]);
    }
}
