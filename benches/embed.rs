//! Inference throughput of the f32, int8 (dynamic), static int8, bf16 and OpenVINO f32
//! DINOv2-S, and the ONNX Runtime session options that matter for them, side by side in one
//! run on the same real tiles (Brighton orthophoto, 256 px tiles resized to 224, in batches
//! of `skyfix embed`'s default). The static int8, bf16 and OpenVINO f32 models run on the
//! OpenVINO execution provider (`skyfix::embed::model_session_builder`), so the CPU
//! provider's options (optimisation levels, spinning) do not apply to them and are not
//! measured for them:
//!
//! - batches of 8 (the default) against 16 (the default before);
//! - intra-op threads: one vs all cores (what skyfix uses);
//! - graph optimisation: disabled, basic, extended, all (ONNX Runtime's default and skyfix's);
//! - intra-op spinning: ONNX Runtime spins its idle threads by default, skyfix turns it off
//!   (`skyfix::embed::session_builder`);
//! - one image per run (what `locate` with a known heading does) against batches;
//! - the graph skyfix runs (only the nodes that feed the fetched tensor) against the whole
//!   graph (the model's own saliency head too, as before skyfix pruned it);
//! - the input sizes the model fixes made constants (`onnx::with_static_dims`, what skyfix
//!   runs) against left to run time, in batches and one image per run.
//!
//! Each measurement makes a session, warms it with one batch and times `SKYFIX_BENCH_BATCHES`
//! more (default 2); rounds (`SKYFIX_BENCH_ROUNDS`, default 3) go through every
//! configuration in turn, so a change of load on this shared machine hits all of them alike.
//! The median over rounds is reported with the best. `SKYFIX_BENCH_CONFIGS=N` measures only
//! the first N configurations (1: skyfix's own session), for comparing model files quickly
//! (`SKYFIX_MODELS` names another models folder).
//!
//!     cargo bench --bench embed
//!
//! Not a test: it prints a report and asserts nothing about time.

use std::path::Path;
use std::time::Instant;

use ort::session::builder::GraphOptimizationLevel;
use ort::value::Tensor;

use skyfix::embed::{onnx, preprocess_into, Manifest, Provider};

/// Tiles of each timed group (one warm-up group, then `SKYFIX_BENCH_BATCHES`); a
/// configuration runs a group in its own `batch`es.
const BATCH: usize = 16;

