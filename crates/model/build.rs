//! Bakes the source revision into the crate, for the provenance a policy bundle records.
use std::path::Path;
use std::process::Command;

fn main() {
    let manifest = std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets it");
    let git = Path::new(&manifest).join("../../.git");
    // Only what moves with a commit or a checkout, so editing files does not rebuild.
    for name in ["HEAD", "refs/heads", "packed-refs"] {
        let path = git.join(name);
        if path.exists() {
            println!("cargo::rerun-if-changed={}", path.display());
        }
    }
    let revision = Command::new("git")
        .args(["rev-parse", "HEAD"])
        .current_dir(&manifest)
        .output()
        .ok()
        .filter(|o| o.status.success())
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .map(|s| s.trim().to_owned())
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "unknown".into());
    println!("cargo::rustc-env=SPARKVLA_GIT_REVISION={revision}");
}
