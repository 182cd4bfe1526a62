//! Integer arithmetic of the int8 layers: TFLite's fixed-point requantisation and the dot product.
//!
//! Owns the bit-level definition of "int8 inference" in bex: weights int8 symmetric per output
//! row, activations 8 to 16 bits wide (`B`, zero point `-2^(B-1)`) with static scales, int32
//! accumulators, and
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
/// 128 x 128 the sum cannot overflow an i32 (65 535 * 2^14 < 2^31); for wide inputs the reader
/// bounds every row (`weights::MAX_WIDE_DOT`).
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

/// Halfword index of column `k` of candidate `c` (of four) in a layer's four-candidate
/// activation buffer ("lanes") of `width` columns.
///
/// Whole groups of four columns `4g..4g + 4` take 16 halfwords: the words `8g + c` hold
/// `[x_c[4g], x_c[4g + 2]]` and the words `8g + 4 + c` hold `[x_c[4g + 1], x_c[4g + 3]]`, each a
/// pair of sign-extended halfwords in `SXTB16`'s order, so [`dot4`] extends only the weights and
/// loads all four candidates' pairs with one `LDM`. The last `width % 4` columns are stored
/// plainly, `4 k + c`. Layers write their outputs straight into this layout (no separate
/// widening pass); `4 width` halfwords hold it.
#[inline(always)]
pub const fn lane(k: usize, c: usize, width: usize) -> usize {
    if k < width & !3 {
        16 * (k >> 2) + 8 * (k & 1) + 2 * c + ((k >> 1) & 1)
    } else {
        4 * k + c
    }
}

/// One weight row against four candidates: `acc_c = sum_k w[k] * x_c[k]`, the `x_c` given as
/// `lanes` of `w.len()` columns ([`lane`]).
///
/// On the DSP kernel each weight word is loaded and extended once for the four candidates: per
/// four columns one `LDR`, two `SXTB16`, two `LDM`s and eight `SMLAD`s (13 instructions per 16
/// MACs); elsewhere, and for the plain tail columns, a loop over the halfwords. Both give the
/// exact integer sums (see [`dot`] for why they cannot overflow).
#[inline(always)]
pub fn dot4(w: &[u8], lanes: &[i16]) -> [i32; 4] {
    #[cfg(all(feature = "dsp", target_arch = "arm"))]
    {
        let (acc, done) = crate::dsp::dot4_words(w, lanes);
        portable_dot4_from(w, lanes, done, acc)
    }
    #[cfg(not(all(feature = "dsp", target_arch = "arm")))]
    {
        portable_dot4_from(w, lanes, 0, [0; 4])
    }
}

/// [`dot4`] for `acc.len()` rows at once: `acc[r] = dot4(&block[r stride + cols.start..][..
/// cols.len()], lanes)`, rows of `stride` bytes (a layer's rows, or their windows), through
/// [`dot4`]'s portable loop. Rows past the end of `block` come out zero (a valid model never
/// has them). Only int8 ensemble layers take it, which the exporter has not written since
/// format 6 (files before it, and the 8-bit builds of format version 1's arithmetic), so the
/// DSP has no assembly loop of its own for it any more (1.9 KiB of the controller's 32).
#[cfg_attr(all(feature = "dsp", target_arch = "arm"), inline(never))]
#[cfg_attr(not(all(feature = "dsp", target_arch = "arm")), inline(always))]
pub fn dot4_rows(
    block: &[u8],
    stride: usize,
    cols: core::ops::Range<usize>,
    lanes: &[i16],
    acc: &mut [[i32; 4]],
) {
    for (r, a) in acc.iter_mut().enumerate() {
        let first = r * stride + cols.start;
        match block.get(first..first + cols.len()) {
            Some(w) => *a = portable_dot4_from(w, lanes, 0, [0; 4]),
            None => *a = [0; 4],
        }
    }
}

