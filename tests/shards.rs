//! `skyfix plan`, `build --plan --shard` and `catalog`: a NAIP scene cut into four shards
//! built one by one equals one build of the whole scene.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use crate::util::{self, Env};

/// The plan's grid: zoom 15 (about 4.7 m pixels, the NAIP scene's own), 64 px tiles stored
/// at 32 px, one scale, a 200 m grid, 2.4 km shards: 2 x 2 shards over the 4.4 x 3.4 km
/// scene.
pub const PLAN_GRID: [&str; 12] = [
    "--zoom",
    "15",
    "--tile-px",
    "64",
    "--out-px",
    "32",
    "--spacing-m",
    "200",
    "--scales",
    "1",
    "--shard-km",
    "2.4",
];

/// The plan's arguments after `plan`: the NAIP 2014 epoch, [`PLAN_GRID`], `model`.
pub fn plan_args(model: &str, out: &Path) -> Vec<String> {
    let mut a: Vec<String> = vec![
        "--mosaic".into(),
        format!("{}@2014", util::naip(2014)),
        "--model".into(),
        model.into(),
        "-o".into(),
        out.display().to_string(),
    ];
    a.extend(PLAN_GRID.iter().map(|s| s.to_string()));
    a
}

/// The shared fixture: the plan (default model), its four shards built by hand and the
/// unsharded build of the same plan. Built once per test binary, read-only.
pub struct Shards {
    pub plan: PathBuf,
    pub shards: Vec<PathBuf>,
    pub full: PathBuf,
}

