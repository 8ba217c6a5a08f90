//! Cross-epoch evaluation: `cut-queries` makes query sets from a newer mosaic; the gallery
//! is searched with them as a later flight would search it.

use std::path::Path;

use crate::util::{self, Env};

/// Floors of the camera sets on xBD (20 queries each; measured 2026-12-24: camera R@1 0.60
/// and 90% of fixes within 2 sigma, rectified R@1 0.65; the plain north-up set 0.70).
const CAMERA_R1_FLOOR: f64 = 0.45;
const RECTIFIED_R1_FLOOR: f64 = 0.5;
const CAMERA_WITHIN_2_SIGMA: f64 = 0.75;
/// Share of the xBD camera set within 5 m of truth with its attitude told.
const LOOKED_WITHIN_5M_FLOOR: f64 = 0.3;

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
    let db = util::small_naip_gallery(&env, 2009, "16", "500");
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

/// The camera: the same centres and headings as the plain set of a seed, a camera.csv and
/// a footprints.csv whose told footprints stay within the error asked for, tilted frames
/// that differ from the plain squares, and rectified frames on a larger north-up canvas
/// with black corners; eval reads the footprints.
#[test]
fn cut_queries_camera_shoots_photos_with_their_truth() {
    let env = Env::new();
    let db = util::small_naip_gallery(&env, 2009, "16", "500");
    let m2020 = util::naip(2020);
    let cut = |out: &str, extra: &[&str]| {
        let mut a = vec![
            "cut-queries",
            "--mosaic",
            &m2020,
            "--db",
            &db,
            "--n",
            "5",
            "--px",
            "96",
            "--heading",
            "random",
            "--seed",
            "5",
            "-o",
            out,
            "--json",
        ];
        a.extend(extra);
        env.json_lines(&a).remove(0)
    };
    cut("plain", &[]);
    let r = cut(
        "cam",
        &[
            "--tilt-deg",
            "10",
            "--footprint-error",
            "15",
            "--photometric",
            "--distortion",
            "-0.1,0.01",
            "--blur",
            "0.6",
            "--jpeg-quality",
            "80",
        ],
    );
    assert_eq!(r["camera"]["tilt_deg"], 10.0);
    let footprint = r["footprint_m"].as_f64().unwrap();
    let hfov = r["camera"]["hfov_deg"].as_f64().unwrap();
    let altitude = r["camera"]["altitude_m"].as_f64().unwrap();
    assert!((2.0 * altitude * (hfov.to_radians() / 2.0).tan() - footprint).abs() < 1e-6);
    assert!(!env.path("plain/camera.csv").exists());
    let (pq, cq) = (
        rows(&env.path("plain/queries.csv")),
        rows(&env.path("cam/queries.csv")),
    );
    assert_eq!(pq, cq, "the camera keeps the seed's centres");
    assert_eq!(
        rows(&env.path("plain/headings.csv")),
        rows(&env.path("cam/headings.csv"))
    );
    let cams = rows(&env.path("cam/camera.csv"));
    let told = rows(&env.path("cam/footprints.csv"));
    assert_eq!((cams.len(), told.len()), (5, 5));
    let num = |s: &String| s.parse::<f64>().unwrap();
    assert!(cams
        .iter()
        .any(|c| num(&c[4]).abs() > 1.0 || num(&c[5]).abs() > 1.0));
    for (i, (c, t)) in cams.iter().zip(&told).enumerate() {
        assert!(
            num(&c[4]).abs() <= 10.0 && num(&c[5]).abs() <= 10.0,
            "{c:?}"
        );
        assert_eq!(c[8], t[1]);
        assert_eq!(c[1..3], pq[i][1..3], "the nadir is the truth");
        let e = num(&t[1]) / footprint - 1.0;
        assert!(e.abs() <= 0.15 + 1e-6, "{e}");
        let (a, b) = (
            image::open(env.path("plain").join(&c[0]))
                .unwrap()
                .to_rgb8(),
            image::open(env.path("cam").join(&c[0])).unwrap().to_rgb8(),
        );
        assert_eq!(b.dimensions(), (96, 96));
        assert_ne!(a.as_raw(), b.as_raw());
    }
    // Rectified: north-up canvases (heading 0) larger than the frame, black in a corner
    // of a turned frame.
    cut("rect", &["--rectified"]);
    let hr = rows(&env.path("rect/headings.csv"));
    assert!(hr.iter().all(|h| num(&h[1]) == 0.0));
    let rf = rows(&env.path("rect/footprints.csv"));
    for (q, f) in rows(&env.path("rect/queries.csv")).iter().zip(&rf) {
        let img = image::open(env.path("rect").join(&q[0])).unwrap().to_rgb8();
        assert!(img.width() >= 96 && img.height() >= 96);
        assert!(num(&f[1]) >= footprint * 0.99);
    }
    let turned = rows(&env.path("plain/headings.csv"))
        .iter()
        .position(|h| (num(&h[1]) % 90.0 - 45.0).abs() < 30.0)
        .expect("a turned frame");
    let img = image::open(env.path("rect").join(&hr[turned][0]))
        .unwrap()
        .to_rgb8();
    assert!(
        img.get_pixel(1, 1).0.iter().all(|c| *c < 20),
        "black corner"
    );
    // eval reads the footprints (the gallery has no embeddings: that is the error).
    let eval_err = |footprints: &str| {
        let out = env.fails(&[
            "eval",
            "--db",
            &db,
            "--queries",
            "cam/queries.csv",
            "--footprints",
            footprints,
        ]);
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let err = eval_err("cam/footprints.csv");
    assert!(err.contains("no embeddings"), "{err}");
    std::fs::write(env.path("bad.csv"), "path,footprint_m\nq0001.jpg,-3\n").unwrap();
    let err = eval_err("bad.csv");
    assert!(
        err.contains("bad.csv") && err.contains("footprint -3"),
        "{err}"
    );
}

#[test]
fn cut_queries_bad_input_writes_nothing() {
    let env = Env::new();
    let db = util::small_naip_gallery(&env, 2009, "16", "500");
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
        (
            vec![
                "--mosaic",
                m2020.as_str(),
                "--footprint-m",
                "100",
                "--tilt-deg",
                "45",
            ],
            "tilt-deg '45'",
        ),
        (
            vec![
                "--mosaic",
                m2020.as_str(),
                "--footprint-m",
                "100",
                "--distortion",
                "-0.9,0",
            ],
            "distortion",
        ),
        (
            vec![
                "--mosaic",
                m2020.as_str(),
                "--footprint-m",
                "100",
                "--distortion",
                "0.1",
            ],
            "K1,K2",
        ),
        (
            vec![
                "--mosaic",
                m2020.as_str(),
                "--footprint-m",
                "100",
                "--altitude-m",
                "80",
            ],
            "not both",
        ),
        (
            vec![
                "--mosaic",
                m2020.as_str(),
                "--footprint-m",
                "100",
                "--footprint-error",
                "70",
            ],
            "footprint-error",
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
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("out") && err.contains("folder"), "{err}");
}

/// The R@1, median fix error and refined share of an eval report.
fn summary(report: &serde_json::Value) -> (f64, f64, f64) {
    (
        report["recall"]["1"].as_f64().unwrap(),
        report["error_m"]["median"].as_f64().unwrap(),
        report["refined_share"].as_f64().unwrap(),
    )
}

/// Fixes of `kind` in `reports`, with every stated sigma and protection level multiplied
/// by `scale` (1: as stated): their count, the shares within 2 and 3 sigma, and the share
/// whose error exceeds the protection level while integrity is ok (misleading).
fn calibration_of(
    reports: &[&serde_json::Value],
    kind: &str,
    scale: f64,
) -> (usize, f64, f64, f64) {
    let rows: Vec<&serde_json::Value> = reports
        .iter()
        .flat_map(|r| r["rows"].as_array().unwrap())
        .filter(|r| r["accuracy"]["fix_kind"] == kind)
        .collect();
    let n = rows.len() as f64;
    let z = |r: &serde_json::Value| r["checked"]["normalized"].as_f64().unwrap() / scale;
    let within = |k: f64| rows.iter().filter(|r| z(r) <= k).count() as f64 / n;
    let misleading = rows
        .iter()
        .filter(|r| r["accuracy"]["integrity"] == "ok")
        .filter(|r| {
            r["error_m"].as_f64().unwrap() > scale * r["checked"]["protection_m"].as_f64().unwrap()
        })
        .count() as f64
        / n;
    (rows.len(), within(2.0), within(3.0), misleading)
}

/// The refined fixes of `reports` hold regression floors of their calibration (below the
/// 86.5% / 98.9% a circular normal puts within 2 / 3 sigma: docs/measurements/2026-12-22-
/// accuracy.md has what these sets measure) and are misleading at most `max_mi`; the same
/// fixes made overconfident on purpose (sigmas halved) fail the same floors.
fn assert_calibrated(reports: &[&serde_json::Value], within2: f64, within3: f64, max_mi: f64) {
    let (n, w2, w3, mi) = calibration_of(reports, "refined", 1.0);
    eprintln!(
        "refined: {n} fixes, within 2 sigma {w2:.2}, within 3 sigma {w3:.2}, misleading {mi:.3}"
    );
    assert!(n >= 10, "{n} refined fixes");
    assert!(
        w2 >= within2 && w3 >= within3,
        "within 2/3 sigma {w2:.2}/{w3:.2}"
    );
    assert!(mi <= max_mi, "misleading {mi:.3}");
    let (_, w2, w3, mi) = calibration_of(reports, "refined", 0.5);
    assert!(
        w2 < within2 || w3 < within3 || mi > max_mi,
        "halved sigmas pass too: {w2:.2}/{w3:.2}, misleading {mi:.3}"
    );
    // The report's own figures are the rows'.
    let g = &reports[0]["calibration"]["refined"];
    let (_, w2, w3, _) = calibration_of(&reports[..1], "refined", 1.0);
    assert!((g["within_2_sigma"].as_f64().unwrap() - w2).abs() < 1e-9);
    assert!((g["within_3_sigma"].as_f64().unwrap() - w3).abs() < 1e-9);
}

/// Places a patch fit left open (its first place against a rival with nearly as many
/// inliers) are decided by orientation correlation in `reports`: at least two such fixes,
/// mostly at the right place (their median error within 5 m), each `suspect` as
/// `contested` with a sigma that spans the open places (beyond 10 m).
fn assert_contests_decided(reports: &[&serde_json::Value]) {
    let won: Vec<&serde_json::Value> = reports
        .iter()
        .flat_map(|r| r["rows"].as_array().unwrap())
        .filter(|r| r["refinement"]["contested"] == true)
        .collect();
    let errors: Vec<f64> = won.iter().map(|r| r["error_m"].as_f64().unwrap()).collect();
    eprintln!("contested places decided: {errors:?}");
    assert!(won
        .iter()
        .all(|r| r["refinement"]["matcher"] == "correlation"));
    assert!(
        errors.len() >= 2 && util::median(&errors) <= 5.0,
        "{errors:?}"
    );
    for r in &won {
        let a = &r["accuracy"];
        let contested = a["suspect"]
            .as_array()
            .unwrap()
            .iter()
            .any(|s| s == "contested");
        assert!(a["integrity"] == "suspect" && contested, "{a}");
        assert!(r["checked"]["sigma_m"].as_f64().unwrap() > 10.0, "{a}");
    }
}

/// Evaluates the set `dir` (its queries.csv and headings.csv) against `db` with `extra`.
fn eval_set(env: &Env, db: &str, dir: &str, hit_m: &str, extra: &[&str]) -> serde_json::Value {
    let (q, h) = (format!("{dir}/queries.csv"), format!("{dir}/headings.csv"));
    let mut a = vec![
        "eval",
        "--db",
        db,
        "--queries",
        &q,
        "--headings",
        &h,
        "--hit-m",
        hit_m,
        "--json",
        "-",
    ];
    a.extend(extra);
    env.json_lines(&a).remove(0)
}

/// Cuts `n` queries from `mosaic` into `dir` and evaluates them against `db`: north-up with
/// the heading known, or at random headings the localizer must find (8 tried).
#[allow(clippy::too_many_arguments)]
fn cross_epoch_eval(
    env: &Env,
    db: &str,
    mosaic: &str,
    dir: &str,
    north: bool,
    n: &str,
    hit_m: &str,
    seed: &str,
) -> serde_json::Value {
    let heading = if north { "north" } else { "random" };
    let cut = env.json_lines(&[
        "cut-queries",
        "--mosaic",
        mosaic,
        "--db",
        db,
        "--n",
        n,
        "--heading",
        heading,
        "--seed",
        seed,
        "-o",
        dir,
        "--json",
    ]);
    let footprint = cut[0]["footprint_m"].as_f64().unwrap().to_string();
    let mode: &[&str] = if north {
        &["--known-headings"]
    } else {
        &["--rotations", "8"]
    };
    eval_set(
        env,
        db,
        dir,
        hit_m,
        &[&["--footprint-m", &footprint], mode].concat(),
    )
}

/// Cuts 20 queries from `mosaic` through the camera (`flags`: cut-queries' camera flags)
/// into `dir` at `heading` and evaluates them with their told footprints, the heading known
/// (`eval` gets `extra` as well).
#[allow(clippy::too_many_arguments)]
fn camera_eval(
    env: &Env,
    db: &str,
    mosaic: &str,
    dir: &str,
    heading: &str,
    flags: &[&str],
    extra: &[&str],
    seed: &str,
) -> serde_json::Value {
    let mut cut = vec![
        "cut-queries",
        "--mosaic",
        mosaic,
        "--db",
        db,
        "--n",
        "20",
        "--heading",
        heading,
        "--seed",
        seed,
        "-o",
        dir,
        "--quiet",
    ];
    cut.extend(flags);
    env.ok(&cut);
    let f = format!("{dir}/footprints.csv");
    let known = ["--known-headings", "--footprints", &f];
    eval_set(env, db, dir, "20", &[&known[..], extra].concat())
}

/// NAIP farmland: a gallery of 2009 and 2014 adapted on those two epochs, queries from 2020
/// (an epoch neither in the gallery nor fitted). The landed baseline found about 15% of
/// such queries; the floors are far above it and below what this measures (README).
#[test]
fn naip_queries_from_another_year_are_found_after_adapt() {
    let env = Env::new();
    let db = env.path("naip.sqlite");
    let dbs = db.to_str().unwrap();
    env.ok(&[
        "build",
        "--db",
        dbs,
        "--mosaic",
        &format!("{}@2009", util::naip(2009)),
        "--mosaic",
        &format!("{}@2014", util::naip(2014)),
        "--zoom",
        "15",
        "--tile-px",
        "256",
        "--scales",
        "1",
        "--spacing-m",
        "300",
        "--quiet",
    ]);
    let a = env
        .json_lines(&["adapt", "--db", dbs, "--json", "-q"])
        .remove(0);
    assert_eq!(
        a["fitted_on"]["epochs"],
        serde_json::json!(["2009", "2014"])
    );
    assert_eq!(
        a["embed"]["embedded"].as_u64(),
        a["fitted_on"]["tiles"].as_u64()
    );
    // The adapted model is the gallery's default now.
    let info: serde_json::Value =
        serde_json::from_str(&env.ok(&["info", "--db", dbs, "--json"])).unwrap();
    let model = info["models"]
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["id"] == a["model"])
        .expect("the adapted model in info");
    assert_eq!(model["fitted_on"], a["fitted_on"]);
    let text = env.ok(&["info", "--db", dbs]);
    assert!(text.contains("on epochs 2009, 2014"), "{text}");
    let m2020 = util::naip(2020);
    let north = cross_epoch_eval(&env, dbs, &m2020, "n", true, "20", "300", "7");
    // The report says what the model saw: 2020 is not among its epochs.
    assert_eq!(north["fitted_on"], a["fitted_on"]);
    let (r1, med, refined) = summary(&north);
    eprintln!("naip 2020 north-up: R@1 {r1:.2}, median {med:.1} m, refined {refined:.2}");
    assert!(r1 >= 0.7, "R@1 {r1}");
    assert!(med <= 30.0, "median {med} m");
    let rot = cross_epoch_eval(&env, dbs, &m2020, "r", false, "20", "300", "8");
    let (r1, med, _) = summary(&rot);
    eprintln!("naip 2020 random heading: R@1 {r1:.2}, median {med:.1} m");
    assert!(r1 >= 0.5, "R@1 {r1}");
    // The verified heading of a found query is its true heading.
    let good: Vec<f64> = rot["rows"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|r| r["rerank"]["best"].is_object())
        .filter_map(|r| r["heading_error_deg"].as_f64())
        .collect();
    assert!(!good.is_empty() && util::median(&good) < 5.0, "{good:?}");
    assert_calibrated(&[&north, &rot], 0.5, 0.8, 0.1);
}

