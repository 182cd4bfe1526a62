//! MuJoCo tasks (being written: see issue 2).
