//! Soft Actor-Critic (Haarnoja et al. 2018), as Stable-Baselines3 implements it.
//!
//! Networks first (squashed Gaussian actor, twin critics with Polyak targets, the temperature), then
//! one gradient step in SB3's order: temperature, critic target under no_grad, critics, actor (critic
//! parameters frozen), target critics. Noise comes from the caller's [`Rng`], never from torch.
//!
//! This module owns the networks and their update; it never touches an environment or the disk.
use tch::{Device, Kind, Tensor};

use crate::config::Config;
use crate::mve::ImaginedPair;
use crate::nn::{self, Adam, Mlp, Rng, ScalarAdam, StackedMlp};
use crate::replay::Batch;
use bex_core::export::{FloatActor, FloatLayer, FloatMlp};

/// SB3's `SquashedDiagGaussianDistribution` epsilon inside log(1 - tanh^2 + eps).
const SQUASH_EPS: f64 = 1e-6;

/// The policy: an MLP to (mu, log sigma) of a Gaussian, squashed by tanh into [-1, 1].
///
/// One MLP `[D, hidden..., 2A]` with ReLU after every hidden layer: its last layer is the mean head
/// (rows 0..A) and the log-std head (rows A..2A) fused into one matmul.
pub struct Actor {
    pub net: Mlp,
    action_dim: usize,
    log_std_min: f64,
    log_std_max: f64,
    device: Device,
}

/// One draw from the squashed Gaussian for each row of a batch.
pub struct Sample {
    /// tanh(mu + sigma * eps), in [-1, 1]: `[B, A]`.
    pub action: Tensor,
    /// log pi(action | obs), with the tanh change-of-variables correction: `[B, 1]`.
    pub log_prob: Tensor,
    /// The deterministic action tanh(mu): `[B, A]`.
    pub mean_action: Tensor,
}

/// N candidate actions for one state (bounded exploration's step 1).
pub struct Candidates {
    /// `[N, A]`, in [-1, 1].
    pub actions: Tensor,
    /// tanh(mu), `[A]`: the action the candidates are compared with.
    pub mean: Tensor,
    /// log pi of each candidate, `[N]`.
    pub log_pi: Tensor,
}

impl Candidates {
    /// a_n = tanh(mu + sigma eps_n) for the rows of `eps[N, A]`, around one state's Gaussian
    /// `mu`, `log_std` (`[1, A]`).
    pub fn around(mu: &Tensor, log_std: &Tensor, eps: &Tensor) -> Self {
        let n = eps.size()[0];
        let (mu_n, log_std_n) = (mu.expand([n, -1], false), log_std.expand([n, -1], false));
        let (actions, log_pi) = squash(&mu_n, &log_std_n, eps);
        Candidates {
            actions,
            mean: mu.tanh().view(-1),
            log_pi: log_pi.view(-1),
        }
    }
}

impl Actor {
    pub fn new(
        obs_dim: usize,
        action_dim: usize,
        config: &Config,
        rng: &mut Rng,
        device: Device,
    ) -> Self {
        let dims: Vec<usize> = std::iter::once(obs_dim)
            .chain(config.hidden.0.iter().copied())
            .chain([2 * action_dim])
            .collect();
        Self {
            net: Mlp::new(&dims, false, rng, device),
            action_dim,
            log_std_min: config.log_std_min,
            log_std_max: config.log_std_max,
            device,
        }
    }

    pub fn obs_dim(&self) -> usize {
        self.net.dims()[0]
    }

    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// (mu, log sigma clamped to [log_std_min, log_std_max]) for a batch of observations.
    pub fn gaussian(&self, obs: &Tensor) -> (Tensor, Tensor) {
        let out = self.net.forward(obs);
        let a = self.action_dim as i64;
        let mu = out.narrow(-1, 0, a);
        let log_std = out
            .narrow(-1, a, a)
            .clamp(self.log_std_min, self.log_std_max);
        (mu, log_std)
    }

