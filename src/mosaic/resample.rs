//! skyfix's own cubic resampling: GDAL's cubic kernel, widened as GDAL's warper widens it,
//! a row at a time (with an AVX2 build of the rows), for query squares ([`warp_affine`]) and
//! the windows [`cut_window`](super::cut_window) resamples itself.

use super::Window;
use crate::error::{Error, Result};

/// GDAL's cubic kernel (Keys, a = -0.5).
fn cubic(x: f32) -> f32 {
    let x = x.abs();
    if x < 1.0 {
        (1.5 * x - 2.5) * x * x + 1.0
    } else if x < 2.0 {
        ((-0.5 * x + 2.5) * x - 4.0) * x + 2.0
    } else {
        0.0
    }
}

/// The first source pixel and the normalised cubic weights of one output sample at source
/// coordinate `c` (pixel `k` centred at `k + 0.5`), the kernel widened `s >= 1` times
/// (`inv_s` = 1 / s): the taps are the pixels `first..first + weights.len()`; those outside
/// `0..n` are left out and the rest renormalised. Writes into `weights`.
#[inline(always)]
pub(super) fn cubic_taps(c: f64, s: f64, inv_s: f64, n: usize, weights: &mut Vec<f32>) -> usize {
    weights.clear();
    let centre = c - 0.5;
    let radius = 2.0 * s;
    let first = ((centre - radius).floor() as i64 + 1).max(0);
    let last = ((centre + radius).ceil() as i64 - 1).min(n as i64 - 1);
    let mut sum = 0f32;
    for k in first..=last {
        let w = cubic(((k as f64 - centre) * inv_s) as f32);
        weights.push(w);
        sum += w;
    }
    if sum != 0.0 {
        let inv = 1.0 / sum;
        weights.iter_mut().for_each(|w| *w *= inv);
    }
    first as usize
}

/// A row of [`warp_affine`]'s square: output pixel `i` samples the photo (`raw`, `w` x `h`
/// RGB) at `at(i)`, with [`cubic_taps`] widened `sx`, `sy` times.
#[inline(always)]
fn warp_row(
    raw: &[u8],
    (w, h): (usize, usize),
    at: impl Fn(usize) -> (f64, f64),
    (sx, sy): (f64, f64),
    out: &mut [u8],
    ok: &mut [bool],
) {
    let (isx, isy) = (1.0 / sx, 1.0 / sy);
    let (mut xw, mut yw, mut col) = (Vec::new(), Vec::new(), Vec::<f32>::new());
    for (i, ok) in ok.iter_mut().enumerate() {
        let (p, l) = at(i);
        if !(p >= 0.0 && p < w as f64 && l >= 0.0 && l < h as f64) {
            continue;
        }
        *ok = true;
        let x0 = cubic_taps(p, sx, isx, w, &mut xw);
        let y0 = cubic_taps(l, sy, isy, h, &mut yw);
        // The rows first, over the contiguous bytes they span (vectorised; the order of
        // the sums is the same whatever the vector width), then a pixel at a time.
        col.clear();
        col.resize(xw.len() * 3, 0.0);
        sum_down(raw, w, x0, (y0, &yw), &mut col);
        sum_across(&col, &xw, &mut out[3 * i..3 * i + 3]);
    }
}

/// Adds the RGB source rows `y0..` weighted by `yw`, each from source column `x0` on, to
/// `sums` (`sums.len() / 3` columns), row after row.
#[inline(always)]
fn sum_down(raw: &[u8], w: usize, x0: usize, (y0, yw): (usize, &[f32]), sums: &mut [f32]) {
    for (k, &wy) in yw.iter().enumerate() {
        let line = &raw[((y0 + k) * w + x0) * 3..][..sums.len()];
        for (c, &v) in sums.iter_mut().zip(line) {
            *c += wy * f32::from(v);
        }
    }
}

/// One RGB pixel from its kernel's column sums (`cols`, RGB) weighted by `xw`, rounded.
#[inline(always)]
fn sum_across(cols: &[f32], xw: &[f32], out: &mut [u8]) {
    let mut acc = [0f32; 3];
    for (px, &wx) in cols.chunks_exact(3).zip(xw) {
        acc[0] += wx * px[0];
        acc[1] += wx * px[1];
        acc[2] += wx * px[2];
    }
    for (o, v) in out.iter_mut().zip(acc) {
        *o = v.round().clamp(0.0, 255.0) as u8;
    }
}

