//! Operations on a ViT's patch tokens: per-token normalisation, the inscribed-circle mask,
//! pooling (mean, GeM, VLAD), projections fitted on the gallery, and patch descriptors.
//!
//! Tokens are `n x d` row-major f32, in the patch grid's row-major order (a square grid of
//! `g = sqrt(n)` patches; token 0 of the model output, the class token, is not included).

use super::fitted::Matrix;

/// Names of the fitted matrices (see [`super::fitted::Fitted`]).
pub const VLAD_CENTRES: &str = "vlad_centres";
pub const GLOBAL_MEAN: &str = "global_mean";
pub const GLOBAL_PROJ: &str = "global_proj";
pub const PATCH_MEAN: &str = "patch_mean";
pub const PATCH_PROJ: &str = "patch_proj";

/// Variance floor of the per-token layer norm.
const LN_EPS: f32 = 1e-6;
/// GeM exponent and clamp.
const GEM_P: f32 = 3.0;
const GEM_EPS: f32 = 1e-6;
/// Scale of an int8 patch descriptor component (|v| <= 1 for a unit vector).
pub const PATCH_Q: f32 = 127.0;

/// L2-normalises in place; false if the vector is zero or not finite.
pub fn normalise(v: &mut [f32]) -> bool {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if !n.is_finite() || n == 0.0 {
        return false;
    }
    v.iter_mut().for_each(|x| *x /= n);
    true
}

/// Layer-normalises every `d`-dim token in place: `(x - mean) / sqrt(var + eps)`.
pub fn layer_norm(tokens: &mut [f32], d: usize) {
    for t in tokens.chunks_exact_mut(d) {
        let m = t.iter().sum::<f32>() / d as f32;
        let var = t.iter().map(|x| (x - m) * (x - m)).sum::<f32>() / d as f32;
        let s = 1.0 / (var + LN_EPS).sqrt();
        t.iter_mut().for_each(|x| *x = (*x - m) * s);
    }
}

/// Side of the square patch grid of `n` tokens, if `n` is a square.
pub fn grid_side(n: usize) -> Option<usize> {
    let g = (n as f64).sqrt().round() as usize;
    (g * g == n && g > 0).then_some(g)
}

/// Patch centres in grid units, x right and y down, relative to the image centre.
pub fn patch_xy(g: usize) -> Vec<(f32, f32)> {
    let c = (g as f32 - 1.0) / 2.0;
    (0..g * g)
        .map(|i| ((i % g) as f32 - c, (i / g) as f32 - c))
        .collect()
}

/// The patches whose whole square lies inside the image's inscribed circle.
pub fn circle_mask(g: usize) -> Vec<bool> {
    let r = g as f32 / 2.0 - std::f32::consts::FRAC_1_SQRT_2;
    patch_xy(g)
        .into_iter()
        .map(|(x, y)| x.hypot(y) <= r)
        .collect()
}

/// Token validity on a `g x g` grid from the pixel mask of a `side x side` image: a token
/// is valid when at least half of the pixels it covers are.
pub fn token_mask(pixels: &[bool], side: usize, g: usize) -> Vec<bool> {
    (0..g * g)
        .map(|t| {
            let (r, c) = (t / g, t % g);
            let (y0, y1) = (r * side / g, ((r + 1) * side / g).max(r * side / g + 1));
            let (x0, x1) = (c * side / g, ((c + 1) * side / g).max(c * side / g + 1));
            let n = (y1 - y0) * (x1 - x0);
            let ok = (y0..y1)
                .flat_map(|y| (x0..x1).map(move |x| (x, y)))
                .filter(|&(x, y)| pixels[y * side + x])
                .count();
            2 * ok >= n
        })
        .collect()
}

/// `a && b` per token; either may be absent (all valid).
pub fn and_masks(a: Option<Vec<bool>>, b: Option<Vec<bool>>) -> Option<Vec<bool>> {
    match (a, b) {
        (Some(a), Some(b)) => Some(a.iter().zip(&b).map(|(x, y)| *x && *y).collect()),
        (a, None) => a,
        (None, b) => b,
    }
}

