//! Refinement-window benchmark: `mosaic::cut_window` (skyfix's own cubic rows where they give
//! GDAL's pixels) against GDAL's warper (`mosaic::warp_window`, on all the threads, as
//! refinement called it before) for the same windows of the shared mosaics, in one run.
//!
//!     cargo bench --bench window
//!     SKYFIX_BENCH_REPS=20 cargo bench --bench window
//!
//! Not a test: it asserts nothing about time; it prints a report (median of the reps, ms).

use std::path::{Path, PathBuf};

use skyfix::mosaic::{self, Resampling};

#[path = "timing.rs"]
mod timing;

fn main() {
    let reps: usize = std::env::var("SKYFIX_BENCH_REPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(10);
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data");
    // (label, mosaic, window side m, px): the windows refinement cuts from these mosaics.
    let cases: [(&str, PathBuf, f64, usize); 4] = [
        (
            "xBD 2009, 0.451 m source, 277 m at 0.477 m (GDAL widens its kernel)",
            data.join("xbd_joplin/joplin-tornado_00000000_pre.tif"),
            277.0,
            581,
        ),
        (
            "NAIP 2009, 5 m source, 900 m at 3 m",
            data.join("naip_nd/m_4709963_se_14_1_20090818.tif"),
            900.0,
            300,
        ),
        (
            "Colorado HRO, 0.15 m source, 40 m at 0.33 m",
            data.join("colorado_hro/201404_13SED190110_201404_0x1500m_CL_1.tif"),
            40.0,
            120,
        ),
        (
            "Brighton orthophoto (alpha band, opaque under the window), 90 m at 0.23 m",
            data.join("brighton_beach/ortho/webodm_fixture_orthophoto.tif"),
            90.0,
            383,
        ),
    ];
    let threads = rayon::current_num_threads();
    println!("refinement windows, median of {reps}, {threads} threads");
    println!("| window | GDAL's warper ms | cut_window ms | speed-up |");
    println!("|---|---|---|---|");
    for (label, path, side, px) in cases {
        let b = mosaic::inspect(&path, None).expect("shared mosaic").bbox;
        let (lat, lon) = ((b.min_lat + b.max_lat) / 2.0, (b.min_lon + b.max_lon) / 2.0);
        let (x, y) = skyfix::geo::to_mercator(lat, lon);
        let half = side / 2.0 / lat.to_radians().cos();
        let merc = [x - half, y - half, x + half, y + half];
        let sources = std::slice::from_ref(&path);
        // Both cuts take the same arguments: the window of this case, cubic, on `threads`.
        let time = |cut: mosaic::Cut| {
            let f = || {
                cut(
                    sources,
                    merc,
                    px,
                    Resampling::Cubic,
                    [1, 2, 3],
                    None,
                    threads,
                )
                .unwrap()
            };
            f();
            timing::median_ms(reps, f)
        };
        let (gdal, own) = (time(mosaic::warp_window), time(mosaic::cut_window));
        println!("| {label} | {gdal:.1} | {own:.1} | {:.2}x |", gdal / own);
    }
}
