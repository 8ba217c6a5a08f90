//! `skyfix locate` and `skyfix track` on real photos (Brighton) and on cross-epoch NAIP
//! queries, with regression floors measured on this data (see README).

use std::path::Path;

use serde_json::Value;

use crate::util::{self, Env};

struct Run {
    errors: Vec<f64>,
    sigmas: Vec<f64>,
    rows: Vec<Value>,
}

fn locate_all(env: &Env, db: &Path, extra: &[&str]) -> Run {
    let photos = util::photos_in_footprint();
    let mut args = vec![
        "locate".to_string(),
        "--db".into(),
        db.display().to_string(),
        "--json".into(),
    ];
    args.extend(extra.iter().map(|s| s.to_string()));
    args.extend(photos.iter().map(|(p, _)| p.display().to_string()));
    let a: Vec<&str> = args.iter().map(|s| s.as_str()).collect();
    let rows = env.json_lines(&a);
    assert_eq!(rows.len(), photos.len());
    let mut errors = Vec::new();
    let mut sigmas = Vec::new();
    for (r, (p, (lat, lon))) in rows.iter().zip(&photos) {
        assert_eq!(r["image"], p.display().to_string());
        let e = skyfix::geo::distance_m(
            *lat,
            *lon,
            r["lat"].as_f64().unwrap(),
            r["lon"].as_f64().unwrap(),
        );
        errors.push(e);
        sigmas.push(r["error_m"].as_f64().unwrap());
    }
    Run {
        errors,
        sigmas,
        rows,
    }
}

fn share_within(v: &[f64], m: f64) -> f64 {
    v.iter().filter(|e| **e <= m).count() as f64 / v.len() as f64
}

