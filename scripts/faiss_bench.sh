#!/usr/bin/env bash
# faiss-cpu baseline for benches/search.rs (`cargo bench --bench search`): exact kNN with
# faiss.IndexFlatIP over the same vectors, Q = 1, 16, 256 batched against Q single searches,
# queries = rows (i * 7907 + 11) % n. A comparison by hand, not part of CI.
#
#   bash scripts/faiss_bench.sh VECTORS.f32 DIM [--k 10] [--threads 2] [--out TOPK.json]
#
# VECTORS.f32: raw little-endian float32, n x DIM row-major, rows L2-normalised.
# Makes a throw-away venv in target/faiss-venv the first time (pinned faiss-cpu and numpy).
set -euo pipefail
if [ $# -lt 2 ]; then
    echo "usage: bash scripts/faiss_bench.sh VECTORS.f32 DIM [extra args for faiss_bench.py]" >&2
    exit 2
fi
HERE=$(cd "$(dirname "$0")" && pwd)
VENV="$HERE/../target/faiss-venv"
PY=${PYTHON:-python3}
if ! { [ -x "$VENV/bin/python" ] && "$VENV/bin/python" -c 'import faiss, numpy' 2>/dev/null; }; then
    rm -rf "$VENV"
    "$PY" -m venv "$VENV"
    "$VENV/bin/pip" install --quiet --disable-pip-version-check faiss-cpu==1.16.1 numpy==2.4.6 || {
        rm -rf "$VENV"; echo "faiss_bench: pip install failed" >&2; exit 1; }
fi
exec "$VENV/bin/python" "$HERE/faiss_bench.py" "$@"
