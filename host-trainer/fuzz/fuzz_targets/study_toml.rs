//! A study file (`bex sweep`): any text expands to a study or is one `StudyError`, never a panic
//! (and never a hang or an allocation the size of a huge grid: libFuzzer's -rss_limit_mb and
//! -timeout catch those).
//!
//! Run from `host-trainer/`: `cargo +nightly fuzz run study_toml -- -max_total_time=60`
//! (`scripts/fuzz.sh` runs every target).
#![no_main]

use bex::sweep::Study;
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    // A folder that does not exist: relative paths in the study resolve to nothing on disk.
    let _ = Study::parse(text, Path::new("/nonexistent/bex-fuzz/study.toml"));
});
