//! Post-training quantisation of the float networks into the weights format, and its report.
//!
//! Scheme (TFLite's int8 weights, wider where they pay, wider activations): weights symmetric per
//! output row (`s_w = max|row| / (2^(W-1) - 1)`, `W = 8` as TFLite or wider, see below), rounded
//! onto that grid by GPTQ against the layer's calibration inputs as the quantised network
//! computes them ([`super::gptq`]; to nearest and int8 everywhere under
//! [`super::build_with_activation_bits`], format version 1's quantiser); every post-ReLU activation `B` bits wide (12 in the actor where the layer it
//! feeds allows, see [`wide_bits`], and 15 in the ensemble; 8 as TFLite) with zero point `-2^(B-1)` and a scale of its own *per
//! channel* for the ensemble, per layer for the actor, calibrated on every row of the calibration set
//! (`[0, max_j]` onto the `2^B` levels, a wide channel's step at least twice its row's
//! accumulator unit); biases int32 in units of `s_w` with the input zero point folded in;
//! requantisation multiplier `s_w / s_out[row]` as Q31 plus shift. A channel's scale is folded
//! into the next layer's weight column (`W'[i][j] = W[i][j] s_j`), so every layer's input has
//! unit scale and per-row multipliers carry the per-channel output scales.
//!
//! Why wide: with 8 bits, the rounding of the actor's observation and of the ensemble's inputs
//! and hidden layers was most of the int8 error on trained runs (core README, "Faithfulness on
//! trained runs": the action error fell 2-8x, the default rule's rank correlation 0.22 to 0.65);
//! past 12 bits nothing improves: the weights' rounding is what is left (measured there), hence
//! GPTQ.
//!
//! Inputs are signed with zero point 0, per dimension, 12-bit: the actor's raw observation
//! through an affine onto the input range over the calibration range widened by
//! [`INPUT_HEADROOM`]; the ensemble's z-scored state dimensions over `[-h_k, h_k]` (`h_k` the
//! largest calibration |z| widened the same way, at least 1) and its actions over their exact
//! range `[-1, 1]`. Each dimension's affine is folded into the first layer's weights (and, for
//! the actor's offset, its bias), so the float networks are unchanged. The ensemble's first
//! layer gives each row an action shift: its action weights in units `2^-s` of its state
//! weights, `s` the largest that keeps them int8, the row's worst case under the reader's bound
//! and its multiplier on the fast path. Its state columns are rounded onto a grid `2^-8` of the
//! row's step (GPTQ over the whole row, each column within its own bound) and stored as the
//! int8 weight plus an int8 *state residual* (format version 4): 16-bit state weights in the
//! once-per-tick state part, the per-candidate action window unchanged. Output layers are
//! dequantised straight from int32.
//!
//! Weight widths (format version 3): halfword weights in the ensemble's layers past the first
//! and its output head (with 8-bit weights their rounding was the limiter of `u`), and in every
//! actor layer but the log_std head, 16 bits wide (at most what the actor's biases allow,
//! [`bias_weight_bits`]), each row's step bounded by that row ([`quantise_rows`]): its
//! `sum |w_q| 2^(B-1)` under the reader's bound. Until 2026-12-22 the width was the one at which
//! a row of all-extreme levels would fit (11 bits at 128 columns of 13-bit inputs), and the
//! actor's hidden layers were int8; a trained row's `sum |w|` is a fraction of the all-extreme
//! one, and the finer steps cut a trained ensemble's output error about five times and a
//! trained actor's action error about five times (core README, "Rows bounded one by one"), for
//! twice the actor's hidden bytes. The ensemble's first layer keeps int8 weights: its action part is the
//! per-candidate window with its action shifts, and its state part, the actor's kind of
//! matrix-vector product once per tick, gets its finer levels from the state residual, which
//! on trained runs was what the same-candidate rate lacked (core README, "Format 4").

use super::float::{FloatActor, FloatEnsemble, FloatLayer, relu};
use super::gptq::Rounding;
use super::{BuildError, Built, ModelSpec};
use crate::mlp::quantise_wide;
use crate::quant::{FAST_ROW_BITS_PLUS_SHIFT, MAX_SHIFT, MIN_SHIFT};
use crate::rng::Rng;
use crate::weights::{
    ENSEMBLE_ACTIVATION_BITS, ENSEMBLE_INPUT_BITS, F32s, FORMAT_VERSION, I32s, InputQuant, MAGIC,
    MAX_ACTION_SHIFT, MAX_HIDDEN_LAYERS, MAX_RESIDUAL_SHIFT, MAX_WEIGHT_BITS, MAX_WIDE_DOT,
    MIN_ACTIVATION_BITS, MIN_WEIGHT_BITS, Model, Payload, QActor, QEnsemble, QHead, QLayer,
    WIDE_ACTIVATION_BITS, first_layer_width, first_row_pre_bound,
};
use crate::{LOG_STD_MAX, LOG_STD_MIN};
use serde::Serialize;
use std::string::{String, ToString};
use std::vec::Vec;
use std::{format, vec};

/// Factor by which the calibration range of each input is widened, so states slightly outside
/// the calibration set are represented rather than clipped (costs a third of a bit).
pub const INPUT_HEADROOM: f32 = 1.25;
/// Smallest half-range of an actor input dimension (a dimension constant over the calibration
/// set still gets a usable scale).
const MIN_HALF_RANGE: f32 = 1e-3;
/// Most calibration rows GPTQ, the input ranges and the per-layer report use; longer sets are
/// subsampled evenly for them, while the activation ranges take every row (up to
/// [`MAX_RANGE_ROWS`]).
pub const MAX_CALIBRATION: usize = 2048;
/// Most calibration rows the activation ranges take (every row of a 100k-step run's replay
/// buffer; a 1e6-step run's is subsampled evenly to this, which bounds the float pass's time
/// and memory).
pub const MAX_RANGE_ROWS: usize = 131_072;
/// Policy actions sampled per calibration state (besides `tanh(mu)`) for the ensemble's inputs.
const CALIBRATION_ACTIONS: usize = 3;
/// Smallest ratio of a hidden channel's output step to its row's accumulator unit: above 2, so
/// every requantisation multiplier is under 1/2 (a right shift of at least 1, the fast path's).
const MIN_OUTPUT_STEPS_PER_UNIT: f64 = 2.0 * (1.0 + 1e-6);

/// The share of [`MAX_WIDE_DOT`] a halfword row's worst case and folded bias may each use
/// ([`quantise_rows`]): the rest is the rounding's room.
const ROW_BUDGET: f64 = 0.875;

/// How much a row's step grows when its rounding left the bound ([`quantise_rows`]).
const ROW_STEP_GROWTH: f64 = 1.03125;

/// Zero point of a post-ReLU activation of `bits` bits: real 0 at the bottom of its range.
fn relu_zero_point(bits: u8) -> i32 {
    -(1i32 << (bits - 1))
}

/// The width of a hidden layer whose outputs feed a layer (or head) of `next_in` columns:
/// `bits` ([`WIDE_ACTIVATION_BITS`] in the actor, [`ENSEMBLE_ACTIVATION_BITS`] in the ensemble)
/// when the next layer's worst-case dot product over such inputs (`next_in * 127 * 2^(B-1)`)
/// stays under the reader's bound, else 8.
fn wide_bits(next_in: usize, bits: u8) -> u8 {
    let wide = next_in as i64 * 127 * (1i64 << (bits - 1));
    if wide < MAX_WIDE_DOT { bits } else { 8 }
}

/// Error of one quantised layer against the f32 reference, over the calibration set (errors
/// propagate: layer `l` sees the quantised output of layer `l - 1`, as on the robot).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LayerError {
    /// E.g. `actor.trunk.0`, `actor.mean`, `ensemble.hidden.1`, `ensemble.output`.
    pub layer: String,
    /// Largest absolute error of a dequantised output.
    pub max_abs_error: f32,
    /// Root-mean-square error.
    pub rms_error: f32,
    /// Largest absolute f32 output, for scale.
    pub max_abs_reference: f32,
}

/// Quantised vs f32 error of a built model.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct QuantReport {
    /// Calibration observations used.
    pub samples: usize,
    /// Per-layer errors, network by network, input side first.
    pub layers: Vec<LayerError>,
    /// Largest absolute error of the deterministic action, env units.
    pub action_max_abs_error: f32,
    /// RMS error of the deterministic action, env units.
    pub action_rms_error: f32,
}