#[test]
fn brighton_photos_without_gps_prior() {
    let env = Env::new();
    let db = util::brighton_gallery();
    let photos = util::photos_in_footprint();
    assert_eq!(
        photos.len(),
        11,
        "the data README: 11 of 12 photos lie in the footprint"
    );
    // Retrieval alone (the refined fixes are checked below).
    let run = locate_all(&env, &db, &["--no-gps-prior", "--no-refine"]);
    let med = util::median(&run.errors);
    // Random guess: the mean distance from the truth to a gallery tile centre.
    let tiles = env.json_lines(&["tiles", "--db", db.to_str().unwrap(), "--json"]);
    let random: f64 = photos
        .iter()
        .map(|(_, (lat, lon))| {
            tiles
                .iter()
                .map(|t| {
                    skyfix::geo::distance_m(
                        *lat,
                        *lon,
                        t["lat"].as_f64().unwrap(),
                        t["lon"].as_f64().unwrap(),
                    )
                })
                .sum::<f64>()
                / tiles.len() as f64
        })
        .sum::<f64>()
        / photos.len() as f64;
    eprintln!(
        "brighton, no GPS prior: errors {:?}; median {med:.1} m; within 5/10/20 m {:.2}/{:.2}/{:.2}; random guess {random:.1} m",
        run.errors.iter().map(|e| (e * 10.0).round() / 10.0).collect::<Vec<_>>(),
        share_within(&run.errors, 5.0),
        share_within(&run.errors, 10.0),
        share_within(&run.errors, 20.0),
    );
    for r in &run.rows {
        assert_eq!(r["strategy"], "global");
        assert_eq!(r["heading_source"], "xmp");
        assert_eq!(r["refined"], false);
        assert!(r["refinement"].is_null(), "--no-refine tries nothing");
        assert_eq!(r["top"].as_array().unwrap().len(), 10);
        for f in [
            "image",
            "lat",
            "lon",
            "error_m",
            "score",
            "strategy",
            "heading_deg",
            "top",
        ] {
            assert!(!r[f].is_null(), "{f} missing");
        }
    }
    // Fusion beats the top-1 tile centre (measured: 6.1 m against 8.1 m).
    let top1: Vec<f64> = run
        .rows
        .iter()
        .zip(&photos)
        .map(|(r, (_, (lat, lon)))| {
            let t = &r["top"][0];
            skyfix::geo::distance_m(
                *lat,
                *lon,
                t["lat"].as_f64().unwrap(),
                t["lon"].as_f64().unwrap(),
            )
        })
        .collect();
    let med_top1 = util::median(&top1);
    eprintln!("brighton, top-1 tile centre: median {med_top1:.1} m");
    assert!(med < med_top1, "fused {med:.1} m vs top-1 {med_top1:.1} m");
    // Regression floors from the measured run (median 6.1 m, 8 of 11 inside 2 sigma).
    assert!(med < 9.0, "median {med:.1} m");
    assert!(
        random > 3.0 * med,
        "random guess {random:.1} m vs median {med:.1} m"
    );
    assert!(share_within(&run.errors, 20.0) >= 0.6);
    let inside = run
        .errors
        .iter()
        .zip(&run.sigmas)
        .filter(|(e, s)| **e <= 2.0 * **s)
        .count();
    assert!(
        inside * 2 > run.errors.len(),
        "{inside} of {} inside 2 sigma",
        run.errors.len()
    );

    // With refinement (the default): SIFT + RANSAC against the candidates' imagery.
    let refined = locate_all(&env, &db, &["--no-gps-prior"]);
    let rmed = util::median(&refined.errors);
    let n_ref = refined.rows.iter().filter(|r| r["refined"] == true).count();
    let mut heading_err = Vec::new();
    let mut heading_err_axis = Vec::new();
    for ((r, plain), (photo, _)) in refined.rows.iter().zip(&run.rows).zip(&photos) {
        // The retrieval part is unchanged by refinement.
        assert_eq!(r["retrieval"]["lat"], plain["retrieval"]["lat"]);
        assert_eq!(r["retrieval"]["lon"], plain["retrieval"]["lon"]);
        if r["refined"] == true {
            assert_eq!(r["heading_source"], "refined");
            let yaw = skyfix::localize::photo::read_meta(&std::fs::read(photo).unwrap())
                .yaw_deg
                .unwrap();
            let e = skyfix::eval::run::angle_between(r["heading_deg"].as_f64().unwrap(), yaw);
            heading_err.push(e);
            heading_err_axis.push(e.min(180.0 - e));
            assert!(r["refinement"]["result"]["inliers"].as_u64().unwrap() >= 15);
        } else {
            // The fallback: the retrieval fix, said so, moved from the photo's centre to
            // the camera's nadir by its gimbal pitch (-89.9 degrees: 7 cm at 40 m).
            let f = |v: &serde_json::Value| v.as_f64().unwrap();
            let moved = skyfix::geo::distance_m(
                f(&r["lat"]),
                f(&r["lon"]),
                f(&r["retrieval"]["lat"]),
                f(&r["retrieval"]["lon"]),
            );
            assert!(moved < 0.2, "{moved} m from the retrieval fix");
            assert!(r["refinement"]["result"].is_null());
        }
    }
    eprintln!(
        "brighton refined: {n_ref} of {} refined; errors {:?}; median {rmed:.1} m (retrieval {med:.1} m); within 5/10 m {:.2}/{:.2}; heading error vs XMP yaw {:?} (modulo 180: median {:.1} deg)",
        refined.errors.len(),
        refined.errors.iter().map(|e| (e * 10.0).round() / 10.0).collect::<Vec<_>>(),
        share_within(&refined.errors, 5.0),
        share_within(&refined.errors, 10.0),
        heading_err.iter().map(|e| e.round()).collect::<Vec<_>>(),
        util::median(&heading_err_axis),
    );
    // Regression floors from the measured run (7 of 11 refined, median 2.2 m; the refined
    // headings are within 5 degrees of the XMP yaw or of its opposite, see README).
    assert!(n_ref >= 6, "{n_ref} refined");
    assert!(rmed < 4.0, "refined median {rmed:.1} m");
    assert!(share_within(&refined.errors, 10.0) >= 0.6);
    assert!(
        heading_err_axis.iter().all(|e| *e < 10.0),
        "{heading_err_axis:?}"
    );
}

