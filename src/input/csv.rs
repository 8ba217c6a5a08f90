//! The CSV files a user names (query sets, headings, flights): one tokenizer and one set of
//! field checks, so that the same bad value gets the same message in every command. The
//! file goes through the bounded reader ([`super::TEXT`]); a UTF-8 byte-order mark and CRLF
//! line ends (what spreadsheet programs write) are accepted, blank lines and `#` comments
//! skipped, fields quoted as in RFC 4180 and trimmed, and the first row may be a header.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// One data row: its 1-based line number and its fields.
#[derive(Debug, Clone)]
pub struct Row {
    pub line: usize,
    pub fields: Vec<String>,
}

/// The data rows of a CSV file (the header, if any, dropped).
#[derive(Debug)]
pub struct Table {
    pub path: PathBuf,
    pub rows: Vec<Row>,
}

impl Table {
    /// Reads `path`; the first row may be a header (see [`is_header`]).
    pub fn read(path: &Path, numeric: &[usize]) -> Result<Table> {
        let text = super::read_text(path, super::TEXT)?;
        let text = text.strip_prefix('\u{feff}').unwrap_or(&text);
        let mut rows: Vec<Row> = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let t = line.trim();
            if t.is_empty() || t.starts_with('#') {
                continue;
            }
            rows.push(Row {
                line: i + 1,
                fields: fields(line),
            });
        }
        if rows.first().is_some_and(|r| is_header(r, numeric)) {
            rows.remove(0);
        }
        Ok(Table {
            path: path.to_path_buf(),
            rows,
        })
    }

    /// The error for `row` of this file: "FILE: line N: why".
    pub fn error(&self, row: &Row, why: impl std::fmt::Display) -> Error {
        Error::input(&self.path, format!("line {}: {why}", row.line))
    }

    /// Paths are taken relative to the file's folder.
    pub fn base(&self) -> &Path {
        self.path.parent().unwrap_or(Path::new("."))
    }

    /// Refuses a row of `width` outside `min..=max` fields, naming the expected `layout`.
    pub fn width(&self, row: &Row, min: usize, max: usize, layout: &str) -> Result<()> {
        if (min..=max).contains(&row.fields.len()) {
            Ok(())
        } else {
            Err(self.error(row, format!("expected {layout}")))
        }
    }

    /// Fields `i` and `i + 1` as a latitude and longitude in degrees.
    pub fn latlon(&self, row: &Row, i: usize) -> Result<(f64, f64)> {
        let (a, b) = (&row.fields[i], &row.fields[i + 1]);
        latlon(a, b).map_err(|why| self.error(row, why))
    }

    /// Field `i` as a finite number, named `what` in the message.
    pub fn number(&self, row: &Row, i: usize, what: &str) -> Result<f64> {
        let f = &row.fields[i];
        match f.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(self.error(row, format!("{what} '{f}' is not a finite number"))),
        }
    }

    /// Field `i` as a path relative to the file's folder.
    pub fn path(&self, row: &Row, i: usize) -> PathBuf {
        self.base().join(&row.fields[i])
    }

    /// Refuses a path listed twice (two spellings of one file count as one): "line 5:
    /// DJI_0018.JPG is listed twice (first on line 2)".
    pub fn unique<'a>(&self, paths: impl IntoIterator<Item = (&'a Row, &'a Path)>) -> Result<()> {
        let mut seen: HashMap<PathBuf, usize> = HashMap::new();
        for (row, p) in paths {
            if let Some(first) = seen.insert(key(p), row.line) {
                let why = format!("{} is listed twice (first on line {first})", row.fields[0]);
                return Err(self.error(row, why));
            }
        }
        Ok(())
    }
}

/// A path in a form that two spellings of the same file share.
pub fn key(p: &Path) -> PathBuf {
    std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf())
}

/// A latitude and longitude given as text, in degrees: finite and in range, or the one
/// message every reader gives for it.
pub fn latlon(lat: &str, lon: &str) -> std::result::Result<(f64, f64), String> {
    match (lat.parse::<f64>(), lon.parse::<f64>()) {
        (Ok(a), Ok(b)) if a.abs() <= 90.0 && b.abs() <= 180.0 => Ok((a, b)),
        _ => Err(format!(
            "lat/lon '{lat},{lon}' is not a position (lat -90..90, lon -180..180 degrees)"
        )),
    }
}

/// A header: its first field names the path column, or none of its `numeric` columns holds
/// a number (a row with one bad number is a data row, and its error is reported).
fn is_header(r: &Row, numeric: &[usize]) -> bool {
    let first = r.fields[0].to_ascii_lowercase();
    let nums: Vec<&String> = numeric.iter().filter_map(|&i| r.fields.get(i)).collect();
    ["path", "image", "file", "filename"].contains(&first.as_str())
        || (!nums.is_empty() && nums.iter().all(|f| f.parse::<f64>().is_err()))
}

/// Splits one CSV line (RFC 4180 quotes), each field trimmed.
pub fn fields(line: &str) -> Vec<String> {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spreadsheet_files_read_like_plain_ones() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("f.csv");
        let plain = "path,lat,lon\na.jpg,46.8,-92.1\n\"b, c.jpg\",46.9,-92.0\n";
        std::fs::write(&p, plain).unwrap();
        let t = Table::read(&p, &[1, 2]).unwrap();
        let crlf = format!("\u{feff}{}", plain.replace('\n', "\r\n"));
        std::fs::write(&p, crlf).unwrap();
        let u = Table::read(&p, &[1, 2]).unwrap();
        let f = |t: &Table| t.rows.iter().map(|r| r.fields.clone()).collect::<Vec<_>>();
        assert_eq!(f(&t), f(&u));
        assert_eq!(u.rows[1].fields[0], "b, c.jpg");
        assert_eq!(u.rows[0].line, 2);
    }

    #[test]
    fn bad_positions_get_one_message() {
        for (a, b) in [
            ("nan", "5"),
            ("91", "0"),
            ("1e309", "0"),
            ("0", "-180.5"),
            ("x", ""),
        ] {
            let e = latlon(a, b).unwrap_err();
            assert!(
                e.starts_with(&format!("lat/lon '{a},{b}' is not a position")),
                "{e}"
            );
        }
        assert_eq!(latlon("-90", "180"), Ok((-90.0, 180.0)));
    }

    #[test]
    fn a_path_listed_twice_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("h.csv");
        std::fs::write(&p, "a.jpg,1\n./a.jpg,2\n").unwrap();
        std::fs::write(dir.path().join("a.jpg"), b"x").unwrap();
        let t = Table::read(&p, &[1]).unwrap();
        let paths: Vec<_> = t.rows.iter().map(|r| (r, t.path(r, 0))).collect();
        let e = t
            .unique(paths.iter().map(|(r, p)| (*r, p.as_path())))
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 2") && e.contains("first on line 1"), "{e}");
    }
}
