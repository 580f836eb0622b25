//! The rules every file the program touches follows, in one place.
//!
//! - **Inputs are regular files, read within a bound.** [`open_input`] and
//!   [`read_input`] refuse anything that is not a regular file after
//!   following links (a FIFO would block forever, `/dev/zero` would read
//!   until memory runs out), without blocking on the open, and refuse a file
//!   larger than what its format can be ([`TEXT_MAX_BYTES`] for light
//!   files and lists, a bound per format elsewhere).
//! - **Outputs never replace inputs.** [`check_outputs`] compares every
//!   output of a command with its inputs and its other outputs by file
//!   identity (device and inode: hard links and symbolic links included),
//!   not by name, and refuses an output folder that holds an input.
//! - **Writes go through links.** [`write_target`] is where a write to a
//!   path lands: a symbolic link's final target, so that writing
//!   `link.png` replaces the file it points at (atomically, in the
//!   target's folder, see [`crate::atomic`]) and leaves the link a link,
//!   as `cp` and editors do.

use crate::{Error, Result};
use std::collections::HashMap;
use std::fs::{File, Metadata};
use std::io::Read;
use std::path::{Path, PathBuf};

/// The largest text input (a `.lp`, a light list, an `info.json`): 256 MiB,
/// some 8 million lights; a real dome's `.lp` is a few kilobytes.
pub const TEXT_MAX_BYTES: u64 = 256 << 20;

/// How many symbolic links a path may pass through before it counts as a
/// loop (Linux's own limit).
const MAX_LINKS: usize = 40;

/// Why a path is not a regular file (after following links).
#[derive(Debug)]
pub enum NotRegular {
    /// Nothing is there.
    Missing(std::io::Error),
    /// A symbolic link to nothing.
    Dangling,
    /// A loop of symbolic links.
    Loop,
    /// A folder.
    Folder,
    /// A FIFO, socket or device: what it is, e.g. "a FIFO (named pipe)".
    Special(&'static str),
    /// Its metadata cannot be read.
    Unreadable(std::io::Error),
}

impl NotRegular {
    /// What a file of type `ft` is, when not a regular file.
    fn of_type(ft: std::fs::FileType) -> NotRegular {
        if ft.is_dir() {
            NotRegular::Folder
        } else {
            NotRegular::Special(kind_of_special(ft))
        }
    }

    /// The text after the path in a message; `wanted` is the kind of file
    /// asked for ("a regular file", "an image file").
    pub fn describe(&self, wanted: &str) -> String {
        match self {
            NotRegular::Missing(_) => "does not exist".into(),
            NotRegular::Dangling => "is a symbolic link to nothing (dangling); fix the link".into(),
            NotRegular::Loop => "is a loop of symbolic links; fix the link".into(),
            NotRegular::Folder => format!("is a folder, not {wanted}"),
            NotRegular::Special(kind) => format!("is {kind}, not a regular file; give {wanted}"),
            NotRegular::Unreadable(e) => format!("cannot be read ({e})"),
        }
    }

    /// As an error for `path`: the operating system's own where it said
    /// what is wrong (missing, unreadable), else [`NotRegular::describe`].
    fn into_error(self, path: &Path) -> Error {
        match self {
            NotRegular::Missing(e) | NotRegular::Unreadable(e) => Error::io(path, e),
            other => Error::io(
                path,
                std::io::Error::new(
                    std::io::ErrorKind::InvalidInput,
                    other.describe("a regular file"),
                ),
            ),
        }
    }
}

/// `path`'s metadata after following links, or why it is not a regular
/// file: the one test of every input (the dataset's images included).
pub fn classify(path: &Path) -> std::result::Result<Metadata, NotRegular> {
    match std::fs::metadata(path) {
        Ok(m) if m.is_file() => Ok(m),
        Ok(m) => Err(NotRegular::of_type(m.file_type())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            if std::fs::symlink_metadata(path).is_ok() {
                Err(NotRegular::Dangling)
            } else {
                Err(NotRegular::Missing(e))
            }
        }
        Err(e) if e.raw_os_error() == Some(libc::ELOOP) => Err(NotRegular::Loop),
        Err(e) => Err(NotRegular::Unreadable(e)),
    }
}

/// `path`'s metadata after following links, or an error that names the
/// path and says what it is when it is not a regular file.
pub fn regular_file_metadata(path: &Path) -> Result<Metadata> {
    classify(path).map_err(|n| n.into_error(path))
}

#[cfg(unix)]
fn kind_of_special(ft: std::fs::FileType) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    if ft.is_fifo() {
        "a FIFO (named pipe)"
    } else if ft.is_socket() {
        "a socket"
    } else if ft.is_char_device() {
        "a character device"
    } else if ft.is_block_device() {
        "a block device"
    } else {
        "a special file"
    }
}

