//! The first pass of the compact scan, for galleries whose vectors vary mostly along a few
//! directions (embeddings of one kind of imagery: in the shared galleries the 64 strongest
//! principal directions hold 96-97% of the variance about the mean; random vectors hold
//! 64/dim of it and get no head).
//!
//! Each row keeps an int8 code of its coordinates along the `HEAD_DIM` principal
//! directions `b_j` (each divided by that direction's standard deviation `w_j`, so every
//! direction uses the code's range), `ŷ_j = w_j · s · c_j`, and the norms of what the code
//! leaves out, `r = x − mean − Σ_j ŷ_j b_j`. With `g_j = b_j · q`, exactly (in reals, for
//! any `b_j`):
//!
//! `q · (x − mean) = Σ_j g_j ŷ_j + (q − Σ_j g_j b_j) · r + Σ_j g_j (b_j · r)`
//!
//! The query's weighted coordinates `g_j w_j` are coded in int16 (its rounding is what
//! bounded the head most: int8 queries let 4-10x more rows through), so the first term is
//! `s · s_q · (c_q · c)` within `s ‖c‖ · ‖g w − s_q c_q‖`, and Cauchy–Schwarz bounds the
//! other two by `‖q⊥‖ · ‖r‖` and `‖g‖ · ‖B r‖`. A 64-byte code and five numbers per row
//! are a fifth of the full codes' bytes; the rows it cannot rule out go on to them.

use rayon::prelude::*;

use super::compact::{candidates, Bounded, SharedFloor};
use super::kernels::norm;
use super::CHUNK;

/// Principal directions the first pass reads: one 64-byte code per row.
pub(super) const HEAD_DIM: usize = 64;

/// Rows whose codes are interleaved (see [`Head::codes`]).
const GROUP: usize = 16;

/// A head is made only when its directions hold at least this share of the rows'
/// variance about the mean; below it the bound leaves too many rows to be worth a pass.
const MIN_ENERGY: f64 = 0.9;

/// Rows sampled (evenly spaced) for the covariance.
const SAMPLE: usize = 8192;

/// Fewer rows get no head: the full codes are a few milliseconds at most there.
const MIN_ROWS: usize = 4096;

/// The smallest weight, relative to the strongest direction's (a direction with almost no
/// variance would otherwise blow up a row's code scale).
const WEIGHT_FLOOR: f64 = 1e-3;

/// Relative slack on the norms computed in f64, far above their rounding (~dim · 1e-16).
const SLACK: f64 = 1e-10;

pub(super) struct Head {
    n: usize,
    dim: usize,
    /// `HEAD_DIM` rows of `dim`: the directions, as the f32 values every bound uses.
    basis: Vec<f32>,
    /// Per direction, the weight its codes are scaled by (its standard deviation).
    weight: Vec<f32>,
    /// The codes of `GROUP` rows at a time, interleaved by pairs of directions: for pair
    /// `p`, the 16 rows' two codes (32 bytes), so one multiply-add gives 16 rows' partial
    /// sums and no row needs a horizontal sum. Padded with zero rows to a whole group.
    codes: Vec<i8>,
    /// Per row (struct of arrays, so the bound pass vectorises): the code scale `s`,
    /// `s · ‖c‖`, `‖r‖`, `‖B r‖` and `‖x‖` (the f32 kernel's rounding is relative to it).
    scale: Vec<f32>,
    code_norm: Vec<f32>,
    resid: Vec<f32>,
    resid_in: Vec<f32>,
    xnorm: Vec<f32>,
    kernel: GroupKernel,
    /// Whether the bound pass runs on AVX-512 (else group by group with `kernel`).
    avx512: bool,
}

/// A query's coordinates along the head, coded, and the norms of its bound.
pub(super) struct HeadQuery {
    /// The int16 codes two by two, as the 32-bit words the kernels broadcast.
    pairs: [i32; HEAD_DIM / 2],
    scale: f32,
    /// `‖g w − scale · codes‖`, `‖q − Σ_j g_j b_j‖` and `‖g‖`.
    resid: f32,
    perp: f32,
    norm: f32,
}

