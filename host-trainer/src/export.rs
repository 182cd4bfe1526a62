//! Export: a trained run becomes one weights file for the robot.
//!
//! Owns the host side of deployment: gathering a run's float actor, its world-model ensemble and
//! their statistics into a [`ModelSpec`], choosing calibration and held-out states, the action
//! scale and bias from the task's bounds, the selection parameters (the run's, with overrides),
//! checking the result against the target's capacities, and measuring the quantised actor
//! against the float one on states the calibration never saw. The quantizer and the format live
//! in `bex_core`; this module must never encode weights itself, and it never writes a torn file
//! ([`write_atomic`]). Beside the weights file it hands over the float actor it was quantised from
//! ([`FloatPolicy`], the `.bexf` file), so the comparison needs no trainer.

use crate::config::{Config, Sampler, SelectionArgs};
use crate::tasks::TaskInfo;
use crate::world_model::ExportedEnsemble;
use bex_core::export::{
    ACTION_ERROR_TARGET, ActionError, BuildError, FloatActor, FloatPolicy, ModelSpec, QuantReport,
    SAME_CANDIDATE_TARGET, SPEARMAN_TARGET, SelectionFidelity, build, compare_actions,
    compare_selection,
};
use bex_core::weights::MAX_HIDDEN_LAYERS;
use bex_core::{HostController, Model, Rng, SelectionParams};
use serde::Serialize;
use std::fmt;
use std::path::{Path, PathBuf};

/// The one atomic write (temp file, fsync, rename, folder fsync), re-exported for bex's callers.
pub use bex_core::export::{float_policy_path, replace_atomic, write_atomic};

/// Held-out states at most (they are only measured on, so a thousand is plenty).
pub const MAX_HELD_OUT: usize = 1024;
/// Held-out states the bounded selection is measured on at most (each costs `N x M` float
/// ensemble passes).
pub const MAX_FIDELITY_STATES: usize = 256;
/// Fewest replay states an export accepts (calibrating on fewer says nothing about the robot).
pub const MIN_STATES: usize = 10;
/// Seed of the shuffle that splits replay states into calibration and held-out sets.
const SPLIT_SEED: u64 = 0x5EED_CA11;

