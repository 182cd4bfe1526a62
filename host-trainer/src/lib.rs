//! bex host side: MuJoCo tasks, SAC with bounded exploration, world-model ensemble, export.
pub mod cli;
pub mod exploration;
pub mod mve;
pub mod plot;
pub mod table;
pub mod tasks;
pub mod world_model;
