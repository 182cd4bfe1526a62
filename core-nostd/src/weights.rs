//! The weights file: its format, and the zero-copy, validating reader [`Model::from_bytes`].
//!
//! Owns the byte-level definition of a bex model. The layout is
//!
//! | offset | size | field |
//! |---|---|---|
//! | 0 | 4 | magic `b"BEXQ"` |
//! | 4 | 2 | format version, little-endian ([`FORMAT_VERSION`]) |
//! | 6 | 2 | reserved, zero |
//! | 8 | 4 | payload length in bytes, little-endian |
//! | 12 | 4 | CRC-32 (IEEE) of the payload, little-endian |
//! | 16 | .. | payload: postcard encoding of the model (exactly `payload length` bytes, nothing after) |
//!
//! The payload's numeric arrays are postcard byte strings *borrowed* from the input, read with
//! little-endian accessors: nothing is copied, so a model in flash (`include_bytes!`) stays there
//! and needs no alignment. Per array: weights row-major `[rows][in]` (int8 as bytes, wider ones
//! as halfwords, below); int32 biases
//! and Q31 multipliers as 4-byte LE; shifts as int8; floats as 4-byte LE IEEE-754.
//!
//! Version 2 made the activations wide: each hidden layer has its width `output_bits`
//! (`B`, 8 to 16; zero point `-2^(B-1)`, values held as halfwords), the actor's observation and
//! the ensemble's `(s, a)` input have theirs (`input_bits`), and the ensemble's first layer has a
//! per-row action shift (its action weights' unit is `2^-s` of its state weights'). Version 3
//! gave every layer and head its weight width `weight_bits` (`W`, 8 to 16): int8
//! weights as bytes, wider ones as little-endian `i16` in `[-(2^(W-1) - 1), 2^(W-1) - 1]`, each
//! row's whole groups of four columns in the order 0, 2, 1, 3 (the lanes' order,
//! [`crate::quant::wide_slot`]) and its last `in % 4` columns plainly. Every layer and head may
//! be wide but the ensemble's first layer (its per-candidate action window and action shifts
//! were int8 only), where a width other than 8 is refused before version 6; the exporter chooses which
//! ([`crate::export::build`]). Version 4 gave the ensemble's first layer a *state
//! residual*: a second int8 block over its state columns in units `2^-k` of the row's weights
//! (`k` = [`QEnsemble`]'s `state_residual_shift`, 1 to [`MAX_RESIDUAL_SHIFT`]; 0 and no block
//! for none), so its state part, accumulated once per tick, has `8 + k`-bit weights while the
//! per-candidate action window stays int8. Version 5 added the selection's
//! `sampler` (how each Gibbs draw is made, [`crate::select::Sampler`]). Version 6 (this one)
//! lets the ensemble's first layer be halfword: its rows are then padded with zero columns to a
//! multiple of four ([`PADDED_FIRST_LAYER_VERSION`]), its state columns keep int8 levels and the
//! residual, and its action columns may use the whole width, so the per-candidate action part,
//! whose int8 grid was the largest part of `u`'s error (core README, "Halfword action columns"),
//! gets the precision the row's bound allows. Version 2 to 5 files still read, as version 6
//! files with an int8 first layer, drawing by inverse CDF before version 5, without a residual
//! before version 4 (and, for version 2, with `W = 8` everywhere); version 1 (int8
//! everywhere) is refused with [`FormatError::UnsupportedVersion`]. Wide inputs and wide
//! weights are bounded: a row whose worst-case dot product could reach [`MAX_WIDE_DOT`] is
//! refused with [`FormatError::RowOverflow`], so no accumulator overflows and every such row is
//! inside the fast requantisation's exact domain.
//!
//! The reader is total: every byte string yields a [`Model`] or a [`FormatError`], never a panic,
//! and a `Model` that exists has every array of the length its dims imply, every float finite and
//! every shift in range, so the forward passes can index it without checks failing. This module
//! must never trust a length it has not checked. The payload's postcard bytes are read by
//! `weights/decode.rs`, postcard's decoding written out for this one type. The writer is [`crate::export::build`] (feature `std`).

mod decode;

use crate::crc::crc32;
use crate::quant::{MAX_SHIFT, MIN_SHIFT};
use crate::select::{SelectError, SelectionParams};
use core::fmt;
use serde::{Deserialize, Serialize};

/// The file magic, "BEX Quantized".
pub const MAGIC: [u8; 4] = *b"BEXQ";
/// The format version the writer writes. Version 6 let the ensemble's first layer be halfword
/// ([`PADDED_FIRST_LAYER_VERSION`]); version 5 gave the selection parameters their
/// `sampler` ([`crate::select::Sampler`]); version 4 gave the ensemble's first layer its state
/// residual ([`QEnsemble`]'s `state_residual`); version 3 gave every layer and head its weight
/// width ([`QLayer`]'s and [`QHead`]'s `weight_bits`); version 2 gave every hidden layer its
/// activation width ([`QLayer`]'s `output_bits`).
pub const FORMAT_VERSION: u16 = 6;
/// The first version whose ensemble first layer may have halfword weights: its rows are then
/// stored `(D + A)` rounded up to a multiple of four columns wide, the last ones zero, so the
/// per-candidate action window is whole groups of four columns in the lanes' order
/// ([`crate::quant::wide_slot`]), and its action columns' levels may use the whole width while
/// its state columns keep int8 levels (plus the state residual).
pub const PADDED_FIRST_LAYER_VERSION: u16 = 6;
/// The oldest version this reader still reads: a version 5 file is a version 6 file whose
/// ensemble first layer is int8, a version 4 file one drawing by
/// inverse CDF, a version 3 file one without a state residual too, a version 2 file one whose
/// weights are all int8 too. Version 1 files are
/// rejected with [`FormatError::UnsupportedVersion`] and must be exported again.
pub const OLDEST_READABLE_VERSION: u16 = 2;
/// Narrowest weight width (int8).
pub const MIN_WEIGHT_BITS: u8 = 8;
/// Widest weight width (halfwords).
pub const MAX_WEIGHT_BITS: u8 = 16;
/// Narrowest activation width of a hidden layer (int8, the TFLite scheme).
pub const MIN_ACTIVATION_BITS: u8 = 8;
/// Widest activation width of a hidden layer: the four-candidate lanes hold 16-bit halfwords.
pub const MAX_ACTIVATION_BITS: u8 = 16;
/// Largest per-row action shift of the ensemble's first layer ([`QEnsemble`]'s `action_shift`).
pub const MAX_ACTION_SHIFT: u8 = 15;
/// Largest state residual shift `k` of the ensemble's first layer ([`QEnsemble`]'s
/// `state_residual_shift`): the exporter's residual levels lie in `[-2^(k-1), 2^(k-1))`, which
/// a byte holds up to `k = 8`.
pub const MAX_RESIDUAL_SHIFT: u8 = 8;
/// The width the exporter gives the actor's hidden layers and both networks' inputs.
pub const WIDE_ACTIVATION_BITS: u8 = 12;
/// The width the exporter gives the ensemble's hidden layers, and the one the DSP's fused
/// four-candidate kernels are built for (other widths, such as the 12 of files written before
/// it, take the portable fast path, same bits). One bit past the actor's: `u` is a variance of
/// small differences between members, and its same-candidate rate under the sharp default rule
/// followed the activations' step more than the later layers' weights' (core README, "Format
/// 4"). The reader bounds each row's worst case at these widths, and the exporter each row's step
/// by it; with the rows bounded one by one, 15 bits (13 before) took a trained HalfCheetah run's
/// same-candidate rate from 85 to 90 % (core README, "Rows bounded one by one").
pub const ENSEMBLE_ACTIVATION_BITS: u8 = 15;
/// The exporter's width of the ensemble's `(s, a)` inputs (`QEnsemble`'s `input_bits`): 14 bits,
/// two more than the actor's ([`WIDE_ACTIVATION_BITS`]). The state part is accumulated once per
/// tick and the action window's lanes are halfwords, so the width costs no instruction; the
/// exporter falls back to 12 where a first-layer row would not stay under the reader's bound.
/// Measured with format 5's sampler (core-nostd/README, "Format 5"): on the sharp rule the
/// overlap went from 90.2 to 92.2 % and the same-candidate rate from 89.5 to 91.0 %.
pub const ENSEMBLE_INPUT_BITS: u8 = 14;
/// Bound (exclusive) on a row's worst-case dot product `sum_k |w_k| max|x_k|` over wide
/// (more than 8-bit) inputs: the reader rejects a row that could reach it, so no accumulator can
/// overflow and every such row is inside [`crate::quant::FastRow`]'s exact domain.
pub const MAX_WIDE_DOT: i64 = crate::quant::FAST_ROW_LIMIT;
/// Bytes before the payload.
pub const HEADER_LEN: usize = 16;
/// Most hidden layers in the actor's trunk or in an ensemble member (a format limit; the
/// design's networks have 2, MBPO's option 4).
pub const MAX_HIDDEN_LAYERS: usize = 6;

