//! Building and finding the Cortex-M4 firmware, for the tests that run it under QEMU.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

/// Whether `name --version` runs and succeeds (e.g. `qemu-system-arm`).
pub fn tool_present(name: &str) -> bool {
    Command::new(name)
        .arg("--version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// Whether the toolchain has the `thumbv7em-none-eabihf` standard library.
pub fn target_installed() -> bool {
    let Ok(out) = Command::new("rustc").args(["--print", "sysroot"]).output() else {
        return false;
    };
    let sysroot = String::from_utf8_lossy(&out.stdout).trim().to_string();
    Path::new(&sysroot)
        .join("lib/rustlib/thumbv7em-none-eabihf")
        .is_dir()
}

/// Builds the firmware binary `bin` (release, the firmware's own target folder) around the
/// weights file `model` and returns the ELF's path.
pub fn build(bin: &str, model: &Path) -> PathBuf {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("firmware");
    let status = Command::new(env!("CARGO"))
        .args(["build", "--release", "--bin", bin])
        .current_dir(&dir)
        .env("BEX_MODEL", model)
        .env("CARGO_TARGET_DIR", dir.join("target"))
        .env_remove("RUSTFLAGS")
        .env_remove("CARGO_ENCODED_RUSTFLAGS")
        .status()
        .expect("cargo runs");
    assert!(
        status.success(),
        "building the firmware binary `{bin}` failed"
    );
    dir.join("target/thumbv7em-none-eabihf/release").join(bin)
}
