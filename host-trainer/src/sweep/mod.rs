//! Sweeps: a study file expanded into runs, taken to finished results on this machine's cores
//! ([`pool`]) or as a Slurm job array ([`slurm`]), with progress read back from the run markers
//! ([`status`]).
//!
//! A study is a grid (tasks × algos × seeds × any config key given as a list) over a base config.
//! Each grid point is one ordinary run directory (`run` module): the sweep never trains in its own
//! process and never keeps state of its own; `config.toml`, the checkpoints, `LOCK`, `DONE` and the
//! sweep's `FAILED` marker are the truth, so a pool killed mid-study, a requeued array task or a
//! resubmitted array all continue where the runs stopped.
//!
//! ```toml
//! runs_dir = "runs/table1"   # relative to the study file's folder (default "runs")
//! threads = 1                # torch threads per run (default 1)
//! preset = "paper"           # optional, as `bex train --preset` (each algo gets the paper's
//!                            # steps unless `steps` is given)
//!
//! [base]                     # any config keys, for every run
//! eval_episodes = 10
//!
//! [grid]                     # a list is swept; the runs are the product of the lists
//! task = ["Hopper-v4", "Swimmer-v4"]
//! algo = ["sac", "sac-be"]
//! seed = [0, 1, 2]
//! draws = [1, 5]             # any config key (a list-valued key takes a list of lists)
//! ```
//!
//! The controller in the loop (`bex train --explorer`) is set by the keys of `explorer.toml`
//! beside the config keys, in `[base]` or a grid: `explorer = ["float", "pil"]` trains each point
//! both ways (the names end `-explorer=float` / `-explorer=pil`), and `push_every`,
//! `check_every`, `deadline_us`, `on_deadline_miss`, `mcu_mhz`, `baud` and `timeout_ms` tune the
//! controller runs (the float explorer ignores them). The sweep writes each controller run's
//! `explorer.toml` with its `config.toml`, so its `bex train --resume` explores as the study says.
//!
//! `[[grid]]` (several blocks) is the union of their products; a non-list value in a block is a
//! fixed setting of that block only (e.g. a `horizon` for the MVE methods alone). Run names are
//! `<task>-<algo>-s<seed>` (as `bex train` names a run) followed by `-<key>=<value>` for every other
//! swept key, in key order, so a name says what differs and does not depend on the file's layout.
//!
//! This module owns the study format and the preparation of its run directories; it never trains.
use std::collections::{BTreeMap, HashMap};
use std::fs;
use std::path::{Path, PathBuf};

use crate::config::{Config, Exploration, Preset};
use crate::robot::{RobotSpec, SPEC_KEYS};
use crate::run::{RunDir, RunError};

pub mod pool;
pub mod slurm;
pub mod status;

/// The marker a sweep writes into a run directory when its `bex train` failed for good; removed
/// when the run is started again. It holds the exit status and where to look.
pub const FAILED: &str = "FAILED";
/// The run's `bex train` output, appended by every attempt (pool and Slurm alike).
pub const LOG: &str = "train.log";

/// What is wrong with a study, one message each.
#[derive(Debug, thiserror::Error)]
pub enum StudyError {
    #[error("cannot read study file {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("study file {path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error(
        "study file {path}: {} grid points share a run name, so their runs would collide (make the lists' values distinct): {}",
        names.len(), names.join(", ")
    )]
    Collision { path: PathBuf, names: Vec<String> },
    #[error(
        "runs folder {runs_dir} already holds runs that differ from the study under the same names; nothing was changed (move them away, or change the study or its runs_dir):\n{}",
        details.join("\n")
    )]
    Mismatch {
        runs_dir: PathBuf,
        details: Vec<String>,
    },
    #[error(transparent)]
    Run(#[from] RunError),
}

/// One grid point: a run's name, its full config and its directory.
#[derive(Clone, Debug, PartialEq)]
pub struct PlannedRun {
    pub name: String,
    pub config: Config,
    pub dir: PathBuf,
    /// `key=value` of every swept key apart from task, algo and seed (what the name appends).
    pub variant: Vec<String>,
    /// The controller in the loop (`None`: the float explorer), saved as the run's `explorer.toml`.
    pub robot: Option<RobotSpec>,
}

