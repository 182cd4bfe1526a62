//! firmware-sim: the no_std core in closed loop with MuJoCo, natively and on an emulated Cortex-M4.
//!
//! The robotics integrator's question is "will this weights file control my robot in time?".
//! firmware-sim answers it by loading the file exactly as firmware does
//! ([`bex_core::Model::from_bytes`]), calling [`bex_core::Controller::act`] once per control tick
//! against the task, and reporting per-tick latency against the control period and the
//! episodes' returns; with `--compare` also the float policy's returns and action error, with
//! `--pil` the same controller running as firmware under QEMU (instructions per tick, and
//! returns that must equal the native ones).
//!
//! ```text
//! firmware-sim --model hopper.bex --task Hopper-v5 --episodes 3 --mode mean --report r.json
//! ```
//!
//! Modules: [`closed_loop`] (episodes, the native and float policies), [`pil`] (QEMU and the
//! FIFOs), [`report`] (JSON and the table), [`stats`] (percentiles), [`error`] (exit codes).
//! The library never exits the process or prints the report itself; the binary does.

pub mod closed_loop;
pub mod error;
pub mod pil;
pub mod report;
pub mod stats;
pub mod synthetic;

pub use error::{ExitCode, SimError};
pub use report::{Report, Verdict};

use bex_core::export::FloatActor;
use bex_core::{HostController, Mode, Model};
use closed_loop::{Episode, Float, Native, run_episode};
use report::{EpisodeRow, FloatSummary, ModelSummary, NativeSummary, PilSummary, TaskSummary};
use stats::Summary;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// Asks a running simulation to stop at the next tick (the binary's Ctrl-C handler calls this).
pub fn interrupt() {
    INTERRUPTED.store(true, Ordering::SeqCst);
}

/// Whether [`interrupt`] was called.
pub fn interrupted() -> bool {
    INTERRUPTED.load(Ordering::SeqCst)
}

/// How the controller picks actions (the CLI's spelling of [`bex_core::Mode`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ModeArg {
    /// Deterministic `tanh(mu)`: what a deployed policy runs.
    Mean,
    /// Bounded exploration with the model's ensemble and selection parameters.
    Bounded,
}

impl From<ModeArg> for Mode {
    fn from(m: ModeArg) -> Self {
        match m {
            ModeArg::Mean => Mode::Mean,
            ModeArg::Bounded => Mode::Bounded,
        }
    }
}

/// `firmware-sim`'s command line.
#[derive(Clone, Debug, clap::Parser)]
#[command(
    name = "firmware-sim",
    version,
    about = "Run a bex weights file in closed loop with MuJoCo: per-tick latency against the control period, and returns",
    after_help = "Exit codes: 0 ok; 1 other failure; 2 usage; 3 invalid model file; 4 model dims do not fit the task; \
                  5 deadline missed; 6 PIL tools missing; 7 PIL disagrees with native; 130 interrupted."
)]
pub struct Args {
    /// The weights file (from `bex export`).
    #[arg(long)]
    pub model: PathBuf,
    /// Gymnasium task id; defaults to the task stored in the model.
    #[arg(long)]
    pub task: Option<String>,
    /// Episodes to run; episode k uses seed `seed + k`.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    pub episodes: u64,
    /// `mean` (deterministic) or `bounded` (exploration with the ensemble).
    #[arg(long, value_enum, default_value_t = ModeArg::Mean)]
    pub mode: ModeArg,
    /// Seed of the first episode (task reset and controller PRNG).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Write the report as JSON to this file (atomically).
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Per-tick deadline in microseconds; defaults to the task's control period.
    #[arg(long)]
    pub deadline_us: Option<f64>,
    /// Stop each episode after this many ticks (default: the task's time limit).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    pub max_steps: Option<u64>,
    /// A training run directory: also run its float actor on the same seeds and compare actions.
    #[arg(long)]
    pub compare: Option<PathBuf>,
    /// Also run the controller as Cortex-M4 firmware under QEMU (processor in the loop).
    #[arg(long)]
    pub pil: bool,
    /// A prebuilt PIL firmware image (default: build one embedding --model).
    #[arg(long, requires = "pil")]
    pub firmware: Option<PathBuf>,
    /// MCU clock for the implied time of the PIL instruction counts, MHz.
    #[arg(long, default_value_t = 168.0)]
    pub mcu_mhz: f64,
}

/// Runs the simulation `args` describe; with `--compare`, loads the run's float actor first.
pub fn run(args: &Args) -> Result<Report, SimError> {
    match &args.compare {
        Some(dir) => {
            let actor = load_float_actor(dir)?;
            simulate(args, Some((&actor, dir.display().to_string())))
        }
        None => simulate(args, None),
    }
}

