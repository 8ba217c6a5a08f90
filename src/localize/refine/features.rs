//! SIFT features of the photo and a window, and their matching (ratio test, guided).

use std::collections::HashMap;

use image::GrayImage;
use opencv::core::{DMatch, KeyPoint, Mat, Point2f, Ptr, Vector};
use opencv::prelude::*;
use rayon::prelude::*;

use super::cv;
use super::fit::{fit, Fit};
use super::refiner::Refiner;
use crate::error::Result;
use crate::geo;

/// Lowe's ratio: a match is kept when its distance is below this share of the second best.
const RATIO: f32 = 0.85;
/// Photo features matched per matrix product (their dot products with a window's 2,000
/// features fill 1 MB).
const MATCH_BLOCK: usize = 128;

/// SIFT: features kept, octave layers, contrast and edge thresholds, sigma (OpenCV's
/// defaults but for a lower contrast threshold, which finds features in flat aerial scenes).
pub(super) const SIFT_FEATURES: i32 = 2000;
pub(super) const SIFT_LAYERS: i32 = 3;
pub(super) const SIFT_CONTRAST: f64 = 0.02;
pub(super) const SIFT_EDGE: f64 = 10.0;
pub(super) const SIFT_SIGMA: f64 = 1.6;

/// Features and contrast threshold of the guided matching's SIFT.
pub(super) const GUIDED_FEATURES: i32 = 4000;
pub(super) const GUIDED_CONTRAST: f64 = 0.01;

/// Lowe's ratio among the window features near a predicted place (fewer rivals than in
/// the whole window, so a looser ratio keeps the same reliability).
const GUIDED_RATIO: f32 = 0.9;

pub(super) fn gray_mat(g: &GrayImage) -> Result<Mat> {
    let m = Mat::new_rows_cols_with_data(g.height() as i32, g.width() as i32, g.as_raw())
        .map_err(cv)?;
    m.try_clone().map_err(cv)
}

pub(super) struct Features {
    pub(super) kp: Vector<KeyPoint>,
    pub(super) desc: Mat,
}

impl Features {
    /// No features (a window matched by orientation correlation alone).
    pub(super) fn none() -> Features {
        Features {
            kp: Vector::new(),
            desc: Mat::default(),
        }
    }
}

impl Refiner {
    pub(super) fn features(&mut self, g: &GrayImage, mask: Option<&GrayImage>) -> Result<Features> {
        detect(&mut self.sift, g, mask)
    }

    /// Photo-to-window point pairs that pass Lowe's ratio test: through matrix products
    /// ([`ratio_matches`]) when the descriptors allow it exactly, else OpenCV's matcher.
    pub(super) fn pairs(
        &self,
        q: &Features,
        w: &Features,
    ) -> Result<(Vector<Point2f>, Vector<Point2f>)> {
        let d = q.desc.cols().max(0) as usize;
        let exact = match (q.desc.data_typed::<f32>(), w.desc.data_typed::<f32>()) {
            (Ok(a), Ok(b)) if d > 0 && w.desc.cols() == q.desc.cols() => ratio_matches(a, b, d),
            _ => None,
        };
        let m = match exact {
            Some(m) => m,
            None => self.knn_pairs(q, w)?,
        };
        let (mut src, mut dst) = (Vector::<Point2f>::new(), Vector::<Point2f>::new());
        for (i, j) in m {
            src.push(q.kp.get(i).map_err(cv)?.pt());
            dst.push(w.kp.get(j).map_err(cv)?.pt());
        }
        Ok((src, dst))
    }

    /// (photo, window) feature indices that pass Lowe's ratio test among the two nearest
    /// (OpenCV's brute-force L2 matcher).
    fn knn_pairs(&self, q: &Features, w: &Features) -> Result<Vec<(usize, usize)>> {
        let mut knn = Vector::<Vector<DMatch>>::new();
        self.matcher
            .knn_train_match(&q.desc, &w.desc, &mut knn, 2, &Mat::default(), false)
            .map_err(cv)?;
        let mut out = Vec::new();
        for m in knn.iter() {
            if m.len() < 2 {
                continue;
            }
            let (a, b) = (m.get(0).map_err(cv)?, m.get(1).map_err(cv)?);
            if a.distance < RATIO * b.distance {
                out.push((a.query_idx as usize, a.train_idx as usize));
            }
        }
        Ok(out)
    }

