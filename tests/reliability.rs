//! Reliability: memory stays bounded on any input, a failed command changes nothing, and
//! content-free input gets an error, not a confident answer (issue 12). One regression test
//! per case, named for it; the table of malformed inputs run through every command is in
//! `corpus.rs`.

use std::path::{Path, PathBuf};
use std::time::Duration;

use serde_json::Value;

use crate::util::{self, Env};

/// The one `error:` line of a failed command (asserting there is exactly one).
pub fn one_error(stderr: &str) -> String {
    let errors: Vec<&str> = stderr
        .lines()
        .filter(|l| l.starts_with("error: "))
        .collect();
    assert_eq!(errors.len(), 1, "one error line expected: {stderr}");
    assert!(
        stderr
            .lines()
            .all(|l| l.starts_with("error: ") || l.starts_with("warning: ")),
        "only error: and warning: lines expected: {stderr}"
    );
    errors[0].to_string()
}

/// A private copy of the toy gallery.
fn toy_copy(env: &Env, name: &str) -> PathBuf {
    let db = env.path(name);
    util::copy_gallery(&util::toy_gallery(), &db);
    db
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

/// The toy model loads in ORT and embeds the toy gallery.
#[test]
fn toy_gallery_is_embedded_with_the_toy_model() {
    let env = Env::new();
    let db = toy_copy(&env, "g.sqlite");
    let info: Value = serde_json::from_str(&env.ok(&["info", "--db", &s(&db), "--json"])).unwrap();
    assert!(info["tiles"].as_i64().unwrap() >= 10, "{info}");
    assert_eq!(info["models"][0]["id"], "toy");
    assert_eq!(info["models"][0]["embedded"], info["tiles"]);
    let photo = util::textured_photo(&env);
    let fix = &env.json_lines(&["locate", "--db", &s(&db), "--no-refine", "--json", &photo])[0];
    assert!(fix["lat"].as_f64().unwrap() > 40.0, "{fix}");
}

/// Runs skyfix under the address-space limit (see `util::measured`).
fn run(env: &Env, args: &[&str]) -> util::Measured {
    util::measured(env.cmd(args), Duration::from_secs(120))
}

/// Item 1: a grid spacing tiny against the area is refused with its cell count and flag
/// (it used to list 24 GB of cells); memory stays small.
#[test]
fn a_grid_too_fine_for_the_area_is_refused_with_its_count() {
    let env = Env::new();
    let t = util::toy();
    let db = env.path("g.sqlite");
    let m = format!("{}@2020", t.raster.display());
    let out = run(
        &env,
        &[
            "build",
            "--db",
            &s(&db),
            "--mosaic",
            &m,
            "--spacing-m",
            "0.001",
        ],
    );
    assert_eq!(out.code, Some(2), "{}", out.stderr);
    let e = one_error(&out.stderr);
    assert!(
        e.contains("spacing-m") && e.contains("grid cells") && e.contains("10000000"),
        "{e}"
    );
    assert!(out.peak_rss_mib < 200.0, "{} MiB", out.peak_rss_mib);
    assert!(!db.exists());
}

/// A manifest for the default model with `edits` (TOML lines replacing the defaults').
fn default_manifest(env: &Env, name: &str, edits: &[(&str, &str)]) -> String {
    let model = skyfix::embed::manifest::model_dir().join("vit_s_focus.onnx");
    let mut text = skyfix::embed::manifest::DEFAULT_MANIFEST.replace(
        "model = \"vit_s_focus.onnx\"",
        &format!("model = {:?}", model.display().to_string()),
    );
    for (from, to) in edits {
        assert!(text.contains(from), "{from} not in the default manifest");
        text = text.replace(from, to);
    }
    let p = env.path(name);
    std::fs::write(&p, text).unwrap();
    s(&p)
}

/// Items 2 and 3 with the real model: a manifest that does not fit it (pooling none on its
/// [B,257,384] output, dim 512, input 16 px, NaN std) fails leaving the gallery
/// byte-identical, so the corrected manifest under the same id is then accepted; the same
/// id with another pooling is refused naming the field.
#[test]
fn a_failed_embed_changes_nothing_and_an_id_is_one_vector_space() {
    let env = Env::new();
    let t = util::toy();
    let db = env.path("g.sqlite");
    // The toy gallery on a 40 m grid: a handful of tiles, quick to embed with a ViT.
    let mut args: Vec<String> = vec!["build".into(), "--db".into(), s(&db)];
    args.extend(util::toy_build_args(&t));
    let at = args.iter().position(|a| a == "--spacing-m").unwrap();
    args[at + 1] = "40".into();
    env.ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let id = ("id = \"dinov2-vits14-mean\"", "id = \"dino-test\"");
    let bad = [
        (
            "pooling = \"mean\"",
            "pooling = \"none\"",
            "does not fit pooling",
        ),
        ("dim = 384", "dim = 512", "dim 512"),
        ("input_size = 224", "input_size = 16", "invalid dimensions"),
        (
            "std = [0.229, 0.224, 0.225]",
            "std = [nan, 0.224, 0.225]",
            "std",
        ),
    ];
    let state = util::db_state(&db);
    for (i, (from, to, needle)) in bad.iter().enumerate() {
        let man = default_manifest(&env, &format!("bad{i}.toml"), &[id, (from, to)]);
        let out = run(&env, &["embed", "--db", &s(&db), "--model", &man]);
        assert_eq!(out.code, Some(1), "{to}: {}", out.stderr);
        let e = one_error(&out.stderr);
        assert!(e.contains(needle), "{to}: {e}");
        assert_eq!(util::db_state(&db), state, "{to}: the gallery changed");
    }
    let good = default_manifest(&env, "good.toml", &[id]);
    env.ok(&["embed", "--db", &s(&db), "--model", &good, "--quiet"]);
    let state = util::db_state(&db);
    let cls = default_manifest(
        &env,
        "cls.toml",
        &[id, ("pooling = \"mean\"", "pooling = \"cls\"")],
    );
    let out = run(&env, &["embed", "--db", &s(&db), "--model", &cls]);
    let e = one_error(&out.stderr);
    assert!(
        e.contains("pooling mean") && e.contains("pooling cls") && e.contains("another id"),
        "{e}"
    );
    let photo = util::brighton_photos()[5].display().to_string();
    let out = run(
        &env,
        &[
            "search",
            "--db",
            &s(&db),
            "--image",
            &photo,
            "--model",
            &cls,
        ],
    );
    let e = one_error(&out.stderr);
    assert!(e.contains("pooling"), "{e}");
    assert_eq!(util::db_state(&db), state);
}

/// Item 4: headings are embedded a few at a time, so many rotations cost time, not memory;
/// absurd counts are refused.
#[test]
fn many_rotations_stay_in_bounded_memory() {
    let env = Env::new();
    let db = util::brighton_gallery();
    let photo = util::brighton_photos()[5].display().to_string();
    let args = [
        "locate",
        "--db",
        db.to_str().unwrap(),
        "--no-heading",
        "--no-refine",
        "--json",
    ];
    // Measured: 441-447 MiB for 8 to 72 headings; 864 MiB for 40 when all were one batch.
    let out = run(&env, &[&args[..], &["--rotations", "40", &photo]].concat());
    assert_eq!(out.code, Some(0), "{}", out.stderr);
    let fix: Value = serde_json::from_str(out.stdout.trim()).unwrap();
    assert_eq!(fix["heading_source"], "rotations");
    eprintln!("40 rotations: peak {:.0} MiB", out.peak_rss_mib);
    assert!(out.peak_rss_mib < 600.0, "{:.0} MiB", out.peak_rss_mib);
    let out = run(
        &env,
        &[&args[..], &["--rotations", "1000", &photo]].concat(),
    );
    assert_eq!(out.code, Some(2));
    assert!(one_error(&out.stderr).contains("rotations"));
}

/// Item 6: a closed stdout ends every printing command quietly with exit 0.
#[test]
fn a_closed_stdout_ends_quietly() {
    let env = Env::new();
    let db = s(&util::toy_gallery());
    let p = util::textured_photo(&env);
    for args in [
        vec!["info", "--db", &db],
        vec!["info", "--db", &db, "--json"],
        vec!["tiles", "--db", &db],
        vec![
            "near", "--db", &db, "--lat", "40.9", "--lon", "9", "--k", "5",
        ],
        vec!["search", "--db", &db, "--tile", "1"],
        vec!["search", "--db", &db, "--image", &p, "--json"],
        vec!["locate", "--db", &db, "--no-refine", &p, &p],
    ] {
        let mut child = env
            .cmd(&args)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        drop(child.stdout.take()); // the reader is gone before anything is written
        let out = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(0), "{args:?}: {err}");
        assert!(
            !err.contains("panicked") && !err.contains("error"),
            "{args:?}: {err}"
        );
    }
}