impl core::fmt::Display for QuantReport {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        writeln!(
            f,
            "{:<20} {:>12} {:>12} {:>12}",
            "layer", "max |err|", "rms err", "max |f32|"
        )?;
        for l in &self.layers {
            writeln!(
                f,
                "{:<20} {:>12.5} {:>12.5} {:>12.5}",
                l.layer, l.max_abs_error, l.rms_error, l.max_abs_reference
            )?;
        }
        write!(
            f,
            "action (env units): max |err| {:.5}, rms {:.5}, over {} calibration states",
            self.action_max_abs_error, self.action_rms_error, self.samples
        )
    }
}

#[derive(Default)]
struct ErrorAccumulator {
    max_abs: f32,
    sum_sq: f64,
    count: usize,
    max_ref: f32,
}

impl ErrorAccumulator {
    fn add(&mut self, quantised: f32, reference: f32) {
        let e = (quantised - reference).abs();
        self.max_abs = self.max_abs.max(e);
        self.sum_sq += f64::from(e) * f64::from(e);
        self.count += 1;
        self.max_ref = self.max_ref.max(reference.abs());
    }
    fn rms(&self) -> f32 {
        if self.count == 0 {
            0.0
        } else {
            (self.sum_sq / self.count as f64).sqrt() as f32
        }
    }
    fn finish(&self, layer: String) -> LayerError {
        LayerError {
            layer,
            max_abs_error: self.max_abs,
            rms_error: self.rms(),
            max_abs_reference: self.max_ref,
        }
    }
}

fn f32_bytes(xs: impl IntoIterator<Item = f32>) -> Vec<u8> {
    xs.into_iter().flat_map(f32::to_le_bytes).collect()
}

fn i32_bytes(xs: impl IntoIterator<Item = i32>) -> Vec<u8> {
    xs.into_iter().flat_map(i32::to_le_bytes).collect()
}

/// TFLite's `QuantizeMultiplier`: `real = multiplier * 2^(shift - 31)`, multiplier in `[2^30, 2^31)`.
fn quantize_multiplier(real: f64, what: &'static str) -> Result<(i32, i8), BuildError> {
    if real <= 0.0 {
        return Ok((0, 0));
    }
    let (fraction, exponent) = libm::frexp(real);
    let mut q = (fraction * (1u64 << 31) as f64).round() as i64;
    let mut shift = exponent;
    if q == 1 << 31 {
        q /= 2;
        shift += 1;
    }
    if shift < MIN_SHIFT {
        return Ok((0, 0));
    }
    if shift > MAX_SHIFT {
        return Err(BuildError::Overflow { what });
    }
    Ok((q as i32, shift as i8))
}

/// The largest level of `weight_bits`-bit symmetric weights, `2^(W-1) - 1` (127 for int8).
fn max_level(weight_bits: u8) -> i32 {
    (1i32 << (weight_bits - 1)) - 1
}

/// At most `top`, the widest weight width at which every row's bias in units of its weight step,
/// `|b| (2^(W-1) - 1) / max|w|`, stays under 2^28: a finer step makes the integer bias larger,
/// and a hidden layer's fast requantisation takes `|bias| < 2^29` only (a head's int32 sum
/// must not saturate). The actor's first layer, whose bias carries the observation's centre,
/// is the one this bounds in practice. 8 when even int8 does not fit (then [`quantise_bias`]
/// decides, as before).
fn bias_weight_bits(w: &[f64], b: &[f64], in_dim: usize, top: u8) -> u8 {
    let ratio = w
        .chunks_exact(in_dim.max(1))
        .zip(b)
        .map(|(row, b)| {
            let max = row.iter().fold(0.0f64, |m, w| m.max(w.abs()));
            if max > 0.0 { b.abs() / max } else { 0.0 }
        })
        .fold(0.0f64, f64::max);
    (MIN_WEIGHT_BITS..=top)
        .rev()
        .find(|&bits| ratio * f64::from(max_level(bits)) < f64::from(1u32 << 28))
        .unwrap_or(MIN_WEIGHT_BITS)
}

/// The stored bytes of `rows` of `in_dim` levels each, `weight_bits` wide: bytes for int8,
/// little-endian `i16` in [`crate::quant::wide_slot`]'s column order for wider ones.
fn weight_bytes_of(levels: &[i32], in_dim: usize, weight_bits: u8) -> Vec<u8> {
    if weight_bits <= MIN_WEIGHT_BITS {
        return levels.iter().map(|&q| (q as i8) as u8).collect();
    }
    let mut out = Vec::with_capacity(2 * levels.len());
    for row in levels.chunks_exact(in_dim.max(1)) {
        for slot in 0..row.len() {
            let q = row[crate::quant::wide_slot(slot, in_dim)] as i16;
            out.extend(q.to_le_bytes());
        }
    }
    out
}

/// Per-row symmetric weights of `weight_bits` bits (rounded by `rounding`) and their scales.
///
/// With `bound = Some(input_bits, zp_in)` (halfword weights on wide inputs) each row's step is
/// also at least what keeps *that row* inside the reader's bound: `sum |w_q| 2^(B-1)` (the
/// row's worst case, [`crate::FormatError::RowOverflow`]'s check) and its folded bias
/// `|round(b / s_w) - zp_in sum w_q|` (the fast requantisation's `pre`) each under
/// [`ROW_BUDGET`] of [`MAX_WIDE_DOT`]. A trained row's `sum |w|` is a fraction of `in_dim max |w|`,
/// so its levels can be finer than a width chosen for a row of all-extreme levels allows; a row
/// that the rounding pushes past the bound is rounded again on a coarser step.
///
/// `floors` (one per row, or empty) are smallest steps: a hidden row's requantisation multiplier
/// `s_w / s_out` must keep its right shift inside [`crate::quant::fast_shift_range`], which a
/// row of small weights feeding a channel of large activations would otherwise leave for the
/// slow path.
fn quantise_rows(
    weights: &[f64],
    bias: &[f64],
    in_dim: usize,
    rounding: &Rounding,
    weight_bits: u8,
    bound: Option<(u8, i32)>,
    floors: &[f64],
) -> (Vec<i32>, Vec<f64>) {
    let top = max_level(weight_bits);
    let mut q = Vec::with_capacity(weights.len());
    let mut scales = Vec::new();
    for (r, (row, &b)) in weights.chunks_exact(in_dim).zip(bias).enumerate() {
        let mut scale = unbounded_step(row, weight_bits);
        let Some((input_bits, zp_in)) = bound.filter(|_| row.iter().any(|&w| w != 0.0)) else {
            scales.push(scale);
            q.extend(rounding.round(row, &vec![scale; in_dim], top));
            continue;
        };
        let (max_x, budget) = (
            (1i64 << (input_bits - 1)) as f64,
            ROW_BUDGET * MAX_WIDE_DOT as f64,
        );
        let abs_sum: f64 = row.iter().map(|w| w.abs()).sum();
        scale = scale.max(abs_sum * max_x / budget);
        if let Some(&floor) = floors.get(r) {
            scale = scale.max(floor);
        }
        loop {
            let levels = rounding.round(row, &vec![scale; in_dim], top);
            let abs: i64 = levels.iter().map(|&l| i64::from(l).abs()).sum();
            let sum: i64 = levels.iter().map(|&l| i64::from(l)).sum();
            let pre = (b / scale).round().abs() + (i64::from(zp_in) * sum).abs() as f64;
            if (abs as f64) * max_x < budget && pre < budget {
                scales.push(scale);
                q.extend(levels);
                break;
            }
            scale *= ROW_STEP_GROWTH;
        }
    }
    (q, scales)
}

/// `round(b / s_w) - zp_in * sum(w_q)` per row (unit input scale), checked to fit an i32.
fn quantise_bias(
    bias: &[f64],
    wq: &[i32],
    in_dim: usize,
    row_scales: &[f64],
    zp_in: i32,
    what: &'static str,
) -> Result<Vec<i32>, BuildError> {
    bias.iter()
        .zip(wq.chunks_exact(in_dim))
        .zip(row_scales)
        .map(|((b, row), s_w)| {
            let sum: i64 = row.iter().map(|&w| i64::from(w)).sum();
            let q = (b / s_w).round() - (i64::from(zp_in) * sum) as f64;
            if q.abs() < f64::from(i32::MAX) {
                Ok(q as i32)
            } else {
                Err(BuildError::Overflow { what })
            }
        })
        .collect()
}

