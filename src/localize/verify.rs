//! Geometric verification of a retrieval candidate with patch descriptors: what survives
//! years of change between two images of one place is the layout (roads, field edges), so
//! the test is whether many patches of the query find their mutual nearest neighbour in the
//! candidate at positions one similarity transform explains.
//!
//! 1. Mutual nearest neighbours between the query's and the candidate's patch descriptors
//!    (int8 dot products), positions on the patch grid (x right, y down, centred).
//! 2. RANSAC over two-match samples: each pair of matches defines a similarity
//!    `p_c = s R(theta) p_q + t` (rotation about the centre allowed: a photo's heading is a
//!    guess); its inliers are the matches it maps within `tol` patches. Scales outside
//!    `scale` are refused. The best hypothesis is refined by least squares on its inliers.
//! 3. A contrario significance: a random match lands within `tol` of a predicted position
//!    with probability `p = pi tol^2 / g^2`; with `m` matches and `h = m (m - 1) / 2`
//!    hypotheses tried, the number of false alarms is `NFA = h * P[Binomial(m, p) >= k]`
//!    for `k` inliers. The fit counts as verified when `NFA < 1`, i.e. when that many
//!    inliers are not expected by chance even once among all hypotheses (Moisan and Stival's
//!    a contrario RANSAC). No threshold is tuned to a dataset.

use crate::embed::tokens::patch_xy;
use crate::geo;
use crate::store::embeddings::Patches;

/// Inlier tolerance, patches.
pub const TOLERANCE: f64 = 1.5;
/// Mutual matches kept (the most similar): beyond them the weakest add only noise.
const MAX_MATCHES: usize = 96;
/// Two matches define a hypothesis only when their query patches are this far apart
/// (closer ones fix rotation and scale badly).
const MIN_SEPARATION: f64 = 1.0;
/// Two-match samples tried at most (all of them when there are fewer).
const MAX_HYPOTHESES: usize = 600;
/// Least-squares refinements of the best hypothesis.
const REFINE_STEPS: usize = 3;

/// Options of one verification.
#[derive(Debug, Clone, Copy)]
pub struct VerifyOptions {
    /// Allowed scale (candidate patches per query patch).
    pub scale: (f64, f64),
    /// Allow any rotation (an unknown heading) or only small ones (within `max_angle_deg`).
    pub max_angle_deg: f64,
}

impl Default for VerifyOptions {
    /// A query square of the tile's ground width, any heading.
    fn default() -> Self {
        VerifyOptions {
            scale: (0.8, 1.25),
            max_angle_deg: 180.0,
        }
    }
}

impl VerifyOptions {
    /// A query of unknown footprint, any heading.
    pub fn unknown_scale() -> Self {
        VerifyOptions {
            scale: (0.5, 2.0),
            max_angle_deg: 180.0,
        }
    }
}

/// A similarity `p_c = s R(theta) p_q + t` on patch grids (image axes: x right, y down, so
/// a positive `theta` turns clockwise on screen).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Similarity {
    pub scale: f64,
    pub theta_deg: f64,
    pub tx: f64,
    pub ty: f64,
}

impl Similarity {
    pub fn map(&self, x: f64, y: f64) -> (f64, f64) {
        self.mapping()(x, y)
    }

    /// [`Similarity::map`] with the rotation's sine and cosine worked out once, for mapping
    /// many points (the same values).
    fn mapping(&self) -> impl Fn(f64, f64) -> (f64, f64) + '_ {
        let (s, c) = self.theta_deg.to_radians().sin_cos();
        move |x, y| {
            (
                self.scale * (c * x - s * y) + self.tx,
                self.scale * (s * x + c * y) + self.ty,
            )
        }
    }
}

/// The outcome of verifying one candidate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Verification {
    /// Mutual nearest-neighbour matches.
    pub matches: usize,
    /// Matches the best similarity explains.
    pub inliers: usize,
    /// log10 of the number of false alarms (< 0: verified).
    pub log_nfa: f64,
    pub fit: Similarity,
    /// RMS residual of the inliers, patches.
    pub rms: f64,
}

impl Verification {
    pub fn verified(&self) -> bool {
        self.log_nfa < 0.0
    }
}

/// A query's patch descriptors made ready for verifying many candidates (a shortlist):
/// converted to the matrix product's f32 values once, with which rows hold a descriptor.
pub struct Prepared<'a> {
    pub patches: &'a Patches,
    values: Vec<f32>,
    valid: Vec<bool>,
}