/// Why a byte string is not a bex model.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum FormatError {
    /// The input is shorter than its header or payload length says.
    Truncated {
        /// Bytes the header implies.
        needed: usize,
        /// Bytes there are.
        got: usize,
    },
    /// The first four bytes are not `b"BEXQ"`: not a bex weights file.
    BadMagic,
    /// A bex file of a format version this build does not read.
    UnsupportedVersion {
        /// The version in the file.
        found: u16,
    },
    /// The payload's CRC-32 differs from the header's: the file is corrupt.
    CrcMismatch {
        /// CRC in the header.
        stored: u32,
        /// CRC of the payload.
        computed: u32,
    },
    /// The payload does not decode (bad varint, bad UTF-8 in the task id, more than
    /// [`MAX_HIDDEN_LAYERS`] hidden layers, ...).
    Malformed,
    /// The payload decodes but a size or value disagrees with the dims (or trailing bytes follow).
    Inconsistent {
        /// Which field.
        what: &'static str,
    },
    /// A row of a layer or head with wide inputs or wide weights could overflow its
    /// accumulator: its worst-case dot product `sum_k |w_k| 2^(bits - 1)` reaches
    /// [`MAX_WIDE_DOT`].
    RowOverflow {
        /// Which network part (`"actor"`, `"ensemble"`, `"ensemble output"`, ...).
        what: &'static str,
        /// Its layer index (hidden layers from 0; a head is the index after the last).
        layer: usize,
        /// The row, members' rows counted in order.
        row: usize,
    },
    /// The selection parameters are unusable.
    Selection(SelectError),
}

impl fmt::Display for FormatError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Truncated { needed, got } => write!(
                f,
                "weights file truncated: {got} bytes, header implies {needed}"
            ),
            Self::BadMagic => f.write_str("not a bex weights file (bad magic)"),
            Self::UnsupportedVersion { found } => {
                write!(
                    f,
                    "weights file format version {found}; this build reads versions \
                     {OLDEST_READABLE_VERSION} to {FORMAT_VERSION}: export the model again with \
                     this build's `bex export`"
                )
            }
            Self::CrcMismatch { stored, computed } => {
                write!(
                    f,
                    "weights file corrupt: CRC {computed:#010x} differs from stored {stored:#010x}"
                )
            }
            Self::Malformed => f.write_str("weights file payload does not decode"),
            Self::Inconsistent { what } => write!(f, "weights file inconsistent: {what}"),
            Self::RowOverflow { what, layer, row } => write!(
                f,
                "weights file unsafe: {what} layer {layer}, row {row} could overflow its \
                 accumulator (worst case >= 2^29)"
            ),
            Self::Selection(e) => write!(f, "weights file selection parameters: {e}"),
        }
    }
}

impl core::error::Error for FormatError {}

/// A borrowed array of little-endian `f32`s.
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
#[serde(transparent)]
pub struct F32s<'a>(#[serde(borrow)] pub(crate) &'a [u8]);

impl<'a> F32s<'a> {
    /// Number of values.
    pub fn len(&self) -> usize {
        self.0.len() / 4
    }
    /// `true` when there are no values.
    pub fn is_empty(&self) -> bool {
        self.0.len() < 4
    }
    /// The values in order.
    pub fn iter(&self) -> impl Iterator<Item = f32> + 'a {
        self.0
            .as_chunks::<4>()
            .0
            .iter()
            .map(|c| f32::from_le_bytes(*c))
    }
    /// Value `i`, or `None` past the end.
    pub fn get(&self, i: usize) -> Option<f32> {
        self.0
            .get(4 * i..4 * i + 4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
    }
    #[inline(never)]
    fn check(&self, what: &'static str, len: usize) -> Result<(), FormatError> {
        if self.0.len() != 4 * len {
            return Err(FormatError::Inconsistent { what });
        }
        if !self.iter().all(f32::is_finite) {
            return Err(FormatError::Inconsistent { what });
        }
        Ok(())
    }
}

/// A borrowed array of little-endian `i32`s.
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
#[serde(transparent)]
pub struct I32s<'a>(#[serde(borrow)] pub(crate) &'a [u8]);

impl<'a> I32s<'a> {
    /// The values in order.
    pub fn iter(&self) -> impl Iterator<Item = i32> + 'a {
        // `as_chunks`' arrays carry their length, so no index is checked (an outlined
        // `chunks_exact` loop kept bounds checks, and with them the panic machinery).
        self.0
            .as_chunks::<4>()
            .0
            .iter()
            .map(|c| i32::from_le_bytes(*c))
    }
}

