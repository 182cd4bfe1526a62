//! Integer arithmetic of the int8 layers: TFLite's fixed-point requantisation and the dot product.
//!
//! Owns the bit-level definition of "int8 inference" in bex: weights int8 symmetric per output
//! row, activations int8 with a per-layer scale and zero point, int32 accumulators, and
//! requantisation by a Q31 multiplier and a power-of-two shift, rounding exactly as TFLite's
//! `MultiplyByQuantizedMultiplier` (so a core without an FPU computes the same hidden layers).
//! Everything is pure integer arithmetic with no overflow-dependent behaviour, so the host and
//! the Cortex-M4 produce identical bits. Nothing here may allocate, panic or use floats.

/// TFLite's `SaturatingRoundingDoublingHighMul`: `a * b / 2^31` rounded to nearest (ties toward
/// +infinity, as the C++ reference computes it), saturating the one
/// overflowing case `a = b = i32::MIN`.
#[inline(always)]
pub fn saturating_rounding_doubling_high_mul(a: i32, b: i32) -> i32 {
    // TFLite computes trunc((ab + nudge) / 2^31) with nudge = 2^30 for ab >= 0 and 1 - 2^30
    // otherwise; for a negative ab that equals floor((ab + 2^30) / 2^31) too, so one add and an
    // arithmetic shift give the same value for every input. The only result above i32::MAX is
    // i32::MIN * i32::MIN's 2^31, which the min saturates as TFLite does.
    let ab = i64::from(a) * i64::from(b);
    ((ab + (1 << 30)) >> 31).min(i64::from(i32::MAX)) as i32
}

/// TFLite's `RoundingDivideByPOT`: `x / 2^exponent` rounded half away from zero, `exponent <= 31`.
#[inline(always)]
pub fn rounding_divide_by_pot(x: i32, exponent: u32) -> i32 {
    let exponent = exponent.min(31);
    let mask = ((1u32 << exponent) - 1) as i32;
    let remainder = x & mask;
    let threshold = (mask >> 1) + i32::from(x < 0);
    (x >> exponent) + i32::from(remainder > threshold)
}

/// TFLite's `MultiplyByQuantizedMultiplier`: `x * multiplier * 2^shift / 2^31`, rounded.
///
/// `shift` is in `[MIN_SHIFT, MAX_SHIFT]` (the reader checks it); a positive shift saturates
/// instead of wrapping when `x << shift` would overflow (TFLite leaves that case undefined).
#[inline(always)]
pub fn multiply_by_quantized_multiplier(x: i32, multiplier: i32, shift: i8) -> i32 {
    let shift = i32::from(shift);
    // The writer only emits left shifts for multipliers above 1 (rare), so keep that path off
    // the common one.
    let x = if shift > 0 {
        x.saturating_mul(1 << shift.min(MAX_SHIFT))
    } else {
        x
    };
    let right = if shift < 0 {
        (-shift).min(-MIN_SHIFT) as u32
    } else {
        0
    };
    rounding_divide_by_pot(saturating_rounding_doubling_high_mul(x, multiplier), right)
}

/// One output row's requantisation, [`multiply_by_quantized_multiplier`] with everything that
/// depends only on the row (shift split, rounding mask) worked out once, for every candidate.
///
/// Built from a layer row the reader accepted: a non-negative Q31 multiplier and a shift in
/// `[MIN_SHIFT, MAX_SHIFT]`. There the doubling high product of any `x` lies in
/// `[-2^31 + 1, 2^31 - 2]`, so TFLite's saturation can never act and is left out; other inputs
/// are clamped into that domain first, so `apply` stays total.
#[derive(Clone, Copy, Debug)]
pub struct RowRequant {
    multiplier: i32,
    left: u32,
    right: u32,
    mask: i32,
    threshold: i32,
}

