//! `firmware-sim`: run a bex weights file in closed loop with MuJoCo and report latency and returns.
use clap::Parser;
use firmware_sim::Args;

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    // Ctrl-C stops at the next tick; the PIL session's drop then stops QEMU and removes its FIFOs.
    if let Err(e) = ctrlc::set_handler(firmware_sim::interrupt) {
        eprintln!("firmware-sim: warning: cannot install the Ctrl-C handler ({e})");
    }
    let code = match firmware_sim::run(&args) {
        Ok(report) => {
            print!("{report}");
            let written = args
                .report
                .as_ref()
                .map(|path| firmware_sim::write_report(&report, path))
                .transpose();
            match written {
                Ok(_) => {
                    let verdict = report.verdict();
                    if let Some(message) = verdict.message {
                        eprintln!("firmware-sim: {message}");
                    }
                    verdict.code
                }
                Err(e) => {
                    eprintln!("firmware-sim: {e}");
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
