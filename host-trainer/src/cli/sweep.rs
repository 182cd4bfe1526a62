//! `bex sweep plan|run|slurm|status`: a study file to finished runs, on this machine or on Slurm.
use std::path::PathBuf;

use anyhow::{Context, Result, bail};

use crate::sweep::status::{self, State};
use crate::sweep::{Study, pool, slurm};

#[derive(clap::Subcommand)]
pub enum Sweep {
    /// Print the study's runs (name and what differs) and their count; writes nothing.
    Plan {
        /// Study file (TOML: runs_dir, threads, preset, [base], [grid]).
        study: PathBuf,
    },
    /// Run the study on this machine: a pool of `bex train --resume` processes.
    Run {
        study: PathBuf,
        /// Runs trained at once.
        #[arg(long, default_value_t = 1)]
        jobs: usize,
    },
    /// Write the study's sbatch script (a job array, one index per run) and optionally submit it.
    Slurm(Box<SlurmArgs>),
    /// Done / running / waiting / failed per run and in total, from the run markers alone.
    Status { study: PathBuf },
}

#[derive(clap::Args)]
pub struct SlurmArgs {
    study: PathBuf,
    /// Partition (sbatch --partition).
    #[arg(long)]
    partition: Option<String>,
    /// Wall time per array task, [D-]HH:MM:SS (sbatch --time).
    #[arg(long)]
    time: Option<String>,
    /// CPUs per task [default: the study's threads].
    #[arg(long)]
    cpus_per_task: Option<usize>,
    /// Memory per task, e.g. 8G (sbatch --mem).
    #[arg(long)]
    mem: Option<String>,
    /// Account to charge (sbatch --account).
    #[arg(long)]
    account: Option<String>,
    /// Array tasks running at once (the array's % limit).
    #[arg(long, default_value_t = 32)]
    max_running: usize,
    /// Seconds before the wall time at which a task checkpoints and requeues itself.
    #[arg(long, default_value_t = 300)]
    signal_before: u64,
    /// Where to write the script [default: <runs_dir>/<study>.sbatch].
    #[arg(long)]
    out: Option<PathBuf>,
    /// Submit the script with sbatch and print the job id.
    #[arg(long)]
    submit: bool,
}

pub fn run(command: Sweep) -> Result<()> {
    match command {
        Sweep::Plan { study } => plan(&Study::load(&study)?),
        Sweep::Run { study, jobs } => run_pool(&Study::load(&study)?, jobs),
        Sweep::Slurm(args) => run_slurm(*args),
        Sweep::Status { study } => print_status(&Study::load(&study)?),
    }
}

fn plan(study: &Study) -> Result<()> {
    println!(
        "study {} ({}): {} runs into {}, {} threads each",
        study.name,
        study.path.display(),
        study.runs.len(),
        study.runs_dir.display(),
        study.threads
    );
    for (i, run) in study.runs.iter().enumerate() {
        match &run.robot {
            None => println!("{i:>4}  {}  steps={}", run.name, run.config.steps),
            Some(spec) => println!(
                "{i:>4}  {}  steps={}  explorer={} push_every={}",
                run.name, run.config.steps, spec.explorer, spec.push_every
            ),
        }
    }
    println!("{} runs", study.runs.len());
    Ok(())
}

fn run_pool(study: &Study, jobs: usize) -> Result<()> {
    if jobs == 0 {
        bail!("--jobs must be at least 1");
    }
    study.prepare()?;
    let bex = std::env::current_exe().context("cannot find the bex binary to start runs with")?;
    let summary = pool::run(study, jobs, &bex)?;
    eprintln!(
        "study {}: {} runs: {} done, {} failed, {} stopped, {} not started",
        study.name,
        summary.total,
        summary.done,
        summary.failed.len(),
        summary.stopped,
        summary.not_started
    );
    for (name, tail) in &summary.failed {
        eprintln!("--- {name} failed; the last lines of its log:\n{tail}");
    }
    if !summary.failed.is_empty() {
        bail!(
            "{} runs failed twice (FAILED marks them; the next `bex sweep run` retries them)",
            summary.failed.len()
        );
    }
    if summary.interrupted {
        bail!("stopped; the same command continues every run from its checkpoint");
    }
    Ok(())
}

fn run_slurm(args: SlurmArgs) -> Result<()> {
    let study = Study::load(&args.study)?;
    let options = slurm::Options {
        partition: args.partition,
        time: args.time,
        cpus_per_task: args.cpus_per_task,
        mem: args.mem,
        account: args.account,
        max_running: args.max_running,
        signal_before_s: args.signal_before,
    };
    options.validate()?;
    let script_path = args
        .out
        .unwrap_or_else(|| slurm::default_script_path(&study));
    // Every check before anything is written.
    if args.submit {
        if slurm::on_path("sbatch").is_none() {
            return Err(slurm::SlurmError::SbatchNotFound(script_path).into());
        }
        if slurm::on_path("bex").is_none() {
            return Err(slurm::SlurmError::BexNotOnPath.into());
        }
    }
    study.prepare()?;
    std::fs::create_dir_all(study.runs_dir.join(".slurm"))
        .with_context(|| format!("cannot create {}", study.runs_dir.display()))?;
    crate::run::write_atomic(&script_path, slurm::script(&study, &options).as_bytes())?;
    eprintln!(
        "{}: a job array of {} runs",
        script_path.display(),
        study.runs.len()
    );
    if args.submit {
        let job = slurm::submit(&script_path)?;
        println!("{job}");
        eprintln!(
            "submitted job array {job}; `bex sweep status {}` shows progress",
            study.path.display()
        );
    } else {
        eprintln!(
            "submit it with: sbatch {}   (bex must be on PATH there)",
            script_path.display()
        );
    }
    Ok(())
}

fn print_status(study: &Study) -> Result<()> {
    let all = status::study(study);
    let width = study.runs.iter().map(|r| r.name.len()).max().unwrap_or(0);
    for (run, s) in study.runs.iter().zip(&all) {
        let mut line = format!(
            "{:width$}  {:<8} {:>10}/{}",
            run.name, s.state, s.step, s.steps
        );
        if s.state == State::Running
            && let Some(eta) = s.eta_s()
        {
            line.push_str(&format!("  ETA {}", status::duration(eta)));
        }
        if let Some(failure) = &s.failure
            && s.state == State::Failed
        {
            line.push_str(&format!("  {failure}"));
        }
        println!("{line}");
    }
    let count = |state| all.iter().filter(|s| s.state == state).count();
    println!(
        "{} runs: {} done, {} running, {} waiting, {} failed",
        all.len(),
        count(State::Done),
        count(State::Running),
        count(State::Waiting),
        count(State::Failed)
    );
    Ok(())
}
