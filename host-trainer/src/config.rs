//! The one set of hyper-parameters of a run.
//!
//! Every field is at once a TOML key (snake_case) and a `bex train` flag (kebab-case); both come
//! from the single list in [`config_fields!`], so they cannot drift apart. Precedence, lowest first:
//! defaults, `--preset`, `--config file.toml`, flags. The effective config is saved with each run.
//!
//! This module owns parsing and validation; it never decides what a value does.
use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// What went wrong with a configuration: one sentence for the user.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("config file {path}: {message}")]
    File { path: String, message: String },
    #[error("invalid config: {0}")]
    Invalid(String),
    #[error("`{key}` = {value} is out of range: {expected}")]
    OutOfRange {
        key: &'static str,
        value: String,
        expected: &'static str,
    },
    #[error("`{key}` = {value}: {source}")]
    Selection {
        key: &'static str,
        value: String,
        source: bex_core::SelectError,
    },
}

/// The six methods of the paper's Table 1.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Algo {
    /// Soft Actor-Critic, Stable-Baselines3 defaults.
    Sac,
    /// SAC with bounded exploration.
    SacBe,
    /// SAC with Q + beta * uncertainty action selection (after Yao et al.).
    SacQu,
    /// SAC with model-based value expansion (Feinberg et al.).
    SacMve,
    /// MVE with bounded exploration.
    SacMveBe,
    /// MVE with Q + beta * uncertainty action selection.
    SacMveQu,
}

impl Algo {
    pub const ALL: [Algo; 6] = [
        Algo::Sac,
        Algo::SacBe,
        Algo::SacQu,
        Algo::SacMve,
        Algo::SacMveBe,
        Algo::SacMveQu,
    ];

    /// Whether the method trains a world-model ensemble.
    pub fn uses_model(self) -> bool {
        self != Algo::Sac
    }

    /// Whether critic targets use model-based value expansion.
    pub fn uses_value_expansion(self) -> bool {
        matches!(self, Algo::SacMve | Algo::SacMveBe | Algo::SacMveQu)
    }

    /// Whether a run of this method reads the config key `key`. A key it never reads (`draws`
    /// for `sac`, `horizon` for `sac-be`) is inert: runs that differ only there are one
    /// experiment, and `bex compare` does not split them.
    pub fn reads(self, key: &str) -> bool {
        match key {
            "draws" | "gibbs_temperature" | "normalisation" | "selection" | "mix" => {
                self.exploration() == Exploration::Bounded
            }
            "candidates" => self.exploration() != Exploration::Policy,
            "qu_beta" | "qu_normalisation" => self.exploration() == Exploration::QUncertainty,
            "horizon" | "rollout_model" | "sample_transitions" | "mask_termination"
            | "mve_td_k" => self.uses_value_expansion(),
            "members"
            | "model_hidden"
            | "model_probabilistic"
            | "model_learning_rate"
            | "model_batch_size"
            | "model_updates_per_step"
            | "normaliser_refresh_every" => self.uses_model(),
            _ => true,
        }
    }

    /// How the executed action is chosen during training.
    pub fn exploration(self) -> Exploration {
        match self {
            Algo::Sac | Algo::SacMve => Exploration::Policy,
            Algo::SacBe | Algo::SacMveBe => Exploration::Bounded,
            Algo::SacQu | Algo::SacMveQu => Exploration::QUncertainty,
        }
    }

    /// The name used on the command line, in run names and in tables.
    pub fn name(self) -> &'static str {
        match self {
            Algo::Sac => "sac",
            Algo::SacBe => "sac-be",
            Algo::SacQu => "sac-qu",
            Algo::SacMve => "sac-mve",
            Algo::SacMveBe => "sac-mve-be",
            Algo::SacMveQu => "sac-mve-qu",
        }
    }
}

impl fmt::Display for Algo {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// How a training action is picked from the policy.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Exploration {
    /// One sample of the squashed Gaussian (plain SAC).
    Policy,
    /// Candidates, ensemble uncertainty, Gibbs draws, closest to the mean (the paper).
    Bounded,
    /// Candidates, argmax of min Q + beta * uncertainty.
    QUncertainty,
}

/// How uncertainties are normalised over the candidates before the Gibbs distribution.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Normalisation {
    /// Min-max to [0, 1].
    MinMax,
    /// Zero mean, unit standard deviation.
    ZScore,
    /// Raw uncertainties.
    None,
}

