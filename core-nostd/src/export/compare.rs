//! The quantised controller against the float actor it was built from: one measurement, used by
//! the exporter (on held-out replay states) and by firmware-sim (on every closed-loop observation).

use super::action::ActionMap;
use super::float::FloatActor;
use crate::controller::{Error, HostController, Mode};
use crate::weights::Model;
use serde::Serialize;
use std::boxed::Box;

/// How far the int8 deterministic action is from the float one, in task units.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ActionError {
    /// Observations measured.
    pub samples: usize,
    /// Largest |quantised - float| over every action value.
    pub action_max_abs_error: f32,
    /// Root mean square of the same.
    pub action_rms_error: f32,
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
    let (mut max, mut sum_sq, mut count) = (0.0f32, 0.0f64, 0usize);
    for obs in states.chunks_exact(d) {
        let quantised = controller.act(obs, Mode::Mean)?;
        for (q, f) in quantised.iter().zip(map.deterministic(actor, obs)) {
            let e = (q - f).abs();
            max = max.max(e);
            sum_sq += f64::from(e) * f64::from(e);
            count += 1;
        }
    }
    Ok(ActionError {
        samples: states.len() / d,
        action_max_abs_error: max,
        action_rms_error: (sum_sq / count.max(1) as f64).sqrt() as f32,
    })
}
