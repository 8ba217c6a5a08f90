//! The told attitude sharpened by the matches: a photo turned to nadir by its told look
//! ([`crate::localize::look`]) keeps the look's error as a residual lean, which moves its
//! nadir by `h tan e` (10 m a degree at 600 m) and bends its matches away from a
//! similarity (by about `e x^2 / f` at `x` pixels from the centre: a pixel a degree at the
//! edge of a 70-degree photo 250 pixels wide).
//!
//! The fit is the maximum a posteriori pose of a camera over the ground plane, its lean
//! given by the told look: the similarity (scaled rotation `a, b` and shift) after a
//! residual lean `(forward, right)` of the turned photo (`K R K^-1`), fitted to the
//! similarity's inliers by Gauss-Newton on
//!
//! `sum |r_i|^2 / s^2 + (forward^2 + right^2) / t^2`
//!
//! with `t` the look's error (1-sigma, `--look-sigma-deg`) and `s` the matches' error per
//! axis, taken as that of the refinement's stated uncertainty (the residual's RMS times
//! [`SIGMA_RMS_GAIN`], for its correlation across neighbouring matches). Few or noisy
//! matches leave the lean where the look put it; many sharp ones correct it. The nadir is
//! where the corrected camera's principal point lands, and its uncertainty is the
//! posterior's (the inverse of the normal matrix): it holds the look's error where the
//! matches cannot tell it from a shift, and shrinks where they can.

use opencv::core::{Point2f, Vector};

use super::cv;
use super::fit::{Fit, RANSAC_PX};
use super::window_fit::SIGMA_RMS_GAIN;
use crate::error::Result;
use crate::localize::look::{self, Look};

/// Fewest inliers the lean is fitted on (below, the similarity and the told look stand).
const MIN_INLIERS: usize = 8;
/// Gauss-Newton steps in each of the two rounds (the model is nearly linear in a lean of a
/// few degrees: it converges in two or three; from a similarity to a lean of 20 degrees,
/// in five or six).
const STEPS: usize = 10;

/// Parameters: `a, b` (the similarity's scale times the cosine and sine of its turn), the
/// shift `tx, ty` (window pixels), the residual lean forward and right (radians).
type Params = [f64; 6];

/// The lean of a photo turned to nadir by its told look (focal length `f` and principal
/// point `c`, pixels), fitted with the similarity to the matches `src -> dst` (turned photo
/// pixels to window pixels), the look's error `t` (tangent of its 1-sigma) the prior: the
/// fit as a homography (the corrected camera's pose), with the position's posterior
/// uncertainty and the lean's correction; `sim` when too few of its inliers are left or the
/// fit does not converge. Its inliers are the similarity's.
pub(super) fn refine(
    (f, c): (f64, (f64, f64)),
    src: &Vector<Point2f>,
    dst: &Vector<Point2f>,
    sim: Fit,
    t: f64,
) -> Result<Fit> {
    let pts = points(src, dst)?;
    // The lean is fitted on the similarity's inliers and the set is kept: two more degrees
    // of freedom would gather chance matches, and the tests that accept a fit (inliers
    // beyond chance) were made for the similarity.
    let inl = inliers(&pts, |x, y| Some(sim.map(x, y)));
    if inl.len() < MIN_INLIERS.max(sim.inliers / 2) {
        return Ok(sim);
    }
    let Some(mut out) = map_pose((f, c), src, dst, &inl, &sim, t)? else {
        return Ok(sim);
    };
    out.inliers = sim.inliers;
    Ok(out)
}

/// The maximum a posteriori pose of a camera (focal length `f`, principal point `c`) seen
/// through the matches `inl` of `src -> dst`, from the similarity `sim` and no lean, with
/// the lean's prior `t` (tangent of its 1-sigma): the pose as a homography fit over those
/// matches, its position's posterior sigma and its lean; None when it does not converge.
pub(super) fn map_pose(
    (f, c): (f64, (f64, f64)),
    src: &Vector<Point2f>,
    dst: &Vector<Point2f>,
    inl: &[usize],
    sim: &Fit,
    t: f64,
) -> Result<Option<Fit>> {
    let pts = points(src, dst)?;
    let used: Vec<_> = inl.iter().map(|&i| pts[i]).collect();
    let cam = Cam { f, c };
    let mut p: Params = [sim.h[0], sim.h[3], sim.h[2], sim.h[5], 0.0, 0.0];
    let mut s = ERROR_FLOOR_PX.max(SIGMA_RMS_GAIN * sim.rms_px);
    // The matches' error from the similarity's residual first (which holds the lean's
    // bend), then from the fit's own.
    for _ in 0..2 {
        let Some(next) = solve(&cam, &used, p, s, t) else {
            return Ok(None);
        };
        p = next;
        s = ERROR_FLOOR_PX.max(SIGMA_RMS_GAIN * rms(&cam, &p, &used));
    }
    let Some(cov) = normal(&cam, &used, &p, s, t).and_then(|(a, _)| invert(a)) else {
        return Ok(None);
    };
    let Some(mut out) = super::fit::tally(cam.homography(&p), true, src, dst, inl)? else {
        return Ok(None);
    };
    out.scale = p[0].hypot(p[1]);
    out.sigma_px = Some(position_sigma(&cam, &cov));
    out.look_correction_deg = Some([p[4].to_degrees(), p[5].to_degrees()]);
    Ok(Some(out))
}

