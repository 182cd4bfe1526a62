//! A study as one Slurm job array: an sbatch script with one array index per run (the study's
//! order), a `%` limit on how many run at once, and a signal some minutes before the wall time.
//!
//! Each array task runs `bex train --resume` for its run. On the signal (`--signal=B:USR1@…`,
//! delivered to the batch shell) the script passes SIGTERM to `bex train`, which stops at its next
//! episode end with a checkpoint, and then requeues its own task, which resumes from there. When
//! Slurm itself ends the task (`scontrol requeue`, `scancel`, a node going down) the run is
//! resumable just the same. The run markers are the truth: a task whose run is `DONE` exits at
//! once, so a requeued or resubmitted array redoes nothing; a run whose `bex train` fails gets the
//! `FAILED` marker that `bex sweep status` reports.
//!
//! This module writes the script and submits it; it never talks to Slurm otherwise.
use std::path::{Path, PathBuf};
use std::process::Command;

use super::{FAILED, LOG, Study};

/// The sbatch options a user may set; the rest follow from the study.
#[derive(Clone, Debug, Default)]
pub struct Options {
    pub partition: Option<String>,
    /// Wall time per array task, `[D-]HH:MM:SS`.
    pub time: Option<String>,
    /// CPUs per task [default: the study's threads].
    pub cpus_per_task: Option<usize>,
    /// Memory per task, as sbatch takes it (`8G`).
    pub mem: Option<String>,
    pub account: Option<String>,
    /// How many array tasks run at once (the `%` limit).
    pub max_running: usize,
    /// Seconds before the wall time at which the task is told to checkpoint and requeue.
    pub signal_before_s: u64,
}

/// Why a script cannot be written or submitted.
#[derive(Debug, thiserror::Error)]
pub enum SlurmError {
    #[error(
        "`bex` is not on PATH: every array task runs `bex train` from PATH on the compute node, and sbatch passes this PATH on (put the folder of the bex binary on PATH, e.g. export PATH=\"$PWD/target/release:$PATH\")"
    )]
    BexNotOnPath,
    #[error(
        "`sbatch` not found on PATH: --submit needs a Slurm login node (or leave --submit out and run `sbatch {0}` there)"
    )]
    SbatchNotFound(PathBuf),
    #[error("--time {0}: expected [D-]HH:MM:SS")]
    BadTime(String),
    #[error(
        "--time {time} is not longer than --signal-before {signal_before_s}s: the run would be told to stop as it starts"
    )]
    TimeTooShort { time: String, signal_before_s: u64 },
    #[error("--max-running and --cpus-per-task must be at least 1")]
    Zero,
    #[error("sbatch failed ({status}): {stderr}")]
    Sbatch { status: String, stderr: String },
    #[error("cannot run sbatch: {0}")]
    Spawn(std::io::Error),
}

/// Seconds of a Slurm time `[D-]HH:MM:SS`.
pub fn parse_time(time: &str) -> Result<u64, SlurmError> {
    let bad = || SlurmError::BadTime(time.to_string());
    let (days, clock) = match time.split_once('-') {
        Some((d, rest)) => (d.parse::<u64>().map_err(|_| bad())?, rest),
        None => (0, time),
    };
    let parts: Vec<u64> = clock
        .split(':')
        .map(|p| p.parse::<u64>().map_err(|_| bad()))
        .collect::<Result<_, _>>()?;
    let [h, m, s] = parts[..] else {
        return Err(bad());
    };
    if m >= 60 || s >= 60 {
        return Err(bad());
    }
    Ok(days * 86_400 + h * 3600 + m * 60 + s)
}

impl Options {
    pub fn validate(&self) -> Result<(), SlurmError> {
        if self.max_running == 0 || self.cpus_per_task == Some(0) {
            return Err(SlurmError::Zero);
        }
        if let Some(time) = &self.time
            && parse_time(time)? <= self.signal_before_s
        {
            return Err(SlurmError::TimeTooShort {
                time: time.clone(),
                signal_before_s: self.signal_before_s,
            });
        }
        Ok(())
    }
}

/// The first executable called `name` on PATH.
pub fn on_path(name: &str) -> Option<PathBuf> {
    use std::os::unix::fs::PermissionsExt;
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .map(|dir| dir.join(name))
        .find(|p| {
            p.metadata()
                .is_ok_and(|m| m.is_file() && m.permissions().mode() & 0o111 != 0)
        })
}

/// A word for bash, single-quoted.
fn quote(text: &str) -> String {
    format!("'{}'", text.replace('\'', r"'\''"))
}

/// Where the script goes by default: `<runs_dir>/<study>.sbatch`.
pub fn default_script_path(study: &Study) -> PathBuf {
    study.runs_dir.join(format!("{}.sbatch", study.name))
}