/// Input quantisation: `q_k = clamp(round((x_k - offset_k) * gain_k), -(2^(B-1) - 1), 2^(B-1) - 1)`
/// for the network's `input_bits` `B`, zero point 0.
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
pub struct InputQuant<'a> {
    /// Per-dimension offset (calibration centre, or the normaliser's mean).
    #[serde(borrow)]
    pub(crate) offset: F32s<'a>,
    /// Per-dimension gain, `1 / (range * input scale)`.
    #[serde(borrow)]
    pub(crate) gain: F32s<'a>,
}

/// A hidden layer with integer weights (ReLU folded into the output clamp), possibly holding several
/// members' weights stacked: `rows = members * out_dim`. Its activations are `output_bits` wide
/// (`B`, 8 to 16) with zero point `-2^(B-1)`: real 0 at the bottom of the signed `B`-bit range, so
/// the ReLU's output `[0, max]` spans all `2^B` levels. `B = 8` is TFLite's int8 scheme.
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
pub struct QLayer<'a> {
    pub(crate) in_dim: u16,
    pub(crate) out_dim: u16,
    /// `[rows][in_dim]`, `weight_bits` wide: int8 bytes, or `i16` LE in the lanes' column order
    /// ([`crate::quant::wide_slot`]).
    #[serde(borrow)]
    pub(crate) weights: &'a [u8],
    /// int32 `[rows]`, in units of `input scale * row scale`, with the input zero point folded in.
    #[serde(borrow)]
    pub(crate) bias: I32s<'a>,
    /// Q31 `[rows]`: `input scale * row scale / output scale = multiplier * 2^(shift - 31)`.
    #[serde(borrow)]
    pub(crate) multiplier: I32s<'a>,
    /// int8 `[rows]`, in `[MIN_SHIFT, MAX_SHIFT]`.
    #[serde(borrow)]
    pub(crate) shift: &'a [u8],
    /// The activation width `B` in bits, [`MIN_ACTIVATION_BITS`] to [`MAX_ACTIVATION_BITS`]; the
    /// zero point is `-2^(B-1)`.
    pub(crate) output_bits: u8,
    /// The weight width `W` in bits, [`MIN_WEIGHT_BITS`] to [`MAX_WEIGHT_BITS`] (8: bytes).
    pub(crate) weight_bits: u8,
}

/// An integer output layer dequantised straight from its int32 accumulators: `y = scale * acc`.
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
pub struct QHead<'a> {
    pub(crate) in_dim: u16,
    pub(crate) out_dim: u16,
    /// `[rows][in_dim]`, `weight_bits` wide, as [`QLayer`]'s.
    #[serde(borrow)]
    pub(crate) weights: &'a [u8],
    /// int32 `[rows]` (zero point folded in).
    #[serde(borrow)]
    pub(crate) bias: I32s<'a>,
    /// f32 `[rows]`: `input scale * row scale`.
    #[serde(borrow)]
    pub(crate) scale: F32s<'a>,
    /// The weight width, as [`QLayer`]'s.
    pub(crate) weight_bits: u8,
}

/// The quantised actor.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct QActor<'a> {
    /// Raw observation to integers (the per-dimension calibration affine, folded out of layer
    /// 0), `input_bits` wide: `[-(2^(B-1) - 1), 2^(B-1) - 1]`.
    #[serde(borrow)]
    pub(crate) input: InputQuant<'a>,
    /// Width of the observation inputs, [`MIN_ACTIVATION_BITS`] to [`MAX_ACTIVATION_BITS`].
    pub(crate) input_bits: u8,
    #[serde(borrow)]
    pub(crate) trunk: heapless::Vec<QLayer<'a>, MAX_HIDDEN_LAYERS>,
    #[serde(borrow)]
    pub(crate) mean: QHead<'a>,
    #[serde(borrow)]
    pub(crate) log_std: QHead<'a>,
}

/// The quantised ensemble; each layer stacks all members' rows.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct QEnsemble<'a> {
    pub(crate) members: u8,
    /// `(s, a)` to integers, `input_bits` wide (`[-(2^(B-1) - 1), 2^(B-1) - 1]`): state dims
    /// z-scored by the model's normaliser, action dims as they are.
    #[serde(borrow)]
    pub(crate) input: InputQuant<'a>,
    /// Width of the inputs (state and action), [`MIN_ACTIVATION_BITS`] to
    /// [`MAX_ACTIVATION_BITS`].
    pub(crate) input_bits: u8,
    /// Per first-layer row (members' rows in order), `0..=`[`MAX_ACTION_SHIFT`]: the row's
    /// action weights are in units `2^-s` of its state weights, so its accumulator is
    /// `(bias + W_state q_state) 2^s + W_action q_action` (and its multiplier carries the
    /// `2^-s`). Fine action steps need it: at the state columns' unit, the int8 weights of
    /// 12-bit action columns would keep only a few levels.
    #[serde(borrow)]
    pub(crate) action_shift: &'a [u8],
    /// `k`, 0 (no residual) to [`MAX_RESIDUAL_SHIFT`]: the unit of [`Self::state_residual`] is
    /// `2^-k` of the first layer's weights'.
    pub(crate) state_residual_shift: u8,
    /// With `k > 0`, per first-layer row (members' rows in order) `D` int8 values `r_j`, so
    /// the row's state weights are `w_j + r_j 2^-k` and its state part, once per tick, is
    /// `P = ((bias + W_state q_state) 2^k + R q_state) 2^(s - k)`, a right shift rounding half
    /// up: the state part then has `8 + k`-bit weights, which the ensemble's fidelity needs
    /// (core README, "Faithfulness on trained runs"), and the per-candidate action window is
    /// unchanged. Empty with `k = 0`.
    #[serde(borrow)]
    pub(crate) state_residual: &'a [u8],
    #[serde(borrow)]
    pub(crate) hidden: heapless::Vec<QLayer<'a>, MAX_HIDDEN_LAYERS>,
    #[serde(borrow)]
    pub(crate) output: QHead<'a>,
}

/// The postcard payload.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub(crate) struct Payload<'a> {
    #[serde(borrow)]
    pub(crate) task: &'a str,
    pub(crate) obs_dim: u16,
    pub(crate) action_dim: u16,
    pub(crate) selection: SelectionParams,
    #[serde(borrow)]
    pub(crate) obs_mean: F32s<'a>,
    #[serde(borrow)]
    pub(crate) obs_std: F32s<'a>,
    #[serde(borrow)]
    pub(crate) delta_mean: F32s<'a>,
    #[serde(borrow)]
    pub(crate) delta_std: F32s<'a>,
    #[serde(borrow)]
    pub(crate) action_scale: F32s<'a>,
    #[serde(borrow)]
    pub(crate) action_bias: F32s<'a>,
    #[serde(borrow)]
    pub(crate) actor: QActor<'a>,
    #[serde(borrow)]
    pub(crate) ensemble: Option<QEnsemble<'a>>,
}