    /// Reparameterised draws with standard normal noise `eps` (same shape as the actions).
    pub fn sample(&self, obs: &Tensor, eps: &Tensor) -> Sample {
        let (mu, log_std) = self.gaussian(obs);
        let (action, log_prob) = squash(&mu, &log_std, eps);
        Sample {
            action,
            log_prob,
            mean_action: mu.tanh(),
        }
    }

    /// One training action for one observation, noise from `rng`.
    pub fn act(&self, obs: &[f32], rng: &mut Rng) -> Vec<f32> {
        let eps = nn::normal(rng, 1, self.action_dim, self.device);
        let action = tch::no_grad(|| self.sample(&self.row(obs), &eps).action);
        nn::to_vec(&action)
    }

    /// The deterministic action tanh(mu) for one observation (evaluation).
    pub fn act_deterministic(&self, obs: &[f32]) -> Vec<f32> {
        let mean = tch::no_grad(|| self.gaussian(&self.row(obs)).0.tanh());
        nn::to_vec(&mean)
    }

    /// `n` candidates a_n = tanh(mu + sigma eps_n) for one observation, with tanh(mu) and log pi.
    pub fn candidates(&self, obs: &[f32], n: usize, rng: &mut Rng) -> Candidates {
        let eps = nn::normal(rng, n, self.action_dim, self.device);
        tch::no_grad(|| {
            let (mu, log_std) = self.gaussian(&self.row(obs));
            Candidates::around(&mu, &log_std, &eps)
        })
    }

    fn row(&self, obs: &[f32]) -> Tensor {
        Tensor::from_slice(obs).view([1, -1]).to_device(self.device)
    }

    /// The float network for quantisation and the robot: trunk layers, then the split heads.
    pub fn export(&self) -> FloatActor {
        let dims = self.net.dims();
        let layers = dims.len() - 1;
        let float_layer = |i: usize| {
            let (weights, bias) = self.net.layer(i);
            FloatLayer {
                in_dim: dims[i],
                out_dim: dims[i + 1],
                weights,
                bias,
            }
        };
        let trunk = FloatMlp {
            layers: (0..layers - 1).map(float_layer).collect(),
        };
        let FloatLayer {
            in_dim,
            weights,
            bias,
            ..
        } = float_layer(layers - 1);
        let a = self.action_dim;
        let head = |rows: std::ops::Range<usize>| FloatLayer {
            in_dim,
            out_dim: a,
            weights: weights[rows.start * in_dim..rows.end * in_dim].to_vec(),
            bias: bias[rows].to_vec(),
        };
        FloatActor {
            trunk,
            mean: head(0..a),
            log_std: head(a..2 * a),
        }
    }
}

/// tanh(mu + sigma eps) and its log-density: the Gaussian's minus sum_i log(1 - tanh^2 + eps).
pub fn squash(mu: &Tensor, log_std: &Tensor, eps: &Tensor) -> (Tensor, Tensor) {
    let pre_tanh = mu + log_std.exp() * eps;
    let action = pre_tanh.tanh();
    let gaussian = (eps.square() * -0.5 - log_std - 0.5 * (2.0 * std::f64::consts::PI).ln())
        .sum_dim_intlist(-1, true, Kind::Float);
    let correction = (action.square().neg() + (1.0 + SQUASH_EPS))
        .log()
        .sum_dim_intlist(-1, true, Kind::Float);
    (action, gaussian - correction)
}

/// What an exploration rule may ask of the agent it explores for (`train::Seat::explore`): the
/// policy's Gaussian at one observation and the online critics' min Q. [`Sac`] implements it; a
/// test can stand in its own.
pub trait Policy {
    /// (mu, log sigma clamped to its bounds) at one observation, `[1, A]` each.
    fn gaussian(&self, obs: &[f32]) -> (Tensor, Tensor);
    /// min(Q1, Q2) of the online critics: `[N, D + A]` -> `[N, 1]`.
    fn min_q(&self, obs_actions: &Tensor) -> Tensor;
    fn device(&self) -> Device;
    fn action_dim(&self) -> usize;
    /// The actor as float networks (what a controller in the loop is pushed, quantised).
    fn float_actor(&self) -> bex_core::export::FloatActor;
}

