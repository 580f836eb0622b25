//! Atomic writes: a file is written to a temporary file beside its target
//! and renamed over it, a folder is written whole into a temporary sibling
//! and renamed into place, so a crash, a full disk or Ctrl-C never leaves a
//! half-written file or folder that looks valid.
//!
//! Every temporary file and folder is registered while it exists, so that
//! [`remove_temporaries`] (called from the CLI's Ctrl-C / SIGTERM handler,
//! see [`install_interrupt_cleanup`]) can delete the ones a signal would
//! otherwise leave behind. A new file or folder gets the mode `File::create`
//! or `create_dir` would give it (the umask applies); a replaced one keeps
//! its mode. A write to a symbolic link replaces the link's target
//! ([`crate::files::write_target`]) and leaves the link a link.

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

/// Removes every temporary file and folder being written now; returns how
/// many were removed. Safe to call from a signal-handling thread.
pub fn remove_temporaries() -> usize {
    remove_temporaries_under(None)
}

/// [`remove_temporaries`] for the temporaries under `dir` only (all when
/// `None`; paths may be relative to the working folder).
fn remove_temporaries_under(dir: Option<&Path>) -> usize {
    let list = lock();
    list.iter()
        .filter(|p| {
            dir.is_none_or(|d| p.starts_with(d))
                && (std::fs::remove_file(p).is_ok() || std::fs::remove_dir_all(p).is_ok())
        })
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
/// When `path` is a symbolic link, its target is written (the temporary
/// file lies in the target's folder) and the link stays.
pub fn write_atomic<F>(path: &Path, write: F) -> Result<()>
where
    F: FnOnce(&mut dyn Write) -> Result<()>,
{
    write_atomic_checked(path, write, |_| Ok(()))
}

/// The folder `path` lies in (`.` for a bare name).
fn folder_of(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// The error for `shown` when no temporary file or folder can be made in
/// `dir` (the OS error's kind, not the temporary's name, which never came
/// to be).
fn cannot_write_in(shown: &Path, dir: &Path, e: std::io::Error) -> Error {
    Error::io(
        shown,
        std::io::Error::new(
            e.kind(),
            format!(
                "cannot write in folder {}: {}",
                crate::error::escaped(dir),
                e.kind()
            ),
        ),
    )
}

/// [`write_atomic`], with `check` reading the written temporary file before
/// it is renamed over `path`: on its error nothing is written.
pub fn write_atomic_checked<F, C>(path: &Path, write: F, check: C) -> Result<()>
where
    F: FnOnce(&mut dyn Write) -> Result<()>,
    C: FnOnce(&std::fs::File) -> Result<()>,
{
    let (target, tmp, _registered) = temporary_beside(path)?;
    {
        let mut w = BufWriter::new(tmp.as_file());
        write(&mut w)?;
        w.flush().map_err(|e| Error::io(path, e))?;
    }
    tmp.as_file().sync_all().map_err(|e| Error::io(path, e))?;
    check(tmp.as_file())?;
    tmp.persist(&target).map_err(|e| Error::io(path, e.error))?;
    Ok(())
}

/// The file `path` names (a link's target), and a registered temporary
/// file beside it with the mode the file would have.
fn temporary_beside(path: &Path) -> Result<(PathBuf, tempfile::NamedTempFile, Registered)> {
    let target = crate::files::write_target(path)?;
    let dir = folder_of(&target);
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
        .map_err(|e| cannot_write_in(path, dir, e))?;
    let registered = Registered::new(tmp.path());
    // Replacing a file keeps its permissions.
    if let Ok(meta) = std::fs::metadata(&target)
        && meta.is_file()
    {
        std::fs::set_permissions(tmp.path(), meta.permissions()).map_err(|e| Error::io(path, e))?;
    }
    Ok((target, tmp, registered))
}

/// A file written in steps (by work that cannot be one closure of
/// [`write_atomic`]) and put in place whole by [`AtomicFile::commit`];
/// dropped uncommitted, nothing is written.
pub struct AtomicFile {
    shown: PathBuf,
    target: PathBuf,
    writer: BufWriter<tempfile::NamedTempFile>,
    _registered: Registered,
}

impl AtomicFile {
    /// Starts writing `path`: a temporary file beside it.
    pub fn create(path: &Path) -> Result<AtomicFile> {
        let (target, tmp, registered) = temporary_beside(path)?;
        Ok(AtomicFile {
            shown: path.to_path_buf(),
            target,
            writer: BufWriter::with_capacity(1 << 20, tmp),
            _registered: registered,
        })
    }

    /// Appends `bytes`.
    pub fn write(&mut self, bytes: &[u8]) -> Result<()> {
        self.writer
            .write_all(bytes)
            .map_err(|e| Error::io(&self.shown, e))
    }

    /// Puts the file in place (synced first).
    pub fn commit(self) -> Result<()> {
        let shown = self.shown;
        let tmp = self
            .writer
            .into_inner()
            .map_err(|e| Error::io(&shown, e.into_error()))?;
        tmp.as_file().sync_all().map_err(|e| Error::io(&shown, e))?;
        tmp.persist(&self.target)
            .map_err(|e| Error::io(&shown, e.error))?;
        Ok(())
    }
}

/// Writes `bytes` as the new file `path` in a folder that
/// [`write_folder`] is filling: that folder is read by no one until it
/// takes its place whole, so the file needs no temporary name of its own
/// (a rename each) — it is created (refused if it exists), written and
/// synced before the folder moves.
pub fn write_in_new_folder(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(path)
        .map_err(|e| Error::io(path, e))?;
    file.write_all(bytes).map_err(|e| Error::io(path, e))?;
    file.sync_all().map_err(|e| Error::io(path, e))
}

/// [`write_in_new_folder`] of every (path, bytes) of `files`, by more
/// threads than there are cores: each file waits for its sync, and the
/// syncs overlap (a tile pyramid's 2,600 files took 0.25 s on 16 threads
/// against 1.8 s on 2, on a virtual disk). The first error is returned.
pub fn write_many_in_new_folder(files: &[(PathBuf, &[u8])]) -> Result<()> {
    use std::sync::Mutex;
    use std::sync::atomic::{AtomicUsize, Ordering};
    const WRITERS: usize = 16;
    let next = AtomicUsize::new(0);
    let failed: Mutex<Option<Error>> = Mutex::new(None);
    std::thread::scope(|scope| {
        for _ in 0..WRITERS.min(files.len()) {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some((path, bytes)) = files.get(i) else {
                        return;
                    };
                    if let Err(e) = write_in_new_folder(path, bytes) {
                        // The others stop at their next file.
                        next.store(files.len(), Ordering::Relaxed);
                        let mut f = failed.lock().unwrap_or_else(|p| p.into_inner());
                        f.get_or_insert(e);
                        return;
                    }
                }
            });
        }
    });
    match failed.into_inner().unwrap_or_else(|p| p.into_inner()) {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

/// Writes `bytes` to `path` atomically.
pub fn write_bytes_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic(path, |w| w.write_all(bytes).map_err(|e| Error::io(path, e)))
}

