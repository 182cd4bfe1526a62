//! `bex compare`: each method against a baseline per task, with Welch 95 % intervals over seeds and
//! the exploration diagnostics (Markdown on stdout).
use std::path::PathBuf;

use anyhow::{Result, bail};

use crate::compare;

#[derive(clap::Args)]
pub struct Args {
    /// Run directories, or folders of run directories (each with config.toml and metrics.csv).
    #[arg(long, num_args = 1.., required_unless_present = "study")]
    runs: Vec<PathBuf>,
    /// A study file instead of --runs: its runs that have evaluations (`bex sweep`).
    #[arg(long, conflicts_with = "runs")]
    study: Option<PathBuf>,
    /// The algo every other method of the same task is compared with.
    #[arg(long, default_value = "sac")]
    baseline: String,
    /// Evaluations at the end of each run whose mean is its final return (the paper: the last 10).
    #[arg(long, default_value_t = 10)]
    last: usize,
}

pub fn run(args: Args) -> Result<()> {
    if args.last == 0 {
        bail!("--last must be at least 1 evaluation");
    }
    let paths = match &args.study {
        Some(study) => crate::sweep::Study::load(study)?
            .runs
            .into_iter()
            .map(|run| run.dir)
            .filter(|dir| dir.join("metrics.csv").is_file())
            .collect(),
        None => args.runs.clone(),
    };
    if paths.is_empty() {
        bail!("the study has no runs with evaluations yet");
    }
    let (runs, pending) = compare::load(&paths)?;
    for dir in &pending {
        eprintln!(
            "bex compare: {} has no evaluations yet; left out",
            dir.display()
        );
    }
    if runs.is_empty() {
        bail!("none of the runs has an evaluation yet");
    }
    let groups = compare::groups(&runs);
    print!("{}", compare::markdown(&groups, &args.baseline, args.last));
    Ok(())
}
