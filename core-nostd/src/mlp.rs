//! Forward passes of the int8 layers of a validated [`Model`](crate::Model).
//!
//! Owns the loops over rows; the integer arithmetic itself is in [`crate::quant`]. Layers may
//! stack several ensemble members' rows, so every pass takes the member index. Rows go two at a
//! time through [`dot2`] so the DSP kernel loads each activation word once per pair. Slices are
//! taken with `get`, falling back to empty, so these functions hold no panic path even though the
//! reader has already checked every length (a model that exists is consistent). Biases are
//! added with saturation: the reader cannot know which i32 values a writer meant, only keep a
//! corrupt-but-CRC-valid file from overflowing (the writer's biases are far from the limits).

use crate::quant::{dot, dot2, requantise};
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
        let o = usize::from(self.out_dim);
        let zp = i32::from(self.output_zero_point);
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
            *q = requantise(le_i32(b).saturating_add(a), le_i32(m), s as i8)
                .saturating_add(zp)
                .clamp(zp, 127) as i8;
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

    /// Finishes [`Self::accumulate_head_columns`] with the remaining inputs `x` (the action part,
    /// per candidate) and requantises: `out = relu(b_m + state_acc + W_m[:, k..] x)`; `acc` is scratch.
    pub(crate) fn forward_tail_columns(
        &self,
        member: usize,
        state_acc: &[i32],
        x: &[i8],
        acc: &mut [i32],
        out: &mut [i8],
    ) {
        let (i, o) = self.dims();
        matvec(
            self.weights,
            i,
            member,
            o,
            i.saturating_sub(x.len())..i,
            x,
            acc,
        );
        for (a, s) in acc.iter_mut().zip(state_acc) {
            *a = s.saturating_add(*a);
        }
        self.requantise(member, acc, out);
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
                let (mut full, mut split) = ([0i8; 16], [0i8; 16]);
                let (mut acc, mut state) = ([0i32; 16], [0i32; 16]);
                first.forward(member, &x, &mut acc, &mut full);
                first.accumulate_head_columns(member, &x[..d], &mut state);
                first.forward_tail_columns(member, &state, &x[d..], &mut acc, &mut split);
                assert_eq!(full, split, "trial {trial}, member {member}");
            }
        }
    }
}
