//! Many seeds of one config in one process (`bex train --seeds 0,1,2,3`).
//!
//! K independent runs share nothing but their tensors' storage: the K actors are one stacked
//! network (weights `[K, out, in]`, one `baddbmm` per layer for all seeds), the 2K twin critics
//! another (`[2K, in, out]`, seed k owns members 2k and 2k + 1), and one Adam step updates every
//! seed's parameters (Adam is elementwise, so one optimiser over the union is K optimisers). With
//! a world model (`sac-be`, `sac-qu`) the K ensembles of M members are one stacked ensemble of
//! K M members (seed k owns members kM .. (k + 1)M; network and log-variance bounds each stacked
//! with their own Adam), trained in one step, each seed on its own bootstrap minibatches. Each
//! seed keeps its own task, replay buffer, random streams, temperature, normaliser, candidate
//! selection, metrics and run directory, and draws its random numbers in the order a single run
//! does, so its run directory is what `bex train --seed k` writes: the same `config.toml`,
//! `metrics.csv` rows, checkpoints (single-run layout, `model-*.pt` included; `bex train --resume`
//! of one seed continues it), `DONE`.
//!
//! Each seed's losses are computed on its own slices, so its gradient is its single run's; acting,
//! selection and evaluation use the seed's own weights with the single run's kernels (each seed's
//! single-run [`Ensemble`] holds its normaliser and a copy of its members, refreshed from the stack
//! after each environment step's model steps, and selects and writes `model-*.pt` with the single
//! run's code). Whether
//! the stacked matmuls round exactly as the single run's is up to the BLAS and the CPU (the test
//! `multi` checks seed k against a single run of seed k bit for bit for `sac`, `sac-be` and
//! `sac-qu` where they do, as with MKL on an Intel Xeon, and to rounding in the first training
//! window where they do not, as with MKL on an AMD EPYC; see the README).
//!
//! Threads go to groups of seeds first ([`Workers`]): with `--threads T`, min(T, K) groups, each
//! one such stack on its own thread with one torch thread, so a second core trains a second
//! group rather than half of every small matmul.
//!
//! Scope: the model-free critic targets (`sac`, `sac-be`, `sac-qu`; value expansion trains one
//! seed per process). A multi-seed resume needs every seed's latest checkpoint at the same step
//! (always true for tasks without termination, e.g. HalfCheetah and Swimmer); otherwise each run
//! resumes alone.
use std::sync::Barrier;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use rand::{Rng as _, RngCore};
use tch::{Device, Kind, Tensor};

use crate::config::{Algo, Config};
use crate::eval::{self, ActionMap, f32s};
use crate::metrics::{MetricsWriter, Window};
use crate::nn::{self, Adam, Params, Rng};
use crate::replay::{ReplayBuffer, Sampler};
use crate::run::{CheckpointFile, RunDir, RunError, bytes_tensor};
use crate::sac::{self, Actor, Candidates, Losses, Sac, Temperature};
use crate::tasks::{self, Task};
use crate::train::{
    self, CheckpointState, ModelParts, Options, Outcome, Progress, TrainError, stream,
};
#[cfg(doc)]
use crate::world_model::Ensemble;

/// Why seeds cannot train together, one sentence each.
#[derive(Debug, thiserror::Error)]
pub enum MultiError {
    #[error("--seeds trains `sac`, `sac-be` and `sac-qu`; train {0} one seed per process")]
    Algo(Algo),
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

/// Whether `--seeds` can train `algo` (the algos whose critic target is SAC's own).
pub fn supports(algo: Algo) -> bool {
    !algo.uses_value_expansion()
}

/// How the K seeds' slices sit in a stacked buffer: each leaf has leading dimension `group * K`,
/// seed k owning rows `group * k .. group * (k + 1)`; seed k's slices, flattened and concatenated
/// leaf by leaf, are its single-run buffer.
struct Layout {
    shapes: Vec<Vec<i64>>,
    group: i64,
}

impl Layout {
    fn views(&self, flat: &Tensor) -> Vec<Tensor> {
        let mut offset = 0;
        self.shapes
            .iter()
            .map(|shape| {
                let n: i64 = shape.iter().product();
                let view = flat.narrow(0, offset, n).view(shape.as_slice());
                offset += n;
                view
            })
            .collect()
    }

    /// Seed `k`'s single-run buffer (a copy).
    fn seed(&self, flat: &Tensor, k: usize) -> Tensor {
        let g = self.group;
        let parts: Vec<Tensor> = self
            .views(flat)
            .iter()
            .map(|v| v.narrow(0, g * k as i64, g).reshape([-1]))
            .collect();
        Tensor::cat(&parts, 0)
    }

