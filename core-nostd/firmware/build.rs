//! Places the linker's memory map and embeds the model (`embed_model.rs`, shared with the board
//! firmware), with the size of the push slots (`BEX_SLOT_BYTES`, default 768 KiB).

use std::{env, fs, path::PathBuf, process};

include!("embed_model.rs");

/// Each RAM slot when `BEX_SLOT_BYTES` is unset: 768 KiB, two of them 1.5 MiB of QEMU's 4 MiB,
/// enough for every model in `core-nostd/board-stm32f4/README.md`'s table (Hopper-v4 with a
/// 256-256 actor and 5 x 200-200 members is 629 KB; `bex export`'s default dims 390 KB).
const DEFAULT_SLOT_BYTES: usize = 768 * 1024;

fn fail(message: String) -> ! {
    eprintln!("error: {message}");
    process::exit(1);
}

fn main() {
    let out = PathBuf::from(env::var_os("OUT_DIR").unwrap_or_else(|| fail("OUT_DIR unset".into())));
    fs::write(out.join("memory.x"), include_bytes!("memory.x"))
        .unwrap_or_else(|e| fail(format!("writing memory.x: {e}")));
    println!("cargo:rustc-link-search={}", out.display());
    println!("cargo:rerun-if-changed=memory.x");
    println!("cargo:rerun-if-changed=embed_model.rs");
    embed_model(&out, DEFAULT_SLOT_BYTES).unwrap_or_else(|e| fail(e));
}