/// Whether [`warp_row_avx2`] can run on this CPU.
#[cfg(target_arch = "x86_64")]
fn has_avx2_rows() -> bool {
    std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("sse4.1")
}

/// [`warp_row`] compiled for AVX2 (vector sums, inline rounding).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,sse4.1")]
fn warp_row_avx2(
    raw: &[u8],
    dims: (usize, usize),
    at: impl Fn(usize) -> (f64, f64),
    widen: (f64, f64),
    out: &mut [u8],
    ok: &mut [bool],
) {
    warp_row(raw, dims, at, widen, out, ok)
}

/// How many times GDAL's warper widens its cubic kernel along the source's columns and
/// rows for a `size` px square whose corners fall on source pixel coordinates `corners`:
/// GDAL's scale is the square's size over the source window it reads (the corners'
/// bounding box, outward to whole pixels and cut to the `w` x `h` source); below 0.95 on
/// either axis the kernel is widened by its inverse where it is under 1, otherwise it
/// keeps 4 taps.
pub(super) fn gdal_kernel_widening(
    corners: [(f64, f64); 4],
    size: usize,
    w: usize,
    h: usize,
) -> (f64, f64) {
    let xs = size as f64 / source_extent(corners.map(|c| c.0), w);
    let ys = size as f64 / source_extent(corners.map(|c| c.1), h);
    if xs >= 0.95 && ys >= 0.95 {
        return (1.0, 1.0);
    }
    ((1.0 / xs).max(1.0), (1.0 / ys).max(1.0))
}

/// The least and the greatest of `v`.
pub(super) fn min_max(v: [f64; 4]) -> (f64, f64) {
    v.iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &x| {
            (lo.min(x), hi.max(x))
        })
}

/// The whole source pixels spanned by coordinates `v` along an axis of `n` pixels, cut to
/// the source (at least 1).
pub(super) fn source_extent(v: [f64; 4], n: usize) -> f64 {
    let (lo, hi) = min_max(v);
    let n = n as f64;
    (hi.ceil().clamp(0.0, n) - lo.floor().clamp(0.0, n)).max(1.0)
}

/// [`warp_image`](super::warp_image)'s square, resampled here instead of by GDAL, with GDAL's cubic kernel
/// and the kernel width GDAL's warper gives it, about 5x faster on two cores (about 20 ms a
/// turned square of Brighton's photos through GDAL). The width is GDAL's reading of the
/// scale: the square's size over the photo window it covers (the bounding box of the
/// turned square, cut to the photo), the kernel widened by its inverse along each photo
/// axis below 0.95 (GDAL's 4-tap formula above). Turned squares get a wider kernel than the
/// map's true scale asks for (1.41x at 45 degrees), as they did from GDAL: a true-scale
/// kernel made sharper turned squares but refined fewer Brighton photos (README, query
/// warp), so the squares stay GDAL's. A pixel is valid where its centre falls on the photo
/// (GDAL's `-dstalpha`); taps off the photo are left out. Rows run in parallel.
pub fn warp_affine(
    img: &image::RgbImage,
    geo_transform: [f64; 6],
    bounds: [f64; 4],
    size: usize,
) -> Result<Window> {
    let [x0, a, d, y0, b, e] = geo_transform;
    let det = a * e - d * b;
    if !det.is_finite() || det == 0.0 || size == 0 {
        return Err(Error::image(
            "<query>",
            format!("the photo's geotransform {geo_transform:?} cannot be inverted"),
        )
        .with_kind(crate::error::ErrorKind::InvalidValue));
    }
    let (w, h) = (img.width() as usize, img.height() as usize);
    let [minx, miny, maxx, maxy] = bounds;
    let (dx, dy) = ((maxx - minx) / size as f64, (maxy - miny) / size as f64);
    // Plane (X, Y) -> photo (p, l): the inverse of X = x0 + p a + l d, Y = y0 + p b + l e.
    let to_photo = |x: f64, y: f64| {
        let (u, v) = (x - x0, y - y0);
        ((e * u - d * v) / det, (a * v - b * u) / det)
    };
    let corners =
        [(minx, miny), (minx, maxy), (maxx, miny), (maxx, maxy)].map(|(x, y)| to_photo(x, y));
    let (sx, sy) = gdal_kernel_widening(corners, size, w, h);
    // An unturned photo (no cross terms) keeps the axes: its p depends on X alone, l on Y.
    Ok(resample_square(
        img.as_raw(),
        (w, h),
        size,
        (sx, sy),
        |i, j| to_photo(minx + (i as f64 + 0.5) * dx, maxy - (j as f64 + 0.5) * dy),
        b == 0.0 && d == 0.0,
    ))
}

