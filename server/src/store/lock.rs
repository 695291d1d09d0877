//! One server per data folder. Two processes on one folder would both resume the same
//! running jobs and write their events twice; SQLite's own locking does not stop that.
//! `DATA_DIR/ciqld.lock` is locked exclusively (flock(2), through std's `File::try_lock`)
//! for the life of the process and holds its pid. The kernel drops the lock when the
//! process dies however it dies, so a killed server never leaves a stale lock behind.
use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read as _, Seek as _, Write as _};
use std::path::{Path, PathBuf};

/// The held lock; released when dropped (or when the process ends).
#[derive(Debug)]
pub struct FolderLock {
    _file: File,
    pub path: PathBuf,
}

/// The lock file's name inside the data folder.
pub const LOCK_FILE: &str = "ciqld.lock";

impl FolderLock {
    /// Locks `dir` (created when missing) for this process, or says who holds it.
    pub fn acquire(dir: &Path) -> anyhow::Result<Self> {
        use anyhow::Context as _;
        std::fs::create_dir_all(dir)
            .with_context(|| format!("creating the data folder {}", dir.display()))?;
        let path = dir.join(LOCK_FILE);
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                let mut holder = String::new();
                let _ = file.read_to_string(&mut holder);
                let holder = holder.trim();
                let who = if holder.is_empty() {
                    "another process".to_owned()
                } else {
                    format!("another ciqld (pid {holder})")
                };
                anyhow::bail!(
                    "the data folder {} is in use by {who}; one server per data folder (stop it, or give this one another --data-dir)",
                    dir.display()
                );
            }
            Err(TryLockError::Error(e)) => {
                return Err(e).with_context(|| format!("locking {}", path.display()));
            }
        }
        file.set_len(0)
            .and_then(|()| file.rewind())
            .and_then(|()| writeln!(file, "{}", std::process::id()))
            .and_then(|()| file.sync_all())
            .with_context(|| format!("writing {}", path.display()))?;
        Ok(Self { _file: file, path })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_on_the_folder_names_the_holder() {
        let dir = tempfile::tempdir().unwrap();
        let held = FolderLock::acquire(dir.path()).unwrap();
        assert_eq!(
            std::fs::read_to_string(&held.path).unwrap().trim(),
            std::process::id().to_string()
        );
        let e = FolderLock::acquire(dir.path()).unwrap_err().to_string();
        assert!(
            e.contains(&format!("pid {}", std::process::id()))
                && e.contains(&dir.path().display().to_string()),
            "{e}"
        );
        drop(held);
        FolderLock::acquire(dir.path()).unwrap();
    }
}
