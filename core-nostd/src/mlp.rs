//! Forward passes of the int8 layers of a validated [`Model`](crate::Model).
//!
//! Owns the loops over rows; the integer arithmetic itself is in [`crate::quant`]. Layers may
//! stack several ensemble members' rows, so every pass takes the member index. The actor's rows
//! go two at a time through [`dot2`] so the DSP kernel loads each activation word once per pair.
//! The ensemble's passes (`forward4`) take four candidates at once through [`dot4_rows`], so each
//! weight word is loaded once per four candidates and each row's requantisation constants are
//! read once for all four; their activations live in the [`lane`] layout. Slices are
//! taken with `get`, falling back to empty, so these functions hold no panic path even though the
//! reader has already checked every length (a model that exists is consistent). Biases are
//! added with saturation: the reader cannot know which i32 values a writer meant, only keep a
//! corrupt-but-CRC-valid file from overflowing (the writer's biases are far from the limits).

use crate::quant::{
    FAST_ROW_LIMIT, FastRow, RowRequant, dot4_rows, dot4_rows16, fast_shift_range, lane,
};
use crate::weights::{InputQuant, QHead, QLayer, to_action_unit, weight_bytes};
use core::ops::Range;

/// `clamp(round((x - offset) * gain), -bound, bound)`: rounded, then clamped as an integer (the
/// same value as clamping first, the bound being an integer), huge values saturating in the
/// float-to-int cast. Out of line: one copy of `roundf` for every input.
#[inline(never)]
fn quantise_value(x: f32, offset: f32, gain: f32, bound: i32) -> i32 {
    let r = libm::roundf((x - offset) * gain) as i32;
    r.max(-bound).min(bound)
}

/// Quantises `x` with the input's per-dimension affine, starting at dimension `first`, to
/// `bits`-wide integers (the actor's observation, the ensemble's state and actions):
/// `clamp(round((x - offset) * gain), -(2^(bits-1) - 1), 2^(bits-1) - 1)`.
#[inline(never)]
pub(crate) fn quantise_wide(
    input: &InputQuant<'_>,
    first: usize,
    bits: u8,
    x: &[f32],
    out: &mut [i16],
) {
    let offsets = input
        .offset
        .0
        .get(4 * first..)
        .unwrap_or(&[])
        .chunks_exact(4);
    let gains = input.gain.0.get(4 * first..).unwrap_or(&[]).chunks_exact(4);
    let bound = (1i32 << (u32::from(bits).clamp(8, 16) - 1)) - 1;
    for (((q, &x), offset), gain) in out.iter_mut().zip(x).zip(offsets).zip(gains) {
        *q = quantise_value(x, f32_le(offset), f32_le(gain), bound) as i16;
    }
}

#[inline(always)]
fn f32_le(b: &[u8]) -> f32 {
    f32::from_le_bytes([b[0], b[1], b[2], b[3]])
}

/// Little-endian i32 number `i` of `bytes` (0 past the end, which a valid model never reaches).
#[cfg(feature = "std")]
#[inline(always)]
fn i32_at(bytes: &[u8], i: usize) -> i32 {
    bytes
        .get(4 * i..4 * i + 4)
        .map_or(0, |b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]))
}

#[cfg(feature = "std")]
#[inline(always)]
fn f32_at(bytes: &[u8], i: usize) -> f32 {
    bytes.get(4 * i..4 * i + 4).map_or(0.0, f32_le)
}

/// A value the actor's passes take as input: an int8 quantised observation, or a layer's output
/// (8 to 16 bits, held as `i16`).
pub(crate) trait Activation: Copy {
    /// The value as a halfword.
    fn wide(self) -> i16;
}

impl Activation for i8 {
    #[inline(always)]
    fn wide(self) -> i16 {
        i16::from(self)
    }
}

impl Activation for i16 {
    #[inline(always)]
    fn wide(self) -> i16 {
        self
    }
}

/// `sum_k w[k] x[k]` over the common length, one column at a time (the portable path, and the
/// DSP's tail columns).
#[inline(always)]
fn scalar_dot<T: Activation>(w: &[u8], x: &[T]) -> i32 {
    w.iter()
        .zip(x)
        .map(|(&w, &x)| i32::from(w as i8) * i32::from(x.wide()))
        .sum()
}

/// `acc[row] = w_row[cols] . x` for `member`'s rows of `weight_bits`-wide weights. Kept free of
/// per-row bias and requantisation work so the loop stays in registers. `ext` is the DSP
/// kernel's scratch for the widened input (at least `cols.end` halfwords, word-aligned).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn matvec<T: Activation>(
    (weights, weight_bits): (&[u8], u8),
    in_dim: usize,
    member: usize,
    out_dim: usize,
    cols: Range<usize>,
    x: &[T],
    acc: &mut [i32],
    ext: &mut [i16],
) {
    let size = weight_bytes(weight_bits);
    let start = member * out_dim * in_dim * size;
    let block = weights
        .get(start..start + out_dim * in_dim * size)
        .unwrap_or(&[]);
    let acc = acc.get_mut(..out_dim).unwrap_or(&mut []);
    if size == 2 {
        // Halfword weights: from each row's first column (the actor's heads, whole rows; a
        // halfword first layer's state part, its first `D` columns).
        matvec16(block, in_dim, x, acc, ext);
        return;
    }
    let in_dim = in_dim.max(1);
    #[cfg(all(feature = "dsp", target_arch = "arm"))]
    if cols.start == 0 && matvec_dsp(block, in_dim, cols.end, x, acc, ext) {
        return;
    }
    let _ = ext;
    for (row, a) in block.chunks_exact(in_dim).zip(acc) {
        *a = scalar_dot(row.get(cols.clone()).unwrap_or(&[]), x);
    }
}

