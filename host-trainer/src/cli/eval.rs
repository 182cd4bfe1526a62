//! `bex eval`: the deterministic policy of a saved run for N episodes, as a summary.
use std::path::PathBuf;

use anyhow::Result;

use crate::{eval, metrics, run, tasks};

#[derive(clap::Args)]
pub struct Args {
    /// The run directory (runs/<name>).
    #[arg(long)]
    run: PathBuf,
    /// A checkpoint file of that run [default: its latest].
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Episodes to run.
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// Seed of the first episode's reset (episode k uses seed + k).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print the summary as one JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

pub fn run(args: Args) -> Result<()> {
    anyhow::ensure!(args.episodes >= 1, "--episodes must be at least 1");
    let loaded = run::load_run(&args.run, args.checkpoint.as_deref())?;
    let mut task = tasks::make(&loaded.task_id)?;
    let returns = eval::evaluate(&loaded.actor, &mut task, args.episodes, args.seed)?;
    let (mean, std) = metrics::mean_std(&returns);
    let (min, max) = returns
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &r| {
            (lo.min(r), hi.max(r))
        });
    if args.json {
        let summary = serde_json::json!({
            "run": args.run, "task": loaded.task_id, "algo": loaded.config.algo.name(), "step": loaded.step,
            "episodes": args.episodes, "return_mean": mean, "return_std": std, "return_min": min,
            "return_max": max, "returns": returns,
        });
        println!("{summary}");
    } else {
        println!(
            "{:<24} {:<12} {:>10} {:>9} {:>10} {:>10} {:>10} {:>10}",
            "task", "algo", "step", "episodes", "mean", "std", "min", "max"
        );
        println!(
            "{:<24} {:<12} {:>10} {:>9} {:>10.1} {:>10.1} {:>10.1} {:>10.1}",
            loaded.task_id,
            loaded.config.algo.name(),
            loaded.step,
            args.episodes,
            mean,
            std,
            min,
            max
        );
    }
    Ok(())
}
