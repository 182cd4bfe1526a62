//! One call per control tick: observation in, action in env units out.
//!
//! Owns the tick: input checks, the int8 actor, candidate sampling, the ensemble's uncertainty
//! and the call into [`crate::select`]. All scratch lives in fixed-size arrays inside the
//! [`Controller`] value, sized by its const generics; a model that does not fit is rejected by
//! [`Controller::new`], so `act` never runs out of space. It never allocates, blocks or panics.

use crate::math;
use crate::mlp::quantise_wide;
use crate::quant::lane;
use crate::rng::Rng;
use crate::select::{self, SelectError, SelectionRule};
use crate::weights::{FormatError, MAX_HIDDEN_LAYERS, Model};
use core::fmt;

/// How the controller chooses the action.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Mode {
    /// The deterministic policy `tanh(mu)` (evaluation).
    Mean,
    /// Bounded exploration: `N` candidates, ensemble uncertainty, the file's selection rule.
    Bounded,
}

/// Why a controller could not be built or a tick could not run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Error {
    /// The weights file is invalid.
    Format(FormatError),
    /// A model dimension exceeds the controller's compiled capacity.
    Capacity {
        /// Which capacity (the const generic's name).
        what: &'static str,
        /// What the model needs.
        needed: usize,
        /// What the controller type holds.
        capacity: usize,
    },
    /// The observation has the wrong number of values.
    ObservationLength {
        /// The model's observation dimension.
        expected: usize,
        /// The observation's length.
        got: usize,
    },
    /// The observation holds a NaN or infinity.
    NonFiniteObservation,
    /// Bounded mode was asked of a model exported without an ensemble.
    NoEnsemble,
    /// Selection failed (an uncertainty or candidate became non-finite).
    Select(SelectError),
}

impl Error {
    /// A small stable number per variant, for wire protocols ([`crate::pil`]) and LEDs.
    pub fn code(&self) -> u8 {
        match self {
            Self::Format(_) => 1,
            Self::Capacity { .. } => 2,
            Self::ObservationLength { .. } => 3,
            Self::NonFiniteObservation => 4,
            Self::NoEnsemble => 5,
            Self::Select(_) => 6,
        }
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Format(e) => e.fmt(f),
            Self::Capacity {
                what,
                needed,
                capacity,
            } => {
                write!(
                    f,
                    "the model needs {what} = {needed}, the controller holds {capacity}"
                )
            }
            Self::ObservationLength { expected, got } => {
                write!(
                    f,
                    "observation has {got} values, the model expects {expected}"
                )
            }
            Self::NonFiniteObservation => f.write_str("observation holds a NaN or infinite value"),
            Self::NoEnsemble => {
                f.write_str("bounded mode needs a model exported with its ensemble")
            }
            Self::Select(e) => e.fmt(f),
        }
    }
}

impl core::error::Error for Error {}

impl Model<'_> {
    /// Multiply-accumulates of one [`Controller::act`] call in `mode` (`N` from the file; the
    /// ensemble's state part of layer 0 counted once per tick).
    pub fn macs_per_tick(&self, mode: Mode) -> usize {
        let actor = &self.p.actor;
        let head = usize::from(actor.mean.in_dim) * usize::from(actor.mean.out_dim);
        let trunk = self.actor_macs() - 2 * head;
        match mode {
            Mode::Mean => trunk + head,
            Mode::Bounded => {
                trunk + 2 * head + self.ensemble_macs(usize::from(self.selection().candidates))
            }
        }
    }
}

impl From<FormatError> for Error {
    fn from(e: FormatError) -> Self {
        Self::Format(e)
    }
}

impl From<SelectError> for Error {
    fn from(e: SelectError) -> Self {
        Self::Select(e)
    }
}

/// `ln(sqrt(2 pi))`, the Gaussian log-density's constant.
const HALF_LN_TAU: f32 = 0.918_938_5;

/// SAC's squashed Gaussian sample: `action_k = tanh(mu_k + sigma_k eps_k)` (the candidates of
/// bounded exploration, given the standard-normal draws `eps`).
#[inline(never)]
pub fn squashed_sample(mu: &[f32], sigma: &[f32], eps: &[f32], action: &mut [f32]) {
    for (((c, mu), sigma), eps) in action.iter_mut().zip(mu).zip(sigma).zip(eps) {
        *c = math::tanh(mu + sigma * eps);
    }
}

