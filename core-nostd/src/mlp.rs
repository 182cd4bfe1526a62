//! Forward passes of the int8 layers of a validated [`Model`](crate::Model).
//!
//! Owns the loops over rows; the integer arithmetic itself is in [`crate::quant`]. Layers may
//! stack several ensemble members' rows, so every pass takes the member index. Rows go two at a
//! time through [`dot2`] so the DSP kernel loads each activation word once per pair. The
//! ensemble's passes (`*_pair`) take two candidates at once through [`dot_pair`], so each weight
//! word is loaded once per two candidates and each row's requantisation constants are read once
//! for both. Slices are
//! taken with `get`, falling back to empty, so these functions hold no panic path even though the
//! reader has already checked every length (a model that exists is consistent). Biases are
//! added with saturation: the reader cannot know which i32 values a writer meant, only keep a
//! corrupt-but-CRC-valid file from overflowing (the writer's biases are far from the limits).

use crate::quant::{RowRequant, dot, dot_pair, dot2};
use crate::weights::{InputQuant, QHead, QLayer};
use core::ops::Range;

/// Quantises `x` with the input's per-dimension affine, starting at dimension `first`:
/// `clamp(round((x - offset) * gain), -127, 127)`.
pub(crate) fn quantise_input(input: &InputQuant<'_>, first: usize, x: &[f32], out: &mut [i8]) {
    let offsets = input
        .offset
        .0
        .get(4 * first..)
        .unwrap_or(&[])
        .chunks_exact(4);
    let gains = input.gain.0.get(4 * first..).unwrap_or(&[]).chunks_exact(4);
    for (((q, &x), offset), gain) in out.iter_mut().zip(x).zip(offsets).zip(gains) {
        let v = (x - f32_le(offset)) * f32_le(gain);
        // Clamped before the cast, so the saturating `as` never has to act.
        *q = libm::roundf(v.clamp(-127.0, 127.0)) as i8;
    }
}

#[inline(always)]
fn f32_le(b: &[u8]) -> f32 {
    f32::from_le_bytes([b[0], b[1], b[2], b[3]])
}

/// Little-endian i32 number `i` of `bytes` (0 past the end, which a valid model never reaches).
#[inline(always)]
fn i32_at(bytes: &[u8], i: usize) -> i32 {
    bytes
        .get(4 * i..4 * i + 4)
        .map_or(0, |b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]))
}

#[inline(always)]
fn f32_at(bytes: &[u8], i: usize) -> f32 {
    bytes.get(4 * i..4 * i + 4).map_or(0.0, f32_le)
}

/// Calls `emit(row, w_row[cols] . x)` for each of `member`'s `out_dim` rows of `in_dim` weights.
#[inline(always)]
fn rows_dot(
    weights: &[u8],
    in_dim: usize,
    member: usize,
    out_dim: usize,
    cols: Range<usize>,
    x: &[i8],
    mut emit: impl FnMut(usize, i32),
) {
    let start = member * out_dim * in_dim;
    let block = weights.get(start..start + out_dim * in_dim).unwrap_or(&[]);
    let in_dim = in_dim.max(1);
    let mut pairs = block.chunks_exact(2 * in_dim);
    let mut row = 0;
    for pair in &mut pairs {
        let (r0, r1) = pair.split_at(in_dim);
        let (a, b) = dot2(
            r0.get(cols.clone()).unwrap_or(&[]),
            r1.get(cols.clone()).unwrap_or(&[]),
            x,
        );
        emit(row, a);
        emit(row + 1, b);
        row += 2;
    }
    if let Some(last) = pairs.remainder().get(..in_dim) {
        emit(row, dot(last.get(cols).unwrap_or(&[]), x));
    }
}

