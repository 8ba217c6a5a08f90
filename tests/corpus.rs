//! The bad-input corpus: every command over a table of malformed inputs (files, numbers,
//! manifests, stored database values). Each case must end with exit code 1 or 2, exactly one
//! `error:` line naming the culprit, no panic or abort, a peak memory under
//! [`MEMORY_BOUND_MIB`] (every run is held to [`util::ADDRESS_LIMIT`] of address space, so a
//! regression that allocates without bound fails instead of taking the machine down), and
//! the gallery it was given unchanged. The toy model keeps each run to a fraction of a second.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use crate::util::{self, Env};

/// The most resident memory any malformed input may cost a command, MiB.
pub const MEMORY_BOUND_MIB: f64 = 512.0;

/// One malformed input through one command.
pub struct Case {
    pub args: Vec<String>,
    /// 1 (a failure) or 2 (a bad value); None: either.
    pub code: Option<i32>,
    /// Text the error line must contain (the file, flag or gallery at fault).
    pub needle: String,
    /// A gallery that must be left as it was.
    pub db: Option<PathBuf>,
}

impl Case {
    pub fn new(args: &[&str], code: Option<i32>, needle: &str, db: Option<&Path>) -> Case {
        Case {
            args: args.iter().map(|a| a.to_string()).collect(),
            code,
            needle: needle.to_string(),
            db: db.map(Path::to_path_buf),
        }
    }
}

/// Runs one case and returns what is wrong with its outcome, if anything.
fn check(env: &Env, c: &Case) -> Option<String> {
    let before = c.db.as_deref().map(util::db_state);
    let args: Vec<&str> = c.args.iter().map(String::as_str).collect();
    let m = util::measured(env.cmd(&args), Duration::from_secs(60));
    let errors: Vec<&str> = m
        .stderr
        .lines()
        .filter(|l| l.starts_with("error: "))
        .collect();
    let why = if m.timed_out {
        "did not end within 60 s".to_string()
    } else if m.signal.is_some() || m.stderr.contains("panicked") {
        format!("crashed (signal {:?})", m.signal)
    } else if !matches!(m.code, Some(1) | Some(2)) || c.code.is_some_and(|k| m.code != Some(k)) {
        format!("exit code {:?}, expected {:?}", m.code, c.code)
    } else if errors.len() != 1 {
        format!("{} error lines", errors.len())
    } else if m
        .stderr
        .lines()
        .any(|l| !l.starts_with("error: ") && !l.starts_with("warning: "))
    {
        "stderr holds more than error: and warning: lines".to_string()
    } else if !errors[0].contains(&c.needle) {
        format!("error does not name '{}'", c.needle)
    } else if let Some(flag) = unknown_flag(env, &args, errors[0]) {
        format!("the error's hint names {flag}, which the command does not have")
    } else if m.peak_rss_mib > MEMORY_BOUND_MIB {
        format!("peak memory {:.0} MiB", m.peak_rss_mib)
    } else if c.db.as_deref().map(util::db_state) != before {
        "the gallery changed".to_string()
    } else {
        return None;
    };
    Some(format!("skyfix {}: {why}\n{}", c.args.join(" "), m.stderr))
}

/// A `--flag` that the error line names but the command's `--help` does not list.
fn unknown_flag(env: &Env, args: &[&str], error: &str) -> Option<String> {
    static HELP: std::sync::Mutex<Vec<(String, String)>> = std::sync::Mutex::new(Vec::new());
    let sub: Vec<&str> = args
        .iter()
        .take(2)
        .take_while(|a| !a.starts_with('-'))
        .copied()
        .collect();
    let key = sub.join(" ");
    let help = {
        let mut cache = HELP.lock().unwrap();
        match cache.iter().find(|(k, _)| *k == key) {
            Some((_, h)) => h.clone(),
            None => {
                let h = env.ok(&[&sub[..], &["--help"]].concat());
                cache.push((key, h.clone()));
                h
            }
        }
    };
    let flags = error.split(|c: char| !(c.is_ascii_alphanumeric() || c == '-'));
    flags
        .filter(|w| w.starts_with("--") && w.len() > 2)
        .find(|w| {
            !help
                .split(|c: char| c.is_whitespace() || c == ',' || c == '=' || c == '[')
                .any(|h| h == *w)
        })
        .map(str::to_string)
}