#[cfg(not(unix))]
fn kind_of_special(_: std::fs::FileType) -> &'static str {
    "a special file"
}

/// Opens `path` for reading after checking that it is a regular file of at
/// most `max_bytes`. The open does not block (a FIFO swapped in between the
/// check and the open is opened non-blocking and refused by the check of
/// the open file), and the bound names the file, its size and the limit.
pub fn open_input(path: &Path, max_bytes: u64) -> Result<File> {
    regular_file_metadata(path)?;
    let file = open_nonblocking(path).map_err(|e| Error::io(path, e))?;
    let meta = file.metadata().map_err(|e| Error::io(path, e))?;
    if !meta.is_file() {
        return Err(NotRegular::of_type(meta.file_type()).into_error(path));
    }
    if meta.len() > max_bytes {
        return Err(too_large(path, meta.len(), max_bytes));
    }
    Ok(file)
}

#[cfg(unix)]
fn open_nonblocking(path: &Path) -> std::io::Result<File> {
    use std::os::unix::fs::OpenOptionsExt;
    let file = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(path)?;
    // Regular files ignore O_NONBLOCK, but clear it so the descriptor is
    // an ordinary one for whatever reads it next.
    // SAFETY: fcntl on a descriptor this function owns.
    unsafe {
        use std::os::fd::AsRawFd;
        let fd = file.as_raw_fd();
        let flags = libc::fcntl(fd, libc::F_GETFL);
        if flags >= 0 {
            libc::fcntl(fd, libc::F_SETFL, flags & !libc::O_NONBLOCK);
        }
    }
    Ok(file)
}

#[cfg(not(unix))]
fn open_nonblocking(path: &Path) -> std::io::Result<File> {
    File::open(path)
}

/// The error for a file of `len` bytes over its format's bound.
fn too_large(path: &Path, len: u64, max: u64) -> Error {
    Error::format(
        path,
        format!(
            "is {} bytes, more than such a file can be ({} at most); check that it is the right file",
            len, max
        ),
    )
}

/// Reads all of `path` (a regular file of at most `max_bytes`; see
/// [`open_input`]). A file that grows past the bound while it is read is
/// refused too.
pub fn read_input(path: &Path, max_bytes: u64) -> Result<Vec<u8>> {
    let file = open_input(path, max_bytes)?;
    let len = file.metadata().map(|m| m.len()).unwrap_or(0);
    let mut bytes = Vec::with_capacity(len.min(max_bytes) as usize);
    file.take(max_bytes.saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(|e| Error::io(path, e))?;
    if bytes.len() as u64 > max_bytes {
        return Err(too_large(path, bytes.len() as u64, max_bytes));
    }
    Ok(bytes)
}

/// Where a write to `path` lands: `path` itself, or when it is a symbolic
/// link, the end of its chain of links (relative targets are resolved
/// against the link's folder). The target need not exist: writing through
/// a dangling link creates its target, as `cp` does.
pub fn write_target(path: &Path) -> Result<PathBuf> {
    let mut current = path.to_path_buf();
    for _ in 0..MAX_LINKS {
        match std::fs::symlink_metadata(&current) {
            Ok(m) if m.file_type().is_symlink() => {
                let target = std::fs::read_link(&current).map_err(|e| Error::io(&current, e))?;
                current = match current.parent() {
                    Some(dir) if target.is_relative() => dir.join(target),
                    _ => target,
                };
            }
            _ => return Ok(current),
        }
    }
    Err(NotRegular::Loop.into_error(path))
}

/// A file's identity: its device and inode, so two names (hard links,
/// symbolic links, `a/../b`) of one file compare equal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct FileId {
    dev: u64,
    ino: u64,
}

impl FileId {
    /// The identity of the file at `path` (links followed), or `None` when
    /// nothing is there.
    pub fn of(path: &Path) -> Option<FileId> {
        std::fs::metadata(path)
            .ok()
            .map(|m| FileId::from_metadata(&m))
    }

    #[cfg(unix)]
    pub(crate) fn from_metadata(m: &Metadata) -> FileId {
        use std::os::unix::fs::MetadataExt;
        FileId {
            dev: m.dev(),
            ino: m.ino(),
        }
    }

