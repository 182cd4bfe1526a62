//! Learning curves of finished or running runs, like the paper's Figures 5 and 6: evaluation return
//! against environment steps, one panel per task, one line per method with the mean over seeds and
//! a band of one standard deviation.
//!
//! Owns reading runs for reporting (each run's `config.toml` for task, algo and seed, and the
//! evaluation rows of its `metrics.csv`), grouping them by (task, algo), and drawing PNG or SVG.
//! It reads runs leniently (unknown keys and columns are ignored, rows without an evaluation are
//! skipped) and never writes into a run directory; the image is written atomically.
use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;

/// Everything that can go wrong reading runs or drawing them.
#[derive(Debug, thiserror::Error)]
pub enum CurvesError {
    #[error(
        "{0} holds no run: expected a run directory with metrics.csv and config.toml, or a folder of them"
    )]
    NoRuns(PathBuf),
    #[error("cannot access {path}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {reason}")]
    Malformed { path: PathBuf, reason: String },
    #[error("nothing to plot: no runs were given")]
    Empty,
    #[error("{0}: no evaluation rows yet (column eval_return_mean is empty)")]
    NoEvaluations(PathBuf),
    #[error("cannot tell the image format of {0}: name it .png or .svg")]
    UnknownFormat(PathBuf),
    #[error(
        "no font for the plot's labels: install Debian's fonts-dejavu-core or set BEX_FONT to a .ttf file ({0})"
    )]
    Font(String),
    #[error("drawing {path} failed: {reason}")]
    Draw { path: PathBuf, reason: String },
}

/// One run's evaluation curve.
#[derive(Debug, Clone, PartialEq)]
pub struct RunCurve {
    pub dir: PathBuf,
    pub task: String,
    pub algo: String,
    pub seed: Option<u64>,
    /// (environment step, mean deterministic evaluation return), in step order.
    pub evaluations: Vec<(u64, f64)>,
}

/// Mean and spread over the seeds of one (task, algo) at each evaluated step.
#[derive(Debug, Clone, PartialEq)]
pub struct GroupCurve {
    pub task: String,
    pub algo: String,
    pub seeds: usize,
    /// (step, mean over seeds, population std over seeds), at the steps any seed evaluated.
    pub points: Vec<(u64, f64, f64)>,
}

/// Reads every run under `paths`: each path is a run directory or a folder whose subdirectories
/// are runs. Runs are returned sorted by directory.
pub fn load_runs(paths: &[PathBuf]) -> Result<Vec<RunCurve>, CurvesError> {
    let mut runs = Vec::new();
    for path in paths {
        let io = |source| CurvesError::Io {
            path: path.clone(),
            source,
        };
        if path.join("metrics.csv").is_file() {
            runs.push(load_run(path)?);
            continue;
        }
        let mut found = Vec::new();
        for entry in fs::read_dir(path).map_err(io)? {
            let dir = entry.map_err(io)?.path();
            if dir.join("metrics.csv").is_file() {
                found.push(dir);
            }
        }
        if found.is_empty() {
            return Err(CurvesError::NoRuns(path.clone()));
        }
        found.sort();
        for dir in found {
            runs.push(load_run(&dir)?);
        }
    }
    runs.sort_by(|a, b| a.dir.cmp(&b.dir));
    runs.dedup_by(|a, b| a.dir == b.dir);
    Ok(runs)
}

/// Reads one run directory.
pub fn load_run(dir: &Path) -> Result<RunCurve, CurvesError> {
    let config_path = dir.join("config.toml");
    let text = fs::read_to_string(&config_path).map_err(|source| CurvesError::Io {
        path: config_path.clone(),
        source,
    })?;
    let malformed = |reason: String| CurvesError::Malformed {
        path: config_path.clone(),
        reason,
    };
    let config: toml::Table = text.parse().map_err(|e: toml::de::Error| {
        // toml's message draws the line and a caret over several lines: one line for the user.
        let message = e
            .to_string()
            .split_whitespace()
            .collect::<Vec<_>>()
            .join(" ");
        malformed(format!("not TOML ({message})"))
    })?;
    let key = |name: &str| {
        config
            .get(name)
            .and_then(|v| v.as_str())
            .map(str::to_string)
            .ok_or_else(|| malformed(format!("has no string key `{name}`")))
    };
    let (task, algo) = (key("task")?, key("algo")?);
    let seed = config
        .get("seed")
        .and_then(|v| v.as_integer())
        .and_then(|s| u64::try_from(s).ok());
    let evaluations = read_evaluations(&dir.join("metrics.csv"))?;
    Ok(RunCurve {
        dir: dir.to_path_buf(),
        task,
        algo,
        seed,
        evaluations,
    })
}

