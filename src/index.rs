//! The in-memory vector matrix and the exact top-k scan (cosine = dot product of
//! L2-normalised vectors), with region / epoch / scale filters.
//!
//! Large galleries are scanned through int8 codes first ([`Scan`]): a bound on each code
//! score's error rules rows out, the rest are scored in f32, and the result is the exact
//! scan's (see `scan_compact`). Where the vectors vary mostly along a few directions (real
//! embeddings do), a first pass over 64-byte codes of their principal components rules out
//! most rows before the full codes are read (`head`).
//!
//! Vectors live in one contiguous `n x dim` f32 buffer. A query scans it in parallel chunks
//! (rayon); each chunk keeps its best `k` in a bounded min-heap and the chunks' heaps are
//! merged. The dot product is unrolled over 16 independent lanes so it vectorises, with an
//! AVX2+FMA variant picked at run time. Ties are broken by the lower tile id, so results are
//! deterministic and equal to a naive full sort.

use std::cmp::Ordering;
use std::collections::BinaryHeap;
use std::sync::atomic::{AtomicU32, AtomicUsize, Ordering as AtomicOrdering};
use std::sync::OnceLock;

use rayon::prelude::*;
use serde::Serialize;

use crate::error::{Error, Result};
use crate::geo::{self, BBox};
use crate::store::embeddings::decode_into;
use crate::store::{ModelRow, Store};

mod head;
use head::Head;

/// Rows per parallel work unit.
const CHUNK: usize = 8192;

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
    ids: Vec<i64>,
    meta: Vec<RowMeta>,
    epochs: Vec<String>,
    vectors: Vec<f32>,
    /// The same rows as int8 codes, for the compact scan: made by the first such scan.
    codes: OnceLock<Codes>,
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

/// Every row as int8 codes of its difference from the gallery's mean vector, with a
/// per-row scale (`x ≈ mean + scale · code`), and what bounds the error of a code's dot
/// product: the norm of the row's difference from the mean and of its rounding residual.
/// Embeddings of one kind of imagery share a large common part; coding only what differs
/// makes the codes' steps, and so the bound, many times smaller.
struct Codes {
    mean: Vec<f32>,
    /// ‖mean‖ (the f32 rounding of q·mean is relative to it).
    mean_norm: f32,
    codes: Vec<i8>,
    /// Per row, read in the same pass as its codes.
    rows: Vec<RowCode>,
    /// Σ code per row (what the VNNI kernel's unsigned query adds).
    sum: Vec<i32>,
    /// The first pass over the strongest principal directions, where they hold most of
    /// the variance (real embeddings; see `head`).
    head: Option<Head>,
}

/// A row's code scale and the norms its error bound needs.
#[derive(Debug, Clone, Copy, Default)]
struct RowCode {
    scale: f32,
    /// ‖x − mean‖ and ‖x − mean − scale·code‖.
    norm: f32,
    resid: f32,
    /// ‖x‖ (the f32 kernel's rounding is relative to it).
    xnorm: f32,
}

impl Codes {
    fn build(vectors: &[f32], dim: usize) -> Codes {
        let n = vectors.len() / dim.max(1);
        let sum = vectors
            .par_chunks(CHUNK * dim)
            .map(|block| {
                let mut s = vec![0f64; dim];
                for row in block.chunks_exact(dim) {
                    if row.iter().all(|x| x.is_finite()) {
                        s.iter_mut().zip(row).for_each(|(a, x)| *a += *x as f64);
                    }
                }
                s
            })
            .reduce(
                || vec![0f64; dim],
                |mut a, b| {
                    a.iter_mut().zip(b).for_each(|(x, y)| *x += y);
                    a
                },
            );
        let mean: Vec<f32> = sum.iter().map(|s| (s / n.max(1) as f64) as f32).collect();
        let mut codes = vec![0i8; n * dim];
        let mut rows = vec![RowCode::default(); n];
        let mut sum = vec![0i32; n];
        codes
            .par_chunks_mut(dim)
            .zip(rows.par_iter_mut().zip(sum.par_iter_mut()))
            .zip(vectors.par_chunks(dim))
            .for_each(|((c, (st, sm)), v)| (*st, *sm) = Self::code(v, &mean, c));
        Codes {
            mean_norm: mean.iter().map(|m| m * m).sum::<f32>().sqrt(),
            head: Head::build(vectors, dim, &mean),
            mean,
            codes,
            rows,
            sum,
        }
    }

