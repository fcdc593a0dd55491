//! File helpers: finding files below a folder, writing JSON documents, publishing a folder
//! whole.

use crate::error::{DataError, Origin, Result};
use std::path::{Path, PathBuf};

/// How the staging and set-aside siblings of a published folder are named.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Siblings {
    /// `NAME.partial` and `NAME.old`.
    Visible,
    /// `.NAME.partial` and `.NAME.old`.
    Hidden,
}

/// Fills a staging sibling of `out` with `fill` and renames it to `out`, so a folder at
/// `out` is always complete: a writer killed midway leaves only the staging folder, which
/// the next one clears. An `out` already there is replaced only where `replaceable` says it
/// is an earlier output of the same kind (or it is empty); the old one is renamed aside first
/// and removed last, so some whole version is at `out` or beside it at every moment.
pub fn publish<E: From<DataError>>(
    out: &Path,
    siblings: Siblings,
    replaceable: impl Fn(&Path) -> bool,
    fill: impl FnOnce(&Path) -> std::result::Result<(), E>,
) -> std::result::Result<(), E> {
    let sibling = |suffix: &str| {
        let mut name = std::ffi::OsString::from(if siblings == Siblings::Hidden { "." } else { "" });
        name.push(out.file_name().unwrap_or_default());
        name.push(suffix);
        out.with_file_name(name)
    };
    let io = |path: &Path, e: std::io::Error| E::from(DataError::io(path, e));
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| io(parent, e))?;
    }
    let empty = |dir: &Path| std::fs::read_dir(dir).is_ok_and(|mut entries| entries.next().is_none());
    if out.exists() && !(replaceable(out) || empty(out)) {
        return Err(E::from(DataError::invalid(
            Origin::file(out),
            "exists and is not an earlier output; refusing to replace it",
        )));
    }
    let (staging, old) = (sibling(".partial"), sibling(".old"));
    // A writer killed between its two renames left the earlier output aside: put it back
    // before anything is cleared, so a failure of this writer still leaves it in place.
    if !out.exists() && old.exists() {
        std::fs::rename(&old, out).map_err(|e| io(out, e))?;
    }
    for stale in [&staging, &old] {
        if stale.exists() {
            std::fs::remove_dir_all(stale).map_err(|e| io(stale, e))?;
        }
    }
    std::fs::create_dir_all(&staging).map_err(|e| io(&staging, e))?;
    if let Err(error) = fill(&staging) {
        let _ = std::fs::remove_dir_all(&staging);
        return Err(error);
    }
    if out.exists() {
        std::fs::rename(out, &old).map_err(|e| io(out, e))?;
    }
    std::fs::rename(&staging, out).map_err(|e| io(out, e))?;
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(|e| io(&old, e))?;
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

#[cfg(test)]
mod tests {
    use super::*;

    fn labels_like(dir: &Path) -> bool {
        dir.join("labels.json").is_file()
    }

    fn fill_with(text: &'static str) -> impl FnOnce(&Path) -> Result<()> {
        move |dir: &Path| std::fs::write(dir.join("labels.json"), text).map_err(|e| DataError::io(dir, e))
    }

    #[test]
    fn a_folder_is_published_whole_or_not_at_all_and_replaces_only_its_own_kind() {
        let root = tempfile::tempdir().unwrap();
        let out = root.path().join("labels");
        // A writer that fails midway leaves neither the output nor its staging folder.
        let failed = publish(&out, Siblings::Visible, labels_like, |dir| {
            std::fs::write(dir.join("labels.parquet"), "half").unwrap();
            Err(DataError::invalid(Origin::file(dir), "killed"))
        });
        assert!(failed.is_err());
        assert!(!out.exists() && !root.path().join("labels.partial").exists());
        // What an interrupted writer left in the staging folder is not published.
        std::fs::create_dir_all(root.path().join("labels.partial")).unwrap();
        std::fs::write(root.path().join("labels.partial/stale"), "x").unwrap();
        publish(&out, Siblings::Visible, labels_like, fill_with("first")).unwrap();
        assert_eq!(std::fs::read_to_string(out.join("labels.json")).unwrap(), "first");
        assert!(!out.join("stale").exists());
        // A writer killed between its renames: the earlier output comes back, and survives a
        // writer that then fails.
        std::fs::rename(&out, root.path().join("labels.old")).unwrap();
        assert!(
            publish(&out, Siblings::Visible, labels_like, |dir| Err(DataError::invalid(
                Origin::file(dir),
                "x"
            )))
            .is_err()
        );
        assert_eq!(std::fs::read_to_string(out.join("labels.json")).unwrap(), "first");
        // An earlier output is replaced; a folder of other files is refused and kept.
        publish(&out, Siblings::Visible, labels_like, fill_with("second")).unwrap();
        assert_eq!(std::fs::read_to_string(out.join("labels.json")).unwrap(), "second");
        assert!(!root.path().join("labels.old").exists());
        let foreign = root.path().join("notes");
        std::fs::create_dir_all(&foreign).unwrap();
        std::fs::write(foreign.join("keep.txt"), "mine").unwrap();
        let refused = publish(&foreign, Siblings::Visible, labels_like, fill_with("x")).unwrap_err();
        assert!(refused.to_string().contains("refusing to replace it"), "{refused}");
        assert_eq!(std::fs::read_to_string(foreign.join("keep.txt")).unwrap(), "mine");
    }
}