    /// Detects, describes and matches features of `a` in `b` and fits the transform from
    /// `a`'s pixels to `b`'s (the steps `refine` runs for each window).
    pub fn match_images(
        &mut self,
        a: &GrayImage,
        b: &GrayImage,
        similarity: bool,
    ) -> Result<Option<Fit>> {
        let (fa, fb) = (self.features(a, None)?, self.features(b, None)?);
        if fa.kp.len() < 4 || fb.kp.len() < 4 {
            return Ok(None);
        }
        let (src, dst) = self.pairs(&fa, &fb)?;
        if src.len() < 4 {
            return Ok(None);
        }
        fit(&src, &dst, similarity)
    }
}

/// SIFT features of `g` (inside `mask`).
pub(super) fn detect(
    sift: &mut Ptr<opencv::features2d::SIFT>,
    g: &GrayImage,
    mask: Option<&GrayImage>,
) -> Result<Features> {
    let img = gray_mat(g)?;
    let mask = match mask {
        Some(m) => gray_mat(m)?,
        None => Mat::default(),
    };
    let mut kp = Vector::<KeyPoint>::new();
    let mut desc = Mat::default();
    sift.detect_and_compute(&img, &mask, &mut kp, &mut desc, false)
        .map_err(cv)?;
    Ok(Features { kp, desc })
}

/// Lowe's ratio-test matches (query row, window row) of the descriptors `q` in `w` (rows
/// of `d` values): the pairs OpenCV's brute-force L2 matcher with k = 2 and [`RATIO`]
/// gives, in the same order, from matrix products `w qᵀ` over blocks of [`MATCH_BLOCK`]
/// rows of `q` (`|q - w|² = |q|² + |w|² - 2 q·w`) instead of a distance loop per pair. OpenCV's SIFT descriptors are whole
/// numbers in 0..=255 stored as floats, so while `2 d max²` stays below 2²⁴ every product,
/// sum and difference is a whole number that f32 holds exactly, in any order of summation:
/// the squared distances, their square roots and so the ratio test are OpenCV's bit for
/// bit. None when the values do not allow that (another descriptor): the caller then
/// runs OpenCV's matcher.
fn ratio_matches(q: &[f32], w: &[f32], d: usize) -> Option<Vec<(usize, usize)>> {
    let whole = |v: &[f32]| {
        v.iter().try_fold(0f32, |m, &x| {
            (x >= 0.0 && x.fract() == 0.0).then(|| m.max(x))
        })
    };
    let max = whole(q)?.max(whole(w)?);
    if !q.len().is_multiple_of(d)
        || !w.len().is_multiple_of(d)
        || 2.0 * d as f64 * f64::from(max).powi(2) >= f64::from(1u32 << 24)
    {
        return None;
    }
    let nw = w.len() / d;
    if nw < 2 {
        return Some(Vec::new());
    }
    let norms = |v: &[f32]| -> Vec<f32> {
        v.chunks_exact(d)
            .map(|r| r.iter().map(|x| x * x).sum())
            .collect()
    };
    let (qn, wn) = (norms(q), norms(w));
    let wm = faer::MatRef::from_column_major_slice(w, d, nw);
    // Blocks of queries, in parallel: a block's dot products (column i: query i with every
    // window row) stay in cache while they are scanned.
    let out: Vec<Vec<(usize, usize)>> = q
        .par_chunks(MATCH_BLOCK * d)
        .enumerate()
        .map(|(bi, block)| {
            let nb = block.len() / d;
            let mut dots = faer::Mat::<f32>::zeros(nw, nb);
            faer::linalg::matmul::matmul(
                dots.as_mut(),
                faer::Accum::Replace,
                wm.transpose(),
                faer::MatRef::from_column_major_slice(block, d, nb),
                1.0,
                faer::Par::Seq,
            );
            let mut out = Vec::new();
            for k in 0..nb {
                let i = bi * MATCH_BLOCK + k;
                // The two smallest of |w|² - 2 q·w; an equal second makes the ratio test
                // fail, whichever of the two OpenCV would have listed first.
                let (mut best, mut second) = ((f32::INFINITY, 0usize), f32::INFINITY);
                for (j, (&dot, &wj)) in dots.col(k).iter().zip(&wn).enumerate() {
                    let e = wj - 2.0 * dot;
                    if e < second {
                        if e < best.0 {
                            second = best.0;
                            best = (e, j);
                        } else {
                            second = e;
                        }
                    }
                }
                if (best.0 + qn[i]).sqrt() < RATIO * (second + qn[i]).sqrt() {
                    out.push((i, best.1));
                }
            }
            out
        })
        .collect();
    Some(out.concat())
}

