//! Gymnasium 1.4.0's MuJoCo tasks (HalfCheetah, Hopper, Walker2d, Ant, Swimmer, InvertedPendulum,
//! InvertedDoublePendulum; v4 and v5), addressed by their Gymnasium ids, on mujoco-rs.
//!
//! This crate owns the physics of a task and everything Gymnasium computes from it: observation,
//! reward and its info breakdown, termination, the 1000-step truncation, reset noise, `dt` and
//! action bounds. Linked to the same `libmujoco` it reproduces Gymnasium's trajectories exactly
//! (`tests/parity.rs` replays recorded ones). It must never deviate from Gymnasium silently: a
//! difference from the Python original is a bug, and every place where Gymnasium's own
//! arithmetic matters (float32 control cost, lagged body positions, the healthy reward on the
//! terminating step) is written the way Gymnasium computes it. A task never resets itself and
//! never clips actions: what follows `terminated` or `truncated` is the caller's decision, and
//! MuJoCo clamps controls to their range as it does under Gymnasium.
//!
//! ```
//! let mut task = bex_tasks::make("Hopper-v4")?;
//! let obs = task.reset(Some(0));
//! let step = task.step(&vec![0.0; task.info().action_dim])?;
//! assert_eq!(step.obs.len(), obs.len());
//! # Ok::<(), bex_tasks::TaskError>(())
//! ```
//!
//! The model files are Gymnasium's own XML, read from `$BEX_GYM_ASSETS` (at run time, else the
//! value at build time); a missing folder is [`TaskError::MissingAssets`], never a panic.
//!
//! Modules: `family` (what distinguishes one family: model file, observation, reward,
//! termination, reset noise) with one file per family, `assets` (finding and loading the XML).
//! [`Task`] owns what every family shares: stepping, the episode clock and the seeded RNG.
mod ant;
mod assets;
mod family;
mod half_cheetah;
mod hopper;
mod inverted_double_pendulum;
mod inverted_pendulum;
mod swimmer;
mod walker2d;

#[cfg(test)]
mod tests;

use family::{Family, Noise, Version};
use mujoco_rs::prelude::{MjData, MjModel};
use rand_distr::{Distribution, StandardNormal, Uniform};
use rand_pcg::Pcg64;
use rand_pcg::rand_core::SeedableRng;
use std::fmt;
use std::path::PathBuf;

/// The physics state of one task: MuJoCo's data, owning its model.
pub(crate) type Data = MjData<Box<MjModel>>;

/// Every Gymnasium time limit of these tasks (`max_episode_steps` in Gymnasium's registry).
const MAX_EPISODE_STEPS: usize = 1000;

/// The seed of a task that was never reset with one. Gymnasium draws from OS entropy here; a
/// fixed seed keeps a run a pure function of its inputs.
const DEFAULT_SEED: u64 = 0;

/// The Gymnasium ids this module knows, in Gymnasium's order.
const IDS: [&str; 14] = [
    "HalfCheetah-v4",
    "HalfCheetah-v5",
    "Hopper-v4",
    "Hopper-v5",
    "Walker2d-v4",
    "Walker2d-v5",
    "Ant-v4",
    "Ant-v5",
    "Swimmer-v4",
    "Swimmer-v5",
    "InvertedPendulum-v4",
    "InvertedPendulum-v5",
    "InvertedDoublePendulum-v4",
    "InvertedDoublePendulum-v5",
];

/// The 14 Gymnasium ids [`make`] accepts.
pub fn ids() -> &'static [&'static str] {
    &IDS
}

/// What can go wrong when making or driving a task.
#[derive(Debug)]
pub enum TaskError {
    UnknownTask {
        id: String,
    },
    MissingAssets {
        dir: PathBuf,
    },
    Model {
        path: PathBuf,
        reason: String,
    },
    ActionWidth {
        id: &'static str,
        expected: usize,
        got: usize,
    },
    NonFiniteAction {
        id: &'static str,
        index: usize,
        value: f32,
    },
    StateWidth {
        id: &'static str,
        what: &'static str,
        expected: usize,
        got: usize,
    },
    NonFiniteState {
        id: &'static str,
        what: &'static str,
        index: usize,
        value: f64,
    },
}

