//! The run folder's file-system helpers: atomic writes, the process lock, and the temporary files
//! an interrupted write leaves behind.
//!
//! Every file bex writes goes through [`write_atomic`] or [`replace_atomic`] (temporary file in
//! the same folder, fsync, rename, folder fsync), so a reader sees the old file or the new one and
//! a kill leaves at most a temporary file, which [`remove_left_overs`] clears once the writer's
//! lock is held. This module depends on nothing above it: `run`, `metrics`, `machine` and the
//! exporter all use it.
use std::fs::{self, File, OpenOptions};
use std::io;
use std::os::fd::AsRawFd;
use std::path::Path;
use std::time::{Duration, Instant};

pub use bex_core::export::{replace_atomic, write_atomic};

/// Opens (creating it) the lock file `path` and takes an exclusive `flock` on it, retrying for up
/// to `patience` while another process holds it; `Ok(None)` when it stayed held. The OS releases
/// the lock when the returned file is closed or the process dies.
pub fn lock_exclusive(path: &Path, patience: Duration) -> io::Result<Option<File>> {
    let lock = OpenOptions::new()
        .create(true)
        .write(true)
        .truncate(false)
        .open(path)?;
    let started = Instant::now();
    loop {
        // SAFETY: flock on a file descriptor this function owns; no memory is involved.
        let held = unsafe { libc::flock(lock.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
        if held == 0 {
            return Ok(Some(lock));
        }
        if started.elapsed() >= patience {
            return Ok(None);
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Whether `path`'s name starts with a dot (bex's temporary and staging files do).
pub fn is_hidden(path: &Path) -> bool {
    path.file_name()
        .is_some_and(|n| n.to_string_lossy().starts_with('.'))
}

/// Whether `path` is a file an atomic write left behind: `.<name>.tmp-<pid>` (checkpoints,
/// config, `DONE`) or `<name>.tmp` (the ensemble's files).
pub fn is_left_over(path: &Path) -> bool {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    (name.starts_with('.') && name.contains(".tmp")) || name.ends_with(".tmp")
}

/// Removes the left-over temporary files directly in `dir` (a missing folder has none). Only
/// call it holding the folder's lock: then no other process can be writing there.
pub fn remove_left_overs(dir: &Path) -> Result<(), (std::path::PathBuf, io::Error)> {
    let entries = match fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err((dir.to_path_buf(), e)),
    };
    for entry in entries {
        let path = entry.map_err(|e| (dir.to_path_buf(), e))?.path();
        if is_left_over(&path) && path.is_file() {
            fs::remove_file(&path).map_err(|e| (path.clone(), e))?;
        }
    }
    Ok(())
}