/// `acc[row] = w_row[cols] . x` for `member`'s rows, two rows per [`dot2`] call. Kept free of
/// per-row bias and requantisation work so the loop stays in registers.
#[inline(always)]
fn matvec(
    weights: &[u8],
    in_dim: usize,
    member: usize,
    out_dim: usize,
    cols: Range<usize>,
    x: &[i8],
    acc: &mut [i32],
) {
    let start = member * out_dim * in_dim;
    let block = weights.get(start..start + out_dim * in_dim).unwrap_or(&[]);
    let in_dim = in_dim.max(1);
    let acc = acc.get_mut(..out_dim).unwrap_or(&mut []);
    let mut pairs = block.chunks_exact(2 * in_dim);
    let mut acc_pairs = acc.chunks_exact_mut(2);
    for (pair, a) in (&mut pairs).zip(&mut acc_pairs) {
        let (r0, r1) = pair.split_at(in_dim);
        let (s0, s1) = dot2(
            r0.get(cols.clone()).unwrap_or(&[]),
            r1.get(cols.clone()).unwrap_or(&[]),
            x,
        );
        a[0] = s0;
        a[1] = s1;
    }
    if let (Some(last), [a]) = (pairs.remainder().get(..in_dim), acc_pairs.into_remainder()) {
        *a = dot(last.get(cols).unwrap_or(&[]), x);
    }
}

/// `member`'s `len` entries of a per-row array of `width`-byte values.
#[inline(always)]
fn member_rows(
    bytes: &[u8],
    width: usize,
    member: usize,
    len: usize,
) -> core::slice::ChunksExact<'_, u8> {
    let start = member * len * width;
    bytes
        .get(start..start + len * width)
        .unwrap_or(&[])
        .chunks_exact(width)
}

#[inline(always)]
fn le_i32(b: &[u8]) -> i32 {
    i32::from_le_bytes([b[0], b[1], b[2], b[3]])
}