/// [`matvec`] for halfword weights ([`crate::quant::wide_slot`]'s column order), rows of
/// `in_dim` columns against the `x.len() <= in_dim` inputs of their first columns (all of them
/// but in a halfword first layer's state part). On the DSP `x` is widened into `ext`, whose order is the weights', so each
/// pair of weights meets its pair of inputs in one `SMLAD`, four rows at a time
/// ([`crate::dsp::dot_rows4_16`]), the last `out_dim % 4` rows one by one through the same
/// loop ([`crate::dsp::dot_row16`]); the tail columns (stored plainly), and every column
/// elsewhere, one at a time.
#[inline(never)]
fn matvec16<T: Activation>(block: &[u8], in_dim: usize, x: &[T], acc: &mut [i32], ext: &mut [i16]) {
    let stride = 2 * in_dim.max(1);
    #[cfg(all(feature = "dsp", target_arch = "arm"))]
    let done = {
        let whole = in_dim.min(x.len()) & !3;
        if whole > 0 && ext.len() >= whole && ext.as_ptr() as usize % 4 == 0 && x.len() >= whole {
            crate::quant::widen(&x[..whole], &mut ext[..whole]);
            let ext = &ext[..whole];
            let quads = acc.len() & !3;
            let (head, rest) = acc.split_at_mut(quads);
            let mut all =
                quads == 0 || crate::dsp::dot_rows4_16(block, in_dim, whole, ext, head) == whole;
            for (r, a) in (quads..).zip(rest) {
                let row = block.get(r * stride..(r + 1) * stride).unwrap_or(&[]);
                let mut four = [0; 4];
                all &= crate::dsp::dot_row16(row, in_dim, whole, ext, &mut four) == whole;
                *a = four[0];
            }
            if all {
                whole
            } else {
                acc.fill(0);
                0
            }
        } else {
            acc.fill(0);
            0
        }
    };
    #[cfg(not(all(feature = "dsp", target_arch = "arm")))]
    let done = {
        let _ = ext;
        acc.fill(0);
        0
    };
    // The columns the kernels did not take: the tail columns on the DSP, every column elsewhere.
    for (row, a) in block.chunks_exact(stride).zip(acc) {
        for (k, x) in (done..in_dim).zip(x.get(done..).unwrap_or(&[])) {
            let slot = crate::quant::wide_slot(k, in_dim);
            let w = row
                .get(2 * slot..2 * slot + 2)
                .map_or(0, |h| i32::from(i16::from_le_bytes([h[0], h[1]])));
            *a += w * i32::from(x.wide());
        }
    }
}

/// [`matvec`] on the DSP: `x` widened into `ext` (whole words, `SXTB16` order), four rows at a
/// time through `dot_rows4`, the last `out_dim % 4` rows through `dot_ext`, the tail columns
/// row by row. False when `ext` is too short or not word-aligned (the caller then runs the
/// portable loop).
#[cfg(all(feature = "dsp", target_arch = "arm"))]
#[inline(never)]
fn matvec_dsp<T: Activation>(
    block: &[u8],
    stride: usize,
    width: usize,
    x: &[T],
    acc: &mut [i32],
    ext: &mut [i16],
) -> bool {
    let whole = width & !3;
    if ext.len() < whole || ext.as_ptr() as usize % 4 != 0 || x.len() < width {
        return false;
    }
    crate::quant::widen(&x[..whole], &mut ext[..whole]);
    let quads = acc.len() & !3;
    let (head, rest) = acc.split_at_mut(quads);
    let done = crate::dsp::dot_rows4(block, stride, width, &ext[..whole], head);
    if done == 0 {
        head.fill(0);
    }
    for (r, a) in (quads..).zip(rest.iter_mut()) {
        let row = block.get(r * stride..r * stride + whole).unwrap_or(&[]);
        *a = crate::dsp::dot_ext(row, &ext[..whole]);
    }
    // The columns past the whole words (0 to 3 of them, or all when the quads did not run),
    // row by row; none at the usual widths (`done == width` implies `whole == width`).
    if done < width {
        let x_tail = x.get(done..width).unwrap_or(&[]);
        for (r, a) in head.iter_mut().enumerate() {
            let w = block.get(r * stride + done..).unwrap_or(&[]);
            *a += scalar_dot(w, x_tail);
        }
        let x_tail = x.get(whole..width).unwrap_or(&[]);
        for (r, a) in (quads..).zip(rest) {
            let w = block.get(r * stride + whole..).unwrap_or(&[]);
            *a += scalar_dot(w, x_tail);
        }
    }
    true
}

/// `member`'s `len` entries of a per-row array of 4-byte values, as arrays (so each reads as
/// one unaligned word load).
#[inline(always)]
fn member_rows(bytes: &[u8], member: usize, len: usize) -> core::slice::Iter<'_, [u8; 4]> {
    let start = member * len * 4;
    let words = bytes.get(start..start + len * 4).unwrap_or(&[]);
    words.as_chunks::<4>().0.iter()
}

#[inline(always)]
fn le_i32(b: &[u8; 4]) -> i32 {
    i32::from_le_bytes(*b)
}

