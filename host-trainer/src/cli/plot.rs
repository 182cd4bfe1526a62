//! `bex plot`: learning curves of one or many runs (mean and spread over seeds), as PNG or SVG.
use crate::plot;
use anyhow::Result;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Run directories, or folders of run directories (each with config.toml and metrics.csv).
    #[arg(long, num_args = 1.., required = true)]
    runs: Vec<PathBuf>,
    /// Image to write; the format follows the extension, .png or .svg.
    #[arg(long)]
    out: PathBuf,
}

pub fn run(args: Args) -> Result<()> {
    let runs = plot::load_runs(&args.runs)?;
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
