//! Bakes the MuJoCo library folder into this package's test binaries' run-time path, so
//! they run without `LD_LIBRARY_PATH` (the folder comes from `.cargo/config.toml`).
fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