/// A `size` px square whose pixel (column `i`, row `j`) samples the RGB image `raw` (`w` x
/// `h`) at `at(i, j)` with [`cubic_taps`] widened `widen` times, valid where that point is
/// on the image; rows run in parallel. `keeps_axes`: the map's column coordinate depends on
/// `i` alone and its row coordinate on `j` alone, to the bit (an affine map whose cross
/// terms are zero), so the square is resampled a row at a time ([`resample_separable`], the
/// same pixels).
pub(super) fn resample_square(
    raw: &[u8],
    (w, h): (usize, usize),
    size: usize,
    widen: (f64, f64),
    at: impl Fn(usize, usize) -> (f64, f64) + Sync,
    keeps_axes: bool,
) -> Window {
    use rayon::prelude::*;
    if keeps_axes {
        let ps: Vec<f64> = (0..size).map(|i| at(i, 0).0).collect();
        let ls: Vec<f64> = (0..size).map(|j| at(0, j).1).collect();
        return resample_separable(raw, (w, h), size, widen, &ps, &ls);
    }
    let mut rgb = vec![0u8; size * size * 3];
    let mut valid = vec![false; size * size];
    #[cfg(target_arch = "x86_64")]
    let avx2 = has_avx2_rows();
    rgb.par_chunks_mut(size * 3)
        .zip(valid.par_chunks_mut(size))
        .enumerate()
        .for_each(|(j, (out, ok))| {
            let at = |i: usize| at(i, j);
            #[cfg(target_arch = "x86_64")]
            if avx2 {
                // SAFETY: the CPU has AVX2 and SSE4.1 (checked above).
                return unsafe { warp_row_avx2(raw, (w, h), at, widen, out, ok) };
            }
            warp_row(raw, (w, h), at, widen, out, ok)
        });
    Window { size, rgb, valid }
}

/// [`resample_square`] for a map that keeps the axes (column `i` samples source column
/// `ps[i]` in every row, row `j` source row `ls[j]` in every column, `ps` and `ls` of
/// `size` each): the same pixels bit for bit, computed a row at a time. A pixel's cubic sum
/// in [`warp_row`] is its kernel's source rows summed first (for each source column under
/// it, in the order of the rows), then those column sums across; here each output row's
/// column sums are made once for every source column its pixels reach, in the same order
/// with the same operations, and each pixel sums its own columns of them across. The taps
/// and weights of a column are worked out once for the whole square, not once per pixel.
fn resample_separable(
    raw: &[u8],
    (w, h): (usize, usize),
    size: usize,
    (sx, sy): (f64, f64),
    ps: &[f64],
    ls: &[f64],
) -> Window {
    use rayon::prelude::*;
    let (isx, isy) = (1.0 / sx, 1.0 / sy);
    let on = |c: f64, n: usize| c >= 0.0 && c < n as f64;
    // Each on-source column's first tap and weights.
    let cols: Vec<Option<(usize, Vec<f32>)>> = ps
        .iter()
        .map(|&p| {
            on(p, w).then(|| {
                let mut xw = Vec::new();
                let x0 = cubic_taps(p, sx, isx, w, &mut xw);
                (x0, xw)
            })
        })
        .collect();
    // The source columns any pixel of a row reaches.
    let reach = cols
        .iter()
        .flatten()
        .fold(None, |r: Option<(usize, usize)>, (x0, xw)| {
            let (a, b) = (*x0, x0 + xw.len());
            Some(r.map_or((a, b), |(lo, hi)| (lo.min(a), hi.max(b))))
        });
    let mut rgb = vec![0u8; size * size * 3];
    let mut valid = vec![false; size * size];
    let Some((lo, hi)) = reach else {
        return Window { size, rgb, valid };
    };
    let row = Row {
        raw,
        w,
        h,
        sy,
        isy,
        cols: &cols,
        reach: (lo, hi),
    };
    #[cfg(target_arch = "x86_64")]
    let avx2 = has_avx2_rows();
    rgb.par_chunks_mut(size * 3)
        .zip(valid.par_chunks_mut(size))
        .zip(ls.par_iter())
        .for_each(|((out, ok), &l)| {
            if !on(l, h) {
                return;
            }
            #[cfg(target_arch = "x86_64")]
            if avx2 {
                // SAFETY: the CPU has AVX2 and SSE4.1 (checked above).
                return unsafe { separable_row_avx2(&row, l, out, ok) };
            }
            separable_row(&row, l, out, ok)
        });
    Window { size, rgb, valid }
}

