//! One module per `bex` subcommand: argument parsing and user-facing output only.
pub mod bench;
pub mod plot;
pub mod rollout;
pub mod table;