/// Runs every case (two at a time) and fails listing each case that went wrong.
pub fn run_all(env: &Env, cases: &[Case]) {
    let next = AtomicUsize::new(0);
    let failures = std::sync::Mutex::new(Vec::new());
    std::thread::scope(|s| {
        for _ in 0..2 {
            s.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::SeqCst);
                let Some(c) = cases.get(i) else { break };
                if let Some(f) = check(env, c) {
                    failures.lock().unwrap().push(f);
                }
            });
        }
    });
    let f = failures.into_inner().unwrap();
    assert!(
        f.is_empty(),
        "{} of {} cases failed:\n{}",
        f.len(),
        cases.len(),
        f.join("\n")
    );
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

/// The malformed files of the corpus, made in `env`.
struct Files {
    /// Not regular files or too large: every reader refuses them before reading.
    special: Vec<PathBuf>,
    /// Image files whose content cannot support a fix.
    images: Vec<PathBuf>,
    text: PathBuf,
}

/// A PNG chunk with its CRC-32.
fn png_chunk(kind: &[u8], data: &[u8]) -> Vec<u8> {
    let mut crc = 0xFFFF_FFFFu32;
    for &b in kind.iter().chain(data) {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    let len = (data.len() as u32).to_be_bytes();
    [&len[..], kind, data, &(!crc).to_be_bytes()[..]].concat()
}

fn make_files(env: &Env) -> Files {
    let zero_link = env.path("zero.jpg");
    std::os::unix::fs::symlink("/dev/zero", &zero_link).unwrap();
    let fifo = env.path("fifo.jpg");
    let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
    // SAFETY: mkfifo on a NUL-terminated path we own.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0);
    let dir = env.path("folder.jpg");
    std::fs::create_dir(&dir).unwrap();
    // 3 GiB, sparse: larger than any limit, costs no disk.
    let big = env.path("big.jpg");
    std::fs::File::create(&big)
        .unwrap()
        .set_len(3 << 30)
        .unwrap();
    let text = env.path("notes.jpg");
    std::fs::write(&text, "not an image, not a CSV\n").unwrap();
    let empty = env.path("empty.jpg");
    std::fs::write(&empty, b"").unwrap();
    let jpeg = util::textured_jpeg(400, 300, "");
    let truncated = env.path("truncated.jpg");
    std::fs::write(&truncated, &jpeg[..jpeg.len() * 6 / 10]).unwrap();
    // Cut short, with an end-of-image marker appended: the marker check alone passes it.
    let cut_eoi = env.path("cut_eoi.jpg");
    std::fs::write(
        &cut_eoi,
        [&jpeg[..jpeg.len() * 6 / 10], &[0xFF, 0xD9]].concat(),
    )
    .unwrap();
    let one_px = env.path("one.png");
    image::RgbImage::from_pixel(1, 1, image::Rgb([90, 120, 60]))
        .save(&one_px)
        .unwrap();
    let uniform = env.path("uniform.png");
    image::RgbImage::from_pixel(300, 200, image::Rgb([90, 120, 60]))
        .save(&uniform)
        .unwrap();
    // A PNG header claiming 100000 x 100000 px (30 GB decoded).
    let mut ihdr = Vec::new();
    ihdr.extend(100_000u32.to_be_bytes());
    ihdr.extend(100_000u32.to_be_bytes());
    ihdr.extend([8, 2, 0, 0, 0]);
    let huge = env.path("huge.png");
    let png = [
        &b"\x89PNG\r\n\x1a\n"[..],
        &png_chunk(b"IHDR", &ihdr),
        &png_chunk(b"IDAT", &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01]),
        &png_chunk(b"IEND", &[]),
    ]
    .concat();
    std::fs::write(&huge, png).unwrap();
    let high = env.path("high.jpg");
    std::fs::write(
        &high,
        util::textured_jpeg(
            400,
            300,
            r#"<x drone-dji:RelativeAltitude="+1000000000.0"/>"#,
        ),
    )
    .unwrap();
    Files {
        special: vec![PathBuf::from("/dev/zero"), zero_link, fifo, dir, big],
        images: vec![
            text.clone(),
            empty,
            truncated,
            cut_eoi,
            one_px,
            uniform,
            huge,
            high,
        ],
        text,
    }
}

