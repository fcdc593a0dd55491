//! One writer per output: an exclusive advisory lock (the OS's `flock`, taken through
//! `std::fs::File::try_lock`) on a small file that names its holder's pid.
//!
//! The OS releases the lock when its holder exits, however it exits, so a writer killed
//! with `kill -9` never blocks the next one; the file left behind is only a name. A second
//! writer is refused at once, never queued: two processes appending to one
//! `results.jsonl` or checkpointing into one run would each trust a file the other changes.
//!
//! Outputs that exist while they are written (a training run, an `eval sim` directory) hold
//! `DIR/.sparkvla.lock`; outputs assembled in a staging sibling and renamed into place (a
//! dataset, a label set, a policy bundle) hold `.NAME.lock` beside them, the one name the
//! staging folder and the finished output share.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use crate::error::{DataError, Result};

/// The lock file inside a locked directory.
pub const LOCK_FILE: &str = ".sparkvla.lock";

/// An exclusive lock on an output, held until dropped.
#[derive(Debug)]
pub struct OutputLock {
    output: PathBuf,
    // Dropping the handle releases the lock.
    _file: File,
}

impl OutputLock {
    /// Locks directory `dir` for this process, creating it.
    pub fn directory(dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
        Self::take(&dir.join(LOCK_FILE), dir)
    }

    /// Locks `output`, which is published by renaming a staging sibling into place, through
    /// `.NAME.lock` beside it (its parent folder is created).
    pub fn beside(output: &Path) -> Result<Self> {
        // `.` or `..` name their folder only once resolved.
        let resolved = match output.file_name() {
            Some(_) => output.to_owned(),
            None => std::fs::canonicalize(output).map_err(|e| DataError::io(output, e))?,
        };
        let name = resolved.file_name().map(|n| n.to_string_lossy().into_owned()).ok_or_else(|| {
            DataError::io(output, std::io::Error::new(std::io::ErrorKind::InvalidInput, "names no folder"))
        })?;
        let parent = resolved.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        std::fs::create_dir_all(parent).map_err(|e| DataError::io(parent, e))?;
        Self::take(&parent.join(format!(".{name}.lock")), output)
    }

    /// The output this lock holds.
    pub fn output(&self) -> &Path {
        &self.output
    }

    fn take(lock: &Path, output: &Path) -> Result<Self> {
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(lock)
            .map_err(|e| DataError::io(lock, e))?;
        match file.try_lock() {
            Ok(()) => {
                // The holder's pid, for the message the next writer gets.
                let pid = format!("{}\n", std::process::id());
                file.set_len(0)
                    .and_then(|()| file.seek(SeekFrom::Start(0)))
                    .and_then(|_| file.write_all(pid.as_bytes()))
                    .and_then(|()| file.flush())
                    .map_err(|e| DataError::io(lock, e))?;
                Ok(Self { output: output.to_owned(), _file: file })
            }
            Err(TryLockError::WouldBlock) => {
                let mut text = String::new();
                // The holder may be between truncating and writing its pid: then none is named.
                let _ = file.read_to_string(&mut text);
                Err(DataError::Locked { path: output.to_owned(), holder: text.trim().parse().ok() })
            }
            // File systems without `flock` (Lustre mounted without it, some FUSE mounts):
            // writing goes on unguarded rather than not at all.
            Err(TryLockError::Error(e)) if e.kind() == std::io::ErrorKind::Unsupported => {
                tracing::warn!(
                    "{}: the file system takes no locks; a second writer would not be refused",
                    lock.display()
                );
                Ok(Self { output: output.to_owned(), _file: file })
            }
            Err(TryLockError::Error(e)) => Err(DataError::io(lock, e)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_writer_is_refused_naming_the_holder_until_the_first_lets_go() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("run");
        let first = OutputLock::directory(&run).unwrap();
        // flock locks belong to the open file description, so a second open in this process
        // stands for a second process.
        let refused = OutputLock::directory(&run).unwrap_err();
        match &refused {
            DataError::Locked { path, holder } => {
                assert_eq!(path, &run);
                assert_eq!(*holder, Some(std::process::id()));
            }
            other => panic!("{other}"),
        }
        assert!(refused.to_string().contains(&format!("pid {}", std::process::id())), "{refused}");
        drop(first);
        OutputLock::directory(&run).unwrap();
    }

    #[test]
    fn outputs_renamed_into_place_lock_beside_themselves() {
        let dir = tempfile::tempdir().unwrap();
        let labels = dir.path().join("labels");
        let held = OutputLock::beside(&labels).unwrap();
        assert!(dir.path().join(".labels.lock").is_file());
        assert!(!labels.exists(), "the output itself is left to its writer");
        assert!(matches!(OutputLock::beside(&labels), Err(DataError::Locked { .. })));
        // Another output in the same folder is another lock; `.` is the folder it names.
        OutputLock::beside(&dir.path().join("labels-val")).unwrap();
        std::fs::create_dir_all(dir.path().join("a/b")).unwrap();
        let _parent = OutputLock::beside(&dir.path().join("a/b/..")).unwrap();
        assert!(dir.path().join(".a.lock").is_file());
        assert!(matches!(OutputLock::beside(&dir.path().join("a")), Err(DataError::Locked { .. })));
        drop(held);
        OutputLock::beside(&labels).unwrap();
    }
}