impl QLayer<'_> {
    fn dims(&self) -> (usize, usize) {
        (usize::from(self.in_dim), usize::from(self.out_dim))
    }

    /// `out = clamp(MBQM(bias + acc) + zp, zp, 2^(B-1) - 1)` per row: requantisation with the
    /// ReLU folded into the lower clamp (the actor's layers, `B`-bit outputs in halfwords).
    fn requantise(&self, member: usize, acc: &[i32], out: &mut [i16]) {
        let zp = self.zero_point();
        let o = usize::from(self.out_dim);
        let biases = member_rows(self.bias.0, member, o);
        let multipliers = member_rows(self.multiplier.0, member, o);
        let shifts = self.shift.get(member * o..(member + 1) * o).unwrap_or(&[]);
        for ((((q, &a), b), m), &s) in out
            .iter_mut()
            .zip(acc)
            .zip(biases)
            .zip(multipliers)
            .zip(shifts)
        {
            let y = RowRequant::new(le_i32(m), s as i8).apply(le_i32(b).saturating_add(a));
            *q = y.saturating_add(zp).max(zp).min(-zp - 1) as i16;
        }
    }

    /// The zero point of this layer's `B`-bit outputs, `-2^(B-1)` (real 0 and the ReLU floor).
    fn zero_point(&self) -> i32 {
        -(1i32 << (u32::from(self.output_bits).clamp(8, 16) - 1))
    }

    /// `out = relu(W_m x + b_m)`, `B` bits wide in halfwords, for member `member`, on int8 or
    /// wide inputs `x`; `acc` is scratch of `out_dim` values, `ext` scratch for the DSP kernel's
    /// widened input (`in_dim` halfwords, word-aligned); with `all_fast`
    /// ([`Self::all_rows_fast`]) every row takes [`FastRow`]'s exact shortcut. Out of line: one
    /// copy for the actor's layers.
    #[inline(never)]
    pub(crate) fn forward<T: Activation>(
        &self,
        member: usize,
        x: &[T],
        acc: &mut [i32],
        ext: &mut [i16],
        all_fast: bool,
        out: &mut [i16],
    ) {
        let (i, o) = self.dims();
        let weights = (self.weights, self.weight_bits);
        matvec(weights, i, member, o, 0..i, x, acc, ext);
        if all_fast {
            self.requantise_fast(member, acc, out);
        } else {
            self.requantise(member, acc, out);
        }
    }

    /// [`Self::requantise`] for a layer whose [`Self::all_rows_fast`] holds: the same bits. The
    /// exporter's widths (8 and 12) get their own copies, whose clamp is one `SSAT`.
    fn requantise_fast(&self, member: usize, acc: &[i32], out: &mut [i16]) {
        match self.output_bits {
            12 => self.requantise_fast_bits::<12>(member, acc, out),
            8 => self.requantise_fast_bits::<8>(member, acc, out),
            _ => self.requantise_fast_bits::<0>(member, acc, out),
        }
    }

    /// [`Self::requantise_fast`] for `BITS`-bit outputs (0: the layer's own width, at run time).
    #[inline(always)]
    fn requantise_fast_bits<const BITS: u8>(&self, member: usize, acc: &[i32], out: &mut [i16]) {
        let o = usize::from(self.out_dim);
        let bits = if BITS == 0 { self.output_bits } else { BITS };
        let biases = member_rows(self.bias.0, member, o);
        let multipliers = member_rows(self.multiplier.0, member, o);
        let shifts = self.shift.get(member * o..(member + 1) * o).unwrap_or(&[]);
        let rows = out
            .iter_mut()
            .zip(acc)
            .zip(biases)
            .zip(multipliers)
            .zip(shifts);
        for ((((q, &a), b), m), &s) in rows {
            let right = (-i32::from(s as i8)) as u32 & 31;
            *q = FastRow::from_parts(le_i32(b), le_i32(m), right, bits).apply(a) as i16;
        }
    }

    /// Completes `member`'s state-part accumulators `acc` (`W_m[:, ..D] x`) once per tick, for
    /// a first layer whose [`Self::all_rows_fast`] holds: adds the biases and the state
    /// residual's dot products (`residual`: `member`'s rows of `D` int8 values in units `2^-k`
    /// of the weights', on the state inputs `x`; empty: none) and brings each row to its action
    /// columns' unit, `acc = ((acc + bias) 2^k + R_m x) 2^(s - k)` ([`to_action_unit`]; `s`
    /// from `shifts`, `member`'s rows, empty: 0). Its fast path then reads them as they are.
    /// The reader bounds every row's result under `2^29` (`weights::check_first_rows`). The
    /// residual's `D` columns per row are a plain loop, `D x rows` MACs once per tick (87k
    /// instructions at the default dims, 2.6 % of the bounded tick).
    #[inline(never)]
    pub(crate) fn fold_state_part(
        &self,
        member: usize,
        acc: &mut [i32],
        (x, residual, k): (&[i16], &[u8], u8),
        shifts: &[u8],
    ) {
        let o = usize::from(self.out_dim);
        let mut residual = residual.chunks_exact(x.len().max(1));
        for (r, (a, b)) in acc
            .iter_mut()
            .zip(member_rows(self.bias.0, member, o))
            .enumerate()
        {
            let s = shifts.get(r).copied().unwrap_or(0);
            let dot = residual.next().unwrap_or(&[]).iter().zip(x);
            let dot: i64 = dot.map(|(&w, &x)| i64::from(w as i8) * i64::from(x)).sum();
            let fine = ((i64::from(*a) + i64::from(le_i32(b))) << (k & 15)) + dot;
            *a = to_action_unit(fine, s, k) as i32;
        }
    }

    /// The part of `member`'s dot products that depends on the first `x.len()` inputs only:
    /// `acc = W_m[:, ..k] x` (the state part of the ensemble's first layer, once per tick).
    /// `ext` is scratch as for [`Self::forward`].
    pub(crate) fn accumulate_head_columns<T: Activation>(
        &self,
        member: usize,
        x: &[T],
        acc: &mut [i32],
        ext: &mut [i16],
    ) {
        let (i, o) = self.dims();
        let weights = (self.weights, self.weight_bits);
        matvec(weights, i, member, o, 0..x.len(), x, acc, ext);
    }

    /// Whether every row of this layer (all members) lies in [`FastRow`]'s domain for any input
    /// the controller gives it: right shifts in [`fast_shift_range`] of its output width,
    /// non-negative multipliers, and both a row's `pre` (bias, plus the state part for the
    /// ensemble's first layer) and its dot product under `FAST_ROW_LIMIT`. On int8 inputs
    /// `|bias| + in_dim 2^14 < FAST_ROW_LIMIT` bounds both (the state and action parts
    /// included); where the reader has bounded them itself (`reader_bounded`: wide inputs, or the
    /// first layer's wide actions and action shifts; see `weights::MAX_WIDE_DOT`) only `|bias|`
    /// is left to check; a layer with wide weights the reader bounds always. Checked once per
    /// controller, not per row per tick.
    #[inline(never)]
    pub(crate) fn all_rows_fast(&self, reader_bounded: bool) -> bool {
        let reach = if reader_bounded || self.wide_weights() {
            0
        } else {
            i64::from(self.in_dim) << 14
        };
        let shifts = fast_shift_range(self.output_bits);
        (8..=16).contains(&self.output_bits)
            && self.shift.iter().all(|&s| {
                let right = -i32::from(s as i8);
                right >= 1 && shifts.contains(&(right as u32))
            })
            && self.multiplier.iter().all(|m| m >= 0)
            && self
                .bias
                .iter()
                .all(|b| i64::from(b).abs() + reach < FAST_ROW_LIMIT)
    }

    /// Four candidates through `member`'s rows: for each row `r` and candidate `c`,
    /// `relu(b_r + (pre_r + W_m[r, window] x_c))` requantised, written to `lanes.1` in the
    /// [`lane`] layout of width `out_dim` (the next layer's input as it reads it).
    ///
    /// `lanes.0` holds the candidates' inputs over the window's columns (lanes of width
    /// `window.len()`); `pre` is each row's state-part accumulator for the ensemble's first layer
    /// ([`Self::accumulate_head_columns`]), `None` (zero) elsewhere; `acc` is scratch of
    /// `out_dim` rows. The adds saturate in this order, as [`Self::forward`]'s do; when
    /// `all_fast` ([`Self::all_rows_fast`]) holds every row takes [`FastRow`]'s exact shortcut,
    /// and `pre` must then already hold the biases too ([`Self::fold_state_part`]), as the fast path
    /// adds nothing else. A layer with wide weights takes its rows' whole width past the first
    /// layer (`window` being `0..in_dim`) and whole groups of four columns in a halfword first
    /// layer (format 6: `window.start` a multiple of four, ending at the padded row's end).
    #[inline(never)]
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn forward4(
        &self,
        member: usize,
        window: Range<usize>,
        pre: Option<&[i32]>,
        action_shift: &[u8],
        lanes: (&[i16], &mut [i16]),
        acc: &mut [[i32; 4]],
        all_fast: bool,
    ) {
        let (i, o) = self.dims();
        let (lanes_in, lanes_out) = lanes;
        let size = weight_bytes(self.weight_bits);
        let start = member * o * i * size;
        let block = self.weights.get(start..start + o * i * size).unwrap_or(&[]);
        let acc = acc.get_mut(..o).unwrap_or(&mut []);
        #[cfg(all(feature = "dsp", target_arch = "arm"))]
        if all_fast
            && self.output_bits == crate::weights::ENSEMBLE_ACTIVATION_BITS
            && self.forward4_dsp(member, &window, pre, lanes_in, lanes_out)
        {
            return;
        }
        if self.wide_weights() {
            // Whole rows past the first layer; its window of whole groups (format 6).
            let from = block.get(2 * window.start..).unwrap_or(&[]);
            dot4_rows16(from, i, window.len(), lanes_in, acc);
        } else {
            dot4_rows(block, i, window, lanes_in, acc);
        }
        // On the DSP the fused kernels are the fast path. What they do not take runs the
        // per-row path, with the same bits, rather than more copies of the fast requantisation
        // in flash; the one exception is an ensemble first layer the fused kernel does not take
        // (int8, from a file before format 6, or a halfword window wider than two groups), which
        // runs the fast requantisation once per candidate group and member.
        #[cfg(all(feature = "dsp", target_arch = "arm"))]
        match (pre, all_fast) {
            (Some(p), true) => self.requantise4_fast::<true>(member, p, acc, lanes_out),
            _ => {
                let folded = all_fast && pre.is_some();
                let shifts = if folded { &[][..] } else { action_shift };
                self.requantise4_rows(member, 0, pre, shifts, folded, acc, lanes_out);
            }
        }
        #[cfg(not(all(feature = "dsp", target_arch = "arm")))]
        match (pre, all_fast) {
            (Some(p), true) => self.requantise4_fast::<true>(member, p, acc, lanes_out),
            (None, true) => self.requantise4_fast::<false>(member, &[], acc, lanes_out),
            (_, false) => {
                self.requantise4_rows(member, 0, pre, action_shift, false, acc, lanes_out)
            }
        }
    }

    /// [`Self::forward4`] of a fast layer on the DSP: the kernel and the requantisation in one
    /// assembly loop, for the ensemble's layers past the first (halfword weights, `pre` none)
    /// and its halfword first layer (`pre` its rows' folded biases and state parts, the window
    /// two groups). False when the layer or its shapes do not suit it (the caller then runs the
    /// portable passes, same bits): an int8 first layer (a file before format 6) is one.
    #[cfg(all(feature = "dsp", target_arch = "arm"))]
    fn forward4_dsp(
        &self,
        member: usize,
        window: &Range<usize>,
        pre: Option<&[i32]>,
        lanes_in: &[i16],
        lanes_out: &mut [i16],
    ) -> bool {
        const BITS: u32 = crate::weights::ENSEMBLE_ACTIVATION_BITS as u32;
        let (i, o) = self.dims();
        let size = weight_bytes(self.weight_bits);
        let start = member * o * i * size;
        let block = self.weights.get(start..start + o * i * size).unwrap_or(&[]);
        let span = 4 * member * o..4 * (member + 1) * o;
        let multipliers = self.multiplier.0.get(span.clone()).unwrap_or(&[]);
        let shifts = self.shift.get(member * o..(member + 1) * o).unwrap_or(&[]);
        match (pre, self.wide_weights()) {
            (None, true) => {
                let biases = self.bias.0.get(span).unwrap_or(&[]);
                crate::dsp::dot4_rows_requant16::<BITS>(
                    block,
                    i,
                    lanes_in,
                    biases,
                    multipliers,
                    shifts,
                    lanes_out,
                )
            }
            (Some(folded), true) if window.len() == 8 => {
                crate::dsp::dot4_rows_requant16_window::<BITS>(
                    block,
                    i,
                    window.start,
                    lanes_in,
                    folded,
                    multipliers,
                    shifts,
                    lanes_out,
                )
            }
            _ => false,
        }
    }

    /// [`Self::forward4`]'s general requantisation of rows `first..` (`acc[0]` is row `first`):
    /// per row the domain check, then [`FastRow`] or [`RowRequant`] of
    /// `(bias + pre) 2^s + acc` (`s` from `action_shift`, `member`'s rows, empty: 0); `folded`
    /// says `pre` already holds the biases and shifts ([`Self::fold_state_part`]).
    #[allow(clippy::too_many_arguments)]
    fn requantise4_rows(
        &self,
        member: usize,
        first: usize,
        pre: Option<&[i32]>,
        action_shift: &[u8],
        folded: bool,
        acc: &[[i32; 4]],
        out: &mut [i16],
    ) {
        let o = usize::from(self.out_dim);
        let (bits, zp) = (self.output_bits, self.zero_point());
        let activation = |y: i32| y.saturating_add(zp).max(zp).min(-zp - 1);
        // |W x| <= columns * 2^14 < FAST_ROW_LIMIT on 8-bit inputs, and the reader bounds it on
        // wide ones: the fast path's bound on the dot product.
        let fast_columns = usize::from(self.in_dim) < 1 << 15;
        let biases = member_rows(self.bias.0, member, o).skip(first);
        let multipliers = member_rows(self.multiplier.0, member, o).skip(first);
        let shifts = self
            .shift
            .get(member * o + first..(member + 1) * o)
            .unwrap_or(&[]);
        let rows = acc.iter().zip(biases).zip(multipliers).zip(shifts);
        for (r, (((acc, b), m), &s)) in (first..).zip(rows) {
            let offset = pre.and_then(|p| p.get(r)).copied().unwrap_or(0);
            let (multiplier, shift) = (le_i32(m), s as i8);
            let bias = if folded { 0 } else { le_i32(b) };
            let action_shift = action_shift.get(r).map_or(0, |&s| u32::from(s) & 15);
            let pre_sum = (i64::from(bias) + i64::from(offset)) << action_shift;
            let pre = bias
                .saturating_add(offset)
                .saturating_mul(1 << action_shift);
            let y = match FastRow::new(pre_sum, multiplier, shift, bits) {
                Some(fast) if fast_columns => acc.map(|a| fast.apply(a)),
                _ => {
                    let requant = RowRequant::new(multiplier, shift);
                    acc.map(|a| activation(requant.apply(pre.saturating_add(a))))
                }
            };
            for (c, y) in y.into_iter().enumerate() {
                if let Some(slot) = out.get_mut(lane(r, c, o)) {
                    *slot = y as i16;
                }
            }
        }
    }

    /// [`Self::forward4`]'s requantisation for a layer whose [`Self::all_rows_fast`] holds: the
    /// same bits with no per-row checks. Rows go four at a time, as fixed-size arrays, so each
    /// output lands at a constant offset of its group of 16 halfwords and no index is checked
    /// inside a group; `pre` (the state part, with `HAS_PRE`) adds to the biases.
    #[cfg_attr(all(feature = "dsp", target_arch = "arm"), allow(dead_code))]
    fn requantise4_fast<const HAS_PRE: bool>(
        &self,
        member: usize,
        pre: &[i32],
        acc: &[[i32; 4]],
        out: &mut [i16],
    ) {
        let o = usize::from(self.out_dim);
        let span = 4 * member * o..4 * (member + 1) * o;
        let biases = self.bias.0.get(span.clone()).unwrap_or(&[]);
        let multipliers = self.multiplier.0.get(span).unwrap_or(&[]);
        let shifts = self.shift.get(member * o..(member + 1) * o).unwrap_or(&[]);
        let quads = acc
            .as_chunks::<4>()
            .0
            .iter()
            .zip(biases.as_chunks::<16>().0)
            .zip(multipliers.as_chunks::<16>().0)
            .zip(shifts.as_chunks::<4>().0)
            .zip(out.as_chunks_mut::<16>().0);
        let pre_quads = pre.as_chunks::<4>().0;
        let mut done = 0;
        for (q, ((((acc, b), m), s), group)) in quads.enumerate() {
            let b = b.as_chunks::<4>().0;
            let biases = if HAS_PRE {
                pre_quads.get(q).copied().unwrap_or([0; 4])
            } else {
                [0, 1, 2, 3].map(|j| le_i32(&b[j]))
            };
            let m = m.as_chunks::<4>().0;
            let bits = self.output_bits;
            // Row 4q + j's candidate c goes to halfword lane(4q + j, c, o) - 16 q, which is
            // [0, 8, 1, 9][j] + 2 c: written out so every offset is a constant.
            let y = fast_rows4(&acc[0], biases[0], &m[0], s[0], bits);
            (group[0], group[2], group[4], group[6]) = (y[0], y[1], y[2], y[3]);
            let y = fast_rows4(&acc[1], biases[1], &m[1], s[1], bits);
            (group[8], group[10], group[12], group[14]) = (y[0], y[1], y[2], y[3]);
            let y = fast_rows4(&acc[2], biases[2], &m[2], s[2], bits);
            (group[1], group[3], group[5], group[7]) = (y[0], y[1], y[2], y[3]);
            let y = fast_rows4(&acc[3], biases[3], &m[3], s[3], bits);
            (group[9], group[11], group[13], group[15]) = (y[0], y[1], y[2], y[3]);
            done += 4;
        }
        // The last `o % 4` rows (none for the usual widths) through the general path.
        if done < o {
            let rest = acc.get(done..).unwrap_or(&[]);
            // With `HAS_PRE`, `pre` already holds the biases and action shifts.
            let pre = if HAS_PRE { Some(pre) } else { None };
            self.requantise4_rows(member, done, pre, &[], HAS_PRE, rest, out);
        }
    }
}

