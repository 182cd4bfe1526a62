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

/// Writes `bytes` to `path` atomically (see the module doc).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    replace_atomic(path, |tmp| File::create(tmp)?.write_all(bytes))
}

/// Has `write` create the file at a temporary path beside `path` (for writers that only take a
/// path: libtorch's `save`, a bitmap encoder), then fsyncs it, renames it onto `path` and fsyncs the
/// folder. On any error the temporary file is removed and `path` is left as it was.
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
    result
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
}
