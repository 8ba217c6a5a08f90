//! The [`VectorIndex`] itself: rows, tiles, loading, filters, and the exact and batched scans.

use std::sync::atomic::{AtomicUsize, Ordering as AtomicOrdering};
use std::sync::OnceLock;

use rayon::prelude::*;
use serde::Serialize;

use super::codes::Codes;
use super::kernels::{kernel, norm, rounding};
use super::topk::{merge, Hit, TopK};
use super::CHUNK;
use crate::error::{Error, Result};
use crate::geo::{self, BBox};
use crate::store::embeddings::decode_into;
use crate::store::{ModelRow, Store};

/// A search for `k` of at least 1/`FULL_SORT` of the rows sorts them all instead of
/// keeping heaps.
const FULL_SORT: usize = 8;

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
    pub(super) ids: Vec<i64>,
    meta: Vec<RowMeta>,
    epochs: Vec<String>,
    pub(super) vectors: Vec<f32>,
    /// The same rows as int8 codes, for the compact scan: made by the first such scan.
    pub(super) codes: OnceLock<Codes>,
    /// Each row's L2 norm, for the bound of a batched search: made by the first one.
    norms: OnceLock<Vec<f32>>,
    scan: Scan,
    /// Full-gallery searches so far (what [`Scan::Auto`] waits on before making codes).
    scans: AtomicUsize,
}

/// How [`VectorIndex::search`] reads the matrix.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Scan {
    /// [`Scan::Compact`] from [`COMPACT_MIN_ROWS`] rows on, once the index has been
    /// searched [`CODES_AFTER_SCANS`] times (making the codes costs about as much as 60
    /// f32 scans, 100 with a head, so a one-shot search does not pay for them);
    /// [`Scan::Exact`] before.
    #[default]
    Auto,
    /// Every f32 row.
    Exact,
    /// The int8 codes, then the f32 rows of the candidates the codes cannot rule out.
    Compact,
}

crate::named_enum!(Scan { Auto => "auto", Exact => "exact", Compact => "compact" });

/// Rows from which [`Scan::Auto`] scans the codes: below it the f32 scan takes a few
/// milliseconds at most and the second pass is not worth it.
pub const COMPACT_MIN_ROWS: usize = 32_768;

/// Searches after which [`Scan::Auto`] makes the codes (a server, a track, an evaluation).
pub const CODES_AFTER_SCANS: usize = 32;

/// A region restriction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Region {
    /// Tile centres within `radius_m` metres of (lat, lon).
    Circle { lat: f64, lon: f64, radius_m: f64 },
    /// Tile centres inside the box.
    Box(BBox),
}

