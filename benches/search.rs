//! Lookup and embedding benchmark, everything measured in one run on this machine:
//!
//! 1. memory bandwidth: a parallel streaming read over the vector buffer itself;
//! 2. exact kNN over N x 384 f32 (default N = 1,000,000; single query, k = 10) against the
//!    bandwidth bound (bytes scanned / bandwidth); the compact scan (int8 codes, then f32
//!    for the rows the codes cannot rule out) against it, with the rows it read in f32 (and
//!    past the head's first pass, where the vectors get one) and whether its top-10 equals
//!    the f32 scan's, on these random vectors and on N vectors
//!    made from real tile embeddings (SKYFIX_BENCH_REAL=gallery.sqlite, default the locate
//!    bench's Brighton gallery when it exists);
//!    and Q = 1, 16, 256 queries batched in one pass against Q single scans (and, with
//!    SKYFIX_BENCH_FAISS=1, faiss-cpu `IndexFlatIP` on the same vectors through
//!    scripts/faiss_bench.sh);
//! 3. the same exact search with sqlite-vec (`vec0`, crate 0.1.9) on the same vectors;
//! 4. nearest-coordinate latency on N tiles (R*Tree in a real skyfix gallery);
//! 5. embedding throughput of `skyfix embed` against the bare ONNX Runtime session on the
//!    same batches.
//!
//! Run:
//!
//!     cargo bench --bench search                  # N = 1,000,000
//!     SKYFIX_BENCH_N=200000 cargo bench --bench search
//!     SKYFIX_BENCH_KNN_ONLY=1 cargo bench --bench search   # parts 1-2 only
//!
//! Not a test: it prints a report and asserts nothing about time.

use std::time::Instant;

use rayon::prelude::*;
use rusqlite::{params, Connection};

use skyfix::embed::{Embedder, Manifest};
use skyfix::geo::BBox;
use skyfix::index::{Filter, Hit, Scan, TileMeta, VectorIndex};
use skyfix::store::embeddings::to_blob;
use skyfix::store::writer::{GalleryWriter, NewEpoch, NewMosaic, NewTile, Record};
use skyfix::store::{GalleryParams, TileFormat};

const DIM: usize = 384;

fn xorshift(seed: u64) -> impl FnMut() -> f32 {
    let mut s = seed;
    move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
    }
}

fn best_of<T>(reps: usize, mut f: impl FnMut() -> T) -> (f64, T) {
    let mut best = f64::INFINITY;
    let mut out = None;
    for _ in 0..reps {
        let t0 = Instant::now();
        let r = f();
        best = best.min(t0.elapsed().as_secs_f64());
        out = Some(r);
    }
    (best, out.unwrap())
}

