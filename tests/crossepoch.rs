//! Cross-epoch evaluation: `cut-queries` makes query sets from a newer mosaic; the gallery
//! is searched with them as a later flight would search it.

use std::path::Path;

use crate::util::{self, Env};

/// A small NAIP gallery (2009, zoom 16, 500 m grid), not embedded: enough for the cutter.
fn small_gallery(env: &Env) -> String {
    let db = env.path("g.sqlite");
    env.ok(&[
        "build",
        "--db",
        db.to_str().unwrap(),
        "--mosaic",
        &format!("{}@2009", util::naip(2009)),
        "--zoom",
        "16",
        "--tile-px",
        "256",
        "--out-px",
        "32",
        "--spacing-m",
        "500",
        "--quiet",
    ]);
    db.display().to_string()
}

fn rows(csv: &Path) -> Vec<Vec<String>> {
    std::fs::read_to_string(csv)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(String::from).collect())
        .collect()
}

/// Pixels of the north-up square `side_m` wide around (lat, lon), as gdalwarp cuts it.
fn gdalwarp_square(env: &Env, mosaic: &str, lat: f64, lon: f64, side_m: f64, px: u32) -> Vec<u8> {
    let (x, y) = skyfix::geo::to_mercator(lat, lon);
    let h = side_m / lat.to_radians().cos() / 2.0;
    let out = env.path("ref.tif");
    let _ = std::fs::remove_file(&out);
    let st = std::process::Command::new("gdalwarp")
        .args(["-q", "-t_srs", "EPSG:3857", "-r", "cubic", "-te"])
        .args([x - h, y - h, x + h, y + h].map(|v| format!("{v:.6}")))
        .args(["-ts", &px.to_string(), &px.to_string(), mosaic])
        .arg(&out)
        .status()
        .unwrap();
    assert!(st.success());
    let ds = gdal::Dataset::open(&out).unwrap();
    let band = |b| {
        ds.rasterband(b)
            .unwrap()
            .read_as::<u8>(
                (0, 0),
                (px as usize, px as usize),
                (px as usize, px as usize),
                None,
            )
            .unwrap()
            .data()
            .to_vec()
    };
    let (r, g, b) = (band(1), band(2), band(3));
    (0..r.len()).flat_map(|i| [r[i], g[i], b[i]]).collect()
}

#[test]
fn cut_queries_writes_a_set_that_eval_reads() {
    let env = Env::new();
    let db = small_gallery(&env);
    let m2020 = util::naip(2020);
    let cut = |out: &str, heading: &str, seed: &str| {
        env.json_lines(&[
            "cut-queries",
            "--mosaic",
            &m2020,
            "--db",
            &db,
            "--n",
            "6",
            "--px",
            "96",
            "--heading",
            heading,
            "--seed",
            seed,
            "-o",
            out,
            "--json",
        ])
        .remove(0)
    };
    let r = cut("north", "north", "3");
    assert_eq!(r["queries"], 6);
    let footprint = r["footprint_m"].as_f64().unwrap();
    // The gallery's scale-1 tile: 256 px at zoom 16.
    let lat0 = 47.02;
    let want = 256.0 * skyfix::geo::ground_res(lat0, 16);
    assert!(
        (footprint - want).abs() / want < 0.002,
        "{footprint} vs {want}"
    );
    let q = rows(&env.path("north/queries.csv"));
    let h = rows(&env.path("north/headings.csv"));
    assert_eq!((q.len(), h.len()), (6, 6));
    for (qr, hr) in q.iter().zip(&h) {
        assert_eq!(qr[0], hr[0]);
        assert_eq!(hr[1].parse::<f64>().unwrap(), 0.0);
        let p = env.path("north").join(&qr[0]);
        let img = image::open(&p).unwrap();
        assert_eq!((img.width(), img.height()), (96, 96));
        let meta = skyfix::localize::photo::read_meta_file(&p).unwrap();
        assert!(meta.gps.is_none() && meta.yaw_deg.is_none(), "no metadata");
    }
    // A north-up query is gdalwarp's crop of the same square.
    let (lat, lon): (f64, f64) = (q[0][1].parse().unwrap(), q[0][2].parse().unwrap());
    let ours = image::open(env.path("north").join(&q[0][0]))
        .unwrap()
        .to_rgb8();
    let theirs = gdalwarp_square(&env, &m2020, lat, lon, footprint, 96);
    let c = util::correlation(ours.as_raw(), &theirs);
    assert!(c > 0.97, "correlation with gdalwarp {c}");
    // The same seed gives the same set; a rotated set has the same centres.
    let again = cut("again", "north", "3");
    assert_eq!(again["queries"], 6);
    for f in ["queries.csv", "q0001.jpg", "q0006.jpg"] {
        assert_eq!(
            std::fs::read(env.path("north").join(f)).unwrap(),
            std::fs::read(env.path("again").join(f)).unwrap(),
            "{f}"
        );
    }
    cut("rot", "random", "3");
    let hr = rows(&env.path("rot/headings.csv"));
    assert!(hr
        .iter()
        .all(|r| (0.0..360.0).contains(&r[1].parse::<f64>().unwrap())));
    assert!(hr.iter().any(|r| r[1].parse::<f64>().unwrap() > 1.0));
    // eval reads the set (with the headings as truth).
    let out = env.fails(&[
        "eval",
        "--db",
        &db,
        "--queries",
        "north/queries.csv",
        "--headings",
        "north/headings.csv",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no embeddings"), "{err}");
}

#[test]
fn cut_queries_bad_input_writes_nothing() {
    let env = Env::new();
    let db = small_gallery(&env);
    let m2020 = util::naip(2020);
    let brighton = util::brighton_ortho();
    for (args, needle) in [
        (
            vec!["--mosaic", brighton.as_str(), "--db", db.as_str()],
            "outside the gallery",
        ),
        (vec!["--mosaic", m2020.as_str()], "footprint-m"),
        (
            vec!["--mosaic", m2020.as_str(), "--db", db.as_str(), "--n", "0"],
            "n '0'",
        ),
        (
            vec![
                "--mosaic",
                m2020.as_str(),
                "--db",
                db.as_str(),
                "--heading",
                "east",
            ],
            "heading 'east'",
        ),
        (
            vec!["--mosaic", m2020.as_str(), "--footprint-m=-5"],
            "footprint-m '-5'",
        ),
        (
            vec!["--mosaic", m2020.as_str(), "--footprint-m", "20000"],
            "too small",
        ),
        (
            vec!["--mosaic", "missing.tif", "--footprint-m", "100"],
            "missing.tif",
        ),
    ] {
        let mut a = vec!["cut-queries"];
        a.extend(args);
        a.extend(["-o", "out"]);
        let out = env.fails(&a);
        let err = String::from_utf8_lossy(&out.stderr);
        let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("error:")).collect();
        assert!(
            lines.len() == 1 && lines[0].contains(needle),
            "{a:?}: {err}"
        );
        assert!(!env.path("out").exists(), "{a:?} wrote output");
    }
    std::fs::create_dir(env.path("out")).unwrap();
    let out = env.fails(&["cut-queries", "--mosaic", &m2020, "--db", &db, "-o", "out"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("exists"));
}
