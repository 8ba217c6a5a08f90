//! Re-ranking of the retrieval shortlist by geometric verification ([`super::verify`]) for
//! models that keep patch descriptors (`skyfix adapt`).
//!
//! The shortlist is the `shortlist` best tiles over every heading tried (each tile with the
//! heading that scored it best). Each candidate's stored patch descriptors are matched
//! against that heading's query patches; verified candidates (a fit beyond chance) move to
//! the front, most inliers first, the others keep their retrieval order, and the rest of the
//! ranking follows. The best verified fit also gives a position: the query centre mapped
//! into the candidate tile (`east = tx * p`, `north = -ty * p` with `p` the tile's ground
//! width per patch), and a heading: the tried heading plus the fit's rotation (clockwise).
//! Its 1-sigma per axis is `p * sqrt(rms^2 / inliers + 1/12)`: the fit's standard error plus
//! the quantisation of a patch.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;

use super::verify::{verify, Prepared, Verification, VerifyOptions};
use crate::embed::Patches;
use crate::error::Result;
use crate::geo;
use crate::index::{Hit, VectorIndex};
use crate::store::Store;

/// Options of the re-ranking.
#[derive(Debug, Clone)]
pub struct RerankOptions {
    pub enabled: bool,
    /// Candidates verified.
    pub shortlist: usize,
}

impl Default for RerankOptions {
    fn default() -> Self {
        RerankOptions {
            enabled: true,
            shortlist: 100,
        }
    }
}

/// A candidate with the heading (variant) that scored it best.
#[derive(Debug, Clone, Copy)]
pub struct Candidate {
    pub hit: Hit,
    pub variant: usize,
}

/// The best verified candidate, as a position.
#[derive(Debug, Clone, Serialize)]
pub struct Verified {
    pub tile_id: i64,
    pub lat: f64,
    pub lon: f64,
    /// 1-sigma per axis, metres.
    pub sigma_m: f64,
    /// The fit's own 1-sigma per axis, metres (`sigma_m` before an unaccepted fit's is
    /// widened to span the rival place).
    pub fit_sigma_m: f64,
    pub heading_deg: f64,
    pub inliers: usize,
    pub matches: usize,
    /// log10 of the number of false alarms of the fit (< 0).
    pub log_nfa: f64,
    /// Candidate patches per query patch.
    pub scale: f64,
    /// Ground width of a patch of the candidate tile, metres.
    pub patch_m: f64,
}

/// What the re-ranking did (in every fix of a model with patches).
#[derive(Debug, Clone, Serialize)]
pub struct RerankSummary {
    /// Candidates verified.
    pub candidates: usize,
    /// Of them, verified beyond chance.
    pub verified: usize,
    /// Inliers of the first candidate after re-ranking (accepted or not).
    pub top_inliers: usize,
    /// Most inliers among the candidates that do not overlap the first (a rival place).
    pub rival_inliers: usize,
    pub ms: f64,
    /// The position the first candidate's fit gives, accepted or not (when not, its sigma
    /// also spans the distance to the rival place).
    pub top: Option<Verified>,
    /// The same when accepted: beyond chance and distinct from every rival place.
    pub best: Option<Verified>,
    /// The position the rival place's fit gives (the best candidate that does not overlap
    /// the first), when it has one.
    pub rival: Option<Verified>,
}

/// The shortlist: the best `n` distinct tiles over all variants' rankings.
pub fn shortlist(runs: &[Vec<Hit>], n: usize) -> Vec<Candidate> {
    let mut best: HashMap<i64, Candidate> = HashMap::new();
    for (v, hits) in runs.iter().enumerate() {
        for h in hits.iter().take(n) {
            let e = best.entry(h.id).or_insert(Candidate {
                hit: *h,
                variant: v,
            });
            if h.score > e.hit.score {
                *e = Candidate {
                    hit: *h,
                    variant: v,
                };
            }
        }
    }
    let mut v: Vec<Candidate> = best.into_values().collect();
    v.sort_by(|a, b| {
        b.hit
            .score
            .total_cmp(&a.hit.score)
            .then(a.hit.id.cmp(&b.hit.id))
    });
    v.truncate(n);
    v
}