impl Policy for Sac {
    fn gaussian(&self, obs: &[f32]) -> (Tensor, Tensor) {
        self.actor.gaussian(&self.actor.row(obs))
    }

    fn min_q(&self, obs_actions: &Tensor) -> Tensor {
        self.critics.min_q(obs_actions)
    }

    fn device(&self) -> Device {
        self.device
    }

    fn action_dim(&self) -> usize {
        self.actor.action_dim
    }

    fn float_actor(&self) -> bex_core::export::FloatActor {
        self.actor.export()
    }
}

/// Twin Q networks evaluated as one batched MLP, with their Polyak-averaged targets.
pub struct Critics {
    pub online: StackedMlp,
    pub target: StackedMlp,
}

impl Critics {
    pub fn new(
        obs_dim: usize,
        action_dim: usize,
        config: &Config,
        rng: &mut Rng,
        device: Device,
    ) -> Self {
        let dims: Vec<usize> = std::iter::once(obs_dim + action_dim)
            .chain(config.hidden.0.iter().copied())
            .chain([1])
            .collect();
        let online = StackedMlp::new(2, &dims, rng, device);
        let target = online.duplicate();
        Self { online, target }
    }

    /// Q1, Q2 of the online critics: `[B, D + A]` -> `[2, B, 1]`.
    pub fn q(&self, obs_actions: &Tensor) -> Tensor {
        self.online.forward(&twice(obs_actions))
    }

    /// min(Q1, Q2) of the target critics: `[B, D + A]` -> `[B, 1]`.
    pub fn target_min_q(&self, obs_actions: &Tensor) -> Tensor {
        self.target.forward(&twice(obs_actions)).min_dim(0, false).0
    }

    /// min(Q1, Q2) of the online critics: `[B, D + A]` -> `[B, 1]`.
    pub fn min_q(&self, obs_actions: &Tensor) -> Tensor {
        self.q(obs_actions).min_dim(0, false).0
    }
}

fn twice(x: &Tensor) -> Tensor {
    let size = x.size();
    x.unsqueeze(0).expand([2, size[0], size[1]], false)
}

/// The entropy temperature alpha, learned so the policy's entropy tracks a target (SAC v2).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Temperature {
    pub log_alpha: f64,
    pub target_entropy: f64,
    pub adam: ScalarAdam,
}

impl Temperature {
    pub fn new(initial_alpha: f64, target_entropy: f64, lr: f64) -> Self {
        Self {
            log_alpha: initial_alpha.ln(),
            target_entropy,
            adam: ScalarAdam::new(lr),
        }
    }

    pub fn alpha(&self) -> f64 {
        self.log_alpha.exp()
    }

    /// Loss -log(alpha) (E[log pi] + target) (SB3 differentiates w.r.t. log alpha); one Adam step.
    /// Returns the loss before the step.
    pub fn update(&mut self, mean_log_prob: f64) -> f64 {
        let slack = mean_log_prob + self.target_entropy;
        let loss = -self.log_alpha * slack;
        self.log_alpha = self.adam.step(self.log_alpha, -slack);
        loss
    }
}

/// The soft Bellman target r + gamma (1 - terminated) (min Q'(s', a') - alpha log pi(a' | s')).
pub fn soft_target(
    rewards: &Tensor,
    terminated: &Tensor,
    next_min_q: &Tensor,
    next_log_prob: &Tensor,
    alpha: f64,
    gamma: f64,
) -> Tensor {
    let soft_value = next_min_q - next_log_prob * alpha;
    rewards + (1.0 - terminated) * soft_value * gamma
}

/// What the critics regress on in one update: the target of the batch's real pairs and, with MVE's
/// TD-k, imagined pairs with their own targets.
#[derive(Debug)]
pub struct CriticTarget {
    /// Target for Q(s, a) of the real pairs, `[B, 1]`.
    pub real: Tensor,
    /// Imagined pairs (empty without TD-k).
    pub imagined: Vec<ImaginedPair>,
}