/// Items 8 and 9: a query that cannot support a fix is an error naming the photo: one
/// pixel, one colour, a footprint so large that the tiles cover a few of its pixels, a
/// JPEG cut short (the first 79 kB of a real photo).
#[test]
fn content_free_and_truncated_photos_are_errors() {
    let env = Env::new();
    let db = s(&util::toy_gallery());
    let one = env.path("one.png");
    image::RgbImage::from_pixel(1, 1, image::Rgb([80, 90, 70]))
        .save(&one)
        .unwrap();
    let grey = env.path("grey.png");
    image::RgbImage::from_pixel(640, 480, image::Rgb([80, 90, 70]))
        .save(&grey)
        .unwrap();
    let high = env.path("high.jpg");
    let xmp = r#"<x drone-dji:RelativeAltitude="+1000000000.0"/>"#;
    std::fs::write(&high, util::textured_jpeg(400, 300, xmp)).unwrap();
    let real = std::fs::read(&util::brighton_photos()[5]).unwrap();
    let cut = env.path("cut.jpg");
    std::fs::write(&cut, &real[..79_000]).unwrap();
    let textured = env.path("ok.jpg");
    std::fs::write(&textured, util::textured_jpeg(400, 300, "")).unwrap();
    for (p, extra, needle) in [
        (&one, vec![], "too few pixels"),
        (&grey, vec![], "uniform"),
        (&high, vec!["--hfov-deg", "80"], "footprint"),
        (
            &textured,
            vec!["--hfov-deg", "80", "--altitude-m", "90000"],
            "footprint",
        ),
        (
            &textured,
            vec!["--hfov-deg", "80", "--altitude-m", "0.01"],
            "smaller than",
        ),
        (&cut, vec![], "truncated"),
    ] {
        let mut a = vec!["locate", "--db", &db, "--no-refine", p.to_str().unwrap()];
        a.extend(extra);
        let out = run(&env, &a);
        assert_eq!(out.code, Some(1), "{p:?}: {}", out.stderr);
        let e = one_error(&out.stderr);
        assert!(e.contains(needle) && e.contains(p.to_str().unwrap()), "{e}");
    }
    let out = run(
        &env,
        &["search", "--db", &db, "--image", cut.to_str().unwrap()],
    );
    assert!(one_error(&out.stderr).contains("truncated"));
}

