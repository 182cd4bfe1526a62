//! `metrics.csv`: one row per evaluation, the columns `bex plot` and `bex table` read.
//!
//! Training-side columns (episode returns, losses, alpha, model loss) are means over the window
//! since the previous row, empty when the window had none (e.g. losses before learning starts).
//!
//! The exploration columns (BE and QU runs; empty for the others) say whether the uncertainty
//! acted, as means over the window's model-chosen steps (see `exploration::Choice`):
//! `u_percentile` (0.5 = u played no part), `u_changed_decision` (fraction of steps whose executed
//! candidate differs from the rule's choice with u taken away; for QU, from argmax Q),
//! `executed_distance` next to `policy_distance` (a plain policy sample's distance to tanh(mu)),
//! `u_visited` (the ensemble's disagreement at visited states, mean u over the candidates) and
//! `u_executed` (u of the executed candidate).
//! This module owns the file format; it never decides when a row is written.
use std::fs::{File, OpenOptions};
use std::io::{self, Seek, SeekFrom, Write};
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::sac::Losses;

/// One evaluation and the training window that led to it. The training columns may be absent
/// when a file is read (`serde(default)`): the Stable-Baselines3 anchor's `metrics.csv`
/// (`scripts/sb3-anchor.sh`) has only the step, the evaluation and the rate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Row {
    /// Environment steps taken so far.
    pub step: u64,
    /// Mean undiscounted return of the deterministic policy tanh(mu) over the evaluation episodes.
    pub eval_return_mean: f64,
    /// Population standard deviation of those returns.
    pub eval_return_std: f64,
    /// Training episodes finished in the window.
    #[serde(default)]
    pub train_episodes: u64,
    /// Mean return of those episodes.
    #[serde(default)]
    pub train_return_mean: Option<f64>,
    /// Mean critic loss over the window's gradient steps.
    #[serde(default)]
    pub critic_loss: Option<f64>,
    /// Mean actor loss.
    #[serde(default)]
    pub actor_loss: Option<f64>,
    /// Mean entropy temperature.
    #[serde(default)]
    pub alpha: Option<f64>,
    /// Mean temperature loss.
    #[serde(default)]
    pub alpha_loss: Option<f64>,
    /// Mean world-model training loss (model-based algos only).
    #[serde(default)]
    pub model_loss: Option<f64>,
    /// Mean percentile of the executed candidate's u among the N (BE and QU only).
    #[serde(default)]
    pub u_percentile: Option<f64>,
    /// Fraction of model-chosen steps where the uncertainty changed the executed candidate.
    #[serde(default)]
    pub u_changed_decision: Option<f64>,
    /// Mean distance of the executed action to tanh(mu).
    #[serde(default)]
    pub executed_distance: Option<f64>,
    /// Mean distance of a plain policy sample to tanh(mu), for comparison.
    #[serde(default)]
    pub policy_distance: Option<f64>,
    /// Mean over visited states of the mean u over the candidates.
    #[serde(default)]
    pub u_visited: Option<f64>,
    /// Mean u of the executed candidates.
    #[serde(default)]
    pub u_executed: Option<f64>,
    /// Environment steps per second of wall time over the window (evaluation excluded); the one
    /// column that depends on the machine rather than on the config.
    pub steps_per_s: f64,
    /// The controller's columns ([`crate::robot::COLUMNS`], after `steps_per_s`), for runs with
    /// a controller in the loop only; read them with [`read_robot`].
    #[serde(skip)]
    pub robot: Option<crate::robot::RobotColumns>,
}

/// Running sums since the last row; saved in checkpoints so a resumed run writes the same row.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Window {
    pub episodes: u64,
    pub return_sum: f64,
    pub updates: u64,
    pub critic: f64,
    pub actor: f64,
    pub alpha: f64,
    pub alpha_loss: f64,
    pub model_updates: u64,
    pub model_loss: f64,
    /// Steps whose action the ensemble chose (BE, QU), and the sums behind the exploration columns.
    pub choices: u64,
    pub percentile: f64,
    pub changed: u64,
    pub executed_distance: f64,
    pub policy_distance: f64,
    pub u_visited: f64,
    pub u_executed: f64,
}