    /// Overwrites seed `k`'s slices from its single-run buffer.
    fn set_seed(&self, flat: &Tensor, k: usize, single: &Tensor) -> Result<(), String> {
        let g = self.group;
        let views = self.views(flat);
        let expected: i64 =
            views.iter().map(|v| v.numel() as i64).sum::<i64>() / (self.shapes[0][0] / g);
        if single.size() != [expected] {
            return Err(format!(
                "expected [{expected}] values, found {:?}",
                single.size()
            ));
        }
        let mut offset = 0;
        tch::no_grad(|| {
            for v in &views {
                let mut slice = v.narrow(0, g * k as i64, g);
                let n = slice.numel() as i64;
                slice.copy_(&single.narrow(0, offset, n).view(slice.size().as_slice()));
                offset += n;
            }
        });
        Ok(())
    }
}

/// One stacked network with its optimiser.
struct Stacked {
    params: Params,
    layout: Layout,
    adam: Adam,
}

impl Stacked {
    /// Stacks per-seed leaves: `leaf(k, i)` is seed k's leaf i, stacked along a new first axis
    /// (`group` = 0: actor leaves `[out, in]`, `[out]` become `[K, out, in]`, `[K, 1, out]`) or
    /// concatenated along the existing one (critic leaves `[2, ...]` become `[2K, ...]`).
    fn new(per_seed: &[&Params], concat: bool, lr: f64) -> Self {
        let leaves = per_seed[0].leaves().len();
        let mut shapes = Vec::with_capacity(leaves);
        let mut flat = Vec::with_capacity(leaves);
        for i in 0..leaves {
            let parts: Vec<Tensor> = per_seed
                .iter()
                .map(|p| {
                    let leaf = p.leaves()[i].detach();
                    match (concat, leaf.dim()) {
                        (true, _) => leaf,
                        (false, 1) => leaf.view([1, 1, -1]),
                        (false, _) => leaf.unsqueeze(0),
                    }
                })
                .collect();
            let stacked = Tensor::cat(&parts, 0);
            shapes.push(stacked.size());
            flat.push(stacked.reshape([-1]));
        }
        let params = Params::from_flat(Tensor::cat(&flat, 0), shapes.clone());
        let adam = Adam::new(&params, lr);
        let group = if concat {
            per_seed[0].leaves()[0].size()[0]
        } else {
            1
        };
        Self {
            params,
            layout: Layout { shapes, group },
            adam,
        }
    }

    /// Writes seed `k`'s values (and with `moments` its Adam moments) into a single run's `params`
    /// and `adam`, and the shared step count.
    fn copy_out(&self, k: usize, params: &mut Params, adam: &mut Adam, moments: bool) {
        params
            .load(&self.layout.seed(self.params.flat(), k))
            .expect("a seed's slices have the single run's length");
        let (m, v, steps) = self.adam.state();
        if moments {
            adam.load_state(&self.layout.seed(&m, k), &self.layout.seed(&v, k), steps)
                .expect("a seed's moments have the single run's length");
        } else {
            adam.set_steps(steps);
        }
    }

    /// Overwrites seed `k`'s values and Adam moments from a single run's.
    fn copy_in(&self, k: usize, params: &Params, adam: &Adam) -> Result<(), String> {
        let (m, v, _) = self.adam.state();
        let (single_m, single_v, _) = adam.state();
        self.layout.set_seed(self.params.flat(), k, params.flat())?;
        self.layout.set_seed(&m, k, &single_m)?;
        self.layout.set_seed(&v, k, &single_v)
    }
}

/// `[K, B, in]` through the stacked actors, each layer `x W_k^T + b_k` as the single run's
/// `linear`, ReLU between layers.
fn actor_forward(actor: &Params, x: &Tensor) -> Tensor {
    let leaves = actor.leaves();
    let layers = leaves.len() / 2;
    let mut h = x.shallow_clone();
    for i in 0..layers {
        h = leaves[2 * i + 1].baddbmm(&h, &leaves[2 * i].transpose(1, 2), 1, 1);
        if i + 1 < layers {
            h = h.relu();
        }
    }
    h
}

/// `[K, B, F]` to `[2K, B, F]`: each seed's rows for both of its critics.
fn twice(x: &Tensor) -> Tensor {
    let s = x.size();
    x.unsqueeze(1)
        .expand([s[0], 2, s[1], s[2]], false)
        .reshape([2 * s[0], s[1], s[2]])
}

/// min(Q1, Q2) per seed: `[2K, B, 1]` to `[K, B, 1]`.
fn min_pair(q: &Tensor) -> Tensor {
    let s = q.size();
    q.view([s[0] / 2, 2, s[1], s[2]]).min_dim(1, false).0
}

/// One seed: its run, task, data, streams and bookkeeping (what `train::Session` and `Trainer`
/// hold for a single run, minus the networks).
struct Seat {
    config: Config,
    run: RunDir,
    task: Task,
    eval_task: Task,
    action_map: ActionMap,
    replay: ReplayBuffer,
    sampler: Sampler,
    rng: Rng,
    select_rng: bex_core::Rng,
    model_rng: Rng,
    /// The seed's world model as its single run holds it (the algos that have one).
    model: Option<ModelParts>,
    temperature: Temperature,
    obs: Option<Vec<f32>>,
    episode_return: f64,
    step: u64,
    episodes: u64,
    window: Window,
    /// Opened once the checkpoint (if any) says how much of the file to keep.
    metrics: Option<MetricsWriter>,
    evaluations: u64,
    next_checkpoint: u64,
    last_eval: Option<f64>,
    window_start: (Instant, u64),
}

/// K seeds of one config, trained together.
struct Multi {
    seats: Vec<Seat>,
    actor: Stacked,
    critic: Stacked,
    critic_target: Stacked,
    /// The seeds' ensembles' trained sets, each stacked (`Ensemble::trained_mut`'s order: the
    /// members' network, then the log-variance bounds); empty without a world model.
    models: Vec<Stacked>,
    /// M, the members of each seed's ensemble.
    members: i64,
    /// A single-run actor the evaluation and export copy one seed's weights into.
    scratch_actor: Actor,
    action_dim: usize,
    log_std: (f64, f64),
    gamma: f64,
    tau: f64,
    device: Device,
    /// `[K, B, width]`: seed k's minibatch rows in slice k.
    rows: Tensor,
    progress: Progress,
}

/// How `threads` CPU threads serve K seeds: `workers` groups of seeds, each trained as one stack
/// on its own thread, and `torch_threads` intra-op threads each (torch's thread pool is one per
/// process). The groups are what makes a second core pay: one stack's kernels are K independent
/// small matmuls (`baddbmm` does a batch of them, not a larger one), which one more intra-op
/// thread barely speeds up, while two groups on two cores run as two processes would.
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

/// Seeds `runs` split into `workers` contiguous groups, in order, their sizes differing by at
/// most one (the first groups the larger).
fn groups<T>(runs: Vec<T>, workers: usize) -> Vec<Vec<T>> {
    let n = runs.len();
    let workers = workers.clamp(1, n.max(1));
    let mut runs = runs.into_iter();
    (0..workers)
        .map(|w| {
            let size = n / workers + usize::from(w < n % workers);
            runs.by_ref().take(size).collect()
        })
        .collect()
}

/// Trains the runs in `runs` (one per seed, configs equal but for the seed; fresh or resumed from
/// checkpoints at one step) together to their `steps`, the seeds split into `workers` groups
/// ([`Workers`]) that train on their own threads. The caller sets torch's intra-op threads. A group
/// that fails stops the others at their next episode ends, with a checkpoint, as a signal does;
/// the first error is returned.
pub fn train_seeds(
    runs: Vec<RunDir>,
    options: &Options,
    workers: usize,
) -> Result<Vec<Outcome>, TrainError> {
    if runs.is_empty() {
        return Err(multi(MultiError::NoSeeds));
    }
    let done: Vec<bool> = runs.iter().map(RunDir::is_done).collect();
    if done.iter().all(|&d| d) {
        return Ok(vec![Outcome::AlreadyDone; runs.len()]);
    }
    if done.iter().any(|&d| d) {
        let which: Vec<String> = runs
            .iter()
            .zip(&done)
            .map(|(r, d)| {
                format!(
                    "{}: {}",
                    r.path().display(),
                    if *d { "done" } else { "not" }
                )
            })
            .collect();
        return Err(multi(MultiError::PartlyDone(which.join(", "))));
    }
    same_configs(&runs)?;
    let failed = AtomicBool::new(false);
    let outcomes = in_groups(runs, workers, |group| {
        let outcome = train_group(group, options, &failed);
        if outcome.is_err() {
            failed.store(true, Ordering::SeqCst);
        }
        outcome
    })?;
    Ok(outcomes.into_iter().flatten().collect())
}

/// `f` on each group of `runs`, each on its own thread (one group: on this one); the groups'
/// results in seed order, or the first group's error.
fn in_groups<T: Send>(
    runs: Vec<RunDir>,
    workers: usize,
    f: impl Fn(Vec<RunDir>) -> Result<T, TrainError> + Sync,
) -> Result<Vec<T>, TrainError> {
    let mut groups = groups(runs, workers);
    if groups.len() == 1 {
        return Ok(vec![f(groups.pop().expect("one group"))?]);
    }
    let results: Vec<Result<T, TrainError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = groups
            .into_iter()
            .map(|group| scope.spawn(|| f(group)))
            .collect();
        join_all(handles)
    });
    results.into_iter().collect()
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

