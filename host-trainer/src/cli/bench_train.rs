//! `bex bench train`: environment steps per second of each algo's training loop, as a table.
//!
//! Measured after a warm-up (learning started, buffers and allocator warm), one gradient step per
//! environment step (G of them with `--preset paper`, which also sets N, M and H as `bex train
//! --preset paper` does; the table then gives the SAC updates per second too), no evaluation or
//! checkpoints: the loop of `bex train` and nothing else. With
//! `--seeds K` the loop of `bex train --seeds 0,..,K-1` (seeds 0 to K - 1 in one process, in
//! run folders under the temporary directory that are removed after), its rate in environment
//! steps of all seeds together.
use std::time::{Duration, Instant};

use anyhow::Result;

use crate::config::{Algo, Config, Preset};
use crate::run::RunDir;
use crate::train::{self, Options, Progress, Trainer};

use super::bench::process_cpu_time;

/// The most seeds one benchmark process trains together (each has its own run folder).
const MAX_SEEDS: u64 = 1024;

#[derive(clap::Args)]
pub struct TrainArgs {
    /// Task to train on.
    #[arg(long, default_value = "HalfCheetah-v4")]
    task: String,
    /// Algos to measure (repeat the flag) [default: all six].
    #[arg(long = "algo", value_enum)]
    algos: Vec<Algo>,
    /// Environment steps before timing starts (learning starts at 100).
    #[arg(long, default_value_t = 500)]
    warmup: u64,
    /// Environment steps timed.
    #[arg(long, default_value_t = 1000)]
    steps: u64,
    /// Threads for torch's CPU ops (with --seeds split as `bex train --seeds` splits them)
    #[arg(long, default_value_t = 2)]
    threads: i32,
    /// cpu, or cuda where libtorch has CUDA.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Seeds trained together in one process, as `bex train --seeds` does (1: `bex train`).
    #[arg(long, default_value_t = 1)]
    seeds: u64,
    /// Apply a named preset, as `bex train --preset` does (`paper`: N = 100, M = 5, H = 2 and
    /// G = 10 updates of every model per env step).
    #[arg(long, value_enum)]
    preset: Option<Preset>,
}

pub fn run(args: TrainArgs) -> Result<()> {
    anyhow::ensure!(
        args.steps >= 1 && args.threads >= 1,
        "--steps and --threads must be at least 1"
    );
    anyhow::ensure!(
        (1..=MAX_SEEDS).contains(&args.seeds),
        "--seeds must be in [1, {MAX_SEEDS}]"
    );
    let device = super::train::parse_device(&args.device)?;
    train::tune_allocator();
    tch::set_num_threads(args.threads);
    tch::set_num_interop_threads(1);
    let algos = if args.algos.is_empty() {
        Algo::ALL.to_vec()
    } else {
        args.algos.clone()
    };
    if args.seeds > 1
        && let Some(algo) = algos.iter().find(|a| !crate::multi::supports(**a))
    {
        return Err(crate::multi::MultiError::Algo(*algo).into());
    }
    println!(
        "{:<16} {:<12} {:>8} {:>12} {:>14} {:>17} {:>10} {:>6}",
        "task",
        "algo",
        "threads",
        "env steps/s",
        "ms per step",
        "CPU ms/seed-step",
        "updates/s",
        "seeds"
    );
    for algo in algos {
        let config = Config {
            task: args.task.clone(),
            algo,
            steps: args
                .warmup
                .checked_add(args.steps)
                .ok_or_else(|| anyhow::anyhow!("--warmup plus --steps overflows"))?,
            ..Config::with_preset(args.preset)
        };
        let (seconds, cpu) = if args.seeds == 1 {
            let mut trainer = Trainer::new(&config, device)?;
            for _ in 0..args.warmup {
                trainer.step()?;
            }
            let (start, cpu) = (Instant::now(), process_cpu_time());
            for _ in 0..args.steps {
                trainer.step()?;
            }
            (start.elapsed().as_secs_f64(), process_cpu_time() - cpu)
        } else {
            let workers = crate::multi::Workers::new(args.threads as usize, args.seeds as usize);
            tch::set_num_threads(workers.torch_threads as i32);
            let timed = time_seeds(&config, args.seeds, workers.workers, device, &args)?;
            tch::set_num_threads(args.threads);
            timed
        };
        let seed_steps = args.steps as f64 * args.seeds as f64;
        // SAC's gradient updates (critics, actor and temperature together), all seeds.
        let updates = seed_steps * config.updates_per_step as f64;
        println!(
            "{:<16} {:<12} {:>8} {:>12.1} {:>14.2} {:>17.2} {:>10.1} {:>6}",
            args.task,
            algo.name(),
            args.threads,
            seed_steps / seconds,
            1e3 * seconds / args.steps as f64,
            1e3 * cpu.as_secs_f64() / seed_steps,
            updates / seconds,
            args.seeds
        );
    }
    Ok(())
}

/// Wall seconds and process CPU time of `args.steps` steps of seeds 0 to `seeds` - 1 of `config`
/// in one process, in `workers` groups ([`crate::multi::Workers`]), after `args.warmup`.
fn time_seeds(
    config: &Config,
    seeds: u64,
    workers: usize,
    device: tch::Device,
    args: &TrainArgs,
) -> Result<(f64, Duration)> {
    let root =
        std::env::temp_dir().join(format!("bex-bench-{}-{}", std::process::id(), config.algo));
    let runs = (0..seeds)
        .map(|seed| {
            let config = Config {
                seed,
                ..config.clone()
            };
            RunDir::create(&root.join(format!("s{seed}")), &config)
        })
        .collect::<Result<Vec<_>, _>>();
    let options = Options {
        device,
        progress: Progress::Silent,
        stop_after: None,
    };
    let seconds = runs.map_err(anyhow::Error::from).and_then(|runs| {
        Ok(crate::multi::time_steps(
            runs,
            &options,
            workers,
            args.warmup,
            args.steps,
            process_cpu_time,
        )?)
    });
    let _ = std::fs::remove_dir_all(&root);
    seconds
}
