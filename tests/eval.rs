//! `skyfix eval` and `skyfix import denseuav`: the JSON report recomputed from its own rows,
//! the fixes equal to `locate`'s, and the DenseUAV protocol on a small tree in DenseUAV's
//! layout made from real Brighton tiles and photos.

use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::util::{self, Env};

/// Equirectangular distance in metres: a second formula, not skyfix's geodesic.
fn approx_m(lat1: f64, lon1: f64, lat2: f64, lon2: f64) -> f64 {
    let r = 6_371_008.8;
    let x = (lon2 - lon1).to_radians() * ((lat1 + lat2) / 2.0).to_radians().cos();
    let y = (lat2 - lat1).to_radians();
    r * (x * x + y * y).sqrt()
}

/// SDM@K from the paper's formula over a ranked list of (lat, lon).
fn sdm(q: (f64, f64), top: &[(f64, f64)], k: usize) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for (i, (lat, lon)) in top.iter().take(k).enumerate() {
        let w = (k - i) as f64;
        num += w * (-5000.0 * ((lat - q.0).powi(2) + (lon - q.1).powi(2)).sqrt()).exp();
        den += w;
    }
    num / den
}

fn quantile(v: &[f64], q: f64) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let pos = (s.len() - 1) as f64 * q;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    s[lo] + (s[hi] - s[lo]) * (pos - lo as f64)
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

fn close(a: f64, b: f64, what: &str) {
    assert!((a - b).abs() < 1e-9, "{what}: {a} vs {b}");
}

/// Checks every aggregate of an eval report against its rows, and each row against itself.
fn check_consistent(r: &Value) {
    let rows = r["rows"].as_array().unwrap();
    assert_eq!(rows.len() as u64, r["evaluated"].as_u64().unwrap());
    let depth = r["depth"].as_u64().unwrap() as usize;
    let by_class = r["hit"]["by"] == "class";
    let threshold = r["hit"]["threshold_m"].as_f64();
    let mean = |f: &dyn Fn(&Value) -> f64| rows.iter().map(f).sum::<f64>() / rows.len() as f64;
    for row in rows {
        let q = (f(&row["truth"]["lat"]), f(&row["truth"]["lon"]));
        let top = row["top"].as_array().unwrap();
        assert_eq!(
            top.len(),
            depth.min(r["gallery_tiles"].as_u64().unwrap() as usize)
        );
        let mut prev = f64::INFINITY;
        for t in top {
            let s = f(&t["score"]);
            assert!(s <= prev + 1e-6, "ranking not sorted");
            prev = s;
            let d = f(&t["distance_m"]);
            let d2 = approx_m(q.0, q.1, f(&t["lat"]), f(&t["lon"]));
            assert!((d - d2).abs() <= 0.005 * d2 + 0.05, "distance {d} vs {d2}");
            let hit = t["hit"].as_bool().unwrap();
            if by_class {
                assert_eq!(hit, t["class"] == row["truth"]["class"]);
            } else {
                assert_eq!(hit, d <= threshold.unwrap(), "hit rule at {d} m");
            }
        }
        let e = approx_m(q.0, q.1, f(&row["fused"]["lat"]), f(&row["fused"]["lon"]));
        assert!((f(&row["error_m"]) - e).abs() <= 0.005 * e + 0.05);
        close(
            f(&row["top1_error_m"]),
            f(&top[0]["distance_m"]),
            "top-1 error",
        );
        let hits: Vec<bool> = top.iter().map(|t| t["hit"].as_bool().unwrap()).collect();
        assert!(row["hits"].as_u64().unwrap() as usize >= hits.iter().filter(|h| **h).count());
        for k in [1, 5, 10] {
            let want = if hits.iter().take(k).any(|h| *h) {
                1.0
            } else {
                0.0
            };
            close(f(&row["recall"][k.to_string()]), want, "row recall");
        }
        let pts: Vec<(f64, f64)> = top.iter().map(|t| (f(&t["lat"]), f(&t["lon"]))).collect();
        for k in [1, 3, 5, 10] {
            close(f(&row["sdm"][k.to_string()]), sdm(q, &pts, k), "row SDM");
        }
    }
    for k in ["1", "5", "10"] {
        close(f(&r["recall"][k]), mean(&|x| f(&x["recall"][k])), "R@K");
    }
    close(f(&r["ap"]), mean(&|x| f(&x["ap"])), "AP");
    for k in [1usize, 3, 5, 10] {
        let ks = k.to_string();
        close(f(&r["sdm"][&ks]), mean(&|x| f(&x["sdm"][&ks])), "SDM@K");
        close(
            f(&r["sdm_m"][&ks]),
            mean(&|x| f(&x["sdm_m"][&ks])),
            "SDM-m@K",
        );
        close(f(&r["sdm_curve"][k - 1]), f(&r["sdm"][&ks]), "SDM curve");
    }
    assert_eq!(r["sdm_curve"].as_array().unwrap().len(), depth);
    let top1: Vec<f64> = rows.iter().map(|x| f(&x["top1_error_m"])).collect();
    let fused: Vec<f64> = rows.iter().map(|x| f(&x["error_m"])).collect();
    for m in [5.0, 10.0, 20.0, 50.0] {
        let key = (m as u32).to_string();
        let share = |v: &[f64]| v.iter().filter(|e| **e <= m).count() as f64 / v.len() as f64;
        close(f(&r["ma"][&key]), share(&top1), "MA@K");
        close(f(&r["ma_fused"][&key]), share(&fused), "MA@K fused");
    }
    for (key, v) in [("top1_error_m", &top1), ("error_m", &fused)] {
        close(f(&r[key]["median"]), quantile(v, 0.5), "median");
        close(f(&r[key]["p90"]), quantile(v, 0.9), "p90");
        close(
            f(&r[key]["mean"]),
            v.iter().sum::<f64>() / v.len() as f64,
            "mean",
        );
    }
}

