//! Timing shared by the benches that include it (`#[path = "timing.rs"] mod timing;`).

#![allow(dead_code)]

use std::time::Instant;

pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// The median of `reps` runs of `f`, milliseconds (the caller runs it once first to warm up).
pub fn median_ms<T>(reps: usize, f: impl Fn() -> T) -> f64 {
    median(
        (0..reps)
            .map(|_| {
                let t = Instant::now();
                std::hint::black_box(f());
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect(),
    )
}
