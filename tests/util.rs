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

/// Build flags of a small, fast NAIP gallery: zoom 14, 256 px tiles stored at 32 px, 1 km grid.
pub const SMALL_NAIP: [&str; 9] = [
    "--zoom",
    "14",
    "--tile-px",
    "256",
    "--out-px",
    "32",
    "--spacing-m",
    "1000",
    "--quiet",
];

pub fn naip(year: u32) -> String {
    let f = match year {
        2009 => "naip_nd/m_4709963_se_14_1_20090818.tif",
        2010 => "naip_nd/m_4709963_se_14_1_20100629.tif",
        2014 => "naip_nd/m_4709963_se_14_1_20140720.tif",
        2015 => "naip_nd/m_4709963_se_14_1_20150926.tif",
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

/// A small gallery of the NAIP `year` mosaic (256 px tiles stored at 32 px, one scale) at
/// `zoom` and `spacing_m`, not embedded, in `env` as g.sqlite.
pub fn small_naip_gallery(env: &Env, year: u32, zoom: &str, spacing_m: &str) -> String {
    let db = env.path("g.sqlite");
    env.ok(&[
        "build",
        "--db",
        db.to_str().unwrap(),
        "--mosaic",
        &format!("{}@{year}", naip(year)),
        "--zoom",
        zoom,
        "--tile-px",
        "256",
        "--out-px",
        "32",
        "--spacing-m",
        spacing_m,
        "--quiet",
    ]);
    db.display().to_string()
}

/// The shared Brighton gallery: orthophoto, zoom 20, 256 px tiles at 0.75/1/1.25, 5 m
/// grid, white collars as no-data, embedded with the default model.
pub fn brighton_gallery() -> PathBuf {
    brighton_gallery_with("default")
}

/// The shared Brighton gallery embedded with `model` (a `--model` value).
pub fn brighton_gallery_with(model: &str) -> PathBuf {
    let args: Vec<String> = [
        "--mosaic",
        &format!("{}@2016", brighton_ortho()),
        "--zoom",
        "20",
        "--tile-px",
        "256",
        "--scales",
        "0.75,1,1.25",
        "--spacing-m",
        "5",
        "--fill-rgb",
        "255,255,255",
        "--model",
        model,
        "--quiet",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let name = match model {
        "default" => "brighton".to_string(),
        m => format!("brighton-{m}"),
    };
    shared_gallery(&name, &args)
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

// ---- Small generated inputs: a textured raster, a toy ONNX model, their gallery. ----

/// Writes `bytes` to `path` through a temporary name, so concurrent tests creating the same
/// file never see half of it.
pub fn write_whole(path: &Path, bytes: &[u8]) {
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    std::fs::write(&tmp, bytes).unwrap();
    std::fs::rename(&tmp, path).unwrap();
}

/// Deterministic texture: a hash of (x, y, band) in 0..=255.
pub fn noise(x: u32, y: u32, b: u32) -> u8 {
    let mut h =
        x.wrapping_mul(0x9E37_79B9) ^ y.wrapping_mul(0x85EB_CA6B) ^ b.wrapping_mul(0xC2B2_AE35);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2C1B_3C6D);
    h ^= h >> 12;
    (h & 0xFF) as u8
}

/// Writes a 3-band `px` x `px` GeoTIFF in EPSG:3857 (pixels of `pixel_m` Mercator metres,
/// from near 41 N 9 E) whose band `b` pixel (x, y) is `value(x, y, b)`.
pub fn write_raster<T: gdal::raster::GdalType + Copy>(
    path: &Path,
    px: usize,
    pixel_m: f64,
    value: impl Fn(u32, u32, u32) -> T,
) {
    let drv = gdal::DriverManager::get_driver_by_name("GTiff").unwrap();
    let mut ds = drv.create_with_band_type::<T, _>(path, px, px, 3).unwrap();
    ds.set_geo_transform(&[1_000_000.0, pixel_m, 0.0, 5_000_000.0, 0.0, -pixel_m])
        .unwrap();
    ds.set_spatial_ref(&gdal::spatial_ref::SpatialRef::from_epsg(3857).unwrap())
        .unwrap();
    for b in 1..=3u32 {
        let v: Vec<T> = (0..px * px)
            .map(|i| value((i % px) as u32, (i / px) as u32, b))
            .collect();
        let mut buf = gdal::raster::Buffer::new((px, px), v);
        ds.rasterband(b as usize)
            .unwrap()
            .write((0, 0), (px, px), &mut buf)
            .unwrap();
    }
}

/// A `px` x `px` RGB GeoTIFF of texture (`bits` 8, or 16 for a raster skyfix refuses).
pub fn make_raster(path: &Path, px: usize, bits: u8) {
    let tmp = path.with_extension(format!("tmp{}.tif", std::process::id()));
    if bits == 16 {
        write_raster::<u16>(&tmp, px, 0.6, |x, y, b| u16::from(noise(x, y, b)) * 200);
    } else {
        write_raster::<u8>(&tmp, px, 0.6, |x, y, b| noise(x / 4, y / 4, b));
    }
    std::fs::rename(&tmp, path).unwrap();
}

/// Protobuf field `n` with a length-delimited payload.
fn pb(n: u64, payload: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    let varint = |mut v: u64, out: &mut Vec<u8>| {
        while v >= 0x80 {
            out.push((v as u8) | 0x80);
            v >>= 7;
        }
        out.push(v as u8);
    };
    varint((n << 3) | 2, &mut out);
    varint(payload.len() as u64, &mut out);
    out.extend_from_slice(payload);
    out
}

/// A toy ONNX model, x [B,3,H,W] -> GlobalAveragePool -> Flatten -> y [B,3]: an image's
/// mean colour. It loads in milliseconds, so the tests of bad input do not wait for ViTs.
pub fn toy_onnx() -> Vec<u8> {
    let node = |op: &str, i: &str, o: &str| {
        pb(
            1,
            &[
                pb(1, i.as_bytes()),
                pb(2, o.as_bytes()),
                pb(4, op.as_bytes()),
            ]
            .concat(),
        )
    };
    let dim_param = |s: &str| pb(1, &pb(2, s.as_bytes()));
    let dim3 = pb(1, &[0x08, 0x03]);
    let tensor = |dims: Vec<Vec<u8>>| {
        pb(
            2,
            &pb(1, &[vec![0x08, 0x01], pb(2, &dims.concat())].concat()),
        )
    };
    let x = pb(
        11,
        &[
            pb(1, b"x"),
            tensor(vec![
                dim_param("B"),
                dim3.clone(),
                dim_param("H"),
                dim_param("W"),
            ]),
        ]
        .concat(),
    );
    let y = pb(
        12,
        &[pb(1, b"y"), tensor(vec![dim_param("B"), dim3])].concat(),
    );
    let graph = [
        node("GlobalAveragePool", "x", "p"),
        node("Flatten", "p", "y"),
        pb(2, b"toy"),
        x,
        y,
    ]
    .concat();
    let opset = pb(8, &[0x10, 13]); // version (field 2) = 13, default domain
    [vec![0x08, 0x07], opset, pb(7, &graph)].concat()
}

/// The toy model's manifest text (`extra` lines replace the defaults they name).
pub fn toy_manifest(model: &Path, extra: &[(&str, &str)]) -> String {
    let mut fields = vec![
        ("id", "\"toy\"".to_string()),
        ("model", format!("{:?}", model.display().to_string())),
        ("input_size", "16".into()),
        ("mean", "[0.0, 0.0, 0.0]".into()),
        ("std", "[1.0, 1.0, 1.0]".into()),
        ("output", "\"y\"".into()),
        ("pooling", "\"none\"".into()),
        ("dim", "3".into()),
    ];
    for (k, v) in extra {
        match fields.iter_mut().find(|f| f.0 == *k) {
            Some(f) => f.1 = v.to_string(),
            None => fields.push((k, v.to_string())),
        }
    }
    fields.iter().map(|(k, v)| format!("{k} = {v}\n")).collect()
}

/// Shared generated inputs (under the target's tmp folder): a 256 px textured raster, the
/// toy model and its manifest.
pub struct Toy {
    pub raster: PathBuf,
    pub onnx: PathBuf,
    pub manifest: PathBuf,
}

pub fn toy() -> Toy {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("toy");
    std::fs::create_dir_all(&dir).unwrap();
    let t = Toy {
        raster: dir.join("texture.tif"),
        onnx: dir.join("toy.onnx"),
        manifest: dir.join("toy.toml"),
    };
    if !t.raster.exists() {
        make_raster(&t.raster, 256, 8);
    }
    if !t.onnx.exists() {
        write_whole(&t.onnx, &toy_onnx());
    }
    if !t.manifest.exists() {
        write_whole(&t.manifest, toy_manifest(&t.onnx, &[]).as_bytes());
    }
    t
}

/// The grid of the toy gallery: zoom 18, 64 px tiles stored at 32 px, a 20 m grid.
pub const TOY_GRID: [&str; 8] = [
    "--zoom",
    "18",
    "--tile-px",
    "64",
    "--out-px",
    "32",
    "--spacing-m",
    "20",
];

/// The build arguments (after `--db`) of the toy gallery: [`TOY_GRID`], one scale (about
/// 20 tiles).
pub fn toy_build_args(t: &Toy) -> Vec<String> {
    let mosaic = format!("{}@2020", t.raster.display());
    ["--mosaic", &mosaic, "--scales", "1", "--quiet"]
        .into_iter()
        .chain(TOY_GRID)
        .map(str::to_string)
        .collect()
}

/// The toy gallery, embedded with the toy model (shared, read-only: copy it to change it).
pub fn toy_gallery() -> PathBuf {
    let t = toy();
    let mut args = toy_build_args(&t);
    args.extend(["--model".into(), t.manifest.display().to_string()]);
    shared_gallery("toy", &args)
}

/// A JPEG of `w` x `h` px of texture, with `segment` (e.g. XMP text) in a COM marker.
pub fn textured_jpeg(w: u32, h: u32, segment: &str) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([
            noise(x / 3, y / 3, 0),
            noise(x / 3, y / 3, 1),
            noise(x / 3, y / 3, 2),
        ])
    });
    let mut buf = std::io::Cursor::new(Vec::new());
    img.write_to(&mut buf, image::ImageFormat::Jpeg).unwrap();
    let jpeg = buf.into_inner();
    if segment.is_empty() {
        return jpeg;
    }
    let len = (segment.len() + 2) as u16;
    [
        &jpeg[..2],
        &[0xFF, 0xFE],
        &len.to_be_bytes()[..],
        segment.as_bytes(),
        &jpeg[2..],
    ]
    .concat()
}