/// Every reader over every malformed file: photos (locate, search, a flight), query sets,
/// manifests, mosaics, routes, positions files and the gallery path itself.
#[test]
fn malformed_files_through_every_command() {
    let env = Env::new();
    let db = env.path("g.sqlite");
    util::copy_gallery(&util::toy_gallery(), &db);
    let g = s(&db);
    let f = make_files(&env);
    let mut cases = Vec::new();
    let bbox = "--bbox=-180,-85,180,85";
    for p in f.special.iter().chain(&f.images) {
        let p = s(p);
        let d = Some(db.as_path());
        cases.push(Case::new(
            &["locate", "--db", &g, &p, "--hfov-deg", "80"],
            Some(1),
            &p,
            d,
        ));
        if !p.ends_with("high.jpg") {
            // (search embeds the centred square: it has no use for a footprint)
            let search = ["search", "--db", &g, "--image", &p];
            cases.push(Case::new(&search, Some(1), &p, d));
        }
    }
    for p in f.special.iter().chain([&f.text]) {
        let p = s(p);
        let d = Some(db.as_path());
        let m = format!("{p}@2021");
        cases.push(Case::new(
            &["track", "--db", &g, "--flight", &p],
            Some(1),
            "",
            d,
        ));
        cases.push(Case::new(
            &["eval", "--db", &g, "--queries", &p],
            Some(1),
            &p,
            d,
        ));
        cases.push(Case::new(
            &["embed", "--db", &g, "--model", &p],
            Some(1),
            &p,
            d,
        ));
        cases.push(Case::new(
            &["build", "--db", &g, "--mosaic", &m],
            Some(1),
            &p,
            d,
        ));
        let route = [
            "export", "--db", &g, "--route", &p, "--format", "gallery", "-o",
        ];
        let out = s(&env.path("out.sqlite"));
        cases.push(Case::new(&[&route[..], &[&out]].concat(), Some(1), &p, d));
        cases.push(Case::new(&["info", "--db", &p], Some(1), &p, None));
        cases.push(Case::new(&["tiles", "--db", &p], Some(1), &p, None));
        let out = s(&env.path("x.mbtiles"));
        let export = [
            "export", "--db", &p, bbox, "--format", "mbtiles", "-o", &out,
        ];
        cases.push(Case::new(&export, Some(1), &p, None));
        let plan = ["build", "--db", &g, "--plan", &p];
        cases.push(Case::new(&plan, Some(1), &p, d));
        let cat = s(&env.path("x.catalog"));
        cases.push(Case::new(&["catalog", "-o", &cat, &p], Some(1), &p, None));
        // A DenseUAV root whose positions file is the malformed file.
        let root = env.path(&format!("root{}", cases.len()));
        std::fs::create_dir(&root).unwrap();
        let positions = root.join("Dense_GPS_ALL.txt");
        std::os::unix::fs::symlink(&p, &positions).unwrap();
        let import = ["import", "denseuav", "--root", &s(&root), "--db", &g];
        cases.push(Case::new(&import, Some(1), "Dense_GPS_ALL.txt", d));
    }
    run_all(&env, &cases);
    assert!(!env.path("out.sqlite").exists() && !env.path("x.mbtiles").exists());
    assert!(!env.path("x.catalog").exists());
}

