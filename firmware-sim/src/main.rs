//! `firmware-sim`: run a bex weights file in closed loop with MuJoCo and report latency and returns.
use clap::Parser;
use firmware_sim::Args;
use std::io::Write;

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    // Ctrl-C stops at the next tick; the PIL session's drop then stops QEMU and removes its FIFOs.
    if let Err(e) = ctrlc::set_handler(firmware_sim::interrupt) {
        eprintln!("firmware-sim: warning: cannot install the Ctrl-C handler ({e})");
    }
    let code = match firmware_sim::run(&args) {
        Ok(report) => {
            // The file first, then stdout: a closed stdout must never cost the report.
            let written = args
                .report
                .as_ref()
                .map(|path| firmware_sim::write_report(&report, path))
                .transpose();
            let printed = print_table(&report);
            match written {
                Ok(_) if printed.is_err() => {
                    eprintln!("firmware-sim: cannot write to stdout");
                    firmware_sim::ExitCode::Failure
                }
                Ok(_) => {
                    let verdict = report.verdict();
                    if let Some(message) = verdict.message {
                        eprintln!("firmware-sim: {message}");
                    }
                    verdict.code
                }
                Err(e) => {
                    // A full disk is one message naming the file, whatever wraps it.
                    match bex_core::export::disk_full_in(&e) {
                        Some(full) => eprintln!("firmware-sim: {full}"),
                        None => eprintln!("firmware-sim: {e}"),
                    }
                    e.exit_code()
                }
            }
        }
        Err(e) => {
            eprintln!("firmware-sim: {e}");
            e.exit_code()
        }
    };
    std::process::ExitCode::from(code.code())
}

/// Prints the report's table. A reader that closed stdout early (`firmware-sim ... | head -3`)
/// has what it wanted, so a broken pipe is not an error (`print!` would panic): the run's outcome
/// is still the exit code. SIGPIPE stays ignored here: the PIL session's FIFOs must fail as
/// errors, not kill the process and leave QEMU running.
fn print_table(report: &firmware_sim::Report) -> std::io::Result<()> {
    let mut out = std::io::stdout().lock();
    match write!(out, "{report}").and_then(|()| out.flush()) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(e),
        _ => Ok(()),
    }
}