/// Bytes of patch descriptors a [`PatchCache`] keeps: about 1,300 tiles of DINOv2-S
/// (16 x 16 x 384 bytes each), the shortlists of a dozen queries. A `track`, `serve` or an
/// eval meets the same tiles again from one photo to the next, and a long one meets many.
pub const PATCH_CACHE_BYTES: usize = 128 << 20;

/// What an entry without descriptors (a tile stored without patches) counts for.
const NO_PATCHES_BYTES: usize = 64;

/// Stored patch descriptors, read from the gallery once while they are among the most
/// recently used ([`PATCH_CACHE_BYTES`] of them). Shared, not copied, with each query.
pub struct PatchCache {
    model: String,
    store: Store,
    recent: Recent<Option<Arc<Patches>>>,
}

impl PatchCache {
    pub fn new(store: Store, model: &str) -> PatchCache {
        PatchCache {
            model: model.to_string(),
            store,
            recent: Recent::new(PATCH_CACHE_BYTES),
        }
    }

    /// The patches of tile `id`, if stored.
    pub fn get(&mut self, id: i64) -> Result<Option<Arc<Patches>>> {
        let (store, model) = (&self.store, self.model.as_str());
        self.recent.get_or_load(id, || {
            let p = store.patches(model, id)?.map(Arc::new);
            let bytes = p.as_ref().map_or(NO_PATCHES_BYTES, |p| p.data.len());
            Ok((p, bytes))
        })
    }
}

/// Values by tile id, the least recently used dropped once they weigh more than a budget.
struct Recent<V> {
    /// Value, its last use (a tick of `clock`) and its weight in bytes.
    map: HashMap<i64, (V, u64, usize)>,
    clock: u64,
    bytes: usize,
    budget: usize,
}

impl<V: Clone> Recent<V> {
    fn new(budget: usize) -> Recent<V> {
        Recent {
            map: HashMap::new(),
            clock: 0,
            bytes: 0,
            budget,
        }
    }

    /// The value of `id`, loaded (with its weight) when not held.
    fn get_or_load(&mut self, id: i64, load: impl FnOnce() -> Result<(V, usize)>) -> Result<V> {
        self.clock += 1;
        if let Some(e) = self.map.get_mut(&id) {
            e.1 = self.clock;
            return Ok(e.0.clone());
        }
        let (v, bytes) = load()?;
        self.map.insert(id, (v.clone(), self.clock, bytes));
        self.bytes += bytes;
        if self.bytes > self.budget {
            self.shrink();
        }
        Ok(v)
    }

    /// Drops the least recently used values down to three quarters of the budget, so that
    /// a sort of the entries happens once per quarter budget loaded, not on every load.
    fn shrink(&mut self) {
        let mut by_use: Vec<(u64, i64, usize)> =
            self.map.iter().map(|(id, e)| (e.1, *id, e.2)).collect();
        by_use.sort_unstable();
        let keep = self.budget / 4 * 3;
        for (_, id, bytes) in by_use {
            if self.bytes <= keep {
                break;
            }
            self.map.remove(&id);
            self.bytes -= bytes;
        }
    }
}

/// The outcome of re-ranking: the new order and what was verified.
pub struct Reranked {
    /// Candidates in their new order (verified first).
    pub order: Vec<Candidate>,
    pub summary: RerankSummary,
}

/// The first candidate's inliers must exceed the best rival place's by this factor for its
/// fit to be accepted (a distinctiveness test in the manner of Lowe's ratio test: a street
/// grid or a field pattern repeats, and a fit that another place matches almost as well
/// says little about which place it is).
pub const RIVAL_RATIO: f64 = 1.5;