/// Numbers no command can use: NaN, infinities, zero or negative where they mean nothing,
/// absurd sizes. Each is refused before any work with exit 2, naming its flag.
#[test]
fn bad_numbers_through_every_command() {
    let env = Env::new();
    let db = env.path("g.sqlite");
    util::copy_gallery(&util::toy_gallery(), &db);
    let g = s(&db);
    let t = util::toy();
    let p = util::textured_photo(&env);
    let m = format!("{}@2020", t.raster.display());
    let d = Some(db.as_path());
    let mut cases = Vec::new();
    let mut add = |cmd: &[&str], flag: &str, values: &[&str]| {
        for v in values {
            let a: Vec<String> = cmd
                .iter()
                .map(|x| x.to_string())
                .chain([format!("--{flag}={v}")])
                .collect();
            let a: Vec<&str> = a.iter().map(String::as_str).collect();
            // Messages name one scale of --scales.
            let needle = flag.strip_suffix("scales").map_or(flag, |_| "scale");
            cases.push(Case::new(&a, Some(2), needle, d));
        }
    };
    let build = ["build", "--db", &g, "--mosaic", &m];
    add(&build, "spacing-m", &["nan", "inf", "-1", "0"]);
    // A grid too fine for the area, into a new gallery: refused with its cell count.
    let new_db = s(&env.path("new.sqlite"));
    add(
        &["build", "--db", &new_db, "--mosaic", &m],
        "spacing-m",
        &["0.001", "0.01"],
    );
    add(&build, "scales", &["nan", "1e9", "0"]);
    add(&build, "max-nodata", &["nan", "-0.1", "2"]);
    add(&build, "tile-px", &["0", "100000"]);
    add(&build, "out-px", &["1", "100000"]);
    add(&build, "zoom", &["30"]);
    add(&build, "batch", &["0", "1000000"]);
    let locate = ["locate", "--db", &g, &p];
    add(&locate, "hfov-deg", &["0", "180", "nan", "-10"]);
    add(&locate, "altitude-m", &["-5", "0", "nan", "inf", "1e12"]);
    add(&locate, "min-score", &["nan", "2"]);
    add(&locate, "radius-m", &["nan", "0", "-1", "inf"]);
    add(&locate, "k", &["0", "100000000000"]);
    add(&locate, "rotations", &["0", "1000"]);
    add(&locate, "refine-candidates", &["0", "100000"]);
    add(&locate, "min-inliers", &["0", "3"]);
    add(&locate, "epoch", &["a\nb", "2099"]);
    let track = ["track", "--db", &g, "--flight", &p];
    add(&track, "window-m", &["nan", "-1", "0"]);
    add(&track, "accel", &["nan", "-1"]);
    add(&track, "max-misses", &["0"]);
    add(&track, "rotations", &["0"]);
    let eval = ["eval", "--db", &g, "--queries", &p];
    add(&eval, "hit-m", &["nan", "0"]);
    add(&eval, "sdm-m-scale", &["nan", "0"]);
    add(&eval, "k", &["0", "1000000000"]);
    add(&eval, "fuse-k", &["0"]);
    add(&eval, "radius-m", &["nan"]);
    add(&eval, "hfov-deg", &["nan"]);
    add(
        &["search", "--db", &g, "--tile", "1"],
        "k",
        &["0", "1000000000"],
    );
    add(
        &["search", "--db", &g, "--tile", "1", "--near", "0,0"],
        "radius-m",
        &["nan", "-1"],
    );
    add(
        &["search", "--db", &g, "--tile", "1"],
        "bbox",
        &["nan,0,1,1", "1,0,0,1"],
    );
    add(
        &["near", "--db", &g, "--lon", "0", "--k", "1"],
        "lat",
        &["nan", "91"],
    );
    add(
        &["near", "--db", &g, "--lat", "0", "--k", "1"],
        "lon",
        &["200"],
    );
    add(
        &["near", "--db", &g, "--lat", "0", "--lon", "0"],
        "k",
        &["0"],
    );
    add(
        &["near", "--db", &g, "--lat", "0", "--lon", "0"],
        "radius-m",
        &["nan", "-1"],
    );
    add(&["embed", "--db", &g], "batch", &["0", "1000000"]);
    add(&["tiles", "--db", &g], "scale", &["nan", "-1"]);
    // An epoch the gallery does not hold: refused, listing the ones it has.
    add(&["tiles", "--db", &g], "epoch", &["2099"]);
    add(&["search", "--db", &g, "--tile", "1"], "epoch", &["2099"]);
    add(&["search", "--db", &g, "--tile", "1"], "scale", &["nan"]);
    let out = s(&env.path("out.sqlite"));
    let export = ["export", "--db", &g, "--format", "gallery", "-o", &out];
    add(&export, "bbox", &["nan,0,1,1", "0,0,0,0"]);
    add(
        &[&export[..], &["--route", &p]].concat(),
        "buffer-m",
        &["nan", "-1"],
    );
    add(
        &[&export[..], &["--bbox=-180,-85,180,85"]].concat(),
        "zoom",
        &["30", "5-2"],
    );
    let root = s(env.dir.path());
    let import = ["import", "denseuav", "--root", &root, "--db", &g];
    add(&import, "zoom", &["30"]);
    add(&import, "out-px", &["1"]);
    add(&import, "epochs", &["a,a", "a\nb,c"]);
    cases.push(Case::new(
        &["tiles", "--db", &g, "--epoch", "2099"],
        Some(2),
        "has epochs 2020",
        d,
    ));
    // An epoch label that does not print on one line.
    let bad_epoch = format!("{}@a\nb", t.raster.display());
    cases.push(Case::new(
        &["build", "--db", &g, "--mosaic", &bad_epoch],
        Some(2),
        "epoch",
        d,
    ));
    run_all(&env, &cases);
    assert!(
        !env.path("new.sqlite").exists(),
        "a refused build creates no gallery"
    );
}

