//! Replacing a file atomically: the one way bex writes a file a reader may open (weights files,
//! float policies, reports, plots, run configs, checkpoints).
//!
//! The bytes go to a temporary file beside the target, which is fsynced, renamed onto the target,
//! and the folder is fsynced: a reader (or a machine that loses power) sees the old file or the new
//! one, never a part. This module must never leave a temporary file behind on an error.

use std::format;
use std::fs::File;
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// The one error of a write that ran out of space: displayed as `disk full: <path> (...)`, carried
/// inside an [`io::Error`] of kind [`io::ErrorKind::StorageFull`] so that `?` keeps working.
/// Programs look for it with [`disk_full_in`] to print this one message and exit with their
/// documented disk-full code.
#[derive(Debug)]
pub struct DiskFull {
    /// The file whose write found no space.
    pub path: PathBuf,
}

impl core::fmt::Display for DiskFull {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(
            f,
            "disk full: {} (no space left on device)",
            self.path.display()
        )
    }
}

impl std::error::Error for DiskFull {}

/// Whether `error` says the disk (or the user's quota) is full: [`io::ErrorKind::StorageFull`],
/// `ENOSPC` (28) or `EDQUOT`, or an error already made into [`DiskFull`].
pub fn is_disk_full(error: &io::Error) -> bool {
    error.kind() == io::ErrorKind::StorageFull
        || error.kind() == io::ErrorKind::QuotaExceeded
        || matches!(error.raw_os_error(), Some(28 | 122))
        || error
            .get_ref()
            .is_some_and(|inner| inner.downcast_ref::<DiskFull>().is_some())
}

/// `error` as a [`DiskFull`] naming `path` when it says the disk is full (one already naming a
/// file keeps it), else unchanged. Every writer's error passes through this.
pub fn disk_full_at(path: &Path, error: io::Error) -> io::Error {
    if !is_disk_full(&error)
        || error
            .get_ref()
            .is_some_and(|inner| inner.downcast_ref::<DiskFull>().is_some())
    {
        return error;
    }
    io::Error::new(
        io::ErrorKind::StorageFull,
        DiskFull {
            path: path.to_path_buf(),
        },
    )
}

/// The first [`DiskFull`] in an error's chain of sources (directly or inside an [`io::Error`]).
pub fn disk_full_in<'a>(error: &'a (dyn std::error::Error + 'static)) -> Option<&'a DiskFull> {
    let mut next = Some(error);
    while let Some(e) = next {
        if let Some(full) = e.downcast_ref::<DiskFull>() {
            return Some(full);
        }
        if let Some(full) = e
            .downcast_ref::<io::Error>()
            .and_then(|io| io.get_ref())
            .and_then(|inner| inner.downcast_ref::<DiskFull>())
        {
            return Some(full);
        }
        next = e.source();
    }
    None
}

/// Writes `bytes` to `path` atomically (see the module doc).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    replace_atomic(path, |tmp| File::create(tmp)?.write_all(bytes))
}

/// Has `write` create the file at a temporary path beside `path` (for writers that only take a
/// path: libtorch's `save`, a bitmap encoder), then fsyncs it, renames it onto `path` and fsyncs the
/// folder. On any error the temporary file is removed and `path` is left as it was; an error that
/// says the disk is full comes back as [`DiskFull`] naming `path`.
pub fn replace_atomic(path: &Path, write: impl FnOnce(&Path) -> io::Result<()>) -> io::Result<()> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let tmp = temporary_sibling(path)?;
    let result = (|| {
        write(&tmp)?;
        File::open(&tmp)?.sync_all()?;
        std::fs::rename(&tmp, path)?;
        File::open(dir)?.sync_all()
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(|e| disk_full_at(path, e))
}

/// `.<name>.tmp-<pid>-<n>[.<ext>]` in `path`'s folder: hidden, unique across processes and the
/// threads of one, and ending in the target's extension (encoders that pick the format by it, like
/// plotters' bitmap backend, then write the right one).
fn temporary_sibling(path: &Path) -> io::Result<PathBuf> {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let name = path
        .file_name()
        .ok_or_else(|| io::Error::other("the path names no file"))?;
    let extension = path
        .extension()
        .map(|e| format!(".{}", e.to_string_lossy()))
        .unwrap_or_default();
    Ok(path.with_file_name(format!(
        ".{}.tmp-{}-{}{extension}",
        name.to_string_lossy(),
        std::process::id(),
        NEXT.fetch_add(1, Ordering::Relaxed)
    )))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::string::ToString;

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("bex-atomic-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn atomic_write_replaces_the_file_and_leaves_no_temp() {
        let dir = scratch("replace");
        let path = dir.join("model.bexq");
        write_atomic(&path, b"old").unwrap();
        write_atomic(&path, b"new").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"new");
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_temporary_file_is_hidden_beside_the_target_with_its_extension() {
        let tmp = temporary_sibling(Path::new("out/curves.png")).unwrap();
        assert_eq!(tmp.parent(), Some(Path::new("out")));
        let name = tmp.file_name().unwrap().to_string_lossy().into_owned();
        assert!(
            name.starts_with(".curves.png.tmp-") && name.ends_with(".png"),
            "{name}"
        );
    }

    #[test]
    fn a_failed_writer_leaves_the_old_file_and_no_temp() {
        let dir = scratch("fail");
        let path = dir.join("report.json");
        write_atomic(&path, b"old").unwrap();
        let error = replace_atomic(&path, |tmp| {
            File::create(tmp)?.write_all(b"half")?;
            Err(io::Error::other("the encoder gave up"))
        })
        .unwrap_err();
        assert_eq!(error.to_string(), "the encoder gave up");
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_full_disk_becomes_one_disk_full_error_naming_the_target() {
        let dir = scratch("full");
        let path = dir.join("model.bexq");
        write_atomic(&path, b"old").unwrap();
        let error = replace_atomic(&path, |_| Err(io::Error::from_raw_os_error(28))).unwrap_err();
        assert!(is_disk_full(&error));
        let full = disk_full_in(&error).expect("a DiskFull");
        assert_eq!(full.path, path);
        assert!(error.to_string().starts_with("disk full: "), "{error}");
        // Wrapping it again keeps the first path.
        let again = disk_full_at(Path::new("elsewhere"), error);
        assert_eq!(disk_full_in(&again).unwrap().path, path);
        // Other errors pass through.
        let other = disk_full_at(&path, io::Error::other("no"));
        assert!(!is_disk_full(&other) && disk_full_in(&other).is_none());
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
