//! `bex bench train`: environment steps per second of each algo's training loop, as a table.
//!
//! Measured after a warm-up (learning started, buffers and allocator warm), one gradient step per
//! environment step, no evaluation or checkpoints: the loop of `bex train` and nothing else.
use std::time::Instant;

use anyhow::Result;

use crate::config::{Algo, Config};
use crate::train::{self, Trainer};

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
    /// Threads for torch's CPU ops.
    #[arg(long, default_value_t = 2)]
    threads: i32,
    /// cpu, or cuda where libtorch has CUDA.
    #[arg(long, default_value = "cpu")]
    device: String,
}

pub fn run(args: TrainArgs) -> Result<()> {
    anyhow::ensure!(
        args.steps >= 1 && args.threads >= 1,
        "--steps and --threads must be at least 1"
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
        "{:<16} {:<12} {:>8} {:>12} {:>14}",
        "task", "algo", "threads", "env steps/s", "ms per step"
    );
    for algo in algos {
        let config = Config {
            task: args.task.clone(),
            algo,
            steps: args
                .warmup
                .checked_add(args.steps)
                .ok_or_else(|| anyhow::anyhow!("--warmup plus --steps overflows"))?,
            ..Config::default()
        };
        let mut trainer = Trainer::new(&config, device)?;
        for _ in 0..args.warmup {
            trainer.step()?;
        }
        let start = Instant::now();
        for _ in 0..args.steps {
            trainer.step()?;
        }
        let seconds = start.elapsed().as_secs_f64();
        println!(
            "{:<16} {:<12} {:>8} {:>12.1} {:>14.2}",
            args.task,
            algo.name(),
            args.threads,
            args.steps as f64 / seconds,
            1e3 * seconds / args.steps as f64
        );
    }
    Ok(())
}