/// Manifests that do not fit their model (pooling, dim, output, input size, NaN std, a
/// device as the model file) and manifests that reuse an id with other pre-processing or
/// another execution provider: each
/// fails before anything is written, naming the manifest, model or field.
#[test]
fn bad_manifests_change_nothing() {
    let env = Env::new();
    let db = env.path("g.sqlite");
    util::copy_gallery(&util::toy_gallery(), &db);
    let g = s(&db);
    let t = util::toy();
    let notes = env.path("notes.onnx");
    std::fs::write(&notes, "not a model").unwrap();
    // The toy model with an unknown protobuf field appended: valid, but another file.
    let other = env.path("other.onnx");
    std::fs::write(&other, [util::toy_onnx(), vec![0xA0, 0x06, 0x01]].concat()).unwrap();
    let bad = |name: &str, model: &Path, extra: &[(&str, &str)]| {
        let p = env.path(name);
        std::fs::write(&p, util::toy_manifest(model, extra)).unwrap();
        s(&p)
    };
    let id = ("id", "\"bad\"");
    let table: Vec<(String, &str)> = vec![
        (bad("dim.toml", &t.onnx, &[id, ("dim", "4")]), "dim 4"),
        (
            bad("mean.toml", &t.onnx, &[id, ("pooling", "\"mean\"")]),
            "pooling",
        ),
        (
            bad("cls.toml", &t.onnx, &[id, ("pooling", "\"cls\"")]),
            "pooling",
        ),
        (
            bad("out.toml", &t.onnx, &[id, ("output", "\"nope\"")]),
            "nope",
        ),
        (
            bad("size.toml", &t.onnx, &[id, ("input_size", "8")]),
            "input_size",
        ),
        (
            bad("std.toml", &t.onnx, &[id, ("std", "[nan, 1.0, 1.0]")]),
            "std",
        ),
        (bad("dev.toml", Path::new("/dev/zero"), &[id]), "/dev/zero"),
        (bad("text.toml", &notes, &[id]), "notes.onnx"),
        (
            bad("same-mean.toml", &t.onnx, &[("mean", "[0.1, 0.0, 0.0]")]),
            "mean",
        ),
        (bad("same-file.toml", &other, &[]), "file sha256"),
        (
            bad("same-order.toml", &t.onnx, &[("channel_order", "\"bgr\"")]),
            "channel_order",
        ),
        (
            bad("same-input.toml", &t.onnx, &[("input", "\"nope\"")]),
            "nope",
        ),
        // The same file on another execution provider gives other vectors.
        (
            bad(
                "same-provider.toml",
                &t.onnx,
                &[("provider", "\"openvino\"")],
            ),
            "provider",
        ),
    ];
    let d = Some(db.as_path());
    let mut cases = Vec::new();
    for (m, needle) in &table {
        cases.push(Case::new(
            &["embed", "--db", &g, "--model", m],
            Some(1),
            needle,
            d,
        ));
        // A build that would embed afterwards fails before cutting a tile.
        let build = [
            "build",
            "--db",
            &g,
            "--mosaic",
            &format!("{}@2021", t.raster.display()),
        ];
        cases.push(Case::new(
            &[&build[..], &["--model", m]].concat(),
            Some(1),
            needle,
            d,
        ));
    }
    // Queries refuse a manifest that differs from the gallery's model, naming the field.
    let mean = &table[8].0;
    let photo = util::textured_photo(&env);
    cases.push(Case::new(
        &["search", "--db", &g, "--image", &photo, "--model", mean],
        Some(1),
        "mean",
        d,
    ));
    run_all(&env, &cases);
    let new_db = env.path("new.sqlite");
    let m = format!("{}@2020", t.raster.display());
    let out = util::measured(
        env.cmd(&[
            "build",
            "--db",
            &s(&new_db),
            "--mosaic",
            &m,
            "--model",
            &table[0].0,
        ]),
        Duration::from_secs(60),
    );
    assert_eq!(out.code, Some(1), "{}", out.stderr);
    assert!(
        !new_db.exists(),
        "a build with a bad model creates no gallery"
    );
}

