//! Why a firmware-sim run failed, and the process exit code each failure maps to.
//!
//! Owns the exit-code contract scripts and CI rely on; it must never reuse a code for two
//! different failures. A run that completes but misses its deadline (or whose PIL returns
//! disagree with the native ones) is not an error here: the report is still written and
//! [`crate::Verdict`] carries the code.

use std::path::PathBuf;

/// The process exit codes of `firmware-sim`, one per kind of outcome.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum ExitCode {
    /// The run finished and met its deadline.
    Ok = 0,
    /// Anything else: unreadable file, unknown task, I/O, a failed tick.
    Failure = 1,
    /// Command-line usage error (clap's own code).
    Usage = 2,
    /// The weights file is missing, unreadable, larger than `--max-model-bytes`, not a valid bex
    /// model, or exceeds the host controller's capacities.
    InvalidModel = 3,
    /// The model's observation or action dimension differs from the task's.
    TaskMismatch = 4,
    /// At least one tick took longer than the deadline.
    DeadlineMissed = 5,
    /// The processor-in-the-loop tools (QEMU, the Cortex-M target) are missing.
    PilUnavailable = 6,
    /// The emulated firmware's (or the board's, with `--hil`) actions or returns differ from the
    /// native controller's.
    PilMismatch = 7,
    /// `--hil`: the serial device is missing, busy, not permitted, or was lost during the run.
    SerialDevice = 8,
    /// `--hil`: the board did not answer a request within the timeout (no answer, or a late one).
    HilTimeout = 9,
    /// `--hil`: the board's answer is not a valid frame (garbage, or the wrong answer).
    HilFrame = 10,
    /// A file (the `--report`) could not be written: the disk is full. The file was left as it
    /// was. The same code as `bex`'s.
    DiskFull = 11,
    /// Stopped by Ctrl-C (128 + SIGINT, as shells report it).
    Interrupted = 130,
}

impl ExitCode {
    /// The numeric status.
    pub fn code(self) -> u8 {
        self as u8
    }
}

/// A failure that stops a run before it produces a report.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// `--record`: the video could not be made (no headless GL, a bad size or output path,
    /// ffmpeg missing for an MP4, ...).
    #[error("--record: {0}")]
    Record(String),
    /// Flags that cannot be used together.
    #[error("{0}")]
    Usage(String),
    /// The weights file could not be read at all, or is larger than `--max-model-bytes`.
    #[error("cannot read the model file {path}: {source}")]
    ReadModel {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The bytes are not a valid model.
    #[error("{path} is not a valid bex model: {source}")]
    InvalidModel {
        /// The file.
        path: PathBuf,
        /// The reader's verdict.
        source: bex_core::FormatError,
    },
    /// The model is valid but the host controller cannot hold it.
    #[error("{path} cannot run on the host controller: {source}")]
    Capacity {
        /// The file.
        path: PathBuf,
        /// The controller's verdict.
        source: bex_core::Error,
    },
    /// The model's dims do not fit the task.
    #[error(
        "the model does not fit {task}: it was exported for {model_task} with {model_obs} observations and \
         {model_actions} actions, {task} has {task_obs} and {task_actions}"
    )]
    TaskMismatch {
        /// The task run.
        task: String,
        /// The task stored in the model.
        model_task: String,
        /// Model observation dim.
        model_obs: usize,
        /// Model action dim.
        model_actions: usize,
        /// Task observation dim.
        task_obs: usize,
        /// Task action dim.
        task_actions: usize,
    },
    /// Bounded mode asked of an actor-only model.
    #[error("--mode bounded needs a model exported with its ensemble; {path} holds only the actor")]
    NoEnsemble {
        /// The file.
        path: PathBuf,
    },
    /// The task could not be made or stepped.
    #[error(transparent)]
    Task(#[from] bex_tasks::TaskError),
    /// A control tick failed (non-finite observation from a diverging simulation, ...).
    #[error("tick {tick} of episode {episode} failed: {source}")]
    Tick {
        /// Episode index.
        episode: usize,
        /// Tick within the episode.
        tick: usize,
        /// The controller's error.
        source: bex_core::Error,
    },
    /// A processor-in-the-loop tool is missing.
    #[error("{0}")]
    PilUnavailable(String),
    /// The PIL session failed (QEMU exited, the firmware answered an error, a frame was bad).
    #[error("processor-in-the-loop: {0}")]
    Pil(String),
    /// `--hil`: the serial device cannot be used.
    #[error("{0}")]
    SerialDevice(String),
    /// `--hil`: no answer within the timeout.
    #[error("hardware-in-the-loop: the board did not answer {at} within {timeout_ms} ms")]
    HilTimeout {
        /// Which request: "tick 3 of episode 0", "Reset before episode 1".
        at: String,
        /// The timeout (`--hil-timeout-ms`).
        timeout_ms: u64,
    },
    /// `--hil`: the answer is not a frame of the protocol.
    #[error("hardware-in-the-loop: framing error in the answer to {at}: {detail}")]
    HilFrame {
        /// Which request.
        at: String,
        /// What is wrong with the bytes.
        detail: String,
    },
    /// `--hil`: the board answered, but not as this run needs (another model, a rejected tick).
    #[error("hardware-in-the-loop: {0}")]
    Hil(String),
    /// `--compare`: the float policy file could not be read or does not fit the model.
    #[error("cannot use the float policy {path}: {message}")]
    Compare {
        /// The float policy file.
        path: PathBuf,
        /// Why.
        message: String,
    },
    /// The JSON report could not be written.
    #[error("cannot write the report {path}: {source}")]
    WriteReport {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// Ctrl-C.
    #[error("interrupted")]
    Interrupted,
}

impl SimError {
    /// The exit code this failure maps to.
    pub fn exit_code(&self) -> ExitCode {
        match self {
            Self::ReadModel { .. } | Self::InvalidModel { .. } | Self::Capacity { .. } => {
                ExitCode::InvalidModel
            }
            Self::TaskMismatch { .. } => ExitCode::TaskMismatch,
            Self::PilUnavailable(_) => ExitCode::PilUnavailable,
            Self::SerialDevice(_) => ExitCode::SerialDevice,
            Self::HilTimeout { .. } => ExitCode::HilTimeout,
            Self::HilFrame { .. } => ExitCode::HilFrame,
            Self::Interrupted => ExitCode::Interrupted,
            Self::Usage(_) => ExitCode::Usage,
            Self::WriteReport { source, .. } if bex_core::export::is_disk_full(source) => {
                ExitCode::DiskFull
            }
            Self::NoEnsemble { .. }
            | Self::Task(_)
            | Self::Tick { .. }
            | Self::Pil(_)
            | Self::Hil(_)
            | Self::Compare { .. }
            | Self::WriteReport { .. }
            | Self::Record(_) => ExitCode::Failure,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::ExitCode::{self, *};

    #[test]
    fn exit_codes_are_distinct() {
        let codes: [ExitCode; 13] = [
            Ok,
            Failure,
            Usage,
            InvalidModel,
            TaskMismatch,
            DeadlineMissed,
            PilUnavailable,
            PilMismatch,
            SerialDevice,
            HilTimeout,
            HilFrame,
            DiskFull,
            Interrupted,
        ];
        let mut numbers: Vec<u8> = codes.iter().map(|c| c.code()).collect();
        numbers.sort_unstable();
        numbers.dedup();
        assert_eq!(numbers.len(), codes.len());
    }
}
