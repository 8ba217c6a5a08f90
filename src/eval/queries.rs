//! Query sets with ground truth: what `skyfix eval --queries SPEC` reads.
//!
//! - a CSV file `path,lat,lon[,class]` (a header line is allowed; relative paths are taken
//!   from the CSV's folder; quoting as in RFC 4180);
//! - a folder of photos whose EXIF GPS is the truth;
//! - `denseuav:DIR`, a DenseUAV dataset root (see [`crate::denseuav`]).

use std::collections::HashMap;
use std::path::Path;

use crate::error::{Error, Result};
pub use crate::imagery::Query;

/// Reads the query set `spec`.
pub fn load(spec: &str) -> Result<Vec<Query>> {
    if let Some(root) = spec.strip_prefix("denseuav:") {
        return crate::denseuav::queries(Path::new(root));
    }
    let p = Path::new(spec);
    if p.is_dir() {
        return from_folder(p);
    }
    if !p.exists() {
        return Err(Error::input(
            p,
            "no such query set (a CSV path,lat,lon[,class], a folder of photos with EXIF GPS, or denseuav:DIR)",
        ));
    }
    from_csv(p)
}

/// Splits one CSV line (RFC 4180 quotes).
fn csv_fields(line: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut cur = String::new();
    let mut quoted = false;
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        match (c, quoted) {
            ('"', true) if chars.peek() == Some(&'"') => {
                cur.push('"');
                chars.next();
            }
            ('"', _) => quoted = !quoted,
            (',', false) => out.push(std::mem::take(&mut cur)),
            _ => cur.push(c),
        }
    }
    out.push(cur);
    out.into_iter().map(|s| s.trim().to_string()).collect()
}

fn from_csv(path: &Path) -> Result<Vec<Query>> {
    let text = crate::input::read_text(path, crate::input::TEXT)?;
    let base = path.parent().unwrap_or(Path::new("."));
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() || line.trim_start().starts_with('#') {
            continue;
        }
        let f = csv_fields(line);
        let bad = |why: &str| Error::input(path, format!("line {}: {why}", i + 1));
        if f.len() < 3 || f.len() > 4 {
            return Err(bad("expected path,lat,lon[,class]"));
        }
        let (lat, lon) = match (f[1].parse::<f64>(), f[2].parse::<f64>()) {
            (Ok(a), Ok(b)) => (a, b),
            // The first line may be a header.
            _ if out.is_empty() && i == 0 => continue,
            _ => return Err(bad(&format!("bad lat/lon '{},{}'", f[1], f[2]))),
        };
        if !(lat.abs() <= 90.0 && lon.abs() <= 180.0) {
            return Err(bad(&format!("lat/lon {lat},{lon} out of range")));
        }
        let q = base.join(&f[0]);
        if !q.is_file() {
            return Err(bad(&format!("no such photo {}", q.display())));
        }
        out.push(Query {
            path: q,
            lat,
            lon,
            class: f.get(3).filter(|c| !c.is_empty()).cloned(),
        });
    }
    if out.is_empty() {
        return Err(Error::input(path, "lists no queries"));
    }
    Ok(out)
}

/// A path in a form that two spellings of the same file share.
pub fn path_key(p: &Path) -> std::path::PathBuf {
    std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf())
}

/// Reads a headings file `path,heading_deg` (header optional, paths relative to the file,
/// degrees clockwise from north of each image's top edge), as `cut-queries` writes it.
pub fn load_headings(path: &Path) -> Result<HashMap<std::path::PathBuf, f64>> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| Error::input(path, format!("cannot read: {e}")))?;
    let base = path.parent().unwrap_or(Path::new("."));
    let mut out = HashMap::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() || line.trim_start().starts_with('#') {
            continue;
        }
        let f = csv_fields(line);
        let bad = |why: &str| Error::input(path, format!("line {}: {why}", i + 1));
        if f.len() != 2 {
            return Err(bad("expected path,heading_deg"));
        }
        match f[1].parse::<f64>() {
            Ok(h) if h.is_finite() => {
                out.insert(path_key(&base.join(&f[0])), h);
            }
            _ if out.is_empty() && i == 0 => continue,
            _ => return Err(bad(&format!("bad heading '{}'", f[1]))),
        }
    }
    if out.is_empty() {
        return Err(Error::input(path, "lists no headings"));
    }
    Ok(out)
}

fn from_folder(dir: &Path) -> Result<Vec<Query>> {
    let photos = crate::imagery::files_with(dir, &["jpg", "jpeg", "tif", "tiff", "png"])?;
    let mut out = Vec::new();
    for p in photos {
        let bytes = crate::input::read(&p, crate::input::IMAGE)?;
        let (lat, lon) = crate::localize::photo::read_meta(&bytes)
            .gps
            .ok_or_else(|| {
                Error::image(&p, "has no EXIF GPS to use as truth (list it in a CSV)")
            })?;
        out.push(Query {
            path: p,
            lat,
            lon,
            class: None,
        });
    }
    if out.is_empty() {
        return Err(Error::input(dir, "has no photos (.jpg, .tif, .png)"));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_with_header_quotes_and_classes() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("a b.jpg"), b"x").unwrap();
        std::fs::write(dir.path().join("c.jpg"), b"x").unwrap();
        let csv = dir.path().join("q.csv");
        std::fs::write(
            &csv,
            "path,lat,lon,class\n\"a b.jpg\",46.8,-92.1,7\nc.jpg, 46.9 ,-92.0\n",
        )
        .unwrap();
        let q = load(csv.to_str().unwrap()).unwrap();
        assert_eq!(q.len(), 2);
        assert_eq!(q[0].path, dir.path().join("a b.jpg"));
        assert_eq!(
            (q[0].lat, q[0].lon, q[0].class.as_deref()),
            (46.8, -92.1, Some("7"))
        );
        assert_eq!((q[1].lat, q[1].class.as_deref()), (46.9, None));
    }

    #[test]
    fn csv_errors_name_the_line() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("c.jpg"), b"x").unwrap();
        let csv = dir.path().join("q.csv");
        for (body, want) in [
            ("c.jpg,46.8,-92.1\nc.jpg,north,-92\n", "line 2: bad lat/lon"),
            ("c.jpg,46.8,-192.1\n", "line 1: lat/lon"),
            ("missing.jpg,46.8,-92.1\n", "line 1: no such photo"),
            ("c.jpg,46.8\n", "line 1: expected"),
            ("path,lat,lon\n", "lists no queries"),
        ] {
            std::fs::write(&csv, body).unwrap();
            let e = load(csv.to_str().unwrap()).unwrap_err().to_string();
            assert!(e.contains(want) && e.contains("q.csv"), "{body:?}: {e}");
        }
    }
}
