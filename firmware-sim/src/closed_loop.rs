//! The closed loop: one policy call per control tick against a MuJoCo task, episode by episode.
//!
//! Owns the episode protocol every mode shares (reset the task and the policy's PRNG with the
//! episode's seed, act, step, until termination or the time limit), so the native controller,
//! the emulated firmware and the float reference are driven identically and their traces can be
//! compared tick by tick. It must never time anything but the policy call itself.

use crate::error::SimError;
use bex_core::export::{ActionMap, FloatActor};
use bex_core::{Deadline, HostController, Mode, Rng};
use bex_tasks::Task;
use std::time::Instant;

/// Why one tick produced no action.
#[derive(Debug)]
pub enum TickFailure {
    /// The core rejected the tick (its own error value).
    Core(bex_core::Error),
    /// Anything else (the PIL link failed, ...).
    Sim(SimError),
}

/// Something that answers one control tick.
pub trait Policy {
    /// Starts an episode: reseed the policy's PRNG with `seed`.
    fn reset(&mut self, seed: u64) -> Result<(), SimError>;
    /// Writes the action for `obs` (env units) into `action` and returns the tick's cost in the
    /// policy's own unit (nanoseconds on the host, instructions on the emulated MCU).
    fn act(&mut self, obs: &[f32], action: &mut Vec<f32>) -> Result<u64, TickFailure>;
}

/// What one episode did, tick by tick.
#[derive(Clone, Debug)]
pub struct Episode {
    /// The seed the task and the policy were reset with.
    pub seed: u64,
    /// Sum of rewards.
    pub ret: f64,
    /// Ticks run.
    pub steps: usize,
    /// Ended by the task's termination (not by the time limit).
    pub terminated: bool,
    /// Each tick's policy cost.
    pub costs: Vec<u64>,
    /// Each tick's observation, `steps x D`, as the policy saw it.
    pub observations: Vec<f32>,
    /// Each tick's action, `steps x A`, as the task received it.
    pub actions: Vec<f32>,
}

/// Runs one episode of `task` under `policy`, at most `max_steps` ticks.
pub fn run_episode(
    task: &mut Task,
    policy: &mut dyn Policy,
    index: usize,
    seed: u64,
    max_steps: usize,
) -> Result<Episode, SimError> {
    policy.reset(seed)?;
    let mut obs: Vec<f32> = task.reset(Some(seed)).iter().map(|&x| x as f32).collect();
    let mut episode = Episode {
        seed,
        ret: 0.0,
        steps: 0,
        terminated: false,
        costs: Vec::with_capacity(max_steps),
        observations: Vec::with_capacity(max_steps * obs.len()),
        actions: Vec::new(),
    };
    let mut action = Vec::new();
    while episode.steps < max_steps {
        if crate::interrupted() {
            return Err(SimError::Interrupted);
        }
        let cost = policy
            .act(&obs, &mut action)
            .map_err(|failure| match failure {
                TickFailure::Core(source) => SimError::Tick {
                    episode: index,
                    tick: episode.steps,
                    source,
                },
                TickFailure::Sim(error) => error,
            })?;
        episode.costs.push(cost);
        episode.observations.extend_from_slice(&obs);
        episode.actions.extend_from_slice(&action);
        let step = task.step(&action)?;
        episode.ret += step.reward;
        episode.steps += 1;
        obs.clear();
        obs.extend(step.obs.iter().map(|&x| x as f32));
        if step.terminated || step.truncated {
            episode.terminated = step.terminated;
            break;
        }
    }
    Ok(episode)
}

/// The no_std core, linked natively: what the robot runs, timed with the host's clock.
pub struct Native<'m> {
    controller: Box<HostController<'m>>,
    mode: Mode,
    /// Bounded ticks' budget in nanoseconds ([`bex_core::Controller::act_within`]).
    budget_ns: Option<u64>,
    /// Candidates each deadline-aware tick scored, in order.
    pub candidates: Vec<usize>,
}

impl<'m> Native<'m> {
    /// Wraps a controller; `mode` is used on every tick.
    pub fn new(controller: HostController<'m>, mode: Mode) -> Self {
        Self {
            controller: Box::new(controller),
            mode,
            budget_ns: None,
            candidates: Vec::new(),
        }
    }

    /// Bounded ticks that score candidates only while they fit in `budget_ns` of host time.
    pub fn with_budget(mut self, budget_ns: u64) -> Self {
        self.budget_ns = Some(budget_ns);
        self
    }
}

impl Policy for Native<'_> {
    fn reset(&mut self, seed: u64) -> Result<(), SimError> {
        // Exactly what the firmware does on `pil::Request::Reset`.
        *self.controller.rng_mut() = Rng::new(seed);
        Ok(())
    }

    fn act(&mut self, obs: &[f32], action: &mut Vec<f32>) -> Result<u64, TickFailure> {
        let start = Instant::now();
        let result = match (self.mode, self.budget_ns) {
            (Mode::Bounded, Some(budget)) => {
                let clock = || u64::try_from(start.elapsed().as_nanos()).unwrap_or(u64::MAX);
                let mut deadline = Deadline {
                    clock,
                    budget,
                    group_cost_hint: 0,
                };
                let tick = self.controller.act_within(obs, &mut deadline);
                tick.map(|t| {
                    self.candidates.push(t.candidates);
                    t.action
                })
            }
            _ => self.controller.act(obs, self.mode),
        };
        let nanos = start.elapsed().as_nanos();
        let chosen = result.map_err(TickFailure::Core)?;
        action.clear();
        action.extend_from_slice(chosen);
        Ok(u64::try_from(nanos).unwrap_or(u64::MAX))
    }
}

/// The float actor the model was quantised from, deterministic: `tanh(mu) * scale + bias`.
pub struct Float<'a> {
    actor: &'a FloatActor,
    actions: ActionMap,
}

impl<'a> Float<'a> {
    /// `actions` maps `[-1, 1]` to the task's action bounds (the model file's values).
    pub fn new(actor: &'a FloatActor, actions: ActionMap) -> Self {
        Self { actor, actions }
    }

    /// The float action for `obs`, env units.
    pub fn action(&self, obs: &[f32], action: &mut Vec<f32>) {
        *action = self.actions.deterministic(self.actor, obs);
    }
}

impl Policy for Float<'_> {
    fn reset(&mut self, _seed: u64) -> Result<(), SimError> {
        Ok(())
    }

    fn act(&mut self, obs: &[f32], action: &mut Vec<f32>) -> Result<u64, TickFailure> {
        let start = Instant::now();
        self.action(obs, action);
        Ok(u64::try_from(start.elapsed().as_nanos()).unwrap_or(u64::MAX))
    }
}