/// The matches' error per axis never counts as below this (window pixels): a quantised
/// feature position.
const ERROR_FLOOR_PX: f64 = 0.5;

/// The turned photo's intrinsics: focal length and principal point, pixels.
struct Cam {
    f: f64,
    c: (f64, f64),
}

impl Cam {
    /// The residual lean's homography followed by the similarity: turned photo pixels to
    /// window pixels.
    fn homography(&self, p: &Params) -> look::Homography {
        let lean = Look {
            forward_deg: p[4].to_degrees(),
            right_deg: p[5].to_degrees(),
        };
        let r = lean.derotation(self.f, self.c);
        let s = [p[0], -p[1], p[2], p[1], p[0], p[3], 0.0, 0.0, 1.0];
        let m: [f64; 9] = std::array::from_fn(|k| {
            let (i, j) = (k / 3, k % 3);
            (0..3).map(|l| s[i * 3 + l] * r[l * 3 + j]).sum()
        });
        m.map(|v| v / m[8])
    }
}

/// A match: turned photo pixel and window pixel.
type Pair = ((f64, f64), (f64, f64));

fn points(src: &Vector<Point2f>, dst: &Vector<Point2f>) -> Result<Vec<Pair>> {
    (0..src.len())
        .map(|i| {
            let (s, d) = (src.get(i).map_err(cv)?, dst.get(i).map_err(cv)?);
            Ok((
                (f64::from(s.x), f64::from(s.y)),
                (f64::from(d.x), f64::from(d.y)),
            ))
        })
        .collect()
}

/// The matches within the RANSAC threshold of `map`.
fn inliers(pts: &[Pair], map: impl Fn(f64, f64) -> Option<(f64, f64)>) -> Vec<usize> {
    (0..pts.len())
        .filter(|&i| {
            let ((x, y), (u, v)) = pts[i];
            map(x, y).is_some_and(|(mu, mv)| (mu - u).hypot(mv - v) <= RANSAC_PX)
        })
        .collect()
}

/// The RMS residual of the matches `pts` under `p`, window pixels.
fn rms(cam: &Cam, p: &Params, pts: &[Pair]) -> f64 {
    let h = cam.homography(p);
    let sq: f64 = pts
        .iter()
        .filter_map(|&((x, y), (u, v))| {
            look::apply(&h, x, y).map(|(mu, mv)| (mu - u).powi(2) + (mv - v).powi(2))
        })
        .sum();
    (sq / pts.len().max(1) as f64).sqrt()
}

/// Gauss-Newton from `p` on the matches `pts` (error `s` per axis) with the lean's prior
/// `t`; None when a step fails.
fn solve(cam: &Cam, pts: &[Pair], mut p: Params, s: f64, t: f64) -> Option<Params> {
    for _ in 0..STEPS {
        let (a, g) = normal(cam, pts, &p, s, t)?;
        let step = solve_linear(a, g.map(|v| -v))?;
        for (v, d) in p.iter_mut().zip(step) {
            *v += d;
        }
        // Converged: the lean moves by less than a thousandth of a degree.
        if step[4].hypot(step[5]) < 1e-5 {
            break;
        }
    }
    p.iter().all(|v| v.is_finite()).then_some(p)
}

