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
//! firmware-sim --model hopper.bexq --task Hopper-v5 --episodes 3 --mode mean --report r.json
//! ```
//!
//! Modules: [`closed_loop`] (episodes, the native and float policies), [`pil`] (QEMU and the
//! FIFOs), [`hil`] (`--hil`: a board on a serial port), [`report`] (JSON and the table),
//! [`stats`] (percentiles), [`error`] (exit codes).
//! The library never exits the process or prints the report itself; the binary does.

pub mod closed_loop;
pub mod error;
pub mod hil;
pub mod pil;
pub mod report;
pub mod robot;
pub mod stats;
pub mod synthetic;

pub use error::{ExitCode, SimError};
pub use report::{Report, Verdict};

use bex_core::export::{
    ActionMap, FloatPolicy, compare_actions, float_policy_path, read_bounded, write_atomic,
};
use bex_core::{HostController, Mode, Model};
use closed_loop::{Episode, Float, Native, run_episode};
use report::{
    CandidateCounts, EpisodeRow, FloatSummary, ModelSummary, NativeSummary, PilSummary, TaskSummary,
};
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
    after_help = "Exit codes: 0 ok; 1 other failure; 2 usage; 3 model file missing, unreadable, too large or invalid; \
                  4 model dims do not fit the task; 5 deadline missed; 6 PIL tools missing; 7 PIL or board disagrees with native; \
                  8 serial device missing, busy or lost; 9 board did not answer in time; 10 framing error in the board's answer; \
                  11 disk full (the --report file named was left as it was); 130 interrupted. A closed stdout is not a failure: the report file is written first."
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
    /// Per-tick deadline in microseconds; defaults to the task's control period. Given in bounded
    /// mode, it also drives the native controller's deadline-aware ticks: candidates are scored
    /// only while they fit, and the report counts how many each tick used.
    #[arg(long, value_parser = positive_finite)]
    pub deadline_us: Option<f64>,
    /// Stop each episode after this many ticks (default: the task's time limit).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    pub max_steps: Option<u64>,
    /// Also run the float policy on the same seeds and compare actions: the `.bexf` file `bex export`
    /// writes beside the weights file (default: --model with extension .bexf).
    #[arg(long, value_name = "FLOAT_POLICY", num_args = 0..=1)]
    pub compare: Option<Option<PathBuf>>,
    /// Also run the controller as Cortex-M4 firmware under QEMU (processor in the loop).
    #[arg(long)]
    pub pil: bool,
    /// A prebuilt PIL firmware image (default: build one embedding --model).
    #[arg(long, requires = "pil")]
    pub firmware: Option<PathBuf>,
    /// MCU clock for the implied time of the PIL instruction counts and the board's cycle counts, MHz.
    #[arg(long, default_value_t = 168.0, value_parser = positive_finite)]
    pub mcu_mhz: f64,
    /// Refuse a model file larger than this many bytes before reading it whole (default 16 MiB,
    /// more than any microcontroller's flash).
    #[arg(long, default_value_t = 16 << 20)]
    pub max_model_bytes: u64,
    /// Also run the controller on a board at this serial device (hardware in the loop).
    #[arg(long, value_name = "DEVICE")]
    pub hil: Option<PathBuf>,
    /// The board's serial line rate (its firmware's BEX_BAUD).
    #[arg(long, default_value_t = hil::DEFAULT_BAUD, value_parser = hil::parse_baud, requires = "hil")]
    pub baud: u32,
    /// Longest wait for one answer from the board, milliseconds.
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..), requires = "hil")]
    pub hil_timeout_ms: u64,
    /// Also write the episodes as a video (.gif, or .mp4 with ffmpeg), rendered headless: the
    /// native controller's, or with --pil the emulated Cortex-M4's, replayed on the task.
    #[arg(long, value_name = "FILE")]
    pub record: Option<PathBuf>,
    /// The video's width in pixels.
    #[arg(long, default_value_t = 480, requires = "record")]
    pub record_width: u32,
    /// The video's height in pixels.
    #[arg(long, default_value_t = 480, requires = "record")]
    pub record_height: u32,
    /// The video's frames per second [default: the task's render_fps, at most 50 for a GIF].
    #[arg(long, requires = "record")]
    pub record_fps: Option<f64>,
    /// `default` (Gymnasium's camera, following the body), `free`, or a camera of the task's model.
    #[arg(long, default_value = "default", requires = "record")]
    pub record_camera: String,
}

