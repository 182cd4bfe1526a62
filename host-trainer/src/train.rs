//! The training loop, once, over K >= 1 seeds: act, step the task, store, learn; then the
//! bookkeeping around it.
//!
//! [`Trainer::step`] is the algorithm, top to bottom like the paper's loop, for every seed of a
//! group at once; a single run is the group of one. Each seed ([`Seat`]) keeps its own agent, task,
//! replay buffer, random streams, world model, selection and metrics, computes with the single
//! run's kernels and draws its random numbers in the order its single run does, so its run
//! directory is what `bex train --seed k` writes, bit for bit on any machine. The exploration
//! step is the one seam where a rule chooses the executed action: [`Seat::explore`] (the float
//! policy, BE, QU) or, with a controller in the loop, [`Seat::robot_explore`] (the int8 rule's
//! choice, [`crate::robot`]).
//!
//! [`train`] and [`train_seeds`] wrap the loop with what a run on disk needs (evaluations into
//! `metrics.csv`, checkpoints, progress, `DONE`) and keep those lines out of the algorithm.
//! Checkpoints are taken at the first episode end after every `checkpoint_every` steps: at an
//! episode boundary the environment holds no state beyond the next reset, which is seeded from the
//! run's generator, so a resumed run continues exactly. Threads go to groups of seeds first
//! ([`Workers`]): each group is one loop on its own thread with one torch thread.
use std::sync::Barrier;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use rand::{Rng as _, RngCore};
use tch::{Device, Tensor};

use crate::config::{Config, Exploration};
use crate::eval::{self, ActionMap, f32s};
use crate::exploration::{Choice, ExplorationError, Explorer};
use crate::metrics::{MetricsWriter, Row, Window};
use crate::mve::{self, MveError, RealTransitions};
use crate::nn::{self, Rng};
use crate::replay::{ReplayBuffer, Sampler};
use crate::run::{CheckpointFile, CheckpointState, RunDir, RunError, bytes_tensor, tensor_bytes};
use crate::sac::{self, Actor, Candidates, CriticTarget, Losses, Policy, Sac};
use crate::tasks::{self, Task, TaskError};
use crate::world_model::{Ensemble, WorldModelError};

