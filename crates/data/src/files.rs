//! File helpers: finding files below a folder, writing JSON documents, publishing a folder
//! whole.

use crate::error::{DataError, Origin, Result};
use std::path::{Path, PathBuf};

/// Fills `out.partial` with `fill` and renames it to `out`, so a folder at `out` is always
/// complete: a writer killed midway leaves only the staging folder, which the next one
/// clears. An `out` already there is replaced only where `replaceable` says it is an
/// earlier output of the same kind (or it is empty); the old one is renamed aside first
/// and removed last, so some whole version is at `out` or beside it at every moment.
pub(crate) fn publish(
    out: &Path,
    replaceable: impl Fn(&Path) -> bool,
    fill: impl FnOnce(&Path) -> Result<()>,
) -> Result<()> {
    let sibling = |suffix: &str| {
        let mut name = out.file_name().unwrap_or_default().to_os_string();
        name.push(suffix);
        out.with_file_name(name)
    };
    let empty = |dir: &Path| std::fs::read_dir(dir).is_ok_and(|mut entries| entries.next().is_none());
    if out.exists() && !(replaceable(out) || empty(out)) {
        return Err(DataError::invalid(
            Origin::file(out),
            "exists and is not an earlier output; refusing to replace it",
        ));
    }
    let (staging, old) = (sibling(".partial"), sibling(".old"));
    for stale in [&staging, &old] {
        if stale.exists() {
            std::fs::remove_dir_all(stale).map_err(|e| DataError::io(stale, e))?;
        }
    }
    std::fs::create_dir_all(&staging).map_err(|e| DataError::io(&staging, e))?;
    if let Err(error) = fill(&staging) {
        let _ = std::fs::remove_dir_all(&staging);
        return Err(error);
    }
    if out.exists() {
        std::fs::rename(out, &old).map_err(|e| DataError::io(out, e))?;
    }
    std::fs::rename(&staging, out).map_err(|e| DataError::io(out, e))?;
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(|e| DataError::io(&old, e))?;
    }
    Ok(())
}

/// Writes `value` as pretty JSON with a trailing newline, creating the parent folder.
pub(crate) fn write_json<T: serde::Serialize>(path: &Path, value: &T) -> Result<()> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(|e| DataError::io(parent, e))?;
    }
    let mut text = serde_json::to_string_pretty(value)
        .map_err(|source| DataError::Json { path: path.to_path_buf(), source })?;
    text.push('\n');
    std::fs::write(path, text).map_err(|e| DataError::io(path, e))
}

/// Every file below `dir` (recursively) for which `keep` holds, in directory order; none when
/// `dir` does not exist.
pub(crate) fn files_below(dir: &Path, keep: &dyn Fn(&Path) -> bool) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    if dir.exists() {
        collect(dir, keep, &mut out)?;
    }
    Ok(out)
}

fn collect(dir: &Path, keep: &dyn Fn(&Path) -> bool, out: &mut Vec<PathBuf>) -> Result<()> {
    for entry in std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))? {
        let path = entry.map_err(|e| DataError::io(dir, e))?.path();
        if path.is_dir() {
            collect(&path, keep, out)?;
        } else if keep(&path) {
            out.push(path);
        }
    }
    Ok(())
}