pub fn shards() -> Shards {
    let exe = std::fs::metadata(env!("CARGO_BIN_EXE_skyfix")).unwrap();
    let key = format!("{:?}{}", exe.modified().ok(), exe.len());
    let mut h: u64 = 0xcbf29ce484222325;
    for b in key.bytes() {
        h = (h ^ b as u64).wrapping_mul(0x100000001b3);
    }
    let root = Path::new(env!("CARGO_TARGET_TMPDIR")).join("shards");
    std::fs::create_dir_all(&root).unwrap();
    let dir = root.join(format!("{h:016x}"));
    let s = Shards {
        plan: dir.join("plan.json"),
        shards: (0..4).map(|k| dir.join(format!("{k}.sqlite"))).collect(),
        full: dir.join("full.sqlite"),
    };
    let lock = std::fs::File::create(root.join("lock")).unwrap();
    // SAFETY: flock on an open file descriptor; released when `lock` is dropped.
    unsafe { libc::flock(std::os::fd::AsRawFd::as_raw_fd(&lock), libc::LOCK_EX) };
    if !dir.join("done").exists() {
        let _ = std::fs::remove_dir_all(root.join("building"));
        let tmp = root.join("building");
        std::fs::create_dir_all(&tmp).unwrap();
        let run = |args: &[String]| {
            let out = Command::new(env!("CARGO_BIN_EXE_skyfix"))
                .args(args)
                .current_dir(&tmp)
                .output()
                .unwrap();
            assert!(
                out.status.success(),
                "skyfix {args:?}: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        };
        let plan = tmp.join("plan.json");
        let mut a = vec!["plan".to_string()];
        a.extend(plan_args("default", &plan));
        run(&a);
        let p = plan.display().to_string();
        for k in 0..4 {
            let db = tmp.join(format!("{k}.sqlite")).display().to_string();
            let k = k.to_string();
            run(&strings(&[
                "build", "--plan", &p, "--shard", &k, "--db", &db, "-q",
            ]));
        }
        let full = tmp.join("full.sqlite").display().to_string();
        run(&strings(&["build", "--plan", &p, "--db", &full, "-q"]));
        std::fs::write(tmp.join("done"), "").unwrap();
        for e in std::fs::read_dir(&root).unwrap().flatten() {
            if e.path() != tmp && e.path().is_dir() {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
        std::fs::rename(&tmp, &dir).unwrap();
    }
    drop(lock);
    s
}

pub fn strings(a: &[&str]) -> Vec<String> {
    a.iter().map(|s| s.to_string()).collect()
}

/// (epoch, scale bits, row, col) of a tile.
type Key = (String, u64, i64, i64);

/// A tile's centre (bits of lat, lon), image bytes and vectors (model, bytes).
type Tile = (u64, u64, Vec<u8>, Vec<(String, Vec<u8>)>);

/// Every tile of `db` by its grid key: its centre, image bytes and vectors (model, bytes).
pub fn content(db: &Path) -> BTreeMap<Key, Tile> {
    let c = rusqlite::Connection::open_with_flags(db, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)
        .unwrap();
    let mut st = c
        .prepare(
            "SELECT e.label, t.scale, t.row, t.col, t.lat, t.lon, t.image, t.id
             FROM tiles t JOIN epochs e ON e.id = t.epoch_id",
        )
        .unwrap();
    let mut vectors = c
        .prepare("SELECT model_id, vector FROM embeddings WHERE tile_id = ?1 ORDER BY model_id")
        .unwrap();
    let rows: Vec<_> = st
        .query_map([], |r| {
            Ok((
                (
                    r.get::<_, String>(0)?,
                    r.get::<_, f64>(1)?.to_bits(),
                    r.get(2)?,
                    r.get(3)?,
                ),
                (
                    r.get::<_, f64>(4)?.to_bits(),
                    r.get::<_, f64>(5)?.to_bits(),
                    r.get::<_, Vec<u8>>(6)?,
                ),
                r.get::<_, i64>(7)?,
            ))
        })
        .unwrap()
        .map(Result::unwrap)
        .collect();
    rows.into_iter()
        .map(|(k, (lat, lon, img), id)| {
            let v = vectors
                .query_map([id], |r| Ok((r.get(0)?, r.get(1)?)))
                .unwrap()
                .map(Result::unwrap)
                .collect();
            (k, (lat, lon, img, v))
        })
        .collect()
}

#[test]
fn four_shards_built_one_by_one_equal_one_build_of_the_scene() {
    let s = shards();
    let full = content(&s.full);
    let mut union = BTreeMap::new();
    let mut sum = 0;
    for db in &s.shards {
        let c = content(db);
        assert!(!c.is_empty(), "{} has no tiles", db.display());
        sum += c.len();
        for (k, v) in c {
            if let Some(old) = union.insert(k.clone(), v.clone()) {
                assert!(old == v, "tile {k:?} differs between two shards");
            }
        }
    }
    assert!(
        sum > full.len(),
        "the shards overlap: {sum} vs {}",
        full.len()
    );
    assert_eq!(union.len(), full.len(), "the shards' cells are the scene's");
    for (k, v) in &full {
        let u = &union[k];
        assert!(!v.3.is_empty(), "tile {k:?} is embedded");
        assert!(u == v, "tile {k:?}: the shard's bytes or vectors differ");
    }
    // Each shard is stamped with the plan and marked complete.
    let plan: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&s.plan).unwrap()).unwrap();
    for (k, db) in s.shards.iter().enumerate() {
        let info = Env::new().ok(&["info", "--db", db.to_str().unwrap(), "--json"]);
        let info: serde_json::Value = serde_json::from_str(&info).unwrap();
        assert_eq!(info["shard"]["plan_id"], plan["id"], "{info}");
        assert_eq!(info["shard"]["index"], k, "{info}");
        assert_eq!(info["shard"]["complete"], true, "{info}");
    }
}

#[test]
fn a_plan_lists_its_shards_and_totals() {
    let env = Env::new();
    let plan = env.path("p.json");
    let mut a = vec!["plan".to_string(), "--json".into(), "--dry-run".into()];
    a.extend(plan_args(util::toy().manifest.to_str().unwrap(), &plan));
    let a: Vec<&str> = a.iter().map(String::as_str).collect();
    let p: serde_json::Value = serde_json::from_str(&env.ok(&a)).unwrap();
    assert!(!plan.exists(), "--dry-run writes nothing");
    let shards = p["shards"].as_array().unwrap();
    assert_eq!(shards.len(), 4, "{p}");
    let t = &p["totals"];
    let built: u64 = shards.iter().map(|s| s["cells"][0].as_u64().unwrap()).sum();
    assert_eq!(t["shard_cells"].as_u64().unwrap(), built);
    assert!(t["cells"].as_u64().unwrap() < built, "margins overlap: {t}");
    assert!(t["disk_bytes"].as_u64().unwrap() > 0, "{t}");
    assert!(t["cpu_seconds"].as_f64().unwrap() > 0.0, "{t}");
    assert!(t["embed_s_per_tile"].as_f64().unwrap() > 0.0, "{t}");
    // The cores own disjoint cells; each window is its core grown by the margin.
    let m = p["build"]["margin_cells"].as_i64().unwrap();
    assert!(m >= 1, "{p}");
    for s in shards {
        let (c, w) = (&s["core"], &s["window"]);
        assert_eq!(
            w["rows"][0].as_i64().unwrap(),
            c["rows"][0].as_i64().unwrap() - m
        );
        assert_eq!(
            w["cols"][1].as_i64().unwrap(),
            c["cols"][1].as_i64().unwrap() + m
        );
    }
    // The same flags make the same plan: its id is its content's.
    let again: serde_json::Value = serde_json::from_str(&env.ok(&a)).unwrap();
    assert_eq!(again["id"], p["id"]);
}

/// Runs `args` expecting a failure that leaves `db` as it was; returns stderr.
fn refused(env: &Env, db: &Path, args: &[&str]) -> String {
    let before = util::db_state(db);
    let out = env.fails(args);
    assert_eq!(
        util::db_state(db),
        before,
        "{args:?} changed {}",
        db.display()
    );
    one_line(&out)
}

/// A refused command's stderr, which must be one line.
fn one_line(out: &std::process::Output) -> String {
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
    err
}

#[test]
fn a_shard_refuses_another_plan_an_edited_plan_and_a_shard_out_of_range() {
    let s = shards();
    let env = Env::new();
    let db = env.path("0.sqlite");
    util::copy_gallery(&s.shards[0], &db);
    let d = db.to_str().unwrap();
    // Another plan: the same scene with 3 km shards.
    let other = env.path("other.json");
    let mut a = vec!["plan".to_string()];
    a.extend(plan_args("default", &other));
    *a.last_mut().unwrap() = "3".into();
    let a: Vec<&str> = a.iter().map(String::as_str).collect();
    env.ok(&a);
    let o = other.to_str().unwrap();
    let err = refused(
        &env,
        &db,
        &["build", "--plan", o, "--shard", "0", "--db", d, "-q"],
    );
    assert!(err.contains("plan") && err.contains(d), "{err}");
    // The right plan, another shard.
    let p = s.plan.to_str().unwrap();
    let err = refused(
        &env,
        &db,
        &["build", "--plan", p, "--shard", "1", "--db", d, "-q"],
    );
    assert!(err.contains("shard 0"), "{err}");
    // A plan edited by hand.
    let edited = env.path("edited.json");
    let text = std::fs::read_to_string(&s.plan).unwrap();
    std::fs::write(
        &edited,
        text.replacen("\"margin_cells\": ", "\"margin_cells\": 1", 1),
    )
    .unwrap();
    let e = edited.to_str().unwrap();
    let err = refused(
        &env,
        &db,
        &["build", "--plan", e, "--shard", "0", "--db", d, "-q"],
    );
    assert!(err.contains("edited.json") && err.contains("id"), "{err}");
    // A shard the plan does not have.
    let fresh = env.path("9.sqlite");
    let f = fresh.to_str().unwrap();
    let err = refused(
        &env,
        &fresh,
        &["build", "--plan", p, "--shard", "9", "--db", f, "-q"],
    );
    assert!(err.contains("shard") && err.contains("0..=3"), "{err}");
    assert!(!fresh.exists());
    // Another model than the plan's.
    let toy = util::toy().manifest.display().to_string();
    let err = refused(
        &env,
        &fresh,
        &[
            "build", "--plan", p, "--shard", "1", "--db", f, "--model", &toy, "-q",
        ],
    );
    assert!(err.contains("model") && err.contains("toy"), "{err}");
    // The plan fixes the grid: grid flags beside it are refused by the parser.
    let out = env.fails(&["build", "--plan", p, "--zoom", "16", "--db", f]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("--zoom"));
    let out = env.fails(&["build", "--shard", "0", "--db", f]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("--plan"));
}

/// `catalog` of `shards` into `out`, returning its JSON.
pub fn catalog(env: &Env, out: &Path, shards: &[PathBuf]) -> serde_json::Value {
    let mut a = vec!["catalog".to_string(), "--json".into(), "-o".into()];
    a.push(out.display().to_string());
    a.extend(shards.iter().map(|p| p.display().to_string()));
    let a: Vec<&str> = a.iter().map(String::as_str).collect();
    serde_json::from_str(&env.ok(&a)).unwrap()
}

/// The shared shards, a test folder, and their catalog `r.catalog` in it.
fn catalogued() -> (Shards, Env, PathBuf) {
    let s = shards();
    let env = Env::new();
    let cat = env.path("r.catalog");
    catalog(&env, &cat, &s.shards);
    (s, env, cat)
}

/// `near` on `db` as (lat, lon, epoch, scale, distance) rows, in order.
fn near_rows(env: &Env, db: &Path, lat: f64, lon: f64, how: &[&str]) -> Vec<String> {
    let (la, lo) = (lat.to_string(), lon.to_string());
    let mut a = vec![
        "near",
        "--db",
        db.to_str().unwrap(),
        "--lat",
        &la,
        "--lon",
        &lo,
        "--json",
    ];
    a.extend(how);
    env.json_lines(&a)
        .iter()
        .map(|t| {
            format!(
                "{:.7} {:.7} {} {} {:.3}",
                t["lat"].as_f64().unwrap(),
                t["lon"].as_f64().unwrap(),
                t["epoch"],
                t["scale"],
                t["distance_m"].as_f64().unwrap()
            )
        })
        .collect()
}

/// Tile centres of `s.full` whose cell lies next to the edge of a shard's core, where two
/// shards overlap.
fn edge_centres(s: &Shards) -> Vec<(f64, f64)> {
    let plan: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&s.plan).unwrap()).unwrap();
    let cores: Vec<[i64; 4]> = plan["shards"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            let c = &p["core"];
            let v = |a: &str, i: usize| c[a][i].as_i64().unwrap();
            [v("rows", 0), v("rows", 1), v("cols", 0), v("cols", 1)]
        })
        .collect();
    let near_edge = |r: i64, c: i64| {
        cores.iter().any(|k| {
            let inside = (k[0]..k[1]).contains(&r) && (k[2]..k[3]).contains(&c);
            inside && [r - k[0], k[1] - 1 - r, c - k[2], k[3] - 1 - c].contains(&0)
        })
    };
    content(&s.full)
        .iter()
        .filter(|((_, _, r, c), _)| near_edge(*r, *c))
        .map(|(_, (lat, lon, ..))| (f64::from_bits(*lat), f64::from_bits(*lon)))
        .collect()
}