impl RowRequant {
    /// The row with Q31 `multiplier >= 0` and `shift` in `[MIN_SHIFT, MAX_SHIFT]`.
    #[inline(always)]
    pub fn new(multiplier: i32, shift: i8) -> Self {
        let shift = i32::from(shift).clamp(MIN_SHIFT, MAX_SHIFT);
        let right = (-shift).max(0) as u32;
        let mask = ((1u32 << right) - 1) as i32;
        Self {
            multiplier: multiplier.max(0),
            left: shift.max(0) as u32,
            right,
            mask,
            threshold: mask >> 1,
        }
    }

    /// `multiply_by_quantized_multiplier(x, multiplier, shift)`, bit for bit.
    #[inline(always)]
    pub fn apply(&self, x: i32) -> i32 {
        let x = if self.left > 0 {
            x.saturating_mul(1 << self.left)
        } else {
            x
        };
        let high = ((i64::from(x) * i64::from(self.multiplier) + (1 << 30)) >> 31) as i32;
        // TFLite's RoundingDivideByPOT with the row's mask and half-mask precomputed.
        let threshold = self.threshold + i32::from(high < 0);
        (high >> self.right) + i32::from(high & self.mask > threshold)
    }
}

/// Smallest requantisation shift a weights file may hold.
pub const MIN_SHIFT: i32 = -31;
/// Largest requantisation shift a weights file may hold.
pub const MAX_SHIFT: i32 = 30;

/// `sum_k w[k] * x[k]` over int8 weights (as stored bytes) and int8 activations, in int32,
/// over the common length of `w` and `x`.
///
/// With feature `dsp` on an Arm target this is the `SXTB16`/`SMLAD` kernel of `dsp.rs`; otherwise
/// a portable loop. Both give the same integer: with at most 65 535 inputs of magnitude
/// 128 x 128 the sum cannot overflow an i32 (65 535 * 2^14 < 2^31).
#[inline(always)]
pub fn dot(w: &[u8], x: &[i8]) -> i32 {
    #[cfg(all(feature = "dsp", target_arch = "arm"))]
    {
        crate::dsp::dot(w, x)
    }
    #[cfg(not(all(feature = "dsp", target_arch = "arm")))]
    {
        portable_dot(w, x)
    }
}

/// Two weight rows against one input, `(dot(w0, x), dot(w1, x))`; on the DSP kernel each
/// activation word is loaded and extended once for both rows.
#[inline(always)]
pub fn dot2(w0: &[u8], w1: &[u8], x: &[i8]) -> (i32, i32) {
    #[cfg(all(feature = "dsp", target_arch = "arm"))]
    {
        crate::dsp::dot2(w0, w1, x)
    }
    #[cfg(not(all(feature = "dsp", target_arch = "arm")))]
    {
        (portable_dot(w0, x), portable_dot(w1, x))
    }
}

/// Two candidates' int8 activations widened for the DSP pair kernel: per four columns `k..k + 4`,
/// the words `[x0[k], x0[k + 2]]`, `[x0[k + 1], x0[k + 3]]`, then the same for `x1` (each word
/// two sign-extended halfwords, `SXTB16`'s order), so [`dot_pair`] extends only the weights. Done
/// once per layer output and read by every row; `ext` needs `common length & !3` words. On other
/// targets the kernel reads the bytes and this does nothing.
#[inline(always)]
pub fn widen_pair(x0: &[i8], x1: &[i8], ext: &mut [u32]) {
    #[cfg(all(feature = "dsp", target_arch = "arm"))]
    {
        crate::dsp::widen_pair(x0, x1, ext)
    }
    #[cfg(not(all(feature = "dsp", target_arch = "arm")))]
    {
        let _ = (x0, x1, ext);
    }
}

/// One weight row against two candidates, `(dot(w, x0), dot(w, x1))`; `ext` is
/// [`widen_pair`]`(x0, x1)`. On the DSP kernel each weight word is loaded and extended once for
/// both candidates and the activations come pre-extended: 1 load, 2 extensions, 2 doubleword
/// loads and 4 `SMLAD`s per 8 MACs. Elsewhere one pass over the bytes.
#[inline(always)]
pub fn dot_pair(w: &[u8], x0: &[i8], x1: &[i8], ext: &[u32]) -> (i32, i32) {
    #[cfg(all(feature = "dsp", target_arch = "arm"))]
    {
        crate::dsp::dot_pair(w, x0, x1, ext)
    }
    #[cfg(not(all(feature = "dsp", target_arch = "arm")))]
    {
        let _ = ext;
        portable_dot_pair(w, x0, x1)
    }
}