impl fmt::Display for TaskError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::UnknownTask { id } => {
                write!(f, "unknown task '{id}'; known tasks: {}", IDS.join(", "))
            }
            Self::MissingAssets { dir } => write!(
                f,
                "the Gymnasium task models are not in {} (set BEX_GYM_ASSETS, or run scripts/setup.sh)",
                dir.display()
            ),
            Self::Model { path, reason } => {
                write!(f, "MuJoCo could not load {}: {reason}", path.display())
            }
            Self::ActionWidth { id, expected, got } => {
                write!(f, "{id} takes actions of {expected} values, got {got}")
            }
            Self::NonFiniteAction { id, index, value } => write!(
                f,
                "{id}: action value {index} is not a finite number ({value})"
            ),
            Self::StateWidth {
                id,
                what,
                expected,
                got,
            } => write!(f, "{id} has {expected} {what} values, got {got}"),
            Self::NonFiniteState {
                id,
                what,
                index,
                value,
            } => write!(f, "{id}: {what}[{index}] is not a finite number ({value})"),
        }
    }
}

impl std::error::Error for TaskError {}

/// The fixed facts of a task, as Gymnasium's spaces and registry give them.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskInfo {
    /// The Gymnasium id, e.g. `Hopper-v4`.
    pub id: &'static str,
    /// Length of an observation (Gymnasium's `observation_space.shape[0]`).
    pub obs_dim: usize,
    /// Length of an action (`action_space.shape[0]` = the model's number of actuators).
    pub action_dim: usize,
    /// Lower action bounds: the actuators' `ctrlrange`, rounded to float32 as Gymnasium's Box is.
    pub action_low: Vec<f64>,
    /// Upper action bounds, likewise.
    pub action_high: Vec<f64>,
    /// Seconds of simulated time per step: `timestep * frame_skip`.
    pub dt: f64,
    /// Steps after which an episode is truncated.
    pub max_episode_steps: usize,
    /// MuJoCo steps per task step.
    pub frame_skip: usize,
}

/// The outcome of one [`Task::step`], as Gymnasium's `step` returns it.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub obs: Vec<f64>,
    pub reward: f64,
    /// The task's termination rule fired (unhealthy, pole fallen): the value of the next state is 0.
    pub terminated: bool,
    /// The time limit ended the episode; the next state still has a value.
    pub truncated: bool,
    /// Gymnasium's info dict for this id, in its key order (empty for IP/IDP v4, as in Gymnasium).
    pub info: Vec<(&'static str, f64)>,
}

/// One Gymnasium task: the MuJoCo model and data, the task's rules, its episode clock and RNG.
pub struct Task {
    info: TaskInfo,
    family: Box<dyn Family>,
    data: Data,
    rng: Pcg64,
    elapsed: usize,
}

/// Makes the task with Gymnasium id `id` (e.g. `HalfCheetah-v4`), loading its model from
/// `$BEX_GYM_ASSETS`. The task starts at rest in the model's default pose; an episode starts
/// with [`Task::reset`] or [`Task::set_state`].
pub fn make(id: &str) -> Result<Task, TaskError> {
    let (id, family) = family_of(id)?;
    let model = assets::load(family.xml())?;
    let mut data = MjData::new(Box::new(model));
    data.forward();
    let frame_skip = family.frame_skip();
    let model = data.model();
    let (action_low, action_high) = model
        .actuator_ctrlrange()
        .iter()
        .map(|&[low, high]| (f64::from(low as f32), f64::from(high as f32)))
        .unzip();
    let info = TaskInfo {
        id,
        obs_dim: family.obs_dim(),
        action_dim: model.nu() as usize,
        action_low,
        action_high,
        // Gymnasium: `self.model.opt.timestep * self.frame_skip`, in f64.
        dt: model.opt().timestep * frame_skip as f64,
        max_episode_steps: MAX_EPISODE_STEPS,
        frame_skip,
    };
    Ok(Task {
        info,
        family,
        data,
        rng: Pcg64::seed_from_u64(DEFAULT_SEED),
        elapsed: 0,
    })
}