fn main() {
    let n: usize = std::env::var("SKYFIX_BENCH_N")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1_000_000);
    let threads = rayon::current_num_threads();
    println!("N = {n} vectors x {DIM} f32, {threads} threads");

    // Vectors: random, L2-normalised, generated in parallel.
    let mut vectors = vec![0f32; n * DIM];
    vectors
        .par_chunks_mut(DIM)
        .enumerate()
        .for_each(|(i, row)| {
            let mut r = xorshift(i as u64 * 7919 + 1);
            row.iter_mut().for_each(|x| *x = r());
            skyfix::embed::normalise(row);
        });
    let bytes = (n * DIM * 4) as f64;

    // 1. Bandwidth: sum every f32 of the same buffer, in parallel chunks.
    let (bw_t, s) = best_of(7, || {
        vectors
            .par_chunks(1 << 16)
            .map(|c| {
                let mut acc = [0f32; 16];
                for x in c.chunks_exact(16) {
                    for i in 0..16 {
                        acc[i] += x[i];
                    }
                }
                acc.iter().sum::<f32>()
            })
            .sum::<f32>()
    });
    std::hint::black_box(s);
    let bw = bytes / bw_t;
    println!(
        "memory bandwidth (parallel streaming read): {:.2} GB/s",
        bw / 1e9
    );

    // 2. skyfix exact kNN.
    let ids: Vec<i64> = (1..=n as i64).collect();
    let q: Vec<f32> = vectors[12345 % n * DIM..][..DIM].to_vec();
    let mut idx = VectorIndex::new("bench", DIM);
    for (id, v) in ids.iter().zip(vectors.chunks_exact(DIM)) {
        let t = TileMeta {
            id: *id,
            lat: 46.0,
            lon: -92.0,
            epoch: "e",
            scale: 1.0,
        };
        idx.push(t, v);
    }
    idx.set_scan(Scan::Exact);
    let (knn_t, hits) = best_of(15, || idx.search(&q, 10, &Filter::default()).unwrap());
    let bound = bytes / bw;
    println!(
        "skyfix exact kNN k=10: {:.2} ms (bound {:.2} ms) = {:.2}x the bandwidth bound",
        knn_t * 1e3,
        bound * 1e3,
        knn_t / bound
    );

    compact_report("random vectors", &mut idx, knn_t, &|i| {
        query_row(&vectors, i)
    });
    idx.set_scan(Scan::Exact);

    // 2b. Batched: Q queries in one pass against Q single scans, same top-10.
    for nq in [1usize, 16, 256] {
        let qs: Vec<Vec<f32>> = (0..nq).map(|i| query_row(&vectors, i)).collect();
        let refs: Vec<&[f32]> = qs.iter().map(|q| q.as_slice()).collect();
        let reps = if nq >= 256 { 2 } else { 5 };
        let (one_t, singles) = best_of(reps, || {
            refs.iter()
                .map(|q| idx.search(q, 10, &Filter::default()).unwrap())
                .collect::<Vec<_>>()
        });
        let (many_t, many) = best_of(reps, || {
            idx.search_many(&refs, 10, &Filter::default()).unwrap()
        });
        // Ids, scores and order, bit for bit.
        let same = singles.iter().zip(&many).filter(|(a, b)| a == b).count();
        println!(
            "batched kNN k=10, Q={nq}: {:.2} ms per query against {:.2} ms for Q single scans ({:.1}x); hits identical to the single scans' for {same}/{nq}",
            many_t * 1e3 / nq as f64,
            one_t * 1e3 / nq as f64,
            one_t / many_t
        );
    }

    eval_report(&idx, &vectors);

    if std::env::var_os("SKYFIX_BENCH_FAISS").is_some() {
        faiss_report(&vectors, &idx);
    }
    real_report(n);

    if std::env::var_os("SKYFIX_BENCH_KNN_ONLY").is_some() {
        return;
    }
    // 3. sqlite-vec on the same vectors.
    let dir = tempfile::tempdir().unwrap();
    // SAFETY: registers sqlite-vec's entry point for connections opened afterwards.
    unsafe {
        rusqlite::ffi::sqlite3_auto_extension(Some(std::mem::transmute::<
            *const (),
            unsafe extern "C" fn(
                *mut rusqlite::ffi::sqlite3,
                *mut *mut std::os::raw::c_char,
                *const rusqlite::ffi::sqlite3_api_routines,
            ) -> i32,
        >(
            sqlite_vec::sqlite3_vec_init as *const ()
        )));
    }
    let mut vdb = Connection::open(dir.path().join("vec.sqlite")).unwrap();
    vdb.execute_batch(
        "PRAGMA journal_mode=WAL; CREATE VIRTUAL TABLE v USING vec0(embedding float[384]);",
    )
    .unwrap();
    let t0 = Instant::now();
    {
        let tx = vdb.transaction().unwrap();
        {
            let mut st = tx
                .prepare("INSERT INTO v(rowid, embedding) VALUES (?1, ?2)")
                .unwrap();
            for (id, row) in ids.iter().zip(vectors.chunks_exact(DIM)) {
                st.execute(params![id, to_blob(row)]).unwrap();
            }
        }
        tx.commit().unwrap();
    }
    println!(
        "sqlite-vec: loaded {n} vectors in {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    let qb = to_blob(&q);
    let (vec_t, vec_ids) = best_of(3, || {
        let mut st = vdb
            .prepare_cached(
                "SELECT rowid FROM v WHERE embedding MATCH ?1 AND k = 10 ORDER BY distance",
            )
            .unwrap();
        st.query_map([&qb], |r| r.get::<_, i64>(0))
            .unwrap()
            .map(|r| r.unwrap())
            .collect::<Vec<_>>()
    });
    let ours: Vec<i64> = hits.iter().map(|h| h.id).collect();
    println!(
        "sqlite-vec vec0 exact kNN k=10: {:.2} ms; skyfix is {:.1}x faster; same top-10: {}",
        vec_t * 1e3,
        vec_t / knn_t,
        ours == vec_ids
    );
    drop(vdb);
    drop(idx);
    drop(vectors);

    // 4. Nearest-coordinate on N tiles in a real gallery.
    let gdb = dir.path().join("gallery.sqlite");
    let side = (n as f64).sqrt().ceil() as usize;
    let t0 = Instant::now();
    let params = GalleryParams {
        zoom: 20,
        spacing_m: 20.0,
        tile_px: 768,
        out_px: 256,
        format: TileFormat::Jpeg,
        resampling: skyfix::mosaic::Resampling::Cubic,
        origin_lat: 46.0,
        origin_lon: -92.0,
    };
    let epoch = NewEpoch {
        label: "e".into(),
        mosaics: vec![NewMosaic {
            path: "synthetic".into(),
            srs: "EPSG:3857".into(),
            width: 1,
            height: 1,
            bbox: BBox {
                min_lat: 0.0,
                min_lon: 0.0,
                max_lat: 0.0,
                max_lon: 0.0,
            },
        }],
        skip_rule: None,
        map_accuracy_m: None,
    };
    let (mut writer, ids) = GalleryWriter::open(&gdb, &params, None, None, &[epoch]).unwrap();
    // A 20 m grid near 46.8 N, like a zoom-20 gallery.
    let (dlat, dlon) = (20.0 / 111_180.0, 20.0 / 76_200.0);
    let (hl, ho) = (57.0 / 111_180.0, 57.0 / 76_200.0);
    let tile = |i: usize| {
        let (row, col) = (i / side, i % side);
        let (lat, lon) = (46.0 + row as f64 * dlat, -92.0 + col as f64 * dlon);
        Record::Tile(NewTile {
            epoch_id: ids.epoch_ids[0],
            scale: 1.0,
            row: row as i64,
            col: col as i64,
            lat,
            lon,
            width_m: 115.0,
            z: 20,
            x: 0,
            y: 0,
            mosaic_id: ids.mosaic_ids[0][0],
            px: 256,
            format: TileFormat::Jpeg,
            nodata: 0.0,
            image: vec![0],
            bbox: BBox {
                min_lat: lat - hl,
                min_lon: lon - ho,
                max_lat: lat + hl,
                max_lon: lon + ho,
            },
            class: None,
        })
    };
    for start in (0..n).step_by(50_000) {
        let batch: Vec<Record> = (start..(start + 50_000).min(n)).map(tile).collect();
        writer.write_batch(&batch).unwrap();
    }
    writer.finish();
    let store = skyfix::store::Store::open_read(&gdb).unwrap();
    println!(
        "gallery of {n} synthetic tiles written in {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    let mut rnd = xorshift(42);
    let span_lat = side as f64 * 20.0 / 111_180.0;
    let span_lon = side as f64 * 20.0 / 76_200.0;
    let pts: Vec<(f64, f64)> = (0..2000)
        .map(|_| {
            (
                46.0 + (rnd() as f64 + 0.5) * span_lat,
                -92.0 + (rnd() as f64 + 0.5) * span_lon,
            )
        })
        .collect();
    let t0 = Instant::now();
    for (lat, lon) in &pts {
        std::hint::black_box(store.nearest(*lat, *lon, 10).unwrap());
    }
    let k_lat = t0.elapsed().as_secs_f64() / pts.len() as f64;
    let t0 = Instant::now();
    for (lat, lon) in &pts {
        std::hint::black_box(store.near(*lat, *lon, 200.0, None).unwrap());
    }
    let r_lat = t0.elapsed().as_secs_f64() / pts.len() as f64;
    println!(
        "nearest-coordinate on {n} tiles: k=10 nearest {:.3} ms, all within 200 m {:.3} ms (mean of {} random points)",
        k_lat * 1e3,
        r_lat * 1e3,
        pts.len()
    );
    drop(store);

    // 5. Embedding: bare ONNX Runtime session vs `skyfix embed` on the same tiles.
    embedding(&dir);
}

fn embedding(dir: &tempfile::TempDir) {
    let db = dir.path().join("brighton.sqlite");
    let ortho = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/data/brighton_beach/ortho/webodm_fixture_orthophoto.tif");
    let st = std::process::Command::new(env!("CARGO_BIN_EXE_skyfix"))
        .args(["build", "--db", db.to_str().unwrap(), "--mosaic"])
        .arg(format!("{}@2016", ortho.display()))
        .args([
            "--tile-px",
            "256",
            "--spacing-m",
            "5",
            "--scales",
            "1",
            "--fill-rgb",
            "255,255,255",
            "--quiet",
        ])
        .status()
        .unwrap();
    assert!(st.success());
    let conn = Connection::open(&db).unwrap();
    let tiles: i64 = conn
        .query_row("SELECT count(*) FROM tiles", [], |r| r.get(0))
        .unwrap();
    let batch = 16usize;
    // Bare session: the same ONNX bytes, one pre-made batch tensor, run repeatedly.
    let m = Manifest::default_model().unwrap();
    let e = Embedder::new(m.clone(), 0).unwrap();
    let blob: Vec<u8> = conn
        .query_row("SELECT image FROM tiles LIMIT 1", [], |r| r.get(0))
        .unwrap();
    let img = image::load_from_memory(&blob).unwrap().to_rgb8();
    let per = 3 * 224 * 224;
    let mut px = vec![0f32; per * batch];
    for c in px.chunks_mut(per) {
        e.preprocess_into(&img, c);
    }
    let bytes = std::fs::read(&m.model).unwrap();
    let bytes = skyfix::embed::onnx::with_output(&bytes, &m.output).unwrap();
    let mut bare =
        skyfix::embed::session_builder(std::thread::available_parallelism().unwrap().get())
            .unwrap()
            .commit_from_memory(&bytes)
            .unwrap();
    let runs = (tiles as usize).div_ceil(batch).clamp(2, 12);
    let warm = ort::value::Tensor::from_array(([batch as i64, 3, 224, 224], px.clone())).unwrap();
    bare.run(ort::inputs!["input_image" => warm]).unwrap();
    let t0 = Instant::now();
    for _ in 0..runs {
        let t = ort::value::Tensor::from_array(([batch as i64, 3, 224, 224], px.clone())).unwrap();
        let out = bare.run(ort::inputs!["input_image" => t]).unwrap();
        std::hint::black_box(out.len());
    }
    let bare_rate = (runs * batch) as f64 / t0.elapsed().as_secs_f64();
    drop(bare);
    drop(e);
    let t0 = Instant::now();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_skyfix"))
        .args([
            "embed",
            "--db",
            db.to_str().unwrap(),
            "--batch",
            &batch.to_string(),
            "--quiet",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(out.status.success());
    let wall = t0.elapsed().as_secs_f64();
    let rep: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let load = rep["load_seconds"].as_f64().unwrap();
    let secs = rep["seconds"].as_f64().unwrap();
    // Pipeline: read, decode, pre-process, infer, write; model load (hash + session) apart.
    let pipe_rate = tiles as f64 / (secs - load);
    let cmd_rate = tiles as f64 / wall;
    println!(
        "embedding (batch {batch}, {tiles} tiles): bare ONNX Runtime session {bare_rate:.2} tiles/s; \
         skyfix embed pipeline {pipe_rate:.2} tiles/s = {:.1}% overhead; whole command incl. \
         process start and {load:.2} s model load {cmd_rate:.2} tiles/s",
        (bare_rate / pipe_rate - 1.0) * 100.0
    );
}

/// The `i`-th query of the batched, compact and faiss measurements: a spread of rows
/// (scripts/faiss_bench.py picks the same ones).
fn query_row(vectors: &[f32], i: usize) -> Vec<f32> {
    let n = vectors.len() / DIM;
    vectors[(i * 7907 + 11) % n * DIM..][..DIM].to_vec()
}

/// The ranking work of `skyfix eval --rotations 8` for 16 photos on this gallery: before,
/// every heading ranked to the whole gallery one search at a time; now, the headings of
/// all 16 ranked in one batched pass to the fused pool (k = 5 x 5), then the winning
/// heading of each to the whole gallery. Same rankings (checked).
fn eval_report(idx: &VectorIndex, vectors: &[f32]) {
    let (photos, headings, full) = (16usize, 8usize, idx.len());
    let qs: Vec<Vec<f32>> = (0..photos * headings)
        .map(|i| query_row(vectors, 1000 + i))
        .collect();
    let f = Filter::default();
    let best = |runs: &[Vec<Hit>]| {
        (0..runs.len())
            .max_by(|&a, &b| runs[a][0].score.total_cmp(&runs[b][0].score))
            .unwrap()
    };
    let t0 = Instant::now();
    // Each photo's winner and its whole ranking (the other headings' are dropped).
    let before: Vec<(usize, Vec<Hit>)> = qs
        .chunks(headings)
        .map(|h| {
            let mut runs: Vec<Vec<Hit>> =
                h.iter().map(|q| idx.search(q, full, &f).unwrap()).collect();
            let w = best(&runs);
            (w, runs.swap_remove(w))
        })
        .collect();
    let before_t = t0.elapsed().as_secs_f64();
    let t0 = Instant::now();
    let refs: Vec<&[f32]> = qs.iter().map(|q| q.as_slice()).collect();
    let shallow = idx.search_many(&refs, 25, &f).unwrap();
    let mut same = 0;
    for (p, runs) in shallow.chunks(headings).enumerate() {
        let w = best(runs);
        let deep = idx.search(&qs[p * headings + w], full, &f).unwrap();
        same += usize::from(w == before[p].0 && deep == before[p].1);
    }
    let after_t = t0.elapsed().as_secs_f64();
    println!(
        "eval ranking, {photos} photos x {headings} headings, whole-gallery rankings ({full} rows): {:.0} ms per photo before (each heading ranked to the end), {:.0} ms now (batched shallow pass, winner ranked to the end): {:.1}x; same winner and ranking for {same}/{photos}",
        before_t * 1e3 / photos as f64,
        after_t * 1e3 / photos as f64,
        before_t / after_t
    );
}

fn ids_of(h: &[Hit]) -> Vec<i64> {
    h.iter().map(|h| h.id).collect()
}

/// The compact scan against the f32 scan (`exact_t`, measured before) on 100 queries.
fn compact_report(
    what: &str,
    idx: &mut VectorIndex,
    exact_t: f64,
    query: &dyn Fn(usize) -> Vec<f32>,
) {
    let qs: Vec<Vec<f32>> = (0..100).map(query).collect();
    idx.set_scan(Scan::Exact);
    let exact: Vec<Vec<Hit>> = qs
        .iter()
        .map(|q| idx.search(q, 10, &Filter::default()).unwrap())
        .collect();
    idx.set_scan(Scan::Compact);
    // The first compact search makes the codes; time it apart.
    let t0 = Instant::now();
    idx.search(&qs[0], 10, &Filter::default()).unwrap();
    let first = t0.elapsed().as_secs_f64();
    let (all_t, compact) = best_of(3, || {
        qs.iter()
            .map(|q| idx.search(q, 10, &Filter::default()).unwrap())
            .collect::<Vec<_>>()
    });
    let same = exact
        .iter()
        .zip(&compact)
        .filter(|(a, b)| ids_of(a) == ids_of(b))
        .count();
    let stats: Vec<_> = qs
        .iter()
        .map(|q| idx.compact_stats(q, 10, &Filter::default()).unwrap())
        .collect();
    let mut read: Vec<usize> = stats.iter().map(|s| s.rescored).collect();
    read.sort_unstable();
    let mut past: Vec<usize> = stats.iter().filter_map(|s| s.head).collect();
    past.sort_unstable();
    let head = if past.is_empty() {
        "no head (the variance is not concentrated)".to_string()
    } else {
        format!(
            "rows past the head median {} max {}",
            past[past.len() / 2],
            past[past.len() - 1]
        )
    };
    let per = all_t / qs.len() as f64;
    println!(
        "compact kNN k=10 ({what}, {} rows): {:.2} ms per query = {:.1}x the f32 scan; \
         top-10 equal to the f32 scan's for {same}/{}; {head}; rows read in f32 median {} \
         max {}; codes made in {:.2} s by the first search",
        idx.len(),
        per * 1e3,
        exact_t / per,
        qs.len(),
        read[read.len() / 2],
        read[read.len() - 1],
        first
    );
}

/// N vectors made from a real gallery's embeddings: each a random convex mix of two real
/// tile vectors plus a little noise, normalised; queries are the real vectors themselves.
fn real_report(n: usize) {
    let path = std::env::var_os("SKYFIX_BENCH_REAL")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| "target/bench-locate/brighton-default.sqlite".into());
    if !path.exists() {
        println!(
            "(no real gallery at {}: SKYFIX_BENCH_REAL=gallery.sqlite)",
            path.display()
        );
        return;
    }
    let store = skyfix::store::Store::open_read(&path).unwrap();
    let model = store.query_model(None).unwrap();
    let real = VectorIndex::load(&store, &model).unwrap();
    let dim = real.dim;
    let m = real.len();
    let mut r = xorshift(99);
    let mut idx = VectorIndex::new("real", dim);
    let mut v = vec![0f32; dim];
    for i in 0..n {
        let a = ((r() + 0.5) * m as f32) as usize % m;
        let b = ((r() + 0.5) * m as f32) as usize % m;
        let t = r() + 0.5;
        for ((o, x), y) in v.iter_mut().zip(real.vector(a)).zip(real.vector(b)) {
            *o = x * (1.0 - t) + y * t + 0.01 * r();
        }
        skyfix::embed::normalise(&mut v);
        let tm = TileMeta {
            id: i as i64 + 1,
            lat: 46.0,
            lon: -92.0,
            epoch: "e",
            scale: 1.0,
        };
        idx.push(tm, &v);
    }
    let q = real.vector(0).to_vec();
    idx.set_scan(Scan::Exact);
    let (exact_t, _) = best_of(7, || idx.search(&q, 10, &Filter::default()).unwrap());
    println!(
        "f32 exact kNN k=10 ({n} rows from {m} real {} embeddings of {}): {:.2} ms",
        model.id,
        path.display(),
        exact_t * 1e3
    );
    compact_report("from real embeddings", &mut idx, exact_t, &|i| {
        real.vector(i * 37 % m).to_vec()
    });
}

/// faiss-cpu `IndexFlatIP` on the same vectors and queries (scripts/faiss_bench.sh), and
/// whether its batched top-10 equals skyfix's.
fn faiss_report(vectors: &[f32], idx: &VectorIndex) {
    let dir = std::path::Path::new("target/bench-faiss");
    std::fs::create_dir_all(dir).unwrap();
    let file = dir.join("vectors.f32");
    let bytes: Vec<u8> = vectors.iter().flat_map(|x| x.to_le_bytes()).collect();
    std::fs::write(&file, bytes).unwrap();
    let out = dir.join("top10.json");
    let threads = rayon::current_num_threads().to_string();
    let status = std::process::Command::new("bash")
        .args([
            "scripts/faiss_bench.sh",
            file.to_str().unwrap(),
            &DIM.to_string(),
        ])
        .args(["--threads", &threads, "--out", out.to_str().unwrap()])
        .status()
        .unwrap();
    std::fs::remove_file(&file).ok();
    if !status.success() {
        println!("faiss: scripts/faiss_bench.sh failed");
        return;
    }
    let rep: serde_json::Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    let qs: Vec<Vec<f32>> = (0..256).map(|i| query_row(vectors, i)).collect();
    let refs: Vec<&[f32]> = qs.iter().map(|q| q.as_slice()).collect();
    let ours = idx.search_many(&refs, 10, &Filter::default()).unwrap();
    let same = ours
        .iter()
        .zip(rep["Q256"].as_array().unwrap())
        .filter(|(h, f)| {
            let mut a: Vec<i64> = h.iter().map(|h| h.id - 1).collect();
            let mut b: Vec<i64> = f
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_i64().unwrap())
                .collect();
            a.sort_unstable();
            b.sort_unstable();
            a == b
        })
        .count();
    println!("faiss and skyfix batched top-10 sets equal for {same}/256 queries");
}