#[test]
fn brighton_with_gps_prior_and_fallback() {
    let env = Env::new();
    let db = util::brighton_gallery();
    // The EXIF GPS as the prior of a 30 m neighbour search.
    let run = locate_all(&env, &db, &["--radius-m", "30"]);
    let med = util::median(&run.errors);
    eprintln!(
        "brighton, GPS prior 30 m: median {med:.1} m; within 5/10/20 m {:.2}/{:.2}/{:.2}",
        share_within(&run.errors, 5.0),
        share_within(&run.errors, 10.0),
        share_within(&run.errors, 20.0)
    );
    for r in &run.rows {
        assert_eq!(r["strategy"], "neighbor");
        assert_eq!(r["prior"]["source"], "gps");
        // Never the GPS itself: the answer is a gallery position.
        assert!(r["lat"] != r["prior"]["lat"] || r["lon"] != r["prior"]["lon"]);
    }
    assert!(med < 8.0, "median {med:.1} m");
    assert!(share_within(&run.errors, 20.0) >= 0.75);

    // A prior far outside the gallery: nothing in range, a global search instead.
    let p = util::brighton_photos()[5].display().to_string();
    let out = env
        .cmd(&[
            "locate",
            "--db",
            db.to_str().unwrap(),
            "--strategy",
            "neighbor",
            "--near",
            "46.9,-92.1",
            "--json",
            &p,
        ])
        .output()
        .unwrap();
    let r: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["strategy"], "global-fallback");
    assert_eq!(r["prior"]["source"], "near");
    // ... and it says so, with the distance.
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("warning: ")
            && err.contains("near prior 46.900000,-92.100000 is ")
            && err.contains(" km from the gallery's area"),
        "{err}"
    );
    // Without a prior, neighbor cannot run either.
    let r = &env.json_lines(&[
        "locate",
        "--db",
        db.to_str().unwrap(),
        "--strategy",
        "neighbor",
        "--no-gps-prior",
        "--json",
        &p,
    ])[0];
    assert_eq!(r["strategy"], "global-fallback");
}

/// A refinement stops when its next window would overrun `--refine-budget-ms`, and a photo
/// located again in the same process matches against the cached windows, with the same fix.
#[test]
fn refinement_keeps_its_budget_and_reuses_windows() {
    let env = Env::new();
    let db = util::brighton_gallery();
    let dbs = db.to_str().unwrap();
    // DJI_0027 refines only at its fourth candidate (README).
    let p = util::brighton_photos()[8].display().to_string();
    let locate = |budget: &str| {
        env.json_lines(&[
            "locate",
            "--db",
            dbs,
            "--no-gps-prior",
            "--refine-budget-ms",
            budget,
            "--json",
            &p,
            &p,
        ])
    };
    let rows = locate("0");
    let (a, b) = (&rows[0]["refinement"], &rows[1]["refinement"]);
    assert!(a["windows"].as_u64().unwrap() >= 2, "{a}");
    assert!(a["stopped"].is_null(), "{a}");
    assert_eq!(a["cached_windows"], 0, "{a}");
    assert_eq!(b["cached_windows"], b["windows"], "{b}");
    assert_eq!(a["best_inliers"], b["best_inliers"]);
    assert_eq!(rows[0]["lat"], rows[1]["lat"]);
    assert_eq!(rows[0]["lon"], rows[1]["lon"]);
    // One millisecond: the first window only.
    let r = &locate("1")[0]["refinement"];
    assert_eq!(r["windows"], 1, "{r}");
    assert_eq!(r["stopped"], "budget", "{r}");
    let out = env.fails(&["locate", "--db", dbs, "--refine-budget-ms=-5", &p]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("refine-budget-ms"));
}