/// What the bound of a row takes from the query beyond the head: `q · mean` (as the f32
/// kernel computes it) and the error terms the caller's exact scan adds (see
/// `scan_compact`).
pub(super) struct Exact {
    pub qmean: f32,
    pub gamma: f32,
    pub mean_norm: f32,
}

/// `x` rounded up to f32 (a bound stays a bound).
fn up(x: f64) -> f32 {
    let f = x as f32;
    if f64::from(f) < x {
        f.next_up()
    } else {
        f
    }
}

fn finite(row: &[f32]) -> bool {
    row.iter().all(|x| x.is_finite())
}

/// One row's stored numbers.
#[derive(Default)]
struct RowCode {
    scale: f32,
    code_norm: f32,
    resid: f32,
    resid_in: f32,
    xnorm: f32,
}

impl Head {
    /// The head of `vectors` (`n x dim`) about `mean`, if the gallery is large enough and
    /// its variance lies mostly along a few directions.
    pub(super) fn build(vectors: &[f32], dim: usize, mean: &[f32]) -> Option<Head> {
        let n = vectors.len() / dim.max(1);
        if dim < 2 * HEAD_DIM || n < MIN_ROWS {
            return None;
        }
        let (basis, weight) = Self::directions(vectors, dim, mean)?;
        let skew = Self::skew(&basis, dim);
        let (codes, rows) = Self::code_rows(vectors, dim, mean, &basis, &weight, skew);
        Some(Head {
            n,
            dim,
            basis,
            weight,
            codes,
            scale: rows.iter().map(|r| r.scale).collect(),
            code_norm: rows.iter().map(|r| r.code_norm).collect(),
            resid: rows.iter().map(|r| r.resid).collect(),
            resid_in: rows.iter().map(|r| r.resid_in).collect(),
            xnorm: rows.iter().map(|r| r.xnorm).collect(),
            kernel: group_kernel(),
            avx512: has_avx512(),
        })
    }

    /// The [`HEAD_DIM`] strongest directions of a sample of the rows about `mean` (row-major,
    /// f32) and their weights; None when the sample is too small or the head holds less
    /// than [`MIN_ENERGY`] of the variance.
    fn directions(vectors: &[f32], dim: usize, mean: &[f32]) -> Option<(Vec<f32>, Vec<f32>)> {
        let n = vectors.len() / dim;
        let sample: Vec<&[f32]> = vectors
            .chunks_exact(dim)
            .step_by((n / SAMPLE).max(1))
            .filter(|r| finite(r))
            .take(SAMPLE)
            .collect();
        let s = sample.len();
        if s < 2 * HEAD_DIM {
            return None;
        }
        let d =
            faer::Mat::<f64>::from_fn(s, dim, |i, j| f64::from(sample[i][j]) - f64::from(mean[j]));
        let mut cov = faer::Mat::<f64>::zeros(dim, dim);
        faer::linalg::matmul::matmul(
            cov.as_mut(),
            faer::Accum::Replace,
            d.transpose(),
            d.as_ref(),
            1.0 / s as f64,
            faer::Par::rayon(0),
        );
        let flat: Vec<f64> = (0..dim * dim).map(|i| cov[(i / dim, i % dim)]).collect();
        let (vals, vecs) = crate::adapt::linalg::sym_eigen(&flat, dim).ok()?;
        let total: f64 = vals.iter().map(|v| v.max(0.0)).sum();
        let head: f64 = vals[..HEAD_DIM].iter().map(|v| v.max(0.0)).sum();
        if total.is_nan() || total <= 0.0 || head < MIN_ENERGY * total {
            return None;
        }
        let basis: Vec<f32> = vecs[..HEAD_DIM]
            .iter()
            .flat_map(|v| v.iter().map(|x| *x as f32))
            .collect();
        let strongest = vals[0].sqrt();
        let weight: Vec<f32> = vals[..HEAD_DIM]
            .iter()
            .map(|v| v.max(0.0).sqrt().max(strongest * WEIGHT_FLOOR) as f32)
            .collect();
        Some((basis, weight))
    }