/// A validated, zero-copy view of a weights file.
#[derive(Clone, Debug)]
pub struct Model<'a> {
    pub(crate) p: Payload<'a>,
}

fn inconsistent(what: &'static str) -> FormatError {
    FormatError::Inconsistent { what }
}

fn product(a: usize, b: usize, what: &'static str) -> Result<usize, FormatError> {
    a.checked_mul(b).ok_or(inconsistent(what))
}

/// `sum_k |w_k|` of one stored row (`weight_bits` wide), in any column order.
fn row_abs_sum(row: &[u8], weight_bits: u8) -> i64 {
    if weight_bits > MIN_WEIGHT_BITS {
        row.as_chunks::<2>()
            .0
            .iter()
            .map(|h| i64::from(i16::from_le_bytes(*h).unsigned_abs()))
            .sum()
    } else {
        row.iter()
            .map(|&w| i64::from((w as i8).unsigned_abs()))
            .sum()
    }
}

/// Bytes per stored weight of a `weight_bits`-wide layer.
pub(crate) fn weight_bytes(weight_bits: u8) -> usize {
    if weight_bits > MIN_WEIGHT_BITS { 2 } else { 1 }
}

/// Checks a layer's or head's weight width `bits` (8 only where `wide_allowed` is false) and,
/// for halfword weights, that every value lies in `[-(2^(W-1) - 1), 2^(W-1) - 1]`.
#[inline(never)]
fn check_weight_bits(weights: &[u8], bits: u8, wide_allowed: bool) -> Result<(), FormatError> {
    if !(MIN_WEIGHT_BITS..=MAX_WEIGHT_BITS).contains(&bits) {
        return Err(inconsistent("weight width out of range"));
    }
    if bits > MIN_WEIGHT_BITS && !wide_allowed {
        return Err(inconsistent(
            "wide weights in the ensemble's first layer, which takes int8 only before format 6",
        ));
    }
    if bits > MIN_WEIGHT_BITS {
        let max = (1i32 << (bits - 1)) - 1;
        let inside = weights
            .as_chunks::<2>()
            .0
            .iter()
            .all(|h| i32::from(i16::from_le_bytes(*h)).abs() <= max);
        if !inside {
            return Err(inconsistent("weight outside its width"));
        }
    }
    Ok(())
}

/// Rejects a row of `weights` (`in_dim` columns, `weight_bits` wide) whose worst-case dot
/// product over inputs of `input_bits` bits could reach [`MAX_WIDE_DOT`]. int8 weights on 8-bit
/// inputs need no check: `65 535 * 2^14` cannot overflow an `i32`, and rows past the fast
/// domain take the saturating general path.
fn check_rows(
    weights: &[u8],
    (in_dim, weight_bits): (usize, u8),
    input_bits: u8,
    what: &'static str,
    layer: usize,
) -> Result<(), FormatError> {
    if input_bits <= MIN_ACTIVATION_BITS && weight_bits <= MIN_WEIGHT_BITS {
        return Ok(());
    }
    let max_x = 1i64 << (input_bits - 1);
    let stride = (in_dim * weight_bytes(weight_bits)).max(1);
    for (row, w) in weights.chunks_exact(stride).enumerate() {
        if row_abs_sum(w, weight_bits) * max_x >= MAX_WIDE_DOT {
            return Err(FormatError::RowOverflow { what, layer, row });
        }
    }
    Ok(())
}

impl QEnsemble<'_> {
    /// Whether the first layer's rows have wide inputs or action shifts, so the reader
    /// bounds their accumulators ([`check_first_rows`]) rather than the 8-bit argument.
    pub(crate) fn wide_actions(&self) -> bool {
        self.input_bits > MIN_ACTIVATION_BITS
            || self.action_shift.iter().any(|&s| s > 0)
            || self.state_residual_shift > 0
    }
}

/// `x 2^(s - k)`: the state part's fine sum in its row's action unit, a left shift or a right
/// shift rounding half up (`s <=` [`MAX_ACTION_SHIFT`], `k <=` [`MAX_RESIDUAL_SHIFT`]).
#[inline]
pub(crate) fn to_action_unit(x: i64, s: u8, k: u8) -> i64 {
    let (s, k) = (u32::from(s) & 15, u32::from(k) & 15);
    if s >= k {
        x << (s - k)
    } else {
        (x + (1i64 << (k - s - 1))) >> (k - s)
    }
}

/// The largest `|pre|` a first-layer row can reach: `((|bias| + sum_state |w| X) 2^k + sum |r| X)
/// 2^(s - k)`, plus one for the rounding of a right shift (`X` the inputs' largest magnitude).
pub(crate) fn first_row_pre_bound(abs: (i64, i64, i64), max_x: i64, s: u8, k: u8) -> i64 {
    let (bias, state, residual) = abs;
    let fine = ((bias + state * max_x) << (k & 15)) + residual * max_x;
    to_action_unit(fine, s, k) + i64::from(s < k)
}

/// `(sum_state |w|, sum_rest |w|)` of one stored first-layer row of `in_dim` columns
/// (`weight_bits` wide): its first `d` columns against the others, halfword columns found
/// through [`crate::quant::wide_slot`].
fn first_row_abs_sums(row: &[u8], d: usize, in_dim: usize, weight_bits: u8) -> (i64, i64) {
    if weight_bits <= MIN_WEIGHT_BITS {
        let (state, action) = row.split_at(d.min(row.len()));
        return (
            row_abs_sum(state, weight_bits),
            row_abs_sum(action, weight_bits),
        );
    }
    let halfwords = row.as_chunks::<2>().0;
    let (mut state, mut action) = (0i64, 0i64);
    for k in 0..in_dim {
        let w = halfwords
            .get(crate::quant::wide_slot(k, in_dim))
            .map_or(0, |h| i64::from(i16::from_le_bytes(*h).unsigned_abs()));
        if k < d {
            state += w;
        } else {
            action += w;
        }
    }
    (state, action)
}

/// The stored width of the ensemble's first layer over `inputs = D + A` columns: `inputs`
/// for int8 weights, rounded up to a multiple of four for halfword ones
/// ([`PADDED_FIRST_LAYER_VERSION`]).
pub(crate) fn first_layer_width(inputs: usize, weight_bits: u8) -> usize {
    if weight_bits > MIN_WEIGHT_BITS {
        inputs.next_multiple_of(4)
    } else {
        inputs
    }
}

