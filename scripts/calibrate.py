#!/usr/bin/env python3
"""Fits the per-kind calibration of skyfix's fix sigmas (src/localize/accuracy.rs) on eval
reports, or checks reports against the stated model.

    python3 scripts/calibrate.py fit  FIT_DIR...     # prints the constants to commit
    python3 scripts/calibrate.py check DIR...         # the calibration table of each report

Each DIR holds `skyfix eval --json` reports (*.json with "rows"). The model, per source of
the raw sigma (`calibrated_as`: refined, verified, unaccepted, retrieval):
fit_sigma = sqrt((scale * raw)^2 + (floor * res)^2 + reg^2), with `raw` the evidence's own
sigma, `res` the source's ground resolution (both in every row's `accuracy`) and `reg` the
metres two images of the same ground disagree by. scale, floor and reg are chosen on the
fixes whose sigma no integrity check widened (refined: integrity ok and nothing `widened`;
the others: all) so that the shares within k sigma (k = 0.5 .. 3) match a circular
normal's, 1 - exp(-k^2 / 2), least squares, among the fits that hold the share within 3
sigma at >= 97%; the tail factor is the
smallest >= 1 that puts every fitted integrity-ok fix inside its protection level
(K_PL * tail * sigma, K_PL = 3.717: the 1e-3 radius). Fits use the `fit` sigma (queries cut
from imagery: the truth is in a map's frame).
"""
import json
import math
import os
import sys

K_PL = math.sqrt(-2 * math.log(1e-3))
KS = [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
KINDS = ["refined", "verified", "retrieval"]
SOURCES = ["refined", "verified", "unaccepted", "retrieval"]
SCALES = [0.25 * 1.08 ** i for i in range(61)]  # 0.25 .. about 25
FLOORS = [0.4 * j for j in range(21)]  # 0 .. 8 resolutions
REGS = [0.5 * j for j in range(41)]  # 0 .. 20 m


def reports(dirs):
    """(path, report) of every `skyfix eval --json` report in `dirs`, in name order."""
    for d in dirs:
        for name in sorted(os.listdir(d)):
            if not name.endswith(".json"):
                continue
            try:
                r = json.load(open(os.path.join(d, name)))
            except (ValueError, OSError):
                continue
            if isinstance(r, dict) and "rows" in r:
                yield os.path.join(d, name), r


def rows(dirs):
    for path, r in reports(dirs):
        for row in r["rows"]:
            yield path, row


def stated(k):
    return 1 - math.exp(-k * k / 2)


def shares(z):
    n = len(z)
    return [sum(1 for v in z if v <= k) / n for k in KS]


def loss(z):
    s = shares(z)
    l = sum((o - stated(k)) ** 2 for o, k in zip(s, KS))
    # The share within 3 sigma is a bound, not a term to trade: below 97% a fit is
    # worse than any that meets it.
    if s[-1] < 0.97:
        l += 1 + (0.97 - s[-1])
    return l


def fit_kind(samples):
    """samples: (error, raw, res, ok). Returns (scale, floor, reg, tail, shares)."""
    best = None
    for scale in SCALES:
        for floor in FLOORS:
            for reg in REGS:
                z = []
                for e, raw, res, _ in samples:
                    s = math.sqrt((scale * raw) ** 2 + (floor * res) ** 2 + reg ** 2)
                    z.append(e / s if s > 0 else math.inf)
                l = loss(z)
                if best is None or l < best[0]:
                    best = (l, scale, floor, reg, z)
    _, scale, floor, reg, z = best
    ok = [v for v, (_, _, _, o) in zip(z, samples) if o]
    tail = max(1.0, max(ok) / K_PL * 1.05) if ok else 1.0
    return scale, floor, reg, tail, shares(z)


def fit(dirs):
    by_source = {k: [] for k in SOURCES}
    for _, row in rows(dirs):
        a = row["accuracy"]
        ok = a["integrity"] == "ok"
        # A refined fix that a check widened (suspect, or `widened`) has a sigma that is not
        # its raw sigma calibrated: it says nothing of the calibration.
        if a["calibrated_as"] == "refined" and (not ok or a.get("widened")):
            continue
        by_source[a["calibrated_as"]].append(
            (row["error_m"], a["raw_sigma_m"], a["calibration_res_m"], ok))
    for src in SOURCES:
        s = by_source[src]
        if len(s) < 10:
            print(f"// {src}: {len(s)} fixes, too few to fit: keep the constants")
            continue
        scale, floor, reg, tail, sh = fit_kind(s)
        print(f"// {src}: {len(s)} fixes; within " +
              ", ".join(f"{k} sigma {100 * v:.0f}% (stated {100 * stated(k):.0f}%)" for k, v in zip(KS, sh)))
        print(f"pub const {src.upper()}: Calibration = Calibration {{ scale: {scale:.3f}, "
              f"floor: {floor:.2f}, reg_m: {reg:.2f}, tail: {tail:.2f} }};")


def check(dirs):
    print("| report | kind | n | 1 sigma | 2 sigma | 3 sigma | max err/sigma | integrity ok | misleading |")
    print("|---|---|---|---|---|---|---|---|---|")
    for path, r in reports(dirs):
        c = r.get("calibration")
        if not c:
            continue
        name = os.path.basename(path)[:-5]
        for kind in ["all"] + KINDS:
            g = c.get(kind)
            if not g:
                continue
            print(f"| {name} | {kind} | {g['fixes']} | {100 * g['within_1_sigma']:.0f}% "
                  f"| {100 * g['within_2_sigma']:.0f}% | {100 * g['within_3_sigma']:.0f}% "
                  f"| {g['max_normalized']:.1f} | {100 * g['availability']:.0f}% "
                  f"| {100 * g['misleading']:.1f}% |")


def pooled(dirs):
    """Pooled calibration of every report's rows, per kind (as skyfix's eval computes it)."""
    by_kind = {k: [] for k in ["all"] + KINDS}
    for _, row in rows(dirs):
        a, c = row["accuracy"], row["checked"]
        s = (c["normalized"], a["integrity"] == "ok", row["error_m"] > c["protection_m"])
        by_kind["all"].append(s)
        by_kind[a["fix_kind"]].append(s)
    print("| pooled | n | 1 sigma | 2 sigma | 3 sigma | integrity ok | misleading |")
    print("|---|---|---|---|---|---|---|")
    for kind, v in by_kind.items():
        if not v:
            continue
        n = len(v)
        w = [sum(1 for z, _, _ in v if z <= k) / n for k in (1, 2, 3)]
        ok = sum(1 for _, o, _ in v if o) / n
        mi = sum(1 for _, o, x in v if o and x) / n
        print(f"| {kind} | {n} | {100 * w[0]:.0f}% | {100 * w[1]:.0f}% | {100 * w[2]:.0f}% "
              f"| {100 * ok:.0f}% | {100 * mi:.1f}% |")


if __name__ == "__main__":
    if len(sys.argv) < 3 or sys.argv[1] not in ("fit", "check", "pooled"):
        sys.exit(__doc__)
    {"fit": fit, "check": check, "pooled": pooled}[sys.argv[1]](sys.argv[2:])
