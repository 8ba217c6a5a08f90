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

/// A gallery built once per test-binary build and shared by the tests that only read it
/// (nextest runs each test in its own process, so the first one builds it under a file
/// lock and the others wait). `args` are the build arguments after `--db`.
pub fn shared_gallery(name: &str, args: &[String]) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("galleries");
    std::fs::create_dir_all(&dir).unwrap();
    // Keyed by the binary and the arguments, so a rebuilt skyfix rebuilds the gallery.
    let exe = std::fs::metadata(env!("CARGO_BIN_EXE_skyfix")).unwrap();
    let mut key = format!("{:?}{}", exe.modified().ok(), exe.len());
    key.push_str(&args.join(" "));
    let mut h: u64 = 0xcbf29ce484222325;
    for b in key.bytes() {
        h = (h ^ b as u64).wrapping_mul(0x100000001b3);
    }
    let db = dir.join(format!("{name}-{h:016x}.sqlite"));
    let lock = std::fs::File::create(dir.join(format!("{name}.lock"))).unwrap();
    // SAFETY: flock on an open file descriptor; released when `lock` is dropped.
    unsafe { libc::flock(std::os::fd::AsRawFd::as_raw_fd(&lock), libc::LOCK_EX) };
    if !db.exists() {
        // Galleries of older builds are stale now.
        for e in std::fs::read_dir(&dir).unwrap().flatten() {
            let f = e.file_name().to_string_lossy().into_owned();
            if f.starts_with(&format!("{name}-")) {
                let _ = std::fs::remove_file(e.path());
            }
        }
        let tmp = dir.join(format!("{name}-{h:016x}.building.sqlite"));
        for suffix in ["", "-wal", "-shm"] {
            let _ = std::fs::remove_file(format!("{}{suffix}", tmp.display()));
        }
        let mut a: Vec<String> = vec!["build".into(), "--db".into(), tmp.display().to_string()];
        a.extend(args.iter().cloned());
        let out = Command::new(env!("CARGO_BIN_EXE_skyfix"))
            .args(&a)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "shared gallery: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        std::fs::rename(&tmp, &db).unwrap();
    }
    drop(lock);
    db
}

/// The shared Brighton gallery: orthophoto, zoom 20, 256 px tiles at 0.75/1/1.25, 5 m
/// grid, white collars as no-data, embedded with the default model.
pub fn brighton_gallery() -> PathBuf {
    let args: Vec<String> = [
        "--mosaic",
        &format!("{}@2016", brighton_ortho()),
        "--tile-px",
        "256",
        "--scales",
        "0.75,1,1.25",
        "--spacing-m",
        "5",
        "--fill-rgb",
        "255,255,255",
        "--model",
        "default",
        "--quiet",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    shared_gallery("brighton", &args)
}

/// The Brighton drone photos (DJI_0018..29), in name order.
pub fn brighton_photos() -> Vec<PathBuf> {
    (18..=29)
        .map(|i| data(&format!("brighton_beach/drone/DJI_00{i}.JPG")))
        .collect()
}

/// EXIF GPS of a photo as GDAL reads it (`gdalinfo`), independent of skyfix's reader.
pub fn gdal_gps(photo: &Path) -> (f64, f64) {
    let out = Command::new("gdalinfo").arg(photo).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    let get = |tag: &str| -> String {
        text.lines()
            .find_map(|l| {
                l.trim()
                    .strip_prefix(&format!("{tag}="))
                    .map(|s| s.to_string())
            })
            .unwrap_or_else(|| panic!("{tag} missing in {}", photo.display()))
    };
    let dms = |tag: &str| -> f64 {
        let v: Vec<f64> = get(tag)
            .split(") (")
            .map(|p| {
                p.trim_matches(|c| c == '(' || c == ')' || c == ' ')
                    .parse()
                    .unwrap()
            })
            .collect();
        v[0] + v[1] / 60.0 + v[2] / 3600.0
    };
    let lat = dms("EXIF_GPSLatitude")
        * if get("EXIF_GPSLatitudeRef") == "S" {
            -1.0
        } else {
            1.0
        };
    let lon = dms("EXIF_GPSLongitude")
        * if get("EXIF_GPSLongitudeRef") == "W" {
            -1.0
        } else {
            1.0
        };
    (lat, lon)
}

/// Median of a list.
pub fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    if n % 2 == 1 {
        s[n / 2]
    } else {
        (s[n / 2 - 1] + s[n / 2]) / 2.0
    }
}

/// Photos whose EXIF GPS lies on valid orthophoto pixels (asked of GDAL itself).
pub fn photos_in_footprint() -> Vec<(PathBuf, (f64, f64))> {
    let ortho = brighton_ortho();
    brighton_photos()
        .into_iter()
        .filter_map(|p| {
            let (lat, lon) = gdal_gps(&p);
            let out = Command::new("gdallocationinfo")
                .args([
                    "-wgs84",
                    "-valonly",
                    &ortho,
                    &lon.to_string(),
                    &lat.to_string(),
                ])
                .output()
                .unwrap();
            let v: Vec<u32> = String::from_utf8_lossy(&out.stdout)
                .lines()
                .filter_map(|l| l.trim().parse().ok())
                .collect();
            let valid = v.len() == 4 && v[3] > 0 && !(v[0] == 255 && v[1] == 255 && v[2] == 255);
            valid.then_some((p, (lat, lon)))
        })
        .collect()
}

/// Sends SIGINT (Ctrl-C) to a child process.
pub fn ctrl_c(child: &std::process::Child) {
    // SAFETY: kill(2) on the pid of a child we spawned and have not reaped.
    let r = unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
    assert_eq!(r, 0, "kill -INT");
}

/// Polls `ready` every 20 ms (up to 120 s) while `child` runs; true when it became ready
/// before the child exited.
pub fn wait_until(child: &mut std::process::Child, mut ready: impl FnMut() -> bool) -> bool {
    let t0 = std::time::Instant::now();
    while t0.elapsed() < std::time::Duration::from_secs(120) {
        if child.try_wait().unwrap().is_some() {
            return false;
        }
        if ready() {
            return true;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    false
}

/// Row count of `table` in a gallery (0 while it cannot be read).
pub fn count_rows(db: &Path, table: &str) -> i64 {
    rusqlite::Connection::open_with_flags(db, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)
        .and_then(|c| c.query_row(&format!("SELECT count(*) FROM {table}"), [], |r| r.get(0)))
        .unwrap_or(0)
}
