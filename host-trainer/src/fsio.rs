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
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tch::{Device, Tensor};

pub use bex_core::export::{
    DiskFull, disk_full_at, disk_full_in, is_disk_full, replace_atomic, write_atomic,
};

/// The exit code of `bex` (every subcommand) and `firmware-sim` when a write found the disk full
/// (README's "Exit codes"): the file named in the one error line was left as it was.
pub const DISK_FULL_EXIT: u8 = 11;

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

/// Writes named tensors (libtorch's archive format, as `Tensor::save_multi` writes it) to `path`
/// atomically. The archive is built in memory and written with Rust's own I/O: libtorch's file
/// writer throws from its archive's destructor when a write fails (a full disk), which nothing
/// can catch and which aborts the process; here a failed write is an ordinary [`io::Error`] (a
/// [`DiskFull`] when out of space) and leaves `path` as it was. It holds the archive in memory
/// once more while writing (a checkpoint's replay buffer, briefly twice).
pub fn write_tensors<S: AsRef<str>, T: AsRef<Tensor>>(
    path: &Path,
    tensors: &[(S, T)],
) -> io::Result<()> {
    write_atomic(path, &tensors_to_bytes(tensors)?)
}

/// The archive `Tensor::save_multi` would write, as bytes.
pub fn tensors_to_bytes<S: AsRef<str>, T: AsRef<Tensor>>(
    tensors: &[(S, T)],
) -> io::Result<Vec<u8>> {
    /// libtorch's stream writer wants an owned (`'static`) writer; this one shares its buffer.
    struct Shared(Arc<Mutex<Vec<u8>>>);
    impl io::Write for Shared {
        fn write(&mut self, bytes: &[u8]) -> io::Result<usize> {
            self.0
                .lock()
                .map_err(|_| io::Error::other("poisoned buffer"))?
                .extend_from_slice(bytes);
            Ok(bytes.len())
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }
    let buffer = Arc::new(Mutex::new(Vec::new()));
    Tensor::save_multi_to_stream(tensors, Shared(Arc::clone(&buffer)))
        .map_err(|e| io::Error::other(first_line(&e.to_string())))?;
    let bytes = std::mem::take(
        &mut *buffer
            .lock()
            .map_err(|_| io::Error::other("poisoned buffer"))?,
    );
    Ok(bytes)
}

/// Reads named tensors written by [`write_tensors`] (or `Tensor::save_multi`) onto `device`: the
/// file is read with Rust's I/O and parsed from memory, so no libtorch file call is involved. The
/// error is one line (libtorch appends its C++ frames to its messages): the I/O error's, or
/// libtorch's first line for bytes that are not an archive (kind `InvalidData`).
pub fn read_tensors(path: &Path, device: Device) -> io::Result<Vec<(String, Tensor)>> {
    let bytes = fs::read(path)?;
    Tensor::load_multi_from_stream_with_device(io::Cursor::new(bytes), device)
        .map_err(|e| io::Error::new(io::ErrorKind::InvalidData, first_line(&e.to_string())))
}

fn first_line(message: &str) -> String {
    message.lines().next().unwrap_or_default().to_string()
}