/// What every row of [`resample_separable`] shares.
struct Row<'a> {
    raw: &'a [u8],
    w: usize,
    h: usize,
    sy: f64,
    isy: f64,
    /// Each output column's first source column and weights (None: off the source).
    cols: &'a [Option<(usize, Vec<f32>)>],
    /// The source columns the columns reach.
    reach: (usize, usize),
}

/// One output row of [`resample_separable`], at source row `l`.
#[inline(always)]
fn separable_row(r: &Row, l: f64, out: &mut [u8], ok: &mut [bool]) {
    let (lo, hi) = r.reach;
    let mut yw = Vec::new();
    let y0 = cubic_taps(l, r.sy, r.isy, r.h, &mut yw);
    let mut sums = vec![0f32; (hi - lo) * 3];
    sum_down(r.raw, r.w, lo, (y0, &yw), &mut sums);
    for (i, col) in r.cols.iter().enumerate() {
        let Some((x0, xw)) = col else { continue };
        ok[i] = true;
        let span = &sums[(x0 - lo) * 3..][..xw.len() * 3];
        sum_across(span, xw, &mut out[3 * i..3 * i + 3]);
    }
}

/// [`separable_row`] compiled for AVX2 (vector sums, inline rounding).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,sse4.1")]
fn separable_row_avx2(r: &Row, l: f64, out: &mut [u8], ok: &mut [bool]) {
    separable_row(r, l, out, ok)
}

#[cfg(test)]
mod tests {
    use super::*;

    use super::super::tests::level_diffs;
    use crate::mosaic::{init_gdal, warp_image, Resampling};

    /// A photo-like test image: smooth gradients under fine xorshift texture.
    fn textured(w: u32, h: u32) -> image::RgbImage {
        let mut state = 0x2545_f491_u32;
        image::RgbImage::from_fn(w, h, |x, y| {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            let t = (state % 96) as u8;
            image::Rgb([
                t + (x % 160) as u8,
                t + (y % 160) as u8,
                t + ((x + y) % 160) as u8,
            ])
        })
    }

    /// Geotransform placing a `w` x `h` photo's centre at (0, 0), 1 unit a pixel, top edge
    /// facing `psi` degrees (as the query squares are made).
    fn turned(w: f64, h: f64, psi: f64) -> [f64; 6] {
        let (s, c) = psi.to_radians().sin_cos();
        let (a, b, d, e) = (c, -s, -s, -c);
        [-(a * w + d * h) / 2.0, a, d, -(b * w + e * h) / 2.0, b, e]
    }