/// A flag that must be a positive finite number (NaN, infinities, zero and negatives mean nothing
/// as a deadline or a clock).
fn positive_finite(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        Ok(_) => Err(format!("`{s}` is not a positive finite number")),
        Err(e) => Err(format!("`{s}`: {e}")),
    }
}

/// Runs the simulation `args` describe; with `--compare`, loads the float policy first.
pub fn run(args: &Args) -> Result<Report, SimError> {
    match &args.compare {
        Some(given) => {
            let path = given
                .clone()
                .unwrap_or_else(|| float_policy_path(&args.model));
            let policy = load_float_policy(&path)?;
            simulate(args, Some((&policy, path.display().to_string())))
        }
        None => simulate(args, None),
    }
}

/// The largest float policy file read: f32 weights, four times an int8 file's, with room to spare.
const MAX_FLOAT_POLICY_BYTES: u64 = 256 << 20;

/// The float policy file `bex export` writes beside the weights file.
pub fn load_float_policy(path: &Path) -> Result<FloatPolicy, SimError> {
    let fail = |message: String| SimError::Compare {
        path: path.to_path_buf(),
        message,
    };
    if path.is_dir() {
        return Err(fail(format!(
            "a folder; --compare takes the float policy file `bex export` writes beside the \
             weights file (e.g. {})",
            float_policy_path(Path::new("hopper.bexq")).display()
        )));
    }
    let bytes = read_bounded(path, MAX_FLOAT_POLICY_BYTES).map_err(|e| fail(e.to_string()))?;
    FloatPolicy::from_bytes(&bytes).map_err(|e| fail(e.to_string()))
}

/// Runs the simulation with `float` (a float policy and a label for the report) as the comparison:
/// load the model, fit it to the task, run it natively, then on the emulated MCU and the float
/// policy where asked, and report.
pub fn simulate(args: &Args, float: Option<(&FloatPolicy, String)>) -> Result<Report, SimError> {
    if let Some(path) = &args.record {
        // A video that cannot be written fails now, not after the episodes.
        bex_video::preflight(path, &record_options(args, 0))
            .map_err(|e| SimError::Record(e.to_string()))?;
    }
    let bytes = read_model_file(&args.model, args.max_model_bytes)?;
    let model = Model::from_bytes(&bytes).map_err(|source| SimError::InvalidModel {
        path: args.model.clone(),
        source,
    })?;
    let mut setup = Setup::new(&model, args)?;
    if args.record.is_some() {
        bex_video::check_camera(&setup.task, &record_options(args, 0).camera)
            .map_err(|e| SimError::Record(e.to_string()))?;
    }
    let mut native = Native::new(host_controller(model.clone(), args)?, setup.mode);
    if let (Mode::Bounded, Some(us)) = (setup.mode, args.deadline_us) {
        if args.pil {
            return Err(SimError::Usage(
                "--deadline-us in bounded mode cuts the native controller's ticks to the \
                 candidates that fit, while the PIL firmware scores them all, so their actions \
                 would not compare; run --pil and --deadline-us separately"
                    .into(),
            ));
        }
        native = native.with_budget((us * 1e3) as u64);
    }
    let episodes = setup.run_all(&mut native)?;
    let candidates = (!native.candidates.is_empty())
        .then(|| CandidateCounts::of(&native.candidates, model.selection().candidates));
    let pil = args.pil.then(|| run_pil(args, &mut setup)).transpose()?;
    let hil = hil::HilOptions::from_args(args)
        .map(|options| hil::run(&options, &mut setup, &episodes))
        .transpose()?;
    if let Some(path) = &args.record {
        let recorded = pil.as_ref().map_or(&episodes, |(_, runs)| runs);
        record(args, &setup, recorded, pil.is_some(), path)?;
    }
    let float = float
        .map(|(policy, source)| compare_float(&mut setup, policy, source, &model, &episodes, args))
        .transpose()?;
    let mut report = report(args, &bytes, &model, &setup, &episodes, pil, float);
    report.native.candidates = candidates;
    Ok(Report { hil, ..report })
}

