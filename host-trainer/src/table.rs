//! The paper's Table 1: "averaged performance over the last 10 evaluation results", per method and
//! task, as Markdown (the highest mean of each task in bold, N/A where a method was not run) and CSV.
//!
//! Owns the summary statistic only; runs are read by [`crate::plot::load_runs`]. A cell pools the
//! last K evaluations (eval_return_mean) of every seed of that (task, method): its mean is the
//! average of the seeds' last-K means, its spread the population std of the pool, so it holds the
//! spread over time and over seeds, as the paper's wide intervals suggest. Never writes into a run.
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use crate::plot::{CurvesError, RunCurve, mean_and_std, method_name, write_atomically};

/// One cell of the table.
#[derive(Debug, Clone, PartialEq)]
pub struct Cell {
    pub task: String,
    pub algo: String,
    /// Seeds (runs) pooled.
    pub seeds: usize,
    /// Evaluations pooled (at most K per seed).
    pub evaluations: usize,
    pub mean: f64,
    pub std: f64,
}

/// Which axis lists the tasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Layout {
    /// Methods as rows, tasks as columns (the paper's Table 1).
    Methods,
    /// Tasks as rows, methods as columns.
    Tasks,
}

/// Summarises every (task, algo) over the last `last` evaluations of each of its runs.
/// Runs without evaluations are an error: a table must not silently drop a seed.
pub fn cells(runs: &[RunCurve], last: usize) -> Result<Vec<Cell>, CurvesError> {
    let mut pools: BTreeMap<(&str, &str), (usize, Vec<f64>)> = BTreeMap::new();
    for run in runs {
        if run.evaluations.is_empty() {
            return Err(CurvesError::NoEvaluations(run.dir.clone()));
        }
        let tail = &run.evaluations[run.evaluations.len().saturating_sub(last)..];
        let pool = pools.entry((&run.task, &run.algo)).or_default();
        pool.0 += 1;
        pool.1.extend(tail.iter().map(|&(_, value)| value));
    }
    Ok(pools
        .into_iter()
        .map(|((task, algo), (seeds, values))| {
            let (mean, std) = mean_and_std(&values);
            Cell {
                task: task.into(),
                algo: algo.into(),
                seeds,
                evaluations: values.len(),
                mean,
                std,
            }
        })
        .collect())
}

/// The table as Markdown, in the paper's format ("9200.0 ± 2258.5", best mean per task in bold).
pub fn markdown(cells: &[Cell], layout: Layout) -> String {
    let mut tasks: Vec<&str> = cells.iter().map(|c| c.task.as_str()).collect();
    tasks.sort();
    tasks.dedup();
    let mut algos: Vec<&str> = cells.iter().map(|c| c.algo.as_str()).collect();
    algos.sort_by_key(|a| method_name(a));
    algos.dedup();
    let lookup: BTreeMap<(&str, &str), &Cell> = cells
        .iter()
        .map(|c| ((c.task.as_str(), c.algo.as_str()), c))
        .collect();
    let best: BTreeMap<&str, f64> = tasks
        .iter()
        .map(|&t| {
            let top = cells
                .iter()
                .filter(|c| c.task == t)
                .map(|c| c.mean)
                .fold(f64::NEG_INFINITY, f64::max);
            (t, top)
        })
        .collect();
    let cell = |task: &str, algo: &str| match lookup.get(&(task, algo)) {
        Some(c) if c.mean == best[task] => format!("**{:.1} ± {:.1}**", c.mean, c.std),
        Some(c) => format!("{:.1} ± {:.1}", c.mean, c.std),
        None => "N/A".to_string(),
    };
    let names: Vec<String> = algos.iter().map(|a| method_name(a).1).collect();
    let (corner, rows, cols): (&str, Vec<String>, Vec<String>) = match layout {
        Layout::Methods => (
            "Method",
            names.clone(),
            tasks.iter().map(|t| t.to_string()).collect(),
        ),
        Layout::Tasks => (
            "Task",
            tasks.iter().map(|t| t.to_string()).collect(),
            names.clone(),
        ),
    };
    let mut out = String::new();
    let _ = writeln!(out, "| {corner} | {} |", cols.join(" | "));
    let _ = writeln!(out, "|---|{}", "---|".repeat(cols.len()));
    for (r, row) in rows.iter().enumerate() {
        let values: Vec<String> = (0..cols.len())
            .map(|c| match layout {
                Layout::Methods => cell(tasks[c], algos[r]),
                Layout::Tasks => cell(tasks[r], algos[c]),
            })
            .collect();
        let _ = writeln!(out, "| {row} | {} |", values.join(" | "));
    }
    out
}

