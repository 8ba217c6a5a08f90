//! The RANSAC fit from photo to window pixels: a similarity (nadir photo) or a homography.

use opencv::core::{Mat, Point2f, Vector};
use opencv::prelude::*;

use super::cv;
use crate::error::Result;

/// RANSAC: reprojection threshold (px), iterations, confidence, refinement iterations.
pub(super) const RANSAC_PX: f64 = 3.0;
const RANSAC_ITERS: usize = 4000;
const RANSAC_CONFIDENCE: f64 = 0.995;
const RANSAC_REFINE: usize = 10;

/// A robust fit from photo pixels to window pixels.
pub struct Fit {
    /// Row-major 3x3 (the last row 0 0 1 for a similarity).
    pub h: [f64; 9],
    pub inliers: usize,
    pub rms_px: f64,
    /// Mean scale (window px per photo px).
    pub scale: f64,
}

impl Fit {
    pub fn map(&self, x: f64, y: f64) -> (f64, f64) {
        let h = &self.h;
        let w = h[6] * x + h[7] * y + h[8];
        (
            (h[0] * x + h[1] * y + h[2]) / w,
            (h[3] * x + h[4] * y + h[5]) / w,
        )
    }
}

/// RANSAC similarity (nadir) or homography between matched points; None when it fails.
pub fn fit(src: &Vector<Point2f>, dst: &Vector<Point2f>, similarity: bool) -> Result<Option<Fit>> {
    let mut mask = Mat::default();
    let m = if similarity {
        opencv::calib3d::estimate_affine_partial_2d(
            src,
            dst,
            &mut mask,
            opencv::calib3d::RANSAC,
            RANSAC_PX,
            RANSAC_ITERS,
            RANSAC_CONFIDENCE,
            RANSAC_REFINE,
        )
    } else {
        opencv::calib3d::find_homography_ext(
            src,
            dst,
            opencv::calib3d::RANSAC,
            RANSAC_PX,
            &mut mask,
            RANSAC_ITERS as i32,
            RANSAC_CONFIDENCE,
        )
    }
    .map_err(cv)?;
    if m.empty() {
        return Ok(None);
    }
    let at = |r: i32, c: i32| -> Result<f64> { Ok(*m.at_2d::<f64>(r, c).map_err(cv)?) };
    let h = if similarity {
        [
            at(0, 0)?,
            at(0, 1)?,
            at(0, 2)?,
            at(1, 0)?,
            at(1, 1)?,
            at(1, 2)?,
            0.0,
            0.0,
            1.0,
        ]
    } else {
        [
            at(0, 0)?,
            at(0, 1)?,
            at(0, 2)?,
            at(1, 0)?,
            at(1, 1)?,
            at(1, 2)?,
            at(2, 0)?,
            at(2, 1)?,
            at(2, 2)?,
        ]
    };
    let mut f = Fit {
        h,
        inliers: 0,
        rms_px: 0.0,
        scale: ((h[0] * h[4] - h[1] * h[3]).abs()).sqrt(),
    };
    let mut sq = 0.0;
    for i in 0..src.len() {
        if *mask.at::<u8>(i as i32).map_err(cv)? == 0 {
            continue;
        }
        let (s, d) = (src.get(i).map_err(cv)?, dst.get(i).map_err(cv)?);
        let (u, v) = f.map(f64::from(s.x), f64::from(s.y));
        sq += (u - f64::from(d.x)).powi(2) + (v - f64::from(d.y)).powi(2);
        f.inliers += 1;
    }
    if f.inliers == 0 || !f.h.iter().all(|v| v.is_finite()) {
        return Ok(None);
    }
    f.rms_px = (sq / f.inliers as f64).sqrt();
    Ok(Some(f))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points moved by a known similarity are recovered to well within a pixel and a degree.
    #[test]
    fn fit_recovers_a_known_similarity() {
        let (theta, s, tx, ty) = (37f64.to_radians(), 1.3, 40.0, -12.0);
        let (mut src, mut dst) = (Vector::<Point2f>::new(), Vector::<Point2f>::new());
        let mut r = crate::testutil::XorShift(11);
        let mut rnd = || r.unit();
        for i in 0..200 {
            let (x, y) = (rnd() * 400.0, rnd() * 300.0);
            let (mut u, mut v) = (
                s * (theta.cos() * x - theta.sin() * y) + tx,
                s * (theta.sin() * x + theta.cos() * y) + ty,
            );
            if i % 5 == 0 {
                u = rnd() * 500.0; // 20% outliers
                v = rnd() * 500.0;
            }
            src.push(Point2f::new(x as f32, y as f32));
            dst.push(Point2f::new(u as f32, v as f32));
        }
        let f = fit(&src, &dst, true).unwrap().unwrap();
        assert!(f.inliers >= 155 && f.inliers <= 165, "{}", f.inliers);
        assert!((f.scale - s).abs() < 1e-3);
        let angle = f.h[3].atan2(f.h[0]);
        assert!((angle - theta).abs().to_degrees() < 0.05);
        let (u, v) = f.map(100.0, 100.0);
        let (wu, wv) = (
            s * (theta.cos() * 100.0 - theta.sin() * 100.0) + tx,
            s * (theta.sin() * 100.0 + theta.cos() * 100.0) + ty,
        );
        assert!((u - wu).abs() < 0.05 && (v - wv).abs() < 0.05);
        // And a homography fit of the same points agrees.
        let h = fit(&src, &dst, false).unwrap().unwrap();
        let (hu, hv) = h.map(100.0, 100.0);
        assert!((hu - wu).abs() < 0.1 && (hv - wv).abs() < 0.1);
    }
}