impl From<Tensor> for CriticTarget {
    fn from(real: Tensor) -> Self {
        Self {
            real,
            imagined: Vec::new(),
        }
    }
}

/// The critic loss: the mean squared error of both critics against the target on the real pairs
/// (SB3's `0.5 * sum_i mse(Q_i, y)`), and with imagined pairs the mean of that term and each
/// imagined pair's masked mean squared error (Feinberg et al.'s TD-k, averaged over the H + 1
/// pairs of a rollout). `q` maps `[R, D + A]` to `[2, R, 1]`; one call evaluates every pair.
pub fn critic_loss(
    obs_actions: &Tensor,
    target: &CriticTarget,
    q: impl FnOnce(&Tensor) -> Tensor,
) -> Tensor {
    if target.imagined.is_empty() {
        return (q(obs_actions) - target.real.unsqueeze(0))
            .square()
            .mean(Kind::Float);
    }
    let rows = obs_actions.size()[0];
    let mut inputs = vec![obs_actions.shallow_clone()];
    inputs.extend(
        target
            .imagined
            .iter()
            .map(|p| Tensor::cat(&[&p.obs, &p.act], -1)),
    );
    let q_all = q(&Tensor::cat(&inputs, 0));
    let real = (q_all.narrow(1, 0, rows) - target.real.unsqueeze(0))
        .square()
        .mean(Kind::Float);
    let mut total = real;
    for (k, pair) in target.imagined.iter().enumerate() {
        let q_k = q_all.narrow(1, rows * (k as i64 + 1), rows);
        let err = (q_k - pair.target.unsqueeze(0)).square() * pair.mask.unsqueeze(0);
        // Mean over both critics and the reachable rows; no reachable row contributes nothing.
        let reachable = pair.mask.sum(Kind::Float).clamp_min(1.0) * 2.0;
        total += err.sum(Kind::Float) / reachable;
    }
    total / (target.imagined.len() + 1) as f64
}

/// Scalars of one update, for the metrics.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Losses {
    pub critic: f64,
    pub actor: f64,
    pub alpha: f64,
    pub alpha_loss: f64,
}

/// The agent: actor, critics, temperature and their optimisers.
pub struct Sac {
    pub actor: Actor,
    pub critics: Critics,
    pub temperature: Temperature,
    actor_adam: Adam,
    critic_adam: Adam,
    gamma: f64,
    tau: f64,
    device: Device,
}

impl Sac {
    /// Networks initialised from `rng` like torch's `nn.Linear`.
    pub fn new(
        obs_dim: usize,
        action_dim: usize,
        config: &Config,
        rng: &mut Rng,
        device: Device,
    ) -> Self {
        let actor = Actor::new(obs_dim, action_dim, config, rng, device);
        let critics = Critics::new(obs_dim, action_dim, config, rng, device);
        let actor_adam = Adam::new(&actor.net.params, config.learning_rate);
        let critic_adam = Adam::new(&critics.online.params, config.learning_rate);
        let temperature = Temperature::new(
            config.initial_alpha,
            config.target_entropy.resolve(action_dim),
            config.learning_rate,
        );
        Self {
            actor,
            critics,
            temperature,
            actor_adam,
            critic_adam,
            gamma: config.gamma,
            tau: config.tau,
            device,
        }
    }

    pub fn device(&self) -> Device {
        self.device
    }

    pub fn gamma(&self) -> f64 {
        self.gamma
    }

    /// One gradient step with the one-step soft Bellman target.
    pub fn update(&mut self, batch: &Batch, rng: &mut Rng) -> Losses {
        let one_step = |sac: &Sac, alpha, rng: &mut Rng| {
            Ok::<_, std::convert::Infallible>(sac.one_step_target(batch, alpha, rng).into())
        };
        match self.update_with_target(batch, rng, one_step) {
            Ok(losses) => losses,
            Err(never) => match never {},
        }
    }