/// A candidate's window that cuts part of the photo off gives a weak fit: refinement then
/// centres one more window where that fit put the photo and matches there as guided by it.
/// DJI_0023's first candidate lies 33 m off, and its window's fit (15 inliers, README) is
/// below `--min-inliers 20`; the re-centred window's is not, and lands within metres of the
/// EXIF GPS.
#[test]
fn a_weak_fit_gets_a_window_centred_on_it() {
    let env = Env::new();
    let db = util::brighton_gallery();
    let photo = &util::brighton_photos()[5];
    let p = photo.display().to_string();
    // One candidate, no GPS prior, and `extra`.
    let locate = |extra: &[&str]| {
        let mut args = vec![
            "locate",
            "--db",
            db.to_str().unwrap(),
            "--no-gps-prior",
            "--refine-candidates",
            "1",
            "--json",
        ];
        args.extend_from_slice(extra);
        args.push(&p);
        env.json_lines(&args).remove(0)
    };
    let r = &locate(&["--min-inliers", "20"]);
    let a = &r["refinement"];
    assert_eq!(a["recentred"], true, "{a}");
    assert_eq!(a["windows"], 2, "{a}");
    assert_eq!(r["refined"], true, "{r}");
    assert!(a["result"]["inliers"].as_u64().unwrap() >= 20, "{a}");
    let (lat, lon) = util::gdal_gps(photo);
    let e = skyfix::geo::distance_m(
        lat,
        lon,
        r["lat"].as_f64().unwrap(),
        r["lon"].as_f64().unwrap(),
    );
    // Measured: 0.7 m.
    assert!(e < 3.0, "{e:.1} m from the EXIF GPS");
    // A first window whose fit passes is the only one (it holds 14-15 inliers).
    let r = &locate(&["--min-inliers", "12"]);
    assert_eq!(r["refinement"]["recentred"], false, "{r}");
    assert_eq!(r["refinement"]["windows"], 1, "{r}");
    assert_eq!(r["refined"], true, "{r}");
}

