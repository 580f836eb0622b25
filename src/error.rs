//! The library's error type: every variant names the file, line or value at fault.

use std::path::PathBuf;

/// Errors of the eigenlight library.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The operating system refused to read or write a file (the OS error
    /// is the source, so `{:#}` printing shows it once).
    #[error("{}", path.display())]
    Io {
        /// The file concerned.
        path: PathBuf,
        /// The underlying I/O error.
        #[source]
        source: std::io::Error,
    },
    /// A file's contents are not what its format requires.
    #[error("{}: {detail}", path.display())]
    Format {
        /// The file concerned.
        path: PathBuf,
        /// What is wrong and, where possible, what to do about it.
        detail: String,
    },
    /// A line of a text file (such as a `.lp` light file) is wrong.
    #[error("{}:{line}: {detail}", path.display())]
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