/// One row of a layer whose [`QLayer::all_rows_fast`] holds, for four candidates' dot products:
/// `pre` is the row's bias (plus its state part), `shift` its (negative) shift byte, `bits` the
/// layer's output width.
#[inline(always)]
#[cfg_attr(all(feature = "dsp", target_arch = "arm"), allow(dead_code))]
fn fast_rows4(acc: &[i32; 4], pre: i32, multiplier: &[u8; 4], shift: u8, bits: u8) -> [i16; 4] {
    let right = (-i32::from(shift as i8)) as u32 & 31;
    let fast = FastRow::from_parts(pre, le_i32(multiplier), right, bits);
    acc.map(|a| fast.apply(a) as i16)
}

impl QHead<'_> {
    /// `out = scale * (W_m x + b_m)`, dequantised straight from the int32 accumulators, on int8
    /// or wide inputs `x`; `acc` and `ext` are scratch as for [`QLayer::forward`] (the actor's
    /// heads).
    pub(crate) fn forward<T: Activation>(
        &self,
        member: usize,
        x: &[T],
        acc: &mut [i32],
        ext: &mut [i16],
        out: &mut [f32],
    ) {
        let (i, o) = (usize::from(self.in_dim), usize::from(self.out_dim));
        let weights = (self.weights, self.weight_bits);
        matvec(weights, i, member, o, 0..i, x, acc, ext);
        let rows = acc
            .iter()
            .zip(member_rows(self.bias.0, member, o))
            .zip(member_rows(self.scale.0, member, o));
        for (y, ((&a, b), scale)) in out.iter_mut().zip(rows) {
            *y = le_i32(b).saturating_add(a) as f32 * f32::from_le_bytes(*scale);
        }
    }

    /// [`Self::forward`] for four candidates at once, their inputs as `lanes` of width `in_dim`;
    /// `acc` is scratch of `out_dim` rows.
    pub(crate) fn forward4(
        &self,
        member: usize,
        lanes: &[i16],
        acc: &mut [[i32; 4]],
        out: [&mut [f32]; 4],
    ) {
        let (i, o) = (usize::from(self.in_dim), usize::from(self.out_dim));
        let size = weight_bytes(self.weight_bits);
        let start = member * o * i * size;
        let block = self.weights.get(start..start + o * i * size).unwrap_or(&[]);
        let acc = acc.get_mut(..o).unwrap_or(&mut []);
        if self.wide_weights() {
            dot4_rows16(block, i, i, lanes, acc);
        } else {
            dot4_rows(block, i, 0..i, lanes, acc);
        }
        let rows = acc
            .iter()
            .zip(member_rows(self.bias.0, member, o))
            .zip(member_rows(self.scale.0, member, o));
        let [out0, out1, out2, out3] = out;
        let outs = out0.iter_mut().zip(out1).zip(out2.iter_mut().zip(out3));
        for (((acc, b), scale), ((y0, y1), (y2, y3))) in rows.zip(outs) {
            let (bias, scale) = (le_i32(b), f32::from_le_bytes(*scale));
            let y = acc.map(|a| bias.saturating_add(a) as f32 * scale);
            (*y0, *y1, *y2, *y3) = (y[0], y[1], y[2], y[3]);
        }
    }
}