/// Values no skyfix writes, stored in a gallery: each is an error naming the gallery (or the
/// flag of the stored value), never a crash or an allocation of the stored size.
#[test]
fn corrupt_stored_values_are_named_errors() {
    let env = Env::new();
    let t = util::toy();
    let p = util::textured_photo(&env);
    let nan_manifest = util::toy_manifest(&t.onnx, &[("std", "[nan, 1.0, 1.0]")]);
    let table: Vec<(String, &[&str], &str)> = vec![
        (
            "UPDATE models SET dim = 999999999".into(),
            &["locate", "--no-refine"],
            "",
        ),
        (
            "UPDATE models SET dim = -5".into(),
            &["search", "--tile", "1"],
            "",
        ),
        (
            "UPDATE models SET file_sha256 = ''".into(),
            &["locate", "--no-refine"],
            "",
        ),
        (
            "UPDATE models SET manifest = 'garbage'".into(),
            &["locate", "--no-refine"],
            "",
        ),
        (
            format!("UPDATE models SET manifest = '{nan_manifest}'"),
            &["locate", "--no-refine"],
            "",
        ),
        (
            "UPDATE gallery SET value = '99' WHERE key = 'zoom'".into(),
            &["info"],
            "",
        ),
        (
            "UPDATE gallery SET value = 'gif' WHERE key = 'format'".into(),
            &["locate"],
            "",
        ),
        (
            "UPDATE gallery SET value = 'nope' WHERE key = 'default_model'".into(),
            &["locate"],
            "",
        ),
        (
            "UPDATE gallery SET value = '1e-9' WHERE key = 'spacing_m'".into(),
            &["build"],
            "spacing-m",
        ),
        (
            "UPDATE tiles SET image = x'00'".into(),
            &["tile", "--id", "1", "-o", "t.png"],
            "",
        ),
        (
            "UPDATE tiles SET image = substr(image, 1, 200)".into(),
            &["tile", "--id", "1", "-o", "t.png"],
            "",
        ),
        (
            "UPDATE tiles SET lat = 999".into(),
            &["locate", "--no-refine"],
            "",
        ),
        (
            "UPDATE tiles SET scale = -1".into(),
            &["search", "--tile", "1"],
            "",
        ),
        (
            "UPDATE tiles SET width_m = -1".into(),
            &["locate", "--no-refine"],
            "",
        ),
        ("UPDATE tiles SET px = -1".into(), &["tiles"], ""),
        (
            "UPDATE embeddings SET vector = x'0000'".into(),
            &["search", "--tile", "1"],
            "",
        ),
        ("PRAGMA user_version = 99".into(), &["info"], ""),
        ("PRAGMA application_id = 7".into(), &["tiles"], ""),
    ];
    let mut cases = Vec::new();
    for (i, (sql, cmd, needle)) in table.iter().enumerate() {
        let db = env.path(&format!("bad{i}.sqlite"));
        util::copy_gallery(&util::toy_gallery(), &db);
        rusqlite::Connection::open(&db)
            .unwrap()
            .execute_batch(sql)
            .unwrap();
        let g = s(&db);
        let mut a: Vec<&str> = vec![cmd[0], "--db", &g];
        a.extend(&cmd[1..]);
        let m = format!("{}@2020", t.raster.display());
        match cmd[0] {
            "locate" => a.push(&p),
            "build" => a.extend(["--mosaic", &m]),
            _ => {}
        }
        let needle = if needle.is_empty() {
            g.as_str()
        } else {
            needle
        };
        let a: Vec<String> = a.iter().map(|x| x.to_string()).collect();
        let a: Vec<&str> = a.iter().map(String::as_str).collect();
        cases.push(Case::new(&a, None, needle, Some(&db)));
    }
    run_all(&env, &cases);
    assert!(!env.path("t.png").exists());
}

