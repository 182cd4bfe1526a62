//! bex host side: MuJoCo tasks, SAC with bounded exploration, world-model ensemble, export.
pub mod cli;
pub mod config;
mod float_nets;
pub mod nn;
pub mod replay;
pub mod sac;
pub mod tasks;
