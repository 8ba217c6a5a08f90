//! The in-memory vector matrix and the exact top-k scan (cosine = dot product of
//! L2-normalised vectors), with region / epoch / scale filters.
//!
//! Vectors live in one contiguous `n x dim` f32 buffer. A query scans it in parallel chunks
//! (rayon); each chunk keeps its best `k` in a bounded min-heap and the chunks' heaps are
//! merged. The dot product is unrolled over 16 independent lanes so it vectorises, with an
//! AVX2+FMA variant picked at run time. Ties are broken by the lower tile id, so results are
//! deterministic and equal to a naive full sort.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use rayon::prelude::*;
use serde::Serialize;

use crate::embed::from_blob;
use crate::error::{Error, Result};
use crate::geo::{self, BBox};
use crate::store::vectors::ModelRow;
use crate::store::Store;

/// Rows per parallel work unit.
const CHUNK: usize = 8192;

/// Gallery vectors of one model, with the tile metadata filters need.
pub struct VectorIndex {
    pub model: String,
    pub dim: usize,
    pub ids: Vec<i64>,
    pub lat: Vec<f64>,
    pub lon: Vec<f64>,
    pub epoch: Vec<String>,
    pub scale: Vec<f64>,
    pub vectors: Vec<f32>,
}

/// A region restriction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Region {
    /// Tile centres within `radius_m` metres of (lat, lon).
    Circle { lat: f64, lon: f64, radius_m: f64 },
    /// Tile centres inside the box.
    Box(BBox),
}

/// Which tiles a search may return.
#[derive(Debug, Clone, Default)]
pub struct Filter {
    pub region: Option<Region>,
    pub epochs: Vec<String>,
    pub scales: Vec<f64>,
}

/// One search result.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Hit {
    /// Row in the index.
    #[serde(skip)]
    pub row: usize,
    pub id: i64,
    pub score: f32,
}

impl Hit {
    /// Better hits compare greater: higher score, then lower id.
    fn rank(&self, o: &Hit) -> Ordering {
        self.score
            .total_cmp(&o.score)
            .then_with(|| o.id.cmp(&self.id))
    }
}

/// Heap entry ordered so the *worst* kept hit is at the top of a max-heap.
struct Worst(Hit);

impl PartialEq for Worst {
    fn eq(&self, o: &Self) -> bool {
        self.cmp(o) == Ordering::Equal
    }
}
impl Eq for Worst {}
impl PartialOrd for Worst {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Worst {
    fn cmp(&self, o: &Self) -> Ordering {
        o.0.rank(&self.0)
    }
}

/// Keeps the best `k` hits seen.
struct TopK {
    k: usize,
    heap: BinaryHeap<Worst>,
}

impl TopK {
    fn new(k: usize) -> Self {
        TopK {
            k,
            heap: BinaryHeap::with_capacity(k + 1),
        }
    }

    #[inline]
    fn push(&mut self, h: Hit) {
        if self.heap.len() < self.k {
            self.heap.push(Worst(h));
        } else if let Some(w) = self.heap.peek() {
            if h.rank(&w.0) == Ordering::Greater {
                self.heap.pop();
                self.heap.push(Worst(h));
            }
        }
    }

    /// Lowest score that can still enter (−inf while not full).
    #[inline]
    fn floor(&self) -> f32 {
        if self.heap.len() < self.k {
            f32::NEG_INFINITY
        } else {
            self.heap
                .peek()
                .map(|w| w.0.score)
                .unwrap_or(f32::NEG_INFINITY)
        }
    }