/// `log pi(action | s)` of a [`squashed_sample`]: the Gaussian log-density of the draws minus
/// the tanh correction, with SB3's `1e-6` inside the log, summed over the action dims. The
/// authors' rule weighs candidates by it; it must equal the trainer's `squash` on the same
/// draws (host-trainer's `sac` tests check that).
#[inline(never)]
pub fn squashed_log_density(sigma: &[f32], eps: &[f32], action: &[f32]) -> f32 {
    let mut density = 0.0;
    for ((sigma, eps), c) in sigma.iter().zip(eps).zip(action) {
        density += -0.5 * eps * eps - math::ln(*sigma) - HALF_LN_TAU - math::ln(1.0 - c * c + 1e-6);
    }
    density
}

/// The on-robot policy: a model plus every buffer a tick needs.
///
/// Capacities: `OBS` >= observation dim `D`; `HIDDEN` >= every hidden width; `MEMBERS` >= `M`;
/// `CANDIDATES` >= `N`; `ACTIONS` >= action dim `A`. Memory is about
/// `4 (N A + 3 N + M HIDDEN + 4 M D + 10 HIDDEN + 6 A) + 18 D` bytes (with the capacities in
/// place of the dims) plus the [`Model`] view (about 0.7 KiB on a 32-bit target); e.g.
/// 7,576 bytes on the Cortex-M4 for D = 17, A = 6, hidden 64, M = 5, N = 32.
pub struct Controller<
    'm,
    const OBS: usize,
    const HIDDEN: usize,
    const MEMBERS: usize,
    const CANDIDATES: usize,
    const ACTIONS: usize,
> {
    model: Model<'m>,
    rng: Rng,
    /// Quantised network input (the actor's observation, then the ensemble's normalised state;
    /// up to 16 bits).
    input: [i16; OBS],
    /// Quantised candidate actions (the ensemble's action inputs, up to 16 bits), four
    /// candidates at a time.
    action_input: [[i16; ACTIONS]; 4],
    /// The actor's activations of the layer being read and written (8 to 16 bits).
    ping: [i16; HIDDEN],
    pong: [i16; HIDDEN],
    /// The ensemble's activations of the layer being read and written, four candidates at a
    /// time in the [`lane`] layout.
    lanes: [Lanes<HIDDEN>; 2],
    /// Raw dot products of the layer being computed, before requantisation.
    acc: [i32; HIDDEN],
    /// The same for four candidates (the ensemble's hidden layers and its output head).
    acc4: [[i32; 4]; HIDDEN],
    head_acc4: [[i32; 4]; OBS],
    mu: [f32; ACTIONS],
    sigma: [f32; ACTIONS],
    /// `tanh(mu)`, the point bounded selection stays close to.
    mean_action: [f32; ACTIONS],
    candidates: [[f32; ACTIONS]; CANDIDATES],
    /// `log pi(a_n | s)`, only for the authors' rule.
    log_pi: [f32; CANDIDATES],
    uncertainty: [f32; CANDIDATES],
    scratch: [f32; CANDIDATES],
    /// Each member's first-layer accumulators for the state part, once per tick (with the biases
    /// folded in when that layer takes the fast requantisation).
    state_acc: [[i32; HIDDEN]; MEMBERS],
    /// Four candidates' predicted normalised deltas, each member-major (`[M][D]` flattened).
    predictions: [[[f32; OBS]; MEMBERS]; 4],
    /// Per ensemble hidden layer, whether all its rows take the exact fast requantisation.
    fast_layers: [bool; MAX_HIDDEN_LAYERS],
    /// The same for the actor's trunk.
    actor_fast: [bool; MAX_HIDDEN_LAYERS],
    /// The slowest group of four candidates and the slowest selection seen by
    /// [`Self::act_within`], in its clock's units (0 until measured).
    group_cost: u64,
    select_cost: u64,
    /// The last tick's `N'` and executed candidate (see [`Self::last_selection`]).
    scored: usize,
    chosen: Option<usize>,
    action: [f32; ACTIONS],
}

/// Four candidates' activations of one layer, `4 H` halfwords in the [`lane`] layout, aligned
/// for the DSP kernel's word loads.
#[repr(C, align(4))]
struct Lanes<const H: usize>([[i16; 4]; H]);

impl<const H: usize> Lanes<H> {
    fn all(&self) -> &[i16] {
        self.0.as_flattened()
    }
    fn all_mut(&mut self) -> &mut [i16] {
        self.0.as_flattened_mut()
    }
}

/// Writes four candidates' quantised actions into `lanes`, the [`lane`] layout of `width`
/// columns: action `k` of candidate `c` at column `first + k`, every other column zero. Out of
/// line so the loops are not unrolled over the action dims at every use.
#[inline(never)]
fn action_lanes(inputs: [&[i16]; 4], first: usize, width: usize, lanes: &mut [i16]) {
    lanes.fill(0);
    for (c, input) in inputs.iter().enumerate() {
        for (k, &q) in input.iter().enumerate() {
            if let Some(slot) = lanes.get_mut(lane(first + k, c, width)) {
                *slot = q;
            }
        }
    }
}