/// Halfword index, inside its stored row of `width` columns, of column `k`'s weight in a layer
/// with halfword (wider than 8-bit) weights: whole groups of four columns in the order
/// 0, 2, 1, 3, the [`lane`] layout's, so one weight word pairs with one lane word in `SMLAD`
/// and the DSP loads weights without extending or reordering them; the last `width % 4`
/// columns plainly. The map is its own inverse.
#[inline(always)]
pub const fn wide_slot(k: usize, width: usize) -> usize {
    if k < width & !3 {
        (k & !3) + 2 * (k & 1) + ((k >> 1) & 1)
    } else {
        k
    }
}

/// [`dot4_rows`] for halfword weights (stored as [`wide_slot`] orders them; `block` rows of
/// `2 stride` bytes, every row's columns `0..width`): `acc[r] = sum_k w_r[k] x_c[k]` for the
/// four candidates of `lanes`. On the DSP the whole words go through one assembly loop (12
/// instructions per 16 MACs); elsewhere, and for the tail columns, a portable loop. Rows past the
/// end of `block` come out zero (a valid model never has them).
#[cfg_attr(all(feature = "dsp", target_arch = "arm"), inline(never))]
#[cfg_attr(not(all(feature = "dsp", target_arch = "arm")), inline(always))]
pub fn dot4_rows16(block: &[u8], stride: usize, width: usize, lanes: &[i16], acc: &mut [[i32; 4]]) {
    #[cfg(all(feature = "dsp", target_arch = "arm"))]
    let done = crate::dsp::dot4_rows16(block, stride, width, lanes, acc);
    #[cfg(not(all(feature = "dsp", target_arch = "arm")))]
    let done = 0;
    if done == width && done > 0 {
        return;
    }
    for (r, a) in acc.iter_mut().enumerate() {
        let first = 2 * r * stride;
        match block.get(first..first + 2 * width) {
            Some(w) => {
                *a = portable_dot4_from16(w, lanes, done, if done > 0 { *a } else { [0; 4] })
            }
            None => *a = [0; 4],
        }
    }
}

/// [`dot4_rows16`]'s columns `first..` of one row (`w`: its halfword weights, [`wide_slot`]'s
/// order) added to `acc`, one column at a time through [`wide_slot`] and [`lane`] (one small
/// loop: on the DSP it runs only for the tail columns). Columns whose lanes are missing add
/// nothing (a valid model never has them).
#[inline(always)]
fn portable_dot4_from16(w: &[u8], lanes: &[i16], first: usize, mut acc: [i32; 4]) -> [i32; 4] {
    let width = w.len() / 2;
    // Whole groups first, straight-line (not on the DSP, whose assembly loop did them).
    #[cfg(not(all(feature = "dsp", target_arch = "arm")))]
    let first = portable_groups16(w, lanes, first, width & !3, &mut acc);
    for k in first..width {
        let slot = wide_slot(k, width);
        let wk = w
            .get(2 * slot..2 * slot + 2)
            .map_or(0, |h| i32::from(i16::from_le_bytes([h[0], h[1]])));
        // Candidate c's value of column k is at `lane(k, 0) + c step`: halfword pairs in whole
        // groups, plain in the tail.
        let step = if k < width & !3 { 2 } else { 1 };
        let at = lane(k, 0, width);
        if let Some(x) = lanes.get(at..at + 3 * step + 1) {
            for (c, a) in acc.iter_mut().enumerate() {
                *a += wk * i32::from(x.get(c * step).copied().unwrap_or(0));
            }
        }
    }
    acc
}