    /// How far the f32 directions are from orthonormal: ‖G − I‖_F for their Gram matrix G
    /// bounds |ŷᵀ(G − I)ŷ| and ‖(G − I)ŷ‖ below.
    fn skew(basis: &[f32], dim: usize) -> f64 {
        let b64: Vec<f64> = basis.iter().map(|x| f64::from(*x)).collect();
        (0..HEAD_DIM * HEAD_DIM)
            .map(|i| {
                let (a, b) = (i / HEAD_DIM, i % HEAD_DIM);
                let (ra, rb) = (&b64[a * dim..][..dim], &b64[b * dim..][..dim]);
                let g: f64 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
                (g - if a == b { 1.0 } else { 0.0 }).powi(2)
            })
            .sum::<f64>()
            .sqrt()
    }

    /// Every row's int8 code, laid out in groups of [`GROUP`] rows (row i of its group, pair
    /// p at bytes p · 32 + 2 i), and its stored numbers.
    fn code_rows(
        vectors: &[f32],
        dim: usize,
        mean: &[f32],
        basis: &[f32],
        weight: &[f32],
        skew: f64,
    ) -> (Vec<i8>, Vec<RowCode>) {
        let n = vectors.len() / dim;
        let b64: Vec<f64> = basis.iter().map(|x| f64::from(*x)).collect();
        let bm = faer::MatRef::from_row_major_slice(&b64, HEAD_DIM, dim);
        let padded = n.div_ceil(GROUP) * GROUP;
        let mut codes = vec![0i8; padded * HEAD_DIM];
        let mut rows: Vec<RowCode> = (0..n).map(|_| RowCode::default()).collect();
        codes
            .par_chunks_mut(CHUNK * HEAD_DIM)
            .zip(rows.par_chunks_mut(CHUNK))
            .zip(vectors.par_chunks(CHUNK * dim))
            .for_each(|((c, st), block)| {
                let m = block.len() / dim;
                // Row-major, as the rows lie (faer reads either layout).
                let flat: Vec<f64> = block
                    .chunks_exact(dim)
                    .flat_map(|x| {
                        x.iter()
                            .zip(mean)
                            .map(|(a, b)| f64::from(*a) - f64::from(*b))
                    })
                    .collect();
                let dm = faer::MatRef::from_row_major_slice(&flat, m, dim);
                let mut y = faer::Mat::<f64>::zeros(m, HEAD_DIM);
                faer::linalg::matmul::matmul(
                    y.as_mut(),
                    faer::Accum::Replace,
                    dm,
                    bm.transpose(),
                    1.0,
                    faer::Par::Seq,
                );
                let mut code = [0i8; HEAD_DIM];
                for i in 0..m {
                    let x = &block[i * dim..][..dim];
                    let yi: Vec<f64> = (0..HEAD_DIM).map(|j| y[(i, j)]).collect();
                    st[i] = Self::code_row(x, mean, &yi, weight, skew, &mut code);
                    let (g, t) = (i / GROUP, i % GROUP);
                    let group = &mut c[g * GROUP * HEAD_DIM..][..GROUP * HEAD_DIM];
                    for p in 0..HEAD_DIM / 2 {
                        group[p * 2 * GROUP + 2 * t] = code[2 * p];
                        group[p * 2 * GROUP + 2 * t + 1] = code[2 * p + 1];
                    }
                }
            });
        (codes, rows)
    }

