//! Build benchmark: throughput (tiles/s) and peak RSS of `skyfix build` on a large generated
//! mosaic, against GDAL's own slicers on the same mosaic in the same run:
//! `gdal2tiles.py --xyz` at the same zoom, and per-tile `gdalwarp` crops of the same squares.
//! Then `skyfix export` (xyz, mbtiles) of the zoom 16-20 pyramid against `gdal2tiles.py -z 16-20`.
//!
//!     cargo bench --bench build                        # 8000 x 8000 px mosaic
//!     SKYFIX_BENCH_PX=30000 cargo bench --bench build  # the 30000 x 30000 px case
//!
//! Not a test: it asserts nothing about time; it prints a report.

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use gdal::raster::Buffer;
use gdal::spatial_ref::SpatialRef;
use gdal::DriverManager;

const ZOOM: u8 = 20;

/// Writes an N x N RGB, tiled, JPEG-compressed GeoTIFF in EPSG:3857 at the zoom's resolution,
/// with a texture that is not trivially compressible, strip by strip (flat memory).
fn make_mosaic(path: &Path, n: usize) {
    let drv = DriverManager::get_driver_by_name("GTiff").unwrap();
    let opts = gdal::raster::RasterCreationOptions::from_iter([
        "TILED=YES",
        "COMPRESS=JPEG",
        "PHOTOMETRIC=YCBCR",
        "JPEG_QUALITY=85",
        "BIGTIFF=IF_SAFER",
    ]);
    let mut ds = drv
        .create_with_band_type_with_options::<u8, _>(path, n, n, 3, &opts)
        .unwrap();
    let res = skyfix::geo::mercator_res(ZOOM);
    let (x0, y0) = skyfix::geo::to_mercator(46.85, -92.0);
    ds.set_geo_transform(&[x0, res, 0.0, y0, 0.0, -res])
        .unwrap();
    ds.set_spatial_ref(&SpatialRef::from_epsg(3857).unwrap())
        .unwrap();
    let rows = 512;
    let mut buf = vec![0u8; n * rows];
    for r0 in (0..n).step_by(rows) {
        let h = rows.min(n - r0);
        for b in 1..=3 {
            for y in 0..h {
                for x in 0..n {
                    let (fx, fy) = (x as f64, (r0 + y) as f64);
                    let mut h32 = (x as u32).wrapping_mul(0x9E37_79B1)
                        ^ ((r0 + y) as u32).wrapping_mul(0x85EB_CA77)
                        ^ (b as u32 * 0xC2B2_AE3D);
                    h32 ^= h32 >> 15;
                    let v = 128.0
                        + 60.0 * ((fx / (37.0 + b as f64 * 11.0)).sin() * (fy / 53.0).cos())
                        + 30.0 * ((fx + fy) / 301.0).sin()
                        + (h32 & 31) as f64;
                    buf[y * n + x] = v.clamp(0.0, 255.0) as u8;
                }
            }
            let mut band = ds.rasterband(b).unwrap();
            let mut buffer = Buffer::new((n, h), buf[..n * h].to_vec());
            band.write((0, r0 as isize), (n, h), &mut buffer).unwrap();
        }
    }
}