/// The defining arithmetic of the layers, one input at a time and of any width, row by row
/// through the general requantisation: what every fast path and kernel must equal bit for bit
/// (tests), and what the exporter measures its error with.
#[cfg(feature = "std")]
impl QLayer<'_> {
    /// `clamp(MBQM(bias + W_m x) + zp, zp, 2^(B-1) - 1)` for `member`'s rows, `x` holding the
    /// input's `in_dim` integer values (8-bit or wide).
    pub(crate) fn reference(&self, member: usize, x: &[i32]) -> std::vec::Vec<i32> {
        self.reference_split(member, x, 0, &[], (&[], 0))
    }

    /// [`Self::reference`] of the ensemble's first layer, whose columns `..d` are the state
    /// part and whose rows carry action shifts (`member`'s rows) and, with `k > 0`, a state
    /// residual (`residual`: every member's rows, `d` int8 values each): each row is
    /// `MBQM(((bias + W[:, ..d] x) 2^k + R x) 2^(s - k) + W[:, d..] x)` (saturating to `i32`),
    /// then the zero point and clamp.
    pub(crate) fn reference_split(
        &self,
        member: usize,
        x: &[i32],
        d: usize,
        action_shift: &[u8],
        (residual, k): (&[u8], u8),
    ) -> std::vec::Vec<i32> {
        let (i, o) = self.dims();
        let zp = self.zero_point();
        let dot = |w: &[i32], x: &[i32]| -> i64 {
            w.iter()
                .zip(x)
                .map(|(&w, &x)| i64::from(w) * i64::from(x))
                .sum()
        };
        (member * o..(member + 1) * o)
            .map(|row| {
                let w = row_weights(self.weights, self.weight_bits, row, i);
                let (ws, wa) = w.split_at(d.min(w.len()));
                let r = row_weights(residual, 8, row, d);
                let (state, action) = (dot(ws, x), dot(wa, x.get(d..).unwrap_or(&[])));
                let s = action_shift.get(row - member * o).map_or(0, |&s| s);
                let shift = self.shift.get(row).map_or(0, |&s| s as i8);
                let requant = RowRequant::new(i32_at(self.multiplier.0, row), shift);
                let bias = i32_at(self.bias.0, row);
                let pre = if k == 0 {
                    // Without a residual, the kernels' saturating order (`requantise4_rows`).
                    let pre = bias.saturating_add(state as i32);
                    pre.saturating_mul(1 << (s & 15))
                        .saturating_add(action as i32)
                } else {
                    let fine = ((i64::from(bias) + state) << k) + dot(&r, x);
                    let pre = to_action_unit(fine, s, k) + action;
                    pre.clamp(i32::MIN.into(), i32::MAX.into()) as i32
                };
                let y = requant.apply(pre);
                y.saturating_add(zp).clamp(zp, -zp - 1)
            })
            .collect()
    }
}

