//! `skyfix features`: refinement features stored in the gallery, and refinement from them
//! (also in an onboard copy without the mosaic), on the real Brighton gallery.

use std::path::Path;

use serde_json::Value;

use crate::util::{self, Env};

/// A copy of the shared Brighton gallery in the test's directory.
fn brighton_copy(env: &Env, name: &str) -> String {
    let db = env.path(name);
    util::copy_gallery(&util::brighton_gallery(), &db);
    db.display().to_string()
}

fn features(env: &Env, db: &str, extra: &[&str]) -> Value {
    let mut args = vec!["features", "--db", db, "--json"];
    args.extend_from_slice(extra);
    let mut v = env.json_lines(&args);
    assert_eq!(v.len(), 1);
    v.remove(0)
}

/// Runs one SQL statement on a gallery (to simulate what a user's run cannot make).
fn sql(db: &str, statement: &str) {
    rusqlite::Connection::open(db)
        .unwrap()
        .execute(statement, [])
        .unwrap();
}

/// Every block of the gallery: (epoch_id, bx, by, count, data).
fn blocks(db: &str) -> Vec<(i64, i64, i64, i64, Vec<u8>)> {
    let c = rusqlite::Connection::open(db).unwrap();
    let mut st = c
        .prepare("SELECT epoch_id, bx, by, count, data FROM feature_blocks ORDER BY 1, 2, 3")
        .unwrap();
    st.query_map([], |r| {
        Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?, r.get(4)?))
    })
    .unwrap()
    .map(|r| r.unwrap())
    .collect()
}

/// `locate --json` of the 11 Brighton photos in the footprint: rows and errors to the truth.
fn locate(env: &Env, db: &str) -> (Vec<Value>, Vec<f64>) {
    let photos = util::photos_in_footprint();
    let mut args = vec![
        "locate".to_string(),
        "--db".into(),
        db.to_string(),
        "--no-gps-prior".into(),
        "--json".into(),
    ];
    args.extend(photos.iter().map(|(p, _)| p.display().to_string()));
    let a: Vec<&str> = args.iter().map(|s| s.as_str()).collect();
    let rows = env.json_lines(&a);
    let errors = rows
        .iter()
        .zip(&photos)
        .map(|(r, (_, (lat, lon)))| {
            skyfix::geo::distance_m(
                *lat,
                *lon,
                r["lat"].as_f64().unwrap(),
                r["lon"].as_f64().unwrap(),
            )
        })
        .collect();
    (rows, errors)
}

