//! Forward passes of the int8 layers of a validated [`Model`](crate::Model).
//!
//! Owns the loops over rows; the integer arithmetic itself is in [`crate::quant`]. Layers may
//! stack several ensemble members' rows, so every pass takes the member index. Slices are taken
//! with `get`, falling back to empty, so these functions hold no panic path even though the
//! reader has already checked every length (a model that exists is consistent). Biases are
//! added with saturation: the reader cannot know which i32 values a writer meant, only keep a
//! corrupt-but-CRC-valid file from overflowing (the writer's biases are far from the limits).

use crate::quant::{dot, multiply_by_quantized_multiplier};
use crate::weights::{InputQuant, QHead, QLayer};

/// Quantises `x` with the input's per-dimension affine: `clamp(round((x - offset) * gain), -127, 127)`.
pub(crate) fn quantise_input(input: &InputQuant<'_>, first: usize, x: &[f32], out: &mut [i8]) {
    let offsets = input.offset.iter().skip(first);
    let gains = input.gain.iter().skip(first);
    for (((q, &x), offset), gain) in out.iter_mut().zip(x).zip(offsets).zip(gains) {
        // Clamped before the cast, so the saturating `as` never has to act.
        *q = libm::roundf(((x - offset) * gain).clamp(-127.0, 127.0)) as i8;
    }
}

fn rows<'w>(
    weights: &'w [u8],
    in_dim: usize,
    member: usize,
    out_dim: usize,
) -> core::slice::ChunksExact<'w, u8> {
    let start = member * out_dim * in_dim;
    weights
        .get(start..start + out_dim * in_dim)
        .unwrap_or(&[])
        .chunks_exact(in_dim.max(1))
}

impl QLayer<'_> {
    fn dims(&self) -> (usize, usize) {
        (usize::from(self.in_dim), usize::from(self.out_dim))
    }

    /// Requantises accumulators of `member`'s rows into int8 outputs, ReLU folded into the clamp.
    fn requantise(&self, member: usize, acc: impl Iterator<Item = i32>, out: &mut [i8]) {
        let (_, o) = self.dims();
        let multipliers = self.multiplier.iter().skip(member * o);
        let shifts = self.shift.iter().skip(member * o);
        let zp = i32::from(self.output_zero_point);
        for (((q, acc), m), &s) in out.iter_mut().zip(acc).zip(multipliers).zip(shifts) {
            *q = multiply_by_quantized_multiplier(acc, m, s as i8)
                .saturating_add(zp)
                .clamp(zp, 127) as i8;
        }
    }

    /// `out = relu(W_m x + b_m)` in int8, for member `member`.
    pub(crate) fn forward(&self, member: usize, x: &[i8], out: &mut [i8]) {
        let (i, o) = self.dims();
        let biases = self.bias.iter().skip(member * o);
        let acc = rows(self.weights, i, member, o)
            .zip(biases)
            .map(|(row, b)| b.saturating_add(dot(row, x)));
        self.requantise(member, acc, out);
    }

    /// The part of `member`'s accumulators that depends on the first `x.len()` inputs only:
    /// `acc = b_m + W_m[:, ..k] x` (the state part of the ensemble's first layer, once per tick).
    pub(crate) fn accumulate_head_columns(&self, member: usize, x: &[i8], acc: &mut [i32]) {
        let (i, o) = self.dims();
        let biases = self.bias.iter().skip(member * o);
        for ((a, row), b) in acc
            .iter_mut()
            .zip(rows(self.weights, i, member, o))
            .zip(biases)
        {
            *a = b.saturating_add(dot(row.get(..x.len()).unwrap_or(&[]), x));
        }
    }

    /// Finishes [`Self::accumulate_head_columns`] with the remaining inputs `x` (the action part,
    /// per candidate) and requantises: `out = relu(acc + W_m[:, k..] x)`.
    pub(crate) fn forward_tail_columns(
        &self,
        member: usize,
        acc: &[i32],
        x: &[i8],
        out: &mut [i8],
    ) {
        let (i, o) = self.dims();
        let first = i.saturating_sub(x.len());
        let sums = rows(self.weights, i, member, o)
            .zip(acc)
            .map(|(row, a)| a.saturating_add(dot(row.get(first..).unwrap_or(&[]), x)));
        self.requantise(member, sums, out);
    }
}

impl QHead<'_> {
    /// `out = scale * (W_m x + b_m)`, dequantised straight from the int32 accumulators.
    pub(crate) fn forward(&self, member: usize, x: &[i8], out: &mut [f32]) {
        let (i, o) = (usize::from(self.in_dim), usize::from(self.out_dim));
        let biases = self.bias.iter().skip(member * o);
        let scales = self.scale.iter().skip(member * o);
        for (((y, row), b), s) in out
            .iter_mut()
            .zip(rows(self.weights, i, member, o))
            .zip(biases)
            .zip(scales)
        {
            *y = (b.saturating_add(dot(row, x))) as f32 * s;
        }
    }
}