/// [`portable_dot4_from16`]'s whole groups from column `first` up to `whole`, added to `acc`:
/// per group the four stored halfwords (columns 0, 2, 1, 3) against its 16 lane halfwords in
/// straight-line code, which a host compiler vectorises (the same integer sums as the column
/// loop). Returns the first column left: `whole`, or where a group's halfwords or lanes are
/// missing (the column loop takes it from there). Not built for the DSP, whose assembly loop
/// does the whole groups, so the controller's `.text` does not carry it.
#[cfg(not(all(feature = "dsp", target_arch = "arm")))]
#[inline(always)]
fn portable_groups16(
    w: &[u8],
    lanes: &[i16],
    mut first: usize,
    whole: usize,
    acc: &mut [i32; 4],
) -> usize {
    while first & 3 == 0 && first + 4 <= whole {
        let (Some(h), Some(x)) = (
            w.get(2 * first..2 * first + 8),
            lanes.get(4 * first..4 * first + 16),
        ) else {
            break;
        };
        // Spelled out rather than `[0, 1, 2, 3].map(..)`, which the compiler left as a call.
        let half = |j: usize| i32::from(i16::from_le_bytes([h[2 * j], h[2 * j + 1]]));
        let s = [half(0), half(1), half(2), half(3)];
        for (c, a) in acc.iter_mut().enumerate() {
            *a += s[0] * i32::from(x[2 * c])
                + s[1] * i32::from(x[2 * c + 1])
                + s[2] * i32::from(x[8 + 2 * c])
                + s[3] * i32::from(x[8 + 2 * c + 1]);
        }
        first += 4;
    }
    first
}

/// [`dot4`]'s columns `first..` added to `acc`, reading `lanes` halfword by halfword.
#[inline(always)]
fn portable_dot4_from(w: &[u8], lanes: &[i16], first: usize, mut acc: [i32; 4]) -> [i32; 4] {
    let whole = w.len() & !3;
    let mut k = first;
    // Whole groups: the 16 halfwords of a group, as `lane` lays them out.
    while k + 4 <= whole {
        if let (Some(w4), Some(x)) = (w.get(k..k + 4), lanes.get(4 * k..4 * k + 16)) {
            let w4 = [0, 1, 2, 3].map(|j| i32::from(w4[j] as i8));
            for (c, a) in acc.iter_mut().enumerate() {
                *a += w4[0] * i32::from(x[2 * c])
                    + w4[2] * i32::from(x[2 * c + 1])
                    + w4[1] * i32::from(x[8 + 2 * c])
                    + w4[3] * i32::from(x[8 + 2 * c + 1]);
            }
        }
        k += 4;
    }
    for (k, &wk) in w.iter().enumerate().skip(k) {
        if let Some(x) = lanes.get(4 * k..4 * k + 4) {
            let wk = i32::from(wk as i8);
            for (a, &x) in acc.iter_mut().zip(x) {
                *a += wk * i32::from(x);
            }
        }
    }
    acc
}

/// One input's activations (int8, or a layer's halfwords) widened for the DSP's four-row kernel:
/// per four columns `k..k + 4`, the halfwords `x[k], x[k + 2], x[k + 1], x[k + 3]` (two
/// `SXTB16`-ordered words), so the kernel extends only the weights. `ext` gets `x.len() & !3`
/// halfwords.
#[inline(always)]
#[cfg_attr(not(all(feature = "dsp", target_arch = "arm")), allow(dead_code))]
pub(crate) fn widen<T: crate::mlp::Activation>(x: &[T], ext: &mut [i16]) {
    for (e, x) in ext.chunks_exact_mut(4).zip(x.chunks_exact(4)) {
        e[0] = x[0].wide();
        e[1] = x[2].wide();
        e[2] = x[1].wide();
        e[3] = x[3].wide();
    }
}

/// `acc + floor((a * b + 2^31) / 2^32)`: the DSP's `SMMLAR`, portable elsewhere.
#[inline(always)]
pub fn rounding_high_mul_add(a: i32, b: i32, acc: i32) -> i32 {
    #[cfg(all(feature = "dsp", target_arch = "arm"))]
    {
        crate::dsp::smmlar(a, b, acc)
    }
    #[cfg(not(all(feature = "dsp", target_arch = "arm")))]
    {
        acc.wrapping_add(((i64::from(a) * i64::from(b) + (1 << 31)) >> 32) as i32)
    }
}