/// A layer being written: all members' rows stacked.
#[derive(Default)]
struct LayerBytes {
    in_dim: u16,
    out_dim: u16,
    /// Hidden layers: the activation width.
    output_bits: u8,
    /// The weight width (8: int8).
    weight_bits: u8,
    /// The width of the layer's inputs when its halfword rows are bounded one by one
    /// ([`quantise_rows`]); 0 otherwise.
    input_bits: u8,
    weights: Vec<u8>,
    bias: Vec<u8>,
    multiplier: Vec<u8>,
    shift: Vec<u8>,
    /// Head layers: `s_w` per row.
    scale: Vec<u8>,
}

impl LayerBytes {
    fn new(in_dim: usize, out_dim: usize, output_bits: u8) -> Self {
        Self {
            in_dim: in_dim as u16,
            out_dim: out_dim as u16,
            output_bits,
            weight_bits: MIN_WEIGHT_BITS,
            ..Self::default()
        }
    }

    /// The same with `weight_bits`-wide weights.
    fn with_weight_bits(self, weight_bits: u8) -> Self {
        Self {
            weight_bits,
            ..self
        }
    }

    /// The same with halfword rows each bounded on its own for `input_bits`-wide inputs
    /// ([`quantise_rows`]; int8 rows keep their `max |w| / 127` steps).
    fn on_inputs(self, input_bits: u8) -> Self {
        Self { input_bits, ..self }
    }

    /// [`quantise_rows`] for this layer, whose rows requantise to `s_out` (a hidden layer) or
    /// are dequantised by their own steps (a head, `s_out` empty).
    fn quantise(
        &self,
        w: &[f64],
        b: &[f64],
        rounding: &Rounding,
        zp_in: i32,
        s_out: &[f64],
    ) -> (Vec<i32>, Vec<f64>) {
        let bound = (self.weight_bits > MIN_WEIGHT_BITS && self.input_bits > 0)
            .then_some((self.input_bits, zp_in));
        // The smallest multiplier whose right shift the fast requantisation takes is
        // 2^(B - 29): frexp's exponent must be at least B - 28.
        let least = libm::ldexp(
            1.0 + 1e-9,
            i32::from(self.output_bits) - 1 - FAST_ROW_BITS_PLUS_SHIFT as i32,
        );
        let floors: Vec<f64> = s_out.iter().map(|s| s * least).collect();
        let in_dim = usize::from(self.in_dim);
        quantise_rows(w, b, in_dim, rounding, self.weight_bits, bound, &floors)
    }

    /// Appends one member's hidden layer (`w`, `b` as f64, its input scales already folded into
    /// `w`'s columns) requantised to the per-row output scales `s_out`, which a wide layer first
    /// raises to [`MIN_OUTPUT_STEPS_PER_UNIT`] of its rows' steps ([`clamp_steps`]).
    fn push_hidden(
        &mut self,
        w: &[f64],
        b: &[f64],
        zp_in: i32,
        s_out: &mut [f64],
        rounding: &Rounding,
        what: &'static str,
    ) -> Result<(), BuildError> {
        let in_dim = usize::from(self.in_dim);
        let (wq, scales) = self.quantise(w, b, rounding, zp_in, s_out);
        if self.output_bits > 8 {
            clamp_steps(s_out, &scales);
        }
        let bias = quantise_bias(b, &wq, in_dim, &scales, zp_in, what)?;
        for (s_w, s_out) in scales.iter().zip(s_out) {
            let (m, shift) = quantize_multiplier(*s_w / *s_out, what)?;
            self.multiplier.extend(m.to_le_bytes());
            self.shift.push(shift as u8);
        }
        self.weights
            .extend(weight_bytes_of(&wq, in_dim, self.weight_bits));
        self.bias.extend(i32_bytes(bias));
        Ok(())
    }

    /// Appends one member's first ensemble layer (`w`, `b` as for [`Self::push_hidden`], state
    /// columns `..d`, action columns `d..`), giving each row the largest action shift `s` (at
    /// most [`MAX_ACTION_SHIFT`]) at which its action weights, in units `2^-s` of its state
    /// weights, still fit the layer's width (int8, or halfwords in format 6, where the rows are
    /// also padded with zero columns to the layer's `in_dim`, a multiple of four) and its
    /// worst-case accumulator stays under the reader's bound (`input_bits`-wide actions); the
    /// state columns' levels stay int8. With `k > 0` the state columns are rounded onto the finer
    /// grid `2^-k` of the row's unit (GPTQ over the whole row, each column within its own
    /// bound) and stored as int8 weights plus the int8 state residual. Returns the rows' shifts,
    /// their residual bytes (`d` per row; none with `k = 0`), and whether every row's worst
    /// case stays under the reader's bound ([`MAX_WIDE_DOT`]; the shifts are chosen under it,
    /// so only a row at shift 0 can miss it, and the caller then narrows the inputs).
    #[allow(clippy::too_many_arguments)]
    fn push_first(
        &mut self,
        w: &[f64],
        b: &[f64],
        (d, k): (usize, u8),
        input_bits: u8,
        s_out: &[f64],
        rounding: &Rounding,
        what: &'static str,
    ) -> Result<(Vec<u8>, Vec<u8>, bool), BuildError> {
        let in_dim = usize::from(self.in_dim);
        // The row's real columns; a halfword layer's rows are padded to whole groups of four.
        let inputs = w.len() / s_out.len().max(1);
        let top = max_level(self.weight_bits);
        let (mut shifts, mut residuals, mut bounded) = (Vec::new(), Vec::new(), true);
        for ((row, &bias), &s_out) in w.chunks_exact(inputs.max(1)).zip(b).zip(s_out) {
            let row: Vec<f64> = row
                .iter()
                .copied()
                .chain(core::iter::repeat_n(0.0, in_dim - inputs))
                .collect();
            let row = &row[..];
            let max = row.iter().fold(0.0f64, |m, w| m.max(w.abs()));
            let s_w = if max > 0.0 { max / 127.0 } else { 1.0 };
            let max_action = row[d..].iter().fold(0.0f64, |m, w| m.max(w.abs()));
            // Levels of the state columns on the fine grid, then split into the int8 weight
            // `(L + 2^(k-1)) >> k` (within +-127) and the residual `L - (weight << k)`.
            let quantise = |shift: u8| -> (Vec<i32>, Vec<i32>, i64) {
                let fine = f64::from(1u32 << k);
                let units: Vec<f64> = (0..row.len())
                    .map(|c| {
                        if c < d {
                            s_w / fine
                        } else {
                            s_w / f64::from(1u32 << shift)
                        }
                    })
                    .collect();
                // Action columns as wide as the row's weights; padding columns (a halfword
                // row's, past `D + A`) stay zero.
                let bounds: Vec<i32> = (0..row.len())
                    .map(|c| match c {
                        c if c < d => 127 << k,
                        c if c < inputs => top,
                        _ => 0,
                    })
                    .collect();
                let mut q = rounding.round_within(row, &units, &bounds);
                let half = (1i32 << k) >> 1;
                let residual: Vec<i32> = if k == 0 {
                    Vec::new()
                } else {
                    q[..d]
                        .iter_mut()
                        .map(|l| {
                            let high = (*l + half) >> k;
                            let low = *l - (high << k);
                            *l = high;
                            low
                        })
                        .collect()
                };
                let abs =
                    |w: &[i32]| -> i64 { w.iter().map(|&w| i64::from(w.unsigned_abs())).sum() };
                let bias_q = (bias / s_w).round().abs() as i64;
                let max_x = 1i64 << (input_bits - 1);
                let parts = (bias_q, abs(&q[..d]), abs(&residual));
                let worst = first_row_pre_bound(parts, max_x, shift, k) + abs(&q[d..]) * max_x;
                (q, residual, worst)
            };
            let mut shift = 0u8;
            if max_action > 0.0 {
                // The row's right shift must stay in the fast requantisation's range too.
                let fast = crate::quant::fast_shift_range(self.output_bits);
                let in_fast_range = |shift: u8| {
                    let real = s_w / f64::from(1u32 << shift) / s_out;
                    quantize_multiplier(real, what)
                        .is_ok_and(|(_, e)| e < 0 && fast.contains(&(-i32::from(e) as u32)))
                };
                // The largest action level is `127 max_action 2^s / max`: at most `top`.
                while shift < MAX_ACTION_SHIFT
                    && 127.0 * max_action * f64::from(1u32 << (shift + 1)) <= f64::from(top) * max
                    && quantise(shift + 1).2 < MAX_WIDE_DOT
                    && in_fast_range(shift + 1)
                {
                    shift += 1;
                }
            }
            let (q, residual, worst) = quantise(shift);
            bounded &= worst < MAX_WIDE_DOT;
            let bias_q = (bias / s_w).round();
            if bias_q.abs() >= f64::from(i32::MAX) {
                return Err(BuildError::Overflow { what });
            }
            let (m, sh) = quantize_multiplier(s_w / f64::from(1u32 << shift) / s_out, what)?;
            self.multiplier.extend(m.to_le_bytes());
            self.shift.push(sh as u8);
            self.weights
                .extend(weight_bytes_of(&q, in_dim, self.weight_bits));
            self.bias.extend((bias_q as i32).to_le_bytes());
            shifts.push(shift);
            residuals.extend(residual.iter().map(|&r| (r as i8) as u8));
        }
        Ok((shifts, residuals, bounded))
    }

