//! bex on-robot core: the int8 SAC actor, the world-model ensemble and bounded selection,
//! in one call per control tick.
//!
//! Backed by static memory only: the weights stay where their bytes are (flash, via
//! `include_bytes!`), every activation buffer is a fixed-size array inside the [`Controller`]
//! value, and its capacities are type parameters. The crate never allocates, never blocks and
//! never panics: a weights file is either a valid [`Model`] or a [`FormatError`], a model that
//! exceeds the capacities is an [`Error`] at construction, and a bad observation is an [`Error`]
//! at the tick, never a NaN action. Arithmetic is int8 x int8 -> int32 with TFLite's integer
//! requantisation between layers; the host and a Cortex-M4 compute the same bits.
//!
//! ```
//! # #[cfg(feature = "std")]
//! # fn main() -> Result<(), bex_core::Error> {
//! # use bex_core::export::{build, FloatActor, FloatEnsemble, ModelSpec};
//! # let mut rng = bex_core::Rng::new(0);
//! # let actor = FloatActor::random(11, &[64, 64], 3, &mut rng);
//! # let ensemble = FloatEnsemble::random(5, 11, &[64, 64], 3, &mut rng);
//! # let (zeros, ones) = ([0.0; 11], [1.0; 11]);
//! # let selection = bex_core::SelectionParams { candidates: 32, ..Default::default() };
//! # let spec = ModelSpec { task: "Hopper-v5", obs_dim: 11, action_dim: 3, actor: &actor,
//! #     ensemble: Some(&ensemble), obs_mean: &zeros, obs_std: &ones, delta_mean: &zeros,
//! #     delta_std: &ones, action_scale: &[1.0; 3], action_bias: &[0.0; 3], selection,
//! #     calibration: &[0.5; 11 * 4] };
//! # let bytes = build(&spec).unwrap().bytes;
//! use bex_core::{Controller, Mode, Model};
//! // On the robot: static MODEL: &[u8] = include_bytes!("policy.bexq");
//! let model = Model::from_bytes(&bytes)?;
//! // Capacities: obs 32, hidden 64, members 5, candidates 32, actions 8.
//! let mut controller: Controller<'_, 32, 64, 5, 32, 8> = Controller::new(model, 1)?;
//! let obs = [0.1f32; 11];
//! let action = controller.act(&obs, Mode::Bounded)?; // one control tick, env units
//! assert_eq!(action.len(), 3);
//! # Ok(()) }
//! # #[cfg(not(feature = "std"))]
//! # fn main() {}
//! ```
//!
//! Modules: [`weights`] (the file format and its reader), [`quant`] (integer arithmetic),
//! [`select`] (the selection rule, shared with the trainer), [`rng`] (the PRNG), [`pil`] (the
//! processor-in-the-loop wire protocol); with feature `std`, `export` (float networks, their
//! reference passes, the quantizer and the writer).
#![no_std]
// The one exception to `unsafe`-freedom is the feature-gated DSP kernel (`dsp.rs`).
#![cfg_attr(not(all(feature = "dsp", target_arch = "arm")), forbid(unsafe_code))]
#![cfg_attr(all(feature = "dsp", target_arch = "arm"), deny(unsafe_code))]
#![warn(missing_docs)]

#[cfg(feature = "std")]
extern crate std;

mod controller;
pub mod crc;
#[cfg(all(feature = "dsp", target_arch = "arm"))]
mod dsp;
mod math;
mod mlp;
pub mod pil;
pub mod quant;
pub mod rng;
pub mod select;
pub mod weights;

#[cfg(feature = "std")]
pub mod export;

pub use controller::{
    BoundedTick, Capacities, Controller, Deadline, Error, HostController, Mode, TickSelection,
    squashed_log_density, squashed_sample,
};
pub use rng::Rng;
pub use select::{Normalisation, Sampler, SelectError, SelectionParams, SelectionRule};
pub use weights::{FormatError, Model};

/// SB3's lower clamp on the actor's log standard deviation.
pub const LOG_STD_MIN: f32 = -20.0;
/// SB3's upper clamp on the actor's log standard deviation.
pub const LOG_STD_MAX: f32 = 2.0;