/// A study file, expanded.
#[derive(Clone, Debug)]
pub struct Study {
    /// The study file.
    pub path: PathBuf,
    /// The file's stem: the Slurm job name and the sbatch script's name.
    pub name: String,
    /// Absolute folder of the run directories.
    pub runs_dir: PathBuf,
    /// Torch threads per run (`bex train --threads`).
    pub threads: usize,
    /// Every run, in the grid's order (the Slurm array index is the position here).
    pub runs: Vec<PlannedRun>,
}

const TOP_KEYS: [&str; 5] = ["runs_dir", "threads", "preset", "base", "grid"];
/// Swept keys that the run name always starts with, in this order.
const NAME_KEYS: [&str; 3] = ["task", "algo", "seed"];

impl Study {
    /// Reads and expands a study file; every problem is reported before anything is written.
    pub fn load(path: &Path) -> Result<Self, StudyError> {
        let text = fs::read_to_string(path).map_err(|source| StudyError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Expands the study `text`, read from `path` (relative paths are taken from its folder).
    pub fn parse(text: &str, path: &Path) -> Result<Self, StudyError> {
        let invalid = |message: String| StudyError::Invalid {
            path: path.to_path_buf(),
            message,
        };
        let table: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| invalid(one_line(&e.to_string())))?;
        if let Some(key) = table.keys().find(|k| !TOP_KEYS.contains(&k.as_str())) {
            return Err(invalid(format!(
                "unknown key `{key}` (a study has {}; config keys go in [base] or [grid])",
                TOP_KEYS.join(", ")
            )));
        }
        let folder = std::path::absolute(path)
            .ok()
            .and_then(|p| p.parent().map(Path::to_path_buf))
            .unwrap_or_default();
        let runs_dir = match table.get("runs_dir") {
            None => folder.join("runs"),
            Some(toml::Value::String(dir)) if !dir.is_empty() => {
                lexically_normal(&folder.join(dir))
            }
            Some(other) => {
                return Err(invalid(format!(
                    "`runs_dir` = {other} is not a folder name"
                )));
            }
        };
        let threads = match table.get("threads") {
            None => 1,
            Some(toml::Value::Integer(n)) if *n >= 1 => *n as usize,
            Some(other) => {
                return Err(invalid(format!(
                    "`threads` = {other}: expected an integer >= 1"
                )));
            }
        };
        let preset = match table.get("preset") {
            None => None,
            Some(toml::Value::String(p)) if p == "paper" => Some(Preset::Paper),
            Some(other) => {
                return Err(invalid(format!(
                    "`preset` = {other}: the only preset is \"paper\""
                )));
            }
        };
        let label = |section: &str| format!("{} [{section}]", path.display());
        let config_error = |e: crate::config::ConfigError| invalid(e.to_string());
        let mut base = Config::with_preset(preset);
        let base_steps = table
            .get("base")
            .and_then(|b| b.as_table())
            .is_some_and(|b| b.contains_key("steps"));
        // The controller's keys (explorer.toml's) apart from the config's.
        let mut base_explorer = toml::Table::new();
        match table.get("base") {
            None => {}
            Some(toml::Value::Table(keys)) => {
                let (explorer, config): (toml::Table, toml::Table) = keys
                    .clone()
                    .into_iter()
                    .partition(|(key, _)| SPEC_KEYS.contains(&key.as_str()));
                base_explorer = explorer;
                base = base
                    .merge_toml(
                        &toml::to_string(&config).unwrap_or_default(),
                        &label("base"),
                    )
                    .map_err(config_error)?;
            }
            Some(_) => return Err(invalid("`base` must be a table ([base])".into())),
        }
        let blocks: Vec<&toml::Table> = match table.get("grid") {
            None => Vec::new(),
            Some(toml::Value::Table(block)) => vec![block],
            Some(toml::Value::Array(blocks)) => blocks
                .iter()
                .map(|b| b.as_table())
                .collect::<Option<_>>()
                .ok_or_else(|| invalid("every [[grid]] entry must be a table".into()))?,
            Some(_) => {
                return Err(invalid(
                    "`grid` must be a table ([grid] or [[grid]])".into(),
                ));
            }
        };
        if blocks.is_empty() {
            return Err(invalid(
                "empty grid: the study has no [grid] (give at least one key a list of values, e.g. seed = [0, 1, 2])".into(),
            ));
        }
        let known = toml::Table::try_from(Config::default()).expect("Config is a TOML table");
        let mut runs = Vec::new();
        for (b, block) in blocks.iter().enumerate() {
            let section = if blocks.len() == 1 {
                "grid".to_string()
            } else {
                format!("grid {}", b + 1)
            };
            let mut fixed = toml::Table::new();
            let mut fixed_explorer = base_explorer.clone();
            let mut swept: Vec<(&str, &Vec<toml::Value>)> = Vec::new();
            for (key, value) in block.iter() {
                let for_explorer = SPEC_KEYS.contains(&key.as_str());
                if !known.contains_key(key) && !for_explorer {
                    return Err(invalid(format!("[{section}]: unknown config key `{key}`")));
                }
                match value {
                    toml::Value::Array(values) if values.is_empty() => {
                        return Err(invalid(format!(
                            "[{section}]: `{key}` = [] sweeps no value (an empty grid)"
                        )));
                    }
                    toml::Value::Array(values) => swept.push((key.as_str(), values)),
                    other if for_explorer => {
                        fixed_explorer.insert(key.clone(), other.clone());
                    }
                    other => {
                        fixed.insert(key.clone(), other.clone());
                    }
                }
            }
            if swept.is_empty() {
                return Err(invalid(format!(
                    "[{section}] sweeps nothing (an empty grid): give at least one key a list of values"
                )));
            }
            // task, algo, seed first (outermost), then the other keys in name order.
            swept.sort_by_key(|(key, _)| {
                (
                    NAME_KEYS
                        .iter()
                        .position(|k| k == key)
                        .unwrap_or(NAME_KEYS.len()),
                    key.to_string(),
                )
            });
            let steps_given = base_steps || fixed.contains_key("steps");
            let block_base = if fixed.is_empty() {
                base.clone()
            } else {
                base.merge_toml(
                    &toml::to_string(&fixed).unwrap_or_default(),
                    &label(&section),
                )
                .map_err(config_error)?
            };
            for point in product(&swept) {
                let mut keys = toml::Table::new();
                let mut explorer = fixed_explorer.clone();
                for (key, value) in &point {
                    let into = if SPEC_KEYS.contains(key) {
                        &mut explorer
                    } else {
                        &mut keys
                    };
                    into.insert(key.to_string(), (*value).clone());
                }
                let mut config = block_base
                    .merge_toml(
                        &toml::to_string(&keys).unwrap_or_default(),
                        &label(&section),
                    )
                    .map_err(config_error)?;
                // As `bex train --preset paper`: the paper's budget for the algo unless steps is set.
                config.finish_preset(preset, steps_given || keys.contains_key("steps"));
                let saved = toml::Table::try_from(&config).expect("Config is a TOML table");
                let variant: Vec<String> = point
                    .iter()
                    .filter(|(key, _)| !NAME_KEYS.contains(key))
                    .map(|(key, value)| {
                        // A config key as the run saves it; a controller key as written.
                        format!("{key}={}", render(saved.get(*key).unwrap_or(value)))
                    })
                    .collect();
                let mut name = format!("{}-{}-s{}", config.task, config.algo, config.seed);
                for v in &variant {
                    name.push('-');
                    name.push_str(v);
                }
                let name = sanitise(&name);
                config
                    .validate()
                    .map_err(|e| invalid(format!("run {name}: {e}")))?;
                let robot = if explorer.is_empty() {
                    None
                } else {
                    RobotSpec::from_keys(&explorer)
                        .map_err(|e| invalid(format!("run {name}: {e}")))?
                };
                if let Some(spec) = &robot
                    && config.algo.exploration() != Exploration::Bounded
                {
                    return Err(invalid(format!(
                        "run {name}: explorer = \"{}\" runs the bounded rule on the controller: it needs a BE algo (sac-be, sac-mve-be), not {}",
                        spec.explorer, config.algo
                    )));
                }
                runs.push(PlannedRun {
                    dir: runs_dir.join(&name),
                    name,
                    config,
                    variant,
                    robot,
                });
            }
        }
        let mut tasks_checked = HashMap::new();
        for run in &runs {
            if !tasks_checked.contains_key(&run.config.task) {
                let known = crate::tasks::make(&run.config.task).map_err(|e| e.to_string());
                tasks_checked.insert(run.config.task.clone(), known);
            }
            if let Err(e) = &tasks_checked[&run.config.task] {
                return Err(invalid(format!("run {}: {e}", run.name)));
            }
        }
        let mut seen: BTreeMap<&str, usize> = BTreeMap::new();
        for run in &runs {
            *seen.entry(&run.name).or_default() += 1;
        }
        let names: Vec<String> = seen
            .into_iter()
            .filter(|(_, n)| *n > 1)
            .map(|(name, n)| format!("{name} ({n} times)"))
            .collect();
        if !names.is_empty() {
            return Err(StudyError::Collision {
                path: path.to_path_buf(),
                names,
            });
        }
        let name = path
            .file_stem()
            .map(|s| sanitise(&s.to_string_lossy()))
            .unwrap_or_else(|| "study".into());
        Ok(Self {
            path: path.to_path_buf(),
            name,
            runs_dir,
            threads,
            runs,
        })
    }

    /// Checks every existing run directory against the study and creates the missing ones (their
    /// `config.toml` only), so every run can then be started with `bex train --resume`. A directory
    /// holding another config, or no run at all, is an error for all of them at once, and then
    /// nothing is created.
    pub fn prepare(&self) -> Result<(), StudyError> {
        let mut details = Vec::new();
        for run in &self.runs {
            if !run.dir.exists() {
                continue;
            }
            let path = run.dir.join("config.toml");
            let saved = match fs::read_to_string(&path) {
                Ok(text) => Config::from_toml(&text, &path.display().to_string()),
                Err(_) => {
                    details.push(format!(
                        "  {}: not a run directory (no config.toml)",
                        run.name
                    ));
                    continue;
                }
            };
            match saved {
                Ok(saved) => {
                    let differences = saved.differences(&run.config);
                    if !differences.is_empty() {
                        details.push(format!(
                            "  {}: saved -> study: {}",
                            run.name,
                            differences.join("; ")
                        ));
                    }
                }
                Err(e) => details.push(format!("  {}: {e}", run.name)),
            }
            // The explorer too; a run that has not started takes the study's.
            let explorer = |spec: Option<&RobotSpec>| {
                spec.map_or("explorer=\"float\"".into(), RobotSpec::summary)
            };
            match RobotSpec::load(&run.dir) {
                Ok(saved) => {
                    let same = match (&saved, &run.robot) {
                        (Some(saved), Some(study)) => saved.same_run(study),
                        (None, None) => true,
                        // Only a run that has a checkpoint has explored one way.
                        _ => status::checkpoint_step(&run.dir) == 0,
                    };
                    if !same {
                        details.push(format!(
                            "  {}: saved -> study: {} -> {}",
                            run.name,
                            explorer(saved.as_ref()),
                            explorer(run.robot.as_ref())
                        ));
                    }
                }
                Err(e) => details.push(format!("  {}: {e}", run.name)),
            }
        }
        if !details.is_empty() {
            return Err(StudyError::Mismatch {
                runs_dir: self.runs_dir.clone(),
                details,
            });
        }
        for run in &self.runs {
            if !run.dir.exists() {
                match RunDir::create(&run.dir, &run.config) {
                    // Another process created it meanwhile; its config is checked when it starts.
                    Ok(_) | Err(RunError::Exists(_)) => {}
                    Err(e) => return Err(e.into()),
                }
            }
            // The same run on another port, line rate or timeout takes the study's (as a resume
            // with those flags does).
            if let Some(spec) = &run.robot
                && RobotSpec::load(&run.dir).ok().flatten().as_ref() != Some(spec)
            {
                let path = run.dir.join(crate::robot::SPEC_FILE);
                spec.save(&run.dir).map_err(|source| {
                    StudyError::Run(RunError::Io {
                        source: crate::fsio::disk_full_at(&path, source),
                        path,
                    })
                })?;
            }
        }
        Ok(())
    }

    /// Whether any run differs from another in more than task, algo and seed.
    pub fn has_variants(&self) -> bool {
        self.runs.iter().any(|r| !r.variant.is_empty())
    }
}

/// Every combination of the swept values, the first key outermost.
fn product<'a>(swept: &[(&'a str, &'a Vec<toml::Value>)]) -> Vec<Vec<(&'a str, &'a toml::Value)>> {
    let mut points: Vec<Vec<(&str, &toml::Value)>> = vec![Vec::new()];
    for (key, values) in swept {
        points = points
            .into_iter()
            .flat_map(|point| {
                values.iter().map(move |v| {
                    let mut next = point.clone();
                    next.push((*key, v));
                    next
                })
            })
            .collect();
    }
    points
}