// The command line's spelling of the core's selection types (bex-core cannot derive clap's
// ValueEnum); every trainer and exporter path converts through these impls, one per direction.
impl From<Normalisation> for bex_core::Normalisation {
    fn from(n: Normalisation) -> Self {
        match n {
            Normalisation::MinMax => bex_core::Normalisation::MinMax,
            Normalisation::ZScore => bex_core::Normalisation::ZScore,
            Normalisation::None => bex_core::Normalisation::None,
        }
    }
}

impl From<bex_core::Normalisation> for Normalisation {
    fn from(n: bex_core::Normalisation) -> Self {
        match n {
            bex_core::Normalisation::MinMax => Normalisation::MinMax,
            bex_core::Normalisation::ZScore => Normalisation::ZScore,
            bex_core::Normalisation::None => Normalisation::None,
        }
    }
}

impl From<bex_core::SelectionRule> for Selection {
    fn from(s: bex_core::SelectionRule) -> Self {
        match s {
            bex_core::SelectionRule::Paper => Selection::Paper,
            bex_core::SelectionRule::Authors => Selection::Authors,
        }
    }
}

impl From<Selection> for bex_core::SelectionRule {
    fn from(s: Selection) -> Self {
        match s {
            Selection::Paper => bex_core::SelectionRule::Paper,
            Selection::Authors => bex_core::SelectionRule::Authors,
        }
    }
}

/// Which selection rule bounded exploration uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Selection {
    /// The paper: S draws from the Gibbs distribution, execute the one closest to tanh(mu).
    Paper,
    /// The authors' later code: one draw from softmax((1-b) softmax(log pi) + b softmax(u)).
    Authors,
}

/// How an exported controller makes each Gibbs draw (`bex export --sampler`; both draw the same
/// distribution).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Sampler {
    /// The Gumbel-max race: on the same random numbers, the int8 robot draws what its float twin
    /// draws whenever their probabilities nearly agree.
    #[default]
    Gumbel,
    /// The trainer's: one uniform per draw through the cumulative distribution.
    InverseCdf,
}

impl From<Sampler> for bex_core::Sampler {
    fn from(s: Sampler) -> Self {
        match s {
            Sampler::Gumbel => bex_core::Sampler::Gumbel,
            Sampler::InverseCdf => bex_core::Sampler::InverseCdf,
        }
    }
}

/// Which model predicts MVE's imagined transitions.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum RolloutModel {
    /// One member drawn uniformly at random for each step of the rollout (the paper, section 3.2).
    RandomMember,
    /// The mean of all members' predictions (an ablation).
    EnsembleMean,
}

/// Named bundles of values applied before the config file and the flags.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Preset {
    /// The paper's section 5: N = 100 candidates, M = 5 members, H = 2, G = 10 updates per env step
    /// for every model, and its budget: 2e6 steps model-free, 1.2e6 model-based (unless `steps` is
    /// given in the config file or as a flag).
    Paper,
}

/// Hidden layer widths, written `256,256` on the command line and `[256, 256]` in TOML.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Layers(pub Vec<usize>);

impl FromStr for Layers {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        s.split(',')
            .map(|w| {
                w.trim()
                    .parse::<usize>()
                    .map_err(|_| format!("`{s}` is not a comma-separated list of widths"))
            })
            .collect::<Result<Vec<_>, _>>()
            .map(Layers)
    }
}

/// SAC's entropy target: `auto` is Stable-Baselines3's -dim(A).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum TargetEntropy {
    Auto,
    Value(f64),
}

impl TargetEntropy {
    pub fn resolve(self, action_dim: usize) -> f64 {
        match self {
            TargetEntropy::Auto => -(action_dim as f64),
            TargetEntropy::Value(v) => v,
        }
    }
}

impl FromStr for TargetEntropy {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(TargetEntropy::Auto),
            _ => s
                .parse::<f64>()
                .map(TargetEntropy::Value)
                .map_err(|_| format!("`{s}` is neither `auto` nor a number")),
        }
    }
}

impl Serialize for TargetEntropy {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            TargetEntropy::Auto => s.serialize_str("auto"),
            TargetEntropy::Value(v) => s.serialize_f64(*v),
        }
    }
}