/// The cells as CSV, one row per (task, method).
pub fn csv(cells: &[Cell]) -> Result<String, csv::Error> {
    let mut writer = csv::Writer::from_writer(Vec::new());
    writer.write_record([
        "task",
        "method",
        "algo",
        "seeds",
        "evaluations",
        "mean",
        "std",
    ])?;
    for c in cells {
        writer.write_record([
            c.task.clone(),
            method_name(&c.algo).1,
            c.algo.clone(),
            c.seeds.to_string(),
            c.evaluations.to_string(),
            format!("{}", c.mean),
            format!("{}", c.std),
        ])?;
    }
    let bytes = writer.into_inner().map_err(|e| e.into_error())?;
    Ok(String::from_utf8(bytes).expect("the csv writer writes the UTF-8 it is given"))
}

/// Writes the CSV to `path` atomically.
pub fn write_csv(cells: &[Cell], path: &Path) -> Result<(), CurvesError> {
    let text = csv(cells).map_err(|e| CurvesError::Malformed {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    write_atomically(path, text.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plot::load_runs;
    use crate::plot::tests::{temp_dir, write_run};
    use std::fs;

    #[test]
    fn cells_pool_the_last_k_evaluations_of_every_seed() {
        let root = temp_dir("table-cells");
        // Seed 0's last two evaluations are 3, 4; seed 1's are 13, 14; the early 100s are ignored.
        write_run(
            &root,
            "s0",
            "Swimmer-v4",
            "sac-be",
            0,
            &[(1, 100.0), (2, 3.0), (3, 4.0)],
        );
        write_run(
            &root,
            "s1",
            "Swimmer-v4",
            "sac-be",
            1,
            &[(1, 100.0), (2, 13.0), (3, 14.0)],
        );
        write_run(&root, "q0", "Swimmer-v4", "sac", 0, &[(1, 1.0)]);
        let runs = load_runs(std::slice::from_ref(&root)).unwrap();
        let cells = cells(&runs, 2).unwrap();
        assert_eq!(cells.len(), 2);
        let be = cells.iter().find(|c| c.algo == "sac-be").unwrap();
        assert_eq!((be.seeds, be.evaluations), (2, 4));
        assert_eq!(be.mean, 8.5);
        // Population std of {3, 4, 13, 14}: sqrt(((5.5^2 + 4.5^2) * 2) / 4) = 5.02494...
        assert!((be.std - 25.25f64.sqrt()).abs() < 1e-12, "{}", be.std);
        fs::remove_dir_all(&root).unwrap();
    }

    fn sample_cells() -> Vec<Cell> {
        let cell = |task: &str, algo: &str, mean: f64| Cell {
            task: task.into(),
            algo: algo.into(),
            seeds: 3,
            evaluations: 30,
            mean,
            std: 2.0,
        };
        vec![
            cell("HalfCheetah-v4", "sac", 9200.0),
            cell("HalfCheetah-v4", "sac-be", 9747.7),
            cell("Swimmer-v4", "sac", 68.2),
            cell("Swimmer-v4", "sac-be", 140.4),
            cell("HalfCheetah-v4", "sac-mve", 9524.8),
        ]
    }

    #[test]
    fn markdown_follows_the_papers_layout_with_best_in_bold_and_na_for_missing() {
        let table = markdown(&sample_cells(), Layout::Methods);
        let lines: Vec<&str> = table.lines().collect();
        assert_eq!(lines[0], "| Method | HalfCheetah-v4 | Swimmer-v4 |");
        assert_eq!(lines[2], "| SAC | 9200.0 ± 2.0 | 68.2 ± 2.0 |");
        assert_eq!(lines[3], "| SAC+BE | **9747.7 ± 2.0** | **140.4 ± 2.0** |");
        assert_eq!(lines[4], "| SAC+MVE | 9524.8 ± 2.0 | N/A |");
        let transposed = markdown(&sample_cells(), Layout::Tasks);
        assert!(
            transposed.starts_with("| Task | SAC | SAC+BE | SAC+MVE |\n"),
            "{transposed}"
        );
        assert!(
            transposed.contains("| Swimmer-v4 | 68.2 ± 2.0 | **140.4 ± 2.0** | N/A |"),
            "{transposed}"
        );
    }

    #[test]
    fn csv_has_one_row_per_cell_and_is_written_atomically() {
        let root = temp_dir("table-csv");
        let path = root.join("table.csv");
        write_csv(&sample_cells(), &path).unwrap();
        let text = fs::read_to_string(&path).unwrap();
        let mut lines = text.lines();
        assert_eq!(
            lines.next(),
            Some("task,method,algo,seeds,evaluations,mean,std")
        );
        assert_eq!(lines.next(), Some("HalfCheetah-v4,SAC,sac,3,30,9200,2"));
        assert_eq!(text.lines().count(), 6);
        assert_eq!(
            fs::read_dir(&root).unwrap().count(),
            1,
            "no temporary file left behind"
        );
        fs::remove_dir_all(&root).unwrap();
    }
}