/// One group's seeds as one stack, to their `steps` (or until a stop, `stop_after`, or another
/// group's failure).
fn train_group(
    runs: Vec<RunDir>,
    options: &Options,
    failed: &AtomicBool,
) -> Result<Vec<Outcome>, TrainError> {
    let mut m = Multi::open(runs, options)?;
    let steps = m.seats[0].config.steps;
    let started_at = m.seats[0].step;
    while m.seats[0].step < steps {
        if options
            .stop_after
            .is_some_and(|n| m.seats[0].step - started_at >= n)
        {
            return Ok(m
                .seats
                .iter()
                .map(|s| Outcome::Stopped { step: s.step })
                .collect());
        }
        // A stop request (see `stop`), or another group's failure, ends the invocation once every
        // seed sits at an episode end, each with a checkpoint there (as a single run does).
        let stop = crate::stop::requested() || failed.load(Ordering::SeqCst);
        if stop && m.seats.iter().all(|s| s.obs.is_none()) {
            if m.seats[0].step > started_at {
                for k in 0..m.seats.len() {
                    m.save_checkpoint(k)?;
                }
            }
            return Ok(m
                .seats
                .iter()
                .map(|s| Outcome::Stopped { step: s.step })
                .collect());
        }
        m.step()?;
        for k in 0..m.seats.len() {
            m.evaluate_if_due(k)?;
            m.checkpoint_if_due(k)?;
        }
    }
    m.finish()
}

/// Wall seconds and `cpu_clock` time that `steps` environment steps of every seed take after
/// `warmup` steps (`bex bench train --seeds`): `train_seeds`'s loop without its evaluations and
/// checkpoints, its groups timed together (from when every group has warmed up to when the last
/// finishes).
pub fn time_steps(
    runs: Vec<RunDir>,
    options: &Options,
    workers: usize,
    warmup: u64,
    steps: u64,
    cpu_clock: impl Fn() -> Duration + Sync,
) -> Result<(f64, Duration), TrainError> {
    if runs.is_empty() {
        return Err(multi(MultiError::NoSeeds));
    }
    same_configs(&runs)?;
    let n = workers.clamp(1, runs.len());
    // Every group and this thread meet twice: warmed up (the clock starts), then done.
    let (warmed, done) = (Barrier::new(n + 1), Barrier::new(n + 1));
    let start = std::sync::Mutex::new(None);
    let timed = |runs: Vec<RunDir>| -> Result<(), TrainError> {
        let opened = Multi::open(runs, options).and_then(|mut m| {
            for _ in 0..warmup {
                m.step()?;
            }
            Ok(m)
        });
        warmed.wait();
        let result = opened.and_then(|mut m| {
            for _ in 0..steps {
                m.step()?;
            }
            Ok(())
        });
        done.wait();
        result
    };
    let results: Vec<Result<(), TrainError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = groups(runs, n)
            .into_iter()
            .map(|group| scope.spawn(|| timed(group)))
            .collect();
        warmed.wait();
        *start.lock().expect("not poisoned") = Some((Instant::now(), cpu_clock()));
        done.wait();
        join_all(handles)
    });
    let (wall, cpu) = start
        .into_inner()
        .expect("not poisoned")
        .expect("set at the first meeting");
    let elapsed = (wall.elapsed().as_secs_f64(), cpu_clock() - cpu);
    results.into_iter().collect::<Result<Vec<()>, _>>()?;
    Ok(elapsed)
}