#[test]
fn a_catalog_of_the_shards_reads_as_the_unsharded_gallery() {
    let s = shards();
    let env = Env::new();
    // The shards copied under the catalog's folder (recorded relative to it), out of order.
    std::fs::create_dir_all(env.path("region/shards")).unwrap();
    let copies: Vec<PathBuf> = [2, 0, 3, 1]
        .iter()
        .map(|&k| {
            let to = env.path(&format!("region/shards/{k}.sqlite"));
            util::copy_gallery(&s.shards[k], &to);
            to
        })
        .collect();
    let cat = env.path("region/r.catalog");
    let c = catalog(&env, &cat, &copies);
    let full_tiles = content(&s.full).len() as u64;
    assert_eq!(c["tiles"].as_u64().unwrap(), full_tiles, "{c}");
    assert_eq!(c["plan_shards"], 4);
    let idx: Vec<u64> = c["shards"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x["index"].as_u64().unwrap())
        .collect();
    assert_eq!(idx, [0, 1, 2, 3]);
    assert_eq!(c["shards"][0]["path"], "shards/0.sqlite");
    // The same shards catalogued from their own folder: the same digest.
    let other = catalog(&env, &env.path("other.catalog"), &s.shards);
    assert_eq!(other["digest"], c["digest"]);
    // Moved with its shards, the catalog still reads them.
    std::fs::rename(env.path("region"), env.path("moved")).unwrap();
    let cat = env.path("moved/r.catalog");
    let info: serde_json::Value =
        serde_json::from_str(&env.ok(&["info", "--db", cat.to_str().unwrap(), "--json"])).unwrap();
    assert_eq!(info["digest"], c["digest"]);
    // Neighbour searches through the catalog give the unsharded gallery's tiles, at points
    // beside the shards' edges too.
    let edges = edge_centres(&s);
    assert!(edges.len() >= 8, "{} points on shard edges", edges.len());
    for (i, &(lat, lon)) in edges.iter().step_by(edges.len() / 8).enumerate() {
        let (lat, lon) = (
            lat + 0.00013 * (i % 3) as f64,
            lon - 0.00021 * (i % 2) as f64,
        );
        for how in [&["--k", "7"][..], &["--radius-m", "450"][..]] {
            let want = near_rows(&env, &s.full, lat, lon, how);
            let got = near_rows(&env, &cat, lat, lon, how);
            assert!(!want.is_empty());
            assert_eq!(got, want, "near {lat},{lon} {how:?}");
        }
    }
    // A command that reads one gallery names the catalog.
    let out = env.fails(&["tiles", "--db", cat.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("catalog") && err.contains("r.catalog"),
        "{err}"
    );
}

/// Runs `catalog` expecting one line of error, and no catalog written.
fn catalog_refused(env: &Env, shards: &[&Path]) -> String {
    let out_path = env.path("refused.catalog");
    let mut a = vec!["catalog", "-o", out_path.to_str().unwrap()];
    a.extend(shards.iter().map(|p| p.to_str().unwrap()));
    let out = env.fails(&a);
    assert!(!out_path.exists(), "{a:?} wrote a catalog");
    one_line(&out)
}

#[test]
fn a_catalog_refuses_a_mix_a_missing_shard_and_one_still_being_built() {
    let s = shards();
    let env = Env::new();
    let sh: Vec<&Path> = s.shards.iter().map(PathBuf::as_path).collect();
    // A missing file.
    let gone = env.path("gone.sqlite");
    let err = catalog_refused(&env, &[sh[0], &gone, sh[2], sh[3]]);
    assert!(err.contains("gone.sqlite"), "{err}");
    // A shard not given: refused, unless --partial.
    let err = catalog_refused(&env, &sh[..3]);
    assert!(
        err.contains("shard 3") && err.contains("--partial"),
        "{err}"
    );
    let p = env.path("partial.catalog");
    let mut a = vec!["catalog", "--json", "--partial", "-o", p.to_str().unwrap()];
    a.extend(sh[..3].iter().map(|p| p.to_str().unwrap()));
    let c: serde_json::Value = serde_json::from_str(&env.ok(&a)).unwrap();
    assert!(
        c["tiles"].as_u64().unwrap() < content(&s.full).len() as u64,
        "{c}"
    );
    // The same shard twice.
    let err = catalog_refused(&env, &[sh[0], sh[1], sh[1], sh[3]]);
    assert!(err.contains("shard 1"), "{err}");
    // A shard still being built: its build has not marked it complete.
    let building = env.path("building.sqlite");
    util::copy_gallery(&s.shards[2], &building);
    rusqlite::Connection::open(&building)
        .unwrap()
        .execute("DELETE FROM gallery WHERE key = 'plan_shard_complete'", [])
        .unwrap();
    let err = catalog_refused(&env, &[sh[0], sh[1], &building, sh[3]]);
    assert!(
        err.contains("building.sqlite") && err.contains("still being built"),
        "{err}"
    );
    // A shard embedded with another model too.
    let toy = util::toy();
    let mixed = env.path("mixed.sqlite");
    util::copy_gallery(&s.shards[1], &mixed);
    let m = toy.manifest.to_str().unwrap();
    env.ok(&["embed", "--db", mixed.to_str().unwrap(), "--model", m, "-q"]);
    let err = catalog_refused(&env, &[sh[0], &mixed, sh[2], sh[3]]);
    assert!(
        err.contains("mixed.sqlite") && err.contains("model"),
        "{err}"
    );
    // A shard of another plan (the same scene in 3 km shards, toy model).
    let other = env.path("other.json");
    let mut a = vec!["plan".to_string()];
    a.extend(plan_args(m, &other));
    *a.last_mut().unwrap() = "3".into();
    let a: Vec<&str> = a.iter().map(String::as_str).collect();
    env.ok(&a);
    let foreign = env.path("foreign.sqlite");
    let (o, f) = (other.to_str().unwrap(), foreign.to_str().unwrap());
    env.ok(&["build", "--plan", o, "--shard", "1", "--db", f, "-q"]);
    let err = catalog_refused(&env, &[sh[0], &foreign, sh[2], sh[3]]);
    assert!(
        err.contains("foreign.sqlite") && err.contains("plan"),
        "{err}"
    );
    // A gallery that is no shard.
    let err = catalog_refused(&env, &[sh[0], &s.full, sh[2], sh[3]]);
    assert!(
        err.contains("full.sqlite") && err.contains("shard"),
        "{err}"
    );
}

/// Tile `id` of `db` written as a query photo, `q{id}.png` in the test's folder.
fn tile_image(env: &Env, db: &Path, id: &str) -> PathBuf {
    let img = env.path(&format!("q{id}.png"));
    let (d, i) = (db.to_str().unwrap(), img.to_str().unwrap());
    env.ok(&["tile", "--db", d, "--id", id, "-o", i]);
    img
}

#[test]
fn an_onboard_gallery_from_the_catalog_equals_one_from_the_unsharded_gallery() {
    let (s, env, cat) = catalogued();
    // A box around the point where the four shards meet, and the whole region.
    let edges = edge_centres(&s);
    let n = edges.len() as f64;
    let lat = edges.iter().map(|e| e.0).sum::<f64>() / n;
    let lon = edges.iter().map(|e| e.1).sum::<f64>() / n;
    let bbox = format!(
        "{},{},{},{}",
        lon - 0.02,
        lat - 0.012,
        lon + 0.02,
        lat + 0.012
    );
    for area in [&["--bbox", bbox.as_str()][..], &[][..]] {
        let (a, b) = (
            env.path("from-catalog.sqlite"),
            env.path("from-full.sqlite"),
        );
        for (db, out) in [(&cat, &a), (&s.full, &b)] {
            let mut args = vec![
                "export",
                "--db",
                db.to_str().unwrap(),
                "--format",
                "gallery",
            ];
            args.extend(["--force", "-q", "-o", out.to_str().unwrap()]);
            args.extend(area);
            env.ok(&args);
        }
        let (got, want) = (content(&a), content(&b));
        assert!(want.len() > 20, "{area:?}: {} tiles", want.len());
        assert_eq!(got.len(), want.len(), "{area:?}: the overlaps count once");
        assert!(got == want, "{area:?}: the tiles, bytes or vectors differ");
        let info: serde_json::Value =
            serde_json::from_str(&env.ok(&["info", "--db", a.to_str().unwrap(), "--json"]))
                .unwrap();
        assert!(info["shard"].is_null(), "the assembly is no shard: {info}");
        let m = env.path("map.mbtiles");
        let c = cat.to_str().unwrap();
        let out = env.fails(&[
            "export",
            "--db",
            c,
            "--format",
            "mbtiles",
            "-o",
            m.to_str().unwrap(),
        ]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("--format gallery"), "{err}");
        // The same fixes on both, for tiles of every shard.
        for id in ["3", "150", "300"] {
            let img = tile_image(&env, &s.full, id);
            assert_eq!(
                fix_with(&env, &a, &img, &[]),
                fix_with(&env, &b, &img, &[]),
                "tile {id}"
            );
        }
    }
}

#[test]
fn shards_adapted_each_on_its_own_are_refused_by_catalog_and_export() {
    let s = shards();
    let env = Env::new();
    let copies: Vec<PathBuf> = (0..4)
        .map(|k| {
            let to = env.path(&format!("{k}.sqlite"));
            util::copy_gallery(&s.shards[k], &to);
            to
        })
        .collect();
    let cat = env.path("r.catalog");
    catalog(&env, &cat, &copies);
    // Adapted after cataloguing: the export, which merges their vectors, refuses them.
    for db in &copies[..2] {
        env.ok(&["adapt", "--db", db.to_str().unwrap(), "-q"]);
    }
    let out = env.path("flight.sqlite");
    let (c, o) = (cat.to_str().unwrap(), out.to_str().unwrap());
    let err = env.fails(&["export", "--db", c, "--format", "gallery", "-o", o]);
    let err = String::from_utf8_lossy(&err.stderr);
    assert!(
        err.contains("1.sqlite")
            && err.contains("adapted")
            && err.contains("adapt the gallery exported"),
        "{err}"
    );
    assert!(!out.exists(), "a refused export leaves no output");
    // Catalogued after: refused, naming the field.
    let err = catalog_refused(
        &env,
        &copies.iter().map(PathBuf::as_path).collect::<Vec<_>>(),
    );
    assert!(err.contains("transform_sha256"), "{err}");
}

/// `search --json` on `db` as (lat, lon, epoch, scale, score) rows, best first.
fn search_rows(env: &Env, db: &Path, img: &Path, how: &[&str]) -> Vec<String> {
    let mut a = vec!["search", "--db", db.to_str().unwrap()];
    a.extend(["--image", img.to_str().unwrap(), "--json"]);
    a.extend(how);
    env.json_lines(&a)
        .iter()
        .map(|h| {
            let f = |k: &str| h[k].to_string();
            [f("lat"), f("lon"), f("epoch"), f("scale"), f("score")].join(" ")
        })
        .collect()
}

#[test]
fn a_search_through_the_catalog_merges_the_shards_top_k() {
    let (s, env, cat) = catalogued();
    let (lat, lon) = edge_centres(&s)[0];
    let near = format!("{lat},{lon}");
    for id in ["3", "150", "300"] {
        let img = tile_image(&env, &s.full, id);
        for how in [
            &["--k", "10"][..],
            &["--k", "5", "--near", &near, "--radius-m", "700"][..],
            &["--k", "400"][..],
        ] {
            let want = search_rows(&env, &s.full, &img, how);
            assert!(want.len() >= 5, "{how:?}: {} hits", want.len());
            assert_eq!(
                search_rows(&env, &cat, &img, how),
                want,
                "tile {id} {how:?}"
            );
        }
    }
    let out = env.fails(&["search", "--db", cat.to_str().unwrap(), "--tile", "3"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--image"), "{err}");
}

/// One `locate --json` fix of `img` on `db` with `how`: its position (1e-7 degrees), stated
/// error, strategy, whether it was refined, and its candidates' places and scores.
fn fix_with(env: &Env, db: &Path, img: &Path, how: &[&str]) -> String {
    let mut a = vec![
        "locate",
        "--db",
        db.to_str().unwrap(),
        img.to_str().unwrap(),
        "--json",
    ];
    a.extend(how);
    let v = env.json_lines(&a).remove(0);
    // The candidates by place (ids are the assembly's own).
    let top: Vec<String> = v["top"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| format!("{} {} {}", t["lat"], t["lon"], t["score"]))
        .collect();
    format!(
        "{:.7} {:.7} {:.3} {} {} {top:?}",
        v["lat"].as_f64().unwrap(),
        v["lon"].as_f64().unwrap(),
        v["error_m"].as_f64().unwrap(),
        v["strategy"],
        v["refined"]
    )
}

/// `locate` and `eval` read a catalog as the unsharded gallery: the shards within the
/// radius of each prior, each global search's top tiles over every shard (or, for a global
/// evaluation, every tile) are assembled into one gallery, and the fixes and metrics are
/// those of the unsharded build, on the shards' edges too, and when a neighbour search
/// falls back to a global one.
#[test]
fn locate_and_eval_through_the_catalog_equal_the_unsharded_gallery() {
    let (s, env, cat) = catalogued();
    // Tiles next to the shards' edges, located around a prior 150 m north of them.
    let edges = edge_centres(&s);
    for &(lat, lon) in edges.iter().step_by((edges.len() / 4).max(1)).take(4) {
        let (la, lo) = (lat.to_string(), lon.to_string());
        let near = env.json_lines(&[
            "near",
            "--db",
            s.full.to_str().unwrap(),
            "--lat",
            &la,
            "--lon",
            &lo,
            "--k",
            "1",
            "--json",
        ]);
        let id = near[0]["id"].to_string();
        let img = tile_image(&env, &s.full, &id);
        let prior = skyfix::geo::destination(lat, lon, 0.0, 150.0);
        let p = format!("{},{}", prior.0, prior.1);
        let how = ["--near", p.as_str(), "--radius-m", "500", "--k", "30"];
        let want = fix_with(&env, &s.full, &img, &how);
        assert!(want.contains("\"neighbor\""), "{want}");
        assert_eq!(
            fix_with(&env, &cat, &img, &how),
            want,
            "tile {id} at {lat},{lon}"
        );
    }
    // Without a prior, or asked for a global search: each search's top tiles over the
    // whole region are fetched from every shard, and the fix is the unsharded gallery's.
    let c = cat.to_str().unwrap();
    for id in ["3", "150", "300"] {
        let img = tile_image(&env, &s.full, id);
        for how in [
            &["--k", "30"][..],
            &["--near", "0,0", "--strategy", "global"][..],
        ] {
            let want = fix_with(&env, &s.full, &img, how);
            assert!(want.contains("\"global\""), "{want}");
            assert_eq!(fix_with(&env, &cat, &img, how), want, "tile {id}, {how:?}");
        }
    }
    // A neighbour search that falls back to a global one (nothing above --min-score in the
    // window, or no tile near the prior): located again on the fallback's own tiles.
    let img = tile_image(&env, &s.full, "3");
    let near = format!("{},{}", edges[0].0, edges[0].1);
    for how in [
        &["--near", near.as_str(), "--min-score", "0.9999"][..],
        &["--near", "0,0"][..],
    ] {
        let want = fix_with(&env, &s.full, &img, how);
        assert!(want.contains("global-fallback"), "{want}");
        assert_eq!(fix_with(&env, &cat, &img, how), want, "{how:?}");
    }
    // eval around the queries' truths: the same report but for the database's name.
    env.ok(&[
        "cut-queries",
        "--mosaic",
        &util::naip(2014),
        "--db",
        s.full.to_str().unwrap(),
        "--n",
        "8",
        "--footprint-m",
        "300",
        "--seed",
        "4",
        "-o",
        "q",
        "--quiet",
    ]);
    let eval = |db: &Path, strategy: &str| {
        let mut v = env
            .json_lines(&[
                "eval",
                "--db",
                db.to_str().unwrap(),
                "--queries",
                "q/queries.csv",
                "--strategy",
                strategy,
                "--radius-m",
                "400",
                "--footprint-m",
                "300",
                "--json",
                "-",
            ])
            .remove(0);
        assert_eq!(v["db"].as_str(), db.to_str());
        let rows: Vec<String> = v["rows"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| format!("{} {}", r["fused"], r["error_m"]))
            .collect();
        v["db"] = serde_json::Value::Null;
        let tiles = v["gallery_tiles"].clone();
        (rows, v["recall"].clone(), v["error_m"].clone(), tiles)
    };
    for strategy in ["neighbor", "global"] {
        let (got, want) = (eval(&cat, strategy), eval(&s.full, strategy));
        assert_eq!(got, want, "{strategy}");
    }
    // A command that does not read a catalog: one line naming those that do.
    let out = env.fails(&["features", "--db", c]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("is a catalog of shards") && err.contains("locate, track, serve"),
        "{err}"
    );
    assert_eq!(err.lines().count(), 1, "{err}");
}

/// `track` reads a catalog as the unsharded gallery: each frame's search (the first one
/// global, then the window around the track's prediction) is assembled from the shards it
/// needs, and the tracked fixes are the unsharded gallery's. The flight: five tiles next to
/// a shard edge, west to east, one a second.
#[test]
fn a_track_through_the_catalog_equals_the_unsharded_gallery() {
    let (s, env, cat) = catalogued();
    let (lat, lon) = edge_centres(&s)[0];
    let (la, lo) = (lat.to_string(), lon.to_string());
    let full = s.full.to_str().unwrap();
    let mut near = env.json_lines(&[
        "near", "--db", full, "--lat", &la, "--lon", &lo, "--k", "5", "--json",
    ]);
    near.sort_by(|a, b| {
        a["lon"]
            .as_f64()
            .unwrap()
            .total_cmp(&b["lon"].as_f64().unwrap())
    });
    let mut csv = String::new();
    for t in &near {
        let img = tile_image(&env, &s.full, &t["id"].to_string());
        csv.push_str(&format!("{},{},{}\n", img.display(), t["lat"], t["lon"]));
    }
    std::fs::write(env.path("flight.csv"), csv).unwrap();
    let track = |db: &Path| {
        env.ok(&[
            "track",
            "--db",
            db.to_str().unwrap(),
            "--flight",
            "flight.csv",
            "--window-m",
            "600",
            "--format",
            "csv",
            "-q",
        ])
    };
    let want = track(&s.full);
    assert!(
        want.contains(",global,") && want.contains(",neighbor,"),
        "{want}"
    );
    assert_eq!(track(&cat), want);
}

/// `serve` reads a catalog: each posted frame's search is assembled from the shards it
/// needs, and the answer is `locate`'s on the unsharded gallery; `/health` names the catalog.
#[test]
fn serve_through_the_catalog_answers_as_the_unsharded_gallery() {
    let (s, env, cat) = catalogued();
    let srv = crate::serve::Server::start(&env, &cat, &["--no-track", "--no-gps-prior"]);
    let h = srv.health();
    assert_eq!(h["gallery"]["path"].as_str(), cat.to_str(), "{h}");
    assert_eq!(h["gallery"]["tiles"], 391, "{h}");
    for id in ["3", "150", "300"] {
        let img = tile_image(&env, &s.full, id);
        let want = fix_with(&env, &s.full, &img, &[]);
        let (status, v) = srv.locate(&img, "");
        assert_eq!(status, 200, "{v}");
        let got = format!(
            "{:.7} {:.7} {:.3} {} {}",
            v["lat"].as_f64().unwrap(),
            v["lon"].as_f64().unwrap(),
            v["error_m"].as_f64().unwrap(),
            v["strategy"],
            v["refined"]
        );
        assert!(want.starts_with(&got), "tile {id}: {got} vs {want}");
    }
}
