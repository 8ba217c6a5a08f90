//! Retrieval and positioning metrics, computed the way DenseUAV (and the University-1652 code
//! it builds on) computes them, plus metre-based variants.
//!
//! Every function takes one query's ranked gallery list (best first). A list element says
//! whether it is a hit (same class, or within a distance threshold) and where it is.
//!
//! - Recall@K: 1 if any of the first K is a hit, else 0 (averaged over queries: R@K).
//! - AP (University-1652 / DenseUAV): with `n_good` hits at 0-based ranks `r_0 < r_1 < ...`,
//!   `AP = sum_i (1/n_good) * (p_old_i + p_i) / 2`, `p_i = (i+1)/(r_i+1)`,
//!   `p_old_i = i/r_i` (1 when `r_i = 0`). A query without hits has AP 0.
//! - SDM@K (DenseUAV): `d_i` the Euclidean distance in degrees between the (lon, lat) of the
//!   query and of the i-th result, `SDM@K = sum_{i=1..K} (K-i+1) e^{-s d_i} /
//!   sum_{i=1..K} (K-i+1)`, `s = 5000`. When the list is shorter than K, the sums run over
//!   the results there are.
//! - SDM-m@K: the same with `d_i` the geodesic distance in metres and its own `s`.
//! - MA@K: over queries, the share whose top-1 position error is at most K metres.

mod backdrop;
pub mod calibration;
pub mod camera;
pub mod cut;
pub mod plot;
pub mod queries;
pub mod report;
pub mod run;

use crate::geo;

/// One ranked result of a query.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ranked {
    pub hit: bool,
    pub lat: f64,
    pub lon: f64,
}

/// Recall@K of one query: 1.0 if a hit is among the first `k`.
pub fn recall_at(list: &[Ranked], k: usize) -> f64 {
    if list.iter().take(k).any(|r| r.hit) {
        1.0
    } else {
        0.0
    }
}

/// Average precision of one query (University-1652 / DenseUAV form, see module docs).
pub fn average_precision(list: &[Ranked]) -> f64 {
    let good: Vec<usize> = list
        .iter()
        .enumerate()
        .filter(|(_, r)| r.hit)
        .map(|(i, _)| i)
        .collect();
    if good.is_empty() {
        return 0.0;
    }
    let n = good.len() as f64;
    good.iter()
        .enumerate()
        .map(|(i, &r)| {
            let p = (i + 1) as f64 / (r + 1) as f64;
            let p_old = if r == 0 { 1.0 } else { i as f64 / r as f64 };
            (p_old + p) / (2.0 * n)
        })
        .sum()
}

fn sdm_with(list: &[Ranked], k: usize, s: f64, dist: impl Fn(&Ranked) -> f64) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for (i, r) in list.iter().take(k).enumerate() {
        let w = (k - i) as f64; // K - i + 1 with i counted from 1
        num += w * (-s * dist(r)).exp();
        den += w;
    }
    if den == 0.0 {
        0.0
    } else {
        num / den
    }
}

/// DenseUAV's SDM@K for a query at (lat, lon), `s = 5000`, distances in degrees.
pub fn sdm_at(list: &[Ranked], lat: f64, lon: f64, k: usize) -> f64 {
    sdm_with(list, k, 5000.0, |r| {
        ((r.lon - lon).powi(2) + (r.lat - lat).powi(2)).sqrt()
    })
}

/// The metre variant SDM-m@K: geodesic distances in metres, scale `s` per metre.
pub fn sdm_m_at(list: &[Ranked], lat: f64, lon: f64, k: usize, s: f64) -> f64 {
    sdm_with(list, k, s, |r| geo::distance_m(lat, lon, r.lat, r.lon))
}