/// What a folder output is, for [`write_folder`]: its name in messages and
/// the entries an earlier output of its kind holds, so that only such a
/// folder (or an empty one) is replaced, never one holding a user's files.
#[derive(Debug, Clone, Copy)]
pub struct FolderKind {
    /// What the folder is, e.g. "web viewer folder".
    pub what: &'static str,
    /// Whether an entry of that name (file or folder) is one this kind of
    /// output writes.
    pub owns: fn(&str) -> bool,
}

/// Checks, before any work, that folder `target` can be written as a
/// `kind` output by [`write_folder`]: it is not a file, its parent folder
/// exists, and when it exists it is empty or holds only what an earlier
/// output of this kind holds. The error names the folder (and the first
/// foreign entry) and says what to do.
pub fn check_folder_output(target: &Path, kind: &FolderKind) -> Result<()> {
    let resolved = crate::files::write_target(target)?;
    let fail = |detail: String| {
        Error::io(
            target,
            std::io::Error::new(std::io::ErrorKind::InvalidInput, detail),
        )
    };
    match std::fs::metadata(&resolved) {
        Ok(m) if m.is_dir() => {
            let entries = std::fs::read_dir(&resolved).map_err(|e| Error::io(target, e))?;
            let mut foreign: Vec<String> = entries
                .filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| !(kind.owns)(n))
                .collect();
            foreign.sort();
            if let Some(first) = foreign.first() {
                return Err(fail(format!(
                    "exists and holds {} that a {} does not ({first:?}{}); \
                     give a new or empty folder, or remove it",
                    if foreign.len() == 1 {
                        "a file"
                    } else {
                        "files"
                    },
                    kind.what,
                    if foreign.len() > 1 {
                        format!(" and {} more", foreign.len() - 1)
                    } else {
                        String::new()
                    }
                )));
            }
        }
        Ok(_) => {
            return Err(fail(format!(
                "is a file, not a folder; give a folder name for the {}",
                kind.what
            )));
        }
        Err(_) => {}
    }
    let parent = folder_of(&resolved);
    if !parent.is_dir() {
        return Err(fail(format!(
            "its folder {} does not exist; create it first",
            crate::error::escaped(parent)
        )));
    }
    Ok(())
}