/// One output row's requantisation and ReLU for the rows the exporter writes (`B`-bit
/// activations with zero point `-2^(B-1)`, a right shift of 1 to `28 - B`, moderate biases), in
/// four instructions per output on the DSP, with exactly the bits of
/// `clamp(RowRequant(multiplier, shift).apply(pre + a) - 2^(B-1), -2^(B-1), 2^(B-1) - 1)`.
///
/// Why it is exact: inside its domain (`|pre| < 2^29`, `|a| < 2^29`) no saturation of the
/// general path can act, `x = pre + a` fits in 30 bits, so `d = 2 x` does not overflow and
/// `SMMLAR(d, M)` is TFLite's doubling high product `h = floor((x M + 2^30) / 2^31)` (the
/// multiplier is non-negative, so `h` has the sign of `x` or is 0, and `|h| <= |x|`). TFLite's
/// rounding right shift by `r >= 1` is `floor((h + 2^(r-1) - [h < 0]) / 2^r)`, and subtracting
/// the zero point's `2^(B-1)` is adding `-2^(B-1) 2^r` before the floor. The `[h < 0]` term can
/// be dropped: for `h <= 0` both forms give at most `-2^(B-1)`, which the ReLU's clamp turns into
/// exactly `-2^(B-1)`. So `out = ssat_B(SMMLAR(d, M, nudge) >> r)` with
/// `nudge = 2^(r-1) - 2^(r+B-1)`; `B + r <= 28` keeps `|nudge| < 2^27` and `h + nudge` inside
/// an `i32`. `B = 8` is the int8 scheme (`r` up to 20).
#[derive(Clone, Copy, Debug)]
pub struct FastRow {
    pre2: i32,
    multiplier: i32,
    nudge: i32,
    right: u32,
    /// `2^(B-1) - 1`, the top of the output range (its bottom is `-2^(B-1)`).
    max: i32,
}

/// Bound on `|a|` and `|pre|` (both exclusive) inside which [`FastRow`] is exact.
pub const FAST_ROW_LIMIT: i64 = 1 << 29;

/// Largest `B + r` (activation bits plus right shift) of a [`FastRow`].
pub const FAST_ROW_BITS_PLUS_SHIFT: u32 = 28;

/// The right shifts [`FastRow`] takes for `bits`-bit outputs: `1..=28 - bits`.
#[inline(always)]
pub fn fast_shift_range(bits: u8) -> core::ops::RangeInclusive<u32> {
    1..=FAST_ROW_BITS_PLUS_SHIFT.saturating_sub(u32::from(bits))
}

impl FastRow {
    /// The fast form of a row with `pre = bias + offset` (summed without saturation) and
    /// `bits`-bit outputs, or `None` when the row is outside the fast path's domain (the caller
    /// then uses [`RowRequant`]).
    #[inline(always)]
    pub fn new(pre: i64, multiplier: i32, shift: i8, bits: u8) -> Option<Self> {
        let right = -i32::from(shift);
        if !(8..=16).contains(&bits) || multiplier < 0 || right < 1 {
            return None;
        }
        if !fast_shift_range(bits).contains(&(right as u32)) {
            return None;
        }
        if pre.unsigned_abs() >= FAST_ROW_LIMIT as u64 {
            return None;
        }
        Some(Self::from_parts(pre as i32, multiplier, right as u32, bits))
    }

    /// A row already known to lie in the domain (`|pre| < FAST_ROW_LIMIT`, `bits` in 8..=16,
    /// `right` in [`fast_shift_range`], a non-negative multiplier), so nothing is checked.
    #[inline(always)]
    pub fn from_parts(pre: i32, multiplier: i32, right: u32, bits: u8) -> Self {
        let bits = u32::from(bits) & 31;
        Self {
            pre2: pre.wrapping_mul(2),
            multiplier,
            // 2^(r-1) - 2^(B-1) 2^r = ((1 - 2^B) 2^r) / 2, exact for B + r <= 28.
            nudge: (1 - (1i32 << bits)).wrapping_shl(right) >> 1,
            right,
            max: (1i32 << (bits - 1)) - 1,
        }
    }

