//! The host side of the weights file (feature `std`): float networks, the quantizer and the writer,
//! and what the exporter and firmware-sim share (the action map, the float policy file, the
//! quantised-vs-float comparisons of actions and of bounded selection, the atomic file write, the bounded file read).
//!
//! Owns the one writer of the format [`crate::weights`] reads: [`build`] calibrates activation
//! scales on observations from the replay buffer, quantises the actor and the ensemble (int8
//! weights per row, rounded by GPTQ, TFLite multipliers, folded zero points and input affine), serialises the
//! payload with postcard, frames it with magic, version and CRC, reads it back with
//! [`crate::Model::from_bytes`] and measures the quantisation error against the f32 reference passes
//! ([`QuantReport`]). It must never write a file the reader rejects: `build` checks its own output.

mod action;
mod atomic;
mod bounded;
mod compare;
mod fidelity;
mod float;
mod gptq;
mod policy;
mod quantize;
mod random;

pub use action::ActionMap;
pub use atomic::{
    DiskFull, disk_full_at, disk_full_in, is_disk_full, replace_atomic, write_atomic,
};
pub use bounded::read_bounded;
pub use compare::{ACTION_ERROR_TARGET, ActionError, compare_actions};
pub use fidelity::{
    FloatTick, FloatTwin, SAME_CANDIDATE_TARGET, SPEARMAN_TARGET, SelectionFidelity,
    compare_selection, executed_distribution, spearman_rho,
};
pub use float::{FloatActor, FloatEnsemble, FloatLayer, FloatMlp};
pub use policy::{FLOAT_FORMAT_VERSION, FLOAT_MAGIC, FloatPolicy, float_policy_path};
pub use quantize::{INPUT_HEADROOM, LayerError, MAX_CALIBRATION, MAX_RANGE_ROWS, QuantReport};

use crate::select::{SelectError, SelectionParams};
use crate::weights::FormatError;
use std::vec::Vec;

/// Everything a weights file is built from.
#[derive(Clone, Copy, Debug)]
pub struct ModelSpec<'a> {
    /// Task id stored in the file (e.g. `"Hopper-v5"`).
    pub task: &'a str,
    /// Observation dimension `D`.
    pub obs_dim: usize,
    /// Action dimension `A`.
    pub action_dim: usize,
    /// The trained actor.
    pub actor: &'a FloatActor,
    /// The world-model ensemble (`None` exports an actor-only file: Mode::Mean only).
    pub ensemble: Option<&'a FloatEnsemble>,
    /// World-model observation normaliser, `D` values (ignored without an ensemble but stored).
    pub obs_mean: &'a [f32],
    /// World-model observation normaliser, `D` positive values.
    pub obs_std: &'a [f32],
    /// World-model delta normaliser, `D` values.
    pub delta_mean: &'a [f32],
    /// World-model delta normaliser, `D` positive values.
    pub delta_std: &'a [f32],
    /// Env action = `tanh(mu) * action_scale + action_bias`, `A` values each.
    pub action_scale: &'a [f32],
    /// See `action_scale`.
    pub action_bias: &'a [f32],
    /// Selection parameters the robot will use in bounded mode.
    pub selection: SelectionParams,
    /// `K x D` raw observations (row-major) to calibrate activation ranges on, `K >= 1`.
    pub calibration: &'a [f32],
}

impl<'a> ModelSpec<'a> {
    /// A spec with no task statistics: dims from `actor`, zero means, unit deviations, actions in
    /// `[-1, 1]` (tests, fuzzing, size tables). At most 16 observation or action values: wider
    /// dims give statistics too short, which [`build`] refuses.
    pub fn unit(
        task: &'a str,
        actor: &'a FloatActor,
        ensemble: Option<&'a FloatEnsemble>,
        selection: SelectionParams,
        calibration: &'a [f32],
    ) -> Self {
        const ZEROS: [f32; 16] = [0.0; 16];
        const ONES: [f32; 16] = [1.0; 16];
        let (d, a) = (actor.obs_dim(), actor.mean.out_dim);
        Self {
            task,
            obs_dim: d,
            action_dim: a,
            actor,
            ensemble,
            obs_mean: ZEROS.get(..d).unwrap_or(&ZEROS),
            obs_std: ONES.get(..d).unwrap_or(&ONES),
            delta_mean: ZEROS.get(..d).unwrap_or(&ZEROS),
            delta_std: ONES.get(..d).unwrap_or(&ONES),
            action_scale: ONES.get(..a).unwrap_or(&ONES),
            action_bias: ZEROS.get(..a).unwrap_or(&ZEROS),
            selection,
            calibration,
        }
    }
}

