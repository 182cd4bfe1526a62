//! Whether a method beat its baseline, with the uncertainty an honest reader needs: per task and
//! method (runs grouped by the config values that tell them apart), the final performance over
//! seeds, its difference to the baseline with a Welch 95 % confidence interval, and the
//! exploration diagnostics that say whether the uncertainty acted at all.
//!
//! A run's final performance is the mean of its last K evaluations (the paper's Table 1 statistic),
//! so seeds are the unit of replication: the interval is over seeds, never over evaluations of one
//! run, which are not independent. Owns the statistics only; never writes into a run.
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::metrics::{self, Row};

pub mod stats;

/// What stops a comparison, one sentence each.
#[derive(Debug, thiserror::Error)]
pub enum CompareError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {reason}")]
    Malformed { path: PathBuf, reason: String },
    #[error("no run directories (config.toml and metrics.csv) under {0}")]
    NoRuns(PathBuf),
    #[error("{0} has no evaluations yet")]
    NoEvaluations(PathBuf),
}

/// One run: its config as a TOML table and its rows.
#[derive(Debug, Clone)]
pub struct Run {
    pub dir: PathBuf,
    pub config: toml::Table,
    pub rows: Vec<Row>,
}

impl Run {
    pub fn task(&self) -> String {
        text(&self.config, "task")
    }

    pub fn algo(&self) -> String {
        text(&self.config, "algo")
    }

    /// Mean of the last `last` evaluation returns.
    pub fn final_return(&self, last: usize) -> f64 {
        let tail = &self.rows[self.rows.len().saturating_sub(last)..];
        tail.iter().map(|r| r.eval_return_mean).sum::<f64>() / tail.len() as f64
    }

    /// Mean of a diagnostic column over the rows that have it (None for runs without it).
    fn diagnostic(&self, column: impl Fn(&Row) -> Option<f64>) -> Option<f64> {
        let values: Vec<f64> = self.rows.iter().filter_map(column).collect();
        (!values.is_empty()).then(|| values.iter().sum::<f64>() / values.len() as f64)
    }
}

/// Reads every run under `paths` (run directories, or folders of them), sorted by directory, and
/// the directories of runs that have no evaluation yet (left out, for the caller to say so).
pub fn load(paths: &[PathBuf]) -> Result<(Vec<Run>, Vec<PathBuf>), CompareError> {
    let mut dirs = Vec::new();
    for path in paths {
        if path.join("metrics.csv").is_file() {
            dirs.push(path.clone());
            continue;
        }
        let io = |source| CompareError::Io {
            path: path.clone(),
            source,
        };
        let before = dirs.len();
        for entry in std::fs::read_dir(path).map_err(io)? {
            let dir = entry.map_err(io)?.path();
            if dir.join("metrics.csv").is_file() && dir.join("config.toml").is_file() {
                dirs.push(dir);
            }
        }
        if dirs.len() == before {
            return Err(CompareError::NoRuns(path.clone()));
        }
    }
    dirs.sort();
    dirs.dedup();
    let (mut runs, mut pending) = (Vec::new(), Vec::new());
    for dir in dirs {
        match load_run(&dir) {
            Ok(run) => runs.push(run),
            Err(CompareError::NoEvaluations(dir)) => pending.push(dir),
            Err(e) => return Err(e),
        }
    }
    Ok((runs, pending))
}

/// A run's `config.toml` as a TOML table (any version's keys: nothing is validated here).
fn read_config(dir: &Path) -> Result<toml::Table, CompareError> {
    let path = dir.join("config.toml");
    let text = std::fs::read_to_string(&path).map_err(|source| CompareError::Io {
        path: path.clone(),
        source,
    })?;
    text.parse()
        .map_err(|e: toml::de::Error| CompareError::Malformed {
            path,
            reason: e.message().to_string(),
        })
}

fn load_run(dir: &Path) -> Result<Run, CompareError> {
    let config = read_config(dir)?;
    let metrics_path = dir.join("metrics.csv");
    let rows = metrics::read(&metrics_path).map_err(|e| CompareError::Malformed {
        path: metrics_path,
        reason: e.to_string(),
    })?;
    if rows.is_empty() {
        return Err(CompareError::NoEvaluations(dir.to_path_buf()));
    }
    Ok(Run {
        dir: dir.to_path_buf(),
        config,
        rows,
    })
}

