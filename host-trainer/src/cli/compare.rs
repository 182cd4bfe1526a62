//! `bex compare`: each method against a baseline per task, with Welch and bootstrap 95 % intervals
//! over seeds, the probability of improvement, the seeds 80 % power would need and the exploration
//! diagnostics; with `--escape`, escape rates and Fisher's exact test; with `--aggregate`, the
//! interquartile mean and probability of improvement across tasks; with `--paper`, the paper's
//! Table 1 beside bex's runs (Markdown on stdout, one table per block).
use std::path::PathBuf;

use anyhow::{Result, bail};

use crate::compare;

#[derive(clap::Args)]
#[command(
    after_help = "Every bootstrap resamples 10 000 times from a fixed seed, so the same runs print \
                  the same intervals. With 3-5 seeds the bootstrap interval is too narrow (it takes \
                  the seeds for the population): read it beside Welch's. Seeds for 80 % power: \
                  n = ceil(2 (1.96 + 0.84)² σ² / Δ²), σ the pooled sd, at least 2 (the exact t \
                  calculation adds 1-3 when n is small)."
)]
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
    /// Also a table of escape rates on TASK for a bimodal outcome: per method the runs whose final
    /// return is above THRESHOLD, and the two-sided p of Fisher's exact test of the 2 × 2 table
    /// against the baseline. Repeatable: `--escape Hopper-v4=450`.
    #[arg(long, value_name = "TASK=THRESHOLD", value_parser = parse_escape)]
    escape: Vec<(String, f64)>,
    /// Also the aggregate across tasks (Agarwal et al. 2021): each run's final return over its
    /// task's mean sb3-sac final return (tasks without sb3-sac runs are left out and named), per
    /// method the interquartile mean, and the probability of improvement over the baseline averaged
    /// over tasks, with stratified bootstrap 95 % intervals.
    #[arg(long)]
    aggregate: bool,
    /// Instead of the comparison, the paper's Table 1 from FILE (docs/paper-table1.toml) in its
    /// layout, each cell beside bex's final return at the runs given (mean ± sd over seeds, seeds,
    /// steps) or "not run".
    #[arg(long, value_name = "FILE", conflicts_with_all = ["escape", "aggregate", "baseline"])]
    paper: Option<PathBuf>,
}

/// `Hopper-v4=450` as (`Hopper-v4`, 450).
fn parse_escape(text: &str) -> Result<(String, f64), String> {
    let (task, threshold) = text
        .split_once('=')
        .ok_or_else(|| format!("`{text}` is not TASK=THRESHOLD"))?;
    let threshold: f64 = threshold
        .trim()
        .parse()
        .map_err(|_| format!("`{threshold}` is not a number"))?;
    if task.trim().is_empty() || !threshold.is_finite() {
        return Err(format!("`{text}` is not TASK=THRESHOLD"));
    }
    Ok((task.trim().to_string(), threshold))
}

pub fn run(args: Args) -> Result<()> {
    if args.last == 0 {
        bail!("--last must be at least 1 evaluation");
    }
    // Read the paper's table first: a bad file is an error before any run is read.
    let paper = args
        .paper
        .as_deref()
        .map(compare::paper::load)
        .transpose()?;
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
    if let Some(paper) = paper {
        print!("{}", compare::paper::markdown(&paper, &groups, args.last)?);
        return Ok(());
    }
    for (task, _) in &args.escape {
        if !groups.iter().any(|g| &g.task == task) {
            bail!("--escape {task}: no run of that task is loaded");
        }
    }
    let aggregate = args
        .aggregate
        .then(|| compare::aggregate(&groups, &args.baseline, args.last));
    if aggregate.as_ref().is_some_and(|a| a.rows.is_empty()) {
        bail!(
            "--aggregate: no task has a {} run to normalise by",
            compare::REFERENCE
        );
    }
    print!("{}", compare::markdown(&groups, &args.baseline, args.last));
    for (task, threshold) in &args.escape {
        println!();
        print!(
            "{}",
            compare::escape_markdown(&groups, task, *threshold, &args.baseline, args.last)
        );
    }
    if let Some(aggregate) = aggregate {
        println!();
        print!(
            "{}",
            compare::aggregate_markdown(&aggregate, &args.baseline)
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::parse_escape;

    #[test]
    fn escape_is_task_equals_threshold() {
        assert_eq!(
            parse_escape("Hopper-v4=450"),
            Ok(("Hopper-v4".into(), 450.0))
        );
        assert_eq!(parse_escape("Ant-v4=-12.5"), Ok(("Ant-v4".into(), -12.5)));
        for bad in ["Hopper-v4", "=450", "Hopper-v4=high", "Hopper-v4=inf"] {
            assert!(parse_escape(bad).is_err(), "{bad}");
        }
    }
}