/// The video `--record` asks for.
fn record_options(args: &Args, max_steps: usize) -> bex_video::Options {
    bex_video::Options {
        width: args.record_width,
        height: args.record_height,
        fps: args.record_fps,
        camera: bex_video::CameraChoice::parse(&args.record_camera),
        seed: args.seed,
        episodes: args.episodes,
        max_steps: (max_steps > 0).then_some(max_steps),
        overlay: true,
        quality: bex_video::Quality::Fast,
    }
}

/// `--record`: the episodes as run, replayed on the task from their seeds and recorded actions
/// (the task is deterministic: the same seed and actions are the same episode, which the replay's
/// returns must show bit for bit).
fn record(
    args: &Args,
    setup: &Setup,
    episodes: &[Episode],
    on_mcu: bool,
    path: &Path,
) -> Result<(), SimError> {
    let width = setup.task.info().action_dim;
    let actions = episodes.iter().map(|e| e.actions.clone()).collect();
    let mode = match (setup.mode, on_mcu) {
        (Mode::Mean, false) => "int8 mean, native",
        (Mode::Bounded, false) => "int8 bounded, native",
        (Mode::Mean, true) => "Cortex-M4 (QEMU), mean",
        (Mode::Bounded, true) => "Cortex-M4 (QEMU), bounded",
    };
    let title = args
        .model
        .file_name()
        .map(|n| n.to_string_lossy().into_owned());
    let panel = bex_video::Panel {
        task: setup.task_id.clone(),
        title,
        mode: mode.into(),
        actor: Box::new(bex_video::Replay::new(actions, width)),
    };
    let recording = bex_video::record(vec![panel], &record_options(args, setup.max_steps), path)
        .map_err(|e| SimError::Record(e.to_string()))?;
    let replayed = &recording.panels[0];
    for (k, e) in episodes.iter().enumerate() {
        if replayed.returns[k].to_bits() != e.ret.to_bits() || replayed.steps[k] != e.steps {
            return Err(SimError::Record(format!(
                "episode {k} replayed to return {} in {} steps, but ran to {} in {}: the video \
                 would not show the run",
                replayed.returns[k], replayed.steps[k], e.ret, e.steps
            )));
        }
    }
    eprintln!(
        "firmware-sim: wrote {} ({} frames of {} x {} at {} fps)",
        path.display(),
        recording.frames,
        recording.width,
        recording.height,
        recording.fps
    );
    Ok(())
}

/// The weights file, refused past `limit` bytes (or endless) before it is read whole.
fn read_model_file(path: &Path, limit: u64) -> Result<Vec<u8>, SimError> {
    read_bounded(path, limit).map_err(|source| SimError::ReadModel {
        path: path.to_path_buf(),
        source,
    })
}

/// What every stage shares: the task the model runs on and the episodes' protocol.
struct Setup {
    task: bex_tasks::Task,
    task_id: String,
    mode: Mode,
    max_steps: usize,
    deadline_us: f64,
    /// Episode k's seed is `first_seed + k`, drawn as the episodes run: nothing is allocated per
    /// episode up front, whatever `--episodes` says.
    first_seed: u64,
    episodes: u64,
}

impl Setup {
    /// The task `args` name (default: the model's), checked against the model's dims and mode.
    fn new(model: &Model<'_>, args: &Args) -> Result<Self, SimError> {
        let task_id = args
            .task
            .clone()
            .unwrap_or_else(|| model.task().to_string());
        let task = bex_tasks::make(&task_id)?;
        let info = task.info();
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
        Ok(Self {
            max_steps: args
                .max_steps
                .map_or(info.max_episode_steps, |m| m as usize),
            deadline_us: args.deadline_us.unwrap_or(info.dt * 1e6),
            first_seed: args.seed,
            episodes: args.episodes,
            task,
            task_id,
            mode,
        })
    }

    /// One episode per seed under `policy`.
    fn run_all(&mut self, policy: &mut dyn closed_loop::Policy) -> Result<Vec<Episode>, SimError> {
        let (max_steps, first_seed) = (self.max_steps, self.first_seed);
        (0..self.episodes)
            .map(|k| first_seed.wrapping_add(k))
            .enumerate()
            .map(|(i, seed)| run_episode(&mut self.task, policy, i, seed, max_steps))
            .collect()
    }