fn queries_csv(env: &Env) -> (PathBuf, usize) {
    let photos = util::photos_in_footprint();
    let mut csv = String::from("path,lat,lon\n");
    for (p, (lat, lon)) in &photos {
        csv.push_str(&format!("{},{lat},{lon}\n", p.display()));
    }
    let path = env.path("queries.csv");
    std::fs::write(&path, csv).unwrap();
    (path, photos.len())
}

fn read_json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

#[test]
fn brighton_eval_is_consistent_and_matches_locate() {
    let env = Env::new();
    let db = util::brighton_gallery();
    let (csv, n) = queries_csv(&env);
    let (dbs, csvs) = (db.display().to_string(), csv.display().to_string());
    let out = env.ok(&[
        "eval",
        "--db",
        &dbs,
        "--queries",
        &csvs,
        "--json",
        "e.json",
        "--report",
        "r/e.md",
        "--plots",
        "r/plots",
    ]);
    // Without --json -, the human summary goes to stdout.
    assert!(
        out.contains("R@1 ") && out.contains("fix error: median"),
        "{out}"
    );
    // A CSV's truth is checked against the fit's sigma unless --sigma says otherwise.
    assert!(out.contains("calibration (fit sigma) all: "), "{out}");
    let r = read_json(&env.path("e.json"));
    assert_eq!(r["queries"].as_u64().unwrap() as usize, n);
    assert_eq!(r["evaluated"].as_u64().unwrap() as usize, n);
    assert_eq!(r["hit"]["by"], "distance");
    assert_eq!(
        f(&r["hit"]["threshold_m"]),
        5.0,
        "default: the grid spacing"
    );
    assert_eq!(r["strategy"], "global");
    check_consistent(&r);

    // The fused estimates are exactly what locate reports for the same photos.
    let mut args: Vec<String> = ["locate", "--db", &dbs, "--json", "--no-gps-prior"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    args.extend(
        r["rows"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x["query"].as_str().unwrap().to_string()),
    );
    let fixes = env.json_lines(&args.iter().map(|s| s.as_str()).collect::<Vec<_>>());
    for (row, fix) in r["rows"].as_array().unwrap().iter().zip(&fixes) {
        close(
            f(&row["fused"]["lat"]),
            f(&fix["lat"]),
            "eval vs locate lat",
        );
        close(
            f(&row["fused"]["lon"]),
            f(&fix["lon"]),
            "eval vs locate lon",
        );
        assert_eq!(row["top"][0]["id"], fix["top"][0]["id"]);
    }

    // Regression floors on the measured figures (README: median 6.1 m, R@10 0.64).
    let med = f(&r["error_m"]["median"]);
    eprintln!(
        "eval brighton: R@1 {} R@5 {} R@10 {} AP {} SDM@1 {} median {med:.1} m",
        r["recall"]["1"], r["recall"]["5"], r["recall"]["10"], r["ap"], r["sdm"]["1"]
    );
    assert!(med < 10.0, "median fused error {med:.1} m");
    assert!(f(&r["recall"]["10"]) >= 0.45);
    assert!(f(&r["sdm"]["1"]) >= 0.4);

    // Markdown and plots.
    let md = std::fs::read_to_string(env.path("r/e.md")).unwrap();
    assert!(md.contains("| R@1 |") && md.contains("| SDM@10 |"), "{md}");
    assert!(md.contains("(plots/sdm_curve.png)") && md.contains("(plots/map.png)"));
    assert_eq!(md.matches(".JPG |").count(), n, "one table row per query");
    assert!(
        md.contains("## Calibration") && md.contains("| all |"),
        "{md}"
    );
    // The calibration counts every located query once, each in its kind.
    let c = &r["calibration"];
    let kinds: u64 = ["refined", "verified", "retrieval"]
        .iter()
        .filter_map(|k| c[k]["fixes"].as_u64())
        .sum();
    assert_eq!(
        (c["all"]["fixes"].as_u64(), kinds),
        (Some(n as u64), n as u64)
    );
    for name in [
        "sdm_curve.png",
        "error_cdf.png",
        "map.png",
        "reliability.png",
    ] {
        let img = image::open(env.path("r/plots").join(name))
            .unwrap()
            .to_rgb8();
        assert_eq!(img.dimensions(), (900, 640));
        let colours: std::collections::HashSet<[u8; 3]> = img.pixels().map(|p| p.0).collect();
        assert!(colours.len() > 20, "{name} looks blank");
    }
    // The truths, fixes and error lines for QGIS: GDAL reads them, three per query.
    assert!(md.contains("(plots/fixes.geojson)"), "{md}");
    let info = std::process::Command::new("ogrinfo")
        .args(["-ro", "-so", "-al"])
        .arg(env.path("r/plots/fixes.geojson"))
        .output()
        .unwrap();
    let info = String::from_utf8_lossy(&info.stdout);
    assert!(
        info.contains(&format!("Feature Count: {}", 3 * n)),
        "{info}"
    );

    // Neighbor-Search ranks only tiles within the radius of the truth.
    let r = env.json_lines(&[
        "eval",
        "--db",
        &dbs,
        "--queries",
        &csvs,
        "--strategy",
        "neighbor",
        "--radius-m",
        "30",
        "--k",
        "20",
        "--json",
        "-",
    ]);
    let r = &r[0];
    check_consistent(r);
    for row in r["rows"].as_array().unwrap() {
        assert!(row["top"].as_array().unwrap().len() <= 20);
        for t in row["top"].as_array().unwrap() {
            assert!(f(&t["distance_m"]) <= 30.0 + 1e-6);
        }
        assert_eq!(row["fused"]["strategy"], "neighbor");
    }
}

/// A DenseUAV-layout tree from the Brighton gallery: sampling points on a 10 m grid, their
/// satellite crops at the native pixel sizes of three heights (and an older epoch with other
/// colours), and the real drone photos under the class of their nearest point.
fn denseuav_tree(env: &Env) -> (PathBuf, usize) {
    let root = env.path("DenseUAV");
    let conn = rusqlite::Connection::open_with_flags(
        util::brighton_gallery(),
        rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY,
    )
    .unwrap();
    let mut st = conn
        .prepare("SELECT row, col, scale, lat, lon, image FROM tiles ORDER BY row, col, scale")
        .unwrap();
    // (row, col) -> [(scale, lat, lon, image)]
    type Tile = (f64, f64, f64, Vec<u8>);
    let mut cells: std::collections::BTreeMap<(i64, i64), Vec<Tile>> = Default::default();
    for r in st
        .query_map([], |r| {
            Ok((
                r.get::<_, i64>(0)?,
                r.get::<_, i64>(1)?,
                r.get(2)?,
                r.get(3)?,
                r.get(4)?,
                r.get(5)?,
            ))
        })
        .unwrap()
    {
        let (row, col, scale, lat, lon, img) = r.unwrap();
        if row % 2 == 0 && col % 2 == 0 {
            cells
                .entry((row, col))
                .or_default()
                .push((scale, lat, lon, img));
        }
    }
    let mut gps = String::new();
    let mut points = Vec::new();
    for (i, tiles) in cells.values().filter(|t| t.len() == 3).enumerate() {
        let class = format!("{:06}", i + 1);
        let dir = root.join("test/gallery_satellite").join(&class);
        std::fs::create_dir_all(&dir).unwrap();
        let (lat, lon) = (tiles[0].1, tiles[0].2);
        points.push((class.clone(), lat, lon));
        for ((scale, _, _, bytes), h) in tiles.iter().zip([80, 90, 100]) {
            let px = (256.0 * scale) as u32;
            let img = image::load_from_memory(bytes).unwrap().to_rgb8();
            let img = image::imageops::resize(&img, px, px, image::imageops::FilterType::Triangle);
            img.save(dir.join(format!("H{h}.tif"))).unwrap();
            let mut old = img.clone();
            for p in old.pixels_mut() {
                p.0 = [p.0[0] / 10 * 9, p.0[1], (p.0[2] as u16 * 9 / 10 + 20) as u8];
            }
            old.save(dir.join(format!("H{h}_old.tif"))).unwrap();
            // The _old images have no line of their own: they take their twin's position.
            gps.push_str(&format!(
                "test/gallery_satellite/{class}/H{h}.tif E{lon:.9} N{lat:.9} {h}\n"
            ));
        }
    }
    let photos = util::photos_in_footprint();
    for (p, (lat, lon)) in &photos {
        let (class, _, _) = points
            .iter()
            .min_by(|a, b| {
                approx_m(*lat, *lon, a.1, a.2).total_cmp(&approx_m(*lat, *lon, b.1, b.2))
            })
            .unwrap();
        let dir = root.join("test/query_drone").join(class);
        std::fs::create_dir_all(&dir).unwrap();
        let name = p.file_name().unwrap().to_string_lossy();
        std::fs::copy(p, dir.join(&*name)).unwrap();
        gps.push_str(&format!(
            "test/query_drone/{class}/{name} E{lon:.9} N{lat:.9} 40\n"
        ));
    }
    std::fs::write(root.join("Dense_GPS_ALL.txt"), gps).unwrap();
    (root, points.len())
}

#[test]
fn denseuav_layout_import_and_protocol() {
    let env = Env::new();
    let (root, classes) = denseuav_tree(&env);
    assert!(classes > 30, "{classes} classes");
    let roots = root.display().to_string();
    let r = &env.json_lines(&[
        "import", "denseuav", "--root", &roots, "--db", "d.sqlite", "--model", "default", "--json",
        "-q",
    ])[0];
    assert_eq!(r["classes"].as_u64().unwrap() as usize, classes);
    assert_eq!(r["written"].as_u64().unwrap() as usize, classes * 6);
    assert_eq!(
        r["inherited_positions"].as_u64().unwrap() as usize,
        classes * 3
    );
    assert_eq!(
        r["embed"]["embedded"].as_u64().unwrap() as usize,
        classes * 6
    );
    let spacing = f(&r["spacing_m"]);
    assert!(
        (spacing - 10.0).abs() < 0.5,
        "sampling points 10 m apart: {spacing}"
    );
    // A rerun adds nothing.
    let again = &env.json_lines(&[
        "import", "denseuav", "--root", &roots, "--db", "d.sqlite", "--json", "-q",
    ])[0];
    assert_eq!(again["written"], 0);
    assert_eq!(again["existing"].as_u64().unwrap() as usize, classes * 6);

    let info = &env.json_lines(&["info", "--db", "d.sqlite", "--json"])[0];
    let epochs: Vec<&str> = info["epochs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["epoch"].as_str().unwrap())
        .collect();
    assert_eq!(epochs, ["current", "old"]);
    let scales: Vec<f64> = info["scales"].as_array().unwrap().iter().map(f).collect();
    assert_eq!(scales, [0.8, 0.9, 1.0], "scale = height / 100");
    // Tile ground widths follow the crops' pixel sizes at zoom 20.
    let tiles = env.json_lines(&["tiles", "--db", "d.sqlite", "--json"]);
    for t in &tiles {
        let px = match (f(&t["scale"]) * 10.0).round() as u32 {
            8 => 192.0,
            9 => 256.0,
            _ => 320.0,
        };
        let want = px * skyfix::geo::ground_res(f(&t["lat"]), 20);
        assert!((f(&t["width_m"]) - want).abs() < 1e-6);
    }

    let spec = format!("denseuav:{roots}");
    let r = &env.json_lines(&[
        "eval",
        "--db",
        "d.sqlite",
        "--queries",
        &spec,
        "--json",
        "-",
        "-q",
    ])[0];
    assert_eq!(r["hit"]["by"], "class");
    assert_eq!(r["gallery_tiles"].as_u64().unwrap() as usize, classes * 6);
    check_consistent(r);
    for row in r["rows"].as_array().unwrap() {
        // Six tiles (3 heights x 2 epochs) share each class; a photo whose footprint is
        // known (DJI XMP) is ranked against the one matching height: two of them.
        let scales: std::collections::HashSet<u64> = row["top"]
            .as_array()
            .unwrap()
            .iter()
            .map(|t| f(&t["scale"]).to_bits())
            .collect();
        assert_eq!(row["hits"].as_u64().unwrap() as usize, 2 * scales.len());
        let class = row["truth"]["class"].as_str().unwrap();
        assert!(row["query"]
            .as_str()
            .unwrap()
            .contains(&format!("/{class}/")));
    }
    eprintln!(
        "denseuav tree: {classes} classes, R@1 {} R@5 {} R@10 {} AP {} SDM@1 {} SDM@5 {}",
        r["recall"]["1"],
        r["recall"]["5"],
        r["recall"]["10"],
        r["ap"],
        r["sdm"]["1"],
        r["sdm"]["5"]
    );
    // Far above chance (R@10 by chance: 10 / (6 * classes) per hit tile, about 0.2 for 6).
    assert!(f(&r["recall"]["10"]) >= 0.5);
}

#[test]
fn eval_and_import_bad_input() {
    let env = Env::new();
    let db = util::brighton_gallery();
    let dbs = db.display().to_string();
    let (csv, _) = queries_csv(&env);
    let csvs = csv.display().to_string();
    let err = |args: &[&str], want: &str| {
        let out = env.fails(args);
        let e = String::from_utf8_lossy(&out.stderr);
        assert!(e.contains(want), "{args:?}: {e}");
        assert_eq!(e.lines().count(), 1, "one line: {e}");
    };
    err(
        &[
            "eval",
            "--db",
            &dbs,
            "--queries",
            "nope.csv",
            "--json",
            "o.json",
        ],
        "nope.csv: no such query set",
    );
    err(
        &[
            "eval",
            "--db",
            &dbs,
            "--queries",
            &csvs,
            "--strategy",
            "auto",
        ],
        "eval runs global or neighbor",
    );
    err(
        &["eval", "--db", &dbs, "--queries", &csvs, "--k", "0"],
        "invalid k",
    );
    std::fs::write(env.path("bad.csv"), "x.jpg,46.8\n").unwrap();
    err(
        &["eval", "--db", &dbs, "--queries", "bad.csv"],
        "bad.csv: line 1: expected path,lat,lon",
    );
    assert!(!env.path("o.json").exists(), "nothing written on failure");
    // A folder of photos without EXIF GPS cannot be a query set.
    std::fs::create_dir(env.path("nogps")).unwrap();
    image::RgbImage::new(8, 8)
        .save(env.path("nogps/a.jpg"))
        .unwrap();
    err(
        &["eval", "--db", &dbs, "--queries", "nogps"],
        "has no EXIF GPS",
    );
    // import: not a dataset, malformed positions, a gallery built from mosaics.
    err(
        &[
            "import", "denseuav", "--root", "missing", "--db", "n.sqlite",
        ],
        "missing: is not a DenseUAV dataset folder",
    );
    std::fs::create_dir_all(env.path("ds/test/gallery_satellite/000001")).unwrap();
    image::RgbImage::new(8, 8)
        .save(env.path("ds/test/gallery_satellite/000001/H80.tif"))
        .unwrap();
    std::fs::write(
        env.path("ds/Dense_GPS_ALL.txt"),
        "a/b/c.tif 120.1 30.2 80\n",
    )
    .unwrap();
    err(
        &["import", "denseuav", "--root", "ds", "--db", "n.sqlite"],
        "Dense_GPS_ALL.txt: line 1: bad longitude",
    );
    std::fs::write(
        env.path("ds/Dense_GPS_ALL.txt"),
        "test/query_drone/000002/H80.JPG E120.1 N30.2 80\n",
    )
    .unwrap();
    err(
        &["import", "denseuav", "--root", "ds", "--db", "n.sqlite"],
        "H80.tif: has no position",
    );
    assert!(!env.path("n.sqlite").exists(), "no database left behind");
    let before = util::db_state(&db);
    std::fs::write(
        env.path("ds/Dense_GPS_ALL.txt"),
        "test/gallery_satellite/000001/H80.tif E120.1 N30.2 80\n",
    )
    .unwrap();
    let copy = env.path("copy.sqlite");
    rusqlite::Connection::open(&db)
        .unwrap()
        .execute("VACUUM INTO ?1", [copy.display().to_string()])
        .unwrap();
    let copys = copy.display().to_string();
    let before_copy = util::db_state(&copy);
    err(
        &["import", "denseuav", "--root", "ds", "--db", &copys],
        "was built from mosaics",
    );
    assert_eq!(util::db_state(&copy), before_copy, "gallery unchanged");
    assert_eq!(util::db_state(&db), before);
}

/// Eval's batched path gives each query what `locate_ranked` gives it alone: the same fix
/// (timings aside) and the same ranking to the whole gallery, with the photo's heading
/// and with four headings (variants of several queries in one batched pass).
#[test]
fn batched_ranking_equals_one_query_at_a_time() {
    use skyfix::localize::{LocateOptions, Locator, Strategy};
    let db = util::brighton_gallery();
    let store = skyfix::store::Store::open_read(&db).unwrap();
    let mut loc = Locator::open(&store, None).unwrap();
    let photos = util::photos_in_footprint();
    let full = loc.index.len();
    for heading in [true, false] {
        let mut o = LocateOptions {
            strategy: Strategy::Global,
            gps_prior: false,
            ..LocateOptions::default()
        };
        o.query.use_heading = heading;
        o.query.rotations = 4;
        o.refine.enabled = false;
        let prepared: Vec<_> = photos
            .iter()
            .map(|(p, _)| loc.prepare(p, &o.query).unwrap())
            .collect();
        let jobs: Vec<_> = photos
            .iter()
            .zip(&prepared)
            .map(|((p, _), pr)| (p.display().to_string(), pr, None, &o))
            .collect();
        let many = loc.locate_many_ranked(&jobs, full);
        assert_eq!(many.len(), jobs.len());
        for ((name, pr, _, _), got) in jobs.iter().zip(many) {
            let (mut fix, hits) = got.unwrap();
            let (mut want, want_hits) = loc.locate_ranked(name, pr, None, &o, full).unwrap();
            // Every tile of the scale the photo's footprint picks, beyond the fused pool.
            assert!(hits.len() > 200, "{name}: {} hits", hits.len());
            assert_eq!(hits, want_hits, "{name}");
            fix.stages_ms = Default::default();
            want.stages_ms = Default::default();
            assert_eq!(
                serde_json::to_value(&fix).unwrap(),
                serde_json::to_value(&want).unwrap(),
                "{name}"
            );
        }
    }
}

/// Queries that cannot be read are reported in query order with their reason, the
/// others are evaluated, and the command ends with an error that counts them.
#[test]
fn unreadable_queries_are_listed_in_order() {
    let env = Env::new();
    let db = util::brighton_gallery();
    let photos = util::photos_in_footprint();
    std::fs::write(env.path("bad1.jpg"), b"not an image").unwrap();
    std::fs::write(env.path("bad2.jpg"), b"").unwrap();
    let mut csv = String::from("path,lat,lon\n");
    let bad = |n: &str| format!("{},46.8,-92.1\n", env.path(n).display());
    let good = |i: usize| {
        format!(
            "{},{},{}\n",
            photos[i].0.display(),
            photos[i].1 .0,
            photos[i].1 .1
        )
    };
    for line in [bad("bad1.jpg"), good(0), bad("bad2.jpg"), good(1)] {
        csv.push_str(&line);
    }
    std::fs::write(env.path("q.csv"), csv).unwrap();
    let (dbs, q) = (
        db.display().to_string(),
        env.path("q.csv").display().to_string(),
    );
    // The report is written, and the command says that some queries failed.
    let out = env.fails(&[
        "eval",
        "--db",
        &dbs,
        "--queries",
        &q,
        "--no-refine",
        "--json",
        "e.json",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("2 of 4 queries could not be located"), "{err}");
    let (a, b) = (err.find("bad1.jpg").unwrap(), err.find("bad2.jpg").unwrap());
    assert!(a < b, "{err}");
    let r = read_json(&env.path("e.json"));
    assert_eq!(r["queries"], 4);
    assert_eq!(r["evaluated"], 2);
    let failed = r["failed"].as_array().unwrap();
    assert_eq!(failed.len(), 2, "{r}");
    assert!(failed[0]["query"].as_str().unwrap().ends_with("bad1.jpg"));
    assert!(failed[1]["query"].as_str().unwrap().ends_with("bad2.jpg"));
    assert!(failed
        .iter()
        .all(|f| !f["error"].as_str().unwrap().is_empty()));
}
