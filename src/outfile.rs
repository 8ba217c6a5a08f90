//! Output files that appear whole or not at all: written under a temporary name beside the
//! target and renamed over it at the end, so a failed or killed command leaves nothing
//! half-written behind.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// A temporary path beside `target`; removed on drop unless [`TempOut::commit`]ted.
pub struct TempOut {
    pub tmp: PathBuf,
    pub target: PathBuf,
    done: bool,
}

impl TempOut {
    /// Reserves a temporary name for `target`. With `force` false an existing target is an
    /// error; its folder must exist.
    pub fn new(target: &Path, force: bool) -> Result<TempOut> {
        let err = |why: String| Error::Output {
            path: target.to_path_buf(),
            why,
        };
        if target.exists() && !force {
            return Err(err("exists (use --force to replace it)".into()));
        }
        let dir = match target.parent() {
            Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
            _ => PathBuf::from("."),
        };
        if !dir.is_dir() {
            return Err(err(format!("folder {} does not exist", dir.display())));
        }
        let name = target
            .file_name()
            .ok_or_else(|| err("is not a file name".into()))?
            .to_string_lossy()
            .into_owned();
        let tmp = dir.join(format!(".{name}.skyfix-{}.tmp", std::process::id()));
        remove_all(&tmp);
        Ok(TempOut {
            tmp,
            target: target.to_path_buf(),
            done: false,
        })
    }

    /// Moves the finished temporary file (or folder) over the target.
    pub fn commit(mut self) -> Result<()> {
        let err = |e: std::io::Error| Error::Output {
            path: self.target.clone(),
            why: format!("cannot move the finished output into place: {e}"),
        };
        if self.target.is_dir() && self.tmp.is_dir() {
            // rename(2) does not replace a non-empty folder: swap it out first.
            let old = self.tmp.with_extension("old");
            std::fs::rename(&self.target, &old).map_err(err)?;
            std::fs::rename(&self.tmp, &self.target).map_err(err)?;
            remove_all(&old);
        } else {
            if self.target.is_dir() {
                std::fs::remove_dir_all(&self.target).map_err(err)?;
            }
            std::fs::rename(&self.tmp, &self.target).map_err(err)?;
        }
        self.done = true;
        Ok(())
    }
}

impl Drop for TempOut {
    fn drop(&mut self) {
        if !self.done {
            remove_all(&self.tmp);
        }
    }
}

fn remove_all(p: &Path) {
    if p.is_dir() {
        let _ = std::fs::remove_dir_all(p);
    } else {
        for suffix in ["", "-wal", "-shm", "-journal"] {
            let mut q = p.as_os_str().to_owned();
            q.push(suffix);
            let _ = std::fs::remove_file(PathBuf::from(q));
        }
    }
}

/// Writes `bytes` to `path` whole (temporary file, then rename); replaces an existing file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let t = TempOut::new(path, true)?;
    std::fs::write(&t.tmp, bytes).map_err(|e| Error::Output {
        path: path.to_path_buf(),
        why: format!("cannot write: {e}"),
    })?;
    t.commit()
}
