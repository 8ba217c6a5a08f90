//! Re-ranking benchmark: the geometric verification of a shortlist (`localize::verify`,
//! what `rerank` runs for every candidate of an adapted gallery) on real patch descriptors,
//! against a bare f32 matrix product of the same sizes in the same run.
//!
//! The gallery is `SKYFIX_BENCH_DB` (any adapted gallery), or else the xBD 2009 mosaic built
//! (zoom 18, 224 px, 20 m grid, the default model) and adapted once into the bench's target
//! directory. Twenty of its tiles act as queries, each verified against the 100 tiles nearest
//! it in the gallery's order (its grid neighbours: overlapping tiles that match, and farther
//! ones that do not), as `rerank` verifies a shortlist of 100.
//!
//!     cargo bench --bench verify
//!     SKYFIX_BENCH_DB=G.sqlite SKYFIX_BENCH_REPS=10 cargo bench --bench verify
//!
//! Not a test: it asserts nothing about time; it prints a report (median of the reps) and a
//! checksum of the outcomes (matches, inliers, verified), which must not change with speed.

use std::path::{Path, PathBuf};
use std::process::Command;

use rayon::prelude::*;
use skyfix::localize::verify::{self, Prepared, VerifyOptions};
use skyfix::store::embeddings::Patches;
use skyfix::store::Store;

#[path = "../tests/util.rs"]
mod util;

#[path = "timing.rs"]
mod timing;

/// The adapted xBD gallery, built and adapted once per skyfix build.
fn gallery() -> PathBuf {
    if let Ok(p) = std::env::var("SKYFIX_BENCH_DB") {
        return PathBuf::from(p);
    }
    let mosaic = util::data("xbd_joplin/joplin-tornado_00000000_pre.tif");
    let args: Vec<String> = [
        &format!("{}@2009", mosaic.display()),
        "--zoom",
        "18",
        "--tile-px",
        "224",
        "--scales",
        "1",
        "--spacing-m",
        "20",
        "--model",
        "default",
        "--quiet",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let mut a = vec!["--mosaic".to_string()];
    a.extend(args);
    let base = util::shared_gallery("xbd-verify", &a);
    let adapted = base.with_extension("adapted.sqlite");
    if !adapted.exists() {
        let tmp = base.with_extension("adapting.sqlite");
        util::copy_gallery(&base, &tmp);
        let out = Command::new(env!("CARGO_BIN_EXE_skyfix"))
            .args(["adapt", "--db", tmp.to_str().unwrap(), "--quiet"])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "adapt: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        std::fs::rename(&tmp, &adapted).unwrap();
    }
    adapted
}

fn patches(db: &Path) -> Vec<Patches> {
    let store = Store::open_read(db).expect("gallery");
    let model = store.default_model().unwrap().expect("a default model");
    let conn = rusqlite::Connection::open(db).unwrap();
    let ids: Vec<i64> = conn
        .prepare("SELECT tile_id FROM patches WHERE model_id = ?1 ORDER BY tile_id")
        .unwrap()
        .query_map([&model], |r| r.get(0))
        .unwrap()
        .map(|r| r.unwrap())
        .collect();
    assert!(
        ids.len() > 100,
        "{}: too few tiles with patches",
        db.display()
    );
    ids.iter()
        .map(|&id| store.patches(&model, id).unwrap().unwrap())
        .collect()
}

fn main() {
    let reps: usize = std::env::var("SKYFIX_BENCH_REPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5);
    let db = gallery();
    let all = patches(&db);
    let n = all.len();
    let (queries, shortlist) = (20usize, 100usize);
    // (query, candidates): every (n / 20)-th tile and the 100 tiles around it.
    let cases: Vec<(usize, Vec<usize>)> = (0..queries)
        .map(|k| {
            let q = k * n / queries;
            let lo = q.saturating_sub(shortlist / 2).min(n - shortlist - 1);
            (
                q,
                (lo..=lo + shortlist)
                    .filter(|&c| c != q)
                    .take(shortlist)
                    .collect(),
            )
        })
        .collect();
    let (g, d) = (all[0].grid, all[0].dim);
    let o = VerifyOptions::default();
    let threads = rayon::current_num_threads();
    println!(
        "{}: {n} tiles, {g} x {g} patches of {d}; {queries} queries x {shortlist} candidates, \
         median of {reps}, {threads} threads",
        db.display()
    );
    // (ms a query, the outcome's checksum); the first run warms up and gives the checksum.
    let time = |f: &(dyn Fn() -> u64 + Sync)| {
        let check = f();
        (timing::median_ms(reps, f) / queries as f64, check)
    };
    // `per` summed over every (query, candidate) of every shortlist, the query prepared once.
    let shortlists = |per: &(dyn Fn(&Prepared, &Patches) -> u64 + Sync)| -> u64 {
        cases
            .par_iter()
            .map(|(q, cs)| {
                let pq = Prepared::new(&all[*q]);
                cs.par_iter().map(|&c| per(&pq, &all[c])).sum::<u64>()
            })
            .sum()
    };
    // Baseline: the bare f32 product of a query's and a candidate's patch matrices.
    let f32s =
        |p: &Patches| faer::Mat::<f32>::from_fn(g * g, d, |i, k| f32::from(p.data[i * d + k]));
    let mats: Vec<faer::Mat<f32>> = all.iter().map(f32s).collect();
    let (gemm, _) = time(&|| {
        cases
            .par_iter()
            .flat_map(|(q, cs)| cs.par_iter().map(move |&c| (*q, c)))
            .map(|(q, c)| {
                let s = &mats[q] * mats[c].transpose();
                u64::from(s[(0, 0)] > 0.0)
            })
            .sum()
    });
    let (mutual, matches) = time(&|| shortlists(&|q, c| verify::mutual_matches(q, c).len() as u64));
    let (whole, outcome) = time(&|| {
        shortlists(&|q, c| {
            verify::verify(q, c, &o)
                .map_or(0, |v| (v.inliers as u64) << 1 | u64::from(v.verified()))
        })
    });
    println!("| per query of {shortlist} candidates | ms | / bare f32 products |");
    println!("|---|---|---|");
    println!("| bare f32 products (faer), the baseline | {gemm:.1} | 1.00x |");
    println!(
        "| mutual nearest neighbours | {mutual:.1} | {:.2}x |",
        mutual / gemm
    );
    println!("| whole verification | {whole:.1} | {:.2}x |", whole / gemm);
    println!("checksum: {matches} matches, {outcome} (inliers x 2 + verified)");
}
