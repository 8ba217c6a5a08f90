//! k-means on unit vectors (cosine), for VLAD vocabularies: k-means++ seeding from a seeded
//! generator, then Lloyd iterations with spherical centres (the mean of a cluster,
//! L2-normalised). Deterministic for a seed, whatever the thread count.

use rayon::prelude::*;

use crate::embed::tokens::{dot, normalise};

/// Lloyd iterations at most.
const MAX_ITERS: usize = 50;

/// SplitMix64.
pub struct Rng(pub u64);

impl Rng {
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in `0..n`.
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_f64() * n as f64) as usize % n.max(1)
    }
}

/// The centre of highest cosine with `x`.
fn nearest(x: &[f32], centres: &[f32], d: usize) -> (usize, f32) {
    centres
        .chunks_exact(d)
        .enumerate()
        .map(|(c, v)| (c, dot(x, v)))
        .fold((0, f32::NEG_INFINITY), |a, b| if b.1 > a.1 { b } else { a })
}

/// `k` unit centres (`k x d`, row-major) of the unit rows of `x`.
pub fn spherical_kmeans(x: &[f32], d: usize, k: usize, seed: u64) -> Vec<f32> {
    let n = x.len() / d;
    assert!(n >= k && k > 0, "k-means needs at least k points");
    let row = |i: usize| &x[i * d..(i + 1) * d];
    let mut rng = Rng(seed);
    // k-means++: each next centre drawn with probability proportional to its distance^2
    // (1 - cos for unit vectors, times 2) to the nearest centre so far.
    let mut centres: Vec<f32> = row(rng.below(n)).to_vec();
    let mut dist: Vec<f64> = (0..n)
        .map(|i| f64::from(1.0 - dot(row(i), &centres[..d])).max(0.0))
        .collect();
    while centres.len() < k * d {
        let total: f64 = dist.iter().sum();
        let mut pick = rng.next_f64() * total;
        let mut chosen = n - 1;
        for (i, w) in dist.iter().enumerate() {
            if pick < *w {
                chosen = i;
                break;
            }
            pick -= w;
        }
        let c = row(chosen).to_vec();
        dist.par_iter_mut().enumerate().for_each(|(i, di)| {
            *di = di.min(f64::from(1.0 - dot(row(i), &c)).max(0.0));
        });
        centres.extend(c);
    }
    for _ in 0..MAX_ITERS {
        let assign: Vec<usize> = (0..n)
            .into_par_iter()
            .map(|i| nearest(row(i), &centres, d).0)
            .collect();
        let mut sums = vec![0f32; k * d];
        for (i, &a) in assign.iter().enumerate() {
            sums[a * d..(a + 1) * d]
                .iter_mut()
                .zip(row(i))
                .for_each(|(s, v)| *s += v);
        }
        let mut moved = false;
        for c in 0..k {
            let s = &mut sums[c * d..(c + 1) * d];
            if normalise(s) {
                let old = &centres[c * d..(c + 1) * d];
                moved |= dot(s, old) < 1.0 - 1e-6;
                centres[c * d..(c + 1) * d].copy_from_slice(s);
            }
        }
        if !moved {
            break;
        }
    }
    centres
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Three tight clusters around the axes of 3-d space are found, whatever the seed.
    #[test]
    fn finds_three_clusters() {
        let mut r = Rng(1);
        let mut x = Vec::new();
        for i in 0..300 {
            let mut v = [0f32; 3];
            v[i % 3] = 1.0;
            for c in &mut v {
                *c += 0.05 * (r.next_f64() as f32 - 0.5);
            }
            normalise(&mut v);
            x.extend(v);
        }
        for seed in [1, 2, 3] {
            let c = spherical_kmeans(&x, 3, 3, seed);
            for axis in 0..3 {
                let best = c
                    .chunks_exact(3)
                    .map(|v| v[axis])
                    .fold(f32::NEG_INFINITY, f32::max);
                assert!(best > 0.99, "seed {seed} axis {axis}: {c:?}");
            }
        }
        assert_eq!(spherical_kmeans(&x, 3, 3, 7), spherical_kmeans(&x, 3, 3, 7));
    }
}