/// The normal matrix `J^T J / s^2 + P` and gradient `J^T r / s^2 + P p` of the objective at
/// `p` (numeric Jacobian, central differences); None where a point maps beyond the horizon.
fn normal(cam: &Cam, pts: &[Pair], p: &Params, s: f64, t: f64) -> Option<([[f64; 6]; 6], Params)> {
    const STEP: Params = [1e-6, 1e-6, 1e-4, 1e-4, 1e-7, 1e-7];
    let residuals = |p: &Params| -> Option<Vec<f64>> {
        let h = cam.homography(p);
        let mut r = Vec::with_capacity(pts.len() * 2);
        for &((x, y), (u, v)) in pts {
            let (mu, mv) = look::apply(&h, x, y)?;
            r.extend([mu - u, mv - v]);
        }
        Some(r)
    };
    let r0 = residuals(p)?;
    let mut jac = [const { Vec::new() }; 6];
    for k in 0..6 {
        let (mut hi, mut lo) = (*p, *p);
        hi[k] += STEP[k];
        lo[k] -= STEP[k];
        let (rh, rl) = (residuals(&hi)?, residuals(&lo)?);
        jac[k] = rh
            .iter()
            .zip(&rl)
            .map(|(h, l)| (h - l) / (2.0 * STEP[k]))
            .collect();
    }
    let w = 1.0 / (s * s);
    let mut a = [[0.0; 6]; 6];
    let mut g = [0.0; 6];
    for i in 0..6 {
        for j in 0..6 {
            a[i][j] = w * jac[i].iter().zip(&jac[j]).map(|(x, y)| x * y).sum::<f64>();
        }
        g[i] = w * jac[i].iter().zip(&r0).map(|(x, y)| x * y).sum::<f64>();
    }
    let prior = 1.0 / (t * t).max(1e-12);
    for k in 4..6 {
        a[k][k] += prior;
        g[k] += prior * p[k];
    }
    Some((a, g))
}

/// The position's 1-sigma per axis (window pixels) under the parameters' covariance: the
/// corrected camera's principal point lands at `(a cx - b cy + tx, b cx + a cy + ty)`.
fn position_sigma(cam: &Cam, cov: &[[f64; 6]; 6]) -> f64 {
    let (cx, cy) = cam.c;
    let rows = [[cx, -cy, 1.0, 0.0, 0.0, 0.0], [cy, cx, 0.0, 1.0, 0.0, 0.0]];
    let var: f64 = rows
        .iter()
        .map(|r| {
            (0..6)
                .map(|i| (0..6).map(|j| r[i] * cov[i][j] * r[j]).sum::<f64>())
                .sum::<f64>()
        })
        .sum();
    (var / 2.0).max(0.0).sqrt()
}