/// A lock beside a folder output, held while it is written: two commands
/// writing one folder at once would otherwise race to rename theirs into
/// place. Released (and its file removed) when dropped.
struct FolderLock {
    path: PathBuf,
    // Held for the flock; registered so an interrupt removes the file too.
    _file: std::fs::File,
    _registered: Registered,
}

impl FolderLock {
    /// Takes the lock for `target` (an absolute, link-free path), or says
    /// that another command holds it.
    fn take(target: &Path, shown: &Path) -> Result<FolderLock> {
        let name = target
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let path = folder_of(target).join(format!(".eigenlight-{name}.lock"));
        // A lock file unlinked by a finishing holder after we opened it is
        // no lock: retry until the one we hold is the one at `path`.
        for _ in 0..100 {
            let file = std::fs::OpenOptions::new()
                .create(true)
                .truncate(false)
                .write(true)
                .open(&path)
                .map_err(|e| Error::io(shown, e))?;
            #[cfg(unix)]
            {
                use std::os::fd::AsRawFd;
                // SAFETY: flock on a descriptor we own.
                if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
                    return Err(Error::io(
                        shown,
                        std::io::Error::new(
                            std::io::ErrorKind::WouldBlock,
                            "another eigenlight command is writing this folder now; \
                             wait for it to finish or choose another folder",
                        ),
                    ));
                }
            }
            let held = file
                .metadata()
                .ok()
                .map(|m| crate::files::FileId::from_metadata(&m));
            if held.is_some() && held == crate::files::FileId::of(&path) {
                let _registered = Registered::new(&path);
                return Ok(FolderLock {
                    path,
                    _file: file,
                    _registered,
                });
            }
        }
        Err(Error::io(
            shown,
            std::io::Error::other("cannot take the folder's lock; try again"),
        ))
    }
}

impl Drop for FolderLock {
    fn drop(&mut self) {
        // Unlinked while still held, so the next writer makes a new one.
        let _ = std::fs::remove_file(&self.path);
    }
}

/// Writes folder `target` whole: `fill` writes into a new temporary folder
/// beside it (its path is `fill`'s argument), which takes `target`'s place
/// only when `fill` succeeded. An existing `target` (see
/// [`check_folder_output`]) is swapped with the new folder in one step
/// where the file system can (Linux's `RENAME_EXCHANGE`) and then removed,
/// so a reader sees the old folder or the new one, never a mix; on any
/// error the temporary folder is removed and `target` is untouched. A lock
/// beside `target` refuses a second writer while one is at work. A symbolic
/// link to a folder has its target written.
pub fn write_folder<T>(
    target: &Path,
    kind: &FolderKind,
    fill: impl FnOnce(&Path) -> Result<T>,
) -> Result<T> {
    check_folder_output(target, kind)?;
    let resolved = crate::files::location(&crate::files::write_target(target)?);
    let _lock = FolderLock::take(&resolved, target)?;
    // Checked again under the lock: another writer may have finished.
    check_folder_output(target, kind)?;
    let parent = folder_of(&resolved);
    let name = resolved
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = new_sibling_folder(parent, &name).map_err(|e| cannot_write_in(target, parent, e))?;
    let registered = Registered::new(&tmp);
    let remove_tmp = |tmp: &Path| {
        let _ = std::fs::remove_dir_all(tmp);
    };
    let value = match fill(&tmp) {
        Ok(v) => v,
        Err(e) => {
            remove_tmp(&tmp);
            return Err(relocated(e, &tmp, target));
        }
    };
    let existing = std::fs::metadata(&resolved).ok();
    if let Some(meta) = &existing {
        // The new folder keeps the old one's mode.
        let _ = std::fs::set_permissions(&tmp, meta.permissions());
    }
    let placed = match existing {
        Some(_) => exchange(&tmp, &resolved).map(|()| true),
        None => std::fs::rename(&tmp, &resolved).map(|()| false),
    };
    match placed {
        // `tmp` now holds the old folder.
        Ok(true) => remove_tmp(&tmp),
        Ok(false) => {}
        Err(e) => {
            remove_tmp(&tmp);
            return Err(Error::io(target, e));
        }
    }
    drop(registered);
    Ok(value)
}