    /// Codes a row from its head coordinates `y` into `out`; a row with a non-finite value
    /// gets a NaN scale (the scan rules it out).
    fn code_row(
        x: &[f32],
        mean: &[f32],
        y: &[f64],
        w: &[f32],
        skew: f64,
        out: &mut [i8; HEAD_DIM],
    ) -> RowCode {
        if !finite(x) {
            *out = [0; HEAD_DIM];
            return RowCode {
                scale: f32::NAN,
                ..RowCode::default()
            };
        }
        let max = y
            .iter()
            .zip(w)
            .fold(0f64, |m, (v, w)| m.max((v / f64::from(*w)).abs()));
        let scale = (max / 127.0) as f32;
        let (mut cn2, mut yhy, mut yh2, mut dy2) = (0f64, 0f64, 0f64, 0f64);
        for j in 0..HEAD_DIM {
            let c = if scale > 0.0 {
                (y[j] / f64::from(w[j]) / f64::from(scale))
                    .round()
                    .clamp(-127.0, 127.0)
            } else {
                0.0
            };
            out[j] = c as i8;
            cn2 += c * c;
            let yhat = f64::from(w[j]) * f64::from(scale) * c;
            yhy += yhat * y[j];
            yh2 += yhat * yhat;
            dy2 += (y[j] - yhat).powi(2);
        }
        let dn2: f64 = x
            .iter()
            .zip(mean)
            .map(|(a, b)| (f64::from(*a) - f64::from(*b)).powi(2))
            .sum();
        // With y = B (x − mean) and G = B Bᵀ: ‖r‖² = ‖x − mean‖² − 2 ŷ·y + ŷᵀGŷ and
        // B r = y − G ŷ, where |ŷᵀ(G − I)ŷ| ≤ skew ‖ŷ‖² and ‖(G − I)ŷ‖ ≤ skew ‖ŷ‖.
        let r2 = (dn2 - 2.0 * yhy + yh2 + skew * yh2).max(0.0) + SLACK * (dn2 + yh2);
        let scale_r = dn2.sqrt() + yh2.sqrt();
        RowCode {
            scale,
            code_norm: up(f64::from(scale) * cn2.sqrt() * (1.0 + SLACK)),
            resid: up(r2.sqrt()),
            resid_in: up(dy2.sqrt() + skew * yh2.sqrt() + SLACK * scale_r),
            xnorm: up(norm(x)),
        }
    }

    /// Runs the bound pass portably even on an AVX-512 CPU (to compare the two).
    #[cfg(test)]
    pub(super) fn set_avx512(&mut self, on: bool) {
        self.avx512 = on && has_avx512();
    }

    pub(super) fn query(&self, q: &[f32]) -> HeadQuery {
        let dim = self.dim;
        let g: Vec<f64> = self
            .basis
            .chunks_exact(dim)
            .map(|b| {
                b.iter()
                    .zip(q)
                    .map(|(x, y)| f64::from(*x) * f64::from(*y))
                    .sum()
            })
            .collect();
        let gw: Vec<f64> = g
            .iter()
            .zip(&self.weight)
            .map(|(g, w)| g * f64::from(*w))
            .collect();
        let max = gw.iter().fold(0f64, |m, v| m.max(v.abs()));
        let scale = (max / 32767.0) as f32;
        let codes: Vec<i16> = gw
            .iter()
            .map(|v| {
                if scale > 0.0 {
                    (v / f64::from(scale)).round().clamp(-32767.0, 32767.0) as i16
                } else {
                    0
                }
            })
            .collect();
        let resid: f64 = gw
            .iter()
            .zip(&codes)
            .map(|(v, c)| (v - f64::from(scale) * f64::from(*c)).powi(2))
            .sum::<f64>()
            .sqrt();
        let qn = norm(q);
        let mut perp: Vec<f64> = q.iter().map(|x| f64::from(*x)).collect();
        for (gj, b) in g.iter().zip(self.basis.chunks_exact(dim)) {
            perp.iter_mut()
                .zip(b)
                .for_each(|(p, x)| *p -= gj * f64::from(*x));
        }
        let perp = perp.iter().map(|v| v * v).sum::<f64>().sqrt();
        let gn = g.iter().map(|v| v * v).sum::<f64>().sqrt();
        let wmax = self.weight.iter().fold(0f32, |m, w| m.max(*w));
        HeadQuery {
            pairs: std::array::from_fn(|p| pair(codes[2 * p], codes[2 * p + 1])),
            scale,
            resid: up(resid + SLACK * qn * f64::from(wmax)),
            perp: up(perp + SLACK * qn),
            norm: up(gn * (1.0 + SLACK)),
        }
    }

