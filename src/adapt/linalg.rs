//! The linear algebra `adapt` fits with (through faer): eigendecompositions of symmetric
//! matrices, PCA-whitening of descriptors, and learned whitening from matching pairs.
//!
//! - PCA of `n` centred rows `X` (`n x d`, often `d >> n`): the eigenvectors `u_k` of the
//!   Gram matrix `X X^T` give the principal directions `v_k = X^T u_k / sqrt(s_k)` with
//!   variances `lambda_k = s_k / n`. Whitening divides component `k` by `sqrt(lambda_k + eps)`.
//! - Learned whitening (Radenović et al., "Fine-tuning CNN image retrieval with no human
//!   annotation", after Mikolajczyk and Matas): with `C_s` the covariance of the differences
//!   of matching pairs (the same place in two epochs), descriptors are whitened by
//!   `C_s^{-1/2}` (what changes between epochs is damped) and rotated onto the principal
//!   axes of the whitened data `C_s^{-1/2} C_d C_s^{-1/2}` (what tells places apart), keeping
//!   the `k` strongest.

use faer::{Mat, Side};

use crate::error::{Error, Result};

/// Relative eigenvalue floor: smaller eigenvalues are raised to this share of the mean, so
/// directions with almost no variance are not blown up by whitening.
const EIGEN_FLOOR: f64 = 1e-3;

/// Eigenvalues (descending) and eigenvectors (as rows, same order) of a symmetric `n x n`
/// matrix given row-major.
pub fn sym_eigen(a: &[f64], n: usize) -> Result<(Vec<f64>, Vec<Vec<f64>>)> {
    let m = Mat::<f64>::from_fn(n, n, |i, j| a[i * n + j]);
    let evd = m
        .self_adjoint_eigen(Side::Lower)
        .map_err(|e| Error::Failed(format!("eigendecomposition failed: {e:?}")))?;
    let (u, s) = (evd.U(), evd.S().column_vector());
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&i, &j| s[j].total_cmp(&s[i]));
    let vals = order.iter().map(|&i| s[i]).collect();
    let vecs = order
        .iter()
        .map(|&k| (0..n).map(|r| u[(r, k)]).collect())
        .collect();
    Ok((vals, vecs))
}

/// Row means of `n` rows of `d` values.
pub fn mean_row(x: &[f32], n: usize, d: usize) -> Vec<f32> {
    let mut m = vec![0f64; d];
    for row in x.chunks_exact(d).take(n) {
        m.iter_mut().zip(row).for_each(|(a, b)| *a += f64::from(*b));
    }
    m.into_iter()
        .map(|v| (v / n.max(1) as f64) as f32)
        .collect()
}

/// A fitted linear map `y = P (x - mean)` with `P` as `k` rows of `d`.
#[derive(Debug, Clone)]
pub struct Projection {
    pub mean: Vec<f32>,
    pub rows: Vec<Vec<f32>>,
}

impl Projection {
    pub fn dim(&self) -> usize {
        self.rows.len()
    }

    /// `P (x - mean)` (not normalised).
    pub fn apply(&self, x: &[f32]) -> Vec<f32> {
        self.rows
            .iter()
            .map(|r| {
                r.iter()
                    .zip(x.iter().zip(&self.mean))
                    .map(|(p, (a, m))| p * (a - m))
                    .sum()
            })
            .collect()
    }

    /// `P` as a row-major `k x d` buffer.
    pub fn matrix(&self) -> Vec<f32> {
        self.rows.iter().flatten().copied().collect()
    }
}