/// The runs of one task that differ only in their seed.
#[derive(Debug, Clone)]
pub struct Group {
    pub task: String,
    pub algo: String,
    /// The config values that set this group apart from the task's other groups of the same algo,
    /// `key=value`, sorted; empty when there is one group of this algo.
    pub settings: Vec<String>,
    pub runs: Vec<Run>,
}

impl Group {
    /// `sac-be` or `sac-be draws=1 normalisation=z-score`.
    pub fn label(&self) -> String {
        std::iter::once(self.algo.clone())
            .chain(self.settings.iter().cloned())
            .collect::<Vec<_>>()
            .join(" ")
    }

    pub fn final_returns(&self, last: usize) -> Vec<f64> {
        self.runs.iter().map(|r| r.final_return(last)).collect()
    }
}

/// Config keys that never set a method apart (the replicate, and the budget's bookkeeping).
const NOT_A_SETTING: [&str; 1] = ["seed"];

/// For runs of one task and algo, each run's `key=value` list of the config values that differ
/// between them (the seed and the keys the algo never reads aside), sorted by key.
fn settings(configs: &[&toml::Table]) -> Vec<Vec<String>> {
    let algo: Option<crate::config::Algo> = configs
        .first()
        .and_then(|c| c.get("algo"))
        .and_then(|a| a.clone().try_into().ok());
    let mut varying: Vec<&String> = configs
        .iter()
        .flat_map(|c| c.keys())
        .filter(|k| !NOT_A_SETTING.contains(&k.as_str()))
        .filter(|k| algo.is_none_or(|a| a.reads(k)))
        .filter(|k| configs.iter().any(|c| c.get(*k) != configs[0].get(*k)))
        .collect();
    varying.sort();
    varying.dedup();
    configs
        .iter()
        .map(|c| {
            varying
                .iter()
                .map(|k| format!("{k}={}", text(c, k)))
                .collect()
        })
        .collect()
}

fn text(config: &toml::Table, key: &str) -> String {
    match config.get(key) {
        Some(toml::Value::String(s)) => s.clone(),
        Some(v) => v.to_string(),
        None => String::new(),
    }
}

/// Groups runs by task, algo and every config value that differs between runs of that task and
/// algo (the seed aside), so an ablation's settings come apart without naming them.
pub fn groups(runs: &[Run]) -> Vec<Group> {
    let mut by_method: BTreeMap<(String, String), Vec<&Run>> = BTreeMap::new();
    for run in runs {
        by_method
            .entry((run.task(), run.algo()))
            .or_default()
            .push(run);
    }
    let mut out = Vec::new();
    for ((task, algo), members) in by_method {
        let configs: Vec<&toml::Table> = members.iter().map(|r| &r.config).collect();
        let mut by_settings: BTreeMap<Vec<String>, Vec<Run>> = BTreeMap::new();
        for (run, settings) in members.iter().zip(settings(&configs)) {
            by_settings
                .entry(settings)
                .or_default()
                .push((*run).clone());
        }
        for (settings, runs) in by_settings {
            out.push(Group {
                task: task.clone(),
                algo: algo.clone(),
                settings,
                runs,
            });
        }
    }
    out
}

/// Appends to each curve's method the config values that set its run apart from the other runs of
/// its task and algo (`sac-be draws=1`), as [`groups`] splits them, so `bex table` and `bex plot`
/// never average different settings together.
pub fn label_settings(curves: &mut [crate::plot::RunCurve]) -> Result<(), CompareError> {
    let configs = curves
        .iter()
        .map(|curve| read_config(&curve.dir))
        .collect::<Result<Vec<_>, _>>()?;
    let mut by_method: BTreeMap<(String, String), Vec<usize>> = BTreeMap::new();
    for (i, curve) in curves.iter().enumerate() {
        by_method
            .entry((curve.task.clone(), curve.algo.clone()))
            .or_default()
            .push(i);
    }
    for members in by_method.values() {
        let tables: Vec<&toml::Table> = members.iter().map(|&i| &configs[i]).collect();
        for (&i, settings) in members.iter().zip(settings(&tables)) {
            if !settings.is_empty() {
                curves[i].algo = format!("{} {}", curves[i].algo, settings.join(" "));
            }
        }
    }
    Ok(())
}

