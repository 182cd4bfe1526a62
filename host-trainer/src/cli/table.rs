//! `bex table`: the paper's Table 1 (mean ± std over the last evaluations, per task and method)
//! as Markdown on stdout and, optionally, CSV.
use crate::table;
use anyhow::{Result, bail};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    runs: super::plot::Runs,
    /// Also write the table as CSV to this file (atomically).
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Evaluations at the end of each run to average (the paper: the last 10).
    #[arg(long, default_value_t = 10)]
    last: usize,
    /// Which axis lists the methods: methods as rows (the paper's Table 1) or tasks as rows.
    #[arg(long, value_enum, default_value_t = table::Layout::Methods)]
    rows: table::Layout,
}

pub fn run(args: Args) -> Result<()> {
    if args.last == 0 {
        bail!("--last must be at least 1 evaluation");
    }
    if let Some(path) = &args.csv {
        crate::preflight::output_path(path)?;
    }
    let runs = args.runs.load()?;
    let cells = table::cells(&runs, args.last)?;
    // The file first: a closed stdout ends the process at the print.
    if let Some(path) = &args.csv {
        table::write_csv(&cells, path)?;
    }
    print!("{}", table::markdown(&cells, args.rows));
    Ok(())
}
