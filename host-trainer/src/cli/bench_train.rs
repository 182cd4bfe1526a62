//! `bex bench train`: environment steps per second of each algo's training loop, as a table.
//!
//! Measured after a warm-up (learning started, buffers and allocator warm), one gradient step per
//! environment step (G of them with `--preset paper`, which also sets N, M and H as `bex train
//! --preset paper` does; the table then gives the SAC updates per second too), no evaluation or
//! checkpoints: the loop of `bex train` and nothing else. With
//! `--seeds K` the loop of `bex train --seeds 0,..,K-1` (seeds 0 to K - 1 in one process), its
//! rate in environment steps of all seeds together.
use anyhow::Result;

use crate::config::{Algo, Config, Preset};
use crate::train;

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
        // Seeds 0 to K - 1 in `workers` groups, as `bex train --seeds` trains them (K = 1: `bex
        // train`), its threads split the same way.
        let workers = train::Workers::new(args.threads as usize, args.seeds as usize);
        tch::set_num_threads(workers.torch_threads as i32);
        let configs: Vec<Config> = (0..args.seeds)
            .map(|seed| Config {
                seed,
                ..config.clone()
            })
            .collect();
        let (seconds, cpu) = train::time_steps(
            &configs,
            device,
            workers.workers,
            args.warmup,
            args.steps,
            process_cpu_time,
        )?;
        tch::set_num_threads(args.threads);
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
