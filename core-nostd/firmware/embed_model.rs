// Shared by the build scripts of every firmware (`include!`d by this folder's build.rs and by
// `core-nostd/board-stm32f4/build.rs`), so the model is embedded and the controller sized the
// same way everywhere.

/// Embeds the weights file named by `BEX_MODEL` and sizes the controller to it exactly.
///
/// Reads the file with `bex_core::Model::from_bytes` at build time, so an invalid file fails the
/// build with the reader's message, writes `caps.rs` into `out` with the model's dims as the
/// controller's const-generic capacities (the smallest RAM that model can run in) and
/// `SLOT_BYTES`, the size of each of the two RAM slots a weight push is received into
/// (`BEX_SLOT_BYTES`, else `default_slot`), and sets `BEX_MODEL_PATH` for `include_bytes!`.
/// Whether the slots fit the RAM beside the controller is the firmware's compile-time check.
fn embed_model(out: &std::path::Path, default_slot: usize) -> Result<(), String> {
    use std::{env, fs, path::PathBuf};
    println!("cargo:rerun-if-env-changed=BEX_MODEL");
    let Some(path) = env::var_os("BEX_MODEL") else {
        return Err("set BEX_MODEL to the path of a weights file (e.g. from `bex export` or `cargo run -p bex-core --features std --example make_model`)".into());
    };
    let path = fs::canonicalize(&path)
        .map_err(|e| format!("BEX_MODEL={}: {e}", PathBuf::from(&path).display()))?;
    println!("cargo:rerun-if-changed={}", path.display());
    let bytes = fs::read(&path).map_err(|e| format!("reading {}: {e}", path.display()))?;
    let model =
        bex_core::Model::from_bytes(&bytes).map_err(|e| format!("{}: {e}", path.display()))?;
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
    println!("cargo:rerun-if-env-changed=BEX_SLOT_BYTES");
    let slot = match env::var("BEX_SLOT_BYTES") {
        Err(_) => default_slot,
        Ok(text) => text
            .parse::<u32>()
            .map_err(|_| format!("BEX_SLOT_BYTES={text}: give each RAM slot's size in bytes (0 refuses every push), at most {}", u32::MAX))?
            as usize,
    };
    if slot != 0 && slot < bytes.len() {
        println!(
            "cargo:warning=BEX_SLOT_BYTES={slot} is smaller than the embedded model ({} bytes): a push of a model like it will be refused",
            bytes.len()
        );
    }
    let caps = format!(
        "{caps}/// Bytes of each of the two RAM slots a weight push is received into (BEX_SLOT_BYTES).\npub const SLOT_BYTES: usize = {slot};\n"
    );
    fs::write(out.join("caps.rs"), caps).map_err(|e| format!("writing caps.rs: {e}"))?;
    println!("cargo:rustc-env=BEX_MODEL_PATH={}", path.display());
    Ok(())
}
