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

use crate::error::{Error, Result};
use crate::geo::{self, BBox};
use crate::store::embeddings::decode_into;
use crate::store::{ModelRow, Store};

/// Rows per parallel work unit.
const CHUNK: usize = 8192;

/// Where a row's tile is (what filters and callers need).
#[derive(Debug, Clone, Copy)]
struct RowMeta {
    lat: f64,
    lon: f64,
    scale: f64,
    /// Index into `VectorIndex::epochs`.
    epoch: u32,
}

/// The tile of an index row.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TileMeta<'a> {
    pub id: i64,
    pub lat: f64,
    pub lon: f64,
    pub epoch: &'a str,
    pub scale: f64,
}

/// Gallery vectors of one model, with the tile metadata filters need.
pub struct VectorIndex {
    pub model: String,
    pub dim: usize,
    ids: Vec<i64>,
    meta: Vec<RowMeta>,
    epochs: Vec<String>,
    vectors: Vec<f32>,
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
            // Grown as hits come: a huge k costs nothing until the hits exist.
            heap: BinaryHeap::with_capacity(k.min(1024) + 1),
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
    /// An empty index of `dim`-dimensional vectors.
    pub fn new(model: &str, dim: usize) -> VectorIndex {
        VectorIndex {
            model: model.to_string(),
            dim,
            ids: Vec::new(),
            meta: Vec::new(),
            epochs: Vec::new(),
            vectors: Vec::new(),
        }
    }

    /// Appends a row; ids must ascend. `v` must have `dim` values.
    pub fn push(&mut self, t: TileMeta<'_>, v: &[f32]) {
        assert_eq!(v.len(), self.dim, "vector of the index's dim");
        debug_assert!(self.ids.last().is_none_or(|&l| l < t.id), "ids ascend");
        self.push_meta(t);
        self.vectors.extend_from_slice(v);
    }

    fn push_meta(&mut self, t: TileMeta<'_>) {
        let epoch = match self.epochs.iter().position(|e| e == t.epoch) {
            Some(i) => i,
            None => {
                self.epochs.push(t.epoch.to_string());
                self.epochs.len() - 1
            }
        } as u32;
        self.ids.push(t.id);
        self.meta.push(RowMeta {
            lat: t.lat,
            lon: t.lon,
            scale: t.scale,
            epoch,
        });
    }

    /// Loads every vector of `model` from the gallery, in tile id order.
    pub fn load(store: &Store, model: &ModelRow) -> Result<VectorIndex> {
        let mut idx = VectorIndex::new(&model.id, model.dim);
        let n = model.embedded.max(0) as usize;
        idx.ids.reserve(n);
        idx.meta.reserve(n);
        idx.vectors.reserve(n.saturating_mul(model.dim));
        store.for_each_vector(model, |v| {
            idx.push_meta(TileMeta {
                id: v.id,
                lat: v.lat,
                lon: v.lon,
                epoch: v.epoch,
                scale: v.scale,
            });
            decode_into(v.blob, &mut idx.vectors);
            Ok(())
        })?;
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

    /// The tile of row `row`.
    pub fn hit(&self, row: usize) -> TileMeta<'_> {
        let m = &self.meta[row];
        TileMeta {
            id: self.ids[row],
            lat: m.lat,
            lon: m.lon,
            epoch: &self.epochs[m.epoch as usize],
            scale: m.scale,
        }
    }

    /// Every row's tile, in row order.
    pub fn tiles(&self) -> impl Iterator<Item = TileMeta<'_>> + '_ {
        (0..self.len()).map(|r| self.hit(r))
    }

    /// Row of tile `id`.
    pub fn row_of(&self, id: i64) -> Option<usize> {
        self.ids.binary_search(&id).ok()
    }

    fn keep(&self, row: usize, f: &Filter, bbox: Option<&BBox>) -> bool {
        let m = &self.meta[row];
        if !f.epochs.is_empty() && !f.epochs.iter().any(|e| *e == self.epochs[m.epoch as usize]) {
            return false;
        }
        if !f.scales.is_empty() && !f.scales.iter().any(|s| (s - m.scale).abs() < 1e-9) {
            return false;
        }
        let (lat, lon) = (m.lat, m.lon);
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
            Region::Circle { lat, lon, radius_m } => geo::radius_bbox(lat, lon, radius_m),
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
        Ok(merge(k, heaps))
    }

