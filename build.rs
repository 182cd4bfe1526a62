//! Embeds the run-time search path of the native libraries (libtorch, libmujoco) that
//! `scripts/setup.sh` unpacks, so `bex` and the tests run without `LD_LIBRARY_PATH`.
fn main() {
    for var in ["LIBTORCH", "MUJOCO_DYNAMIC_LINK_DIR"] {
        println!("cargo::rerun-if-env-changed={var}");
        if let Ok(dir) = std::env::var(var) {
            let lib = if var == "LIBTORCH" {
                format!("{dir}/lib")
            } else {
                dir
            };
            println!("cargo::rustc-link-arg=-Wl,-rpath,{lib}");
        }
    }
}
