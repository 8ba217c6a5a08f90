//! Fusion: ranked hits -> one position with a 1-sigma uncertainty.
//!
//! Each of the first `k` hits votes for its tile centre with weight `exp((s - s_top) / tau)`.
//! The position is the weighted mean of the votes within `r = clamp(2 * spacing, 6 m, tile
//! width)` of the densest vote (Gaussian kernel density, bandwidth `r / 2`). Per-axis
//! variance: the inliers' weighted spread, plus the grid's quantisation `spacing^2 / 12`,
//! plus, for the best-scoring hit among all `hits` that lies more than `2r` from the
//! position (a rival place), `exp(-lead / tau) * d^2 / 2`, where `lead` is how much the
//! top score beats it and `d` its distance: a near tie with a distant place is an
//! uncertain fix.

use crate::geo;
use crate::index::{Hit, VectorIndex};

/// The vote cluster's radius in grid spacings: neighbouring cells of one place agree.
const CLUSTER_SPACINGS: f64 = 2.0;
/// Smallest cluster radius, metres: below it GPS-level scatter splits one place.
const MIN_CLUSTER_M: f64 = 6.0;
/// A rival place lies beyond this many cluster radii from the fix.
const RIVAL_RADII: f64 = 2.0;

/// A fused position.
#[derive(Debug, Clone, Copy)]
pub struct Fused {
    pub lat: f64,
    pub lon: f64,
    /// 1-sigma per axis, metres.
    pub sigma_m: f64,
    /// Votes that agreed with the chosen position.
    pub inliers: usize,
}

/// A vote in local metres around the top-1 centre: (east, north, weight).
type Vote = (f64, f64, f64);

fn d2(a: (f64, f64), x: f64, y: f64) -> f64 {
    (a.0 - x).powi(2) + (a.1 - y).powi(2)
}

/// The vote with the highest kernel density (bandwidth `r / 2`).
fn densest(votes: &[Vote], r: f64) -> (f64, f64) {
    let bw2 = 2.0 * (r / 2.0).powi(2);
    let density: Vec<f64> = votes
        .iter()
        .map(|a| {
            votes
                .iter()
                .map(|b| b.2 * (-d2((b.0, b.1), a.0, a.1) / bw2).exp())
                .sum()
        })
        .collect();
    let best = (0..votes.len())
        .max_by(|&a, &b| density[a].total_cmp(&density[b]))
        .expect("at least one vote");
    (votes[best].0, votes[best].1)
}

