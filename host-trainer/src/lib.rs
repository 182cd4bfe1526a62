//! bex host side: MuJoCo tasks, SAC with bounded exploration, world-model ensemble, export.
pub mod cli;
pub mod compare;
pub mod config;
pub mod eval;
pub mod exploration;
pub mod export;
pub mod metrics;
pub mod mve;
pub mod nn;
pub mod plot;
pub mod replay;
pub mod run;
pub mod sac;
pub mod stop;
pub mod sweep;
pub mod table;
pub mod train;
pub mod world_model;

/// The Gymnasium MuJoCo tasks: the `bex-tasks` crate, re-exported so `bex::tasks` paths work.
pub use bex_tasks as tasks;