    /// Appends one member's output layer (input scales folded into `w`), dequantised by `s_w`
    /// per row.
    fn push_head(
        &mut self,
        w: &[f64],
        b: &[f64],
        zp_in: i32,
        rounding: &Rounding,
        what: &'static str,
    ) -> Result<(), BuildError> {
        let in_dim = usize::from(self.in_dim);
        let (wq, scales) = self.quantise(w, b, rounding, zp_in, &[]);
        let bias = quantise_bias(b, &wq, in_dim, &scales, zp_in, what)?;
        self.scale
            .extend(f32_bytes(scales.iter().map(|&s_w| s_w as f32)));
        self.weights
            .extend(weight_bytes_of(&wq, in_dim, self.weight_bits));
        self.bias.extend(i32_bytes(bias));
        Ok(())
    }

    fn hidden(&self) -> QLayer<'_> {
        QLayer {
            in_dim: self.in_dim,
            out_dim: self.out_dim,
            weights: &self.weights,
            bias: I32s(&self.bias),
            multiplier: I32s(&self.multiplier),
            shift: &self.shift,
            output_bits: self.output_bits,
            weight_bits: self.weight_bits,
        }
    }

    fn head(&self) -> QHead<'_> {
        QHead {
            in_dim: self.in_dim,
            out_dim: self.out_dim,
            weights: &self.weights,
            bias: I32s(&self.bias),
            scale: F32s(&self.scale),
            weight_bits: self.weight_bits,
        }
    }
}

/// `layer`'s weights and bias in f64, each weight column `j` multiplied by `input_scales[j]`
/// (the real value of one step of input `j`), so the layer takes unit-scale int8 inputs.
fn folded(layer: &FloatLayer, input_scales: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let weights = layer
        .weights
        .chunks_exact(layer.in_dim)
        .flat_map(|row| row.iter().zip(input_scales).map(|(&w, s)| f64::from(w) * s))
        .collect();
    (weights, layer.bias.iter().map(|&b| f64::from(b)).collect())
}

/// Per-channel scales of `bits`-bit post-ReLU activations whose calibrated maxima are `max`.
fn relu_scales(max: &[f32], bits: u8) -> Vec<f64> {
    max.iter().map(|&m| relu_scale(m, bits)).collect()
}

/// One scale for every channel: that of the layer's largest calibrated activation.
fn layer_scales(max: &[f32], bits: u8) -> Vec<f64> {
    let layer = max.iter().copied().fold(0.0f32, f32::max);
    vec![relu_scale(layer, bits); max.len()]
}

/// The real value of `bits`-bit activation `q` of a channel with scale `s`.
fn dequantised(s: f64, q: i32, bits: u8) -> f32 {
    (s * f64::from(q - relu_zero_point(bits))) as f32
}

/// Raises each output step of a wide layer (`scales`, one per row) to at least
/// [`MIN_OUTPUT_STEPS_PER_UNIT`] times its row's accumulator unit, the row's weight step
/// `steps[r]` (the inputs' scales are folded into the weights): a wide channel with a small range
/// would otherwise need a multiplier of 1/2 or more, which the fast requantisation does not take
/// (and a left shift only saturates). 8-bit layers keep format version 1's scales.
fn clamp_steps(scales: &mut [f64], steps: &[f64]) {
    for (s_out, unit) in scales.iter_mut().zip(steps) {
        *s_out = s_out.max(unit * MIN_OUTPUT_STEPS_PER_UNIT);
    }
}

/// The weight steps of `w`'s rows (`in_dim` columns) at `weight_bits`, `max |row| / (2^(W-1) -
/// 1)` (1 for a row of zeros): [`quantise_rows`]'s without a bound.
fn unbounded_steps(w: &[f64], in_dim: usize, weight_bits: u8) -> Vec<f64> {
    w.chunks_exact(in_dim.max(1))
        .map(|row| unbounded_step(row, weight_bits))
        .collect()
}

/// One row's step at `weight_bits`, `max |row| / (2^(W-1) - 1)`, or 1 for a row of zeros.
fn unbounded_step(row: &[f64], weight_bits: u8) -> f64 {
    let max = row.iter().fold(0.0f64, |m, w| m.max(w.abs()));
    if max > 0.0 {
        max / f64::from(max_level(weight_bits))
    } else {
        1.0
    }
}

/// How a layer whose calibration inputs are `xs` (integers of zero point `zp`, `n` each) rounds
/// its weights: GPTQ against those inputs when `gptq` (the exporter's default), else to
/// nearest (format version 1's quantiser, which [`super::build_with_activation_bits`] keeps).
fn rounding(gptq: bool, n: usize, xs: &[Vec<i32>], zp: i32) -> Rounding {
    if !gptq {
        return Rounding::nearest(n);
    }
    let levels: Vec<Vec<f64>> = xs
        .iter()
        .map(|x| x.iter().map(|&v| f64::from(v - zp)).collect())
        .collect();
    Rounding::gptq(n, levels.iter().map(Vec::as_slice))
}

/// Elementwise maximum of `acc` and `x`.
fn track_max(acc: &mut [f32], x: &[f32]) {
    acc.iter_mut().zip(x).for_each(|(m, v)| *m = m.max(*v));
}

/// Scale of a `bits`-bit post-ReLU activation channel whose calibrated maximum is `max`:
/// `[0, max]` onto the `2^bits` levels.
fn relu_scale(max: f32, bits: u8) -> f64 {
    let steps = f64::from((1u32 << bits) - 1);
    if max > 0.0 {
        f64::from(max) / steps
    } else {
        1.0 / steps
    }
}

fn check_vec(what: &'static str, xs: &[f32], len: usize) -> Result<(), BuildError> {
    if xs.len() != len {
        return Err(BuildError::Shape { what });
    }
    if !xs.iter().all(|x| x.is_finite()) {
        return Err(BuildError::NonFinite { what });
    }
    Ok(())
}

fn check_positive(what: &'static str, xs: &[f32]) -> Result<(), BuildError> {
    if xs.iter().all(|&x| x > 0.0) {
        Ok(())
    } else {
        Err(BuildError::NotPositive { what })
    }
}

fn check_actor(actor: &FloatActor, d: usize, a: usize) -> Result<(), BuildError> {
    let trunk = &actor.trunk.layers;
    if trunk.is_empty() {
        return Err(BuildError::Shape {
            what: "actor trunk (needs at least one hidden layer)",
        });
    }
    if trunk.len() > MAX_HIDDEN_LAYERS {
        return Err(BuildError::TooLarge {
            what: "actor trunk depth",
        });
    }
    let mut width = d;
    for layer in trunk {
        layer.check("actor trunk layer")?;
        if layer.in_dim != width || layer.out_dim > usize::from(u16::MAX) {
            return Err(BuildError::Shape {
                what: "actor trunk layer",
            });
        }
        width = layer.out_dim;
    }
    for (head, what) in [
        (&actor.mean, "actor mean head"),
        (&actor.log_std, "actor log_std head"),
    ] {
        head.check(what)?;
        if head.in_dim != width || head.out_dim != a {
            return Err(BuildError::Shape { what });
        }
    }
    Ok(())
}

