//! Latency of `locate`, stage by stage, on the real Brighton photos (the README's gallery:
//! orthophoto, zoom 20, 256 px tiles at 0.75/1/1.25, 5 m grid), in one process with the
//! model and gallery loaded once per row (its first round finds no window cached, later
//! rounds do), as `serve` and `track` run it:
//!
//! - with the photo's XMP heading and without it (4 headings tried);
//! - retrieval only (`--no-refine`) and refined (the default budget);
//! - for every model named in `SKYFIX_BENCH_MODELS` (comma-separated `--model` values,
//!   default `default`), each with its own gallery (the tests' shared one for `default`);
//! - refined again on a copy of that gallery with its refinement features stored
//!   (`skyfix features`, made before the clock starts): windows read, not cut and described.
//!
//! It prints p50 and p95 per stage (read, EXIF, decode, warp, embed, scan, fuse, re-rank,
//! refine) and in total, and the same for the refinements that found nothing (their cost
//! is what a failing refinement adds).
//!
//!     cargo bench --bench locate
//!     SKYFIX_BENCH_MODELS=default,dinov2-vits14-int8 SKYFIX_BENCH_REPS=5 cargo bench --bench locate
//!
//! Not a test: it prints a report and asserts nothing about time.

use std::path::{Path, PathBuf};

use skyfix::localize::{LocateOptions, Locator, Stages, Strategy};
use skyfix::store::Store;

// The tests' harness: the same shared Brighton galleries and data paths.
#[path = "../tests/util.rs"]
mod util;

/// p-th percentile (nearest rank) of `v`.
fn pct(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((p / 100.0 * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1]
}

/// One row of the report: p50/p95 of each stage over `runs`.
fn report(label: &str, runs: &[Stages]) {
    let col = |f: &dyn Fn(&Stages) -> f64| -> String {
        let mut v: Vec<f64> = runs.iter().map(f).collect();
        let (a, b) = (pct(&mut v, 50.0), pct(&mut v, 95.0));
        format!("{a:>6.1}/{b:<6.1}")
    };
    println!(
        "{label:<34} {:>3} {} {} {} {} {} {} {} {} {} | {}",
        runs.len(),
        col(&|s| s.prep.read),
        col(&|s| s.prep.exif),
        col(&|s| s.prep.decode),
        col(&|s| s.prep.warp),
        col(&|s| s.embed),
        col(&|s| s.scan),
        col(&|s| s.fuse),
        col(&|s| s.rerank),
        col(&|s| s.refine),
        col(&|s| s.total()),
    );
}

fn main() {
    let reps: usize = std::env::var("SKYFIX_BENCH_REPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3);
    let models = std::env::var("SKYFIX_BENCH_MODELS").unwrap_or_else(|_| "default".into());
    let photos: Vec<PathBuf> = (19..=29)
        .map(|i| util::data(&format!("brighton_beach/drone/DJI_00{i}.JPG")))
        .collect();
    println!(
        "{} photos x {reps} runs, {} threads; ms p50/p95 per stage",
        photos.len(),
        rayon::current_num_threads()
    );
    println!(
        "{:<34} {:>3} {:^13} {:^13} {:^13} {:^13} {:^13} {:^13} {:^13} {:^13} {:^13} | {:^13}",
        "model, heading, refinement",
        "n",
        "read",
        "exif",
        "decode",
        "warp",
        "embed",
        "scan",
        "fuse",
        "rerank",
        "refine",
        "total"
    );
    for model in models.split(',') {
        let db = util::brighton_gallery_with(model);
        for heading in [true, false] {
            for refine in [false, true] {
                run(&db, model, "", heading, refine, reps, &photos);
            }
        }
        // The same gallery with its refinement features stored.
        let dir = tempfile::tempdir().unwrap();
        let copy = dir.path().join("features.sqlite");
        util::copy_gallery(&db, &copy);
        skyfix::localize::refine::make_features(&copy, &[], false, &skyfix::progress::Quiet)
            .unwrap();
        for heading in [true, false] {
            run(
                &copy,
                model,
                ", stored features",
                heading,
                true,
                reps,
                &photos,
            );
        }
    }
}

/// Locates every photo `reps` times with one locator (its window cache warm after the first
/// round) and prints the report row.
fn run(
    db: &Path,
    model: &str,
    what: &str,
    heading: bool,
    refine: bool,
    reps: usize,
    photos: &[PathBuf],
) {
    let store = Store::open_read(db).unwrap();
    let mut loc = Locator::open(&store, None).unwrap();
    let mut o = LocateOptions {
        strategy: Strategy::Global,
        gps_prior: false,
        ..LocateOptions::default()
    };
    o.query.use_heading = heading;
    o.refine.enabled = refine;
    let mut runs = Vec::new();
    let mut failed = Vec::new();
    for _ in 0..reps {
        for p in photos {
            let fix = loc.locate(p, None, &o).unwrap();
            if refine && !fix.refined {
                failed.push(fix.stages_ms);
            }
            runs.push(fix.stages_ms);
        }
    }
    let label = format!(
        "{model}, {}, {}{what}",
        if heading { "XMP heading" } else { "4 headings" },
        if refine { "refined" } else { "retrieval only" }
    );
    report(&label, &runs);
    if refine {
        report(&format!("{label}: not refined"), &failed);
    }
}
