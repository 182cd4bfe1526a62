//! Helpers shared by firmware-sim's integration tests.
#![allow(dead_code)] // each test binary uses a different part

use std::path::{Path, PathBuf};

/// A private folder for one test, removed when the test ends.
pub struct Scratch(pub PathBuf);

impl Scratch {
    /// `firmware-sim-<test>-<pid>-<name>` under the system's temporary folder, fresh and empty.
    pub fn new(test: &str, name: &str) -> Self {
        let dir =
            std::env::temp_dir().join(format!("firmware-sim-{test}-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Self(dir)
    }
}

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}