/// `a/b/../c` as `a/c`, without touching the file system (the folder may not exist yet).
fn lexically_normal(path: &Path) -> PathBuf {
    let mut normal = PathBuf::new();
    for part in path.components() {
        match part {
            std::path::Component::ParentDir => {
                normal.pop();
            }
            std::path::Component::CurDir => {}
            other => normal.push(other),
        }
    }
    normal
}

/// A config value as it appears in a run name: `0.5`, `true`, `min-max`, `64x64`.
fn render(value: &toml::Value) -> String {
    match value {
        toml::Value::String(s) => s.clone(),
        toml::Value::Integer(i) => i.to_string(),
        toml::Value::Float(f) => f.to_string(),
        toml::Value::Boolean(b) => b.to_string(),
        toml::Value::Array(items) => items.iter().map(render).collect::<Vec<_>>().join("x"),
        other => other.to_string(),
    }
}

/// Keeps a name usable as a folder and in a shell: anything outside `[A-Za-z0-9._=+-]` becomes `_`.
fn sanitise(name: &str) -> String {
    name.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "._=+-".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect()
}

fn one_line(message: &str) -> String {
    message.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// The study's runs that have evaluations, as `bex plot` and `bex table` read them; when the study
/// sweeps more than task, algo and seed, the method label carries the variant (`sac-be draws=5`)
/// so different settings are never averaged together.
pub fn curves(study: &Study) -> Result<Vec<crate::plot::RunCurve>, crate::plot::CurvesError> {
    let mut curves = Vec::new();
    for run in &study.runs {
        if !run.dir.join("metrics.csv").is_file() {
            continue;
        }
        let mut curve = crate::plot::load_run(&run.dir)?;
        if curve.evaluations.is_empty() {
            continue;
        }
        if !run.variant.is_empty() {
            curve.algo = format!("{} {}", curve.algo, run.variant.join(" "));
        }
        curves.push(curve);
    }
    if curves.is_empty() {
        return Err(crate::plot::CurvesError::NoRuns(study.runs_dir.clone()));
    }
    Ok(curves)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Study, StudyError> {
        Study::parse(text, Path::new("/studies/s.toml"))
    }

    #[test]
    fn grid_expands_to_the_product_with_names_saying_what_differs() {
        let study = parse(
            "runs_dir = \"./x/../out\"\n[base]\nsteps = 500\n[grid]\ndraws = [1, 5]\nseed = [0, 1]\nalgo = [\"sac-be\"]\ntask = [\"Hopper-v4\"]\n",
        )
        .unwrap();
        let names: Vec<&str> = study.runs.iter().map(|r| r.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "Hopper-v4-sac-be-s0-draws=1",
                "Hopper-v4-sac-be-s0-draws=5",
                "Hopper-v4-sac-be-s1-draws=1",
                "Hopper-v4-sac-be-s1-draws=5",
            ]
        );
        assert_eq!(study.runs_dir, Path::new("/studies/out"));
        assert_eq!(study.runs[3].config.draws, 5);
        assert_eq!(study.runs[3].config.steps, 500);
        assert_eq!(
            study.runs[3].dir,
            Path::new("/studies/out/Hopper-v4-sac-be-s1-draws=5")
        );
        assert_eq!(study.threads, 1);
    }

    #[test]
    fn grid_blocks_union_and_their_scalars_stay_local() {
        let study = parse(
            "preset = \"paper\"\n[[grid]]\nalgo = [\"sac\"]\nseed = [0]\nsteps = 2000000\n[[grid]]\nalgo = [\"sac-mve\"]\nseed = [0]\nsteps = 1200000\nhidden = [[64, 64]]\n",
        )
        .unwrap();
        assert_eq!(study.runs.len(), 2);
        assert_eq!(study.runs[0].name, "HalfCheetah-v4-sac-s0");
        assert_eq!(study.runs[0].config.steps, 2_000_000);
        assert_eq!(study.runs[1].name, "HalfCheetah-v4-sac-mve-s0-hidden=64x64");
        assert_eq!(study.runs[1].config.steps, 1_200_000);
        assert_eq!(study.runs[1].config.updates_per_step, 10);
    }

    #[test]
    fn paper_preset_gives_each_algo_the_papers_budget_unless_steps_is_set() {
        let study = parse("preset = \"paper\"\n[grid]\nalgo = [\"sac\", \"sac-mve\"]\n").unwrap();
        let steps: Vec<u64> = study.runs.iter().map(|r| r.config.steps).collect();
        assert_eq!(steps, [2_000_000, 1_200_000]);
        let study =
            parse("preset = \"paper\"\n[base]\nsteps = 7\n[grid]\nalgo = [\"sac-mve\"]\n").unwrap();
        assert_eq!(study.runs[0].config.steps, 7);
    }

    #[test]
    fn unknown_keys_and_empty_grids_are_rejected_by_name() {
        let err = |text: &str| parse(text).unwrap_err().to_string();
        assert!(err("[grid]\ngama = [0.9]\n").contains("unknown config key `gama`"));
        assert!(err("[base]\ngama = 0.9\n[grid]\nseed = [0]\n").contains("unknown key `gama`"));
        assert!(err("run_dir = \"x\"\n[grid]\nseed = [0]\n").contains("unknown key `run_dir`"));
        assert!(err("[base]\nseed = 1\n").contains("empty grid"));
        assert!(err("[grid]\nseed = []\n").contains("empty grid"));
        assert!(err("[grid]\nsteps = 5\n").contains("empty grid"));
        assert!(err("[grid]\ntask = [\"Nope-v9\"]\n").contains("Nope-v9"));
        assert!(err("[grid]\ngamma = [1.5]\n").contains("gamma"));
    }

    #[test]
    fn the_explorer_is_swept_like_a_config_key_and_checked_per_run() {
        use crate::robot::Explorer;
        let study = parse(
            "[base]\ntask = \"InvertedPendulum-v4\"\npush_every = 250\n[grid]\nalgo = [\"sac-be\"]\nseed = [0]\nexplorer = [\"float\", \"pil\"]\n",
        )
        .unwrap();
        let names: Vec<&str> = study.runs.iter().map(|r| r.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "InvertedPendulum-v4-sac-be-s0-explorer=float",
                "InvertedPendulum-v4-sac-be-s0-explorer=pil",
            ]
        );
        assert_eq!(study.runs[0].robot, None);
        let pil = study.runs[1].robot.as_ref().unwrap();
        assert_eq!((&pil.explorer, pil.push_every), (&Explorer::Pil, 250));
        assert_eq!(pil.check_every, RobotSpec::new(Explorer::Pil).check_every);
        // Not swept: the same for every run, and the name does not change.
        let study =
            parse("[base]\nexplorer = \"int8\"\n[grid]\nalgo = [\"sac-be\"]\nseed = [0, 1]\n")
                .unwrap();
        assert_eq!(study.runs[1].name, "HalfCheetah-v4-sac-be-s1");
        assert_eq!(
            study.runs[1].robot.as_ref().unwrap().explorer,
            Explorer::Int8
        );

        let err = |text: &str| parse(text).unwrap_err().to_string();
        assert!(
            err("[grid]\nalgo = [\"sac\"]\nexplorer = [\"int8\"]\n").contains("needs a BE algo")
        );
        assert!(
            err("[grid]\nalgo = [\"sac-be\"]\nexplorer = [\"fpga\"]\n")
                .contains("unknown explorer `fpga`")
        );
        assert!(
            err("[base]\npush_every = 10\n[grid]\nalgo = [\"sac-be\"]\n")
                .contains("`push_every` is a setting of the controller in the loop")
        );
        assert!(
            err("[grid]\nalgo = [\"sac-be\"]\nexplorer = [\"pil\"]\ncheck_every = 0\n")
                .contains("at least 1")
        );
        assert!(
            err("[grid]\nalgo = [\"sac-be\"]\nexplorer = [\"pil\"]\npush_every = \"often\"\n")
                .contains("often")
        );
    }

    #[test]
    fn explorer_keys_are_not_config_keys() {
        let config = toml::Table::try_from(Config::default()).unwrap();
        for key in SPEC_KEYS {
            assert!(!config.contains_key(key), "{key}");
        }
    }

    #[test]
    fn grid_points_with_one_name_are_a_collision() {
        let e = parse("[grid]\nseed = [0, 0]\n").unwrap_err();
        assert!(matches!(e, StudyError::Collision { .. }), "{e}");
        // Two spellings of one value are one name too.
        let e = parse("[grid]\ngamma = [0.9, 0.90]\n").unwrap_err();
        assert!(
            e.to_string()
                .contains("HalfCheetah-v4-sac-s0-gamma=0.9 (2 times)"),
            "{e}"
        );
    }
}