/// The tokens kept by `mask` (all when None).
fn kept<'a>(
    tokens: &'a [f32],
    d: usize,
    mask: Option<&'a [bool]>,
) -> impl Iterator<Item = &'a [f32]> + 'a {
    tokens
        .chunks_exact(d)
        .enumerate()
        .filter(move |(i, _)| mask.is_none_or(|m| m[*i]))
        .map(|(_, t)| t)
}

/// Mean of the kept tokens.
pub fn mean(tokens: &[f32], d: usize, mask: Option<&[bool]>) -> Vec<f32> {
    let mut out = vec![0f32; d];
    let mut n = 0usize;
    for t in kept(tokens, d, mask) {
        out.iter_mut().zip(t).for_each(|(o, v)| *o += v);
        n += 1;
    }
    out.iter_mut().for_each(|o| *o /= n.max(1) as f32);
    out
}

/// Generalised mean (p = 3) of the kept tokens clamped at 1e-6:
/// `(1/n * sum max(x, eps)^p)^(1/p)`.
pub fn gem(tokens: &[f32], d: usize, mask: Option<&[bool]>) -> Vec<f32> {
    let mut out = vec![0f32; d];
    let mut n = 0usize;
    for t in kept(tokens, d, mask) {
        out.iter_mut()
            .zip(t)
            .for_each(|(o, v)| *o += v.max(GEM_EPS).powf(GEM_P));
        n += 1;
    }
    out.iter_mut()
        .for_each(|o| *o = (*o / n.max(1) as f32).powf(1.0 / GEM_P));
    out
}

/// VLAD of the kept tokens over `centres` (`k x d`, unit rows): each L2-normalised token is
/// assigned to the centre of highest cosine, its residual added to that centre's sum; each
/// sum is L2-normalised (intra-normalisation), the `k * d` vector gets a signed square root
/// (power normalisation) and is L2-normalised.
pub fn vlad(tokens: &[f32], d: usize, centres: &Matrix, mask: Option<&[bool]>) -> Vec<f32> {
    let k = centres.rows;
    let mut out = vec![0f32; k * d];
    let mut t = vec![0f32; d];
    for tok in kept(tokens, d, mask) {
        t.copy_from_slice(tok);
        if !normalise(&mut t) {
            continue;
        }
        let (best, _) = (0..k)
            .map(|c| (c, dot(&t, centres.row(c))))
            .fold((0, f32::NEG_INFINITY), |a, b| if b.1 > a.1 { b } else { a });
        let acc = &mut out[best * d..(best + 1) * d];
        for ((a, v), c) in acc.iter_mut().zip(&t).zip(centres.row(best)) {
            *a += v - c;
        }
    }
    for block in out.chunks_exact_mut(d) {
        normalise(block);
    }
    out.iter_mut()
        .for_each(|v| *v = v.signum() * v.abs().sqrt());
    normalise(&mut out);
    out
}

/// `P (v - mean)`, L2-normalised (a projection fitted on the gallery).
pub fn project(v: &[f32], mean: Option<&Matrix>, proj: &Matrix) -> Vec<f32> {
    let centred: Vec<f32> = match mean {
        Some(m) => v.iter().zip(&m.data).map(|(a, b)| a - b).collect(),
        None => v.to_vec(),
    };
    let mut out = proj.apply(&centred);
    normalise(&mut out);
    out
}

/// Patch descriptors: each token minus the mean token of its grid position (`mean` has one
/// row per position, or one row for all), projected by `proj` (`p x d`) when given,
/// L2-normalised and quantised to int8 (`round(v * 127)`); `n x p` values.
///
/// Centring per position matters: ViT tokens carry their position, so without it unrelated
/// images match patch for patch at the same grid cell, which fakes geometric consistency.
pub fn patch_descriptors(
    tokens: &[f32],
    d: usize,
    mean: &Matrix,
    proj: Option<&Matrix>,
) -> Vec<i8> {
    let n = tokens.len() / d;
    let p = proj.map_or(d, |m| m.rows);
    let mut out = Vec::with_capacity(n * p);
    for (i, t) in tokens.chunks_exact(d).enumerate() {
        let mu = mean.row(if mean.rows == n { i } else { 0 });
        let c: Vec<f32> = t.iter().zip(mu).map(|(a, b)| a - b).collect();
        let mut v = match proj {
            Some(m) => m.apply(&c),
            None => c,
        };
        normalise(&mut v);
        out.extend(
            v.iter()
                .map(|x| (x * PATCH_Q).round().clamp(-PATCH_Q, PATCH_Q) as i8),
        );
    }
    out
}

