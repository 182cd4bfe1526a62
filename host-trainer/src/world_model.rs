//! The world-model ensemble Ω = {p_φ^m(s' | s, a)}, m = 1..M (paper, section 3.2).
//!
//! Owns: the M member networks, run together as batched matmuls (weights `[M, in, out]`, one `bmm`
//! per layer for all members), their training on bootstrap minibatches, the input/target
//! normalisation statistics, the single-member transitions MVE rolls out with, the float export
//! handed to the quantizer, and checkpoints of all of it (weights, normaliser, optimiser state).
//!
//! Every member maps (z-scored s, a in [-1, 1]) to the z-scored state delta (s' - s) and the reward
//! (raw units). Probabilistic heads (a mean and a bounded log-variance per output, Gaussian negative
//! log-likelihood, as in PETS and MBPO) are the default; a deterministic MSE head is an option.
//!
//! Must never: choose actions (that is `exploration`), read the replay buffer (the caller passes
//! tensors, one bootstrap minibatch per member), or know about SAC's networks.
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, TchError, Tensor};

use crate::nn::{self, Adam, Params, Rng, StackedMlp};

/// Which output head the members have.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Head {
    /// Mean and bounded log-variance per output, trained with the Gaussian NLL (PETS, MBPO).
    Probabilistic,
    /// Mean only, trained with the mean squared error.
    Deterministic,
}

/// Hyper-parameters of the ensemble. Its schedule (updates per env step, normaliser refreshes) is
/// the training loop's, in its config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WorldModelConfig {
    /// M, the number of members. Paper, section 3.2 (Ω_{M=5}).
    pub members: usize,
    /// Hidden layer widths, ReLU between layers. [128, 128]: the authors' library
    /// (UoA-CARES cares_reinforcement_learning, `hidden_size = 128`, two layers); MBPO uses [200; 4].
    pub hidden: Vec<usize>,
    /// Output head. Probabilistic: DESIGN.md, after PETS (Chua et al. 2018) and MBPO.
    pub head: Head,
    /// Adam learning rate. 1e-3: the authors' library and MBPO.
    pub lr: f64,
    /// Transitions in each member's bootstrap minibatch. 256: SB3's SAC batch, as MBPO's model batch.
    pub batch_size: usize,
    /// L2 penalty coefficient on the weights, added to the loss as `wd * sum(w^2) / 2` (MBPO's form).
    /// 0: the authors' library uses none (MBPO uses 2.5e-5 to 1e-4, growing with depth).
    pub weight_decay: f64,
    /// Weight of the soft log-variance bound regulariser `sum(max_logvar) - sum(min_logvar)`.
    /// 0.01: PETS and MBPO.
    pub logvar_bound_weight: f64,
    /// Initial learnt upper log-variance bound (normalised units). 0.5: PETS and MBPO.
    pub init_max_logvar: f64,
    /// Initial learnt lower log-variance bound (normalised units). -10: PETS and MBPO.
    pub init_min_logvar: f64,
}

impl Default for WorldModelConfig {
    fn default() -> Self {
        Self {
            members: 5,
            hidden: vec![128, 128],
            head: Head::Probabilistic,
            lr: 1e-3,
            batch_size: 256,
            weight_decay: 0.0,
            logvar_bound_weight: 0.01,
            init_max_logvar: 0.5,
            init_min_logvar: -10.0,
        }
    }
}

impl WorldModelConfig {
    /// MBPO's member architecture: four hidden layers of 200 (Janner et al. 2019, appendix C).
    pub fn mbpo() -> Self {
        Self {
            hidden: vec![200; 4],
            ..Self::default()
        }
    }

    /// Checks every field; the message names the field and the allowed range.
    pub fn validate(&self) -> Result<(), WorldModelError> {
        let bad = |msg: &str| Err(WorldModelError::Config(msg.to_string()));
        if self.members < 2 {
            return bad(
                "world_model.members must be at least 2: the uncertainty is a variance across members",
            );
        }
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return bad("world_model.hidden must list at least one layer width, each at least 1");
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad("world_model.lr must be a positive number");
        }
        if self.batch_size == 0 {
            return bad("world_model.batch_size must be at least 1");
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return bad("world_model.weight_decay must be zero or positive");
        }
        if !(self.logvar_bound_weight.is_finite() && self.logvar_bound_weight >= 0.0) {
            return bad("world_model.logvar_bound_weight must be zero or positive");
        }
        if !(self.init_min_logvar.is_finite()
            && self.init_max_logvar.is_finite()
            && self.init_min_logvar < self.init_max_logvar)
        {
            return bad("world_model.init_min_logvar must be below world_model.init_max_logvar");
        }
        Ok(())
    }
}

/// Everything that can go wrong in the ensemble.
#[derive(Debug, thiserror::Error)]
pub enum WorldModelError {
    #[error("invalid world-model config: {0}")]
    Config(String),
    #[error("{what} has shape {got:?}, expected {expected:?}")]
    Shape {
        what: &'static str,
        got: Vec<i64>,
        expected: Vec<i64>,
    },
    #[error("{0} contains NaN or infinite values")]
    NotFinite(&'static str),
    #[error("the world-model loss became {0}: training diverged")]
    Diverged(f64),
    #[error("member {member} does not exist: the ensemble has {members} members")]
    NoSuchMember { member: usize, members: usize },
    #[error("world-model checkpoint {path}: {reason}")]
    Checkpoint { path: PathBuf, reason: String },
    #[error("cannot write world-model checkpoint {path}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Torch(#[from] TchError),
}

/// What one `update` measured, averaged over members (normalised units for the delta).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelStats {
    /// The minimised loss: NLL (or MSE) summed over members, plus regularisers.
    pub loss: f64,
    /// Mean squared error of the predicted normalised delta.
    pub delta_mse: f64,
    /// Mean squared error of the predicted reward.
    pub reward_mse: f64,
}

