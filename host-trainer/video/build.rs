//! Embeds the run-time search path of libmujoco (`MUJOCO_DYNAMIC_LINK_DIR`, which mujoco-rs links
//! against) so the tests and examples run without `LD_LIBRARY_PATH`.
fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