/// Row `row`'s `in_dim` weights of a `weight_bits`-wide layer, in column order (halfword weights
/// read through [`crate::quant::wide_slot`]); missing values read 0.
#[cfg(feature = "std")]
pub(crate) fn row_weights(
    weights: &[u8],
    weight_bits: u8,
    row: usize,
    in_dim: usize,
) -> std::vec::Vec<i32> {
    let size = weight_bytes(weight_bits);
    let stored = weights
        .get(row * in_dim * size..(row + 1) * in_dim * size)
        .unwrap_or(&[]);
    (0..in_dim)
        .map(|k| {
            if size == 1 {
                stored.get(k).map_or(0, |&w| i32::from(w as i8))
            } else {
                let slot = crate::quant::wide_slot(k, in_dim);
                stored
                    .get(2 * slot..2 * slot + 2)
                    .map_or(0, |h| i32::from(i16::from_le_bytes([h[0], h[1]])))
            }
        })
        .collect()
}

#[cfg(feature = "std")]
impl QHead<'_> {
    /// `scale * (bias + W_m x)` for `member`'s rows, `x` as for [`QLayer::reference`].
    pub(crate) fn reference(&self, member: usize, x: &[i32]) -> std::vec::Vec<f32> {
        let (i, o) = (usize::from(self.in_dim), usize::from(self.out_dim));
        (member * o..(member + 1) * o)
            .map(|row| {
                let w = row_weights(self.weights, self.weight_bits, row, i);
                let acc: i32 = w.iter().zip(x).map(|(&w, &x)| w * x).sum();
                i32_at(self.bias.0, row).saturating_add(acc) as f32 * f32_at(self.scale.0, row)
            })
            .collect()
    }
}