/// Prediction error of the mean outputs on transitions the caller supplies ("model error").
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelError {
    /// Mean squared error of the normalised delta, averaged over members, samples and dims.
    pub delta_mse: f64,
    /// Mean squared error of the reward, averaged over members and samples.
    pub reward_mse: f64,
}

/// The ensemble's float weights and normalisation statistics, as the weights-file builder wants them.
#[derive(Debug, Clone)]
pub struct ExportedEnsemble {
    /// Members sliced to the D delta-mean outputs (no reward, no log-variance).
    pub ensemble: bex_core::export::FloatEnsemble,
    pub obs_mean: Vec<f32>,
    pub obs_std: Vec<f32>,
    pub delta_mean: Vec<f32>,
    pub delta_std: Vec<f32>,
}

/// Z-score statistics of observations and state deltas, from the replay buffer.
#[derive(Debug)]
struct Normaliser {
    obs_mean: Tensor,
    obs_std: Tensor,
    delta_mean: Tensor,
    delta_std: Tensor,
}

/// A statistic's spread below this is treated as a constant dimension and given std 1, so the
/// z-score neither divides by zero nor blows measurement noise up (MBPO's StandardScaler does the same).
const MIN_STD: f64 = 1e-6;

/// The probabilistic head's learnt soft log-variance bounds and their optimiser.
struct LogvarBounds {
    /// Leaves `max_logvar` and `min_logvar`, each `[M, 1, D + 1]`.
    params: Params,
    adam: Adam,
}

impl LogvarBounds {
    fn max(&self) -> &Tensor {
        &self.params.leaves()[0]
    }
    fn min(&self) -> &Tensor {
        &self.params.leaves()[1]
    }
}

/// M world models, run as one batched network: `nn`'s [`StackedMlp`] (weights `[M, in, out]`, one
/// `baddbmm` per layer for all members) and its flat [`Adam`], the same code the twin critics use.
pub struct Ensemble {
    config: WorldModelConfig,
    obs_dim: usize,
    action_dim: usize,
    device: Device,
    net: StackedMlp,
    adam: Adam,
    /// Probabilistic head only.
    bounds: Option<LogvarBounds>,
    normaliser: Normaliser,
}

impl std::fmt::Debug for Ensemble {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ensemble")
            .field("config", &self.config)
            .field("obs_dim", &self.obs_dim)
            .field("action_dim", &self.action_dim)
            .finish_non_exhaustive()
    }
}

impl Ensemble {
    /// Fresh members with PyTorch's default `Linear` initialisation, U(-1/sqrt(in), 1/sqrt(in)),
    /// drawn from `rng` (the run's own seeded stream, never torch's global generator), member after
    /// member. The normaliser starts as the identity until the first `refresh_normaliser`.
    pub fn new(
        obs_dim: usize,
        action_dim: usize,
        config: &WorldModelConfig,
        rng: &mut Rng,
        device: Device,
    ) -> Result<Self, WorldModelError> {
        config.validate()?;
        if obs_dim == 0 || action_dim == 0 {
            return Err(WorldModelError::Config(
                "the observation and action dimensions must be at least 1".into(),
            ));
        }
        let members = config.members as i64;
        let outputs = obs_dim + 1;
        let head_width = match config.head {
            Head::Probabilistic => 2 * outputs,
            Head::Deterministic => outputs,
        };
        let mut dims = vec![obs_dim + action_dim];
        dims.extend(&config.hidden);
        dims.push(head_width);
        let net = StackedMlp::new(config.members, &dims, rng, device);
        let adam = Adam::new(&net.params, config.lr);
        let bounds = (config.head == Head::Probabilistic).then(|| {
            let shape = vec![members, 1, outputs as i64];
            let params = Params::filled(
                &[
                    (shape.clone(), config.init_max_logvar),
                    (shape, config.init_min_logvar),
                ],
                device,
            );
            let adam = Adam::new(&params, config.lr);
            LogvarBounds { params, adam }
        });
        let d = obs_dim as i64;
        let opts = (Kind::Float, device);
        let normaliser = Normaliser {
            obs_mean: Tensor::zeros([d], opts),
            obs_std: Tensor::ones([d], opts),
            delta_mean: Tensor::zeros([d], opts),
            delta_std: Tensor::ones([d], opts),
        };
        Ok(Self {
            config: config.clone(),
            obs_dim,
            action_dim,
            device,
            net,
            adam,
            bounds,
            normaliser,
        })
    }