/// `e` with a path under the temporary folder `tmp` told as the same path
/// under `target`, the folder the user named (a temporary name would mean
/// nothing to them).
fn relocated(e: Error, tmp: &Path, target: &Path) -> Error {
    let moved = |p: PathBuf| match p.strip_prefix(tmp) {
        Ok(rest) => target.join(rest),
        Err(_) => p,
    };
    match e {
        Error::Io { path, source } => Error::Io {
            path: moved(path),
            source,
        },
        Error::Format { path, detail } => Error::Format {
            path: moved(path),
            detail,
        },
        Error::Line { path, line, detail } => Error::Line {
            path: moved(path),
            line,
            detail,
        },
        Error::Invalid(m) => Error::Invalid(m.replace(
            &crate::error::escaped(tmp).to_string(),
            &crate::error::escaped(target).to_string(),
        )),
        other => other,
    }
}

/// Makes a new, empty folder `.eigenlight-NAME-N.tmp` in `parent` (mode
/// 0777 less the umask, as `create_dir` gives).
fn new_sibling_folder(parent: &Path, name: &str) -> std::io::Result<PathBuf> {
    use std::sync::atomic::{AtomicU64, Ordering};
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let pid = std::process::id();
    loop {
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        let path = parent.join(format!(".eigenlight-{name}-{pid}-{n}.tmp"));
        match std::fs::create_dir(&path) {
            Ok(()) => return Ok(path),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(e),
        }
    }
}

