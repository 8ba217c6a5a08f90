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
use crate::input::csv::Table;
use crate::localize::look::Look;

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

fn from_csv(path: &Path) -> Result<Vec<Query>> {
    let t = Table::read(path, &[1, 2])?;
    let mut out = Vec::new();
    for row in &t.rows {
        t.width(row, 3, 4, "path,lat,lon[,class]")?;
        let (lat, lon) = t.latlon(row, 1)?;
        let q = t.path(row, 0);
        if !q.is_file() {
            return Err(t.error(row, format!("no such photo {}", q.display())));
        }
        out.push(Query {
            path: q,
            lat,
            lon,
            class: row.fields.get(3).filter(|c| !c.is_empty()).cloned(),
        });
    }
    t.unique(t.rows.iter().zip(&out).map(|(r, q)| (r, q.path.as_path())))?;
    if out.is_empty() {
        return Err(Error::input(path, "lists no queries"));
    }
    Ok(out)
}

/// A path in a form that two spellings of the same file share.
pub fn path_key(p: &Path) -> std::path::PathBuf {
    crate::input::csv::key(p)
}

/// Reads a headings file `path,heading_deg` (header optional, paths relative to the file,
/// degrees clockwise from north of each image's top edge), as `cut-queries` writes it. A
/// path listed twice is an error.
pub fn load_headings(path: &Path) -> Result<HashMap<std::path::PathBuf, f64>> {
    let mut out = load_numbers(path, ["heading_deg", "heading"], "headings", |_| None)?;
    out.values_mut().for_each(|h| *h = crate::geo::wrap_deg(*h));
    Ok(out)
}

/// Reads a footprints file `path,footprint_m` (the ground width each query's localizer is
/// told, metres, > 0), as `cut-queries` writes it with its camera.
pub fn load_footprints(path: &Path) -> Result<HashMap<std::path::PathBuf, f64>> {
    load_numbers(path, ["footprint_m", "footprint"], "footprints", |f| {
        (!(f > 0.0 && f < 1e6)).then(|| format!("footprint {f} must be > 0 and < 1e6 m"))
    })
}

/// A `path,<column>` file: one number per query path (header optional, paths relative to
/// the file, each listed once), each passing `bad` (which says what is wrong with one);
/// `names` is the column and the name of one value in errors.
fn load_numbers(
    path: &Path,
    [column, value]: [&str; 2],
    what: &str,
    bad: impl Fn(f64) -> Option<String>,
) -> Result<HashMap<std::path::PathBuf, f64>> {
    let m = load_columns(path, [(column, value)], what, |[v]| bad(v))?;
    Ok(m.into_iter().map(|(k, [v])| (k, v)).collect())
}

/// A looks file `path,forward_deg,right_deg` (where each query's camera looks as its
/// localizer is told, [`crate::localize::look::Look`]), as `cut-queries` writes it with its
/// camera.
pub fn load_looks(path: &Path) -> Result<HashMap<std::path::PathBuf, Look>> {
    let cols = [("forward_deg", "forward"), ("right_deg", "right")];
    let m = load_columns(path, cols, "looks", |[f, r]| {
        Look::new("look", f, r).err().map(|e| e.to_string())
    })?;
    Ok(m.into_iter()
        .map(|(k, [f, r])| {
            let look = Look {
                forward_deg: f,
                right_deg: r,
            };
            (k, look)
        })
        .collect())
}

