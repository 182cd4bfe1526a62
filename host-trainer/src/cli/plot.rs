//! `bex plot`: learning curves of one or many runs (mean and spread over seeds), as PNG or SVG.
use crate::plot;
use anyhow::Result;
use std::path::PathBuf;

/// Which runs to read: `--runs` or `--study` (shared by `bex plot` and `bex table`).
#[derive(clap::Args)]
pub struct Runs {
    /// Run directories, or folders of run directories (each with config.toml and metrics.csv).
    #[arg(long, num_args = 1.., required_unless_present = "study")]
    runs: Vec<PathBuf>,
    /// A study file instead of --runs: its runs that have evaluations (`bex sweep`).
    #[arg(long, conflicts_with = "runs")]
    study: Option<PathBuf>,
}

impl Runs {
    /// The evaluation curves of the runs named; runs of one task and algo that differ in more
    /// than the seed are labelled by what differs (`sac-be draws=1`).
    pub fn load(&self) -> Result<Vec<plot::RunCurve>> {
        Ok(match &self.study {
            Some(study) => crate::sweep::curves(&crate::sweep::Study::load(study)?)?,
            None => {
                let mut runs = plot::load_runs(&self.runs)?;
                crate::compare::label_settings(&mut runs)?;
                runs
            }
        })
    }
}

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    runs: Runs,
    /// Image to write; the format follows the extension, .png or .svg.
    #[arg(long)]
    out: PathBuf,
}

pub fn run(args: Args) -> Result<()> {
    let runs = args.runs.load()?;
    plot::plot(&runs, &args.out)?;
    let groups = plot::group_curves(&runs);
    println!(
        "{}: {} runs in {} (task, method) groups",
        args.out.display(),
        runs.len(),
        groups.len()
    );
    Ok(())
}