#[derive(Clone, Copy)]
struct Config {
    name: &'static str,
    threads: usize,
    /// ONNX Runtime's graph optimisation level: 0 disabled, 1 basic, 2 extended, 3 all.
    level: u8,
    spinning: bool,
    whole_graph: bool,
    /// The model's fixed input sizes made constants (`onnx::with_static_dims`).
    static_dims: bool,
    /// Images per `Session::run` (the same tiles are timed, in runs of this many).
    batch: usize,
    /// Measured for the models on OpenVINO too (not an option of the CPU provider alone).
    openvino: bool,
}

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// Tiles per second of `batches` timed runs of a fresh session with `c` on `m`.
fn measure(m: &Manifest, bytes: &[u8], c: Config, batches: &[Vec<f32>]) -> f64 {
    let mut tensors = vec![m.output.as_str()];
    if c.whole_graph {
        // Fetching the model's own output as well keeps the saliency head alive.
        tensors.push("output_importance");
    }
    let mut graph = onnx::with_outputs(bytes, &tensors).expect("an ONNX model");
    if c.static_dims {
        graph = onnx::with_static_dims(&graph).unwrap_or(graph);
    }
    // skyfix's own builder (its provider and threads); the spinning is set again below.
    let b = skyfix::embed::model_session_builder(m, c.threads)
        .unwrap()
        .with_intra_op_spinning(c.spinning)
        .unwrap()
        .with_optimization_level(match c.level {
            0 => GraphOptimizationLevel::Disable,
            1 => GraphOptimizationLevel::Level1,
            2 => GraphOptimizationLevel::Level2,
            _ => GraphOptimizationLevel::Level3,
        })
        .unwrap();
    let mut s = b.commit_from_memory(&graph).unwrap();
    let input = s.inputs[0].name.clone();
    let side = m.input_size as i64;
    let per = 3 * (side * side) as usize;
    let mut run = |px: &Vec<f32>| {
        for part in px.chunks(per * c.batch) {
            let n = (part.len() / per) as i64;
            let t = Tensor::from_array(([n, 3, side, side], part.to_vec())).unwrap();
            let out = s.run(ort::inputs![input.as_str() => t]).unwrap();
            std::hint::black_box(out.len());
        }
    };
    run(&batches[0]);
    let t0 = Instant::now();
    for px in &batches[1..] {
        run(px);
    }
    ((batches.len() - 1) * BATCH) as f64 / t0.elapsed().as_secs_f64()
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

fn main() {
    let rounds = env_usize("SKYFIX_BENCH_ROUNDS", 3).max(1);
    let timed = env_usize("SKYFIX_BENCH_BATCHES", 2).max(1);
    skyfix::embed::init_runtime().unwrap();
    let cores = std::thread::available_parallelism().unwrap().get();

    // Real tiles: the Brighton orthophoto on a 10 m grid, one scale.
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("brighton.sqlite");
    let ortho = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/data/brighton_beach/ortho/webodm_fixture_orthophoto.tif");
    let st = std::process::Command::new(env!("CARGO_BIN_EXE_skyfix"))
        .args(["build", "--db", db.to_str().unwrap(), "--mosaic"])
        .arg(format!("{}@2016", ortho.display()))
        .args(["--tile-px", "256", "--spacing-m", "10", "--scales", "1"])
        .args(["--fill-rgb", "255,255,255", "--quiet"])
        .status()
        .unwrap();
    assert!(st.success());
    let conn = rusqlite::Connection::open(&db).unwrap();
    let mut q = conn.prepare("SELECT image FROM tiles ORDER BY id").unwrap();
    let imgs: Vec<image::RgbImage> = q
        .query_map([], |r| r.get::<_, Vec<u8>>(0))
        .unwrap()
        .map(|b| image::load_from_memory(&b.unwrap()).unwrap().to_rgb8())
        .collect();
    let n_tiles = (timed + 1) * BATCH;
    assert!(imgs.len() >= n_tiles, "{} tiles", imgs.len());

    // (column, model); the first is the reference of the ratios.
    let models = [
        ("f32", "default"),
        ("int8", "dinov2-vits14-int8"),
        ("int8 static", "dinov2-vits14-int8-static"),
        ("bf16", "dinov2-vits14-bf16"),
        ("f32 openvino", "dinov2-vits14-openvino"),
    ]
    .map(|(col, name)| (col, Manifest::from_arg(Some(Path::new(name))).unwrap()));
    let per = 3 * (models[0].1.input_size as usize).pow(2);
    let batches: Vec<Vec<f32>> = imgs[..n_tiles]
        .chunks(BATCH)
        .map(|c| {
            let mut px = vec![0f32; per * BATCH];
            for (img, out) in c.iter().zip(px.chunks_mut(per)) {
                preprocess_into(&models[0].1, img, out);
            }
            px
        })
        .collect();
    let bytes: Vec<Vec<u8>> = models
        .iter()
        .map(|(_, m)| std::fs::read(&m.model).unwrap())
        .collect();

    let skyfix = Config {
        name:
            "skyfix: all cores, no spinning, optimisation all, fetched graph, fixed sizes constant",
        threads: cores,
        level: 3,
        spinning: false,
        whole_graph: false,
        static_dims: true,
        batch: skyfix::embed::gallery::DEFAULT_BATCH,
        openvino: true,
    };
    let cpu_only = Config {
        openvino: false,
        ..skyfix
    };
    let configs = [
        skyfix,
        Config {
            name: "batches of 16 (skyfix embed's default before)",
            batch: 16,
            ..skyfix
        },
        Config {
            name: "one image per run (a query's latency)",
            batch: 1,
            ..skyfix
        },
        Config {
            name: "fixed sizes left to run time (before)",
            static_dims: false,
            ..skyfix
        },
        Config {
            name: "one image per run, fixed sizes left to run time (before)",
            batch: 1,
            static_dims: false,
            ..skyfix
        },
        Config {
            name: "one image per run, spinning on",
            batch: 1,
            spinning: true,
            ..cpu_only
        },
        Config {
            name: "1 intra-op thread",
            threads: 1,
            ..skyfix
        },
        Config {
            name: "optimisation extended",
            level: 2,
            ..cpu_only
        },
        Config {
            name: "optimisation basic",
            level: 1,
            ..cpu_only
        },
        Config {
            name: "optimisation disabled",
            level: 0,
            ..cpu_only
        },
        Config {
            name: "intra-op spinning on (ONNX Runtime's default)",
            spinning: true,
            ..cpu_only
        },
        Config {
            name: "whole graph (saliency head too)",
            whole_graph: true,
            ..skyfix
        },
    ];
    let configs =
        &configs[..env_usize("SKYFIX_BENCH_CONFIGS", configs.len()).clamp(1, configs.len())];
    // rates[config][model] over rounds
    let mut rates = vec![vec![Vec::new(); models.len()]; configs.len()];
    for r in 0..rounds {
        for (ci, c) in configs.iter().enumerate() {
            for (mi, (_, m)) in models.iter().enumerate() {
                if m.runs_on() == Provider::Openvino && !c.openvino {
                    continue;
                }
                let t = measure(m, &bytes[mi], *c, &batches);
                eprintln!("round {r}: {} / {}: {t:.2} tiles/s", c.name, m.id);
                rates[ci][mi].push(t);
            }
        }
    }
    println!(
        "embedding inference, {cores} cores, batches of {} (skyfix embed's default) unless \
         named, {} timed tiles per measurement, median (best) of {rounds} rounds, tiles/s:",
        skyfix.batch,
        timed * BATCH
    );
    let cols: Vec<&str> = models.iter().map(|(c, _)| *c).collect();
    println!(
        "| session | {} | {} |",
        cols.join(" | "),
        cols[1..]
            .iter()
            .map(|c| format!("{c} / {}", cols[0]))
            .collect::<Vec<_>>()
            .join(" | ")
    );
    println!("|---{}|", "|---".repeat(2 * cols.len() - 1));
    for (c, r) in configs.iter().zip(rates.iter_mut()) {
        let best = |v: &[f64]| v.iter().copied().fold(0.0, f64::max);
        let cells: Vec<(f64, f64)> = r
            .iter_mut()
            .map(|v| {
                if v.is_empty() {
                    (0.0, 0.0)
                } else {
                    (median(v), best(v))
                }
            })
            .collect();
        let cell = |(m, b): (f64, f64)| {
            if b > 0.0 {
                format!("{m:.2} ({b:.2})")
            } else {
                "n/a".to_string()
            }
        };
        let ratio = |(m, b): (f64, f64)| {
            if b > 0.0 {
                format!("{:.2}x", m / cells[0].0)
            } else {
                "n/a".to_string()
            }
        };
        println!(
            "| {} | {} | {} |",
            c.name,
            cells
                .iter()
                .map(|&x| cell(x))
                .collect::<Vec<_>>()
                .join(" | "),
            cells[1..]
                .iter()
                .map(|&x| ratio(x))
                .collect::<Vec<_>>()
                .join(" | ")
        );
    }
}
