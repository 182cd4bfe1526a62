//! The paper's Table 1 side by side with bex's runs: the paper's numbers are data (a TOML file,
//! `docs/paper-table1.toml`, transcribed from the paper), and [`markdown`] prints them in the
//! paper's layout (methods as rows, tasks as columns) with, in each cell, bex's final return over
//! the runs given: mean ± sample standard deviation over seeds of the mean of each run's last K
//! evaluations, the seeds and the training steps, or "not run".
//!
//! The two ± are not the same statistic: the paper's is its own (its caption: "averaged
//! performance over the last 10 evaluation results"; `bex table` reads it as the spread of every
//! pooled evaluation), bex's is over seeds only, as the rest of `bex compare`. Nor, unless the
//! steps say so, the same budget (the paper: 2e6 steps model-free, 1.2e6 model-based).
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use serde::Deserialize;

use super::{CompareError, Group, mean_and_sample_std};
use crate::config::Algo;
use crate::plot::method_name;

/// A task's name in the paper is bex's without this suffix (`Hopper` is `Hopper-v4`).
pub const TASK_VERSION: &str = "-v4";

/// The paper's table as transcribed.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperTable {
    /// Where the numbers come from.
    pub source: String,
    /// What a cell's mean and ± are, in the paper's words.
    pub statistic: String,
    /// The columns, in the paper's order.
    pub tasks: Vec<String>,
    /// The rows, in the paper's order, by the names `bex table` gives bex's algos (`SAC+BE`).
    pub methods: Vec<String>,
    /// `cells.<method>.<task>`; a cell the paper gives as N/A is absent.
    pub cells: BTreeMap<String, BTreeMap<String, PaperValue>>,
}

/// One number of the paper's table, "9200.0 ± 2258.5".
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperValue {
    pub mean: f64,
    pub sd: f64,
}

/// The bex algo the paper's method `name` is (`SAC+MVE+BE` is `sac-mve-be`).
pub fn algo_of(name: &str) -> Option<Algo> {
    Algo::ALL
        .into_iter()
        .find(|a| method_name(a.name()).1 == name)
}

