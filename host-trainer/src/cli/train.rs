//! `bex train`: resolve the config (defaults < --preset < --config file < flags), open or create
//! the run directory, train.
use std::path::PathBuf;

use anyhow::{Context, Result};

use crate::config::{Config, Overrides, Preset};
use crate::run::RunDir;
use crate::train::{self, Options, Outcome, Progress};

#[derive(clap::Args)]
pub struct Args {
    /// Apply a named preset first (`paper`: N = 100, M = 5, H = 2, G = 10 for every model, and
    /// 2e6 steps model-free / 1.2e6 model-based unless `steps` is given).
    #[arg(long, value_enum)]
    preset: Option<Preset>,
    /// TOML file with any subset of the config keys (flags override it).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Run name; the run lives in <runs-dir>/<name> [default: <task>-<algo>-s<seed>].
    #[arg(long)]
    name: Option<String>,
    /// Folder holding the runs.
    #[arg(long, default_value = "runs")]
    runs_dir: PathBuf,
    /// Continue the run from its last checkpoint (a finished run is left as it is; a missing one
    /// is started). Config flags, if given, must match the saved config.
    #[arg(long)]
    resume: bool,
    /// Where the networks live: cpu, or cuda where libtorch has CUDA.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Threads for torch's CPU ops; with --seeds (K seeds) first split into min(threads, K)
    /// groups of seeds, each trained on its own thread
    #[arg(long, default_value_t = 2)]
    threads: i32,
    /// No progress bar; one line per evaluation instead (for logs).
    #[arg(long)]
    quiet: bool,
    /// Exit after this many steps without a final checkpoint, as a kill would (time-boxed jobs;
    /// start again with --resume).
    #[arg(long)]
    stop_after: Option<u64>,
    /// Train these seeds (comma-separated) as independent runs in this one process (every algo),
    /// in min(--threads, K) groups on their own threads; each run is
    /// <runs-dir>/<task>-<algo>-s<seed>, bit for bit what `--seed <seed>` writes.
    #[arg(long, value_delimiter = ',', conflicts_with_all = ["name", "seed"])]
    seeds: Vec<u64>,
    #[command(flatten)]
    overrides: Overrides,
    #[command(flatten)]
    explorer: ExplorerArgs,
}

/// Who chooses the exploration actions: the float rule here, or the int8 controller in the loop.
#[derive(clap::Args, Clone, Debug, Default)]
#[command(next_help_heading = "Controller in the loop (saved in explorer.toml)")]
pub struct ExplorerArgs {
    /// float (the host's rule, default), int8 (bex-core's controller in this process), pil (the
    /// controller firmware on the emulated Cortex-M4, QEMU) or hil:DEVICE (the firmware on a
    /// board behind this serial device); not float: each exploration action is the
    /// controller's bounded choice (BE algos)
    #[arg(long)]
    explorer: Option<crate::robot::Explorer>,
    /// Environment steps between pushes of fresh weights to the controller [default: 1000]
    #[arg(long)]
    push_every: Option<u64>,
    /// Tick deadline, microseconds of the controller's clock: the anytime selection scores only
    /// the candidates that fit [default: none; ticks are measured against the task's period]
    #[arg(long)]
    deadline_us: Option<f64>,
    /// What a tick over its deadline does [default: warn]
    #[arg(long, value_enum)]
    on_deadline_miss: Option<crate::robot::OnMiss>,
    /// Steps between checked ticks (int8 twin, float rule on the same draws) [default: 100]
    #[arg(long)]
    check_every: Option<u64>,
    /// The microcontroller's clock, MHz (pil, hil: counts to microseconds) [default: 168]
    #[arg(long)]
    mcu_mhz: Option<f64>,
    /// hil: the serial line rate [default: 115200]
    #[arg(long, value_parser = firmware_sim::hil::parse_baud)]
    baud: Option<u32>,
    /// hil: longest wait for an answer, milliseconds [default: 2000]
    #[arg(long)]
    hil_timeout_ms: Option<u64>,
}