/// Verifies the shortlist against the query patches of each variant and re-orders it by
/// inliers (ties keep the retrieval order). The first candidate's fit is accepted as a
/// position when it is beyond chance (NFA < 1) and distinct: [`RIVAL_RATIO`] times the
/// inliers of the best candidate that does not overlap it. (Long: verification, ordering
/// and acceptance share the per-candidate fits; split, each step would take them all.)
pub fn rerank(
    cands: Vec<Candidate>,
    query: &[Option<Patches>],
    headings: &[f64],
    cache: &mut PatchCache,
    index: &VectorIndex,
    width_m: &dyn Fn(f64) -> f64,
    opts: &VerifyOptions,
) -> Result<Reranked> {
    let t0 = Instant::now();
    // Read every candidate's patches first (one connection), then verify in parallel.
    let stored: Vec<Option<Arc<Patches>>> = cands
        .iter()
        .map(|c| cache.get(c.hit.id))
        .collect::<Result<_>>()?;
    // Each variant's query patches made ready once, for all its candidates.
    let prepared: Vec<Option<Prepared>> = query
        .iter()
        .map(|q| q.as_ref().map(Prepared::new))
        .collect();
    let mut checked: Vec<(Candidate, Option<Verification>)> = cands
        .into_par_iter()
        .zip(stored.into_par_iter())
        .map(|(c, p)| {
            let v = match (&prepared[c.variant], p) {
                (Some(q), Some(p)) => verify(q, &p, opts),
                _ => None,
            };
            (c, v)
        })
        .collect();
    let n = checked.len();
    // Stable: equal inlier counts keep the retrieval order.
    checked.sort_by(|a, b| {
        let key = |x: &(Candidate, Option<Verification>)| x.1.map_or(0, |v| v.inliers);
        key(b).cmp(&key(a))
    });
    let verified = checked
        .iter()
        .filter(|c| c.1.as_ref().is_some_and(Verification::verified))
        .count();
    nearest_first(&mut checked, query, headings, index, width_m);
    let fitted = |x: &(Candidate, Option<Verification>)| {
        let (c, v) = x;
        let grid = query[c.variant].as_ref().map_or(1, |q| q.grid);
        let w = width_m(index.hit(c.hit.row).scale);
        v.map(|v| position(c, &v, headings[c.variant], index, w, grid))
    };
    let top = checked.first().and_then(fitted);
    let inliers = |x: &(Candidate, Option<Verification>)| x.1.map_or(0, |v| v.inliers);
    let top_inliers = checked.first().map_or(0, inliers);
    // The best candidate that does not overlap the first: a rival place.
    let rival = checked.first().and_then(|first| {
        let t = index.hit(first.0.hit.row);
        let away = width_m(t.scale);
        checked
            .iter()
            .filter(|c| {
                let u = index.hit(c.0.hit.row);
                geo::distance_m(t.lat, t.lon, u.lat, u.lon) > away
            })
            .max_by_key(|c| inliers(c))
            .map(|c| (inliers(c), index.hit(c.0.hit.row), fitted(c)))
    });
    let rival_inliers = rival.as_ref().map_or(0, |r| r.0);
    let accepted = checked.first().and_then(|c| c.1).is_some_and(|v| {
        v.verified() && v.inliers as f64 >= RIVAL_RATIO * rival_inliers.max(1) as f64
    });
    let best = top.clone().filter(|_| accepted);
    // An unaccepted fit is either this place or the rival: its uncertainty spans both.
    let top = top.map(|mut t| {
        if !accepted {
            if let Some((_, r, _)) = &rival {
                let d = geo::distance_m(t.lat, t.lon, r.lat, r.lon);
                t.sigma_m = (t.sigma_m.powi(2) + d * d / 2.0).sqrt();
            }
        }
        t
    });
    let order = checked.into_iter().map(|(c, _)| c).collect();
    Ok(Reranked {
        order,
        summary: RerankSummary {
            candidates: n,
            verified,
            top_inliers,
            rival_inliers,
            ms: t0.elapsed().as_secs_f64() * 1e3,
            top,
            best,
            rival: rival.and_then(|r| r.2),
        },
    })
}

/// Among the candidates that show the same place as the first (a tile within one tile width
/// of the first's fitted position, matched nearly as well: at least `1 / RIVAL_RATIO` of its
/// inliers), the one whose centre lies nearest that position goes first: overlapping tiles
/// of one place match alike, and the tile centred on the query describes it best.
fn nearest_first(
    checked: &mut [(Candidate, Option<Verification>)],
    query: &[Option<Patches>],
    headings: &[f64],
    index: &VectorIndex,
    width_m: &dyn Fn(f64) -> f64,
) {
    let Some((c, Some(v))) = checked.first().copied() else {
        return;
    };
    let grid = query[c.variant].as_ref().map_or(1, |q| q.grid);
    let w = width_m(index.hit(c.hit.row).scale);
    let at = position(&c, &v, headings[c.variant], index, w, grid);
    let floor = v.inliers as f64 / RIVAL_RATIO;
    let nearest = checked
        .iter()
        .enumerate()
        .filter(|(_, x)| x.1.is_some_and(|u| u.inliers as f64 >= floor))
        .map(|(i, x)| {
            let t = index.hit(x.0.hit.row);
            (i, geo::distance_m(at.lat, at.lon, t.lat, t.lon))
        })
        .filter(|(_, d)| *d <= w)
        .min_by(|a, b| a.1.total_cmp(&b.1));
    if let Some((i, _)) = nearest {
        checked[..=i].rotate_right(1);
    }
}

