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

    /// [`TempOut::new`] for a command without `--force`: an existing target is an error that
    /// says what to do instead.
    pub fn fresh(target: &Path) -> Result<TempOut> {
        if target.exists() || target.is_symlink() {
            let what = if target.is_dir() {
                "is a folder that exists"
            } else {
                "exists"
            };
            return Err(Error::Output {
                path: target.to_path_buf(),
                why: format!("{what}: choose another output, or remove it first"),
            });
        }
        TempOut::new(target, false)
    }

    /// Writes `v` as pretty-printed JSON (and a newline) under the temporary name, then
    /// moves it into place.
    pub fn commit_json<T: serde::Serialize>(self, v: &T) -> Result<()> {
        let text = serde_json::to_string_pretty(v).map_err(std::io::Error::other)?;
        std::fs::write(&self.tmp, text + "\n").map_err(|e| Error::Output {
            path: self.tmp.clone(),
            why: e.to_string(),
        })?;
        self.commit()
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

/// A path a command names, with the flag (without `--`) that names it.
pub type Named<'a> = (&'static str, &'a Path);

/// Refuses, before anything is written, an output that is the same file as another output
/// or as an input (through symlinks, `./` and `..`): one file cannot hold two results, and
/// an output must not replace what the command reads. Streams (`/dev/stdout`, a FIFO) and
/// `-` are not files and may repeat.
pub fn distinct(outputs: &[Named], inputs: &[Named]) -> Result<()> {
    let key = |p: &Path| (p.as_os_str() != "-" && !crate::input::is_stream(p)).then(|| identity(p));
    let ins: Vec<_> = inputs.iter().map(|(f, p)| (*f, key(p))).collect();
    let mut seen: Vec<(&str, PathBuf)> = Vec::new();
    for (flag, p) in outputs {
        let Some(k) = key(p) else { continue };
        if let Some((other, _)) = seen.iter().find(|(_, q)| *q == k) {
            let why = format!("is the same file as --{other}: one file cannot hold both");
            return Err(Error::invalid(flag, p.display(), why));
        }
        if let Some((other, _)) = ins.iter().find(|(_, q)| q.as_ref() == Some(&k)) {
            let why = format!("is the input --{other}: an output must not replace what it reads");
            return Err(Error::invalid(flag, p.display(), why));
        }
        seen.push((flag, k));
    }
    Ok(())
}

/// The file a path names, whether or not it exists yet: the canonical path of the file, or
/// of its folder joined with its name.
fn identity(p: &Path) -> PathBuf {
    if let Ok(c) = std::fs::canonicalize(p) {
        return c;
    }
    let abs = std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf());
    match (abs.parent(), abs.file_name()) {
        (Some(d), Some(n)) => std::fs::canonicalize(d).map_or(abs.clone(), |d| d.join(n)),
        _ => abs,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_output_cannot_be_another_output_or_an_input() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::write(d.join("in.csv"), "x").unwrap();
        std::os::unix::fs::symlink(d.join("in.csv"), d.join("link.csv")).unwrap();
        let (a, b) = (d.join("out.txt"), d.join(".").join("out.txt"));
        let e = distinct(&[("csv", &a), ("odm-geo", &b)], &[]).unwrap_err();
        assert!(e.to_string().contains("same file as --csv"), "{e}");
        assert_eq!(e.kind(), crate::ErrorKind::InvalidValue);
        let e = distinct(
            &[("csv", &d.join("link.csv"))],
            &[("flight", &d.join("in.csv"))],
        )
        .unwrap_err();
        assert!(e.to_string().contains("--flight"), "{e}");
        let sub = d.join("sub");
        std::fs::create_dir(&sub).unwrap();
        let up = sub.join("..").join("out.txt");
        assert!(distinct(&[("csv", &a), ("json", &up)], &[]).is_err());
        let null = Path::new("/dev/null");
        distinct(
            &[("csv", null), ("odm-geo", null), ("json", Path::new("-"))],
            &[],
        )
        .unwrap();
        distinct(
            &[("csv", &a), ("odm-geo", &d.join("geo.txt"))],
            &[("flight", &d.join("in.csv"))],
        )
        .unwrap();
    }
}