    /// Ticks of `costs` (in microseconds) over the deadline.
    fn missed(&self, us: &[f64]) -> usize {
        us.iter().filter(|&&t| t > self.deadline_us).count()
    }
}

/// The same episodes with the controller running as firmware under QEMU.
fn run_pil(args: &Args, setup: &mut Setup) -> Result<(PathBuf, Vec<Episode>), SimError> {
    let qemu = pil::check_qemu()?;
    let image = match &args.firmware {
        Some(image) => image.clone(),
        None => pil::build_firmware(&args.model)?,
    };
    let info = setup.task.info();
    let mut session =
        pil::Session::start(&qemu, &image, setup.mode, info.obs_dim, info.action_dim)?;
    let runs = setup.run_all(&mut session)?;
    Ok((image, runs))
}

/// The report of the stages' results.
fn report(
    args: &Args,
    bytes: &[u8],
    model: &Model<'_>,
    setup: &Setup,
    episodes: &[Episode],
    pil: Option<(PathBuf, Vec<Episode>)>,
    float: Option<(Vec<f64>, FloatSummary)>,
) -> Report {
    let native_us = tick_costs(episodes, 1e-3);
    let pil_summary = pil.as_ref().map(|(image, runs)| {
        let instructions = summary(&tick_costs(runs, 1.0));
        PilSummary {
            firmware: image.display().to_string(),
            mcu_mhz: args.mcu_mhz,
            implied_us: instructions.scaled(1.0 / args.mcu_mhz),
            instructions,
            missed_ticks: setup.missed(&tick_costs(runs, 1.0 / args.mcu_mhz)),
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
    Report {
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
            id: setup.task_id.clone(),
            dt_s: setup.task.info().dt,
            max_episode_steps: setup.max_steps,
        },
        mode: setup.mode,
        seed: args.seed,
        deadline_us: setup.deadline_us,
        episodes: rows,
        native: NativeSummary {
            missed_ticks: setup.missed(&native_us),
            latency_us: summary(&native_us),
            candidates: None,
        },
        pil: pil_summary,
        hil: None,
        float: float.map(|(_, summary)| summary),
    }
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

/// The float policy's returns on the episodes' seeds, and its deterministic action against the
/// quantised controller's on every observation the quantised run saw.
fn compare_float(
    setup: &mut Setup,
    policy: &FloatPolicy,
    source: String,
    model: &Model<'_>,
    episodes: &[Episode],
    args: &Args,
) -> Result<(Vec<f64>, FloatSummary), SimError> {
    let actor = &policy.actor;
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
    if policy.task != model.task() {
        eprintln!(
            "firmware-sim: warning: the float policy was trained on {}, the model exported for {}",
            policy.task,
            model.task()
        );
    }
    // The float policy runs with the model's action map: the comparison is of the networks.
    let actions = ActionMap::of_model(model);
    let returns = setup
        .run_all(&mut Float::new(actor, actions.clone()))?
        .iter()
        .map(|e| e.ret)
        .collect::<Vec<f64>>();
    let observations: Vec<f32> = episodes
        .iter()
        .flat_map(|e| e.observations.iter().copied())
        .collect();
    let error = compare_actions(model, actor, &actions, &observations).map_err(|source| {
        SimError::Capacity {
            path: args.model.clone(),
            source,
        }
    })?;
    let summary = FloatSummary {
        source,
        mean_return: returns.iter().sum::<f64>() / returns.len().max(1) as f64,
        ticks: error.samples,
        action_diff_max: f64::from(error.action_max_abs_error),
        action_diff_rms: f64::from(error.action_rms_error),
    };
    Ok((returns, summary))
}

/// Writes the report as pretty JSON, atomically (temp file in the same folder, fsync, rename).
pub fn write_report(report: &Report, path: &Path) -> Result<(), SimError> {
    let json = serde_json::to_vec_pretty(report).map_err(|e| SimError::WriteReport {
        path: path.to_path_buf(),
        source: std::io::Error::other(e),
    })?;
    write_atomic(path, &json).map_err(|source| SimError::WriteReport {
        path: path.to_path_buf(),
        source,
    })
}