/// Photo-to-window point pairs for guided matching: each photo feature's best window
/// feature among those within `radius` px of `predict(photo point)`, kept when it passes
/// the ratio test among them (or is alone there).
pub(super) fn guided_pairs(
    q: &Features,
    w: &Features,
    predict: &dyn Fn(f64, f64) -> (f64, f64),
    radius: f64,
) -> Result<(Vector<Point2f>, Vector<Point2f>)> {
    let (mut src, mut dst) = (Vector::<Point2f>::new(), Vector::<Point2f>::new());
    if q.kp.is_empty() || w.kp.is_empty() {
        return Ok((src, dst));
    }
    // Window features in cells of `radius`, so each lookup sees a 3 x 3 block.
    let cell = radius.max(1.0);
    let mut grid: HashMap<(i64, i64), Vec<usize>> = HashMap::new();
    let wpts: Vec<Point2f> = w.kp.iter().map(|k| k.pt()).collect();
    for (i, p) in wpts.iter().enumerate() {
        let key = (
            (f64::from(p.x) / cell) as i64,
            (f64::from(p.y) / cell) as i64,
        );
        grid.entry(key).or_default().push(i);
    }
    for (i, k) in q.kp.iter().enumerate() {
        let pt = k.pt();
        let (px, py) = predict(f64::from(pt.x), f64::from(pt.y));
        let (cx, cy) = ((px / cell) as i64, (py / cell) as i64);
        let qd = q.desc.at_row::<f32>(i as i32).map_err(cv)?;
        let (mut best, mut second) = ((f32::INFINITY, usize::MAX), f32::INFINITY);
        for gx in cx - 1..=cx + 1 {
            for gy in cy - 1..=cy + 1 {
                for &j in grid.get(&(gx, gy)).map_or(&[][..], |v| v.as_slice()) {
                    let p = wpts[j];
                    if !geo::within(f64::from(p.x) - px, f64::from(p.y) - py, radius) {
                        continue;
                    }
                    let wd = w.desc.at_row::<f32>(j as i32).map_err(cv)?;
                    let d: f32 = qd.iter().zip(wd).map(|(a, b)| (a - b) * (a - b)).sum();
                    if d < best.0 {
                        second = best.0;
                        best = (d, j);
                    } else if d < second {
                        second = d;
                    }
                }
            }
        }
        // Squared distances: the ratio test on distances squares too.
        if best.1 != usize::MAX && best.0 < GUIDED_RATIO * GUIDED_RATIO * second {
            src.push(pt);
            dst.push(wpts[best.1]);
        }
    }
    Ok((src, dst))
}

#[cfg(test)]
mod tests {
    use opencv::core;

    use super::*;