/// Rejects a halfword first layer (`in_dim` stored columns) with a non-zero weight in a padding
/// column (`inputs..in_dim`): the controller's lanes are zero there, so such a weight would be
/// dead, and a file that has one was not written by the exporter.
fn check_first_padding(first: &QLayer<'_>, inputs: usize) -> Result<(), FormatError> {
    let i = usize::from(first.in_dim);
    if !first.wide_weights() || i == inputs {
        return Ok(());
    }
    let halfwords = first.weights.as_chunks::<2>().0;
    let padded = (inputs..i).any(|k| {
        let slot = crate::quant::wide_slot(k, i);
        halfwords.iter().skip(slot).step_by(i).any(|h| *h != [0, 0])
    });
    if padded {
        return Err(inconsistent(
            "non-zero padding in the ensemble's first layer",
        ));
    }
    Ok(())
}

/// The ensemble's first layer with wide inputs, action shifts or a state residual: rejects a
/// row whose worst case `pre + sum_action |w| 2^(B-1)` ([`first_row_pre_bound`]) reaches
/// [`MAX_WIDE_DOT`], so both `pre` and the action part stay inside
/// [`crate::quant::FastRow`]'s domain and nothing overflows.
fn check_first_rows(e: &QEnsemble<'_>, first: &QLayer<'_>, d: usize) -> Result<(), FormatError> {
    if !e.wide_actions() {
        return Ok(());
    }
    let size = weight_bytes(first.weight_bits);
    let i = usize::from(first.in_dim).max(1);
    // The largest |input| of either part (2^(B-1) bounds the 8-bit state's 127 too).
    let max_action = 1i64 << (e.input_bits - 1);
    let rows = first
        .weights
        .chunks_exact((i * size).max(1))
        .zip(first.bias.iter());
    let k = e.state_residual_shift;
    let mut residuals = e.state_residual.chunks_exact(d.max(1));
    for (row, ((w, bias), &shift)) in rows.zip(e.action_shift).enumerate() {
        let (state, action) = first_row_abs_sums(w, d, i, first.weight_bits);
        let residual = row_abs_sum(residuals.next().unwrap_or(&[]), MIN_WEIGHT_BITS);
        let parts = (i64::from(bias).abs(), state, residual);
        let pre = first_row_pre_bound(parts, max_action, shift, k);
        if pre + action * max_action >= MAX_WIDE_DOT {
            return Err(FormatError::RowOverflow {
                what: "ensemble",
                layer: 0,
                row,
            });
        }
    }
    Ok(())
}

impl QLayer<'_> {
    /// Activation width of this layer's output, in bits.
    pub fn output_bits(&self) -> u8 {
        self.output_bits
    }

    /// Whether the weights are halfwords (wider than 8 bits).
    pub(crate) fn wide_weights(&self) -> bool {
        self.weight_bits > MIN_WEIGHT_BITS
    }

    fn check(&self, members: usize, in_dim: usize, wide: bool) -> Result<usize, FormatError> {
        let (i, o) = (usize::from(self.in_dim), usize::from(self.out_dim));
        if i != in_dim || o == 0 {
            return Err(inconsistent("layer widths do not chain"));
        }
        check_weight_bits(self.weights, self.weight_bits, wide)?;
        let rows = product(members, o, "layer rows")?;
        let values = product(rows, i, "layer weights")?;
        if self.weights.len() != product(values, weight_bytes(self.weight_bits), "layer weights")? {
            return Err(inconsistent("layer weight count"));
        }
        if self.bias.0.len() != 4 * rows
            || self.multiplier.0.len() != 4 * rows
            || self.shift.len() != rows
        {
            return Err(inconsistent("layer requantisation arrays"));
        }
        if !self
            .shift
            .iter()
            .all(|&s| (MIN_SHIFT..=MAX_SHIFT).contains(&i32::from(s as i8)))
        {
            return Err(inconsistent("layer shift out of range"));
        }
        if self.multiplier.iter().any(|m| m < 0) {
            return Err(inconsistent("negative layer multiplier"));
        }
        if !(MIN_ACTIVATION_BITS..=MAX_ACTIVATION_BITS).contains(&self.output_bits) {
            return Err(inconsistent("layer activation width out of range"));
        }
        Ok(o)
    }
}

impl QHead<'_> {
    /// Whether the weights are halfwords (wider than 8 bits).
    pub(crate) fn wide_weights(&self) -> bool {
        self.weight_bits > MIN_WEIGHT_BITS
    }

    fn check(&self, members: usize, in_dim: usize, out_dim: usize) -> Result<(), FormatError> {
        let (i, o) = (usize::from(self.in_dim), usize::from(self.out_dim));
        if i != in_dim || o != out_dim {
            return Err(inconsistent("head widths"));
        }
        check_weight_bits(self.weights, self.weight_bits, true)?;
        let rows = product(members, o, "head rows")?;
        let values = product(rows, i, "head weights")?;
        let bytes = product(values, weight_bytes(self.weight_bits), "head weights")?;
        if self.weights.len() != bytes || self.bias.0.len() != 4 * rows {
            return Err(inconsistent("head weight count"));
        }
        self.scale.check("head scales", rows)
    }
}

/// The payload of a framed file (the header above, with `magic` and `version`): checks the magic,
/// version, reserved bytes, length and CRC. The float policy file ([`crate::export::FloatPolicy`])
/// shares the frame.
pub(crate) fn unframe(
    bytes: &[u8],
    magic: [u8; 4],
    versions: core::ops::RangeInclusive<u16>,
) -> Result<(&[u8], u16), FormatError> {
    let found = bytes.get(..4).ok_or(FormatError::Truncated {
        needed: HEADER_LEN,
        got: bytes.len(),
    })?;
    if found != magic {
        return Err(FormatError::BadMagic);
    }
    let header = bytes.get(..HEADER_LEN).ok_or(FormatError::Truncated {
        needed: HEADER_LEN,
        got: bytes.len(),
    })?;
    let word = |at: usize| {
        u32::from_le_bytes([header[at], header[at + 1], header[at + 2], header[at + 3]])
    };
    let version = u16::from_le_bytes([header[4], header[5]]);
    if !versions.contains(&version) {
        return Err(FormatError::UnsupportedVersion { found: version });
    }
    if header[6] != 0 || header[7] != 0 {
        return Err(inconsistent("reserved header bytes"));
    }
    let payload_len = word(8) as usize;
    let needed = HEADER_LEN.saturating_add(payload_len);
    let payload = bytes
        .get(HEADER_LEN..needed)
        .ok_or(FormatError::Truncated {
            needed,
            got: bytes.len(),
        })?;
    if bytes.len() != needed {
        return Err(inconsistent("bytes after the payload"));
    }
    let (stored, computed) = (word(12), crc32(payload));
    if stored != computed {
        return Err(FormatError::CrcMismatch { stored, computed });
    }
    Ok((payload, version))
}