impl ExplorerArgs {
    /// The controller spec these flags give (`None`: the float explorer, or none given: a
    /// resume then uses the run's own `explorer.toml`).
    fn spec(&self) -> Result<Option<crate::robot::RobotSpec>> {
        use crate::robot::{Explorer, RobotSpec};
        let any_tuning = self.push_every.is_some()
            || self.deadline_us.is_some()
            || self.on_deadline_miss.is_some()
            || self.check_every.is_some()
            || self.mcu_mhz.is_some()
            || self.baud.is_some()
            || self.hil_timeout_ms.is_some();
        let explorer = match &self.explorer {
            None | Some(Explorer::Float) => {
                anyhow::ensure!(
                    !any_tuning,
                    "--push-every, --deadline-us, --on-deadline-miss, --check-every, --mcu-mhz, --baud and \
                     --hil-timeout-ms need --explorer int8, pil or hil:DEVICE"
                );
                return Ok(None);
            }
            Some(explorer) => explorer.clone(),
        };
        let mut spec = RobotSpec::new(explorer);
        spec.push_every = self.push_every.unwrap_or(spec.push_every);
        spec.deadline_us = self.deadline_us.or(spec.deadline_us);
        spec.on_deadline_miss = self.on_deadline_miss.unwrap_or(spec.on_deadline_miss);
        spec.check_every = self.check_every.unwrap_or(spec.check_every);
        spec.mcu_mhz = self.mcu_mhz.unwrap_or(spec.mcu_mhz);
        spec.baud = self.baud.unwrap_or(spec.baud);
        spec.timeout_ms = self.hil_timeout_ms.unwrap_or(spec.timeout_ms);
        spec.validate().map_err(anyhow::Error::msg)?;
        Ok(Some(spec))
    }
}

/// The device named on the command line, checked against what libtorch offers.
pub fn parse_device(name: &str) -> Result<tch::Device> {
    match name {
        "cpu" => Ok(tch::Device::Cpu),
        "cuda" if tch::Cuda::is_available() => Ok(tch::Device::Cuda(0)),
        "cuda" => anyhow::bail!("--device cuda: this libtorch has no usable CUDA device"),
        other => anyhow::bail!("unknown device `{other}`; use cpu or cuda"),
    }
}

/// The run at `path`: opened with --resume when it exists (checked against the given config),
/// created otherwise.
fn open_or_create(args: &Args, path: &std::path::Path, config: &Config) -> Result<RunDir> {
    Ok(if args.resume && path.exists() {
        let given = (args.preset.is_some() || args.config.is_some() || !args.overrides.is_empty())
            .then_some(config);
        RunDir::open(path, given)?
    } else {
        RunDir::create(path, config)?
    })
}

/// `--seeds`: one run per seed, trained together (`train::train_seeds`).
fn run_seeds(
    args: &Args,
    config: &Config,
    device: tch::Device,
    robot: Option<crate::robot::RobotSpec>,
) -> Result<()> {
    let mut seen = std::collections::BTreeSet::new();
    anyhow::ensure!(
        args.seeds.iter().all(|s| seen.insert(*s)),
        "--seeds lists a seed twice"
    );
    let mut runs = Vec::with_capacity(args.seeds.len());
    for &seed in &args.seeds {
        let config = Config {
            seed,
            ..config.clone()
        };
        let path = args
            .runs_dir
            .join(format!("{}-{}-s{seed}", config.task, config.algo));
        let fresh = !(args.resume && path.exists());
        match open_or_create(args, &path, &config) {
            Ok(run) => runs.push((run, fresh)),
            Err(e) => {
                // The folders this command made for the other seeds would only block the next start.
                for (run, fresh) in runs {
                    if fresh {
                        run.remove_if_unstarted()?;
                    }
                }
                return Err(e);
            }
        }
    }
    let runs: Vec<RunDir> = runs.into_iter().map(|(run, _)| run).collect();
    let paths: Vec<_> = runs.iter().map(|r| r.path().to_path_buf()).collect();
    let progress = if args.quiet {
        Progress::Lines
    } else {
        Progress::Silent
    };
    let mut options = Options::new(device, progress, args.stop_after);
    options.robot = robot;
    crate::stop::on_signals(&[libc::SIGTERM, libc::SIGUSR1])
        .context("cannot install the SIGTERM/SIGUSR1 handlers")?;
    // The threads go to groups of seeds first (`train::Workers`), then to torch within each.
    let workers = train::Workers::new(args.threads as usize, runs.len());
    tch::set_num_threads(workers.torch_threads as i32);
    if workers.workers > 1 {
        eprintln!(
            "bex train: {} seeds in {} groups, one thread each ({} torch thread{} per group)",
            runs.len(),
            workers.workers,
            workers.torch_threads,
            if workers.torch_threads == 1 { "" } else { "s" }
        );
    }
    let outcomes = train::train_seeds(&runs, &options, workers.workers)?;
    for (path, outcome) in paths.iter().zip(outcomes) {
        report(path, outcome);
    }
    Ok(())
}