    /// The row's output for the dot product `a` before the clamp to the `B`-bit range
    /// (`|a| < FAST_ROW_LIMIT`).
    #[inline(always)]
    pub fn unclamped(&self, a: i32) -> i32 {
        let d = self.pre2.wrapping_add(a.wrapping_mul(2));
        let t = rounding_high_mul_add(d, self.multiplier, self.nudge);
        t.wrapping_shr(self.right)
    }

    /// The row's `B`-bit output for the dot product `a`, `|a| < FAST_ROW_LIMIT`.
    #[inline(always)]
    pub fn apply(&self, a: i32) -> i32 {
        // `max` then `min`: `clamp` would carry a panic path for a reversed range.
        self.unclamped(a).max(-self.max - 1).min(self.max)
    }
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
    fn dot4_equals_four_dots_for_all_lengths() {
        let w: [u8; 11] = [0x80, 0x7F, 3, 0xFD, 9, 0, 1, 2, 0xFF, 4, 5];
        let x: [[i8; 11]; 4] = [
            [-128, 127, -3, 4, 5, 6, -7, 8, 9, -10, 11],
            [127, -128, -128, 127, -1, 3, -128, 2, -9, 127, -128],
            [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11],
            [-1, -2, -3, -4, -5, -6, -7, -8, -9, -10, -128],
        ];
        for n in 0..=11 {
            let mut lanes = [0i16; 44];
            for (c, x) in x.iter().enumerate() {
                for (k, &v) in x[..n].iter().enumerate() {
                    lanes[lane(k, c, n)] = i16::from(v);
                }
            }
            let want = [0, 1, 2, 3].map(|c| dot(&w[..n], &x[c][..n]));
            assert_eq!(dot4(&w[..n], &lanes[..4 * n]), want, "n = {n}");
        }
    }

    #[test]
    fn lanes_of_a_width_are_a_permutation() {
        for width in 0..=13 {
            let mut seen = [false; 52];
            for k in 0..width {
                for c in 0..4 {
                    let i = lane(k, c, width);
                    assert!(i < 4 * width && !seen[i], "width {width}, k {k}, c {c}");
                    seen[i] = true;
                }
            }
        }
    }

    #[test]
    fn wide_slots_of_a_width_are_a_permutation_and_their_own_inverse() {
        for width in 0..=13 {
            let mut seen = [false; 13];
            for k in 0..width {
                let slot = wide_slot(k, width);
                assert!(slot < width && !seen[slot], "width {width}, k {k}");
                seen[slot] = true;
                assert_eq!(wide_slot(slot, width), k, "width {width}, k {k}");
            }
        }
        // A group's stored order is the lanes' pairing: columns 0, 2, 1, 3.
        assert_eq!([0, 1, 2, 3].map(|k| wide_slot(k, 4)), [0, 2, 1, 3]);
    }