/// The (step, eval_return_mean) rows of a metrics file; rows without an evaluation are skipped.
fn read_evaluations(path: &Path) -> Result<Vec<(u64, f64)>, CurvesError> {
    let malformed = |reason: String| CurvesError::Malformed {
        path: path.to_path_buf(),
        reason,
    };
    let mut reader = csv::ReaderBuilder::new()
        .flexible(true)
        .trim(csv::Trim::All)
        .from_path(path)
        .map_err(|e| malformed(e.to_string()))?;
    let headers = reader
        .headers()
        .map_err(|e| malformed(e.to_string()))?
        .clone();
    let column = |name: &str| {
        headers
            .iter()
            .position(|h| h == name)
            .ok_or_else(|| malformed(format!("has no column `{name}`")))
    };
    let (step_at, return_at) = (column("step")?, column("eval_return_mean")?);
    let mut evaluations = Vec::new();
    for (line, record) in reader.records().enumerate() {
        let record = record.map_err(|e| malformed(e.to_string()))?;
        let Some(value) = record.get(return_at).filter(|v| !v.is_empty()) else {
            continue;
        };
        let row = line + 2;
        let value: f64 = value.parse().map_err(|_| {
            malformed(format!(
                "row {row}: eval_return_mean `{value}` is not a number"
            ))
        })?;
        if !value.is_finite() {
            continue;
        }
        let step = record.get(step_at).unwrap_or_default();
        let step: u64 = step
            .parse()
            .map_err(|_| malformed(format!("row {row}: step `{step}` is not a whole number")))?;
        evaluations.push((step, value));
    }
    evaluations.sort_by_key(|&(step, _)| step);
    Ok(evaluations)
}

/// Groups runs by (task, algo) and summarises each evaluated step over the seeds that reached it.
pub fn group_curves(runs: &[RunCurve]) -> Vec<GroupCurve> {
    let mut groups: BTreeMap<(&str, &str), Vec<&RunCurve>> = BTreeMap::new();
    for run in runs {
        groups.entry((&run.task, &run.algo)).or_default().push(run);
    }
    groups
        .into_iter()
        .map(|((task, algo), members)| {
            let mut by_step: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
            for run in &members {
                for &(step, value) in &run.evaluations {
                    by_step.entry(step).or_default().push(value);
                }
            }
            let points = by_step
                .into_iter()
                .map(|(step, values)| {
                    let (mean, std) = mean_and_std(&values);
                    (step, mean, std)
                })
                .collect();
            GroupCurve {
                task: task.into(),
                algo: algo.into(),
                seeds: members.len(),
                points,
            }
        })
        .collect()
}

/// Population mean and standard deviation (divisor n), 0 spread for one value.
pub fn mean_and_std(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
    (mean, var.sqrt())
}

/// The paper's method names (Table 1) and a display order: model-free first, then MVE, then
/// the Stable-Baselines3 anchor.
pub fn method_name(algo: &str) -> (usize, String) {
    const KNOWN: [(&str, &str); 7] = [
        ("sac", "SAC"),
        ("sac-be", "SAC+BE"),
        ("sac-qu", "SAC+QU"),
        ("sac-mve", "SAC+MVE"),
        ("sac-mve-be", "SAC+MVE+BE"),
        ("sac-mve-qu", "SAC+MVE+QU"),
        // The external anchor, `scripts/sb3-anchor.sh`.
        ("sb3-sac", "SAC (SB3)"),
    ];
    KNOWN
        .iter()
        .position(|(id, _)| *id == algo)
        .map_or((KNOWN.len(), algo.to_string()), |i| {
            (i, KNOWN[i].1.to_string())
        })
}

/// The paper's colours where it has them (SAC red, BE blue, QU grey; Figures 5-6), MVE variants
/// in darker shades of the same; `None` for any other label (an ablation's settings).
fn method_colour(algo: &str) -> Option<RGBColor> {
    Some(match algo {
        "sac" => RGBColor(214, 39, 40),
        "sac-be" => RGBColor(31, 119, 180),
        "sac-qu" => RGBColor(127, 127, 127),
        "sac-mve" => RGBColor(140, 20, 20),
        "sac-mve-be" => RGBColor(10, 50, 120),
        "sac-mve-qu" => RGBColor(40, 40, 40),
        _ => return None,
    })
}