    /// The AVX2 build of a warp row gives the portable one's bytes exactly (the sums run in
    /// the same order whatever the vector width), at 1x to 3.5x, on and off the photo.
    #[test]
    fn warp_rows_agree_across_instruction_sets() {
        #[cfg(target_arch = "x86_64")]
        if has_avx2_rows() {
            let img = textured(420, 300);
            for (k, widen) in [(1.0, 1.0), (1.47, 1.47), (3.5, 2.2)]
                .into_iter()
                .enumerate()
            {
                let at = |i: usize| (-5.0 + i as f64 * 1.71, 20.0 + i as f64 * (0.93 + k as f64));
                let (mut a, mut b) = (vec![0u8; 3 * 300], vec![0u8; 3 * 300]);
                let (mut va, mut vb) = (vec![false; 300], vec![false; 300]);
                warp_row(img.as_raw(), (420, 300), at, widen, &mut a, &mut va);
                // SAFETY: the CPU has AVX2 and SSE4.1 (checked above).
                unsafe { warp_row_avx2(img.as_raw(), (420, 300), at, widen, &mut b, &mut vb) };
                assert_eq!(va, vb);
                assert_eq!(a, b, "widened {widen:?}");
                assert!(va.iter().any(|v| *v) && va.iter().any(|v| !*v));
            }
        }
    }

    /// A map that keeps the axes is resampled a row at a time to the same pixels, bit for
    /// bit, as a pixel at a time: up- and downsampled, widened kernels, past every edge.
    #[test]
    fn separable_rows_are_the_pixelwise_rows() {
        let img = textured(420, 300);
        let size = 150;
        for (origin, step, widen) in [
            ((0.3, 0.7), (1.0, 1.0), (1.0, 1.0)),
            ((-20.0, -15.5), (3.1, 2.4), (3.1, 2.4)),
            ((100.25, 40.0), (0.61, 0.83), (1.0, 1.0)),
            ((-3.0, 250.0), (2.2, 1.0), (2.3, 1.0)),
        ] {
            let at = |i: usize, j: usize| {
                (
                    origin.0 + (i as f64 + 0.5) * step.0,
                    origin.1 + (j as f64 + 0.5) * step.1,
                )
            };
            let ps: Vec<f64> = (0..size).map(|i| at(i, 0).0).collect();
            let ls: Vec<f64> = (0..size).map(|j| at(0, j).1).collect();
            let rows = resample_separable(img.as_raw(), (420, 300), size, widen, &ps, &ls);
            let pixels = resample_square(img.as_raw(), (420, 300), size, widen, at, false);
            assert_eq!(rows.valid, pixels.valid, "{origin:?} {step:?}");
            assert_eq!(rows.rgb, pixels.rgb, "{origin:?} {step:?}");
            assert!(rows.valid.iter().any(|v| *v));
        }
        // Wholly off the source: nothing valid.
        let off = vec![-5.0; size];
        let w = resample_separable(img.as_raw(), (420, 300), size, (1.0, 1.0), &off, &off);
        assert!(w.valid.iter().all(|v| !v) && w.rgb.iter().all(|v| *v == 0));
    }

    /// The own resampling is GDAL's cubic warp to the rounding, north up and turned, at 1x
    /// and at 1.47x downsampling, and past the photo's edge, mask included (a pixel is valid
    /// where its centre is on the photo).
    #[test]
    fn affine_warp_is_gdals_cubic() {
        init_gdal();
        let img = textured(420, 300);
        let mut worst = (0.0f64, 0);
        for psi in [0.0, 17.0, 45.0, 120.0] {
            let gt = turned(420.0, 300.0, psi);
            for side in [120.0, 176.4, 320.0] {
                let h = side / 2.0;
                let bounds = [-h, -h, h, h];
                let own = warp_affine(&img, gt, bounds, 120).unwrap();
                let gdal = warp_image(&img, gt, bounds, 120, Resampling::Cubic).unwrap();
                assert_eq!(own.valid, gdal.valid, "psi {psi} side {side}");
                let (mean, max) = level_diffs(&own, &gdal);
                eprintln!("psi {psi} side {side}: mean {mean:.3} max {max}");
                worst = (worst.0.max(mean), worst.1.max(max));
            }
        }
        assert!(
            worst.0 < 0.25 && worst.1 <= 1,
            "mean {:.3}, max {}",
            worst.0,
            worst.1
        );
        let wide = [-160.0, -160.0, 160.0, 160.0];
        let own = warp_affine(&img, turned(420.0, 300.0, 45.0), wide, 120).unwrap();
        let invalid = own.valid.iter().filter(|v| !**v).count();
        assert!(invalid > 1000, "{invalid} pixels off the photo");
        // A geotransform that cannot be inverted is an error, not a square.
        assert!(warp_affine(&img, [0.0; 6], wide, 120).is_err());
    }
}
