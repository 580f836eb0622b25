//! Atomic file writes: write to a temporary file beside the target, then
//! rename, so a crash never leaves a half-written file that looks valid.
//!
//! Every temporary file is registered while it exists, so that
//! [`remove_temporaries`] (called from the CLI's Ctrl-C / SIGTERM handler,
//! see [`install_interrupt_cleanup`]) can delete the ones a signal would
//! otherwise leave behind. A new file gets the mode `File::create` would give
//! it (0666 less the umask); a replaced file keeps its mode.

use crate::{Error, Result};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// Temporary files being written now (removed on interrupt).
static TEMPORARIES: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

fn lock() -> std::sync::MutexGuard<'static, Vec<PathBuf>> {
    // A panic while holding the lock leaves a valid list: keep using it.
    TEMPORARIES.lock().unwrap_or_else(|e| e.into_inner())
}

/// Registers a temporary path for the life of the guard.
struct Registered(PathBuf);

impl Registered {
    fn new(path: &Path) -> Registered {
        lock().push(path.to_path_buf());
        Registered(path.to_path_buf())
    }
}

impl Drop for Registered {
    fn drop(&mut self) {
        let mut list = lock();
        if let Some(i) = list.iter().position(|p| *p == self.0) {
            list.swap_remove(i);
        }
    }
}

/// Removes every temporary file being written now; returns how many were
/// removed. Safe to call from a signal-handling thread.
pub fn remove_temporaries() -> usize {
    remove_temporaries_under(None)
}

/// [`remove_temporaries`] for the temporaries under `dir` only (all when
/// `None`; paths may be relative to the working folder).
fn remove_temporaries_under(dir: Option<&Path>) -> usize {
    let list = lock();
    list.iter()
        .filter(|p| dir.is_none_or(|d| p.starts_with(d)) && std::fs::remove_file(p).is_ok())
        .count()
}

/// Installs a Ctrl-C / SIGTERM handler that removes the temporary files of
/// writes in progress and exits with status 130. Call once, early (the CLI
/// does); a second call returns an error.
pub fn install_interrupt_cleanup() -> Result<()> {
    ctrlc::set_handler(|| {
        remove_temporaries();
        std::process::exit(130);
    })
    .map_err(|e| Error::Invalid(format!("cannot install the interrupt handler: {e}")))
}

/// Writes `path` atomically: `write` fills a buffered temporary file in the
/// same folder, which is renamed over `path` only when `write` succeeded.
/// On any error the temporary file is removed and `path` is left untouched.
pub fn write_atomic<F>(path: &Path, write: F) -> Result<()>
where
    F: FnOnce(&mut dyn Write) -> Result<()>,
{
    write_atomic_checked(path, write, |_| Ok(()))
}

/// [`write_atomic`], with `check` reading the written temporary file before
/// it is renamed over `path`: on its error nothing is written.
pub fn write_atomic_checked<F, C>(path: &Path, write: F, check: C) -> Result<()>
where
    F: FnOnce(&mut dyn Write) -> Result<()>,
    C: FnOnce(&std::fs::File) -> Result<()>,
{
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let mut builder = tempfile::Builder::new();
    builder.prefix(".eigenlight-").suffix(".tmp");
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        // Created with 0666: the kernel applies the umask, as for File::create.
        builder.permissions(std::fs::Permissions::from_mode(0o666));
    }
    let tmp = builder
        .tempfile_in(dir)
        // tempfile's message names a temporary file that never came to be.
        .map_err(|e| {
            Error::io(
                path,
                std::io::Error::new(
                    e.kind(),
                    format!("cannot write in folder {}: {}", dir.display(), e.kind()),
                ),
            )
        })?;
    let _registered = Registered::new(tmp.path());
    // Replacing a file keeps its permissions.
    if let Ok(meta) = std::fs::metadata(path)
        && meta.is_file()
    {
        std::fs::set_permissions(tmp.path(), meta.permissions()).map_err(|e| Error::io(path, e))?;
    }
    {
        let mut w = BufWriter::new(tmp.as_file());
        write(&mut w)?;
        w.flush().map_err(|e| Error::io(path, e))?;
    }
    tmp.as_file().sync_all().map_err(|e| Error::io(path, e))?;
    check(tmp.as_file())?;
    tmp.persist(path).map_err(|e| Error::io(path, e.error))?;
    Ok(())
}

/// Writes `bytes` to `path` atomically.
pub fn write_bytes_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic(path, |w| w.write_all(bytes).map_err(|e| Error::io(path, e)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failed_write_leaves_no_file() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("out.bin");
        let r = write_atomic(&target, |_| Err(Error::Invalid("boom".into())));
        assert!(r.is_err());
        assert!(!target.exists());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }

    #[test]
    fn write_replaces_target() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("out.bin");
        write_bytes_atomic(&target, b"one").unwrap();
        write_bytes_atomic(&target, b"two").unwrap();
        assert_eq!(std::fs::read(&target).unwrap(), b"two");
    }

    #[test]
    fn temporaries_are_registered_while_written_and_removable() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("out.bin");
        let r = write_atomic(&target, |_| {
            let tmp: Vec<_> = lock()
                .iter()
                .filter(|p| p.starts_with(dir.path()))
                .cloned()
                .collect();
            assert_eq!(tmp.len(), 1);
            assert!(tmp[0].exists());
            // What the interrupt handler does.
            assert_eq!(remove_temporaries_under(Some(dir.path())), 1);
            assert!(!tmp[0].exists());
            Err(Error::Invalid("interrupted".into()))
        });
        assert!(r.is_err());
        assert!(!lock().iter().any(|p| p.starts_with(dir.path())));
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }

    #[cfg(unix)]
    #[test]
    fn new_files_follow_the_umask_and_replaced_files_keep_their_mode() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let fresh = dir.path().join("fresh.bin");
        let plain = dir.path().join("plain.bin");
        std::fs::File::create(&plain).unwrap();
        write_bytes_atomic(&fresh, b"x").unwrap();
        let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode(&fresh), mode(&plain), "same mode as File::create");
        std::fs::set_permissions(&plain, std::fs::Permissions::from_mode(0o640)).unwrap();
        write_bytes_atomic(&plain, b"y").unwrap();
        assert_eq!(mode(&plain), 0o640);
    }
}