    #[cfg(not(unix))]
    pub(crate) fn from_metadata(m: &Metadata) -> FileId {
        // Without inodes, the size and modification time stand in; the
        // locations' comparison in `check_outputs` does the rest.
        FileId {
            dev: m.len(),
            ino: m
                .modified()
                .ok()
                .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                .map_or(0, |d| d.as_nanos() as u64),
        }
    }
}

/// `path` made absolute, with its longest existing ancestor resolved
/// (links, `..`) and the rest appended as written: one spelling for a
/// place whether or not a file is there yet.
pub fn location(path: &Path) -> PathBuf {
    let absolute = if path.is_absolute() {
        path.to_path_buf()
    } else {
        std::env::current_dir()
            .map(|d| d.join(path))
            .unwrap_or_else(|_| path.to_path_buf())
    };
    let mut rest = Vec::new();
    let mut head = absolute.as_path();
    loop {
        if let Ok(c) = std::fs::canonicalize(head) {
            let mut out = c;
            for part in rest.iter().rev() {
                out.push(part);
            }
            return out;
        }
        match (head.parent(), head.file_name()) {
            (Some(parent), Some(name)) => {
                rest.push(name.to_os_string());
                head = parent;
            }
            _ => return absolute,
        }
    }
}

/// One output of a command.
#[derive(Debug, Clone, Copy)]
pub enum Output<'a> {
    /// A file, written atomically (through a link to its target).
    File(&'a Path),
    /// A folder, written whole into a temporary sibling and renamed into
    /// place ([`crate::atomic::write_folder`]): whatever it held is
    /// replaced.
    Folder(&'a Path),
}

impl Output<'_> {
    fn path(&self) -> &Path {
        match self {
            Output::File(p) | Output::Folder(p) => p,
        }
    }
}

/// Checks, before any work, that no output of a command is one of its
/// inputs or another of its outputs, by file identity (so a hard link, a
/// symbolic link or another spelling of an input is caught), and that no
/// output folder holds an input or a file output (replacing the folder
/// would delete it). `inputs` are the files the command reads. The error
/// names both paths and says what to do.
pub fn check_outputs(inputs: &[PathBuf], outputs: &[Output]) -> Result<()> {
    let input_ids: HashMap<FileId, &PathBuf> = inputs
        .iter()
        .filter_map(|p| FileId::of(p).map(|id| (id, p)))
        .collect();
    // By place and by identity (a sequence may have 100,000 frames).
    let mut places: HashMap<PathBuf, &Path> = HashMap::new();
    let mut ids: HashMap<FileId, &Path> = HashMap::new();
    for out in outputs {
        let path = out.path();
        let target = write_target(path)?;
        let id = FileId::of(&target);
        if let (Output::File(_), Some(id)) = (out, id)
            && let Some(input) = input_ids.get(&id)
        {
            return Err(Error::Invalid(format!(
                "output {} is the input {}: writing it would replace what this command reads; choose another output",
                crate::error::escaped(path),
                crate::error::escaped(input)
            )));
        }
        let same = places
            .insert(location(&target), path)
            .or_else(|| id.and_then(|id| ids.insert(id, path)));
        if let Some(other) = same {
            return Err(Error::Invalid(format!(
                "outputs {} and {} are the same file: give each output its own name",
                crate::error::escaped(other),
                crate::error::escaped(path)
            )));
        }
    }
    for out in outputs {
        let Output::Folder(folder) = out else {
            continue;
        };
        let place = location(&write_target(folder)?);
        if let Some(input) = inputs.iter().find(|i| location(i).starts_with(&place)) {
            return Err(Error::Invalid(format!(
                "output folder {} holds the input {}: writing the folder would replace it; choose another output folder",
                crate::error::escaped(folder),
                crate::error::escaped(input)
            )));
        }
        for other in outputs {
            if let Output::File(file) = other
                && location(&write_target(file)?).starts_with(&place)
            {
                return Err(Error::Invalid(format!(
                    "output {} lies in the output folder {}, which is written whole: put it elsewhere",
                    crate::error::escaped(file),
                    crate::error::escaped(folder)
                )));
            }
        }
    }
    Ok(())
}

/// Fills `buf` from `file` at `offset`, without moving the file's cursor
/// where the platform reads at an offset (Unix, Windows): several threads
/// may then read one file at once. Elsewhere it seeks, so one reader only.
pub(crate) fn read_at(file: &File, offset: u64, buf: &mut [u8]) -> std::io::Result<()> {
    #[cfg(unix)]
    {
        std::os::unix::fs::FileExt::read_exact_at(file, buf, offset)
    }
    #[cfg(windows)]
    {
        use std::os::windows::fs::FileExt;
        let mut done = 0;
        while done < buf.len() {
            match file.seek_read(&mut buf[done..], offset + done as u64)? {
                0 => return Err(std::io::ErrorKind::UnexpectedEof.into()),
                n => done += n,
            }
        }
        Ok(())
    }
    #[cfg(not(any(unix, windows)))]
    {
        use std::io::{Seek, SeekFrom};
        let mut f = file;
        f.seek(SeekFrom::Start(offset))?;
        f.read_exact(buf)
    }
}