/// `member`'s rows of the first layer's action shifts (`width` rows per member).
#[inline(always)]
fn action_shifts(shifts: &[u8], member: usize, width: usize) -> &[u8] {
    shifts
        .get(member * width..(member + 1) * width)
        .unwrap_or(&[])
}

/// A tick budget for [`Controller::act_within`]: a monotone clock in any unit (cycles,
/// instructions, nanoseconds; wrapping is fine) and the budget in the same unit.
pub struct Deadline<C: FnMut() -> u64> {
    /// Reads the clock.
    pub clock: C,
    /// Most clock units one tick may take, from entry to return.
    pub budget: u64,
    /// A prior for the cost of scoring one group of four candidates, used until (and while it
    /// exceeds) the slowest group measured; 0 trusts the measurements alone, which lets the
    /// very first group of a controller's life run unchecked.
    pub group_cost_hint: u64,
}

impl Deadline<fn() -> u64> {
    /// No budget: every candidate is scored ([`Controller::act`]'s bounded mode).
    pub fn unlimited() -> Self {
        fn zero() -> u64 {
            0
        }
        Self {
            clock: zero,
            budget: u64::MAX,
            group_cost_hint: 0,
        }
    }
}

/// What [`Controller::act_within`] returns: the action and how many candidates it scored.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BoundedTick<'a> {
    /// The action in env units, `A` values.
    pub action: &'a [f32],
    /// `N'`, the candidates the ensemble scored and the rule chose among (0: the policy mean).
    pub candidates: usize,
}

/// What the last bounded tick chose from ([`Controller::last_selection`]): the view a host needs
/// to measure the int8 selection against a float reference on the same draws.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TickSelection<'a> {
    /// The `N'` scored candidates, `N' x A` row-major, in `[-1, 1]` (before the action map).
    pub candidates: &'a [f32],
    /// Their uncertainties `u_n`, `N'` values.
    pub uncertainty: &'a [f32],
    /// `tanh(mu)`, the point the paper's rule stays close to, `A` values.
    pub mean: &'a [f32],
    /// `log pi(a_n | s)` (the authors' rule only; zeros otherwise), `N'` values.
    pub log_pi: &'a [f32],
    /// The index of the executed candidate; `None` when the tick executed the policy mean
    /// (`N' = 0`, or a [`Mode::Mean`] tick).
    pub chosen: Option<usize>,
}

/// Generous capacities for running on a host (firmware-sim, tests): obs 128, hidden 256,
/// members 8, candidates 128, actions 16. Several tens of KiB: box it or keep it off small stacks.
pub type HostController<'m> = Controller<'m, 128, 256, 8, 128, 16>;

/// The capacities of a controller type: its const parameters, as values (what a model may need at
/// most to run on it).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Capacities {
    /// `OBS`: largest observation dimension.
    pub obs: usize,
    /// `HIDDEN`: widest hidden layer.
    pub hidden: usize,
    /// `MEMBERS`: most ensemble members.
    pub members: usize,
    /// `CANDIDATES`: most candidates N.
    pub candidates: usize,
    /// `ACTIONS`: largest action dimension.
    pub actions: usize,
}

fn fits(what: &'static str, needed: usize, capacity: usize) -> Result<(), Error> {
    if needed <= capacity {
        Ok(())
    } else {
        Err(Error::Capacity {
            what,
            needed,
            capacity,
        })
    }
}

impl<
    'm,
    const OBS: usize,
    const HIDDEN: usize,
    const MEMBERS: usize,
    const CANDIDATES: usize,
    const ACTIONS: usize,
