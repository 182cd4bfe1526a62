//! A run on disk: `runs/<name>/{config.toml, metrics.csv, machine.toml, checkpoints/, DONE, LOCK}`.
//!
//! A run is a pure function of its config (task, algo, seed and every hyper-parameter) into its
//! own directory, on one numerics class of machine (`machine.toml` says which, see
//! [`crate::machine`]), so sweeps (Slurm arrays, process pools) need nothing but the directory: `DONE`
//! appears only when training finished, and starting a run again with `--resume` continues from its
//! last checkpoint. `LOCK` is held with `flock` while a process trains, so the OS releases it when
//! the process dies, and two processes can never write one run.
//!
//! This module owns the layout and the checkpoint files (their tensors and [`CheckpointState`]);
//! it never trains. The file-system helpers it writes with are [`crate::fsio`]'s.
use std::fs::{self, File};
use std::io;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};

use crate::config::{Config, ConfigError};
use crate::fsio;
use crate::metrics::Window;
use crate::nn::Rng;
use crate::sac::{Actor, Temperature};
use crate::world_model::Ensemble;

/// What can go wrong with a run directory, in one sentence each.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error(
        "run directory {0} already exists; pass --resume to continue it or choose another --name"
    )]
    Exists(PathBuf),
    #[error("{0} is not a run directory (no config.toml)")]
    NotARun(PathBuf),
    #[error("run directory {0} is in use by another process (LOCK is held)")]
    InUse(PathBuf),
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: io::Error },
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("the config given differs from the one saved in {dir}: {}", differences.join("; "))]
    ConfigMismatch {
        dir: PathBuf,
        differences: Vec<String>,
    },
    #[error("checkpoint {path} is corrupt or unreadable: {reason}")]
    CorruptCheckpoint { path: PathBuf, reason: String },
    #[error("run {0} has no checkpoint yet")]
    NoCheckpoint(PathBuf),
    #[error(
        "{path} is not a valid machine record ({reason}); it is provenance only: move it aside to train on"
    )]
    CorruptMachine { path: PathBuf, reason: String },
}

/// An I/O error at `path` (a full disk becomes [`fsio::DiskFull`] naming it).
fn io_at(path: &Path) -> impl FnOnce(io::Error) -> RunError + '_ {
    move |source| RunError::Io {
        path: path.to_path_buf(),
        source: fsio::disk_full_at(path, source),
    }
}

/// Writes `bytes` to `path` atomically ([`bex_core::export::write_atomic`]: temporary file,
/// fsync, rename, folder fsync).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), RunError> {
    fsio::write_atomic(path, bytes).map_err(io_at(path))
}

/// How long taking a run's lock retries (a status probe's shared lock is microseconds long; a
/// training process holds it for good).
const LOCK_PATIENCE: std::time::Duration = std::time::Duration::from_millis(200);

/// An open run directory whose lock this process holds.
pub struct RunDir {
    path: PathBuf,
    _lock: File,
}

impl RunDir {
    /// Creates `path` for a new run with `config`; an existing directory is never reused.
    /// The folder is assembled beside `path` and renamed into place, so a process killed while
    /// creating it leaves either nothing or a run with its config, never a folder that neither a
    /// fresh start nor `--resume` accepts.
    pub fn create(path: &Path, config: &Config) -> Result<Self, RunError> {
        if path.exists() {
            return Err(RunError::Exists(path.to_path_buf()));
        }
        let name = path
            .file_name()
            .ok_or_else(|| RunError::NotARun(path.to_path_buf()))?;
        let staging = path.with_file_name(format!(
            ".{}.tmp-{}",
            name.to_string_lossy(),
            std::process::id()
        ));
        let _ = fs::remove_dir_all(&staging);
        fs::create_dir_all(staging.join("checkpoints")).map_err(io_at(path))?;
        // Errors name the file the user will look for, not the staging folder's.
        let config_path = path.join("config.toml");
        let staged = fsio::write_atomic(&staging.join("config.toml"), config.to_toml().as_bytes())
            .map_err(|e| match fsio::disk_full_in(&e) {
                Some(_) => io_at(&config_path)(io::Error::from(io::ErrorKind::StorageFull)),
                None => io_at(&config_path)(e),
            })
            .and_then(|()| fs::rename(&staging, path).map_err(io_at(path)));
        if let Err(e) = staged {
            let _ = fs::remove_dir_all(&staging);
            return Err(if path.exists() {
                RunError::Exists(path.to_path_buf())
            } else {
                e
            });
        }
        Self::lock(path)
    }