/// PCA of `n` rows of `d` values to `k` components (at most `min(n - 1, d)`), whitened
/// when asked (see the module docs): through the `n x n` Gram matrix when `d > n`, else
/// through the `d x d` covariance.
pub fn pca(x: &[f32], n: usize, d: usize, k: usize, whiten: bool) -> Result<Projection> {
    if n < 2 {
        return Err(Error::Failed("PCA needs at least two samples".into()));
    }
    let mean = mean_row(x, n, d);
    let c = Mat::<f64>::from_fn(n, d, |i, j| f64::from(x[i * d + j] - mean[j]));
    let k = k.min(n - 1).min(d);
    // (variance s / n along unit direction v), strongest first.
    let comps: Vec<(f64, Vec<f64>)> = if d > n {
        let gram = &c * c.transpose();
        let g: Vec<f64> = (0..n * n).map(|i| gram[(i / n, i % n)]).collect();
        let (vals, vecs) = sym_eigen(&g, n)?;
        vals.into_iter()
            .zip(vecs)
            .take(k)
            .map(|(s, u)| {
                // v = X^T u / sqrt(s): unit length.
                let s = s.max(1e-300);
                let v = (0..d)
                    .map(|j| (0..n).map(|i| u[i] * c[(i, j)]).sum::<f64>() / s.sqrt())
                    .collect();
                (s, v)
            })
            .collect()
    } else {
        let cov = c.transpose() * &c;
        let a: Vec<f64> = (0..d * d).map(|i| cov[(i / d, i % d)]).collect();
        let (vals, vecs) = sym_eigen(&a, d)?;
        vals.into_iter().zip(vecs).take(k).collect()
    };
    let floor = EIGEN_FLOOR * comps.iter().map(|c| c.0).sum::<f64>() / k.max(1) as f64;
    let rows = comps
        .into_iter()
        .map(|(s, v)| {
            let scale = if whiten {
                1.0 / (s.max(floor) / n as f64).sqrt()
            } else {
                1.0
            };
            v.into_iter().map(|a| (a * scale) as f32).collect()
        })
        .collect();
    Ok(Projection { mean, rows })
}

/// Learned whitening in a `d`-dim space from `pairs` of matching rows of `x` (`n x d`),
/// keeping `k` dims (see the module docs).
pub fn learned_whitening(
    x: &[f32],
    n: usize,
    d: usize,
    pairs: &[(usize, usize)],
    k: usize,
) -> Result<Projection> {
    if pairs.len() < 2 {
        return Err(Error::Failed(
            "learned whitening needs matching pairs".into(),
        ));
    }
    let row = |i: usize| &x[i * d..(i + 1) * d];
    // C_s: covariance of pair differences (both orders, so it is centred).
    let mut cs = vec![0f64; d * d];
    for &(a, b) in pairs {
        let diff: Vec<f64> = row(a)
            .iter()
            .zip(row(b))
            .map(|(p, q)| f64::from(p - q))
            .collect();
        for i in 0..d {
            for j in 0..=i {
                cs[i * d + j] += diff[i] * diff[j];
            }
        }
    }
    let np = pairs.len() as f64;
    symmetrise(&mut cs, d, np);
    let (sv, su) = sym_eigen(&cs, d)?;
    let floor = EIGEN_FLOOR * sv.iter().sum::<f64>() / d as f64;
    // W = C_s^{-1/2} as rows: diag(1/sqrt(l)) U^T.
    let w: Vec<Vec<f64>> = sv
        .iter()
        .zip(&su)
        .map(|(l, u)| u.iter().map(|v| v / l.max(floor).sqrt()).collect())
        .collect();
    let mean = mean_row(x, n, d);
    // Whitened, centred data, then its covariance C_d'.
    let z: Vec<Vec<f64>> = (0..n)
        .map(|i| {
            let c: Vec<f64> = row(i)
                .iter()
                .zip(&mean)
                .map(|(a, m)| f64::from(a - m))
                .collect();
            w.iter()
                .map(|wr| wr.iter().zip(&c).map(|(p, q)| p * q).sum())
                .collect()
        })
        .collect();
    let mut cd = vec![0f64; d * d];
    for zi in &z {
        for i in 0..d {
            for j in 0..=i {
                cd[i * d + j] += zi[i] * zi[j];
            }
        }
    }
    symmetrise(&mut cd, d, n as f64);
    let (_, du) = sym_eigen(&cd, d)?;
    // P = V_k^T W.
    let rows = du
        .iter()
        .take(k.min(d))
        .map(|v| {
            (0..d)
                .map(|j| v.iter().zip(&w).map(|(a, wr)| a * wr[j]).sum::<f64>() as f32)
                .collect()
        })
        .collect();
    Ok(Projection { mean, rows })
}