fn check_ensemble(ensemble: &FloatEnsemble, d: usize, a: usize) -> Result<(), BuildError> {
    let Some(first) = ensemble.members.first() else {
        return Err(BuildError::Shape {
            what: "ensemble (no members)",
        });
    };
    if ensemble.members.len() > usize::from(u8::MAX) {
        return Err(BuildError::TooLarge {
            what: "ensemble members",
        });
    }
    if first.layers.len() < 2 {
        return Err(BuildError::Shape {
            what: "ensemble member (needs a hidden and an output layer)",
        });
    }
    if first.layers.len() - 1 > MAX_HIDDEN_LAYERS {
        return Err(BuildError::TooLarge {
            what: "ensemble member depth",
        });
    }
    for member in &ensemble.members {
        if member.layers.len() != first.layers.len() {
            return Err(BuildError::Shape {
                what: "ensemble members of different depths",
            });
        }
        let mut width = d + a;
        for (layer, reference) in member.layers.iter().zip(&first.layers) {
            layer.check("ensemble layer")?;
            if layer.in_dim != width
                || layer.out_dim != reference.out_dim
                || layer.out_dim > usize::from(u16::MAX)
            {
                return Err(BuildError::Shape {
                    what: "ensemble layer",
                });
            }
            width = layer.out_dim;
        }
        if width != d {
            return Err(BuildError::Shape {
                what: "ensemble output (must be the D state deltas)",
            });
        }
    }
    Ok(())
}

/// Evenly spaced calibration rows, at most `max`.
fn calibration_rows(calibration: &[f32], d: usize, max: usize) -> Vec<&[f32]> {
    let rows: Vec<&[f32]> = calibration.chunks_exact(d).collect();
    let step = rows.len().div_ceil(max).max(1);
    rows.into_iter().step_by(step).collect()
}

/// `forced_bits` forces every hidden layer's width, the ensemble's action inputs' too (`None`:
/// [`wide_bits`], 12-bit actions).
/// `measure`: measure each layer's error on the calibration set (the bytes are the same without).
pub(super) fn build(
    spec: &ModelSpec<'_>,
    forced_bits: Option<u8>,
    measure: bool,
) -> Result<Built, BuildError> {
    let (d, a) = (spec.obs_dim, spec.action_dim);
    if d == 0 || a == 0 || d > usize::from(u16::MAX) || a > usize::from(u16::MAX) {
        return Err(BuildError::Shape {
            what: "obs_dim/action_dim",
        });
    }
    spec.selection.validate().map_err(BuildError::Selection)?;
    check_vec("obs_mean", spec.obs_mean, d)?;
    check_vec("obs_std", spec.obs_std, d)?;
    check_vec("delta_mean", spec.delta_mean, d)?;
    check_vec("delta_std", spec.delta_std, d)?;
    check_vec("action_scale", spec.action_scale, a)?;
    check_vec("action_bias", spec.action_bias, a)?;
    check_positive("obs_std", spec.obs_std)?;
    check_positive("delta_std", spec.delta_std)?;
    if spec.calibration.is_empty() || !spec.calibration.len().is_multiple_of(d) {
        return Err(BuildError::Shape {
            what: "calibration (needs K >= 1 rows of obs_dim values)",
        });
    }
    if !spec.calibration.iter().all(|x| x.is_finite()) {
        return Err(BuildError::NonFinite {
            what: "calibration",
        });
    }
    check_actor(spec.actor, d, a)?;
    if let Some(e) = spec.ensemble {
        check_ensemble(e, d, a)?;
    }
    // GPTQ, the input ranges (with their headroom) and the per-layer report take an evenly
    // spaced subsample (GPTQ's cost grows with the rows); the activation ranges, which have no
    // headroom, take every row (up to [`MAX_RANGE_ROWS`]; a float pass), so that a rare state of
    // the set is represented rather than clipped.
    let rows = calibration_rows(spec.calibration, d, MAX_CALIBRATION);
    let every = calibration_rows(spec.calibration, d, MAX_RANGE_ROWS);

    let actor = ActorBytes::quantise(spec.actor, &rows, &every, d, forced_bits)?;
    let ensemble_inputs = spec.ensemble.map(|_| ensemble_calibration(spec, &rows));
    let ensemble = match (spec.ensemble, &ensemble_inputs) {
        (Some(e), Some(inputs)) => {
            // The same rows give the same inputs (the draws' generator restarts).
            let more = (every.len() > rows.len()).then(|| ensemble_calibration(spec, &every));
            let every_inputs = more.as_deref().unwrap_or(inputs);
            Some(EnsembleBytes::quantise(
                e,
                spec,
                inputs,
                every_inputs,
                forced_bits,
            )?)
        }
        _ => None,
    };

    let payload = Payload {
        task: spec.task,
        obs_dim: d as u16,
        action_dim: a as u16,
        selection: spec.selection,
        obs_mean: F32s(&f32_bytes(spec.obs_mean.iter().copied())),
        obs_std: F32s(&f32_bytes(spec.obs_std.iter().copied())),
        delta_mean: F32s(&f32_bytes(spec.delta_mean.iter().copied())),
        delta_std: F32s(&f32_bytes(spec.delta_std.iter().copied())),
        action_scale: F32s(&f32_bytes(spec.action_scale.iter().copied())),
        action_bias: F32s(&f32_bytes(spec.action_bias.iter().copied())),
        actor: actor.view()?,
        ensemble: ensemble.as_ref().map(EnsembleBytes::view).transpose()?,
    };
    let bytes = frame(&payload);
    let model = Model::from_bytes(&bytes).map_err(BuildError::ReadBack)?;
    let mut report = QuantReport {
        samples: rows.len(),
        layers: Vec::new(),
        action_max_abs_error: 0.0,
        action_rms_error: 0.0,
    };
    if measure {
        actor.report(&model, spec, &rows, &mut report);
        if let (Some(e), Some(inputs)) = (&ensemble, &ensemble_inputs) {
            e.report(&model, spec, inputs, &mut report);
        }
    }
    drop(model);
    Ok(Built { bytes, report })
}

/// The weights file: the postcard payload in the file's frame.
fn frame(payload: &Payload<'_>) -> Vec<u8> {
    // Serialising into a Vec cannot fail: every field is a plain value or a byte slice.
    super::frame(
        MAGIC,
        FORMAT_VERSION,
        &postcard::to_allocvec(payload).unwrap_or_default(),
    )
}

struct ActorBytes {
    offset: Vec<u8>,
    gain: Vec<u8>,
    input_bits: u8,
    trunk: Vec<LayerBytes>,
    /// Per-channel output scales of every trunk layer.
    trunk_scales: Vec<Vec<f64>>,
    mean: LayerBytes,
    log_std: LayerBytes,
}

