//! `bex record`: videos of runs and exported policies, rendered headless (`bex-video`).
//!
//! Each source is a run directory (its latest checkpoint, or `--checkpoint`) or an exported file
//! (`.bexq` on the no_std core, `.bexf` float actor). Several sources make a grid, every panel
//! from the same episode seeds. `--mode exploring` runs a run's own training rule (SAC: a sample
//! of the squashed Gaussian; SAC+BE: N candidates and the bounded selection on the run's
//! ensemble) or a `.bexq`'s bounded exploration.
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use bex_video::{Actor, CameraChoice, ModelFile, Options, Panel};

use crate::config::{Config, Exploration};
use crate::eval::action_map;
use crate::exploration::Explorer;
use crate::run::{self, LoadedRun};
use crate::{nn, tasks};

#[derive(clap::Args)]
pub struct Args {
    /// Run directories (runs/<name>) and exported files (.bexq, .bexf); several make a grid.
    #[arg(required = true, value_name = "RUN_OR_MODEL")]
    sources: Vec<PathBuf>,
    /// The video: .gif, or .mp4 (needs ffmpeg).
    #[arg(long)]
    out: PathBuf,
    /// A checkpoint file of the run (one run only) [default: its latest].
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// `deterministic` (tanh(mu)) or `exploring` (the run's own rule; a .bexq's bounded exploration).
    #[arg(long, value_enum, default_value_t = ModeArg::Deterministic)]
    mode: ModeArg,
    /// One panel's width in pixels.
    #[arg(long, default_value_t = 480)]
    width: u32,
    /// One panel's height in pixels.
    #[arg(long, default_value_t = 480)]
    height: u32,
    /// Frames per second [default: the task's render_fps, at most 50 for a GIF].
    #[arg(long)]
    fps: Option<f64>,
    /// `default` (Gymnasium's camera, following the body), `free` (Gymnasium's, still), or a
    /// camera of the task's model file (e.g. `track`).
    #[arg(long, default_value = "default")]
    camera: String,
    /// Seed of the first episode's reset (episode k uses seed + k), the same in every panel.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Episodes, one after the other.
    #[arg(long, default_value_t = 1)]
    episodes: u64,
    /// Stop each episode after this many steps [default: the task's time limit].
    #[arg(long)]
    max_steps: Option<usize>,
    /// Panel titles, one per source in order [default: the run's name and step, or the file's name].
    #[arg(long = "title")]
    titles: Vec<String>,
    /// No step / return / mode text over the frames.
    #[arg(long)]
    no_overlay: bool,
    /// `fast`: no shadows, no multisampling (several times faster in software); `full`: MuJoCo's
    /// defaults, as Gymnasium renders.
    #[arg(long, value_enum, default_value_t = QualityArg::Fast)]
    quality: QualityArg,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum QualityArg {
    Fast,
    Full,
}

impl From<QualityArg> for bex_video::Quality {
    fn from(q: QualityArg) -> Self {
        match q {
            QualityArg::Fast => Self::Fast,
            QualityArg::Full => Self::Full,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ModeArg {
    Deterministic,
    Exploring,
}

/// A source, loaded.
enum Source {
    Run(Box<LoadedRun>, PathBuf),
    File(Box<ModelFile>),
}

pub fn run(args: Args) -> Result<()> {
    let runs = args.sources.iter().filter(|p| p.is_dir()).count();
    if args.checkpoint.is_some() && (runs != 1 || args.sources.len() != 1) {
        bail!("--checkpoint names one run's checkpoint: give exactly one run with it");
    }
    if !args.titles.is_empty() && args.titles.len() != args.sources.len() {
        bail!(
            "{} --title for {} sources: give one per source, or none",
            args.titles.len(),
            args.sources.len()
        );
    }
    let exploring = args.mode == ModeArg::Exploring;
    let sources = args
        .sources
        .iter()
        .map(|path| load(path, args.checkpoint.as_deref()))
        .collect::<Result<Vec<_>>>()?;
    let mut panels = Vec::with_capacity(sources.len());
    for (i, source) in sources.iter().enumerate() {
        let given = args.titles.get(i).cloned();
        panels.push(match source {
            Source::Run(loaded, dir) => {
                let name = dir.file_name().map_or_else(
                    || dir.display().to_string(),
                    |n| n.to_string_lossy().into_owned(),
                );
                Panel {
                    task: loaded.task_id.clone(),
                    title: Some(given.unwrap_or_else(|| format!("{name} @ {}", loaded.step))),
                    mode: if exploring {
                        format!("exploring ({})", loaded.config.algo.name())
                    } else {
                        "deterministic".into()
                    },
                    actor: RunActor::boxed(loaded, exploring)?,
                }
            }
            Source::File(file) => Panel {
                task: file.task(),
                title: Some(given.unwrap_or_else(|| {
                    file.path()
                        .file_name()
                        .map_or_else(String::new, |n| n.to_string_lossy().into_owned())
                })),
                mode: format!(
                    "{} {}",
                    file.kind(),
                    if exploring { "bounded" } else { "mean" }
                ),
                actor: file.actor(exploring)?,
            },
        });
    }
    let options = Options {
        width: args.width,
        height: args.height,
        fps: args.fps,
        camera: CameraChoice::parse(&args.camera),
        seed: args.seed,
        episodes: args.episodes,
        max_steps: args.max_steps,
        overlay: !args.no_overlay,
        quality: args.quality.into(),
    };
    let recording = bex_video::record(panels, &options, &args.out)?;
    print!("{recording}");
    Ok(())
}

/// A run directory (by its config.toml) or an exported file.
fn load(path: &Path, checkpoint: Option<&Path>) -> Result<Source> {
    if path.is_dir() {
        let loaded = run::load_run(path, checkpoint)?;
        return Ok(Source::Run(Box::new(loaded), path.to_path_buf()));
    }
    if !path.exists() {
        bail!(
            "{}: no such run directory or model file (give runs/<name>, a .bexq or a .bexf)",
            path.display()
        );
    }
    Ok(Source::File(Box::new(ModelFile::read(path)?)))
}

/// A run's actor (libtorch), deterministic or exploring with the run's own rule.
struct RunActor<'a> {
    loaded: &'a LoadedRun,
    map: bex_core::export::ActionMap,
    explore: Option<Explore>,
}

struct Explore {
    rng: nn::Rng,
    select_rng: bex_core::Rng,
    /// The bounded selection (SAC+BE runs); `None` for SAC's Gaussian sample.
    explorer: Option<Explorer>,
}

/// The streams of an exploring episode: apart from the training run's, fixed by the episode seed.
const RECORD_STREAM: u64 = 0x5EC0_4D00;

impl<'a> RunActor<'a> {
    fn boxed(loaded: &'a LoadedRun, exploring: bool) -> Result<Box<dyn Actor + 'a>> {
        let info = tasks::make(&loaded.task_id)?.info().clone();
        let explore = if exploring {
            Some(Explore {
                rng: nn::rng(0, RECORD_STREAM),
                select_rng: bex_core::Rng::new(0),
                explorer: explorer(&loaded.config, loaded)?,
            })
        } else {
            None
        };
        Ok(Box::new(Self {
            loaded,
            map: action_map(&info),
            explore,
        }))
    }
}

/// The bounded selection of a SAC+BE run, none for a SAC (or MVE) run; QU's rule needs the
/// critics, which a loaded run does not keep.
fn explorer(config: &Config, loaded: &LoadedRun) -> Result<Option<Explorer>> {
    match config.algo.exploration() {
        Exploration::Policy => Ok(None),
        Exploration::Bounded => {
            let ensemble = loaded
                .ensemble
                .as_ref()
                .context("the run's checkpoint has no ensemble to explore with")?;
            Ok(Some(Explorer::new(config.selection_params(), ensemble)?))
        }
        Exploration::QUncertainty => bail!(
            "{} explores with the critics' Q values, which bex record does not load; record it \
             --mode deterministic",
            config.algo.name()
        ),
    }
}

impl Actor for RunActor<'_> {
    fn reset(&mut self, seed: u64) -> std::result::Result<(), String> {
        if let Some(explore) = &mut self.explore {
            explore.rng = nn::rng(seed, RECORD_STREAM);
            explore.select_rng = bex_core::Rng::new(seed ^ RECORD_STREAM);
        }
        Ok(())
    }

    fn act(&mut self, obs: &[f32]) -> std::result::Result<Vec<f32>, String> {
        let actor = &self.loaded.actor;
        let action = match &mut self.explore {
            None => actor.act_deterministic(obs),
            Some(Explore {
                rng,
                explorer: None,
                ..
            }) => actor.act(obs, rng),
            Some(Explore {
                rng,
                select_rng,
                explorer: Some(explorer),
            }) => {
                let ensemble = self.loaded.ensemble.as_ref().ok_or("no ensemble")?;
                let n = self.loaded.config.candidates;
                let candidates = actor.candidates(obs, n, rng);
                let state = tch::Tensor::from_slice(obs).to_device(ensemble.device());
                let choice = explorer
                    .bounded(
                        ensemble,
                        &state,
                        &candidates.actions,
                        &candidates.mean,
                        &candidates.log_pi,
                        select_rng,
                    )
                    .map_err(|e| e.to_string())?;
                nn::to_vec(&candidates.actions.get(choice.index as i64))
            }
        };
        Ok(self.map.to_env(&action))
    }
}
