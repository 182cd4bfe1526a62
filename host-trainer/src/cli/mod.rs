//! One module per `bex` subcommand: argument parsing and user-facing output only.
pub mod bench;
pub mod rollout;