    /// Opens an existing run, checking that `expected` (when given) is the config it was started with.
    pub fn open(path: &Path, expected: Option<&Config>) -> Result<Self, RunError> {
        if !path.join("config.toml").is_file() {
            return Err(RunError::NotARun(path.to_path_buf()));
        }
        let run = Self::lock(path)?;
        if let Some(expected) = expected {
            let saved = run.config()?;
            let differences = saved.differences(expected);
            if !differences.is_empty() {
                return Err(RunError::ConfigMismatch {
                    dir: path.to_path_buf(),
                    differences,
                });
            }
        }
        Ok(run)
    }

    fn lock(path: &Path) -> Result<Self, RunError> {
        let lock_path = path.join("LOCK");
        // `bex sweep status` probes LOCK with a shared lock held for microseconds; a trainer
        // starting at that instant retries for up to LOCK_PATIENCE before calling the run in use.
        let lock = fsio::lock_exclusive(&lock_path, LOCK_PATIENCE)
            .map_err(io_at(&lock_path))?
            .ok_or_else(|| RunError::InUse(path.to_path_buf()))?;
        // Holding the lock, no other process can be writing here: any temporary file is left
        // from a process killed mid-write (a checkpoint's holds the whole replay buffer).
        for dir in [path.to_path_buf(), path.join("checkpoints")] {
            fsio::remove_left_overs(&dir)
                .map_err(|(path, source)| RunError::Io { path, source })?;
        }
        Ok(Self {
            path: path.to_path_buf(),
            _lock: lock,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn config_path(&self) -> PathBuf {
        self.path.join("config.toml")
    }

    /// `machine.toml`: where the run was trained ([`crate::machine`]).
    pub fn machine_path(&self) -> PathBuf {
        self.path.join("machine.toml")
    }

    pub fn metrics_path(&self) -> PathBuf {
        self.path.join("metrics.csv")
    }

    pub fn config(&self) -> Result<Config, RunError> {
        read_config(&self.path)
    }

    pub fn is_done(&self) -> bool {
        self.path.join("DONE").exists()
    }

    /// Marks the run finished; written last, after the final checkpoint.
    pub fn mark_done(&self) -> Result<(), RunError> {
        write_atomic(&self.path.join("DONE"), b"")
    }

    /// Removes the run's folder when it holds no checkpoint and no evaluation row yet (a start
    /// that failed before training did anything); returns whether it did.
    pub fn remove_if_unstarted(self) -> Result<bool, RunError> {
        let rows = fs::read(self.metrics_path())
            .map(|m| m.iter().filter(|&&b| b == b'\n').count())
            .unwrap_or(0);
        if self.latest_checkpoint()?.is_some() || rows > 1 {
            return Ok(false);
        }
        fs::remove_dir_all(&self.path).map_err(io_at(&self.path))?;
        Ok(true)
    }

    /// The path a checkpoint at `step` is written to.
    pub fn checkpoint_path(&self, step: u64) -> PathBuf {
        self.path
            .join("checkpoints")
            .join(format!("step-{step:010}.pt"))
    }

    /// The world-model ensemble's file belonging to the checkpoint at `step` (written before it).
    pub fn model_checkpoint_path(&self, step: u64) -> PathBuf {
        model_checkpoint_path(&self.path, step)
    }

    /// The newest checkpoint, if any.
    pub fn latest_checkpoint(&self) -> Result<Option<PathBuf>, RunError> {
        latest_checkpoint(&self.path)
    }

    /// Writes a checkpoint atomically, then removes older ones (each holds the whole replay buffer).
    pub fn save_checkpoint(
        &self,
        step: u64,
        tensors: &[(String, Tensor)],
    ) -> Result<PathBuf, RunError> {
        let path = self.checkpoint_path(step);
        save_tensors(tensors, &path)?;
        // Older checkpoints and their ensemble files; the new pair stays.
        let keep = [path.clone(), self.model_checkpoint_path(step)];
        let folder = self.path.join("checkpoints");
        for entry in fs::read_dir(&folder).map_err(io_at(&folder))? {
            let old = entry.map_err(io_at(&folder))?.path();
            if !keep.contains(&old) && !fsio::is_hidden(&old) {
                fs::remove_file(&old).map_err(io_at(&old))?;
            }
        }
        Ok(path)
    }
}

/// Saves named tensors (libtorch's format) atomically to `path`.
/// Serialised in memory and written with Rust's I/O ([`fsio::write_tensors`]), so a full disk is
/// an error, never libtorch's abort.
pub fn save_tensors(tensors: &[(String, Tensor)], path: &Path) -> Result<(), RunError> {
    fsio::write_tensors(path, tensors).map_err(io_at(path))
}

fn model_checkpoint_path(dir: &Path, step: u64) -> PathBuf {
    dir.join("checkpoints").join(format!("model-{step:010}.pt"))
}

fn read_config(dir: &Path) -> Result<Config, RunError> {
    let path = dir.join("config.toml");
    let text = fs::read_to_string(&path).map_err(|_| RunError::NotARun(dir.to_path_buf()))?;
    Ok(Config::from_toml(&text, &path.display().to_string())?)
}

fn checkpoints(dir: &Path) -> Result<Vec<PathBuf>, RunError> {
    let folder = dir.join("checkpoints");
    let mut found: Vec<PathBuf> = match fs::read_dir(&folder) {
        Ok(entries) => entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                let name = p
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default();
                name.starts_with("step-") && name.ends_with(".pt")
            })
            .collect(),
        Err(e) if e.kind() == io::ErrorKind::NotFound => Vec::new(),
        Err(e) => {
            return Err(RunError::Io {
                path: folder,
                source: e,
            });
        }
    };
    found.sort();
    Ok(found)
}

fn latest_checkpoint(dir: &Path) -> Result<Option<PathBuf>, RunError> {
    Ok(checkpoints(dir)?.pop())
}

/// Named tensors of a checkpoint file.
pub struct CheckpointFile {
    path: PathBuf,
    tensors: Vec<(String, Tensor)>,
}

impl CheckpointFile {
    pub fn read(path: &Path, device: Device) -> Result<Self, RunError> {
        let tensors =
            fsio::read_tensors(path, device).map_err(|e| RunError::CorruptCheckpoint {
                path: path.to_path_buf(),
                reason: first_line(&e.to_string()),
            })?;
        Ok(Self {
            path: path.to_path_buf(),
            tensors,
        })
    }