/// The float actor of a training run (its latest checkpoint).
fn load_float_actor(dir: &Path) -> Result<FloatActor, SimError> {
    let run = bex::run::load_run(dir, None).map_err(|e| SimError::Compare {
        path: dir.to_path_buf(),
        message: e.to_string(),
    })?;
    Ok(run.actor.export())
}

/// Runs the simulation with `float` (an actor and a label for the report) as the comparison.
pub fn simulate(args: &Args, float: Option<(&FloatActor, String)>) -> Result<Report, SimError> {
    let bytes = std::fs::read(&args.model).map_err(|source| SimError::ReadModel {
        path: args.model.clone(),
        source,
    })?;
    let model = Model::from_bytes(&bytes).map_err(|source| SimError::InvalidModel {
        path: args.model.clone(),
        source,
    })?;
    let task_id = args
        .task
        .clone()
        .unwrap_or_else(|| model.task().to_string());
    let mut task = bex_tasks::make(&task_id)?;
    let info = task.info().clone();
    if model.obs_dim() != info.obs_dim || model.action_dim() != info.action_dim {
        return Err(SimError::TaskMismatch {
            task: task_id,
            model_task: model.task().to_string(),
            model_obs: model.obs_dim(),
            model_actions: model.action_dim(),
            task_obs: info.obs_dim,
            task_actions: info.action_dim,
        });
    }
    if model.task() != task_id {
        eprintln!(
            "firmware-sim: warning: the model was exported for {}, running it on {task_id}",
            model.task()
        );
    }
    let mode = Mode::from(args.mode);
    if mode == Mode::Bounded && model.members() == 0 {
        return Err(SimError::NoEnsemble {
            path: args.model.clone(),
        });
    }
    let max_steps = args
        .max_steps
        .map_or(info.max_episode_steps, |m| m as usize);
    let deadline_us = args.deadline_us.unwrap_or(info.dt * 1e6);
    let seeds: Vec<u64> = (0..args.episodes)
        .map(|k| args.seed.wrapping_add(k))
        .collect();

    let mut native = Native::new(host_controller(model.clone(), args)?, mode);
    let episodes = seeds
        .iter()
        .enumerate()
        .map(|(i, &seed)| run_episode(&mut task, &mut native, i, seed, max_steps))
        .collect::<Result<Vec<Episode>, _>>()?;
    let native_us = tick_costs(&episodes, 1e-3);

    let pil = if args.pil {
        let qemu = pil::check_qemu()?;
        let image = match &args.firmware {
            Some(image) => image.clone(),
            None => pil::build_firmware(&args.model)?,
        };
        let mut session = pil::Session::start(&qemu, &image, mode, info.obs_dim, info.action_dim)?;
        let runs = seeds
            .iter()
            .enumerate()
            .map(|(i, &seed)| run_episode(&mut task, &mut session, i, seed, max_steps))
            .collect::<Result<Vec<Episode>, _>>()?;
        drop(session);
        Some((image, runs))
    } else {
        None
    };

    let float = float
        .map(|(actor, source)| {
            compare_float(
                &mut task, actor, source, &model, &episodes, &seeds, max_steps, args,
            )
        })
        .transpose()?;

    let missed = |us: &[f64]| us.iter().filter(|&&t| t > deadline_us).count();
    let pil_summary = pil.as_ref().map(|(image, runs)| {
        let instructions = summary(&tick_costs(runs, 1.0));
        PilSummary {
            firmware: image.display().to_string(),
            mcu_mhz: args.mcu_mhz,
            implied_us: instructions.scaled(1.0 / args.mcu_mhz),
            instructions,
            missed_ticks: missed(&tick_costs(runs, 1.0 / args.mcu_mhz)),
            action_mismatches: episodes
                .iter()
                .zip(runs)
                .map(|(a, b)| mismatches(&a.actions, &b.actions))
                .sum(),
            returns_equal: episodes
                .iter()
                .zip(runs)
                .all(|(a, b)| a.ret == b.ret && a.steps == b.steps),
        }
    });
    let rows = episodes
        .iter()
        .enumerate()
        .map(|(i, e)| EpisodeRow {
            seed: e.seed,
            steps: e.steps,
            terminated: e.terminated,
            ret: e.ret,
            pil_return: pil.as_ref().map(|(_, runs)| runs[i].ret),
            float_return: float.as_ref().map(|(returns, _)| returns[i]),
        })
        .collect();
    Ok(Report {
        model: ModelSummary {
            path: args.model.display().to_string(),
            bytes: bytes.len(),
            task: model.task().to_string(),
            obs_dim: model.obs_dim(),
            action_dim: model.action_dim(),
            actor_hidden: model.actor_hidden().collect(),
            members: model.members(),
            ensemble_hidden: model.ensemble_hidden().collect(),
            candidates: model.selection().candidates,
            draws: model.selection().draws,
        },
        task: TaskSummary {
            id: task_id,
            dt_s: info.dt,
            max_episode_steps: max_steps,
        },
        mode,
        seed: args.seed,
        deadline_us,
        episodes: rows,
        native: NativeSummary {
            missed_ticks: missed(&native_us),
            latency_us: summary(&native_us),
        },
        pil: pil_summary,
        float: float.map(|(_, summary)| summary),
    })
}

