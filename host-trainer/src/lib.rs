//! bex host side: MuJoCo tasks, SAC with bounded exploration, world-model ensemble, export.
pub mod cli;
pub mod config;
pub mod exploration;
pub mod export;
mod float_nets;
pub mod mve;
pub mod nn;
pub mod replay;
pub mod sac;
pub mod tasks;
pub mod world_model;