/// Reads and checks a paper table: every cell's method and task among the listed ones, every
/// method a bex algo.
pub fn load(path: &Path) -> Result<PaperTable, CompareError> {
    let malformed = |reason: String| CompareError::Malformed {
        path: path.to_path_buf(),
        reason,
    };
    let text = std::fs::read_to_string(path).map_err(|source| CompareError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let table: PaperTable =
        toml::from_str(&text).map_err(|e: toml::de::Error| malformed(e.message().to_string()))?;
    for method in &table.methods {
        if algo_of(method).is_none() {
            return Err(malformed(format!("method {method} is none of bex's algos")));
        }
    }
    for (method, row) in &table.cells {
        if !table.methods.contains(method) {
            return Err(malformed(format!("cells.{method}: not in `methods`")));
        }
        if let Some(task) = row.keys().find(|t| !table.tasks.contains(t)) {
            return Err(malformed(format!("cells.{method}.{task}: not in `tasks`")));
        }
    }
    Ok(table)
}

/// `100000` as `100 000`.
fn grouped(n: i64) -> String {
    let digits = n.unsigned_abs().to_string();
    let mut out = String::new();
    for (i, c) in digits.chars().enumerate() {
        if i > 0 && (digits.len() - i).is_multiple_of(3) {
            out.push(' ');
        }
        out.push(c);
    }
    if n < 0 { format!("-{out}") } else { out }
}

/// bex's side of a cell: "3318.0 ± 621.8 (3 seeds, 100 000 steps)".
fn bex_value(group: &Group, last: usize) -> String {
    let finals = group.final_returns(last);
    let (mean, sd) = mean_and_sample_std(&finals);
    let steps: Vec<Option<i64>> = group
        .runs
        .iter()
        .map(|r| r.config.get("steps").and_then(toml::Value::as_integer))
        .collect();
    let steps = match steps[0] {
        Some(s) if steps.iter().all(|&t| t == Some(s)) => format!(", {} steps", grouped(s)),
        _ if steps.iter().all(Option::is_none) => String::new(),
        _ => ", steps vary".to_string(),
    };
    let seeds = finals.len();
    let plural = if seeds == 1 { "" } else { "s" };
    format!("{mean:.1} ± {sd:.1} ({seeds} seed{plural}{steps})")
}

/// The paper's table with bex's final returns beside each value, as one Markdown table: rows the
/// paper's methods, columns its tasks, each cell "paper 9200.0 ± 2258.5; bex 3318.0 ± 621.8 (3
/// seeds, 100 000 steps)", "N/A" where the paper has no value and "not run" where bex has no run.
/// Runs of other tasks and algos (the SB3 anchor) are not in it. An error when one cell's runs are
/// of several settings (an ablation's): the cell would not be one experiment.
pub fn markdown(paper: &PaperTable, groups: &[Group], last: usize) -> Result<String, CompareError> {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "| Method (paper; bex: mean ± sd over seeds) | {} |",
        paper.tasks.join(" | ")
    );
    let _ = writeln!(out, "|---|{}", "---:|".repeat(paper.tasks.len()));
    for method in &paper.methods {
        let algo = algo_of(method).map_or("", Algo::name);
        let mut cells = Vec::new();
        for task in &paper.tasks {
            let bex_task = format!("{task}{TASK_VERSION}");
            let ran: Vec<&Group> = groups
                .iter()
                .filter(|g| g.task == bex_task && g.algo == algo)
                .collect();
            let bex = match ran[..] {
                [] => "not run".to_string(),
                [group] => format!("bex {}", bex_value(group, last)),
                _ => {
                    return Err(CompareError::Ambiguous {
                        task: bex_task,
                        labels: ran.iter().map(|g| g.label()).collect(),
                    });
                }
            };
            let theirs = match paper.cells.get(method).and_then(|row| row.get(task)) {
                Some(v) => format!("paper {:.1} ± {:.1}", v.mean, v.sd),
                None => "paper N/A".to_string(),
            };
            cells.push(format!("{theirs}; {bex}"));
        }
        let _ = writeln!(out, "| {method} | {} |", cells.join(" | "));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    const TABLE: &str = r#"
source = "test"
statistic = "test"
tasks = ["Swimmer", "Hopper"]
methods = ["SAC", "SAC+BE", "SAC+MVE"]

[cells.SAC]
Swimmer = { mean = 68.2, sd = 7.7 }
Hopper = { mean = 776.1, sd = 242.8 }

[cells."SAC+BE"]
Swimmer = { mean = 140.4, sd = 9.9 }
Hopper = { mean = 475.2, sd = 104.4 }

[cells."SAC+MVE"]
Swimmer = { mean = 1.0, sd = 2.0 }
"#;

    fn group(task: &str, algo: &str, settings: &[&str], finals: &[f64]) -> Group {
        let runs = finals
            .iter()
            .enumerate()
            .map(|(seed, &f)| {
                let mut run = crate::compare::tests::run(task, algo, seed as i64, 1, &[f]);
                run.config.insert("steps".into(), 100_000.into());
                run
            })
            .collect();
        Group {
            task: task.into(),
            algo: algo.into(),
            settings: settings.iter().map(|s| s.to_string()).collect(),
            runs,
        }
    }

    fn write(text: &str) -> PathBuf {
        let path = std::env::temp_dir().join(format!(
            "bex-paper-{}-{}.toml",
            std::process::id(),
            text.len()
        ));
        std::fs::write(&path, text).unwrap();
        path
    }

    #[test]
    fn algos_map_to_the_papers_methods() {
        assert_eq!(algo_of("SAC"), Some(Algo::Sac));
        assert_eq!(algo_of("SAC+MVE+BE"), Some(Algo::SacMveBe));
        assert_eq!(algo_of("SAC+QU"), Some(Algo::SacQu));
        assert_eq!(algo_of("SAC (SB3)"), None);
        assert_eq!(grouped(100_000), "100 000");
        assert_eq!(grouped(1_200_000), "1 200 000");
        assert_eq!(grouped(999), "999");
    }

    #[test]
    fn cells_show_both_sides_in_the_papers_layout() {
        let path = write(TABLE);
        let paper = load(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        let groups = vec![
            group("Hopper-v4", "sac", &[], &[338.1, 331.6, 319.1]),
            group("Hopper-v4", "sb3-sac", &[], &[500.0]),
            group("Swimmer-v4", "sac-be", &[], &[40.0]),
        ];
        let table = markdown(&paper, &groups, 10).unwrap();
        let lines: Vec<&str> = table.lines().collect();
        assert_eq!(lines.len(), 5, "{table}");
        assert_eq!(
            lines[0],
            "| Method (paper; bex: mean ± sd over seeds) | Swimmer | Hopper |"
        );
        assert_eq!(
            lines[2],
            "| SAC | paper 68.2 ± 7.7; not run | paper 776.1 ± 242.8; bex 329.6 ± 9.7 (3 seeds, 100 000 steps) |"
        );
        assert_eq!(
            lines[3],
            "| SAC+BE | paper 140.4 ± 9.9; bex 40.0 ± 0.0 (1 seed, 100 000 steps) | paper 475.2 ± 104.4; not run |"
        );
        assert_eq!(
            lines[4],
            "| SAC+MVE | paper 1.0 ± 2.0; not run | paper N/A; not run |"
        );
        // One cell of two settings is not one experiment.
        let ablation = vec![
            group("Swimmer-v4", "sac-be", &["draws=1"], &[40.0]),
            group("Swimmer-v4", "sac-be", &["draws=5"], &[30.0]),
        ];
        let err = markdown(&paper, &ablation, 10).unwrap_err().to_string();
        assert!(err.contains("sac-be draws=1, sac-be draws=5"), "{err}");
    }

    #[test]
    fn a_table_naming_what_it_does_not_list_is_refused() {
        for (bad, reason) in [
            (
                TABLE.replace("methods = [\"SAC\", ", "methods = ["),
                "cells.SAC: not in `methods`",
            ),
            (
                TABLE.replace("Hopper = { mean = 776.1", "Ant = { mean = 776.1"),
                "cells.SAC.Ant: not in `tasks`",
            ),
            (
                TABLE.replace("\"SAC+MVE\"]", "\"SAC+XYZ\"]"),
                "method SAC+XYZ is none",
            ),
            (
                TABLE.replace("sd = 7.7", "sd = 7.7, bold = true"),
                "unknown field",
            ),
        ] {
            let path = write(&bad);
            let err = load(&path).unwrap_err().to_string();
            std::fs::remove_file(&path).unwrap();
            assert!(err.contains(reason), "{err}");
        }
    }

    #[test]
    fn the_committed_table_is_the_papers() {
        // docs/paper-table1.toml, transcribed from the paper's Table 1 (six methods, five tasks,
        // six N/A cells).
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/paper-table1.toml");
        let paper = load(&path).unwrap();
        assert_eq!(
            paper.tasks,
            ["HalfCheetah", "Swimmer", "Ant", "Hopper", "Walker2d"]
        );
        assert_eq!(
            paper.methods,
            [
                "SAC",
                "SAC+BE",
                "SAC+QU",
                "SAC+MVE",
                "SAC+MVE+BE",
                "SAC+MVE+QU"
            ]
        );
        let cells: usize = paper.cells.values().map(BTreeMap::len).sum();
        assert_eq!(cells, 30 - 6);
        let at = |m: &str, t: &str| paper.cells.get(m).and_then(|r| r.get(t)).copied();
        let value = |mean, sd| Some(PaperValue { mean, sd });
        assert_eq!(at("SAC", "HalfCheetah"), value(9200.0, 2258.5));
        assert_eq!(at("SAC", "Ant"), value(-151.5, 251.8));
        assert_eq!(at("SAC+BE", "Hopper"), value(475.2, 104.4));
        assert_eq!(at("SAC+QU", "Walker2d"), value(226.0, 146.8));
        assert_eq!(at("SAC+MVE", "Swimmer"), None);
        assert_eq!(at("SAC+MVE+BE", "Ant"), value(2382.0, 2185.3));
        assert_eq!(at("SAC+MVE+QU", "Hopper"), None);
        assert_eq!(at("SAC+MVE+QU", "Walker2d"), value(1369.7, 1277.7));
    }
}
