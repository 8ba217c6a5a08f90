//! Bounded reads of the files skyfix is given: every whole-file read (photos, flight frames,
//! manifests, ONNX models, query and flight CSVs, positions files, routes) goes through
//! [`read`], which first checks that the path is a regular file (symlinks followed) and no
//! larger than the limit for its kind, then reads at most that many bytes. A device
//! (`/dev/zero`), a FIFO or a file that grows while it is read is an error naming the file,
//! not an endless allocation. CSVs are then split by [`csv`].

pub(crate) mod csv;

use std::io::Read;
use std::path::Path;

use crate::error::{Error, ErrorKind, Result};

/// What a file is for: the error it gets and the most bytes skyfix reads of it.
#[derive(Debug, Clone, Copy)]
pub struct Limit {
    /// Name used in messages ("an image").
    pub what: &'static str,
    pub kind: Kind,
    pub max_bytes: u64,
}

/// Which error variant names a file that cannot be read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Image,
    Model,
    Input,
}

const MIB: u64 = 1 << 20;

/// A photo or image file (query photos, flight frames, DenseUAV crops).
pub const IMAGE: Limit = Limit {
    what: "an image",
    kind: Kind::Image,
    max_bytes: 256 * MIB,
};
/// A model manifest (TOML).
pub const MANIFEST: Limit = Limit {
    what: "a model manifest",
    kind: Kind::Model,
    max_bytes: MIB,
};
/// An ONNX model file.
pub const ONNX: Limit = Limit {
    what: "an ONNX model",
    kind: Kind::Model,
    max_bytes: 2048 * MIB,
};
/// A text input: query or flight CSV, DenseUAV positions file, route, font.
pub const TEXT: Limit = Limit {
    what: "a text input",
    kind: Kind::Input,
    max_bytes: 64 * MIB,
};

/// A plan (`skyfix plan`) or a catalog of shards (JSON).
pub const PLAN: Limit = Limit {
    what: "a plan or catalog",
    kind: Kind::Input,
    max_bytes: 256 * MIB,
};

/// The error for `path` under `limit`'s kind.
pub fn error(path: &Path, kind: Kind, why: impl ToString) -> Error {
    match kind {
        Kind::Image => Error::image(path, why),
        Kind::Model => Error::model(path, why),
        Kind::Input => Error::input(path, why),
    }
}

/// The kind of a path that is not a regular file, in words.
fn special(ft: std::fs::FileType) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    if ft.is_dir() {
        "a directory"
    } else if ft.is_char_device() {
        "a character device"
    } else if ft.is_block_device() {
        "a block device"
    } else if ft.is_fifo() {
        "a FIFO"
    } else if ft.is_socket() {
        "a socket"
    } else {
        "not a regular file"
    }
}

/// Why `path` cannot be read as a file under `limit`, before anything is read: missing,
/// not a regular file, or too large. Returns its size.
pub fn check(path: &Path, limit: Limit) -> Result<u64> {
    let m = std::fs::metadata(path).map_err(|e| {
        let kind = match e.kind() {
            std::io::ErrorKind::NotFound => ErrorKind::NotFound,
            _ => ErrorKind::Io,
        };
        error(path, limit.kind, format!("cannot read: {e}")).with_kind(kind)
    })?;
    if !m.is_file() {
        return Err(error(
            path,
            limit.kind,
            format!("is {}, not a file", special(m.file_type())),
        )
        .with_kind(ErrorKind::Unsupported));
    }
    if m.len() > limit.max_bytes {
        return Err(too_large(path, limit, m.len()));
    }
    Ok(m.len())
}

fn too_large(path: &Path, limit: Limit, len: u64) -> Error {
    error(
        path,
        limit.kind,
        format!(
            "is {} bytes, more than skyfix reads of {} ({} MiB)",
            len,
            limit.what,
            limit.max_bytes / MIB
        ),
    )
    .with_kind(ErrorKind::OverLimit)
}

/// The whole file, after [`check`]; at most `limit.max_bytes` are ever read.
pub fn read(path: &Path, limit: Limit) -> Result<Vec<u8>> {
    let len = check(path, limit)?;
    let f = std::fs::File::open(path)
        .map_err(|e| error(path, limit.kind, format!("cannot read: {e}")))?;
    let mut buf = Vec::with_capacity(len as usize);
    f.take(limit.max_bytes + 1)
        .read_to_end(&mut buf)
        .map_err(|e| error(path, limit.kind, format!("cannot read: {e}")))?;
    if buf.len() as u64 > limit.max_bytes {
        return Err(too_large(path, limit, buf.len() as u64));
    }
    Ok(buf)
}

/// [`read`] as UTF-8 text.
pub fn read_text(path: &Path, limit: Limit) -> Result<String> {
    String::from_utf8(read(path, limit)?).map_err(|_| error(path, limit.kind, "is not UTF-8 text"))
}

/// True for a path that is a FIFO or a character device (`/dev/stdout`, a terminal): a
/// stream an output can be written into but not replaced.
pub fn is_stream(path: &Path) -> bool {
    use std::os::unix::fs::FileTypeExt;
    std::fs::metadata(path).is_ok_and(|m| m.file_type().is_fifo() || m.file_type().is_char_device())
}

/// What a path that exists but is a device, FIFO or socket is, in words (GDAL would block on
/// a FIFO or read a device without end); None for regular files, folders and missing paths.
pub fn special_file(path: &Path) -> Option<&'static str> {
    match std::fs::metadata(path) {
        Ok(m) if !m.is_file() && !m.is_dir() => Some(special(m.file_type())),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_folders_and_large_files_are_refused_before_reading() {
        let dir = tempfile::tempdir().unwrap();
        let small = Limit {
            max_bytes: 8,
            ..TEXT
        };
        let e = read(Path::new("/dev/zero"), small).unwrap_err().to_string();
        assert!(e.contains("character device"), "{e}");
        let e = read(dir.path(), small).unwrap_err().to_string();
        assert!(e.contains("directory"), "{e}");
        let big = dir.path().join("big.txt");
        std::fs::write(&big, "123456789").unwrap();
        let e = read(&big, small).unwrap_err().to_string();
        assert!(e.contains("9 bytes") && e.contains("big.txt"), "{e}");
        let link = dir.path().join("zero");
        std::os::unix::fs::symlink("/dev/zero", &link).unwrap();
        assert!(read(&link, small).is_err());
        std::fs::write(&big, "12345678").unwrap();
        assert_eq!(read_text(&big, small).unwrap(), "12345678");
        let e = read(&dir.path().join("missing"), IMAGE).unwrap_err();
        assert!(matches!(e, Error::Image { .. }), "{e}");
        // What went wrong, without reading the message.
        assert_eq!(e.kind(), ErrorKind::NotFound);
        let kind = |p: &Path| read(p, small).unwrap_err().kind();
        assert_eq!(kind(dir.path()), ErrorKind::Unsupported);
        std::fs::write(&big, "123456789").unwrap();
        assert_eq!(kind(&big), ErrorKind::OverLimit);
        assert_eq!(
            Error::invalid("k", 0, "must be 1").kind(),
            ErrorKind::InvalidValue
        );
        assert_eq!(Error::corrupt("g", "bad").kind(), ErrorKind::Corrupt);
        assert_eq!(
            Error::gallery("g", "no embeddings").kind(),
            ErrorKind::Conflict
        );
    }
}
