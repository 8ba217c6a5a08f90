//! Test galleries for the index's unit tests, and the naive reference they are held to.

use super::{Filter, Hit, Region, TileMeta, VectorIndex};
use crate::geo;

/// Deterministic pseudo-random vectors (xorshift) with components k/16, k in -8..=8:
/// every dot product is exact in f32 whatever the summation order, so equal scores are
/// true ties (and there are many), and fast and naive must agree id for id.
pub(super) fn random_index(n: usize, dim: usize, seed: u64) -> VectorIndex {
    let mut r = crate::testutil::XorShift(seed);
    let mut next = || r.unit();
    let mut idx = VectorIndex::new("t", dim);
    for i in 0..n {
        let v: Vec<f32> = (0..dim)
            .map(|_| ((next() * 17.0).floor() - 8.0) as f32 / 16.0)
            .collect();
        let (lat, lon) = (46.0 + next() * 0.01, -92.0 + next() * 0.01);
        // Ids with gaps, ascending, as in a gallery.
        let t = TileMeta {
            id: i as i64 * 2 + 5,
            lat,
            lon,
            epoch: if i % 3 == 0 { "2020" } else { "2022" },
            scale: [0.75, 1.0, 1.25][i % 3],
        };
        idx.push(t, &v);
    }
    idx
}

/// Deterministic pseudo-random f32 in [-0.5, 0.5) (xorshift).
pub(super) fn centred(seed: u64) -> impl FnMut() -> f32 {
    let mut r = crate::testutil::XorShift(seed);
    move || (r.next_u64() >> 11) as f32 / (1u64 << 53) as f32 - 0.5
}

/// Unit vectors that are all alike (a common part plus noise): scores crowd near the
/// top and are not exact in f32, so only the same summation gives the same bits.
pub(super) fn alike_index(n: usize, dim: usize, seed: u64) -> VectorIndex {
    let mut idx = VectorIndex::new("t", dim);
    let mut next = centred(seed);
    let common: Vec<f32> = (0..dim).map(|_| next()).collect();
    for i in 0..n {
        let mut v: Vec<f32> = common.iter().map(|c| c + 0.5 * next()).collect();
        crate::embed::normalise(&mut v);
        let t = TileMeta {
            id: i as i64 + 1,
            lat: 46.0 + (i % 97) as f64 * 1e-4,
            lon: -92.0,
            epoch: "e",
            scale: 1.0,
        };
        idx.push(t, &v);
    }
    idx
}

/// The reference: score every kept row with a plain loop, sort everything.
pub(super) fn naive(idx: &VectorIndex, q: &[f32], k: usize, f: &Filter) -> Vec<(i64, f32)> {
    let mut all: Vec<(i64, f32)> = (0..idx.len())
        .filter(|&r| {
            let t = idx.hit(r);
            (f.epochs.is_empty() || f.epochs.iter().any(|e| e == t.epoch))
                && (f.scales.is_empty() || f.scales.contains(&t.scale))
                && match f.region {
                    None => true,
                    Some(Region::Circle { lat, lon, radius_m }) => {
                        geo::distance_m(lat, lon, t.lat, t.lon) <= radius_m
                    }
                    Some(Region::Box(b)) => b.contains(t.lat, t.lon),
                }
        })
        .map(|r| {
            let v = idx.vector(r);
            let s: f32 = v.iter().zip(q).map(|(a, b)| a * b).sum();
            (idx.hit(r).id, s)
        })
        .collect();
    all.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    all.truncate(k);
    all
}

pub(super) fn same(fast: &[Hit], slow: &[(i64, f32)]) {
    assert_eq!(fast.len(), slow.len());
    for (h, (id, s)) in fast.iter().zip(slow) {
        assert_eq!(h.id, *id);
        assert!((h.score - s).abs() < 1e-5);
    }
}

/// Unit vectors that vary along a few directions, as embeddings of one kind of imagery
/// do: a common part, `rank` strong directions with decaying weights, and small noise
/// in every dimension (which still orders near neighbours).
pub(super) fn low_rank_index(n: usize, dim: usize, rank: usize, seed: u64) -> VectorIndex {
    let mut next = centred(seed);
    let common: Vec<f32> = (0..dim).map(|_| next()).collect();
    let dirs: Vec<Vec<f32>> = (0..rank)
        .map(|_| (0..dim).map(|_| next()).collect())
        .collect();
    let mut idx = VectorIndex::new("t", dim);
    for i in 0..n {
        let mut v: Vec<f32> = common.iter().map(|c| c + 0.03 * next()).collect();
        for (j, d) in dirs.iter().enumerate() {
            let a = next() * 1.5 / (j + 1) as f32;
            v.iter_mut().zip(d).for_each(|(x, y)| *x += a * y);
        }
        crate::embed::normalise(&mut v);
        let t = TileMeta {
            id: i as i64 + 1,
            lat: 46.0 + (i % 101) as f64 * 1e-4,
            lon: -92.0,
            epoch: if i % 4 == 0 { "2020" } else { "2022" },
            scale: 1.0,
        };
        idx.push(t, &v);
    }
    idx
}