/// xBD Joplin: a 2009 QuickBird gallery (one epoch: VLAD on its own vocabulary), queries
/// from WorldView-2 in 2011 after a tornado (another sensor, another year).
#[test]
fn xbd_queries_from_another_sensor_and_year_are_found_after_adapt() {
    let env = Env::new();
    let db = env.path("xbd.sqlite");
    let dbs = db.to_str().unwrap();
    let pre = util::data("xbd_joplin/joplin-tornado_00000000_pre.tif");
    let post = util::data("xbd_joplin/joplin-tornado_00000000_post.tif");
    env.ok(&[
        "build",
        "--db",
        dbs,
        "--mosaic",
        &format!("{}@2009", pre.display()),
        "--zoom",
        "18",
        "--tile-px",
        "224",
        "--scales",
        "1",
        "--spacing-m",
        "20",
        "--quiet",
    ]);
    let a = env
        .json_lines(&["adapt", "--db", dbs, "--json", "-q"])
        .remove(0);
    assert_eq!(a["fitted_on"]["epochs"], serde_json::json!(["2009"]));
    let post = post.display().to_string();
    let north = cross_epoch_eval(&env, dbs, &post, "n", true, "20", "20", "3");
    let (r1, med, refined) = summary(&north);
    eprintln!("xbd 2011 north-up: R@1 {r1:.2}, median {med:.1} m, refined {refined:.2}");
    assert!(r1 >= 0.45, "R@1 {r1}");
    assert!(med <= 15.0, "median {med} m");
    let rot = cross_epoch_eval(&env, dbs, &post, "r", false, "20", "20", "4");
    let (r1, med, _) = summary(&rot);
    eprintln!("xbd 2011 random heading: R@1 {r1:.2}, median {med:.1} m");
    assert!(r1 >= 0.25, "R@1 {r1}");
    assert_calibrated(&[&north, &rot], 0.5, 0.8, 0.1);
    assert_contests_decided(&[&north, &rot]);
    // Through the camera (the north-up set's places, tilted up to 10 degrees, footprint
    // told within 15%, photometric jitter): found about as often, the stated error honest.
    // The attitude the localizer may be told is off by up to a degree (drawn after all
    // else: the frames are those of a camera without it).
    let camera = [
        "--tilt-deg",
        "10",
        "--footprint-error",
        "15",
        "--photometric",
        "--look-error",
        "1",
    ];
    let cam = camera_eval(
        &env,
        dbs,
        &post,
        "c",
        "north",
        &camera,
        &["--hfov-deg", "70", "--max-tilt-deg", "20"],
        "3",
    );
    let (c1, med, _) = summary(&cam);
    eprintln!("xbd 2011 camera: R@1 {c1:.2}, median {med:.1} m");
    assert!(c1 >= CAMERA_R1_FLOOR, "R@1 {c1}");
    // Every fix, refined or not: the pose the matches leave open widens the sigma of a photo
    // whose attitude is unknown.
    let all = &cam["calibration"]["all"];
    eprintln!(
        "xbd 2011 camera: {} fixes, within 2 sigma {}",
        all["fixes"], all["within_2_sigma"]
    );
    assert!(all["fixes"].as_u64().unwrap() >= 15, "{all}");
    assert!(
        all["within_2_sigma"].as_f64().unwrap() >= CAMERA_WITHIN_2_SIGMA,
        "{all}"
    );
    // The same frames with their attitude told: turned to nadir, fixed at the camera's
    // nadir rather than at their centres' ground (7-9 m from it at this tilt and height).
    let looked = eval_set(
        &env,
        dbs,
        "c",
        "20",
        &[
            "--known-headings",
            "--footprints",
            "c/footprints.csv",
            "--hfov-deg",
            "70",
            "--looks",
            "c/looks.csv",
            "--look-sigma-deg",
            "0.6",
        ],
    );
    let (l1, lmed, _) = summary(&looked);
    let (w5, c5) = (
        looked["ma_fused"]["5"].as_f64().unwrap(),
        cam["ma_fused"]["5"].as_f64().unwrap(),
    );
    eprintln!("xbd 2011 camera, attitude told: R@1 {l1:.2}, median {lmed:.1} m, within 5 m {w5:.2} (unknown: {c5:.2})");
    assert!(l1 >= CAMERA_R1_FLOOR, "R@1 {l1}");
    assert!(
        w5 >= LOOKED_WITHIN_5M_FLOOR && w5 > c5,
        "within 5 m {w5} (attitude unknown {c5})"
    );
    let all = &looked["calibration"]["all"];
    assert!(
        all["within_2_sigma"].as_f64().unwrap() >= CAMERA_WITHIN_2_SIGMA,
        "{all}"
    );
    // Rectified frames at random headings, black corners and all: as often found.
    let rect_flags = [&camera[..], &["--rectified"]].concat();
    let rect = camera_eval(&env, dbs, &post, "re", "random", &rect_flags, &[], "3");
    let (r1, med, _) = summary(&rect);
    eprintln!("xbd 2011 rectified: R@1 {r1:.2}, median {med:.1} m");
    assert_eq!(rect["evaluated"], 20, "every rectified frame is located");
    assert!(r1 >= RECTIFIED_R1_FLOOR, "R@1 {r1}");
    // A rerun resumes: nothing fitted again, nothing embedded again.
    let again = env
        .json_lines(&["adapt", "--db", dbs, "--json", "-q"])
        .remove(0);
    assert_eq!(
        (
            again["resumed"].as_bool(),
            again["embed"]["embedded"].as_u64()
        ),
        (Some(true), Some(0))
    );
}

