//! The local pool: a study's runs on this machine's cores, each its own `bex train --resume`
//! process, so a crash loses one run and never the pool.
//!
//! Finished runs are skipped, a run whose lock another process holds is waited for, a failed run is
//! retried once and then marked `FAILED` with its log's last lines in the summary. Ctrl-C (or
//! SIGTERM) sends SIGTERM to every child, which stops at its next episode end with a checkpoint; a
//! second Ctrl-C kills them at once (they resume from their last checkpoint). Children live in
//! their own process group (the terminal's Ctrl-C reaches the pool only) and get SIGTERM when the
//! pool dies, so a killed pool leaves no orphan training on. Rerunning the same command continues
//! where every run stopped.
use std::collections::VecDeque;
use std::fs::{File, OpenOptions};
use std::io::{self, Read, Seek, SeekFrom};
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

use super::status::{self, State};
use super::{FAILED, LOG, Study};

/// Attempts per run in one pool invocation (the first and one retry).
const ATTEMPTS: u32 = 2;
/// Lines of a failed run's log shown in the summary.
const TAIL_LINES: usize = 12;

/// How a pool ended: every run's final word in this invocation.
#[derive(Debug, Default)]
pub struct Summary {
    pub total: usize,
    /// Finished (including those finished before).
    pub done: usize,
    /// Failed twice: (name, the log's last lines).
    pub failed: Vec<(String, String)>,
    /// Stopped at a checkpoint (Ctrl-C or an outside SIGTERM); a rerun continues them.
    pub stopped: usize,
    /// Never started in this invocation (the pool was stopped first).
    pub not_started: usize,
    /// Whether the pool was asked to stop.
    pub interrupted: bool,
}

struct Active {
    run: usize,
    child: Child,
    log_from: u64,
    bar: ProgressBar,
    last_step: u64,
}