    /// Codes `v − mean` into `out`; returns the row's record and Σ code.
    /// A row with a non-finite value gets a NaN scale, so the compact scan skips it as the
    /// exact scan skips its NaN score.
    fn code(v: &[f32], mean: &[f32], out: &mut [i8]) -> (RowCode, i32) {
        if !v.iter().all(|x| x.is_finite()) {
            let nan = RowCode {
                scale: f32::NAN,
                ..RowCode::default()
            };
            return (nan, 0);
        }
        let max = v
            .iter()
            .zip(mean)
            .fold(0f32, |m, (x, mu)| m.max((x - mu).abs()));
        let scale = if max > 0.0 { max / 127.0 } else { 0.0 };
        let (mut norm, mut resid, mut xnorm) = (0f64, 0f64, 0f64);
        let mut sum = 0i32;
        for ((x, mu), o) in v.iter().zip(mean).zip(out.iter_mut()) {
            let d = x - mu;
            xnorm += (*x as f64).powi(2);
            let c = if scale > 0.0 {
                (d / scale).round().clamp(-127.0, 127.0)
            } else {
                0.0
            };
            *o = c as i8;
            sum += c as i32;
            norm += (d as f64).powi(2);
            resid += (d as f64 - c as f64 * scale as f64).powi(2);
        }
        let row = RowCode {
            scale,
            norm: norm.sqrt() as f32,
            resid: resid.sqrt() as f32,
            xnorm: xnorm.sqrt() as f32,
        };
        (row, sum)
    }
}

/// A query rounded to int8 levels for the compact scan (held as int16 for the widening
/// kernels and offset to unsigned bytes for the VNNI one), with the norms that bound the
/// rounding error.
struct QueryCodes {
    codes: Vec<i16>,
    /// `codes + 128`.
    unsigned: Vec<u8>,
    scale: f32,
    /// ‖q − scale·codes‖ and ‖scale·codes‖.
    resid: f32,
    norm: f32,
    /// ‖q‖.
    exact_norm: f32,
}