/// A written weights file and its measured quantisation error.
#[derive(Clone, Debug)]
pub struct Built {
    /// The complete file.
    pub bytes: Vec<u8>,
    /// Quantised vs f32 error on the calibration set.
    pub report: QuantReport,
}

/// Why a spec cannot be turned into a weights file.
#[derive(Clone, Debug, PartialEq)]
pub enum BuildError {
    /// A network or statistic has a shape that does not fit the spec's dims.
    Shape {
        /// Which part.
        what: &'static str,
    },
    /// A weight, statistic or calibration value is NaN or infinite.
    NonFinite {
        /// Which part.
        what: &'static str,
    },
    /// A statistic that must be positive is not (e.g. `obs_std`, `delta_std`).
    NotPositive {
        /// Which part.
        what: &'static str,
    },
    /// More hidden layers, dims or members than the format holds.
    TooLarge {
        /// Which part.
        what: &'static str,
    },
    /// A quantised bias does not fit an i32 (weights far outside any trained range).
    Overflow {
        /// Which layer.
        what: &'static str,
    },
    /// The selection parameters are unusable.
    Selection(SelectError),
    /// The written file failed its own read-back (a bug in the writer).
    ReadBack(FormatError),
}

impl core::fmt::Display for BuildError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::Shape { what } => write!(f, "{what} does not match the model's dimensions"),
            Self::NonFinite { what } => write!(f, "{what} holds a NaN or infinite value"),
            Self::NotPositive { what } => write!(f, "{what} must be positive"),
            Self::TooLarge { what } => write!(f, "{what} exceeds what the weights format holds"),
            Self::Overflow { what } => write!(f, "{what}: a quantised bias overflows int32"),
            Self::Selection(e) => write!(f, "selection parameters: {e}"),
            Self::ReadBack(e) => write!(
                f,
                "the written weights file does not read back ({e}): this is a bug"
            ),
        }
    }
}

impl std::error::Error for BuildError {}

/// `payload` in the frame [`crate::weights`] defines: magic, version, reserved, length, CRC.
fn frame(magic: [u8; 4], version: u16, payload: &[u8]) -> Vec<u8> {
    let mut bytes = Vec::with_capacity(crate::weights::HEADER_LEN + payload.len());
    bytes.extend(magic);
    bytes.extend(version.to_le_bytes());
    bytes.extend([0, 0]);
    bytes.extend((payload.len() as u32).to_le_bytes());
    bytes.extend(crate::crc::crc32(payload).to_le_bytes());
    bytes.extend(payload);
    bytes
}

/// Quantises and writes the model described by `spec`, and reports its quantisation error.
/// Every layer's weights are rounded by GPTQ against its calibration inputs; they are int8 in
/// the ensemble's first layer (with its state residual, format version 4) and the actor's
/// log_std head, and 16-bit halfwords elsewhere (format version 3), each row's step the finest
/// the reader's overflow bound allows for that row. The actor's hidden activations and both
/// networks' inputs are [`crate::weights::WIDE_ACTIVATION_BITS`] wide (an actor layer 8 where the
/// layer it feeds is too wide for that), the ensemble's hidden activations
/// [`crate::weights::ENSEMBLE_ACTIVATION_BITS`].
pub fn build(spec: &ModelSpec<'_>) -> Result<Built, BuildError> {
    quantize::build(spec, None, true)
}

/// The weights file [`build`] writes for `spec`, byte for byte, without measuring each layer's
/// error (about half of [`build`]'s time): for a trainer that pushes fresh weights to a
/// controller every few hundred steps.
pub fn build_unmeasured(spec: &ModelSpec<'_>) -> Result<Vec<u8>, BuildError> {
    quantize::build(spec, None, false).map(|built| built.bytes)
}

/// [`build`] with every hidden layer (actor and ensemble) and the ensemble's action inputs
/// `bits` wide (8 to 16) and every weight int8, rounded to nearest, for measuring what the width
/// buys; 8 computes exactly what format version 1 did. Such a file runs the per-row path on the
/// DSP (the fused ensemble kernels take halfword weights at
/// [`crate::weights::ENSEMBLE_ACTIVATION_BITS`] only), with the same bits. A width whose
/// worst-case dot products the reader rejects fails as [`BuildError::ReadBack`].
pub fn build_with_activation_bits(spec: &ModelSpec<'_>, bits: u8) -> Result<Built, BuildError> {
    if !(8..=16).contains(&bits) {
        return Err(BuildError::TooLarge {
            what: "ensemble activation width (8 to 16 bits)",
        });
    }
    quantize::build(spec, Some(bits), true)
}
