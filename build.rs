//! Bakes the MuJoCo library folder into the run-time path of the `sparkvla` binary and its tests, so
//! they run without `LD_LIBRARY_PATH` (the folder comes from `.cargo/config.toml`).
fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