    fn into_sorted(self) -> Vec<Hit> {
        let mut v: Vec<Hit> = self.heap.into_iter().map(|w| w.0).collect();
        v.sort_by(|a, b| b.rank(a));
        v
    }
}

/// Dot product over 16 independent accumulators (vectorises on any x86-64 / aarch64).
#[inline(always)]
fn dot_lanes(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let (ca, cb) = (a.chunks_exact(16), b.chunks_exact(16));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..16 {
            acc[i] += x[i] * y[i];
        }
    }
    let mut tail = 0f32;
    for (x, y) in ra.iter().zip(rb) {
        tail += x * y;
    }
    acc.iter().sum::<f32>() + tail
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dot_avx2(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let (ca, cb) = (a.chunks_exact(16), b.chunks_exact(16));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..16 {
            acc[i] = x[i].mul_add(y[i], acc[i]);
        }
    }
    let mut tail = 0f32;
    for (x, y) in ra.iter().zip(rb) {
        tail += x * y;
    }
    acc.iter().sum::<f32>() + tail
}

/// The dot-product kernel for this CPU, chosen once per search: AVX2+FMA when present.
fn kernel() -> fn(&[f32], &[f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: only returned after the CPU was seen to support AVX2 and FMA.
            return |a, b| unsafe { dot_avx2(a, b) };
        }
    }
    dot_lanes
}

impl VectorIndex {
    /// Loads every vector of `model` from the gallery, in tile id order.
    pub fn load(store: &Store, model: &ModelRow) -> Result<VectorIndex> {
        let n = model.embedded as usize;
        let dim = model.dim;
        let mut idx = VectorIndex {
            model: model.id.clone(),
            dim,
            ids: Vec::with_capacity(n),
            lat: Vec::with_capacity(n),
            lon: Vec::with_capacity(n),
            epoch: Vec::with_capacity(n),
            scale: Vec::with_capacity(n),
            vectors: Vec::with_capacity(n * dim),
        };
        let mut st = store.conn.prepare(
            "SELECT t.id, t.lat, t.lon, ep.label, t.scale, e.vector
             FROM embeddings e JOIN tiles t ON t.id = e.tile_id JOIN epochs ep ON ep.id = t.epoch_id
             WHERE e.model_id = ?1 ORDER BY t.id",
        )?;
        let mut rows = st.query([&model.id])?;
        while let Some(r) = rows.next()? {
            let blob = r.get_ref(5)?.as_blob().map_err(rusqlite::Error::from)?;
            if blob.len() != dim * 4 {
                return Err(Error::gallery(
                    &store.path,
                    format!(
                        "embedding of tile {} has {} bytes, not {}",
                        r.get::<_, i64>(0)?,
                        blob.len(),
                        dim * 4
                    ),
                ));
            }
            idx.ids.push(r.get(0)?);
            idx.lat.push(r.get(1)?);
            idx.lon.push(r.get(2)?);
            idx.epoch.push(r.get(3)?);
            idx.scale.push(r.get(4)?);
            idx.vectors.extend(from_blob(blob));
        }
        Ok(idx)
    }

