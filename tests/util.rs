//! Test harness: a temporary directory per test, a `skyfix` command builder, and paths to
//! the real data in `../shared/data`.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub struct Env {
    pub dir: tempfile::TempDir,
}

impl Env {
    pub fn new() -> Env {
        Env {
            dir: tempfile::tempdir().expect("tempdir"),
        }
    }

    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    /// A `skyfix` command with `args`, run in the temp dir.
    pub fn cmd(&self, args: &[&str]) -> Command {
        let mut c = Command::new(env!("CARGO_BIN_EXE_skyfix"));
        c.args(args).current_dir(self.dir.path());
        c
    }

    /// Runs skyfix and asserts success; returns stdout.
    pub fn ok(&self, args: &[&str]) -> String {
        let out = self.cmd(args).output().expect("run skyfix");
        assert!(
            out.status.success(),
            "skyfix {args:?} failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8(out.stdout).expect("utf8 stdout")
    }

    /// Runs skyfix and asserts failure; returns the output.
    pub fn fails(&self, args: &[&str]) -> Output {
        let out = self.cmd(args).output().expect("run skyfix");
        assert!(
            !out.status.success(),
            "skyfix {args:?} should fail but printed {}",
            String::from_utf8_lossy(&out.stdout)
        );
        out
    }

    /// Runs skyfix with `--json` output and parses each stdout line.
    pub fn json_lines(&self, args: &[&str]) -> Vec<serde_json::Value> {
        self.ok(args)
            .lines()
            .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("bad json {l}: {e}")))
            .collect()
    }
}

/// `../shared/data/<rel>` from the crate root.
pub fn data(rel: &str) -> PathBuf {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/data")
        .join(rel);
    assert!(p.exists(), "missing test data {}", p.display());
    p
}

pub fn brighton_ortho() -> String {
    data("brighton_beach/ortho/webodm_fixture_orthophoto.tif")
        .display()
        .to_string()
}

pub fn naip(year: u32) -> String {
    let f = match year {
        2009 => "naip_nd/m_4709963_se_14_1_20090818.tif",
        2020 => "naip_nd/m_4709963_se_14_1_20200831.tif",
        _ => panic!("no NAIP {year}"),
    };
    data(f).display().to_string()
}

/// Pearson correlation of two equally long byte slices.
pub fn correlation(a: &[u8], b: &[u8]) -> f64 {
    assert_eq!(a.len(), b.len());
    let n = a.len() as f64;
    let ma = a.iter().map(|&v| v as f64).sum::<f64>() / n;
    let mb = b.iter().map(|&v| v as f64).sum::<f64>() / n;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.iter().zip(b) {
        let (dx, dy) = (x as f64 - ma, y as f64 - mb);
        sab += dx * dy;
        saa += dx * dx;
        sbb += dy * dy;
    }
    sab / (saa * sbb).sqrt()
}

/// SHA-like fingerprint of a file's bytes (FNV-1a 64), enough to see any change.
pub fn fingerprint(p: &Path) -> Option<u64> {
    let bytes = std::fs::read(p).ok()?;
    let mut h: u64 = 0xcbf29ce484222325;
    for b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    Some(h)
}

/// Fingerprints of a DB and of its write-ahead log. An empty WAL holds nothing (SQLite
/// leaves one behind after a read-only connection), so it counts as no WAL.
pub fn db_state(db: &Path) -> Vec<Option<u64>> {
    let mut wal = db.as_os_str().to_owned();
    wal.push("-wal");
    let wal = Path::new(&wal);
    let wal_state = match std::fs::metadata(wal) {
        Ok(m) if m.len() > 0 => fingerprint(wal),
        _ => None,
    };
    vec![fingerprint(db), wal_state]
}