impl Window {
    pub fn add_episode(&mut self, episode_return: f64) {
        self.episodes += 1;
        self.return_sum += episode_return;
    }

    pub fn add_update(&mut self, losses: &Losses) {
        self.updates += 1;
        self.critic += losses.critic;
        self.actor += losses.actor;
        self.alpha += losses.alpha;
        self.alpha_loss += losses.alpha_loss;
    }

    pub fn add_choice(&mut self, choice: &crate::exploration::Choice) {
        self.choices += 1;
        self.percentile += f64::from(choice.percentile);
        self.changed += u64::from(choice.changed);
        self.executed_distance += f64::from(choice.executed_distance);
        self.policy_distance += f64::from(choice.policy_distance);
        self.u_visited += f64::from(choice.mean_uncertainty);
        self.u_executed += f64::from(choice.chosen_uncertainty);
    }

    pub fn add_model_update(&mut self, loss: f64) {
        self.model_updates += 1;
        self.model_loss += loss;
    }

    /// Closes the window into a row and starts the next one.
    pub fn take(&mut self, step: u64, eval_returns: &[f64], steps_per_s: f64) -> Row {
        let (mean, std) = mean_std(eval_returns);
        let per = |sum: f64, n: u64| (n > 0).then(|| sum / n as f64);
        let row = Row {
            step,
            eval_return_mean: mean,
            eval_return_std: std,
            train_episodes: self.episodes,
            train_return_mean: per(self.return_sum, self.episodes),
            critic_loss: per(self.critic, self.updates),
            actor_loss: per(self.actor, self.updates),
            alpha: per(self.alpha, self.updates),
            alpha_loss: per(self.alpha_loss, self.updates),
            model_loss: per(self.model_loss, self.model_updates),
            u_percentile: per(self.percentile, self.choices),
            u_changed_decision: per(self.changed as f64, self.choices),
            executed_distance: per(self.executed_distance, self.choices),
            policy_distance: per(self.policy_distance, self.choices),
            u_visited: per(self.u_visited, self.choices),
            u_executed: per(self.u_executed, self.choices),
            steps_per_s,
            robot: None,
        };
        *self = Window::default();
        row
    }
}

/// Mean and population standard deviation.
pub fn mean_std(values: &[f64]) -> (f64, f64) {
    let n = values.len().max(1) as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt())
}

/// Appends rows to a run's `metrics.csv`, flushing each so a killed run loses none. It keeps a
/// copy of what the file holds, which every checkpoint carries, so a resumed run can put back
/// exactly the rows its checkpoint had seen whatever happened to the file in between.
pub struct MetricsWriter {
    file: File,
    path: std::path::PathBuf,
    written: Vec<u8>,
    /// The header line: [`HEADER`], then the controller's columns for a run with one.
    header: Vec<u8>,
}

impl MetricsWriter {
    /// Opens (creating with a header if needed) and cuts the file to `keep_bytes` when given: rows
    /// written after the checkpoint a run resumes from would otherwise appear twice. A file that
    /// no longer holds those bytes as rows (emptied, shortened, overwritten) is an error: growing
    /// it back would write a file `bex table` cannot read. [`MetricsWriter::restore`] repairs it
    /// from a checkpoint's copy instead.
    pub fn open(path: &Path, keep_bytes: Option<u64>) -> io::Result<Self> {
        Self::open_with(path, keep_bytes, false)
    }