#[cfg(all(test, feature = "std"))]
mod tests {
    use crate::export::{FloatActor, FloatEnsemble, ModelSpec, build, build_with_activation_bits};
    use crate::quant::lane;
    use crate::weights::{ENSEMBLE_ACTIVATION_BITS, ENSEMBLE_INPUT_BITS, QEnsemble, QLayer};
    use crate::{Model, Rng, SelectionParams};
    use std::vec;
    use std::vec::Vec;

    /// Four candidates through the ensemble's passes, fast and general (and the DSP's fused
    /// kernel where it applies), equal the reference layers (the general requantisation, one
    /// candidate at a time) bit for bit: on the exporter's wide layers (12-bit activations and
    /// action inputs, action shifts), on the same networks exported with 8-bit ones (format
    /// version 1's arithmetic) and with 16-bit ones, at a width of whole words (32) and one
    /// with a partial last group of rows (30).
    #[test]
    fn four_candidate_passes_equal_the_reference_layers_at_every_width() {
        let (d, a) = (7, 3);
        let mut rng = Rng::new(41);
        for h in [32, 30] {
            let actor = FloatActor::random(d, &[h], a, &mut rng);
            let ensemble = FloatEnsemble::random(3, d, &[h, h], a, &mut rng);
            let calibration: Vec<f32> = (0..64 * d).map(|_| rng.normal()).collect();
            let selection = SelectionParams::default();
            let spec = ModelSpec::unit("t", &actor, Some(&ensemble), selection, &calibration);
            for bits in [12, 8, 16] {
                let bytes = if bits == 12 {
                    build(&spec).unwrap().bytes
                } else {
                    build_with_activation_bits(&spec, bits).unwrap().bytes
                };
                let model = Model::from_bytes(&bytes).unwrap();
                let e = model.p.ensemble.as_ref().unwrap();
                let (first, second) = (&e.hidden[0], &e.hidden[1]);
                // The default build (`bits == 12` here): 14-bit inputs, 15-bit hidden layers.
                let (inputs, hidden) = if bits == 12 {
                    (ENSEMBLE_INPUT_BITS, ENSEMBLE_ACTIVATION_BITS)
                } else {
                    (bits, bits)
                };
                assert_eq!((first.output_bits, second.output_bits), (hidden, hidden));
                assert_eq!(e.input_bits, inputs);
                // 8-bit: format version 1's layer (no shifts); default: shifted rows. (At 16 bits
                // the first layer's multipliers exceed 1, outside the fast path, so none shift.)
                let shifted = e.action_shift.iter().any(|&s| s > 0);
                assert!(
                    shifted == (bits == 12) || bits == 16,
                    "{bits}-bit, hidden {h}"
                );
                // A state residual on wide inputs where the rows are fast (always by default).
                let fast = first.all_rows_fast(true);
                let residual = e.state_residual_shift > 0;
                assert_eq!(residual, bits > 8 && fast, "{bits}-bit, hidden {h}");
                assert!(residual || bits != 12, "hidden {h}");
                for trial in 0..10 {
                    check_four_candidates(e, [first, second], (d, a, h), &mut rng, trial);
                }
            }
        }
    }

