//! Output files that appear whole or not at all: written under a temporary name beside the
//! target and renamed over it at the end, so a failed or killed command leaves nothing
//! half-written behind (the temporary files of a killed run are removed by the next run
//! for the same target). `--force` replaces a file, never a folder.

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
    /// error; an existing folder always is (`--force` never deletes a tree); its folder must
    /// exist.
    pub fn new(target: &Path, force: bool) -> Result<TempOut> {
        let err = |why: String| Error::Output {
            path: target.to_path_buf(),
            why,
        };
        if target.is_dir() {
            return Err(err(
                "is a folder: --force replaces a file, never a folder (remove it yourself, or choose another output)".into(),
            ));
        }
        if let Some(kind) = crate::input::special_file(target) {
            return Err(err(format!(
                "is {kind}: --force replaces a regular file only"
            )));
        }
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
        remove_stale(&dir, &name);
        Ok(TempOut {
            tmp,
            target: target.to_path_buf(),
            done: false,
        })
    }

    /// Moves the finished temporary file (or folder) over the target (a file; a folder that
    /// appeared meanwhile is left alone and the move fails).
    pub fn commit(mut self) -> Result<()> {
        std::fs::rename(&self.tmp, &self.target).map_err(|e| Error::Output {
            path: self.target.clone(),
            why: format!("cannot move the finished output into place: {e}"),
        })?;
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

/// Removes the temporary outputs for `name` in `dir` left by runs that were killed: those
/// whose process is gone (`/proc/PID`); a live run's are left alone.
fn remove_stale(dir: &Path, name: &str) {
    if !Path::new("/proc/self").exists() {
        return; // no way to tell a live run from a dead one
    }
    let prefix = format!(".{name}.skyfix-");
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let file = e.file_name().to_string_lossy().into_owned();
        let Some(rest) = file.strip_prefix(&prefix) else {
            continue;
        };
        let pid: String = rest.chars().take_while(char::is_ascii_digit).collect();
        let ours = pid == std::process::id().to_string();
        if !pid.is_empty() && !ours && !Path::new("/proc").join(&pid).exists() {
            remove_all(&e.path());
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
/// A stream that exists (a FIFO, `/dev/stdout`) is written into directly: it cannot be
/// replaced, only fed.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    if crate::input::is_stream(path) {
        return std::fs::write(path, bytes).map_err(|e| Error::Output {
            path: path.to_path_buf(),
            why: format!("cannot write: {e}"),
        });
    }
    let t = TempOut::new(path, true)?;
    std::fs::write(&t.tmp, bytes).map_err(|e| Error::Output {
        path: path.to_path_buf(),
        why: format!("cannot write: {e}"),
    })?;
    t.commit()
}
