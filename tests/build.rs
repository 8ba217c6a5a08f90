//! `skyfix build`, `info`, `tiles`, `tile` on the real mosaics of `../shared/data`.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use gdal::spatial_ref::{AxisMappingStrategy, CoordTransform, SpatialRef};
use gdal::Dataset;
use serde_json::Value;

use crate::util::{self, correlation, Env};

fn naip_args(db: &str, extra: &[&'static str]) -> Vec<String> {
    let mut v: Vec<String> = [
        "build",
        "--db",
        db,
        "--mosaic",
        &format!("{}@2009", util::naip(2009)),
        "--mosaic",
        &format!("{}@2020", util::naip(2020)),
        "--zoom",
        "15",
        "--tile-px",
        "256",
        "--out-px",
        "128",
        "--quiet",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    v.extend(extra.iter().map(|s| s.to_string()));
    v
}

fn run_args(env: &Env, args: &[String]) -> String {
    let a: Vec<&str> = args.iter().map(|s| s.as_str()).collect();
    env.ok(&a)
}

/// Everything that identifies a tile, and a digest of its image.
fn tile_set(db: &std::path::Path) -> TileSet {
    let c = rusqlite::Connection::open_with_flags(db, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)
        .unwrap();
    let mut st = c
        .prepare(
            "SELECT e.label, t.scale, t.row, t.col, t.lat, t.lon, t.image
             FROM tiles t JOIN epochs e ON e.id = t.epoch_id",
        )
        .unwrap();
    st.query_map([], |r| {
        let img: Vec<u8> = r.get(6)?;
        let mut h: u64 = 0xcbf29ce484222325;
        for b in img {
            h = (h ^ b as u64).wrapping_mul(0x100000001b3);
        }
        Ok((
            (
                r.get::<_, String>(0)?,
                r.get::<_, f64>(1)?.to_bits(),
                r.get(2)?,
                r.get(3)?,
            ),
            (r.get(4)?, r.get(5)?, h),
        ))
    })
    .unwrap()
    .map(|r| r.unwrap())
    .collect()
}

type TileSet = BTreeMap<(String, u64, i64, i64), (f64, f64, u64)>;

/// Asserts two tile sets are equal, reporting the first difference instead of both sets.
fn same_tiles(a: &TileSet, b: &TileSet, what: &str) {
    if a == b {
        return;
    }
    let first = a
        .iter()
        .find(|(k, v)| b.get(*k) != Some(*v))
        .map(|(k, v)| format!("{k:?}: {v:?} vs {:?}", b.get(k)))
        .or_else(|| {
            b.keys()
                .find(|k| !a.contains_key(*k))
                .map(|k| format!("{k:?} missing"))
        });
    panic!(
        "{what}: {} vs {} tiles, first difference {first:?}",
        a.len(),
        b.len()
    );
}

fn integrity_ok(db: &std::path::Path) {
    let c = rusqlite::Connection::open(db).unwrap();
    let s: String = c
        .query_row("PRAGMA integrity_check", [], |r| r.get(0))
        .unwrap();
    assert_eq!(s, "ok");
    let (t, r): (i64, i64) = c
        .query_row(
            "SELECT (SELECT count(*) FROM tiles), (SELECT count(*) FROM tiles_rtree)",
            [],
            |r| Ok((r.get(0)?, r.get(1)?)),
        )
        .unwrap();
    assert_eq!(t, r, "every tile has its R*Tree entry");
}

#[test]
fn naip_two_epochs_grid_and_inspection() {
    let env = Env::new();
    let db = env.path("nd.sqlite");
    let dbs = db.to_str().unwrap();
    let out = run_args(
        &env,
        &naip_args(dbs, &["--spacing-m", "400", "--scales", "0.75,1", "--json"]),
    );
    let report: Value = serde_json::from_str(out.trim()).unwrap();
    assert!(report["written"].as_u64().unwrap() > 100);
    assert_eq!(report["per_scale"].as_array().unwrap().len(), 4);

    let info: Value =
        serde_json::from_str(env.ok(&["info", "--db", dbs, "--json"]).trim()).unwrap();
    assert_eq!(info["zoom"], 15);
    assert_eq!(info["tiles"], report["written"]);
    let epochs: Vec<&str> = info["epochs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["epoch"].as_str().unwrap())
        .collect();
    assert_eq!(epochs, ["2009", "2020"]);
    assert_eq!(info["scales"], serde_json::json!([0.75, 1.0]));
    let bb = &info["footprint_bbox"];
    assert!(bb["min_lat"].as_f64().unwrap() > 46.9 && bb["max_lat"].as_f64().unwrap() < 47.1);

    let tiles = env.json_lines(&["tiles", "--db", dbs, "--json"]);
    assert_eq!(tiles.len() as u64, report["written"].as_u64().unwrap());
    for t in &tiles {
        for f in ["id", "epoch", "scale", "lat", "lon", "width_m", "px"] {
            assert!(!t[f].is_null(), "field {f} missing in {t}");
        }
        assert_eq!(t["px"], 128);
        // width_m = tile_px * scale * 156543.03392804097 * cos(lat) / 2^15
        let lat = t["lat"].as_f64().unwrap();
        let w = 256.0 * t["scale"].as_f64().unwrap() * 156543.03392804097 * lat.to_radians().cos()
            / 32768.0;
        assert!((t["width_m"].as_f64().unwrap() - w).abs() < 1e-6);
    }
    // Centres: grid neighbours are exactly 400 true metres apart, along the row (east) and
    // between rows (north), measured with GeographicLib geodesics.
    let by_key: BTreeMap<(String, i64, i64), (f64, f64)> = tiles
        .iter()
        .filter(|t| t["scale"] == 1.0)
        .map(|t| {
            (
                (
                    t["epoch"].as_str().unwrap().to_string(),
                    t["row"].as_i64().unwrap(),
                    t["col"].as_i64().unwrap(),
                ),
                (t["lat"].as_f64().unwrap(), t["lon"].as_f64().unwrap()),
            )
        })
        .collect();
    let mut checked = 0;
    for ((e, r, c), (lat, lon)) in &by_key {
        if let Some((lat2, lon2)) = by_key.get(&(e.clone(), *r, c + 1)) {
            let d = skyfix::geo::distance_m(*lat, *lon, *lat2, *lon2);
            assert!((d - 400.0).abs() < 0.01, "east neighbour {d} m");
            assert!((lat - lat2).abs() < 1e-12);
            checked += 1;
        }
        if let Some((lat2, _)) = by_key.get(&(e.clone(), r + 1, *c)) {
            let d = skyfix::geo::distance_m(*lat, *lon, *lat2, *lon);
            assert!((d - 400.0).abs() < 0.01, "north neighbour {d} m");
        }
    }
    assert!(checked > 20);
    // Both epochs share the same centres.
    for ((e, r, c), p) in &by_key {
        if e == "2009" {
            if let Some(q) = by_key.get(&("2020".to_string(), *r, *c)) {
                assert_eq!(p, q);
            }
        }
    }
    // A tile's image comes out as a PNG of the stored size.
    let id = tiles[3]["id"].as_i64().unwrap().to_string();
    let png = env.path("t.png");
    env.ok(&[
        "tile",
        "--db",
        dbs,
        "--id",
        &id,
        "-o",
        png.to_str().unwrap(),
    ]);
    let img = image::open(&png).unwrap();
    assert_eq!((img.width(), img.height()), (128, 128));
    integrity_ok(&db);
}

/// Mercator bounds of a tile computed here with GDAL's own EPSG:4326 -> EPSG:3857.
fn gdal_bounds(lat: f64, lon: f64, width_m: f64) -> [f64; 4] {
    let mut a = SpatialRef::from_epsg(4326).unwrap();
    a.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
    let b = SpatialRef::from_epsg(3857).unwrap();
    let t = CoordTransform::new(&a, &b).unwrap();
    let (mut x, mut y) = ([lon], [lat]);
    t.transform_coords(&mut x, &mut y, &mut []).unwrap();
    // Mercator metres are ground metres / cos(lat).
    let half = width_m / lat.to_radians().cos() / 2.0;
    [x[0] - half, y[0] - half, x[0] + half, y[0] + half]
}

/// Reads bands 1..=3 of a raster as interleaved RGB.
fn read_rgb(path: &std::path::Path) -> Vec<u8> {
    let ds = Dataset::open(path).unwrap();
    let (w, h) = ds.raster_size();
    let bands: Vec<Vec<u8>> = (1..=3)
        .map(|i| {
            ds.rasterband(i)
                .unwrap()
                .read_as::<u8>((0, 0), (w, h), (w, h), None)
                .unwrap()
                .data()
                .to_vec()
        })
        .collect();
    (0..w * h)
        .flat_map(|i| [bands[0][i], bands[1][i], bands[2][i]])
        .collect()
}

/// Each checked tile correlates highly with `gdalwarp` run by hand on the same square.
fn assert_matches_gdalwarp(env: &Env, db: &str, mosaic: &str, picks: &[usize]) {
    let tiles = env.json_lines(&["tiles", "--db", db, "--json"]);
    assert!(!tiles.is_empty());
    for &i in picks {
        let t = &tiles[i % tiles.len()];
        let (lat, lon) = (t["lat"].as_f64().unwrap(), t["lon"].as_f64().unwrap());
        let b = gdal_bounds(lat, lon, t["width_m"].as_f64().unwrap());
        let px = t["px"].as_u64().unwrap().to_string();
        let ours = env.path("ours.png");
        let theirs = env.path("theirs.tif");
        let _ = std::fs::remove_file(&theirs);
        env.ok(&[
            "tile",
            "--db",
            db,
            "--id",
            &t["id"].to_string(),
            "-o",
            ours.to_str().unwrap(),
        ]);
        let st = std::process::Command::new("gdalwarp")
            .args(["-q", "-t_srs", "EPSG:3857", "-te"])
            .args(b.iter().map(|v| format!("{v:.6}")))
            .args([
                "-ts",
                &px,
                &px,
                "-r",
                "cubic",
                mosaic,
                theirs.to_str().unwrap(),
            ])
            .status()
            .expect("gdalwarp runs");
        assert!(st.success());
        let a = image::open(&ours).unwrap().to_rgb8().into_raw();
        let g = read_rgb(&theirs);
        let r = correlation(&a, &g);
        assert!(r > 0.98, "tile {} vs gdalwarp: correlation {r}", t["id"]);
    }
}

#[test]
fn tiles_match_gdalwarp_crops() {
    let env = Env::new();
    let db = env.path("nd.sqlite");
    let dbs = db.to_str().unwrap();
    env.ok(&[
        "build",
        "--db",
        dbs,
        "--mosaic",
        &format!("{}@2020", util::naip(2020)),
        "--zoom",
        "15",
        "--tile-px",
        "256",
        "--spacing-m",
        "600",
        "--scales",
        "0.75,1.25",
        "--quiet",
    ]);
    assert_matches_gdalwarp(&env, dbs, &util::naip(2020), &[0, 7, 19, 33, 51]);

    // The Brighton orthophoto: UTM, an RGBA footprint with white collars.
    let db2 = env.path("bb.sqlite");
    let dbs2 = db2.to_str().unwrap();
    let out = env.ok(&[
        "build",
        "--db",
        dbs2,
        "--mosaic",
        &format!("{}@2016", util::brighton_ortho()),
        "--zoom",
        "20",
        "--tile-px",
        "256",
        "--spacing-m",
        "10",
        "--scales",
        "1",
        "--fill-rgb",
        "255,255,255",
        "--json",
    ]);
    let rep: Value = serde_json::from_str(out.trim()).unwrap();
    assert!(rep["written"].as_u64().unwrap() > 30, "{rep}");
    // The rotated footprint leaves cells at the edges with too much white/alpha: skipped.
    assert!(rep["skipped"].as_u64().unwrap() > 10, "{rep}");
    for t in env.json_lines(&["tiles", "--db", dbs2, "--json"]) {
        assert!(t["nodata"].as_f64().unwrap() <= 0.3);
    }
    assert_matches_gdalwarp(&env, dbs2, &util::brighton_ortho(), &[0, 5, 11, 17, 23]);
}

#[test]
fn rerun_adds_nothing_and_new_epoch_adds_only_itself() {
    let env = Env::new();
    let db = env.path("g.sqlite");
    let dbs = db.to_str().unwrap();
    let base = [
        "build",
        "--db",
        dbs,
        "--zoom",
        "15",
        "--tile-px",
        "256",
        "--out-px",
        "64",
        "--spacing-m",
        "500",
        "--quiet",
        "--json",
        "--mosaic",
    ];
    let with = |m: String| -> Value {
        let mut a: Vec<String> = base.iter().map(|s| s.to_string()).collect();
        a.push(m);
        serde_json::from_str(run_args(&env, &a).trim()).unwrap()
    };
    let first = with(format!("{}@2009", util::naip(2009)));
    let n2009 = first["written"].as_u64().unwrap();
    assert!(n2009 > 0);
    let before = tile_set(&db);
    let again = with(format!("{}@2009", util::naip(2009)));
    assert_eq!(again["written"], 0);
    assert_eq!(again["skipped"], 0);
    assert_eq!(
        again["existing"].as_u64().unwrap(),
        n2009 + first["skipped"].as_u64().unwrap()
    );
    same_tiles(&tile_set(&db), &before, "rerun");

    let add = with(format!("{}@2020", util::naip(2020)));
    assert!(add["per_scale"]
        .as_array()
        .unwrap()
        .iter()
        .all(|r| r["epoch"] == "2020" && r["existing"] == 0));
    let after = tile_set(&db);
    let old: BTreeMap<_, _> = after
        .iter()
        .filter(|(k, _)| k.0 == "2009")
        .map(|(k, v)| (k.clone(), *v))
        .collect();
    same_tiles(&old, &before, "2009 tiles untouched");
    assert_eq!(after.len() as u64, n2009 + add["written"].as_u64().unwrap());

    // Parameters that disagree with the gallery are refused, the DB unchanged.
    let state = util::db_state(&db);
    let out = env.fails(&[
        "build",
        "--db",
        dbs,
        "--zoom",
        "16",
        "--mosaic",
        &format!("{}@2020", util::naip(2020)),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--zoom 15") && err.contains(dbs), "{err}");
    assert_eq!(util::db_state(&db), state);
}

#[test]
fn killed_build_resumes_to_the_same_tiles() {
    let env = Env::new();
    let reference = env.path("ref.sqlite");
    let resumed = env.path("resumed.sqlite");
    let extra = ["--spacing-m", "150", "--scales", "1", "--batch", "8"];
    run_args(&env, &naip_args(reference.to_str().unwrap(), &extra));
    let expect = tile_set(&reference);
    assert!(expect.len() > 500);

    let args = naip_args(resumed.to_str().unwrap(), &extra);
    let mut kills = 0;
    for round in 0..3 {
        let mut child = env
            .cmd(&args.iter().map(|s| s.as_str()).collect::<Vec<_>>())
            .spawn()
            .unwrap();
        let goal = 100 * (round + 1);
        let t0 = Instant::now();
        loop {
            std::thread::sleep(Duration::from_millis(20));
            if let Some(st) = child.try_wait().unwrap() {
                assert!(st.success());
                break;
            }
            let n: i64 = rusqlite::Connection::open_with_flags(
                &resumed,
                rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY,
            )
            .and_then(|c| c.query_row("SELECT count(*) FROM tiles", [], |r| r.get(0)))
            .unwrap_or(0);
            if n >= goal as i64 || t0.elapsed() > Duration::from_secs(120) {
                child.kill().unwrap(); // SIGKILL
                child.wait().unwrap();
                kills += 1;
                break;
            }
        }
    }
    assert!(kills >= 1, "the build was never interrupted");
    let partial = tile_set(&resumed);
    assert!(partial.len() < expect.len(), "killed before the end");
    let out = run_args(&env, &{
        let mut a = args.clone();
        a.push("--json".into());
        a
    });
    let rep: Value = serde_json::from_str(out.trim()).unwrap();
    assert!(rep["existing"].as_u64().unwrap() > 0);
    same_tiles(&tile_set(&resumed), &expect, "resumed build");
    integrity_ok(&resumed);
}

/// Ctrl-C during a build: it stops at the next batch boundary with exit code 130 and one
/// `error:` line, what it committed is intact, and a rerun completes to exactly the tiles
/// of an uninterrupted build. The same for `embed`, whose committed vectors stay.
#[test]
fn ctrl_c_stops_build_and_embed_cleanly_and_both_resume() {
    let env = Env::new();
    let reference = env.path("ref.sqlite");
    let db = env.path("g.sqlite");
    let extra = ["--spacing-m", "200", "--scales", "1", "--batch", "8"];
    run_args(&env, &naip_args(reference.to_str().unwrap(), &extra));
    let args = naip_args(db.to_str().unwrap(), &extra);
    let mut child = env
        .cmd(&args.iter().map(|s| s.as_str()).collect::<Vec<_>>())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    assert!(
        util::wait_until(&mut child, || util::count_rows(&db, "tiles") >= 40),
        "the build ended before it could be interrupted"
    );
    util::ctrl_c(&child);
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(130));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(
        err.lines().filter(|l| l.starts_with("error:")).count(),
        1,
        "{err}"
    );
    assert!(
        err.contains("interrupted: ") && err.contains("cells kept; run the same command to resume"),
        "{err}"
    );
    integrity_ok(&db);
    let partial = tile_set(&db);
    assert!(!partial.is_empty() && partial.len() < tile_set(&reference).len());
    run_args(&env, &args);
    same_tiles(
        &tile_set(&db),
        &tile_set(&reference),
        "resumed after Ctrl-C",
    );

    // Embedding, on a gallery of a few dozen tiles.
    let small = env.path("small.sqlite");
    let dbs = small.to_str().unwrap();
    env.ok(&[
        "build",
        "--db",
        dbs,
        "--mosaic",
        &format!("{}@2020", util::naip(2020)),
        "--zoom",
        "15",
        "--tile-px",
        "256",
        "--out-px",
        "64",
        "--spacing-m",
        "500",
        "--scales",
        "1",
        "--quiet",
    ]);
    let mut child = env
        .cmd(&["embed", "--db", dbs, "--batch", "2"])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    assert!(
        util::wait_until(&mut child, || util::count_rows(&small, "embeddings") >= 2),
        "embed ended before it could be interrupted"
    );
    util::ctrl_c(&child);
    let out = child.wait_with_output().unwrap();
    assert_eq!(
        out.status.code(),
        Some(130),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let kept = util::count_rows(&small, "embeddings");
    let total = util::count_rows(&small, "tiles");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(&format!(
            "interrupted: {kept} of {total} tiles to embed kept"
        )),
        "{err}"
    );
    assert!(
        kept >= 2 && kept % 2 == 0 && kept < total,
        "whole batches only: {kept}"
    );
    let rep: Value =
        serde_json::from_str(env.ok(&["embed", "--db", dbs, "--json"]).trim()).unwrap();
    assert_eq!(rep["existing"].as_i64().unwrap(), kept);
    assert_eq!(util::count_rows(&small, "embeddings"), total);
}

/// The epochs of `info --json`, by label.
fn info_epochs(env: &Env, db: &str) -> BTreeMap<String, Value> {
    let info = &env.json_lines(&["info", "--db", db, "--json"])[0];
    info["epochs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| (e["epoch"].as_str().unwrap().to_string(), e.clone()))
        .collect()
}

/// `--map-accuracy-m`: `M` for every epoch of the build, `EPOCH=M` for one (it wins), kept
/// by a later build without the flag and replaced by one with it; `info` shows it.
#[test]
fn map_accuracy_is_recorded_per_epoch() {
    let env = Env::new();
    let db = env.path("g.sqlite");
    let dbs = db.to_str().unwrap();
    let (m2009, m2020) = (
        format!("{}@2009", util::naip(2009)),
        format!("{}@2020", util::naip(2020)),
    );
    let build = |extra: &[&str]| {
        let mut a = vec!["build", "--db", dbs];
        a.extend(util::SMALL_NAIP);
        a.extend(extra);
        env.ok(&a);
    };
    build(&[
        "--mosaic",
        &m2009,
        "--mosaic",
        &m2020,
        "--map-accuracy-m",
        "6",
        "--map-accuracy-m",
        "2009=3",
    ]);
    let ce95 = skyfix::store::CE95_PER_SIGMA;
    let e = info_epochs(&env, dbs);
    assert_eq!(e["2009"]["map_accuracy_m"], 3.0, "{}", e["2009"]);
    assert_eq!(e["2020"]["map_accuracy_m"], 6.0, "{}", e["2020"]);
    let sigma = |e: &Value| e["map_sigma_m"].as_f64().unwrap();
    assert!((sigma(&e["2009"]) - 3.0 / ce95).abs() < 1e-12);
    assert!((sigma(&e["2020"]) - 6.0 / ce95).abs() < 1e-12);
    let text = env.ok(&["info", "--db", dbs]);
    assert!(text.contains("  map accuracy 3 m (95%)"), "{text}");
    assert!(text.contains("  map accuracy 6 m (95%)"), "{text}");

    // A build without the flag keeps what is stored; one with it replaces its epoch's only.
    build(&["--mosaic", &m2020]);
    assert_eq!(info_epochs(&env, dbs)["2020"]["map_accuracy_m"], 6.0);
    build(&["--mosaic", &m2020, "--map-accuracy-m", "2020=4.5"]);
    let e = info_epochs(&env, dbs);
    assert_eq!(e["2020"]["map_accuracy_m"], 4.5);
    assert_eq!(e["2009"]["map_accuracy_m"], 3.0);

    // Bad values: exit code 2, one error line naming the flag, the gallery byte-identical.
    let state = util::db_state(&db);
    for (v, needle) in [
        ("-1", "map-accuracy-m '-1'"),
        ("nan", "map-accuracy-m 'NaN'"),
        ("0", "map-accuracy-m '0'"),
        ("inf", "map-accuracy-m 'inf'"),
        ("10001", "map-accuracy-m '10001'"),
        ("2020=-3", "map-accuracy-m '-3'"),
        ("2011=5", "epoch 2011 is not built by this run"),
        ("six", "map-accuracy-m 'six'"),
        ("=5", "map-accuracy-m '=5'"),
    ] {
        let mut a = vec!["build", "--db", dbs];
        a.extend(util::SMALL_NAIP);
        a.extend(["--mosaic", &m2020, "--map-accuracy-m", v]);
        let out = env.fails(&a);
        let err = String::from_utf8_lossy(&out.stderr);
        let lines: Vec<&str> = err.lines().collect();
        assert_eq!(out.status.code(), Some(2), "{v}: {err}");
        assert_eq!(lines.len(), 1, "{v}: {err}");
        assert!(
            lines[0].starts_with("error: ") && lines[0].contains(needle),
            "{v}: {err}"
        );
        assert_eq!(util::db_state(&db), state, "{v}: the gallery changed");
    }
}

/// A gallery made before map accuracies were recorded (the schema-2 fixture) reads as not
/// stated, the default assumed.
#[test]
fn an_old_gallery_states_no_map_accuracy() {
    let env = Env::new();
    let db = env.path("old.sqlite");
    rusqlite::Connection::open(&db)
        .unwrap()
        .execute_batch(include_str!("../fixtures/gallery_v2.sql"))
        .unwrap();
    let dbs = db.to_str().unwrap();
    let e = &info_epochs(&env, dbs)["2016"];
    assert!(e["map_accuracy_m"].is_null(), "{e}");
    let want = skyfix::store::DEFAULT_MAP_ACCURACY_M / skyfix::store::CE95_PER_SIGMA;
    assert!(
        (e["map_sigma_m"].as_f64().unwrap() - want).abs() < 1e-12,
        "{e}"
    );
    let text = env.ok(&["info", "--db", dbs]);
    assert!(
        text.contains("  map accuracy not stated (15 m assumed)"),
        "{text}"
    );
}

/// `--dry-run` writes nothing and prints the plan; `--zoom auto` (the default) picks the zoom
/// that keeps a 5 m NAIP scene's detail (15), where zoom 20 is warned about (49x upsampling).
#[test]
fn dry_run_plans_and_the_auto_zoom_fits_the_mosaic() {
    let env = Env::new();
    let db = env.path("g.sqlite");
    let dbs = db.to_str().unwrap();
    let m = format!("{}@2009", util::naip(2009));
    let plan = |extra: &[&str]| {
        let mut a = vec!["build", "--db", dbs, "--mosaic", &m, "--spacing-m", "100"];
        a.extend(extra);
        a.extend(["--dry-run", "--json"]);
        let out = env.cmd(&a).output().unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: Value = serde_json::from_slice(&out.stdout).unwrap();
        (v, String::from_utf8_lossy(&out.stderr).into_owned())
    };
    let (v, err) = plan(&["--zoom", "20"]);
    assert_eq!(v["zoom"], 20);
    assert!(
        err.contains("upsampling") && err.contains("--zoom 15"),
        "{err}"
    );
    // auto is the default, and its spelling.
    for extra in [&["--scales", "1"][..], &["--zoom", "auto", "--scales", "1"]] {
        let (a, err) = plan(extra);
        assert!(!err.contains("warning"), "{err}");
        assert_eq!(
            (a["zoom"].as_u64(), a["zoom_auto"].as_bool()),
            (Some(15), Some(true))
        );
        assert_eq!(a["tile_px"], 256);
    }
    let (a, _) = plan(&["--scales", "1"]);
    assert!(a["upsampling"].as_f64().unwrap() < 2.0);
    let cells: u64 = a["epochs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["cells"].as_u64().unwrap())
        .sum();
    assert_eq!(v["tiles"].as_u64(), Some(3 * cells));
    assert_eq!(a["tiles"].as_u64(), Some(cells));
    assert!(a["disk_bytes"].as_u64().unwrap() > 0 && a["seconds"].as_f64().unwrap() > 0.0);
    assert!(!db.exists(), "a dry run writes nothing");
}
