//! Embeddings with the real default model, and the two lookups, through the CLI.

use std::path::Path;
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::util::{self, Env};

/// A small Brighton gallery (one scale, 10 m grid): about 40 tiles.
fn brighton(env: &Env, name: &str, extra: &[&str]) -> String {
    let db = env.path(name);
    let mut a = vec!["build", "--db", db.to_str().unwrap(), "--mosaic"];
    let m = format!("{}@2016", util::brighton_ortho());
    a.push(&m);
    a.extend([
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
        "--quiet",
    ]);
    a.extend(extra);
    env.ok(&a);
    db.display().to_string()
}

fn count(db: &str, sql: &str) -> i64 {
    let c = rusqlite::Connection::open_with_flags(db, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)
        .unwrap();
    c.query_row(sql, [], |r| r.get(0)).unwrap()
}

#[test]
fn real_model_embeds_normalised_vectors_and_finds_a_tile_by_its_image() {
    let env = Env::new();
    let db = brighton(&env, "g.sqlite", &["--model", "default", "--json"]);
    let tiles = count(&db, "SELECT count(*) FROM tiles");
    assert!(tiles > 20);
    assert_eq!(count(&db, "SELECT count(*) FROM embeddings"), tiles);

    let info: Value =
        serde_json::from_str(env.ok(&["info", "--db", &db, "--json"]).trim()).unwrap();
    let m = &info["models"][0];
    assert_eq!(m["id"], "dinov2-vits14-mean");
    assert_eq!(m["dim"], 384);
    assert_eq!(m["embedded"], tiles);
    assert_eq!(m["file_sha256"].as_str().unwrap().len(), 64);

    // Every stored vector: 384 finite f32, unit length.
    let c = rusqlite::Connection::open(&db).unwrap();
    let mut st = c.prepare("SELECT vector FROM embeddings").unwrap();
    let blobs: Vec<Vec<u8>> = st
        .query_map([], |r| r.get(0))
        .unwrap()
        .map(|r| r.unwrap())
        .collect();
    for b in &blobs {
        assert_eq!(b.len(), 384 * 4);
        let v: Vec<f32> = b
            .chunks(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        let n: f32 = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((n - 1.0).abs() < 1e-4, "norm {n}");
    }
    // Vectors differ between tiles (the model does look at the pixels).
    assert_ne!(blobs[0], blobs[blobs.len() - 1]);

    // A tile's own image (exported, then embedded as a query) retrieves that tile first.
    let all = env.json_lines(&["tiles", "--db", &db, "--json"]);
    for t in [&all[2], &all[all.len() / 2], &all[all.len() - 3]] {
        let id = t["id"].as_i64().unwrap();
        let png = env.path(&format!("q{id}.png"));
        env.ok(&[
            "tile",
            "--db",
            &db,
            "--id",
            &id.to_string(),
            "-o",
            png.to_str().unwrap(),
        ]);
        let hits = env.json_lines(&[
            "search",
            "--db",
            &db,
            "--image",
            png.to_str().unwrap(),
            "--k",
            "5",
            "--json",
        ]);
        assert_eq!(hits.len(), 5);
        assert_eq!(hits[0]["id"], id, "tile {id} is its own top-1: {hits:?}");
        assert!(hits[0]["score"].as_f64().unwrap() > 0.999);
        for f in ["id", "lat", "lon", "epoch", "scale", "score"] {
            assert!(!hits[0][f].is_null(), "{f}");
        }
        // Scores descend.
        for w in hits.windows(2) {
            assert!(w[0]["score"].as_f64() >= w[1]["score"].as_f64());
        }
        // --tile uses the stored vector: same top-1, score 1.
        let by_tile = env.json_lines(&[
            "search",
            "--db",
            &db,
            "--tile",
            &id.to_string(),
            "--k",
            "3",
            "--json",
        ]);
        assert_eq!(by_tile[0]["id"], id);
        assert!((by_tile[0]["score"].as_f64().unwrap() - 1.0).abs() < 1e-4);
    }
}

#[test]
fn search_and_near_filters() {
    let env = Env::new();
    let db = brighton(&env, "g.sqlite", &["--model", "default"]);
    let all = env.json_lines(&["tiles", "--db", &db, "--json"]);
    let c = &all[all.len() / 2];
    let (lat, lon) = (c["lat"].as_f64().unwrap(), c["lon"].as_f64().unwrap());
    let near = format!("{lat},{lon}");
    let id = c["id"].to_string();
    // Region filter: every hit inside the radius, and the hits are the best of those tiles.
    let hits = env.json_lines(&[
        "search",
        "--db",
        &db,
        "--tile",
        &id,
        "--k",
        "100",
        "--near",
        &near,
        "--radius-m",
        "15",
        "--json",
    ]);
    let inside: Vec<&Value> = all
        .iter()
        .filter(|t| {
            skyfix::geo::distance_m(
                lat,
                lon,
                t["lat"].as_f64().unwrap(),
                t["lon"].as_f64().unwrap(),
            ) <= 15.0
        })
        .collect();
    assert_eq!(
        hits.len(),
        inside.len(),
        "k larger than the region returns the whole region"
    );
    assert!(hits.len() >= 5);
    for h in &hits {
        let d = skyfix::geo::distance_m(
            lat,
            lon,
            h["lat"].as_f64().unwrap(),
            h["lon"].as_f64().unwrap(),
        );
        assert!(d <= 15.0, "{d}");
    }
    // The compact scan (int8 codes, then f32 for what they cannot rule out) returns the
    // exact scan's hits on real embeddings, line for line, with and without a filter; a
    // bad --scan is refused naming the flag.
    for extra in [&[][..], &["--near", &near, "--radius-m", "40"][..]] {
        let run = |scan: &str| {
            let mut args = vec!["search", "--db", &db, "--tile", &id, "--k", "25"];
            args.extend_from_slice(extra);
            args.extend_from_slice(&["--scan", scan, "--json"]);
            env.json_lines(&args)
        };
        let exact = run("exact");
        assert_eq!(exact.len(), 25);
        assert_eq!(run("compact"), exact);
        assert_eq!(run("auto"), exact);
    }
    let bad = env.fails(&["search", "--db", &db, "--tile", &id, "--scan", "fast"]);
    assert_eq!(bad.status.code(), Some(2));
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("--scan"), "{err}");

    // Epoch filter on an epoch that does not exist: refused, naming the gallery's epochs.
    let out = env.fails(&[
        "search", "--db", &db, "--tile", &id, "--epoch", "1999", "--json",
    ]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("invalid epoch '1999'") && err.contains("has epochs 2016"),
        "{err}"
    );

    // near: k nearest by centre distance, ascending; radius: everything within it.
    let k3 = env.json_lines(&[
        "near",
        "--db",
        &db,
        "--lat",
        &lat.to_string(),
        "--lon",
        &lon.to_string(),
        "--k",
        "3",
        "--json",
    ]);
    assert_eq!(k3.len(), 3);
    assert_eq!(k3[0]["id"], c["id"]);
    assert!(k3[0]["distance_m"].as_f64().unwrap() < 1e-6);
    let mut by_dist: Vec<f64> = all
        .iter()
        .map(|t| {
            skyfix::geo::distance_m(
                lat,
                lon,
                t["lat"].as_f64().unwrap(),
                t["lon"].as_f64().unwrap(),
            )
        })
        .collect();
    by_dist.sort_by(f64::total_cmp);
    for (h, d) in k3.iter().zip(&by_dist) {
        assert!((h["distance_m"].as_f64().unwrap() - d).abs() < 1e-6);
    }
    let r = env.json_lines(&[
        "near",
        "--db",
        &db,
        "--lat",
        &lat.to_string(),
        "--lon",
        &lon.to_string(),
        "--radius-m",
        "15",
        "--json",
    ]);
    assert_eq!(r.len(), inside.len());
    // A point far away still finds the k nearest.
    let far = env.json_lines(&[
        "near", "--db", &db, "--lat", "46.9", "--lon", "-92.1", "--k", "2", "--json",
    ]);
    assert_eq!(far.len(), 2);
    assert!(far[0]["distance_m"].as_f64().unwrap() > 5000.0);
}

