//! `bex`: the researcher's command line (train, evaluate, plot, tabulate, export, check tasks).
use anyhow::Result;
use clap::{Parser, Subcommand};
use std::io::Write;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "bex",
    version,
    about = "SAC with bounded exploration, from MuJoCo to int8 on a microcontroller",
    after_help = "Exit codes: 0 ok; 1 error (one line on stderr, never a backtrace); 2 usage; \
                  11 disk full (the file named is left as it was, and a run resumes from its \
                  last checkpoint with --resume); \
                  12 the controller in the loop (--explorer) was lost and not reached again; \
                  13 it refused the pushes; \
                  14 a tick over its deadline with --on-deadline-miss stop; \
                  15 the model cannot run on the controller (12 to 14: the run resumes with --resume); \
                  141 stdout closed early (SIGPIPE, after every output file was written)."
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
    /// Quantise a trained run into one integer weights file for the robot, and report its error.
    Export(Box<bex::cli::export::Args>),
    /// Measure throughput and print it as a table.
    #[command(subcommand)]
    Bench(bex::cli::bench::Bench),
    /// Plot learning curves of runs (mean and spread over seeds) as PNG or SVG.
    Plot(bex::cli::plot::Args),
    /// Tabulate runs as the paper's Table 1 (Markdown, optionally CSV).
    Table(bex::cli::table::Args),
    /// Each method against a baseline per task: intervals over seeds, P(improvement), power.
    ///
    /// Per task and method: Welch and bootstrap 95 % intervals of the difference to the baseline,
    /// the probability of improvement, the seeds 80 % power would need, the exploration
    /// diagnostics; escape rates with Fisher's exact test (--escape), the aggregate across tasks
    /// (--aggregate), the paper's Table 1 beside bex's runs (--paper).
    Compare(bex::cli::compare::Args),
    /// Run a study (grid of tasks, algos, seeds, config values) locally or as a Slurm job array.
    #[command(subcommand)]
    Sweep(bex::cli::sweep::Sweep),
    /// Render episodes of runs or exported policies headless to a GIF or MP4 (several: a grid).
    Record(Box<bex::cli::record::Args>),
}

fn main() -> ExitCode {
    quiet_on_closed_stdout();
    let cli = Cli::parse();
    match run(cli.command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // One message for a full disk, whichever writer met it and however it was wrapped.
            let cause: &(dyn std::error::Error + 'static) = e.as_ref();
            if let Some(full) = bex::fsio::disk_full_in(cause) {
                // Not eprintln!: a stderr on the full disk (a sweep's log) must not turn this
                // into a panic.
                let _ = writeln!(std::io::stderr(), "bex: {full}");
                return ExitCode::from(bex::fsio::DISK_FULL_EXIT);
            }
            // A full disk met outside the writers that name their file: the whole message.
            if e.chain().any(|cause| {
                cause
                    .downcast_ref::<std::io::Error>()
                    .is_some_and(bex::fsio::is_disk_full)
            }) {
                let _ = writeln!(std::io::stderr(), "bex: disk full: {e:#}");
                return ExitCode::from(bex::fsio::DISK_FULL_EXIT);
            }
            // The controller in the loop's failures each have their own code (README's "Exit
            // codes").
            // (`TrainError::Robot` is transparent: the failure is the variant, not a source.)
            if let Some(failure) = e.chain().find_map(robot_failure) {
                eprintln!("bex: {e:#}");
                return ExitCode::from(failure.exit_code());
            }
            // Display, not Debug: with RUST_BACKTRACE set, anyhow's Debug prints a stack trace,
            // and a user's mistake is a message, not a bug.
            eprintln!("bex: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// The controller-in-the-loop failure `cause` is or carries (`TrainError::Robot` is transparent:
/// the failure is its variant, not its source).
fn robot_failure<'a>(
    cause: &'a (dyn std::error::Error + 'static),
) -> Option<&'a bex::robot::RobotFailure> {
    match cause.downcast_ref() {
        Some(bex::train::TrainError::Robot(failure)) => Some(failure),
        _ => cause.downcast_ref(),
    }
}

/// Restores the default action of SIGPIPE (Rust ignores it, so a `println!` into a closed pipe
/// panics): `bex table | head -1` then ends quietly as other Unix tools do. Every command writes
/// its output files before it prints, so a closed stdout never costs a file.
fn quiet_on_closed_stdout() {
    // SAFETY: called first in main, before any thread starts; SIG_DFL is a valid disposition.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn run(command: Command) -> Result<()> {
    match command {
        Command::Rollout(args) => bex::cli::rollout::run(args),
        Command::Train(args) => bex::cli::train::run(*args),
        Command::Eval(args) => bex::cli::eval::run(args),
        Command::Export(args) => bex::cli::export::run(*args),
        Command::Bench(bench) => bex::cli::bench::run(bench),
        Command::Plot(args) => bex::cli::plot::run(args),
        Command::Table(args) => bex::cli::table::run(args),
        Command::Compare(args) => bex::cli::compare::run(args),
        Command::Sweep(command) => bex::cli::sweep::run(command),
        Command::Record(args) => bex::cli::record::run(*args),
    }
}