    pub fn config(&self) -> &WorldModelConfig {
        &self.config
    }
    pub fn members(&self) -> usize {
        self.config.members
    }
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }
    pub fn device(&self) -> Device {
        self.device
    }

    /// Gradient steps taken so far (0: the members are still their random initialisation).
    pub fn updates(&self) -> i64 {
        self.adam.state().2
    }

    /// Recomputes the z-score statistics from replay-buffer transitions `obs[N, D]`, `next_obs[N, D]`.
    pub fn refresh_normaliser(
        &mut self,
        obs: &Tensor,
        next_obs: &Tensor,
    ) -> Result<(), WorldModelError> {
        let d = self.obs_dim as i64;
        let n = obs.size().first().copied().unwrap_or(0);
        if n < 2 {
            return Err(WorldModelError::Config(
                "the normaliser needs at least 2 transitions".into(),
            ));
        }
        check_shape("obs", obs, &[n, d])?;
        check_shape("next_obs", next_obs, &[n, d])?;
        check_finite("obs", obs)?;
        check_finite("next_obs", next_obs)?;
        let _guard = tch::no_grad_guard();
        let obs = obs.to_device(self.device).to_kind(Kind::Float);
        let delta = next_obs.to_device(self.device).to_kind(Kind::Float) - &obs;
        let (obs_mean, obs_std) = mean_and_std(&obs);
        let (delta_mean, delta_std) = mean_and_std(&delta);
        self.normaliser = Normaliser {
            obs_mean,
            obs_std,
            delta_mean,
            delta_std,
        };
        Ok(())
    }

    /// One gradient step of all members, member m on its own bootstrap minibatch
    /// `obs[m]`, `act[m]`, `rew[m]`, `next_obs[m]` (shapes `[M, B, D]`, `[M, B, A]`, `[M, B, 1]`, `[M, B, D]`).
    pub fn update(
        &mut self,
        obs: &Tensor,
        act: &Tensor,
        rew: &Tensor,
        next_obs: &Tensor,
    ) -> Result<ModelStats, WorldModelError> {
        let (inputs, targets) = self.training_pair(obs, act, rew, next_obs)?;
        let out = self.net.forward(&inputs);
        let bounds = self.bounds.as_ref().map(|b| b.params.leaves());
        let (loss, stats) = self.objective(&out, self.net.params.leaves(), bounds, &targets)?;
        nn::descend(&loss, self.trained_mut());
        Ok(stats)
    }

    /// The members' normalised inputs `[M, B, D + A]` and targets `[M, B, D + 1]` (normalised
    /// delta, raw reward) for [`Ensemble::update`]'s minibatches.
    pub(crate) fn training_pair(
        &self,
        obs: &Tensor,
        act: &Tensor,
        rew: &Tensor,
        next_obs: &Tensor,
    ) -> Result<(Tensor, Tensor), WorldModelError> {
        let (m, d, a) = (
            self.config.members as i64,
            self.obs_dim as i64,
            self.action_dim as i64,
        );
        let b = obs.size().get(1).copied().unwrap_or(0);
        check_shape("obs", obs, &[m, b, d])?;
        check_shape("act", act, &[m, b, a])?;
        check_shape("rew", rew, &[m, b, 1])?;
        check_shape("next_obs", next_obs, &[m, b, d])?;

        let inputs = self.normalised_inputs(obs, act);
        let delta = (next_obs.to_device(self.device)
            - obs.to_device(self.device)
            - &self.normaliser.delta_mean)
            / &self.normaliser.delta_std;
        let targets = Tensor::cat(
            &[delta, rew.to_device(self.device).to_kind(Kind::Float)],
            -1,
        );
        Ok((inputs, targets))
    }

    /// The minimised loss of one gradient step and what it measured, from the members' raw output
    /// `out[M, B, head]` on [`Ensemble::training_pair`]'s inputs, their trained leaves (the
    /// network's, then the bounds', as [`Ensemble::trained_mut`] orders them: this ensemble's own,
    /// or its members' slices of a stack of several ensembles) and the targets.
    pub(crate) fn objective(
        &self,
        out: &Tensor,
        net: &[Tensor],
        bounds: Option<&[Tensor]>,
        targets: &Tensor,
    ) -> Result<(Tensor, ModelStats), WorldModelError> {
        let d = self.obs_dim as i64;
        let (mean, logvar) = self.split_head(
            out.shallow_clone(),
            bounds.map(|b| (b[0].shallow_clone(), b[1].shallow_clone())),
        );
        let sq_err = (&mean - targets).square();

        // Members are independent: sum their per-member mean losses so each member's gradient
        // does not shrink with M (PETS/MBPO do the same).
        let fit = match &logvar {
            Some(logvar) => ((&sq_err * (-logvar).exp()) + logvar).mean_dim(
                [1i64, 2].as_slice(),
                false,
                Kind::Float,
            ),
            None => sq_err.mean_dim([1i64, 2].as_slice(), false, Kind::Float),
        }
        .sum(Kind::Float);
        // After the fit, in this order: autograd sums a leaf's gradients in the order their ops
        // were recorded, and the bounds' gradient has three terms.
        let mut penalties = Vec::new();
        if let Some(b) = bounds {
            penalties.push(
                (b[0].sum(Kind::Float) - b[1].sum(Kind::Float)) * self.config.logvar_bound_weight,
            );
        }
        if self.config.weight_decay > 0.0 {
            for w in net.iter().step_by(2) {
                penalties.push(w.square().sum(Kind::Float) * (0.5 * self.config.weight_decay));
            }
        }
        let loss = penalties.into_iter().fold(fit, |acc, p| acc + p);

        let loss_value = loss.double_value(&[]);
        if !loss_value.is_finite() {
            return Err(WorldModelError::Diverged(loss_value));
        }
        let _guard = tch::no_grad_guard();
        let stats = ModelStats {
            loss: loss_value,
            delta_mse: sq_err.narrow(2, 0, d).mean(Kind::Float).double_value(&[]),
            reward_mse: sq_err.narrow(2, d, 1).mean(Kind::Float).double_value(&[]),
        };
        Ok((loss, stats))
    }

    /// The trained parameter sets, each with its own Adam (elementwise, so optimisers over
    /// separate buffers are one over their union): the members' network, then (probabilistic
    /// head) the learnt log-variance bounds.
    pub(crate) fn trained_mut(&mut self) -> Vec<(&mut Params, &mut Adam)> {
        let mut sets = vec![(&mut self.net.params, &mut self.adam)];
        if let Some(bounds) = &mut self.bounds {
            sets.push((&mut bounds.params, &mut bounds.adam));
        }
        sets
    }

    /// Every member's mean normalised delta for each (obs, act) pair: `obs[B, D]`, `act[B, A]`
    /// give `[M, B, D]` — the quantity the paper's equation 2 takes the variance of.
    pub fn predict_delta_normalised(
        &self,
        obs: &Tensor,
        act: &Tensor,
    ) -> Result<Tensor, WorldModelError> {
        let (d, a) = (self.obs_dim as i64, self.action_dim as i64);
        let b = obs.size().first().copied().unwrap_or(0);
        check_shape("obs", obs, &[b, d])?;
        check_shape("act", act, &[b, a])?;
        let _guard = tch::no_grad_guard();
        let m = self.config.members as i64;
        let inputs = self
            .normalised_inputs(&obs.unsqueeze(0), &act.unsqueeze(0))
            .expand([m, b, d + a], false);
        let (mean, _) = self.forward(&inputs);
        Ok(mean.narrow(2, 0, d))
    }

    /// One model transition in raw units with member `member`: `obs[B, D]`, `act[B, A]` give
    /// `(next_obs[B, D], reward[B, 1])`. With `sample` the probabilistic head's Gaussian is sampled
    /// with standard normal noise from that generator (PETS's trajectory sampling); otherwise, and
    /// always for the deterministic head, its mean is used.
    pub fn step(
        &self,
        obs: &Tensor,
        act: &Tensor,
        member: usize,
        sample: Option<&mut Rng>,
    ) -> Result<(Tensor, Tensor), WorldModelError> {
        if member >= self.config.members {
            return Err(WorldModelError::NoSuchMember {
                member,
                members: self.config.members,
            });
        }
        let (d, a) = (self.obs_dim as i64, self.action_dim as i64);
        let b = obs.size().first().copied().unwrap_or(0);
        check_shape("obs", obs, &[b, d])?;
        check_shape("act", act, &[b, a])?;
        let _guard = tch::no_grad_guard();
        let obs = obs.to_device(self.device).to_kind(Kind::Float);
        let inputs = self.normalised_inputs(&obs.unsqueeze(0), &act.unsqueeze(0));
        let (mean, logvar) = self.forward_member(&inputs, member as i64);
        let out = match (sample, logvar) {
            (Some(rng), Some(logvar)) => {
                let eps = nn::normal(rng, b as usize, self.obs_dim + 1, self.device).unsqueeze(0);
                &mean + (logvar * 0.5).exp() * eps
            }
            _ => mean,
        }
        .squeeze_dim(0);
        let delta = out.narrow(1, 0, d) * &self.normaliser.delta_std + &self.normaliser.delta_mean;
        Ok((obs + delta, out.narrow(1, d, 1)))
    }

    /// The mean over members of their mean transitions, in raw units: `obs[B, D]`, `act[B, A]` to
    /// `(next_obs[B, D], reward[B, 1])`.
    pub fn step_mean(
        &self,
        obs: &Tensor,
        act: &Tensor,
    ) -> Result<(Tensor, Tensor), WorldModelError> {
        let (d, a) = (self.obs_dim as i64, self.action_dim as i64);
        let b = obs.size().first().copied().unwrap_or(0);
        check_shape("obs", obs, &[b, d])?;
        check_shape("act", act, &[b, a])?;
        let _guard = tch::no_grad_guard();
        let m = self.config.members as i64;
        let obs = obs.to_device(self.device).to_kind(Kind::Float);
        let inputs = self
            .normalised_inputs(&obs.unsqueeze(0), &act.unsqueeze(0))
            .expand([m, b, d + a], false);
        let (mean, _) = self.forward(&inputs);
        let out = mean.mean_dim(0, false, Kind::Float);
        let delta = out.narrow(1, 0, d) * &self.normaliser.delta_std + &self.normaliser.delta_mean;
        Ok((obs + delta, out.narrow(1, d, 1)))
    }

    /// Mean squared prediction error of every member's mean outputs on `obs[B, D]`, `act[B, A]`,
    /// `rew[B, 1]`, `next_obs[B, D]`; a held-out error when the caller passes transitions the
    /// members have not been trained on (e.g. the latest ones).
    pub fn model_error(
        &self,
        obs: &Tensor,
        act: &Tensor,
        rew: &Tensor,
        next_obs: &Tensor,
    ) -> Result<ModelError, WorldModelError> {
        let (d, a) = (self.obs_dim as i64, self.action_dim as i64);
        let b = obs.size().first().copied().unwrap_or(0);
        check_shape("obs", obs, &[b, d])?;
        check_shape("act", act, &[b, a])?;
        check_shape("rew", rew, &[b, 1])?;
        check_shape("next_obs", next_obs, &[b, d])?;
        let _guard = tch::no_grad_guard();
        let m = self.config.members as i64;
        let inputs = self
            .normalised_inputs(&obs.unsqueeze(0), &act.unsqueeze(0))
            .expand([m, b, d + a], false);
        let (mean, _) = self.forward(&inputs);
        let delta = (next_obs.to_device(self.device)
            - obs.to_device(self.device)
            - &self.normaliser.delta_mean)
            / &self.normaliser.delta_std;
        let delta_err = (mean.narrow(2, 0, d) - delta.unsqueeze(0)).square();
        let reward_err = (mean.narrow(2, d, 1) - rew.to_device(self.device).unsqueeze(0)).square();
        Ok(ModelError {
            delta_mse: delta_err.mean(Kind::Float).double_value(&[]),
            reward_mse: reward_err.mean(Kind::Float).double_value(&[]),
        })
    }

    /// The members as float MLPs for the weights file: each layer's weight row-major `[out][in]`
    /// (torch `Linear.weight`), the last layer cut to the D delta-mean outputs.
    pub fn export(&self) -> Result<ExportedEnsemble, WorldModelError> {
        use bex_core::export::{FloatEnsemble, FloatLayer, FloatMlp};
        let _guard = tch::no_grad_guard();
        let last = self.net.dims().len() - 2;
        let d = self.obs_dim as i64;
        let mut members = Vec::with_capacity(self.config.members);
        for m in 0..self.config.members as i64 {
            let mut layers = Vec::with_capacity(last + 1);
            for (i, (w, b)) in self.net.weights().zip(self.net.biases()).enumerate() {
                let (mut w, mut b) = (w.get(m), b.get(m).squeeze_dim(0));
                if i == last {
                    w = w.narrow(1, 0, d);
                    b = b.narrow(0, 0, d);
                }
                let (in_dim, out_dim) = (w.size()[0] as usize, w.size()[1] as usize);
                layers.push(FloatLayer {
                    in_dim,
                    out_dim,
                    weights: to_vec(&w.transpose(0, 1))?,
                    bias: to_vec(&b)?,
                });
            }
            members.push(FloatMlp { layers });
        }
        Ok(ExportedEnsemble {
            ensemble: FloatEnsemble { members },
            obs_mean: to_vec(&self.normaliser.obs_mean)?,
            obs_std: to_vec(&self.normaliser.obs_std)?,
            delta_mean: to_vec(&self.normaliser.delta_mean)?,
            delta_std: to_vec(&self.normaliser.delta_std)?,
        })
    }

    /// Writes weights, normaliser and optimiser state to `path` atomically
    /// ([`crate::fsio::write_tensors`]: serialised in memory, written with Rust's I/O), so a crash
    /// leaves either the old checkpoint or the new one, and a full disk is an error, not an abort.
    pub fn save(&self, path: &Path) -> Result<(), WorldModelError> {
        let named = self.named_tensors();
        crate::fsio::write_tensors(path, &named).map_err(|source| WorldModelError::Io {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Restores a checkpoint written by `save` from an ensemble built with the same dimensions and
    /// config; every tensor is checked for presence and shape before anything is overwritten.
    pub fn load(&mut self, path: &Path) -> Result<(), WorldModelError> {
        let fail = |reason: String| WorldModelError::Checkpoint {
            path: path.to_path_buf(),
            reason,
        };
        let loaded = crate::fsio::read_tensors(path, self.device)
            // libtorch appends its C++ frames to the message: the first line is the reason.
            .map_err(|e| {
                let message = e.to_string();
                fail(format!(
                    "cannot be read ({})",
                    message.lines().next().unwrap_or_default()
                ))
            })?;
        let mut restored = Vec::new();
        for (name, current) in self.named_tensors() {
            let found = loaded
                .iter()
                .find(|(n, _)| *n == name)
                .ok_or_else(|| fail(format!("has no tensor `{name}`")))?;
            if found.1.size() != current.size() {
                return Err(fail(format!(
                    "tensor `{name}` has shape {:?}, this ensemble expects {:?}: was it saved with another config?",
                    found.1.size(),
                    current.size()
                )));
            }
            restored.push(found.1.to_kind(current.kind()));
        }
        let steps = loaded
            .iter()
            .find(|(n, _)| n == "adam_steps")
            .map(|(_, t)| t.int64_value(&[]))
            .ok_or_else(|| fail("has no tensor `adam_steps`".into()))?;
        let _guard = tch::no_grad_guard();
        for ((_, mut current), saved) in self.named_tensors().into_iter().zip(restored) {
            current.copy_(&saved);
        }
        self.adam.set_steps(steps);
        if let Some(bounds) = &mut self.bounds {
            bounds.adam.set_steps(steps);
        }
        Ok(())
    }

    /// Every tensor of the checkpoint, by name (names avoid '.', which tch's format rewrites).
    /// The tensors share storage with the ensemble, so `load` copies into them in place.
    fn named_tensors(&self) -> Vec<(String, Tensor)> {
        let mut named = Vec::new();
        let (m, v, steps) = self.adam.state();
        named.push(("net".into(), self.net.params.flat().shallow_clone()));
        named.push(("net_adam_m".into(), m));
        named.push(("net_adam_v".into(), v));
        if let Some(bounds) = &self.bounds {
            let (m, v, _) = bounds.adam.state();
            named.push(("logvar_bounds".into(), bounds.params.flat().shallow_clone()));
            named.push(("logvar_bounds_adam_m".into(), m));
            named.push(("logvar_bounds_adam_v".into(), v));
        }
        let n = &self.normaliser;
        named.push(("obs_mean".into(), n.obs_mean.shallow_clone()));
        named.push(("obs_std".into(), n.obs_std.shallow_clone()));
        named.push(("delta_mean".into(), n.delta_mean.shallow_clone()));
        named.push(("delta_std".into(), n.delta_std.shallow_clone()));
        named.push(("adam_steps".into(), Tensor::from(steps)));
        named
    }

    /// `cat((s - obs_mean) / obs_std, a)` along the last axis, for any leading shape.
    fn normalised_inputs(&self, obs: &Tensor, act: &Tensor) -> Tensor {
        let n = &self.normaliser;
        let obs = (obs.to_device(self.device).to_kind(Kind::Float) - &n.obs_mean) / &n.obs_std;
        Tensor::cat(&[obs, act.to_device(self.device).to_kind(Kind::Float)], -1)
    }

    /// All members at once: `inputs[M, B, in]` to means `[M, B, D + 1]` and, for the probabilistic
    /// head, bounded log-variances of the same shape.
    fn forward(&self, inputs: &Tensor) -> (Tensor, Option<Tensor>) {
        let out = self.net.forward(inputs);
        let bounds = self
            .bounds
            .as_ref()
            .map(|b| (b.max().shallow_clone(), b.min().shallow_clone()));
        self.split_head(out, bounds)
    }

    /// Member `member` alone: `inputs[1, B, in]` to `[1, B, D + 1]` means (and log-variances).
    fn forward_member(&self, inputs: &Tensor, member: i64) -> (Tensor, Option<Tensor>) {
        let out = self.net.forward_member(inputs, member as usize);
        let bounds = self
            .bounds
            .as_ref()
            .map(|b| (b.max().narrow(0, member, 1), b.min().narrow(0, member, 1)));
        self.split_head(out, bounds)
    }

    fn split_head(
        &self,
        out: Tensor,
        bounds: Option<(Tensor, Tensor)>,
    ) -> (Tensor, Option<Tensor>) {
        let outputs = (self.obs_dim + 1) as i64;
        match bounds {
            Some((max, min)) => (
                out.narrow(2, 0, outputs),
                Some(bounded_logvar(&out.narrow(2, outputs, outputs), &max, &min)),
            ),
            None => (out, None),
        }
    }
}

/// PETS's soft clamp (Chua et al. 2018, appendix A.1): smooth, so the learnt bounds get gradients;
/// never below `min`, and above `max` by at most ln(1 + e^(min - max)).
fn bounded_logvar(raw: &Tensor, max: &Tensor, min: &Tensor) -> Tensor {
    let upper = max - (max - raw).softplus();
    min + (upper - min).softplus()
}

fn mean_and_std(x: &Tensor) -> (Tensor, Tensor) {
    let mean = x.mean_dim(0, false, Kind::Float);
    let std = x.std_dim(0, false, false);
    let constant = std.lt(MIN_STD);
    let std = std.masked_fill(&constant, 1.0);
    (mean, std)
}

fn check_shape(what: &'static str, t: &Tensor, expected: &[i64]) -> Result<(), WorldModelError> {
    if t.size() == expected && expected.iter().all(|&n| n > 0) {
        Ok(())
    } else {
        Err(WorldModelError::Shape {
            what,
            got: t.size(),
            expected: expected.to_vec(),
        })
    }
}

fn check_finite(what: &'static str, t: &Tensor) -> Result<(), WorldModelError> {
    if bool::try_from(t.isfinite().all())? {
        Ok(())
    } else {
        Err(WorldModelError::NotFinite(what))
    }
}

fn to_vec(t: &Tensor) -> Result<Vec<f32>, WorldModelError> {
    Ok(Vec::<f32>::try_from(
        t.contiguous()
            .view(-1)
            .to_kind(Kind::Float)
            .to_device(Device::Cpu),
    )?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fs;

    const D: i64 = 3;
    const A: i64 = 2;

    fn small_config() -> WorldModelConfig {
        WorldModelConfig {
            hidden: vec![32, 32],
            lr: 3e-3,
            batch_size: 64,
            ..WorldModelConfig::default()
        }
    }

    /// An ensemble of `small_config()` members for the D-dimensional test system.
    fn small_ensemble() -> Ensemble {
        Ensemble::new(
            D as usize,
            A as usize,
            &small_config(),
            &mut nn::rng(0, 0),
            Device::Cpu,
        )
        .unwrap()
    }

    /// s' = s + 0.1 (K s + L a), r = c.s + e.a: a known linear system on leading shape `shape`.
    fn linear_system(obs: &Tensor, act: &Tensor) -> (Tensor, Tensor) {
        let opts = (Kind::Float, Device::Cpu);
        let k =
            Tensor::from_slice(&[0.5f32, -1.0, 0.0, 1.0, 0.2, -0.3, 0.0, 0.7, -0.5]).view([D, D]);
        let l = Tensor::from_slice(&[1.0f32, 0.0, -0.5, 0.5, 0.0, 1.0]).view([A, D]);
        let c = Tensor::from_slice(&[1.0f32, -2.0, 0.5]).view([D, 1]);
        let e = Tensor::from_slice(&[0.3f32, -0.7]).view([A, 1]);
        let next = obs + (obs.matmul(&k.to_kind(opts.0)) + act.matmul(&l)) * 0.1;
        let rew = obs.matmul(&c) + act.matmul(&e);
        (next, rew)
    }

    fn uniform(shape: &[i64], low: f64, high: f64) -> Tensor {
        Tensor::empty(shape, (Kind::Float, Device::Cpu)).uniform_(low, high)
    }

    fn train_on_linear_system(ensemble: &mut Ensemble, steps: usize) -> Option<ModelStats> {
        let m = ensemble.members() as i64;
        let obs = uniform(&[4096, D], -1.0, 1.0);
        let act = uniform(&[4096, A], -1.0, 1.0);
        let (next, _) = linear_system(&obs, &act);
        ensemble.refresh_normaliser(&obs, &next).unwrap();
        let mut stats = None;
        for _ in 0..steps {
            // A fresh draw per member stands in for each member's bootstrap minibatch.
            let obs = uniform(&[m, 64, D], -1.0, 1.0);
            let act = uniform(&[m, 64, A], -1.0, 1.0);
            let (next, rew) = linear_system(&obs, &act);
            stats = Some(ensemble.update(&obs, &act, &rew, &next).unwrap());
        }
        stats
    }

    #[test]
    fn ensemble_learns_a_linear_system_and_disagrees_more_off_distribution() {
        tch::manual_seed(0);
        let mut ensemble = small_ensemble();
        let obs = uniform(&[512, D], -1.0, 1.0);
        let act = uniform(&[512, A], -1.0, 1.0);
        let (next, rew) = linear_system(&obs, &act);
        train_on_linear_system(&mut ensemble, 0);
        let before = ensemble.model_error(&obs, &act, &rew, &next).unwrap();
        train_on_linear_system(&mut ensemble, 600);
        let after = ensemble.model_error(&obs, &act, &rew, &next).unwrap();
        assert!(
            after.delta_mse < 0.02 && after.delta_mse < before.delta_mse / 20.0,
            "{before:?} -> {after:?}"
        );
        assert!(
            after.reward_mse < 0.05 && after.reward_mse < before.reward_mse / 20.0,
            "{before:?} -> {after:?}"
        );

        let disagreement = |obs: &Tensor| {
            let pred = ensemble.predict_delta_normalised(obs, &act).unwrap();
            pred.var_dim(0, false, false)
                .sum_dim_intlist(1, false, Kind::Float)
                .mean(Kind::Float)
                .double_value(&[])
        };
        let on = disagreement(&obs);
        let off = disagreement(&(uniform(&[512, D], -1.0, 1.0) + 6.0));
        assert!(
            off > 10.0 * on,
            "off-distribution uncertainty {off} vs on-distribution {on}"
        );
    }

    #[test]
    fn bounded_logvar_never_leaves_its_learnt_bounds() {
        let raw = Tensor::from_slice(&[-1e4f32, -20.0, -3.0, 0.0, 3.0, 20.0, 1e4]);
        let (max, min) = (Tensor::from(0.5f32), Tensor::from(-10.0f32));
        let bounded = Vec::<f32>::try_from(bounded_logvar(&raw, &max, &min)).unwrap();
        // The clamp is soft: it can pass max by at most ln(1 + e^(min - max)), here 2.8e-5.
        let ceiling = 0.5 + (1.0f32 + (-10.5f32).exp()).ln() + 1e-6;
        assert!(
            bounded.iter().all(|v| (-10.0..=ceiling).contains(v)),
            "{bounded:?}"
        );
        assert!(
            bounded.windows(2).all(|w| w[0] <= w[1]),
            "not monotone: {bounded:?}"
        );
        // Well inside the bounds the clamp is close to the identity.
        assert!((bounded[2] + 3.0).abs() < 0.1, "{bounded:?}");
    }

    #[test]
    fn nll_head_learns_the_reward_noise_variance() {
        tch::manual_seed(1);
        let config = WorldModelConfig {
            members: 2,
            hidden: vec![16],
            lr: 1e-2,
            ..WorldModelConfig::default()
        };
        let mut ensemble = Ensemble::new(1, 1, &config, &mut nn::rng(0, 0), Device::Cpu).unwrap();
        for _ in 0..800 {
            let obs = uniform(&[2, 256, 1], -1.0, 1.0);
            let act = uniform(&[2, 256, 1], -1.0, 1.0);
            // Reward noise of std 0.5 on a zero mean: the NLL optimum is log(0.25).
            let rew = Tensor::randn([2, 256, 1], (Kind::Float, Device::Cpu)) * 0.5;
            ensemble.update(&obs, &act, &rew, &obs).unwrap();
        }
        let inputs = Tensor::zeros([2, 64, 2], (Kind::Float, Device::Cpu));
        let (_, logvar) = tch::no_grad(|| ensemble.forward(&inputs));
        let reward_logvar = logvar
            .unwrap()
            .narrow(2, 1, 1)
            .mean(Kind::Float)
            .double_value(&[]);
        assert!(
            (reward_logvar - 0.25f64.ln()).abs() < 0.25,
            "learnt log-variance {reward_logvar}"
        );
    }

    #[test]
    fn deterministic_head_trains_with_mse() {
        tch::manual_seed(2);
        let config = WorldModelConfig {
            head: Head::Deterministic,
            ..small_config()
        };
        let mut ensemble = Ensemble::new(
            D as usize,
            A as usize,
            &config,
            &mut nn::rng(0, 0),
            Device::Cpu,
        )
        .unwrap();
        let first = train_on_linear_system(&mut ensemble, 1).unwrap();
        let last = train_on_linear_system(&mut ensemble, 300).unwrap();
        assert!(last.loss < first.loss / 10.0, "{first:?} -> {last:?}");
        // MSE loss of M members summed = M x the mean squared error over both outputs.
        let combined = (last.delta_mse * D as f64 + last.reward_mse) / (D + 1) as f64;
        assert!(
            (last.loss - 5.0 * combined).abs() < 1e-4 * last.loss.max(1.0),
            "{last:?}"
        );
    }

    #[test]
    fn normaliser_z_scores_and_gives_constant_dims_unit_std() {
        let mut ensemble =
            Ensemble::new(2, 1, &small_config(), &mut nn::rng(0, 0), Device::Cpu).unwrap();
        let obs = Tensor::from_slice(&[1.0f32, 7.0, 3.0, 7.0, 5.0, 7.0]).view([3, 2]);
        let next = &obs + Tensor::from_slice(&[2.0f32, 0.0]);
        ensemble.refresh_normaliser(&obs, &next).unwrap();
        let exported = ensemble.export().unwrap();
        assert_eq!(exported.obs_mean, vec![3.0, 7.0]);
        let std = (8.0f32 / 3.0).sqrt();
        assert!(
            (exported.obs_std[0] - std).abs() < 1e-6 && exported.obs_std[1] == 1.0,
            "{:?}",
            exported.obs_std
        );
        assert_eq!(exported.delta_mean, vec![2.0, 0.0]);
        assert_eq!(exported.delta_std, vec![1.0, 1.0]);
    }

    #[test]
    fn non_finite_normaliser_input_is_rejected() {
        let mut ensemble =
            Ensemble::new(1, 1, &small_config(), &mut nn::rng(0, 0), Device::Cpu).unwrap();
        let obs = Tensor::from_slice(&[1.0f32, f32::NAN]).view([2, 1]);
        let err = ensemble.refresh_normaliser(&obs, &obs).unwrap_err();
        assert!(matches!(err, WorldModelError::NotFinite("obs")), "{err}");
    }

    #[test]
    fn mismatched_shapes_are_rejected() {
        let mut ensemble = small_ensemble();
        let obs = uniform(&[5, 8, D], -1.0, 1.0);
        let wrong_act = uniform(&[5, 8, A + 1], -1.0, 1.0);
        let rew = uniform(&[5, 8, 1], -1.0, 1.0);
        let err = ensemble.update(&obs, &wrong_act, &rew, &obs).unwrap_err();
        assert!(
            matches!(err, WorldModelError::Shape { what: "act", .. }),
            "{err}"
        );
        let err = ensemble
            .step(&obs.get(0), &wrong_act.get(0), 0, None)
            .unwrap_err();
        assert!(
            matches!(err, WorldModelError::Shape { what: "act", .. }),
            "{err}"
        );
        let err = ensemble
            .step(&obs.get(0), &wrong_act.get(0).narrow(1, 0, A), 5, None)
            .unwrap_err();
        assert!(
            matches!(
                err,
                WorldModelError::NoSuchMember {
                    member: 5,
                    members: 5
                }
            ),
            "{err}"
        );
    }

    #[test]
    fn invalid_config_is_rejected_with_the_field_name() {
        let config = WorldModelConfig {
            members: 1,
            ..WorldModelConfig::default()
        };
        let err = Ensemble::new(3, 1, &config, &mut nn::rng(0, 0), Device::Cpu).unwrap_err();
        assert!(err.to_string().contains("world_model.members"), "{err}");
    }

    #[test]
    fn step_is_the_chosen_members_prediction_in_raw_units() {
        tch::manual_seed(3);
        let mut ensemble = small_ensemble();
        train_on_linear_system(&mut ensemble, 20);
        let obs = uniform(&[4, D], -1.0, 1.0);
        let act = uniform(&[4, A], -1.0, 1.0);
        let normalised = ensemble.predict_delta_normalised(&obs, &act).unwrap();
        let n = &ensemble.normaliser;
        for member in 0..ensemble.members() {
            let (next, reward) = ensemble.step(&obs, &act, member, None).unwrap();
            let expected = &obs + normalised.get(member as i64) * &n.delta_std + &n.delta_mean;
            assert!(
                next.allclose(&expected, 1e-5, 1e-5, false),
                "member {member}"
            );
            assert_eq!(reward.size(), vec![4, 1]);
        }
        let (a, _) = ensemble.step(&obs, &act, 0, None).unwrap();
        let (b, _) = ensemble.step(&obs, &act, 1, None).unwrap();
        assert!(!a.allclose(&b, 1e-6, 1e-6, false), "members must differ");
    }

    #[test]
    fn export_matches_the_batched_forward_pass() {
        tch::manual_seed(4);
        let mut ensemble = small_ensemble();
        train_on_linear_system(&mut ensemble, 20);
        let exported = ensemble.export().unwrap();
        let obs = [0.3f32, -0.2, 0.9];
        let act = [0.5f32, -1.0];
        let input: Vec<f32> = obs
            .iter()
            .zip(exported.obs_mean.iter().zip(&exported.obs_std))
            .map(|(s, (m, sd))| (s - m) / sd)
            .chain(act)
            .collect();
        let float = exported.ensemble.forward(&input);
        let torch = ensemble
            .predict_delta_normalised(
                &Tensor::from_slice(&obs).view([1, D]),
                &Tensor::from_slice(&act).view([1, A]),
            )
            .unwrap();
        assert_eq!(float.len(), 5);
        for (m, member) in float.iter().enumerate() {
            let expected = Vec::<f32>::try_from(torch.get(m as i64).view(-1)).unwrap();
            assert_eq!(member.len(), D as usize);
            for (x, y) in member.iter().zip(&expected) {
                assert!(
                    (x - y).abs() < 1e-5,
                    "member {m}: {member:?} vs {expected:?}"
                );
            }
        }
    }

    #[test]
    fn checkpoint_round_trip_restores_weights_normaliser_and_optimiser() {
        tch::manual_seed(5);
        let config = small_config();
        let mut original = Ensemble::new(
            D as usize,
            A as usize,
            &config,
            &mut nn::rng(0, 0),
            Device::Cpu,
        )
        .unwrap();
        train_on_linear_system(&mut original, 10);
        let dir = std::env::temp_dir().join(format!("bex-wm-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let path = dir.join("world_model.ot");
        original.save(&path).unwrap();

        let mut restored = Ensemble::new(
            D as usize,
            A as usize,
            &config,
            &mut nn::rng(1, 0),
            Device::Cpu,
        )
        .unwrap();
        restored.load(&path).unwrap();
        let obs = uniform(&[5, 16, D], -1.0, 1.0);
        let act = uniform(&[5, 16, A], -1.0, 1.0);
        let (next, rew) = linear_system(&obs, &act);
        // Identical Adam moments and step counts make the next update identical too.
        let a = original.update(&obs, &act, &rew, &next).unwrap();
        let b = restored.update(&obs, &act, &rew, &next).unwrap();
        assert_eq!(a, b);
        assert_eq!(
            original.export().unwrap().ensemble,
            restored.export().unwrap().ensemble
        );

        let other = WorldModelConfig {
            hidden: vec![16, 16],
            ..config
        };
        let mut mismatched = Ensemble::new(
            D as usize,
            A as usize,
            &other,
            &mut nn::rng(0, 0),
            Device::Cpu,
        )
        .unwrap();
        let err = mismatched.load(&path).unwrap_err();
        assert!(err.to_string().contains("another config"), "{err}");
        fs::write(&path, b"not a checkpoint").unwrap();
        assert!(matches!(
            restored.load(&path),
            Err(WorldModelError::Checkpoint { .. })
        ));
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn initial_weights_and_sampled_transitions_come_from_the_run_streams() {
        let config = small_config();
        let make = |seed| {
            Ensemble::new(
                D as usize,
                A as usize,
                &config,
                &mut nn::rng(seed, 0),
                Device::Cpu,
            )
            .unwrap()
        };
        // Torch's global generator plays no part: reseeding it changes nothing.
        tch::manual_seed(1);
        let a = make(3);
        tch::manual_seed(2);
        let b = make(3);
        assert_eq!(a.export().unwrap().ensemble, b.export().unwrap().ensemble);
        assert_ne!(
            a.export().unwrap().ensemble,
            make(4).export().unwrap().ensemble
        );
        let obs = Tensor::zeros([4, D], (Kind::Float, Device::Cpu));
        let act = Tensor::zeros([4, A], (Kind::Float, Device::Cpu));
        let sample = |seed| {
            let (next, _) = a.step(&obs, &act, 0, Some(&mut nn::rng(seed, 9))).unwrap();
            nn::to_vec(&next)
        };
        assert_eq!(sample(1), sample(1));
        assert_ne!(sample(1), sample(2));
        let (mean, _) = a.step(&obs, &act, 0, None).unwrap();
        assert_ne!(nn::to_vec(&mean), sample(1));
    }
}