    fn check_four_candidates(
        e: &QEnsemble<'_>,
        [first, second]: [&QLayer<'_>; 2],
        (d, a, h): (usize, usize, usize),
        rng: &mut Rng,
        trial: usize,
    ) {
        // Four candidates sharing one state.
        let state: Vec<f32> = (0..d).map(|_| rng.normal()).collect();
        let mut state_q = vec![0i16; d];
        super::quantise_wide(&e.input, 0, e.input_bits, &state, &mut state_q);
        let x: Vec<Vec<i32>> = (0..4)
            .map(|_| {
                let action: Vec<f32> = (0..a).map(|_| rng.normal().tanh()).collect();
                let mut q = vec![0i16; a];
                super::quantise_wide(&e.input, d, e.input_bits, &action, &mut q);
                let state = state_q.iter().map(|&v| i32::from(v));
                state.chain(q.iter().map(|&v| i32::from(v))).collect()
            })
            .collect();
        let o = h;
        let residual = (e.state_residual, e.state_residual_shift);
        for member in 0..3 {
            let shifts = &e.action_shift[member * o..(member + 1) * o];
            let want: Vec<Vec<i32>> = x
                .iter()
                .map(|x| first.reference_split(member, x, d, shifts, residual))
                .collect();
            let want2: Vec<Vec<i32>> = want.iter().map(|y| second.reference(member, y)).collect();
            let want_head: Vec<Vec<f32>> = want2
                .iter()
                .map(|y| e.output.reference(member, y))
                .collect();
            let mut state_acc = [0i32; 32];
            let mut ext = [0i16; 32];
            let mut acc4 = [[0i32; 4]; 32];
            first.accumulate_head_columns(member, &state_q, &mut state_acc[..o], &mut ext);
            let lanes_of = |lanes: &[i16], c: usize| -> Vec<i32> {
                (0..h).map(|r| i32::from(lanes[lane(r, c, h)])).collect()
            };
            // int8: the action columns exactly (plain tail), and two words ending at the row's
            // end whose state columns are zero (the DSP's straight-line first-layer shape).
            // Halfword (format 6, rows padded to 12 columns): the controller's two groups, and
            // the whole row.
            let windows = if first.wide_weights() {
                assert_eq!(usize::from(first.in_dim), (d + a).next_multiple_of(4));
                [4..12, 0..12]
            } else {
                [d..d + a, d + a - 8..d + a]
            };
            for window in windows {
                let width = window.len();
                let mut lanes_in = [0i16; 64];
                for (c, x) in x.iter().enumerate() {
                    for (k, col) in window.clone().enumerate() {
                        if (d..d + a).contains(&col) {
                            lanes_in[lane(k, c, width)] = x[col] as i16;
                        }
                    }
                }
                let mut lanes = [0i16; 4 * 32];
                let fast = first.all_rows_fast(e.wide_actions());
                assert!(fast || e.input_bits == 16, "the exporter's rows are fast");
                let mut folded = state_acc;
                let k = e.state_residual_shift;
                let span = if k > 0 {
                    member * o * d..(member + 1) * o * d
                } else {
                    0..0
                };
                let residual = (&state_q[..], &e.state_residual[span], k);
                first.fold_state_part(member, &mut folded[..o], residual, shifts);
                // The general path takes the raw state part (a layer without a residual); the
                // fast one (as the controller runs it, only where the layer is fast) the folded
                // one.
                let passes = [(false, &state_acc), (true, &folded)];
                let runs = |&&(all_fast, _): &&(bool, _)| if all_fast { fast } else { k == 0 };
                for &(all_fast, pre) in passes.iter().filter(runs) {
                    lanes.fill(0);
                    let io = (&lanes_in[..4 * width], &mut lanes[..]);
                    let state = Some(&pre[..o]);
                    let w = window.clone();
                    first.forward4(member, w, state, shifts, io, &mut acc4, all_fast);
                    for (c, want) in want.iter().enumerate() {
                        assert_eq!(&lanes_of(&lanes, c), want, "trial {trial}, {window:?}");
                    }
                }
                let fast2 = second.all_rows_fast(first.output_bits > 8);
                assert!(fast2 || e.input_bits == 16, "the exporter's rows are fast");
                let mut general = [0i16; 4 * 32];
                let io = (&lanes[..], &mut general[..]);
                second.forward4(member, 0..h, None, &[], io, &mut acc4, false);
                let mut quick = [0i16; 4 * 32];
                let io = (&lanes[..], &mut quick[..]);
                second.forward4(member, 0..h, None, &[], io, &mut acc4, true);
                assert_eq!(quick, general, "trial {trial}, member {member}");
                let mut head = [[0f32; 7]; 4];
                let [h0, h1, h2, h3] = &mut head;
                e.output
                    .forward4(member, &general, &mut acc4, [h0, h1, h2, h3]);
                for (c, (want2, want_head)) in want2.iter().zip(&want_head).enumerate() {
                    assert_eq!(&lanes_of(&general, c), want2, "trial {trial}");
                    assert_eq!(head[c][..], want_head[..], "trial {trial}");
                }
            }
        }
    }

    /// The actor's passes on 12-bit (and 8-bit) activations, fast and general, equal the
    /// reference layers and heads bit for bit, at whole-word widths and at widths with tail
    /// columns and rows past a multiple of four.
    #[test]
    fn actor_passes_equal_the_reference_at_every_width() {
        let (d, a) = (9, 3);
        let mut rng = Rng::new(43);
        for hidden in [[32, 32], [30, 21]] {
            let actor = FloatActor::random(d, &hidden, a, &mut rng);
            let calibration: Vec<f32> = (0..64 * d).map(|_| rng.normal()).collect();
            let selection = SelectionParams::default();
            let spec = ModelSpec::unit("t", &actor, None, selection, &calibration);
            for bits in [12, 8] {
                let bytes = build_with_activation_bits(&spec, bits).unwrap().bytes;
                let model = Model::from_bytes(&bytes).unwrap();
                let q = &model.p.actor;
                for _ in 0..10 {
                    let mut bounded = bits > 8;
                    let obs: Vec<f32> = (0..d).map(|_| rng.normal()).collect();
                    let mut x0 = vec![0i16; d];
                    super::quantise_wide(&q.input, 0, q.input_bits, &obs, &mut x0);
                    assert_eq!(q.input_bits, bits);
                    let mut want: Vec<i32> = x0.iter().map(|&v| i32::from(v)).collect();
                    let mut got: Vec<i16> = Vec::new();
                    let (mut acc, mut ext) = ([0i32; 32], [0i16; 4 * 32]);
                    for (l, layer) in q.trunk.iter().enumerate() {
                        assert_eq!(layer.output_bits, bits);
                        let fast = layer.all_rows_fast(bounded);
                        assert!(fast, "the exporter's actor rows are fast");
                        let o = usize::from(layer.out_dim);
                        let mut outs = [[0i16; 32]; 2];
                        for (all_fast, out) in [false, true].into_iter().zip(&mut outs) {
                            if l == 0 {
                                layer.forward(0, &x0, &mut acc, &mut ext, all_fast, &mut out[..o]);
                            } else {
                                layer.forward(0, &got, &mut acc, &mut ext, all_fast, &mut out[..o]);
                            }
                        }
                        want = layer.reference(0, &want);
                        let wide: Vec<i32> = outs[1][..o].iter().map(|&v| i32::from(v)).collect();
                        assert_eq!(outs[0][..o], outs[1][..o], "layer {l}: fast and general");
                        assert_eq!(wide, want, "layer {l}: against the reference");
                        got = outs[1][..o].to_vec();
                        bounded = bits > 8;
                    }
                    for head in [&q.mean, &q.log_std] {
                        let mut out = [0f32; 3];
                        head.forward(0, &got, &mut acc, &mut ext, &mut out);
                        assert_eq!(out[..], head.reference(0, &want)[..]);
                    }
                }
            }
        }
    }
}
