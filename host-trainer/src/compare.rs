//! Whether a method beat its baseline, with the uncertainty an honest reader needs: per task and
//! method (runs grouped by the config values that tell them apart), the final performance over
//! seeds, its difference to the baseline with a Welch 95 % confidence interval and a percentile
//! bootstrap one, the probability of improvement over pairs of runs, the seeds a test of the
//! observed difference would need, and the exploration diagnostics that say whether the
//! uncertainty acted at all ([`markdown`]). Beside it: escape rates of a bimodal outcome with
//! Fisher's exact test ([`escape_markdown`]), the aggregate over tasks after Agarwal et al. 2021
//! (interquartile mean of returns normalised by SB3's SAC, probability of improvement, stratified
//! bootstrap intervals: [`aggregate`]), and the paper's Table 1 beside bex's runs ([`paper`]).
//!
//! A run's final performance is the mean of its last K evaluations (the paper's Table 1 statistic),
//! so seeds are the unit of replication: every interval is over seeds, never over evaluations of
//! one run, which are not independent. The statistics themselves are pure functions in [`stats`]
//! (Welch's interval and Student's t here). Owns the statistics only; never writes into a run.
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::metrics::{self, Row};

pub mod paper;
pub mod stats;

use stats::{
    Interval, RESAMPLES, bootstrap_difference, fisher_exact, interquartile_mean,
    probability_of_improvement, seeds_for_observed_power, stratified_bootstrap,
};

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
    #[error("{task}: runs of several settings ({}) where one experiment is wanted; give the runs of one", labels.join(", "))]
    Ambiguous { task: String, labels: Vec<String> },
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

/// The group of `task` whose algo is `baseline` (the first, if its settings split it).
fn baseline_of<'a>(groups: &'a [Group], task: &str, baseline: &str) -> Option<&'a Group> {
    groups.iter().find(|g| g.task == task && g.algo == baseline)
}

