//! The training loop: act, step the task, store, learn; then the bookkeeping around it.
//!
//! [`Trainer::step`] is the algorithm, top to bottom like the paper's loop. [`train`] wraps it with
//! what a run on disk needs (evaluations into `metrics.csv`, checkpoints, progress, `DONE`) and
//! keeps those lines out of the algorithm. Checkpoints are taken at the first episode end after
//! every `checkpoint_every` steps: at an episode boundary the environment holds no state beyond the
//! next reset, which is seeded from the run's generator, so a resumed run continues exactly.
use std::time::Instant;

use rand::{Rng as _, RngCore};
use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};

use crate::config::{Config, Exploration};
use crate::eval::{self, ActionMap, f32s};
use crate::exploration::{Choice, ExplorationError, Explorer};
use crate::metrics::{MetricsWriter, Row, Window};
use crate::mve::{self, MveError, RealTransitions};
use crate::nn::{self, Rng};
use crate::replay::{ReplayBuffer, Sampler};
use crate::run::{CheckpointFile, RunDir, RunError, bytes_tensor, tensor_bytes};
use crate::sac::{Candidates, CriticTarget, Sac};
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
    Multi(#[from] crate::multi::MultiError),
    #[error("non-finite {what} at step {step}: training diverged")]
    Diverged { what: &'static str, step: u64 },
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
}

/// Everything that evolves during training apart from tensors; saved as JSON in each checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointState {
    /// Environment steps taken.
    pub step: u64,
    /// Episodes finished.
    pub episodes: u64,
    /// Evaluations written to `metrics.csv`.
    pub evaluations: u64,
    /// The step at or after which the next checkpoint is due.
    pub next_checkpoint: u64,
    /// The generator behind actions, noise, sampling and resets.
    pub rng: Rng,
    /// core-nostd's generator behind the Gibbs draws.
    pub select_rng: [u64; 2],
    /// The generator behind MVE's rollout members and sampled transitions.
    pub model_rng: Rng,
    pub temperature: crate::sac::Temperature,
    pub adam_steps: (i64, i64),
    pub replay_cursor: usize,
    /// Training metrics since the last row.
    pub window: Window,
    /// Length of `metrics.csv` when the checkpoint was taken.
    pub metrics_bytes: u64,
}

impl CheckpointState {
    pub fn decode(file: &CheckpointFile) -> Result<Self, RunError> {
        let bytes = tensor_bytes(&file.need("state")?).map_err(|e| file.corrupt(e))?;
        serde_json::from_slice(&bytes).map_err(|e| file.corrupt(format!("state: {e}")))
    }
}

/// What one environment step produced, for the bookkeeping.
pub struct StepOutcome {
    /// The finished episode's return, when this step ended one.
    pub episode_return: Option<f64>,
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
    pub(crate) fn ready_explorer(&mut self) -> Option<(&mut Explorer, &Ensemble)> {
        let ensemble = &self.ensemble;
        self.explorer
            .as_mut()
            .filter(|_| ensemble.updates() > 0)
            .map(|explorer| (explorer, ensemble))
    }

    /// Whether the normaliser is due a refresh after `step` (learning starts at `learning_starts`,
    /// then every `normaliser_refresh_every` steps).
    pub(crate) fn refresh_due(config: &Config, step: u64) -> bool {
        (step - config.learning_starts - 1).is_multiple_of(config.normaliser_refresh_every)
    }
}