    /// The rows the head cannot rule out from the exact top `k` of `q` (those `keep`
    /// allows), in row order.
    pub(super) fn survivors(
        &self,
        hq: &HeadQuery,
        ex: &Exact,
        k: usize,
        keep: Option<&(dyn Fn(usize) -> bool + Sync)>,
    ) -> Vec<usize> {
        let shared = SharedFloor::new();
        let parts: Vec<Bounded> = (0..self.n.div_ceil(CHUNK))
            .into_par_iter()
            .map(|ci| {
                let rows = ci * CHUNK..(ci * CHUNK + CHUNK).min(self.n);
                let mut pass = Bounded::new(k, &shared);
                // Offers a row; answers the floor after it.
                let mut offer = |r: usize, lower: f32, upper: f32| {
                    if pass.reaches(upper) && keep.is_none_or(|f| f(r)) {
                        pass.offer(r, lower, upper);
                    }
                    pass.refresh()
                };
                #[cfg(target_arch = "x86_64")]
                if self.avx512 {
                    // SAFETY: `avx512` is set only where the CPU supports AVX-512F and BW.
                    unsafe { self.pass_avx512(hq, ex, rows, &shared, &mut offer) };
                    return pass;
                }
                self.pass_groups(hq, ex, rows, &mut offer);
                pass
            })
            .collect();
        candidates(k, parts)
    }

    /// The bound pass over `rows` (whole groups from a multiple of `GROUP`): each row's
    /// lower and upper bound of q·x, offered in row order.
    fn pass_groups(
        &self,
        hq: &HeadQuery,
        ex: &Exact,
        rows: std::ops::Range<usize>,
        offer: &mut impl FnMut(usize, f32, f32) -> f32,
    ) {
        let mut dots = [0i32; GROUP];
        for first in rows.clone().step_by(GROUP) {
            let len = GROUP.min(rows.end - first);
            let codes = &self.codes[first * HEAD_DIM..][..GROUP * HEAD_DIM];
            (self.kernel)(&hq.pairs, codes, &mut dots);
            for (i, &dot) in dots[..len].iter().enumerate() {
                let r = first + i;
                let d = hq.scale * self.scale[r] * dot as f32;
                let a = ex.qmean + d;
                let b = self.code_norm[r] * hq.resid
                    + hq.perp * self.resid[r]
                    + hq.norm * self.resid_in[r]
                    + ex.gamma * 2.0 * self.xnorm[r]
                    + ex.gamma * ex.mean_norm
                    + (ex.qmean.abs() + d.abs()) * 4.0 * f32::EPSILON;
                offer(r, a - b, a + b);
            }
        }
    }