/// Fills the upper triangle from the lower one and divides by `n`.
fn symmetrise(a: &mut [f64], d: usize, n: f64) {
    for i in 0..d {
        for j in 0..=i {
            let v = a[i * d + j] / n;
            a[i * d + j] = v;
            a[j * d + i] = v;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn xorshift(seed: u64) -> impl FnMut() -> f64 {
        let mut r = crate::testutil::XorShift(seed);
        move || r.unit() - 0.5
    }

    #[test]
    fn eigen_of_a_known_matrix() {
        // [[2,1],[1,2]]: eigenvalues 3 (1,1)/sqrt2 and 1 (1,-1)/sqrt2.
        let (vals, vecs) = sym_eigen(&[2.0, 1.0, 1.0, 2.0], 2).unwrap();
        assert!((vals[0] - 3.0).abs() < 1e-12 && (vals[1] - 1.0).abs() < 1e-12);
        assert!((vecs[0][0].abs() - std::f64::consts::FRAC_1_SQRT_2).abs() < 1e-12);
        assert!((vecs[0][0] - vecs[0][1]).abs() < 1e-12);
    }

    /// Data stretched along a known axis: PCA finds the axis, and whitened components have
    /// unit variance.
    #[test]
    fn pca_finds_the_stretched_axis_and_whitens() {
        let mut r = xorshift(3);
        let (n, d) = (400, 6);
        let axis = [0.6f64, 0.8, 0.0, 0.0, 0.0, 0.0];
        let x: Vec<f32> = (0..n)
            .flat_map(|_| {
                let t = 10.0 * r();
                let noise: Vec<f64> = (0..d).map(|_| 0.1 * r()).collect();
                (0..d).map(move |j| (t * axis[j] + noise[j] + 5.0) as f32)
            })
            .collect();
        let p = pca(&x, n, d, 3, true).unwrap();
        assert!((p.mean[0] - 5.0).abs() < 0.5);
        let dir: Vec<f32> = p.rows[0].clone();
        let norm = dir.iter().map(|v| v * v).sum::<f32>().sqrt();
        let cos = (dir[0] * 0.6 + dir[1] * 0.8).abs() / norm;
        assert!(cos > 0.999, "{cos}");
        let ys: Vec<Vec<f32>> = x.chunks_exact(d).map(|row| p.apply(row)).collect();
        let var = |k: usize| ys.iter().map(|y| f64::from(y[k]).powi(2)).sum::<f64>() / n as f64;
        assert!((var(0) - 1.0).abs() < 0.05, "variance {}", var(0));
        // The noise components lie under the eigenvalue floor: damped, not blown up.
        assert!(var(1) < 1.0 && var(2) < 1.0);
    }

    /// Places differ along x0; epochs of one place differ along x1 (larger). Learned whitening
    /// keeps x0 as the first direction; plain PCA would pick x1.
    #[test]
    fn learned_whitening_damps_what_changes_between_epochs() {
        let mut r = xorshift(9);
        let (places, d) = (100, 3);
        let mut x = Vec::new();
        let mut pairs = Vec::new();
        for p in 0..places {
            let place = 2.0 * r();
            for e in 0..2 {
                x.extend([place, 5.0 * r(), 0.05 * r()].map(|v| v as f32));
                if e == 1 {
                    pairs.push((2 * p, 2 * p + 1));
                }
            }
        }
        let n = 2 * places;
        let plain = pca(&x, n, d, 1, false).unwrap();
        assert!(plain.rows[0][1].abs() > 0.9, "PCA follows the epoch change");
        let lw = learned_whitening(&x, n, d, &pairs, 1).unwrap();
        let v = &lw.rows[0];
        let norm = v.iter().map(|a| a * a).sum::<f32>().sqrt();
        assert!(v[0].abs() / norm > 0.95, "{v:?}");
    }
}
