#!/usr/bin/env python3
"""faiss-cpu baseline for benches/search.rs (exact kNN, Q = 1, 16, 256); not part of CI.

    python faiss_bench.py VECTORS.f32 DIM [--k 10] [--threads 2] [--out TOPK.json]

VECTORS.f32 is raw little-endian float32, n x DIM row-major, rows already L2-normalised.
Builds faiss.IndexFlatIP(DIM) over all rows; the queries for Q are rows
(i * 7907 + 11) % n for i in 0..Q, the same rows the Rust bench uses. Times one batched
index.search of the Q queries against Q single-query searches, best of 5 (best of 2 for
Q = 256). With --out, writes {"k": K, "Q256": [[top-k row ids of query 0], ...]} (0-based
row indices) from the Q = 256 batched search.
"""
import argparse
import json
import sys
import time

import numpy as np
import faiss


def best_of(reps, f):
    best, out = float("inf"), None
    for _ in range(reps):
        t0 = time.perf_counter()
        out = f()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("vectors", help="raw little-endian float32 file, n x DIM row-major")
    ap.add_argument("dim", type=int)
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", help="write the Q=256 batched top-k row ids here (JSON)")
    a = ap.parse_args()

    try:
        raw = np.fromfile(a.vectors, dtype="<f4")
    except OSError as e:
        sys.exit(f"faiss_bench: {e}")
    if raw.size == 0 or raw.size % a.dim:
        sys.exit(f"{a.vectors}: {raw.size} floats is not a whole number of rows of {a.dim}")
    vectors = np.ascontiguousarray(raw.reshape(-1, a.dim), dtype=np.float32)
    n = vectors.shape[0]
    # Rows should be unit length; a wrong DIM that divides the file size shows up here.
    sample = vectors[[(i * 7907 + 11) % n for i in range(256)]]
    err = float(np.abs(np.linalg.norm(sample, axis=1) - 1.0).max())
    if err > 1e-3:
        print(f"warning: rows are not L2-normalised (max |norm - 1| = {err:.3g} over the query "
              f"rows); is DIM = {a.dim} right?", file=sys.stderr)

    faiss.omp_set_num_threads(a.threads)
    print(f"faiss {faiss.__version__}, numpy {np.__version__}; N = {n} vectors x {a.dim} f32, "
          f"{a.threads} threads")

    t0 = time.perf_counter()
    index = faiss.IndexFlatIP(a.dim)
    index.add(vectors)
    print(f"IndexFlatIP: added {index.ntotal} vectors in {(time.perf_counter() - t0) * 1e3:.1f} ms")

    k = a.k
    top256 = None
    for nq in (1, 16, 256):
        rows = [(i * 7907 + 11) % n for i in range(nq)]
        queries = np.ascontiguousarray(vectors[rows])
        reps = 2 if nq >= 256 else 5
        singles = [queries[i:i + 1] for i in range(nq)]
        one_t, one = best_of(reps, lambda: [index.search(q, k)[1][0] for q in singles])
        many_t, (_, many) = best_of(reps, lambda: index.search(queries, k))
        same = sum(np.array_equal(s, m) for s, m in zip(one, many))
        print(f"faiss IndexFlatIP k={k}, Q={nq}: {many_t * 1e3 / nq:.2f} ms per query batched, "
              f"{one_t * 1e3 / nq:.2f} ms per query as {nq} single searches "
              f"({one_t / many_t:.1f}x); same top-{k} for {same}/{nq}")
        if nq == 256:
            top256 = many

    if a.out:
        with open(a.out, "w") as f:
            json.dump({"k": k, "Q256": top256.astype(int).tolist()}, f)
        print(f"wrote the Q=256 top-{k} row ids to {a.out}")


if __name__ == "__main__":
    main()