/// One line on stderr saying how a run's invocation ended (single runs and each seed of --seeds;
/// both write a checkpoint when a signal stops them).
fn report(path: &std::path::Path, outcome: Outcome) {
    match outcome {
        Outcome::Finished { step, last_eval } => {
            let eval = last_eval
                .map(|r| format!(", last evaluation {r:.1}"))
                .unwrap_or_default();
            eprintln!("{}: finished {step} steps{eval}", path.display());
        }
        Outcome::Stopped { step } if crate::stop::requested() => eprintln!(
            "{}: stopped by a signal at step {step}, checkpoint written; continue with --resume",
            path.display()
        ),
        Outcome::Stopped { step } => eprintln!(
            "{}: stopped at step {step}; continue with --resume",
            path.display()
        ),
        Outcome::AlreadyDone => eprintln!("{}: already finished (DONE exists)", path.display()),
    }
}

/// The effective config of these arguments.
fn resolve(args: &Args) -> Result<Config> {
    let mut config = Config::with_preset(args.preset);
    let mut steps_given = args.overrides.steps.is_some();
    if let Some(path) = &args.config {
        let text = crate::preflight::read_text_bounded(path, crate::preflight::MAX_TEXT_INPUT)
            .with_context(|| format!("cannot read config file {}", path.display()))?;
        config = config.merge_toml(&text, &path.display().to_string())?;
        steps_given |= text
            .parse::<toml::Table>()
            .is_ok_and(|t| t.contains_key("steps"));
    }
    args.overrides.clone().apply(&mut config);
    config.finish_preset(args.preset, steps_given);
    config.validate()?;
    let task = crate::tasks::make(&config.task)?;
    // Before the run folder exists: a config that cannot fit leaves nothing behind.
    crate::budget::check(&config, task.info().obs_dim, task.info().action_dim)?;
    if let Err(why) = crate::export::check_exportable(&config, task.info()) {
        eprintln!(
            "bex train: warning: this run will not fit the on-robot core, so `bex export` will \
             refuse it: {why}"
        );
    }
    Ok(config)
}

pub fn run(args: Args) -> Result<()> {
    anyhow::ensure!(
        (1..=1024).contains(&args.threads),
        "--threads must be in [1, 1024]"
    );
    let device = parse_device(&args.device)?;
    train::tune_allocator();
    tch::set_num_threads(args.threads);
    tch::set_num_interop_threads(1);
    let config = resolve(&args)?;
    // Checked before any run folder is made.
    let robot = args.explorer.spec()?;
    if !args.seeds.is_empty() {
        return run_seeds(&args, &config, device, robot);
    }
    let name = args
        .name
        .clone()
        .unwrap_or_else(|| format!("{}-{}-s{}", config.task, config.algo, config.seed));
    let path = args.runs_dir.join(name);
    let fresh = !(args.resume && path.exists());
    let run = if fresh {
        RunDir::create(&path, &config)?
    } else {
        let given = (args.preset.is_some() || args.config.is_some() || !args.overrides.is_empty())
            .then_some(&config);
        RunDir::open(&path, given)?
    };
    let progress = if args.quiet {
        Progress::Lines
    } else {
        Progress::Bar
    };
    // Slurm's warning before the time limit (USR1) and a scheduler's or a pool's TERM stop the
    // run at the next episode end with a checkpoint; `--resume` continues from there.
    crate::stop::on_signals(&[libc::SIGTERM, libc::SIGUSR1])
        .context("cannot install the SIGTERM/SIGUSR1 handlers")?;
    let mut options = Options::new(device, progress, args.stop_after);
    options.robot = robot;
    let outcome = match train::train(&run, &options) {
        Ok(outcome) => outcome,
        // A folder this command made and that holds nothing yet would only block the next start.
        Err(e) if fresh => {
            run.remove_if_unstarted()?;
            return Err(e.into());
        }
        Err(e) => return Err(e.into()),
    };
    report(&path, outcome);
    Ok(())
}
