//! The quantised controller against the float actor it was built from: one measurement, used by
//! the exporter (on held-out replay states) and by firmware-sim (on every closed-loop observation).

use super::action::ActionMap;
use super::float::FloatActor;
use crate::controller::{Error, HostController, Mode};
use crate::weights::Model;
use serde::Serialize;
use std::boxed::Box;

/// Largest int8 action error, as a fraction of the action's range, below which an export is
/// quiet (above it, `bex export` warns).
pub const ACTION_ERROR_TARGET: f32 = 0.02;

/// How far the int8 deterministic action is from the float one, in task units.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ActionError {
    /// Observations measured.
    pub samples: usize,
    /// Largest |quantised - float| over every action value.
    pub action_max_abs_error: f32,
    /// Root mean square of the same.
    pub action_rms_error: f32,
    /// Largest |quantised - float| / (high - low) of its dimension: the error as a fraction of
    /// the action's range (compare with [`ACTION_ERROR_TARGET`]).
    pub action_max_range_fraction: f32,
}

/// The deterministic action ([`Mode::Mean`]) of `model` on a host controller against
/// `map.deterministic(actor, obs)`, on every row of `states` (`K x D`, row-major).
pub fn compare_actions(
    model: &Model<'_>,
    actor: &FloatActor,
    map: &ActionMap,
    states: &[f32],
) -> Result<ActionError, Error> {
    let d = model.obs_dim();
    let mut controller = Box::new(HostController::new(model.clone(), 0)?);
    let (mut max, mut fraction, mut sum_sq, mut count) = (0.0f32, 0.0f32, 0.0f64, 0usize);
    for obs in states.chunks_exact(d) {
        let quantised = controller.act(obs, Mode::Mean)?;
        let float = map.deterministic(actor, obs);
        for ((q, f), scale) in quantised.iter().zip(float).zip(&map.scale) {
            let e = (q - f).abs();
            max = max.max(e);
            if *scale > 0.0 {
                fraction = fraction.max(e / (2.0 * scale));
            }
            sum_sq += f64::from(e) * f64::from(e);
            count += 1;
        }
    }
    Ok(ActionError {
        samples: states.len() / d,
        action_max_abs_error: max,
        action_rms_error: (sum_sq / count.max(1) as f64).sqrt() as f32,
        action_max_range_fraction: fraction,
    })
}