/// Item 10: `--force` replaces a file, never a folder.
#[test]
fn export_force_never_deletes_a_folder() {
    let env = Env::new();
    let db = s(&util::toy_gallery());
    let dir = env.path("precious");
    std::fs::create_dir(&dir).unwrap();
    std::fs::write(dir.join("thesis.tex"), "years of work").unwrap();
    let export = |format: &str, out: &str| {
        let bbox = "--bbox=-180,-85,180,85";
        let a = [
            "export", "--db", &db, bbox, "--format", format, "-o", out, "--force",
        ];
        run(&env, &a)
    };
    for format in ["gallery", "mbtiles", "xyz"] {
        let out = export(format, dir.to_str().unwrap());
        assert_eq!(out.code, Some(1), "{format}: {}", out.stderr);
        assert!(one_error(&out.stderr).contains("is a folder"));
        assert!(
            dir.join("thesis.tex").exists(),
            "{format} deleted the folder"
        );
    }
    // Nor a device: an export is never renamed over /dev/null.
    let out = export("gallery", "/dev/null");
    assert!(
        one_error(&out.stderr).contains("character device"),
        "{}",
        out.stderr
    );
    assert!(crate::util::is_char_device(Path::new("/dev/null")));
    let left: Vec<_> = std::fs::read_dir(env.dir.path())
        .unwrap()
        .flatten()
        .collect();
    assert_eq!(left.len(), 1, "no temporary output is left: {left:?}");
}

