//! Helpers shared by the trainer's integration tests that train tiny runs and compare them.
#![allow(dead_code)] // each test binary uses a different part

use std::path::{Path, PathBuf};

use bex::metrics;
use bex::train::{Options, Progress};
use tch::Device;

/// A fresh, empty folder `bex-<test>-<pid>-<name>` under the system's temporary folder.
pub fn scratch(test: &str, name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("bex-{test}-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Training on the CPU, silently, stopping after `stop_after` steps if given (a kill).
pub fn options(stop_after: Option<u64>) -> Options {
    Options::new(Device::Cpu, Progress::Silent, stop_after)
}

/// Every metrics column of the run in `dir` except the wall-clock rate.
pub fn curve(dir: &Path) -> Vec<metrics::Row> {
    rows(&dir.join("metrics.csv"))
}

/// Every row of the metrics file `path`, its wall-clock rate zeroed (the one column a re-run may
/// change).
pub fn rows(path: &Path) -> Vec<metrics::Row> {
    metrics::read(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .into_iter()
        .map(|row| metrics::Row {
            steps_per_s: 0.0,
            ..row
        })
        .collect()
}