#[test]
fn embed_resumes_and_adds_only_what_is_missing() {
    let env = Env::new();
    let db = brighton(&env, "g.sqlite", &[]);
    let tiles = count(&db, "SELECT count(*) FROM tiles");
    // Kill an embed run after its first committed batch.
    let mut child = env
        .cmd(&["embed", "--db", &db, "--batch", "4", "--quiet"])
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    loop {
        std::thread::sleep(Duration::from_millis(20));
        if child.try_wait().unwrap().is_some() {
            panic!("embed finished before it could be interrupted");
        }
        let n =
            rusqlite::Connection::open_with_flags(&db, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)
                .and_then(|c| {
                    c.query_row("SELECT count(*) FROM embeddings", [], |r| {
                        r.get::<_, i64>(0)
                    })
                })
                .unwrap_or(0);
        if n >= 4 || t0.elapsed() > Duration::from_secs(120) {
            child.kill().unwrap();
            child.wait().unwrap();
            break;
        }
    }
    let partial = count(&db, "SELECT count(*) FROM embeddings");
    assert!(partial > 0 && partial < tiles, "{partial} of {tiles}");
    let r: Value = serde_json::from_str(env.ok(&["embed", "--db", &db, "--json"]).trim()).unwrap();
    assert_eq!(r["existing"], partial);
    assert_eq!(r["embedded"].as_i64().unwrap() + partial, tiles);
    assert_eq!(count(&db, "SELECT count(*) FROM embeddings"), tiles);
    // Nothing left: a rerun embeds nothing.
    let again: Value =
        serde_json::from_str(env.ok(&["embed", "--db", &db, "--json"]).trim()).unwrap();
    assert_eq!(again["embedded"], 0);
}