impl ActorBytes {
    /// `rows`: GPTQ's calibration subsample, which also sets the input ranges; `every`: the
    /// whole calibration set, which sets the activation scales.
    fn quantise(
        actor: &FloatActor,
        rows: &[&[f32]],
        every: &[&[f32]],
        d: usize,
        forced_bits: Option<u8>,
    ) -> Result<Self, BuildError> {
        // Per-dimension affine onto [-1, 1] over the widened calibration range.
        let mut lo = vec![f32::INFINITY; d];
        let mut hi = vec![f32::NEG_INFINITY; d];
        for row in rows {
            for k in 0..d {
                lo[k] = lo[k].min(row[k]);
                hi[k] = hi[k].max(row[k]);
            }
        }
        let centre: Vec<f64> = lo
            .iter()
            .zip(&hi)
            .map(|(l, h)| (f64::from(*l) + f64::from(*h)) / 2.0)
            .collect();
        let half: Vec<f64> = lo
            .iter()
            .zip(&hi)
            .map(|(l, h)| {
                ((f64::from(*h) - f64::from(*l)) / 2.0 * f64::from(INPUT_HEADROOM))
                    .max(f64::from(MIN_HALF_RANGE))
            })
            .collect();
        // The observation as wide as the hidden layers (its columns share one row scale, so a
        // finer input step costs the weights nothing).
        let input_bits = forced_bits.unwrap_or(WIDE_ACTIVATION_BITS);
        let steps = f64::from((1u32 << (input_bits - 1)) - 1);
        let input_scales: Vec<f64> = half.iter().map(|h| h / steps).collect();

        // Calibrated maximum of every trunk activation channel, over every calibration row: an
        // activation has no headroom, and on trained runs the subsample's maxima clipped rare
        // states (one HalfCheetah held-out state's second-layer peak at 1.48 times the
        // subsample's: 22 % of the action range wrong). The inputs' headroom covers their tails,
        // and their ranges over every row measured worse (coarser steps, no clipping saved).
        let mut max_act: Vec<Vec<f32>> = actor
            .trunk
            .layers
            .iter()
            .map(|l| vec![0.0; l.out_dim])
            .collect();
        for row in every {
            let mut x = row.to_vec();
            for (layer, m) in actor.trunk.layers.iter().zip(&mut max_act) {
                x = layer.forward(&x);
                relu(&mut x);
                track_max(m, &x);
            }
        }
        // Each layer as wide as the layer it feeds allows (12 bits at the default sizes).
        let bits: Vec<u8> = actor
            .trunk
            .layers
            .iter()
            .map(|l| forced_bits.unwrap_or_else(|| wide_bits(l.out_dim, WIDE_ACTIVATION_BITS)))
            .collect();
        // One scale per layer for the actor: per-channel scales measured no better on trained
        // actors' deterministic action and clip more often on states past the calibration set.
        let mut trunk_scales: Vec<Vec<f64>> = max_act
            .iter()
            .zip(&bits)
            .map(|(m, &bits)| layer_scales(m, bits))
            .collect();

        // Every layer's calibration inputs as the quantised actor computes them, for GPTQ.
        let gptq = forced_bits.is_none();
        let bound = f64::from((1u32 << (input_bits - 1)) - 1);
        let mut xs: Vec<Vec<i32>> = if gptq {
            rows.iter()
                .map(|row| {
                    row.iter()
                        .zip(centre.iter().zip(&input_scales))
                        .map(|(&x, (c, s))| {
                            ((f64::from(x) - c) / s).round().clamp(-bound, bound) as i32
                        })
                        .collect()
                })
                .collect()
        } else {
            Vec::new()
        };
        // Weight widths: every layer but the log_std head 16 bits wide, each row's step bounded
        // by the row ([`quantise_rows`]) and by what the biases allow ([`bias_weight_bits`]; the
        // first layer's carries the observation's centre), and int8 everywhere under forced
        // widths (format version 1's quantiser). On trained actors the hidden layer's int8
        // rounding was most of the action error once the first layer was wide (core-nostd/README.md,
        // "Rows bounded one by one"); the log_std head's error only moves the spread of the
        // candidates.
        let widths = |wide: bool, (w, b): (&[f64], &[f64]), in_dim: usize| {
            if wide && forced_bits.is_none() {
                bias_weight_bits(w, b, in_dim, MAX_WEIGHT_BITS)
            } else {
                MIN_WEIGHT_BITS
            }
        };
        let mut trunk = Vec::new();
        let (mut s_in, mut zp_in) = (&input_scales, 0);
        let mut in_bits = input_bits;
        for (i, layer) in actor.trunk.layers.iter().enumerate() {
            let (w, mut b) = folded(layer, s_in);
            if i == 0 {
                // x = centre + half * q / 127, so W x + b = W' q + (b + W centre).
                for (row, bias) in layer.weights.chunks_exact(d).zip(&mut b) {
                    *bias += row
                        .iter()
                        .zip(&centre)
                        .map(|(&w, c)| f64::from(w) * c)
                        .sum::<f64>();
                }
            }
            let weight_bits = widths(true, (&w, &b), layer.in_dim);
            let mut bytes = LayerBytes::new(layer.in_dim, layer.out_dim, bits[i])
                .with_weight_bits(weight_bits)
                .on_inputs(in_bits);
            in_bits = bits[i];
            let rounding = rounding(gptq, layer.in_dim, &xs, zp_in);
            let s_out = &mut trunk_scales[i];
            bytes.push_hidden(&w, &b, zp_in, s_out, &rounding, "actor trunk")?;
            if gptq {
                let q = bytes.hidden();
                xs = xs.iter().map(|x| q.reference(0, x)).collect();
            }
            trunk.push(bytes);
            (s_in, zp_in) = (s_out, relu_zero_point(bits[i]));
        }
        let head_rounding = rounding(gptq, actor.mean.in_dim, &xs, zp_in);
        let head = |layer: &FloatLayer, what, wide: bool| {
            let (w, b) = folded(layer, s_in);
            let weight_bits = widths(wide, (&w, &b), layer.in_dim);
            let mut bytes = LayerBytes::new(layer.in_dim, layer.out_dim, 0)
                .with_weight_bits(weight_bits)
                .on_inputs(in_bits);
            bytes
                .push_head(&w, &b, zp_in, &head_rounding, what)
                .map(|()| bytes)
        };
        let mean = head(&actor.mean, "actor mean head", true)?;
        let log_std = head(&actor.log_std, "actor log_std head", false)?;
        Ok(Self {
            offset: f32_bytes(centre.iter().map(|&c| c as f32)),
            gain: f32_bytes(input_scales.iter().map(|&s| (1.0 / s) as f32)),
            input_bits,
            trunk,
            trunk_scales,
            mean,
            log_std,
        })
    }

    fn view(&self) -> Result<QActor<'_>, BuildError> {
        let trunk = self
            .trunk
            .iter()
            .map(LayerBytes::hidden)
            .collect::<heapless::Vec<_, MAX_HIDDEN_LAYERS>>();
        Ok(QActor {
            input: InputQuant {
                offset: F32s(&self.offset),
                gain: F32s(&self.gain),
            },
            input_bits: self.input_bits,
            trunk,
            mean: self.mean.head(),
            log_std: self.log_std.head(),
        })
    }

    fn report(
        &self,
        model: &Model<'_>,
        spec: &ModelSpec<'_>,
        rows: &[&[f32]],
        report: &mut QuantReport,
    ) {
        let q = &model.p.actor;
        let (d, a) = (spec.obs_dim, spec.action_dim);
        let mut trunk_err: Vec<ErrorAccumulator> = self
            .trunk
            .iter()
            .map(|_| ErrorAccumulator::default())
            .collect();
        let mut mean_err = ErrorAccumulator::default();
        let mut log_std_err = ErrorAccumulator::default();
        let mut action_err = ErrorAccumulator::default();
        for row in rows {
            let mut xq16 = vec![0i16; d];
            quantise_wide(&q.input, 0, q.input_bits, row, &mut xq16);
            let mut xq: Vec<i32> = xq16.into_iter().map(i32::from).collect();
            let mut x = row.to_vec();
            for ((layer, qlayer), (err, s_out)) in spec
                .actor
                .trunk
                .layers
                .iter()
                .zip(&q.trunk)
                .zip(trunk_err.iter_mut().zip(&self.trunk_scales))
            {
                x = layer.forward(&x);
                relu(&mut x);
                let yq = qlayer.reference(0, &xq);
                for ((f, &qv), &s) in x.iter().zip(&yq).zip(s_out) {
                    err.add(dequantised(s, qv, qlayer.output_bits()), *f);
                }
                xq = yq;
            }
            let (mu_f, log_std_f) = (spec.actor.mean.forward(&x), spec.actor.log_std.forward(&x));
            let (mu_q, log_std_q) = (q.mean.reference(0, &xq), q.log_std.reference(0, &xq));
            for k in 0..a {
                mean_err.add(mu_q[k], mu_f[k]);
                log_std_err.add(
                    log_std_q[k].clamp(LOG_STD_MIN, LOG_STD_MAX),
                    log_std_f[k].clamp(LOG_STD_MIN, LOG_STD_MAX),
                );
                let env = |mu: f32| libm::tanhf(mu) * spec.action_scale[k] + spec.action_bias[k];
                action_err.add(env(mu_q[k]), env(mu_f[k]));
            }
        }
        for (i, e) in trunk_err.iter().enumerate() {
            report.layers.push(e.finish(format!("actor.trunk.{i}")));
        }
        report
            .layers
            .push(mean_err.finish("actor.mean".to_string()));
        report
            .layers
            .push(log_std_err.finish("actor.log_std".to_string()));
        report.action_max_abs_error = action_err.max_abs;
        report.action_rms_error = action_err.rms();
    }
}

/// Calibration inputs of the ensemble: raw `(s, a)` rows, `a` drawn from the float policy at
/// each calibration state (its mean and [`CALIBRATION_ACTIONS`] samples, fixed seed).
fn ensemble_calibration(spec: &ModelSpec<'_>, rows: &[&[f32]]) -> Vec<Vec<f32>> {
    let mut rng = Rng::new(0);
    let mut inputs = Vec::new();
    for row in rows {
        let (mu, log_std) = spec.actor.forward(row);
        for sample in 0..=CALIBRATION_ACTIONS {
            let mut input = row.to_vec();
            input.extend(mu.iter().zip(&log_std).map(|(m, l)| {
                let eps = if sample == 0 { 0.0 } else { rng.normal() };
                libm::tanhf(m + libm::expf(*l) * eps)
            }));
            inputs.push(input);
        }
    }
    inputs
}