    pub fn get(&self, name: &str) -> Option<Tensor> {
        self.tensors
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, t)| t.shallow_clone())
    }

    /// A named tensor that must be present.
    pub fn need(&self, name: &str) -> Result<Tensor, RunError> {
        self.get(name)
            .ok_or_else(|| self.corrupt(format!("missing tensor `{name}`")))
    }

    pub fn corrupt(&self, reason: String) -> RunError {
        RunError::CorruptCheckpoint {
            path: self.path.clone(),
            reason,
        }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

fn first_line(message: &str) -> String {
    message.lines().next().unwrap_or("").to_string()
}

/// Bytes as a tensor, for state that is not a tensor (JSON) inside one checkpoint file.
pub fn bytes_tensor(bytes: &[u8]) -> Tensor {
    Tensor::from_slice(bytes)
}

pub fn tensor_bytes(t: &Tensor) -> Result<Vec<u8>, String> {
    Vec::<u8>::try_from(t.to_device(Device::Cpu)).map_err(|e| e.to_string())
}

/// Everything that evolves during training apart from tensors; saved as JSON in each checkpoint
/// (the `state` tensor), beside the agent's tensors, the replay rows and the metrics rows.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointState {
    /// Environment steps taken.
    pub step: u64,
    /// Episodes finished.
    pub episodes: u64,
    /// Evaluations written to `metrics.csv`.
    pub evaluations: u64,
    /// The step at or after which the next checkpoint is due.
    pub next_checkpoint: u64,
    /// The generator behind actions, noise, sampling and resets.
    pub rng: Rng,
    /// core-nostd's generator behind the Gibbs draws.
    pub select_rng: [u64; 2],
    /// The generator behind MVE's rollout members and sampled transitions.
    pub model_rng: Rng,
    pub temperature: Temperature,
    pub adam_steps: (i64, i64),
    pub replay_cursor: usize,
    /// Training metrics since the last row.
    pub window: Window,
    /// Length of `metrics.csv` when the checkpoint was taken.
    pub metrics_bytes: u64,
    /// The controller in the loop (`--explorer int8|pil|hil`); its live model is the tensor
    /// `robot_model`.
    #[serde(default)]
    pub robot: Option<crate::robot::RobotState>,
}

