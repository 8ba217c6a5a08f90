//! `skyfix export`: GDAL itself opens the MBTiles and GeoPackage and decodes the same
//! pixels; the XYZ tile set equals `gdal2tiles.py --xyz`'s; the flight gallery localizes like
//! the region gallery; bad input leaves nothing behind.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

use crate::util::{self, Env};

/// The whole world: the export covers what the mosaics cover.
const WORLD: &str = "--bbox=-180,-85,180,85";

/// The output of a tool that must succeed.
fn succeeds(cmd: &mut Command) -> std::process::Output {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{cmd:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn gdalinfo(p: &Path) -> Value {
    let out = succeeds(Command::new("gdalinfo").arg("-json").arg(p));
    assert!(
        !String::from_utf8_lossy(&out.stderr).contains("Warning"),
        "GDAL warns: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

/// Every `z/x/y.png` under an XYZ folder.
fn xyz_set(dir: &Path) -> BTreeSet<(u8, u32, u32)> {
    let mut s = BTreeSet::new();
    // gdal2tiles also writes viewers (openlayers.html...) beside the zoom folders.
    for z in std::fs::read_dir(dir).unwrap().flatten() {
        let Ok(zn) = z.file_name().to_string_lossy().parse::<u8>() else {
            continue;
        };
        for x in std::fs::read_dir(z.path()).unwrap().flatten() {
            let xn: u32 = x.file_name().to_string_lossy().parse().unwrap();
            for y in std::fs::read_dir(x.path()).unwrap().flatten() {
                let name = y.file_name().to_string_lossy().into_owned();
                let yn: u32 = name.strip_suffix(".png").unwrap().parse().unwrap();
                s.insert((zn, xn, yn));
            }
        }
    }
    s
}

/// A tile at `z` whose eight neighbours all exist (so GDAL draws it whole).
fn interior(set: &BTreeSet<(u8, u32, u32)>, z: u8) -> (u32, u32) {
    set.iter()
        .filter(|t| t.0 == z)
        .map(|t| (t.1, t.2))
        .find(|&(x, y)| {
            (-1i64..=1).all(|dx| {
                (-1i64..=1)
                    .all(|dy| set.contains(&(z, (x as i64 + dx) as u32, (y as i64 + dy) as u32)))
            })
        })
        .expect("an interior tile")
}

fn rgba(bytes: &[u8]) -> image::RgbaImage {
    image::load_from_memory(bytes).unwrap().to_rgba8()
}

/// GDAL's own reading of the 256 px window of tile (z, x, y) of a raster it opened.
fn gdal_window(env: &Env, file: &Path, info: &Value, z: u8, x: u32, y: u32) -> image::RgbaImage {
    let gt: Vec<f64> = info["geoTransform"]
        .as_array()
        .unwrap()
        .iter()
        .map(f)
        .collect();
    let b = skyfix::geo::tile_bounds(z, x, y);
    let xoff = ((b[0] - gt[0]) / gt[1]).round();
    let yoff = ((gt[3] - b[3]) / -gt[5]).round();
    let out = env.path("window.png");
    let st = Command::new("gdal_translate")
        .args(["-q", "-of", "PNG", "-srcwin"])
        .args([xoff, yoff, 256.0, 256.0].map(|v| v.to_string()))
        .arg(file)
        .arg(&out)
        .status()
        .unwrap();
    assert!(st.success());
    image::open(&out).unwrap().to_rgba8()
}

#[test]
fn mbtiles_and_geopackage_open_in_gdal() {
    let env = Env::new();
    let db = util::brighton_gallery().display().to_string();
    let r = &env.json_lines(&[
        "export",
        "--db",
        &db,
        WORLD,
        "--format",
        "mbtiles",
        "--zoom",
        "16-20",
        "-o",
        "b.mbtiles",
        "--json",
    ])[0];
    assert_eq!(r["tiles"], 42, "{r}");
    let bounds: Vec<f64> = r["bounds"].as_array().unwrap().iter().map(f).collect();
    // GDAL reads the MBTiles: size and corners from the bounds at zoom 20.
    let mb = env.path("b.mbtiles");
    let info = gdalinfo(&mb);
    assert_eq!(info["driverShortName"], "MBTiles");
    assert_eq!(info["bands"].as_array().unwrap().len(), 4, "RGBA");
    let res = skyfix::geo::mercator_res(20);
    let (x0, y0) = skyfix::geo::to_mercator(bounds[1], bounds[0]);
    let (x1, y1) = skyfix::geo::to_mercator(bounds[3], bounds[2]);
    let size: Vec<f64> = info["size"].as_array().unwrap().iter().map(f).collect();
    assert!((size[0] - (x1 - x0) / res).abs() <= 1.5, "{size:?}");
    assert!((size[1] - (y1 - y0) / res).abs() <= 1.5, "{size:?}");
    let ul: Vec<f64> = info["cornerCoordinates"]["upperLeft"]
        .as_array()
        .unwrap()
        .iter()
        .map(f)
        .collect();
    assert!(
        (ul[0] - x0).abs() <= res && (ul[1] - y1).abs() <= res,
        "{ul:?}"
    );
    assert!(info["bands"][0]["overviews"].as_array().unwrap().len() >= 3);
    // MBTiles 1.3 exactly: two tables and the index, TMS rows, the metadata keys.
    let conn = rusqlite::Connection::open(&mb).unwrap();
    let mut st = conn
        .prepare("SELECT type, name FROM sqlite_master ORDER BY name")
        .unwrap();
    let objects: Vec<(String, String)> = st
        .query_map([], |r| Ok((r.get(0)?, r.get(1)?)))
        .unwrap()
        .map(|r| r.unwrap())
        .collect();
    let names: Vec<&str> = objects.iter().map(|o| o.1.as_str()).collect();
    assert_eq!(names, ["metadata", "tile_index", "tiles"], "{objects:?}");
    let meta: std::collections::HashMap<String, String> = conn
        .prepare("SELECT name, value FROM metadata")
        .unwrap()
        .query_map([], |r| Ok((r.get(0)?, r.get(1)?)))
        .unwrap()
        .map(|r| r.unwrap())
        .collect();
    for k in ["name", "format", "bounds", "center", "minzoom", "maxzoom"] {
        assert!(meta.contains_key(k), "metadata {k}");
    }
    assert_eq!(meta["format"], "png");
    assert_eq!(
        (meta["minzoom"].as_str(), meta["maxzoom"].as_str()),
        ("16", "20")
    );
    // martin's agg_tiles_hash, recomputed independently (Python's sqlite3 and hashlib).
    let py = "import sqlite3,hashlib,sys\nh=hashlib.md5()\n\
        for z,x,y,d in sqlite3.connect(sys.argv[1]).execute('SELECT zoom_level,tile_column,\
        tile_row,tile_data FROM tiles ORDER BY zoom_level,tile_column,tile_row'):\n \
        h.update(b'%d%d%d'%(z,x,y)+d)\nprint(h.hexdigest().upper())";
    let out = succeeds(Command::new("python3").args(["-c", py]).arg(&mb));
    assert_eq!(
        meta["agg_tiles_hash"],
        String::from_utf8_lossy(&out.stdout).trim()
    );
    let mut set = BTreeSet::new();
    for row in conn
        .prepare("SELECT zoom_level, tile_column, tile_row FROM tiles")
        .unwrap()
        .query_map([], |r| {
            Ok((r.get::<_, u8>(0)?, r.get::<_, u32>(1)?, r.get::<_, u32>(2)?))
        })
        .unwrap()
    {
        let (z, x, tms) = row.unwrap();
        set.insert((z, x, (1u32 << z) - 1 - tms));
    }
    // A tile decoded by GDAL is ours, pixel for pixel.
    let (x, y) = interior(&set, 20);
    let ours: Vec<u8> = conn
        .query_row(
            "SELECT tile_data FROM tiles WHERE zoom_level = 20 AND tile_column = ?1 AND tile_row = ?2",
            [x, (1u32 << 20) - 1 - y],
            |r| r.get(0),
        )
        .unwrap();
    assert_eq!(gdal_window(&env, &mb, &info, 20, x, y), rgba(&ours));

    // The GeoPackage: the same tiles, GDAL reads it with the same georeferencing.
    let r = &env.json_lines(&[
        "export", "--db", &db, WORLD, "--format", "gpkg", "--zoom", "16-20", "-o", "b.gpkg",
        "--json",
    ])[0];
    assert_eq!(r["tiles"], 42);
    let gp = env.path("b.gpkg");
    let ginfo = gdalinfo(&gp);
    assert_eq!(ginfo["driverShortName"], "GPKG");
    assert_eq!(ginfo["size"], info["size"]);
    let g: Vec<f64> = ginfo["geoTransform"]
        .as_array()
        .unwrap()
        .iter()
        .map(f)
        .collect();
    let m: Vec<f64> = info["geoTransform"]
        .as_array()
        .unwrap()
        .iter()
        .map(f)
        .collect();
    for i in 0..6 {
        assert!((g[i] - m[i]).abs() < 1e-3, "geotransform {g:?} vs {m:?}");
    }
    let conn = rusqlite::Connection::open(&gp).unwrap();
    let app: i32 = conn
        .query_row("PRAGMA application_id", [], |r| r.get(0))
        .unwrap();
    assert_eq!(app, 0x47504B47);
    let ours: Vec<u8> = conn
        .query_row(
            "SELECT tile_data FROM b WHERE zoom_level = 20 AND tile_column = ?1 AND tile_row = ?2",
            [x, y],
            |r| r.get(0),
        )
        .unwrap();
    assert_eq!(gdal_window(&env, &gp, &ginfo, 20, x, y), rgba(&ours));
}

#[test]
fn xyz_tile_set_equals_gdal2tiles() {
    let env = Env::new();
    let db = util::brighton_gallery().display().to_string();
    env.ok(&[
        "export", "--db", &db, WORLD, "--format", "xyz", "--zoom", "15-20", "-o", "ours", "-q",
    ]);
    let st = Command::new("gdal2tiles.py")
        .args(["--xyz", "-z", "15-20", "--processes", "1", "-q"])
        .arg(util::brighton_ortho())
        .arg(env.path("g2t"))
        .status()
        .unwrap();
    assert!(st.success());
    let (ours, theirs) = (xyz_set(&env.path("ours")), xyz_set(&env.path("g2t")));
    assert_eq!(ours, theirs, "the same z/x/y");
    assert!(ours.len() > 40);
    // Pixels close to gdal2tiles' where both are opaque and textured. gdal2tiles reads each
    // base tile through a nearest-neighbour warped VRT at the source resolution and snaps
    // its window to that VRT's pixels (0.73 m here), so its tiles are shifted by up to
    // half a VRT pixel (2-4 px at zoom 20): compare unshifted from zoom 18 down, and up to
    // 4 px shifted above it.
    let mut worst = f64::INFINITY;
    for &(z, x, y) in &ours {
        let rel = format!("{z}/{x}/{y}.png");
        let a = image::open(env.path("ours").join(&rel)).unwrap().to_rgba8();
        let b = image::open(env.path("g2t").join(&rel)).unwrap().to_rgba8();
        let max_shift: i64 = if z <= 18 { 0 } else { 4 };
        let mut best: Option<f64> = None;
        for dx in -max_shift..=max_shift {
            for dy in -max_shift..=max_shift {
                let (mut pa, mut pb) = (Vec::new(), Vec::new());
                for yy in 4..252i64 {
                    for xx in 4..252i64 {
                        let p = a.get_pixel(xx as u32, yy as u32).0;
                        let q = b.get_pixel((xx + dx) as u32, (yy + dy) as u32).0;
                        if p[3] == 255 && q[3] == 255 {
                            pa.extend_from_slice(&p[..3]);
                            pb.extend_from_slice(&q[..3]);
                        }
                    }
                }
                let n = pa.len() as f64;
                let mean = pa.iter().map(|v| *v as f64).sum::<f64>() / n.max(1.0);
                let sd = (pa.iter().map(|v| (*v as f64 - mean).powi(2)).sum::<f64>() / n.max(1.0))
                    .sqrt();
                if pa.len() < 9000 || sd < 10.0 {
                    continue; // an edge tile, or the white collar: nothing to correlate
                }
                let c = util::correlation(&pa, &pb);
                best = Some(best.map_or(c, |b: f64| b.max(c)));
            }
        }
        if let Some(c) = best {
            worst = worst.min(c);
        }
    }
    eprintln!("xyz vs gdal2tiles: lowest best correlation {worst:.3}");
    assert!(worst > 0.8, "{worst}");
    // And a base tile is exactly what gdalwarp itself cuts for those bounds.
    let &(z, x, y) = ours.iter().rev().find(|t| t.0 == 20).unwrap();
    let b = skyfix::geo::tile_bounds(z, x, y);
    let st = Command::new("gdalwarp")
        .args([
            "-q",
            "-t_srs",
            "EPSG:3857",
            "-r",
            "cubic",
            "-ts",
            "256",
            "256",
            "-dstalpha",
            "-te",
        ])
        .args(b.map(|v| format!("{v:.9}")))
        .arg(util::brighton_ortho())
        .arg(env.path("warp.tif"))
        .status()
        .unwrap();
    assert!(st.success());
    let w = image::open(env.path("warp.tif")).unwrap().to_rgba8();
    let ours_img = image::open(env.path("ours").join(format!("{z}/{x}/{y}.png")))
        .unwrap()
        .to_rgba8();
    let (mut pa, mut pb) = (Vec::new(), Vec::new());
    for (p, q) in ours_img.pixels().zip(w.pixels()) {
        assert_eq!(p.0[3] == 255, q.0[3] >= 128, "same valid pixels");
        if p.0[3] == 255 {
            pa.extend_from_slice(&p.0[..3]);
            pb.extend_from_slice(&q.0[..3]);
        }
    }
    assert_eq!(pa, pb, "tile {z}/{x}/{y} equals gdalwarp's");
}

fn route_geojson(env: &Env, photos: &[(PathBuf, (f64, f64))]) -> PathBuf {
    let coords: Vec<String> = photos
        .iter()
        .map(|(_, (lat, lon))| format!("[{lon},{lat}]"))
        .collect();
    let p = env.path("route.geojson");
    std::fs::write(
        &p,
        format!(
            r#"{{"type":"FeatureCollection","features":[{{"type":"Feature","properties":{{}},"geometry":{{"type":"LineString","coordinates":[{}]}}}}]}}"#,
            coords.join(",")
        ),
    )
    .unwrap();
    p
}

#[test]
fn flight_gallery_localizes_like_the_region_gallery() {
    let env = Env::new();
    let full = util::brighton_gallery();
    let db = full.display().to_string();
    let photos = util::photos_in_footprint();
    let route = route_geojson(&env, &photos).display().to_string();
    let r = &env.json_lines(&[
        "export",
        "--db",
        &db,
        "--route",
        &route,
        "--buffer-m",
        "35",
        "--format",
        "gallery",
        "-o",
        "flight.sqlite",
        "--json",
    ])[0];
    let tiles = r["tiles"].as_u64().unwrap();
    assert_eq!(r["embeddings"].as_u64().unwrap(), tiles);
    let flight = env.path("flight.sqlite");
    assert_eq!(
        r["bytes"].as_u64().unwrap(),
        std::fs::metadata(&flight).unwrap().len()
    );
    let info = &env.json_lines(&["info", "--db", "flight.sqlite", "--json"])[0];
    assert_eq!(info["tiles"].as_u64().unwrap(), tiles);
    let full_tiles = env.json_lines(&["info", "--db", &db, "--json"])[0]["tiles"]
        .as_u64()
        .unwrap();
    assert!(tiles > 50 && tiles < full_tiles, "{tiles} of {full_tiles}");
    // Every tile centre within the buffer of the route, none beyond it (a few metres slack
    // for the buffer's polygon approximation).
    let pts: Vec<(f64, f64)> = photos.iter().map(|p| p.1).collect();
    let dist_to_route = |lat: f64, lon: f64| -> f64 {
        let (my, mx) = (
            skyfix::geo::metres_per_deg_lat(lat),
            skyfix::geo::metres_per_deg_lon(lat),
        );
        pts.windows(2)
            .map(|w| {
                let (ax, ay) = ((w[0].1 - lon) * mx, (w[0].0 - lat) * my);
                let (bx, by) = ((w[1].1 - lon) * mx, (w[1].0 - lat) * my);
                let (dx, dy) = (bx - ax, by - ay);
                let t = (-(ax * dx + ay * dy) / (dx * dx + dy * dy)).clamp(0.0, 1.0);
                ((ax + t * dx).powi(2) + (ay + t * dy).powi(2)).sqrt()
            })
            .fold(f64::INFINITY, f64::min)
    };
    let inside: BTreeSet<i64> = env
        .json_lines(&["tiles", "--db", "flight.sqlite", "--json"])
        .iter()
        .map(|t| {
            assert!(dist_to_route(f(&t["lat"]), f(&t["lon"])) <= 35.5);
            t["id"].as_i64().unwrap()
        })
        .collect();
    for t in env.json_lines(&["tiles", "--db", &db, "--json"]) {
        if !inside.contains(&t["id"].as_i64().unwrap()) {
            assert!(dist_to_route(f(&t["lat"]), f(&t["lon"])) >= 34.5);
        }
    }
    // On board: GPS-prior neighbour search within 30 m (inside the 35 m buffer) gives the
    // same fixes from the flight gallery as from the region gallery.
    let mut args = vec![
        "locate".to_string(),
        "--json".into(),
        "--radius-m".into(),
        "30".into(),
    ];
    args.extend(photos.iter().map(|p| p.0.display().to_string()));
    let run = |g: &str| {
        let mut a = args.clone();
        a.extend(["--db".to_string(), g.to_string()]);
        env.json_lines(&a.iter().map(|s| s.as_str()).collect::<Vec<_>>())
    };
    let (a, b) = (run(&db), run("flight.sqlite"));
    assert_eq!(a.len(), photos.len());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x["lat"], y["lat"]);
        assert_eq!(x["lon"], y["lon"]);
        assert_eq!(x["top"], y["top"]);
        assert_eq!(x["strategy"], "neighbor");
    }
    // A KML LineString of the same route selects the same tiles.
    let coords: Vec<String> = photos
        .iter()
        .map(|(_, (lat, lon))| format!("{lon},{lat},0"))
        .collect();
    std::fs::write(
        env.path("route.kml"),
        format!(
            r#"<?xml version="1.0" encoding="UTF-8"?><kml xmlns="http://www.opengis.net/kml/2.2"><Document><Placemark><name>flight</name><LineString><coordinates>{}</coordinates></LineString></Placemark></Document></kml>"#,
            coords.join(" ")
        ),
    )
    .unwrap();
    let k = &env.json_lines(&[
        "export",
        "--db",
        &db,
        "--route",
        "route.kml",
        "--buffer-m",
        "35",
        "--format",
        "gallery",
        "-o",
        "kml.sqlite",
        "--json",
    ])[0];
    assert_eq!(k["tiles"].as_u64().unwrap(), tiles);
    // Without --bbox or --route: the whole gallery, every tile.
    let whole = &env.json_lines(&[
        "export",
        "--db",
        &db,
        "--format",
        "gallery",
        "-o",
        "whole.sqlite",
        "--json",
    ])[0];
    assert_eq!(whole["tiles"].as_u64().unwrap(), full_tiles);
}

#[test]
fn export_bad_input_leaves_nothing_behind() {
    let env = Env::new();
    let db = util::brighton_gallery();
    let dbs = db.display().to_string();
    let err = |args: &[&str], want: &str| {
        let out = env.fails(args);
        let e = String::from_utf8_lossy(&out.stderr);
        assert!(
            e.lines().next().unwrap_or("").contains(want),
            "{args:?}: {e}"
        );
        out
    };
    err(
        &[
            "export",
            "--db",
            &dbs,
            "--bbox=10,10,11,11",
            "--format",
            "mbtiles",
            "-o",
            "a.mbtiles",
        ],
        "does not overlap the gallery",
    );
    std::fs::write(
        env.path("empty.geojson"),
        r#"{"type":"FeatureCollection","features":[]}"#,
    )
    .unwrap();
    err(
        &[
            "export",
            "--db",
            &dbs,
            "--route",
            "empty.geojson",
            "--format",
            "gpkg",
            "-o",
            "a.gpkg",
        ],
        "route is empty",
    );
    let out = err(
        &[
            "export", "--db", &dbs, WORLD, "--format", "tif", "-o", "a.tif",
        ],
        "invalid value 'tif'",
    );
    assert_eq!(out.status.code(), Some(2));
    std::fs::write(env.path("file"), b"x").unwrap();
    err(
        &[
            "export",
            "--db",
            &dbs,
            WORLD,
            "--format",
            "mbtiles",
            "-o",
            "file/a.mbtiles",
        ],
        "does not exist",
    );
    err(
        &[
            "export", "--db", &dbs, WORLD, "--format", "gallery", "-o", &dbs, "--force",
        ],
        "is the input --db",
    );
    // An existing OUT is kept unless --force.
    std::fs::write(env.path("keep.mbtiles"), b"mine").unwrap();
    err(
        &[
            "export",
            "--db",
            &dbs,
            WORLD,
            "--format",
            "mbtiles",
            "-o",
            "keep.mbtiles",
        ],
        "exists (use --force",
    );
    assert_eq!(std::fs::read(env.path("keep.mbtiles")).unwrap(), b"mine");
    env.ok(&[
        "export",
        "--db",
        &dbs,
        WORLD,
        "--format",
        "mbtiles",
        "--zoom",
        "20",
        "-o",
        "keep.mbtiles",
        "--force",
        "-q",
    ]);
    assert!(std::fs::metadata(env.path("keep.mbtiles")).unwrap().len() > 10_000);
    // A mosaic no longer at its path: map tiles say so; the gallery format still works.
    let moved = env.path("moved.sqlite");
    rusqlite::Connection::open(&db)
        .unwrap()
        .execute("VACUUM INTO ?1", [moved.display().to_string()])
        .unwrap();
    rusqlite::Connection::open(&moved)
        .unwrap()
        .execute("UPDATE mosaics SET path = '/nonexistent/ortho.tif'", [])
        .unwrap();
    let ms = moved.display().to_string();
    err(
        &["export", "--db", &ms, WORLD, "--format", "xyz", "-o", "x"],
        "/nonexistent/ortho.tif: is no longer at its path (epoch 2016)",
    );
    env.ok(&[
        "export", "--db", &ms, WORLD, "--format", "gallery", "-o", "g.sqlite", "-q",
    ]);
    // Without its mosaic, refinement matches against the stored tiles instead.
    let photo = util::brighton_photos()[7].display().to_string();
    let fix = &env.json_lines(&["locate", "--db", &ms, "--no-gps-prior", "--json", &photo])[0];
    assert!(fix["refinement"]["windows"].as_u64().unwrap() >= 1, "{fix}");
    eprintln!("stored-tile refinement: {}", fix["refinement"]);
    // Nothing half-written: no temporary files, no outputs of failed runs.
    let left: Vec<String> = std::fs::read_dir(env.dir.path())
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.') || n.starts_with("a.") || n == "x")
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

/// Ctrl-C during an export: exit code 130, no output and no temporary files left behind.
#[test]
fn ctrl_c_stops_an_export_and_leaves_nothing_behind() {
    let env = Env::new();
    let db = env.path("g.sqlite");
    let m2020 = format!("{}@2020", util::naip(2020));
    let mut args = vec!["build", "--db", db.to_str().unwrap(), "--mosaic", &m2020];
    args.extend(util::SMALL_NAIP);
    env.ok(&args);
    let mut child = env
        .cmd(&[
            "export",
            "--db",
            db.to_str().unwrap(),
            WORLD,
            "--format",
            "xyz",
            "--zoom",
            "12-19",
            "-o",
            "out",
        ])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let files_in_temp = || {
        std::fs::read_dir(env.dir.path())
            .unwrap()
            .flatten()
            .any(|e| {
                e.file_name().to_string_lossy().ends_with(".tmp") && e.path().join("19").is_dir()
            })
    };
    assert!(
        util::wait_until(&mut child, files_in_temp),
        "the export ended before it could be interrupted"
    );
    util::ctrl_c(&child);
    let out = child.wait_with_output().unwrap();
    assert_eq!(
        out.status.code(),
        Some(130),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let left: Vec<String> = std::fs::read_dir(env.dir.path())
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n != "g.sqlite" && !n.starts_with("g.sqlite-"))
        .collect();
    assert!(left.is_empty(), "left behind: {left:?}");
}

/// Each export carries how accurately its epoch is georeferenced: the MBTiles
/// `skyfix_map_accuracy` metadata row, the GeoPackage's `gpkg_contents.description`, and
/// the onboard gallery's epochs.
#[test]
fn exports_carry_the_map_accuracy() {
    let env = Env::new();
    let db = env.path("g.sqlite");
    let dbs = db.display().to_string();
    let (m2009, m2020) = (
        format!("{}@2009", util::naip(2009)),
        format!("{}@2020", util::naip(2020)),
    );
    let mut args = vec![
        "build",
        "--db",
        &dbs,
        "--mosaic",
        &m2009,
        "--mosaic",
        &m2020,
        "--map-accuracy-m",
        "2009=6",
    ];
    args.extend(util::SMALL_NAIP);
    env.ok(&args);
    let export = |format: &str, epoch: &str, out: &str| {
        env.ok(&[
            "export", "--db", &dbs, WORLD, "--format", format, "--epoch", epoch, "--zoom", "12-13",
            "-o", out, "-q",
        ]);
    };
    let sqlite3 = |file: &str, sql: &str| -> Value {
        let out = Command::new("sqlite3")
            .arg(env.path(file))
            .arg(sql)
            .output()
            .expect("run sqlite3");
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let text = String::from_utf8(out.stdout).unwrap();
        serde_json::from_str(text.trim()).unwrap_or_else(|e| panic!("{text}: {e}"))
    };
    export("mbtiles", "2009", "a.mbtiles");
    let meta = sqlite3(
        "a.mbtiles",
        "SELECT value FROM metadata WHERE name = 'skyfix_map_accuracy'",
    );
    assert_eq!(
        meta,
        serde_json::json!({"2009": {"ce95_m": 6.0, "stated": true}})
    );
    export("gpkg", "2020", "b.gpkg");
    let desc = sqlite3("b.gpkg", "SELECT description FROM gpkg_contents");
    assert_eq!(
        desc,
        serde_json::json!({"2020": {"ce95_m": null, "stated": false}})
    );
    env.ok(&[
        "export", "--db", &dbs, WORLD, "--format", "gallery", "-o", "c.sqlite", "-q",
    ]);
    let info = &env.json_lines(&["info", "--db", "c.sqlite", "--json"])[0];
    let stated: Vec<(String, Value)> = info["epochs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            (
                e["epoch"].as_str().unwrap().into(),
                e["map_accuracy_m"].clone(),
            )
        })
        .collect();
    assert_eq!(
        stated,
        [
            ("2009".into(), Value::from(6.0)),
            ("2020".into(), Value::Null)
        ]
    );
}