    /// The one-step critic target for `batch` (a' drawn from the current policy at s').
    pub fn one_step_target(&self, batch: &Batch, alpha: f64, rng: &mut Rng) -> Tensor {
        let rows = batch.next_obs.size()[0] as usize;
        let eps = nn::normal(rng, rows, self.actor.action_dim, self.device);
        let next = self.actor.sample(&batch.next_obs, &eps);
        let next_min_q = self
            .critics
            .target_min_q(&Tensor::cat(&[&batch.next_obs, &next.action], -1));
        soft_target(
            &batch.rewards,
            &batch.terminated,
            &next_min_q,
            &next.log_prob,
            alpha,
            self.gamma,
        )
    }

    /// One gradient step whose critic target comes from `target(agent, alpha, rng)`, evaluated
    /// under no_grad (MVE plugs its value expansion, and TD-k its imagined pairs, in here).
    pub fn update_with_target<E>(
        &mut self,
        batch: &Batch,
        rng: &mut Rng,
        target: impl FnOnce(&Sac, f64, &mut Rng) -> Result<CriticTarget, E>,
    ) -> Result<Losses, E> {
        let rows = batch.obs.size()[0] as usize;
        // 1. Fresh actions at s, kept on the graph for the actor loss below.
        let eps = nn::normal(rng, rows, self.actor.action_dim, self.device);
        let pi = self.actor.sample(&batch.obs, &eps);

        // 2. Temperature, on the alpha the rest of this step uses (SB3 takes it before the step).
        let alpha = self.temperature.alpha();
        let alpha_loss = self
            .temperature
            .update(pi.log_prob.detach().mean(Kind::Float).double_value(&[]));

        // 3. Critics regress on the target.
        let target = tch::no_grad(|| target(self, alpha, rng))?;
        let critic_loss = critic_loss(&batch.obs_actions, &target, |x| self.critics.q(x));
        self.critics.online.params.gradient(&critic_loss);
        self.critic_adam.step(&mut self.critics.online.params);

        // 4. Actor: maximise min Q - alpha log pi through frozen critics.
        self.critics.online.params.set_trainable(false);
        let min_q_pi = self
            .critics
            .min_q(&Tensor::cat(&[&batch.obs, &pi.action], -1));
        let actor_loss = (&pi.log_prob * alpha - min_q_pi).mean(Kind::Float);
        self.actor.net.params.gradient(&actor_loss);
        self.actor_adam.step(&mut self.actor.net.params);
        self.critics.online.params.set_trainable(true);

        // 5. Target critics follow slowly.
        self.critics
            .target
            .params
            .polyak_towards(&self.critics.online.params, self.tau);

        Ok(Losses {
            critic: critic_loss.double_value(&[]),
            actor: actor_loss.double_value(&[]),
            alpha,
            alpha_loss,
        })
    }

    /// Every tensor of the agent's state, named, for checkpoints.
    pub fn tensors(&self) -> Vec<(String, Tensor)> {
        let (am, av, _) = self.actor_adam.state();
        let (cm, cv, _) = self.critic_adam.state();
        vec![
            ("actor".into(), self.actor.net.params.flat().shallow_clone()),
            (
                "critic".into(),
                self.critics.online.params.flat().shallow_clone(),
            ),
            (
                "critic_target".into(),
                self.critics.target.params.flat().shallow_clone(),
            ),
            ("actor_adam_m".into(), am),
            ("actor_adam_v".into(), av),
            ("critic_adam_m".into(), cm),
            ("critic_adam_v".into(), cv),
        ]
    }

    /// The optimisers' step counts, for checkpoints (with [`Self::tensors`]).
    pub fn adam_steps(&self) -> (i64, i64) {
        (self.actor_adam.state().2, self.critic_adam.state().2)
    }