impl<'a> Model<'a> {
    /// Reads and validates a weights file without copying it.
    pub fn from_bytes(bytes: &'a [u8]) -> Result<Self, FormatError> {
        let (payload, version) = unframe(bytes, MAGIC, OLDEST_READABLE_VERSION..=FORMAT_VERSION)?;
        let (p, rest) = decode::payload(payload, version).ok_or(FormatError::Malformed)?;
        if !rest.is_empty() {
            return Err(inconsistent("bytes after the postcard payload"));
        }
        let model = Self { p };
        model.validate(version)?;
        Ok(model)
    }

    fn validate(&self, version: u16) -> Result<(), FormatError> {
        let p = &self.p;
        let (d, a) = (usize::from(p.obs_dim), usize::from(p.action_dim));
        if d == 0 || a == 0 {
            return Err(inconsistent("zero observation or action dimension"));
        }
        p.selection.validate().map_err(FormatError::Selection)?;
        p.obs_mean.check("obs_mean", d)?;
        p.obs_std.check("obs_std", d)?;
        p.delta_mean.check("delta_mean", d)?;
        p.delta_std.check("delta_std", d)?;
        p.action_scale.check("action_scale", a)?;
        p.action_bias.check("action_bias", a)?;

        let actor = &p.actor;
        actor.input.offset.check("actor input offset", d)?;
        actor.input.gain.check("actor input gain", d)?;
        if actor.trunk.is_empty() {
            return Err(inconsistent("actor without hidden layers"));
        }
        if !(MIN_ACTIVATION_BITS..=MAX_ACTIVATION_BITS).contains(&actor.input_bits) {
            return Err(inconsistent("actor input width out of range"));
        }
        let (mut width, mut bits) = (d, actor.input_bits);
        for (l, layer) in actor.trunk.iter().enumerate() {
            let in_dim = width;
            width = layer.check(1, width, true)?;
            check_rows(layer.weights, (in_dim, layer.weight_bits), bits, "actor", l)?;
            bits = layer.output_bits;
        }
        let heads = actor.trunk.len();
        for (head, what) in [
            (&actor.mean, "actor mean"),
            (&actor.log_std, "actor log_std"),
        ] {
            head.check(1, width, a)?;
            check_rows(head.weights, (width, head.weight_bits), bits, what, heads)?;
        }

        if let Some(e) = &p.ensemble {
            let m = usize::from(e.members);
            if m == 0 {
                return Err(inconsistent("ensemble without members"));
            }
            e.input.offset.check("ensemble input offset", d + a)?;
            e.input.gain.check("ensemble input gain", d + a)?;
            if e.hidden.is_empty() {
                return Err(inconsistent("ensemble without hidden layers"));
            }
            if !(MIN_ACTIVATION_BITS..=MAX_ACTIVATION_BITS).contains(&e.input_bits) {
                return Err(inconsistent("ensemble input width out of range"));
            }
            let first_out = e.hidden.first().map_or(0, |l| usize::from(l.out_dim));
            let first_rows = product(m, first_out, "layer rows")?;
            if e.action_shift.len() != first_rows {
                return Err(inconsistent("ensemble action shift count"));
            }
            if e.action_shift.iter().any(|&s| s > MAX_ACTION_SHIFT) {
                return Err(inconsistent("ensemble action shift out of range"));
            }
            let k = e.state_residual_shift;
            let residual_len = if k == 0 {
                0
            } else {
                product(first_rows, d, "residual")?
            };
            if k > MAX_RESIDUAL_SHIFT || e.state_residual.len() != residual_len {
                return Err(inconsistent("ensemble state residual"));
            }
            // A halfword first layer (version 6 on) is stored padded to whole groups of four.
            let wide_first = version >= PADDED_FIRST_LAYER_VERSION;
            let first_bits = e.hidden.first().map_or(MIN_WEIGHT_BITS, |l| l.weight_bits);
            let first_in = first_layer_width(d + a, first_bits);
            let (mut width, mut bits) = (first_in, MIN_ACTIVATION_BITS);
            for (l, layer) in e.hidden.iter().enumerate() {
                let in_dim = width;
                width = layer.check(m, width, l > 0 || wide_first)?;
                if l == 0 {
                    check_first_padding(layer, d + a)?;
                    check_first_rows(e, layer, d)?;
                } else {
                    let shape = (in_dim, layer.weight_bits);
                    check_rows(layer.weights, shape, bits, "ensemble", l)?;
                }
                bits = layer.output_bits;
            }
            // The controller folds a residual into the state part on the fast path only.
            let fast = e.hidden.first().is_some_and(|l| l.all_rows_fast(true));
            if k > 0 && !fast {
                return Err(inconsistent(
                    "ensemble state residual on rows outside the fast requantisation",
                ));
            }
            e.output.check(m, width, d)?;
            check_rows(
                e.output.weights,
                (width, e.output.weight_bits),
                bits,
                "ensemble output",
                e.hidden.len(),
            )?;
        }
        Ok(())
    }

