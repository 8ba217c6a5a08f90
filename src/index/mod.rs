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
//!
//! Layout: [`VectorIndex`] itself, its filters and the exact and batched scans
//! (`matrix`); the int8 codes of rows and queries (`codes`); the dot-product kernels and
//! their run-time dispatch (`kernels`); the bounded top-k heap (`topk`); the compact scan
//! through the codes (`compact`) and its first pass over principal components (`head`).

mod codes;
mod compact;
mod head;
mod kernels;
mod matrix;
#[cfg(test)]
mod testkit;
mod topk;

pub use compact::CompactStats;
pub use matrix::{
    Filter, Region, Scan, TileMeta, VectorIndex, CODES_AFTER_SCANS, COMPACT_MIN_ROWS,
};
pub use topk::Hit;

/// Rows per parallel work unit.
const CHUNK: usize = 8192;