fn family_of(id: &str) -> Result<(&'static str, Box<dyn Family>), TaskError> {
    let known = IDS.iter().find(|&&known| known == id);
    let Some(&id) = known else {
        return Err(TaskError::UnknownTask { id: id.to_owned() });
    };
    let (name, version) = id
        .rsplit_once('-')
        .expect("every known id ends in -v4 or -v5");
    let version = if version == "v4" {
        Version::V4
    } else {
        Version::V5
    };
    let family: Box<dyn Family> = match name {
        "HalfCheetah" => Box::new(half_cheetah::HalfCheetah::new(version)),
        "Hopper" => Box::new(hopper::Hopper::new(version)),
        "Walker2d" => Box::new(walker2d::Walker2d::new(version)),
        "Ant" => Box::new(ant::Ant::new(version)),
        "Swimmer" => Box::new(swimmer::Swimmer::new(version)),
        "InvertedPendulum" => Box::new(inverted_pendulum::InvertedPendulum::new(version)),
        "InvertedDoublePendulum" => Box::new(
            inverted_double_pendulum::InvertedDoublePendulum::new(version),
        ),
        _ => unreachable!("IDS and this match list the same families"),
    };
    Ok((id, family))
}

impl Task {
    pub fn info(&self) -> &TaskInfo {
        &self.info
    }

    /// Starts an episode the way Gymnasium's `reset` does: `mj_resetData`, then the task's reset
    /// noise (all qpos draws, then all qvel draws) around the model's default pose. `Some(seed)`
    /// reseeds the RNG; `None` continues its stream. Our RNG is PCG64 from `rand_pcg`, so the noise
    /// has Gymnasium's distributions but not numpy's exact draws.
    pub fn reset(&mut self, seed: Option<u64>) -> Vec<f64> {
        if let Some(seed) = seed {
            self.rng = Pcg64::seed_from_u64(seed);
        }
        let (qpos_noise, qvel_noise) = self.family.reset_noise();
        // mj_resetData leaves qpos at the model's default pose (Gymnasium's init_qpos) and qvel at
        // zero (init_qvel): the noise is added in place.
        self.data.reset();
        for q in self.data.qpos_mut() {
            *q += draw(qpos_noise, &mut self.rng);
        }
        for v in self.data.qvel_mut() {
            *v += draw(qvel_noise, &mut self.rng);
        }
        self.start_episode()
    }

    /// Starts an episode from the given state, the way Gymnasium's `set_state` does right after a
    /// `reset`: `mj_resetData` (so no warm-start from an earlier state leaks in), qpos and qvel
    /// imposed, `mj_forward`. Returns the observation of that state.
    pub fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<Vec<f64>, TaskError> {
        let model = self.data.model();
        let id = self.info.id;
        for (what, values, expected) in [
            ("qpos", qpos, model.nq() as usize),
            ("qvel", qvel, model.nv() as usize),
        ] {
            if values.len() != expected {
                return Err(TaskError::StateWidth {
                    id,
                    what,
                    expected,
                    got: values.len(),
                });
            }
            if let Some((index, &value)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                return Err(TaskError::NonFiniteState {
                    id,
                    what,
                    index,
                    value,
                });
            }
        }
        Ok(self.impose(qpos, qvel))
    }

    fn impose(&mut self, qpos: &[f64], qvel: &[f64]) -> Vec<f64> {
        self.data.reset();
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.start_episode()
    }

    /// Completes the state imposed on freshly reset data (Gymnasium's `set_state` ends in
    /// `mj_forward`) and restarts the episode clock.
    fn start_episode(&mut self) -> Vec<f64> {
        self.data.forward();
        self.elapsed = 0;
        let mut obs = Vec::with_capacity(self.info.obs_dim);
        self.family.observe(&self.data, &mut obs);
        obs
    }