> Controller<'m, OBS, HIDDEN, MEMBERS, CANDIDATES, ACTIONS>
{
    /// This type's capacities (`HostController::CAPACITIES` is what `bex export` measures on).
    pub const CAPACITIES: Capacities = Capacities {
        obs: OBS,
        hidden: HIDDEN,
        members: MEMBERS,
        candidates: CANDIDATES,
        actions: ACTIONS,
    };

    /// Whether `model` fits this type's capacities: exactly the check [`Self::new`] makes (so a
    /// model that passes it always builds), without building anything. [`Error::Capacity`]
    /// names the first capacity it exceeds.
    pub fn check_fits(model: &Model<'_>) -> Result<(), Error> {
        fits("OBS", model.obs_dim(), OBS)?;
        fits("ACTIONS", model.action_dim(), ACTIONS)?;
        fits("HIDDEN", model.max_hidden(), HIDDEN)?;
        fits("MEMBERS", model.members(), MEMBERS)?;
        if model.members() > 0 {
            fits(
                "CANDIDATES",
                usize::from(model.selection().candidates),
                CANDIDATES,
            )?;
        }
        Ok(())
    }

    /// A controller for `model`, its PRNG seeded with `seed`. Fails when the model exceeds a
    /// capacity ([`Self::check_fits`]).
    pub fn new(model: Model<'m>, seed: u64) -> Result<Self, Error> {
        Self::check_fits(&model)?;
        let mut actor_fast = [false; MAX_HIDDEN_LAYERS];
        // The reader bounds the rows of every layer whose inputs are wide.
        let mut bounded = model.p.actor.input_bits > 8;
        for (fast, layer) in actor_fast.iter_mut().zip(&model.p.actor.trunk) {
            *fast = layer.all_rows_fast(bounded);
            bounded = layer.output_bits() > 8;
        }
        let mut fast_layers = [false; MAX_HIDDEN_LAYERS];
        if let Some(e) = model.p.ensemble.as_ref() {
            // The reader bounds the rows of the first layer when its actions are wide (or
            // shifted), and of every layer whose inputs (the previous layer's outputs) are.
            let mut bounded = e.wide_actions();
            for (fast, layer) in fast_layers.iter_mut().zip(&e.hidden) {
                *fast = layer.all_rows_fast(bounded);
                bounded = layer.output_bits() > 8;
            }
        }
        Ok(Self {
            model,
            rng: Rng::new(seed),
            input: [0; OBS],
            action_input: [[0; ACTIONS]; 4],
            ping: [0; HIDDEN],
            pong: [0; HIDDEN],
            lanes: [Lanes([[0; 4]; HIDDEN]), Lanes([[0; 4]; HIDDEN])],
            acc: [0; HIDDEN],
            acc4: [[0; 4]; HIDDEN],
            head_acc4: [[0; 4]; OBS],
            mu: [0.0; ACTIONS],
            sigma: [0.0; ACTIONS],
            mean_action: [0.0; ACTIONS],
            candidates: [[0.0; ACTIONS]; CANDIDATES],
            log_pi: [0.0; CANDIDATES],
            uncertainty: [0.0; CANDIDATES],
            scratch: [0.0; CANDIDATES],
            state_acc: [[0; HIDDEN]; MEMBERS],
            predictions: [[[0.0; OBS]; MEMBERS]; 4],
            fast_layers,
            actor_fast,
            group_cost: 0,
            select_cost: 0,
            scored: 0,
            chosen: None,
            action: [0.0; ACTIONS],
        })
    }

    /// The model this controller runs.
    pub fn model(&self) -> &Model<'m> {
        &self.model
    }

    /// The candidates, uncertainties and choice of the last tick (empty, `None` after a
    /// [`Mode::Mean`] tick or before the first).
    pub fn last_selection(&self) -> TickSelection<'_> {
        let a = self.model.action_dim();
        TickSelection {
            candidates: self
                .candidates
                .as_flattened()
                .get(..self.scored * a)
                .unwrap_or(&[]),
            uncertainty: self.uncertainty.get(..self.scored).unwrap_or(&[]),
            mean: self.mean_action.get(..a).unwrap_or(&[]),
            log_pi: self.log_pi.get(..self.scored).unwrap_or(&[]),
            chosen: self.chosen,
        }
    }

    /// The PRNG (export its state for checkpoints; replace it to resume).
    pub fn rng_mut(&mut self) -> &mut Rng {
        &mut self.rng
    }

    /// The model's `D` and `A`, which [`Self::new`] checked against `OBS` and `ACTIONS`: the
    /// `min`s change nothing but let the compiler see it, so the tick's slices carry no panic
    /// path (and no `core::fmt` with it).
    fn dims(&self) -> (usize, usize) {
        (
            self.model.obs_dim().min(OBS),
            self.model.action_dim().min(ACTIONS),
        )
    }

    /// One control tick: the action for `obs` (raw observation, `D` values), in env units.
    pub fn act(&mut self, obs: &[f32], mode: Mode) -> Result<&[f32], Error> {
        let mut unlimited = Deadline::unlimited();
        let deadline = (mode == Mode::Bounded).then_some(&mut unlimited);
        self.tick(obs, deadline).map(|t| t.action)
    }

    /// One bounded tick that returns within `deadline`: the actor runs and the `N` candidates
    /// are drawn as in [`Mode::Bounded`] (always: the budget must cover them), then the ensemble
    /// scores them four at a time, in their fixed order, for as long as the next group is
    /// predicted to fit (the slowest group so far, or the deadline's hint, plus the slowest
    /// selection so far, both measured check to check on the deadline's clock, so the checks'
    /// own cost is included); the file's selection rule then runs over the `N'` candidates
    /// scored. Reports `N'`. A tick is late only if a group or the selection takes longer than
    /// any before it (or than the hint, for the first).
    ///
    /// What this does to the rule: the candidates are i.i.d. draws from the policy, so the
    /// first `N'` of them are themselves a sample of `N'` candidates, and the result is exactly
    /// the rule with `N = N'` (min-max normalisation, Gibbs weights, `S` draws and the closest to
    /// the mean, all over those `N'`; the authors' rule likewise). Fewer candidates mean less
    /// exploration per tick, never a biased one. With `N' = N` the action is bit for bit that of
    /// [`Self::act`] in [`Mode::Bounded`]; when not even one group fits (`N' = 0`) the tick
    /// returns the policy mean `tanh(mu)`, the rule's own limit of no exploration.
    pub fn act_within<C: FnMut() -> u64>(
        &mut self,
        obs: &[f32],
        deadline: &mut Deadline<C>,
    ) -> Result<BoundedTick<'_>, Error> {
        self.tick(obs, Some(deadline))
    }

    fn tick<C: FnMut() -> u64>(
        &mut self,
        obs: &[f32],
        deadline: Option<&mut Deadline<C>>,
    ) -> Result<BoundedTick<'_>, Error> {
        let (d, a) = self.dims();
        if obs.len() != d {
            return Err(Error::ObservationLength {
                expected: d,
                got: obs.len(),
            });
        }
        if !obs.iter().all(|x| x.is_finite()) {
            return Err(Error::NonFiniteObservation);
        }
        if deadline.is_some() && self.model.members() == 0 {
            return Err(Error::NoEnsemble);
        }
        let mut deadline = deadline;
        (self.scored, self.chosen) = (0, None);
        let t0 = deadline.as_mut().map_or(0, |dl| (dl.clock)());
        self.policy(obs, deadline.is_some());
        let mut last_check = None;
        let (chosen, used) = match deadline.as_mut() {
            None => (self.mean_action, 0),
            Some(dl) => {
                let n = self.sample_candidates();
                let (used, last) = self.candidate_uncertainty(obs, n, dl, t0)?;
                if used == 0 {
                    (self.mean_action, 0)
                } else {
                    last_check = Some(last);
                    let index = self.select(used)?;
                    (self.scored, self.chosen) = (used, Some(index));
                    let mut chosen = [0.0; ACTIONS];
                    let packed = self
                        .candidates
                        .as_flattened()
                        .get(index * a..(index + 1) * a)
                        .unwrap_or(&[]);
                    chosen.iter_mut().zip(packed).for_each(|(c, p)| *c = *p);
                    (chosen, used)
                }
            }
        };
        let scale = self.model.action_scale();
        let bias = self.model.action_bias();
        for (((out, c), s), b) in self
            .action
            .iter_mut()
            .zip(&chosen)
            .zip(scale.iter())
            .zip(bias.iter())
        {
            *out = c * s + b;
        }
        if let (Some(dl), Some(last)) = (deadline, last_check) {
            let spent = (dl.clock)().wrapping_sub(last);
            self.select_cost = self.select_cost.max(spent);
        }
        Ok(BoundedTick {
            action: &self.action[..a],
            candidates: used,
        })
    }

    /// The int8 actor: `mu`, `tanh(mu)` and (for bounded mode) `sigma = exp(clamp(log_std))`.
    fn policy(&mut self, obs: &[f32], with_sigma: bool) {
        let actor = &self.model.p.actor;
        let (d, a) = self.dims();
        quantise_wide(&actor.input, 0, actor.input_bits, obs, &mut self.input[..d]);
        let (mut x, mut y) = (&mut self.ping, &mut self.pong);
        let mut width = 0;
        for (i, (layer, &fast)) in actor.trunk.iter().zip(&self.actor_fast).enumerate() {
            let out = usize::from(layer.out_dim).min(HIDDEN);
            let ext = self.lanes[0].all_mut();
            let (acc, y_out) = (&mut self.acc, &mut y[..out]);
            if i == 0 {
                layer.forward(0, &self.input[..d], acc, ext, fast, y_out);
            } else {
                layer.forward(0, &x[..width], acc, ext, fast, y_out);
            }
            core::mem::swap(&mut x, &mut y);
            width = out;
        }
        // The reader rejects an actor without hidden layers, so `width` is the last one's.
        let features = &x[..width];
        let ext = self.lanes[0].all_mut();
        actor
            .mean
            .forward(0, features, &mut self.acc, ext, &mut self.mu[..a]);
        for (m, mu) in self.mean_action.iter_mut().zip(&self.mu[..a]) {
            *m = math::tanh(*mu);
        }
        if with_sigma {
            let ext = self.lanes[0].all_mut();
            let sigma = &mut self.sigma[..a];
            actor
                .log_std
                .forward(0, features, &mut self.acc, ext, sigma);
            for s in &mut self.sigma[..a] {
                *s = math::exp(s.clamp(crate::LOG_STD_MIN, crate::LOG_STD_MAX));
            }
        }
    }

    /// Step 1 of bounded exploration: `a_n = tanh(mu + sigma * eps_n)`, and `log pi(a_n)` for the
    /// authors' rule (SB3's squashed-Gaussian density, with its `1e-6` inside the log).
    /// Candidates are stored packed, `A` values each, in the `CANDIDATES x ACTIONS` buffer.
    fn sample_candidates(&mut self) -> usize {
        let (_, a) = self.dims();
        let n = usize::from(self.model.selection().candidates);
        let with_log_pi = self.model.selection().rule == SelectionRule::Authors;
        // A >= 1 (the reader's check): `max` only spares `chunks_exact_mut` its panic path.
        let packed = self
            .candidates
            .as_flattened_mut()
            .chunks_exact_mut(a.max(1));
        let mut eps = [0.0f32; ACTIONS];
        for (candidate, log_pi) in packed.zip(self.log_pi.iter_mut()).take(n) {
            let eps = &mut eps[..a];
            eps.iter_mut().for_each(|e| *e = self.rng.normal());
            squashed_sample(&self.mu[..a], &self.sigma[..a], eps, candidate);
            *log_pi = if with_log_pi {
                squashed_log_density(&self.sigma[..a], eps, candidate)
            } else {
                0.0
            };
        }
        n
    }

    /// Step 2: every member's prediction for every candidate, reduced to `u_n` candidate by
    /// candidate, so only four candidates' `M x D` predictions are ever held. Candidates go
    /// through the ensemble four at a time (the last group padded with copies of the last
    /// candidate), so each weight is read once per four candidates. The state part of each
    /// member's first layer is accumulated once per tick; only the action part is per candidate.
    fn candidate_uncertainty<C: FnMut() -> u64>(
        &mut self,
        obs: &[f32],
        n: usize,
        deadline: &mut Deadline<C>,
        t0: u64,
    ) -> Result<(usize, u64), Error> {
        let (d, a) = self.dims();
        let ensemble = self.model.p.ensemble.as_ref().ok_or(Error::NoEnsemble)?;
        let first = ensemble.hidden.first().ok_or(Error::NoEnsemble)?;
        let m = usize::from(ensemble.members);
        let first_width = usize::from(first.out_dim).min(HIDDEN);
        quantise_wide(
            &ensemble.input,
            0,
            ensemble.input_bits,
            obs,
            &mut self.input[..d],
        );
        for (member, acc) in self.state_acc.iter_mut().enumerate().take(m) {
            let ext = self.lanes[0].all_mut();
            first.accumulate_head_columns(member, &self.input[..d], &mut acc[..first_width], ext);
            // Without this (only where the reader allows no residual) the rows add their
            // biases and shifts per candidate.
            if self.fast_layers[0] {
                let shifts = action_shifts(ensemble.action_shift, member, first_width);
                let (k, rows) = (ensemble.state_residual_shift, first_width * d);
                let span = member * rows..(member + 1) * rows;
                let residual = ensemble.state_residual.get(span).unwrap_or(&[]);
                let parts = (&self.input[..d], residual, k);
                first.fold_state_part(member, &mut acc[..first_width], parts, shifts);
            }
        }
        // The first layer's columns per candidate: the action part, widened to whole words
        // ending at the row's end where the row and the lanes allow (the state columns it then
        // covers read zeros), so the DSP kernel runs it without a byte tail; up to 8 actions
        // take exactly two words, the shape of its straight-line first-layer loop. A halfword
        // first layer (format 6) is padded to whole groups of four columns, and its window is
        // whole groups: two where the row has them, from the group of the first action column
        // where that is further left.
        let row = usize::from(first.in_dim);
        let window = if first.wide_weights() {
            (d & !3).min(row.saturating_sub(8))..row
        } else {
            let words = a.div_ceil(4).max(2);
            if row >= 4 * words && 4 * words <= HIDDEN {
                row - 4 * words..row
            } else {
                d..row
            }
        };
        let width = window.len();
        let n = n.min(CANDIDATES);
        let candidates = self.candidates.as_flattened();
        let mut used = 0;
        // Costs are measured from one check to the next (and from the last check to the end of
        // the tick), so the checks' own time is counted too.
        let mut last = (deadline.clock)();
        for g0 in (0..n).step_by(4) {
            // Would the next group and the selection still end inside the budget?
            let need = self.group_cost.max(deadline.group_cost_hint) + self.select_cost;
            if last.wrapping_sub(t0).saturating_add(need) > deadline.budget {
                break;
            }
            let group = [0, 1, 2, 3].map(|c| (g0 + c).min(n - 1));
            for (&c, input) in group.iter().zip(&mut self.action_input) {
                let candidate = candidates.get(c * a..(c + 1) * a).unwrap_or(&[]);
                let bits = ensemble.input_bits;
                quantise_wide(&ensemble.input, d, bits, candidate, &mut input[..a]);
            }
            for member in 0..m {
                let [x, y] = &mut self.lanes;
                // The action lanes go in `y`, which the first layer does not write.
                let actions = y.all_mut().get_mut(..4 * width).unwrap_or(&mut []);
                let inputs = self.action_input.each_ref().map(|input| &input[..a]);
                action_lanes(inputs, d - window.start, width, actions);
                let state = self.state_acc.get(member).map(|s| &s[..first_width]);
                let shifts = action_shifts(ensemble.action_shift, member, first_width);
                let io = (&*actions, x.all_mut());
                let (acc, fast) = (&mut self.acc4, self.fast_layers[0]);
                first.forward4(member, window.clone(), state, shifts, io, acc, fast);
                let (mut x, mut y) = (x, y);
                let mut width = first_width;
                for (layer, &fast) in ensemble.hidden.iter().zip(&self.fast_layers).skip(1) {
                    let io = (x.all(), y.all_mut());
                    layer.forward4(member, 0..width, None, &[], io, &mut self.acc4, fast);
                    core::mem::swap(&mut x, &mut y);
                    width = usize::from(layer.out_dim);
                }
                // Member-major, D values each: the layout `select::uncertainty` reads.
                let span = member * d..(member + 1) * d;
                let out = self.predictions.each_mut().map(|p| {
                    let flat = p.as_flattened_mut();
                    flat.get_mut(span.clone()).unwrap_or(&mut [])
                });
                ensemble
                    .output
                    .forward4(member, x.all(), &mut self.head_acc4, out);
            }
            for (c, predictions) in (g0..n).zip(&self.predictions) {
                let predictions = predictions.as_flattened().get(..m * d).unwrap_or(&[]);
                let u = self.uncertainty.get_mut(c..=c).unwrap_or(&mut []);
                select::uncertainty(predictions, m, 1, d, u)?;
            }
            used = (g0 + 4).min(n);
            let now = (deadline.clock)();
            self.group_cost = self.group_cost.max(now.wrapping_sub(last));
            last = now;
        }
        Ok((used, last))
    }

    /// Steps 3-5 (or the authors' rule): the index of the executed candidate.
    fn select(&mut self, n: usize) -> Result<usize, Error> {
        let params = self.model.selection();
        let ((_, a), n) = (self.dims(), n.min(CANDIDATES));
        let u = &self.uncertainty[..n];
        let index = match params.rule {
            SelectionRule::Paper => {
                let candidates = self.candidates.as_flattened().get(..n * a).unwrap_or(&[]);
                select::bounded(
                    candidates,
                    a,
                    &self.mean_action[..a],
                    u,
                    &params,
                    &mut self.rng,
                    &mut self.scratch,
                )?
            }
            SelectionRule::Authors => select::authors(
                &self.log_pi[..n],
                u,
                params.mix,
                params.sampler,
                &mut self.rng,
                &mut self.scratch,
            )?,
        };
        Ok(index)
    }
}

