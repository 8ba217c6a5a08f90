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
    /// A homography (else a similarity).
    pub homography: bool,
    /// How far, in window pixels, the position of the model not taken (the camera pose's
    /// nadir beside a similarity's photo centre) lies from this fit's: what the camera's
    /// unknown attitude leaves open (0 when no other model was fitted).
    pub attitude_spread_px: f64,
    /// The position's 1-sigma per axis (window pixels) when the fit estimated it with the
    /// camera's lean ([`super::attitude`]: the posterior's), replacing the residual's.
    pub sigma_px: Option<f64>,
    /// What the fit corrected a told look by, degrees forward and right.
    pub look_correction_deg: Option<[f64; 2]>,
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
    let mut inliers = Vec::new();
    for i in 0..src.len() {
        if *mask.at::<u8>(i as i32).map_err(cv)? != 0 {
            inliers.push(i);
        }
    }
    tally(h, !similarity, src, dst, &inliers)
}

/// The fit `h` (photo to window) with its inliers (indices into `src` and `dst`) counted and
/// their RMS residual, window pixels; None without inliers or with a non-finite matrix.
pub(super) fn tally(
    h: [f64; 9],
    homography: bool,
    src: &Vector<Point2f>,
    dst: &Vector<Point2f>,
    inliers: &[usize],
) -> Result<Option<Fit>> {
    let mut f = Fit {
        h,
        inliers: inliers.len(),
        rms_px: 0.0,
        scale: ((h[0] * h[4] - h[1] * h[3]).abs()).sqrt(),
        homography,
        attitude_spread_px: 0.0,
        sigma_px: None,
        look_correction_deg: None,
    };
    if inliers.is_empty() || !f.h.iter().all(|v| v.is_finite()) {
        return Ok(None);
    }
    let mut sq = 0.0;
    for &i in inliers {
        let (s, d) = (src.get(i).map_err(cv)?, dst.get(i).map_err(cv)?);
        let (u, v) = f.map(f64::from(s.x), f64::from(s.y));
        sq += (u - f64::from(d.x)).powi(2) + (v - f64::from(d.y)).powi(2);
    }
    f.rms_px = (sq / inliers.len() as f64).sqrt();
    Ok(Some(f))
}