    /// [`Self::open`] for a run whose rows carry the controller's columns (`robot`) or not.
    pub fn open_with(path: &Path, keep_bytes: Option<u64>, robot: bool) -> io::Result<Self> {
        let header = header_bytes(robot)?;
        let mut file = OpenOptions::new()
            .create(true)
            .read(true)
            .write(true)
            .truncate(false)
            .open(path)?;
        let written = match keep_bytes {
            Some(len) => {
                let prefix = read_prefix(&mut file, len)?;
                if !is_rows(&prefix, len, &header) {
                    return Err(io::Error::new(
                        io::ErrorKind::InvalidData,
                        format!(
                            "does not match the checkpoint the run resumes from (which had seen \
                             {len} bytes of rows): it was emptied, shortened or edited since; \
                             put the file back or start the run again"
                        ),
                    ));
                }
                file.set_len(len)?;
                prefix
            }
            None => {
                file.set_len(0)?;
                Vec::new()
            }
        };
        file.seek(SeekFrom::End(0))?;
        let mut writer = Self {
            file,
            path: path.to_path_buf(),
            written,
            header,
        };
        if writer.written.is_empty() {
            let header = writer.header.clone();
            writer.append(&header)?;
        }
        Ok(writer)
    }

    /// Opens the file for a run resuming from a checkpoint that carried `saved`, the file's bytes
    /// when it was taken: the file is cut back to them when it still starts with them, and else
    /// rewritten with them (atomically). Returns whether it had to be rewritten.
    pub fn restore(path: &Path, saved: &[u8]) -> io::Result<(Self, bool)> {
        Self::restore_with(path, saved, false)
    }

    /// [`Self::restore`] for a run with or without the controller's columns.
    pub fn restore_with(path: &Path, saved: &[u8], robot: bool) -> io::Result<(Self, bool)> {
        let len = saved.len() as u64;
        let matches = match File::open(path) {
            Ok(mut file) => read_prefix(&mut file, len)? == saved,
            Err(e) if e.kind() == io::ErrorKind::NotFound => false,
            Err(e) => return Err(e),
        };
        if !matches {
            crate::fsio::write_atomic(path, saved)?;
        }
        Ok((Self::open_with(path, Some(len), robot)?, !matches))
    }

    /// Appends whole rows or nothing: a write that fails (a full disk) cuts the file back to the
    /// rows before it, so no half row is left, and a full disk is a [`crate::fsio::DiskFull`].
    fn append(&mut self, bytes: &[u8]) -> io::Result<()> {
        let appended = (|| {
            self.file.write_all(bytes)?;
            self.file.flush()?;
            self.file.sync_data()
        })();
        if let Err(e) = appended {
            let _ = self.file.set_len(self.written.len() as u64);
            let _ = self.file.seek(SeekFrom::End(0));
            return Err(crate::fsio::disk_full_at(&self.path, e));
        }
        self.written.extend_from_slice(bytes);
        Ok(())
    }

    /// The file's bytes as written so far (carried by checkpoints).
    pub fn contents(&self) -> &[u8] {
        &self.written
    }

    pub fn write(&mut self, row: &Row) -> io::Result<()> {
        let mut csv = csv::WriterBuilder::new()
            .has_headers(false)
            .from_writer(Vec::new());
        csv.serialize(row).map_err(io::Error::other)?;
        let mut bytes = csv.into_inner().map_err(|e| e.into_error())?;
        if let Some(robot) = &row.robot {
            let mut more = csv::WriterBuilder::new()
                .has_headers(false)
                .from_writer(Vec::new());
            more.serialize(robot).map_err(io::Error::other)?;
            let more = more.into_inner().map_err(|e| e.into_error())?;
            // One record: the row's fields, then the controller's.
            bytes.pop();
            bytes.push(b',');
            bytes.extend_from_slice(&more);
        }
        self.append(&bytes)
    }

    /// Bytes written so far (saved in checkpoints).
    pub fn bytes_written(&self) -> io::Result<u64> {
        Ok(self.written.len() as u64)
    }
}

/// The header line as the file starts with it (with the controller's columns for `robot`).
fn header_bytes(robot: bool) -> io::Result<Vec<u8>> {
    let mut csv = csv::Writer::from_writer(Vec::new());
    let extra: &[&str] = if robot { &crate::robot::COLUMNS } else { &[] };
    csv.write_record(HEADER.iter().chain(extra))?;
    csv.into_inner().map_err(|e| e.into_error())
}

