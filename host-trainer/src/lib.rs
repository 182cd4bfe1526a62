//! bex host side: Soft Actor-Critic with bounded exploration on Gymnasium's MuJoCo tasks, the
//! world-model ensemble it explores with, and the export of a trained run to the robot's int8 core.
//!
//! A run is a pure function of its [`config::Config`] into its own directory: the trainer acts,
//! steps the task, stores, learns, and writes evaluations and checkpoints; the exporter turns the
//! last checkpoint into one weights file for [`bex_core`]. The selection rule is not here: the
//! trainer calls the one copy in `bex_core::select`, which the robot runs too.
//!
//! ```no_run
//! use bex::config::{Algo, Config};
//! let config = Config { task: "Hopper-v4".into(), algo: Algo::SacBe, steps: 10_000, ..Config::default() };
//! config.validate()?;
//! let run = bex::run::RunDir::create("runs/hopper-be".as_ref(), &config)?;
//! let options = bex::train::Options::new(tch::Device::Cpu, bex::train::Progress::Lines, None);
//! bex::train::train(&run, &options)?;
//! let parts = bex::export::parts_from_run("runs/hopper-be".as_ref(), None, false)?;
//! let exported = bex::export::export(&parts, &Default::default())?;
//! bex::export::write_atomic("hopper.bexq".as_ref(), &exported.bytes)?;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! The pipeline, module by module (the paper's Figure 3 box by box in the middle rows):
//!
//! | stage | module | owns |
//! |---|---|---|
//! | configure | [`config`], [`budget`] | every hyper-parameter, as TOML key and flag; validation; the memory a config needs, refused before anything is allocated |
//! | environment | [`tasks`] | the `bex-tasks` crate: the 14 Gymnasium tasks |
//! | networks | [`nn`] | flat-buffer MLPs, their Adam, the run's seeded streams |
//! | agent | [`sac`] | the actor, twin critics, temperature and SAC's update (SB3's order) |
//! | world model | [`world_model`] | the ensemble of probabilistic dynamics models and its normalisers |
//! | exploration | [`exploration`], [`robot`] | candidates -> ensemble uncertainty -> `bex_core::select` (BE, QU); or the int8 controller in the loop (`--explorer int8|pil|hil`: pushes, checks, deadlines, sessions re-established after faults) |
//! | value expansion | [`mve`] | MVE's H-step critic targets |
//! | memory | [`replay`] | the replay buffer |
//! | loop | [`train`] | the one training loop over K >= 1 seeds: `Trainer::step` (the algorithm), `Seat::explore` (the exploration seam every rule plugs into), `train` / `train_seeds` (evaluations, checkpoints, groups of seeds on threads) |
//! | evaluation | [`eval`] | deterministic episodes through the action map |
//! | on disk | [`run`], [`metrics`], [`machine`], [`stop`], [`fsio`] | run directories, checkpoints and their state, `metrics.csv`; the machine a run was trained on; stop requests (signals); atomic writes, the lock and left-over temporary files (depending on nothing above them) |
//! | many runs | [`sweep`] | study files, a local pool, Slurm job arrays, status from the markers |
//! | reporting | [`plot`], [`table`], [`compare`] | learning curves, the paper's Table 1, method vs baseline with intervals |
//! | deployment | [`export`] | a run -> `.bexq` (int8) and `.bexf` (float) via `bex_core::export` |
//! | command line | [`cli`], [`preflight`] | one module per `bex` subcommand; output paths checked and inputs read with a bound before any work |
//!
//! `ARCHITECTURE.md` at the project root draws the crates and the path to the robot.
pub mod budget;
pub mod cli;
pub mod compare;
pub mod config;
pub mod eval;
pub mod exploration;
pub mod export;
pub mod fsio;
pub mod machine;
pub mod metrics;
pub mod mve;
pub mod nn;
pub mod plot;
pub mod preflight;
pub mod replay;
pub mod robot;
pub mod run;
pub mod sac;
pub mod stop;
pub mod sweep;
pub mod table;
pub mod train;
pub mod world_model;

/// The Gymnasium MuJoCo tasks: the `bex-tasks` crate, re-exported so `bex::tasks` paths work.
pub use bex_tasks as tasks;
