//! What drives a recorded task: anything that answers an observation with an action, and the
//! three that need no libtorch (an exported `.bexq` on the no_std core, a `.bexf` float actor, a
//! recorded action trace replayed).
use crate::VideoError;
use bex_core::export::{FloatPolicy, read_bounded};
use bex_core::{HostController, Mode, Model, Rng};
use std::path::{Path, PathBuf};

/// A policy, called once per task step.
pub trait Actor {
    /// Starts an episode whose task was reset with `seed`.
    fn reset(&mut self, seed: u64) -> Result<(), String>;
    /// The action for `obs`, in the task's units.
    fn act(&mut self, obs: &[f32]) -> Result<Vec<f32>, String>;
}

/// The largest model file read (a float policy is four times its int8 file).
const MAX_MODEL_BYTES: u64 = 256 << 20;

/// An exported file: a weights file (`BEXQ`) or a float policy (`BEXF`), told by its magic.
pub enum ModelFile {
    Quant { path: PathBuf, bytes: Vec<u8> },
    Float { path: PathBuf, policy: FloatPolicy },
}

impl ModelFile {
    /// Reads and checks `path`; a missing, unreadable or corrupt file is one message.
    pub fn read(path: &Path) -> Result<Self, VideoError> {
        let fail = |reason: String| VideoError::Model {
            path: path.to_path_buf(),
            reason,
        };
        if path.is_dir() {
            return Err(fail("is a folder, not a .bexq or .bexf file".into()));
        }
        let bytes = read_bounded(path, MAX_MODEL_BYTES).map_err(|e| fail(e.to_string()))?;
        match bytes.get(..4) {
            Some(b"BEXQ") => {
                Model::from_bytes(&bytes).map_err(|e| fail(e.to_string()))?;
                Ok(Self::Quant {
                    path: path.to_path_buf(),
                    bytes,
                })
            }
            Some(b"BEXF") => Ok(Self::Float {
                path: path.to_path_buf(),
                policy: FloatPolicy::from_bytes(&bytes).map_err(|e| fail(e.to_string()))?,
            }),
            _ => Err(fail(
                "not a bex weights file (.bexq) or float policy (.bexf)".into(),
            )),
        }
    }

    pub fn path(&self) -> &Path {
        match self {
            Self::Quant { path, .. } | Self::Float { path, .. } => path,
        }
    }

    /// The task the file was exported for.
    pub fn task(&self) -> String {
        match self {
            Self::Quant { bytes, .. } => Model::from_bytes(bytes)
                .map(|m| m.task().to_owned())
                .unwrap_or_default(),
            Self::Float { policy, .. } => policy.task.clone(),
        }
    }

    /// The file's policy: `exploring` runs a weights file's bounded exploration (its ensemble and
    /// selection, on the no_std core); a float policy holds only the deterministic actor.
    pub fn actor(&self, exploring: bool) -> Result<Box<dyn Actor + '_>, VideoError> {
        let fail = |reason: String| VideoError::Model {
            path: self.path().to_path_buf(),
            reason,
        };
        match self {
            Self::Quant { bytes, .. } => {
                let model = Model::from_bytes(bytes).map_err(|e| fail(e.to_string()))?;
                if exploring && model.members() == 0 {
                    return Err(fail(
                        "has no ensemble, so it cannot explore (export the run with its world model)".into(),
                    ));
                }
                let controller = HostController::new(model, 0).map_err(|e| fail(e.to_string()))?;
                Ok(Box::new(QuantActor {
                    controller: Box::new(controller),
                    mode: if exploring { Mode::Bounded } else { Mode::Mean },
                }))
            }
            Self::Float { policy, .. } => {
                if exploring {
                    return Err(fail(
                        "is a float policy (.bexf), which holds only the deterministic actor; \
                         explore with the run or its .bexq"
                            .into(),
                    ));
                }
                Ok(Box::new(FloatActor(policy.clone())))
            }
        }
    }

    /// `int8` or `float`, for the overlay.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Quant { .. } => "int8",
            Self::Float { .. } => "float",
        }
    }
}

/// A weights file on the no_std core, as the robot runs it (`Controller::act`).
pub struct QuantActor<'m> {
    controller: Box<HostController<'m>>,
    mode: Mode,
}

impl Actor for QuantActor<'_> {
    fn reset(&mut self, seed: u64) -> Result<(), String> {
        // What firmware-sim (and the firmware on a PIL reset) does.
        *self.controller.rng_mut() = Rng::new(seed);
        Ok(())
    }

    fn act(&mut self, obs: &[f32]) -> Result<Vec<f32>, String> {
        self.controller
            .act(obs, self.mode)
            .map(<[f32]>::to_vec)
            .map_err(|e| format!("the controller refused the tick: {e}"))
    }
}

/// A float policy's deterministic action.
pub struct FloatActor(pub FloatPolicy);

impl Actor for FloatActor {
    fn reset(&mut self, _seed: u64) -> Result<(), String> {
        Ok(())
    }

    fn act(&mut self, obs: &[f32]) -> Result<Vec<f32>, String> {
        Ok(self.0.act(obs))
    }
}

/// Recorded episodes' actions, replayed: the task is deterministic, so the same seed and the
/// same actions are the same episode (what firmware-sim records after running it). Each reset
/// starts the next episode.
pub struct Replay {
    episodes: Vec<Vec<f32>>,
    width: usize,
    episode: Option<usize>,
    next: usize,
}

impl Replay {
    /// `episodes[k]` is episode k's actions, `steps x width`, row-major.
    pub fn new(episodes: Vec<Vec<f32>>, width: usize) -> Self {
        Self {
            episodes,
            width,
            episode: None,
            next: 0,
        }
    }
}

impl Actor for Replay {
    fn reset(&mut self, _seed: u64) -> Result<(), String> {
        let episode = self.episode.map_or(0, |e| e + 1);
        if episode >= self.episodes.len() {
            return Err("no more recorded episodes".into());
        }
        self.episode = Some(episode);
        self.next = 0;
        Ok(())
    }

    fn act(&mut self, _obs: &[f32]) -> Result<Vec<f32>, String> {
        let actions = self
            .episode
            .and_then(|e| self.episodes.get(e))
            .ok_or("replay not reset")?;
        let start = self.next * self.width;
        let row = actions
            .get(start..start + self.width)
            .ok_or("the recorded episode has no more actions")?;
        self.next += 1;
        Ok(row.to_vec())
    }
}