    /// The matrix-product matcher gives OpenCV's brute-force ratio-test pairs exactly, on
    /// SIFT features of two overlapping real drone photos (and of a photo with itself, where
    /// every distance ties at zero somewhere); descriptors that are not whole numbers are
    /// left to OpenCV.
    #[test]
    fn ratio_matches_are_opencvs() {
        let grey = |name: &str| {
            let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../shared/data/brighton_beach/drone")
                .join(name);
            let img = image::open(path).unwrap().to_luma8();
            image::imageops::resize(&img, 500, 281, image::imageops::FilterType::Triangle)
        };
        let mut r = Refiner::new(HashMap::new(), None).unwrap();
        let (a, b) = (grey("DJI_0019.JPG"), grey("DJI_0020.JPG"));
        let (fa, fb) = (r.features(&a, None).unwrap(), r.features(&b, None).unwrap());
        let fd = detect(&mut r.sift_dense, &b, None).unwrap();
        let mut seen = 0;
        for (q, w) in [(&fa, &fb), (&fb, &fa), (&fa, &fa), (&fa, &fd)] {
            let (dq, dw) = (
                q.desc.data_typed::<f32>().unwrap(),
                w.desc.data_typed::<f32>().unwrap(),
            );
            let fast = ratio_matches(dq, dw, 128).expect("SIFT descriptors are whole numbers");
            assert_eq!(fast, r.knn_pairs(q, w).unwrap());
            seen += fast.len();
        }
        assert!(seen > 500, "{seen} matches");
        let halved: Vec<f32> = fa
            .desc
            .data_typed::<f32>()
            .unwrap()
            .iter()
            .map(|v| v * 0.5 + 0.25)
            .collect();
        assert!(ratio_matches(&halved, fb.desc.data_typed::<f32>().unwrap(), 128).is_none());
        let big = vec![300f32; 256];
        assert!(ratio_matches(&big, &big, 128).is_none());
    }

    /// A real aerial image warped by a known rotation, scale and shift: SIFT + matching +
    /// RANSAC recover the transform to within a pixel and a degree.
    #[test]
    fn known_warp_of_a_real_image_is_recovered() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../shared/data/colorado_hro/201404_13SED190110_201404_0x1500m_CL_1.tif");
        let ds = gdal::Dataset::open(&path).unwrap();
        let (w, h) = ds.raster_size();
        let mut grey = vec![0f64; w * h];
        for b in 1..=3 {
            let band = ds
                .rasterband(b)
                .unwrap()
                .read_as::<u8>((0, 0), (w, h), (w, h), None)
                .unwrap();
            for (g, v) in grey.iter_mut().zip(band.data()) {
                *g += f64::from(*v) / 3.0;
            }
        }
        let a = GrayImage::from_raw(w as u32, h as u32, grey.iter().map(|v| *v as u8).collect())
            .unwrap();
        // 23 degrees counter-clockwise on screen (OpenCV's sense), scale 0.9, shifted.
        let (angle, scale, shift) = (23.0f64, 0.9, (14.5, -9.25));
        let centre = Point2f::new(w as f32 / 2.0, h as f32 / 2.0);
        let mut m = opencv::imgproc::get_rotation_matrix_2d(centre, angle, scale).unwrap();
        *m.at_2d_mut::<f64>(0, 2).unwrap() += shift.0;
        *m.at_2d_mut::<f64>(1, 2).unwrap() += shift.1;
        let src = gray_mat(&a).unwrap();
        let mut dst = Mat::default();
        opencv::imgproc::warp_affine(
            &src,
            &mut dst,
            &m,
            core::Size::new(w as i32, h as i32),
            opencv::imgproc::INTER_CUBIC,
            core::BORDER_CONSTANT,
            core::Scalar::default(),
        )
        .unwrap();
        let b =
            GrayImage::from_raw(w as u32, h as u32, dst.data_bytes().unwrap().to_vec()).unwrap();
        let mut r = Refiner::new(HashMap::new(), None).unwrap();
        let f = r.match_images(&a, &b, true).unwrap().expect("a fit");
        assert!(f.inliers >= 50, "{} inliers", f.inliers);
        let m = |r: i32, c: i32| *m.at_2d::<f64>(r, c).unwrap();
        for (x, y) in [
            (50.0, 40.0),
            (w as f64 / 2.0, h as f64 / 2.0),
            (300.0, 200.0),
        ] {
            let (u, v) = f.map(x, y);
            let (wu, wv) = (
                m(0, 0) * x + m(0, 1) * y + m(0, 2),
                m(1, 0) * x + m(1, 1) * y + m(1, 2),
            );
            assert!(
                (u - wu).hypot(v - wv) < 1.0,
                "({x},{y}) -> ({u},{v}) vs ({wu},{wv})"
            );
        }
        let got = f.h[1].atan2(f.h[0]).to_degrees();
        assert!((got - angle).abs() < 1.0, "angle {got}");
        assert!((f.scale - scale).abs() < 0.01, "scale {}", f.scale);
    }
}