#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layer_norm_by_hand() {
        let mut t = vec![1.0, 2.0, 3.0, 4.0, 10.0, 10.0, 10.0, 14.0];
        layer_norm(&mut t, 4);
        // (1..4): mean 2.5, var 1.25.
        let s = 1.0 / (1.25f32 + 1e-6).sqrt();
        assert!((t[0] + 1.5 * s).abs() < 1e-5 && (t[3] - 1.5 * s).abs() < 1e-5);
        let m: f32 = t[4..].iter().sum::<f32>() / 4.0;
        assert!(m.abs() < 1e-6);
    }

    #[test]
    fn circle_keeps_the_inner_patches() {
        let m = circle_mask(16);
        assert_eq!(m.len(), 256);
        assert!(!m[0] && !m[15] && !m[255], "corners are out");
        assert!(m[7 * 16 + 7] && m[8 * 16 + 8]);
        let n = m.iter().filter(|v| **v).count();
        // About pi/4 of the grid, less the border ring: 164 of 256 for g = 16.
        assert!((140..=190).contains(&n), "{n}");
        // Rotating the grid by 90 degrees maps the mask onto itself.
        for i in 0..16 {
            for j in 0..16 {
                assert_eq!(m[i * 16 + j], m[j * 16 + (15 - i)]);
            }
        }
    }

    /// VLAD by hand: two centres e0, e1 in 2-d; tokens (1,0.1) -> centre 0, residual
    /// (~0.005, 0.0995) after normalisation; (0.2,1) -> centre 1.
    #[test]
    fn vlad_by_hand() {
        let c = Matrix::new(2, 2, vec![1.0, 0.0, 0.0, 1.0]);
        let tokens = [1.0, 0.1, 0.2, 1.0];
        let v = vlad(&tokens, 2, &c, None);
        let n0 = (1.0f32 + 0.01).sqrt();
        let r0 = [1.0 / n0 - 1.0, 0.1 / n0];
        let n1 = (0.04f32 + 1.0).sqrt();
        let r1 = [0.2 / n1, 1.0 / n1 - 1.0];
        let unit = |r: [f32; 2]| {
            let n = (r[0] * r[0] + r[1] * r[1]).sqrt();
            [r[0] / n, r[1] / n]
        };
        let mut want: Vec<f32> = unit(r0)
            .into_iter()
            .chain(unit(r1))
            .map(|x| x.signum() * x.abs().sqrt())
            .collect();
        normalise(&mut want);
        for (a, b) in v.iter().zip(&want) {
            assert!((a - b).abs() < 1e-5, "{v:?} vs {want:?}");
        }
        // The mask drops the second token: centre 1's block is empty.
        let v = vlad(&tokens, 2, &c, Some(&[true, false]));
        assert!(v[2] == 0.0 && v[3] == 0.0);
    }

    #[test]
    fn patch_descriptors_are_unit_int8() {
        let mean = Matrix::new(1, 3, vec![0.0, 0.0, 1.0]);
        let proj = Matrix::new(2, 3, vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0]);
        let d = patch_descriptors(&[3.0, 4.0, 5.0, 0.0, -2.0, 1.0], 3, &mean, Some(&proj));
        assert_eq!(d, vec![76, 102, 0, -127]);
        // Per-position means, no projection.
        let per = Matrix::new(2, 3, vec![3.0, 0.0, 5.0, 0.0, 0.0, 1.0]);
        let d = patch_descriptors(&[3.0, 4.0, 5.0, 0.0, -2.0, 1.0], 3, &per, None);
        assert_eq!(d, vec![0, 127, 0, 0, -127, 0]);
    }
}
