//! The library's error type: every variant names the file, line or value at
//! fault; [`escaped`], how every message prints a path, and [`quote`], how
//! it quotes a piece of text.

use std::path::{Path, PathBuf};

/// Errors of the eigenlight library.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The operating system refused to read or write a file (the OS error
    /// is the source, so `{:#}` printing shows it once).
    #[error("{}", escaped(path))]
    Io {
        /// The file concerned.
        path: PathBuf,
        /// The underlying I/O error.
        #[source]
        source: std::io::Error,
    },
    /// A file's contents are not what its format requires.
    #[error("{}: {detail}", escaped(path))]
    Format {
        /// The file concerned.
        path: PathBuf,
        /// What is wrong and, where possible, what to do about it.
        detail: String,
    },
    /// A line of a text file (such as a `.lp` light file) is wrong.
    #[error("{}:{line}: {detail}", escaped(path))]
    Line {
        /// The file concerned.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong and what to do about it.
        detail: String,
    },
    /// An argument or value is out of range or inconsistent.
    #[error("{0}")]
    Invalid(String),
    /// A parameter of a library call is out of range or does not suit the
    /// data. `name` is the parameter's name (the command line's option of
    /// the same name, with `-` for `_`, adds its `--` when it prints it).
    #[error("{name} {value}: {detail}")]
    Parameter {
        /// The parameter, e.g. `components`.
        name: &'static str,
        /// Its value as given.
        value: String,
        /// What is wrong and what to do about it.
        detail: String,
    },
    /// The caller asked the work to stop (its
    /// [`Progress`](crate::progress::Progress) said it was cancelled).
    #[error("cancelled")]
    Cancelled,
}

impl Error {
    /// An [`Error::Io`] for `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }

    /// An [`Error::Parameter`]: parameter `name` with `value` is wrong.
    pub fn parameter(
        name: &'static str,
        value: impl std::fmt::Display,
        detail: impl Into<String>,
    ) -> Self {
        Error::Parameter {
            name,
            value: value.to_string(),
            detail: detail.into(),
        }
    }

    /// An [`Error::Format`] for `path`.
    pub fn format(path: impl Into<PathBuf>, detail: impl Into<String>) -> Self {
        Error::Format {
            path: path.into(),
            detail: detail.into(),
        }
    }
}

/// Result with the library's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// `path` for a message, as it is on disk: its text as is where it is valid
/// UTF-8, and every other byte as `\xNN` (lower-case hex). A name in a
/// legacy 8-bit encoding (Latin-1 `café.png`, é the byte 0xE9) then reads
/// `caf\xe9.png`, which names the real file, where [`Path::display`] would
/// print a replacement character that names none. Every message of the
/// library and the command line prints paths through this.
pub fn escaped(path: &Path) -> Escaped<'_> {
    Escaped(path.as_os_str().as_encoded_bytes())
}

/// At most this many characters of a bad line are quoted in messages.
pub const QUOTE_CHARS: usize = 100;

/// `text` for an error message: quoted, cut to [`QUOTE_CHARS`] characters.
pub fn quote(text: &str) -> String {
    let mut chars = text.chars();
    let head: String = chars.by_ref().take(QUOTE_CHARS).collect();
    let rest = chars.count();
    if rest == 0 {
        format!("{head:?}")
    } else {
        format!("{head:?}… ({rest} more characters)")
    }
}

/// Bytes for a message: as [`escaped`] prints a path (a line of a text file
/// in a legacy encoding, say).
pub fn escaped_bytes(bytes: &[u8]) -> Escaped<'_> {
    Escaped(bytes)
}

/// What [`escaped`] and [`escaped_bytes`] give: bytes that print as UTF-8
/// text with each byte outside it as `\xNN`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Escaped<'a>(&'a [u8]);

impl std::fmt::Display for Escaped<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for chunk in self.0.utf8_chunks() {
            f.write_str(chunk.valid())?;
            for b in chunk.invalid() {
                write!(f, "\\x{b:02x}")?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_print_their_utf8_as_is_and_other_bytes_escaped() {
        assert_eq!(
            escaped(Path::new("dome/café 1.png")).to_string(),
            "dome/café 1.png"
        );
        assert_eq!(escaped_bytes(b"caf\xe9.png").to_string(), "caf\\xe9.png");
        // A broken sequence inside valid text: only its bytes are escaped.
        assert_eq!(
            escaped_bytes(b"a\xc3(\xe2\x82\xac\xff").to_string(),
            "a\\xc3(€\\xff"
        );
        #[cfg(unix)]
        {
            use std::os::unix::ffi::OsStrExt;
            let p = Path::new(std::ffi::OsStr::from_bytes(b"/d/caf\xe9.png"));
            let e = Error::Line {
                path: p.to_path_buf(),
                line: 3,
                detail: "x".into(),
            };
            assert_eq!(e.to_string(), "/d/caf\\xe9.png:3: x");
            let e = Error::io(p, std::io::Error::other("gone"));
            assert_eq!(e.to_string(), "/d/caf\\xe9.png");
        }
    }
}