/// The float network's input for a raw `(s, a)` row: `((s - mean) / std, a)`.
fn normalised(spec: &ModelSpec<'_>, raw: &[f32]) -> Vec<f32> {
    let d = spec.obs_dim;
    let mut x = raw.to_vec();
    for k in 0..d {
        x[k] = (raw[k] - spec.obs_mean[k]) / spec.obs_std[k];
    }
    x
}

/// The ensemble's calibrated ranges, measured once per export (every quantisation attempt of
/// [`EnsembleBytes::quantise`] shares them).
struct EnsembleRanges {
    /// Largest |z-scored state| per state dimension, over GPTQ's subsample (widened by
    /// [`INPUT_HEADROOM`] where it is used). As with the actor's inputs, taking it over every
    /// row measured worse, most on InvertedPendulum, whose early falls stretch the ranges.
    max_z: Vec<f32>,
    /// `[layer][member][channel]` largest post-ReLU activation of every hidden layer, over every
    /// calibration row's inputs (an activation has no headroom).
    max_act: Vec<Vec<Vec<f32>>>,
}

impl EnsembleRanges {
    /// `subsample`: the inputs of GPTQ's rows; `every`: those of every calibration row.
    fn measure(
        ensemble: &FloatEnsemble,
        spec: &ModelSpec<'_>,
        subsample: &[Vec<f32>],
        every: &[Vec<f32>],
    ) -> Self {
        let d = spec.obs_dim;
        let depth = ensemble.members[0].layers.len() - 1;
        let members = ensemble.members.len();
        let mut max_z = vec![0.0f32; d];
        let mut max_act: Vec<Vec<Vec<f32>>> = ensemble.members[0].layers[..depth]
            .iter()
            .map(|l| vec![vec![0.0; l.out_dim]; members])
            .collect();
        for raw in subsample {
            let x = normalised(spec, raw);
            max_z
                .iter_mut()
                .zip(&x)
                .for_each(|(m, v)| *m = m.max(v.abs()));
        }
        // The float pass over every row is most of an export's time: split over the cores. A
        // maximum does not depend on the order it is taken in, so the result is the same bits
        // on any number of threads.
        let part_max = |part: &[Vec<f32>]| {
            let mut max = max_act.clone();
            for raw in part {
                let x = normalised(spec, raw);
                for (m, member) in ensemble.members.iter().enumerate() {
                    for (l, y) in member.forward_trace(&x).iter().take(depth).enumerate() {
                        track_max(&mut max[l][m], y);
                    }
                }
            }
            max
        };
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
        let chunk = every.len().div_ceil(threads).max(1);
        let parts: Vec<Vec<Vec<Vec<f32>>>> = std::thread::scope(|scope| {
            let workers: Vec<_> = every
                .chunks(chunk)
                .map(|part| scope.spawn(move || part_max(part)))
                .collect();
            workers
                .into_iter()
                .map(|w| w.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
                .collect()
        });
        for part in &parts {
            for (layer, part_layer) in max_act.iter_mut().zip(part) {
                for (member, part_member) in layer.iter_mut().zip(part_layer) {
                    track_max(member, part_member);
                }
            }
        }
        Self { max_z, max_act }
    }
}

struct EnsembleBytes {
    members: u8,
    offset: Vec<u8>,
    gain: Vec<u8>,
    input_bits: u8,
    /// Per first-layer row, members in order.
    action_shift: Vec<u8>,
    /// `k` of the first layer's state residual (0: none), and its bytes, `D` per row.
    state_residual_shift: u8,
    state_residual: Vec<u8>,
    hidden: Vec<LayerBytes>,
    /// `[layer][member]` per-channel output scales of every hidden layer.
    hidden_scales: Vec<Vec<Vec<f64>>>,
    output: LayerBytes,
    /// Whether every first-layer row is under the reader's bound (`push_first`).
    first_rows_bounded: bool,
}

impl EnsembleBytes {
    /// The quantised ensemble: its `(s, a)` inputs [`ENSEMBLE_INPUT_BITS`] wide, or
    /// [`WIDE_ACTIVATION_BITS`] where a first-layer row would not stay under the reader's bound
    /// at that width (8 when every layer is forced to 8 bits, format version 1's quantiser),
    /// with a state residual in its first layer where its inputs are wide and its rows come out
    /// on the fast path (which the reader requires of a residual; at 16-bit activations the
    /// multipliers exceed 1, so none).
    fn quantise(
        ensemble: &FloatEnsemble,
        spec: &ModelSpec<'_>,
        inputs: &[Vec<f32>],
        every_inputs: &[Vec<f32>],
        forced_bits: Option<u8>,
    ) -> Result<Self, BuildError> {
        let ranges = EnsembleRanges::measure(ensemble, spec, inputs, every_inputs);
        let quantise = |input_bits, k| {
            Self::quantise_with(ensemble, spec, inputs, &ranges, forced_bits, input_bits, k)
        };
        let mut with = quantise(
            forced_bits.unwrap_or(ENSEMBLE_INPUT_BITS),
            MAX_RESIDUAL_SHIFT,
        )?;
        if !with.first_rows_bounded && forced_bits.is_none() {
            with = quantise(WIDE_ACTIVATION_BITS, MAX_RESIDUAL_SHIFT)?;
        }
        let fast = with
            .hidden
            .first()
            .is_some_and(|l| l.hidden().all_rows_fast(true));
        if with.state_residual_shift == 0 || fast {
            return Ok(with);
        }
        quantise(with.input_bits, 0)
    }