#[test]
fn adapt_bad_input_changes_nothing() {
    let env = Env::new();
    let db = util::small_naip_gallery(&env, 2009, "16", "500");
    let state = util::db_state(Path::new(&db));
    for (args, needle) in [
        (vec!["--epoch", "1999"], "epoch '1999'"),
        // The old spelling, kept as a hidden alias.
        (vec!["--epochs", "2009,1999"], "epoch '1999'"),
        (vec!["--clusters", "1"], "clusters '1'"),
        (
            vec!["--id", "dinov2-vits14-mean"],
            "id 'dinov2-vits14-mean'",
        ),
        (vec!["--whiten", "zca"], "zca"),
    ] {
        let mut a = vec!["adapt", "--db", db.as_str()];
        a.extend(args);
        let out = env.fails(&a);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.lines().filter(|l| l.starts_with("error:")).count() == 1 && err.contains(needle),
            "{a:?}: {err}"
        );
        assert_eq!(
            util::db_state(Path::new(&db)),
            state,
            "{a:?} changed the gallery"
        );
    }
    // Two epochs that share no grid cell: nothing to pair.
    let far = env.path("far.sqlite");
    let fs = far.to_str().unwrap();
    let xbd = util::data("xbd_joplin/joplin-tornado_00000000_pre.tif");
    for m in [
        format!("{}@2009", util::naip(2009)),
        format!("{}@2011", xbd.display()),
    ] {
        let args = [
            "build",
            "--db",
            fs,
            "--mosaic",
            &m,
            "--zoom",
            "16",
            "--tile-px",
            "64",
            "--out-px",
            "32",
            "--spacing-m",
            "100",
            "--quiet",
        ];
        env.ok(&args);
    }
    let state = util::db_state(&far);
    let out = env.fails(&["adapt", "--db", fs]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no epochs to pair"), "{err}");
    assert_eq!(util::db_state(&far), state);
    let out = env.fails(&["adapt", "--db", "missing.sqlite"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("missing.sqlite"));
}