impl<'de> Deserialize<'de> for TargetEntropy {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            Number(f64),
            Text(String),
        }
        match Raw::deserialize(d)? {
            Raw::Number(v) => Ok(TargetEntropy::Value(v)),
            Raw::Text(t) => t.parse().map_err(serde::de::Error::custom),
        }
    }
}

/// Declares `Config` (serde), its `Default`, `Overrides` (clap, every field optional) and the
/// selection parameters' own flag group `SelectionArgs` (flattened into `Overrides` and into
/// `bex export`) from one list, so a TOML key and a flag exist for every field.
macro_rules! config_fields {
    (
        $( $(#[doc = $doc:literal])+ $field:ident : $ty:ty = $default:expr, )+
        selection {
            $( $(#[doc = $sdoc:literal])+ $sfield:ident : $sty:ty = $sdefault:expr, )+
        }
        $( $(#[doc = $adoc:literal])+ $afield:ident : $aty:ty = $adefault:expr, )+
    ) => {
        /// Every hyper-parameter of a run. A run is a pure function of this struct.
        #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
        #[serde(deny_unknown_fields)]
        pub struct Config {
            $( $(#[doc = $doc])+ pub $field: $ty, )+
            $( $(#[doc = $sdoc])+ pub $sfield: $sty, )+
            $( $(#[doc = $adoc])+ pub $afield: $aty, )+
        }

        impl Default for Config {
            fn default() -> Self {
                Self {
                    $( $field: $default, )+
                    $( $sfield: $sdefault, )+
                    $( $afield: $adefault, )+
                }
            }
        }

        /// One optional flag per `Config` field; a given flag overrides the file and the preset.
        #[derive(clap::Args, Clone, Debug, Default)]
        pub struct Overrides {
            $( $(#[doc = $doc])+ #[arg(long, help_heading = "Config (also TOML keys)")] pub $field: Option<$ty>, )+
            $( $(#[doc = $adoc])+ #[arg(long, help_heading = "Config (also TOML keys)")] pub $afield: Option<$aty>, )+
            #[command(flatten)]
            pub selection: SelectionArgs,
        }

        impl Overrides {
            /// Writes every given flag into `config`.
            pub fn apply(self, config: &mut Config) {
                $( if let Some(value) = self.$field { config.$field = value; } )+
                $( if let Some(value) = self.$afield { config.$afield = value; } )+
                self.selection.apply(config);
            }

            /// Whether no flag was given.
            pub fn is_empty(&self) -> bool {
                true $( && self.$field.is_none() )+ $( && self.$afield.is_none() )+
                    && self.selection.is_empty()
            }
        }

        /// The selection parameters' flags, one per `Config` key of bounded selection: `bex train`
        /// and `bex export` flatten this one group (in `export`, a given flag overrides the run's).
        #[derive(clap::Args, Clone, Debug, Default)]
        #[command(next_help_heading = "Selection (also TOML keys)")]
        pub struct SelectionArgs {
            $( $(#[doc = $sdoc])+ #[arg(long)] pub $sfield: Option<$sty>, )+
        }

        impl SelectionArgs {
            /// Writes every given flag into `config`.
            pub fn apply(self, config: &mut Config) {
                $( if let Some(value) = self.$sfield { config.$sfield = value; } )+
            }

            /// Whether no flag was given.
            pub fn is_empty(&self) -> bool {
                true $( && self.$sfield.is_none() )+
            }
        }
    };
}

config_fields! {
    /// Gymnasium task id, e.g. HalfCheetah-v4 (one of `bex_tasks::ids()`).
    task: String = "HalfCheetah-v4".to_string(),
    /// Method: sac, sac-be, sac-qu, sac-mve, sac-mve-be, sac-mve-qu.
    algo: Algo = Algo::Sac,
    /// Seed of every random choice in the run (networks, noise, replay sampling, resets).
    seed: u64 = 0,
    /// Environment steps to train for (the paper: 2e6 model-free, 1.2e6 model-based).
    steps: u64 = 1_000_000,
    /// Hidden widths of the actor and of each critic (SB3 default [256, 256]).
    hidden: Layers = Layers(vec![256, 256]),
    /// Adam learning rate of actor, critics and temperature (SB3 default 3e-4).
    learning_rate: f64 = 3e-4,
    /// Discount factor (SB3 default 0.99).
    gamma: f64 = 0.99,
    /// Polyak coefficient of the target critics (SB3 default 0.005).
    tau: f64 = 0.005,
    /// SAC minibatch size (SB3 default 256).
    batch_size: usize = 256,
    /// Replay buffer capacity in transitions (SB3 default 1e6).
    buffer_size: usize = 1_000_000,
    /// Steps of uniform random actions before learning starts (SB3 default 100).
    learning_starts: u64 = 100,
    /// SAC gradient steps per environment step, G (SB3 default 1; the paper 10).
    updates_per_step: usize = 1,
    /// Initial entropy temperature alpha (SB3 default "auto_1.0").
    initial_alpha: f64 = 1.0,
    /// Entropy target, `auto` = -dim(A) (SB3 default).
    target_entropy: TargetEntropy = TargetEntropy::Auto,
    /// Lower clamp of the policy's log standard deviation (SB3 LOG_STD_MIN).
    log_std_min: f64 = -20.0,
    /// Upper clamp of the policy's log standard deviation (SB3 LOG_STD_MAX).
    log_std_max: f64 = 2.0,
    /// Environment steps between deterministic evaluations (the paper and SB3 zoo: 1e4).
    eval_every: u64 = 10_000,
    /// Episodes per evaluation (the paper: 10).
    eval_episodes: usize = 10,
    /// Environment steps between checkpoints; one is written at the first episode end after each.
    checkpoint_every: u64 = 50_000,
    /// World-model ensemble size, M (the paper: 5).
    members: usize = 5,
    /// Hidden widths of each ensemble member (the authors' library: [128, 128]; MBPO: 4 x 200).
    model_hidden: Layers = Layers(vec![128, 128]),
    /// Probabilistic heads with Gaussian NLL (true) or deterministic MSE (false) (the authors' library: true).
    model_probabilistic: bool = true,
    /// Adam learning rate of the ensemble (MBPO: 1e-3).
    model_learning_rate: f64 = 1e-3,
    /// Minibatch size drawn by each member, with its own bootstrap indices (MBPO: 256).
    model_batch_size: usize = 256,
    /// Ensemble gradient steps per environment step (default 1; the paper 10).
    model_updates_per_step: usize = 1,
    /// Environment steps between refreshes of the ensemble's normalisation statistics from replay.
    normaliser_refresh_every: u64 = 1_000,
    selection {
    /// Action candidates sampled from the policy per step, N (the paper: 100).
    candidates: usize = 100,
    /// Draws from the Gibbs distribution, S (the paper names it, gives no value; ours, 1, chosen by the Swimmer ablation of docs/results.md; large S stays near SAC).
    draws: usize = 1,
    /// Temperature T of the Gibbs distribution over normalised uncertainties (the paper's equation: 1; ours, 0.25, chosen by the ablation of docs/results.md).
    gibbs_temperature: f64 = 0.25,
    /// Normalisation of uncertainties over candidates: min-max, z-score, none (the paper: unnamed; ours, z-score, chosen by the ablation of docs/results.md).
    normalisation: Normalisation = Normalisation::ZScore,
    /// Bounded-exploration rule: paper (S draws, closest to mean) or authors (mixed softmax).
    selection: Selection = Selection::Paper,
    /// Weight b of the uncertainty softmax in the authors' rule.
    mix: f64 = 0.5,
    }
    /// Weight beta of the uncertainty in QU's argmax of Q~ + beta * u~ (no published value).
    qu_beta: f64 = 1.0,
    /// Normalisation of Q and of u over the candidates before QU adds them (ours: z-score; none = raw Q + beta u, which is argmax Q).
    qu_normalisation: Normalisation = Normalisation::ZScore,
    /// Model steps of value expansion, H (the paper: 2, after MBPO).
    horizon: usize = 2,
    /// Which model drives MVE's rollouts: random-member (one per step, the paper) or ensemble-mean.
    rollout_model: RolloutModel = RolloutModel::RandomMember,
    /// Sample MVE's model transitions from the member's Gaussian instead of its mean (Feinberg: mean).
    sample_transitions: bool = false,
    /// Stop value expansion at states the task's termination function marks terminal (MBPO, Feinberg).
    mask_termination: bool = true,
    /// MVE's TD-k: also fit the critics on the imagined pairs, mean over the H + 1 pairs (Feinberg; the paper describes only the real pairs' expanded targets, i.e. false; ours, true, chosen by the TD-k study of docs/results.md).
    mve_td_k: bool = true,
}

impl Config {
    /// The paper's training budget for `algo`: 2e6 steps model-free, 1.2e6 with MVE (section 5).
    pub fn paper_steps(algo: Algo) -> u64 {
        if algo.uses_value_expansion() {
            1_200_000
        } else {
            2_000_000
        }
    }

    /// The defaults with `preset` applied. The paper preset's step budget depends on the algo,
    /// which may come later (file or flag): [`Config::finish_preset`] sets it once all is known.
    pub fn with_preset(preset: Option<Preset>) -> Self {
        let mut config = Config::default();
        if let Some(Preset::Paper) = preset {
            config.candidates = 100;
            config.members = 5;
            config.horizon = 2;
            config.updates_per_step = 10;
            config.model_updates_per_step = 10;
        }
        config
    }

    /// The part of `preset` that depends on the final algo: with the paper preset and no explicit
    /// `steps`, the paper's budget for this algo.
    pub fn finish_preset(&mut self, preset: Option<Preset>, steps_given: bool) {
        if preset == Some(Preset::Paper) && !steps_given {
            self.steps = Self::paper_steps(self.algo);
        }
    }

    /// Parses a complete config (a saved `config.toml`): every key must be present and known.
    pub fn from_toml(text: &str, path: &str) -> Result<Self, ConfigError> {
        let config: Config = toml::from_str(text).map_err(|e| ConfigError::File {
            path: path.to_string(),
            message: one_line(&e.to_string()),
        })?;
        config.validate()?;
        Ok(config)
    }

    /// Overwrites the keys present in `text` (a partial TOML file); unknown keys are an error.
    pub fn merge_toml(&self, text: &str, path: &str) -> Result<Self, ConfigError> {
        let file_error = |message: String| ConfigError::File {
            path: path.to_string(),
            message,
        };
        let given: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| file_error(one_line(&e.to_string())))?;
        let mut merged = toml::Table::try_from(self).map_err(|e| file_error(e.to_string()))?;
        for (key, value) in given {
            if !merged.contains_key(&key) {
                return Err(file_error(format!("unknown key `{key}`")));
            }
            merged.insert(key, value);
        }
        merged
            .try_into()
            .map_err(|e: toml::de::Error| file_error(one_line(&e.to_string())))
    }

    /// The effective config as TOML, the way it is saved in a run directory.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("every Config field has a TOML representation")
    }

    /// Keys whose values differ between `self` and `other`, as `key: a -> b` lines.
    pub fn differences(&self, other: &Config) -> Vec<String> {
        let (a, b) = (toml::Table::try_from(self), toml::Table::try_from(other));
        let (Ok(a), Ok(b)) = (a, b) else {
            return vec!["(unrepresentable config)".into()];
        };
        a.iter()
            .filter(|(k, v)| b.get(*k) != Some(v))
            .map(|(k, v)| {
                format!(
                    "{k}: {v} -> {}",
                    b.get(k).map(|v| v.to_string()).unwrap_or_default()
                )
            })
            .collect()
    }

    /// Checks every value against its meaningful range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        fn check(
            ok: bool,
            key: &'static str,
            value: impl fmt::Display,
            expected: &'static str,
        ) -> Result<(), ConfigError> {
            if ok {
                Ok(())
            } else {
                Err(ConfigError::OutOfRange {
                    key,
                    value: value.to_string(),
                    expected,
                })
            }
        }
        let layers_ok = |l: &Layers| !l.0.is_empty() && l.0.iter().all(|&w| w > 0);
        check(!self.task.is_empty(), "task", "\"\"", "a task id")?;
        check(self.steps > 0, "steps", self.steps, "at least 1")?;
        check(
            layers_ok(&self.hidden),
            "hidden",
            format!("{:?}", self.hidden.0),
            "one or more positive widths",
        )?;
        check(
            self.learning_rate > 0.0 && self.learning_rate.is_finite(),
            "learning_rate",
            self.learning_rate,
            "> 0",
        )?;
        check(
            (0.0..1.0).contains(&self.gamma),
            "gamma",
            self.gamma,
            "in [0, 1)",
        )?;
        check(
            self.tau > 0.0 && self.tau <= 1.0,
            "tau",
            self.tau,
            "in (0, 1]",
        )?;
        check(
            self.batch_size > 0,
            "batch_size",
            self.batch_size,
            "at least 1",
        )?;
        check(
            self.buffer_size >= self.batch_size,
            "buffer_size",
            self.buffer_size,
            ">= batch_size",
        )?;
        check(
            self.learning_starts >= 1 || !self.algo.uses_model(),
            "learning_starts",
            self.learning_starts,
            "at least 1 for model-based algos (the normaliser needs data)",
        )?;
        check(
            self.updates_per_step > 0,
            "updates_per_step",
            self.updates_per_step,
            "at least 1",
        )?;
        check(
            self.initial_alpha > 0.0 && self.initial_alpha.is_finite(),
            "initial_alpha",
            self.initial_alpha,
            "> 0",
        )?;
        if let TargetEntropy::Value(v) = self.target_entropy {
            check(
                v.is_finite(),
                "target_entropy",
                v,
                "`auto` or a finite number",
            )?;
        }
        // exp(log std) must be a positive finite f32: beyond +-88 it is inf or 0.
        for (key, value) in [
            ("log_std_min", self.log_std_min),
            ("log_std_max", self.log_std_max),
        ] {
            check(
                (-88.0..=88.0).contains(&value),
                key,
                value,
                "finite, in [-88, 88] (exp of it must fit an f32)",
            )?;
        }
        check(
            self.log_std_min < self.log_std_max,
            "log_std_min",
            self.log_std_min,
            "< log_std_max",
        )?;
        check(
            self.eval_every > 0,
            "eval_every",
            self.eval_every,
            "at least 1",
        )?;
        check(
            self.eval_episodes > 0,
            "eval_episodes",
            self.eval_episodes,
            "at least 1",
        )?;
        check(
            self.checkpoint_every > 0,
            "checkpoint_every",
            self.checkpoint_every,
            "at least 1",
        )?;
        check(
            self.members >= 2,
            "members",
            self.members,
            "at least 2 (uncertainty is a variance across members)",
        )?;
        check(
            layers_ok(&self.model_hidden),
            "model_hidden",
            format!("{:?}", self.model_hidden.0),
            "one or more positive widths",
        )?;
        check(
            self.model_learning_rate > 0.0 && self.model_learning_rate.is_finite(),
            "model_learning_rate",
            self.model_learning_rate,
            "> 0",
        )?;
        check(
            self.model_batch_size > 0,
            "model_batch_size",
            self.model_batch_size,
            "at least 1",
        )?;
        check(
            self.model_updates_per_step > 0,
            "model_updates_per_step",
            self.model_updates_per_step,
            "at least 1",
        )?;
        check(
            self.normaliser_refresh_every > 0,
            "normaliser_refresh_every",
            self.normaliser_refresh_every,
            "at least 1",
        )?;
        self.validate_selection()?;
        check(self.qu_beta.is_finite(), "qu_beta", self.qu_beta, "finite")?;
        check(self.horizon >= 1, "horizon", self.horizon, "at least 1")?;
        Ok(())
    }
}

/// The selection parameters: `Config`'s keys in the core's types, validated by the core.
impl Config {
    /// The selection keys checked where the robot checks them ([`bex_core::SelectionParams::validate`]),
    /// after the conversion to its integer widths.
    pub fn validate_selection(&self) -> Result<(), ConfigError> {
        let out_of_range = |key, value: String, expected| ConfigError::OutOfRange {
            key,
            value,
            expected,
        };
        for (key, value) in [("candidates", self.candidates), ("draws", self.draws)] {
            if !(1..=usize::from(u16::MAX)).contains(&value) {
                return Err(out_of_range(key, value.to_string(), "in [1, 65535]"));
            }
        }
        self.selection_params().validate().map_err(|e| {
            let (key, value) = match e {
                bex_core::SelectError::Mix => ("mix", self.mix.to_string()),
                bex_core::SelectError::NoDraws => ("draws", self.draws.to_string()),
                bex_core::SelectError::NoCandidates => ("candidates", self.candidates.to_string()),
                _ => ("gibbs_temperature", self.gibbs_temperature.to_string()),
            };
            ConfigError::Selection {
                key,
                value,
                source: e,
            }
        })
    }

    /// Bounded exploration's selection parameters, as core-nostd (and the weights file) take them.
    pub fn selection_params(&self) -> bex_core::SelectionParams {
        bex_core::SelectionParams {
            candidates: self.candidates as u16,
            draws: self.draws as u16,
            temperature: self.gibbs_temperature as f32,
            normalisation: self.normalisation.into(),
            rule: self.selection.into(),
            mix: self.mix as f32,
            // The trainer draws by inverse CDF, as every committed run did; an exported file
            // says its own (`bex export --sampler`), the same distribution either way.
            sampler: bex_core::Sampler::InverseCdf,
        }
    }

    /// Sets the selection keys to `params` (widening each value exactly).
    pub fn set_selection_params(&mut self, params: bex_core::SelectionParams) {
        self.candidates = usize::from(params.candidates);
        self.draws = usize::from(params.draws);
        self.gibbs_temperature = f64::from(params.temperature);
        self.normalisation = params.normalisation.into();
        self.selection = params.rule.into();
        self.mix = f64::from(params.mix);
    }
}

impl SelectionArgs {
    /// `base` (a run's stored parameters) with every given flag applied, validated.
    pub fn over(
        &self,
        base: bex_core::SelectionParams,
    ) -> Result<bex_core::SelectionParams, ConfigError> {
        let mut config = Config::default();
        config.set_selection_params(base);
        self.clone().apply(&mut config);
        config.validate_selection()?;
        Ok(config.selection_params())
    }
}

/// The parts' own configs, from the one `Config`.
impl Config {
    /// The world-model ensemble's hyper-parameters (its regularisers keep their defaults).
    pub fn world_model(&self) -> crate::world_model::WorldModelConfig {
        use crate::world_model::{Head, WorldModelConfig};
        WorldModelConfig {
            members: self.members,
            hidden: self.model_hidden.0.clone(),
            head: if self.model_probabilistic {
                Head::Probabilistic
            } else {
                Head::Deterministic
            },
            lr: self.model_learning_rate,
            batch_size: self.model_batch_size,
            ..WorldModelConfig::default()
        }
    }

    /// QU's weight of the uncertainty.
    pub fn qu(&self) -> crate::exploration::QuConfig {
        crate::exploration::QuConfig {
            beta: self.qu_beta as f32,
            normalisation: self.qu_normalisation.into(),
        }
    }

    /// Value expansion's choices.
    pub fn mve(&self) -> crate::mve::MveConfig {
        crate::mve::MveConfig {
            horizon: self.horizon,
            rollout_model: match self.rollout_model {
                RolloutModel::RandomMember => crate::mve::RolloutModel::RandomMemberPerStep,
                RolloutModel::EnsembleMean => crate::mve::RolloutModel::EnsembleMean,
            },
            sample_transitions: self.sample_transitions,
            td_k: self.mve_td_k,
            mask_termination: self.mask_termination,
        }
    }
}

fn one_line(message: &str) -> String {
    message.split_whitespace().collect::<Vec<_>>().join(" ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_stable_baselines3_sac() {
        let c = Config::default();
        assert_eq!(c.hidden.0, vec![256, 256]);
        assert_eq!((c.learning_rate, c.gamma, c.tau), (3e-4, 0.99, 0.005));
        assert_eq!(
            (
                c.batch_size,
                c.buffer_size,
                c.learning_starts,
                c.updates_per_step
            ),
            (256, 1_000_000, 100, 1)
        );
        assert_eq!((c.initial_alpha, c.target_entropy.resolve(6)), (1.0, -6.0));
        assert_eq!((c.log_std_min, c.log_std_max), (-20.0, 2.0));
        assert_eq!((c.eval_every, c.eval_episodes), (10_000, 10));
        c.validate().unwrap();
    }

    #[test]
    fn paper_preset_updates_every_model_ten_times() {
        let c = Config::with_preset(Some(Preset::Paper));
        assert_eq!((c.updates_per_step, c.model_updates_per_step), (10, 10));
        assert_eq!((c.candidates, c.members, c.horizon), (100, 5, 2));
    }

    #[test]
    fn paper_preset_trains_the_papers_budget_unless_steps_are_given() {
        for (algo, steps) in [
            (Algo::Sac, 2_000_000),
            (Algo::SacBe, 2_000_000),
            (Algo::SacQu, 2_000_000),
            (Algo::SacMve, 1_200_000),
            (Algo::SacMveBe, 1_200_000),
            (Algo::SacMveQu, 1_200_000),
        ] {
            let mut c = Config {
                algo,
                ..Config::with_preset(Some(Preset::Paper))
            };
            c.finish_preset(Some(Preset::Paper), false);
            assert_eq!(c.steps, steps, "{algo}");
            let mut given = Config {
                algo,
                steps: 5_000,
                ..Config::with_preset(Some(Preset::Paper))
            };
            given.finish_preset(Some(Preset::Paper), true);
            assert_eq!(given.steps, 5_000);
        }
        let mut plain = Config::default();
        plain.finish_preset(None, false);
        assert_eq!(plain.steps, Config::default().steps);
    }

    #[test]
    fn saved_config_round_trips() {
        let c = Config {
            algo: Algo::SacMveBe,
            target_entropy: TargetEntropy::Value(-3.5),
            selection: Selection::Authors,
            ..Config::default()
        };
        let back = Config::from_toml(&c.to_toml(), "config.toml").unwrap();
        assert_eq!(back, c);
    }

    #[test]
    fn partial_file_overrides_only_its_keys() {
        let base = Config::with_preset(Some(Preset::Paper));
        let merged = base
            .merge_toml(
                "algo = \"sac-be\"\ngamma = 0.98\nhidden = [64, 64]\n",
                "f.toml",
            )
            .unwrap();
        assert_eq!(
            (merged.algo, merged.gamma, merged.hidden.0.clone()),
            (Algo::SacBe, 0.98, vec![64, 64])
        );
        assert_eq!(merged.updates_per_step, 10);
    }

    #[test]
    fn unknown_key_is_rejected_by_name() {
        let err = Config::default()
            .merge_toml("gama = 0.9\n", "f.toml")
            .unwrap_err();
        assert!(err.to_string().contains("unknown key `gama`"), "{err}");
        let err = Config::from_toml(
            &format!("{}gama = 0.9\n", Config::default().to_toml()),
            "c.toml",
        )
        .unwrap_err();
        assert!(err.to_string().contains("gama"), "{err}");
    }

    #[test]
    fn wrong_type_and_out_of_range_are_rejected() {
        assert!(
            Config::default()
                .merge_toml("batch_size = \"big\"\n", "f.toml")
                .is_err()
        );
        let c = Config {
            gamma: 1.0,
            ..Config::default()
        };
        assert!(matches!(
            c.validate(),
            Err(ConfigError::OutOfRange { key: "gamma", .. })
        ));
        let c = Config {
            buffer_size: 10,
            ..Config::default()
        };
        assert!(matches!(
            c.validate(),
            Err(ConfigError::OutOfRange {
                key: "buffer_size",
                ..
            })
        ));
    }

    #[test]
    fn selection_values_are_checked_by_the_core_and_named_by_key() {
        let c = Config {
            gibbs_temperature: 0.0,
            ..Config::default()
        };
        let message = c.validate().unwrap_err().to_string();
        assert!(message.starts_with("`gibbs_temperature` = 0:"), "{message}");
        let c = Config {
            candidates: 70_000,
            ..Config::default()
        };
        assert!(matches!(
            c.validate(),
            Err(ConfigError::OutOfRange {
                key: "candidates",
                ..
            })
        ));
    }

    #[test]
    fn selection_flags_override_stored_parameters_exactly() {
        let base = bex_core::SelectionParams {
            temperature: 0.3,
            ..bex_core::SelectionParams::default()
        };
        assert_eq!(SelectionArgs::default().over(base).unwrap(), base);
        let args = SelectionArgs {
            draws: Some(9),
            mix: Some(0.25),
            ..SelectionArgs::default()
        };
        let p = args.over(base).unwrap();
        assert_eq!((p.draws, p.mix, p.temperature), (9, 0.25, 0.3));
        let bad = SelectionArgs {
            mix: Some(2.0),
            ..SelectionArgs::default()
        };
        assert!(
            bad.over(base)
                .unwrap_err()
                .to_string()
                .contains("`mix` = 2")
        );
    }

    #[test]
    fn flags_parse_layers_and_entropy() {
        assert_eq!("64, 32".parse::<Layers>().unwrap().0, vec![64, 32]);
        assert!("64,x".parse::<Layers>().is_err());
        assert_eq!(
            "auto".parse::<TargetEntropy>().unwrap(),
            TargetEntropy::Auto
        );
        assert_eq!(
            "-2".parse::<TargetEntropy>().unwrap(),
            TargetEntropy::Value(-2.0)
        );
    }
}
