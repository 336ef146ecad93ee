//! The library's error type. Every error that comes from a file names it.

use std::path::{Path, PathBuf};

/// Errors from selfcal's library code.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read or written.
    // The OS error is part of the message, not a `source`: printed as a
    // chain (`{:#}`) it would otherwise appear twice.
    #[error("{}: {err}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        err: std::io::Error,
    },
    /// A file's content breaks its format.
    #[error("{}: {msg}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        msg: String,
    },
    /// A configuration value is invalid; names the key.
    #[error("config: {key}: {msg}")]
    Config {
        /// Dotted key path.
        key: String,
        /// What is wrong.
        msg: String,
    },
    /// The input data cannot give an answer (e.g. an empty sensor).
    #[error("{0}")]
    Input(String),
    /// Shared-memory transport (iceoryx2) failed.
    #[error("ipc: {0}")]
    Ipc(String),
    /// A bug: a thread panicked, an invariant broke. Not the input's fault.
    #[error("internal error: {0} (a bug; please report it with the log)")]
    Internal(String),
}

/// Shorthand result.
pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// An I/O error on `path`.
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        Error::Io {
            path: path.to_path_buf(),
            err: source,
        }
    }

    /// A format error on `path`.
    pub fn format(path: &Path, msg: impl Into<String>) -> Self {
        Error::Format {
            path: path.to_path_buf(),
            msg: msg.into(),
        }
    }
}
