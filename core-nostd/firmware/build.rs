//! Embeds the weights file named by `BEX_MODEL` and sizes the controller to it exactly.
//!
//! Reads the file with `bex_core::Model::from_bytes` at build time, so an invalid file fails the
//! build with the reader's message, and writes `caps.rs` with the model's dims as the
//! controller's const-generic capacities (the smallest RAM that model can run in).

use std::{env, fs, path::PathBuf, process};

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
    println!("cargo:rerun-if-env-changed=BEX_MODEL");

    let Some(path) = env::var_os("BEX_MODEL") else {
        fail("set BEX_MODEL to the path of a weights file (e.g. from `bex export` or `cargo run -p bex-core --example make_model`)".into())
    };
    let path = fs::canonicalize(&path)
        .unwrap_or_else(|e| fail(format!("BEX_MODEL={}: {e}", PathBuf::from(&path).display())));
    println!("cargo:rerun-if-changed={}", path.display());
    let bytes =
        fs::read(&path).unwrap_or_else(|e| fail(format!("reading {}: {e}", path.display())));
    let model = bex_core::Model::from_bytes(&bytes)
        .unwrap_or_else(|e| fail(format!("{}: {e}", path.display())));
    let members = model.members();
    let candidates = if members > 0 {
        usize::from(model.selection().candidates)
    } else {
        1
    };
    let caps = format!(
        "/// Capacities of the embedded model ({task}).\npub const OBS: usize = {obs};\n/// Widest hidden layer.\npub const HIDDEN: usize = {hidden};\n/// Ensemble members (at least 1 so the buffers are well-formed).\npub const MEMBERS: usize = {m};\n/// Candidates N.\npub const CANDIDATES: usize = {n};\n/// Action dim.\npub const ACTIONS: usize = {a};\n",
        task = model.task(),
        obs = model.obs_dim(),
        hidden = model.max_hidden(),
        m = members.max(1),
        n = candidates,
        a = model.action_dim(),
    );
    fs::write(out.join("caps.rs"), caps).unwrap_or_else(|e| fail(format!("writing caps.rs: {e}")));
    println!("cargo:rustc-env=BEX_MODEL_PATH={}", path.display());
}
