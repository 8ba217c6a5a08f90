//! Fitted transforms: what `skyfix adapt` learns from a gallery (a VLAD vocabulary,
//! projections of the global vector and of the patch descriptors) as named f32 matrices.
//!
//! A transform is part of a model's identity: it is stored in the gallery beside the model,
//! its sha256 is in the model's manifest, and queries are transformed with exactly the
//! stored matrices. Encoding (little-endian): `SKYFIT1\0`, a u32 count, then per matrix a
//! u16 name length, the UTF-8 name, u32 rows, u32 cols and `rows * cols` f32 (row-major).

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// Magic bytes of an encoded transform.
const MAGIC: &[u8; 8] = b"SKYFIT1\0";
/// Largest matrix accepted when decoding (values), against corrupt records.
const MAX_VALUES: usize = 1 << 28;

/// A row-major f32 matrix.
#[derive(Debug, Clone, PartialEq)]
pub struct Matrix {
    pub rows: usize,
    pub cols: usize,
    pub data: Vec<f32>,
}

impl Matrix {
    pub fn new(rows: usize, cols: usize, data: Vec<f32>) -> Matrix {
        assert_eq!(data.len(), rows * cols, "matrix data of rows x cols");
        Matrix { rows, cols, data }
    }

    /// Row `r`.
    pub fn row(&self, r: usize) -> &[f32] {
        &self.data[r * self.cols..(r + 1) * self.cols]
    }

    /// `out = self * v` (v has `cols` values).
    pub fn apply(&self, v: &[f32]) -> Vec<f32> {
        debug_assert_eq!(v.len(), self.cols);
        (0..self.rows)
            .map(|r| self.row(r).iter().zip(v).map(|(a, b)| a * b).sum())
            .collect()
    }
}

/// Named matrices fitted on a gallery.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Fitted {
    pub parts: Vec<(String, Matrix)>,
}

impl Fitted {
    pub fn get(&self, name: &str) -> Option<&Matrix> {
        self.parts.iter().find(|(n, _)| n == name).map(|(_, m)| m)
    }

    pub fn insert(&mut self, name: &str, m: Matrix) {
        self.parts.retain(|(n, _)| n != name);
        self.parts.push((name.to_string(), m));
    }

    /// The encoded bytes (see the module docs).
    pub fn encode(&self) -> Vec<u8> {
        let mut out = MAGIC.to_vec();
        out.extend((self.parts.len() as u32).to_le_bytes());
        for (name, m) in &self.parts {
            out.extend((name.len() as u16).to_le_bytes());
            out.extend(name.as_bytes());
            out.extend((m.rows as u32).to_le_bytes());
            out.extend((m.cols as u32).to_le_bytes());
            for v in &m.data {
                out.extend(v.to_le_bytes());
            }
        }
        out
    }

    /// Decodes bytes written by [`Fitted::encode`]; None when they are not such bytes.
    pub fn decode(b: &[u8]) -> Option<Fitted> {
        let mut pos = 0usize;
        let mut take = |n: usize| -> Option<&[u8]> {
            let s = b.get(pos..pos.checked_add(n)?)?;
            pos += n;
            Some(s)
        };
        if take(8)? != MAGIC {
            return None;
        }
        let u32_of = |s: &[u8]| u32::from_le_bytes([s[0], s[1], s[2], s[3]]) as usize;
        let count = u32_of(take(4)?);
        let mut parts = Vec::new();
        for _ in 0..count {
            let l = take(2)?;
            let len = u16::from_le_bytes([l[0], l[1]]) as usize;
            let name = String::from_utf8(take(len)?.to_vec()).ok()?;
            let rows = u32_of(take(4)?);
            let cols = u32_of(take(4)?);
            let n = rows.checked_mul(cols).filter(|&n| n <= MAX_VALUES)?;
            let raw = take(n.checked_mul(4)?)?;
            let data = raw
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect::<Vec<_>>();
            if data.iter().any(|v| !v.is_finite()) {
                return None;
            }
            parts.push((name, Matrix { rows, cols, data }));
        }
        (pos == b.len()).then_some(Fitted { parts })
    }

    /// sha256 of the encoded bytes, hex: the transform's identity.
    pub fn sha256(&self) -> String {
        format!("{:x}", Sha256::digest(self.encode()))
    }
}

/// How `skyfix adapt` projects the VLAD vector.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Whitening {
    /// Learned whitening when the gallery has several epochs, else none.
    Auto,
    /// The VLAD vector as it is.
    None,
    /// PCA to `dim` components without whitening (a smaller vector, the same geometry
    /// within the gallery's span).
    Reduce,
    /// PCA-whitening.
    Pca,
    /// PCA-whitening, then learned whitening from positive pairs.
    Pairs,
}

crate::named_enum!(Whitening {
    Auto => "auto",
    None => "none",
    Reduce => "reduce",
    Pca => "pca",
    Pairs => "pairs",
});

/// What a transform was fitted on (stored with it as JSON, and reported).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct FittedOn {
    pub base: String,
    pub epochs: Vec<String>,
    /// Fitting tiles (views with augmentation) and positive pairs.
    pub tiles: usize,
    pub pairs: usize,
    /// Pairs were a tile and augmented views of it (one fitting epoch).
    pub augmented: bool,
    pub clusters: usize,
    pub dim: usize,
    pub whiten: Whitening,
    pub patch_dim: usize,
    pub seed: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_refuses_garbage() {
        let mut f = Fitted::default();
        f.insert("a", Matrix::new(2, 3, vec![1.0, -2.0, 3.5, 0.0, 1e-7, 9.0]));
        f.insert("bb", Matrix::new(1, 1, vec![4.0]));
        let b = f.encode();
        assert_eq!(Fitted::decode(&b), Some(f.clone()));
        assert!(Fitted::decode(&b[..b.len() - 1]).is_none());
        assert!(Fitted::decode(b"garbage").is_none());
        let mut extra = b.clone();
        extra.push(0);
        assert!(Fitted::decode(&extra).is_none());
        let m = f.get("a").unwrap();
        assert_eq!(m.apply(&[1.0, 1.0, 1.0]), vec![2.5, 9.0000001]);
        assert_eq!(f.sha256().len(), 64);
    }
}