/// One observation's candidates to the executed one (BE: Gibbs draws, closest to the mean; QU:
/// argmax of normalised min Q + beta u). `min_q` maps the `[N, D + A]` pairs to the critics'
/// min(Q1, Q2) `[N, 1]` (read by QU only).
pub(crate) fn choose(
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

/// The agent, its data and its environment.
pub struct Trainer {
    pub config: Config,
    pub agent: Sac,
    pub replay: ReplayBuffer,
    model: Option<ModelParts>,
    task: Task,
    action_map: ActionMap,
    sampler: Sampler,
    rng: Rng,
    select_rng: bex_core::Rng,
    model_rng: Rng,
    /// The current observation; `None` between episodes (the next step resets).
    obs: Option<Vec<f32>>,
    episode_return: f64,
    pub step: u64,
    pub episodes: u64,
    pub window: Window,
}

impl Trainer {
    pub fn new(config: &Config, device: Device) -> Result<Self, TrainError> {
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
        let sampler = Sampler::new(&replay, config.batch_size);
        let model = ModelParts::new(config, &replay, device)?;
        Ok(Self {
            config: config.clone(),
            agent,
            replay,
            model,
            task,
            action_map: eval::action_map(&info),
            sampler,
            rng: nn::rng(config.seed, stream::TRAIN),
            select_rng: bex_core::Rng::new(config.seed ^ stream::SELECT),
            model_rng: nn::rng(config.seed, stream::MODEL),
            obs: None,
            episode_return: 0.0,
            step: 0,
            episodes: 0,
            window: Window::default(),
        })
    }

    /// One environment step and the learning that follows it.
    pub fn step(&mut self) -> Result<StepOutcome, TrainError> {
        let config = &self.config;
        let obs = match self.obs.take() {
            Some(obs) => obs,
            None => f32s(&self.task.reset(Some(self.rng.next_u64()))),
        };

        // 1. Act: uniform random actions until learning starts, then the exploration rule.
        let action: Vec<f32> = if self.step < config.learning_starts {
            (0..self.replay.action_dim())
                .map(|_| self.rng.random_range(-1.0f32..1.0))
                .collect()
        } else {
            self.explore(&obs)?
        };

        // 2. Step the task in its own units.
        let step = self.task.step(&self.action_map.to_env(&action))?;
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

        // 4. Learn once past learning_starts (SB3 trains when num_timesteps > learning_starts):
        //    the world model on its own bootstrap minibatches, then G SAC gradient steps.
        if self.step > self.config.learning_starts {
            self.learn_model()?;
            for _ in 0..self.config.updates_per_step {
                let losses = self.learn_agent()?;
                if !losses.critic.is_finite() || !losses.actor.is_finite() {
                    return Err(TrainError::Diverged {
                        what: "loss",
                        step: self.step,
                    });
                }
                self.window.add_update(&losses);
            }
        }

        // 5. Episode end: the next step resets.
        let episode_return = if step.terminated || step.truncated {
            self.episodes += 1;
            self.window.add_episode(self.episode_return);
            Some(std::mem::take(&mut self.episode_return))
        } else {
            self.obs = Some(next_obs);
            None
        };
        Ok(StepOutcome { episode_return })
    }

    /// The training action for `obs`: a policy sample (SAC, MVE), or one of N candidates chosen by
    /// world-model uncertainty (BE: Gibbs draws, closest to the mean; QU: argmax of normalised
    /// min Q + beta u). An ensemble that has not had a gradient step yet (the first step after
    /// `learning_starts`) knows nothing, so that step takes a plain policy sample.
    fn explore(&mut self, obs: &[f32]) -> Result<Vec<f32>, TrainError> {
        let Some((explorer, ensemble)) = self.model.as_mut().and_then(ModelParts::ready_explorer)
        else {
            return Ok(self.agent.actor.act(obs, &mut self.rng));
        };
        let candidates = self
            .agent
            .actor
            .candidates(obs, self.config.candidates, &mut self.rng);
        let critics = &self.agent.critics;
        let choice = choose(
            &self.config,
            explorer,
            ensemble,
            obs,
            &candidates,
            &mut self.select_rng,
            |pairs| critics.min_q(pairs),
        )?;
        self.window.add_choice(&choice);
        Ok(nn::to_vec(&candidates.actions.get(choice.index as i64)))
    }

    /// The ensemble's gradient steps for this environment step, with its normaliser refreshed from
    /// the replay buffer when learning starts and every `normaliser_refresh_every` steps after.
    fn learn_model(&mut self) -> Result<(), TrainError> {
        let Some(model) = self.model.as_mut() else {
            return Ok(());
        };
        if ModelParts::refresh_due(&self.config, self.step) {
            model
                .ensemble
                .refresh_normaliser(&self.replay.states(), &self.replay.next_states())?;
        }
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

    /// One SAC gradient step; with MVE the critic target is the value expansion through the model.
    fn learn_agent(&mut self) -> Result<crate::sac::Losses, TrainError> {
        let batch = self.sampler.sample(&self.replay, &mut self.rng);
        let model = match &self.model {
            Some(model) if self.config.algo.uses_value_expansion() => &model.ensemble,
            _ => return Ok(self.agent.update(&batch, &mut self.rng)),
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
        Ok(self
            .agent
            .update_with_target(&batch, &mut self.rng, expanded)?)
    }

    /// Whether the trainer sits between episodes (where checkpoints are exact).
    pub fn between_episodes(&self) -> bool {
        self.obs.is_none()
    }

    /// Tensors and state of a checkpoint, the ensemble's own file written first; only valid
    /// between episodes.
    fn checkpoint(
        &self,
        run: &RunDir,
        evaluations: u64,
        next_checkpoint: u64,
        metrics_bytes: u64,
    ) -> Result<Vec<(String, Tensor)>, TrainError> {
        debug_assert!(self.between_episodes());
        if let Some(model) = &self.model {
            model.ensemble.save(&run.model_checkpoint_path(self.step))?;
        }
        let state = CheckpointState {
            step: self.step,
            episodes: self.episodes,
            evaluations,
            next_checkpoint,
            rng: self.rng.clone(),
            select_rng: self.select_rng.state(),
            model_rng: self.model_rng.clone(),
            temperature: self.agent.temperature.clone(),
            adam_steps: self.agent.adam_steps(),
            replay_cursor: self.replay.cursor(),
            window: self.window.clone(),
            metrics_bytes,
        };
        let json = serde_json::to_vec(&state).expect("checkpoint state serialises");
        let mut tensors = self.agent.tensors();
        tensors.push(("replay".into(), self.replay.rows()));
        tensors.push(("state".into(), bytes_tensor(&json)));
        Ok(tensors)
    }

    /// Restores a checkpoint written by [`Trainer::checkpoint`] into a freshly made trainer.
    fn restore(
        &mut self,
        run: &RunDir,
        file: &CheckpointFile,
    ) -> Result<CheckpointState, TrainError> {
        let state = CheckpointState::decode(file)?;
        let get = |name: &str| file.get(name);
        self.agent
            .load(&get, state.adam_steps)
            .map_err(|e| file.corrupt(e))?;
        self.agent.temperature = state.temperature.clone();
        self.replay
            .restore(&file.need("replay")?, state.replay_cursor)
            .map_err(|e| file.corrupt(e.to_string()))?;
        if let Some(model) = self.model.as_mut() {
            model
                .ensemble
                .load(&run.model_checkpoint_path(state.step))?;
        }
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
        Ok(state)
    }
}

/// How `train` reports progress.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Progress {
    /// An indicatif bar with steps/s, ETA and the latest evaluation.
    Bar,
    /// One line per evaluation on stderr (for logs).
    Lines,
    /// Nothing (tests).
    Silent,
}

/// Options of one training invocation that do not change the result.
#[derive(Clone, Copy, Debug)]
pub struct Options {
    pub device: Device,
    pub progress: Progress,
    /// Return after this many steps in this invocation without a final checkpoint, as a kill would.
    pub stop_after: Option<u64>,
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

/// Trains the run in `run` (fresh or resumed from its last checkpoint) to `config.steps`.
pub fn train(run: &RunDir, options: &Options) -> Result<Outcome, TrainError> {
    if run.is_done() {
        return Ok(Outcome::AlreadyDone);
    }
    let mut session = Session::open(run, options)?;
    let (steps, started_at) = (session.config.steps, session.trainer.step);
    while session.trainer.step < steps {
        if options
            .stop_after
            .is_some_and(|n| session.trainer.step - started_at >= n)
        {
            session.bar.abandon();
            return Ok(Outcome::Stopped {
                step: session.trainer.step,
            });
        }
        // A stop request (SIGTERM, SIGUSR1; see `stop`) ends the invocation at the next episode
        // end with a checkpoint there, so nothing since the last one is lost.
        if crate::stop::requested() && session.trainer.between_episodes() {
            if session.trainer.step > started_at {
                session.save_checkpoint()?;
            }
            session.bar.abandon();
            return Ok(Outcome::Stopped {
                step: session.trainer.step,
            });
        }
        session.trainer.step()?;
        session.bar.inc(1);
        session.evaluate_if_due()?;
        session.checkpoint_if_due()?;
    }
    session.finish()
}

/// One invocation of [`train`]: the trainer and the run's files around it.
struct Session<'a> {
    run: &'a RunDir,
    config: Config,
    trainer: Trainer,
    metrics: MetricsWriter,
    eval_task: Task,
    progress: Progress,
    bar: indicatif::ProgressBar,
    /// Evaluations written so far (they seed the evaluation episodes).
    evaluations: u64,
    next_checkpoint: u64,
    last_eval: Option<f64>,
    /// Start of the current metrics window, for its steps/s.
    window_start: (Instant, u64),
}

impl<'a> Session<'a> {
    /// A fresh trainer, restored from the run's latest checkpoint when it has one, and the metrics
    /// file cut back to what that checkpoint had seen.
    fn open(run: &'a RunDir, options: &Options) -> Result<Self, TrainError> {
        let config = run.config()?;
        let mut trainer = Trainer::new(&config, options.device)?;
        let (mut evaluations, mut next_checkpoint, mut metrics_bytes) =
            (0, config.checkpoint_every, None);
        let mut saved_metrics = None;
        if let Some(path) = run.latest_checkpoint()? {
            let file = CheckpointFile::read(&path, options.device)?;
            let state = trainer.restore(run, &file)?;
            evaluations = state.evaluations;
            next_checkpoint = state.next_checkpoint;
            metrics_bytes = Some(state.metrics_bytes);
            saved_metrics = saved_metrics_rows(&file, state.metrics_bytes)?;
        }
        let metrics = open_metrics(run, metrics_bytes, saved_metrics, options.progress)?;
        record_machine(run, trainer.step, options)?;
        let eval_task = tasks::make(&config.task)?;
        let bar = progress_bar(options.progress, &config, trainer.step);
        let window_start = (Instant::now(), trainer.step);
        Ok(Self {
            run,
            config,
            trainer,
            metrics,
            eval_task,
            progress: options.progress,
            bar,
            evaluations,
            next_checkpoint,
            last_eval: None,
            window_start,
        })
    }

    /// Every `eval_every` steps: deterministic episodes, and one row of `metrics.csv` closing the
    /// training window.
    fn evaluate_if_due(&mut self) -> Result<(), TrainError> {
        let step = self.trainer.step;
        if !step.is_multiple_of(self.config.eval_every) {
            return Ok(());
        }
        let (since, from_step) = self.window_start;
        let steps_per_s = (step - from_step) as f64 / since.elapsed().as_secs_f64();
        let seed = eval::eval_seed(self.config.seed, self.evaluations);
        let returns = eval::evaluate(
            &self.trainer.agent.actor,
            &mut self.eval_task,
            self.config.eval_episodes,
            seed,
        )?;
        let row = self.trainer.window.take(step, &returns, steps_per_s);
        self.metrics
            .write(&row)
            .map_err(|e| metrics_error(self.run, e))?;
        self.evaluations += 1;
        self.last_eval = Some(row.eval_return_mean);
        report(&self.bar, self.progress, &row);
        self.window_start = (Instant::now(), step);
        Ok(())
    }

    /// A checkpoint at the first episode end after every `checkpoint_every` steps, and at the end.
    fn checkpoint_if_due(&mut self) -> Result<(), TrainError> {
        let step = self.trainer.step;
        let finished = step == self.config.steps;
        if self.trainer.between_episodes() && (step >= self.next_checkpoint || finished) {
            let every = self.config.checkpoint_every;
            self.next_checkpoint = (step / every + 1) * every;
            self.save_checkpoint()?;
        }
        Ok(())
    }

    fn save_checkpoint(&mut self) -> Result<(), TrainError> {
        let metrics_bytes = self
            .metrics
            .bytes_written()
            .map_err(|e| metrics_error(self.run, e))?;
        let mut tensors = self.trainer.checkpoint(
            self.run,
            self.evaluations,
            self.next_checkpoint,
            metrics_bytes,
        )?;
        // The rows so far, so a resume can put back a damaged metrics.csv exactly.
        tensors.push(("metrics".into(), bytes_tensor(self.metrics.contents())));
        self.run.save_checkpoint(self.trainer.step, &tensors)?;
        Ok(())
    }

    /// All steps done: the final checkpoint (if the last step fell inside an episode, it marks
    /// the episode as ended there), then `DONE`.
    fn finish(mut self) -> Result<Outcome, TrainError> {
        if !self.trainer.between_episodes() {
            self.trainer.obs = None;
            self.save_checkpoint()?;
        }
        self.run.mark_done()?;
        self.bar.finish();
        Ok(Outcome::Finished {
            step: self.trainer.step,
            last_eval: self.last_eval,
        })
    }
}

/// The copy of `metrics.csv` a checkpoint carries (checkpoints written before it carried one
/// have none; their runs resume only onto an intact file).
pub(crate) fn saved_metrics_rows(
    file: &CheckpointFile,
    len: u64,
) -> Result<Option<Vec<u8>>, TrainError> {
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
pub(crate) fn open_metrics(
    run: &RunDir,
    keep_bytes: Option<u64>,
    saved: Option<Vec<u8>>,
    progress: Progress,
) -> Result<MetricsWriter, TrainError> {
    let path = run.metrics_path();
    let writer = match saved {
        Some(rows) => {
            let (writer, rewritten) =
                MetricsWriter::restore(&path, &rows).map_err(|e| metrics_error(run, e))?;
            if rewritten && progress != Progress::Silent {
                eprintln!(
                    "{}: did not match the checkpoint; restored its rows from the checkpoint",
                    path.display()
                );
            }
            writer
        }
        None => MetricsWriter::open(&path, keep_bytes).map_err(|e| metrics_error(run, e))?,
    };
    Ok(writer)
}

/// Records in `machine.toml` that `run` trains from `step` on this machine, printing the warning
/// when its earlier steps ran on a machine that rounds differently ([`crate::machine`]); the
/// warning is printed in every progress mode (the multi-seed CLI's own display is `Silent` here),
/// since it says that the run stops being reproducible.
pub(crate) fn record_machine(run: &RunDir, step: u64, options: &Options) -> Result<(), TrainError> {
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

fn report(bar: &indicatif::ProgressBar, progress: Progress, row: &Row) {
    let line = format!(
        "step {} eval {:.1} ± {:.1}  ({:.0} steps/s)",
        row.step, row.eval_return_mean, row.eval_return_std, row.steps_per_s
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
