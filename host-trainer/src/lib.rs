//! bex host side: MuJoCo tasks, SAC with bounded exploration, world-model ensemble, export.
pub mod cli;
pub mod export;
pub mod tasks;
