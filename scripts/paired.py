#!/usr/bin/env python3
"""Two models' R@1 on the same queries, query by query: the comparison behind the README's
seed tables.

    python3 scripts/paired.py target/xe-f32 target/xe-static

A and B are `scripts/crossepoch.sh` output folders, run on the same query sets (the same
N and SEED: `cut-queries` draws the same places from the same gallery area). For every eval
report <set>_<gallery>_<heading>.json found in both it prints each side's R@1, the queries
B loses (A's top-1 tile is a hit, B's is not) and finds (the other way round), and the exact
two-sided sign test on those changes, and each side's median fix error (the refined,
verified or fused position's; the retrieval estimate's under NO_REFINE=1). Then, per set and heading, the mean over the adapt
fits (galleries adapted, adapted-s2, ...) and the pooled test.
"""
import json
import math
import os
import re
import sys
from collections import defaultdict


def load(path):
    """query -> whether its top-1 result is a hit; the report's median fix error."""
    r = json.load(open(path))
    return {os.path.basename(q["query"]): q["recall"]["1"] > 0 for q in r["rows"]}, r["error_m"]["median"]


def sign_p(lost, found):
    """Exact two-sided sign test: the chance of a split at least this uneven among
    lost + found changes if each went either way with probability 1/2."""
    n, k = lost + found, min(lost, found)
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


def main(a_dir, b_dir):
    name = re.compile(r"^(.+)_(base|adapted(?:-s\d+)?)_(north|random)\.json$")
    pooled = defaultdict(lambda: [0, 0, 0, 0, 0])  # (set, gallery kind, heading) -> sums
    print(f"| report | queries | R@1 {os.path.basename(a_dir)} | R@1 {os.path.basename(b_dir)} "
          "| B - A | B lost / found | sign test p | median fix error A / B |")
    print("|---|---|---|---|---|---|---|---|")
    for f in sorted(os.listdir(a_dir)):
        m = name.match(f)
        if not m or not os.path.exists(os.path.join(b_dir, f)):
            continue
        (a, ea), (b, eb) = load(os.path.join(a_dir, f)), load(os.path.join(b_dir, f))
        if set(a) != set(b):
            sys.exit(f"{f}: the two folders' queries differ (another N or SEED?)")
        n = len(a)
        ra, rb = sum(a.values()), sum(b.values())
        lost = sum(a[q] and not b[q] for q in a)
        found = sum(b[q] and not a[q] for q in a)
        print(f"| {f[:-5]} | {n} | {100 * ra / n:.1f}% | {100 * rb / n:.1f}% "
              f"| {100 * (rb - ra) / n:+.1f} | {lost} / {found} | {sign_p(lost, found):.2f} "
              f"| {ea:.1f} / {eb:.1f} m |")
        key = (m.group(1), "base" if m.group(2) == "base" else "adapted", m.group(3))
        for i, v in enumerate((n, ra, rb, lost, found)):
            pooled[key][i] += v
    print()
    print("| set | galleries | heading | queries x fits | R@1 A | R@1 B | B - A | lost / found "
          "| sign test p |")
    print("|---|---|---|---|---|---|---|---|---|")
    for (s, g, h), (n, ra, rb, lost, found) in sorted(pooled.items()):
        print(f"| {s} | {g} | {h} | {n} | {100 * ra / n:.2f}% | {100 * rb / n:.2f}% "
              f"| {100 * (rb - ra) / n:+.2f} | {lost} / {found} | {sign_p(lost, found):.2f} |")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