/// The export's counterpart of item 1: zoom levels that would put billions of tiles into the
/// area (a coarse 640 km mosaic at zoom 24) are refused before any tile is listed.
#[test]
fn an_export_beyond_its_tile_count_is_refused() {
    let env = Env::new();
    let coarse = env.path("coarse.tif");
    util::write_raster::<u8>(&coarse, 64, 10_000.0, util::noise);
    let db = s(&env.path("g.sqlite"));
    let m = format!("{}@a", coarse.display());
    env.ok(&[
        "build",
        "--db",
        &db,
        "--mosaic",
        &m,
        "--zoom",
        "6",
        "--tile-px",
        "64",
        "--out-px",
        "32",
        "--spacing-m",
        "100000",
        "--scales",
        "1",
        "-q",
    ]);
    let out = run(
        &env,
        &[
            "export",
            "--db",
            &db,
            "--bbox=-180,-85,180,85",
            "--format",
            "xyz",
            "--zoom",
            "10-24",
            "-o",
            "x",
        ],
    );
    assert_eq!(out.code, Some(2), "{}", out.stderr);
    let e = one_error(&out.stderr);
    assert!(e.contains("zoom '10-24'") && e.contains("tiles"), "{e}");
    assert!(out.peak_rss_mib < 300.0, "{:.0} MiB", out.peak_rss_mib);
    assert!(!env.path("x").exists());
}

/// Item 12: a WAL gallery on read-only storage is read (opened immutable); one whose
/// write-ahead log holds changes says so. Runs in a user and mount namespace with a
/// read-only bind mount; skipped where `unshare` is not allowed.
#[test]
fn a_gallery_on_read_only_storage_is_read() {
    let env = Env::new();
    let ro = env.path("ro");
    std::fs::create_dir(&ro).unwrap();
    let db = ro.join("g.sqlite");
    util::copy_gallery(&util::toy_gallery(), &db);
    {
        let c = rusqlite::Connection::open(&db).unwrap();
        c.pragma_update(None, "journal_mode", "WAL").unwrap();
    }
    // A copy whose -wal holds a committed change not yet in the file (as after a crash).
    let held = ro.join("held.sqlite");
    util::copy_gallery(&util::toy_gallery(), &held);
    let c = rusqlite::Connection::open(&held).unwrap();
    c.pragma_update(None, "journal_mode", "WAL").unwrap();
    c.pragma_update(None, "wal_autocheckpoint", 0).unwrap();
    c.execute("INSERT INTO gallery (key, value) VALUES ('note', 'x')", [])
        .unwrap();
    let (wal, wal_copy) = (ro.join("held.sqlite-wal"), env.path("held.wal"));
    std::fs::copy(&wal, &wal_copy).unwrap();
    drop(c);
    std::fs::copy(&wal_copy, &wal).unwrap();
    let _ = std::fs::remove_file(ro.join("held.sqlite-shm"));
    let exe = env!("CARGO_BIN_EXE_skyfix");
    let r = ro.display();
    let script = format!(
        "mount --bind {r} {r} && mount -o remount,ro,bind {r} {r} || exit 77
         touch {r}/x 2>/dev/null && exit 78
         {exe} info --db {r}/g.sqlite --json || exit 1
         {exe} tiles --db {r}/g.sqlite > /dev/null || exit 1
         {exe} info --db {r}/held.sqlite"
    );
    let out = std::process::Command::new("unshare")
        .args(["-rm", "sh", "-c", &script])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    if matches!(out.status.code(), Some(77)) || err.contains("unshare failed") {
        eprintln!("skipped: no read-only bind mount here ({err})");
        return;
    }
    assert_ne!(out.status.code(), Some(78), "the bind mount is writable");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let info: Value = serde_json::from_str(stdout.lines().next().unwrap_or("")).unwrap();
    assert!(info["tiles"].as_i64().unwrap() > 0, "{stdout} {err}");
    assert_eq!(out.status.code(), Some(1), "{err}");
    let e = one_error(&err);
    assert!(
        e.contains("read-only storage") && e.contains("held.sqlite"),
        "{e}"
    );
    assert!(
        !ro.join("g.sqlite-shm").exists(),
        "nothing was written to read-only storage"
    );
}

