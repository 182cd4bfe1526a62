//! An integrator holding only a `.bexq` needs MuJoCo, not libtorch: firmware-sim's dependency tree
//! (every edge kind, dev-dependencies included) has no tch, torch-sys or plotters in it.
use std::process::Command;

#[test]
fn firmware_sim_depends_on_neither_libtorch_nor_plotters() {
    let out = Command::new(env!("CARGO"))
        .args([
            "tree",
            "--offline",
            "-p",
            "firmware-sim",
            "--prefix",
            "none",
        ])
        .args(["--format", "{p}"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("cargo runs");
    let tree = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "cargo tree failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let crates: Vec<&str> = tree.lines().filter_map(|l| l.split(' ').next()).collect();
    assert!(
        crates.contains(&"bex-core") && crates.contains(&"bex-tasks"),
        "{tree}"
    );
    for banned in ["tch", "torch-sys", "plotters", "host-trainer"] {
        assert!(
            !crates.contains(&banned),
            "firmware-sim pulls in {banned}:\n{tree}"
        );
    }
}
