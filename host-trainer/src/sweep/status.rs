//! Where each run of a study stands, read from its directory alone (works on a login node while
//! an array runs): `DONE` is done, a held `LOCK` is running, the sweep's `FAILED` marker is failed,
//! anything else is waiting; the step comes from the newest checkpoint or evaluation row.
//!
//! This module only reads; it never writes into a run directory.
use std::fmt;
use std::fs::File;
use std::io::{self, Read, Seek, SeekFrom};
use std::os::fd::AsRawFd;
use std::path::Path;

use super::{FAILED, PlannedRun, Study};

/// A run's state, from its markers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum State {
    Done,
    Running,
    Failed,
    Waiting,
}

impl fmt::Display for State {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            State::Done => "done",
            State::Running => "running",
            State::Failed => "failed",
            State::Waiting => "waiting",
        })
    }
}

/// One run's markers, summarised.
#[derive(Clone, Debug, PartialEq)]
pub struct RunStatus {
    pub state: State,
    /// Environment steps reached (newest checkpoint or evaluation row; 0 when none).
    pub step: u64,
    /// The run's target steps.
    pub steps: u64,
    /// Environment steps per second of the newest evaluation window (wall clock), if any.
    pub steps_per_s: Option<f64>,
    /// The first line of the `FAILED` marker.
    pub failure: Option<String>,
}

impl RunStatus {
    /// Seconds left at the last measured speed.
    pub fn eta_s(&self) -> Option<f64> {
        let rate = self.steps_per_s.filter(|r| *r > 0.0 && r.is_finite())?;
        Some(self.steps.saturating_sub(self.step) as f64 / rate)
    }
}

/// Reads one run's markers.
pub fn of(run: &PlannedRun) -> RunStatus {
    let dir = &run.dir;
    let (step, steps_per_s) = progress(dir);
    let failure = std::fs::read_to_string(dir.join(FAILED))
        .ok()
        .map(|t| t.lines().next().unwrap_or("").to_string());
    let state = if dir.join("DONE").exists() {
        State::Done
    } else if is_locked(dir) {
        State::Running
    } else if failure.is_some() {
        State::Failed
    } else {
        State::Waiting
    };
    RunStatus {
        state,
        step: if state == State::Done {
            run.config.steps
        } else {
            step
        },
        steps: run.config.steps,
        steps_per_s,
        failure,
    }
}

/// Whether a process holds the run's `LOCK` (`bex train` holds it with `flock` while it trains).
pub fn is_locked(dir: &Path) -> bool {
    let Ok(file) = File::open(dir.join("LOCK")) else {
        return false;
    };
    // A shared, non-blocking probe, released when `file` closes: it fails only while a trainer
    // holds the exclusive lock.
    // SAFETY: flock on a descriptor owned by `file`; no memory is involved.
    let probe = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_SH | libc::LOCK_NB) };
    probe != 0 && io::Error::last_os_error().raw_os_error() == Some(libc::EWOULDBLOCK)
}

/// The newest step on disk and the last row's speed. Reads files only, never the lock (a probe
/// of a run's `LOCK` at the moment its trainer takes it would make the trainer fail).
pub fn progress(dir: &Path) -> (u64, Option<f64>) {
    let (row, speed) = last_row(&dir.join("metrics.csv")).unwrap_or((0, None));
    (checkpoint_step(dir).max(row), speed)
}

/// The step of the run's newest checkpoint (`checkpoints/step-*.pt`), 0 when it has none.
pub fn checkpoint_step(dir: &Path) -> u64 {
    std::fs::read_dir(dir.join("checkpoints"))
        .into_iter()
        .flatten()
        .filter_map(|e| {
            let name = e.ok()?.file_name().to_string_lossy().into_owned();
            name.strip_prefix("step-")?
                .strip_suffix(".pt")?
                .parse::<u64>()
                .ok()
        })
        .max()
        .unwrap_or(0)
}

/// Step and steps/s of the last complete row of a `metrics.csv` (read from its tail only).
fn last_row(path: &Path) -> Option<(u64, Option<f64>)> {
    let mut file = File::open(path).ok()?;
    let len = file.metadata().ok()?.len();
    let start = len.saturating_sub(4096);
    file.seek(SeekFrom::Start(start)).ok()?;
    let mut tail = String::new();
    file.read_to_string(&mut tail).ok()?;
    // Only lines ended by a newline are complete; a row being written is skipped.
    let complete = &tail[..tail.rfind('\n')?];
    let line = complete.lines().next_back()?;
    let fields: Vec<&str> = line.split(',').collect();
    let step = fields.first()?.parse::<u64>().ok()?;
    let index = crate::metrics::HEADER
        .iter()
        .position(|h| *h == "steps_per_s")?;
    let speed = fields.get(index).and_then(|v| v.parse::<f64>().ok());
    Some((step, speed))
}

/// Every run's status, in the study's order.
pub fn study(study: &Study) -> Vec<RunStatus> {
    study.runs.iter().map(of).collect()
}

/// Seconds as `1h 02m`, `3m 05s`, `12s`.
pub fn duration(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    match s {
        0..60 => format!("{s}s"),
        60..3600 => format!("{}m {:02}s", s / 60, s % 60),
        _ => format!("{}h {:02}m", s / 3600, (s % 3600) / 60),
    }
}