/// Why a run could not be exported.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The run could not be loaded.
    #[error(transparent)]
    Run(#[from] crate::run::RunError),
    /// The run's task is unknown to this build.
    #[error(transparent)]
    Task(#[from] crate::tasks::TaskError),
    /// The run's world model could not be exported.
    #[error(transparent)]
    WorldModel(#[from] crate::world_model::WorldModelError),
    /// Too few states to calibrate on.
    #[error("only {got} states to calibrate on; an export needs at least {MIN_STATES}")]
    TooFewStates { got: usize },
    /// The calibration file could not be read or parsed.
    #[error("calibration file {}: {message}", path.display())]
    Calibration { path: PathBuf, message: String },
    /// A selection override is out of range.
    #[error(transparent)]
    Selection(#[from] crate::config::ConfigError),
    /// The quantizer refused the networks.
    #[error("cannot quantise the model: {0}")]
    Build(#[from] BuildError),
    /// The model does not fit the requested capacities or flash budget.
    #[error("the model does not fit the target: {0}")]
    Capacity(String),
    /// The output file could not be written.
    #[error("cannot write {}: {source}", path.display())]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// A target's const-generic capacities (`bex_core::Controller<'_, OBS, HIDDEN, MEMBERS,
/// CANDIDATES, ACTIONS>`) and flash budget; `None` fields are not checked.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Capacities {
    /// Largest observation dimension.
    pub obs: Option<usize>,
    /// Widest hidden layer.
    pub hidden: Option<usize>,
    /// Most ensemble members.
    pub members: Option<usize>,
    /// Most candidates N.
    pub candidates: Option<usize>,
    /// Largest action dimension.
    pub actions: Option<usize>,
    /// Largest file, bytes.
    pub bytes: Option<usize>,
}

impl Capacities {
    /// Every capacity the model exceeds, as one sentence; `Ok` when it fits.
    pub fn check(&self, model: &Model<'_>, file_bytes: usize) -> Result<(), String> {
        let candidates = if model.members() > 0 {
            usize::from(model.selection().candidates)
        } else {
            0
        };
        within(
            &[
                ("OBS", model.obs_dim(), self.obs),
                ("HIDDEN", model.max_hidden(), self.hidden),
                ("MEMBERS", model.members(), self.members),
                ("CANDIDATES", candidates, self.candidates),
                ("ACTIONS", model.action_dim(), self.actions),
                ("bytes", file_bytes, self.bytes),
            ],
            "the target holds",
        )
    }
}

/// Every `(what, need, limit)` whose need exceeds its limit (`None`: not checked), as one
/// sentence; `Ok` when all fit. The one comparison behind [`Capacities::check`] and
/// [`check_exportable`].
fn within(needs: &[(&str, usize, Option<usize>)], holder: &str) -> Result<(), String> {
    let over: Vec<String> = needs
        .iter()
        .filter_map(|&(what, need, limit)| match limit {
            Some(limit) if need > limit => Some(format!("{what} needs {need}, {holder} {limit}")),
            _ => None,
        })
        .collect();
    if over.is_empty() {
        Ok(())
    } else {
        Err(over.join("; "))
    }
}

/// Everything an export needs, however it was obtained (a run directory, or a test).
#[derive(Clone, Debug)]
pub struct Parts {
    /// Gymnasium id of the task.
    pub task: String,
    /// The trained actor.
    pub actor: FloatActor,
    /// The world model, `None` for an actor-only file.
    pub ensemble: Option<ExportedEnsemble>,
    /// Observations to calibrate on and measure with, `K x D` row-major (the replay buffer).
    pub states: Vec<f32>,
    /// The run's selection parameters (before overrides).
    pub selection: SelectionParams,
}

/// A written-to-memory weights file and what was measured about it.
#[derive(Clone, Debug, Serialize)]
pub struct Exported {
    /// The file's bytes.
    #[serde(skip)]
    pub bytes: Vec<u8>,
    /// The float actor it was quantised from, for `firmware-sim --compare` (the `.bexf` file).
    #[serde(skip)]
    pub float_policy: FloatPolicy,
    /// The task stored.
    pub task: String,
    /// File size, bytes.
    pub file_bytes: usize,
    /// Observation dimension.
    pub obs_dim: usize,
    /// Action dimension.
    pub action_dim: usize,
    /// Actor hidden widths.
    pub actor_hidden: Vec<usize>,
    /// Ensemble members (0: actor only).
    pub members: usize,
    /// Each member's hidden widths.
    pub ensemble_hidden: Vec<usize>,
    /// Selection parameters stored.
    pub selection: SelectionParams,
    /// Per-layer and action error on the calibration states (from the quantizer).
    pub calibration: QuantReport,
    /// Quantised vs float deterministic action on states the calibration did not see.
    pub held_out: ActionError,
    /// Int8 vs float bounded selection on held-out states, same draws (`None`: actor only).
    pub selection_fidelity: Option<SelectionFidelity>,
}

impl Exported {
    /// One sentence per measured number that misses its target (the robot would act or explore
    /// differently from the trained policy); empty when the file is as faithful as float.
    pub fn warnings(&self) -> Vec<String> {
        let mut warnings = Vec::new();
        let error = self.held_out.action_max_range_fraction;
        if error > ACTION_ERROR_TARGET {
            warnings.push(format!(
                "the int8 action is up to {:.1} % of the action range from the float one on held-out states (target < {:.0} %)",
                100.0 * error,
                100.0 * ACTION_ERROR_TARGET
            ));
        }
        if let Some(f) = &self.selection_fidelity {
            if f.spearman_median < SPEARMAN_TARGET {
                warnings.push(format!(
                    "int8 uncertainty ranks the candidates unlike float: median Spearman {:.3} (target >= {SPEARMAN_TARGET})",
                    f.spearman_median
                ));
            }
            if f.same_candidate < SAME_CANDIDATE_TARGET {
                warnings.push(format!(
                    "int8 bounded selection executes the float rule's candidate on only {:.1} % of held-out states (target >= {:.0} %)",
                    100.0 * f.same_candidate,
                    100.0 * SAME_CANDIDATE_TARGET
                ));
            }
        }
        warnings
    }
}

/// Options of one export.
#[derive(Clone, Debug, Default)]
pub struct ExportOptions {
    /// Calibrate on these `K x D` observations instead of the replay states (which then serve
    /// only as held-out states).
    pub calibration: Option<Vec<f32>>,
    /// Leave the ensemble out (deterministic deployment, `Mode::Mean` only).
    pub actor_only: bool,
    /// Overrides of the run's selection parameters (the flags `bex train` takes too).
    pub selection: SelectionArgs,
    /// How the file's controller draws (the default, Gumbel, follows the float twin; the run's
    /// inverse CDF draws the same distribution).
    pub sampler: Sampler,
    /// The target's capacities to check.
    pub capacities: Capacities,
}

/// Whether a run of `config` on the task `info` will export: its networks within the weights
/// format ([`MAX_HIDDEN_LAYERS`], and widths, members and candidates within the host controller
/// `bex export` measures every file on, [`HostController`]'s `CAPACITIES`). `Err` names every limit
/// the run exceeds; `bex train` says so at start.
pub fn check_exportable(config: &Config, info: &TaskInfo) -> Result<(), String> {
    let cap = HostController::CAPACITIES;
    let widest = |layers: &[usize]| layers.iter().copied().max().unwrap_or(0);
    let mut needs = vec![
        ("OBS (observation values)", info.obs_dim, cap.obs),
        ("ACTIONS (action values)", info.action_dim, cap.actions),
        (
            "HIDDEN (the actor's widest layer)",
            widest(&config.hidden.0),
            cap.hidden,
        ),
        (
            "the actor's hidden layers",
            config.hidden.0.len(),
            MAX_HIDDEN_LAYERS,
        ),
    ];
    if config.algo.uses_model() {
        needs.extend([
            ("MEMBERS (`members`)", config.members, cap.members),
            (
                "CANDIDATES (`candidates`)",
                config.candidates,
                cap.candidates,
            ),
            (
                "HIDDEN (a world model's widest layer)",
                widest(&config.model_hidden.0),
                cap.hidden,
            ),
            (
                "a world model's hidden layers",
                config.model_hidden.0.len(),
                MAX_HIDDEN_LAYERS,
            ),
        ]);
    }
    let needs: Vec<_> = needs
        .into_iter()
        .map(|(what, need, limit)| (what, need, Some(limit)))
        .collect();
    within(&needs, "at most")
}

/// The parts of the run in `dir` (its latest checkpoint, or `checkpoint`): the actor, the
/// replay buffer's observations, the run's selection parameters and, unless `actor_only` or the
/// run trained no world model, the ensemble with its normalisers.
pub fn parts_from_run(
    dir: &Path,
    checkpoint: Option<&Path>,
    actor_only: bool,
) -> Result<Parts, ExportError> {
    let run = crate::run::load_run(dir, checkpoint)?;
    let ensemble = match (&run.ensemble, actor_only) {
        (Some(ensemble), false) => Some(ensemble.export()?),
        _ => None,
    };
    Ok(Parts {
        task: run.task_id.clone(),
        actor: run.actor.export(),
        ensemble,
        states: crate::nn::to_vec(&run.states),
        selection: run.config.selection_params(),
    })
}

/// Quantises `parts` into a weights file and measures it.
pub fn export(parts: &Parts, options: &ExportOptions) -> Result<Exported, ExportError> {
    let task = crate::tasks::make(&parts.task)?;
    let info = task.info();
    let (d, a) = (info.obs_dim, info.action_dim);
    let states = parts.states.len() / d.max(1);
    if states < MIN_STATES {
        return Err(ExportError::TooFewStates { got: states });
    }
    let (calibration, held_out) = match &options.calibration {
        Some(rows) => (rows.clone(), sample_rows(&parts.states, d, MAX_HELD_OUT)),
        None => split(&parts.states, d),
    };
    let actions = crate::eval::action_map(info);
    let ensemble = if options.actor_only {
        None
    } else {
        parts.ensemble.as_ref()
    };
    let (bytes, report, selection) = build_file(parts, info, &calibration, options, true)?;
    let model =
        Model::from_bytes(&bytes).map_err(|e| ExportError::Build(BuildError::ReadBack(e)))?;
    let cannot_run = |e| ExportError::Capacity(format!("the host controller cannot run it: {e}"));
    let selection_fidelity = match ensemble {
        Some(e) => {
            let rows = (held_out.len() / d).min(MAX_FIDELITY_STATES);
            let states = &held_out[..rows * d];
            Some(compare_selection(&model, &parts.actor, &e.ensemble, states).map_err(cannot_run)?)
        }
        None => None,
    };
    let held_out =
        compare_actions(&model, &parts.actor, &actions, &held_out).map_err(cannot_run)?;
    let (actor_hidden, members, ensemble_hidden) = (
        model.actor_hidden().collect(),
        model.members(),
        model.ensemble_hidden().collect(),
    );
    // The view borrows the bytes, which move into the result.
    drop(model);
    Ok(Exported {
        task: info.id.to_string(),
        file_bytes: bytes.len(),
        obs_dim: d,
        action_dim: a,
        actor_hidden,
        members,
        ensemble_hidden,
        selection,
        calibration: report.expect("a measured build has its report"),
        held_out,
        selection_fidelity,
        bytes,
        float_policy: FloatPolicy {
            task: info.id.to_string(),
            actor: parts.actor.clone(),
            actions,
        },
    })
}

/// Quantises `parts` into a weights file calibrated on `calibration` (`K x D`), checked against
/// `options.capacities`: the file [`export`] writes, without its measurements (a trainer's
/// pushes to a controller in its loop take this path). Returns the file and the selection
/// parameters stored.
pub fn quantise(
    parts: &Parts,
    calibration: &[f32],
    options: &ExportOptions,
) -> Result<(Vec<u8>, SelectionParams), ExportError> {
    let task = crate::tasks::make(&parts.task)?;
    let (bytes, _, selection) = build_file(parts, task.info(), calibration, options, false)?;
    Ok((bytes, selection))
}

/// `measured`: with the per-layer quantisation report (`bex export` prints it; a push needs
/// only the bytes, which are the same).
fn build_file(
    parts: &Parts,
    info: &TaskInfo,
    calibration: &[f32],
    options: &ExportOptions,
    measured: bool,
) -> Result<(Vec<u8>, Option<QuantReport>, SelectionParams), ExportError> {
    let (d, a) = (info.obs_dim, info.action_dim);
    let actions = crate::eval::action_map(info);
    let ensemble = if options.actor_only {
        None
    } else {
        parts.ensemble.as_ref()
    };
    // An actor-only file still stores statistics (the format has them); the replay states' own
    // z-score is the honest value, and zero/one deltas say "no model".
    let (obs_mean, obs_std) = match ensemble {
        Some(e) => (e.obs_mean.clone(), e.obs_std.clone()),
        None => zscore(&parts.states, d),
    };
    let (delta_mean, delta_std) = match ensemble {
        Some(e) => (e.delta_mean.clone(), e.delta_std.clone()),
        None => (vec![0.0; d], vec![1.0; d]),
    };
    let selection = SelectionParams {
        sampler: options.sampler.into(),
        ..options.selection.over(parts.selection)?
    };
    let spec = ModelSpec {
        task: info.id,
        obs_dim: d,
        action_dim: a,
        actor: &parts.actor,
        ensemble: ensemble.map(|e| &e.ensemble),
        obs_mean: &obs_mean,
        obs_std: &obs_std,
        delta_mean: &delta_mean,
        delta_std: &delta_std,
        action_scale: &actions.scale,
        action_bias: &actions.bias,
        selection,
        calibration,
    };
    let (bytes, report) = if measured {
        let built = build(&spec)?;
        (built.bytes, Some(built.report))
    } else {
        (bex_core::export::build_unmeasured(&spec)?, None)
    };
    let model =
        Model::from_bytes(&bytes).map_err(|e| ExportError::Build(BuildError::ReadBack(e)))?;
    options
        .capacities
        .check(&model, bytes.len())
        .map_err(ExportError::Capacity)?;
    drop(model);
    Ok((bytes, report, selection))
}

/// Shuffles the rows of `states` (deterministically) into calibration and held-out sets: a
/// fifth, at most [`MAX_HELD_OUT`] rows, is held out.
fn split(states: &[f32], d: usize) -> (Vec<f32>, Vec<f32>) {
    let rows = shuffled_rows(states.len() / d);
    let held = (rows.len() / 5).clamp(1, MAX_HELD_OUT);
    let gather = |idx: &[usize]| {
        idx.iter()
            .flat_map(|&r| states[r * d..(r + 1) * d].iter().copied())
            .collect()
    };
    (gather(&rows[held..]), gather(&rows[..held]))
}

/// Up to `max` rows of `states`, chosen by the same deterministic shuffle.
fn sample_rows(states: &[f32], d: usize, max: usize) -> Vec<f32> {
    let rows = shuffled_rows(states.len() / d);
    rows.iter()
        .take(max)
        .flat_map(|&r| states[r * d..(r + 1) * d].iter().copied())
        .collect()
}

fn shuffled_rows(n: usize) -> Vec<usize> {
    let mut rng = Rng::new(SPLIT_SEED);
    let mut rows: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        let j = rng.below(u32::try_from(i + 1).unwrap_or(u32::MAX)) as usize;
        rows.swap(i, j);
    }
    rows
}

/// Per-dimension mean and standard deviation (a constant dimension gets std 1).
fn zscore(states: &[f32], d: usize) -> (Vec<f32>, Vec<f32>) {
    let n = (states.len() / d).max(1) as f64;
    let mut mean = vec![0.0f64; d];
    let mut sq = vec![0.0f64; d];
    for row in states.chunks_exact(d) {
        for ((m, s), &x) in mean.iter_mut().zip(&mut sq).zip(row) {
            *m += f64::from(x);
            *s += f64::from(x) * f64::from(x);
        }
    }
    let mean: Vec<f64> = mean.iter().map(|m| m / n).collect();
    let std = sq.iter().zip(&mean).map(|(s, m)| {
        let var = (s / n - m * m).max(0.0);
        if var.sqrt() < 1e-6 {
            1.0
        } else {
            var.sqrt() as f32
        }
    });
    (mean.iter().map(|&m| m as f32).collect(), std.collect())
}

/// Reads a calibration file: one observation per line, `obs_dim` comma-separated numbers;
/// blank lines and lines starting with `#` are skipped.
pub fn read_calibration(path: &Path, obs_dim: usize) -> Result<Vec<f32>, ExportError> {
    let fail = |message: String| ExportError::Calibration {
        path: path.to_path_buf(),
        message,
    };
    let text = crate::preflight::read_text_bounded(path, crate::preflight::MAX_TEXT_INPUT)
        .map_err(|e| fail(e.to_string()))?;
    let mut rows = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let values: Vec<f32> = line
            .split(',')
            .map(|v| {
                v.trim()
                    .parse::<f32>()
                    .map_err(|e| fail(format!("line {}: {v:?}: {e}", i + 1)))
            })
            .collect::<Result<_, _>>()?;
        if values.len() != obs_dim {
            return Err(fail(format!(
                "line {} has {} values, the task's observations have {obs_dim}",
                i + 1,
                values.len()
            )));
        }
        if let Some(v) = values.iter().find(|v| !v.is_finite()) {
            return Err(fail(format!(
                "line {} holds a non-finite value ({v})",
                i + 1
            )));
        }
        rows.extend(values);
    }
    if rows.is_empty() {
        return Err(fail("holds no observations".into()));
    }
    Ok(rows)
}

/// How the command line spells `value`.
fn flag_value(value: impl clap::ValueEnum) -> String {
    value
        .to_possible_value()
        .map(|v| v.get_name().to_owned())
        .unwrap_or_default()
}

impl fmt::Display for Exported {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let widths = |w: &[usize]| {
            w.iter()
                .map(ToString::to_string)
                .collect::<Vec<_>>()
                .join("-")
        };
        writeln!(
            f,
            "{}: {} bytes, obs {} -> actions {}, actor {}",
            self.task,
            self.file_bytes,
            self.obs_dim,
            self.action_dim,
            widths(&self.actor_hidden)
        )?;
        if self.members > 0 {
            let s = &self.selection;
            writeln!(
                f,
                "ensemble {} x {}; selection N = {}, S = {}, T = {}, {} normalisation, {} rule",
                self.members,
                widths(&self.ensemble_hidden),
                s.candidates,
                s.draws,
                s.temperature,
                flag_value(crate::config::Normalisation::from(s.normalisation)),
                flag_value(crate::config::Selection::from(s.rule)),
            )?;
        } else {
            writeln!(f, "actor only (Mode::Mean)")?;
        }
        writeln!(f)?;
        writeln!(f, "{}", self.calibration)?;
        let h = &self.held_out;
        write!(
            f,
            "action (env units): max |err| {:.5} ({:.2} % of the range), rms {:.5}, over {} held-out states",
            h.action_max_abs_error,
            100.0 * h.action_max_range_fraction,
            h.action_rms_error,
            h.samples
        )?;
        if let Some(s) = &self.selection_fidelity {
            write!(
                f,
                "\nbounded selection, int8 vs float on the same draws, {} held-out states x {} candidates:\
                 \n  ensemble u on the same candidates: Spearman median {:.3} (10th percentile {:.3}); \
                 same candidate with the float ensemble {:.1} %\
                 \n  whole tick (float actor, ensemble and rule): same candidate {:.1} % (standard error {:.1} points), \
                 Spearman median {:.3}\
                 \n  overlap of the executed candidate's distributions under the rule (int8 u vs float u): {:.1} %",
                s.states,
                s.candidates,
                s.spearman_median,
                s.spearman_p10,
                100.0 * s.same_candidate_ensemble,
                100.0 * s.same_candidate,
                100.0 * rate_standard_error(s.same_candidate, s.states),
                s.spearman_pipeline_median,
                100.0 * s.overlap,
            )?;
        }
        Ok(())
    }
}

/// The binomial standard error `sqrt(p (1 - p) / n)` of a rate `p` measured on `n` states: how
/// far apart two exports' same-candidate rates must be to mean anything (2.5 points at 80 % on
/// 256 states).
fn rate_standard_error(p: f32, n: usize) -> f32 {
    (p * (1.0 - p) / n.max(1) as f32).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use bex_core::export::{FloatActor, FloatEnsemble};

    #[test]
    fn a_rates_standard_error_is_binomial() {
        assert!((rate_standard_error(0.8, 256) - 0.025).abs() < 1e-6);
        assert_eq!(rate_standard_error(1.0, 256), 0.0);
        assert_eq!(rate_standard_error(0.5, 0), 0.5);
    }

    const TASK: &str = "InvertedPendulum-v4";

    fn parts(states: usize) -> Parts {
        let mut rng = Rng::new(3);
        let actor = FloatActor::random(4, &[32, 32], 1, &mut rng);
        let ensemble = FloatEnsemble::random(3, 4, &[16, 16], 1, &mut rng);
        Parts {
            task: TASK.into(),
            actor,
            ensemble: Some(ExportedEnsemble {
                ensemble,
                obs_mean: vec![0.0; 4],
                obs_std: vec![1.0; 4],
                delta_mean: vec![0.0; 4],
                delta_std: vec![1.0; 4],
            }),
            states: (0..states * 4).map(|_| 0.3 * rng.normal()).collect(),
            selection: SelectionParams {
                candidates: 16,
                ..SelectionParams::default()
            },
        }
    }

    #[test]
    fn exported_file_reads_back_with_the_tasks_bounds_and_overrides() {
        let options = ExportOptions {
            selection: SelectionArgs {
                draws: Some(9),
                ..SelectionArgs::default()
            },
            ..ExportOptions::default()
        };
        let exported = export(&parts(200), &options).unwrap();
        let model = Model::from_bytes(&exported.bytes).unwrap();
        assert_eq!(
            (
                model.task(),
                model.obs_dim(),
                model.action_dim(),
                model.members()
            ),
            (TASK, 4, 1, 3)
        );
        // InvertedPendulum's actuator range is [-3, 3].
        assert_eq!(model.action_scale().get(0), Some(3.0));
        assert_eq!(model.action_bias().get(0), Some(0.0));
        assert_eq!(
            (model.selection().candidates, model.selection().draws),
            (16, 9)
        );
        assert_eq!(exported.held_out.samples, 40);
        // Int8 on a random 32-32 actor: far below the action range of 6.
        assert!(
            exported.held_out.action_max_abs_error < 0.1,
            "{}",
            exported.held_out.action_max_abs_error
        );
        // An int8 copy of its own random networks selects as float does, and says nothing.
        let fidelity = exported.selection_fidelity.unwrap();
        assert_eq!((fidelity.states, fidelity.candidates), (40, 16));
        assert!(fidelity.meets_targets(), "{fidelity:?}");
        assert_eq!(exported.warnings(), Vec::<String>::new());
        let shown = exported.to_string();
        assert!(shown.contains("same candidate"), "{shown}");
        assert!(
            shown.contains(&format!(
                "(int8 u vs float u): {:.1} %",
                100.0 * fidelity.overlap
            )),
            "{shown}"
        );
    }

    #[test]
    fn a_file_less_faithful_than_float_is_named_in_warnings() {
        let mut exported = export(&parts(60), &ExportOptions::default()).unwrap();
        exported.held_out.action_max_range_fraction = 0.075;
        if let Some(f) = exported.selection_fidelity.as_mut() {
            (f.spearman_median, f.same_candidate) = (0.5, 0.6);
        }
        let warnings = exported.warnings().join("\n");
        for expected in [
            "7.5 % of the action range",
            "median Spearman 0.500",
            "only 60.0 %",
        ] {
            assert!(warnings.contains(expected), "{warnings}");
        }
    }

    #[test]
    fn the_float_policy_is_the_actor_with_the_files_action_map() {
        let parts = parts(100);
        let exported = export(&parts, &ExportOptions::default()).unwrap();
        let model = Model::from_bytes(&exported.bytes).unwrap();
        let policy = FloatPolicy::from_bytes(&exported.float_policy.to_bytes()).unwrap();
        assert_eq!((policy.task.as_str(), &policy.actor), (TASK, &parts.actor));
        assert_eq!(
            policy.actions,
            bex_core::export::ActionMap::of_model(&model)
        );
    }

    #[test]
    fn actor_only_export_has_no_ensemble() {
        let options = ExportOptions {
            actor_only: true,
            ..ExportOptions::default()
        };
        let exported = export(&parts(50), &options).unwrap();
        assert_eq!(Model::from_bytes(&exported.bytes).unwrap().members(), 0);
        assert_eq!(exported.selection_fidelity, None);
        assert!(
            exported.bytes.len()
                < export(&parts(50), &ExportOptions::default())
                    .unwrap()
                    .bytes
                    .len()
        );
    }

    #[test]
    fn exceeded_capacities_are_named() {
        let options = ExportOptions {
            capacities: Capacities {
                hidden: Some(16),
                bytes: Some(100),
                ..Capacities::default()
            },
            ..ExportOptions::default()
        };
        let message = export(&parts(50), &options).unwrap_err().to_string();
        assert!(
            message.contains("HIDDEN needs 32, the target holds 16")
                && message.contains("bytes needs"),
            "{message}"
        );
    }

    #[test]
    fn the_default_run_exports_and_256_candidates_do_not() {
        let info = crate::tasks::make("Hopper-v4").unwrap().info().clone();
        let config = Config {
            algo: crate::config::Algo::SacBe,
            ..Config::default()
        };
        check_exportable(&config, &info).unwrap();
        let config = Config {
            candidates: 256,
            model_hidden: crate::config::Layers(vec![512; 7]),
            ..config
        };
        let why = check_exportable(&config, &info).unwrap_err();
        assert!(
            why.contains("CANDIDATES (`candidates`) needs 256, at most 128"),
            "{why}"
        );
        assert!(
            why.contains("a world model's hidden layers needs 7, at most 6"),
            "{why}"
        );
        assert!(
            why.contains("HIDDEN (a world model's widest layer) needs 512, at most 256"),
            "{why}"
        );
        // Plain SAC exports the actor only: candidates do not matter.
        let sac = Config {
            algo: crate::config::Algo::Sac,
            ..config
        };
        check_exportable(&sac, &info).unwrap();
    }

    #[test]
    fn too_few_states_are_refused() {
        assert!(matches!(
            export(&parts(3), &ExportOptions::default()),
            Err(ExportError::TooFewStates { got: 3 })
        ));
    }

    #[test]
    fn calibration_file_with_a_short_row_is_rejected_with_its_line() {
        let path = std::env::temp_dir().join(format!("bex-calibration-{}.csv", std::process::id()));
        std::fs::write(&path, "# obs\n0.1, 0.2, 0.3, 0.4\n\n0.5, 0.6, 0.7\n").unwrap();
        let message = read_calibration(&path, 4).unwrap_err().to_string();
        std::fs::remove_file(&path).unwrap();
        assert!(message.contains("line 4 has 3 values"), "{message}");
    }

    #[test]
    fn split_holds_out_a_fifth_and_keeps_every_row_once() {
        let states: Vec<f32> = (0..100).map(|i| i as f32).collect();
        let (calibration, held_out) = split(&states, 2);
        assert_eq!((calibration.len(), held_out.len()), (80, 20));
        let mut all: Vec<f32> = calibration.iter().chain(&held_out).copied().collect();
        all.sort_by(f32::total_cmp);
        assert_eq!(all, states);
    }
}