fn write_manifest(dir: &Path, name: &str, model: &Path, dim: usize) -> String {
    let p = dir.join(name);
    let text = skyfix::embed::manifest::DEFAULT_MANIFEST
        .replace(
            "model = \"vit_s_focus.onnx\"",
            &format!("model = {:?}", model.display().to_string()),
        )
        .replace("dim = 384", &format!("dim = {dim}"));
    std::fs::write(&p, text).unwrap();
    p.display().to_string()
}

#[test]
fn model_mismatch_and_missing_embeddings_are_clear_errors() {
    let env = Env::new();
    let db = brighton(&env, "g.sqlite", &[]);
    // A gallery without embeddings cannot be searched.
    let png = env.path("q.png");
    env.ok(&[
        "tile",
        "--db",
        &db,
        "--id",
        "1",
        "-o",
        png.to_str().unwrap(),
    ]);
    let out = env.fails(&["search", "--db", &db, "--image", png.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("no embeddings") && err.contains("g.sqlite"),
        "{err}"
    );

    env.ok(&["embed", "--db", &db, "--quiet"]);
    let model = skyfix::embed::manifest::model_dir().join("vit_s_focus.onnx");
    // Same id, another dim: refused for search and for embed, gallery untouched.
    let wrong_dim = write_manifest(env.dir.path(), "dim.toml", &model, 512);
    let state = util::db_state(Path::new(&db));
    let out = env.fails(&[
        "search",
        "--db",
        &db,
        "--image",
        png.to_str().unwrap(),
        "--model",
        &wrong_dim,
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("dim 512") && err.contains("384"), "{err}");
    // Same id, another file (the model with an unknown protobuf field appended: still a
    // valid ONNX model, but not the file the gallery was embedded with).
    let mut bytes = std::fs::read(&model).unwrap();
    bytes.extend_from_slice(&[0xA0, 0x06, 0x01]);
    let other = env.path("other.onnx");
    std::fs::write(&other, bytes).unwrap();
    let other_m = write_manifest(env.dir.path(), "other.toml", &other, 384);
    let out = env.fails(&["embed", "--db", &db, "--model", &other_m]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("another id"), "{err}");
    let out = env.fails(&[
        "search",
        "--db",
        &db,
        "--image",
        png.to_str().unwrap(),
        "--model",
        &other_m,
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("not the file"), "{err}");
    assert_eq!(util::db_state(Path::new(&db)), state);

    // An unreadable query image and a missing model file name the file.
    let bad = env.path("bad.jpg");
    std::fs::write(&bad, b"not a jpeg").unwrap();
    let out = env.fails(&["search", "--db", &db, "--image", bad.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("bad.jpg"));
    let gone = write_manifest(env.dir.path(), "gone.toml", &env.path("gone.onnx"), 384);
    let out = env.fails(&["embed", "--db", &db, "--model", &gone]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("gone.onnx"));
    assert_eq!(util::db_state(Path::new(&db)), state);
}

/// The int8 model, picked by its shipped name, embeds the same real tiles to nearly the
/// f32 default's vectors (measured on these 17 Brighton tiles: cosine min 0.9994, mean
/// 0.9997; without the smoothing of scripts/quantize_model.py --smooth 0.9986 and 0.9994,
/// which the mean's floor refuses), and so do the static int8 model (on OpenVINO) and the
/// bf16 one; the int8 files are the ones setup.sh pins; an unknown name is a one-line error.
#[test]
fn int8_static_and_bf16_models_by_name_embed_real_tiles_close_to_the_f32_model() {
    let env = Env::new();
    // The Brighton orthophoto on a 20 m grid, one scale: few tiles, so the test stays fast.
    let db = env.path("g.sqlite").display().to_string();
    let mosaic = format!("{}@2016", util::brighton_ortho());
    env.ok(&[
        "build",
        "--db",
        &db,
        "--mosaic",
        &mosaic,
        "--tile-px",
        "256",
        "--spacing-m",
        "20",
        "--scales",
        "1",
        "--fill-rgb",
        "255,255,255",
        "--model",
        "default",
        "--quiet",
    ]);

    let state = util::db_state(Path::new(&db));
    let out = env.fails(&["embed", "--db", &db, "--model", "dinov2-vitl14"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(
        err.starts_with("error: ")
            && err.contains("'dinov2-vitl14'")
            && err.contains("dinov2-vits14, dinov2-vits14-bf16, dinov2-vits14-int8"),
        "{err}"
    );
    assert_eq!(
        util::db_state(Path::new(&db)),
        state,
        "refused: gallery unchanged"
    );

    let rep = embed_json(&env, &db, "dinov2-vits14-int8");
    assert_eq!(rep["model"], "dinov2-vits14-int8");
    let tiles = count(&db, "SELECT count(*) FROM tiles");
    assert_eq!(rep["embedded"], tiles);

    // The int8 file is the one scripts/setup.sh makes and pins.
    let int8 = recorded_model(&env, &db, "dinov2-vits14-int8");
    assert_eq!(int8["file_sha256"], pinned_sha("INT8_SHA"));
    assert_eq!(int8["embedded"], tiles);

    // Tile by tile, the int8 vector against the f32 one.
    let cos = cosines_to_f32(&db, "dinov2-vits14-int8");
    assert_eq!(cos.len() as i64, tiles);
    let (min, err) = min_and_mean_error(&cos);
    eprintln!("int8 vs f32 on {tiles} Brighton tiles: cosine min {min:.4}, mean error {err:.2e}");
    assert!(min > 0.998 && err < 5e-4, "min {min}, mean error {err}");
    // Another model all the same: not the f32 vectors.
    assert!(
        cos.iter().any(|&c| c < 0.99999),
        "int8 gave the f32 vectors"
    );

    // The static int8 model on OpenVINO: near f32, if not as near as the dynamic model (its
    // MinMax scales are fixed for every tile; measured on these tiles: cosine min 0.9949,
    // mean error 9.4e-4 against 3.1e-4; on all 854 Brighton tiles of scripts/int8.sh
    // 8.0e-4 against 4.8e-4), its file the one setup pins.
    let rep = embed_json(&env, &db, "dinov2-vits14-int8-static");
    assert_eq!(rep["model"], "dinov2-vits14-int8-static");
    assert_eq!(rep["embedded"], tiles);
    let recorded = recorded_model(&env, &db, "dinov2-vits14-int8-static");
    assert_eq!(recorded["file_sha256"], pinned_sha("STATIC_SHA"));
    let stat = cosines_to_f32(&db, "dinov2-vits14-int8-static");
    assert_eq!(stat.len() as i64, tiles);
    let (smin, serr) = min_and_mean_error(&stat);
    eprintln!(
        "static int8 vs f32 on {tiles} Brighton tiles: cosine min {smin:.4}, mean error {serr:.2e}"
    );
    assert!(smin > 0.99 && serr < 2e-3, "min {smin}, mean error {serr}");
    assert!(
        serr < 6.0 * err,
        "static error {serr} against dynamic {err}"
    );
    assert!(serr > 1e-6, "the static int8 model gave the f32 vectors");

    // Its int8 products are fast with AVX-512 or AVX-VNNI; with AVX2 alone OpenVINO runs
    // them slower than f32, and skyfix says so once on stderr (the model still runs). Capping
    // OpenVINO's instructions as oneDNN does (ONEDNN_MAX_CPU_ISA) gives that case on any CPU.
    let cpu = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let flag = |f: &str| cpu.split_whitespace().any(|w| w == f);
    let fast_int8 = flag("avx512bw") || flag("avx_vnni");
    assert_eq!(fast_int8, skyfix::embed::Int8Isa::cpu().fast());
    // `skyfix embed --model MODEL` under ONEDNN_MAX_CPU_ISA=cap (unset for None): its report
    // and what it said on stderr.
    let embed_capped = |model: &str, cap: Option<&str>| {
        let mut c = env.cmd(&["embed", "--db", &db, "--model", model, "--quiet", "--json"]);
        c.env_remove("ORT_LOG").env_remove("ONEDNN_MAX_CPU_ISA");
        if let Some(cap) = cap {
            c.env("ONEDNN_MAX_CPU_ISA", cap);
        }
        let out = c.output().unwrap();
        assert!(out.status.success(), "{model} {cap:?}");
        let rep: Value = serde_json::from_slice(&out.stdout).unwrap();
        (rep, String::from_utf8_lossy(&out.stderr).into_owned())
    };
    let static_embed = |cap: Option<&str>| {
        let (rep, said) = embed_capped("dinov2-vits14-int8-static", cap);
        assert_eq!(rep["embedded"], 0, "all embedded above");
        said
    };
    let slow = |said: &str, why: &str| {
        assert_eq!(said.lines().count(), 1, "{said}");
        assert!(
            said.starts_with("warning: model dinov2-vits14-int8-static: ")
                && said.contains(why)
                && said.contains("slower than f32"),
            "{said}"
        );
    };
    let said = static_embed(None);
    if fast_int8 {
        assert_eq!(said, "", "static int8 on a CPU with AVX-512 or AVX-VNNI");
    } else {
        slow(&said, "this CPU has neither AVX-512 nor AVX-VNNI");
    }
    let said = static_embed(Some("AVX2"));
    if fast_int8 {
        slow(
            &said,
            "ONEDNN_MAX_CPU_ISA=AVX2 keeps OpenVINO from AVX-512 and AVX-VNNI",
        );
    } else {
        slow(&said, "this CPU has neither AVX-512 nor AVX-VNNI");
    }
    assert_eq!(static_embed(Some("AVX512_CORE")), static_embed(None));

    // The bf16 model: the f32 file through OpenVINO, far closer to f32 than int8 is. On a CPU
    // without bf16 instructions it runs at f32 (OpenVINO would emulate bf16, about 80x
    // slower) and says so once on stderr; elsewhere stderr stays empty.
    let native = cpu.contains("avx512_bf16");
    assert_eq!(native, skyfix::embed::native_bf16());
    let (rep, said) = embed_capped("dinov2-vits14-bf16", None);
    if native {
        assert_eq!(said, "", "bf16 on a CPU with bf16 instructions");
    } else {
        assert_eq!(said.lines().count(), 1, "{said}");
        assert!(
            said.starts_with("warning: model dinov2-vits14-bf16: ") && said.contains("runs at f32"),
            "{said}"
        );
    }
    assert_eq!(rep["model"], "dinov2-vits14-bf16");
    assert_eq!(rep["embedded"], tiles);
    let bf16 = cosines_to_f32(&db, "dinov2-vits14-bf16");
    assert_eq!(bf16.len() as i64, tiles);
    let (bmin, berr) = min_and_mean_error(&bf16);
    eprintln!("bf16 vs f32 on {tiles} Brighton tiles: cosine min {bmin:.5}, mean error {berr:.2e}");
    assert!(bmin > 0.999 && berr < 1e-4, "min {bmin}, mean error {berr}");
    assert!(berr < err / 4.0, "bf16 error {berr} against int8 {err}");
    // Where the CPU has bf16 units, OpenVINO uses them: not the f32 vectors (elsewhere the
    // graph runs in f32, so the vectors are f32's within rounding).
    if native {
        assert!(berr > 1e-7, "bf16 gave the f32 vectors (mean error {berr})");
    } else {
        assert!(berr < 1e-5, "bf16 at f32: mean error {berr}");
    }
    // Under an ONEDNN_MAX_CPU_ISA below AVX512_CORE_BF16 OpenVINO may not use them either:
    // the model runs at f32 with one warning, on any CPU (naming the cap where the CPU has
    // bf16 instructions).
    let (rep, said) = embed_capped("dinov2-vits14-bf16", Some("AVX512_CORE_VNNI"));
    assert_eq!(rep["embedded"], 0, "all embedded above");
    assert_eq!(said.lines().count(), 1, "{said}");
    let why = if native {
        "ONEDNN_MAX_CPU_ISA=AVX512_CORE_VNNI keeps OpenVINO from this CPU's bf16 instructions"
    } else {
        "this CPU has no bf16 instructions"
    };
    assert!(
        said.starts_with("warning: model dinov2-vits14-bf16: ")
            && said.contains(why)
            && said.contains("runs at f32"),
        "{said}"
    );

    // The f32 file and precision on OpenVINO: the f32 vectors within f32 rounding (its sums
    // run in another order).
    let rep = embed_json(&env, &db, "dinov2-vits14-openvino");
    assert_eq!(rep["embedded"], tiles);
    let ov = cosines_to_f32(&db, "dinov2-vits14-openvino");
    assert_eq!(ov.len() as i64, tiles);
    let (omin, oerr) = min_and_mean_error(&ov);
    eprintln!("OpenVINO f32 vs f32 on {tiles} Brighton tiles: cosine min {omin:.6}, mean error {oerr:.2e}");
    assert!(
        omin > 0.9999 && oerr < 1e-5,
        "min {omin}, mean error {oerr}"
    );

    // A bare name that is a manifest file where skyfix runs still loads that file.
    let mine = env.path("mine");
    let model = skyfix::embed::manifest::model_dir().join("vit_s_focus_int8.onnx");
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/models/dinov2-vits14-int8.toml"
    ))
    .unwrap()
    .replace("vit_s_focus_int8.onnx", model.to_str().unwrap());
    std::fs::write(&mine, text).unwrap();
    let rep = embed_json(&env, &db, "mine");
    assert_eq!(
        (rep["embedded"].as_i64(), rep["existing"].as_i64()),
        (Some(0), Some(tiles))
    );
}

/// The sha256 that scripts/setup.sh pins in its line `VAR=...`.
fn pinned_sha(var: &str) -> String {
    let setup =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/setup.sh")).unwrap();
    let prefix = format!("{var}=");
    setup
        .lines()
        .find_map(|l| l.strip_prefix(prefix.as_str()))
        .unwrap_or_else(|| panic!("setup.sh pins {var}"))
        .to_string()
}

/// Model `id`'s entry in `skyfix info --db DB --json`.
fn recorded_model(env: &Env, db: &str, id: &str) -> Value {
    let info: Value = serde_json::from_str(env.ok(&["info", "--db", db, "--json"]).trim()).unwrap();
    info["models"]
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["id"] == id)
        .unwrap_or_else(|| panic!("model {id} recorded"))
        .clone()
}

/// `skyfix embed --db DB --model MODEL --quiet --json`, its report.
fn embed_json(env: &Env, db: &str, model: &str) -> Value {
    serde_json::from_str(
        env.ok(&["embed", "--db", db, "--model", model, "--quiet", "--json"])
            .trim(),
    )
    .unwrap()
}

/// Cosine of each tile's `model` vector with its f32 default one, in gallery `db`.
fn cosines_to_f32(db: &str, model: &str) -> Vec<f32> {
    cosines(db, "dinov2-vits14-mean", model)
}

/// Cosine of each tile's vectors of models `a` and `b`, in gallery `db`.
fn cosines(db: &str, a: &str, b: &str) -> Vec<f32> {
    let c = rusqlite::Connection::open(db).unwrap();
    let mut st = c
        .prepare(
            "SELECT a.vector, b.vector FROM embeddings a JOIN embeddings b USING (tile_id)
             WHERE a.model_id = ?1 AND b.model_id = ?2",
        )
        .unwrap();
    let floats = |b: Vec<u8>| -> Vec<f32> {
        b.chunks(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect()
    };
    st.query_map([a, b], |r| {
        Ok((r.get::<_, Vec<u8>>(0)?, r.get::<_, Vec<u8>>(1)?))
    })
    .unwrap()
    .map(|r| {
        let (a, b) = r.unwrap();
        floats(a).iter().zip(floats(b)).map(|(x, y)| x * y).sum()
    })
    .collect()
}

/// The smallest cosine and the mean of `1 - cosine`.
fn min_and_mean_error(cos: &[f32]) -> (f32, f32) {
    let min = cos.iter().copied().fold(f32::INFINITY, f32::min);
    let err = cos.iter().map(|c| 1.0 - c).sum::<f32>() / cos.len() as f32;
    (min, err)
}

/// The model's fixed input sizes made constants (`onnx::with_static_dims`, which lets ONNX
/// Runtime compute the position embedding's bicubic resize once, at load) change no bit of
/// either shipped model's output: two real photo crops in one batch, each model run on its
/// graph with and without the rewrite; the one-pass rewrite makes the same bytes.
#[test]
fn fixed_input_sizes_leave_the_shipped_models_outputs_bit_for_bit() {
    use ort::value::Tensor;
    use skyfix::embed::{init_runtime, onnx, preprocess_into, session_builder, Manifest};

    init_runtime().unwrap();
    let photo = image::open(util::data("brighton_beach/drone/DJI_0019.JPG"))
        .unwrap()
        .to_rgb8();
    for name in ["default", "dinov2-vits14-int8"] {
        let m = Manifest::from_arg(Some(Path::new(name))).unwrap();
        let side = m.input_size;
        let per = 3 * (side * side) as usize;
        let mut px = vec![0f32; 2 * per];
        for (i, out) in px.chunks_mut(per).enumerate() {
            let crop = image::imageops::crop_imm(&photo, 300 * i as u32, 200, 3 * side, 3 * side);
            let img = image::imageops::resize(
                &crop.to_image(),
                side,
                side,
                image::imageops::FilterType::Triangle,
            );
            preprocess_into(&m, &img, out);
        }
        let bytes = std::fs::read(&m.model).unwrap();
        let plain = onnx::with_output(&bytes, &m.output).unwrap();
        let fixed = onnx::with_static_dims(&plain).expect("the shipped model fixes 224 x 224");
        // The one-pass rewrite skyfix loads models with gives the two passes' bytes, and
        // finds nothing more to do on its own result.
        let once = onnx::with_outputs_and_static_dims(&bytes, Some(&[m.output.as_str()])).unwrap();
        assert!(
            once.as_ref() == fixed.as_slice(),
            "{name}: one pass differs"
        );
        let again = onnx::with_outputs_and_static_dims(&fixed, None).unwrap();
        assert!(matches!(again, std::borrow::Cow::Borrowed(_)), "{name}");
        let run = |graph: &[u8]| -> Vec<f32> {
            let mut s = session_builder(2)
                .unwrap()
                .commit_from_memory(graph)
                .unwrap();
            let input = s.inputs[0].name.clone();
            let side = side as i64;
            let t = Tensor::from_array(([2, 3, side, side], px.clone())).unwrap();
            let out = s.run(ort::inputs![input.as_str() => t]).unwrap();
            out[0].try_extract_tensor::<f32>().unwrap().1.to_vec()
        };
        let (a, b) = (run(&plain), run(&fixed));
        assert_eq!(a.len(), 2 * 257 * 384, "{name}");
        let differ = a
            .iter()
            .zip(&b)
            .filter(|(x, y)| x.to_bits() != y.to_bits())
            .count();
        assert_eq!(differ, 0, "{name}: {differ} of {} values differ", a.len());
    }
}

/// A manifest's `precision = "bf16"`, or `provider = "openvino"` alone, runs its graph on ONNX
/// Runtime's OpenVINO provider (the toy model here: within bf16's rounding of its f32
/// vectors, or at f32 within float rounding of them); a library without that provider beside
/// it is one clear line naming what needs it and the set-up, and leaves the gallery as it
/// was.
#[test]
fn openvino_manifests_run_there_and_its_absence_is_one_line() {
    let env = Env::new();
    let t = util::toy();
    let db = env.path("g.sqlite");
    util::copy_gallery(&util::toy_gallery(), &db);
    let db = db.display().to_string();
    // The ONNX Runtime library alone in a folder: no OpenVINO provider beside it.
    let lone = env.path("lone");
    std::fs::create_dir(&lone).unwrap();
    let lib = lone.join("libonnxruntime.so");
    std::fs::copy(skyfix::embed::manifest::ort_library(), &lib).unwrap();
    let tiles = count(&db, "SELECT count(*) FROM tiles");

    // (id, manifest field, what the error names, least cosine to the CPU provider's vectors)
    for (id, field, named, least) in [
        (
            "toy-bf16",
            ("precision", "\"bf16\""),
            "bf16 precision",
            0.999,
        ),
        (
            "toy-ov",
            ("provider", "\"openvino\""),
            "provider openvino",
            0.99999,
        ),
    ] {
        let manifest = env.path(&format!("{id}.toml"));
        let quoted = format!("\"{id}\"");
        std::fs::write(
            &manifest,
            util::toy_manifest(&t.onnx, &[("id", quoted.as_str()), field]),
        )
        .unwrap();
        let manifest = manifest.display().to_string();

        let state = util::db_state(Path::new(&db));
        let out = env
            .cmd(&["embed", "--db", &db, "--model", &manifest, "--quiet"])
            .env("ORT_DYLIB_PATH", &lib)
            .env_remove("ORT_LOG")
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(1), "{id}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(err.lines().count(), 1, "{err}");
        assert!(
            err.starts_with("error: ")
                && err.contains(named)
                && err.contains("OpenVINO")
                && err.contains("scripts/setup.sh"),
            "{err}"
        );
        assert_eq!(util::db_state(Path::new(&db)), state, "gallery unchanged");

        // With the shipped library it embeds.
        let rep = embed_json(&env, &db, &manifest);
        assert_eq!(
            (rep["model"].as_str(), rep["embedded"].as_i64()),
            (Some(id), Some(tiles))
        );
        let cos = cosines(&db, "toy", id);
        assert_eq!(cos.len() as i64, tiles);
        for c in cos {
            assert!(c > least, "{id}: cosine {c}");
        }
    }
}
