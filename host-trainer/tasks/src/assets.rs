//! Where the Gymnasium model files live, and loading them without MuJoCo writing to stdout or
//! leaving `MUJOCO_LOG.TXT` behind.
//!
//! MuJoCo's default log handler prints warnings to stdout (where `bex rollout` writes its JSON
//! Lines) and appends them to `MUJOCO_LOG.TXT` in the working directory. This module replaces it,
//! once per process, with one that writes to stderr.
use super::TaskError;
use mujoco_rs::prelude::{MjLogMessage, MjModel, MjtLogLevel, set_log_handler};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Once;

/// The folder of Gymnasium's XML files: `$BEX_GYM_ASSETS` at run time, else the value baked in at
/// build time (`.cargo/config.toml` points it at `scripts/setup.sh`'s `.deps/gymnasium-assets`).
fn dir() -> Option<PathBuf> {
    std::env::var_os("BEX_GYM_ASSETS")
        .map(PathBuf::from)
        .or_else(|| option_env!("BEX_GYM_ASSETS").map(PathBuf::from))
}

pub(super) fn load(file: &str) -> Result<MjModel, TaskError> {
    load_from(&dir().unwrap_or_default(), file)
}

fn load_from(dir: &Path, file: &str) -> Result<MjModel, TaskError> {
    let path = dir.join(file);
    if !path.is_file() {
        return Err(TaskError::MissingAssets {
            dir: dir.to_owned(),
        });
    }
    route_mujoco_messages_to_stderr();
    MjModel::from_xml(&path).map_err(|e| TaskError::Model {
        path,
        reason: e.to_string(),
    })
}

fn route_mujoco_messages_to_stderr() {
    static ONCE: Once = Once::new();
    // SAFETY: `set_log_handler` must not race another thread's MuJoCo call. Every MuJoCo call in
    // bex goes through a model that `load` returns, so none can run before this Once completes,
    // and `Once` makes concurrent first callers wait for it.
    ONCE.call_once(|| unsafe { set_log_handler(to_stderr) });
}

/// Writes MuJoCo's warnings and errors to stderr, except the warning every load of
/// half_cheetah.xml raises: Gymnasium's asset uses `settotalmass`, deprecated in MuJoCo 3.17 but
/// still honoured, and we must load the asset unchanged. Info and debug messages (compile
/// timings) are dropped.
fn to_stderr(message: &MjLogMessage) {
    let subject = message.subject();
    let level = match message.level() {
        MjtLogLevel::mjLOG_ERROR => "error",
        MjtLogLevel::mjLOG_WARNING if subject.contains("settotalmass") => return,
        MjtLogLevel::mjLOG_WARNING => "warning",
        MjtLogLevel::mjLOG_INFO | MjtLogLevel::mjLOG_DEBUG => return,
    };
    // The handler runs inside MuJoCo's C code, where a panic aborts: a failed write is dropped.
    let mut stderr = std::io::stderr().lock();
    let _ = match message.body() {
        Some(body) if !body.is_empty() => writeln!(stderr, "MuJoCo {level}: {subject}\n{body}"),
        _ => writeln!(stderr, "MuJoCo {level}: {subject}"),
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_assets_folder_points_to_the_setup_script() {
        let error = load_from(Path::new("/nonexistent/gym-assets"), "hopper.xml").unwrap_err();
        let message = error.to_string();
        assert!(message.contains("/nonexistent/gym-assets"), "{message}");
        assert!(message.contains("scripts/setup.sh"), "{message}");
    }

    #[test]
    fn loading_half_cheetah_leaves_no_mujoco_log_behind() {
        // half_cheetah.xml raises MuJoCo's settotalmass deprecation warning on every load.
        load("half_cheetah.xml").unwrap();
        assert!(!Path::new("MUJOCO_LOG.TXT").exists());
    }
}