/// The runs' configs equal but for the seed, and an algo `--seeds` trains.
fn same_configs(runs: &[RunDir]) -> Result<(), TrainError> {
    let configs = runs
        .iter()
        .map(RunDir::config)
        .collect::<Result<Vec<_>, _>>()?;
    let first = &configs[0];
    if !supports(first.algo) {
        return Err(multi(MultiError::Algo(first.algo)));
    }
    for c in &configs[1..] {
        let differences: Vec<String> = c
            .differences(&Config {
                seed: c.seed,
                ..first.clone()
            })
            .into_iter()
            .collect();
        if !differences.is_empty() {
            return Err(multi(MultiError::Configs(differences.join("; "))));
        }
    }
    Ok(())
}

fn multi(e: MultiError) -> TrainError {
    TrainError::Multi(e)
}

impl Multi {
    /// One group of `train_seeds`' or `time_steps`' runs, whose configs they checked (across
    /// every group, with [`same_configs`]).
    fn open(runs: Vec<RunDir>, options: &Options) -> Result<Self, TrainError> {
        let device = options.device;
        let configs = runs
            .iter()
            .map(RunDir::config)
            .collect::<Result<Vec<_>, _>>()?;
        // Each seed's networks exactly as its single run initialises them, then stacked.
        let mut agents = Vec::with_capacity(runs.len());
        let mut seats = Vec::with_capacity(runs.len());
        for (run, config) in runs.into_iter().zip(configs) {
            let task = tasks::make(&config.task)?;
            let info = task.info().clone();
            let agent = Sac::new(
                info.obs_dim,
                info.action_dim,
                &config,
                &mut nn::rng(config.seed, stream::INIT),
                device,
            );
            let capacity = config.buffer_size.min(config.steps as usize);
            let replay = ReplayBuffer::new(capacity, info.obs_dim, info.action_dim, device);
            let sampler = Sampler::new(&replay, config.batch_size);
            let model = ModelParts::new(&config, &replay, device)?;
            seats.push(Seat {
                model,
                eval_task: tasks::make(&config.task)?,
                action_map: eval::action_map(&info),
                replay,
                sampler,
                rng: nn::rng(config.seed, stream::TRAIN),
                select_rng: bex_core::Rng::new(config.seed ^ stream::SELECT),
                model_rng: nn::rng(config.seed, stream::MODEL),
                temperature: agent.temperature.clone(),
                obs: None,
                episode_return: 0.0,
                step: 0,
                episodes: 0,
                window: Window::default(),
                metrics: None,
                evaluations: 0,
                next_checkpoint: config.checkpoint_every,
                last_eval: None,
                window_start: (Instant::now(), 0),
                task,
                run,
                config,
            });
            agents.push(agent);
        }
        let lr = seats[0].config.learning_rate;
        let actors: Vec<&Params> = agents.iter().map(|a| &a.actor.net.params).collect();
        let actor = Stacked::new(&actors, false, lr);
        let critics: Vec<&Params> = agents.iter().map(|a| &a.critics.online.params).collect();
        let critic = Stacked::new(&critics, true, lr);
        let targets: Vec<&Params> = agents.iter().map(|a| &a.critics.target.params).collect();
        let critic_target = Stacked::new(&targets, true, 0.0);
        critic_target.params.set_trainable(false);
        let (model_lr, members) = (
            seats[0].config.world_model().lr,
            seats[0].config.members as i64,
        );
        let mut ensembles: Vec<_> = seats
            .iter_mut()
            .filter_map(|s| s.model.as_mut())
            .map(|m| m.ensemble.trained_mut())
            .collect();
        let models: Vec<Stacked> = (0..ensembles.first().map_or(0, Vec::len))
            .map(|j| {
                let sets: Vec<&Params> = ensembles.iter_mut().map(|e| &*e[j].0).collect();
                Stacked::new(&sets, true, model_lr)
            })
            .collect();
        let first = &seats[0].config;
        let action_dim = agents[0].actor.action_dim();
        let width = 2 * agents[0].actor.obs_dim() + action_dim + 2;
        let k = seats.len() as i64;
        let rows = Tensor::zeros(
            [k, first.batch_size as i64, width as i64],
            (Kind::Float, device),
        );
        let scratch_actor = agents.pop().expect("at least one seed").actor;
        let mut m = Self {
            actor,
            critic,
            critic_target,
            models,
            members,
            scratch_actor,
            action_dim,
            log_std: (first.log_std_min, first.log_std_max),
            gamma: first.gamma,
            tau: first.tau,
            device,
            rows,
            progress: options.progress,
            seats,
        };
        let kept = m.restore_all(device)?;
        for (seat, (keep, saved)) in m.seats.iter_mut().zip(kept) {
            seat.metrics = Some(train::open_metrics(&seat.run, keep, saved, m.progress)?);
            train::record_machine(&seat.run, seat.step, options)?;
        }
        Ok(m)
    }