/// RANSAC PnP of a camera with focal length `f` and principal point `c` (photo pixels)
/// over the ground plane: `src` photo pixels seeing `dst` window pixels (the plane, z = 0),
/// `threshold` photo pixels. The pose as the fit's homography (photo to window: exact for a
/// physical camera, so [`super::plane_pose::plane_pose`] gives the pose back); None when it
/// fails.
pub fn fit_pose(
    src: &Vector<Point2f>,
    dst: &Vector<Point2f>,
    f: f64,
    c: (f64, f64),
    threshold: f64,
) -> Result<Option<Fit>> {
    let obj: Vector<opencv::core::Point3f> = dst
        .iter()
        .map(|p| opencv::core::Point3f::new(p.x, p.y, 0.0))
        .collect();
    let k = Mat::from_slice_2d(&[[f, 0.0, c.0], [0.0, f, c.1], [0.0, 0.0, 1.0]]).map_err(cv)?;
    let (mut rvec, mut tvec, mut inl) = (Mat::default(), Mat::default(), Mat::default());
    let ok = opencv::calib3d::solve_pnp_ransac(
        &obj,
        src,
        &k,
        &Mat::default(),
        &mut rvec,
        &mut tvec,
        false,
        RANSAC_ITERS as i32,
        threshold as f32,
        RANSAC_CONFIDENCE,
        &mut inl,
        opencv::calib3d::SOLVEPNP_ITERATIVE,
    )
    .map_err(cv)?;
    if !ok {
        return Ok(None);
    }
    let mut r = Mat::default();
    opencv::calib3d::rodrigues(&rvec, &mut r, &mut Mat::default()).map_err(cv)?;
    let at = |m: &Mat, i: i32, j: i32| -> Result<f64> { Ok(*m.at_2d::<f64>(i, j).map_err(cv)?) };
    let mut g = [0.0; 9];
    for i in 0..3 {
        let row = [at(&r, i, 0)?, at(&r, i, 1)?, at(&tvec, i, 0)?];
        for j in 0..3 {
            g[i as usize * 3 + j] = row[j];
        }
    }
    // G = K [r1 r2 t] maps the plane to the photo; the fit maps the photo to the plane.
    let kg = [0, 1, 2].map(|j| (f * g[j] + c.0 * g[6 + j], f * g[3 + j] + c.1 * g[6 + j]));
    let gm = [
        kg[0].0, kg[1].0, kg[2].0, kg[0].1, kg[1].1, kg[2].1, g[6], g[7], g[8],
    ];
    let Some(h) = super::plane_pose::inverse(&gm) else {
        return Ok(None);
    };
    let h = h.map(|v| v / h[8]);
    let inliers: Vec<usize> = (0..inl.rows())
        .map(|i| Ok(*inl.at_2d::<i32>(i, 0).map_err(cv)? as usize))
        .collect::<Result<_>>()?;
    tally(h, true, src, dst, &inliers)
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

    /// PnP recovers a tilted camera's nadir from its photo's points on the plane (with
    /// outliers), and the fit maps the photo onto the plane as that camera does.
    #[test]
    fn fit_pose_recovers_a_tilted_camera() {
        let (f, c) = (300.0, (200.0, 150.0));
        let (p, r) = (8f64.to_radians(), -5f64.to_radians());
        let (sp, cp) = p.sin_cos();
        let (sr, cr) = r.sin_cos();
        // Rotation world -> camera: about x by p, then y by r; the camera at (500, 400, -300)
        // above the plane z = 0 (z down into the ground).
        let rx = [[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]];
        let ry = [[cr, 0.0, sr], [0.0, 1.0, 0.0], [-sr, 0.0, cr]];
        let rot: [[f64; 3]; 3] =
            [0, 1, 2].map(|i| [0, 1, 2].map(|j| (0..3).map(|k| rx[i][k] * ry[k][j]).sum()));
        let centre = [500.0, 400.0, -300.0];
        let project = |x: f64, y: f64| {
            let d = [x - centre[0], y - centre[1], -centre[2]];
            let q: [f64; 3] = [0, 1, 2].map(|i| (0..3).map(|k| rot[i][k] * d[k]).sum());
            (f * q[0] / q[2] + c.0, f * q[1] / q[2] + c.1)
        };
        let mut rng = crate::testutil::XorShift(5);
        let (mut src, mut dst) = (Vector::<Point2f>::new(), Vector::<Point2f>::new());
        for i in 0..150 {
            let (x, y) = (300.0 + 400.0 * rng.unit(), 200.0 + 400.0 * rng.unit());
            let (mut u, mut v) = project(x, y);
            if i % 6 == 0 {
                (u, v) = (400.0 * rng.unit(), 300.0 * rng.unit());
            }
            src.push(Point2f::new(u as f32, v as f32));
            dst.push(Point2f::new(x as f32, y as f32));
        }
        let fit = fit_pose(&src, &dst, f, c, 2.0).unwrap().unwrap();
        assert!(fit.homography && fit.inliers >= 120, "{}", fit.inliers);
        let pose = super::super::plane_pose::plane_pose(&fit.h, f, c).unwrap();
        assert!(
            (pose.nadir.0 - 500.0).abs() < 0.5 && (pose.nadir.1 - 400.0).abs() < 0.5,
            "{:?}",
            pose.nadir
        );
        assert!((pose.height - 300.0).abs() < 0.5);
        let (u, v) = project(450.0, 420.0);
        let (x, y) = fit.map(u, v);
        assert!((x - 450.0).abs() < 0.05 && (y - 420.0).abs() < 0.05);
    }
}