/// Runs a command, returning (seconds, peak RSS of that process in MiB). The peak is the
/// child's own `VmHWM` from /proc, polled while it runs (getrusage's RUSAGE_CHILDREN would
/// also count pages the child shares with this process before exec).
fn timed(cmd: &mut Command) -> (f64, f64) {
    let t0 = Instant::now();
    let mut child = cmd
        .stdout(std::process::Stdio::null())
        .spawn()
        .expect("command runs");
    let status = format!("/proc/{}/status", child.id());
    let mut peak_kib = 0u64;
    let st = loop {
        if let Ok(text) = std::fs::read_to_string(&status) {
            if let Some(v) = text
                .lines()
                .find_map(|l| l.strip_prefix("VmHWM:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
            {
                peak_kib = peak_kib.max(v);
            }
        }
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    let secs = t0.elapsed().as_secs_f64();
    assert!(st.success(), "{cmd:?} failed");
    (secs, peak_kib as f64 / 1024.0)
}

fn main() {
    let n: usize = std::env::var("SKYFIX_BENCH_PX")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(8000);
    // This process only writes the mosaic: keep its own GDAL cache small.
    gdal::config::set_config_option("GDAL_CACHEMAX", "256").unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mosaic = dir.path().join("mosaic.tif");
    let t0 = Instant::now();
    make_mosaic(&mosaic, n);
    println!(
        "mosaic: {n} x {n} px RGB JPEG-in-TIFF, {:.0} MiB on disk, made in {:.1} s",
        std::fs::metadata(&mosaic).unwrap().len() as f64 / 1048576.0,
        t0.elapsed().as_secs_f64()
    );
    let m = mosaic.display().to_string();

    // skyfix: the DenseUAV layout (768 px at three scales, 256 px stored, 20 m spacing).
    let db = dir.path().join("bench.sqlite");
    let (secs, rss) = timed(Command::new(env!("CARGO_BIN_EXE_skyfix")).args([
        "build",
        "--db",
        db.to_str().unwrap(),
        "--mosaic",
        &format!("{m}@bench"),
        "--zoom",
        "20",
        "--quiet",
        "--json",
    ]));
    let conn = rusqlite::Connection::open(&db).unwrap();
    let tiles: i64 = conn
        .query_row("SELECT count(*) FROM tiles", [], |r| r.get(0))
        .unwrap();
    let skyfix_rate = tiles as f64 / secs;
    // Source pixels each tile covers: (768 * scale)^2.
    let src_px: f64 = conn
        .query_row(
            "SELECT sum((768.0 * scale) * (768.0 * scale)) FROM tiles",
            [],
            |r| r.get(0),
        )
        .unwrap();
    let skyfix_mpx = src_px / secs / 1e6;
    println!("skyfix build: {tiles} tiles (768 px x 0.75/1/1.25 -> 256 px) in {secs:.1} s = {skyfix_rate:.1} tiles/s, {skyfix_mpx:.1} source Mpx/s, peak RSS {rss:.0} MiB");

    // gdal2tiles.py --xyz at the same zoom: 256 px tiles straight from the mosaic.
    let out = dir.path().join("xyz");
    let procs = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(2);
    let (g_secs, g_rss) = timed(Command::new("gdal2tiles.py").args([
        "--xyz",
        "-q",
        "-z",
        &ZOOM.to_string(),
        "-w",
        "none",
        "--processes",
        &procs.to_string(),
        &m,
        out.to_str().unwrap(),
    ]));
    let g_tiles = walk_count(&out);
    let g_rate = g_tiles as f64 / g_secs;
    let g_mpx = g_tiles as f64 * 65536.0 / g_secs / 1e6;
    println!("gdal2tiles.py --xyz -z {ZOOM} --processes {procs}: {g_tiles} tiles in {g_secs:.1} s = {g_rate:.1} tiles/s, {g_mpx:.1} source Mpx/s (peak RSS of its main process {g_rss:.0} MiB)");

    // Export: the z16-20 pyramid, skyfix export xyz / mbtiles vs gdal2tiles.py -z 16-20.
    let (gp_secs, _) = timed(Command::new("gdal2tiles.py").args([
        "--xyz",
        "-q",
        "-z",
        "16-20",
        "-w",
        "none",
        "--processes",
        &procs.to_string(),
        &m,
        dir.path().join("g2t_pyramid").to_str().unwrap(),
    ]));
    let gp_tiles = walk_count(&dir.path().join("g2t_pyramid"));
    for fmt in ["xyz", "mbtiles"] {
        let out = dir.path().join(format!("export.{fmt}"));
        let (e_secs, e_rss) = timed(Command::new(env!("CARGO_BIN_EXE_skyfix")).args([
            "export",
            "--db",
            db.to_str().unwrap(),
            "--bbox=-180,-85,180,85",
            "--format",
            fmt,
            "--zoom",
            "16-20",
            "-o",
            out.to_str().unwrap(),
            "--quiet",
        ]));
        let e_tiles = if fmt == "xyz" {
            walk_count(&out)
        } else {
            rusqlite::Connection::open(&out)
                .unwrap()
                .query_row("SELECT count(*) FROM tiles", [], |r| r.get::<_, i64>(0))
                .unwrap() as usize
        };
        println!(
            "skyfix export --format {fmt} --zoom 16-20: {e_tiles} tiles in {e_secs:.1} s = {:.1} tiles/s, peak RSS {e_rss:.0} MiB; gdal2tiles.py -z 16-20: {gp_tiles} tiles in {gp_secs:.1} s = {:.1} tiles/s; ratio {:.2}x",
            e_tiles as f64 / e_secs,
            gp_tiles as f64 / gp_secs,
            (e_tiles as f64 / e_secs) / (gp_tiles as f64 / gp_secs)
        );
    }

    // gdalwarp, one crop per tile, for a sample of skyfix's own squares.
    let mut st = conn
        .prepare("SELECT lat, lon, width_m FROM tiles ORDER BY id LIMIT 60")
        .unwrap();
    let squares: Vec<(f64, f64, f64)> = st
        .query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))
        .unwrap()
        .map(|r| r.unwrap())
        .collect();
    let t0 = Instant::now();
    for (i, (lat, lon, w)) in squares.iter().enumerate() {
        let (x, y) = skyfix::geo::to_mercator(*lat, *lon);
        let half = w / lat.to_radians().cos() / 2.0;
        let dst = dir.path().join(format!("crop{i}.tif"));
        let st = Command::new("gdalwarp")
            .args(["-q", "-t_srs", "EPSG:3857", "-te"])
            .args(
                [x - half, y - half, x + half, y + half]
                    .iter()
                    .map(|v| v.to_string()),
            )
            .args([
                "-ts",
                "256",
                "256",
                "-r",
                "cubic",
                &m,
                dst.to_str().unwrap(),
            ])
            .status()
            .unwrap();
        assert!(st.success());
    }
    let w_rate = squares.len() as f64 / t0.elapsed().as_secs_f64();
    println!("gdalwarp crops (one process per tile, sequential): {w_rate:.1} tiles/s");
    println!(
        "ratio: skyfix / gdal2tiles = {:.2}x tiles/s, {:.2}x source Mpx/s; skyfix / gdalwarp crops = {:.1}x tiles/s",
        skyfix_rate / g_rate,
        skyfix_mpx / g_mpx,
        skyfix_rate / w_rate
    );
}

fn walk_count(p: &Path) -> usize {
    let mut n = 0;
    if let Ok(rd) = std::fs::read_dir(p) {
        for e in rd.flatten() {
            let path = e.path();
            if path.is_dir() {
                n += walk_count(&path);
            } else if path.extension().is_some_and(|x| x == "png") {
                n += 1;
            }
        }
    }
    n
}