    /// Restores every seed from its latest checkpoint (all at one step), if any has one; returns
    /// how much of each metrics file the checkpoints had seen, and the rows they carry.
    #[allow(clippy::type_complexity)]
    fn restore_all(
        &mut self,
        device: Device,
    ) -> Result<Vec<(Option<u64>, Option<Vec<u8>>)>, TrainError> {
        let latest = self
            .seats
            .iter()
            .map(|s| s.run.latest_checkpoint())
            .collect::<Result<Vec<_>, _>>()?;
        if latest.iter().all(Option::is_none) {
            return Ok(vec![(None, None); self.seats.len()]);
        }
        let mut steps = Vec::new();
        let mut adam_steps = Vec::new();
        let mut kept = Vec::new();
        for (k, path) in latest.iter().enumerate() {
            let Some(path) = path else {
                steps.push(None);
                kept.push((None, None));
                continue;
            };
            let file = CheckpointFile::read(path, device)?;
            let state = CheckpointState::decode(&file)?;
            steps.push(Some(state.step));
            let saved = train::saved_metrics_rows(&file, state.metrics_bytes)?;
            kept.push((Some(state.metrics_bytes), saved));
            self.restore(k, &file, &state)?;
            let model_steps = self.seats[k]
                .model
                .as_ref()
                .map_or(0, |m| m.ensemble.updates());
            adam_steps.push((state.adam_steps, model_steps));
        }
        if steps.windows(2).any(|w| w[0] != w[1]) || adam_steps.windows(2).any(|w| w[0] != w[1]) {
            let listed: Vec<String> = self
                .seats
                .iter()
                .zip(&steps)
                .map(|(s, step)| match step {
                    Some(step) => format!("{}: {step}", s.run.path().display()),
                    None => format!("{}: none", s.run.path().display()),
                })
                .collect();
            return Err(multi(MultiError::Misaligned(listed.join(", "))));
        }
        // One optimiser step count for all seeds: aligned seeds have equal counts.
        let ((a, c), model_steps) = adam_steps[0];
        self.actor.adam.set_steps(a);
        self.critic.adam.set_steps(c);
        for stack in &mut self.models {
            stack.adam.set_steps(model_steps);
        }
        Ok(kept)
    }

    /// Seed `k` from a checkpoint a single run (or this trainer) wrote.
    fn restore(
        &mut self,
        k: usize,
        file: &CheckpointFile,
        state: &CheckpointState,
    ) -> Result<(), TrainError> {
        let corrupt = |e: String| file.corrupt(e);
        let put = |stack: &Stacked, flat: &Tensor, name: &str| -> Result<(), TrainError> {
            stack
                .layout
                .set_seed(flat, k, &file.need(name)?)
                .map_err(|e| corrupt(format!("`{name}`: {e}")))?;
            Ok(())
        };
        let (am, av, _) = self.actor.adam.state();
        let (cm, cv, _) = self.critic.adam.state();
        put(&self.actor, self.actor.params.flat(), "actor")?;
        put(&self.critic, self.critic.params.flat(), "critic")?;
        put(
            &self.critic_target,
            self.critic_target.params.flat(),
            "critic_target",
        )?;
        put(&self.actor, &am, "actor_adam_m")?;
        put(&self.actor, &av, "actor_adam_v")?;
        put(&self.critic, &cm, "critic_adam_m")?;
        put(&self.critic, &cv, "critic_adam_v")?;
        let seat = &mut self.seats[k];
        seat.temperature = state.temperature.clone();
        seat.replay
            .restore(&file.need("replay")?, state.replay_cursor)
            .map_err(|e| corrupt(e.to_string()))?;
        seat.rng = state.rng.clone();
        seat.select_rng = bex_core::Rng::from_state(state.select_rng).ok_or_else(|| {
            corrupt("select_rng: the all-zero state is not a generator state".into())
        })?;
        seat.model_rng = state.model_rng.clone();
        if let Some(model) = seat.model.as_mut() {
            model
                .ensemble
                .load(&seat.run.model_checkpoint_path(state.step))?;
            for (stack, (params, adam)) in self.models.iter().zip(model.ensemble.trained_mut()) {
                stack
                    .copy_in(k, params, adam)
                    .map_err(|e| file.corrupt(format!("world model: {e}")))?;
            }
        }
        seat.step = state.step;
        seat.episodes = state.episodes;
        seat.window = state.window.clone();
        seat.obs = None;
        seat.episode_return = 0.0;
        seat.evaluations = state.evaluations;
        seat.next_checkpoint = state.next_checkpoint;
        seat.window_start = (Instant::now(), state.step);
        Ok(())
    }

    /// One environment step of every seed, then (past learning_starts) G stacked gradient steps.
    fn step(&mut self) -> Result<(), TrainError> {
        let mut ends = Vec::with_capacity(self.seats.len());
        for k in 0..self.seats.len() {
            let obs = match self.seats[k].obs.take() {
                Some(obs) => obs,
                None => {
                    let seat = &mut self.seats[k];
                    f32s(&seat.task.reset(Some(seat.rng.next_u64())))
                }
            };
            let action: Vec<f32> = if self.seats[k].step < self.seats[k].config.learning_starts {
                let seat = &mut self.seats[k];
                (0..self.action_dim)
                    .map(|_| seat.rng.random_range(-1.0f32..1.0))
                    .collect()
            } else {
                self.explore(k, &obs)?
            };
            let seat = &mut self.seats[k];
            let step = seat.task.step(&seat.action_map.to_env(&action))?;
            let next_obs = f32s(&step.obs);
            seat.replay.push(
                &obs,
                &action,
                step.reward as f32,
                step.terminated,
                &next_obs,
            );
            seat.step += 1;
            seat.episode_return += step.reward;
            ends.push((step.terminated || step.truncated, next_obs));
        }
        let (step, config) = (self.seats[0].step, &self.seats[0].config);
        if step > config.learning_starts {
            let updates = config.updates_per_step;
            self.learn_models()?;
            for _ in 0..updates {
                let losses = self.update();
                for (seat, losses) in self.seats.iter_mut().zip(&losses) {
                    if !losses.critic.is_finite() || !losses.actor.is_finite() {
                        return Err(TrainError::Diverged {
                            what: "loss",
                            step: seat.step,
                        });
                    }
                    seat.window.add_update(losses);
                }
            }
        }
        for (seat, (ended, next_obs)) in self.seats.iter_mut().zip(ends) {
            if ended {
                seat.episodes += 1;
                seat.window.add_episode(seat.episode_return);
                seat.episode_return = 0.0;
            } else {
                seat.obs = Some(next_obs);
            }
        }
        Ok(())
    }