/// The comparison as a Markdown table: per task and group, seeds, final return (mean ± sample std
/// over seeds), the difference to the task's `baseline` algo with its Welch 95 % interval and its
/// percentile bootstrap 95 % interval ([`RESAMPLES`] resamples of each group), the probability of
/// improvement P(group > baseline) over pairs of runs, the seeds per group a test of the observed
/// difference would need at 80 % power ([`stats::seeds_for_power`]; "—" for a zero difference or
/// a group of one seed), and the means of the exploration diagnostics.
pub fn markdown(groups: &[Group], baseline: &str, last: usize) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "| task | method | seeds | final return | Δ vs {baseline} [Welch 95 % CI] | bootstrap 95 % CI | P(> {baseline}) | seeds for 80 % power | u percentile | u changed | executed / policy distance | u visited |"
    );
    let _ = writeln!(
        out,
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
    );
    for group in groups {
        let finals = group.final_returns(last);
        let (mean, std) = mean_and_sample_std(&finals);
        let [delta, bootstrap, improvement, power] =
            match baseline_of(groups, &group.task, baseline) {
                Some(b) if !std::ptr::eq(b, group) => {
                    let base = b.final_returns(last);
                    let d = welch(&finals, &base, 0.95);
                    let few = finals.len() < 2 || base.len() < 2;
                    let delta = if few {
                        format!("{:+.1} [n < 2]", d.estimate)
                    } else {
                        format!("{:+.1} [{:+.1}, {:+.1}]", d.estimate, d.low, d.high)
                    };
                    let bootstrap = if few {
                        "n < 2".to_string()
                    } else {
                        let ci = bootstrap_difference(&finals, &base, RESAMPLES, 0.95);
                        format!("[{:+.1}, {:+.1}]", ci.low, ci.high)
                    };
                    let power = seeds_for_observed_power(&finals, &base)
                        .map_or("—".to_string(), |n| n.to_string());
                    [
                        delta,
                        bootstrap,
                        format!("{:.2}", probability_of_improvement(&finals, &base)),
                        power,
                    ]
                }
                _ => ["—", "—", "—", "—"].map(String::from),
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
            "| {} | {} | {} | {mean:.1} ± {std:.1} | {delta} | {bootstrap} | {improvement} | {power} | {} | {} | {distances} | {} |",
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

/// A two-sided p for a table: three decimals, or three significant digits below 0.001.
fn p_value(p: f64) -> String {
    if p >= 0.001 {
        format!("{p:.3}")
    } else {
        format!("{p:.2e}")
    }
}

/// Escape rates on `task`, for an outcome that is bimodal (a run leaves a plateau or does not): per
/// group of the task, the runs whose final return is above `threshold`, their fraction, and the
/// two-sided p of Fisher's exact test on the 2 × 2 table (escaped or not, this group or the task's
/// `baseline`). Empty of rows when no group is of `task`.
pub fn escape_markdown(
    groups: &[Group],
    task: &str,
    threshold: f64,
    baseline: &str,
    last: usize,
) -> String {
    let escaped = |g: &Group| {
        let finals = g.final_returns(last);
        let k = finals.iter().filter(|&&f| f > threshold).count() as u64;
        (k, finals.len() as u64)
    };
    let base = baseline_of(groups, task, baseline);
    let mut out = String::new();
    let _ = writeln!(
        out,
        "| task | method | seeds | final return > {threshold} | escape rate | Fisher p vs {baseline} (two-sided) |"
    );
    let _ = writeln!(out, "|---|---|---:|---:|---:|---:|");
    for group in groups.iter().filter(|g| g.task == task) {
        let (k, n) = escaped(group);
        let p = match base {
            Some(b) if !std::ptr::eq(b, group) => {
                let (kb, nb) = escaped(b);
                p_value(fisher_exact(k, n - k, kb, nb - kb))
            }
            _ => "—".to_string(),
        };
        let _ = writeln!(
            out,
            "| {task} | {} | {n} | {k} / {n} | {:.2} | {p} |",
            group.label(),
            k as f64 / n as f64,
        );
    }
    out
}

/// The algo whose mean final return per task normalises the aggregate: Stable-Baselines3's SAC
/// (`scripts/sb3-anchor.sh`), an external reference no bex method is.
pub const REFERENCE: &str = "sb3-sac";

/// One method's aggregate over the tasks that have a reference.
#[derive(Debug, Clone, PartialEq)]
pub struct AggregateRow {
    /// The group label, `sac-be` (groups of the same label on several tasks are one method).
    pub method: String,
    /// The tasks whose runs it pools, sorted.
    pub tasks: Vec<String>,
    pub runs: usize,
    /// Interquartile mean of the pooled normalised final returns, with its stratified bootstrap
    /// 95 % interval.
    pub iqm: f64,
    pub iqm_interval: Interval,
    /// P(method > baseline) averaged over the tasks both ran, its stratified bootstrap 95 %
    /// interval, and the number of those tasks; None for the baseline and for a method that shares
    /// no task with it.
    pub improvement: Option<(f64, Interval, usize)>,
}

/// The aggregate across tasks and what it leaves out.
#[derive(Debug, Clone, PartialEq)]
pub struct Aggregate {
    pub rows: Vec<AggregateRow>,
    /// Tasks not in the aggregate, with why: no [`REFERENCE`] run loaded, or a reference mean not
    /// above zero (a ratio to it would not order the runs).
    pub left_out: Vec<(String, &'static str)>,
}

/// The aggregate across tasks, after Agarwal et al. 2021: each run's final return divided by its
/// task's mean [`REFERENCE`] final return (held fixed, not resampled), and per method the
/// interquartile mean of its pooled normalised returns ([`stats::interquartile_mean`]) and the
/// probability of improvement over `baseline` averaged over tasks, each with a stratified
/// bootstrap 95 % interval ([`RESAMPLES`] resamples of the runs within each task, and within each
/// method). Methods in the order of the paper, then by settings.
pub fn aggregate(groups: &[Group], baseline: &str, last: usize) -> Aggregate {
    let mut tasks: Vec<&str> = groups.iter().map(|g| g.task.as_str()).collect();
    tasks.sort();
    tasks.dedup();
    let mut references = BTreeMap::new();
    let mut left_out = Vec::new();
    for task in tasks {
        let reference: Vec<f64> = groups
            .iter()
            .filter(|g| g.task == task && g.algo == REFERENCE)
            .flat_map(|g| g.final_returns(last))
            .collect();
        if reference.is_empty() {
            left_out.push((task.to_string(), "no sb3-sac run to normalise by"));
        } else {
            let (mean, _) = mean_and_sample_std(&reference);
            if mean > 0.0 {
                references.insert(task, mean);
            } else {
                left_out.push((
                    task.to_string(),
                    "sb3-sac's mean final return is not above 0",
                ));
            }
        }
    }
    // Per method (its order, its label): each task's group with its normalised final returns.
    type PerTask<'a> = Vec<(&'a Group, Vec<f64>)>;
    let mut methods: BTreeMap<(usize, String), PerTask> = BTreeMap::new();
    for group in groups {
        if let Some(reference) = references.get(group.task.as_str()) {
            let normalised = group
                .final_returns(last)
                .iter()
                .map(|f| f / reference)
                .collect();
            methods
                .entry((crate::plot::method_name(&group.algo).0, group.label()))
                .or_default()
                .push((group, normalised));
        }
    }
    let rows = methods
        .into_iter()
        .map(|((_, method), members)| {
            let pooled: Vec<f64> = members.iter().flat_map(|(_, n)| n.clone()).collect();
            let strata: Vec<Vec<&[f64]>> =
                members.iter().map(|(_, n)| vec![n.as_slice()]).collect();
            let iqm_interval = stratified_bootstrap(
                &strata,
                |s| {
                    let all: Vec<f64> = s.iter().flat_map(|t| t[0].iter().copied()).collect();
                    interquartile_mean(&all)
                },
                RESAMPLES,
                0.95,
                stats::BOOTSTRAP_SEED,
            );
            let pairs: Vec<(Vec<f64>, Vec<f64>)> = members
                .iter()
                .filter_map(|(g, _)| {
                    let b = baseline_of(groups, &g.task, baseline)?;
                    (!std::ptr::eq(b, *g)).then(|| (g.final_returns(last), b.final_returns(last)))
                })
                .collect();
            let improvement = (!pairs.is_empty()).then(|| {
                let average = |s: &[Vec<Vec<f64>>]| {
                    s.iter()
                        .map(|t| probability_of_improvement(&t[0], &t[1]))
                        .sum::<f64>()
                        / s.len() as f64
                };
                let strata: Vec<Vec<&[f64]>> = pairs
                    .iter()
                    .map(|(x, y)| vec![x.as_slice(), y.as_slice()])
                    .collect();
                let observed: Vec<Vec<Vec<f64>>> = pairs
                    .iter()
                    .map(|(x, y)| vec![x.clone(), y.clone()])
                    .collect();
                let interval =
                    stratified_bootstrap(&strata, average, RESAMPLES, 0.95, stats::BOOTSTRAP_SEED);
                (average(&observed), interval, pairs.len())
            });
            AggregateRow {
                method,
                tasks: members.iter().map(|(g, _)| g.task.clone()).collect(),
                runs: pooled.len(),
                iqm: interquartile_mean(&pooled),
                iqm_interval,
                improvement,
            }
        })
        .collect();
    Aggregate { rows, left_out }
}

/// The aggregate as one Markdown table, then (after a blank line) the tasks it leaves out.
pub fn aggregate_markdown(aggregate: &Aggregate, baseline: &str) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "| method | tasks | runs | IQM of final return / {REFERENCE} [95 % CI] | P(> {baseline}) over tasks [95 % CI] |"
    );
    let _ = writeln!(out, "|---|---|---:|---:|---:|");
    for row in &aggregate.rows {
        let improvement = match row.improvement {
            Some((p, ci, tasks)) => format!(
                "{p:.2} [{:.2}, {:.2}] ({tasks} task{})",
                ci.low,
                ci.high,
                if tasks == 1 { "" } else { "s" }
            ),
            None => "—".to_string(),
        };
        let _ = writeln!(
            out,
            "| {} | {} | {} | {:.2} [{:.2}, {:.2}] | {improvement} |",
            row.method,
            row.tasks.join(", "),
            row.runs,
            row.iqm,
            row.iqm_interval.low,
            row.iqm_interval.high,
        );
    }
    if !aggregate.left_out.is_empty() {
        let named: Vec<String> = aggregate
            .left_out
            .iter()
            .map(|(task, why)| format!("{task} ({why})"))
            .collect();
        let _ = writeln!(out, "\nLeft out of the aggregate: {}.", named.join("; "));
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

    /// A run of `returns` evaluations (shared with the submodules' tests).
    pub(super) fn run(task: &str, algo: &str, seed: i64, draws: i64, returns: &[f64]) -> Run {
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
                robot: None,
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

    /// One group per (task, algo) of single-evaluation runs with these final returns.
    fn finals(cells: &[(&str, &str, &[f64])]) -> Vec<Group> {
        let runs: Vec<Run> = cells
            .iter()
            .flat_map(|(task, algo, returns)| {
                returns
                    .iter()
                    .enumerate()
                    .map(|(seed, &r)| run(task, algo, seed as i64, 1, &[r]))
            })
            .collect();
        groups(&runs)
    }

    #[test]
    fn every_cell_gets_bootstrap_improvement_and_power() {
        let groups = finals(&[
            ("T", "sac", &[1.0, 2.0, 3.0]),
            ("T", "sac-be", &[4.0, 6.0, 8.0]),
            ("T", "sac-qu", &[2.0]),
        ]);
        let table = markdown(&groups, "sac", 1);
        let lines: Vec<&str> = table.lines().collect();
        assert!(lines[0].contains(
            "| Δ vs sac [Welch 95 % CI] | bootstrap 95 % CI | P(> sac) | seeds for 80 % power |"
        ));
        let columns =
            |line: &str| -> Vec<String> { line.split('|').map(|c| c.trim().to_string()).collect() };
        let sac = columns(lines[2]);
        assert_eq!(sac[5..9], ["—", "—", "—", "—"], "{table}");
        // sac-be: Δ = 4; every pair of runs improves; σ² pooled = 5/2, so 15.68 · 2.5 / 16 = 2.45
        // rounds up to 3 seeds.
        let be = columns(lines[3]);
        assert_eq!(be[4], "6.0 ± 2.0");
        let d = welch(&[4.0, 6.0, 8.0], &[1.0, 2.0, 3.0], 0.95);
        assert_eq!(be[5], format!("+4.0 [{:+.1}, {:+.1}]", d.low, d.high));
        let ci = bootstrap_difference(&[4.0, 6.0, 8.0], &[1.0, 2.0, 3.0], RESAMPLES, 0.95);
        assert_eq!(be[6], format!("[{:+.1}, {:+.1}]", ci.low, ci.high));
        assert!(d.low < ci.low && ci.low < 4.0 && 4.0 < ci.high && ci.high < d.high);
        assert_eq!(be[7..9], ["1.00", "3"], "{table}");
        // One seed: no interval and no power, but pairs still count (2 > 1, 2 = 2, 2 < 3).
        let qu = columns(lines[4]);
        assert_eq!(qu[5..9], ["+0.0 [n < 2]", "n < 2", "0.50", "—"], "{table}");
        // The output is a function of the runs alone.
        assert_eq!(table, markdown(&groups, "sac", 1));
    }

    #[test]
    fn escape_rates_with_fishers_test() {
        let groups = finals(&[
            ("Hopper-v4", "sac", &[300.0, 310.0, 320.0]),
            ("Hopper-v4", "sac-be", &[500.0, 600.0, 700.0]),
            // 450 itself did not escape: above the threshold means above.
            ("Hopper-v4", "sac-qu", &[450.0, 500.0, 460.0]),
            ("Swimmer-v4", "sac", &[1000.0]),
        ]);
        let table = escape_markdown(&groups, "Hopper-v4", 450.0, "sac", 1);
        assert_eq!(
            table,
            "| task | method | seeds | final return > 450 | escape rate | Fisher p vs sac (two-sided) |\n\
             |---|---|---:|---:|---:|---:|\n\
             | Hopper-v4 | sac | 3 | 0 / 3 | 0.00 | — |\n\
             | Hopper-v4 | sac-be | 3 | 3 / 3 | 1.00 | 0.100 |\n\
             | Hopper-v4 | sac-qu | 3 | 2 / 3 | 0.67 | 0.400 |\n"
        );
        // Small p in three significant digits: 8 of 8 against 0 of 8.
        let groups = finals(&[("T", "sac", &[0.0; 8]), ("T", "sac-be", &[1.0; 8])]);
        let table = escape_markdown(&groups, "T", 0.5, "sac", 1);
        assert!(
            table.contains("| T | sac-be | 8 | 8 / 8 | 1.00 | 1.55e-4 |"),
            "{table}"
        );
    }

    #[test]
    fn the_aggregate_normalises_by_sb3_and_pools_tasks() {
        let groups = finals(&[
            ("A", "sac", &[50.0, 100.0]),
            ("A", "sac-be", &[150.0]),
            ("A", "sb3-sac", &[100.0, 100.0]),
            ("B", "sac", &[200.0, 400.0]),
            ("B", "sac-be", &[300.0]),
            ("B", "sb3-sac", &[200.0, 200.0]),
            ("C", "sac", &[1.0]),
            ("D", "sac", &[1.0]),
            ("D", "sb3-sac", &[-5.0]),
        ]);
        let aggregate = aggregate(&groups, "sac", 1);
        assert_eq!(
            aggregate.left_out,
            [
                ("C".to_string(), "no sb3-sac run to normalise by"),
                (
                    "D".to_string(),
                    "sb3-sac's mean final return is not above 0"
                ),
            ]
        );
        let methods: Vec<&str> = aggregate.rows.iter().map(|r| r.method.as_str()).collect();
        assert_eq!(methods, ["sac", "sac-be", "sb3-sac"]);
        let [sac, be, sb3] = &aggregate.rows[..] else {
            panic!()
        };
        // sac: 0.5, 1.0 (A) and 1.0, 2.0 (B): the IQM is the mean of the middle two.
        assert_eq!((sac.runs, sac.iqm), (4, 1.0));
        assert_eq!(sac.tasks, ["A", "B"]);
        assert!(sac.iqm_interval.contains(1.0) && sac.iqm_interval.low < sac.iqm_interval.high);
        assert_eq!(sac.improvement, None);
        // sac-be: 1.5 (A), 1.5 (B); P(> sac) is 1 on A and 1/2 on B.
        assert_eq!(be.iqm, 1.5);
        let (p, ci, tasks) = be.improvement.unwrap();
        assert_eq!((p, tasks), (0.75, 2));
        assert!(ci.contains(0.75) && ci.low < ci.high, "{ci:?}");
        // The reference normalises itself to 1 in every resample; P(> sac) = (3/4 + 1/4) / 2.
        assert_eq!(
            (sb3.iqm, sb3.iqm_interval),
            (
                1.0,
                Interval {
                    low: 1.0,
                    high: 1.0
                }
            )
        );
        assert_eq!(sb3.improvement.map(|(p, _, _)| p), Some(0.5));
        let table = aggregate_markdown(&aggregate, "sac");
        assert!(table.contains("| sac-be | A, B | 2 | 1.50 ["), "{table}");
        assert!(
            table.contains("| sb3-sac | A, B | 4 | 1.00 [1.00, 1.00] | 0.50 ["),
            "{table}"
        );
        assert!(table.ends_with(
            "\n\nLeft out of the aggregate: C (no sb3-sac run to normalise by); D (sb3-sac's mean final return is not above 0).\n"
        ), "{table}");
        assert_eq!(super::aggregate(&groups, "sac", 1), aggregate);
    }
}