    /// [`Self::pass_groups`] with the bounds of a group's 16 rows computed in one vector
    /// (the same operations in the same order, so the same bits), and the rows offered
    /// only when one of them can reach the floor so far (`offer` checks each again).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw")]
    unsafe fn pass_avx512(
        &self,
        hq: &HeadQuery,
        ex: &Exact,
        rows: std::ops::Range<usize>,
        shared: &SharedFloor,
        offer: &mut impl FnMut(usize, f32, f32) -> f32,
    ) {
        use std::arch::x86_64::*;
        let v = _mm512_set1_ps;
        let (sq, hres, perp, gnorm) = (v(hq.scale), v(hq.resid), v(hq.perp), v(hq.norm));
        let (qmean, gamma2) = (v(ex.qmean), v(ex.gamma * 2.0));
        let fixed = v(ex.gamma * ex.mean_norm);
        let (qabs, four, eps) = (v(ex.qmean.abs()), v(4.0), v(f32::EPSILON));
        let absmask = _mm512_set1_epi32(0x7fff_ffff);
        let mut floor = f32::NEG_INFINITY;
        let (mut lower, mut upper) = ([0f32; GROUP], [0f32; GROUP]);
        for first in rows.clone().step_by(GROUP) {
            let len = GROUP.min(rows.end - first);
            let lanes: __mmask16 = if len == GROUP { !0 } else { (1u16 << len) - 1 };
            let c = self.codes.as_ptr().add(first * HEAD_DIM);
            let (mut a0, mut a1) = (_mm512_setzero_si512(), _mm512_setzero_si512());
            for p in (0..HEAD_DIM / 2).step_by(2) {
                // SAFETY: the group's HEAD_DIM / 2 pairs of 2 · GROUP bytes are in `codes`
                // (padded to whole groups).
                let x0 = _mm512_cvtepi8_epi16(_mm256_loadu_si256(c.add(p * 2 * GROUP) as *const _));
                let x1 = _mm512_cvtepi8_epi16(_mm256_loadu_si256(
                    c.add((p + 1) * 2 * GROUP) as *const _
                ));
                a0 = _mm512_add_epi32(a0, _mm512_madd_epi16(x0, _mm512_set1_epi32(hq.pairs[p])));
                a1 = _mm512_add_epi32(
                    a1,
                    _mm512_madd_epi16(x1, _mm512_set1_epi32(hq.pairs[p + 1])),
                );
            }
            let dots = _mm512_cvtepi32_ps(_mm512_add_epi32(a0, a1));
            // SAFETY: masked loads read only the group's `len` rows, all below `n`.
            macro_rules! load {
                ($a:expr) => {
                    _mm512_maskz_loadu_ps(lanes, $a.as_ptr().add(first))
                };
            }
            let d = _mm512_mul_ps(_mm512_mul_ps(sq, load!(self.scale)), dots);
            let a = _mm512_add_ps(qmean, d);
            let mut b = _mm512_mul_ps(load!(self.code_norm), hres);
            b = _mm512_add_ps(b, _mm512_mul_ps(perp, load!(self.resid)));
            b = _mm512_add_ps(b, _mm512_mul_ps(gnorm, load!(self.resid_in)));
            b = _mm512_add_ps(b, _mm512_mul_ps(gamma2, load!(self.xnorm)));
            b = _mm512_add_ps(b, fixed);
            let dabs = _mm512_castsi512_ps(_mm512_and_si512(_mm512_castps_si512(d), absmask));
            b = _mm512_add_ps(
                b,
                _mm512_mul_ps(_mm512_mul_ps(_mm512_add_ps(qabs, dabs), four), eps),
            );
            let up = _mm512_add_ps(a, b);
            floor = floor.max(shared.get());
            let mut hits = _mm512_mask_cmp_ps_mask(lanes, up, v(floor), _CMP_GE_OQ);
            if hits == 0 {
                continue;
            }
            _mm512_storeu_ps(lower.as_mut_ptr(), _mm512_sub_ps(a, b));
            _mm512_storeu_ps(upper.as_mut_ptr(), up);
            while hits != 0 {
                let i = hits.trailing_zeros() as usize;
                hits &= hits - 1;
                floor = offer(first + i, lower[i], upper[i]);
            }
        }
    }
}

/// Two int16 codes as the 32-bit word `vpmaddwd` pairs them from.
fn pair(a: i16, b: i16) -> i32 {
    (u32::from(a as u16) | (u32::from(b as u16) << 16)) as i32
}

/// Dot products of a query (its int16 codes as pairs) with each group of 16 interleaved
/// rows in `codes`, into `out` (16 per group; exact: |sum| ≤ 64 · 127 · 32767 < 2³¹).
type GroupKernel = fn(&[i32; HEAD_DIM / 2], &[i8], &mut [i32]);