    /// Seed `k`'s training action for `obs` (`Trainer::explore`): a policy sample, or with a
    /// world model that has had a gradient step one of N candidates chosen by it.
    fn explore(&mut self, k: usize, obs: &[f32]) -> Result<Vec<f32>, TrainError> {
        let (device, action_dim, log_std) = (self.device, self.action_dim, self.log_std);
        let seat = &mut self.seats[k];
        let policy = || seed_gaussian(&self.actor.params, k, obs, device, action_dim, log_std);
        let Some((explorer, ensemble)) = seat.model.as_mut().and_then(ModelParts::ready_explorer)
        else {
            let eps = nn::normal(&mut seat.rng, 1, action_dim, device);
            let action = tch::no_grad(|| {
                let (mu, log_std) = policy();
                sac::squash(&mu, &log_std, &eps).0
            });
            return Ok(nn::to_vec(&action));
        };
        let eps = nn::normal(&mut seat.rng, seat.config.candidates, action_dim, device);
        let candidates = tch::no_grad(|| {
            let (mu, log_std) = policy();
            Candidates::around(&mu, &log_std, &eps)
        });
        // Seed k's twin critics, as `Critics::min_q` runs them.
        let critics = nn::members(self.critic.params.leaves(), 2 * k as i64, 2);
        let min_q = |pairs: &Tensor| {
            let s = pairs.size();
            nn::stacked_forward(&critics, &pairs.unsqueeze(0).expand([2, s[0], s[1]], false))
                .min_dim(0, false)
                .0
        };
        let choice = train::choose(
            &seat.config,
            explorer,
            ensemble,
            obs,
            &candidates,
            &mut seat.select_rng,
            min_q,
        )?;
        seat.window.add_choice(&choice);
        Ok(nn::to_vec(&candidates.actions.get(choice.index as i64)))
    }

    /// Every seed's ensemble steps for this environment step (`Trainer::learn_model`): the
    /// normalisers refreshed when due, then per step each seed's bootstrap minibatches through the
    /// one stacked ensemble, each seed's loss on its own members, one Adam step over all; then
    /// each seed's single-run ensemble refreshed from the stack (selection reads it next).
    fn learn_models(&mut self) -> Result<(), TrainError> {
        if self.models.is_empty() {
            return Ok(());
        }
        let config = &self.seats[0].config;
        let (step, updates) = (self.seats[0].step, config.model_updates_per_step);
        if ModelParts::refresh_due(config, step) {
            for seat in &mut self.seats {
                let model = seat.model.as_mut().expect("every seed has a world model");
                model
                    .ensemble
                    .refresh_normaliser(&seat.replay.states(), &seat.replay.next_states())?;
            }
        }
        let m = self.members;
        for _ in 0..updates {
            let mut pairs = Vec::with_capacity(self.seats.len());
            for seat in &mut self.seats {
                let model = seat.model.as_mut().expect("every seed has a world model");
                let batch = model.sampler.sample(&seat.replay, &mut seat.rng);
                pairs.push(model.ensemble.training_pair(
                    &batch.obs,
                    &batch.actions,
                    &batch.rewards,
                    &batch.next_obs,
                )?);
            }
            let inputs: Vec<&Tensor> = pairs.iter().map(|(inputs, _)| inputs).collect();
            let out = nn::stacked_forward(self.models[0].params.leaves(), &Tensor::cat(&inputs, 0));
            let mut losses = Vec::with_capacity(self.seats.len());
            for (k, (seat, (_, targets))) in self.seats.iter_mut().zip(&pairs).enumerate() {
                let first = k as i64 * m;
                let net = nn::members(self.models[0].params.leaves(), first, m);
                let bounds = self
                    .models
                    .get(1)
                    .map(|b| nn::members(b.params.leaves(), first, m));
                let model = seat.model.as_ref().expect("every seed has a world model");
                let (loss, stats) = model.ensemble.objective(
                    &out.narrow(0, first, m),
                    &net,
                    bounds.as_deref(),
                    targets,
                )?;
                seat.window.add_model_update(stats.loss);
                losses.push(loss);
            }
            nn::descend(
                &sum(&losses),
                self.models
                    .iter_mut()
                    .map(|s| (&mut s.params, &mut s.adam))
                    .collect(),
            );
        }
        for k in 0..self.seats.len() {
            self.mirror_model(k, false);
        }
        Ok(())
    }

    /// Seed `k`'s single-run ensemble set to its members in the stack (with `moments`, their Adam
    /// moments too, for its checkpoint file).
    fn mirror_model(&mut self, k: usize, moments: bool) {
        let Some(model) = self.seats[k].model.as_mut() else {
            return;
        };
        for (stack, (params, adam)) in self.models.iter().zip(model.ensemble.trained_mut()) {
            stack.copy_out(k, params, adam, moments);
        }
    }

    /// (mu, clamped log sigma) from the actor's output.
    fn gaussian(&self, out: &Tensor) -> (Tensor, Tensor) {
        gaussian(out, self.action_dim, self.log_std)
    }