impl QueryCodes {
    fn new(q: &[f32]) -> QueryCodes {
        let max = q.iter().fold(0f32, |m, x| m.max(x.abs())) as f64;
        let scale = if max > 0.0 { max / 127.0 } else { 0.0 };
        let (mut resid, mut norm, mut exact) = (0f64, 0f64, 0f64);
        let codes: Vec<i16> = q
            .iter()
            .map(|&x| {
                let c = if scale > 0.0 {
                    (x as f64 / scale).round().clamp(-127.0, 127.0)
                } else {
                    0.0
                };
                resid += (x as f64 - c * scale).powi(2);
                norm += (c * scale).powi(2);
                exact += (x as f64).powi(2);
                c as i16
            })
            .collect();
        QueryCodes {
            unsigned: codes.iter().map(|c| (c + 128) as u8).collect(),
            codes,
            scale: scale as f32,
            resid: resid.sqrt() as f32,
            norm: norm.sqrt() as f32,
            exact_norm: exact.sqrt() as f32,
        }
    }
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
#[derive(Debug, Clone, Default, PartialEq)]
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

/// The worst rounding of a `dim`-term f32 dot product in any summation order, relative to
/// ‖q‖·‖x‖ (Higham's γₙ, with slack for the rounding of the bounds themselves): what the
/// compact and the batched scans allow before they re-score a row exactly.
fn rounding(dim: usize) -> f32 {
    (dim as f32 + 16.0) * f32::EPSILON
}

/// The L2 norm of `v`, summed in f64.
fn norm(v: &[f32]) -> f64 {
    v.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt()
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

/// Integer dot products of an int16 query with each `dim`-code row of `rows`, into `out`
/// (exact: no rounding).
fn idots_lanes(q: &QueryCodes, rows: &[i8], _sums: &[i32], out: &mut [i32]) {
    let q = &q.codes[..];
    let dim = q.len();
    for (o, c) in out.iter_mut().zip(rows.chunks_exact(dim)) {
        let mut acc = [0i32; 16];
        let (cq, cc) = (q.chunks_exact(16), c.chunks_exact(16));
        let (rq, rc) = (cq.remainder(), cc.remainder());
        for (x, y) in cq.zip(cc) {
            for i in 0..16 {
                acc[i] += x[i] as i32 * y[i] as i32;
            }
        }
        let tail: i32 = rq.iter().zip(rc).map(|(x, y)| *x as i32 * *y as i32).sum();
        *o = acc.iter().sum::<i32>() + tail;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn idots_avx2(q: &QueryCodes, rows: &[i8], _sums: &[i32], out: &mut [i32]) {
    use std::arch::x86_64::*;
    let q = &q.codes[..];
    let dim = q.len();
    let body = dim - dim % 16;
    for (o, c) in out.iter_mut().zip(rows.chunks_exact(dim)) {
        let mut acc = _mm256_setzero_si256();
        let mut i = 0;
        while i < body {
            // SAFETY: i + 16 <= body <= dim bounds both unaligned loads.
            let cv = _mm256_cvtepi8_epi16(_mm_loadu_si128(c.as_ptr().add(i) as *const __m128i));
            let qv = _mm256_loadu_si256(q.as_ptr().add(i) as *const __m256i);
            acc = _mm256_add_epi32(acc, _mm256_madd_epi16(cv, qv));
            i += 16;
        }
        let mut lanes = [0i32; 8];
        _mm256_storeu_si256(lanes.as_mut_ptr() as *mut __m256i, acc);
        let tail: i32 = (body..dim).map(|j| q[j] as i32 * c[j] as i32).sum();
        *o = lanes.iter().sum::<i32>() + tail;
    }
}

/// VNNI: `vpdpbusd` multiplies unsigned bytes by signed bytes, so the query goes in as
/// `code + 128` and `128 · Σ code` of the row (`sums`) comes off again.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
unsafe fn idots_vnni(q: &QueryCodes, rows: &[i8], sums: &[i32], out: &mut [i32]) {
    use std::arch::x86_64::*;
    let (qu, qs) = (&q.unsigned[..], &q.codes[..]);
    let dim = qu.len();
    let body = dim - dim % 64;
    for ((o, c), sum) in out.iter_mut().zip(rows.chunks_exact(dim)).zip(sums) {
        let (mut a0, mut a1) = (_mm512_setzero_si512(), _mm512_setzero_si512());
        let mut i = 0;
        // Two accumulators, so consecutive multiply-adds do not wait on each other.
        while i + 128 <= body {
            // SAFETY: i + 128 <= body <= dim bounds the unaligned loads.
            let c0 = _mm512_loadu_si512(c.as_ptr().add(i) as *const _);
            let c1 = _mm512_loadu_si512(c.as_ptr().add(i + 64) as *const _);
            let q0 = _mm512_loadu_si512(qu.as_ptr().add(i) as *const _);
            let q1 = _mm512_loadu_si512(qu.as_ptr().add(i + 64) as *const _);
            a0 = _mm512_dpbusd_epi32(a0, q0, c0);
            a1 = _mm512_dpbusd_epi32(a1, q1, c1);
            i += 128;
        }
        while i < body {
            // SAFETY: i + 64 <= body <= dim.
            let c0 = _mm512_loadu_si512(c.as_ptr().add(i) as *const _);
            let q0 = _mm512_loadu_si512(qu.as_ptr().add(i) as *const _);
            a0 = _mm512_dpbusd_epi32(a0, q0, c0);
            i += 64;
        }
        let head_sum = sum - c[body..].iter().map(|x| *x as i32).sum::<i32>();
        let tail: i32 = (body..dim).map(|j| qs[j] as i32 * c[j] as i32).sum();
        *o = _mm512_reduce_add_epi32(_mm512_add_epi32(a0, a1)) - 128 * head_sum + tail;
    }
}

/// The integer kernel for this CPU: AVX-512 VNNI, else AVX2, else the portable lanes.
type IntKernel = fn(&QueryCodes, &[i8], &[i32], &mut [i32]);

fn ikernel() -> IntKernel {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512bw")
            && std::is_x86_feature_detected!("avx512f")
            && std::is_x86_feature_detected!("avx512vnni")
        {
            // SAFETY: only returned after the CPU was seen to support AVX-512F, BW and VNNI.
            return |q, c, s, o| unsafe { idots_vnni(q, c, s, o) };
        }
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: only returned after the CPU was seen to support AVX2.
            return |q, c, s, o| unsafe { idots_avx2(q, c, s, o) };
        }
    }
    idots_lanes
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

    /// The checks every search makes, and the region's bounding box; `None` when there is
    /// nothing to search for (`k` = 0).
    fn prepare(&self, qs: &[&[f32]], k: usize, filter: &Filter) -> Result<Option<Prepared>> {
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

    /// The exact top-`k` through the int8 codes. A row's code dot product `a` is within
    /// `b` of its true score, `b` = ‖q − q̂‖·‖x − mean‖ + ‖q̂‖·‖x − x̂‖ (Cauchy–Schwarz) plus
    /// the f32 rounding of the exact kernel. The `k`-th best lower bound `a − b` over all
    /// rows is a score that at least `k` rows reach, so a row whose upper bound `a + b` is
    /// below it cannot be in the top `k`; every other row is a candidate and is scored
    /// with the same f32 kernel as [`Scan::Exact`]. The hits, scores and tie order are
    /// therefore those of the exact scan; only the rows read in f32 differ.
    ///
    /// Where the codes have a head (the gallery varies mostly along a few directions), a
    /// first pass of the same kind over its 64-byte codes rules out most rows, and only
    /// the rest are read in the full codes.
    fn scan_compact(
        &self,
        q: &[f32],
        k: usize,
        filter: &Filter,
        p: &Prepared,
    ) -> (Vec<Hit>, CompactStats) {
        let dim = self.dim;
        let codes = self.codes.get_or_init(|| Codes::build(&self.vectors, dim));
        let dot = kernel();
        // q·x = q·mean + q·(x − mean): the first term is one f32 dot product per query.
        let qmean = dot(q, &codes.mean);
        // The f32 kernel's worst rounding relative to ‖q‖·‖x‖ (dim terms), taken twice so
        // a row tied with the k-th exact score is never ruled out, and once for q·mean.
        let qc = QueryCodes::new(q);
        let gamma = rounding(dim) * qc.exact_norm;
        // A code estimate `d` of q·(x − mean) within `e`, for a row of norm `xnorm`: the
        // estimate of q·x and its whole error bound.
        let bound = |d: f32, e: f32, xnorm: f32| {
            let b = e
                + gamma * (2.0 * xnorm + codes.mean_norm)
                + (qmean.abs() + d.abs()) * 4.0 * f32::EPSILON;
            (qmean + d, b)
        };
        let keep = |r: usize| self.keep(r, filter, p.bbox.as_ref());
        let ex = head::Exact {
            qmean,
            gamma,
            mean_norm: codes.mean_norm,
        };
        let keep_ref: &(dyn Fn(usize) -> bool + Sync) = &keep;
        let survivors: Option<Vec<usize>> = codes.head.as_ref().map(|h| {
            let hq = h.query(q);
            h.survivors(&hq, &ex, k, p.filtered.then_some(keep_ref))
        });
        let idots = ikernel();
        let full = |r: usize, dt: i32| {
            let st = &codes.rows[r];
            let d = qc.scale * st.scale * dt as f32;
            let (a, b) = bound(d, qc.resid * st.norm + qc.norm * st.resid, st.xnorm);
            (r, a, b)
        };
        let sums = |r: usize, o: &[i32]| &codes.sum[r..r + o.len()];
        let shared = SharedFloor::new();
        let parts: Vec<Bounded> = match &survivors {
            None => codes
                .codes
                .par_chunks(CHUNK * dim)
                .enumerate()
                .map(|(ci, block)| {
                    let base = ci * CHUNK;
                    let (rows, dots) =
                        block_dots(block, dim, base, p.filtered, &keep, |r, c, o| {
                            idots(&qc, c, sums(r, o), o)
                        });
                    bounded(
                        k,
                        &shared,
                        rows_of(&rows, base, &dots).map(|(r, dt)| full(r, dt)),
                    )
                })
                .collect(),
            Some(rows) => rows
                .par_chunks(SURVIVOR_CHUNK)
                .map(|rs| {
                    let mut dots = vec![0i32; rs.len()];
                    for (i, (o, &r)) in dots.iter_mut().zip(rs).enumerate() {
                        if let Some(&next) = rs.get(i + PREFETCH_AHEAD) {
                            prefetch(&codes.codes[next * dim..][..dim]);
                        }
                        let o = std::slice::from_mut(o);
                        idots(&qc, &codes.codes[r * dim..][..dim], sums(r, o), o);
                    }
                    bounded(
                        k,
                        &shared,
                        rs.iter().zip(&dots).map(|(&r, &dt)| full(r, dt)),
                    )
                })
                .collect(),
        };
        // The candidates in f32, in parallel, each block's next rows fetched ahead.
        let rows = candidates(k, parts);
        let tops: Vec<TopK> = rows
            .par_chunks(RESCORE_CHUNK)
            .map(|rs| {
                let mut top = TopK::new(k);
                for (i, &r) in rs.iter().enumerate() {
                    if let Some(&next) = rs.get(i + PREFETCH_AHEAD) {
                        prefetch(self.vector(next));
                    }
                    let s = dot(q, self.vector(r));
                    if !s.is_nan() {
                        top.push(Hit {
                            row: r,
                            id: self.ids[r],
                            score: s,
                        });
                    }
                }
                top
            })
            .collect();
        let rescored = rows.len();
        let hits = merge(k, tops);
        let stats = CompactStats {
            head: survivors.map(|s| s.len()),
            rescored,
        };
        (hits, stats)
    }

    /// What the compact scan of `q` reads besides the first pass (for benchmarks and
    /// tests): the rest of the work is the scan of the codes.
    pub fn compact_stats(&self, q: &[f32], k: usize, filter: &Filter) -> Result<CompactStats> {
        Ok(match self.prepare(&[q], k, filter)? {
            Some(p) => self.scan_compact(q, k, filter, &p).1,
            None => CompactStats::default(),
        })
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

/// What one compact search read beyond its first pass.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CompactStats {
    /// Rows the head could not rule out (read in the full codes); `None` where the
    /// gallery has no head and every row's full code is read.
    pub head: Option<usize>,
    /// Rows the codes could not rule out (read and scored in f32).
    pub rescored: usize,
}

/// Rows of the head's survivors per parallel work unit.
const SURVIVOR_CHUNK: usize = 1024;

/// Candidates scored in f32 per parallel work unit.
const RESCORE_CHUNK: usize = 64;

/// How many rows ahead a pass over scattered rows asks for their memory.
const PREFETCH_AHEAD: usize = 4;

/// Asks the CPU to bring `v`'s cache lines in (a hint: no effect on results).
#[inline]
fn prefetch<T>(v: &[T]) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        let bytes = std::mem::size_of_val(v);
        let p = v.as_ptr() as *const i8;
        for off in (0..bytes).step_by(64) {
            // SAFETY: a prefetch never faults, and `off` stays inside `v` anyway.
            unsafe { _mm_prefetch::<_MM_HINT_T0>(p.add(off)) };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = v;
}

/// The best `k`-th lower bound any chunk of one bound pass has found so far (each chunk's
/// is a score that `k` rows reach, so every chunk may rule out rows below it), as an
/// order-preserving key of the f32.
struct SharedFloor(AtomicU32);

impl SharedFloor {
    fn new() -> SharedFloor {
        SharedFloor(AtomicU32::new(Self::key(f32::NEG_INFINITY)))
    }

    fn key(f: f32) -> u32 {
        let b = f.to_bits();
        if b >> 31 == 1 {
            !b
        } else {
            b | 1 << 31
        }
    }

    #[inline]
    fn get(&self) -> f32 {
        let k = self.0.load(AtomicOrdering::Relaxed);
        f32::from_bits(if k >> 31 == 1 { k & !(1 << 31) } else { !k })
    }

    fn raise(&self, f: f32) {
        self.0.fetch_max(Self::key(f), AtomicOrdering::Relaxed);
    }
}

/// One chunk of a bound pass: the `k` best lower bounds so far (only their floor is
/// used) and the rows not ruled out yet, with their upper bounds.
struct Bounded<'a> {
    lower: TopK,
    /// The higher of this chunk's floor and the pass's shared one when last looked at.
    floor: f32,
    cands: Vec<(usize, f32)>,
    shared: &'a SharedFloor,
}

impl<'a> Bounded<'a> {
    fn new(k: usize, shared: &'a SharedFloor) -> Bounded<'a> {
        Bounded {
            lower: TopK::new(k),
            floor: shared.get(),
            cands: Vec::new(),
            shared,
        }
    }

    /// The floor, raised to what other chunks have found meanwhile.
    #[inline]
    fn refresh(&mut self) -> f32 {
        self.floor = self.floor.max(self.shared.get());
        self.floor
    }

    /// Whether an upper bound can still reach the top `k` (a NaN cannot).
    #[inline]
    fn reaches(&self, upper: f32) -> bool {
        upper >= self.floor
    }

    /// Row `r` with its bounds: a candidate unless its upper bound is below the floor.
    #[inline]
    fn offer(&mut self, r: usize, lower: f32, upper: f32) {
        if !self.reaches(upper) {
            return;
        }
        self.cands.push((r, upper));
        // The row as its id: only the heap's floor is used, not its tie order.
        self.lower.push(Hit {
            row: r,
            id: r as i64,
            score: lower,
        });
        let f = self.lower.floor();
        if f > self.floor {
            self.shared.raise(f);
            self.floor = f;
        }
    }
}

/// A bound pass over `(row, estimate, error bound)`.
fn bounded<'a>(
    k: usize,
    shared: &'a SharedFloor,
    items: impl Iterator<Item = (usize, f32, f32)>,
) -> Bounded<'a> {
    let mut pass = Bounded::new(k, shared);
    for (r, a, b) in items {
        pass.refresh();
        pass.offer(r, a - b, a + b);
    }
    pass
}

/// The rows of all chunks whose upper bound reaches the `k`-th best lower bound over
/// all of them (a score that at least `k` rows reach), in row order.
fn candidates(k: usize, parts: Vec<Bounded<'_>>) -> Vec<usize> {
    let mut lower = TopK::new(k);
    for part in &parts {
        for w in &part.lower.heap {
            lower.push(w.0);
        }
    }
    let floor = lower.floor();
    parts
        .into_iter()
        .flat_map(|p| p.cands)
        .filter(|(_, upper)| *upper >= floor)
        .map(|(r, _)| r)
        .collect()
}

/// The code dot products of a block's rows (`width` codes each, rows `base..`) that the
/// filter keeps: the whole block in one call, or row by row (with their row numbers)
/// when a filter is set. `dots(first row, codes, out)`.
fn block_dots(
    block: &[i8],
    width: usize,
    base: usize,
    filtered: bool,
    keep: &dyn Fn(usize) -> bool,
    dots: impl Fn(usize, &[i8], &mut [i32]),
) -> (Option<Vec<usize>>, Vec<i32>) {
    let n = block.len() / width;
    if !filtered {
        let mut out = vec![0i32; n];
        dots(base, block, &mut out);
        return (None, out);
    }
    let rows: Vec<usize> = (base..base + n).filter(|&r| keep(r)).collect();
    let mut out = vec![0i32; rows.len()];
    for (o, &r) in out.iter_mut().zip(&rows) {
        dots(
            r,
            &block[(r - base) * width..][..width],
            std::slice::from_mut(o),
        );
    }
    (Some(rows), out)
}

/// `(row, dot)` of [`block_dots`]'s answer.
fn rows_of<'a>(
    rows: &'a Option<Vec<usize>>,
    base: usize,
    dots: &'a [i32],
) -> impl Iterator<Item = (usize, i32)> + 'a {
    dots.iter()
        .enumerate()
        .map(move |(i, &d)| (rows.as_ref().map_or(base + i, |r| r[i]), d))
}