#[cfg(all(test, feature = "std"))]
mod tests {
    use super::*;
    use crate::export::{FloatActor, FloatEnsemble, ModelSpec, build};
    use crate::select::SelectionParams;
    use std::boxed::Box;
    use std::cell::Cell;
    use std::vec::Vec;

    type Small<'m> = Controller<'m, 8, 16, 3, 16, 4>;

    /// D = 7, A = 3, hidden 16-16, M = 3, N = 10 (the last group of four is partial).
    fn model_bytes() -> Vec<u8> {
        let (d, a) = (7, 3);
        let mut rng = Rng::new(5);
        let actor = FloatActor::random(d, &[16, 16], a, &mut rng);
        let ensemble = FloatEnsemble::random(3, d, &[16, 16], a, &mut rng);
        let calibration: Vec<f32> = (0..64 * d).map(|_| rng.normal()).collect();
        let selection = SelectionParams {
            candidates: 10,
            ..SelectionParams::default()
        };
        let spec = ModelSpec::unit("t", &actor, Some(&ensemble), selection, &calibration);
        build(&spec).unwrap().bytes
    }

    fn observation(rng: &mut Rng) -> [f32; 7] {
        core::array::from_fn(|_| rng.normal())
    }

    /// A clock that advances `step` per reading: the tick's "work" is its clock reads.
    fn stepping(time: &Cell<u64>, step: u64) -> impl FnMut() -> u64 + '_ {
        move || {
            time.set(time.get() + step);
            time.get()
        }
    }

    #[test]
    fn an_unlimited_deadline_scores_every_candidate_and_matches_bounded_mode() {
        let bytes = model_bytes();
        let model = Model::from_bytes(&bytes).unwrap();
        let mut plain = Box::new(Small::new(model.clone(), 3).unwrap());
        let mut timed = Box::new(Small::new(model, 3).unwrap());
        let time = Cell::new(0);
        let mut deadline = Deadline {
            clock: stepping(&time, 1),
            budget: u64::MAX / 2,
            group_cost_hint: 0,
        };
        let mut obs_rng = Rng::new(1);
        for _ in 0..30 {
            let obs = observation(&mut obs_rng);
            let want: Vec<u32> = plain
                .act(&obs, Mode::Bounded)
                .unwrap()
                .iter()
                .map(|x| x.to_bits())
                .collect();
            let tick = timed.act_within(&obs, &mut deadline).unwrap();
            assert_eq!(tick.candidates, 10);
            let got: Vec<u32> = tick.action.iter().map(|x| x.to_bits()).collect();
            assert_eq!(got, want);
        }
    }

    #[test]
    fn a_tick_never_exceeds_its_budget_and_scores_whole_groups_in_order() {
        let bytes = model_bytes();
        let model = Model::from_bytes(&bytes).unwrap();
        let mut obs_rng = Rng::new(2);
        let obs = observation(&mut obs_rng);
        let mut previous = 0;
        // Each clock reading costs 10 units: a group costs 10 (check to check), the selection
        // 10 (last check to the end), the actor and sampling 10 (entry to the first check).
        for budget in [0, 15, 25, 35, 45, 55, 65, 1000] {
            let mut c = Box::new(Small::new(model.clone(), 9).unwrap());
            // Warm up the measured costs on one unlimited tick.
            let time = Cell::new(0);
            let mut warm = Deadline {
                clock: stepping(&time, 10),
                budget: u64::MAX / 2,
                group_cost_hint: 0,
            };
            c.act_within(&obs, &mut warm).unwrap();
            let time = Cell::new(0);
            let mut deadline = Deadline {
                clock: stepping(&time, 10),
                budget,
                group_cost_hint: 0,
            };
            let tick = c.act_within(&obs, &mut deadline).unwrap();
            let used = tick.candidates;
            let action: Vec<f32> = tick.action.to_vec();
            // From the first reading (t0) to the last.
            assert!(
                time.get() - 10 <= budget.max(10),
                "budget {budget}: spent {}",
                time.get()
            );
            assert!(
                used == 10 || used.is_multiple_of(4),
                "budget {budget}: {used}"
            );
            assert!(used >= previous, "more budget never scores fewer");
            previous = used;
            if used > 0 {
                // The executed action is one of the candidates scored.
                let a = 3;
                let scored = &c.candidates.as_flattened()[..used * a];
                assert!(scored.chunks_exact(a).any(|cand| cand == &action[..]));
            } else {
                let mean = c.act(&obs, Mode::Mean).unwrap().to_vec();
                assert_eq!(action, mean, "no group fits: the policy mean");
            }
        }
        assert_eq!(previous, 10);
    }

    #[test]
    fn a_cut_tick_is_the_rule_over_the_candidates_it_scored() {
        let bytes = model_bytes();
        let model = Model::from_bytes(&bytes).unwrap();
        let mut obs_rng = Rng::new(4);
        for trial in 0..20 {
            let obs = observation(&mut obs_rng);
            // The cut tick: a budget for exactly one group (at the first check 10 units have
            // passed; a group and the selection take 10 each, so two groups need 40).
            let mut cut = Box::new(Small::new(model.clone(), trial).unwrap());
            cut.group_cost = 10;
            cut.select_cost = 10;
            let time = Cell::new(0);
            let mut deadline = Deadline {
                clock: stepping(&time, 10),
                budget: 35,
                group_cost_hint: 0,
            };
            let tick = cut.act_within(&obs, &mut deadline).unwrap();
            assert_eq!(tick.candidates, 4, "trial {trial}");
            let got = tick.action.to_vec();
            // The same tick scoring every candidate, then the rule over the first four: the
            // RNG stands at the same point (all N candidates drawn, none selected yet).
            let mut full = Box::new(Small::new(model.clone(), trial).unwrap());
            full.policy(&obs, true);
            let n = full.sample_candidates();
            let mut unlimited = Deadline::unlimited();
            let (scored, _) = full
                .candidate_uncertainty(&obs, n, &mut unlimited, 0)
                .unwrap();
            assert_eq!(scored, n);
            let index = full.select(4).unwrap();
            let want = &full.candidates.as_flattened()[3 * index..3 * index + 3];
            assert_eq!(&got[..], want, "trial {trial}");
        }
    }
}