/// Mean and sample standard deviation (divisor n - 1; 0 for a single value).
pub fn mean_and_sample_std(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    if xs.len() < 2 {
        return (mean, 0.0);
    }
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, var.sqrt())
}

/// A difference of means with its Welch confidence interval.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Difference {
    /// mean(a) - mean(b).
    pub estimate: f64,
    /// Bounds of the interval; infinite when either side has fewer than 2 seeds.
    pub low: f64,
    pub high: f64,
    /// Welch-Satterthwaite degrees of freedom.
    pub dof: f64,
}

/// Welch's interval at `level` (e.g. 0.95) for mean(a) - mean(b), seeds as the replicates.
pub fn welch(a: &[f64], b: &[f64], level: f64) -> Difference {
    let (ma, sa) = mean_and_sample_std(a);
    let (mb, sb) = mean_and_sample_std(b);
    let estimate = ma - mb;
    if a.len() < 2 || b.len() < 2 {
        return Difference {
            estimate,
            low: f64::NEG_INFINITY,
            high: f64::INFINITY,
            dof: f64::NAN,
        };
    }
    let (va, vb) = (sa * sa / a.len() as f64, sb * sb / b.len() as f64);
    let se = (va + vb).sqrt();
    if se == 0.0 {
        return Difference {
            estimate,
            low: estimate,
            high: estimate,
            dof: f64::INFINITY,
        };
    }
    let dof =
        (va + vb).powi(2) / (va * va / (a.len() as f64 - 1.0) + vb * vb / (b.len() as f64 - 1.0));
    let t = student_t_quantile(0.5 + level / 2.0, dof);
    Difference {
        estimate,
        low: estimate - t * se,
        high: estimate + t * se,
        dof,
    }
}