/// A host controller for `model`, or why the model cannot run on one.
fn host_controller<'m>(model: Model<'m>, args: &Args) -> Result<HostController<'m>, SimError> {
    HostController::new(model, args.seed).map_err(|source| SimError::Capacity {
        path: args.model.clone(),
        source,
    })
}

/// Every tick's cost across `episodes`, multiplied by `unit`.
fn tick_costs(episodes: &[Episode], unit: f64) -> Vec<f64> {
    episodes
        .iter()
        .flat_map(|e| e.costs.iter().map(|&c| c as f64 * unit))
        .collect()
}

/// The summary of `samples` (every episode runs at least one tick, so there is one).
fn summary(samples: &[f64]) -> Summary {
    Summary::of(samples).unwrap_or(Summary {
        p50: 0.0,
        p99: 0.0,
        max: 0.0,
        mean: 0.0,
        count: 0,
    })
}

/// Ticks whose actions differ in any bit, over the common prefix of two action traces.
fn mismatches(a: &[f32], b: &[f32]) -> usize {
    let differing = a
        .iter()
        .zip(b)
        .filter(|(x, y)| x.to_bits() != y.to_bits())
        .count();
    differing + a.len().abs_diff(b.len())
}

/// The float actor's returns on `seeds`, and its deterministic action against the quantised
/// controller's on every observation the quantised run saw.
#[allow(clippy::too_many_arguments)]
fn compare_float<'m>(
    task: &mut bex_tasks::Task,
    actor: &FloatActor,
    source: String,
    model: &Model<'m>,
    episodes: &[Episode],
    seeds: &[u64],
    max_steps: usize,
    args: &Args,
) -> Result<(Vec<f64>, FloatSummary), SimError> {
    if actor.obs_dim() != model.obs_dim() || actor.mean.out_dim != model.action_dim() {
        return Err(SimError::Compare {
            path: PathBuf::from(&source),
            message: format!(
                "its actor has {} observations and {} actions, the model {} and {}",
                actor.obs_dim(),
                actor.mean.out_dim,
                model.obs_dim(),
                model.action_dim()
            ),
        });
    }
    let mut float = Float::new(
        actor,
        model.action_scale().iter().collect(),
        model.action_bias().iter().collect(),
    );
    let returns = seeds
        .iter()
        .enumerate()
        .map(|(i, &seed)| run_episode(task, &mut float, i, seed, max_steps).map(|e| e.ret))
        .collect::<Result<Vec<f64>, _>>()?;

    let mut quantised = host_controller(model.clone(), args)?;
    let (d, mut float_action) = (model.obs_dim(), Vec::new());
    let (mut max, mut sum_sq, mut count, mut ticks) = (0.0f64, 0.0f64, 0usize, 0usize);
    for (i, episode) in episodes.iter().enumerate() {
        for (tick, obs) in episode.observations.chunks_exact(d).enumerate() {
            let q = quantised
                .act(obs, Mode::Mean)
                .map_err(|source| SimError::Tick {
                    episode: i,
                    tick,
                    source,
                })?;
            float.action(obs, &mut float_action);
            for (a, b) in q.iter().zip(&float_action) {
                let diff = f64::from((a - b).abs());
                max = max.max(diff);
                sum_sq += diff * diff;
                count += 1;
            }
            ticks += 1;
        }
    }
    let summary = FloatSummary {
        source,
        mean_return: returns.iter().sum::<f64>() / returns.len().max(1) as f64,
        ticks,
        action_diff_max: max,
        action_diff_rms: (sum_sq / count.max(1) as f64).sqrt(),
    };
    Ok((returns, summary))
}

/// Writes the report as pretty JSON, atomically (temp file in the same folder, fsync, rename).
pub fn write_report(report: &Report, path: &Path) -> Result<(), SimError> {
    let json = serde_json::to_vec_pretty(report).map_err(|e| SimError::WriteReport {
        path: path.to_path_buf(),
        source: std::io::Error::other(e),
    })?;
    bex::export::write_atomic(path, &json).map_err(|source| SimError::WriteReport {
        path: path.to_path_buf(),
        source,
    })
}