#[test]
fn stored_features_refine_like_cut_windows_and_resume() {
    let env = Env::new();
    let db = brighton_copy(&env, "g.sqlite");
    let r = features(&env, &db, &[]);
    let e = &r["epochs"][0];
    assert_eq!(r["epochs"].as_array().unwrap().len(), 1, "{r}");
    assert_eq!(e["epoch"], "2016");
    let n = e["blocks"].as_u64().unwrap();
    assert!(n >= 1, "{r}");
    assert_eq!(e["made"].as_u64().unwrap(), n);
    assert_eq!(e["existing"], 0);
    // The windows' resolution: twice the orthophoto's 0.5 m (coarser than zoom 20).
    assert!((e["res_m"].as_f64().unwrap() - 0.25).abs() < 0.01, "{r}");
    assert!(e["features"].as_u64().unwrap() > 2000, "{r}");
    let first = blocks(&db);
    assert_eq!(first.len() as u64, n);

    // A second run makes nothing and changes nothing, not a byte.
    let state = util::db_state(Path::new(&db));
    let again = features(&env, &db, &[]);
    assert_eq!(util::db_state(Path::new(&db)), state);
    assert_eq!(again["epochs"][0]["made"], 0);
    assert_eq!(again["epochs"][0]["existing"].as_u64().unwrap(), n);
    assert_eq!(blocks(&db), first);

    // A run that stopped part-way (blocks missing, the grid not complete) is resumed: the
    // missing blocks are made again, the same bytes.
    {
        let c = rusqlite::Connection::open(&db).unwrap();
        c.execute(
            "DELETE FROM feature_blocks WHERE rowid IN (SELECT rowid FROM feature_blocks LIMIT 2)",
            [],
        )
        .unwrap();
        c.execute("UPDATE feature_grids SET complete = 0", [])
            .unwrap();
    }
    let info = &env.json_lines(&["info", "--db", &db, "--json"])[0];
    assert_eq!(info["epochs"][0]["features"]["complete"], false, "{info}");
    let resumed = features(&env, &db, &[]);
    assert_eq!(resumed["epochs"][0]["made"].as_u64().unwrap(), 2.min(n));
    assert_eq!(blocks(&db), first);
    let info = &env.json_lines(&["info", "--db", &db, "--json"])[0];
    let f = &info["epochs"][0]["features"];
    assert_eq!(f["complete"], true, "{info}");
    assert_eq!(f["stored_blocks"].as_u64().unwrap(), n);
    assert_eq!(f["features"], e["features"]);
    assert!((f["res_m"].as_f64().unwrap() - e["res_m"].as_f64().unwrap()).abs() < 1e-3);

    // A tile added to the epoch, 200 m north of the others, makes the grid incomplete until
    // features are made again: the same grid (its resolution comes from the mosaic, not
    // from where the tiles are), its blocks kept, the new ones made.
    {
        let c = rusqlite::Connection::open(&db).unwrap();
        c.execute_batch(
            "CREATE TEMP TABLE t AS SELECT * FROM tiles ORDER BY lat DESC LIMIT 1;
             UPDATE temp.t SET id = NULL, row = row + 100000, lat = lat + 0.0018;
             INSERT INTO tiles SELECT * FROM temp.t;",
        )
        .unwrap();
    }
    let info = &env.json_lines(&["info", "--db", &db, "--json"])[0];
    assert_eq!(info["epochs"][0]["features"]["complete"], false, "{info}");
    let grown = features(&env, &db, &[]);
    let g = &grown["epochs"][0];
    let more = g["blocks"].as_u64().unwrap();
    assert!(more > n, "{grown}");
    assert_eq!(g["existing"].as_u64().unwrap(), n, "{grown}");
    assert_eq!(g["made"].as_u64().unwrap(), more - n, "{grown}");
    assert!((g["res_m"].as_f64().unwrap() - e["res_m"].as_f64().unwrap()).abs() < 1e-3);
    let info = &env.json_lines(&["info", "--db", &db, "--json"])[0];
    assert_eq!(info["epochs"][0]["features"]["complete"], true, "{info}");
    sql(&db, "DELETE FROM tiles WHERE row >= 100000");

    // Refinement reads the stored features instead of cutting windows, and finds what it
    // finds with cut windows (measured: 6 of 11 refined, median 2.4 m, against 7 and 2.2 m
    // with cut windows; the photo they differ on had 15 inliers, the threshold).
    let (rows, errors) = locate(&env, &db);
    let refined = rows.iter().filter(|r| r["refined"] == true).count();
    for r in &rows {
        let a = &r["refinement"];
        assert_eq!(
            a["stored_windows"].as_u64().unwrap() + a["cached_windows"].as_u64().unwrap(),
            a["windows"].as_u64().unwrap(),
            "{a}"
        );
    }
    let med = util::median(&errors);
    eprintln!(
        "brighton, stored features: {refined} of 11 refined, errors {:?}, median {med:.1} m",
        errors
            .iter()
            .map(|e| (e * 10.0).round() / 10.0)
            .collect::<Vec<_>>()
    );
    assert!(refined >= 6, "{refined} refined");
    assert!(med < 4.0, "median {med:.1} m");

    // An onboard copy keeps the features its tiles' windows reach and refines from them
    // with its mosaic gone.
    let out = env.path("onboard.sqlite").display().to_string();
    let ex = &env.json_lines(&[
        "export",
        "--db",
        &db,
        "--bbox=-180,-85,180,85",
        "--format",
        "gallery",
        "-o",
        &out,
        "--json",
    ])[0];
    assert_eq!(ex["feature_blocks"].as_u64().unwrap(), n, "{ex}");
    sql(&out, "UPDATE mosaics SET path = '/nonexistent/ortho.tif'");
    let (rows2, errors2) = locate(&env, &out);
    for (a, b) in rows.iter().zip(&rows2) {
        assert_eq!(a["refined"], b["refined"]);
        assert_eq!(a["lat"], b["lat"]);
        assert_eq!(a["lon"], b["lon"]);
    }
    assert_eq!(errors, errors2);
}

#[test]
fn bad_epochs_missing_mosaics_and_other_settings_are_refused() {
    let env = Env::new();
    let db = brighton_copy(&env, "g.sqlite");
    let state = util::db_state(Path::new(&db));
    let out = env.fails(&["features", "--db", &db, "--epoch", "1999"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("'1999'") && err.contains("--epoch"), "{err}");
    assert!(
        err.contains("it has 2016"),
        "the epochs there are named: {err}"
    );
    assert_eq!(util::db_state(Path::new(&db)), state);

    // The mosaic is gone: named, nothing written.
    let moved = brighton_copy(&env, "moved.sqlite");
    sql(&moved, "UPDATE mosaics SET path = '/nonexistent/ortho.tif'");
    let state = util::db_state(Path::new(&moved));
    let out = env.fails(&["features", "--db", &moved]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent/ortho.tif"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert_eq!(util::db_state(Path::new(&moved)), state);

    // Features made by other settings are kept until --replace.
    features(&env, &db, &["--quiet"]);
    let first = blocks(&db);
    sql(
        &db,
        "UPDATE feature_grids SET detector = 'another detector'",
    );
    let state = util::db_state(Path::new(&db));
    let out = env.fails(&["features", "--db", &db]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--replace") && err.contains("another detector"),
        "{err}"
    );
    assert_eq!(util::db_state(Path::new(&db)), state);
    // Features of other settings are not used either: the refinement cuts its windows.
    let (rows, _) = locate(&env, &db);
    assert!(rows.iter().all(|r| r["refinement"]["stored_windows"] == 0));
    let r = features(&env, &db, &["--replace"]);
    assert_eq!(r["epochs"][0]["existing"], 0, "{r}");
    assert_eq!(blocks(&db), first);
}