/// A 200 x 150 px textured JPEG `p.jpg` in `env` (a photo every gallery can be asked
/// about), as a path string.
pub fn textured_photo(env: &Env) -> String {
    let p = env.path("p.jpg");
    std::fs::write(&p, textured_jpeg(200, 150, "")).unwrap();
    p.display().to_string()
}

/// How a command ended, with its peak resident memory.
pub struct Measured {
    /// Exit code; None when a signal ended it.
    pub code: Option<i32>,
    pub signal: Option<i32>,
    pub stdout: String,
    pub stderr: String,
    pub peak_rss_mib: f64,
    pub timed_out: bool,
}

/// Address space every measured command runs in: a regression that allocates without bound
/// fails there (an abort) instead of taking the machine down.
pub const ADDRESS_LIMIT: u64 = 4 << 30;

/// Runs `cmd` with at most [`ADDRESS_LIMIT`] of address space (as `prlimit --as`), killed
/// after `timeout`; reports its peak RSS.
// The child is reaped by wait4 (for its rusage), not by Child::wait.
#[allow(clippy::zombie_processes)]
pub fn measured(mut cmd: Command, timeout: std::time::Duration) -> Measured {
    use std::io::Read;
    use std::os::unix::process::CommandExt;
    // SAFETY: setrlimit is async-signal-safe and touches only the child being exec'd.
    unsafe {
        cmd.pre_exec(|| {
            let r = libc::rlimit {
                rlim_cur: ADDRESS_LIMIT,
                rlim_max: ADDRESS_LIMIT,
            };
            libc::setrlimit(libc::RLIMIT_AS, &r);
            Ok(())
        });
    }
    cmd.stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped());
    let mut child = cmd.spawn().expect("spawn skyfix");
    let pid = child.id() as libc::pid_t;
    let mut out = child.stdout.take().unwrap();
    let mut err = child.stderr.take().unwrap();
    let t_out = std::thread::spawn(move || {
        let mut s = Vec::new();
        let _ = out.read_to_end(&mut s);
        s
    });
    let t_err = std::thread::spawn(move || {
        let mut s = Vec::new();
        let _ = err.read_to_end(&mut s);
        s
    });
    let t0 = std::time::Instant::now();
    let mut status = 0;
    // SAFETY: zeroed rusage is a valid value; wait4 on our own child's pid.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    let mut timed_out = false;
    loop {
        let r = unsafe { libc::wait4(pid, &mut status, libc::WNOHANG, &mut usage) };
        if r == pid {
            break;
        }
        if t0.elapsed() > timeout && !timed_out {
            timed_out = true;
            unsafe { libc::kill(pid, libc::SIGKILL) };
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    let exited = libc::WIFEXITED(status);
    Measured {
        code: exited.then(|| libc::WEXITSTATUS(status)),
        signal: libc::WIFSIGNALED(status).then(|| libc::WTERMSIG(status)),
        stdout: String::from_utf8_lossy(&t_out.join().unwrap()).into_owned(),
        stderr: String::from_utf8_lossy(&t_err.join().unwrap()).into_owned(),
        peak_rss_mib: usage.ru_maxrss as f64 / 1024.0,
        timed_out,
    }
}

/// A copy of a gallery (and its WAL) at `to`.
pub fn copy_gallery(from: &Path, to: &Path) {
    rusqlite::Connection::open_with_flags(from, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)
        .unwrap()
        .execute("VACUUM INTO ?1", [to.display().to_string()])
        .unwrap();
}

/// True for a character device (/dev/null is still one after a test).
pub fn is_char_device(p: &Path) -> bool {
    use std::os::unix::fs::FileTypeExt;
    std::fs::metadata(p).is_ok_and(|m| m.file_type().is_char_device())
}
