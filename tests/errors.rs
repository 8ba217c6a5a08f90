//! Bad input: one clear `error:` line naming the file or value, a non-zero exit, and an
//! existing gallery left exactly as it was.

use std::path::Path;

use gdal::DriverManager;

use crate::util::{self, Env};

fn one_error_line(out: &std::process::Output, needle: &str) {
    let err = String::from_utf8_lossy(&out.stderr);
    let lines: Vec<&str> = err.lines().collect();
    assert_eq!(lines.len(), 1, "one line expected, got: {err}");
    assert!(lines[0].starts_with("error: "), "{err}");
    assert!(lines[0].contains(needle), "'{needle}' not named in: {err}");
}

/// A small 8-bit GeoTIFF made here: `georef` adds a CRS and geotransform, `value` fills it.
fn make_tif(path: &Path, georef: bool, value: u8, nodata: Option<f64>) {
    let drv = DriverManager::get_driver_by_name("GTiff").unwrap();
    let mut ds = drv.create_with_band_type::<u8, _>(path, 64, 64, 3).unwrap();
    if georef {
        ds.set_geo_transform(&[500000.0, 1.0, 0.0, 5200000.0, 0.0, -1.0])
            .unwrap();
        ds.set_spatial_ref(&gdal::spatial_ref::SpatialRef::from_epsg(32615).unwrap())
            .unwrap();
    }
    for b in 1..=3 {
        let mut band = ds.rasterband(b).unwrap();
        band.set_no_data_value(nodata).unwrap();
        band.fill(value as f64, None).unwrap();
    }
}

#[test]
fn bad_mosaics_name_the_file_and_leave_the_db_alone() {
    let env = Env::new();
    let db = util::small_naip_gallery(&env, 2020, "14", "1000");
    let state = util::db_state(Path::new(&db));

    let nogeo = env.path("nogeo.tif");
    make_tif(&nogeo, false, 100, None);
    let empty = env.path("allnodata.tif");
    make_tif(&empty, true, 0, Some(0.0));
    let text = env.path("notraster.tif");
    std::fs::write(&text, "this is not a raster\n").unwrap();
    let missing = env.path("missing.tif");

    for (path, why) in [
        (&nogeo, "no georeferencing"),
        (&empty, "covers nothing"),
        (&text, "cannot open"),
        (&missing, "no such file"),
    ] {
        let m = format!("{}@2021", path.display());
        let out = env.fails(&["build", "--db", &db, "--zoom", "14", "--mosaic", &m]);
        one_error_line(&out, &path.display().to_string());
        one_error_line(&out, why);
        assert_eq!(util::db_state(Path::new(&db)), state, "{why}: DB changed");
    }
}

#[test]
fn bad_values_are_refused_before_anything_is_written() {
    let env = Env::new();
    let db = env.path("new.sqlite");
    let dbs = db.to_str().unwrap();
    let m = format!("{}@2020", util::naip(2020));
    for (args, needle) in [
        (vec!["--zoom", "25"], "zoom '25'"),
        (vec!["--scales", "1,0"], "scale '0'"),
        (vec!["--scales=-0.5"], "scale '-0.5'"),
        (vec!["--spacing-m", "0"], "spacing-m '0'"),
        (vec!["--fill-rgb", "255,255"], "fill-rgb '255,255'"),
        (vec!["--max-nodata", "1.5"], "max-nodata '1.5'"),
    ] {
        let mut a = vec!["build", "--db", dbs, "--mosaic", &m];
        a.extend(args);
        let out = env.fails(&a);
        assert_eq!(out.status.code(), Some(2));
        one_error_line(&out, needle);
        assert!(!db.exists(), "no DB is created by a failed build");
    }
    // A mosaic outside the grid's reach of a *new* gallery leaves no file behind either.
    let nogeo = env.path("nogeo.tif");
    make_tif(&nogeo, false, 1, None);
    env.fails(&[
        "build",
        "--db",
        dbs,
        "--mosaic",
        &format!("{}@x", nogeo.display()),
    ]);
    assert!(!db.exists());
}

#[test]
fn a_file_that_is_not_a_skyfix_db_is_refused_untouched() {
    let env = Env::new();
    let m = format!("{}@2020", util::naip(2020));
    let other = env.path("other.sqlite");
    {
        let c = rusqlite::Connection::open(&other).unwrap();
        c.execute_batch("CREATE TABLE t(a); INSERT INTO t VALUES (1);")
            .unwrap();
    }
    let text = env.path("notes.sqlite");
    std::fs::write(&text, "hello, this is text and not SQLite at all, long enough to matter..........................................................................................................").unwrap();
    for p in [&other, &text] {
        let state = util::db_state(p);
        let out = env.fails(&[
            "build",
            "--db",
            p.to_str().unwrap(),
            "--zoom",
            "14",
            "--mosaic",
            &m,
        ]);
        one_error_line(&out, &p.display().to_string());
        assert_eq!(util::db_state(p), state);
        for cmd in ["info", "tiles"] {
            let out = env.fails(&[cmd, "--db", p.to_str().unwrap()]);
            one_error_line(&out, "not");
        }
    }
    // Inspection of a missing gallery and of a missing tile.
    let out = env.fails(&["info", "--db", "nope.sqlite"]);
    one_error_line(&out, "nope.sqlite");
    let db = util::small_naip_gallery(&env, 2020, "14", "1000");
    let out = env.fails(&["tile", "--db", &db, "--id", "999999", "-o", "x.png"]);
    one_error_line(&out, "999999");
}
