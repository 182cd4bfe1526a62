//! `bex`: the researcher's command line (train, evaluate, plot, tabulate, export, check tasks).
use anyhow::Result;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "bex",
    version,
    about = "SAC with bounded exploration, from MuJoCo to int8 on a microcontroller"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Step a task from a given state with given actions and print every step as JSON Lines.
    Rollout(bex::cli::rollout::Args),
    /// Train one run (SAC, SAC+BE, SAC+QU, SAC+MVE(+BE/+QU)) into runs/<name>.
    Train(Box<bex::cli::train::Args>),
    /// Evaluate a trained run's deterministic policy.
    Eval(bex::cli::eval::Args),
    /// Quantise a trained run into one int8 weights file for the robot, and report its error.
    Export(Box<bex::cli::export::Args>),
    /// Measure throughput and print it as a table.
    #[command(subcommand)]
    Bench(bex::cli::bench::Bench),
    /// Plot learning curves of runs (mean and spread over seeds) as PNG or SVG.
    Plot(bex::cli::plot::Args),
    /// Tabulate runs as the paper's Table 1 (Markdown, optionally CSV).
    Table(bex::cli::table::Args),
    /// Each method against a baseline per task: Welch 95 % intervals over seeds, exploration diagnostics.
    Compare(bex::cli::compare::Args),
    /// Run a study (grid of tasks, algos, seeds, config values) locally or as a Slurm job array.
    #[command(subcommand)]
    Sweep(bex::cli::sweep::Sweep),
}

fn main() -> Result<()> {
    match Cli::parse().command {
        Command::Rollout(args) => bex::cli::rollout::run(args),
        Command::Train(args) => bex::cli::train::run(*args),
        Command::Eval(args) => bex::cli::eval::run(args),
        Command::Export(args) => bex::cli::export::run(*args),
        Command::Bench(bench) => bex::cli::bench::run(bench),
        Command::Plot(args) => bex::cli::plot::run(args),
        Command::Table(args) => bex::cli::table::run(args),
        Command::Compare(args) => bex::cli::compare::run(args),
        Command::Sweep(command) => bex::cli::sweep::run(command),
    }
}