    /// The task id the model was trained on (e.g. `"Hopper-v5"`).
    pub fn task(&self) -> &'a str {
        self.p.task
    }
    /// Observation dimension `D`.
    pub fn obs_dim(&self) -> usize {
        usize::from(self.p.obs_dim)
    }
    /// Action dimension `A`.
    pub fn action_dim(&self) -> usize {
        usize::from(self.p.action_dim)
    }
    /// Ensemble members `M` (0 without an ensemble).
    pub fn members(&self) -> usize {
        self.p
            .ensemble
            .as_ref()
            .map_or(0, |e| usize::from(e.members))
    }
    /// The actor's hidden widths, input side first.
    pub fn actor_hidden(&self) -> impl Iterator<Item = usize> + '_ {
        self.p.actor.trunk.iter().map(|l| usize::from(l.out_dim))
    }
    /// Each ensemble member's hidden widths (empty without an ensemble).
    pub fn ensemble_hidden(&self) -> impl Iterator<Item = usize> + '_ {
        self.p
            .ensemble
            .iter()
            .flat_map(|e| e.hidden.iter())
            .map(|l| usize::from(l.out_dim))
    }
    /// Widest hidden layer of actor and ensemble.
    pub fn max_hidden(&self) -> usize {
        self.actor_hidden()
            .chain(self.ensemble_hidden())
            .max()
            .unwrap_or(0)
    }
    /// The selection parameters (N, S, T, normalisation, rule).
    pub fn selection(&self) -> SelectionParams {
        self.p.selection
    }
    /// The world model's observation normaliser (mean per dimension).
    pub fn obs_mean(&self) -> F32s<'a> {
        self.p.obs_mean
    }
    /// The world model's observation normaliser (standard deviation per dimension).
    pub fn obs_std(&self) -> F32s<'a> {
        self.p.obs_std
    }
    /// The world model's delta normaliser (mean per dimension).
    pub fn delta_mean(&self) -> F32s<'a> {
        self.p.delta_mean
    }
    /// The world model's delta normaliser (standard deviation per dimension).
    pub fn delta_std(&self) -> F32s<'a> {
        self.p.delta_std
    }
    /// Env action = `tanh(mu) * action_scale + action_bias`.
    pub fn action_scale(&self) -> F32s<'a> {
        self.p.action_scale
    }
    /// See [`Model::action_scale`].
    pub fn action_bias(&self) -> F32s<'a> {
        self.p.action_bias
    }
    /// Multiply-accumulates of one actor forward pass.
    pub fn actor_macs(&self) -> usize {
        let actor = &self.p.actor;
        let trunk: usize = actor
            .trunk
            .iter()
            .map(|l| usize::from(l.in_dim) * usize::from(l.out_dim))
            .sum();
        trunk + 2 * usize::from(actor.mean.in_dim) * usize::from(actor.mean.out_dim)
    }
    /// Multiply-accumulates of the ensemble for `candidates` candidates, with the state part of
    /// the first layer computed once.
    pub fn ensemble_macs(&self, candidates: usize) -> usize {
        let Some(e) = &self.p.ensemble else { return 0 };
        let (d, m) = (self.obs_dim(), usize::from(e.members));
        let mut per_candidate = 0;
        let mut once = 0;
        for (i, l) in e.hidden.iter().enumerate() {
            let (i_dim, o_dim) = (usize::from(l.in_dim), usize::from(l.out_dim));
            if i == 0 {
                // The state part, and its residual's as many MACs.
                once += d * o_dim * (1 + usize::from(e.state_residual_shift > 0));
                per_candidate += (i_dim - d) * o_dim;
            } else {
                per_candidate += i_dim * o_dim;
            }
        }
        per_candidate += usize::from(e.output.in_dim) * usize::from(e.output.out_dim);
        m * (once + candidates * per_candidate)
    }
}

#[cfg(all(test, feature = "std"))]
mod tests {
    use super::*;
    use crate::export::{FloatActor, FloatEnsemble, ModelSpec, build};
    use crate::{Rng, SelectionParams};
    use std::vec::Vec;

    /// A file of random networks (D = 6, A = 2, actor 16, two members of `ensemble_hidden`).
    fn small_file(seed: u64, ensemble_hidden: &[usize]) -> Vec<u8> {
        let mut rng = Rng::new(seed);
        let (d, a) = (6, 2);
        let actor = FloatActor::random(d, &[16], a, &mut rng);
        let ensemble = FloatEnsemble::random(2, d, ensemble_hidden, a, &mut rng);
        let calibration: Vec<f32> = (0..64 * d).map(|_| rng.normal()).collect();
        let spec = ModelSpec::unit(
            "t",
            &actor,
            Some(&ensemble),
            SelectionParams::default(),
            &calibration,
        );
        build(&spec).unwrap().bytes
    }

    /// The first layer's bound: the exporter's shifts pass, the largest shift on every row
    /// makes `(bias + state part) 2^15` overflow and is refused, naming the row.
    #[test]
    fn first_layer_rows_with_too_large_action_shifts_are_rejected() {
        let d = 6;
        let bytes = small_file(5, &[16, 16]);
        let model = Model::from_bytes(&bytes).unwrap();
        let e = model.p.ensemble.as_ref().unwrap();
        assert!(e.input_bits == ENSEMBLE_INPUT_BITS && e.action_shift.iter().any(|&s| s > 0));
        assert_eq!(check_first_rows(e, &e.hidden[0], d), Ok(()));
        let shifts = std::vec![MAX_ACTION_SHIFT; e.action_shift.len()];
        let shifted = QEnsemble {
            action_shift: &shifts,
            ..e.clone()
        };
        assert_eq!(
            check_first_rows(&shifted, &shifted.hidden[0], d),
            Err(FormatError::RowOverflow {
                what: "ensemble",
                layer: 0,
                row: 0
            })
        );
    }