/// Which tiles a search may return.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Filter {
    pub region: Option<Region>,
    pub epochs: Vec<String>,
    pub scales: Vec<f64>,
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
            codes: OnceLock::new(),
            norms: OnceLock::new(),
            scan: Scan::Auto,
            scans: AtomicUsize::new(0),
        }
    }

    /// How searches read the matrix from now on (the results are the same either way).
    pub fn set_scan(&mut self, scan: Scan) {
        self.scan = scan;
    }

    /// Appends a row; ids must ascend. `v` must have `dim` values.
    pub fn push(&mut self, t: TileMeta<'_>, v: &[f32]) {
        assert_eq!(v.len(), self.dim, "vector of the index's dim");
        debug_assert!(self.ids.last().is_none_or(|&l| l < t.id), "ids ascend");
        self.push_meta(t);
        self.vectors.extend_from_slice(v);
        self.codes = OnceLock::new();
        self.norms = OnceLock::new();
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

    pub(super) fn keep(&self, row: usize, f: &Filter, bbox: Option<&BBox>) -> bool {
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

    /// The checks every search makes, and the region's bounding box; `None` when there is
    /// nothing to search for (`k` = 0).
    pub(super) fn prepare(
        &self,
        qs: &[&[f32]],
        k: usize,
        filter: &Filter,
    ) -> Result<Option<Prepared>> {
        for q in qs {
            self.check_query(q)?;
        }
        if self.is_empty() {
            return Err(Error::NotFound(format!(
                "the gallery of model {} is empty",
                self.model
            )));
        }
        if k == 0 {
            return Ok(None);
        }
        Ok(Some(Prepared {
            bbox: filter.region.map(|r| match r {
                Region::Box(b) => b,
                Region::Circle { lat, lon, radius_m } => geo::radius_bbox(lat, lon, radius_m),
            }),
            filtered: filter.region.is_some()
                || !filter.epochs.is_empty()
                || !filter.scales.is_empty(),
        }))
    }

    /// Exact top-`k` rows by dot product with `q` among the rows `filter` keeps. Large
    /// galleries are read as int8 codes first ([`Scan`]); the result is the same.
    pub fn search(&self, q: &[f32], k: usize, filter: &Filter) -> Result<Vec<Hit>> {
        let Some(p) = self.prepare(&[q], k, filter)? else {
            return Ok(Vec::new());
        };
        let compact = match self.scan {
            Scan::Exact => false,
            Scan::Compact => true,
            // A k near the gallery's size leaves the codes nothing to rule out.
            Scan::Auto => {
                self.len() >= COMPACT_MIN_ROWS
                    && k.saturating_mul(16) < self.len()
                    && (self.codes.get().is_some()
                        || self.scans.fetch_add(1, AtomicOrdering::Relaxed) + 1
                            >= CODES_AFTER_SCANS)
            }
        };
        Ok(if compact {
            self.scan_compact(q, k, filter, &p).0
        } else {
            self.scan_exact(q, k, filter, &p)
        })
    }

    fn scan_exact(&self, q: &[f32], k: usize, filter: &Filter, p: &Prepared) -> Vec<Hit> {
        let dim = self.dim;
        let dot = kernel();
        if k.saturating_mul(FULL_SORT) >= self.len() {
            // A ranking of much of the gallery (eval's): every kept row scored, then one
            // parallel sort, instead of heaps that keep nearly everything anyway.
            let mut all: Vec<Hit> = self
                .vectors
                .par_chunks(dim)
                .enumerate()
                .filter(|(i, _)| !p.filtered || self.keep(*i, filter, p.bbox.as_ref()))
                .filter_map(|(i, row)| {
                    let s = dot(q, row);
                    (!s.is_nan()).then(|| Hit {
                        row: i,
                        id: self.ids[i],
                        score: s,
                    })
                })
                .collect();
            all.par_sort_unstable_by(|a, b| b.rank(a));
            all.truncate(k);
            return all;
        }
        let heaps: Vec<TopK> = self
            .vectors
            .par_chunks(CHUNK * dim)
            .enumerate()
            .map(|(ci, block)| {
                let base = ci * CHUNK;
                let mut top = TopK::new(k);
                for (i, row) in block.chunks_exact(dim).enumerate() {
                    if p.filtered && !self.keep(base + i, filter, p.bbox.as_ref()) {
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
        merge(k, heaps)
    }

    /// [`Self::search`] for many queries in one pass over the matrix: each block of rows
    /// is multiplied with all the queries at once (a matrix product, which keeps a block in
    /// cache for every query instead of streaming the matrix once per query). The product
    /// sums in another order than the single search, so its scores only bound the exact
    /// ones: `|s̃ − s| ≤ γ·‖q‖·‖x‖` (γ covers the rounding of any order of `dim` products,
    /// Higham's γₙ, for both). A row is scored again with the single search's kernel
    /// unless `s̃ + γ·‖q‖·‖x‖` is below the `k`-th best exact score found so far, so the
    /// hits, scores and tie order are those of one search each, bit for bit.
    pub fn search_many(&self, qs: &[&[f32]], k: usize, filter: &Filter) -> Result<Vec<Vec<Hit>>> {
        if qs.len() <= 1 {
            return qs.iter().map(|q| self.search(q, k, filter)).collect();
        }
        let Some(p) = self.prepare(qs, k, filter)? else {
            return Ok(vec![Vec::new(); qs.len()]);
        };
        let (bbox, filtered) = (p.bbox, p.filtered);
        let (dim, nq) = (self.dim, qs.len());
        let dot = kernel();
        let norms = self.norms.get_or_init(|| {
            self.vectors
                .par_chunks(dim.max(1))
                .map(|r| norm(r) as f32)
                .collect()
        });
        // The bound per query, times ‖x‖ per row; the slack over dim·ε covers the rounding
        // of s̃ ± bound and products in the subnormal range.
        let gamma = rounding(dim);
        let qbound: Vec<f32> = qs.iter().map(|q| gamma * norm(q) as f32).collect();
        let tiny = (dim as f32 + 1.0) * f32::MIN_POSITIVE;
        // Queries as rows (nq x dim); a block of gallery rows read as its transpose (dim x
        // rows, column-major: the block's own memory), so the product is nq x rows.
        let qm = faer::Mat::<f32>::from_fn(nq, dim, |j, d| qs[j][d]);
        let block_rows = (BATCH_SCORES / nq).clamp(64, CHUNK);
        let heaps: Vec<Vec<TopK>> = self
            .vectors
            .par_chunks(block_rows * dim)
            .enumerate()
            .fold(
                || (0..nq).map(|_| TopK::new(k)).collect::<Vec<TopK>>(),
                |mut tops, (ci, block)| {
                    let base = ci * block_rows;
                    let rows = block.len() / dim;
                    let keep: Vec<bool> = (0..rows)
                        .map(|i| !filtered || self.keep(base + i, filter, bbox.as_ref()))
                        .collect();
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
                        let r = base + i;
                        let col = sc.col(i);
                        for (j, top) in tops.iter_mut().enumerate() {
                            // A NaN (a row with a non-finite value) is left out, as by `search`.
                            let upper = col[j] + qbound[j] * norms[r] + tiny;
                            if upper.is_nan() || upper < top.floor() {
                                continue;
                            }
                            let s = dot(qs[j], &block[i * dim..(i + 1) * dim]);
                            if s.is_nan() || s < top.floor() {
                                continue;
                            }
                            top.push(Hit {
                                row: r,
                                id: self.ids[r],
                                score: s,
                            });
                        }
                    }
                    tops
                },
            )
            .collect();
        let mut per_query: Vec<Vec<TopK>> = (0..nq).map(|_| Vec::new()).collect();
        for part in heaps {
            for (j, t) in part.into_iter().enumerate() {
                per_query[j].push(t);
            }
        }
        Ok(per_query.into_iter().map(|h| merge(k, h)).collect())
    }
}

/// What [`VectorIndex::prepare`] found out about a search.
pub(super) struct Prepared {
    pub(super) bbox: Option<BBox>,
    pub(super) filtered: bool,
}

/// Scores one block of a batched search holds (rows x queries).
const BATCH_SCORES: usize = 1 << 20;

#[cfg(test)]
mod tests {
    use super::super::testkit::{alike_index, naive, random_index, same};
    use super::*;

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

    /// Auto makes the codes only once a large index has been searched often enough to
    /// pay for them, and the hits do not change when it switches.
    #[test]
    fn auto_makes_codes_after_enough_searches() {
        let idx = random_index(COMPACT_MIN_ROWS + 5, 16, 21);
        let q = idx.vector(3).to_vec();
        let first = idx.search(&q, 10, &Filter::default()).unwrap();
        for _ in 1..CODES_AFTER_SCANS - 1 {
            assert_eq!(idx.search(&q, 10, &Filter::default()).unwrap(), first);
        }
        assert!(idx.codes.get().is_none(), "codes made too early");
        assert_eq!(idx.search(&q, 10, &Filter::default()).unwrap(), first);
        assert!(idx.codes.get().is_some(), "codes not made");
        assert_eq!(idx.search(&q, 10, &Filter::default()).unwrap(), first);
        // A k near the gallery's size stays exact and needs no codes.
        let small = random_index(COMPACT_MIN_ROWS, 16, 22);
        for _ in 0..CODES_AFTER_SCANS + 1 {
            small
                .search(&q, COMPACT_MIN_ROWS / 8, &Filter::default())
                .unwrap();
        }
        assert!(small.codes.get().is_none());
    }

    /// A batch equals one search per query, with and without filters, over several blocks
    /// and a ragged last one: id for id against the naive sort where every score is exact,
    /// and hit for hit (ids, scores to the bit, order) against single searches on vectors
    /// whose scores the matrix product rounds differently.
    #[test]
    fn batched_search_equals_single_searches() {
        let tied = random_index(20_001, 100, 5);
        let alike = alike_index(12_001, 384, 9);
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
            Filter {
                region: Some(Region::Circle {
                    lat: 46.002,
                    lon: -92.0,
                    radius_m: 30.0,
                }),
                ..Default::default()
            },
        ];
        for (idx, exact) in [(&tied, true), (&alike, false)] {
            let mut qs: Vec<Vec<f32>> = (0..37).map(|i| idx.vector(i * 317).to_vec()).collect();
            qs.push(vec![0.0; idx.dim]);
            let refs: Vec<&[f32]> = qs.iter().map(|q| q.as_slice()).collect();
            for f in &filters {
                for k in [1, 10, 300, 50_000] {
                    let many = idx.search_many(&refs, k, f).unwrap();
                    assert_eq!(many.len(), qs.len());
                    for (q, got) in qs.iter().zip(&many) {
                        assert_eq!(got, &idx.search(q, k, f).unwrap(), "k {k}");
                        if exact {
                            let want = naive(idx, q, k, f);
                            assert!(want.is_empty() == got.is_empty());
                            same(got, &want);
                        }
                    }
                }
            }
        }
        let refs: Vec<&[f32]> = (0..3).map(|i| tied.vector(i)).collect();
        let mut bad = refs.clone();
        let short = [0.0f32; 99];
        bad.push(&short);
        assert!(tied.search_many(&bad, 5, &Filter::default()).is_err());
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
