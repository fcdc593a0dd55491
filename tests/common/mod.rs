//! Running the `sparkvla` binary from the end-to-end tests.

use std::path::Path;
use std::process::{Command, Output};

/// Runs `sparkvla` with `args`.
pub fn sparkvla(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_sparkvla")).args(args).output().expect("the binary runs")
}

/// Runs `sparkvla`, asserts success, returns its stdout.
pub fn ok(args: &[&str]) -> String {
    let out = sparkvla(args);
    assert!(out.status.success(), "sparkvla {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

/// The arguments of `sparkvla train` on the mini preset with `--set` overrides.
#[allow(dead_code)] // not every test binary trains
pub fn train_mini_args(sets: &[String]) -> Vec<String> {
    let mut args = vec!["train".to_string(), "--config".into(), "configs/mini.toml".into()];
    for set in sets {
        args.extend(["--set".to_string(), set.clone()]);
    }
    args
}

/// Copies the folder `from` into `to`, recursively (fixtures the tests then modify).
#[allow(dead_code)] // not every test binary copies fixtures
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}
