//! Running the `sparkvla` binary from the end-to-end tests.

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