/// The sbatch script of `study`.
pub fn script(study: &Study, options: &Options) -> String {
    let runs_dir = study.runs_dir.display().to_string();
    let last = study.runs.len().saturating_sub(1);
    let limit = options.max_running.min(study.runs.len()).max(1);
    let cpus = options.cpus_per_task.unwrap_or(study.threads);
    let mut s = String::new();
    s.push_str("#!/bin/bash\n");
    s.push_str(&format!(
        "# Written by `bex sweep slurm {}`: one array index per run of the study. The run\n\
         # directories' markers are the truth, so a requeued or resubmitted array skips finished runs.\n",
        study.path.display()
    ));
    s.push_str(&format!("#SBATCH --job-name={}\n", study.name));
    s.push_str(&format!("#SBATCH --array=0-{last}%{limit}\n"));
    s.push_str(&format!("#SBATCH --cpus-per-task={cpus}\n"));
    s.push_str(&format!(
        "#SBATCH --output={runs_dir}/.slurm/{}-%A_%a.out\n",
        study.name
    ));
    s.push_str("#SBATCH --open-mode=append\n#SBATCH --requeue\n");
    s.push_str(&format!(
        "#SBATCH --signal=B:USR1@{}\n",
        options.signal_before_s
    ));
    for (flag, value) in [
        ("time", &options.time),
        ("partition", &options.partition),
        ("mem", &options.mem),
        ("account", &options.account),
    ] {
        if let Some(value) = value {
            s.push_str(&format!("#SBATCH --{flag}={value}\n"));
        }
    }
    s.push_str("set -u\n");
    s.push_str(&format!("runs_dir={}\n", quote(&runs_dir)));
    s.push_str("runs=(\n");
    for run in &study.runs {
        s.push_str(&format!("  {}\n", quote(&run.name)));
    }
    s.push_str(")\n");
    s.push_str(&format!(
        r#"name=${{runs[$SLURM_ARRAY_TASK_ID]}}
dir=$runs_dir/$name
say() {{ echo "$(date '+%F %T') $name (job $SLURM_JOB_ID, task $SLURM_ARRAY_TASK_ID): $*"; }}
fail() {{ # status, message: the FAILED marker, written atomically
  printf '%s\n' "$2" > "$dir/.{FAILED}.tmp" && mv -f "$dir/.{FAILED}.tmp" "$dir/{FAILED}"
  say "$2"; exit "$1"
}}
if [[ -e $dir/DONE ]]; then say "already finished"; exit 0; fi
if ! command -v bex > /dev/null; then
  fail 127 "bex is not on PATH on $(hostname); nothing was run (PATH=$PATH)"
fi
rm -f "$dir/{FAILED}"
say "bex train --resume (output in $dir/{LOG})"
RUST_LIB_BACKTRACE=0 bex train --runs-dir "$runs_dir" --name "$name" --resume --threads {threads} --quiet >> "$dir/{LOG}" 2>&1 &
child=$!
# USR1: the wall time is near: checkpoint, then requeue. TERM: Slurm ends the task (requeue,
# cancel); checkpoint and leave the rest to Slurm.
stop=
trap 'stop=usr1; kill -TERM "$child" 2> /dev/null' USR1
trap 'stop=term; kill -TERM "$child" 2> /dev/null' TERM
while :; do
  wait "$child"; status=$?
  kill -0 "$child" 2> /dev/null || break
done
if [[ -e $dir/DONE ]]; then say "finished"; exit 0; fi
case $stop in
  usr1) say "stopped at a checkpoint before the time limit; requeueing"
        scontrol requeue "$SLURM_JOB_ID"; exit 0 ;;
  term) say "stopped at a checkpoint (Slurm ended the task)"; exit 0 ;;
esac
if [[ $status -eq 0 ]]; then say "bex train stopped before the end (a signal from outside); resubmit to continue"; exit 0; fi
fail "$status" "bex train exited with status $status (job $SLURM_JOB_ID, task $SLURM_ARRAY_TASK_ID on $(hostname)); see $dir/{LOG}"
"#,
        threads = study.threads
    ));
    s
}

/// Submits `script` with sbatch; returns the job id.
pub fn submit(script: &Path) -> Result<String, SlurmError> {
    let sbatch =
        on_path("sbatch").ok_or_else(|| SlurmError::SbatchNotFound(script.to_path_buf()))?;
    let out = Command::new(sbatch)
        .arg("--parsable")
        .arg(script)
        .output()
        .map_err(SlurmError::Spawn)?;
    if !out.status.success() {
        return Err(SlurmError::Sbatch {
            status: out.status.to_string(),
            stderr: String::from_utf8_lossy(&out.stderr).trim().to_string(),
        });
    }
    let text = String::from_utf8_lossy(&out.stdout);
    Ok(text.trim().split(';').next().unwrap_or("").to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slurm_times_parse_and_bad_ones_are_rejected() {
        assert_eq!(parse_time("01:02:03").unwrap(), 3723);
        assert_eq!(parse_time("2-00:00:10").unwrap(), 172_810);
        assert!(parse_time("90").is_err());
        assert!(parse_time("01:75:00").is_err());
        let options = Options {
            time: Some("00:04:00".into()),
            max_running: 1,
            signal_before_s: 300,
            ..Options::default()
        };
        assert!(matches!(
            options.validate(),
            Err(SlurmError::TimeTooShort { .. })
        ));
    }

    #[test]
    fn the_script_names_every_run_and_limits_the_array() {
        let study = Study::parse(
            "runs_dir = \"r\"\nthreads = 2\n[grid]\nseed = [0, 1, 2]\n",
            Path::new("/s/t1.toml"),
        )
        .unwrap();
        let options = Options {
            max_running: 2,
            signal_before_s: 300,
            time: Some("04:00:00".into()),
            ..Options::default()
        };
        let text = script(&study, &options);
        for line in [
            "#SBATCH --array=0-2%2",
            "#SBATCH --cpus-per-task=2",
            "#SBATCH --signal=B:USR1@300",
            "#SBATCH --time=04:00:00",
            "#SBATCH --output=/s/r/.slurm/t1-%A_%a.out",
            "  'HalfCheetah-v4-sac-s2'",
        ] {
            assert!(text.lines().any(|l| l == line), "{line} missing in\n{text}");
        }
        assert!(!text.contains("--partition"));
    }
}
