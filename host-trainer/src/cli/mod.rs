//! One module per `bex` subcommand: argument parsing and user-facing output only.
pub mod bench;
pub mod bench_explorer;
pub mod bench_train;
pub mod bench_video;
pub mod compare;
pub mod eval;
pub mod export;
pub mod plot;
pub mod record;
pub mod rollout;
pub mod sweep;
pub mod table;
pub mod train;
