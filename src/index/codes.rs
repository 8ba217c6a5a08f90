//! The int8 codes of gallery rows (about their mean) and of a query, with their error bounds.

use rayon::prelude::*;

use super::head::Head;
use super::CHUNK;

/// Every row as int8 codes of its difference from the gallery's mean vector, with a
/// per-row scale (`x ≈ mean + scale · code`), and what bounds the error of a code's dot
/// product: the norm of the row's difference from the mean and of its rounding residual.
/// Embeddings of one kind of imagery share a large common part; coding only what differs
/// makes the codes' steps, and so the bound, many times smaller.
pub(super) struct Codes {
    pub(super) mean: Vec<f32>,
    /// ‖mean‖ (the f32 rounding of q·mean is relative to it).
    pub(super) mean_norm: f32,
    pub(super) codes: Vec<i8>,
    /// Per row, read in the same pass as its codes.
    pub(super) rows: Vec<RowCode>,
    /// Σ code per row (what the VNNI kernel's unsigned query adds).
    pub(super) sum: Vec<i32>,
    /// The first pass over the strongest principal directions, where they hold most of
    /// the variance (real embeddings; see `head`).
    pub(super) head: Option<Head>,
}

/// A row's code scale and the norms its error bound needs.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct RowCode {
    pub(super) scale: f32,
    /// ‖x − mean‖ and ‖x − mean − scale·code‖.
    pub(super) norm: f32,
    pub(super) resid: f32,
    /// ‖x‖ (the f32 kernel's rounding is relative to it).
    pub(super) xnorm: f32,
}

impl Codes {
    pub(super) fn build(vectors: &[f32], dim: usize) -> Codes {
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
pub(super) struct QueryCodes {
    pub(super) codes: Vec<i16>,
    /// `codes + 128`.
    pub(super) unsigned: Vec<u8>,
    pub(super) scale: f32,
    /// ‖q − scale·codes‖ and ‖scale·codes‖.
    pub(super) resid: f32,
    pub(super) norm: f32,
    /// ‖q‖.
    pub(super) exact_norm: f32,
}

impl QueryCodes {
    pub(super) fn new(q: &[f32]) -> QueryCodes {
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