#[test]
fn locate_formats_and_bad_images() {
    let env = Env::new();
    let db = util::brighton_gallery();
    let dbs = db.to_str().unwrap();
    let good = util::brighton_photos()[3].display().to_string();
    let empty = env.path("empty.jpg");
    std::fs::write(&empty, b"").unwrap();
    let text = env.path("notes.jpg");
    std::fs::write(&text, b"not an image").unwrap();
    let missing = env.path("missing.jpg");
    // One error line per bad image, the good one still located, exit 1 at the end.
    let out = env
        .cmd(&[
            "locate",
            "--db",
            dbs,
            "--json",
            empty.to_str().unwrap(),
            &good,
            text.to_str().unwrap(),
            missing.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(stdout.lines().count(), 1);
    let r: Value = serde_json::from_str(stdout.lines().next().unwrap()).unwrap();
    assert_eq!(r["image"], good);
    let err = String::from_utf8_lossy(&out.stderr);
    let lines: Vec<&str> = err.lines().collect();
    assert_eq!(lines.len(), 4, "{err}");
    assert!(
        lines[0].contains("empty.jpg")
            && lines[1].contains("notes.jpg")
            && lines[2].contains("missing.jpg")
    );
    assert!(lines[3].contains("3 of 4"));

    // GeoJSON: a FeatureCollection of points (lon, lat order).
    let gj: Value =
        serde_json::from_str(&env.ok(&["locate", "--db", dbs, "--format", "geojson", &good]))
            .unwrap();
    assert_eq!(gj["type"], "FeatureCollection");
    let c = &gj["features"][0]["geometry"]["coordinates"];
    assert!(c[0].as_f64().unwrap() < -91.0 && c[1].as_f64().unwrap() > 46.0);
    let csv = env.ok(&["locate", "--db", dbs, "--format", "csv", &good]);
    let mut lines = csv.lines();
    assert_eq!(
        lines.next().unwrap(),
        "image,lat,lon,error_m,score,strategy,heading_deg,scale,refined,integrity,protection_m"
    );
    assert_eq!(lines.next().unwrap().split(',').count(), 11);

    // A gallery without embeddings: a clear error.
    let bare = env.path("bare.sqlite");
    env.ok(&[
        "build",
        "--db",
        bare.to_str().unwrap(),
        "--mosaic",
        &format!("{}@2016", util::brighton_ortho()),
        "--tile-px",
        "256",
        "--spacing-m",
        "20",
        "--scales",
        "1",
        "--quiet",
    ]);
    let out = env.fails(&["locate", "--db", bare.to_str().unwrap(), &good]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no embeddings"), "{err}");
}

#[test]
fn exif_and_xmp_are_read_like_gdal_reads_them() {
    for p in util::brighton_photos() {
        let m = skyfix::localize::photo::read_meta_file(&p).unwrap();
        let (lat, lon) = util::gdal_gps(&p);
        let (la, lo) = m.gps.unwrap();
        assert!((la - lat).abs() < 1e-9 && (lo - lon).abs() < 1e-9);
        assert!((m.relative_altitude_m.unwrap() - 40.0).abs() < 0.5);
        assert_eq!(m.focal_35mm, Some(20.0));
        assert!(m.yaw_deg.is_some());
        // DJI_0022 was taken at 2016:06:23 16:32:27 (EXIF DateTimeOriginal).
        if p.ends_with("DJI_0022.JPG") {
            assert_eq!(m.time_s, Some(1466699547.0));
        }
        assert!((m.pitch_deg.unwrap() + 90.0).abs() < 0.5);
    }
}

#[test]
fn track_brighton_flight_in_capture_order() {
    let env = Env::new();
    let db = util::brighton_gallery();
    // A folder of the photos in the footprint, named so that name order != capture order.
    let dir = env.path("flight");
    std::fs::create_dir(&dir).unwrap();
    let photos = util::photos_in_footprint();
    for (i, (p, _)) in photos.iter().enumerate() {
        std::fs::copy(
            p,
            dir.join(format!(
                "{:02}_{}",
                99 - i,
                p.file_name().unwrap().to_string_lossy()
            )),
        )
        .unwrap();
    }
    let rows = env.json_lines(&[
        "track",
        "--db",
        db.to_str().unwrap(),
        "--flight",
        dir.to_str().unwrap(),
        "--no-gps-prior",
        "--json",
    ]);
    assert_eq!(rows.len(), photos.len());
    // Capture order: times ascend, and the frames are the DJI numbers in order.
    for w in rows.windows(2) {
        assert!(w[0]["time_s"].as_f64() <= w[1]["time_s"].as_f64());
    }
    let names: Vec<String> = rows
        .iter()
        .map(|r| {
            r["image"]
                .as_str()
                .unwrap()
                .rsplit('_')
                .next()
                .unwrap()
                .to_string()
        })
        .collect();
    let mut sorted = names.clone();
    sorted.sort();
    assert_eq!(names, sorted);
    let mut errors = Vec::new();
    for (r, (_, (lat, lon))) in rows.iter().zip(&photos) {
        errors.push(skyfix::geo::distance_m(
            *lat,
            *lon,
            r["lat"].as_f64().unwrap(),
            r["lon"].as_f64().unwrap(),
        ));
    }
    let lost = rows.iter().filter(|r| r["lost"] == true).count();
    let neighbor = rows.iter().filter(|r| r["strategy"] == "neighbor").count();
    let med = util::median(&errors);
    eprintln!(
        "track: median {med:.1} m, {lost} lost, {neighbor} neighbour fixes, errors {errors:.1?}"
    );
    // Continuous: the first frame is global, the rest follow the motion prior.
    assert_eq!(rows[0]["strategy"], "global");
    assert!(neighbor + 1 >= rows.len() - 1, "{neighbor} neighbour fixes");
    assert!(lost <= 1, "{lost} frames lost");
    assert!(med < 12.0, "median {med:.1} m");

    // GeoJSON: one LineString of the fixes plus a point per frame.
    let gj: Value = serde_json::from_str(&env.ok(&[
        "track",
        "--db",
        db.to_str().unwrap(),
        "--flight",
        dir.to_str().unwrap(),
        "--no-gps-prior",
    ]))
    .unwrap();
    let f = gj["features"].as_array().unwrap();
    assert_eq!(f[0]["geometry"]["type"], "LineString");
    assert_eq!(
        f[0]["geometry"]["coordinates"].as_array().unwrap().len(),
        photos.len() - lost
    );
    assert_eq!(f.len(), photos.len() + 1);

    // A CSV flight with truth: path,lat,lon.
    let csv = env.path("flight.csv");
    let mut text = String::from("path,lat,lon\n");
    for (p, (lat, lon)) in &photos {
        text.push_str(&format!("{},{lat},{lon}\n", p.display()));
    }
    std::fs::write(&csv, text).unwrap();
    let rows = env.json_lines(&[
        "track",
        "--db",
        db.to_str().unwrap(),
        "--flight",
        csv.to_str().unwrap(),
        "--no-gps-prior",
        "--json",
    ]);
    let te: Vec<f64> = rows
        .iter()
        .map(|r| r["truth_error_m"].as_f64().unwrap())
        .collect();
    assert!((util::median(&te) - med).abs() < 1e-6);
}

/// A query "photo" cut from a mosaic with GDAL: `px` square, `width_m` of ground, centred at
/// (lat, lon), its top edge facing `heading` degrees (a rotated geotransform in EPSG:3857).
fn cut_query(
    mosaic: &str,
    lat: f64,
    lon: f64,
    width_m: f64,
    heading: f64,
    px: usize,
) -> image::RgbImage {
    use gdal::spatial_ref::SpatialRef;
    let src = gdal::Dataset::open(mosaic).unwrap();
    let drv = gdal::DriverManager::get_driver_by_name("MEM").unwrap();
    let mut dst = drv.create_with_band_type::<u8, _>("", px, px, 3).unwrap();
    let (x, y) = skyfix::geo::to_mercator(lat, lon);
    let ps = width_m / lat.to_radians().cos() / px as f64;
    let (s, c) = heading.to_radians().sin_cos();
    let (a, b, d, e) = (ps * c, -ps * s, -ps * s, -ps * c);
    let half = px as f64 / 2.0;
    let gt = [x - a * half - d * half, a, d, y - b * half - e * half, b, e];
    dst.set_geo_transform(&gt).unwrap();
    dst.set_spatial_ref(&SpatialRef::from_epsg(3857).unwrap())
        .unwrap();
    gdal::raster::reproject(&src, &dst).unwrap();
    let bands: Vec<Vec<u8>> = (1..=3)
        .map(|i| {
            dst.rasterband(i)
                .unwrap()
                .read_as::<u8>((0, 0), (px, px), (px, px), None)
                .unwrap()
                .data()
                .to_vec()
        })
        .collect();
    let raw: Vec<u8> = (0..px * px)
        .flat_map(|i| [bands[0][i], bands[1][i], bands[2][i]])
        .collect();
    image::RgbImage::from_raw(px as u32, px as u32, raw).unwrap()
}

#[test]
fn naip_cross_epoch_queries() {
    let env = Env::new();
    // Gallery from 2009; queries from 2020, eleven years later.
    let args: Vec<String> = [
        "--mosaic",
        &format!("{}@2009", util::naip(2009)),
        "--zoom",
        "15",
        "--tile-px",
        "256",
        "--scales",
        "1",
        "--spacing-m",
        "200",
        "--model",
        "default",
        "--quiet",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let db = util::shared_gallery("naip2009", &args);
    let tiles = env.json_lines(&["tiles", "--db", db.to_str().unwrap(), "--json"]);
    let width = tiles[0]["width_m"].as_f64().unwrap();
    let (min_lat, max_lat) = tiles
        .iter()
        .map(|t| t["lat"].as_f64().unwrap())
        .fold((90.0f64, -90.0f64), |a, v| (a.0.min(v), a.1.max(v)));
    let (min_lon, max_lon) = tiles
        .iter()
        .map(|t| t["lon"].as_f64().unwrap())
        .fold((180.0f64, -180.0f64), |a, v| (a.0.min(v), a.1.max(v)));
    // Seeded queries: random centres inside the gallery's centres, random headings.
    let mut seed: u64 = 20200831;
    let mut rnd = || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        (seed >> 11) as f64 / (1u64 << 53) as f64
    };
    let n = 16;
    let mut paths = Vec::new();
    let mut truth = Vec::new();
    for i in 0..n {
        let lat = min_lat + rnd() * (max_lat - min_lat);
        let lon = min_lon + rnd() * (max_lon - min_lon);
        let heading = rnd() * 360.0;
        let img = cut_query(&util::naip(2020), lat, lon, width, heading, 256);
        let p = env.path(&format!("q{i}.png"));
        img.save(&p).unwrap();
        paths.push(p.display().to_string());
        truth.push((lat, lon));
    }
    let mut a = vec![
        "locate",
        "--db",
        db.to_str().unwrap(),
        "--json",
        "--rotations",
        "4",
    ];
    a.extend(paths.iter().map(|s| s.as_str()));
    let rows = env.json_lines(&a);
    assert_eq!(rows.len(), n);
    let mut hits = 0;
    let mut errors = Vec::new();
    let mut random = Vec::new();
    for (r, (lat, lon)) in rows.iter().zip(&truth) {
        assert_eq!(r["heading_source"], "rotations");
        let t = &r["top"][0];
        let d1 = skyfix::geo::distance_m(
            *lat,
            *lon,
            t["lat"].as_f64().unwrap(),
            t["lon"].as_f64().unwrap(),
        );
        hits += (d1 <= 200.0) as usize;
        errors.push(skyfix::geo::distance_m(
            *lat,
            *lon,
            r["lat"].as_f64().unwrap(),
            r["lon"].as_f64().unwrap(),
        ));
        random.push(
            tiles
                .iter()
                .map(|t| {
                    skyfix::geo::distance_m(
                        *lat,
                        *lon,
                        t["lat"].as_f64().unwrap(),
                        t["lon"].as_f64().unwrap(),
                    )
                })
                .sum::<f64>()
                / tiles.len() as f64,
        );
    }
    let r1 = hits as f64 / n as f64;
    let med = util::median(&errors);
    let retrieval: Vec<f64> = rows
        .iter()
        .zip(&truth)
        .map(|(r, (lat, lon))| {
            skyfix::geo::distance_m(
                *lat,
                *lon,
                r["retrieval"]["lat"].as_f64().unwrap(),
                r["retrieval"]["lon"].as_f64().unwrap(),
            )
        })
        .collect();
    let n_ref = rows.iter().filter(|r| r["refined"] == true).count();
    let within = |v: &[f64]| v.iter().filter(|e| **e <= 200.0).count() as f64 / n as f64;
    eprintln!(
        "naip refinement: {n_ref} of {n} refined; median error {med:.0} m refined vs {:.0} m retrieval only; within 200 m {:.2} vs {:.2}",
        util::median(&retrieval),
        within(&errors),
        within(&retrieval)
    );
    eprintln!(
        "naip 2020 vs 2009 gallery ({} tiles): R@1 {r1:.2} (hit = top-1 within 200 m), median error {med:.0} m, random guess {:.0} m",
        tiles.len(),
        util::median(&random)
    );
    // Farmland changes a lot in eleven years: retrieval is weak here (measured R@1 0.06,
    // median 1539 m against 1963 m for a random guess). The floor: better than chance.
    assert!(
        med < util::median(&random),
        "median {med:.0} m is no better than a random guess"
    );
}