/// Colours for the other labels of a panel, in order: Tableau's qualitative palette without the
/// paper's red, blue and grey, so no two of the first seven share a colour.
const OTHER_COLOURS: [RGBColor; 7] = [
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// Draws the curves of `runs` to `out` (`.png` or `.svg`, by extension), one panel per task.
pub fn plot(runs: &[RunCurve], out: &Path) -> Result<(), CurvesError> {
    let format = out
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    if !matches!(format.as_deref(), Some("png" | "svg")) {
        return Err(CurvesError::UnknownFormat(out.to_path_buf()));
    }
    crate::preflight::output_path(out).map_err(|source| CurvesError::Io {
        path: out.to_path_buf(),
        source,
    })?;
    if runs.is_empty() {
        return Err(CurvesError::Empty);
    }
    if let Some(empty) = runs.iter().find(|r| r.evaluations.is_empty()) {
        return Err(CurvesError::NoEvaluations(empty.dir.clone()));
    }
    register_font()?;
    let groups = group_curves(runs);
    let mut tasks: Vec<&str> = groups.iter().map(|g| g.task.as_str()).collect();
    tasks.dedup();
    let cols = tasks.len().min(3);
    let rows = tasks.len().div_ceil(cols);
    let size = (520 * cols as u32, 400 * rows as u32);
    let draw_error = |reason: String| CurvesError::Draw {
        path: out.to_path_buf(),
        reason,
    };

    // The temporary file keeps the extension: the bitmap encoder picks the format by it.
    let mut drawing = None;
    let written = bex_core::export::replace_atomic(out, |tmp| {
        let drawn = if format.as_deref() == Some("svg") {
            let mut svg = String::new();
            let drawn = {
                let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
                draw(&root, &tasks, &groups, (rows, cols))
                    .and_then(|()| root.present().map_err(|e| e.to_string()))
            };
            drawn.map(|()| Some(svg))
        } else {
            let root = BitMapBackend::new(tmp, size).into_drawing_area();
            draw(&root, &tasks, &groups, (rows, cols))
                .and_then(|()| root.present().map_err(|e| e.to_string()))
                .map(|()| None)
        };
        match drawn {
            Ok(Some(svg)) => fs::write(tmp, svg),
            Ok(None) => Ok(()),
            // The bitmap encoder reports its file's I/O errors as text only: a full disk is
            // known by the OS error's number in it, and is the write's error, not the drawing's.
            Err(reason)
                if reason.contains("(os error 28)") || reason.contains("(os error 122)") =>
            {
                Err(std::io::Error::from_raw_os_error(28))
            }
            Err(reason) => {
                drawing = Some(reason);
                Err(std::io::Error::other("drawing failed"))
            }
        }
    });
    if let Some(reason) = drawing {
        return Err(draw_error(reason));
    }
    written.map_err(|source| CurvesError::Io {
        path: out.to_path_buf(),
        source,
    })
}

fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    tasks: &[&str],
    groups: &[GroupCurve],
    grid: (usize, usize),
) -> Result<(), String> {
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    root.fill(&WHITE).map_err(err)?;
    for (area, task) in root.split_evenly(grid).iter().zip(tasks) {
        let mut lines: Vec<&GroupCurve> = groups.iter().filter(|g| g.task == *task).collect();
        lines.sort_by_key(|g| method_name(&g.algo));
        let x_max = lines
            .iter()
            .flat_map(|g| g.points.iter())
            .fold(1.0f64, |x, &(step, _, _)| x.max(step as f64));
        let (y_lo, y_hi) = y_axis(&lines).map_err(|reason| format!("{task}: {reason}"))?;
        let mut chart = ChartBuilder::on(area)
            .caption(*task, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(64)
            .build_cartesian_2d(0.0..x_max, y_lo..y_hi)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("environment steps")
            .y_desc("evaluation return")
            .x_label_formatter(&|x| format_steps(*x))
            .y_label_formatter(&|y| trim(*y))
            .light_line_style(WHITE.mix(0.0))
            .draw()
            .map_err(err)?;
        let mut others = OTHER_COLOURS.iter().cycle();
        for group in &lines {
            let colour = method_colour(&group.algo)
                .or_else(|| others.next().copied())
                .unwrap_or(BLACK);
            let upper = group.points.iter().map(|&(s, m, sd)| (s as f64, m + sd));
            let lower = group
                .points
                .iter()
                .rev()
                .map(|&(s, m, sd)| (s as f64, m - sd));
            chart
                .draw_series(std::iter::once(Polygon::new(
                    upper.chain(lower).collect::<Vec<_>>(),
                    colour.mix(0.2).filled(),
                )))
                .map_err(err)?;
            let label = format!("{} (n={})", method_name(&group.algo).1, group.seeds);
            chart
                .draw_series(LineSeries::new(
                    group.points.iter().map(|&(s, m, _)| (s as f64, m)),
                    colour.stroke_width(2),
                ))
                .map_err(err)?
                .label(label)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK.mix(0.3))
            .draw()
            .map_err(err)?;
    }
    Ok(())
}

/// The widest evaluation return an axis may span. plotters computes its tick marks from the range,
/// and a range whose width overflows an f64 (returns near +-1e308, a mean or spread over seeds
/// that overflows) makes that search loop for ever; such a curve is an error instead.
const MAX_AXIS_SPAN: f64 = 1e300;

/// The y range of one panel: every band (mean +- std over seeds) with 5 % padding, or why the
/// values cannot be drawn.
fn y_axis(lines: &[&GroupCurve]) -> Result<(f64, f64), String> {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for &(_, mean, std) in lines.iter().flat_map(|g| g.points.iter()) {
        lo = lo.min(mean - std);
        hi = hi.max(mean + std);
    }
    let pad = ((hi - lo) * 0.05).max(1.0);
    let (lo, hi) = (lo - pad, hi + pad);
    if lo.is_finite() && hi.is_finite() && hi - lo <= MAX_AXIS_SPAN {
        Ok((lo, hi))
    } else {
        Err(format!(
            "evaluation returns (mean +- std over seeds) from {lo:e} to {hi:e} span more than \
             an axis can draw ({MAX_AXIS_SPAN:e})"
        ))
    }
}

/// 1.2e6 as "1.2M", 50000 as "50k": the paper's axes count millions of steps.
fn format_steps(x: f64) -> String {
    if x >= 1e6 {
        format!("{}M", trim(x / 1e6))
    } else if x >= 1e3 {
        format!("{}k", trim(x / 1e3))
    } else {
        trim(x)
    }
}

fn trim(x: f64) -> String {
    let s = format!("{x:.2}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

/// plotters' `ab_glyph` text needs a registered font; there is no system font lookup, so load
/// one file once per process (`BEX_FONT`, else Debian's DejaVu Sans from fonts-dejavu-core).
fn register_font() -> Result<(), CurvesError> {
    static REGISTERED: OnceLock<Result<(), String>> = OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            let path = std::env::var_os("BEX_FONT")
                .map(PathBuf::from)
                .unwrap_or_else(|| {
                    PathBuf::from("/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf")
                });
            let bytes = fs::read(&path).map_err(|e| format!("{}: {e}", path.display()))?;
            // plotters keeps fonts for the life of the process and wants them 'static.
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
                .map_err(|_| format!("{} is not a TrueType/OpenType font", path.display()))
        })
        .clone()
        .map_err(CurvesError::Font)
}

/// Writes `bytes` to `path` atomically ([`bex_core::export::write_atomic`]).
pub(crate) fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), CurvesError> {
    bex_core::export::write_atomic(path, bytes).map_err(|source| CurvesError::Io {
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// Writes a run directory as the training loop does (extra columns and keys included).
    pub(crate) fn write_run(
        root: &Path,
        name: &str,
        task: &str,
        algo: &str,
        seed: u64,
        evals: &[(u64, f64)],
    ) -> PathBuf {
        let dir = root.join(name);
        fs::create_dir_all(&dir).unwrap();
        fs::write(
            dir.join("config.toml"),
            format!("task = \"{task}\"\nalgo = \"{algo}\"\nseed = {seed}\nsteps = 100000\nhidden = [256, 256]\n"),
        )
        .unwrap();
        let mut csv = String::from("step,eval_return_mean,eval_return_std,episode_return,alpha\n");
        for &(step, value) in evals {
            // A training row without an evaluation, then the evaluation row.
            csv.push_str(&format!("{},,,12.5,0.3\n", step.saturating_sub(1)));
            csv.push_str(&format!("{step},{value},1.0,,0.3\n"));
        }
        fs::write(dir.join("metrics.csv"), csv).unwrap();
        dir
    }

    pub(crate) fn temp_dir(tag: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("bex-{tag}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn runs_group_by_task_and_algo_with_mean_and_std_over_seeds() {
        let root = temp_dir("plot-group");
        write_run(
            &root,
            "a0",
            "Hopper-v4",
            "sac",
            0,
            &[(10_000, 100.0), (20_000, 200.0)],
        );
        write_run(
            &root,
            "a1",
            "Hopper-v4",
            "sac",
            1,
            &[(10_000, 300.0), (20_000, 400.0)],
        );
        write_run(&root, "b0", "Hopper-v4", "sac-be", 0, &[(10_000, 50.0)]);
        let runs = load_runs(std::slice::from_ref(&root)).unwrap();
        assert_eq!(runs.len(), 3);
        assert_eq!(runs[0].evaluations, vec![(10_000, 100.0), (20_000, 200.0)]);
        assert_eq!(runs[1].seed, Some(1));
        let groups = group_curves(&runs);
        assert_eq!(groups.len(), 2);
        assert_eq!((groups[0].algo.as_str(), groups[0].seeds), ("sac", 2));
        assert_eq!(
            groups[0].points,
            vec![(10_000, 200.0, 100.0), (20_000, 300.0, 100.0)]
        );
        assert_eq!(groups[1].points, vec![(10_000, 50.0, 0.0)]);
        fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn png_and_svg_are_written_and_unknown_formats_rejected() {
        let root = temp_dir("plot-draw");
        for seed in 0..2 {
            let evals: Vec<_> = (1..=5)
                .map(|i| (i * 10_000, (i * i) as f64 + seed as f64 * 3.0))
                .collect();
            write_run(
                &root,
                &format!("cheetah-sac-{seed}"),
                "HalfCheetah-v4",
                "sac",
                seed,
                &evals,
            );
            write_run(
                &root,
                &format!("cheetah-be-{seed}"),
                "HalfCheetah-v4",
                "sac-be",
                seed,
                &evals,
            );
            write_run(
                &root,
                &format!("hopper-{seed}"),
                "Hopper-v4",
                "sac-qu",
                seed,
                &evals,
            );
        }
        let runs = load_runs(std::slice::from_ref(&root)).unwrap();
        let svg = root.join("curves.svg");
        plot(&runs, &svg).unwrap();
        let text = fs::read_to_string(&svg).unwrap();
        assert!(
            text.starts_with("<svg")
                && text.contains("HalfCheetah-v4")
                && text.contains("SAC+BE (n=2)")
        );
        let png = root.join("curves.png");
        plot(&runs, &png).unwrap();
        assert_eq!(&fs::read(&png).unwrap()[..4], b"\x89PNG");
        let leftovers: Vec<_> = fs::read_dir(&root)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().contains(".tmp"))
            .collect();
        assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
        assert!(matches!(
            plot(&runs, &root.join("curves.jpg")),
            Err(CurvesError::UnknownFormat(_))
        ));
        assert!(matches!(plot(&[], &svg), Err(CurvesError::Empty)));
        fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn a_folder_without_runs_and_a_bad_metrics_file_are_clear_errors() {
        let root = temp_dir("plot-errors");
        assert!(matches!(
            load_runs(std::slice::from_ref(&root)),
            Err(CurvesError::NoRuns(_))
        ));
        let dir = write_run(&root, "r", "Hopper-v4", "sac", 0, &[(10_000, 1.0)]);
        fs::write(
            dir.join("metrics.csv"),
            "step,eval_return_mean\n10000,abc\n",
        )
        .unwrap();
        let err = load_runs(std::slice::from_ref(&dir))
            .unwrap_err()
            .to_string();
        assert!(err.contains("row 2") && err.contains("abc"), "{err}");
        fs::write(dir.join("metrics.csv"), "step,loss\n1,0.5\n").unwrap();
        let err = load_runs(std::slice::from_ref(&dir))
            .unwrap_err()
            .to_string();
        assert!(err.contains("eval_return_mean"), "{err}");
        fs::write(dir.join("config.toml"), "seed = 3\n").unwrap();
        let err = load_runs(&[dir]).unwrap_err().to_string();
        assert!(err.contains("`task`"), "{err}");
        fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn step_labels_count_thousands_and_millions() {
        assert_eq!(format_steps(1_200_000.0), "1.2M");
        assert_eq!(format_steps(50_000.0), "50k");
        assert_eq!(format_steps(0.0), "0");
    }
}