/// A command whose files may grow to `bytes` at most, as on a full disk: writes past the
/// limit fail (EFBIG, with SIGXFSZ ignored) instead of succeeding.
fn full_disk(env: &Env, args: &[&str], bytes: u64) -> std::process::Output {
    use std::os::unix::process::CommandExt;
    let mut cmd = env.cmd(args);
    // SAFETY: signal and setrlimit are async-signal-safe and affect only the child.
    unsafe {
        cmd.pre_exec(move || {
            libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
            let r = libc::rlimit {
                rlim_cur: bytes,
                rlim_max: bytes,
            };
            libc::setrlimit(libc::RLIMIT_FSIZE, &r);
            Ok(())
        });
    }
    cmd.output().unwrap()
}

/// Item 13 and disk-full errors: `tile -o` on a full disk leaves no empty file and names
/// it; a build that runs out of space names the gallery; an export's temporary output left
/// by a killed run is removed by the next run.
#[test]
fn full_disks_and_killed_runs_leave_nothing_half_written() {
    let env = Env::new();
    // A rollback-journal copy: reading it needs no -shm file, which the limit would stop.
    let db = env.path("g.sqlite");
    util::copy_gallery(&util::toy_gallery(), &db);
    let c = rusqlite::Connection::open(&db).unwrap();
    c.pragma_update(None, "journal_mode", "DELETE").unwrap();
    drop(c);
    let db = s(&db);
    let out = full_disk(
        &env,
        &["tile", "--db", &db, "--id", "1", "-o", "t.png"],
        200,
    );
    assert_eq!(out.status.code(), Some(1));
    let e = one_error(&String::from_utf8_lossy(&out.stderr));
    assert!(e.contains("t.png"), "{e}");
    let left: Vec<_> = std::fs::read_dir(env.dir.path())
        .unwrap()
        .flatten()
        .collect();
    assert_eq!(left.len(), 1, "only the gallery: {left:?}");
    let t = util::toy();
    let m = format!("{}@2020", t.raster.display());
    let out = full_disk(
        &env,
        &[
            "build",
            "--db",
            "full.sqlite",
            "--mosaic",
            &m,
            "--zoom",
            "20",
        ],
        40_000,
    );
    assert_eq!(out.status.code(), Some(1));
    let e = one_error(&String::from_utf8_lossy(&out.stderr));
    assert!(e.contains("full.sqlite"), "{e}");
    // A temporary export of a process that no longer exists.
    let dead = (900_000..)
        .find(|p| !Path::new(&format!("/proc/{p}")).exists())
        .unwrap();
    let stale = env.path(&format!(".out.sqlite.skyfix-{dead}.tmp"));
    std::fs::write(&stale, "half an export").unwrap();
    let bbox = "--bbox=-180,-85,180,85";
    env.ok(&[
        "export",
        "--db",
        &db,
        bbox,
        "--format",
        "gallery",
        "-o",
        "out.sqlite",
        "-q",
    ]);
    assert!(
        !stale.exists(),
        "the killed run's temporary file is removed"
    );
}