    /// Restores what [`Self::tensors`] and [`Self::adam_steps`] saved.
    pub fn load(
        &mut self,
        get: &dyn Fn(&str) -> Option<Tensor>,
        adam_steps: (i64, i64),
    ) -> Result<(), String> {
        let need = |name: &str| get(name).ok_or_else(|| format!("missing tensor `{name}`"));
        let tag = |name: &'static str| move |e: String| format!("`{name}`: {e}");
        self.actor
            .net
            .params
            .load(&need("actor")?)
            .map_err(tag("actor"))?;
        self.critics
            .online
            .params
            .load(&need("critic")?)
            .map_err(tag("critic"))?;
        self.critics
            .target
            .params
            .load(&need("critic_target")?)
            .map_err(tag("critic_target"))?;
        self.actor_adam
            .load_state(&need("actor_adam_m")?, &need("actor_adam_v")?, adam_steps.0)
            .map_err(tag("actor_adam"))?;
        self.critic_adam
            .load_state(
                &need("critic_adam_m")?,
                &need("critic_adam_v")?,
                adam_steps.1,
            )
            .map_err(tag("critic_adam"))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::{rng, to_vec};

    fn scalar(t: &Tensor) -> f64 {
        t.double_value(&[0, 0])
    }

    #[test]
    fn robot_log_density_matches_squash_on_the_same_draws() {
        // The authors' rule on the robot weighs candidates by bex-core's log-density: it must
        // be the trainer's, draw for draw. Only where tanh is not saturated (|u| <= 4): past it
        // `ln(1 - a^2 + 1e-6)` amplifies one ulp of `a` into tenths of a nat, and the two also
        // add the 1e-6 in different orders (SB3's `1 - a^2 + eps` on the robot, `(1 + eps) - a^2`
        // in f32 here), which differs by hundredths of a nat on saturated draws.
        let mut draws = bex_core::Rng::new(3);
        let mut checked = 0;
        while checked < 200 {
            let a = 1 + draws.below(6) as usize;
            let mu: Vec<f32> = (0..a).map(|_| draws.normal()).collect();
            let log_std: Vec<f32> = (0..a).map(|_| -2.0 + 2.0 * draws.uniform()).collect();
            let eps: Vec<f32> = (0..a).map(|_| draws.normal()).collect();
            let sigma: Vec<f32> = log_std.iter().map(|l| l.exp()).collect();
            let pre: Vec<f32> = (0..a).map(|k| mu[k] + sigma[k] * eps[k]).collect();
            if pre.iter().any(|u| u.abs() > 4.0) {
                continue;
            }
            checked += 1;
            let mut action = vec![0.0; a];
            bex_core::squashed_sample(&mu, &sigma, &eps, &mut action);
            let robot = bex_core::squashed_log_density(&sigma, &eps, &action);
            let t = |v: &[f32]| Tensor::from_slice(v).view([1, a as i64]);
            let (trainer_action, trainer) = squash(&t(&mu), &t(&log_std), &t(&eps));
            for (r, t) in action.iter().zip(to_vec(&trainer_action)) {
                assert!((r - t).abs() < 1e-6, "action {r} vs {t}");
            }
            let trainer = scalar(&trainer) as f32;
            assert!(
                (robot - trainer).abs() <= 1e-3 * a as f32,
                "log pi {robot} vs {trainer} (a = {a})"
            );
        }
    }

    #[test]
    fn squashed_log_prob_matches_hand_computation() {
        // mu = 0.3, log sigma = -0.5, eps = 0.8: u = 0.3 + e^-0.5 * 0.8, a = tanh(u).
        let (mu, log_std, eps) = (0.3f64, -0.5f64, 0.8f64);
        let u = mu + log_std.exp() * eps;
        let a = u.tanh();
        let expected = -0.5 * eps * eps
            - log_std
            - 0.5 * (2.0 * std::f64::consts::PI).ln()
            - (1.0 - a * a + 1e-6).ln();
        let t = |v: f64| Tensor::from_slice(&[v as f32]).view([1, 1]);
        let (action, log_prob) = squash(&t(mu), &t(log_std), &t(eps));
        assert!((scalar(&action) - a).abs() < 1e-6);
        assert!(
            (scalar(&log_prob) - expected).abs() < 1e-5,
            "{} vs {expected}",
            scalar(&log_prob)
        );
    }

    #[test]
    fn log_prob_sums_over_action_dimensions() {
        let mu = Tensor::from_slice(&[0.1f32, -0.2]).view([1, 2]);
        let log_std = Tensor::from_slice(&[0.0f32, -1.0]).view([1, 2]);
        let eps = Tensor::from_slice(&[0.5f32, -0.3]).view([1, 2]);
        let (_, joint) = squash(&mu, &log_std, &eps);
        let (_, first) = squash(
            &mu.narrow(1, 0, 1),
            &log_std.narrow(1, 0, 1),
            &eps.narrow(1, 0, 1),
        );
        let (_, second) = squash(
            &mu.narrow(1, 1, 1),
            &log_std.narrow(1, 1, 1),
            &eps.narrow(1, 1, 1),
        );
        assert!((scalar(&joint) - scalar(&first) - scalar(&second)).abs() < 1e-6);
    }

    #[test]
    fn termination_cuts_the_bootstrap_and_truncation_keeps_it() {
        let t = |v: &[f32]| Tensor::from_slice(v).view([-1, 1]);
        let (rewards, next_q, log_prob) = (t(&[1.0, 1.0]), t(&[10.0, 10.0]), t(&[-2.0, -2.0]));
        // Row 0 terminated; row 1 was only truncated by the time limit, so it is stored as 0.
        let target = soft_target(&rewards, &t(&[1.0, 0.0]), &next_q, &log_prob, 0.5, 0.9);
        let got = to_vec(&target);
        assert!((got[0] - 1.0).abs() < 1e-6);
        assert!(
            (got[1] - (1.0 + 0.9 * (10.0 + 0.5 * 2.0))).abs() < 1e-5,
            "{got:?}"
        );
    }

    #[test]
    fn temperature_loss_and_step_follow_the_entropy_gap() {
        let mut temperature = Temperature::new(1.0, -1.0, 3e-4);
        // E[log pi] = 2: entropy -2 is below the target -1, so alpha must grow. Loss = -ln(1) * 1 = 0,
        // and Adam's first step moves log alpha by exactly lr.
        let loss = temperature.update(2.0);
        assert_eq!(loss, 0.0);
        assert!(
            (temperature.log_alpha - 3e-4).abs() < 1e-9,
            "{}",
            temperature.log_alpha
        );
        let loss = temperature.update(2.0);
        assert!((loss - -3e-4).abs() < 1e-9, "{loss}");
        // Entropy 3 above the target: alpha shrinks.
        let mut high_entropy = Temperature::new(0.5, -1.0, 3e-4);
        high_entropy.update(-3.0);
        assert!(high_entropy.alpha() < 0.5);
    }

    fn tiny() -> Config {
        Config {
            hidden: crate::config::Layers(vec![16, 16]),
            ..Config::default()
        }
    }

    #[test]
    fn candidates_share_the_mean_and_lie_in_the_action_box() {
        let actor = Actor::new(3, 2, &tiny(), &mut rng(1, 0), Device::Cpu);
        let obs = [0.2f32, -0.1, 0.4];
        let c = actor.candidates(&obs, 50, &mut rng(2, 0));
        assert_eq!(
            (c.actions.size(), c.mean.size(), c.log_pi.size()),
            (vec![50, 2], vec![2], vec![50])
        );
        assert!(to_vec(&c.actions).iter().all(|a| a.abs() <= 1.0));
        let mean = actor.act_deterministic(&obs);
        assert!(
            to_vec(&c.mean)
                .iter()
                .zip(&mean)
                .all(|(a, b)| (a - b).abs() < 1e-6)
        );
        let spread = to_vec(&c.actions.std_dim(0, true, false));
        assert!(spread.iter().all(|s| *s > 0.0));
    }

    #[test]
    fn export_reproduces_the_actor() {
        let actor = Actor::new(3, 2, &tiny(), &mut rng(3, 0), Device::Cpu);
        let float = actor.export();
        assert_eq!(float.trunk.layers.len(), 2);
        assert_eq!(
            (float.mean.in_dim, float.mean.out_dim, float.log_std.out_dim),
            (16, 2, 2)
        );
        let obs = [0.5f32, -1.0, 0.25];
        let mut h = obs.to_vec();
        let dense = |l: &FloatLayer, x: &[f32]| -> Vec<f32> {
            (0..l.out_dim)
                .map(|o| {
                    l.bias[o]
                        + (0..l.in_dim)
                            .map(|i| l.weights[o * l.in_dim + i] * x[i])
                            .sum::<f32>()
                })
                .collect()
        };
        for layer in &float.trunk.layers {
            h = dense(layer, &h).into_iter().map(|v| v.max(0.0)).collect();
        }
        let mean: Vec<f32> = dense(&float.mean, &h).iter().map(|m| m.tanh()).collect();
        let expected = actor.act_deterministic(&obs);
        assert!(
            mean.iter()
                .zip(&expected)
                .all(|(a, b)| (a - b).abs() < 1e-5),
            "{mean:?} vs {expected:?}"
        );
    }

    #[test]
    fn one_update_reduces_the_critic_loss_on_a_fixed_batch() {
        use crate::replay::{ReplayBuffer, Sampler};
        let config = Config {
            batch_size: 32,
            learning_rate: 1e-3,
            ..tiny()
        };
        let mut agent = Sac::new(2, 1, &config, &mut rng(4, 0), Device::Cpu);
        let mut buffer = ReplayBuffer::new(64, 2, 1, Device::Cpu);
        let mut data = rng(5, 0);
        for _ in 0..64 {
            let mut v = [0f32; 5];
            nn::fill_normal(&mut data, &mut v);
            buffer.push(&v[0..2], &[v[2].tanh()], v[3], false, &v[3..5]);
        }
        let mut sampler = Sampler::new(&buffer, 32);
        let batch = sampler.sample(&buffer, &mut rng(6, 0));
        let first = agent.update(&batch, &mut rng(7, 0));
        let mut last = first;
        for _ in 0..50 {
            last = agent.update(&batch, &mut rng(7, 0));
        }
        assert!(
            last.critic < first.critic,
            "{} !< {}",
            last.critic,
            first.critic
        );
        assert_eq!(first.alpha, 1.0);
        assert!(last.alpha != 1.0);
    }

    #[test]
    fn td_k_critic_loss_averages_the_real_and_the_masked_imagined_pairs() {
        // Q1 = Q2 = the first input column, so the errors are known by hand.
        let q = |x: &Tensor| x.narrow(1, 0, 1).unsqueeze(0).expand([2, -1, -1], false);
        let col = |v: &[f32]| Tensor::from_slice(v).view([v.len() as i64, 1]);
        let real_inputs = Tensor::from_slice(&[1.0f32, 0.0, 2.0, 0.0]).view([2, 2]);
        // Real pairs: errors 1 - 0 and 2 - 0: mse 2.5.
        let plain = CriticTarget::from(col(&[0.0, 0.0]));
        let loss = critic_loss(&real_inputs, &plain, q).double_value(&[]);
        assert!((loss - 2.5).abs() < 1e-6, "{loss}");
        // One imagined pair: errors 3 and 10, the second row unreachable: 9 on one row.
        let imagined = ImaginedPair {
            obs: col(&[3.0, 10.0]),
            act: col(&[0.0, 0.0]),
            target: col(&[0.0, 0.0]),
            mask: col(&[1.0, 0.0]),
        };
        let td_k = CriticTarget {
            real: col(&[0.0, 0.0]),
            imagined: vec![imagined],
        };
        let loss = critic_loss(&real_inputs, &td_k, q).double_value(&[]);
        assert!((loss - (2.5 + 9.0) / 2.0).abs() < 1e-6, "{loss}");
    }
}
