//! Dot-product kernels, f32 and int8-by-int16, with AVX2 / AVX-512 VNNI paths picked at run time.

use super::codes::QueryCodes;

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
pub(super) fn rounding(dim: usize) -> f32 {
    (dim as f32 + 16.0) * f32::EPSILON
}

/// The L2 norm of `v`, summed in f64.
pub(super) fn norm(v: &[f32]) -> f64 {
    v.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt()
}

/// The dot-product kernel for this CPU, chosen once per search: AVX2+FMA when present.
pub(super) fn kernel() -> fn(&[f32], &[f32]) -> f32 {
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

pub(super) fn ikernel() -> IntKernel {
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

#[cfg(test)]
mod tests {
    use super::*;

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
}