    /// The state residual: the exporter writes one (`k = 8`, `D` bytes per first-layer row);
    /// a residual of the wrong length, a shift past [`MAX_RESIDUAL_SHIFT`] or a residual on
    /// rows outside the fast requantisation are refused, each with its reason (the rows' bound
    /// counts it through [`first_row_pre_bound`], tested below).
    #[test]
    fn state_residuals_are_checked() {
        let d = 6;
        let bytes = small_file(5, &[16, 16]);
        let model = Model::from_bytes(&bytes).unwrap();
        let e = model.p.ensemble.as_ref().unwrap();
        assert_eq!(e.state_residual_shift, MAX_RESIDUAL_SHIFT);
        assert_eq!(e.state_residual.len(), 2 * 16 * d);
        // The exporter's levels lie in [-2^(k-1), 2^(k-1)): all of a byte at k = 8, not just 0.
        assert!(e.state_residual.iter().any(|&r| r != 0));
        let refused = |e: QEnsemble<'_>| {
            let mut p = model.p.clone();
            p.ensemble = Some(e);
            Model { p }.validate(FORMAT_VERSION)
        };
        let residual = FormatError::Inconsistent {
            what: "ensemble state residual",
        };
        let short = &e.state_residual[1..];
        let cases = [
            (e.state_residual_shift, short),
            (MAX_RESIDUAL_SHIFT + 1, e.state_residual),
            (0, e.state_residual),
        ];
        for (k, bytes) in cases {
            let bad = QEnsemble {
                state_residual_shift: k,
                state_residual: bytes,
                ..e.clone()
            };
            assert_eq!(
                refused(bad),
                Err(residual),
                "k = {k}, {} bytes",
                bytes.len()
            );
        }
        // Rows off the fast path (here: row 0 with no right shift) take no residual.
        let mut row_shifts = e.hidden[0].shift.to_vec();
        row_shifts[0] = 0;
        let mut hidden = e.hidden.clone();
        hidden[0].shift = &row_shifts;
        let slow = QEnsemble {
            hidden,
            ..e.clone()
        };
        let Err(FormatError::Inconsistent { what }) = refused(slow) else {
            panic!("a residual on a slow row reads");
        };
        assert!(what.contains("fast"), "{what}");
    }

    /// `x 2^(s - k)` shifts left exactly and right rounding half up; the bound adds the
    /// rounding's one.
    #[test]
    fn the_state_part_comes_to_the_action_unit_rounded_half_up() {
        assert_eq!(to_action_unit(3, 5, 0), 96);
        assert_eq!(to_action_unit(3, 10, 8), 12);
        assert_eq!(to_action_unit(384, 0, 8), 2);
        assert_eq!(to_action_unit(383, 0, 8), 1);
        assert_eq!(to_action_unit(-384, 0, 8), -1);
        assert_eq!(to_action_unit(-385, 0, 8), -2);
        assert_eq!(first_row_pre_bound((1, 2, 0), 10, 3, 0), 21 << 3);
        assert_eq!(first_row_pre_bound((0, 0, 1), 2048, 0, 8), 8 + 1);
    }

    /// The exporter's halfword layers read back with their widths; a halfword weight past its
    /// width, a width outside 8..=16, or wide weights in the ensemble's first layer are refused,
    /// each with its reason.
    #[test]
    fn weight_widths_are_checked() {
        let bytes = small_file(6, &[16, 32]);
        let model = Model::from_bytes(&bytes).unwrap();
        let e = model.p.ensemble.as_ref().unwrap();
        // Past the first layer 16 bits, each row's step bounded by the row itself.
        let widths = [
            e.hidden[0].weight_bits,
            e.hidden[1].weight_bits,
            e.output.weight_bits,
        ];
        // Format 6: the first layer halfword too, its rows padded from 6 + 2 = 8 columns (a
        // multiple of four already).
        assert_eq!(widths, [16, 16, 16]);
        assert_eq!(e.hidden[0].in_dim, 8);
        // The actor's first layer and mean head are wide, as wide as their biases allow, its
        // log_std head int8.
        let actor = &model.p.actor;
        assert!((9..=16).contains(&actor.trunk[0].weight_bits));
        assert!((9..=16).contains(&actor.mean.weight_bits));
        assert_eq!(actor.log_std.weight_bits, 8);
        let layer = &e.hidden[1];
        assert_eq!(layer.check(2, 16, true), Ok(32));
        let inconsistent = |what| Err(FormatError::Inconsistent { what });
        assert_eq!(
            layer.check(2, 16, false),
            inconsistent(
                "wide weights in the ensemble's first layer, which takes int8 only before format 6"
            )
        );
        for bits in [7, 17] {
            let odd = QLayer {
                weight_bits: bits,
                ..*layer
            };
            assert_eq!(
                odd.check(2, 16, true),
                inconsistent("weight width out of range")
            );
        }
        // In a 14-bit layer the largest 14-bit level passes, one past it does not.
        let mut weights = std::vec![0u8; layer.weights.len()];
        weights[2..4].copy_from_slice(&8_191i16.to_le_bytes());
        let edge = QLayer {
            weights: &weights,
            weight_bits: 14,
            ..*layer
        };
        assert_eq!(edge.check(2, 16, true), Ok(32));
        weights[2..4].copy_from_slice(&(-8_192i16).to_le_bytes());
        let past = QLayer {
            weights: &weights,
            weight_bits: 14,
            ..*layer
        };
        assert_eq!(
            past.check(2, 16, true),
            inconsistent("weight outside its width")
        );
        // A halfword layer's byte count is twice its weight count.
        let short = QLayer {
            weights: &layer.weights[2..],
            ..*layer
        };
        assert_eq!(short.check(2, 16, true), inconsistent("layer weight count"));
    }

    /// Format 6's halfword first layer: its rows are padded to whole groups of four columns, the
    /// padding zero; a non-zero padding weight, an unpadded width, or a halfword first layer in
    /// a version 5 file are refused, each with its reason.
    #[test]
    fn a_halfword_first_layer_is_padded_and_version_6_only() {
        // D + A = 7 + 3 = 10 inputs: stored 12 wide.
        let mut rng = Rng::new(3);
        let (d, a) = (7, 3);
        let actor = FloatActor::random(d, &[16], a, &mut rng);
        let ensemble = FloatEnsemble::random(2, d, &[16, 16], a, &mut rng);
        let calibration: Vec<f32> = (0..64 * d).map(|_| rng.normal()).collect();
        let selection = SelectionParams::default();
        let spec = ModelSpec::unit("t", &actor, Some(&ensemble), selection, &calibration);
        let bytes = build(&spec).unwrap().bytes;
        let model = Model::from_bytes(&bytes).unwrap();
        let e = model.p.ensemble.as_ref().unwrap();
        let first = &e.hidden[0];
        assert_eq!((first.in_dim, first.weight_bits), (12, 16));
        // Some action level past int8: the point of the width.
        let level = |row: usize, k: usize| {
            let at = 2 * (row * 12 + crate::quant::wide_slot(k, 12));
            i16::from_le_bytes([first.weights[at], first.weights[at + 1]])
        };
        assert!((0..32).any(|r| (d..d + a).any(|k| level(r, k).unsigned_abs() > 127)));
        assert!((0..32).all(|r| level(r, 10) == 0 && level(r, 11) == 0));
        assert_eq!(model.validate(FORMAT_VERSION), Ok(()));
        let refused = |first: QLayer<'_>, version| {
            let mut p = model.p.clone();
            let mut e = e.clone();
            e.hidden[0] = first;
            p.ensemble = Some(e);
            Model { p }.validate(version)
        };
        let inconsistent = |what| Err(FormatError::Inconsistent { what });
        assert_eq!(
            refused(*first, PADDED_FIRST_LAYER_VERSION - 1),
            inconsistent(
                "wide weights in the ensemble's first layer, which takes int8 only before format 6"
            )
        );
        let mut weights = first.weights.to_vec();
        let at = 2 * (5 * 12 + crate::quant::wide_slot(11, 12));
        weights[at] = 1;
        let padded = QLayer {
            weights: &weights,
            ..*first
        };
        assert_eq!(
            refused(padded, FORMAT_VERSION),
            inconsistent("non-zero padding in the ensemble's first layer")
        );
        let unpadded = QLayer {
            in_dim: 10,
            weights: &first.weights[..2 * 10 * 32],
            ..*first
        };
        assert_eq!(
            refused(unpadded, FORMAT_VERSION),
            inconsistent("layer widths do not chain")
        );
    }

    /// Halfword weights are bounded even on 8-bit inputs, where int8 rows need no check: 200
    /// columns of the largest 16-bit level reach `200 (2^15 - 1) 2^7 > 2^29`.
    #[test]
    fn wide_weight_rows_are_bounded_on_any_input() {
        let (in_dim, rows) = (200, 2);
        let mut weights = std::vec![0u8; 2 * in_dim * rows];
        assert_eq!(check_rows(&weights, (in_dim, 16), 8, "ensemble", 1), Ok(()));
        for h in weights[2 * in_dim..].as_chunks_mut::<2>().0 {
            *h = (-32_767i16).to_le_bytes();
        }
        assert_eq!(
            check_rows(&weights, (in_dim, 16), 8, "ensemble", 1),
            Err(FormatError::RowOverflow {
                what: "ensemble",
                layer: 1,
                row: 1
            })
        );
        let int8 = std::vec![0x81u8; in_dim * rows];
        assert_eq!(check_rows(&int8, (in_dim, 8), 8, "ensemble", 1), Ok(()));
    }
}