/// Runs every run of `study` not yet done, at most `jobs` at once, with `bex` as the trainer.
/// The run directories must have been prepared ([`Study::prepare`]).
pub fn run(study: &Study, jobs: usize, bex: &PathBuf) -> io::Result<Summary> {
    crate::stop::on_signals(&[libc::SIGINT, libc::SIGTERM])?;
    let bars = MultiProgress::with_draw_target(ProgressDrawTarget::stderr());
    let say = |line: String| {
        if bars.is_hidden() {
            eprintln!("{line}");
        } else {
            bars.println(line).ok();
        }
    };
    let mut summary = Summary {
        total: study.runs.len(),
        ..Summary::default()
    };
    let mut queue: VecDeque<usize> = VecDeque::new();
    for (i, run) in study.runs.iter().enumerate() {
        if status::of(run).state == State::Done {
            summary.done += 1;
        } else {
            queue.push_back(i);
        }
    }
    say(format!(
        "study {}: {} runs, {} done, {} to run with {jobs} at once (logs: <run>/{LOG})",
        study.name,
        summary.total,
        summary.done,
        queue.len()
    ));
    let width = study.runs.iter().map(|r| r.name.len()).max().unwrap_or(0);
    let mut attempts = vec![0u32; study.runs.len()];
    let mut active: Vec<Active> = Vec::new();
    let mut busy: Vec<usize> = Vec::new();
    let mut stopping = 0;
    let mut last_busy_check = Instant::now();
    loop {
        // Stop requests: the first stops the children at a checkpoint, the next kills them.
        let requests = crate::stop::requests();
        if requests > stopping {
            stopping = requests;
            summary.interrupted = true;
            let signal = if requests == 1 {
                say("stopping: every run stops at its next episode end with a checkpoint (Ctrl-C again to kill them now)".into());
                libc::SIGTERM
            } else {
                libc::SIGKILL
            };
            for a in &active {
                // SAFETY: kill(2) on the pid of a child this process spawned and has not reaped.
                unsafe { libc::kill(a.child.id() as libc::pid_t, signal) };
            }
            summary.not_started += queue.len() + busy.len();
            queue.clear();
            busy.clear();
        }

        // Runs another process held: take them back once free.
        if !busy.is_empty() && last_busy_check.elapsed() > Duration::from_secs(1) {
            last_busy_check = Instant::now();
            busy.retain(|&i| match status::of(&study.runs[i]).state {
                State::Running => true,
                State::Done => {
                    summary.done += 1;
                    false
                }
                _ => {
                    queue.push_back(i);
                    false
                }
            });
        }

        while active.len() < jobs && stopping == 0 {
            let Some(i) = queue.pop_front() else { break };
            let run = &study.runs[i];
            match status::of(run).state {
                State::Done => {
                    summary.done += 1;
                    continue;
                }
                State::Running => {
                    say(format!(
                        "{}: in use by another process; waiting for it",
                        run.name
                    ));
                    busy.push(i);
                    continue;
                }
                _ => {}
            }
            attempts[i] += 1;
            let started = spawn(study, i, bex)?;
            let bar = bars.add(ProgressBar::new(run.config.steps));
            bar.set_style(
                ProgressStyle::with_template(&format!(
                    "{{prefix:{width}}} [{{bar:24}}] {{pos}}/{{len}} {{msg}}"
                ))
                .expect("the template is valid")
                .progress_chars("=> "),
            );
            bar.set_prefix(run.name.clone());
            let retry = if attempts[i] > 1 { " (retry)" } else { "" };
            say(format!("{}: started{retry}", run.name));
            active.push(Active {
                run: i,
                child: started.0,
                log_from: started.1,
                bar,
                last_step: 0,
            });
        }

        let mut finished = Vec::new();
        for (k, a) in active.iter_mut().enumerate() {
            if let Some(exit) = a.child.try_wait()? {
                finished.push((k, exit));
                continue;
            }
            // Our own child: progress from its files, no lock probe.
            let run = &study.runs[a.run];
            let (step, steps_per_s) = status::progress(&run.dir);
            let eta = steps_per_s
                .filter(|r| *r > 0.0 && r.is_finite())
                .map(|r| status::duration(run.config.steps.saturating_sub(step) as f64 / r))
                .map(|d| format!("ETA {d}"))
                .unwrap_or_else(|| "ETA -".into());
            a.bar.set_position(step);
            a.bar.set_message(format!("running, {eta}"));
            if bars.is_hidden() && step != a.last_step {
                eprintln!(
                    "{}: running, step {step}/{}, {eta}",
                    run.name, run.config.steps
                );
            }
            a.last_step = step;
        }
        for (k, exit) in finished.into_iter().rev() {
            let a = active.swap_remove(k);
            let run = &study.runs[a.run];
            a.bar.finish_and_clear();
            bars.remove(&a.bar);
            if run.dir.join("DONE").exists() {
                summary.done += 1;
                say(format!("{}: done", run.name));
            } else if exit.code() == Some(i32::from(crate::fsio::DISK_FULL_EXIT)) {
                // The disk is full: every other run would fail the same way, and retrying fills
                // its log. The sweep stops (its runs resume from their checkpoints on a rerun).
                bars.clear().ok();
                return Err(io::Error::new(
                    io::ErrorKind::StorageFull,
                    crate::fsio::DiskFull {
                        path: run.dir.clone(),
                    },
                ));
            } else if stopping > 0 || exit.success() {
                summary.stopped += 1;
                say(format!(
                    "{}: stopped ({}); a rerun continues it",
                    run.name,
                    describe(exit)
                ));
            } else if attempts[a.run] < ATTEMPTS {
                say(format!(
                    "{}: failed ({}); retrying once",
                    run.name,
                    describe(exit)
                ));
                queue.push_front(a.run);
            } else {
                let tail = log_tail(&run.dir.join(LOG), a.log_from);
                let marker = format!(
                    "bex train failed twice, last {}; its output is in {}\n",
                    describe(exit),
                    run.dir.join(LOG).display()
                );
                crate::run::write_atomic(&run.dir.join(FAILED), marker.as_bytes())
                    .map_err(io::Error::other)?;
                say(format!("{}: failed twice ({})", run.name, describe(exit)));
                summary.failed.push((run.name.clone(), tail));
            }
        }

        if active.is_empty() && queue.is_empty() && busy.is_empty() {
            break;
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    bars.clear().ok();
    Ok(summary)
}

/// Starts `bex train --resume` for run `i`, its output appended to the run's log; returns the
/// child and the log's length before it (where this attempt's lines start).
fn spawn(study: &Study, i: usize, bex: &PathBuf) -> io::Result<(Child, u64)> {
    let run = &study.runs[i];
    match std::fs::remove_file(run.dir.join(FAILED)) {
        Err(e) if e.kind() != io::ErrorKind::NotFound => return Err(e),
        _ => {}
    }
    let log_path = run.dir.join(LOG);
    let log = OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .map_err(|e| crate::fsio::disk_full_at(&log_path, e))?;
    let log_from = log.metadata()?.len();
    let parent = std::process::id() as libc::pid_t;
    let mut command = Command::new(bex);
    command
        .arg("train")
        .arg("--runs-dir")
        .arg(&study.runs_dir)
        .arg("--name")
        .arg(&run.name)
        .arg("--resume")
        .arg("--threads")
        .arg(study.threads.to_string())
        .arg("--quiet")
        // The error's message ends the log, not an anyhow backtrace (panics keep theirs).
        .env("RUST_LIB_BACKTRACE", "0")
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .process_group(0);
    // SAFETY: only async-signal-safe calls (prctl, getppid) between fork and exec.
    unsafe {
        command.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                return Err(io::Error::last_os_error());
            }
            // The pool died before the line above took effect: do not train unsupervised.
            if libc::getppid() != parent {
                return Err(io::Error::other("the sweep pool exited"));
            }
            Ok(())
        });
    }
    let child = command
        .spawn()
        .map_err(|e| io::Error::new(e.kind(), format!("cannot start {}: {e}", bex.display())))?;
    Ok((child, log_from))
}

fn describe(exit: ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (exit.code(), exit.signal()) {
        (Some(code), _) => format!("exit status {code}"),
        (None, Some(signal)) => format!("killed by signal {signal}"),
        _ => exit.to_string(),
    }
}

/// The last lines of the log written since `from`.
fn log_tail(path: &std::path::Path, from: u64) -> String {
    let mut text = String::new();
    if let Ok(mut file) = File::open(path) {
        let _ = file.seek(SeekFrom::Start(from));
        let _ = file.read_to_string(&mut text);
    }
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(TAIL_LINES)..].join("\n")
}