/// [`load_numbers`] for `N` columns after the path: `columns` holds each column's header
/// and the name of one value in errors.
fn load_columns<const N: usize>(
    path: &Path,
    columns: [(&str, &str); N],
    what: &str,
    bad: impl Fn([f64; N]) -> Option<String>,
) -> Result<HashMap<std::path::PathBuf, [f64; N]>> {
    let t = Table::read(path, &[1])?;
    let mut out = HashMap::new();
    let names: Vec<&str> = columns.iter().map(|c| c.0).collect();
    let format = format!("path,{}", names.join(","));
    for row in &t.rows {
        t.width(row, N + 1, N + 1, &format)?;
        let mut v = [0.0; N];
        for (i, (_, name)) in columns.iter().enumerate() {
            v[i] = t.number(row, i + 1, name)?;
        }
        if let Some(why) = bad(v) {
            return Err(t.error(row, why));
        }
        out.insert(path_key(&t.path(row, 0)), v);
    }
    let paths: Vec<_> = t.rows.iter().map(|r| t.path(r, 0)).collect();
    t.unique(t.rows.iter().zip(paths.iter().map(|p| p.as_path())))?;
    if out.is_empty() {
        return Err(Error::input(path, format!("lists no {what}")));
    }
    Ok(out)
}

/// What is wrong between a query set and its headings: the queries without a heading and
/// the headings of no query, each counted with its first path, in words (None when they
/// match).
pub fn headings_mismatch(
    queries: &[Query],
    headings: &HashMap<std::path::PathBuf, f64>,
) -> Vec<String> {
    numbers_mismatch(queries, headings, "heading")
}

/// [`headings_mismatch`] for any per-query number, `what` naming one ("footprint").
pub fn numbers_mismatch<V>(
    queries: &[Query],
    headings: &HashMap<std::path::PathBuf, V>,
    what: &str,
) -> Vec<String> {
    let keys: std::collections::HashSet<_> = queries.iter().map(|q| path_key(&q.path)).collect();
    let missing: Vec<_> = queries
        .iter()
        .filter(|q| !headings.contains_key(&path_key(&q.path)))
        .collect();
    let mut unknown: Vec<_> = headings.keys().filter(|k| !keys.contains(*k)).collect();
    unknown.sort();
    let mut out = Vec::new();
    if let Some(q) = missing.first() {
        out.push(format!(
            "{} of {} queries have no {what} (first: {})",
            missing.len(),
            queries.len(),
            q.path.display()
        ));
    }
    if let Some(k) = unknown.first() {
        out.push(format!(
            "{} {what}s name no query (first: {})",
            unknown.len(),
            k.display()
        ));
    }
    out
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
    fn queries_without_headings_and_headings_without_queries_are_counted() {
        let dir = tempfile::tempdir().unwrap();
        for f in ["a.jpg", "b.jpg"] {
            std::fs::write(dir.path().join(f), b"x").unwrap();
        }
        let q = dir.path().join("q.csv");
        std::fs::write(&q, "a.jpg,1,2\nb.jpg,1,2\n").unwrap();
        let h = dir.path().join("h.csv");
        std::fs::write(
            &h,
            "\u{feff}path,heading_deg\r\n./a.jpg,-720\r\nc.jpg,10\r\n",
        )
        .unwrap();
        let (qs, hs) = (
            load(q.to_str().unwrap()).unwrap(),
            load_headings(&h).unwrap(),
        );
        let a = hs.get(&path_key(&qs[0].path)).copied().unwrap();
        assert!(a == 0.0 && a.is_sign_positive(), "{a}");
        let w = headings_mismatch(&qs, &hs);
        assert!(
            w[0].starts_with("1 of 2 queries have no heading") && w[0].contains("b.jpg"),
            "{w:?}"
        );
        assert!(
            w[1].starts_with("1 headings name no query") && w[1].contains("c.jpg"),
            "{w:?}"
        );
    }

    #[test]
    fn csv_errors_name_the_line() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("c.jpg"), b"x").unwrap();
        let csv = dir.path().join("q.csv");
        for (body, want) in [
            (
                "c.jpg,46.8,-92.1\nc.jpg,north,-92\n",
                "line 2: lat/lon 'north,-92'",
            ),
            ("c.jpg,46.8,-192.1\n", "line 1: lat/lon"),
            ("c.jpg,nan,5\n", "line 1: lat/lon 'nan,5' is not a position"),
            ("c.jpg,46.8,-92.1\n./c.jpg,46.8,-92.1\n", "line 2: ./c.jpg"),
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
