//! A camera's output folder, polled for new photos. A photo counts only once it is
//! complete: its size and modification time are the same at two polls in a row and, for a
//! JPEG or PNG, it ends with its end marker (JPEG EOI `FF D9`, PNG `IEND` chunk). A camera
//! that writes under another name and renames into the folder is seen at once; names that
//! start with `.` and other extensions are ignored. Photos already there when watching
//! starts are old flights, never processed.

use std::collections::{HashMap, HashSet};
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::time::SystemTime;

use crate::error::{Error, Result};

/// Extensions picked up (lower case).
pub const EXTENSIONS: [&str; 6] = ["jpg", "jpeg", "png", "tif", "tiff", "webp"];

/// The last 12 bytes of every PNG: the empty `IEND` chunk and its CRC.
const PNG_END: [u8; 12] = [0, 0, 0, 0, b'I', b'E', b'N', b'D', 0xAE, 0x42, 0x60, 0x82];

/// The state of a watched folder between polls.
pub struct Watcher {
    dir: PathBuf,
    /// Photos handed out (or there at the start).
    seen: HashSet<PathBuf>,
    /// Photos seen at the last poll but not yet complete: size and modification time.
    pending: HashMap<PathBuf, (u64, SystemTime)>,
}

/// A complete new photo.
#[derive(Debug, Clone, PartialEq)]
pub struct Ready {
    pub path: PathBuf,
    pub modified: SystemTime,
}

fn is_photo(p: &Path) -> bool {
    let hidden = p
        .file_name()
        .is_none_or(|n| n.to_string_lossy().starts_with('.'));
    let ext = p
        .extension()
        .map(|x| x.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    !hidden && EXTENSIONS.contains(&ext.as_str())
}

/// True when the file at `p` (of `len` bytes) ends with its format's end marker (formats
/// without one: always).
fn ends_whole(p: &Path, len: u64) -> bool {
    let ext = p
        .extension()
        .map(|x| x.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    let want: &[u8] = match ext.as_str() {
        "jpg" | "jpeg" => &[0xFF, 0xD9],
        "png" => &PNG_END,
        _ => return true,
    };
    if len < want.len() as u64 {
        return false;
    }
    let mut tail = vec![0u8; want.len()];
    std::fs::File::open(p)
        .and_then(|mut f| {
            f.seek(SeekFrom::Start(len - want.len() as u64))?;
            f.read_exact(&mut tail)
        })
        .is_ok_and(|_| tail == want)
}

impl Watcher {
    /// Starts watching `dir`; the photos already there are skipped (their count is
    /// returned with the watcher).
    pub fn new(dir: &Path) -> Result<(Watcher, usize)> {
        if !dir.is_dir() {
            return Err(Error::input(dir, "is not a folder (--watch)"));
        }
        let mut w = Watcher {
            dir: dir.to_path_buf(),
            seen: HashSet::new(),
            pending: HashMap::new(),
        };
        w.seen = w.photos()?.into_iter().collect();
        let n = w.seen.len();
        Ok((w, n))
    }

    fn photos(&self) -> Result<Vec<PathBuf>> {
        let rd = std::fs::read_dir(&self.dir)
            .map_err(|e| Error::input(&self.dir, format!("cannot list: {e}")))?;
        Ok(rd
            .flatten()
            .map(|e| e.path())
            .filter(|p| is_photo(p))
            .collect())
    }

    /// One poll: the photos that became complete since the last one, oldest first.
    pub fn poll(&mut self) -> Result<Vec<Ready>> {
        let mut ready = Vec::new();
        let mut still = HashMap::new();
        for p in self.photos()? {
            if self.seen.contains(&p) {
                continue;
            }
            let Ok(m) = std::fs::metadata(&p) else {
                continue;
            };
            let (len, modified) = (m.len(), m.modified().unwrap_or(SystemTime::UNIX_EPOCH));
            let stable = self.pending.get(&p) == Some(&(len, modified));
            if m.is_file() && stable && len > 0 && ends_whole(&p, len) {
                self.seen.insert(p.clone());
                ready.push(Ready { path: p, modified });
            } else {
                still.insert(p, (len, modified));
            }
        }
        self.pending = still;
        ready.sort_by(|a, b| a.modified.cmp(&b.modified).then(a.path.cmp(&b.path)));
        Ok(ready)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_complete_new_photos_are_ready() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::write(d.join("old.jpg"), [0xFF, 0xD8, 0xFF, 0xD9]).unwrap();
        let (mut w, skipped) = Watcher::new(d).unwrap();
        assert_eq!(skipped, 1);
        std::fs::write(d.join("a.jpg"), [0xFF, 0xD8, 0xFF, 0xD9]).unwrap();
        std::fs::write(d.join("half.jpg"), [0xFF, 0xD8, 0x00]).unwrap();
        std::fs::write(d.join(".tmp.jpg"), [0xFF, 0xD8, 0xFF, 0xD9]).unwrap();
        std::fs::write(d.join("notes.txt"), b"x").unwrap();
        assert!(w.poll().unwrap().is_empty(), "seen once: not yet stable");
        let r = w.poll().unwrap();
        assert_eq!(r.len(), 1);
        assert_eq!(r[0].path, d.join("a.jpg"));
        assert!(w.poll().unwrap().is_empty(), "handed out once");
        // The half-written JPEG is finished: ready after two polls.
        std::fs::write(d.join("half.jpg"), [0xFF, 0xD8, 0x00, 0xFF, 0xD9]).unwrap();
        assert!(w.poll().unwrap().is_empty());
        assert_eq!(w.poll().unwrap()[0].path, d.join("half.jpg"));
        let png = [&[0x89, b'P', b'N', b'G'][..], &PNG_END].concat();
        std::fs::write(d.join("b.PNG"), &png[..8]).unwrap();
        w.poll().unwrap();
        assert!(
            w.poll().unwrap().is_empty(),
            "a PNG without IEND is not done"
        );
        std::fs::write(d.join("b.PNG"), &png).unwrap();
        w.poll().unwrap();
        assert_eq!(w.poll().unwrap().len(), 1);
    }
}