/// JSON of a build report.
fn build_json(env: &Env, db: &Path, mosaic: &str, extra: &[&str]) -> Value {
    let mut a = vec![
        "build",
        "--db",
        db.to_str().unwrap(),
        "--mosaic",
        mosaic,
        "--json",
    ];
    a.extend(util::TOY_GRID);
    a.extend(extra);
    serde_json::from_str(env.ok(&a).trim()).unwrap()
}

/// Item 14: an epoch is built with one skip rule (another --max-nodata or --fill-rgb is
/// refused), duplicate scales are built once, and two concurrent builds together report
/// each tile written once.
#[test]
fn builds_count_what_they_wrote_and_keep_one_skip_rule() {
    let env = Env::new();
    let t = util::toy();
    let m = format!("{}@2020", t.raster.display());
    let db = env.path("g.sqlite");
    let r = build_json(&env, &db, &m, &["--scales", "1,1,1.0"]);
    assert_eq!(r["per_scale"].as_array().unwrap().len(), 1, "{r}");
    assert_eq!(
        r["written"].as_i64(),
        Some(util::count_rows(&db, "tiles")),
        "{r}"
    );
    let state = util::db_state(&db);
    for (flag, value) in [("--max-nodata", "0.5"), ("--fill-rgb", "255,255,255")] {
        let out = run(
            &env,
            &["build", "--db", &s(&db), "--mosaic", &m, flag, value],
        );
        assert_eq!(out.code, Some(1), "{flag}: {}", out.stderr);
        assert!(
            one_error(&out.stderr).contains(&flag[2..]),
            "{}",
            out.stderr
        );
        assert_eq!(util::db_state(&db), state);
    }
    // A larger raster, two builds of it at once.
    let big = env.path("big.tif");
    util::make_raster(&big, 768, 8);
    let m = format!("{}@2020", big.display());
    let shared = env.path("shared.sqlite");
    build_json(
        &env,
        &shared,
        &format!("{}@seed", t.raster.display()),
        &["--scales", "1"],
    );
    let spawn = || {
        let a = [
            "build",
            "--db",
            "shared.sqlite",
            "--mosaic",
            &m,
            "--scales",
            "1",
            "--batch",
            "4",
            "--json",
        ];
        env.cmd(&a)
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (a, b) = (spawn(), spawn());
    let reports: Vec<Value> = [a, b]
        .into_iter()
        .map(|c| serde_json::from_slice(&c.wait_with_output().unwrap().stdout).unwrap())
        .collect();
    let sum = |k: &str| reports.iter().map(|r| r[k].as_i64().unwrap()).sum::<i64>();
    let epoch_tiles: i64 = rusqlite::Connection::open(&shared)
        .unwrap()
        .query_row(
            "SELECT count(*) FROM tiles t JOIN epochs e ON e.id = t.epoch_id WHERE e.label = '2020'",
            [],
            |r| r.get(0),
        )
        .unwrap();
    assert_eq!(sum("written"), epoch_tiles, "{reports:?}");
}

/// Item 15: a gallery holds tiles of one source: building from mosaics into a DenseUAV
/// import is refused (the other way round is tested with the DenseUAV layout).
#[test]
fn a_denseuav_gallery_refuses_mosaic_tiles() {
    let env = Env::new();
    let db = env.path("g.sqlite");
    util::copy_gallery(&util::toy_gallery(), &db);
    rusqlite::Connection::open(&db)
        .unwrap()
        .execute(
            "INSERT INTO gallery (key, value) VALUES ('source', 'denseuav')",
            [],
        )
        .unwrap();
    let state = util::db_state(&db);
    let t = util::toy();
    let m = format!("{}@2021", t.raster.display());
    let out = run(&env, &["build", "--db", &s(&db), "--mosaic", &m]);
    assert_eq!(out.code, Some(1));
    assert!(
        one_error(&out.stderr).contains("imported from denseuav"),
        "{}",
        out.stderr
    );
    assert_eq!(util::db_state(&db), state);
}

/// Also: a 16-bit raster's error names its type plainly; an impossible EXIF latitude is not
/// used as a prior (with a warning); a partly embedded gallery is searched with a warning.
#[test]
fn sixteen_bit_rasters_impossible_priors_and_partial_galleries_are_reported() {
    let env = Env::new();
    let r16 = env.path("r16.tif");
    util::make_raster(&r16, 64, 16);
    let out = run(
        &env,
        &[
            "build",
            "--db",
            "x.sqlite",
            "--mosaic",
            &format!("{}@a", r16.display()),
        ],
    );
    let e = one_error(&out.stderr);
    assert!(
        e.contains("band 1 is UInt16, not 8-bit") && !e.contains('{'),
        "{e}"
    );
    // A real photo whose EXIF GPS latitude says 999 degrees.
    let mut photo = std::fs::read(&util::brighton_photos()[5]).unwrap();
    set_exif_latitude(&mut photo, 999);
    let bad = env.path("lat999.jpg");
    std::fs::write(&bad, &photo).unwrap();
    let db = env.path("g.sqlite");
    util::copy_gallery(&util::toy_gallery(), &db);
    // Half the tiles lose their vectors.
    rusqlite::Connection::open(&db)
        .unwrap()
        .execute("DELETE FROM embeddings WHERE tile_id % 2 = 0", [])
        .unwrap();
    let out = run(
        &env,
        &[
            "locate",
            "--db",
            &s(&db),
            "--no-refine",
            "--json",
            bad.to_str().unwrap(),
        ],
    );
    assert_eq!(out.code, Some(0), "{}", out.stderr);
    let fix: Value = serde_json::from_str(out.stdout.trim()).unwrap();
    assert!(fix["prior"].is_null(), "{fix}");
    assert!(
        out.stderr.contains("warning:") && out.stderr.contains("EXIF GPS 999"),
        "{}",
        out.stderr
    );
    assert!(
        out.stderr.contains("only") && out.stderr.contains("tiles are embedded"),
        "{}",
        out.stderr
    );
}

/// Sets the degrees of the EXIF GPSLatitude of a JPEG in place (its rational numerator).
fn set_exif_latitude(jpeg: &mut [u8], degrees: u32) {
    let at = jpeg.windows(6).position(|w| w == b"Exif\0\0").unwrap() + 6;
    let le = &jpeg[at..at + 2] == b"II";
    let u16_at = |b: &[u8], i: usize| {
        let v = [b[i], b[i + 1]];
        if le {
            u16::from_le_bytes(v)
        } else {
            u16::from_be_bytes(v)
        }
    };
    let u32_at = |b: &[u8], i: usize| {
        let v = [b[i], b[i + 1], b[i + 2], b[i + 3]];
        if le {
            u32::from_le_bytes(v)
        } else {
            u32::from_be_bytes(v)
        }
    };
    let find = |b: &[u8], ifd: usize, tag: u16| -> usize {
        let n = u16_at(b, at + ifd) as usize;
        (0..n)
            .map(|k| at + ifd + 2 + 12 * k)
            .find(|&e| u16_at(b, e) == tag)
            .expect("tag present")
    };
    let ifd0 = u32_at(jpeg, at + 4) as usize;
    let gps = u32_at(jpeg, find(jpeg, ifd0, 0x8825) + 8) as usize;
    let lat = u32_at(jpeg, find(jpeg, gps, 0x0002) + 8) as usize;
    let bytes = if le {
        degrees.to_le_bytes()
    } else {
        degrees.to_be_bytes()
    };
    jpeg[at + lat..at + lat + 4].copy_from_slice(&bytes);
    // Denominator 1, so the value is exactly `degrees`.
    let one = if le {
        1u32.to_le_bytes()
    } else {
        1u32.to_be_bytes()
    };
    jpeg[at + lat + 4..at + lat + 8].copy_from_slice(&one);
}
