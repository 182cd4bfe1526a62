//! A small filesystem a test makes itself: a tmpfs of a given size mounted on a private folder
//! (root only), unmounted when the test ends. Shared by the hostile suites of `bex` and
//! `firmware-sim` (the latter includes this file by path).
//!
//! Where no tmpfs can be mounted (not root, no mount namespace) [`SmallDisk::mount`] prints a
//! visible `SKIPPED` line and returns `None`; under CI (`CI` set), where the tests run as root, it
//! fails instead, so the disk-full tests can never be skipped there unnoticed.
#![allow(dead_code)]

use std::ffi::CString;
use std::io::Write;
use std::os::unix::ffi::OsStrExt;
use std::path::{Path, PathBuf};

pub struct SmallDisk {
    path: PathBuf,
}

/// tmpfs allocates whole pages.
pub const PAGE: u64 = 4096;

impl SmallDisk {
    /// A tmpfs of `bytes` (rounded up to pages) for test `name`, or `None` (said on stderr)
    /// where mounting is impossible outside CI.
    pub fn mount(name: &str, bytes: u64) -> Option<Self> {
        let path = std::env::temp_dir().join(format!("bex-disk-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&path);
        std::fs::create_dir_all(&path).unwrap();
        let c = |s: &[u8]| CString::new(s).unwrap();
        let target = c(path.as_os_str().as_bytes());
        let options = c(format!("size={bytes},mode=0755").as_bytes());
        // SAFETY: mount(2) with NUL-terminated strings that outlive the call.
        let mounted = unsafe {
            libc::mount(
                c"tmpfs".as_ptr(),
                target.as_ptr(),
                c"tmpfs".as_ptr(),
                0,
                options.as_ptr().cast(),
            )
        } == 0;
        if !mounted {
            let why = std::io::Error::last_os_error();
            let _ = std::fs::remove_dir(&path);
            assert!(
                std::env::var_os("CI").is_none(),
                "{name}: CI runs the tests as root and must mount a tmpfs: {why}"
            );
            // Straight to the file descriptor: libtest captures eprintln! of passing tests.
            let _ = writeln!(
                std::io::stderr(),
                "SKIPPED {name}: cannot mount a {bytes}-byte tmpfs here ({why}); run the tests as root to check a full disk"
            );
            return None;
        }
        Some(Self { path })
    }

    /// Fills the disk: a file `.filler` takes every free page.
    pub fn fill(&self) {
        let mut filler = std::fs::File::create(self.path.join(".filler")).unwrap();
        let page = [0xa5u8; PAGE as usize];
        while filler.write_all(&page).is_ok() {}
        let _ = filler.sync_all();
    }

    /// Fills the disk but for `bytes` (rounded up to pages).
    pub fn leave_free(&self, bytes: u64) {
        self.fill();
        let filler = self.path.join(".filler");
        let len = std::fs::metadata(&filler).unwrap().len();
        let keep = len.saturating_sub(bytes.div_ceil(PAGE) * PAGE);
        std::fs::OpenOptions::new()
            .write(true)
            .open(&filler)
            .unwrap()
            .set_len(keep - keep % PAGE)
            .unwrap();
    }

    /// Every file below `dir` whose name says it is a temporary one (`tmp` in it).
    pub fn temporaries(dir: &Path) -> Vec<PathBuf> {
        let mut found = Vec::new();
        let Ok(entries) = std::fs::read_dir(dir) else {
            return found;
        };
        for entry in entries {
            let path = entry.unwrap().path();
            if path.is_dir() {
                found.extend(Self::temporaries(&path));
            } else if path.file_name().unwrap().to_string_lossy().contains("tmp") {
                found.push(path);
            }
        }
        found
    }
}

impl std::ops::Deref for SmallDisk {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.path
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let target = CString::new(self.path.as_os_str().as_bytes()).unwrap();
        // SAFETY: umount2(2) of the tmpfs this value mounted, with a NUL-terminated path.
        unsafe { libc::umount2(target.as_ptr(), libc::MNT_DETACH) };
        let _ = std::fs::remove_dir(&self.path);
    }
}