/// A CSV as a spreadsheet program writes it: a byte-order mark, a header, CRLF line ends.
fn spreadsheet_csv(env: &Env, name: &str, rows: &[&str]) -> String {
    let body: String = rows.iter().map(|r| format!("{r}\r\n")).collect();
    let p = env.path(name);
    std::fs::write(&p, format!("\u{feff}path,lat,lon\r\n{body}")).unwrap();
    s(&p)
}

/// Rows no reader can use, in every CSV a command takes (query sets, flights, headings),
/// each with the same message everywhere; headings that are not files; and outputs that
/// are another output or an input of the same command.
#[test]
fn bad_rows_and_clashing_paths_through_every_command() {
    let env = Env::new();
    let db = env.path("g.sqlite");
    util::copy_gallery(&util::toy_gallery(), &db);
    let g = s(&db);
    let d = Some(db.as_path());
    util::textured_photo(&env);
    let mut cases = Vec::new();
    let good = spreadsheet_csv(&env, "good.csv", &["p.jpg,0,0"]);
    let rows: [(&str, &str); 5] = [
        ("p.jpg,nan,5", "line 2: lat/lon 'nan,5' is not a position"),
        ("p.jpg,91,0", "line 2: lat/lon '91,0' is not a position"),
        (
            "p.jpg,1e309,0",
            "line 2: lat/lon '1e309,0' is not a position",
        ),
        ("nope.jpg,0,0", "line 2: no such photo"),
        (
            "p.jpg,0,0\r\n./p.jpg,0,0",
            "line 3: ./p.jpg is listed twice (first on line 2)",
        ),
    ];
    for (i, (row, needle)) in rows.iter().enumerate() {
        let csv = spreadsheet_csv(&env, &format!("bad{i}.csv"), &[row]);
        for cmd in [
            &["eval", "--db", &g, "--queries", &csv][..],
            &["track", "--db", &g, "--flight", &csv],
            &["geotag", "--db", &g, "--flight", &csv],
        ] {
            cases.push(Case::new(cmd, Some(1), needle, d));
        }
    }
    let f = make_files(&env);
    let headings = |h: &str| {
        [
            "eval",
            "--db",
            &g,
            "--queries",
            &good,
            "--headings",
            h,
            "--known-headings",
        ]
        .map(String::from)
    };
    for p in f.special.iter().chain([&f.text]) {
        let h = headings(&s(p));
        let h: Vec<&str> = h.iter().map(String::as_str).collect();
        cases.push(Case::new(&h, Some(1), &s(p), d));
    }
    for (body, needle) in [
        (
            "p.jpg,nan\n",
            "line 1: heading 'nan' is not a finite number",
        ),
        ("p.jpg,10\n./p.jpg,10\n", "line 2: ./p.jpg is listed twice"),
        ("p.jpg\n", "line 1: expected path,heading_deg"),
    ] {
        let p = env.path(&format!("h{}.csv", cases.len()));
        std::fs::write(&p, body).unwrap();
        let h = headings(&s(&p));
        let h: Vec<&str> = h.iter().map(String::as_str).collect();
        cases.push(Case::new(&h, Some(1), needle, d));
    }
    clashing_outputs(&env, &g, &good, &mut cases);
    run_all(&env, &cases);
    for out in ["out.txt", "r.json", "x.png"] {
        assert!(
            !env.path(out).exists(),
            "{out} written by a refused command"
        );
    }
}