impl QLayer<'_> {
    fn dims(&self) -> (usize, usize) {
        (usize::from(self.in_dim), usize::from(self.out_dim))
    }

    /// `out = clamp(zp + MBQM(bias + acc), zp, 127)` per row: requantisation with the ReLU folded
    /// into the lower clamp.
    fn requantise(&self, member: usize, acc: &[i32], out: &mut [i8]) {
        let zp = i32::from(self.output_zero_point);
        // As in `forward_pair_cols`: one SSAT for the exporter's zero point.
        if zp == -128 {
            let activation = |y: i32| y.saturating_add(-128).clamp(-128, 127) as i8;
            self.requantise_with(member, acc, out, activation);
        } else {
            let activation = |y: i32| y.saturating_add(zp).clamp(zp, 127) as i8;
            self.requantise_with(member, acc, out, activation);
        }
    }

    /// [`Self::requantise`]'s row loop, `activation` adding the zero point and clamping.
    #[inline(always)]
    fn requantise_with(
        &self,
        member: usize,
        acc: &[i32],
        out: &mut [i8],
        activation: impl Fn(i32) -> i8,
    ) {
        let o = usize::from(self.out_dim);
        let biases = member_rows(self.bias.0, 4, member, o);
        let multipliers = member_rows(self.multiplier.0, 4, member, o);
        let shifts = self.shift.get(member * o..(member + 1) * o).unwrap_or(&[]);
        for ((((q, &a), b), m), &s) in out
            .iter_mut()
            .zip(acc)
            .zip(biases)
            .zip(multipliers)
            .zip(shifts)
        {
            *q = activation(RowRequant::new(le_i32(m), s as i8).apply(le_i32(b).saturating_add(a)));
        }
    }

    /// `out = relu(W_m x + b_m)` in int8, for member `member`; `acc` is scratch of `out_dim` values.
    pub(crate) fn forward(&self, member: usize, x: &[i8], acc: &mut [i32], out: &mut [i8]) {
        let (i, o) = self.dims();
        matvec(self.weights, i, member, o, 0..i, x, acc);
        self.requantise(member, acc, out);
    }

    /// The part of `member`'s dot products that depends on the first `x.len()` inputs only:
    /// `acc = W_m[:, ..k] x` (the state part of the ensemble's first layer, once per tick).
    pub(crate) fn accumulate_head_columns(&self, member: usize, x: &[i8], acc: &mut [i32]) {
        let (i, o) = self.dims();
        matvec(self.weights, i, member, o, 0..x.len(), x, acc);
    }

    /// Two candidates through `member`'s rows: `out_c = relu(b_m + (offset + W_m[:, cols] x_c))`,
    /// `offsets` giving each row's state-part accumulator (all 0 makes it [`Self::forward`]: the
    /// adds saturate in this order). `ext` is the inputs' [`widen_pair`](crate::quant::widen_pair).
    /// Generic over the offsets so the plain layer's zeros cost nothing.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn forward_pair_cols(
        &self,
        member: usize,
        cols: Range<usize>,
        offsets: impl Iterator<Item = i32>,
        x: [&[i8]; 2],
        ext: &[u32],
        out0: &mut [i8],
        out1: &mut [i8],
    ) {
        let zp = i32::from(self.output_zero_point);
        // Post-ReLU activations calibrated onto [-128, 127] (every layer the exporter writes)
        // clamp to the full int8 range: one SSAT instead of two compare-and-selects.
        if zp == -128 {
            let activation = |y: i32| y.saturating_add(-128).clamp(-128, 127) as i8;
            self.rows_pair(member, cols, offsets, x, ext, out0, out1, activation);
        } else {
            let activation = |y: i32| y.saturating_add(zp).clamp(zp, 127) as i8;
            self.rows_pair(member, cols, offsets, x, ext, out0, out1, activation);
        }
    }

    /// [`Self::forward_pair_cols`]'s row loop, `activation` adding the zero point and clamping.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn rows_pair(
        &self,
        member: usize,
        cols: Range<usize>,
        offsets: impl Iterator<Item = i32>,
        x: [&[i8]; 2],
        ext: &[u32],
        out0: &mut [i8],
        out1: &mut [i8],
        activation: impl Fn(i32) -> i8,
    ) {
        let (i, o) = self.dims();
        let start = member * o * i;
        let block = self.weights.get(start..start + o * i).unwrap_or(&[]);
        let biases = member_rows(self.bias.0, 4, member, o);
        let multipliers = member_rows(self.multiplier.0, 4, member, o);
        let shifts = self.shift.get(member * o..(member + 1) * o).unwrap_or(&[]);
        let rows = block.chunks_exact(i.max(1)).zip(biases).zip(multipliers);
        for (((((row, b), m), &s), offset), (y0, y1)) in rows
            .zip(shifts)
            .zip(offsets)
            .zip(out0.iter_mut().zip(out1.iter_mut()))
        {
            let (a0, a1) = dot_pair(row.get(cols.clone()).unwrap_or(&[]), x[0], x[1], ext);
            let (bias, requant) = (le_i32(b), RowRequant::new(le_i32(m), s as i8));
            let finish =
                |a: i32| activation(requant.apply(bias.saturating_add(offset.saturating_add(a))));
            (*y0, *y1) = (finish(a0), finish(a1));
        }
    }

    /// [`Self::forward`] for two candidates at once (`ext`: their
    /// [`widen_pair`](crate::quant::widen_pair)).
    pub(crate) fn forward_pair(
        &self,
        member: usize,
        x: [&[i8]; 2],
        ext: &[u32],
        out: [&mut [i8]; 2],
    ) {
        let i = usize::from(self.in_dim);
        let [out0, out1] = out;
        let zeros = core::iter::repeat(0);
        self.forward_pair_cols(member, 0..i, zeros, x, ext, out0, out1);
    }

    /// Finishes [`Self::accumulate_head_columns`] for two candidates with the remaining inputs
    /// `x` (their action parts; `ext` their [`widen_pair`](crate::quant::widen_pair)) and
    /// requantises: `out_c = relu(b_m + (state_acc + W_m[:, k..] x_c))`.
    pub(crate) fn forward_tail_columns_pair(
        &self,
        member: usize,
        state_acc: &[i32],
        x: [&[i8]; 2],
        ext: &[u32],
        out: [&mut [i8]; 2],
    ) {
        let i = usize::from(self.in_dim);
        let cols = i.saturating_sub(x[0].len().min(x[1].len()))..i;
        let [out0, out1] = out;
        let offsets = state_acc.iter().copied();
        self.forward_pair_cols(member, cols, offsets, x, ext, out0, out1);
    }
}