/// The position, heading and uncertainty a verified candidate gives (see the module docs).
fn position(
    c: &Candidate,
    v: &Verification,
    heading: f64,
    index: &VectorIndex,
    width_m: f64,
    grid: usize,
) -> Verified {
    let t = index.hit(c.hit.row);
    let pm = width_m / grid as f64;
    let (east, north) = (v.fit.tx * pm, -v.fit.ty * pm);
    let sigma = pm * (v.rms * v.rms / v.inliers.max(1) as f64 + 1.0 / 12.0).sqrt();
    Verified {
        tile_id: t.id,
        lat: t.lat + north / geo::metres_per_deg_lat(t.lat),
        lon: t.lon + east / geo::metres_per_deg_lon(t.lat),
        sigma_m: sigma,
        fit_sigma_m: sigma,
        heading_deg: crate::geo::wrap_deg(heading + v.fit.theta_deg),
        inliers: v.inliers,
        matches: v.matches,
        log_nfa: v.log_nfa,
        scale: v.fit.scale,
        patch_m: pm,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::Error;

    /// Loads through `r`, counting loads; each value weighs `w` bytes.
    fn get(r: &mut Recent<i64>, id: i64, w: usize, loads: &mut usize) -> i64 {
        r.get_or_load(id, || {
            *loads += 1;
            Ok((id * 10, w))
        })
        .unwrap()
    }

    #[test]
    fn recent_loads_each_once_within_its_budget() {
        let mut r = Recent::new(1000);
        let mut loads = 0;
        for round in 0..3 {
            for id in 0..10 {
                assert_eq!(get(&mut r, id, 100, &mut loads), id * 10, "round {round}");
            }
        }
        assert_eq!(loads, 10);
        assert_eq!((r.map.len(), r.bytes), (10, 1000));
    }

    #[test]
    fn recent_drops_the_least_recently_used_beyond_its_budget() {
        let mut r = Recent::new(1000);
        let mut loads = 0;
        for id in 0..10 {
            get(&mut r, id, 100, &mut loads);
        }
        // Tiles 0 and 1 used again: 2..=4 are now the least recently used.
        get(&mut r, 0, 100, &mut loads);
        get(&mut r, 1, 100, &mut loads);
        assert_eq!(loads, 10);
        get(&mut r, 10, 100, &mut loads);
        assert!(r.bytes <= 750, "{} bytes held", r.bytes);
        for gone in 2..=4 {
            assert!(!r.map.contains_key(&gone), "tile {gone} kept");
        }
        for kept in [0, 1, 8, 9, 10] {
            assert!(r.map.contains_key(&kept), "tile {kept} dropped");
        }
        // A dropped tile is read again when asked for.
        get(&mut r, 2, 100, &mut loads);
        assert_eq!(loads, 12);
        // Over many loads the weight held never passes the budget.
        for id in 100..1000 {
            get(&mut r, id, 1 + id as usize % 97, &mut loads);
            assert!(r.bytes <= 1000, "{} bytes held", r.bytes);
            assert_eq!(r.bytes, r.map.values().map(|e| e.2).sum::<usize>());
        }
    }

    #[test]
    fn recent_keeps_nothing_of_a_failed_load() {
        let mut r: Recent<i64> = Recent::new(1000);
        let e = r.get_or_load(7, || Err(Error::Failed("unreadable".into())));
        assert!(e.is_err());
        assert!(r.map.is_empty() && r.bytes == 0);
        let mut loads = 0;
        assert_eq!(get(&mut r, 7, 100, &mut loads), 70);
        assert_eq!(loads, 1);
    }
}