/// What [`VectorIndex::prepare`] found out about a search.
struct Prepared {
    bbox: Option<BBox>,
    filtered: bool,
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
    fn centred(seed: u64) -> impl FnMut() -> f32 {
        let mut r = crate::testutil::XorShift(seed);
        move || (r.next_u64() >> 11) as f32 / (1u64 << 53) as f32 - 0.5
    }

    /// Unit vectors that are all alike (a common part plus noise): scores crowd near the
    /// top and are not exact in f32, so only the same summation gives the same bits.
    fn alike_index(n: usize, dim: usize, seed: u64) -> VectorIndex {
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

    /// The CPU's integer kernel equals the portable one, bit for bit, at every dim (with
    /// and without a tail past the vector width) and at the codes' extremes.
    #[test]
    fn integer_kernels_agree() {
        let mut r = crate::testutil::XorShift(9);
        let mut next = || r.next_u64();
        for dim in [1usize, 15, 16, 63, 64, 100, 128, 129, 384, 1000] {
            let q: Vec<f32> = (0..dim)
                .map(|_| (next() % 2001) as f32 / 1000.0 - 1.0)
                .collect();
            let qc = QueryCodes::new(&q);
            let mut rows: Vec<i8> = (0..dim * 7)
                .map(|_| ((next() % 255) as i64 - 127) as i8)
                .collect();
            rows[..dim].fill(-127);
            rows[dim..2 * dim].fill(127);
            let sums: Vec<i32> = rows
                .chunks_exact(dim)
                .map(|c| c.iter().map(|x| *x as i32).sum())
                .collect();
            let (mut want, mut got) = (vec![0i32; 7], vec![0i32; 7]);
            idots_lanes(&qc, &rows, &sums, &mut want);
            ikernel()(&qc, &rows, &sums, &mut got);
            assert_eq!(got, want, "dim {dim}");
            let naive: Vec<i32> = rows
                .chunks_exact(dim)
                .map(|c| {
                    c.iter()
                        .zip(&qc.codes)
                        .map(|(a, b)| *a as i32 * *b as i32)
                        .sum()
                })
                .collect();
            assert_eq!(want, naive, "dim {dim}");
        }
    }

    /// Unit vectors that vary along a few directions, as embeddings of one kind of imagery
    /// do: a common part, `rank` strong directions with decaying weights, and small noise
    /// in every dimension (which still orders near neighbours).
    fn low_rank_index(n: usize, dim: usize, rank: usize, seed: u64) -> VectorIndex {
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

    /// Where the variance lies along a few directions the codes get a head, and the scan
    /// through it still returns the exact scan's hits (ids, scores to the bit, order): for
    /// gallery rows, rows off the gallery's directions, a random direction, negated rows
    /// and a zero query, with filters and k past the kept rows; the head rules out most
    /// rows for the gallery's own kind of query.
    #[test]
    fn head_scan_equals_exact_scan() {
        let mut idx = low_rank_index(20_000, 384, 12, 17);
        let n = idx.len();
        let mut next = centred(5);
        let random: Vec<f32> = (0..idx.dim).map(|_| next()).collect();
        let nudged: Vec<f32> = idx.vector(77).iter().map(|x| x + 0.02 * next()).collect();
        let qs = [
            idx.vector(3).to_vec(),
            idx.vector(12_345).to_vec(),
            nudged,
            random,
            idx.vector(n - 1).iter().map(|x| -x).collect(),
            vec![0.0; idx.dim],
        ];
        let circle = Filter {
            region: Some(Region::Circle {
                lat: 46.005,
                lon: -92.0,
                radius_m: 200.0,
            }),
            ..Default::default()
        };
        let epoch = Filter {
            epochs: vec!["2020".into()],
            ..Default::default()
        };
        for (qi, q) in qs.iter().enumerate() {
            for f in [&Filter::default(), &circle, &epoch] {
                for k in [1, 10, 100, 30_000] {
                    idx.set_scan(Scan::Exact);
                    let exact = idx.search(q, k, f).unwrap();
                    idx.set_scan(Scan::Compact);
                    let compact = idx.search(q, k, f).unwrap();
                    assert_eq!(compact, exact, "query {qi} k {k} filter {f:?}");
                    let st = idx.compact_stats(q, k, f).unwrap();
                    assert!(st.head.is_some(), "no head");
                    if k == 10 && qi < 3 && f.region.is_none() && f.epochs.is_empty() {
                        let past = st.head.unwrap();
                        assert!(past < n / 10, "query {qi}: {past} rows past the head");
                        assert!(st.rescored < n / 100, "query {qi}: {} in f32", st.rescored);
                    }
                }
            }
        }
    }

    /// The head's portable bound pass lets through the same rows as the AVX-512 one (the
    /// same bounds to the bit), so CPUs without it search the same way.
    #[test]
    fn head_passes_agree() {
        let mut idx = low_rank_index(9_000, 256, 10, 29);
        idx.set_scan(Scan::Compact);
        let f = Filter {
            epochs: vec!["2022".into()],
            ..Default::default()
        };
        let qs: Vec<Vec<f32>> = [5, 4_321, 8_999]
            .iter()
            .map(|&r| idx.vector(r).to_vec())
            .collect();
        let stats = |idx: &VectorIndex| -> Vec<CompactStats> {
            qs.iter()
                .flat_map(|q| {
                    [
                        idx.compact_stats(q, 10, &Filter::default()),
                        idx.compact_stats(q, 7, &f),
                    ]
                })
                .map(|s| s.unwrap())
                .collect()
        };
        let simd = stats(&idx);
        let head = idx.codes.get_mut().unwrap().head.as_mut().expect("a head");
        head.set_avx512(false);
        let portable = stats(&idx);
        assert_eq!(simd, portable);
        assert!(
            simd.iter()
                .all(|s| s.head.is_some_and(|h| h < idx.len() / 4)),
            "{simd:?}"
        );
    }

    /// The compact scan returns the exact scan's hits id for id and score for score: on
    /// vectors full of true ties, on vectors that are all alike (scores crowded near the
    /// top, the codes' worst case), with filters, with k past the kept rows, and on a
    /// zero query.
    #[test]
    fn compact_scan_equals_exact_scan() {
        let mut tied = random_index(20_001, 100, 11);
        let mut alike = alike_index(9_000, 384, 3);
        let circle = Filter {
            region: Some(Region::Circle {
                lat: 46.005,
                lon: -91.995,
                radius_m: 150.0,
            }),
            ..Default::default()
        };
        // The naive reference sums in another order, so it agrees id for id only where every
        // dot product is exact (the tied vectors); the alike ones are held to the exact scan.
        for (idx, exact_in_any_order) in [(&mut tied, true), (&mut alike, false)] {
            let qs = [
                idx.vector(17).to_vec(),
                idx.vector(idx.len() - 1).iter().map(|x| -x).collect(),
                vec![0.0; idx.dim],
            ];
            for q in &qs {
                for f in [&Filter::default(), &circle] {
                    for k in [1, 10, 100, 100_000] {
                        idx.set_scan(Scan::Exact);
                        let exact = idx.search(q, k, f).unwrap();
                        idx.set_scan(Scan::Compact);
                        let compact = idx.search(q, k, f).unwrap();
                        assert_eq!(compact, exact, "k {k}");
                        if exact_in_any_order {
                            same(&compact, &naive(idx, q, k, f));
                        }
                        // The codes rule out most rows for a small k.
                        let st = idx.compact_stats(q, k, f).unwrap();
                        // Neither kind of vector varies along a few directions.
                        assert_eq!(st.head, None);
                        let read = st.rescored;
                        if k == 10 && f.region.is_none() && q[0] != 0.0 {
                            assert!(read < idx.len() / 10, "{read} rows read in f32");
                        }
                    }
                }
            }
        }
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