/// Solves `a x = b` by Gaussian elimination with partial pivoting; None when singular.
#[allow(clippy::needless_range_loop)] // a matrix's rows and columns read best as indices
fn solve_linear(mut a: [[f64; 6]; 6], mut b: Params) -> Option<Params> {
    for col in 0..6 {
        let piv = (col..6).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[piv][col].abs() < 1e-300 || !a[piv][col].is_finite() {
            return None;
        }
        a.swap(col, piv);
        b.swap(col, piv);
        for row in col + 1..6 {
            let m = a[row][col] / a[col][col];
            for k in col..6 {
                a[row][k] -= m * a[col][k];
            }
            b[row] -= m * b[col];
        }
    }
    let mut x = [0.0; 6];
    for row in (0..6).rev() {
        let s: f64 = (row + 1..6).map(|k| a[row][k] * x[k]).sum();
        x[row] = (b[row] - s) / a[row][row];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// The inverse of `a`, column by column; None when singular.
#[allow(clippy::needless_range_loop)]
fn invert(a: [[f64; 6]; 6]) -> Option<[[f64; 6]; 6]> {
    let mut inv = [[0.0; 6]; 6];
    for j in 0..6 {
        let e: Params = std::array::from_fn(|i| f64::from(u8::from(i == j)));
        let col = solve_linear(a, e)?;
        for i in 0..6 {
            inv[i][j] = col[i];
        }
    }
    Some(inv)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Matches of a camera `f` px of focal length, 1 window px per nadir photo px (its
    /// height is `f` window px), over the window pixel (300, 200), leaning `truth` while
    /// told `told`: `n` ground points seen through the true lean and turned to nadir by
    /// the told one, their window pixels off by up to `noise` px.
    fn matches(
        truth: Look,
        told: Look,
        n: usize,
        noise: f64,
    ) -> (Vector<Point2f>, Vector<Point2f>, (f64, f64)) {
        let (f, c) = (180.0, (128.0, 128.0));
        let tilted_from_nadir = super::super::plane_pose::inverse(&truth.derotation(f, c)).unwrap();
        let told_turn = told.derotation(f, c);
        let mut rng = crate::testutil::XorShift(17);
        let (mut src, mut dst) = (Vector::new(), Vector::new());
        for _ in 0..n {
            // A nadir pixel of the true camera, and where it is on the window.
            let (x, y) = (20.0 + 216.0 * rng.unit(), 20.0 + 216.0 * rng.unit());
            let (u, v) = (300.0 + x - c.0, 200.0 + y - c.1);
            let (tx, ty) = look::apply(&tilted_from_nadir, x, y).unwrap();
            let (sx, sy) = look::apply(&told_turn, tx, ty).unwrap();
            let (du, dv) = (
                noise * (2.0 * rng.unit() - 1.0),
                noise * (2.0 * rng.unit() - 1.0),
            );
            src.push(Point2f::new(sx as f32, sy as f32));
            dst.push(Point2f::new((u + du) as f32, (v + dv) as f32));
        }
        (src, dst, (f, c.0))
    }

    fn nadir_error(fit: &Fit, c: f64) -> f64 {
        let pose = super::super::plane_pose::plane_pose(&fit.h, 180.0, (c, c));
        let (x, y) = match (fit.homography, pose) {
            (true, Some(p)) => p.nadir,
            _ => fit.map(c, c),
        };
        (x - 300.0).hypot(y - 200.0)
    }

    /// Many sharp matches correct a told look a degree off on each axis: the nadir found to
    /// a fraction of a pixel where the similarity leaves it `f tan e` off.
    #[test]
    fn sharp_matches_correct_the_told_look() {
        let truth = Look::new("look", 6.0, -4.0).unwrap();
        let told = Look::new("look", 5.0, -3.0).unwrap();
        let (src, dst, (f, c)) = matches(truth, told, 300, 0.2);
        let sim = super::super::fit::fit(&src, &dst, true).unwrap().unwrap();
        let before = nadir_error(&sim, c);
        assert!(before > 3.5, "{before}");
        let t = 0.5f64.to_radians().tan();
        let fit = refine((f, (c, c)), &src, &dst, sim, t).unwrap();
        let after = nadir_error(&fit, c);
        assert!(fit.homography && after < 0.5, "{before} -> {after}");
        let [fw, rt] = fit.look_correction_deg.unwrap();
        assert!(
            (fw - 1.0).abs() < 0.2 && (rt + 1.0).abs() < 0.2,
            "{fw} {rt}"
        );
        // Its sigma covers what is left.
        assert!(fit.sigma_px.unwrap() * 3.0 > after);
    }

    /// Few noisy matches leave the lean to the told look's prior: the correction stays
    /// small, and the position's sigma holds what the look's error moves the nadir.
    #[test]
    fn noisy_matches_keep_the_prior() {
        let told = Look::new("look", 5.0, -3.0).unwrap();
        let (src, dst, (f, c)) = matches(told, told, 25, 1.5);
        let sim = super::super::fit::fit(&src, &dst, true).unwrap().unwrap();
        let t = 0.5f64.to_radians().tan();
        let fit = refine((f, (c, c)), &src, &dst, sim, t).unwrap();
        let [fw, rt] = fit.look_correction_deg.unwrap();
        assert!(fw.hypot(rt) < 0.75, "{fw} {rt}");
        // At the camera's height (f window px), half a degree moves the nadir 1.6 px.
        let sigma = fit.sigma_px.unwrap();
        assert!(sigma > 0.8 * f * t && sigma < 2.0 * f * t, "{sigma}");
        // A tighter prior gives a tighter position.
        let sim = super::super::fit::fit(&src, &dst, true).unwrap().unwrap();
        let tight = refine((f, (c, c)), &src, &dst, sim, 0.05f64.to_radians().tan()).unwrap();
        assert!(tight.sigma_px.unwrap() < 0.5 * sigma);
    }

    #[test]
    #[allow(clippy::needless_range_loop)]
    fn linear_systems_solve_and_invert() {
        let mut a = [[0.0; 6]; 6];
        for (i, row) in a.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = if i == j {
                    4.0 + i as f64
                } else {
                    1.0 / (1.0 + i as f64 + j as f64)
                };
            }
        }
        let x: Params = [1.0, -2.0, 3.0, 0.5, -0.25, 7.0];
        let b: Params = std::array::from_fn(|i| (0..6).map(|k| a[i][k] * x[k]).sum());
        let got = solve_linear(a, b).unwrap();
        assert!(got.iter().zip(x).all(|(g, w)| (g - w).abs() < 1e-9));
        let inv = invert(a).unwrap();
        for i in 0..6 {
            for j in 0..6 {
                let v: f64 = (0..6).map(|k| a[i][k] * inv[k][j]).sum();
                assert!((v - f64::from(u8::from(i == j))).abs() < 1e-9);
            }
        }
        assert!(solve_linear([[0.0; 6]; 6], x).is_none());
    }
}