    pub fn len(&self) -> usize {
        self.ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    /// Vector of row `row`.
    pub fn vector(&self, row: usize) -> &[f32] {
        &self.vectors[row * self.dim..(row + 1) * self.dim]
    }

    /// Row of tile `id`.
    pub fn row_of(&self, id: i64) -> Option<usize> {
        self.ids.binary_search(&id).ok()
    }

    fn keep(&self, row: usize, f: &Filter, bbox: Option<&BBox>) -> bool {
        if !f.epochs.is_empty() && !f.epochs.iter().any(|e| *e == self.epoch[row]) {
            return false;
        }
        if !f.scales.is_empty() && !f.scales.iter().any(|s| (s - self.scale[row]).abs() < 1e-9) {
            return false;
        }
        let (lat, lon) = (self.lat[row], self.lon[row]);
        if let Some(b) = bbox {
            if !b.contains(lat, lon) {
                return false;
            }
        }
        match f.region {
            Some(Region::Circle {
                lat: cl,
                lon: co,
                radius_m,
            }) => geo::distance_m(cl, co, lat, lon) <= radius_m,
            _ => true,
        }
    }

    /// Checks a query vector against the index.
    pub fn check_query(&self, q: &[f32]) -> Result<()> {
        if q.len() != self.dim {
            return Err(Error::invalid(
                "query vector",
                format!("dim {}", q.len()),
                format!("the gallery's model {} has dim {}", self.model, self.dim),
            ));
        }
        if q.iter().any(|v| !v.is_finite()) {
            return Err(Error::invalid(
                "query vector",
                "NaN/inf",
                "has non-finite values",
            ));
        }
        Ok(())
    }

    /// Exact top-`k` rows by dot product with `q` among the rows `filter` keeps.
    pub fn search(&self, q: &[f32], k: usize, filter: &Filter) -> Result<Vec<Hit>> {
        self.check_query(q)?;
        if self.is_empty() {
            return Err(Error::NotFound(format!(
                "the gallery of model {} is empty",
                self.model
            )));
        }
        if k == 0 {
            return Ok(Vec::new());
        }
        let bbox = filter.region.map(|r| match r {
            Region::Box(b) => b,
            Region::Circle { lat, lon, radius_m } => {
                let dlat = radius_m / geo::metres_per_deg_lat(lat) * 1.001 + 1e-9;
                let dlon =
                    radius_m / geo::metres_per_deg_lon(lat.clamp(-89.9, 89.9)) * 1.001 + 1e-9;
                BBox {
                    min_lat: lat - dlat,
                    max_lat: lat + dlat,
                    min_lon: lon - dlon,
                    max_lon: lon + dlon,
                }
            }
        });
        let filtered =
            filter.region.is_some() || !filter.epochs.is_empty() || !filter.scales.is_empty();
        let dim = self.dim;
        let dot = kernel();
        let heaps: Vec<TopK> = self
            .vectors
            .par_chunks(CHUNK * dim)
            .enumerate()
            .map(|(ci, block)| {
                let base = ci * CHUNK;
                let mut top = TopK::new(k);
                for (i, row) in block.chunks_exact(dim).enumerate() {
                    if filtered && !self.keep(base + i, filter, bbox.as_ref()) {
                        continue;
                    }
                    let s = dot(q, row);
                    if s.is_nan() || s < top.floor() {
                        continue;
                    }
                    top.push(Hit {
                        row: base + i,
                        id: self.ids[base + i],
                        score: s,
                    });
                }
                top
            })
            .collect();
        let mut all = TopK::new(k);
        for h in heaps {
            for w in h.heap {
                all.push(w.0);
            }
        }
        Ok(all.into_sorted())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic pseudo-random vectors (xorshift) with components k/16, k in -8..=8:
    /// every dot product is exact in f32 whatever the summation order, so equal scores are
    /// true ties (and there are many), and fast and naive must agree id for id.
    fn random_index(n: usize, dim: usize, seed: u64) -> VectorIndex {
        let mut s = seed;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut v = Vec::with_capacity(n * dim);
        let (mut lat, mut lon, mut ep, mut sc) = (vec![], vec![], vec![], vec![]);
        for i in 0..n {
            v.extend((0..dim).map(|_| ((next() * 17.0).floor() - 8.0) as f32 / 16.0));
            lat.push(46.0 + next() * 0.01);
            lon.push(-92.0 + next() * 0.01);
            ep.push(if i % 3 == 0 {
                "2020".into()
            } else {
                "2022".into()
            });
            sc.push([0.75, 1.0, 1.25][i % 3]);
        }
        // Ids with gaps, ascending, as in a gallery.
        let ids = (0..n as i64).map(|i| i * 2 + 5).collect();
        VectorIndex {
            model: "t".into(),
            dim,
            ids,
            lat,
            lon,
            epoch: ep,
            scale: sc,
            vectors: v,
        }
    }

    /// The reference: score every kept row with a plain loop, sort everything.
    fn naive(idx: &VectorIndex, q: &[f32], k: usize, f: &Filter) -> Vec<(i64, f32)> {
        let mut all: Vec<(i64, f32)> = (0..idx.len())
            .filter(|&r| {
                (f.epochs.is_empty() || f.epochs.contains(&idx.epoch[r]))
                    && (f.scales.is_empty() || f.scales.contains(&idx.scale[r]))
                    && match f.region {
                        None => true,
                        Some(Region::Circle { lat, lon, radius_m }) => {
                            geo::distance_m(lat, lon, idx.lat[r], idx.lon[r]) <= radius_m
                        }
                        Some(Region::Box(b)) => b.contains(idx.lat[r], idx.lon[r]),
                    }
            })
            .map(|r| {
                let v = idx.vector(r);
                let s: f32 = v.iter().zip(q).map(|(a, b)| a * b).sum();
                (idx.ids[r], s)
            })
            .collect();
        all.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        all.truncate(k);
        all
    }

    fn same(fast: &[Hit], slow: &[(i64, f32)]) {
        assert_eq!(fast.len(), slow.len());
        for (h, (id, s)) in fast.iter().zip(slow) {
            assert_eq!(h.id, *id);
            assert!((h.score - s).abs() < 1e-5);
        }
    }

    #[test]
    fn scan_equals_naive_reference() {
        // 20001 rows: several chunks and a ragged last one; dim 100 is not a multiple of 16.
        for dim in [384, 100] {
            let idx = random_index(20_001, dim, 7 + dim as u64);
            for qrow in [0usize, 12_345, 20_000] {
                let q = idx.vector(qrow).to_vec();
                for k in [1, 10, 100] {
                    let fast = idx.search(&q, k, &Filter::default()).unwrap();
                    same(&fast, &naive(&idx, &q, k, &Filter::default()));
                }
            }
        }
    }

    #[test]
    fn filters_equal_naive_reference() {
        let idx = random_index(30_000, 64, 99);
        let q = idx.vector(17).to_vec();
        let filters = [
            Filter {
                epochs: vec!["2020".into()],
                ..Default::default()
            },
            Filter {
                scales: vec![1.25, 0.75],
                ..Default::default()
            },
            Filter {
                region: Some(Region::Circle {
                    lat: 46.005,
                    lon: -91.995,
                    radius_m: 150.0,
                }),
                epochs: vec!["2022".into()],
                ..Default::default()
            },
            Filter {
                region: Some(Region::Box(BBox {
                    min_lat: 46.002,
                    max_lat: 46.004,
                    min_lon: -91.999,
                    max_lon: -91.993,
                })),
                ..Default::default()
            },
        ];
        for f in &filters {
            for k in [1, 7, 50, 100_000] {
                let fast = idx.search(&q, k, f).unwrap();
                let slow = naive(&idx, &q, k, f);
                assert!(!slow.is_empty());
                same(&fast, &slow);
            }
        }
    }

    #[test]
    fn ties_break_on_the_lower_id() {
        let v = vec![1.0f32, 0.0, 1.0, 0.0, 0.0, 1.0, 1.0, 0.0];
        let idx = VectorIndex {
            model: "t".into(),
            dim: 2,
            ids: vec![3, 8, 9, 12],
            lat: vec![0.0; 4],
            lon: vec![0.0; 4],
            epoch: vec!["a".into(); 4],
            scale: vec![1.0; 4],
            vectors: v,
        };
        let hits = idx.search(&[1.0, 0.0], 2, &Filter::default()).unwrap();
        assert_eq!(hits.iter().map(|h| h.id).collect::<Vec<_>>(), [3, 8]);
        let all = idx.search(&[1.0, 0.0], 10, &Filter::default()).unwrap();
        assert_eq!(all.iter().map(|h| h.id).collect::<Vec<_>>(), [3, 8, 12, 9]);
    }

    #[test]
    fn bad_queries_are_refused() {
        let idx = random_index(10, 8, 1);
        assert!(idx.search(&[0.0; 7], 3, &Filter::default()).is_err());
        let mut q = vec![0.1f32; 8];
        q[3] = f32::NAN;
        let e = idx.search(&q, 3, &Filter::default()).unwrap_err();
        assert!(e.to_string().contains("non-finite"));
    }
}