/// Fuses ranked hits into one position (see the module docs). `hits` must not be empty.
pub fn fuse(
    index: &VectorIndex,
    hits: &[Hit],
    k: usize,
    tile_width_m: f64,
    spacing_m: f64,
    tau: f32,
) -> Fused {
    let t0 = index.hit(hits[0].row);
    let (lat0, lon0) = (t0.lat, t0.lon);
    let (my, mx) = (geo::metres_per_deg_lat(lat0), geo::metres_per_deg_lon(lat0));
    let top = hits[0].score;
    let local = |h: &Hit| {
        let t = index.hit(h.row);
        ((t.lon - lon0) * mx, (t.lat - lat0) * my)
    };
    let votes: Vec<Vote> = hits
        .iter()
        .take(k)
        .map(|h| {
            let (x, y) = local(h);
            (x, y, f64::from(((h.score - top) / tau).exp()))
        })
        .collect();
    let r = (CLUSTER_SPACINGS * spacing_m)
        .max(MIN_CLUSTER_M)
        .min(tile_width_m.max(MIN_CLUSTER_M));
    let (bx, by) = densest(&votes, r);
    let inl: Vec<&Vote> = votes
        .iter()
        .filter(|v| d2((v.0, v.1), bx, by) <= r * r)
        .collect();
    let sw: f64 = inl.iter().map(|v| v.2).sum();
    let cx = inl.iter().map(|v| v.0 * v.2).sum::<f64>() / sw;
    let cy = inl.iter().map(|v| v.1 * v.2).sum::<f64>() / sw;
    let spread = inl
        .iter()
        .map(|v| v.2 * d2((v.0, v.1), cx, cy))
        .sum::<f64>()
        / sw
        / 2.0;
    let quant = spacing_m * spacing_m / 12.0;
    let rival = RIVAL_RADII * r;
    let ambiguity = hits
        .iter()
        .map(|h| (h, local(h)))
        .find(|(_, p)| d2(*p, cx, cy) > rival * rival)
        .map(|(h, p)| f64::from((-(top - h.score).max(0.0) / tau).exp()) * d2(p, cx, cy) / 2.0)
        .unwrap_or(0.0);
    Fused {
        lat: lat0 + cy / my,
        lon: lon0 + cx / mx,
        sigma_m: (spread + quant + ambiguity).sqrt(),
        inliers: inl.len(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::index::TileMeta;

    const LAT0: f64 = 46.0;
    const LON0: f64 = -92.0;

    /// An index of tiles at (east, north) metres from (LAT0, LON0), in the given order, and
    /// hits over them with the given scores (row order = rank).
    fn setup(places: &[(f64, f64, f32)]) -> (VectorIndex, Vec<Hit>) {
        let (my, mx) = (geo::metres_per_deg_lat(LAT0), geo::metres_per_deg_lon(LAT0));
        let mut idx = VectorIndex::new("t", 2);
        let mut hits = Vec::new();
        for (i, &(e, n, s)) in places.iter().enumerate() {
            let t = TileMeta {
                id: i as i64 + 1,
                lat: LAT0 + n / my,
                lon: LON0 + e / mx,
                epoch: "e",
                scale: 1.0,
            };
            idx.push(t, &[1.0, 0.0]);
            hits.push(Hit {
                row: i,
                id: t.id,
                score: s,
            });
        }
        (idx, hits)
    }

    fn local(f: &Fused) -> (f64, f64) {
        (
            (f.lon - LON0) * geo::metres_per_deg_lon(LAT0),
            (f.lat - LAT0) * geo::metres_per_deg_lat(LAT0),
        )
    }

    /// Equal scores on a cluster: the position is the cluster's mean; sigma holds the
    /// spread and the grid's quantisation, nothing else.
    #[test]
    fn equal_votes_give_the_cluster_mean() {
        let (idx, hits) = setup(&[(0.0, 0.0, 0.9), (10.0, 0.0, 0.9), (0.0, 10.0, 0.9)]);
        let f = fuse(&idx, &hits, 3, 30.0, 10.0, 0.01);
        let (x, y) = local(&f);
        assert!((x - 10.0 / 3.0).abs() < 1e-6 && (y - 10.0 / 3.0).abs() < 1e-6);
        assert_eq!(f.inliers, 3);
        // Weighted spread: mean squared distance to the centre / 2, plus 10^2 / 12.
        let c: f64 = 10.0 / 3.0;
        let spread: f64 = (2.0 * c * c + 2.0 * ((10.0 - c).powi(2) + c * c)) / 3.0 / 2.0;
        assert!((f.sigma_m - (spread + 100.0 / 12.0).sqrt()).abs() < 1e-6);
    }

    /// A far vote with a low score is outside the cluster and barely adds ambiguity; the
    /// densest cluster wins even when its best member is not the top hit.
    #[test]
    fn the_densest_cluster_wins_and_outliers_are_left_out() {
        let (idx, hits) = setup(&[
            (500.0, 0.0, 0.90),
            (0.0, 0.0, 0.899),
            (3.0, 0.0, 0.899),
            (0.0, 3.0, 0.899),
        ]);
        let f = fuse(&idx, &hits, 4, 30.0, 5.0, 0.01);
        let (x, y) = local(&f);
        assert!((x - 1.0).abs() < 1e-3 && (y - 1.0).abs() < 1e-3, "{x},{y}");
        assert_eq!(f.inliers, 3);
        // The top hit is a rival 499 m away scoring higher: a huge sigma.
        assert!(f.sigma_m > 300.0, "{}", f.sigma_m);
    }

    /// A rival place far away raises sigma by exp(-lead/tau) * d^2 / 2.
    #[test]
    fn a_near_tie_far_away_is_uncertain() {
        let lone = setup(&[(0.0, 0.0, 0.9)]);
        let base = fuse(&lone.0, &lone.1, 1, 30.0, 5.0, 0.01).sigma_m;
        assert!((base - (25.0f64 / 12.0).sqrt()).abs() < 1e-9);
        let (idx, hits) = setup(&[(0.0, 0.0, 0.9), (200.0, 0.0, 0.89)]);
        // k = 1: the rival does not vote, but it is seen as an ambiguity.
        let f = fuse(&idx, &hits, 1, 30.0, 5.0, 0.01);
        let want = (25.0 / 12.0 + (-1.0f64).exp() * 200.0f64.powi(2) / 2.0).sqrt();
        assert!((f.sigma_m - want).abs() < 1e-3, "{} vs {want}", f.sigma_m);
        let (x, _) = local(&f);
        assert!(x.abs() < 1e-6, "the fix stays on the top hit");
    }
}
