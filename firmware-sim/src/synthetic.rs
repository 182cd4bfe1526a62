//! Weights files with randomly initialised networks of a chosen shape, for benchmarks and tests.
//!
//! A tick's cost (host latency, Cortex-M instructions) depends on the networks' shapes and the
//! number of candidates, not on the weights' values, so sizing questions ("which (N, hidden) fit a
//! 50 ms period at 168 MHz?") can be answered before anything is trained. Such a file controls
//! nothing well; it must never be mistaken for a trained policy, so its task id is the real one
//! (dims must fit) and only the weights are random.

use bex_core::export::{
    ActionMap, BuildError, FloatActor, FloatEnsemble, FloatPolicy, ModelSpec, build,
};
use bex_core::{Rng, SelectionParams};

/// The shape of a synthetic model.
#[derive(Clone, Debug)]
pub struct Shape {
    /// Task id stored in the file.
    pub task: String,
    /// Observation dimension.
    pub obs_dim: usize,
    /// Action dimension.
    pub action_dim: usize,
    /// Lower action bounds, env units.
    pub action_low: Vec<f64>,
    /// Upper action bounds, env units.
    pub action_high: Vec<f64>,
    /// Actor hidden widths.
    pub actor_hidden: Vec<usize>,
    /// Ensemble members and their hidden widths; `None` for an actor-only file.
    pub ensemble: Option<(usize, Vec<usize>)>,
    /// Selection parameters (N, S, ...).
    pub selection: SelectionParams,
}

impl Shape {
    /// The design's default networks for `task`: actor 256-256, ensemble 5 x 128-128, N = 100.
    pub fn for_task(info: &bex_tasks::TaskInfo) -> Self {
        Self {
            task: info.id.to_string(),
            obs_dim: info.obs_dim,
            action_dim: info.action_dim,
            action_low: info.action_low.clone(),
            action_high: info.action_high.clone(),
            actor_hidden: vec![256, 256],
            ensemble: Some((5, vec![128, 128])),
            selection: SelectionParams::default(),
        }
    }
}

/// A complete weights file of `shape`, its weights drawn from `seed` (torch's default init),
/// calibrated on standard-normal observations.
pub fn model(shape: &Shape, seed: u64) -> Result<Vec<u8>, BuildError> {
    let mut rng = Rng::new(seed);
    let (d, a) = (shape.obs_dim, shape.action_dim);
    let actor = FloatActor::random(d, &shape.actor_hidden, a, &mut rng);
    let ensemble = shape
        .ensemble
        .as_ref()
        .map(|(m, hidden)| FloatEnsemble::random(*m, d, hidden, a, &mut rng));
    let calibration: Vec<f32> = (0..256 * d).map(|_| rng.normal()).collect();
    let actions = ActionMap::from_bounds(&shape.action_low, &shape.action_high);
    let (zeros, ones) = (vec![0.0; d], vec![1.0; d]);
    let spec = ModelSpec {
        task: &shape.task,
        obs_dim: d,
        action_dim: a,
        actor: &actor,
        ensemble: ensemble.as_ref(),
        obs_mean: &zeros,
        obs_std: &ones,
        delta_mean: &zeros,
        delta_std: &ones,
        action_scale: &actions.scale,
        action_bias: &actions.bias,
        selection: shape.selection,
        calibration: &calibration,
    };
    Ok(build(&spec)?.bytes)
}

/// The float policy [`model`] quantised for the same `shape` and `seed` (the same actor, drawn
/// first from the same stream), as `bex export` writes it beside a trained model.
pub fn float_policy(shape: &Shape, seed: u64) -> FloatPolicy {
    let mut rng = Rng::new(seed);
    FloatPolicy {
        task: shape.task.clone(),
        actor: FloatActor::random(
            shape.obs_dim,
            &shape.actor_hidden,
            shape.action_dim,
            &mut rng,
        ),
        actions: ActionMap::from_bounds(&shape.action_low, &shape.action_high),
    }
}