impl CheckpointState {
    pub fn decode(file: &CheckpointFile) -> Result<Self, RunError> {
        let bytes = tensor_bytes(&file.need("state")?).map_err(|e| file.corrupt(e))?;
        serde_json::from_slice(&bytes).map_err(|e| file.corrupt(format!("state: {e}")))
    }
}

/// A trained run as `bex eval` and `bex export` need it.
pub struct LoadedRun {
    pub config: Config,
    /// Gymnasium id, e.g. `HalfCheetah-v4`.
    pub task_id: String,
    /// Environment steps the checkpoint was taken at.
    pub step: u64,
    pub actor: Actor,
    /// Every observation in the replay buffer, `[len, obs_dim]` (export calibration).
    pub states: Tensor,
    /// The world-model ensemble, for the model-based algos.
    pub ensemble: Option<Ensemble>,
    /// The checkpoint file it was loaded from.
    pub checkpoint: CheckpointFile,
}

/// Loads the run in `dir` from its latest checkpoint, or from `checkpoint` when given.
/// Reads only; a run being trained can be loaded (the checkpoint files are written atomically).
pub fn load_run(dir: &Path, checkpoint: Option<&Path>) -> Result<LoadedRun, RunError> {
    let config = read_config(dir)?;
    if let Some(path) = checkpoint {
        return load_checkpoint(dir, config, path);
    }
    // A trainer writing this run replaces its latest checkpoint and then deletes the older pair,
    // possibly between our reading the checkpoint and its ensemble file: then load the new latest.
    let mut attempts = 0;
    loop {
        let path =
            latest_checkpoint(dir)?.ok_or_else(|| RunError::NoCheckpoint(dir.to_path_buf()))?;
        match load_checkpoint(dir, config.clone(), &path) {
            Err(_) if attempts < 3 && latest_checkpoint(dir)?.as_ref() != Some(&path) => {
                attempts += 1;
            }
            loaded => return loaded,
        }
    }
}

/// [`load_run`] from the checkpoint at `path`.
fn load_checkpoint(dir: &Path, config: Config, path: &Path) -> Result<LoadedRun, RunError> {
    let file = CheckpointFile::read(path, Device::Cpu)?;
    let state = CheckpointState::decode(&file)?;
    let task = crate::tasks::make(&config.task).map_err(|e| file.corrupt(e.to_string()))?;
    let (obs_dim, action_dim) = (task.info().obs_dim, task.info().action_dim);
    let mut rng = crate::nn::rng(0, 0);
    let mut actor = Actor::new(obs_dim, action_dim, &config, &mut rng, Device::Cpu);
    actor
        .net
        .params
        .load(&file.need("actor")?)
        .map_err(|e| file.corrupt(format!("`actor`: {e}")))?;
    let replay = file.need("replay")?;
    if replay.dim() != 2 || replay.size()[1] != (2 * obs_dim + action_dim + 2) as i64 {
        let shape = replay.size();
        return Err(file.corrupt(format!(
            "replay rows of shape {shape:?} do not fit {}",
            config.task
        )));
    }
    let states = replay.narrow(1, 0, obs_dim as i64);
    let ensemble = if config.algo.uses_model() {
        let mut ensemble = Ensemble::new(
            obs_dim,
            action_dim,
            &config.world_model(),
            &mut rng,
            Device::Cpu,
        )
        .map_err(|e| file.corrupt(e.to_string()))?;
        let model_path = model_checkpoint_path(dir, state.step);
        ensemble
            .load(&model_path)
            .map_err(|e| file.corrupt(e.to_string()))?;
        Some(ensemble)
    } else {
        None
    };
    Ok(LoadedRun {
        task_id: config.task.clone(),
        step: state.step,
        config,
        actor,
        states,
        ensemble,
        checkpoint: file,
    })
}