/// A xorshift64 generator from `seed` (non-zero): the random edits of the
/// fuzz-style tests of the file readers.
#[cfg(test)]
pub(crate) fn xorshift(seed: u64) -> impl FnMut() -> u64 {
    let mut state = seed;
    move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(unix)]
    #[test]
    fn special_files_are_refused_without_blocking() {
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("probe.hdr");
        let c = std::ffi::CString::new(fifo.as_os_str().as_encoded_bytes()).unwrap();
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0);
        let e = read_input(&fifo, 100).unwrap_err().to_string();
        assert!(e.contains("probe.hdr"), "{e}");
        let e = format!("{:#}", anyhow_like(read_input(&fifo, 100).unwrap_err()));
        assert!(e.contains("FIFO"), "{e}");
        let zero = dir.path().join("lights.lp");
        std::os::unix::fs::symlink("/dev/zero", &zero).unwrap();
        let e = anyhow_like(read_input(&zero, 100).unwrap_err());
        assert!(e.contains("character device"), "{e}");
        let e = anyhow_like(read_input(dir.path(), 100).unwrap_err());
        assert!(e.contains("a folder"), "{e}");
    }

    /// The error with its source, as the CLI prints it.
    fn anyhow_like(e: Error) -> String {
        let mut s = e.to_string();
        let mut src = std::error::Error::source(&e);
        while let Some(c) = src {
            s.push_str(": ");
            s.push_str(&c.to_string());
            src = c.source();
        }
        s
    }

    #[test]
    fn reads_are_bounded() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("a.lp");
        std::fs::write(&f, b"0123456789").unwrap();
        assert_eq!(read_input(&f, 10).unwrap(), b"0123456789");
        let e = read_input(&f, 9).unwrap_err().to_string();
        assert!(e.contains("a.lp") && e.contains("10 bytes"), "{e}");
    }

    #[cfg(unix)]
    #[test]
    fn write_targets_follow_chains_of_links() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::create_dir(d.join("sub")).unwrap();
        std::os::unix::fs::symlink("sub/real.png", d.join("one")).unwrap();
        std::os::unix::fs::symlink(d.join("one"), d.join("two")).unwrap();
        assert_eq!(
            write_target(&d.join("two")).unwrap(),
            d.join("sub/real.png")
        );
        assert_eq!(write_target(&d.join("plain")).unwrap(), d.join("plain"));
        std::os::unix::fs::symlink("loop", d.join("loop")).unwrap();
        assert!(write_target(&d.join("loop")).is_err());
    }

    #[cfg(unix)]
    #[test]
    fn outputs_are_checked_by_identity() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let input = d.join("p.hdr");
        std::fs::write(&input, b"x").unwrap();
        std::fs::hard_link(&input, d.join("hard.hdr")).unwrap();
        std::os::unix::fs::symlink(&input, d.join("soft.hdr")).unwrap();
        std::fs::create_dir(d.join("sub")).unwrap();
        let inputs = [input.clone()];
        for same in [
            input.clone(),
            d.join("hard.hdr"),
            d.join("soft.hdr"),
            d.join("sub/../p.hdr"),
        ] {
            let e = check_outputs(&inputs, &[Output::File(&same)])
                .unwrap_err()
                .to_string();
            assert!(e.contains("is the input"), "{}: {e}", same.display());
        }
        check_outputs(&inputs, &[Output::File(&d.join("new.png"))]).unwrap();
        let e = check_outputs(
            &inputs,
            &[
                Output::File(&d.join("n.png")),
                Output::File(&d.join("sub/../n.png")),
            ],
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("same file"), "{e}");
        let e = check_outputs(&inputs, &[Output::Folder(d)])
            .unwrap_err()
            .to_string();
        assert!(e.contains("holds the input"), "{e}");
        let e = check_outputs(
            &[],
            &[
                Output::Folder(&d.join("web")),
                Output::File(&d.join("web/x")),
            ],
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("written whole"), "{e}");
        check_outputs(&inputs, &[Output::Folder(&d.join("sub"))]).unwrap();
    }
}