/// What can stop training, one sentence each.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Task(#[from] TaskError),
    #[error(transparent)]
    Run(#[from] RunError),
    #[error(transparent)]
    WorldModel(#[from] WorldModelError),
    #[error(transparent)]
    Exploration(#[from] ExplorationError),
    #[error(transparent)]
    ValueExpansion(#[from] MveError),
    #[error(transparent)]
    Budget(#[from] crate::budget::BudgetError),
    #[error(transparent)]
    Seeds(#[from] SeedsError),
    #[error(transparent)]
    Robot(#[from] crate::robot::RobotFailure),
    #[error("non-finite {what} at step {step}: training diverged")]
    Diverged { what: &'static str, step: u64 },
}

/// Why seeds cannot train together, one sentence each.
#[derive(Debug, thiserror::Error)]
pub enum SeedsError {
    #[error("--seeds needs at least one seed")]
    NoSeeds,
    #[error("the runs of --seeds differ in more than the seed: {0}")]
    Configs(String),
    #[error(
        "the seeds' latest checkpoints are at different steps ({0}); resume each run alone with `bex train --resume`"
    )]
    Misaligned(String),
    #[error("some of the seeds' runs are finished and some are not ({0}); resume the others alone")]
    PartlyDone(String),
}

/// Seeds of independent random streams derived from the run seed. Every random number of a run
/// comes from one of these (never from torch's global generator), and the evolving ones are saved
/// in every checkpoint, so a run is a function of its config on any device and resumes exactly.
pub mod stream {
    /// The agent's initial weights.
    pub const INIT: u64 = 1;
    /// Random actions before learning, policy noise, replay sampling, resets.
    pub const TRAIN: u64 = 2;
    /// core-nostd's generator behind the Gibbs draws.
    pub const SELECT: u64 = 3;
    /// The ensemble's initial weights.
    pub const MODEL_INIT: u64 = 4;
    /// MVE's rollout members and sampled transitions.
    pub const MODEL: u64 = 5;
    /// The states a controller in the loop starts on (its first weights file's calibration).
    pub const PROBE: u64 = 6;
}

/// The world model and what drives it: bootstrap minibatches and the selection buffers.
pub(crate) struct ModelParts {
    pub(crate) ensemble: Ensemble,
    pub(crate) sampler: Sampler,
    /// Candidate selection, for the algos that explore with the model (BE, QU).
    pub(crate) explorer: Option<Explorer>,
}

impl ModelParts {
    /// A run's fresh ensemble (from its MODEL_INIT stream) and the rest, for the algos that have
    /// one.
    pub(crate) fn new(
        config: &Config,
        replay: &ReplayBuffer,
        device: Device,
    ) -> Result<Option<Self>, TrainError> {
        if !config.algo.uses_model() {
            return Ok(None);
        }
        let ensemble = Ensemble::new(
            replay.obs_dim(),
            replay.action_dim(),
            &config.world_model(),
            &mut nn::rng(config.seed, stream::MODEL_INIT),
            device,
        )?;
        let sampler = Sampler::stacked(replay, config.members, config.model_batch_size);
        let explorer = match config.algo.exploration() {
            Exploration::Policy => None,
            _ => Some(Explorer::new(config.selection_params(), &ensemble)?),
        };
        Ok(Some(Self {
            ensemble,
            sampler,
            explorer,
        }))
    }

    /// The explorer, once the ensemble has had a gradient step (before, it knows nothing).
    fn ready_explorer(&mut self) -> Option<(&mut Explorer, &Ensemble)> {
        let ensemble = &self.ensemble;
        self.explorer
            .as_mut()
            .filter(|_| ensemble.updates() > 0)
            .map(|explorer| (explorer, ensemble))
    }
}

/// An executed action in the policy's `[-1, 1]` (what the buffer stores) and in the task's units
/// (what the task steps with).
type Executed = (Vec<f32>, Vec<f32>);

/// Recent replay states a push to a controller in the loop is calibrated on.
const PUSH_CALIBRATION_STATES: usize = 1000;
/// Random steps whose states calibrate a controller's first weights file (before any data).
const PROBE_STATES: usize = 200;

/// Whether the normaliser is due a refresh after `step` (learning starts at `learning_starts`,
/// then every `normaliser_refresh_every` steps).
fn refresh_due(config: &Config, step: u64) -> bool {
    (step - config.learning_starts - 1).is_multiple_of(config.normaliser_refresh_every)
}

/// One seed: its config, task, data, random streams, world model and episode bookkeeping (its
/// agent is the trainer's).
struct Seat {
    config: Config,
    task: Task,
    action_map: ActionMap,
    replay: ReplayBuffer,
    sampler: Sampler,
    rng: Rng,
    select_rng: bex_core::Rng,
    model_rng: Rng,
    model: Option<ModelParts>,
    /// The current observation; `None` between episodes (the next step resets).
    obs: Option<Vec<f32>>,
    episode_return: f64,
    step: u64,
    episodes: u64,
    window: Window,
    /// The controller that explores instead of the float rule (`--explorer int8|pil|hil`).
    robot: Option<crate::robot::RobotSeat>,
}

impl Seat {
    /// A fresh seed of `config` and its agent, each initialised from the run's own streams.
    fn new(config: &Config, device: Device) -> Result<(Self, Sac), TrainError> {
        let task = tasks::make(&config.task)?;
        let info = task.info().clone();
        crate::budget::check(config, info.obs_dim, info.action_dim)?;
        let agent = Sac::new(
            info.obs_dim,
            info.action_dim,
            config,
            &mut nn::rng(config.seed, stream::INIT),
            device,
        );
        // A run never holds more than `steps` transitions: a smaller buffer is the same buffer.
        let capacity = config.buffer_size.min(config.steps as usize);
        let replay = ReplayBuffer::new(capacity, info.obs_dim, info.action_dim, device);
        let seat = Self {
            sampler: Sampler::new(&replay, config.batch_size),
            model: ModelParts::new(config, &replay, device)?,
            config: config.clone(),
            task,
            action_map: eval::action_map(&info),
            replay,
            rng: nn::rng(config.seed, stream::TRAIN),
            select_rng: bex_core::Rng::new(config.seed ^ stream::SELECT),
            model_rng: nn::rng(config.seed, stream::MODEL),
            obs: None,
            episode_return: 0.0,
            step: 0,
            episodes: 0,
            window: Window::default(),
            robot: None,
        };
        Ok((seat, agent))
    }

    /// Steps 1-3 of the loop for this seed: act, step the task in its own units, store. Returns
    /// whether the episode ended, and s'.
    fn act(&mut self, policy: &dyn Policy) -> Result<(bool, Vec<f32>), TrainError> {
        let obs = match self.obs.take() {
            Some(obs) => obs,
            None => {
                if let Some(robot) = self.robot.as_mut() {
                    robot.episode_started();
                }
                f32s(&self.task.reset(Some(self.rng.next_u64())))
            }
        };

        // 1. Act: uniform random actions until learning starts, then the exploration rule (the
        //    controller's choice, in its own units, when one explores).
        let (action, env_action) = if self.step < self.config.learning_starts {
            let action: Vec<f32> = (0..self.replay.action_dim())
                .map(|_| self.rng.random_range(-1.0f32..1.0))
                .collect();
            let env = self.action_map.to_env(&action);
            (action, env)
        } else if let Some(executed) = self.robot_explore(policy, &obs)? {
            executed
        } else {
            let action = self.explore(policy, &obs)?;
            let env = self.action_map.to_env(&action);
            (action, env)
        };

        // 2. Step the task in its own units.
        let step = self.task.step(&env_action)?;
        let next_obs = f32s(&step.obs);

        // 3. Store. Only termination cuts the bootstrap; a time-limit truncation is stored as a
        //    normal transition, so its target still bootstraps from s'.
        self.replay.push(
            &obs,
            &action,
            step.reward as f32,
            step.terminated,
            &next_obs,
        );
        self.step += 1;
        self.episode_return += step.reward;
        Ok((step.terminated || step.truncated, next_obs))
    }

    /// The exploration step, the one seam where a rule chooses the executed action for `obs`: a
    /// policy sample (SAC, MVE), or one of N candidates chosen by world-model uncertainty (BE:
    /// Gibbs draws, closest to the mean; QU: argmax of normalised min Q + beta u). An ensemble
    /// that has not had a gradient step yet (the first step after `learning_starts`) knows
    /// nothing, so that step takes a plain policy sample.
    fn explore(&mut self, policy: &dyn Policy, obs: &[f32]) -> Result<Vec<f32>, TrainError> {
        let (device, a) = (policy.device(), policy.action_dim());
        let Some((explorer, ensemble)) = self.model.as_mut().and_then(ModelParts::ready_explorer)
        else {
            let eps = nn::normal(&mut self.rng, 1, a, device);
            let action = tch::no_grad(|| {
                let (mu, log_std) = policy.gaussian(obs);
                sac::squash(&mu, &log_std, &eps).0
            });
            return Ok(nn::to_vec(&action));
        };
        let eps = nn::normal(&mut self.rng, self.config.candidates, a, device);
        let candidates = tch::no_grad(|| {
            let (mu, log_std) = policy.gaussian(obs);
            Candidates::around(&mu, &log_std, &eps)
        });
        let choice = choose(
            &self.config,
            explorer,
            ensemble,
            obs,
            &candidates,
            &mut self.select_rng,
            |pairs| policy.min_q(pairs),
        )?;
        self.window.add_choice(&choice);
        Ok(nn::to_vec(&candidates.actions.get(choice.index as i64)))
    }

    /// The exploration step when a controller explores (`None`: it does not, or its ensemble
    /// has not learned yet, and the float rule's first step runs): a push of fresh weights when
    /// due, then the controller's bounded choice, in the policy's units (stored) and its own
    /// (executed).
    fn robot_explore(
        &mut self,
        policy: &dyn Policy,
        obs: &[f32],
    ) -> Result<Option<Executed>, TrainError> {
        let (Some(robot), Some(model)) = (self.robot.as_mut(), self.model.as_ref()) else {
            return Ok(None);
        };
        if model.ensemble.updates() == 0 {
            return Ok(None);
        }
        if robot.push_due(self.step) {
            let start = Instant::now();
            let (actor, ensemble) = (policy.float_actor(), model.ensemble.export()?);
            let networks = float_networks(actor.clone(), ensemble.clone());
            let states = self.replay.recent_states(PUSH_CALIBRATION_STATES);
            let file = push_file(&self.config, actor, ensemble, states)?;
            robot.push(self.step, file, start.elapsed().as_secs_f64(), networks)?;
        }
        let select_rng = &mut self.select_rng;
        let next_state = || {
            let seed = (u64::from(select_rng.next_u32()) << 32) | u64::from(select_rng.next_u32());
            bex_core::Rng::new(seed).state()
        };
        let networks = || {
            Some(float_networks(
                policy.float_actor(),
                model.ensemble.export().ok()?,
            ))
        };
        let env = robot.explore(self.step, obs, next_state, networks)?;
        Ok(Some((robot.to_policy(&env), env)))
    }

    /// Sends the controller the next tick (of `next_obs`, unless the episode `ended`) ahead of
    /// learning, when its ensemble has learned and steps remain.
    fn prefetch(&mut self, ended: bool, next_obs: &[f32]) {
        let learned = self
            .model
            .as_ref()
            .is_some_and(|m| m.ensemble.updates() > 0);
        if let (Some(robot), false, true) = (self.robot.as_mut(), ended, learned)
            && self.step < self.config.steps
        {
            robot.prefetch(self.step, next_obs);
        }
    }

    /// Step 5: the episode's end (the next step resets), or its next observation.
    fn end_step(&mut self, ended: bool, next_obs: Vec<f32>) {
        if ended {
            self.episodes += 1;
            self.window
                .add_episode(std::mem::take(&mut self.episode_return));
        } else {
            self.obs = Some(next_obs);
        }
    }

    /// The normaliser refreshed from the replay buffer when learning starts and every
    /// `normaliser_refresh_every` steps after (with a world model).
    fn refresh_normaliser(&mut self) -> Result<(), TrainError> {
        if let Some(model) = self.model.as_mut()
            && refresh_due(&self.config, self.step)
        {
            model
                .ensemble
                .refresh_normaliser(&self.replay.states(), &self.replay.next_states())?;
        }
        Ok(())
    }

    /// The ensemble's gradient steps for this environment step, on its own.
    fn learn_model(&mut self) -> Result<(), TrainError> {
        self.refresh_normaliser()?;
        let Some(model) = self.model.as_mut() else {
            return Ok(());
        };
        for _ in 0..self.config.model_updates_per_step {
            let batch = model.sampler.sample(&self.replay, &mut self.rng);
            let stats = model.ensemble.update(
                &batch.obs,
                &batch.actions,
                &batch.rewards,
                &batch.next_obs,
            )?;
            self.window.add_model_update(stats.loss);
        }
        Ok(())
    }

    /// One SAC gradient step of this seed's own agent; with MVE the critic target is the value
    /// expansion through the model.
    fn learn_agent(&mut self, agent: &mut Sac) -> Result<Losses, TrainError> {
        let batch = self.sampler.sample(&self.replay, &mut self.rng);
        let model = match &self.model {
            Some(model) if self.config.algo.uses_value_expansion() => &model.ensemble,
            _ => return Ok(agent.update(&batch, &mut self.rng)),
        };
        let (mve, task, model_rng) = (self.config.mve(), &self.task, &mut self.model_rng);
        let expanded = |sac: &Sac, alpha: f64, rng: &mut Rng| {
            let real = RealTransitions {
                rewards: &batch.rewards,
                next_obs: &batch.next_obs,
                terminated: &batch.terminated,
                gamma: sac.gamma(),
                alpha,
            };
            let policy = |obs: &Tensor| {
                let eps = nn::normal(
                    rng,
                    obs.size()[0] as usize,
                    sac.actor.action_dim(),
                    sac.device(),
                );
                let sample = sac.actor.sample(obs, &eps);
                (sample.action, sample.log_prob)
            };
            let target_min_q = |obs: &Tensor, act: &Tensor| {
                sac.critics.target_min_q(&Tensor::cat(&[obs, act], -1))
            };
            let terminated =
                |obs: &Tensor| mve::terminated_batch(obs, |row| task.terminated_from_obs(row));
            mve::value_expansion_target(
                &mve,
                model,
                &real,
                policy,
                target_min_q,
                terminated,
                model_rng,
            )
            .map(|expansion| CriticTarget {
                real: expansion.target,
                imagined: expansion.imagined,
            })
        };
        Ok(agent.update_with_target(&batch, &mut self.rng, expanded)?)
    }

    /// The checkpoint state of this seed, whose agent's temperature and step counts are given.
    fn state(
        &self,
        temperature: &sac::Temperature,
        adam_steps: (i64, i64),
        book: &Book,
        metrics_bytes: u64,
    ) -> CheckpointState {
        CheckpointState {
            step: self.step,
            episodes: self.episodes,
            evaluations: book.evaluations,
            next_checkpoint: book.next_checkpoint,
            rng: self.rng.clone(),
            select_rng: self.select_rng.state(),
            model_rng: self.model_rng.clone(),
            temperature: temperature.clone(),
            adam_steps,
            replay_cursor: self.replay.cursor(),
            window: self.window.clone(),
            metrics_bytes,
            robot: self.robot.as_ref().map(|r| r.state().clone()),
        }
    }

    /// Puts back what [`Seat::state`] and the checkpoint's `replay` saved (not the agent's part).
    fn restore(&mut self, file: &CheckpointFile, state: &CheckpointState) -> Result<(), RunError> {
        self.replay
            .restore(&file.need("replay")?, state.replay_cursor)
            .map_err(|e| file.corrupt(e.to_string()))?;
        self.rng = state.rng.clone();
        self.select_rng = bex_core::Rng::from_state(state.select_rng).ok_or_else(|| {
            file.corrupt("select_rng: the all-zero state is not a generator state".into())
        })?;
        self.model_rng = state.model_rng.clone();
        self.step = state.step;
        self.episodes = state.episodes;
        self.window = state.window.clone();
        self.obs = None;
        self.episode_return = 0.0;
        Ok(())
    }
}

/// The float networks a checked tick compares the controller's choice with.
fn float_networks(
    actor: bex_core::export::FloatActor,
    exported: crate::world_model::ExportedEnsemble,
) -> crate::robot::FloatNetworks {
    crate::robot::FloatNetworks {
        actor,
        ensemble: exported.ensemble,
        obs_mean: exported.obs_mean,
        obs_std: exported.obs_std,
    }
}

/// The weights file a controller in the loop is pushed: the `bex export` path (its default
/// Gumbel sampler, the run's selection) on `actor` and `ensemble`, calibrated on `states` (the
/// recent replay observations, `K x D`).
fn push_file(
    config: &Config,
    actor: bex_core::export::FloatActor,
    ensemble: crate::world_model::ExportedEnsemble,
    states: Vec<f32>,
) -> Result<Vec<u8>, TrainError> {
    let parts = crate::export::Parts {
        task: config.task.clone(),
        actor,
        ensemble: Some(ensemble),
        states,
        selection: config.selection_params(),
    };
    crate::export::quantise(&parts, &parts.states, &Default::default())
        .map(|(bytes, _)| bytes)
        .map_err(|e| {
            crate::robot::RobotFailure::Unfit(format!("the push could not be exported: {e}")).into()
        })
}

/// The observations of [`PROBE_STATES`] uniform random steps on a task of `config`'s own (its
/// PROBE stream, so the training task and streams are untouched).
fn probe_states(config: &Config, info: &tasks::TaskInfo) -> Result<Vec<f32>, TrainError> {
    let mut task = tasks::make(&config.task)?;
    let mut rng = nn::rng(config.seed, stream::PROBE);
    let map = eval::action_map(info);
    let mut states = Vec::with_capacity(PROBE_STATES * info.obs_dim);
    let mut obs = f32s(&task.reset(Some(rng.next_u64())));
    for _ in 0..PROBE_STATES {
        states.extend_from_slice(&obs);
        let action: Vec<f32> = (0..info.action_dim)
            .map(|_| rng.random_range(-1.0f32..1.0))
            .collect();
        let step = task.step(&map.to_env(&action))?;
        obs = if step.terminated || step.truncated {
            f32s(&task.reset(Some(rng.next_u64())))
        } else {
            f32s(&step.obs)
        };
    }
    Ok(states)
}

/// One observation's candidates to the executed one (BE: Gibbs draws, closest to the mean; QU:
/// argmax of normalised min Q + beta u). `min_q` maps the `[N, D + A]` pairs to the critics'
/// min(Q1, Q2) `[N, 1]` (read by QU only).
fn choose(
    config: &Config,
    explorer: &mut Explorer,
    ensemble: &Ensemble,
    obs: &[f32],
    candidates: &Candidates,
    select_rng: &mut bex_core::Rng,
    min_q: impl FnOnce(&Tensor) -> Tensor,
) -> Result<Choice, TrainError> {
    let state = Tensor::from_slice(obs).to_device(ensemble.device());
    Ok(if config.algo.exploration() == Exploration::Bounded {
        explorer.bounded(
            ensemble,
            &state,
            &candidates.actions,
            &candidates.mean,
            &candidates.log_pi,
            select_rng,
        )?
    } else {
        let n = config.candidates as i64;
        let pairs = Tensor::cat(
            &[
                &state.view([1, -1]).expand([n, -1], false),
                &candidates.actions,
            ],
            -1,
        );
        let min_q = tch::no_grad(|| min_q(&pairs)).view(-1);
        explorer.q_uncertainty(
            ensemble,
            &state,
            &candidates.actions,
            &candidates.mean,
            &min_q,
            &config.qu(),
        )?
    })
}

/// The agents of a group of seeds and their data: the algorithm, with nothing on disk.
pub struct Trainer {
    seats: Vec<Seat>,
    /// Seed k's agent, updated with its single run's kernels.
    agents: Vec<Sac>,
}

impl Trainer {
    /// Fresh seeds of `configs` (equal but for the seed; [`train_seeds`] checks), each initialised
    /// exactly as its single run.
    pub fn new(configs: &[Config], device: Device) -> Result<Self, TrainError> {
        if configs.is_empty() {
            return Err(SeedsError::NoSeeds.into());
        }
        let (seats, agents) = configs
            .iter()
            .map(|config| Seat::new(config, device))
            .collect::<Result<Vec<_>, _>>()?
            .into_iter()
            .unzip();
        Ok(Self { seats, agents })
    }

    /// Puts a controller in the loop of every seed (`runs[k]` is seed k's directory): each
    /// starts on its fresh agent's weights (calibrated on random-action states of a task of its
    /// own), and the session is opened and the model checked now, before any step.
    pub fn attach_robots(
        &mut self,
        spec: &crate::robot::RobotSpec,
        runs: &[&std::path::Path],
        faults: &[crate::robot::Fault],
    ) -> Result<(), TrainError> {
        for ((seat, agent), run) in self.seats.iter_mut().zip(&self.agents).zip(runs) {
            let config = &seat.config;
            let Some(model) = seat
                .model
                .as_ref()
                .filter(|_| config.algo.exploration() == Exploration::Bounded)
            else {
                return Err(crate::robot::RobotFailure::Spec(format!(
                    "--explorer {} runs the bounded rule on the controller: it needs a BE algo (sac-be, sac-mve-be), not {}",
                    spec.explorer, config.algo
                ))
                .into());
            };
            let info = seat.task.info().clone();
            let states = probe_states(config, &info)?;
            let initial = push_file(
                config,
                agent.float_actor(),
                model.ensemble.export()?,
                states,
            )?;
            seat.robot = Some(crate::robot::RobotSeat::start(
                spec,
                &info,
                initial,
                run,
                faults.to_vec(),
            )?);
        }
        Ok(())
    }

    /// Environment steps taken by each seed (the seeds of a group step together).
    pub fn steps_taken(&self) -> u64 {
        self.seats[0].step
    }

    /// One environment step of every seed and the learning that follows it.
    pub fn step(&mut self) -> Result<(), TrainError> {
        // 1-3. Every seed acts, steps its task and stores.
        let mut ends = Vec::with_capacity(self.seats.len());
        for (seat, agent) in self.seats.iter_mut().zip(&self.agents) {
            ends.push(seat.act(agent)?);
        }

        // A controller in the loop computes its next tick while the host learns.
        for (seat, (ended, next_obs)) in self.seats.iter_mut().zip(&ends) {
            seat.prefetch(*ended, next_obs);
        }

        // 4. Learn once past learning_starts (SB3 trains when num_timesteps > learning_starts):
        //    the world models on their own bootstrap minibatches, then G SAC gradient steps.
        let config = &self.seats[0].config;
        if self.seats[0].step > config.learning_starts {
            let updates = config.updates_per_step;
            for seat in &mut self.seats {
                seat.learn_model()?;
            }
            for _ in 0..updates {
                for (seat, agent) in self.seats.iter_mut().zip(&mut self.agents) {
                    let losses = seat.learn_agent(agent)?;
                    if !losses.critic.is_finite() || !losses.actor.is_finite() {
                        return Err(TrainError::Diverged {
                            what: "loss",
                            step: seat.step,
                        });
                    }
                    seat.window.add_update(&losses);
                }
            }
        }

        // 5. Episode ends: the next step resets.
        for (seat, (ended, next_obs)) in self.seats.iter_mut().zip(ends) {
            seat.end_step(ended, next_obs);
        }
        Ok(())
    }

    /// Whether every seed sits between episodes (where checkpoints are exact).
    fn between_episodes(&self) -> bool {
        self.seats.iter().all(|s| s.obs.is_none())
    }

    /// Seed `k`'s actor (for evaluation).
    fn actor(&self, k: usize) -> &Actor {
        &self.agents[k].actor
    }

    /// Seed `k`'s checkpoint tensors in the single run's layout and order, its ensemble's own file
    /// written first; only valid between episodes.
    fn checkpoint(&self, k: usize, book: &Book) -> Result<Vec<(String, Tensor)>, TrainError> {
        let (seat, run) = (&self.seats[k], book.run);
        debug_assert!(seat.obs.is_none());
        if let Some(model) = &seat.model {
            model.ensemble.save(&run.model_checkpoint_path(seat.step))?;
        }
        let metrics_bytes = book
            .metrics
            .bytes_written()
            .map_err(|e| metrics_error(run, e))?;
        let agent = &self.agents[k];
        let state = seat.state(&agent.temperature, agent.adam_steps(), book, metrics_bytes);
        let mut tensors = agent.tensors();
        let json = serde_json::to_vec(&state).expect("checkpoint state serialises");
        tensors.push(("replay".into(), seat.replay.rows()));
        tensors.push(("state".into(), bytes_tensor(&json)));
        // The rows so far, so a resume can put back a damaged metrics.csv exactly.
        tensors.push(("metrics".into(), bytes_tensor(book.metrics.contents())));
        if let Some(live) = seat.robot.as_ref().and_then(|r| r.live()) {
            tensors.push(("robot_model".into(), bytes_tensor(live)));
        }
        Ok(tensors)
    }

    /// Restores seed `k` from a checkpoint a single run or a group wrote.
    fn restore(
        &mut self,
        k: usize,
        run: &RunDir,
        file: &CheckpointFile,
        state: &CheckpointState,
    ) -> Result<(), TrainError> {
        let get = |name: &str| file.get(name);
        let seat = &mut self.seats[k];
        self.agents[k]
            .load(&get, state.adam_steps)
            .map_err(|e| file.corrupt(e))?;
        self.agents[k].temperature = state.temperature.clone();
        seat.restore(file, state)?;
        if let (Some(robot), Some(saved)) = (seat.robot.as_mut(), &state.robot) {
            let live = match file.get("robot_model") {
                Some(t) => Some(
                    tensor_bytes(&t).map_err(|e| file.corrupt(format!("`robot_model`: {e}")))?,
                ),
                None => None,
            };
            robot.restore(saved.clone(), live)?;
        }
        if let Some(model) = seat.model.as_mut() {
            model
                .ensemble
                .load(&run.model_checkpoint_path(state.step))?;
        }
        Ok(())
    }
}

/// How `train` reports progress.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Progress {
    /// An indicatif bar with steps/s, ETA and the latest evaluation (one seed; several print
    /// lines).
    Bar,
    /// One line per evaluation on stderr (for logs).
    Lines,
    /// Nothing (tests).
    Silent,
}

/// Options of one training invocation.
#[derive(Clone, Debug)]
pub struct Options {
    pub device: Device,
    pub progress: Progress,
    /// Return after this many steps in this invocation without a final checkpoint, as a kill would.
    pub stop_after: Option<u64>,
    /// A controller explores instead of the float rule (`--explorer int8|pil|hil`). It changes
    /// the result, so a run keeps it in `explorer.toml` and a resume without it uses that.
    pub robot: Option<crate::robot::RobotSpec>,
    /// Faults to inject into the controller's session (tests only).
    pub faults: Vec<crate::robot::Fault>,
}

impl Options {
    /// The float explorer, no faults.
    pub fn new(device: Device, progress: Progress, stop_after: Option<u64>) -> Self {
        Self {
            device,
            progress,
            stop_after,
            robot: None,
            faults: Vec::new(),
        }
    }
}

/// How an invocation of [`train`] ended.
#[derive(Clone, Debug, PartialEq)]
pub enum Outcome {
    /// All steps done, `DONE` written; the last evaluation's mean return.
    Finished { step: u64, last_eval: Option<f64> },
    /// Stopped by `stop_after` or a stop request (`stop`) at this step; resume continues from the
    /// last checkpoint.
    Stopped { step: u64 },
    /// The run had finished before (nothing was done).
    AlreadyDone,
}

/// How `threads` CPU threads serve K seeds: `workers` groups of seeds, each trained as one loop
/// on its own thread, and `torch_threads` intra-op threads each (torch's thread pool is one per
/// process). The groups are what makes a second core pay: a seed's kernels are small matmuls,
/// which one more intra-op thread barely speeds up, while two groups on two cores run as two
/// processes would.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Workers {
    pub workers: usize,
    pub torch_threads: usize,
}

impl Workers {
    /// min(threads, K) groups, sharing the threads evenly (at least one each).
    pub fn new(threads: usize, seeds: usize) -> Self {
        let workers = threads.min(seeds).max(1);
        Self {
            workers,
            torch_threads: (threads / workers).max(1),
        }
    }
}

/// `items` split into `workers` contiguous groups, in order, their sizes differing by at most one
/// (the first groups the larger).
fn groups<T>(items: &[T], workers: usize) -> Vec<&[T]> {
    let n = items.len();
    let workers = workers.clamp(1, n.max(1));
    let mut rest = items;
    (0..workers)
        .map(|w| {
            let (group, tail) = rest.split_at(n / workers + usize::from(w < n % workers));
            rest = tail;
            group
        })
        .collect()
}

/// Trains the run in `run` (fresh or resumed from its last checkpoint) to `config.steps`.
pub fn train(run: &RunDir, options: &Options) -> Result<Outcome, TrainError> {
    let mut outcomes = train_seeds(std::slice::from_ref(run), options, 1)?;
    Ok(outcomes.pop().expect("one outcome per run"))
}

/// Trains `runs` (one per seed, configs equal but for the seed; fresh or resumed from checkpoints
/// at one step) to their `steps`, the seeds split into `workers` groups ([`Workers`]) that train
/// on their own threads. The caller sets torch's intra-op threads. A group that fails stops the
/// others at their next episode ends, with a checkpoint, as a signal does; the first error is
/// returned.
pub fn train_seeds(
    runs: &[RunDir],
    options: &Options,
    workers: usize,
) -> Result<Vec<Outcome>, TrainError> {
    let configs = configs(runs)?;
    let done: Vec<bool> = runs.iter().map(RunDir::is_done).collect();
    if done.iter().all(|&d| d) {
        return Ok(vec![Outcome::AlreadyDone; runs.len()]);
    }
    if done.iter().any(|&d| d) {
        let which: Vec<String> = runs
            .iter()
            .zip(&done)
            .map(|(r, d)| {
                let state = if *d { "done" } else { "not" };
                format!("{}: {state}", r.path().display())
            })
            .collect();
        return Err(SeedsError::PartlyDone(which.join(", ")).into());
    }
    let failed = AtomicBool::new(false);
    let pairs: Vec<(&RunDir, Config)> = runs.iter().zip(configs).collect();
    let named = runs.len() > 1;
    let outcomes = in_groups(&pairs, workers, |group| {
        let outcome = train_group(group, options, named, &failed);
        if outcome.is_err() {
            failed.store(true, Ordering::SeqCst);
        }
        outcome
    })?;
    Ok(outcomes.into_iter().flatten().collect())
}

/// `f` on each group of `items`, each on its own thread (one group: on this one); the groups'
/// results in order, or the first group's error.
fn in_groups<I: Sync, T: Send>(
    items: &[I],
    workers: usize,
    f: impl Fn(&[I]) -> Result<T, TrainError> + Sync,
) -> Result<Vec<T>, TrainError> {
    let groups = groups(items, workers);
    if groups.len() == 1 {
        return Ok(vec![f(groups[0])?]);
    }
    std::thread::scope(|scope| {
        let handles: Vec<_> = groups
            .into_iter()
            .map(|group| scope.spawn(|| f(group)))
            .collect();
        join_all(handles)
    })
    .into_iter()
    .collect()
}

/// Every thread's result in order; a thread's panic goes on in this one.
fn join_all<T>(handles: Vec<std::thread::ScopedJoinHandle<'_, T>>) -> Vec<T> {
    handles
        .into_iter()
        .map(|h| {
            h.join()
                .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
        })
        .collect()
}

/// One group's seeds as one loop, to their `steps` (or until a stop, `stop_after`, or another
/// group's failure); `named`: progress lines say which seed they are about.
fn train_group(
    runs: &[(&RunDir, Config)],
    options: &Options,
    named: bool,
    failed: &AtomicBool,
) -> Result<Vec<Outcome>, TrainError> {
    let mut session = Session::open(runs, options, named)?;
    let (steps, started_at) = (runs[0].1.steps, session.trainer.steps_taken());
    let stopped = |session: &Session| {
        let step = session.trainer.steps_taken();
        vec![Outcome::Stopped { step }; session.books.len()]
    };
    while session.trainer.steps_taken() < steps {
        let step = session.trainer.steps_taken();
        if options.stop_after.is_some_and(|n| step - started_at >= n) {
            session.bar.abandon();
            return Ok(stopped(&session));
        }
        // A stop request (SIGTERM, SIGUSR1; see `stop`), or another group's failure, ends the
        // invocation once every seed sits at an episode end, each with a checkpoint there, so
        // nothing since the last one is lost.
        let stop = crate::stop::requested() || failed.load(Ordering::SeqCst);
        if stop && session.trainer.between_episodes() {
            if step > started_at {
                for k in 0..session.books.len() {
                    session.save_checkpoint(k)?;
                }
            }
            session.bar.abandon();
            return Ok(stopped(&session));
        }
        session.trainer.step()?;
        session.bar.inc(1);
        for k in 0..session.books.len() {
            session.evaluate_if_due(k)?;
            session.checkpoint_if_due(k)?;
        }
    }
    session.finish()
}

/// Wall seconds and `cpu_clock` time that `steps` environment steps of every seed of `configs`
/// take after `warmup` steps (`bex bench train`): the loop of [`train_seeds`] without its
/// evaluations and checkpoints, in `workers` groups timed together (from when every group has
/// warmed up to when the last finishes).
pub fn time_steps(
    configs: &[Config],
    device: Device,
    workers: usize,
    warmup: u64,
    steps: u64,
    cpu_clock: impl Fn() -> Duration + Sync,
) -> Result<(f64, Duration), TrainError> {
    let groups = groups(configs, workers);
    // Every group and this thread meet twice: warmed up (the clock starts), then done.
    let (warmed, done) = (
        Barrier::new(groups.len() + 1),
        Barrier::new(groups.len() + 1),
    );
    let timed = |configs: &[Config]| -> Result<(), TrainError> {
        let opened = Trainer::new(configs, device).and_then(|mut trainer| {
            (0..warmup).try_for_each(|_| trainer.step())?;
            Ok(trainer)
        });
        warmed.wait();
        let result = opened.and_then(|mut trainer| (0..steps).try_for_each(|_| trainer.step()));
        done.wait();
        result
    };
    let (results, elapsed) = std::thread::scope(|scope| {
        let handles: Vec<_> = groups
            .into_iter()
            .map(|group| scope.spawn(|| timed(group)))
            .collect();
        warmed.wait();
        let (wall, cpu) = (Instant::now(), cpu_clock());
        done.wait();
        let elapsed = (wall.elapsed().as_secs_f64(), cpu_clock() - cpu);
        (join_all(handles), elapsed)
    });
    results.into_iter().collect::<Result<Vec<()>, _>>()?;
    Ok(elapsed)
}

/// The runs' configs, equal but for the seed.
fn configs(runs: &[RunDir]) -> Result<Vec<Config>, TrainError> {
    let configs = runs
        .iter()
        .map(RunDir::config)
        .collect::<Result<Vec<_>, _>>()?;
    let Some(first) = configs.first() else {
        return Err(SeedsError::NoSeeds.into());
    };
    for c in &configs[1..] {
        let differences = c.differences(&Config {
            seed: c.seed,
            ..first.clone()
        });
        if !differences.is_empty() {
            return Err(SeedsError::Configs(differences.join("; ")).into());
        }
    }
    Ok(configs)
}

/// One seed's run on disk in an invocation: its directory, metrics file, evaluation task and
/// counters.
struct Book<'a> {
    run: &'a RunDir,
    metrics: MetricsWriter,
    eval_task: Task,
    /// Evaluations written so far (they seed the evaluation episodes).
    evaluations: u64,
    next_checkpoint: u64,
    last_eval: Option<f64>,
    /// Start of the current metrics window, for its steps/s.
    window_start: (Instant, u64),
}

/// One invocation of a group: the trainer and the runs' files around it.
struct Session<'a> {
    trainer: Trainer,
    books: Vec<Book<'a>>,
    progress: Progress,
    bar: indicatif::ProgressBar,
    /// Whether progress lines start with the seed (`--seeds`).
    named: bool,
}

impl<'a> Session<'a> {
    /// A fresh trainer, every seed restored from its run's latest checkpoint when the runs have
    /// them (all at one step), and each metrics file cut back to what its checkpoint had seen.
    fn open(
        runs: &[(&'a RunDir, Config)],
        options: &Options,
        named: bool,
    ) -> Result<Self, TrainError> {
        let configs: Vec<Config> = runs.iter().map(|(_, c)| c.clone()).collect();
        let mut trainer = Trainer::new(&configs, options.device)?;
        let robot = robot_spec(runs, options)?;
        if let Some(spec) = &robot {
            let dirs: Vec<&std::path::Path> = runs.iter().map(|(run, _)| run.path()).collect();
            trainer.attach_robots(spec, &dirs, &options.faults)?;
        }
        let mut kept = Vec::with_capacity(runs.len());
        let mut steps = Vec::with_capacity(runs.len());
        for (k, (run, config)) in runs.iter().enumerate() {
            let Some(path) = run.latest_checkpoint()? else {
                kept.push((None, None, 0, config.checkpoint_every));
                steps.push(None);
                continue;
            };
            let file = CheckpointFile::read(&path, options.device)?;
            let state = CheckpointState::decode(&file)?;
            trainer.restore(k, run, &file, &state)?;
            let model_steps = trainer.seats[k]
                .model
                .as_ref()
                .map_or(0, |m| m.ensemble.updates());
            steps.push(Some((state.step, state.adam_steps, model_steps)));
            let saved = saved_metrics_rows(&file, state.metrics_bytes)?;
            kept.push((
                Some(state.metrics_bytes),
                saved,
                state.evaluations,
                state.next_checkpoint,
            ));
        }
        if steps.windows(2).any(|w| w[0] != w[1]) {
            let listed: Vec<String> = runs
                .iter()
                .zip(&steps)
                .map(|((run, _), step)| match step {
                    Some((step, ..)) => format!("{}: {step}", run.path().display()),
                    None => format!("{}: none", run.path().display()),
                })
                .collect();
            return Err(SeedsError::Misaligned(listed.join(", ")).into());
        }
        let mut books = Vec::with_capacity(runs.len());
        for ((run, config), (keep, saved, evaluations, next_checkpoint)) in runs.iter().zip(kept) {
            let step = trainer.steps_taken();
            books.push(Book {
                metrics: open_metrics(run, keep, saved, options.progress, robot.is_some())?,
                eval_task: tasks::make(&config.task)?,
                evaluations,
                next_checkpoint,
                last_eval: None,
                window_start: (Instant::now(), step),
                run,
            });
            record_machine(run, step, options)?;
        }
        let progress = match options.progress {
            Progress::Bar if named => Progress::Lines,
            progress => progress,
        };
        let bar = progress_bar(progress, &runs[0].1, trainer.steps_taken());
        Ok(Self {
            trainer,
            books,
            progress,
            bar,
            named,
        })
    }

    /// Every `eval_every` steps: seed `k`'s deterministic episodes, and one row of its
    /// `metrics.csv` closing the training window.
    fn evaluate_if_due(&mut self, k: usize) -> Result<(), TrainError> {
        let config = &self.trainer.seats[k].config;
        let (step, seed) = (self.trainer.seats[k].step, config.seed);
        if !step.is_multiple_of(config.eval_every) {
            return Ok(());
        }
        let episodes = config.eval_episodes;
        let book = &mut self.books[k];
        let (since, from_step) = book.window_start;
        let steps_per_s = (step - from_step) as f64 / since.elapsed().as_secs_f64();
        let returns = eval::evaluate(
            self.trainer.actor(k),
            &mut book.eval_task,
            episodes,
            eval::eval_seed(seed, book.evaluations),
        )?;
        let seat = &mut self.trainer.seats[k];
        let mut row = seat.window.take(step, &returns, steps_per_s);
        row.robot = seat.robot.as_mut().map(|r| r.take_columns());
        book.metrics
            .write(&row)
            .map_err(|e| metrics_error(book.run, e))?;
        book.evaluations += 1;
        book.last_eval = Some(row.eval_return_mean);
        let prefix = self.named.then(|| format!("s{seed} "));
        report(&self.bar, self.progress, prefix.as_deref(), &row);
        self.books[k].window_start = (Instant::now(), step);
        Ok(())
    }

    /// A checkpoint of seed `k` at its first episode end after every `checkpoint_every` steps,
    /// and at the end.
    fn checkpoint_if_due(&mut self, k: usize) -> Result<(), TrainError> {
        let seat = &self.trainer.seats[k];
        let finished = seat.step == seat.config.steps;
        if seat.obs.is_none() && (seat.step >= self.books[k].next_checkpoint || finished) {
            let every = seat.config.checkpoint_every;
            self.books[k].next_checkpoint = (seat.step / every + 1) * every;
            self.save_checkpoint(k)?;
        }
        Ok(())
    }

    fn save_checkpoint(&mut self, k: usize) -> Result<(), TrainError> {
        let book = &self.books[k];
        let tensors = self.trainer.checkpoint(k, book)?;
        book.run
            .save_checkpoint(self.trainer.seats[k].step, &tensors)?;
        Ok(())
    }

    /// All steps done: each seed's final checkpoint (if its last step fell inside an episode, it
    /// marks the episode as ended there), then its `DONE`.
    fn finish(mut self) -> Result<Vec<Outcome>, TrainError> {
        let mut outcomes = Vec::with_capacity(self.books.len());
        for k in 0..self.books.len() {
            if self.trainer.seats[k].obs.take().is_some() {
                self.save_checkpoint(k)?;
            }
            self.books[k].run.mark_done()?;
            outcomes.push(Outcome::Finished {
                step: self.trainer.seats[k].step,
                last_eval: self.books[k].last_eval,
            });
        }
        self.bar.finish();
        Ok(outcomes)
    }
}

/// The runs' controller explorer: the one in their `explorer.toml`, or the one `options` gives
/// (then saved there); both given must agree, and a run started with the float explorer keeps it.
fn robot_spec(
    runs: &[(&RunDir, Config)],
    options: &Options,
) -> Result<Option<crate::robot::RobotSpec>, TrainError> {
    use crate::robot::{RobotFailure, RobotSpec};
    let mut spec = None;
    for (run, _) in runs {
        let saved = RobotSpec::load(run.path())?;
        let chosen = match (saved, &options.robot) {
            (Some(saved), Some(given)) if !saved.same_run(given) => {
                return Err(RobotFailure::Spec(format!(
                    "{}: the explorer flags differ from the run's {} ({saved:?}); resume with the                      same flags, or with none",
                    run.path().display(),
                    crate::robot::SPEC_FILE
                ))
                .into());
            }
            // The same run on another port (or line rate, or timeout): saved for the next resume.
            (Some(saved), Some(given)) => {
                if saved != *given {
                    given.save(run.path()).map_err(|e| {
                        RobotFailure::Spec(format!("{}: {e}", run.path().display()))
                    })?;
                }
                Some(given.clone())
            }
            (Some(saved), None) => Some(saved),
            (None, Some(given)) => {
                if run.latest_checkpoint()?.is_some() {
                    return Err(RobotFailure::Spec(format!(
                        "{} was started with the float explorer; a controller cannot take over a run",
                        run.path().display()
                    ))
                    .into());
                }
                given
                    .save(run.path())
                    .map_err(|e| RobotFailure::Spec(format!("{}: {e}", run.path().display())))?;
                Some(given.clone())
            }
            (None, None) => None,
        };
        spec = chosen;
    }
    Ok(spec)
}

/// The copy of `metrics.csv` a checkpoint carries (checkpoints written before it carried one
/// have none; their runs resume only onto an intact file).
fn saved_metrics_rows(file: &CheckpointFile, len: u64) -> Result<Option<Vec<u8>>, TrainError> {
    let Some(tensor) = file.get("metrics") else {
        return Ok(None);
    };
    let rows = tensor_bytes(&tensor).map_err(|e| file.corrupt(format!("`metrics`: {e}")))?;
    if rows.len() as u64 != len {
        return Err(file
            .corrupt(format!(
                "`metrics` holds {} bytes, the state says {len}",
                rows.len()
            ))
            .into());
    }
    Ok(Some(rows))
}

/// `metrics.csv` opened for appending, holding exactly the rows the checkpoint had seen.
fn open_metrics(
    run: &RunDir,
    keep_bytes: Option<u64>,
    saved: Option<Vec<u8>>,
    progress: Progress,
    robot: bool,
) -> Result<MetricsWriter, TrainError> {
    let path = run.metrics_path();
    let writer = match saved {
        Some(rows) => {
            let (writer, rewritten) = MetricsWriter::restore_with(&path, &rows, robot)
                .map_err(|e| metrics_error(run, e))?;
            if rewritten && progress != Progress::Silent {
                eprintln!(
                    "{}: did not match the checkpoint; restored its rows from the checkpoint",
                    path.display()
                );
            }
            writer
        }
        None => {
            MetricsWriter::open_with(&path, keep_bytes, robot).map_err(|e| metrics_error(run, e))?
        }
    };
    Ok(writer)
}

/// Records in `machine.toml` that `run` trains from `step` on this machine, printing the warning
/// when its earlier steps ran on a machine that rounds differently ([`crate::machine`]); the
/// warning is printed in every progress mode, since it says that the run stops being
/// reproducible.
fn record_machine(run: &RunDir, step: u64, options: &Options) -> Result<(), TrainError> {
    let here = crate::machine::Machine::here(options.device);
    if let Some(warning) = crate::machine::record(run, step, &here)? {
        eprintln!("{}: {warning}", run.path().display());
    }
    Ok(())
}

fn metrics_error(run: &RunDir, source: std::io::Error) -> TrainError {
    TrainError::Run(RunError::Io {
        path: run.metrics_path(),
        source,
    })
}

fn progress_bar(progress: Progress, config: &Config, start: u64) -> indicatif::ProgressBar {
    if progress != Progress::Bar {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(config.steps).with_position(start);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{prefix} [{bar:30}] {human_pos}/{human_len} {per_sec} ETA {eta} {msg}",
        )
        .expect("the template is valid")
        .progress_chars("=> "),
    );
    bar.set_prefix(format!("{} {} s{}", config.task, config.algo, config.seed));
    bar.reset_eta();
    bar
}

fn report(bar: &indicatif::ProgressBar, progress: Progress, prefix: Option<&str>, row: &Row) {
    let line = format!(
        "{}step {} eval {:.1} ± {:.1}  ({:.0} steps/s)",
        prefix.unwrap_or(""),
        row.step,
        row.eval_return_mean,
        row.eval_return_std,
        row.steps_per_s
    );
    match progress {
        Progress::Bar => bar.set_message(format!("eval {:.1}", row.eval_return_mean)),
        Progress::Lines => eprintln!("{line}"),
        Progress::Silent => {}
    }
}

/// Raises glibc's malloc thresholds so the allocator keeps freed tensor buffers instead of
/// returning them to the OS and faulting fresh pages in on the next update (20-40% of an update
/// otherwise). Call once at start-up, before threads start.
pub fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; called before other threads allocate.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_ARENA_MAX, 2);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn threads_go_to_groups_of_seeds_first_then_to_torch() {
        let w = |threads, seeds| {
            let w = Workers::new(threads, seeds);
            (w.workers, w.torch_threads)
        };
        assert_eq!(w(1, 4), (1, 1));
        assert_eq!(w(2, 4), (2, 1));
        assert_eq!(w(2, 1), (1, 2));
        assert_eq!(w(8, 2), (2, 4));
        assert_eq!(w(3, 2), (2, 1));
    }

    #[test]
    fn groups_keep_the_seed_order_and_differ_by_at_most_one() {
        assert_eq!(groups(&[0, 1, 2, 3, 4], 2), [&[0, 1, 2][..], &[3, 4]]);
        assert_eq!(groups(&[0, 1, 2, 3], 4), [&[0][..], &[1], &[2], &[3]]);
        assert_eq!(groups(&[0, 1], 5), [&[0][..], &[1]]);
        assert_eq!(groups(&[0, 1, 2], 1), [&[0, 1, 2][..]]);
    }
}