    /// Halfword weights stored as the exporter writes them, against four candidates' lanes, at
    /// every width up to 13 (whole groups, tails, both) and with extreme values: the sums are
    /// the naive ones.
    #[test]
    fn dot4_rows16_matches_the_naive_sums() {
        let mut rng = crate::Rng::new(17);
        for width in 0..=13 {
            let rows = 3;
            let w: std::vec::Vec<i32> = (0..rows * width)
                .map(|i| match i % 5 {
                    0 => 32_767,
                    1 => -32_767,
                    _ => rng.below(4095) as i32 - 2047,
                })
                .collect();
            let x: std::vec::Vec<[i32; 4]> = (0..width)
                .map(|k| {
                    [0, 1, 2, 3].map(|c| {
                        if (k + c) % 3 == 0 {
                            -2048
                        } else {
                            rng.below(4095) as i32 - 2047
                        }
                    })
                })
                .collect();
            let mut block = std::vec::Vec::new();
            for row in w.chunks_exact(width.max(1)).take(rows) {
                for slot in 0..width {
                    block.extend((row[wide_slot(slot, width)] as i16).to_le_bytes());
                }
            }
            let mut lanes = std::vec![0i16; 4 * width];
            for (k, xk) in x.iter().enumerate() {
                for (c, &v) in xk.iter().enumerate() {
                    lanes[lane(k, c, width)] = v as i16;
                }
            }
            let mut acc = [[7; 4]; 3];
            dot4_rows16(&block, width, width, &lanes, &mut acc);
            for (r, got) in acc.iter().enumerate() {
                let want = [0, 1, 2, 3].map(|c| {
                    (0..width)
                        .map(|k| w.get(r * width + k).copied().unwrap_or(0) * x[k][c])
                        .sum::<i32>()
                });
                assert_eq!(*got, want, "width {width}, row {r}");
            }
        }
    }

    /// The general path as the layers apply it: requantise `pre + a`, add the zero point, clamp.
    fn general_output(pre: i64, a: i32, m: i32, s: i8, bits: u8) -> i32 {
        let y = (pre as i32).saturating_add(a);
        let zp = -(1i32 << (bits - 1));
        RowRequant::new(m, s)
            .apply(y)
            .saturating_add(zp)
            .clamp(zp, -zp - 1)
    }

    #[test]
    fn fast_row_equals_the_general_requantisation_in_its_domain() {
        let mut rng = crate::Rng::new(79);
        let limit = FAST_ROW_LIMIT as i32 - 1;
        for trial in 0..2_000_000 {
            // Every width the format allows; 8 (int8) and 12 (the exporter's wide layers) most.
            let bits = match trial % 4 {
                0 => 8,
                1 => 12,
                _ => 8 + rng.below(9) as u8,
            };
            let m = (rng.next_u32() >> 1) as i32 | (1 << 30);
            let s = -(1 + rng.below(28 - u32::from(bits)) as i8);
            let mut pre = i64::from((rng.next_u32() as i32) >> (3 + rng.below(29)));
            let mut a = (rng.next_u32() as i32) >> (3 + rng.below(29));
            if trial % 7 == 0 {
                // The domain's corners.
                pre = if trial % 2 == 0 {
                    i64::from(limit)
                } else {
                    -i64::from(limit)
                };
                a = if trial % 3 == 0 { limit } else { -limit };
            }
            let row = FastRow::new(pre, m, s, bits).expect("in the domain");
            assert_eq!(
                row.apply(a),
                general_output(pre, a, m, s, bits),
                "pre {pre}, a {a}, m {m}, s {s}, bits {bits}"
            );
        }
    }

    #[test]
    fn fast_row_declines_rows_outside_its_domain() {
        let m = 1 << 30;
        assert!(FastRow::new(0, m, 0, 8).is_none());
        assert!(FastRow::new(0, m, 3, 8).is_none());
        assert!(FastRow::new(0, m, -21, 8).is_none());
        assert!(FastRow::new(0, m, -20, 8).is_some());
        assert!(FastRow::new(0, m, -17, 12).is_none());
        assert!(FastRow::new(0, m, -16, 12).is_some());
        assert!(FastRow::new(0, m, -5, 7).is_none());
        assert!(FastRow::new(0, m, -5, 17).is_none());
        assert!(FastRow::new(0, -1, -5, 8).is_none());
        assert!(FastRow::new(FAST_ROW_LIMIT, m, -5, 8).is_none());
        assert!(FastRow::new(-FAST_ROW_LIMIT, m, -5, 12).is_none());
        assert!(FastRow::new(FAST_ROW_LIMIT - 1, m, -5, 12).is_some());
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