/// The `p` quantile (p in (0.5, 1)) of Student's t with `dof` degrees of freedom, by bisection on
/// its distribution function.
pub fn student_t_quantile(p: f64, dof: f64) -> f64 {
    let (mut lo, mut hi) = (0.0f64, 1.0f64);
    while student_t_cdf(hi, dof) < p {
        hi *= 2.0;
        if hi > 1e12 {
            return f64::INFINITY;
        }
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if student_t_cdf(mid, dof) < p {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// P(T <= t) for Student's t, through the regularised incomplete beta function.
pub fn student_t_cdf(t: f64, dof: f64) -> f64 {
    let x = dof / (dof + t * t);
    let tail = 0.5 * incomplete_beta(0.5 * dof, 0.5, x);
    if t >= 0.0 { 1.0 - tail } else { tail }
}

/// The regularised incomplete beta function I_x(a, b) (Lentz's continued fraction).
fn incomplete_beta(a: f64, b: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let front =
        (ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln()).exp();
    if x < (a + 1.0) / (a + b + 2.0) {
        front * beta_fraction(a, b, x) / a
    } else {
        1.0 - front * beta_fraction(b, a, 1.0 - x) / b
    }
}

fn beta_fraction(a: f64, b: f64, x: f64) -> f64 {
    const TINY: f64 = 1e-300;
    let (qab, qap, qam) = (a + b, a + 1.0, a - 1.0);
    let mut c = 1.0;
    let mut d = 1.0 - qab * x / qap;
    if d.abs() < TINY {
        d = TINY;
    }
    d = 1.0 / d;
    let mut h = d;
    for m in 1..300 {
        let m = m as f64;
        let m2 = 2.0 * m;
        let aa = m * (b - m) * x / ((qam + m2) * (a + m2));
        d = 1.0 + aa * d;
        d = if d.abs() < TINY { TINY } else { d };
        c = 1.0 + aa / c;
        c = if c.abs() < TINY { TINY } else { c };
        d = 1.0 / d;
        h *= d * c;
        let aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2));
        d = 1.0 + aa * d;
        d = if d.abs() < TINY { TINY } else { d };
        c = 1.0 + aa / c;
        c = if c.abs() < TINY { TINY } else { c };
        d = 1.0 / d;
        let delta = d * c;
        h *= delta;
        if (delta - 1.0).abs() < 1e-15 {
            break;
        }
    }
    h
}

/// ln Γ(x) for x > 0 (Lanczos, g = 7, n = 9; about 15 significant digits).
fn ln_gamma(x: f64) -> f64 {
    const G: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        let pi = std::f64::consts::PI;
        return (pi / (pi * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut sum = G[0];
    for (i, g) in G.iter().enumerate().skip(1) {
        sum += g / (x + i as f64);
    }
    let t = x + 7.5;
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + sum.ln()
}

/// The comparison as a Markdown table: per task and group, seeds, final return (mean ± sample std
/// over seeds), the difference to the task's `baseline` algo with its Welch 95 % interval, and the
/// means of the exploration diagnostics.
pub fn markdown(groups: &[Group], baseline: &str, last: usize) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "| task | method | seeds | final return | Δ vs {baseline} [95 % CI] | u percentile | u changed | executed / policy distance | u visited |"
    );
    let _ = writeln!(out, "|---|---|---:|---:|---:|---:|---:|---:|---:|");
    for group in groups {
        let finals = group.final_returns(last);
        let (mean, std) = mean_and_sample_std(&finals);
        let base = groups
            .iter()
            .find(|g| g.task == group.task && g.algo == baseline);
        let delta = match base {
            Some(b) if !std::ptr::eq(b, group) => {
                let d = welch(&finals, &b.final_returns(last), 0.95);
                if d.low.is_finite() {
                    format!("{:+.1} [{:+.1}, {:+.1}]", d.estimate, d.low, d.high)
                } else {
                    format!("{:+.1} [n < 2]", d.estimate)
                }
            }
            _ => "—".into(),
        };
        let diag = |column: fn(&Row) -> Option<f64>, digits: usize| {
            let values: Vec<f64> = group
                .runs
                .iter()
                .filter_map(|r| r.diagnostic(column))
                .collect();
            if values.is_empty() {
                "—".to_string()
            } else {
                format!(
                    "{:.*}",
                    digits,
                    values.iter().sum::<f64>() / values.len() as f64
                )
            }
        };
        let distances = match (
            diag(|r| r.executed_distance, 3).as_str(),
            diag(|r| r.policy_distance, 3).as_str(),
        ) {
            ("—", _) => "—".to_string(),
            (e, p) => format!("{e} / {p}"),
        };
        let _ = writeln!(
            out,
            "| {} | {} | {} | {mean:.1} ± {std:.1} | {delta} | {} | {} | {distances} | {} |",
            group.task,
            group.label(),
            group.runs.len(),
            diag(|r| r.u_percentile, 3),
            diag(|r| r.u_changed_decision, 3),
            diag(|r| r.u_visited, 4),
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn t_quantiles_match_the_tables() {
        // Two-sided 95 %: t_{0.975} for 1, 2, 4, 10 and many degrees of freedom.
        for (dof, expected) in [
            (1.0, 12.706),
            (2.0, 4.303),
            (4.0, 2.776),
            (10.0, 2.228),
            (1e6, 1.960),
        ] {
            let t = student_t_quantile(0.975, dof);
            assert!((t - expected).abs() < 1e-3, "dof {dof}: {t}");
        }
        assert!((student_t_cdf(0.0, 3.0) - 0.5).abs() < 1e-12);
    }

    #[test]
    fn welch_interval_by_hand() {
        // a: mean 11, var 1, n 3; b: mean 10, var 1, n 3: se = sqrt(2/3), dof = 4.
        let d = welch(&[10.0, 11.0, 12.0], &[9.0, 10.0, 11.0], 0.95);
        assert!((d.estimate - 1.0).abs() < 1e-12);
        assert!((d.dof - 4.0).abs() < 1e-9);
        let half = 2.776_445 * (2.0f64 / 3.0).sqrt();
        assert!((d.high - (1.0 + half)).abs() < 1e-4, "{d:?}");
        assert!((d.low - (1.0 - half)).abs() < 1e-4, "{d:?}");
        // One seed cannot bound anything.
        let one = welch(&[1.0], &[2.0, 3.0], 0.95);
        assert!(one.low.is_infinite() && one.high.is_infinite());
    }

    fn run(task: &str, algo: &str, seed: i64, draws: i64, returns: &[f64]) -> Run {
        let mut config = toml::Table::new();
        config.insert("task".into(), task.into());
        config.insert("algo".into(), algo.into());
        config.insert("seed".into(), seed.into());
        config.insert("draws".into(), draws.into());
        let rows = returns
            .iter()
            .enumerate()
            .map(|(i, &r)| Row {
                step: (i as u64 + 1) * 100,
                eval_return_mean: r,
                eval_return_std: 0.0,
                train_episodes: 0,
                train_return_mean: None,
                critic_loss: None,
                actor_loss: None,
                alpha: None,
                alpha_loss: None,
                model_loss: None,
                u_percentile: (algo != "sac").then_some(0.4),
                u_changed_decision: None,
                executed_distance: None,
                policy_distance: None,
                u_visited: None,
                u_executed: None,
                steps_per_s: 1.0,
            })
            .collect();
        Run {
            dir: PathBuf::from(format!("{task}-{algo}-{seed}-{draws}")),
            config,
            rows,
        }
    }

    #[test]
    fn settings_that_differ_split_groups_and_seeds_do_not() {
        let runs = vec![
            run("T", "sac", 0, 5, &[1.0, 2.0]),
            // `sac` never reads `draws`: a run that differs only there is the same experiment.
            run("T", "sac", 1, 1, &[3.0, 4.0]),
            run("T", "sac-be", 0, 5, &[5.0, 6.0]),
            run("T", "sac-be", 1, 5, &[7.0, 8.0]),
            run("T", "sac-be", 0, 1, &[9.0, 10.0]),
        ];
        let groups = groups(&runs);
        let labels: Vec<String> = groups.iter().map(Group::label).collect();
        assert_eq!(labels, ["sac", "sac-be draws=1", "sac-be draws=5"]);
        assert_eq!(groups[0].runs.len(), 2);
        // Final return = mean of the last `last` evaluations of each seed.
        assert_eq!(groups[0].final_returns(1), vec![2.0, 4.0]);
        assert_eq!(groups[2].final_returns(2), vec![5.5, 7.5]);
        let table = markdown(&groups, "sac", 1);
        assert!(
            table.contains("| T | sac-be draws=5 | 2 | 7.0 ± 1.4 | +4.0 ["),
            "{table}"
        );
        assert!(
            table.contains("| T | sac-be draws=1 | 1 | 10.0 ± 0.0 | +7.0 [n < 2]"),
            "{table}"
        );
        assert!(
            table.contains("| T | sac | 2 | 3.0 ± 1.4 | — | — |"),
            "{table}"
        );
    }

    #[test]
    fn the_stable_baselines3_anchor_loads_next_to_bex_runs() {
        // What `scripts/sb3-anchor.sh` writes: a config naming task, algo and seed among SB3's
        // own keys, and only the step, evaluation and rate columns.
        let dir = std::env::temp_dir().join(format!("bex-compare-sb3-{}", std::process::id()));
        let run = dir.join("HalfCheetah-v4-sb3-sac-s0");
        std::fs::create_dir_all(&run).unwrap();
        std::fs::write(
            run.join("config.toml"),
            "task = \"HalfCheetah-v4\"\nalgo = \"sb3-sac\"\nseed = 0\nstable_baselines3 = \"2.9.2\"\n",
        )
        .unwrap();
        std::fs::write(
            run.join("metrics.csv"),
            "step,eval_return_mean,eval_return_std,steps_per_s\n5000,-1.5,0.5,80.0\n10000,120.25,3.0,79.5\n",
        )
        .unwrap();
        let (runs, pending) = load(std::slice::from_ref(&dir)).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(pending.is_empty());
        let [anchor] = &runs[..] else {
            panic!("{runs:?}")
        };
        assert_eq!(
            (anchor.task().as_str(), anchor.algo().as_str()),
            ("HalfCheetah-v4", "sb3-sac")
        );
        assert_eq!(anchor.final_return(2), (-1.5 + 120.25) / 2.0);
        assert_eq!(anchor.rows[1].train_episodes, 0);
        assert_eq!(anchor.rows[1].critic_loss, None);
        let groups = groups(&runs);
        let table = markdown(&groups, "sb3-sac", 1);
        assert!(
            table.contains("| HalfCheetah-v4 | sb3-sac | 1 | 120.2"),
            "{table}"
        );
    }
}