/// Swaps folders `a` and `b` (both exist): in one step where the file
/// system has `RENAME_EXCHANGE`, else by two renames (old aside, new in;
/// the old put back if the second fails).
fn exchange(a: &Path, b: &Path) -> std::io::Result<()> {
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::ffi::OsStrExt;
        let ca = std::ffi::CString::new(a.as_os_str().as_bytes())?;
        let cb = std::ffi::CString::new(b.as_os_str().as_bytes())?;
        // SAFETY: two NUL-terminated paths; renameat2 by its syscall
        // number (older C libraries lack the wrapper).
        let r = unsafe {
            libc::syscall(
                libc::SYS_renameat2,
                libc::AT_FDCWD,
                ca.as_ptr(),
                libc::AT_FDCWD,
                cb.as_ptr(),
                libc::RENAME_EXCHANGE,
            )
        };
        if r == 0 {
            return Ok(());
        }
        let e = std::io::Error::last_os_error();
        if !matches!(e.raw_os_error(), Some(libc::EINVAL) | Some(libc::ENOSYS)) {
            return Err(e);
        }
    }
    let aside = a.with_extension("old");
    std::fs::rename(b, &aside)?;
    if let Err(e) = std::fs::rename(a, b) {
        let _ = std::fs::rename(&aside, b);
        return Err(e);
    }
    std::fs::rename(&aside, a)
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
    fn many_files_are_written_in_parallel_and_a_failure_named() {
        let dir = tempfile::tempdir().unwrap();
        let names: Vec<PathBuf> = (0..40)
            .map(|i| dir.path().join(format!("{i}.bin")))
            .collect();
        let bytes: Vec<Vec<u8>> = (0..40u8).map(|i| vec![i; i as usize * 7]).collect();
        let files: Vec<(PathBuf, &[u8])> = names
            .iter()
            .cloned()
            .zip(bytes.iter().map(|b| &b[..]))
            .collect();
        write_many_in_new_folder(&files).unwrap();
        for (path, b) in &files {
            assert_eq!(&std::fs::read(path).unwrap()[..], *b);
        }
        // Files are new: one that exists is refused, by name.
        let e = write_many_in_new_folder(&files[5..6])
            .unwrap_err()
            .to_string();
        assert!(e.contains("5.bin"), "{e}");
        let missing = [(dir.path().join("no/such/folder.bin"), &b"x"[..])];
        let e = write_many_in_new_folder(&missing).unwrap_err().to_string();
        assert!(e.contains("folder.bin"), "{e}");
        write_many_in_new_folder(&[]).unwrap();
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

    const WEB: FolderKind = FolderKind {
        what: "test folder",
        owns: |n| n == "index.html" || n.ends_with(".bin"),
    };

    fn names(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn folders_are_written_whole_or_not_at_all() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("web");
        write_folder(&out, &WEB, |d| {
            write_bytes_atomic(&d.join("index.html"), b"one")?;
            write_bytes_atomic(&d.join("a.bin"), b"a")
        })
        .unwrap();
        assert_eq!(names(&out), ["a.bin", "index.html"]);
        // A failed rewrite leaves the old folder as it was, and no temporary.
        let r = write_folder(&out, &WEB, |d| {
            write_bytes_atomic(&d.join("index.html"), b"two")?;
            Err::<(), _>(Error::Invalid("disk full".into()))
        });
        assert!(r.is_err());
        assert_eq!(std::fs::read(out.join("index.html")).unwrap(), b"one");
        assert_eq!(names(dir.path()), ["web"]);
        // A whole rewrite replaces every file: no stale one stays.
        write_folder(&out, &WEB, |d| {
            write_bytes_atomic(&d.join("index.html"), b"three")
        })
        .unwrap();
        assert_eq!(names(&out), ["index.html"]);
        assert_eq!(std::fs::read(out.join("index.html")).unwrap(), b"three");
        assert_eq!(names(dir.path()), ["web"]);
    }

    #[test]
    fn folders_holding_other_files_are_not_replaced() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("docs");
        std::fs::create_dir(&out).unwrap();
        std::fs::write(out.join("thesis.tex"), b"mine").unwrap();
        let e = write_folder(&out, &WEB, |_| Ok(())).unwrap_err();
        let text = format!("{e}: {}", std::error::Error::source(&e).unwrap());
        assert!(
            text.contains("thesis.tex") && text.contains("docs"),
            "{text}"
        );
        assert_eq!(names(&out), ["thesis.tex"]);
        let file = dir.path().join("f");
        std::fs::write(&file, b"x").unwrap();
        assert!(write_folder(&file, &WEB, |_| Ok(())).is_err());
        assert_eq!(std::fs::read(&file).unwrap(), b"x");
    }

    #[cfg(unix)]
    #[test]
    fn a_second_writer_is_refused_while_the_first_works() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("web");
        write_folder(&out, &WEB, |_| {
            let e = write_folder(&out, &WEB, |_| Ok(())).unwrap_err();
            let text = format!("{e}: {}", std::error::Error::source(&e).unwrap());
            assert!(text.contains("another eigenlight"), "{text}");
            write_bytes_atomic(&out.with_file_name("x"), b"").ok();
            Ok(())
        })
        .unwrap();
        std::fs::remove_file(dir.path().join("x")).unwrap();
        assert_eq!(names(dir.path()), ["web"], "the lock file is removed");
    }

    #[cfg(unix)]
    #[test]
    fn writes_through_a_link_replace_its_target() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::create_dir(d.join("real")).unwrap();
        std::fs::write(d.join("real/pic.png"), b"old").unwrap();
        std::os::unix::fs::symlink("real/pic.png", d.join("link.png")).unwrap();
        write_bytes_atomic(&d.join("link.png"), b"new").unwrap();
        assert!(
            std::fs::symlink_metadata(d.join("link.png"))
                .unwrap()
                .file_type()
                .is_symlink()
        );
        assert_eq!(std::fs::read(d.join("real/pic.png")).unwrap(), b"new");
        // A dangling link gets its target made.
        std::os::unix::fs::symlink("real/new.png", d.join("dangling.png")).unwrap();
        write_bytes_atomic(&d.join("dangling.png"), b"made").unwrap();
        assert_eq!(std::fs::read(d.join("real/new.png")).unwrap(), b"made");
        assert_eq!(names(&d.join("real")), ["new.png", "pic.png"]);
    }
}
