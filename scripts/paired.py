#!/usr/bin/env python3
"""Two models' R@1 and fix errors on the same queries, query by query: the comparison behind
the README's seed tables.

    python3 scripts/paired.py target/xe-f32 target/xe-static

A and B are `scripts/crossepoch.sh` output folders, run on the same query sets (the same
SEED: `cut-queries` draws the same places from the same gallery area). For every eval
report <set>_<gallery>_<heading>.json found in both it prints each side's R@1, the queries
B loses (A's top-1 tile is a hit, B's is not) and finds (the other way round), and the exact
two-sided sign test on those changes, and each side's median fix error (the refined,
verified or fused position's; the retrieval estimate's under NO_REFINE=1) with a 95%
bootstrap interval of their difference (a median of a few hundred errors moves by tenths
of a metre with the draw of queries). Then, per set and heading, the mean over the adapt
fits (galleries adapted, adapted-s2, ...) and the pooled test. The two reports of a pair must
hold the same places (each query's true position): another SEED stops it with one line.
A query in one report only is left out of the pair and counted: it failed on the other side
(listed in that report's `failed`), or the other run cut fewer queries (`cut-queries` with
the same SEED draws the same first places).
"""
import json
import math
import os
import random
import re
import sys
from collections import defaultdict


def load(path):
    """query (file name) -> (whether its top-1 result is a hit, its fix error in metres, its
    true position)."""
    r = json.load(open(path))
    return {os.path.basename(q["query"]): (q["recall"]["1"] > 0, q["error_m"],
                                           (q["truth"]["lat"], q["truth"]["lon"]))
            for q in r["rows"]}


def median(v):
    v = sorted(v)
    n = len(v)
    return (v[(n - 1) // 2] + v[n // 2]) / 2


def median_gap(a, b, queries, rounds=2000):
    """B's median fix error less A's, and its 95% bootstrap interval: the queries drawn
    with replacement, the same draw for both sides (seeded, so a rerun prints the same)."""
    rng = random.Random(0)
    ea, eb = [a[q][1] for q in queries], [b[q][1] for q in queries]
    gaps = []
    for _ in range(rounds):
        pick = [rng.randrange(len(queries)) for _ in queries]
        gaps.append(median([eb[i] for i in pick]) - median([ea[i] for i in pick]))
    gaps.sort()
    return median(eb) - median(ea), gaps[int(0.025 * rounds)], gaps[int(0.975 * rounds) - 1]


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
    # (set, gallery kind, heading) -> fits, queries, hits A, hits B, lost, found, median gaps
    pooled = defaultdict(lambda: [0, 0, 0, 0, 0, 0, 0.0])
    print(f"| report | queries | R@1 {os.path.basename(a_dir)} | R@1 {os.path.basename(b_dir)} "
          "| B - A | B lost / found | sign test p | median fix error A / B | B - A (95% interval) "
          "| left out |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for f in sorted(os.listdir(a_dir)):
        m = name.match(f)
        if not m or not os.path.exists(os.path.join(b_dir, f)):
            continue
        a, b = load(os.path.join(a_dir, f)), load(os.path.join(b_dir, f))
        queries = sorted(set(a) & set(b))
        if any(a[q][2] != b[q][2] for q in queries):
            sys.exit(f"{f}: the two folders' queries are other places (another SEED or gallery)")
        left_out = len(set(a) ^ set(b))
        n = len(queries)
        ra, rb = sum(a[q][0] for q in queries), sum(b[q][0] for q in queries)
        lost = sum(a[q][0] and not b[q][0] for q in queries)
        found = sum(b[q][0] and not a[q][0] for q in queries)
        gap, lo, hi = median_gap(a, b, queries)
        print(f"| {f[:-5]} | {n} | {100 * ra / n:.1f}% | {100 * rb / n:.1f}% "
              f"| {100 * (rb - ra) / n:+.1f} | {lost} / {found} | {sign_p(lost, found):.2f} "
              f"| {median([a[q][1] for q in queries]):.2f} / "
              f"{median([b[q][1] for q in queries]):.2f} m | {gap:+.2f} ({lo:+.2f}, {hi:+.2f}) m "
              f"| {left_out} |")
        key = (m.group(1), "base" if m.group(2) == "base" else "adapted", m.group(3))
        for i, v in enumerate((1, n, ra, rb, lost, found, gap)):
            pooled[key][i] += v
    print()
    print("| set | galleries | heading | queries x fits | R@1 A | R@1 B | B - A | lost / found "
          "| sign test p | median fix error B - A, mean over fits |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for (s, g, h), (fits, n, ra, rb, lost, found, gaps) in sorted(pooled.items()):
        print(f"| {s} | {g} | {h} | {n} | {100 * ra / n:.2f}% | {100 * rb / n:.2f}% "
              f"| {100 * (rb - ra) / n:+.2f} | {lost} / {found} | {sign_p(lost, found):.2f} "
              f"| {gaps / fits:+.2f} m |")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