    /// Applies `action` (float32, as Gymnasium's action space; not clipped here: MuJoCo clamps it to
    /// the control range) for `frame_skip` MuJoCo steps and returns what Gymnasium's `step` would.
    /// Stepping on after `terminated` or `truncated` is allowed and continues the physics.
    pub fn step(&mut self, action: &[f32]) -> Result<Step, TaskError> {
        let id = self.info.id;
        if action.len() != self.info.action_dim {
            return Err(TaskError::ActionWidth {
                id,
                expected: self.info.action_dim,
                got: action.len(),
            });
        }
        if let Some((index, &value)) = action.iter().enumerate().find(|(_, a)| !a.is_finite()) {
            return Err(TaskError::NonFiniteAction { id, index, value });
        }
        let before = self.family.position(&self.data);
        for (ctrl, &a) in self.data.ctrl_mut().iter_mut().zip(action) {
            *ctrl = f64::from(a);
        }
        for _ in 0..self.info.frame_skip {
            self.data.step();
        }
        // Gymnasium calls mj_rnePostConstraint after every step to fill cfrc_ext. It only derives
        // force outputs and never feeds back into the dynamics, so tasks that do not read
        // cfrc_ext skip it.
        if self.family.reads_contact_forces() {
            self.data.rne_post_constraint();
        }
        self.elapsed += 1;
        let mut obs = Vec::with_capacity(self.info.obs_dim);
        self.family.observe(&self.data, &mut obs);
        let outcome = self.family.outcome(&family::Transition {
            data: &self.data,
            before,
            action,
            dt: self.info.dt,
        });
        Ok(Step {
            obs,
            reward: outcome.reward,
            terminated: outcome.terminated,
            truncated: self.elapsed >= self.info.max_episode_steps,
            info: outcome.info,
        })
    }

    /// The MuJoCo model the task steps (read only: `bex-video` renders from a copy of it).
    pub fn model(&self) -> &MjModel {
        self.data.model()
    }

    /// The current joint positions (Gymnasium's `data.qpos`).
    pub fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }

    /// The current joint velocities (Gymnasium's `data.qvel`).
    pub fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }

    /// The task's termination rule evaluated on an observation alone, for model-based value
    /// expansion on predicted states. Exact where the observation holds what the rule reads;
    /// each family documents where it can only approximate the rule.
    /// `obs` must have `obs_dim` values.
    pub fn terminated_from_obs(&self, obs: &[f32]) -> bool {
        debug_assert_eq!(
            obs.len(),
            self.info.obs_dim,
            "observation width of {}",
            self.info.id
        );
        self.family.terminated_from_obs(obs)
    }
}

/// A task's model stepped with nothing around it (`mj_step` x frame_skip): the baseline that
/// `bex bench env` measures the task's overhead against.
pub struct BarePhysics {
    data: Data,
    frame_skip: usize,
}

impl BarePhysics {
    pub fn new(id: &str) -> Result<Self, TaskError> {
        let (_, family) = family_of(id)?;
        let model = assets::load(family.xml())?;
        Ok(Self {
            data: MjData::new(Box::new(model)),
            frame_skip: family.frame_skip(),
        })
    }

    /// Puts the physics in the given state the way [`Task::set_state`] does.
    pub fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) {
        self.data.reset();
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
    }

    pub fn step(&mut self, action: &[f32]) {
        for (ctrl, &a) in self.data.ctrl_mut().iter_mut().zip(action) {
            *ctrl = f64::from(a);
        }
        for _ in 0..self.frame_skip {
            self.data.step();
        }
    }
}

fn draw(noise: Noise, rng: &mut Pcg64) -> f64 {
    match noise {
        // numpy's uniform(low, high) is half-open [low, high); so is rand's Uniform::new.
        Noise::Uniform(scale) => Uniform::new(-scale, scale)
            .expect("scale is positive")
            .sample(rng),
        Noise::Normal(scale) => {
            let z: f64 = StandardNormal.sample(rng);
            scale * z
        }
    }
}

// The README's example is compiled and run with the doctests.
#[cfg(doctest)]
#[doc = include_str!("../README.md")]
struct ReadmeExample;
