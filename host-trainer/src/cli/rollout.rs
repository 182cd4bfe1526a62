//! `bex rollout`: step a task from a given state with given actions and print every step as JSON
//! Lines, for checking and debugging tasks against Gymnasium.
//!
//! Every input is read and checked before the first step, so a mistake in any line of the
//! actions file stops the command before anything is written.
use crate::tasks::{self, Step};
use anyhow::{Context, Result, anyhow, bail};
use serde::Deserialize;
use serde::ser::{Serialize, SerializeMap, SerializeStruct, Serializer};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct Args {
    /// Gymnasium id of the task, e.g. HalfCheetah-v4.
    #[arg(long)]
    task: String,
    /// JSON file {"qpos": [...], "qvel": [...]}: the initial state, imposed the way Gymnasium's
    /// set_state does after a reset. Without it the task resets with --seed.
    #[arg(long)]
    init: Option<PathBuf>,
    /// CSV file with one action per line, its values separated by commas.
    #[arg(long)]
    actions: PathBuf,
    /// Seed of the reset noise when there is no --init.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Write the JSON Lines to this file (atomically) instead of stdout.
    #[arg(long)]
    out: Option<PathBuf>,
}

/// The state file: qpos and qvel as Gymnasium's `set_state` takes them.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct State {
    pub qpos: Vec<f64>,
    pub qvel: Vec<f64>,
}

pub fn run(args: Args) -> Result<()> {
    let mut task = tasks::make(&args.task)?;
    let actions = read_actions(&args.actions, task.info().action_dim, task.info().id)?;
    match &args.init {
        Some(path) => {
            let state = read_state(path)?;
            task.set_state(&state.qpos, &state.qvel)
                .map_err(|e| anyhow!("{}: {e}", path.display()))?;
        }
        None => {
            task.reset(Some(args.seed));
        }
    }
    let steps = actions
        .iter()
        .map(|action| task.step(action))
        .collect::<Result<Vec<_>, _>>()?;
    match &args.out {
        Some(path) => write_atomically(path, |out| write_lines(out, &steps)),
        None => {
            let mut out = std::io::stdout().lock();
            write_lines(&mut out, &steps).context("could not write to stdout")
        }
    }
}

/// A whole input file, refused past [`crate::preflight::MAX_TEXT_INPUT`] bytes.
fn read_input(path: &Path, what: &str) -> Result<String> {
    crate::preflight::read_text_bounded(path, crate::preflight::MAX_TEXT_INPUT)
        .map_err(|e| anyhow!("could not read {what} {}: {e}", path.display()))
}

fn read_state(path: &Path) -> Result<State> {
    parse_state(
        &read_input(path, "the state file")?,
        &path.display().to_string(),
    )
}

fn read_actions(path: &Path, width: usize, id: &str) -> Result<Vec<Vec<f32>>> {
    let text = read_input(path, "the actions file")?;
    parse_actions(&text, &path.display().to_string(), width, id)
}

/// A state file's text (`source` names it in errors); public for the fuzz target.
pub fn parse_state(text: &str, source: &str) -> Result<State> {
    serde_json::from_str(text).map_err(|e| {
        anyhow!("{source} is not a state file {{\"qpos\": [...], \"qvel\": [...]}}: {e}")
    })
}

/// An actions file's text: one action of `width` finite values per non-empty line (`source`
/// names the file and `id` the task in errors); public for the fuzz target.
pub fn parse_actions(text: &str, source: &str, width: usize, id: &str) -> Result<Vec<Vec<f32>>> {
    let mut actions = Vec::new();
    for (number, line) in text
        .lines()
        .enumerate()
        .map(|(i, line)| (i + 1, line.trim()))
    {
        if line.is_empty() {
            continue;
        }
        let action = line
            .split(',')
            .map(|value| {
                let value = value.trim();
                value
                    .parse::<f32>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| {
                        anyhow!("{source} line {number}: '{value}' is not a finite number")
                    })
            })
            .collect::<Result<Vec<f32>>>()?;
        if action.len() != width {
            bail!(
                "{source} line {number}: {id} takes actions of {width} values, got {}",
                action.len()
            );
        }
        actions.push(action);
    }
    Ok(actions)
}

/// One JSON Lines record. serde_json prints f64 in the shortest form that parses back to the
/// same value, so every float round-trips exactly.
struct Line<'a>(&'a Step);

impl Serialize for Line<'_> {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut line = serializer.serialize_struct("Step", 5)?;
        line.serialize_field("obs", &self.0.obs)?;
        line.serialize_field("reward", &self.0.reward)?;
        line.serialize_field("terminated", &self.0.terminated)?;
        line.serialize_field("truncated", &self.0.truncated)?;
        line.serialize_field("info", &Info(&self.0.info))?;
        line.end()
    }
}

/// The info breakdown as a JSON object in Gymnasium's key order.
struct Info<'a>(&'a [(&'static str, f64)]);

impl Serialize for Info<'_> {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut map = serializer.serialize_map(Some(self.0.len()))?;
        for (key, value) in self.0 {
            map.serialize_entry(key, value)?;
        }
        map.end()
    }
}

fn write_lines(out: &mut impl Write, steps: &[Step]) -> Result<()> {
    let mut out = BufWriter::new(out);
    for step in steps {
        serde_json::to_writer(&mut out, &Line(step))?;
        out.write_all(b"\n")?;
    }
    out.flush()?;
    Ok(())
}

/// Writes `path` through [`bex_core::export::replace_atomic`], so the file is either complete or
/// absent.
fn write_atomically(path: &Path, write: impl FnOnce(&mut File) -> Result<()>) -> Result<()> {
    // An I/O error stays one (a full disk then becomes `DiskFull` naming `path`).
    bex_core::export::replace_atomic(path, |tmp| {
        write(&mut File::create(tmp)?).map_err(|e| match e.downcast::<std::io::Error>() {
            Ok(io) => io,
            Err(e) => match e.downcast::<serde_json::Error>() {
                Ok(json) => json.into(),
                Err(e) => std::io::Error::other(format!("{e:#}")),
            },
        })
    })
    .with_context(|| format!("could not write {}", path.display()))
}