impl QHead<'_> {
    /// `out = scale * (W_m x + b_m)`, dequantised straight from the int32 accumulators.
    pub(crate) fn forward(&self, member: usize, x: &[i8], out: &mut [f32]) {
        let (i, o) = (usize::from(self.in_dim), usize::from(self.out_dim));
        let base = member * o;
        rows_dot(self.weights, i, member, o, 0..i, x, |row, sum| {
            let index = base + row;
            if let Some(y) = out.get_mut(row) {
                *y = i32_at(self.bias.0, index).saturating_add(sum) as f32
                    * f32_at(self.scale.0, index);
            }
        });
    }
}

impl QHead<'_> {
    /// [`Self::forward`] for two candidates at once (`ext`: their
    /// [`widen_pair`](crate::quant::widen_pair)).
    pub(crate) fn forward_pair(
        &self,
        member: usize,
        x: [&[i8]; 2],
        ext: &[u32],
        out: [&mut [f32]; 2],
    ) {
        let (i, o) = (usize::from(self.in_dim), usize::from(self.out_dim));
        let start = member * o * i;
        let block = self.weights.get(start..start + o * i).unwrap_or(&[]);
        let rows = block
            .chunks_exact(i.max(1))
            .zip(member_rows(self.bias.0, 4, member, o))
            .zip(member_rows(self.scale.0, 4, member, o));
        let [out0, out1] = out;
        for (((row, b), scale), (y0, y1)) in rows.zip(out0.iter_mut().zip(out1.iter_mut())) {
            let (a0, a1) = dot_pair(row, x[0], x[1], ext);
            let (bias, scale) = (le_i32(b), f32_le(scale));
            *y0 = bias.saturating_add(a0) as f32 * scale;
            *y1 = bias.saturating_add(a1) as f32 * scale;
        }
    }
}

#[cfg(all(test, feature = "std"))]
mod tests {
    use crate::export::{FloatActor, FloatEnsemble, ModelSpec, build};
    use crate::{Model, Rng, SelectionParams};
    use std::vec;

    #[test]
    fn split_first_layer_equals_the_full_layer() {
        let (d, a) = (7, 3);
        let mut rng = Rng::new(41);
        let actor = FloatActor::random(d, &[16], a, &mut rng);
        let ensemble = FloatEnsemble::random(3, d, &[16, 16], a, &mut rng);
        let calibration: vec::Vec<f32> = (0..64 * d).map(|_| rng.normal()).collect();
        let (zeros, ones) = (vec![0.0; d], vec![1.0; d]);
        let spec = ModelSpec {
            task: "t",
            obs_dim: d,
            action_dim: a,
            actor: &actor,
            ensemble: Some(&ensemble),
            obs_mean: &zeros,
            obs_std: &ones,
            delta_mean: &zeros,
            delta_std: &ones,
            action_scale: &[1.0; 3],
            action_bias: &[0.0; 3],
            selection: SelectionParams::default(),
            calibration: &calibration,
        };
        let bytes = build(&spec).unwrap().bytes;
        let model = Model::from_bytes(&bytes).unwrap();
        let e = model.p.ensemble.as_ref().unwrap();
        let first = &e.hidden[0];
        for trial in 0..20 {
            let raw: vec::Vec<f32> = (0..d + a).map(|_| rng.normal()).collect();
            let mut x = vec![0i8; d + a];
            super::quantise_input(&e.input, 0, &raw, &mut x);
            for member in 0..3 {
                let (mut full, mut split, mut other) = ([0i8; 16], [0i8; 16], [0i8; 16]);
                let (mut acc, mut state) = ([0i32; 16], [0i32; 16]);
                let zeros = [0i8; 3];
                let mut ext = [0u32; 16];
                crate::quant::widen_pair(&x[d..], &zeros, &mut ext);
                first.forward(member, &x, &mut acc, &mut full);
                first.accumulate_head_columns(member, &x[..d], &mut state);
                first.forward_tail_columns_pair(
                    member,
                    &state,
                    [&x[d..], &zeros],
                    &ext,
                    [&mut split, &mut other],
                );
                assert_eq!(full, split, "trial {trial}, member {member}");
                let mut with_zeros = x.clone();
                with_zeros[d..].fill(0);
                first.forward(member, &with_zeros, &mut acc, &mut full);
                assert_eq!(full, other, "trial {trial}, member {member}");
            }
        }
    }
}