/// Both sums in one pass over the weights, so a host loads each weight vector once.
#[inline(always)]
#[cfg_attr(all(feature = "dsp", target_arch = "arm"), allow(dead_code))]
fn portable_dot_pair(w: &[u8], x0: &[i8], x1: &[i8]) -> (i32, i32) {
    let n = w.len().min(x0.len()).min(x1.len());
    let (w, x0, x1) = (
        w.get(..n).unwrap_or(&[]),
        x0.get(..n).unwrap_or(&[]),
        x1.get(..n).unwrap_or(&[]),
    );
    w.iter()
        .zip(x0)
        .zip(x1)
        .fold((0i32, 0i32), |(a, b), ((&w, &x0), &x1)| {
            let w = i32::from(w as i8);
            (a + w * i32::from(x0), b + w * i32::from(x1))
        })
}

/// A plain multiply-accumulate loop over the common length, which LLVM vectorises on hosts
/// (the zipped slices are iterated by value so the loop has one trip count).
#[inline(always)]
#[cfg_attr(all(feature = "dsp", target_arch = "arm"), allow(dead_code))]
fn portable_dot(w: &[u8], x: &[i8]) -> i32 {
    let n = w.len().min(x.len());
    let (w, x) = (w.get(..n).unwrap_or(&[]), x.get(..n).unwrap_or(&[]));
    w.iter()
        .zip(x)
        .map(|(&w, &x)| i32::from(w as i8) * i32::from(x))
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn doubling_high_mul_rounds_to_nearest() {
        // 0.5 (Q31) * 3 = 1.5 -> 2 and -1.5 -> -1: with its +-2^30 nudge and truncating division,
        // TFLite rounds ties toward +infinity here (and away from zero in RoundingDivideByPOT).
        assert_eq!(saturating_rounding_doubling_high_mul(3, 1 << 30), 2);
        assert_eq!(saturating_rounding_doubling_high_mul(-3, 1 << 30), -1);
        assert_eq!(
            saturating_rounding_doubling_high_mul(i32::MIN, i32::MIN),
            i32::MAX
        );
    }

    /// The C++ reference, transcribed literally.
    fn tflite_srdhm(a: i32, b: i32) -> i32 {
        if a == i32::MIN && b == i32::MIN {
            return i32::MAX;
        }
        let ab = i64::from(a) * i64::from(b);
        let nudge: i64 = if ab >= 0 { 1 << 30 } else { 1 - (1 << 30) };
        ((ab + nudge) / (1i64 << 31)) as i32
    }

    #[test]
    fn doubling_high_mul_equals_the_tflite_reference() {
        let edges = [
            i32::MIN,
            i32::MIN + 1,
            -(1 << 30),
            -3,
            -1,
            0,
            1,
            3,
            1 << 30,
            i32::MAX - 1,
            i32::MAX,
        ];
        for &a in &edges {
            for &b in &edges {
                assert_eq!(
                    saturating_rounding_doubling_high_mul(a, b),
                    tflite_srdhm(a, b),
                    "{a} * {b}"
                );
            }
        }
        let mut rng = crate::Rng::new(77);
        for _ in 0..1_000_000 {
            let (a, b) = (rng.next_u32() as i32, rng.next_u32() as i32);
            // Also small magnitudes, where exact ties (ab = (2k + 1) 2^30) are common.
            let (c, d) = (a >> (rng.below(31)), b >> (rng.below(31)));
            assert_eq!(
                saturating_rounding_doubling_high_mul(a, b),
                tflite_srdhm(a, b),
                "{a} * {b}"
            );
            assert_eq!(
                saturating_rounding_doubling_high_mul(c, d),
                tflite_srdhm(c, d),
                "{c} * {d}"
            );
        }
    }

    #[test]
    fn row_requant_equals_the_general_multiplier_on_valid_rows() {
        let edges = [
            i32::MIN,
            i32::MIN + 1,
            -(1 << 30),
            -3,
            -1,
            0,
            1,
            3,
            1 << 30,
            i32::MAX,
        ];
        let multipliers = [0, 1, 3, 1 << 30, (1 << 30) + 1, i32::MAX - 1, i32::MAX];
        for &x in &edges {
            for &m in &multipliers {
                for s in MIN_SHIFT..=MAX_SHIFT {
                    let s = s as i8;
                    assert_eq!(
                        RowRequant::new(m, s).apply(x),
                        multiply_by_quantized_multiplier(x, m, s),
                        "{x} * {m} >> {s}"
                    );
                }
            }
        }
        let mut rng = crate::Rng::new(78);
        for _ in 0..1_000_000 {
            let x = (rng.next_u32() as i32) >> rng.below(31);
            let m = (rng.next_u32() >> 1) as i32 | (1 << 30);
            let s = rng.below(62) as i8 - 31;
            assert_eq!(
                RowRequant::new(m, s).apply(x),
                multiply_by_quantized_multiplier(x, m, s),
                "{x} * {m} >> {s}"
            );
        }
    }

    #[test]
    fn rounding_divide_by_pot_rounds_half_away_from_zero() {
        assert_eq!(rounding_divide_by_pot(5, 1), 3);
        assert_eq!(rounding_divide_by_pot(-5, 1), -3);
        assert_eq!(rounding_divide_by_pot(4, 1), 2);
        assert_eq!(rounding_divide_by_pot(-4, 2), -1);
        assert_eq!(rounding_divide_by_pot(i32::MIN, 31), -1);
        assert_eq!(rounding_divide_by_pot(i32::MAX, 31), 1);
    }

    #[test]
    fn multiplier_matches_real_arithmetic() {
        // 0.75 = 0.75 * 2^0 as Q31 multiplier with shift 0; and 0.1875 = 0.75 * 2^-2.
        let m = (0.75 * 2f64.powi(31)) as i32;
        assert_eq!(multiply_by_quantized_multiplier(1000, m, 0), 750);
        assert_eq!(multiply_by_quantized_multiplier(1000, m, -2), 188);
        assert_eq!(multiply_by_quantized_multiplier(-1000, m, -2), -188);
        assert_eq!(multiply_by_quantized_multiplier(1000, m, 2), 3000);
        // x << 30 saturates to i32::MAX rather than wrapping.
        assert_eq!(
            multiply_by_quantized_multiplier(i32::MAX, m, 30),
            saturating_rounding_doubling_high_mul(i32::MAX, m)
        );
    }

    #[test]
    fn pair_dot_equals_two_dots_for_all_lengths() {
        let w: [u8; 11] = [0x80, 0x7F, 3, 0xFD, 9, 0, 1, 2, 0xFF, 4, 5];
        let x0: [i8; 11] = [-128, 127, -3, 4, 5, 6, -7, 8, 9, -10, 11];
        let x1: [i8; 11] = [127, -128, -128, 127, -1, 3, -128, 2, -9, 127, -128];
        for n in 0..=11 {
            let (w, x0, x1) = (&w[..n], &x0[..n], &x1[..n]);
            let mut ext = [0u32; 8];
            widen_pair(x0, x1, &mut ext);
            assert_eq!(
                dot_pair(w, x0, x1, &ext),
                (dot(w, x0), dot(w, x1)),
                "n = {n}"
            );
        }
    }

    #[test]
    fn dot_matches_naive_sum_for_all_lengths() {
        let w: [u8; 11] = [0x80, 0x7F, 3, 0xFD, 9, 0, 1, 2, 0xFF, 4, 5];
        let x: [i8; 11] = [-128, 127, -3, 4, 5, 6, -7, 8, 9, -10, 11];
        for n in 0..=11 {
            let naive: i32 = (0..n)
                .map(|k| i32::from(w[k] as i8) * i32::from(x[k]))
                .sum();
            assert_eq!(dot(&w[..n], &x[..n]), naive, "n = {n}");
        }
    }
}