    /// [`Self::search`] for many queries in one pass over the matrix: each block of rows
    /// is multiplied with all the queries at once (a matrix product, which keeps a block in
    /// cache for every query instead of streaming the matrix once per query). Scores are
    /// the same dot products summed in another order (they may differ in the last bits).
    pub fn search_many(&self, qs: &[&[f32]], k: usize, filter: &Filter) -> Result<Vec<Vec<Hit>>> {
        for q in qs {
            self.check_query(q)?;
        }
        if qs.len() <= 1 {
            return qs.iter().map(|q| self.search(q, k, filter)).collect();
        }
        if self.is_empty() {
            return Err(Error::NotFound(format!(
                "the gallery of model {} is empty",
                self.model
            )));
        }
        if k == 0 {
            return Ok(vec![Vec::new(); qs.len()]);
        }
        let bbox = filter.region.map(|r| match r {
            Region::Box(b) => b,
            Region::Circle { lat, lon, radius_m } => geo::radius_bbox(lat, lon, radius_m),
        });
        let filtered =
            filter.region.is_some() || !filter.epochs.is_empty() || !filter.scales.is_empty();
        let (dim, nq) = (self.dim, qs.len());
        // Queries as rows (nq x dim); a block of gallery rows read as its transpose (dim x
        // rows, column-major: the block's own memory), so the product is nq x rows.
        let qm = faer::Mat::<f32>::from_fn(nq, dim, |j, d| qs[j][d]);
        let block_rows = (BATCH_SCORES / nq).clamp(64, CHUNK);
        let heaps: Vec<Vec<TopK>> = self
            .vectors
            .par_chunks(block_rows * dim)
            .enumerate()
            .map(|(ci, block)| {
                let base = ci * block_rows;
                let rows = block.len() / dim;
                let keep: Vec<bool> = (0..rows)
                    .map(|i| !filtered || self.keep(base + i, filter, bbox.as_ref()))
                    .collect();
                let mut tops: Vec<TopK> = (0..nq).map(|_| TopK::new(k)).collect();
                if !keep.iter().any(|k| *k) {
                    return tops;
                }
                let gt = faer::MatRef::from_column_major_slice(block, dim, rows);
                let mut sc = faer::Mat::<f32>::zeros(nq, rows);
                faer::linalg::matmul::matmul(
                    sc.as_mut(),
                    faer::Accum::Replace,
                    qm.as_ref(),
                    gt,
                    1.0,
                    faer::Par::Seq,
                );
                // Row by row: each row's scores for all queries are contiguous.
                for i in (0..rows).filter(|&i| keep[i]) {
                    let col = sc.col(i);
                    for (j, top) in tops.iter_mut().enumerate() {
                        let s = col[j];
                        if s.is_nan() || s < top.floor() {
                            continue;
                        }
                        top.push(Hit {
                            row: base + i,
                            id: self.ids[base + i],
                            score: s,
                        });
                    }
                }
                tops
            })
            .collect();
        let mut per_query: Vec<Vec<TopK>> = (0..nq).map(|_| Vec::new()).collect();
        for chunk in heaps {
            for (j, t) in chunk.into_iter().enumerate() {
                per_query[j].push(t);
            }
        }
        Ok(per_query.into_iter().map(|h| merge(k, h)).collect())
    }
}

/// Scores one block of a batched search holds (rows x queries).
const BATCH_SCORES: usize = 1 << 20;

/// The best `k` of the chunks' heaps, best first.
fn merge(k: usize, heaps: Vec<TopK>) -> Vec<Hit> {
    let mut all = TopK::new(k);
    for h in heaps {
        for w in h.heap {
            all.push(w.0);
        }
    }
    all.into_sorted()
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

    /// The reference: score every kept row with a plain loop, sort everything.
    fn naive(idx: &VectorIndex, q: &[f32], k: usize, f: &Filter) -> Vec<(i64, f32)> {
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

    /// A batch equals one search per query (the scores are exact, so id for id), with and
    /// without filters, over several blocks and a ragged last one.
    #[test]
    fn batched_search_equals_single_searches() {
        let idx = random_index(20_001, 100, 5);
        let qs: Vec<Vec<f32>> = (0..37).map(|i| idx.vector(i * 541).to_vec()).collect();
        let refs: Vec<&[f32]> = qs.iter().map(|q| q.as_slice()).collect();
        let filters = [
            Filter::default(),
            Filter {
                region: Some(Region::Circle {
                    lat: 46.005,
                    lon: -91.995,
                    radius_m: 200.0,
                }),
                scales: vec![1.0],
                ..Default::default()
            },
        ];
        for f in &filters {
            for k in [1, 10, 300] {
                let many = idx.search_many(&refs, k, f).unwrap();
                assert_eq!(many.len(), qs.len());
                for (q, got) in qs.iter().zip(&many) {
                    let want = naive(&idx, q, k, f);
                    assert!(!want.is_empty());
                    same(got, &want);
                }
            }
        }
        let mut bad = refs.clone();
        let short = [0.0f32; 99];
        bad.push(&short);
        assert!(idx.search_many(&bad, 5, &Filter::default()).is_err());
    }

    #[test]
    fn ties_break_on_the_lower_id() {
        let v = [[1.0f32, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 0.0]];
        let mut idx = VectorIndex::new("t", 2);
        for (id, v) in [3, 8, 9, 12].into_iter().zip(v) {
            let t = TileMeta {
                id,
                lat: 0.0,
                lon: 0.0,
                epoch: "a",
                scale: 1.0,
            };
            idx.push(t, &v);
        }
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
