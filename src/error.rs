//! The library's one error type. Every variant names the file or value at fault so the binary
//! can print it as a single `error: ...` line.

use std::path::PathBuf;

/// Errors returned by the skyfix library.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// A command-line or API value is out of range or malformed.
    #[error("invalid {what} '{value}': {why}")]
    InvalidValue {
        what: &'static str,
        value: String,
        why: String,
    },
    /// A mosaic could not be used (unreadable, not georeferenced, covers nothing, ...).
    #[error("mosaic {}: {why}", path.display())]
    Mosaic { path: PathBuf, why: String },
    /// A file exists but is not a skyfix database, or was made by a newer skyfix.
    #[error("database {}: {why}", path.display())]
    NotSkyfixDb { path: PathBuf, why: String },
    /// The database and the requested operation disagree (different zoom, missing data...).
    #[error("database {}: {why}", path.display())]
    Gallery { path: PathBuf, why: String },
    /// An image file could not be read or decoded.
    #[error("image {}: {why}", path.display())]
    Image { path: PathBuf, why: String },
    /// An embedding model (manifest, ONNX file, runtime) could not be used.
    #[error("model {}: {why}", path.display())]
    Model { path: PathBuf, why: String },
    /// An input file (query list, dataset layout, positions file, route) is malformed.
    #[error("{}: {why}", path.display())]
    Input { path: PathBuf, why: String },
    /// A value the command needs was not given.
    #[error("--{what} is needed: {why}")]
    MissingValue { what: &'static str, why: String },
    /// Some items of a batch failed (each was reported on its own line).
    #[error("{0}")]
    Failed(String),
    /// A requested record does not exist.
    #[error("{0}")]
    NotFound(String),
    /// Output could not be written.
    #[error("{}: {why}", path.display())]
    Output { path: PathBuf, why: String },
    #[error("sqlite: {0}")]
    Sqlite(#[from] rusqlite::Error),
    #[error("gdal: {0}")]
    Gdal(#[from] gdal::errors::GdalError),
    #[error("{0}")]
    Io(#[from] std::io::Error),
    /// The build was interrupted (Ctrl-C); what was committed stays and a rerun resumes.
    #[error("interrupted")]
    Interrupted,
    /// An interruption of resumable work, with how much of it is kept.
    #[error("interrupted: {done} of {total} {what} kept; run the same command to resume")]
    InterruptedAt {
        done: u64,
        total: u64,
        what: &'static str,
    },
}

/// A message as one line: messages from below (ONNX Runtime, GDAL) may span several.
pub fn one_line(e: &impl std::fmt::Display) -> String {
    let text = e.to_string();
    let parts: Vec<&str> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect();
    parts.join(" ")
}

/// Result alias used throughout the library.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub fn invalid(what: &'static str, value: impl ToString, why: impl ToString) -> Self {
        Error::InvalidValue {
            what,
            value: value.to_string(),
            why: why.to_string(),
        }
    }

    pub fn mosaic(path: impl Into<PathBuf>, why: impl ToString) -> Self {
        Error::Mosaic {
            path: path.into(),
            why: why.to_string(),
        }
    }

    pub fn gallery(path: impl Into<PathBuf>, why: impl ToString) -> Self {
        Error::Gallery {
            path: path.into(),
            why: why.to_string(),
        }
    }

    pub fn image(path: impl Into<PathBuf>, why: impl ToString) -> Self {
        Error::Image {
            path: path.into(),
            why: why.to_string(),
        }
    }

    pub fn input(path: impl Into<PathBuf>, why: impl ToString) -> Self {
        Error::Input {
            path: path.into(),
            why: why.to_string(),
        }
    }

    /// A write to a closed pipe (`skyfix info | head`): the reader has what it wanted, so the
    /// command ends quietly.
    pub fn is_broken_pipe(&self) -> bool {
        matches!(self, Error::Io(e) if e.kind() == std::io::ErrorKind::BrokenPipe)
    }

    /// A bare SQLite error (a disk-full write, a corrupt page) as an error naming the gallery
    /// it came from; other errors are returned as they are.
    pub fn naming_gallery(self, db: &std::path::Path) -> Self {
        match self {
            Error::Sqlite(e) => Error::gallery(db, format!("sqlite: {e}")),
            e => e,
        }
    }

    /// Exit code the binary uses for this error: 2 for bad input values, 1 otherwise.
    pub fn exit_code(&self) -> i32 {
        match self {
            Error::InvalidValue { .. } | Error::MissingValue { .. } => 2,
            Error::Interrupted | Error::InterruptedAt { .. } => 130,
            _ => 1,
        }
    }
}