    fn quantise_with(
        ensemble: &FloatEnsemble,
        spec: &ModelSpec<'_>,
        inputs: &[Vec<f32>],
        ranges: &EnsembleRanges,
        forced_bits: Option<u8>,
        input_bits: u8,
        residual_shift: u8,
    ) -> Result<Self, BuildError> {
        let (d, a) = (spec.obs_dim, spec.action_dim);
        let depth = ensemble.members[0].layers.len() - 1;
        let EnsembleRanges { max_z, max_act } = ranges;
        // Per input dimension: z-scored states over their widened calibration range (at least
        // one standard deviation), actions over exactly [-1, 1].
        let step = 1.0 / f64::from((1u32 << (input_bits - 1)) - 1);
        let input_scales: Vec<f64> = max_z
            .iter()
            .map(|&m| f64::from((m * INPUT_HEADROOM).max(1.0)) * step)
            .chain(core::iter::repeat_n(step, a))
            .collect();
        let first = &ensemble.members[0].layers;
        // Every hidden layer ENSEMBLE_ACTIVATION_BITS wide: the layers it feeds are halfword
        // rows, each step bounded by its row ([`quantise_rows`]), so any width fits them.
        let bits: Vec<u8> = first[..depth]
            .iter()
            .map(|_| forced_bits.unwrap_or(ENSEMBLE_ACTIVATION_BITS))
            .collect();
        let mut hidden_scales: Vec<Vec<Vec<f64>>> = max_act
            .iter()
            .zip(&bits)
            .map(|(per, &bits)| per.iter().map(|m| relu_scales(m, bits)).collect())
            .collect();
        // Weight widths: int8 under forced widths (format version 1's quantiser) and in a first
        // layer on 8-bit inputs; halfwords elsewhere: past the first layer and in the output
        // head each row on its own bound ([`quantise_rows`]), and in the first layer (format 6)
        // for its action columns, whose levels the action shifts then take as far as the
        // row's bound allows ([`LayerBytes::push_first`]).
        let weight_bits: Vec<u8> = (0..=depth)
            .map(|l| match forced_bits {
                Some(_) => MIN_WEIGHT_BITS,
                None if l == 0 && input_bits <= MIN_ACTIVATION_BITS => MIN_WEIGHT_BITS,
                None => MAX_WEIGHT_BITS,
            })
            .collect();
        // A halfword first layer's rows are padded to whole groups of four columns.
        let first_in = first_layer_width(d + a, weight_bits[0]);
        // Each layer's input width past the first (whose rows `push_first` bounds).
        let input_bits_of = |l: usize| if l == 0 { 0 } else { bits[l - 1] };
        let mut hidden: Vec<LayerBytes> = first[..depth]
            .iter()
            .enumerate()
            .map(|(i, l)| {
                let in_dim = if i == 0 { first_in } else { l.in_dim };
                LayerBytes::new(in_dim, l.out_dim, bits[i])
                    .with_weight_bits(weight_bits[i])
                    .on_inputs(input_bits_of(i))
            })
            .collect();
        let mut output = LayerBytes::new(first[depth].in_dim, first[depth].out_dim, 0)
            .with_weight_bits(weight_bits[depth])
            .on_inputs(input_bits_of(depth));
        let mut action_shift = Vec::new();
        let mut state_residual = Vec::new();
        // The state residual on wide inputs: `8 + k`-bit state weights in the first layer.
        let k = if input_bits > 8 { residual_shift } else { 0 };
        // The calibration inputs as the quantised ensemble sees them, for GPTQ.
        let gptq = forced_bits.is_none();
        let bound = f64::from((1u32 << (input_bits - 1)) - 1);
        let xq0: Vec<Vec<i32>> = if gptq {
            inputs
                .iter()
                .map(|raw| {
                    normalised(spec, raw)
                        .iter()
                        .zip(&input_scales)
                        .map(|(&x, s)| (f64::from(x) / s).round().clamp(-bound, bound) as i32)
                        .chain(core::iter::repeat_n(0, first_in - (d + a)))
                        .collect()
                })
                .collect()
        } else {
            Vec::new()
        };
        let mut first_rows_bounded = true;
        for (m, member) in ensemble.members.iter().enumerate() {
            let (mut s_in, mut zp_in) = (&input_scales, 0);
            let mut xs = xq0.clone();
            for (l, layer) in member.layers[..depth].iter().enumerate() {
                let (w, b) = folded(layer, s_in);
                let what = "ensemble hidden layer";
                let in_dim = usize::from(hidden[l].in_dim);
                let rounding = rounding(gptq, in_dim, &xs, zp_in);
                let (shifts, residual) = if l == 0 && input_bits > 8 {
                    // Its rows' unit (the state columns' int8 step) is known before the
                    // rounding.
                    let s_out = &mut hidden_scales[l][m];
                    if bits[l] > 8 {
                        clamp_steps(s_out, &unbounded_steps(&w, layer.in_dim, MIN_WEIGHT_BITS));
                    }
                    let r = &rounding;
                    let (shifts, residual, bounded) =
                        hidden[l].push_first(&w, &b, (d, k), input_bits, s_out, r, what)?;
                    first_rows_bounded &= bounded;
                    (shifts, residual)
                } else {
                    let s_out = &mut hidden_scales[l][m];
                    hidden[l].push_hidden(&w, &b, zp_in, s_out, &rounding, what)?;
                    (vec![0; layer.out_dim], Vec::new())
                };
                let s_out = &hidden_scales[l][m];
                if l == 0 {
                    action_shift.extend(&shifts);
                    state_residual.extend(residual);
                }
                if gptq {
                    let q = hidden[l].hidden();
                    xs = if l == 0 {
                        // Member `m`'s rows are the last ones pushed; `reference_split` reads
                        // the residual by row over all members so far.
                        let r = (&state_residual[..], k);
                        xs.iter()
                            .map(|x| q.reference_split(m, x, d, &shifts, r))
                            .collect()
                    } else {
                        xs.iter().map(|x| q.reference(m, x)).collect()
                    };
                }
                (s_in, zp_in) = (s_out, relu_zero_point(bits[l]));
            }
            let (w, b) = folded(&member.layers[depth], s_in);
            let rounding = rounding(gptq, member.layers[depth].in_dim, &xs, zp_in);
            output.push_head(&w, &b, zp_in, &rounding, "ensemble output layer")?;
        }
        let offset = f32_bytes(
            spec.obs_mean
                .iter()
                .copied()
                .chain(core::iter::repeat_n(0.0, a)),
        );
        // q_k = (x_k - offset_k) * gain_k: the z-score and the step in one affine.
        let gain = f32_bytes(
            spec.obs_std
                .iter()
                .map(|&s| f64::from(s))
                .chain(core::iter::repeat_n(1.0, a))
                .zip(&input_scales)
                .map(|(std, step)| (1.0 / (std * step)) as f32),
        );
        debug_assert_eq!(offset.len(), 4 * (d + a));
        Ok(Self {
            members: ensemble.members.len() as u8,
            offset,
            gain,
            input_bits,
            action_shift,
            state_residual_shift: k,
            state_residual,
            hidden,
            hidden_scales,
            output,
            first_rows_bounded,
        })
    }

    fn view(&self) -> Result<QEnsemble<'_>, BuildError> {
        let hidden = self
            .hidden
            .iter()
            .map(LayerBytes::hidden)
            .collect::<heapless::Vec<_, MAX_HIDDEN_LAYERS>>();
        Ok(QEnsemble {
            members: self.members,
            input: InputQuant {
                offset: F32s(&self.offset),
                gain: F32s(&self.gain),
            },
            input_bits: self.input_bits,
            action_shift: &self.action_shift,
            state_residual_shift: self.state_residual_shift,
            state_residual: &self.state_residual,
            hidden,
            output: self.output.head(),
        })
    }

    fn report(
        &self,
        model: &Model<'_>,
        spec: &ModelSpec<'_>,
        inputs: &[Vec<f32>],
        report: &mut QuantReport,
    ) {
        let Some(q) = &model.p.ensemble else { return };
        let ensemble = spec.ensemble.map_or(&[][..], |e| &e.members[..]);
        let mut hidden_err: Vec<ErrorAccumulator> = self
            .hidden
            .iter()
            .map(|_| ErrorAccumulator::default())
            .collect();
        let mut output_err = ErrorAccumulator::default();
        for raw in inputs {
            let x = normalised(spec, raw);
            let d = spec.obs_dim;
            let mut inputs = vec![0i16; raw.len()];
            quantise_wide(&q.input, 0, q.input_bits, raw, &mut inputs);
            let xq0: Vec<i32> = inputs.into_iter().map(i32::from).collect();
            for (m, member) in ensemble.iter().enumerate() {
                let trace = member.forward_trace(&x);
                let mut xq = xq0.clone();
                for (l, (qlayer, err)) in q.hidden.iter().zip(&mut hidden_err).enumerate() {
                    let yq = if l == 0 {
                        let o = usize::from(qlayer.out_dim);
                        let shifts = &q.action_shift[m * o..(m + 1) * o];
                        let residual = (q.state_residual, q.state_residual_shift);
                        qlayer.reference_split(m, &xq, d, shifts, residual)
                    } else {
                        qlayer.reference(m, &xq)
                    };
                    let (s_out, bits) = (&self.hidden_scales[l][m], qlayer.output_bits());
                    for ((f, &qv), &s) in trace[l].iter().zip(&yq).zip(s_out) {
                        err.add(dequantised(s, qv, bits), *f);
                    }
                    xq = yq;
                }
                let y = q.output.reference(m, &xq);
                if let Some(reference) = trace.last() {
                    for (qv, f) in y.iter().zip(reference) {
                        output_err.add(*qv, *f);
                    }
                }
            }
        }
        for (i, e) in hidden_err.iter().enumerate() {
            report.layers.push(e.finish(format!("ensemble.hidden.{i}")));
        }
        report
            .layers
            .push(output_err.finish("ensemble.output".to_string()));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A row of small weights feeding a channel of wide range (a dead unit's default scale, or a
    /// unit driven by its bias) asks for a tiny requantisation multiplier. On the row's own
    /// bound its step would be fine enough to put the multiplier's right shift past the fast
    /// requantisation's range, and the whole layer would take the slow path on every tick; the
    /// step's floor keeps it fast.
    #[test]
    fn a_row_of_small_weights_feeding_a_wide_channel_stays_on_the_fast_path() {
        let (in_dim, out_dim, bits) = (32, 4, ENSEMBLE_ACTIVATION_BITS);
        let mut rng = Rng::new(5);
        let w: Vec<f64> = (0..in_dim * out_dim)
            .map(|_| 1e-3 * f64::from(rng.normal()))
            .collect();
        let b = vec![0.0; out_dim];
        let mut s_out = vec![1.0; out_dim];
        let mut layer = LayerBytes::new(in_dim, out_dim, bits)
            .with_weight_bits(MAX_WEIGHT_BITS)
            .on_inputs(bits);
        let zp = relu_zero_point(bits);
        let nearest = rounding(false, in_dim, &[], zp);
        layer
            .push_hidden(&w, &b, zp, &mut s_out, &nearest, "test layer")
            .unwrap();
        assert!(
            layer.hidden().all_rows_fast(true),
            "shifts {:?}",
            layer.shift
        );
    }
}
