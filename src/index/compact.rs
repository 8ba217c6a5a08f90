//! The compact scan: int8 code bounds rule rows out, the rest are scored in f32, hits exact.

use std::sync::atomic::{AtomicU32, Ordering as AtomicOrdering};

use rayon::prelude::*;

use super::codes::{Codes, QueryCodes};
use super::head;
use super::kernels::{ikernel, kernel, rounding};
use super::matrix::{Filter, Prepared, VectorIndex};
use super::topk::{merge, Hit, TopK};
use super::CHUNK;
use crate::error::Result;

impl VectorIndex {
    /// The exact top-`k` through the int8 codes. A row's code dot product `a` is within
    /// `b` of its true score, `b` = ‖q − q̂‖·‖x − mean‖ + ‖q̂‖·‖x − x̂‖ (Cauchy–Schwarz) plus
    /// the f32 rounding of the exact kernel. The `k`-th best lower bound `a − b` over all
    /// rows is a score that at least `k` rows reach, so a row whose upper bound `a + b` is
    /// below it cannot be in the top `k`; every other row is a candidate and is scored
    /// with the same f32 kernel as [`Scan::Exact`](super::Scan::Exact). The hits, scores
    /// and tie order are therefore those of the exact scan; only the rows read in f32 differ.
    ///
    /// Where the codes have a head (the gallery varies mostly along a few directions), a
    /// first pass of the same kind over its 64-byte codes rules out most rows, and only
    /// the rest are read in the full codes.
    pub(super) fn scan_compact(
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
                    let dots = Self::survivor_dots(codes, dim, rs, |c, s, o| idots(&qc, c, s, o));
                    bounded(
                        k,
                        &shared,
                        rs.iter().zip(&dots).map(|(&r, &dt)| full(r, dt)),
                    )
                })
                .collect(),
        };
        let rows = candidates(k, parts);
        let stats = CompactStats {
            head: survivors.map(|s| s.len()),
            rescored: rows.len(),
        };
        (self.rescore(q, k, &rows), stats)
    }

    /// The top-`k` of `rows` scored in f32, in parallel, each block's next rows fetched
    /// ahead.
    fn rescore(&self, q: &[f32], k: usize, rows: &[usize]) -> Vec<Hit> {
        let dot = kernel();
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
        merge(k, tops)
    }

    /// The int8 dot products of the head's survivors `rs` with the full codes (`idots` of a
    /// row's codes, its sums and the one output), each next row fetched ahead.
    fn survivor_dots(
        codes: &Codes,
        dim: usize,
        rs: &[usize],
        idots: impl Fn(&[i8], &[i32], &mut [i32]),
    ) -> Vec<i32> {
        let mut dots = vec![0i32; rs.len()];
        for (i, (o, &r)) in dots.iter_mut().zip(rs).enumerate() {
            if let Some(&next) = rs.get(i + PREFETCH_AHEAD) {
                prefetch(&codes.codes[next * dim..][..dim]);
            }
            let o = std::slice::from_mut(o);
            idots(&codes.codes[r * dim..][..dim], &codes.sum[r..r + 1], o);
        }
        dots
    }

    /// What the compact scan of `q` reads besides the first pass (for benchmarks and
    /// tests): the rest of the work is the scan of the codes.
    pub fn compact_stats(&self, q: &[f32], k: usize, filter: &Filter) -> Result<CompactStats> {
        Ok(match self.prepare(&[q], k, filter)? {
            Some(p) => self.scan_compact(q, k, filter, &p).1,
            None => CompactStats::default(),
        })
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
pub(super) struct SharedFloor(AtomicU32);

impl SharedFloor {
    pub(super) fn new() -> SharedFloor {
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
    pub(super) fn get(&self) -> f32 {
        let k = self.0.load(AtomicOrdering::Relaxed);
        f32::from_bits(if k >> 31 == 1 { k & !(1 << 31) } else { !k })
    }

    fn raise(&self, f: f32) {
        self.0.fetch_max(Self::key(f), AtomicOrdering::Relaxed);
    }
}

/// One chunk of a bound pass: the `k` best lower bounds so far (only their floor is
/// used) and the rows not ruled out yet, with their upper bounds.
pub(super) struct Bounded<'a> {
    lower: TopK,
    /// The higher of this chunk's floor and the pass's shared one when last looked at.
    floor: f32,
    cands: Vec<(usize, f32)>,
    shared: &'a SharedFloor,
}

impl<'a> Bounded<'a> {
    pub(super) fn new(k: usize, shared: &'a SharedFloor) -> Bounded<'a> {
        Bounded {
            lower: TopK::new(k),
            floor: shared.get(),
            cands: Vec::new(),
            shared,
        }
    }

    /// The floor, raised to what other chunks have found meanwhile.
    #[inline]
    pub(super) fn refresh(&mut self) -> f32 {
        self.floor = self.floor.max(self.shared.get());
        self.floor
    }

    /// Whether an upper bound can still reach the top `k` (a NaN cannot).
    #[inline]
    pub(super) fn reaches(&self, upper: f32) -> bool {
        upper >= self.floor
    }

    /// Row `r` with its bounds: a candidate unless its upper bound is below the floor.
    #[inline]
    pub(super) fn offer(&mut self, r: usize, lower: f32, upper: f32) {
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
pub(super) fn candidates(k: usize, parts: Vec<Bounded<'_>>) -> Vec<usize> {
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

#[cfg(test)]
mod tests {
    use super::super::testkit::{alike_index, centred, low_rank_index, naive, random_index, same};
    use super::super::{Region, Scan};
    use super::*;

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
}
