//! Exclusive advisory locks on folders that one process at a time may write (a run folder, the
//! `--out` of `viper synth`).
//!
//! The lock is an OS file lock (`flock` on Unix, `LockFileEx` on Windows, through the `fs4`
//! crate) on `DIR/.viper.lock`. The OS drops it when the process ends, however it ends, so a
//! killed job never leaves a folder locked; a second process fails at once instead of racing
//! the first one's renames. The file itself stays (removing it would race with a process that
//! has just opened it); it holds the pid of the last holder, for the error message.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

use anyhow::Context;

/// Name of the lock file inside a locked folder.
pub const LOCK_FILE: &str = ".viper.lock";

/// An exclusive lock on a folder, held until dropped.
#[derive(Debug)]
pub struct DirLock {
    _file: File,
    path: PathBuf,
}

impl DirLock {
    /// Locks `dir` (which must exist) or fails at once, naming the folder and the holder's pid,
    /// when another process holds it. `what` says what the folder is, for the message.
    pub fn acquire(dir: &Path, what: &str) -> anyhow::Result<Self> {
        let path = dir.join(LOCK_FILE);
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .with_context(|| format!("cannot open the lock file {}", path.display()))?;
        // Fully qualified: std's `File::try_lock` (Rust 1.89) is newer than this crate's MSRV.
        match fs4::FileExt::try_lock(&file) {
            Ok(()) => {}
            Err(fs4::TryLockError::WouldBlock) => {
                let mut holder = String::new();
                let _ = file.read_to_string(&mut holder);
                let holder = holder.trim();
                let by = if holder.is_empty() {
                    String::new()
                } else {
                    format!(" (process {holder})")
                };
                // The absolute path: a relative one says little in a cluster job's log.
                let shown = dir.canonicalize().unwrap_or_else(|_| dir.to_path_buf());
                anyhow::bail!(
                    "{} ({what}) is in use by another viper process{by}: wait for it to end or \
                     use another folder (lock {})",
                    shown.display(),
                    shown.join(LOCK_FILE).display()
                );
            }
            Err(fs4::TryLockError::Error(e)) => {
                return Err(e).with_context(|| format!("cannot lock {}", path.display()));
            }
        }
        // The pid is only for messages: failing to write it does not matter.
        let _ = file
            .set_len(0)
            .and_then(|_| file.rewind())
            .and_then(|_| writeln!(file, "{}", std::process::id()));
        Ok(Self { _file: file, path })
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_on_the_same_folder_fails_at_once_until_the_first_is_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let first = DirLock::acquire(dir.path(), "a run folder").unwrap();
        let shown = dir.path().canonicalize().unwrap();
        let err = DirLock::acquire(dir.path(), "a run folder").unwrap_err();
        let msg = format!("{err:#}");
        assert!(
            msg.contains("in use by another viper process")
                && msg.contains(&shown.display().to_string())
                && msg.contains(&format!("process {}", std::process::id())),
            "{msg}"
        );
        drop(first);
        let again = DirLock::acquire(dir.path(), "a run folder").unwrap();
        assert_eq!(again.path(), dir.path().join(LOCK_FILE));
    }

    #[test]
    fn a_missing_folder_is_a_clear_error() {
        let err = DirLock::acquire(Path::new("/nonexistent-dir-xyz"), "x").unwrap_err();
        assert!(
            format!("{err:#}").contains("/nonexistent-dir-xyz"),
            "{err:#}"
        );
    }
}