fn group_dots_lanes(pairs: &[i32; HEAD_DIM / 2], codes: &[i8], out: &mut [i32]) {
    for (group, o) in codes
        .chunks_exact(GROUP * HEAD_DIM)
        .zip(out.chunks_exact_mut(GROUP))
    {
        let mut acc = [0i32; GROUP];
        for (p, w) in pairs.iter().enumerate() {
            let (qa, qb) = (i32::from(*w as i16), i32::from((*w >> 16) as i16));
            let c = &group[p * 2 * GROUP..][..2 * GROUP];
            for t in 0..GROUP {
                acc[t] += qa * i32::from(c[2 * t]) + qb * i32::from(c[2 * t + 1]);
            }
        }
        o.copy_from_slice(&acc);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn group_dots_avx2(pairs: &[i32; HEAD_DIM / 2], codes: &[i8], out: &mut [i32]) {
    use std::arch::x86_64::*;
    for (group, o) in codes
        .chunks_exact(GROUP * HEAD_DIM)
        .zip(out.chunks_exact_mut(GROUP))
    {
        let (mut lo, mut hi) = (_mm256_setzero_si256(), _mm256_setzero_si256());
        for (p, w) in pairs.iter().enumerate() {
            // SAFETY: the group holds HEAD_DIM / 2 pairs of 2 · GROUP bytes.
            let c = group.as_ptr().add(p * 2 * GROUP);
            let q = _mm256_set1_epi32(*w);
            let a = _mm256_cvtepi8_epi16(_mm_loadu_si128(c as *const __m128i));
            let b = _mm256_cvtepi8_epi16(_mm_loadu_si128(c.add(GROUP) as *const __m128i));
            lo = _mm256_add_epi32(lo, _mm256_madd_epi16(a, q));
            hi = _mm256_add_epi32(hi, _mm256_madd_epi16(b, q));
        }
        // SAFETY: `o` holds GROUP = 16 i32.
        _mm256_storeu_si256(o.as_mut_ptr() as *mut __m256i, lo);
        _mm256_storeu_si256(o.as_mut_ptr().add(8) as *mut __m256i, hi);
    }
}

fn has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512bw") && std::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// The group kernel of the portable pass: AVX2, else the portable lanes (AVX-512 CPUs
/// run `pass_avx512`).
fn group_kernel() -> GroupKernel {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: only returned after the CPU was seen to support AVX2.
            return |q, c, o| unsafe { group_dots_avx2(q, c, o) };
        }
    }
    group_dots_lanes
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The CPU's group kernel equals the portable one, and both equal plain dot products
    /// of the rows as coded, at the codes' extremes.
    #[test]
    fn group_kernels_agree() {
        let mut r = crate::testutil::XorShift(21);
        let mut next = || r.next_u64();
        let groups = 3;
        let mut rows: Vec<[i8; HEAD_DIM]> = (0..groups * GROUP)
            .map(|_| std::array::from_fn(|_| ((next() % 255) as i64 - 127) as i8))
            .collect();
        rows[0] = [-127; HEAD_DIM];
        rows[1] = [127; HEAD_DIM];
        let mut q: [i16; HEAD_DIM] =
            std::array::from_fn(|_| ((next() % 65535) as i64 - 32767) as i16);
        q[..HEAD_DIM / 2].fill(32767);
        let mut codes = vec![0i8; groups * GROUP * HEAD_DIM];
        for (r, row) in rows.iter().enumerate() {
            let (g, t) = (r / GROUP, r % GROUP);
            for p in 0..HEAD_DIM / 2 {
                codes[g * GROUP * HEAD_DIM + p * 2 * GROUP + 2 * t] = row[2 * p];
                codes[g * GROUP * HEAD_DIM + p * 2 * GROUP + 2 * t + 1] = row[2 * p + 1];
            }
        }
        let pairs = std::array::from_fn(|p| pair(q[2 * p], q[2 * p + 1]));
        let (mut want, mut got) = (vec![0i32; groups * GROUP], vec![0i32; groups * GROUP]);
        group_dots_lanes(&pairs, &codes, &mut want);
        group_kernel()(&pairs, &codes, &mut got);
        assert_eq!(got, want);
        let naive: Vec<i32> = rows
            .iter()
            .map(|r| r.iter().zip(&q).map(|(a, b)| *a as i32 * *b as i32).sum())
            .collect();
        assert_eq!(want, naive);
    }
}