/// MA@K over queries: the share of top-1 errors (metres) at most `k_m`.
pub fn ma_at(top1_errors_m: &[f64], k_m: f64) -> f64 {
    if top1_errors_m.is_empty() {
        return 0.0;
    }
    top1_errors_m.iter().filter(|e| **e <= k_m).count() as f64 / top1_errors_m.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    fn r(hit: bool, lat: f64, lon: f64) -> Ranked {
        Ranked { hit, lat, lon }
    }

    #[test]
    fn recall_by_hand() {
        let l = [r(false, 0.0, 0.0), r(true, 0.0, 0.0), r(false, 0.0, 0.0)];
        assert_eq!(recall_at(&l, 1), 0.0);
        assert_eq!(recall_at(&l, 2), 1.0);
        assert_eq!(recall_at(&l, 100), 1.0, "K larger than the gallery");
        assert_eq!(recall_at(&[r(false, 0.0, 0.0)], 5), 0.0, "no hit");
        assert_eq!(recall_at(&[], 5), 0.0);
    }

    #[test]
    fn average_precision_by_hand() {
        // Hits at ranks 0 and 2 of 4: i=0: p=1, p_old=1 -> 1/2*(1+1)/2 = 0.5;
        // i=1, r=2: p=2/3, p_old=1/2 -> 1/2*(1/2+2/3)/2 = 7/24. AP = 19/24.
        let l = [
            r(true, 0.0, 0.0),
            r(false, 0.0, 0.0),
            r(true, 0.0, 0.0),
            r(false, 0.0, 0.0),
        ];
        assert!((average_precision(&l) - 19.0 / 24.0).abs() < 1e-12);
        // One hit at rank 3: p = 1/4, p_old = 0 -> AP = 1/8.
        let l = [
            r(false, 0.0, 0.0),
            r(false, 0.0, 0.0),
            r(false, 0.0, 0.0),
            r(true, 0.0, 0.0),
        ];
        assert!((average_precision(&l) - 0.125).abs() < 1e-12);
        assert_eq!(average_precision(&[r(false, 0.0, 0.0)]), 0.0);
        assert_eq!(average_precision(&[r(true, 0.0, 0.0)]), 1.0);
    }

    /// SDM written again from the paper's formula, sharing nothing with the implementation.
    fn sdm_reference(q: (f64, f64), results: &[(f64, f64)], k: usize) -> f64 {
        let mut top = 0.0;
        let mut bottom = 0.0;
        for i in 1..=k.min(results.len()) {
            let (lat, lon) = results[i - 1];
            let d = ((lon - q.1) * (lon - q.1) + (lat - q.0) * (lat - q.0)).sqrt();
            let weight = (k + 1 - i) as f64;
            top += weight * (-5000.0 * d).exp();
            bottom += weight;
        }
        top / bottom
    }

    #[test]
    fn sdm_matches_the_formula_and_a_reference() {
        // A perfect ranking scores 1; ties (equal positions) score the same.
        let q = (46.84, -91.99);
        let same = [r(true, q.0, q.1); 3];
        assert!((sdm_at(&same, q.0, q.1, 3) - 1.0).abs() < 1e-12);
        // By hand, K = 2: d1 = 0, d2 = 1e-4 deg -> (2*1 + 1*e^-0.5) / 3.
        let l = [r(true, q.0, q.1), r(false, q.0 + 1e-4, q.1)];
        let want = (2.0 + (-0.5f64).exp()) / 3.0;
        let got = sdm_at(&l, q.0, q.1, 2);
        assert!((got - want).abs() < 1e-9, "{got} vs {want}");
        // Against the reference on a pseudo-random ranking, K = 1, 3, 5, 10, and K > n.
        let mut rng = crate::testutil::XorShift(7);
        let mut next = || rng.unit();
        let pts: Vec<(f64, f64)> = (0..8)
            .map(|_| (q.0 + (next() - 0.5) * 1e-3, q.1 + (next() - 0.5) * 1e-3))
            .collect();
        let list: Vec<Ranked> = pts.iter().map(|&(a, b)| r(false, a, b)).collect();
        for k in [1, 3, 5, 10, 100] {
            let a = sdm_at(&list, q.0, q.1, k);
            let b = sdm_reference(q, &pts, k);
            assert!((a - b).abs() < 1e-12, "K={k}: {a} vs {b}");
        }
        assert_eq!(sdm_at(&[], q.0, q.1, 5), 0.0);
        // The metre variant: 11.1 m north with s = 0.1/m, K = 1 -> e^{-1.11...}.
        let m = sdm_m_at(&[r(false, q.0 + 1e-4, q.1)], q.0, q.1, 1, 0.1);
        let d = geo::distance_m(q.0, q.1, q.0 + 1e-4, q.1);
        assert!((m - (-0.1 * d).exp()).abs() < 1e-12);
    }

    #[test]
    fn ma_by_hand() {
        let e = [1.0, 4.0, 6.0, 12.0, 60.0];
        assert_eq!(ma_at(&e, 5.0), 0.4);
        assert_eq!(ma_at(&e, 10.0), 0.6);
        assert_eq!(ma_at(&e, 50.0), 0.8);
        assert_eq!(ma_at(&[], 5.0), 0.0);
    }
}
