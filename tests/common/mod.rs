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