    /// One gradient step of every seed, in `Sac::update_with_target`'s order, each seed's losses
    /// on its own slices.
    fn update(&mut self) -> Vec<Losses> {
        let kk = self.seats.len();
        let (b, a) = (self.seats[0].config.batch_size, self.action_dim);
        // Each seed's draws in its single run's order: minibatch, noise at s, noise at s'.
        let mut eps_pi = vec![0f32; kk * b * a];
        let mut eps_next = vec![0f32; kk * b * a];
        for (k, seat) in self.seats.iter_mut().enumerate() {
            seat.sampler
                .sample_into(&seat.replay, &mut seat.rng, &self.rows.get(k as i64));
            nn::fill_normal(&mut seat.rng, &mut eps_pi[k * b * a..][..b * a]);
            nn::fill_normal(&mut seat.rng, &mut eps_next[k * b * a..][..b * a]);
        }
        let shape = [kk as i64, b as i64, a as i64];
        let eps_pi = Tensor::from_slice(&eps_pi)
            .view(shape)
            .to_device(self.device);
        let eps_next = Tensor::from_slice(&eps_next)
            .view(shape)
            .to_device(self.device);
        let batch = self.seats[0].replay.split(&self.rows);

        // 1. Fresh actions at s.
        let (mu, log_std) = self.gaussian(&actor_forward(&self.actor.params, &batch.obs));
        let (pi_action, pi_log_prob) = sac::squash(&mu, &log_std, &eps_pi);

        // 2. Temperatures, each on its own seed's log-probabilities.
        let mut alphas = Vec::with_capacity(kk);
        let mut alpha_losses = Vec::with_capacity(kk);
        for (k, seat) in self.seats.iter_mut().enumerate() {
            alphas.push(seat.temperature.alpha());
            let mean = pi_log_prob
                .get(k as i64)
                .detach()
                .mean(Kind::Float)
                .double_value(&[]);
            alpha_losses.push(seat.temperature.update(mean));
        }

        // 3. Critics on the one-step soft target.
        let targets: Vec<Tensor> = tch::no_grad(|| {
            let (mu, log_std) = self.gaussian(&actor_forward(&self.actor.params, &batch.next_obs));
            let (next_action, next_log_prob) = sac::squash(&mu, &log_std, &eps_next);
            let next_min_q = min_pair(&nn::stacked_forward(
                self.critic_target.params.leaves(),
                &twice(&Tensor::cat(&[&batch.next_obs, &next_action], -1)),
            ));
            (0..kk as i64)
                .map(|k| {
                    sac::soft_target(
                        &batch.rewards.get(k),
                        &batch.terminated.get(k),
                        &next_min_q.get(k),
                        &next_log_prob.get(k),
                        alphas[k as usize],
                        self.gamma,
                    )
                })
                .collect()
        });
        let q = nn::stacked_forward(self.critic.params.leaves(), &twice(&batch.obs_actions));
        let critic_losses: Vec<Tensor> = targets
            .iter()
            .enumerate()
            .map(|(k, target)| {
                (q.narrow(0, 2 * k as i64, 2) - target.unsqueeze(0))
                    .square()
                    .mean(Kind::Float)
            })
            .collect();
        let total = sum(&critic_losses);
        self.critic.params.gradient(&total);
        self.critic.adam.step(&mut self.critic.params);

        // 4. Actors through frozen critics.
        self.critic.params.set_trainable(false);
        let min_q_pi = min_pair(&nn::stacked_forward(
            self.critic.params.leaves(),
            &twice(&Tensor::cat(&[&batch.obs, &pi_action], -1)),
        ));
        let actor_losses: Vec<Tensor> = (0..kk)
            .map(|k| {
                (pi_log_prob.get(k as i64) * alphas[k] - min_q_pi.get(k as i64)).mean(Kind::Float)
            })
            .collect();
        let total = sum(&actor_losses);
        self.actor.params.gradient(&total);
        self.actor.adam.step(&mut self.actor.params);
        self.critic.params.set_trainable(true);

        // 5. Target critics follow slowly.
        self.critic_target
            .params
            .polyak_towards(&self.critic.params, self.tau);

        (0..kk)
            .map(|k| Losses {
                critic: critic_losses[k].double_value(&[]),
                actor: actor_losses[k].double_value(&[]),
                alpha: alphas[k],
                alpha_loss: alpha_losses[k],
            })
            .collect()
    }

    /// Seed `k`'s actor as a single-run `Actor` (in the scratch actor).
    fn seed_actor(&mut self, k: usize) -> &Actor {
        let flat = self.actor.layout.seed(self.actor.params.flat(), k);
        self.scratch_actor
            .net
            .params
            .load(&flat)
            .expect("a seed's slices have the single actor's length");
        &self.scratch_actor
    }

    /// `train::Session::evaluate_if_due` for seed `k`.
    fn evaluate_if_due(&mut self, k: usize) -> Result<(), TrainError> {
        let (step, every) = (self.seats[k].step, self.seats[k].config.eval_every);
        if !step.is_multiple_of(every) {
            return Ok(());
        }
        let (since, from_step) = self.seats[k].window_start;
        let steps_per_s = (step - from_step) as f64 / since.elapsed().as_secs_f64();
        let (seed, evaluations) = (self.seats[k].config.seed, self.seats[k].evaluations);
        let episodes = self.seats[k].config.eval_episodes;
        let mut eval_task = tasks::make(&self.seats[k].config.task)?;
        std::mem::swap(&mut eval_task, &mut self.seats[k].eval_task);
        let returns = eval::evaluate(
            self.seed_actor(k),
            &mut eval_task,
            episodes,
            eval::eval_seed(seed, evaluations),
        );
        let seat = &mut self.seats[k];
        seat.eval_task = eval_task;
        let row = seat.window.take(step, &returns?, steps_per_s);
        seat.metrics
            .as_mut()
            .expect("opened in Multi::open")
            .write(&row)
            .map_err(|e| metrics_error(&seat.run, e))?;
        seat.evaluations += 1;
        seat.last_eval = Some(row.eval_return_mean);
        if self.progress != Progress::Silent {
            eprintln!(
                "s{seed} step {} eval {:.1} ± {:.1}  ({:.0} steps/s)",
                row.step, row.eval_return_mean, row.eval_return_std, row.steps_per_s
            );
        }
        seat.window_start = (Instant::now(), step);
        Ok(())
    }

