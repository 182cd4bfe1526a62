//! Places the linker's memory map and embeds the model (`embed_model.rs`, shared with the board
//! firmware).

use std::{env, fs, path::PathBuf, process};

include!("embed_model.rs");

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
    embed_model(&out).unwrap_or_else(|e| fail(e));
}