/// Up to `len` bytes from the start of `file` (fewer when it is shorter).
fn read_prefix(file: &mut File, len: u64) -> io::Result<Vec<u8>> {
    use std::io::Read;
    file.seek(SeekFrom::Start(0))?;
    let mut prefix = Vec::new();
    file.take(len).read_to_end(&mut prefix)?;
    Ok(prefix)
}

/// Whether `prefix` is `len` bytes of a metrics file cut at a row boundary: the header, then
/// whole lines of text.
fn is_rows(prefix: &[u8], len: u64, header: &[u8]) -> bool {
    prefix.len() as u64 == len
        && prefix.starts_with(header)
        && prefix.ends_with(b"\n")
        && !prefix.contains(&0)
}

/// The column names, in order.
pub const HEADER: [&str; 17] = [
    "step",
    "eval_return_mean",
    "eval_return_std",
    "train_episodes",
    "train_return_mean",
    "critic_loss",
    "actor_loss",
    "alpha",
    "alpha_loss",
    "model_loss",
    "u_percentile",
    "u_changed_decision",
    "executed_distance",
    "policy_distance",
    "u_visited",
    "u_executed",
    "steps_per_s",
];

/// Reads every row of a `metrics.csv`.
pub fn read(path: &Path) -> Result<Vec<Row>, csv::Error> {
    csv::Reader::from_path(path)?.deserialize().collect()
}

/// The controller's columns of every row of a run with a controller in the loop.
pub fn read_robot(path: &Path) -> Result<Vec<crate::robot::RobotColumns>, csv::Error> {
    csv::Reader::from_path(path)?.deserialize().collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_round_trip_and_empty_windows_stay_empty() {
        let dir = std::env::temp_dir().join(format!("bex-metrics-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("metrics.csv");
        let mut writer = MetricsWriter::open(&path, None).unwrap();
        let mut window = Window::default();
        let first = window.take(100, &[1.0, 3.0], 50.0);
        writer.write(&first).unwrap();
        let kept = writer.bytes_written().unwrap();
        window.add_episode(10.0);
        window.add_update(&Losses {
            critic: 2.0,
            actor: -1.0,
            alpha: 0.5,
            alpha_loss: 0.1,
        });
        let second = window.take(200, &[4.0], 60.0);
        writer.write(&second).unwrap();
        let rows = read(&path).unwrap();
        assert_eq!(rows, vec![first.clone(), second.clone()]);
        assert_eq!(
            (
                first.eval_return_mean,
                first.eval_return_std,
                first.critic_loss
            ),
            (2.0, 1.0, None)
        );
        assert_eq!(
            (second.train_return_mean, second.critic_loss),
            (Some(10.0), Some(2.0))
        );
        // Resuming from a checkpoint taken after the first row drops the second.
        let saved = writer.contents()[..kept as usize].to_vec();
        drop(writer);
        MetricsWriter::open(&path, Some(kept)).unwrap();
        assert_eq!(read(&path).unwrap(), vec![first.clone()]);
        // Emptied or shortened since the checkpoint: refused without the checkpoint's copy, put
        // back exactly with it; never padded with NULs.
        for damaged in [&b""[..], &saved[..saved.len() - 5]] {
            std::fs::write(&path, damaged).unwrap();
            let err = MetricsWriter::open(&path, Some(kept)).err().unwrap();
            assert!(err.to_string().contains("checkpoint"), "{err}");
            let (writer, rewritten) = MetricsWriter::restore(&path, &saved).unwrap();
            assert!(rewritten);
            assert_eq!(writer.contents(), &saved[..]);
            assert_eq!(std::fs::read(&path).unwrap(), saved);
            assert_eq!(read(&path).unwrap(), vec![first.clone()]);
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