impl<'a> Prepared<'a> {
    pub fn new(q: &'a Patches) -> Prepared<'a> {
        Prepared {
            patches: q,
            values: as_f32(q),
            valid: q
                .data
                .chunks_exact(q.dim.max(1))
                .map(|a| a.iter().any(|v| *v != 0))
                .collect(),
        }
    }
}

/// Patch descriptors as f32 values, in their order (one patch's descriptor after another).
/// int8 descriptors as f32: |x y| <= 127^2 and d <= 1024 keep every sum below 2^24, so their
/// matrix product is exact (the same as integer dot products) in any order.
fn as_f32(p: &Patches) -> Vec<f32> {
    p.data.iter().map(|&v| f32::from(v)).collect()
}

/// Mutual nearest neighbours: (query index, candidate index) pairs, the [`MAX_MATCHES`]
/// most similar.
pub fn mutual_matches(q: &Prepared, c: &Patches) -> Vec<(usize, usize)> {
    let d = c.dim.max(1);
    let (nq, nc) = (q.valid.len(), c.data.len() / d);
    let cv = as_f32(c);
    // Rows of descriptors: the query's as a row-major nq x d matrix, the candidate's as a
    // column-major d x nc one (its transpose), both views of the values as stored.
    let qm = faer::MatRef::from_row_major_slice(&q.values, nq, d);
    let cm = faer::MatRef::from_column_major_slice(&cv, d, nc);
    let sim = qm * cm;
    let valid = &q.valid;
    let mut best_q = vec![(f32::NEG_INFINITY, 0usize); nq];
    let mut best_c = vec![(f32::NEG_INFINITY, 0usize); nc];
    for (j, bc) in best_c.iter_mut().enumerate() {
        let col = sim.col(j);
        for i in (0..nq).filter(|&i| valid[i]) {
            let s = col[i];
            if s > best_q[i].0 {
                best_q[i] = (s, j);
            }
            if s > bc.0 {
                *bc = (s, i);
            }
        }
    }
    let mut m: Vec<(f32, usize, usize)> = (0..nq)
        .filter(|&i| valid[i] && best_c[best_q[i].1].1 == i)
        .map(|i| (best_q[i].0, i, best_q[i].1))
        .collect();
    m.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    m.truncate(MAX_MATCHES);
    m.into_iter().map(|(_, i, j)| (i, j)).collect()
}

/// A match as (query position, candidate position) on the patch grids.
type PointPair = ((f64, f64), (f64, f64));

/// Whether `map` takes the match's query point within [`TOLERANCE`] of its candidate point.
fn fits(map: &impl Fn(f64, f64) -> (f64, f64), p: &PointPair) -> bool {
    let (x, y) = map(p.0 .0, p.0 .1);
    geo::within(x - p.1 .0, y - p.1 .1, TOLERANCE)
}

/// The similarity through two point pairs, if they are distinct.
fn from_two(a: PointPair, b: PointPair) -> Option<Similarity> {
    let (dq, dc) = (
        (b.0 .0 - a.0 .0, b.0 .1 - a.0 .1),
        (b.1 .0 - a.1 .0, b.1 .1 - a.1 .1),
    );
    let lq = dq.0.hypot(dq.1);
    if lq <= MIN_SEPARATION {
        return None;
    }
    let scale = dc.0.hypot(dc.1) / lq;
    let theta = dc.1.atan2(dc.0) - dq.1.atan2(dq.0);
    let mut s = Similarity {
        scale,
        theta_deg: theta.to_degrees(),
        tx: 0.0,
        ty: 0.0,
    };
    let (mx, my) = s.map(a.0 .0, a.0 .1);
    s.tx = a.1 .0 - mx;
    s.ty = a.1 .1 - my;
    Some(s)
}

/// Least-squares similarity (Umeyama, without reflection) through the pairs.
fn least_squares(pairs: &[PointPair]) -> Option<Similarity> {
    let n = pairs.len() as f64;
    if pairs.len() < 2 {
        return None;
    }
    let (mut mq, mut mc) = ((0.0, 0.0), (0.0, 0.0));
    for (q, c) in pairs {
        mq = (mq.0 + q.0 / n, mq.1 + q.1 / n);
        mc = (mc.0 + c.0 / n, mc.1 + c.1 / n);
    }
    // a = sum(q'.c'), b = sum(q' x c'), var = sum |q'|^2.
    let (mut a, mut b, mut var) = (0.0, 0.0, 0.0);
    for (q, c) in pairs {
        let (qx, qy, cx, cy) = (q.0 - mq.0, q.1 - mq.1, c.0 - mc.0, c.1 - mc.1);
        a += qx * cx + qy * cy;
        b += qx * cy - qy * cx;
        var += qx * qx + qy * qy;
    }
    if var < 1e-12 {
        return None;
    }
    let mut s = Similarity {
        scale: a.hypot(b) / var,
        theta_deg: b.atan2(a).to_degrees(),
        tx: 0.0,
        ty: 0.0,
    };
    let (mx, my) = s.map(mq.0, mq.1);
    s.tx = mc.0 - mx;
    s.ty = mc.1 - my;
    Some(s)
}

/// log10 of the number of false alarms of a fit from two-match samples: `samples`
/// hypotheses tried, `k` of `m` matches its inliers (the two that made it among them), each
/// other match an inlier by chance with probability `p`.
pub fn log_nfa(samples: usize, m: usize, k: usize, p: f64) -> f64 {
    log_nfa_of(2, samples, m, k, p)
}

/// [`log_nfa`] of a model fitted to samples of `size` matches (a camera's pose: 3).
pub fn log_nfa_of(size: usize, samples: usize, m: usize, k: usize, p: f64) -> f64 {
    (samples.max(1) as f64).log10()
        + log10_binomial_tail(m.saturating_sub(size), k.saturating_sub(size), p)
}

/// log10 of the binomial tail `P[X >= k]` for `X ~ Binomial(m, p)`.
pub fn log10_binomial_tail(m: usize, k: usize, p: f64) -> f64 {
    if k == 0 {
        return 0.0;
    }
    if k > m {
        return f64::NEG_INFINITY;
    }
    let ln_choose =
        |n: usize, r: usize| -> f64 { (1..=r).map(|i| ((n - r + i) as f64 / i as f64).ln()).sum() };
    let terms: Vec<f64> = (k..=m)
        .map(|i| ln_choose(m, i) + i as f64 * p.ln() + (m - i) as f64 * (1.0 - p).ln())
        .collect();
    let top = terms.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    (top + terms.iter().map(|t| (t - top).exp()).sum::<f64>().ln()) / std::f64::consts::LN_10
}

fn angle_ok(theta: f64, max: f64) -> bool {
    let a = (theta + 180.0).rem_euclid(360.0) - 180.0;
    a.abs() <= max
}

/// Verifies candidate `c` against query `q` (see the module docs); None when there are too
/// few matches to fit anything.
pub fn verify(q: &Prepared, c: &Patches, o: &VerifyOptions) -> Option<Verification> {
    if q.patches.dim != c.dim || c.dim == 0 {
        return None;
    }
    let matches = mutual_matches(q, c);
    let m = matches.len();
    if m < 3 {
        return None;
    }
    let (pq, pc) = (patch_xy(q.patches.grid), patch_xy(c.grid));
    let pts: Vec<PointPair> = matches
        .iter()
        .map(|&(i, j)| {
            (
                (f64::from(pq[i].0), f64::from(pq[i].1)),
                (f64::from(pc[j].0), f64::from(pc[j].1)),
            )
        })
        .collect();
    let plausible = |s: &Similarity| {
        (o.scale.0..=o.scale.1).contains(&s.scale) && angle_ok(s.theta_deg, o.max_angle_deg)
    };
    let count = |s: &Similarity| {
        let map = s.mapping();
        pts.iter().filter(|p| fits(&map, p)).count()
    };
    let inliers = |s: &Similarity| -> Vec<usize> {
        let map = s.mapping();
        (0..m).filter(|&i| fits(&map, &pts[i])).collect()
    };
    let all_pairs = m * (m - 1) / 2;
    let step = (all_pairs / MAX_HYPOTHESES).max(1);
    // Hypotheses are ranked by their inlier count; the inliers of the best alone are listed.
    let mut best: Option<(usize, Similarity)> = None;
    for h in (0..all_pairs).step_by(step) {
        let (a, b) = pair_of(h, m);
        let Some(s) = from_two(pts[a], pts[b]).filter(|s| plausible(s)) else {
            continue;
        };
        let k = count(&s);
        if best.is_none_or(|(bk, _)| k > bk) {
            best = Some((k, s));
        }
    }
    let mut fit = best?.1;
    let mut inl = inliers(&fit);
    for _ in 0..REFINE_STEPS {
        let chosen: Vec<_> = inl.iter().map(|&i| pts[i]).collect();
        match least_squares(&chosen).filter(|s| plausible(s)) {
            Some(s) => {
                let next = inliers(&s);
                if next.len() < inl.len() {
                    break;
                }
                fit = s;
                inl = next;
            }
            None => break,
        }
    }
    let map = fit.mapping();
    let rms = (inl
        .iter()
        .map(|&i| {
            let (x, y) = map(pts[i].0 .0, pts[i].0 .1);
            (x - pts[i].1 .0).powi(2) + (y - pts[i].1 .1).powi(2)
        })
        .sum::<f64>()
        / inl.len().max(1) as f64)
        .sqrt();
    let g = c.grid as f64;
    let p = (std::f64::consts::PI * TOLERANCE * TOLERANCE / (g * g)).min(1.0);
    let log_nfa = log_nfa(all_pairs, m, inl.len(), p);
    Some(Verification {
        matches: m,
        inliers: inl.len(),
        log_nfa,
        fit,
        rms,
    })
}

/// The `h`-th unordered pair of `0..m`, row by row: (0,1), (0,2), ... (1,2), ...
fn pair_of(h: usize, m: usize) -> (usize, usize) {
    let mut a = 0;
    let mut left = h;
    while left >= m - 1 - a {
        left -= m - 1 - a;
        a += 1;
    }
    (a, a + 1 + left)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Random unit descriptors on a g x g grid.
    fn grid(g: usize, dim: usize, seed: u64) -> Patches {
        let mut r = crate::testutil::XorShift(seed);
        let mut data = Vec::with_capacity(g * g * dim);
        for _ in 0..g * g {
            let mut v: Vec<f32> = (0..dim)
                .map(|_| (r.next_u64() >> 40) as f32 / (1u64 << 24) as f32 - 0.5)
                .collect();
            crate::embed::tokens::normalise(&mut v);
            data.extend(v.iter().map(|x| (x * 127.0).round() as i8));
        }
        Patches { grid: g, dim, data }
    }

    /// The candidate's descriptors rearranged as the grid turned by 90 degrees clockwise
    /// (query patch (x, y) holds the candidate's patch at R(90)(x, y) = (-y, x)).
    fn turned(c: &Patches) -> Patches {
        let g = c.grid;
        let mut data = vec![0i8; c.data.len()];
        for qy in 0..g {
            for qx in 0..g {
                // centred coords
                let (x, y) = (
                    qx as i64 * 2 - (g as i64 - 1),
                    qy as i64 * 2 - (g as i64 - 1),
                );
                let (cx, cy) = (-y, x);
                let (ci, cj) = (
                    ((cx + g as i64 - 1) / 2) as usize,
                    ((cy + g as i64 - 1) / 2) as usize,
                );
                let (src, dst) = (cj * g + ci, qy * g + qx);
                data[dst * c.dim..(dst + 1) * c.dim]
                    .copy_from_slice(&c.data[src * c.dim..(src + 1) * c.dim]);
            }
        }
        Patches { data, ..c.clone() }
    }

    #[test]
    fn pairs_enumerate_all() {
        let m = 5;
        let all: Vec<_> = (0..m * (m - 1) / 2).map(|h| pair_of(h, m)).collect();
        assert_eq!(all.len(), 10);
        assert_eq!(all[0], (0, 1));
        assert_eq!(all[4], (1, 2));
        assert_eq!(all[9], (3, 4));
    }

    #[test]
    fn a_turned_copy_is_verified_with_its_rotation() {
        let c = grid(16, 32, 5);
        let q = turned(&c);
        let v = verify(&Prepared::new(&q), &c, &VerifyOptions::default()).unwrap();
        assert_eq!(v.matches, MAX_MATCHES);
        assert_eq!(v.inliers, MAX_MATCHES);
        assert!(v.verified());
        assert!(
            (v.fit.theta_deg.rem_euclid(360.0) - 90.0).abs() < 1e-6,
            "{:?}",
            v.fit
        );
        assert!((v.fit.scale - 1.0).abs() < 1e-9 && v.fit.tx.abs() < 1e-9);
        // Only small rotations allowed: no fit.
        let small = VerifyOptions {
            max_angle_deg: 20.0,
            ..Default::default()
        };
        assert!(verify(&Prepared::new(&q), &c, &small).is_none_or(|v| !v.verified()));
    }

    #[test]
    fn unrelated_images_are_not_verified() {
        let (q, c) = (grid(16, 32, 1), grid(16, 32, 2));
        let v = verify(&Prepared::new(&q), &c, &VerifyOptions::default());
        assert!(v.is_none_or(|v| !v.verified()), "{v:?}");
    }

    #[test]
    fn binomial_tail_by_hand() {
        // P[X >= 1], X ~ B(2, 0.5) = 3/4; P[X >= 2] = 1/4.
        assert!((10f64.powf(log10_binomial_tail(2, 1, 0.5)) - 0.75).abs() < 1e-12);
        assert!((10f64.powf(log10_binomial_tail(2, 2, 0.5)) - 0.25).abs() < 1e-12);
        assert_eq!(log10_binomial_tail(3, 0, 0.1), 0.0);
        assert_eq!(log10_binomial_tail(3, 4, 0.1), f64::NEG_INFINITY);
    }
}
