//! The library's one error type. Every variant names the file or value at fault so the binary
//! can print it as a single `error: ...` line, and has a [`ErrorKind`] a caller can match
//! ([`Error::kind`]) without reading the message.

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
    Mosaic {
        path: PathBuf,
        why: String,
        kind: ErrorKind,
    },
    /// A file exists but is not a skyfix database, or was made by a newer skyfix.
    #[error("database {}: {why}", path.display())]
    NotSkyfixDb {
        path: PathBuf,
        why: String,
        kind: ErrorKind,
    },
    /// The database and the requested operation disagree (different zoom, missing data...).
    #[error("database {}: {why}", path.display())]
    Gallery {
        path: PathBuf,
        why: String,
        kind: ErrorKind,
    },
    /// An image file could not be read or decoded.
    #[error("image {}: {why}", path.display())]
    Image {
        path: PathBuf,
        why: String,
        kind: ErrorKind,
    },
    /// An embedding model (manifest, ONNX file, runtime) could not be used.
    #[error("model {}: {why}", path.display())]
    Model {
        path: PathBuf,
        why: String,
        kind: ErrorKind,
    },
    /// An input file (query list, dataset layout, positions file, route) is malformed.
    #[error("{}: {why}", path.display())]
    Input {
        path: PathBuf,
        why: String,
        kind: ErrorKind,
    },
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

/// What went wrong, for a caller to act on without reading the message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum ErrorKind {
    /// A value given (a flag, an option, an input file's content) is malformed or out of
    /// range, or one that is needed is missing.
    InvalidValue,
    /// A file, record or match does not exist.
    NotFound,
    /// Stored or given data is damaged (an image that does not decode, a stored transform).
    Corrupt,
    /// A file is not of a kind skyfix reads (not a skyfix database, a newer one, a mosaic
    /// GDAL cannot use, a model it cannot run).
    Unsupported,
    /// A file or value exceeds what skyfix reads or holds.
    OverLimit,
    /// The gallery and the request disagree (another zoom, no embeddings yet, ...).
    Conflict,
    /// Ctrl-C: what was committed stays, and a rerun resumes.
    Interrupted,
    /// Reading or writing failed below skyfix (a full disk, a closed pipe).
    Io,
    /// Some items of a batch failed, or a library below failed otherwise.
    Failed,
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

    /// A mosaic GDAL cannot use here (kind [`ErrorKind::Unsupported`]).
    pub fn mosaic(path: impl Into<PathBuf>, why: impl ToString) -> Self {
        Error::Mosaic {
            path: path.into(),
            why: why.to_string(),
            kind: ErrorKind::Unsupported,
        }
    }

    /// The gallery and the request disagree ([`ErrorKind::Conflict`]).
    pub fn gallery(path: impl Into<PathBuf>, why: impl ToString) -> Self {
        Error::Gallery {
            path: path.into(),
            why: why.to_string(),
            kind: ErrorKind::Conflict,
        }
    }

    /// Something stored in the gallery is damaged ([`ErrorKind::Corrupt`]).
    pub fn corrupt(path: impl Into<PathBuf>, why: impl ToString) -> Self {
        Error::gallery(path, why).with_kind(ErrorKind::Corrupt)
    }

    /// An image that cannot be decoded or used ([`ErrorKind::Corrupt`]).
    pub fn image(path: impl Into<PathBuf>, why: impl ToString) -> Self {
        Error::Image {
            path: path.into(),
            why: why.to_string(),
            kind: ErrorKind::Corrupt,
        }
    }

    /// A model that cannot be used ([`ErrorKind::Unsupported`]).
    pub fn model(path: impl Into<PathBuf>, why: impl ToString) -> Self {
        Error::Model {
            path: path.into(),
            why: why.to_string(),
            kind: ErrorKind::Unsupported,
        }
    }

    /// A malformed input file ([`ErrorKind::InvalidValue`]).
    pub fn input(path: impl Into<PathBuf>, why: impl ToString) -> Self {
        Error::Input {
            path: path.into(),
            why: why.to_string(),
            kind: ErrorKind::InvalidValue,
        }
    }

    /// The same error with another kind (for the variants that name a file).
    pub fn with_kind(mut self, k: ErrorKind) -> Self {
        match &mut self {
            Error::Mosaic { kind, .. }
            | Error::NotSkyfixDb { kind, .. }
            | Error::Gallery { kind, .. }
            | Error::Image { kind, .. }
            | Error::Model { kind, .. }
            | Error::Input { kind, .. } => *kind = k,
            _ => {}
        }
        self
    }

    /// What went wrong, whatever the message says.
    pub fn kind(&self) -> ErrorKind {
        match self {
            Error::InvalidValue { .. } | Error::MissingValue { .. } => ErrorKind::InvalidValue,
            Error::Mosaic { kind, .. }
            | Error::NotSkyfixDb { kind, .. }
            | Error::Gallery { kind, .. }
            | Error::Image { kind, .. }
            | Error::Model { kind, .. }
            | Error::Input { kind, .. } => *kind,
            Error::NotFound(_) => ErrorKind::NotFound,
            Error::Failed(_) | Error::Gdal(_) => ErrorKind::Failed,
            Error::Output { .. } => ErrorKind::Io,
            Error::Io(e) if e.kind() == std::io::ErrorKind::NotFound => ErrorKind::NotFound,
            Error::Io(_) => ErrorKind::Io,
            Error::Sqlite(e) => sqlite_kind(e),
            Error::Interrupted | Error::InterruptedAt { .. } => ErrorKind::Interrupted,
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
}

/// The kind of a bare SQLite error.
fn sqlite_kind(e: &rusqlite::Error) -> ErrorKind {
    use rusqlite::ErrorCode as C;
    match e.sqlite_error_code() {
        Some(C::DatabaseCorrupt | C::NotADatabase) => ErrorKind::Corrupt,
        Some(C::DiskFull | C::TooBig) => ErrorKind::OverLimit,
        Some(C::CannotOpen | C::SystemIoFailure | C::ReadOnly) => ErrorKind::Io,
        _ => ErrorKind::Failed,
    }
}