/// Outputs that are another output or an input: refused with exit 2, naming both flags.
fn clashing_outputs(env: &Env, g: &str, flight: &str, cases: &mut Vec<Case>) {
    let d = Some(Path::new(g));
    let geotag = ["geotag", "--db", g, "--flight", flight];
    let link = env.path("link.csv");
    std::os::unix::fs::symlink(flight, &link).unwrap();
    let link = s(&link);
    for (a, b, needle) in [
        ("out.txt", "out.txt", "same file as --csv"),
        ("out.txt", "./out.txt", "same file as --csv"),
        (flight, "geo.txt", "is the input --flight"),
        (&link, "geo.txt", "is the input --flight"),
        ("p.jpg", "geo.txt", "is the input --flight"),
    ] {
        let args = [&geotag[..], &["--csv", a, "--odm-geo", b, "--force"]].concat();
        cases.push(Case::new(&args, Some(2), needle, d));
    }
    let eval = ["eval", "--db", g, "--queries", flight];
    let twice = [&eval[..], &["--json", "r.json", "--report", "./r.json"]].concat();
    cases.push(Case::new(&twice, Some(2), "same file as --json", d));
    let over_db = [&eval[..], &["--json", g]].concat();
    cases.push(Case::new(&over_db, Some(2), "is the input --db", d));
    let export = [
        "export", "--db", g, "--format", "gallery", "-o", g, "--force",
    ];
    cases.push(Case::new(&export, Some(2), "is the input --db", d));
    let tile = ["tile", "--db", g, "--id", "1", "-o", g];
    cases.push(Case::new(&tile, Some(2), "is the input --db", d));
    // A copy of the toy raster: a regression must not overwrite the shared one.
    let raster = env.path("texture.tif");
    std::fs::copy(util::toy().raster, &raster).unwrap();
    let raster = s(&raster);
    let m = format!("{raster}@2020");
    let build = ["build", "--db", &raster, "--mosaic", &m];
    cases.push(Case::new(&build, Some(2), "is the input --mosaic", None));
    // An output folder that exists, in a command without --force: the hint names no flag
    // the command lacks (the generic check in `check`).
    std::fs::create_dir(env.path("set")).unwrap();
    let cut = [
        "cut-queries",
        "--mosaic",
        &raster,
        "--footprint-m",
        "20",
        "-o",
        "set",
    ];
    cases.push(Case::new(&cut, Some(1), "exists", None));
}