    /// `train::Session::checkpoint_if_due` for seed `k`.
    fn checkpoint_if_due(&mut self, k: usize) -> Result<(), TrainError> {
        let seat = &self.seats[k];
        let finished = seat.step == seat.config.steps;
        if seat.obs.is_none() && (seat.step >= seat.next_checkpoint || finished) {
            let every = seat.config.checkpoint_every;
            self.seats[k].next_checkpoint = (seat.step / every + 1) * every;
            self.save_checkpoint(k)?;
        }
        Ok(())
    }

    /// Seed `k`'s checkpoint, in the single run's layout and tensor order.
    fn save_checkpoint(&mut self, k: usize) -> Result<(), TrainError> {
        // The ensemble's own file first, as `Trainer::checkpoint` writes it.
        self.mirror_model(k, true);
        if let Some(model) = &self.seats[k].model {
            let seat = &self.seats[k];
            model
                .ensemble
                .save(&seat.run.model_checkpoint_path(seat.step))?;
        }
        let (am, av, a_steps) = self.actor.adam.state();
        let (cm, cv, c_steps) = self.critic.adam.state();
        let seed = |s: &Stacked, flat: &Tensor| s.layout.seed(flat, k);
        let mut tensors: Vec<(String, Tensor)> = vec![
            ("actor".into(), seed(&self.actor, self.actor.params.flat())),
            (
                "critic".into(),
                seed(&self.critic, self.critic.params.flat()),
            ),
            (
                "critic_target".into(),
                seed(&self.critic_target, self.critic_target.params.flat()),
            ),
            ("actor_adam_m".into(), seed(&self.actor, &am)),
            ("actor_adam_v".into(), seed(&self.actor, &av)),
            ("critic_adam_m".into(), seed(&self.critic, &cm)),
            ("critic_adam_v".into(), seed(&self.critic, &cv)),
        ];
        let seat = &self.seats[k];
        let metrics_bytes = seat
            .metrics
            .as_ref()
            .expect("opened in Multi::open")
            .bytes_written()
            .map_err(|e| metrics_error(&seat.run, e))?;
        let state = CheckpointState {
            step: seat.step,
            episodes: seat.episodes,
            evaluations: seat.evaluations,
            next_checkpoint: seat.next_checkpoint,
            rng: seat.rng.clone(),
            select_rng: seat.select_rng.state(),
            model_rng: seat.model_rng.clone(),
            temperature: seat.temperature.clone(),
            adam_steps: (a_steps, c_steps),
            replay_cursor: seat.replay.cursor(),
            window: seat.window.clone(),
            metrics_bytes,
        };
        let json = serde_json::to_vec(&state).expect("checkpoint state serialises");
        tensors.push(("replay".into(), seat.replay.rows()));
        tensors.push(("state".into(), bytes_tensor(&json)));
        let metrics = seat.metrics.as_ref().expect("opened in Multi::open");
        // The rows so far, as a single run's checkpoint carries them.
        tensors.push(("metrics".into(), bytes_tensor(metrics.contents())));
        seat.run.save_checkpoint(seat.step, &tensors)?;
        Ok(())
    }

    /// `train::Session::finish` for every seed.
    fn finish(mut self) -> Result<Vec<Outcome>, TrainError> {
        let mut outcomes = Vec::with_capacity(self.seats.len());
        for k in 0..self.seats.len() {
            if self.seats[k].obs.is_some() {
                self.seats[k].obs = None;
                self.save_checkpoint(k)?;
            }
            let seat = &self.seats[k];
            seat.run.mark_done()?;
            outcomes.push(Outcome::Finished {
                step: seat.step,
                last_eval: seat.last_eval,
            });
        }
        Ok(outcomes)
    }
}

/// (mu, log sigma clamped to `log_std`) from actor outputs.
fn gaussian(out: &Tensor, action_dim: usize, log_std: (f64, f64)) -> (Tensor, Tensor) {
    let a = action_dim as i64;
    let mu = out.narrow(-1, 0, a);
    (mu, out.narrow(-1, a, a).clamp(log_std.0, log_std.1))
}

/// Seed `k`'s (mu, clamped log sigma) for one observation, with its single run's kernels
/// (`linear` per layer).
fn seed_gaussian(
    actor: &Params,
    k: usize,
    obs: &[f32],
    device: Device,
    action_dim: usize,
    log_std: (f64, f64),
) -> (Tensor, Tensor) {
    let leaves = actor.leaves();
    let layers = leaves.len() / 2;
    let k = k as i64;
    let mut h = Tensor::from_slice(obs).view([1, -1]).to_device(device);
    for i in 0..layers {
        h = h.linear(
            &leaves[2 * i].get(k),
            Some(&leaves[2 * i + 1].get(k).view([-1])),
        );
        if i + 1 < layers {
            h = h.relu();
        }
    }
    gaussian(&h, action_dim, log_std)
}

/// The sum of the seeds' losses (out of place: each seed's loss is read after the backward pass).
fn sum(losses: &[Tensor]) -> Tensor {
    losses[1..]
        .iter()
        .fold(losses[0].shallow_clone(), |total, l| total + l)
}

fn metrics_error(run: &RunDir, source: std::io::Error) -> TrainError {
    TrainError::Run(RunError::Io {
        path: run.metrics_path(),
        source,
    })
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
        assert_eq!(
            groups(vec![0, 1, 2, 3, 4], 2),
            vec![vec![0, 1, 2], vec![3, 4]]
        );
        assert_eq!(
            groups(vec![0, 1, 2, 3], 4),
            vec![vec![0], vec![1], vec![2], vec![3]]
        );
        assert_eq!(groups(vec![0, 1], 5), vec![vec![0], vec![1]]);
        assert_eq!(groups(vec![0, 1, 2], 1), vec![vec![0, 1, 2]]);
    }
}
